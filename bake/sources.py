"""Source files as untrusted input: what a file is, what it references, and how it is read.

One resolver of references (:func:`resolve`) serves both the loader and the batch's cache key: the key
hashes exactly the files :func:`resolve` lists, and the loader hands trimesh the source's bytes with a
resolver that serves exactly those files and nothing else (:class:`Served`).  So the key always covers
what the bake read.  What is referenced, per format:

* glTF (``.gltf``, ``.glb``): ``buffers[].uri`` and ``images[].uri`` (a URI holding ``base64,`` is
  embedded, as trimesh reads it).  The JSON is checked first (:func:`check_gltf`): types, indices in
  range, a node hierarchy that is a tree, finite transforms, and the triangles it places, counted
  before anything is expanded.
* OBJ: the files of every ``mtllib`` statement (a line whose first word is ``mtllib``; comments never
  count), and the ``map_Kd`` image of each of their materials (relative to the MTL's folder; trimesh
  reads no other map).  trimesh itself takes the first ``mtllib`` text anywhere in the file, comments
  included, and only one library: the loader prepends one ``mtllib`` line naming all the libraries
  merged (:func:`obj_for_trimesh`), so trimesh reads what :func:`resolve` found.  Text is UTF-8, or
  Latin-1 line by line where a line is not UTF-8.
* PLY: the header's ``comment TextureFile NAME`` (the last one, as trimesh reads it).
* STL: nothing.

Files are opened only after ``stat`` says they are regular files (a FIFO would block, ``/dev/zero``
never ends, a symbolic link loop never resolves; a symbolic link to a regular file is fine and its
target's size counts), without blocking (``O_NONBLOCK``), and read with a size cap: the source and
everything it references together at most ``Limits.source_bytes``.

numpy-free and trimesh-free: the batch process runs this for every asset before any bake starts.
"""
from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import stat
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import unquote

from instlod.runtime import limits as _limits
from instlod.runtime.errors import InputError, printable
from instlod.runtime.limits import Limits

SUPPORTED = (".glb", ".gltf", ".obj", ".ply", ".stl")
#: A glTF's JSON (a ``.gltf`` file, or a ``.glb``'s JSON chunk) is parsed only up to this size...
MAX_JSON_BYTES = 64 << 20
#: ...and this many values (``[``, ``{`` and ``,`` counted before parsing: each costs ~60 bytes once
#: parsed, so 4M values stay under ~250 MB).
MAX_JSON_VALUES = 4_000_000
#: Largest entry of a glTF node transform (the loader's ``MAX_COORDINATE``: float32 positions).
MAX_TRANSFORM = 1e29
#: A PLY header is at most this long.
MAX_PLY_HEADER_BYTES = 1 << 20
_SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")
_CHUNK = 1 << 20


def _err(path: Path, problem: str) -> InputError:
    return InputError(printable(f"{path}: {problem}"))


# ----------------------------------------------------------------------------------------------
# Files: regular files only, never blocking, size-capped
# ----------------------------------------------------------------------------------------------

_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISSOCK, "a socket"))


