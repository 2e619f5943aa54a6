"""Blendshape rigs from glTF 2.0 (``.glb`` / ``.gltf``): a mesh's morph targets.

Avatars come as glTF (Ready Player Me, VRM, Blender and Maya exports); their expression
shapes are the morph targets of one mesh. What :func:`read_gltf_rig` reads:

* the mesh that carries the morph targets: by name (``mesh=``), or the one with the most
  targets (then the most vertices); all its triangle primitives are joined (their vertices
  concatenated), every primitive must have the same targets;
* ``POSITION`` of the base mesh and of each target (the targets' are displacements, as glTF
  defines them), through sparse accessors and byte strides, with ``KHR_mesh_quantization``'s
  integer attributes dequantised (``normalized`` ints divided by 127 / 255 / 32767 / 65535,
  other ints taken as they are);
* the target names from ``mesh.extras.targetNames`` (Blender, three.js, Babylon), else the
  first primitive's ``extras.targetNames``, else ``target0, target1, ...``;
* the node transform of the first node that instances the mesh (its parents' transforms
  included), applied to the neutral and to the displacements (rotation and scale), so a
  quantised mesh, whose node scale undoes the quantisation, comes out at its true size;
* units: glTF's metre (``rig.units == "m"``), unless ``units=`` says otherwise.

Every size a file declares (buffers, views, accessors) is checked against the data it really
has before anything is read, and a rig larger than the cap
(:func:`~torchface.io.rig_checks.rig_byte_cap`: :data:`torchface.io.rigs.MAX_RIG_BYTES`,
1 GiB, ``$TORCHFACE_MAX_RIG_MB`` or ``load_rig(max_mb=...)``) is refused before any buffer
is decoded: the file's size, the buffers' ``byteLength`` and the chosen mesh's accessor counts
(its morph targets times its vertices), so a damaged or hostile file fails with one
``ValueError`` that names the file, the item and what was expected. The shapes are filled
target by target into one array (float32 for :func:`~torchface.io.rigs.load_rig`, unless
float64 is asked for).
"""

from __future__ import annotations

import base64
import math
import warnings
from pathlib import Path

import numpy as np

from torchface.io.gltf_write import write_morph_gltf
from torchface.io.rig_checks import ShapeStack, rig_byte_cap, too_large

# write_morph_gltf lives in torchface.io.gltf_write; named here too, where it always was
__all__ = ["read_gltf_rig", "gltf_meshes", "write_morph_gltf"]

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16,
              5125: np.uint32, 5126: np.float32}
_NORM = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


