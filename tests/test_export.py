"""instlod export: packs and scenes as glTF that the Khronos glTF-Validator passes with no error and
trimesh reads back level for level; MSFT_screencoverage by the runtime's rule; the imposter quad; scenes
at the levels instlod render selects; bad input and outputs that are whole or absent.

The validator is the npm package ``gltf-validator`` installed by ``make setup`` into ``.tools``; without
it (or node) the tests that need it skip and say why (``make test`` makes that a failure)."""
from __future__ import annotations

import io
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import gltf_tools as gt
from meshes import REALASSETS
from packs import box_scene_file, imposter_entry, make_pack

from instlod.bake.pipeline import BakeSettings, bake_file
from instlod.cli.main import main
from instlod.export import Reference, export_pack, export_scene
from instlod.export.coverage import screen_coverage, switch_distances
from instlod.runtime import load_pack
from instlod.runtime.lod import LodSettings, PackLevels, ViewParams, select_levels

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ["tower", "tree", "house"]
REAL = sorted(str(p.relative_to(REALASSETS)) for p in REALASSETS.rglob("*")
              if p.suffix.lower() in (".glb", ".gltf", ".obj", ".stl", ".ply")) if REALASSETS.exists() else []
#: Small bake settings: the test is about the export, not the bake.
SMALL = BakeSettings(imposter_tile_px=16, hausdorff_samples=1500, baked_texture_px=64)


def _name(rel: str) -> str:
    return Path(rel).stem


@pytest.fixture(scope="module")
def packs(tmp_path_factory) -> dict[str, Path]:
    """Every bundled asset and every file of ../shared/realassets (when present), baked small."""
    d = tmp_path_factory.mktemp("export_packs")
    out = {}
    for name in BUNDLED:
        bake_file(ROOT / "assets" / f"{name}.glb", d / f"{name}.lodpack", SMALL)
        out[name] = d / f"{name}.lodpack"
    for rel in REAL:
        bake_file(REALASSETS / rel, d / f"{_name(rel)}.lodpack", SMALL)
        out[_name(rel)] = d / f"{_name(rel)}.lodpack"
    return out


@pytest.fixture(scope="module")
def exported(packs, tmp_path_factory) -> dict[str, tuple[Path, dict]]:
    d = tmp_path_factory.mktemp("export_glb")
    return {name: (d / f"{name}.glb", export_pack(p, d / f"{name}.glb")) for name, p in packs.items()}


@pytest.fixture(scope="module")
def reports(exported) -> dict[str, dict]:
    """One validator run over every export (node starts once)."""
    gt.need_validator()
    names = list(exported)
    return dict(zip(names, gt.validate(*(exported[n][0] for n in names))))


ALL = BUNDLED + [_name(r) for r in REAL]


def _real(name):
    if name not in BUNDLED and not REALASSETS.exists():
        pytest.skip(f"{REALASSETS} is missing")


# --- every asset: valid, and read back level by level ------------------------------------------

@pytest.mark.parametrize("name", ALL)
def test_every_export_passes_the_khronos_validator_with_no_error(reports, name):
    rep = reports[name]
    assert gt.errors_of(rep) == [] and rep["issues"]["numErrors"] == 0 and rep["issues"]["numWarnings"] == 0
    assert rep["info"]["version"] == "2.0"
    # all that is left: what the validator cannot check (MSFT_lod) or calls a hint
    assert {m["code"] for m in rep["issues"]["messages"]} <= {
        "UNSUPPORTED_EXTENSION", "UNUSED_OBJECT", "IMAGE_NPOT_DIMENSIONS", "ACCESSOR_INDEX_TRIANGLE_DEGENERATE"}


def _trimesh_triangles(path: Path) -> dict[str, int]:
    """Triangles per glTF mesh as trimesh reads them (primitives of one mesh come back as NAME, NAME_1...)."""
    import trimesh  # noqa: PLC0415

    scene = trimesh.load(path, force="scene", process=False)
    out: dict[str, int] = {}
    for key, geom in scene.geometry.items():
        base = re.sub(r"_\d+$", "", key) if re.sub(r"_\d+$", "", key) in scene.geometry else key
        out[base] = out.get(base, 0) + len(geom.faces)
    return out


@pytest.mark.parametrize("name", ALL)
def test_trimesh_reads_back_every_level_with_its_triangles(packs, exported, name):
    pack = load_pack(packs[name])
    want = {f"{name}_LOD{i}": lv.triangles for i, lv in enumerate(pack.levels)}
    if pack.manifest["imposter"] is not None:
        want[f"{name}_imposter"] = 2
    assert _trimesh_triangles(exported[name][0]) == want
    assert exported[name][1]["levels"] == list(want.values())


