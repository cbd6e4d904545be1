"""``instlod bench SCENE.json``: what each LOD setting buys and costs on your scene (docs/tradeoff.md).

The command only sequences library calls: :mod:`instlod.runtime.tradeoff` measures one setting (in a
fresh process each, so first-frame times and peak memory are that setting's alone), this module
compares them with the reference, prints the table, and writes the JSON and the plot
(:mod:`instlod.bake.tradeoff_plot`, matplotlib imported only there); :mod:`instlod.bake.peers` runs
the trimesh and Mitsuba peers with ``--peers``.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import click

DEFAULT_BUDGETS = "0,0.5,1,2,4,8"
DEFAULT_IMPOSTERS = "0,8,16,32"


def _floats(ctx, param, value):
    if value is None:
        return None
    try:
        out = [float(x) for x in str(value).split(",") if x.strip() != ""]
    except ValueError:
        raise click.BadParameter(f"must be comma-separated numbers, not {value!r}") from None
    if not out or any(not (math.isfinite(x) and x >= 0) for x in out):
        raise click.BadParameter(f"must be finite numbers >= 0, not {value!r}")
    return sorted(set(out))


def _say(msg: str) -> None:
    click.echo(msg, err=True)


def _run(isolate: bool, fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` in a fresh spawned process (``isolate``) or here."""
    if not isolate:
        return fn(*args, isolated=False, **kwargs)
    import multiprocessing as mp  # noqa: PLC0415

    ctx = mp.get_context("spawn")
    with ctx.Pool(1) as pool:
        return pool.apply(fn, args, dict(kwargs, isolated=True))


@click.command("bench")
@click.argument("scene_file", type=click.Path(dir_okay=False, path_type=str))
@click.option("--budgets", default=DEFAULT_BUDGETS, callback=_floats, show_default=True,
              help="Pixel error budgets (error_px); 0 = LOD0 everywhere, the reference (always run).")
@click.option("--imposter-px", "imposters", default=DEFAULT_IMPOSTERS, callback=_floats, show_default=True,
              help="Imposter sizes: imposter below this projected diameter, pixels (0 = never).")
@click.option("--hysteresis", "hysteresis", default=None, callback=_floats,
              help="Hysteresis fractions to try (default: the scene file's, else 0.1).")
@click.option("--width", type=click.IntRange(1, 1 << 15), default=320, show_default=True,
              help="Image width of every frame, pixels (the scene camera's lens is kept).")
@click.option("--height", type=click.IntRange(1, 1 << 15), default=180, show_default=True,
              help="Image height, pixels (the budgets are pixels of this image).")
@click.option("--samples", type=click.IntRange(16, 1024), default=16, show_default=True,
              help="Stratified samples per pixel of the accuracy renders (at least 16).")
@click.option("--frames", type=click.IntRange(1, 1000), default=8, show_default=True,
              help="Frames of the camera path (the first is the scene file's camera).")
@click.option("--accuracy-frames", type=click.IntRange(1, 1000), default=3, show_default=True,
              help="Frames of the path, evenly spread (first and last included), rendered for accuracy.")
@click.option("--step", type=click.FloatRange(0, None), default=None,
              help="World units the camera moves forward a frame (default: 1/400 of the horizontal "
                   "diagonal of the instances' positions).")
@click.option("--yaw-deg", type=float, default=0.5, show_default=True,
              help="Degrees the camera turns (counter-clockwise from above) a frame.")
@click.option("--threads", type=click.IntRange(1, 256), default=None, help="Tracing threads (default: all cores).")
@click.option("--arrangement", type=click.Choice(["combined", "flat", "instanced"]), default=None,
              help="Runtime arrangement of every setting (default: the scene file's, else combined).")
@click.option("--peers", is_flag=True, help="Also run the trimesh (flattened) and Mitsuba 3 (instanced) "
                                            "peers at full detail; skipped with a note if not installed.")
@click.option("--isolate/--no-isolate", default=True, show_default=True,
              help="Measure each setting in a fresh process (honest first frame and peak memory).")
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=str), default=None,
              help="Folder for tradeoff.md, tradeoff.json, tradeoff.png (the plot) and run.json.")
