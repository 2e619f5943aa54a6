"""Writing a rig as a glTF 2.0 mesh with morph targets (``.glb`` / ``.gltf``).

The reverse of :func:`torchface.io.gltf.read_gltf_rig`: the tests and ``benchmarks/rigs.py``
make their glTF rigs with it (plain float32 or ``KHR_mesh_quantization`` int16 positions, a
node transform, extra meshes without morph targets as avatars have).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_morph_gltf"]


def write_morph_gltf(path, neutral, deltas, faces, names, *, quantize: bool = False,
                     matrix=None, mesh_name: str = "face", extra_meshes: int = 0) -> Path:
    """Write a rig as a glTF mesh with morph targets (``.glb`` or ``.gltf`` by the suffix),
    the reverse of :func:`~torchface.io.gltf.read_gltf_rig`.

    Args:
        neutral: ``(V, 3)``; deltas: ``(N, V, 3)``; faces: ``(F, 3)``; names: ``N`` names
            (written to ``mesh.extras.targetNames``). Positions as they should come back
            (e.g. metres).
        quantize: store positions and displacements as normalised ``int16``
            (``KHR_mesh_quantization``), the node's scale and translation undoing it.
        matrix: ``(4, 4)`` a transform the file's node adds; the stored positions are its
            inverse applied, so :func:`~torchface.io.gltf.read_gltf_rig` returns ``neutral``
            and ``deltas``.
        mesh_name: the mesh's name; extra_meshes: also write that many small meshes without
            morph targets (as avatars have: eyes, teeth), to test the mesh choice.

    Returns:
        the path written.
    """
    import pygltflib as G

    path = Path(path)
    v = np.asarray(neutral, np.float64)
    d = np.asarray(deltas, np.float64)
    f = np.asarray(faces, np.int64)
    M = np.eye(4) if matrix is None else np.asarray(matrix, np.float64)
    Minv = np.linalg.inv(M)
    v_local = v @ Minv[:3, :3].T + Minv[:3, 3]
    d_local = d @ Minv[:3, :3].T
    blob = bytearray()
    views, accs = [], []

    def add(arr, ctype, atype, target=None, normalized=False, minmax=False):
        raw = np.ascontiguousarray(arr).tobytes()
        while len(blob) % 4:
            blob.append(0)
        views.append(G.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(raw),
                                  target=target))
        blob.extend(raw)
        kw = {}
        if minmax:
            kw = {"min": arr.min(0).tolist(), "max": arr.max(0).tolist()}
        accs.append(G.Accessor(bufferView=len(views) - 1, componentType=ctype,
                               count=len(arr), type=atype, normalized=normalized or None,
                               **kw))
        return len(accs) - 1

    node_extra = np.eye(4)
    if quantize:
        lo, hi = v_local.min(0), v_local.max(0)
        centre = (lo + hi) / 2
        half = max(float(np.abs(v_local - centre).max()), float(np.abs(d_local).max()), 1e-30)
        q = np.round((v_local - centre) / half * 32767).astype(np.int16)
        pos = add(q, 5122, "VEC3", 34962, normalized=True, minmax=True)
        tgts = [G.Attributes(POSITION=add(np.round(di / half * 32767).astype(np.int16), 5122,
                                          "VEC3", 34962, normalized=True, minmax=True))
                for di in d_local]
        node_extra[:3, :3] *= half
        node_extra[:3, 3] = centre
    else:
        pos = add(v_local.astype(np.float32), 5126, "VEC3", 34962, minmax=True)
        tgts = [G.Attributes(POSITION=add(di.astype(np.float32), 5126, "VEC3", 34962,
                                          minmax=True)) for di in d_local]
    idx = add(f.reshape(-1).astype(np.uint32), 5125, "SCALAR", 34963)
    prim = G.Primitive(attributes=G.Attributes(POSITION=pos), indices=idx, targets=tgts)
    meshes = [G.Mesh(name=mesh_name, primitives=[prim], weights=[0.0] * len(d),
                     extras={"targetNames": [str(n) for n in names]})]
    for k in range(extra_meshes):
        tri = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0]], np.float32) + 0.02 * k
        meshes.append(G.Mesh(name=f"extra{k}", primitives=[G.Primitive(
            attributes=G.Attributes(POSITION=add(tri, 5126, "VEC3", 34962, minmax=True)))]))
    full = M @ node_extra
    nodes = [G.Node(name=mesh_name, mesh=0, matrix=full.T.reshape(-1).tolist())]
    nodes += [G.Node(name=f"extra{k}", mesh=1 + k) for k in range(extra_meshes)]
    g = G.GLTF2(asset=G.Asset(version="2.0", generator="torchface"), scene=0,
                scenes=[G.Scene(nodes=list(range(len(nodes))))], nodes=nodes, meshes=meshes,
                accessors=accs, bufferViews=views, buffers=[G.Buffer(byteLength=len(blob))])
    if quantize:
        g.extensionsUsed = ["KHR_mesh_quantization"]
        g.extensionsRequired = ["KHR_mesh_quantization"]
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".glb":
        g.set_binary_blob(bytes(blob))
        g.save_binary(str(path))
    else:
        import base64 as b64

        g.buffers[0].uri = "data:application/octet-stream;base64," + b64.b64encode(
            bytes(blob)).decode()
        g.save_json(str(path))
    return path
