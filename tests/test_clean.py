"""Cleaning (pipeline.mocap.cleaning and the clean stage): fill methods on known answers, repairs,
filtering, head stabilisation, typed parameters and artifacts, the status codes, C3D I/O and the
``clean`` command."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from pipeline.artifacts import ArtifactError, CleanTake, RawTake
from pipeline.engine.item import ItemContext
from pipeline.errors import ManifestError
from pipeline.formats.artifacts import load_json, load_npz, save_npz
from pipeline.mocap import cleaning as cl
from pipeline.mocap import filtering as _filtering
from pipeline.mocap import gapfill as _gapfill
from pipeline.mocap.markerset import HEAD, LABELS
from pipeline.mocap.status import Status
from stages import clean as clean_stage

RATE = 100.0
ROOT = Path(__file__).resolve().parents[1]


def _raw(markers: np.ndarray, valid: np.ndarray, labels=LABELS, rate: float = RATE) -> RawTake:
    """A RawTake of ``markers`` (NaN where not ``valid``), without audio or analogs."""
    markers = np.where(np.asarray(valid, bool)[..., None], markers, np.nan)
    return RawTake(markers=markers, valid=np.asarray(valid, bool), analogs=np.zeros((0, 0)),
                   audio=np.zeros(0, np.float32), labels=tuple(labels), rate=rate, frames=markers.shape[0])


def _clean(markers, valid, labels=LABELS, rate=RATE, *, params=None, head_labels=(), neutral_frame=None):
    return cl.clean_take(_raw(markers, valid, labels, rate), cl.CleanParams.from_mapping(params),
                         head_labels=head_labels, neutral_frame=neutral_frame)


def _rigid_motion(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Smooth known rotations (n, 3, 3) up to ~10 degrees and translations (n, 3) mm."""
    t = np.arange(n) / RATE
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, 6)
    rotvec = np.deg2rad(8) * np.stack([np.sin(2 * np.pi * 0.3 * t + phase[k]) for k in range(3)], 1)
    trans = 20 * np.stack([np.sin(2 * np.pi * 0.2 * t + phase[3 + k]) for k in range(3)], 1)
    return Rotation.from_rotvec(rotvec).as_matrix(), trans


