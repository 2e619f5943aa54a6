"""What every rig loader checks, and the one constructor they all end in.

:func:`build_rig` turns the arrays a loader read into a :class:`BlendshapeRig` after checking
dtypes (numbers only), shapes, index ranges, the landmark sets (:func:`check_landmarks`: ids in
range, ``ibug68`` with its 68 points, as ``track`` and ``fit`` need them) and what the rig
itself refuses (NaN/Inf, copies of the neutral), each problem one ``ValueError`` naming the
file; :func:`check_range` and :func:`warn_zero_shapes` look at the rig built, for the dtype
asked for; :func:`check_vertex_order` catches a shape file whose vertices are in another order
than the neutral's; :func:`check_units` warns of a face whose size is far from a human face's
in the units it declares.

Memory: every reader sizes a rig from what its file declares (``.npz`` member headers, glTF
accessor counts and buffer lengths, OBJ vertex counts) before it decompresses or parses the
data, and refuses one larger than :func:`rig_byte_cap` (:data:`MAX_RIG_BYTES`, 1 GiB, or
``$TORCHFACE_MAX_RIG_MB``, or ``load_rig(max_mb=...)``) with one ``ValueError``
(:func:`too_large`). The arrays are kept in the dtype they were read in and checked shape by
shape (:func:`shape_chunks`), so a float32 rig loads in about its own size plus a fraction.
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np
import torch

from torchface.core.rig import BlendshapeRig

__all__ = [
    "LANDMARK_SET_SIZES",
    "MAX_RIG_BYTES",
    "MAX_RIG_ENV",
    "RAISE_HINT",
    "UNITS",
    "ShapeStack",
    "build_rig",
    "check_landmarks",
    "check_range",
    "check_units",
    "check_vertex_order",
    "landmark_count_problem",
    "mb_text",
    "mb_to_bytes",
    "numeric_array",
    "rig_byte_cap",
    "shape_chunks",
    "shape_peaks",
    "square_sum",
    "storage_dtype",
    "too_large",
    "vertex_index_array",
    "vertex_motion",
    "warn_zero_shapes",
]

#: a rig whose arrays would take more memory than this (as the file declares them, before
#: anything is decompressed or parsed) is refused: the ICT head with 53 shapes is 17 MB, a
#: 300,000-vertex mesh with 300 shapes about 1 GB in float32. Raised (or lowered) by
#: :data:`MAX_RIG_ENV` and by ``load_rig(max_mb=...)`` / ``--max-rig-mb``.
MAX_RIG_BYTES = 1 << 30

#: the environment variable that overrides :data:`MAX_RIG_BYTES`: a positive number of MB
MAX_RIG_ENV = "TORCHFACE_MAX_RIG_MB"

#: what a "too large" message says to do about it
RAISE_HINT = f"raise it with {MAX_RIG_ENV}, --max-rig-mb or load_rig(max_mb=...)"

#: landmark sets whose name is a landmark scheme: the vertex count ``track`` and ``fit`` need
#: (``mediapipe478``'s 10 iris points have no vertex: its set holds the 468 of the face mesh)
LANDMARK_SET_SIZES = {"ibug68": 68, "mediapipe468": 468, "mediapipe478": 468}


def mb_to_bytes(value, what: str = "max_mb") -> int:
    """``value`` MB (2**20 bytes) as bytes: a positive finite number (``ValueError`` naming
    ``what`` otherwise)."""
    try:
        mb = float(value) if not isinstance(value, bool) else float("nan")
    except (TypeError, ValueError):
        mb = float("nan")
    if not (math.isfinite(mb) and mb > 0):
        raise ValueError(f"{what} must be a positive number of MB, got {value!r}")
    return max(1, int(mb * 2**20))


def rig_byte_cap(max_bytes: int | None = None, default: int | None = None) -> int:
    """The most bytes a rig is read up to: ``max_bytes`` when given (``load_rig(max_mb=...)``),
    else ``$TORCHFACE_MAX_RIG_MB`` when set, else ``default`` (:data:`MAX_RIG_BYTES`).

    Raises:
        ValueError: ``$TORCHFACE_MAX_RIG_MB`` is not a positive number.
    """
    if max_bytes is not None:
        return int(max_bytes)
    env = os.environ.get(MAX_RIG_ENV, "").strip()
    if env:
        return mb_to_bytes(env, f"the environment variable {MAX_RIG_ENV}")
    return MAX_RIG_BYTES if default is None else int(default)


def mb_text(n: float) -> str:
    """``n`` bytes in MB as a message says it: ``"1298"``, ``"0.22"``, ``"0.01"``."""
    v = n / 2**20
    if v >= 1:
        return f"{v:.0f}"
    return f"{v:.2f}".rstrip("0").rstrip(".") if v >= 0.01 else f"{v:.1g}"


def too_large(p, what: str, nbytes: float, cap: int, after: str = "") -> ValueError:
    """The one error of a rig larger than the cap: ``"{p}: {what} {N} MB{after}, more than
    the {cap} MB a rig is read up to (raise it with ...)"``."""
    return ValueError(f"{p}: {what} {mb_text(nbytes)} MB{after}, more than the "
                      f"{mb_text(cap)} MB a rig is read up to ({RAISE_HINT})")


