"""Installing a freshly baked pack into the output folder, and cleaning what killed bakes left there.

The batch process is the only writer of the output folder: a bake writes into this batch's locked work
folder (:class:`WorkDir`), and :func:`install_pack` checks the result completely before renaming it
into place, so a bake killed at any moment leaves the previous pack or none.  Whoever writes a pack
(a single bake, an install) holds its :class:`OutputLock`, and removes the temporary files killed
writers left for it (:func:`remove_own_temps`).
"""
from __future__ import annotations

import errno
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

from instlod.bake import cache
from instlod.runtime.errors import OutputError, os_reason
from instlod.runtime.limits import Limits
from instlod.runtime.pack import load_pack

try:
    import fcntl
except ImportError:  # pragma: no cover (Windows: stale work folders are then judged by age alone)
    fcntl = None

#: How long an install waits for the lock of its pack (seconds): another batch's install holds it for
#: the length of a rename; a single bake writing that pack holds it for its whole bake (then the asset
#: fails, and is baked again next run).
INSTALL_LOCK_WAIT_S = 10.0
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


class OutputLock:
    """An exclusive lock on one output file, held while it is written: ``flock`` on ``.<name>.lock``
    beside it (removed on release).  Two bakes into one pack would both report success while one
    result is lost; with the lock the second says so at once (:class:`OutputError`, exit 3).

    The lock file is removed by its holder; a waiter that locked a file removed meanwhile (its inode
    is no longer the path's) tries again, so two holders never hold different files of one name.
    """

    def __init__(self, path: Path, *, wait_s: float = 0.0):
        self.path = Path(path)
        self.lock_path = self.path.parent / f".{self.path.name}.lock"
        self.wait_s = wait_s  # how long to wait for another holder before refusing
        self._fd: int | None = None

    def acquire(self) -> "OutputLock":
        if fcntl is None:  # pragma: no cover
            return self
        deadline = time.monotonic() + self.wait_s
        while True:
            try:
                return self._try_acquire()
            except _Held as held:
                if time.monotonic() >= deadline:
                    raise OutputError(f"{self.path}: another instlod process"
                                      f"{f' (pid {held.pid})' if held.pid else ''} is writing it; try again "
                                      f"when it is done") from None
                time.sleep(0.05)

    def _try_acquire(self) -> "OutputLock":
        for _ in range(100):
            try:
                fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
            except OSError as err:
                raise OutputError(f"{self.path}: cannot write the pack ({os_reason(err)})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                holder = _read_pid(fd)
                os.close(fd)
                raise _Held(holder) from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.lock_path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                try:  # who holds it, for the message of the next one (a full disk may refuse even this)
                    os.ftruncate(fd, 0)
                    os.write(fd, f"{os.getpid()}\n".encode())
                except OSError:
                    pass
                self._fd = fd
                return self
            os.close(fd)  # the holder removed it as we locked it: take the new one
        raise OutputError(f"{self.path}: cannot lock it (its lock file keeps changing)")

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            os.unlink(self.lock_path)
        except OSError:
            pass
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


class _Held(Exception):
    """The lock is held by another process (``pid`` if it wrote it)."""

    def __init__(self, pid: int | None):
        super().__init__(pid)
        self.pid = pid


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
        return int(text) if text.isdigit() else None
    except OSError:
        return None


#: The temporary files of the pack writer (``tempfile.mkstemp``: the name, ``.tmp-`` and 8 characters).
_TEMP_SUFFIX = re.compile(r"\.tmp-[a-z0-9_]{8}$")


def remove_own_temps(path: Path) -> int:
    """Remove ``<name>.tmp-XXXXXXXX`` files of ``path`` that a killed writer left (call it holding
    :class:`OutputLock` on ``path``: no live instlod writer has one open then).  Returns how many."""
    removed = 0
    prefix = Path(path).name + ".tmp-"
    try:
        names = [n for n in os.listdir(Path(path).parent or ".") if n.startswith(prefix)]
    except OSError:
        return 0
    for name in names:
        if _TEMP_SUFFIX.search(name[len(Path(path).name):]) and len(name) == len(prefix) + 8:
            try:
                os.unlink(Path(path).parent / name)
                removed += 1
            except OSError:
                pass
    return removed


def install_pack(partial: Path, final: Path, *, limits: Limits | None = None) -> tuple[dict, list[dict]]:
    """Check the freshly baked ``partial`` completely (within ``limits``), then rename it to ``final``
    (holding :class:`OutputLock` on it; a single bake writing ``final`` makes this an
    :class:`OutputError`).

    Returns (identity for the cache record, levels).  Raises :class:`PackFormatError` if the bake
    produced something the reader refuses; ``final`` is then untouched.
    """
    pack = load_pack(partial, limits=limits)
    for name in pack.manifest["blobs"]:
        pack.blob(name)
    for lv in pack.levels:
        if lv.held:  # a partial pack names no arrays for the others
            lv.positions  # noqa: B018 (validates shapes and index ranges)
    levels = levels_of(pack)
    digest = cache.file_sha256(partial)
    final.parent.mkdir(parents=True, exist_ok=True)
    with OutputLock(final, wait_s=INSTALL_LOCK_WAIT_S):  # another batch's install takes milliseconds
        remove_own_temps(final)
        return _rename_into_place(partial, final, digest, levels)


def _rename_into_place(partial: Path, final: Path, digest: str, levels: list[dict]) -> tuple[dict, list[dict]]:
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


def _remove_free_lock(lock_file: Path) -> bool:
    """Remove a pack's ``.<name>.lock`` left behind if nobody holds it (taken, then released)."""
    try:
        OutputLock(lock_file.parent / lock_file.name[1:-len(".lock")]).acquire().release()
    except OSError:
        return False
    return not lock_file.exists()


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
            if name.startswith(".") and name.endswith(".lodpack.lock"):
                removed += _remove_free_lock(rootp / name)
                continue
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


