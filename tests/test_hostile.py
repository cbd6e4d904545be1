"""Issue 14, untrusted input for real: a hostile corpus of every class the issue lists, made at test time
(``tests/hostile.py``: tiny files that claim to be huge, block, loop or lie), each case run as the
``instlod`` command in its own process group.  Every case asserts: exactly one line naming the file
and the problem, the exit code of docs/cli.md, a peak memory (the whole process group) under 1 GB, an
end within 60 s (a hard time-out: no hang), nothing written outside the output (nor in ``TMPDIR`` or
``HOME``), and nothing half-written (no temporary file, no partial pack; every pack left opens whole).

Classes, in the issue's order: 1 a file that hangs or exhausts a batch; 2 declared sizes (pixels,
triangles after flattening, inflated bytes); 3 cache keys that miss what the loader reads; 4
tracebacks instead of one line (sources, outputs, scene files); 5 packs that open but choke later
code; 6 instances past what the tracer holds; 7 the minor ones (stale temporary files, two bakes into
one pack, textures that fail to load, a full disk in a batch, a read-only cached output).
"""
from __future__ import annotations

import errno
import json
import os
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

import hostile as H

from instlod.runtime.pack import load_pack

#: Fast bakes of the tiny boxes: LOD0 only (no level warnings), no imposter.
NO_IMP = ["--no-imposter", "--error-samples", "500", "--ratios", ""]


class World:
    """``in/`` (the inputs, the command's working folder), ``out/`` (the only place a run may write),
    ``sb/`` (the run's ``TMPDIR`` and ``HOME``, which must stay empty)."""

    def __init__(self, root: Path):
        self.root, self.inp, self.out, self.sb = root, root / "in", root / "out", root / "sb"
        self.inp.mkdir()
        (self.sb / "tmp").mkdir(parents=True)
        (self.sb / "home").mkdir()

    def run(self, *args, allow: tuple[str, ...] = ("out",), whole: bool = True, **kw) -> H.Run:
        before = H.snapshot(self.root)
        r = H.run(*args, cwd=self.inp, sandbox=self.sb, **kw)
        touched = H.changed(before, H.snapshot(self.root))
        outside = sorted(p for p in touched if not any(p == a or p.startswith(a + "/") for a in allow))
        assert outside == [], f"written outside the output: {outside}"
        assert "Traceback" not in r.stderr, r.stderr
        assert r.peak_bytes < H.PEAK_BYTES, f"peak memory {r.peak_bytes / 1e6:.0f} MB"
        if whole:
            self.check_whole()
        return r

    def check_whole(self) -> None:
        """Nothing half-written under out/: no temporary or partial file, no lock, every pack opens and
        reads whole."""
        if not self.out.exists():
            return
        for p in self.out.rglob("*"):
            assert not re.search(r"\.tmp-[a-z0-9_]{8}$", p.name) and not p.name.endswith((".partial", ".lock")), p
            assert not p.name.startswith("work-"), p
            if p.suffix == ".lodpack":
                pack = load_pack(p)
                for name in pack.manifest["blobs"]:
                    pack.blob(name)

    def refused(self, r: H.Run, code: int, message: str) -> None:
        """The run failed with exactly ``instlod: error: MESSAGE`` and wrote nothing."""
        assert r.lines == [f"instlod: error: {message}"], r.stderr
        assert r.code == code, (r.code, r.stderr)
        assert not self.out.exists() or not any(self.out.iterdir()), sorted(self.out.rglob("*"))

    def batch(self, *inputs, args=(), **kw) -> tuple[H.Run, dict]:
        """A quiet batch into out/ with --json: (the run, {source name: record})."""
        r = self.run("bake", *inputs, "-o", "../out/", "-q", "--json", *NO_IMP, *args, **kw)
        doc = json.loads(r.stdout)
        return r, {Path(a["source"]).name: a for a in doc["assets"]}


@pytest.fixture
def w(tmp_path) -> World:
    return World(tmp_path)


def _fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


# ----------------------------------------------------------------------------------------------
# 1. One file cannot hang or exhaust a batch
# ----------------------------------------------------------------------------------------------

