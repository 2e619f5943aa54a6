"""``torchface track`` against MediaPipe's own blendshape head on real clips (issue #26, parts 2-3).

Both tools are read on the same 51 ARKit names (MediaPipe has no ``tongueOut``): torchface from
``live_link.csv`` (``torchface
track CLIP --out D --no-preview``, defaults otherwise; ``--no-preview`` only skips the preview
video), MediaPipe from FaceLandmarker's 52 blendshape scores (MediaPipe Tasks 0.10.21 in its
own venv, VIDEO mode, the ``face_landmarker.task`` bundle found or installed the way
``benchmarks/track_vs_mediapipe.py`` does).

1. **Mirror consistency.** Every clip is flipped left-right frame by frame (``cv2.flip(f, 1)``,
   written with ``cv2.VideoWriter`` ``mp4v`` into ``--work``) and tracked again. The mirror's
   curves with Left and Right swapped (``eyeBlinkLeft <-> eyeBlinkRight``, ``eyeLookInLeft <->
   eyeLookInRight``, ...; unsided channels stay) should equal the clip's. Reported: the mean
   absolute difference over the 51 channels and the frames where both runs found a face, raw
   and with each run's per-channel 10th percentile subtracted. As a floor, the clip is also
   re-encoded *without* flipping (the same writer) and tracked: that difference is what
   re-encoding alone costs.
2. **Labelled events.** ``benchmarks/data/real_clips/labels.json`` holds, per clip, rest
   frames, events (a window ``[a, b)`` and the channel groups that must rise) and quiet windows
   (groups that must stay low), labelled by looking at the frames (contact sheets beside it,
   ``--sheets`` writes them). A group is an ARKit name or a prefix of names (``mouthSmile`` =
   the mean of ``mouthSmileLeft`` and ``mouthSmileRight``). Each tool's curves have its own
   rest subtracted, per channel: the mean over the clip's labelled rest frames where it has
   them, else the clip's 10th percentile (which one is printed per clip). An event passes when
   the group's window mean minus rest is >= ``--rise`` (0.15); a quiet window when it is <=
   ``--quiet`` (0.10). Frames without a face (per tool) are left out of every mean.

Every run is cached under ``--work`` (mirrored clips, each tool's curves, a stamp with the
command and its time), so a re-run only re-scores.

    .venv/bin/python benchmarks/real_clips.py --work /tmp/rc_work [--threads 1]
        [--mediapipe-venv /tmp/mpvenv] [--torchface-rev HEAD] [--also NAME=ARGS ...]
        [--sheets] [--out benchmarks/results/real_clips.md]

torchface runs from a ``git archive`` of ``--torchface-rev`` (so edits made to the working
tree meanwhile do not reach the runs); ``--also`` adds further torchface settings as
diagnosis beside the defaults (the report has a column each).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MEDIA = ROOT / ".media" / "feat" / "tests" / "data"
DATA = ROOT / "benchmarks" / "data" / "real_clips"
CLIPS = ("WolfgangLanger_Pexels.mp4", "single_face.mp4", "face_noface.mov", "noface_face.mov")
VARIANTS = ("orig", "mirror", "recode")  # the clip, its mirror, re-encoded unflipped

#: the script run in MediaPipe's venv: per frame a face flag, the landmarks' pixel box and the
#: 51 ARKit scores (``_neutral`` dropped), one CSV row a frame
MP_SCRIPT = r'''
import csv, sys
import cv2
import mediapipe as mp
from mediapipe.tasks import python as mpp
from mediapipe.tasks.python import vision
video, task, out = sys.argv[1], sys.argv[2], sys.argv[3]
names = sys.argv[4].split(",")
opts = vision.FaceLandmarkerOptions(
    base_options=mpp.BaseOptions(model_asset_path=task),
    running_mode=vision.RunningMode.VIDEO, num_faces=1,
    output_face_blendshapes=True)
lm = vision.FaceLandmarker.create_from_options(opts)
cap = cv2.VideoCapture(video)
fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
n = 0
with open(out, "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["frame", "face", "x0", "y0", "x1", "y1"] + names)
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        H, W = frame.shape[:2]
        img = mp.Image(image_format=mp.ImageFormat.SRGB,
                       data=cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        res = lm.detect_for_video(img, int(round(n * 1000.0 / fps)))
        if res.face_landmarks and res.face_blendshapes:
            pts = res.face_landmarks[0]
            xs = [p.x * W for p in pts]
            ys = [p.y * H for p in pts]
            s = {c.category_name: c.score for c in res.face_blendshapes[0]}
            w.writerow([n, 1, min(xs), min(ys), max(xs), max(ys)] + [s[k] for k in names])
        else:
            w.writerow([n, 0] + ["nan"] * (4 + len(names)))
        n += 1
cap.release()
lm.close()
print(n)
'''


def arkit_names() -> tuple:
    """The 51 ARKit names both tools give, in Apple's order: MediaPipe's head has no
    ``tongueOut`` (its 52nd score is ``_neutral``)."""
    from torchface.names import ARKIT_SHAPES

    return tuple(n for n in ARKIT_SHAPES if n != "tongueOut")


def mirror_name(name: str) -> str:
    """The ARKit channel a left-right mirror turns ``name`` into (Left <-> Right)."""
    if name.endswith("Left"):
        return name[:-4] + "Right"
    if name.endswith("Right"):
        return name[:-5] + "Left"
    return name


def _stem(clip: str) -> str:
    return Path(clip).stem


def write_variant(src: Path, dst: Path, flip: bool) -> Path:
    """``src`` re-encoded into ``dst`` (``mp4v``), each frame flipped left-right if ``flip``;
    cached (kept when ``dst`` exists)."""
    import cv2

    if dst.exists():
        return dst
    dst.parent.mkdir(parents=True, exist_ok=True)
    cap = cv2.VideoCapture(str(src))
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    W = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
    H = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    tmp = dst.with_suffix(".part.mp4")
    out = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        out.write(cv2.flip(frame, 1) if flip else frame)
        n += 1
    cap.release()
    out.release()
    tmp.rename(dst)
    print(f"  wrote {dst.name} ({n} frames{', flipped' if flip else ''})", file=sys.stderr)
    return dst


def source_of(clip: str, variant: str, work: Path) -> Path:
    src = MEDIA / clip
    if variant == "orig":
        return src
    return write_variant(src, work / "clips" / f"{_stem(clip)}_{variant}.mp4",
                         flip=variant == "mirror")


def _env(threads: str) -> dict:
    env = dict(os.environ)
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env.pop(k, None)
        if threads != "default":
            env[k] = threads
    return env


def _cached(out: Path, cmd: list, env: dict, product: Path, cwd: Path | None = None) -> dict:
    """Run ``cmd`` unless ``out/stamp.json`` says the same command already finished."""
    stamp = out / "stamp.json"
    if stamp.exists() and product.exists():
        st = json.loads(stamp.read_text())
        if st.get("cmd") == [str(c) for c in cmd]:
            return st
    out.mkdir(parents=True, exist_ok=True)
    print(f"  running {' '.join(map(str, cmd))}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({r.returncode}): "
                           f"{r.stderr.strip()[-2000:]}")
    (out / "stderr.txt").write_text(r.stderr)
    st = {"cmd": [str(c) for c in cmd], "wall_s": round(wall, 1),
          "date": time.strftime("%Y-%m-%d %H:%M")}
    stamp.write_text(json.dumps(st, indent=1))
    return st


def torchface_copy(rev: str, work: Path) -> tuple[str, Path]:
    """The package as committed at ``rev`` (``git archive``), in ``work/src/<sha>``: the
    runs use that copy, so edits others make to the working tree meanwhile do not reach
    them. Returns (sha, folder)."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", f"{rev}^{{commit}}"],
                         capture_output=True, text=True, check=True).stdout.strip()
    dst = work / "src" / sha[:12]
    if not (dst / "torchface" / "__main__.py").exists():
        dst.mkdir(parents=True, exist_ok=True)
        arc = subprocess.run(["git", "-C", str(ROOT), "archive", sha, "torchface"],
                             capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(dst)], input=arc, check=True)
    return sha, dst


