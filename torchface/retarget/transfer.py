r"""Deformation transfer of blendshapes onto a new face (Sumner & Popovic, SIGGRAPH 2004).

The second half of the paper's intermediate model space: each source blendshape is re-created
on a template registered onto the target's neutral (:func:`~.registration.register`), so the
target has its own AU shapes, with the source's motion and the target's shape. For triangle
``f`` and shape ``i`` the source deformation gradient is

.. math::
    Q_{f,i} = [\tilde e_1\; \tilde e_2\; \tilde n]\,[e_1\; e_2\; n]^{-1},
    \qquad n = \frac{e_1 \times e_2}{\sqrt{\|e_1 \times e_2\|}}

(``e_1, e_2`` the edges of ``f`` on the source neutral, tildes on shape ``i``; Sumner's fourth
vertex), and the target shape's displacements ``u`` (per coordinate) solve

.. math::
    \min_u \sum_f A_f \|J_f(y + u) - Q_{f,i}\|_F^2 + \epsilon \sum_v a_v \|u_v - d_{v,i}\|^2

(``J_f`` the Jacobian of the piecewise-linear map on the target's neutral ``y``, ``A_f``
triangle areas, ``a_v`` vertex areas, ``d_i`` the source delta): the normal equations
``(G^T A G + epsilon M) u = G^T A (Q - I) + epsilon M d``, the cotangent Laplacian plus a small
mass term (``epsilon`` of :func:`transfer_blendshapes`), are the same for every shape and
coordinate: one float64 sparse Cholesky factor (``cholespy``), all ``3 N`` right-hand sides
solved together. A target in any frame and units is first brought onto the source neutral by
a least-squares similarity (the gradients are frame-dependent), the deltas rotated back.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import sparse
from torch import Tensor

from torchface.core.rig import BlendshapeRig
from torchface.geometry.alignment import similarity_transform
from torchface.geometry.mesh import to_numpy
from torchface.retarget.linalg import cholesky_factor, cholesky_solve

__all__ = ["deformation_gradients", "gradient_operator", "transfer_blendshapes"]


def _frames(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(..., F, 3, 3)`` Sumner frames ``[e1 e2 n]`` (as columns) of ``(..., V, 3)``."""
    p0 = vertices[..., faces[:, 0], :]
    e1 = vertices[..., faces[:, 1], :] - p0
    e2 = vertices[..., faces[:, 2], :] - p0
    c = np.cross(e1, e2)
    n = c / np.sqrt(np.maximum(np.linalg.norm(c, axis=-1, keepdims=True), 1e-300))
    return np.stack([e1, e2, n], axis=-1)


def deformation_gradients(rest_vertices, deformed_vertices, faces) -> np.ndarray:
    """Per-triangle deformation gradients ``Q`` with ``Q [e1 e2 n] = [e1' e2' n']``.

    Args:
        rest_vertices: ``(V, 3)``.
        deformed_vertices: ``(..., V, 3)`` (e.g. ``neutral + deltas``, ``(N, V, 3)``).
        faces: ``(F, 3)`` triangles.

    Returns:
        ``(..., F, 3, 3)`` float64 numpy array.
    """
    rest = to_numpy(rest_vertices)
    deformed = to_numpy(deformed_vertices)
    faces = to_numpy(faces, np.int64)
    inv = np.linalg.pinv(_frames(rest, faces))  # pinv: tolerate sliver triangles
    return _frames(deformed, faces) @ inv


def gradient_operator(vertices, faces) -> tuple[sparse.csr_matrix, np.ndarray]:
    r"""The per-triangle gradient of piecewise-linear functions on a mesh.

    ``(G f)[3 t + d] = sum_i f_i (grad phi_i)_d`` with ``grad phi_i = n x e_i / (2 A_t)``
    (``e_i`` the edge opposite corner ``i``, counter-clockwise; ``n`` the unit normal).

    Args:
        vertices: ``(V, 3)``; faces: ``(F, 3)``.

    Returns:
        ``G`` ``(3 F, V)`` sparse CSR and the triangle areas ``(F,)``.
    """
    v, f = to_numpy(vertices), to_numpy(faces, np.int64)
    p = v[f]  # (F, 3, 3)
    c = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    dbl = np.linalg.norm(c, axis=1)
    n = c / np.maximum(dbl, 1e-300)[:, None]
    opp = np.stack([p[:, 2] - p[:, 1], p[:, 0] - p[:, 2], p[:, 1] - p[:, 0]], 1)  # (F, 3, 3)
    grads = np.cross(n[:, None, :], opp) / np.maximum(dbl, 1e-300)[:, None, None]  # (F, i, d)
    nf = len(f)
    rows = (3 * np.arange(nf))[:, None, None] + np.arange(3)[None, None, :]
    rows = np.broadcast_to(rows, (nf, 3, 3))
    cols = np.broadcast_to(f[:, :, None], (nf, 3, 3))
    G = sparse.csr_matrix(
        (grads.reshape(-1), (rows.reshape(-1), cols.reshape(-1))), shape=(3 * nf, len(v))
    )
    return G, dbl / 2


