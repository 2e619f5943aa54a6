"""Rigid + scale alignment of corresponding point sets (Umeyama 1991)."""

from __future__ import annotations

import numpy as np

from torchface.geometry.mesh import to_numpy

__all__ = ["similarity_transform"]


def similarity_transform(
    source, target, *, scale: bool = True, weights=None
) -> tuple[float, np.ndarray, np.ndarray]:
    r"""Least-squares similarity ``target ~ s R source + t`` (Umeyama 1991).

    Not ``trimesh.registration.procrustes``: its scale is the ratio of the two point sets'
    RMS radii, which is the least-squares scale only when the points match exactly; the
    landmark pre-alignment of registration needs the least-squares one (Umeyama's
    ``s = tr(S d) / var(source)``).

    Args:
        source: ``(K, 3)`` points.
        target: ``(K, 3)`` corresponding points (any units: ``s`` absorbs the ratio).
        scale: estimate ``s`` (else ``s = 1``).
        weights: optional ``(K,)`` non-negative point weights.

    Returns:
        ``(s, R, t)``: scale (float), rotation ``(3, 3)`` (``det = +1``), translation ``(3,)``;
        apply as ``s * source @ R.T + t``.

    Raises:
        ValueError: fewer than 3 points, or all points (nearly) coincident / collinear.

    Example:
        >>> src = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
        >>> s, R, t = similarity_transform(src, 2.0 * src + 1.0)
        >>> round(s, 12), np.allclose(R, np.eye(3)), t.round(12).tolist()
        (2.0, True, [1.0, 1.0, 1.0])
    """
    src, dst = to_numpy(source), to_numpy(target)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"source and target must both be (K, 3), got {src.shape}, {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"a similarity needs 3 or more point pairs, got {len(src)}")
    w = np.ones(len(src)) if weights is None else to_numpy(weights).reshape(-1)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    U, S, Vt = np.linalg.svd(cov)
    if S[1] < 1e-12 * max(S[0], 1e-300):
        raise ValueError("the points are collinear or coincident: no unique rotation")
    d = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        d[2] = -1.0
    R = U @ np.diag(d) @ Vt
    var_s = float((w * (xs**2).sum(1)).sum())
    s = float((S * d).sum() / var_s) if scale else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t
