"""Figures like the paper's: sketch vs optimised faces with AU bars (Fig. 5-7), e_rms vs gamma
(Fig. 8), and recovered weight curves over the truth (frame-by-frame tracking).

Each function takes plain arrays (images ``(H, W, 3)`` uint8, weights ``(..., N)``), draws with
matplotlib's headless ``Agg`` backend and writes a PNG; it returns the path.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

__all__ = ["expression_figure", "rms_figure", "track_figure", "select_shapes", "png_bytes"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path, *, dpi: int, title: str = "", title_size: int = 10) -> Path:
    """Title, lay out, write the PNG and close ``fig``; returns the path."""
    if title:
        fig.suptitle(title, fontsize=title_size)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    _plt().close(fig)
    return path


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def select_shapes(weights, names: Sequence[str], k: int = 8, threshold: float = 0.02) -> list[int]:
    """Indices of the shapes worth a bar: the ``k`` largest of the maximum over rows of
    ``weights`` ``(..., N)`` that exceed ``threshold`` (in the rig's order)."""
    w = _np(weights).reshape(-1, len(names)).max(0)
    order = [i for i in np.argsort(-w, kind="stable")[:k] if w[i] > threshold]
    return sorted(order)


def expression_figure(
    path,
    sketch_image,
    face_images: Sequence,
    weights,
    gammas: Sequence[float],
    names: Sequence[str],
    *,
    title: str = "",
    true_weights=None,
    k: int = 8,
    best_gamma: float | None = None,
) -> Path:
    """Fig. 5-7 style: the sketch beside the optimised faces for several gamma, each with a bar
    chart of the selected AU weights under it.

    Args:
        path: output PNG.
        sketch_image: ``(H, W, 3)`` uint8 render of the sketch.
        face_images: ``G`` renders ``(H, W, 3)`` of the optimised faces.
        weights: ``(G, N)`` weights of those faces.
        gammas: ``G`` gamma values.
        names: ``N`` shape names.
        title: figure title.
        true_weights: optional ``(N,)`` weights the sketch was made with (bars under the sketch).
        k: at most this many AUs in the bar charts.
        best_gamma: marks the panel of the suggested gamma.
    """
    plt = _plt()
    w = _np(weights)
    g = len(face_images)
    if w.shape[0] != g or len(gammas) != g:
        raise ValueError(f"{g} images, {w.shape[0]} weight rows and {len(gammas)} gammas differ")
    rows = w if true_weights is None else np.concatenate([w, _np(true_weights)[None]], 0)
    sel = select_shapes(rows, names, k)
    if not sel:
        sel = [int(np.argmax(rows.max(0)))]
    ymax = max(1.0, float(rows[:, sel].max()) * 1.1)
    fig, axes = plt.subplots(
        2, g + 1, figsize=(2.1 * (g + 1), 4.4), gridspec_kw={"height_ratios": [2.2, 1.3]}
    )
    panels = [("sketch", sketch_image, true_weights)] + [
        (f"gamma = {gammas[i]:g}" + (" (best)" if best_gamma is not None
                                     and abs(gammas[i] - best_gamma) < 1e-9 else ""),
         face_images[i], w[i]) for i in range(g)
    ]
    for j, (label, img, wts) in enumerate(panels):
        ax = axes[0, j]
        ax.imshow(_np(img))
        ax.set_title(label, fontsize=9, color="C3" if "best" in label else "black")
        ax.axis("off")
        bx = axes[1, j]
        if wts is not None:
            vals = _np(wts)[sel]
            bx.bar(range(len(sel)), vals, color="C3" if j == 0 else "C0")
        bx.set_ylim(0, ymax)
        bx.set_xticks(range(len(sel)))
        bx.set_xticklabels([names[i] for i in sel], rotation=90, fontsize=7)
        bx.tick_params(axis="y", labelsize=7)
        if j == 0 and wts is None:
            bx.text(0.5, 0.5, "sketch", ha="center", va="center", transform=bx.transAxes)
    return _save(fig, path, dpi=90, title=title, title_size=11)


def rms_figure(path, curves: Mapping[str, tuple], *, units: str = "cm") -> Path:
    """Fig. 8 style: e_rms (eq 10) against gamma for every sketch.

    Args:
        path: output PNG.
        curves: label -> ``(gammas (G,), rms (G,), best_gamma)``.
        units: rig length unit for the axis label.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for i, (label, (gam, rms, best)) in enumerate(curves.items()):
        gam, rms = _np(gam), _np(rms)
        ax.plot(gam, rms, label=label, color=f"C{i}")
        if best is not None:
            j = int(np.argmin(np.abs(gam - best)))
            ax.plot([gam[j]], [rms[j]], "o", color=f"C{i}")
    ax.set_xlabel("gamma")
    ax.set_ylabel(f"e_rms ({units})")
    ax.set_title("e_rms of the rebuilt full face against the sketch (dots: suggested gamma)",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path, dpi=100)


def track_figure(path, times, true_weights, est_weights, names: Sequence[str], *,
                 shapes: Sequence[str] | None = None, title: str = "") -> Path:
    """Recovered weight curves (solid) over the truth (dashed), one panel per shape.

    Args:
        path: output PNG.
        times: ``(T,)`` seconds (or frame numbers).
        true_weights, est_weights: ``(T, N)``.
        names: ``N`` shape names.
        shapes: which to plot (default: those active in the truth).
    """
    plt = _plt()
    tw, ew, t = _np(true_weights), _np(est_weights), _np(times)
    if shapes is None:
        idx = [i for i in range(len(names)) if tw[:, i].max() > 0.05][:8]
    else:
        idx = [list(names).index(s) for s in shapes]
    n = max(len(idx), 1)
    cols = 2 if n > 1 else 1
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6.4 * cols / 1.4, 1.7 * rows + 0.6),
                             squeeze=False, sharex=True)
    for k, i in enumerate(idx):
        ax = axes[k // cols, k % cols]
        ax.plot(t, tw[:, i], "--", color="0.3", label="truth")
        ax.plot(t, ew[:, i], color="C0", label="tracked")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(names[i], fontsize=8)
        ax.tick_params(labelsize=7)
    for k in range(len(idx), rows * cols):
        axes[k // cols, k % cols].axis("off")
    axes[0, 0].legend(fontsize=7)
    return _save(fig, path, dpi=90, title=title, title_size=10)


def png_bytes(image) -> bytes:
    """Encode an ``(H, W, 3)`` uint8 image as PNG bytes (matplotlib's writer, no OpenCV)."""
    import io

    plt = _plt()
    buf = io.BytesIO()
    plt.imsave(buf, _np(image), format="png")
    return buf.getvalue()
