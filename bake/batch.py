"""The batch bake: many sources -> a folder of packs, in parallel, cached, crash-isolated.

Stages of :func:`run_batch`, in order:

1. :func:`discover`: expand folders (recursively, sorted) into assets and give each an output path that
   mirrors its input path (``a.glb`` -> ``a.lodpack``; ``a.glb.lodpack`` / ``a.obj.lodpack`` when two
   sources in one folder share a stem).
2. :func:`clean_stale`: remove temporary files and work folders that killed bakes left in the output.
3. Cache check (:mod:`instlod.bake.cache`): an asset whose key matches its record is ``cached``.
4. Bake the rest (biggest inputs first), **one fresh process per asset**: locally a ``forkserver``
   child (the server has numpy, trimesh and pymeshlab imported, so a child starts in ~30 ms); on a
   Dask cluster a subprocess started by the task.  A fresh process per asset is what makes packs reproducible: pymeshlab's
   Hausdorff sampler draws from a process-wide random generator, so the second bake in one process
   gives different error figures than the first.  It also isolates crashes: a child that segfaults or
   is killed marks its asset ``failed`` and the batch goes on.
5. Install each new pack: open it, read every blob (checksums), rename it into place, then write the
   cache record.  The batch process is the only writer of the output folder; a bake killed at any
   moment leaves the previous pack or none.

Nothing here imports Dask unless a scheduler address is given.
"""
from __future__ import annotations

import errno
import os
import pickle
import shutil
import signal
import sys
import tempfile
import threading
import time
import traceback
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

from instlod.bake import cache
from instlod.runtime import __version__ as INSTLOD_VERSION
from instlod.runtime.errors import InputError, InstlodError
from instlod.runtime.pack import load_pack

try:
    import fcntl
except ImportError:  # pragma: no cover (Windows: stale work folders are then judged by age alone)
    fcntl = None

#: Extensions a folder is searched for (compared case-insensitively).
SUPPORTED = (".glb", ".gltf", ".obj", ".ply", ".stl")
#: Exit code of a batch in which some assets failed (see instlod.runtime.errors).
EXIT_BATCH_FAILED = 6
#: A ``*.lodpack.tmp-*`` file older than this (seconds) is a leftover of a killed bake.  A live
#: writer holds its temporary file for the time of one write, far less than this.
STALE_TEMP_SECONDS = 600.0
#: The bake a worker runs, as "module:function" with bake_file's signature (a hook for tests).
DEFAULT_BAKE_FN = "instlod.bake.pipeline:bake_file"
#: Imported once by the forkserver so that each per-asset child starts warm.  Only imports: nothing
#: here creates an OpenGL context or samples a mesh (both must happen in the child).
PRELOAD = ["numpy", "trimesh", "pymeshlab", "instlod.bake.load", "instlod.bake.decimate",
           "instlod.bake.pipeline", "instlod.runtime.pack"]

Echo = Callable[[str], None]


# ----------------------------------------------------------------------------------------------
# Discovery
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Asset:
    """One source of the batch.  ``display``: the path as the user would write it; ``rel_out``: the
    pack's path relative to the output folder (POSIX separators)."""

    src: Path
    display: str
    rel_out: str


def _walk(folder: Path, skip: Path | None) -> list[Path]:
    found = []
    for root, dirs, files in os.walk(folder):
        rootp = Path(root)
        dirs[:] = sorted(d for d in dirs if not d.startswith(".")
                         and (skip is None or (rootp / d).resolve() != skip))
        found.extend(rootp / f for f in sorted(files)
                     if not f.startswith(".") and Path(f).suffix.lower() in SUPPORTED)
    return found


