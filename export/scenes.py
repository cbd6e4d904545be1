"""A scene file's instances, at the levels selected for its camera, as glTF (``docs/export.md``).

Selection is the runtime's own (:meth:`instlod.runtime.scene.Scene.select` for the scene file's camera
and LOD rules: what ``instlod render`` traces in its first frame, culled instances left out).  Every
(pack, level) in use becomes one mesh; its instances are one node with ``EXT_mesh_gpu_instancing``
(TRANSLATION, ROTATION, SCALE), or, with ``instancing=False``, one plain node each.

World space: the scene's up axis is turned onto glTF's +Y by ``G = U^T`` (``U = up_rotation(up)``, the
rotation the runtime uses to stand packs up), so an instance's object -> glTF transform is
``G (p - o) + s (G R U) x`` under a root node translated to ``G o`` (``o``: the scene's origin, in
float64 JSON; the per-instance offsets ``p - o`` are float32 attributes, so a scene far from the
world origin keeps its precision).  Imposter instances are quads turned about their up axis to face
the scene's camera (as the runtime's cards face the rays).  The terrain, if any, is one mesh, and the
camera one node.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import numpy as np

from instlod.export.gltf import Document
from instlod.export.packs import QUAD_VIEW, PackMeshes
from instlod.runtime.lod import up_rotation

INSTANCING = "EXT_mesh_gpu_instancing"

Step = Callable[[str, int, int], None]


def quaternions(rot: np.ndarray) -> np.ndarray:
    """(N, 4) float64 unit quaternions (x, y, z, w), w >= 0, of proper rotation matrices (N, 3, 3)."""
    m = np.asarray(rot, dtype=np.float64)
    n = m.shape[0]
    q = np.empty((n, 4))
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cases = np.argmax(np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1), axis=1)
    for case in range(4):
        i = np.flatnonzero(cases == case)
        if i.size == 0:
            continue
        a = m[i]
        if case == 0:
            s = np.sqrt(tr[i] + 1.0) * 2.0
            q[i] = np.stack([(a[:, 2, 1] - a[:, 1, 2]) / s, (a[:, 0, 2] - a[:, 2, 0]) / s,
                             (a[:, 1, 0] - a[:, 0, 1]) / s, 0.25 * s], axis=1)
        elif case == 1:
            s = np.sqrt(1.0 + a[:, 0, 0] - a[:, 1, 1] - a[:, 2, 2]) * 2.0
            q[i] = np.stack([0.25 * s, (a[:, 0, 1] + a[:, 1, 0]) / s, (a[:, 0, 2] + a[:, 2, 0]) / s,
                             (a[:, 2, 1] - a[:, 1, 2]) / s], axis=1)
        elif case == 2:
            s = np.sqrt(1.0 + a[:, 1, 1] - a[:, 0, 0] - a[:, 2, 2]) * 2.0
            q[i] = np.stack([(a[:, 0, 1] + a[:, 1, 0]) / s, 0.25 * s, (a[:, 1, 2] + a[:, 2, 1]) / s,
                             (a[:, 0, 2] - a[:, 2, 0]) / s], axis=1)
        else:
            s = np.sqrt(1.0 + a[:, 2, 2] - a[:, 0, 0] - a[:, 1, 1]) * 2.0
            q[i] = np.stack([(a[:, 0, 2] + a[:, 2, 0]) / s, (a[:, 1, 2] + a[:, 2, 1]) / s, 0.25 * s,
                             (a[:, 1, 0] - a[:, 0, 1]) / s], axis=1)
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def rotation_y(angle: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations by ``angle`` (N,) radians about +Y (counter-clockwise seen from above)."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros((len(angle), 3, 3))
    out[:, 0, 0], out[:, 0, 2], out[:, 1, 1], out[:, 2, 0], out[:, 2, 2] = c, s, 1.0, -s, c
    return out


def facing_turns(pack, rot: np.ndarray, scale: np.ndarray, positions: np.ndarray, camera_position) -> np.ndarray:
    """(N,) radians about the object's +Y that turn the imposter quad (facing view ``QUAD_VIEW``'s
    azimuth) toward the camera: the horizontal direction from each instance's imposter centre to the
    camera, in object space."""
    imp = pack.imposter
    centre = positions + scale[:, None] * np.einsum("nij,j->ni", rot, imp.center)
    to_cam = np.einsum("nji,nj->ni", rot, np.asarray(camera_position, dtype=np.float64) - centre)  # R^T (c - p)
    azimuth = np.arctan2(to_cam[:, 0], to_cam[:, 2])
    flat = np.hypot(to_cam[:, 0], to_cam[:, 2]) < 1e-12 * np.maximum(np.abs(to_cam[:, 1]), 1e-300)
    turn = azimuth - math.radians(float(imp.azimuths_deg[QUAD_VIEW % len(imp.azimuths_deg)]))
    return np.where(flat, 0.0, turn)


def _names(packs: list) -> list[str]:
    """Unique names of the packs: file stems, with a suffix where two share one."""
    out, seen = [], {}
    for p in packs:
        stem = Path(p.path).stem
        seen[stem] = seen.get(stem, 0) + 1
        out.append(stem if seen[stem] == 1 else f"{stem}_{seen[stem]}")
    return out


def export_scene_document(sf, doc: Document, *, instancing: bool = True, step: Step | None = None) -> dict:
    """Fill ``doc`` with the scene file ``sf`` (:class:`~instlod.runtime.scenefile.SceneFile`) at the
    levels its camera selects (for a partial pack, the levels the runtime draws instead of those it
    does not hold).  Returns the figures: ``instances``, ``culled``,
    ``instances_per_level`` (LOD0, LOD1, ..., the imposter last, summed over packs: the shape of
    ``instlod render --json``'s), ``instances_per_pack_level`` ({pack: [...]}, the imposter last),
    ``meshes`` (one per (pack, level) in use), ``plan_misses`` (instances drawn at a level other than
    the one selected, as ``render --json``'s), ``root``."""
    scene = sf.scene
    tick = step or (lambda label, done, total: None)
    selected = scene.select(sf.camera, sf.lod)  # the runtime's selection: render's first frame
    # What the runtime draws for it: a partial pack's nearest level held where it lacks the one
    # selected (a plan miss; InstanceGroup.level_map), so only levels the packs hold are exported.
    levels = [g.level_map[lv.astype(np.int64) + 1] if g.partial else lv for g, lv in zip(scene.groups, selected)]
    plan_misses = sum(int(np.count_nonzero((s >= 0) & (s != d))) for s, d in zip(selected, levels))
    origin = scene.origin
    g_rot = up_rotation(scene.up).T  # world -> glTF (+Y up)
    packs, owners = [], {}
    for g in scene.groups:
        if id(g.pack) not in owners:
            owners[id(g.pack)] = len(packs)
            packs.append(g.pack)
    names = _names(packs)
    meshes = [PackMeshes(doc, p, n) for p, n in zip(packs, names)]
    # per (pack, level): translations (float64, scene-relative, glTF axes), rotations, scales
    placed: dict[tuple[int, int], list] = {}
    for g, lv in zip(scene.groups, levels):
        k = owners[id(g.pack)]
        for level in np.unique(lv[lv >= 0]).tolist():
            idx = np.flatnonzero(lv == level)
            rot = g.rotations(idx, scene.up)  # R U: object -> world
            s = g.scales(idx)
            pos = g.positions[idx] - origin
            if level == g.imposter_level:  # upright quads turned about the imposter's centre to face the camera
                turn = rotation_y(facing_turns(g.pack, rot, s, g.positions[idx], sf.camera.position))
                c = g.pack.imposter.center
                pos = pos + s[:, None] * np.einsum("nij,nj->ni", rot, c - np.einsum("nij,j->ni", turn, c))
                rot = np.einsum("nij,njk->nik", rot, turn)
            placed.setdefault((k, level), []).append((pos @ g_rot.T, np.einsum("ij,njk->nik", g_rot, rot), s))
    root_children = []
    per_pack = {names[k]: [0] * (meshes[k].levels + 1) for k in range(len(packs))}
    keys = sorted(placed)
    for done, (k, level) in enumerate(keys):
        pm = meshes[k]
        tick(f"{names[k]} level {level}", done, len(keys))
        t = np.concatenate([x[0] for x in placed[(k, level)]])
        r = np.concatenate([x[1] for x in placed[(k, level)]])
        s = np.concatenate([x[2] for x in placed[(k, level)]])
        mesh = pm.mesh(level)
        label = f"{names[k]}_LOD{level}" if level < pm.levels else f"{names[k]}_imposter"
        per_pack[names[k]][min(level, pm.levels)] += len(t)
        if instancing:
            doc.use_extension(INSTANCING, required=True)
            attrs = {"TRANSLATION": doc.attribute(t, target=None), "ROTATION": doc.attribute(quaternions(r), target=None),
                     "SCALE": doc.attribute(np.repeat(s[:, None], 3, axis=1), target=None)}
            root_children.append(doc.node({"name": label, "mesh": mesh,
                                           "extensions": {INSTANCING: {"attributes": attrs}},
                                           "extras": {"instances": len(t)}}))
        else:
            q = quaternions(r)
            kids = [doc.node({"mesh": mesh, "translation": [float(x) for x in t[i]],
                              "rotation": [float(x) for x in q[i]], "scale": [float(s[i])] * 3})
                    for i in range(len(t))]
            root_children.append(doc.node({"name": label, "children": kids, "extras": {"instances": len(t)}}))
    if scene.terrain is not None:
        root_children.append(_terrain_node(doc, scene, g_rot, origin))
    root = doc.node({"name": "scene", "translation": [float(x) for x in g_rot @ origin], "children": root_children},
                    root=True)
    doc.node(_camera(doc, sf.camera, g_rot), root=True)
    max_levels = max((m.levels for m in meshes), default=1)
    per_level = [0] * (max_levels + 1)
    for k, pm in enumerate(meshes):
        counts = per_pack[names[k]]
        for level in range(pm.levels):
            per_level[level] += counts[level]
        per_level[-1] += counts[pm.levels]
    culled = int(sum(int((lv < 0).sum()) for lv in levels))
    return {"instances": scene.n_instances, "culled": culled, "instances_per_level": per_level,
            "instances_per_pack_level": per_pack, "meshes": len(keys), "plan_misses": plan_misses, "root": root}


def _terrain_node(doc: Document, scene, g_rot: np.ndarray, origin: np.ndarray) -> int:
    t = scene.terrain
    verts, idx = t.mesh(t.frame_origin())  # world, relative to the terrain's own frame
    offset = (t.frame_origin() - origin) @ g_rot.T
    pos = (verts.astype(np.float64) @ g_rot.T).astype(np.float32)
    mat = doc.material({"name": "terrain", "pbrMetallicRoughness": {
        "baseColorFactor": [float(x) for x in t.color] + [1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0}})
    prim = {"attributes": {"POSITION": doc.attribute(pos, minmax=True)}, "indices": doc.indices(idx, len(pos)),
            "material": mat, "mode": 4}
    return doc.node({"name": "terrain", "mesh": doc.mesh("terrain", [prim]),
                     "translation": [float(x) for x in offset]})


def _camera(doc: Document, camera, g_rot: np.ndarray) -> dict:
    """The scene's camera as a glTF camera node (a glTF camera looks along its local -Z, +Y up)."""
    fwd, up, right = g_rot @ camera.forward, g_rot @ camera.up, g_rot @ camera.right
    rot = np.column_stack([right, up, -fwd])
    if camera.orthographic:
        cam = {"type": "orthographic", "orthographic": {"xmag": float(camera.half_height * camera.aspect),
                                                        "ymag": float(camera.half_height), "znear": 0.0,
                                                        "zfar": 1e7}}
    else:
        cam = {"type": "perspective", "perspective": {"yfov": math.radians(camera.fov_y_deg),
                                                      "aspectRatio": float(camera.aspect), "znear": 0.05}}
    index = doc._add("cameras", cam)
    return {"name": "camera", "camera": index, "translation": [float(x) for x in g_rot @ camera.position],
            "rotation": [float(x) for x in quaternions(rot[None])[0]]}