class TestOneFileCannotHangOrExhaustABatch:
    """The batch computes every cache key in its own process: it must never open a FIFO or a device,
    nor follow a symbolic link loop; each such file fails alone, and the others bake."""

    @pytest.mark.parametrize("name,make,problem", [
        ("x.glb", lambda p: _fifo(p), "is not a regular file (a FIFO)"),
        ("z.glb", lambda p: p.symlink_to("/dev/zero"), "is not a regular file (a character device)"),
        ("loop.glb", lambda p: (p.symlink_to(p.with_name("loop.lnk")), p.with_name("loop.lnk").symlink_to(p)),
         "is a symbolic link loop"),
        ("gone.obj", lambda p: p.symlink_to(p.with_name("nowhere.obj")), "no such file (a broken symbolic link)"),
    ])
    def test_a_file_that_is_no_regular_file_fails_alone_in_a_folder(self, w, name, make, problem):
        (w.inp / "src").mkdir()
        H.write_obj(w.inp / "src" / "ok.obj")
        make(w.inp / "src" / name)
        r, recs = w.batch("src")
        assert r.code == 6 and r.lines == []
        assert recs["ok.obj"]["status"] == "ok"
        failed = [a for a in recs.values() if a["status"] == "failed"]
        assert [a["error"] for a in failed] == [f"src/{name}: {problem}"] * len(failed)
        assert name in recs
        assert sorted(p.name for p in w.out.iterdir()) == [".instlod-cache", "ok.lodpack"]

    def test_a_symlink_to_a_regular_file_is_a_source_and_its_size_counts(self, w):
        (w.inp / "src").mkdir()
        H.write_obj(w.inp / "real.obj")
        (w.inp / "src" / "link.obj").symlink_to(w.inp / "real.obj")
        r, recs = w.batch("src")
        assert r.code == 0 and recs["link.obj"]["status"] == "ok"
        r, recs = w.batch("src", args=["--limit", "source-bytes=100"])
        assert recs["link.obj"]["status"] == "failed"
        size = (w.inp / "real.obj").stat().st_size
        assert recs["link.obj"]["error"] == (f"src/link.obj: is {size:,} bytes, over the limit of 100 "
                                             f"(--limit source-bytes=N raises it)")

    def test_a_reference_that_is_a_fifo_fails_its_asset_alone(self, w):
        H.write_obj(w.inp / "ok.obj")
        doc = H.gltf([H.box()], [{"mesh": 0}])
        doc["buffers"][0]["uri"] = "a.bin"
        H.write_json(w.inp / "a.gltf", doc)
        _fifo(w.inp / "a.bin")
        r, recs = w.batch("ok.obj", "a.gltf")
        assert r.code == 6 and recs["ok.obj"]["status"] == "ok"
        assert recs["a.gltf"]["error"] == "a.gltf: references 'a.bin', which is not a regular file (a FIFO)"

    @pytest.mark.parametrize("make,problem", [
        (lambda p: _fifo(p), "is not a regular file (a FIFO)"),
        (lambda p: p.symlink_to("/dev/zero"), "is not a regular file (a character device)"),
        (lambda p: p.symlink_to(p), "is a symbolic link loop"),
    ])
    def test_a_single_bake_refuses_each_in_one_line(self, w, make, problem):
        make(w.inp / "x.glb")
        w.refused(w.run("bake", "x.glb", "-o", "../out/x.lodpack", *NO_IMP), 4, f"x.glb: {problem}")

    def test_a_bake_past_its_timeout_is_stopped_and_fails(self, w):
        from meshes import uv_sphere, write_obj  # noqa: PLC0415

        write_obj(w.inp / "a.obj", *uv_sphere(64, 128))  # 16k triangles: a bake of a second or so
        r, recs = w.batch("a.obj", args=["--timeout", "0.05", "--ratios", "0.5"])
        assert r.code == 6
        assert recs["a.obj"]["error"] == "a.obj: the bake took longer than 0.05 s and was stopped"

    def test_an_asset_that_explodes_fails_alone_within_max_memory(self, w):
        """A 13,000 x 13,000 texture let through by a raised pixel limit needs 676 MB to decode: past the
        1 GiB address space its bake may use it fails alone, in one line, and the other asset bakes."""
        H.write_obj(w.inp / "small.obj")
        H.textured_obj(w.inp / "big", H.png(13_000, 13_000))
        r, recs = w.batch("small.obj", "big/m.obj", args=["--limit", "pixels=200000000", "--max-memory", "1GiB"])
        assert r.code == 6 and recs["small.obj"]["status"] == "ok"
        assert recs["m.obj"]["error"] == ("big/m.obj: out of memory while baking (more than the 1 GiB a bake may "
                                          "use: --max-memory raises it)")


# ----------------------------------------------------------------------------------------------
# 2. Declared sizes are bounded before anything is allocated
# ----------------------------------------------------------------------------------------------

PIXELS_OVER = "169,000,000 pixels, over the limit of 16,777,216 (--limit pixels=N raises it)"


