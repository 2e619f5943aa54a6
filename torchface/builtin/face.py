"""The procedural face of the built-in rig: its layout in a parameter plane (cm), the
feature curves and point set, the height field that lifts it into 3-D, and the
triangulation (see :mod:`torchface.builtin.generate` for the whole construction)."""

from __future__ import annotations

import math

import numpy as np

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


