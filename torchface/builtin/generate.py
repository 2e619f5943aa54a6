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
import math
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

# --- face layout in the parameter plane (cm) ------------------------------------------------
EYE_X, EYE_Y = 3.2, 0.0  # eye centres at (+-EYE_X, EYE_Y)
EYE_HW, EYE_HU, EYE_HL = 1.42, 0.44, 0.30  # opening half width, upper / lower height
EYEBALL_AX, EYEBALL_R = 1.55, 1.2  # spheroid semi-axes: x, and y = z
LID_T = 0.1  # lid thickness in front of the eyeball
MOUTH_Y, MOUTH_HW = -7.3, 2.45  # mouth line height and half width (corners)
MOUTH_GAP_PARAM, MOUTH_GAP_3D = 0.34, 0.025  # half opening in the plane and in 3-D
TMJ = (0.0, -2.6, -8.0)  # jaw rotation axis (x direction) passes through this point


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _gauss(x, y, cx, cy, sx, sy):
    return np.exp(-(((x - cx) / sx) ** 2) - ((y - cy) / sy) ** 2)


# --- outline and feature curves ---------------------------------------------------------------
def _smooth_interp(x, xp, fp):
    """C1 monotone-cubic interpolation (a piecewise-linear profile shows as shading bands)."""
    from scipy.interpolate import PchipInterpolator

    return PchipInterpolator(xp, fp, extrapolate=True)(np.clip(x, xp[0], xp[-1]))


def _half_width(y):
    """Half width of the face outline at height ``y`` (cm)."""
    ys = np.array([-12.4, -12.0, -11.2, -10.0, -8.5, -7.0, -5.0, -2.0, 1.0, 4.0, 6.5, 8.5])
    ws = np.array([0.0, 1.9, 3.1, 4.3, 5.4, 6.1, 6.6, 6.95, 6.95, 6.5, 5.6, 3.9])
    return _smooth_interp(y, ys, ws)


def _outline(step=0.3):
    ys = np.linspace(-12.4, 8.5, 400)
    right = np.stack([-_half_width(ys), ys], 1)
    left = np.stack([_half_width(ys[::-1]), ys[::-1]], 1)
    top = np.stack([np.linspace(3.9, -3.9, 40), np.full(40, 8.5)], 1)
    top[:, 1] += 0.6 * (1 - (top[:, 0] / 3.9) ** 2)  # round the forehead top
    poly = np.concatenate([right, top, left], 0)
    return _resample(np.concatenate([poly, poly[:1]]), step)[:-1]


def _resample(curve, step):
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    n = max(int(round(s[-1] / step)), 2)
    t = np.linspace(0, s[-1], n + 1)
    return np.stack([np.interp(t, s, curve[:, 0]), np.interp(t, s, curve[:, 1])], 1)


def _eye_curves(side, n=14):
    """Upper and lower lid margins of one eye, from the inner to the outer corner.

    ``side`` is +1 (subject's left, +x) or -1. Returns (upper (n+1, 2), lower (n+1, 2)) that
    share both corner points.
    """
    u = np.linspace(-1.0, 1.0, n + 1)  # -1 inner corner, +1 outer corner
    base = 0.06 * (u + 1.0)  # the outer corner sits slightly higher
    up = base + EYE_HU * (1 - u**2) * (1 - 0.18 * u)
    lo = base - EYE_HL * (1 - u**2) * (1 + 0.12 * u)
    x = side * (EYE_X + EYE_HW * u)
    return np.stack([x, EYE_Y + up], 1), np.stack([x, EYE_Y + lo], 1)


def _mouth_half_gap_param(x):
    t = np.clip(1 - (x / MOUTH_HW) ** 2, 0, 1)
    return MOUTH_GAP_PARAM * t**0.75


def _mouth_curves(n=24):
    x = np.linspace(-MOUTH_HW, MOUTH_HW, n + 1)
    g = _mouth_half_gap_param(x)
    return np.stack([x, MOUTH_Y + g], 1), np.stack([x, MOUTH_Y - g], 1)


