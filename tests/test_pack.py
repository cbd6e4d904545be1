"""The .lodpack container: round trip, laziness, determinism, refusal of what it does not know."""
import hashlib
import json

import numpy as np
import pytest

from instlod.runtime import PackFormatError, load_pack
from instlod.runtime.pack import ALIGN, FORMAT_VERSION, HEADER, MAGIC, write_pack


def _manifest(n_levels=2):
    levels, arrays = [], {}
    tris = 4
    for i in range(n_levels):
        pos = (np.arange(18, dtype=np.float32).reshape(6, 3) + i).astype(np.float32)
        idx = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 0], [1, 3, 5]][:tris], np.uint32)
        arrays[f"levels/{i}/positions"] = pos
        arrays[f"levels/{i}/indices"] = idx
        levels.append({"index": i, "triangles": len(idx), "vertices": 6, "error_max": 0.5 * i,
                       "error_rms": 0.1 * i, "arrays": {"positions": f"levels/{i}/positions",
                                                         "indices": f"levels/{i}/indices"},
                       "groups": [{"material": 0, "first": 0, "count": len(idx)}]})
        tris -= 1
    m = {"bounds": {"center": [0, 0, 0], "radius": 1.0, "min": [-1, -1, -1], "max": [1, 1, 1]},
         "materials": [{"name": "m", "base_color_factor": [1, 1, 1, 1], "alpha_mode": "OPAQUE",
                        "alpha_cutoff": 0.5, "double_sided": False, "base_color_texture": None}],
         "levels": levels, "imposter": None}
    return m, arrays


def test_round_trip_arrays_equal_what_was_written(tmp_path):
    m, arrays = _manifest()
    write_pack(tmp_path / "a.lodpack", m, arrays, compress={"levels/1/positions": True})
    pack = load_pack(tmp_path / "a.lodpack")
    for i, lv in enumerate(pack.levels):
        np.testing.assert_array_equal(lv.positions, arrays[f"levels/{i}/positions"])
        np.testing.assert_array_equal(lv.indices, arrays[f"levels/{i}/indices"])
        assert lv.positions.dtype == np.float32 and lv.indices.dtype == np.uint32
    assert pack.levels[1].error_max == 0.5 and pack.levels[1].error_rms == pytest.approx(0.1)
    assert pack.version == (1, 1)  # raw and zlib blobs only: the lowest version that describes them


def test_same_content_gives_identical_bytes(tmp_path):
    m, arrays = _manifest()
    write_pack(tmp_path / "a.lodpack", m, arrays)
    write_pack(tmp_path / "b.lodpack", dict(reversed(list(m.items()))), dict(reversed(list(arrays.items()))))
    assert (tmp_path / "a.lodpack").read_bytes() == (tmp_path / "b.lodpack").read_bytes()


def test_blobs_are_aligned_and_manifest_is_canonical(tmp_path):
    m, arrays = _manifest()
    write_pack(tmp_path / "a.lodpack", m, arrays)
    data = (tmp_path / "a.lodpack").read_bytes()
    magic, major, minor, flags, mlen, digest = HEADER.unpack_from(data)
    assert magic == MAGIC and (major, minor) == (1, 1) and flags == 0
    manifest = json.loads(data[HEADER.size:HEADER.size + mlen])
    assert hashlib.sha256(data[HEADER.size:HEADER.size + mlen]).digest() == digest
    start = HEADER.size + mlen + (-(HEADER.size + mlen)) % ALIGN
    for name, b in manifest["blobs"].items():
        assert (start + b["offset"]) % ALIGN == 0
        assert hashlib.sha256(data[start + b["offset"]:start + b["offset"] + b["nbytes"]]).hexdigest() == b["sha256"]


def test_opening_reads_no_arrays_and_levels_load_on_first_use(tmp_path):
    m, arrays = _manifest(3)
    write_pack(tmp_path / "a.lodpack", m, arrays)
    pack = load_pack(tmp_path / "a.lodpack")
    assert pack.loaded_bytes == 0 and not any(lv.loaded for lv in pack.levels)
    assert [lv.triangles for lv in pack.levels] == [4, 3, 2]  # from the manifest alone
    pack.levels[2].indices
    assert [lv.loaded for lv in pack.levels] == [False, False, True]
    assert pack.loaded_bytes == arrays["levels/2/positions"].nbytes + arrays["levels/2/indices"].nbytes


