r"""Driving an avatar from the tracking face's weights.

The video path solves every frame on one face it knows well (the tracking face,
:mod:`torchface.builtin.ict`); an avatar the user brings is then *driven* from those weights,
as MediaPipe, Live Link Face and ARKit do, and as the paper's intermediate model space does
(section III: the expression is solved on one model and carried to another face). Three ways,
chosen per avatar by :func:`plan_drive`:

* ``"names"``: the avatar has ARKit shapes (``eyeBlinkLeft``, ``eyeBlink_L``, ``EyeBlinkLeft``,
  ``blendShape1.jawOpen``, any case): each takes the tracking face's shape of the same ARKit
  name (an unsided one, ``browInnerUp``, the mean of both sides);
* ``"facs"``: the avatar names FACS Action Units (``AU12L``; the built-in rig): the map of
  :func:`torchface.names.name_map`;
* ``"transfer"``: any other avatar. The tracking face's neutral is registered onto the
  avatar's (landmark-guided non-rigid ICP, :func:`~torchface.retarget.registration.register`,
  the landmark pairs placed by the landmark network on a render of each face), its shapes are
  transferred onto the avatar's vertices (:meth:`~.intermediate.IntermediateSpace.target_mesh_rig`),
  and each frame's expression, so carried, is fitted with the avatar's own shapes (eq 9 on every
  vertex). The carried expression is linear in the weights, so the whole per-frame fit is one
  small box-QP: ``q = C w`` with ``C`` ``(M, N)`` made once (and cached on disk per avatar).

:class:`AvatarDriver` is the result, an ``nn.Module``: ``driver(weights (..., N)) -> (...,
M)``, batched, on the device and in the dtype of its input; ``driver.pose(pose (..., 6))``
carries the head pose into the avatar's units.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor, nn

from torchface.core.fit import system
from torchface.core.rig import BlendshapeRig
from torchface.core.solvers import solve_box_qp
from torchface.names import arkit_key, name_map

__all__ = ["DRIVE_MODES", "AvatarDriver", "DriveReport", "arkit_map", "plan_drive"]

#: what ``--drive`` / ``plan_drive(mode=...)`` take (``direct``: fit the avatar itself, no
#: driver; the tracker's business)
DRIVE_MODES = ("auto", "names", "facs", "transfer", "direct")

#: eq (9)'s ``lambda`` of the transfer fit: the carried expression is noise-free, so only a
#: small L1 term, against the registration's error spreading onto unrelated shapes
TRANSFER_LAMBDA = 1e-4

#: length units in centimetres (for the pose's translation)
_CM = {"m": 100.0, "cm": 1.0, "mm": 0.1}

DRIVE_VERSION = "drive-v2"


@dataclass
class DriveReport:
    """How an avatar is driven.

    Attributes:
        mode: ``"names"``, ``"facs"`` or ``"transfer"``.
        matched: avatar shape name -> the tracking face's shape names that drive it
            (``names`` / ``facs``; for ``transfer`` every avatar shape is fitted).
        unmatched: avatar shapes nothing drives (they stay at 0).
        unused: tracking-face shapes that drive nothing.
        seconds: time to plan the driver (registration and transfer, or the name map).
        cached: the transfer's matrices came from the disk cache.
    """

    mode: str
    matched: dict[str, list[str]] = field(default_factory=dict)
    unmatched: list[str] = field(default_factory=list)
    unused: list[str] = field(default_factory=list)
    seconds: float = 0.0
    cached: bool = False

    def summary(self) -> str:
        """One line for a log: the mode and what matched."""
        if self.mode == "transfer":
            return (f"transfer (registered onto the avatar, {len(self.unmatched)} of its shapes "
                    f"without motion{', cached' if self.cached else ''})")
        n = len(self.matched)
        text = f"{self.mode}: {n} of {n + len(self.unmatched)} avatar shapes matched"
        if self.unmatched:
            more = ", ..." if len(self.unmatched) > 6 else ""
            text += f" (not: {', '.join(self.unmatched[:6])}{more})"
        return text

    def to_dict(self) -> dict:
        return {"mode": self.mode, "matched": dict(self.matched), "unmatched": list(
            self.unmatched), "unused": list(self.unused), "seconds": float(self.seconds),
            "cached": bool(self.cached)}


class AvatarDriver(nn.Module):
    """Tracking-face weights -> avatar weights (see the module docstring).

    Args:
        mode: ``"names"``, ``"facs"`` or ``"transfer"``.
        avatar: the avatar's rig (``M`` shapes; kept as :attr:`avatar`, its names as
            :attr:`names`).
        source_names: the tracking face's ``N`` shape names.
        matrix: ``(M, N)``: the name map (``names`` / ``facs``) or ``C`` of ``q = -C w + lam``
            (``transfer``).
        gram: ``(M, M)`` the transfer fit's Hessian ``Q`` (``transfer`` only).
        lam: the transfer fit's L1 weight in ``q``.
        scale: avatar length units per tracking-face unit (for :meth:`pose`).
        report: the :class:`DriveReport`.
    """

    def __init__(self, mode: str, avatar: BlendshapeRig, source_names, matrix: Tensor, *,
                 gram=None, lam: float = 0.0, scale: float = 1.0,
                 report: DriveReport | None = None):
        super().__init__()
        if mode not in ("names", "facs", "transfer"):
            raise ValueError(f"unknown drive mode {mode!r}; expected names, facs or transfer")
        self.mode = mode
        self.avatar = avatar
        self.names = [str(n) for n in avatar.names]
        self.source_names = [str(n) for n in source_names]
        m = torch.as_tensor(matrix, dtype=torch.float64)
        if m.shape != (len(self.names), len(self.source_names)):
            raise ValueError(f"matrix must be ({len(self.names)}, {len(self.source_names)}), "
                             f"got {tuple(m.shape)}")
        self.register_buffer("matrix", m)
        self.register_buffer("gram", None if gram is None else
                             torch.as_tensor(gram, dtype=torch.float64))
        if mode == "transfer" and self.gram is None:
            raise ValueError("the transfer mode needs its gram (M, M)")
        self.lam, self.scale = float(lam), float(scale)
        self.report = report or DriveReport(mode)

    @property
    def num_shapes(self) -> int:
        """``M``, the avatar's shapes."""
        return len(self.names)

    def forward(self, weights: Tensor) -> Tensor:
        """``(..., N)`` tracking-face weights -> ``(..., M)`` avatar weights in ``[0, 1]``.

        NaN rows (frames without a face) stay NaN. Differentiable for ``names`` / ``facs``.

        Raises:
            ValueError: the last axis is not ``N``.
        """
        w = torch.as_tensor(weights)
        if not w.is_floating_point():
            w = w.float()
        if w.ndim == 0 or w.shape[-1] != len(self.source_names):
            raise ValueError(f"weights must be (..., {len(self.source_names)}) (the tracking "
                             f"face's shapes), got {tuple(w.shape)}")
        lead = w.shape[:-1]
        flat = w.reshape(-1, w.shape[-1])
        ok = torch.isfinite(flat).all(-1)
        M = self.matrix.to(device=w.device)
        out = torch.full((flat.shape[0], self.num_shapes), float("nan"), dtype=w.dtype,
                         device=w.device)
        if self.mode != "transfer":
            out[ok] = (flat[ok].double() @ M.T).to(w.dtype)
        elif bool(ok.any()):
            q = self.lam - flat[ok].double() @ M.T
            out[ok] = solve_box_qp(self.gram.to(w.device), q, 0.0, 1.0).to(w.dtype)
        return out.reshape(*lead, self.num_shapes)

    def pose(self, pose: Tensor) -> Tensor:
        """``(..., 6)`` head poses ``(rx, ry, rz, tx, ty, tz)`` of the tracking face -> the
        avatar's: the translation in the avatar's units (the rotation is the head's own: an
        avatar faces ``+z`` with ``y`` up, as the tracking face does)."""
        p = torch.as_tensor(pose).clone()
        p[..., 3:] = p[..., 3:] * self.scale
        return p