def _ring(upper, lower, center, grow, roundness, step):
    """A closed edge loop around an opening: the opening scaled up and blended to an ellipse."""
    loop = np.concatenate([upper, lower[::-1][1:-1]], 0)
    rel = loop - center
    hw = np.abs(rel[:, 0]).max()
    hh = max(np.abs(rel[:, 1]).max(), 0.3)
    ang = np.arctan2(rel[:, 1] / hh, rel[:, 0] / hw)
    ell = np.stack([np.cos(ang) * hw, np.sin(ang) * max(hh, 0.75 * hw * 0.55)], 1)
    shape = (1 - roundness) * rel + roundness * ell
    norm = np.linalg.norm(shape / np.array([hw, hh]), axis=1, keepdims=True).clip(1e-6)
    pts = center + shape + grow * shape / norm / np.array([1.0, 1.0])
    return _resample(np.concatenate([pts, pts[:1]]), step)[:-1]


def _point_set(rng):
    """Parameter-plane points, tagged: 0 lattice, 1 eye margin, 2 inner lip, 3 ring, 4 outline."""
    pts, tags = [], []

    def add(p, tag):
        pts.append(np.asarray(p, float))
        tags.append(np.full(len(p), tag))

    outline = _outline(0.32)
    add(outline, 4)
    eye_curves = {}
    for side in (1, -1):
        up, lo = _eye_curves(side)
        eye_curves[side] = (up, lo)
        add(np.concatenate([up, lo[1:-1]]), 1)
        center = np.array([side * EYE_X, EYE_Y])
        for k, g in enumerate([0.1, 0.22, 0.36, 0.53, 0.73, 0.96]):
            add(_ring(up, lo, center, g, min(1.0, 0.2 + 0.16 * k), 0.11 + 0.035 * k), 3)
    mu, ml = _mouth_curves()
    add(np.concatenate([mu, ml[1:-1]]), 2)
    mc = np.array([0.0, MOUTH_Y])
    for k, g in enumerate([0.12, 0.26, 0.42, 0.6, 0.8, 1.04, 1.3]):
        add(_ring(mu, ml, mc, g, min(1.0, 0.1 + 0.13 * k), 0.13 + 0.03 * k), 3)
    feat = np.concatenate(pts, 0)
    # jittered hexagonal lattice for the rest
    s = 0.29
    xs = np.arange(-7.5, 7.5, s)
    ys = np.arange(-12.6, 9.2, s * math.sqrt(3) / 2)
    gx, gy = np.meshgrid(xs, ys)
    gx = gx + (np.arange(len(ys))[:, None] % 2) * s / 2
    lat = np.stack([gx.ravel(), gy.ravel()], 1)
    lat += rng.uniform(-0.06, 0.06, lat.shape)
    from matplotlib.path import Path as MPath
    from scipy.spatial import cKDTree

    inside = MPath(outline).contains_points(lat, radius=-0.15)
    lat = lat[inside]
    d, _ = cKDTree(feat).query(lat)
    lat = lat[d > 0.75 * s]
    add(lat, 0)
    return np.concatenate(pts, 0), np.concatenate(tags), outline, eye_curves, (mu, ml)


