"""Fuzz the scene-file reader: mutate a small valid scene (JSON, .npy arrays, pack references), load it
and render a small frame of it, report what escapes.

    python benchmarks/fuzz_scene.py --seconds 60            # or --runs 10000
    python benchmarks/fuzz_scene.py --seconds 30 --save findings/

The base scene (``base_scene``) has two groups (one from ``positions_file`` with ``yaw_deg_file``, one
inline with per-instance scales), a terrain from ``heights_file``, a camera, LOD rules and render
options.  Each execution applies one mutation:

* ``set`` / ``delete`` / ``insert`` / ``text``: JSON values (hostile numbers such as ``10**400``,
  ``1e300``, ``-0.0``, ``2**31``; wrong types; paths such as ``../x`` or ``/dev/zero``), keys removed or
  added, text edited (``1e999``, deep nesting, truncation);
* ``npy``: an array file rewritten: a header whose shape lies (bigger, smaller, 2 TiB), another dtype
  (bool, complex, object, datetime, big-endian), Fortran order, format 2.0, truncated or extended data,
  NaN / inf / 1e300 values, another number of dimensions;
* ``pack``: ``packs.box`` pointed at one of the hostile packs of ``tests/corpus/``;
* ``limits``: tiny limits (``instlod.runtime.limits``: 3 instances, 4 terrain samples, 100 rays) with an
  otherwise valid scene.

``exercise`` loads the file (``load_scene_file``) and renders it at most 32 x 24 pixels (the file's own
camera when it is that small, else the same view shrunk).  An outcome is "valid", or "rejected" (one
``InputError`` or ``PackFormatError`` line naming the file); anything else is a finding, grouped by
exception type and the line that raised it, or a message with a newline.  Also reported: executions per
second, the slowest execution and the peak resident memory.
"""
from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import random
import shutil
import struct
import sys
import tempfile
from pathlib import Path

