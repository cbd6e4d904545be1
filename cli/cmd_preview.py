"""``instlod preview PACK -o sheet.png``: a contact sheet of a pack, readable at a glance.

Row 1: every level rendered from the same view (orthographic, framed on the pack's bounding sphere,
simple headlight shading), labelled with its triangle count and measured error.  Row 2: the imposter
atlas (albedo, then the encoded normals, both over a checkerboard by their alpha), labelled with its convention.
Rendering goes through :mod:`instlod.bake.offscreen` (pyrender on OSMesa); text and the sheet are drawn
with pillow.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import click
import numpy as np

from instlod.cli import options
from instlod.runtime.errors import OutputError, os_reason

#: The preview's view: azimuth about +Y from +Z toward +X, elevation above the horizon, degrees.
PREVIEW_AZIMUTH_DEG = 35.0
PREVIEW_ELEVATION_DEG = 20.0
_BACKGROUND = (236, 236, 236)
_INK = (20, 20, 20)


#: The view the sheet's take-over sizes refer to: an image this many pixels high with this vertical
#: field of view, and the runtime's default budgets (``LodSettings()``: 1 px error, 16 px imposters).
REFERENCE_HEIGHT_PX = 1080
REFERENCE_FOV_Y_DEG = 60.0


def takeover_px(pack, *, error_px: float | None = None, imposter_px: float | None = None,
                height_px: int = REFERENCE_HEIGHT_PX, fov_y_deg: float = REFERENCE_FOV_Y_DEG) -> list:
    """For each mesh level, then the imposter: the on-screen size below which it takes over, as the
    projected diameter of the pack's bounding sphere in pixels, by the runtime's own selection rule
    (:func:`instlod.runtime.lod.select_levels`, perspective, scale 1, no hysteresis).

    Level ``l`` is chosen once the instance is far enough that LOD ``l``'s measured error projects to at
    most ``error_px``: at ``d = r + k e_l / error_px`` (``k`` the focal length in pixels, errors made
    monotone as the runtime does), where the sphere spans ``2 r k / d`` pixels.  Entries: a float
    (pixels; ``inf`` for LOD0 and for a level with zero error), or None for a level that is never chosen
    (a coarser level is as accurate, or the imposter takes over first).  The imposter entry is
    ``imposter_px`` (None without an imposter).  Defaults: ``LodSettings()``'s budgets.
    """
    from instlod.runtime.lod import LodSettings, focal_px, monotone_boundaries  # noqa: PLC0415

    defaults = LodSettings()
    error_px = defaults.error_px if error_px is None else error_px
    imposter_px = defaults.imposter_px if imposter_px is None else imposter_px
    r = pack.radius
    k = focal_px(height_px, fov_y_deg)
    bounds = monotone_boundaries(np.array([lv.error_max for lv in pack.levels]), error_px)
    imp = imposter_px if pack.imposter is not None and imposter_px > 0 and r > 0 else None
    out: list = [math.inf]
    for i, b in enumerate(bounds, start=1):
        later = bounds[i] if i < len(bounds) else math.inf
        size = math.inf if b <= 0 or r <= 0 else 2.0 * r * k / (r + k * b)
        out.append(None if later <= b or (imp is not None and size <= imp) else size)
    return out + [imp]


def takeover_label(size) -> str:
    if size is None:
        return "never chosen"
    if math.isinf(size):
        return "from any size"
    return f"below {size:,.0f} px"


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
            if not pack.levels[i].held:  # a partial pack: nothing to draw, the background with a label
                out.append(np.broadcast_to(np.array(_BACKGROUND, np.uint8), (size, size, 3)).copy())
                continue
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

    from instlod.runtime.lod import LodSettings  # noqa: PLC0415

    font = ImageFont.load_default(size=14)
    small = ImageFont.load_default(size=12)
    pad, label_h, title_h = 8, 76, 30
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
    takeover = takeover_px(pack)
    for i, (img, lv) in enumerate(zip(level_images, pack.levels)):
        x = pad + i * (size + pad)
        sheet.paste(Image.fromarray(img), (x, y))
        rel = lv.error_max / pack.radius if pack.radius > 0 else 0.0
        if not lv.held:
            draw.text((x + 8, y + size // 2 - 8), "not held (partial pack)", fill=_INK, font=small)
        draw.text((x, y + size + 3), f"LOD{lv.index}  {lv.triangles:,} tris", fill=_INK, font=font)
        draw.text((x, y + size + 21), f"err max {lv.error_max:.3g} ({rel:.2%} r)", fill=_INK, font=small)
        if i == 0:
            nxt = next((t for t in takeover[1:] if t is not None), None)
            when = "at every size" if nxt is None else ("never chosen" if math.isinf(nxt) else
                                                         f"above {nxt:,.0f} px")
        else:
            when = takeover_label(takeover[i])
        draw.text((x, y + size + 37), f"on screen: {when}", fill=_INK, font=small)
    draw.text((pad, y + size + 57), f"on screen: the bounding sphere's projected diameter at which a level is "
                                    f"chosen ({LodSettings().error_px:g} px error budget, imposter below "
                                    f"{LodSettings().imposter_px:g} px; {REFERENCE_HEIGHT_PX} px high, "
                                    f"{REFERENCE_FOV_Y_DEG:g} deg view)", fill=_INK, font=small)
    y += size + label_h + pad
    if atl:
        imp = pack.imposter
        el = "/".join(f"{e:g}" for e in imp.elevations_deg)
        draw.text((pad, y), f"imposter: {imp.n_views} views ({len(imp.elevations_deg)} rows: elevation {el} deg; "
                            f"{len(imp.azimuths_deg)} columns: azimuth {imp.azimuths_deg[0]:g} + 45k deg), "
                            f"tile {imp.tile}, half-extent {imp.half_extent:.4g} - albedo, normals; "
                            f"on screen: {takeover_label(takeover[-1])}",
                  fill=_INK, font=small)
        y += 22
        for a in atl:
            sheet.paste(a, (pad, y))
            y += a.height + pad
    return sheet


@click.command("preview", cls=options.Command)
@click.argument("pack", type=click.Path(dir_okay=False, path_type=str))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=str),
              help="The contact sheet to write (PNG).")
@click.option("--size", default=256, show_default=True, type=click.IntRange(32, 2048),
              help="Pixels on a side of each level's render.")
@options.limit
@options.verbosity
def command(pack: str, output: str, size: int, limits, quiet: bool, verbose: int):
    """Render a contact sheet of PACK: every level from one view with its triangle count, error and the
    on-screen size at which it takes over, and the imposter atlas."""
    import time  # noqa: PLC0415

    from instlod.cli.main import require_bake_extra  # noqa: PLC0415
    from instlod.runtime.pack import load_pack  # noqa: PLC0415

    rep = options.reporter(quiet, verbose)
    require_bake_extra("preview")
    out = Path(output)
    options.check_writable(out, "contact sheet")
    p = load_pack(pack, limits=limits)
    t = time.perf_counter()
    images = render_levels(p, size)
    rep.detail(f"rendered {len(images)} levels at {size} px in {time.perf_counter() - t:.2f} s")
    sheet = compose_sheet(p, images, imposter_images(p))
    tmp = out.with_name(out.name + f".tmp-{os.getpid()}")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        sheet.save(tmp, format="PNG")
        os.replace(tmp, out)
    except OSError as err:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise OutputError(f"{out}: cannot write the contact sheet ({os_reason(err)})") from err
    click.echo(f"{out}: {sheet.width}x{sheet.height}, {len(p.levels)} levels"
               + ("" if p.imposter is None else f", imposter {p.imposter.n_views} views"))
