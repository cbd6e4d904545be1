"""Turn measurements into the trade table: rows, JSON, markdown (``instlod bench``, ``docs/tradeoff.md``).

:func:`run_bench` is the whole measurement of ``instlod bench``: the reference and its noise floor, every
setting, the peers; each in a fresh process (:func:`run_isolated`) unless told otherwise.  The command
only turns flags into its arguments and prints or writes what it returns.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Callable

import numpy as np

from instlod.harness import tradeoff as tr


def run_isolated(isolate: bool, fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` in a fresh spawned process (``isolate``) or here."""
    if not isolate:
        return fn(*args, isolated=False, **kwargs)
    import multiprocessing as mp  # noqa: PLC0415

    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(fn, args, dict(kwargs, isolated=True))



def run_bench(scene_file, *, budgets, imposters, hysteresis=None, width: int = 320, height: int = 180,
              samples: int = 16, frames: int = 8, accuracy_frames: int = 3, step: float | None = None,
              yaw_deg: float = 0.5, threads: int | None = None, arrangement: str | None = None,
              peers: bool = False, isolate: bool = True, say: Callable[[str], None] = lambda s: None,
              detail: Callable[[str], None] = lambda s: None,
              progress_step: Callable[[str, int, int], None] = lambda label, done, total: None
              ) -> tuple[list, dict]:
    """Measure the reference (LOD0 everywhere, ``error_px`` 0), its noise floor, every ``budgets`` x
    ``imposters`` x ``hysteresis`` setting and (``peers``) the trimesh and Mitsuba peers on
    ``scene_file`` along the default camera path; ``say`` gets one progress line per measurement,
    ``detail`` the rest of each row's figures, ``progress_step(label, done, total)`` is called before
    each measurement (for a progress bar).

    Returns (rows, meta): the table's rows (dicts, see ``docs/tradeoff.md``) and the run's settings.
    Raises ValueError for a hysteresis outside [0, 1); the scene file's own errors propagate.
    """
    from instlod.runtime.embree import default_threads  # noqa: PLC0415
    from instlod.runtime.scenefile import load_scene_file  # noqa: PLC0415

    t_start = time.perf_counter()
    sf = load_scene_file(scene_file, arrangement=arrangement, threads=threads)
    threads = threads or default_threads()
    hyst = list(hysteresis or [sf.lod.hysteresis])
    if any(not 0 <= h < 1 for h in hyst):
        raise ValueError(f"hysteresis values must be in [0, 1), not {hyst}")
    camera = dataclasses.replace(sf.camera, width=width, height=height)
    step = tr.default_step(sf.scene) if step is None else step
    path = tr.camera_path(camera, frames=frames, step=step, yaw_step_deg=yaw_deg, up=sf.scene.up,
                          ground=tr.ground_of(sf.scene))
    n_acc = min(accuracy_frames, frames)
    acc_idx = sorted(set(int(round(x)) for x in np.linspace(0, frames - 1, n_acc)))
    settings = [tr.Setting(b, i, h) for b in budgets if b > 0 for i in imposters for h in hyst]
    ref_setting = tr.Setting(0.0, 0.0, hyst[0])
    common = dict(samples=samples, accuracy_frames=acc_idx, threads=threads, arrangement=arrangement)
    say(f"instlod bench {scene_file}: {1 + len(settings)} settings, {width}x{height}, {frames} frames "
        f"(step {step:.4g}, yaw {yaw_deg:g} deg a frame), accuracy on frames {acc_idx} at {samples} spp, "
        f"{threads} threads")

    total = 1 + len(settings) + (2 if peers else 0)
    progress_step("reference (LOD0)", 0, total)
    ref = run_isolated(isolate, tr.measure_setting, scene_file, ref_setting, path, seeds=(0, 1), **common)
    hit_px = ref.pop("hit_samples_own")
    ref_acc = ref["accuracy"][0]
    floor_acc = ref["accuracy"][1]
    say(f"  reference (LOD0): first frame {ref['first_frame_s']:.3f} s, trace {ref['trace_s'] * 1e3:.1f} ms")
    rows = []
    ref_row = row(ref, None, ref)
    ref_row.update({"coverage_error": 0.0, "coverage_bias": 0.0, "psnr_db": None, "depth_error": 0.0,
                    "depth_error_p95": 0.0})
    floor_row = row(ref, tr.accuracy_metrics(floor_acc, ref_acc), ref)
    floor_row.update({"floor": True, "reference": False})
    rows += [ref_row, floor_row]
    for k, s in enumerate(settings, start=1):
        progress_step(f"{s.error_px:g} px, imposter {s.imposter_px:g} px, hysteresis {s.hysteresis:g}", k, total)
        m = run_isolated(isolate, tr.measure_setting, scene_file, s, path, seeds=(1, 0), hit_samples=hit_px,
                         hit_seed=0, **common)
        m.pop("hit_samples_own", None)
        r = row(m, tr.with_paired_bias(tr.accuracy_metrics(m["accuracy"][1], ref_acc), m["accuracy"][0], ref_acc), ref)
        rows.append(r)
        say(f"  {s.error_px:g} px, imposter {s.imposter_px:g} px, hysteresis {s.hysteresis:g}: "
            f"{r['triangles']:,} triangles, frame {r['frame_s'] * 1e3:.1f} ms, "
            f"coverage_error {r['coverage_error']:.4f}")
        detail(f"    scene {r['scene_bytes'] / 1e6:.1f} MB, first frame {r['first_frame_s']:.3f} s, "
               f"trace {r['trace_s'] * 1e3:.1f} ms, coverage_bias {fmt(r.get('coverage_bias'), '{:+.2%}')}, "
               f"psnr {fmt(r.get('psnr_db'), '{:.1f}')} dB, depth_error {fmt(r.get('depth_error'), '{:.4f}')}")
    peer_notes = []
    if peers:
        from instlod.harness import peers as pr  # noqa: PLC0415

        avail = pr.available()
        for name, fn in (("trimesh", pr.measure_trimesh), ("mitsuba", pr.measure_mitsuba)):
            if avail[name] is not None:
                peer_notes.append(f"{name}: skipped: {avail[name]}")
                say(f"  {peer_notes[-1]}")
                continue
            progress_step(f"peer {name}", total - 2 + (name == "mitsuba"), total)
            say(f"  peer {name}...")
            try:
                m = run_isolated(isolate, fn, scene_file, path, samples=samples, accuracy_frames=acc_idx,
                                 seed=1, hit_samples=hit_px, hit_seed=0, threads=threads)
            except Exception as err:  # noqa: BLE001 (a peer failing must not lose the run)
                peer_notes.append(f"{name}: failed: {type(err).__name__}: {err}")
                say(f"  {peer_notes[-1]}")
                continue
            r = row(m, tr.accuracy_metrics(m["accuracy"], ref_acc), ref)
            rows.append(r)
            say(f"  peer {name}: first frame {r['first_frame_s']:.2f} s, trace {r['trace_s'] * 1e3:.1f} ms, "
                f"coverage_error {r['coverage_error']:.4f}")
    meta = {"scene": str(scene_file), "groups": [{"name": g.name, "pack": str(g.pack.path), "instances": g.n}
                                                 for g in sf.scene.groups],
            "warnings": bias_warnings(rows, [g.name for g in sf.scene.groups]),
            "width": width, "height": height, "samples": samples, "frames": frames,
            "accuracy_frames": acc_idx, "step": step, "yaw_deg": yaw_deg, "threads": threads,
            "arrangement": ref["arrangement"], "packet_rays": _packet_rays(ref["arrangement"]),
            "isolated": isolate, "budgets": list(budgets),
            "imposter_px": list(imposters), "hysteresis": hyst, "peer_notes": peer_notes,
            "seconds": time.perf_counter() - t_start}
    return rows, meta