class _Reader:
    def __init__(self, path: Path, max_bytes: int):
        import pygltflib

        self.path = path
        self.max_bytes = max_bytes
        try:
            if path.suffix.lower() == ".glb":
                self.g = pygltflib.GLTF2().load_binary(str(path))
            else:
                self.g = pygltflib.GLTF2().load_json(str(path))
        except Exception as exc:  # json, struct, unicode errors of a broken file
            raise ValueError(f"{path}: cannot read as glTF ({type(exc).__name__}: {exc})") \
                from None
        if self.g is None:
            raise ValueError(f"{path}: cannot read as glTF (not a glTF 2.0 file)")
        self._buffers: dict[int, bytes] = {}

    def check_buffers(self) -> None:
        """The buffers' declared ``byteLength`` together against the cap (before any is
        decoded)."""
        total = 0
        for b in self.g.buffers or []:
            n = b.byteLength
            if isinstance(n, int) and not isinstance(n, bool) and n > 0:
                total += n
        if total > self.max_bytes:
            raise too_large(self.path, "its buffers declare", total, self.max_bytes)

    def fail(self, what: str):
        raise ValueError(f"{self.path}: {what}")

    def buffer(self, i: int) -> bytes:
        if i in self._buffers:
            return self._buffers[i]
        bufs = self.g.buffers or []
        if not 0 <= i < len(bufs):
            self.fail(f"buffer {i} does not exist ({len(bufs)} buffers)")
        b = bufs[i]
        declared = int(b.byteLength or 0)
        if declared > self.max_bytes:
            self.fail(f"buffer {i} declares {declared} bytes, more than the "
                      f"{self.max_bytes} a rig is read up to")
        uri = b.uri
        if uri is None:
            data = self.g.binary_blob() if i == 0 else None
            if data is None:
                self.fail(f"buffer {i} has no uri and the file no binary chunk")
        elif uri.startswith("data:"):
            try:
                data = base64.b64decode(uri.split(",", 1)[1], validate=False)
            except (ValueError, IndexError):
                self.fail(f"buffer {i}: malformed data uri")
        else:
            from urllib.parse import unquote

            f = (self.path.parent / unquote(uri)).resolve()
            if not f.is_file():
                raise FileNotFoundError(f"{self.path}: buffer {i}'s file {uri!r} is missing")
            if f.stat().st_size > self.max_bytes:
                self.fail(f"buffer {i}'s file {uri!r} is larger than {self.max_bytes} bytes")
            data = f.read_bytes()
        if len(data) < declared:
            self.fail(f"buffer {i} declares {declared} bytes but holds {len(data)}")
        self._buffers[i] = data
        return data

    def _view(self, i, need: int, offset: int, elem: int):
        views = self.g.bufferViews or []
        if not isinstance(i, int) or not 0 <= i < len(views):
            self.fail(f"bufferView {i} does not exist ({len(views)} bufferViews)")
        v = views[i]
        data = self.buffer(int(v.buffer or 0))
        start, length = int(v.byteOffset or 0), int(v.byteLength or 0)
        if start < 0 or length < 0 or start + length > len(data):
            self.fail(f"bufferView {i} (bytes {start}..{start + length}) lies outside its "
                      f"buffer ({len(data)} bytes)")
        stride = int(v.byteStride or 0) or elem
        if stride < elem:
            self.fail(f"bufferView {i}: byteStride {stride} is smaller than an element "
                      f"({elem} bytes)")
        return data, start, length, stride

    def accessor(self, i, *, what: str, expect: int | None = None) -> np.ndarray:
        """``(count, width)`` float64 (dequantised) or integer array of accessor ``i``
        (``expect``: the count it must have, checked before anything is allocated)."""
        accs = self.g.accessors or []
        if not isinstance(i, int) or not 0 <= i < len(accs):
            self.fail(f"{what}: accessor {i} does not exist ({len(accs)} accessors)")
        a = accs[i]
        ct = a.componentType
        if ct not in _COMPONENT:
            self.fail(f"{what}: accessor {i} has componentType {ct} (expected one of "
                      f"{sorted(_COMPONENT)})")
        width = _WIDTH.get(a.type)
        if width is None:
            self.fail(f"{what}: accessor {i} has type {a.type!r}")
        dt = np.dtype(_COMPONENT[ct]).newbyteorder("<")
        if not isinstance(a.count, (int, type(None))) or isinstance(a.count, bool):
            self.fail(f"{what}: accessor {i} has count {a.count!r} (expected a whole number)")
        count = int(a.count or 0)
        if count < 0 or count * width * 8 > self.max_bytes:
            self.fail(f"{what}: accessor {i} declares {count} elements, more than a rig is "
                      f"read up to")
        if expect is not None and count != expect:
            self.fail(f"{what}: accessor {i} has {count} elements, expected {expect}")
        elem = dt.itemsize * width
        if a.bufferView is None and count * width * 8 > (64 << 20) and expect is None:
            self.fail(f"{what}: accessor {i} declares {count} elements with no data")
        if a.bufferView is None:
            out = np.zeros((count, width), dt)
        else:
            data, start, length, stride = self._view(a.bufferView, count, 0, elem)
            off = int(a.byteOffset or 0)
            end = off + (count - 1) * stride + elem if count else off
            if off < 0 or end > length:
                self.fail(f"{what}: accessor {i} needs bytes {off}..{end} of bufferView "
                          f"{a.bufferView}, which has {length}")
            if count == 0:
                out = np.zeros((0, width), dt)
            else:
                out = np.ndarray((count, width), dtype=dt, buffer=data, offset=start + off,
                                 strides=(stride, dt.itemsize)).copy()
        if a.sparse is not None and a.sparse.count:
            out = out.copy()
            sp = a.sparse
            n = int(sp.count)
            if n < 0 or n > count:
                self.fail(f"{what}: accessor {i}'s sparse count {n} exceeds its count {count}")
            ict = sp.indices.componentType
            if ict not in (5121, 5123, 5125):
                self.fail(f"{what}: accessor {i}'s sparse indices have componentType {ict}")
            idt = np.dtype(_COMPONENT[ict]).newbyteorder("<")
            idata, istart, ilen, _ = self._view(sp.indices.bufferView, n, 0, idt.itemsize)
            ioff = int(sp.indices.byteOffset or 0)
            if ioff < 0 or ioff + n * idt.itemsize > ilen:
                self.fail(f"{what}: accessor {i}'s sparse indices lie outside their view")
            idx = np.frombuffer(idata, idt, n, istart + ioff).astype(np.int64)
            vdata, vstart, vlen, _ = self._view(sp.values.bufferView, n, 0, elem)
            voff = int(sp.values.byteOffset or 0)
            if voff < 0 or voff + n * elem > vlen:
                self.fail(f"{what}: accessor {i}'s sparse values lie outside their view")
            vals = np.frombuffer(vdata, dt, n * width, vstart + voff).reshape(n, width)
            if n and (idx.min() < 0 or idx.max() >= count):
                self.fail(f"{what}: accessor {i}'s sparse indices point outside 0..{count - 1}")
            out[idx] = vals
        if ct == 5126:
            return out.astype(np.float64)
        if a.normalized:
            return np.maximum(out.astype(np.float64) / _NORM[ct], -1.0)
        return out.astype(np.float64) if what != "indices" else out.astype(np.int64)


