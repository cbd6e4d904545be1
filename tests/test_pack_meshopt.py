"""The meshopt blob encoding of pack format 1.4 (runtime/codec.py): exact, as small as its grid allows,
and checked before anything is allocated.  The hostile files are in tests/corpus (``meshopt_*``)."""
from __future__ import annotations

import ctypes
import tracemalloc

import numpy as np
import pytest

from instlod.runtime import PackFormatError, load_pack
from instlod.runtime import codec
from instlod.runtime.pack import write_pack


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.uint8)


def _pack(path, positions, indices, *, normals=None, how="meshopt", version=None):
    arrays = {"levels/0/positions": positions, "levels/0/indices": indices}
    names = {"positions": "levels/0/positions", "indices": "levels/0/indices"}
    if normals is not None:
        arrays["levels/0/normals"] = normals
        names["normals"] = "levels/0/normals"
    m = {"bounds": {"center": [0, 0, 0], "radius": 1.0, "min": [-1, -1, -1], "max": [1, 1, 1]},
         "materials": [{"name": "m", "base_color_factor": [1, 1, 1, 1], "alpha_mode": "OPAQUE",
                        "alpha_cutoff": 0.5, "double_sided": False, "base_color_texture": None}],
         "levels": [{"index": 0, "triangles": len(indices), "vertices": len(positions), "error_max": 0.0,
                     "error_rms": 0.0, "arrays": names, "groups": [{"material": 0, "first": 0, "count": len(indices)}]}],
         "imposter": None}
    compress = {n: ("meshopt_triangles" if n.endswith("indices") and how else how) for n in arrays}
    write_pack(path, m, arrays, compress=compress, version=version)
    return load_pack(path)


# --- what the writer chooses -----------------------------------------------------------------

def test_values_on_a_power_of_two_grid_become_the_narrowest_exact_integers():
    a = np.array([[0.0, -2.0, 0.25], [0.5, 2.0, 0.75], [1.0, 0.0, 0.5]], np.float32)
    stored, entry = codec.encode_vertices(a)
    assert entry["quantized"] == {"dtype": "<u1", "components": 4, "step": [0.5, 2.0, 0.25],
                                  "offset": [0.0, -2.0, 0.25]}
    assert (entry["stream"], entry["count"], entry["stride"]) == ("vertex", 3, 4)
    back = codec.decode("x", {"meshopt": entry, "shape": [3, 3], "dtype": "<f4"}, stored, ValueError)
    np.testing.assert_array_equal(_bits(back), _bits(a))


@pytest.mark.parametrize("span, dtype, components", [(255, "<u1", 4), (256, "<u2", 4), (65535, "<u2", 4),
                                                     (65536, "<u4", 3), (2 ** 24, "<u4", 3)])
def test_the_integer_type_is_the_narrowest_that_holds_the_span(span, dtype, components):
    a = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 2.0], [float(span), 1.0, 2.0]], np.float32)  # step 1 in x
    _, entry = codec.encode_vertices(a)
    q = entry["quantized"]
    assert (q["dtype"], q["components"], q["step"][0]) == (dtype, components, 1.0)


def test_arbitrary_floats_are_stored_as_floats_bit_for_bit():
    a = np.random.default_rng(1).normal(size=(300, 3)).astype(np.float32)
    stored, entry = codec.encode_vertices(a)
    assert entry["quantized"] is None and entry["stride"] == 12
    back = codec.decode("x", {"meshopt": entry, "shape": [300, 3], "dtype": "<f4"}, stored, ValueError)
    np.testing.assert_array_equal(_bits(back), _bits(a))


def test_a_negative_zero_keeps_the_floats_as_they_are():
    a = np.array([[0.0, 1.0], [-0.0, 2.0]], np.float32)
    stored, entry = codec.encode_vertices(a)
    assert entry["quantized"] is None  # q * step + offset cannot give -0.0
    back = codec.decode("x", {"meshopt": entry, "shape": [2, 2], "dtype": "<f4"}, stored, ValueError)
    assert np.signbit(back[1, 0]) and _bits(back).tolist() == _bits(a).tolist()


def test_a_grid_that_needs_more_than_32_bits_keeps_the_floats():
    a = np.array([[2.0 ** -30], [2.0 ** 10]], np.float32)  # lsb 2^-30, span 2^40 steps
    assert codec.encode_vertices(a)[1]["quantized"] is None


