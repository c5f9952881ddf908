"""Speech bounds on real speech: detected region edges against a gated recording's own edges.

The development set's WAVs (``../shared/data/speech``, Mandarin, 16 kHz) were gated: each
stretch of non-zero samples is a speech region whose edges are its first phone's start and its
last one's end (:func:`pipeline.synthetic.room.gate_regions`). Each WAV is made into a room
recording (:func:`pipeline.synthetic.room.room_take`: pink and brown noise and a hum at
-60..-50 dBFS, breaths before half the onsets, clicks in the pauses) and, played backwards, into
a second one whose fricative onsets are fricative codas (Mandarin has no fricative codas). The
align stage's detector and acoustic bounds (:func:`pipeline.mocap.activity.speech_activity`,
:func:`pipeline.mocap.segmentation.detect_regions` and :func:`~pipeline.mocap.segmentation.refine_bounds`
without motion) run at each output audio rate, and the table gives the edges' errors (detected
minus true, ms): all, and edges with a voiceless fricative (energy share above 4 kHz over 0.3
in the edge's 40 ms) apart, the share within 30 ms, and the regions missed, split, merged and
invented (a breath or a click detected as speech).

:func:`evaluate` returns the figures, :func:`print_table` prints them::

    .venv/bin/python benchmarks/real_speech_bounds.py [--rates 16000,8000] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.formats.wav import read_wav  # noqa: E402
from pipeline.mocap.activity import speech_activity  # noqa: E402
from pipeline.mocap.alignment import AlignParams  # noqa: E402
from pipeline.mocap.resample import resample_audio  # noqa: E402
from pipeline.mocap.segmentation import detect_regions, refine_bounds  # noqa: E402
from pipeline.synthetic.room import RoomTake, edge_hf_share, room_take  # noqa: E402

__all__ = ["BoundsScore", "detected_bounds", "evaluate", "print_table", "score_take", "speech_files"]

SPEECH_DIR = ROOT.parent / "shared" / "data" / "speech"
FRICATIVE_SHARE = 0.3


@dataclass
class BoundsScore:
    """Edge errors (ms, detected - true) and region counts over one or more takes."""

    start_ms: list[float] = field(default_factory=list)      # against the phones' edges
    end_ms: list[float] = field(default_factory=list)
    gate_start_ms: list[float] = field(default_factory=list)  # against the gate's
    gate_end_ms: list[float] = field(default_factory=list)
    fricative_start: list[bool] = field(default_factory=list)
    fricative_end: list[bool] = field(default_factory=list)
    regions: int = 0
    missed: int = 0
    split: int = 0
    merged: int = 0
    breaths: int = 0            # put in
    breaths_as_speech: int = 0  # detected as (part of) a region
    clicks: int = 0
    clicks_as_speech: int = 0
    other_false: int = 0

    def add(self, other: BoundsScore) -> None:
        for name, value in vars(other).items():
            setattr(self, name, getattr(self, name) + value)


def speech_files(folder: Path = SPEECH_DIR) -> list[Path]:
    """The development set's WAVs (empty when the data is not there)."""
    return sorted(folder.glob("*.wav")) if folder.is_dir() else []


def detected_bounds(audio: np.ndarray, rate: float, params: AlignParams | None = None) -> np.ndarray:
    """Speech regions with the align stage's detector and acoustic bounds (no motion), seconds."""
    p = params or AlignParams()
    act = speech_activity(audio, rate, fs=p.analysis_rate)
    regions = detect_regions(act, vad_high=p.vad_high, vad_low=p.vad_low, min_snr_db=p.min_snr_db,
                             min_speech_s=p.min_speech_s, merge_gap_s=p.merge_gap_s)
    if not p.refine_bounds or regions.shape[0] == 0:
        return regions
    bounds, _ = refine_bounds(regions, act, audio, rate, face=None, labels=(), rate=100.0,
                              offset_ms=0.0, drift_ppm=0.0)
    return bounds


def _groups(regions: np.ndarray, gap_s: float) -> list[tuple[int, int]]:
    """Index ranges [i, j) of regions whose pauses are shorter than ``gap_s`` (one detection)."""
    out: list[tuple[int, int]] = []
    for k in range(len(regions)):
        if out and regions[k, 0] - regions[k - 1, 1] < gap_s:
            out[-1] = (out[-1][0], k + 1)
        else:
            out.append((k, k + 1))
    return out


def _overlaps(a: np.ndarray, t0: float, t1: float) -> np.ndarray:
    return np.flatnonzero((a[:, 0] < t1) & (a[:, 1] > t0)) if a.size else np.zeros(0, int)


