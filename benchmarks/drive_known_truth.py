"""Driving avatars against known truth: how well each drive path carries the tracked weights.

``torchface track`` solves every frame on the shipped tracking face (``load_rig("ict")``) and
drives an avatar from its weights (:mod:`torchface.retarget.drive`). This benchmark runs the
known-truth takes of ``track_known_truth.py`` (the ICT head rendered at known weights and
pose, the real detector, :func:`torchface.track`), drives three avatars from the tracked
weights with :meth:`TrackResult.drive`, and scores each in the avatar's own terms:

* **names**: an ARKit avatar that is not the tracking face: a new ICT identity (its identity
  modes, seed 3), re-meshed (:func:`torchface.synthetic.synthetic_target`, about 6000
  vertices, no rotation or translation), in mm, its shapes carried by the re-meshing and named
  with Apple's 52 ARKit names behind a Maya prefix (``blendShape1.eyeBlinkLeft``; the unsided
  ``browInnerUp`` / ``cheekPuff`` carry both of ICT's sides, ``tongueOut`` nothing). Truth:
  the driver's name map ``M`` applied to the true weights, ``W_true @ M.T``;
* **facs**: the built-in rig (``load_rig("builtin")``, FACS Action Units), truth the name map
  of the true weights, as above;
* **transfer**: the same re-meshed identity with its shapes renamed ``shape_00..`` (no known
  names): registration, deformation transfer and a per-frame box-QP of its own shapes. Shape
  ``k`` is the tracking face's shape ``k``, so the truth is ``W_true`` itself.

Per take and path: "MAE active" exactly as ``track_known_truth.score`` defines it (the
channels whose truth exceeds 0.05 somewhere; mean absolute error over the face frames of those
channels), the false activation (mean estimate on the other channels) and, for reference, the
tracking face's own MAE in the same run. "drive of truth" is the avatar's MAE when the *true*
weights are driven (0 for the name maps; the transfer's own error). A second table gives the
MAE per shape group (the avatar channels the group's tracking-face shapes drive).

``--speed CLIP``: ``torchface track CLIP --no-preview`` timed as a subprocess (one thread:
``OMP_NUM_THREADS=1``, ``OPENCV_FOR_THREADS_NUM=1``, pinned to one core with ``taskset``
where present) without ``--rig`` (the reference), with ``--rig builtin`` (facs) and with
``--rig`` the transfer avatar saved as ``.npz``, that one twice: the first run registers and
caches (a cache without this avatar's files), the second reads the cache. Runs alternate with
the reference, ``--repeats`` rounds.

Usage::

    python benchmarks/drive_known_truth.py --workdir /tmp/kt        # 8 takes, 150 frames
    python benchmarks/drive_known_truth.py --workdir /tmp/kt --takes 3
    python benchmarks/drive_known_truth.py --workdir /tmp/kt \\
        --speed .media/feat/tests/data/WolfgangLanger_Pexels.mp4 \\
        --out benchmarks/results/drive_known_truth.md
    python benchmarks/drive_known_truth.py --no-accuracy --speed CLIP   # timing only

Renders and detector landmarks are kept in ``--workdir`` (``track_known_truth.run`` makes
what is missing), so a second run takes a few minutes, most of it tracking and registration.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).parent))

import track_known_truth as kt  # noqa: E402

from torchface import load_rig, save_rig  # noqa: E402
from torchface.core.rig import BlendshapeRig  # noqa: E402
from torchface.names import ARKIT_SHAPES, arkit_key  # noqa: E402
from torchface.retarget.drive import plan_drive  # noqa: E402

PATHS = ("names", "facs", "transfer")
#: the issue's targets: MAE over active channels per drive path; driving's share of the time
TARGETS = {"names": 0.05, "facs": 0.05, "transfer": 0.07}
SPEED_TARGET = 0.20
#: the re-meshed identity (the seed and size of tests/retarget/test_drive.py's avatar)
AVATAR_SEED, AVATAR_VERTICES = 3, 6000


# --------------------------------------------------------------------------------------------
# the avatars
# --------------------------------------------------------------------------------------------
def remeshed_identity(tracking, seed=AVATAR_SEED, num_vertices=AVATAR_VERTICES):
    """``(neutral (V, 3), deltas (N, V, 3), faces (F, 3))`` in mm: a new ICT identity,
    re-meshed, every tracking-face shape carried onto the new mesh by the re-meshing."""
    from torchface.synthetic import synthetic_target

    t = synthetic_target(tracking.neutral, tracking.faces, tracking.identity_modes,
                         tracking.landmarks["ibug68"], seed=seed, subdivisions=0,
                         num_vertices=num_vertices, rotation_deg=0.0, translation=0.0)
    S = t.remesh
    neutral = S @ t.truth
    d = tracking.deltas.double().numpy()
    deltas = np.stack([S @ (t.scale * (t.identity + d[k])) - neutral for k in range(len(d))])
    return neutral, deltas, np.asarray(t.faces)


def _rig(neutral, deltas, faces, names) -> BlendshapeRig:
    return BlendshapeRig(torch.as_tensor(neutral), torch.as_tensor(deltas),
                         torch.as_tensor(faces), list(names), {}, units="mm").float()


def arkit_avatar(tracking, base) -> BlendshapeRig:
    """The re-meshed identity with Apple's 52 ARKit shapes, ``blendShape1.`` prefixed: each
    the carried tracking-face shape(s) of its ARKit name (both sides for an unsided one)."""
    neutral, deltas, faces = base
    keys = [arkit_key(n) for n in tracking.names]
    out = np.zeros((len(ARKIT_SHAPES),) + neutral.shape)
    for i, name in enumerate(ARKIT_SHAPES):
        base_name, side = arkit_key(name)
        for j, k in enumerate(keys):
            if k is not None and k[0] == base_name and (side is None or k[1] == side):
                out[i] += deltas[j]
    return _rig(neutral, out, faces, [f"blendShape1.{n}" for n in ARKIT_SHAPES])


def transfer_avatar(tracking, base) -> BlendshapeRig:
    """The re-meshed identity, its shapes renamed ``shape_00..`` (shape k = tracking shape k)."""
    neutral, deltas, faces = base
    return _rig(neutral, deltas, faces, [f"shape_{k:02d}" for k in range(len(deltas))])


def avatars(tracking) -> dict:
    base = remeshed_identity(tracking)
    return {"names": arkit_avatar(tracking, base), "facs": load_rig("builtin"),
            "transfer": transfer_avatar(tracking, base)}


def truth_map(driver) -> np.ndarray:
    """``(M, N)``: the tracking face's weights -> the avatar's true weights."""
    if driver.mode == "transfer":  # the avatar's shape k is the tracking face's shape k
        return np.eye(driver.num_shapes, len(driver.source_names))
    return driver.matrix.double().cpu().numpy()


# --------------------------------------------------------------------------------------------
# scoring (the definitions of track_known_truth.score, in any rig's channels)
# --------------------------------------------------------------------------------------------
def active_scores(truth, est, found) -> dict:
    """``mae_active`` and ``false_activation`` as :func:`track_known_truth.score` defines
    them: channels active where the truth exceeds 0.05 in any frame; errors over the face
    frames. Also the gain (:func:`track_known_truth._gain`) over the active channels."""
    active = truth.max(0) > 0.05
    t, e = truth[found], est[found]
    return {"mae_active": float(np.abs(t - e)[:, active].mean()),
            "false_activation": float(e[:, ~active].mean()),
            "gain": kt._gain(t[:, active].ravel(), e[:, active].ravel()),
            "active": int(active.sum()), "channels": int(active.size)}


def group_mae(T, names, truth, est, found) -> dict:
    """Per :data:`track_known_truth.GROUPS`: the MAE over the avatar's active channels that
    the group's tracking-face shapes drive (``T`` the truth map)."""
    out = {}
    for g, shapes in kt.GROUPS.items():
        cols = np.abs(T[:, [names.index(s) for s in shapes]]).sum(1) > 0
        cols &= truth.max(0) > 0.05
        if cols.any():
            out[g] = float(np.abs(truth[found][:, cols] - est[found][:, cols]).mean())
    return out


