"""``instlod export PACK|SCENE.json -o OUT.glb``: packs and scenes as glTF; the work is
:func:`instlod.export.export_pack` / :func:`instlod.export.export_scene` (``docs/export.md``)."""
from __future__ import annotations

from pathlib import Path

import click

from instlod.cli import options


@click.command("export", cls=options.Command)
@click.argument("source", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The glTF to write: .glb (one file) or .gltf (with its .bin and PNG images beside it); "
                   "a missing folder is created.")
@click.option("--compress", is_flag=True, help="Geometry and instance data with EXT_meshopt_compression "
                                               "(meshoptimizer's codecs; engines need a meshopt decoder).")
@click.option("--instancing/--no-instancing", default=True, show_default=True,
              help="Scene: one EXT_mesh_gpu_instancing node per (pack, level), or one plain node per instance.")
@click.option("--width-px", type=click.IntRange(1, 1 << 15), default=1920, show_default=True,
              help="Pack: width of the reference view MSFT_screencoverage is derived for.")
@click.option("--height-px", type=click.IntRange(1, 1 << 15), default=1080, show_default=True,
              help="Pack: height of the reference view.")
@click.option("--fov-y-deg", type=click.FloatRange(0, 180, min_open=True, max_open=True), default=60.0,
              show_default=True, help="Pack: vertical field of view of the reference view, degrees.")
@click.option("--error-px", type=click.FloatRange(0, None, min_open=True), default=1.0, show_default=True,
              help="Pack: the pixel budget for the projected measured error (the runtime's error_px).")
@click.option("--imposter-px", type=click.FloatRange(0, None), default=16.0, show_default=True,
              help="Pack: the imposter takes over below this projected diameter, pixels (0: never).")
@options.limit
@options.as_json
@options.verbosity
def command(source, output, compress, instancing, width_px, height_px, fov_y_deg, error_px, imposter_px, limits,
            as_json, quiet, verbose):
    """Write a pack (.lodpack: MSFT_lod levels, screen coverage, the imposter) or a scene file (.json: its
    instances at the levels selected for its camera) as glTF 2.0."""
    from instlod.export import OUTPUT_SUFFIXES, Reference, export_pack, export_scene  # noqa: PLC0415

    rep = options.reporter(quiet, verbose)
    kind = source.suffix.lower()
    if kind not in (".lodpack", ".json"):
        raise click.UsageError(f"{source}: expected a pack (.lodpack) or a scene file (.json)")
    if output.suffix.lower() not in OUTPUT_SUFFIXES:
        raise click.UsageError(f"-o {output}: the output must end in .glb or .gltf")
    options.check_writable(output, "glTF")
    try:
        if kind == ".lodpack":
            ref = Reference(width_px=width_px, height_px=height_px, fov_y_deg=fov_y_deg, error_px=error_px,
                            imposter_px=imposter_px)
            figures = export_pack(source, output, reference=ref, compress=compress, step=rep.step, limits=limits)
        else:
            figures = export_scene(source, output, instancing=instancing, compress=compress, step=rep.step,
                                   limits=limits)
    finally:
        rep.close()
    rep.detail("files: " + ", ".join(figures["files"]))
    if as_json:
        options.emit_json(figures)
        return
    mb = figures["bytes"] / 1e6
    if kind == ".lodpack":
        lv = figures["levels"]  # the imposter quad (2 triangles) last when the pack has one
        click.echo(f"{output}: {len(lv)} levels ({' / '.join(str(n) for n in lv)} triangles), screen coverage "
                   f"{' / '.join(f'{c:.3g}' for c in figures['screen_coverage'])}, {mb:.2f} MB")
    else:
        per = figures["instances_per_level"]
        levels = ", ".join(f"LOD{i} {c}" for i, c in enumerate(per[:-1])) + f", imposter {per[-1]}"
        click.echo(f"{output}: {figures['instances']} instances ({levels}; culled {figures['culled']}), "
                   f"{figures['meshes']} meshes, {'instanced' if instancing else 'plain nodes'}, {mb:.2f} MB"
                   + (f"; plan misses {figures['plan_misses']}" if figures["plan_misses"] else ""))
