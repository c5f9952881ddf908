"""C3D files in and out: the one place where ezc3d's layout meets ours.

ezc3d keeps points as ``(4, n_points, n_frames)`` (XYZ1) and analogs as ``(1, n_channels,
n_samples)``; the pipeline works in ``markers (F, M, 3)`` float64 millimetres with NaN where a
sample is missing, ``valid (F, M)`` bool, and ``analogs (A, N)`` float64 (A channels, N samples).
Only this module converts between the two.

Conventions
-----------
- Missing samples are written with residual -1 (the C3D convention) and read back as NaN.
- Labels are kept exactly as the file spells them (``root-1``, ``boite:gauche_ext``, ``r should``):
  only the space padding of C3D's fixed-width text records is removed, and a repeated label is made
  unique (``X_2``) with a warning. :func:`write_c3d` writes them back byte for byte (UTF-8), and
  refuses labels a C3D file cannot give back (empty, trailing whitespace, control characters,
  over 255 bytes). Matching against a marker set compares :func:`normalise_label` forms
  (``"boite:gauche ext"`` -> ``"GAUCHE_EXT"``); that is the matcher's business, not the reader's.
- The lenient read: a parameter section whose record offsets do not follow the records (ezc3d
  refuses it: "The format is not standard") is read with ezc3d's ``ignore_bad_formatting`` mode,
  which takes the records one after another, when a walk of ours done the same way makes sense;
  a warning names what was wrong. :func:`read_c3d_isolated` does this by default (in its child
  process: ezc3d can crash in that mode), :func:`read_c3d` only when asked (``lenient=True``).
- Header-only reads (:func:`read_c3d_header`, :func:`read_c3d_headers`) give labels, rate and
  frame count from the header and parameter blocks alone, by the same rules, without ezc3d.
- Limits (:data:`LIMITS`): before ezc3d sees a file, its header and parameters are checked (finite,
  within the limits, header and parameters agreeing on points, rate, scale sign, analog layout and
  data start; frames that fit in the file), and every read does so; after reading, coordinates
  beyond 100 m are marked missing (the file refused past 1% of samples) and analog channels
  holding NaN or infinity dropped, each with a warning.
- The rate is stored as float32 in C3D; it is read back rounded to 7 significant digits, so 119.88
  survives a round trip.
- Cleaning provenance ``status (F, M) uint8`` is stored in a ``PROVENANCE`` parameter group
  (run-length encoded, split over parameters small enough for the C3D record limits).
- OptiTrack ARENA files (see ``shared/data/README.md``) break the parameter section in small ways
  that ezc3d refuses; :func:`repair_parameter_section` mends them in memory.
- Timecode: a ``TIMECODE`` parameter group (Vicon writes one from the clip's SMPTE offset, the
  timecode of the clip's frame 1) gives ``C3DData.timecode_s``, the time of day of the file's
  first frame in seconds since midnight (see :func:`_read_timecode` for what is read and what is
  assumed). ``TRIAL:ACTUAL_START_FIELD`` alone is a frame number, not a time, and gives none.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import struct
import subprocess
import sys
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from pipeline.errors import InputError
from pipeline.mocap.markerset import normalise_label  # re-exported: the rule matchers compare by
from pipeline.mocap.status import Status

__all__ = [
    "LIMITS",
    "C3DData",
    "C3DHeader",
    "normalise_label",
    "read_c3d",
    "read_c3d_header",
    "read_c3d_headers",
    "read_c3d_isolated",
    "repair_parameter_section",
    "write_c3d",
    "write_c3d_isolated",
]

_UNITS_TO_MM: dict[str, float] = {"mm": 1.0, "cm": 10.0, "dm": 100.0, "m": 1000.0, "in": 25.4}
_UNITS = frozenset(_UNITS_TO_MM)
_PROVENANCE = "PROVENANCE"
_RLE_CHUNK = 6000  # float values per parameter: 24000 bytes, under the int16 record offset limit
_STATUS_CODES = np.array(sorted(int(code) for code in Status), dtype=np.float64)
_INTEL, _DEC, _MIPS = 84, 85, 86

# What a C3D may hold before anything is allocated for it (ezc3d sizes its arrays from the
# header and parameters): every read checks the header and parameter section against these
# first, and the data it gives back against the last two. name -> (lowest, highest) allowed.
LIMITS: Mapping[str, tuple[float, float]] = MappingProxyType({
    "file_bytes": (512, 2 * 1024**3),        # a 2 GiB file is about 6 GB once read
    "frames": (1, 10_000_000),               # 7.7 hours at 360 Hz
    "points": (0, 10_000),                   # POINT:USED (the lab's takes: 37)
    "analog_channels": (0, 4_096),           # ANALOG:USED
    "point_rate_hz": (1.0, 10_000.0),        # POINT:RATE and the header's rate
    "analog_rate_hz": (1.0, 1_000_000.0),    # ANALOG:RATE, when there are analog channels
    "parameters": (1, 10_000),               # records in the parameter section
    "coordinate_mm": (-100_000.0, 100_000.0),  # |x|, |y|, |z| of a measured sample: 100 m
    "implausible_share": (0.0, 0.01),        # share of samples beyond coordinate_mm marked missing
})


def _limit(path: Path, what: str, name: str, value: float) -> None:
    """InputError naming ``what`` (the parameter) unless ``value`` is finite and within
    ``LIMITS[name]``."""
    low, high = LIMITS[name]
    if not math.isfinite(value):
        raise InputError(path, f"{what} is {value!r}: not a finite number")
    if not low <= value <= high:
        raise InputError(path, f"{what} is {value:g}, outside the limits {low:g} to {high:g} "
                               f"(pipeline.formats.c3d.LIMITS[{name!r}])")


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
        the file's labels exactly (case, spaces, prefixes kept; only the space padding of the
        fixed-width text record removed), length M; made unique where the file repeats one.
        ``original_labels`` is the same list (kept for older callers).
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
    timecode_s : float or None
        time of day of the first frame (seconds since midnight) from the TIMECODE group, or None.
    timecode_notes : list of str
        why a TIMECODE group present could not be trusted (unknown layout, rate mismatch).
    """

    markers: np.ndarray
    valid: np.ndarray
    labels: list[str]
    rate: float
    first_frame: int = 1
    units: str = "mm"
    file_units: str = ""
    analogs: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    analog_labels: list[str] = field(default_factory=list)
    analog_rate: float = 0.0
    status: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)
    timecode_s: float | None = None
    timecode_notes: list[str] = field(default_factory=list)

    @property
    def frames(self) -> int:
        return int(self.markers.shape[0])

    @property
    def original_labels(self) -> list[str]:
        """The file's labels: the same as ``labels`` (which are no longer normalised)."""
        return self.labels

    @property
    def gap_share(self) -> float:
        """Share of (frame, marker) samples that are missing."""
        return float(1.0 - self.valid.mean()) if self.valid.size else 0.0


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
    parameters: Mapping[str, Mapping[str, Any]] | None = None,
    arena_quirks: bool = False,
) -> None:
    """Write a C3D file (float format, Intel) atomically: a temporary file renamed into place.

    Parameters
    ----------
    path : str or Path
    markers : (F, M, 3) ndarray
        positions in ``units``; NaN (any coordinate) marks a missing sample (residual -1).
    labels : sequence of M str
        written byte for byte (UTF-8; POINT:LABELS, then LABELS2, ... past 255 markers). C3D
        text records are fixed-width and space-padded, so a label must be non-empty, end in a
        non-space character, hold no control characters and be at most 255 bytes long.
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
    parameters : mapping of group -> {name: value}, optional
        further parameters to write, such as ``{"TIMECODE": {"STANDARD": "PAL", "OFFSETS":
        [10, 0, 0, 0]}}``: a str or list of str is a character parameter, numbers are stored as
        floats (ezc3d's Python writer stores every number so).
    arena_quirks : bool
        write the file the way OptiTrack ARENA does (only the POINT group, zero-sized
        POINT:DESCRIPTIONS, no description-length byte after POINT:LABELS). For tests.

    Raises
    ------
    ValueError
        on shapes or options that do not fit, and on labels C3D cannot hold (the message names
        the label and the rule).
    """
    import ezc3d

    markers = np.asarray(markers, dtype=np.float64)
    if markers.ndim != 3 or markers.shape[2] != 3:
        raise ValueError(f"`markers` must have shape (F, M, 3), got {markers.shape}")
    n_frames, n_points, _ = markers.shape
    if n_frames == 0:
        raise ValueError("`markers` must have at least one frame (ezc3d cannot write none)")
    labels = _check_labels(labels, "labels")
    if len(labels) != n_points:
        raise ValueError(f"`labels` must have {n_points} entries (markers' M), got {len(labels)}")
    if units not in _UNITS:
        raise ValueError(f"`units` must be one of {sorted(_UNITS)}, got {units!r}")
    if not (np.isfinite(rate) and rate > 0):
        raise ValueError(f"`rate` must be a positive number, got {rate!r}")
    if arena_quirks and (analogs is not None or status is not None or parameters):
        raise ValueError("`arena_quirks` files carry only the POINT group: no analogs, status or parameters")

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
            else _check_labels(analog_labels, "analog_labels")
        )
        if len(a_labels) != analogs.shape[0]:
            raise ValueError(f"`analog_labels` must have {analogs.shape[0]} entries")
        c3d["parameters"]["ANALOG"]["RATE"]["value"] = [a_rate]
        c3d["parameters"]["ANALOG"]["LABELS"]["value"] = a_labels
        c3d["data"]["analogs"] = analogs[np.newaxis]

    for group, entries in (parameters or {}).items():
        for name, value in entries.items():
            c3d.add_parameter(str(group).upper(), str(name).upper(), _parameter_value(value))

    if status is not None:
        status = np.asarray(status)
        if status.shape != (n_frames, n_points):
            raise ValueError(f"`status` must have shape {(n_frames, n_points)}, got {status.shape}")
        c3d.add_parameter(_PROVENANCE, "SHAPE", np.array([float(n_frames), float(n_points)]))
        runs = _rle_encode(status.astype(np.uint8))
        chunks = [runs[i : i + _RLE_CHUNK] for i in range(0, max(runs.size, 1), _RLE_CHUNK)]
        c3d.add_parameter(_PROVENANCE, "CHUNKS", np.array([float(len(chunks))]))
        for i, chunk in enumerate(chunks):
            # C3D dimensions are single bytes: rows of 100; (0, 0) pairs pad (length 0 runs)
            chunk = np.r_[chunk, np.zeros(-chunk.size % 100 or (100 if chunk.size == 0 else 0))]
            c3d.add_parameter(
                _PROVENANCE, f"STATUS{i + 1}", chunk.reshape(-1, 100).astype(np.float64),
                "status runs (value, length), markers major" if i == 0 else "",
            )

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".c3d", dir=path.parent)
    os.close(fd)
    try:
        c3d.write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a written C3D is an ordinary file
        if arena_quirks:
            data = Path(tmp).read_bytes()
            Path(tmp).write_bytes(_make_arena_quirks(data))
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


