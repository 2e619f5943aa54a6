"""The training takes of the learned read-out (``train_readout.py``): a rig's head, rendered
under random looks and identities, run through the landmark network and the fit.

Each take is a clip of the *head* (the rig tracked, or a fuller mesh holding it, such as the
ICT FaceKit's whole head with eyeballs, teeth and mouth socket) rendered by torchface's
renderer with a random look and person (:data:`LOOK`): skin tone, brow shape and darkness, lip
and iris colour, identity (the rig's identity modes, ``c ~ N(0, 1)``, the eyeballs moved with
their sockets), light direction and strength, a two-colour background, framing (face width
24-40 % of the image, off centre) and focal length (550-1400 px at 640x480), with the
expression schedule and head motion of the known-truth benchmark (``track_known_truth.py``).

Nothing here names a vertex of a particular rig. The head's parts (:class:`HeadParts`) come
from its geometry and its iBUG-68 landmarks (:func:`head_parts`): the rig's own vertices are
the face; the rest of the mesh that touches them splits into the outer skin, the mouth socket
and the eye sockets; the loose pieces near an eye are its eyeball (the round ones), its
eyelashes (those reaching out past the ball) and see-through helper meshes (the others, left
out of the render), those near the mouth its gums and tongue (the largest) and its teeth. On
the ICT head this gives exactly the kit's own part table (``ICT-FaceKit-README.md``); a
face-only rig has a face and nothing else, its eyes and mouth rendered as holes. Lengths are
in units of the face's size (:data:`REFERENCE_IOD`).

Run from the repository root (``python benchmarks/train_readout.py``), which puts this folder
on ``sys.path``; the schedules come from ``track_known_truth`` the same way.
"""

from __future__ import annotations

import colorsys
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import track_known_truth as KT

#: frames of a training take, and its first frames at rest
FRAMES = 150
REST = 20
#: the ranges each take's look is drawn from (recorded in the read-out's manifest). Lengths
#: are in units of the face's size: the ICT head's, cm, scaled by the rig's inter-ocular
#: distance over :data:`REFERENCE_IOD`
LOOK = {
    "image_size": [640, 480],
    "focal_px": [550.0, 1400.0],
    "face_width_fraction": [0.24, 0.40],
    "off_centre_fraction": 0.15,
    "skin_hsv": [[0.02, 0.09], [0.25, 0.6], [0.35, 0.95]],
    "lip_radius": [0.35, 0.55],
    "brow_offset": [0.1, 0.4],
    "brow_radius": [0.35, 0.8],
    "brow_darkness": [0.15, 0.6],
    "iris_hsv": [[0.05, 0.6], [0.3, 0.8], [0.1, 0.5]],
    "iris_degrees": [24.0, 32.0],
    "light_x": [-0.6, 0.6],
    "light_y": [-0.2, 0.8],
    "ambient": [0.2, 0.5],
    "specular": [0.0, 0.15],
    "background": [0.05, 0.8],
    "identity": "c ~ N(0, 1) per identity mode",
    "head_motion_degrees": {"yaw": 15.0, "pitch": 8.0, "roll": 5.0},
}
#: the outer-eye-corner distance (iBUG 36-45) of the ICT head's neutral, cm: the face size
#: the lengths of :data:`LOOK` were chosen on (a rig of another size has them scaled)
REFERENCE_IOD = 8.917960166931152


def _hsv(h, s, v):
    return np.array(colorsys.hsv_to_rgb(h, s, v))


