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

Where bakes run is :mod:`instlod.bake.runners`; installing and cleaning is :mod:`instlod.bake.install`.
Nothing here imports Dask unless a scheduler address is given.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from instlod import __version__ as INSTLOD_VERSION
from instlod.bake import cache
from instlod.bake.install import STALE_TEMP_SECONDS, WorkDir, clean_stale, install_pack
from instlod.bake.runners import (DEFAULT_BAKE_FN, DEFAULT_TIMEOUT_S, Task, default_max_memory, one_line,
                                  run_dask, run_local)
from instlod.bake.sources import SUPPORTED, source_problem
from instlod.runtime import limits as _limits
from instlod.runtime.errors import InputError, InstlodError, OutputError, UsageError, os_reason
from instlod.runtime.limits import Limits
from instlod.runtime.pack import check_writable

#: Exit code of a batch in which some assets failed (see instlod.runtime.errors).
EXIT_BATCH_FAILED = 6

Echo = Callable[[str], None]


# ----------------------------------------------------------------------------------------------
# Discovery
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Asset:
    """One source of the batch.  ``display``: the path as the user would write it; ``rel_out``: the
    pack's path relative to the output folder (POSIX separators).  ``problem``: set (one line naming
    the file) for a file named directly that cannot be a source at all (missing, unsupported): it fails
    alone, with ``rel_out`` None."""

    src: Path
    display: str
    rel_out: str | None
    problem: str | None = None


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
    folder share a stem (``a.glb``, ``a.obj``) each keeps its extension (``a.glb.lodpack``).  A file
    named directly that is missing or of another type is an asset with a ``problem`` (it fails alone,
    with the words a single bake of it would print).

    Raises :class:`InputError` when the inputs hold no source at all, :class:`UsageError` for two
    inputs that would write the same pack.
    """
    out_res = Path(out_dir).resolve()
    pairs: list[tuple[Path, str, str]] = []  # (src, display, rel path of the source)
    rejected: list[Asset] = []
    seen: set[Path] = set()
    for inp in inputs:
        inp = Path(inp)
        if inp.is_dir():
            files = [(p, p.relative_to(inp).as_posix()) for p in _walk(inp, out_res)]
        else:
            problem = source_problem(inp)
            if problem:
                rejected.append(Asset(inp, str(inp), None, f"{inp}: {problem}"))
                continue
            files = [(inp, inp.name)]
        for p, rel in files:
            key = Path(os.path.realpath(p))  # (a symbolic link loop: realpath stops, resolve() raises)
            if key not in seen:
                seen.add(key)
                pairs.append((p, str(p), rel))
    if not pairs and not rejected:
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
            raise UsageError(f"{display} and {other} would both be baked to {Path(out_dir) / rel_out}; "
                             f"bake them into different folders")
        owners[rel_out.casefold()] = display
        assets.append(Asset(src, display, rel_out))
    return assets + rejected


# ----------------------------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------------------------

@dataclass
class AssetRecord:
    """The outcome for one asset.  ``status``: "ok" (baked now), "cached" (pack already current) or
    "failed" (``error`` says why, one line naming the file).  ``seconds``: wall time of the bake
    (of the cache check for a cached asset); ``stage_seconds``: the bake's own stage times.
    ``levels``: read back from the pack.  ``warnings``: the bake's, one line each naming the file (a
    cached asset keeps those of the bake that made its pack).  ``cache_hit``: the outcome comes from
    the cache (a current pack, or a failure with the same content)."""

    source: str
    output: str | None
    status: str
    seconds: float = 0.0
    levels: list[dict] | None = None
    error: str | None = None
    cache_hit: bool = False
    reason: str = ""  # why it was baked: "not baked before", "a.bin changed", "forced", ...
    cache_key: str | None = None
    traceback: str | None = None  # internal errors only
    warnings: list[str] = field(default_factory=list)
    stage_seconds: dict = field(default_factory=dict)
    partial: dict | None = None  # a scene-aware bake: the pack's ``partial`` entry (read back)

    def to_json(self) -> dict:
        d = asdict(self)
        del d["stage_seconds"]
        d["seconds"] = {**{k: round(v, 4) for k, v in self.stage_seconds.items() if k != "total"},
                        "total": round(self.seconds, 4)}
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
    removed_output: bool = False  # every asset failed: the output folder this batch created is gone
    skipped: list[str] = field(default_factory=list)  # --for-scene: sources the scene names no pack for
    scene: str | None = None                          # --for-scene: the scene file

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
                        "failed": self.count("failed"), "seconds": {"total": round(self.seconds, 3)},
                        "jobs": self.jobs, "scheduler": self.scheduler,
                        "removed_stale_files": self.removed_stale,
                        "warnings": sum(len(r.warnings) for r in self.records),
                        "skipped": len(self.skipped)},
            "scene": self.scene, "skipped": list(self.skipped),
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
        for r in self.records:
            lines.extend(f"warning: {w}" for w in r.warnings)
        if self.skipped:
            lines.append(f"skipped (no pack of {self.scene} is made from them): {', '.join(self.skipped)}")
        where = f"on {self.scheduler}" if self.scheduler else f"with -j {self.jobs}"
        lines.append(f"{len(self.records)} assets in {self.seconds:.2f} s {where}: {self.count('ok')} baked, "
                     f"{self.count('cached')} cached, {self.count('failed')} failed")
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Progress
# ----------------------------------------------------------------------------------------------

class _Progress:
    """A click progress bar on a terminal, else one line per asset through ``echo``."""

    def __init__(self, total: int, enabled: bool, echo: Echo, verbose: bool = False):
        self.total, self.done, self.echo, self.verbose = total, 0, echo, verbose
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
            if self.verbose and rec.reason:
                line += f"  ({rec.reason})"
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
              echo: Echo | None = None, timeout_s: float | None = DEFAULT_TIMEOUT_S,
              max_memory: int | None = None, limits: Limits | None = None,
              stale_temp_seconds: float = STALE_TEMP_SECONDS, bake_fn: str = DEFAULT_BAKE_FN,
              verbose: bool = False, scene=None, scene_outputs: bool = False) -> BatchResult:
    """Bake every source of ``inputs`` into ``out_dir``, skipping those whose pack is current and
    those that failed before with the same content.

    Parameters
    ----------
    inputs : files and folders (see :func:`discover`).
    out_dir : output folder, created if needed; packs mirror the inputs' relative paths.  When every
        asset fails, a folder this call created is removed again.
    settings : a :class:`~instlod.bake.pipeline.BakeSettings` (its ``to_json()`` enters the cache key).
    jobs : bakes at once on this machine [default: the usable cores]; ignored with ``scheduler``.
    force : bake even when the cache says the pack is current (or that the asset failed as it is).
    scheduler : a Dask scheduler address (``tcp://HOST:PORT``) to bake on a cluster instead.
    progress : show a progress bar (terminal) or a line per finished asset (``echo``).
    echo : where progress lines go [default: stderr].
    timeout_s : stop a bake that takes longer than this many seconds (it fails alone) [default
        :data:`~instlod.bake.runners.DEFAULT_TIMEOUT_S`, 3600]; None or 0: no limit.
    max_memory : address space of each bake process, bytes (``RLIMIT_AS``; past it the bake fails alone)
        [default :func:`~instlod.bake.runners.default_max_memory`: the machine's memory over the
        bakes at once, at least 4 GiB]; 0: no limit.
    limits : what a source may declare (:class:`~instlod.runtime.limits.Limits`; default
        :data:`~instlod.runtime.limits.DEFAULT`), for the cache keys computed here and each bake.
    stale_temp_seconds : age after which a leftover ``*.lodpack.tmp-*`` in ``out_dir`` is removed.
    bake_fn : "module:function" run per asset (for tests); default the single-asset bake.
    verbose : progress lines also say why each asset was baked.
    scene : a :class:`~instlod.runtime.scenefile.SceneSpec` (read without opening its packs): bake
        scene-aware (``--for-scene``).  Each asset is baked for the scene's pack it makes
        (:func:`instlod.runtime.plan.match_pack`: the pack whose path is its output, else the one named
        after it); assets that make no pack of the scene are skipped (``BatchResult.skipped``).  The
        plan's inputs enter each asset's cache key.
    scene_outputs : with ``scene``: each asset is written to the path the scene expects for its pack
        (matched by name; ``out_dir`` must be a folder holding them all), and a pack of the scene that
        no input makes is a failed record.

    Returns a :class:`BatchResult` (``exit_code`` 6 if any asset failed).  Raises :class:`UsageError`
    for unusable arguments (two inputs mapping to one pack, ``jobs`` < 1, an output that is a file),
    :class:`InputError` when the inputs hold no source, :class:`OutputError` when ``out_dir`` cannot
    be created, or cannot be written while some asset needs baking (a read-only folder whose every
    asset is cached is fine).  A failing asset never raises: it is a record with status "failed".

    The cache keys are computed here, in this process, for every asset: files are only ``stat``-ed
    and read when they are regular files, no further than their size and ``limits.source_bytes``
    (:mod:`instlod.bake.sources`): a FIFO, a device or a symbolic link loop fails its asset alone.

    Bakes run in processes started by ``multiprocessing`` (forkserver or spawn), which import the
    calling script's main module: a script that calls this must guard its top level with
    ``if __name__ == "__main__":``.
    """
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    echo = echo or _default_echo
    limits = limits or _limits.DEFAULT
    if jobs is not None and jobs < 1:
        raise UsageError(f"-j/--jobs must be at least 1, not {jobs}")
    if timeout_s is not None and not timeout_s >= 0:
        raise UsageError(f"--timeout must be a number of seconds >= 0, not {timeout_s}")
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"{out_dir}: the output of a batch must be a folder")
    assets = discover(list(inputs), out_dir)
    plans: dict[int, Any] = {}
    skipped: list[str] = []
    missing: list[AssetRecord] = []
    if scene is not None:
        assets, plans, skipped, missing = _for_scene(assets, out_dir, scene, scene_outputs)
    n_jobs = max(1, min(jobs or _default_jobs(), len(assets)))
    if max_memory is None:
        max_memory = default_max_memory(n_jobs)
    created = not out_dir.exists()
    if created:
        check_writable(out_dir, "folder")
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise OutputError(f"{out_dir}: cannot create the output folder ({os_reason(err)})") from err
    removed = clean_stale(out_dir, older_than_s=stale_temp_seconds)

    records: list[AssetRecord | None] = [None] * len(assets)
    prog = _Progress(len(assets), progress, echo, verbose)
    work = None
    try:
        tasks = []
        for i, a in enumerate(assets):
            t0 = time.perf_counter()
            rec = AssetRecord(source=a.display, output=None if a.rel_out is None else str(out_dir / a.rel_out),
                              status="failed", error=a.problem)
            if a.problem is not None:
                records[i] = rec
                prog.update(rec)
                continue
            plan = plans.get(i)
            try:
                key = cache.compute_key(a.src, settings, limits=limits,
                                        plan=None if plan is None else plan.key_fields())
            except Exception as err:  # a bad reference (InputError) or a loader bug: this asset only
                rec.error = one_line(err if isinstance(err, InstlodError) else
                                      f"{a.display}: internal error reading its references "
                                      f"({type(err).__name__}: {err})")
                rec.seconds = time.perf_counter() - t0
                records[i] = rec
                prog.update(rec)
                continue
            rec.cache_key = key.key
            hit, reason, cached = cache.check_hit(out_dir, a.rel_out, key, limits)
            if hit and not force:
                rec.status, rec.cache_hit, rec.levels = "cached", True, cached.get("levels")
                rec.partial = cached.get("partial")
                rec.warnings = list(cached.get("warnings") or [])
                rec.error = None
                rec.seconds = time.perf_counter() - t0
                records[i] = rec
                prog.update(rec)
                continue
            failure = None if (hit or force) else cache.check_failure(out_dir, a.rel_out, key, limits)
            if failure is not None:
                rec.cache_hit, rec.error = True, failure.get("error")
                rec.warnings = list(failure.get("warnings") or [])
                rec.reason = "failed before with the same content (--force retries it)"
                rec.seconds = time.perf_counter() - t0
                records[i] = rec
                prog.update(rec)
                continue
            tasks.append(Task(i, a, key, "forced" if hit else reason, Path(f"{i}.partial"), plan=plan))

        if tasks:
            # Something to bake: now the folder must take files (a read-only one whose assets are all
            # cached was fine so far).  Checked before any bake starts.
            check_writable(out_dir, "folder")
            try:
                work = WorkDir(out_dir)
            except OSError as err:
                raise OutputError(f"{out_dir}: cannot write into the output folder ({os_reason(err)})") from err
            for t in tasks:
                t.partial = work.path / t.partial.name
            # Longest first (input size as the proxy): the batch ends sooner than in name order.
            tasks.sort(key=lambda t: (-t.key.nbytes, t.index))
            runner = (run_dask(tasks, settings, scheduler=scheduler, bake_fn=bake_fn, timeout_s=timeout_s,
                               limits=limits, max_memory=max_memory or None)
                      if scheduler else
                      run_local(tasks, settings, jobs=n_jobs, bake_fn=bake_fn, timeout_s=timeout_s,
                                limits=limits, max_memory=max_memory or None))
            for t, res in runner:
                records[t.index] = rec = _finish(t, res, out_dir, limits)
                prog.update(rec)
    finally:
        prog.close()
        if work is not None:
            work.close()
    done = [r for r in records if r is not None] + missing
    removed_output = False
    if created and not any(r.status in ("ok", "cached") for r in done):
        removed_output = _remove_created_output(out_dir)
    return BatchResult(done, time.perf_counter() - t_start, jobs=n_jobs, scheduler=scheduler,
                       removed_stale=removed, removed_output=removed_output, skipped=skipped,
                       scene=None if scene is None else str(scene.path))


def _for_scene(assets: list[Asset], out_dir: Path, scene, scene_outputs: bool):
    """(assets to bake, {asset index: PlanRequest}, skipped sources, failed records of packs no input
    makes) for a scene-aware batch (see :func:`run_batch`)."""
    from instlod.runtime.plan import match_pack, plan_requests, scene_reference  # noqa: PLC0415

    reqs = plan_requests(scene)
    out_res = Path(out_dir).resolve()
    kept, plans, skipped, made = [], {}, [], {}
    for a in assets:
        if a.problem is not None:
            kept.append(a)
            continue
        name = match_pack(scene, a.src, None if scene_outputs else out_dir / a.rel_out)
        if name is None:
            skipped.append(a.display)
            continue
        if scene_outputs:
            target = Path(os.path.normpath(scene.pack_paths[name]))
            try:
                rel = target.resolve().relative_to(out_res).as_posix()
            except ValueError:  # pragma: no cover (out_dir is the packs' common folder)
                raise UsageError(f"{target} is not inside {out_dir}") from None
            a = Asset(a.src, a.display, rel)
        if name in made:
            raise UsageError(f"{made[name]} and {a.display} would both be baked for pack {name!r} of {scene.path}; "
                             f"name one of them")
        made[name] = a.display
        req = reqs[name]
        req.scene = scene_reference(scene.path, out_dir / a.rel_out)
        plans[len(kept)] = req
        kept.append(a)
    missing = []
    if scene_outputs:
        for name, p in scene.pack_paths.items():
            if name not in made:
                missing.append(AssetRecord(
                    source=name, output=os.path.normpath(p), status="failed",
                    error=f"{scene.path}: packs.{name}: no input is a source named {Path(p).stem} "
                          f"({', '.join(SUPPORTED)})"))
    return kept, plans, skipped, missing


def scene_output_folder(scene) -> Path:
    """The folder a ``--for-scene`` batch without ``-o`` writes into: the deepest folder holding every
    pack of the scene (paths normalised)."""
    common = Path(os.path.commonpath([os.path.abspath(Path(p).parent) for p in scene.pack_paths.values()]))
    try:
        return common.relative_to(Path.cwd())
    except ValueError:
        return common


def _remove_created_output(out_dir: Path) -> bool:
    """Remove the output folder this batch created when no pack went into it (every asset failed): it
    holds nothing but the cache folder then.  Returns True if it is gone."""
    import shutil  # noqa: PLC0415

    try:
        if any(p.name != cache.CACHE_DIR for p in out_dir.iterdir()):
            return False  # someone else wrote into it meanwhile: leave it
        shutil.rmtree(out_dir)
    except OSError:
        return False
    return True


def _local(text: str | None, a: Asset, partial: Path | None = None, final: Path | None = None) -> str | None:
    """The child was given the absolute path and a file in the work folder; name the source as the
    user did, and the pack as the output it becomes."""
    if text is None:
        return None
    text = text.replace(os.path.realpath(a.src), a.display)
    return text if partial is None else text.replace(str(partial), str(final))


def _finish(t: Task, res: dict, out_dir: Path, limits: Limits) -> AssetRecord:
    a = t.asset
    warnings = [_local(w, a) for w in res.get("warnings") or []]
    rec = AssetRecord(source=a.display, output=str(out_dir / a.rel_out), status="failed",
                      seconds=float(res.get("seconds") or 0.0), cache_key=t.key.key, reason=t.reason,
                      error=_local(res.get("error"), a, t.partial, out_dir / a.rel_out),
                      traceback=res.get("traceback"), warnings=warnings,
                      stage_seconds=dict(res.get("stage_seconds") or {}))
    if res["status"] != "ok":
        if res.get("remember"):  # the bake itself refused the content: no need to try it again unchanged
            try:
                cache.write_failure(out_dir, a.rel_out, t.key, source=a.display, error=rec.error,
                                    warnings=warnings, limits=limits)
            except OSError:  # the disk filled up meanwhile: the failure is still reported, just not kept
                pass
        return rec
    try:
        identity, levels = install_pack(t.partial, out_dir / a.rel_out, limits=limits)
        cache.write_record(out_dir, a.rel_out, t.key, identity, source=a.display, levels=levels,
                           warnings=warnings)
    except InstlodError as err:
        rec.error = one_line(f"{a.display}: the bake wrote a pack the reader refuses ({err})")
        return rec
    except OSError as err:  # disk full, permissions: this asset fails, the batch goes on
        rec.error = one_line(f"{out_dir / a.rel_out}: cannot install the pack ({os_reason(err)})")
        return rec
    rec.status, rec.levels, rec.error = "ok", levels, None
    if t.plan is not None:
        from instlod.runtime.pack import load_pack  # noqa: PLC0415

        try:
            rec.partial = load_pack(out_dir / a.rel_out).partial
        except InstlodError:  # replaced meanwhile: the record stays right, the report says nothing
            rec.partial = None
    return rec
