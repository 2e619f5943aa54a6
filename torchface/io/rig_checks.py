"""What every rig loader checks, and the one constructor they all end in.

:func:`build_rig` turns the arrays a loader read into a :class:`BlendshapeRig` after checking
dtypes (numbers only), shapes, index ranges and what the rig itself refuses (NaN/Inf, copies
of the neutral), each problem one ``ValueError`` naming the file; :func:`check_range` and
:func:`warn_zero_shapes` look at the rig built, for the dtype asked for;
:func:`check_vertex_order` catches a shape file whose vertices are in another order than
the neutral's; :func:`check_units` warns of a face whose size is far from a human face's in
the units it declares.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from torchface.core.rig import BlendshapeRig

__all__ = [
    "MAX_RIG_BYTES",
    "UNITS",
    "build_rig",
    "check_range",
    "check_units",
    "check_vertex_order",
    "numeric_array",
    "vertex_index_array",
    "warn_zero_shapes",
]

#: a rig whose arrays would take more memory than this is refused before they are read (the
#: ICT head with 53 shapes is 17 MB; 4 GB holds 1,000 shapes of a 300,000-vertex mesh)
MAX_RIG_BYTES = 4 << 30

#: length units a rig may declare
UNITS = ("m", "cm", "mm")


#: metres per declared unit
_METRES = {"m": 1.0, "cm": 0.01, "mm": 0.001}
_UNIT_WORDS = {"m": "metres", "cm": "centimetres", "mm": "millimetres"}

#: plausible sizes in metres, and a typical one (for the choice between units): the outer eye
#: corners (iBUG 68 points 36 and 45) are 9-10 cm apart on a human (8.9 cm on the ICT face,
#: 9.2 cm on the built-in rig); a face region spans 15-25 cm and a whole head 20-35 cm across.
#: Each range spans less than a factor 10, so at most one of m / cm / mm fits.
EYE_RANGE_M = (0.04, 0.25, 0.095)
FACE_RANGE_M = (0.05, 0.80, 0.22)


def _face_measures(rig: BlendshapeRig) -> list[tuple[float, str, tuple]]:
    """``(size in the rig's units, what was measured, plausible range in metres)``, most
    trusted first: the outer-eye-corner distance (``ibug68`` landmarks), the largest extent
    of the region the shapes move (a face even on a whole-body mesh), the neutral's largest
    extent."""
    v = rig.neutral.detach().double().cpu()
    out = []
    lm = rig.landmarks.get("ibug68")
    if lm is not None and lm.numel() == 68:
        i, j = int(lm[36]), int(lm[45])
        if max(i, j) < len(v):
            out.append((float((v[i] - v[j]).norm()), "between the outer eye corners",
                        EYE_RANGE_M))
    motion = rig.deltas.detach().double().cpu().norm(dim=-1).amax(0)
    top = float(motion.max()) if motion.numel() else 0.0
    if top > 0:
        moved = v[motion > 0.01 * top]
        out.append((float((moved.amax(0) - moved.amin(0)).max()), "across", FACE_RANGE_M))
    if len(v):
        out.append((float((v.amax(0) - v.amin(0)).max()), "across", FACE_RANGE_M))
    return [m for m in out if m[0] > 0 and np.isfinite(m[0])]


def check_units(where, rig: BlendshapeRig, *, warn: bool = True) -> str | None:
    """Whether the face's size is a human face's in the units the rig declares (``rig.units``,
    ``"m"``, ``"cm"`` or ``"mm"``; ``"unknown"`` is not checked).

    Measured, most trusted first: the outer-eye-corner distance where the rig has ``ibug68``
    landmarks (plausible 4-25 cm), the largest extent of the region the shapes move and the
    neutral's largest extent (plausible 5-80 cm: a face region to a whole head, a
    whole-body avatar's face). The declared unit is fine when any measure is plausible in it.
    Otherwise, where another of m / cm / mm makes one plausible, one ``UserWarning`` (when
    ``warn``) names it and ``units=`` / ``--units`` to declare it. A face that no unit makes
    plausible (a toy or non-human mesh) is not warned of. Positions are never rescaled: units
    are a label.

    Returns:
        the warning's text, or ``None`` when the size is plausible (or cannot be judged).
    """
    declared = rig.units
    if declared not in _METRES:
        return None
    measures = _face_measures(rig)

    def fits(size, rng, unit):
        return rng[0] <= size * _METRES[unit] <= rng[1]

    if not measures or any(fits(s, rng, declared) for s, _, rng in measures):
        return None
    for size, what, rng in measures:
        cands = [u for u in _METRES if u != declared and fits(size, rng, u)]
        if cands:
            best = min(cands, key=lambda u: abs(np.log(size * _METRES[u] / rng[2])))
            msg = (f"{where}: the face measures {size:.3g} {declared} {what} in its declared "
                   f"units ({declared}); it looks like {_UNIT_WORDS[best]}: load it with "
                   f"units={best!r} (CLI: --units {best})")
            if warn:
                warnings.warn(msg, UserWarning, stacklevel=3)
            return msg
    return None


def check_range(where, rig: BlendshapeRig, dtype) -> None:
    """Eq (9) divides by ``s^2``, the shapes' mean squared displacement, kept in the rig's
    dtype: where it overflows (float16 past about 37 units of motion, float32 past about
    1e19) or underflows to 0, every fit returns zeros. Say so here, naming the fix."""
    if not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating-point dtype, got {dtype}")
    info = torch.finfo(dtype)
    d = rig.deltas.detach().double()
    s2 = float(d.square().sum() / (rig.num_vertices * rig.num_shapes))
    big = max(float(rig.neutral.abs().max()), float(d.abs().max()))
    if big >= info.max / 16 or s2 * 16 >= info.max:
        raise ValueError(
            f"{where}: positions and motions up to {big:.3g} (mean squared motion {s2:.3g}) "
            f"are too large for {dtype} (largest {info.max:.3g}): rescale the rig (other "
            "units) or load it as torch.float32 / torch.float64"
        )
    if 0 < s2 and s2 < info.tiny * 16:
        raise ValueError(
            f"{where}: the shapes' mean squared motion {s2:.3g} underflows {dtype}: rescale "
            "the rig (other units) or load it as torch.float64"
        )


def warn_zero_shapes(where, rig: BlendshapeRig) -> None:
    """Warn of shapes that move no vertex (they can only fit to 0)."""
    flat = rig.deltas.detach().reshape(rig.num_shapes, -1)
    scale = float(flat.abs().max()) or 1.0
    zero = [rig.names[i] for i in range(rig.num_shapes)
            if float(flat[i].abs().max()) <= 1e-7 * scale]
    if zero:
        shown = ", ".join(zero[:8]) + (f" and {len(zero) - 8} more" if len(zero) > 8 else "")
        warnings.warn(
            f"{where}: {len(zero)} shape(s) do not move any vertex ({shown}); they can never "
            "be told apart from the neutral and fit to 0", UserWarning, stacklevel=3)


def check_vertex_order(neutral, faces, vertices, *, name="shape") -> float:
    """How far ``vertices`` is from sharing the neutral's vertex order: the median, over the
    triangles' edges, of ``|length / neutral length - 1|`` (a blendshape leaves most edges
    as they are: below 0.1 on every ICT shape; noise of 1 % of the ICT face's size gives
    about 0.8, of 1.3 % about 3; a scrambled order gives about 30).

    Raises:
        ValueError: (``name`` in the message) when that median is above 5.
    """
    v0 = np.asarray(neutral, np.float64)
    v1 = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if f.size == 0 or len(v0) != len(v1):
        return 0.0
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    rng = np.random.default_rng(0)
    if len(e) > 200_000:
        e = e[rng.choice(len(e), 200_000, replace=False)]
    l0 = np.linalg.norm(v0[e[:, 0]] - v0[e[:, 1]], axis=1)
    l1 = np.linalg.norm(v1[e[:, 0]] - v1[e[:, 1]], axis=1)
    ok = l0 > 0
    if not ok.any():
        return 0.0
    change = float(np.median(np.abs(l1[ok] / l0[ok] - 1.0)))
    if change > 5.0:
        raise ValueError(
            f"{name}: its vertices are in another order than the neutral's (the triangles' "
            f"edges change length by {change:.0%} at the median; a blendshape moves few of "
            "them): export it with the neutral's vertex order"
        )
    return change


def numeric_array(p, item, a, kinds="fiu") -> np.ndarray:
    """``a`` as an array of one of the dtype ``kinds`` (``ValueError`` naming ``p`` and ``item``
    otherwise)."""
    a = np.asarray(a)
    if a.dtype.kind not in kinds:
        raise ValueError(f"{p}: {item} must be numeric, got dtype {a.dtype}")
    return a


def vertex_index_array(p, item, a) -> np.ndarray:
    """``a`` as int64 vertex indices: whole numbers >= 0 (range against a mesh is the rig's
    check)."""
    a = numeric_array(p, item, a)
    if a.dtype.kind == "f":
        if not np.isfinite(a).all() or not np.array_equal(a, np.round(a)):
            raise ValueError(f"{p}: {item} must be integer vertex indices")
    if a.size and (a.min() < 0 or a.max() > np.iinfo(np.int64).max // 2):
        raise ValueError(f"{p}: {item} must be vertex indices >= 0")
    return a.astype(np.int64)


def build_rig(p, neutral, deltas, faces, names, landmarks, units,
              identity_modes=None) -> BlendshapeRig:
    """The rig of arrays a loader read from ``p``, checked (float64 while checking; every
    problem one ``ValueError`` that names ``p``)."""
    neutral = numeric_array(p, "neutral", neutral)
    deltas = numeric_array(p, "deltas", deltas)
    if neutral.ndim != 2 or neutral.shape[-1] != 3:
        raise ValueError(f"{p}: neutral must be (V, 3), got {neutral.shape}")
    if deltas.ndim != 3 or deltas.shape[1:] != neutral.shape:
        raise ValueError(
            f"{p}: deltas must be (N, V, 3) with V = {neutral.shape[0]}, got {deltas.shape} "
            "(topology mismatch between the neutral and the shapes?)"
        )
    if faces is not None:
        faces = vertex_index_array(p, "faces", faces)
        if faces.ndim != 2 or faces.shape[-1] != 3:
            raise ValueError(f"{p}: faces must be (F, 3) triangles, got {faces.shape}")
    if identity_modes is not None:
        identity_modes = numeric_array(p, "identity_modes", identity_modes)
        if identity_modes.ndim != 3 or identity_modes.shape[1:] != neutral.shape:
            raise ValueError(f"{p}: identity_modes must be (C, V, 3) with V = "
                             f"{neutral.shape[0]}, got {identity_modes.shape}")
        # an empty (0, V, 3) array (ict_head.npz) is a rig without modes
        identity_modes = (torch.from_numpy(identity_modes.astype(np.float64))
                          if identity_modes.shape[0] else None)
    lms = {}
    for k, v in landmarks.items():
        v = vertex_index_array(p, f"landmarks {k!r}", v)
        if v.ndim != 1:
            raise ValueError(f"{p}: landmarks {k!r} must be a 1-D list of vertex indices, "
                             f"got shape {v.shape}")
        lms[k] = torch.from_numpy(v)
    # float64 while checking: float16 and float32 files are checked for what they hold, not
    # for what a cast would make of them (load_rig casts to the dtype asked for)
    try:
        return BlendshapeRig(
            torch.from_numpy(neutral.astype(np.float64)),
            torch.from_numpy(deltas.astype(np.float64)),
            None if faces is None else torch.from_numpy(faces),
            names,
            lms,
            units,
            identity_modes,
        )
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None
