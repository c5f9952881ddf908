"""Post-process antialiasing of a rendered beauty image (FXAA), numpy only.

Lottes' FXAA 3.11 in its compact "console" form, evaluated only at the pixels that have an edge:
a pixel whose four neighbours show no contrast (in luma plus coverage, so that a dark surface
still has an edge against the empty background) is left as it is; at an edge, the direction
along it from four diagonal bilinear taps, then the mean of two or four bilinear taps along that
direction (the four unless that leaves the local luma range). R, G, B and A are filtered alike,
so a premultiplied image stays premultiplied.

Chosen by measurement (CPU time of one 512x512 frame of the 20k-triangle
benchmark mesh, llvmpipe with one thread, on a shared 2-core machine): no antialiasing 90 ms,
this FXAA +28 ms, MSAA 4x on a beauty-only second draw +166 ms, MSAA 4x on all three targets
+198 ms (and it averages the data passes), FXAA as a GL post pass +40 ms.

Run on the CPU because llvmpipe fetches texels of a half-float target slowly (five fetches a
pixel cost a quarter of the scene's rasterisation); with the edge measure given (the renderer writes it in its main
pass), the few thousand edge pixels of a 512x512 head cost a few milliseconds. Images are
``(H, W, 4)`` (float16 or float32), any row order.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fxaa"]

_LUMA = np.array([0.299, 0.587, 0.114, 1.0], np.float32)   # the last weight: coverage (A)
_THRESHOLD = 0.0625          # absolute contrast below which no pixel is touched
_RELATIVE = 0.125            # ... and relative to the local maximum
_REDUCE_MUL, _REDUCE_MIN, _SPAN_MAX = 0.125, 1.0 / 128.0, 8.0


def fxaa(rgba: np.ndarray, luma: np.ndarray | None = None, *, out: np.ndarray | None = None) -> np.ndarray:
    """The antialiased copy of an RGBA image (see the module docstring).

    Parameters
    ----------
    rgba : (H, W, 4) ndarray of float
    luma : (H, W) ndarray of float, optional
        The edge measure ``0.299 R + 0.587 G + 0.114 B + A``; computed from ``rgba`` if None.
    out : (H, W, 4) ndarray, optional
        Where to write the result (it may be ``rgba`` itself: every tap is read before any pixel
        is written); only the edge pixels are written. None: a new array.

    Returns
    -------
    (H, W, 4) ndarray
        ``out`` or a new array of ``rgba``'s dtype; equal to ``rgba`` wherever no edge is found.
    """
    img = np.asarray(rgba)
    if img.ndim != 3 or img.shape[2] != 4 or img.dtype.kind != "f":
        raise ValueError(f"`rgba` must be a float (H, W, 4) array, got shape {img.shape} dtype {img.dtype}")
    lum = img.astype(np.float32) @ _LUMA if luma is None else np.ascontiguousarray(luma, dtype=np.float32)
    if lum.shape != img.shape[:2]:
        raise ValueError(f"`luma` must have shape {img.shape[:2]}, got {lum.shape}")
    if out is not None and out.shape != img.shape:
        raise ValueError(f"`out` must have shape {img.shape}, got {out.shape}")
    img = np.ascontiguousarray(img)          # one copy of a cropped view, not one per tap
    if out is None:
        out = img.copy()
    pad = np.pad(lum, 1, mode="edge")
    lo = np.minimum(np.minimum(pad[:-2, 1:-1], pad[2:, 1:-1]), np.minimum(pad[1:-1, :-2], pad[1:-1, 2:]))
    hi = np.maximum(np.maximum(pad[:-2, 1:-1], pad[2:, 1:-1]), np.maximum(pad[1:-1, :-2], pad[1:-1, 2:]))
    lo = np.minimum(lo, lum)
    hi = np.maximum(hi, lum)
    rows, cols = np.nonzero(hi - lo >= np.maximum(_THRESHOLD, _RELATIVE * hi))
    if not len(rows):
        return out
    r, c = rows.astype(np.float32), cols.astype(np.float32)
    k = len(rows)
    half = np.float32(0.5)
    nw, ne, sw, se = _bilinear(lum[..., None], np.r_[r - half, r - half, r + half, r + half],
                               np.r_[c - half, c + half, c - half, c + half])[:, 0].reshape(4, k)
    lo_e = np.minimum(lo[rows, cols], np.minimum(np.minimum(nw, ne), np.minimum(sw, se)))
    hi_e = np.maximum(hi[rows, cols], np.maximum(np.maximum(nw, ne), np.maximum(sw, se)))
    dc = (sw + se) - (nw + ne)                  # along columns
    dr = (nw + sw) - (ne + se)                  # along rows
    reduce = np.maximum(0.25 * _REDUCE_MUL * (nw + ne + sw + se), _REDUCE_MIN)
    scale = 1.0 / (np.minimum(np.abs(dc), np.abs(dr)) + reduce)
    dc = np.clip(dc * scale, -_SPAN_MAX, _SPAN_MAX)
    dr = np.clip(dr * scale, -_SPAN_MAX, _SPAN_MAX)
    steps = np.array([1 / 3 - 0.5, 2 / 3 - 0.5, -0.5, 0.5], np.float32)[:, None]
    taps = _bilinear(img, (r + steps * dr).reshape(-1), (c + steps * dc).reshape(-1)).reshape(4, k, 4)
    a = 0.5 * (taps[0] + taps[1])
    b = 0.5 * a + 0.25 * (taps[2] + taps[3])
    lb = b @ _LUMA
    out[rows, cols] = np.where(((lb < lo_e) | (lb > hi_e))[:, None], a, b)
    return out


def _bilinear(img: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(N, C) float32 bilinear samples of an (H, W, C) image at fractional pixel-centre
    coordinates, clamped to the image. By hand: scipy.ndimage.map_coordinates converts the whole
    image on every call (4 ms a call at 512x512, for a few thousand points)."""
    h, w = img.shape[:2]
    r = np.clip(r, 0, h - 1)
    c = np.clip(c, 0, w - 1)
    r0 = np.minimum(r.astype(np.int64), max(h - 2, 0))
    c0 = np.minimum(c.astype(np.int64), max(w - 2, 0))
    dr, dc = int(h > 1) * w, int(w > 1)
    i = r0 * w + c0
    # np.take: fancy indexing gathers float16 rows some fifteen times slower
    corners = np.take(img.reshape(h * w, -1), np.concatenate([i, i + dc, i + dr, i + dr + dc]), axis=0)
    corners = corners.astype(np.float32)
    c00, c01, c10, c11 = corners.reshape(4, len(r), -1)
    fr, fc = (r - r0)[:, None].astype(np.float32), (c - c0)[:, None].astype(np.float32)
    return (c00 * (1 - fc) + c01 * fc) * (1 - fr) + (c10 * (1 - fc) + c11 * fc) * fr