def discover(inputs: list[Path], out_dir: Path) -> list[Asset]:
    """Expand ``inputs`` (files and folders) into assets, in a deterministic order.

    A folder is searched recursively for .glb .gltf .obj .ply .stl (hidden files and folders and the
    output folder skipped); its files' outputs mirror their paths relative to the folder.  A file
    named directly maps to ``<stem>.lodpack`` at the top of the output folder.  When sources in one
    folder share a stem (``a.glb``, ``a.obj``) each keeps its extension (``a.glb.lodpack``).

    Raises :class:`InputError` for a missing input, a file of another type, no sources at all, or
    two inputs that would write the same pack.
    """
    out_res = Path(out_dir).resolve()
    pairs: list[tuple[Path, str, str]] = []  # (src, display, rel path of the source)
    seen: set[Path] = set()
    for inp in inputs:
        inp = Path(inp)
        if inp.is_dir():
            files = [(p, p.relative_to(inp).as_posix()) for p in _walk(inp, out_res)]
        elif inp.is_file():
            if inp.suffix.lower() not in SUPPORTED:
                raise InputError(f"{inp}: unsupported file type {inp.suffix!r} "
                                 f"(expected one of {' '.join(SUPPORTED)})")
            files = [(inp, inp.name)]
        else:
            raise InputError(f"{inp}: no such file or folder")
        for p, rel in files:
            key = p.resolve()
            if key not in seen:
                seen.add(key)
                pairs.append((p, str(p), rel))
    if not pairs:
        raise InputError(f"no {'/'.join(SUPPORTED)} files found in {', '.join(map(str, inputs))}")

    stems: dict[tuple[str, str], int] = {}
    for _, _, rel in pairs:
        r = Path(rel)
        k = (r.parent.as_posix(), r.stem.casefold())
        stems[k] = stems.get(k, 0) + 1
    assets, owners = [], {}
    for src, display, rel in pairs:
        r = Path(rel)
        shared = stems[(r.parent.as_posix(), r.stem.casefold())] > 1
        rel_out = (r.parent / ((r.name if shared else r.stem) + ".lodpack")).as_posix()
        other = owners.get(rel_out.casefold())
        if other is not None:
            raise InputError(f"{display} and {other} would both be baked to {Path(out_dir) / rel_out}; "
                             f"bake them into different folders")
        owners[rel_out.casefold()] = display
        assets.append(Asset(src, display, rel_out))
    return assets


# ----------------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------------

@dataclass
class AssetRecord:
    """The outcome for one asset.  ``status``: "ok" (baked now), "cached" (pack already current) or
    "failed" (``error`` says why, one line naming the file).  ``seconds``: wall time of the bake
    (of the cache check for a cached asset).  ``levels``: read back from the pack."""

    source: str
    output: str
    status: str
    seconds: float = 0.0
    levels: list[dict] | None = None
    error: str | None = None
    cache_hit: bool = False
    reason: str = ""  # why it was baked: "not baked before", "a.bin changed", "forced", ...
    cache_key: str | None = None
    traceback: str | None = None  # internal errors only

    def to_json(self) -> dict:
        d = asdict(self)
        d["seconds"] = round(self.seconds, 4)
        if d["traceback"] is None:
            del d["traceback"]
        return d


@dataclass
class BatchResult:
    records: list[AssetRecord]
    seconds: float
    jobs: int
    scheduler: str | None = None
    removed_stale: int = 0

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.records)

    @property
    def failed(self) -> list[AssetRecord]:
        return [r for r in self.records if r.status == "failed"]

    @property
    def exit_code(self) -> int:
        """0 when every asset is ok or cached, else 6."""
        return EXIT_BATCH_FAILED if self.failed else 0

    def to_json(self) -> dict:
        return {
            "instlod": INSTLOD_VERSION,
            "assets": [r.to_json() for r in self.records],
            "summary": {"total": len(self.records), "ok": self.count("ok"), "cached": self.count("cached"),
                        "failed": self.count("failed"), "seconds": round(self.seconds, 3),
                        "jobs": self.jobs, "scheduler": self.scheduler,
                        "removed_stale_files": self.removed_stale},
            "exit_code": self.exit_code,
        }

    def table(self) -> str:
        """A fixed-width summary table, then one line per failure, then the totals."""
        rows = [("status", "seconds", "levels", "triangles", "asset")]
        for r in self.records:
            tris = "/".join(str(lv["triangles"]) for lv in r.levels) if r.levels else "-"
            rows.append((r.status, f"{r.seconds:.2f}", str(len(r.levels)) if r.levels else "-", tris, r.source))
        widths = [max(len(row[i]) for row in rows) for i in range(4)]
        lines = []
        for row in rows:
            lines.append(f"{row[0]:<{widths[0]}}  {row[1]:>{widths[1]}}  {row[2]:>{widths[2]}}  "
                         f"{row[3]:<{widths[3]}}  {row[4]}".rstrip())
        for r in self.failed:
            lines.append(f"failed: {r.error}")
        where = f"on {self.scheduler}" if self.scheduler else f"with -j {self.jobs}"
        lines.append(f"{len(self.records)} assets in {self.seconds:.2f} s {where}: {self.count('ok')} baked, "
                     f"{self.count('cached')} cached, {self.count('failed')} failed")
        return "\n".join(lines)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _levels_of(pack) -> list[dict]:
    return [{"index": lv.index, "triangles": lv.triangles, "vertices": lv.vertices,
             "error_max": lv.error_max, "error_rms": lv.error_rms} for lv in pack.levels]


