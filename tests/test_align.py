"""Tests of stages.align: offset, drift, segmentation, resampling and bad inputs.

Takes are synthesised from one random phoneme timeline that drives both the mouth (lip aperture,
jaw) and the audio's amplitude, so the truth (offset, drift, sentence boundaries) is known.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from scipy import signal

from pipeline.artifact_io import load_npz, save_npz
from pipeline.errors import InputError
from pipeline.item import ItemContext
from pipeline import speech
from pipeline.markerset import LABELS
from stages import align as al


_SYLLABLES = ("ka", "sa", "ya", "ma", "pa", "ba", "ta", "di", "ru", "mu", "lo", "ne", "ngi",
              "ja", "ci", "ha", "wa", "gu", "bu", "ri", "se", "to", "nya", "an", "ar", "em")


def synth_take(*, n_sentences: int = 2, offset_ms: float = 0.0, drift_ppm: float = 0.0,
               rate: float = 100.0, audio_rate: int = 16000, seed: int = 0,
               sentence_gap: tuple[float, float] = (0.7, 1.3), min_duration_s: float = 0.0,
               lead_s: float = 0.8) -> dict:
    """A take with known alignment from one phoneme timeline (pipeline.speech).

    The timeline drives the mouth (viseme controls -> lip, jaw and corner markers at the capture
    rate) and the formant synthesizer; the audio is rendered on its own clock,
    t_a = (t_c - offset) (1 + drift). ``bounds`` are the sentences' first and last phoneme
    times in C3D seconds. With ``min_duration_s`` sentences are added until the take is that long.
    """
    rng = np.random.default_rng(seed)
    t = lead_s + max(offset_ms, 0) / 1000
    timeline: list[tuple[str, float, float]] = []
    bounds = []
    while len(bounds) < n_sentences or t < min_duration_s:
        words = [''.join(rng.choice(_SYLLABLES, rng.integers(1, 4))) for _ in range(rng.integers(3, 8))]
        sent = speech.time_phonemes(' '.join(words), rng=rng, start_s=t)
        timeline += sent
        bounds.append((sent[0][1], sent[-1][2]))
        t = sent[-1][2] + rng.uniform(*sentence_gap)
    duration = bounds[-1][1] + 0.8 + max(-offset_ms, 0) / 1000

    n_frames = int(duration * rate)
    tc = np.arange(n_frames) / rate
    jaw, rnd, close, spread = speech.viseme_tracks(timeline, tc).T
    ap = 14.0 * jaw * (1.0 - 0.9 * close) + 1.0 * (1.0 - close)
    idx = {label: i for i, label in enumerate(LABELS)}
    face = np.tile(rng.normal(0, 30, (len(LABELS), 3)), (n_frames, 1, 1))
    def put(label, x, y, z):
        face[:, idx[label]] = np.stack(np.broadcast_arrays(x, y, z, tc), axis=1)[:, :3]
    put("NOSE_BRIDGE", 0.0, 20.0, 90.0)
    put("NOSE_TIP", 0.0, -5.0, 105.0)
    put("LIP_UP_MID", 0.0, -35.0 + 0.3 * ap, 82.0 + 3 * rnd)
    put("LIP_LO_MID", 0.0, -37.0 - 0.7 * ap, 81.0 + 3 * rnd)
    put("CHIN", 0.0, -70.0 - 10.0 * jaw, 70.0)
    for side, sign in (("L", 1.0), ("R", -1.0)):
        put(f"MOUTH_CORNER_{side}", sign * (25.0 - 6.0 * rnd + 4.0 * spread), -36.0, 75.0)
        put(f"JAW_{side}", sign * 60.0, -50.0 - 2.0 * jaw, 20.0)
    face += rng.normal(0, 0.1, face.shape)

    k = 1.0 + drift_ppm * 1e-6
    audio_timeline = [(ph, (t0 - offset_ms / 1000) * k, (t1 - offset_ms / 1000) * k)
                      for ph, t0, t1 in timeline]
    audio_s = (duration - offset_ms / 1000) * k
    audio = speech.synthesize(audio_timeline, audio_s, rate=audio_rate, rng=rng)
    return {"face": face, "labels": LABELS, "rate": rate, "audio": audio,
            "audio_rate": audio_rate, "bounds": np.asarray(bounds), "offset_ms": offset_ms,
            "drift_ppm": drift_ppm, "head_pose": np.tile(np.eye(4), (n_frames, 1, 1)),
            "status": np.zeros((n_frames, len(LABELS)), np.uint8)}


def run_align(take: dict, *, sentences=None, n=None, **kw):
    n = n or len(take["bounds"])
    sentences = sentences if sentences is not None else [f"S{i:04d}" for i in range(n)]
    params = al.AlignParams.from_dict(kw.pop("params", None))
    return al.align_take(take["face"], take["head_pose"], take["status"], take["labels"],
                         take["rate"], take["audio"], take["audio_rate"], sentences=sentences,
                         params=params, source="T.wav", take="T", **kw)