def run_torchface(src: Path, out: Path, threads: str, copy: Path, extra: list = ()) -> dict:
    """``python -m torchface track SRC --out OUT/track --no-preview EXTRA`` from ``copy``
    (its folder first on the path; cwd there too, since ``-m`` puts cwd first)."""
    cmd = [sys.executable, "-m", "torchface", "track", str(src), "--out", str(out / "track"),
           "--no-preview", *extra]
    env = _env(threads)
    env["PYTHONPATH"] = str(copy)
    return _cached(out, cmd, env, out / "track" / "live_link.csv", cwd=copy)


def parse_also(specs: list) -> list[tuple[str, str]]:
    """``NAME=ARGS`` -> (name, args); ``{rest}`` in ARGS stands for the clip's first labelled
    rest window as ``A:B``."""
    out = []
    for spec in specs:
        name, sep, extra = spec.partition("=")
        if not sep or not name.strip() or not name.replace("-", "").replace("_", "").isalnum():
            raise SystemExit(f"real_clips.py: error: --also {spec!r}: expected NAME=ARGS")
        out.append((name.strip(), extra.strip()))
    return out


def also_args(extra: str, clip: str, labels: dict) -> list | None:
    """The extra torchface arguments for ``clip`` (None: the clip has no rest to give)."""
    if "{rest}" in extra:
        rest = labels.get("clips", {}).get(_stem(clip), {}).get("rest") or []
        if not rest:
            return None
        extra = extra.replace("{rest}", f"{rest[0][0]}:{rest[0][1]}")
    return extra.split()