# ----------------------------------------------------------------------------------------------
# The bake of one asset (runs in a fresh process)
# ----------------------------------------------------------------------------------------------

def _resolve(ref: str) -> Callable:
    import importlib  # noqa: PLC0415

    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)


def bake_job(src: str, partial: Path, settings: Any, bake_fn: str = DEFAULT_BAKE_FN) -> dict:
    """Bake ``src`` into the file ``partial``; never raises for a bad asset.

    Returns {"status": "ok"|"failed", "seconds", "error", "traceback", "instlod", "toolchain"}.
    """
    t0 = time.perf_counter()
    res: dict[str, Any] = {"status": "ok", "error": None, "traceback": None, "instlod": INSTLOD_VERSION,
                           "toolchain": cache.toolchain()}
    try:
        _resolve(bake_fn)(Path(src), Path(partial), settings)
    except InstlodError as err:
        res.update(status="failed", error=_one_line(err))
    except MemoryError:
        res.update(status="failed", error=f"{src}: out of memory while baking")
    except Exception as err:  # a bug in a stage, not bad input: keep the traceback for the report
        res.update(status="failed", error=_one_line(f"{src}: internal error ({type(err).__name__}: {err})"),
                   traceback=traceback.format_exc())
    res["seconds"] = time.perf_counter() - t0
    return res


def _child_entry(conn, job: dict) -> None:
    """Target of a local per-asset process: bake, send the result, exit."""
    try:
        conn.send(bake_job(job["src"], Path(job["partial"]), job["settings"], job["bake_fn"]))
    finally:
        conn.close()


def _child_main(argv: list[str]) -> int:
    """``python -m instlod.bake.batch --child JOB RESULT``: the per-asset process of a Dask task."""
    job_file, result_file = argv
    with open(job_file, "rb") as f:
        job = pickle.load(f)  # written by our own task, in a private temporary folder
    res = bake_job(job["src"], Path(job["partial"]), job["settings"], job["bake_fn"])
    cache.write_atomic(Path(result_file), pickle.dumps(res))
    return 0


def _died(src: str, code: int | None) -> str:
    if code is not None and code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = "unknown signal"
        return f"{src}: the bake process crashed (killed by signal {-code}, {name})"
    return f"{src}: the bake process exited with code {code} without a result"


# ----------------------------------------------------------------------------------------------
# Runners: yield (task, result) as bakes finish
# ----------------------------------------------------------------------------------------------

@dataclass
class _Task:
    index: int
    asset: Asset
    key: cache.CacheKey
    reason: str
    partial: Path
    started: float = 0.0
    proc: Any = None
    conn: Any = None


def _mp_context():
    import multiprocessing as mp  # noqa: PLC0415

    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        return ctx
    return mp.get_context("spawn")


def _run_local(tasks: list[_Task], settings: Any, *, jobs: int, bake_fn: str,
               timeout_s: float | None) -> Iterator[tuple[_Task, dict]]:
    """At most ``jobs`` per-asset processes at a time; a dead or timed-out child fails its asset."""
    from multiprocessing.connection import wait  # noqa: PLC0415

    ctx = _mp_context()
    queue = list(reversed(tasks))
    running: list[_Task] = []
    try:
        while queue or running:
            while queue and len(running) < jobs:
                t = queue.pop()
                recv, send = ctx.Pipe(duplex=False)
                job = {"src": str(t.asset.src.resolve()), "partial": str(t.partial), "settings": settings,
                       "bake_fn": bake_fn}
                t.proc = ctx.Process(target=_child_entry, args=(send, job), daemon=True,
                                     name=f"instlod-bake-{t.index}")
                t.started = time.perf_counter()
                t.proc.start()
                send.close()
                t.conn = recv
                running.append(t)
            wait_s = None
            if timeout_s is not None:
                wait_s = max(0.0, min(t.started + timeout_s for t in running) - time.perf_counter()) + 0.05
            ready = set(wait([t.conn for t in running] + [t.proc.sentinel for t in running], wait_s))
            now = time.perf_counter()
            for t in list(running):
                res = None
                if t.conn in ready or t.proc.sentinel in ready:
                    try:
                        if t.conn.poll():
                            res = t.conn.recv()
                    except (EOFError, OSError):
                        res = None
                    if res is None:
                        t.proc.join(5)
                        if t.proc.exitcode is None:  # pipe closed but still alive: give it time
                            continue
                        res = {"status": "failed", "error": _died(t.asset.display, t.proc.exitcode),
                               "seconds": now - t.started}
                    else:
                        t.proc.join(30)
                elif timeout_s is not None and now - t.started > timeout_s:
                    t.proc.kill()
                    t.proc.join(5)
                    res = {"status": "failed", "seconds": now - t.started,
                           "error": f"{t.asset.display}: the bake took longer than {timeout_s:g} s and was stopped"}
                if res is not None:
                    t.conn.close()
                    running.remove(t)
                    yield t, res
    finally:
        for t in running:
            if t.proc.is_alive():
                t.proc.kill()
            t.proc.join(5)
            t.conn.close()


