"""Make the corpus of hostile .lodpack files, and the pack surgery the fuzzers share.

Run ``python tests/corpus/make_corpus.py`` to (re)write ``tests/corpus/*.lodpack`` and
``tests/corpus/EXPECTED.tsv`` (file name, when the reader must refuse it, expected message substring).
The output is deterministic: the test suite regenerates it in a temporary folder and compares bytes.

Every defect starts from :func:`base_pack` (a valid two-level pack with normals, UVs and a zlib texture)
or, for the defects of the format 1.4 ``meshopt`` encoding (``MESHOPT_DEFECTS``), from
:func:`base_pack_meshopt` (the same content with every level array meshopt-encoded), and changes one thing.  Defects in the manifest or a blob are re-checksummed (:func:`assemble`) so the
reader's deeper validation, not the checksum, has to catch them.

``when`` is ``open`` (``load_pack`` must raise) or ``use`` (it may open; reading the arrays must raise).
"""
from __future__ import annotations

import copy
import hashlib
import json
import struct
import sys
import zlib
from pathlib import Path
from typing import Any, Callable

import numpy as np

from instlod.runtime.pack import ALIGN, FORMAT_NAME, HEADER, MAGIC, write_pack

HERE = Path(__file__).resolve().parent


# ----------------------------------------------------------------------------------------------
# Pack surgery
# ----------------------------------------------------------------------------------------------

def base_pack_arrays() -> tuple[dict, dict, dict]:
    """(manifest, arrays, compress) of a small valid pack: a cube (LOD0) and a tetrahedron (LOD1)."""
    cube = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float32)
    cube_idx = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.uint32)
    normals = cube / np.linalg.norm(cube, axis=1, keepdims=True)
    uvs = np.stack([(cube[:, 0] + 1) / 2, (cube[:, 1] + 1) / 2], axis=1).astype(np.float32)
    tet = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], np.float32)
    tet_idx = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]], np.uint32)
    tex = (np.arange(4 * 4 * 4, dtype=np.uint32) * 37 % 256).astype(np.uint8).reshape(4, 4, 4)
    arrays = {"levels/0/positions": cube, "levels/0/indices": cube_idx, "levels/0/normals": normals,
              "levels/0/uvs": uvs, "levels/1/positions": tet, "levels/1/indices": tet_idx,
              "textures/0": tex}
    manifest = {
        "generator": "instlod corpus", "source": {"name": "cube.obj", "sha256": "0" * 64},
        "units": "test units", "up_axis": "+Y",
        "bounds": {"center": [0.0, 0.0, 0.0], "radius": 1.7320508, "min": [-1.0, -1.0, -1.0],
                   "max": [1.0, 1.0, 1.0]},
        "materials": [{"name": "m0", "base_color_factor": [1.0, 1.0, 1.0, 1.0], "alpha_mode": "OPAQUE",
                       "alpha_cutoff": 0.5, "double_sided": False, "base_color_texture": "textures/0"}],
        "levels": [
            {"index": 0, "triangles": 12, "vertices": 8, "error_max": 0.0, "error_rms": 0.0, "ratio": 1.0,
             "uv_source": "source",
             "arrays": {"positions": "levels/0/positions", "indices": "levels/0/indices",
                        "normals": "levels/0/normals", "uvs": "levels/0/uvs"},
             "groups": [{"material": 0, "first": 0, "count": 12}]},
            {"index": 1, "triangles": 4, "vertices": 4, "error_max": 0.5, "error_rms": 0.2, "ratio": 0.33,
             "uv_source": "none",
             "arrays": {"positions": "levels/1/positions", "indices": "levels/1/indices"},
             "groups": [{"material": 0, "first": 0, "count": 4}]},
        ],
        "imposter": None,
    }
    return manifest, arrays, {"textures/0": True}


def base_pack(path: Path) -> bytes:
    """Write the valid base pack to ``path`` (format 1.1, the version the corpus was made at: newer
    minor versions only add optional keys) and return its bytes."""
    manifest, arrays, compress = base_pack_arrays()
    write_pack(path, manifest, arrays, compress=compress, version=(1, 1))
    return Path(path).read_bytes()


def make_partial(m: dict) -> None:
    """Turn the base manifest into a valid partial one (format 1.3): LOD1 held, LOD0 not."""
    m["version"] = "1.3"
    m["partial"] = {"scene": "../scenes/far.json", "scene_sha256": "a" * 64, "pack": "cube",
                    "inputs_sha256": "b" * 64, "levels_held": [1]}
    m["levels"][0]["arrays"] = None


def base_pack_meshopt(path: Path) -> bytes:
    """Write the base pack with every level array meshopt-encoded (format 1.4: positions and UVs as
    exact integers, normals as floats, indices in the index codec); return its bytes."""
    manifest, arrays, compress = base_pack_arrays()
    for name in arrays:
        if name.startswith("levels/"):
            compress[name] = "meshopt_triangles" if name.endswith("/indices") else "meshopt"
    write_pack(path, manifest, arrays, compress=compress)
    return Path(path).read_bytes()


def split(data: bytes) -> tuple[tuple, dict, bytes]:
    """(header fields, manifest, blob region) of a valid pack's bytes."""
    fields = HEADER.unpack_from(data, 0)
    mlen = fields[4]
    manifest = json.loads(data[HEADER.size:HEADER.size + mlen])
    start = HEADER.size + mlen
    start += (-start) % ALIGN
    return fields, manifest, data[start:]


def canonical(obj: Any) -> bytes:
    """The writer's canonical JSON (NaN allowed here, so that hostile values can be written)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode("utf-8")


def assemble(manifest: Any, region: bytes, *, mbytes: bytes | None = None, magic: bytes = MAGIC,
             major: int = 1, minor: int = 1, flags: int = 0, mlen: int | None = None,
             digest: bytes | None = None) -> bytes:
    """Header + manifest + padding + blob region, checksummed unless ``digest`` is given."""
    if mbytes is None:
        mbytes = canonical(manifest)
    head = HEADER.pack(magic, major, minor, flags, len(mbytes) if mlen is None else mlen,
                       hashlib.sha256(mbytes).digest() if digest is None else digest) + mbytes
    head += b"\x00" * ((-len(head)) % ALIGN)
    return head + region


def put_blob(manifest: dict, region: bytes, name: str, data: bytes, **fields) -> bytes:
    """Append ``data`` as blob ``name`` (new or replacing), its sha256 and nbytes set to match; ``fields``
    override manifest entries (dtype, shape, raw_nbytes, encoding...).  Returns the new region."""
    offset = len(region)
    entry = dict(manifest["blobs"].get(name, {}))
    entry.update({"offset": offset, "nbytes": len(data), "sha256": hashlib.sha256(data).hexdigest(),
                  "encoding": "raw", "raw_nbytes": len(data)})
    entry.update(fields)
    manifest["blobs"][name] = entry
    return region + data + b"\x00" * ((-len(data)) % ALIGN)


# ----------------------------------------------------------------------------------------------
# Defects: name -> (when, expected substring, builder(base bytes) -> bytes)
# ----------------------------------------------------------------------------------------------

def _edit(fn: Callable[[dict], None]) -> Callable[[bytes], bytes]:
    """A manifest edit, re-checksummed."""
    def build(base: bytes) -> bytes:
        fields, m, region = split(base)
        m = copy.deepcopy(m)
        fn(m)
        return assemble(m, region, minor=fields[2])  # the base's own version
    return build


def _labelled(fn: Callable[[dict], None], minor: int) -> Callable[[bytes], bytes]:
    """A manifest edit, the pack labelled 1.``minor`` (header and manifest agreeing), re-checksummed."""
    def build(base: bytes) -> bytes:
        _, m, region = split(base)
        m = copy.deepcopy(m)
        fn(m)
        m["version"] = f"1.{minor}"
        return assemble(m, region, minor=minor)
    return build


def _blob(name: str, make: Callable[[np.ndarray], bytes], **fields) -> Callable[[bytes], bytes]:
    """Replace a blob's payload (re-checksummed); ``make`` gets the original array."""
    def build(base: bytes) -> bytes:
        _, m, region = split(base)
        m = copy.deepcopy(m)
        b = m["blobs"][name]
        raw = region[b["offset"]:b["offset"] + b["nbytes"]]
        if b["encoding"] == "zlib":
            raw = zlib.decompress(raw)
        arr = np.frombuffer(raw, dtype=np.dtype(b["dtype"])).reshape(b["shape"]).copy()
        region = put_blob(m, region, name, make(arr), **fields)
        return assemble(m, region)
    return build