def accuracy(takes, frames, workdir, *, quiet=False) -> tuple[list, dict]:
    """``(rows, plans)``: per take the tracking face's scores and each path's (see the module
    docstring); the drivers' reports."""
    from torchface.video import read_landmarks
    from torchface.video.tracking.tracker import track

    tracking = load_rig("ict")
    names = list(tracking.names)
    rigs = avatars(tracking)
    drivers, plans = {}, {}
    for path, rig in rigs.items():
        drivers[path] = plan_drive(tracking, rig, path)
        plans[path] = drivers[path].report.to_dict()
        if not quiet:
            print(f"{path}: {drivers[path].report.summary()} "
                  f"({plans[path]['seconds']:.1f} s)", file=sys.stderr, flush=True)
    # renders and detects what is missing in workdir; its scores (the kit's face file) are
    # kept as a cross-check of the tracking face's own
    reference = {s["seed"]: s for s in kt.run(takes, frames, {}, workdir, quiet=True)}
    rows = []
    for seed, focal in takes:
        W = kt.schedule(names, frames, np.random.default_rng(seed))[0]
        video = Path(workdir) / f"take{seed}.mp4"
        pose_true = np.load(video.with_suffix(".pose.npy"))
        res = track(read_landmarks(video.with_name(f"take{seed}_auto.landmarks.npz")),
                    tracking)
        found = res.face_found.numpy()
        west = res.weights.double().numpy()
        own = kt.score(names, W, west, pose_true, res.pose.double().numpy(), found)
        mine = active_scores(W, west, found)
        assert abs(mine["mae_active"] - own["mae_active"]) < 1e-12  # the same definition
        row = {"seed": seed, "focal": focal, "found": float(found.mean()),
               "tracking": {**mine, "groups": {g: v["mae"] for g, v in own["groups"].items()}},
               "kt_run_mae_active": reference[seed]["mae_active"], "paths": {}}
        for path, driver in drivers.items():
            T = truth_map(driver)
            truth = W @ T.T
            est = res.drive(driver).double().numpy()
            of_truth = driver(torch.as_tensor(W)).double().numpy()
            s = active_scores(truth, est, found)
            of = active_scores(truth, of_truth, np.ones(len(W), bool))
            s["drive_of_truth"], s["drive_of_truth_gain"] = of["mae_active"], of["gain"]
            s["groups"] = group_mae(T, names, truth, est, found)
            row["paths"][path] = s
        if not quiet:
            print(json.dumps({"seed": seed, "tracking": round(mine["mae_active"], 4),
                              **{p: round(v["mae_active"], 4)
                                 for p, v in row["paths"].items()}}), flush=True)
        rows.append(row)
    return rows, plans


