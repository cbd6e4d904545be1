"""The plot of ``instlod bench``: accuracy against cost, readable at a glance.

Two panels sharing the vertical axis (``coverage_error`` against the reference, lower is better):
left against the triangles the frame stands for (log scale), right against the frame time (update +
trace).  One line per imposter size, each point labelled with its pixel budget; the noise floor
(two references with independent samples) is a dashed line and the floor + 0.05 target a dotted
one, so a setting below the dotted line is as good as LOD0 at this sampling rate.  Peers appear on
the right as squares.  Point labels are placed where they overlap no other label, marker or the legend
(:func:`_place_labels`).  matplotlib (a benchmarks extra) is imported here only, with the Agg backend.
"""
from __future__ import annotations

import math
from pathlib import Path


#: Where a point's label may go, tried in order: offsets in points from the point (nearest first;
#: from 18 points on, a thin leader line in the series' colour joins label and point).
_OFFSETS = [(dx * r, dy * r) for r in (4, 9, 16, 26, 38)
            for dx, dy in ((1, 1), (1, -1), (-1, 1), (-1, -1), (1, 0), (-1, 0), (0, 1), (0, -1))]
_LABEL_GID = "instlod-point-label"
#: Resolution of the figure, dots per inch (labels are placed at this resolution, and saved at it).
DPI = 120


def _place_labels(fig, ax, items: list, obstacles: list) -> int:
    """Annotate ``items`` [(x, y, text, colour)] on ``ax`` where no label overlaps another label,
    a marker, the legend or leaves the axes (first free offset of :data:`_OFFSETS`); a label with no
    free place is left out (the other panel carries the same budgets).  Returns how many were left out."""
    renderer = fig.canvas.get_renderer()
    frame = ax.get_window_extent(renderer)
    left_out = 0
    for x, y, text, colour in items:
        for dx, dy in _OFFSETS:
            far = max(abs(dx), abs(dy)) >= 16
            ann = ax.annotate(text, (x, y), textcoords="offset points", xytext=(dx, dy), fontsize=7, color=colour,
                              ha="left" if dx > 0 else ("right" if dx < 0 else "center"),
                              va="bottom" if dy > 0 else ("top" if dy < 0 else "center"),
                              bbox=dict(boxstyle="square,pad=0.05", fc="white", ec="none", alpha=0.75),
                              arrowprops=dict(arrowstyle="-", lw=0.5, color=colour, shrinkA=0, shrinkB=3)
                              if far else None)
            box = ann.get_window_extent(renderer)
            inside = (box.x0 >= frame.x0 and box.x1 <= frame.x1 and box.y0 >= frame.y0 and box.y1 <= frame.y1)
            if inside and not any(box.overlaps(o) for o in obstacles):
                ann.set_gid(_LABEL_GID)
                obstacles.append(box)
                break
            ann.remove()
        else:
            left_out += 1
    return left_out


def label_boxes(fig) -> list:
    """The display-space boxes of every point label and of the legends of ``fig`` (for the test that
    none overlap)."""
    renderer = fig.canvas.get_renderer()
    out = []
    for ax in fig.axes:
        out += [t.get_window_extent(renderer) for t in ax.texts if t.get_gid() == _LABEL_GID]
        if ax.get_legend() is not None:
            out.append(ax.get_legend().get_window_extent(renderer))
    return out


def figure(rows: list, *, title: str = ""):
    """The matplotlib figure of ``rows`` (``instlod bench``'s), laid out, labels placed."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    from matplotlib.transforms import Bbox  # noqa: PLC0415

    lod = [r for r in rows if not r.get("peer") and not r.get("floor") and not r.get("reference")]
    ref = next((r for r in rows if r.get("reference") and not r.get("peer")), None)
    floor = next((r for r in rows if r.get("floor")), None)
    peers = [r for r in rows if r.get("peer")]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8), sharey=True, dpi=DPI)
    sizes = sorted({(r["imposter_px"], r["hysteresis"]) for r in lod})
    cmap = plt.get_cmap("viridis")
    labels: dict = {0: [], 1: []}  # panel -> [(x, y, text, colour)]
    points: dict = {0: [], 1: []}
    for k, (imp, hyst) in enumerate(sizes):
        pts = sorted((r for r in lod if (r["imposter_px"], r["hysteresis"]) == (imp, hyst)),
                     key=lambda r: r["error_px"])
        colour = cmap(k / max(1, len(sizes) - 1) * 0.85)
        label = f"imposters < {imp:g} px" if imp > 0 else "no imposters"
        if len({h for _, h in sizes}) > 1:
            label += f", hysteresis {hyst:g}"
        for panel, (ax, key, scale) in enumerate(((axes[0], "triangles", 1.0), (axes[1], "frame_s", 1e3))):
            xs = [r[key] * scale for r in pts]
            ys = [r["coverage_error"] for r in pts]
            ax.plot(xs, ys, "o-", color=colour, label=label, ms=5, lw=1.4)
            # One label per distinct point: budgets that give the same result share it ("2,4,8").
            spots: dict = {}
            for r, x, y in zip(pts, xs, ys):
                key = (round(math.log10(max(x, 1e-12)) * 20), round(y, 3))  # within ~12 % in x, 0.001 in y
                spots.setdefault(key, (x, y, []))[2].append(f"{r['error_px']:g}")
            labels[panel] += [(x, y, ",".join(names), colour) for x, y, names in spots.values()]
            points[panel] += list(zip(xs, ys))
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
        points[1].append((r["frame_s"] * 1e3, r["coverage_error"]))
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
    fig.canvas.draw()  # positions are final from here on: labels are placed in display space
    renderer = fig.canvas.get_renderer()
    legend = axes[1].get_legend().get_window_extent(renderer)
    for panel, ax in enumerate(axes):
        marks = [Bbox.from_bounds(px - 3.5, py - 3.5, 7, 7)
                 for px, py in ax.transData.transform(points[panel]).tolist()] if points[panel] else []
        _place_labels(fig, ax, labels[panel], marks + ([legend] if panel == 1 else []))
    return fig


def plot(rows: list, out: Path, *, title: str = "") -> None:
    """Write the plot of ``rows`` (``instlod bench``'s) to ``out`` (PNG)."""
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig = figure(rows, title=title)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