def test_newer_major_version_is_refused(tmp_path):
    m, arrays = _manifest()
    write_pack(tmp_path / "v2.lodpack", m, arrays, version=(FORMAT_VERSION[0] + 1, 0))
    with pytest.raises(PackFormatError, match=r"v2.lodpack: pack format version 2.0 is newer than this reader \(1.6\); upgrade instlod"):
        load_pack(tmp_path / "v2.lodpack")


@pytest.mark.parametrize("minor", [0, 1, 2, 3, 4, 5, 6])
def test_every_minor_version_up_to_1_6_is_read(tmp_path, minor):
    m, arrays = _manifest()
    write_pack(tmp_path / f"v1{minor}.lodpack", m, arrays, version=(1, minor))
    pack = load_pack(tmp_path / f"v1{minor}.lodpack")
    assert pack.version == (1, minor) and FORMAT_VERSION == (1, 6)
    np.testing.assert_array_equal(pack.levels[0].positions, arrays["levels/0/positions"])


def _header_version(path):
    magic, major, minor = HEADER.unpack_from(path.read_bytes(), 0)[:3]
    return major, minor


_PARTIAL = {"scene": "far.json", "scene_sha256": "a" * 64, "pack": "p", "inputs_sha256": "b" * 64,
            "levels_held": [1]}


def _make_partial(m, arrays):
    m["partial"] = dict(_PARTIAL)
    m["levels"][0]["arrays"] = None
    for key in ("positions", "indices"):
        arrays.pop(f"levels/0/{key}")


@pytest.mark.parametrize("key", ["coverage_loss", "projected_area"])
def test_a_level_with_coverage_loss_or_projected_area_is_written_as_1_2(tmp_path, key):
    """Format 1.2's optional per-level keys: the writer labels the file 1.2 (the lowest version that
    describes it) and today's reader opens it, the key kept in the level's manifest entry."""
    m, arrays = _manifest()
    value = 0.125 if key == "coverage_loss" else [0.125, 0.25]  # projected_area: one area per view
    m["levels"][1][key] = value
    write_pack(tmp_path / "a.lodpack", m, arrays)
    assert _header_version(tmp_path / "a.lodpack") == (1, 2)
    pack = load_pack(tmp_path / "a.lodpack")
    assert pack.version == (1, 2) and pack.manifest["version"] == "1.2"
    assert pack.manifest["levels"][1][key] == value
    np.testing.assert_array_equal(pack.levels[1].positions, arrays["levels/1/positions"])


def test_the_writer_labels_a_file_with_the_lowest_version_that_describes_it(tmp_path):
    m, arrays = _manifest()
    write_pack(tmp_path / "plain.lodpack", m, arrays, compress={"levels/1/positions": True})
    assert _header_version(tmp_path / "plain.lodpack") == (1, 1)  # nothing newer than the imposter's 1.1
    m12 = json.loads(json.dumps(m))
    m12["levels"][0]["coverage_loss"] = 0.0
    m13, a13 = json.loads(json.dumps(m12)), dict(arrays)
    _make_partial(m13, a13)  # partial outranks coverage_loss
    write_pack(tmp_path / "partial.lodpack", m13, a13)
    assert _header_version(tmp_path / "partial.lodpack") == (1, 3)
    assert load_pack(tmp_path / "partial.lodpack").held_levels == [1]
    m14, a14 = json.loads(json.dumps(m13)), dict(a13)
    write_pack(tmp_path / "meshopt.lodpack", m14, a14, compress={"levels/1/positions": "meshopt"})
    assert _header_version(tmp_path / "meshopt.lodpack") == (1, 4)  # meshopt outranks partial
    pack = load_pack(tmp_path / "meshopt.lodpack")
    assert pack.version == (1, 4) and pack.partial is not None
    np.testing.assert_array_equal(pack.levels[1].positions, arrays["levels/1/positions"])
    # "partial": null is a full pack: nothing newer
    write_pack(tmp_path / "null.lodpack", dict(m, partial=None), arrays)
    assert _header_version(tmp_path / "null.lodpack") == (1, 1)


def test_the_writer_refuses_a_version_below_what_the_content_needs(tmp_path):
    m, arrays = _manifest()
    m["levels"][0]["projected_area"] = [2.0]
    with pytest.raises(ValueError, match=r"level 0's 'projected_area' needs format 1.2, not 1.1"):
        write_pack(tmp_path / "a.lodpack", m, arrays, version=(1, 1))
    _make_partial(m, arrays)
    with pytest.raises(ValueError, match=r"manifest key 'partial' needs format 1.3, not 1.2"):
        write_pack(tmp_path / "a.lodpack", m, arrays, version=(1, 2))
    assert not list(tmp_path.iterdir())  # refused before anything was written
    write_pack(tmp_path / "a.lodpack", m, arrays, version=(1, 4))  # a newer version than needed is allowed
    assert load_pack(tmp_path / "a.lodpack").version == (1, 4)


