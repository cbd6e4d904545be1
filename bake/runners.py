"""Where the bakes of a batch run: one fresh process per asset, locally or on a Dask cluster.

Both runners yield ``(task, result)`` as bakes finish; ``result`` is :func:`bake_job`'s dict.  A fresh
process per asset is what makes packs reproducible (pymeshlab's samplers draw from a process-wide
generator) and what isolates crashes: a child that segfaults, is killed or overruns its time fails its
asset, and the batch goes on.

``python -m instlod.bake.runners --child JOB RESULT`` is the per-asset process of a Dask task.
"""
from __future__ import annotations

import errno
import os
import pickle
import signal
import sys
import tempfile
import threading
import time
import traceback
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

from instlod import __version__ as INSTLOD_VERSION
from instlod.bake import cache
from instlod.runtime.errors import InstlodError
from instlod.runtime.limits import Limits

#: The bake a worker runs, as "module:function" with bake_file's signature (a hook for tests).
DEFAULT_BAKE_FN = "instlod.bake.pipeline:bake_file"
#: Imported once by the forkserver so that each per-asset child starts warm.  Only imports: nothing
#: here creates an OpenGL context or samples a mesh (both must happen in the child).
PRELOAD = ["numpy", "trimesh", "pymeshlab", "instlod.bake.load", "instlod.bake.decimate",
           "instlod.bake.pipeline", "instlod.runtime.pack"]


def one_line(text: str) -> str:
    """``text`` with every run of whitespace (newlines included) made one space."""
    return " ".join(str(text).split())


# ----------------------------------------------------------------------------------------------
# The bake of one asset (runs in a fresh process)
# ----------------------------------------------------------------------------------------------

def _takes_limits(fn: Callable) -> bool:
    """``fn`` (a bake with ``bake_file``'s signature) takes ``limits=`` (test hooks may not)."""
    import inspect  # noqa: PLC0415

    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return "limits" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


def _resolve(ref: str) -> Callable:
    import importlib  # noqa: PLC0415

    module, _, attr = ref.partition(":")
    return getattr(importlib.import_module(module), attr)


#: A bake that runs longer than this many seconds is stopped and fails (``--timeout``; 0 or None: no limit).
DEFAULT_TIMEOUT_S = 3600.0
#: Floor of the default per-bake memory limit (``--max-memory``), bytes of address space.
MIN_DEFAULT_MEMORY = 4 << 30


