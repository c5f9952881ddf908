"""Review images of a sentence's render: thumbnails of the beauty pass, the contact sheet and
the preview sprite. Numpy only; :mod:`pipeline.formats.image` writes them.

Images are ``(H, W, 3) uint8`` sRGB, row 0 at the top. The contact sheet holds every n-th
rendered frame (at most ``contact_tiles``) in rows of ``contact_columns`` on a dark grey ground;
the preview holds every rendered frame, without gaps, in rows of ``preview_columns``: rendered
frame ``i`` is the tile in row ``i // columns``, column ``i % columns`` (the dashboard plays it
with the sentence's audio, :meth:`SheetBuilder.preview_geometry` tells it how).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["SheetBuilder", "contact_sheet", "thumbnail"]


def thumbnail(channels: dict[str, np.ndarray], *, width: int) -> np.ndarray:
    """Tone-mapped beauty, box-filtered down by an integer factor to about ``width``.

    Returns
    -------
    (h, w, 3) uint8 ndarray
        sRGB-encoded, values clipped to [0, 1] first.
    """
    rgb = np.stack([channels[c].astype(np.float32) for c in ("R", "G", "B")], axis=-1)
    k = max(1, rgb.shape[1] // max(1, int(width)))
    hh, ww = rgb.shape[0] // k, rgb.shape[1] // k
    rgb = rgb[:hh * k, :ww * k].reshape(hh, k, ww, k, 3).mean(axis=(1, 3))
    lin = np.clip(rgb, 0.0, 1.0)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def contact_sheet(tiles: Sequence[np.ndarray], *, columns: int = 4, gap: int = 2) -> np.ndarray:
    """Thumbnails in rows of ``columns`` on a dark grey ground.

    Parameters
    ----------
    tiles : sequence of (h, w, 3) uint8 ndarray, all the same shape

    Returns
    -------
    (H, W, 3) uint8 ndarray
    """
    if not tiles:
        raise ValueError("`tiles` must hold at least one (h, w, 3) image")
    th, tw = tiles[0].shape[:2]
    cols = max(1, min(int(columns), len(tiles)))
    rows = -(-len(tiles) // cols)
    sheet = np.full((rows * (th + gap) + gap, cols * (tw + gap) + gap, 3), 40, np.uint8)
    for i, tile in enumerate(tiles):
        if tile.shape != (th, tw, 3):
            raise ValueError(f"tile {i} has shape {tile.shape}, the first {(th, tw, 3)}")
        r, c = divmod(i, cols)
        y, x = gap + r * (th + gap), gap + c * (tw + gap)
        sheet[y:y + th, x:x + tw] = tile
    return sheet


class SheetBuilder:
    """Collects the thumbnails of a sentence's rendered frames, one frame at a time.

    Parameters
    ----------
    n_frames : int
        How many frames will be rendered (:meth:`add` is called once for each, in order).
    contact_tiles, contact_columns, contact_tile_width : int
        At most this many frames on the contact sheet (every ``every``-th), in rows of this many,
        each about this wide.
    preview_columns, preview_tile_width : int
        The preview's rows and the width of its tiles.
    """

    def __init__(self, n_frames: int, *, contact_tiles: int = 16, contact_columns: int = 4,
                 contact_tile_width: int = 128, preview_columns: int = 10, preview_tile_width: int = 128):
        self.every = max(1, -(-int(n_frames) // max(1, int(contact_tiles))))
        self.contact_columns = int(contact_columns)
        self.contact_tile_width = int(contact_tile_width)
        self.preview_columns = int(preview_columns)
        self.preview_tile_width = int(preview_tile_width)
        self.tiles: list[np.ndarray] = []
        self.previews: list[np.ndarray] = []

    def add(self, channels: dict[str, np.ndarray]) -> None:
        """Take the next rendered frame's channels (``R``, ``G``, ``B`` are used)."""
        k = len(self.previews)
        self.previews.append(thumbnail(channels, width=self.preview_tile_width))
        if k % self.every == 0:      # the same tile when both widths agree (the defaults)
            self.tiles.append(self.previews[-1] if self.contact_tile_width == self.preview_tile_width
                              else thumbnail(channels, width=self.contact_tile_width))

    def contact_sheet(self) -> np.ndarray:
        """(H, W, 3) uint8: the contact sheet of the frames added."""
        return contact_sheet(self.tiles, columns=self.contact_columns)

    @property
    def columns(self) -> int:
        """The preview's columns: ``preview_columns``, or fewer for a short sentence."""
        return max(1, min(self.preview_columns, len(self.previews)))

    def preview(self) -> np.ndarray:
        """(H, W, 3) uint8: every frame added, in rows of :attr:`columns`, without gaps."""
        return contact_sheet(self.previews, columns=self.columns, gap=0)

    def preview_geometry(self, *, file: str, fps: float) -> dict[str, Any]:
        """What a player needs to show the preview ``file`` (its frames at ``fps``)."""
        if not self.previews:
            raise ValueError("no frame was added")
        return {"file": file, "count": len(self.previews), "columns": self.columns,
                "tile_width": int(self.previews[0].shape[1]), "tile_height": int(self.previews[0].shape[0]),
                "fps": fps}
