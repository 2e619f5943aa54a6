"""Generate the built-in FACS rig from scratch: a procedural face and muscle-model Action Units.

Everything here is the project's own construction (no scanned or third-party data). Run

    python -m torchface.builtin.generate [--out torchface/builtin/builtin_face.npz]

to (re)write the shipped file; :func:`torchface.builtin.load_builtin_rig` reads that file and
falls back to calling :func:`generate` (about a second) where it is missing.

How the face is made (units: centimetres; ``+y`` up, ``+z`` out of the face, ``+x`` the
subject's left, as the ICT FaceKit):

1. A 2-D point set in a *parameter plane*: a jittered hexagonal lattice inside a face
   outline, edge loops (rings) around each eye opening and around the mouth, the eyelid
   margins and the inner lip contours. Delaunay triangulation; triangles inside the eye
   openings and the mouth opening are removed, so lids and lips are free edges.
2. A height field ``z(x, y)``: an elliptic head cross-section with a forehead-to-chin profile,
   plus a brow ridge, eye sockets, eyelids lying on a spheroid shell in front of the
   eyeballs, a nose (bridge, tip, alae), cheeks and cheekbones, nasolabial folds, lips,
   mentolabial sulcus, chin and jaw line. The mouth opening is made wide in the parameter
   plane (for a clean triangulation) and squeezed shut by a smooth vertical warp.
3. Separate eyeball caps (white sclera, iris, pupil) and a dark mouth cavity behind the lips.

How the Action Units are made (one delta per AU, named by FACS code, ``L``/``R`` = the
subject's left/right, see :data:`AU_NAMES`):

* Waters (1987) *linear muscles*: a bone attachment ``A`` and a skin insertion ``I``; skin
  inside the muscle's cone of influence is pulled towards ``A`` with angular and radial
  cosine fall-offs (squared here, so the displacement field is C1 at its edges).
* Waters *sphincter muscles* (orbicularis oris, orbicularis oculi): an elliptic zone whose
  skin contracts towards the centre (and, for pucker / funnel, moves forward).
* Jaw AUs: a rotation of the jaw about the temporo-mandibular axis (or a translation for
  thrust / sideways), weighted by a smooth jaw-influence field that is 1 on the lower lip,
  chin and jaw and 0 on the upper lip, nose and cheekbones.
* Eyelid AUs: rotations of the lid skin about the eyeball's horizontal axis, so a closing lid
  slides over the eyeball and meets the lower lid.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

VERSION = 1
SEED = 20140614

# FACS code -> (FACS name, muscular basis); L/R variants share the entry of their code.
FACS = {
    "AU1": ("Inner Brow Raiser", "frontalis, pars medialis"),
    "AU2": ("Outer Brow Raiser", "frontalis, pars lateralis"),
    "AU4": ("Brow Lowerer", "corrugator supercilii, depressor supercilii"),
    "AU5": ("Upper Lid Raiser", "levator palpebrae superioris"),
    "AU6": ("Cheek Raiser", "orbicularis oculi, pars orbitalis"),
    "AU7": ("Lid Tightener", "orbicularis oculi, pars palpebralis"),
    "AU9": ("Nose Wrinkler", "levator labii superioris alaeque nasi"),
    "AU10": ("Upper Lip Raiser", "levator labii superioris"),
    "AU12": ("Lip Corner Puller", "zygomaticus major"),
    "AU14": ("Dimpler", "buccinator"),
    "AU15": ("Lip Corner Depressor", "depressor anguli oris"),
    "AU16": ("Lower Lip Depressor", "depressor labii inferioris"),
    "AU17": ("Chin Raiser", "mentalis"),
    "AU18": ("Lip Pucker", "incisivii labii superioris and inferioris"),
    "AU20": ("Lip Stretcher", "risorius with platysma"),
    "AU22": ("Lip Funneler", "orbicularis oris"),
    "AU23": ("Lip Tightener", "orbicularis oris"),
    "AU24": ("Lip Pressor", "orbicularis oris"),
    "AU25": ("Lips Part", "depressor labii inferioris, relaxed mentalis / orbicularis oris"),
    "AU26": ("Jaw Drop", "masseter relaxed; jaw rotation"),
    "AU27": ("Mouth Stretch", "pterygoids, digastric; wide jaw rotation"),
    "AU29": ("Jaw Thrust", "lateral pterygoid; jaw translation forward"),
    "AU30": ("Jaw Sideways", "pterygoids; jaw translation sideways"),
    "AU34": ("Cheek Puff", "air in the cheeks (buccinator relaxed)"),
    "AU38": ("Nostril Dilator", "nasalis, pars alaris"),
    "AU45": ("Blink", "relaxation of levator palpebrae, orbicularis oculi pars palpebralis"),
}

_BILATERAL = ["AU1", "AU2", "AU4", "AU5", "AU6", "AU7", "AU9", "AU10", "AU12", "AU14", "AU15",
              "AU16", "AU20", "AU30", "AU34", "AU45"]
_MIDLINE = ["AU17", "AU18", "AU22", "AU23", "AU24", "AU25", "AU26", "AU27", "AU29", "AU38"]


def _au_order() -> list[str]:
    names = []
    for code in FACS:
        if code in _BILATERAL:
            names += [code + "L", code + "R"]
        elif code in _MIDLINE:
            names.append(code)
    return names


AU_NAMES: list[str] = _au_order()


from torchface.builtin.face import (  # noqa: E402
    EYE_X,
    EYE_Y,
    EYEBALL_AX,
    EYEBALL_R,
    MOUTH_HW,
    MOUTH_Y,
    _disc_mesh,
    _eye_center_z,
    _eye_curves,
    _face_height,
    _half_width,
    _mouth_half_gap_param,
    _mouth_warp,
    _point_set,
    _smoothstep,
    _surface,
    _triangulate,
)
from torchface.builtin.muscles import action_units  # noqa: E402


# --- assembly ---------------------------------------------------------------------------------
def generate() -> dict:
    """Build the rig. Returns a dict of numpy arrays (the keys of the shipped ``.npz``)."""
    rng = np.random.default_rng(SEED)
    pts2, tags, faces, eye_curves = _skin_layout(rng)
    ez = _eye_center_z()
    skin = _skin_vertices(pts2, ez)
    n_skin = len(skin)
    eyes, eye_tris, eye_cols, n_disc = _eyeballs(ez, n_skin)
    cav, cav_tri = _mouth_cavity(n_skin + sum(len(ev) for ev in eyes))
    verts = np.concatenate([skin] + eyes + [cav], 0)
    all_faces = np.concatenate([faces] + eye_tris + [cav_tri], 0)
    colors = np.concatenate(
        [np.tile([0.80, 0.66, 0.58], (n_skin, 1))] + eye_cols + [np.tile([0.28, 0.08, 0.09],
                                                                        (len(cav), 1))],
        0,
    )
    colors[:n_skin] = _skin_colors(pts2, colors[:n_skin])
    # landmarks
    lm = _ibug68(pts2, tags)
    regions = {
        "skin": np.arange(n_skin),
        "eyeballs": np.arange(n_skin, n_skin + 2 * n_disc),
        "mouth_cavity": np.arange(n_skin + 2 * n_disc, len(verts)),
    }
    deltas = action_units(verts, pts2, n_skin, ez, eye_curves, regions, AU_NAMES)
    return {
        "neutral": verts.astype(np.float32),
        "deltas": deltas.astype(np.float32),
        "names": np.array(AU_NAMES),
        "faces": all_faces.astype(np.int32),
        "landmarks_ibug68": lm.astype(np.int32),
        "vertex_colors": colors.astype(np.float32),
        "region_skin": regions["skin"].astype(np.int32),
        "region_eyeballs": regions["eyeballs"].astype(np.int32),
        "region_mouth_cavity": regions["mouth_cavity"].astype(np.int32),
        "units": np.array("cm"),
        "meta_json": np.array(json.dumps(_meta())),
    }


def _skin_layout(rng):
    """The skin's parameter-plane points, tags and triangles (eye and mouth openings cut out,
    unused points dropped), and the eye curves."""
    pts2, tags, outline, eye_curves, (mu, ml) = _point_set(rng)
    holes = []
    for side in (1, -1):
        up, lo = eye_curves[side]
        holes.append(np.concatenate([up, lo[::-1][1:-1]]))
    holes.append(np.concatenate([mu, ml[::-1][1:-1]]))
    faces = _triangulate(pts2, holes, outline)
    used = np.unique(faces)
    remap = -np.ones(len(pts2), int)
    remap[used] = np.arange(len(used))
    return pts2[used], tags[used], remap[faces], eye_curves


def _skin_vertices(pts2, ez):
    """The skin's 3-D vertices: the height field over the points, the mouth squeezed shut."""
    px, py = pts2[:, 0], pts2[:, 1]
    z, lid_blend = _surface(px, py, ez)
    y3 = _mouth_warp(px, py)
    return np.stack([px, y3, z], 1)


