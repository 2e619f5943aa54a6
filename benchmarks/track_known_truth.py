"""Video tracking against known truth: render the ICT head, detect, track, compare.

Each *take* is a clip of the ICT FaceKit head (the whole head with eyeballs, teeth and mouth
socket; the face region is the rig tracked) rendered with torchface's own software renderer
(:func:`torchface.render.raster.render_mesh`, per-vertex colours: skin, lips, brows, dark
irises, a dark mouth interior) at known blendshape weights and head pose, through a pinhole
camera of known focal length, written to an MP4. The clip then goes through the real pipeline:
MediaPipe's detector and face mesh on ``cv2.dnn`` and :func:`torchface.track` with the given
options (by default none: no focal length, no neutral frame).

Schedules are random per take (seeded): smooth bumps of blinks, winks, brows up and down, jaw,
(asymmetric) smiles, pucker, funnel and cheek puff, with rests in between and the first frames
neutral; the head turns in yaw, pitch and roll. Reported per shape group: Pearson r between
truth and estimate, MAE, gain (least-squares slope of estimate on truth), plus the MAE over all
active channels, the false activation (mean estimate on the channels that are never active)
and the head rotation error (degrees).

Usage::

    python benchmarks/track_known_truth.py                      # defaults, the 8 takes
    python benchmarks/track_known_truth.py --takes 3 --frames 150 --out results.md
    python benchmarks/track_known_truth.py --track-kw '{"focal": 900}'
    python benchmarks/track_known_truth.py --no-rest   # a take that never rests (HELD)
    python benchmarks/track_known_truth.py --takes 3 --mediapipe-head  # MediaPipe's head beside
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchface import load_rig  # noqa: E402
from torchface.geometry.camera import PinholeCamera  # noqa: E402
from torchface.render.raster import render_mesh  # noqa: E402

DATA = ROOT.parent / "shared/data/ict-facekit"

#: shape groups reported (and scheduled)
GROUPS = {
    "blink": ["eyeBlink_L", "eyeBlink_R"],
    "browUp": ["browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R"],
    "browDown": ["browDown_L", "browDown_R"],
    "jaw": ["jawOpen"],
    "smile": ["mouthSmile_L", "mouthSmile_R"],
    "pucker/funnel": ["mouthPucker", "mouthFunnel"],
    "cheekPuff": ["cheekPuff_L", "cheekPuff_R"],
}
#: events of a schedule: name -> {shape: relative amplitude}
EVENTS = {
    "blink": {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0},
    "wink_L": {"eyeBlink_L": 1.0},
    "wink_R": {"eyeBlink_R": 1.0},
    "browUp": {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0, "browOuterUp_L": 0.8,
               "browOuterUp_R": 0.8},
    "browDown": {"browDown_L": 1.0, "browDown_R": 1.0},
    "jaw": {"jawOpen": 1.0},
    "smile": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0},
    "smile_L": {"mouthSmile_L": 1.0, "mouthSmile_R": 0.3},
    "pucker": {"mouthPucker": 1.0},
    "funnel": {"mouthFunnel": 1.0},
    "cheekPuff": {"cheekPuff_L": 1.0, "cheekPuff_R": 1.0},
}
#: which face region an event uses (events of one region do not overlap)
REGION = {"blink": "eyes", "wink_L": "eyes", "wink_R": "eyes", "browUp": "brows",
          "browDown": "brows", "jaw": "mouth", "smile": "mouth", "smile_L": "mouth",
          "pucker": "mouth", "funnel": "mouth", "cheekPuff": "mouth"}


# --------------------------------------------------------------------------------------------
# the head and its colours
# --------------------------------------------------------------------------------------------
def _ranges(spans):
    return np.concatenate([np.arange(a, b + 1) for a, b in spans])


def head_model():
    """``(rig, faces_kept (F, 3), colours (V, 3))`` of the ICT head for rendering.

    The see-through helper meshes of the kit (lacrimal fluid, eye blend, eye occlusion) are
    left out; the eyelashes stay, dark, as they mark the lid edge the way real lashes do.
    """
    rig = load_rig(DATA / "ict_head.npz")
    d = np.load(DATA / "ict_head.npz")
    V = d["neutral"].shape[0]
    faces = d["faces"].astype(np.int64)
    drop = np.zeros(V, bool)
    drop[_ranges([(24591, 25350)])] = True
    keep = ~drop[faces].any(1)
    col = np.tile(np.array([0.80, 0.60, 0.50]), (V, 1))
    n = d["neutral"]
    lm = d["landmarks_ibug68"]
    face = np.arange(9409)

    def near(points, radius, region=face):
        dist = np.linalg.norm(n[region][:, None] - n[points][None], axis=-1).min(1)
        return region[dist < radius]

    # lips: vertices near the lip line (the outer and inner lip landmarks)
    lips = near(lm[48:68], 0.45)
    col[lips] = (0.62, 0.30, 0.30)
    # brows: a band around the brow landmarks, slightly above them
    brow = n[lm[17:27]] + np.array([0, 0.25, 0])
    brow_pts = np.concatenate([brow[i] + np.linspace(0, 1, 6)[:, None] * (brow[i + 1] - brow[i])
                               for i in (0, 1, 2, 3, 5, 6, 7, 8)])
    bd = np.linalg.norm(n[face][:, None] - brow_pts[None], axis=-1).min(1)
    col[face[bd < 0.6]] = (0.28, 0.20, 0.16)
    col[_ranges([(11248, 13293)])] = (0.22, 0.08, 0.08)  # mouth socket
    col[_ranges([(13294, 14061)])] = (0.15, 0.10, 0.10)  # eye sockets
    col[_ranges([(14062, 17038)])] = (0.45, 0.15, 0.15)  # gums and tongue
    col[_ranges([(17039, 21450)])] = (0.85, 0.83, 0.75)  # teeth
    # the eyeballs: white, a dark iris and a black pupil around each ball's forward axis
    for a, b in ((21451, 23020), (23021, 24590)):
        ball = np.arange(a, b + 1)
        centre = (n[ball].min(0) + n[ball].max(0)) / 2
        u = n[ball] - centre
        cos = u[:, 2] / np.linalg.norm(u, axis=1).clip(1e-9)
        col[ball] = (0.85, 0.82, 0.80)
        col[ball[cos > np.cos(np.radians(28))]] = (0.25, 0.16, 0.10)
        col[ball[cos > np.cos(np.radians(12))]] = (0.03, 0.03, 0.03)
    col[_ranges([(25351, 26718)])] = (0.08, 0.06, 0.05)  # eyelashes
    return rig, torch.as_tensor(faces[keep]), torch.as_tensor(col, dtype=torch.float32)


# --------------------------------------------------------------------------------------------
# schedules
# --------------------------------------------------------------------------------------------
def _bump(T, start, length, amp):
    t = np.arange(T)
    x = np.clip((t - start) / max(length, 1), 0, 1)
    # raised cosine with a held top (a third of the event at full strength)
    y = np.where(x < 1 / 3, 0.5 - 0.5 * np.cos(3 * np.pi * x),
                 np.where(x < 2 / 3, 1.0, 0.5 + 0.5 * np.cos(3 * np.pi * (x - 2 / 3))))
    return amp * y * ((t >= start) & (t <= start + length))


def schedule(names, T, rng, *, rest: int = 20):
    """``(W (T, N), events list)``: random events per region, the first ``rest`` frames
    neutral."""
    W = np.zeros((T, len(names)))
    idx = {n: i for i, n in enumerate(names)}
    events = []
    by_region: dict = {}
    for ev, reg in REGION.items():
        by_region.setdefault(reg, []).append(ev)
    for reg, evs in by_region.items():
        t = rest + int(rng.integers(0, 10))
        order = list(rng.permutation(evs))
        while t < T - 12 and order:
            ev = order.pop()
            length = int(rng.integers(12, 26)) if reg == "eyes" else int(rng.integers(20, 36))
            amp = float(rng.uniform(0.6, 1.0))
            for shape, rel in EVENTS[ev].items():
                W[:, idx[shape]] += _bump(T, t, length, amp * rel)
            events.append((ev, t, length, round(amp, 2)))
            t += length + int(rng.integers(3, 12))
    return np.clip(W, 0, 1), events


def head_motion(T, rng, *, yaw=15.0, pitch=8.0, roll=5.0):
    """``(T, 3)`` yaw, pitch, roll in degrees: sums of slow sines with random phases."""
    t = np.arange(T) / T
    out = []
    for amp in (yaw, pitch, roll):
        f1, f2 = rng.uniform(0.6, 1.6, 2)
        p1, p2 = rng.uniform(0, 2 * np.pi, 2)
        out.append(amp * (0.7 * np.sin(2 * np.pi * f1 * t + p1) + 0.3 * np.sin(
            2 * np.pi * f2 * t + p2)))
    return np.stack(out, -1)


def euler_to_matrix(angles_deg):
    """``(T, 3)`` yaw (about y), pitch (about x), roll (about z), degrees -> ``(T, 3, 3)``."""
    a = np.radians(angles_deg)
    cy, sy = np.cos(a[:, 0]), np.sin(a[:, 0])
    cp, sp = np.cos(a[:, 1]), np.sin(a[:, 1])
    cr, sr = np.cos(a[:, 2]), np.sin(a[:, 2])
    o, z = np.ones_like(cy), np.zeros_like(cy)
    Ry = np.stack([cy, z, sy, z, o, z, -sy, z, cy], -1).reshape(-1, 3, 3)
    Rx = np.stack([o, z, z, z, cp, -sp, z, sp, cp], -1).reshape(-1, 3, 3)
    Rz = np.stack([cr, -sr, z, sr, cr, z, z, z, o], -1).reshape(-1, 3, 3)
    return Rz @ Ry @ Rx


# --------------------------------------------------------------------------------------------
# rendering a take
# --------------------------------------------------------------------------------------------
def render_take(path, head, W, R, *, focal, size=(640, 480), fps=30.0, face_frac=0.32):
    """Render a take to ``path`` (MP4); returns the ``(T, 6)`` true pose (tracker convention:
    axis-angle of ``R`` and ``t`` with ``X_cam = R X + t``, camera looking down ``-z``)."""
    import cv2
    from kornia.geometry.conversions import rotation_matrix_to_axis_angle

    rig, faces, colours = head
    w_img, h_img = size
    neutral = rig.neutral
    centre = neutral[:9409].mean(0)  # the head turns about the middle of the face
    width = float(neutral[:9409, 0].max() - neutral[:9409, 0].min())
    dist = focal * width / (face_frac * w_img)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        raise RuntimeError(f"cannot write {path}")
    poses = []
    Wt = torch.as_tensor(W, dtype=torch.float32)
    Rt = torch.as_tensor(R, dtype=torch.float32)
    yy = np.linspace(0, 1, h_img)[:, None, None]
    background = (np.array([0.42, 0.45, 0.50]) * (1 - 0.3 * yy) * np.ones((1, w_img, 1)))
    background = torch.as_tensor(background, dtype=torch.float32)
    for k in range(W.shape[0]):
        verts = neutral + torch.einsum("n,nvc->vc", Wt[k], rig.deltas)
        Rk = Rt[k]
        # X_gl = R (X - centre) + (0, 0, -dist)  ->  t = -R centre + (0, 0, -dist)
        t = -Rk @ centre + torch.tensor([0.0, 0.0, -dist])
        cam = PinholeCamera(focal=float(focal), rotation=Rk, translation=t)
        img = render_mesh(verts, faces, image_size=(w_img, h_img), camera=cam, color=colours,
                          background=background, light_dir=(0.3, 0.5, 1.0), ambient=0.35,
                          diffuse=0.65, specular=0.06)
        writer.write(np.ascontiguousarray(img.numpy()[..., ::-1]))
        poses.append(torch.cat([rotation_matrix_to_axis_angle(Rk), t]).numpy())
    writer.release()
    return np.stack(poses)


# --------------------------------------------------------------------------------------------
# scoring
# --------------------------------------------------------------------------------------------
def _r(a, b):
    a, b = a - a.mean(), b - b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / den) if den > 0 else float("nan")


def _gain(truth, est):
    t = truth - truth.mean()
    return float((t * (est - est.mean())).sum() / max((t * t).sum(), 1e-12))


def rotation_error_deg(pose_est, pose_true):
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix as a2m

    Re = a2m(torch.as_tensor(pose_est[:, :3], dtype=torch.float64))
    Rt = a2m(torch.as_tensor(pose_true[:, :3], dtype=torch.float64))
    M = Re @ Rt.transpose(-1, -2)
    c = ((M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return np.degrees(torch.arccos(c).numpy())


def _euler_from_matrix(R):
    """Inverse of :func:`euler_to_matrix` (``R = Rz Ry Rx``): ``(T, 3)`` yaw, pitch, roll."""
    pitch = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    yaw = np.arcsin(np.clip(-R[:, 2, 0], -1, 1))
    roll = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    return np.degrees(np.stack([yaw, pitch, roll], -1))


def score(names, W_true, W_est, pose_true, pose_est, found):
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix as a2m

    idx = {n: i for i, n in enumerate(names)}
    ok = found
    Wt, We = W_true[ok], W_est[ok]
    out = {"groups": {}}
    for g, shapes in GROUPS.items():
        cols = [idx[s] for s in shapes if W_true[:, idx[s]].max() > 0.05]
        if not cols:
            continue
        t, e = Wt[:, cols].reshape(-1), We[:, cols].reshape(-1)
        out["groups"][g] = {"r": _r(t, e), "mae": float(np.abs(t - e).mean()),
                            "gain": _gain(t, e)}
    active = W_true.max(0) > 0.05
    out["mae_active"] = float(np.abs(Wt - We)[:, active].mean())
    out["false_activation"] = float(We[:, ~active].mean())
    out["r_mean"] = float(np.nanmean([v["r"] for v in out["groups"].values()]))
    err = rotation_error_deg(pose_est[ok], pose_true[ok])
    out["rot_err_deg"] = float(err.mean())
    eu_t = _euler_from_matrix(a2m(torch.as_tensor(pose_true[ok, :3])).numpy())
    eu_e = _euler_from_matrix(a2m(torch.as_tensor(pose_est[ok, :3])).numpy())
    out["yaw_pitch_roll_bias"] = [float(x) for x in (eu_e - eu_t).mean(0)]
    out["found"] = float(found.mean())
    return out


# --------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------
TAKES = [  # (seed, focal in px): short, medium and long lenses at 640 x 480
    (1, 900.0),
    (2, 600.0),
    (3, 1300.0),
    # five more (landmark_signal.py's, used from the start of the read-out's work)
    (4, 900.0),
    (5, 700.0),
    (6, 1100.0),
    (8, 800.0),
    (9, 1000.0),
]
#: the issue's targets, per take
TARGETS = {"MAE": 0.04, "r": 0.9, "gain": (0.8, 1.2), "false act.": 0.02, "rot": 1.5}
#: --no-rest: a take that never rests (seed 7, 90 frames, f = 900 px): these shapes held
#: throughout under the random events, so the clip holds no neutral face
HELD = {"mouthSmile_L": 0.5, "mouthSmile_R": 0.5, "browInnerUp_L": 0.5, "browInnerUp_R": 0.5,
        "eyeSquint_L": 0.4, "eyeSquint_R": 0.4, "mouthFrown_L": 0.3, "mouthFrown_R": 0.3}
NO_REST_TAKE = (7, 900.0)


def mediapipe_head(names, lm_file):
    """MediaPipe's own blendshape head on the take's landmarks, as the rig's weights:
    ``(raw (T, N), neutral-subtracted (T, N))``. Its neutral is its own output over its least
    active quarter of the frames (per shape median; no truth used), subtracted and clipped
    at 0, as the issue's reference figure did with the clip's neutral frames."""
    from torchface.video import read_landmarks
    from torchface.video.landmarks.mediapipe_blendshapes import MediaPipeBlendshapes, to_rig

    lt = read_landmarks(lm_file)
    raw = to_rig(MediaPipeBlendshapes()(lt.landmarks), names).astype(np.float64)
    raw = np.nan_to_num(raw)
    quiet = np.argsort(raw.sum(1), kind="stable")[:max(1, raw.shape[0] // 4)]
    return raw, np.clip(raw - np.median(raw[quiet], 0), 0, 1)


def run(takes, frames, track_kw, workdir, *, model="auto", quiet=False, held=None,
        reference=False):
    from torchface.video import FaceTracker, detect_landmarks, read_landmarks, write_landmarks
    from torchface.video.tracking.tracker import track

    head = head_model()
    face_rig = load_rig(DATA / "ict_face.npz")
    names = list(face_rig.names)
    results = []
    for seed, focal in takes:
        rng = np.random.default_rng(seed)
        W, events = schedule(names, frames, rng, rest=0 if held else 20)
        for shape, v in (held or {}).items():
            W[:, names.index(shape)] = np.maximum(W[:, names.index(shape)], v)
        angles = head_motion(frames, rng)
        R = euler_to_matrix(angles)
        video = Path(workdir) / ("noneutral.mp4" if held else f"take{seed}.mp4")
        t0 = time.perf_counter()
        if not video.exists():
            pose_true = render_take(video, head, W, R, focal=focal)
            np.save(video.with_suffix(".pose.npy"), pose_true)
        pose_true = np.load(video.with_suffix(".pose.npy"))
        t1 = time.perf_counter()
        # the detector's landmarks are kept beside the clip (same numbers as tracking the
        # video itself, which runs the same detector frame by frame)
        lm_file = video.with_name(f"{video.stem}_{model}.landmarks.npz")
        if not lm_file.exists():
            write_landmarks(lm_file, detect_landmarks(str(video),
                                                      tracker=FaceTracker(model=model)))
        res = track(read_landmarks(lm_file), face_rig, **track_kw)
        t2 = time.perf_counter()
        s = score(names, W, res.weights.double().numpy(), pose_true,
                  res.pose.double().numpy(), res.face_found.numpy())
        s.update(seed=seed, focal=focal, render_s=t1 - t0, track_s=t2 - t1,
                 focal_used=float(res.camera[0, 0]), scheme=res.scheme, events=events,
                 neutral_activation=res.info.neutral_activation)
        if not quiet:
            print(json.dumps({k: v for k, v in s.items() if k != "events"}), flush=True)
        results.append(s)
        if reference:  # MediaPipe's head on the same landmarks (no pose: rotation not scored)
            for label, Wm in zip(("MediaPipe head, raw", "MediaPipe head, neutral subtracted"),
                                 mediapipe_head(names, lm_file), strict=True):
                m = score(names, W, Wm, pose_true, pose_true, res.face_found.numpy())
                m.update(seed=seed, focal=focal, focal_used=float("nan"), scheme=res.scheme,
                         label=label, rot_err_deg=float("nan"))
                results.append(m)
    return results


def targets_met(s) -> str:
    """Which of the issue's targets a take meets: MAE over active channels <= 0.04, every
    group's r >= 0.9, blink and brow gains within 0.8-1.2, false activation <= 0.02, rotation
    error <= 1.5 degrees; "all" or the ones missed."""
    g = s["groups"]
    missed = []
    if not s["mae_active"] <= TARGETS["MAE"]:
        missed.append("MAE")
    if any(not v["r"] >= TARGETS["r"] for v in g.values()):
        missed.append("r " + ",".join(k for k, v in g.items() if not v["r"] >= TARGETS["r"]))
    lo, hi = TARGETS["gain"]
    bad = [k for k in ("blink", "browUp", "browDown") if k in g and not lo <= g[k]["gain"] <= hi]
    if bad:
        missed.append("gain " + ",".join(bad))
    if not s["false_activation"] <= TARGETS["false act."]:
        missed.append("false act.")
    if not s["rot_err_deg"] <= TARGETS["rot"]:
        missed.append("rot")
    return "all" if not missed else "missed: " + "; ".join(missed)


def table(results, label):
    lines = []
    for s in results:
        g = s["groups"]
        cells = " | ".join(f"{g[k]['r']:.2f} / {g[k]['mae']:.3f} / {g[k]['gain']:.2f}"
                           if k in g else "-" for k in GROUPS)
        bias = ", ".join(f"{b:+.1f}" for b in s["yaw_pitch_roll_bias"])
        rot = "-" if np.isnan(s["rot_err_deg"]) else f"{s['rot_err_deg']:.2f} ({bias})"
        used = "-" if np.isnan(s["focal_used"]) else f"{s['focal_used']:.0f}"
        name = s.get("label", label)
        lines.append(f"| {name} ({s['scheme'][9:] or '68'}) | {s['seed']} (f {s['focal']:.0f}, "
                     f"used {used}) | {s['mae_active']:.3f} | {s['r_mean']:.2f} | {cells} | "
                     f"{s['false_activation']:.3f} | {rot} | {targets_met(s)} |")
    return lines


def header():
    groups = " | ".join(GROUPS)
    return [f"| setting | take | MAE active | mean r | {groups} | false act. | rot. err deg "
            "(yaw, pitch, roll bias) | issue targets |",
            "| --- | --- | --- | --- | " + " | ".join("---" for _ in GROUPS)
            + " | --- | --- | --- |"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--takes", type=int, default=len(TAKES),
                    help=f"the first N of the {len(TAKES)} takes")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--track-kw", default="{}", help="JSON keyword arguments for track()")
    ap.add_argument("--label", default=None)
    ap.add_argument("--model", default="auto", choices=("auto", "478", "468"),
                    help="landmark network (default: 478 where installed)")
    ap.add_argument("--workdir", default=None, help="keep the rendered clips here")
    ap.add_argument("--out", default=None, help="append the table rows to this markdown file")
    ap.add_argument("--no-rest", action="store_true",
                    help="instead: the take without a neutral face (HELD shapes held "
                         "throughout, 90 frames)")
    ap.add_argument("--real", default=None, metavar="MP4",
                    help="instead: the real-clip check on WolfgangLanger_Pexels.mp4")
    ap.add_argument("--still", default=None, help="with --real: write frames + avatar PNG")
    ap.add_argument("--mediapipe-head", action="store_true",
                    help="also score MediaPipe's own blendshape head on the same landmarks "
                         "(478 network; raw and with its neutral subtracted)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.real:
        print(json.dumps(real_clip(args.real, args.still, args.model, args.mediapipe_head,
                                   **json.loads(args.track_kw))))
        return
    kw = json.loads(args.track_kw)
    label = args.label or (f"`{args.track_kw}`" if kw else "defaults")
    takes, frames, held = TAKES[:args.takes], args.frames, None
    if args.no_rest:
        takes, frames, held = [NO_REST_TAKE], 90, HELD
        label += " (no rest)"
    if args.workdir:
        Path(args.workdir).mkdir(parents=True, exist_ok=True)
        results = run(takes, frames, kw, args.workdir, model=args.model, held=held,
                      reference=args.mediapipe_head)
    else:
        with tempfile.TemporaryDirectory() as tmp:
            results = run(takes, frames, kw, tmp, model=args.model, held=held,
                          reference=args.mediapipe_head)
    lines = table(results, label)
    print("\n".join(header() + lines))
    if args.out:
        with open(args.out, "a") as f:
            f.write("\n".join(lines) + "\n")



def real_clip(path, still=None, model="auto", reference=False, **track_kw):
    """The real-video check: eyeBlink while the eyes are shut (crying, frames 20-60) and
    mouthSmile in the crying (frames 20-100) against the laugh (300-450) of py-feat's
    ``WolfgangLanger_Pexels.mp4``; optionally a still (frames beside the avatar) as PNG."""
    import cv2

    from torchface.video import FaceTracker
    from torchface.video.tracking.tracker import track

    rig = load_rig(DATA / "ict_face.npz")
    res = track(str(path), rig, tracker=FaceTracker(model=model), **track_kw)
    W = res.weights.double().numpy()
    i = {n: k for k, n in enumerate(rig.names)}
    blink = W[20:60][:, [i["eyeBlink_L"], i["eyeBlink_R"]]].mean()
    smile = [i["mouthSmile_L"], i["mouthSmile_R"]]
    cry, laugh = W[20:100][:, smile].mean(), W[300:450][:, smile].mean()
    out = {"blink_eyes_shut": float(blink), "smile_crying": float(cry),
           "smile_laugh": float(laugh), "focal": float(res.camera[0, 0]),
           "scheme": res.scheme, "at_upper_bound": float((W >= 0.999).any(1).mean()),
           "neutral_activation": res.info.neutral_activation}
    if reference and res.scheme == "mediapipe478":
        # MediaPipe's own head on the same landmarks, the same frames
        from torchface.video.landmarks.mediapipe_blendshapes import MediaPipeBlendshapes, to_rig

        M = np.nan_to_num(to_rig(MediaPipeBlendshapes()(res.landmarks.numpy()), rig.names))
        out["mediapipe_head"] = {
            "blink_eyes_shut": float(M[20:60][:, [i["eyeBlink_L"], i["eyeBlink_R"]]].mean()),
            "smile_crying": float(M[20:100][:, smile].mean()),
            "smile_laugh": float(M[300:450][:, smile].mean())}
    if still is not None:
        cap = cv2.VideoCapture(str(path))
        tiles = []
        for k in (40, 200, 360):
            cap.set(cv2.CAP_PROP_POS_FRAMES, k)
            _, frame = cap.read()
            h = frame.shape[0]
            verts = rig.neutral + torch.einsum("n,nvc->vc", res.weights[k].float(), rig.deltas)
            face = render_mesh(verts, rig.faces, image_size=(h, h))
            tiles.append(np.concatenate([frame, face.numpy()[..., ::-1]], 1))
            cv2.putText(tiles[-1], f"frame {k}", (8, 24), 0, 0.7, (0, 255, 0), 2)
        cv2.imwrite(str(still), np.concatenate(tiles, 0))
    return out


if __name__ == "__main__":
    main()
