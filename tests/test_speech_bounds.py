"""Speech bounds on real speech (pipeline.mocap.activity, segmentation): fricatives seen, breaths
and clicks not taken for speech.

The development set's WAVs (``../shared/data/speech``, Mandarin, 16 kHz) are gated, so their
truth is in them (:mod:`pipeline.synthetic.room`); room noise, breaths and clicks are added, and
the takes played backwards turn fricative onsets into fricative codas.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.formats.wav import read_wav
from pipeline.mocap import activity, segmentation
from pipeline.synthetic import room

SPEECH = Path(__file__).resolve().parents[2] / "shared" / "data" / "speech"
needs_data = pytest.mark.skipif(not SPEECH.is_dir(), reason=f"shared speech not found at {SPEECH}")
RATE = 16000


def _bounds(audio: np.ndarray, rate: float, **activity_kw) -> np.ndarray:
    """The align stage's detector and acoustic bounds (no motion), audio seconds."""
    act = activity.speech_activity(audio, rate, **activity_kw)
    regions = segmentation.detect_regions(act)
    bounds, _ = segmentation.refine_bounds(regions, act, audio, rate, face=None, labels=(), rate=100.0,
                                           offset_ms=0.0, drift_ppm=0.0)
    return bounds


def _gated(name: str, *, backwards: bool = False) -> np.ndarray:
    x = np.asarray(read_wav(SPEECH / f"{name}.wav").audio, dtype=float)
    return x[::-1].copy() if backwards else x


def _edge_errors_ms(take: room.RoomTake, bounds: np.ndarray, clean: np.ndarray, edge: int) -> np.ndarray:
    """Errors (ms) of the detected edge (0 start, 1 end) of each fricative-edged phone region."""
    share = room.edge_hf_share(clean, take.rate, take.phones)
    errors = []
    for k in np.flatnonzero(share[:, edge] > 0.3):
        t = take.phones[k, edge]
        hit = np.flatnonzero((bounds[:, 0] < take.phones[k, 1]) & (bounds[:, 1] > take.phones[k, 0]))
        errors.append((bounds[hit[0 if edge == 0 else -1], edge] - t) * 1000 if hit.size else np.inf)
    return np.asarray(errors)


@pytest.fixture(scope="module")
def forwards() -> tuple[room.RoomTake, np.ndarray]:
    clean = _gated("1114_3_15")
    return room.room_take(clean, RATE, rng=np.random.default_rng(7), noise_dbfs=-55.0), clean


@needs_data
def test_gate_regions_are_the_readme_s_stretches():
    # 16 longer stretches of continuous speech (README); the closed gate's blips are not speech
    assert room.gate_regions(_gated("1114_3_15"), RATE).shape == (16, 2)
    assert room.gate_regions(_gated("1114_3_16"), RATE).shape == (24, 2)


@needs_data
def test_fricative_onsets_bounded_within_30_ms(forwards):
    take, clean = forwards
    err = _edge_errors_ms(take, _bounds(take.audio, RATE), clean, 0)
    assert err.size >= 5
    assert np.all(np.abs(err) <= 30.0), err
    # without the 4-8 kHz band the same onsets start late: the band is what sees them
    late = _edge_errors_ms(take, _bounds(take.audio, RATE, bands_hz=activity.BANDS_HZ[:2]), clean, 0)
    assert np.median(late) > np.median(err) + 10.0, (late, err)


@needs_data
def test_fricative_codas_bounded_within_30_ms():
    clean = _gated("1114_3_15", backwards=True)   # its /s/, /sh/, /x/ onsets end the regions
    take = room.room_take(clean, RATE, rng=np.random.default_rng(8), noise_dbfs=-55.0)
    err = _edge_errors_ms(take, _bounds(take.audio, RATE), clean, 1)
    assert err.size >= 5
    assert np.all(np.abs(err) <= 30.0), err