@pytest.mark.parametrize("name", ALL)
def test_the_lod_node_lists_the_coarser_levels_in_order_and_the_quad_last(packs, exported, name):
    doc, _ = gt.read(exported[name][0])
    pack = load_pack(packs[name])
    root = doc["nodes"][doc["scenes"][0]["nodes"][0]]
    ids = root.get("extensions", {}).get("MSFT_lod", {}).get("ids", [])
    chain = [root["mesh"]] + [doc["nodes"][i]["mesh"] for i in ids]
    names = [doc["meshes"][m]["name"] for m in chain]
    want = [f"{name}_LOD{i}" for i in range(len(pack.levels))] + (["" + f"{name}_imposter"] if pack.imposter else [])
    assert names == want
    assert not set(ids) & set(doc["scenes"][0]["nodes"])  # lower levels are reached through MSFT_lod only
    cov = root["extras"]["MSFT_screencoverage"]
    assert len(cov) == len(chain) and cov[-1] == 0.0 and cov == sorted(cov, reverse=True)
    assert ("MSFT_lod" in doc.get("extensionsUsed", [])) == bool(ids)
    assert doc["extras"]["instlod"]["reference"] == {"width_px": 1920, "height_px": 1080, "fov_y_deg": 60.0,
                                                     "error_px": 1.0, "imposter_px": 16.0}


@pytest.mark.parametrize("name", ["house"] + [_name(r) for r in REAL if r.endswith("Duck.glb")])
def test_materials_uvs_and_textures_are_the_packs(packs, exported, name):
    """Base colour factors, alpha modes, UVs (v flipped to glTF's top-left origin) and textures (the
    re-baked ones of a re-unwrapped level included) come out as the pack holds them."""
    from PIL import Image  # noqa: PLC0415

    doc, bufs = gt.read(exported[name][0])
    pack = load_pack(packs[name])
    for i, lv in enumerate(pack.levels):
        mesh = next(m for m in doc["meshes"] if m["name"] == f"{name}_LOD{i}")
        assert len(mesh["primitives"]) == sum(1 for g in lv.groups if g[2] > 0)
        for prim, (mat, first, count) in zip(mesh["primitives"], [g for g in lv.groups if g[2] > 0]):
            np.testing.assert_array_equal(gt.accessor(doc, bufs, prim["attributes"]["POSITION"]), lv.positions)
            idx = gt.accessor(doc, bufs, prim["indices"]).reshape(-1, 3)
            np.testing.assert_array_equal(idx, lv.indices[first:first + count])
            m, gm = pack.materials[mat], doc["materials"][prim["material"]]
            assert gm["pbrMetallicRoughness"]["baseColorFactor"] == list(m.base_color_factor)
            assert gm["alphaMode"] == m.alpha_mode and gm["doubleSided"] == m.double_sided
            if lv.uvs is not None:
                uv = gt.accessor(doc, bufs, prim["attributes"]["TEXCOORD_0"])
                np.testing.assert_array_equal(uv, np.column_stack([lv.uvs[:, 0], 1.0 - lv.uvs[:, 1]]))
            if m.texture_blob is not None and lv.uvs is not None:
                tex = doc["textures"][gm["pbrMetallicRoughness"]["baseColorTexture"]["index"]]
                png = Image.open(io.BytesIO(gt.image_bytes(doc, bufs, tex["source"])))
                np.testing.assert_array_equal(np.asarray(png.convert("RGBA")), m.base_color_texture)


# --- MSFT_screencoverage: the runtime's rule ----------------------------------------------------

def test_screen_coverage_known_answer(tmp_path):
    """Errors 0, 0.01, 0.05 and 0.03 (non-monotone: LOD2 is never better than LOD3), radius sqrt(3),
    an imposter; reference 800 x 600, 90 degrees, 2 px, imposter 20 px.  Written out here:
    k = 600 / (2 tan 45) = 300; switch distances r + k e / 2; c(d) = pi (r k / d)^2 / (800 600)."""
    r = math.sqrt(3.0)
    ref = Reference(width_px=800, height_px=600, fov_y_deg=90.0, error_px=2.0, imposter_px=20.0)
    k = 300.0
    d1, d2, d3 = r + k * 0.01 / 2, r + k * 0.03 / 2, r + k * 0.03 / 2  # LOD2's boundary falls to LOD3's
    d_imp = 2 * r * k / 20.0
    c = lambda d: math.pi * (r * k / d) ** 2 / (800 * 600)  # noqa: E731
    got = screen_coverage([0.0, 0.01, 0.05, 0.03], r, True, ref)
    assert got == pytest.approx([c(d1), c(d2), c(min(d3, d_imp)), c(d_imp), 0.0], rel=1e-12)
    assert c(d_imp) == pytest.approx(math.pi * 10.0 ** 2 / (800 * 600), rel=1e-12)  # a 20 px disc
    assert switch_distances([0.0, 0.01, 0.05, 0.03], r, True, ref) == (pytest.approx([d1, d2, d3]), pytest.approx(d_imp))
    assert screen_coverage([0.0, 0.01], r, False, ref) == pytest.approx([c(d1), 0.0])
    assert screen_coverage([0.0, 0.01], r, True, Reference(imposter_px=0.0)) [-2:] == [0.0, 0.0]


