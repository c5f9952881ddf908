"""pipeline.mocap.sync against independent oracles: alignment's estimator, function by function.

Every check compares with something the module does not compute itself: Pearson r by
``np.corrcoef`` over the exact overlap lag by lag, a parabola's vertex by ``np.polyfit``, scipy's
Butterworth, ``sosfiltfilt`` and ``gaussian_filter1d`` for the envelope's documented steps, known
answers derived by hand (a sine's RMS, a burst's onset, a logistic's value, Bartlett's formula
with ``np.correlate``), and signals with a known shift and drift (sums of Gaussian bumps, so the
signal is known at any time, not only on the sample grid). Written to be run by mutation testing
(``make mutate``): small inputs, no slow test, the whole file in a few seconds.
"""

from __future__ import annotations

import inspect
import math
from fractions import Fraction

import numpy as np
import pytest
from scipy import ndimage, signal

from pipeline.mocap import sync
from pipeline.mocap.features import leading_component

# --------------------------------------------------------------------------------------------
# Oracles and signals


def bumps(duration_s: float, *, seed: int, width_s: float = 0.04):
    """A smooth signal known at any time: Gaussian bumps of random height every 80-250 ms."""
    rng = np.random.default_rng(seed)
    centres = np.cumsum(rng.uniform(0.08, 0.25, int(duration_s / 0.08) + 10)) - 0.5
    heights = rng.uniform(0.3, 1.0, centres.size)

    def f(t):
        t = np.asarray(t, dtype=float)
        assert t.ndim == 1 and np.all(np.diff(t) > 0)
        out = np.zeros(t.size)
        reach = np.searchsorted(t, np.stack([centres - 8 * width_s, centres + 8 * width_s]))
        for c, h, i0, i1 in zip(centres, heights, *reach, strict=True):   # exp(-32) ~ 1e-14 beyond
            out[i0:i1] += h * np.exp(-0.5 * ((t[i0:i1] - c) / width_s) ** 2)
        return out
    return f


def overlap(n_a: int, n_b: int, lag: int) -> tuple[int, int]:
    """The n with 0 <= n < n_b and 0 <= n + lag < n_a: [n0, n1)."""
    return max(0, -lag), min(n_b, n_a - lag)


def brute_pearson(a, b, lags, min_overlap: int) -> np.ndarray:
    """Pearson r of a[n + L] and b[n] over the overlap, by np.corrcoef, one lag at a time."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    out = np.full(len(lags), np.nan)
    for k, lag in enumerate(lags):
        n0, n1 = overlap(a.size, b.size, int(lag))
        if n1 - n0 < max(min_overlap, 2):
            continue
        x, y = a[n0 + lag:n1 + lag], b[n0:n1]
        if np.ptp(x) > 0 and np.ptp(y) > 0:
            out[k] = np.corrcoef(x, y)[0, 1]
    return out


def vertex(lags, r, i: int) -> tuple[float, float]:
    """The vertex of the parabola through the points i-1, i, i+1 (np.polyfit)."""
    x = np.asarray(lags[i - 1:i + 2], float)
    p = np.polyfit(x - x[1], r[i - 1:i + 2], 2)
    v = -p[1] / (2 * p[0])
    return float(x[1] + v), float(np.polyval(p, v))


def brute_peak(lags, r, exclude: int) -> tuple[float, float, float, bool]:
    """(lag, r, margin, at_limit) as documented: the best finite r, a parabola through it when
    both neighbours are finite, the margin over the best r more than ``exclude`` lags away."""
    finite = np.isfinite(r)
    if not finite.any():
        return 0.0, 0.0, 0.0, True
    i = int(np.nanargmax(r))
    at_limit = i in (0, len(r) - 1) or not (finite[i - 1] and finite[i + 1])
    lag, peak = (float(lags[i]), float(r[i])) if at_limit else vertex(lags, r, i)
    far = (np.abs(np.asarray(lags) - lags[i]) > exclude) & finite
    margin = peak - float(np.max(r[far])) if far.any() else peak
    return lag, peak, margin, at_limit


def zscore(x):
    return (x - x.mean()) / x.std()


def tau_oracle(a, b, max_lag: int) -> float:
    """Bartlett: 1 + 2 sum_k rho_a(k) rho_b(k), k = 1..min(max_lag, n_a - 1, n_b - 1), floored at 1."""
    def rho(x):
        x = np.asarray(x, float) - np.mean(x)
        c = np.correlate(x, x, "full")[x.size - 1:]
        return c / c[0]
    k = min(max_lag, len(a) - 1, len(b) - 1)
    if k < 1:
        return 1.0
    return max(1.0, 1.0 + 2.0 * float(np.sum(rho(a)[1:k + 1] * rho(b)[1:k + 1])))


def envelope_oracle(audio, rate, env_rate=1000.0, smooth_ms=3.0):
    """The envelope's documented steps, with scipy and one bin at a time."""
    x = np.asarray(audio, float)
    x = x - x.mean()
    hi = min(4000.0, 0.45 * rate)
    if hi > 120.0:
        x = signal.sosfiltfilt(signal.butter(4, [80.0, hi], "bandpass", fs=rate, output="sos"), x)
    n_out = math.floor(x.size * env_rate / rate)
    step = Fraction(rate) / Fraction(env_rate)

    def edge(n):   # the first sample whose cell [k - 1/2, k + 1/2) ends after (n - 1/2) step
        return min(max(math.floor((n - Fraction(1, 2)) * step - Fraction(1, 2)) + 1, 0), x.size)
    power = np.empty(n_out)
    for n in range(n_out):   # bin n: [n - 1/2, n + 1/2) analysis samples, cut at the ends
        power[n] = np.mean(x[edge(n):edge(n + 1)] ** 2)
    return np.sqrt(ndimage.gaussian_filter1d(power, smooth_ms * env_rate / 1000, mode="nearest"))


@pytest.fixture(scope="module")
def noise():
    """White noise: the best r over many lags sits near the overlap's limit, so any change of
    the overlap rule, the lags or the peak moves the answer."""
    rng = np.random.default_rng(7)
    return rng.normal(size=340), rng.normal(size=290)


def defaults(fn) -> dict:
    return {k: p.default for k, p in inspect.signature(fn).parameters.items()
            if p.default is not inspect.Parameter.empty}


# --------------------------------------------------------------------------------------------
# The contract: signatures, constants, dataclasses


def test_public_defaults_are_the_documented_ones():
    assert defaults(sync.speech_envelope) == {"env_rate": 1000.0, "smooth_ms": 3.0}
    assert defaults(sync.estimate_offset) == {"max_offset_ms": 1000.0, "center_ms": 0.0, "min_overlap_s": 2.0}
    assert defaults(sync.refine_offset) == {"search_ms": 20.0, "min_overlap_s": 2.0}
    assert defaults(sync.estimate_drift) == {
        "window_s": 15.0, "hop_s": 7.5, "search_ms": 40.0, "min_confidence": 0.3, "min_windows": 3,
        "fixed_offset": False, "prior_ppm": 0.0, "derivative": False}
    assert defaults(sync.feature_offset) == {"max_offset_ms": 1000.0, "center_ms": 0.0,
                                             "min_overlap_share": 0.6, "taper_s": 0.3}
    assert defaults(sync.sync_confidence) == {"at_limit": False}
    assert defaults(sync._peaks) == {"count": 3}
    # data first, options keyword-only
    for fn in (sync.estimate_offset, sync.refine_offset, sync.estimate_drift, sync.feature_offset,
               sync.speech_envelope, sync.sync_confidence):
        for p in inspect.signature(fn).parameters.values():
            assert (p.kind is inspect.Parameter.KEYWORD_ONLY) == (p.default is not inspect.Parameter.empty
                                                                   or p.name == "offset_ms"), (fn, p)


def test_confidence_model_is_the_calibrated_one():
    # refitted on purpose only (benchmarks/bench_align.py --calibrate): then this test changes too
    assert sync.CONFIDENCE_MODEL == {"bias": -1.421, "score": 0.959, "margin": 1.543, "agreement": 0.764,
                                     "support": 0.453}
    assert sync.SYNC_THRESHOLD == 0.94
    assert set(sync.__all__) == {"CONFIDENCE_MODEL", "SYNC_THRESHOLD", "FeatureSync", "OffsetEstimate",
                                 "estimate_drift", "estimate_offset", "feature_offset", "mouth_signal",
                                 "refine_offset", "speech_envelope", "sync_confidence"}


def test_result_dataclasses_defaults():
    est = sync.OffsetEstimate(offset_ms=1.0, confidence=0.5, margin=0.2)
    assert est.at_limit is False
    fs = sync.FeatureSync(offset_ms=0.0, score=1.0, margin=0.5, agreement=1.0, at_limit=False,
                          candidates=(), confidence=0.9, details={})
    assert fs.support == 0.0


# --------------------------------------------------------------------------------------------
# _pearson_lags


@pytest.mark.parametrize(("n_a", "n_b", "min_overlap"), [(53, 37, 0), (37, 53, 10), (40, 40, 25), (9, 3, 2)])
def test_pearson_lags_is_corrcoef_over_the_exact_overlap(n_a, n_b, min_overlap):
    rng = np.random.default_rng(n_a * 100 + n_b)
    a, b = rng.normal(size=n_a) * 3 + 5, rng.normal(size=n_b) - 2
    lags = np.arange(-n_b - 3, n_a + 4)          # negative lags, no overlap at both ends
    got = sync._pearson_lags(a, b, lags, min_overlap=min_overlap)
    want = brute_pearson(a, b, lags, min_overlap)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(want)], want[~np.isnan(want)], rtol=0, atol=1e-9)
    assert np.isfinite(got).sum() > 0


def test_pearson_lags_min_overlap_cut_is_inclusive():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=30), rng.normal(size=20)
    lags = np.arange(-25, 35)
    counts = np.array([np.subtract(*overlap(30, 20, int(L))[::-1]) for L in lags])
    for cut in (2, 7, 12, 20):
        r = sync._pearson_lags(a, b, lags, min_overlap=cut)
        np.testing.assert_array_equal(np.isfinite(r), counts >= cut)
    # two samples make an r (of +-1); one does not, whatever min_overlap says
    r = sync._pearson_lags(a, b, lags, min_overlap=0)
    np.testing.assert_array_equal(np.isfinite(r), counts >= 2)
    np.testing.assert_allclose(np.abs(r[counts == 2]), 1.0, atol=1e-9)


def test_pearson_lags_constant_and_empty_inputs():
    lags = np.arange(-3, 4)
    rng = np.random.default_rng(0)
    assert np.isnan(sync._pearson_lags(np.full(20, 0.5), rng.normal(size=20), lags, min_overlap=2)).all()
    assert np.isnan(sync._pearson_lags(rng.normal(size=20), np.zeros(20), lags, min_overlap=2)).all()
    for a, b in ((np.zeros(0), np.ones(5)), (np.ones(5), np.zeros(0))):
        r = sync._pearson_lags(a, b, lags, min_overlap=0)
        assert r.shape == (7,) and np.isnan(r).all()
    assert sync._pearson_lags(np.ones(5), np.ones(5), np.zeros(0, int), min_overlap=0).shape == (0,)
    # no lag overlaps enough: all NaN
    assert np.isnan(sync._pearson_lags(rng.normal(size=10), rng.normal(size=10), lags, min_overlap=11)).all()
    # a stretch of a constant gives no evidence: NaN or, from the cumulative sums' round-off, ~0
    a = rng.normal(size=60) * 3 + 1
    a[10:40] = 0.123456789
    b = rng.normal(size=12)
    lags = np.arange(10, 29)                      # every overlap inside the constant stretch
    r = sync._pearson_lags(a, b, lags, min_overlap=2)
    assert np.all(np.isnan(r) | (np.abs(r) < 1e-5))


def test_pearson_lags_integer_input_is_float64():
    rng = np.random.default_rng(4)
    a, b = rng.integers(-50, 50, 40), rng.integers(0, 9, 31).astype(np.float32)
    lags = np.arange(-20, 30)
    got = sync._pearson_lags(a, b, lags.astype(np.float64), min_overlap=5)
    assert got.dtype == np.float64
    want = brute_pearson(a.astype(float), b.astype(float), lags, 5)
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_pearson_lags_float32_input_is_read_as_float64():
    """A float32 ``a`` or ``b`` is read as float64 before the sums (float32 sums are ~1e-7 off)."""
    rng = np.random.default_rng(11)
    a, b = rng.normal(size=200) * 3 + 50, rng.normal(size=150) * 2 - 7
    lags = np.arange(-100, 150)
    for x, y in ((a.astype(np.float32), b), (a, b.astype(np.float32))):
        want = brute_pearson(x.astype(float), y.astype(float), lags, 20)
        np.testing.assert_allclose(sync._pearson_lags(x, y, lags, min_overlap=20), want, rtol=0, atol=1e-12)


def test_pearson_lags_signals_far_from_zero_keep_their_precision():
    """r ignores a signal's level and so must the sums: signals of 1e5 +- 1 (a coordinate far
    from the origin) give corrcoef's r to 1e-10, either one (uncentred sums lose ~1e-5)."""
    rng = np.random.default_rng(12)
    a, b = rng.normal(size=200), ndimage.gaussian_filter1d(rng.normal(size=150), 2.0)
    lags = np.arange(-100, 150)
    for x, y in ((a + 1e5, b), (a, b - 1e5), (a + 1e5, b + 1e5)):
        want = brute_pearson(x, y, lags, 20)
        np.testing.assert_allclose(sync._pearson_lags(x, y, lags, min_overlap=20), want, rtol=0, atol=1e-10)


def test_pearson_lags_constant_stretch_in_either_signal_is_quiet():
    """A constant stretch's variance from the cumulative sums can come out a few 1e-14 below 0:
    it counts as 0 (no r, no 'invalid value' from a square root), in ``a`` as in ``b``."""
    for seed in range(8):
        rng = np.random.default_rng(seed)
        x = rng.normal(size=60) * 3 + 1
        x[10:40] = rng.uniform(-2, 2)
        y = rng.normal(size=12)
        with np.errstate(invalid="raise", divide="raise"):
            ra = sync._pearson_lags(x, y, np.arange(10, 29), min_overlap=2)     # a[n + L] in the stretch
            rb = sync._pearson_lags(y, x, np.arange(-28, -9), min_overlap=2)    # b[n] in the stretch
        for r in (ra, rb):
            assert np.all(np.isnan(r) | (np.abs(r) < 1e-5))


# --------------------------------------------------------------------------------------------
# _peak and _peaks


