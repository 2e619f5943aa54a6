"""``torchface demo``: the method end to end on the built-in rig, no download, no data."""

from __future__ import annotations

import argparse

from torchface.cli._safety import number

HELP = "run the paper's experiments on the built-in rig and write figures and report.html"
DESCRIPTION = (
    "Three sketched expressions (AU combinations with twisted vertices, one pushed past the AU "
    "peak) are optimised with Algorithm 1 on the full mesh and on the 68 landmarks (Laplacian "
    "rebuild); a synthetic landmark track with known weights and head motion is tracked frame "
    "by frame. Writes PNG figures like the paper's Fig. 5-8, the results as JSON and a "
    "self-contained report.html with a gamma slider per sketch. Needs nothing but the package."
)

#: sketch name -> (AU weights, description); the third is pushed past the AU peak (w > 1)
SKETCHES = {
    "smile": ({"AU12L": 0.85, "AU12R": 0.75, "AU6L": 0.5, "AU6R": 0.45, "AU25": 0.35},
              "a smile with raised cheeks and parted lips"),
    "surprise": ({"AU1L": 0.8, "AU1R": 0.8, "AU2L": 0.7, "AU2R": 0.65, "AU5L": 0.6,
                  "AU5R": 0.6, "AU26": 0.6}, "raised brows, wide eyes, dropped jaw"),
    "extreme anger": ({"AU4L": 1.35, "AU4R": 1.35, "AU9L": 1.2, "AU9R": 1.1, "AU10L": 1.2,
                       "AU10R": 1.0, "AU17": 1.25, "AU23": 1.3},
                      "anger pushed past the AU peaks (weights above 1: the paper's boundary)"),
}
SHOWN_GAMMAS = (0, 10, 30, 100)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="torchface-demo", metavar="DIR",
                        help="output folder (default ./torchface-demo)")
    parser.add_argument("--size", type=number(int, min=32, max=4096, why="pixels"), default=240,
                        help="render size in pixels (default 240)")
    parser.add_argument("--frames", type=number(int, min=2, max=100000), default=90,
                        help="frames of the synthetic track (default 90)")
    parser.add_argument("--seed", type=number(int, min=0, max=2**32 - 1), default=0,
                        help="seed of the twists and noise (default 0)")


def twist(rig, sketch, *, count: int = 4, amplitude: float = 0.25, radius: float = 1.0,
          generator=None):
    """Artist's offsets: ``count`` smooth bumps of ``amplitude`` (rig units) added to a sketch
    ``(V, 3)`` around random skin vertices (Gaussian fall-off of ``radius``)."""
    import torch

    from torchface.builtin import builtin_regions

    skin = builtin_regions()["skin"] if rig.num_vertices == _builtin_vertices() else None
    pool = skin if skin is not None else torch.arange(rig.num_vertices)
    out = sketch.clone()
    for _ in range(count):
        c = rig.neutral[pool[int(torch.randint(0, len(pool), (1,), generator=generator))]]
        d = torch.randn(3, generator=generator, dtype=sketch.dtype)
        d = amplitude * d / d.norm()
        fall = torch.exp(-((rig.neutral - c) ** 2).sum(-1) / radius**2)
        out += fall[:, None] * d
    return out


def _builtin_vertices() -> int:
    from torchface.builtin import builtin_arrays

    return len(builtin_arrays()["neutral"])


def synthetic_track(rig, frames: int, *, fps: float = 30.0, image_size=(640, 480), seed=0):
    """A landmark track made from the rig: known weight curves and head motion.

    Returns ``(LandmarkTrack, true_weights (T, N), true_pose (T, 6))``.
    """
    import math

    import torch

    from torchface.synthetic import synthesize_landmarks

    t = torch.arange(frames, dtype=torch.float64) / fps
    dur = frames / fps
    W = torch.zeros(frames, rig.num_shapes, dtype=torch.float64)

    def bump(center, width, height):
        return height * torch.exp(-(((t - center * dur) / (width * dur)) ** 2))

    curves = {
        "AU12L": bump(0.3, 0.12, 0.9), "AU12R": bump(0.3, 0.12, 0.8),
        "AU26": bump(0.65, 0.1, 0.8), "AU1L": bump(0.65, 0.12, 0.7),
        "AU1R": bump(0.65, 0.12, 0.7), "AU45L": bump(0.5, 0.03, 1.0),
        "AU45R": bump(0.5, 0.03, 1.0), "AU4L": bump(0.88, 0.07, 0.7),
        "AU4R": bump(0.88, 0.07, 0.7),
    }
    for name, c in curves.items():
        if name in rig.names:
            W[:, rig.index(name)] = c
    pose = torch.zeros(frames, 6, dtype=torch.float64)
    pose[:, 0] = 0.12 * torch.sin(2 * math.pi * t / dur)  # pitch
    pose[:, 1] = 0.25 * torch.sin(2 * math.pi * 0.7 * t / dur + 0.4)  # yaw
    pose[:, 2] = 0.05 * torch.sin(2 * math.pi * 1.3 * t / dur)
    pose[:, 3] = 1.5 * torch.sin(2 * math.pi * t / dur)
    pose[:, 5] = -55.0
    track = synthesize_landmarks(rig, W, pose, image_size=tuple(image_size), noise_px=0.4,
                                 fps=fps, seed=seed)
    return track, W.float(), pose.float()


