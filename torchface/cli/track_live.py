"""``torchface track --live``: a camera, a stream or a video file played in real time.

Not a command of its own: :mod:`torchface.cli.track` hands ``--live`` here. Every frame is
tracked causally as it arrives (:class:`torchface.video.live.tracker.LiveTracker`); a line per
frame on
stdout gives its latency (arrival to result), and OUT gets ``weights.csv`` (one row per
processed frame, written as it goes), ``live.csv`` (``frame,source_frame,time_s,latency_ms,
face_found,score,residual_px``: which source frame each row is, its latency and confidence),
``live_link.csv`` (the tracking face's ARKit curves), and a latency summary at the end; with
``--rig AVATAR`` the avatar's weights, driven per frame, are ``weights.csv`` and the tracking
face's ``face_weights.csv``. Stop a camera with
Ctrl-C (or ``--max-frames``); what was tracked is kept.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path


def run_live(args) -> int:
    """The ``--live`` run of ``torchface track``."""
    import numpy as np
    import torch

    from torchface.cli import CommandError
    from torchface.cli.track import track_job
    from torchface.export.csv import WeightsCSVWriter, write_live_link_csv
    from torchface.jobs.job import load_rigs
    from torchface.video.live.tracker import LiveSource, LiveTracker

    if getattr(args, "resume", False):
        raise CommandError("--resume is not supported with --live")
    latency_ms = float(getattr(args, "latency", 33.0))
    if latency_ms < 0:
        raise CommandError(f"--latency must be >= 0 ms, got {latency_ms}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out} is a file, not a folder")
    rig, driver = load_rigs(track_job(args))
    source = LiveSource(args.source, realtime=True)
    tracker = LiveTracker(rig, source.size, latency=latency_ms / 1e3, focal=args.focal,
                          lam=args.lam, gamma=args.gamma, scheme=args.scheme,
                          rotation=getattr(args, "rotation", "fused"))
    tracker.warm_up()
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    writer = WeightsCSVWriter(out / "weights.csv", rig.names if driver is None else driver.names)
    face_writer = None if driver is None else WeightsCSVWriter(out / "face_weights.csv",
                                                               rig.names)
    rows, lat = [], []
    print(f"torchface track: live from {source.kind} {args.source} ({source.size[0]}x"
          f"{source.size[1]}, {source.fps:g} frames/s); Ctrl-C stops", file=sys.stderr)
    try:
        with open(out / "live.csv", "w", newline="") as log:
            log.write("frame,source_frame,time_s,latency_ms,face_found,score,residual_px\n")
            for n, fr in enumerate(tracker.run(source, max_frames=args.max_frames)):
                if face_writer is None:
                    writer.write([n], [fr.time_s], [fr.face_found], fr.pose[None],
                                 fr.weights[None])
                else:
                    face_writer.write([n], [fr.time_s], [fr.face_found], fr.pose[None],
                                      fr.weights[None])
                    w = torch.as_tensor(fr.weights[None])
                    writer.write([n], [fr.time_s], [fr.face_found],
                                 driver.pose(torch.as_tensor(fr.pose[None])), driver(w))
                ms = 1e3 * fr.latency_s
                lat.append(ms)
                rows.append((fr.time_s, fr.weights, fr.pose))
                log.write(f"{n},{fr.index},{fr.time_s:.4f},{ms:.2f},{int(fr.face_found)},"
                          f"{fr.score:.4f},{fr.residual_px:.3f}\n")
                state = "face" if fr.face_found else "no face"
                print(f"frame {fr.index} t={fr.time_s:.3f}s latency {ms:.1f} ms {state}",
                      flush=True)
    except KeyboardInterrupt:
        print("torchface track: stopped", file=sys.stderr)
    finally:
        writer.close()
        if face_writer is not None:
            face_writer.close()
        source.close()
    if source.stalled and rows:
        print(f"torchface track: note: {args.source} stopped sending frames (silent for "
              f"{source.stall_s:g} s, or closed); the {len(rows)} frames tracked are kept",
              file=sys.stderr)
    if not rows:  # nothing tracked: nothing left behind
        for name in ("weights.csv", "face_weights.csv", "live.csv"):
            (out / name).unlink(missing_ok=True)
        if created:
            with contextlib.suppress(OSError):
                out.rmdir()
        raise CommandError(f"{args.source}: no frames")
    times = np.array([r[0] for r in rows])
    W = np.stack([r[1] for r in rows])
    P = np.stack([r[2] for r in rows])
    wrote = write_live_link_csv(out / "live_link.csv", rig.names, times, W, P, source.fps)
    a = np.asarray(lat)
    print(f"live: {len(a)} frames tracked, {source.dropped} skipped as late; latency median "
          f"{np.median(a):.1f} ms, 95th percentile {np.percentile(a, 95):.1f} ms, max "
          f"{a.max():.1f} ms -> {out}/weights.csv, live.csv" + (", live_link.csv" if wrote else ""))
    return 0