def _eyeballs(ez, offset):
    """The two eyeball caps (right, then left): vertices, triangles numbered from
    ``offset``, colours (pupil, iris, sclera), and the vertex count of one cap."""
    disc, dtri = _disc_mesh(9, 7)
    eyes, eye_tris, eye_cols = [], [], []
    for side in (-1, 1):
        ex = side * EYE_X
        r = np.linalg.norm(disc, axis=1)
        ev = np.stack(
            [
                ex + EYEBALL_AX * disc[:, 0],
                EYE_Y + EYEBALL_R * disc[:, 1],
                ez + EYEBALL_R * np.sqrt(np.clip(1 - r**2, 0, 1)) + 0.1 * _smoothstep(0.45, 0, r),
            ],
            1,
        )
        col = np.where(
            (r < 0.14)[:, None],
            [0.05, 0.04, 0.04],
            np.where((r < 0.36)[:, None], [0.30, 0.36, 0.24], [0.93, 0.91, 0.88]),
        )
        eyes.append(ev)
        eye_cols.append(col)
        eye_tris.append(dtri + offset)
        offset += len(ev)
    return eyes, eye_tris, eye_cols, len(disc)


def _mouth_cavity(offset):
    """The mouth cavity, a dark shell behind the lips: vertices and triangles numbered from
    ``offset``."""
    cav2, ctri = _disc_mesh(5, 8)
    zc = _face_height(cav2[:, 0] * 2.4, MOUTH_Y + cav2[:, 1] * 1.6) - 1.4
    cav = np.stack([2.4 * cav2[:, 0], MOUTH_Y - 0.5 + 2.0 * cav2[:, 1], zc - 0.3], 1)
    return cav, ctri + offset


