"""Sparse symmetric positive definite solves for registration and deformation transfer.

One float64 sparse Cholesky factor (``cholespy.CholeskySolverD``) per matrix, all right-hand
sides solved together, and preconditioned conjugate gradients that reuse a factor of a nearby
matrix (the later ICP iterations of one stiffness).
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

__all__ = ["cholesky_factor", "cholesky_solve", "pcg"]


def cholesky_factor(A: sparse.spmatrix):
    """The sparse Cholesky factor of the SPD matrix ``A`` (float64, cholespy)."""
    import cholespy

    A = sparse.csc_matrix(A)
    A.sum_duplicates()
    A.sort_indices()
    return cholespy.CholeskySolverD(
        A.shape[0],
        A.indptr.astype(np.int32),
        A.indices.astype(np.int32),
        A.data.astype(np.float64),
        cholespy.MatrixType.CSC,
    )


def cholesky_solve(solver, rhs: np.ndarray) -> np.ndarray:
    """``A^-1 rhs`` for ``rhs`` ``(n,)`` or ``(n, m)``, with a :func:`cholesky_factor` factor."""
    b = np.ascontiguousarray(rhs, dtype=np.float64)
    x = np.zeros_like(b)
    solver.solve(b, x)
    return x


def pcg(A, b, x, precond, tol: float = 1e-8, max_iter: int = 50):
    """Preconditioned conjugate gradients on the columns of ``b`` at once."""
    r = b - A @ x
    bn = np.maximum(np.linalg.norm(b, axis=0), 1e-300)
    z = precond(r)
    p = z.copy()
    rz = (r * z).sum(0)
    for _ in range(max_iter):
        if (np.linalg.norm(r, axis=0) / bn).max() < tol:
            break
        Ap = A @ p
        step = rz / np.maximum((p * Ap).sum(0), 1e-300)
        x = x + step * p
        r = r - step * Ap
        z = precond(r)
        rz_new = (r * z).sum(0)
        p = z + (rz_new / np.maximum(rz, 1e-300)) * p
        rz = rz_new
    return x