class TestDeclaredSizesAreBoundedBeforeAllocating:
    def test_a_13000_px_png_named_by_an_mtl_is_refused_before_decoding(self, w):
        src = H.textured_obj(w.inp, H.png(13_000, 13_000), map_name="big.png")
        assert (w.inp / "big.png").stat().st_size < 100_000
        r = w.run("bake", src.name, "-o", "../out/m.lodpack", *NO_IMP)
        w.refused(r, 4, f"m.obj: texture 'big.png' has 13000 x 13000 = {PIXELS_OVER}")

    def test_a_13000_px_png_embedded_in_a_gltf_is_refused_before_decoding(self, w):
        import base64  # noqa: PLC0415

        uri = "data:image/png;base64," + base64.b64encode(H.png(13_000, 13_000)).decode()
        doc = H.gltf([H.box()], [{"mesh": 0}], images=[{"uri": uri}], uvs=True,
                     materials=[{"name": "skin", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}])
        H.write_json(w.inp / "a.gltf", doc)
        r = w.run("bake", "a.gltf", "-o", "../out/a.lodpack", *NO_IMP)
        w.refused(r, 4, f"a.gltf: the texture of material 'skin' has 13000 x 13000 = {PIXELS_OVER}")

    def test_a_gltf_placing_one_mesh_at_20000_nodes_is_refused_before_expanding(self, w):
        mesh = H.grid_mesh(32)  # 2,048 triangles
        nodes = [{"children": list(range(1, 20_001))}] + [{"mesh": 0, "translation": [float(i), 0.0, 0.0]}
                                                          for i in range(20_000)]
        H.write_json(w.inp / "city.gltf", H.gltf([mesh], nodes, scene_roots=[0]))
        assert (w.inp / "city.gltf").stat().st_size < 2 << 20
        r = w.run("bake", "city.gltf", "-o", "../out/city.lodpack", *NO_IMP)
        w.refused(r, 4, "city.gltf: its 20,001 nodes place 40,960,000 triangles, over the limit of 10,000,000 "
                        "(--limit triangles=N raises it)")

    def test_the_triangle_limit_counts_placements_and_its_flag_raises_it(self, w):
        nodes = [{"mesh": 0, "translation": [3.0 * i, 0.0, 0.0]} for i in range(20)]
        H.write_json(w.inp / "row.gltf", H.gltf([H.box()], nodes))
        r = w.run("bake", "row.gltf", "-o", "../out/row.lodpack", *NO_IMP, "--limit", "triangles=100")
        w.refused(r, 4, "row.gltf: its 20 nodes place 240 triangles, over the limit of 100 "
                        "(--limit triangles=N raises it)")
        r = w.run("bake", "row.gltf", "-o", "../out/row.lodpack", *NO_IMP, "--limit", "triangles=240")
        assert r.code == 0 and load_pack(w.out / "row.lodpack").levels[0].triangles == 240

    def test_a_source_and_its_references_are_read_within_source_bytes(self, w):
        doc = H.gltf([H.grid_mesh(8)], [{"mesh": 0}])
        (w.inp / "a.bin").write_bytes(base64_buffer(doc))
        doc["buffers"][0]["uri"] = "a.bin"
        H.write_json(w.inp / "a.gltf", doc)
        size, both = (w.inp / "a.gltf").stat().st_size, sum(p.stat().st_size for p in w.inp.iterdir())
        r = w.run("bake", "a.gltf", "-o", "../out/a.lodpack", *NO_IMP, "--limit", f"source-bytes={size + 10}")
        w.refused(r, 4, f"a.gltf: it and the files it references take {both:,} bytes, over the limit of "
                        f"{size + 10:,} (--limit source-bytes=N raises it)")

    def test_a_2_mb_pack_whose_texture_inflates_to_1_gib_is_refused_from_its_manifest(self, w):
        base = H.corpus().base_pack(w.root / "base.lodpack")
        (w.root / "base.lodpack").unlink()
        bomb = H.zeros_bomb(1 << 30)
        assert len(bomb) < 8 << 20
        data = H.pack_with_blob(base, "textures/0", bomb, shape=[16384, 16384, 4])
        (w.inp / "bomb.lodpack").write_bytes(data)
        r = w.run("info", "bomb.lodpack", "--json")
        w.refused(r, 5, "bomb.lodpack: blob 'textures/0' exceeds the limit of one blob: it inflates to "
                        "1,073,741,824 bytes, over the limit of 268,435,456 (--limit blob-bytes=N raises it)")
        H.write_json(w.inp / "scene.json", H.scene_doc("bomb.lodpack"))
        r = w.run("render", "scene.json", "-o", "../out/f.png")
        w.refused(r, 4, "scene.json: packs.box: bomb.lodpack: blob 'textures/0' exceeds the limit of one blob: it "
                        "inflates to 1,073,741,824 bytes, over the limit of 268,435,456 (--limit blob-bytes=N raises it)")

    def test_a_pack_with_a_3_gib_imposter_is_refused_from_its_manifest(self, w):
        base = H.corpus().base_pack(w.root / "base.lodpack")
        (w.root / "base.lodpack").unlink()
        t = 7094  # 16 views of 7094 px: a 3.0 GiB albedo atlas

        def entry(m):
            m["imposter"] = {"version": 1, "tile": t, "elevations_deg": [10.0, 45.0],
                             "azimuths_deg": [22.5 + 45 * k for k in range(8)], "center": [0.0, 0.0, 0.0],
                             "half_extent": 1.0, "alpha_bounds": [[0, 0, t, t]] * 16,
                             "blobs": {"albedo": "imposter/albedo", "normal": "textures/0", "depth": "textures/0"}}
        data = H.pack_with_blob(base, "imposter/albedo", H.zeros_bomb(1 << 20), shape=[2 * t, 8 * t, 4],
                                manifest_edit=entry)
        (w.inp / "imp.lodpack").write_bytes(data)
        r = w.run("info", "imp.lodpack")
        w.refused(r, 5, f"imp.lodpack: blob 'imposter/albedo' exceeds the limit of one blob: it inflates to "
                        f"{2 * t * 8 * t * 4:,} bytes, over the limit of 268,435,456 (--limit blob-bytes=N raises it)")

    def test_the_inflated_bytes_of_a_whole_pack_are_bounded_and_the_flags_parse(self, w):
        data = H.corpus().DEFECTS["pack_over_pack_limit"][2](H.corpus().base_pack(w.root / "b.lodpack"))
        (w.root / "b.lodpack").unlink()
        (w.inp / "many.lodpack").write_bytes(data)
        total = sum(b["raw_nbytes"] for b in H.corpus().split(data)[1]["blobs"].values())
        assert total > 5 * (250 << 20)
        r = w.run("info", "many.lodpack")
        w.refused(r, 5, f"many.lodpack: its blobs exceed the limit of one pack: they inflate to {total:,} bytes, "
                        f"over the limit of 1,073,741,824 (--limit pack-bytes=N raises it)")
        r = w.run("info", "many.lodpack", "--limit", "pack-bytes=2GiB")
        assert r.code == 0 and "many.lodpack: instlod-pack 1.1" in r.stdout
        r = w.run("info", "many.lodpack", "--limit", "colours=3")
        assert r.code == 2 and "Invalid value for '--limit': expected NAME=VALUE with NAME one of pixels" in r.stderr


# ----------------------------------------------------------------------------------------------
# 3. Cache keys cover exactly what the loader reads
# ----------------------------------------------------------------------------------------------

def _texture_colour(pack_path: Path) -> tuple:
    pack = load_pack(pack_path)
    tex = [m.base_color_texture for m in pack.materials if m.texture_blob is not None][0]
    return tuple(int(x) for x in tex[0, 0, :3])