@click.option("--json", "as_json", is_flag=True, help="Print the rows as JSON instead of the markdown table.")
def command(scene_file, budgets, imposters, hysteresis, width, height, samples, frames, accuracy_frames,
            step, yaw_deg, threads, arrangement, peers, isolate, out_dir, as_json):
    """Measure the accuracy/cost trade of LOD settings on SCENE_FILE along a short camera path."""
    import numpy as np  # noqa: PLC0415

    from instlod.runtime import tradeoff as tr  # noqa: PLC0415
    from instlod.runtime.embree import default_threads  # noqa: PLC0415
    from instlod.runtime.scenefile import load_scene_file  # noqa: PLC0415

    t_start = time.perf_counter()
    sf = load_scene_file(scene_file, arrangement=arrangement, threads=threads)
    threads = threads or default_threads()
    hyst = hysteresis or [sf.lod.hysteresis]
    if any(h >= 1 for h in hyst):
        raise click.BadParameter("hysteresis values must be in [0, 1)", param_hint="--hysteresis")
    camera = dataclasses.replace(sf.camera, width=width, height=height)
    step = tr.default_step(sf.scene) if step is None else step
    path = tr.camera_path(camera, frames=frames, step=step, yaw_step_deg=yaw_deg, up=sf.scene.up,
                          ground=tr.ground_of(sf.scene))
    n_acc = min(accuracy_frames, frames)
    acc_idx = sorted(set(int(round(x)) for x in np.linspace(0, frames - 1, n_acc)))
    settings = [tr.Setting(b, i, h) for b in budgets if b > 0 for i in imposters for h in hyst]
    ref_setting = tr.Setting(0.0, 0.0, hyst[0])
    common = dict(samples=samples, accuracy_frames=acc_idx, threads=threads, arrangement=arrangement)
    _say(f"instlod bench {scene_file}: {1 + len(settings)} settings, {width}x{height}, {frames} frames "
         f"(step {step:.4g}, yaw {yaw_deg:g} deg a frame), accuracy on frames {acc_idx} at {samples} spp, "
         f"{threads} threads")

    ref = _run(isolate, tr.measure_setting, scene_file, ref_setting, path, seeds=(0, 1), **common)
    hit_px = ref.pop("hit_samples_own")
    ref_acc = ref["accuracy"][0]
    floor_acc = ref["accuracy"][1]
    _say(f"  reference (LOD0): first frame {ref['first_frame_s']:.3f} s, trace {ref['trace_s'] * 1e3:.1f} ms")
    rows = []
    ref_row = _row(ref, None, ref)
    ref_row.update({"coverage_error": 0.0, "coverage_bias": 0.0, "psnr_db": None, "depth_error": 0.0,
                    "depth_error_p95": 0.0})
    floor_row = _row(ref, tr.accuracy_metrics(floor_acc, ref_acc), ref)
    floor_row.update({"floor": True, "reference": False})
    rows += [ref_row, floor_row]
    for s in settings:
        m = _run(isolate, tr.measure_setting, scene_file, s, path, seeds=(1,), hit_samples=hit_px, hit_seed=0, **common)
        m.pop("hit_samples_own", None)
        row = _row(m, tr.accuracy_metrics(m["accuracy"][1], ref_acc), ref)
        rows.append(row)
        _say(f"  {s.error_px:g} px, imposter {s.imposter_px:g} px, hysteresis {s.hysteresis:g}: "
             f"{row['triangles']:,} triangles, frame {row['frame_s'] * 1e3:.1f} ms, "
             f"coverage_error {row['coverage_error']:.4f}")
    peer_rows, peer_notes = [], []
    if peers:
        from instlod.bake import peers as pr  # noqa: PLC0415

        avail = pr.available()
        for name, fn in (("trimesh", pr.measure_trimesh), ("mitsuba", pr.measure_mitsuba)):
            if avail[name] is not None:
                peer_notes.append(f"{name}: skipped: {avail[name]}")
                _say(f"  {peer_notes[-1]}")
                continue
            _say(f"  peer {name}...")
            try:
                m = _run(isolate, fn, scene_file, path, samples=samples, accuracy_frames=acc_idx, seed=1,
                         hit_samples=hit_px, hit_seed=0, threads=threads)
            except Exception as err:  # noqa: BLE001 (a peer failing must not lose the run)
                peer_notes.append(f"{name}: failed: {type(err).__name__}: {err}")
                _say(f"  {peer_notes[-1]}")
                continue
            row = _row(m, tr.accuracy_metrics(m["accuracy"], ref_acc), ref)
            peer_rows.append(row)
            _say(f"  peer {name}: first frame {row['first_frame_s']:.2f} s, trace {row['trace_s'] * 1e3:.1f} ms, "
                 f"coverage_error {row['coverage_error']:.4f}")
    rows += peer_rows
    meta = {"scene": str(scene_file), "width": width, "height": height, "samples": samples, "frames": frames,
            "accuracy_frames": acc_idx, "step": step, "yaw_deg": yaw_deg, "threads": threads,
            "arrangement": ref["arrangement"], "isolated": isolate, "budgets": budgets, "imposter_px": imposters,
            "hysteresis": hyst, "peer_notes": peer_notes, "seconds": time.perf_counter() - t_start}
    checks = targets(rows)
    meta["targets"] = checks
    md = markdown(rows, meta)
    if out_dir:
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        (d / "tradeoff.md").write_text(md, encoding="utf-8")
        (d / "tradeoff.json").write_text(json.dumps(_jsonable(rows), indent=1) + "\n", encoding="utf-8")
        (d / "run.json").write_text(json.dumps(_jsonable(meta), indent=1) + "\n", encoding="utf-8")
        from instlod.bake.tradeoff_plot import plot  # noqa: PLC0415

        plot(rows, d / "tradeoff.png", title=f"{Path(scene_file).name}: {width}x{height}, "
                                              f"{samples} spp, {frames} frames")
        _say(f"wrote {d / 'tradeoff.md'}, {d / 'tradeoff.json'}, {d / 'tradeoff.png'}")
    click.echo(json.dumps(_jsonable(rows), indent=1) if as_json else md)


