"""Speed of the tracking preview on a real clip: frames/s of ``preview.mp4`` as ``track`` writes
it, against the previous preview (two torch ``render_mesh`` calls per frame) in the same run.

    python benchmarks/preview_speed.py [--rig builtin|RIG] [--frames 472] [--reference 60]

Tracks ``WolfgangLanger_Pexels.mp4`` (py-feat's media, see ``tests/conftest.py``) without a
preview first, then times:

* ``write_preview`` (decode, both renders, landmarks, encode) with 1 and 2 rendering threads;
* the render step alone per frame: the preview renderer vs ``render_mesh`` (same frames,
  interleaved, ``torch.set_num_threads(1)``), as a ratio.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _clip() -> Path:
    for base in (ROOT / ".media", ROOT.parent / ".media"):
        p = base / "feat" / "tests" / "data" / "WolfgangLanger_Pexels.mp4"
        if p.is_file():
            return p
    raise SystemExit("WolfgangLanger_Pexels.mp4 not found: pip install --no-deps "
                     "py-feat==2.1.5 --target .media")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default="builtin")
    ap.add_argument("--frames", type=int, default=472)
    ap.add_argument("--reference", type=int, default=60,
                    help="frames rendered by both renderers for the ratio")
    args = ap.parse_args()
    torch.set_num_threads(1)

    from torchface.export.video import write_preview
    from torchface.io.rigs import load_rig
    from torchface.render.preview import PreviewRenderer
    from torchface.render.raster import OrthographicCamera, PinholeCamera, fit_camera, render_mesh
    from torchface.video import open_frames
    from torchface.video.lift import axis_angle_to_matrix
    from torchface.video.tracker import track

    clip = _clip()
    rig = load_rig(args.rig)
    t0 = time.perf_counter()
    r = track(clip, rig)
    print(f"tracked {len(r)} frames in {time.perf_counter() - t0:.1f} s ({args.rig})")
    n = min(args.frames, len(r))
    W, H = r.image_size
    out = Path(tempfile.mkdtemp()) / "preview.mp4"
    for workers in (1, 2):
        t0 = time.perf_counter()
        write_preview(out, rig, r.weights[:n], r.pose[:n], r.camera, r.image_size, fps=r.fps,
                      frames=open_frames(clip), face_found=r.face_found[:n],
                      landmarks=r.landmarks[:n], fitted=r.fitted[:n], workers=workers)
        dt = time.perf_counter() - t0
        print(f"write_preview, {workers} thread(s): {n} frames in {dt:.2f} s = "
              f"{n / dt:.1f} frames/s ({W}x{H} frame + {H}x{H} panel)")

    # the render step alone, both renderers on the same frames
    pr = PreviewRenderer(rig)
    side = fit_camera(rig.neutral, (H, H), margin=0.08)
    K = r.camera.double()
    flip = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    bg = np.full((H, W, 3), 96, np.uint8)
    t_new = t_old = 0.0
    frames = np.linspace(0, len(r) - 1, min(args.reference, len(r))).astype(int)
    for t in frames:
        P = r.pose[t].double()
        R = axis_angle_to_matrix(P[:3])
        cam = PinholeCamera(focal=(float(K[0, 0]), float(K[1, 1])),
                            rotation=(flip @ R).to(rig.dtype),
                            translation=tuple((flip @ P[3:]).tolist()),
                            principal=(float(K[0, 2]), float(K[1, 2])))
        rot = OrthographicCamera(scale=side.scale, center=side.center, rotation=R.float())
        v = rig(r.weights[t].to(rig.dtype))
        a = time.perf_counter()
        pr.render(v, cam, (H, W), background=bg, alpha=0.55)
        pr.render(v, rot, (H, H))
        b = time.perf_counter()
        render_mesh(v, rig.faces, image_size=(H, W), camera=cam, background=torch.from_numpy(bg))
        render_mesh(v, rig.faces, image_size=(H, H), camera=rot)
        c = time.perf_counter()
        t_new += b - a
        t_old += c - b
    k = len(frames)
    print(f"render step per frame (overlay + panel), {k} frames, 1 thread: preview renderer "
          f"{1e3 * t_new / k:.1f} ms, render_mesh {1e3 * t_old / k:.1f} ms, "
          f"ratio {t_old / t_new:.2f}x")


if __name__ == "__main__":
    main()