def _gradient_rhs(x, deltas, faces, GtA, chunk: int = 8) -> np.ndarray:
    """``G^T A (Q - I)`` of every shape, ``(V, 3, N)``: the source deformation gradients
    ``Q`` per shape and triangle; chunks keep the ``(N, F, 3, 3)`` arrays small."""
    n_shapes = deltas.shape[0]
    rhs = np.zeros((len(x), 3, n_shapes))
    inv_rest = np.linalg.pinv(_frames(x, faces))
    for i in range(0, n_shapes, chunk):
        Q = _frames(x + deltas[i : i + chunk], faces) @ inv_rest  # (n, F, 3, 3)
        Q -= np.eye(3)
        # h[f, d] for coordinate c is row c of (Q - I): (n, F, c, d) -> (3 F, n * 3)
        h = Q.transpose(1, 3, 0, 2).reshape(3 * len(faces), -1)
        rhs[:, :, i : i + chunk] = (GtA @ h).reshape(len(x), -1, 3).transpose(0, 2, 1)
    return rhs


def transfer_blendshapes(
    source_rig: BlendshapeRig,
    target_neutral_vertices,
    *,
    epsilon: float = 1e-2,
    align: bool = True,
    units: str | None = None,
) -> BlendshapeRig:
    r"""Deformation transfer of every blendshape of ``source_rig`` onto a new neutral face.

    Args:
        source_rig: the source rig (its ``neutral``, ``deltas`` and ``faces`` are used).
        target_neutral_vertices: ``(V, 3)`` the target's neutral with the source's topology
            (a template registered onto the target, e.g. ``register(...).vertices``); any
            frame and units.
        epsilon: weight of the mass term, relative to the cotangent Laplacian's mean
            diagonal. It fixes each shape's free translation and, at the default 1e-2, keeps
            the smooth part of each motion (wavelengths over about ten edges) near the source's
            displacement while the gradients decide the detail; ``1e-6`` is pure deformation
            transfer, which recovers known weights less well (``docs/intermediate.md``,
            "Choices and why").
        align: bring the target onto the source neutral with a similarity first (needed
            when the frames differ; harmless otherwise).
        units: units of the new rig (default: the source's when the target is about the
            source's size, within a factor 1.4, ``"unknown"`` otherwise).

    Returns:
        A :class:`~torchface.core.rig.BlendshapeRig` with the target neutral, the transferred
        ``(N, V, 3)`` deltas (target frame and units), the source's faces, names and landmark
        sets; the dtype and device of ``target_neutral_vertices`` if it is a tensor, else of
        the source rig.

    Raises:
        ValueError: a rig without triangles, a target of another vertex count, NaN/Inf.

    Example:
        >>> reg = register(rig.neutral, rig.faces, target, template_landmarks=...,  # doctest: +SKIP
        ...                target_landmarks=...)
        >>> target_rig = transfer_blendshapes(rig, reg.vertices)  # doctest: +SKIP
    """
    if source_rig.faces.numel() == 0:
        raise ValueError("the source rig has no triangles: deformation transfer needs them")
    y = to_numpy(target_neutral_vertices)
    if y.shape != tuple(source_rig.neutral.shape):
        raise ValueError(
            f"target_neutral_vertices must be (V, 3) with the source's V = "
            f"{source_rig.num_vertices}, got {y.shape}"
        )
    if not np.isfinite(y).all():
        raise ValueError("target_neutral_vertices contain NaN or Inf")
    faces = source_rig.faces.cpu().numpy().astype(np.int64)
    x = source_rig.neutral.detach().cpu().double().numpy()
    deltas = source_rig.deltas.detach().cpu().double().numpy()

    if align:
        s, R, t = similarity_transform(y, x)  # x ~ s R y + t
    else:
        s, R, t = 1.0, np.eye(3), np.zeros(3)
    ya = s * y @ R.T + t  # the target in the source's frame

    # (Q - I) per shape and triangle; chunks keep the (N, F, 3, 3) arrays small
    G, area = gradient_operator(ya, faces)
    Aw = sparse.diags(np.repeat(area, 3))
    K = (G.T @ Aw @ G).tocsr()
    vert_area = np.zeros(len(x))
    np.add.at(vert_area, faces.reshape(-1), np.repeat(area / 3, 3))
    vert_area = np.maximum(vert_area, 1e-12 * max(vert_area.max(), 1e-300))
    eps = epsilon * float(K.diagonal().mean()) / float(vert_area.mean())
    solver = cholesky_factor(K + sparse.diags(eps * vert_area))

    n_shapes = deltas.shape[0]
    rhs = _gradient_rhs(x, deltas, faces, (G.T @ Aw).tocsr())
    rhs += eps * vert_area[:, None, None] * deltas.transpose(1, 2, 0)
    u = cholesky_solve(solver, rhs.reshape(len(x), -1)).reshape(len(x), 3, n_shapes)
    u = u.transpose(2, 0, 1)  # (N, V, 3) in the source's frame
    new_deltas = (u @ R) / s  # back to the target's frame and units

    if isinstance(target_neutral_vertices, Tensor):
        dtype, device = target_neutral_vertices.dtype, target_neutral_vertices.device
        neutral = target_neutral_vertices.detach()
        if not neutral.is_floating_point():
            dtype = source_rig.dtype
            neutral = neutral.to(dtype)
    else:
        dtype, device = source_rig.dtype, source_rig.device
        neutral = torch.as_tensor(y, dtype=dtype, device=device)
    if units is None:
        # a person's face is not 1.4 times another's: a larger ratio is a change of units
        units = source_rig.units if 1 / 1.4 < s < 1.4 else "unknown"
    return BlendshapeRig(
        neutral.to(device=device, dtype=dtype),
        torch.as_tensor(new_deltas, dtype=dtype, device=device),
        source_rig.faces.to(device),
        names=list(source_rig.names),
        landmarks={k: v.to(device) for k, v in source_rig.landmarks.items()},
        units=units,
    )