def _node_matrix(node) -> np.ndarray:
    if node.matrix is not None and len(node.matrix) == 16:
        return np.asarray(node.matrix, np.float64).reshape(4, 4).T  # column-major
    M = np.eye(4)
    t = node.translation or [0.0, 0.0, 0.0]
    r = node.rotation or [0.0, 0.0, 0.0, 1.0]
    s = node.scale or [1.0, 1.0, 1.0]
    x, y, z, w = (float(c) for c in r)
    n = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    R = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    M[:3, :3] = R * np.asarray(s, np.float64)[None, :]
    M[:3, 3] = np.asarray(t, np.float64)
    return M


def _world_matrix(g, mesh_index: int) -> np.ndarray:
    nodes = g.nodes or []
    parent = {}
    for i, n in enumerate(nodes):
        for c in n.children or []:
            if isinstance(c, int):
                parent.setdefault(c, i)
    for i, n in enumerate(nodes):
        if n.mesh == mesh_index:
            M, k, seen = np.eye(4), i, set()
            while k is not None and k not in seen:
                seen.add(k)
                M = _node_matrix(nodes[k]) @ M
                k = parent.get(k)
            return M
    return np.eye(4)


def _target_names(mesh, n_targets: int) -> list[str]:
    for extras in (mesh.extras, *(p.extras for p in mesh.primitives or [])):
        if isinstance(extras, dict) and isinstance(extras.get("targetNames"), list):
            names = [str(x) for x in extras["targetNames"]]
            if len(names) == n_targets:
                return names
    return [f"target{i}" for i in range(n_targets)]


def gltf_meshes(path) -> list[tuple[str, int, int]]:
    """``(name, morph target count, vertex count)`` of each mesh in a glTF file."""
    r = _Reader(Path(path), 1 << 40)
    out = []
    for i, m in enumerate(r.g.meshes or []):
        prims = m.primitives or []
        n_t = len(prims[0].targets or []) if prims else 0
        out.append((m.name or f"mesh{i}", n_t, _mesh_vertices(r, m)))
    return out


