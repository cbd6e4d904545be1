"""Issue 14, untrusted input for real: a hostile corpus of every class the issue lists, made at test time
(``tests/hostile.py``: tiny files that claim to be huge, block, loop or lie), each case run as the
``instlod`` command in its own process group.  Every case asserts: exactly one line naming the file
and the problem, the exit code of docs/cli.md, a peak memory (the whole process group) under 1 GB, an
end within 60 s (a hard time-out: no hang), nothing written outside the output (nor in ``TMPDIR`` or
``HOME``), and nothing half-written (no temporary file, no partial pack; every pack left opens whole).

Classes so far (the runtime side): 2 inflated bytes of packs; 4 scene files; 5 packs that open but
would choke later code; 6 instances past what the tracer holds.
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
# 2. Declared sizes are bounded before anything is allocated
# ----------------------------------------------------------------------------------------------

class TestDeclaredSizesAreBoundedBeforeAllocating:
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
# 4. Bad input is one line (exit 4), never a traceback
# ----------------------------------------------------------------------------------------------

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

    def test_a_scale_of_1e300(self, w):
        _scene(w.inp, **{"instances.0.scale": 1e300})
        w.refused(w.run("render", "scene.json", "-o", "../out/f.png"), 4,
                  "scene.json: instances[0]: group box.lodpack: positions and scale x pack size must stay below 1e+30 "
                  "world units (float32 tracing), not 1.37e+300")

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
        (w.inp / "odd.lodpack").write_bytes(mc.assemble(None, region, mbytes=text))
        r = w.run("info", "odd.lodpack", "--json")
        assert r.code == 0 and r.lines == []
        doc = json.loads(r.stdout, parse_constant=lambda c: pytest.fail(f"{c} in --json"))
        assert doc["imposter"]["sphere_radius"] is None
        assert doc["source"]["name"] == "\x1b[2J\x1b]0;owned\x07cube\u202e.obj"  # JSON escapes it
        assert "\x1b" not in r.stdout
        r = w.run("info", "odd.lodpack")
        assert r.code == 0 and "\x1b" not in r.stdout and "\r" not in r.stdout and "\u202e" not in r.stdout
        assert ("odd.lodpack: instlod-pack 1.1, 0.01 MB, from \\x1b[2J\\x1b]0;owned\\x07cube\\u202e.obj "
                "(gen\\x0derase)") in r.stdout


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


