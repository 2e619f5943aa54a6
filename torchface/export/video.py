"""Visual outputs of tracking: the preview video and the weight curves.

:func:`write_preview` writes ``preview.mp4`` (``cv2.VideoWriter``, ``mp4v``): on the left the
video frame with the fitted face rendered over it through the tracking camera (head pose and
expression), the observed landmarks (green) and the fitted face's landmarks (red); on the right
the rig itself, animated by the weights and the head rotation, from the front. Rendering uses
:class:`torchface.render.preview.PreviewRenderer` (compiled, on threads, in OpenCV's BGR order
so frames go from the decoder to the encoder without conversions); where it is not available
(or fails) the preview still shows the frames and both sets of landmarks, and says so once.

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


def gaze_offsets(weights, names):
    """Iris offsets of the preview from the rig's eye-look shapes.

    Args:
        weights: ``(T, N)``; names: the rig's ``N`` shape names.

    Returns:
        ``(T, 2, 2)`` per eye (subject's right, left) the offset ``(image right, up)`` as a
        fraction of the eye's half width, or ``None`` when the rig has no eye-look shapes
        (ARKit/ICT ``eyeLookOut_L`` ... or ``EyeLookOutLeft`` ...).
    """
    from torchface.export.gaze import eye_look_weights

    look = eye_look_weights(weights, names)
    if look is None:
        return None
    # (T, eye, [in, out, up, down]); the subject's left is image right in a frontal view
    sign = np.array([-1.0, 1.0])[None, :]  # looking "out" moves the right eye to image left
    dx = (look[..., 1] - look[..., 0]) * sign
    dy = look[..., 2] - look[..., 3]
    return 0.5 * np.stack([dx, dy], -1)


def _dots(image, pts, color, scale: float) -> None:
    """2 x 2 pixel dots (landmarks), in place; NaN points are skipped."""
    h, w = image.shape[:2]
    p = np.asarray(pts, np.float64)[:, :2] * scale
    p = p[np.isfinite(p).all(1)].astype(np.int64)
    for dy in (0, 1):
        for dx in (0, 1):
            x, y = p[:, 0] + dx, p[:, 1] + dy
            ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            image[y[ok], x[ok]] = color


class _Composer:
    """One preview frame from one video frame: the overlay, the rig panel, the landmarks.

    Everything fixed for the clip (the renderer, the panel's framing, the sizes, the gaze
    offsets) is set up once here; :meth:`__call__` is safe to run on several threads.
    """

    def __init__(self, rig, weights, pose, camera, image_size, face_found, landmarks, fitted,
                 max_height: int, panel=None) -> None:
        import torch

        from torchface.geometry.camera import fit_camera

        self.rig = rig
        self.W = torch.as_tensor(_np(weights), dtype=rig.dtype)
        self.P = torch.as_tensor(_np(pose), dtype=torch.float64)
        T = self.W.shape[0]
        self.found = np.ones(T, bool) if face_found is None else _np(face_found).astype(bool)
        self.lms, self.fit = _np(landmarks), _np(fitted)
        self.K = torch.as_tensor(_np(camera), dtype=torch.float64)
        self.w0, self.h0 = int(image_size[0]), int(image_size[1])
        self.s = s = min(1.0, max_height / self.h0)
        self.w1 = max(2, int(round(self.w0 * s)) // 2 * 2)
        self.h1 = max(2, int(round(self.h0 * s)) // 2 * 2)
        self.panel = self.h1
        self.renderer = self.side_cam = None
        if not rig.faces.numel():
            warnings.warn("preview without the rendered face (the rig has no triangles): "
                          "landmarks only", stacklevel=3)
        else:
            try:
                from torchface.render.preview import PreviewRenderer
            except ImportError as exc:  # numba missing or broken: still a preview
                warnings.warn(f"preview without the rendered face ({exc}): landmarks only",
                              stacklevel=3)
            else:
                self.renderer = PreviewRenderer(rig, channels="bgr")
                self.side = self._panel(rig, weights, panel, PreviewRenderer)
                self.side_cam = fit_camera(self.side[0].neutral, (self.panel, self.panel),
                                           margin=0.08)
        self.gaze = gaze_offsets(_np(weights), list(rig.names))
        self.failed: list = []

    def _panel(self, rig, weights, panel, renderer_class):
        """``(rig, weights, renderer, gaze)`` of the side panel: ``panel``'s avatar or ``rig``."""
        import torch

        if panel is None or not panel[0].faces.numel():
            return rig, self.W, self.renderer, None
        avatar, w = panel
        w = torch.as_tensor(_np(w), dtype=avatar.dtype)
        return avatar, w, renderer_class(avatar, channels="bgr"), gaze_offsets(
            _np(w), list(avatar.names))

    @property
    def size(self) -> tuple[int, int]:
        """``(W, H)`` of the preview video."""
        return self.w1 + self.panel, self.h1

    def _render(self, t: int, left: np.ndarray, right: np.ndarray) -> None:
        """Draw frame ``t``'s face over ``left`` and the rig into ``right``, in place."""
        import torch

        from torchface.geometry.camera import (
            OrthographicCamera,
            PinholeCamera,
            axis_angle_to_matrix,
        )

        with torch.no_grad():
            verts = self.rig(self.W[t])
        g = None if self.gaze is None else self.gaze[t]
        side_rig, side_w, side_renderer, side_gaze = self.side
        if self.found[t]:
            cam = PinholeCamera.from_pose(self.P[t], self.K, scale=self.s)
            self.renderer.render(verts, cam, (self.w1, self.h1), background=left, gaze=g,
                                 alpha=0.55, inplace=True)
        # the rig, head rotation only, framed once for the whole video
        rot = OrthographicCamera(scale=self.side_cam.scale, center=self.side_cam.center,
                                 rotation=axis_angle_to_matrix(self.P[t, :3]).float())
        if side_rig is not self.rig:
            with torch.no_grad():
                verts = side_rig(side_w[t].nan_to_num(0.0))
            g = None if side_gaze is None else side_gaze[t]
        side_renderer.render(verts, rot, (self.panel, self.panel), background=right, gaze=g,
                             inplace=True)

    def __call__(self, t: int, image) -> np.ndarray:
        """``(H, W + H, 3)`` uint8 BGR: frame ``t`` (``image``, BGR, or ``None``: grey)."""
        import cv2

        h1, w1 = self.h1, self.w1
        out = np.empty((h1, w1 + self.panel, 3), np.uint8)
        left, right = out[:, :w1], out[:, w1:]
        if image is None:
            left[:] = 96
        elif image.shape[:2] == (h1, w1):
            left[:] = image
        else:
            cv2.resize(image, (w1, h1), dst=left, interpolation=cv2.INTER_AREA)
        right[:] = 255
        if self.renderer is not None and not self.failed:
            try:
                self._render(t, left, right)
            except Exception as exc:  # noqa: BLE001 - the preview must not kill a run
                self.failed.append(exc)
        if self.found[t]:
            if self.lms is not None:
                _dots(left, self.lms[t], (60, 220, 60), self.s)
            if self.fit is not None:
                _dots(left, self.fit[t], (40, 40, 235), self.s)
        else:
            cv2.putText(left, "no face", (10, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                        (0, 0, 255), 2)
        return out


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
    workers: int | None = None,
    progress_stream=None,
    panel=None,
) -> Path:
    """Write the preview video (module docstring; the face drawn 55 % opaque over the frame).

    Args:
        path: output ``.mp4``; rig: the rig tracked.
        weights: ``(T, N)``; pose: ``(T, 6)`` (:mod:`torchface.geometry.camera` convention).
        camera: ``(3, 3)`` tracking intrinsics; image_size: ``(W, H)`` of the frames.
        fps: frame rate of the video written.
        frames: ``(index, time_s, image_bgr)`` items (a :class:`~torchface.video.FrameSource`);
            ``None`` draws on grey.
        face_found: ``(T,)`` bool; landmarks: ``(T, P, D)`` observed (pixels);
            fitted: ``(T, K, 2)`` fitted landmarks (pixels).
        max_height: frames taller than this are scaled down (the preview is for looking).
        progress: ``None``: a bar on a terminal, plain lines otherwise; ``False``: silent.
        workers: rendering threads (default: the CPU count, at most 4).
        progress_stream: where progress lines go (default stderr).
        panel: ``(avatar rig, its weights (T, M))`` to show on the right instead of ``rig``
            (an avatar driven from ``rig``'s weights).

    Returns:
        The path written.

    Raises:
        ValueError: the video writer cannot be opened.
    """
    import os
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    from torchface.video.tracking.progress import Progress

    compose = _Composer(rig, weights, pose, camera, image_size, face_found, landmarks, fitted,
                        max_height, panel)
    T = compose.W.shape[0]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps),
                             compose.size)
    if not writer.isOpened():
        raise ValueError(f"cannot open a video writer for {path}")
    n_workers = workers or min(4, os.cpu_count() or 1)
    it = iter(frames) if frames is not None else None
    bar = Progress(T, "preview", enabled=progress, stream=progress_stream)
    pending: list = []
    try:
        with ThreadPoolExecutor(max_workers=n_workers) as pool:
            for t in range(T):
                image = None
                if it is not None:
                    item = next(it, None)
                    image = None if item is None else item[2]
                pending.append(pool.submit(compose, t, image))
                # keep a few frames in flight, write in order
                while len(pending) > 2 * n_workers:
                    writer.write(pending.pop(0).result())
                    bar.update(1)
            while pending:
                writer.write(pending.pop(0).result())
                bar.update(1)
    finally:
        bar.close()
        writer.release()
    if compose.failed:
        warnings.warn(f"preview rendering failed ({compose.failed[0]}); landmarks only",
                      stacklevel=2)
    return path