def _face(n: int = 1200, seed: int = 0, noise: float = 0.0, head_motion: bool = True):
    """A 37-marker talking face: 4 rigid head markers, 33 face markers driven by 3 smooth
    latent factors (jaw rotation and two expression modes). Returns (truth, measured, head_frame)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    base = rng.normal(size=(37, 3)) * np.array([40.0, 50.0, 25.0])
    base[:4] = np.array([[-60, 110, -20], [60, 110, -20], [-55, 120, -110], [55, 120, -110.0]])
    freqs = np.array([[1.3, 2.9, 4.1], [0.7, 1.9, 3.3], [1.1, 2.3, 3.7]])
    lat = np.stack([sum(np.sin(2 * np.pi * f * t + k) for k, f in enumerate(row)) / 3 for row in freqs], 1)
    modes = rng.normal(size=(2, 37, 3)) * 2.0
    modes[:, :4] = 0
    ang = np.deg2rad(6) * (1 + lat[:, 0])
    face = np.repeat(base[None], n, axis=0)
    low = np.arange(20, 37)
    rel = base[low] - np.array([0, 0, -60.0])
    c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
    face[:, low, 1] = rel[:, 1] * c - rel[:, 2] * s
    face[:, low, 2] = rel[:, 1] * s + rel[:, 2] * c - 60
    face += lat[:, 1, None, None] * modes[0] + lat[:, 2, None, None] * modes[1]
    if head_motion:
        rot, trans = _rigid_motion(n, seed)
    else:
        rot, trans = np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3))
    truth = np.einsum("fij,fmj->fmi", rot, face) + trans[:, None]
    meas = truth + rng.normal(size=truth.shape) * noise
    return truth, meas, face


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))


# --- fill methods -------------------------------------------------------------------------------


def test_spline_fill_recovers_a_smooth_curve():
    t = np.arange(300) / RATE
    x = np.stack([np.sin(2 * np.pi * 1.0 * t), np.cos(2 * np.pi * 0.5 * t), t**2], 1)[:, None] * 10
    holed = x.copy()
    holed[100:115] = np.nan
    out, filled = _gapfill.spline_fill(holed, 20)
    assert filled[100:115, 0].all() and filled.sum() == 15
    assert np.abs(out[100:115] - x[100:115]).max() < 0.03  # cubic error bound h^4 f''''/384
    np.testing.assert_array_equal(out[~filled], x[~filled])
    out5, _ = _gapfill.spline_fill(holed, 20, degree=5)
    assert np.abs(out5[100:115] - x[100:115]).max() < 0.03


def test_spline_fill_leaves_long_and_edge_gaps():
    x = np.repeat(np.arange(100.0)[:, None, None], 3, axis=2)
    x[:5] = np.nan
    x[40:80] = np.nan
    out, filled = _gapfill.spline_fill(x, 10)
    assert not filled.any() and np.isnan(out[:5]).all() and np.isnan(out[40:80]).all()


def test_pca_fill_beats_the_spline_on_a_long_gap():
    truth, meas, _ = _face(noise=0.05, head_motion=False)
    holed = meas.copy()
    target, gap = 25, slice(500, 570)  # 0.7 s through several mouth openings
    holed[gap, target] = np.nan
    pca, filled, resid, left = _gapfill.pca_fill(holed, range(4, 37), range(4, 37), min_len=5,
                                                 max_len=100)
    assert not left and filled[gap, target].all() and filled.sum() == 70
    spline, _ = _gapfill.spline_fill(holed, 100)
    err_pca = _rms(pca[gap, target], truth[gap, target])
    err_spline = _rms(spline[gap, target], truth[gap, target])
    assert err_pca < 0.3, err_pca
    assert err_pca < 0.2 * err_spline, (err_pca, err_spline)
    assert np.isfinite(resid[gap, target]).all()


def test_pca_fill_needs_donors():
    _, meas, _ = _face(n=400, head_motion=False)
    holed = meas.copy()
    holed[100:150, 10] = np.nan
    holed[90:160, 5:9] = np.nan
    out, filled, _, left = _gapfill.pca_fill(holed, [10], [5, 6, 7, 8, 9, 10], min_len=5,
                                             max_len=100, min_donors=2)
    assert not filled.any() and len(left) == 1 and "donors" in left[0].reason
    assert np.isnan(out[100:150, 10]).all()


def test_rigid_fill_is_exact_under_known_rigid_motion():
    n = 300
    rot, trans = _rigid_motion(n, seed=3)
    shape = np.array([[-60, 110, -20], [60, 110, -20], [-55, 120, -110], [55, 125, -105.0]])
    truth = np.einsum("fij,kj->fki", rot, shape) + trans[:, None]
    holed = truth.copy()
    holed[50:250, 2] = np.nan
    ref = _gapfill.rigid_reference(holed)
    out, filled, rms = _gapfill.rigid_fill(holed, range(4), ref)
    assert filled[50:250, 2].all() and filled.sum() == 200
    assert np.abs(out - truth).max() < 1e-8
    assert np.nanmax(rms) < 1e-8


def test_kabsch_matches_scipy_align_vectors():
    rng = np.random.default_rng(1)
    ref = rng.normal(size=(5, 3)) * 50
    rot = Rotation.random(4, random_state=2)
    pts = np.einsum("fij,kj->fki", rot.as_matrix(), ref) + rng.normal(size=(4, 1, 3)) * 10
    pts += rng.normal(size=pts.shape) * 0.5
    got, _, _ = _gapfill.kabsch(ref, pts, np.ones((4, 5)))
    for f in range(4):
        centred = pts[f] - pts[f].mean(0)
        oracle, _ = Rotation.align_vectors(centred, ref - ref.mean(0))
        np.testing.assert_allclose(got[f], oracle.as_matrix(), atol=1e-9)


# --- the stage on a take -----------------------------------------------------------------------


def test_long_gap_beyond_max_stays_missing():
    truth, meas, _ = _face(noise=0.05)
    valid = np.ones(meas.shape[:2], dtype=bool)
    valid[300:450, 20] = False  # 1.5 s > max_gap_s
    valid[600:640, 22] = False  # 0.4 s: PCA
    valid[700:710, 23] = False  # 0.1 s: spline
    res = _clean(meas, valid, head_labels=HEAD)
    assert (res.status[300:450, 20] == Status.MISSING).all()
    assert np.isnan(res.markers[300:450, 20]).all() and np.isnan(res.face[300:450, 20]).all()
    assert (res.confidence[300:450, 20] == 0).all()
    assert (res.status[600:640, 22] == Status.FILLED_PCA).all()
    assert (res.status[700:710, 23] == Status.FILLED_PCA).all()  # donors first, by default
    assert res.left_missing[0]["label"] == LABELS[20] and "max_gap" in res.left_missing[0]["reason"]
    rep = cl.cleaning_report(valid, res)
    assert rep["per_marker"][LABELS[20]]["gap_share_after"] == pytest.approx(150 / 1200)
    assert rep["per_marker"][LABELS[20]]["longest_gap_before_s"] == pytest.approx(1.5)
    assert rep["samples_by_status"]["filled_pca"] == 50
    assert _rms(res.markers[600:640, 22], truth[600:640, 22]) < 0.5


def test_short_gaps_use_the_spline_when_asked_or_when_donors_lack():
    truth, meas, _ = _face(n=600, noise=0.05)
    valid = np.ones(meas.shape[:2], dtype=bool)
    valid[300:310, 23] = False
    valid[400:440, 24] = False
    for params in ({"short_gap_method": "spline"}, {"min_donors": 40}):
        res = _clean(meas, valid, params=params, head_labels=HEAD)
        assert (res.status[300:310, 23] == Status.FILLED_SPLINE).all()
        assert _rms(res.markers[300:310, 23], truth[300:310, 23]) < 1.0
    # a 0.4 s gap without donors is not bridged by a spline: it stays missing, with the reason
    assert (res.status[400:440, 24] == Status.MISSING).all()
    assert "donors" in res.left_missing[0]["reason"]


def test_spikes_are_removed_and_refilled():
    truth, meas, _ = _face(noise=0.05)
    spiked = meas.copy()
    rng = np.random.default_rng(5)
    frames = rng.choice(np.arange(20, 1180), 30, replace=False)
    markers = rng.integers(4, 37, 30)
    spiked[frames, markers] += rng.choice([-1, 1], (30, 3)) * rng.uniform(4, 10, (30, 3))
    found = cl.find_spikes(spiked)
    assert found[frames, markers].all() and found.sum() == 30
    assert not cl.find_spikes(meas).any()
    res = _clean(spiked, np.ones(spiked.shape[:2], bool), head_labels=HEAD)
    assert res.n_spikes == 30
    assert (res.status[frames, markers] == Status.REPAIRED_SPIKE).all()
    assert np.linalg.norm(res.markers[frames, markers] - truth[frames, markers], axis=1).max() < 1.0


def test_swap_is_detected_and_undone():
    truth, meas, _ = _face(noise=0.05)
    swapped = meas.copy()
    i, j = 10, 11
    swapped[400:700, [i, j]] = swapped[400:700, [j, i]]
    fixed, mask, n = cl.fix_swaps(swapped)
    assert n == 2
    np.testing.assert_array_equal(fixed, meas)
    assert mask[400:700, [i, j]].all() and mask.sum() == 600
    res = _clean(swapped, np.ones(meas.shape[:2], bool), head_labels=HEAD)
    assert res.n_swaps == 2 and (res.status[400:700, [i, j]] == Status.REPAIRED_SWAP).all()
    assert _rms(res.markers[:, i], truth[:, i]) < 0.1
    assert not cl.fix_swaps(meas)[1].any()


# --- filtering ---------------------------------------------------------------------------------


def test_lowpass_does_not_spread_nan_and_keeps_a_slow_sine():
    t = np.arange(2000) / RATE
    sine = 5 * np.sin(2 * np.pi * 1.5 * t)
    rng = np.random.default_rng(0)
    x = np.stack([sine, sine, sine], 1)[:, None] + rng.normal(size=(2000, 1, 3)) * 0.3
    x = np.concatenate([x, x], axis=1)
    x[500:520, 0] = np.nan
    x[1995:, 0] = np.nan
    x[700:702, 1] = np.nan  # a 2-sample run between gaps: left as is
    x[703:705, 1] = np.nan
    y = _filtering.lowpass(x, RATE, 6.0)
    np.testing.assert_array_equal(np.isnan(y), np.isnan(x))
    ok = np.isfinite(y[:, 0, 0])
    inner = ok & (np.arange(2000) > 50) & (np.arange(2000) < 1950)
    assert np.sqrt(np.mean((y[inner, 0, 0] - sine[inner]) ** 2)) < 0.1
    assert np.std(y[inner, 0, 0] - sine[inner]) < 0.4 * np.std(x[inner, 0, 0] - sine[inner])
    y_full = _filtering.lowpass(x[:, 1:], RATE, 6.0)
    np.testing.assert_allclose(y_full[:600], y[:600, 1:], atol=1e-9)


def test_lowpass_keeps_a_ramp_to_the_ends_and_does_not_pin_end_noise():
    t = np.arange(400, dtype=float)
    ramp = np.stack([0.5 * t, -0.2 * t + 3, np.full_like(t, 7.0)], 1)[:, None]
    np.testing.assert_allclose(_filtering.lowpass(ramp, RATE, 5.0), ramp, atol=1e-3)
    rng = np.random.default_rng(7)
    noise = rng.normal(size=(400, 200, 3))
    ends = _filtering.lowpass(noise, RATE, 5.0)[[0, 1, 2, -3, -2, -1]]
    # scipy's own odd padding keeps the end sample's noise (RMS ~1); ours averages it down
    assert np.sqrt(np.mean(ends**2)) < 0.6


def test_still_blend_smooths_rest_and_keeps_motion():
    t = np.arange(1000) / RATE
    rng = np.random.default_rng(8)
    moving = np.where(t[:, None] < 5, 0.0, 10 * np.sin(2 * np.pi * 2.0 * (t[:, None] - 5)))
    x = np.repeat(moving[:, None], 3, axis=2) + rng.normal(size=(1000, 1, 3)) * 0.15
    plain = _filtering.lowpass(x, RATE, 12.0)
    smooth = _filtering.lowpass(x, RATE, 3.0)
    blended = _filtering.still_blend(plain, smooth, RATE)
    rest, motion = slice(50, 450), slice(600, 950)
    assert np.std(blended[rest]) < 0.6 * np.std(plain[rest])
    np.testing.assert_allclose(blended[motion], plain[motion], atol=1e-12)


def test_choose_cutoff_separates_signal_from_noise():
    t = np.arange(3000) / RATE
    rng = np.random.default_rng(2)
    signal = np.stack([np.sin(2 * np.pi * f * t) for f in (0.8, 1.7, 2.6)], 1) * 10
    x = (signal + rng.normal(size=signal.shape) * 0.2)[:, None]
    for method in sorted(_filtering.CUTOFF_METHODS):
        fc = _filtering.choose_cutoff(x, RATE, method=method)
        assert 3.0 <= fc <= 15.0, (method, fc)
    with pytest.raises(ValueError, match="method"):
        _filtering.choose_cutoff(x, RATE, method="guess")


def _line_odd_lowpass(x: np.ndarray, rate: float, fc: float, order: int = 4) -> np.ndarray:
    """The documented filter, built from scipy and numpy alone: odd extension about a
    least-squares line through the 3 (2 n_sections + 1) end samples, 4 rate / fc samples long
    (at most n - 1), then ``scipy.signal.sosfiltfilt`` without its own padding."""
    from scipy import signal as sps

    sos = sps.butter(order, fc, btype="low", fs=rate, output="sos")
    n, fit = len(x), min(len(x), 3 * (2 * len(sos) + 1))
    pad = min(max(fit, round(4 * rate / fc)), n - 1)
    t = np.arange(fit)
    a = np.polyval(np.polyfit(t, x[:fit], 1), 0)
    b = np.polyval(np.polyfit(t, x[n - fit:], 1), fit - 1)
    ext = np.concatenate([2 * a - x[pad:0:-1], x, 2 * b - x[n - 2 : n - 2 - pad : -1]])
    return sps.sosfiltfilt(sos, ext, padtype=None)[pad : pad + n]


def test_lowpass_is_the_documented_line_padded_butterworth_on_every_run():
    rng = np.random.default_rng(11)
    x = rng.normal(size=(300, 2, 3)).cumsum(axis=0) + rng.normal(size=(300, 2, 3))
    x[150:160, 1] = np.nan  # marker 1: runs [0, 150) and [160, 300) through the per-run loop
    y = _filtering.lowpass(x, RATE, 5.0)
    for m, runs in ((0, [(0, 300)]), (1, [(0, 150), (160, 300)])):
        for s, e in runs:
            for c in range(3):
                np.testing.assert_allclose(y[s:e, m, c], _line_odd_lowpass(x[s:e, m, c], RATE, 5.0),
                                           atol=1e-9)
    # a sine well inside the pass band keeps its amplitude, one well above it is gone: the
    # forward-backward gain is 1 / (1 + (f / fc)^(2 order)) (the square of Butterworth's |H|)
    t = np.arange(2000) / RATE
    for f, gain in ((1.0, 1 / (1 + (1 / 5) ** 8)), (5.0, 0.5)):
        s = np.sin(2 * np.pi * f * t)
        out = _filtering.lowpass(np.repeat(s[:, None, None], 3, axis=2), RATE, 5.0)[:, 0, 0]
        np.testing.assert_allclose(out[400:1600], gain * s[400:1600], atol=2e-3)


@pytest.mark.parametrize(("fc", "n"), [(40.0, 300), (5.0, 30), (0.5, 300)])
def test_lowpass_pads_by_the_longer_of_the_line_fit_and_the_memory_but_not_past_the_run(fc, n):
    """A cut-off whose memory (4 rate / fc = 10 samples) is shorter than the line fit (15): the
    padding is the fit's; a run (30) shorter than the memory (80): n - 1; a cut-off under 1 Hz."""
    rng = np.random.default_rng(13)
    x = rng.normal(size=(n, 1, 3)).cumsum(axis=0) + rng.normal(size=(n, 1, 3))
    y = _filtering.lowpass(x, RATE, fc)
    for c in range(3):
        np.testing.assert_allclose(y[:, 0, c], _line_odd_lowpass(x[:, 0, c], RATE, fc), atol=1e-9)


