"""The paper's method, eq (1)-(15): the rig, the regression objective, the exact box-QP and
LBFGS solvers, the gamma sweep, Algorithm 1 and the Laplacian deformation, and the result base
every result of the package builds on.

This layer depends on torch, numpy, scipy, cholespy and :mod:`torchface.geometry` only; every
other part of torchface stands on it, and it imports nothing from them
(``tests/package/test_layering.py``).
"""