class TestCacheKeysCoverWhatTheLoaderReads:
    def test_a_plys_texture_file_is_keyed_and_a_change_rebakes(self, w):
        (w.inp / "src").mkdir()
        H.textured_ply(w.inp / "src" / "a.ply", "tex.png")
        (w.inp / "src" / "tex.png").write_bytes(H.png(2, 2, (255, 0, 0)))
        r, recs = w.batch("src")
        assert r.code == 0 and recs["a.ply"]["status"] == "ok"
        assert _texture_colour(w.out / "a.lodpack") == (255, 0, 0)
        (w.inp / "src" / "tex.png").write_bytes(H.png(2, 2, (0, 0, 255)))
        r, recs = w.batch("src")
        assert recs["a.ply"]["status"] == "ok" and recs["a.ply"]["reason"] == "tex.png changed"
        assert _texture_colour(w.out / "a.lodpack") == (0, 0, 255)

    def test_an_mtllib_in_a_comment_is_neither_baked_nor_keyed(self, w):
        (w.inp / "src").mkdir()
        v, f = H.box()
        (w.inp / "src" / "m.obj").write_text(H.obj_text(v, f, head="# see mtllib b.mtl\nmtllib a.mtl\nusemtl paint\n"))
        (w.inp / "src" / "a.mtl").write_text("newmtl paint\nKd 1 0 0\n")
        (w.inp / "src" / "b.mtl").write_text("newmtl paint\nKd 0 0 1\n")
        r, recs = w.batch("src")
        assert r.code == 0
        assert load_pack(w.out / "m.lodpack").materials[0].base_color_factor == (1.0, 0.0, 0.0, 1.0)
        (w.inp / "src" / "b.mtl").write_text("newmtl paint\nKd 0 1 0\n")
        r, recs = w.batch("src")
        assert recs["m.obj"]["status"] == "cached"
        (w.inp / "src" / "a.mtl").write_text("newmtl paint\nKd 0 1 0\n")
        r, recs = w.batch("src")
        assert recs["m.obj"]["status"] == "ok" and recs["m.obj"]["reason"] == "a.mtl changed"
        assert load_pack(w.out / "m.lodpack").materials[0].base_color_factor == (0.0, 1.0, 0.0, 1.0)

    def test_every_library_of_an_mtllib_statement_is_read(self, tmp_path):
        from instlod.bake.load import load_mesh  # noqa: PLC0415

        v, f = H.box()
        faces = "\n".join(["usemtl red"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f[:6]]
                          + ["usemtl blue"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f[6:]])
        (tmp_path / "m.obj").write_text("mtllib a.mtl b.mtl\n" + H.obj_text(v, []) + faces + "\n")
        (tmp_path / "a.mtl").write_text("newmtl red\nKd 1 0 0\n")
        (tmp_path / "b.mtl").write_text("newmtl blue\nKd 0 0 1\n")
        colours = sorted(m.base_color_factor for m in load_mesh(tmp_path / "m.obj").materials)
        assert colours == [(0.0, 0.0, 1.0, 1.0), (1.0, 0.0, 0.0, 1.0)]

    @pytest.mark.parametrize("kind", ["obj", "gltf", "ply"])
    def test_the_key_lists_exactly_the_files_the_loader_opens(self, tmp_path, monkeypatch, kind):
        from instlod.bake import cache, sources  # noqa: PLC0415
        from instlod.bake.load import load_mesh  # noqa: PLC0415

        (tmp_path / "tex").mkdir()
        (tmp_path / "tex" / "a.png").write_bytes(H.png(2, 2))
        (tmp_path / "unrelated.png").write_bytes(H.png(2, 2))
        if kind == "obj":
            src = H.textured_obj(tmp_path, None, head="# mtllib unrelated.mtl\n", map_name="tex/a.png",
                                 mtl="newmtl skin\nmap_Kd -s 1 1 1 {map}\nmap_bump unrelated.png\n")
            (tmp_path / "unrelated.mtl").write_text("newmtl x\n")
        elif kind == "gltf":
            doc = H.gltf([H.box()], [{"mesh": 0}], images=[{"uri": "tex/a.png"}], uvs=True,
                         materials=[{"name": "skin", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}])
            (tmp_path / "a.bin").write_bytes(base64_buffer(doc))
            doc["buffers"][0]["uri"] = "a.bin"
            src = H.write_json(tmp_path / "a.gltf", doc)
        else:
            src = H.textured_ply(tmp_path / "a.ply", "tex/a.png")
        opened = []
        real = sources.read_file
        monkeypatch.setattr(sources, "read_file", lambda path, *a, **k: opened.append(Path(path).resolve()) or real(path, *a, **k))
        mesh = load_mesh(src)
        assert any(m.texture is not None for m in mesh.materials)
        keyed = {tmp_path.resolve() / name for name, digest in cache.compute_key(src, {}).files}
        assert set(opened) == keyed


def base64_buffer(doc: dict) -> bytes:
    import base64  # noqa: PLC0415

    return base64.b64decode(doc["buffers"][0]["uri"].split("base64,", 1)[1])


# ----------------------------------------------------------------------------------------------
# 4. Bad input is one line (exit 4), never a traceback
# ----------------------------------------------------------------------------------------------

def _gltf_with(edit) -> dict:
    doc = H.gltf([H.box()], [{"mesh": 0, "name": "n"}])
    edit(doc)
    return doc


def _raw_gltf(text: str):
    return lambda folder: (folder / "a.gltf").write_text(text)


def _doc(edit):
    return lambda folder: H.write_json(folder / "a.gltf", _gltf_with(edit))


def _obj(text: str | bytes, name: str = "a.obj"):
    def make(folder):
        (folder / name).write_bytes(text if isinstance(text, bytes) else text.encode())
    return make


def _vec2(doc):
    doc["accessors"][0]["type"] = "VEC2"


