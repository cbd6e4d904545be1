"""``instlod render SCENE.json -o frame.png``: ray-trace a scene file's camera view with per-instance LOD."""
from __future__ import annotations

import time
from pathlib import Path

import click

from instlod.cli import options


def legend_entries(per_level: list[int], has_terrain: bool) -> list[tuple[str, "np.ndarray"]]:
    """(label, linear RGB colour) of each colour the LOD view uses: LOD0 .. LODn, imposter, terrain,
    with the instance count of each level (``per_level``: the scene's ``instances_per_level``)."""
    from instlod.runtime.render import IMPOSTER_COLOR, LOD_COLORS, TERRAIN_DEBUG_COLOR  # noqa: PLC0415

    out = [(f"LOD{i}  {n:,}", LOD_COLORS[i % len(LOD_COLORS)]) for i, n in enumerate(per_level[:-1])]
    out.append((f"imposter  {per_level[-1]:,}", IMPOSTER_COLOR))
    if has_terrain:
        out.append(("terrain", TERRAIN_DEBUG_COLOR))
    return out


def draw_legend(image: "np.ndarray", entries: list) -> "np.ndarray":
    """``image`` (H, W, 3) uint8 sRGB with a legend box in its top-left corner: a swatch and a label
    per entry, and a title saying what the colours mean.  Drawn with OpenImageIO (its bundled font)."""
    import numpy as np  # noqa: PLC0415
    import OpenImageIO as oiio  # noqa: PLC0415

    from instlod.runtime.render import to_srgb8  # noqa: PLC0415

    h, w = image.shape[:2]
    size = int(np.clip(round(h / 36), 9, 40))  # text height, pixels
    pad, row = max(2, size // 3), size + max(2, size // 3)
    title = "level per instance (count)"
    text_w = max(oiio.ImageBufAlgo.text_size(t, size, "DroidSans").width for t in [title] + [t for t, _ in entries])
    box_w = min(w, pad * 3 + size + text_w)
    box_h = min(h, pad * 2 + row * (len(entries) + 1))
    buf = oiio.ImageBuf(np.ascontiguousarray(image.astype(np.float32) / 255.0))
    oiio.ImageBufAlgo.fill(buf, (0.05, 0.05, 0.05), oiio.ROI(0, box_w, 0, box_h))
    oiio.ImageBufAlgo.render_text(buf, pad, pad + size, title, size, "DroidSans", (1.0, 1.0, 1.0))
    for k, (label, colour) in enumerate(entries, start=1):
        y0 = pad + k * row
        swatch = tuple(float(c) / 255.0 for c in to_srgb8(np.asarray(colour, np.float32)))
        oiio.ImageBufAlgo.fill(buf, swatch, oiio.ROI(pad, pad + size, y0 + 2, y0 + 2 + size))
        oiio.ImageBufAlgo.render_text(buf, pad * 2 + size, y0 + size, label, size, "DroidSans", (1.0, 1.0, 1.0))
    return np.clip(np.round(buf.get_pixels(oiio.FLOAT) * 255.0), 0, 255).astype(np.uint8)


def check_image_path(path, what: str = "image") -> None:
    """Before rendering: the folder can be written and OpenImageIO has a writer for the extension."""
    import OpenImageIO as oiio  # noqa: PLC0415

    from instlod.runtime.errors import OutputError  # noqa: PLC0415

    options.check_writable(path, what)
    writer = oiio.ImageOutput.create(str(path))
    if writer is None:
        oiio.geterror()  # clear it
        ext = Path(path).suffix
        why = f"no image format is written as {ext!r}" if ext else "no extension names its format"
        raise OutputError(f"{path}: cannot write the {what} ({why}: use .png, .exr, .tif or .jpg)")
    del writer


def _write(path: Path, pixels, what: str) -> None:
    from instlod.runtime.errors import OutputError  # noqa: PLC0415
    from instlod.runtime.render import write_image  # noqa: PLC0415

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_image(path, pixels)
    except OSError as err:
        reason = err.strerror or str(err).removeprefix(f"{path}: ")
        raise OutputError(f"{path}: cannot write the {what} ({reason})") from err


@click.command("render", cls=options.Command)
@click.argument("scene_file", type=click.Path(dir_okay=False, path_type=str))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=str),
              help="Image to write (PNG, by extension).")
@click.option("--lod-colors", is_flag=True, help="Colour instances by level (LOD0 green, LOD1 yellow, "
                                                 "LOD2 orange, LOD3 red, imposter blue), with a legend.")
@click.option("--lod-colors-out", type=click.Path(dir_okay=False, path_type=str), default=None,
              help="Also write the LOD-colour view of the same frame (with a legend) to this image.")