def read_torchface(out: Path) -> tuple[np.ndarray, np.ndarray]:
    """(T, 51) ARKit curves in :func:`arkit_names` order from ``live_link.csv`` and (T,)
    face_found from ``weights.csv``; frames without a face are NaN."""
    from torchface.export.csv import read_weights_csv

    names = arkit_names()
    with open(out / "track" / "live_link.csv") as f:
        rows = list(csv.reader(f))
    head = [h[0].lower() + h[1:] for h in rows[0]]
    idx = [head.index(n) for n in names]
    curves = np.array([[float(r[i]) for i in idx] for r in rows[1:]])
    found = read_weights_csv(out / "track" / "weights.csv")["face_found"].astype(bool)
    if len(found) != len(curves):
        raise ValueError(f"{out}: {len(found)} weights rows, {len(curves)} live_link rows")
    curves[~found] = np.nan
    return curves, found


def run_mediapipe(mp: tuple, src: Path, out: Path) -> dict:
    py, task, _ = mp
    script = out.parent / "rc_mediapipe.py"
    if not script.exists() or script.read_text() != MP_SCRIPT:
        script.parent.mkdir(parents=True, exist_ok=True)
        script.write_text(MP_SCRIPT)
    cmd = [str(py), str(script), str(src), str(task), str(out / "scores.csv"),
           ",".join(arkit_names())]
    return _cached(out, cmd, dict(os.environ), out / "scores.csv")


def read_mediapipe(out: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, 51) scores (NaN without a face), (T,) face flags, (T, 4) landmark boxes."""
    data = np.genfromtxt(out / "scores.csv", delimiter=",", skip_header=1, ndmin=2)
    found = data[:, 1] > 0.5
    return data[:, 6:], found, data[:, 2:6]


# ----------------------------------------------------------------------------- scoring

def group(name: str) -> list[int]:
    """Indices of the ARKit channels a label's group names: the exact name, else every
    name it prefixes."""
    names = arkit_names()
    if name in names:
        return [names.index(name)]
    ids = [i for i, n in enumerate(names) if n.startswith(name)]
    if not ids:
        raise ValueError(f"labels.json: {name!r} names no ARKit channel")
    return ids


def mirror_diff(a: np.ndarray, b: np.ndarray, flip: bool, rest_sub: bool) -> dict:
    """Mean |a - swap(b)| over channels and the frames where both have a face (``swap`` the
    Left <-> Right renaming when ``flip``); ``rest_sub``: each run's per-channel 10th
    percentile subtracted first. Also each channel's own mean (the worst three kept)."""
    names = arkit_names()
    perm = [names.index(mirror_name(n)) for n in names] if flip else list(range(len(names)))
    b = b[:, perm]
    T = min(len(a), len(b))
    a, b = a[:T], b[:T]
    both = ~np.isnan(a).any(1) & ~np.isnan(b).any(1)
    a, b = a[both], b[both]
    if rest_sub and len(a):
        a = a - np.percentile(a, 10, axis=0)
        b = b - np.percentile(b, 10, axis=0)
    d = np.abs(a - b)
    per = d.mean(0) if len(d) else np.full(len(names), np.nan)
    worst = [(names[i], float(per[i])) for i in np.argsort(-np.nan_to_num(per))[:3]]
    return {"mad": float(d.mean()) if d.size else float("nan"), "frames": int(both.sum()),
            "level": float(np.abs(a).mean()) if a.size else float("nan"), "worst": worst}


