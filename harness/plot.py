"""The plot of ``instlod bench``: accuracy against cost, readable at a glance.

Two panels sharing the vertical axis (``coverage_error`` against the reference, lower is better):
left against the triangles the frame stands for (log scale), right against the frame time (update +
trace).  One line per imposter size, each point labelled with its pixel budget; the noise floor
(two references with independent samples) is a dashed line and the floor + 0.05 target a dotted
one, so a setting below the dotted line is as good as LOD0 at this sampling rate.  Peers appear on
the right as squares.  matplotlib (a benchmarks extra) is imported here only, with the Agg backend.
"""
from __future__ import annotations

import math
from pathlib import Path


def plot(rows: list, out: Path, *, title: str = "") -> None:
    """Write the plot of ``rows`` (``instlod bench``'s) to ``out`` (PNG)."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    lod = [r for r in rows if not r.get("peer") and not r.get("floor") and not r.get("reference")]
    ref = next((r for r in rows if r.get("reference") and not r.get("peer")), None)
    floor = next((r for r in rows if r.get("floor")), None)
    peers = [r for r in rows if r.get("peer")]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharey=True)
    sizes = sorted({(r["imposter_px"], r["hysteresis"]) for r in lod})
    cmap = plt.get_cmap("viridis")
    for k, (imp, hyst) in enumerate(sizes):
        pts = sorted((r for r in lod if (r["imposter_px"], r["hysteresis"]) == (imp, hyst)),
                     key=lambda r: r["error_px"])
        colour = cmap(k / max(1, len(sizes) - 1) * 0.85)
        label = f"imposters < {imp:g} px" if imp > 0 else "no imposters"
        if len({h for _, h in sizes}) > 1:
            label += f", hysteresis {hyst:g}"
        for ax, key, scale in ((axes[0], "triangles", 1.0), (axes[1], "frame_s", 1e3)):
            xs = [r[key] * scale for r in pts]
            ys = [r["coverage_error"] for r in pts]
            ax.plot(xs, ys, "o-", color=colour, label=label, ms=5, lw=1.4)
            # One label per distinct point: budgets that give the same result share it ("2,4,8").
            spots: dict = {}
            for r, x, y in zip(pts, xs, ys):
                key = (round(math.log10(max(x, 1e-12)) * 20), round(y, 3))  # within ~12 % in x, 0.001 in y
                spots.setdefault(key, (x, y, []))[2].append(f"{r['error_px']:g}")
            for x, y, names in spots.values():
                ax.annotate(",".join(names), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7,
                            color=colour)
    for ax, key, scale in ((axes[0], "triangles", 1.0), (axes[1], "frame_s", 1e3)):
        if ref is not None:
            ax.axvline(ref[key] * scale, color="0.4", lw=1, ls="-.", label="budget 0 (LOD0 reference)")
        if floor is not None and floor.get("coverage_error") is not None:
            f = floor["coverage_error"]
            ax.axhline(f, color="k", lw=1, ls="--", label=f"noise floor ({f:.3f})")
            ax.axhline(f + 0.05, color="crimson", lw=1, ls=":", label="floor + 0.05 (target)")
        ax.grid(True, which="both", alpha=0.25)
    for r in peers:
        if r.get("coverage_error") is None:
            continue
        axes[1].plot([r["frame_s"] * 1e3], [r["coverage_error"]], "s", color="tab:red" if r["peer"] == "trimesh"
                     else "tab:orange", ms=7, label=f"{r['peer']} (full detail)")
    axes[0].set_xscale("log")
    axes[0].set_xlabel("triangles the frame stands for (log)")
    axes[1].set_xlabel("frame time: update + trace, ms (later frames of the path)")
    axes[1].set_xlim(left=0)
    axes[0].set_ylabel("coverage_error vs LOD0 (4x4-px blocks; lower is better)")
    top = max([r["coverage_error"] for r in lod + peers if r.get("coverage_error") is not None] +
              ([floor["coverage_error"] + 0.05] if floor is not None and floor.get("coverage_error") is not None
               else []) + [0.01])
    axes[0].set_ylim(0, top * 1.15)
    axes[1].legend(fontsize=7, loc="upper right")
    fig.suptitle((title + "  -  " if title else "") + "labels: pixel error budget", fontsize=10)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