def _row(m: dict, metrics: dict | None, ref: dict) -> dict:
    """A table row from a measurement (dropping the arrays) and its metrics against the reference."""
    row = {k: v for k, v in m.items() if k not in ("accuracy", "hit_samples_own")}
    row.setdefault("peer", None)
    if metrics is not None:
        row.update(metrics)
    return row


def _jsonable(x):
    import numpy as np  # noqa: PLC0415

    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


# ----------------------------------------------------------------------------------------------
# Targets (issue 5), evaluated on the 1 px / 16 px row against the reference, the floor and the peers
# ----------------------------------------------------------------------------------------------

def _find(rows, **kw):
    for r in rows:
        if all(r.get(k) == v for k, v in kw.items()):
            return r
    return None


def targets(rows: list) -> list:
    """[{"target", "value", "met"}] for the 1 px budget with 16 px imposters (the first hysteresis)."""
    ref = _find(rows, reference=True, peer=None)
    floor = _find(rows, floor=True)
    lod = _find(rows, error_px=1.0, imposter_px=16.0, reference=False, floor=False, peer=None)
    tm = _find(rows, peer="trimesh")
    mi = _find(rows, peer="mitsuba")
    out = []

    def add(name, value, met, detail):
        out.append({"target": name, "value": value, "met": bool(met) if met is not None else None,
                    "detail": detail})

    if ref is None or lod is None:
        return out
    ratio = ref["triangles"] / max(lod["triangles"], 1)
    add(">= 100x fewer triangles than budget 0", ratio, ratio >= 100,
        f"{ref['triangles']:,} / {lod['triangles']:,} = {ratio:.0f}x")
    ratio = ref["scene_bytes"] / max(lod["scene_bytes"], 1)
    add(">= 100x less scene memory than budget 0", ratio, ratio >= 100,
        f"{ref['scene_bytes'] / 1e6:.1f} MB / {lod['scene_bytes'] / 1e6:.1f} MB = {ratio:.2f}x")
    if tm is not None:
        ratio = tm["triangles"] / max(lod["triangles"], 1)
        add(">= 100x fewer triangles than the trimesh peer", ratio, ratio >= 100, f"{ratio:.0f}x")
        ratio = tm["scene_bytes"] / max(lod["scene_bytes"], 1)
        add(">= 100x less scene memory than the trimesh peer", ratio, ratio >= 100,
            f"{tm['scene_bytes'] / 1e6:.0f} MB / {lod['scene_bytes'] / 1e6:.1f} MB = {ratio:.0f}x")
        if tm.get("memory_bytes") and lod.get("memory_bytes"):
            ratio = tm["memory_bytes"] / max(lod["memory_bytes"], 1)
            add("(resident) >= 100x less peak memory than the trimesh peer", ratio, ratio >= 100,
                f"{tm['memory_bytes'] / 1e6:.0f} MB / {lod['memory_bytes'] / 1e6:.0f} MB = {ratio:.0f}x")
        ratio = tm["first_frame_s"] / lod["first_frame_s"]
        add("first frame >= 50x faster than the trimesh peer", ratio, ratio >= 50, f"{ratio:.0f}x")
    ratio = ref["first_frame_s"] / lod["first_frame_s"]
    add("first frame >= 50x faster than budget 0", ratio, ratio >= 50,
        f"{ref['first_frame_s']:.3f} s / {lod['first_frame_s']:.3f} s = {ratio:.2f}x")
    if mi is not None:
        add("first frame no worse than Mitsuba's", lod["first_frame_s"], lod["first_frame_s"] <= mi["first_frame_s"],
            f"{lod['first_frame_s']:.3f} s vs {mi['first_frame_s']:.3f} s")
        if mi.get("memory_bytes") is not None and lod.get("memory_bytes") is not None:
            add("memory no worse than Mitsuba's (peak resident above imports)", lod["memory_bytes"],
                lod["memory_bytes"] <= mi["memory_bytes"],
                f"{lod['memory_bytes'] / 1e6:.0f} MB vs {mi['memory_bytes'] / 1e6:.0f} MB")
        ratio = lod["trace_s"] / mi["trace_s"]
        add("tracing within 2x of Mitsuba's", ratio, ratio <= 2,
            f"{lod['trace_s'] * 1e3:.1f} ms vs {mi['trace_s'] * 1e3:.1f} ms = {ratio:.1f}x")
    ratio = ref["trace_s"] / lod["trace_s"]
    add("tracing never slower than the reference's", ratio, ratio >= 1,
        f"{ref['trace_s'] * 1e3:.1f} ms / {lod['trace_s'] * 1e3:.1f} ms = {ratio:.2f}x")
    if ref.get("hit_trace_s") and lod.get("hit_trace_s"):
        ratio = ref["hit_trace_s"] / lod["hit_trace_s"]
        add(">= 1.5x faster on the rays that hit instances", ratio, ratio >= 1.5,
            f"{lod['hit_rays']} rays: {ref['hit_trace_s'] * 1e3:.1f} ms / {lod['hit_trace_s'] * 1e3:.1f} ms "
            f"= {ratio:.2f}x")
    frac = lod["update_s"] / lod["trace_s"]
    add("mean update <= 20 % of mean trace", frac, frac <= 0.2,
        f"{lod['update_s'] * 1e3:.1f} ms / {lod['trace_s'] * 1e3:.1f} ms = {100 * frac:.0f} %")
    if floor is not None:
        add("coverage_error <= floor + 0.05", lod["coverage_error"],
            lod["coverage_error"] <= floor["coverage_error"] + 0.05,
            f"{lod['coverage_error']:.4f} vs floor {floor['coverage_error']:.4f} + 0.05")
    add("abs(coverage_bias) <= 0.05", lod["coverage_bias"], abs(lod["coverage_bias"]) <= 0.05,
        f"{lod['coverage_bias']:+.4f}")
    return out


