"""Helpers for the export tests (not tests): the Khronos glTF-Validator, and a small independent glTF
reader (JSON, buffers, accessors; EXT_meshopt_compression decoded with meshoptimizer directly)."""
from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
VALIDATOR = ROOT / ".tools" / "node_modules" / "gltf-validator"
SCRIPT = ROOT / "tests" / "validate_gltf.js"
INSTALL = "make setup (npm install --prefix .tools gltf-validator@2.0.0-dev.3.10)"


def validator_missing() -> str | None:
    """Why the validator cannot run here, or None."""
    if shutil.which("node") is None:
        return "node is not installed (the glTF-Validator is a Node package)"
    if not (VALIDATOR / "package.json").exists():
        return f"gltf-validator is not installed in {VALIDATOR.relative_to(ROOT)}: {INSTALL}"
    return None


def need_validator() -> None:
    """Skip the calling test, saying why, when the validator is missing; fail instead under
    INSTLOD_REQUIRE_VALIDATOR=1 (``make test``)."""
    why = validator_missing()
    if why:
        if os.environ.get("INSTLOD_REQUIRE_VALIDATOR") == "1":
            pytest.fail(f"INSTLOD_REQUIRE_VALIDATOR=1 but {why}")
        pytest.skip(why)


def validate(*files: Path) -> list[dict]:
    """The validator's report of each file (``issues``: numErrors, numWarnings, messages)."""
    need_validator()
    out = subprocess.run(["node", str(SCRIPT), str(VALIDATOR), *map(str, files)], capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def errors_of(report: dict) -> list[str]:
    return [f"{m['code']} at {m.get('pointer')}: {m['message']}" for m in report["issues"]["messages"]
            if m["severity"] == 0]


# ----------------------------------------------------------------------------------------------
# Reading glTF back, independently of instlod.export
# ----------------------------------------------------------------------------------------------

def read(path: Path) -> tuple[dict, list[bytes]]:
    """(JSON, buffers) of a .glb or .gltf; a meshopt fallback buffer is rebuilt by decoding."""
    path = Path(path)
    data = path.read_bytes()
    if data[:4] == b"glTF":
        jlen = struct.unpack_from("<I", data, 12)[0]
        doc = json.loads(data[20:20 + jlen])
        rest = data[20 + jlen:]
        binary = rest[8:8 + struct.unpack_from("<I", rest, 0)[0]] if rest else b""
    else:
        doc = json.loads(data)
        binary = None
    buffers = []
    for b in doc.get("buffers", []):
        if "uri" in b:
            buffers.append((path.parent / b["uri"]).read_bytes())
        elif b.get("extensions", {}).get("EXT_meshopt_compression", {}).get("fallback"):
            buffers.append(bytearray(b["byteLength"]))
        else:
            buffers.append(binary)
    for view in doc.get("bufferViews", []):
        ext = view.get("extensions", {}).get("EXT_meshopt_compression")
        if ext is None:
            continue
        import meshoptimizer  # noqa: PLC0415

        src = buffers[ext["buffer"]][ext["byteOffset"]:ext["byteOffset"] + ext["byteLength"]]
        if ext["mode"] == "ATTRIBUTES":
            raw = np.asarray(meshoptimizer.decode_vertex_buffer(ext["count"], ext["byteStride"], src)).tobytes()
        else:
            idx = meshoptimizer.decode_index_buffer(ext["count"], 4, src).astype(np.uint32)
            raw = (idx.astype(np.uint16) if ext["byteStride"] == 2 else idx).tobytes()
        buf = buffers[view["buffer"]]
        buf[view["byteOffset"]:view["byteOffset"] + len(raw)] = raw
    return doc, [bytes(b) for b in buffers]


_DTYPES = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def accessor(doc: dict, buffers: list[bytes], index: int) -> np.ndarray:
    """(count, width) array of accessor ``index`` (tightly packed or strided)."""
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    dtype = np.dtype(_DTYPES[acc["componentType"]])
    width = _WIDTH[acc["type"]]
    stride = view.get("byteStride", dtype.itemsize * width)
    start = view["byteOffset"] + acc.get("byteOffset", 0)
    buf = buffers[view["buffer"]]
    rows = [np.frombuffer(buf, dtype, width, start + i * stride) for i in range(acc["count"])] \
        if stride != dtype.itemsize * width else [np.frombuffer(buf, dtype, acc["count"] * width, start)]
    return np.concatenate(rows).reshape(acc["count"], width)


def image_bytes(doc: dict, buffers: list[bytes], index: int, folder: Path | None = None) -> bytes:
    im = doc["images"][index]
    if "uri" in im:
        return (folder / im["uri"]).read_bytes()
    view = doc["bufferViews"][im["bufferView"]]
    return buffers[view["buffer"]][view["byteOffset"]:view["byteOffset"] + view["byteLength"]]