@pytest.mark.parametrize("name", ["tower", "house"])
def test_each_switch_is_where_the_runtime_selection_switches(packs, exported, name):
    """Just inside / beyond each switch distance the runtime (no hysteresis) picks the level before /
    the level of that switch, for the reference view."""
    pack = load_pack(packs[name])
    ref = Reference()
    dist, d_imp = switch_distances([lv.error_max for lv in pack.levels], pack.radius, True, ref)
    levels = PackLevels(np.array([lv.error_max for lv in pack.levels]), pack.radius, True)
    view = ViewParams(np.zeros(3), ref.height_px, ref.fov_y_deg)
    lod = LodSettings(error_px=ref.error_px, imposter_px=ref.imposter_px)
    for level, d in enumerate(dist + [d_imp], start=1):
        before, after = select_levels(np.array([d * (1 - 1e-9), d * (1 + 1e-9)]), 1.0, levels, view, lod)
        if d <= d_imp:
            assert (before, after) == (level - 1, level)
    assert select_levels(np.array([d_imp * 1.001]), 1.0, levels, view, lod)[0] == len(pack.levels)
    stored = gt.read(exported[name][0])[0]
    root = stored["nodes"][stored["scenes"][0]["nodes"][0]]
    assert root["extras"]["MSFT_screencoverage"] == screen_coverage(levels.errors, pack.radius, True, ref)


def test_the_reference_flags_reach_the_file(packs, tmp_path):
    out = tmp_path / "t.glb"
    r = CliRunner().invoke(main, ["export", str(packs["tree"]), "-o", str(out), "--width-px", "640",
                                  "--height-px", "480", "--fov-y-deg", "40", "--error-px", "2",
                                  "--imposter-px", "8", "--json"])
    assert r.exit_code == 0, r.output
    ref = Reference(640, 480, 40.0, 2.0, 8.0)
    doc, _ = gt.read(out)
    assert doc["extras"]["instlod"]["reference"] == ref.to_json()
    pack = load_pack(packs["tree"])
    want = screen_coverage([lv.error_max for lv in pack.levels], pack.radius, True, ref)
    assert doc["nodes"][doc["scenes"][0]["nodes"][0]]["extras"]["MSFT_screencoverage"] == want
    assert json.loads(r.stdout)["screen_coverage"] == want


# --- the imposter -----------------------------------------------------------------------------

def test_the_imposter_quad_shows_the_side_view_where_the_view_projects(packs, exported):
    """The quad's corners project (docs/imposters.md's inverse) onto the edges of view 0's crop; its
    texture is that crop of the albedo atlas; its normal texture, turned back out of tangent space with
    glTF's rule (bitangent = cross(normal, tangent) * w), gives the atlas normals."""
    from PIL import Image  # noqa: PLC0415

    pack = load_pack(packs["house"])
    imp = pack.imposter
    doc, bufs = gt.read(exported["house"][0])
    mesh = next(m for m in doc["meshes"] if m["name"] == "house_imposter")
    prim = mesh["primitives"][0]
    pos = gt.accessor(doc, bufs, prim["attributes"]["POSITION"]).astype(np.float64)
    uv = gt.accessor(doc, bufs, prim["attributes"]["TEXCOORD_0"])
    n = gt.accessor(doc, bufs, prim["attributes"]["NORMAL"])[0].astype(np.float64)
    t = gt.accessor(doc, bufs, prim["attributes"]["TANGENT"])[0].astype(np.float64)
    r0, c0, r1, c1 = imp.alpha_bounds[0]
    row, col, _ = imp.project(0, pos)
    np.testing.assert_allclose(np.column_stack([row, col]),
                               [[r0 - 0.5, c0 - 0.5], [r0 - 0.5, c1 - 0.5], [r1 - 0.5, c1 - 0.5], [r1 - 0.5, c0 - 0.5]],
                               atol=1e-4)
    np.testing.assert_array_equal(uv, [[0, 0], [1, 0], [1, 1], [0, 1]])
    v0 = imp.views[0]
    assert n @ v0 > 0.98 and abs(n[1]) < 1e-6  # upright, facing the side view (elevation 10 degrees)
    tri = gt.accessor(doc, bufs, prim["indices"]).reshape(-1, 3)
    for a, b, c in tri:
        assert np.cross(pos[b] - pos[a], pos[c] - pos[a]) @ n > 0  # front faces toward the view
    mat = doc["materials"][prim["material"]]
    assert (mat["alphaMode"], mat["alphaCutoff"], mat["doubleSided"]) == ("MASK", 0.5, True)
    albedo = np.asarray(Image.open(io.BytesIO(gt.image_bytes(
        doc, bufs, doc["textures"][mat["pbrMetallicRoughness"]["baseColorTexture"]["index"]]["source"]))))
    np.testing.assert_array_equal(albedo, imp.albedo[0][r0:r1, c0:c1])
    enc = np.asarray(Image.open(io.BytesIO(gt.image_bytes(
        doc, bufs, doc["textures"][mat["normalTexture"]["index"]]["source"])))).astype(np.float64)
    ts = enc / 255.0 * 2.0 - 1.0
    bit = np.cross(n, t[:3]) * t[3]
    world = ts[..., :1] * t[:3] + ts[..., 1:2] * bit + ts[..., 2:] * n
    want = imp.normal[0][r0:r1, c0:c1]
    assert np.abs(world - want).max() < 2.5 / 255 * 2


