"""``torchface batch``: many clips tracked as ``torchface track`` would, locally or on Ray."""

from __future__ import annotations

import argparse

HELP = "track many videos or landmark files (folders, manifests) on this machine or on Ray"
DESCRIPTION = """\
Track every clip of INPUTS (videos, folders of videos, landmark files .npz / OpenFace .csv, or
manifests: a .csv with a 'path' column or a .jsonl, whose other columns are per-clip track
options such as focal) exactly as `torchface track` does, each into OUT/<clip id>/, and write
OUT/summary.csv (id, status done / failed / skipped, reason, frames, faces, seconds, source).

Running the same command again skips the clips that ended (done or failed; --retry-failed runs
the failed ones again) and resumes the interrupted ones. A clip that fails never stops the
others. Exit status 1 when a clip failed in this run.

--engine local (the default) uses a process pool on this machine; --engine ray runs the clips
as Ray tasks on a local Ray or, with --address, on a cluster (pip install "torchface[ray]").
The track options below apply to every clip; a manifest column of the same name overrides them.
"""

#: track's options that batch sets itself (per clip) or replaces with its own; and those that
#: make another command of track (a live camera, one run per face), not a clip's weights
_OWN = {"source", "out", "rig", "no_preview", "resume", "help", "live", "latency",
        "max_frames"}
#: batch's own options: a track option spelt the same is not passed through
_BATCH_OPTIONS = {"-h", "--help", "--rig", "--out", "--engine", "--address", "--workers",
                  "--no-preview", "--retry-failed"}


class _ClipParser(argparse.ArgumentParser):
    """track's parser, raising instead of exiting: a bad manifest cell is one line."""

    def error(self, message):
        raise ValueError(message)


def _track_parser() -> _ClipParser:
    from torchface.cli import track

    parser = _ClipParser(prog="torchface track", add_help=False)
    track.add_arguments(parser)
    return parser


def _passthrough(parser) -> list:
    """track's options that batch takes as its own, for every clip."""
    return [a for a in parser._actions if a.option_strings and a.dest not in _OWN
            and not _BATCH_OPTIONS.intersection(a.option_strings)]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="video, folder, landmark file, or manifest (.csv with a 'path' "
                             "column, .jsonl)")
    parser.add_argument("--rig", default="ict", metavar="AVATAR",
                        help="the avatar to drive, as for track: .npz, .glb/.gltf, ICT FaceKit "
                             "folder, folder of OBJs or 'builtin' (default 'ict', the tracking "
                             "face itself)")
    parser.add_argument("--out", required=True, help="output folder (one folder per clip)")
    parser.add_argument("--engine", choices=("local", "ray"), default=None,
                        help="local: a process pool here (default); ray: Ray tasks")
    parser.add_argument("--address", default=None, metavar="ADDR",
                        help="Ray cluster to join ('auto', or host:port of `ray start --head`); "
                             "implies --engine ray")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="clips at once (default: the CPUs here, or the Ray cluster's)")
    parser.add_argument("--no-preview", action="store_true", help="skip preview.mp4")
    parser.add_argument("--retry-failed", action="store_true",
                        help="track the clips that failed before again (default: skip them)")
    group = parser.add_argument_group(
        "track options", "as `torchface track`, for every clip (a manifest column overrides)")
    for action in _passthrough(_track_parser()):
        group._add_action(action)


def _tasks(args, out, rig) -> list[dict]:
    import json
    from pathlib import Path

    from torchface.batch.clips import collect_clips, truthy
    from torchface.batch.runner import file_key
    from torchface.cli import CommandError

    clips = collect_clips(args.inputs, exclude=out)
    parser = _track_parser()
    by_dest = {a.dest: a for a in parser._actions if a.option_strings and a.dest != "help"}
    refused = {"out", "resume", "live", "latency", "max_frames"}
    allowed = sorted(d for d in by_dest if d not in refused)
    shared = [a.dest for a in _passthrough(parser)]
    tasks = []
    for clip in clips:
        argv = [clip.source, "--rig", rig, "--out", str(out / clip.id)]
        flags = {"no_preview": bool(args.no_preview)}
        for col, text in clip.options.items():
            action = by_dest.get(col)
            if action is None or col in refused:
                raise CommandError(f"{clip.origin}: column {col!r} is not a per-clip track "
                                   f"option (one of: {', '.join(allowed)})")
            if action.nargs == 0:
                flags[col] = truthy(text, clip.origin, col)
            else:
                opt = next((o for o in action.option_strings if o.startswith("--")),
                           action.option_strings[0])
                argv += [opt, text]
        try:
            ns = parser.parse_args(argv)
        except ValueError as exc:
            raise CommandError(f"{clip.origin}: {exc}") from None
        for dest in shared:
            if dest not in clip.options:
                setattr(ns, dest, getattr(args, dest))
        for dest, value in flags.items():
            setattr(ns, dest, value)
        if str(getattr(ns, "faces", "largest")).strip().lower() == "all":
            raise CommandError(f"{clip.origin}: --faces all is not for batch (it makes one "
                               "output folder per face); use largest or a face id")
        if ns.rig not in ("builtin", "ict"):
            ns.rig = str(Path(ns.rig).expanduser().absolute())
        settings = {k: v for k, v in vars(ns).items()
                    if k not in ("source", "out", "rig", "resume")}
        key = {"settings": settings, "source": file_key(ns.source), "rig": file_key(ns.rig)}
        tasks.append({"id": clip.id, "args": vars(ns),
                      "key": json.loads(json.dumps(key, default=str))})
    return tasks


def run(args) -> int:
    import time
    from pathlib import Path

    from torchface.batch.runner import RAY_MISSING, EngineError, run_batch
    from torchface.cli import CommandError

    t0 = time.perf_counter()
    out = Path(args.out).expanduser().absolute()
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out} is a file, not a folder")
    if args.workers is not None and args.workers < 1:
        raise CommandError(f"--workers must be >= 1, got {args.workers}")
    engine = args.engine or ("ray" if args.address else "local")
    if args.address and engine != "ray":
        raise CommandError("--address joins a Ray cluster: use it with --engine ray")
    if engine == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise CommandError(RAY_MISSING) from None
    rig = args.rig
    if rig not in ("builtin", "ict"):
        if not Path(rig).expanduser().exists():
            raise CommandError(f"--rig {rig}: no such rig file or folder")
        rig = str(Path(rig).expanduser().absolute())

    tasks = _tasks(args, out, rig)
    try:
        results = run_batch(tasks, out, engine=engine, workers=args.workers,
                            address=args.address, retry_failed=args.retry_failed)
    except EngineError as exc:
        raise CommandError(str(exc)) from None
    count = {s: sum(r["status"] == s for r in results) for s in ("done", "failed", "skipped")}
    print(f"batch: {count['done']} done, {count['failed']} failed, {count['skipped']} skipped "
          f"in {time.perf_counter() - t0:.1f} s -> {out / 'summary.csv'}")
    return 1 if count["failed"] else 0
