"""Align stage: ``raw.npz`` and ``clean.npz`` -> ``alignment.json`` and one clip per sentence.

The alignment is :func:`pipeline.mocap.alignment.align_take` (offset, drift, segments) and the
clips :func:`pipeline.mocap.alignment.cut_clips`; this adapter reads the take's manifest entry
(sentences, ranges, a manual offset), saves each :class:`pipeline.artifacts.SentenceClip` as
``<S>.npz`` with its audio as ``<S>.wav`` (16-bit PCM at the output audio rate), and the
alignment record.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import CleanTake, RawTake
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError, StageError
from pipeline.formats.artifacts import save_json
from pipeline.formats.wav import write_wav
from pipeline.mocap.alignment import AlignParams, TakeScript, align_take, cut_clips

__all__ = ["Params", "run_item"]

Params = AlignParams


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Align one take: read raw.npz and clean.npz, write alignment.json and per-sentence clips."""
    p: AlignParams = ctx.params
    take = ctx.take or {}
    take_id = take.get("id")
    raw = RawTake.load(Path(ctx.inputs["raw"]))
    clean = CleanTake.load(Path(ctx.inputs["clean"]))
    wav = raw.wav or "audio"       # the take's WAV, as ingest read it (errors name it)
    if raw.audio.size == 0 or not raw.audio_rate:
        raise InputError(wav, "no audio: the WAV is missing or unreadable", take=take_id)
    result = align_take(clean, raw, p, script=TakeScript.from_entry(take), source=wav, take=take_id)
    try:
        cuts = cut_clips(result, clean, p, take=take_id)
    except ValueError as exc:
        raise StageError("align", ctx.item, str(exc)) from exc
    out = Path(ctx.out_dir)
    for cut in cuts:
        cut.clip.save(out, name=f"{cut.clip.sentence}.npz")
        write_wav(out / f"{cut.clip.sentence}.wav", np.clip(cut.audio, -1.0, 1.0), p.audio_rate, subtype="PCM_16")
    record = result.alignment.to_dict()
    record.update(take=take_id, rate=clean.rate, fps=p.fps, audio_rate=p.audio_rate)
    save_json(out / "alignment.json", record)
    return {"offset_ms": record["offset_ms"], "drift_ppm": record["drift_ppm"],
            "confidence": record["confidence"], "method": result.alignment.method,
            "sentences": len(cuts), "flags": list(result.alignment.flags)}