@click.option("--samples", type=click.IntRange(1, 1024), default=None,
              help="Stratified samples per pixel (default 1, or the scene file's render.samples).")
@click.option("--aov", "aov_dir", type=click.Path(file_okay=False, path_type=str), default=None,
              help="Write coverage.npy, instance.npy, depth.npy (and level.npy) into this folder.")
@options.arrangement
@options.threads
@options.limit
@options.as_json
@options.verbosity
def command(scene_file, output, lod_colors, lod_colors_out, samples, aov_dir, arrangement, threads, limits, as_json,
            quiet, verbose):
    """Render SCENE_FILE (see docs/scene-file.md) to an image."""
    import numpy as np  # noqa: PLC0415

    from instlod.runtime.errors import OutputError, os_reason  # noqa: PLC0415
    from instlod.runtime.render import render, sun_direction, to_srgb8  # noqa: PLC0415
    from instlod.runtime.scenefile import load_scene_file  # noqa: PLC0415

    rep = options.reporter(quiet, verbose)
    out = Path(output)
    check_image_path(out)
    if lod_colors_out:
        check_image_path(lod_colors_out, "LOD-colour image")
    if aov_dir:
        options.check_writable(aov_dir, "folder")
    t = time.perf_counter()
    sf = load_scene_file(scene_file, arrangement=arrangement, threads=threads, limits=limits)
    rep.detail(f"scene file: {len(sf.scene.groups)} groups, {sf.scene.n_instances} instances "
               f"({time.perf_counter() - t:.2f} s)")
    opts = dict(sf.render)
    n = samples or opts.pop("samples", 1)
    opts.pop("samples", None)
    sun = None
    if "sun_elevation_deg" in opts or "sun_azimuth_deg" in opts:
        sun = sun_direction(sf.scene.up, opts.pop("sun_elevation_deg", 50.0), opts.pop("sun_azimuth_deg", 225.0))
    res = render(sf.scene, sf.camera, lod=sf.lod, lod_colors=lod_colors, samples=n, sun=sun,
                 ambient=opts.get("ambient", 0.3), also_lod_colors=lod_colors_out is not None)
    s = res.stats
    rep.detail(f"select {s['update_s'] * 1e3:.1f} ms, build {s['build_s'] * 1e3:.1f} ms, "
               f"trace {s['trace_s'] * 1e3:.1f} ms ({s['rays']:,} rays)")
    legend = legend_entries(s["instances_per_level"], sf.scene.terrain is not None)
    image = to_srgb8(res.image)
    _write(out, draw_legend(image, legend) if lod_colors else image, "image")
    if lod_colors_out:
        _write(Path(lod_colors_out), draw_legend(to_srgb8(res.lod_image), legend), "LOD-colour image")
    if aov_dir:
        d = Path(aov_dir)
        try:
            d.mkdir(parents=True, exist_ok=True)
            np.save(d / "coverage.npy", res.coverage.astype(np.float32))
            np.save(d / "instance.npy", res.instance.astype(np.int64))
            np.save(d / "depth.npy", res.depth.astype(np.float32))
            np.save(d / "level.npy", res.level.astype(np.int16))
        except OSError as err:
            raise OutputError(f"{d}: cannot write the AOVs ({os_reason(err)})") from err
    figures = {"scene": str(sf.path), "output": str(out), "samples": n,
               "instances": s["instances"], "instances_per_level": s["instances_per_level"],
               "culled": s["culled"], "triangles": s["triangles"], "instanced_triangles": s["instanced_triangles"],
               "scene_bytes": s["scene_bytes"], "update_s": s["update_s"], "build_s": s["build_s"],
               "trace_s": s["trace_s"], "rays": s["rays"], "arrangement": s["arrangement"],
               "deep_instances": s["deep_instances"], "chunks": s["chunks"], "plan_misses": s["plan_misses"]}
    if as_json:
        options.emit_json(figures)
    else:
        per = s["instances_per_level"]
        levels = ", ".join(f"LOD{i} {c}" for i, c in enumerate(per[:-1])) + f", imposter {per[-1]}"
        click.echo(f"{out}: {s['instances']} instances ({levels}; culled {s['culled']}), "
                   f"{s['triangles']} triangles traced, {s['scene_bytes'] / 1e6:.1f} MB; "
                   f"select {s['update_s'] * 1e3:.1f} ms, build {s['build_s'] * 1e3:.1f} ms, "
                   f"trace {s['trace_s'] * 1e3:.1f} ms"
                   + (f"; plan misses {s['plan_misses']}" if s["plan_misses"] else ""))