# ----------------------------------------------------------------------------------------------
# Markdown
# ----------------------------------------------------------------------------------------------

def _f(x, fmt="{:.3f}", none="-"):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return none
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    return fmt.format(x)


def markdown(rows: list, meta: dict) -> str:
    """The trade table (and the peers', and the targets) as markdown."""
    lines = [f"Scene `{meta['scene']}`: {meta['width']}x{meta['height']} px, path of {meta['frames']} frames "
             f"(step {meta['step']:.4g} world units and {meta['yaw_deg']:g} deg a frame), accuracy on frames "
             f"{meta['accuracy_frames']} at {meta['samples']} spp; {meta['threads']} threads, arrangement "
             f"{meta['arrangement']}{'' if meta['isolated'] else ', not isolated (memory not measured)'}.", ""]
    head = ("| error_px | imposter_px | hyst | levels (LOD0.., imposter) | triangles | embree tris | scene MB | peak RSS MB | "
            "first frame s | frame ms | update ms | trace ms | Mrays/s | hit-ray trace ms | coverage_error | "
            "coverage_bias | PSNR dB | depth error |")
    lines += [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        if r.get("peer"):
            continue
        label = "floor" if r.get("floor") else ("0 (ref)" if r.get("reference") else _f(r["error_px"], "{:g}"))
        if r.get("floor"):
            lines.append(f"| floor | - | - | reference, other seeds |{' |' * 10} {_f(r['coverage_error'], '{:.4f}')} | "
                         f"{_f(r['coverage_bias'], '{:+.4f}')} | {_f(r['psnr_db'], '{:.1f}')} | "
                         f"{_f(r['depth_error'], '{:.2e}')} |")
            continue
        lines.append(
            f"| {label} | {_f(r['imposter_px'], '{:g}')} | {_f(r['hysteresis'], '{:g}')} | "
            f"{r['instances_per_level']} | {r['triangles']:,} | {r['embree_triangles']:,} | "
            f"{_f(r['scene_bytes'] / 1e6, '{:.1f}')} | "
            f"{_f(None if r['memory_bytes'] is None else r['memory_bytes'] / 1e6, '{:.0f}')} | "
            f"{_f(r['first_frame_s'])} | {_f(r['frame_s'] * 1e3, '{:.1f}')} | {_f(r['update_s'] * 1e3, '{:.1f}')} | "
            f"{_f(r['trace_s'] * 1e3, '{:.1f}')} | {_f(r['rays_per_s'] / 1e6, '{:.2f}')} | "
            f"{_f(None if r['hit_trace_s'] is None else r['hit_trace_s'] * 1e3, '{:.1f}')} | "
            f"{_f(r['coverage_error'], '{:.4f}')} | {_f(r['coverage_bias'], '{:+.4f}')} | "
            f"{_f(r['psnr_db'], '{:.1f}')} | {_f(r['depth_error'], '{:.2e}')} |")
    peers = [r for r in rows if r.get("peer")]
    if peers or meta.get("peer_notes"):
        lines += ["", "Peers at full detail (same rays; coverage against the reference):", "",
                  "| peer | triangles | scene MB | peak RSS MB | first frame s | trace ms | Mrays/s | "
                  "hit-ray trace ms | coverage_error | coverage_bias | depth error | how |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in peers:
            lines.append(
                f"| {r['peer']} | {r['triangles']:,} | "
                f"{_f(None if r['scene_bytes'] is None else r['scene_bytes'] / 1e6, '{:.0f}')} | "
                f"{_f(None if r['memory_bytes'] is None else r['memory_bytes'] / 1e6, '{:.0f}')} | "
                f"{_f(r['first_frame_s'])} | {_f(r['trace_s'] * 1e3, '{:.1f}')} | "
                f"{_f(r['rays_per_s'] / 1e6, '{:.2f}')} | "
                f"{_f(None if r['hit_trace_s'] is None else r['hit_trace_s'] * 1e3, '{:.1f}')} | "
                f"{_f(r['coverage_error'], '{:.4f}')} | {_f(r['coverage_bias'], '{:+.4f}')} | "
                f"{_f(r['depth_error'], '{:.2e}')} | {r['note']} |")
        for n in meta.get("peer_notes", []):
            lines.append(f"\n{n}")
    if meta.get("targets"):
        lines += ["", "Targets (1 px budget, 16 px imposters):", "", "| target | figure | met |", "|---|---|---|"]
        for t in meta["targets"]:
            lines.append(f"| {t['target']} | {t['detail']} | {'yes' if t['met'] else 'no'} |")
    lines.append("")
    return "\n".join(lines)
