"""The batch bake's content cache: a key per asset, a sidecar record per pack, the hit test.

Key (a SHA-256 hex string) = hash of the canonical JSON of::

    {"cache_format": 1, "instlod": <instlod version>, "toolchain": {<library>: <version>, ...},
     "settings": <BakeSettings.to_json()>, "files": [[<relative name>, <sha256 of its bytes>], ...]}

``toolchain`` holds the installed versions of the libraries whose output lands in a pack (pymeshlab's
decimation, trimesh's parsing, ...): upgrading one re-bakes, as upgrading instlod does.  ``files`` is
the source itself and every file it uses (:func:`instlod.bake.sources.resolve`, the resolver the loader
uses too: a .gltf's .bin and images, an .obj's .mtl files and their ``map_Kd`` images, a .ply's
``TextureFile``), named relative to the source's folder (so moving the whole asset folder keeps the
key), sorted.  A dependency that does not exist hashes as ``"missing"`` (the bake reports it; creating
the file later changes the key).

The record of a baked pack is a small JSON sidecar ``OUT/.instlod-cache/<pack path>.json``, written
atomically *after* the pack.  A hit needs all of: the record's key equals the new key, the pack exists
and is the file the record describes (same inode, size and mtime, or failing that the same SHA-256, for
folders restored by a copy), and the pack opens with :func:`instlod.runtime.load_pack`.  A bake killed
between pack and record leaves the old record, whose pack identity no longer matches: a miss, never a
stale hit.

The key is computed before the bake starts, so a source edited during its bake is baked again next run.

A bake that refuses its source leaves a failure record ``OUT/.instlod-cache/<pack path>.failed.json``
with the key and the error: an unchanged re-run reports the same failure without baking it again.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from instlod.bake import sources
from instlod.runtime import __version__ as INSTLOD_VERSION
from instlod.runtime import limits as _limits
from instlod.runtime.errors import InstlodError
from instlod.runtime.limits import Limits
from instlod.runtime.pack import atomic_write, canonical_json, load_pack

CACHE_FORMAT = 1
#: Distributions whose versions enter the key (their output lands in the pack bytes).
TOOLCHAIN = ("numpy", "pymeshlab", "trimesh", "xatlas", "openimageio", "pyrender-maintained", "PyOpenGL",
             "pillow")
#: Folder (inside the output folder) holding the sidecar records and the batch's work folders.
CACHE_DIR = ".instlod-cache"


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def toolchain() -> dict[str, str | None]:
    """{distribution: installed version or None} for :data:`TOOLCHAIN`."""
    from importlib import metadata  # noqa: PLC0415

    out: dict[str, str | None] = {}
    for name in TOOLCHAIN:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def settings_json(settings: Any) -> dict:
    """The canonical settings dict: ``settings.to_json()``, or a mapping as is."""
    if isinstance(settings, Mapping):
        return dict(settings)
    return settings.to_json()


def source_files(src: Path, limits: Limits = _limits.DEFAULT) -> list[tuple[str, Path]]:
    """(relative name, path) of the source and every file it uses, sorted by name: exactly the files
    the loader reads (:func:`instlod.bake.sources.resolve`, the one resolver of references).

    Raises :class:`InputError` for a source that is no regular file of a supported type, a reference
    outside the source's folder or one that is no regular file.
    """
    return _source_files(sources.resolve(src, limits))


def _source_files(res) -> list[tuple[str, Path]]:
    src = res.src
    out = {src.name: src}
    for dep in res.files():
        out[_relative(dep, src)] = dep
    return sorted(out.items())


def _relative(dep: Path, src: Path) -> str:
    try:
        return dep.resolve().relative_to(src.resolve().parent).as_posix()
    except (ValueError, OSError, RuntimeError):  # resolve() refuses these; be safe anyway
        return dep.as_posix()


@dataclass(frozen=True)
class CacheKey:
    """The key of one asset and what went into it (kept in the record to explain a miss)."""

    key: str
    instlod: str
    settings: dict
    files: tuple[tuple[str, str], ...]  # (relative name, sha256 or "missing")
    nbytes: int = 0  # total size of the files (the batch bakes big assets first)
    toolchain: dict = field(default_factory=dict)  # {library: version}
    plan: dict | None = None  # a scene-aware bake: what the plan asks for (PlanRequest.key_fields())

    def record_fields(self) -> dict:
        out = {"key": self.key, "instlod": self.instlod, "toolchain": self.toolchain,
               "settings": self.settings, "files": [list(f) for f in self.files]}
        if self.plan is not None:
            out["plan"] = self.plan
        return out


def compute_key(src: Path, settings: Any, *, version: str = INSTLOD_VERSION,
                libraries: dict | None = None, limits: Limits | None = None, plan: dict | None = None) -> CacheKey:
    """Hash the source, its dependencies, the settings, the instlod version and the toolchain's
    versions (``libraries``, default :func:`toolchain`); see the module doc.  ``plan``: for a
    scene-aware bake, what the plan asks for (``PlanRequest.key_fields()``: the scene as the pack names
    it, its SHA-256, the pack's name and the SHA-256 of the plan's inputs), added to the body as
    ``"plan"``; absent for a full bake (whose key is unchanged).

    Untrusted files are only ``stat``-ed, opened without blocking when they are regular files, and
    read no further than their size and ``limits.source_bytes`` together: a FIFO, ``/dev/zero`` or a
    symbolic link loop named like a source is one :class:`InputError`, never a hang."""
    src = Path(src)
    res = sources.resolve(src, limits or _limits.DEFAULT)
    budget = sources.Budget(src, limits or _limits.DEFAULT)
    files = []
    nbytes = 0
    for rel, path in _source_files(res):
        if path != src and not os.path.exists(path):
            files.append((rel, "missing"))
            continue
        what = "" if path == src else f"references {rel!r}, which"
        digest = sources.hash_file(path, budget, owner=src, what=what)
        nbytes += os.stat(path).st_size
        files.append((rel, digest))
    sj = settings_json(settings)
    libs = dict(toolchain() if libraries is None else libraries)
    body = {"cache_format": CACHE_FORMAT, "instlod": version, "toolchain": libs, "settings": sj,
            "files": [list(f) for f in files]}
    if plan is not None:
        body["plan"] = dict(plan)
    return CacheKey(hashlib.sha256(canonical_json(body)).hexdigest(), version, sj, tuple(files), nbytes, libs,
                    None if plan is None else dict(plan))


# ----------------------------------------------------------------------------------------------
# Records
# ----------------------------------------------------------------------------------------------

def record_path(out_dir: Path, rel_out: str) -> Path:
    return out_dir / CACHE_DIR / (rel_out + ".json")


def write_atomic(path: Path, data: bytes) -> None:
    """Temporary file in the same folder, fsync, rename: readers see the old file or the new one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, [data])


