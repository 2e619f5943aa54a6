"""The barycentric map that carries template-space results back to a target's own mesh:
every target vertex as a point of the registered template's surface (plus a small offset)."""

from __future__ import annotations

import numpy as np
import torch

from torchface.core.results import ResultMixin
from torchface.geometry.closest import MeshQuery
from torchface.geometry.mesh import to_numpy
from torchface.retarget.meshes import as_mesh_arrays, check_mesh

__all__ = ["BarycentricMap", "barycentric_map"]


class BarycentricMap(ResultMixin):
    r"""Every target vertex as a point on the registered template's surface.

    Target vertex ``j`` is ``sum_k b_jk x_{f_j,k} + o_j``: triangle ``f_j`` of the template,
    barycentric coordinates ``b_j`` and the small offset ``o_j`` from the template surface
    to the target vertex (kept so that :meth:`apply` on the registered template gives the
    target mesh back exactly).

    Attributes:
        face_ids: ``(V_target,)`` template triangles; barycentric: ``(V_target, 3)``;
        offsets: ``(V_target, 3)`` (target units); template_faces: ``(F, 3)``;
        distance: ``(V_target,)`` target vertex to template surface distance.
        corners: ``(V_target, 3)`` the template vertices of each target vertex's triangle.

    ``to_dict()`` gives the map as lists (``corners`` left out: it follows from the rest).
    """

    dict_exclude = ("corners",)

    def __init__(self, face_ids, barycentric, template_faces, offsets=None, distance=None):
        self.face_ids = np.asarray(face_ids, np.int64)
        self.barycentric = np.asarray(barycentric, np.float64)
        self.template_faces = np.asarray(template_faces, np.int64)
        n = len(self.face_ids)
        self.offsets = np.zeros((n, 3)) if offsets is None else np.asarray(offsets, np.float64)
        self.distance = np.zeros(n) if distance is None else np.asarray(distance, np.float64)
        self.corners = self.template_faces[self.face_ids]  # (V_target, 3) template vertex ids

    @property
    def num_target_vertices(self) -> int:
        return len(self.face_ids)

    def apply(self, template_vertices, *, offsets: bool = True):
        """Template-space vertex positions -> positions of the target's own vertices.

        Args:
            template_vertices: ``(..., V, 3)`` numpy array or tensor (template topology, in
                the frame the map was built in).
            offsets: add the template-surface-to-target offsets (``False``: points exactly
                on the template surface).

        Returns:
            ``(..., V_target, 3)``, the input's type (tensor: same device and dtype,
            differentiable).
        """
        x = template_vertices
        if isinstance(x, torch.Tensor):
            corners = torch.as_tensor(self.corners, device=x.device)
            bary = torch.as_tensor(self.barycentric, device=x.device, dtype=x.dtype)
            out = (x[..., corners, :] * bary[..., None]).sum(-2)
            if offsets:
                out = out + torch.as_tensor(self.offsets, device=x.device, dtype=x.dtype)
            return out
        x = np.asarray(x)
        if x.shape[-1] != 3 or x.ndim < 2:
            raise ValueError(f"template_vertices must be (..., V, 3), got {x.shape}")
        out = (x[..., self.corners, :] * self.barycentric[..., None]).sum(-2)
        if offsets:
            out = out + self.offsets.astype(out.dtype)
        return out

    __call__ = apply


def barycentric_map(
    target_vertices, template_vertices, template_faces, *, k: int = 8
) -> BarycentricMap:
    """For every target vertex, the closest point on the registered template.

    Args:
        target_vertices: ``(V_target, 3)`` vertices of the target's own mesh (or a mesh with
            ``.vertices``).
        template_vertices: ``(V, 3)`` the template registered onto the target (same frame).
        template_faces: ``(F, 3)`` its triangles.
        k: nearest template vertices whose triangles are searched.

    Returns:
        A :class:`BarycentricMap`; ``map.apply(template_vertices)`` gives the target vertices
        back.

    Example:
        >>> template = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
        >>> faces = np.array([[0, 1, 2], [1, 3, 2]])
        >>> target = np.array([[0.25, 0.25, 0.0], [0.9, 0.9, 0.1]])  # another mesh's vertices
        >>> bmap = barycentric_map(target, template, faces)
        >>> np.allclose(bmap.apply(template), target)
        True
        >>> bmap.apply(template + [0.0, 0.0, 1.0]).round(6).tolist()  # the template moves up
        [[0.25, 0.25, 1.0], [0.9, 0.9, 1.1]]
    """
    if hasattr(target_vertices, "vertices"):
        target_vertices = target_vertices.vertices
    tv = to_numpy(target_vertices)
    if tv.ndim != 2 or tv.shape[1] != 3:
        raise ValueError(f"target_vertices must be (V_target, 3), got {tv.shape}")
    if not np.isfinite(tv).all():
        raise ValueError("target_vertices contain NaN or Inf")
    v, f = as_mesh_arrays(template_vertices, template_faces, name="template")
    check_mesh(v, f, name="template")
    fid, bary, closest, dist = MeshQuery(v, f, k=k).query(tv)
    return BarycentricMap(fid, bary, f, offsets=tv - closest, distance=dist)
