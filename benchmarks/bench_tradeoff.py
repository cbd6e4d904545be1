"""The speed-accuracy trade of the demo scene (or any scene file) against the project's targets.

Runs exactly what ``instlod bench`` runs (:func:`instlod.harness.report.run_bench`), then checks the
figures of the 1 px / 16 px row against the targets the project holds itself to (issues 5 and 10):
the reference, the noise floor and the peers measured in the same run.  Users get the table from
``instlod bench``; the targets are for the project.

    python benchmarks/bench_tradeoff.py [SCENE.json] [-o DIR] [--peers] [--width W --height H]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from instlod.harness import report

ROOT = Path(__file__).resolve().parents[1]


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




def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", default=str(ROOT / "assets" / "demo_ground.json"))
    ap.add_argument("-o", "--output", default=None, help="folder for the table, JSON and plot")
    ap.add_argument("--peers", action="store_true", help="also run the trimesh and Mitsuba peers")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    ap.add_argument("--budgets", default="0,1", help="pixel budgets (comma-separated)")
    ap.add_argument("--imposter-px", default="0,16", help="imposter sizes (comma-separated)")
    a = ap.parse_args(argv)
    floats = lambda s: sorted({float(x) for x in s.split(",") if x.strip()})  # noqa: E731
    rows, meta = report.run_bench(a.scene, budgets=floats(a.budgets), imposters=floats(a.imposter_px),
                                  width=a.width, height=a.height, peers=a.peers,
                                  say=lambda s: print(s, file=sys.stderr))
    meta["targets"] = targets(rows)
    if a.output:
        report.write_outputs(rows, meta, a.output)
    print(report.markdown(rows, meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
