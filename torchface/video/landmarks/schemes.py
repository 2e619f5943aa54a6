"""Landmark schemes and their correspondence to rig vertices.

Three schemes:

* ``"ibug68"``: the 68 iBUG / Multi-PIE points (dlib, OpenFace, FAN); 0-16 jaw line, 17-26
  brows, 27-35 nose, 36-47 eyes, 48-67 lips. A rig maps them through
  ``rig.landmarks["ibug68"]``.
* ``"mediapipe468"``: MediaPipe's face mesh. :data:`MEDIAPIPE_TO_IBUG68` names the mesh point
  that stands for each iBUG point (:func:`mediapipe_to_ibug68`).
* ``"mediapipe478"``: MediaPipe FaceLandmarker's 478 points, the 468 of the face mesh in the
  same order and the two irises (468-472 right, 473-477 left: centre, then four around). The
  irises follow the gaze, not the rig's shapes, so no rig vertex is given to them.

:func:`scheme_vertices` answers, for a rig and a scheme, which points of the scheme are used and
which rig vertex each one moves. For ``mediapipe468`` (and ``mediapipe478``, with its own network
and ``rig.landmarks["mediapipe478"]``) the answer is, first that applies: the rig's own
``rig.landmarks["mediapipe468"]``; ``method="render"``, the network's own points placed on a
frontal render of the rig's neutral, each on the nearest visible vertex, cached per rig in memory
and on disk (:func:`mediapipe_correspondence`); ``method="ibug68"``, the 68 points of
:data:`MEDIAPIPE_TO_IBUG68` on the rig's ``ibug68`` vertices. ``method="auto"`` (default) renders
when the rig has triangles and the models are installed, else takes the 68 (with a warning).
The procedure, and why it is made this way: ``docs/landmarks.md``, "Schemes and the rig".
"""

from __future__ import annotations

import hashlib
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "EYE_CORNERS",
    "IBUG68_GROUPS",
    "MEDIAPIPE_TO_IBUG68",
    "SCHEMES",
    "default_cache_dir",
    "ibug68_from_render",
    "mediapipe_correspondence",
    "convert_scheme",
    "mediapipe_to_ibug68",
    "scheme_vertices",
]

#: number of points of each landmark scheme
SCHEMES = {"ibug68": 68, "mediapipe468": 468, "mediapipe478": 478}
#: outer eye corners of each scheme (subject's right, subject's left): the inter-ocular
#: distance and the crop rotation
EYE_CORNERS = {"ibug68": (36, 45), "mediapipe468": (33, 263), "mediapipe478": (33, 263)}
#: the landmark network that gives each MediaPipe scheme (:func:`torchface.video.landmarks.detector.
#: landmark_model`)
SCHEME_MODEL = {"mediapipe468": "468", "mediapipe478": "478"}
#: how many leading points of a MediaPipe scheme sit on the face (the rest are irises)
FACE_POINTS = 468

#: for iBUG point i, the MediaPipe face-mesh point that stands for it. Eye corners (36/39,
#: 42/45), mouth corners (48/54), lip middles (51/57/62/66), nose tip (30) and chin (8) are
#: the same anatomical points; the jaw line (0-16) follows the mesh's fixed face-oval points,
#: which sit near, not on, the silhouette that 2D detectors trace.
MEDIAPIPE_TO_IBUG68 = np.array([
    127, 234, 93, 132, 58, 136, 150, 176, 152, 400, 379, 365, 288, 361, 323, 454, 356,  # jaw
    70, 63, 105, 66, 107,                       # right brow, outer -> inner
    336, 296, 334, 293, 300,                    # left brow, inner -> outer
    168, 197, 5, 4,                             # nose bridge -> tip
    75, 97, 2, 326, 305,                        # nostrils, right -> left
    33, 160, 158, 133, 153, 144,                # right eye (outer corner 33)
    362, 385, 387, 263, 373, 380,               # left eye (outer corner 263)
    61, 39, 37, 0, 267, 269, 291, 405, 314, 17, 84, 181,  # outer lips
    78, 82, 13, 312, 308, 317, 14, 87,          # inner lips
], dtype=np.int64)

