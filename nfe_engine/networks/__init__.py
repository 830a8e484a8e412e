"""StyleGAN2 building blocks with EG3D's parameter names, so official checkpoints load key for key."""