@pytest.mark.parametrize("top", [3.3, 3.45, 2.6, 3.0])
def test_peak_is_the_vertex_of_the_parabola(top):
    lags = np.arange(-5, 12)
    r = 0.9 - 0.01 * (lags - top) ** 2
    lag, peak, margin, at_limit = sync._peak(lags, r, exclude=4)
    assert lag == pytest.approx(top, abs=1e-12)
    assert peak == pytest.approx(0.9, abs=1e-12)
    far = np.abs(lags - lags[np.argmax(r)]) > 4
    assert margin == pytest.approx(0.9 - r[far].max(), abs=1e-12)
    assert at_limit is False


def test_peak_margin_is_over_the_best_r_further_than_exclude():
    lags = np.arange(0, 30)
    r = np.full(30, 0.1)
    r[9:12] = [0.8, 0.9, 0.8]         # the peak at lag 10
    r[15] = 0.7                       # exactly 5 lags away: not far enough
    r[22] = 0.6                       # 12 lags away
    lag, peak, margin, at_limit = sync._peak(lags, r, exclude=5)
    assert (lag, peak, at_limit) == (10.0, 0.9, False)
    assert margin == pytest.approx(0.3, abs=1e-12)
    assert sync._peak(lags, r, exclude=4)[2] == pytest.approx(0.2, abs=1e-12)
    # nothing far enough: the margin is the peak itself
    assert sync._peak(lags, r, exclude=30)[2] == pytest.approx(0.9, abs=1e-12)


def test_peak_at_the_edge_or_beside_nan_is_at_limit_and_not_refined():
    lags = np.arange(10, 20)
    r = np.linspace(0.1, 0.9, 10)
    assert sync._peak(lags, r, exclude=2) == (19.0, 0.9, pytest.approx(0.9 - r[6]), True)
    assert sync._peak(lags, r[::-1], exclude=2)[::3] == (10.0, True)
    r = np.array([0.1, 0.2, 0.5, 0.7, np.nan, 0.2, 0.1, 0.0, 0.1, 0.2])
    lag, peak, _, at_limit = sync._peak(lags, r, exclude=2)
    assert (lag, peak, at_limit) == (13.0, 0.7, True)
    r = np.array([0.1, 0.2, np.nan, 0.7, 0.5, 0.2, 0.1, 0.0, 0.1, 0.2])
    assert sync._peak(lags, r, exclude=2)[3] is True
    assert sync._peak(lags, np.full(10, np.nan), exclude=2) == (0.0, 0.0, 0.0, True)


def test_peak_flat_top_of_round_off_stays_within_half_a_sample():
    """Two equal maxima beside a neighbour a few ulps lower: the parabola's denominator is
    round-off (0, or smaller than the numerator): the sample itself, or half a sample off."""
    lags = np.arange(7)
    eps = 2.0 ** -53
    r = np.array([0.0, 0.2, 1.0 - eps, 1.0, 1.0, 0.2, 0.0])      # y0 - 2 y1 + y2 rounds to 0
    assert sync._peak(lags, r, exclude=1) == (3.0, 1.0, pytest.approx(0.8), False)
    r[2] = 1.0 - 5 * eps                                          # to -4 eps: the vertex 0.625 away
    lag, peak, _, at_limit = sync._peak(lags, r, exclude=1)
    assert (lag, at_limit) == (3.5, False)
    assert peak == pytest.approx(1.0, abs=1e-15)


@pytest.fixture(scope="module")
def peaked_curve():
    """Four parabolic peaks with known vertices and heights, and a shoulder that is not a peak."""
    lags = np.arange(100) - 40
    i = np.arange(100.0)
    tops = [(10.3, 5.0), (30.7, 3.0), (50.2, 4.0), (70.45, 2.0)]
    z = np.max([h - 0.05 * (i - c) ** 2 for c, h in tops], axis=0)
    z[1:4] = 3.0                      # a flat step on the first peak's rising flank
    return lags, z, [(c - 40, h) for c, h in tops]


def test_peaks_known_local_maxima_best_first(peaked_curve):
    lags, z, tops = peaked_curve
    got = sync._peaks(lags, z, 100.0)
    want = [tops[0], tops[2], tops[1]]
    assert len(got) == 3
    for (gl, gv), (wl, wv) in zip(got, want, strict=True):
        assert gl == pytest.approx(wl, abs=1e-9) and gv == pytest.approx(wv, abs=1e-9)
    got = sync._peaks(lags, z, 100.0, count=10)
    assert len(got) == 4                          # the shoulder at 1..3 is not a local maximum
    assert got[3][0] == pytest.approx(tops[3][0], abs=1e-9)
    assert sync._peaks(lags, z, 100.0, count=1) == [pytest.approx(tops[0])]


def test_peaks_beside_nan_edges_and_all_nan(peaked_curve):
    lags, z, _ = peaked_curve
    z = z.copy()
    z[51] = np.nan                                # beside the top sample (50) of the vertex 50.2
    got = sync._peaks(lags, z, 100.0, count=4)
    assert got[1] == (50 - 40, pytest.approx(4.0 - 0.05 * 0.2 ** 2))   # not refined
    assert sync._peaks(lags, np.full(100, np.nan), 100.0) == []
    rising = np.linspace(0, 1, 20)
    assert sync._peaks(np.arange(20), rising, 100.0) == [(19.0, 1.0)]
    assert sync._peaks(np.arange(20), rising[::-1], 100.0) == [(0.0, 1.0)]


def test_peaks_at_the_second_and_the_second_to_last_sample_are_refined():
    lags = np.arange(8) - 3
    z = np.array([0.5, 1.0, 0.8, 0.3, 0.1, 0.4, 0.9, 0.7])
    got = sync._peaks(lags, z, 100.0)
    assert len(got) == 2
    for g, w in zip(got, [vertex(lags, z, 1), vertex(lags, z, 6)], strict=True):
        assert g == pytest.approx(w, abs=1e-12)


def test_peaks_flat_tops_are_not_refined_by_a_zero_denominator():
    # a three-sample plateau: find_peaks gives its middle, whose neighbours are as high (0 / 0)
    z = np.array([0.0, 0.3, 1.0, 0.6, 0.2, 0.5, 0.5, 0.5, 0.1, 0.0])
    got = sync._peaks(np.arange(10), z, 100.0)
    assert got[1] == (6.0, 0.5)
    # round-off flat tops (as in _peak's test): the sample itself, or half a sample off
    eps = 2.0 ** -53
    r = np.array([0.0, 0.2, 1.0 - eps, 1.0, 1.0, 0.2, 0.0])
    assert sync._peaks(np.arange(7), r, 100.0) == [(3.0, 1.0)]
    r[2] = 1.0 - 5 * eps
    assert sync._peaks(np.arange(7), r, 100.0) == [(3.5, pytest.approx(1.0, abs=1e-15))]


# --------------------------------------------------------------------------------------------
# The confidence, Bartlett's tau, the z curve, the taper


@pytest.mark.parametrize("evidence", [(0.0, 0.0, 0.0, 0.0), (2.5, 0.7, 0.6, 0.8), (-1.0, 0.1, 1.0, 0.0),
                                      (1.0, 1.0, 0.5, 0.5)])
def test_sync_confidence_is_the_logistic_of_the_model(evidence):
    score, margin, agreement, support = evidence
    x = -1.421 + 0.959 * score + 1.543 * margin + 0.764 * agreement + 0.453 * support
    assert sync.sync_confidence(*evidence) == pytest.approx(1 / (1 + math.exp(-x)), abs=1e-12)
    assert sync.sync_confidence(*evidence, at_limit=True) == 0.0


def test_sync_confidence_clamp_and_non_finite():
    assert sync.sync_confidence(100.0, 5.0, 1.0, 1.0) == pytest.approx(1 / (1 + math.exp(-9.2)), abs=1e-15)
    assert sync.sync_confidence(100.0, 5.0, 1.0, 1.0) < 1.0
    assert sync.sync_confidence(-100.0, 0.0, 0.0, 0.0) == pytest.approx(1 / (1 + math.exp(9.2)), abs=1e-15)
    # just inside the clamp: not clamped
    score = (9.0 + 1.421) / 0.959
    assert sync.sync_confidence(score, 0.0, 0.0, 0.0) == pytest.approx(1 / (1 + math.exp(-9.0)), abs=1e-12)
    for k in range(4):
        for bad in (math.nan, math.inf, -math.inf):
            ev = [1.0, 0.5, 0.5, 0.5]
            ev[k] = bad
            assert sync.sync_confidence(*ev) == 0.0


def test_tau_is_bartletts_formula():
    rng = np.random.default_rng(5)
    e = rng.normal(size=(2, 300))
    ar = np.zeros((2, 300))
    for n in range(1, 300):                       # AR(1), strongly autocorrelated
        ar[:, n] = 0.9 * ar[:, n - 1] + e[:, n]
    a, b = ar[0], ar[1, :211]
    for max_lag in (1, 5, 20, 100):
        assert sync._tau(a, b, max_lag) == pytest.approx(tau_oracle(a, b, max_lag), rel=1e-9)
    assert sync._tau(a, b, 20) > 5
    # the lag cut at the shorter series, either one
    assert sync._tau(a[:8], b[:12], 50) == pytest.approx(tau_oracle(a[:8], b[:12], 50), rel=1e-9)
    assert sync._tau(a[:12], b[:8], 50) == pytest.approx(tau_oracle(a[:12], b[:8], 50), rel=1e-9)
    # anti-persistent against persistent: the sum is negative, tau floors at 1
    alt = np.cos(np.pi * np.arange(100)) + 0.1 * rng.normal(size=100)
    assert tau_oracle(alt, a[:100], 10) == 1.0 and sync._tau(alt, a[:100], 10) == 1.0
    assert sync._tau(a[:1], b, 10) == 1.0
    assert sync._tau(a, b, 0) == 1.0


def test_z_curve_is_fisher_z_times_the_effective_size():
    rng = np.random.default_rng(6)
    x = ndimage.gaussian_filter1d(rng.normal(size=260), 3.0)
    a, b = x[:240], x[15:] + 0.3 * ndimage.gaussian_filter1d(rng.normal(size=245), 3.0)
    lags = np.arange(-60, 80)
    rate, min_overlap = 20.0, 30
    z = sync._z_curve(a, b, lags, rate, min_overlap)
    r = brute_pearson(a, b, lags, min_overlap)
    n = np.array([np.subtract(*overlap(a.size, b.size, int(L))[::-1]) for L in lags], float)
    tau = tau_oracle(a, b, 20)
    want = np.arctanh(np.clip(r, -0.999, 0.999)) * np.sqrt(np.maximum(n / tau - 3.0, 1.0))
    np.testing.assert_array_equal(np.isnan(z), np.isnan(want))
    np.testing.assert_allclose(z[~np.isnan(z)], want[~np.isnan(want)], atol=1e-8)
    assert np.argmax(np.where(np.isnan(z), -np.inf, z)) == np.flatnonzero(lags == 15)[0]
    # r = 1 is clipped to 0.999
    same = sync._z_curve(a, a, np.array([0]), rate, 2)
    assert same[0] == pytest.approx(np.arctanh(0.999) * np.sqrt(max(240 / tau_oracle(a, a, 20) - 3, 1)))


def test_tau_does_not_depend_on_the_signals_scale():
    """Bartlett's factor is of autocorrelations: the same for a signal of a small unit (sum of
    squares below 1) as for the same signal in a large one."""
    rng = np.random.default_rng(5)
    e = rng.normal(size=(2, 300))
    ar = np.zeros((2, 300))
    for n in range(1, 300):
        ar[:, n] = 0.9 * ar[:, n - 1] + e[:, n]
    a, b = ar[0], ar[1, :211]
    want = tau_oracle(a, b, 20)
    assert want > 5
    for scale in (1e-3, 1e3):
        assert sync._tau(scale * a, scale * b, 20) == pytest.approx(want, rel=1e-9)


def z_curve_oracle(a, b, lags, rate: float, min_overlap: int):
    """(r, overlap n, tau, z) of the z curve's formula, r by brute force and tau by Bartlett's."""
    r = brute_pearson(a, b, lags, min_overlap)
    n = np.array([np.subtract(*overlap(len(a), len(b), int(L))[::-1]) for L in lags], float)
    tau = tau_oracle(a, b, round(rate))
    return r, n, tau, np.arctanh(np.clip(r, -0.999, 0.999)) * np.sqrt(np.maximum(n / tau - 3.0, 1.0))


def test_z_curve_of_overlaps_of_a_few_samples():
    """White noise over every overlap from 1 to 30 samples: r = +-1 over 2 samples is clipped to
    +-0.999 both ways, and an overlap under 4 effective samples counts as 1 (not less, not more)."""
    rng = np.random.default_rng(9)
    a, b = rng.normal(size=40), rng.normal(size=30)
    lags = np.arange(-29, 40)
    z = sync._z_curve(a, b, lags, 3.0, 2)
    r, n, tau, want = z_curve_oracle(a, b, lags, 3.0, 2)
    np.testing.assert_array_equal(np.isnan(z), np.isnan(want))
    np.testing.assert_allclose(z[~np.isnan(z)], want[~np.isnan(want)], atol=1e-8)
    two = n == 2
    assert np.any(r[two] < -0.9999) and np.any(r[two] > 0.9999)
    np.testing.assert_allclose(np.abs(z[two]), np.arctanh(0.999), atol=1e-12)
    assert np.any((n / tau - 3.0 > 1.0) & (n / tau - 3.0 < 2.0))   # floored at 1, not at 2
    # an anticorrelated copy: r = -1 clipped to -0.999
    anti = sync._z_curve(a, -a, np.array([0]), 3.0, 2)
    assert anti[0] == pytest.approx(-np.arctanh(0.999) * np.sqrt(max(40 / tau_oracle(a, a, 3) - 3, 1)), rel=1e-12)


def test_taper_ramps():
    x = np.full(20, 2.0)
    w = sync._taper(x, 4) / 2.0
    ramp = [0.0, 0.5 - 0.5 * math.cos(math.pi / 4), 0.5, 0.5 + 0.5 * math.cos(math.pi / 4)]
    np.testing.assert_allclose(w[:4], ramp, atol=1e-15)
    np.testing.assert_allclose(w[-4:], ramp[::-1], atol=1e-15)
    np.testing.assert_array_equal(w[4:-4], 1.0)
    # at most a quarter of the signal at each end
    w = sync._taper(np.ones(20), 9)
    np.testing.assert_allclose(w[:5], 0.5 - 0.5 * np.cos(np.pi * np.arange(5) / 5), atol=1e-15)
    assert w[5] == 1.0 and w[-6] == 1.0 and w[-1] == 0.0
    np.testing.assert_array_equal(sync._taper(np.ones(6), 1), [0, 1, 1, 1, 1, 0])
    x = np.arange(3.0)
    np.testing.assert_array_equal(sync._taper(x, 5), x)
    np.testing.assert_array_equal(sync._taper(np.arange(8.0), 0), np.arange(8.0))