def read_gltf_rig(path, *, mesh: str | None = None, max_bytes: int | None = None,
                  dtype=np.float64):
    """The arrays of a glTF rig (see the module's description for what is read).

    Args:
        path: a ``.glb`` or ``.gltf`` file (external buffers beside it).
        mesh: the name of the mesh to read (default: the one with the most morph targets).
        max_bytes: refuse files, buffers and meshes declaring more (default
            :func:`~torchface.io.rig_checks.rig_byte_cap`: ``$TORCHFACE_MAX_RIG_MB`` or
            :data:`torchface.io.rigs.MAX_RIG_BYTES`).
        dtype: of ``neutral`` and ``deltas`` (each target is transformed in float64, then
            stored; a value float32 cannot hold makes them float64).

    Returns:
        dict with ``neutral (V, 3)``, ``deltas (N, V, 3)`` in ``dtype`` (metres, node transform
        applied), ``faces (F, 3)`` int64, ``names`` and ``mesh`` (the mesh's name).

    Raises:
        FileNotFoundError: the file or an external buffer is missing.
        ValueError: not glTF; no mesh with morph targets; ``mesh`` not found (the message lists
            the meshes); primitives with different targets; bad accessors, out-of-range indices
            or sizes; NaN/Inf.
    """
    from torchface.io.rigs import MAX_RIG_BYTES

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such glTF file")
    cap = rig_byte_cap(max_bytes, MAX_RIG_BYTES)
    # the whole file is read to parse it: a .glb is its buffers plus JSON, a .gltf's buffers
    # may be base64 in it (4/3 of their size); 16 MB spare for the JSON
    size = p.stat().st_size
    allowed = (cap if p.suffix.lower() == ".glb" else cap * 4 // 3) + (16 << 20)
    if size > allowed:
        raise too_large(p, "the file is", size, cap)
    r = _Reader(p, cap)
    try:
        r.check_buffers()
        return _read(r, p, mesh, np.dtype(dtype))
    except (TypeError, AttributeError, KeyError, IndexError, OverflowError) as exc:
        # fields of the wrong JSON type (a string count, a list where a number goes)
        raise ValueError(f"{p}: malformed glTF ({type(exc).__name__}: {exc})") from None


def _read(r: _Reader, p: Path, mesh: str | None, dtype: np.dtype) -> dict:
    """The arrays of the chosen mesh of ``r`` (what :func:`read_gltf_rig` returns)."""
    meshes = r.g.meshes or []
    listing = _mesh_listing(meshes)
    if mesh is not None:
        mi = _named_mesh(r, listing, mesh)
    else:
        mi = _busiest_mesh(r, p, listing)
    m = meshes[mi]
    mname = listing[mi][1]
    n_t = listing[mi][2]
    prims = m.primitives or []
    if not prims:
        r.fail(f"mesh {mname!r} has no primitives")
    counts = _position_counts(r, prims, mname)
    n_v = sum(counts)
    _check_rig_size(r, p, mname, n_t, n_v, dtype)
    M = _world_matrix(r.g, mi)
    if not np.isfinite(M).all():
        r.fail(f"the node transform of mesh {mname!r} has NaN or Inf")
    A, t = M[:3, :3], M[:3, 3]
    stack = ShapeStack(n_t, n_v, dtype)
    verts, tris = [], []
    base = 0
    for k, pr in enumerate(prims):
        where = f"mesh {mname!r} primitive {k}"
        v = _primitive_positions(r, pr, where, n_t, counts[k])
        f = _primitive_triangles(r, pr, where, len(v))
        _put_targets(r, pr, where, v, A, mname, stack, slice(base, base + len(v)))
        verts.append(v)
        tris.append(f + base)
        base += len(v)
    neutral = np.concatenate(verts) @ A.T + t
    faces = np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)
    if not np.isfinite(neutral).all():
        r.fail(f"mesh {mname!r} has NaN or Inf positions")
    neutral = stack.cast(neutral)
    return {"neutral": neutral, "deltas": stack.array, "faces": faces,
            "names": _target_names(m, n_t), "mesh": mname}


def _mesh_listing(meshes) -> list[tuple[int, str, int]]:
    """``(index, name, morph target count)`` of each mesh (the first primitive's targets)."""
    listing = []
    for i, m in enumerate(meshes):
        prims = m.primitives or []
        n_t = len(prims[0].targets or []) if prims else 0
        listing.append((i, m.name or f"mesh{i}", n_t))
    return listing


def _mesh_vertices(r: _Reader, m) -> int:
    """The vertex count a mesh's primitives' ``POSITION`` accessors declare together."""
    tot = 0
    for pr in m.primitives or []:
        pos = getattr(pr.attributes, "POSITION", None)
        if isinstance(pos, int) and 0 <= pos < len(r.g.accessors or []):
            tot += int(r.g.accessors[pos].count or 0)
    return tot


def _named_mesh(r: _Reader, listing, mesh: str) -> int:
    """The index of the mesh named ``mesh``, which must have morph targets."""
    hits = [i for i, name, _ in listing if name == mesh]
    if not hits:
        r.fail(f"no mesh named {mesh!r} (meshes: "
               f"{', '.join(f'{n} ({t} targets)' for _, n, t in listing) or 'none'})")
    mi = hits[0]
    if listing[mi][2] == 0:
        r.fail(f"mesh {mesh!r} has no morph targets (a rig needs them)")
    return mi


def _busiest_mesh(r: _Reader, p: Path, listing) -> int:
    """The index of the mesh with the most morph targets (then vertices), warning of ties."""
    meshes = r.g.meshes or []
    with_targets = [x for x in listing if x[2] > 0]
    if not with_targets:
        r.fail(f"no mesh has morph targets ({len(listing)} meshes: "
               f"{', '.join(n for _, n, _ in listing) or 'none'}); a glTF rig keeps its "
               "expressions as morph targets")
    mi = max(with_targets, key=lambda x: (x[2], _mesh_vertices(r, meshes[x[0]])))[0]
    rivals = [n for i, n, t in with_targets if i != mi and t == listing[mi][2]]
    if rivals:
        # stacklevel: this, _read, read_gltf_rig, its caller
        warnings.warn(f"{p}: meshes {rivals} have as many morph targets as "
                      f"{listing[mi][1]!r}, which is read; pass mesh=NAME (--mesh) to "
                      "choose", stacklevel=4)
    return mi


