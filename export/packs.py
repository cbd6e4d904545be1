"""A pack's levels, materials and imposter as glTF meshes, and the ``MSFT_lod`` node that chains them.

One :class:`PackMeshes` per pack and document: each level becomes one mesh (one primitive per material
group) the first time it is asked for, so a scene export holds only the levels its instances use.
Conversions, made here once: a pack's UVs have their origin at the bottom-left, glTF's at the top-left
(``v -> 1 - v``); normals are renormalised (a quantized pack stores them on a 2^-11 grid); a material
whose level has no UVs is written without its texture.  Everything else (axes, units, winding, sRGB
textures with straight alpha) is already glTF's.

The imposter (``docs/export.md``): its three atlases go into the file as images, described in the
node's ``extras`` (``instlod.imposter``); and it becomes the last level: a quad standing upright through
the imposter's centre, facing the side view (view 0: the lowest elevation's first azimuth; 10 and 22.5
degrees in the default layout, 5 and 11.25 in the dense one),
textured with that view's albedo and its normals turned into the quad's tangent space, so an engine
that knows nothing of instlod shows the object's side at a distance (an engine that billboards it
about +Y shows it from every side).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from instlod.export import coverage
from instlod.export.gltf import CLAMP_TO_EDGE, Document
from instlod.export.png import encode_png

MSFT_LOD = "MSFT_lod"
#: The imposter view the quad shows: view 0, the lowest ring's first azimuth (default layout: 10 degrees,
#: azimuth 22.5; dense: 5 degrees, azimuth 11.25).
QUAD_VIEW = 0
#: Depth atlas as a 16-bit PNG: d = (v / DEPTH_SCALE * 2 - 1) * half_extent; DEPTH_NONE: no surface.
DEPTH_SCALE, DEPTH_NONE = 65534, 65535

Step = Callable[[str, int, int], None]


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    out = np.divide(v, n, out=np.zeros_like(v), where=n > 0)
    out[(n[..., 0] == 0)] = (0.0, 1.0, 0.0)  # a zero normal has no direction: +Y, as glTF needs a unit one
    return out.astype(np.float32)


class PackMeshes:
    """The glTF objects of one pack in ``doc``, made on demand and cached.

    Parameters
    ----------
    doc : the document.
    pack : an opened :class:`~instlod.runtime.pack.Pack` (its arrays are read, and checked by the
        reader, when a level is first exported).
    name : prefix of every object's name.
    """

    def __init__(self, doc: Document, pack, name: str):
        self.doc = doc
        self.pack = pack
        self.name = name
        self._meshes: dict[int, int] = {}
        self._materials: dict[tuple[int, bool], int] = {}
        self._textures: dict[str, int] = {}
        self._quad: int | None = None

    @property
    def levels(self) -> int:
        return len(self.pack.levels)

    @property
    def has_imposter(self) -> bool:
        return self.pack.manifest.get("imposter") is not None

    @property
    def chain(self) -> list[int]:
        """What the ``MSFT_lod`` chain lists, finest first: the mesh levels the file holds (every level;
        for a partial pack, those its ``partial.levels_held`` lists), then the imposter (``levels``)."""
        return [*self.pack.held_levels, *([self.levels] if self.has_imposter else [])]

    def drawn(self, level: int) -> int:
        """The item drawn when the runtime selects ``level``: itself, or for a partial pack that does not
        hold it the nearest finer item held, else the nearest coarser (:func:`~instlod.runtime.lod.held_level_map`)."""
        finer = [h for h in self.chain if h <= level]
        return finer[-1] if finer else self.chain[0]

    # -- materials ---------------------------------------------------------------------------

    def _texture(self, blob: str, pixels: np.ndarray) -> int:
        if blob not in self._textures:
            safe = blob.replace("/", "_")
            self._textures[blob] = self.doc.texture(self.doc.image(encode_png(pixels), f"{self.name}_{safe}"))
        return self._textures[blob]

    def material(self, index: int, *, textured: bool) -> int:
        """The glTF material of pack material ``index`` (without its texture unless ``textured``)."""
        key = (index, textured)
        if key not in self._materials:
            m = self.pack.materials[index]
            pbr = {"baseColorFactor": [float(x) for x in m.base_color_factor], "metallicFactor": 0.0,
                   "roughnessFactor": 1.0}
            if textured and m.texture_blob is not None:
                pbr["baseColorTexture"] = {"index": self._texture(m.texture_blob, m.base_color_texture)}
            mat = {"name": m.name, "pbrMetallicRoughness": pbr, "alphaMode": m.alpha_mode,
                   "doubleSided": bool(m.double_sided)}
            if m.alpha_mode == "MASK":
                mat["alphaCutoff"] = float(m.alpha_cutoff)
            self._materials[key] = self.doc.material(mat)
        return self._materials[key]

    # -- levels -------------------------------------------------------------------------------

    def mesh(self, level: int) -> int:
        """The mesh of mesh level ``level`` (0 .. levels - 1), or of the imposter quad (``levels``)."""
        if level == self.levels:
            return self.imposter_mesh()
        if level not in self._meshes:
            lv = self.pack.levels[level]
            pos, idx, nrm, uvs = lv.positions, lv.indices, lv.normals, lv.uvs
            attrs = {"POSITION": self.doc.attribute(pos, minmax=True)}
            if nrm is not None:
                attrs["NORMAL"] = self.doc.attribute(_unit(nrm.astype(np.float64)))
            if uvs is not None:
                attrs["TEXCOORD_0"] = self.doc.attribute(np.column_stack([uvs[:, 0], 1.0 - uvs[:, 1]]))
            prims = []
            for mat, first, count in lv.groups:
                if count == 0:
                    continue
                prims.append({"attributes": dict(attrs), "indices": self.doc.indices(idx[first:first + count], lv.vertices),
                              "material": self.material(mat, textured=uvs is not None), "mode": 4})
            self._meshes[level] = self.doc.mesh(f"{self.name}_LOD{level}", prims)
        return self._meshes[level]

    # -- the imposter ---------------------------------------------------------------------------

    def quad_geometry(self) -> dict:
        """The imposter quad in object space: ``positions`` (4, 3), ``uvs`` (4, 2) (glTF, into the cropped
        view), ``normal`` (3,), ``tangent`` (4,), ``triangles`` (2, 3), ``crop`` [row0, col0, row1, col1)
        of the view's tile (its alpha bounds, or the whole tile for an empty view)."""
        imp = self.pack.imposter
        t = imp.tile
        v = imp.views[QUAD_VIEW]
        _, r, _ = imp.basis(QUAD_VIEW)
        horiz = np.array([v[0], 0.0, v[2]])
        cos_e = float(np.linalg.norm(horiz))
        n = horiz / cos_e
        r0, c0, r1, c1 = (int(x) for x in imp.alpha_bounds[QUAD_VIEW])
        if r1 <= r0 or c1 <= c0:
            r0, c0, r1, c1 = 0, 0, t, t
        he = imp.half_extent
        up = np.array([0.0, 1.0, 0.0])
        # A point c + a r + b Y of the upright plane projects along the view onto tile coordinates
        # (x, y) = (a, b cos e) / half_extent (docs/imposters.md): the quad is the crop's window, stretched
        # vertically by 1 / cos e.
        xs = (2.0 * c0 / t - 1.0, 2.0 * c1 / t - 1.0)
        ys = (1.0 - 2.0 * r0 / t, 1.0 - 2.0 * r1 / t)
        corners = [(xs[0], ys[0], 0.0, 0.0), (xs[1], ys[0], 1.0, 0.0), (xs[1], ys[1], 1.0, 1.0), (xs[0], ys[1], 0.0, 1.0)]
        pos = np.array([imp.center + he * (x * r + (y / cos_e) * up) for x, y, _, _ in corners])
        uvs = np.array([(u, w) for _, _, u, w in corners])
        tris = np.array([[0, 3, 2], [0, 2, 1]], np.uint32)
        face = np.cross(pos[tris[0, 1]] - pos[tris[0, 0]], pos[tris[0, 2]] - pos[tris[0, 0]])
        if face @ n < 0:
            tris = tris[:, ::-1].copy()
        w = 1.0 if np.cross(n, r) @ up > 0 else -1.0  # glTF: bitangent = cross(normal, tangent) * w = +Y
        return {"positions": pos.astype(np.float32), "uvs": uvs.astype(np.float32), "normal": n,
                "tangent": np.array([*r, w]), "triangles": tris, "crop": [r0, c0, r1, c1], "right": r}

    def imposter_mesh(self) -> int:
        """The imposter's quad mesh (made once): side-view albedo, tangent-space normals, MASK at 0.5."""
        if self._quad is None:
            imp = self.pack.imposter
            q = self.quad_geometry()
            r0, c0, r1, c1 = q["crop"]
            albedo = imp.albedo[QUAD_VIEW][r0:r1, c0:c1]
            normal = imp.normal[QUAD_VIEW][r0:r1, c0:c1].astype(np.float64)
            basis = np.stack([q["right"], np.array([0.0, 1.0, 0.0]), q["normal"]])  # T, B (= +Y), N
            tangent_space = normal @ basis.T
            encoded = np.clip(np.round(255.0 * (tangent_space * 0.5 + 0.5)), 0, 255).astype(np.uint8)
            doc = self.doc
            base = doc.texture(doc.image(encode_png(np.ascontiguousarray(albedo)), f"{self.name}_imposter_side"),
                               CLAMP_TO_EDGE)
            bump = doc.texture(doc.image(encode_png(np.ascontiguousarray(encoded)), f"{self.name}_imposter_side_normal"),
                               CLAMP_TO_EDGE)
            mat = doc.material({"name": f"{self.name}_imposter", "alphaMode": "MASK", "alphaCutoff": 0.5,
                                "doubleSided": True, "normalTexture": {"index": bump},
                                "pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                                                         "baseColorTexture": {"index": base},
                                                         "metallicFactor": 0.0, "roughnessFactor": 1.0}})
            attrs = {"POSITION": doc.attribute(q["positions"], minmax=True),
                     "NORMAL": doc.attribute(np.tile(q["normal"], (4, 1))),
                     "TANGENT": doc.attribute(np.tile(q["tangent"], (4, 1))),
                     "TEXCOORD_0": doc.attribute(q["uvs"])}
            prim = {"attributes": attrs, "indices": doc.indices(q["triangles"], 4), "material": mat, "mode": 4}
            self._quad = doc.mesh(f"{self.name}_imposter", [prim])
        return self._quad

    def atlas(self) -> dict:
        """The imposter's three atlases as images in the file, and the ``extras`` that describe them."""
        imp = self.pack.imposter
        entry = self.pack.manifest["imposter"]
        doc = self.doc
        depth = imp.depth_atlas
        finite = np.isfinite(depth)
        d = np.clip(np.round((np.where(finite, depth, 0.0) / imp.half_extent * 0.5 + 0.5) * DEPTH_SCALE), 0, DEPTH_SCALE)
        depth16 = np.where(finite, d, DEPTH_NONE).astype(np.uint16)
        images = {"albedo": doc.image(encode_png(np.ascontiguousarray(imp.albedo_atlas)), f"{self.name}_atlas_albedo"),
                  "normal": doc.image(encode_png(np.ascontiguousarray(imp.normal_atlas)), f"{self.name}_atlas_normal"),
                  "depth": doc.image(encode_png(depth16), f"{self.name}_atlas_depth")}
        q = self.quad_geometry()
        rows, cols = len(imp.elevations_deg), len(imp.azimuths_deg)
        return {
            "images": images, "tile": imp.tile, "rows": rows, "cols": cols,
            "elevations_deg": [float(x) for x in imp.elevations_deg], "azimuths_deg": [float(x) for x in imp.azimuths_deg],
            "layout": "view k = elevation_index * cols + azimuth_index; its tile's top-left texel at atlas (row, col) "
                      "= ((k // cols) * tile, (k % cols) * tile)",
            "view_direction": "toward the camera, object space (+Y up): (cos e sin a, sin e, cos e cos a)",
            "basis": "f = -view, r = normalize(cross(f, +Y)), u = cross(r, f); texel (j, i) of a tile shows the "
                     "orthographic projection along f of center + half_extent (x r + y u), x = 2 (i + 0.5) / tile - 1, "
                     "y = 1 - 2 (j + 0.5) / tile",
            "center": [float(x) for x in imp.center], "half_extent": float(imp.half_extent),
            "margin_texels": entry.get("margin_texels"), "sphere_radius": entry.get("sphere_radius"),
            "alpha_bounds": [[int(x) for x in b] for b in imp.alpha_bounds],
            "albedo_encoding": "RGBA8 PNG: unlit base colour, sRGB, straight alpha (coverage x material alpha)",
            "normal_encoding": "RGB8 PNG: object-space unit normal n, stored as round(255 (n * 0.5 + 0.5))",
            "depth_encoding": f"16-bit grey PNG: signed distance along f from the plane through center, "
                              f"d = (v / {DEPTH_SCALE} * 2 - 1) * half_extent; {DEPTH_NONE}: no surface",
            "quad": {"view": QUAD_VIEW, "crop": q["crop"], "billboard": "upright: may be turned about +Y "
                     "through center to face the camera"},
        }


