"""``instlod bake``: source mesh(es) -> .lodpack; the work is :func:`instlod.bake.pipeline.bake_file`
(one input, ``-o x.lodpack``) or :func:`instlod.bake.batch.run_batch` (several inputs, a folder, or
``-o OUT/``)."""
from __future__ import annotations

import os
import sys
from pathlib import Path

import click

from instlod.cli import options


class Ratios(click.ParamType):
    """``0.5,0.25,0.1``: strictly decreasing fractions of LOD0's triangles, each in (0, 1); ``""`` for
    LOD0 alone."""

    name = "R1,R2,..."

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        try:
            ratios = tuple(float(x) for x in str(value).split(",") if x.strip())
        except ValueError:
            self.fail(f"expected comma-separated numbers such as 0.5,0.1, not {value!r}", param, ctx)
        if any(not 0.0 < r < 1.0 for r in ratios):
            self.fail(f"each ratio must be a fraction of LOD0's triangles in (0, 1), not {value!r}", param, ctx)
        if any(b >= a for a, b in zip(ratios, ratios[1:])):
            self.fail(f"ratios must be strictly decreasing, not {value!r}", param, ctx)
        return ratios


def _memory(ctx, param, value):
    """``--max-memory``: bytes (``8GiB``, ``512MiB``, ``4000000000``), or 0 for no limit."""
    if value is None or str(value).strip() == "0":
        return None if value is None else 0
    from instlod.runtime.limits import parse_size  # noqa: PLC0415

    try:
        return parse_size(value)
    except ValueError as err:
        raise click.BadParameter(str(err), ctx=ctx, param=param) from None


def _is_folder_output(output: str | None) -> bool:
    return output is not None and (output.endswith(("/", os.sep)) or Path(output).is_dir())


@click.command("bake", cls=options.Command)
@click.argument("inputs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", type=str, default=None, metavar="PATH",
              help="Output .lodpack (one input) or folder (several inputs, a folder, or a path ending in /; "
                   "created if needed). Default: <input stem>.lodpack in the current folder.")
@click.option("--ratios", type=Ratios(), default=None,
              help="Triangle fractions of LOD0 for LOD1, LOD2... [default: 0.5,0.1]. With --error-max-rel: "
                   "these levels, stopping before the first whose error exceeds it.")
@click.option("--error-max-rel", type=click.FloatRange(0, 10, min_open=True, max_open=True), default=None,
              help="Keep every level's measured error within this fraction of the bounding-sphere radius "
                   "(e.g. 0.01 = 1 %). Alone: halve the triangles per level while it holds.")
@click.option("--imposter/--no-imposter", default=True, show_default=True, help="Bake the imposter atlas (views: --imposter-layout).")
@click.option("--imposter-tile-px", type=click.IntRange(8, 2048), default=128, show_default=True,
              help="Imposter tile size, texels a side.")
@click.option("--imposter-layout", type=click.Choice(["default", "dense"]), default="default", show_default=True,
              help="Imposter views: default (2 elevations x 8 azimuths, 16 views) or dense (4 x 16 = 64 views: "
                   "closer to LOD0 between views, 4x the atlas bytes and the imposter's bake time; tiles up "
                   "to 1024). See docs/imposters.md.")
@click.option("--imposter-calibration/--no-imposter-calibration", "imposter_calibrate", default=True,
              show_default=True, help="Fit the imposter's relief slabs so that it covers what LOD0 covers "
                                      "between its views (needs the compiled tracer; docs/imposters.md).")
@click.option("--error-samples", "hausdorff_samples", type=click.IntRange(min=1), default=30_000,
              show_default=True, help="Face samples each way for the measured Hausdorff error.")
@click.option("--reunwrap", type=click.Choice(["auto", "always", "never"]), default="auto", show_default=True,
              help="Re-unwrap reduced levels with xatlas and bake LOD0's colour onto them: where their UVs "
                   "are unusable (auto), always, or never.")
@click.option("--hull", is_flag=True, help="Add a convex-hull far level (colour baked from LOD0).")
@click.option("--baked-texture-px", type=click.IntRange(16, 8192), default=512, show_default=True,
              help="Texture size for re-unwrapped levels, texels a side.")
@click.option("--geometry", type=click.Choice(["quantized", "lossless", "raw"]), default="quantized",
              show_default=True,
              help="How level geometry is stored: snapped to 16-bit grids (before the error is measured) and "
                   "meshopt-encoded (quantized), meshopt-encoded floats (lossless), both format 1.4, or plain "
                   "arrays (raw, readable by older 1.x readers).")
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=None,
              help="Worker processes for a batch [default: the cores].")
@click.option("--force", is_flag=True, help="Bake even when the content cache says the pack is current "
                                            "(or that the asset failed with the same content).")
@click.option("--scheduler", default=None, help="Run the batch on a Dask cluster, e.g. tcp://HOST:PORT.")
@click.option("--timeout", "timeout_s", type=click.FloatRange(min=0), default=3600.0, show_default=True,
              metavar="SECONDS", help="A batch stops a bake that runs longer than this (it fails alone); 0: no limit.")
@click.option("--max-memory", callback=_memory, default=None, metavar="BYTES",
              help="Address space of each bake process of a batch, e.g. 8GiB (past it the bake fails alone); "
                   "0: no limit [default: the machine's memory divided by -j, at least 4GiB].")