_LABEL_BYTES = 255  # a C3D dimension is one byte: the width of a text record


def _check_labels(labels: Any, name: str) -> list[str]:
    """Labels as C3D can store them exactly, or ValueError naming the label and the rule."""
    out = []
    for i, label in enumerate(labels):
        if not isinstance(label, str):
            raise ValueError(f"`{name}`[{i}] must be a str, got {label!r}")
        try:
            size = len(label.encode("utf-8"))
        except UnicodeEncodeError as exc:  # surrogate escapes: bytes that were not UTF-8
            raise ValueError(
                f"`{name}`[{i}] {label!r} holds bytes that are not UTF-8 text; ezc3d writes "
                "labels as UTF-8 only"
            ) from exc
        if not label or label != label.rstrip(" "):
            raise ValueError(
                f"`{name}`[{i}] {label!r} is empty or ends in a space: C3D pads labels "
                "with spaces, so readers would not give it back"
            )
        if any((ord(ch) < 32 and ch != "\t") or ord(ch) == 127 for ch in label):
            raise ValueError(f"`{name}`[{i}] {label!r} holds control characters")
        if size > _LABEL_BYTES:
            raise ValueError(
                f"`{name}`[{i}] is {size} bytes long; a C3D label holds at most {_LABEL_BYTES}"
            )
        out.append(label)
    return out


def _parameter_value(value: Any) -> Any:
    """A parameter value as ezc3d's ``add_parameter`` takes it: a list of str, or of floats."""
    if isinstance(value, str):
        return [value]
    items = list(np.ravel(np.asarray(value, dtype=object)))
    if items and all(isinstance(v, str) for v in items):
        return [str(v) for v in items]
    try:
        return [float(v) for v in items]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"`parameters`: expected str or numbers, got {value!r}") from exc


def _rle_encode(status: np.ndarray) -> np.ndarray:
    """(F, M) uint8 -> flat [value, length, value, length, ...] over ``status.T.ravel()``."""
    flat = status.T.ravel()
    if flat.size == 0:
        return np.zeros(0)
    starts = np.flatnonzero(np.r_[True, flat[1:] != flat[:-1]])
    lengths = np.diff(np.r_[starts, flat.size])
    return np.column_stack([flat[starts], lengths]).ravel().astype(np.float64)


def _rle_decode(runs: np.ndarray, n_frames: int, n_points: int) -> np.ndarray:
    """Flat ``[value, length, ...]`` runs -> (F, M) uint8, checked before anything is expanded.

    Raises ValueError (the caller names the file) when a value is not a status code, a length is
    not a whole non-negative number, or the lengths do not add up to F x M: a run length of 1e12
    would otherwise ask ``np.repeat`` for 931 GiB.
    """
    runs = np.asarray(runs, dtype=np.float64)
    if runs.size % 2:
        raise ValueError(f"PROVENANCE status runs hold {runs.size} numbers, not (value, length) pairs")
    pairs = runs.reshape(-1, 2)
    values, lengths = pairs[:, 0], pairs[:, 1]
    bad = ~np.isin(values, _STATUS_CODES)
    if bad.any():
        raise ValueError(f"PROVENANCE status value {float(values[bad][0])!r} is not a status code "
                         f"({', '.join(str(int(c)) for c in _STATUS_CODES)})")
    if not (np.isfinite(lengths).all() and (lengths >= 0).all() and (lengths == np.round(lengths)).all()):
        bad_length = lengths[~(np.isfinite(lengths) & (lengths >= 0) & (lengths == np.round(lengths)))][0]
        raise ValueError(f"PROVENANCE status run length {float(bad_length)!r} is not a whole number of samples")
    total = float(lengths.sum())
    if total != n_frames * n_points:
        raise ValueError(
            f"PROVENANCE status runs hold {total:.0f} samples, expected {n_frames}x{n_points}"
        )
    flat = np.repeat(values.astype(np.uint8), lengths.astype(np.int64))
    return flat.reshape(n_points, n_frames).T.copy()


# --------------------------------------------------------------------------------------------
# the parameter section, walked by hand (ARENA quirks, MIPS byte order, corrupt sections)


@dataclass
class _Record:
    """One parameter-section record; ``group_id`` < 0 for a group definition."""

    name: bytes
    group_id: int
    locked: bool
    description: bytes = b""
    dtype: int = 0  # -1 char, 1 byte, 2 int16, 4 float
    dims: tuple[int, ...] = ()
    data: bytes = b""


def _param_start(data: bytes) -> int:
    return (data[0] - 1) * 512


_READABLE = re.compile(rb"[\x20-\x7e]+")  # a record name: printable ASCII
_MAX_DIMS = 7  # the C3D standard's most dimensions for a parameter


def _walk_parameters(
    data: bytes, *, endian: str = "<", sequential: bool = False
) -> tuple[list[_Record], list[str]]:
    """Parse the parameter section of a whole C3D file's bytes, tolerating ARENA's quirks.

    Records are followed by their offsets to the next record. A record whose offset points past
    its end, skipping what reads as a record header there, is refused: the offsets then do not
    describe the records (padding or junk between records is skipped as the offsets say). With
    ``sequential`` the records are read one after another and the offsets are only compared
    (what ezc3d's ``ignore_bad_formatting`` mode does); the notes then say which disagree.

    Raises ValueError with the cause when the section cannot be made sense of.
    """
    start = _param_start(data)
    if start < 512 or start + 4 > len(data):
        raise ValueError(f"parameter section pointer (block {data[0]}) lies outside the file")
    n_blocks = data[start + 2]
    end = min(len(data), start + max(n_blocks, 1) * 512)
    data_start = (struct.unpack_from("<h", data, 16)[0] - 1) * 512  # header already Intel
    if start < data_start < end:  # read_NOTworking2.c3d claims more blocks than it has
        end = data_start
    section = data[start:end]
    records: list[_Record] = []
    notes: list[str] = []
    disagree: list[tuple[int, int]] = []  # (record index, offset target - record end)
    pos = 4
    while pos + 2 <= len(section):
        name_len = struct.unpack_from("b", section, pos)[0]
        if name_len == 0:
            break
        group_id = struct.unpack_from("b", section, pos + 1)[0]
        n = abs(name_len)
        name = bytes(section[pos + 2 : pos + 2 + n])
        off_pos = pos + 2 + n
        if off_pos + 2 > len(section):
            raise ValueError(f"record {name!r} runs past the end of the parameter section")
        if not _READABLE.fullmatch(name):
            raise ValueError(
                f"the record at byte {pos} has no readable name (bytes {name[:8].hex(' ')})"
            )
        offset = struct.unpack_from(endian + "h", section, off_pos)[0]
        if offset < 0 and not sequential:
            raise ValueError(f"record {name.decode()} has a negative offset to the next record")
        nxt = off_pos + offset if offset != 0 else None
        body = off_pos + 2
        rec = _Record(name=name, group_id=group_id, locked=name_len < 0)
        described = body  # where the description-length byte is
        if group_id > 0:
            if body + 2 > len(section):
                raise ValueError(f"parameter {name.decode()} runs past the parameter section")
            dtype = struct.unpack_from("b", section, body)[0]
            if dtype not in (-1, 1, 2, 4):
                raise ValueError(f"parameter {name.decode()} has unknown data type {dtype}")
            n_dims = section[body + 1]
            if n_dims > _MAX_DIMS:
                raise ValueError(f"parameter {name.decode()} has {n_dims} dimensions (C3D allows "
                                 f"at most {_MAX_DIMS})")
            dims = tuple(section[body + 2 : body + 2 + n_dims])
            size = abs(dtype) * math.prod(dims)  # no dimensions: a scalar
            described = body + 2 + n_dims + size
            if described > len(section) or (not sequential and nxt is not None and nxt < described):
                raise ValueError(
                    f"parameter {name.decode()} claims {size} bytes of data that overlap the "
                    "next record or run past the section"
                )
            rec.dtype, rec.dims = dtype, dims
            rec.data = bytes(section[body + 2 + n_dims : described])
        record_end = described
        if group_id > 0 and not sequential and nxt == described:
            notes.append(
                f"parameter {name.decode()} has no description-length byte "
                "(OptiTrack ARENA layout); inserted one"
            )
        elif described < len(section):
            d_len = section[described]
            rec.description = bytes(section[described + 1 : described + 1 + d_len])
            record_end = described + 1 + d_len
        records.append(rec)
        if nxt is None:  # offset 0: the last record (ezc3d stops here too)
            break
        if nxt != record_end and (group_id > 0 or nxt > record_end):
            disagree.append((len(records) - 1, nxt - record_end))
        if sequential:
            pos = record_end
            continue
        if nxt < record_end:   # ezc3d reads the description, then jumps back into it (it crashed so)
            raise ValueError(
                f"record {name.decode()}'s description ({record_end - described - 1} bytes) runs "
                f"{record_end - nxt} bytes into the next record"
            )
        if nxt > record_end and _starts_a_record(section, record_end):
            raise ValueError(
                f"record {name.decode()} gives the next record {nxt - record_end} bytes after "
                "its end, skipping what reads as a record there: the offsets do not follow the "
                "records"
            )
        pos = nxt
    _check_groups(records)
    if sequential and disagree:
        shown = ", ".join(f"{_record_name(records, i)} {d:+d}" for i, d in disagree[:4])
        notes.append(
            f"{len(disagree)} of {len(records)} records give an offset to the next record that is "
            f"not where the record ends (bytes off: {shown}{', ...' if len(disagree) > 4 else ''})"
        )
    return records, notes


