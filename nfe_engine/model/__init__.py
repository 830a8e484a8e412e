"""The paper's model: the tri-plane generator, its config and presets, tri-plane sampling, the disentangled
decoders and the appearance statistics (NeRFFaceEditing Sec. 3.2), and the precision networks compute in."""