_BOX_V, _BOX_F = H.box()
SOURCE_CASES = {
    "gltf_buffers_is_a_number": (_doc(lambda d: d.update(buffers=5)), "a.gltf",
                                 "glTF 'buffers' must be a list of objects, not 5"),
    "gltf_deep_json": (_raw_gltf('{"asset": {"version": "2.0"}, "x": ' + "[" * 100_000 + "]" * 100_000 + "}"),
                       "a.gltf", "glTF JSON is malformed (nested too deeply)"),
    "gltf_position_vec2": (_doc(_vec2), "a.gltf", "glTF meshes[0].primitives[0]: POSITION must be a VEC3 accessor, not VEC2"),
    "gltf_matrix_1e300": (_doc(lambda d: d["nodes"][0].update(matrix=[1e300, 0, 0, 0, 0, 1e300, 0, 0, 0, 0, 1e300, 0,
                                                                      0, 0, 0, 1])),
                          "a.gltf", "glTF nodes[0].matrix has entries up to 1e+300; at most 1e+29 is supported"),
    "gltf_node_cycle": (_doc(lambda d: d.update(nodes=[{"mesh": 0, "children": [1]}, {"children": [0]}])),
                        "a.gltf", "glTF scene root node 0 is also a child of node 1: node hierarchies must be trees"),
    "gltf_shared_child": (_doc(lambda d: d.update(nodes=[{"children": [2]}, {"children": [2]}, {"mesh": 0}],
                                                  scenes=[{"nodes": [0, 1]}])),
                          "a.gltf", "glTF node 2 has two parents (nodes 0 and 1): node hierarchies must be trees"),
    "gltf_index_out_of_range": (_doc(lambda d: d["nodes"][0].update(mesh=7)), "a.gltf",
                                "glTF nodes[0].mesh must be an index into meshes (0 to 0), not 7"),
    "obj_vertex_1e39": (_obj(H.obj_text(_BOX_V * 1e39, _BOX_F)), "a.obj",
                        "vertex coordinates reach 1e+39 (after node transforms); at most 1e+29 is supported "
                        "(positions are stored as float32)"),
    "obj_vertex_1e300": (_obj(H.obj_text(_BOX_V * 1e300, _BOX_F)), "a.obj",
                         "vertex coordinates reach 1e+300 (after node transforms); at most 1e+29 is supported "
                         "(positions are stored as float32)"),
    "obj_1e-6_triangle_at_1e7": (_obj(H.obj_text(np.array([[0, 0, 0], [1e-6, 0, 0], [0, 1e-6, 0]]) + 1e7, [[0, 1, 2]])),
                                 "a.obj", "the mesh is 1.41e-06 units across at 1e+07 units from the origin: its "
                                          "triangles have no area once stored as float32 (move it nearer the origin)"),
    "ply_header_claims_a_billion_vertices": (
        _obj("ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\nproperty float x\nproperty float y\n"
             "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n" + "\0" * 64,
             "a.ply"),
        "a.ply", "truncated PLY: its header declares 1,000,000,000 'vertex', 1 'face' elements (at least "
                 "12,000,000,005 bytes), the file has 64 after the header"),
}


class TestBadInputIsOneLineNeverATraceback:
    @pytest.mark.parametrize("case", sorted(SOURCE_CASES))
    def test_a_hostile_source_is_refused_in_one_line_exit_4(self, w, case):
        make, name, problem = SOURCE_CASES[case]
        make(w.inp)
        r = w.run("bake", name, "-o", "../out/a.lodpack", *NO_IMP)
        w.refused(r, 4, f"{name}: {problem}")

    def test_a_node_name_with_a_lone_surrogate_bakes(self, w):
        text = json.dumps(_gltf_with(lambda d: None)).replace('"name": "n"', '"name": "\\ud800"')
        (w.inp / "a.gltf").write_text(text)
        r = w.run("bake", "a.gltf", "-o", "../out/a.lodpack", *NO_IMP, "-q")
        assert r.code == 0 and r.lines == [] and load_pack(w.out / "a.lodpack").levels[0].triangles == 12

    def test_an_obj_with_a_latin_1_byte_bakes_without_charset_detection(self, w):
        (w.inp / "a.obj").write_bytes(b"# caf\xe9 cr\xe8me\n" + H.obj_text(_BOX_V, _BOX_F).encode())
        r = w.run("bake", "a.obj", "-o", "../out/a.lodpack", *NO_IMP, "-q")
        assert r.code == 0 and r.lines == [] and load_pack(w.out / "a.lodpack").levels[0].triangles == 12

    def test_an_output_under_a_file_is_refused_before_the_bake(self, w):
        H.write_obj(w.inp / "a.obj")
        w.out.mkdir()
        (w.out / "f").write_text("x")
        r = w.run("bake", "a.obj", "-o", "../out/f/a.lodpack", *NO_IMP)
        assert r.lines == ["instlod: error: ../out/f/a.lodpack: cannot write the pack (../out/f is not a folder)"]
        assert r.code == 3 and sorted(p.name for p in w.out.iterdir()) == ["f"]

    def test_a_full_disk_and_a_read_only_folder_are_one_line_exit_3(self, w, tiny_tmpfs):
        H.write_obj(w.inp / "a.obj")
        mnt = tiny_tmpfs(w.out, "8k")
        (mnt / "filler").write_bytes(b"\0" * 8192)
        r = w.run("bake", "a.obj", "-o", "../out/a.lodpack", *NO_IMP, "-q")
        assert r.lines == ["instlod: error: ../out/a.lodpack: cannot write the pack (the disk is full)"]
        assert r.code == 3 and sorted(p.name for p in mnt.iterdir()) == ["filler"]
        (mnt / "filler").unlink()
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        r = w.run("bake", "a.obj", "-o", "../out/a.lodpack", *NO_IMP, "-q")
        assert r.lines == ["instlod: error: ../out/a.lodpack: cannot write the pack (../out is on a read-only "
                           "file system)"]
        assert r.code == 3

    def test_a_full_disk_while_writing_is_an_output_error(self, tmp_path, monkeypatch):
        """Without a tmpfs to fill: the write itself fails with ENOSPC (simulated)."""
        from instlod.bake.pipeline import BakeSettings, bake_file  # noqa: PLC0415
        from instlod.runtime import pack_write  # noqa: PLC0415
        from instlod.runtime.errors import OutputError  # noqa: PLC0415

        def full(path, chunks):
            raise OSError(errno.ENOSPC, "No space left on device")
        monkeypatch.setattr(pack_write, "atomic_write", full)
        src = H.write_obj(tmp_path / "a.obj")
        with pytest.raises(OutputError) as info:
            bake_file(src, tmp_path / "out" / "a.lodpack", BakeSettings(imposter=False, hausdorff_samples=500))
        assert str(info.value) == f"{tmp_path / 'out' / 'a.lodpack'}: cannot write the pack (the disk is full)"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["a.obj"]  # the folder it made is gone too