def test_the_atlases_are_in_the_file_and_the_extras_describe_them(packs, exported):
    from PIL import Image  # noqa: PLC0415

    pack = load_pack(packs["tower"])
    imp = pack.imposter
    doc, bufs = gt.read(exported["tower"][0])
    extra = doc["nodes"][doc["scenes"][0]["nodes"][0]]["extras"]["instlod"]["imposter"]
    assert (extra["tile"], extra["rows"], extra["cols"]) == (16, 2, 8)
    assert extra["elevations_deg"] == [10.0, 45.0] and extra["azimuths_deg"][0] == 22.5
    assert extra["center"] == list(imp.center) and extra["half_extent"] == imp.half_extent
    assert extra["alpha_bounds"] == imp.alpha_bounds.tolist()
    img = {k: np.asarray(Image.open(io.BytesIO(gt.image_bytes(doc, bufs, i)))) for k, i in extra["images"].items()}
    np.testing.assert_array_equal(img["albedo"], imp.albedo_atlas)
    np.testing.assert_array_equal(img["normal"], imp.normal_atlas)
    depth = img["depth"].astype(np.float64)
    none = depth == 65535
    np.testing.assert_array_equal(none, ~np.isfinite(imp.depth_atlas))
    decoded = (depth / 65534 * 2 - 1) * imp.half_extent  # the documented decoding
    assert np.abs(decoded[~none] - imp.depth_atlas[~none]).max() <= imp.half_extent / 65534 + 1e-6


# --- .gltf with companions, and --compress ------------------------------------------------------

def test_a_gltf_output_writes_its_bin_and_images_beside_it_and_validates(packs, tmp_path):
    out = tmp_path / "sub" / "house.gltf"
    figures = export_pack(packs["house"], out)
    names = [Path(f).name for f in figures["files"]]
    assert names[-1] == "house.gltf" and "house.bin" in names  # the .gltf renamed into place last
    assert all(n.startswith("house_") and n.endswith(".png") for n in names if n not in ("house.gltf", "house.bin"))
    assert sorted(p.name for p in out.parent.iterdir()) == sorted(names)
    doc = json.loads(out.read_text())
    assert {im["uri"] for im in doc["images"]} == {n for n in names if n.endswith(".png")}
    rep = gt.validate(out)[0]
    assert gt.errors_of(rep) == [] and rep["issues"]["numWarnings"] == 0
    pack = load_pack(packs["house"])
    assert _trimesh_triangles(out) == {**{f"house_LOD{i}": lv.triangles for i, lv in enumerate(pack.levels)},
                                       "house_imposter": 2}