def file_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` cannot be read as an input file, in the words every command uses, or None.

    ``no such file``, ``no such file (a broken symbolic link)``, ``is a symbolic link loop``,
    ``is not a file`` (a folder), ``is not a regular file (a FIFO)`` (or a device, a socket), ``cannot
    read (...)``.  ``stat`` alone: nothing is opened.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return "no such file (a broken symbolic link)" if os.path.islink(path) else "no such file"
    except OSError as err:
        if err.errno == errno.ELOOP:
            return "is a symbolic link loop"
        return f"cannot read ({err.strerror or err})"
    if stat.S_ISDIR(st.st_mode):
        return "is not a file"
    if not stat.S_ISREG(st.st_mode):
        kind = next((name for test, name in _KINDS if test(st.st_mode)), "not a file")
        return f"is not a regular file ({kind})"
    return None


def source_problem(src: str | os.PathLike) -> str | None:
    """Why ``src`` cannot be a source at all (see :func:`file_problem`; or an unsupported type), or
    None.  The same words alone and in a batch."""
    problem = file_problem(src)
    if problem:
        return problem
    suffix = Path(src).suffix
    if suffix.lower() not in SUPPORTED:
        return f"unsupported file type {suffix or '(none)'!r} (expected one of {', '.join(SUPPORTED)})"
    return None


class _Open:
    """A regular file opened without blocking; ``size`` from ``fstat`` of what was opened (a file
    swapped for a FIFO between ``stat`` and ``open`` is caught here)."""

    def __init__(self, path: Path, owner: Path, what: str):
        problem = file_problem(path)
        if problem:
            raise _err(owner, problem if what == "" else f"{what} {problem}")
        try:
            self.fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
        except OSError as err:
            raise _err(owner, f"{what + ' ' if what else ''}cannot be read ({err.strerror or err})") from None
        st = os.fstat(self.fd)
        if not stat.S_ISREG(st.st_mode):
            os.close(self.fd)
            raise _err(owner, f"{what + ' ' if what else ''}is not a regular file")
        self.size = st.st_size
        self.path = path

    def read(self, n: int) -> bytes:
        return os.read(self.fd, n)

    def close(self) -> None:
        os.close(self.fd)


class Budget:
    """The bytes an asset may read: the source and what it references together (``Limits.source_bytes``;
    a file counted once however often it is named)."""

    def __init__(self, src: Path, limits: Limits):
        self.src, self.limit, self.used, self._seen = src, limits.source_bytes, 0, set()

    def charge(self, path: Path, size: int, what: str) -> None:
        key = os.path.realpath(path)
        if key in self._seen:
            return
        self._seen.add(key)
        self.used += size
        if self.used > self.limit:
            over = _limits.over("source-bytes", self.used, self.limit, "bytes")
            raise _err(self.src, f"is {over}" if len(self._seen) == 1 else
                                 f"it and the files it references take {over}")


def read_file(path: Path, budget: Budget, *, owner: Path | None = None, what: str = "",
              head: int | None = None) -> bytes:
    """The bytes of the regular file ``path`` (or its first ``head`` bytes), charged to ``budget``
    (all of the file's size counts, even with ``head``).  ``owner``/``what`` name it in errors:
    ``a.gltf: references 'a.bin', which is not a regular file (a FIFO)``."""
    owner = owner or path
    f = _Open(path, owner, what)
    try:
        budget.charge(path, f.size, what)
        want = f.size if head is None else min(head, f.size)
        chunks, got = [], 0
        while got < want:
            chunk = f.read(min(_CHUNK, want - got))
            if not chunk:
                break
            chunks.append(chunk)
            got += len(chunk)
        return b"".join(chunks)
    finally:
        f.close()


def hash_file(path: Path, budget: Budget, *, owner: Path | None = None, what: str = "") -> str:
    """SHA-256 (hex) of the regular file ``path``, read in 1 MiB chunks and no further than its size
    (charged to ``budget``)."""
    owner = owner or path
    f = _Open(path, owner, what)
    try:
        budget.charge(path, f.size, what)
        h, left = hashlib.sha256(), f.size
        while left > 0:
            chunk = f.read(min(_CHUNK, left))
            if not chunk:
                break
            h.update(chunk)
            left -= len(chunk)
        return h.hexdigest()
    finally:
        f.close()


# ----------------------------------------------------------------------------------------------
# References
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Reference:
    """A file a source uses.  ``name``: as the source (or its MTL) writes it; ``path``: resolved,
    inside the source's folder; ``kind``: "buffer" (glTF geometry: required), "image" (glTF),
    "mtl" (OBJ material library), "map" (an MTL's ``map_Kd``), "texture" (PLY ``TextureFile``)."""

    name: str
    path: Path
    kind: str

    @property
    def exists(self) -> bool:
        """The file is there (a broken symbolic link counts as missing)."""
        return os.path.exists(self.path)

    def what(self, src: Path) -> str:
        """How errors name it: ``references 'tex/a.png',``."""
        return f"references {self.relative(src)!r}, which"

    def relative(self, src: Path) -> str:
        try:
            return self.path.relative_to(src.parent.resolve()).as_posix()
        except ValueError:
            return self.path.as_posix()


def check_reference(src: Path, ref: Any, base: Path | None = None) -> Path | None:
    """Resolve ``ref`` relative to ``base`` (default: ``src``'s folder); refuse anything that leaves
    ``src``'s folder (``../``, an absolute path, a URI with a scheme, a symbolic link pointing out).
    Returns None for an embedded ``data:`` URI."""
    if not isinstance(ref, str) or not ref or "\x00" in ref:
        raise _err(src, f"a reference must be a non-empty file name, not {_short(ref)}")
    if "base64," in ref:  # embedded (trimesh decodes any URI holding "base64,")
        return None
    if ref.startswith("data:"):
        raise _err(src, f"refuses a data: URI that is not base64 ({_short(ref)})")
    if _SCHEME.match(ref) and not re.match(r"^[a-zA-Z]:[\\/]", ref):
        raise _err(src, f"refuses external reference {_short(ref)} (a URI with a scheme)")
    ref_path = unquote(ref).replace("\\", "/")
    if ref_path.startswith("/") or re.match(r"^[a-zA-Z]:/", ref_path):
        raise _err(src, f"refuses absolute path reference {_short(ref)}")
    folder = src.parent.resolve()
    try:
        target = ((base or folder) / ref_path).resolve()
    except (OSError, RuntimeError, ValueError):  # a symbolic link loop
        raise _err(src, f"references {_short(ref)}, which is a symbolic link loop") from None
    if folder != target and folder not in target.parents:
        raise _err(src, f"refuses reference {_short(ref)} that points outside its folder")
    return target


def _short(v: Any, n: int = 80) -> str:
    text = repr(v)
    return text if len(text) <= n else text[:n - 3] + "..."


@dataclass
class MtlLib:
    """One OBJ material library as the loader hands it on: its reference, its lines (decoded), and
    for each ``map_Kd`` line (by line number) the index of its image in ``Resolved.refs``."""

    ref: Reference
    lines: list[str] = field(default_factory=list)
    maps: dict[int, int] = field(default_factory=dict)
    readable: bool = False


@dataclass
class Resolved:
    """What :func:`resolve` found: every reference (in file order, missing ones too), and what the
    loader needs to hand trimesh the same files (the glTF JSON as checked, the OBJ's libraries)."""

    src: Path
    refs: list[Reference]
    budget: Budget
    gltf: dict | None = None
    gltf_changed: bool = False  # strings were made valid Unicode: hand trimesh the re-encoded JSON
    mtls: list[MtlLib] = field(default_factory=list)
    textured_materials: set[str] = field(default_factory=set)  # names whose material names a texture

    def files(self) -> list[Path]:
        """The referenced files, sorted, without duplicates (missing ones too)."""
        return sorted({r.path for r in self.refs})


def resolve(src: str | os.PathLike, limits: Limits = _limits.DEFAULT) -> Resolved:
    """The one resolver: the files ``src`` references (see the module doc), after checking ``src``
    itself (a regular file of a supported type, within ``limits.source_bytes``).

    Raises :class:`InputError` (one line naming ``src``) for a source that cannot be used, a glTF whose
    JSON is malformed or places more than ``limits.triangles``, a reference that leaves the source's
    folder, or one that exists but is no regular file.  Missing references are listed (the loader
    decides: a missing glTF buffer is an error, a missing MTL or image a warning).
    """
    src = Path(src)
    problem = source_problem(src)
    if problem:
        raise _err(src, problem)
    budget = Budget(src, limits)
    ext = src.suffix.lower()
    res = Resolved(src, [], budget)
    if ext in (".gltf", ".glb"):
        doc, changed = gltf_json(src, budget)
        check_gltf(src, doc, limits)  # noqa: F821 (imported at the foot of the module)
        res.gltf, res.gltf_changed = doc, changed
        for key, kind in (("buffers", "buffer"), ("images", "image")):
            for item in doc.get(key, []):
                if "uri" in item:
                    p = check_reference(src, item["uri"])
                    if p is not None:
                        res.refs.append(Reference(item["uri"], p, kind))
        res.textured_materials = _gltf_textured_materials(doc)
    elif ext == ".obj":
        for name in obj_mtllibs(src, budget):
            p = check_reference(src, name)
            lib = MtlLib(Reference(name, p, "mtl"))
            res.refs.append(lib.ref)
            res.mtls.append(lib)
            if not lib.ref.exists:
                continue
            data = read_file(p, budget, owner=src, what=lib.ref.what(src))
            lib.readable = True
            lib.lines = decode_lines(data)
            material = None
            for i, line in enumerate(lib.lines):
                words = line.split()
                if not words:
                    continue
                if words[0].lower() == "newmtl":
                    material = " ".join(words[1:])
                elif words[0].lower() == "map_kd" and len(words) > 1:
                    name_ = mtl_map_name(line)
                    q = check_reference(src, name_, base=p.parent)
                    if q is None:
                        continue
                    lib.maps[i] = len(res.refs)
                    res.refs.append(Reference(name_, q, "map"))
                    if material is not None:
                        res.textured_materials.add(material)
    elif ext == ".ply":
        name = ply_texture_name(src, budget)
        if name:
            p = check_reference(src, name)
            if p is not None:
                res.refs.append(Reference(name, p, "texture"))
    for r in res.refs:  # exists, but a FIFO, a device, a loop: refused before anything opens it
        if r.exists and r.kind != "mtl":
            problem = file_problem(r.path)
            if problem:
                raise _err(src, f"{r.what(src)} {problem}")
    return res


# ----------------------------------------------------------------------------------------------
# Text: UTF-8, or Latin-1 where a line is not UTF-8
# ----------------------------------------------------------------------------------------------

def decode_text(data: bytes) -> str:
    """``data`` as text: UTF-8 if all of it is, else line by line, UTF-8 where a line is and Latin-1
    where it is not (an OBJ written by an old exporter with one accented name).  Never fails."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return "".join(_decode_line(line) for line in data.splitlines(keepends=True))


def decode_lines(data: bytes) -> list[str]:
    return decode_text(data).splitlines()


def _decode_line(line: bytes) -> str:
    try:
        return line.decode("utf-8")
    except UnicodeDecodeError:
        return line.decode("latin-1")


def obj_mtllibs(src: Path, budget: Budget) -> list[str]:
    """The file names of every ``mtllib`` statement of an OBJ, in order: lines whose first word is
    ``mtllib`` (comments never count).  Found with ``bytes.find`` over the file in 1 MiB chunks: a
    1 GB OBJ is scanned at memory speed, never held whole (a line longer than 64 KiB is no statement
    this looks at)."""
    names: list[str] = []

    def scan(block: bytes) -> None:
        i = block.find(b"mtllib")
        while i >= 0:
            start = block.rfind(b"\n", 0, i) + 1
            end = block.find(b"\n", i)
            end = len(block) if end < 0 else end
            words = _decode_line(block[start:end]).split()
            if words and words[0] == "mtllib":
                names.extend(words[1:])
            i = block.find(b"mtllib", end)

    f = _Open(src, src, "")
    try:
        budget.charge(src, f.size, "")
        carry, left, skipping = b"", f.size, False
        while True:
            chunk = f.read(min(_CHUNK, left)) if left > 0 else b""
            left -= len(chunk)
            eof = left <= 0 or not chunk
            if skipping:  # inside an over-long line: drop it up to its end
                cut = chunk.find(b"\n")
                if cut < 0 and not eof:
                    continue
                chunk, skipping = (chunk[cut + 1:] if cut >= 0 else b""), False
            buf = carry + chunk
            if eof:
                scan(buf)
                break
            cut = buf.rfind(b"\n")
            if cut < 0:
                carry, skipping = (b"", True) if len(buf) > 1 << 16 else (buf, False)
                continue
            scan(buf[:cut])
            carry = buf[cut + 1:]
    finally:
        f.close()
    return names


#: MTL map options and how many arguments each takes at most (``-o u [v [w]]``).
_MAP_OPTIONS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1, "-imfchan": 1,
                "-mm": 2, "-o": 3, "-s": 3, "-t": 3, "-texres": 1, "-type": 1}


def mtl_map_name(line: str) -> str:
    """The file name of an MTL map statement (``map_Kd -s 1 1 1 -bm 0.5 tex/wood grain.png`` ->
    ``tex/wood grain.png``): options and their arguments skipped, the rest of the line as written."""
    rest = line.strip().split(None, 1)[1] if len(line.split()) > 1 else ""
    while rest.startswith("-"):
        parts = rest.split(None, 1)
        opt, rest = parts[0].lower(), parts[1] if len(parts) > 1 else ""
        for _ in range(_MAP_OPTIONS.get(opt, 0)):
            parts = rest.split(None, 1)
            if len(parts) < 2 or not _is_option_arg(parts[0], opt):
                break
            rest = parts[1]
    return rest.strip()


def _is_option_arg(word: str, opt: str) -> bool:
    if opt in ("-imfchan", "-type", "-blendu", "-blendv", "-cc", "-clamp"):
        return True
    try:
        float(word)
        return True
    except ValueError:
        return False


def ply_texture_name(src: Path, budget: Budget) -> str | None:
    """The header's ``comment TextureFile NAME`` (the last one, as trimesh reads it), or None."""
    head = read_file(src, budget, head=MAX_PLY_HEADER_BYTES)
    end = head.find(b"end_header")
    if end < 0:
        return None  # the loader reports the malformed header
    name = None
    for raw in head[:end].splitlines():
        text = _decode_line(raw).strip()
        i = text.lower().find("texturefile")
        if i >= 0:
            name = text[i + 11:].strip() or None
    return name


# ----------------------------------------------------------------------------------------------
# glTF: the JSON, checked before trimesh sees it
# ----------------------------------------------------------------------------------------------

_SURROGATE = re.compile("[\ud800-\udfff]")


def _valid_unicode(node: Any) -> tuple[Any, bool]:
    """``node`` with lone surrogates (``"\\ud800"`` is valid JSON, not valid Unicode) made U+FFFD."""
    if isinstance(node, str):
        fixed = _SURROGATE.sub("\ufffd", node)
        return fixed, fixed is not node and fixed != node
    if isinstance(node, list):
        out, changed = [], False
        for v in node:
            v2, c = _valid_unicode(v)
            out.append(v2)
            changed |= c
        return out, changed
    if isinstance(node, dict):
        out, changed = {}, False
        for k, v in node.items():
            k2, c1 = _valid_unicode(k)
            v2, c2 = _valid_unicode(v)
            out[k2] = v2
            changed |= c1 | c2
        return out, changed
    return node, False


def _refuse_constant(name: str) -> None:
    raise ValueError(f"{name} is not a JSON number")


def parse_json(src: Path, text: bytes, what: str) -> Any:
    """Parse untrusted JSON within :data:`MAX_JSON_BYTES` and :data:`MAX_JSON_VALUES`; deep nesting,
    NaN/Infinity and >4300-digit integers are refused.  One-line InputError."""
    if len(text) > MAX_JSON_BYTES:
        raise _err(src, f"{what} is {len(text):,} bytes, over the {MAX_JSON_BYTES:,} this reader parses")
    values = text.count(b"[") + text.count(b"{") + text.count(b",")
    if values > MAX_JSON_VALUES:
        raise _err(src, f"{what} holds {values:,} values, over the {MAX_JSON_VALUES:,} this reader parses")
    try:
        return json.loads(text.decode("utf-8"), parse_constant=_refuse_constant)
    except RecursionError:
        raise _err(src, f"{what} is malformed (nested too deeply)") from None
    except (UnicodeDecodeError, ValueError) as err:
        raise _err(src, f"{what} is malformed ({err.__class__.__name__}: {_first_line(err)})") from None


def _first_line(err: Exception) -> str:
    text = str(err).strip()
    return (text.splitlines()[0] if text else err.__class__.__name__)[:200]


def glb_chunks(src: Path, data: bytes) -> tuple[bytes, int]:
    """(JSON chunk, offset just past it) of a binary glTF's bytes (at least its first 20 + JSON)."""
    if len(data) < 20 or data[:4] != b"glTF":
        raise _err(src, "not a binary glTF file (bad magic or truncated header)")
    _, _, length = struct.unpack_from("<4sII", data, 0)
    size = os.stat(src).st_size
    if length > size:
        raise _err(src, f"truncated glTF: header says {length} bytes, file has {size}")
    clen, ctype = struct.unpack_from("<II", data, 12)
    if ctype != 0x4E4F534A or 20 + clen > size:
        raise _err(src, "truncated or malformed glTF JSON chunk")
    return data[20:20 + clen], 20 + clen


def gltf_json(src: Path, budget: Budget) -> tuple[dict, bool]:
    """(the glTF's JSON, made valid Unicode; whether that changed it).  A ``.glb``'s binary chunk is
    not read here."""
    if src.suffix.lower() == ".glb":
        head = read_file(src, budget, head=20)
        if len(head) < 20 or head[:4] != b"glTF":
            raise _err(src, "not a binary glTF file (bad magic or truncated header)")
        (clen,) = struct.unpack_from("<I", head, 12)
        if clen > MAX_JSON_BYTES:
            raise _err(src, f"glTF JSON is {clen:,} bytes, over the {MAX_JSON_BYTES:,} this reader parses")
        text, _ = glb_chunks(src, read_file(src, budget, head=20 + clen))
    else:
        text = read_file(src, budget)
    doc = parse_json(src, text, "glTF JSON")
    if not isinstance(doc, dict):
        raise _err(src, "glTF JSON is not an object")
    return _valid_unicode(doc)


_ARRAYS = ("accessors", "animations", "buffers", "bufferViews", "cameras", "images", "materials", "meshes",
           "nodes", "samplers", "scenes", "skins", "textures")
_COMPONENTS = {5120, 5121, 5122, 5123, 5125, 5126}
_TYPES = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


# The glTF document's checks live in their own module; it uses this one's helpers, so it is imported last.
from instlod.bake.gltf_check import _gltf_textured_materials, check_gltf  # noqa: E402, F401