def _scene(folder: Path, **changes) -> Path:
    from packs import box_pack  # noqa: PLC0415

    box_pack(folder / "box.lodpack", n_levels=2, errors=[0.0, 0.05])
    doc = H.scene_doc("box.lodpack")
    for key, value in changes.items():
        node = doc
        *path, last = key.split(".")
        for k in path:
            node = node[int(k)] if isinstance(node, list) else node[k]
        node[int(last) if isinstance(node, list) else last] = value
    return H.write_json(folder / "scene.json", doc)


class TestSceneFilesAreOneLineNeverATraceback:
    def test_deeply_nested_json(self, w):
        (w.inp / "scene.json").write_text("[" * 100_000 + "]" * 100_000)
        w.refused(w.run("render", "scene.json", "-o", "../out/f.png"), 4, "scene.json: not valid JSON (nested too deeply)")

    def test_a_width_of_10_to_the_400(self, w):
        path = _scene(w.inp)
        path.write_text(path.read_text().replace('"width": 32', '"width": 1' + "0" * 400))
        w.refused(w.run("render", "scene.json", "-o", "../out/f.png"), 4,
                  "scene.json: camera.width must be a finite number, not 1" + "0" * 56 + "...")

    def test_a_frame_of_a_billion_rays(self, w):
        _scene(w.inp, **{"camera.width": 32768, "camera.height": 32768})
        w.refused(w.run("render", "scene.json", "-o", "../out/f.png"), 4,
                  "scene.json: camera: 32768 x 32768 pixels x 1 sample = 1,073,741,824 rays, over the limit of "
                  "67,108,864 (--limit frame-rays=N raises it)")

    def test_a_scale_of_1e300(self, w):
        _scene(w.inp, **{"instances.0.scale": 1e300})
        w.refused(w.run("render", "scene.json", "-o", "../out/f.png"), 4,
                  "scene.json: instances[0].scale must be within [1e-12, 1e+12], not 1e+300")

    def test_an_npy_header_claiming_2_tib(self, w):
        _scene(w.inp)
        doc = json.loads((w.inp / "scene.json").read_text())
        del doc["instances"][0]["positions"]
        doc["instances"][0]["positions_file"] = "pos.npy"
        H.write_json(w.inp / "scene.json", doc)
        H.lying_npy(w.inp / "pos.npy", (91_625_968_981, 3))  # 2 TiB of float64
        w.refused(w.run("render", "scene.json", "-o", "../out/f.png"), 4,
                  "scene.json: instances[0].positions_file: pos.npy is not a whole .npy array: its header says "
                  "(91625968981, 3) float64 (2,199,023,255,544 bytes of data), the file holds 48")

    def test_a_fifo_as_the_scene_or_its_array(self, w):
        _fifo(w.inp / "pipe.json")
        w.refused(w.run("render", "pipe.json", "-o", "../out/f.png"), 4, "pipe.json: is not a regular file")
        _scene(w.inp, **{"instances.0.yaw_deg_file": "yaw.npy"})
        _fifo(w.inp / "yaw.npy")
        w.refused(w.run("render", "scene.json", "-o", "../out/f.png"), 4,
                  "scene.json: instances[0].yaw_deg_file: yaw.npy is not a regular file")


@pytest.fixture
def tiny_tmpfs():
    """``mount(folder, size)``: a tmpfs of ``size`` at ``folder`` (created), unmounted afterwards.  Skips
    where mounting is not allowed (not root)."""
    mounted = []

    def mount(folder: Path, size: str) -> Path:
        folder.mkdir(exist_ok=True)
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], capture_output=True)
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({r.stderr.decode().strip()})")
        mounted.append(folder)
        return folder

    yield mount
    for folder in mounted:
        subprocess.run(["umount", "-l", str(folder)], check=False)


# ----------------------------------------------------------------------------------------------
# 5. Packs are checked once, when they are opened, for what later code relies on
# ----------------------------------------------------------------------------------------------

def _defect(w: World, name: str) -> str:
    mc = H.corpus()
    base = mc.base_pack(w.root / "base.lodpack")
    (w.root / "base.lodpack").unlink()
    (w.inp / f"{name}.lodpack").write_bytes(mc.DEFECTS[name][2](base))
    return f"{name}.lodpack"


