"""Headless software renderers: the batched torch one (``raster``: rasterisation, shading,
overlays) and the preview's compiled one (``preview`` on ``zbuffer``); the cameras are
:mod:`torchface.geometry.camera`'s."""