@pytest.mark.parametrize("fc", [0.0, -1.0, 0.5 * RATE, RATE])
def test_lowpass_refuses_a_cut_off_outside_zero_to_nyquist(fc):
    with pytest.raises(ValueError, match=rf"cutoff_hz must be in \(0, {0.5 * RATE}\) for rate {RATE}, got {fc}"):
        _filtering.lowpass(np.zeros((20, 1, 3)), RATE, fc)


def test_lowpass_short_runs_kept_and_each_run_filtered_as_if_alone():
    rng = np.random.default_rng(12)
    x = rng.normal(size=(60, 2, 3))
    x[:, 1] = np.nan
    x[10:14, 1] = rng.normal(size=(4, 3))  # 4 samples (= _MIN_RUN): filtered
    x[50:53, 1] = rng.normal(size=(3, 3))  # 3 samples late in the take: kept as they are
    y = _filtering.lowpass(x, RATE, 5.0)
    alone = _filtering.lowpass(x[10:14, 1:], RATE, 5.0)[:, 0]
    np.testing.assert_allclose(y[10:14, 1], alone, atol=1e-12)
    assert not np.allclose(alone, x[10:14, 1])
    np.testing.assert_array_equal(y[50:53, 1], x[50:53, 1])
    np.testing.assert_array_equal(_filtering.lowpass(x[:3, :1], RATE, 5.0), x[:3, :1])  # 3 frames
    # integer input is filtered as floats, not truncated back to integers
    ints = (x[:, :1] * 100).round().astype(int)
    np.testing.assert_array_equal(_filtering.lowpass(ints, RATE, 5.0),
                                  _filtering.lowpass(ints.astype(float), RATE, 5.0))
    for bad in (np.zeros((10, 3)), np.zeros((10, 2, 2))):
        with pytest.raises(ValueError, match=r"markers must have shape \(F, M, 3\)"):
            _filtering.lowpass(bad, RATE, 5.0)