def _dask_task(job: dict) -> dict:
    """Runs on a Dask worker: bake in a fresh subprocess, return the result and the pack's bytes.

    A subprocess because Dask's worker processes are daemonic (no multiprocessing children), and
    because a fresh process per asset is what makes packs reproducible (see the module doc).  At most
    one bake runs per worker process at a time whatever its thread count.
    """
    import subprocess  # noqa: PLC0415

    with _DASK_LOCK, tempfile.TemporaryDirectory(prefix="instlod-dask-") as tmp:
        tmp = Path(tmp)
        job = dict(job, partial=str(tmp / "pack.partial"))
        (tmp / "job.pickle").write_bytes(pickle.dumps(job))
        t0 = time.perf_counter()
        try:
            proc = subprocess.run([sys.executable, "-m", "instlod.bake.batch", "--child",
                                   str(tmp / "job.pickle"), str(tmp / "result.pickle")],
                                  stdin=subprocess.DEVNULL, capture_output=True, timeout=job.get("timeout_s"))
        except subprocess.TimeoutExpired:
            return {"status": "failed", "seconds": time.perf_counter() - t0,
                    "error": f"{job['display']}: the bake took longer than {job['timeout_s']:g} s and was stopped"}
        try:
            res = pickle.loads((tmp / "result.pickle").read_bytes())
        except FileNotFoundError:
            err = _died(job["display"], proc.returncode)
            tail = _one_line(proc.stderr.decode("utf-8", "replace")[-300:])
            return {"status": "failed", "seconds": time.perf_counter() - t0,
                    "error": err + (f" ({tail})" if tail and proc.returncode > 0 else "")}
        if res["status"] == "ok":
            res["data"] = Path(job["partial"]).read_bytes()
        return res


#: One bake at a time per Dask worker process, whatever its thread count.
_DASK_LOCK = threading.Lock()


def _version_mismatch(res: dict, key: cache.CacheKey) -> str:
    """What differs between a worker's versions and this process's ("" if nothing)."""
    if res.get("instlod") != key.instlod:
        return f"instlod is {res.get('instlod')}, here {key.instlod}"
    theirs = res.get("toolchain") or {}
    diff = [f"{n} is {theirs.get(n)}, here {v}" for n, v in sorted(key.toolchain.items()) if theirs.get(n) != v]
    return "; ".join(diff)