def _partial(fn: Callable[[dict], None] | None = None, *, minor: int = 3) -> Callable[[bytes], bytes]:
    """The base made partial (:func:`make_partial`), then ``fn``, re-checksummed, header 1.``minor``."""
    def build(base: bytes) -> bytes:
        _, m, region = split(base)
        m = copy.deepcopy(m)
        make_partial(m)
        m["version"] = f"1.{minor}"
        if fn is not None:
            fn(m)
        return assemble(m, region, minor=minor)
    return build


def _header(**kw) -> Callable[[bytes], bytes]:
    def build(base: bytes) -> bytes:
        _, m, region = split(base)
        return assemble(m, region, **kw)
    return build


def _set(path: str, value: Any) -> Callable[[dict], None]:
    def fn(m: dict) -> None:
        keys = path.split(".")
        node = m
        for k in keys[:-1]:
            node = node[int(k)] if isinstance(node, list) else node[k]
        last = keys[-1]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return fn


def _rename_blob(old: str, new: str) -> Callable[[dict], None]:
    def fn(m: dict) -> None:
        m["blobs"][new] = m["blobs"].pop(old)
        for lv in m["levels"]:
            for k, v in lv["arrays"].items():
                if v == old:
                    lv["arrays"][k] = new
    return fn


def _flip_byte(where: Callable[[bytes], int]) -> Callable[[bytes], bytes]:
    def build(base: bytes) -> bytes:
        b = bytearray(base)
        b[where(base)] ^= 0x40
        return bytes(b)
    return build


def _blob_start(base: bytes, name: str) -> int:
    _, m, region = split(base)
    return len(base) - len(region) + m["blobs"][name]["offset"]


def _zlib_short(base: bytes) -> bytes:
    """The texture declares fewer raw bytes than it inflates to (a bomb's lie)."""
    _, m, region = split(base)
    m = copy.deepcopy(m)
    bomb = zlib.compress(b"\x00" * (1 << 20), 9)
    region = put_blob(m, region, "textures/0", bomb, encoding="zlib", raw_nbytes=64, shape=[4, 4, 4],
                      dtype="<u1")
    return assemble(m, region)


def _zlib_garbage(base: bytes) -> bytes:
    _, m, region = split(base)
    m = copy.deepcopy(m)
    region = put_blob(m, region, "textures/0", b"this is not zlib" * 4, encoding="zlib", raw_nbytes=64)
    return assemble(m, region)


def _pickle_blob(base: bytes) -> bytes:
    import pickle  # the payload a naive np.load(allow_pickle=True) reader would run

    _, m, region = split(base)
    m = copy.deepcopy(m)
    payload = pickle.dumps(np.array([{"x": 1}], dtype=object))
    region = put_blob(m, region, "levels/1/positions", payload, dtype="|O", shape=[1], raw_nbytes=len(payload))
    return assemble(m, region)


def _deep_json(base: bytes) -> bytes:
    _, m, region = split(base)
    return assemble(None, region, mbytes=b"[" * 20_000 + b"]" * 20_000)


def _huge_int(base: bytes) -> bytes:
    _, m, region = split(base)
    text = canonical(m).replace(b'"alpha_cutoff":0.5', b'"alpha_cutoff":' + b"9" * 5000)
    return assemble(None, region, mbytes=text)


def _overflow_int(base: bytes) -> bytes:
    _, m, region = split(base)
    text = canonical(m).replace(b'"alpha_cutoff":0.5', b'"alpha_cutoff":' + b"9" * 400)
    return assemble(None, region, mbytes=text)


def _overflow_radius(base: bytes) -> bytes:
    _, m, region = split(base)
    text = canonical(m).replace(b'"radius":1.7320508', b'"radius":1' + b"0" * 400)
    return assemble(None, region, mbytes=text)


def _bounds_nan(base: bytes) -> bytes:
    _, m, region = split(base)
    m["bounds"]["center"] = [float("nan"), 0.0, 0.0]
    return assemble(m, region)


def _bounds_infinite(base: bytes) -> bytes:
    _, m, region = split(base)
    text = canonical(m).replace(b'"center":[0.0,0.0,0.0]', b'"center":[1e999,0.0,0.0]')
    return assemble(None, region, mbytes=text)


def _error_inf(base: bytes) -> bytes:
    _, m, region = split(base)
    text = canonical(m).replace(b'"error_max":0.5', b'"error_max":1e999')
    return assemble(None, region, mbytes=text)


def _not_utf8(base: bytes) -> bytes:
    _, m, region = split(base)
    return assemble(None, region, mbytes=canonical(m).replace(b"cube.obj", b"cube\xff\xfe.obj"))


def _many_big_blobs(m: dict) -> None:
    """Five extra blobs, each declared to inflate to 250 MiB (under the one-blob limit, 1.25 GiB in all):
    the payloads are never read, the manifest alone is refused."""
    for k in range(5):
        m["blobs"][f"extra/{k}"] = dict(m["blobs"]["textures/0"], shape=[250 << 20], raw_nbytes=250 << 20)


def _imposter(**fields) -> Callable[[dict], None]:
    """An imposter entry of one 1-texel view (its blobs are the texture's, which the reader never gets
    to: the defects are in the entry's fields), with ``fields`` replaced."""
    def fn(m: dict) -> None:
        entry = {"version": 1, "tile": 1, "elevations_deg": [10.0], "azimuths_deg": [0.0],
                 "center": [0.25, 0.25, 0.25], "half_extent": 1.0, "alpha_bounds": [[0, 0, 1, 1]],
                 "blobs": {"albedo": "textures/0", "normal": "textures/0", "depth": "textures/0"}}
        entry.update(fields)
        m["imposter"] = entry
    return fn


