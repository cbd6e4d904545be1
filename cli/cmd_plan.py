"""``instlod plan SCENE.json [--json]``: for each pack of a scene, what its camera can select and what a
scene-aware bake (``instlod bake SRC --for-scene SCENE.json``) would hold and save; the work is
:func:`instlod.runtime.plan.plan_scene`."""
from __future__ import annotations

import click

from instlod.cli import options


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f}"


def table(plan: dict) -> str:
    """The human table of a plan (``ScenePlan.to_json()``): one row per pack, then one line per pack on
    its levels."""
    from instlod.runtime.pack import held_text  # noqa: PLC0415

    cams = plan["cameras"]
    where = ["the camera"]
    if cams["camera_path_points"]:
        where.append(f"a path of {cams['camera_path_points']} points")
    if cams["camera_region"]:
        lo, hi = cams["camera_region"]["min"], cams["camera_region"]["max"]
        where.append("a region " + " x ".join(f"{h - l:g}" for l, h in zip(lo, hi)))
    lod = plan["lod"]
    rule = (f"error_px {lod['error_px']:g}" if lod["mode"] == "error" else
            f"distances {', '.join(f'{d:g}' for d in lod['distances'])}" if lod["mode"] == "distance" else "LOD0")
    lines = [f"{plan['scene']}: {', '.join(where)}; lod mode {lod['mode']} ({rule}, imposter_px "
             f"{lod['imposter_px']:g}, hysteresis {lod['hysteresis']:g})"]
    head = ("pack", "instances", "nearest", "farthest", "levels", "imposter", "max px", "tile", "MB now",
            "MB planned", "MB saved", "bake s saved")
    rows = [head]
    for p in plan["packs"]:
        dist = ("-", "-") if p["distance_min_world"] is None else (f"{p['distance_min_world']:.1f}",
                                                                    f"{p['distance_max_world']:.1f}")
        levels = ",".join(str(i) for i in p["levels_selectable"]) or "-"
        imp = "no" if not p["imposter_selectable"] else str(p["instances_per_level"][-1])
        rows.append((p["name"], str(p["instances"]), *dist, levels, imp,
                     "-" if p["imposter_px_max"] is None else f"{p['imposter_px_max']:.1f}",
                     "-" if p["atlas_tile_px"] is None else str(p["atlas_tile_px"]),
                     _mb(p["bytes_now"]), _mb(p["bytes_scene_aware"]), _mb(p["bytes_saved"]),
                     f"~{p['bake_seconds_saved_estimate']:.1f}"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    for r in rows:
        lines.append("  ".join(c.ljust(w) if i in (0, 4) else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))))
    for p in plan["packs"]:
        per = ", ".join(f"LOD{lv['index']} {n}" for lv, n in zip(p["levels"], p["instances_per_level"]))
        lines.append(f"{p['name']}: {p['path']}; instances that can be drawn at each level: {per}, "
                     f"imposter {p['instances_per_level'][-1]}; a scene-aware pack holds "
                     f"{held_text(p['levels_held'], p['imposter_selectable'])}"
                     + ("" if p["atlas_tile_px"] is None else f" ({p['atlas_tile_px']} px tiles, now "
                        f"{p['imposter_tile_px_now'] or '-'})"))
        if p["partial"] is not None:
            lines.append(f"  (this pack is partial already: baked for {p['partial']['scene']}, holds "
                         f"{held_text(p['partial']['levels_held'], p['imposter_tile_px_now'] is not None)})")
    lines.append("distances in world units from the nearest / farthest camera position to an instance's "
                 "bounding-sphere centre; bake seconds are an estimate (docs/cli.md)")
    return "\n".join(lines)


@click.command("plan", cls=options.Command)
@click.argument("scene_file", type=click.Path(dir_okay=False, path_type=str))
@options.as_json
@options.verbosity
def command(scene_file, as_json, quiet, verbose):
    """For each pack of SCENE_FILE: the levels and imposter its camera can select (the camera, its
    camera_path and camera_region; hysteresis included), the atlas tile that needs, and what a
    scene-aware bake (instlod bake SRC --for-scene SCENE_FILE) saves."""
    import time  # noqa: PLC0415

    from instlod.runtime.plan import plan_scene  # noqa: PLC0415
    from instlod.runtime.scenefile import read_scene_file  # noqa: PLC0415

    rep = options.reporter(quiet, verbose)
    t = time.perf_counter()
    spec = read_scene_file(scene_file)  # packs missing or unreadable: one line naming the key, exit 4
    try:
        plan = plan_scene(spec, step=rep.step).to_json()  # a bar per pack on a terminal (big scenes)
    finally:
        rep.close()
    rep.detail(f"planned {len(plan['packs'])} packs, {sum(p['instances'] for p in plan['packs'])} instances "
               f"in {time.perf_counter() - t:.2f} s")
    if as_json:
        options.emit_json(plan)
    else:
        click.echo(table(plan))
