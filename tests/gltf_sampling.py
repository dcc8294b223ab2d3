"""Re-pose a .glb from its own data (accessors, node hierarchy, skin, animation, morph weights), for the export
tests. Independent of the exporter: it reads only the file."""

from __future__ import annotations

import numpy as np

_DTYPES = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def accessor(gltf, blob: bytes, index: int) -> np.ndarray:
    acc = gltf.accessors[index]
    dtype = np.dtype(_DTYPES[acc.componentType])
    width = _WIDTH[acc.type]

    def read(view_index: int, dt: np.dtype, count: int, offset: int = 0) -> np.ndarray:
        view = gltf.bufferViews[view_index]
        return np.frombuffer(blob, dtype=dt, count=count, offset=(view.byteOffset or 0) + offset)

    if acc.bufferView is None:
        data = np.zeros(acc.count * width, dtype=dtype)
    else:
        data = read(acc.bufferView, dtype, acc.count * width, acc.byteOffset or 0).copy()
    if acc.sparse is not None:
        sp_ = acc.sparse
        idx = read(
            sp_.indices.bufferView, np.dtype(_DTYPES[sp_.indices.componentType]), sp_.count, sp_.indices.byteOffset or 0
        ).astype(np.int64)
        vals = read(sp_.values.bufferView, dtype, sp_.count * width, sp_.values.byteOffset or 0)
        data = data.reshape(acc.count, width)
        data[idx] = vals.reshape(-1, width)
    return data.reshape(acc.count, width) if width > 1 else data.reshape(-1)


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _sample(times: np.ndarray, values: np.ndarray, t: float) -> np.ndarray:
    """LINEAR sampling (slerp for quaternions is linear at the keys, which is where the tests sample)."""
    i = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1))
    if i == len(times) - 1 or abs(times[i] - t) < 1e-7:
        return values[i]
    a = (t - times[i]) / (times[i + 1] - times[i])
    return (1 - a) * values[i] + a * values[i + 1]


def pose_glb(path, t: float) -> np.ndarray:
    """(V, 3) float64 skinned, morphed vertices of the first skinned mesh at animation time `t` (seconds)."""
    import pygltflib

    gltf = pygltflib.GLTF2().load(str(path))
    blob = gltf.binary_blob()
    n = len(gltf.nodes)
    trs = []
    for node in gltf.nodes:
        trs.append(
            [
                np.array(node.translation or [0, 0, 0], float),
                np.array(node.rotation or [0, 0, 0, 1], float),
                np.array(node.scale or [1, 1, 1], float),
            ]
        )
    mesh_node = next(i for i, nd in enumerate(gltf.nodes) if nd.skin is not None)
    mesh = gltf.meshes[gltf.nodes[mesh_node].mesh]
    weights = np.array(mesh.weights or [], float)
    for anim in gltf.animations:
        for ch in anim.channels:
            s = anim.samplers[ch.sampler]
            times = accessor(gltf, blob, s.input).astype(float)
            vals = accessor(gltf, blob, s.output).astype(float)
            if ch.target.path == "weights":
                vals = vals.reshape(len(times), -1)
                weights = _sample(times, vals, t)
                continue
            slot = {"translation": 0, "rotation": 1, "scale": 2}[ch.target.path]
            trs[ch.target.node][slot] = _sample(times, vals, t)
    local = np.zeros((n, 4, 4))
    for i, (tt, q, s) in enumerate(trs):
        local[i, :3, :3] = _quat_to_mat(q) * s[None, :]
        local[i, :3, 3] = tt
        local[i, 3, 3] = 1
    world = np.full((n, 4, 4), np.nan)
    parent = {c: i for i, nd in enumerate(gltf.nodes) for c in (nd.children or [])}

    def resolve(i: int) -> np.ndarray:
        if np.isnan(world[i, 0, 0]):
            world[i] = local[i] if i not in parent else resolve(parent[i]) @ local[i]
        return world[i]

    skin = gltf.skins[gltf.nodes[mesh_node].skin]
    ibm = accessor(gltf, blob, skin.inverseBindMatrices).astype(float).reshape(-1, 4, 4).transpose(0, 2, 1)
    joint_mats = np.stack([resolve(j) for j in skin.joints]) @ ibm  # (J, 4, 4)
    prim = mesh.primitives[0]
    pos = accessor(gltf, blob, prim.attributes.POSITION).astype(float)
    for k, target in enumerate(prim.targets or []):
        pos = pos + weights[k] * accessor(gltf, blob, target["POSITION"]).astype(float)
    jidx = accessor(gltf, blob, prim.attributes.JOINTS_0).astype(np.int64)
    wts = accessor(gltf, blob, prim.attributes.WEIGHTS_0).astype(float)
    blended = np.einsum("vk,vkab->vab", wts, joint_mats[jidx])  # (V, 4, 4)
    return np.einsum("vab,vb->va", blended[:, :3, :3], pos) + blended[:, :3, 3]
