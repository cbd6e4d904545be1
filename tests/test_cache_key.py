"""The batch cache key, field by field: every bake setting, every dependency file, the instlod version
and every toolchain library enters it, so leaving any one of them out fails a test here.

The key is documented (``bake/cache.py``) as the SHA-256 of the canonical JSON of ``{"cache_format": 1,
"instlod": ..., "toolchain": {...}, "settings": BakeSettings.to_json(), "files": [[name, sha256],
...]}``; that is recomputed here too."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import struct
import zlib
from pathlib import Path

import pytest

from instlod.bake import cache
from instlod.bake.pipeline import BakeSettings

BASE = BakeSettings()

#: One other valid value per BakeSettings field.  A field added to BakeSettings without a row here
#: fails test_every_setting_has_a_row, so no new setting can be left out of the key unnoticed.
CHANGES = {
    "ratios": [(0.5, 0.2), (0.5,), (0.6, 0.1), (0.5, 0.1, 0.05)],
    "error_max_rel": [0.01, 0.02],
    "imposter": [False],
    "imposter_tile_px": [64, 127],
    "hausdorff_samples": [29_999, 1000],
    "reunwrap": ["always", "never"],
    "hull": [True],
    "baked_texture_px": [256, 511],
    "geometry": ["lossless", "raw"],
    "imposter_layout": ["dense"],  # recorded only when not "default" (the default key is as before)
    "imposter_calibrate": [False],
}


def png(rgb=(255, 0, 0)) -> bytes:
    raw = b"".join(b"\0" + bytes(rgb) * 2 for _ in range(2))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 2, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def obj_asset(folder: Path) -> Path:
    """An OBJ with an MTL (two libraries) naming a colour map, an alpha map and a bump map."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "tex").mkdir(exist_ok=True)
    (folder / "a.obj").write_text("mtllib a.mtl b.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl m\nf 1 2 3\n")
    (folder / "a.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd tex/kd.png\nmap_d -clamp on tex/d.png\n")
    (folder / "b.mtl").write_text("newmtl n\nNs 10\nbump tex/bump.png\n")
    for name, rgb in (("kd", (255, 0, 0)), ("d", (0, 0, 0)), ("bump", (9, 9, 9))):
        (folder / "tex" / f"{name}.png").write_bytes(png(rgb))
    (folder / "notes.txt").write_text("not used")
    return folder / "a.obj"