def rest_of(curves: np.ndarray, rest: list) -> tuple[np.ndarray, str]:
    """Per-channel rest level: the mean over the labelled rest windows' frames with a face,
    else the 10th percentile over the clip's frames with a face."""
    if rest:
        ids = np.concatenate([np.arange(a, min(b, len(curves))) for a, b in rest])
        x = curves[ids]
        x = x[~np.isnan(x).any(1)]
        if len(x):
            return x.mean(0), f"labelled rest ({len(x)} frames)"
    x = curves[~np.isnan(curves).any(1)]
    return np.percentile(x, 10, axis=0), "10th percentile"


def window_level(curves: np.ndarray, rest: np.ndarray, frames: list, groups: list) -> float:
    """Mean over the window's frames with a face of the groups' channels, rest subtracted."""
    a, b = frames
    x = curves[a:min(b, len(curves))] - rest
    x = x[~np.isnan(x).any(1)]
    if not len(x):
        return float("nan")
    ids = sorted({i for g in groups for i in group(g)})
    return float(x[:, ids].mean())


def score_clip(lab: dict, curves: np.ndarray, rise: float, quiet: float) -> dict:
    rest, how = rest_of(curves, lab.get("rest", []))
    rows = []
    for ev in lab.get("events", []):
        v = window_level(curves, rest, ev["frames"], ev["rise"])
        rows.append({"kind": "rise", "name": ev["name"], "frames": ev["frames"],
                     "groups": ev["rise"], "value": v, "pass": bool(v >= rise)})
    for q in lab.get("quiet", []):
        v = window_level(curves, rest, q["frames"], q["low"])
        rows.append({"kind": "quiet", "name": q["name"], "frames": q["frames"],
                     "groups": q["low"], "value": v, "pass": bool(v <= quiet)})
    return {"rest": how, "rows": rows}


def smile_brow(lab: dict, curves: np.ndarray) -> list[float]:
    """browDown (rest subtracted) over every event whose groups include mouthSmile."""
    rest, _ = rest_of(curves, lab.get("rest", []))
    return [window_level(curves, rest, ev["frames"], ["browDown"])
            for ev in lab.get("events", []) if any(g.startswith("mouthSmile")
                                                   for g in ev["rise"])]


# ----------------------------------------------------------------------------- sheets

def face_box(boxes: np.ndarray, W: int, H: int, pad: float = 0.2) -> tuple[int, ...]:
    """One square crop holding the face over the clip (landmark boxes' 5th-95th percentile
    union, padded), inside the frame."""
    ok = ~np.isnan(boxes).any(1)
    if not ok.any():
        s = min(W, H)
        return (W - s) // 2, (H - s) // 2, s
    x0, y0 = np.percentile(boxes[ok, 0], 5), np.percentile(boxes[ok, 1], 5)
    x1, y1 = np.percentile(boxes[ok, 2], 95), np.percentile(boxes[ok, 3], 95)
    s = int(max(x1 - x0, y1 - y0) * (1 + 2 * pad))
    s = min(s, W, H)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    x = int(np.clip(cx - s / 2, 0, W - s))
    y = int(np.clip(cy - s / 2, 0, H - s))
    return x, y, s


def thumbnails(clip: str, boxes: np.ndarray, frames: set, size: int, dst: Path) -> list:
    """The given frames cropped to the clip's face box, ``size`` px square, as JPEGs in
    ``dst``; returns [(frame, image)]."""
    import cv2

    cap = cv2.VideoCapture(str(MEDIA / clip))
    W = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
    H = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    x, y, s = face_box(boxes, W, H)
    dst.mkdir(parents=True, exist_ok=True)
    out, n = [], 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        if n in frames:
            im = cv2.resize(frame[y:y + s, x:x + s], (size, size), interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(dst / f"f{n:04d}.jpg"), im, [cv2.IMWRITE_JPEG_QUALITY, 85])
            out.append((n, im))
        n += 1
    cap.release()
    return out