def _text_edit(old: bytes, new: bytes, edit: Callable[[dict], None] | None = None) -> Callable[[bytes], bytes]:
    """A manifest text replacement (for values JSON cannot write, such as ``1e999``), re-checksummed;
    ``edit`` first changes the parsed manifest."""
    def build(base: bytes) -> bytes:
        _, m, region = split(base)
        m = copy.deepcopy(m)
        if edit is not None:
            edit(m)
        text = canonical(m)
        assert old in text, old
        return assemble(None, region, mbytes=text.replace(old, new, 1))
    return build


DEFECTS: dict[str, tuple[str, str, Callable[[bytes], bytes]]] = {
    # header
    "empty": ("open", "bad magic bytes", lambda b: b""),
    "truncated_header": ("open", "truncated .lodpack file (40 bytes", lambda b: b[:40]),
    "bad_magic": ("open", "bad magic bytes", _header(magic=b"LODPACK\x01")),
    "future_major_version": ("open", "newer than this reader", _header(major=2)),
    "major_version_zero": ("open", "unknown pack format version 0", _header(major=0)),
    "manifest_length_lies": ("open", "does not fit the file", _header(mlen=1 << 40)),
    "manifest_length_over_limit": ("open", "does not fit the file", _header(mlen=(16 << 20) + 1)),
    "manifest_checksum": ("open", "manifest fails its checksum", _header(digest=b"\x00" * 32)),
    "manifest_byte_flipped": ("open", "manifest fails its checksum", _flip_byte(lambda b: HEADER.size + 10)),
    # manifest syntax (re-checksummed)
    "manifest_not_json": ("open", "not valid JSON", lambda b: assemble(None, split(b)[2], mbytes=b"{nope")),
    "manifest_not_utf8": ("open", "not valid JSON", _not_utf8),
    "manifest_is_array": ("open", "not a JSON object", lambda b: assemble([1, 2], split(b)[2])),
    "manifest_deep_nesting": ("open", "not valid JSON", _deep_json),
    "manifest_int_5000_digits": ("open", "not valid JSON", _huge_int),
    "wrong_format_name": ("open", f"expected {FORMAT_NAME!r}", _edit(_set("format", "other-pack"))),
    "version_disagrees": ("open", "disagrees with header", _edit(_set("version", "1.0"))),
    # blob table
    "blobs_not_object": ("open", "'blobs' is not an object", _edit(_set("blobs", []))),
    "blob_name_parent_dir": ("open", "bad blob name", _edit(_rename_blob("levels/0/positions", "../../etc/passwd"))),
    "blob_name_absolute": ("open", "bad blob name", _edit(_rename_blob("levels/0/positions", "/etc/passwd"))),
    "blob_name_trailing_newline": ("open", "bad blob name", _edit(_rename_blob("levels/0/positions", "levels/0/p\n"))),
    "blob_missing_field": ("open", "missing field 'sha256'",
                           _edit(lambda m: m["blobs"]["levels/0/indices"].pop("sha256"))),
    "blob_offset_negative": ("open", "offset must be a non-negative integer",
                             _edit(lambda m: m["blobs"]["levels/0/indices"].update(offset=-64))),
    "blob_offset_float": ("open", "offset must be a non-negative integer",
                          _edit(lambda m: m["blobs"]["levels/0/indices"].update(offset=0.0))),
    "blob_beyond_end": ("open", "beyond the end of the file",
                        _edit(lambda m: m["blobs"]["levels/0/indices"].update(offset=1 << 30))),
    "truncated_blobs": ("open", "beyond the end of the file", lambda b: b[:-100]),
    "dtype_object_pickle": ("open", "unsupported dtype '|O'", _pickle_blob),
    "dtype_big_endian": ("open", "unsupported dtype '>f4'",
                         _edit(lambda m: m["blobs"]["levels/0/positions"].update(dtype=">f4"))),
    "unknown_encoding": ("open", "unknown encoding 'lzma'",
                         _edit(lambda m: m["blobs"]["levels/0/positions"].update(encoding="lzma"))),
    "bad_sha256_field": ("open", "bad sha256",
                         _edit(lambda m: m["blobs"]["levels/0/positions"].update(sha256="xyz"))),
    "shape_absurd": ("open", "bad shape",
                     _edit(lambda m: m["blobs"]["levels/0/positions"].update(shape=[1 << 40, 3]))),
    "shape_too_many_dims": ("open", "bad shape",
                            _edit(lambda m: m["blobs"]["levels/0/positions"].update(shape=[1, 1, 1, 1, 8, 3]))),
    "shape_disagrees_with_bytes": ("open", "need 24 bytes, manifest says 96",
                                   _edit(lambda m: m["blobs"]["levels/0/positions"].update(shape=[2, 3]))),
    "blob_oversized": ("open", "exceeds the limit",
                       _edit(lambda m: m["blobs"]["textures/0"].update(shape=[65536, 65536, 4],
                                                                        raw_nbytes=65536 * 65536 * 4))),
    "raw_blob_nbytes_disagree": ("open", "raw blob with nbytes != raw_nbytes",
                                 _edit(lambda m: m["blobs"]["levels/0/indices"].update(raw_nbytes=0, shape=[0, 3]))),
    # manifest structure
    "no_bounds": ("open", "manifest has no 'bounds'", _edit(lambda m: m.pop("bounds"))),
    "bounds_nan": ("open", "not valid JSON (NaN is not a JSON number)", _bounds_nan),
    "bounds_infinite": ("open", "bounds.center must be 3 finite numbers", _bounds_infinite),
    "bounds_radius_overflow": ("open", "bounds.radius must be a finite number >= 0", _overflow_radius),
    "alpha_cutoff_overflow": ("open", "alpha_cutoff must be a finite number", _overflow_int),
    "alpha_mode_unknown": ("open", "bad alpha_mode", _edit(_set("materials.0.alpha_mode", "ADDITIVE"))),
    "texture_blob_missing": ("open", "texture blob 'textures/9' missing",
                             _edit(_set("materials.0.base_color_texture", "textures/9"))),
    "no_levels": ("open", "must list 1 to 64 levels", _edit(_set("levels", []))),
    "too_many_levels": ("open", "must list 1 to 64 levels",
                        _edit(lambda m: m.update(levels=m["levels"][:1] * 65))),
    "level_index_wrong": ("open", "level 1 has index 7", _edit(_set("levels.1.index", 7))),
    "level_index_float": ("open", "level 0 has index 0.0", _edit(_set("levels.0.index", 0.0))),
    "level_error_infinite": ("open", "level 1: bad 'error_max'", _error_inf),
    "level_more_triangles": ("open", "level 1 has more triangles than level 0",
                             _edit(lambda m: (m["levels"][1].update(triangles=13),
                                              m["levels"][1]["groups"][0].update(count=13)))),
    "level_blob_missing": ("open", "blob 'levels/1/nope' missing", _edit(_set("levels.1.arrays.positions", "levels/1/nope"))),
    "level_array_unknown": ("open", "unknown array 'colors'", _edit(_set("levels.1.arrays.colors", "levels/1/positions"))),
    "groups_do_not_tile": ("open", "groups must tile the triangles in order", _edit(_set("levels.0.groups.0.first", 1))),
    "groups_first_float": ("open", "groups must tile the triangles in order", _edit(_set("levels.0.groups.0.first", 0.0))),
    "groups_cover_too_few": ("open", "groups cover 11 of 12 triangles", _edit(_set("levels.0.groups.0.count", 11))),
    "group_material_out_of_range": ("open", "group names a material out of range", _edit(_set("levels.0.groups.0.material", 3))),
    # partial packs (format 1.3)
    "partial_in_v1_1": ("open", "manifest key 'partial' needs format 1.3, the pack says 1.1", _partial(minor=1)),
    "partial_not_object": ("open", "manifest 'partial' must be an object or null", _partial(_set("partial", [1]))),
    "partial_no_levels_held": ("open", "partial lacks 'levels_held'",
                               _partial(lambda m: m["partial"].pop("levels_held"))),
    "partial_scene_newline": ("open", "partial.scene must be a printable string",
                              _partial(_set("partial.scene", "far.json\nx"))),
    "partial_scene_too_long": ("open", "partial.scene must be a printable string of 1 to 4096 characters",
                               _partial(_set("partial.scene", "x" * 4097))),
    "partial_sha_upper": ("open", "partial.scene_sha256 must be 64 lowercase hex digits",
                          _partial(_set("partial.scene_sha256", "A" * 64))),
    "partial_held_out_of_range": ("open", "partial.levels_held must be increasing level indices in 0..1",
                                  _partial(_set("partial.levels_held", [1, 2]))),
    "partial_held_unsorted": ("open", "partial.levels_held must be increasing level indices in 0..1",
                              _partial(_set("partial.levels_held", [1, 1]))),
    "partial_held_float": ("open", "partial.levels_held must be increasing level indices in 0..1",
                           _partial(_set("partial.levels_held", [1.0]))),
    "partial_held_names_no_arrays": ("open", "level 0: partial.levels_held lists it but it names no arrays",
                                     _partial(_set("partial.levels_held", [0, 1]))),
    "partial_unheld_names_arrays": ("open", "level 1: names arrays but partial.levels_held leaves it out",
                                    _partial(_set("partial.levels_held", []))),
    "partial_holds_nothing": ("open", "partial.levels_held is empty and there is no imposter",
                              _partial(lambda m: (m["partial"].update(levels_held=[]),
                                                  m["levels"][1].update(arrays=None)))),
    "arrays_null_in_full_pack": ("open", "level 0: arrays must name positions and indices",
                                 _edit(_set("levels.0.arrays", None))),
    # blob contents (re-checksummed): caught when the arrays are used
    "blob_checksum": ("use", "fails its checksum", _flip_byte(lambda b: _blob_start(b, "levels/0/positions") + 3)),
    "zlib_garbage": ("use", "does not decompress", _zlib_garbage),
    "zlib_length_lies": ("use", "does not decompress", _zlib_short),
    "index_out_of_range": ("use", "index 8 out of range for 8 vertices",
                           _blob("levels/0/indices", lambda a: np.where(a == 7, 8, a).astype("<u4").tobytes())),
    "positions_nan": ("use", "positions are not all finite",
                      _blob("levels/0/positions", lambda a: np.where(a > 0, np.nan, a).astype("<f4").tobytes())),
    "positions_wrong_dtype": ("use", "positions must be (8, 3) float32",
                              _blob("levels/0/positions", lambda a: a.astype("<f8").tobytes(), dtype="<f8",
                                    raw_nbytes=8 * 3 * 8)),
    "indices_wrong_shape": ("use", "indices must be (12, 3) uint32",
                            _blob("levels/0/indices", lambda a: a.reshape(-1).tobytes(), shape=[36])),
    "normals_wrong_shape": ("use", "normals must be (8, 3) float32",
                            _blob("levels/0/normals", lambda a: a[:4].tobytes(), shape=[4, 3], raw_nbytes=48)),
    "uvs_nan": ("use", "level 0: uvs are not all finite",
                _blob("levels/0/uvs", lambda a: np.where(a > 0.5, np.nan, a).astype("<f4").tobytes())),
    "normals_infinite": ("use", "level 0: normals are not all finite",
                         _blob("levels/0/normals", lambda a: np.where(a > 0, np.inf, a).astype("<f4").tobytes())),
    # checked at open since 0.2 (issue 14): what later code would choke on
    "texture_wrong_shape": ("open", "texture must be (H, W, 4) uint8",
                            _blob("textures/0", lambda a: a.reshape(16, 4).tobytes(), shape=[16, 4])),
    "texture_empty": ("open", "texture must be (H, W, 4) uint8 with H, W >= 1, found [0, 0, 4]",
                      _blob("textures/0", lambda a: b"", shape=[0, 0, 4])),
    "blob_over_blob_limit": ("open", "blob 'textures/0' exceeds the limit of one blob: it inflates to "
                                     "314,572,800 bytes, over the limit of 268,435,456 (--limit blob-bytes=N raises it)",
                             _edit(lambda m: m["blobs"]["textures/0"].update(shape=[8192, 9600, 4],
                                                                              raw_nbytes=8192 * 9600 * 4))),
    "pack_over_pack_limit": ("open", "its blobs exceed the limit of one pack: they inflate to",
                             _edit(_many_big_blobs)),
    "source_not_object": ("open", "manifest 'source' must be an object of strings", _edit(_set("source", [1, 2]))),
    "generator_not_string": ("open", "manifest 'generator' must be a string", _edit(_set("generator", {"a": 1}))),
    "up_axis_unknown": ("open", "manifest 'up_axis' must be an axis", _edit(_set("up_axis", "\x1b[2J"))),
    "area_ratio_infinite": ("open", "level 1: bad 'area_ratio'", _text_edit(b'"ratio":0.33', b'"area_ratio":1e999,"ratio":0.33')),
    "uv_source_unknown": ("open", "level 0: bad 'uv_source'", _edit(_set("levels.0.uv_source", 7))),
    "imposter_tile_2_70": ("open", "imposter: tile must be an integer in [1, 8192], not 1180591620717411303424",
                           _edit(_imposter(tile=2 ** 70))),
    "imposter_half_extent_10_400": ("open", "imposter: half_extent must be a finite number > 0, not 1000000",
                                    _edit(_imposter(half_extent=10 ** 400))),
    "imposter_alpha_bounds_2_70": ("open", "imposter: alpha_bounds must be 1 boxes within the 1-texel tile",
                                   _edit(_imposter(alpha_bounds=[[0, 0, 2 ** 70, 1]]))),
    "imposter_center_infinite": ("open", "imposter: center must be 3 finite numbers",
                                 _text_edit(b'"center":[0.25,0.25,0.25]', b'"center":[1e999,0,0]', _imposter())),
    "imposter_elevations_10_400": ("open", "imposter: needs 1-16 elevations and 1-64 azimuths (finite numbers)",
                                   _edit(_imposter(elevations_deg=[10 ** 400]))),
    "imposter_not_object": ("open", "manifest 'imposter' must be an object or null", _edit(_set("imposter", [1]))),
    # the bake's calibration (formats 1.5, 1.6: docs/imposters.md, "Slabs", "Alpha scale")
    "imposter_slab_scale_10_400": ("open", "imposter: slab_scale must be a number in [0.015625, 64] or a table",
                                   _labelled(_imposter(slab_scale=10 ** 400), 5)),
    "imposter_alpha_scale_2_70": ("open", "imposter: alpha_scale must be a number in [0.0625, 16] or a table",
                                  _labelled(_imposter(alpha_scale=2 ** 70), 6)),
    "imposter_alpha_scale_knots_differ": ("open", "imposter: alpha_scale table must list the slab_scale table's "
                                          "elevations_deg", _labelled(_imposter(
                                              slab_scale={"elevations_deg": [0.0, 10.0], "scale": [1.0, 2.0]},
                                              alpha_scale={"elevations_deg": [0.0, 20.0], "scale": [1.0, 1.0]}), 6)),
    "imposter_alpha_scale_in_1_5": ("open", "imposter: key 'alpha_scale' needs format 1.6",
                                    _labelled(_imposter(alpha_scale=0.5), 5)),
}


