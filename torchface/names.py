r"""Shape names across rigs: ARKit blendshape names <-> FACS Action Units.

Rigs name the same movement differently: Apple's ARKit (``eyeBlinkLeft``, ``jawOpen``), the
ICT FaceKit's ARKit-style names with sides as suffixes (``eyeBlink_L``), Blender exports
(``eyeBlink.L``, ``EyeBlinkLeft``), and FACS Action Units (``AU45L``, ``AU26``; the built-in
rig). This module parses all of these into one *concept*, a FACS code with an optional side,
so weights solved on one rig drive another rig's shapes:

>>> from torchface.names import convert_weights
>>> w, names = convert_weights([[1.0, 0.5]], ["eyeBlink_L", "jawOpen"], "facs")
>>> dict(zip(names, w[0].tolist()))["AU45L"], dict(zip(names, w[0].tolist()))["AU26"]
(1.0, 0.5)

Sides are the subject's own (``Left`` / ``_L`` / ``L`` move the subject's left, ``+x`` on the
ICT rig), in both vocabularies. Where one side has a sided name and the other not (ARKit's
single ``browInnerUp`` against ``AU1L`` / ``AU1R``; ``AU24`` against ``mouthPressLeft`` /
``Right``), the unsided weight drives both sides, and both sides are averaged into the
unsided one.

The ARKit -> FACS table (:data:`ARKIT_TO_FACS`) follows the FACS manual's muscle
descriptions: ``jawOpen`` is AU26 (Jaw Drop; AU27 Mouth Stretch, its wide form, drives it
too), ``mouthUpperUp`` AU10 (Upper Lip Raiser), ``cheekPuff`` AU34, ``tongueOut`` AU19 (Tongue
Show). Eye turns are per eye: AU61 (eyes turn left) is the left eye looking out and the right
eye looking in, AU62 the mirror, AU63 up, AU64 down. ARKit shapes without a FACS Action Unit
(``mouthClose``, a corrective; ``mouthLeft`` / ``mouthRight``; ``mouthShrugUpper``) map to
nothing; FACS units without an ARKit shape (AU23, AU25, AU38) likewise.

The map between two name lists is linear (:func:`name_map`, a ``(M, N)`` matrix): each
target shape takes the mean of the source shapes of its concept, so it is batched, works on
any device and dtype and keeps weights in ``[0, 1]``.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = [
    "ARKIT_SHAPES",
    "ARKIT_TO_FACS",
    "FACS_UNITS",
    "parse_name",
    "concept",
    "arkit_key",
    "arkit_name",
    "facs_name",
    "name_map",
    "convert_weights",
]

#: The 52 ARKit blendshapes (``ARFaceAnchor.BlendShapeLocation`` names), in Apple's order.
ARKIT_SHAPES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight",
    "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight", "eyeWideRight", "jawForward",
    "jawLeft", "jawRight", "jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft",
    "mouthRight", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft",
    "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
    "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft",
    "noseSneerRight", "tongueOut",
)

#: ARKit base name (side removed) -> FACS code, for the shapes whose side carries over
#: (``eyeBlinkLeft`` -> ``AU45L``). Eye turns are in :data:`_EYE_LOOK` (the side decides the
#: unit). ``None``: no FACS Action Unit.
ARKIT_TO_FACS: dict[str, str | None] = {
    "browDown": "AU4", "browInnerUp": "AU1", "browOuterUp": "AU2",
    "cheekPuff": "AU34", "cheekSquint": "AU6",
    "eyeBlink": "AU45", "eyeSquint": "AU7", "eyeWide": "AU5",
    "jawForward": "AU29", "jawOpen": "AU26", "jawLeft": "AU30L", "jawRight": "AU30R",
    "mouthClose": None, "mouthLeft": None, "mouthRight": None, "mouthShrugUpper": None,
    "mouthFunnel": "AU22", "mouthPucker": "AU18", "mouthSmile": "AU12", "mouthFrown": "AU15",
    "mouthDimple": "AU14", "mouthStretch": "AU20", "mouthRollLower": "AU28",
    "mouthRollUpper": "AU28", "mouthShrugLower": "AU17", "mouthPress": "AU24",
    "mouthLowerDown": "AU16", "mouthUpperUp": "AU10", "noseSneer": "AU9", "tongueOut": "AU19",
}

#: (ARKit eye-look base, side) -> FACS code and side: the unit depends on which eye
_EYE_LOOK: dict[tuple[str, str], tuple[str, str]] = {
    ("eyeLookOut", "L"): ("AU61", "L"), ("eyeLookIn", "R"): ("AU61", "R"),
    ("eyeLookIn", "L"): ("AU62", "L"), ("eyeLookOut", "R"): ("AU62", "R"),
    ("eyeLookUp", "L"): ("AU63", "L"), ("eyeLookUp", "R"): ("AU63", "R"),
    ("eyeLookDown", "L"): ("AU64", "L"), ("eyeLookDown", "R"): ("AU64", "R"),
}

#: FACS codes that also drive an ARKit shape they are not the primary unit of
_FACS_ALIASES = {"AU27": "AU26"}

_ARKIT_BASES = {
    re.sub(r"(Left|Right)$", "", n) for n in ARKIT_SHAPES
} | set(ARKIT_TO_FACS)
_ARKIT_LOWER = {b.lower(): b for b in _ARKIT_BASES}
_SIDE_SUFFIX = re.compile(r"^(?P<base>.*?)(?:[_.\-\s]?(?P<side>Left|Right|L|R|left|right))$")
_FACS_RE = re.compile(r"^AU[_\s]?(?P<num>\d{1,2})[_.\s]?(?P<side>Left|Right|L|R)?$", re.I)


def _side(text: str | None) -> str | None:
    if not text:
        return None
    return "L" if text[0].upper() == "L" else "R"


def parse_name(name: str) -> tuple[str, str, str | None] | None:
    """Parse a shape name into ``(vocabulary, base, side)``.

    ``vocabulary`` is ``"arkit"`` (``base`` the ARKit base name, e.g. ``"eyeBlink"``) or
    ``"facs"`` (``base`` the code, e.g. ``"AU12"``); ``side`` is ``"L"``, ``"R"`` or ``None``.
    Case and side spelling are free: ``eyeBlink_L``, ``EyeBlinkLeft``, ``eyeBlink.L``,
    ``AU12L``, ``au12_left``, and so are exporters' prefixes (``blendShape1.jawOpen``,
    ``Face:jawOpen``, ``BS_jawOpen``). Returns ``None`` for a name in neither vocabulary.
    """
    n = str(name).strip()
    # exporters' prefixes: Maya's ``blendShape1.``, ``Face:``, ``mesh|``, ``BS_``
    tails = [n] + [n.rsplit(sep, 1)[1] for sep in (".", ":", "|", "/") if sep in n]
    for tail in tails:
        parsed = _parse_bare(tail)
        m = _PREFIX.match(tail) if parsed is None else None
        if m:
            parsed = _parse_bare(m["rest"])
        if parsed is not None:
            return parsed
    return None


_PREFIX = re.compile(r"^(?:bs|blendshape|shape|morph|target)[_\-]?\d*[_\-.]?(?P<rest>.+)$", re.I)


def _parse_bare(n: str) -> tuple[str, str, str | None] | None:
    m = _FACS_RE.match(n)
    if m:
        return "facs", f"AU{int(m['num'])}", _side(m["side"])
    if n.lower() in _ARKIT_LOWER:
        return "arkit", _ARKIT_LOWER[n.lower()], None
    m = _SIDE_SUFFIX.match(n)
    if m and m["base"].lower() in _ARKIT_LOWER:
        base = _ARKIT_LOWER[m["base"].lower()]
        return "arkit", base, _side(m["side"])
    return None


def arkit_key(name: str) -> tuple[str, str | None] | None:
    """``(base, side)`` of an ARKit-style name, the same for every spelling of one shape,
    or ``None`` for a name that is not one.

    >>> arkit_key("eyeBlink_L"), arkit_key("blendShape1.EyeBlinkLeft"), arkit_key("AU45L")
    (('eyeBlink', 'L'), ('eyeBlink', 'L'), None)
    """
    p = parse_name(name)
    return None if p is None or p[0] != "arkit" else (p[1], p[2])


def concept(name: str) -> tuple[str, str | None] | None:
    """The FACS concept ``(code, side)`` of a shape name in either vocabulary, or ``None``.

    >>> concept("eyeBlink_L"), concept("AU12R"), concept("browInnerUp"), concept("mouthClose")
    (('AU45', 'L'), ('AU12', 'R'), ('AU1', None), None)
    """
    p = parse_name(name)
    if p is None:
        return None
    vocab, base, side = p
    if vocab == "facs":
        return base, side
    if (base, side) in _EYE_LOOK:
        return _EYE_LOOK[(base, side)]
    code = ARKIT_TO_FACS.get(base)
    if code is None:
        return None
    if code.endswith(("L", "R")) and code[-2].isdigit():  # jawLeft -> AU30L: side in the code
        return code[:-1], code[-1]
    return code, side


def arkit_name(name: str) -> str | None:
    """The ARKit spelling (Apple's, e.g. ``eyeBlinkLeft``) of an ARKit-style name, or ``None``.

    >>> arkit_name("eyeBlink_L"), arkit_name("JawOpen"), arkit_name("AU12")
    ('eyeBlinkLeft', 'jawOpen', None)
    """
    p = parse_name(name)
    if p is None or p[0] != "arkit":
        return None
    _, base, side = p
    full = base + {"L": "Left", "R": "Right", None: ""}[side]
    return full if full in ARKIT_SHAPES else None


def facs_name(name: str) -> str | None:
    """The FACS name (``AU45L``) of a shape name in either vocabulary, or ``None``."""
    c = concept(name)
    return None if c is None else c[0] + (c[1] or "")


def _facs_units() -> tuple[str, ...]:
    seen: list[str] = []
    for n in ARKIT_SHAPES:
        f = facs_name(n)
        if f is not None and f not in seen:
            seen.append(f)
    return tuple(sorted(seen, key=lambda s: (int(re.sub(r"\D", "", s)), s)))


#: The FACS units the ARKit shapes map to (sided where ARKit is: ``AU1``, ``AU2L``, ...).
FACS_UNITS: tuple[str, ...] = _facs_units()


def _target_names(to) -> list[str]:
    if isinstance(to, str):
        if to == "arkit":
            return list(ARKIT_SHAPES)
        if to == "facs":
            return list(FACS_UNITS)
        raise ValueError(f"names must be 'arkit', 'facs' or a list of shape names, got {to!r}")
    return [str(n) for n in to]


def name_map(from_names: Sequence[str], to_names, *, dtype=torch.float32,
             device=None) -> Tensor:
    """The linear map from one rig's shape weights to another's: ``w_to = M @ w_from``.

    Each target shape takes the mean of the source shapes with its concept (:func:`concept`);
    an unsided concept on one side matches both sided ones on the other (``browInnerUp`` <->
    ``AU1L``, ``AU1R``). ``AU27`` (Mouth Stretch) drives ``jawOpen`` where the target has no
    ``AU27``. Names with no counterpart give an all-zero row (target) or column (source).

    Args:
        from_names: the ``N`` source shape names.
        to_names: the ``M`` target names, or ``"arkit"`` (:data:`ARKIT_SHAPES`) / ``"facs"``
            (:data:`FACS_UNITS`).

    Returns:
        ``(M, N)`` tensor, each row summing to 1 or 0.
    """
    src = [concept(n) for n in from_names]
    dst_names = _target_names(to_names)
    dst = [concept(n) for n in dst_names]
    dst_codes = {c[0] for c in dst if c is not None}
    M = torch.zeros(len(dst), len(src), dtype=torch.float64)
    for i, (dn, d) in enumerate(zip(dst_names, dst, strict=True)):
        if d is None:
            # no FACS concept (mouthClose): the same ARKit name still matches itself
            a = arkit_name(dn)
            hits = [j for j, s in enumerate(from_names) if a is not None and arkit_name(s) == a]
        else:
            hits = []
            for j, s in enumerate(src):
                if s is None:
                    continue
                code = s[0]
                if code not in dst_codes and _FACS_ALIASES.get(code) == d[0]:
                    code = d[0]
                if code != d[0]:
                    continue
                if d[1] is None or s[1] is None or d[1] == s[1]:
                    hits.append(j)
            # a sided target with a sided and an unsided source: take the sided one
            if d[1] is not None and any(src[j][1] == d[1] for j in hits):
                hits = [j for j in hits if src[j][1] == d[1]]
        for j in hits:
            M[i, j] = 1.0 / len(hits)
    return M.to(dtype=dtype, device=device)


def convert_weights(weights, from_names: Sequence[str], to_names="arkit"):
    """Weights solved on one rig, re-expressed in another rig's (or vocabulary's) names.

    Args:
        weights: ``(..., N)`` weights in the order of ``from_names`` (tensor or array).
        from_names: the ``N`` shape names of the rig that solved them.
        to_names: ``"arkit"``, ``"facs"`` or the target rig's ``M`` names.

    Returns:
        ``(weights (..., M), names)``: a tensor on the input's device and dtype (float32 for
        non-float input) and the target names.

    Raises:
        ValueError: ``weights``' last axis is not ``len(from_names)``; none of the source
            names is understood (ARKit- or FACS-style); an unknown ``to_names`` keyword.
    """
    w = torch.as_tensor(weights)
    if not w.is_floating_point():
        w = w.float()
    names = list(from_names)
    if w.ndim == 0 or w.shape[-1] != len(names):
        raise ValueError(
            f"weights must be (..., N) with N = {len(names)} names, got {tuple(w.shape)}"
        )
    if names and all(concept(n) is None and arkit_name(n) is None for n in names):
        raise ValueError(
            f"none of the shape names is an ARKit or FACS name (e.g. {names[:3]}): "
            "cannot map them"
        )
    dst = _target_names(to_names)
    M = name_map(names, dst, dtype=w.dtype, device=w.device)
    return w @ M.T, dst