def chain_coverage(values: list[float], chain: list[int]) -> list[float]:
    """The ``MSFT_screencoverage`` of the items ``chain`` (a partial pack's held levels, the imposter
    last) from ``values``, that of the full chain: item ``chain[i]`` is drawn until ``chain[i + 1]`` is
    (the runtime draws the nearest finer item held), i.e. down to the coverage at which the full chain's
    item ``chain[i + 1]`` takes over; the last item down to 0."""
    return [values[nxt - 1] for nxt in chain[1:]] + [0.0]


def lod_node(doc: Document, meshes: PackMeshes, ref, *, name: str | None = None) -> int:
    """The ``MSFT_lod`` chain of a pack: its LOD0 node (in the scene) lists the nodes of the coarser
    levels and of the imposter quad (not in the scene) in order, with ``MSFT_screencoverage`` for the
    reference ``ref`` and instlod's own description in ``extras.instlod``.  Returns the LOD0 node.
    A partial pack's chain lists the levels it holds (:attr:`PackMeshes.chain`): its first node is the
    finest of them, and each is drawn where the runtime would draw it (``chain_coverage``)."""
    pack = meshes.pack
    name = name or meshes.name
    has_imp = meshes.has_imposter
    errors = [lv.error_max for lv in pack.levels]
    chain = meshes.chain
    values = chain_coverage(coverage.screen_coverage(errors, pack.radius, has_imp, ref), chain)
    dist, d_imp = coverage.switch_distances(errors, pack.radius, has_imp, ref)
    lower = []
    for level in chain[1:]:
        lower.append(doc.node({"name": f"{name}_LOD{level}" if level < meshes.levels else f"{name}_imposter",
                               "mesh": meshes.mesh(level)}))
    levels = []
    for i, lv in enumerate(pack.levels):
        switch = dist[i - 1] if i > 0 else None
        levels.append({"index": i, "triangles": lv.triangles, "error_max": lv.error_max,
                       "switch_distance": switch,
                       "switch_px": None if switch is None else coverage.takeover_px(switch, pack.radius, ref)})
        if pack.partial is not None:
            levels[-1]["held"] = lv.held
    extras = {"MSFT_screencoverage": values,
              "instlod": {"pack": str(Path(pack.path).name), "source": pack.source.get("name"),
                          "radius": pack.radius, "center": [float(x) for x in pack.center],
                          "levels": levels,
                          "imposter_switch_distance": d_imp,
                          "imposter_switch_px": ref.imposter_px if d_imp is not None else None}}
    if has_imp:
        extras["instlod"]["imposter"] = meshes.atlas()
    first = chain[0]
    if pack.partial is not None:
        extras["instlod"]["partial"] = {"scene": pack.partial["scene"], "levels_held": list(pack.held_levels),
                                        "chain": ["imposter" if c == meshes.levels else c for c in chain]}
    node = {"name": name, "mesh": meshes.mesh(first), "extras": extras}
    if lower:
        doc.use_extension(MSFT_LOD)
        node["extensions"] = {MSFT_LOD: {"ids": lower}}
    return doc.node(node, root=True)