def test_valid_runs_of_a_mask_of_any_dtype():
    """Runs of True (or non-zero) as (start, stop) pairs, the first and last frame included; an int
    or float mask means the same as the bool one."""
    mask = [True, True, False, True, False, False, True]
    want = [(0, 2), (3, 4), (6, 7)]
    for dtype in (bool, np.int64, np.int32, np.float64, np.uint8):
        assert _filtering.valid_runs(np.array(mask, dtype=dtype)) == want, dtype
    assert _filtering.valid_runs(mask) == want
    assert _filtering.valid_runs(np.zeros(5, bool)) == [] and _filtering.valid_runs(np.ones(3)) == [(0, 3)]


def test_longest_block_is_the_middle_of_the_longest_complete_stretch():
    x = np.arange(100 * 3 * 3, dtype=float).reshape(100, 3, 3)
    x[:30, 0] = np.nan  # marker 0 complete on [30, 100)
    x[60:, 1] = np.nan  # marker 1 complete on [0, 60)
    x[:5, 2] = np.nan  # marker 2 complete on [5, 100)
    x[98:, 2] = np.nan  # ... [5, 98): the longest run; only marker 2 is complete over all of it
    block = _filtering._longest_block(x, 1000)
    np.testing.assert_array_equal(block, x[5:98, 2])
    np.testing.assert_array_equal(_filtering._longest_block(x, 93), x[5:98, 2])
    np.testing.assert_array_equal(_filtering._longest_block(x, 10), x[5:98, 2][46 - 5 : 46 + 5])
    np.testing.assert_array_equal(_filtering._longest_block(x, 11), x[5:98, 2][46 - 5 : 46 + 6])
    y = x.copy()
    y[:, 2] = np.nan  # now [30, 100) of marker 0 (70) beats [0, 60) of marker 1 found later
    np.testing.assert_array_equal(_filtering._longest_block(y, 1000), y[30:100, 0])
    late = np.full_like(x, np.nan)
    vals = np.arange(300.0).reshape(100, 3)
    late[:60, 0], late[50:90, 1] = vals[:60], vals[50:90]  # a shorter run later: not taken
    np.testing.assert_array_equal(_filtering._longest_block(late, 1000), vals[:60])
    y[:, 1] = np.nan
    y[:, 0] = np.nan
    assert _filtering._longest_block(y, 1000).shape == (0, 0)
    z = np.zeros((5, 40, 3))  # more markers (columns) than frames
    assert _filtering._longest_block(z, 4).shape == (4, 120)


def _held_weight(raw: np.ndarray, hold: int) -> np.ndarray:
    """still_blend's documented weight from the raw speed ramp of each marker (F, M): its
    maximum over +-hold frames, then its mean over ``hold`` frames, the take's end frames
    repeated beyond it."""
    from numpy.lib.stride_tricks import sliding_window_view as windows

    held = windows(np.pad(raw, ((hold, hold), (0, 0)), mode="edge"), 2 * hold + 1, axis=0).max(-1)
    lo, hi = hold // 2, hold - 1 - hold // 2
    return windows(np.pad(held, ((lo, hi), (0, 0)), mode="edge"), hold, axis=0).mean(-1)


@pytest.mark.parametrize("hold_s", [0.1, 0.05, 0.01])
def test_still_blend_weight_is_the_held_speed_ramp(hold_s):
    n = 200
    smooth = np.zeros((n, 3, 3))
    smooth[103:, 0, 0] = 1.0  # marker 0 jumps at frame 103: 50 mm/s at frames 102 and 103
    smooth[:, 1, 1] = 4.5 / RATE * np.arange(n)  # marker 1 creeps at 4.5 mm/s: weight 1/2
    hold = max(round(hold_s * RATE), 1)
    smooth[hold + 2 :, 2, 2] = 1.0  # marker 2 jumps near the take's start (frames hold + 1, + 2)
    smooth[150:155, 2] = np.nan  # ... and has a gap: unknown speed counts as moving
    filtered = smooth + 1.0
    raw = np.zeros((n, 3))
    raw[[102, 103], 0] = 1.0
    raw[:, 1] = 0.5
    raw[[hold + 1, hold + 2, 149, 150, 151, 152, 153, 154, 155], 2] = 1.0
    want = _held_weight(raw, hold)
    got = _filtering.still_blend(filtered, smooth, RATE, hold_s=hold_s) - smooth
    ok = np.isfinite(smooth).all(axis=2)
    np.testing.assert_allclose(got[ok], np.repeat(want[ok][:, None], 3, axis=1), atol=1e-12)
    assert np.isnan(got[~ok]).all()


