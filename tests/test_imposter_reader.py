"""The runtime's imposter reader (``instlod.runtime.imposter``): metadata without pixels, the entry and
its blobs' shapes checked when the pack is opened (once), values when read, newer entries refused, bad
arguments refused."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from test_atlas import T, _bake_in_worker, marker_pack  # noqa: F401 (marker_pack: the fixture)

from instlod.runtime.errors import PackFormatError
from instlod.runtime.pack import load_pack, write_pack


def test_imposter_metadata_reads_no_pixels(marker_pack):
    pack = load_pack(marker_pack.path)
    imp = pack.imposter
    imp.views, imp.alpha_bounds, imp.texel_points(3), imp.nearest_view(np.ones(3))
    assert pack.loaded_bytes == 0
    imp.albedo
    assert pack.loaded_bytes > 0


def _rewrite(src: Path, dst: Path, *, entry_change=None, blob_change=None) -> Path:
    p = load_pack(src)
    m = {k: v for k, v in p.manifest.items() if k not in ("format", "version", "blobs")}
    arrays = {name: np.array(p.blob(name)) for name in p.manifest["blobs"]}
    m["imposter"] = dict(m["imposter"], **(entry_change or {}))
    arrays.update(blob_change or {})
    write_pack(dst, m, arrays)
    return dst


def test_a_blob_of_the_wrong_shape_is_a_format_error_when_the_pack_opens(marker_pack, tmp_path, monkeypatch):
    bad = _rewrite(marker_pack.path, tmp_path / "bad.lodpack",
                   blob_change={"imposter/normal": np.zeros((2 * T, 8 * T, 4), np.uint8)})
    from instlod.runtime import pack as pack_module

    reads = []
    monkeypatch.setattr(pack_module._BlobReader, "_read", lambda self, name: reads.append(name))
    with pytest.raises(PackFormatError, match=r"bad\.lodpack: imposter: blob 'imposter/normal' must be "
                                              r"\(128, 512, 3\) uint8, found \(128, 512, 4\) uint8"):
        load_pack(bad)
    assert reads == []  # refused from the blob table, before reading pixels


def test_pixels_are_checked_again_when_read():
    from instlod.runtime.imposter import Imposter

    entry, arrays, _ = _bake_in_worker(16)

    class FakePack:  # a pack without a blob table: only the read-time check can catch it
        path = "fake.lodpack"

        def blob(self, name):
            return arrays[name].astype(np.float32) if name == "imposter/albedo" else arrays[name]

    imp = Imposter(FakePack(), entry)
    imp.normal
    with pytest.raises(PackFormatError, match=r"fake\.lodpack: imposter: blob 'imposter/albedo' must be "
                                              r"\(32, 128, 4\) uint8, found \(32, 128, 4\) float32"):
        imp.albedo


def test_a_newer_imposter_entry_is_refused(marker_pack, tmp_path):
    bad = _rewrite(marker_pack.path, tmp_path / "new.lodpack", entry_change={"version": 2})
    with pytest.raises(PackFormatError, match=r"new\.lodpack: imposter: entry version 2"):
        load_pack(bad)
