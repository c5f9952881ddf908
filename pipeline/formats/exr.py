"""Multi-channel scanline OpenEXR files: the only module that imports ``OpenEXR``.

Channels are ``(H, W)`` arrays keyed by EXR channel name (``"R"``, ``"N.X"``, ``"motion.Y"``,
``"Z"``, ``"id"``); the pixel type follows the dtype: ``float16`` -> HALF, ``float32`` -> FLOAT,
``uint32`` -> UINT. Row 0 is the top of the image (EXR's increasing-y line order).

Header attributes are plain values: ``str`` -> string, ``int`` -> int, ``float`` -> float,
``(4, 4) float32`` ndarray -> M44f, ``(4, 4) float64`` ndarray -> M44d. Files are written to a
temporary name and renamed into place.

Speed: OpenEXR compresses the chunks of a file (16 scanlines each for ZIP, one for RLE) on its
global thread pool (:func:`set_threads`; 0, OpenEXR's default, compresses on the calling
thread), and :class:`ExrWriter` writes in a background thread so that the next frame renders
meanwhile (the binding releases the GIL while it encodes and writes). CPU per write of one
512x512 frame of all 11 channels (``benchmarks/bench_render.py``, a 2-core machine shared with
other work): NONE 15-23 ms (6.7 MB), RLE 41-70 ms (2.7 MB), ZIP 85-130 ms (1.45 MB), ZSTD about
ZIP's (1.2 MB), HTJ2K32 (0.9 MB, lossless) a little less, PIZ 1.5x ZIP; all of these lossless
(PXR24 rounds FLOAT to 24 bits, DWAA/DWAB quantise the colour and cost more than ZIP). ZSTD and
HTJ2K32 files open only in readers built on OpenEXR 3.4 or later. The binding sets no zlib
level (``zipCompressionLevel`` is stored as a plain attribute and ignored); OpenImageIO's
writer, which can, is 2-3x slower than the binding at any level (its ``zip:1`` 12% faster than
its ``zip:4``, files 2% larger).

One part has one compression, so per-channel compression takes a multi-part file (``parts``):
measured, a beauty part (R, G, B, A) and a data part cost what one part does (RLE + RLE as RLE;
ZIP beauty + RLE data 15% smaller for 5-10% more CPU; a lossy DWAA beauty is slower), because the
data channels (7 of 11 channels, 18 of a pixel's 26 bytes, noisy mantissas) take most of the
time and bytes. And a reader that opens "the image" sees the first part only (OpenImageIO's
subimage 0, ``OpenEXR.File(path).channels()``). The render stage therefore writes one RLE part:
lossless, half ZIP's CPU, read by every OpenEXR reader.
"""

from __future__ import annotations

import errno
import os
from collections import deque
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import OpenEXR

from pipeline.formats.artifacts import atomic_path

__all__ = ["COMPRESSIONS", "ExrWriter", "read_exr", "read_exr_header", "set_threads", "write_exr"]

COMPRESSIONS = frozenset({"NONE", "RLE", "ZIPS", "ZIP", "PIZ", "ZSTD", "HTJ2K32", "PXR24", "DWAA", "DWAB"})

_COMPRESSION = {
    "NONE": OpenEXR.NO_COMPRESSION,
    "RLE": OpenEXR.RLE_COMPRESSION,
    "ZIPS": OpenEXR.ZIPS_COMPRESSION,
    "ZIP": OpenEXR.ZIP_COMPRESSION,
    "ZSTD": OpenEXR.ZSTD_COMPRESSION,
    "HTJ2K32": OpenEXR.HTJ2K32_COMPRESSION,
    "PIZ": OpenEXR.PIZ_COMPRESSION,
    "PXR24": OpenEXR.PXR24_COMPRESSION,
    "DWAA": OpenEXR.DWAA_COMPRESSION,
    "DWAB": OpenEXR.DWAB_COMPRESSION,
}
_PIXEL_DTYPES = (np.dtype(np.float16), np.dtype(np.float32), np.dtype(np.uint32))
# Attributes OpenEXR writes itself; the caller's attributes must not shadow them.
_RESERVED = frozenset({
    "channels", "compression", "dataWindow", "displayWindow", "lineOrder", "pixelAspectRatio",
    "screenWindowCenter", "screenWindowWidth", "type", "tiles", "chunkCount", "name", "version",
})