def test_still_blend_on_three_frames_uses_the_smooth_where_still():
    smooth = np.zeros((3, 1, 3))
    np.testing.assert_array_equal(_filtering.still_blend(smooth + 1, smooth, RATE), smooth)
    np.testing.assert_array_equal(_filtering.still_blend(smooth[:2] + 1, smooth[:2], RATE), smooth[:2] + 1)


def _cutoff_oracle(block: np.ndarray, rate: float, method: str, min_hz: float, max_hz: float,
                   step_hz: float, max_lag: int, order: int = 4) -> float:
    """choose_cutoff's documented rules from numpy: whitest residual (np.correlate) or Winter's
    lowest cut-off at the noise floor (np.polyfit over the upper third of the candidates)."""
    from scipy import signal as sps

    block = block - block.mean(axis=0)
    cands = np.arange(min_hz, max_hz + step_hz / 2, step_hz)
    score_list = []
    for fc in cands:
        res = block - _filtering._filt(block, sps.butter(order, fc, fs=rate, output="sos"))
        if method == "residual":
            score_list.append(np.sqrt(np.mean(res**2)))
            continue
        res = res - res.mean(axis=0)
        per = []
        for c in range(res.shape[1]):
            r = np.correlate(res[:, c], res[:, c], "full")[len(res) - 1 :]
            per.append(np.sum((r[1 : max_lag + 1] / r[0]) ** 2) if r[0] > 0 else 0.0)
        score_list.append(np.mean(per))
    scores = np.array(score_list)
    if method == "autocorr":
        return float(cands[np.argmin(scores)])
    top = cands >= cands[0] + 2 / 3 * (cands[-1] - cands[0]) - 1e-9
    top[-2:] = True
    floor = np.polyval(np.polyfit(cands[top], scores[top], 1), 0.0)
    return float(cands[np.flatnonzero(scores <= floor)[0]])


def _cutoff_take(n: int, seed: int, noise: float, freqs=(0.8, 1.7, 2.6)) -> np.ndarray:
    t = np.arange(n) / RATE
    rng = np.random.default_rng(seed)
    sig = np.stack([np.sin(2 * np.pi * f * t + rng.uniform(0, 6)) for f in freqs], 1) * 10
    return (sig[:, None] + rng.normal(size=(n, 3, 3)) * noise) + rng.uniform(-500, 500, (1, 3, 3))


@pytest.mark.parametrize("method", ["autocorr", "residual"])
@pytest.mark.parametrize(("max_hz", "step_hz", "max_lag", "noise"),
                         [(20.0, 1.0, 10, 0.3), (18.0, 1.0, 3, 1.5), (12.0, 0.5, 1, 0.05)])
def test_choose_cutoff_follows_its_documented_rule(method, max_hz, step_hz, max_lag, noise):
    x = _cutoff_take(600, 3, noise)
    fc = _filtering.choose_cutoff(x, RATE, method=method, min_hz=2.0, max_hz=max_hz,
                                  step_hz=step_hz, max_lag=max_lag)
    assert fc == _cutoff_oracle(x.reshape(600, -1), RATE, method, 2.0, max_hz, step_hz, max_lag)


def test_choose_cutoff_defaults_and_edge_cases():
    x = _cutoff_take(2500, 4, 0.3)
    x[2250] = 1e4  # just after the middle 2000 frames the default max_frames analyses
    explicit = dict(order=4, method="autocorr", min_hz=2.0, max_hz=20.0, step_hz=1.0, max_lag=10)
    want = _cutoff_oracle(x[250:2250].reshape(2000, -1), RATE, "autocorr", 2.0, 20.0, 1.0, 10)
    assert _filtering.choose_cutoff(x, RATE) == want
    assert _filtering.choose_cutoff(x, RATE, **explicit) == want
    # a coordinate that never moves has no say (its round-off residual once swung 4 Hz to 8 Hz)
    flat = x[:600].copy()
    flat[..., 2] = 123.456
    assert _filtering.choose_cutoff(flat, RATE) == _filtering.choose_cutoff(x[:600, :, :2], RATE)
    flat[:, 1:] = 5.0  # one moving marker, then none
    assert _filtering.choose_cutoff(flat, RATE) == _filtering.choose_cutoff(x[:600, :1, :2], RATE) != 20.0
    assert _filtering.choose_cutoff(np.full((600, 2, 3), 5.0), RATE) == 20.0
    # too short (fewer than 4 max_lag frames) or no room between min_hz and max_hz: max_hz,
    # clipped to 0.45 rate
    assert _filtering.choose_cutoff(x[:39], RATE) == 20.0
    assert _filtering.choose_cutoff(x[:40], RATE) != 20.0
    assert 2.0 <= _filtering.choose_cutoff(x[:400:4], 25.0) <= 0.45 * 25.0  # analysed at 25 Hz
    assert _filtering.choose_cutoff(x[:39], 30.0) == 0.45 * 30.0
    assert _filtering.choose_cutoff(x, RATE, min_hz=8.0, max_hz=8.0) == 8.0
    assert _filtering.choose_cutoff(x, RATE, min_hz=8.0, max_hz=6.0) == 6.0
    # one candidate (a step wider than the range) is that candidate; max_hz itself is one
    assert _filtering.choose_cutoff(x, RATE, step_hz=100.0) == 2.0
    sharp = _cutoff_take(600, 5, 0.05, freqs=(4.0,))
    assert _filtering.choose_cutoff(sharp, RATE, min_hz=2.0, max_hz=5.0) == 5.0
    # 2 or 3 candidates: the noise-floor line goes through the top two (was a RankWarning)
    for top in (3.0, 4.0):
        assert _filtering.choose_cutoff(x[:600], RATE, method="residual", max_hz=top) == _cutoff_oracle(
            x[:600].reshape(600, -1), RATE, "residual", 2.0, top, 1.0, 10)


# --- head stabilisation --------------------------------------------------------------------------