def storage_dtype(dtype) -> np.dtype:
    """The dtype a reader that converts (OBJ text, glTF) fills the shapes in for a rig asked
    for in ``dtype``: float64 for float64, else float32."""
    return np.dtype(np.float64 if dtype == torch.float64 else np.float32)


class ShapeStack:
    """``(N, V, 3)`` shapes filled one by one (:meth:`put`) in a float dtype
    (:func:`storage_dtype`), without a float64 copy of the whole; a value the dtype cannot
    hold turns it into float64, so :func:`check_range` still names it."""

    def __init__(self, n: int, v: int, dtype):
        self.array = np.zeros((n, v, 3), dtype)

    @property
    def dtype(self) -> np.dtype:
        return self.array.dtype

    def fit(self, x) -> None:
        """Make room (float64) for the values of ``x`` where the dtype cannot hold them."""
        if self.array.dtype != np.float64 and np.size(x):
            m = float(np.abs(x).max())
            if math.isfinite(m) and m >= float(np.finfo(self.array.dtype).max) / 2:
                self.array = self.array.astype(np.float64)

    def cast(self, x) -> np.ndarray:
        """``x`` (e.g. the neutral) in the stack's dtype (made float64 first if needed)."""
        self.fit(x)
        return np.asarray(x, self.array.dtype)

    def put(self, index, x) -> None:
        self.fit(x)
        self.array[index] = x


