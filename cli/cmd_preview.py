"""``instlod preview PACK -o sheet.png``: a contact sheet of a pack, readable at a glance.

Row 1: every level rendered from the same view (orthographic, framed on the pack's bounding sphere,
simple headlight shading), labelled with its triangle count and measured error.  Row 2: the imposter
atlas (albedo, then the encoded normals, both over a checkerboard by their alpha), labelled with its convention.
Rendering goes through :mod:`instlod.bake.offscreen` (pyrender on OSMesa); text and the sheet are drawn
with pillow.
"""
from __future__ import annotations

import os
from pathlib import Path

import click
import numpy as np

from instlod.runtime.errors import InstlodError

#: The preview's view: azimuth about +Y from +Z toward +X, elevation above the horizon, degrees.
PREVIEW_AZIMUTH_DEG = 35.0
PREVIEW_ELEVATION_DEG = 20.0
_BACKGROUND = (236, 236, 236)
_INK = (20, 20, 20)


class PreviewOutputError(InstlodError, OSError):
    """The contact sheet cannot be written."""

    exit_code = 4


def level_data(pack, index: int):
    """(LevelData, list[MaterialData]) of level ``index`` of an opened pack (bake-side structures)."""
    from instlod.bake.mesh import LevelData, MaterialData  # noqa: PLC0415

    lv = pack.levels[index]
    data = LevelData(positions=np.asarray(lv.positions), indices=np.asarray(lv.indices),
                     normals=None if lv.normals is None else np.asarray(lv.normals),
                     uvs=None if lv.uvs is None else np.asarray(lv.uvs), groups=list(lv.groups))
    mats = [MaterialData(name=m.name, base_color_factor=tuple(m.base_color_factor), alpha_mode=m.alpha_mode,
                         alpha_cutoff=m.alpha_cutoff, double_sided=m.double_sided,
                         texture=None if m.texture_blob is None else np.asarray(m.base_color_texture))
            for m in pack.materials]
    return data, mats


def render_levels(pack, size: int) -> list[np.ndarray]:
    """Every level of ``pack`` as (size, size, 3) uint8 over the sheet background, same view."""
    from instlod.bake import offscreen  # noqa: PLC0415 (pyrender/OSMesa)
    from instlod.runtime.imposter import view_directions  # noqa: PLC0415

    view = view_directions([PREVIEW_ELEVATION_DEG], [PREVIEW_AZIMUTH_DEG])[0]
    radius = pack.radius if pack.radius > 0 else 1.0
    half = radius * 1.04
    distance = 3.0 * radius
    pose = offscreen.camera_pose(view, distance)
    out = []
    with offscreen.Renderer(size, size) as r:
        for i in range(len(pack.levels)):
            data, mats = level_data(pack, i)
            scene = offscreen.build_scene(data, mats, origin=pack.center)
            rgba, _ = r.render_ortho(scene, pose, half_width=half, half_height=half, znear=distance - 2 * radius,
                                     zfar=distance + 2 * radius, mode=offscreen.MODE_LIT)
            out.append(_over(rgba, np.array(_BACKGROUND, np.float64), premultiplied=True))
    return out


def _over(rgba: np.ndarray, background: np.ndarray, *, premultiplied: bool) -> np.ndarray:
    """Composite (H, W, 4) uint8 over a (3,) or (H, W, 3) background -> (H, W, 3) uint8."""
    a = rgba[..., 3:].astype(np.float64) / 255.0
    c = rgba[..., :3].astype(np.float64)
    if not premultiplied:
        c = c * a
    return np.clip(np.round(c + (1.0 - a) * background), 0, 255).astype(np.uint8)