def gltf_asset(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    doc = {"asset": {"version": "2.0"}, "buffers": [{"uri": "geo.bin", "byteLength": 4},
                                                    {"uri": "more.bin", "byteLength": 4}],
           "images": [{"uri": "img/base.png"}, {"uri": "data:image/png;base64,AAAA"}],
           "extras": {"revision": 7}}  # last: the digit same_size_edit moves on (the file stays valid)
    (folder / "a.gltf").write_text(json.dumps(doc))
    (folder / "geo.bin").write_bytes(b"\0" * 4)
    (folder / "more.bin").write_bytes(b"\1" * 4)
    (folder / "img").mkdir(exist_ok=True)
    (folder / "img" / "base.png").write_bytes(png())
    return folder / "a.gltf"


LIBS = {name: "1.0" for name in cache.TOOLCHAIN}


def key(src, settings=BASE, **kw):
    kw.setdefault("libraries", LIBS)
    return cache.compute_key(src, settings, **kw)


# ----------------------------------------------------------------------------------------------
# Settings
# ----------------------------------------------------------------------------------------------

def test_every_setting_has_a_row():
    assert set(CHANGES) == {f.name for f in dataclasses.fields(BakeSettings)}


def test_the_settings_json_holds_every_field_with_its_value():
    s = BakeSettings(ratios=(0.6, 0.3), error_max_rel=0.02, imposter=False, imposter_tile_px=64,
                     hausdorff_samples=123, reunwrap="never", hull=True, baked_texture_px=256, geometry="lossless")
    assert s.to_json() == {"ratios": [0.6, 0.3], "error_max_rel": 0.02, "imposter": False, "imposter_tile_px": 64,
                           "imposter_calibrate": True, "hausdorff_samples": 123, "reunwrap": "never", "hull": True,
                           "baked_texture_px": 256, "geometry": "lossless"}


@pytest.mark.parametrize("field, value", [(f, v) for f, vs in CHANGES.items() for v in vs],
                         ids=[f"{f}={v}" for f, vs in CHANGES.items() for v in vs])
def test_changing_one_setting_changes_the_key(tmp_path, field, value):
    src = obj_asset(tmp_path)
    base = key(src)
    changed = key(src, dataclasses.replace(BASE, **{field: value}))
    assert changed.key != base.key
    # ... and only that setting changed in what went into it.
    diff = {k for k in set(base.settings) | set(changed.settings) if base.settings.get(k) != changed.settings.get(k)}
    assert diff == {field}
    # A record of the old key explains the miss by naming the setting.
    cache.write_record(tmp_path, "a.lodpack", base, {"size": 0}, source="a.obj", levels=[])
    hit, reason, _ = cache.check_hit(tmp_path, "a.lodpack", changed)
    assert not hit and reason == f"settings changed ({field})"


def test_equal_settings_give_equal_keys(tmp_path):
    src = obj_asset(tmp_path)
    assert key(src, BakeSettings(ratios=[0.5, 0.1])).key == key(src, BakeSettings(ratios=(0.5, 0.1))).key
    assert key(src, BakeSettings(ratios=(1 / 2, 0.1))).key == key(src).key
    assert key(src, BakeSettings(**BASE.to_json())).key == key(src).key
    assert key(src, BASE.to_json()).key == key(src).key  # a settings mapping is taken as is


# ----------------------------------------------------------------------------------------------
# Files
# ----------------------------------------------------------------------------------------------

# The MTL's bump and d maps are not keyed: the loader reads map_Kd only (trimesh reads nothing else;
# tests/test_hostile.py checks that the key lists exactly the files the loader opens).
OBJ_FILES = ["a.mtl", "a.obj", "b.mtl", "tex/kd.png"]
GLTF_FILES = ["a.gltf", "geo.bin", "img/base.png", "more.bin"]


@pytest.mark.parametrize("make, files", [(obj_asset, OBJ_FILES), (gltf_asset, GLTF_FILES)], ids=["obj", "gltf"])
def test_the_key_lists_the_source_and_every_dependency_with_its_hash(tmp_path, make, files):
    src = make(tmp_path)
    k = key(src)
    assert [name for name, _ in k.files] == files
    for name, digest in k.files:
        assert digest == hashlib.sha256((tmp_path / name).read_bytes()).hexdigest()
    assert k.nbytes == sum((tmp_path / name).stat().st_size for name in files)


def same_size_edit(data: bytes, text: bool) -> bytes:
    """Other bytes of the same length: the last digit of a text file moved on by one, else the last
    byte flipped (a key made of sizes or times, not contents, would not change)."""
    b = bytearray(data)
    if text:
        i = max(i for i, c in enumerate(b) if chr(c).isdigit())
        b[i] = ord(str((int(chr(b[i])) + 1) % 10))
    else:
        b[-1] ^= 0xFF
    return bytes(b)


@pytest.mark.parametrize("make, files", [(obj_asset, OBJ_FILES), (gltf_asset, GLTF_FILES)], ids=["obj", "gltf"])
def test_changing_any_one_file_changes_the_key_and_unrelated_files_do_not(tmp_path, make, files):
    src = make(tmp_path)
    k0 = key(src)
    seen = {k0.key}
    for name in files:
        path = tmp_path / name
        before = path.read_bytes()
        text = path.suffix in (".obj", ".mtl", ".gltf")
        for after in (before + (b"\n" if text else b"\0"), same_size_edit(before, text)):
            path.write_bytes(after)
            k = key(src)
            assert k.key not in seen, name
            seen.add(k.key)
            cache.write_record(tmp_path, "a.lodpack", k0, {"size": 0}, source=src.name, levels=[])
            assert cache.check_hit(tmp_path, "a.lodpack", k)[1] == f"{name} changed"
        path.write_bytes(before)
        assert key(src).key == k0.key
    (tmp_path / "notes.txt").write_text("edited")
    (tmp_path / "unused.png").write_bytes(png((1, 2, 3)))
    assert key(src).key == k0.key


def test_a_missing_dependency_is_keyed_as_missing_and_creating_it_changes_the_key(tmp_path):
    src = obj_asset(tmp_path)
    (tmp_path / "tex" / "kd.png").unlink()
    k = key(src)
    assert dict(k.files)["tex/kd.png"] == "missing"
    (tmp_path / "tex" / "kd.png").write_bytes(png((0, 0, 0)))
    assert key(src).key != k.key
    # An empty file is not a missing one.
    (tmp_path / "tex" / "kd.png").write_bytes(b"")
    assert key(src).key != k.key and dict(key(src).files)["tex/kd.png"] == hashlib.sha256(b"").hexdigest()


def test_a_change_past_the_first_mebibyte_of_a_large_buffer_changes_the_key(tmp_path):
    src = gltf_asset(tmp_path)
    big = bytearray(b"\7" * (3 << 20 | 12345))
    (tmp_path / "geo.bin").write_bytes(bytes(big))
    k = key(src)
    big[-1] ^= 1
    (tmp_path / "geo.bin").write_bytes(bytes(big))
    k2 = key(src)
    assert k2.key != k.key and dict(k2.files)["geo.bin"] == hashlib.sha256(bytes(big)).hexdigest()


def test_renaming_a_dependency_changes_the_key_even_with_the_same_bytes(tmp_path):
    src = obj_asset(tmp_path)
    k = key(src)
    (tmp_path / "tex" / "kd.png").rename(tmp_path / "tex" / "kd2.png")
    (tmp_path / "a.mtl").write_text((tmp_path / "a.mtl").read_text().replace("kd.png", "kd2.png"))
    k2 = key(src)
    (tmp_path / "a.mtl").write_text((tmp_path / "a.mtl").read_text().replace("kd2.png", "kd.png"))
    (tmp_path / "tex" / "kd2.png").rename(tmp_path / "tex" / "kd.png")
    assert key(src).key == k.key and k2.key != k.key


def test_two_sources_with_the_same_bytes_under_other_names_have_different_keys(tmp_path):
    a = tmp_path / "a.obj"
    a.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    b = tmp_path / "b.obj"
    b.write_bytes(a.read_bytes())
    assert key(a).key != key(b).key


# ----------------------------------------------------------------------------------------------
# Versions, and the documented formula
# ----------------------------------------------------------------------------------------------

def test_the_toolchain_names_every_library_whose_output_lands_in_a_pack():
    # numpy (arrays, zlib via Python), pymeshlab (decimation, distances), trimesh (parsing), xatlas
    # (re-unwrap), OpenImageIO and pillow (textures), pyrender and PyOpenGL (the imposter atlas).
    assert set(cache.TOOLCHAIN) >= {"numpy", "pymeshlab", "trimesh", "xatlas", "openimageio", "pyrender-maintained",
                                    "PyOpenGL", "pillow"}


@pytest.mark.parametrize("library", cache.TOOLCHAIN)
def test_each_toolchain_library_enters_the_key(tmp_path, library):
    src = obj_asset(tmp_path)
    k = key(src)
    assert key(src, libraries={**LIBS, library: "1.1"}).key != k.key
    assert key(src, libraries={**LIBS, library: None}).key != k.key


def test_the_instlod_version_and_the_installed_toolchain_enter_the_key(tmp_path):
    src = obj_asset(tmp_path)
    assert key(src, version="0.2.1").key != key(src).key
    installed = cache.compute_key(src, BASE)
    assert installed.toolchain == cache.toolchain() and set(installed.toolchain) == set(cache.TOOLCHAIN)
    assert installed.key == key(src, libraries=cache.toolchain()).key


def test_the_key_is_the_documented_hash(tmp_path):
    src = obj_asset(tmp_path)
    s = BakeSettings(ratios=(0.4,), hull=True)
    k = cache.compute_key(src, s, version="7.7.7", libraries=LIBS)
    files = [[name, hashlib.sha256((tmp_path / name).read_bytes()).hexdigest()] for name in OBJ_FILES]
    body = {"cache_format": 1, "instlod": "7.7.7", "toolchain": LIBS, "settings": s.to_json(), "files": files}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    assert k.key == hashlib.sha256(text.encode()).hexdigest()
    assert (k.instlod, k.settings, k.toolchain, [list(f) for f in k.files]) == ("7.7.7", s.to_json(), LIBS, files)


# ----------------------------------------------------------------------------------------------
# The hit test: the record's key and the pack it describes
# ----------------------------------------------------------------------------------------------

def installed(tmp_path, src):
    """A pack at ``tmp_path/out/a.lodpack`` with the record of ``src``'s key (as a batch leaves them)."""
    import os  # noqa: PLC0415

    from packs import box_pack  # noqa: PLC0415

    out = tmp_path / "out"
    out.mkdir()
    box_pack(out / "a.lodpack", n_levels=1)
    k = key(src)
    st = os.stat(out / "a.lodpack")
    cache.write_record(out, "a.lodpack", k, cache.pack_identity(st, cache.file_sha256(out / "a.lodpack")),
                       source=src.name, levels=[])
    return out, k


def test_a_hit_needs_the_same_key_and_the_pack_the_record_describes(tmp_path):
    import os  # noqa: PLC0415
    import shutil  # noqa: PLC0415

    src = obj_asset(tmp_path / "src")
    out, k = installed(tmp_path, src)
    hit, reason, rec = cache.check_hit(out, "a.lodpack", k)
    assert (hit, reason, rec["key"]) == (True, "", k.key)
    pack = out / "a.lodpack"
    data = pack.read_bytes()
    # The same bytes as a new file (a restored or copied folder): still a hit, by content.
    pack.unlink()
    pack.write_bytes(data)
    os.utime(pack, ns=(1, 1))
    assert cache.check_hit(out, "a.lodpack", k)[:2] == (True, "")
    # Other bytes of the same size, as a new file: a miss.
    other = bytearray(data)
    other[-1] ^= 0xFF
    pack.unlink()
    pack.write_bytes(bytes(other))
    assert cache.check_hit(out, "a.lodpack", k)[:2] == (False, "pack changed since it was baked")
    # Other sizes, larger or smaller, even with the inode and mtime kept: a miss.
    for changed in (data + b"\0", data[:-1]):
        pack.write_bytes(data)
        st = os.stat(pack)
        cache.write_record(out, "a.lodpack", k, cache.pack_identity(st, cache.file_sha256(pack)), source="a.obj",
                           levels=[])
        with open(pack, "r+b") as f:
            f.truncate(len(changed))
            f.seek(0)
            f.write(changed)
        os.utime(pack, ns=(st.st_atime_ns, st.st_mtime_ns))
        assert cache.check_hit(out, "a.lodpack", k)[:2] == (False, "pack changed since it was baked")
    # Recorded as it is now, but not a pack the reader opens: a miss.
    pack.write_bytes(b"LODPACK\0" + b"\0" * 100)
    cache.write_record(out, "a.lodpack", k, cache.pack_identity(os.stat(pack), cache.file_sha256(pack)),
                       source="a.obj", levels=[])
    hit, reason, _ = cache.check_hit(out, "a.lodpack", k)
    assert not hit and reason.startswith("pack does not open (")
    # No pack, no record.
    pack.unlink()
    assert cache.check_hit(out, "a.lodpack", k)[:2] == (False, "pack is missing")
    shutil.rmtree(out / cache.CACHE_DIR)
    assert cache.check_hit(out, "a.lodpack", k)[:2] == (False, "not baked before")


def test_a_copied_pack_changed_past_its_first_mebibyte_is_a_miss(tmp_path):
    """A new file (a restored or copied folder) is compared with the record by its whole content: a
    2 MiB pack whose last byte differs, at the same size, is a miss; the same bytes are a hit."""
    import os  # noqa: PLC0415

    import numpy as np  # noqa: PLC0415

    from packs import make_pack  # noqa: PLC0415

    src = obj_asset(tmp_path / "src")
    out = tmp_path / "out"
    out.mkdir()
    pack = out / "a.lodpack"
    quad = (np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32), np.array([[0, 1, 2], [0, 2, 3]]),
            np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32))
    mats = [{"name": "m", "base_color_factor": [1, 1, 1, 1], "alpha_mode": "OPAQUE", "alpha_cutoff": 0.5,
             "double_sided": False, "base_color_texture": "textures/0"}]
    tex = np.random.default_rng(5).integers(0, 256, (512, 1024, 4), dtype=np.uint8)  # 2 MiB, stored raw
    make_pack(pack, [quad], errors=[0.0], materials=mats, textures={"textures/0": tex})
    data = pack.read_bytes()
    assert len(data) > 2 << 20
    assert cache.file_sha256(pack) == hashlib.sha256(data).hexdigest()
    k = key(src)
    cache.write_record(out, "a.lodpack", k, cache.pack_identity(os.stat(pack), cache.file_sha256(pack)),
                       source=src.name, levels=[])
    assert cache.check_hit(out, "a.lodpack", k)[:2] == (True, "")
    for changed, want in ((data[:-1] + bytes([data[-1] ^ 0xFF]), (False, "pack changed since it was baked")),
                          (data, (True, ""))):
        pack.unlink()
        pack.write_bytes(changed)
        os.utime(pack, ns=(1, 1))
        assert cache.check_hit(out, "a.lodpack", k)[:2] == want