@click.option("--for-scene", "for_scene", type=click.Path(dir_okay=False, path_type=Path), default=None,
              metavar="SCENE.json",
              help="Bake scene-aware: only what SCENE's camera (and its camera_path / camera_region) can "
                   "select (see instlod plan). Without -o, each pack goes where the scene expects it.")
@options.limit
@options.as_json
@options.verbosity
def command(inputs, output, ratios, error_max_rel, imposter, imposter_tile_px, imposter_layout, imposter_calibrate,
            hausdorff_samples,
            reunwrap, hull, baked_texture_px, geometry, jobs, force, scheduler, timeout_s, max_memory, for_scene, limits, as_json,
            quiet, verbose):
    """Bake mesh files (glTF .glb/.gltf, OBJ, PLY, STL) into LOD packs with measured error."""
    rep = options.reporter(quiet, verbose)
    spec = None
    if for_scene is not None:
        from instlod.runtime.scenefile import read_scene_file  # noqa: PLC0415

        spec = read_scene_file(for_scene, open_packs=False)  # a bad scene: one line, exit 4, nothing written
    scene_outputs = spec is not None and output is None
    batch = len(inputs) > 1 or any(p.is_dir() for p in inputs) or _is_folder_output(output) or scene_outputs
    if batch and output is None and not scene_outputs:
        raise click.UsageError("several inputs or a folder need -o OUT/ (the folder for the packs)")
    if batch and output is not None and not _is_folder_output(output) and (output.endswith(".lodpack") or Path(output).exists()):
        what = f"{len(inputs)} inputs need" if len(inputs) > 1 else f"the folder {inputs[0]} needs"
        raise click.UsageError(f"-o {output}: {what} an output folder (such as out/), not a file")
    if not batch and output is not None and not output.endswith(".lodpack"):
        raise click.UsageError(f"-o {output}: the output of a bake must end in .lodpack (or be a folder "
                               f"ending in /)")

    from instlod.cli.main import require_bake_extra  # noqa: PLC0415

    require_bake_extra("bake")
    from instlod.bake.pipeline import BakeSettings, bake_file  # noqa: PLC0415

    settings = BakeSettings(ratios=ratios, error_max_rel=error_max_rel, imposter=imposter,
                            imposter_tile_px=imposter_tile_px, imposter_layout=imposter_layout,
                            imposter_calibrate=imposter_calibrate, hausdorff_samples=hausdorff_samples,
                            reunwrap=reunwrap, hull=hull, baked_texture_px=baked_texture_px, geometry=geometry)
    if batch:
        from instlod.bake.batch import run_batch, scene_output_folder  # noqa: PLC0415

        from instlod.cli.progress import printable  # noqa: PLC0415

        out_dir = scene_output_folder(spec) if scene_outputs else Path(output)
        # A folder to create is checked now; an existing one only once something needs baking (a
        # read-only folder whose assets are all cached is fine).
        if not out_dir.exists():
            options.check_writable(out_dir, "folder")
        result = run_batch(list(inputs), out_dir, settings, jobs=jobs, force=force, scheduler=scheduler,
                           progress=rep.verbosity >= 0, verbose=rep.verbosity >= 1,
                           echo=lambda s: click.echo(printable(s, newlines=True), err=True),
                           timeout_s=timeout_s or None, max_memory=max_memory, limits=limits,
                           scene=spec, scene_outputs=scene_outputs)
        if result.skipped:
            rep.note(f"{spec.path} names no pack made from {', '.join(result.skipped)}: not baked")
        if as_json:
            options.emit_json(result.to_json())
        else:
            click.echo(printable(result.table(), newlines=True))
        sys.exit(result.exit_code)

    src = inputs[0]
    out = Path(output) if output is not None else Path.cwd() / (src.stem + ".lodpack")
    plan = None
    if spec is not None:
        from instlod.runtime.plan import match_pack, plan_requests, scene_reference  # noqa: PLC0415

        name = match_pack(spec, src, out)
        if name is None:
            packs = ", ".join(f"{n} ({p})" for n, p in spec.pack_paths.items())
            raise click.UsageError(f"-o {out}: not a pack of {spec.path}, and no pack there is named after "
                                   f"{src.name} (its packs: {packs})")
        plan = plan_requests(spec, names={name})[name]
        plan.scene = scene_reference(spec.path, out)
    options.check_writable(out, "pack")
    try:
        summary = bake_file(src, out, settings, progress=rep.stage, step=rep.step, limits=limits,
                            **({} if plan is None else {"plan": plan}))
    finally:
        rep.close()
    if rep.verbosity >= 1:
        h = summary["hygiene"]
        rep.detail("hygiene: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in h.items()))
    for w in summary["warnings"]:
        rep.warn(w)
    if as_json:
        options.emit_json(summary)
    else:
        from instlod.cli.progress import printable  # noqa: PLC0415

        click.echo(printable(f"{out}: {len(summary['levels'])} levels "
                             f"({' / '.join(str(lv['triangles']) for lv in summary['levels'])} triangles), "
                             f"{summary['bytes'] / 1e6:.2f} MB in {summary['seconds']['total']:.2f} s"))
        if summary.get("partial") is not None:
            from instlod.runtime.pack import held_text  # noqa: PLC0415

            p = summary["partial"]
            click.echo(printable(f"  partial: for {p['pack']} of {p['scene']}, "
                                 f"holds {held_text(p['levels_held'], summary['imposter'])}"))