# ----------------------------------------------------------------------------------------------
# Defects of the meshopt encoding (format 1.4): built from base_pack_meshopt
# ----------------------------------------------------------------------------------------------

def _stream(region: bytes, entry: dict) -> bytes:
    """The meshopt stream of a blob (its stored bytes)."""
    return region[entry["offset"]:entry["offset"] + entry["nbytes"]]


def _put_stream(m: dict, region: bytes, name: str, stream: bytes, **meshopt) -> bytes:
    """Store ``stream`` as meshopt blob ``name``; ``meshopt`` overrides keys of its entry."""
    entry = dict(m["blobs"][name]["meshopt"])
    entry.update(meshopt)
    return put_blob(m, region, name, stream, encoding="meshopt", raw_nbytes=m["blobs"][name]["raw_nbytes"],
                    meshopt=entry)


def _m_stream(name: str, make: Callable[[bytes], bytes], **meshopt) -> Callable[[bytes], bytes]:
    """Replace a meshopt blob's stream by ``make(stream)`` (re-checksummed)."""
    def build(base: bytes) -> bytes:
        fields, m, region = split(base)
        m = copy.deepcopy(m)
        region = _put_stream(m, region, name, make(_stream(region, m["blobs"][name])), **meshopt)
        return assemble(m, region, minor=fields[2])
    return build


