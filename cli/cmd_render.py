"""``instlod render SCENE.json -o frame.png``: ray-trace a scene file's camera view with per-instance LOD."""
from __future__ import annotations

import json
from pathlib import Path

import click


@click.command("render")
@click.argument("scene_file", type=click.Path(dir_okay=False, path_type=str))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=str),
              help="Image to write (PNG, by extension).")
@click.option("--lod-colors", is_flag=True, help="Colour instances by level (LOD0 green, LOD1 yellow, "
                                                 "LOD2 orange, LOD3 red, imposter blue).")
@click.option("--lod-colors-out", type=click.Path(dir_okay=False, path_type=str), default=None,
              help="Also write the LOD-colour view of the same frame to this image.")
@click.option("--samples", type=click.IntRange(1, 1024), default=None,
              help="Stratified samples per pixel (default 1, or the scene file's render.samples).")
@click.option("--aov", "aov_dir", type=click.Path(file_okay=False, path_type=str), default=None,
              help="Write coverage.npy, instance.npy, depth.npy (and level.npy) into this folder.")
@click.option("--arrangement", type=click.Choice(["combined", "flat", "instanced"]), default=None,
              help="How instances are arranged for embree (default: the scene file's, else combined).")
@click.option("--threads", type=click.IntRange(1, 256), default=None, help="Tracing threads (default: all cores).")
@click.option("--json", "as_json", is_flag=True, help="Print the frame's figures as JSON.")
def command(scene_file, output, lod_colors, lod_colors_out, samples, aov_dir, arrangement, threads, as_json):
    """Render SCENE_FILE (see docs/scene-file.md) to an image."""
    import numpy as np  # noqa: PLC0415

    from instlod.runtime.render import render, sun_direction, to_srgb8, write_image  # noqa: PLC0415
    from instlod.runtime.scenefile import load_scene_file  # noqa: PLC0415

    sf = load_scene_file(scene_file, arrangement=arrangement, threads=threads)
    opts = dict(sf.render)
    n = samples or opts.pop("samples", 1)
    opts.pop("samples", None)
    sun = None
    if "sun_elevation_deg" in opts or "sun_azimuth_deg" in opts:
        sun = sun_direction(sf.scene.up, opts.pop("sun_elevation_deg", 50.0), opts.pop("sun_azimuth_deg", 225.0))
    res = render(sf.scene, sf.camera, lod=sf.lod, lod_colors=lod_colors, samples=n, sun=sun,
                 ambient=opts.get("ambient", 0.3), also_lod_colors=lod_colors_out is not None)
    out = Path(output)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_image(out, to_srgb8(res.image))
    if lod_colors_out:
        Path(lod_colors_out).parent.mkdir(parents=True, exist_ok=True)
        write_image(lod_colors_out, to_srgb8(res.lod_image))
    if aov_dir:
        d = Path(aov_dir)
        d.mkdir(parents=True, exist_ok=True)
        np.save(d / "coverage.npy", res.coverage.astype(np.float32))
        np.save(d / "instance.npy", res.instance.astype(np.int64))
        np.save(d / "depth.npy", res.depth.astype(np.float32))
        np.save(d / "level.npy", res.level.astype(np.int16))
    s = res.stats
    figures = {"scene": str(sf.path), "output": str(out), "samples": n,
               "instances": s["instances"], "instances_per_level": s["instances_per_level"],
               "culled": s["culled"], "triangles": s["triangles"], "instanced_triangles": s["instanced_triangles"],
               "scene_bytes": s["scene_bytes"], "update_s": s["update_s"], "build_s": s["build_s"],
               "trace_s": s["trace_s"], "rays": s["rays"], "arrangement": s["arrangement"],
               "deep_instances": s["deep_instances"], "chunks": s["chunks"]}
    if as_json:
        click.echo(json.dumps(figures, indent=2, sort_keys=True))
    else:
        per = s["instances_per_level"]
        levels = ", ".join(f"LOD{i} {c}" for i, c in enumerate(per[:-1])) + f", imposter {per[-1]}"
        click.echo(f"{out}: {s['instances']} instances ({levels}; culled {s['culled']}), "
                   f"{s['triangles']} triangles traced, {s['scene_bytes'] / 1e6:.1f} MB; "
                   f"select {s['update_s'] * 1e3:.1f} ms, build {s['build_s'] * 1e3:.1f} ms, "
                   f"trace {s['trace_s'] * 1e3:.1f} ms")
