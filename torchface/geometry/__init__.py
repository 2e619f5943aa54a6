"""Geometry helpers shared by every layer: vertex-index sets, triangles, edges, normals,
closest points and rigid alignment (on trimesh where it already does the job), and picking
the largest entries of a weight vector.

The bottom layer: it imports nothing else of torchface; trimesh is imported only inside the
functions that use it, so ``torchface.core`` stays on torch and numpy.
"""