#: iBUG 68 index ranges of the facial parts
IBUG68_GROUPS = {
    "jaw": range(0, 17), "right_brow": range(17, 22), "left_brow": range(22, 27),
    "nose": range(27, 36), "right_eye": range(36, 42), "left_eye": range(42, 48),
    "outer_lips": range(48, 60), "inner_lips": range(60, 68),
}


def mediapipe_to_ibug68(points):
    """The 68 iBUG points of MediaPipe face-mesh landmarks (see :data:`MEDIAPIPE_TO_IBUG68`).

    Args:
        points: ``(..., 468, D)`` or ``(..., 478, D)`` ndarray or tensor (any ``D``).

    Returns:
        ``(..., 68, D)``, same type, dtype and device.

    Raises:
        ValueError: the point axis is not 468 or 478 long.

    Example:
        >>> mediapipe_to_ibug68(np.zeros((10, 468, 3))).shape
        (10, 68, 3)
    """
    shape = tuple(points.shape)
    if len(shape) < 2 or shape[-2] not in (468, 478):
        raise ValueError(f"points must be (..., 468 or 478, D) face-mesh landmarks, got "
                         f"{shape}")
    if isinstance(points, Tensor):
        return points[..., torch.as_tensor(MEDIAPIPE_TO_IBUG68, device=points.device), :]
    return np.asarray(points)[..., MEDIAPIPE_TO_IBUG68, :]


def convert_scheme(points, source: str, target: str):
    """Landmarks of one scheme as another: ``mediapipe478 -> mediapipe468`` (its first 468
    points), either MediaPipe scheme ``-> ibug68`` (:func:`mediapipe_to_ibug68`), or as is.

    Args:
        points: ``(..., P, D)`` ndarray or tensor of scheme ``source``.
        source, target: scheme names (:data:`SCHEMES`).

    Returns:
        ``(..., P', D)``, same type.

    Raises:
        ValueError: an unknown scheme, a wrong point count, or no such conversion.
    """
    for s in (source, target):
        if s not in SCHEMES:
            raise ValueError(f"unknown landmark scheme {s!r}; expected one of {sorted(SCHEMES)}")
    if points.shape[-2] != SCHEMES[source]:
        raise ValueError(f"{source} landmarks must be (..., {SCHEMES[source]}, D), got "
                         f"{tuple(points.shape)}")
    if source == target:
        return points
    if target == "ibug68" and source.startswith("mediapipe"):
        return mediapipe_to_ibug68(points)
    if source == "mediapipe478" and target == "mediapipe468":
        return points[..., :FACE_POINTS, :]
    raise ValueError(f"cannot use {source} landmarks as {target}")


def default_cache_dir() -> Path:
    """``$TORCHFACE_HOME/cache``, else ``~/.cache/torchface/cache``."""
    if os.environ.get("TORCHFACE_HOME"):
        return Path(os.environ["TORCHFACE_HOME"]).expanduser() / "cache"
    return Path.home() / ".cache" / "torchface" / "cache"


def _rig_ibug68(rig) -> Tensor | None:
    lms = getattr(rig, "landmarks", None) or {}
    return lms.get("ibug68")


def _full_ibug68(rig) -> Tensor | None:
    ids = _rig_ibug68(rig)
    return ids if ids is not None and ids.numel() == 68 else None


def _need_ibug68(rig) -> Tensor:
    ids = _rig_ibug68(rig)
    if ids is None:
        have = ", ".join(sorted(getattr(rig, "landmarks", {}) or {})) or "none"
        raise ValueError(
            "the rig has no 'ibug68' landmarks (it has: "
            f"{have}); add them with rig.add_landmarks('ibug68', vertex_ids)"
        )
    from torchface.io.rig_checks import landmark_count_problem

    # the one wording of load_rig's check (torchface.io.rig_checks.check_landmarks), which
    # refuses such a rig file already; this catches a rig built in code
    problem = landmark_count_problem("ibug68", ids.numel())
    if problem is not None:
        raise ValueError(problem)
    return ids


_MEMORY_CACHE: dict = {}
CORRESPONDENCE_VERSION = "render-v1"