def _m_encode(name: str, make: Callable[[], tuple[bytes, dict]]) -> Callable[[bytes], bytes]:
    """Replace a meshopt blob by a valid stream of other content: ``make() -> (stream, entry fields)``."""
    def build(base: bytes) -> bytes:
        header, m, region = split(base)
        m = copy.deepcopy(m)
        stream, fields = make()
        region = _put_stream(m, region, name, stream, **fields)
        return assemble(m, region, minor=header[2])
    return build


def _m_entry(name: str, **fields) -> Callable[[dict], None]:
    def fn(m: dict) -> None:
        m["blobs"][name]["meshopt"].update(fields)
    return fn


def _m_quantized(name: str, **fields) -> Callable[[dict], None]:
    def fn(m: dict) -> None:
        m["blobs"][name]["meshopt"]["quantized"].update(fields)
    return fn


def _encoded_indices() -> tuple[bytes, dict]:
    import meshoptimizer

    idx = base_pack_arrays()[1]["levels/0/indices"]
    idx = np.where(idx == 7, 8, idx).astype(np.uint32).reshape(-1)
    return meshoptimizer.encode_index_buffer(idx, idx.size, 9), {}


def _encoded_padding() -> tuple[bytes, dict]:
    """The cube's quantized positions with a nonzero fourth (padding) component."""
    import meshoptimizer

    cube = base_pack_arrays()[1]["levels/0/positions"]
    q = np.zeros((8, 4), np.uint8)
    q[:, :3] = (cube + 1) / 2
    q[:, 3] = 1
    meshoptimizer.encode_vertex_version(0)
    return meshoptimizer.encode_vertex_buffer(q, 8, 4), {}


def _in_v1(minor: int) -> Callable[[bytes], bytes]:
    """The meshopt base labelled 1.``minor`` (header and manifest agreeing), re-checksummed."""
    return _labelled(lambda m: None, minor)


def _offset_infinite(base: bytes) -> bytes:
    _, m, region = split(base)
    text = canonical(m).replace(b'"offset":[-1.0,-1.0,-1.0]', b'"offset":[1e999,-1.0,-1.0]', 1)
    return assemble(None, region, mbytes=text, minor=4)


_POS, _IDX = "levels/0/positions", "levels/0/indices"

