"""A small torch software renderer: cameras, rasterisation, shading, overlays."""