# --------------------------------------------------------------------------------------------
# speed: the command, one thread
# --------------------------------------------------------------------------------------------
CLI = "import sys; from torchface.cli import main; sys.exit(main(sys.argv[1:]))"


def _home(tmp: Path) -> Path:
    """A TORCHFACE_HOME with the installed models and a copy of the present cache (the
    tracking face's files; an earlier run of this avatar's drive files left out)."""
    src = Path(os.environ.get("TORCHFACE_HOME") or Path.home() / ".cache" / "torchface")
    home = tmp / "home"
    (home / "cache").mkdir(parents=True)
    (home / "models").symlink_to((src / "models").resolve())
    for f in (src / "cache").glob("*"):
        if f.is_file() and not f.name.startswith("drive_"):
            shutil.copy2(f, home / "cache" / f.name)
    return home


def _time_track(clip, out, home, extra, core) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "OPENCV_FOR_THREADS_NUM": "1", "TORCHFACE_HOME": str(home)}
    cmd = [sys.executable, "-c", CLI, "track", str(clip), "--no-preview", "--out", str(out),
           *extra]
    if core is not None:
        cmd = ["taskset", "-c", str(core), *cmd]
    load = os.getloadavg()[0]  # other work on the machine shows here
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
    m = re.search(r"tracking: (\d+) frames in ([\d.]+) s", p.stderr)
    drive = json.loads((Path(out) / "run.json").read_text())["drive"]
    return {"wall_s": wall, "loop_s": float(m.group(2)) if m else float("nan"),
            "mode": drive.get("mode"), "cached": drive.get("cached"), "load_before": load}


def speed(clip, repeats, *, core=1, quiet=False) -> dict:
    """Wall times of ``torchface track CLIP --no-preview``: the reference (no ``--rig``),
    ``--rig builtin``, the transfer avatar cold (registering) and warm (cached); each
    drive run beside a reference run (the reference first in even rounds, second in odd
    ones)."""
    tracking = load_rig("ict")
    base = remeshed_identity(tracking)
    runs: dict = {k: [] for k in ("reference", "facs", "transfer (first)",
                                  "transfer (cached)")}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        home = _home(tmp)
        keep = {f.name for f in (home / "cache").iterdir()}
        avatar = save_rig(transfer_avatar(tracking, base), tmp / "avatar.npz")
        drives = [("facs", ["--rig", "builtin"]),
                  ("transfer (first)", ["--rig", str(avatar)]),
                  ("transfer (cached)", ["--rig", str(avatar)])]
        k = 0
        for r in range(repeats):
            for label, extra in drives:
                pair = [("reference", []), (label, extra)]
                done = {}
                for lab, ex in pair if r % 2 == 0 else pair[::-1]:  # ABBA: alternate rounds
                    if lab == "transfer (first)":  # the avatar's files out of the cache
                        for f in (home / "cache").iterdir():
                            if f.name not in keep:
                                f.unlink()
                    k += 1
                    t = _time_track(clip, tmp / f"out{k}", home, ex, core)
                    runs[lab].append(t)
                    done[lab] = t
                    if not quiet:
                        print(f"{lab}: {t['wall_s']:.1f} s (loop {t['loop_s']:.1f} s, "
                              f"{t['mode']}, cached {t['cached']})", file=sys.stderr,
                              flush=True)
                # the drive run against its own reference (the two ran back to back)
                done[label]["pair_ratio"] = done[label]["wall_s"] / done["reference"]["wall_s"]
    return runs


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------
def _ok(v, target) -> str:
    return "yes" if v <= target else "**no**"


