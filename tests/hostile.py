"""The hostile corpus of issue 14: tiny files that claim to be huge, block, loop or lie, made at test time
(nothing but this code is committed), and the harness every case runs through.

:func:`run` starts ``instlod`` in a fresh process group with its own ``TMPDIR`` and ``HOME`` and a hard
time-out, and measures the peak memory of the whole group (the command, a batch's forkserver and its
bakes: their resident sets summed, sampled every 20 ms, and the command's own ``ru_maxrss``).
:func:`snapshot` / :func:`changed` tell what a run wrote.
"""
from __future__ import annotations

import base64
import hashlib
import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: Every hostile case must finish within this (seconds) and peak below this (bytes) -- issue 14.
TIMEOUT_S = 60
PEAK_BYTES = 1 << 30
CLI = [sys.executable, "-c", "import sys; from instlod.cli.main import main; sys.argv[0] = 'instlod'; main()"]


# ----------------------------------------------------------------------------------------------
# Running the command
# ----------------------------------------------------------------------------------------------

@dataclass
class Run:
    code: int
    stdout: str
    stderr: str
    peak_bytes: int
    seconds: float

    @property
    def lines(self) -> list[str]:
        return self.stderr.strip().splitlines()


def _group_rss(pgid: int) -> int:
    """Bytes resident in the processes of group ``pgid`` (summed)."""
    total = 0
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
            if int(fields[2]) != pgid:  # field 5 of stat: the process group
                continue
            with open(f"/proc/{entry}/statm", "rb") as f:
                total += int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, IndexError, ValueError):
            continue
    return total


