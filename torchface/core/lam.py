r"""A noise-adaptive ``lambda`` for eq (9): ``lam="auto"``.

Why lambda should follow the noise: the L1 term keeps a shape out of the support as long as
``lambda`` exceeds the data term's gradient the noise alone produces. With per-coordinate
noise ``sigma`` on ``n`` vertices, that gradient, ``2 D^T e / (n s^2)``, has a spread of about
``2 sigma / (s sqrt(n))`` (``s^2`` the rig's mean squared blendshape displacement, as in eq 9).
So the penalty that keeps noise out scales like ``(sigma / s) / sqrt(n)``: the ``1/sqrt(n)`` is
what :func:`~torchface.core.fit.default_lambda` already does; the ``sigma / s`` is what it
cannot know, since it fixes the noise at the known-AU benchmark's (0.05 cm on the ICT face,
0.13 % of its size).

:func:`auto_lambda` estimates ``sigma`` from the sketch itself: a first fit at the default
lambda, then the residual on the fitted vertices, robustly (the median of the per-vertex
residual lengths, divided by 1.5382, the median length of a 3-D standard normal vector, so
spikes on a few vertices do not count; corrected for the degrees of freedom the fit used). The
lambda is the default one scaled by the ratio of that noise-to-motion ratio ``sigma / s`` to
the benchmark's (:data:`REFERENCE_NOISE_RATIO`), clamped to ``[1/4, 20]`` times the default.
Residual the rig cannot explain for other reasons (a sketch drawn off the rig's span, shapes
transferred onto another face) counts as noise too, which is what it should do: the fit
should then trust single vertices less.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["auto_lambda", "estimate_noise", "REFERENCE_NOISE_RATIO"]

#: ``sigma / s`` of the known-AU benchmark (0.05 cm noise per coordinate on the ICT face, whose
#: shapes move its 9,409 vertices by ``s = 0.2765`` cm RMS): the noise the default lambda is
#: tuned for. ``s`` is always the whole rig's (not the fitted vertices'), so that 68 landmarks
#: and the full mesh of one rig compare their noise with the same yardstick.
REFERENCE_NOISE_RATIO = 0.05 / 0.2765

#: the median length of a 3-D standard normal vector (chi with 3 degrees of freedom)
_CHI3_MEDIAN = 1.5382

#: the range auto_lambda may move away from the default, as factors of it
_CLAMP = (0.25, 20.0)


def estimate_noise(rig, sketch: Tensor, *, vertex_ids=None, lower=0.0, upper=1.0) -> Tensor:
    """Per-coordinate noise ``sigma`` of a sketch against the rig's span (rig units).

    Args:
        rig: the :class:`~torchface.core.rig.BlendshapeRig`.
        sketch: ``(..., V, 3)`` (or ``(..., K, 3)`` with ``vertex_ids``).
        vertex_ids: the fitted vertices (``None``: all).
        lower, upper: the weights' box of the first fit.

    Returns:
        ``(...)`` float64 estimates, one per sketch.
    """
    from torchface.core.fit import fit_weights
    from torchface.core.regression import select_sketch

    sk = select_sketch(rig, sketch, vertex_ids).double()
    w = fit_weights(rig, sketch, vertex_ids=vertex_ids, lower=lower, upper=upper).double()
    ids = None if vertex_ids is None else torch.as_tensor(vertex_ids, device=sk.device).long()
    neutral = rig.neutral.double() if ids is None else rig.neutral.double()[ids]
    deltas = rig.deltas.double() if ids is None else rig.deltas.double()[:, ids]
    fitted = neutral + torch.einsum("...n,nvd->...vd", w, deltas)
    r = (fitted - sk).norm(dim=-1)
    n = r.shape[-1]
    k = (w > 1e-6).sum(-1).double()
    dof = torch.clamp(3.0 * n - k, min=1.0) / (3.0 * n)
    return r.median(dim=-1).values / _CHI3_MEDIAN / dof.sqrt()


def auto_lambda(rig, sketch: Tensor, *, vertex_ids=None, lower=0.0, upper=1.0) -> float:
    """``lambda`` of eq (9) chosen from the sketch's noise (see the module's description).

    Args:
        rig, sketch, vertex_ids, lower, upper: as :func:`~torchface.core.fit.fit_weights`; a batch
            of sketches (frames of one video) shares one lambda, from the median noise.

    Returns:
        the lambda (a float).
    """
    from torchface.core.fit import default_lambda, system

    n = rig.num_vertices if vertex_ids is None else torch.as_tensor(vertex_ids).numel()
    base = default_lambda(n)
    sigma = float(estimate_noise(rig, sketch, vertex_ids=vertex_ids, lower=lower,
                                 upper=upper).median())
    s = math.sqrt(float(system(rig).s2))
    if not math.isfinite(sigma) or s <= 0:
        return base
    ratio = (sigma / s) / REFERENCE_NOISE_RATIO
    return base * min(max(ratio, _CLAMP[0]), _CLAMP[1])