def _relabelled(path, minor):
    """The pack at ``path`` with header and manifest saying 1.``minor`` (re-checksummed)."""
    data = path.read_bytes()
    mlen = HEADER.unpack_from(data, 0)[4]
    manifest = json.loads(data[HEADER.size:HEADER.size + mlen])
    start = HEADER.size + mlen + (-(HEADER.size + mlen)) % ALIGN
    manifest["version"] = f"1.{minor}"
    mbytes = json.dumps(manifest, sort_keys=True, separators=(",", ":")).encode()
    head = HEADER.pack(MAGIC, 1, minor, 0, len(mbytes), hashlib.sha256(mbytes).digest()) + mbytes
    path.write_bytes(head + b"\x00" * ((-len(head)) % ALIGN) + data[start:])


def test_the_reader_refuses_partial_below_1_3_and_meshopt_below_1_4_in_one_line(tmp_path):
    m, arrays = _manifest()
    _make_partial(m, arrays)
    write_pack(tmp_path / "meshopt.lodpack", m, arrays, compress={"levels/1/positions": "meshopt"})
    write_pack(tmp_path / "raw.lodpack", m, arrays)
    _relabelled(tmp_path / "meshopt.lodpack", 3)
    _relabelled(tmp_path / "raw.lodpack", 2)
    for name, what in (("meshopt", "blob 'levels/1/positions': the meshopt encoding needs format 1.4, the pack says 1.3"),
                       ("raw", "manifest key 'partial' needs format 1.3, the pack says 1.2")):
        with pytest.raises(PackFormatError) as err:
            load_pack(tmp_path / f"{name}.lodpack")
        assert str(err.value) == f"{tmp_path / name}.lodpack: {what}"


def test_flipped_byte_in_a_blob_fails_its_checksum_on_use(tmp_path):
    m, arrays = _manifest()
    p = tmp_path / "a.lodpack"
    write_pack(p, m, arrays)
    data = bytearray(p.read_bytes())
    mlen = HEADER.unpack_from(data)[4]
    start = HEADER.size + mlen + (-(HEADER.size + mlen)) % ALIGN
    data[start] ^= 0x01  # first byte of the first blob (levels/0/indices)
    p.write_bytes(bytes(data))
    pack = load_pack(p)  # the manifest is intact
    with pytest.raises(PackFormatError, match="blob 'levels/0/indices' fails its checksum"):
        pack.levels[0].indices


def test_index_out_of_range_is_refused(tmp_path):
    m, arrays = _manifest()
    arrays["levels/0/indices"] = arrays["levels/0/indices"].copy()
    arrays["levels/0/indices"][0, 0] = 6
    write_pack(tmp_path / "a.lodpack", m, arrays)
    with pytest.raises(PackFormatError, match="level 0: index 6 out of range for 6 vertices"):
        load_pack(tmp_path / "a.lodpack").levels[0].positions


def test_not_a_pack(tmp_path):
    p = tmp_path / "x.lodpack"
    p.write_bytes(b"PK\x03\x04" + b"\0" * 100)
    with pytest.raises(PackFormatError, match="x.lodpack: not a .lodpack file \\(bad magic bytes\\)"):
        load_pack(p)


def test_truncated_pack(tmp_path):
    m, arrays = _manifest()
    p = tmp_path / "a.lodpack"
    write_pack(p, m, arrays)
    p.write_bytes(p.read_bytes()[:-100])
    with pytest.raises(PackFormatError, match="lies beyond the end of the file"):
        load_pack(p)


def test_writer_leaves_no_temporary_file(tmp_path):
    m, arrays = _manifest()
    write_pack(tmp_path / "a.lodpack", m, arrays)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.lodpack"]


def test_failed_write_keeps_the_previous_pack(tmp_path):
    m, arrays = _manifest()
    p = tmp_path / "a.lodpack"
    write_pack(p, m, arrays)
    before = p.read_bytes()
    bad = dict(arrays)
    bad["levels/0/positions"] = np.zeros((6, 3), np.complex64)  # unsupported dtype: the write fails
    with pytest.raises(TypeError):
        write_pack(p, m, bad)
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.lodpack"]
