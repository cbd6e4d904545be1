"""``instlod bench SCENE.json``: what each LOD setting buys and costs on your scene (docs/tradeoff.md).

The command turns flags into :func:`instlod.harness.report.run_bench`'s arguments and prints or writes
what it returns; the measuring is the harness's.
"""
from __future__ import annotations

import math

import click

from instlod.cli import options

DEFAULT_BUDGETS = "0,0.5,1,2,4,8"
DEFAULT_IMPOSTERS = "0,8,16,32"


def _floats(ctx, param, value):
    if value is None:
        return None
    try:
        out = [float(x) for x in str(value).split(",") if x.strip() != ""]
    except ValueError:
        raise click.BadParameter(f"must be comma-separated numbers, not {value!r}") from None
    if not out or any(not (math.isfinite(x) and x >= 0) for x in out):
        raise click.BadParameter(f"must be finite numbers >= 0, not {value!r}")
    return sorted(set(out))


def _fractions(ctx, param, value):
    out = _floats(ctx, param, value)
    if out is not None and any(x >= 1 for x in out):
        raise click.BadParameter(f"must be fractions in [0, 1), not {value!r}")
    return out


@click.command("bench")
@click.argument("scene_file", type=click.Path(dir_okay=False, path_type=str))
@click.option("--budgets", default=DEFAULT_BUDGETS, callback=_floats, show_default=True,
              help="Pixel error budgets (error_px); 0 = LOD0 everywhere, the reference (always run).")
@click.option("--imposter-px", "imposters", default=DEFAULT_IMPOSTERS, callback=_floats, show_default=True,
              help="Imposter sizes: imposter below this projected diameter, pixels (0 = never).")
@click.option("--hysteresis", "hysteresis", default=None, callback=_fractions,
              help="Hysteresis fractions to try (default: the scene file's, else 0.1).")
@click.option("--width", type=click.IntRange(1, 1 << 15), default=320, show_default=True,
              help="Image width of every frame, pixels (the scene camera's lens is kept).")
@click.option("--height", type=click.IntRange(1, 1 << 15), default=180, show_default=True,
              help="Image height, pixels (the budgets are pixels of this image).")
@click.option("--samples", type=click.IntRange(16, 1024), default=16, show_default=True,
              help="Stratified samples per pixel of the accuracy renders (at least 16).")
@click.option("--frames", type=click.IntRange(1, 1000), default=8, show_default=True,
              help="Frames of the camera path (the first is the scene file's camera).")
@click.option("--accuracy-frames", type=click.IntRange(1, 1000), default=3, show_default=True,
              help="Frames of the path, evenly spread (first and last included), rendered for accuracy.")
@click.option("--step", type=click.FloatRange(0, None), default=None,
              help="World units the camera moves forward a frame (default: 1/400 of the horizontal "
                   "diagonal of the instances' positions).")
@click.option("--yaw-deg", type=float, default=0.5, show_default=True,
              help="Degrees the camera turns (counter-clockwise from above) a frame.")
@options.threads
@options.arrangement
@click.option("--peers", is_flag=True, help="Also run the trimesh (flattened) and Mitsuba 3 (instanced) "
                                        "peers at full detail; skipped with a note if not installed.")
@click.option("--isolate/--no-isolate", default=True, show_default=True,
              help="Measure each setting in a fresh process (honest first frame and peak memory).")
@click.option("-o", "--output", "out_dir", type=click.Path(file_okay=False, path_type=str), default=None,
              help="Folder for tradeoff.md, tradeoff.json, tradeoff.png (the plot) and run.json.")
@options.as_json
@options.verbosity
def command(scene_file, budgets, imposters, hysteresis, width, height, samples, frames, accuracy_frames,
            step, yaw_deg, threads, arrangement, peers, isolate, out_dir, as_json, quiet, verbose):
    """Measure the accuracy/cost trade of LOD settings on SCENE_FILE along a short camera path."""
    from instlod.harness import report  # noqa: PLC0415
    from instlod.runtime.errors import OutputError, os_reason  # noqa: PLC0415

    rep = options.reporter(quiet, verbose)
    if out_dir:
        options.check_writable(out_dir, "folder")  # before minutes of measuring, not after
    try:
        rows, meta = report.run_bench(scene_file, budgets=budgets, imposters=imposters, hysteresis=hysteresis,
                                      width=width, height=height, samples=samples, frames=frames,
                                      accuracy_frames=accuracy_frames, step=step, yaw_deg=yaw_deg,
                                      threads=threads, arrangement=arrangement, peers=peers, isolate=isolate,
                                      say=rep.info, detail=rep.detail, progress_step=rep.step)
    finally:
        rep.close()
    for w in meta.get("warnings", []):  # a row whose coverage is off by more than 3 %: say so, -q too
        rep.warn(f"{scene_file}: {w}")
    if out_dir:
        try:
            written, notes = report.write_outputs(rows, meta, out_dir)
        except OSError as err:
            raise OutputError(f"{out_dir}: cannot write the report ({os_reason(err)})") from err
        for n in notes:
            rep.note(n)
        rep.info("wrote " + ", ".join(str(p) for p in written))
    if as_json:
        options.emit_json({"rows": report.jsonable(rows), "run": report.jsonable(meta)})
    else:
        click.echo(report.markdown(rows, meta))