def test_triangles_keep_their_order_and_winding_the_codec_may_rotate_them():
    rng = np.random.default_rng(2)
    idx = rng.integers(0, 400, (700, 3)).astype(np.uint32)
    stored, entry = codec.encode_triangles(idx)
    assert (entry["stream"], entry["count"], entry["stride"], entry["quantized"]) == ("index", 2100, 4, None)
    back = codec.decode("t", {"meshopt": entry, "shape": [700, 3], "dtype": "<u4"}, stored, ValueError)
    rotated = np.logical_or.reduce([(back == np.roll(idx, k, axis=1)).all(axis=1) for k in range(3)])
    assert back.shape == (700, 3) and rotated.all()


def test_stream_bounds_are_meshoptimizers_and_real_streams_lie_within_them():
    from meshoptimizer._loader import lib  # the package's own bound functions, to check ours against

    lib.meshopt_encodeVertexBufferBound.restype = ctypes.c_size_t
    lib.meshopt_encodeIndexBufferBound.restype = ctypes.c_size_t
    for count in (1, 15, 16, 255, 256, 257, 10_000):
        for stride in (4, 8, 12, 16, 64, 256):
            assert codec.vertex_stream_bounds(count, stride)[1] == lib.meshopt_encodeVertexBufferBound(count, stride)
        assert codec.index_stream_bounds(3 * count)[1] == lib.meshopt_encodeIndexBufferBound(3 * count, 2 ** 32)
    rng = np.random.default_rng(3)
    for n in (1, 17, 300, 5000):
        for a in (np.zeros((n, 4), np.float32), rng.normal(size=(n, 3)).astype(np.float32)):
            for version in (0, 1):
                stream, e = codec.encode_vertices(a, version=version)
                lo, hi = codec.vertex_stream_bounds(e["count"], e["stride"])
                assert lo <= len(stream) <= hi and stream[0] == 0xA0 | version
        stream, e = codec.encode_triangles(np.zeros((n, 3), np.uint32))
        lo, hi = codec.index_stream_bounds(e["count"])
        assert lo <= len(stream) <= hi and stream[0] == 0xE1


# --- packs ---------------------------------------------------------------------------------

def test_a_meshopt_pack_is_version_1_4_and_reads_back_what_was_written(tmp_path):
    pos = (np.round(np.random.default_rng(4).uniform(-1, 1, (500, 3)) * 2 ** 12) / 2 ** 12 + 0.0).astype(np.float32)
    idx = np.random.default_rng(5).integers(0, 500, (800, 3)).astype(np.uint32)
    nrm = pos / np.maximum(np.linalg.norm(pos, axis=1, keepdims=True), 1e-6)
    pack = _pack(tmp_path / "a.lodpack", pos, idx, normals=nrm)
    assert pack.version == (1, 4) and pack.manifest["version"] == "1.4"
    lv = pack.levels[0]
    assert pack.loaded_bytes == 0
    np.testing.assert_array_equal(_bits(lv.positions), _bits(pos))
    np.testing.assert_array_equal(_bits(lv.normals), _bits(nrm))
    assert lv.positions.dtype == np.float32 and not lv.positions.flags.writeable
    assert pack.loaded_bytes == pos.nbytes + idx.nbytes + nrm.nbytes  # decoded arrays, not stored bytes
    blobs = pack.manifest["blobs"]
    assert blobs["levels/0/positions"]["meshopt"]["quantized"]["dtype"] == "<u2"
    assert blobs["levels/0/positions"]["nbytes"] < 0.6 * pos.nbytes  # random 13-bit values: little to gain


def test_the_same_content_gives_identical_meshopt_bytes(tmp_path):
    pos = np.random.default_rng(6).normal(size=(64, 3)).astype(np.float32)
    idx = np.arange(60, dtype=np.uint32).reshape(20, 3)
    _pack(tmp_path / "a.lodpack", pos, idx)
    _pack(tmp_path / "b.lodpack", pos, idx)
    assert (tmp_path / "a.lodpack").read_bytes() == (tmp_path / "b.lodpack").read_bytes()


def test_the_writer_refuses_meshopt_in_a_version_before_1_4(tmp_path):
    pos = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match=r"the meshopt encoding \(blob 'levels/0/indices'\) needs format 1.4, not 1.1"):
        _pack(tmp_path / "a.lodpack", pos, np.array([[0, 1, 2]], np.uint32), version=(1, 1))


def test_an_empty_array_asked_for_meshopt_is_stored_raw(tmp_path):
    pack = _pack(tmp_path / "a.lodpack", np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32))
    assert {b["encoding"] for b in pack.manifest["blobs"].values()} == {"raw"} and pack.version == (1, 1)
    assert pack.levels[0].positions.shape == (0, 3)


