"""A sketch's residual outliers, left out of Algorithm 1 in the intermediate space.

What no combination of shapes explains (the registration's residual sliding at the lips and
lids, a sketch's own spikes) would otherwise pull in helper shapes. :func:`trim_outliers`
finds those vertices from the residual of a first fit; :func:`fit_trimmed` runs Algorithm 1
without them, unless leaving them out costs what the shapes explain.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchface.core.algorithm import optimize_expression
from torchface.core.fit import fit_weights
from torchface.core.rig import BlendshapeRig

__all__ = ["TRIM_TOLERANCE", "fit_trimmed", "trim_outliers"]


def fit_trimmed(rig, sketch, trim, *, gammas, lam, lower, upper):
    """Algorithm 1 on ``rig`` without the sketch's residual outliers (:func:`trim_outliers`),
    unless leaving them out costs what the shapes explain."""
    vertices = trim_outliers(rig, sketch, trim, lower=lower, upper=upper)
    res = optimize_expression(rig, sketch, vertex_ids=vertices, gammas=gammas, lam=lam,
                              lower=lower, upper=upper)
    if vertices is not None:
        # the trim must never cost what the shapes explain: where leaving the outliers out
        # makes the whole mesh's e_rms worse by more than TRIM_TOLERANCE (it left out vertices
        # that move, e.g. a squint whose transferred shape differs from the sketch's), or
        # empties the fit, the whole mesh decides
        full = optimize_expression(rig, sketch, gammas=gammas, lam=lam, lower=lower,
                                   upper=upper)
        if float(res.rms.min()) > TRIM_TOLERANCE * float(full.rms.min()) or float(
            res.best_weights.max()
        ) < _ZERO <= float(full.best_weights.max()):
            res = full
    return res


#: a weight below this counts as "not used" (the F1 threshold of the benchmarks)
_ZERO = 0.05

#: a trimmed fit is kept while its e_rms on the whole template is at most this times the
#: untrimmed fit's
TRIM_TOLERANCE = 1.1


def trim_outliers(rig: BlendshapeRig, sketch: Tensor, trim: float, *, lower=0.0, upper=1.0,
                  k: float = 4.0):
    r"""The vertices to fit once a sketch's outliers are left out, or ``None`` (all).

    Outliers are vertices whose *residual* is far out of line after a first fit that explains
    the motion: eq (9) without the penalty (``lambda = 0``, the weights' box kept), so a
    vertex that moves as the shapes move is never an outlier however far it moves; only what
    no combination of shapes explains (a sketch's spikes, the registration's sliding at the
    lips and lids) is. A vertex is an outlier when its residual exceeds
    ``median + k * 1.4826 * MAD`` of the residuals (a robust k-sigma); at most ``trim`` of
    the vertices (the largest residuals) are left out.

    Args:
        rig: the rig the sketch is fitted with (``V`` vertices).
        sketch: ``(V, 3)`` in the rig's frame and units.
        trim: the largest fraction of vertices that may be left out, in ``[0, 1)``.
        lower, upper: the weights' box of the first fit; k: the robust threshold.

    Returns:
        ``(K,)`` int64 sorted vertex ids (on the sketch's device), or ``None`` when nothing is
        left out.

    Raises:
        ValueError: ``trim`` outside ``[0, 1)``.
    """
    if not 0.0 <= trim < 1.0:
        raise ValueError(f"trim must be in [0, 1), got {trim}")
    if trim == 0:
        return None
    n = sketch.shape[-2]
    cap = int(trim * n)
    # round-off residuals of a clean sketch are no outliers: a floor of 1e-6 of the motion
    floor = 1e-6 * float((sketch - rig.neutral).norm(dim=-1).max())
    keep = None
    for _ in range(2):  # refit without the first pass's outliers: spikes bend the first fit
        first = fit_weights(rig, sketch, lam=0.0, gamma=0.0, lower=lower, upper=upper,
                            vertex_ids=keep)
        residual = (rig(first) - sketch).norm(dim=-1)
        base = residual if keep is None else residual[keep]
        med = base.median()
        mad = (base - med).abs().median()
        thr = max(float(med + k * 1.4826 * mad), floor)
        out = residual > thr
        if int(out.sum()) > cap:
            out = torch.zeros_like(out)
            out[torch.argsort(residual, descending=True)[:cap]] = True
        if not bool(out.any()):
            return None
        keep = torch.nonzero(~out).flatten()
    if not bool(out.any()):
        return None
    return torch.nonzero(~out).flatten()