@needs_data
def test_every_region_found_once_and_breaths_and_clicks_are_not_speech(forwards):
    take, _ = forwards
    bounds = _bounds(take.audio, RATE)
    assert take.breaths.shape[0] >= 3 and take.clicks.shape[0] >= 3
    for t0, t1 in np.concatenate([take.breaths, take.clicks]):
        assert not np.any((bounds[:, 0] < t1 + 0.005) & (bounds[:, 1] > t0 - 0.005)), (t0, t1)
    for t0, t1 in bounds:   # every detected region is speech
        assert np.any((take.phones[:, 0] < t1) & (take.phones[:, 1] > t0)), (t0, t1)


def _room(seconds: float, seed: int) -> tuple[np.ndarray, np.random.Generator]:
    rng = np.random.default_rng(seed)
    return room.room_noise(round(seconds * RATE), RATE, level_dbfs=-55.0, rng=rng), rng


def test_a_breath_alone_is_not_a_region():
    # a loud breath (band-passed noise, 400 ms) in a room: loud enough for the level detector,
    # but never voiced
    audio, rng = _room(3.0, 1)
    from scipy import signal

    n = round(0.4 * RATE)
    noise = signal.sosfilt(signal.butter(4, [300, 3000], "bandpass", fs=RATE, output="sos"),
                           rng.standard_normal(n))
    audio[RATE:RATE + n] += 0.05 * np.sin(np.pi * np.linspace(0, 1, n)) * noise / np.abs(noise).max()
    act = activity.speech_activity(audio, RATE)
    assert not act.voiced.any()
    assert segmentation.detect_regions(act).shape == (0, 2)
    # the level alone takes it for speech
    level_only = segmentation.detect_speech(10 ** (act.level_db / 20), act.fs)
    assert level_only.shape[0] == 1 and level_only[0, 0] == pytest.approx(1.0, abs=0.1)


def test_a_click_is_not_a_region():
    audio, rng = _room(2.0, 2)
    n = round(0.003 * RATE)
    audio[RATE:RATE + n] += 0.3 * rng.standard_normal(n) * np.exp(-np.arange(n) / (0.3 * n))
    act = activity.speech_activity(audio, RATE)
    assert act.level_db[990:1010].max() > 30.0     # loud
    assert segmentation.detect_regions(act).shape == (0, 2)


def test_a_voiced_tone_burst_is_speech_with_its_edges():
    # a 200 ms vowel-like harmonic sound at 120 Hz, 300 ms into a room: one region, its edges
    audio, _ = _room(1.0, 3)
    t = np.arange(round(0.2 * RATE)) / RATE
    vowel = sum(np.sin(2 * np.pi * 120 * k * t) / k for k in range(1, 20)) * 0.05
    i = round(0.3 * RATE)
    audio[i:i + t.size] += vowel
    bounds = _bounds(audio, RATE)
    assert bounds.shape == (1, 2)
    # an abrupt step: its edges a tenth of the way up the smoothed level, 11 ms outside
    assert bounds[0] == pytest.approx([0.3, 0.5], abs=0.015)
    assert bounds[0, 0] < 0.3 < 0.5 < bounds[0, 1]


@needs_data
def test_without_the_fricative_band_the_bounds_degrade_gracefully():
    # at 8 kHz there is no 4-8 kHz band: the activity keeps the bands it has and still finds
    # every region, their voiced edges where they were
    from pipeline.mocap.resample import resample_audio

    clean = _gated("1114_3_16")
    take = room.room_take(clean, RATE, rng=np.random.default_rng(9), noise_dbfs=-60.0)
    audio = resample_audio(take.audio, RATE, 8000)
    act = activity.speech_activity(audio, 8000)
    assert act.bands_hz == ((80.0, 900.0), (900.0, 3800.0))
    bounds = _bounds(audio, 8000)
    found = [np.any((bounds[:, 0] < t1) & (bounds[:, 1] > t0)) for t0, t1 in take.phones]
    assert all(found)


def test_speech_activity_checks_its_input():
    with pytest.raises(ValueError, match="audio"):
        activity.speech_activity(np.zeros((10, 2)), RATE)
    with pytest.raises(ValueError, match="fs"):
        activity.speech_activity(np.zeros(100), 500.0, fs=1000.0)
    with pytest.raises(ValueError, match="bands_hz"):
        activity.speech_activity(np.zeros(1000), 1000.0, bands_hz=((600.0, 900.0),))