def test_a_table_claiming_millions_of_triangles_is_refused_at_open_without_allocating(tmp_path):
    """The declared decoded size is checked against the stream's length (meshopt's minimum) before a
    byte is read: a small file cannot make the reader allocate what its table claims."""
    import copy  # noqa: PLC0415
    import importlib.util  # noqa: PLC0415
    from pathlib import Path  # noqa: PLC0415

    spec = importlib.util.spec_from_file_location("mc", Path(__file__).parent / "corpus" / "make_corpus.py")
    mc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mc)
    fields, m, region = mc.split(mc.base_pack_meshopt(tmp_path / "b.lodpack"))
    m = copy.deepcopy(m)
    n = 20_000_000
    m["levels"][0].update(triangles=n)
    m["levels"][0]["groups"][0]["count"] = n
    m["levels"][1].update(triangles=4)
    m["blobs"]["levels/0/indices"].update(shape=[n, 3], raw_nbytes=12 * n)
    m["blobs"]["levels/0/indices"]["meshopt"].update(count=3 * n)
    path = tmp_path / "claims.lodpack"
    path.write_bytes(mc.assemble(m, region, minor=4))
    tracemalloc.start()
    try:
        with pytest.raises(PackFormatError, match="cannot hold 60000000 elements"):
            load_pack(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1 << 20 and "\n" not in str(path)


def test_a_level_whose_table_disagrees_is_refused_before_its_stream_is_decoded(tmp_path):
    pos = np.zeros((4, 3), np.float32)
    pack = _pack(tmp_path / "a.lodpack", pos, np.array([[0, 1, 2]], np.uint32))
    pack.levels[0].vertices = 5  # as if the manifest said 5 vertices
    with pytest.raises(PackFormatError, match=r"level 0: positions must be \(5, 3\) float32, found \(4, 3\)"):
        pack.levels[0].positions
    assert pack._reader.bytes_read == 0


# --- bytes per part (instlod info) ------------------------------------------------------------

def test_parts_count_every_byte_of_the_file_once(tmp_path):
    from instlod.runtime.pack import ALIGN, HEADER  # noqa: PLC0415

    pos = np.zeros((40, 3), np.float32)
    idx = np.zeros((10, 3), np.uint32)
    arrays = {"levels/0/positions": pos, "levels/0/indices": idx, "textures/0": np.zeros((2, 2, 4), np.uint8),
              "imposter/depth": np.zeros((3, 5), np.float32), "extra/x": np.zeros(7, np.uint8)}
    m = {"bounds": {"center": [0, 0, 0], "radius": 1.0, "min": [-1, -1, -1], "max": [1, 1, 1]},
         "materials": [{"name": "m", "base_color_factor": [1, 1, 1, 1], "alpha_mode": "OPAQUE", "alpha_cutoff": 0.5,
                        "double_sided": False, "base_color_texture": "textures/0"}],
         "levels": [{"index": 0, "triangles": 10, "vertices": 40, "error_max": 0.0, "error_rms": 0.0,
                     "arrays": {"positions": "levels/0/positions", "indices": "levels/0/indices"},
                     "groups": [{"material": 0, "first": 0, "count": 10}]}], "imposter": None}
    write_pack(tmp_path / "p.lodpack", m, arrays,
               compress={"levels/0/positions": "meshopt", "levels/0/indices": "meshopt_triangles",
                         "textures/0": True})
    pack = load_pack(tmp_path / "p.lodpack")
    parts = pack.parts()
    blobs = pack.manifest["blobs"]
    mlen = HEADER.unpack_from((tmp_path / "p.lodpack").read_bytes())[4]
    assert parts["manifest"]["bytes"] == HEADER.size + mlen + (-(HEADER.size + mlen)) % ALIGN
    assert parts["levels"] == {"bytes": blobs["levels/0/positions"]["nbytes"] + blobs["levels/0/indices"]["nbytes"],
                               "decoded_bytes": 40 * 12 + 10 * 12, "encodings": ["meshopt"]}
    assert parts["textures"] == {"bytes": blobs["textures/0"]["nbytes"], "decoded_bytes": 16, "encodings": ["zlib"]}
    assert parts["atlas"] == {"bytes": 60, "decoded_bytes": 60, "encodings": ["raw"]}
    assert parts["other"] == {"bytes": 7, "decoded_bytes": 7, "encodings": ["raw"]}
    assert sum(p["bytes"] for p in parts.values()) == (tmp_path / "p.lodpack").stat().st_size
    assert pack.info()["parts"] == parts


def test_info_shows_bytes_per_part_in_its_table(tmp_path):
    from click.testing import CliRunner  # noqa: PLC0415

    from instlod.cli.main import main  # noqa: PLC0415

    _pack(tmp_path / "a.lodpack", np.zeros((4, 3), np.float32), np.array([[0, 1, 2]], np.uint32))
    r = CliRunner().invoke(main, ["info", str(tmp_path / "a.lodpack")])
    assert r.exit_code == 0, r.output
    lines = r.stdout.splitlines()
    head = next(i for i, line in enumerate(lines) if line.split()[:3] == ["part", "bytes", "decoded"])
    rows = {line.split()[0]: line.split() for line in lines[head + 1:head + 7]}
    assert list(rows) == ["manifest", "levels", "textures", "atlas", "other", "padding"]
    parts = load_pack(tmp_path / "a.lodpack").parts()
    assert rows["levels"][1:] == [f"{parts['levels']['bytes']:,}", "60", "meshopt"]
    assert rows["atlas"][1:] == ["0", "0", "-"]


# --- the compiled decoder against numpy's -----------------------------------------------------

def _quantized_stream(q: np.ndarray, k: int, step, offset):
    """(stream, blob entry) of integers ``q`` (n, comps) as a quantized vertex stream of k values."""
    import meshoptimizer as mo

    q = np.ascontiguousarray(q)
    stride = q.shape[1] * q.dtype.itemsize
    mo.encode_vertex_version(1)
    stream = mo.encode_vertex_buffer(q, q.shape[0], stride)
    quant = {"dtype": {1: "<u1", 2: "<u2", 4: "<u4"}[q.dtype.itemsize], "components": q.shape[1], "step": list(step), "offset": list(offset)}
    entry = {"stream": "vertex", "count": q.shape[0], "stride": stride, "quantized": quant}
    return stream, {"meshopt": entry, "shape": [q.shape[0], k], "dtype": "<f4", "nbytes": len(stream)}


def _both_decoders(monkeypatch, name, blob, stream):
    """(compiled result or exception text, numpy result or exception text)."""
    from tests.conftest import NATIVE_OK

    compiled = codec._fused_decoder()
    if not NATIVE_OK or compiled is None:
        pytest.skip("the compiled library is not built")
    out = []
    for fused in (compiled, None):
        monkeypatch.setattr(codec, "_FUSED", [fused])
        try:
            out.append(codec.decode(name, blob, stream, PackFormatError))
        except PackFormatError as err:
            out.append(str(err))
    monkeypatch.setattr(codec, "_FUSED", [compiled])
    return out


@pytest.mark.parametrize("dtype, comps, k", [(np.uint8, 4, 3), (np.uint8, 4, 2), (np.uint8, 4, 4), (np.uint16, 4, 3),
                                             (np.uint16, 2, 2), (np.uint16, 4, 4), (np.uint32, 3, 3), (np.uint32, 2, 1)])
@pytest.mark.parametrize("grid", ["writer", "tiny_steps", "rounding"])
def test_the_compiled_decoder_gives_numpys_floats_bit_for_bit(monkeypatch, dtype, comps, k, grid):
    rng = np.random.default_rng(11)
    n = 1000
    q = rng.integers(0, np.iinfo(dtype).max, (n, comps), endpoint=True).astype(dtype)
    q[:, k:] = 0
    q[:3, :k] = [[0] * k, [np.iinfo(dtype).max] * k, [1] * k]
    if grid == "writer":  # what a bake writes: every value a float32 exactly
        step, offset = [2.0 ** -12, 2.0 ** -3, 1.0, 0.5][:k], [-0.6929931640625, 0.0, 3.5, -1.0][:k]
    elif grid == "tiny_steps":  # steps below 2^-100 (numpy's column path) and subnormal products
        step, offset = [2.0 ** -149, 2.0 ** -120, 2.0 ** -101, 2.0 ** -140][:k], [0.0, -1e-35, 1e-38, 0.0][:k]
    else:  # offsets no float32 holds, u4 integers past 2^24: every sum rounds
        step, offset = [2.0 ** 5, 0.25, 2.0 ** -7, 8.0][:k], [0.1, -1234.567, 1e7 + 0.3, -3.3e-5][:k]
    stream, blob = _quantized_stream(q, k, step, offset)
    fused, numpy_ = _both_decoders(monkeypatch, "levels/0/positions", blob, stream)
    assert fused.dtype == numpy_.dtype == np.float32 and fused.shape == numpy_.shape == (n, k)
    np.testing.assert_array_equal(_bits(fused), _bits(numpy_))
    want = q[:, :k].astype(np.float64) * np.array(step) + np.array(offset)  # within float32's roundings
    assert (np.abs(fused - want) <= 2.0 ** -22 * (np.abs(want) + np.abs(offset)) + 2.0 ** -126).all()


def test_the_compiled_decoder_refuses_what_numpys_refuses_with_the_same_line(monkeypatch):
    q = np.zeros((40, 4), np.uint16)
    q[:, :3] = 7
    q[17, 3] = 1  # a padding component that is not zero
    stream, blob = _quantized_stream(q, 3, [1.0] * 3, [0.0] * 3)
    fused, numpy_ = _both_decoders(monkeypatch, "levels/0/positions", blob, stream)
    assert fused == numpy_ == "blob 'levels/0/positions': meshopt padding components are not zero"
    q[17, 3] = 0
    stream, blob = _quantized_stream(q, 3, [1.0] * 3, [0.0] * 3)
    cut = stream[:-4]  # a stream four bytes short
    fused, numpy_ = _both_decoders(monkeypatch, "levels/0/positions", blob, cut)
    assert isinstance(fused, str) and fused == numpy_
    assert fused.startswith("blob 'levels/0/positions': meshopt stream does not decode (error code ")


def test_a_levels_arrays_are_read_from_the_file_in_one_read(tmp_path, monkeypatch):
    from instlod.runtime import pack as pack_module

    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    idx = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
    nrm = np.array([[0, 0, 1]] * 4, np.float32)
    for how in ("meshopt", None):
        p = _pack(tmp_path / f"{how}.lodpack", pos, idx, normals=nrm, how=how or False)
        opened = []
        real_open = pack_module._open_regular
        monkeypatch.setattr(pack_module, "_open_regular", lambda path: opened.append(path) or real_open(path))
        lv = p.levels[0]
        np.testing.assert_array_equal(lv.normals, nrm)  # the first use reads positions, indices and normals
        assert len(opened) == 1 and p._reader.bytes_read == sum(
            b["nbytes"] for n, b in p.manifest["blobs"].items() if n.startswith("levels/0/"))
        np.testing.assert_array_equal(lv.positions, pos)
        np.testing.assert_array_equal(lv.indices, idx)
        assert len(opened) == 1
        monkeypatch.undo()


@pytest.mark.parametrize("step, offset", [(2.0 ** 112, 2.0 ** 112 - 2.0 ** 104), (2.0 ** -149, -float(np.finfo(np.float32).max))])
def test_a_quantized_stream_the_entry_checks_pass_decodes_finite_at_its_extremes(monkeypatch, step, offset):
    """Why the reader skips the finite check of quantized arrays (``_BlobReader.finite_by_construction``):
    an entry passes only if |offset| + step x the type's top <= float32's largest, so even the
    extreme integers decode to finite numbers (here float32's largest itself, or its negative), with
    either decoder."""
    q = np.zeros((8, 4), np.uint16)
    q[0, :3] = np.iinfo(np.uint16).max
    stream, blob = _quantized_stream(q, 3, [step] * 3, [offset] * 3)
    codec.check_entry("levels/0/positions", {**blob, "nbytes": len(stream)}, PackFormatError)
    for got in _both_decoders(monkeypatch, "levels/0/positions", blob, stream):
        assert np.isfinite(got).all() and np.abs(got).max() == np.finfo(np.float32).max
    if step > 1:  # a step twice as large: refused
        stream, blob = _quantized_stream(q, 3, [step * 2] * 3, [offset] * 3)
        with pytest.raises(PackFormatError, match="would exceed float32"):
            codec.check_entry("levels/0/positions", {**blob, "nbytes": len(stream)}, PackFormatError)


def test_only_quantized_vertex_blobs_skip_the_finite_check(tmp_path):
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    idx = np.array([[0, 1, 2], [0, 2, 3]], np.uint32)
    p = _pack(tmp_path / "q.lodpack", pos, idx, how="meshopt")
    r = p._reader
    kinds = {n: (b["encoding"], (b.get("meshopt") or {}).get("quantized") is not None) for n, b in r.meta.items()
             if n.startswith("levels/")}
    assert {n: r.finite_by_construction(n) for n in kinds} == {n: q for n, (_, q) in kinds.items()}
    assert kinds == {"levels/0/indices": ("meshopt", False), "levels/0/positions": ("meshopt", True)}
    raw = _pack(tmp_path / "r.lodpack", pos, idx, how=False)
    assert not any(raw._reader.finite_by_construction(n) for n in raw._reader.meta if n.startswith("levels/"))