def arkit_map(from_names, to_names, *, dtype=torch.float64) -> Tensor:
    """``(M, N)``: each target shape takes the source shape(s) of the same ARKit name.

    Names are compared by :func:`torchface.names.arkit_key` (case, side spelling and
    prefixes such as ``blendShape1.`` free). A sided target takes the source of its side (or
    the unsided one); an unsided target (``browInnerUp``) the mean of both sides. Names that
    are not ARKit names give zero rows / columns.
    """
    src = [arkit_key(n) for n in from_names]
    M = torch.zeros(len(to_names), len(src), dtype=dtype)
    for i, n in enumerate(to_names):
        d = arkit_key(n)
        if d is None:
            continue
        hits = [j for j, s in enumerate(src) if s is not None and s[0] == d[0]
                and (d[1] is None or s[1] in (None, d[1]))]
        if d[1] is not None and any(src[j][1] == d[1] for j in hits):
            hits = [j for j in hits if src[j][1] == d[1]]
        for j in hits:
            M[i, j] = 1.0 / len(hits)
    return M


def _name_report(mode, M: Tensor, names, source_names, seconds) -> DriveReport:
    matched = {names[i]: [source_names[j] for j in torch.nonzero(M[i]).flatten().tolist()]
               for i in range(len(names)) if bool(M[i].any())}
    return DriveReport(
        mode, matched, [n for n in names if n not in matched],
        [source_names[j] for j in range(len(source_names)) if not bool(M[:, j].any())],
        seconds)