# --------------------------------------------------------------------------------------------
# the head's parts, from its geometry
# --------------------------------------------------------------------------------------------
@dataclass
class HeadParts:
    """Vertex ids (into the head) of each part of a head (:func:`head_parts`); ``face`` is in
    the tracked rig's vertex order (``face[i]``: the head's vertex of the rig's vertex ``i``).
    ``eyeballs`` and ``sockets`` list one array per eye, in the head's vertex order."""

    face: np.ndarray
    skin: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    mouth_socket: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    eye_sockets: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    gums: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    teeth: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    eyeballs: list = field(default_factory=list)
    eyelashes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    hidden: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    other: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def summary(self) -> dict:
        """Vertex counts per part, as ``[first, last]`` spans where a part is contiguous."""
        def desc(ids):
            ids = np.sort(np.asarray(ids))
            if len(ids) == 0:
                return 0
            if ids[-1] - ids[0] + 1 == len(ids):
                return [int(ids[0]), int(ids[-1])]
            return int(len(ids))
        out = {k: desc(getattr(self, k)) for k in ("face", "skin", "mouth_socket",
                                                   "eye_sockets", "gums", "teeth",
                                                   "eyelashes", "hidden", "other")}
        out["eyeballs"] = [desc(b) for b in self.eyeballs]
        return out


