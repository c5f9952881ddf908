"""Ingest: one take's C3D and WAV into ``raw.npz`` in the marker set's order.

Works in ``markers (F, M, 3)`` float64 millimetres (NaN where missing), ``valid (F, M)`` bool,
``analogs (A, N)`` and ``audio (S,) or (S, C)`` float32. File reading lives in
:mod:`pipeline.formats.c3d` and :mod:`pipeline.formats.wav`; this module only checks and reorders.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.engine.item import ItemContext
from pipeline.errors import InputError
from pipeline.formats.c3d import C3DData, normalise_label, read_c3d, read_c3d_isolated
from pipeline.formats.wav import WavData, read_wav

__all__ = ["RawTake", "ingest_take", "run_item"]


@dataclass(frozen=True)
class RawTake:
    """A take as captured, markers in the marker set's order.

    Attributes
    ----------
    markers : (F, M, 3) ndarray
        float64 mm, NaN where missing.
    valid : (F, M) ndarray
        bool.
    labels : tuple of M str
        the marker set's labels, in its order.
    rate : float
        capture rate, Hz.
    first_frame : int
        C3D header's first frame number (1-based).
    analogs : (A, N) ndarray
        float64; (0, 0) when the C3D has none.
    analog_labels : tuple of A str
    analog_rate : float
    audio : (S,) or (S, C) ndarray
        float32.
    audio_rate : int
    file_labels : tuple of M str
        the C3D's own label of each marker (before ``label_map``), for reports.
    warnings : tuple of str
        from the C3D reader and from matching.
    """

    markers: np.ndarray
    valid: np.ndarray
    labels: tuple[str, ...]
    rate: float
    first_frame: int
    analogs: np.ndarray
    analog_labels: tuple[str, ...]
    analog_rate: float
    audio: np.ndarray
    audio_rate: int
    file_labels: tuple[str, ...] = ()
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @property
    def frames(self) -> int:
        return int(self.markers.shape[0])

    @property
    def gap_share(self) -> float:
        return float(1.0 - self.valid.mean()) if self.valid.size else 0.0

    @property
    def audio_channels(self) -> int:
        return 1 if self.audio.ndim == 1 else int(self.audio.shape[1])


def ingest_take(
    c3d: C3DData,
    wav: WavData,
    *,
    labels: Sequence[str],
    label_map: Mapping[str, str] | None = None,
    allow_extra_markers: bool = False,
    c3d_file: str | Path = "<c3d>",
    take: str | None = None,
) -> RawTake:
    """Match the C3D's markers to the marker set and reorder them into its order.

    A file label matches a canonical label when their normalised forms
    (:func:`pipeline.formats.c3d.normalise_label`) are equal, after ``label_map`` renames it.

    Parameters
    ----------
    c3d : C3DData
    wav : WavData
    labels : sequence of M str
        the marker set's labels, in order.
    label_map : mapping of str to str, optional
        file label -> canonical label; keys are matched in normalised form.
    allow_extra_markers : bool
        when False, a marker in the file that the marker set does not name is an error; when
        True it is dropped (and listed in ``warnings``).
    c3d_file, take : for error messages.

    Raises
    ------
    InputError
        naming the marker set's labels the file lacks, the file's extra labels, or labels that
        two file markers both map to.
    ValueError
        on an empty or duplicated ``labels``.
    """
    canon = [normalise_label(x) for x in labels]
    if not canon or len(set(canon)) != len(canon):
        raise ValueError(f"`labels` must be non-empty and unique, got {list(labels)}")
    rename = {normalise_label(k): normalise_label(v) for k, v in (label_map or {}).items()}
    mapped = [rename.get(x, x) for x in c3d.labels]
    index: dict[str, int] = {}
    doubles = []
    for i, label in enumerate(mapped):
        if label in index:
            doubles.append(label)
        index[label] = i
    if doubles:
        raise InputError(
            c3d_file, f"markers {sorted(set(doubles))} occur more than once in the file",
            take=take,
        )
    missing = [x for x in canon if x not in index]
    extra = [c3d.original_labels[i] for i, x in enumerate(mapped) if x not in set(canon)]
    if missing:
        hint = f"; the file has {_listing(extra)} the marker set does not name" if extra else ""
        raise InputError(
            c3d_file, f"missing markers {_listing(missing)} of the marker set{hint}", take=take
        )
    warnings = list(c3d.warnings)
    if extra and not allow_extra_markers:
        raise InputError(
            c3d_file,
            f"unexpected markers {_listing(extra)} not in the marker set "
            "(set allow_extra_markers or map them with label_map)",
            take=take,
        )
    if extra:
        warnings.append(f"dropped markers not in the marker set: {_listing(extra)}")
    order = np.array([index[x] for x in canon], dtype=np.int64)
    markers = np.ascontiguousarray(c3d.markers[:, order])
    valid = np.ascontiguousarray(c3d.valid[:, order])
    markers[~valid] = np.nan
    if not valid.any():
        raise InputError(
            c3d_file, f"no marker data: every marker is missing in all {valid.shape[0]} frames", take=take
        )
    return RawTake(
        markers=markers,
        valid=valid,
        labels=tuple(labels),
        rate=float(c3d.rate),
        first_frame=int(c3d.first_frame),
        analogs=c3d.analogs if c3d.analogs.size else np.zeros((0, 0)),
        analog_labels=tuple(c3d.analog_labels),
        analog_rate=float(c3d.analog_rate),
        audio=np.asarray(wav.audio, dtype=np.float32),
        audio_rate=int(wav.rate),
        file_labels=tuple(c3d.original_labels[i] for i in order),
        warnings=tuple(warnings),
    )


def _listing(names: Sequence[str], limit: int = 12) -> str:
    shown = ", ".join(names[:limit])
    return f"[{shown}{', ...' if len(names) > limit else ''}] ({len(names)})"


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Engine entry point: ``ctx.inputs["c3d"]``, ``ctx.inputs["wav"]`` -> ``raw.npz``.

    Parameters (``ctx.params``): ``allow_extra_markers`` (bool), ``label_map`` (dict),
    ``isolate`` (bool, default True: read the C3D in a child process so an ezc3d crash fails
    this item only), ``timeout_s``.
    """
    from pipeline.formats.artifacts import save_npz
    from pipeline.mocap.markerset import LABELS

    take_id = (ctx.take or {}).get("id")
    c3d_path = Path(ctx.inputs["c3d"])
    wav_path = Path(ctx.inputs["wav"])
    params = ctx.params or {}
    labels = list((ctx.markerset or {}).get("labels") or LABELS)
    try:
        if params.get("isolate", True):
            c3d = read_c3d_isolated(c3d_path, timeout_s=float(params.get("timeout_s", 120)))
        else:
            c3d = read_c3d(c3d_path)
        wav = read_wav(wav_path)
    except InputError as exc:
        raise InputError(exc.file, exc.reason, take=take_id) from exc
    raw = ingest_take(
        c3d,
        wav,
        labels=labels,
        label_map=params.get("label_map") or None,
        allow_extra_markers=bool(params.get("allow_extra_markers", False)),
        c3d_file=c3d_path,
        take=take_id,
    )
    meta = {
        "labels": list(raw.labels),
        "file_labels": list(raw.file_labels),
        "rate": raw.rate,
        "units": "mm",
        "frames": raw.frames,
        "first_frame": raw.first_frame,
        "analog_rate": raw.analog_rate,
        "analog_labels": list(raw.analog_labels),
        "audio_rate": raw.audio_rate,
        "audio_channels": raw.audio_channels,
        "c3d": str(c3d_path),
        "wav": str(wav_path),
        "warnings": list(raw.warnings),
    }
    save_npz(
        ctx.out_dir / "raw.npz",
        meta,
        markers=raw.markers,
        valid=raw.valid,
        analogs=raw.analogs,
        audio=raw.audio,
    )
    return {
        "frames": raw.frames,
        "rate": raw.rate,
        "gap_share": raw.gap_share,
        "duration_s": raw.frames / raw.rate,
        "audio_duration_s": raw.audio.shape[0] / raw.audio_rate,
        "warnings": len(raw.warnings),
    }
