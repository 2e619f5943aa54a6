"""``torchface info [RIG]``: a summary of a rig."""

from __future__ import annotations

import argparse

HELP = "print a rig summary (vertices, shapes, names, landmarks, units)"
DESCRIPTION = (
    "Print what a rig holds: vertex, triangle and shape counts, units, landmark sets, the shape "
    "names (with their FACS names for the built-in rig) and the size of each shape's largest "
    "vertex displacement. RIG is a .npz, an ICT FaceKit folder, an OBJ folder or 'builtin' "
    "(the default)."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("rig", nargs="?", default="builtin",
                        help="rig file or folder, or 'builtin' (default)")
    parser.add_argument("--units", choices=("m", "cm", "mm"), default=None,
                        help="the rig's length units, where the files do not say")
    parser.add_argument("--mesh", default=None,
                        help="glTF: the mesh whose morph targets are the shapes (default: the "
                             "one with the most)")
    from torchface.cli._safety import add_max_rig_mb

    add_max_rig_mb(parser)


def run(args) -> int:
    from torchface.io.rig_checks import UNITS, check_units
    from torchface.io.rigs import load_rig

    rig = load_rig(args.rig, units=args.units, mesh=args.mesh, max_mb=args.max_rig_mb)
    facs = None
    if args.rig == "builtin":
        from torchface.builtin import facs_name

        facs = facs_name
    print(f"rig: {args.rig}")
    print(f"  vertices:  {rig.num_vertices}")
    print(f"  triangles: {rig.faces.shape[0]}")
    print(f"  shapes:    {rig.num_shapes}")
    print(f"  units:     {rig.units}")
    lms = ", ".join(f"{k} ({v.numel()} points)" for k, v in rig.landmarks.items()) or "none"
    print(f"  landmarks: {lms}")
    lo, hi = rig.neutral.amin(0).tolist(), rig.neutral.amax(0).tolist()
    import math

    # enough decimals for 3 significant digits of the extent (a metre rig is not all 0.00)
    width = max(b - a for a, b in zip(lo, hi, strict=True))
    dec = max(2, 3 - math.floor(math.log10(max(width, 1e-30))))
    ext = " x ".join(f"{b - a:.{dec}f}" for a, b in zip(lo, hi, strict=True))
    print(f"  extent:    {ext} {rig.units} (x, y, z)")
    if rig.units in UNITS:
        check = check_units(args.rig, rig, warn=False) or "ok"
    else:
        check = "not checked (units unknown: declare them with --units)"
    print(f"  units check: {check}")
    print(f"  track --rig: {_drive_line(args.rig, rig)}")
    print("  shapes (largest vertex displacement):")
    disp = rig.deltas.norm(dim=-1).amax(-1)
    for i, name in enumerate(rig.names):
        label = f"  {facs(name)}" if facs is not None else ""
        print(f"    {i:3d} {name:<18s} {float(disp[i]):{dec + 4}.{dec}f} {rig.units}{label}")
    return 0


def _drive_line(spec, rig) -> str:
    """How ``torchface track --rig`` would drive this rig (``--drive auto``)."""
    from torchface.builtin.ict import TRACKING_FACE
    from torchface.retarget.drive import choose_mode, plan_drive

    if str(spec) == TRACKING_FACE:
        return "the tracking face itself (nothing to drive)"
    mode = choose_mode(rig.names)
    if mode == "transfer":
        return ("driven by transfer (no ARKit or FACS names: registered onto the tracking "
                "face on the first run, then cached)")
    from torchface.io.rigs import load_rig

    return "driven by " + plan_drive(load_rig(TRACKING_FACE), rig, mode).report.summary()
