"""The synthetic head world: the default model's training data and the ground-truth oracle.

Real head shapes from the Anny parametric model (MakeHuman/MPFB2 assets, CC0) with procedural hair,
clothing and accessories, each part carrying one of the 15 labels, rendered by our own rasteriser in
the engine's camera convention.
"""