def _components(faces: np.ndarray, V: int, keep: np.ndarray | None = None) -> np.ndarray:
    """``(V,)`` connected-component label of each vertex over the triangles (only those whose
    three vertices are in ``keep``; -1 for vertices outside ``keep``)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    f = faces if keep is None else faces[keep[faces].all(1)]
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(V, V))
    lab = connected_components(A, directed=False)[1]
    if keep is not None:
        lab = np.where(keep, lab, -1)
    return lab


def _groups(lab: np.ndarray) -> list[np.ndarray]:
    """The vertex ids of each label >= 0, ordered by their first vertex."""
    order = np.argsort(lab, kind="stable")
    s = lab[order]
    cuts = np.flatnonzero(np.diff(s)) + 1
    out = [g for g in np.split(order, cuts) if lab[g[0]] >= 0]
    return sorted(out, key=lambda g: int(g.min()))


def face_vertices(head_neutral: np.ndarray, rig_neutral: np.ndarray) -> np.ndarray:
    """``(V_rig,)`` the head's vertex at each of the rig's vertices (the head's first vertices
    where they are the rig's; else the nearest, within 1e-4 of the face's size).

    Raises:
        ValueError: a rig vertex the head does not hold.
    """
    n, V = len(head_neutral), len(rig_neutral)
    if n >= V and np.array_equal(head_neutral[:V], rig_neutral):
        return np.arange(V)
    from scipy.spatial import cKDTree

    size = float(np.ptp(rig_neutral, axis=0).max())
    dist, idx = cKDTree(head_neutral).query(rig_neutral)
    if float(dist.max()) > 1e-4 * size:
        raise ValueError(f"the head does not hold the rig's vertices (a rig vertex is "
                         f"{float(dist.max()):.3g} from the nearest head vertex)")
    return idx.astype(np.int64)


def head_parts(neutral: np.ndarray, faces: np.ndarray, face: np.ndarray,
               ibug68: np.ndarray) -> HeadParts:
    """The parts of a head (module docstring) from its geometry.

    Args:
        neutral: ``(V, 3)`` the head's neutral; faces: ``(F, 3)`` its triangles.
        face: ``(V_rig,)`` the head's vertices that are the tracked rig's (:func:`face_vertices`).
        ibug68: ``(68,)`` the head's vertices of the 68 iBUG points (on the face).
    """
    V = len(neutral)
    n = np.asarray(neutral, np.float64)
    faces = np.asarray(faces, np.int64)
    p = n[ibug68]
    iod = float(np.linalg.norm(p[45] - p[36]))
    eyes = [p[36:42].mean(0), p[42:48].mean(0)]  # the subject's right, left
    mouth = p[60:68].mean(0)
    parts = HeadParts(face=np.asarray(face, np.int64))
    is_face = np.zeros(V, bool)
    is_face[parts.face] = True
    whole = _components(faces, V)
    attached = np.isin(whole, np.unique(whole[is_face]))
    skin, mouth_socket, sockets = [], [], []
    # the mesh joined to the face, without it: the outer skin and the sockets
    for g in _groups(_components(faces, V, attached & ~is_face)):
        c = n[g].mean(0)
        if np.linalg.norm(c - mouth) < 0.5 * iod:
            mouth_socket.append(g)
        elif min(np.linalg.norm(c - e) for e in eyes) < 0.5 * iod:
            sockets.append(g)
        else:
            skin.append(g)
    # the loose pieces
    eye_pieces: list = [[], []]
    mouth_pieces, other = [], []
    for g in _groups(np.where(attached, -1, whole)):
        c = n[g].mean(0)
        d_eye = [float(np.linalg.norm(c - e)) for e in eyes]
        if min(d_eye) < 0.5 * iod:
            eye_pieces[int(np.argmin(d_eye))].append(g)
        elif np.linalg.norm(c - mouth) < 0.8 * iod:
            mouth_pieces.append(g)
        else:
            other.append(g)
    balls, lashes, hidden = [], [], []
    for pieces in eye_pieces:
        def round_(g):
            ext = np.ptp(n[g], axis=0)
            return ext.min() >= 0.8 * ext.max()
        ball = [g for g in pieces if round_(g)]
        if not ball:
            lashes += pieces
            continue
        ball_ids = np.sort(np.concatenate(ball))
        balls.append(ball_ids)
        centre = (n[ball_ids].min(0) + n[ball_ids].max(0)) / 2
        radius = float(np.linalg.norm(n[ball_ids] - centre, axis=1).max())
        for g in pieces:
            if any(g is b for b in ball):
                continue
            reach = float(np.linalg.norm(n[g] - centre, axis=1).max()) / radius
            (lashes if reach > 1.2 else hidden).append(g)
    if mouth_pieces:
        biggest = int(np.argmax([len(g) for g in mouth_pieces]))
        parts.gums = np.sort(mouth_pieces[biggest])
        parts.teeth = np.sort(np.concatenate([g for i, g in enumerate(mouth_pieces)
                                              if i != biggest] or [np.zeros(0, np.int64)]))

    def cat(gs):
        return np.sort(np.concatenate(gs)) if gs else np.zeros(0, np.int64)

    parts.skin, parts.mouth_socket, parts.eye_sockets = cat(skin), cat(mouth_socket), cat(sockets)
    parts.eyeballs = sorted(balls, key=lambda b: int(b.min()))
    parts.eyelashes, parts.hidden, parts.other = cat(lashes), cat(hidden), cat(other)
    return parts


# --------------------------------------------------------------------------------------------
# the shapes a take schedules, on any ARKit-style spelling
# --------------------------------------------------------------------------------------------
#: the co-activation takes' extra events (shape -> relative weight): what real faces do
#: around the eyes and mouth besides the benchmark's shapes (cheeks raised in a smile, eyes
#: squinting, a crying mouth, a sneer, dimples)
COACTIVATIONS = {
    "cheekRaise": {"cheekSquint_L": 1.0, "cheekSquint_R": 1.0},
    "squint": {"eyeSquint_L": 1.0, "eyeSquint_R": 1.0, "cheekSquint_L": 0.7,
               "cheekSquint_R": 0.7},
    "cryMouth": {"mouthFrown_L": 1.0, "mouthFrown_R": 1.0, "mouthPress_L": 0.7,
                 "mouthPress_R": 0.7, "mouthShrugLower": 0.5},
    "sneer": {"noseSneer_L": 1.0, "noseSneer_R": 1.0, "cheekSquint_L": 0.5,
              "cheekSquint_R": 0.5},
    "dimple": {"mouthDimple_L": 1.0, "mouthDimple_R": 1.0, "mouthStretch_L": 0.5,
               "mouthStretch_R": 0.5},
}
#: the shapes the schedules move, in the ICT kit's spelling
SCHEDULED = tuple(sorted({s for ev in KT.EVENTS.values() for s in ev}
                         | {s for ev in COACTIVATIONS.values() for s in ev}))


class ShapeMap:
    """The rig's shapes against :data:`SCHEDULED` by ARKit meaning (``eyeBlink_L``,
    ``eyeBlinkLeft``, ``EyeBlinkLeft``, ... are one shape; a rig with one ``browInnerUp`` or
    ``cheekPuff`` where the kit has a left and a right takes their mean)."""

    def __init__(self, names) -> None:
        from torchface.names import arkit_key

        self.names = list(names)
        keys = {arkit_key(s): i for i, s in enumerate(SCHEDULED)}
        self.columns: list = []  # (rig column, [scheduled indices])
        for j, name in enumerate(self.names):
            k = arkit_key(name)
            if k is None:
                continue
            hit = [keys[k]] if k in keys else [i for (b, _), i in keys.items()
                                               if k[1] is None and b == k[0]]
            if hit:
                self.columns.append((j, sorted(hit)))
        have = {i for _, hit in self.columns for i in hit}
        #: the scheduled shapes the rig has no shape for
        self.missing = [s for i, s in enumerate(SCHEDULED) if i not in have]

    def __call__(self, W: np.ndarray) -> np.ndarray:
        """``(T, len(SCHEDULED))`` weights -> ``(T, N)`` the rig's."""
        out = np.zeros((W.shape[0], len(self.names)))
        for j, hit in self.columns:
            out[:, j] = W[:, hit[0]] if len(hit) == 1 else W[:, hit].mean(1)
        return out