def contact_sheet(thumbs: list, cols: int, path: Path, quality: int = 70,
                  marked: frozenset = frozenset()) -> None:
    """A grid of the thumbnails, each with its frame number (yellow: a frame added for a short
    event)."""
    import cv2

    size = thumbs[0][1].shape[0]
    rows = (len(thumbs) + cols - 1) // cols
    sheet = np.full((rows * size, cols * size, 3), 255, np.uint8)
    for k, (n, im) in enumerate(thumbs):
        r, c = divmod(k, cols)
        tile = im.copy()
        cv2.rectangle(tile, (0, 0), (34 if n < 1000 else 42, 13), (0, 0, 0), -1)
        colour = (0, 255, 255) if n in marked else (255, 255, 255)
        cv2.putText(tile, str(n), (2, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.38, colour, 1,
                    cv2.LINE_AA)
        cv2.rectangle(tile, (0, 0), (size - 1, size - 1), (255, 255, 255), 1)
        sheet[r * size:(r + 1) * size, c * size:(c + 1) * size] = tile
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), sheet, [cv2.IMWRITE_JPEG_QUALITY, quality])


def make_sheets(work: Path, labels: dict, step: int = 4) -> None:
    """Per clip: labelling pages (every ``step``-th frame, 200 px tiles, ``work/pages``) and
    one contact sheet in ``benchmarks/data/real_clips`` (every ``step``-th frame plus every
    frame of the labelled events shorter than 8 frames, the blinks; under 290 KB)."""
    import cv2

    for clip in CLIPS:
        _, _, boxes = read_mediapipe(work / "mp" / f"{_stem(clip)}_orig")
        T = len(boxes)
        every = set(range(0, T, step))
        big = thumbnails(clip, boxes, every, 200, work / "thumbs" / _stem(clip))
        for p in range(0, len(big), 30):
            page = work / "pages" / f"{_stem(clip)}_{p // 30:02d}.png"
            contact_sheet(big[p:p + 30], 6, page.with_suffix(".jpg"), quality=90)
            cv2.imwrite(str(page), cv2.imread(str(page.with_suffix(".jpg"))))
        lab = labels.get("clips", {}).get(_stem(clip), {})
        short = {n for ev in lab.get("events", []) if ev["frames"][1] - ev["frames"][0] < 8
                 for n in range(*ev["frames"])} - every
        tile = 120 if T > 200 else 150
        thumbs = thumbnails(clip, boxes, every | short, tile, work / "sheet" / _stem(clip))
        path = DATA / f"{_stem(clip)}_sheet.jpg"
        cols = 14 if T > 200 else 10
        q = 75
        contact_sheet(thumbs, cols, path, q, frozenset(short))
        while path.stat().st_size > 290_000 and q > 30:
            q -= 5
            contact_sheet(thumbs, cols, path, q, frozenset(short))
        print(f"  {path.relative_to(ROOT)}: {len(thumbs)} frames, quality {q}, "
              f"{path.stat().st_size // 1000} KB", file=sys.stderr)


# ----------------------------------------------------------------------------- main

