"""``python -m pipeline align TAKE.c3d TAKE.wav [--json]``: align one take outside the engine.

Reads the C3D (:func:`pipeline.formats.c3d.read_c3d`), cleans it (:func:`stages.clean.clean_take`,
head-stabilised with the markerset's head labels), reads the WAV
(:func:`pipeline.formats.wav.read_wav`) and runs :func:`stages.align.align_take`. Nothing is written.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.errors import InputError
from pipeline.mocap import markerset

__all__ = ["align_files", "format_alignment"]


def align_files(c3d_path: str | Path, wav_path: str | Path, params: dict | None = None, *,
                sentences: list[str] | None = None) -> dict[str, Any]:
    """Offset, drift, confidence, method and sentence segments of one C3D + WAV pair.

    Parameters
    ----------
    c3d_path, wav_path : path
    params : dict, optional
        Align stage parameters (keys of ``manifests/stages/align.yaml``); defaults otherwise.
    sentences : list of str, optional
        Sentence ids in order; None names every detected sentence ``s01, s02, ...``.

    Returns
    -------
    dict
        ``{"offset_ms", "drift_ppm", "confidence", "method", "segments": [...], "flags": [...],
        "details": {...}, "c3d", "wav", "rate", "frames"}`` as in ``alignment.json``.

    Raises
    ------
    InputError
        Unreadable C3D or WAV, silent or short WAV, too many channels, no speech, or speech
        regions that do not match ``sentences``.
    """
    from pipeline.formats.c3d import read_c3d
    from pipeline.formats.wav import read_wav
    from stages.align import AlignParams, align_take
    from stages.clean import clean_take

    c3d_path, wav_path = Path(c3d_path), Path(wav_path)
    p = AlignParams.from_dict(params)
    data = read_c3d(c3d_path)
    if data.frames < 2:
        raise InputError(c3d_path, f"holds {data.frames} frames, nothing to align")
    head = tuple(label for label in markerset.HEAD if label in data.labels)
    cleaned = clean_take(data.markers, data.valid, data.labels, data.rate,
                         head_labels=head if len(head) >= 3 else ())
    wav = read_wav(wav_path)
    alignment, _ = align_take(
        cleaned.face, cleaned.head_pose, cleaned.status, list(data.labels), data.rate,
        wav.audio, wav.rate, sentences=sentences, params=p, analogs=data.analogs,
        analog_labels=tuple(data.analog_labels), analog_rate=data.analog_rate or None,
        source=str(wav_path))
    out = alignment.to_dict()
    out.update(c3d=str(c3d_path), wav=str(wav_path), rate=data.rate, frames=data.frames)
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
    return "\n".join(lines)
