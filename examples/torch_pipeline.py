"""torchface modules inside your own torch optimisation.

Recovers the head rotation and the expression of a posed, expressive copy of the built-in
face (AU12L 0.8, AU26 0.5, head turned 0.2 rad): the rotation is optimised by gradient
descent, and at every step the weights are the *exact* solution of eq (9) for the
de-rotated face (:func:`torchface.core.fit.fit_weights` is differentiable with respect to the
sketch, so the loss back-propagates through the solver to the rotation). Plain gradient
descent on the weights themselves crawls here: AU26 (jaw drop) and AU27 (mouth stretch) move
the same vertices, and after 200 Adam steps AU26 is still at 0.23. Then it shows which
vertex the fitted AU12L weight is most sensitive to.

    python examples/torch_pipeline.py [--steps 100]

Prints the recovered rotation and weights next to the truth (the run is exact to about 0.01).
"""

import argparse

import torch

from torchface.builtin import load_builtin_rig
from torchface.core.fit import fit_weights
from torchface.geometry.camera import axis_angle_to_matrix


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=100)
    args = p.parse_args(argv)
    torch.manual_seed(0)
    rig = load_builtin_rig()
    w_true = torch.zeros(rig.num_shapes)
    w_true[rig.index("AU12L")], w_true[rig.index("AU26")] = 0.8, 0.5
    r_true = torch.tensor([0.05, 0.2, 0.0])
    target = rig(w_true) @ axis_angle_to_matrix(r_true).T

    rot = torch.zeros(3, requires_grad=True)
    opt = torch.optim.Adam([rot], lr=0.02)
    for _ in range(args.steps):
        sketch = target @ axis_angle_to_matrix(rot)  # the face with the head rotation undone
        w = fit_weights(rig, sketch)  # eq (9), exact and differentiable
        loss = ((rig(w) - sketch) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    w = w.detach()
    print(f"rotation {rot.detach().numpy().round(3)} (true {r_true.numpy()})")
    print(f"AU12L {w[rig.index('AU12L')]:.2f} (0.8), AU26 {w[rig.index('AU26')]:.2f} (0.5), "
          f"largest other {w[w_true == 0].max():.2f} (0)")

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
