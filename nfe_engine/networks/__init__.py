"""Networks: StyleGAN2 building blocks with EG3D's parameter names (so official checkpoints load key for key),
the super-resolution, and the face-parsing network Theta (BiSeNet)."""
