"""Installing a freshly baked pack into the output folder, and cleaning what killed bakes left there.

The batch process is the only writer of the output folder: a bake writes into this batch's locked work
folder (:class:`WorkDir`), and :func:`install_pack` checks the result completely before renaming it
into place, so a bake killed at any moment leaves the previous pack or none.
"""
from __future__ import annotations

import errno
import os
import shutil
import tempfile
import time
from pathlib import Path

from instlod.bake import cache
from instlod.runtime.pack import load_pack

try:
    import fcntl
except ImportError:  # pragma: no cover (Windows: stale work folders are then judged by age alone)
    fcntl = None

#: A ``*.lodpack.tmp-*`` file older than this (seconds) is a leftover of a killed bake.  A live
#: writer holds its temporary file for the time of one write, far less than this.
STALE_TEMP_SECONDS = 600.0


def levels_of(pack) -> list[dict]:
    """The per-level figures a record keeps (read back from the pack; the shape of every JSON
    document, :meth:`~instlod.runtime.pack.Pack.level_summaries`)."""
    return pack.level_summaries()


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def install_pack(partial: Path, final: Path) -> tuple[dict, list[dict]]:
    """Check the freshly baked ``partial`` completely, then rename it to ``final``.

    Returns (identity for the cache record, levels).  Raises :class:`PackFormatError` if the bake
    produced something the reader refuses; ``final`` is then untouched.
    """
    pack = load_pack(partial)
    for name in pack.manifest["blobs"]:
        pack.blob(name)
    for lv in pack.levels:
        if lv.held:  # a partial pack names no arrays for the others
            lv.positions  # noqa: B018 (validates shapes and index ranges)
    levels = levels_of(pack)
    digest = cache.file_sha256(partial)
    final.parent.mkdir(parents=True, exist_ok=True)
    with open(partial, "rb") as f:
        os.chmod(partial, 0o644)
        try:
            os.replace(partial, final)
        except OSError as err:
            if err.errno != errno.EXDEV:
                raise
            fd, tmp = tempfile.mkstemp(prefix=final.name + ".tmp-", dir=final.parent)
            with os.fdopen(fd, "wb") as out:
                shutil.copyfileobj(f, out)
                out.flush()
                os.fsync(out.fileno())
            os.chmod(tmp, 0o644)
            with open(tmp, "rb") as f2:
                os.replace(tmp, final)
                return cache.pack_identity(os.fstat(f2.fileno()), digest), levels
        st = os.fstat(f.fileno())  # our file, even if another process replaces ``final`` meanwhile
    _fsync_dir(final.parent)
    return cache.pack_identity(st, digest), levels


def _is_stale_temp(name: str) -> bool:
    return ".lodpack.tmp-" in name or ".json.tmp-" in name or ".partial.tmp-" in name


def clean_stale(out_dir: Path, *, older_than_s: float = STALE_TEMP_SECONDS) -> int:
    """Remove what killed bakes left in ``out_dir``; returns how many files and folders went.

    * ``*.lodpack.tmp-*`` (the pack writer's temporary files) and ``*.json.tmp-*`` (records) older than
      ``older_than_s``;
    * work folders ``.instlod-cache/work-*`` whose owner is gone (its lock is free).
    """
    removed = 0
    if not out_dir.is_dir():
        return 0
    now = time.time()
    for root, dirs, files in os.walk(out_dir):
        rootp = Path(root)
        if rootp == out_dir / cache.CACHE_DIR:
            for d in [d for d in dirs if d.startswith("work-")]:
                dirs.remove(d)
                if _work_dir_abandoned(rootp / d, now, older_than_s):
                    shutil.rmtree(rootp / d, ignore_errors=True)
                    removed += 1
        for name in files:
            if _is_stale_temp(name):
                p = rootp / name
                try:
                    if now - p.stat().st_mtime >= older_than_s:
                        p.unlink()
                        removed += 1
                except OSError:
                    pass
    return removed


def _work_dir_abandoned(d: Path, now: float, older_than_s: float) -> bool:
    """True if no live batch owns ``d``: its lock is free (and, so as not to race an owner between
    creating and locking it, the lock file is not brand new)."""
    lock = d / ".lock"
    try:
        if fcntl is None or not lock.exists():
            return now - d.stat().st_mtime >= older_than_s
        if now - lock.stat().st_mtime < min(older_than_s, 60.0):
            return False
        fd = os.open(lock, os.O_RDWR)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False  # a live batch holds it
    finally:
        os.close(fd)  # releases the lock we may have taken
    return True


class WorkDir:
    """``OUT/.instlod-cache/work-*``: where this batch's bakes write before install; locked while alive."""

    def __init__(self, out_dir: Path):
        base = out_dir / cache.CACHE_DIR
        base.mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix="work-", dir=base))
        self._fd = os.open(self.path / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        if fcntl is not None:
            fcntl.flock(self._fd, fcntl.LOCK_EX)

    def close(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)
        os.close(self._fd)