def accuracy_tables(rows, plans) -> list[str]:
    head = ("| take | tracking face MAE (kt.run) | tracking face false act. | gain | "
            + " | ".join(f"{p} MAE (target {TARGETS[p]}) | {p} false act. | {p} gain | "
                         f"{p} drive of truth (gain)" for p in PATHS) + " |")
    lines = [head, "| " + " | ".join("---" for _ in range(4 + 4 * len(PATHS))) + " |"]
    for r in rows:
        cells = [f"{r['seed']} (f {r['focal']:.0f})",
                 f"{r['tracking']['mae_active']:.3f} ({r['kt_run_mae_active']:.3f})",
                 f"{r['tracking']['false_activation']:.3f}", f"{r['tracking']['gain']:.2f}"]
        for p in PATHS:
            s = r["paths"][p]
            cells += [f"{s['mae_active']:.3f} {_ok(s['mae_active'], TARGETS[p])}",
                      f"{s['false_activation']:.3f}", f"{s['gain']:.2f}",
                      f"{s['drive_of_truth']:.3f} ({s['drive_of_truth_gain']:.2f})"]
        lines.append("| " + " | ".join(cells) + " |")
    mean = [np.mean([r["tracking"]["mae_active"] for r in rows]),
            np.mean([r["kt_run_mae_active"] for r in rows])]
    cells = ["**mean**", f"{mean[0]:.3f} ({mean[1]:.3f})",
             f"{np.mean([r['tracking']['false_activation'] for r in rows]):.3f}",
             f"{np.mean([r['tracking']['gain'] for r in rows]):.2f}"]
    for p in PATHS:
        m = np.mean([r["paths"][p]["mae_active"] for r in rows])
        met = sum(r["paths"][p]["mae_active"] <= TARGETS[p] for r in rows)
        cells += [f"{m:.3f} ({met}/{len(rows)} takes meet)",
                  f"{np.mean([r['paths'][p]['false_activation'] for r in rows]):.3f}",
                  f"{np.mean([r['paths'][p]['gain'] for r in rows]):.2f}",
                  f"{np.mean([r['paths'][p]['drive_of_truth'] for r in rows]):.3f} "
                  f"({np.mean([r['paths'][p]['drive_of_truth_gain'] for r in rows]):.2f})"]
    lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Active / all channels per path (take 1): tracking face "
              f"{rows[0]['tracking']['active']}/{rows[0]['tracking']['channels']}, "
              + ", ".join(f"{p} {rows[0]['paths'][p]['active']}/"
                          f"{rows[0]['paths'][p]['channels']}" for p in PATHS)
              + ". Plans: " + "; ".join(
                  f"{p} {plans[p]['seconds']:.1f} s"
                  + (" (cached)" if plans[p]["cached"] else "")
                  + (f", unmatched {', '.join(plans[p]['unmatched'])}"
                     if plans[p]["unmatched"] and p != "transfer" else "")
                  for p in PATHS) + "."]
    # per group, mean over the takes that have the group
    lines += ["", "MAE per shape group (mean over the takes with the group; the avatar's active "
              "channels the group's tracking-face shapes drive):", "",
              "| rig | " + " | ".join(kt.GROUPS) + " |",
              "| --- | " + " | ".join("---" for _ in kt.GROUPS) + " |"]
    for label, get in [("tracking face", lambda r: r["tracking"]["groups"])] + [
            (p, lambda r, p=p: r["paths"][p]["groups"]) for p in PATHS]:
        cells = []
        for g in kt.GROUPS:
            vals = [get(r)[g] for r in rows if g in get(r)]
            cells.append(f"{np.mean(vals):.3f}" if vals else "-")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def speed_table(runs) -> list[str]:
    ref = np.median([t["wall_s"] for t in runs["reference"]])
    ref_loop = np.median([t["loop_s"] for t in runs["reference"]])
    lines = ["| command | runs (wall s) | median wall s | ratio of medians | ratios to the paired "
             "reference (median) | tracking loop s (median, ratio) | target (+20 %) | "
             "1-min load before (max) |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for label, ts in runs.items():
        w = [t["wall_s"] for t in ts]
        med = np.median(w)
        pairs = [t["pair_ratio"] for t in ts if "pair_ratio" in t]
        paired = (", ".join(f"{x:.2f}" for x in pairs) + f" ({np.median(pairs):.2f})"
                  if pairs else "-")
        target = "-" if not pairs else _ok(np.median(pairs) - 1, SPEED_TARGET)
        lines.append(f"| {label} | {', '.join(f'{x:.1f}' for x in w)} | {med:.1f} | "
                     f"{med / ref:.2f} | {paired} | {np.median([t['loop_s'] for t in ts]):.1f} "
                     f"({np.median([t['loop_s'] for t in ts]) / ref_loop:.2f}) | {target} | "
                     f"{max(t['load_before'] for t in ts):.2f} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", default=None, help="keep the rendered takes here (reused)")
    ap.add_argument("--takes", type=int, default=len(kt.TAKES),
                    help=f"the first N of track_known_truth's {len(kt.TAKES)} takes")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--no-accuracy", action="store_true", help="only the --speed runs")
    ap.add_argument("--speed", default=None, metavar="CLIP",
                    help="also time `torchface track CLIP --no-preview` with and without "
                         "--rig (e.g. .media/feat/tests/data/WolfgangLanger_Pexels.mp4)")
    ap.add_argument("--repeats", type=int, default=2, help="--speed rounds")
    ap.add_argument("--core", default="1",
                    help="--speed: the CPU the runs are pinned to with taskset ('none': not "
                         "pinned)")
    ap.add_argument("--out", default=None, help="write the markdown here")
    ap.add_argument("--json", default=None, help="write the raw numbers here")
    args = ap.parse_args()
    torch.set_num_threads(1)
    command = "python benchmarks/drive_known_truth.py " + " ".join(sys.argv[1:])
    md = ["# Driving avatars against known truth (`benchmarks/drive_known_truth.py`)", "",
          f"`{command}`", "",
          f"Machine: {os.cpu_count()} cores; torch threads 1 (`torch.set_num_threads(1)`, "
          "`OMP_NUM_THREADS=1` for the command runs).", ""]
    raw: dict = {"command": command}
    if not args.no_accuracy:
        takes = kt.TAKES[:args.takes]
        if args.workdir:
            Path(args.workdir).mkdir(parents=True, exist_ok=True)
            rows, plans = accuracy(takes, args.frames, args.workdir)
        else:
            with tempfile.TemporaryDirectory() as tmp:
                rows, plans = accuracy(takes, args.frames, tmp)
        raw.update(accuracy=rows, plans=plans)
        md += ["## Accuracy in the avatar's terms", "",
               f"{len(takes)} takes of `track_known_truth.py`, {args.frames} frames; MAE over "
               "the active channels (truth max > 0.05), false activation (mean estimate on "
               "the other channels), gain (least-squares slope of estimate on truth, active "
               "channels pooled), \"drive of truth\" (the true weights driven: the drive's "
               "own error, and its gain). Tracking face: `torchface.track` on `load_rig(\"ict\")`; in "
               "brackets `track_known_truth.run`'s figure (the kit's `ict_face.npz`).", ""]
        md += accuracy_tables(rows, plans) + [""]
    if args.speed:
        core = None if args.core == "none" or shutil.which("taskset") is None else args.core
        runs = speed(args.speed, args.repeats, core=core)
        raw["speed"] = runs
        md += ["## Speed of `torchface track --no-preview`", "",
               f"`{Path(args.speed).name}`, subprocess per run, `OMP_NUM_THREADS=1 "
               f"OPENCV_FOR_THREADS_NUM=1`, "
               + (f"pinned to core {core} (`taskset -c {core}`)" if core is not None
                  else "not pinned")
               + f"; {args.repeats} rounds, each drive run beside a reference run (reference first in the first round, second in the next, and so on). "
               "\"transfer (first)\": the avatar's drive files removed from the cache "
               "first (registers); \"(cached)\": reads them. Wall time of the whole command "
               "(start-up, detector, tracking, writing); the target is judged on the "
               "median of each drive run's ratio to the reference run beside it; the tracking "
               "loop's own time as the command reports it (its ratio of medians); the 1-min "
               "load average before each run shows other work on the machine (about 1 is this "
               "benchmark's own previous run).", ""]
        md += speed_table(runs) + [""]
    text = "\n".join(md)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    if args.json:
        Path(args.json).write_text(json.dumps(raw, indent=1, default=float))


if __name__ == "__main__":
    main()
