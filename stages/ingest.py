"""Ingest stage: one take's C3D and WAV into ``raw.npz`` (a :class:`pipeline.artifacts.RawTake`).

The files are read by :mod:`pipeline.formats.c3d` and :mod:`pipeline.formats.wav`; the markers are
matched to the corpus's marker set and reordered by :func:`pipeline.mocap.matching.ingest_take`.

A take without a WAV (none declared, the input is None) has no audio: ``audio`` of shape (0,),
``audio_rate`` 0 and ``wav`` "". A declared WAV missing on disk reaches this stage only when the
take can do without it (``offset_ms`` and ``ranges``, :func:`pipeline.engine.manifests.audio_waivable`):
the take then has no audio, ``wav`` names the missing file, and a warning says so (align marks
it ``audio_missing``).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from pipeline.engine.item import ItemContext
from pipeline.errors import InputError
from pipeline.formats.c3d import C3DData, read_c3d, read_c3d_isolated
from pipeline.formats.wav import WavData, read_wav
from pipeline.mocap.markerset import LABELS
from pipeline.mocap.matching import IngestParams, ingest_take

__all__ = ["Params", "run_item"]

Params = IngestParams


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Engine entry point: ``ctx.inputs["c3d"]``, ``ctx.inputs["wav"]`` (None: no audio) -> ``raw.npz``.

    The C3D is read in a child process unless ``isolate`` is off, so an ezc3d crash fails this
    item only. Errors name the take and the file.
    """
    p = _params(ctx)
    take_id = (ctx.take or {}).get("id")
    c3d_path = Path(ctx.inputs["c3d"])
    wav_path = None if ctx.inputs.get("wav") is None else Path(ctx.inputs["wav"])
    c3d, wav = _read(c3d_path, wav_path, p, take_id)
    markers = ctx.markerset or {}
    raw = ingest_take(
        c3d, wav, labels=list(markers.get("labels") or LABELS), optional=tuple(markers.get("ignore") or ()),
        label_map=p.label_map or None, allow_extra_markers=p.allow_extra_markers,
        c3d_file=c3d_path, wav_file=wav_path or "", take=take_id,
    )
    if wav is None and wav_path is not None:
        raw = replace(raw, warnings=(*raw.warnings, f"WAV not found: {wav_path}; the take is processed "
                                                    "without audio (its offset_ms and ranges)"))
    raw.save(ctx.out_dir)
    return {
        "frames": raw.frames,
        "rate": raw.rate,
        "gap_share": raw.gap_share,
        "duration_s": raw.frames / raw.rate,
        "audio_duration_s": raw.audio.shape[0] / raw.audio_rate if raw.audio_rate else 0.0,
        "warnings": len(raw.warnings),
    }


def _params(ctx: ItemContext) -> IngestParams:
    params: IngestParams = ctx.params
    return params


def _read(c3d_path: Path, wav_path: Path | None, p: IngestParams, take_id: str | None
          ) -> tuple[C3DData, WavData | None]:
    """The C3D and the WAV; no WAV when none is declared or the declared one is not on disk (the
    planner lets only a take that can do without it through)."""
    try:
        # In-process (isolate: false) there is no lenient read: ezc3d could crash the worker.
        c3d = read_c3d_isolated(c3d_path, timeout_s=p.timeout_s) if p.isolate else read_c3d(c3d_path)
        if wav_path is None or not wav_path.exists():
            return c3d, None
        return c3d, read_wav(wav_path)
    except InputError as exc:
        raise InputError(exc.file or c3d_path, exc.reason, take=take_id) from exc