class TestPacksAreCheckedWhenOpened:
    @pytest.mark.parametrize("name,problem", [
        ("texture_empty", "material 0: texture must be (H, W, 4) uint8 with H, W >= 1, found [0, 0, 4] <u1"),
        ("imposter_tile_2_70", "imposter: tile must be an integer in [1, 8192], not 1180591620717411303424"),
        ("imposter_half_extent_10_400", "imposter: half_extent must be a finite number > 0, not 1" + "0" * 56 + "..."),
        ("imposter_alpha_bounds_2_70", "imposter: alpha_bounds must be 1 boxes within the 1-texel tile"),
        ("area_ratio_infinite", "level 1: bad 'area_ratio'"),
    ])
    def test_info_and_render_refuse_in_one_line(self, w, name, problem):
        pack = _defect(w, name)
        w.refused(w.run("info", pack, "--json"), 5, f"{pack}: {problem}")
        H.write_json(w.inp / "scene.json", H.scene_doc(pack))
        w.refused(w.run("render", "scene.json", "-o", "../out/f.png"), 4, f"scene.json: packs.box: {pack}: {problem}")

    def test_nan_uvs_are_refused_when_the_level_is_first_used(self, w):
        from packs import box_mesh, make_pack  # noqa: PLC0415

        v, f = box_mesh()
        uvs = np.full((len(v), 2), np.nan, np.float32)
        mats = [{"name": "m", "base_color_factor": [1.0, 1.0, 1.0, 1.0], "alpha_mode": "OPAQUE", "alpha_cutoff": 0.5,
                 "double_sided": False, "base_color_texture": "textures/0"}]
        make_pack(w.inp / "uv.lodpack", [(v, f, uvs)], materials=mats,
                  textures={"textures/0": np.full((2, 2, 4), 255, np.uint8)})
        H.write_json(w.inp / "scene.json", H.scene_doc("uv.lodpack"))
        w.refused(w.run("render", "scene.json", "-o", "../out/f.png"), 5, "uv.lodpack: level 0: uvs are not all finite")

    def test_info_prints_valid_json_and_escapes_terminal_codes(self, w):
        from packs import box_pack  # noqa: PLC0415

        mc = H.corpus()
        box_pack(w.root / "base.lodpack", n_levels=2, imposter=True)
        _, m, region = mc.split((w.root / "base.lodpack").read_bytes())
        (w.root / "base.lodpack").unlink()
        m["source"] = {"name": "\x1b[2J\x1b]0;owned\x07cube\u202e.obj"}
        m["generator"] = "gen\rerase"
        text = mc.canonical(m).replace(b'"sphere_radius":0.9', b'"sphere_radius":1e999')
        assert b"1e999" in text
        major, minor = (int(x) for x in m["version"].split("."))  # the header says what box_pack wrote
        (w.inp / "odd.lodpack").write_bytes(mc.assemble(None, region, mbytes=text, major=major, minor=minor))
        r = w.run("info", "odd.lodpack", "--json")
        assert r.code == 0 and r.lines == []
        doc = json.loads(r.stdout, parse_constant=lambda c: pytest.fail(f"{c} in --json"))
        assert doc["imposter"]["sphere_radius"] is None
        assert doc["source"]["name"] == "\x1b[2J\x1b]0;owned\x07cube\u202e.obj"  # JSON escapes it
        assert "\x1b" not in r.stdout
        r = w.run("info", "odd.lodpack")
        assert r.code == 0 and "\x1b" not in r.stdout and "\r" not in r.stdout and "\u202e" not in r.stdout
        assert (f"odd.lodpack: instlod-pack {major}.{minor}, 0.01 MB, from \\x1b[2J\\x1b]0;owned\\x07cube\\u202e.obj "
                "(gen\\rerase)") in r.stdout


# ----------------------------------------------------------------------------------------------
# 6. Instances past what the tracer holds
# ----------------------------------------------------------------------------------------------

class TestInstancesPastWhatTheTracerHolds:
    def _file_scene(self, w: World, n: int) -> None:
        _scene(w.inp)
        doc = json.loads((w.inp / "scene.json").read_text())
        del doc["instances"][0]["positions"]
        doc["instances"][0]["positions_file"] = "pos.npy"
        H.write_json(w.inp / "scene.json", doc)
        H.sparse_npy(w.inp / "pos.npy", (n, 3))

    def test_a_scene_past_the_instance_limit_is_refused_from_the_arrays_header(self, w):
        self._file_scene(w, 20_000_001)  # 480 MB of positions, a hole on disk: never read
        w.refused(w.run("render", "scene.json", "-o", "../out/f.png"), 4,
                  "scene.json: instances: 20,000,001 instances, over the limit of 20,000,000 "
                  "(--limit instances=N raises it)")
        r = w.run("render", "scene.json", "-o", "../out/f.png", "--limit", "instances=5")
        w.refused(r, 4, "scene.json: instances: 20,000,001 instances, over the limit of 5 (--limit instances=N raises it)")

    def test_the_embreex_arrangements_stop_before_embreex_crashes(self, w):
        self._file_scene(w, 1_048_577)
        r = w.run("render", "scene.json", "-o", "../out/f.png", "--arrangement", "combined")
        w.refused(r, 4, "scene.json: instances[0]: a scene holds at most 1,048,576 instances with the 'combined' "
                        "arrangement, not 1,048,577 (embreex fails past ~1,000 chunks: use the native tracer)")

    def test_a_scene_that_needs_more_memory_than_there_is_is_refused(self, tmp_path, monkeypatch):
        from instlod.runtime import scenefile  # noqa: PLC0415
        from instlod.runtime.errors import InputError  # noqa: PLC0415

        path = _scene(tmp_path)
        monkeypatch.setattr(scenefile, "available_memory", lambda: 500)
        with pytest.raises(InputError) as info:
            scenefile.load_scene_file(path)
        assert str(info.value) == (f"{path}: instances: 2 instances need about 0.0 GB to render (~450 bytes each), "
                                   f"and 0.0 GB is available")

    def test_the_scene_refuses_instances_past_its_arrangement(self):
        from packs import box_mesh  # noqa: PLC0415

        from instlod.runtime.scene import MAX_INSTANCES, Scene  # noqa: PLC0415
        import tempfile  # noqa: PLC0415

        with tempfile.TemporaryDirectory() as d:
            from packs import make_pack  # noqa: PLC0415

            pack = make_pack(Path(d) / "b.lodpack", [box_mesh()])
            scene = Scene(arrangement="combined", chunk_instances=2)
            cap = MAX_INSTANCES["embreex_chunks"] * 2
            scene.add_group(pack, np.zeros((cap, 3)))
            with pytest.raises(ValueError, match=f"at most {cap:,} instances with the 'combined' arrangement, "
                                                 f"not {cap + 1:,}"):
                scene.add_group(pack, np.zeros((1, 3)))


