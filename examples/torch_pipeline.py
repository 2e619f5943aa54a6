"""torchface modules inside your own torch optimisation.

Fits head rotation and blendshape weights jointly by gradient descent through the rig
(eq 1), with the regression loss of eq (9) as a prior, to a posed, expressive copy of the
built-in face; then back-propagates through ``fit_weights`` (the exact solver is
differentiable w.r.t. the sketch).

    python examples/torch_pipeline.py [--steps 200]
"""

import argparse

import torch

from torchface.builtin import load_builtin_rig
from torchface.core.fit import fit_weights
from torchface.video.lift import axis_angle_to_matrix


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=200)
    args = p.parse_args(argv)
    torch.manual_seed(0)
    rig = load_builtin_rig()
    w_true = torch.zeros(rig.num_shapes)
    w_true[rig.index("AU12L")], w_true[rig.index("AU26")] = 0.8, 0.5
    r_true = torch.tensor([0.05, 0.2, 0.0])
    target = rig(w_true) @ axis_angle_to_matrix(r_true).T

    logits = torch.full((rig.num_shapes,), -3.0, requires_grad=True)
    rot = torch.zeros(3, requires_grad=True)
    opt = torch.optim.Adam([logits, rot], lr=0.05)
    for _ in range(args.steps):
        w = torch.sigmoid(logits)  # weights in (0, 1), the box of eq (9)
        face = rig(w) @ axis_angle_to_matrix(rot).T
        loss = ((face - target) ** 2).mean() + 1e-4 * w.sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    w = torch.sigmoid(logits).detach()
    print(f"rotation {rot.detach().numpy().round(3)} (true {r_true.numpy()})")
    print(f"AU12L {w[rig.index('AU12L')]:.2f} (0.8), AU26 {w[rig.index('AU26')]:.2f} (0.5)")

    # gradients through the exact solver: how the fitted AU12L weight depends on the sketch
    sketch = rig(w_true).clone().requires_grad_(True)
    wf = fit_weights(rig, sketch)
    wf[rig.index("AU12L")].backward()
    g = sketch.grad.norm(dim=-1)
    print(f"fit_weights AU12L {wf[rig.index('AU12L')]:.2f}; most sensitive vertex "
          f"{int(g.argmax())} at {rig.neutral[g.argmax()].numpy().round(1)} cm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
