"""C3D files in and out: the one place where ezc3d's layout meets ours.

ezc3d keeps points as ``(4, n_points, n_frames)`` (XYZ1) and analogs as ``(1, n_channels,
n_samples)``; the pipeline works in ``markers (F, M, 3)`` float64 millimetres with NaN where a
sample is missing, ``valid (F, M)`` bool, and ``analogs (A, N)`` float64 (A channels, N samples).
Only this module converts between the two.

Conventions
-----------
- Missing samples are written with residual -1 (the C3D convention) and read back as NaN.
- Labels are normalised by :func:`normalise_label`: the subject prefix up to the last ``:`` is
  dropped, surrounding whitespace is stripped, inner whitespace runs become ``_`` and the result is
  upper-cased (``"boite:gauche ext"`` -> ``"GAUCHE_EXT"``). The file's labels are kept in
  ``C3DData.original_labels``.
- The rate is stored as float32 in C3D; it is read back rounded to 7 significant digits, so 119.88
  survives a round trip.
- Cleaning provenance ``status (F, M) uint8`` is stored in a ``PROVENANCE`` parameter group
  (run-length encoded, split over parameters small enough for the C3D record limits).
- OptiTrack ARENA files (see ``shared/data/README.md``) break the parameter section in small ways
  that ezc3d refuses; :func:`repair_parameter_section` mends them in memory.
"""

from __future__ import annotations

import argparse
import os
import re
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

__all__ = [
    "C3DData",
    "normalise_label",
    "read_c3d",
    "read_c3d_isolated",
    "repair_parameter_section",
    "write_c3d",
]

_UNITS_TO_MM: dict[str, float] = {"mm": 1.0, "cm": 10.0, "dm": 100.0, "m": 1000.0, "in": 25.4}
_UNITS = frozenset(_UNITS_TO_MM)
_PROVENANCE = "PROVENANCE"
_RLE_CHUNK = 6000  # float values per parameter: 24000 bytes, under the int16 record offset limit
_INTEL, _DEC, _MIPS = 84, 85, 86


@dataclass(frozen=True)
class C3DData:
    """The content of one C3D file in pipeline layout.

    Attributes
    ----------
    markers : (F, M, 3) ndarray
        float64 millimetres, NaN where missing.
    valid : (F, M) ndarray
        bool, sample measured.
    labels : list of str
        normalised labels (see :func:`normalise_label`), length M.
    original_labels : list of str
        labels as stored in the file.
    rate : float
        point rate, Hz (non-integer allowed).
    first_frame : int
        the header's first frame number (1-based, as in the file).
    units : str
        always ``"mm"`` after conversion.
    file_units : str
        POINT:UNITS as found in the file (``""`` when absent).
    analogs : (A, N) ndarray
        float64, A channels by N samples; shape (0, 0) when the file has none.
    analog_labels : list of str
    analog_rate : float
        0.0 when there are no analogs.
    status : (F, M) ndarray or None
        uint8 provenance written by :func:`write_c3d`, or None.
    warnings : list of str
        conventions that were worked around while reading (units, residuals, repairs).
    """

    markers: np.ndarray
    valid: np.ndarray
    labels: list[str]
    original_labels: list[str]
    rate: float
    first_frame: int = 1
    units: str = "mm"
    file_units: str = ""
    analogs: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    analog_labels: list[str] = field(default_factory=list)
    analog_rate: float = 0.0
    status: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return int(self.markers.shape[0])

    @property
    def gap_share(self) -> float:
        """Share of (frame, marker) samples that are missing."""
        return float(1.0 - self.valid.mean()) if self.valid.size else 0.0


def normalise_label(label: str) -> str:
    """Canonical form of a C3D point label.

    Drops a subject prefix (everything up to the last ``:``), strips whitespace, replaces inner
    whitespace runs by ``_`` and upper-cases.

    Examples
    --------
    >>> normalise_label("actor01:Lip Up Mid ")
    'LIP_UP_MID'
    """
    name = label.rsplit(":", 1)[-1]
    return re.sub(r"\s+", "_", name.strip()).upper()


# --------------------------------------------------------------------------------------------
# writing


