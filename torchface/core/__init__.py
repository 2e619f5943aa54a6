"""The paper's method, eq (1)-(15): the rig, the regression objective, the exact box-QP and
LBFGS solvers, the gamma sweep, Algorithm 1 and the Laplacian deformation.

This layer depends on torch, numpy, scipy and cholespy only; every other part of torchface
stands on it, and it imports nothing from them.
"""