def test_head_stabilisation_recovers_a_known_rigid_motion():
    n = 600
    rot, trans = _rigid_motion(n, seed=4)
    rng = np.random.default_rng(4)
    shape = rng.normal(size=(37, 3)) * 50
    actor = np.einsum("fij,kj->fki", rot, shape) + trans[:, None]
    res = _clean(actor, np.ones((n, 37), bool),
                 params={"cutoff_hz": 10.0, "head_cutoff_hz": 10.0, "still_cutoff_hz": None},
                 head_labels=HEAD, neutral_frame=100)
    assert res.neutral_frame == 100
    # the face is constant in the head frame and equals the neutral frame's actor positions
    # (to 5 um: filtering each marker is linear, so a filtered rotation is not quite rigid;
    # 0.1 mm in the first and last 20 frames, where the end padding bends curved motion)
    inner = slice(20, n - 20)
    np.testing.assert_allclose(res.face[inner], np.broadcast_to(actor[100], res.face[inner].shape),
                               atol=5e-3)
    np.testing.assert_allclose(res.face, np.broadcast_to(actor[100], res.face.shape), atol=0.1)
    np.testing.assert_allclose(res.head_pose[100], np.eye(4), atol=1e-9)
    expect = np.einsum("fij,jk->fik", rot, rot[100].T)
    np.testing.assert_allclose(res.head_pose[inner, :3, :3], expect[inner], atol=1e-4)
    back = np.einsum("fij,fmj->fmi", res.head_pose[:, :3, :3], res.face) + res.head_pose[:, None, :3, 3]
    np.testing.assert_allclose(back, res.markers, atol=1e-9)
    assert np.nanmax(res.head_rms_mm[inner]) < 5e-3


def test_auto_neutral_frame_is_still_and_early():
    _, meas, _ = _face(n=600, noise=0.05)
    still = meas.copy()
    still[30:60] = still[30]  # a still stretch near the start
    res = _clean(still, np.ones(still.shape[:2], bool), head_labels=HEAD)
    assert 30 <= res.neutral_frame < 60


def test_without_head_labels_face_equals_markers():
    _, meas, _ = _face(n=300, noise=0.05)
    res = _clean(meas, np.ones(meas.shape[:2], bool))
    np.testing.assert_array_equal(res.face, res.markers)
    np.testing.assert_array_equal(res.head_pose, np.tile(np.eye(4), (300, 1, 1)))


def test_params_are_checked():
    with pytest.raises(ManifestError, match="unknown parameter"):
        cl.CleanParams.from_mapping({"max_gap": 1})
    with pytest.raises(ManifestError, match="expected one of autocorr, residual"):
        cl.CleanParams.from_mapping({"cutoff_method": "eyeball"})
    with pytest.raises(ManifestError, match="max_spline_gap_s <= max_gap_s"):
        cl.CleanParams.from_mapping({"max_spline_gap_s": 2.0})
    with pytest.raises(ManifestError, match="0 <= lo < hi"):
        cl.CleanParams.from_mapping({"still_speed_mm_s": [6.0, 3.0]})
    with pytest.raises(ValueError, match="valid must have shape"):
        cl.clean_take(dataclasses.replace(_raw(np.zeros((5, 2, 3)), np.ones((5, 2), bool), ["A", "B"]),
                                          valid=np.ones((5, 3), bool)), cl.CleanParams())
    with pytest.raises(ValueError, match="head_labels"):
        _clean(np.zeros((5, 2, 3)), np.ones((5, 2), bool), ["A", "B"], head_labels=["X", "Y", "Z"])


def test_a_typo_in_the_corpus_clean_parameters_names_the_file_and_key():
    with pytest.raises(ManifestError) as info:
        cl.CleanParams.from_mapping({"max_gap": 1.0}, file="corpus.yaml", key="stage_parameters.clean")
    assert info.value.file == "corpus.yaml" and info.value.key_path == "stage_parameters.clean.max_gap"
    assert "unknown parameter" in info.value.reason and "max_gap_s" in info.value.reason
    with pytest.raises(ManifestError) as info:
        cl.CleanParams.from_mapping({"spline_degree": 4}, file="corpus.yaml", key="stage_parameters.clean")
    assert info.value.key_path == "stage_parameters.clean.spline_degree" and "3, 5" in info.value.reason


def test_the_defaults_are_those_the_stage_manifest_had():
    # the parameters: block of manifests/stages/clean.yaml before the defaults moved to CleanParams
    before = {
        "max_spline_gap_s": 0.2, "max_gap_s": 1.0, "rigid_max_gap_s": None, "spline_degree": 3,
        "short_gap_method": "auto", "min_donors": 6, "pca_variance": 0.999, "pca_max_train": 3000,
        "pca_min_train": 50, "spike_k": 8.0, "spike_min_mm": 2.0, "spike_window": 7, "swap_min_mm": 4.0,
        "swap_ratio": 0.3, "swap_window": 5, "cutoff_hz": None, "cutoff_method": "autocorr",
        "cutoff_min_hz": 3.0, "cutoff_max_hz": 20.0, "filter_order": 4, "head_cutoff_hz": 3.0,
        "still_cutoff_hz": 3.0, "still_speed_mm_s": [3.0, 6.0], "neutral_frame": None,
        "neutral_search_s": 2.0, "head_labels": None,
    }
    assert cl.CleanParams().to_dict() == before
    assert clean_stage.Params is cl.CleanParams
    manifest = yaml.safe_load((ROOT / "manifests" / "stages" / "clean.yaml").read_text())
    assert "parameters" not in manifest


# --- I/O -----------------------------------------------------------------------------------------


def _read_back(path: Path):
    import c3d as c3dpkg
    import ezc3d

    ez = ezc3d.c3d(str(path))
    ez_points = ez["data"]["points"][:3].transpose(2, 1, 0)
    ez_labels = [s.strip() for s in ez["parameters"]["POINT"]["LABELS"]["value"]]
    ez_rate = float(ez["parameters"]["POINT"]["RATE"]["value"][0])
    with open(path, "rb") as fh, warnings.catch_warnings():
        # the c3d package warns that a marker-only file has no analog data: true and harmless
        warnings.filterwarnings("ignore", message="No analog data found", category=UserWarning)
        reader = c3dpkg.Reader(fh)
        frames = [points.copy() for _, points, _ in reader.read_frames()]
        pk_labels = [s.strip() for s in reader.point_labels]
        pk_rate = float(reader.point_rate)
    pk = np.stack(frames)
    pk_points = np.where(pk[:, :, 3:4] < 0, np.nan, pk[:, :, :3])
    return ez_points, ez_labels, ez_rate, pk_points, pk_labels, pk_rate


