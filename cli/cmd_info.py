"""``instlod info PACK [--json]``: what a pack holds, read from its manifest alone."""
from __future__ import annotations

import click

from instlod.cli import options


@click.command("info", cls=options.Command)
@click.argument("pack", type=click.Path(dir_okay=False, path_type=str))
@options.limit
@options.as_json
def command(pack: str, limits, as_json: bool):
    """Show a pack's format, bounds, levels (triangles, measured error), bytes per part and imposter."""
    from instlod.cli.progress import printable  # noqa: PLC0415
    from instlod.runtime.pack import load_pack  # noqa: PLC0415

    info = load_pack(pack, limits=limits).info()
    if as_json:
        options.emit_json(info)
        return
    b = info["bounds"]
    # Manifest strings are untrusted: printable() shows control characters as escapes.
    click.echo(printable(f"{info['path']}: {info['format']} {info['version']}, {info['file_bytes'] / 1e6:.2f} MB, "
                         f"from {info['source'].get('name', '?')} ({info['generator']})"))
    click.echo(f"bounds: centre ({', '.join(f'{x:.4g}' for x in b['center'])}), radius {b['radius']:.4g}; "
               f"up {info['up_axis']}; {len(info['materials'])} materials")
    click.echo(f"{'level':>5} {'triangles':>10} {'vertices':>10} {'error_max':>11} {'error_rms':>11} "
               f"{'max/radius':>10} {'cover/radius':>12} {'area':>6} {'tris (asked)':>14}  uvs")
    partial = info["partial"]
    held = None if partial is None else set(partial["levels_held"])
    for lv in info["levels"]:
        asked = "(-)" if lv["ratio"] is None else f"({lv['ratio']:.0%})"
        click.echo(f"{lv['index']:>5} {lv['triangles']:>10} {lv['vertices']:>10} {lv['error_max']:>11.4g} "
                   f"{lv['error_rms']:>11.4g} {lv['error_max_rel']:>10.2%} "
                   f"{format(lv['coverage_loss_rel'], '.2%') if lv['coverage_recorded'] else '-':>12} "
                   f"{lv['area_ratio']:>6.1%} "
                   f"{lv['ratio_achieved']:>7.1%} {asked:<6}  {lv['uv_source']}"
                   + ("" if held is None or lv["index"] in held else "  (not held)"))
    click.echo(f"{'part':<9} {'bytes':>12} {'decoded':>12}  encoding")
    for name, part in info["parts"].items():
        click.echo(f"{name:<9} {part['bytes']:>12,} {part['decoded_bytes']:>12,}  {', '.join(part['encodings']) or '-'}")
    imp = info["imposter"]
    if imp is None:
        click.echo("imposter: none")
    else:
        brief = {k: imp[k] for k in ("tile", "elevations_deg", "azimuths_deg") if k in imp}
        brief["half_extent"] = f"{imp['half_extent']:.4g}"
        for key in ("slab_scale", "alpha_scale"):  # formats 1.5, 1.6: the bake's calibration (docs/imposters.md)
            if key in imp:
                sl = imp[key]
                brief[key] = (f"{sl:.3g}" if not isinstance(sl, dict) else
                              " ".join(f"{s:.3g}@{e:g}deg" for e, s in zip(sl["elevations_deg"], sl["scale"])))
        click.echo(f"imposter: {len(imp.get('alpha_bounds', [])) or 16} views, "
                   + ", ".join(f"{k} {v}" for k, v in brief.items()))
    if partial is not None:
        from instlod.runtime.pack import held_text  # noqa: PLC0415

        click.echo(f"partial: baked for pack {partial['pack']!r} of {partial['scene']} (sha256 "
                   f"{partial['scene_sha256'][:12]}...); holds {held_text(partial['levels_held'], imp is not None)}")
