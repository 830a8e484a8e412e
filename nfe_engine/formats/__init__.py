"""Files and formats: our model file, safe import of EG3D pickles, images, and pretrained pieces from PyPI."""
