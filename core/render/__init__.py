"""Rendering: the differentiable stroke rasterizer (``raster``) and the image augmentation
in front of the priors (``augment``).
"""