#: |coverage_bias| above which the trade table warns (for the frame and for each group).
BIAS_WARN = 0.03


def bias_warnings(rows: list, names: list) -> list[str]:
    """One line per (setting, frame or group) whose |coverage_bias| exceeds :data:`BIAS_WARN`."""
    out = []
    for r in rows:
        if r.get("reference") or r.get("floor") or r.get("peer"):
            continue
        label = f"{r['error_px']:g} px / {r['imposter_px']:g} px, hysteresis {r['hysteresis']:g}"
        b = r.get("coverage_bias")
        if b is not None and abs(b) > BIAS_WARN:
            out.append(f"{label}: the frame's coverage bias {b:+.1%} exceeds {BIAS_WARN:.0%}")
        for name, g in zip(names, r.get("groups") or []):
            b = g.get("coverage_bias")
            if b is not None and abs(b) > BIAS_WARN:
                out.append(f"{label}: group {name}: coverage bias {b:+.1%} exceeds {BIAS_WARN:.0%}")
    return out


def write_outputs(rows: list, meta: dict, out_dir) -> tuple[list, list]:
    """Write ``tradeoff.md``, ``tradeoff.json``, ``run.json`` and the plot ``tradeoff.png`` into
    ``out_dir`` (created).  Returns (paths written, notes): without matplotlib the plot is skipped
    with a note, everything else is still written."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in (("tradeoff.md", markdown(rows, meta)),
                       ("tradeoff.json", json.dumps(jsonable(rows), indent=1) + "\n"),
                       ("run.json", json.dumps(jsonable(meta), indent=1) + "\n")):
        (d / name).write_text(text, encoding="utf-8")
        written.append(d / name)
    from instlod.harness.plot import plot  # noqa: PLC0415

    try:
        plot(rows, d / "tradeoff.png", title=f"{Path(meta['scene']).name}: {meta['width']}x{meta['height']}, "
                                              f"{meta['samples']} spp, {meta['frames']} frames")
    except ImportError as err:
        return written, [f"no plot: {(err.name or 'matplotlib').split('.')[0]} is not installed (pip install matplotlib)"]
    written.append(d / "tradeoff.png")
    return written, []


def row(m: dict, metrics: dict | None, ref: dict) -> dict:
    """A table row from a measurement (dropping the arrays) and its metrics against the reference."""
    row = {k: v for k, v in m.items() if k not in ("accuracy", "hit_samples_own")}
    row.setdefault("peer", None)
    if metrics is not None:
        row.update(metrics)
    return row


def jsonable(x):
    import numpy as np  # noqa: PLC0415

    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


# ----------------------------------------------------------------------------------------------
# Markdown
# ----------------------------------------------------------------------------------------------

def fmt(x, fmt="{:.3f}", none="-"):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return none
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return fmt.format(x)


def _packet_rays(arrangement: str) -> int | None:
    """Rays a packet of the compiled tracer (the CPU's widest native width: speed differs by it between
    machines), or None for the embreex arrangements."""
    if arrangement != "native":
        return None
    from instlod.runtime import native  # noqa: PLC0415

    return native.packet_width()


def markdown(rows: list, meta: dict) -> str:
    """The trade table (and the peers', and the targets) as markdown."""
    packets = "" if meta.get("packet_rays") is None else f" ({meta['packet_rays']}-ray packets)"
    lines = [f"Scene `{meta['scene']}`: {meta['width']}x{meta['height']} px, path of {meta['frames']} frames "
             f"(step {meta['step']:.4g} world units and {meta['yaw_deg']:g} deg a frame), accuracy on frames "
             f"{meta['accuracy_frames']} at {meta['samples']} spp; {meta['threads']} threads, arrangement "
             f"{meta['arrangement']}{packets}"
             f"{'' if meta['isolated'] else ', not isolated (memory not measured)'}.", ""]
    head = ("| error_px | imposter_px | hyst | levels (LOD0.., imposter) | triangles | embree tris | scene MB | peak RSS MB | "
            "first frame s | frame ms | update ms | trace ms | Mrays/s | hit-ray trace ms | coverage_error | "
            "coverage_bias | PSNR dB | depth error |")
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        if r.get("peer"):
            continue
        label = "floor" if r.get("floor") else ("0 (ref)" if r.get("reference") else fmt(r["error_px"], "{:g}"))
        if r.get("floor"):
            lines.append(f"| floor | - | - | reference, other seeds |{' |' * 10} {fmt(r['coverage_error'], '{:.4f}')} | "
                         f"{fmt(r['coverage_bias'], '{:+.4f}')} | {fmt(r['psnr_db'], '{:.1f}')} | "
                         f"{fmt(r['depth_error'], '{:.2e}')} |")
            continue
        lines.append(
            f"| {label} | {fmt(r['imposter_px'], '{:g}')} | {fmt(r['hysteresis'], '{:g}')} | "
            f"{r['instances_per_level']} | {r['triangles']:,} | {r['embree_triangles']:,} | "
            f"{fmt(r['scene_bytes'] / 1e6, '{:.1f}')} | "
            f"{fmt(None if r['memory_bytes'] is None else r['memory_bytes'] / 1e6, '{:.0f}')} | "
            f"{fmt(r['first_frame_s'])} | {fmt(r['frame_s'] * 1e3, '{:.1f}')} | {fmt(r['update_s'] * 1e3, '{:.1f}')} | "
            f"{fmt(r['trace_s'] * 1e3, '{:.1f}')} | {fmt(r['rays_per_s'] / 1e6, '{:.2f}')} | "
            f"{fmt(None if r['hit_trace_s'] is None else r['hit_trace_s'] * 1e3, '{:.1f}')} | "
            f"{fmt(r['coverage_error'], '{:.4f}')} | {fmt(r['coverage_bias'], '{:+.4f}')} | "
            f"{fmt(r['psnr_db'], '{:.1f}')} | {fmt(r['depth_error'], '{:.2e}')} |")
    groups = meta.get("groups") or []
    floor = next((r for r in rows if r.get("floor")), None)
    if groups and any(r.get("groups") for r in rows):
        lines += ["", "Per group (each group's coverage against its own in the reference; floor: the reference "
                  "against itself with other seeds; ! marks |coverage_bias| > "
                  f"{BIAS_WARN:.0%}):", "",
                  "| error_px | imposter_px | hyst | group | instances | reference coverage px | coverage_error | "
                  "floor | coverage_bias | |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            if r.get("peer") or r.get("reference") or r.get("floor") or not r.get("groups"):
                continue
            for k, (g, m) in enumerate(zip(groups, r["groups"])):
                fl = floor["groups"][k]["coverage_error"] if floor and floor.get("groups") else None
                b = m.get("coverage_bias")
                warn = "!" if b is not None and abs(b) > BIAS_WARN else ""
                lines.append(f"| {fmt(r['error_px'], '{:g}')} | {fmt(r['imposter_px'], '{:g}')} | "
                             f"{fmt(r['hysteresis'], '{:g}')} | {g['name']} | {g['instances']:,} | "
                             f"{fmt(m.get('reference_coverage_px'), '{:.0f}')} | "
                             f"{fmt(m.get('coverage_error'), '{:.4f}')} | {fmt(fl, '{:.4f}')} | "
                             f"{fmt(b, '{:+.4f}')} | {warn} |")
    for w in meta.get("warnings") or []:
        lines.append(f"\nwarning: {w}")
    peers = [r for r in rows if r.get("peer")]
    if peers or meta.get("peer_notes"):
        lines += ["", "Peers at full detail (same rays; coverage against the reference):", "",
                  "| peer | triangles | scene MB | peak RSS MB | first frame s | trace ms | Mrays/s | "
                  "hit-ray trace ms | coverage_error | coverage_bias | depth error | how |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in peers:
            lines.append(
                f"| {r['peer']} | {r['triangles']:,} | "
                f"{fmt(None if r['scene_bytes'] is None else r['scene_bytes'] / 1e6, '{:.0f}')} | "
                f"{fmt(None if r['memory_bytes'] is None else r['memory_bytes'] / 1e6, '{:.0f}')} | "
                f"{fmt(r['first_frame_s'])} | {fmt(r['trace_s'] * 1e3, '{:.1f}')} | "
                f"{fmt(r['rays_per_s'] / 1e6, '{:.2f}')} | "
                f"{fmt(None if r['hit_trace_s'] is None else r['hit_trace_s'] * 1e3, '{:.1f}')} | "
                f"{fmt(r['coverage_error'], '{:.4f}')} | {fmt(r['coverage_bias'], '{:+.4f}')} | "
                f"{fmt(r['depth_error'], '{:.2e}')} | {r['note']} |")
        for n in meta.get("peer_notes", []):
            lines.append(f"\n{n}")
    if meta.get("targets"):
        lines += ["", "Targets (1 px budget, 16 px imposters):", "", "| target | figure | met |", "|---|---|---|"]
        for t in meta["targets"]:
            lines.append(f"| {t['target']} | {t['detail']} | {'yes' if t['met'] else 'no'} |")
    lines.append("")
    return "\n".join(lines)