@pytest.mark.parametrize("name", ["tower", "house"] + [_name(r) for r in REAL if r.endswith("CesiumMilkTruck.glb")])
def test_compressed_exports_validate_and_decode_to_the_same_geometry(packs, exported, tmp_path, name):
    out = tmp_path / f"{name}.glb"
    figures = export_pack(packs[name], out, compress=True)
    doc, bufs = gt.read(out)
    assert "EXT_meshopt_compression" in doc["extensionsRequired"]
    rep = gt.validate(out)[0]
    assert gt.errors_of(rep) == [] and rep["issues"]["numWarnings"] == 0
    plain, pbufs = gt.read(exported[name][0])
    assert len(doc["accessors"]) == len(plain["accessors"])
    for i, (a, b) in enumerate(zip(doc["accessors"], plain["accessors"])):
        got, want = gt.accessor(doc, bufs, i), gt.accessor(plain, pbufs, i)
        if a["type"] == "SCALAR":  # triangles: the index codec may rotate one, never reorder or flip it
            got, want = got.reshape(-1, 3), want.reshape(-1, 3)
            assert np.logical_or.reduce([(got == np.roll(want, k, axis=1)).all(axis=1) for k in range(3)]).all()
        else:
            np.testing.assert_array_equal(got, want)
    assert figures["bytes"] < exported[name][1]["bytes"]


# --- scenes -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def demo_scene(packs, tmp_path_factory) -> Path:
    """assets/demo_scene.json (2,550 towers, trees and houses on terrain) with the test's packs."""
    d = tmp_path_factory.mktemp("demo_scene")
    doc = json.loads((ROOT / "assets" / "demo_scene.json").read_text())
    doc["packs"] = {k: str(packs[k]) for k in doc["packs"]}
    shutil.copytree(ROOT / "assets" / "demo", d / "demo")
    (d / "scene.json").write_text(json.dumps(doc))
    return d / "scene.json"


@pytest.mark.parametrize("instancing", [True, False])
def test_scene_export_holds_the_instances_render_json_counts_per_level(demo_scene, tmp_path, instancing):
    r = CliRunner().invoke(main, ["render", str(demo_scene), "-o", str(tmp_path / "f.png"), "--json"])
    assert r.exit_code == 0, r.output
    render = json.loads(r.stdout)
    out = tmp_path / "scene.glb"
    args = ["export", str(demo_scene), "-o", str(out), "--json"] + ([] if instancing else ["--no-instancing"])
    e = CliRunner().invoke(main, args)
    assert e.exit_code == 0, e.output
    figures = json.loads(e.stdout)
    assert figures["instances_per_level"] == render["instances_per_level"]
    assert figures["culled"] == render["culled"] and figures["instances"] == render["instances"]
    assert len(set(render["instances_per_level"][1:])) > 1 and render["instances_per_level"][-1] > 0
    # per (pack, level), counted in the file itself
    doc, bufs = gt.read(out)
    counted: dict[str, int] = {}
    for node in doc["nodes"]:
        name = node.get("name", "")
        if "mesh" in node and "extensions" in node:
            counted[name] = gt.accessor(doc, bufs, node["extensions"]["EXT_mesh_gpu_instancing"]["attributes"]["TRANSLATION"]).shape[0]
        elif "children" in node and name not in ("scene",):
            counted[name] = len(node["children"])
    want = {f"{p}_LOD{lv}" if lv < len(c) - 1 else f"{p}_imposter": n
            for p, c in figures["instances_per_pack_level"].items() for lv, n in enumerate(c) if n}
    assert counted == want
    assert ("EXT_mesh_gpu_instancing" in doc.get("extensionsRequired", [])) == instancing
    rep = gt.validate(out)[0]
    assert gt.errors_of(rep) == [] and rep["issues"]["numWarnings"] == 0