# ----------------------------------------------------------------------------------------------
# 7. The minor ones
# ----------------------------------------------------------------------------------------------

class TestMinor:
    def test_stale_temporary_files_of_a_killed_bake_are_removed_on_the_next_write(self, w):
        H.write_obj(w.inp / "a.obj")
        w.out.mkdir()
        (w.out / "a.lodpack.tmp-k1ll3d_x").write_bytes(b"half a pack")
        (w.out / "a.lodpack.tmp-someone-elses").write_bytes(b"not ours")
        r = w.run("bake", "a.obj", "-o", "../out/a.lodpack", *NO_IMP, "-q", allow=("out",))
        assert r.code == 0
        assert sorted(p.name for p in w.out.iterdir()) == ["a.lodpack", "a.lodpack.tmp-someone-elses"]

    def test_a_second_bake_into_a_pack_being_written_is_refused(self, w):
        from instlod.bake.install import OutputLock  # noqa: PLC0415

        H.write_obj(w.inp / "a.obj")
        w.out.mkdir()
        with OutputLock(w.out / "a.lodpack"):
            r = w.run("bake", "a.obj", "-o", "../out/a.lodpack", *NO_IMP, whole=False)
            assert r.lines == [f"instlod: error: ../out/a.lodpack: another instlod process (pid {os.getpid()}) "
                               f"is writing it; try again when it is done"]
            assert r.code == 3
        assert list(w.out.iterdir()) == []  # the lock file goes with the lock
        w.check_whole()

    def test_two_bakes_into_one_pack_never_both_report_success_for_a_lost_result(self, w):
        H.write_obj(w.inp / "a.obj")
        H.write_obj(w.inp / "b.obj", scale=2.0)
        w.out.mkdir()
        procs = [subprocess.Popen(H.CLI + ["bake", src, "-o", "../out/x.lodpack", *NO_IMP, "-q"], cwd=w.inp,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE) for src in ("a.obj", "b.obj")]
        results = [(p.wait(60), p.stderr.read().decode()) for p in procs]
        winners = [src for src, (code, _) in zip(("a.obj", "b.obj"), results) if code == 0]
        losers = [err for code, err in results if code != 0]
        assert all(e.startswith("instlod: error: ../out/x.lodpack: another instlod process") for e in losers), losers
        radius = load_pack(w.out / "x.lodpack").radius
        assert winners and radius == pytest.approx(3 ** 0.5 * (2.0 if winners[-1] == "b.obj" else 1.0), rel=1e-6) \
            or len(winners) == 2  # both ran one after the other: the second wrote it
        w.check_whole()

    @pytest.mark.parametrize("image,warning", [
        (b"this is no image", "texture 'tex.png' cannot be read (not an image format the loader knows"),
        (H.png(64, 64)[:60], "the texture of material 'skin' cannot be decoded ("),
    ])
    def test_a_texture_that_fails_to_load_is_a_warning(self, w, image, warning):
        H.textured_obj(w.inp, image)
        r = w.run("bake", "m.obj", "-o", "../out/m.lodpack", *NO_IMP, "-q")
        assert r.code == 0 and len(r.lines) == 1, r.stderr
        assert r.lines[0].startswith(f"instlod: warning: m.obj: {warning}") and \
            r.lines[0].endswith("): loaded without it"), r.lines
        assert all(m.texture_blob is None for m in load_pack(w.out / "m.lodpack").materials)

    def test_a_plys_missing_texture_is_one_warning_and_nothing_else_on_stderr(self, w):
        """trimesh logs the texture it could not open with a traceback: that goes to a null handler."""
        H.textured_ply(w.inp / "a.ply", "tex.png")
        r = w.run("bake", "a.ply", "-o", "../out/a.lodpack", *NO_IMP, "-q")
        assert r.code == 0 and r.lines == ["instlod: warning: a.ply: texture 'tex.png' is missing: loaded without it"]

    def test_a_full_disk_in_a_batch_is_reported_as_a_full_disk(self, w, tiny_tmpfs):
        H.write_obj(w.inp / "a.obj")
        tiny_tmpfs(w.out, "16k")
        (w.out / "filler").write_bytes(b"\0" * 12288)
        r, recs = w.batch("a.obj")
        assert r.code == 6 and r.lines == []
        assert recs["a.obj"]["error"] == "../out/a.lodpack: cannot write the pack (the disk is full)"

    def test_a_full_disk_in_a_stage_of_a_bake_is_not_an_internal_error(self, tmp_path):
        from instlod.bake import runners  # noqa: PLC0415

        res = runners.bake_job(str(tmp_path / "a.obj"), tmp_path / "a.partial", {}, f"{__name__}:_disk_full_bake")
        assert res["status"] == "failed" and res["traceback"] is None and not res["remember"]
        assert res["error"] == f"{tmp_path / 'a.obj'}: the disk is full (No space left on device: /tmp/pymeshlab-x.obj)"

    def test_a_read_only_output_folder_whose_assets_are_all_cached_passes(self, w, tiny_tmpfs):
        H.write_obj(w.inp / "a.obj")
        H.write_obj(w.inp / "b.obj", scale=2.0)
        mnt = tiny_tmpfs(w.out, "4m")
        r, recs = w.batch("a.obj", "b.obj")
        assert r.code == 0
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        r, recs = w.batch("a.obj", "b.obj")
        assert r.code == 0 and {a["status"] for a in recs.values()} == {"cached"}
        H.write_obj(w.inp / "b.obj", scale=3.0)
        r = w.run("bake", "a.obj", "b.obj", "-o", "../out/", "-q", *NO_IMP)
        assert r.lines == ["instlod: error: ../out: cannot write the folder (../out is on a read-only file system)"]
        assert r.code == 3


def _disk_full_bake(src, out, settings):
    raise OSError(errno.ENOSPC, "No space left on device", "/tmp/pymeshlab-x.obj")
