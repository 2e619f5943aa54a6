r"""A learned read-out: the weights the fit cannot see, read from what the network reports.

The landmark network's points move with brow lowering, cheek puff or a pucker, but not the way
the rig's vertices move, and how they move instead depends on the face's look (measured in
``benchmarks/landmark_signal.py``; docs/tracking.md), so the rig's geometry alone cannot say.

:class:`Readout` is a ridge regression from three things per frame to the rig's weights:

* the fit's **residual**: the network's points minus the fitted face's projected landmark
  vertices (``TrackChunk.fitted``), in units of the frame's inter-ocular distance: what the
  rig's geometry did not explain, with head pose, perspective and the person's shape taken out
  by the fit itself;
* the network's **3D points** (its 468 face points, ``x, y`` and its relative depth),
  similarity-aligned in 3D to a reference face, over the same unit;
* the **fit's weights**.

The first two have the person's neutral taken out: their mean over the frames the neutral was
estimated from (:func:`neutral_reference`, made when the tracker calibrates). It is trained on
renders of a rig's head under random looks, identities, lighting, framing and head motion,
each run through the same network and fit (``benchmarks/train_readout.py``; docs/train-readout.md),
for one rig, one landmark scheme and one landmark network; a file says which in its manifest
(:attr:`Readout.manifest`), and :meth:`Readout.applies_to` refuses a run of another.
:func:`shipped_readout` loads the one shipped with the package: the ICT face rig with the
``mediapipe478`` scheme; its coefficients cover all 53 shapes and it gives the brows, the lids,
``mouthPucker`` and ``mouthFunnel`` (``channels``; the other shapes keep the fit's weights, which
read a real clip's cheeks, jaw and lip corners better); :meth:`Readout.with_channels` widens it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from torchface.video.fitting.readout_reference import (
    ReadoutReference,
    _raw,
    align_3d,
    head_direction,
    neutral_reference,
    pose_correction,
)
from torchface.video.landmarks.schemes import FACE_POINTS

__all__ = ["Readout", "ReadoutReference", "align_3d", "head_direction", "match_channels",
           "neutral_reference", "pose_correction", "readout_features", "shipped_readout",
           "MANIFEST_KEY", "MANIFEST_KEYS", "SCHEMES", "SHIPPED_FILE"]

#: the read-out shipped with the package (ICT face rig, ``mediapipe478``)
SHIPPED_FILE = Path(__file__).parents[1] / "data" / "readout_ict_mediapipe478.npz"
#: the scheme of a read-out file that does not name one (every file before the manifest)
SCHEME = "mediapipe478"
#: the schemes a read-out can read: the MediaPipe networks' (468 face points with depth)
SCHEMES = ("mediapipe468", "mediapipe478")
#: the landmark network file of each scheme (:mod:`torchface.video.landmarks.models`)
SCHEME_MODEL_FILE = {"mediapipe468": "face_landmark.tflite",
                     "mediapipe478": "face_landmarks_detector.tflite"}
VERSION = 1
#: the file's key holding its manifest (JSON), and the manifest's format
MANIFEST_KEY = "manifest_json"
MANIFEST_FORMAT = 1
#: what a manifest must hold (dotted paths): what the loader and :meth:`Readout.applies_to`
#: check, and what the training chose
MANIFEST_KEYS = ("format", "scheme", "rig.sha256", "landmark_model.file",
                 "landmark_model.sha256", "seeds", "penalties")
#: why a file without a manifest is not checked (:attr:`Readout.unchecked`)
NO_MANIFEST = ("no manifest (a read-out file older than manifests): the rig and landmark "
               "network it was trained for are not checked, only its shape names and "
               "correspondence")


def readout_features(landmarks: Tensor, fitted: Tensor, weights: Tensor,
                     reference: ReadoutReference, point_ids: Tensor, ref3: Tensor) -> Tensor:
    """``(T, F)`` the read-out's inputs (module docstring), ``F = 2 K + 3 * 468 + N``.

    Args:
        landmarks: ``(T, 478, 3)`` the network's points (pixels; depth in the network's units).
        fitted: ``(T, K, 2)`` the fitted face's landmark vertices, projected (pixels).
        weights: ``(T, N)`` the fit's weights.
        reference: the person's neutral (:class:`ReadoutReference`).
        point_ids: ``(K,)`` the scheme points of ``fitted``; ref3: ``(468, 3)`` the alignment's
            reference face.
    """
    res, pts = _raw(landmarks, fitted, point_ids, ref3)
    res = res - reference.residual.to(res)
    pts = pts - reference.points.to(pts)
    T = landmarks.shape[0]
    return torch.cat([res.reshape(T, -1), pts.reshape(T, -1), weights.to(res)], 1)


class Readout(nn.Module):
    """The learned read-out (module docstring): ``(T, F)`` features -> ``(T, N)`` weights.

    Buffers: ``ref3 (468, 3)`` the alignment's reference face; ``mean``, ``scale`` ``(F,)``
    the features' standardisation; ``coef (F, N)``, ``bias (N,)``; ``point_ids``,
    ``vertex_ids`` ``(K,)`` the correspondence it was trained with. ``names``: the rig's shape
    names (the columns); ``channels``: those it gives (default all; the others keep the fit's
    weights); ``alpha``: the ridge penalty, ``takes``: training takes; ``scheme``: the landmark
    scheme it reads (:data:`SCHEMES`); ``manifest``: what it was trained for and how (a dict,
    :data:`MANIFEST_KEYS` at least; docs/train-readout.md), or ``None``, :attr:`unchecked`
    then saying what goes unchecked.
    """

    def __init__(self, ref3: Tensor, mean: Tensor, scale: Tensor, coef: Tensor, bias: Tensor,
                 point_ids: Tensor, vertex_ids: Tensor, names, *, alpha: float = 0.0,
                 takes: int = 0, channels=None, scheme: str | None = None,
                 manifest: dict | None = None) -> None:
        super().__init__()
        for k, v in (("ref3", ref3), ("mean", mean), ("scale", scale), ("coef", coef),
                     ("bias", bias)):
            self.register_buffer(k, torch.as_tensor(v, dtype=torch.float32))
        self.register_buffer("point_ids", torch.as_tensor(point_ids, dtype=torch.long))
        self.register_buffer("vertex_ids", torch.as_tensor(vertex_ids, dtype=torch.long))
        self.names = [str(n) for n in names]
        self.alpha, self.takes = float(alpha), int(takes)
        #: the shapes whose weights it gives (the others stay the fit's)
        self.channels = list(self.names) if channels is None else [str(c) for c in channels]
        unknown = sorted(set(self.channels) - set(self.names))
        if unknown:
            raise ValueError(f"read-out channels not among its shapes: {unknown}")
        self._give = torch.tensor([n in set(self.channels) for n in self.names])
        F = 2 * len(self.point_ids) + 3 * FACE_POINTS + len(self.names)
        if self.coef.shape != (F, len(self.names)) or self.mean.shape != (F,):
            raise ValueError(f"a read-out for {len(self.point_ids)} points and "
                             f"{len(self.names)} shapes needs coef ({F}, {len(self.names)}), "
                             f"got {tuple(self.coef.shape)}")
        if manifest is not None:
            check_manifest(manifest, self.names)
            if scheme is not None and scheme != manifest["scheme"]:
                raise ValueError(f"scheme {scheme!r} is not the manifest's "
                                 f"{manifest['scheme']!r}")
            scheme = manifest["scheme"]
        #: the landmark scheme it reads
        self.scheme = SCHEME if scheme is None else str(scheme)
        if self.scheme not in SCHEMES:
            raise ValueError(f"a read-out reads one of {SCHEMES}, not {self.scheme!r}")
        #: what it was trained for and how (``None``: a file from before manifests)
        self.manifest = manifest
        #: ``None``, or why its rig and landmark network are not checked (no manifest)
        self.unchecked = None if manifest is not None else NO_MANIFEST

    def _copy(self, **kw) -> Readout:
        args = dict(alpha=self.alpha, takes=self.takes, channels=self.channels,
                    scheme=None if "manifest" in kw else self.scheme,
                    manifest=self.manifest) | kw
        return Readout(self.ref3, self.mean, self.scale, self.coef, self.bias, self.point_ids,
                       self.vertex_ids, self.names, **args)

    # ------------------------------------------------------------------ use
    def applies_to(self, scheme: str, point_ids, vertex_ids, names, *,
                   rig_sha256: str | None = None, model_sha256: str | None = None,
                   models_dir=None) -> str | None:
        """``None`` when this read-out fits a run; else why not (one line).

        A run fits when its scheme, the correspondence of the scheme to the rig
        (``point_ids``, ``vertex_ids``) and the rig's shape ``names`` are the read-out's and,
        where the read-out has a manifest, its rig and landmark network are the ones it was
        trained for: ``rig_sha256`` (the rig's fingerprint, ``rig_fingerprint``; not checked
        when not given) and ``model_sha256`` (the network's file; when not given, the one
        installed for the scheme in ``models_dir``, not checked where none is).
        """
        if scheme != self.scheme:
            return f"it reads the {self.scheme} scheme, not {scheme}"
        m = self.manifest
        if m is not None and rig_sha256 is not None and rig_sha256 != m["rig"]["sha256"]:
            return (f"it was trained for another rig: rig sha256 {m['rig']['sha256'][:12]}... "
                    f"({_rig_label(m)}), this rig's is {rig_sha256[:12]}...")
        if list(names) != self.names:
            trained = f"; it was trained for {_rig_label(m)}" if m is not None else ""
            return f"it was trained for another rig (its shape names differ{trained})"
        p = torch.as_tensor(point_ids).cpu().long()
        v = torch.as_tensor(vertex_ids).cpu().long()
        if not (torch.equal(p, self.point_ids.cpu()) and torch.equal(v, self.vertex_ids.cpu())):
            return "it was trained with another correspondence of the scheme to the rig"
        if m is not None:
            want, file = m["landmark_model"]["sha256"], m["landmark_model"]["file"]
            have = model_sha256 if model_sha256 is not None else _installed_sha256(
                self.scheme, models_dir)
            if have is not None and have != want:
                return (f"it was trained on the landmarks of another network: {file} sha256 "
                        f"{want[:12]}..., this one's is {have[:12]}...")
        return None

    def forward(self, landmarks: Tensor, fitted: Tensor, weights: Tensor,
                reference: ReadoutReference, pose: Tensor | None = None) -> Tensor:
        """``(T, N)`` weights read from frames (not clamped: the caller clamps to the rig's
        bounds).

        Args:
            landmarks: ``(T, 478, 3)`` the network's points, pixels.
            fitted: ``(T, K, 2)`` the fit's projected landmark vertices, pixels.
            weights: ``(T, N)`` the fit's weights.
            reference: the person's neutral (:func:`neutral_reference`).
            pose: ``(T, 6)`` the fit's head poses; with a reference that holds a pose
                correction (:func:`pose_correction`), it is applied to :attr:`channels`.

        Returns:
            ``(T, N)`` in the dtype and on the device of ``weights``: the read-out's weights
            for :attr:`channels`, the fit's for the other shapes and for every shape of a
            frame with a missing (NaN) point.
        """
        dt = weights.dtype if weights.is_floating_point() else torch.float32
        lm, fit, w = self._as(landmarks), self._as(fitted), self._as(weights)
        ok = torch.isfinite(lm).all(-1).all(-1) & torch.isfinite(fit).all(-1).all(-1)
        out = w.clone()
        if bool(ok.any()):
            x = readout_features(lm[ok], fit[ok], w[ok], reference,
                                 self.point_ids.to(lm.device), self.ref3.to(lm))
            z = (x - self.mean.to(x)) / self.scale.to(x)
            pred = z @ self.coef.to(x) + self.bias.to(x)
            if pose is not None and reference.pose_slope is not None:
                d = head_direction(self._as(pose)[ok])
                if reference.pose_range is not None:
                    lo, hi = reference.pose_range.to(x)
                    d = torch.maximum(torch.minimum(d, hi), lo)
                dc = d[:, None, :] - reference.pose_centre.to(x)[None]
                pred = pred - (dc * reference.pose_slope.to(x)[None]).sum(-1)
            give = self._give.to(x.device)
            out[ok] = torch.where(give, pred, w[ok])
        return out.to(device=weights.device, dtype=dt)

    def _as(self, x) -> Tensor:
        x = torch.as_tensor(x)
        return x.to(device=self.coef.device, dtype=torch.float64)

    # ------------------------------------------------------------------ fit and files
    @classmethod
    def fit(cls, features: Tensor, targets: Tensor, *, ref3, point_ids, vertex_ids, names,
            alpha: float = 0.01, takes: int = 0, channels=None,
            points_only=(), scheme: str | None = None, manifest: dict | None = None) -> Readout:
        """Ridge regression of ``targets (n, N)`` on standardised ``features (n, F)``
        (penalty ``alpha * n``), in float64.

        ``points_only``: shape names whose regression leaves out the fit's weights (the last
        ``N`` features; their coefficients there are 0): the residual and the 3D points
        alone (the fit's weights on a real face come in combinations no render shows).
        """
        X = torch.as_tensor(features, dtype=torch.float64)
        Y = torch.as_tensor(targets, dtype=torch.float64)
        if X.ndim != 2 or Y.ndim != 2 or X.shape[0] != Y.shape[0]:
            raise ValueError(f"features (n, F) and targets (n, N) expected, got "
                             f"{tuple(X.shape)} and {tuple(Y.shape)}")
        mean, scale = X.mean(0), X.std(0) + 1e-9
        Z = (X - mean) / scale
        ym = Y.mean(0)
        A = Z.T @ Z + alpha * len(Z) * torch.eye(Z.shape[1], dtype=Z.dtype)
        coef = torch.linalg.solve(A, Z.T @ (Y - ym))
        unknown = sorted(set(points_only) - set(names))
        if unknown:
            raise ValueError(f"points_only names not among the shapes: {unknown}")
        cols = [list(names).index(c) for c in points_only]
        if cols:
            m = Z.shape[1] - Y.shape[1]  # the features before the fit's weights
            coef[:, cols] = 0.0
            coef[:m, cols] = torch.linalg.solve(A[:m, :m], Z[:, :m].T @ (Y[:, cols] - ym[cols]))
        return cls(ref3, mean, scale, coef, ym, point_ids, vertex_ids, names, alpha=alpha,
                   takes=takes, channels=channels, scheme=scheme, manifest=manifest)

    def with_channels(self, channels) -> Readout:
        """A copy that gives the shapes named, or starting with a prefix, in ``channels``
        (a list, or one comma-separated string); the others keep the fit's weights.

        Raises:
            ValueError: a name or prefix that matches none of its shapes.
        """
        return self._copy(channels=match_channels(self.names, channels))

    def save(self, path) -> None:
        """Write an ``.npz`` (float32), with its manifest where it has one."""
        arrays = {k: getattr(self, k).cpu().numpy() for k in
                  ("ref3", "mean", "scale", "coef", "bias", "point_ids", "vertex_ids")}
        if self.manifest is not None:
            arrays[MANIFEST_KEY] = np.asarray(json.dumps(self.manifest, sort_keys=True))
        np.savez_compressed(path, names=np.asarray(self.names), alpha=self.alpha,
                            takes=self.takes, version=VERSION, channels=np.asarray(self.channels),
                            **arrays)

    @classmethod
    def load(cls, path) -> Readout:
        """Read a file written by :meth:`save`, checking its manifest (a file without one, from
        before manifests, loads with :attr:`unchecked` saying so).

        Raises:
            FileNotFoundError: no such file; ValueError: not a read-out file, or a manifest
            that is damaged or does not match the file's arrays.
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no read-out file {path}")
        try:
            with np.load(path, allow_pickle=False) as d:
                if int(d["version"]) != VERSION:
                    raise ValueError(f"{path}: read-out version {int(d['version'])}, "
                                     f"this torchface reads {VERSION}")
                manifest = None
                if MANIFEST_KEY in d.files:
                    try:
                        manifest = json.loads(str(d[MANIFEST_KEY]))
                    except ValueError as exc:
                        raise ValueError(f"{path}: its manifest is not JSON ({exc})") from exc
                try:
                    return cls(d["ref3"], d["mean"], d["scale"], d["coef"], d["bias"],
                               d["point_ids"], d["vertex_ids"], [str(n) for n in d["names"]],
                               alpha=float(d["alpha"]), takes=int(d["takes"]),
                               channels=[str(c) for c in d["channels"]], manifest=manifest)
                except ManifestError as exc:
                    raise ValueError(f"{path}: {exc}") from exc
        except (KeyError, OSError) as exc:
            raise ValueError(f"{path} is not a torchface read-out file ({exc})") from exc


class ManifestError(ValueError):
    """A read-out manifest that lacks what it must hold or does not match the read-out."""


def check_manifest(manifest, names) -> None:
    """Check a read-out's manifest: :data:`MANIFEST_KEYS` present, a known format and
    scheme, penalties for shapes among ``names``.

    Raises:
        ManifestError: what is wrong (one line).
    """
    if not isinstance(manifest, dict):
        raise ManifestError(f"its manifest is a {type(manifest).__name__}, not a mapping")
    for key in MANIFEST_KEYS:
        node = manifest
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                raise ManifestError(f"its manifest has no {key!r}")
            node = node[part]
    if manifest["format"] != MANIFEST_FORMAT:
        raise ManifestError(f"its manifest is format {manifest['format']!r}, this torchface "
                            f"reads {MANIFEST_FORMAT}")
    if manifest["scheme"] not in SCHEMES:
        raise ManifestError(f"its manifest names the scheme {manifest['scheme']!r}, not one "
                            f"of {SCHEMES}")
    pen = manifest["penalties"]
    unknown = sorted(set(pen) - set(names)) if isinstance(pen, dict) else None
    if unknown is None or unknown:
        raise ManifestError(f"its manifest's penalties are not per shape of the read-out "
                            f"({unknown or pen!r})")


def _rig_label(manifest) -> str:
    rig = manifest["rig"]
    return f"{rig['spec']}, {rig.get('shapes', '?')} shapes" if rig.get("spec") else \
        f"{rig['sha256'][:12]}..."


def _installed_sha256(scheme: str, models_dir=None) -> str | None:
    """The sha256 of the landmark network installed for ``scheme``, or ``None`` where none
    is (or it fails its hash check)."""
    from torchface.video.landmarks.models import model_sha256

    try:
        return model_sha256(SCHEME_MODEL_FILE[scheme], models_dir)
    except (FileNotFoundError, ValueError):
        return None


def match_channels(names, channels) -> list[str]:
    """The shapes of ``names`` (in their order) named, or starting with a prefix, in
    ``channels`` (a list, or one comma-separated string); a shape in another ARKit spelling
    matches by its ARKit name (``eyeBlink`` matches ``EyeBlinkLeft``, ``blendShape1.eyeBlinkLeft``).

    Raises:
        ValueError: a name or prefix that matches none of ``names``.
    """
    from torchface.names import arkit_key

    items = channels.split(",") if isinstance(channels, str) else list(channels)
    bases = {n: (arkit_key(n) or ("",))[0] for n in names}
    chosen: set = set()
    for c in (str(c).strip() for c in items):
        if not c:
            continue
        hit = {n for n in names if n.startswith(c) or (bases[n] and bases[n].startswith(c))}
        if not hit:
            raise ValueError(f"read-out channel {c!r} matches none of its shapes")
        chosen |= hit
    return [n for n in names if n in chosen]


_SHIPPED: list = []


def shipped_readout() -> Readout | None:
    """The read-out shipped with the package (:data:`SHIPPED_FILE`), or ``None`` when the
    file is absent (loaded once)."""
    if not _SHIPPED:
        _SHIPPED.append(Readout.load(SHIPPED_FILE) if SHIPPED_FILE.is_file() else None)
    return _SHIPPED[0]