def _rig_key(rig, model_digest: str) -> str:
    h = hashlib.sha1(CORRESPONDENCE_VERSION.encode())
    h.update(rig.neutral.detach().cpu().to(torch.float32).contiguous().numpy().tobytes())
    h.update(rig.faces.detach().cpu().to(torch.int64).contiguous().numpy().tobytes())
    ibug = _rig_ibug68(rig)
    if ibug is not None:
        h.update(ibug.detach().cpu().to(torch.int64).numpy().tobytes())
    h.update(model_digest.encode())
    return h.hexdigest()[:20]


def _face_frame(neutral: np.ndarray, ibug: np.ndarray | None):
    """Rotation (rows: right, up, towards the viewer), centre and face height of a neutral."""
    if ibug is None:
        lo, hi = neutral.min(0), neutral.max(0)
        return np.eye(3), (lo + hi) / 2, float(hi[1] - lo[1]) * 0.8
    p = neutral[ibug]
    x = p[45] - p[36]  # the subject's left eye corner minus the right: image right
    up = p[36:48].mean(0) - p[48:68].mean(0)
    x /= np.linalg.norm(x)
    up -= x * (up @ x)
    up /= np.linalg.norm(up)
    fwd = np.cross(x, up)
    if (p[30] - p[[36, 45]].mean(0)) @ fwd < 0:  # mirrored mesh: the nose must point at us
        fwd = -fwd
    centre = p.mean(0)
    height = float(np.ptp((p - centre) @ up))
    return np.stack([x, up, fwd]), centre, height


def render_neutral(rig, *, image_size: int = 512, supersample: int = 2, vertices=None):
    """A frontal shaded render of the rig's neutral, as the face-mesh model is shown it.

    ``vertices`` ``(V, 3)``: render these instead (an expression), in the neutral's framing.

    Returns:
        ``(image_bgr (S, S, 3) uint8, project (callable (P, 3) rig points -> (P, 3) pixels u, v
        and camera depth), visible (V,) bool, face_height_px float)``.
    """
    from torchface.geometry.camera import PinholeCamera
    from torchface.render.raster import rasterize, render_mesh

    neutral = rig.neutral.detach().cpu().double().numpy()
    faces = rig.faces.detach().cpu().long()
    ibug = _full_ibug68(rig)
    rot, centre, height = _face_frame(neutral, None if ibug is None else ibug.cpu().numpy())
    shown = neutral if vertices is None else np.asarray(vertices, np.float64)
    canon = torch.as_tensor((shown - centre) @ rot.T)
    big = image_size * supersample
    dist = 8.0 * height  # a mild perspective, as a phone at arm's length
    focal = 0.42 * big * dist / height
    cam = PinholeCamera(focal=focal, translation=(0.0, 0.0, -dist))
    img = render_mesh(canon, faces, image_size=big, camera=cam, color=(0.78, 0.62, 0.52),
                      background=(0.12, 0.12, 0.12), light_dir=(0.0, 0.25, 1.0),
                      ambient=0.3, diffuse=0.7, specular=0.05)
    import cv2

    bgr = cv2.resize(np.ascontiguousarray(img.numpy()[..., ::-1]), (image_size, image_size),
                     interpolation=cv2.INTER_AREA)
    screen = cam.screen(canon, big)
    frags = rasterize(screen, faces, big, perspective=True)
    zbuf = frags.depth[0]
    uv = screen[:, :2].floor().long()
    inside = (uv >= 0).all(1) & (uv < big).all(1)
    zpix = torch.full((len(canon),), float("inf"), dtype=zbuf.dtype)
    zpix[inside] = zbuf[uv[inside, 1], uv[inside, 0]]
    # 1 % of the face height: a vertex this close behind the surface still counts as seen
    visible = inside & (screen[:, 2] <= zpix + 0.01 * height)

    def to_pixels(points):
        pts = torch.as_tensor((np.asarray(points, np.float64) - centre) @ rot.T)
        s = cam.screen(pts, big).numpy()
        s[:, :2] /= supersample
        return s

    return bgr, to_pixels, visible.numpy(), 0.42 * image_size