def shape_chunks(deltas, elems: int = 1 << 20):
    """``deltas[i:j]`` blocks of whole shapes of about ``elems`` numbers each: what a check
    needs to see in float64 without a float64 copy of every shape at once."""
    n = int(deltas.shape[0])
    per = max(1, int(np.prod(deltas.shape[1:])))
    k = max(1, elems // per)
    for i in range(0, n, k):
        yield deltas[i:i + k]


# The passes over the deltas below reuse one scratch buffer (a new one per block would cost
# its page faults every time: more than the arithmetic).

def shape_peaks(deltas) -> torch.Tensor:
    """``(N,)`` float64: each shape's largest ``|delta|`` (NaN or Inf where the shape has a
    NaN or an Inf), computed block by block in the deltas' own dtype (exact)."""
    n = deltas.shape[0]
    out = torch.zeros(n, dtype=torch.float64, device=deltas.device)
    if not n or not deltas[0].numel():
        return out
    buf, i = None, 0
    for c in shape_chunks(deltas):
        flat = c.reshape(c.shape[0], -1)
        if buf is None:
            buf = torch.empty_like(flat)
        b = buf[:len(flat)]
        torch.abs(flat, out=b)
        out[i:i + len(flat)] = b.amax(1)
        i += len(flat)
    return out


def square_sum(deltas) -> float:
    """``sum(deltas ** 2)`` in float64, block by block."""
    total, buf = 0.0, None
    for c in shape_chunks(deltas):
        flat = c.reshape(-1)
        if buf is None:
            buf = torch.empty(flat.numel(), dtype=torch.float64, device=deltas.device)
        b = buf[:flat.numel()]
        b.copy_(flat)
        total += float(torch.dot(b, b))
    return total


def vertex_motion(deltas) -> torch.Tensor:
    """``(V,)`` float64: each vertex's largest displacement over the shapes, block by block."""
    motion = torch.zeros(deltas.shape[1], dtype=torch.float64, device=deltas.device)
    buf = norms = None
    for c in shape_chunks(deltas):
        if buf is None:
            buf = torch.empty(c.shape, dtype=torch.float64, device=deltas.device)
            norms = torch.empty(c.shape[:2], dtype=torch.float64, device=deltas.device)
        b, nb = buf[:len(c)], norms[:len(c)]
        b.copy_(c)
        torch.linalg.vector_norm(b, dim=-1, out=nb)
        torch.maximum(motion, nb.amax(0), out=motion)
    return motion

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
    motion = vertex_motion(rig.deltas.detach()).cpu()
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
    # shape by shape in float64: no float64 copy of all the deltas
    d = rig.deltas.detach()
    big = max(float(rig.neutral.detach().abs().max()), float(shape_peaks(d).max()))
    s2 = square_sum(d) / (rig.num_vertices * rig.num_shapes)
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
    peaks = shape_peaks(rig.deltas.detach()).cpu()
    scale = float(peaks.max()) or 1.0
    zero = [rig.names[i] for i in range(rig.num_shapes) if float(peaks[i]) <= 1e-7 * scale]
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


def landmark_count_problem(name: str, count: int) -> str | None:
    """What ``track`` and ``fit`` say of a landmark set ``name`` of ``count`` vertex ids
    (``"the rig's 'ibug68' landmarks have 10 entries, expected 68"``), or ``None`` when the
    count is right or the name is no landmark scheme (:data:`LANDMARK_SET_SIZES`)."""
    want = LANDMARK_SET_SIZES.get(name)
    if want is None or count == want:
        return None
    return f"the rig's {name!r} landmarks have {count} entries, expected {want}"


def check_landmarks(p, landmarks, num_vertices: int) -> dict[str, np.ndarray]:
    """The landmark sets of a rig read from ``p``, checked: each a 1-D list of vertex ids
    inside ``0..num_vertices - 1``, and a set named as a landmark scheme (``ibug68``,
    ``mediapipe468``, ``mediapipe478``) with the number of points ``track`` and ``fit`` need
    (:func:`landmark_count_problem`). Sets of other names are kept as they are.

    Raises:
        ValueError: naming ``p``, the set and (ids out of range) the first bad id and the
            vertex count.
    """
    out = {}
    for k, v in landmarks.items():
        v = vertex_index_array(p, f"landmarks {k!r}", v)
        if v.ndim != 1:
            raise ValueError(f"{p}: landmarks {k!r} must be a 1-D list of vertex indices, "
                             f"got shape {v.shape}")
        bad = np.flatnonzero(v >= num_vertices)
        if bad.size:
            j = int(bad[0])
            raise ValueError(
                f"{p}: landmarks {k!r} index vertices outside 0..{num_vertices - 1}: entry {j} "
                f"is vertex {int(v[j])}, and the rig has {num_vertices} vertices"
            )
        problem = landmark_count_problem(str(k), int(v.size))
        if problem is not None:
            raise ValueError(
                f"{p}: {problem} (the scheme's points in its order, as track and fit use "
                "them; give another set another name)"
            )
        out[k] = v
    return out


#: float dtypes a rig keeps as read (others become float64)
_KEPT = (np.dtype(np.float16), np.dtype(np.float32), np.dtype(np.float64))


def _as_float(a: np.ndarray) -> np.ndarray:
    """``a`` in a float dtype torch takes, copied only where it must be: float16/32/64 as they
    are (native byte order, C order), small integers as float32, other numbers as float64."""
    if a.dtype.kind == "f":
        dt = a.dtype.newbyteorder("=")
        if dt not in _KEPT:
            dt = np.dtype(np.float64)
    else:
        dt = np.dtype(np.float32 if a.dtype.itemsize <= 2 else np.float64)
    a = np.ascontiguousarray(a, dtype=dt)
    return a if a.flags.writeable else a.copy()


def build_rig(p, neutral, deltas, faces, names, landmarks, units,
              identity_modes=None) -> BlendshapeRig:
    """The rig of arrays a loader read from ``p``, checked (every problem one ``ValueError``
    that names ``p``).

    The float arrays are kept in the dtype they were read in (float16, float32 or float64;
    others become float64; neutral and deltas share the wider of theirs), so the rig costs no
    copy of its deltas: :func:`~torchface.io.rigs.load_rig` checks what they hold
    (:func:`check_range`, shape by shape in float64) before it casts them to the dtype asked
    for."""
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
        identity_modes = (torch.from_numpy(_as_float(identity_modes))
                          if identity_modes.shape[0] else None)
    lms = {k: torch.from_numpy(v)
           for k, v in check_landmarks(p, landmarks, neutral.shape[0]).items()}
    neutral, deltas = _as_float(neutral), _as_float(deltas)
    common = np.result_type(neutral.dtype, deltas.dtype)
    neutral = torch.from_numpy(neutral.astype(common, copy=False))
    deltas = torch.from_numpy(deltas.astype(common, copy=False))
    faces = None if faces is None else torch.from_numpy(faces)
    try:
        return BlendshapeRig(neutral, deltas, faces, names, lms, units, identity_modes)
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None