import numpy as np
from fuzzing import Tally

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def _load_corpus_module():
    spec = importlib.util.spec_from_file_location("make_corpus", ROOT / "tests" / "corpus" / "make_corpus.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


mc = _load_corpus_module()

SCENE_HOSTILE = [10 ** 400, -(10 ** 400), 1e300, -1e300, 1e30, 1e29, 1e-300, -0.0, 2 ** 31, 2 ** 63, 32768, 65536,
                 1e6, 0.5, "../x.npy", "/dev/zero", "/etc/passwd", "box", "pos.npy", "heights.npy", "yaw.npy",
                 "missing.lodpack", "box.lodpack", "+Y", "-Z", "sideways", "orthographic", "distance", "full",
                 "native", "combined", [0, 0], [1e300, 0, 0], [[0, 0, 0]], [[1e300, 0, 0]], [1, 2, 3, 4], {"pack": "box"}]


def base_scene(folder: Path) -> Path:
    """A valid scene in ``folder``: ``scene.json``, ``box.lodpack`` (2 levels and an imposter),
    ``pos.npy`` (6 instances), ``yaw.npy``, ``heights.npy`` (4 x 4)."""
    from packs import box_pack  # noqa: PLC0415

    box_pack(folder / "box.lodpack", n_levels=2, errors=[0.0, 0.05], imposter=True)
    np.save(folder / "pos.npy", np.array([[3.0 * i, 0.0, 0.0] for i in range(6)]))
    np.save(folder / "yaw.npy", np.arange(6, dtype=np.float64) * 30.0)
    np.save(folder / "heights.npy", np.zeros((4, 4)))
    doc = {"up": "+Z", "packs": {"box": "box.lodpack"},
           "instances": [{"pack": "box", "positions_file": "pos.npy", "yaw_deg_file": "yaw.npy", "on_terrain": True},
                         {"pack": "box", "positions": [[0.0, 8.0, 0.0], [4.0, 8.0, 0.0]], "scale": [1.0, 2.0],
                          "name": "pair"}],
           "terrain": {"heights_file": "heights.npy", "origin": [-5.0, -5.0], "spacing": 10.0},
           "camera": {"position": [-8.0, -8.0, 5.0], "look_at": [6.0, 4.0, 0.0], "width": 24, "height": 16},
           "lod": {"mode": "error", "error_px": 1.0, "imposter_px": 8, "frustum_cull": True},
           "render": {"samples": 1}}
    (folder / "scene.json").write_text(json.dumps(doc))
    return folder / "scene.json"


def _npy_bytes(rng, original: np.ndarray) -> bytes:
    """A mutated .npy file of ``original``."""
    op = rng.randrange(9)
    a = original
    if op == 0:  # values
        a = a.copy()
        a.reshape(-1)[rng.randrange(a.size)] = rng.choice([np.nan, np.inf, -np.inf, 1e300, -1e300, 1e30, 0.0])
    elif op == 1:  # dtype
        kind = rng.choice(["<f4", ">f8", "|b1", "<c16", "<i8", "<u2", "<M8[s]", "|u1"])
        try:
            a = a.astype(kind)
        except (TypeError, ValueError):
            a = a.astype("<f4")
    elif op == 2:  # dimensions
        a = rng.choice([a.reshape(-1), a.reshape(1, *a.shape), a[:0], a[..., :1] if a.ndim > 1 else a[:1],
                        np.zeros(()), np.zeros((2, 2, 2))])
    elif op == 3:  # Fortran order
        a = np.asfortranarray(a.T) if a.ndim > 1 else a
    elif op == 4:  # object
        import io  # noqa: PLC0415

        buf = io.BytesIO()
        np.save(buf, np.array([{"x": 1}], dtype=object), allow_pickle=True)
        return buf.getvalue()
    import io  # noqa: PLC0415

    buf = io.BytesIO()
    np.save(buf, a)
    data = buf.getvalue()
    if op == 5:  # truncated or extended
        return data[:rng.randrange(len(data))] if rng.random() < 0.5 else data + b"\0" * rng.choice([1, 8, 64])
    if op == 6:  # a header whose shape lies
        text = data[10:10 + struct.unpack("<H", data[8:10])[0]].decode("latin1")
        lie = rng.choice(["(91625968981, 3)", "(7, 3)", "(5, 3)", "(1, 3)", "(0, 3)", "(3,)", "(-1, 3)",
                          "(2**40, 3)", "('a', 3)", "(1e3, 3)"])
        start = text.index("'shape': ") + 9
        end = text.index(")", start) + 1
        new = (text[:start] + lie + text[end:]).encode("latin1")
        new = new[:-1] + b" " * max(0, len(text) - len(new)) + b"\n"
        return data[:8] + struct.pack("<H", len(new)) + new + data[10 + len(text):]
    if op == 7:  # format 2.0 / 3.0 / garbage magic
        return data[:6] + bytes([rng.choice([2, 3, 9]), 0]) + (b"\0\0" if rng.random() < 0.5 else b"") + data[8:]
    if op == 8:  # flipped bytes
        b = bytearray(data)
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] ^= rng.randint(1, 255)
        return bytes(b)
    return data