MESHOPT_DEFECTS: dict[str, tuple[str, str, Callable[[bytes], bytes]]] = {
    # the table (caught when the pack is opened, before any stream is read)
    "meshopt_in_v1_1_pack": ("open", "the meshopt encoding needs format 1.4, the pack says 1.1", _in_v1(1)),
    "meshopt_in_v1_3_pack": ("open", "the meshopt encoding needs format 1.4, the pack says 1.3", _in_v1(3)),
    "meshopt_entry_missing": ("open", "meshopt entry is missing", _edit(lambda m: m["blobs"][_POS].pop("meshopt"))),
    "meshopt_unknown_stream": ("open", "stream must be 'vertex' or 'index', not 'strip'",
                               _edit(_m_entry(_POS, stream="strip"))),
    "meshopt_count_float": ("open", "meshopt count must be a non-negative integer",
                            _edit(_m_entry(_POS, count=8.0))),
    "meshopt_stride_not_multiple_of_4": ("open", "stride must be 4 to 256 bytes in multiples of 4, not 6",
                                         _edit(_m_entry(_POS, stride=6))),
    "meshopt_count_disagrees_with_shape": ("open", "vertex stream of 9 vertices does not match shape [8, 3]",
                                           _edit(_m_entry(_POS, count=9))),
    "meshopt_decodes_over_limit": ("open", "stream decodes to 2147483648 bytes (limit 1073741824)",
                                   _edit(lambda m: (m["blobs"][_POS].update(shape=[1 << 23, 3], raw_nbytes=12 << 23),
                                                    m["blobs"][_POS]["meshopt"].update(count=1 << 23, stride=256)))),
    "meshopt_decodes_over_blob_limit": ("open", "stream exceeds the limit of one blob: it decodes to 536,870,912 "
                                                "bytes, over the limit of 268,435,456 (--limit blob-bytes=N raises it)",
                                        _edit(lambda m: (m["blobs"][_POS].update(shape=[1 << 22, 3], raw_nbytes=12 << 22),
                                                         m["blobs"][_POS]["meshopt"].update(count=1 << 22, stride=128)))),
    "meshopt_stream_too_short_for_count": ("open", "cannot hold 50331648 elements of 4 bytes",
                                           _edit(lambda m: (m["blobs"][_IDX].update(shape=[1 << 24, 3], raw_nbytes=12 << 24),
                                                            m["blobs"][_IDX]["meshopt"].update(count=3 << 24)))),
    "meshopt_stream_over_bound": ("open", "stream of 2044 bytes cannot hold 8 elements of 4 bytes",
                                  _m_stream(_POS, lambda s: s + b"\x00" * 2000)),
    "meshopt_index_not_triangles": ("open", "index stream of 35 indices does not fill shape",
                                    _edit(lambda m: (m["blobs"][_IDX].update(shape=[35], raw_nbytes=140),
                                                     m["blobs"][_IDX]["meshopt"].update(count=35)))),
    "meshopt_index_quantized": ("open", "index stream must decode to uint32",
                                _edit(_m_entry(_IDX, quantized={"dtype": "<u1"}))),
    "meshopt_quantized_not_float32": ("open", "quantized stream must decode to float32, not <f8",
                                      _edit(lambda m: m["blobs"][_POS].update(dtype="<f8", raw_nbytes=192))),
    "meshopt_quantized_dtype_unknown": ("open", "quantized dtype must be one of <u1, <u2, <u4, not '<f4'",
                                        _edit(_m_quantized(_POS, dtype="<f4"))),
    "meshopt_quantized_dtype_object": ("open", "quantized dtype must be one of <u1, <u2, <u4, not {'a': 1}",
                                       _edit(_m_quantized(_POS, dtype={"a": 1}))),  # found by fuzz_pack.py
    "meshopt_components_disagree": ("open", "3 components of <u1 are not 4 bytes for 3 values",
                                    _edit(_m_quantized(_POS, components=3))),
    "meshopt_step_not_power_of_two": ("open", "quantized steps must be powers of two a float32 holds",
                                      _edit(_m_quantized(_POS, step=[3.0, 2.0, 2.0]))),
    "meshopt_offset_infinite": ("open", "quantized offsets must be finite numbers", _offset_infinite),
    # JSON integers too large for a float (found by benchmarks/fuzz_pack.py: an OverflowError)
    "meshopt_step_huge_integer": ("open", "quantized steps must be powers of two a float32 holds",
                                  _edit(_m_quantized(_POS, step=[10 ** 400, 2.0, 2.0]))),
    "meshopt_offset_huge_integer": ("open", "quantized offsets must be finite numbers",
                                    _edit(_m_quantized(_POS, offset=[10 ** 400, 0.0, 0.0]))),
    "meshopt_step_below_float32": ("open", "quantized steps must be powers of two a float32 holds",
                                   _edit(_m_quantized(_POS, step=[2.0 ** -160, 2.0, 2.0]))),
    # the stream (caught when the level is used)
    "meshopt_level_shape_disagrees": ("use", "level 0: positions must be (8, 3) float32, found (9, 3) float32",
                                      _edit(lambda m: (m["blobs"][_POS].update(shape=[9, 3], raw_nbytes=108),
                                                       m["blobs"][_POS]["meshopt"].update(count=9)))),
    "meshopt_not_a_stream": ("use", "is not a meshopt vertex stream (first byte 0x00)",
                             _m_stream(_POS, lambda s: b"\x00" + s[1:])),
    "meshopt_stream_version_newer": ("use", "meshopt vertex stream version 5 is newer than this reader",
                                     _m_stream(_POS, lambda s: b"\xa5" + s[1:])),
    "meshopt_index_stream_version_newer": ("use", "meshopt index stream version 2 is newer than this reader",
                                           _m_stream(_IDX, lambda s: b"\xe2" + s[1:])),
    "meshopt_stream_corrupt": ("use", "meshopt stream does not decode",
                               _m_stream(_IDX, lambda s: s[:1] + b"\xff" * (len(s) - 1))),
    "meshopt_indices_out_of_range": ("use", "index 8 out of range for 8 vertices", _m_encode(_IDX, _encoded_indices)),
    "meshopt_padding_not_zero": ("use", "meshopt padding components are not zero", _m_encode(_POS, _encoded_padding)),
    "meshopt_dequantized_infinite": ("open", "quantized values would exceed float32",
                                     _edit(_m_quantized(_POS, step=[2.0 ** 127] * 3, offset=[3e38, 0.0, 0.0]))),
    "meshopt_stream_cut_short": ("use", "meshopt stream does not decode", _m_stream(_IDX, lambda s: s[:-1])),
    "meshopt_stream_one_byte_long": ("use", "meshopt stream does not decode",
                                     _m_stream(_POS, lambda s: s + b"\x00")),
}


# ----------------------------------------------------------------------------------------------
# Mutations for the fuzzers (tests/test_pack_untrusted.py, benchmarks/fuzz_pack.py)
# ----------------------------------------------------------------------------------------------

HOSTILE_VALUES: list[Any] = [
    0, -1, 1, 3, 12, 64, 2**31 - 1, 2**31, 2**32, 2**63, 2**64, -(2**63), 10**400,
    0.0, -0.0, 0.5, 1e308, -1e308, float("inf"), float("-inf"), float("nan"),
    "", "x", "../x", "../../etc/passwd", "/etc/passwd", "C:\\x", "a\n", "\u0000", "levels/0/positions",
    "textures/0", "<f4", "|O", ">f4", "zlib", "raw", "OPAQUE", "x" * 300,
    None, True, False, [], {}, [0], [1, 2, 3], [[1]] * 5, {"a": 1}, [0.0, 0.0, 0.0],
]


