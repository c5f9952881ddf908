"""Audio-to-motion synchronisation: the signals compared, the offset and the clock drift.

The WAV comes from a separate recorder: it starts at another moment than the C3D and its clock
runs at a slightly different rate. Time model: ``t_c`` is C3D time (frame ``f`` at ``f / rate``),
``t_a`` nominal audio time (sample ``s`` at ``s / audio_rate``).

Sign convention: ``offset_ms`` is positive when the audio starts later than the motion; an event at
C3D time ``t_c`` is at audio time

    t_a = (t_c - offset_ms/1000) * (1 + drift_ppm*1e-6)

Example: a WAV whose first sample was recorded 100 ms after the capture's first frame has
``offset_ms = +100``, and the sound made at C3D time 1.000 s is at 0.900 s in the WAV. So the
audio's first sample is at C3D time ``offset_ms/1000``, and a positive drift means the recorder's
clock runs fast (more samples per real second than its nominal rate).

- the offset from the data: :func:`feature_offset` correlates the articulators' and the speech's
  features (:mod:`pipeline.mocap.features`) over the lags, and :func:`sync_confidence` says how far
  to trust it (calibrated on real speech: :data:`CONFIDENCE_MODEL`, :data:`SYNC_THRESHOLD`);
  :func:`refine_offset` refines it within a few ms on :func:`mouth_signal` (the mouth's opening)
  against :func:`speech_envelope` (the speech's amplitude) at the analysis rate, and
  :func:`estimate_offset` correlates those two (a sync channel's audio against the WAV's); timecode,
  a clap and a sync channel give the offset directly (:mod:`pipeline.mocap.sync_sources`);
- the drift: :func:`estimate_drift` fits a line to local offsets in windows along a long take.

Shapes: ``face (F, M, 3)`` mm, ``audio (S,)``, envelopes ``(N,)`` at the analysis rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage, signal

from pipeline.mocap.features import leading_component
from pipeline.mocap.resample import interpolate_nan

__all__ = [
    "CONFIDENCE_MODEL",
    "SYNC_THRESHOLD",
    "FeatureSync",
    "OffsetEstimate",
    "estimate_drift",
    "estimate_offset",
    "feature_offset",
    "mouth_signal",
    "refine_offset",
    "speech_envelope",
    "sync_confidence",
]


@dataclass(frozen=True)
class OffsetEstimate:
    """Result of a correlation: offset (ms), Pearson r at the peak, and the peak's margin over
    the best competing peak further than 100 ms away (0 = ambiguous)."""

    offset_ms: float
    confidence: float
    margin: float
    at_limit: bool = False


# --------------------------------------------------------------------------------------------
# Signals


def mouth_signal(face: np.ndarray, labels: list[str] | tuple[str, ...]) -> np.ndarray:
    """Mouth opening per frame: z-scored jaw opening and lip aperture, weighted 0.85 : 0.15.

    The jaw leads because its opening follows the sound's loudness (sonority); the lips close
    on bilabial nasals that still sound, which biases a correlation led by them.

    Parameters
    ----------
    face : (F, M, 3) ndarray
        Head-stabilised markers (mm), NaN where missing.
    labels : M labels
        Uses LIP_UP_MID/LIP_LO_MID (else LIP_UP_L/R, LIP_LO_L/R) for the lip aperture and the
        distance of CHIN to NOSE_BRIDGE, NOSE_TIP or the midpoint of JAW_L/JAW_R for the jaw.

    Returns
    -------
    (F,) ndarray, zero mean, unit variance; NaN gaps filled by linear interpolation. With only
    one of the two features, that feature alone.

    Raises
    ------
    ValueError
        If ``face`` is not (F, M, 3) with M = len(labels), or no usable mouth markers exist.
    """
    face = np.asarray(face, dtype=float)
    if face.ndim != 3 or face.shape[2] != 3 or face.shape[1] != len(labels):
        raise ValueError(f"face: expected (F, {len(labels)}, 3), got {face.shape}")
    index = {label: i for i, label in enumerate(labels)}

    def point(*names: str) -> np.ndarray | None:
        if not all(n in index for n in names):
            return None
        return np.mean([face[:, index[n]] for n in names], axis=0)

    features = []  # (weight, signal)
    pairs = [
        (point("LIP_UP_MID"), point("LIP_LO_MID")),
        (point("LIP_UP_L", "LIP_UP_R"), point("LIP_LO_L", "LIP_LO_R")),
    ]
    for up, lo in pairs:
        if up is not None and lo is not None:
            features.append((0.15, np.linalg.norm(up - lo, axis=1)))
            break
    chin = point("CHIN")
    for ref in (point("NOSE_BRIDGE"), point("NOSE_TIP"), point("JAW_L", "JAW_R")):
        if chin is not None and ref is not None:
            features.append((0.85, np.linalg.norm(chin - ref, axis=1)))
            break
    usable = []
    for w, x in features:
        x = interpolate_nan(x)
        if x is not None and np.std(x) > 1e-9:
            usable.append((w, (x - x.mean()) / x.std()))
    if not usable:
        raise ValueError("face: no usable mouth markers (LIP_UP_MID/LIP_LO_MID, CHIN, ...)")
    out = sum(w * x for w, x in usable) / sum(w for w, _ in usable)
    return (out - out.mean()) / max(out.std(), 1e-12)


def speech_envelope(audio: np.ndarray, rate: float, *, env_rate: float = 1000.0,
                    smooth_ms: float = 3.0) -> np.ndarray:
    """Amplitude envelope of speech: RMS of the 80-4000 Hz band, sampled at ``env_rate`` and
    smoothed by a Gaussian of ``smooth_ms`` standard deviation (0: not smoothed).

    Parameters
    ----------
    audio : (S,) ndarray
        Mono samples at ``rate`` Hz.

    Returns
    -------
    (N,) ndarray with N = floor(S * env_rate / rate); sample n is at time n / env_rate.
    """
    audio = np.asarray(audio, dtype=float)
    if audio.ndim != 1:
        raise ValueError(f"audio: expected (S,), got {audio.shape}")
    if rate <= 0 or env_rate <= 0 or env_rate > rate:
        raise ValueError(f"rate, env_rate: expected 0 < env_rate <= rate, got {env_rate}, {rate}")
    if not smooth_ms >= 0:
        raise ValueError(f"smooth_ms: expected >= 0, got {smooth_ms}")
    n_out = math.floor(audio.size * env_rate / rate)
    if audio.size < 32 or n_out < 2:
        return np.zeros(max(n_out, 0))
    nyq = rate / 2
    lo, hi = 80.0, min(4000.0, 0.9 * nyq)
    x = audio - audio.mean()
    if hi > lo * 1.5:
        x = signal.sosfiltfilt(signal.butter(4, [lo, hi], "bandpass", fs=rate, output="sos"), x)
    power = x * x
    # mean power per analysis sample, then a Gaussian (no ringing: the level of a pause stays
    # at the room noise instead of an IIR filter's overshoot)
    # bin n spans [n - 1/2, n + 1/2) analysis samples, so that its value belongs to time n / env_rate;
    # edges rounded half up (np.round's half to even left every other bin empty at step 1 and made
    # bins of step - 1 and step + 1 samples in turn at an odd step)
    step = rate / env_rate
    edges = np.clip(np.floor((np.arange(n_out + 1) - 0.5) * step + 0.5).astype(int), 0, power.size)
    csum = np.concatenate([[0.0], np.cumsum(power)])
    env = (csum[edges[1:]] - csum[edges[:-1]]) / np.maximum(edges[1:] - edges[:-1], 1)
    if smooth_ms > 0:   # 0: no smoothing (scipy's Gaussian divides by its width)
        env = ndimage.gaussian_filter1d(env, smooth_ms * env_rate / 1000.0, mode="nearest")
    return np.sqrt(np.clip(env, 0.0, None))


# --------------------------------------------------------------------------------------------
# Offset and drift


def _pearson_lags(a: np.ndarray, b: np.ndarray, lags: np.ndarray, *, min_overlap: int) -> np.ndarray:
    """Pearson r between a[n + L] and b[n] over their overlap, for every integer lag L.

    The lagged products come from one FFT cross-correlation and the overlaps' sums from
    cumulative sums, so the cost does not grow with the number of lags.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    lags = np.asarray(lags, dtype=int)
    r = np.full(lags.size, np.nan)
    if a.size == 0 or b.size == 0 or lags.size == 0:
        return r
    a = a - a.mean()  # Pearson r does not change; the sums below lose less to cancellation
    b = b - b.mean()
    nfft = 1 << math.ceil(math.log2(a.size + b.size))
    cross = np.fft.irfft(np.fft.rfft(a, nfft) * np.conj(np.fft.rfft(b, nfft)), nfft)
    sxy = cross[lags % nfft]
    ca = np.concatenate([[0.0], np.cumsum(a)])
    ca2 = np.concatenate([[0.0], np.cumsum(a * a)])
    cb = np.concatenate([[0.0], np.cumsum(b)])
    cb2 = np.concatenate([[0.0], np.cumsum(b * b)])
    n0 = np.maximum(0, -lags)
    n1 = np.minimum(b.size, a.size - lags)
    n = n1 - n0
    ok = (n >= max(min_overlap, 2)) & (n > 0)
    if not ok.any():
        return r
    n0, n1, lg, nn = n0[ok], n1[ok], lags[ok], n[ok].astype(float)
    sx = ca[n1 + lg] - ca[n0 + lg]
    sxx = ca2[n1 + lg] - ca2[n0 + lg]
    sy = cb[n1] - cb[n0]
    syy = cb2[n1] - cb2[n0]
    cov = sxy[ok] - sx * sy / nn
    vx = sxx - sx * sx / nn
    vy = syy - sy * sy / nn
    den = np.sqrt(np.clip(vx, 0.0, None) * np.clip(vy, 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        r[ok] = np.where(den > 0, cov / np.where(den > 0, den, 1.0), np.nan)
    return r


def _peak(lags: np.ndarray, r: np.ndarray, *, exclude: int) -> tuple[float, float, float, bool]:
    """Sub-sample peak of r(lag) by parabolic interpolation: (lag, r, margin, at_limit)."""
    if not np.isfinite(r).any():
        return 0.0, 0.0, 0.0, True
    rr = np.where(np.isfinite(r), r, -np.inf)
    i = int(np.argmax(rr))
    peak = float(rr[i])
    lag = float(lags[i])
    at_limit = i == 0 or i == r.size - 1 or not (np.isfinite(rr[i - 1]) and np.isfinite(rr[i + 1]))
    if not at_limit:
        y0, y1, y2 = rr[i - 1], rr[i], rr[i + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            delta = 0.5 * (y0 - y2) / den
            lag += float(np.clip(delta, -0.5, 0.5))
            peak = float(y1 - 0.25 * (y0 - y2) * delta)
    far = np.abs(lags - lags[i]) > exclude
    second = float(rr[far].max()) if far.any() and np.isfinite(rr[far]).any() else -np.inf
    margin = peak - second if np.isfinite(second) else peak
    return lag, peak, float(margin), bool(at_limit)


# --------------------------------------------------------------------------------------------
# Offset from articulator and speech features (pipeline.mocap.features)

# The confidence's logistic model: P(offset within 20 ms) from the evidence (FeatureSync's score,
# margin, agreement and support), fitted on 672 one-sentence takes (2-3 s) of real speech with
# speech-unrelated motion, at 30 and 100 Hz, shifts -400..+400 ms (benchmarks/bench_align.py
# --calibrate refits it on its cases and prints the table). SYNC_THRESHOLD: the highest confidence
# any of those takes more than 40 ms off had was 0.932; 0.94 leaves a margin over it.
CONFIDENCE_MODEL: dict[str, float] = {"bias": -1.421, "score": 0.959, "margin": 1.543, "agreement": 0.764,
                                      "support": 0.453}
SYNC_THRESHOLD = 0.94


@dataclass(frozen=True)
class FeatureSync:
    """The offset from features, and the evidence for it.

    Attributes
    ----------
    offset_ms : float
        Audio time behind C3D time (the module's time model), before any articulation lead.
    score : float
        The combined z statistic at the peak: each pair of features gives Fisher's z of its
        Pearson r over the overlap, times the square root of the overlap's effective sample count
        (fewer samples, less evidence), and the pairs' curves are averaged.
    margin : float
        ``score`` minus the best other local maximum of the combined curve.
    agreement : float
        Share of the views (the combined curves, each articulator against the loudness, each half of
        the take on its own) whose own peak lies within 30 ms of the offset.
    support : float
        Mean over the views of how much of their own peak's height (above their median) they
        reach within 30 ms of the offset.
    at_limit : bool
        The peak lies on the search range's edge.
    candidates : tuple of (offset_ms, score)
        The best local maxima, best first (at most 3).
    confidence : float
        :func:`sync_confidence` of the evidence.
    details : dict
        Feature weights and each curve's own peak.
    """

    offset_ms: float
    score: float
    margin: float
    agreement: float
    at_limit: bool
    candidates: tuple[tuple[float, float], ...]
    confidence: float
    details: dict[str, Any]
    support: float = 0.0


def sync_confidence(score: float, margin: float, agreement: float, support: float, *,
                    at_limit: bool = False) -> float:
    """Calibrated confidence in [0, 1] (:data:`CONFIDENCE_MODEL`); 0 at the search limit."""
    if at_limit or not all(math.isfinite(v) for v in (score, margin, agreement, support)):
        return 0.0
    m = CONFIDENCE_MODEL
    x = (m["bias"] + m["score"] * score + m["margin"] * margin + m["agreement"] * agreement
         + m["support"] * support)
    # capped below 1 (0.9999): only a source that is not an estimate (manual, timecode, ...) has 1
    return float(1.0 / (1.0 + math.exp(-min(max(x, -9.2), 9.2))))


def _tau(a: np.ndarray, b: np.ndarray, max_lag: int) -> float:
    """Bartlett's factor: n / tau samples of two autocorrelated series count as independent."""
    def acf(x: np.ndarray) -> np.ndarray:
        x = x - x.mean()
        n = x.size
        spec = np.abs(np.fft.rfft(x, 2 * n)) ** 2
        c = np.fft.irfft(spec)[:max_lag + 1]
        return c / max(float(c[0]), 1e-300)
    k = min(max_lag, a.size - 1, b.size - 1)
    if k < 1:
        return 1.0
    return max(1.0, 1.0 + 2.0 * float(np.sum(acf(a)[1:k + 1] * acf(b)[1:k + 1])))


def _z_curve(a: np.ndarray, b: np.ndarray, lags: np.ndarray, rate: float, min_overlap: int) -> np.ndarray:
    """Fisher z of Pearson r over the overlap at each lag, scaled by the overlap's effective size."""
    r = _pearson_lags(a, b, lags, min_overlap=min_overlap)
    n = np.minimum(b.size, a.size - lags) - np.maximum(0, -lags)
    tau = _tau(a, b, round(rate))
    with np.errstate(invalid="ignore"):
        return np.arctanh(np.clip(r, -0.999, 0.999)) * np.sqrt(np.maximum(n / tau - 3.0, 1.0))


def _activity(motion: dict[str, np.ndarray], rate: float) -> np.ndarray:
    """How much the mouth moves: the summed speed of its features, smoothed over 100 ms."""
    speed = np.sum([np.abs(np.gradient(v)) for k, v in motion.items() if k != "width"] or
                   [np.abs(np.gradient(v)) for v in motion.values()], axis=0)
    return ndimage.gaussian_filter1d(speed, 0.05 * rate)


def _activity_audio(speech: dict[str, np.ndarray], rate: float) -> np.ndarray:
    """How loud the speech is: the whole band's log energy, smoothed over 100 ms."""
    x = speech.get("energy", next(iter(speech.values())))
    return ndimage.gaussian_filter1d(x, 0.05 * rate)


def _component_curves(m: np.ndarray, a: np.ndarray, mot: dict[str, np.ndarray], spe: dict[str, np.ndarray],
                      lags: np.ndarray, rate: float, min_overlap: int) -> dict[str, np.ndarray]:
    """The leading components' curves: levels, time derivatives, and movement against loudness."""
    return {
        "level": _z_curve(m, a, lags, rate, min_overlap),
        "derivative": _z_curve(np.gradient(m), np.gradient(a), lags, rate, min_overlap),
        "activity": _z_curve(_activity(mot, rate), _activity_audio(spe, rate), lags, rate, min_overlap),
    }


def _half_curve(m: np.ndarray, a: np.ndarray, mot: dict[str, np.ndarray], spe: dict[str, np.ndarray],
                lags: np.ndarray, rate: float, h0: int, h1: int) -> np.ndarray | None:
    """The components' curves of the motion's frames [h0, h1) alone, averaged, on the same lags."""
    if h1 - h0 < round(0.8 * rate):
        return None
    sub = {k: v[h0:h1] for k, v in mot.items()}
    shifted = lags - h0       # sample n of the part is sample n + h0 of the whole
    curves = _component_curves(m[h0:h1], a, sub, spe, shifted, rate, max(4, int(0.9 * (h1 - h0))))
    return np.mean(list(curves.values()), axis=0)


def _taper(x: np.ndarray, n: int) -> np.ndarray:
    """Raised-cosine ramps of ``n`` samples at both ends (the band-pass's edges carry no evidence)."""
    n = min(n, x.size // 4)
    if n < 1:
        return x
    ramp = 0.5 - 0.5 * np.cos(np.pi * np.arange(n) / n)
    w = np.ones(x.size)
    w[:n], w[-n:] = ramp, ramp[::-1]
    return x * w


def _peaks(lags: np.ndarray, z: np.ndarray, rate: float, *, count: int = 3) -> list[tuple[float, float]]:
    """The curve's maximum and its best other local maxima, ``count`` at most: (lag, value), sub-sample.

    Any local maximum competes, however near (a syllable's worth of lag away is the usual rival
    on a short take); a shoulder of the main peak is not one.
    """
    zz = np.where(np.isfinite(z), z, -np.inf)
    if not np.isfinite(zz).any():
        return []
    best = int(np.argmax(zz))
    floor = float(np.min(zz[np.isfinite(zz)]))
    found, _ = signal.find_peaks(np.where(np.isfinite(zz), zz, floor))
    others = sorted((i for i in found if i != best), key=lambda i: -zz[i])
    out: list[tuple[float, float]] = []
    for i in [best, *others][:count]:
        lag, val = float(lags[i]), float(zz[i])
        if 0 < i < z.size - 1 and np.isfinite(zz[i - 1]) and np.isfinite(zz[i + 1]):
            y0, y1, y2 = zz[i - 1], zz[i], zz[i + 1]
            den = y0 - 2 * y1 + y2
            if den < 0:
                delta = float(np.clip(0.5 * (y0 - y2) / den, -0.5, 0.5))
                lag += delta
                val = float(y1 - 0.25 * (y0 - y2) * delta)
        out.append((lag, val))
    return out


def feature_offset(motion: dict[str, np.ndarray], speech: dict[str, np.ndarray], rate: float, *,
                   max_offset_ms: float = 1000.0, center_ms: float = 0.0,
                   min_overlap_share: float = 0.6, taper_s: float = 0.3) -> FeatureSync:
    """Offset of the speech (audio time) behind the articulators (C3D time) from their features.

    Each side's features are combined into their leading component
    (:func:`pipeline.mocap.features.leading_component`: weighted from the take's own data), and
    curves over the lags are averaged: the components' levels (opening against loudness), their
    time derivatives (opening and closing against rising and falling loudness), how much the mouth
    moves against how loud the speech is, and each articulator against the whole band's and the
    low band's loudness. Each curve is Fisher's z of Pearson r computed over the actual overlap at
    that lag, scaled by the overlap's effective sample size, so a lag that overlaps a second of the take does not beat
    one that overlaps all of it by luck. Lags overlapping less than ``min_overlap_share`` of the
    shorter signal are not considered.

    Parameters
    ----------
    motion : dict name -> (N,) ndarray
        :func:`~pipeline.mocap.features.articulator_features`, C3D time, at ``rate``.
    speech : dict name -> (K,) ndarray
        :func:`~pipeline.mocap.features.speech_features`, audio time, at ``rate``.
    max_offset_ms, center_ms : float
        The search range, ``center_ms +- max_offset_ms``.

    Returns
    -------
    FeatureSync

    Raises
    ------
    ValueError
        When either side has no features.
    """
    if not motion or not speech:
        raise ValueError("motion, speech: features needed on both sides")
    ex = max(1, round(taper_s * rate))
    mot = {k: _taper(v, ex) for k, v in motion.items()}
    spe = {k: _taper(v, ex) for k, v in speech.items()}
    m_lead = next((k for k in ("lips_mid", "lips_side", "jaw") if k in mot), None)
    m, m_w = leading_component({k: v for k, v in mot.items() if k != "width"} or mot, sign_of=m_lead)
    levels = {k: v for k, v in spe.items() if k != "flux"} or spe
    a, a_w = leading_component(levels, sign_of="energy")
    lo = math.floor((center_ms - max_offset_ms) * rate / 1000)
    hi = math.ceil((center_ms + max_offset_ms) * rate / 1000)
    lags = np.arange(lo, hi + 1)
    min_overlap = max(4, int(min_overlap_share * min(m.size, a.size)))
    curves = _component_curves(m, a, mot, spe, lags, rate, min_overlap)
    singles = {f"{mk}~{ak}": _z_curve(mot[mk], spe[ak], lags, rate, min_overlap)
               for mk in mot for ak in ("energy", "low") if ak in spe and mk != "width"}
    # every view's evidence: the components' curves and each articulator against the loudness
    combined = np.mean([*curves.values(), *singles.values()], axis=0)
    peaks = _peaks(lags, combined, rate)
    if not peaks:
        return FeatureSync(offset_ms=float(center_ms), score=0.0, margin=0.0, agreement=0.0, at_limit=True,
                           candidates=(), confidence=0.0, details={})
    lag, score = peaks[0]
    margin = score - peaks[1][1] if len(peaks) > 1 else score
    valid = np.flatnonzero(np.isfinite(combined))
    at_limit = bool(round(lag) <= lags[valid[0]] or round(lag) >= lags[valid[-1]])
    views = {**curves, **singles}
    # the halves of the take on their own: a peak made by luck rarely holds in both
    half = m.size // 2
    for k, (h0, h1) in enumerate(((0, half), (half, m.size))):
        zh = _half_curve(m, a, mot, spe, lags, rate, h0, h1)
        if zh is not None:
            views[f"half{k + 1}"] = zh
    own, support = {}, {}
    at = int(np.clip(round(lag) - lags[0], 0, lags.size - 1))
    reach = max(1, round(0.03 * rate))
    for name, z in views.items():
        if not np.isfinite(z).any():
            continue
        own[name] = float(lags[int(np.nanargmax(z))]) * 1000.0 / rate
        # how much of the view's own peak height (above its median) it has at the offset
        base, top = float(np.nanmedian(z)), float(np.nanmax(z))
        near_at = z[max(0, at - reach):at + reach + 1]
        here = float(np.nanmax(near_at)) if np.isfinite(near_at).any() else -np.inf
        support[name] = float(np.clip((here - base) / max(top - base, 1e-9), 0.0, 1.0))
    near = [abs(v - lag * 1000.0 / rate) <= 30.0 for v in own.values()]
    agreement = float(np.mean(near)) if near else 0.0
    mean_support = float(np.mean(list(support.values()))) if support else 0.0
    candidates = tuple((round(lg * 1000.0 / rate, 3), round(v, 4)) for lg, v in peaks)
    return FeatureSync(
        offset_ms=lag * 1000.0 / rate, score=float(score), margin=float(margin), agreement=agreement,
        at_limit=at_limit, candidates=candidates,
        confidence=sync_confidence(score, margin, agreement, mean_support, at_limit=at_limit),
        support=mean_support,
        details={"motion_weights": m_w, "speech_weights": a_w,
                 "curve_peaks_ms": {k: round(v, 1) for k, v in own.items()},
                 "curve_support": {k: round(v, 3) for k, v in support.items()}},
    )


def estimate_offset(reference: np.ndarray, envelope: np.ndarray, rate: float, *,
                    max_offset_ms: float = 1000.0, center_ms: float = 0.0,
                    min_overlap_s: float = 2.0) -> OffsetEstimate:
    """Offset of ``envelope`` (audio time) behind ``reference`` (C3D time) by cross-correlation.

    Both signals are sampled at ``rate`` from their own time zero. The search covers
    ``center_ms +- max_offset_ms``, first on a 10 ms grid, then at full rate around the best
    coarse lag, refined to sub-sample precision by a parabola through the peak.

    Parameters
    ----------
    reference : (N,) ndarray
        Mouth opening (or a sync channel's envelope) in C3D time.
    envelope : (K,) ndarray
        Speech envelope in audio time.

    Returns
    -------
    OffsetEstimate
        ``offset_ms`` such that reference at t + offset matches envelope at t.
    """
    a = np.asarray(reference, dtype=float)
    b = np.asarray(envelope, dtype=float)
    if a.ndim != 1 or b.ndim != 1:
        raise ValueError(f"reference, envelope: expected 1-D, got {a.shape}, {b.shape}")
    min_overlap = int(min(min_overlap_s * rate, 0.5 * min(a.size, b.size)))
    step = max(1, round(rate / 100.0))
    lo = math.floor((center_ms - max_offset_ms) * rate / 1000)
    hi = math.ceil((center_ms + max_offset_ms) * rate / 1000)
    if step > 1:
        n_a, n_b = a.size // step, b.size // step
        ac = a[:n_a * step].reshape(n_a, step).mean(axis=1)
        bc = b[:n_b * step].reshape(n_b, step).mean(axis=1)
        coarse = np.arange(math.floor(lo / step), math.ceil(hi / step) + 1)
        rc = _pearson_lags(ac, bc, coarse, min_overlap=max(2, min_overlap // step))
        lag_c, _, margin, at_limit_c = _peak(coarse, rc, exclude=int(0.1 * rate / step))
        near = round(lag_c * step)
        fine = np.arange(max(lo, near - 2 * step), min(hi, near + 2 * step) + 1)
    else:
        fine = np.arange(lo, hi + 1)
        at_limit_c = False
    rf = _pearson_lags(a, b, fine, min_overlap=min_overlap)
    lag, peak, margin_f, at_limit = _peak(fine, rf, exclude=int(0.1 * rate))
    if step == 1:   # no coarse pass: the margin is the full-rate curve's
        margin = margin_f
    at_edge = at_limit_c or (at_limit and (fine[0] == lo or fine[-1] == hi))
    return OffsetEstimate(offset_ms=lag / rate * 1000.0, confidence=float(max(peak, 0.0)),
                          margin=float(max(margin, 0.0)), at_limit=bool(at_edge))


def refine_offset(reference: np.ndarray, envelope: np.ndarray, rate: float, *, offset_ms: float,
                  search_ms: float = 20.0, min_overlap_s: float = 2.0) -> OffsetEstimate:
    """Refine an offset by correlating the signals' time derivatives near ``offset_ms``.

    The levels of mouth opening and loudness differ from phoneme to phoneme (a nasal is loud with
    the jaw nearly closed), which pulls a level correlation by a few ms depending on what is said.
    Their rates of change agree on *when* things happen: the sound swells as the mouth opens and
    fades as it closes. Correlating the derivatives weights those transitions and halves the
    content-dependent scatter. The derivative correlation has many side peaks (one per syllable),
    so it is only searched ``+- search_ms`` around a level correlation's estimate.

    Parameters
    ----------
    reference : (N,) ndarray
        Mouth opening in C3D time, sampled at ``rate``.
    envelope : (K,) ndarray
        Speech envelope in audio time, sampled at ``rate``.
    offset_ms : float
        Starting estimate (e.g. :func:`estimate_offset`).

    Returns
    -------
    OffsetEstimate
        ``confidence`` is the derivatives' Pearson r at the refined peak; ``at_limit`` when the
        peak lies on the search range's edge (then ``offset_ms`` is returned unchanged).
    """
    a = np.asarray(reference, dtype=float)
    b = np.asarray(envelope, dtype=float)
    if a.ndim != 1 or b.ndim != 1:
        raise ValueError(f"reference, envelope: expected 1-D, got {a.shape}, {b.shape}")
    a, b = np.gradient(a), np.gradient(b)
    min_overlap = int(min(min_overlap_s * rate, 0.5 * min(a.size, b.size)))
    center = round(offset_ms * rate / 1000)
    search = max(1, math.ceil(search_ms * rate / 1000))
    lags = np.arange(center - search, center + search + 1)
    r = _pearson_lags(a, b, lags, min_overlap=min_overlap)
    lag, peak, margin, at_limit = _peak(lags, r, exclude=int(0.1 * rate))
    if at_limit or not np.isfinite(peak):
        return OffsetEstimate(offset_ms=float(offset_ms), confidence=0.0, margin=0.0, at_limit=True)
    return OffsetEstimate(offset_ms=lag / rate * 1000.0, confidence=float(max(peak, 0.0)),
                          margin=float(max(margin, 0.0)), at_limit=False)


def estimate_drift(reference: np.ndarray, envelope: np.ndarray, rate: float, *, offset_ms: float,
                   window_s: float = 15.0, hop_s: float = 7.5, search_ms: float = 40.0,
                   min_confidence: float = 0.3, min_windows: int = 3,
                   fixed_offset: bool = False, prior_ppm: float = 0.0,
                   derivative: bool = False) -> tuple[float, float, dict[str, Any]]:
    """Clock drift (ppm) from local offsets in windows along the take.

    With the time model ``t_a = (t_c - offset) (1 + d)`` the local offset at C3D time t is
    ``offset (1 + d) - d t``: a straight line whose slope is -d. The line is fitted to the
    confident windows, weighted by their confidence.

    Parameters
    ----------
    reference, envelope : (N,), (K,) ndarray
        As for :func:`estimate_offset`, sampled at ``rate``.
    offset_ms : float
        Global offset; each window searches ``+- search_ms`` around it.
    fixed_offset : bool
        Keep ``offset_ms`` (a manual or sync offset) and fit the slope only.
    prior_ppm : float
        A first drift estimate: each window searches around the local offset it predicts
        (a second, finer pass after a first one).
    derivative : bool
        Correlate the signals' time derivatives (sharper peaks, less content-dependent; see
        :func:`refine_offset`); use a small ``search_ms`` around a good prior.

    Returns
    -------
    (drift_ppm, offset_ms, info): ``offset_ms`` refined by the fit (unchanged when fixed), info
    holds the window centres (s), local offsets (ms), confidences and the fit's RMS residual (ms).
    """
    a = np.asarray(reference, dtype=float)
    b = np.asarray(envelope, dtype=float)
    if derivative:
        a, b = np.gradient(a), np.gradient(b)
    centers, offsets, confs = _window_offsets(a, b, rate, offset_ms=offset_ms, prior_ppm=prior_ppm,
                                              window_s=window_s, hop_s=hop_s, search_ms=search_ms,
                                              min_confidence=min_confidence)
    info: dict[str, Any] = {"window_centers_s": [round(c, 3) for c in centers],
                            "window_offsets_ms": [round(o, 3) for o in offsets],
                            "window_confidence": [round(c, 3) for c in confs]}
    if len(centers) < min_windows:
        info["reason"] = f"{len(centers)} confident windows, need {min_windows}"
        return 0.0, offset_ms, info
    t = np.asarray(centers)
    y = np.asarray(offsets) / 1000.0
    w = np.asarray(confs)
    off_s = offset_ms / 1000.0
    if fixed_offset:
        # y - off = -d (t - off)
        x = -(t - off_s)
        d = float(np.sum(w * x * (y - off_s)) / np.sum(w * x * x))
        fit = off_s - d * (t - off_s)
        new_offset = offset_ms
    else:
        design = np.stack([np.ones_like(t), -t], axis=1)
        sw = np.sqrt(w)
        (intercept, d), *_ = np.linalg.lstsq(design * sw[:, None], y * sw, rcond=None)
        d = float(d)
        fit = intercept - d * t
        new_offset = float(intercept / (1 + d) * 1000.0)
    rms = float(np.sqrt(np.mean((y - fit) ** 2)))
    info["fit_rms_ms"] = round(rms * 1000, 4)
    # standard error of the slope: window offsets scatter by ~1 ms with the speech content
    # overlapping windows share their speech: count independent ones only
    n_eff = max(len(t) * min(1.0, hop_s / window_s), 3.0)
    spread = float(np.std(t)) * math.sqrt(n_eff - (1 if fixed_offset else 2))
    info["drift_se_ppm"] = round(rms / spread * 1e6, 2) if spread > 0 else None
    return d * 1e6, new_offset, info


def _window_offsets(a: np.ndarray, b: np.ndarray, rate: float, *, offset_ms: float, prior_ppm: float,
                    window_s: float, hop_s: float, search_ms: float,
                    min_confidence: float) -> tuple[list[float], list[float], list[float]]:
    """Confident local offsets: (window centres s, offsets ms, Pearson r) of windows along ``a``.

    Each window of ``a`` is correlated with the stretch of ``b`` that the line through
    ``offset_ms`` with slope ``-prior_ppm`` predicts, within ``+- search_ms``.
    """
    win = round(window_s * rate)
    hop = max(1, round(hop_s * rate))
    centers, offsets, confs = [], [], []
    start = 0
    d0 = prior_ppm * 1e-6
    while start + win <= a.size:
        # the audio samples that can match this window, for lags within the search range
        t_mid = (start + win / 2) / rate
        lag0 = round((offset_ms * (1 + d0) - d0 * t_mid * 1000) * rate / 1000)
        seg_a = a[start:start + win]
        j0 = start - lag0
        if j0 >= 0 and j0 + win <= b.size:
            seg_b = b[j0:j0 + win]
            # seg_b[n] = b[j0 + n]; the lag between seg_a and seg_b is L - lag0
            search = math.ceil(search_ms * rate / 1000)
            lags = np.arange(-search, search + 1)
            r = _pearson_lags(seg_a, seg_b, lags, min_overlap=int(0.8 * win))
            lag, peak, _, at_limit = _peak(lags, r, exclude=int(0.1 * rate))
            if not at_limit and peak >= min_confidence:
                centers.append(t_mid)
                offsets.append((lag0 + lag) / rate * 1000)
                confs.append(peak)
        start += hop
    return centers, offsets, confs