def _meta() -> dict:
    """The rig's description, stored as ``meta_json``."""
    return {
        "name": "torchface built-in FACS rig",
        "version": VERSION,
        "units": "cm",
        "generator": "torchface.builtin.generate",
        "source": "procedural (the project's own code; no scanned or third-party data)",
        "axes": "+y up, +z out of the face, +x the subject's left",
        "facs": {k: list(v) for k, v in FACS.items()},
    }


def _skin_colors(pts2, base):
    x, y = pts2[:, 0], pts2[:, 1]
    col = base.copy()
    lips = np.exp(-((x / 2.3) ** 6)) * np.exp(-(((y - MOUTH_Y) / 0.75) ** 4))
    col = col * (1 - lips[:, None]) + np.array([0.72, 0.42, 0.42]) * lips[:, None]
    brow = np.exp(-(((np.abs(x) - 2.9) / 1.9) ** 4)) * np.exp(-(((y - 2.15 - 0.25 * np.cos(
        (np.abs(x) - 2.9) / 1.9 * 1.5)) / 0.28) ** 4))
    col = col * (1 - 0.75 * brow[:, None]) + np.array([0.35, 0.25, 0.2]) * 0.75 * brow[:, None]
    return col


def _ibug68(pts2, tags):
    """Indices of the 68 iBUG landmarks (Multi-PIE order) on the skin vertices."""
    from scipy.spatial import cKDTree

    def nearest(targets, mask=None):
        ids = np.arange(len(pts2)) if mask is None else np.nonzero(mask)[0]
        _, j = cKDTree(pts2[ids]).query(np.asarray(targets, float))
        return ids[j]

    out = []
    # 0-16 jaw line, subject's right ear level -> chin -> left
    ys = np.linspace(-1.2, -12.35, 9)
    right = [[-_half_width(y) * 0.97, y] for y in ys[:-1]]
    jaw = right + [[0.0, -12.2]] + [[-p[0], p[1]] for p in right[::-1]]
    out += list(nearest(jaw))
    # 17-21 right brow outer -> inner, 22-26 left brow inner -> outer
    bx = np.array([5.0, 4.1, 3.1, 2.1, 1.2])
    by = np.array([1.75, 2.25, 2.45, 2.4, 2.2])
    out += list(nearest(np.stack([-bx, by], 1)))
    out += list(nearest(np.stack([bx[::-1], by[::-1]], 1)))
    # 27-30 nose bridge -> tip, 31-35 nostril base right -> left
    out += list(nearest([[0, 0.3], [0, -1.3], [0, -2.9], [0, -4.5]]))
    out += list(nearest([[-1.1, -5.15], [-0.55, -5.35], [0, -5.45], [0.55, -5.35], [1.1, -5.15]]))
    margin = tags == 1

    def eye(side):
        c = np.array([side * EYE_X, EYE_Y])
        up, lo = _eye_curves(side)
        inner, outer = up[0], up[-1]
        u1, u2 = up[len(up) // 3], up[2 * len(up) // 3]
        l1, l2 = lo[len(lo) // 3], lo[2 * len(lo) // 3]
        del c
        if side < 0:  # right eye: outer, upper (outer->inner), inner, lower (inner->outer)
            seq = [outer, u2, u1, inner, l1, l2]
        else:  # left eye: inner, upper (inner->outer), outer, lower (outer->inner)
            seq = [inner, u1, u2, outer, l2, l1]
        return list(nearest(seq, margin))

    out += eye(-1) + eye(1)
    inner_lip = tags == 2
    cx = MOUTH_HW
    # 48-59 outer lip: right corner, upper (right -> left), left corner, lower (left -> right)
    up_y = lambda x: MOUTH_Y + 0.58 + 0.28 * (1 - (x / cx) ** 2) - 0.12 * np.exp(-(x / 0.3) ** 2)  # noqa: E731
    lo_y = lambda x: MOUTH_Y - 0.6 - 0.42 * (1 - (x / cx) ** 2)  # noqa: E731
    ux = np.array([-1.55, -0.65, 0.0, 0.65, 1.55])
    outer = [[-cx - 0.12, MOUTH_Y]] + [[x, up_y(x)] for x in ux] + [[cx + 0.12, MOUTH_Y]]
    lx = np.array([1.55, 0.75, 0.0, -0.75, -1.55])
    outer += [[x, lo_y(x)] for x in lx]
    out += list(nearest(outer))
    # 60-67 inner lip: right corner, upper (right -> left), left corner, lower (left -> right)
    g = _mouth_half_gap_param
    ix = np.array([-1.1, 0.0, 1.1])
    inner = [[-cx, MOUTH_Y]] + [[x, MOUTH_Y + g(x)] for x in ix] + [[cx, MOUTH_Y]]
    inner += [[x, MOUTH_Y - g(x)] for x in ix[::-1]]
    out += list(nearest(inner, inner_lip))
    out = np.asarray(out)
    assert len(out) == 68 and len(np.unique(out)) == 68, "iBUG landmarks collide"
    return out




def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).with_name("builtin_face.npz")))
    args = parser.parse_args(argv)
    data = generate()
    np.savez_compressed(args.out, **data)
    print(
        f"wrote {args.out}: {data['neutral'].shape[0]} vertices, {len(data['faces'])} triangles, "
        f"{len(data['names'])} AUs"
    )
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