def _starts_a_record(section: bytes, pos: int) -> bool:
    """Whether a record header (name length, group id, readable name) starts at ``pos``."""
    if pos + 2 > len(section):
        return False
    name_len, group_id = struct.unpack_from("bb", section, pos)
    return name_len != 0 and group_id != 0 and bool(
        _READABLE.fullmatch(section[pos + 2 : pos + 2 + abs(name_len)])
    ) and pos + 2 + abs(name_len) <= len(section)


def _record_name(records: list[_Record], index: int) -> str:
    """``GROUP:NAME`` of a parameter record (the bare name of a group)."""
    rec = records[index]
    groups = {-r.group_id: r.name for r in records if r.group_id < 0}
    prefix = groups.get(rec.group_id, b"?") + b":" if rec.group_id > 0 else b""
    return (prefix + rec.name).decode()


def _check_groups(records: list[_Record]) -> None:
    groups = {-r.group_id for r in records if r.group_id < 0}
    orphans = sorted({r.group_id for r in records if r.group_id > 0} - groups)
    if orphans:
        raise ValueError(f"parameters refer to group ids {orphans} that are never defined")
    if not records:
        raise ValueError("the parameter section holds no records")


def _find(records: list[_Record], group: str, name: str) -> _Record | None:
    gid = next(
        (-r.group_id for r in records if r.group_id < 0 and r.name.upper() == group.encode()),
        None,
    )
    if gid is None:
        return None
    return next((r for r in records if r.group_id == gid and r.name.upper() == name.encode()), None)


def _encode_records(
    records: list[_Record], *, endian: str = "<", omit_description: frozenset[bytes] = frozenset()
) -> bytes:
    """Serialise records in the standard layout; names in ``omit_description`` (b"GROUP:NAME")
    get ARENA's layout without the description-length byte."""
    names = {-r.group_id: r.name.upper() for r in records if r.group_id < 0}
    out = bytearray()
    for rec in records:
        if rec.group_id < 0:
            body = bytes([len(rec.description)]) + rec.description
        else:
            body = struct.pack("bB", rec.dtype, len(rec.dims)) + bytes(rec.dims) + rec.data
            if names.get(rec.group_id, b"") + b":" + rec.name.upper() not in omit_description:
                body += bytes([len(rec.description)]) + rec.description
        n = len(rec.name)
        out += struct.pack("bb", -n if rec.locked else n, rec.group_id) + rec.name
        out += struct.pack(endian + "h", 2 + len(body)) + body
    out += b"\x00\x00"  # a zero name length ends the section
    return bytes(out)