def default_max_memory(jobs: int) -> int:
    """The default address-space limit of one bake process: the machine's memory divided by the bakes
    running at once, at least :data:`MIN_DEFAULT_MEMORY` (4 GiB), so that one exploding asset fails
    alone instead of taking the machine (and the other bakes) down."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return MIN_DEFAULT_MEMORY
    return max(MIN_DEFAULT_MEMORY, total // max(1, jobs))


def _apply_memory_limit(max_memory: int | None) -> None:
    """Cap this process's address space (``RLIMIT_AS``): past it allocations fail (a MemoryError in
    numpy) instead of the machine swapping or the OOM killer choosing a victim."""
    if not max_memory:
        return
    import resource  # noqa: PLC0415 (POSIX)

    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    cap = max_memory if hard == resource.RLIM_INFINITY else min(max_memory, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))


def _gib(n: int) -> str:
    """``4 GiB``, ``1.5 GiB``, ``300 MiB``."""
    return f"{n / (1 << 30):.3g} GiB" if n >= 1 << 30 else f"{n / (1 << 20):.0f} MiB"


def bake_job(src: str, partial: Path, settings: Any, bake_fn: str = DEFAULT_BAKE_FN, plan: Any = None, *,
             limits: Limits | None = None, max_memory: int | None = None) -> dict:
    """Bake ``src`` into the file ``partial``; never raises for a bad asset.  ``plan``: a scene-aware
    bake's :class:`~instlod.runtime.plan.PlanRequest` (passed to the bake as ``plan=``), or None.

    Returns {"status": "ok"|"failed", "seconds", "error", "traceback", "instlod", "toolchain",
    "warnings", "stage_seconds", "remember"}: ``warnings`` and ``stage_seconds`` from the bake's
    summary; ``remember`` is True for a failure the bake itself reported (bad input or a bug: it
    recurs with the same content), False for running out of memory or disk.
    """
    t0 = time.perf_counter()
    res: dict[str, Any] = {"status": "ok", "error": None, "traceback": None, "instlod": INSTLOD_VERSION,
                           "toolchain": cache.toolchain(), "warnings": [], "stage_seconds": {},
                           "remember": False}
    try:
        fn = _resolve(bake_fn)
        kw = {"limits": limits} if _takes_limits(fn) else {}
        if plan is not None:
            kw["plan"] = plan
        summary = fn(Path(src), Path(partial), settings, **kw)
        if isinstance(summary, dict):
            res["warnings"] = [one_line(w) for w in summary.get("warnings") or []]
            res["stage_seconds"] = {k: float(v) for k, v in (summary.get("seconds") or {}).items()}
    except InstlodError as err:
        # An output that cannot be written (disk full) may not recur: tried again next time.
        res.update(status="failed", error=one_line(err), remember=not isinstance(err, OSError))
    except MemoryError:
        cap = f" (more than the {_gib(max_memory)} a bake may use: --max-memory raises it)" if max_memory else ""
        res.update(status="failed", error=f"{src}: out of memory while baking{cap}")
    except OSError as err:
        if err.errno in (errno.ENOSPC, errno.EDQUOT):  # a temporary file of a stage: not the asset's fault
            res.update(status="failed", error=one_line(f"{src}: the disk is full ({err.strerror}: "
                                                        f"{getattr(err, 'filename', None) or 'while baking'})"))
        else:
            res.update(status="failed", error=one_line(f"{src}: internal error ({type(err).__name__}: {err})"),
                       traceback=traceback.format_exc(), remember=True)
    except Exception as err:  # a bug in a stage, not bad input: keep the traceback for the report
        res.update(status="failed", error=one_line(f"{src}: internal error ({type(err).__name__}: {err})"),
                   traceback=traceback.format_exc(), remember=True)
    res["seconds"] = time.perf_counter() - t0
    return res


def _child_entry(conn, job: dict) -> None:
    """Target of a local per-asset process: cap its memory, bake, send the result, exit."""
    try:
        _apply_memory_limit(job.get("max_memory"))
        conn.send(bake_job(job["src"], Path(job["partial"]), job["settings"], job["bake_fn"], job.get("plan"),
                           limits=job.get("limits"), max_memory=job.get("max_memory")))
    finally:
        conn.close()


def _child_main(argv: list[str]) -> int:
    """``python -m instlod.bake.runners --child JOB RESULT``: the per-asset process of a Dask task."""
    job_file, result_file = argv
    with open(job_file, "rb") as f:
        job = pickle.load(f)  # written by our own task, in a private temporary folder
    _apply_memory_limit(job.get("max_memory"))
    res = bake_job(job["src"], Path(job["partial"]), job["settings"], job["bake_fn"], job.get("plan"),
                   limits=job.get("limits"), max_memory=job.get("max_memory"))
    cache.write_atomic(Path(result_file), pickle.dumps(res))
    return 0


def _died(src: str, code: int | None, max_memory: int | None = None) -> str:
    if code is not None and code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = "unknown signal"
        hint = ""
        if max_memory and -code == signal.SIGABRT:  # a C++ library aborts when an allocation fails
            hint = f"; it may have run out of the {_gib(max_memory)} a bake may use (--max-memory raises it)"
        return f"{src}: the bake process crashed (killed by signal {-code}, {name}){hint}"
    return f"{src}: the bake process exited with code {code} without a result"


# ----------------------------------------------------------------------------------------------
# Runners: yield (task, result) as bakes finish
# ----------------------------------------------------------------------------------------------

@dataclass
class Task:
    index: int
    asset: Any  # instlod.bake.batch.Asset
    key: cache.CacheKey
    reason: str
    partial: Path
    started: float = 0.0
    proc: Any = None
    conn: Any = None
    plan: Any = None  # a scene-aware bake's PlanRequest


def _mp_context():
    import multiprocessing as mp  # noqa: PLC0415

    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        return ctx
    return mp.get_context("spawn")


def run_local(tasks: list[Task], settings: Any, *, jobs: int, bake_fn: str,
               timeout_s: float | None, limits: Limits | None = None,
               max_memory: int | None = None) -> Iterator[tuple[Task, dict]]:
    """At most ``jobs`` per-asset processes at a time, each with an address space of at most
    ``max_memory`` bytes; a dead or timed-out child fails its asset."""
    from multiprocessing.connection import wait  # noqa: PLC0415

    ctx = _mp_context()
    queue = list(reversed(tasks))
    running: list[Task] = []
    try:
        while queue or running:
            while queue and len(running) < jobs:
                t = queue.pop()
                recv, send = ctx.Pipe(duplex=False)
                job = {"src": os.path.realpath(t.asset.src), "partial": str(t.partial), "settings": settings,
                       "bake_fn": bake_fn, "limits": limits, "max_memory": max_memory, "plan": t.plan}
                t.proc = ctx.Process(target=_child_entry, args=(send, job), daemon=True,
                                     name=f"instlod-bake-{t.index}")
                t.started = time.perf_counter()
                t.proc.start()
                send.close()
                t.conn = recv
                running.append(t)
            wait_s = None
            if timeout_s:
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
                        res = {"status": "failed", "error": _died(t.asset.display, t.proc.exitcode, max_memory),
                               "seconds": now - t.started}
                    else:
                        t.proc.join(30)
                elif timeout_s and now - t.started > timeout_s:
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
            proc = subprocess.run([sys.executable, "-m", "instlod.bake.runners", "--child",
                                   str(tmp / "job.pickle"), str(tmp / "result.pickle")],
                                  stdin=subprocess.DEVNULL, capture_output=True, timeout=job.get("timeout_s"))
        except subprocess.TimeoutExpired:
            return {"status": "failed", "seconds": time.perf_counter() - t0,
                    "error": f"{job['display']}: the bake took longer than {job['timeout_s']:g} s and was stopped"}
        try:
            res = pickle.loads((tmp / "result.pickle").read_bytes())
        except FileNotFoundError:
            err = _died(job["display"], proc.returncode, job.get("max_memory"))
            tail = one_line(proc.stderr.decode("utf-8", "replace")[-300:])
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


def run_dask(tasks: list[Task], settings: Any, *, scheduler: str, bake_fn: str,
              timeout_s: float | None, limits: Limits | None = None,
              max_memory: int | None = None) -> Iterator[tuple[Task, dict]]:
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
            job = {"src": os.path.realpath(t.asset.src), "display": t.asset.display, "settings": settings,
                   "bake_fn": bake_fn, "timeout_s": timeout_s or None, "limits": limits, "max_memory": max_memory,
                   "plan": t.plan}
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
                       "error": one_line(f"{t.asset.display}: the Dask task failed ({type(err).__name__}: {err})")}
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




if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        sys.exit(_child_main(sys.argv[2:]))
    sys.exit("usage: python -m instlod.bake.runners --child JOB RESULT (internal: the per-asset bake of a Dask task)")