def _run_dask(tasks: list[_Task], settings: Any, *, scheduler: str, bake_fn: str,
              timeout_s: float | None) -> Iterator[tuple[_Task, dict]]:
    """Submit one task per asset to the cluster; write what the workers return locally.

    Workers read the sources at the same absolute paths as this process (a shared or identical
    checkout); they need no access to the output folder: each returns its pack's bytes, and this
    process installs them exactly as a local bake's.
    """
    try:
        import distributed  # noqa: PLC0415 (only with --scheduler)
    except ImportError as err:
        raise InstlodError("--scheduler needs Dask: pip install 'dask[distributed]'") from err
    try:
        client = distributed.Client(scheduler, timeout="30s", set_as_default=False)
    except (OSError, TimeoutError) as err:
        raise InstlodError(f"cannot reach the Dask scheduler at {scheduler} ({err})") from err
    futures = {}
    try:
        for t in tasks:
            job = {"src": str(t.asset.src.resolve()), "display": t.asset.display, "settings": settings,
                   "bake_fn": bake_fn, "timeout_s": timeout_s}
            t.started = time.perf_counter()
            # A unique key: two clients baking the same content must not share a task (paths differ).
            fut = client.submit(_dask_task, job, key=f"instlod-bake-{t.key.key[:12]}-{uuid.uuid4().hex[:12]}",
                                pure=False)
            futures[fut] = t
        for fut in distributed.as_completed(list(futures), loop=client.loop):
            t = futures.pop(fut)
            try:
                res = fut.result()
            except Exception as err:  # KilledWorker (it crashed the worker), CancelledError, ...
                res = {"status": "failed", "seconds": time.perf_counter() - t.started,
                       "error": _one_line(f"{t.asset.display}: the Dask task failed ({type(err).__name__}: {err})")}
            fut.release()
            if res["status"] == "ok":
                mismatch = _version_mismatch(res, t.key)
                if mismatch:
                    res = {"status": "failed", "seconds": res["seconds"],
                           "error": f"{t.asset.display}: the worker's {mismatch}: its pack would not match "
                                    f"the cache key; install the same versions on the cluster"}
            if res["status"] == "ok":
                with open(t.partial, "wb") as f:
                    f.write(res.pop("data"))
                    f.flush()
                    os.fsync(f.fileno())
            yield t, res
    finally:
        for fut in futures:
            fut.cancel()
        client.close()


# ----------------------------------------------------------------------------------------------
# Installing a pack; cleaning what killed bakes left
# ----------------------------------------------------------------------------------------------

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
        lv.positions  # noqa: B018 (validates shapes and index ranges)
    levels = _levels_of(pack)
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


class _WorkDir:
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


# ----------------------------------------------------------------------------------------------
# Progress
# ----------------------------------------------------------------------------------------------

class _Progress:
    """A click progress bar on a terminal, else one line per asset through ``echo``."""

    def __init__(self, total: int, enabled: bool, echo: Echo):
        self.total, self.done, self.echo = total, 0, echo
        self.bar = None
        if enabled and sys.stderr.isatty():
            import click  # noqa: PLC0415

            self.bar = click.progressbar(length=total, label="baking", file=sys.stderr, show_pos=True,
                                         item_show_func=lambda s: s)
            self.bar.__enter__()
        self.lines = enabled and self.bar is None

    def update(self, rec: AssetRecord) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.update(1, current_item=rec.source)
        elif self.lines:
            line = f"[{self.done}/{self.total}] {rec.status:<6} {rec.seconds:7.2f} s  {rec.source}"
            if rec.status == "failed":
                line += f"\n    {rec.error}"
            self.echo(line)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.__exit__(None, None, None)
            self.bar = None


# ----------------------------------------------------------------------------------------------
# The driver
# ----------------------------------------------------------------------------------------------

def _default_jobs() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        return os.cpu_count() or 1


def _default_echo(line: str) -> None:
    import click  # noqa: PLC0415

    click.echo(line, err=True)