def _position_counts(r: _Reader, prims, mname: str) -> list[int]:
    """Each primitive's vertex count as its ``POSITION`` accessor declares it (unread)."""
    accs = r.g.accessors or []
    counts = []
    for k, pr in enumerate(prims):
        pos = getattr(pr.attributes, "POSITION", None)
        n = accs[pos].count if isinstance(pos, int) and 0 <= pos < len(accs) else 0
        if not isinstance(n, (int, type(None))) or isinstance(n, bool):
            r.fail(f"mesh {mname!r} primitive {k} POSITION: accessor {pos} has count {n!r}")
        counts.append(max(int(n or 0), 0))
    return counts


def _check_rig_size(r: _Reader, p: Path, mname: str, n_t: int, n_v: int,
                    dtype: np.dtype) -> None:
    """Refuse a mesh whose neutral and targets would take more than the cap, before any
    buffer is decoded."""
    nbytes = (n_t + 1) * n_v * 3 * dtype.itemsize
    if nbytes > r.max_bytes:
        raise too_large(p, f"mesh {mname!r} declares {n_t} morph targets of {n_v} vertices:",
                        nbytes, r.max_bytes, f" as {dtype.name}")


def _primitive_positions(r: _Reader, pr, where: str, n_t: int, count: int) -> np.ndarray:
    """A primitive's ``(V, 3)`` base ``POSITION`` (checked against its targets and count)."""
    targets = pr.targets or []
    if len(targets) != n_t:
        r.fail(f"{where} has {len(targets)} morph targets, primitive 0 has {n_t}")
    pos_i = getattr(pr.attributes, "POSITION", None)
    if pos_i is None:
        r.fail(f"{where} has no POSITION attribute")
    v = r.accessor(pos_i, what=f"{where} POSITION")
    if len(v) != count:
        r.fail(f"{where} POSITION has {len(v)} vertices, its accessor declares {count}")
    if v.shape[1] != 3:
        r.fail(f"{where} POSITION must be VEC3, got width {v.shape[1]}")
    return v


def _primitive_triangles(r: _Reader, pr, where: str, n_v: int) -> np.ndarray:
    """A primitive's ``(F, 3)`` triangles (triangle lists, strips and fans) of its ``n_v``
    vertices."""
    mode = 4 if pr.mode is None else int(pr.mode)
    if pr.indices is not None:
        idx = r.accessor(pr.indices, what=f"{where} indices").reshape(-1).astype(np.int64)
    else:
        idx = np.arange(n_v, dtype=np.int64)
    if mode == 4:
        if len(idx) % 3:
            r.fail(f"{where}: {len(idx)} triangle indices, not a multiple of 3")
        f = idx.reshape(-1, 3)
    elif mode in (5, 6) and len(idx) >= 3:
        j = np.arange(len(idx) - 2)
        if mode == 5:  # strip: every other triangle flipped to keep the winding
            f = np.stack([idx[j], idx[j + 1 + (j % 2)], idx[j + 2 - (j % 2)]], 1)
        else:
            f = np.stack([np.full_like(j, idx[0]), idx[j + 1], idx[j + 2]], 1)
    else:
        r.fail(f"{where} has mode {mode} (points or lines): a rig needs triangles")
    if f.size and (f.min() < 0 or f.max() >= n_v):
        r.fail(f"{where}: triangle indices outside 0..{n_v - 1}")
    return f


def _put_targets(r: _Reader, pr, where: str, v: np.ndarray, A: np.ndarray, mname: str,
                 stack: ShapeStack, rows: slice) -> None:
    """A primitive's target displacements, transformed by ``A``, into ``stack``'s ``rows``."""
    for ti_, tgt in enumerate(pr.targets or []):
        ti = tgt.get("POSITION") if isinstance(tgt, dict) else getattr(tgt, "POSITION", None)
        if ti is None:
            continue  # a target that moves only normals or colours
        dt = r.accessor(ti, what=f"{where} target {ti_} POSITION", expect=len(v))
        if dt.shape != v.shape:
            r.fail(f"{where} target {ti_} POSITION has {dt.shape[0]} x {dt.shape[1]} "
                   f"values, the base mesh {v.shape[0]} x 3")
        dt = dt @ A.T
        if not np.isfinite(dt).all():
            r.fail(f"mesh {mname!r} has NaN or Inf positions")
        stack.put((ti_, rows), dt)