def test_scene_instances_stand_where_the_runtime_places_them(tmp_path):
    """Box scene (+Z up, yaw, scale, terrain): glTF world = U^T world, per instance and for the terrain;
    imposter quads turned to face the camera."""
    from instlod.runtime.lod import up_rotation  # noqa: PLC0415
    from instlod.runtime.scenefile import load_scene_file  # noqa: PLC0415

    scene = box_scene_file(tmp_path)
    out = tmp_path / "s.glb"
    figures = export_scene(scene, out)
    doc, bufs = gt.read(out)
    sf = load_scene_file(scene)
    levels = sf.scene.select(sf.camera, sf.lod)
    g_rot = up_rotation("+Z").T
    root = next(n for n in doc["nodes"] if n.get("name") == "scene")
    offset = np.array(root["translation"])
    pts = np.array([[0.3, 0.2, -0.1], [0.0, 1.0, 0.0]])
    for node in (doc["nodes"][i] for i in root["children"]):
        if node["name"] == "terrain":
            continue
        attrs = node["extensions"]["EXT_mesh_gpu_instancing"]["attributes"]
        t = gt.accessor(doc, bufs, attrs["TRANSLATION"]).astype(np.float64) + offset
        q = gt.accessor(doc, bufs, attrs["ROTATION"]).astype(np.float64)
        s = gt.accessor(doc, bufs, attrs["SCALE"]).astype(np.float64)
        x, y, z, w = q.T
        rot = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)
        level = 0 if node["name"].endswith("LOD0") else 1 if node["name"].endswith("LOD1") else 2
        want = []
        for g, lv in zip(sf.scene.groups, levels):
            idx = np.flatnonzero(lv == level)
            if level < 2:  # object points -> world (runtime) -> glTF
                world = g.positions[idx][:, None, :] + g.scales(idx)[:, None, None] * np.einsum(
                    "nij,kj->nki", g.rotations(idx, "+Z"), pts)
                want.append(world @ g_rot.T)
            else:
                want.append(g.positions[idx])
        if level < 2:
            got = t[:, None, :] + s[:, :1, None] * np.einsum("nij,kj->nki", rot, pts)
            np.testing.assert_allclose(got, np.concatenate(want), atol=1e-4)
        else:  # the quad faces the camera: its normal, turned into the world, points at it horizontally
            quad_n = np.array([math.sin(math.radians(22.5)), 0.0, math.cos(math.radians(22.5))])
            n_world = np.einsum("nij,j->ni", rot, quad_n) @ g_rot  # glTF -> world
            centre = (t @ g_rot) + s[:, :1] * np.einsum("nij,j->ni", rot, np.array([0.0, 0.5, 0.0])) @ g_rot
            to_cam = sf.camera.position - centre
            to_cam[:, 2] = 0.0
            to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
            assert (np.einsum("ij,ij->i", n_world, to_cam) > 0.9999).all() and len(t) > 0
    assert figures["instances_per_level"] == [int((np.concatenate(levels) == k).sum()) for k in range(3)]
    terrain = next(doc["nodes"][i] for i in root["children"] if doc["nodes"][i]["name"] == "terrain")
    tp = gt.accessor(doc, bufs, doc["meshes"][terrain["mesh"]]["primitives"][0]["attributes"]["POSITION"])
    world = (tp.astype(np.float64) + np.array(terrain["translation"]) + offset) @ g_rot
    assert world[:, 2].max() == 0.0 and world[:, 0].min() == -10.0 and world[:, 1].max() == 15.0
    cam = next(n for n in doc["nodes"] if "camera" in n)
    np.testing.assert_allclose(np.array(cam["translation"]) @ g_rot, sf.camera.position)