def training_schedule(seed: int, shapes: ShapeMap, coactivations: bool = False,
                      frames: int = FRAMES):
    """``(W (T, N), R (T, 3, 3))`` of training take ``seed``: the benchmark's random schedule
    and head motion; with ``coactivations``, events of :data:`COACTIVATIONS` on top (a
    timeline of their own, overlapping the others at random)."""
    names = list(SCHEDULED)
    rng = np.random.default_rng(seed)
    W = KT.schedule(names, frames, rng, rest=REST)[0]
    R = KT.euler_to_matrix(KT.head_motion(frames, rng, **LOOK["head_motion_degrees"]))
    if coactivations:
        rng = np.random.default_rng(seed + 777)
        idx = {n: i for i, n in enumerate(names)}
        t, kinds = REST + int(rng.integers(0, 10)), list(COACTIVATIONS)
        while t < frames - 12:
            ev = kinds[int(rng.integers(len(kinds)))]
            length, amp = int(rng.integers(20, 40)), float(rng.uniform(0.5, 1.0))
            for shape, rel in COACTIVATIONS[ev].items():
                W[:, idx[shape]] += KT._bump(frames, t, length, amp * rel)
            t += length + int(rng.integers(3, 15))
        W = np.clip(W, 0, 1)
    return shapes(W), R


# --------------------------------------------------------------------------------------------
# the head, with a random look and identity per take
# --------------------------------------------------------------------------------------------
def _ibug68(rig) -> np.ndarray:
    """The rig's iBUG-68 vertex ids (its own, or placed on its render)."""
    lm = rig.landmarks.get("ibug68")
    if lm is None:
        from torchface.video.landmarks.schemes import ibug68_from_render

        lm = ibug68_from_render(rig)
        if lm is None:
            raise ValueError("the rig has no iBUG-68 landmarks and none could be placed on "
                             "its render")
    return np.asarray(torch.as_tensor(lm).cpu(), np.int64)


def describe_head(rig, head) -> dict:
    """:meth:`HeadParts.summary` of ``head`` (a rig holding ``rig``'s vertices; or ``rig``)."""
    n = head.neutral.detach().cpu().double().numpy()
    face = face_vertices(n, rig.neutral.detach().cpu().double().numpy())
    faces = head.faces.detach().cpu().numpy().astype(np.int64)
    return head_parts(n, faces, face, face[_ibug68(rig)]).summary()