def mutate(folder: Path, base_doc: dict, arrays: dict[str, np.ndarray], rng, kind: str | None = None):
    """Write one mutation of the base scene into ``folder`` (restored first); returns (kind, limits)."""
    kind = kind or rng.choice(MUTATIONS)
    for name, a in arrays.items():
        np.save(folder / name, a)
    doc = copy.deepcopy(base_doc)
    text = None
    limits = None
    if kind == "set":
        for _ in range(rng.randint(1, 3)):
            path = rng.choice(mc.json_paths(doc))
            parent = mc._get(doc, path[:-1])
            parent[path[-1]] = copy.deepcopy(rng.choice(SCENE_HOSTILE)) if rng.random() < 0.6 else mc._hostile(rng, doc)
    elif kind == "delete":
        path = rng.choice(mc.json_paths(doc))
        del mc._get(doc, path[:-1])[path[-1]]
    elif kind == "insert":
        path = rng.choice([p for p in mc.json_paths(doc) if isinstance(mc._get(doc, p), (dict, list))] or [()])
        node = mc._get(doc, path)
        if isinstance(node, dict):
            node[rng.choice(["scale_file", "yaw_deg", "terrain", "stride", "color", "half_height", "projection",
                             "distances", "comment", "x", "arrangement", "samples", "sun_elevation_deg"])] = \
                copy.deepcopy(rng.choice(SCENE_HOSTILE))
        else:
            node.insert(rng.randint(0, len(node)), copy.deepcopy(rng.choice(node)) if node and rng.random() < 0.6
                        else copy.deepcopy(rng.choice(SCENE_HOSTILE)))
    elif kind == "text":
        raw = bytearray(json.dumps(doc).encode())
        op = rng.randrange(4)
        if op == 0:
            raw = bytearray(b"[" * rng.choice([100, 5000, 100_000]) + b"]" * rng.choice([0, 100, 100_000]))
        elif op == 1:
            raw = raw[:rng.randrange(len(raw))]
        else:
            for _ in range(rng.randint(1, 4)):
                i = rng.randrange(len(raw))
                raw[i:i + 1] = rng.choice([b"1e999", b"NaN", b"-Infinity", b"1" + b"0" * 400, b"\xff", b"\\ud800",
                                           b"{", b"]", b",", b'"', b"9" * 5000])
        text = bytes(raw)
    elif kind == "npy":
        name = rng.choice(sorted(arrays))
        (folder / name).write_bytes(_npy_bytes(rng, arrays[name]))
    elif kind == "pack":
        doc["packs"]["box"] = str(ROOT / "tests" / "corpus" / rng.choice(sorted(mc.DEFECTS))) + ".lodpack"
    elif kind == "limits":
        from instlod.runtime.limits import Limits  # noqa: PLC0415

        limits = Limits(instances=rng.choice([3, 8, 100]), terrain_samples=rng.choice([4, 15, 16]),
                        frame_rays=rng.choice([100, 384, 10_000]), blob_bytes=rng.choice([64, 4096, 1 << 20]))
    (folder / "scene.json").write_bytes(text if text is not None else json.dumps(doc).encode())
    return kind, limits


MUTATIONS = ["set", "set", "delete", "insert", "text", "npy", "npy", "pack", "limits"]


def exercise(path: Path, limits=None) -> str:
    """Load a scene file and render a small frame of it.  Returns "valid" or "rejected"; anything else
    propagates (a finding).  A rejection must be one line naming the file."""
    from instlod.runtime.camera import Camera  # noqa: PLC0415
    from instlod.runtime.errors import InputError, PackFormatError  # noqa: PLC0415
    from instlod.runtime.render import render  # noqa: PLC0415
    from instlod.runtime.scenefile import load_scene_file  # noqa: PLC0415

    try:
        sf = load_scene_file(path, limits=limits)
        cam = sf.camera
        if cam.width * cam.height > 32 * 24:
            cam = Camera(cam.position, cam.forward, cam.up, width=32, height=24, fov_y_deg=cam.fov_y_deg,
                         projection=cam.projection, half_height=cam.half_height)
        res = render(sf.scene, cam, lod=sf.lod, samples=1, ambient=sf.render.get("ambient", 0.3))
        assert np.isfinite(res.image).all(), "non-finite pixels"
    except (InputError, PackFormatError) as err:
        text = str(err)
        assert "\n" not in text, f"a message of several lines: {text!r}"
        assert text.startswith(str(path)) or ".lodpack" in text or ".npy" in text, f"names no file: {text!r}"
        return "rejected"
    return "valid"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=None, help="stop after this many executions")
    ap.add_argument("--seconds", type=float, default=30.0, help="stop after this many seconds [30]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save", type=Path, default=None, help="copy the scene folder of each distinct finding here")
    args = ap.parse_args(argv)

    rng = random.Random(args.seed)
    tally = Tally(args.runs, args.seconds)
    with tempfile.TemporaryDirectory(prefix="instlod-fuzz-scene-") as tmp:
        folder = Path(tmp)
        path = base_scene(folder)
        base_doc = json.loads(path.read_text())
        arrays = {name: np.load(folder / name) for name in ("pos.npy", "yaw.npy", "heights.npy")}
        assert exercise(path) == "valid"
        tally.start()
        while tally.more():
            kind, limits = mutate(folder, base_doc, arrays, rng)
            new = tally.run(kind, lambda: exercise(path, limits))
            if args.save and new:
                shutil.copytree(folder, args.save / "-".join(str(x) for x in new["where"]), dirs_exist_ok=True)
    return tally.report(f", seed {args.seed}")


if __name__ == "__main__":
    sys.exit(main())