def mediapipe_correspondence(rig, models_dir=None, *, cache: bool = True,
                             scheme: str = "mediapipe468") -> dict:
    """Place MediaPipe's face-mesh points on a rig by running the model on its render.

    Each point takes the nearest vertex visible in the render within 3 % of the face height
    (others are left out); cached in memory and under :func:`default_cache_dir`, keyed by the
    rig's neutral, triangles and the model file (``docs/landmarks.md``, "Schemes and the rig").

    Args:
        rig: a :class:`~torchface.core.rig.BlendshapeRig` with triangles (``rig.faces``).
        models_dir: model cache folder.
        cache: use and fill the memory and disk caches.
        scheme: ``"mediapipe468"`` (the face mesh) or ``"mediapipe478"`` (FaceLandmarker's
            network; its iris points get no vertex).

    Returns:
        dict with ``point_ids`` ``(K',)`` and ``vertex_ids`` ``(K',)`` int64 ndarrays,
        ``distance_px`` ``(K',)`` (point to its vertex in the render), ``score`` (face-mesh
        confidence on the render), ``landmarks_px`` ``(468, 3)`` (the model's points on the
        render) and ``key`` (the cache key).

    Raises:
        ValueError: the rig has no triangles.
        ModelNotInstalledError: the models are missing.
        RuntimeError: the model does not see a face in the render.
    """
    from torchface.video.landmarks.detector import Roi, landmark_model
    from torchface.video.landmarks.models import model_sha256

    if scheme not in SCHEME_MODEL:
        raise ValueError(f"no face-mesh model for scheme {scheme!r}; expected one of "
                         f"{sorted(SCHEME_MODEL)}")
    if rig.faces.numel() == 0:
        raise ValueError(f"the rig has no triangles: cannot render it to place the {scheme} "
                         "points (use method='ibug68')")
    file = "mesh" if scheme == "mediapipe468" else "landmarker"
    key = _rig_key(rig, model_sha256(file, models_dir))
    disk = default_cache_dir() / f"{scheme}_{key}.npz"
    if cache and key in _MEMORY_CACHE:
        return _MEMORY_CACHE[key]
    if cache and disk.is_file():
        try:
            with np.load(disk) as z:
                result = {k: z[k] for k in z.files}
            result["key"] = key
            result["score"] = float(result["score"])
            _MEMORY_CACHE[key] = result
            return result
        except Exception:  # noqa: BLE001 - a broken cache file is recomputed
            pass

    image, to_pixels, visible, face_px = render_neutral(rig)
    model = landmark_model(models_dir, SCHEME_MODEL[scheme])
    a, b = EYE_CORNERS[scheme]
    ibug = _full_ibug68(rig)
    if ibug is not None:
        pts = to_pixels(rig.neutral.detach().cpu().double().numpy()[ibug.cpu().numpy()])[:, :2]
        roi = Roi.from_points(pts, pts[36], pts[45])
    else:
        s = image.shape[0]
        roi = Roi(center=(s / 2, s / 2), size=face_px * 1.6, angle=0.0)
    for _ in range(3):  # refine the crop from the model's own points, as tracking does
        landmarks, score = model.run(image, roi)
        roi = Roi.from_points(landmarks[:FACE_POINTS, :2], landmarks[a, :2], landmarks[b, :2])
    if score < 0.5:
        raise RuntimeError(
            f"the face-mesh model does not see a face in the render of this rig (score "
            f"{score:.2f}); give the rig 'mediapipe468' landmarks or use method='ibug68'"
        )
    from scipy.spatial import cKDTree

    neutral = rig.neutral.detach().cpu().double().numpy()
    vis_ids = np.flatnonzero(visible)
    tree = cKDTree(to_pixels(neutral[vis_ids])[:, :2])
    dist, nearest = tree.query(landmarks[:, :2].astype(np.float64))
    keep = dist <= 0.03 * face_px
    keep[FACE_POINTS:] = False  # the irises move with the gaze, not with the rig's shapes
    result = {
        "key": key,
        "point_ids": np.flatnonzero(keep).astype(np.int64),
        "vertex_ids": vis_ids[nearest[keep]].astype(np.int64),
        "distance_px": dist[keep].astype(np.float32),
        "score": float(score),
        "landmarks_px": landmarks.astype(np.float32),
    }
    if cache:
        _MEMORY_CACHE[key] = result
        try:
            disk.parent.mkdir(parents=True, exist_ok=True)
            tmp = disk.with_suffix(".tmp.npz")
            np.savez(tmp, **{k: v for k, v in result.items() if k != "key"})
            os.replace(tmp, disk)
        except OSError:  # a read-only home: the memory cache still holds it
            pass
    return result