class RandomHead:
    """A rig's head with a random look and identity per take (module docstring).

    Args:
        rig: the rig tracked (a :class:`~torchface.core.rig.BlendshapeRig`, ARKit-style names).
        head: the rig rendered: the same shapes on a mesh that holds the rig's vertices (the
            ICT FaceKit's whole head), or ``None``: the rig itself.
        identity_modes: ``(C, V_rig, 3)`` identity modes (``None``: the rig's own, or none).
    """

    def __init__(self, rig, head=None, identity_modes=None) -> None:
        head = rig if head is None else head
        if list(head.names) != list(rig.names):
            raise ValueError("the head's shapes are not the rig's (the same names in the same "
                             "order)")
        if head.faces.numel() == 0:
            raise ValueError("the head has no triangles: it cannot be rendered")
        self.rig = head
        n = head.neutral.detach().cpu().double().numpy()
        V = n.shape[0]
        faces = head.faces.detach().cpu().numpy().astype(np.int64)
        face = face_vertices(n, rig.neutral.detach().cpu().double().numpy())
        self.lm = face[_ibug68(rig)]
        self._check_frame(n[self.lm])
        self.parts = head_parts(n, faces, face, self.lm)
        drop = np.zeros(V, bool)
        drop[self.parts.hidden] = True  # see-through helper meshes
        self.faces = torch.as_tensor(faces[~drop[faces].any(1)])
        self.n, self.V = n, V
        self.face = self.parts.face
        p = n[self.lm]
        #: lengths of LOOK are scaled by this (1 on the ICT head)
        self.unit = float(np.linalg.norm(p[45] - p[36])) / REFERENCE_IOD
        self.lip_dist = self._dist(n[self.lm[48:68]])
        if identity_modes is None:
            identity_modes = getattr(rig, "identity_modes", None)
        if identity_modes is None:
            self.modes = np.zeros((0, len(face), 3))
        else:
            self.modes = np.asarray(torch.as_tensor(identity_modes).cpu(), np.float64)
            if self.modes.shape[1:] != (len(face), 3):
                raise ValueError(f"identity modes {self.modes.shape} do not fit the rig's "
                                 f"{len(face)} vertices")
        # the head's other vertices follow the nearest face vertex
        is_face = np.zeros(V, bool)
        is_face[face] = True
        rest = np.flatnonzero(~is_face)
        nn = np.empty(len(rest), np.int64)
        nf = n[face]
        for a in range(0, len(rest), 2000):
            nn[a:a + 2000] = face[((n[rest[a:a + 2000], None] - nf[None]) ** 2).sum(-1).argmin(1)]
        self.rest, self.nearest = rest, nn
        self.balls = self.parts.eyeballs

    @staticmethod
    def _check_frame(p: np.ndarray) -> None:
        """The renders put the face looking down +z with +y up (the glTF convention)."""
        x = p[45] - p[36]
        up = p[36:48].mean(0) - p[48:68].mean(0)
        x, up = x / np.linalg.norm(x), up / np.linalg.norm(up)
        fwd = np.cross(x, up)
        if fwd[2] < 0.8 or up[1] < 0.8:
            raise ValueError(f"the rig's face must look along +z with +y up to be rendered "
                             f"(its forward {np.round(fwd, 2).tolist()}, up "
                             f"{np.round(up, 2).tolist()}); turn it first")

    def _dist(self, points):
        return np.linalg.norm(self.n[self.face][:, None] - points[None], axis=-1).min(1)

    def colours(self, rng) -> torch.Tensor:
        n, V, face, P, u, L = self.n, self.V, self.face, self.parts, self.unit, LOOK
        skin = _hsv(*(rng.uniform(*r) for r in L["skin_hsv"]))
        col = np.tile(skin, (V, 1))
        col *= 1 + 0.04 * rng.standard_normal((V, 1))
        lip = skin * np.array([rng.uniform(0.7, 0.95), rng.uniform(0.4, 0.7),
                               rng.uniform(0.45, 0.7)])
        col[face[self.lip_dist < rng.uniform(*L["lip_radius"]) * u]] = lip
        off, rad = rng.uniform(*L["brow_offset"]) * u, rng.uniform(*L["brow_radius"]) * u
        brow = n[self.lm[17:27]] + np.array([0, off, 0])
        pts = np.concatenate([brow[i] + np.linspace(0, 1, 6)[:, None] * (brow[i + 1] - brow[i])
                              for i in (0, 1, 2, 3, 5, 6, 7, 8)])
        bcol = skin * rng.uniform(*L["brow_darkness"]) * np.array([1.0, rng.uniform(0.8, 1.0),
                                                                   rng.uniform(0.7, 1.0)])
        col[face[self._dist(pts) < rad]] = bcol
        col[P.mouth_socket] = skin * rng.uniform(0.2, 0.4) * np.array([1, 0.4, 0.4])
        col[P.eye_sockets] = skin * rng.uniform(0.1, 0.3)
        col[P.gums] = np.array([0.5, 0.15, 0.15]) * rng.uniform(0.7, 1.2)
        col[P.teeth] = np.array([0.88, 0.85, 0.78]) * rng.uniform(0.8, 1.05)
        iris = _hsv(*(rng.uniform(*r) for r in L["iris_hsv"]))
        for ball in self.balls:
            u3 = n[ball] - (n[ball].min(0) + n[ball].max(0)) / 2
            cos = u3[:, 2] / np.linalg.norm(u3, axis=1).clip(1e-9)
            col[ball] = np.array([0.88, 0.85, 0.82]) * rng.uniform(0.75, 1.0)
            col[ball[cos > np.cos(np.radians(rng.uniform(*L["iris_degrees"])))]] = iris
            col[ball[cos > np.cos(np.radians(12))]] = 0.03
        col[P.eyelashes] = bcol * 0.5
        return torch.as_tensor(np.clip(col, 0, 1), dtype=torch.float32)

    def identity(self, rng) -> torch.Tensor:
        c = rng.standard_normal(len(self.modes))
        disp = np.zeros((self.V, 3))
        disp[self.face] = np.einsum("k,kvc->vc", c, self.modes)
        disp[self.rest] = disp[self.nearest]
        nf = self.n[self.face]
        for ball in self.balls:  # eyeballs move rigidly with their sockets
            ring = self.face[np.argsort(((nf - self.n[ball].mean(0)) ** 2).sum(1))[:60]]
            disp[ball] = disp[ring].mean(0)
        return torch.as_tensor(disp, dtype=torch.float32)

    def render(self, path, W, Rm, rng, size=None) -> None:
        import cv2

        from torchface.geometry.camera import PinholeCamera
        from torchface.render.raster import render_mesh

        L = LOOK
        size = tuple(L["image_size"]) if size is None else tuple(size)
        col = self.colours(rng)
        ident = self.identity(rng)
        focal = float(rng.uniform(*L["focal_px"]))
        if size[0] != L["image_size"][0]:  # the same field of view at another size
            focal *= size[0] / L["image_size"][0]
        frac = float(rng.uniform(*L["face_width_fraction"]))
        w_img, h_img = size
        light = (rng.uniform(*L["light_x"]), rng.uniform(*L["light_y"]), 1.0)
        amb = float(rng.uniform(*L["ambient"]))
        spec = float(rng.uniform(*L["specular"]))
        bg0, bg1 = rng.uniform(*L["background"], 3), rng.uniform(*L["background"], 3)
        yy = np.linspace(0, 1, h_img)[:, None, None]
        background = torch.as_tensor(bg0 * (1 - yy) + bg1 * yy * np.ones((1, w_img, 1)),
                                     dtype=torch.float32)
        neutral = self.rig.neutral + ident
        fidx = (slice(0, len(self.face)) if np.array_equal(self.face, np.arange(len(self.face)))
                else torch.as_tensor(self.face))
        centre = neutral[fidx].mean(0)
        width = float(neutral[fidx, 0].max() - neutral[fidx, 0].min())
        dist = focal * width / (frac * w_img)
        c = L["off_centre_fraction"]
        off = rng.uniform(-c, c, 2) * np.array([w_img, h_img]) / focal * dist
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, size)
        if not writer.isOpened():
            raise RuntimeError(f"cannot write {path}")
        Wt, Rt = torch.as_tensor(W, dtype=torch.float32), torch.as_tensor(Rm, dtype=torch.float32)
        for k in range(W.shape[0]):
            verts = neutral + torch.einsum("n,nvc->vc", Wt[k], self.rig.deltas)
            t = -Rt[k] @ centre + torch.tensor([float(off[0]), float(off[1]), -dist])
            cam = PinholeCamera(focal=focal, rotation=Rt[k], translation=t)
            img = render_mesh(verts, self.faces, image_size=size, camera=cam, color=col,
                              background=background, light_dir=light, ambient=amb,
                              diffuse=1.0 - amb, specular=spec)
            writer.write(np.ascontiguousarray(img.numpy()[..., ::-1]))
        writer.release()


