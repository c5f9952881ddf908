"""Align stage: ``raw.npz`` and ``clean.npz`` -> ``alignment.json`` and one clip per sentence.

The alignment is :func:`pipeline.mocap.alignment.align_take` (offset, drift, segments) and the
clips :func:`pipeline.mocap.alignment.cut_clips`; this adapter reads the take's manifest entry
(sentences, ranges, a manual offset), saves each :class:`pipeline.artifacts.SentenceClip` as
``<S>.npz`` with its audio as ``<S>.wav`` (16-bit PCM at the output audio rate), and the
alignment record.

A take whose offset is uncertain (``sync_uncertain`` in the alignment's flags) goes where the
corpus's ``on_uncertain_sync`` says (:func:`pipeline.mocap.sync_policy.sync_verdict`): ``flag`` cuts
its clips (the flag goes on to QA and the dashboard); ``fail`` raises
:class:`~pipeline.errors.InputError` naming the WAV, the confidence, the threshold and the
candidate offsets; ``manual`` writes ``alignment.json`` with ``status: held`` and what a person
needs to decide, and raises :class:`~pipeline.errors.WaitingForInput`: the engine holds the take
(no clips, nothing below it runs) until the manifest gives ``offset_ms``, which is in this stage's
cache key (``reads: take.offset_ms``), so the next run aligns it with that offset.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import CleanTake, RawTake
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError, StageError, WaitingForInput
from pipeline.formats.artifacts import save_json
from pipeline.formats.wav import write_wav
from pipeline.mocap.alignment import AlignParams, AlignResult, TakeScript, align_take, cut_clips
from pipeline.mocap.sync_policy import FAIL, HOLD, SyncVerdict, sync_verdict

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
    result = align_take(clean, raw, p, script=TakeScript.from_entry(take), source=wav, take=take_id,
                        roles=(ctx.markerset or {}).get("roles"))
    verdict = sync_verdict(result.alignment, p)
    if verdict.action == FAIL:
        raise InputError(wav, verdict.reason(), take=take_id)
    out = Path(ctx.out_dir)
    record = _record(result, verdict, take_id, clean.rate, p)
    if verdict.action == HOLD:
        sentences = list(take.get("sentences") or [])
        waiting = {**verdict.to_dict(), "needs": "offset_ms", "sentences": sentences, "wav": wav}
        save_json(out / "alignment.json", {**record, "status": "held", "waiting": waiting})
        raise WaitingForInput(wav, verdict.reason(), needs="take.offset_ms", take=take_id, details=waiting)
    try:
        cuts = cut_clips(result, clean, p, take=take_id)
    except ValueError as exc:
        raise StageError("align", ctx.item, str(exc)) from exc
    for cut in cuts:
        cut.clip.save(out, name=f"{cut.clip.sentence}.npz")
        write_wav(out / f"{cut.clip.sentence}.wav", np.clip(cut.audio, -1.0, 1.0), p.audio_rate, subtype="PCM_16")
    save_json(out / "alignment.json", {**record, "status": "cut"})
    return {"offset_ms": record["offset_ms"], "drift_ppm": record["drift_ppm"],
            "confidence": record["confidence"], "method": result.alignment.method,
            "sentences": len(cuts), "flags": list(result.alignment.flags)}


def _record(result: AlignResult, verdict: SyncVerdict, take_id: str | None, rate: float,
            p: AlignParams) -> dict[str, Any]:
    """``alignment.json`` but for ``status``: the alignment, the take, its rates, and the sync
    verdict's threshold and whether the offset is uncertain (the QA finding's figures)."""
    record = result.alignment.to_dict()
    record.update(take=take_id, rate=rate, fps=p.fps, audio_rate=p.audio_rate, **verdict.record_fields())
    return record