def run_batch(inputs: list[Path], out_dir: Path, settings: Any, *, jobs: int | None = None,
              force: bool = False, scheduler: str | None = None, progress: bool = True,
              echo: Echo | None = None, timeout_s: float | None = None,
              stale_temp_seconds: float = STALE_TEMP_SECONDS, bake_fn: str = DEFAULT_BAKE_FN) -> BatchResult:
    """Bake every source of ``inputs`` into ``out_dir``, skipping those whose pack is current.

    Parameters
    ----------
    inputs : files and folders (see :func:`discover`).
    out_dir : output folder, created if needed; packs mirror the inputs' relative paths.
    settings : a :class:`~instlod.bake.pipeline.BakeSettings` (its ``to_json()`` enters the cache key).
    jobs : bakes at once on this machine [default: the usable cores]; ignored with ``scheduler``.
    force : bake even when the cache says the pack is current.
    scheduler : a Dask scheduler address (``tcp://HOST:PORT``) to bake on a cluster instead.
    progress : show a progress bar (terminal) or a line per finished asset (``echo``).
    echo : where progress lines go [default: stderr].
    timeout_s : stop a bake that takes longer than this many seconds (it fails); None = no limit.
    stale_temp_seconds : age after which a leftover ``*.lodpack.tmp-*`` in ``out_dir`` is removed.
    bake_fn : "module:function" run per asset (for tests); default the single-asset bake.

    Returns a :class:`BatchResult` (``exit_code`` 6 if any asset failed).  Raises :class:`InputError`
    for unusable arguments (a missing input, no sources, two inputs mapping to one pack, ``jobs`` < 1).
    A failing asset never raises: it is a record with status "failed".

    Bakes run in processes started by ``multiprocessing`` (forkserver or spawn), which import the
    calling script's main module: a script that calls this must guard its top level with
    ``if __name__ == "__main__":``.
    """
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    echo = echo or _default_echo
    if jobs is not None and jobs < 1:
        raise InputError(f"-j/--jobs must be at least 1, not {jobs}")
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: the output of a batch must be a folder")
    assets = discover(list(inputs), out_dir)
    n_jobs = min(jobs or _default_jobs(), len(assets))
    out_dir.mkdir(parents=True, exist_ok=True)
    removed = clean_stale(out_dir, older_than_s=stale_temp_seconds)

    records: list[AssetRecord | None] = [None] * len(assets)
    prog = _Progress(len(assets), progress, echo)
    work = _WorkDir(out_dir)
    try:
        tasks = []
        for i, a in enumerate(assets):
            t0 = time.perf_counter()
            rec = AssetRecord(source=a.display, output=str(out_dir / a.rel_out), status="failed")
            try:
                key = cache.compute_key(a.src, settings)
            except Exception as err:  # a bad reference (InputError) or a loader bug: this asset only
                rec.error = _one_line(err if isinstance(err, InstlodError) else
                                      f"{a.display}: internal error reading its references "
                                      f"({type(err).__name__}: {err})")
                rec.seconds = time.perf_counter() - t0
                records[i] = rec
                prog.update(rec)
                continue
            rec.cache_key = key.key
            hit, reason, cached = cache.check_hit(out_dir, a.rel_out, key)
            if hit and not force:
                rec.status, rec.cache_hit, rec.levels = "cached", True, cached.get("levels")
                rec.seconds = time.perf_counter() - t0
                records[i] = rec
                prog.update(rec)
                continue
            tasks.append(_Task(i, a, key, "forced" if hit else reason, work.path / f"{i}.partial"))

        if tasks:
            # Longest first (input size as the proxy): the batch ends sooner than in name order.
            tasks.sort(key=lambda t: (-t.key.nbytes, t.index))
            runner = (_run_dask(tasks, settings, scheduler=scheduler, bake_fn=bake_fn, timeout_s=timeout_s)
                      if scheduler else
                      _run_local(tasks, settings, jobs=n_jobs, bake_fn=bake_fn, timeout_s=timeout_s))
            for t, res in runner:
                records[t.index] = rec = _finish(t, res, out_dir)
                prog.update(rec)
    finally:
        prog.close()
        work.close()
    return BatchResult([r for r in records if r is not None], time.perf_counter() - t_start,
                       jobs=n_jobs, scheduler=scheduler, removed_stale=removed)


def _finish(t: _Task, res: dict, out_dir: Path) -> AssetRecord:
    a = t.asset
    error = res.get("error")
    if error:  # the child was given the absolute path; name the file as the user did
        error = error.replace(str(a.src.resolve()), a.display)
    rec = AssetRecord(source=a.display, output=str(out_dir / a.rel_out), status="failed",
                      seconds=float(res.get("seconds") or 0.0), cache_key=t.key.key, reason=t.reason,
                      error=error, traceback=res.get("traceback"))
    if res["status"] != "ok":
        return rec
    try:
        identity, levels = install_pack(t.partial, out_dir / a.rel_out)
        cache.write_record(out_dir, a.rel_out, t.key, identity, source=a.display, levels=levels)
    except InstlodError as err:
        rec.error = _one_line(f"{a.display}: the bake wrote a pack the reader refuses ({err})")
        return rec
    except OSError as err:  # disk full, permissions: this asset fails, the batch goes on
        rec.error = _one_line(f"{out_dir / a.rel_out}: cannot install the pack ({err.strerror or err})")
        return rec
    rec.status, rec.levels, rec.error = "ok", levels, None
    return rec


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        sys.exit(_child_main(sys.argv[2:]))
    sys.exit("usage: python -m instlod.bake.batch --child JOB RESULT (internal: the per-asset bake of a Dask task)")
