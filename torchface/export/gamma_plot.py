"""The e_rms-against-gamma curve of Algorithm 1 (the paper's Fig. 8), as a PNG.

Drawn with matplotlib's object API on an Agg canvas (no pyplot, no global backend switch), so
it works headless and does not disturb a caller's own matplotlib state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_gamma_curve"]


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64).reshape(-1)


def plot_gamma_curve(
    gammas,
    rms,
    path=None,
    *,
    best_gamma: float | None = None,
    fit_rms=None,
    weights_rms=None,
    units: str = "",
    title: str | None = None,
    dpi: int = 120,
):
    """Plot e_rms (eq 10) against gamma, marking the suggested gamma (Fig. 8 style).

    Args:
        gammas: ``(G,)`` gamma values (tensor, array or list).
        rms: ``(G,)`` e_rms of the full mesh against the sketch per gamma.
        path: where to write the PNG (parent folders are created); ``None``: do not write.
        best_gamma: the gamma to mark (default: the least ``weights_rms`` where given, else
            the least ``rms``).
        fit_rms: optional ``(G,)`` e_rms on the fitted vertices (a simplified mesh), drawn dashed.
        weights_rms: optional ``(G,)`` e_rms of the weights' own face ``rig(W)`` against the
            sketch, the curve the suggestion minimises after a Laplacian rebuild
            (:class:`~torchface.core.algorithm.ExpressionResult`), drawn dash-dotted with its
            own marker at the suggested gamma.
        units: the rig's length unit for the axis label (``"cm"``).
        title: figure title.
        dpi: resolution of the PNG.

    Returns:
        The ``matplotlib.figure.Figure``.

    Raises:
        ValueError: empty input or lengths that differ.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    g, r = _np(gammas), _np(rms)
    if g.size == 0 or g.shape != r.shape:
        raise ValueError(
            f"gammas and rms must be non-empty and of equal length, got {g.size} and {r.size}"
        )
    wr = None
    if weights_rms is not None:
        wr = _np(weights_rms)
        if wr.shape != g.shape:
            raise ValueError(f"weights_rms has {wr.size} values for {g.size} gammas")
    if best_gamma is None:
        best_gamma = float(g[int(np.argmin(r if wr is None else wr))])
    best_i = int(np.argmin(np.abs(g - best_gamma)))
    unit = f" ({units})" if units and units != "unknown" else ""
    fig = Figure(figsize=(5.0, 3.4), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(g, r, "-", color="#1f4e9c", lw=1.8, marker="o" if g.size < 30 else None, ms=3,
            label="full mesh vs sketch")
    if fit_rms is not None:
        fr = _np(fit_rms)
        if fr.shape == g.shape:
            ax.plot(g, fr, "--", color="#888888", lw=1.2, label="fitted vertices")
    if wr is not None:
        ax.plot(g, wr, "-.", color="#2e8b57", lw=1.2, label="the weights' own face vs sketch")
        ax.plot([g[best_i]], [wr[best_i]], "o", color="#c0392b", ms=5, zorder=5)
    ax.plot([g[best_i]], [r[best_i]], "o", color="#c0392b", ms=7, zorder=5,
            label=f"best gamma = {g[best_i]:g}")
    # keep the label inside the axes: left of a point in the right half, below a high one
    span = g.max() - g.min()
    right = span > 0 and g[best_i] > g.min() + 0.6 * span
    lo = float(np.concatenate([r, _np(fit_rms) if fit_rms is not None else r,
                               r if wr is None else wr]).min())
    hi = float(r.max())
    high = hi > lo and r[best_i] > lo + 0.6 * (hi - lo)
    suffix = f" {units}" if unit else ""
    ax.annotate(f"gamma = {g[best_i]:g}\ne_rms = {r[best_i]:.4g}{suffix}",
                (g[best_i], r[best_i]), xytext=(-10 if right else 10, -14 if high else 14),
                textcoords="offset points", fontsize=8, color="#c0392b",
                ha="right" if right else "left", va="top" if high else "bottom")
    ax.set_xlabel("gamma")
    ax.set_ylabel(f"e_rms{unit}")
    ax.set_title(title or "Algorithm 1: e_rms against gamma", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path)
    return fig
