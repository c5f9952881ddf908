"""What ingest reads from one C3D or WAV file: the logic behind ``python -m pipeline inspect``.

:func:`inspect_path` returns a JSON-able dict, :func:`format_inspection` a text for humans.
A file that cannot be read gives ``{"error": cause, "file": path}`` instead of raising.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError

__all__ = ["format_inspection", "inspect_path"]

_WAV_SUFFIXES = frozenset({".wav", ".wave", ".flac", ".ogg", ".aif", ".aiff"})


def inspect_path(path: str | Path) -> dict[str, Any]:
    """Summarise a C3D or audio file (chosen by suffix, ``.c3d`` otherwise by content).

    C3D: ``kind, file, labels, rate, frames, points, units, file_units, duration_s, first_frame,
    gap_share, gap_share_per_marker, analog_channels, analog_labels, analog_rate, has_status,
    warnings``; ``labels`` (and the keys of ``gap_share_per_marker``) are the file's exactly.
    Audio: ``kind, file, rate, channels, frames, duration_s, subtype, peak``. The C3D is read in
    a child process (with the lenient read: a file only ezc3d's ``ignore_bad_formatting`` reads
    is read so, and a warning says why), so a crashing file reports an error.
    """
    from pipeline.formats.c3d import read_c3d_isolated
    from pipeline.formats.wav import read_wav

    path = Path(path)
    is_audio = path.suffix.lower() in _WAV_SUFFIXES or (
        path.suffix.lower() != ".c3d" and _looks_like_riff(path)
    )
    try:
        if is_audio:
            wav = read_wav(path)
            return {
                "kind": "audio",
                "file": str(path),
                "rate": wav.rate,
                "channels": wav.channels,
                "frames": wav.frames,
                "duration_s": wav.duration_s,
                "subtype": wav.subtype,
                "peak": float(np.max(np.abs(wav.audio))),
            }
        c3d = read_c3d_isolated(path)
    except InputError as exc:
        return {"error": exc.reason, "file": str(path)}
    per_marker = 1.0 - c3d.valid.mean(axis=0)
    return {
        "kind": "c3d",
        "file": str(path),
        "labels": list(c3d.labels),
        "rate": c3d.rate,
        "frames": c3d.frames,
        "points": int(c3d.markers.shape[1]),
        "duration_s": c3d.frames / c3d.rate if c3d.rate else None,
        "units": c3d.units,
        "file_units": c3d.file_units,
        "first_frame": c3d.first_frame,
        "gap_share": c3d.gap_share,
        "gap_share_per_marker": {
            label: float(share) for label, share in zip(c3d.labels, per_marker, strict=True)
        },
        "analog_channels": int(c3d.analogs.shape[0]),
        "analog_labels": list(c3d.analog_labels),
        "analog_rate": c3d.analog_rate,
        "has_status": c3d.status is not None,
        "warnings": list(c3d.warnings),
    }


def _looks_like_riff(path: Path) -> bool:
    from pipeline.formats.files import open_regular

    try:
        with open_regular(path) as fh:   # a FIFO or device is no audio (and must not block)
            return fh.read(4) in (b"RIFF", b"RIFX", b"fLaC", b"OggS", b"FORM")
    except OSError:
        return False


def format_inspection(d: dict[str, Any]) -> str:
    """A few lines for a terminal from :func:`inspect_path`'s dict."""
    if "error" in d:
        return f"{d['file']}: cannot be used: {d['error']}"
    if d.get("kind") == "audio":
        return (
            f"{d['file']}\n"
            f"  audio     {d['rate']} Hz, {d['channels']} channel(s), {d['frames']} samples "
            f"({d['duration_s']:.2f} s), {d['subtype']}, peak {d['peak']:.3f}"
        )
    lines = [
        d["file"],
        f"  points    {d['points']} markers, {d['frames']} frames at {d['rate']:g} Hz "
        f"({d['duration_s']:.2f} s), first frame {d['first_frame']}",
        f"  units     {d['units']} (file says {d['file_units'] or 'nothing'})",
        f"  gaps      {100 * d['gap_share']:.1f}% of samples missing",
        f"  analog    {d['analog_channels']} channels"
        + (f" at {d['analog_rate']:g} Hz" if d["analog_channels"] else ""),
        f"  status    {'PROVENANCE group present' if d['has_status'] else 'none'}",
    ]
    worst = sorted(d["gap_share_per_marker"].items(), key=lambda kv: -kv[1])
    lines.append("  markers   " + _wrap([f"{_shown(k)} {100 * v:.0f}%" for k, v in worst], 12))
    for warning in d["warnings"]:
        lines.append(f"  warning   {warning}")
    return "\n".join(lines)


def _shown(label: str) -> str:
    """A label as the file spells it, quoted where spaces or commas would make the list ambiguous."""
    return repr(label) if any(ch.isspace() or ch in ",'\"" for ch in label) or not label else label


def _wrap(items: list[str], indent: int, width: int = 96) -> str:
    out, line = [], ""
    for item in items:
        if line and len(line) + len(item) + 2 > width - indent:
            out.append(line)
            line = ""
        line = f"{line}, {item}" if line else item
    out.append(line)
    return ("\n" + " " * indent).join(out)