def _rebuild_file(
    data: bytes,
    records: list[_Record],
    *,
    processor: int = _INTEL,
    omit_description: frozenset[bytes] = frozenset(),
) -> bytes:
    """A whole file with a re-serialised parameter section, the data blocks moved to follow it,
    and the header's and POINT:DATA_START's data-start pointers updated."""
    start = _param_start(data)
    old_data_start = (struct.unpack_from("<h", data, 16)[0] - 1) * 512
    body = _encode_records(records, omit_description=omit_description)
    n_blocks = -(-(len(body) + 4) // 512)
    new_data_block = start // 512 + 1 + n_blocks
    data_start = _find(records, "POINT", "DATA_START")
    if data_start is not None and data_start.dtype == 2 and len(data_start.data) >= 2:
        data_start.data = struct.pack("<h", new_data_block) + data_start.data[2:]
        body = _encode_records(records, omit_description=omit_description)
    section = data[start : start + 2] + bytes([n_blocks, processor]) + body
    section += bytes(n_blocks * 512 - len(section))
    header = bytearray(data[:start])
    struct.pack_into("<h", header, 16, new_data_block)
    return bytes(header) + section + data[old_data_start:]


def repair_parameter_section(data: bytes) -> tuple[bytes, list[str]]:
    """Mend a C3D file's parameter section in memory so that ezc3d accepts it.

    Handles OptiTrack ARENA's layout: a parameter record without its description-length byte
    (the byte is inserted and the offsets recomputed), zero-sized parameters (given a minimal
    valid size), and missing groups ezc3d requires (ANALOG and FORCE_PLATFORM with USED = 0).
    Block counts and the data-start pointers follow the new section size.

    Parameters
    ----------
    data : bytes
        the whole file (Intel or DEC processor type).

    Returns
    -------
    repaired : bytes
    notes : list of str
        what was changed, one line each.

    Raises
    ------
    ValueError
        when the section cannot be parsed (the message says where).
    """
    if len(data) < 1024 or data[1] != 0x50:
        raise ValueError("not a C3D file (header byte 2 is not 0x50)")
    processor = data[_param_start(data) + 3]
    if processor not in (_INTEL, _DEC):
        raise ValueError(f"processor type {processor} cannot be repaired (Intel or DEC only)")
    records, notes = _walk_parameters(data)
    for rec in records:
        if rec.group_id > 0 and rec.dims and 0 in rec.dims:
            name = rec.name.decode()
            if rec.dtype == -1:
                rec.dims, rec.data = (1, 1), b" "
            else:
                rec.dims, rec.data = (1,), bytes(abs(rec.dtype))
            notes.append(f"zero-sized parameter {name} given one empty element")
    group_names = {r.name.upper() for r in records if r.group_id < 0}
    next_id = max(-r.group_id for r in records if r.group_id < 0) + 1
    for group in (b"ANALOG", b"FORCE_PLATFORM"):
        if group not in group_names:
            records.append(_Record(name=group, group_id=-next_id, locked=False))
            records.append(
                _Record(name=b"USED", group_id=next_id, locked=False, dtype=2, data=b"\x00\x00")
            )
            notes.append(f"added missing group {group.decode()} with USED = 0")
            next_id += 1
    return _rebuild_file(data, records, processor=processor), notes


def _mips_to_intel(data: bytes) -> bytes:
    """Convert a big-endian (SGI/MIPS) C3D file to Intel byte order, in memory.

    Header words and parameter values are swapped by type, the data section word by word
    (4-byte floats or 2-byte integers, as the header's scale sign says).
    """
    header = bytearray(data[:512])
    floats = {6, 10, *range(152, 188, 2)}  # 0-based word indices of float32 fields
    word = 1  # word 0 is two bytes: parameter block and 0x50
    while word < 188:  # words 189.. are event flags (bytes) and labels (chars): left alone
        if word in floats:
            header[2 * word : 2 * word + 4] = header[2 * word : 2 * word + 4][::-1]
            word += 2
        else:
            header[2 * word : 2 * word + 2] = header[2 * word : 2 * word + 2][::-1]
            word += 1
    head = bytes(header) + data[512:]
    records, _ = _walk_parameters(head, endian=">")
    for rec in records:
        if rec.group_id > 0 and rec.dtype in (2, 4):
            rec.data = np.frombuffer(rec.data, dtype=f">i{rec.dtype}").byteswap().tobytes()
    out = bytearray(_rebuild_file(head, records, processor=_INTEL))
    n_points, n_analog, first, last = struct.unpack_from("<hhHH", out, 2)
    scale = struct.unpack_from("<f", out, 12)[0]
    size = 4 if scale < 0 else 2
    start = (struct.unpack_from("<h", out, 16)[0] - 1) * 512
    frames = _point_frames(records, default=last - first + 1, endian="<")
    count = min(frames * (4 * n_points + n_analog), (len(out) - start) // size)
    block = np.frombuffer(bytes(out[start : start + count * size]), dtype=f">i{size}")
    out[start : start + count * size] = block.byteswap().tobytes()
    return bytes(out)


def _point_frames(records: list[_Record], *, default: int, endian: str) -> int:
    """POINT:FRAMES when the file carries it (int16 or float), else ``default``."""
    rec = _find(records, "POINT", "FRAMES")
    if rec is None or not rec.data:
        return default
    if rec.dtype == 2:
        return int(struct.unpack_from(endian + "H", rec.data)[0])
    if rec.dtype == 4:
        frames = struct.unpack_from(endian + "f", rec.data)[0]
        if not (math.isfinite(frames) and frames >= 0):
            raise ValueError(f"POINT:FRAMES is {frames!r}: not a frame count")
        return int(frames)
    return default


def _make_arena_quirks(data: bytes) -> bytes:
    """Turn an ezc3d-written file into the layout OptiTrack ARENA writes."""
    records, _ = _walk_parameters(data)
    point_id = next(-r.group_id for r in records if r.group_id < 0 and r.name == b"POINT")
    kept = [r for r in records if r.group_id in (point_id, -point_id)]
    for rec in kept:
        if rec.name == b"DESCRIPTIONS":
            rec.dtype, rec.dims, rec.data = -1, (0, 0), b""
    return _rebuild_file(data, kept, omit_description=frozenset({b"POINT:LABELS"}))


# --------------------------------------------------------------------------------------------
# reading


def read_c3d(path: str | Path, *, lenient: bool = False, ignore_bad_formatting: bool = False) -> C3DData:
    """Read a C3D file into pipeline layout (see :class:`C3DData`).

    ezc3d reads the file; files it refuses (OptiTrack ARENA's layout) are repaired in memory
    first (:func:`repair_parameter_section`). Conventions worked around are listed in
    ``warnings``:

    - every residual negative while coordinates exist (golf.c3d): residuals are ignored, samples
      with finite, non-(0, 0, 0) coordinates count as measured;
    - POINT:UNITS converted to mm; when the 99th percentile of ``|coordinate|`` is below 10 mm the
      data is taken to be metres whatever UNITS says (no capture volume fits in 1 cm).

    This runs ezc3d in the calling process; a corrupt file can crash it (SIGSEGV). Use
    :func:`read_c3d_isolated` for files you do not trust.

    Labels are the file's (POINT:LABELS, LABELS2, ...) exactly, without the space padding of
    C3D's fixed-width text records; a label the file repeats is made unique (``X``, ``X_2``)
    with a warning.

    Parameters
    ----------
    path : str or Path
    lenient : bool
        when the parameter section breaks the standard in a way that neither ezc3d nor
        :func:`repair_parameter_section` accepts, read it with ezc3d's ``ignore_bad_formatting``
        mode (records taken one after another, their offsets ignored), provided a walk of the
        section done that way makes sense; a warning names what was wrong. ezc3d may crash the
        process in this mode: use it through :func:`read_c3d_isolated` (which asks for it).
    ignore_bad_formatting : bool
        skip our parameter-section check and go straight to ezc3d's lenient mode, even where the
        walk above does not make sense (for tests of the crash containment).

    Raises
    ------
    InputError
        the file is missing, empty, not a C3D, big-endian (SGI/MIPS), has a corrupt parameter
        section, truncated data, no frames or no points.
    """
    import ezc3d

    path = Path(path)
    warnings: list[str] = []
    data, header = _checked(path, _read_bytes(path), warnings, lenient=lenient,
                            check_parameters=not ignore_bad_formatting)
    ignore_bad_formatting = ignore_bad_formatting or "lenient_note" in header
    try:
        if ignore_bad_formatting:
            c3d = ezc3d.c3d(str(path), ignore_bad_formatting=True)
        elif header.get("layout_notes"):
            # our walker already saw the ARENA layout: ezc3d would refuse it, repair directly
            raise _NonStandard("; ".join(header["layout_notes"]))
        elif warnings:  # converted bytes: ezc3d does not read MIPS files itself
            c3d = _load_bytes(path, data, None)
        else:
            c3d = ezc3d.c3d(str(path))
    except InputError:
        raise
    except Exception as exc:  # _NonStandard, or ezc3d's OSError/RuntimeError (iostream errors)
        try:
            repaired, notes = repair_parameter_section(data)
        except ValueError as why:
            raise InputError(
                path, f"corrupt parameter section: {why} (before repair: {_short(exc)})"
            ) from exc
        c3d = _load_bytes(path, repaired, exc)
        warnings.append("non-standard parameter section repaired in memory: " + "; ".join(notes))

    params = c3d["parameters"]
    pts = np.asarray(c3d["data"]["points"], dtype=np.float64)
    n_points, n_frames = pts.shape[1], pts.shape[2]
    if n_points == 0:
        raise InputError(path, "no points: the file holds no 3-D marker data (POINT:USED = 0)")
    if n_frames == 0:
        raise InputError(path, "no frames: the file holds no samples")
    announced = header.get("announced", 0)  # from the file; ezc3d rewrites POINT:FRAMES
    if n_frames < announced:
        frame_bytes = (4 * n_points + max(header["analog_per_frame"], 0)) * header["word"]
        tail = (len(data) - header["data_offset"]) % max(frame_bytes, 1)
        if tail:
            raise InputError(
                path,
                f"truncated: {announced} frames announced but the file ends inside frame "
                f"{n_frames + 1}",
            )
        # whole frames, fewer than announced: a wrong header more likely than a cut file
        warnings.append(
            f"the header announces {announced} frames but the file holds {n_frames} whole "
            "frames: read those"
        )
    _check_size(path, data, header, n_frames, n_points)
    markers = np.ascontiguousarray(np.transpose(pts[:3], (2, 1, 0)))  # (F, M, 3)
    residuals = np.asarray(c3d["data"]["meta_points"]["residuals"], dtype=np.float64)
    valid = np.asarray(np.isfinite(markers).all(axis=2))
    if residuals.size:
        res = residuals[0].T  # (F, M)
        raw = _raw_points(data, {**header, "frames": n_frames}) if (res < 0).all() else None
        if raw is not None and (np.isfinite(raw) & (raw != 0)).any():
            markers = raw
            valid = np.asarray(np.isfinite(raw).all(axis=2) & (raw != 0).any(axis=2))
            warnings.append(
                "every residual is negative (marked missing) although coordinates exist: "
                "residuals ignored, samples with non-zero coordinates treated as measured"
            )
        else:
            valid &= res >= 0
    markers[~valid] = np.nan

    file_units = _first_string(params["POINT"].get("UNITS", {}).get("value", []))
    unit = file_units.strip().lower()
    if unit not in _UNITS_TO_MM:
        warnings.append(
            f"POINT:UNITS is {file_units!r}, not one of {sorted(_UNITS)}: assuming mm"
            if unit
            else "POINT:UNITS is missing: assuming mm"
        )
        unit = "mm"
    markers *= _UNITS_TO_MM[unit]
    if valid.any():
        size = float(np.percentile(np.abs(markers[valid]), 99))
        if size < 10.0:
            markers *= 1000.0
            warnings.append(
                f"coordinates span only {size:.3g} mm although the units are taken as {unit}: "
                "the data looks like metres and was scaled by 1000"
            )
    _implausible_coordinates(path, markers, valid, warnings)

    rate = _round_rate(c3d["header"]["points"]["frame_rate"])
    first_frame = int(c3d["header"]["points"]["first_frame"]) + 1
    try:
        timecode_s, timecode_notes = _read_timecode(params, rate, first_frame)
    except (ValueError, TypeError, OverflowError) as exc:   # text where numbers belong
        timecode_s, timecode_notes = None, [f"the TIMECODE group could not be read ({_bounded(str(exc))})"]

    labels = _point_labels(_all_labels(params["POINT"]), n_points, warnings)

    analogs = np.asarray(c3d["data"]["analogs"], dtype=np.float64)
    analogs = analogs[0] if analogs.ndim == 3 else analogs.reshape(0, 0)
    if analogs.shape[0] == 0:
        analogs, analog_labels, analog_rate = np.zeros((0, 0)), [], 0.0
    else:
        analog_rate = _round_rate(c3d["header"]["analogs"]["frame_rate"])
        analog_labels = _all_labels(params.get("ANALOG", {}))[: analogs.shape[0]]
        analog_labels += [f"A{i + 1}" for i in range(len(analog_labels), analogs.shape[0])]
        analogs, analog_labels = _finite_channels(analogs, analog_labels, warnings)
        analog_rate = analog_rate if analog_labels else 0.0

    return C3DData(
        markers=markers,
        valid=valid,
        labels=labels,
        rate=rate,
        first_frame=first_frame,
        units="mm",
        file_units=file_units,
        analogs=np.ascontiguousarray(analogs),
        analog_labels=analog_labels,
        analog_rate=analog_rate,
        status=_read_status(path, params, n_frames, n_points),
        warnings=warnings,
        timecode_s=timecode_s,
        timecode_notes=timecode_notes,
    )


def _implausible_coordinates(path: Path, markers: np.ndarray, valid: np.ndarray,
                             warnings: list[str]) -> None:
    """Mark measured samples beyond ``LIMITS["coordinate_mm"]`` missing (in place), with a
    warning; refuse the file when they are more than ``LIMITS["implausible_share"]`` of them.

    No capture volume is 100 m across: such a coordinate is a corrupt word or a wrong unit, and
    one of them would throw every filter and fit downstream.
    """
    low, high = LIMITS["coordinate_mm"]
    beyond = valid & ((markers < low) | (markers > high)).any(axis=2)
    count = int(beyond.sum())
    if not count:
        return
    share, largest = count / max(int(valid.sum()), 1), float(np.abs(markers[beyond]).max())
    if share > LIMITS["implausible_share"][1]:
        raise InputError(path, f"{count} of {int(valid.sum())} measured samples ({100 * share:.1f}%) "
                               f"lie beyond {high / 1000:g} m (up to {largest:.3g} mm): the data, its "
                               "units or its scale are wrong (pipeline.formats.c3d.LIMITS['coordinate_mm'])")
    valid[beyond] = False
    markers[beyond] = np.nan
    warnings.append(f"{count} samples lie beyond {high / 1000:g} m (up to {largest:.3g} mm): "
                    "marked missing")


def _finite_channels(analogs: np.ndarray, labels: list[str], warnings: list[str]
                     ) -> tuple[np.ndarray, list[str]]:
    """The analog channels whose samples are all finite; the others dropped with a warning."""
    finite = np.isfinite(analogs).all(axis=1)
    if finite.all():
        return analogs, labels
    dropped = [label for label, ok in zip(labels, finite, strict=True) if not ok]
    warnings.append(f"analog channel(s) {', '.join(dropped[:8])}{', ...' if len(dropped) > 8 else ''} "
                    "hold non-finite samples (NaN or infinity): dropped")
    if not finite.any():
        return np.zeros((0, 0)), []
    return analogs[finite], [label for label, ok in zip(labels, finite, strict=True) if ok]


def _checked(path: Path, data: bytes, warnings: list[str], *, lenient: bool,
             check_parameters: bool = True, size: int | None = None) -> tuple[bytes, dict]:
    """The file's bytes (big-endian files converted) and :func:`_check_header`'s fields.

    With ``lenient``, a section our walk cannot follow by its offsets is walked record after
    record (:func:`_lenient_walk`); the header then has a ``lenient_note``, also in ``warnings``.
    ``size`` is the file's size when ``data`` holds only its first blocks.
    """
    size = len(data) if size is None else size
    mips = len(data) >= 512 and data[1] == 0x50 and _is_mips(data)
    if mips:
        try:
            data = _mips_to_intel(data)
        except (ValueError, struct.error) as why:
            raise InputError(
                path, f"big-endian SGI/MIPS C3D file that could not be converted: {why}"
            ) from why
        warnings.append("big-endian SGI/MIPS file: converted to Intel byte order in memory")
    try:
        return data, _check_header(path, data, check_parameters=check_parameters, size=size)
    except _SectionError as exc:
        if not lenient or mips:  # MIPS files were converted by our walker: nothing to retry
            raise
        header = _check_header(path, data, check_parameters=False, size=size)
        header.update(_lenient_walk(path, data, exc, header, size))
        warnings.append(header["lenient_note"])
        return data, header


class _NonStandard(Exception):
    """The parameter section breaks the standard in a way ezc3d refuses."""


def _is_mips(data: bytes) -> bool:
    start = _param_start(data)
    return 512 <= start < len(data) - 4 and data[start + 3] == _MIPS


def _read_bytes(path: Path) -> bytes:
    if not path.exists():
        raise InputError(path, "file not found")
    if path.is_dir():
        raise InputError(path, "is a folder, not a C3D file")
    if not path.is_file():  # a FIFO or a device would block the read or never end
        raise InputError(path, "not a regular file (a pipe, socket or device), not a C3D file")
    _limit(path, "the file's size in bytes", "file_bytes", max(path.stat().st_size, 512))
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(path, f"cannot be read: {exc.strerror or exc}") from exc
    if not data:
        raise InputError(path, "empty file (0 bytes)")
    return data


def _check_header(path: Path, data: bytes, *, check_parameters: bool = True,
                  size: int | None = None) -> dict:
    """Check what ezc3d takes on trust: the magic byte, the processor type, the data size, and
    (with ``check_parameters``) the header's and parameters' values against :data:`LIMITS`."""
    if len(data) < 512 or data[1] != 0x50:
        what = f"header byte 2 is 0x{data[1]:02x}" if len(data) > 1 else "1 byte long"
        if len(data) < 512 and len(data) > 1 and data[1] == 0x50:
            what = f"{len(data)} bytes, shorter than the 512-byte header"
        raise InputError(path, f"not a C3D file ({what}; a C3D header has 0x50 in byte 2)")
    start = _param_start(data)
    if start < 512 or start + 4 > len(data):
        raise InputError(
            path, f"not a C3D file (parameter section pointer {data[0]} lies outside the file)"
        )
    processor = data[start + 3]
    if processor not in (_INTEL, _DEC):
        raise InputError(path, f"not a C3D file (unknown processor type {processor})")
    n_points, n_analog, first, last = struct.unpack_from("<hhHH", data, 2)
    data_block = struct.unpack_from("<h", data, 16)[0]
    scale = _float(data[12:16], processor)
    word = 4 if scale < 0 else 2
    n_frames = last - first + 1 if last >= first else 0
    header = {
        "points": n_points,
        "analog_per_frame": n_analog,
        "frames": n_frames,
        "word": word,
        "data_offset": (data_block - 1) * 512,
        "param_offset": start,
        "processor": processor,
        "scale": scale,
        "rate": _float(data[20:24], processor),
    }
    if check_parameters:
        try:
            records, notes = _walk_parameters(data)
        except ValueError as why:
            # ezc3d spends tens of seconds refusing such sections (or crashes when told to ignore)
            raise _SectionError(path, f"corrupt parameter section: {why}") from why
        header.update(_section_fields(path, records, header, len(data) if size is None else size))
        header["layout_notes"] = notes
    return header


def _float(raw: bytes, processor: int) -> float:
    """A 4-byte float as the processor type stores it (DEC: words swapped, exponent bias 2 more)."""
    if processor == _DEC:
        return float(struct.unpack("<f", raw[2:4] + raw[0:2])[0]) / 4.0
    return float(struct.unpack("<f", raw)[0])


def _number(rec: _Record | None, processor: int) -> float | None:
    """The first value of a numeric parameter record (None: absent or empty)."""
    if rec is None:
        return None
    if rec.dtype == 4 and len(rec.data) >= 4:
        return _float(rec.data[:4], processor)
    if rec.dtype == 2 and len(rec.data) >= 2:
        return float(struct.unpack_from("<h", rec.data)[0])
    if rec.dtype == 1 and rec.data:
        return float(rec.data[0])
    return None


def _section_fields(path: Path, records: list[_Record], header: dict, size: int) -> dict:
    """The frames the file announces, checked with the header's and parameters' values against
    :data:`LIMITS` and each other, before ezc3d allocates anything from them.

    ezc3d lays out the data from POINT:USED, POINT:SCALE (its sign: float or integer words),
    ANALOG:USED and ANALOG:RATE / POINT:RATE, and reads from the header's data-start block; a
    value that is not finite, is out of bounds or disagrees with the header would make it read
    garbage (coordinates of 1e19 mm, points shifted by the analog words), so it is refused with
    the parameter named.
    """
    _limit(path, "the parameter section's record count", "parameters", len(records))
    processor = header["processor"]

    def value(group: str, name: str) -> float | None:
        return _number(_find(records, group, name), processor)

    used = value("POINT", "USED")
    if used is None and header["points"]:
        raise InputError(path, f"POINT:USED is missing (the header says {header['points']} points)")
    points = header["points"] if used is None else used
    _limit(path, "POINT:USED", "points", points)
    if used is not None and used != header["points"]:
        raise InputError(path, f"POINT:USED is {used:g} but the header says {header['points']} points")
    rate = value("POINT", "RATE")
    _limit(path, "the header's point rate", "point_rate_hz", header["rate"])
    if rate is not None:
        _limit(path, "POINT:RATE", "point_rate_hz", rate)
        if abs(rate - header["rate"]) > 1e-4 * rate:
            raise InputError(path, f"POINT:RATE is {rate:g} Hz but the header says {header['rate']:g} Hz")
    rate = header["rate"] if rate is None else rate
    scales = {"the header's scale factor": header["scale"], "POINT:SCALE": value("POINT", "SCALE")}
    for what, scale in scales.items():
        if scale is not None and not (math.isfinite(scale) and scale != 0):
            raise InputError(path, f"{what} is {scale!r}: it must be a finite, non-zero number "
                                   "(its sign says whether the data is float or integer)")
    point_scale = scales["POINT:SCALE"]
    if point_scale is not None and (point_scale < 0) != (header["scale"] < 0):
        raise InputError(path, f"POINT:SCALE ({point_scale:g}) and the header's scale factor "
                               f"({header['scale']:g}) disagree on the data format: a negative "
                               "scale means float data, a positive one integer data")
    channels = value("ANALOG", "USED") or 0.0
    _limit(path, "ANALOG:USED", "analog_channels", channels)
    per_frame = 0.0
    if channels:
        analog_rate = value("ANALOG", "RATE")
        _limit(path, "ANALOG:RATE", "analog_rate_hz", rate if analog_rate is None else analog_rate)
        ratio = (rate if analog_rate is None else analog_rate) / rate
        if ratio < 1 or abs(ratio - round(ratio)) > 1e-3:
            raise InputError(path, f"ANALOG:RATE ({analog_rate:g} Hz) is not a whole multiple of "
                                   f"POINT:RATE ({rate:g} Hz)")
        per_frame = channels * round(ratio)
        for name in ("SCALE", "OFFSET"):   # ezc3d takes one per channel: a missing one crashed it
            rec = _find(records, "ANALOG", name)
            held = math.prod(rec.dims) if rec is not None and rec.dtype != -1 else 0
            if held < channels:
                raise InputError(path, f"ANALOG:{name} " + (f"holds {held} values" if rec is not None else
                                 "is missing") + f": ANALOG:USED says {channels:g} channels, one each")
    if per_frame != header["analog_per_frame"]:
        raise InputError(path, f"the header says {header['analog_per_frame']} analog samples per "
                               f"frame, ANALOG:USED x ANALOG:RATE / POINT:RATE gives {per_frame:g}")
    if header["data_offset"] <= header["param_offset"]:
        raise InputError(path, f"the header's data start (block {header['data_offset'] // 512 + 1}) "
                               f"is not after the parameter section's start (block "
                               f"{header['param_offset'] // 512 + 1}): the data would be read from "
                               "the header's or the parameters' bytes")
    try:
        frames = _point_frames(records, default=header["frames"], endian="<")
    except ValueError as why:
        raise InputError(path, str(why)) from why
    if frames == 0 and header["frames"] == 0:
        raise InputError(path, "no frames: the file holds no samples")
    _limit(path, "the frame count", "frames", frames)
    _limit(path, "the file's size in bytes", "file_bytes", size)
    if points == 0:
        raise InputError(path, "no points: the file holds no 3-D marker data (POINT:USED = 0)")
    held_notes: list[str] = []
    held = _frames_held(path, size, header, frames, int(points), held_notes)
    return {"announced": frames, "held": held, "held_notes": held_notes, "records": records}


def _lenient_walk(path: Path, data: bytes, strict: _SectionError, header: dict, size: int) -> dict:
    """Header fields for ezc3d's lenient read, and the warning saying what was wrong.

    ezc3d's ``ignore_bad_formatting`` mode reads the records one after another; it is tried only
    when our walk done the same way makes sense (a section that does not can crash ezc3d).
    """
    try:
        records, notes = _walk_parameters(data, sequential=True)
    except ValueError as why:
        same = strict.reason.endswith(str(why))
        raise InputError(
            path,
            f"{strict.reason}; ezc3d's lenient mode (records read one after another) was not "
            + ("tried: the same walk fails there" if same else f"tried: that walk fails too ({why})"),
        ) from strict
    fields = _section_fields(path, records, header, size)
    what = strict.reason.removeprefix("corrupt parameter section: ")
    fields["lenient_note"] = (
        f"the parameter section breaks the standard ({what}); read with ezc3d's "
        f"ignore_bad_formatting mode, records taken one after another"
        + (f": {'; '.join(notes)}" if notes else "")
    )
    return fields


class _SectionError(InputError):
    """The parameter section cannot be walked by its offsets (the lenient read may still work)."""


def _check_size(path: Path, data: bytes, header: dict, n_frames: int, n_points: int) -> None:
    """ezc3d reads a truncated file without complaint (padding with garbage): check the size."""
    per_frame = 4 * n_points + max(header["analog_per_frame"], 0)
    need = header["data_offset"] + n_frames * per_frame * header["word"]
    if header["data_offset"] >= 0 and need > len(data):
        have = (len(data) - header["data_offset"]) // max(per_frame * header["word"], 1)
        raise InputError(
            path,
            f"truncated: {n_frames} frames need {need} bytes but the file has {len(data)} "
            f"(about {max(have, 0)} whole frames)",
        )


def _raw_points(data: bytes, header: dict) -> np.ndarray | None:
    """Point coordinates straight from the data section, ignoring residuals: (F, M, 3) or None.

    Intel byte order only; used when a file marks every sample missing (golf.c3d).
    """
    if header["processor"] != _INTEL or header["points"] <= 0 or header["frames"] <= 0:
        return None
    per_frame = 4 * header["points"] + header["analog_per_frame"]
    dtype = "<f4" if header["word"] == 4 else "<i2"
    count = header["frames"] * per_frame
    block = np.frombuffer(data, dtype=dtype, count=count, offset=header["data_offset"])
    block = block.reshape(header["frames"], per_frame)[:, : 4 * header["points"]]
    xyz = block.reshape(header["frames"], header["points"], 4)[:, :, :3].astype(np.float64)
    if header["word"] == 2:
        xyz *= abs(header["scale"])
    return xyz


def _load_bytes(path: Path, data: bytes, first_error: Exception | None):
    """ezc3d reads only from a path: load repaired bytes through a temporary file."""
    import ezc3d

    fd, tmp = tempfile.mkstemp(suffix=".c3d")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        return ezc3d.c3d(tmp)
    except Exception as exc:
        raise InputError(
            path,
            f"corrupt parameter section: ezc3d refuses it even after repair or conversion "
            f"({_short(exc)}"
            + (f"; before: {_short(first_error)})" if first_error is not None else ")"),
        ) from exc
    finally:
        os.unlink(tmp)


def _bounded(text: str, limit: int = 300) -> str:
    """``text`` cut to ``limit`` characters: a message quoting file content stays readable."""
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _short(exc: BaseException) -> str:
    return str(exc).replace(": iostream error", "").strip() or type(exc).__name__


def _round_rate(rate: float) -> float:
    """C3D stores rates as float32: 119.88 reads as 119.87999725; keep 7 significant digits."""
    return float(f"{float(rate):.7g}")


def _first_string(value) -> str:
    for item in list(value):
        if str(item).strip():
            return str(item).strip()
    return ""


def _all_labels(group) -> list[str]:
    labels: list[str] = []
    if "LABELS" in group:
        labels += [str(x) for x in group["LABELS"]["value"]]
    i = 2
    while f"LABELS{i}" in group:
        labels += [str(x) for x in group[f"LABELS{i}"]["value"]]
        i += 1
    return labels


def _point_labels(found: list[str], n_points: int, warnings: list[str]) -> list[str]:
    """The file's point labels, one per point, unique: missing ones are ``POINTi``, a repeated
    one gets ``_2``, ``_3`` (each with a warning)."""
    labels = found[:n_points]
    if len(labels) < n_points:
        warnings.append(f"POINT:LABELS has {len(labels)} labels for {n_points} points")
        labels += [f"POINT{i + 1}" for i in range(len(labels), n_points)]
    seen: dict[str, int] = {}
    out = []
    for label in labels:
        if label in seen:
            seen[label] += 1
            new = f"{label}_{seen[label]}"
            while new in labels:
                seen[label] += 1
                new = f"{label}_{seen[label]}"
            warnings.append(f"label {label!r} occurs more than once in the file: renamed {new!r}")
            out.append(new)
        else:
            seen[label] = 1
            out.append(label)
    return out


def _read_status(path: Path, params, n_frames: int, n_points: int) -> np.ndarray | None:
    if _PROVENANCE not in params:
        return None
    group = params[_PROVENANCE]
    try:
        shape = [_whole(x, "PROVENANCE:SHAPE") for x in np.ravel(group["SHAPE"]["value"])]
        chunks = _whole(np.ravel(group["CHUNKS"]["value"])[0], "PROVENANCE:CHUNKS")
        if shape != [n_frames, n_points]:
            raise ValueError(f"PROVENANCE:SHAPE {shape} does not match {n_frames}x{n_points}")
        if chunks == 0 or n_frames * n_points == 0:
            return np.zeros((n_frames, n_points), dtype=np.uint8)
        if f"STATUS{chunks}" not in group or f"STATUS{chunks + 1}" in group:
            raise ValueError(f"PROVENANCE:CHUNKS is {chunks} but the group holds another number of "
                             "STATUS parameters")
        runs = np.concatenate(
            [
                np.ravel(np.asarray(group[f"STATUS{i + 1}"]["value"], dtype=np.float64))
                for i in range(chunks)
            ]
        )
        return _rle_decode(runs, n_frames, n_points)
    except (KeyError, ValueError, IndexError, TypeError) as exc:
        raise InputError(path, f"corrupt PROVENANCE group: {exc}") from exc


def _whole(value: Any, what: str) -> int:
    """A parameter value that must be a whole non-negative number, as an int (ValueError if not)."""
    number = float(value)
    if not (math.isfinite(number) and number >= 0 and number == round(number)):
        raise ValueError(f"{what} is {number!r}, not a whole non-negative number")
    return round(number)


# timecode standards: name -> (timecode frames per timecode second, real frames per second)
_TC_STANDARDS: dict[str, tuple[int, float]] = {
    "FILM": (24, 24.0), "23.976": (24, 24000 / 1001), "23.98": (24, 24000 / 1001), "24": (24, 24.0),
    "PAL": (25, 25.0), "EBU": (25, 25.0), "SECAM": (25, 25.0), "CCIR": (25, 25.0), "25": (25, 25.0),
    "NTSC": (30, 30000 / 1001), "SMPTE": (30, 30000 / 1001), "EIA": (30, 30000 / 1001),
    "29.97": (30, 30000 / 1001), "30": (30, 30.0), "50": (50, 50.0), "59.94": (60, 60000 / 1001),
    "60": (60, 60.0),
}
_TC_GROUP = "TIMECODE"


def _read_timecode(params: Any, rate: float, first_frame: int) -> tuple[float | None, list[str]]:
    """The first frame's time of day from the TIMECODE group: ``(seconds since midnight, notes)``.

    ``(None, [])`` without a TIMECODE group. What is read (Vicon's exporters write the group from
    the clip's SMPTE offset, "the timecode of frame 1"; OptiTrack and Vicon count capture frames
    within a timecode frame as subframes):

    - ``STANDARD``: FILM or 24, 23.976, PAL/EBU/SECAM/CCIR or 25, NTSC/SMPTE/EIA or 29.97, 30, 50,
      59.94, 60 (NTSC counts 30 labels a second at 30000/1001 frames per second);
    - ``DROP_FRAMES``: non-zero for drop-frame counting (29.97 and 59.94 only);
    - ``SUBFRAMESPERFRAME``: capture frames per timecode frame, checked against POINT:RATE;
    - ``OFFSETS``: the timecode of frame 1, as numbers ``[HH, MM, SS, FF]`` or ``[HH, MM, SS, FF,
      SUBFRAME]``, or as text ``"HH:MM:SS:FF"`` (``;`` before FF: drop frame; ``.N``: subframe);
    - the file's first frame number, ``TRIAL:ACTUAL_START_FIELD`` (two 16-bit words, low first)
      or else the header's: the first frame lies that many capture frames minus one after frame 1.

    ``FIELD_NUMBERS`` is not used. The OFFSETS layout is an assumption (no file in the project's
    real test data carries a TIMECODE group): a layout not understood, an unknown standard, a
    timecode out of range or a SUBFRAMESPERFRAME that does not fit the rate gives a note and no
    time, never a guess.
    """
    if _TC_GROUP not in params:
        return None, []
    group = params[_TC_GROUP]

    def value(name: str) -> list[Any]:
        entry = group.get(name)
        return list(np.ravel(entry["value"])) if isinstance(entry, dict) and "value" in entry else []

    for name in ("DROP_FRAMES", "OFFSETS", "SUBFRAMESPERFRAME"):
        numbers = [v for v in value(name) if not isinstance(v, str)]
        if not all(isinstance(v, (int, float, np.number)) and math.isfinite(float(v)) for v in numbers):
            return None, [f"TIMECODE:{name} {numbers[:6]!r} holds a value that is not a finite number"]
    standard = " ".join(str(v) for v in value("STANDARD")).strip().upper()
    found = _tc_standard(standard)
    if found is None:
        return None, [f"TIMECODE:STANDARD {standard!r} is not a known timecode standard"]
    nominal, tc_rate = found
    drop_frames = value("DROP_FRAMES")
    drop = bool(drop_frames) and round(float(drop_frames[0])) != 0
    fields = _tc_fields(value("OFFSETS"))
    if fields is None:
        return None, [f"TIMECODE:OFFSETS {value('OFFSETS')!r}: not a timecode (expected HH, MM, SS, FF[, SUB])"]
    hh, mm, ss, ff, sub, text_drop = fields
    drop = drop or text_drop
    if drop and nominal not in (30, 60):
        return None, [f"TIMECODE:DROP_FRAMES set for a {standard} timecode (drop frame is 29.97 or 59.94 only)"]
    if not (0 <= hh < 24 and 0 <= mm < 60 and 0 <= ss < 60 and 0 <= ff < nominal and sub >= 0):
        return None, [f"TIMECODE:OFFSETS {hh:02d}:{mm:02d}:{ss:02d}:{ff:02d}.{sub} is out of range "
                      f"for {standard} ({nominal} frames a second)"]
    per_frame = value("SUBFRAMESPERFRAME")
    subframes = round(float(per_frame[0])) if per_frame else round(rate / tc_rate)
    if subframes < 1 or abs(subframes * tc_rate - rate) > 0.005 * rate:
        return None, [f"TIMECODE:SUBFRAMESPERFRAME {subframes} x {standard} ({tc_rate:.3f} frames/s) does "
                      f"not give the capture rate POINT:RATE {rate:g} Hz"]
    if sub >= subframes:
        return None, [f"TIMECODE:OFFSETS subframe {sub} is not below SUBFRAMESPERFRAME {subframes}"]
    frames = ((hh * 60 + mm) * 60 + ss) * nominal + ff
    if drop:  # labels ;00 and ;01 (;00 to ;03 at 60) skipped each minute but every tenth
        minutes = hh * 60 + mm
        frames -= (nominal // 15) * (minutes - minutes // 10)
    trial = params["TRIAL"] if "TRIAL" in params else {}
    start = list(np.ravel(trial["ACTUAL_START_FIELD"]["value"])) if "ACTUAL_START_FIELD" in trial else []
    whole = len(start) >= 2 and all(isinstance(v, (int, float, np.number)) and math.isfinite(float(v))
                                    for v in start[:2])
    first = round(float(start[0])) + 65536 * round(float(start[1])) if whole else first_frame
    return frames / tc_rate + sub / (subframes * tc_rate) + (first - 1) / rate, []


def _tc_standard(text: str) -> tuple[int, float] | None:
    if text in _TC_STANDARDS:
        return _TC_STANDARDS[text]
    for name, found in _TC_STANDARDS.items():   # names first, then the rates ("PAL 25", "NTSC DF")
        if name.isalpha() and name in text.split():
            return found
    return None


def _tc_fields(raw: list[Any]) -> tuple[int, int, int, int, int, bool] | None:
    """``(HH, MM, SS, FF, SUB, drop)`` from OFFSETS numbers or text, or None."""
    if len(raw) == 1 and isinstance(raw[0], str):
        text = raw[0].strip()
        drop = ";" in text
        main, _, sub = text.replace(";", ":").partition(".")
        parts = main.split(":")
        if len(parts) != 4 or not all(x.strip().isdigit() for x in parts) or (sub and not sub.isdigit()):
            return None
        hh, mm, ss, ff = (int(x) for x in parts)
        return hh, mm, ss, ff, int(sub or 0), drop
    try:
        numbers = [float(v) for v in raw]
    except (TypeError, ValueError):
        return None
    if len(numbers) not in (4, 5) or any(v != round(v) for v in numbers):
        return None
    ints = [round(v) for v in numbers] + [0]
    return ints[0], ints[1], ints[2], ints[3], ints[4], False


# --------------------------------------------------------------------------------------------
# header-only reads (preflight)


@dataclass(frozen=True)
class C3DHeader:
    """What a C3D file's header and parameter section say, without its data.

    Attributes
    ----------
    file : Path
    labels : tuple of str
        the point labels exactly as :func:`read_c3d` gives them (same rules), length ``points``.
    rate : float
        point rate, Hz (rounded as :func:`read_c3d` does).
    frames : int
        the frames the file holds (as :func:`read_c3d` reads them).
    first_frame : int
        the header's first frame number (1-based).
    points : int
    warnings : tuple of str
        what was worked around (ARENA layout, the lenient walk, repeated labels, fewer frames).
    """

    file: Path
    labels: tuple[str, ...]
    rate: float
    frames: int
    first_frame: int
    points: int
    warnings: tuple[str, ...] = ()


def read_c3d_header(path: str | Path) -> C3DHeader:
    """Read a C3D file's labels, rate and frame count from its header and parameter blocks.

    Reads the first blocks of the file only (the header, then the parameter section its first
    byte points to) and walks the section in Python (no ezc3d, so nothing can crash); the frame
    count is checked against the file's size. Big-endian (SGI/MIPS) files are read whole and
    converted. A section that only ezc3d's lenient mode reads is walked the same way, with a
    warning (the full read, :func:`read_c3d_isolated`, does the same).

    Raises
    ------
    InputError
        as :func:`read_c3d` would for the same file: missing, not a regular file, empty, not a
        C3D, corrupt parameter section, truncated, no frames or no points.
    """
    path = Path(path)
    try:
        return _read_header(path)
    except (ValueError, IndexError, struct.error) as exc:  # bytes no check above foresaw
        raise InputError(path, f"unreadable header or parameter section ({exc})") from exc


def read_c3d_headers(paths: Sequence[str | Path]) -> dict[Path, C3DHeader | InputError]:
    """:func:`read_c3d_header` for each file: its header, or the InputError saying why not.

    Runs in the calling process: the reads are pure Python over the first blocks of each file
    (no ezc3d, so no crash to contain), and a path that is not a regular file (a FIFO,
    ``/dev/zero``) is refused before it is opened. About 1 ms a file for the lab's ARENA takes,
    against 100 ms for ezc3d's full read (``benchmarks/bench_c3d_headers.py``).

    Examples
    --------
    >>> found = read_c3d_headers(["take1.c3d", "missing.c3d"])
    >>> found[Path("missing.c3d")].reason
    'file not found'
    """
    out: dict[Path, C3DHeader | InputError] = {}
    for item in paths:
        path = Path(item)
        try:
            out[path] = read_c3d_header(path)
        except InputError as exc:
            out[path] = exc
    return out


def _read_header(path: Path) -> C3DHeader:
    if not path.exists() or path.is_dir() or not path.is_file():
        _read_bytes(path)  # raises the same error read_c3d would
    size = path.stat().st_size
    if size == 0:
        raise InputError(path, "empty file (0 bytes)")
    with open(path, "rb") as fh:  # the header, then up to the end of the parameter section
        data = fh.read(512)
        if len(data) == 512 and data[1] == 0x50 and data[0] >= 2:
            fh.seek(_param_start(data))
            blocks = fh.read(4)[2:3] or b"\x01"
            fh.seek(512)
            data += fh.read(_param_start(data) - 512 + max(blocks[0], 1) * 512)
            if _is_mips(data):  # converted whole: every word is swapped
                fh.seek(0)
                data = fh.read()
    warnings: list[str] = []
    data, header = _checked(path, data, warnings, lenient=True, size=size)
    if header.get("layout_notes"):
        warnings.append("non-standard parameter section: " + "; ".join(header["layout_notes"]))
    records, points, frames = header["records"], header["points"], header["held"]
    warnings += header["held_notes"]
    found: list[str] = []
    for name in ["LABELS", *(f"LABELS{i}" for i in range(2, 100))]:
        rec = _find(records, "POINT", name)
        if rec is None:
            break
        found += _text_values(rec)
    labels = _point_labels(found, points, warnings)
    first, _ = struct.unpack_from("<HH", data, 6)
    return C3DHeader(file=path, labels=tuple(labels), rate=_round_rate(header["rate"]), frames=frames,
                     first_frame=max(int(first), 1), points=points, warnings=tuple(warnings))


def _frames_held(path: Path, size: int, header: dict, announced: int, points: int,
                 warnings: list[str]) -> int:
    """The whole frames a file of ``size`` bytes holds of the ``announced`` ones (read_c3d's
    rule: fewer whole frames is a warning, a file ending inside a frame is truncated)."""
    frame_bytes = (4 * points + max(header["analog_per_frame"], 0)) * header["word"]
    room = max(size - header["data_offset"], 0)
    held = min(announced, room // max(frame_bytes, 1))
    if held == 0:
        raise InputError(path, "no frames: the file holds no samples")
    if held < announced:
        if room % max(frame_bytes, 1):
            raise InputError(
                path,
                f"truncated: {announced} frames announced but the file ends inside frame "
                f"{held + 1}",
            )
        warnings.append(
            f"the header announces {announced} frames but the file holds {held} whole "
            "frames: read those"
        )
    return held


def _text_values(rec: _Record) -> list[str]:
    """A character parameter's strings as ezc3d gives them: UTF-8 (undecodable bytes kept as
    surrogate escapes), the space padding at the end removed."""
    if rec.dtype != -1 or not rec.dims:
        return []
    width = rec.dims[0]
    count = int(np.prod(rec.dims[1:])) if len(rec.dims) > 1 else 1
    return [
        rec.data[i * width : (i + 1) * width].decode("utf-8", "surrogateescape").rstrip(" ")
        for i in range(count)
    ]


_CHILD_INPUT_ERROR = 3
_CHILD_FAILED = 4


def read_c3d_isolated(
    path: str | Path,
    *,
    timeout_s: float = 120,
    lenient: bool = True,
    ignore_bad_formatting: bool = False,
) -> C3DData:
    """:func:`read_c3d` in a child process, so that an ezc3d crash cannot take the caller down.

    Uses ``subprocess`` (not multiprocessing: daemonic dask workers cannot have children). The
    child writes the arrays to a temporary ``.npz`` that is read back here. Unlike
    :func:`read_c3d`, the lenient read is on by default (``lenient``): a file whose parameter
    section only ezc3d's ``ignore_bad_formatting`` mode reads is read that way, with a warning.

    Raises
    ------
    InputError
        as :func:`read_c3d`, plus "ezc3d crashed (SIGSEGV) while reading ..." when the child dies
        of a signal (with what is wrong with the parameter section, where our walk finds it),
        "the C3D reader failed (exit 4): <exception>" for an error no check foresaw (one line,
        at most 300 characters), and a timeout after ``timeout_s`` seconds. The header and
        parameter checks (:func:`read_c3d_header`, :data:`LIMITS`) run here first, so a file they
        refuse starts no child.

    Examples
    --------
    >>> read_c3d_isolated("bad_parameter_section.c3d", ignore_bad_formatting=True)
    Traceback (most recent call last):
    pipeline.errors.InputError: bad_parameter_section.c3d: ezc3d crashed (SIGSEGV) while ...
    """
    from pipeline.formats.artifacts import load_npz

    path = Path(path).absolute()
    if not ignore_bad_formatting:
        # Pure Python over the first blocks: a file the limits or the header checks refuse is
        # refused here, before a child is started or anything is allocated for it.
        read_c3d_header(path)
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    with tempfile.TemporaryDirectory(prefix="c3d_read_") as tmp:
        out = Path(tmp) / "c3d.npz"
        try:
            proc = subprocess.run(
                [
                    sys.executable, "-m", "pipeline.formats.c3d", "--to-npz", str(out), str(path),
                    *(["--ignore-bad-formatting"] if ignore_bad_formatting else []),
                    *(["--lenient"] if lenient else []),
                ],
                capture_output=True,
                text=True,
                timeout=timeout_s,
                env=env,
                cwd=root,
                check=False,
            )
        except subprocess.TimeoutExpired as exc:
            raise InputError(path, f"reading took longer than {timeout_s} s; gave up") from exc
        if proc.returncode < 0:
            problem = _section_problem(path)
            raise InputError(
                path,
                f"ezc3d crashed ({_signal_name(-proc.returncode)}) while reading the file"
                + (" in its lenient mode (ignore_bad_formatting)" if ignore_bad_formatting else "")
                + (f"; {problem}" if problem else "")
                + "; the file is most likely corrupt",
            )
        lines = proc.stderr.strip().splitlines()
        if proc.returncode == _CHILD_INPUT_ERROR:
            raise InputError(path, _bounded(lines[-1]) if lines else "unreadable")
        if proc.returncode != 0 or not out.exists():
            tail = _bounded(lines[-1]) if lines else "no message"
            raise InputError(path, f"the C3D reader failed (exit {proc.returncode}): {tail}")
        arrays, meta = load_npz(out)
    return C3DData(
        markers=arrays["markers"],
        valid=arrays["valid"],
        analogs=arrays["analogs"],
        status=arrays.get("status"),
        **meta,
    )


def write_c3d_isolated(
    path: str | Path,
    markers: np.ndarray,
    labels: list[str] | tuple[str, ...],
    rate: float,
    *,
    timeout_s: float = 120,
    **options: Any,
) -> None:
    """:func:`write_c3d` in a child process.

    ezc3d 1.7's writer keeps about 1.5 MB of memory per file written, for good: a long-lived
    worker that writes a cleaned C3D per take would grow with the corpus. The child takes the
    leak with it. Options are those of :func:`write_c3d`.
    """
    _check_labels(labels, "labels")   # here, so a label C3D cannot hold is a ValueError naming it
    from pipeline.formats.artifacts import save_npz

    arrays = {"markers": np.asarray(markers, dtype=np.float64)}
    for name in ("analogs", "status"):
        if options.get(name) is not None:
            arrays[name] = np.asarray(options.pop(name))
    options.pop("analogs", None)
    options.pop("status", None)
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    with tempfile.TemporaryDirectory(prefix="c3d_write_") as tmp:
        request = Path(tmp) / "request.npz"
        save_npz(request, {"labels": list(labels), "rate": float(rate), "options": options}, **arrays)
        try:
            proc = subprocess.run(
                [sys.executable, "-m", "pipeline.formats.c3d", "--from-npz", str(request), str(Path(path).absolute())],
                capture_output=True, text=True, timeout=timeout_s, env=env, cwd=root, check=False,
            )
        except subprocess.TimeoutExpired as exc:
            raise OSError(f"writing {path} took longer than {timeout_s} s; gave up") from exc
    if proc.returncode != 0:
        lines = proc.stderr.strip().splitlines()
        raise OSError(f"writing {path} failed in the C3D writer (exit {proc.returncode}): "
                      f"{lines[-1] if lines else 'no message'}")


def _section_problem(path: Path) -> str | None:
    """What our (pure Python, crash-free) parameter-section walk finds wrong with a file, if any."""
    try:
        data = _read_bytes(path)
        if not _is_mips(data):
            _check_header(path, data)
    except InputError as exc:
        return exc.reason
    except (ValueError, IndexError, struct.error) as exc:
        return f"unreadable header ({exc})"
    return None


def _signal_name(number: int) -> str:
    import signal

    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def _main(argv: list[str] | None = None) -> int:
    """Child side of :func:`read_c3d_isolated` and :func:`write_c3d_isolated`."""
    from pipeline.formats.artifacts import save_npz

    parser = argparse.ArgumentParser(prog="python -m pipeline.formats.c3d")
    parser.add_argument("--to-npz", help="read PATH; write its arrays here")
    parser.add_argument("--from-npz", help="write PATH from the arrays and options here")
    parser.add_argument("path")
    parser.add_argument("--ignore-bad-formatting", action="store_true")
    parser.add_argument("--lenient", action="store_true")
    args = parser.parse_args(argv)
    if args.from_npz:
        from pipeline.formats.artifacts import load_npz

        arrays, meta = load_npz(args.from_npz)
        write_c3d(args.path, arrays["markers"], meta["labels"], meta["rate"], analogs=arrays.get("analogs"),
                  status=arrays.get("status"), **meta["options"])
        return 0
    if not args.to_npz:
        parser.error("one of --to-npz or --from-npz is required")
    try:
        c3d = read_c3d(args.path, lenient=args.lenient, ignore_bad_formatting=args.ignore_bad_formatting)
    except InputError as exc:
        sys.stderr.write(exc.reason.replace("\n", " ") + "\n")
        return _CHILD_INPUT_ERROR
    except Exception as exc:   # bytes no check foresaw (MemoryError under a limit among them): one line
        sys.stderr.write(f"{type(exc).__name__}: {_bounded(str(exc))}".replace("\n", " ") + "\n")
        return _CHILD_FAILED
    arrays = {"markers": c3d.markers, "valid": c3d.valid, "analogs": c3d.analogs}
    if c3d.status is not None:
        arrays["status"] = c3d.status
    meta = {
        "labels": c3d.labels,
        "rate": c3d.rate,
        "first_frame": c3d.first_frame,
        "units": c3d.units,
        "file_units": c3d.file_units,
        "analog_labels": c3d.analog_labels,
        "analog_rate": c3d.analog_rate,
        "warnings": c3d.warnings,
        "timecode_s": c3d.timecode_s,
        "timecode_notes": c3d.timecode_notes,
    }
    save_npz(args.to_npz, meta, **arrays)
    return 0


if __name__ == "__main__":
    sys.exit(_main())