def run(args) -> int:
    import time

    from torchface.jobs.outputs import OutputLock, prepare_out

    t0 = time.perf_counter()
    out = prepare_out(args.out)
    with OutputLock(out, getattr(args, "_command_line", "torchface demo")):
        return _demo(args, out, t0)


def _demo(args, out, t0) -> int:
    """The demo written into ``out``: the sketches' runs, the track, the report."""
    import json
    import sys

    import torch
    from tqdm.auto import tqdm

    from torchface.builtin import builtin_vertex_colors, load_builtin_rig
    from torchface.export.figures import png_bytes, rms_figure
    from torchface.render.raster import fit_camera, render_mesh

    torch.manual_seed(args.seed)
    rig = load_builtin_rig()
    colors = builtin_vertex_colors()
    camera = fit_camera(rig.neutral, args.size, margin=0.04)
    gammas = list(range(0, 101))

    def render(v):
        return render_mesh(v, rig.faces, image_size=args.size, camera=camera, color=colors)

    steps = len(SKETCHES) * 2 + 2
    bar = tqdm(total=steps, desc="torchface demo", file=sys.stderr, disable=None)
    g = torch.Generator().manual_seed(args.seed)
    results, sliders, expr_figs, curves = {}, [], [], {}
    for run in _sketch_runs(rig, render, gammas, g, bar):
        name, desc, aus, w_true, sketch_img, mode, res = run
        key = f"{name} ({mode})"
        results[key] = {**res.to_dict(), "true_weights": dict(aus), "description": desc}
        expr_figs.append(_expression_figure(out, rig, render, gammas, run))
        curves[key] = (res.gammas, res.rms, res.best_gamma)
        sliders.append(_gamma_slider(key, rig, render, run))
    rms_png = rms_figure(out / "rms_vs_gamma.png", curves, units=rig.units)
    bar.set_postfix_str("frame-by-frame track")

    err, track_png = _track_experiment(out, rig, args.frames, args.seed)
    results["track"] = {"frames": args.frames, "mean_abs_weight_error": err}
    bar.update(1)

    bar.set_postfix_str("report")
    neutral_png = png_bytes(render(rig.neutral))
    (out / "neutral.png").write_bytes(neutral_png)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    report = _write_report(out, rig, args.frames, err, neutral_png, expr_figs, rms_png,
                           track_png, sliders)
    bar.update(1)
    bar.close()
    _print_written(out, report, t0)
    return 0


def _sketch_runs(rig, render, gammas, generator, bar):
    """Each sketch (twisted) optimised on the full mesh, then on the 68 landmarks: yields
    ``(name, description, AU weights, true weights, sketch image, mode, result)``."""
    import torch

    from torchface.core.algorithm import optimize_expression

    for name, (aus, desc) in SKETCHES.items():
        w_true = torch.zeros(rig.num_shapes)
        for au, v in aus.items():
            w_true[rig.index(au)] = v
        sketch = twist(rig, rig(w_true), generator=generator)
        sketch_img = render(sketch)
        for mode, kwargs in (("full mesh", {}),
                             ("68 landmarks", {"vertex_ids": "ibug68", "rebuild": "laplacian"})):
            bar.set_postfix_str(f"{name}, {mode}")
            res = optimize_expression(rig, sketch, gammas=gammas, **kwargs)
            yield name, desc, aus, w_true, sketch_img, mode, res
            bar.update(1)


