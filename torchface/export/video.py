"""Visual outputs of tracking: the preview video and the weight curves.

:func:`write_preview` writes ``preview.mp4`` (``cv2.VideoWriter``, ``mp4v``): on the left the
video frame with the fitted face rendered over it through the tracking camera (head pose and
expression), the observed landmarks (green) and the fitted face's landmarks (red); on the right
the rig itself, animated by the weights and the head rotation, from the front. Rendering uses
:func:`torchface.render.raster.render_mesh`; where it is not available (or fails) the preview still
shows the frames and both sets of landmarks, and says so once.

:func:`write_curves_png` plots the main weights (largest peaks) over time, face-less frames
shaded.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

__all__ = ["write_preview", "write_curves_png", "main_shapes"]


def _np(x):
    if x is None:
        return None
    return np.asarray(x.detach().cpu() if hasattr(x, "detach") else x)


def main_shapes(weights, names, top: int = 8) -> list[int]:
    """Indices of the ``top`` shapes with the largest 95th-percentile weight (most used)."""
    W = _np(weights).astype(np.float64)
    if W.size == 0:
        return []
    score = np.percentile(W, 95, axis=0) + 1e-3 * W.mean(0)
    order = np.argsort(-score, kind="stable")[: min(top, W.shape[1])]
    return [int(i) for i in order if score[i] > 1e-3] or [int(order[0])]


def write_curves_png(path, weights, names, times, face_found=None, *, top: int = 8,
                     title: str | None = None) -> Path:
    """Plot the ``top`` main weights over time as a PNG.

    Args:
        path: output file; weights: ``(T, N)``; names: ``N`` names; times: ``(T,)`` seconds;
        face_found: ``(T,)`` bool (frames without a face are shaded grey).

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    W = _np(weights).astype(np.float64)
    t = _np(times).astype(np.float64).reshape(-1)
    idx = main_shapes(W, names, top)
    fig, ax = plt.subplots(figsize=(10, 4), dpi=100)
    for i in idx:
        ax.plot(t, W[:, i], lw=1.4, label=str(names[i]))
    if face_found is not None:
        f = _np(face_found).astype(bool).reshape(-1)
        if (~f).any() and t.size:
            dt = float(np.median(np.diff(t))) if t.size > 1 else 1.0
            for k in np.flatnonzero(~f):
                ax.axvspan(t[k] - dt / 2, t[k] + dt / 2, color="0.85", lw=0, zorder=0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("weight")
    ax.set_ylim(-0.02, max(1.0, float(W.max()) if W.size else 1.0) + 0.02)
    ax.set_title(title or "main blendshape weights (grey: no face)")
    ax.grid(alpha=0.3)
    if idx:
        ax.legend(loc="upper right", fontsize=8, ncol=2)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _renderer():
    try:
        from torchface.render.raster import PinholeCamera, fit_camera, render_mesh

        return render_mesh, PinholeCamera, fit_camera
    except ImportError:
        return None


def write_preview(
    path,
    rig,
    weights,
    pose,
    camera,
    image_size,
    *,
    fps: float,
    frames=None,
    face_found=None,
    landmarks=None,
    fitted=None,
    max_height: int = 480,
    progress: bool | None = False,
) -> Path:
    """Write the preview video.

    Args:
        path: output ``.mp4``.
        rig: the rig tracked.
        weights: ``(T, N)``; pose: ``(T, 6)`` (:mod:`torchface.video.lift` convention).
        camera: ``(3, 3)`` tracking intrinsics; image_size: ``(W, H)`` of the frames.
        fps: frame rate of the video written.
        frames: iterable of ``(index, time_s, image_bgr)`` (e.g. a
            :class:`~torchface.video.FrameSource`); ``None`` draws on grey.
        face_found: ``(T,)`` bool; landmarks: ``(T, P, D)`` observed (pixels);
            fitted: ``(T, K, 2)`` fitted landmarks (pixels).
        max_height: frames taller than this are scaled down (the preview is for looking).
        progress: progress bar.

    Returns:
        The path written.

    Raises:
        ValueError: the video writer cannot be opened.
    """
    import cv2
    import torch
    from tqdm.auto import tqdm

    from torchface.video.lift import axis_angle_to_matrix

    W = torch.as_tensor(_np(weights), dtype=rig.dtype)
    P = torch.as_tensor(_np(pose), dtype=torch.float64)
    T = W.shape[0]
    found = np.ones(T, bool) if face_found is None else _np(face_found).astype(bool)
    lms = _np(landmarks)
    fit = _np(fitted)
    K = torch.as_tensor(_np(camera), dtype=torch.float64)
    w0, h0 = int(image_size[0]), int(image_size[1])
    s = min(1.0, max_height / h0)
    w1, h1 = max(2, int(round(w0 * s)) // 2 * 2), max(2, int(round(h0 * s)) // 2 * 2)
    panel = h1
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps),
                             (w1 + panel, h1))
    if not writer.isOpened():
        raise ValueError(f"cannot open a video writer for {path}")
    rend = _renderer()
    faces = rig.faces
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    side_cam = None
    if rend is not None and faces.numel():
        side_cam = rend[2](rig.neutral, (panel, panel), margin=0.08)
    warned = rend is None or not faces.numel()
    if warned:
        warnings.warn("preview without the rendered face (torchface.render.raster is not available "
                      "or the rig has no triangles): landmarks only", stacklevel=2)
    it = iter(frames) if frames is not None else None
    bar = tqdm(total=T, desc="preview", unit="frame",
               disable=None if progress is None else not progress, leave=False)
    try:
        for t in range(T):
            image = None
            if it is not None:
                item = next(it, None)
                image = None if item is None else item[2]
            if image is None:
                image = np.full((h0, w0, 3), 96, np.uint8)
            left = image
            right = np.full((panel, panel, 3), 255, np.uint8)
            if rend is not None and faces.numel() and not (warned and rend is None):
                try:
                    verts = rig(W[t])
                    R = axis_angle_to_matrix(P[t, :3])
                    if found[t]:
                        cam = rend[1](focal=(float(K[0, 0]) * s, float(K[1, 1]) * s),
                                      rotation=(flip @ R).to(rig.dtype),
                                      translation=tuple((flip @ P[t, 3:]).tolist()),
                                      principal=(float(K[0, 2]) * s, float(K[1, 2]) * s))
                        small = cv2.resize(left, (w1, h1), interpolation=cv2.INTER_AREA)
                        rgb = np.ascontiguousarray(small[..., ::-1])
                        over, mask = rend[0](verts, faces, image_size=(h1, w1), camera=cam,
                                             background=torch.from_numpy(rgb),
                                             return_mask=True)
                        over = over.numpy()
                        m = mask.numpy()[..., None] * 0.55
                        left = (rgb * (1 - m) + over * m).astype(np.uint8)[..., ::-1]
                    # the rig, head rotation only, framed once for the whole video
                    c = rig.neutral.mean(0)
                    v_rot = (verts - c) @ R.to(rig.dtype).T + c
                    right = rend[0](v_rot, faces, image_size=(panel, panel),
                                    camera=side_cam).numpy()[..., ::-1]
                except Exception as exc:  # noqa: BLE001 - the preview must not kill a run
                    if not warned:
                        warnings.warn(f"preview rendering failed ({exc}); landmarks only",
                                      stacklevel=2)
                    warned = True
                    rend = None
            if left.shape[:2] != (h1, w1):
                left = cv2.resize(left, (w1, h1), interpolation=cv2.INTER_AREA)
            left = np.ascontiguousarray(left)
            if found[t]:
                if lms is not None:
                    for u, v in (lms[t, :, :2] * s):
                        if np.isfinite(u) and np.isfinite(v):
                            cv2.circle(left, (int(u), int(v)), 1, (60, 220, 60), -1)
                if fit is not None:
                    for u, v in (fit[t] * s):
                        if np.isfinite(u) and np.isfinite(v):
                            cv2.circle(left, (int(u), int(v)), 1, (40, 40, 235), -1)
            else:
                cv2.putText(left, "no face", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                            (0, 0, 255), 2)
            writer.write(np.ascontiguousarray(np.concatenate([left, right], 1)))
            bar.update(1)
    finally:
        bar.close()
        writer.release()
    return path
