"""Fuzz the source loader: mutate small valid glTF, OBJ (+MTL) and PLY sources, load them, report what
escapes.

    python benchmarks/fuzz_source.py --seconds 60            # or --runs 5000
    python benchmarks/fuzz_source.py --seconds 30 --save findings/

Each execution takes one of the base sources (a glTF with a node tree, a texture and an external
buffer; an OBJ with two material libraries and a texture; a textured PLY) and mutates it: JSON values,
deletions and insertions (hostile numbers such as ``10**400``, ``1e300``, ``2**31``; wrong types;
references such as ``../x``, ``/dev/zero`` or ``data:`` URIs), text edits of the OBJ, MTL and PLY
(numbers, statements, bytes that are not UTF-8), or the texture's bytes.  ``exercise`` runs the cache
key (``instlod.bake.cache.compute_key``) and the loader (``load_groups``) with small limits.  An
outcome is "valid" or "rejected" (an ``InputError`` of one line naming the file); anything else is a
finding, grouped by exception type and the line that raised it.
"""
from __future__ import annotations

import argparse
import base64
import copy
import importlib.util
import json
import random
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
from fuzzing import Tally

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


mc = _load("make_corpus", ROOT / "tests" / "corpus" / "make_corpus.py")

HOSTILE = [10 ** 400, 1e300, -1e300, 1e30, 2 ** 31, 2 ** 32, -1, 0, 1, 3, 4, 5, 6, 7, 5120, 5126, 34962, "VEC2", "VEC4",
           "SCALAR", "MAT4", "../x.bin", "/dev/zero", "data:x", "data:application/octet-stream;base64,AAAA", "a.bin",
           "tex.png", "https://x/y", "\ud800", None, True, [], {}, [0], [0, 0, 0], [1e300] * 16, [[0]], {"uri": "a.bin"}]


def base_sources(folder: Path) -> dict[str, tuple[Path, bytes]]:
    """{kind: (path, bytes)} of the base sources written into ``folder`` (and their dependencies)."""
    import hostile as H  # noqa: PLC0415

    (folder / "tex.png").write_bytes(H.png(4, 4))
    doc = H.gltf([H.box(), H.grid_mesh(2)], [{"children": [1, 2]}, {"mesh": 0, "translation": [1.0, 0, 0]},
                                              {"mesh": 1, "scale": [2.0, 2.0, 2.0]}], scene_roots=[0],
                 images=[{"uri": "tex.png"}], uvs=True,
                 materials=[{"name": "skin", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}])
    (folder / "a.bin").write_bytes(base64.b64decode(doc["buffers"][0]["uri"].split("base64,", 1)[1]))
    doc["buffers"][0]["uri"] = "a.bin"
    (folder / "a.gltf").write_text(json.dumps(doc))
    v, f = H.box()
    vt = (v[:, :2] + 1) / 2
    (folder / "m.obj").write_text("mtllib a.mtl b.mtl\nusemtl skin\n" + H.obj_text(v, f[:6], vt=vt)
                                  + "usemtl plain\n" + "\n".join(f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}"
                                                                 for a, b, c in f[6:]) + "\n")
    (folder / "a.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd -s 1 1 1 tex.png\n")
    (folder / "b.mtl").write_text("newmtl plain\nKd 0.5 0.2 0.1\nd 0.5\n")
    H.textured_ply(folder / "p.ply", "tex.png")
    return {k: (folder / n, (folder / n).read_bytes()) for k, n in
            (("gltf", "a.gltf"), ("obj", "m.obj"), ("mtl", "a.mtl"), ("ply", "p.ply"), ("png", "tex.png"),
             ("bin", "a.bin"))}


def _text_edit(rng, data: bytes) -> bytes:
    lines = data.split(b"\n")
    for _ in range(rng.randint(1, 3)):
        lines = lines or [b""]
        i = rng.randrange(len(lines))
        op = rng.randrange(5)
        if op == 0:
            lines[i] = rng.choice([b"v 1e39 0 0", b"v nan 0 0", b"v 1e300 1e300 1e300", b"f 1 2 99999",
                                   b"f -1 -2 -3", b"f 1", b"vt 1e400 0", b"mtllib ../x.mtl", b"mtllib /dev/zero",
                                   b"map_Kd ../../etc/passwd", b"map_Kd -o 1 2", b"# mtllib b.mtl", b"usemtl \xff\xfe",
                                   b"element vertex 99999999999", b"element face -3", b"property list uchar int x",
                                   b"comment TextureFile ../x.png", b"comment TextureFile \xe9.png", b"end_header",
                                   b"format binary_little_endian 1.0", b"Kd 1e999 0 0", b"newmtl", b"\\"])
        elif op == 1:
            del lines[i]
        elif op == 2:
            lines.insert(i, lines[rng.randrange(len(lines))])
        elif op == 3:
            b = bytearray(lines[i])
            if b:
                b[rng.randrange(len(b))] = rng.choice(b"0123456789.-e /\xff\x00")
            lines[i] = bytes(b)
        else:
            lines = lines[:i]
            if not lines:
                lines = [b""]
    return b"\n".join(lines)