def _expression_figure(out, rig, render, gammas, run):
    """A sketch's figure (Fig. 5-7) at the shown gammas and the best: ``(caption, png)``."""
    from torchface.export.figures import expression_figure

    name, desc, _, w_true, sketch_img, mode, res = run
    shown = sorted(set(SHOWN_GAMMAS) | {int(res.best_gamma)})
    idx = [gammas.index(x) for x in shown]
    imgs = render(res.meshes[idx])
    slug = (name.replace(" ", "_") + "_" + mode.split()[0]).lower()
    fig = expression_figure(
        out / f"expression_{slug}.png", sketch_img, list(imgs), res.weights[idx],
        shown, rig.names, title=f"{name} ({desc}): {mode}", true_weights=w_true,
        best_gamma=res.best_gamma,
    )
    return (f"{name} ({mode}): sketch (true AU weights in red) and the optimised face "
            f"for several gamma (AU weights in blue)", fig)


def _gamma_slider(key, rig, render, run):
    """A sketch's gamma slider in the report."""
    from torchface.export.figures import png_bytes
    from torchface.export.report import GammaSlider

    _, desc, _, _, sketch_img, _, res = run
    # every 5th gamma and the suggested one: the slider starts where the note says
    return GammaSlider.from_result(
        key, res, lambda meshes: list(render(meshes)), every=5,
        sketch_image=png_bytes(sketch_img),
        note=f"{desc}. Suggested gamma over 0..100: {res.best_gamma:g} "
             f"(e_rms {float(res.rms[res.best_index]):.4f} {rig.units}).",
    )


def _track_experiment(out, rig, frames, seed):
    """The synthetic landmark track tracked frame by frame: its mean absolute weight error
    and the figure of the recovered curves over the truth."""
    import torch

    from torchface.export.figures import track_figure

    track, w_true_t, _ = synthetic_track(rig, frames, seed=seed)
    est = _track(track, rig)
    times = torch.arange(frames) / track.fps
    track_png = track_figure(out / "track_weights.png", times, w_true_t, est, rig.names,
                             title="synthetic landmark track: tracked (solid) vs truth (dashed)")
    return float((est - w_true_t).abs().mean()), track_png


def _print_written(out, report, t0) -> None:
    """The files written, the time taken and where the report is."""
    import time

    written = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))
    print(f"torchface demo: wrote {len(written)} files to {out.resolve()} "
          f"in {time.perf_counter() - t0:.1f} s")
    print(f"  open {report.resolve()}")
    for n in written:
        print(f"  {n}")


def _write_report(out, rig, frames, err, neutral_png, expr_figs, rms_png, track_png, sliders):
    """``report.html``: the rig, the sketches' figures, the e_rms curves, the sliders, the
    track."""
    from torchface.export.report import write_report

    return write_report(
        out / "report.html",
        title="torchface demo: regression-based facial expression optimisation",
        intro=("Yu & Liu (2014), Algorithm 1, on torchface's built-in procedural FACS rig "
               f"({rig.num_vertices} vertices, {rig.num_shapes} Action Units, {rig.units}). "
               "Each sketch is an AU combination with twisted vertices; gamma is swept 0..100 "
               "and the gamma of least full-mesh e_rms of the weights' own face is suggested "
               "(on 68 landmarks the faces shown are the Laplacian rebuild, whose own error "
               "would favour a nearly neutral face)."),
        sections=[
            ("Built-in rig", "The neutral face of the built-in rig.", [("neutral", neutral_png)]),
            ("Sketches and optimised faces (Fig. 5-7)", "", expr_figs),
            ("e_rms against gamma (Fig. 8)", "", [("e_rms vs gamma, all sketches", rms_png)]),
            ("sliders", "Move a slider to see the optimised face and its AU weights for that "
                        "gamma; it starts at the suggested gamma, the one of least e_rms of the "
                        "weights' own face.", []),
            ("Frame by frame", f"A synthetic iBUG-68 landmark track ({frames} frames, "
                               f"known weights and head motion) tracked with "
                               f"torchface.track; mean absolute weight error {err:.3f}.",
             [("recovered weight curves over the truth", track_png)]),
        ],
        sliders=sliders,
    )


def _track(track, rig):
    """Weights ``(T, N)`` tracked from a landmark track by
    :func:`torchface.video.tracking.tracker.track`."""
    from torchface.video.tracking.tracker import track as track_fn

    res = track_fn(track, rig, progress=False)
    return res.weights.float()
