"""8-bit RGB images as PNG and JPEG: the only module that imports Pillow.

Images are ``(H, W, 3) uint8`` arrays, row 0 at the top, sRGB-encoded. Encoding is
deterministic: the same pixels and settings give the same bytes (with the same Pillow and zlib /
libjpeg). Files are written to a temporary name and renamed into place.

The render stage writes its contact sheet as PNG (lossless) and its preview sprite as JPEG
(small, played by the dashboard). :class:`TextPainter` writes labels on an image with Pillow's
default font (the placement sheet's, :mod:`pipeline.rendering.placement_sheet`).
"""

from __future__ import annotations

import io
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from pipeline.formats.artifacts import atomic_path

__all__ = ["TextPainter", "encode_jpeg", "encode_png", "read_image", "write_jpeg", "write_png"]


def _rgb(rgb: np.ndarray) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"`rgb` must be an (H, W, 3) uint8 array, got {a.shape} {a.dtype}")
    return np.ascontiguousarray(a)


def encode_png(rgb: np.ndarray) -> bytes:
    """A truecolour 8-bit PNG of an ``(H, W, 3) uint8`` image (Pillow, zlib level 6, no metadata)."""
    buf = io.BytesIO()
    Image.fromarray(_rgb(rgb), mode="RGB").save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def encode_jpeg(rgb: np.ndarray, *, quality: int = 85) -> bytes:
    """A baseline JPEG of an ``(H, W, 3) uint8`` image at ``quality`` (1..100; Pillow's libjpeg)."""
    if not 1 <= int(quality) <= 100:
        raise ValueError(f"`quality` must be in 1..100, got {quality}")
    buf = io.BytesIO()
    Image.fromarray(_rgb(rgb), mode="RGB").save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write :func:`encode_png` of ``rgb`` to ``path``; returns ``path``."""
    return _write(Path(path), encode_png(rgb))


def write_jpeg(path: str | Path, rgb: np.ndarray, *, quality: int = 85) -> Path:
    """Write :func:`encode_jpeg` of ``rgb`` to ``path``; returns ``path``."""
    return _write(Path(path), encode_jpeg(rgb, quality=quality))


def read_image(path: str | Path) -> np.ndarray:
    """Decode a PNG or JPEG file (any Pillow format) as an ``(H, W, 3) uint8`` RGB array."""
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()


def _write(path: Path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return path


class TextPainter:
    """Text on ``(H, W, 3) uint8`` images in Pillow's default font, with a dark outline.

    Parameters
    ----------
    size : int
        Font size in pixels (Pillow's default font, FreeType when Pillow has it).
    """

    def __init__(self, *, size: int = 11):
        if int(size) < 1:
            raise ValueError(f"`size` must be a positive number of pixels, got {size}")
        self._font = ImageFont.load_default(size=int(size))

    def size(self, text: str) -> tuple[int, int]:
        """``(width, height)`` in pixels of ``text`` drawn at (0, 0) by :meth:`draw`, outline included."""
        _, _, right, bottom = self._font.getbbox(text, stroke_width=1)
        return int(right), int(bottom)

    def draw(self, rgb: np.ndarray, items: Iterable[tuple[int, int, str, tuple[int, int, int]]]) -> np.ndarray:
        """A copy of ``rgb`` with each ``(x, y, text, colour)`` written, its top-left at ``(x, y)``."""
        image = Image.fromarray(_rgb(rgb), mode="RGB")
        pen = ImageDraw.Draw(image)
        for x, y, text, colour in items:
            pen.text((int(x), int(y)), text, fill=tuple(colour), font=self._font, stroke_width=1,
                     stroke_fill=(0, 0, 0))
        return np.asarray(image, dtype=np.uint8).copy()
