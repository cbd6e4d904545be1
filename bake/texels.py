"""Texel dilation: fill the texels no surface covers from those it does, so that bilinear filtering and
mipmaps never pull in a background value.  One implementation for the imposter atlas
(:mod:`instlod.bake.atlas`) and the colour textures baked onto re-unwrapped levels
(:mod:`instlod.bake.appearance`).
"""
from __future__ import annotations

import numpy as np


def dilate(values: np.ndarray, filled: np.ndarray, *, rings: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Fill every unfilled texel of each tile from the filled ones: exact rings first, then pull-push.

    values : (V, T, T, C) float; filled : (V, T, T) bool.  Tiles are independent.

    1. ``rings`` passes of ring dilation: every unfilled texel touching (8-neighbourhood) a filled one
       gets the mean of those neighbours and becomes filled.  So a transparent texel next to an opaque
       one carries the opaque colour and bilinear filtering (and the first mip levels) never reach a
       background value.
    2. The texels still unfilled take the value of a pull-push pyramid (the mean of the filled texels
       of the smallest enclosing 2^k block that has any, upsampled), which fills a tile in O(T^2).

    Returns (values float32, filled); a tile with nothing filled stays unfilled (values 0).
    """
    vals = np.where(filled[..., None], values, 0.0).astype(np.float32)
    filled = filled.copy()
    has_any = filled.any(axis=(1, 2))
    n, t, _, c = vals.shape
    vp = np.zeros((n, t + 2, t + 2, c), np.float32)  # padded copies, borders stay 0 / unfilled
    fp = np.zeros((n, t + 2, t + 2), np.float32)
    for _ in range(rings):
        if filled[has_any].all():
            break
        vp[:, 1:-1, 1:-1] = vals
        fp[:, 1:-1, 1:-1] = filled
        total = np.zeros_like(vals)
        count = np.zeros(filled.shape, np.float32)
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                if dy != 1 or dx != 1:
                    total += vp[:, dy:dy + t, dx:dx + t]
                    count += fp[:, dy:dy + t, dx:dx + t]
        new = ~filled & (count > 0)
        vals = np.where(new[..., None], total / np.maximum(count, 1.0)[..., None], vals)
        filled |= new
    live = np.flatnonzero(has_any & ~filled.all(axis=(1, 2)))
    if live.size:
        f = filled[live]
        coarse = _pull_push(vals[live] * f[..., None], f.astype(np.float32))
        vals[live] = np.where(f[..., None], vals[live], coarse)
        filled[live] = True
    return vals, filled


def _pull_push(weighted: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(V, H, W, C) weight-multiplied values, (V, H, W) weights -> (V, H, W, C) values defined
    everywhere a tile has any weight: the mean over the smallest enclosing 2^k block with weight."""
    v, h, w = weight.shape
    out = np.divide(weighted, weight[..., None], out=np.zeros_like(weighted), where=weight[..., None] > 0)
    if h == 1 and w == 1 or (weight > 0).all():
        return out
    ph, pw = h + h % 2, w + w % 2
    sw = np.zeros((v, ph, pw, weighted.shape[-1]), weighted.dtype)
    ww = np.zeros((v, ph, pw), weight.dtype)
    sw[:, :h, :w], ww[:, :h, :w] = weighted, weight
    sw = sw.reshape(v, ph // 2, 2, pw // 2, 2, -1).sum(axis=(2, 4))
    ww = ww.reshape(v, ph // 2, 2, pw // 2, 2).sum(axis=(2, 4))
    coarse = _pull_push(sw, ww)
    up = coarse.repeat(2, axis=1).repeat(2, axis=2)[:, :h, :w]
    return np.where(weight[..., None] > 0, out, up)