def ibug68_from_render(rig, models_dir=None) -> Tensor | None:
    """``(68,)`` vertex ids of the iBUG-68 points on a rig that has none, placed by the
    landmark network on a render of its neutral (:func:`mediapipe_correspondence`, cached), or
    ``None`` where that cannot be done (no triangles, no models, a point left off the mesh, a
    render the network does not see as a face)."""
    if rig.faces.numel() == 0:
        return None
    try:
        corr = mediapipe_correspondence(rig, models_dir, scheme="mediapipe478")
    except Exception:  # noqa: BLE001 - no models, no face seen: the caller goes without
        return None
    at = dict(zip(corr["point_ids"].tolist(), corr["vertex_ids"].tolist(), strict=True))
    if not all(int(p) in at for p in MEDIAPIPE_TO_IBUG68):
        return None
    return torch.as_tensor([at[int(p)] for p in MEDIAPIPE_TO_IBUG68], device=rig.device)


def scheme_vertices(rig, scheme: str, *, method: str = "auto", models_dir=None) -> tuple:
    """Which points of a landmark scheme drive which rig vertices.

    Args:
        rig: a :class:`~torchface.core.rig.BlendshapeRig`.
        scheme: ``"ibug68"``, ``"mediapipe468"`` or ``"mediapipe478"``.
        method: for the MediaPipe schemes without the rig's own landmarks of that scheme:
            ``"render"`` (run the face mesh on a render of the rig, cached), ``"ibug68"`` (the
            68 points of :data:`MEDIAPIPE_TO_IBUG68` on the rig's ``ibug68`` vertices) or
            ``"auto"`` (render when possible, else ibug68); ignored for ``ibug68``.
        models_dir: model cache folder (for ``render``).

    Returns:
        ``(point_ids (K',), vertex_ids (K',))`` int64 tensors on the rig's device: landmark
        ``point_ids[k]`` of the scheme is at rig vertex ``vertex_ids[k]``.

    Raises:
        ValueError: an unknown scheme or method, or a rig without the landmarks the scheme
            needs (``ibug68``).

    Example:
        >>> pts, verts = scheme_vertices(rig, "ibug68")     # doctest: +SKIP
        >>> sketch_2d = track.landmarks[:, pts]              # doctest: +SKIP
    """
    if scheme not in SCHEMES:
        raise ValueError(f"unknown landmark scheme {scheme!r}; expected one of {sorted(SCHEMES)}")
    if method not in ("auto", "render", "ibug68"):
        raise ValueError(f"unknown method {method!r}; expected 'auto', 'render' or 'ibug68'")
    device = rig.neutral.device
    if scheme == "ibug68":
        ids = _need_ibug68(rig).to(device)
        return torch.arange(68, device=device), ids.long()
    lms = getattr(rig, "landmarks", None) or {}
    own = lms.get(scheme)
    if own is None and scheme == "mediapipe478":
        own = lms.get("mediapipe468")  # the 478 points start with the 468 of the mesh
    if own is not None:
        if own.numel() != FACE_POINTS:
            from torchface.io.rig_checks import landmark_count_problem

            raise ValueError(landmark_count_problem(scheme, own.numel())
                             or f"the rig's {scheme!r} landmarks have {own.numel()} entries, "
                             f"expected {FACE_POINTS}")
        return torch.arange(FACE_POINTS, device=device), own.to(device).long()
    if method == "auto":
        from torchface.video.landmarks.models import landmarker_installed, models_installed

        have = models_installed(models_dir) and (
            scheme == "mediapipe468" or landmarker_installed(models_dir))
        method = "render" if rig.faces.numel() and have else "ibug68"
        if method == "ibug68":
            warnings.warn(
                f"{scheme} on this rig uses only the 68 iBUG-equivalent points ("
                + ("the rig has no triangles" if not rig.faces.numel()
                   else "models not installed: run `torchface models install`") + ")",
                stacklevel=2,
            )
    if method == "ibug68":
        ids = _need_ibug68(rig).to(device).long()
        return torch.as_tensor(MEDIAPIPE_TO_IBUG68, device=device), ids
    corr = mediapipe_correspondence(rig, models_dir, scheme=scheme)
    return (torch.as_tensor(corr["point_ids"], device=device),
            torch.as_tensor(corr["vertex_ids"], device=device))