# --------------------------------------------------------------------------------------------
# speech_envelope


@pytest.fixture(scope="module")
def tone():
    rate = 16000
    t = np.arange(int(0.3 * rate)) / rate
    return rate, t


@pytest.mark.parametrize(("freq", "gain"), [(1000.0, 1.0), (300.0, 1.0), (30.0, 0.0), (6500.0, 0.0)])
def test_envelope_of_a_sine_is_its_rms_in_band_and_zero_out_of_band(tone, freq, gain):
    rate, t = tone
    amp = 0.3
    env = sync.speech_envelope(amp * np.sin(2 * np.pi * freq * t), rate)
    assert env.shape == (300,) and env.dtype == np.float64
    mid = env[60:240]
    assert np.all(np.abs(mid - gain * amp / math.sqrt(2)) < 0.01 * amp / math.sqrt(2))


@pytest.mark.parametrize(("rate", "env_rate"), [(16000, 1000.0), (3000, 1000.0), (5000, 1000.0), (2000, 2000.0)])
@pytest.mark.parametrize("t0", [0.1237, 0.2001])
def test_envelope_time_base_burst_crosses_half_power_at_its_onset(rate, env_rate, t0):
    """A 300 Hz burst from t0 (on the audio's sample grid) on: its power is half the plateau's at
    t0, at any ratio of the rates (odd steps and step 1 included), and the plateau is A^2 / 2."""
    t0 = round(t0 * rate) / rate
    t = np.arange(int(0.4 * rate)) / rate
    env = sync.speech_envelope(np.where(t >= t0, 0.4 * np.sin(2 * np.pi * 300 * t), 0.0), rate, env_rate=env_rate)
    p = env ** 2
    plateau = np.median(p[int(0.3 * env_rate):int(0.38 * env_rate)])
    assert plateau == pytest.approx(0.08, rel=2e-3)
    i = int(np.argmax(p > plateau / 2))
    crossing = (i - 1 + (plateau / 2 - p[i - 1]) / (p[i] - p[i - 1])) / env_rate
    assert crossing == pytest.approx(t0, abs=0.25e-3)   # the onset itself is sampled: +- 1/2 audio sample