def mutate(folder: Path, base: dict, rng) -> str:
    """Restore the base sources, then apply one mutation; returns the kind and the source to load."""
    for path, data in base.values():
        path.write_bytes(data)
    kind = rng.choice(["gltf_set", "gltf_set", "gltf_delete", "gltf_insert", "gltf_text", "obj", "mtl", "ply",
                       "png", "bin"])
    if kind.startswith("gltf"):
        doc = json.loads(base["gltf"][1])
        if kind == "gltf_text":
            raw = bytearray(base["gltf"][1])
            for _ in range(rng.randint(1, 3)):
                i = rng.randrange(len(raw))
                raw[i:i + 1] = rng.choice([b"1e999", b"NaN", b"1" + b"0" * 400, b"\\ud800", b"{", b"]", b",", b'"',
                                           b"[" * 3000])
            base["gltf"][0].write_bytes(bytes(raw))
            return kind, "a.gltf"
        for _ in range(rng.randint(1, 3) if kind == "gltf_set" else 1):
            paths = [p for p in mc.json_paths(doc) if not (p and p[0] == "buffers" and len(p) > 2)]
            path = rng.choice(paths)
            parent = mc._get(doc, path[:-1])
            if kind == "gltf_set":
                parent[path[-1]] = copy.deepcopy(rng.choice(HOSTILE))
            elif kind == "gltf_delete":
                del parent[path[-1]]
            else:
                node = mc._get(doc, path)
                if isinstance(node, dict):
                    node[rng.choice(["children", "mesh", "matrix", "uri", "bufferView", "indices", "mode",
                                     "baseColorTexture", "scene", "x"])] = copy.deepcopy(rng.choice(HOSTILE))
                elif isinstance(node, list):
                    node.insert(rng.randint(0, len(node)), copy.deepcopy(rng.choice(node) if node else 0))
        base["gltf"][0].write_text(json.dumps(doc))
        return kind, "a.gltf"
    if kind in ("obj", "mtl", "ply"):
        path, data = base[kind]
        path.write_bytes(_text_edit(rng, data))
        return kind, {"obj": "m.obj", "mtl": "m.obj", "ply": "p.ply"}[kind]
    if kind == "png":
        b = bytearray(base["png"][1])
        for _ in range(rng.randint(1, 6)):
            b[rng.randrange(len(b))] = rng.randrange(256)
        base["png"][0].write_bytes(bytes(b[:rng.randrange(len(b) + 1)]) if rng.random() < 0.3 else bytes(b))
        return kind, rng.choice(["a.gltf", "m.obj", "p.ply"])
    path, data = base["bin"]
    path.write_bytes(data[:rng.randrange(len(data) + 1)] if rng.random() < 0.5 else
                     bytes(rng.randrange(256) for _ in range(len(data))))
    return kind, "a.gltf"


def exercise(src: Path, limits) -> str:
    from instlod.bake import cache  # noqa: PLC0415
    from instlod.bake.load import load_groups  # noqa: PLC0415
    from instlod.runtime.errors import InputError  # noqa: PLC0415

    try:
        cache.compute_key(src, {}, limits=limits)
        warnings: list[str] = []
        groups, materials, _ = load_groups(src, warnings, limits=limits)
        assert all(np.isfinite(g.positions).all() for g in groups), "non-finite positions"
        assert all("\n" not in w for w in warnings), "a warning of several lines"
    except InputError as err:
        assert "\n" not in str(err), f"a message of several lines: {err!r}"
        assert str(err).startswith(str(src)), f"names no file: {err}"
        return "rejected"
    return "valid"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=None)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save", type=Path, default=None)
    args = ap.parse_args(argv)

    from instlod.runtime.limits import Limits  # noqa: PLC0415

    limits = Limits(triangles=10_000, pixels=1 << 16, source_bytes=1 << 22)
    rng = random.Random(args.seed)
    tally = Tally(args.runs, args.seconds)
    with tempfile.TemporaryDirectory(prefix="instlod-fuzz-source-") as tmp:
        folder = Path(tmp)
        base = base_sources(folder)
        for name in ("a.gltf", "m.obj", "p.ply"):
            assert exercise(folder / name, limits) == "valid", name
        tally.start()
        while tally.more():
            kind, name = mutate(folder, base, rng)
            new = tally.run(kind, lambda: exercise(folder / name, limits))
            if args.save and new:
                shutil.copytree(folder, args.save / "-".join(str(x) for x in new["where"]), dirs_exist_ok=True)
    return tally.report(f", seed {args.seed}")


if __name__ == "__main__":
    sys.exit(main())
