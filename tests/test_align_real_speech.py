"""Alignment on real speech: the FACEGOOD takes of ``shared/data/speech`` (16 kHz Mandarin and the
speaker's mouth solved from video, recorded together), turned into capture takes of the marker
layout (pipeline.synthetic.speech_takes) with speech-unrelated jaw, lip and head motion, noise,
gaps, and the WAV shifted by known amounts.

The recordings carry their own motion-to-sound lag of about one video frame (their README: the
motion trails the sound by 15-25 ms), so absolute answers are allowed one frame (33 ms) on top of
the 20 ms target, and the shift itself is checked as the difference between two shifts of the
same window, which that lag cancels from.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.mocap import markerset
from pipeline.mocap.alignment import SYNC_UNCERTAIN, AlignParams, TakeScript, align_take
from pipeline.mocap.cleaning import CleanParams, clean_take
from pipeline.mocap.features import articulator_features, speech_features
from pipeline.synthetic.speech_takes import Recording, load_facegood, make_speech_take

SPEECH = Path(__file__).resolve().parents[2] / "shared" / "data" / "speech"
NAMES = ("1114_2_01", "1114_3_15", "1114_3_16")
FRAME_MS = 1000.0 / 30.0

pytestmark = pytest.mark.skipif(not (SPEECH / "1114_3_15.npz").exists(), reason=f"no real speech in {SPEECH}")


@pytest.fixture(scope="module")
def recordings() -> dict[str, Recording]:
    return {n: load_facegood(SPEECH / f"{n}.npz", SPEECH / f"{n}.wav") for n in NAMES}


def _align(rec: Recording, *, start_s: float, duration_s: float, offset_ms: float, rate: float = 100.0,
           seed: int = 0, audio: np.ndarray | None = None, nuisance_mm: float = 1.0):
    take = make_speech_take(rec, start_s=start_s, duration_s=duration_s, offset_ms=offset_ms, rate=rate,
                            seed=seed, nuisance_mm=nuisance_mm)
    raw = take.raw_take()
    if audio is not None:
        raw = dataclasses.replace(raw, audio=audio.astype(np.float32))
    clean = clean_take(raw, CleanParams(head_labels=tuple(markerset.HEAD)))
    for script in (TakeScript(), TakeScript(ranges=((0.0, duration_s),))):
        try:
            return align_take(clean, raw, AlignParams(), script=script, source=f"{rec.name}.wav").alignment
        except InputError as exc:
            if "speech regions" not in exc.reason:
                raise
    raise AssertionError("unreachable")


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("offset_ms", [-312.5, 187.3])
def test_a_ten_second_take_gets_its_offset(recordings, name, offset_ms):
    a = _align(recordings[name], start_s=5.0, duration_s=10.0, offset_ms=offset_ms, seed=3)
    assert a.method == "xcorr"
    assert abs(a.offset_ms - offset_ms) <= 20.0 + FRAME_MS
    assert SYNC_UNCERTAIN not in a.flags
    assert a.details["sync"]["confidence"] >= a.details["sync"]["threshold"]


@pytest.mark.parametrize(("name", "start_s"), [("1114_3_15", 12.0), ("1114_3_16", 31.0), ("1114_2_01", 41.7)])
def test_the_shift_of_a_one_sentence_take_is_recovered_at_30_and_100_hz(recordings, name, start_s):
    # the same 2.6 s window at two shifts: the recording's own lag cancels from the difference
    checked = 0
    for rate in (30.0, 100.0):
        a = _align(recordings[name], start_s=start_s, duration_s=2.6, offset_ms=-240.0, rate=rate, seed=5)
        b = _align(recordings[name], start_s=start_s, duration_s=2.6, offset_ms=+163.0, rate=rate, seed=5)
        if SYNC_UNCERTAIN in a.flags or SYNC_UNCERTAIN in b.flags:
            continue   # said so; the benchmark counts how often
        checked += 1
        assert abs((b.offset_ms - a.offset_ms) - 403.0) <= 20.0, (rate, a.offset_ms, b.offset_ms)
    assert checked, "every estimate of this window was flagged: nothing was checked"


def test_no_confident_answer_is_far_off_on_one_sentence_takes(recordings):
    # a spread of windows and shifts; whatever is not flagged must be within 40 ms of the shift plus
    # the window's own lag (the window unshifted, at 100 Hz, without the nuisance motion: 1114_2_01
    # was corrected by hand and some of its windows lag by 50-80 ms)
    rng = np.random.default_rng(7)
    accepted = 0
    for k in range(12):
        name = NAMES[k % 3]
        rec = recordings[name]
        d = float(rng.uniform(2.0, 3.0))
        t0 = float(rng.uniform(1.0, rec.duration_s - d - 1.0))
        shift = float(rng.uniform(-400.0, 400.0))
        a = _align(rec, start_s=t0, duration_s=d, offset_ms=shift, rate=float(rng.choice([30.0, 100.0])),
                   seed=k)
        if SYNC_UNCERTAIN in a.flags:
            continue
        accepted += 1
        ref = _align(rec, start_s=t0, duration_s=d, offset_ms=0.0, seed=k, nuisance_mm=0.0)
        lag = ref.offset_ms if SYNC_UNCERTAIN not in ref.flags else 25.0
        assert abs(a.offset_ms - shift - lag) <= 40.0, (name, t0, shift, lag, a.offset_ms, a.confidence)
    assert accepted >= 6


def test_another_take_s_audio_is_never_a_confident_match(recordings):
    # the motion of one recording against the speech of another: nothing to find
    motion_rec, audio_rec = recordings["1114_3_15"], recordings["1114_3_16"]
    for k, t0 in enumerate((8.0, 22.5, 37.0)):
        wrong = make_speech_take(audio_rec, start_s=t0, duration_s=3.0, offset_ms=0.0, seed=k).audio
        a = _align(motion_rec, start_s=t0, duration_s=3.0, offset_ms=0.0, seed=k, audio=wrong)
        assert SYNC_UNCERTAIN in a.flags, (t0, a.offset_ms, a.confidence)


def test_the_take_s_audio_played_backwards_is_not_a_confident_match(recordings):
    rec = recordings["1114_3_16"]
    take = make_speech_take(rec, start_s=12.0, duration_s=3.0, offset_ms=0.0, seed=2)
    a = _align(rec, start_s=12.0, duration_s=3.0, offset_ms=0.0, seed=2, audio=take.audio[::-1].copy())
    assert SYNC_UNCERTAIN in a.flags


def test_the_features_exist_on_the_marker_set_and_in_speech(recordings):
    rec = recordings["1114_3_15"]
    take = make_speech_take(rec, start_s=3.0, duration_s=4.0, offset_ms=0.0, seed=1, nuisance_mm=0.0, gaps=False)
    clean = clean_take(take.raw_take(), CleanParams(head_labels=tuple(markerset.HEAD)))
    motion = articulator_features(clean.face, clean.labels, clean.rate, n_out=400)
    assert set(motion) == {"lips_mid", "lips_side", "width", "jaw"}
    speech = speech_features(take.audio, take.audio_rate, n_out=400)
    assert set(speech) == {"low", "mid", "high", "energy", "flux"}
    # at 8 kHz the frication band is gone, the rest is there
    from scipy.signal import resample_poly
    assert set(speech_features(resample_poly(take.audio, 1, 2), 8000, n_out=400)) == {"low", "mid", "energy", "flux"}
    # the jaw opens as the voice gets loud: the two follow each other within 100 ms
    lags = np.arange(-10, 11)
    r = [np.corrcoef(np.roll(motion["jaw"], k), speech["low"])[0, 1] for k in lags]
    assert max(r) > 0.3 and abs(lags[int(np.argmax(r))]) <= 10


def test_a_take_synchronised_by_hand_measures_the_articulation_lag(recordings):
    # the recordings' motion trails their sound by 15-25 ms (their README); given the true offset,
    # the correlation's own answer differs from it by that lag
    rec = recordings["1114_3_16"]
    take = make_speech_take(rec, start_s=4.0, duration_s=12.0, offset_ms=140.0, seed=4)
    raw = take.raw_take()
    clean = clean_take(raw, CleanParams(head_labels=tuple(markerset.HEAD)))
    a = align_take(clean, raw, AlignParams(), script=TakeScript(offset_ms=140.0), source="x.wav").alignment
    assert a.method == "manual" and a.offset_ms == 140.0
    assert 5.0 <= a.details["measured_av_lag_ms"] <= 45.0
