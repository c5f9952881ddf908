"""Alignment (pipeline.mocap.alignment, sync, segmentation, resample and the align stage): offset,
drift, segmentation, resampling, bad inputs, typed parameters and artifacts, the ``align`` command.

Takes are synthesised from one random phoneme timeline that drives both the mouth (lip aperture,
jaw) and the audio's amplitude, so the truth (offset, drift, sentence boundaries) is known.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.artifacts import ArtifactError, CleanTake, RawTake, SentenceClip
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError, ManifestError
from pipeline.formats.artifacts import load_npz, save_npz
from pipeline.formats.wav import read_wav
from pipeline.mocap import alignment as al
from pipeline.mocap import resample, segmentation, sync, sync_sources
from pipeline.mocap.markerset import HEAD, LABELS
from pipeline.mocap.status import Status
from pipeline.synthetic import speech
from stages import align as align_stage

ROOT = Path(__file__).resolve().parents[1]

_SYLLABLES = ("ka", "sa", "ya", "ma", "pa", "ba", "ta", "di", "ru", "mu", "lo", "ne", "ngi",
              "ja", "ci", "ha", "wa", "gu", "bu", "ri", "se", "to", "nya", "an", "ar", "em")


def synth_take(*, n_sentences: int = 2, offset_ms: float = 0.0, drift_ppm: float = 0.0,
               rate: float = 100.0, audio_rate: int = 16000, seed: int = 0,
               sentence_gap: tuple[float, float] = (0.7, 1.3), min_duration_s: float = 0.0,
               lead_s: float = 0.8) -> dict:
    """A take with known alignment from one phoneme timeline (pipeline.synthetic.speech).

    The timeline drives the mouth (viseme controls -> lip, jaw and corner markers at the capture
    rate) and the formant synthesizer; the audio is rendered on its own clock,
    t_a = (t_c - offset) (1 + drift). ``bounds`` are the sentences' first and last phoneme
    times in C3D seconds. With ``min_duration_s`` sentences are added until the take is that long.
    """
    rng = np.random.default_rng(seed)
    t = lead_s + max(offset_ms, 0) / 1000
    timeline: list[tuple[str, float, float]] = []
    bounds: list[tuple[float, float]] = []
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
            "status": np.full((n_frames, len(LABELS)), Status.MEASURED, np.uint8)}


def _clean_take(take: dict, *, neutral_frame: int = 0) -> CleanTake:
    face = take["face"]
    return CleanTake(markers=face, face=face, head_pose=take["head_pose"], status=take["status"],
                     confidence=np.ones(take["status"].shape, np.float32), labels=tuple(take["labels"]),
                     rate=take["rate"], neutral_frame=neutral_frame)


def _raw_take(take: dict, *, audio=None, analogs=None, analog_labels=(), analog_rate=0.0) -> RawTake:
    face = take["face"]
    return RawTake(markers=face, valid=np.isfinite(face).all(axis=2),
                   analogs=np.zeros((0, 0)) if analogs is None else np.asarray(analogs, dtype=float),
                   audio=take["audio"] if audio is None else audio, labels=tuple(take["labels"]),
                   rate=take["rate"], frames=face.shape[0], analog_rate=float(analog_rate),
                   analog_labels=tuple(analog_labels), audio_rate=take["audio_rate"], wav="/data/T001.wav")


def run_align(take: dict, *, sentences=None, n=None, params=None, ranges=None, manual_offset_ms=None,
              audio=None, **analog):
    """align_take on a synthetic take: (Alignment, the audio at the output rate)."""
    n = n or len(take["bounds"])
    sentences = sentences if sentences is not None else [f"S{i:04d}" for i in range(n)]
    script = al.TakeScript(sentences=tuple(sentences), offset_ms=manual_offset_ms,
                           ranges=None if ranges is None else tuple(map(tuple, ranges)))
    result = al.align_take(_clean_take(take), _raw_take(take, audio=audio, **analog),
                           al.AlignParams.from_mapping(params),
                           script=script, source="T.wav", take="T")
    return result.alignment, result.audio


# --------------------------------------------------------------------------------------------
# offset

@pytest.mark.parametrize("offset_ms", [-437.3, -3.3, 6.7, 251.7, 498.1])
def test_offset_recovered_to_sub_frame(offset_ms):
    take = synth_take(offset_ms=offset_ms, seed=3)
    alignment, _ = run_align(take)
    assert alignment.method == "xcorr"
    assert abs(alignment.offset_ms - offset_ms) < 5.0  # half a capture frame at 100 fps
    assert alignment.confidence > 0.5
    assert alignment.drift_ppm == 0.0  # short take: no drift estimate
    assert al.SYNC_UNCERTAIN not in alignment.flags


def test_offset_sign_audio_later_is_positive():
    # the same take heard 200 ms later: the offset grows by 200 ms
    a, _ = run_align(synth_take(offset_ms=0.0, seed=4))
    b, _ = run_align(synth_take(offset_ms=200.0, seed=4))
    assert abs((b.offset_ms - a.offset_ms) - 200.0) < 2.0


def test_estimate_offset_of_shifted_copy_is_exact():
    rng = np.random.default_rng(0)
    x = np.convolve(rng.normal(size=6000), np.hanning(41), mode="same")
    shift = 123  # samples at 1 kHz: reference at t + 123 ms matches the envelope at t
    est = sync.estimate_offset(x[shift:], x[: 6000 - shift], 1000.0)
    assert est.offset_ms == pytest.approx(-123.0, abs=0.2)
    est = sync.estimate_offset(x[: 6000 - shift], x[shift:], 1000.0)
    assert est.offset_ms == pytest.approx(123.0, abs=0.2)
    assert est.confidence > 0.99


def test_manual_offset_overrides_estimate():
    take = synth_take(offset_ms=150.0, seed=2)
    alignment, _ = run_align(take, manual_offset_ms=-42.5)
    assert alignment.method == "manual"
    assert alignment.offset_ms == -42.5
    # the segments follow the manual offset: speech appears 192.5 ms earlier than the truth
    starts = np.array([s.speech_s[0] for s in alignment.segments])
    assert np.allclose(starts - take["bounds"][:, 0], -0.1925, atol=0.06)


def test_sync_pulse_channel_gives_offset():
    take = synth_take(offset_ms=312.7, seed=1)
    analog_rate = 1000.0
    n = int(take["face"].shape[0] / take["rate"] * analog_rate)
    t = np.arange(n) / analog_rate
    pulse = np.where(t >= 0.3127, 5.0, 0.0)
    analogs = np.stack([np.sin(t), pulse])
    alignment, _ = run_align(take, analogs=analogs, analog_labels=("FORCE1", "SYNC_IN"),
                             analog_rate=analog_rate)
    assert alignment.method == "sync_pulse"
    assert alignment.offset_ms == pytest.approx(312.7, abs=1.0)


def test_sync_audio_channel_gives_offset():
    take = synth_take(offset_ms=-87.0, seed=6)
    analog_rate = 4000.0
    # the microphone on the capture's A/D, in C3D time: the WAV moved back by the offset
    audio_t = np.arange(take["audio"].size) / take["audio_rate"] + take["offset_ms"] / 1000
    n = int(take["face"].shape[0] / take["rate"] * analog_rate)
    mic = np.interp(np.arange(n) / analog_rate, audio_t, take["audio"].astype(float))
    alignment, _ = run_align(take, analogs=mic[None], analog_labels=("Mic",),
                             analog_rate=analog_rate)
    assert alignment.method == "sync_audio"
    assert alignment.offset_ms == pytest.approx(-87.0, abs=1.0)
    assert alignment.confidence > 0.9


def test_pulse_offset_without_edge_is_none():
    assert sync_sources.pulse_offset_ms(np.zeros(100), 1000.0) is None
    assert sync_sources.pulse_offset_ms(np.ones(100) * 5, 1000.0) is None


# --------------------------------------------------------------------------------------------
# drift

def test_drift_estimated_on_long_take():
    take = synth_take(offset_ms=-250.0, drift_ppm=80.0, seed=5, min_duration_s=130)
    alignment, _ = run_align(take)
    assert alignment.drift_ppm == pytest.approx(80.0, abs=20.0)
    assert abs(alignment.offset_ms + 250.0) < 5.0
    # the last sentence is placed right although the clocks drifted ~10 ms apart by then
    last = alignment.segments[-1].speech_s
    assert abs(last[1] - take["bounds"][-1, 1]) < 0.06


def test_estimate_drift_line_fit_on_stretched_copy():
    rng = np.random.default_rng(1)
    fs, d = 1000.0, 200e-6
    t = np.arange(int(120 * fs)) / fs
    base = np.convolve(rng.normal(size=t.size + 200), np.hanning(61), mode="same")
    ref = np.interp(t, np.arange(base.size) / fs, base)
    # envelope in audio time t_a = (t_c - 0.05) (1 + d)
    env = np.interp(np.arange(t.size) / fs / (1 + d) + 0.05, np.arange(base.size) / fs, base)
    ppm, off, info = sync.estimate_drift(ref, env, fs, offset_ms=50.0)
    assert ppm == pytest.approx(200.0, abs=5.0)
    assert off == pytest.approx(50.0, abs=0.5)
    assert info["fit_rms_ms"] < 0.5


# --------------------------------------------------------------------------------------------
# segmentation

def test_segmentation_matches_sentences():
    take = synth_take(n_sentences=4, offset_ms=60.0, seed=7)
    names = ["S0001", "S0002", "S0003", "S0004"]
    alignment, _ = run_align(take, sentences=names)
    assert [s.sentence for s in alignment.segments] == names
    speech_s = np.array([s.speech_s for s in alignment.segments])
    err = np.abs(speech_s - take["bounds"])
    assert err.max() < 0.06 and np.median(err) < 0.03
    rate = take["rate"]
    for seg, (t0, t1) in zip(alignment.segments, take["bounds"], strict=True):
        assert seg.frame_start <= t0 * rate and seg.frame_end >= t1 * rate
        assert seg.frame_start == pytest.approx((t0 - 0.2) * rate, abs=7)
        assert seg.audio_start_s == pytest.approx(seg.frame_start / rate
                                                  - alignment.offset_ms / 1000, abs=1e-9)


@pytest.mark.parametrize("n", [2, 4])
def test_wrong_number_of_sentences_is_input_error(n):
    take = synth_take(n_sentences=3, seed=8)
    with pytest.raises(InputError, match=r"T\.wav.*cannot be matched to"):
        run_align(take, sentences=[f"S{i}" for i in range(n)])


def test_assign_sentences_merges_short_pauses():
    regions = np.array([[0.0, 1.0], [1.3, 2.0], [3.0, 4.0], [4.2, 5.0]])
    out = segmentation.assign_sentences(regions, 2, sentence_gap_s=0.5)
    np.testing.assert_allclose(out, [[0.0, 2.0], [3.0, 5.0]])
    # 0.6 s pauses inside sentences: the 1.0 s pause still stands out clearly (>= 2x)? no: ambiguous
    regions = np.array([[0.0, 1.0], [1.6, 2.0], [3.0, 4.0]])
    assert segmentation.assign_sentences(regions, 2, sentence_gap_s=0.5) is None
    # clear two-level structure below the fixed threshold: accepted
    regions = np.array([[0.0, 1.0], [1.1, 2.0], [2.45, 3.0]])
    np.testing.assert_allclose(segmentation.assign_sentences(regions, 2, sentence_gap_s=0.5),
                               [[0.0, 2.0], [2.45, 3.0]])


def test_ranges_from_manifest_replace_detection():
    take = synth_take(n_sentences=2, seed=9)
    ranges = [[0.5, 2.0], [2.5, 3.0]]
    alignment, _ = run_align(take, ranges=ranges)
    assert [(s.frame_start, s.frame_end) for s in alignment.segments] == [(50, 200), (250, 300)]
    with pytest.raises(InputError, match="ranges"):
        run_align(take, ranges=ranges[:1])


# --------------------------------------------------------------------------------------------
# resampling

@pytest.mark.parametrize("fps", [25, 30, 60])
def test_resampled_sine_stays_a_2hz_sine(fps):
    rate = 100.0
    t = np.arange(1000) / rate
    x = np.stack([np.sin(2 * np.pi * 2 * t), np.cos(2 * np.pi * 2 * t)], axis=1)
    y = resample.resample_motion(x, rate, fps, start_frame=7, n_out=200)
    t_out = 0.07 + np.arange(200) / fps
    expected = np.stack([np.sin(2 * np.pi * 2 * t_out), np.cos(2 * np.pi * 2 * t_out)], axis=1)
    np.testing.assert_allclose(y, expected, atol=3e-3)  # 7 frames from the take start
    spectrum = np.abs(np.fft.rfft(y[:, 0] * np.hanning(200)))
    assert np.fft.rfftfreq(200, 1 / fps)[np.argmax(spectrum)] == pytest.approx(2.0, abs=fps / 200)


@pytest.mark.parametrize("rate", [119.88, 100.0 + np.pi * 1e-3])
def test_resample_non_integer_capture_rate(rate):
    t = np.arange(1200) / rate
    x = np.sin(2 * np.pi * 2 * t)
    y = resample.resample_motion(x, rate, 30, start_frame=100, n_out=250)
    t_out = 100 / rate + np.arange(250) / 30
    np.testing.assert_allclose(y, np.sin(2 * np.pi * 2 * t_out), atol=5e-3)


def test_resample_does_not_alias():
    # 20 Hz at 100 fps is above 25 fps' Nyquist: it must vanish, not fold to 5 Hz
    t = np.arange(1000) / 100.0
    y = resample.resample_motion(np.sin(2 * np.pi * 20 * t), 100.0, 25)
    assert np.abs(y[20:-20]).max() < 0.05


def test_resample_audio_rate():
    t = np.arange(48000) / 48000
    y = resample.resample_audio(np.sin(2 * np.pi * 440 * t), 48000, 16000)
    assert y.size == 16000
    t16 = np.arange(16000) / 16000
    np.testing.assert_allclose(y[200:-200], np.sin(2 * np.pi * 440 * t16)[200:-200], atol=2e-3)


def test_clip_audio_applies_offset_and_drift():
    rate = 16000
    ta = np.arange(10 * rate) / rate
    audio = np.sin(2 * np.pi * 3.0 * ta)  # a slow tone: cubic interpolation is exact enough
    clip, outside = resample.clip_audio(audio, rate, t0_c=2.0, n_samples=rate, offset_ms=250.0,
                                  drift_ppm=100.0)
    t_c = 2.0 + np.arange(rate) / rate
    expected = np.sin(2 * np.pi * 3.0 * (t_c - 0.25) * (1 + 100e-6))
    np.testing.assert_allclose(clip, expected, atol=1e-5)
    assert outside == 0.0
    clip, outside = resample.clip_audio(audio, rate, t0_c=0.0, n_samples=rate, offset_ms=500.0,
                                  drift_ppm=0.0)
    assert outside == pytest.approx(0.5, abs=1e-3) and not clip[: rate // 2 - 1].any()


# --------------------------------------------------------------------------------------------
# bad inputs

def test_silent_wav_is_input_error():
    take = synth_take(seed=1)
    take["audio"] = np.zeros_like(take["audio"])
    with pytest.raises(InputError, match=r"T\.wav: WAV is silent"):
        run_align(take)


def test_silent_wav_without_offset_and_ranges_says_what_to_add():
    take = synth_take(seed=1)
    take["audio"] = np.zeros_like(take["audio"])
    with pytest.raises(InputError, match=r"WAV is silent .*give the take's entry offset_ms and ranges"):
        run_align(take, manual_offset_ms=10.0)          # an offset alone is not enough: no ranges


def test_silent_wav_with_manual_offset_and_ranges_is_motion_only():
    take = synth_take(seed=1)
    take["audio"] = np.zeros_like(take["audio"])
    ranges = take["bounds"] + [-0.1, 0.1]
    alignment, audio = run_align(take, manual_offset_ms=25.0, ranges=ranges)
    assert alignment.motion_only and al.AUDIO_SILENT in alignment.flags
    assert alignment.method == "manual" and alignment.offset_ms == 25.0
    assert alignment.details["audio"] == "silent" and audio.size == 0
    assert [s.speech_s for s in alignment.segments] == [tuple(r) for r in ranges]
    assert not any(f.startswith("audio_short") for f in alignment.flags)


def test_missing_wav_with_manual_offset_and_ranges_is_motion_only():
    # ingest leaves a declared WAV it did not find as no samples with the file's name kept
    take = synth_take(seed=1)
    alignment, _ = run_align(take, audio=np.zeros(0, np.float32), manual_offset_ms=0.0, ranges=take["bounds"])
    assert alignment.motion_only and al.AUDIO_MISSING in alignment.flags


def test_a_take_without_audio_is_segmented_by_its_mouth_motion():
    take = synth_take(n_sentences=3, seed=5)
    take["audio_rate"] = 0
    raw = dataclasses.replace(_raw_take(take, audio=np.zeros(0, np.float32)), wav="")
    script = al.TakeScript(sentences=("A", "B", "C"))
    result = al.align_take(_clean_take(take), raw, al.AlignParams(), script=script, source="T.c3d", take="T")
    alignment = result.alignment
    assert alignment.motion_only and alignment.method == "none" and alignment.details["audio"] == "none"
    assert alignment.details["segmentation"] == "mouth_motion" and result.audio.size == 0
    speech = np.array([s.speech_s for s in alignment.segments])
    assert [s.sentence for s in alignment.segments] == ["A", "B", "C"]
    # the mouth moves from the first phoneme to the last, give or take a viseme's ramp
    assert np.abs(speech - take["bounds"]).max() < 0.15, (speech, take["bounds"])
    # its clips carry no audio
    cuts = al.cut_clips(result, _clean_take(take), al.AlignParams())
    assert all(c.audio is None and c.clip.audio_rate == 0 for c in cuts)


def test_mouth_motion_segmentation_uses_the_marker_sets_roles():
    # the same take with a lab's own labels: found through markerset.roles, not the names
    take = synth_take(n_sentences=2, seed=8)
    own = tuple(f"section{i}-1" for i in range(len(LABELS)))
    roles = dict(zip(own, LABELS, strict=True))
    take["labels"], take["audio_rate"] = own, 0
    raw = dataclasses.replace(_raw_take(take, audio=np.zeros(0, np.float32)), wav="")
    script = al.TakeScript(sentences=("A", "B"))
    with pytest.raises(InputError, match="no marker has a mouth role"):
        al.align_take(_clean_take(take), raw, al.AlignParams(), script=script, source="T.c3d", take="T")
    alignment = al.align_take(_clean_take(take), raw, al.AlignParams(), script=script, source="T.c3d",
                              take="T", roles=roles).alignment
    speech = np.array([s.speech_s for s in alignment.segments])
    assert np.abs(speech - take["bounds"]).max() < 0.15


def test_mouth_motion_that_does_not_fit_the_sentences_fails_naming_the_c3d():
    take = synth_take(n_sentences=2, seed=8)
    take["audio_rate"] = 0
    raw = dataclasses.replace(_raw_take(take, audio=np.zeros(0, np.float32)), wav="", c3d="/data/T.c3d")
    script = al.TakeScript(sentences=("A", "B", "C", "D", "E"))
    with pytest.raises(InputError, match=r"T\.c3d: .*regions of mouth motion .* cannot be matched to 5 sentences"):
        al.align_take(_clean_take(take), raw, al.AlignParams(), script=script, take="T")
    still = dict(take, face=np.repeat(take["face"][:1], take["face"].shape[0], axis=0))
    with pytest.raises(InputError, match=r"does not move like speech.*give the take's ranges"):
        al.align_take(_clean_take(still), raw, al.AlignParams(), script=script, take="T")


def test_short_wav_is_input_error():
    take = synth_take(seed=1)
    take["audio"] = take["audio"][: take["audio"].size // 3]
    with pytest.raises(InputError, match="much shorter than the take"):
        run_align(take)


def test_too_many_channels_is_input_error():
    take = synth_take(seed=1)
    take["audio"] = np.stack([take["audio"]] * 3, axis=1)
    with pytest.raises(InputError, match="3 channels"):
        run_align(take)


def test_stereo_is_mixed_down():
    take = synth_take(seed=1, offset_ms=20.0)
    take["audio"] = np.stack([take["audio"], 0.5 * take["audio"]], axis=1)
    alignment, audio = run_align(take)
    assert audio.ndim == 1 and abs(alignment.offset_ms - 20.0) < 5.0


def test_no_speech_is_input_error():
    take = synth_take(seed=1)
    rng = np.random.default_rng(0)
    take["audio"] = (0.1 * rng.normal(size=take["audio"].size)).astype(np.float32)
    with pytest.raises(InputError, match="no speech found"):
        run_align(take)


def test_empty_wav_is_input_error():
    take = synth_take(seed=1)
    take["audio"] = np.zeros(0, np.float32)
    with pytest.raises(InputError, match="no samples"):
        run_align(take)


def test_missing_mouth_markers():
    take = synth_take(seed=1, offset_ms=30.0)
    take["labels"] = [f"X{i}" for i in range(len(LABELS))]
    with pytest.raises(InputError, match="no usable mouth markers"):
        run_align(take)
    alignment, _ = run_align(take, manual_offset_ms=30.0)  # a manual offset needs no mouth
    assert alignment.method == "manual" and len(alignment.segments) == 2


def test_mouth_signal_falls_back_to_side_lip_markers():
    take = synth_take(seed=1)
    labels = [label if label not in ("LIP_UP_MID", "LIP_LO_MID", "CHIN") else label + "_"
              for label in LABELS]
    face = take["face"].copy()
    idx = {label: i for i, label in enumerate(LABELS)}
    for side in ("L", "R"):
        face[:, idx[f"LIP_UP_{side}"]] = take["face"][:, idx["LIP_UP_MID"]]
        face[:, idx[f"LIP_LO_{side}"]] = take["face"][:, idx["LIP_LO_MID"]]
    full = sync.mouth_signal(take["face"], LABELS)
    side = sync.mouth_signal(face, labels)
    assert np.corrcoef(full, side)[0, 1] > 0.9
    with pytest.raises(ValueError, match="no usable mouth markers"):
        sync.mouth_signal(face[:, :4], labels[:4])


def test_params_checked():
    with pytest.raises(ManifestError, match="unknown parameter"):
        al.AlignParams.from_mapping({"fsp": 25})
    with pytest.raises(ManifestError, match="fps: expected one of 100, 25, 30, 60"):
        al.AlignParams.from_mapping({"fps": 24})
    with pytest.raises(ManifestError, match="vad_low, vad_high: expected 0 < low <= high < 1"):
        al.AlignParams.from_mapping({"vad_low": 0.7})
    with pytest.raises(ManifestError) as info:
        al.AlignParams.from_mapping({"audio_rate": 0}, file="corpus.yaml", key="stage_parameters.align")
    assert info.value.key_path == "stage_parameters.align.audio_rate"
    assert al.AlignParams.from_mapping({"fps": 60.0}).fps == 60


def test_the_stage_takes_align_params_and_its_manifest_none():
    assert align_stage.Params is al.AlignParams
    assert al.AlignParams.corpus_fields() == {"fps": "fps", "audio_rate": "audio_rate"}
    manifest = yaml.safe_load((ROOT / "manifests" / "stages" / "align.yaml").read_text())
    assert "parameters" not in manifest


def test_the_timecode_path_reads_what_ingest_wrote():
    # the timecodes come from the files (RawTake, filled by ingest), never from call arguments or
    # the manifest: tests/test_sync_sources.py runs the real path from a C3D and a BWF
    assert {"timecode", "clap"} <= al.SYNC_METHODS
    assert sync_sources.SOURCE_METHODS <= al.SYNC_METHODS
    assert not any("timecode" in name for name in inspect.signature(al.align_take).parameters)
    assert not any("timecode" in f for f in al.TakeScript.__dataclass_fields__)
    assert {"c3d_timecode_s", "wav_timecode_s"} <= set(RawTake.__dataclass_fields__)


# --------------------------------------------------------------------------------------------
# the engine's entry point

def _write_inputs(tmp_path: Path, take: dict, *, audio=None) -> dict:
    raw, clean = tmp_path / "raw", tmp_path / "clean"
    _raw_take(take, audio=audio).save(raw)
    _clean_take(take, neutral_frame=3).save(clean)
    return {"raw": raw, "clean": clean}


def _ctx(tmp_path, inputs, *, sentences, offset_ms=None, params=None):
    out = tmp_path / "out"
    out.mkdir(parents=True)
    return ItemContext(item="align/T001", stage="align", partition={"take": "T001"},
                       params=al.AlignParams.from_mapping(params), inputs=inputs, out_dir=out,
                       take={"id": "T001", "c3d": "/data/T001.c3d", "wav": "/data/T001.wav",
                             "sentences": sentences, "ranges": None, "offset_ms": offset_ms})


def test_run_item_writes_alignment_and_clips(tmp_path):
    take = synth_take(n_sentences=2, offset_ms=-120.0, seed=11)
    inputs = _write_inputs(tmp_path, take)
    ctx = _ctx(tmp_path, inputs, sentences=["S0001", "S0002"], params={"fps": 30})
    summary = align_stage.run_item(ctx)
    assert summary["sentences"] == 2 and abs(summary["offset_ms"] + 120.0) < 5.0
    record = json.loads((ctx.out_dir / "alignment.json").read_text())
    for key in ("offset_ms", "drift_ppm", "confidence", "method", "segments", "flags"):
        assert key in record
    assert [s["sentence"] for s in record["segments"]] == ["S0001", "S0002"]
    for seg in record["segments"]:
        arrays, meta = load_npz(ctx.out_dir / f"{seg['sentence']}.npz")
        n = arrays["face"].shape[0]
        assert n == meta["n_frames"] == round((seg["frame_end"] - seg["frame_start"]) / 100 * 30)
        assert arrays["face"].shape == (n, len(LABELS), 3)
        assert arrays["head_pose"].shape == (n, 4, 4)
        assert arrays["status"].shape == (n, len(LABELS)) and arrays["status"].dtype == np.uint8
        np.testing.assert_allclose(arrays["neutral_face"], take["face"][3])
        assert meta["fps"] == 30 and meta["frame_range"] == [seg["frame_start"], seg["frame_end"]]
        wav = read_wav(ctx.out_dir / f"{seg['sentence']}.wav")
        assert wav.rate == 16000 and wav.audio.ndim == 1 and wav.subtype == "PCM_16"
        assert wav.frames == round(n / 30 * 16000)
        clip = SentenceClip.load(ctx.out_dir / f"{seg['sentence']}.npz")
        assert clip.sentence == seg["sentence"] and clip.take == "T001" and clip.fps == 30
        assert clip.frame_range == (seg["frame_start"], seg["frame_end"]) and clip.n_frames == n
        # the clip's first frame's motion matches the capture at the segment's start
        np.testing.assert_allclose(arrays["face"][5], take["face"][seg["frame_start"]
                                   + round(5 / 30 * 100)], atol=1.5)


def test_run_item_clip_audio_matches_mouth(tmp_path):
    # the per-sentence WAV and motion line up: correlation peaks at zero lag
    take = synth_take(n_sentences=1, offset_ms=333.0, seed=12)
    inputs = _write_inputs(tmp_path, take)
    ctx = _ctx(tmp_path, inputs, sentences=["S0001"], params={"fps": 100})
    align_stage.run_item(ctx)
    arrays, _ = load_npz(ctx.out_dir / "S0001.npz")
    wav = read_wav(ctx.out_dir / "S0001.wav")
    env = sync.speech_envelope(wav.audio, wav.rate)
    mouth = sync.mouth_signal(arrays["face"], LABELS)
    ref = resample.resample_signal(mouth, 100.0, 1000.0, env.size)
    assert abs(sync.estimate_offset(ref, env, 1000.0, max_offset_ms=300).offset_ms) < 5.0


def test_run_item_manual_offset_and_missing_audio(tmp_path):
    take = synth_take(n_sentences=1, seed=13)
    inputs = _write_inputs(tmp_path, take)
    summary = align_stage.run_item(_ctx(tmp_path, inputs, sentences=["S0001"], offset_ms=12.5))
    assert summary["method"] == "manual" and summary["offset_ms"] == 12.5
    empty = _write_inputs(tmp_path / "e", take, audio=np.zeros(0, np.float32))
    with pytest.raises(InputError, match=r"T001\.wav"):
        align_stage.run_item(_ctx(tmp_path / "e", empty, sentences=["S0001"]))


def test_sentence_clip_refuses_a_wrong_dtype(tmp_path):
    take = synth_take(n_sentences=1, seed=13)
    inputs = _write_inputs(tmp_path, take)
    ctx = _ctx(tmp_path, inputs, sentences=["S0001"])
    align_stage.run_item(ctx)
    arrays, meta = load_npz(ctx.out_dir / "S0001.npz")
    bad = tmp_path / "bad" / "S0001.npz"
    save_npz(bad, meta, **{**arrays, "status": arrays["status"].astype(np.float32)})
    with pytest.raises(ArtifactError, match=r"S0001\.npz.*status has dtype float32, expected uint8"):
        SentenceClip.load(bad)
    # a clean take whose face is float32 is refused by the align item, naming clean.npz
    arrays, meta = load_npz(inputs["clean"] / "clean.npz")
    save_npz(inputs["clean"] / "clean.npz", meta, **{**arrays, "face": arrays["face"].astype(np.float32)})
    with pytest.raises(ArtifactError, match=r"clean\.npz.*face has dtype float32, expected float64"):
        align_stage.run_item(_ctx(tmp_path / "again", inputs, sentences=["S0001"]))


def test_a_neutral_frame_outside_the_take_is_a_stage_error(tmp_path):
    from pipeline.errors import StageError

    take = synth_take(n_sentences=1, seed=13)
    raw, clean = tmp_path / "raw", tmp_path / "clean"
    _raw_take(take).save(raw)
    _clean_take(take, neutral_frame=take["face"].shape[0]).save(clean)
    with pytest.raises(StageError, match=r"neutral_frame \d+ outside the take"):
        align_stage.run_item(_ctx(tmp_path, {"raw": raw, "clean": clean}, sentences=["S0001"]))


# --------------------------------------------------------------------------------------------
# refinements: derivative correlation, half-height edges, silent phonemes from the motion

def test_refine_offset_recovers_shift_from_a_rough_start():
    rng = np.random.default_rng(2)
    x = np.convolve(rng.normal(size=8000), np.hanning(61), mode="same")
    shift = 87
    for start in (80.0, 95.0):  # within the +-20 ms search
        est = sync.refine_offset(x[: 8000 - shift], x[shift:], 1000.0, offset_ms=start)
        assert est.offset_ms == pytest.approx(87.0, abs=0.2) and not est.at_limit
    est = sync.refine_offset(x[: 8000 - shift], x[shift:], 1000.0, offset_ms=40.0, search_ms=10.0)
    assert est.at_limit and est.offset_ms == 40.0  # true peak outside: the start is kept


def test_estimate_drift_derivative_pass_with_prior():
    rng = np.random.default_rng(1)
    fs, d = 1000.0, -150e-6
    t = np.arange(int(90 * fs)) / fs
    base = np.convolve(rng.normal(size=t.size + 200), np.hanning(61), mode="same")
    ref = np.interp(t, np.arange(base.size) / fs, base)
    env = np.interp(np.arange(t.size) / fs / (1 + d) + 0.02, np.arange(base.size) / fs, base)
    ppm, off, info = sync.estimate_drift(ref, env, fs, offset_ms=20.0, search_ms=5.0,
                                       prior_ppm=-120.0, derivative=True)
    assert ppm == pytest.approx(-150.0, abs=5.0)
    assert off == pytest.approx(20.0, abs=0.5)
    assert info["drift_se_ppm"] is not None


def test_half_height_edges_at_ramp_middles():
    fs = 1000.0
    env = np.full(1000, 1e-3)
    env[300:320] = np.linspace(0.0, 1.0, 20)  # rises through 0.5 at 309.5 ms
    env[320:600] = 1.0
    env[600:620] = np.linspace(1.0, 0.0, 20)  # falls through 0.5 at 609.5 ms
    on, off = segmentation._half_height_edges(env, fs, 0.301, 0.619)  # a low threshold's edges
    assert on == pytest.approx(0.3095, abs=1e-3)
    assert off == pytest.approx(0.6095, abs=1e-3)
    # the level is the one next to each edge: a quiet ending after a loud vowel keeps its edge
    env[500:600] = 0.2
    _, off = segmentation._half_height_edges(env, fs, 0.301, 0.619)
    assert off == pytest.approx(0.6095, abs=1e-3)


def _generated(texts, offset_ms, seed=3):
    from pipeline.synthetic.corpus import make_take

    take = make_take(texts, seed=seed, take_index=0, offset_ms=offset_ms)
    face = take["face_clean"]
    n = face.shape[0]
    phon = take["phonemes"]
    return {"face": face, "labels": LABELS, "rate": 100.0,
            "audio": take["audio"].astype(np.float32) / 32767.0, "audio_rate": 16000,
            "bounds": np.asarray(take["sentence_bounds"]), "offset_ms": offset_ms,
            "head_pose": np.tile(np.eye(4), (n, 1, 1)),
            "status": np.full(face.shape[:2], Status.MEASURED, np.uint8), "phonemes": phon}


def test_sentence_bounds_include_silent_stop_closure_and_final_glottal_stop():
    # "kakak ..." opens with a /k/ closure (silent: only the burst is heard); "... enak" ends
    # in a glottal stop (silent). The truth's bounds are the first phoneme's start and the
    # last one's end, so both edges must come from the mouth's motion.
    take = _generated(["kakak pergi ke pasar", "masakan nenek paling enak"], offset_ms=-213.7)
    assert take["phonemes"][0][0] == "k" and take["phonemes"][-1][0] == "?"
    alignment, _ = run_align(take)
    assert abs(alignment.offset_ms + 213.7) < 5.0
    speech_s = np.array([s.speech_s for s in alignment.segments])
    err_ms = (speech_s - take["bounds"]) * 1000
    assert np.abs(err_ms).max() < 30.0, err_ms
    notes = alignment.details["bounds"]
    assert notes[0].get("release_onset") and "start_from_motion_ms" in notes[0]
    assert "end_from_motion_ms" in notes[1]
    # without the refinement the /k/ start is late by about its closure and the end early
    plain, _ = run_align(take, params={"refine_bounds": False})
    plain_ms = (np.array([s.speech_s for s in plain.segments]) - take["bounds"]) * 1000
    assert plain_ms[0, 0] > 30.0 and plain_ms[1, 1] < -30.0


def test_voiced_sentence_edges_stay_acoustic():
    take = _generated(["saya suka baju", "ibu membeli buku"], offset_ms=77.0, seed=4)
    alignment, _ = run_align(take)
    err_ms = (np.array([s.speech_s for s in alignment.segments]) - take["bounds"]) * 1000
    # edges sit where each band falls to a tenth of its level (pipeline.mocap.activity): on the
    # synthesizer's 10 ms ramps, which the truth splits in the middle, some ms outside them
    assert np.abs(err_ms).max() < 20.0, err_ms
    assert not any(n.get("start_from_motion_ms") for n in alignment.details.get("bounds", []))


# --------------------------------------------------------------------------------------------
# one resampler

def test_resample_linear_holds_the_render_s_contract():
    d = np.arange(11, dtype=np.float64)[:, None, None] * np.ones((1, 2, 3))
    same, none = resample.resample_linear(d, None, source_fps=25, fps=25)
    np.testing.assert_array_equal(same, d)
    assert none is None
    half, _ = resample.resample_linear(d, None, source_fps=50, fps=25)
    np.testing.assert_allclose(half[:, 0, 0], np.arange(0, 11, 2))
    h = np.tile(np.eye(4), (2, 1, 1))
    h[1, :3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]       # 90 degrees about z
    h[1, :3, 3] = [2, 0, 0]
    d2, h2 = resample.resample_linear(d[:2], h, source_fps=1, fps=2)
    assert len(d2) == 3 and h2 is not None
    c = np.cos(np.radians(45))
    np.testing.assert_allclose(h2[1, :3, :3], [[c, -c, 0], [c, c, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(h2[1, :3, 3], [1, 0, 0])
    np.testing.assert_allclose(h2[2], h[1], atol=1e-12)
    with pytest.raises(ValueError, match="`head_pose` must have shape"):
        resample.resample_linear(d, h, source_fps=1, fps=2)


def test_resample_poses_follows_a_known_rotation_and_skips_missing_poses():
    from scipy.spatial.transform import Rotation

    rate, n = 100.0, 300
    t = np.arange(n) / rate
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(np.outer(np.deg2rad(20) * t, [0, 1, 0])).as_matrix()
    poses[:, :3, 3] = np.stack([10 * t, np.zeros(n), np.zeros(n)], axis=1)
    poses[100:110] = np.nan                                   # no pose there: slerp across
    out = resample.resample_poses(poses, rate, 25, start_frame=40, n_out=50)
    t_out = 0.4 + np.arange(50) / 25
    want = Rotation.from_rotvec(np.outer(np.deg2rad(20) * t_out, [0, 1, 0])).as_matrix()
    np.testing.assert_allclose(out[:, :3, :3], want, atol=1e-9)
    np.testing.assert_allclose(out[5:-5, 0, 3], 10 * t_out[5:-5], atol=1e-3)
    assert np.isfinite(out).all()
    one = resample.resample_poses(poses[:1], rate, 25, n_out=3)
    np.testing.assert_array_equal(one, np.repeat(poses[:1], 3, axis=0))


# --------------------------------------------------------------------------------------------
# the align command

def _take_files(tmp_path: Path) -> tuple[Path, Path]:
    from pipeline.formats.c3d import write_c3d
    from pipeline.formats.wav import write_wav
    from pipeline.synthetic.corpus import make_take

    take = make_take(["saya suka baju yang berwarna merah tua"], seed=0, take_index=0, offset_ms=120.0)
    c3d, wav = tmp_path / "T001.c3d", tmp_path / "T001.wav"
    write_c3d(c3d, take["markers"], list(LABELS), 100.0)
    write_wav(wav, take["audio"], 16000)
    return c3d, wav


def _corpus(tmp_path: Path, stage_parameters: dict) -> Path:
    doc = {
        "corpus": "cli",
        "sentences": [{"id": "S0001", "text": "saya suka baju yang berwarna merah tua"}],
        "takes": [{"id": "T001", "c3d": "T001.c3d", "wav": "T001.wav", "sentences": ["S0001"]}],
        "markerset": {"labels": list(LABELS), "head": list(HEAD)},
        "characters": ["serpent"],
        "stage_parameters": stage_parameters,
    }
    path = tmp_path / "corpus.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _pipeline(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_align_command_uses_the_corpus_parameters(tmp_path):
    c3d, wav = _take_files(tmp_path)
    plain = _pipeline("align", c3d, wav, "--sentences", "S0001", "--json")
    assert plain.returncode == 0, plain.stderr
    default = json.loads(plain.stdout)
    assert default["method"] == "xcorr" and abs(default["offset_ms"] - 120.0) < 5.0
    corpus = _corpus(tmp_path, {"align": {"padding_s": 0.0}, "clean": {"cutoff_hz": 8.0}})
    used = _pipeline("align", c3d, wav, "--sentences", "S0001", "--corpus", corpus, "--json")
    assert used.returncode == 0, used.stderr
    tight = json.loads(used.stdout)
    (a,), (b,) = default["segments"], tight["segments"]
    # the default pads 0.2 s (20 frames) on each side; the corpus asks for none
    assert 19 <= b["frame_start"] - a["frame_start"] <= 21 and 19 <= a["frame_end"] - b["frame_end"] <= 21
    text = _pipeline("align", c3d, wav, "--sentences", "S0001", "--corpus", corpus)
    assert text.returncode == 0 and "S0001" in text.stdout and "method xcorr" in text.stdout


def test_align_command_with_a_bad_corpus_fails_naming_file_and_key(tmp_path):
    c3d, wav = tmp_path / "T001.c3d", tmp_path / "T001.wav"   # not read: the corpus fails first
    corpus = _corpus(tmp_path, {"align": {"fsp": 30}})
    proc = _pipeline("align", c3d, wav, "--corpus", corpus, "--json")
    assert proc.returncode == 1
    error = json.loads(proc.stdout)
    assert "stage_parameters.align.fsp" in error["error"] and error["file"] == str(corpus)
    corpus = _corpus(tmp_path, {"align": {"fps": 24}})
    proc = _pipeline("align", c3d, wav, "--corpus", corpus, "--json")
    assert proc.returncode == 1 and "stage_parameters.align.fps" in json.loads(proc.stdout)["error"]


# --------------------------------------------------------------------------------------------
# a lag between mouth and sound (av_lag_ms)


def test_a_known_lag_of_the_mouth_behind_the_sound_is_taken_out_with_its_sign():
    """A sample take whose mouth moves 70 ms after its sound (``make_take(av_lag_ms=70)``, align's
    sign), at a clock offset of 120 ms: the correlation finds offset + lag, ``av_lag_ms = 70``
    gives the clock offset back (measured 0.3 ms off; 2.9 ms before the refinement), and the same
    take synchronised by hand measures the lag (``details.measured_av_lag_ms``: 73.0 ms). A sign
    error is 140 ms off."""
    from pipeline.mocap.cleaning import CleanParams, clean_take
    from pipeline.synthetic.corpus import PAPER_SENTENCES, make_take

    offset_ms, lag_ms = 120.0, 70.0
    take = make_take(PAPER_SENTENCES[:1], seed=0, take_index=3, offset_ms=offset_ms, av_lag_ms=lag_ms)
    markers = take["markers"]
    raw = RawTake(markers=markers, valid=np.isfinite(markers).all(axis=2), analogs=np.zeros((0, 0)),
                  audio=(take["audio"] / 32767.0).astype(np.float32), labels=LABELS, rate=100.0,
                  frames=markers.shape[0], audio_rate=16000, wav="/data/T004.wav")
    clean = clean_take(raw, CleanParams(head_labels=tuple(HEAD)), neutral_frame=0)

    def align(av_lag_ms: float, manual_ms: float | None = None) -> al.Alignment:
        script = al.TakeScript(sentences=("S0001",), offset_ms=manual_ms)
        return al.align_take(clean, raw, al.AlignParams(av_lag_ms=av_lag_ms), script=script,
                             source="T004.wav", take="T004").alignment

    heard = align(0.0)
    assert heard.method == "xcorr" and abs(heard.offset_ms - (offset_ms + lag_ms)) < 5.0, heard.offset_ms
    known = align(lag_ms)
    assert abs(known.offset_ms - offset_ms) < 5.0, known.offset_ms
    assert abs(known.details["feature_offset_ms"] - offset_ms) < 10.0, known.details["feature_offset_ms"]
    assert al.SYNC_UNCERTAIN not in known.flags
    # speech starts where its sound starts: lag before the mouth's first phoneme (measured 5 ms off)
    start = known.segments[0].speech_s[0]
    assert abs(start - (take["sentence_bounds"][0][0] - lag_ms / 1000)) < 0.025, start
    by_hand = align(0.0, manual_ms=offset_ms)
    assert by_hand.method == "manual"
    assert abs(by_hand.details["measured_av_lag_ms"] - lag_ms) < 5.0, by_hand.details


# --------------------------------------------------------------------------------------------
# known answers for the pieces around align_take: the manifest entry, alignment.json, a take
# without audio, the measured lag and the clips (issue 19: tests that fail when the code is wrong)


def test_take_script_from_entry_keeps_the_manifest_entry():
    # YAML gives lists and ints; the script holds tuples of floats
    entry = {"id": "T001", "sentences": ["S0002", "S0001"], "ranges": [[0.5, 2], [2.25, 3]], "offset_ms": -42}
    script = al.TakeScript.from_entry(entry)
    assert script == al.TakeScript(sentences=("S0002", "S0001"), ranges=((0.5, 2.0), (2.25, 3.0)),
                                   offset_ms=-42.0)
    assert all(type(v) is float for r in script.ranges for v in r) and type(script.offset_ms) is float
    # a manual offset of 0 is a manual offset; nothing given is nothing
    assert al.TakeScript.from_entry({"offset_ms": 0}).offset_ms == 0.0
    empty = {"sentences": [], "ranges": None, "offset_ms": None}
    assert al.TakeScript.from_entry(None) == al.TakeScript.from_entry(empty) == al.TakeScript()


def test_alignment_to_dict_is_alignment_json_with_its_rounding():
    seg = segmentation.Segment("S0001", 12, 80, 0.12345678, 0.76543211, (0.33333333, 0.66666666))
    alignment = al.Alignment(offset_ms=-12.3456789, drift_ppm=45.678912, confidence=0.87654321, method="xcorr",
                             segments=(seg,), flags=(al.SYNC_UNCERTAIN,), details={"sync": {"score": 1.5}})
    record = alignment.to_dict()
    assert record == {
        "offset_ms": -12.3457, "drift_ppm": 45.679, "confidence": 0.8765, "method": "xcorr",
        "segments": [{"sentence": "S0001", "frame_start": 12, "frame_end": 80, "audio_start_s": 0.123457,
                      "audio_end_s": 0.765432, "speech_start_s": 0.333333, "speech_end_s": 0.666667}],
        "flags": ["sync_uncertain"], "details": {"sync": {"score": 1.5}},
    }
    assert json.loads(json.dumps(record)) == record


@pytest.fixture(scope="module")
def mute_take():
    """A two-sentence synthetic take (7.4 s at 100 Hz) whose WAV is not declared: motion only."""
    take = synth_take(n_sentences=2, seed=5)
    take["audio_rate"] = 0
    raw = dataclasses.replace(_raw_take(take, audio=np.zeros(0, np.float32)), wav="")
    return take, _clean_take(take), raw


def test_a_motion_only_take_keeps_its_entry_s_ranges_and_offset_exactly(mute_take):
    _, clean, raw = mute_take
    # the second range ends past frame M (37 markers): frames count along the first axis
    script = al.TakeScript.from_entry({"sentences": ["A", "B"], "ranges": [[0.5, 2], [2.25, 6.5]],
                                       "offset_ms": -42})
    result = al.align_take(clean, raw, al.AlignParams(), script=script, source="T.c3d", take="T")
    assert result.alignment == al.Alignment(
        offset_ms=-42.0, drift_ppm=0.0, confidence=1.0, method="manual",
        segments=(segmentation.Segment("A", 50, 200, 0.0, 0.0, (0.5, 2.0)),      # no padding on ranges
                  segmentation.Segment("B", 225, 650, 0.0, 0.0, (2.25, 6.5))),
        flags=(al.MOTION_ONLY,), details={"audio": "none", "segmentation": "ranges"})
    assert result.audio.shape == (0,)
    bad = al.TakeScript(sentences=("A", "B", "C"), ranges=((0.5, 2.0), (2.25, 6.5)))
    with pytest.raises(InputError, match=r"^take T: T\.c3d: the manifest gives 2 ranges for 3 sentences$"):
        al.align_take(clean, raw, al.AlignParams(), script=bad, source="T.c3d", take="T")


def _mouth_segments(take: dict, p: al.AlignParams) -> tuple[segmentation.Segment, ...] | None:
    """The oracle of a motion-only take without ranges: motion_regions with align's settings,
    grouped at the pauses of at least sentence_gap_s, padded by padding_s; None: no regions."""
    from pipeline.mocap.motion_activity import motion_regions

    regions = motion_regions(take["face"], take["labels"], take["rate"], vad_high=p.vad_high, vad_low=p.vad_low,
                             min_range_db=p.motion_min_range_db, min_speech_s=p.min_speech_s,
                             merge_gap_s=p.merge_gap_s, smooth_s=p.motion_smooth_s)
    if regions.shape[0] == 0:
        return None
    n = 1 + int(np.sum(regions[1:, 0] - regions[:-1, 1] >= p.sentence_gap_s))
    speech = segmentation.assign_sentences(regions, n, sentence_gap_s=p.sentence_gap_s, gap_ratio=p.gap_ratio)
    assert speech is not None   # the pauses of at least sentence_gap_s split it
    rate, n_frames = take["rate"], take["face"].shape[0]
    return tuple(segmentation.Segment(f"s{i + 1:02d}", max(0, int(np.floor((s0 - p.padding_s) * rate))),
                                      min(n_frames, int(np.ceil((s1 + p.padding_s) * rate))), 0.0, 0.0,
                                      (float(s0), float(s1)))
                 for i, (s0, s1) in enumerate(speech))


@pytest.mark.parametrize("setting", [{}, {"vad_high": 0.9}, {"vad_low": 0.3}, {"motion_min_range_db": 80.0},
                                     {"min_speech_s": 2.5}, {"merge_gap_s": 1.0}, {"motion_smooth_s": 0.0},
                                     {"padding_s": 0.05}])
def test_a_motion_only_take_without_ranges_is_cut_where_its_mouth_moves(mute_take, setting):
    take, clean, raw = mute_take
    p = al.AlignParams.from_mapping(setting)
    want = _mouth_segments(take, p)
    if setting:   # the setting changes the answer: align must pass it on
        assert want != _mouth_segments(take, al.AlignParams())
    if want is None:
        with pytest.raises(InputError, match=r"^take T: T\.c3d: the mouth does not move like speech anywhere "
                           r"in the take, or never rests \(no audio, no ranges\); give the take's ranges$"):
            al.align_take(clean, raw, p, source="T.c3d", take="T")
        return
    alignment = al.align_take(clean, raw, p, source="T.c3d", take="T").alignment
    assert alignment == al.Alignment(offset_ms=0.0, drift_ppm=0.0, confidence=0.0, method="none", segments=want,
                                     flags=(al.MOTION_ONLY,),
                                     details={"audio": "none", "segmentation": "mouth_motion"})


def test_a_motion_only_take_the_mouth_cannot_segment_names_the_file_take_and_cause(mute_take):
    _, clean, raw = mute_take
    own = tuple(f"m{i}" for i in range(len(LABELS)))   # no Table 1 names and no roles
    unnamed = dataclasses.replace(clean, labels=own)
    with pytest.raises(InputError, match=r"^take T: T\.c3d: no audio and no ranges, and the mouth's motion cannot "
                       r"segment it: .*no marker has a mouth role.*; give the take's ranges$") as info:
        al.align_take(unnamed, dataclasses.replace(raw, labels=own), al.AlignParams(), source="T.c3d", take="T")
    assert info.value.file == "T.c3d" and info.value.take == "T"
    with pytest.raises(InputError, match=r"^take T: T\.c3d: 2 regions of mouth motion \(pauses \[0\.7\] s\) "
                       r"cannot be matched to 5 sentences$"):
        al.align_take(clean, raw, al.AlignParams(), script=al.TakeScript(sentences=tuple("ABCDE")),
                      source="T.c3d", take="T")


def _lag_signals(lag_ms: float, offset_ms: float) -> al._Signals:
    """Features of a take whose sound is at audio time ``t_c - offset`` and whose mouth moves
    ``lag_ms`` after it (C3D time): one smoothed noise as the loudness and the lips' opening."""
    from pipeline.mocap.features import FEATURE_RATE

    rng = np.random.default_rng(0)
    base_t = np.arange(1600) / FEATURE_RATE
    base = np.convolve(rng.normal(size=base_t.size), np.hanning(15), mode="same")
    t = 2.0 + np.arange(1200) / FEATURE_RATE
    loud = np.interp(t, base_t, base)
    mouth = np.interp(t - (offset_ms + lag_ms) / 1000, base_t, base)
    return al._Signals(audio=np.zeros(0), envelope=np.zeros(0), mouth=None, motion_features={"lips_mid": mouth},
                       speech_features={"energy": loud, "low": loud}, fs=1000.0, take_s=12.0, audio_s=12.0)