def run(*args, cwd: Path, sandbox: Path, timeout: float = TIMEOUT_S, env: dict | None = None) -> Run:
    """``instlod ARGS`` in ``cwd``; ``TMPDIR`` and ``HOME`` are folders of ``sandbox`` (created)."""
    (sandbox / "tmp").mkdir(parents=True, exist_ok=True)
    (sandbox / "home").mkdir(parents=True, exist_ok=True)
    full_env = dict(os.environ, TMPDIR=str(sandbox / "tmp"), HOME=str(sandbox / "home"),
                    PYOPENGL_PLATFORM="osmesa", **(env or {}))
    t0 = time.perf_counter()
    proc = subprocess.Popen(CLI + [str(a) for a in args], cwd=cwd, env=full_env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    out: dict[str, bytes] = {}
    readers = [threading.Thread(target=lambda k, s: out.__setitem__(k, s.read()), args=(k, s), daemon=True)
               for k, s in (("stdout", proc.stdout), ("stderr", proc.stderr))]
    for r in readers:
        r.start()
    peak, status, usage = 0, None, None
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        peak = max(peak, _group_rss(proc.pid))
        if time.perf_counter() - t0 > timeout:
            os.killpg(proc.pid, signal.SIGKILL)
            os.wait4(proc.pid, 0)
            raise AssertionError(f"instlod {' '.join(map(str, args))} ran past {timeout} s (a hang)")
        time.sleep(0.02)
    seconds = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    try:  # a batch's forkserver outlives the command by a moment: end the group we started
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    for r in readers:
        r.join(10)
    peak = max(peak, usage.ru_maxrss * 1024)
    return Run(proc.returncode, out.get("stdout", b"").decode("utf-8", "replace"),
               out.get("stderr", b"").decode("utf-8", "replace"), peak, seconds)


def snapshot(root: Path) -> dict[str, tuple]:
    """{path relative to root: (kind, size, mtime_ns)} of everything under ``root`` (symlinks not followed)."""
    out = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            p = Path(folder) / name
            st = os.lstat(p)
            kind = "link" if os.path.islink(p) else "dir" if name in dirs else "file"
            # a folder's own mtime says only that something came and went (a temporary file): not counted
            out[p.relative_to(root).as_posix()] = (kind, st.st_size if kind == "file" else 0,
                                                   0 if kind == "dir" else st.st_mtime_ns)
    return out


def changed(before: dict, after: dict) -> set[str]:
    """Paths that appeared, vanished or changed between two snapshots."""
    return {k for k in set(before) | set(after) if before.get(k) != after.get(k)}


# ----------------------------------------------------------------------------------------------
# Sources
# ----------------------------------------------------------------------------------------------

def box(scale: float = 1.0, offset=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A box of 8 vertices, 12 counter-clockwise triangles (positions float64, faces int64)."""
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * scale + np.asarray(offset)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def obj_text(v: np.ndarray, f: np.ndarray, *, vt: np.ndarray | None = None, head: str = "") -> str:
    lines = [head.rstrip("\n")] if head else []
    lines += [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(v, float).tolist()]
    if vt is not None:
        lines += [f"vt {a!r} {b!r}" for a, b in np.asarray(vt, float).tolist()]
    for face in f:
        ids = [int(i) + 1 for i in face]
        lines.append("f " + " ".join(f"{i}/{i}" if vt is not None else str(i) for i in ids))
    return "\n".join(lines) + "\n"


def write_obj(path: Path, *, scale: float = 1.0, offset=(0.0, 0.0, 0.0), head: str = "", uv: bool = False) -> Path:
    v, f = box(scale, offset)
    vt = (v[:, :2] - v[:, :2].min()) / max(np.ptp(v[:, :2]), 1e-300) if uv else None
    Path(path).write_text(obj_text(v, f, vt=vt, head=head))
    return Path(path)


def png(width: int, height: int, rgb=(200, 30, 30)) -> bytes:
    """A PNG of ``width`` x ``height``: 8-bit RGB for small sizes; a 1-bit grey image (13,000 x 13,000
    is ~30 KB) for big ones, compressed row by row so that it is never held raw."""
    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    big = width * height > 1 << 20
    z = zlib.compressobj(9)
    row = b"\0" + (b"\0" * ((width + 7) // 8) if big else bytes(rgb) * width)
    idat = b"".join(z.compress(row) for _ in range(height)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 1 if big else 8, 0 if big else 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def textured_obj(folder: Path, image: bytes | None, *, name: str = "m.obj", map_name: str = "tex.png",
                 head: str = "", mtl: str = "newmtl skin\nKd 1 1 1\nmap_Kd {map}\n") -> Path:
    """``m.obj`` (a box with UVs, material ``skin`` from ``m.mtl``) whose map_Kd is ``map_name`` holding
    ``image`` (not written when None)."""
    folder.mkdir(parents=True, exist_ok=True)
    v, f = box()
    vt = (v[:, :2] + 1) / 2
    (folder / name).write_text(obj_text(v, f, vt=vt, head=(head + "mtllib m.mtl\nusemtl skin\n")))
    (folder / "m.mtl").write_text(mtl.format(map=map_name))
    if image is not None:
        (folder / map_name).write_bytes(image)
    return folder / name


def gltf(meshes: list[tuple[np.ndarray, np.ndarray]], nodes: list[dict], *, scene_roots: list[int] | None = None,
         images: list[dict] | None = None, materials: list[dict] | None = None, uvs: bool = False) -> dict:
    """A glTF document with its buffer embedded (base64) from (positions, faces) meshes and ``nodes``."""
    bin_ = bytearray()
    accessors, views, gmeshes = [], [], []
    for pos, faces in meshes:
        arrays = [(np.asarray(pos, "<f4"), "VEC3", 5126), (np.asarray(faces, "<u4").reshape(-1), "SCALAR", 5125)]
        if uvs:
            arrays.append(((np.asarray(pos, "<f4")[:, :2] + 1) / 2, "VEC2", 5126))
        for arr, kind, comp in arrays:
            views.append({"buffer": 0, "byteOffset": len(bin_), "byteLength": arr.nbytes})
            bin_ += arr.tobytes()
            accessors.append({"bufferView": len(views) - 1, "componentType": comp,
                              "count": len(arr) if arr.ndim == 1 else arr.shape[0], "type": kind})
        attrs = {"POSITION": len(accessors) - len(arrays)}
        if uvs:
            attrs["TEXCOORD_0"] = len(accessors) - 1
        prim = {"attributes": attrs, "indices": len(accessors) - len(arrays) + 1}
        if materials:
            prim["material"] = 0
        gmeshes.append({"primitives": [prim]})
    children = {c for n in nodes for c in n.get("children", [])}
    doc = {"asset": {"version": "2.0"}, "scene": 0,
           "scenes": [{"nodes": scene_roots if scene_roots is not None else
                       [i for i in range(len(nodes)) if i not in children]}],
           "nodes": nodes, "meshes": gmeshes, "accessors": accessors, "bufferViews": views,
           "buffers": [{"byteLength": len(bin_),
                        "uri": "data:application/octet-stream;base64," + base64.b64encode(bytes(bin_)).decode()}]}
    if images is not None:
        doc["images"] = images
        doc["textures"] = [{"source": i} for i in range(len(images))]
    if materials is not None:
        doc["materials"] = materials
    return doc


def grid_mesh(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A flat (n+1) x (n+1) grid: 2 n^2 triangles."""
    x, z = np.meshgrid(np.arange(n + 1, dtype=float), np.arange(n + 1, dtype=float))
    v = np.column_stack([x.ravel(), np.zeros(x.size), z.ravel()])
    i = np.arange((n + 1) * (n + 1)).reshape(n + 1, n + 1)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return v, np.concatenate([np.column_stack([a, c, b]), np.column_stack([b, c, d])])


def textured_ply(path: Path, texture_name: str) -> Path:
    """An ASCII PLY box with per-vertex UVs (s, t) and ``comment TextureFile <texture_name>``."""
    v, f = box()
    st = (v[:, :2] + 1) / 2
    head = ["ply", "format ascii 1.0", f"comment TextureFile {texture_name}", f"element vertex {len(v)}",
            "property float x", "property float y", "property float z", "property float s", "property float t",
            f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    body = [" ".join(repr(float(c)) for c in (*p, *uv)) for p, uv in zip(v, st)] + \
           [f"3 {a} {b} {c}" for a, b, c in f]
    Path(path).write_text("\n".join(head + body) + "\n")
    return Path(path)


# ----------------------------------------------------------------------------------------------
# Packs and arrays
# ----------------------------------------------------------------------------------------------

def zeros_bomb(nbytes: int) -> bytes:
    """zlib of ``nbytes`` zero bytes, compressed in 16 MiB steps (never held inflated)."""
    z, block, left, parts = zlib.compressobj(1), bytes(16 << 20), nbytes, []
    while left > 0:
        parts.append(z.compress(block[:min(left, len(block))]))
        left -= len(block)
    parts.append(z.flush())
    return b"".join(parts)


def pack_with_blob(base: bytes, name: str, payload: bytes, *, shape: list[int], dtype: str = "<u1",
                   raw_nbytes: int | None = None, encoding: str = "zlib", manifest_edit=None) -> bytes:
    """``base`` (a valid pack's bytes) with blob ``name`` replaced by ``payload`` declared as ``shape``
    (re-checksummed: only the size checks can refuse it)."""
    mc = corpus()
    _, m, region = mc.split(base)
    region = mc.put_blob(m, region, name, payload, encoding=encoding, shape=shape, dtype=dtype,
                         raw_nbytes=int(np.prod(shape)) * np.dtype(dtype).itemsize if raw_nbytes is None else raw_nbytes)
    if manifest_edit is not None:
        manifest_edit(m)
    return mc.assemble(m, region)


def corpus():
    """``tests/corpus/make_corpus.py`` (the pack surgery and defects the fuzzers share)."""
    import importlib.util  # noqa: PLC0415

    if "make_corpus" not in sys.modules:
        spec = importlib.util.spec_from_file_location("make_corpus", Path(__file__).parent / "corpus" / "make_corpus.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        sys.modules["make_corpus"] = mod
    return sys.modules["make_corpus"]


def sparse_npy(path: Path, shape: tuple[int, ...], dtype: str = "<f8") -> Path:
    """An ``.npy`` whose header says ``shape`` and whose data is a hole of the right size (zeros; takes
    no disk: a 480 MB array costs a few KB)."""
    header = {"descr": dtype, "fortran_order": False, "shape": tuple(shape)}
    text = repr(header).encode("latin1")
    pad = 64 - (10 + len(text) + 1) % 64
    head = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text) + pad + 1) + text + b" " * pad + b"\n"
    with open(path, "wb") as f:
        f.write(head)
        f.truncate(len(head) + int(np.prod(shape)) * np.dtype(dtype).itemsize)
    return path


def lying_npy(path: Path, shape: tuple[int, ...], dtype: str = "<f8") -> Path:
    """An ``.npy`` of 128 bytes whose header claims ``shape`` (e.g. 2 TiB)."""
    header = {"descr": dtype, "fortran_order": False, "shape": tuple(shape)}
    text = repr(header).encode("latin1")
    pad = 64 - (10 + len(text) + 1) % 64
    Path(path).write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text) + pad + 1) + text + b" " * pad + b"\n"
                           + b"\0" * 48)
    return Path(path)


def scene_doc(pack: str, *, positions=None, positions_file: str | None = None, **group) -> dict:
    g = {"pack": "box", **group}
    if positions_file is not None:
        g["positions_file"] = positions_file
    else:
        g["positions"] = positions if positions is not None else [[0.0, 0.0, 0.0], [4.0, 0.0, 0.0]]
    return {"up": "+Z", "packs": {"box": pack}, "instances": [g],
            "camera": {"position": [-6.0, -6.0, 4.0], "look_at": [0.0, 0.0, 0.0], "width": 32, "height": 24},
            "lod": {"frustum_cull": True}}


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def write_json(path: Path, doc) -> Path:
    Path(path).write_text(json.dumps(doc))
    return Path(path)