def _checker(h: int, w: int, cell: int = 8) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    on = ((yy // cell + xx // cell) % 2).astype(bool)
    out = np.empty((h, w, 3), np.float64)
    out[on], out[~on] = (70.0, 78.0, 96.0), (46.0, 52.0, 66.0)  # dark blue-grey: light and dark both show
    return out


def imposter_images(pack) -> list[np.ndarray] | None:
    """[albedo over a checkerboard, encoded normals] (H, W, 3) uint8 atlases, or None."""
    imp = pack.imposter
    if imp is None:
        return None
    albedo = imp.albedo_atlas
    checker = _checker(*albedo.shape[:2])
    alb = _over(albedo, checker, premultiplied=False)
    normal = np.concatenate([imp.normal_atlas, albedo[..., 3:]], axis=-1)
    return [alb, _over(normal, checker, premultiplied=False)]


def compose_sheet(pack, level_images: list[np.ndarray], atlases: list[np.ndarray] | None):
    """The contact sheet as a PIL image."""
    from PIL import Image, ImageDraw, ImageFont  # noqa: PLC0415

    font = ImageFont.load_default(size=14)
    small = ImageFont.load_default(size=12)
    pad, label_h, title_h = 8, 40, 30
    size = level_images[0].shape[0]
    row1_w = pad + len(level_images) * (size + pad)
    atlas_w = 0 if atlases is None else max(a.shape[1] for a in atlases)
    width = max(row1_w, atlas_w + 2 * pad, 480)
    scale = 1.0
    if atlases is not None and atlas_w + 2 * pad > width:
        scale = (width - 2 * pad) / atlas_w
    atl = [] if atlases is None else [Image.fromarray(a).resize(
        (max(1, round(a.shape[1] * scale)), max(1, round(a.shape[0] * scale))), Image.NEAREST) for a in atlases]
    height = title_h + size + label_h + pad
    if atl:
        height += 22 + sum(a.height + pad for a in atl)
    sheet = Image.new("RGB", (width, height), _BACKGROUND)
    draw = ImageDraw.Draw(sheet)
    src = pack.source.get("name", "") if isinstance(pack.source, dict) else ""
    draw.text((pad, 7), f"{Path(pack.path).name}" + (f"  (from {src})" if src else "")
              + f"   radius {pack.radius:.4g}   view az {PREVIEW_AZIMUTH_DEG:g} el {PREVIEW_ELEVATION_DEG:g} deg",
              fill=_INK, font=font)
    y = title_h
    for i, (img, lv) in enumerate(zip(level_images, pack.levels)):
        x = pad + i * (size + pad)
        sheet.paste(Image.fromarray(img), (x, y))
        rel = lv.error_max / pack.radius if pack.radius > 0 else 0.0
        draw.text((x, y + size + 3), f"LOD{lv.index}  {lv.triangles:,} tris", fill=_INK, font=font)
        draw.text((x, y + size + 21), f"err max {lv.error_max:.3g} ({rel:.2%} r)", fill=_INK, font=small)
    y += size + label_h + pad
    if atl:
        imp = pack.imposter
        el = "/".join(f"{e:g}" for e in imp.elevations_deg)
        draw.text((pad, y), f"imposter: {imp.n_views} views ({len(imp.elevations_deg)} rows: elevation {el} deg; "
                            f"{len(imp.azimuths_deg)} columns: azimuth {imp.azimuths_deg[0]:g} + 45k deg), "
                            f"tile {imp.tile}, half-extent {imp.half_extent:.4g} - albedo, normals",
                  fill=_INK, font=small)
        y += 22
        for a in atl:
            sheet.paste(a, (pad, y))
            y += a.height + pad
    return sheet


@click.command("preview")
@click.argument("pack", type=click.Path(dir_okay=False, path_type=str))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=str),
              help="The contact sheet to write (PNG).")
@click.option("--size", default=256, show_default=True, type=click.IntRange(32, 2048),
              help="Pixels on a side of each level's render.")
def command(pack: str, output: str, size: int):
    """Render a contact sheet of PACK: every level from one view with its triangle count and error,
    and the imposter atlas."""
    from instlod.cli.main import require_bake_extra  # noqa: PLC0415
    from instlod.runtime.pack import load_pack  # noqa: PLC0415

    require_bake_extra("preview")
    p = load_pack(pack)
    images = render_levels(p, size)
    sheet = compose_sheet(p, images, imposter_images(p))
    out = Path(output)
    tmp = out.with_name(out.name + f".tmp-{os.getpid()}")
    try:
        sheet.save(tmp, format="PNG")
        os.replace(tmp, out)
    except OSError as err:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise PreviewOutputError(f"{out}: cannot write the contact sheet ({err.strerror or err})") from err
    click.echo(f"{out}: {sheet.width}x{sheet.height}, {len(p.levels)} levels"
               + ("" if p.imposter is None else f", imposter {p.imposter.n_views} views"))
