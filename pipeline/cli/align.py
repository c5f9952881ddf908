"""``python -m pipeline align TAKE.c3d TAKE.wav [--corpus CORPUS.yaml] [--json]``: align one take
outside the engine.

Reads the C3D (:func:`pipeline.formats.c3d.read_c3d_isolated`) and the WAV
(:func:`pipeline.formats.wav.read_wav`), cleans the take (:func:`pipeline.mocap.cleaning.clean_take`,
head-stabilised when the file holds at least three of the marker set's head markers) and runs
:func:`pipeline.mocap.alignment.align_take`. Nothing is written. Parameters are the defaults of
:class:`~pipeline.mocap.alignment.AlignParams` and :class:`~pipeline.mocap.cleaning.CleanParams`,
or with a corpus manifest what a run of that corpus gives its ``align`` and ``clean`` stages (and
its marker set's head markers), then ``params`` overrides of the align parameters.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pipeline.errors import InputError
from pipeline.mocap import markerset

__all__ = ["align_files", "format_alignment"]


def align_files(c3d_path: str | Path, wav_path: str | Path, params: Mapping[str, Any] | None = None, *,
                sentences: list[str] | None = None, corpus: str | Path | None = None) -> dict[str, Any]:
    """Offset, drift, confidence, method and sentence segments of one C3D + WAV pair.

    Parameters
    ----------
    c3d_path, wav_path : path
    params : mapping, optional
        Align parameters overriding the defaults (or the corpus's values).
    sentences : list of str, optional
        Sentence ids in order; None names every detected sentence ``s01, s02, ...``.
    corpus : path, optional
        A corpus manifest whose ``align`` and ``clean`` parameters and marker set to use.

    Returns
    -------
    dict
        ``{"offset_ms", "drift_ppm", "confidence", "method", "segments": [...], "flags": [...],
        "details": {...}, "sync_threshold", "sync_uncertain", "on_uncertain_sync", "c3d", "wav",
        "rate", "frames"}`` as in ``alignment.json``; an uncertain take also has
        ``sync_verdict`` (:meth:`pipeline.mocap.sync_policy.SyncVerdict.to_dict` and its
        ``reason``): what a corpus run would do with it.

    Raises
    ------
    InputError
        Unreadable C3D or WAV, silent or short WAV, too many channels, no speech, or speech
        regions that do not match ``sentences``.
    ManifestError
        The corpus is not valid, or a parameter is unknown or has a bad value.
    """
    from pipeline.cli.clean import corpus_params
    from pipeline.formats.c3d import read_c3d_isolated
    from pipeline.formats.wav import read_wav
    from pipeline.mocap.alignment import AlignParams, TakeScript, align_take
    from pipeline.mocap.cleaning import CleanParams, clean_take
    from pipeline.mocap.matching import capture_take, resolve_labels
    from pipeline.mocap.sync_policy import sync_verdict

    p, clean_p, head_labels = AlignParams(), CleanParams(), tuple(markerset.HEAD)
    roles = None   # Table 1's labels name the lips and jaw
    if corpus is not None:
        p, ms = corpus_params(corpus, "align")
        clean_p, _ = corpus_params(corpus, "clean")
        head_labels, roles = tuple(ms.get("head") or ()), ms.get("roles")
    if params:
        p = AlignParams.from_mapping({**p.to_dict(), **params}, file="--params", key="align")
    c3d_path, wav_path = Path(c3d_path), Path(wav_path)
    data = read_c3d_isolated(c3d_path)   # a child process: an ezc3d crash, and the lenient read
    if data.frames < 2:
        raise InputError(c3d_path, f"holds {data.frames} frames, nothing to align")
    chosen = clean_p.head_labels if clean_p.head_labels is not None else head_labels
    head = resolve_labels(chosen, data.labels, source=c3d_path, what="head label", missing_ok=True)
    raw = capture_take(data, read_wav(wav_path), c3d_file=c3d_path, wav_file=wav_path)
    cleaned = clean_take(raw, dataclasses.replace(clean_p, head_labels=head if len(head) >= 3 else ()))
    script = TakeScript(sentences=tuple(sentences) if sentences else None)
    alignment = align_take(cleaned, raw, p, script=script, source=str(wav_path), roles=roles).alignment
    verdict = sync_verdict(alignment, p)
    out = alignment.to_dict()
    out.update(c3d=str(c3d_path), wav=str(wav_path), rate=data.rate, frames=data.frames, **verdict.record_fields())
    if verdict.uncertain:
        out["sync_verdict"] = {**verdict.to_dict(), "reason": verdict.reason()}
    return out


def format_alignment(result: dict[str, Any]) -> str:
    """A short human-readable table of :func:`align_files`' result."""
    lines = [
        f"offset {result['offset_ms']:+.2f} ms  drift {result['drift_ppm']:+.1f} ppm  "
        f"confidence {result['confidence']:.3f}  method {result['method']}",
        f"{'sentence':<12}{'frames':>16}{'audio s':>20}",
    ]
    for seg in result["segments"]:
        frames = f"{seg['frame_start']}-{seg['frame_end']}"
        audio = f"{seg['audio_start_s']:.3f}-{seg['audio_end_s']:.3f}"
        lines.append(f"{seg['sentence']:<12}{frames:>16}{audio:>20}")
    if result.get("flags"):
        lines.append("flags: " + ", ".join(result["flags"]))
    verdict = result.get("sync_verdict")
    if verdict:
        lines.append(f"in a corpus run (on_uncertain_sync: {verdict['policy']}) this take would "
                     f"{_WOULD[verdict['action']]}: {verdict['reason']}")
    return "\n".join(lines)


_WOULD = {"cut": "be cut and flagged", "fail": "fail", "hold": "be held"}
