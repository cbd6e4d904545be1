"""The pack reader treats files as hostile: every defect is a PackFormatError, in bounded time and memory.

The corpus (tests/corpus/, made by make_corpus.py) holds one file per known defect with the message the
reader must give; the fuzz test mutates a small valid pack with hypothesis (byte flips, truncation,
header fields, manifest and blob edits re-checksummed so the deeper checks run).
"""
from __future__ import annotations

import importlib.util
import os
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from instlod.runtime.errors import PackFormatError
from instlod.runtime.pack import load_pack

CORPUS = Path(__file__).resolve().parent / "corpus"


def _load_make_corpus():
    spec = importlib.util.spec_from_file_location("make_corpus", CORPUS / "make_corpus.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


mc = _load_make_corpus()


def _table() -> list[tuple[str, str, str]]:
    rows = []
    for line in (CORPUS / "EXPECTED.tsv").read_text().splitlines():
        if line and not line.startswith("#"):
            name, when, expect = line.split("\t")
            rows.append((name, when, expect.encode().decode("unicode_escape")))
    return rows


def _use(pack) -> None:
    for lv in pack.levels:
        lv.positions, lv.indices, lv.normals, lv.uvs
    for mat in pack.materials:
        mat.base_color_texture


def test_base_pack_opens_and_its_arrays_load(tmp_path):
    mc.base_pack(tmp_path / "base.lodpack")
    pack = load_pack(tmp_path / "base.lodpack")
    assert mc.exercise(tmp_path / "base.lodpack") == "valid"
    assert pack.levels[0].indices.shape == (12, 3)
    assert pack.materials[0].base_color_texture.shape == (4, 4, 4)


@pytest.mark.parametrize("name,when,expect", _table(), ids=[r[0] for r in _table()])
def test_corpus_file_is_refused_with_its_message(name, when, expect):
    path = CORPUS / name
    if when == "open":
        with pytest.raises(PackFormatError) as info:
            load_pack(path)
    else:
        pack = load_pack(path)  # lazy: the manifest is fine, the damage is in a blob
        with pytest.raises(PackFormatError) as info:
            _use(pack)
    assert expect in str(info.value)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_corpus_is_reproducible_from_make_corpus(tmp_path):
    mc.write_corpus(tmp_path)
    made = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    kept = {p.name: p.read_bytes() for p in CORPUS.iterdir() if p.suffix in (".lodpack", ".tsv")}
    assert made.keys() == kept.keys()
    assert [n for n in made if made[n] != kept[n]] == []


def test_corpus_files_are_small():
    assert all(p.stat().st_size < 1 << 20 for p in CORPUS.glob("*.lodpack"))


def test_fifo_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "pipe.lodpack"
    os.mkfifo(fifo)
    result = []
    t = threading.Thread(target=lambda: result.append(_refusal(fifo)), daemon=True)
    t.start()
    t.join(60)  # a refusal takes microseconds; only a blocked open waits this long
    if t.is_alive():  # unblock the reader so the test process can exit, then fail
        with open(fifo, "wb"):
            pass
        pytest.fail("load_pack blocked on a FIFO")
    assert "not a regular file" in result[0]


def _refusal(path: Path) -> str:
    try:
        load_pack(path)
    except PackFormatError as err:
        return str(err)
    return "opened"


def test_folder_is_refused(tmp_path):
    with pytest.raises(PackFormatError, match="not a regular file"):
        load_pack(tmp_path)


def test_missing_file_is_a_pack_format_error(tmp_path):
    with pytest.raises(PackFormatError, match="cannot read"):
        load_pack(tmp_path / "absent.lodpack")


def test_opening_reads_no_blob(tmp_path):
    mc.base_pack(tmp_path / "base.lodpack")
    pack = load_pack(tmp_path / "base.lodpack")
    assert pack._reader.bytes_read == 0 and pack.loaded_bytes == 0


def test_zlib_bomb_is_refused_without_inflating_it(tmp_path):
    """A texture that declares 64 bytes but inflates to 1 MiB: decompression stops at the declared size."""
    path = tmp_path / "bomb.lodpack"
    path.write_bytes(mc.DEFECTS["zlib_length_lies"][2](mc.base_pack(tmp_path / "base.lodpack")))
    pack = load_pack(path)
    with pytest.raises(PackFormatError, match="does not decompress"):
        pack.materials[0].base_color_texture
    assert pack.loaded_bytes == 0


def test_meshopt_base_pack_opens_and_its_arrays_equal_the_raw_ones(tmp_path):
    mc.base_pack(tmp_path / "a.lodpack")
    mc.base_pack_meshopt(tmp_path / "b.lodpack")
    raw, enc = load_pack(tmp_path / "a.lodpack"), load_pack(tmp_path / "b.lodpack")
    assert enc.version == (1, 4) and mc.exercise(tmp_path / "b.lodpack") == "valid"
    assert {b["encoding"] for n, b in enc.manifest["blobs"].items() if n.startswith("levels/")} == {"meshopt"}
    for a, b in zip(raw.levels, enc.levels):
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_array_equal(a.uvs if a.uvs is not None else [], b.uvs if b.uvs is not None else [])


@pytest.fixture(scope="module")
def fuzz_base(tmp_path_factory) -> tuple[Path, bytes]:
    folder = tmp_path_factory.mktemp("fuzz")
    return folder, mc.base_pack(folder / "base.lodpack")


@pytest.fixture(scope="module")
def fuzz_base_meshopt(tmp_path_factory) -> tuple[Path, bytes]:
    folder = tmp_path_factory.mktemp("fuzz14")
    return folder, mc.base_pack_meshopt(folder / "base.lodpack")


@settings(max_examples=300, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(mc.MUTATIONS), rng=st.randoms(use_true_random=False))
def test_fuzzed_pack_is_valid_or_a_pack_format_error(fuzz_base, kind, rng):
    _fuzz_one(fuzz_base, kind, rng)


@settings(max_examples=300, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(mc.MUTATIONS), rng=st.randoms(use_true_random=False))
def test_fuzzed_meshopt_pack_is_valid_or_a_pack_format_error(fuzz_base_meshopt, kind, rng):
    """The same mutations of a format 1.4 pack whose level arrays are meshopt streams (header and
    manifest edits keep its version); blob mutations change the streams (``make_corpus._mutate_meshopt``)."""
    _fuzz_one(fuzz_base_meshopt, kind, rng)


def _fuzz_one(base_case, kind, rng):
    folder, base = base_case
    _, data = mc.mutate(base, rng, kind)
    path = folder / "case.lodpack"
    path.write_bytes(data)
    # Bounded work, measured rather than timed: the memory the reader allocates for a file is a small
    # multiple of its size (no inflating a bomb, no allocating what a header merely claims), and a
    # CPU-time ceiling far above the ~3 ms an example takes catches only a runaway (process time, so
    # other load on the machine does not count).
    tracemalloc.start()
    cpu = time.process_time()
    try:
        outcome = mc.exercise(path)  # raises anything that is not a PackFormatError
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert outcome in ("valid", "rejected")
    assert peak <= 64 * len(data) + (8 << 20), f"{peak} bytes allocated for a {len(data)}-byte file"
    assert time.process_time() - cpu < 30.0
    if outcome == "valid":
        pack = load_pack(path)
        _use(pack)
        assert pack.loaded_bytes <= 64 * len(data) + (1 << 16)
        for lv in pack.levels:
            assert lv.indices.size == 0 or int(lv.indices.max()) < lv.vertices
            assert np.isfinite(lv.positions).all()
