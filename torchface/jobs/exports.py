"""What ``torchface track`` builds from ``weights.csv`` once a clip is tracked.

``animation.glb``, ``curves.png`` and ``live_link.csv`` (for ARKit-named rigs), and with
``--names`` ``weights_arkit.csv`` / ``weights_facs.csv``: block by block from the CSV
(:func:`export_streamed`, memory independent of the track's length), or from the whole CSV
with ``preview.mp4`` (:func:`export_whole`, which needs every frame's landmarks anyway).
"""

from __future__ import annotations

__all__ = ["CURVE_POINTS", "envelope", "export_names", "export_streamed", "export_whole"]

#: at most this many points per curve in curves.png (a long track is drawn as its envelope)
CURVE_POINTS = 4000


def envelope(blocks, T: int, points: int):
    """Times, weights and face flags of a track for plotting, at most ``points`` rows: a long
    track is cut into buckets and each bucket drawn by its minimum and maximum (peaks kept)."""
    import numpy as np

    if T <= points:
        parts = list(blocks)
        return (np.concatenate([p["time_s"] for p in parts]),
                np.concatenate([p["weights"] for p in parts]),
                np.concatenate([p["face_found"] for p in parts]))
    n_b = points // 2
    size = -(-T // n_b)
    n_b = -(-T // size)
    t_lo, t_hi = np.full(n_b, np.nan), np.full(n_b, np.nan)
    w_lo = w_hi = None
    found = np.ones(n_b, bool)
    for p in blocks:
        b = (p["frame"] // size).astype(np.int64)
        w = p["weights"]
        if w_lo is None:
            w_lo = np.full((n_b, w.shape[1]), np.inf)
            w_hi = np.full((n_b, w.shape[1]), -np.inf)
        np.minimum.at(w_lo, b, w)
        np.maximum.at(w_hi, b, w)
        np.fmin.at(t_lo, b, p["time_s"])
        np.fmax.at(t_hi, b, p["time_s"])
        np.logical_and.at(found, b, p["face_found"])
    keep = np.isfinite(t_lo)
    t = np.stack([t_lo[keep], t_hi[keep]], 1).reshape(-1)
    w = np.stack([w_lo[keep], w_hi[keep]], 1).reshape(-1, w_lo.shape[1])
    f = np.repeat(found[keep], 2)
    # a one-frame bucket has equal times: nudge so times still increase
    same = np.r_[False, np.diff(t) <= 0]
    t[same] = t[np.flatnonzero(same) - 1] + 1e-9
    return t, w, f


def _plot_memory():
    """Agg draws a long track's min/max envelope (a dense zig-zag) with memory that grows with
    the area it covers; drawing the path in chunks keeps it flat."""
    import matplotlib

    return matplotlib.rc_context({"agg.path.chunksize": 500})


def export_names(out, rig, csv_path, kind: str) -> None:
    """``weights_<kind>.csv``: the weights in ARKit or FACS AU names, block by block."""
    from torchface.export.csv import WeightsCSVWriter, iter_weights_csv
    from torchface.jobs.outputs import atomic_path
    from torchface.names import convert_weights

    with atomic_path(out / f"weights_{kind}.csv") as tmp:
        writer = None
        for d in iter_weights_csv(csv_path):
            conv, names = convert_weights(d["weights"], rig.names, kind)
            if writer is None:
                writer = WeightsCSVWriter(tmp, names)
            writer.write(d["frame"], d["time_s"], d["face_found"], d["pose"], conv.numpy())
        if writer is not None:
            writer.close()


def export_streamed(out, rig, csv_path, T, fps, yfov, face=None):
    """glb, curves.png and live_link.csv from weights.csv block by block: memory independent
    of the track's length. ``face``: ``(tracking rig, its weights CSV)`` for Live Link where
    an avatar is driven (default ``(rig, csv_path)``)."""
    from torchface.export.csv import has_live_link, iter_weights_csv, write_live_link_csv
    from torchface.export.gltf_stream import write_animation_glb_stream
    from torchface.export.video import write_curves_png
    from torchface.jobs.outputs import atomic_path

    rows = iter_weights_csv
    n_found = [0]

    def counted():
        for d in rows(csv_path):
            n_found[0] += int(d["face_found"].sum())
            yield d

    t, w, f = envelope(counted(), T, CURVE_POINTS)
    with atomic_path(out / "animation.glb") as tmp:
        write_animation_glb_stream(
            tmp, rig, lambda: ((d["time_s"], d["weights"], d["pose"]) for d in rows(csv_path)),
            fps=fps, yfov=yfov)
    with atomic_path(out / "curves.png") as tmp, _plot_memory():
        write_curves_png(tmp, w, rig.names, t, f)
    ll_rig, ll_csv = face or (rig, csv_path)
    wrote_ll = has_live_link(ll_rig.names)
    if wrote_ll:
        with atomic_path(out / "live_link.csv") as tmp:
            for i, d in enumerate(rows(ll_csv)):
                write_live_link_csv(tmp, ll_rig.names, d["time_s"], d["weights"], d["pose"],
                                    fps, append=i > 0)
    return n_found[0], wrote_ll


def export_whole(out, rig, csv_path, T, fps, yfov, sol, info, acc, preview_frames=None,
                 face=None):
    """All exports with the preview video (which needs every frame's landmarks anyway).
    ``face``: ``(tracking rig, its weights CSV)`` where an avatar (``rig``) is driven: Live
    Link and the preview's overlay are the tracking face's, its side panel the avatar."""
    import numpy as np
    import torch

    from torchface.export.csv import read_weights_csv, write_live_link_csv
    from torchface.export.gltf import write_animation_glb
    from torchface.export.video import write_curves_png, write_preview
    from torchface.jobs.outputs import atomic_path

    data = read_weights_csv(csv_path)
    found = data["face_found"]
    face_rig, face_csv = face or (rig, csv_path)
    fdata = data if face_csv == csv_path else read_weights_csv(face_csv)
    with atomic_path(out / "animation.glb") as tmp:
        write_animation_glb(tmp, rig, data["weights"], pose=data["pose"], fps=fps,
                            times=data["time_s"], yfov=yfov)
    t, w, f = envelope(iter([data]), T, CURVE_POINTS)
    with atomic_path(out / "curves.png") as tmp, _plot_memory():
        write_curves_png(tmp, w, rig.names, t, f)
    with atomic_path(out / "live_link.csv") as tmp:
        wrote_ll = write_live_link_csv(tmp, face_rig.names, fdata["time_s"],
                                       fdata["weights"], fdata["pose"], fps)
    lm = fit = None
    if acc["frames"]:
        frames = np.concatenate(acc["frames"])
        lm_new = np.concatenate(acc["landmarks"])
        fit_new = np.concatenate(acc["fitted"])
        lm = np.full((T, *lm_new.shape[1:]), np.nan, np.float32)
        fit = np.full((T, *fit_new.shape[1:]), np.nan, np.float32)
        pos = np.searchsorted(data["frame"], frames)
        lm[pos], fit[pos] = lm_new, fit_new
    if fit is not None:
        # frames from an earlier run (--resume): their fitted landmarks from the CSV
        miss = ~np.isfinite(fit).all((1, 2))
        if miss.any():
            w_m = torch.from_numpy(fdata["weights"][miss]).to(face_rig.dtype)
            p_m = torch.from_numpy(fdata["pose"][miss]).to(face_rig.dtype)
            fit[miss] = sol.project_fitted(p_m, w_m).numpy()
    with atomic_path(out / "preview.mp4") as tmp:
        images = info.get("frame_source")
        if images is None:  # --faces all: a face's landmarks, drawn over the source's frames
            images = preview_frames
        write_preview(tmp, face_rig, fdata["weights"], fdata["pose"], sol.camera,
                      info["image_size"], fps=fps, frames=images,
                      face_found=found, landmarks=lm, fitted=fit, progress=None,
                      panel=None if face is None or face_rig is rig
                      else (_with_eyes(rig), data["weights"]))
    return int(found.sum()), wrote_ll


def _with_eyes(avatar):
    """The avatar for the preview's panel: where it has no iBUG-68 landmarks, a copy with
    them placed on a render (so the panel paints its eyes and inner mouth, not holes)."""
    if "ibug68" in avatar.landmarks:
        return avatar
    from torchface.video.landmarks.schemes import ibug68_from_render

    ids = ibug68_from_render(avatar)
    if ids is None:
        return avatar
    import copy

    shown = copy.deepcopy(avatar)
    shown.add_landmarks("ibug68", ids)
    return shown