def machine() -> str:
    try:
        txt = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        model = next((ln.split(":", 1)[1].strip() for ln in txt.splitlines()
                      if ln.startswith("Model name")), platform.processor())
    except OSError:
        model = platform.processor()
    return f"{model}, {os.cpu_count()} cores, {platform.platform()}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="cache folder (clips, runs)")
    ap.add_argument("--mediapipe-venv", type=Path, default=Path("/tmp/mpvenv"))
    ap.add_argument("--threads", default="1", help="OMP/MKL threads for torchface "
                    "(a number, or 'default' to leave them unset)")
    ap.add_argument("--labels", type=Path, default=DATA / "labels.json")
    ap.add_argument("--rise", type=float, default=0.15, help="an event's pass threshold")
    ap.add_argument("--quiet", type=float, default=0.10, help="a quiet window's ceiling")
    ap.add_argument("--also", action="append", default=[], metavar="NAME=ARGS",
                    help="a further torchface setting, as diagnosis beside the defaults "
                    "(repeatable): NAME=ARGS, e.g. 'given-neutral=--neutral-frames {rest}' "
                    "({rest}: the clip's labelled rest window A:B; clips without one skip it)")
    ap.add_argument("--torchface-rev", default="HEAD",
                    help="the commit whose torchface runs (exported into --work; default HEAD)")
    ap.add_argument("--sheets", action="store_true",
                    help="also write the labelling pages (work/pages) and the contact sheets")
    ap.add_argument("--mediapipe-only", action="store_true",
                    help="only the MediaPipe runs (and --sheets); no torchface, no report")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "real_clips.md")
    args = ap.parse_args(argv)
    also = parse_also(args.also)
    work = args.work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)

    from track_vs_mediapipe import ensure_mediapipe

    mp = ensure_mediapipe(args.mediapipe_venv)
    if isinstance(mp, str):
        print(f"MediaPipe unavailable: {mp}", file=sys.stderr)
        return 2
    labels = json.loads(args.labels.read_text()) if args.labels.exists() else {"clips": {}}
    runs: dict = {}
    curves: dict = {}
    for clip in CLIPS:
        for v in VARIANTS:
            src = source_of(clip, v, work)
            out = work / "mp" / f"{_stem(clip)}_{v}"
            runs[("mp", clip, v)] = run_mediapipe(mp, src, out)
            curves[("mp", clip, v)] = read_mediapipe(out)[0]
    if args.mediapipe_only:
        if args.sheets:
            make_sheets(work, labels)
        return 0
    sha, copy = torchface_copy(args.torchface_rev, work)
    args.sha = sha
    tools = [("tf", "torchface", "")] + [(f"tf:{n}", f"torchface {n}", e) for n, e in also]
    for key, _, extra in tools:
        for clip in CLIPS:
            ex = also_args(extra, clip, labels)
            if ex is None:
                continue
            suffix = "" if key == "tf" else "__" + key[3:]
            for v in VARIANTS:
                src = source_of(clip, v, work)
                out = work / "tf" / sha[:12] / f"{_stem(clip)}_{v}{suffix}"
                runs[(key, clip, v)] = run_torchface(src, out, args.threads, copy, ex)
                curves[(key, clip, v)] = read_torchface(out)[0]
    if args.sheets:
        make_sheets(work, labels)
    tools = [(k, name) for k, name, _ in tools[:1]] + [("mp", "MediaPipe")] + \
        [(k, name) for k, name, _ in tools[1:]]
    text = report(args, runs, curves, labels, tools, also)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    return 0