def write_c3d(
    path: str | Path,
    markers: np.ndarray,
    labels: list[str] | tuple[str, ...],
    rate: float,
    *,
    units: str = "mm",
    analogs: np.ndarray | None = None,
    analog_labels: list[str] | tuple[str, ...] | None = None,
    analog_rate: float | None = None,
    status: np.ndarray | None = None,
    arena_quirks: bool = False,
) -> None:
    """Write a C3D file (float format, Intel) atomically: a temporary file renamed into place.

    Parameters
    ----------
    path : str or Path
    markers : (F, M, 3) ndarray
        positions in ``units``; NaN (any coordinate) marks a missing sample (residual -1).
    labels : sequence of M str
    rate : float
        point rate, Hz.
    units : {"mm", "cm", "dm", "m", "in"}
        unit of ``markers``, written to POINT:UNITS (values are not converted).
    analogs : (A, N) ndarray, optional
        A channels, N = F * (analog_rate / rate) samples.
    analog_labels : sequence of A str, optional
    analog_rate : float, optional
        must be an integer multiple of ``rate``; default ``rate``.
    status : (F, M) uint8 ndarray, optional
        cleaning provenance, stored in the PROVENANCE group and returned by :func:`read_c3d`.
    arena_quirks : bool
        write the file the way OptiTrack ARENA does (only the POINT group, zero-sized
        POINT:DESCRIPTIONS, no description-length byte after POINT:LABELS). For tests.

    Raises
    ------
    ValueError
        on shapes or options that do not fit.
    """
    import ezc3d

    markers = np.asarray(markers, dtype=np.float64)
    if markers.ndim != 3 or markers.shape[2] != 3:
        raise ValueError(f"`markers` must have shape (F, M, 3), got {markers.shape}")
    n_frames, n_points, _ = markers.shape
    labels = [str(label) for label in labels]
    if len(labels) != n_points:
        raise ValueError(f"`labels` must have {n_points} entries (markers' M), got {len(labels)}")
    if units not in _UNITS:
        raise ValueError(f"`units` must be one of {sorted(_UNITS)}, got {units!r}")
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"`rate` must be a positive number, got {rate!r}")
    if arena_quirks and (analogs is not None or status is not None):
        raise ValueError("`arena_quirks` files carry only the POINT group: no analogs or status")

    c3d = ezc3d.c3d()
    point = c3d["parameters"]["POINT"]
    point["RATE"]["value"] = [float(rate)]
    point["LABELS"]["value"] = labels
    point["UNITS"]["value"] = [units]
    missing = np.isnan(markers).any(axis=2)  # (F, M)
    pts = np.ones((4, n_points, n_frames))
    pts[:3] = np.transpose(markers, (2, 1, 0))
    pts[:3, missing.T] = np.nan
    c3d["data"]["points"] = pts
    residuals = np.zeros((1, n_points, n_frames))
    residuals[0, missing.T] = -1.0
    c3d["data"]["meta_points"] = {"residuals": residuals}

    if analogs is not None:
        analogs = np.asarray(analogs, dtype=np.float64)
        if analogs.ndim != 2:
            raise ValueError(f"`analogs` must have shape (A, N), got {analogs.shape}")
        a_rate = float(rate if analog_rate is None else analog_rate)
        ratio = a_rate / rate
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"`analog_rate` ({a_rate}) must be an integer multiple of `rate`")
        if analogs.shape[1] != n_frames * round(ratio):
            raise ValueError(
                f"`analogs` must have {n_frames * round(ratio)} samples per channel "
                f"(F * analog_rate / rate), got shape {analogs.shape}"
            )
        a_labels = (
            [f"A{i + 1}" for i in range(analogs.shape[0])]
            if analog_labels is None
            else [str(x) for x in analog_labels]
        )
        if len(a_labels) != analogs.shape[0]:
            raise ValueError(f"`analog_labels` must have {analogs.shape[0]} entries")
        c3d["parameters"]["ANALOG"]["RATE"]["value"] = [a_rate]
        c3d["parameters"]["ANALOG"]["LABELS"]["value"] = a_labels
        c3d["data"]["analogs"] = analogs[np.newaxis]

    if status is not None:
        status = np.asarray(status)
        if status.shape != (n_frames, n_points):
            raise ValueError(f"`status` must have shape {(n_frames, n_points)}, got {status.shape}")
        c3d.add_parameter(_PROVENANCE, "SHAPE", np.array([float(n_frames), float(n_points)]))
        runs = _rle_encode(status.astype(np.uint8))
        chunks = [runs[i : i + _RLE_CHUNK] for i in range(0, max(runs.size, 1), _RLE_CHUNK)]
        c3d.add_parameter(_PROVENANCE, "CHUNKS", np.array([float(len(chunks))]))
        for i, chunk in enumerate(chunks):
            c3d.add_parameter(
                _PROVENANCE, f"STATUS{i + 1}", chunk.astype(np.float64),
                "status runs (value, length), markers major" if i == 0 else "",
            )

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".c3d", dir=path.parent)
    os.close(fd)
    try:
        c3d.write(tmp)
        if arena_quirks:
            data = Path(tmp).read_bytes()
            Path(tmp).write_bytes(_make_arena_quirks(data))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _rle_encode(status: np.ndarray) -> np.ndarray:
    """(F, M) uint8 -> flat [value, length, value, length, ...] over ``status.T.ravel()``."""
    flat = status.T.ravel()
    if flat.size == 0:
        return np.zeros(0)
    starts = np.flatnonzero(np.r_[True, flat[1:] != flat[:-1]])
    lengths = np.diff(np.r_[starts, flat.size])
    return np.column_stack([flat[starts], lengths]).ravel().astype(np.float64)


def _rle_decode(runs: np.ndarray, n_frames: int, n_points: int) -> np.ndarray:
    pairs = np.asarray(runs, dtype=np.float64).reshape(-1, 2)
    flat = np.repeat(pairs[:, 0].astype(np.uint8), pairs[:, 1].astype(np.int64))
    if flat.size != n_frames * n_points:
        raise ValueError(f"PROVENANCE status holds {flat.size} samples, expected {n_frames}x{n_points}")
    return flat.reshape(n_points, n_frames).T.copy()


def _make_arena_quirks(data: bytes) -> bytes:
    raise NotImplementedError("arena_quirks writing comes with the parameter-section walker")


# --------------------------------------------------------------------------------------------
# reading


def read_c3d(path: str | Path) -> C3DData:
    raise NotImplementedError


def read_c3d_isolated(path: str | Path, *, timeout_s: float = 120) -> C3DData:
    raise NotImplementedError


def repair_parameter_section(data: bytes) -> tuple[bytes, list[str]]:
    raise NotImplementedError