def write_exr(
    path: str | Path,
    channels: Mapping[str, np.ndarray],
    *,
    attributes: Mapping[str, Any] | None = None,
    compression: str = "ZIP",
    parts: Mapping[str, tuple[str, Sequence[str]]] | None = None,
) -> Path:
    """Write one scanline EXR image (single-part, or multi-part with ``parts``).

    Parameters
    ----------
    path : str or Path
    channels : mapping of str to (H, W) ndarray
        float16, float32 or uint32, all the same shape.
    attributes : mapping of str to str, int, float or (4, 4) float32/float64 ndarray, optional
        Extra header attributes (in every part's header).
    compression : {"NONE", "RLE", "ZIPS", "ZIP", "PIZ", "ZSTD", "HTJ2K32", "PXR24", "DWAA", "DWAB"}
        Of the single part.
    parts : mapping of str to (str, sequence of str), optional
        A multi-part file instead (one compression per part): part name -> (its compression,
        its channel names), every channel in exactly one part; ``compression`` is then unused.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    ValueError
        Unknown compression, no channels, a channel of the wrong shape or dtype, channels in no
        part or in two, or an attribute of an unsupported type or a reserved name.
    """
    layout = {"": (compression, list(channels))} if parts is None else {
        str(name): (comp, list(names)) for name, (comp, names) in parts.items()}
    for comp, _ in layout.values():
        if comp not in COMPRESSIONS:
            raise ValueError(f"`compression` must be one of {sorted(COMPRESSIONS)}, got {comp!r}")
    if not channels:
        raise ValueError("`channels` must hold at least one (H, W) array")
    placed = [n for _, names in layout.values() for n in names]
    if sorted(placed) != sorted(channels):
        raise ValueError(f"`parts` must hold every channel once: channels {sorted(channels)}, parts {sorted(placed)}")
    shape = None
    pixels: dict[str, np.ndarray] = {}
    for name, array in channels.items():
        a = np.asarray(array)
        if a.ndim != 2 or a.dtype not in _PIXEL_DTYPES:
            raise ValueError(
                f"channel {name!r} must be an (H, W) float16, float32 or uint32 array, "
                f"got shape {a.shape} dtype {a.dtype}"
            )
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise ValueError(f"channel {name!r} has shape {a.shape}, the others {shape}")
        pixels[name] = np.ascontiguousarray(a)
    extra = {key: _check_attribute(key, value) for key, value in (attributes or {}).items()}
    headers = {name: {"compression": _COMPRESSION[comp], "type": OpenEXR.scanlineimage, **extra}
               for name, (comp, _) in layout.items()}
    path = Path(path)
    with atomic_path(path) as tmp:
        if parts is None:
            exr = OpenEXR.File(headers[""], pixels)
        else:
            exr = OpenEXR.File([OpenEXR.Part(headers[name], {n: pixels[n] for n in names}, name)
                                for name, (_, names) in layout.items()])
        with exr:
            try:
                exr.write(str(tmp))
            except RuntimeError as exc:      # OpenEXR raises its I/O failures (a full disk) as RuntimeError
                raise OSError(_errno_of(str(exc)), f"cannot write the EXR file: {exc}", str(path)) from exc
    return path


def _errno_of(message: str) -> int | None:
    """The errno whose text OpenEXR's message quotes (``No space left on device``), else None."""
    return next((code for code in (errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EACCES, errno.EROFS)
                 if os.strerror(code) in message), None)


def set_threads(n: int) -> None:
    """Size OpenEXR's process-wide thread pool (0: encode on the calling thread)."""
    if int(n) < 0:
        raise ValueError(f"the EXR thread count must be >= 0, got {n}")
    if OpenEXR.global_thread_count() != int(n):
        OpenEXR.set_global_thread_count(int(n))


class ExrWriter:
    """Writes EXR files in one background thread, in order, at most ``pending`` behind.

    ``write`` takes the same arguments as :func:`write_exr` (the channel arrays must not change
    afterwards); leaving the ``with`` block waits for every file and raises the first error.
    ``paths`` lists the files written, in the order given.
    """

    def __init__(self, *, pending: int = 2):
        if pending < 1:
            raise ValueError(f"`pending` must be >= 1, got {pending}")
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="exr")
        self._pending = int(pending)
        self._queue: deque[Future[Path]] = deque()
        self.paths: list[Path] = []

    def write(self, path: str | Path, channels: Mapping[str, np.ndarray], *,
              attributes: Mapping[str, Any] | None = None, compression: str = "ZIP",
              parts: Mapping[str, tuple[str, Sequence[str]]] | None = None) -> None:
        while len(self._queue) >= self._pending:
            self.paths.append(self._queue.popleft().result())
        self._queue.append(self._pool.submit(write_exr, path, channels, attributes=attributes,
                                             compression=compression, parts=parts))

    def close(self) -> None:
        """Wait for every file; the first error is raised (the others still finish)."""
        try:
            while self._queue:
                self.paths.append(self._queue.popleft().result())
        finally:
            for future in self._queue:
                future.cancel()
            self._queue.clear()
            self._pool.shutdown(wait=True)

    def __enter__(self) -> ExrWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_exr(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read an EXR file: ``(channels, header)``; a multi-part file's channels are merged.

    Returns
    -------
    channels : dict of str to (H, W) ndarray
        float16 / float32 / uint32 as stored.
    header : dict
        Every header attribute of the (first) part (OpenEXR's own included; ``compression`` as
        its name, e.g. "ZIP"); a multi-part file adds ``parts``: part name -> compression name.
    """
    with OpenEXR.File(str(path), separate_channels=True) as exr:
        n_parts = len(exr.parts)
        header = dict(exr.header())
        channels = {name: np.array(ch.pixels) for i in range(n_parts) for name, ch in exr.channels(i).items()}
        if n_parts > 1:
            header["parts"] = {str(exr.header(i)["name"]): _compression_name(exr.header(i).get("compression"))
                               for i in range(n_parts)}
    header["compression"] = _compression_name(header.get("compression"))
    return channels, header


def read_exr_header(path: str | Path) -> dict[str, Any]:
    """The header attributes only (no pixel data is decoded)."""
    with OpenEXR.File(str(path), header_only=True) as exr:
        header = dict(exr.header())
    header["compression"] = _compression_name(header.get("compression"))
    return header


def _check_attribute(key: str, value: Any) -> Any:
    if key in _RESERVED:
        raise ValueError(f"attribute {key!r} is written by OpenEXR itself")
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"attribute {key!r}: booleans have no EXR type; use an int")
    if isinstance(value, str):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, np.ndarray) and value.shape == (4, 4) and value.dtype in (
        np.float32, np.float64
    ):
        return np.ascontiguousarray(value)
    raise ValueError(
        f"attribute {key!r} must be str, int, float or a (4, 4) float32/float64 array, "
        f"got {type(value).__name__}"
    )


def _compression_name(value: Any) -> str | None:
    for name, code in _COMPRESSION.items():
        if value == code:
            return name
    return None if value is None else str(value)
