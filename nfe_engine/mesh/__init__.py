"""Meshes from a face's density field: grid, surface, cleanup, UVs, baked textures, labels, export."""