def test_a_pack_with_one_level_and_no_imposter_is_one_node_without_msft_lod(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    make_pack(tmp_path / "t.lodpack", [(v, np.array([[0, 1, 2]]))])
    export_pack(tmp_path / "t.lodpack", tmp_path / "t.glb")
    doc, _ = gt.read(tmp_path / "t.glb")
    assert len(doc["nodes"]) == 1 and "extensions" not in doc["nodes"][0] and "extensionsUsed" not in doc
    assert doc["nodes"][0]["extras"]["MSFT_screencoverage"] == [0.0]


def test_the_same_pack_gives_the_same_bytes(packs, tmp_path):
    export_pack(packs["tree"], tmp_path / "a.glb")
    export_pack(packs["tree"], tmp_path / "b.glb")
    assert (tmp_path / "a.glb").read_bytes() == (tmp_path / "b.glb").read_bytes()


# --- bad input, outputs ------------------------------------------------------------------------

def test_an_untrusted_pack_is_refused_by_the_reader_and_nothing_is_written(tmp_path):
    for name in ("meshopt_stream_corrupt", "index_out_of_range", "positions_nan", "meshopt_decodes_over_limit"):
        out = tmp_path / f"{name}.glb"
        r = CliRunner().invoke(main, ["export", str(ROOT / "tests" / "corpus" / f"{name}.lodpack"), "-o", str(out)])
        assert r.exit_code == 5, r.output
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("instlod: error: ") and f"{name}.lodpack" in lines[0]
        assert list(tmp_path.iterdir()) == []


def test_a_scene_with_a_missing_pack_is_one_line_and_exit_4(tmp_path):
    scene = box_scene_file(tmp_path)
    (tmp_path / "box.lodpack").unlink()
    r = CliRunner().invoke(main, ["export", str(scene), "-o", str(tmp_path / "out" / "s.glb")])
    assert r.exit_code == 4
    assert r.stderr.strip() == f"instlod: error: {scene}: packs.box: {tmp_path / 'box.lodpack'} does not exist"
    assert not (tmp_path / "out").exists()


def test_output_into_a_missing_folder_creates_it(packs, tmp_path):
    out = tmp_path / "a" / "b" / "t.glb"
    r = CliRunner().invoke(main, ["export", str(packs["tree"]), "-o", str(out), "-q"])
    assert r.exit_code == 0, r.output
    assert out.exists() and sorted(p.name for p in out.parent.iterdir()) == ["t.glb"]


@pytest.mark.parametrize("args, code, words", [
    (["x.lodpack", "-o", "t.obj"], 2, "the output must end in .glb or .gltf"),
    (["x.obj", "-o", "t.glb"], 2, "expected a pack (.lodpack) or a scene file (.json)"),
    (["missing.lodpack", "-o", "t.glb"], 5, "missing.lodpack: cannot read"),
    (["missing.json", "-o", "t.glb"], 4, "missing.json: no such scene file"),
])
def test_usage_and_input_errors(tmp_path, monkeypatch, args, code, words):
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(main, ["export", *args])
    assert r.exit_code == code and words in r.output
    assert not (tmp_path / "t.glb").exists()


def test_an_output_that_cannot_be_written_is_exit_3_before_the_work(packs, tmp_path):
    (tmp_path / "file").write_text("x")
    r = CliRunner().invoke(main, ["export", str(packs["tree"]), "-o", str(tmp_path / "file" / "t.glb")])
    assert r.exit_code == 3 and "cannot write the glTF" in r.output


def test_a_write_that_fails_leaves_nothing_half_written(packs, tmp_path, monkeypatch):
    """The companions and the .gltf go to temporary files first; a failure before the renames removes
    them all, and an existing output stays as it was; a full disk is said as such (OutputError, exit 3)."""
    import os  # noqa: PLC0415

    from instlod.runtime.errors import OutputError  # noqa: PLC0415

    out = tmp_path / "h.gltf"
    out.write_text("old")
    real = os.fsync
    calls = []

    def failing(fd):
        calls.append(fd)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        return real(fd)

    monkeypatch.setattr(os, "fsync", failing)
    with pytest.raises(OutputError, match=r"h\.gltf: cannot write the glTF \(the disk is full\)"):
        export_pack(packs["house"], out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.gltf"] and out.read_text() == "old"


def test_export_json_document(packs, tmp_path):
    r = CliRunner().invoke(main, ["export", str(packs["house"]), "-o", str(tmp_path / "h.glb"), "--json"])
    doc = json.loads(r.stdout)
    assert doc["schema_version"] == 1 and set(doc) >= {"input", "output", "files", "bytes", "levels",
                                                       "screen_coverage", "reference", "compress", "seconds"}
    assert doc["bytes"] == (tmp_path / "h.glb").stat().st_size


def test_an_imposter_of_a_written_pack_is_its_quad(tmp_path):
    """A pack written directly (packs.make_pack): one level and an imposter -> MSFT_lod lists the quad."""
    v = np.array([[-0.5, 0, 0], [0.5, 0, 0], [0, 1, 0]], np.float32)
    alpha = np.zeros((8, 8), np.uint8)
    alpha[2:6, 3:5] = 255
    make_pack(tmp_path / "t.lodpack", [(v, np.array([[0, 1, 2]]))],
              imposter=imposter_entry((0.0, 0.5, 0.0), 0.7, alpha))
    export_pack(tmp_path / "t.lodpack", tmp_path / "t.glb")
    doc, bufs = gt.read(tmp_path / "t.glb")
    root = doc["nodes"][doc["scenes"][0]["nodes"][0]]
    quad = doc["nodes"][root["extensions"]["MSFT_lod"]["ids"][0]]
    assert doc["meshes"][quad["mesh"]]["name"] == "t_imposter"
    extra = root["extras"]["instlod"]["imposter"]
    assert extra["quad"]["crop"] == [2, 3, 6, 5]


def test_a_version_1_1_pack_exports_as_well(tmp_path):
    """The v1.1 golden pack (raw arrays, an imposter) exports and validates like a 1.4 one."""
    src = ROOT / "tests" / "golden" / "v1.1-box.lodpack"
    out = tmp_path / "box.glb"
    figures = export_pack(src, out)
    assert figures["levels"] == [12, 2] and load_pack(src).version == (1, 1)
    assert gt.errors_of(gt.validate(out)[0]) == []
    assert _trimesh_triangles(out) == {"v1.1-box_LOD0": 12, "v1.1-box_imposter": 2}


# --- partial packs (format 1.3: a pack baked for one scene) ------------------------------------

def test_a_partial_pack_exports_the_levels_it_holds_where_the_runtime_draws_them(tmp_path):
    """A partial pack holding LOD1 and the imposter of three levels: MSFT_lod chains LOD1 and the quad;
    LOD1 is drawn from any size down to where the full chain's LOD2 takes over (the runtime draws the
    nearest finer level held, else the coarser: LOD0 -> LOD1, LOD2 -> LOD1)."""
    from packs import box_pack  # noqa: PLC0415

    from instlod.export.packs import chain_coverage  # noqa: PLC0415

    box_pack(tmp_path / "p.lodpack", n_levels=3, errors=[0.0, 0.01, 0.05], imposter=True, held=[1])
    pack = load_pack(tmp_path / "p.lodpack")
    assert pack.held_levels == [1] and pack.version == (1, 3)
    out = tmp_path / "p.glb"
    figures = export_pack(tmp_path / "p.lodpack", out)
    assert figures["levels"] == [pack.levels[1].triangles, 2]
    full = screen_coverage([0.0, 0.01, 0.05], pack.radius, True, Reference())
    assert figures["screen_coverage"] == chain_coverage(full, [1, 3]) == [full[2], 0.0]
    doc, _ = gt.read(out)
    root = doc["nodes"][doc["scenes"][0]["nodes"][0]]
    assert doc["meshes"][root["mesh"]]["name"] == "p_LOD1"
    assert [doc["meshes"][doc["nodes"][i]["mesh"]]["name"] for i in root["extensions"]["MSFT_lod"]["ids"]] == ["p_imposter"]
    extra = root["extras"]["instlod"]
    assert extra["partial"] == {"scene": "scene.json", "levels_held": [1], "chain": [1, "imposter"]}
    assert [lv["held"] for lv in extra["levels"]] == [False, True, False]
    rep = gt.validate(out)[0]
    assert gt.errors_of(rep) == [] and rep["issues"]["numWarnings"] == 0
    assert _trimesh_triangles(out) == {"p_LOD1": 12, "p_imposter": 2}


def test_chain_coverage_of_held_levels():
    from instlod.export.packs import chain_coverage  # noqa: PLC0415

    full = [0.5, 0.2, 0.1, 0.0]  # LOD0..LOD2, the imposter
    assert chain_coverage(full, [0, 1, 2, 3]) == full
    assert chain_coverage(full, [0, 2]) == [0.2, 0.0]
    assert chain_coverage(full, [2, 3]) == [0.1, 0.0]
    assert chain_coverage(full, [3]) == [0.0]


def test_a_scene_of_partial_packs_exports_what_render_draws(tmp_path):
    """The box scene (480 x 320) with its pack replaced by a partial one holding LOD1 and the imposter:
    instances that select LOD0 are exported at LOD1 (no finer level held: the nearest coarser), as
    render draws them (its plan_misses and per-level counts)."""
    from packs import box_pack  # noqa: PLC0415

    scene = box_scene_file(tmp_path)
    doc = json.loads(scene.read_text())
    doc["camera"].update(width=480, height=320)
    scene.write_text(json.dumps(doc))
    full = json.loads(CliRunner().invoke(main, ["render", str(scene), "-o", str(tmp_path / "a.png"), "--json"]).stdout)
    per = full["instances_per_level"]
    assert per[0] > 0 and per[1] > 0 and full["plan_misses"] == 0
    box_pack(tmp_path / "box.lodpack", n_levels=2, errors=[0.0, 0.05], imposter=True, held=[1])
    r = CliRunner().invoke(main, ["render", str(scene), "-o", str(tmp_path / "b.png"), "--json"])
    assert r.exit_code == 0, r.output
    render = json.loads(r.stdout)
    e = CliRunner().invoke(main, ["export", str(scene), "-o", str(tmp_path / "s.glb"), "--json"])
    assert e.exit_code == 0, e.output
    figures = json.loads(e.stdout)
    assert figures["plan_misses"] == render["plan_misses"] == per[0]
    assert figures["instances_per_level"] == render["instances_per_level"] == [0, per[0] + per[1], per[2]]
    gdoc, _ = gt.read(tmp_path / "s.glb")
    assert "box_LOD0" not in {m["name"] for m in gdoc["meshes"]} and "box_LOD1" in {m["name"] for m in gdoc["meshes"]}
    assert gdoc["extras"]["instlod"]["plan_misses"] == per[0]
    rep = gt.validate(tmp_path / "s.glb")[0]
    assert gt.errors_of(rep) == [] and rep["issues"]["numWarnings"] == 0


def test_export_reads_within_the_limits(tmp_path):
    """--limit reaches the reader of a pack and of a scene file: one line, exit 5 / 4, nothing written."""
    scene = box_scene_file(tmp_path)
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["export", str(tmp_path / "box.lodpack"), "-o", str(out / "b.glb"),
                                  "--limit", "blob-bytes=64"])
    assert r.exit_code == 5, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--limit blob-bytes=N raises it" in lines[0]
    r = CliRunner().invoke(main, ["export", str(scene), "-o", str(out / "s.glb"), "--limit", "instances=4"])
    assert r.exit_code == 4, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--limit instances=N raises it" in lines[0]
    assert not out.exists()