def _ctx(tmp_path: Path, raw: RawTake, *, params=None, take=None) -> ItemContext:
    raw_dir = tmp_path / "raw"
    raw.save(raw_dir)
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    return ItemContext(item="clean/T001", stage="clean", partition={"take": "T001"},
                       params=params if params is not None else cl.CleanParams(), inputs={"raw": raw_dir},
                       out_dir=out, markerset={"labels": list(LABELS), "head": list(HEAD)},
                       take=take if take is not None else {"id": "T001"})


def test_run_item_writes_the_interface_and_a_c3d_both_readers_agree_on(tmp_path):
    from pipeline.formats import c3d as c3d_io

    _, meas, _ = _face(n=400, noise=0.05)
    valid = np.ones(meas.shape[:2], bool)
    valid[100:110, 20] = False
    valid[150:350, 21] = False  # 2 s: stays missing
    ctx = _ctx(tmp_path, _raw(meas, valid), take={"id": "T001", "neutral_frame": 5})
    summary = clean_stage.run_item(ctx)
    out = ctx.out_dir
    assert summary["frames"] == 400
    arrays, meta = load_npz(out / "clean.npz")
    assert set(arrays) == {"markers", "face", "head_pose", "status", "confidence", "head_rms_mm"}
    assert arrays["status"].dtype == np.uint8 and arrays["confidence"].dtype == np.float32
    assert arrays["head_pose"].shape == (400, 4, 4) and arrays["head_rms_mm"].shape == (400,)
    assert meta["neutral_frame"] == 5 and meta["head_labels"] == list(HEAD)
    assert meta["labels"] == list(LABELS) and meta["rate"] == RATE and meta["cutoff_hz"] > 0
    take = CleanTake.load(out)
    assert take.neutral_frame == 5 and take.head_labels == tuple(HEAD) and len(take.left_missing) == 1
    rep = load_json(out / "report.json")
    assert rep["take"] == "T001" and rep["left_missing_count"] == 1
    assert rep == {**cl.cleaning_report(valid, take), "take": "T001"}
    ez, ez_labels, ez_rate, pk, pk_labels, pk_rate = _read_back(out / "clean.c3d")
    for points, labels, rate in ((ez, ez_labels, ez_rate), (pk, pk_labels, pk_rate)):
        assert labels == list(LABELS) and rate == RATE
        np.testing.assert_array_equal(np.isnan(points).any(axis=2), arrays["status"] == Status.MISSING)
        np.testing.assert_allclose(points, arrays["markers"], atol=1e-3, equal_nan=True)
    back = c3d_io.read_c3d(out / "clean.c3d")
    np.testing.assert_array_equal(back.status, arrays["status"])


def _every_status_take() -> tuple[np.ndarray, np.ndarray, dict[Status, tuple[slice, int]]]:
    """A take that gets every status code, and where each one is (frames, marker)."""
    _, meas, _ = _face(n=1200, noise=0.05)
    valid = np.ones(meas.shape[:2], bool)
    where = {
        Status.MISSING: (slice(300, 450), 20),        # 1.5 s > max_gap_s
        Status.FILLED_PCA: (slice(600, 640), 22),     # 0.4 s: too long for the spline
        Status.FILLED_SPLINE: (slice(700, 710), 23),  # 0.1 s, short_gap_method spline
        Status.FILLED_RIGID: (slice(800, 900), 1),    # a head marker, from the other three
        Status.REPAIRED_SPIKE: (slice(1000, 1001), 30),
        Status.REPAIRED_SWAP: (slice(400, 700), 10),  # 10 and 11 trade places
    }
    for status in (Status.MISSING, Status.FILLED_PCA, Status.FILLED_SPLINE, Status.FILLED_RIGID):
        frames, marker = where[status]
        valid[frames, marker] = False
    meas[1000, 30] += np.array([6.0, -7.0, 5.0])
    meas[400:700, [10, 11]] = meas[400:700, [11, 10]]
    return meas, valid, where


def test_every_status_survives_clean_npz_and_the_c3d_provenance(tmp_path):
    from pipeline.formats import c3d as c3d_io

    meas, valid, where = _every_status_take()
    ctx = _ctx(tmp_path, _raw(meas, valid), params=cl.CleanParams(short_gap_method="spline"))
    clean_stage.run_item(ctx)
    take = CleanTake.load(ctx.out_dir)
    for status, (frames, marker) in where.items():
        assert (take.status[frames, marker] == status).all(), status
    assert {Status(int(v)) for v in np.unique(take.status)} == set(Status)
    back = c3d_io.read_c3d(ctx.out_dir / "clean.c3d")
    assert back.status is not None and back.status.dtype == np.uint8
    np.testing.assert_array_equal(back.status, take.status)
    # the report counts every code under its name, and nothing else
    counts = load_json(ctx.out_dir / "report.json")["samples_by_status"]
    assert counts == {s.label: int((take.status == s).sum()) for s in Status}
    assert counts["missing"] == 150 and counts["filled_rigid"] == 100 and counts["repaired_swap"] == 600


def test_typed_artifacts_refuse_a_wrong_dtype(tmp_path):
    _, meas, _ = _face(n=50, noise=0.05)
    valid = np.ones(meas.shape[:2], bool)
    take = _clean(meas, valid, head_labels=HEAD)
    path = take.save(tmp_path / "good")
    assert CleanTake.load(path).status.dtype == np.uint8
    bad = tmp_path / "bad" / "clean.npz"
    arrays, meta = load_npz(path)
    save_npz(bad, meta, **{**arrays, "status": arrays["status"].astype(np.int64)})
    with pytest.raises(ArtifactError, match=r"clean\.npz.*status has dtype int64, expected uint8") as info:
        CleanTake.load(bad)
    assert info.value.file == str(bad)
    # a raw take whose validity is not boolean: the clean item fails naming raw.npz
    raw_dir = tmp_path / "raw"
    save_npz(raw_dir / "raw.npz", {"labels": list(LABELS), "rate": RATE},
             markers=meas, valid=valid.astype(np.float64), analogs=np.zeros((0, 0)),
             audio=np.zeros(0, np.float32))
    out = tmp_path / "out"
    out.mkdir()
    ctx = ItemContext(item="clean/T001", stage="clean", partition={"take": "T001"}, params=cl.CleanParams(),
                      inputs={"raw": raw_dir}, out_dir=out, markerset={"head": list(HEAD)},
                      take={"id": "T001", "c3d": "/data/T001.c3d"})
    from pipeline.errors import InputError

    with pytest.raises(InputError, match=r"raw\.npz.*valid has dtype float64, expected bool") as err:
        clean_stage.run_item(ctx)
    assert err.value.file == str(raw_dir / "raw.npz")     # the cached artifact that is broken, not the take