def report(args, runs, curves, labels, tools, also) -> str:
    cmd = (f".venv/bin/python benchmarks/real_clips.py --work {args.work} --threads "
           f"{args.threads} --mediapipe-venv {args.mediapipe_venv} --rise {args.rise} "
           f"--quiet {args.quiet} --torchface-rev {args.sha[:12]}"
           + "".join(f" --also '{a}'" for a in args.also))
    tf_cmd = " ".join(runs[("tf", CLIPS[0], "orig")]["cmd"][3:]).replace(str(ROOT) + "/", "")
    L = ["# Real clips: mirror consistency and labelled events, torchface vs MediaPipe",
         "",
         f"Command: `{cmd}` (add `--sheets` to rewrite the contact sheets).",
         "",
         f"Machine: {machine()}; Python {platform.python_version()}; "
         f"date {time.strftime('%Y-%m-%d %H:%M')}.",
         "",
         f"torchface at commit {args.sha[:12]} (`git archive` of it into the work folder, "
         "run from there: edits made to the working tree meanwhile do not reach it): "
         f"`torchface {tf_cmd}` per clip and variant (defaults; `--no-preview` "
         f"only skips the preview video), OMP/MKL threads {args.threads}; curves from "
         "`live_link.csv` (its ARKit curves but tongueOut: the 51 MediaPipe also gives), "
         "frames with `face_found = 0` in `weights.csv` left out. MediaPipe: Tasks 0.10.21 "
         "FaceLandmarker (`face_landmarker.task`), VIDEO mode, `output_face_blendshapes=True`, "
         "its 52 scores less `_neutral` (51), frames without a face left out. Run times are "
         "each whole subprocess on a busy 2-core machine."]
    if also:
        L += ["", "Diagnosis beside the defaults (not the comparison the issue asks for): "
              + "; ".join(f"*torchface {n}* = `torchface track ... {e}`" for n, e in also)
              + " (`{rest}`: the clip's labelled rest window; clips without one have none)."]
    L += ["", "## 1. Mirror consistency", "",
          "Mean |curve(clip) - swapLR(curve(mirror))| over the 51 channels and the frames "
          "where both runs found a face. *raw*: the curves as output; *rest-sub*: each run's "
          "per-channel 10th percentile subtracted first (takes out a constant per-side bias). "
          "*recode*: the same against the clip re-encoded unflipped with the same writer "
          "(the floor from re-encoding and tracker noise). *level*: the mean |curve| of the "
          "clip (rest-sub), for scale. *worst*: the three channels with the largest raw "
          "difference (mean over frames).",
          "",
          "| clip | tool | frames | mirror raw | mirror rest-sub | recode raw | level | "
          "mirror / level | worst channels (mirror, raw) |",
          "|---|---|---|---|---|---|---|---|---|"]
    for clip in CLIPS:
        for t, tname in tools:
            if (t, clip, "orig") not in curves:
                continue
            a = curves[(t, clip, "orig")]
            m_raw = mirror_diff(a, curves[(t, clip, "mirror")], True, False)
            m_sub = mirror_diff(a, curves[(t, clip, "mirror")], True, True)
            r_raw = mirror_diff(a, curves[(t, clip, "recode")], False, False)
            worst = ", ".join(f"{n} {v:.3f}" for n, v in m_raw["worst"])
            L.append(f"| {_stem(clip)} | {tname} | {m_raw['frames']} | {m_raw['mad']:.4f} | "
                     f"{m_sub['mad']:.4f} | {r_raw['mad']:.4f} | {m_sub['level']:.4f} | "
                     f"{m_sub['mad'] / m_sub['level']:.2f} | {worst} |")
    L += ["", "Run times (s, whole subprocess; cached runs keep their first time), "
          "orig / mirror / recode:", "",
          "| clip | " + " | ".join(n for _, n in tools) + " |",
          "|---|" + "---|" * len(tools)]
    for clip in CLIPS:
        cells = [" / ".join(f"{runs[(t, clip, v)]['wall_s']:.0f}" for v in VARIANTS)
                 if (t, clip, "orig") in runs else "-" for t, _ in tools]
        L.append(f"| {_stem(clip)} | " + " | ".join(cells) + " |")

    L += ["", "Face found (the clip itself): frames with a face inside the labelled face "
          "windows / their length, and outside them (a face reported where none is shown):",
          "", "| clip | labelled face frames | torchface inside | torchface outside | "
          "MediaPipe inside | MediaPipe outside |", "|---|---|---|---|---|---|"]
    for clip in CLIPS:
        lab = labels.get("clips", {}).get(_stem(clip))
        if not lab or "face" not in lab:
            continue
        T = len(curves[("tf", clip, "orig")])
        shown = np.zeros(T, bool)
        for a, b in lab["face"]:
            shown[a:b] = True
        cells = []
        for t in ("tf", "mp"):
            found = ~np.isnan(curves[(t, clip, "orig")]).any(1)[:T]
            cells += [f"{(found & shown).sum()} / {shown.sum()}",
                      f"{(found & ~shown).sum()} / {(~shown).sum()}"]
        L.append(f"| {_stem(clip)} | {lab['face']} | " + " | ".join(cells) + " |")

    L += ["", "## 2. Labelled events", "",
          "Labels: `benchmarks/data/real_clips/labels.json` (contact sheets "
          "`benchmarks/data/real_clips/*_sheet.jpg`: every 4th frame and every frame of the "
          "blinks (numbers in yellow), the frame number in each tile's corner). Each tool's "
          "curves have their rest subtracted per channel: the mean over the clip's labelled "
          "rest frames where it has them, else the clip's 10th percentile (line *rest*). A "
          "group is the mean of the channels it names (`mouthSmile` = Left and Right). "
          f"rise: window mean - rest >= {args.rise}; quiet: window mean - rest <= "
          f"{args.quiet}. Frames without a face left out.", ""]
    totals = {t: [0, 0] for t, _ in tools}
    kinds = {(t, k): [0, 0] for t, _ in tools for k in ("rise", "quiet")}
    smile = {t: [] for t, _ in tools}
    fails = {t: [] for t, _ in tools}
    for clip in CLIPS:
        lab = labels.get("clips", {}).get(_stem(clip))
        if not lab:
            continue
        here = [(t, n) for t, n in tools if (t, clip, "orig") in curves]
        sc = {t: score_clip(lab, curves[(t, clip, "orig")], args.rise, args.quiet)
              for t, _ in here}
        for t, _ in here:
            evs = [ev for ev in lab.get("events", [])
                   if any(g.startswith("mouthSmile") for g in ev["rise"])]
            vals = smile_brow(lab, curves[(t, clip, "orig")])
            smile[t] += [(f"{_stem(clip)}: {ev['name']}", v)
                         for ev, v in zip(evs, vals, strict=True)]
        descs = {e["name"]: e.get("description", "")
                 for e in lab.get("events", []) + lab.get("quiet", [])}
        L += [f"### {_stem(clip)}", "",
              "rest: " + ", ".join(f"{n} {sc[t]['rest']}" for t, n in here)
              + f"; labelled rest windows {lab.get('rest', [])}."
              + (f" {lab['notes']}" if lab.get("notes") else ""), "",
              "| check | frames | channels | what is seen | "
              + " | ".join(n for _, n in here) + " |",
              "|---|---|---|---|" + "---|" * len(here)]
        for k, row in enumerate(sc["tf"]["rows"]):
            cells = []
            for t, _ in here:
                r = sc[t]["rows"][k]
                cells.append(f"{r['value']:+.3f} {'pass' if r['pass'] else '**FAIL**'}")
                totals[t][0] += r["pass"]
                totals[t][1] += 1
                kinds[(t, r["kind"])][0] += r["pass"]
                kinds[(t, r["kind"])][1] += 1
                if not r["pass"]:
                    fails[t].append(f"{_stem(clip)}: {r['name']}")
            op = ">=" if row["kind"] == "rise" else "<="
            lim = args.rise if row["kind"] == "rise" else args.quiet
            L.append(f"| {row['kind']} {row['name']} | [{row['frames'][0]}, "
                     f"{row['frames'][1]}) | {'+'.join(row['groups'])} {op} {lim} | "
                     f"{descs.get(row['name'], '')} | " + " | ".join(cells) + " |")
        L.append("")
    L += ["### Totals", "", "| | " + " | ".join(n for _, n in tools) + " |",
          "|---|" + "---|" * len(tools)]
    for k in ("rise", "quiet"):
        L.append(f"| {k} checks passed | " + " | ".join(
            f"{kinds[(t, k)][0]} / {kinds[(t, k)][1]}" for t, _ in tools) + " |")
    L.append("| all checks passed | " + " | ".join(
        f"{totals[t][0]} / {totals[t][1]}" for t, _ in tools) + " |")
    cells = []
    for t, _ in tools:
        if not smile[t]:
            cells.append("no smile events")
            continue
        worst = max(smile[t], key=lambda e: e[1])
        n_bad = sum(v > 0.1 for _, v in smile[t])
        cells.append(f"{'yes' if not n_bad else '**no**'}: {n_bad} of {len(smile[t])} "
                     f"smiles above; max {worst[1]:+.3f} ({worst[0]})")
    L.append("| no smile raises browDown by more than 0.1 | " + " | ".join(cells) + " |")
    L += ["", "browDown (rest subtracted) in each smile event:", "",
          "| smile event | " + " | ".join(n for _, n in tools) + " |",
          "|---|" + "---|" * len(tools)]
    names = [e for e, _ in smile["tf"]]
    for e in names:
        cells = []
        for t, _ in tools:
            d = dict(smile[t])
            cells.append(f"{d[e]:+.3f}" if e in d else "-")
        L.append(f"| {e} | " + " | ".join(cells) + " |")
    L += ["", "Failed checks:", ""]
    for t, tname in tools:
        L.append(f"* {tname}: " + ("; ".join(fails[t]) if fails[t] else "none"))
    L.append("")
    reading = DATA / "reading.md"
    if reading.exists():  # the hand-written reading of these numbers
        L += [reading.read_text().rstrip(), ""]
    return "\n".join(L)


if __name__ == "__main__":
    sys.exit(main())
