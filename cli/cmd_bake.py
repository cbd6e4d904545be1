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
@click.option("--imposter/--no-imposter", default=True, show_default=True, help="Bake the 8x2-view imposter atlas.")
@click.option("--imposter-tile-px", type=click.IntRange(8, 2048), default=128, show_default=True,
              help="Imposter tile size, texels a side.")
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
                   "meshopt-encoded (quantized), meshopt-encoded floats (lossless), or plain arrays (raw, "
                   "format 1.1).")
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=None,
              help="Worker processes for a batch [default: the cores].")
@click.option("--force", is_flag=True, help="Bake even when the content cache says the pack is current "
                                            "(or that the asset failed with the same content).")
@click.option("--scheduler", default=None, help="Run the batch on a Dask cluster, e.g. tcp://HOST:PORT.")
@options.as_json
@options.verbosity
def command(inputs, output, ratios, error_max_rel, imposter, imposter_tile_px, hausdorff_samples, reunwrap, hull,
            baked_texture_px, geometry, jobs, force, scheduler, as_json, quiet, verbose):
    """Bake mesh files (glTF .glb/.gltf, OBJ, PLY, STL) into LOD packs with measured error."""
    rep = options.reporter(quiet, verbose)
    batch = len(inputs) > 1 or any(p.is_dir() for p in inputs) or _is_folder_output(output)
    if batch and output is None:
        raise click.UsageError("several inputs or a folder need -o OUT/ (the folder for the packs)")
    if batch and not _is_folder_output(output) and (output.endswith(".lodpack") or Path(output).exists()):
        what = f"{len(inputs)} inputs need" if len(inputs) > 1 else f"the folder {inputs[0]} needs"
        raise click.UsageError(f"-o {output}: {what} an output folder (such as out/), not a file")
    if not batch and output is not None and not output.endswith(".lodpack"):
        raise click.UsageError(f"-o {output}: the output of a bake must end in .lodpack (or be a folder "
                               f"ending in /)")

    from instlod.cli.main import require_bake_extra  # noqa: PLC0415

    require_bake_extra("bake")
    from instlod.bake.pipeline import BakeSettings, bake_file  # noqa: PLC0415

    settings = BakeSettings(ratios=ratios, error_max_rel=error_max_rel, imposter=imposter,
                            imposter_tile_px=imposter_tile_px, hausdorff_samples=hausdorff_samples,
                            reunwrap=reunwrap, hull=hull, baked_texture_px=baked_texture_px, geometry=geometry)
    if batch:
        from instlod.bake.batch import run_batch  # noqa: PLC0415

        out_dir = Path(output)
        options.check_writable(out_dir, "folder")
        result = run_batch(list(inputs), out_dir, settings, jobs=jobs, force=force, scheduler=scheduler,
                           progress=rep.verbosity >= 0, verbose=rep.verbosity >= 1,
                           echo=lambda s: click.echo(s, err=True))
        if as_json:
            options.emit_json(result.to_json())
        else:
            click.echo(result.table())
        sys.exit(result.exit_code)

    src = inputs[0]
    out = Path(output) if output is not None else Path.cwd() / (src.stem + ".lodpack")
    options.check_writable(out, "pack")
    try:
        summary = bake_file(src, out, settings, progress=rep.stage, step=rep.step)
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
        click.echo(f"{out}: {len(summary['levels'])} levels "
                   f"({' / '.join(str(lv['triangles']) for lv in summary['levels'])} triangles), "
                   f"{summary['bytes'] / 1e6:.2f} MB in {summary['seconds']['total']:.2f} s")