def pack_identity(st: os.stat_result, sha256: str) -> dict:
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "inode": st.st_ino, "sha256": sha256}


def write_record(out_dir: Path, rel_out: str, key: CacheKey, identity: dict, *, source: str,
                 levels: list[dict], warnings: list[str] = ()) -> None:
    """The record of a freshly installed pack (and no failure record any more)."""
    rec = {"cache_format": CACHE_FORMAT, **key.record_fields(), "pack": identity, "source": source,
           "levels": levels, "warnings": list(warnings)}
    write_atomic(record_path(out_dir, rel_out), canonical_json(rec) + b"\n")
    try:
        failure_path(out_dir, rel_out).unlink()
    except FileNotFoundError:
        pass


def failure_path(out_dir: Path, rel_out: str) -> Path:
    return out_dir / CACHE_DIR / (rel_out + ".failed.json")


def write_failure(out_dir: Path, rel_out: str, key: CacheKey, *, source: str, error: str,
                  warnings: list[str] = (), limits: Limits | None = None) -> None:
    """Remember that the bake refused this content (bad input, or a bug in a stage) under these
    ``limits``, so that an unchanged re-run reports the same failure without baking again (``--force``
    retries, and so does raising a limit).  Failures of the process (a crash, a time-out, out of
    memory or disk) are not remembered: they may not recur."""
    rec = {"cache_format": CACHE_FORMAT, **key.record_fields(), "source": source, "error": error,
           "warnings": list(warnings), "limits": (limits or _limits.DEFAULT).to_json()}
    write_atomic(failure_path(out_dir, rel_out), canonical_json(rec) + b"\n")