@pytest.mark.parametrize(("lag_ms", "offset_ms"), [(43.7, 0.0), (-61.3, 12.5), (100.0, -300.0)])
def test_the_measured_lag_of_the_mouth_behind_the_sound_has_its_sign(lag_ms, offset_ms):
    details: dict = {}
    al._measure_av_lag(_lag_signals(lag_ms, offset_ms), offset_ms, details)
    assert details["measured_av_lag_ms"] == pytest.approx(lag_ms, abs=2.0)   # measured 1.7, 0.9 and 0.1 ms off
    assert details["measured_av_lag_confidence"] > 0.99
    _assert_rounded_lag(details)


def _assert_rounded_lag(details: dict) -> None:
    """alignment.json's rounding: the lag to 0.01 ms, its confidence (at most 0.9999) to 1e-4, floats."""
    lag, confidence = details["measured_av_lag_ms"], details["measured_av_lag_confidence"]
    assert type(lag) is float and lag == round(lag, 2)
    assert type(confidence) is float and confidence == round(confidence, 4) and 0.0 <= confidence < 1.0


@pytest.mark.parametrize("lag_ms", [150.0, -150.0, 250.0])
def test_a_lag_at_or_beyond_the_150_ms_window_is_not_reported_as_one(lag_ms):
    # the lag is searched within +-150 ms of the known offset; at its edge it is not measured.
    # 250 ms away this noise's side peak is found (76 ms, confidence 0.82), but never the 250 ms
    details: dict = {}
    al._measure_av_lag(_lag_signals(lag_ms, 0.0), 0.0, details)
    if abs(lag_ms) <= 150.0:
        assert details == {}
    else:
        assert abs(details["measured_av_lag_ms"]) < 150.0 and details["measured_av_lag_confidence"] < 0.9
        _assert_rounded_lag(details)


