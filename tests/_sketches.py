"""Sketches made like the paper's first experiment (the known-AU benchmark's protocol)."""

from __future__ import annotations

import torch


def known_au_sketches(
    rig,
    count,
    *,
    seed=0,
    noise=0.05,
    twist_fraction=0.05,
    twist=0.3,
    max_shapes=6,
    low=0.2,
    high=1.0,
):
    """``count`` random expressions of 1..max_shapes shapes with weights in [low, high],
    Gaussian noise ``noise`` (rig units) on every vertex, and ``twist_fraction`` of the
    vertices offset by ``twist`` in random directions. Returns ``(weights (B,N), sketch (B,V,3))``.
    """
    g = torch.Generator().manual_seed(seed)
    N, V = rig.num_shapes, rig.num_vertices
    W = torch.zeros(count, N, dtype=rig.dtype)
    for b in range(count):
        k = int(torch.randint(1, max_shapes + 1, (1,), generator=g))
        idx = torch.randperm(N, generator=g)[:k]
        W[b, idx] = (torch.rand(k, generator=g) * (high - low) + low).to(rig.dtype)
    S = rig(W) + noise * torch.randn(count, V, 3, generator=g, dtype=rig.dtype)
    n_tw = int(round(twist_fraction * V))
    for b in range(count):
        ids = torch.randperm(V, generator=g)[:n_tw]
        d = torch.randn(n_tw, 3, generator=g, dtype=rig.dtype)
        S[b, ids] += twist * d / d.norm(dim=-1, keepdim=True)
    return W, S