# --- the height field ------------------------------------------------------------------------
def _face_height(x, y):
    """Depth ``z`` of the skin (before the eyelid shell blend), cm."""
    w = _half_width(np.clip(y, -12.0, 8.5)) + 0.35
    depth = _smooth_interp(
        y, np.array([-13.0, -10, -6, 0, 4, 9]), np.array([5.5, 7.0, 8.0, 8.0, 7.5, 6.5])
    )
    r = np.clip(np.abs(x) / (w * 1.1), 0, 0.999)
    z = -depth * (1 - np.sqrt(1 - r**2))
    # midline profile: forehead slopes back at the top, chin and jaw slope back at the bottom
    z += _smooth_interp(
        y,
        np.array([-13.0, -12.0, -10.8, -9.0, -7.3, -6.0, -3.0, 0.0, 2.5, 5.0, 7.0, 9.0]),
        np.array([-3.6, -2.1, -0.55, -0.55, 0.1, 0.15, 0.0, -0.35, 0.2, -0.1, -0.9, -2.2]),
    )
    ax = np.abs(x)
    # brow ridge and superciliary arches
    z += 0.55 * _gauss(ax, y, 2.6, 2.1, 2.6, 0.75) + 0.2 * _gauss(ax, y, 0.0, 2.0, 1.4, 0.9)
    # eye sockets
    z -= 1.05 * _gauss(ax, y, EYE_X - 0.1, EYE_Y + 0.15, 1.9, 1.25)
    # temples
    z -= 0.45 * _gauss(ax, y, 5.9, 2.5, 1.0, 1.8)
    # cheekbones and cheeks
    z += 0.55 * _gauss(ax, y, 4.6, -2.0, 1.5, 1.0) + 0.5 * _gauss(ax, y, 3.3, -3.8, 1.7, 1.5)
    # cheek hollow below the cheekbone
    z -= 0.3 * _gauss(ax, y, 5.0, -5.8, 1.3, 1.4)
    # nose: bridge rising to the tip, then the columella down to the upper lip
    t = np.clip((y - 0.6) / (-4.7 - 0.6), 0, 1)  # 0 at the nasion, 1 at the tip
    ridge_h = np.where(y > -4.7, 0.5 + 1.45 * t**1.4, 0.0)
    ridge_w = 0.42 + 0.5 * t**2
    z += ridge_h * np.exp(-((x / ridge_w) ** 2)) * _smoothstep(1.8, 0.2, y)
    z += 0.85 * _gauss(x, y, 0.0, -4.5, 0.7, 0.65)  # tip
    z += 0.55 * _gauss(ax, y, 1.25, -4.85, 0.5, 0.55)  # alae
    z += 0.9 * _gauss(x, y, 0.0, -5.3, 0.45, 0.45)  # columella / subnasale
    z -= 0.25 * _gauss(ax, y, 1.9, -4.9, 0.25, 0.6)  # alar crease
    # nasolabial folds: a shallow groove from the ala to beside the mouth corner
    t2 = np.clip((y + 4.9) / (-8.3 + 4.9), 0, 1)
    fold_x = 1.95 + 1.2 * t2
    z -= 0.18 * np.exp(-(((ax - fold_x) / 0.35) ** 2)) * _smoothstep(-4.5, -5.2, y) * (
        _smoothstep(-9.0, -8.0, y)
    )
    # philtrum
    z -= 0.1 * _gauss(x, y, 0.0, -6.1, 0.22, 0.5)
    # lips: upper and lower vermilion bulges, corners tucked in
    lip_x = np.exp(-((x / 2.0) ** 4))
    z += 0.75 * lip_x * _gauss(0, y, 0, MOUTH_Y + 0.4, 1, 0.42)
    z += 0.8 * lip_x * _gauss(0, y, 0, MOUTH_Y - 0.5, 1, 0.45)
    z -= 0.35 * _gauss(ax, y, MOUTH_HW + 0.2, MOUTH_Y, 0.45, 0.5)
    # mentolabial sulcus, chin
    z -= 0.28 * _gauss(x, y, 0.0, -8.9, 1.6, 0.4)
    z += 0.45 * _gauss(x, y, 0.0, -10.4, 1.5, 0.9)
    # jaw line: a slight edge along the mandible
    z += 0.25 * _gauss(ax, y, 5.2, -9.0, 1.2, 1.0)
    return z


def _eye_center_z():
    """Depth of the eyeball centre, so the lid shell meets the socket smoothly."""
    ang = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    rx, ry = EYEBALL_AX + LID_T, EYEBALL_R + LID_T
    x = EYE_X + 1.05 * rx * np.cos(ang)
    y = EYE_Y + 1.05 * ry * np.sin(ang)
    return float(_face_height(x, y).mean()) - 0.75


def _lid_shell(x, y, ez):
    rx, ry = EYEBALL_AX + LID_T, EYEBALL_R + LID_T
    ex = np.sign(x) * EYE_X
    rho2 = ((x - ex) / rx) ** 2 + ((y - EYE_Y) / ry) ** 2
    return ez + ry * np.sqrt(np.clip(1 - rho2, 0, 1)), np.sqrt(rho2)