def test_envelope_at_the_audio_rate_keeps_every_sample():
    """env_rate = rate: bin n is sample n alone (np.round's half-to-even emptied every other bin)."""
    rate = 2000
    rng = np.random.default_rng(21)
    x = rng.normal(size=1000)
    got = sync.speech_envelope(x, rate, env_rate=rate, smooth_ms=0.0)
    y = signal.sosfiltfilt(signal.butter(4, [80.0, 900.0], "bandpass", fs=rate, output="sos"), x - x.mean())
    np.testing.assert_allclose(got, np.abs(y), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(("rate", "env_rate", "smooth_ms", "size"),
                         [(16000, 1000.0, 3.0, 4000), (44100, 1000.0, 3.0, 4410), (44100, 100.0, 8.0, 8821),
                          (300, 100.0, 20.0, 600), (260, 100.0, 20.0, 600), (280, 280.0, 10.0, 600),
                          (16000, 1000.0, 0.5, 1600), (3000, 1000.0, 1.0, 900)])
def test_envelope_follows_its_documented_steps(rate, env_rate, smooth_ms, size):
    rng = np.random.default_rng(size)
    audio = rng.normal(size=size) * np.repeat(rng.uniform(0, 1, size // 40 + 1), 40)[:size] + 0.2
    got = sync.speech_envelope(audio, rate, env_rate=env_rate, smooth_ms=smooth_ms)
    assert got.shape == (math.floor(size * env_rate / rate),)
    np.testing.assert_allclose(got, envelope_oracle(audio, rate, env_rate, smooth_ms), rtol=1e-9, atol=1e-12)


def test_envelope_length_short_inputs_and_dtype():
    rng = np.random.default_rng(9)
    for size, rate, env_rate in ((16001, 16000, 1000.0), (1234, 44100, 100.0), (999, 48000, 1000.0)):
        assert sync.speech_envelope(rng.normal(size=size), rate, env_rate=env_rate).size == \
            math.floor(size * env_rate / rate)
    assert sync.speech_envelope(rng.normal(size=40), 16000).shape == (2,)
    np.testing.assert_array_equal(sync.speech_envelope(rng.normal(size=31), 1000, env_rate=1000), np.zeros(31))
    assert np.all(sync.speech_envelope(rng.normal(size=32), 1000, env_rate=1000) > 0)
    np.testing.assert_array_equal(sync.speech_envelope(rng.normal(size=100), 1000, env_rate=15), [0.0])
    assert sync.speech_envelope(np.zeros(0), 16000).shape == (0,)
    x = rng.normal(size=3000).astype(np.float32)
    got = sync.speech_envelope(x, 16000)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, sync.speech_envelope(x.astype(np.float64), 16000))
    ints = (rng.normal(size=3000) * 3000).astype(np.int16)
    np.testing.assert_allclose(sync.speech_envelope(ints, 16000), envelope_oracle(ints.astype(float), 16000),
                               rtol=1e-9)


def test_envelope_refusals():
    with pytest.raises(ValueError, match=r"audio: expected \(S,\), got \(10, 2\)"):
        sync.speech_envelope(np.zeros((10, 2)), 16000)
    for rate, env_rate in ((0, 1000.0), (-16000, 1000.0), (16000, 0.0), (16000, -5.0), (800, 1000.0)):
        with pytest.raises(ValueError, match=rf"expected 0 < env_rate <= rate, got {env_rate}, {rate}"):
            sync.speech_envelope(np.zeros(1000), rate, env_rate=env_rate)
    assert sync.speech_envelope(np.ones(1000), 1000, env_rate=1000.0).shape == (1000,)
    for bad in (-1.0, math.nan):
        with pytest.raises(ValueError, match=rf"smooth_ms: expected >= 0, got {bad}"):
            sync.speech_envelope(np.zeros(1000), 16000, smooth_ms=bad)


def test_envelope_of_two_and_three_bins_is_computed():
    """The shortest envelope computed has 2 bins (fewer, or under 32 samples: zeros)."""
    rng = np.random.default_rng(24)
    for size in (32, 40, 48):                     # 16 kHz -> 1 kHz: 2, 2, 3 bins
        x = rng.normal(size=size)
        got = sync.speech_envelope(x, 16000)
        assert got.shape == (size // 16,) and np.all(got > 0)
        np.testing.assert_allclose(got, envelope_oracle(x, 16000), rtol=1e-9, atol=1e-12)


def test_envelope_accepts_rates_of_1_hz_and_below():
    """0 < env_rate <= rate is the whole condition: an envelope of one value a second, and audio
    at 1 Hz or less (no band to filter: the centred samples' magnitude)."""
    rng = np.random.default_rng(25)
    x = rng.normal(size=4400)
    np.testing.assert_allclose(sync.speech_envelope(x, 2000, env_rate=1.0), envelope_oracle(x, 2000, 1.0),
                               rtol=1e-9, atol=1e-12)
    for rate, env_rate in ((1.0, 1.0), (0.5, 0.25)):
        got = sync.speech_envelope(x[:400], rate, env_rate=env_rate)
        np.testing.assert_allclose(got, envelope_oracle(x[:400], rate, env_rate), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sync.speech_envelope(x[:400], 1.0, env_rate=1.0, smooth_ms=0.0),
                               np.abs(x[:400] - x[:400].mean()), rtol=1e-9, atol=1e-11)   # bins: cumsum's round-off


# --------------------------------------------------------------------------------------------
# mouth_signal


@pytest.fixture(scope="module")
def mouth_parts():
    """Distances set by hand (mm) for 80 frames: jaw, lips and the three jaw references' own moves."""
    t = np.arange(80) / 40.0
    return {
        "jaw": 20 + 3 * np.sin(2 * np.pi * 1.3 * t) + np.cos(2 * np.pi * 3.1 * t),
        "lip": 8 + 2 * np.sin(2 * np.pi * 2.2 * t + 1.0),
        "side": 7 + 1.5 * np.cos(2 * np.pi * 0.7 * t),
        "bridge": 30 + 0.5 * np.sin(2 * np.pi * 4.0 * t),
        "tip": 25 + 0.7 * np.cos(2 * np.pi * 2.9 * t),
        "jaws": 10 + 0.9 * np.sin(2 * np.pi * 1.7 * t),
    }


def make_face(parts, names):
    """Markers on the y axis, so each distance is a difference of y: CHIN at -jaw, lips around 0.
    The two markers of a left/right pair move apart and together (``swing``), so only their
    midpoint gives the pair's distance: either marker alone does not."""
    f = parts["jaw"].size
    swing = 0.4 + 0.3 * np.sin(2 * np.pi * np.arange(f) / 23.0)
    pos = {
        "CHIN": -parts["jaw"], "LIP_UP_MID": parts["lip"] / 2, "LIP_LO_MID": -parts["lip"] / 2,
        "LIP_UP_L": parts["side"] / 2 + swing, "LIP_UP_R": parts["side"] / 2 - swing,
        "LIP_LO_L": -parts["side"] / 2 - swing ** 2, "LIP_LO_R": -parts["side"] / 2 + swing ** 2,
        "NOSE_BRIDGE": parts["bridge"], "NOSE_TIP": parts["tip"],
        "JAW_L": parts["jaws"] + 1.5 * swing, "JAW_R": parts["jaws"] - 1.5 * swing,
        "FOREHEAD": np.full(f, 50.0),
    }
    face = np.zeros((f, len(names), 3))
    for k, n in enumerate(names):
        face[:, k, 1] = pos[n]
    return face


def mix(jaw, lip):
    return zscore(0.85 * zscore(jaw) + 0.15 * zscore(lip))


ALL = ["FOREHEAD", "LIP_UP_MID", "LIP_LO_MID", "LIP_UP_L", "LIP_UP_R", "LIP_LO_L", "LIP_LO_R", "CHIN",
       "NOSE_BRIDGE", "NOSE_TIP", "JAW_L", "JAW_R"]


NO_MOUTH = r"^face: no usable mouth markers \(LIP_UP_MID/LIP_LO_MID, CHIN, \.\.\.\)$"   # the message in full


def test_mouth_signal_is_the_weighted_z_mix(mouth_parts):
    p = mouth_parts
    got = sync.mouth_signal(make_face(p, ALL), ALL)
    np.testing.assert_allclose(got, mix(p["jaw"] + p["bridge"], p["lip"]), atol=1e-9)
    assert got.mean() == pytest.approx(0.0, abs=1e-12) and got.std() == pytest.approx(1.0, abs=1e-12)
    # float32 coordinates are read as float64: exactly what their float64 copy gives
    face32 = make_face(p, ALL).astype(np.float32)
    got = sync.mouth_signal(face32, ALL)
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, sync.mouth_signal(face32.astype(float), ALL))
    # a tuple of labels, integer coordinates: the same in float64
    face = np.round(make_face(p, ALL) * 1000).astype(np.int64)
    got = sync.mouth_signal(face, tuple(ALL))
    assert got.dtype == np.float64
    np.testing.assert_allclose(got, sync.mouth_signal(face.astype(float), ALL), atol=0)


@pytest.mark.parametrize(("drop", "jaw_ref", "lip"), [
    ((), "bridge", "lip"),
    (("NOSE_BRIDGE",), "tip", "lip"),
    (("NOSE_BRIDGE", "NOSE_TIP"), "jaws", "lip"),
    (("LIP_LO_MID",), "bridge", "side"),
    (("LIP_UP_MID", "NOSE_BRIDGE"), "tip", "side"),
    (("LIP_UP_MID", "LIP_UP_R", "NOSE_BRIDGE", "NOSE_TIP", "JAW_R"), None, None),
    (("LIP_UP_MID", "LIP_LO_R", "NOSE_BRIDGE", "NOSE_TIP"), "jaws", None),
    (("NOSE_BRIDGE", "NOSE_TIP", "JAW_L"), None, "lip"),
    (("CHIN",), None, "lip"),
    (("LIP_UP_MID", "LIP_LO_L"), "bridge", None),
])
def test_mouth_signal_fallbacks_in_the_documented_order(mouth_parts, drop, jaw_ref, lip):
    p = mouth_parts
    names = [n for n in ALL if n not in drop]
    face = make_face(p, names)
    if jaw_ref is None and lip is None:
        with pytest.raises(ValueError, match=NO_MOUTH):
            sync.mouth_signal(face, names)
        return
    if jaw_ref is None:
        want = zscore(p[lip])
    elif lip is None:
        want = zscore(p["jaw"] + p[jaw_ref])
    else:
        want = mix(p["jaw"] + p[jaw_ref], p[lip])
    np.testing.assert_allclose(sync.mouth_signal(face, names), want, atol=1e-9)


def test_mouth_signal_gaps_and_features_that_do_not_count(mouth_parts):
    p = mouth_parts
    face = make_face(p, ALL)
    gap = face.copy()
    gap[20:31, ALL.index("CHIN")] = np.nan        # 11 of 80 frames: bridged linearly
    gap[50, ALL.index("LIP_LO_MID"), 2] = np.nan
    jaw = p["jaw"] + p["bridge"]
    i = np.arange(80)
    ok = (i < 20) | (i > 30)
    jaw_filled = np.interp(i, i[ok], jaw[ok])
    lip_filled = p["lip"].copy()
    lip_filled[50] = (p["lip"][49] + p["lip"][51]) / 2
    got = sync.mouth_signal(gap, ALL)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, mix(jaw_filled, lip_filled), atol=1e-9)
    # more than half the frames missing: that feature is left out (40 of 80 is still in)
    half = face.copy()
    half[:40, ALL.index("CHIN")] = np.nan
    assert not np.allclose(sync.mouth_signal(half, ALL), zscore(p["lip"]), atol=1e-6)
    half[:41, ALL.index("CHIN")] = np.nan
    np.testing.assert_allclose(sync.mouth_signal(half, ALL), zscore(p["lip"]), atol=1e-9)
    # a feature that does not move is left out
    still = face.copy()
    still[:, ALL.index("LIP_UP_MID"), 1] = 4.0
    still[:, ALL.index("LIP_LO_MID"), 1] = -4.0
    np.testing.assert_allclose(sync.mouth_signal(still, ALL), zscore(jaw), atol=1e-9)
    # a feature counts however little it moves, down to 1e-9 mm
    small = face.copy()
    small[:, ALL.index("LIP_UP_MID"), 1] = 4.0 + 1e-6 * p["lip"]
    small[:, ALL.index("LIP_LO_MID"), 1] = -4.0
    np.testing.assert_allclose(sync.mouth_signal(small, ALL), mix(jaw, p["lip"]), atol=1e-6)
    small[:, ALL.index("LIP_UP_MID"), 1] = 1e-11 * p["lip"]
    small[:, ALL.index("LIP_LO_MID"), 1] = 0.0
    np.testing.assert_allclose(sync.mouth_signal(small, ALL), zscore(jaw), atol=1e-9)
    # neither counts: refused
    still[:, ALL.index("CHIN")] = np.nan
    with pytest.raises(ValueError, match=NO_MOUTH):
        sync.mouth_signal(still, ALL)


def test_mouth_signal_shape_refusals(mouth_parts):
    face = make_face(mouth_parts, ALL)
    with pytest.raises(ValueError, match=r"face: expected \(F, 11, 3\), got \(80, 12, 3\)"):
        sync.mouth_signal(face, ALL[:-1])
    with pytest.raises(ValueError, match=r"face: expected \(F, 12, 3\), got \(80, 12, 2\)"):
        sync.mouth_signal(face[:, :, :2], ALL)
    with pytest.raises(ValueError, match=r"face: expected \(F, 12, 3\), got \(80, 36\)"):
        sync.mouth_signal(face.reshape(80, 36), ALL)


# --------------------------------------------------------------------------------------------
# estimate_offset, refine_offset


@pytest.fixture(scope="module")
def signal_f():
    return bumps(12.0, seed=0)


@pytest.mark.parametrize("rate", [100.0, 1000.0])
@pytest.mark.parametrize("offset_ms", [137.3, -212.6, 44.44, 0.0])
def test_estimate_offset_recovers_a_known_shift(signal_f, rate, offset_ms):
    n = int(6 * rate)
    ref = signal_f(np.arange(n) / rate)
    env = signal_f(np.arange(n) / rate + offset_ms / 1000)    # the sound at t is the mouth at t + offset
    est = sync.estimate_offset(ref, env, rate)
    assert est.offset_ms == pytest.approx(offset_ms, abs=0.05 * 1000 / rate)
    assert est.confidence == pytest.approx(1.0, abs=1e-3) and est.at_limit is False
    assert 0.5 < est.margin < 1.0
    ref_est = sync.refine_offset(ref, env, rate, offset_ms=10 * round(offset_ms / 10) + 7)
    assert ref_est.offset_ms == pytest.approx(offset_ms, abs=0.1 * 1000 / rate)
    assert ref_est.confidence > 0.99 and ref_est.at_limit is False
    # the search range moves with center_ms; outside it, the peak is on its edge
    est = sync.estimate_offset(ref, env, rate, center_ms=offset_ms + 150, max_offset_ms=200)
    assert est.offset_ms == pytest.approx(offset_ms, abs=0.05 * 1000 / rate) and not est.at_limit
    est = sync.estimate_offset(ref, env, rate, center_ms=offset_ms + 150, max_offset_ms=100)
    assert est.at_limit is True
    assert est.offset_ms == pytest.approx(offset_ms + 50, abs=10.0)


def test_estimate_offset_direct_path_is_the_brute_force_peak(noise):
    a, b = noise
    rate = 100.0
    echo = (a + np.roll(a, 15), b + np.roll(b, 15))        # side peaks 150 ms from the main one
    cases = [(a, b, 2500.0, 0.0, 2.0), (a, b, 1000.0, -300.0, 1.0), (a, b, 600.0, 400.0, 0.5),
             (*echo, 400.0, 0.0, 2.0)]
    for a, b, max_ms, center, mo_s in cases:
        est = sync.estimate_offset(a, b, rate, max_offset_ms=max_ms, center_ms=center, min_overlap_s=mo_s)
        lags = np.arange(math.floor((center - max_ms) / 10), math.ceil((center + max_ms) / 10) + 1)
        min_overlap = int(min(mo_s * rate, 0.5 * min(a.size, b.size)))
        lag, peak, margin, at_limit = brute_peak(lags, brute_pearson(a, b, lags, min_overlap), 10)
        assert est.offset_ms == pytest.approx(lag * 10.0, abs=1e-6)
        assert est.confidence == pytest.approx(max(peak, 0.0), abs=1e-9)
        assert est.margin == pytest.approx(max(margin, 0.0), abs=1e-9)
        assert est.at_limit is at_limit


def two_pass_oracle(a, b, rate, step, *, max_ms=1000.0, center=0.0, mo_s=2.0) -> sync.OffsetEstimate:
    """The documented two passes by brute force: Pearson r of the ``step``-sample means (the 10 ms
    grid) over the coarse lags that cover the range, then at full rate 2 coarse steps either side
    of the best coarse lag, within the range; the margin is the coarse curve's; at the limit when
    the coarse peak is, or the full-rate one is on the range's edge."""
    lo, hi = math.floor((center - max_ms) * rate / 1000), math.ceil((center + max_ms) * rate / 1000)
    min_overlap = int(min(mo_s * rate, 0.5 * min(a.size, b.size)))
    ac = a[:a.size // step * step].reshape(-1, step).mean(axis=1)
    bc = b[:b.size // step * step].reshape(-1, step).mean(axis=1)
    coarse = np.arange(math.floor(lo / step), math.ceil(hi / step) + 1)
    lag_c, _, margin, at_limit_c = brute_peak(coarse, brute_pearson(ac, bc, coarse, max(2, min_overlap // step)),
                                              int(0.1 * rate / step))
    near = round(lag_c * step)
    fine = np.arange(max(lo, near - 2 * step), min(hi, near + 2 * step) + 1)
    lag, peak, _, at_limit = brute_peak(fine, brute_pearson(a, b, fine, min_overlap), int(0.1 * rate))
    return sync.OffsetEstimate(offset_ms=lag / rate * 1000, confidence=max(peak, 0.0), margin=max(margin, 0.0),
                               at_limit=bool(at_limit_c or (at_limit and (fine[0] == lo or fine[-1] == hi))))


def assert_estimate(got: sync.OffsetEstimate, want: sync.OffsetEstimate) -> None:
    assert got.offset_ms == pytest.approx(want.offset_ms, abs=1e-6)
    assert got.confidence == pytest.approx(want.confidence, abs=1e-9)
    assert got.margin == pytest.approx(want.margin, abs=1e-9)
    assert got.at_limit is want.at_limit


def test_estimate_offset_coarse_path_is_the_brute_force_of_its_two_passes(noise):
    rng = np.random.default_rng(11)
    a = np.repeat(noise[0], 10)[:3000] + 0.5 * rng.normal(size=3000)
    b = np.repeat(noise[1], 10)[:2600] + 0.5 * rng.normal(size=2600)
    echo = (a + np.roll(a, 150), b + np.roll(b, 150))      # side peaks 150 ms from the main one
    cases = [(a, b, 2000.0, 0.0, 2.0), (a, b, 700.0, 250.0, 1.0), (a, b, 1234.0, -1111.0, 1.0),
             (a, b, 1500.0, 500.0, 1.0), (a, b, 900.0, -200.0, 1.5), (a, b, 333.0, 0.0, 2.0),
             (*echo, 400.0, 0.0, 2.0), (*echo, 1000.0, 100.0, 1.0),
             (a[:2469], b, 1500.0, 0.0, 2.0)]                 # a min_overlap (1234) that is not whole steps
    for a, b, max_ms, center, mo_s in cases:
        est = sync.estimate_offset(a, b, 1000.0, max_offset_ms=max_ms, center_ms=center, min_overlap_s=mo_s)
        assert_estimate(est, two_pass_oracle(a, b, 1000.0, 10, max_ms=max_ms, center=center, mo_s=mo_s))


def test_estimate_offset_coarse_grid_of_tiny_inputs_and_odd_rates(noise):
    """A few coarse samples (overlaps of 2 of them count), and rates whose 10 ms is not whole samples:
    151 Hz has a grid of 2 samples (1.51 rounded), 99 Hz none (the direct path)."""
    a, b = noise
    for n_a, n_b in ((50, 45), (47, 58), (64, 33)):
        est = sync.estimate_offset(a[:n_a], b[:n_b], 1000.0)
        assert_estimate(est, two_pass_oracle(a[:n_a], b[:n_b], 1000.0, 10))
    rng = np.random.default_rng(19)
    x = ndimage.gaussian_filter1d(rng.normal(size=1400), 2.0)
    for off in (37, -52):
        ref, env = x[200:1100], x[200 - off:1100 - off + 50]
        est = sync.estimate_offset(ref, env, 151.0, max_offset_ms=600.0)
        assert est.offset_ms == pytest.approx(-off / 151 * 1000, abs=1.0)
        assert_estimate(est, two_pass_oracle(ref, env, 151.0, 2, max_ms=600.0))
    est = sync.estimate_offset(x[200:1100], x[170:1100], 99.0, max_offset_ms=600.0)
    lags = np.arange(-60, 61)
    lag, peak, margin, at_limit = brute_peak(lags, brute_pearson(x[200:1100], x[170:1100], lags, 198), 9)
    assert_estimate(est, sync.OffsetEstimate(lag / 99 * 1000, max(peak, 0.0), max(margin, 0.0), at_limit))


@pytest.mark.parametrize(("offset_ms", "max_ms", "at_limit"), [
    (2343.0, 2341.0, True), (-2343.0, 2341.0, True),    # beyond the range, the coarse peak inside it
    (2338.0, 2341.0, False), (-2338.0, 2341.0, False),
    (1997.0, 2000.0, True), (-1997.0, 2000.0, True),    # the coarse peak on the grid's last lag
])
def test_estimate_offset_edges_of_the_two_passes(signal_f, offset_ms, max_ms, at_limit):
    rate = 1000.0
    ref = signal_f(np.arange(5000) / rate)
    env = signal_f(np.arange(5000) / rate + offset_ms / 1000)
    est = sync.estimate_offset(ref, env, rate, max_offset_ms=max_ms)
    assert est.at_limit is at_limit
    assert est.offset_ms == pytest.approx(math.copysign(min(abs(offset_ms), max_ms), offset_ms), abs=0.05)
    assert_estimate(est, two_pass_oracle(ref, env, rate, 10, max_ms=max_ms))


def test_estimate_offset_full_rate_pass_ends_two_steps_from_the_coarse_peak():
    """A slow component 120 ms behind and a 100 Hz one that the 10 ms grid does not see (its 10 ms
    blocks average out) 30 ms further: the full-rate pass, 20 ms either side of the coarse peak, ends
    on one of the 100 Hz one's peaks (every 10 ms); that is its range's end, not the search range's
    edge, so it is taken as it is and not at the limit."""
    rng = np.random.default_rng(23)
    n = 4400
    low = ndimage.gaussian_filter1d(rng.normal(size=n), 25)
    env = ndimage.gaussian_filter1d(rng.normal(size=n), 40)
    hf = np.sin(2 * np.pi * np.arange(n) / 10) * (1 + 0.5 * env / env.std())
    low, hf = low / low.std(), hf / hf.std()
    a = 0.3 * low[200:4200] + hf[200:4200]
    for beyond in (30, -30):
        b = 0.3 * low[320:3920] + hf[320 + beyond:3920 + beyond]
        sign = 1 if beyond > 0 else -1
        end = 120 + 20 * sign
        est = sync.estimate_offset(a, b, 1000.0, max_offset_ms=400.0)
        assert est.offset_ms == end and est.at_limit is False
        assert_estimate(est, two_pass_oracle(a, b, 1000.0, 10, max_ms=400.0))


@pytest.mark.parametrize("rate", [100.0, 1000.0])
def test_estimate_offset_default_search_range_and_overlap(signal_f, rate):
    """The defaults: +-1000 ms around 0, lags overlapping at least 2 s."""
    n = int(6 * rate)
    ref = signal_f(np.arange(n) / rate)
    for off in (1000.4, -1000.4, 1003.0):
        est = sync.estimate_offset(ref, signal_f(np.arange(n) / rate + off / 1000), rate)
        assert est.at_limit is True and est.offset_ms == pytest.approx(math.copysign(1000.0, off), abs=1e-9)
    est = sync.estimate_offset(ref, signal_f(np.arange(n) / rate + 0.993), rate)
    assert est.at_limit is False and est.offset_ms == pytest.approx(993.0, abs=0.05 * 1000 / rate)
    # 2.5 s overlap at 7.5 s: in with the default, out with 3 s
    ref = signal_f(np.arange(int(10 * rate)) / rate)
    env = signal_f(np.arange(int(6 * rate)) / rate + 7.5)
    est = sync.estimate_offset(ref, env, rate, max_offset_ms=8000.0)
    assert est.offset_ms == pytest.approx(7500.0, abs=0.05 * 1000 / rate) and est.at_limit is False
    assert sync.estimate_offset(ref, env, rate, max_offset_ms=8000.0, min_overlap_s=3.0).offset_ms < 7000.0


def test_estimate_offset_float32_and_integer_inputs_are_read_as_float64(signal_f):
    rate = 1000.0
    ref = signal_f(np.arange(4000) / rate)
    env = signal_f(np.arange(3500) / rate + 0.0834)
    for x, y in ((ref.astype(np.float32), env), (ref, env.astype(np.float32)),
                 (ref.astype(np.float32), env.astype(np.float32))):
        assert sync.estimate_offset(x, y, rate) == sync.estimate_offset(x.astype(float), y.astype(float), rate)
    ints = (np.round(ref * 1000).astype(np.int32), np.round(env * 1000).astype(np.int16))
    assert sync.estimate_offset(*ints, rate) == sync.estimate_offset(*(v.astype(float) for v in ints), rate)


@pytest.mark.parametrize("fine_ms", [15, -15])
def test_estimate_offset_fine_pass_reaches_two_coarse_steps(fine_ms):
    """A slow component 120 ms behind and a 100 Hz one (which the 10 ms grid averages away)
    ``fine_ms`` further: the coarse pass finds the slow one, the full-rate pass, 20 ms either
    side of it, the sharper one."""
    rng = np.random.default_rng(3)
    n, lag_low = 4400, 120
    t = np.arange(n) / 1000
    low = ndimage.gaussian_filter1d(rng.normal(size=n), 25)
    amp = 1 + 5 * ndimage.gaussian_filter1d(rng.normal(size=n), 40)
    hf = np.sin(2 * np.pi * 100 * t + np.cumsum(ndimage.gaussian_filter1d(rng.normal(size=n), 40)) * 0.5) * amp
    low, hf = low / low.std(), hf / hf.std()
    a = 0.3 * low[200:4200] + hf[200:4200]
    j, k = 200 + lag_low, 200 + lag_low + fine_ms
    b = 0.3 * low[j:j + 3600] + hf[k:k + 3600]
    est = sync.estimate_offset(a, b, 1000.0, max_offset_ms=400.0)
    assert est.offset_ms == pytest.approx(lag_low + fine_ms, abs=0.1) and not est.at_limit
    coarse = np.arange(-40, 41)
    rc = brute_pearson(a.reshape(-1, 10).mean(axis=1), b.reshape(-1, 10).mean(axis=1), coarse, 200)
    assert abs(coarse[np.nanargmax(rc)] * 10 - lag_low) <= 5          # the coarse pass sees the slow one


def test_estimate_offset_at_the_range_edge_and_refusals(signal_f):
    rate = 100.0
    ref = signal_f(np.arange(600) / rate)
    env = signal_f(np.arange(600) / rate + 0.215)
    est = sync.estimate_offset(ref, env, rate, max_offset_ms=200.0)
    assert est.at_limit is True and est.offset_ms == pytest.approx(200.0)
    est = sync.estimate_offset(ref, env, rate, max_offset_ms=230.0)
    assert est.at_limit is False and est.offset_ms == pytest.approx(215.0, abs=0.5)
    est = sync.estimate_offset(ref, env, rate, max_offset_ms=200.0, center_ms=-10.0)
    assert est.at_limit is True and est.offset_ms == pytest.approx(190.0)
    est = sync.estimate_offset(np.repeat(ref, 10), np.repeat(env, 10), 1000.0, max_offset_ms=200.0)
    assert est.at_limit is True
    # anti-correlated: no positive evidence
    est = sync.estimate_offset(ref, -ref, rate, max_offset_ms=50.0)
    assert est.confidence >= 0.0
    with pytest.raises(ValueError, match=r"reference, envelope: expected 1-D, got \(10, 2\), \(10,\)"):
        sync.estimate_offset(np.zeros((10, 2)), np.zeros(10), rate)
    with pytest.raises(ValueError, match=r"reference, envelope: expected 1-D, got \(10,\), \(\)"):
        sync.estimate_offset(np.zeros(10), np.zeros(()), rate)


def test_refine_offset_is_the_brute_force_peak_of_the_derivatives(noise):
    a, b = noise
    rate = 100.0
    for offset_ms, search_ms, mo_s in ((0.0, 20.0, 2.0), (-512.0, 55.0, 1.0), (333.0, 0.4, 2.0), (1800.0, 55.0, 2.0),
                                (-150.0, 400.0, 1.0)):   # the last one has lags over 100 ms from the peak
        est = sync.refine_offset(a, b, rate, offset_ms=offset_ms, search_ms=search_ms, min_overlap_s=mo_s)
        center = round(offset_ms / 10)
        search = max(1, math.ceil(search_ms / 10))
        lags = np.arange(center - search, center + search + 1)
        min_overlap = int(min(mo_s * rate, 0.5 * min(a.size, b.size)))
        lag, peak, margin, at_limit = brute_peak(lags, brute_pearson(np.gradient(a), np.gradient(b), lags,
                                                                     min_overlap), 10)
        if at_limit:
            assert est == sync.OffsetEstimate(offset_ms=offset_ms, confidence=0.0, margin=0.0, at_limit=True)
        else:
            assert est.offset_ms == pytest.approx(lag * 10.0, abs=1e-6)
            assert est.confidence == pytest.approx(max(peak, 0.0), abs=1e-9)
            assert est.margin == pytest.approx(max(margin, 0.0), abs=1e-9)
            assert est.at_limit is False


def test_refine_offset_search_range_and_refusals(signal_f):
    rate = 1000.0
    ref = signal_f(np.arange(4000) / rate)
    env = signal_f(np.arange(4000) / rate + 0.0617)
    est = sync.refine_offset(ref, env, rate, offset_ms=45.0)
    assert est.offset_ms == pytest.approx(61.7, abs=0.05) and not est.at_limit
    # 61.7 lies outside 45 +- 15 ms: the start is returned as it was
    est = sync.refine_offset(ref, env, rate, offset_ms=45.0, search_ms=15.0)
    assert est == sync.OffsetEstimate(offset_ms=45.0, confidence=0.0, margin=0.0, at_limit=True)
    est = sync.refine_offset(ref, env, rate, offset_ms=45.0, search_ms=18.0)
    assert est.offset_ms == pytest.approx(61.7, abs=0.1) and not est.at_limit
    # the range is whole lags: 17.5 ms reaches 18 of them; a start of 45.7 ms is lag 46
    assert not sync.refine_offset(ref, env, rate, offset_ms=45.0, search_ms=17.5).at_limit
    assert sync.refine_offset(ref, env, rate, offset_ms=45.0, search_ms=17.0).at_limit
    assert not sync.refine_offset(ref, env, rate, offset_ms=45.7, search_ms=17.0).at_limit
    assert sync.refine_offset(ref, env, rate, offset_ms=45.4, search_ms=17.0).at_limit
    with pytest.raises(ValueError, match=r"reference, envelope: expected 1-D, got \(10, 2\), \(10,\)"):
        sync.refine_offset(np.zeros((10, 2)), np.zeros(10), rate, offset_ms=0.0)
    with pytest.raises(ValueError, match=r"reference, envelope: expected 1-D, got \(10,\), \(10, 1\)"):
        sync.refine_offset(np.zeros(10), np.zeros((10, 1)), rate, offset_ms=0.0)


def test_refine_offset_default_range_is_20_ms_and_the_lags_are_rounded_from_the_start(signal_f):
    """The search covers ``round(offset_ms * rate / 1000) +- ceil(search_ms * rate / 1000)``
    lags (at least one); a true lag on the range's last lag is at the limit, one inside it is not."""
    rate = 1000.0
    ref = signal_f(np.arange(4000) / rate)
    env = signal_f(np.arange(4000) / rate + 0.062)            # the true lag: 62 samples
    # the default 20 ms: 42 + 20 reaches 62 on the edge, 43 + 20 has it inside
    assert sync.refine_offset(ref, env, rate, offset_ms=42.0) == sync.OffsetEstimate(
        offset_ms=42.0, confidence=0.0, margin=0.0, at_limit=True)
    est = sync.refine_offset(ref, env, rate, offset_ms=43.0)
    assert est.offset_ms == pytest.approx(62.0, abs=0.01) and est.at_limit is False
    assert est == sync.refine_offset(ref, env, rate, offset_ms=43.0, search_ms=20.0)
    # 17.01 ms is 18 lags (ceil), 17 ms is 17: 45 + 17 is the edge
    assert sync.refine_offset(ref, env, rate, offset_ms=45.0, search_ms=17.01).at_limit is False
    assert sync.refine_offset(ref, env, rate, offset_ms=45.0, search_ms=17.0).at_limit is True
    # a far start: 1000.6 ms is lag 1001, so 1001 + 17 reaches a true 1017 inside the range
    far = signal_f(np.arange(4000) / rate + 1.017)
    est = sync.refine_offset(ref, far, rate, offset_ms=1000.6, search_ms=17.0)
    assert est.offset_ms == pytest.approx(1017.0, abs=0.01) and est.at_limit is False
    assert sync.refine_offset(ref, far, rate, offset_ms=1000.4, search_ms=17.0).at_limit is True
    # at 30 Hz 20 ms is under one sample: the range is +-1 lag, so a true lag of one sample is its edge
    slow = signal_f(np.arange(300) / 30.0)
    one = signal_f(np.arange(300) / 30.0 + 1 / 30.0)
    assert sync.refine_offset(slow, one, 30.0, offset_ms=0.0).at_limit is True
    est = sync.refine_offset(slow, one, 30.0, offset_ms=1000 / 30.0)
    assert est.offset_ms == pytest.approx(1000 / 30.0, abs=0.5) and est.at_limit is False


def test_refine_offset_needs_two_seconds_of_overlap_by_default(signal_f):
    """10 s signals at 100 Hz, the envelope 8.5 s (1.5 s of overlap) or 7.5 s (2.5 s) ahead: the
    default minimum overlap of 2 s (below half the shorter signal) refuses the first, not the second."""
    rate = 100.0
    ref = signal_f(np.arange(1000) / rate)
    for shift_s, overlap_s in ((8.5, 1.5), (7.5, 2.5)):
        env = signal_f(np.arange(1000) / rate + shift_s)
        est = sync.refine_offset(ref, env, rate, offset_ms=shift_s * 1000)
        if overlap_s < 2.0:
            assert est == sync.OffsetEstimate(offset_ms=shift_s * 1000, confidence=0.0, margin=0.0,
                                              at_limit=True)
        else:
            assert est.offset_ms == pytest.approx(shift_s * 1000, abs=0.5) and est.at_limit is False
        found = sync.refine_offset(ref, env, rate, offset_ms=shift_s * 1000, min_overlap_s=1.0)
        assert found.offset_ms == pytest.approx(shift_s * 1000, abs=0.5) and found.at_limit is False


def test_refine_offset_float32_inputs_are_read_as_float64(signal_f):
    """The derivatives are taken in float64: float32 signals give exactly what their float64
    copies give."""
    rate = 1000.0
    ref = signal_f(np.arange(4000) / rate) + np.random.default_rng(5).normal(0, 0.01, 4000)
    env = signal_f(np.arange(3500) / rate + 0.0834) + np.random.default_rng(6).normal(0, 0.01, 3500)
    # (noise, so that neighbouring samples differ by more than a factor of 2: a float32 difference
    # of two close samples would be exact and hide the dtype)
    for x, y in ((ref.astype(np.float32), env), (ref, env.astype(np.float32))):
        got = sync.refine_offset(x, y, rate, offset_ms=80.0)
        assert got == sync.refine_offset(x.astype(float), y.astype(float), rate, offset_ms=80.0)
        assert got.at_limit is False


# --------------------------------------------------------------------------------------------
# estimate_drift


@pytest.fixture(scope="module")
def drift_signal():
    return bumps(31.0, seed=3)


def drifted(f, rate, *, drift_ppm, offset_ms, duration_s=30.0, audio_s=29.5):
    """C3D-time reference and audio-time envelope of one signal: t_c = t_a / (1 + d) + offset."""
    ref = f(np.arange(int(duration_s * rate)) / rate)
    env = f(np.arange(int(audio_s * rate)) / rate / (1 + drift_ppm * 1e-6) + offset_ms / 1000)
    return ref, env


def fit_oracle(info, offset_ms, *, fixed, hop_s, window_s):
    """The documented fit from the info lists: weighted least squares (np.polyfit) of the local
    offsets on the window centres, its RMS and the slope's standard error."""
    t = np.asarray(info["window_centers_s"])
    y = np.asarray(info["window_offsets_ms"]) / 1000
    w = np.asarray(info["window_confidence"])
    off = offset_ms / 1000
    if fixed:
        x = t - off
        d = -np.sum(w * x * (y - off)) / np.sum(w * x * x)
        fit, new = off - d * x, offset_ms
    else:
        slope, intercept = np.polyfit(t, y, 1, w=np.sqrt(w))
        d = -slope
        fit, new = intercept + slope * t, intercept / (1 + d) * 1000
    rms = np.sqrt(np.mean((y - fit) ** 2))
    n_eff = max(t.size * min(1.0, hop_s / window_s), 3.0)
    se = rms / (np.std(t) * np.sqrt(n_eff - (1 if fixed else 2))) * 1e6
    return d * 1e6, new, rms * 1000, se


@pytest.mark.parametrize("rate", [100.0, 1000.0])
@pytest.mark.parametrize(("drift_ppm", "offset_ms"), [(1500.0, 120.0), (-1500.0, -80.0)])
def test_estimate_drift_recovers_a_known_drift(drift_signal, rate, drift_ppm, offset_ms):
    ref, env = drifted(drift_signal, rate, drift_ppm=drift_ppm, offset_ms=offset_ms)
    kw = {"window_s": 3.0, "hop_s": 1.5, "search_ms": 80.0}
    ppm, off, info = sync.estimate_drift(ref, env, rate, offset_ms=offset_ms + 5, **kw)
    assert ppm == pytest.approx(drift_ppm, abs=15.0)
    assert off == pytest.approx(offset_ms, abs=0.5)
    # the windows: centres every hop, local offsets on the time model's line, confident
    t = np.asarray(info["window_centers_s"])
    assert len(t) >= 15
    np.testing.assert_allclose((t - 1.5) / 1.5, np.round((t - 1.5) / 1.5), atol=1e-9)
    local = offset_ms * (1 + drift_ppm * 1e-6) - drift_ppm * 1e-6 * t * 1000
    np.testing.assert_allclose(info["window_offsets_ms"], local, atol=0.6)
    assert min(info["window_confidence"]) > 0.99
    assert len(info["window_offsets_ms"]) == len(info["window_confidence"]) == len(t)
    d, new, rms, se = fit_oracle(info, offset_ms + 5, fixed=False, **{k: kw[k] for k in ("hop_s", "window_s")})
    assert ppm == pytest.approx(d, abs=0.5) and off == pytest.approx(new, abs=1e-3)
    assert info["fit_rms_ms"] == pytest.approx(rms, abs=2e-3)
    assert info["drift_se_ppm"] == pytest.approx(se, rel=0.02)
    assert "reason" not in info
    # a fixed offset: the slope alone, the offset kept
    ppm, off, info = sync.estimate_drift(ref, env, rate, offset_ms=offset_ms, fixed_offset=True, **kw)
    assert off == offset_ms
    assert ppm == pytest.approx(drift_ppm, abs=10.0)
    d, _, rms, se = fit_oracle(info, offset_ms, fixed=True, hop_s=1.5, window_s=3.0)
    assert ppm == pytest.approx(d, abs=0.5)
    assert info["fit_rms_ms"] == pytest.approx(rms, abs=2e-3)
    assert info["drift_se_ppm"] == pytest.approx(se, rel=0.02)


def test_estimate_drift_fixed_offset_is_forced_through_it(drift_signal):
    ref, env = drifted(drift_signal, 100.0, drift_ppm=800.0, offset_ms=50.0)
    kw = {"window_s": 3.0, "hop_s": 3.0, "search_ms": 80.0}
    ppm, off, info = sync.estimate_drift(ref, env, 100.0, offset_ms=60.0, fixed_offset=True, **kw)
    assert off == 60.0
    d, _, rms, se = fit_oracle(info, 60.0, fixed=True, **{k: kw[k] for k in ("hop_s", "window_s")})
    assert ppm == pytest.approx(d, abs=0.5) and info["drift_se_ppm"] == pytest.approx(se, rel=0.02)
    assert info["fit_rms_ms"] == pytest.approx(rms, abs=2e-3)
    assert info["fit_rms_ms"] > 1.0                 # a wrong fixed offset does not fit the line
    ppm_free, off_free, _ = sync.estimate_drift(ref, env, 100.0, offset_ms=60.0, **kw)
    assert off_free == pytest.approx(50.0, abs=0.5) and ppm_free == pytest.approx(800.0, abs=20.0)


def test_estimate_drift_prior_centres_the_windows(drift_signal):
    ref, env = drifted(drift_signal, 100.0, drift_ppm=3000.0, offset_ms=0.0)
    kw = {"window_s": 3.0, "hop_s": 1.5, "search_ms": 20.0}
    _, _, info = sync.estimate_drift(ref, env, 100.0, offset_ms=0.0, **kw)
    n_without = len(info["window_centers_s"])
    ppm, _, info = sync.estimate_drift(ref, env, 100.0, offset_ms=0.0, prior_ppm=3000.0, **kw)
    assert len(info["window_centers_s"]) > n_without + 5
    assert ppm == pytest.approx(3000.0, abs=15.0)
    # a prior of the wrong sign sends the later windows further off
    _, _, info = sync.estimate_drift(ref, env, 100.0, offset_ms=0.0, prior_ppm=-3000.0, **kw)
    assert len(info["window_centers_s"]) < n_without


def test_estimate_drift_derivative_correlates_the_gradients(drift_signal):
    ref, env = drifted(drift_signal, 100.0, drift_ppm=-700.0, offset_ms=30.0)
    kw = {"offset_ms": 30.0, "window_s": 3.0, "hop_s": 1.5, "search_ms": 20.0, "prior_ppm": -600.0}
    got = sync.estimate_drift(ref, env, 100.0, derivative=True, **kw)
    assert got == sync.estimate_drift(np.gradient(ref), np.gradient(env), 100.0, **kw)
    assert got != sync.estimate_drift(ref, env, 100.0, **kw)
    assert got[0] == pytest.approx(-700.0, abs=20.0)


def test_estimate_drift_windows_and_too_few(signal_f):
    rate = 100.0
    ref = signal_f(np.arange(1000) / rate)               # 10 s: windows of 4 s every 3 s end at 4, 7, 10 s
    kw = {"offset_ms": 0.0, "window_s": 4.0, "hop_s": 3.0, "search_ms": 30.0}
    ppm, off, info = sync.estimate_drift(ref, ref, rate, **kw)
    assert info["window_centers_s"] == [2.0, 5.0, 8.0]   # the last window ends on the last sample
    assert ppm == pytest.approx(0.0, abs=1e-6) and off == pytest.approx(0.0, abs=1e-6)
    assert info["fit_rms_ms"] == pytest.approx(0.0, abs=1e-4)
    # the audio one sample short: the last window's stretch of it is missing
    _, _, info = sync.estimate_drift(ref, ref[:-1], rate, **kw)
    assert info["window_centers_s"] == [2.0, 5.0]
    assert info["reason"] == "2 confident windows, need 3"
    ppm, off, info = sync.estimate_drift(ref, ref[:-1], rate, min_windows=2, **kw)
    assert "reason" not in info and "drift_se_ppm" in info
    ppm, off, info = sync.estimate_drift(ref, ref, rate, min_windows=4, **{**kw, "offset_ms": 0.4})
    assert (ppm, off) == (0.0, 0.4)
    assert info["reason"] == "3 confident windows, need 4"
    assert set(info) == {"window_centers_s", "window_offsets_ms", "window_confidence", "reason"}
    # nothing confident: no windows, and the reason says so
    _, _, info = sync.estimate_drift(ref, ref, rate, min_confidence=1.01, **kw)
    assert info["reason"] == "0 confident windows, need 3" and info["window_centers_s"] == []


def test_estimate_drift_leaves_out_windows_below_min_confidence(signal_f):
    rate = 100.0
    rng = np.random.default_rng(12)
    ref = signal_f(np.arange(1200) / rate)
    env = ref.copy()
    env[600:] = rng.normal(size=600)                     # the second half does not match
    kw = {"offset_ms": 0.0, "window_s": 2.0, "hop_s": 1.0, "search_ms": 30.0}
    _, _, info = sync.estimate_drift(ref, env, rate, **kw)
    assert info["window_centers_s"] == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert min(info["window_confidence"]) > 0.99
    _, _, every = sync.estimate_drift(ref, env, rate, min_confidence=-1.0, **kw)
    assert len(every["window_centers_s"]) > 5
    left_out = [c for t, c in zip(every["window_centers_s"], every["window_confidence"], strict=True)
                if t not in info["window_centers_s"]]
    assert left_out and max(left_out) < 0.3
    # each window's confidence is its own Pearson r at the peak, its offset the peak's lag
    lags = np.arange(-3, 4)
    for t, off, conf in zip(*(every[k] for k in ("window_centers_s", "window_offsets_ms", "window_confidence")),
                            strict=True):
        i0 = round((t - 1.0) * rate)
        lag, peak, _, at_limit = brute_peak(lags, brute_pearson(ref[i0:i0 + 200], env[i0:i0 + 200], lags, 160), 10)
        assert not at_limit
        assert conf == pytest.approx(peak, abs=1e-3) and off == pytest.approx(lag * 10.0, abs=1e-3)


def test_estimate_drift_weights_the_windows_by_their_confidence(drift_signal):
    """Noise growing along the take: the confidences fall from ~1 to ~0.5 and the line is fitted
    by weighted least squares, weights = the confidences (np.polyfit's w is their square root)."""
    rate = 100.0
    ref, env = drifted(drift_signal, rate, drift_ppm=900.0, offset_ms=40.0)
    rng = np.random.default_rng(17)
    env = env + ndimage.gaussian_filter1d(rng.normal(size=env.size), 2.0) * np.linspace(0.0, 1.0, env.size)
    kw = {"window_s": 3.0, "hop_s": 1.5, "search_ms": 60.0, "min_confidence": 0.0}
    ppm, off, info = sync.estimate_drift(ref, env, rate, offset_ms=40.0, **kw)
    conf = np.asarray(info["window_confidence"])
    assert conf.max() > 0.95 and conf.min() < 0.7
    d, new, rms, se = fit_oracle(info, 40.0, fixed=False, hop_s=1.5, window_s=3.0)
    assert ppm == pytest.approx(d, abs=0.2) and off == pytest.approx(new, abs=1e-3)
    assert info["fit_rms_ms"] == pytest.approx(rms, abs=2e-3)
    assert info["drift_se_ppm"] == pytest.approx(se, rel=0.01)
    ppm, _, info = sync.estimate_drift(ref, env, rate, offset_ms=40.0, fixed_offset=True, **kw)
    assert ppm == pytest.approx(fit_oracle(info, 40.0, fixed=True, hop_s=1.5, window_s=3.0)[0], abs=0.2)


def test_window_offsets_search_the_whole_range_of_a_short_window(drift_signal):
    """A 1 s window searching +-150 ms: lags overlapping 85 % of it still count, so a start 120 ms
    off finds the local offsets."""
    rate = 100.0
    ref, env = drifted(drift_signal, rate, drift_ppm=0.0, offset_ms=70.0, duration_s=8.0, audio_s=7.0)
    _, _, info = sync.estimate_drift(ref, env, rate, offset_ms=-50.0, window_s=1.0, hop_s=1.0, search_ms=150.0)
    assert len(info["window_offsets_ms"]) >= 5
    np.testing.assert_allclose(info["window_offsets_ms"], 70.0, atol=0.5)


def test_window_offsets_keep_a_window_at_exactly_min_confidence(drift_signal):
    rate = 100.0
    ref, env = drifted(drift_signal, rate, drift_ppm=300.0, offset_ms=10.0, duration_s=8.0, audio_s=7.5)
    kw = {"offset_ms": 10.0, "prior_ppm": 0.0, "window_s": 2.0, "hop_s": 1.0, "search_ms": 30.0}
    centers, _, confs = sync._window_offsets(ref, env, rate, min_confidence=0.0, **kw)
    k = int(np.argmin(confs))
    kept, _, _ = sync._window_offsets(ref, env, rate, min_confidence=confs[k], **kw)
    assert kept == centers
    kept, _, _ = sync._window_offsets(ref, env, rate, min_confidence=np.nextafter(confs[k], 2.0), **kw)
    assert kept == centers[:k] + centers[k + 1:]


def test_estimate_drift_drift_se_is_none_without_spread(signal_f):
    rate = 100.0
    ref = signal_f(np.arange(400) / rate)
    _, _, info = sync.estimate_drift(ref, ref, rate, offset_ms=0.0, window_s=4.0, hop_s=1.0, min_windows=1)
    assert info["window_centers_s"] == [2.0]
    assert info["drift_se_ppm"] is None


def window_oracle(a, b, rate, *, offset_ms, prior_ppm, window_s, hop_s, search_ms, min_confidence):
    """The documented windows by brute force: each window of ``a`` against the stretch of ``b`` at the
    lag the line through ``offset_ms`` with slope ``-prior_ppm`` predicts at its centre, Pearson r by
    np.corrcoef over lags of +- search_ms (whole lags) overlapping 80 % of it; kept when its peak is
    neither on an end of those lags nor below ``min_confidence``."""
    win, hop, search = round(window_s * rate), max(1, round(hop_s * rate)), math.ceil(search_ms * rate / 1000)
    lags = np.arange(-search, search + 1)
    out = []
    for start in range(0, a.size - win + 1, hop):
        t_mid = (start + win / 2) / rate
        predicted_ms = offset_ms * (1 + prior_ppm * 1e-6) - prior_ppm * 1e-6 * t_mid * 1000
        lag0 = round(predicted_ms * rate / 1000)
        j0 = start - lag0
        if j0 < 0 or j0 + win > b.size:
            continue
        lag, peak, _, at_limit = brute_peak(lags, brute_pearson(a[start:start + win], b[j0:j0 + win], lags,
                                                                int(0.8 * win)), 0)
        if not at_limit and peak >= min_confidence:
            out.append((t_mid, (lag0 + lag) / rate * 1000, peak))
    return out


def assert_windows(got, want) -> None:
    centers, offsets, confs = got
    assert len(centers) == len(want) > 0
    np.testing.assert_allclose(centers, [w[0] for w in want], rtol=0, atol=1e-12)
    np.testing.assert_allclose(offsets, [w[1] for w in want], rtol=0, atol=1e-7)
    np.testing.assert_allclose(confs, [w[2] for w in want], rtol=0, atol=1e-9)


@pytest.mark.parametrize(("drift_ppm", "offset_ms"), [(5000.0, 2000.0), (-4000.0, -1500.0), (3000.0, 37.0)])
def test_window_offsets_search_around_the_line_of_the_prior(drift_signal, drift_ppm, offset_ms):
    """The true drift as the prior and a large offset: each window is searched +- 3 ms around the
    local offset the line predicts at its centre, offset (1 + d) - d t, and finds it there. A hop of
    937 ms puts the centres off whole seconds, so that the prediction's rounding to a lag is tested
    on values of every fraction."""
    rate = 1000.0
    ref, env = drifted(drift_signal, rate, drift_ppm=drift_ppm, offset_ms=offset_ms, duration_s=24.0, audio_s=26.0)
    kw = {"offset_ms": offset_ms, "prior_ppm": drift_ppm, "window_s": 1.0, "hop_s": 0.937, "search_ms": 3.0,
          "min_confidence": 0.3}
    got = sync._window_offsets(ref, env, rate, **kw)
    assert len(got[0]) >= 20
    local = offset_ms * (1 + drift_ppm * 1e-6) - drift_ppm * 1e-6 * np.asarray(got[0]) * 1000
    np.testing.assert_allclose(got[1], local, atol=1.0)        # a window is stretched by up to 5 ms
    assert_windows(got, window_oracle(ref, env, rate, **kw))


def test_window_offsets_lags_overlap_80_percent_of_the_window(signal_f):
    """1 s windows searching +-300 ms: lags beyond 200 ms overlap less than 80 % of the window and do
    not count, so a local offset 250 ms from the start is not found (its peak lies beside them)."""
    rate = 100.0
    ref = signal_f(np.arange(900) / rate)
    env = signal_f(np.arange(900) / rate + 0.25)
    for start in (0.0, 150.0, 250.0):
        kw = {"offset_ms": start, "prior_ppm": 0.0, "window_s": 1.0, "hop_s": 0.5, "search_ms": 300.0,
              "min_confidence": -1.0}
        got = sync._window_offsets(ref, env, rate, **kw)
        want = window_oracle(ref, env, rate, **kw)
        assert_windows(got, want)
        if start == 0.0:
            assert all(abs(o - 250.0) > 5.0 for o in got[1])
        else:
            np.testing.assert_allclose(got[1], 250.0, atol=0.5)


def test_window_offsets_windows_hop_and_search_in_whole_samples(signal_f):
    rate = 100.0
    ref = signal_f(np.arange(1000) / rate)
    env = signal_f(np.arange(1200) / rate + 0.033)
    kw = {"offset_ms": 0.0, "prior_ppm": 0.0, "min_confidence": 0.3}
    # a hop of one sample (or less): every sample
    for hop_s in (0.01, 0.004):
        centers, _, _ = sync._window_offsets(ref[:110], env, rate, window_s=1.0, hop_s=hop_s, search_ms=50.0, **kw)
        assert centers == pytest.approx([(k + 50) / 100 for k in range(11)], abs=1e-12)
    # the windows end with the reference, however long the audio: the last one ends on its last sample
    centers, _, _ = sync._window_offsets(ref, env, rate, window_s=4.0, hop_s=0.5, search_ms=50.0, **kw)
    assert centers == pytest.approx([2.0 + 0.5 * k for k in range(13)], abs=1e-12)
    # 33 ms away: 30.001 ms reaches 4 lags and finds it, 30 ms does not (its peak is on the end)
    got = sync._window_offsets(ref, env, rate, window_s=2.0, hop_s=2.0, search_ms=30.001, **kw)
    assert len(got[0]) == 5
    np.testing.assert_allclose(got[1], 33.0, atol=0.3)
    assert sync._window_offsets(ref, env, rate, window_s=2.0, hop_s=2.0, search_ms=30.0, **kw) == ([], [], [])
    # beyond the search on either side: +-33 ms from 0 with 30 ms; the mirror image too
    assert sync._window_offsets(env[:1000], ref, rate, window_s=2.0, hop_s=2.0, search_ms=30.0, **kw)[0] == []


@pytest.fixture(scope="module")
def long_signal():
    return bumps(62.0, seed=8)


def test_estimate_drift_defaults_windows_of_15_s_every_7_5_s_searching_40_ms(long_signal):
    """A 60 s take at 100 Hz with the defaults: 7 windows, centred every 7.5 s; a start of -25 ms
    (lag -2.5, rounded to -2) searches lags -6..+2: the offset +13 ms is found, +23 ms is not."""
    rate = 100.0
    ref = long_signal(np.arange(6000) / rate)
    env = long_signal(np.arange(6100) / rate + 0.013)
    ppm, off, info = sync.estimate_drift(ref, env, rate, offset_ms=-25.0)
    assert info["window_centers_s"] == [7.5, 15.0, 22.5, 30.0, 37.5, 45.0, 52.5]
    np.testing.assert_allclose(info["window_offsets_ms"], 13.0, atol=0.2)
    assert ppm == pytest.approx(0.0, abs=2.0) and off == pytest.approx(13.0, abs=0.1)
    env = long_signal(np.arange(6100) / rate + 0.023)
    ppm, off, info = sync.estimate_drift(ref, env, rate, offset_ms=-25.0)
    assert info["reason"] == "0 confident windows, need 3" and (ppm, off) == (0.0, -25.0)


def test_estimate_drift_float32_inputs_are_read_as_float64(drift_signal):
    ref, env = drifted(drift_signal, 100.0, drift_ppm=-700.0, offset_ms=30.0, duration_s=12.0, audio_s=12.0)
    kw = {"offset_ms": 30.0, "window_s": 3.0, "hop_s": 1.5, "search_ms": 20.0, "derivative": True}
    want = sync.estimate_drift(ref, env, 100.0, **kw)
    for x, y in ((ref.astype(np.float32), env), (ref, env.astype(np.float32))):
        assert sync.estimate_drift(x, y, 100.0, **kw) == sync.estimate_drift(x.astype(float), y.astype(float),
                                                                             100.0, **kw) != want


def exact_fit(windows, offset_ms, *, fixed, hop_s, window_s):
    """fit_oracle on the unrounded windows (np.polyfit, or the slope through the fixed offset)."""
    info = {"window_centers_s": windows[0], "window_offsets_ms": windows[1], "window_confidence": windows[2]}
    return fit_oracle(info, offset_ms, fixed=fixed, hop_s=hop_s, window_s=window_s)


@pytest.mark.parametrize(("window_s", "hop_s"), [(3.0, 1.234), (2.0, 3.0)])
def test_estimate_drift_is_the_fit_of_its_windows_and_rounds_what_it_reports(drift_signal, window_s, hop_s):
    """At 120 Hz the window centres are not whole ms: the reported lists are the windows' values to
    3 decimals, the fit's RMS to 4 and the slope's SE to 2; drift and offset are the exact fit's.
    A hop longer than the window: every window counts as independent (no more)."""
    rate = 120.0
    ref, env = drifted(drift_signal, rate, drift_ppm=1500.0, offset_ms=120.0)
    rng = np.random.default_rng(29)
    env = env + 0.3 * ndimage.gaussian_filter1d(rng.normal(size=env.size), 2.0)
    kw = {"window_s": window_s, "hop_s": hop_s, "search_ms": 80.0}
    windows = sync._window_offsets(ref, env, rate, offset_ms=125.0, prior_ppm=0.0, min_confidence=0.3, **kw)
    if hop_s < window_s:
        assert any(round(v, 3) != v for v in windows[0])   # centres of more than 3 decimals
    sensitive = []
    for fixed in (False, True):
        ppm, off, info = sync.estimate_drift(ref, env, rate, offset_ms=125.0, fixed_offset=fixed, **kw)
        for key, values in zip(("window_centers_s", "window_offsets_ms", "window_confidence"), windows, strict=True):
            assert info[key] == [round(v, 3) for v in values]
        d, new, rms, se = exact_fit(windows, 125.0, fixed=fixed, hop_s=hop_s, window_s=window_s)
        assert ppm == pytest.approx(d, rel=1e-9) and off == pytest.approx(new, rel=1e-9)
        assert info["fit_rms_ms"] == round(info["fit_rms_ms"], 4) and abs(info["fit_rms_ms"] - rms) <= 5.0001e-5
        assert info["drift_se_ppm"] == round(info["drift_se_ppm"], 2) and abs(info["drift_se_ppm"] - se) <= 0.0050001
        sensitive.append((round(rms, 4) != round(rms, 5), round(se, 2) != round(se, 3)))
    assert np.any(sensitive, axis=0).all()              # more decimals would show


def test_estimate_drift_se_of_a_short_take(signal_f):
    """Four 1 s windows whose offsets do not lie on a line through the fixed offset: their spread is
    under 1 s and the effective count is the floor of 3, and the SE (tens of thousands of ppm) is
    still reported, to 2 decimals."""
    rate = 100.0
    ref = signal_f(np.arange(250) / rate)
    env = signal_f(np.arange(250) / rate + 0.03)
    env[100:] = signal_f(np.arange(100, 250) / rate + 0.05)
    kw = {"offset_ms": 0.0, "window_s": 1.0, "hop_s": 0.5, "search_ms": 80.0, "fixed_offset": True}
    windows = sync._window_offsets(ref, env, rate, offset_ms=0.0, prior_ppm=0.0, window_s=1.0, hop_s=0.5,
                                   search_ms=80.0, min_confidence=0.3)
    ppm, off, info = sync.estimate_drift(ref, env, rate, **kw)
    assert len(windows[0]) == 4 and off == 0.0
    d, _, _, se = exact_fit(windows, 0.0, fixed=True, hop_s=0.5, window_s=1.0)
    assert ppm == pytest.approx(d, rel=1e-9)
    assert np.std(windows[0]) * math.sqrt(3 - 1) < 1.0 and se > 1e4
    assert abs(info["drift_se_ppm"] - se) <= 0.0050001


# --------------------------------------------------------------------------------------------
# feature_offset


@pytest.fixture(scope="module")
def feature_parts():
    return bumps(8.0, seed=5, width_s=0.06), bumps(8.0, seed=6, width_s=0.06), bumps(8.0, seed=7, width_s=0.1)


def features_at(parts, offset_ms, rate=100.0, n_motion=600, n_speech=560):
    """Articulators in C3D time and speech in audio time of one latent signal, the speech
    ``offset_ms`` behind; a mouth width and a flux that follow something else."""
    f, g, h = parts
    tc = np.arange(n_motion) / rate
    ta = np.arange(n_speech) / rate + offset_ms / 1000
    motion = {"jaw": f(tc), "lips_mid": f(tc) + 0.3 * g(tc), "width": 3 * h(tc)}
    speech = {"energy": f(ta) + 0.2 * g(ta), "low": f(ta), "flux": 3 * h(ta)}
    return motion, speech


def combined_oracle(motion, speech, rate, *, max_offset_ms=1000.0, center_ms=0.0, share=0.6, taper_s=0.3):
    """The documented recipe of the combined curve: tapered features, their leading components
    (width and flux left out), the level, derivative and activity curves and each articulator
    against the loudness, averaged; lags overlapping less than ``share`` of the shorter left out.
    The views add each half of the take on its own (at least 0.8 s, lags overlapping 90 % of it)."""
    def taper(x):
        n = min(max(1, round(taper_s * rate)), x.size // 4)
        w = np.ones(x.size)
        w[:n] = 0.5 - 0.5 * np.cos(np.pi * np.arange(n) / n)
        w[-n:] = w[:n][::-1]
        return x * w
    mot = {k: taper(v) for k, v in motion.items()}
    spe = {k: taper(v) for k, v in speech.items()}
    m, _ = leading_component({k: v for k, v in mot.items() if k != "width"}, sign_of="lips_mid")
    a, _ = leading_component({k: v for k, v in spe.items() if k != "flux"}, sign_of="energy")
    lags = np.arange(math.floor((center_ms - max_offset_ms) * rate / 1000),
                     math.ceil((center_ms + max_offset_ms) * rate / 1000) + 1)
    mo = max(4, int(share * min(m.size, a.size)))
    def activity(mot):
        return ndimage.gaussian_filter1d(sum(np.abs(np.gradient(v)) for k, v in mot.items() if k != "width"),
                                         0.05 * rate)
    act_a = ndimage.gaussian_filter1d(spe["energy"], 0.05 * rate)
    pairs = {"level": (m, a), "derivative": (np.gradient(m), np.gradient(a)), "activity": (activity(mot), act_a)}
    pairs |= {f"{mk}~{ak}": (mot[mk], spe[ak]) for mk in mot if mk != "width" for ak in ("energy", "low")
              if ak in spe}
    views = {k: sync._z_curve(x, y, lags, rate, mo) for k, (x, y) in pairs.items()}
    combined = np.mean(list(views.values()), axis=0)
    half = m.size // 2
    for k, (h0, h1) in enumerate(((0, half), (half, m.size))):
        if h1 - h0 >= 0.8 * rate:
            part = {n: v[h0:h1] for n, v in mot.items()}
            mp = m[h0:h1]
            parts = [(mp, a), (np.gradient(mp), np.gradient(a)), (activity(part), act_a)]
            views[f"half{k + 1}"] = np.mean([sync._z_curve(x, y, lags - h0, rate, max(4, int(0.9 * (h1 - h0))))
                                             for x, y in parts], axis=0)
    return lags, combined, {k: z for k, z in views.items() if np.isfinite(z).any()}   # no lag, no view


def view_support(lags, z, lag: float, rate: float) -> float:
    """How much of a view's own peak height above its median it reaches within 30 ms of ``lag``."""
    at = int(np.clip(round(lag) - lags[0], 0, lags.size - 1))
    reach = round(0.03 * rate)
    near = z[max(0, at - reach):at + reach + 1]
    if np.isnan(near).all():
        return 0.0              # the view has nothing there
    here = np.nanmax(near)
    base, top = np.nanmedian(z), np.nanmax(z)
    return float(np.clip((here - base) / (top - base), 0.0, 1.0))


@pytest.mark.parametrize("offset_ms", [173.0, -240.0])
def test_feature_offset_recovers_a_known_shift_by_its_documented_recipe(feature_parts, offset_ms):
    rate = 100.0
    motion, speech = features_at(feature_parts, offset_ms)
    fs = sync.feature_offset(motion, speech, rate)
    assert fs.offset_ms == pytest.approx(offset_ms, abs=2.0)
    assert fs.at_limit is False
    lags, combined, views = combined_oracle(motion, speech, rate)
    i = int(np.nanargmax(combined))
    lag, score = vertex(lags, combined, i)
    assert fs.offset_ms == pytest.approx(lag * 10.0, abs=1e-6)
    assert fs.score == pytest.approx(score, abs=1e-9)
    for k, z in views.items():
        assert fs.details["curve_peaks_ms"][k] == pytest.approx(lags[int(np.nanargmax(z))] * 10.0)
        assert fs.details["curve_support"][k] == pytest.approx(view_support(lags, z, lag, rate), abs=5e-4)
    # the candidates: best first, at most 3, the margin over the second
    assert len(fs.candidates) == 3
    assert fs.candidates[0] == (round(fs.offset_ms, 3), round(fs.score, 4))
    assert fs.margin == pytest.approx(fs.score - fs.candidates[1][1], abs=1e-4)
    assert fs.candidates[1][1] >= fs.candidates[2][1]
    # the evidence: each view's own peak and support; agreement and support are their means
    d = fs.details
    views = {"level", "derivative", "activity", "jaw~energy", "jaw~low", "lips_mid~energy", "lips_mid~low",
             "half1", "half2"}
    assert set(d["curve_peaks_ms"]) == views and set(d["curve_support"]) == views
    assert set(d["motion_weights"]) == {"jaw", "lips_mid"} and set(d["speech_weights"]) == {"energy", "low"}
    near = [abs(v - fs.offset_ms) <= 30.0 for v in d["curve_peaks_ms"].values()]
    assert fs.agreement == pytest.approx(np.mean(near), abs=1e-12)
    assert fs.support == pytest.approx(np.mean(list(d["curve_support"].values())), abs=1e-3)
    for k in ("level", "derivative", "jaw~low", "half1"):
        assert d["curve_peaks_ms"][k] == pytest.approx(offset_ms, abs=10.0)
        assert d["curve_support"][k] == 1.0
    assert fs.confidence == sync.sync_confidence(fs.score, fs.margin, fs.agreement, fs.support)
    assert fs.confidence > sync.SYNC_THRESHOLD


def test_feature_offset_search_range_edges_and_no_overlap(feature_parts):
    rate = 100.0
    motion, speech = features_at(feature_parts, 400.0)
    fs = sync.feature_offset(motion, speech, rate, center_ms=300.0, max_offset_ms=200.0)
    assert fs.offset_ms == pytest.approx(400.0, abs=2.0) and not fs.at_limit
    lags, combined, _ = combined_oracle(motion, speech, rate, center_ms=300.0, max_offset_ms=200.0)
    assert fs.score == pytest.approx(vertex(lags, combined, int(np.nanargmax(combined)))[1], abs=1e-9)
    motion_edge, speech_edge = features_at(feature_parts, 265.0)
    fs = sync.feature_offset(motion_edge, speech_edge, rate, max_offset_ms=250.0)
    assert fs.at_limit is True and fs.confidence == 0.0
    assert fs.offset_ms == pytest.approx(250.0, abs=1.0)
    motion_edge, speech_edge = features_at(feature_parts, -265.0)
    fs = sync.feature_offset(motion_edge, speech_edge, rate, max_offset_ms=250.0)
    assert fs.at_limit is True and fs.confidence == 0.0
    assert fs.offset_ms == pytest.approx(-250.0, abs=1.0)
    # the overlap share and the taper change the curve as documented
    for share, taper_s in ((0.9, 0.3), (0.3, 0.1)):
        fs = sync.feature_offset(motion, speech, rate, min_overlap_share=share, taper_s=taper_s)
        lags, combined, _ = combined_oracle(motion, speech, rate, share=share, taper_s=taper_s)
        assert fs.score == pytest.approx(vertex(lags, combined, int(np.nanargmax(combined)))[1], abs=1e-9)
    # speech half as long as the motion: the share is of the shorter one
    motion_long, speech_short = features_at(feature_parts, 1500.0, n_speech=300)
    fs = sync.feature_offset(motion_long, speech_short, rate, max_offset_ms=2000.0)
    assert fs.offset_ms == pytest.approx(1500.0, abs=2.0) and not fs.at_limit
    lags, combined, _ = combined_oracle(motion_long, speech_short, rate, max_offset_ms=2000.0)
    assert fs.score == pytest.approx(vertex(lags, combined, int(np.nanargmax(combined)))[1], abs=1e-9)
    # and 450 ms late: the first half overlaps the speech by 85 % of its length at the offset
    motion_long, speech_short = features_at(feature_parts, 450.0, n_speech=300)
    fs = sync.feature_offset(motion_long, speech_short, rate)
    lags, _, views = combined_oracle(motion_long, speech_short, rate)
    assert set(views) == set(fs.details["curve_peaks_ms"])
    for k, z in views.items():
        assert fs.details["curve_peaks_ms"][k] == pytest.approx(lags[int(np.nanargmax(z))] * 10.0)
        assert fs.details["curve_support"][k] == pytest.approx(view_support(lags, z, fs.offset_ms / 10, rate),
                                                               abs=5e-4)
    # no lag in range overlaps: the centre comes back, with no evidence
    fs = sync.feature_offset(motion, speech, rate, center_ms=20000.0, max_offset_ms=100.0)
    assert fs == sync.FeatureSync(offset_ms=20000.0, score=0.0, margin=0.0, agreement=0.0, at_limit=True,
                                  candidates=(), confidence=0.0, details={})


@pytest.mark.parametrize("late_s", [0.03, 0.07])
def test_feature_offset_agreement_and_support_count_views_within_30_ms(feature_parts, late_s):
    """The low band late: with 30 ms its views peak 10-25 ms from the offset and still agree;
    with 70 ms the views disagree and the others reach less than their own peak's height at it."""
    rate = 100.0
    f, g, h = feature_parts
    tc, ta = np.arange(600) / rate, np.arange(560) / rate + 0.173
    motion = {"jaw": f(tc), "lips_mid": f(tc) + 0.3 * g(tc), "width": 3 * h(tc)}
    speech = {"energy": f(ta) + 0.2 * g(ta), "low": f(ta + late_s), "flux": 3 * h(ta)}
    fs = sync.feature_offset(motion, speech, rate)
    away = {k: abs(v - fs.offset_ms) for k, v in fs.details["curve_peaks_ms"].items()}
    if late_s == 0.03:
        assert any(20.0 < v <= 30.0 for v in away.values())    # a view the 30 ms rule decides
    assert fs.agreement == pytest.approx(np.mean([v <= 30.0 for v in away.values()]), abs=1e-12)
    assert fs.confidence == sync.sync_confidence(fs.score, fs.margin, fs.agreement, fs.support)
    # each view's support: the height it reaches within 30 ms of the offset
    lags, _, views = combined_oracle(motion, speech, rate)
    supports = {k: view_support(lags, z, fs.offset_ms / 10.0, rate) for k, z in views.items()}
    if late_s == 0.07:
        assert any(0.5 < v < 0.99 for v in supports.values())  # a view 30-40 ms off reaches less
    for k, v in supports.items():
        assert fs.details["curve_support"][k] == pytest.approx(v, abs=5e-4)


@pytest.mark.parametrize(("n_motion", "halves"), [(160, {"half1", "half2"}), (159, {"half2"}), (158, set())])
def test_feature_offset_halves_of_at_least_0_8_s(feature_parts, n_motion, halves):
    motion, speech = features_at(feature_parts, 60.0, n_motion=n_motion, n_speech=150)
    fs = sync.feature_offset(motion, speech, 100.0, max_offset_ms=300.0)
    assert {k for k in fs.details["curve_peaks_ms"] if k.startswith("half")} == halves


def test_feature_offset_width_and_flux_alone_and_refusals(feature_parts):
    rate = 100.0
    motion, speech = features_at(feature_parts, 120.0)
    # only a width and a flux: they are used, for want of anything else
    fs = sync.feature_offset({"width": motion["width"]}, {"flux": speech["flux"]}, rate)
    assert fs.details["motion_weights"] == {"width": 1.0} and fs.details["speech_weights"] == {"flux": 1.0}
    assert fs.offset_ms == pytest.approx(120.0, abs=15.0)
    with pytest.raises(ValueError, match="motion, speech: features needed on both sides"):
        sync.feature_offset({}, speech, rate)
    with pytest.raises(ValueError, match="motion, speech: features needed on both sides"):
        sync.feature_offset(motion, {}, rate)


def feature_evidence_oracle(motion, speech, rate, *, min_overlap_share=0.6, **kw):
    """FeatureSync's offset (ms), at_limit, views' own peaks (ms) and supports by the documented
    recipe (:func:`combined_oracle`), unrounded: at the limit when the peak is on the first or last
    lag with a finite combined curve."""
    lags, combined, views = combined_oracle(motion, speech, rate, share=min_overlap_share, **kw)
    i = int(np.nanargmax(combined))
    edge = i in (0, lags.size - 1) or not (np.isfinite(combined[i - 1]) and np.isfinite(combined[i + 1]))
    lag = float(lags[i]) if edge else vertex(lags, combined, i)[0]
    valid = lags[np.isfinite(combined)]
    own = {k: lags[int(np.nanargmax(z))] * 1000.0 / rate for k, z in views.items()}
    support = {k: view_support(lags, z, lag, rate) for k, z in views.items()}
    return lag * 1000.0 / rate, bool(round(lag) <= valid[0] or round(lag) >= valid[-1]), own, support


@pytest.mark.parametrize(("rate", "offset_ms", "low_shift_s", "n", "kw", "away"), [
    (30.0, 173.0, -0.1, (180, 168), {}, None),      # 33.3 ms lags: peaks in tenths of ms, 30 ms = 1 lag
    (100.0, 173.0, 0.0, (200, 190), {}, None),      # a 2 s take: the first half's view rises < 1 above its median
    (100.0, 173.0, 0.0, (600, 560), {"min_overlap_share": 0.9}, None),
    (100.0, 173.0, -0.08, (600, 560), {"min_overlap_share": 0.0, "max_offset_ms": 6000.0}, None),  # overlaps of 4
    (100.0, 173.0, 0.0, (600, 560), {"taper_s": 0.01}, None),                                   # a 1-sample taper
    (100.0, 991.0, 0.0, (600, 560), {}, None),      # one lag inside the default range's edges
    (100.0, -991.0, 0.0, (600, 560), {}, None),
    (100.0, 1004.0, 0.0, (600, 560), {}, None),     # beyond them: at the limit
    (100.0, -1004.0, 0.0, (600, 560), {}, None),
    (100.0, 1003.0, 0.0, (600, 560), {"max_offset_ms": 1000.5}, None),   # the range in whole lags: +-101
    (100.0, -1003.0, 0.0, (600, 560), {"max_offset_ms": 1000.5}, None),
    (100.0, 1030.0, -0.08, (600, 560), {}, None),   # at the limit, the low band's views peak inside it
    (100.0, -1030.0, 0.06, (600, 560), {}, None),
    (100.0, 1020.0, -0.05, (600, 560), {}, 30.0),   # a view exactly 30 ms from the offset agrees
    (100.0, 173.0, -0.06, (600, 560), {}, 30.57),   # one 30.57 ms away does not
])
def test_feature_offset_offset_limit_and_evidence_are_the_documented_recipe_s(feature_parts, rate, offset_ms,
                                                                               low_shift_s, n, kw, away):
    """Everything FeatureSync reports against the oracle, unrounded where it is reported unrounded:
    short takes, 30 Hz, overlap shares and tapers, the range's whole-lag edges, a view at 30 ms."""
    motion, speech = features_at(feature_parts, offset_ms, rate=rate, n_motion=n[0], n_speech=n[1])
    if low_shift_s:
        speech["low"] = feature_parts[0](np.arange(n[1]) / rate + offset_ms / 1000 + low_shift_s)
    fs = sync.feature_offset(motion, speech, rate, **kw)
    want_ms, at_limit, own, support = feature_evidence_oracle(motion, speech, rate, **kw)
    assert fs.offset_ms == pytest.approx(want_ms, abs=1e-6)
    assert fs.at_limit is at_limit
    assert (fs.confidence == 0.0) is at_limit
    assert fs.details["curve_peaks_ms"] == {k: round(v, 1) for k, v in own.items()}
    assert fs.details["curve_support"] == pytest.approx(support, abs=5e-4)
    assert all(v == round(v, 3) for v in fs.details["curve_support"].values())
    assert fs.support == pytest.approx(np.mean(list(support.values())), abs=1e-9)
    dist = [abs(v - fs.offset_ms) for v in own.values()]
    assert fs.agreement == np.mean([d <= 30.0 for d in dist])
    if away is not None:                           # the case exercises the 30 ms rule's edge
        assert min(abs(d - away) for d in dist) < 0.01


@pytest.mark.parametrize("lip", ["lips_mid", "lips_side"])
def test_feature_offset_components_take_the_sign_of_the_lips_and_of_the_energy(feature_parts, lip):
    """A jaw feature measured the other way (and larger), a low band of the other sign: the
    components still follow the lips and the energy, so the offset is the true one."""
    rate = 100.0
    f, g, _ = feature_parts
    tc, ta = np.arange(600) / rate, np.arange(560) / rate + 0.173
    motion = {lip: f(tc) + 0.3 * g(tc), "jaw": -3.0 * f(tc)}
    speech = {"energy": f(ta) + 0.2 * g(ta), "low": -3.0 * f(ta)}
    fs = sync.feature_offset(motion, speech, rate)
    mw, sw = fs.details["motion_weights"], fs.details["speech_weights"]
    assert mw[lip] > 0 > mw["jaw"] and abs(mw["jaw"]) > abs(mw[lip])
    assert sw["energy"] > 0 > sw["low"] and abs(sw["low"]) > abs(sw["energy"])
    assert fs.offset_ms == pytest.approx(173.0, abs=3.0) and not fs.at_limit


def test_feature_offset_margin_over_a_single_rival_and_a_second_half_alone(feature_parts):
    rate = 100.0
    motion, speech = features_at(feature_parts, 173.0)
    fs = sync.feature_offset(motion, speech, rate, center_ms=100.0, max_offset_ms=300.0)
    assert len(fs.candidates) == 2                 # one other local maximum in -200..400 ms
    assert fs.margin == pytest.approx(fs.score - fs.candidates[1][1], abs=1e-4)
    assert 0 < fs.margin < fs.score - 1.0
    # the speech overlaps the motion's second half only: the first half's view is all NaN and
    # left out, the second half's is still there
    motion, speech = features_at(feature_parts, 3000.0, n_speech=300)
    fs = sync.feature_offset(motion, speech, rate, center_ms=3000.0)
    assert fs.offset_ms == pytest.approx(3000.0, abs=2.0)
    _, _, views = combined_oracle(motion, speech, rate, center_ms=3000.0)
    assert "half1" not in views and "half2" in views
    assert set(fs.details["curve_peaks_ms"]) == set(views)


def test_feature_offset_refusal_message_is_exact(feature_parts):
    motion, speech = features_at(feature_parts, 120.0)
    for m, s in (({}, speech), (motion, {})):
        with pytest.raises(ValueError, match=r"^motion, speech: features needed on both sides$"):
            sync.feature_offset(m, s, 100.0)


def test_activity_and_half_curves():
    rate = 50.0
    rng = np.random.default_rng(13)
    mot = {"jaw": rng.normal(size=200), "lips_mid": rng.normal(size=200), "width": rng.normal(size=200)}
    want = ndimage.gaussian_filter1d(np.abs(np.gradient(mot["jaw"])) + np.abs(np.gradient(mot["lips_mid"])),
                                     2.5)
    np.testing.assert_allclose(sync._activity(mot, rate), want, atol=1e-12)
    np.testing.assert_allclose(sync._activity({"width": mot["width"]}, rate),
                               ndimage.gaussian_filter1d(np.abs(np.gradient(mot["width"])), 2.5), atol=1e-12)
    spe = {"low": rng.normal(size=150), "energy": rng.normal(size=150)}
    np.testing.assert_allclose(sync._activity_audio(spe, rate), ndimage.gaussian_filter1d(spe["energy"], 2.5))
    np.testing.assert_allclose(sync._activity_audio({"low": spe["low"]}, rate),
                               ndimage.gaussian_filter1d(spe["low"], 2.5))
    # a half shorter than 0.8 s has no curve of its own
    lags = np.arange(-5, 6)
    assert sync._half_curve(mot["jaw"], spe["energy"], mot, spe, lags, rate, 0, 39) is None
    assert sync._half_curve(mot["jaw"], spe["energy"], mot, spe, lags, rate, 0, 40) is not None


def test_half_curves_peak_at_the_true_lag(feature_parts):
    rate = 100.0
    f, _, _ = feature_parts
    m = f(np.arange(600) / rate)
    a = f(np.arange(560) / rate + 0.13)          # lag +13 samples
    mot, spe = {"jaw": m}, {"energy": a}
    lags = np.arange(-40, 41)
    for h0, h1 in ((0, 300), (300, 600), (150, 450)):
        z = sync._half_curve(m, a, mot, spe, lags, rate, h0, h1)
        assert lags[int(np.nanargmax(z))] == 13


def test_half_curve_counts_lags_overlapping_4_samples_of_a_short_half():
    """A half of 5 frames at 5 Hz (the 0.8 s minimum is 4 frames): the lags whose overlap with the
    speech is at least max(4, 90 % of 5) = 4 frames count, those of 3 do not."""
    rate = 5.0
    rng = np.random.default_rng(21)
    m, a = rng.normal(size=10), rng.normal(size=12)
    mot, spe = {"jaw": m}, {"energy": a}
    lags = np.arange(-12, 14)
    z = sync._half_curve(m, a, mot, spe, lags, rate, 5, 10)
    part = {"jaw": m[5:]}
    want = np.mean([sync._z_curve(x, y, lags - 5, rate, 4) for x, y in (
        (m[5:], a), (np.gradient(m[5:]), np.gradient(a)),
        (sync._activity(part, rate), sync._activity_audio(spe, rate)))], axis=0)
    n = np.array([np.subtract(*overlap(5, a.size, int(L) - 5)[::-1]) for L in lags])
    np.testing.assert_array_equal(np.isfinite(z), n >= 4)
    assert np.any(n == 4)
    np.testing.assert_allclose(z[n >= 4], want[n >= 4], atol=1e-12)