def score_take(take: RoomTake, detected: np.ndarray, *, clean: np.ndarray,
               merge_gap_s: float = 0.3) -> BoundsScore:
    """Score detected regions against a room take's truth.

    The truth's regions are grouped as the detector merges them (pauses between phones shorter
    than ``merge_gap_s``); a group's detection is the span of the detected regions overlapping
    it (``split`` when there are several), unless one of them reaches into another group
    (``merged``). Edges are scored against the phones' edges and, apart, the gate's.
    ``clean`` is the gated recording itself, for classifying the edges.
    """
    groups = _groups(take.phones, merge_gap_s)
    phones = np.array([[take.phones[i, 0], take.phones[j - 1, 1]] for i, j in groups]).reshape(-1, 2)
    gates = np.array([[take.regions[i, 0], take.regions[j - 1, 1]] for i, j in groups]).reshape(-1, 2)
    share = edge_hf_share(clean, take.rate, phones)
    s = BoundsScore(regions=len(phones), breaths=len(take.breaths), clicks=len(take.clicks))
    for k, (t0, t1) in enumerate(phones):
        hits = _overlaps(detected, t0, t1)
        if hits.size == 0:
            s.missed += 1
            continue
        if any(_overlaps(phones, *detected[h]).size > 1 for h in hits):
            s.merged += 1
            continue
        s.split += int(hits.size > 1)
        d0, d1 = detected[hits[0], 0], detected[hits[-1], 1]
        s.start_ms.append((d0 - t0) * 1000)
        s.end_ms.append((d1 - t1) * 1000)
        s.gate_start_ms.append((d0 - gates[k, 0]) * 1000)
        s.gate_end_ms.append((d1 - gates[k, 1]) * 1000)
        s.fricative_start.append(bool(share[k, 0] > FRICATIVE_SHARE))
        s.fricative_end.append(bool(share[k, 1] > FRICATIVE_SHARE))
    for b0, b1 in take.breaths:
        s.breaths_as_speech += int(_overlaps(detected, b0, b1).size > 0)
    for c0, c1 in take.clicks:
        s.clicks_as_speech += int(_overlaps(detected, c0 - 0.005, c1 + 0.005).size > 0)
    for d0, d1 in detected:
        if _overlaps(gates, d0, d1).size == 0 and _overlaps(take.breaths, d0, d1).size == 0 \
                and _overlaps(take.clicks, d0 - 0.005, d1 + 0.005).size == 0:
            s.other_false += 1
    return s


def evaluate(files: Iterable[Path], *, rates: Iterable[int] = (16000,),
             noise_dbfs: Iterable[float] = (-60.0, -55.0, -50.0), seed: int = 0,
             reverse: bool = True, params: AlignParams | None = None) -> dict[int, BoundsScore]:
    """Bounds scores per output audio rate over the files, noise levels and both directions."""
    files, levels = list(files), list(noise_dbfs)
    out: dict[int, BoundsScore] = {}
    for rate in rates:
        total = BoundsScore()
        for i, path in enumerate(files):
            wav = read_wav(path)
            mono = np.asarray(wav.audio, dtype=float).reshape(wav.frames, -1).mean(axis=1)
            for j, level in enumerate(levels):
                for backwards in ((False, True) if reverse else (False,)):
                    clean = mono[::-1].copy() if backwards else mono
                    rng = np.random.default_rng([seed, i, j, int(backwards)])
                    take = room_take(clean, wav.rate, rng=rng, noise_dbfs=level)
                    audio = resample_audio(take.audio, wav.rate, rate)
                    total.add(score_take(take, detected_bounds(audio, rate, params), clean=clean))
        out[rate] = total
    return out


def _row(name: str, x: np.ndarray) -> str:
    if x.size == 0:
        return f"  {name:<26} {0:5d}  (none)"
    a = np.abs(x)
    return (f"  {name:<26} {x.size:5d}  median {np.median(a):6.1f}  p95 {np.percentile(a, 95):6.1f}  "
            f"worst {a.max():6.1f} ms  mean {x.mean():+6.1f}  within 30 ms {np.mean(a <= 30):6.1%}")


def print_table(scores: dict[int, BoundsScore], *, title: str = "real speech bounds") -> None:
    """Print one block per audio rate: edge errors (all, fricative, other) and region counts."""
    for rate, s in scores.items():
        start, end = np.asarray(s.start_ms), np.asarray(s.end_ms)
        fs, fe = np.asarray(s.fricative_start, bool), np.asarray(s.fricative_end, bool)
        print(f"{title} at {rate} Hz: {s.regions} regions, {s.missed} missed, {s.split} split, "
              f"{s.merged} merged")
        print(_row("starts", start))
        print(_row("  fricative starts", start[fs]))
        print(_row("  other starts", start[~fs]))
        print(_row("ends", end))
        print(_row("  fricative ends", end[fe]))
        print(_row("  other ends", end[~fe]))
        print(_row("starts (gate edge)", np.asarray(s.gate_start_ms)))
        print(_row("ends (gate edge)", np.asarray(s.gate_end_ms)))
        both = np.concatenate([start, end])
        share = np.mean(np.abs(both) <= 30) if both.size else float("nan")
        print(f"  phone edges within 30 ms {share:6.1%}   breaths counted as speech {s.breaths_as_speech}"
              f"/{s.breaths}   clicks {s.clicks_as_speech}/{s.clicks}   other false regions "
              f"{s.other_false}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rates", default="16000,8000", help="output audio rates (Hz), comma-separated")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", type=Path, default=SPEECH_DIR)
    args = parser.parse_args(argv)
    files = speech_files(args.data)
    if not files:
        print(f"no WAVs in {args.data}", file=sys.stderr)
        return 1
    print_table(evaluate(files, rates=[int(r) for r in args.rates.split(",")], seed=args.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
