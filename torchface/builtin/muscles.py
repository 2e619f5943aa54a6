"""The Action Units of the built-in rig: Waters' linear and sphincter muscle models, jaw
and lid rotations, and the table of which muscle makes which AU (see
:mod:`torchface.builtin.generate`)."""

from __future__ import annotations

import numpy as np

from torchface.builtin.face import (
    EYE_HW,
    EYE_X,
    EYE_Y,
    MOUTH_HW,
    MOUTH_Y,
    TMJ,
    _face_height,
    _gauss,
    _lid_shell,
    _smoothstep,
)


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



def _jaw_weight(pts2):
    """1 on the jaw (lower lip, chin, mandible), 0 on the upper face; in the parameter plane."""
    x, y = pts2[:, 0], pts2[:, 1]
    ax = np.abs(x)
    beyond = np.clip(ax - MOUTH_HW, 0, None)
    tau = 0.05 + 0.55 * beyond + 0.1 * beyond**2
    return 1.0 / (1.0 + np.exp((y - MOUTH_Y) / tau))



class _Face:
    """What every AU of one rig is built from: the vertices, the parameter-plane coordinates
    of the skin, the jaw and upper-face weights, and three small constructors."""

    def __init__(self, verts, pts2, n_skin, ez, eye_curves, regions):
        V = len(verts)
        self.V, self.verts, self.n_skin, self.ez, self.eye_curves = V, verts, n_skin, ez, eye_curves
        self.skin = verts[:n_skin]
        x2, y2 = pts2[:, 0], pts2[:, 1]
        self.x2, self.y2 = x2, y2
        cav = regions["mouth_cavity"]
        jaw_w = np.zeros(V)
        jaw_w[:n_skin] = _jaw_weight(pts2)
        cv = verts[cav]
        jaw_w[cav] = _smoothstep(MOUTH_Y + 0.4, MOUTH_Y - 1.0, cv[:, 1])
        self.jaw_w = jaw_w
        self.upper = np.zeros(V)
        self.upper[:n_skin] = 1 - jaw_w[:n_skin]  # 1 on the upper lip / face, 0 on the jaw
        self.lip_zone = np.exp(-((x2 / (MOUTH_HW + 0.6)) ** 4)) * np.exp(
            -(((y2 - MOUTH_Y) / 1.1) ** 2)
        )

    def surf_z(self, x, y):
        return _face_height(np.asarray(x, float), np.asarray(y, float))

    def pt(self, x, y, depth=0.6):
        return np.array([x, y, float(self.surf_z(x, y)) - depth])

    def full(self, d_skin):
        d = np.zeros((self.V, 3))
        d[: self.n_skin] = d_skin
        return d


def action_units(verts, pts2, n_skin, ez, eye_curves, regions, names) -> np.ndarray:
    """``(len(names), V, 3)`` deltas of the AUs ``names`` on the face ``verts``."""
    f = _Face(verts, pts2, n_skin, ez, eye_curves, regions)
    out = {}
    for side, suf in ((1, "L"), (-1, "R")):
        _side_units(f, side, suf, out)
    _midline_units(f, out)
    return np.stack([out[n] for n in names], 0)


def _side_units(f, side, suf, out):
    """The AUs of one side of the face (``side`` +1: the subject's left)."""
    skin, x2, pt = f.skin, f.x2, f.pt
    s = side
    on_side = _smoothstep(-0.4, 0.4, s * x2)  # this half of the face, soft at the midline

    def lin(ax_, ay_, ix_, iy_, k, omega=40.0, beyond=1.6, depth=0.6, mask=None):
        A = pt(s * ax_, ay_, depth)
        I_ = pt(s * ix_, iy_, 0.0)
        d = waters_linear(skin, A, I_, k, omega, beyond)
        m = on_side if mask is None else on_side * mask
        return d * m[:, None]

    _upper_side_units(f, s, suf, on_side, lin, out)
    _lower_side_units(f, s, suf, on_side, lin, out)


def _upper_side_units(f, s, suf, on_side, lin, out):
    """Brows and eyelids of one side."""
    skin, x2, y2, ez, eye_curves, full = f.skin, f.x2, f.y2, f.ez, f.eye_curves, f.full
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
        return _rotate_x(skin, pivot, a_up * f_up - a_lo * f_lo)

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


def _lower_side_units(f, s, suf, on_side, lin, out):
    """Nose, cheek and mouth AUs of one side."""
    V, x2, y2, n_skin, jaw_w, upper, full = f.V, f.x2, f.y2, f.n_skin, f.jaw_w, f.upper, f.full
    brow_mask = _smoothstep(0.65, 1.2, y2)  # keep the lid margins out of brow AUs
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


def _midline_units(f, out):
    """The AUs on the midline: chin, lips, jaw, nostrils."""
    verts, skin, x2, y2, n_skin, jaw_w = f.verts, f.skin, f.x2, f.y2, f.n_skin, f.jaw_w
    lip_zone, V, pt, full = f.lip_zone, f.V, f.pt, f.full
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