def test_run_item_errors_name_raw_npz_or_the_take_s_c3d(tmp_path):
    from pipeline.errors import InputError, StageError

    c3d = tmp_path / "T001.c3d"
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "raw.npz").write_bytes(b"not an npz")
    out = tmp_path / "out"
    out.mkdir()
    ctx = ItemContext(item="clean/T001", stage="clean", partition={"take": "T001"},
                      params=cl.CleanParams(), inputs={"raw": raw}, out_dir=out,
                      markerset={"labels": list(LABELS), "head": list(HEAD)},
                      take={"id": "T001", "c3d": str(c3d)})
    with pytest.raises(InputError, match=r"raw\.npz") as info:
        clean_stage.run_item(ctx)
    assert info.value.file == str(raw / "raw.npz") and info.value.take == "T001"   # the broken artifact
    # a take the cleaner cannot use (neutral frame past the end): a StageError on the take's C3D,
    # as ingest recorded it in raw.npz (clean does not read the corpus's take paths)
    _, meas, _ = _face(n=50, noise=0.05)
    dataclasses.replace(_raw(meas, np.ones(meas.shape[:2], bool)), c3d=str(c3d)).save(raw)
    with pytest.raises(StageError, match=r"raw\.npz: neutral_frame") as info:
        clean_stage.run_item(dataclasses.replace(ctx, take={**ctx.take, "neutral_frame": 99}))
    assert info.value.file == str(c3d)
    assert list(out.iterdir()) == []


def _shared_data() -> Path:
    return Path(__file__).resolve().parents[2] / "shared" / "data"


def test_clean_file_on_a_real_c3d(tmp_path):
    src = _shared_data() / "c3d" / "Vicon.c3d"
    if not src.exists():
        pytest.skip(f"real C3D not available at {src}")
    from pipeline.cli.clean import clean_file

    rep = clean_file(src, tmp_path / "clean.c3d")
    assert rep["gap_share_after"] <= rep["gap_share_before"]
    assert rep["head_labels"] == [] and rep["head_fit_rms_mm"]["mean"] is None
    ez, ez_labels, ez_rate, pk, pk_labels, pk_rate = _read_back(tmp_path / "clean.c3d")
    assert ez_rate == pk_rate == rep["rate"] and ez_labels == pk_labels
    np.testing.assert_allclose(ez, pk, atol=1e-3, equal_nan=True)


# --- the clean command ---------------------------------------------------------------------------


def _corpus(tmp_path: Path, stage_parameters: dict, *, head: list[str] | None = None) -> Path:
    """A small corpus manifest (its take files need not exist for the single-item commands)."""
    doc = {
        "corpus": "cli",
        "sentences": [{"id": "S0001", "text": "saya suka baju"}],
        "takes": [{"id": "T001", "c3d": "T001.c3d", "wav": "T001.wav", "sentences": ["S0001"]}],
        "markerset": {"labels": list(LABELS), "head": list(HEAD if head is None else head)},
        "characters": ["serpent"],
        "stage_parameters": stage_parameters,
    }
    path = tmp_path / "corpus.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _pipeline(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_clean_command_uses_the_corpus_parameters_and_head_labels(tmp_path):
    from pipeline.formats.c3d import write_c3d

    _, meas, _ = _face(n=300, noise=0.05)
    src = tmp_path / "take.c3d"
    write_c3d(src, meas, list(LABELS), RATE)
    corpus = _corpus(tmp_path, {"clean": {"cutoff_hz": 7.0, "max_gap_s": 0.5}}, head=list(HEAD[:3]))

    plain = _pipeline("clean", src, tmp_path / "a.c3d", "--json")
    assert plain.returncode == 0, plain.stderr
    rep = json.loads(plain.stdout)
    assert rep["head_labels"] == [] and rep["cutoff_hz"] != 7.0      # defaults: chosen from the data

    used = _pipeline("clean", src, tmp_path / "b.c3d", "--corpus", corpus, "--json")
    assert used.returncode == 0, used.stderr
    rep = json.loads(used.stdout)
    assert rep["cutoff_hz"] == 7.0 and rep["head_labels"] == list(HEAD[:3])
    assert (tmp_path / "b.c3d").is_file()

    given = _pipeline("clean", src, tmp_path / "c.c3d", "--corpus", corpus, "--head-labels", ",".join(HEAD),
                      "--json")
    assert given.returncode == 0, given.stderr
    assert json.loads(given.stdout)["head_labels"] == list(HEAD)    # --head-labels wins

    text = _pipeline("clean", src, tmp_path / "d.c3d", "--corpus", corpus)
    assert text.returncode == 0, text.stderr
    assert '"cutoff_hz": 7.0' in text.stdout


def test_clean_command_with_a_bad_corpus_fails_naming_file_and_key(tmp_path):
    from pipeline.formats.c3d import write_c3d

    _, meas, _ = _face(n=100, noise=0.05)
    src = tmp_path / "take.c3d"
    write_c3d(src, meas, list(LABELS), RATE)
    corpus = _corpus(tmp_path, {"clean": {"max_gap": 0.5}})
    proc = _pipeline("clean", src, tmp_path / "out.c3d", "--corpus", corpus, "--json")
    assert proc.returncode == 1
    error = json.loads(proc.stdout)
    assert "stage_parameters.clean.max_gap" in error["error"] and "unknown parameter" in error["error"]
    assert error["file"] == str(corpus) and not (tmp_path / "out.c3d").exists()
    missing = _pipeline("clean", src, tmp_path / "out.c3d", "--corpus", tmp_path / "nope.yaml", "--json")
    assert missing.returncode == 1 and "nope.yaml" in json.loads(missing.stdout)["error"]
    typo = _pipeline("clean", src, tmp_path / "out.c3d", "--params", '{"max_gap": 1}', "--json")
    assert typo.returncode == 1 and "--params at clean.max_gap" in json.loads(typo.stdout)["error"]
    garbled = _pipeline("clean", src, tmp_path / "out.c3d", "--params", "{max_gap", "--json")
    assert garbled.returncode == 1 and "error" in json.loads(garbled.stdout)