def json_paths(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every path (tuple of keys / indices) to a node of a JSON value, the root excluded."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            out.append(prefix + (k,))
            out.extend(json_paths(v, prefix + (k,)))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out.append(prefix + (i,))
            out.extend(json_paths(v, prefix + (i,)))
    return out


def _get(node: Any, path: tuple) -> Any:
    for k in path:
        node = node[k]
    return node


def _hostile(rng, manifest: dict) -> Any:
    r = rng.random()
    if r < 0.55:
        return copy.deepcopy(rng.choice(HOSTILE_VALUES))
    if r < 0.8:  # a value from elsewhere in the manifest: plausible but wrong
        return copy.deepcopy(_get(manifest, rng.choice(json_paths(manifest))))
    if r < 0.9:
        return rng.randint(-(2**33), 2**33)
    return rng.uniform(-1e6, 1e6)


def mutate(base: bytes, rng, kind: str | None = None) -> tuple[str, bytes]:
    """One random mutation of a valid pack; returns (kind, bytes).  ``rng``: a ``random.Random``."""
    kind = kind or rng.choice(MUTATIONS)
    fields, m, region = split(base)
    m = copy.deepcopy(m)
    data_start = len(base) - len(region)
    if kind == "flip":
        b = bytearray(base)
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] ^= rng.randint(1, 255)
        return kind, bytes(b)
    if kind == "truncate":
        cuts = [HEADER.size, data_start] + [data_start + e["offset"] + e["nbytes"] for e in m["blobs"].values()]
        n = rng.choice(cuts) + rng.randint(-3, 3) if rng.random() < 0.5 else rng.randrange(len(base))
        return kind, base[:max(0, n)]
    if kind == "extend":
        return kind, base + bytes(rng.randrange(256) for _ in range(rng.randint(1, 200)))
    if kind == "header":
        magic, major, minor, flags, mlen, digest = fields
        choice = rng.randrange(4)
        major = rng.choice([0, 1, 2, 65535]) if choice == 0 else major
        minor = rng.choice([0, 1, 2, 65535]) if choice == 1 else minor
        flags = rng.choice([1, 2**31]) if choice == 2 else flags
        mlen = mlen + rng.randint(-70, 70) if choice == 3 else None
        mbytes = canonical(m)
        if (major, minor) != (fields[1], fields[2]):
            m["version"] = f"{major}.{minor}" if rng.random() < 0.7 else m["version"]
            mbytes = canonical(m)
        return kind, assemble(None, region, mbytes=mbytes, major=major, minor=minor, flags=flags,
                              mlen=None if mlen is None else max(0, mlen))
    if kind == "set":
        for _ in range(rng.randint(1, 3)):
            path = rng.choice(json_paths(m))
            parent = _get(m, path[:-1])
            parent[path[-1]] = _hostile(rng, m)
        return kind, assemble(m, region, minor=fields[2])
    if kind == "delete":
        path = rng.choice(json_paths(m))
        parent = _get(m, path[:-1])
        del parent[path[-1]]
        return kind, assemble(m, region, minor=fields[2])
    if kind == "insert":
        path = rng.choice([p for p in json_paths(m) if isinstance(_get(m, p), (dict, list))] or [()])
        node = _get(m, path)
        if isinstance(node, dict):
            node[rng.choice(["offset", "shape", "dtype", "imposter", "colors", "x", "version"])] = _hostile(rng, m)
        elif isinstance(node, list):
            node.insert(rng.randint(0, len(node)), copy.deepcopy(rng.choice(node)) if node and rng.random() < 0.6
                        else _hostile(rng, m))
        return kind, assemble(m, region, minor=fields[2])
    if kind == "text":
        text = bytearray(canonical(m))
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(text))
            op = rng.randrange(3)
            if op == 0:
                text[i] = rng.choice(b'{}[]":,0123456789-.eE ntfu\\\xff')
            elif op == 1:
                del text[i]
            else:
                text.insert(i, rng.choice(b'{}[]":,0123456789-.eE'))
        return kind, assemble(None, region, mbytes=bytes(text), minor=fields[2])
    if kind == "blob":
        name = rng.choice(sorted(m["blobs"]))
        e = m["blobs"][name]
        raw = bytearray(region[e["offset"]:e["offset"] + e["nbytes"]])
        if e["encoding"] == "meshopt":
            return kind, assemble(m, _mutate_meshopt(m, region, name, bytes(raw), rng), minor=fields[2])
        if e["encoding"] == "zlib" and rng.random() < 0.5:
            raw = bytearray(zlib.decompress(bytes(raw)))
            e = dict(e, encoding="raw")
        op = rng.randrange(4)
        if op == 0 and raw:
            for _ in range(rng.randint(1, 6)):
                raw[rng.randrange(len(raw))] = rng.randrange(256)
        elif op == 1:
            raw = raw[:rng.randrange(len(raw) + 1)]
        elif op == 2:
            raw += bytes(rng.randrange(256) for _ in range(rng.choice([1, 4, 12, 64])))
        else:  # a plausible array with hostile values
            itemsize = np.dtype(e["dtype"]).itemsize
            vals = rng.choice([[np.nan], [np.inf], [2**32 - 1], [1e30], [-1], [8], [2**31]])
            arr = np.resize(np.array(vals, dtype=np.float64), len(raw) // itemsize)
            with np.errstate(all="ignore"):
                raw = bytearray(arr.astype(np.dtype(e["dtype"])).tobytes())
        keep_shape = rng.random() < 0.5
        fields_ = {"encoding": e["encoding"]} if e["encoding"] == "raw" else {}
        if e["encoding"] == "zlib":
            data = zlib.compress(bytes(raw), 6)
            fields_ = {"encoding": "zlib", "raw_nbytes": len(raw)}
        else:
            data = bytes(raw)
        if not keep_shape:
            itemsize = np.dtype(e["dtype"]).itemsize
            fields_["shape"] = [len(raw) // itemsize] if len(raw) % itemsize == 0 else e["shape"]
        region = put_blob(m, region, name, data, **fields_)
        return kind, assemble(m, region, minor=fields[2])
    if kind == "size":  # a blob declared near (or past) a size limit, its payload small: never inflated
        from instlod.runtime.limits import DEFAULT  # noqa: PLC0415

        name = rng.choice(sorted(m["blobs"]))
        e = m["blobs"][name]
        target = rng.choice([DEFAULT.blob_bytes - 1, DEFAULT.blob_bytes, DEFAULT.blob_bytes + 1,
                             DEFAULT.pack_bytes, 2 ** 32, 2 ** 40, rng.randint(65, 1 << 30)])
        item = np.dtype(e["dtype"]).itemsize
        count = max(1, target // item)
        shape = [count] if rng.random() < 0.5 or count < 4 else [count // 4, 4]
        payload = zlib.compress(bytes(rng.randrange(256) for _ in range(rng.randint(0, 64))))
        region = put_blob(m, region, name, payload, encoding="zlib", shape=shape,
                          raw_nbytes=int(np.prod(shape)) * item if rng.random() < 0.8 else target)
        return kind, assemble(m, region, minor=fields[2])
    if kind == "imposter":  # an imposter entry (valid, or nearly) with hostile fields
        entry = {"version": 1, "tile": 4, "elevations_deg": [10.0], "azimuths_deg": [0.0],
                 "center": [0.0, 0.0, 0.0], "half_extent": 1.0, "alpha_bounds": [[0, 0, 4, 4]],
                 "sphere_radius": 1.0,
                 "blobs": {"albedo": "textures/0", "normal": "imposter/normal", "depth": "imposter/depth"}}
        region = put_blob(m, region, "imposter/normal", np.zeros((4, 4, 3), np.uint8).tobytes(), dtype="<u1",
                          shape=[4, 4, 3])
        depth = np.full((4, 4), np.inf if rng.random() < 0.5 else 0.0, np.float32)
        region = put_blob(m, region, "imposter/depth", depth.astype("<f4").tobytes(), dtype="<f4", shape=[4, 4])
        for _ in range(rng.randint(0, 3)):
            key = rng.choice(sorted(entry) + ["depth_reference", "slab_scale", "alpha_scale"])
            entry[key] = rng.choice([2 ** 70, 10 ** 400, -1, 0, 8193, [], [1e308], [[0, 0, 4, 4]] * 2, "x", None,
                                     {"albedo": "textures/0"}, [10.0, 89.5], 1e-300, 0.5, 3.0,
                                     {"elevations_deg": [0.0, 10.0], "scale": [0.5, 2.0]},
                                     {"elevations_deg": [10.0, 0.0], "scale": [1.0, 1.0]},
                                     {"elevations_deg": [0.0], "scale": [2 ** 70]},
                                     {"elevations_deg": [0.0, 10.0], "scale": [1.0]}]) \
                if rng.random() < 0.8 else _hostile(rng, m)
        m["imposter"] = entry
        if rng.random() < 0.5:  # labelled 1.6, so that the calibration keys are read, not refused
            fields = (fields[0], fields[1], 6) + tuple(fields[3:])
            m["version"] = "1.6"
        text = canonical(m)
        if rng.random() < 0.3:  # numbers JSON cannot write: 1e999 parses as inf
            text = text.replace(b'"half_extent":1.0', b'"half_extent":1e999', 1) if rng.random() < 0.5 else \
                text.replace(b'"sphere_radius":1.0', b'"sphere_radius":1e999', 1)
        return kind, assemble(None, region, mbytes=text, minor=fields[2])
    if kind == "texture":  # a texture of odd shape or dtype, re-checksummed
        shape = rng.choice([[0, 0, 4], [0, 4, 4], [4, 0, 4], [4, 4, 3], [4, 4], [1, 1, 4], [4, 4, 4, 1], [2, 2, 4]])
        dtype = rng.choice(["<u1", "<u1", "<f4", "<u2"])
        raw = bytes(rng.randrange(256) for _ in range(int(np.prod(shape)) * np.dtype(dtype).itemsize))
        region = put_blob(m, region, "textures/0", zlib.compress(raw), encoding="zlib", shape=shape, dtype=dtype,
                          raw_nbytes=len(raw))
        return kind, assemble(m, region, minor=fields[2])
    raise ValueError(f"unknown mutation {kind!r}")


def _mutate_meshopt(m: dict, region: bytes, name: str, stored: bytes, rng) -> bytes:
    """A meshopt blob's stream mutated (re-checksummed, so the stream checks run): bytes changed (often
    the codec byte), the stream cut or extended, or replaced by a valid stream of hostile values (NaN,
    huge, out-of-range indices).  Returns the new region."""
    e = m["blobs"][name]
    op = rng.randrange(3)
    if op == 2:  # a valid stream of hostile values
        from instlod.runtime import codec

        shape = e["shape"]
        vals = rng.choice([[np.nan], [np.inf], [1e30], [-1.0], [8.0], [2.0 ** 31], [2.0 ** 32 - 1]])
        with np.errstate(all="ignore"):
            arr = np.resize(np.array(vals, np.float64), int(np.prod(shape))).astype(np.dtype(e["dtype"]))
        try:
            if e["meshopt"]["stream"] == "index":
                data, entry = codec.encode_triangles(arr.reshape(-1, 3))
            else:
                data, entry = codec.encode_vertices(arr.reshape(shape))
        except ValueError:
            return region
        return put_blob(m, region, name, data, encoding="meshopt", raw_nbytes=e["raw_nbytes"], meshopt=entry)
    stream = bytearray(stored)
    if op == 0 and stream:
        for _ in range(rng.randint(1, 6)):
            stream[0 if rng.random() < 0.15 else rng.randrange(len(stream))] = rng.randrange(256)
    elif op == 1:
        stream = stream[:rng.randrange(len(stream) + 1)] if rng.random() < 0.5 else \
            stream + bytes(rng.randrange(256) for _ in range(rng.choice([1, 4, 16])))
    return put_blob(m, region, name, bytes(stream), encoding="meshopt", raw_nbytes=e["raw_nbytes"],
                    meshopt=e["meshopt"])


MUTATIONS = ["flip", "truncate", "extend", "header", "set", "delete", "insert", "text", "blob", "size",
             "imposter", "texture"]


def exercise(path: Path, *, imposter: bool = True, limits=None) -> str:
    """Open a pack (within ``limits``: default the reader's) and use everything a renderer and
    ``instlod info`` would.  Returns "valid" or "rejected" (PackFormatError); any other exception
    propagates: that is a finding."""
    from instlod.runtime.errors import PackFormatError
    from instlod.runtime.pack import json_safe, load_pack

    try:
        pack = load_pack(path, limits=limits)
        for lv in pack.levels:
            if not lv.held:  # a partial pack: the file has no arrays for it (LevelNotHeldError)
                continue
            lv.positions, lv.indices, lv.normals, lv.uvs
            lv.face_materials()
            for g in range(len(lv.groups)):
                lv.group_indices(g)
        for mat in pack.materials:
            mat.base_color_texture
        info = pack.info()
        # What a renderer relies on without checking again: finite numbers, integer counts.
        assert np.isfinite(pack.center).all() and np.isfinite(pack.bbox_min).all() \
            and np.isfinite(pack.bbox_max).all() and np.isfinite(pack.radius), "non-finite bounds"
        for lv in pack.levels:
            assert type(lv.index) is int and np.isfinite([lv.error_max, lv.error_rms]).all(), "bad level numbers"
            assert all(type(x) is int for g in lv.groups for x in g), "non-integer group"
        for mat in pack.materials:
            assert all(type(x) is float for x in mat.base_color_factor), "non-float colour"
            assert np.isfinite([mat.alpha_cutoff, *mat.base_color_factor]).all(), "non-finite material"
        assert isinstance(info["levels"], list)
        # instlod info --json: always valid JSON (no NaN/Infinity); its text: strings only
        json.loads(json.dumps(json_safe(info), allow_nan=False), parse_constant=_no_constant)
        assert all(isinstance(x, str) for x in (info["format"], info["version"], info["up_axis"]))
        assert info["generator"] is None or isinstance(info["generator"], str)
        assert all(isinstance(v, str) for v in info["source"].values())
        for lv in pack.levels:
            if lv.uvs is not None:
                assert np.isfinite(lv.uvs).all(), "non-finite UVs"
        for mat in pack.materials:
            tex = mat.base_color_texture
            assert tex is None or (tex.ndim == 3 and tex.shape[0] >= 1 and tex.shape[1] >= 1), "empty texture"
        if imposter and pack.imposter is not None:
            imp = pack.imposter
            for attr in ("albedo", "normal", "depth"):
                getattr(imp, attr, None)
            imp.nearest_view(np.array([0.0, 0.0, 1.0]))
            imp.texel_points(0), imp.surface_points(0), imp.project(0, np.zeros((2, 3)))
    except PackFormatError:
        return "rejected"
    return "valid"


def _no_constant(name: str):
    raise AssertionError(f"{name} in instlod info --json")


def build_all() -> dict[str, tuple[str, str, bytes]]:
    """name -> (when, expected substring, bytes), from the base packs written to a temporary folder."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        base = base_pack(Path(tmp) / "base.lodpack")
        base14 = base_pack_meshopt(Path(tmp) / "base14.lodpack")
    out = {name: (when, expect, build(base)) for name, (when, expect, build) in DEFECTS.items()}
    out.update({name: (when, expect, build(base14)) for name, (when, expect, build) in MESHOPT_DEFECTS.items()})
    return out


def write_corpus(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rows = ["# file\twhen\texpected message substring (generated by make_corpus.py; do not edit)"]
    for name, (when, expect, data) in build_all().items():
        (folder / f"{name}.lodpack").write_bytes(data)
        rows.append(f"{name}.lodpack\t{when}\t{json.dumps(expect)[1:-1]}")
    (folder / "EXPECTED.tsv").write_text("\n".join(rows) + "\n")


if __name__ == "__main__":
    write_corpus(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
    print(f"wrote {len(DEFECTS) + len(MESHOPT_DEFECTS)} files to {sys.argv[1] if len(sys.argv) > 1 else HERE}")
