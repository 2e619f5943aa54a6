"""Check what ``torchface track`` wrote for Blender and Unreal, by loading it back.

    python examples/check_avatar_export.py OUT_DIR

OUT_DIR is a ``torchface track`` output folder. The script reads ``animation.glb`` back with
pygltflib (the mesh, its morph targets and their names, the animation's weight, rotation and
translation channels, the frame count and duration, the metre scale) and with trimesh (the
mesh as a viewer would load it), and ``live_link.csv`` (the Live Link Face layout Unreal's
Live Link Face importer reads) when the rig gave one. It prints a summary, then the steps to
import both (see docs/video-guide.md), and exits with status 1 when something is missing
or inconsistent.
"""

import argparse
import csv
import sys
from pathlib import Path

import numpy as np


def check_glb(path: Path) -> dict:
    import pygltflib
    import trimesh

    gltf = pygltflib.GLTF2().load(str(path))
    mesh = gltf.meshes[0]
    prim = mesh.primitives[0]
    names = (mesh.extras or {}).get("targetNames", [])
    anim = gltf.animations[0]
    paths = sorted({c.target.path for c in anim.channels})
    times = gltf.accessors[anim.samplers[0].input]
    verts = gltf.accessors[prim.attributes.POSITION]
    size = float(np.max(np.asarray(verts.max) - np.asarray(verts.min)))
    scene = trimesh.load(str(path), force="scene")
    info = {
        "vertices": verts.count,
        "morph_targets": len(prim.targets or []),
        "target_names": names,
        "channels": paths,
        "frames": times.count,
        "duration_s": float(times.max[0]) if times.max else 0.0,
        "size_m": size,
        "trimesh_vertices": sum(len(g.vertices) for g in scene.geometry.values()),
    }
    problems = []
    if info["morph_targets"] == 0 or len(names) != info["morph_targets"]:
        problems.append("morph targets without one name each (mesh.extras.targetNames)")
    if "weights" not in paths:
        problems.append("no weights animation channel")
    if info["trimesh_vertices"] != info["vertices"]:
        problems.append("trimesh reads another vertex count")
    if not 0.05 < size < 1.0:
        problems.append(f"a face {size:.3f} m across: units not converted to metres?")
    info["problems"] = problems
    return info


def check_live_link(path: Path) -> dict:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    problems = []
    if header[:2] != ["Timecode", "BlendShapeCount"] or len(header) != 63:
        problems.append("not the Live Link Face layout (Timecode, BlendShapeCount, 61 curves)")
    if any(len(r) != len(header) for r in body):
        problems.append("rows of another width than the header")
    return {"frames": len(body), "curves": header[2:], "problems": problems}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", help="a torchface track output folder")
    args = p.parse_args(argv)
    out = Path(args.out)
    glb = out / "animation.glb"
    if not glb.is_file():
        print(f"{glb}: missing (run `torchface track SOURCE --out {out}` first)")
        return 1
    g = check_glb(glb)
    print(f"animation.glb: {g['vertices']} vertices, {g['morph_targets']} morph targets "
          f"({', '.join(g['target_names'][:4])}, ...), channels {', '.join(g['channels'])}, "
          f"{g['frames']} frames over {g['duration_s']:.2f} s, face {g['size_m']:.3f} m across")
    problems = list(g["problems"])
    ll = out / "live_link.csv"
    if ll.is_file():
        c = check_live_link(ll)
        print(f"live_link.csv: {c['frames']} frames, curves {', '.join(c['curves'][:3])}, ..., "
              f"{', '.join(c['curves'][-9:-6])}, eye angles")
        problems += c["problems"]
        if c["frames"] != g["frames"]:
            problems.append(f"live_link.csv has {c['frames']} frames, the glb {g['frames']}")
    else:
        print("live_link.csv: not written (the rig's names are neither ARKit nor FACS names)")
    print("Blender: File > Import > glTF 2.0 (.glb), pick animation.glb; the shape keys carry "
          "the rig's names and the Action Editor shows the weights and head-pose animation.")
    print("Unreal: import animation.glb (Skeletal Mesh with morph targets and its animation), "
          "or feed live_link.csv to a Live Link Face / ARKit-named rig.")
    for msg in problems:
        print(f"problem: {msg}")
    print("ok" if not problems else f"{len(problems)} problem(s)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