def check_failure(out_dir: Path, rel_out: str, key: CacheKey, limits: Limits | None = None) -> dict | None:
    """The failure record of this asset if it was made for exactly ``key`` and ``limits`` (else None)."""
    p = failure_path(out_dir, rel_out)
    try:
        if p.stat().st_size > 1 << 20:
            return None
        rec = json.loads(p.read_bytes())
    except (OSError, ValueError, RecursionError):
        return None
    if (not isinstance(rec, dict) or rec.get("cache_format") != CACHE_FORMAT or rec.get("key") != key.key
            or not isinstance(rec.get("error"), str)
            or rec.get("limits", _limits.DEFAULT.to_json()) != (limits or _limits.DEFAULT).to_json()):
        return None
    return rec


def read_record(out_dir: Path, rel_out: str) -> dict | None:
    """The record, or None if absent or unreadable (a damaged record is a miss, not an error)."""
    p = record_path(out_dir, rel_out)
    try:
        if p.stat().st_size > 1 << 20:
            return None
        rec = json.loads(p.read_bytes())
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(rec, dict) or rec.get("cache_format") != CACHE_FORMAT:
        return None
    if not isinstance(rec.get("key"), str) or not isinstance(rec.get("pack"), dict):
        return None
    return rec


def _why_keys_differ(rec: dict, key: CacheKey) -> str:
    if rec.get("instlod") != key.instlod:
        return f"instlod version changed ({rec.get('instlod')} -> {key.instlod})"
    old_libs = rec.get("toolchain") if isinstance(rec.get("toolchain"), dict) else {}
    changed = [f"{n} {old_libs.get(n)} -> {v}" for n, v in sorted(key.toolchain.items()) if old_libs.get(n) != v]
    if changed:
        return "toolchain changed (" + ", ".join(changed) + ")"
    if rec.get("plan") != key.plan:
        old = rec.get("plan") if isinstance(rec.get("plan"), dict) else {}
        new = key.plan or {}
        if not old or not new:
            return "now baked for a scene" if new else "now baked in full (no scene)"
        if old.get("scene") != new.get("scene") or old.get("pack") != new.get("pack"):
            return f"baked for another scene or pack ({old.get('scene')} {old.get('pack')} -> {new.get('scene')} {new.get('pack')})"
        if old.get("scene_sha256") != new.get("scene_sha256"):
            return f"{new.get('scene')} changed"
        return "the plan's inputs changed"
    if rec.get("settings") != key.settings:
        old = rec.get("settings") if isinstance(rec.get("settings"), dict) else {}
        changed = sorted(k for k in set(old) | set(key.settings) if old.get(k) != key.settings.get(k))
        return "settings changed (" + ", ".join(changed) + ")" if changed else "settings changed"
    try:
        old_files = {str(n): str(h) for n, h in rec.get("files", [])}
    except (TypeError, ValueError):
        old_files = {}
    new_files = dict(key.files)
    for name in sorted(set(old_files) | set(new_files)):
        if name not in old_files:
            return f"{name} is new"
        if name not in new_files:
            return f"{name} is no longer used"
        if old_files[name] != new_files[name]:
            return f"{name} changed"
    return "cache key changed"


def check_hit(out_dir: Path, rel_out: str, key: CacheKey, limits: Limits | None = None
              ) -> tuple[bool, str, dict | None]:
    """(hit, reason, record).  ``reason`` says why it is a miss ("" for a hit).  The pack must open
    within ``limits`` (``load_pack``'s)."""
    rec = read_record(out_dir, rel_out)
    if rec is None:
        return False, "not baked before", None
    if rec["key"] != key.key:
        return False, _why_keys_differ(rec, key), rec
    pack = out_dir / rel_out
    try:
        st = os.stat(pack)
    except OSError:
        return False, "pack is missing", rec
    ident = rec["pack"]
    if st.st_size != ident.get("size"):
        return False, "pack changed since it was baked", rec
    if (st.st_ino, st.st_mtime_ns) != (ident.get("inode"), ident.get("mtime_ns")):
        # A copied or restored folder: same bytes are still a hit.
        try:
            if file_sha256(pack) != ident.get("sha256"):
                return False, "pack changed since it was baked", rec
        except OSError:
            return False, "pack is unreadable", rec
    try:
        opened = load_pack(pack, limits=limits)
    except InstlodError as err:
        return False, f"pack does not open ({err})", rec
    rec["levels"] = opened.level_summaries()  # read back from the pack, as for a fresh bake
    rec["partial"] = opened.partial
    return True, "", rec