_CLIP_TAKES = {  # (capture rate, output fps): segments (frame_start, frame_end) -> clip frames
    (100.0, 30): {(0, 60): 18, (100, 200): 30, (250, 300): 15, (70, 71): 1},
    (24.0, 100): {(0, 14): 58, (24, 48): 100, (60, 72): 50, (50, 51): 4},   # the output finer than the capture
}


def _clip_take(rate: float, segments, *, neutral_frame: int = 10):
    """A 3 s take of four markers moving slowly, a head turning 20 deg/s about y, random statuses
    (a marker MISSING for 4 frames with its position kept, one NaN sample marked filled), its
    audio a 3 Hz tone at 8 kHz recorded from 120 ms before the capture on a clock 50 ppm fast."""
    from scipy.spatial.transform import Rotation

    n, labels = int(3 * rate), ("A", "B", "C", "D")
    t = np.arange(n) / rate
    face = np.stack([np.sin(2 * np.pi * 0.4 * t[:, None] + np.arange(4)), np.repeat(10 * t[:, None], 4, axis=1),
                     np.tile(np.arange(4.0), (n, 1))], axis=2)
    rng = np.random.default_rng(1)
    status = rng.choice(np.array([Status.MEASURED, Status.FILLED_SPLINE, Status.FILLED_PCA, Status.REPAIRED_SPIKE],
                                 np.uint8), size=(n, 4))
    mid = segments[1]
    status[mid[0] + 2:mid[0] + 6, 1] = Status.MISSING
    face[mid[0] + (mid[1] - mid[0]) // 2, 2] = np.nan
    status[mid[0] + (mid[1] - mid[0]) // 2, 2] = Status.FILLED_SPLINE
    pose = np.tile(np.eye(4), (n, 1, 1))
    pose[:, :3, :3] = Rotation.from_rotvec(np.outer(np.deg2rad(20) * t, [0, 1, 0])).as_matrix()
    pose[:, :3, 3] = np.stack([10 * t, np.zeros(n), np.zeros(n)], axis=1)
    clean = CleanTake(markers=face, face=face, head_pose=pose, status=status, confidence=np.ones((n, 4), np.float32),
                      labels=labels, rate=rate, neutral_frame=neutral_frame)
    offset_ms, drift_ppm, k = -120.0, 50.0, 1 + 50e-6
    segs = tuple(segmentation.Segment(f"S{i}", f0, f1, (f0 / rate + 0.12) * k, (f1 / rate + 0.12) * k,
                                      (f0 / rate, f1 / rate)) for i, (f0, f1) in enumerate(segments))
    alignment = al.Alignment(offset_ms=offset_ms, drift_ppm=drift_ppm, confidence=1.0, method="manual",
                             segments=segs)
    tone = np.sin(2 * np.pi * 3.0 * np.arange(int(3.5 * 8000)) / 8000)
    return clean, al.AlignResult(alignment=alignment, audio=tone)


@pytest.mark.parametrize(("rate", "fps"), list(_CLIP_TAKES))
def test_cut_clips_against_the_take_sliced_at_the_output_rate(rate, fps):
    from scipy.spatial.transform import Rotation

    frames = _CLIP_TAKES[rate, fps]
    clean, result = _clip_take(rate, list(frames))
    p = al.AlignParams(fps=fps, audio_rate=8000)
    cuts = al.cut_clips(result, clean, p, take="T7")
    face, n = clean.face, clean.face.shape[0]
    assert [c.clip.sentence for c in cuts] == ["S0", "S1", "S2", "S3"]
    for cut, seg, n_out in zip(cuts, result.alignment.segments, frames.values(), strict=True):
        clip, f0 = cut.clip, seg.frame_start
        assert clip.n_frames == n_out and clip.face.shape == (n_out, 4, 3)
        t_out = f0 / rate + np.arange(n_out) / fps
        # each output frame's status is its nearest capture frame's (none past the last one)
        nearest = np.abs(t_out[:, None] - np.arange(n)[None, :] / rate).argmin(axis=1)
        np.testing.assert_array_equal(clip.status, clean.status[nearest])
        # the motion resampled (the documented step), NaN where that frame is missing or unmeasured
        want = resample.resample_motion(face, rate, fps, start_frame=f0, n_out=n_out)
        want[(clean.status[nearest] == Status.MISSING) | ~np.isfinite(face[nearest]).all(axis=2)] = np.nan
        np.testing.assert_array_equal(clip.face, want)
        turn = Rotation.from_rotvec(np.outer(np.deg2rad(20) * np.minimum(t_out, (n - 1) / rate), [0, 1, 0]))
        np.testing.assert_allclose(clip.head_pose[:, :3, :3], turn.as_matrix(), atol=1e-9)
        # its audio: the tone at t_a = (t_c + 0.12 s)(1 + 50 ppm), as long as the clip
        t_c = f0 / rate + np.arange(round(n_out / fps * 8000)) / 8000
        assert cut.audio is not None and cut.audio.dtype == np.float32
        np.testing.assert_allclose(cut.audio, np.sin(2 * np.pi * 3.0 * (t_c + 0.12) * (1 + 50e-6)), atol=1e-5)
        assert (clip.take, clip.labels, clip.fps, clip.audio_rate) == ("T7", ("A", "B", "C", "D"), fps, 8000)
        assert clip.frame_range == (f0, seg.frame_end)
        assert clip.audio_range_s == (seg.audio_start_s, seg.audio_end_s)
        np.testing.assert_array_equal(clip.neutral_face, face[10])    # frame 10: more frames than markers
        for name, want_dtype in (("face", np.float64), ("head_pose", np.float64), ("status", np.uint8),
                                 ("neutral_face", np.float64)):
            assert getattr(clip, name).dtype == want_dtype, name
    assert np.isnan(cuts[1].clip.face).any() and np.isfinite(cuts[1].clip.face).any()
    # a float32 take gives the clip's declared float64 neutral face
    single = dataclasses.replace(clean, face=face.astype(np.float32))
    assert al.cut_clips(result, single, p)[0].clip.neutral_face.dtype == np.float64
    with pytest.raises(ValueError, match=rf"^neutral_frame {n} outside the take$"):
        al.cut_clips(result, dataclasses.replace(clean, neutral_frame=n), p)