def _units_cm(rig) -> float | None:
    return _CM.get(getattr(rig, "units", None))


def _scale(tracking: BlendshapeRig, avatar: BlendshapeRig) -> float:
    """Avatar units per tracking unit from the declared units (1 where either is unknown)."""
    a, t = _units_cm(avatar), _units_cm(tracking)
    return 1.0 if a is None or t is None else t / a


def choose_mode(names) -> str:
    """``"names"`` where most of ``names`` are ARKit names, ``"facs"`` where most are FACS
    Action Units, else ``"transfer"``."""
    from torchface.names import parse_name

    parsed = [parse_name(n) for n in names]
    arkit = sum(p is not None and p[0] == "arkit" for p in parsed)
    facs = sum(p is not None and p[0] == "facs" for p in parsed)
    half = max(1, len(names) // 2)
    if arkit >= half and arkit >= facs:
        return "names"
    if facs >= half:
        return "facs"
    return "transfer"


def plan_drive(tracking: BlendshapeRig, avatar: BlendshapeRig, mode: str = "auto", *,
               landmark_pairs=None, cache: bool = True, progress: bool | None = None
               ) -> AvatarDriver:
    """The :class:`AvatarDriver` of ``avatar`` from ``tracking``'s weights.

    Args:
        tracking: the rig the frames are solved on (the tracking face).
        avatar: the rig to drive.
        mode: ``"auto"`` (:func:`choose_mode` of the avatar's names), ``"names"``, ``"facs"``
            or ``"transfer"``.
        landmark_pairs: for ``transfer``, ``(tracking_vertex_ids (K,), avatar_vertex_ids
            (K,))`` of matching points; default the landmark network's points placed on a
            render of each face (:func:`landmark_pairs`).
        cache: keep and reuse the transfer's matrices on disk (``$TORCHFACE_HOME/cache``).
        progress: the registration's progress bars (``None``: only on a terminal).

    Raises:
        ValueError: an unknown mode; ``names`` / ``facs`` where no avatar shape matches;
            ``transfer`` with an avatar without triangles.
    """
    if mode not in DRIVE_MODES or mode == "direct":
        raise ValueError(f"unknown drive mode {mode!r}; expected auto, names, facs or "
                         "transfer")
    t0 = time.perf_counter()
    if mode == "auto":
        mode = choose_mode(avatar.names)
    if mode in ("names", "facs"):
        M = (arkit_map(tracking.names, avatar.names) if mode == "names"
             else name_map(tracking.names, avatar.names, dtype=torch.float64))
        if not bool(M.any()):
            raise ValueError(f"--drive {mode}: none of the avatar's {avatar.num_shapes} shape "
                             f"names (e.g. {avatar.names[:3]}) is an "
                             f"{'ARKit' if mode == 'names' else 'FACS'} name; use --drive "
                             "transfer")
        report = _name_report(mode, M, avatar.names, tracking.names,
                              time.perf_counter() - t0)
        return AvatarDriver(mode, avatar, tracking.names, M,
                            scale=_scale(tracking, avatar), report=report)
    return _plan_transfer(tracking, avatar, landmark_pairs, cache, progress, t0)


def landmark_pairs(tracking: BlendshapeRig, avatar: BlendshapeRig) -> tuple[Tensor, Tensor]:
    """Matching vertices of two faces: where the landmark network puts the same point of its
    scheme on a render of each (:func:`torchface.video.landmarks.schemes.scheme_vertices`; the rigs'
    own ``ibug68`` landmarks where both have them and the models are not installed).

    Returns:
        ``(tracking_ids (K,), avatar_ids (K,))`` int64.

    Raises:
        ValueError: fewer than 20 pairs (the faces do not face the camera the same way: +z,
            y up), or the avatar has no triangles.
    """
    from torchface.video.landmarks.models import landmarker_installed
    from torchface.video.landmarks.schemes import scheme_vertices

    _need_triangles(avatar)
    if landmarker_installed() or "ibug68" not in avatar.landmarks:
        tp, tv = scheme_vertices(tracking, "mediapipe478", method="render")
        ap, av = scheme_vertices(avatar, "mediapipe478", method="render")
        tp, tv, ap, av = (x.cpu().numpy() for x in (tp, tv, ap, av))
        common, ti, ai = np.intersect1d(tp, ap, return_indices=True)
        pairs = (torch.as_tensor(tv[ti]), torch.as_tensor(av[ai]))
    else:
        pairs = (tracking.landmarks["ibug68"].cpu(), avatar.landmarks["ibug68"].cpu())
    if len(pairs[0]) < 20:
        raise ValueError(f"only {len(pairs[0])} landmark pairs between the tracking face and "
                         "the avatar: is the avatar's face towards +z with y up?")
    return pairs[0].long(), pairs[1].long()


def _key(tracking, avatar, pairs) -> str:
    h = hashlib.sha1(DRIVE_VERSION.encode())
    for rig in (tracking, avatar):
        for t in (rig.neutral, rig.deltas, rig.faces):
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
        h.update("\0".join(rig.names).encode())
    for p in pairs:
        h.update(np.asarray(p, np.int64).tobytes())
    return h.hexdigest()[:20]


def _need_triangles(avatar) -> None:
    if avatar.faces.numel() == 0:
        raise ValueError("the avatar has no triangles: it cannot be registered (--drive "
                         "transfer); give it a mesh, or use --drive direct")


def _plan_transfer(tracking, avatar, pairs, cache, progress, t0) -> AvatarDriver:
    from torchface.video.landmarks.schemes import default_cache_dir

    _need_triangles(avatar)
    if pairs is None:
        pairs = landmark_pairs(tracking, avatar)
    t_ids, a_ids = (torch.as_tensor(p).long().cpu() for p in pairs)
    disk = default_cache_dir() / f"drive_{_key(tracking, avatar, (t_ids, a_ids))}.npz"
    found = _read_cached(disk) if cache else None
    C, Q, s = found or _transfer_system(tracking, avatar, t_ids, a_ids, progress)
    if cache and found is None:
        try:
            disk.parent.mkdir(parents=True, exist_ok=True)
            tmp = disk.with_suffix(".tmp.npz")
            np.savez(tmp, C=C.numpy(), Q=Q.numpy(), scale=np.float64(s))
            os.replace(tmp, disk)
        except OSError:  # a read-only home: plan again next time
            pass
    report = DriveReport("transfer", unmatched=_still(avatar), cached=found is not None,
                         seconds=time.perf_counter() - t0)
    return AvatarDriver("transfer", avatar, tracking.names, C, gram=Q, lam=TRANSFER_LAMBDA,
                        scale=s, report=report)


def _read_cached(disk):
    """``(C, Q, scale)`` of a cached transfer, or ``None`` (absent or unreadable)."""
    if not disk.is_file():
        return None
    try:
        with np.load(disk, allow_pickle=False) as z:
            return torch.as_tensor(z["C"]), torch.as_tensor(z["Q"]), float(z["scale"])
    except Exception:  # noqa: BLE001 - a broken cache file is recomputed
        return None


def _transfer_system(tracking, avatar, t_ids, a_ids, progress):
    """``(C (M, N), Q (M, M), scale)``: eq 9 of the avatar's shapes against the tracking face's
    shapes carried onto its vertices (registration, deformation transfer, the map back)."""
    import copy

    from torchface.retarget.intermediate import IntermediateSpace

    src = copy.deepcopy(tracking).cpu().to(torch.float64)
    src.add_landmarks("drive_pairs", t_ids)
    space = IntermediateSpace(src, (avatar.neutral.detach().cpu().double().numpy(),
                                    avatar.faces.cpu().numpy()),
                              landmarks=a_ids.numpy(), landmark_set="drive_pairs",
                              progress=progress)
    carried = space.target_mesh_rig().deltas.detach().double()  # (N, Va, 3), tracking frame
    R = torch.as_tensor(space.rotation, dtype=torch.float64)
    carried = float(space.scale) * carried @ R.T  # the avatar's frame and units
    sysm = system(copy.deepcopy(avatar).cpu().to(torch.float64))
    ns2 = sysm.num_vertices * sysm.s2.double()
    C = 2.0 * (sysm.basis64 @ carried.reshape(len(tracking.names), -1).T) / ns2
    Q = 2.0 * sysm.gram / ns2
    Q = Q + 1e-9 * torch.diagonal(Q).mean() * torch.eye(Q.shape[0], dtype=Q.dtype)
    return C, Q, float(space.scale)


def _still(avatar) -> list[str]:
    """The avatar's shapes that move no vertex (the transfer cannot drive them)."""
    moving = avatar.deltas.detach().abs().flatten(1).amax(1) > 0
    return [n for n, m in zip(avatar.names, moving.tolist(), strict=True) if not m]


def tracking_rigs(spec="ict", *, drive: str = "auto", units: str | None = None,
                  mesh: str | None = None, max_mb: float | None = None
                  ) -> tuple[BlendshapeRig, AvatarDriver | None]:
    """The rig to track on and the driver of the avatar ``spec``, as ``torchface track --rig
    SPEC --drive DRIVE`` uses them.

    ``spec`` ``"ict"`` (the tracking face itself) or ``drive="direct"``: that rig is tracked
    and nothing is driven (``(rig, None)``); any other avatar: the tracking face is tracked
    and the avatar driven from it (:func:`plan_drive`). ``units`` / ``mesh`` / ``max_mb`` are
    the avatar's (:func:`torchface.io.rigs.load_rig`).

    Raises:
        ValueError, FileNotFoundError: what :func:`~torchface.io.rigs.load_rig` and
            :func:`plan_drive` raise.
    """
    from torchface.builtin.ict import TRACKING_FACE
    from torchface.io.rigs import load_rig

    if drive not in DRIVE_MODES:
        raise ValueError(f"unknown drive mode {drive!r}; expected one of {DRIVE_MODES}")
    spec = TRACKING_FACE if spec is None else spec
    if str(spec) == TRACKING_FACE or drive == "direct":
        return load_rig(spec, units=units, mesh=mesh, max_mb=max_mb), None
    tracking = load_rig(TRACKING_FACE)
    avatar = load_rig(spec, units=units, mesh=mesh, max_mb=max_mb)
    if (avatar.names == tracking.names and avatar.num_vertices == tracking.num_vertices
            and torch.equal(avatar.neutral, tracking.neutral)
            and torch.equal(avatar.deltas, tracking.deltas)):
        return tracking, None  # the tracking face's own file
    return tracking, plan_drive(tracking, avatar, drive)
