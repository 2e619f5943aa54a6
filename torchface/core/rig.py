"""The blendshape rig of eq (1): ``S = S0 + sum_i w_i d_i``.

The math is the pure function :func:`blendshape`; :class:`BlendshapeRig` is a thin
``nn.Module`` that keeps the neutral face, the blendshape deltas, the triangles and the
landmark vertex sets as buffers, so ``rig.to(device, dtype)`` moves all of it (the smplx
split of ``lbs`` and ``SMPL``).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping, Sequence
from types import MappingProxyType
from typing import TypeVar

import torch
from torch import Tensor, nn

from torchface.geometry.mesh import as_vertex_ids

__all__ = ["BlendshapeRig", "blendshape"]

T = TypeVar("T")


def blendshape(neutral: Tensor, deltas: Tensor, weights: Tensor) -> Tensor:
    r"""Eq (1): the face of a set of blendshape weights, ``S = S0 + sum_i w_i d_i``.

    Args:
        neutral: ``(V, 3)`` neutral face ``S0``.
        deltas: ``(N, V, 3)`` blendshape deltas ``d_i = S_i - S0``.
        weights: ``(..., N)`` weights ``w_i``; any leading batch shape.

    Returns:
        ``(..., V, 3)`` vertex positions, in the units of ``neutral``.

    Raises:
        ValueError: if the shapes do not agree.

    Example:
        >>> S0, D = torch.zeros(4, 3), torch.ones(2, 4, 3)
        >>> blendshape(S0, D, torch.tensor([0.5, 0.25])).shape
        torch.Size([4, 3])
    """
    if neutral.ndim != 2 or neutral.shape[-1] != 3:
        raise ValueError(f"neutral must be (V, 3), got {tuple(neutral.shape)}")
    if deltas.ndim != 3 or deltas.shape[1:] != neutral.shape:
        raise ValueError(
            f"deltas must be (N, V, 3) with V = {neutral.shape[0]}, got {tuple(deltas.shape)}"
        )
    if weights.ndim < 1 or weights.shape[-1] != deltas.shape[0]:
        raise ValueError(
            f"weights must be (..., N) with N = {deltas.shape[0]} shapes, "
            f"got {tuple(weights.shape)}"
        )
    batch = weights.shape[:-1]
    flat = weights.reshape(-1, deltas.shape[0]).to(deltas.dtype) @ deltas.reshape(
        deltas.shape[0], -1
    )
    return neutral + flat.reshape(*batch, *neutral.shape)


def _as_tensor(x, dtype=None) -> Tensor:
    return x if isinstance(x, Tensor) else torch.as_tensor(x, dtype=dtype)


class BlendshapeRig(nn.Module):
    r"""A linear blendshape rig (eq 1) as a torch module.

    ``neutral``, ``deltas``, ``faces``, the ``landmarks`` sets and ``identity_modes`` are kept as
    buffers of those names: they follow ``.to(device, dtype)``, index buffers stay ``int64``.

    Args:
        neutral: ``(V, 3)`` array or tensor, the neutral face ``S0`` (in :attr:`units`).
        deltas: ``(N, V, 3)``, ``d_i = S_i - S0``.
        faces: ``(F, 3)`` integer triangles, 0-based, or ``None`` (``(0, 3)``: a point set).
        names: ``N`` unique shape names (default ``shape0..``).
        landmarks: mapping name -> ``(K,)`` vertex indices, e.g. ``"ibug68"``.
        units: length unit of the vertex positions (documentation; ``"cm"`` for ICT).
        identity_modes: ``(C, V, 3)`` identity (PCA) modes, offsets from the neutral (ICT: 20;
            a new person is ``neutral + sum_c coef_c * identity_modes[c]``), or ``None``.

    Raises:
        ValueError: wrong shapes, no shapes, NaN/Inf, duplicate names, indices out of range.

    Example:
        >>> rig = BlendshapeRig(torch.zeros(4, 3), torch.ones(2, 4, 3), names=["a", "b"])
        >>> rig(torch.rand(8, 2)).shape
        torch.Size([8, 4, 3])
    """

    neutral: Tensor
    deltas: Tensor
    faces: Tensor
    identity_modes: Tensor | None

    def __init__(
        self,
        neutral,
        deltas,
        faces=None,
        names: Sequence[str] | None = None,
        landmarks: Mapping[str, object] | None = None,
        units: str = "unknown",
        identity_modes=None,
    ) -> None:
        super().__init__()
        neutral = _as_tensor(neutral)
        deltas = _as_tensor(deltas)
        if not neutral.is_floating_point():
            neutral = neutral.float()
        deltas = deltas.to(neutral.dtype)
        if neutral.ndim != 2 or neutral.shape[1] != 3 or neutral.shape[0] == 0:
            raise ValueError(f"neutral must be (V, 3) with V > 0, got {tuple(neutral.shape)}")
        if deltas.ndim != 3 or deltas.shape[1:] != neutral.shape:
            raise ValueError(
                f"deltas must be (N, V, 3) with V = {neutral.shape[0]} (the neutral's vertex "
                f"count), got {tuple(deltas.shape)}"
            )
        if deltas.shape[0] == 0:
            raise ValueError("the rig has no blendshapes (deltas is (0, V, 3))")
        if not torch.isfinite(neutral).all():
            raise ValueError("neutral has NaN or Inf vertex positions")
        # shape by shape: a test of the whole array at once would take about twice its size
        bad = [i for i in range(deltas.shape[0]) if not bool(torch.isfinite(deltas[i]).all())]
        if bad:
            raise ValueError(f"deltas of shapes {bad} have NaN or Inf")
        n_shapes, n_verts = deltas.shape[0], neutral.shape[0]
        if names is None:
            names = [f"shape{i}" for i in range(n_shapes)]
        names = [str(n) for n in names]
        if len(names) != n_shapes:
            raise ValueError(f"{len(names)} names for {n_shapes} shapes")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"duplicate shape names: {dup}")
        if faces is None:
            faces = torch.zeros(0, 3, dtype=torch.long)
        faces = _as_tensor(faces).long().to(neutral.device)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces must be (F, 3), got {tuple(faces.shape)}")
        if faces.numel() and (faces.min() < 0 or faces.max() >= n_verts):
            raise ValueError(f"faces index vertices outside 0..{n_verts - 1}")
        self.register_buffer("neutral", neutral)
        self.register_buffer("deltas", deltas)
        self.register_buffer("faces", faces)
        self.names: list[str] = names
        self.units = units
        self._landmark_names: list[str] = []
        for key, idx in (landmarks or {}).items():
            self.add_landmarks(key, idx)
        self._cache: dict = {}
        self.register_buffer("identity_modes", None)
        if identity_modes is not None:
            self.set_identity_modes(identity_modes)

    def set_identity_modes(self, modes) -> None:
        """Attach ``(C, V, 3)`` identity modes (offsets from the neutral; ``None`` drops
        them). A buffer: they follow ``.to(device, dtype)``."""
        if modes is None:
            self.identity_modes = None
            return
        m = _as_tensor(modes).to(device=self.neutral.device, dtype=self.neutral.dtype)
        if m.ndim != 3 or m.shape[1:] != self.neutral.shape or m.shape[0] == 0:
            raise ValueError(f"identity_modes must be (C, V, 3) with V = {self.num_vertices}, "
                             f"C > 0, got {tuple(m.shape)}")
        if not torch.isfinite(m).all():
            raise ValueError("identity_modes have NaN or Inf")
        self.identity_modes = m

    # -- derived data ----------------------------------------------------------------------
    def cached(self, kind: str, key: Hashable, build: Callable[[], T]) -> T:
        """Data derived from the buffers (a Gram matrix, a Laplacian factor, a dtype copy),
        built once by ``build()`` and kept per ``(kind, key)`` until ``rig.to(...)`` or
        :meth:`clear_cache` drops it. ``key`` must say everything ``build`` depends on besides
        the buffers (vertex ids, alpha, ...)."""
        store = self._cache.setdefault(kind, {})
        if key not in store:
            store[key] = build()
        return store[key]

    def clear_cache(self) -> None:
        """Drop every :meth:`cached` item (after editing the buffers in place)."""
        self._cache = {}

    def as_dtype(self, dtype: torch.dtype) -> BlendshapeRig:
        """This rig in ``dtype`` (``self`` when it already is): a cached copy, the buffers
        converted once, so fits of float64 sketches on a float32 rig do not copy the deltas
        every call. Unlike ``.to(dtype)`` it leaves ``self`` as it is.

        Example:
            >>> rig = BlendshapeRig(torch.zeros(4, 3), torch.ones(2, 4, 3))
            >>> rig.as_dtype(torch.float64).dtype, rig.dtype
            (torch.float64, torch.float32)
        """
        if dtype == self.dtype:
            return self
        return self.cached(
            "as_dtype",
            dtype,
            lambda: BlendshapeRig(
                self.neutral.to(dtype),
                self.deltas.to(dtype),
                self.faces,
                self.names,
                self.landmarks,
                self.units,
                None if self.identity_modes is None else self.identity_modes.to(dtype),
            ),
        )

    # -- landmarks -------------------------------------------------------------------------
    def add_landmarks(self, name: str, vertex_ids) -> None:
        """Register a landmark set ``name`` -> ``(K,)`` vertex indices (checked in range)."""
        idx = _as_tensor(vertex_ids).long().flatten().to(self.neutral.device)
        if idx.numel() and (idx.min() < 0 or idx.max() >= self.num_vertices):
            raise ValueError(
                f"landmarks {name!r} index vertices outside 0..{self.num_vertices - 1}"
            )
        self.register_buffer(f"landmarks_{name}", idx)
        if name not in self._landmark_names:
            self._landmark_names.append(name)

    @property
    def landmarks(self) -> Mapping[str, Tensor]:
        """Landmark sets: name -> ``(K,)`` int64 vertex indices (read-only: assigning to it
        would change a copy and silently do nothing, so it raises ``TypeError``; add a set with
        :meth:`add_landmarks`)."""
        return MappingProxyType({k: getattr(self, f"landmarks_{k}")
                                 for k in self._landmark_names})

    # -- sizes -----------------------------------------------------------------------------
    @property
    def num_vertices(self) -> int:
        """``V``, the number of vertices."""
        return self.neutral.shape[0]

    @property
    def num_shapes(self) -> int:
        """``N``, the number of blendshapes."""
        return self.deltas.shape[0]

    @property
    def device(self) -> torch.device:
        """Device of the buffers."""
        return self.neutral.device

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of ``neutral`` and ``deltas``."""
        return self.neutral.dtype

    def index(self, name: str) -> int:
        """Position of shape ``name`` in :attr:`names` (``KeyError`` naming close matches)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no shape named {name!r}; the rig has {self.names}") from None

    # -- eq (1) ----------------------------------------------------------------------------
    def forward(self, weights: Tensor) -> Tensor:
        """Eq (1). ``(..., N)`` weights -> ``(..., V, 3)`` vertex positions."""
        return blendshape(self.neutral, self.deltas, weights)

    def subset(self, vertex_ids) -> BlendshapeRig:
        """The rig restricted to ``vertex_ids`` (the paper's simplified mesh).

        Triangles whose three vertices are all kept are kept (re-indexed); landmark sets
        whose vertices are all kept are re-indexed, others dropped.

        Args:
            vertex_ids: ``(K,)`` vertex indices (int) or a ``(V,)`` bool mask.

        Returns:
            A :class:`BlendshapeRig` with ``K`` vertices, same names, device and dtype.

        Example:
            >>> rig = BlendshapeRig(torch.zeros(4, 3), torch.ones(2, 4, 3), [[0, 1, 2], [1, 2, 3]])
            >>> small = rig.subset([1, 2, 3])
            >>> small.num_vertices, small.faces.tolist()
            (3, [[0, 1, 2]])
        """
        ids = as_vertex_ids(vertex_ids, self.num_vertices, device=self.device)
        remap = torch.full((self.num_vertices,), -1, dtype=torch.long, device=self.device)
        remap[ids] = torch.arange(ids.numel(), device=self.device)
        faces = remap[self.faces] if self.faces.numel() else self.faces
        faces = faces[(faces >= 0).all(1)] if faces.numel() else faces
        landmarks = {}
        for k, v in self.landmarks.items():
            r = remap[v]
            if (r >= 0).all():
                landmarks[k] = r
        modes = None if self.identity_modes is None else self.identity_modes[:, ids]
        return BlendshapeRig(
            self.neutral[ids], self.deltas[:, ids], faces, self.names, landmarks, self.units,
            modes,
        )

    def select_shapes(self, names: Sequence[str]) -> BlendshapeRig:
        """The rig with only the shapes ``names``, in that order.

        Example:
            >>> rig = BlendshapeRig(torch.zeros(4, 3), torch.ones(3, 4, 3), names=["a", "b", "c"])
            >>> rig.select_shapes(["c", "a"]).names
            ['c', 'a']
        """
        idx = [self.index(n) for n in names]
        return BlendshapeRig(
            self.neutral, self.deltas[idx], self.faces, list(names), self.landmarks, self.units,
            self.identity_modes,
        )

    def _apply(self, fn, recurse=True):
        self.clear_cache()
        return super()._apply(fn, recurse)

    def extra_repr(self) -> str:
        lms = ", ".join(f"{k}:{v.numel()}" for k, v in self.landmarks.items())
        return (
            f"vertices={self.num_vertices}, shapes={self.num_shapes}, faces={self.faces.shape[0]}, "
            f"units={self.units!r}, landmarks=[{lms}], "
            f"identity_modes={0 if self.identity_modes is None else len(self.identity_modes)}, "
            f"dtype={self.dtype}, device={self.device}"
        )