# --------------------------------------------------------------------------------------------
# a take: rendered, detected, tracked
# --------------------------------------------------------------------------------------------
def check_workdir(workdir: Path, what: dict) -> None:
    """Keep ``what`` (the head, identity and take settings) in ``workdir/takes.json``; refuse
    a workdir whose takes were made otherwise (its renders would be reused).

    Raises:
        SystemExit: the workdir holds takes of other settings.
    """
    f = workdir / "takes.json"
    if f.is_file():
        had = json.loads(f.read_text())
        if had != what:
            diff = sorted(k for k in set(had) | set(what) if had.get(k) != what.get(k))
            raise SystemExit(f"{workdir} holds takes made with other settings ({', '.join(diff)}"
                             f"); use another --workdir")
    else:
        f.write_text(json.dumps(what, indent=1, sort_keys=True) + "\n")


def take(seed: int, workdir: Path, shapes: ShapeMap, make_head, scheme: str,
         coactivations: bool = False, frames: int = FRAMES, size=None):
    """``(true weights (T, N), landmark file)`` of training take ``seed`` (rendered and
    detected where missing; ``make_head()`` gives the :class:`RandomHead`)."""
    from torchface.video import FaceTracker, detect_landmarks, write_landmarks
    from torchface.video.landmarks.schemes import SCHEME_MODEL

    W, Rm = training_schedule(seed, shapes, coactivations, frames)
    video = workdir / f"rand{seed}.mp4"
    tag = "auto" if scheme == "mediapipe478" else scheme
    lm = workdir / f"rand{seed}_{tag}.landmarks.npz"
    if not lm.exists():
        if not video.exists():
            make_head().render(video, W, Rm, np.random.default_rng(seed + 10000), size)
        tracker = FaceTracker(model=SCHEME_MODEL[scheme])
        write_landmarks(lm, detect_landmarks(str(video), tracker=tracker))
    return W, lm


def take_features(lm_file, rig, ref3=None):
    """Track a training take with the read-out off; ``(features (T, F), usable (T,) bool,
    ref3, result)`` (``ref3``: the alignment's reference, from this take when not given)."""
    from torchface.video import read_landmarks
    from torchface.video.fitting.readout import neutral_reference, readout_features
    from torchface.video.landmarks.schemes import FACE_POINTS
    from torchface.video.tracking.tracker import track

    # per frame, before any smoothing, with the fit's own pose (before the fused rotation):
    # what the tracker gives the read-out
    res = track(read_landmarks(lm_file), rig, readout="off", smooth=0.0, rotation="fit")
    frames = torch.as_tensor(res.info.neutral_frames).long()
    lm = res.landmarks.double()
    if ref3 is None:
        ref3 = lm[frames, :FACE_POINTS, :3].mean(0)
    ref = neutral_reference(res.info.solver, lm[frames], ref3)
    X = readout_features(lm.nan_to_num(), res.fitted.double(), res.weights.double(), ref,
                         res.point_ids, ref3)
    ok = res.face_found & torch.isfinite(lm).all(-1).all(-1)
    return X, ok, ref3, res
