"""``instlod bake``: source mesh(es) -> .lodpack; the work is :func:`instlod.bake.pipeline.bake_file`."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from instlod.runtime.errors import InputError


def _ratios(ctx, param, value):
    if value is None:
        return None
    try:
        return tuple(float(x) for x in value.split(",") if x.strip())
    except ValueError:
        raise click.BadParameter(f"expected comma-separated numbers such as 0.5,0.1, not {value!r}") from None


@click.command("bake")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("-o", "--output", type=click.Path(path_type=Path), default=None,
              help="Output .lodpack (one input) or folder (several inputs, a folder, or a path ending in /). "
                   "Default: <input stem>.lodpack in the current folder.")
@click.option("--ratios", callback=_ratios, default=None,
              help="Triangle fractions of LOD0 for LOD1, LOD2... [default: 0.5,0.1]")
@click.option("--error-max-rel", type=float, default=None,
              help="Instead of --ratios: halve the triangles per level while the measured error stays "
                   "within this fraction of the bounding-sphere radius (e.g. 0.01 = 1 %).")
@click.option("--imposter/--no-imposter", default=True, show_default=True, help="Bake the 8x2-view imposter atlas.")
@click.option("--imposter-tile-px", type=int, default=128, show_default=True, help="Imposter tile size, texels a side.")
@click.option("--error-samples", "hausdorff_samples", type=int, default=30_000, show_default=True,
              help="Face samples each way for the measured Hausdorff error.")
@click.option("--reunwrap", type=click.Choice(["auto", "always", "never"]), default="auto", show_default=True,
              help="Re-unwrap reduced levels with xatlas and bake LOD0's colour onto them: where their UVs "
                   "are unusable (auto), always, or never.")
@click.option("--hull", is_flag=True, help="Add a convex-hull far level (colour baked from LOD0).")
@click.option("--baked-texture-px", type=int, default=512, show_default=True,
              help="Texture size for re-unwrapped levels, texels a side.")
@click.option("-j", "--jobs", type=int, default=None, help="Worker processes for a batch [default: the cores].")
@click.option("--force", is_flag=True, help="Bake even when the content cache says the pack is current.")
@click.option("--scheduler", default=None, help="Run the batch on a Dask cluster, e.g. tcp://HOST:PORT.")
@click.option("--json", "as_json", is_flag=True, help="Print a machine-readable summary on stdout.")
@click.option("-q", "--quiet", is_flag=True, help="No progress lines.")
def command(inputs, output, ratios, error_max_rel, imposter, imposter_tile_px, hausdorff_samples, reunwrap, hull,
            baked_texture_px, jobs, force, scheduler, as_json, quiet):
    """Bake mesh files (glTF .glb/.gltf, OBJ, PLY, STL) into LOD packs with measured error."""
    from instlod.cli.main import require_bake_extra  # noqa: PLC0415

    require_bake_extra("bake")
    from instlod.bake.pipeline import BakeSettings, bake_file  # noqa: PLC0415

    kwargs = dict(error_max_rel=error_max_rel, imposter=imposter, imposter_tile_px=imposter_tile_px,
                  hausdorff_samples=hausdorff_samples, reunwrap=reunwrap, hull=hull,
                  baked_texture_px=baked_texture_px)
    if ratios is not None:
        kwargs["ratios"] = ratios
    settings = BakeSettings(**kwargs)
    batch = (len(inputs) > 1 or any(p.is_dir() for p in inputs)
             or (output is not None and (str(output).endswith(("/", "\\")) or output.is_dir())))
    if batch:
        from instlod.bake.batch import run_batch  # noqa: PLC0415

        if output is None:
            raise InputError("several inputs or a folder need -o OUT/ (the folder for the packs)")
        result = run_batch(list(inputs), output, settings, jobs=jobs, force=force, scheduler=scheduler,
                           progress=not quiet, echo=lambda s: click.echo(s, err=True))
        if as_json:
            click.echo(json.dumps(result.to_json(), indent=2, sort_keys=True))
        else:
            click.echo(result.table(), err=False)
        sys.exit(result.exit_code)

    src = inputs[0]
    out = output if output is not None else Path.cwd() / (src.stem + ".lodpack")
    if out.suffix != ".lodpack":
        raise InputError(f"{out}: the output of a bake must end in .lodpack (or be a folder ending in /)")

    def progress(stage, seconds, detail):
        if not quiet and not as_json:
            click.echo(f"  {stage:<9} {seconds:7.2f} s  {detail}", err=True)
    summary = bake_file(src, out, settings, progress=progress)
    if as_json:
        click.echo(json.dumps(summary, indent=2, sort_keys=True))
    else:
        for w in summary["warnings"]:
            click.echo(f"  warning: {w}", err=True)
        click.echo(f"{out}: {len(summary['levels'])} levels "
                   f"({' / '.join(str(lv['triangles']) for lv in summary['levels'])} triangles), "
                   f"{summary['bytes'] / 1e6:.2f} MB in {summary['seconds']['total']:.2f} s")