def _surface(x, y, ez):
    zf = _face_height(x, y)
    zl, rho = _lid_shell(x, y, ez)
    b = _smoothstep(1.12, 0.78, rho)
    return b * zl + (1 - b) * zf, b


def _mouth_warp(x, y):
    """Vertical warp that closes the parameter-plane mouth opening down to MOUTH_GAP_3D."""
    g = _mouth_half_gap_param(x)
    target = MOUTH_GAP_3D * np.clip(1 - (x / MOUTH_HW) ** 2, 0, 1) ** 0.75
    shift = g - target
    dy = y - MOUTH_Y
    fall = np.exp(-(np.clip(np.abs(dy) - g, 0, None) ** 2) / 0.8**2)
    return y - np.sign(dy) * shift * fall


# --- topology ----------------------------------------------------------------------------------
def _cross2(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _triangulate(pts2, holes, outline):
    from matplotlib.path import Path as MPath
    from scipy.spatial import Delaunay

    tri = Delaunay(pts2).simplices
    c = pts2[tri].mean(1)
    keep = MPath(outline).contains_points(c)
    for poly in holes:
        keep &= ~MPath(poly).contains_points(c)
    tri = tri[keep]
    # drop boundary slivers (very obtuse triangles along a concave outline)
    p = pts2[tri]
    e = np.linalg.norm(p - np.roll(p, 1, axis=1), axis=2)
    area = 0.5 * np.abs(_cross2(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]))
    tri = tri[area > 1e-4 * e.max(1) ** 2]
    p = pts2[tri]
    cross = _cross2(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    tri[cross < 0] = tri[cross < 0][:, [0, 2, 1]]  # counter-clockwise seen from +z
    return tri


def _disc_mesh(n_rings, n0):
    """Unit-disc polar mesh: points (P, 2) and triangles (counter-clockwise)."""
    from scipy.spatial import Delaunay

    pts = [np.zeros((1, 2))]
    for k in range(1, n_rings + 1):
        r = k / n_rings
        m = n0 * k
        a = np.linspace(0, 2 * np.pi, m, endpoint=False) + 0.5 * (k % 2) * 2 * np.pi / m
        pts.append(np.stack([r * np.cos(a), r * np.sin(a)], 1))
    pts = np.concatenate(pts)
    tri = Delaunay(pts).simplices
    p = pts[tri]
    cross = _cross2(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    tri[cross < 0] = tri[cross < 0][:, [0, 2, 1]]
    return pts, tri


# --- muscle models ------------------------------------------------------------------------
def waters_linear(points, attach, insert, strength, omega_deg=40.0, fall_beyond=1.6):
    """Waters (1987) linear muscle: displacement of ``points`` (V, 3) towards ``attach``.

    A point at distance ``D`` from the attachment, ``mu`` off the muscle axis (attachment ->
    insertion), moves by ``strength * a(mu) * r(D)`` towards the attachment, with
    ``a = cos^2(pi/2 mu/omega)`` (0 beyond ``omega``) and ``r`` rising as ``cos^2`` from 0 at
    the attachment to 1 at ``Rs = |I - A|`` and falling to 0 at ``Rf = fall_beyond * Rs``.
    """
    a_ = np.asarray(attach, float)
    i_ = np.asarray(insert, float)
    axis = i_ - a_
    rs = np.linalg.norm(axis)
    axis = axis / rs
    rf = fall_beyond * rs
    d = points - a_
    dist = np.linalg.norm(d, axis=1).clip(1e-9)
    mu = np.arccos(np.clip((d @ axis) / dist, -1, 1))
    om = np.radians(omega_deg)
    ang = np.where(mu < om, np.cos(0.5 * np.pi * mu / om) ** 2, 0.0)
    rad = np.where(
        dist <= rs,
        np.sin(0.5 * np.pi * dist / rs) ** 2,
        np.where(dist <= rf, np.cos(0.5 * np.pi * (dist - rs) / (rf - rs)) ** 2, 0.0),
    )
    return (strength * ang * rad)[:, None] * (-d / dist[:, None])


def waters_sphincter(points, center, semi_axes, strength, forward=0.0, axis_weights=(1, 1)):
    """Waters sphincter: skin inside an ellipse contracts towards its centre.

    ``f = cos^2(pi/2 rho)`` with ``rho`` the elliptic radius (``semi_axes`` in x, y); the
    displacement is ``strength * f * (center - p)`` in x / y (scaled by ``axis_weights``)
    plus ``forward * f`` in +z (protrusion).
    """
    c = np.asarray(center, float)
    rel = points[:, :2] - c[:2]
    rho = np.sqrt((rel[:, 0] / semi_axes[0]) ** 2 + (rel[:, 1] / semi_axes[1]) ** 2)
    f = np.where(rho < 1, np.cos(0.5 * np.pi * rho) ** 2, 0.0)
    out = np.zeros_like(points)
    out[:, 0] = -strength * f * rel[:, 0] * axis_weights[0]
    out[:, 1] = -strength * f * rel[:, 1] * axis_weights[1]
    out[:, 2] = forward * f
    return out


def _rotate_x(points, pivot, angle):
    """Rotate ``points`` (V, 3) about the x-parallel axis through ``pivot`` by ``angle`` (V,)."""
    p = points - pivot
    c, s = np.cos(angle), np.sin(angle)
    y = c * p[:, 1] - s * p[:, 2]
    z = s * p[:, 1] + c * p[:, 2]
    return np.stack([p[:, 0], y, z], 1) + pivot - points


# --- assembly ---------------------------------------------------------------------------------
def generate() -> dict:
    """Build the rig. Returns a dict of numpy arrays (the keys of the shipped ``.npz``)."""
    rng = np.random.default_rng(SEED)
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
    pts2, tags, faces = pts2[used], tags[used], remap[faces]

    ez = _eye_center_z()
    px, py = pts2[:, 0], pts2[:, 1]
    z, lid_blend = _surface(px, py, ez)
    y3 = _mouth_warp(px, py)
    skin = np.stack([px, y3, z], 1)
    n_skin = len(skin)

    # eyeballs
    disc, dtri = _disc_mesh(9, 7)
    eyes, eye_tris, eye_cols = [], [], []
    offset = n_skin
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
    # mouth cavity: a dark shell behind the lips
    cav2, ctri = _disc_mesh(5, 8)
    zc = _face_height(cav2[:, 0] * 2.4, MOUTH_Y + cav2[:, 1] * 1.6) - 1.4
    cav = np.stack([2.4 * cav2[:, 0], MOUTH_Y - 0.5 + 2.0 * cav2[:, 1], zc - 0.3], 1)
    cav_tri = ctri + offset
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
        "eyeballs": np.arange(n_skin, n_skin + 2 * len(disc)),
        "mouth_cavity": np.arange(n_skin + 2 * len(disc), len(verts)),
    }
    deltas = _action_units(verts, pts2, n_skin, ez, eye_curves, regions)
    meta = {
        "name": "torchface built-in FACS rig",
        "version": VERSION,
        "units": "cm",
        "generator": "torchface.builtin.generate",
        "source": "procedural (the project's own code; no scanned or third-party data)",
        "axes": "+y up, +z out of the face, +x the subject's left",
        "facs": {k: list(v) for k, v in FACS.items()},
    }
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
        "meta_json": np.array(json.dumps(meta)),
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


def _jaw_weight(pts2):
    """1 on the jaw (lower lip, chin, mandible), 0 on the upper face; in the parameter plane."""
    x, y = pts2[:, 0], pts2[:, 1]
    ax = np.abs(x)
    beyond = np.clip(ax - MOUTH_HW, 0, None)
    tau = 0.05 + 0.55 * beyond + 0.1 * beyond**2
    return 1.0 / (1.0 + np.exp((y - MOUTH_Y) / tau))


def _action_units(verts, pts2, n_skin, ez, eye_curves, regions):
    V = len(verts)
    skin = verts[:n_skin]
    x2, y2 = pts2[:, 0], pts2[:, 1]
    cav = regions["mouth_cavity"]
    jaw_w = np.zeros(V)
    jaw_w[:n_skin] = _jaw_weight(pts2)
    cv = verts[cav]
    jaw_w[cav] = _smoothstep(MOUTH_Y + 0.4, MOUTH_Y - 1.0, cv[:, 1])
    upper = np.zeros(V)
    upper[:n_skin] = 1 - jaw_w[:n_skin]  # 1 on the upper lip / face, 0 on the jaw
    lip_zone = np.exp(-((x2 / (MOUTH_HW + 0.6)) ** 4)) * np.exp(-(((y2 - MOUTH_Y) / 1.1) ** 2))

    def surf_z(x, y):
        return _face_height(np.asarray(x, float), np.asarray(y, float))

    def pt(x, y, depth=0.6):
        return np.array([x, y, float(surf_z(x, y)) - depth])

    def full(d_skin):
        d = np.zeros((V, 3))
        d[:n_skin] = d_skin
        return d

    out = {}
    for side, suf in ((1, "L"), (-1, "R")):
        s = side
        on_side = _smoothstep(-0.4, 0.4, s * x2)  # this half of the face, soft at the midline

        def lin(ax_, ay_, ix_, iy_, k, omega=40.0, beyond=1.6, depth=0.6, mask=None):
            A = pt(s * ax_, ay_, depth)  # noqa: B023 (called in this iteration)
            I_ = pt(s * ix_, iy_, 0.0)  # noqa: B023 (called in this iteration)
            d = waters_linear(skin, A, I_, k, omega, beyond)
            m = on_side if mask is None else on_side * mask  # noqa: B023 (called in this iteration)
            return d * m[:, None]

        brow_mask = _smoothstep(0.65, 1.2, y2)  # keep the lid margins out of brow AUs
        # AU1 inner brow raiser: medial frontalis
        out["AU1" + suf] = full(lin(1.3, 7.8, 1.4, 2.2, 0.75, 28, 1.5, mask=brow_mask))
        # AU2 outer brow raiser: lateral frontalis
        out["AU2" + suf] = full(lin(4.3, 7.5, 4.4, 2.0, 0.75, 26, 1.5, mask=brow_mask))
        # AU4 brow lowerer: corrugator (medial-down) + depressor supercilii (down)
        d4 = lin(0.5, 0.9, 2.9, 2.4, 0.7, 34, 1.4, mask=brow_mask)
        d4 += lin(0.5, -0.6, 1.3, 2.1, 0.5, 28, 1.35, mask=brow_mask)
        out["AU4" + suf] = full(d4)
        # eyelids: rotations about the eyeball's horizontal axis
        up, lo = eye_curves[s]
        xs = up[:, 0] if s > 0 else up[::-1, 0]
        upy = up[:, 1] if s > 0 else up[::-1, 1]
        loy = lo[:, 1] if s > 0 else lo[::-1, 1]
        yu = np.interp(x2, xs, upy, left=EYE_Y, right=EYE_Y)
        yl = np.interp(x2, xs, loy, left=EYE_Y, right=EYE_Y)
        zu, _ = _lid_shell(x2, yu, ez)
        zl, _ = _lid_shell(x2, yl, ez)
        th_u = np.arctan2(yu - EYE_Y, zu - ez)
        th_l = np.arctan2(yl - EYE_Y, zl - ez)
        gap = th_u - th_l  # angle between the margins at each x (0 at the corners)
        inside_x = (np.abs(x2 - s * EYE_X) < EYE_HW).astype(float) * on_side
        f_up = inside_x * (y2 >= yu - 1e-9) * _smoothstep(1.5, 0.0, y2 - yu)
        f_lo = inside_x * (y2 <= yl + 1e-9) * _smoothstep(1.2, 0.0, yl - y2)
        pivot = np.array([s * EYE_X, EYE_Y, ez])

        def lid(a_up, a_lo):
            # positive a_up closes the upper lid (rotates it down), positive a_lo lifts the lower
            return _rotate_x(skin, pivot, a_up * f_up - a_lo * f_lo)  # noqa: B023 (called in this iteration)

        # AU45 blink: upper lid down 80 % of the gap, lower lid up 20 %: they meet
        out["AU45" + suf] = full(lid(0.8 * gap, 0.2 * gap))
        # AU5 upper lid raiser
        d5 = lid(-0.42 * gap, 0.0)
        d5[:, 1] += 0.25 * f_up * (1 - f_up) * 4 * inside_x  # the lid fold slides up
        out["AU5" + suf] = full(d5)
        # AU7 lid tightener: lower lid up, narrowing of the opening (palpebral sphincter)
        d7 = lid(0.15 * gap, 0.5 * gap)
        d7 += waters_sphincter(skin, pivot, (2.4, 1.7), 0.2, 0.05) * on_side[:, None]
        out["AU7" + suf] = full(d7)
        # AU6 cheek raiser: orbital orbicularis oculi draws the skin around the eye inwards,
        # mostly lifting the cheek; the lower lid is pushed up a little
        c6 = np.array([s * (EYE_X + 0.2), EYE_Y - 0.4, ez])
        d6 = waters_sphincter(skin, c6, (3.6, 3.4), 0.32, forward=0.35, axis_weights=(0.6, 1.0))
        ring = _smoothstep(0.9, 1.6, np.hypot((x2 - s * EYE_X) / 1.45, (y2 - EYE_Y) / 1.0))
        d6 = d6 * (ring * on_side)[:, None] + lid(0.0, 0.14 * gap)
        out["AU6" + suf] = full(d6)
        # AU9 nose wrinkler: levator labii sup. alaeque nasi + procerus pull on the brow
        d9 = lin(0.75, 0.6, 1.35, -4.9, 0.7, 26, 1.35, depth=0.4, mask=upper[:n_skin])
        d9 += lin(0.4, -1.2, 0.9, 1.9, 0.22, 25, 1.3, mask=brow_mask)
        out["AU9" + suf] = full(d9)
        # AU10 upper lip raiser: levator labii superioris from the infraorbital margin
        out["AU10" + suf] = full(lin(2.0, -2.3, 1.2, -6.8, 0.6, 30, 1.3, mask=upper[:n_skin]))
        # AU12 lip corner puller: zygomaticus major from the zygomatic bone
        out["AU12" + suf] = full(lin(5.7, -2.0, MOUTH_HW, MOUTH_Y, 0.85, 30, 1.35, depth=1.0))
        # AU14 dimpler: buccinator pulls the corner back and in; a dimple beside it
        d14 = lin(4.6, MOUTH_Y + 0.05, MOUTH_HW - 0.1, MOUTH_Y, 0.35, 25, 1.4, depth=3.0)
        dimple = _gauss(s * x2, y2, MOUTH_HW + 0.8, MOUTH_Y - 0.1, 0.5, 0.6) * on_side
        d14[:, 2] -= 0.6 * dimple
        d14[:, 1] += 0.12 * dimple
        out["AU14" + suf] = full(d14)
        # AU15 lip corner depressor: depressor anguli oris from the mandible
        out["AU15" + suf] = full(lin(3.5, -11.3, MOUTH_HW, MOUTH_Y, 0.7, 25, 1.35, depth=0.7))
        # AU16 lower lip depressor: depressor labii inferioris
        out["AU16" + suf] = full(
            lin(1.7, -10.8, 0.9, MOUTH_Y - 0.3, 0.7, 30, 1.3, mask=jaw_w[:n_skin])
        )
        # AU20 lip stretcher: risorius from the parotid fascia, horizontal
        d20 = lin(6.3, MOUTH_Y - 1.6, MOUTH_HW, MOUTH_Y, 0.7, 22, 1.35, depth=-0.2)
        out["AU20" + suf] = full(d20)
        # AU34 cheek puff
        n = np.array([s * 0.45, -0.1, 1.0])
        puff = _gauss(s * x2, y2, 4.0, -6.3, 1.55, 1.5) * on_side
        out["AU34" + suf] = full(0.8 * puff[:, None] * n)
        # AU30 jaw sideways (to the subject's side)
        d30 = np.zeros((V, 3))
        d30[:, 0] = s * 0.6 * jaw_w
        out["AU30" + suf] = d30

    jaw_pivot = np.array(TMJ)

    def jaw_rotation(deg):
        return _rotate_x(verts, jaw_pivot, np.radians(deg) * jaw_w)

    # AU17 chin raiser: mentalis pushes the chin boss up and the lower lip up and out
    d17 = waters_linear(skin, pt(0, -8.5, 0.8), pt(0, -10.6, 0.0), 0.8, 50, 1.45)
    d17[:, 0] *= 0.3
    d17 += (0.22 * _gauss(x2, y2, 0, MOUTH_Y - 0.6, 1.6, 0.6) * jaw_w[:n_skin])[:, None] * [
        0, 0.4, 1.0]
    out["AU17"] = full(d17)
    mc = np.array([0.0, MOUTH_Y, 0.0])
    # AU18 lip pucker: corners drawn to the middle, lips pushed forward
    out["AU18"] = full(waters_sphincter(skin, mc, (3.3, 1.6), 0.36, 0.5, (1.0, 0.15)))
    # AU22 lip funneler: lips forward and turned out (away from the mouth line)
    d22 = waters_sphincter(skin, mc, (2.9, 1.5), 0.05, 0.4, (1.0, 0.0))
    ev = np.sign(y2 - MOUTH_Y) * 0.45 * np.exp(-((x2 / 1.6) ** 2)) * np.exp(
        -(((y2 - MOUTH_Y) / 0.5) ** 2))
    d22[:, 1] += ev
    out["AU22"] = full(d22)
    # AU23 lip tightener: lips narrowed vertically and rolled in slightly
    d23 = waters_sphincter(skin, mc, (3.2, 1.5), 0.55, -0.45, (0.15, 1.0))
    out["AU23"] = full(d23)
    # AU24 lip pressor: lips pressed together, the skin above / below bulges
    d24 = waters_sphincter(skin, mc, (2.9, 2.2), 0.3, 0.0, (0.05, 1.0))
    bulge = np.exp(-((x2 / 2.2) ** 4)) * np.exp(-(((np.abs(y2 - MOUTH_Y) - 1.0) / 0.45) ** 2))
    d24[:, 2] += 0.35 * bulge - 0.15 * lip_zone * np.exp(-(((y2 - MOUTH_Y) / 0.5) ** 2))
    out["AU24"] = full(d24)
    # AU25 lips part: the lower lip drops and the upper lip lifts, without the jaw
    part = np.exp(-((x2 / 2.0) ** 4)) * np.exp(-(((y2 - MOUTH_Y) / 0.9) ** 2))
    d25 = np.zeros((n_skin, 3))
    d25[:, 1] = part * np.where(y2 > MOUTH_Y, 0.2, -0.5)
    d25[:, 2] = part * np.where(y2 > MOUTH_Y, 0.0, 0.12)
    out["AU25"] = full(d25)
    # AU26 jaw drop: jaw rotation about the TMJ axis
    out["AU26"] = jaw_rotation(9.0)
    # AU27 mouth stretch: a wide rotation and the lips stretched thin around the opening
    d27 = jaw_rotation(15.0)
    d27[:n_skin] += waters_sphincter(skin, mc, (3.4, 2.6), 0.3, -0.4, (1.0, -0.3))
    out["AU27"] = d27
    # AU29 jaw thrust
    d29 = np.zeros((V, 3))
    d29[:, 2] = 0.55 * jaw_w
    d29[:, 1] = 0.1 * jaw_w
    out["AU29"] = d29
    # AU38 nostril dilator: alae pushed out sideways
    d38 = np.zeros((n_skin, 3))
    ala = _gauss(np.abs(x2), y2, 1.3, -4.9, 0.75, 0.7)
    d38[:, 0] = 0.4 * np.sign(x2) * ala
    d38[:, 1] = 0.12 * ala
    d38[:, 2] = 0.1 * ala
    out["AU38"] = full(d38)
    return np.stack([out[n] for n in AU_NAMES], 0)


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
