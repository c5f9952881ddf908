"""Align a take's audio with its motion, split it into sentences and resample the clips.

The WAV comes from a separate recorder: it starts at another moment than the C3D, its clock runs
at a slightly different rate, and one take may hold several sentences. This stage estimates

- the **offset** (ms): positive when the audio starts later than the motion. From a sync signal
  when the capture carries one (timecode, an analog audio channel, a sync pulse on the audio
  recorder's start), otherwise by cross-correlating the speech envelope with the mouth's motion
  and refining on their time derivatives (:func:`refine_offset`);
  a manual offset in the take's manifest entry overrides both;
- the **drift** (ppm): the audio clock's rate mismatch, from offsets in windows along long takes;
- the **segments**: speech regions assigned in order to the take's sentence ids, each bounded
  like a phonetic segmentation: from the first phoneme's start (a voiceless stop's silent
  closure included, seen in the mouth's motion) to the last one's end (a silent final glottal
  stop included);

and cuts per-sentence clips at the output frame rate and audio rate.

Time model. ``t_c`` is C3D time (frame ``f`` at ``f / rate``), ``t_a`` nominal audio time
(sample ``s`` at ``s / audio_rate``). An event at ``t_c`` is heard at

    t_a = (t_c - offset) * (1 + drift_ppm * 1e-6)

so the audio's first sample is at C3D time ``offset`` and a positive drift means the recorder's
clock runs fast (more samples per real second than its nominal rate).

Shapes: ``face (F, M, 3)`` head-stabilised markers in mm at the capture rate, ``head_pose
(F, 4, 4)``, ``status (F, M) uint8``, ``audio (S,)`` or ``(S, C)`` float32, envelopes ``(N,)`` at
the analysis rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage, signal
from scipy.interpolate import make_interp_spline
from scipy.spatial.transform import Rotation, Slerp

from pipeline.errors import InputError, StageError

__all__ = [
    "OUTPUT_FPS",
    "SYNC_METHODS",
    "AlignParams",
    "Alignment",
    "OffsetEstimate",
    "Segment",
    "SentenceClip",
    "align_take",
    "assign_sentences",
    "clip_audio",
    "cut_clips",
    "detect_speech",
    "estimate_drift",
    "estimate_offset",
    "find_sync_channel",
    "mouth_signal",
    "pulse_offset_ms",
    "refine_offset",
    "resample_motion",
    "resample_to_rate",
    "run_item",
    "speech_envelope",
]

OUTPUT_FPS = frozenset({25, 30, 60, 100})
SYNC_METHODS = frozenset({"manual", "timecode", "sync_pulse", "sync_audio", "xcorr"})
_MISSING = 255  # stages.clean's status code for "still missing"


@dataclass(frozen=True)
class AlignParams:
    """Parameters of the align stage (the keys of ``manifests/stages/align.yaml``)."""

    fps: int = 25                      # output frame rate, one of OUTPUT_FPS
    audio_rate: int = 16000            # output audio sample rate (Hz)
    padding_s: float = 0.2             # added before and after each detected sentence
    max_offset_ms: float = 1000.0      # search range of the offset, +-
    analysis_rate: float = 1000.0      # rate of the envelopes being correlated (Hz)
    envelope_smooth_ms: float = 3.0    # Gaussian smoothing of the speech envelope (std)
    av_lag_ms: float = 0.0             # known lag of the acoustics behind the mouth, subtracted
    refine_ms: float = 20.0            # derivative-correlation refinement range (+-), 0: off
    drift_min_duration_s: float = 40.0  # takes shorter than this get no drift estimate
    drift_window_s: float = 15.0
    drift_hop_s: float = 2.5            # overlapping windows: more local offsets to fit
    drift_search_ms: float = 40.0      # local search around the global offset in each window
    drift_min_windows: int = 3
    max_drift_ppm: float = 500.0       # larger estimates are flagged and not applied
    refine_bounds: bool = True         # half-height acoustic edges, silent phonemes from motion
    motion_fraction: float = 0.4       # articulation edge: share of the way from rest to the pose
    silent_tail_s: float = 0.06        # this long after the sound stops the mouth is
    hold_fraction: float = 0.25        # still this far from rest: a silent last phoneme
    vad_high: float = 0.6              # speech onset: fraction of the dB range above the floor
    vad_low: float = 0.5               # region edges: fraction of the dB range above the floor
    min_snr_db: float = 15.0           # dB range below which no speech is found
    min_speech_s: float = 0.08         # shorter regions are dropped (clicks)
    merge_gap_s: float = 0.3           # pauses shorter than this never split a sentence
    sentence_gap_s: float = 0.5        # pauses at least this long separate sentences
    gap_ratio: float = 2.0             # else: sentence pauses must be this much longer than the rest
    min_confidence: float = 0.3        # below: QA flag "low_confidence"
    max_audio_channels: int = 2
    min_audio_fraction: float = 0.5    # audio shorter than this share of the take: error
    silence_dbfs: float = -60.0        # peak below this: silent WAV
    sync_audio_labels: tuple[str, ...] = ("AUDIO", "MIC", "SOUND", "VOICE")
    sync_pulse_labels: tuple[str, ...] = ("SYNC", "TRIG", "PULSE", "TTL")
    use_sync: bool = True

    @classmethod
    def from_dict(cls, params: dict[str, Any] | None) -> AlignParams:
        """Build from a manifest's ``parameters`` dict; unknown keys are an error."""
        params = dict(params or {})
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(params) - names)
        if unknown:
            raise ValueError(f"align parameters: unknown keys {unknown}; expected some of {sorted(names)}")
        for key in ("sync_audio_labels", "sync_pulse_labels"):
            if key in params:
                params[key] = tuple(str(v) for v in params[key])
        out = cls(**params)
        if int(out.fps) not in OUTPUT_FPS or out.fps != int(out.fps):
            raise ValueError(f"fps: expected one of {sorted(OUTPUT_FPS)}, got {out.fps!r}")
        if out.audio_rate <= 0 or out.audio_rate != int(out.audio_rate):
            raise ValueError(f"audio_rate: expected a positive integer, got {out.audio_rate!r}")
        if not 0 < out.vad_low <= out.vad_high < 1:
            raise ValueError(f"vad_low, vad_high: expected 0 < low <= high < 1, got "
                             f"{out.vad_low}, {out.vad_high}")
        return replace(out, fps=int(out.fps), audio_rate=int(out.audio_rate))


@dataclass(frozen=True)
class OffsetEstimate:
    """Result of a correlation: offset (ms), Pearson r at the peak, and the peak's margin over
    the best competing peak further than 100 ms away (0 = ambiguous)."""

    offset_ms: float
    confidence: float
    margin: float
    at_limit: bool = False


@dataclass(frozen=True)
class Segment:
    sentence: str
    frame_start: int          # capture frames, end exclusive
    frame_end: int
    audio_start_s: float      # nominal audio time of frame_start's moment
    audio_end_s: float
    speech_s: tuple[float, float]  # the speech itself, C3D seconds, without padding

    def to_dict(self) -> dict[str, Any]:
        return {
            "sentence": self.sentence,
            "frame_start": self.frame_start,
            "frame_end": self.frame_end,
            "audio_start_s": round(self.audio_start_s, 6),
            "audio_end_s": round(self.audio_end_s, 6),
            "speech_start_s": round(self.speech_s[0], 6),
            "speech_end_s": round(self.speech_s[1], 6),
        }


@dataclass(frozen=True)
class Alignment:
    offset_ms: float
    drift_ppm: float
    confidence: float
    method: str
    segments: tuple[Segment, ...]
    flags: tuple[str, ...] = ()
    details: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "offset_ms": round(self.offset_ms, 4),
            "drift_ppm": round(self.drift_ppm, 3),
            "confidence": round(self.confidence, 4),
            "method": self.method,
            "segments": [s.to_dict() for s in self.segments],
            "flags": list(self.flags),
            "details": self.details,
        }


@dataclass(frozen=True)
class SentenceClip:
    """One sentence at the output rates: frame 0 is the sentence's first frame."""

    sentence: str
    face: np.ndarray        # (n, M, 3)
    head_pose: np.ndarray   # (n, 4, 4)
    status: np.ndarray      # (n, M) uint8
    audio: np.ndarray       # (S,) float32 at the output audio rate, starts at frame 0's time
    segment: Segment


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
        x = _fill_nan(x)
        if x is not None and np.std(x) > 1e-9:
            usable.append((w, (x - x.mean()) / x.std()))
    if not usable:
        raise ValueError("face: no usable mouth markers (LIP_UP_MID/LIP_LO_MID, CHIN, ...)")
    out = sum(w * x for w, x in usable) / sum(w for w, _ in usable)
    return (out - out.mean()) / max(out.std(), 1e-12)


def speech_envelope(audio: np.ndarray, rate: float, *, env_rate: float = 1000.0,
                    smooth_ms: float = 3.0) -> np.ndarray:
    """Amplitude envelope of speech: RMS of the 80-4000 Hz band, sampled at ``env_rate`` and
    smoothed by a Gaussian of ``smooth_ms`` standard deviation.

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
    # bin n spans [n - 1/2, n + 1/2) analysis samples, so that its value belongs to time n / env_rate
    step = rate / env_rate
    edges = np.clip(np.round((np.arange(n_out + 1) - 0.5) * step).astype(int), 0, power.size)
    csum = np.concatenate([[0.0], np.cumsum(power)])
    env = (csum[edges[1:]] - csum[edges[:-1]]) / np.maximum(edges[1:] - edges[:-1], 1)
    env = ndimage.gaussian_filter1d(env, smooth_ms * env_rate / 1000.0, mode="nearest")
    return np.sqrt(np.clip(env, 0.0, None))


def _fill_nan(x: np.ndarray, *, max_missing: float = 0.5) -> np.ndarray | None:
    """Linear interpolation over NaN samples; None when more than ``max_missing`` is NaN."""
    x = np.asarray(x, dtype=float).copy()
    bad = ~np.isfinite(x)
    if bad.mean() > max_missing:
        return None
    if bad.any():
        idx = np.arange(x.size)
        x[bad] = np.interp(idx[bad], idx[~bad], x[~bad])
    return x


def _to_rate(x: np.ndarray, rate: float, out_rate: float, n_out: int) -> np.ndarray:
    """Cubic interpolation of a smooth (F,) signal onto ``n_out`` samples at ``out_rate``."""
    t_in = np.arange(x.size) / rate
    t_out = np.clip(np.arange(n_out) / out_rate, 0.0, t_in[-1])
    return make_interp_spline(t_in, x, k=3 if x.size > 3 else 1)(t_out)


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


def _peak(lags: np.ndarray, r: np.ndarray, rate: float, *, exclude: int) -> tuple[float, float, float, bool]:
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
        lag_c, _, margin, at_limit_c = _peak(coarse, rc, rate / step, exclude=int(0.1 * rate / step))
        near = round(lag_c * step)
        fine = np.arange(max(lo, near - 2 * step), min(hi, near + 2 * step) + 1)
    else:
        fine = np.arange(lo, hi + 1)
        margin, at_limit_c = 0.0, False
    rf = _pearson_lags(a, b, fine, min_overlap=min_overlap)
    lag, peak, margin_f, at_limit = _peak(fine, rf, rate, exclude=int(0.1 * rate))
    if step == 1:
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
    a = np.gradient(np.asarray(reference, dtype=float))
    b = np.gradient(np.asarray(envelope, dtype=float))
    if a.ndim != 1 or b.ndim != 1:
        raise ValueError(f"reference, envelope: expected 1-D, got {a.shape}, {b.shape}")
    min_overlap = int(min(min_overlap_s * rate, 0.5 * min(a.size, b.size)))
    center = round(offset_ms * rate / 1000)
    search = max(1, math.ceil(search_ms * rate / 1000))
    lags = np.arange(center - search, center + search + 1)
    r = _pearson_lags(a, b, lags, min_overlap=min_overlap)
    lag, peak, margin, at_limit = _peak(lags, r, rate, exclude=int(0.1 * rate))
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
            lag, peak, _, at_limit = _peak(lags, r, rate, exclude=int(0.1 * rate))
            if not at_limit and peak >= min_confidence:
                centers.append(t_mid)
                offsets.append((lag0 + lag) / rate * 1000)
                confs.append(peak)
        start += hop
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


def find_sync_channel(analog_labels: list[str] | tuple[str, ...], names: tuple[str, ...]) -> int | None:
    """Index of the first analog channel whose label contains one of ``names`` (any case)."""
    for i, label in enumerate(analog_labels):
        up = str(label).upper()
        if any(n.upper() in up for n in names):
            return i
    return None


def pulse_offset_ms(pulse: np.ndarray, rate: float) -> float | None:
    """C3D time (ms) of the first rising edge of a sync pulse, sub-sample by linear interpolation.

    The pulse is the audio recorder's start trigger, so its edge is the audio's first sample.
    None when the channel has no clear edge (range below 10 % of its maximum magnitude).
    """
    x = np.asarray(pulse, dtype=float)
    if x.ndim != 1 or x.size < 2 or not np.isfinite(x).all():
        return None
    lo, hi = np.percentile(x, 1), np.percentile(x, 99)
    if hi - lo <= 0.1 * max(abs(lo), abs(hi), 1e-12):
        return None
    mid = 0.5 * (lo + hi)
    above = x >= mid
    rising = np.flatnonzero(~above[:-1] & above[1:])
    if above[0] or rising.size == 0:
        return None
    i = int(rising[0])
    frac = (mid - x[i]) / (x[i + 1] - x[i])
    return (i + frac) / rate * 1000.0


# --------------------------------------------------------------------------------------------
# Speech regions and sentences

def detect_speech(envelope: np.ndarray, rate: float, *, vad_high: float = 0.6,
                  vad_low: float = 0.5, min_snr_db: float = 15.0, min_speech_s: float = 0.08,
                  merge_gap_s: float = 0.3) -> np.ndarray:
    """Speech regions of an envelope by hysteresis on its level in dB.

    A region starts where the level exceeds ``floor + vad_high * range`` and extends while it
    stays above ``floor + vad_low * range`` (floor: 10th percentile; range: to the 99.5th).
    Regions shorter than ``min_speech_s`` are dropped, pauses shorter than ``merge_gap_s`` merged.

    Returns
    -------
    (R, 2) ndarray of [start, end) seconds in the envelope's time; (0, 2) when the level range is
    below ``min_snr_db`` (no speech).
    """
    env = np.asarray(envelope, dtype=float)
    if env.ndim != 1:
        raise ValueError(f"envelope: expected (N,), got {env.shape}")
    if env.size < 3:
        return np.zeros((0, 2))
    db = 20 * np.log10(np.maximum(env, 1e-10))
    floor, top = np.percentile(db, 10), np.percentile(db, 99.5)
    span = top - floor
    if span < min_snr_db:
        return np.zeros((0, 2))
    high = db >= floor + vad_high * span
    low = db >= floor + vad_low * span
    # runs of `low` that contain at least one `high` sample
    edges = np.diff(np.concatenate([[0], low.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    regions = [(int(s), int(e)) for s, e in zip(starts, ends, strict=True) if high[s:e].any()]
    merged: list[list[int]] = []
    for s, e in regions:
        if merged and (s - merged[-1][1]) / rate < merge_gap_s:
            merged[-1][1] = e
        else:
            merged.append([s, e])
    out = [(s / rate, e / rate) for s, e in merged if (e - s) / rate >= min_speech_s]
    return np.asarray(out, dtype=float).reshape(-1, 2)


def assign_sentences(regions: np.ndarray, n_sentences: int, *, sentence_gap_s: float = 0.5,
                     gap_ratio: float = 2.0) -> np.ndarray | None:
    """Group speech regions into ``n_sentences`` sentences, in order, or None if they do not fit.

    Pauses at least ``sentence_gap_s`` long separate sentences, shorter ones are pauses inside a
    sentence. When that count does not match, the ``n - 1`` longest pauses are accepted as the
    sentence breaks only if the shortest of them is at least ``gap_ratio`` times the longest
    remaining pause (a clear two-level structure), never otherwise.

    Parameters
    ----------
    regions : (R, 2) ndarray
        Speech regions [start, end) in seconds, sorted.

    Returns
    -------
    (n_sentences, 2) ndarray of sentence [start, end) seconds, or None.
    """
    regions = np.asarray(regions, dtype=float).reshape(-1, 2)
    if n_sentences < 1:
        raise ValueError(f"n_sentences: expected >= 1, got {n_sentences}")
    if regions.shape[0] < n_sentences:
        return None
    gaps = regions[1:, 0] - regions[:-1, 1]
    breaks = np.flatnonzero(gaps >= sentence_gap_s)
    if breaks.size != n_sentences - 1:
        order = np.argsort(gaps)[::-1]
        chosen, rest = order[:n_sentences - 1], order[n_sentences - 1:]
        shortest = gaps[chosen].min() if chosen.size else np.inf
        longest_rest = gaps[rest].max() if rest.size else 0.0
        if not (shortest >= gap_ratio * longest_rest and shortest >= 0.5 * sentence_gap_s):
            return None
        breaks = np.sort(chosen)
    bounds = np.concatenate([[0], breaks + 1, [regions.shape[0]]])
    return np.array([[regions[bounds[i], 0], regions[bounds[i + 1] - 1, 1]]
                     for i in range(n_sentences)])


# --------------------------------------------------------------------------------------------
# Resampling

def _rational(ratio: float, *, max_den: int = 1000) -> tuple[int, int] | None:
    frac = Fraction(ratio).limit_denominator(max_den)
    if frac.numerator == 0 or abs(float(frac) - ratio) > 1e-9 * ratio:
        return None
    return frac.numerator, frac.denominator


def resample_motion(x: np.ndarray, rate: float, fps: float, *, start_frame: int = 0,
                    n_out: int | None = None) -> np.ndarray:
    """Resample a (F, ...) time series from ``rate`` to ``fps`` without aliasing.

    Output sample k is at time ``start_frame / rate + k / fps``. A rational ratio fps/rate (a
    denominator up to 1000: 100 -> 30 is 3/10, 119.88 -> 30 is 250/999) goes through
    ``scipy.signal.resample_poly`` on a stretch of the input with context on both sides;
    otherwise the series is low-passed below the output Nyquist and interpolated (cubic).
    NaN samples are filled linearly for filtering; callers re-mark missing output frames.

    Parameters
    ----------
    x : (F, ...) ndarray
    n_out : int, optional
        Output frames; default the span from ``start_frame`` to the end.

    Returns
    -------
    (n_out, ...) ndarray
    """
    x = np.asarray(x, dtype=float)
    if x.ndim < 1 or x.shape[0] < 1:
        raise ValueError(f"x: expected (F, ...) with F >= 1, got {x.shape}")
    if rate <= 0 or fps <= 0:
        raise ValueError(f"rate, fps: expected positive, got {rate}, {fps}")
    n_frames = x.shape[0]
    if not 0 <= start_frame < n_frames:
        raise ValueError(f"start_frame: expected in [0, {n_frames}), got {start_frame}")
    if n_out is None:
        n_out = math.floor((n_frames - start_frame) * fps / rate)
    n_out = max(int(n_out), 0)
    if n_frames == 1 or n_out == 0:
        return np.repeat(x[start_frame:start_frame + 1], n_out, axis=0)
    flat = x.reshape(n_frames, -1)
    def filled(c: np.ndarray) -> np.ndarray:
        # one finite sample is enough at this max_missing, so _fill_nan never gives None here
        out = _fill_nan(c, max_missing=1.0 - 1.0 / n_frames) if np.isfinite(c).any() else None
        return np.zeros(n_frames) if out is None else out

    flat = np.stack([filled(c) for c in flat.T], axis=1)
    ratio = fps / rate
    ud = _rational(ratio)
    if ud is not None:
        up, down = ud
        # context on both sides keeps the filter's edges outside the output; before the take's
        # start and after its end the series is continued by odd reflection (smooth, no step)
        context = 40
        m = math.ceil(context / down)
        lo = start_frame - m * down  # aligned so that output sample m * up is start_frame
        hi = start_frame + math.ceil(n_out * down / up) + context
        pad_lo, pad_hi = max(0, -lo), max(0, hi - n_frames)
        padded = np.pad(flat, ((pad_lo, pad_hi), (0, 0)), mode="reflect", reflect_type="odd")
        y = signal.resample_poly(padded[lo + pad_lo:hi + pad_lo], up, down, axis=0,
                                 padtype="line")
        y = y[m * up:m * up + n_out]
    else:
        if fps < rate:
            sos = signal.butter(8, 0.45 * fps, fs=rate, output="sos")
            flat = signal.sosfiltfilt(sos, flat, axis=0)
        t_in = np.arange(n_frames) / rate
        t_out = np.clip(start_frame / rate + np.arange(n_out) / fps, 0, t_in[-1])
        y = make_interp_spline(t_in, flat, k=3 if n_frames > 3 else 1, axis=0)(t_out)
    return y.reshape((n_out, *x.shape[1:]))


def resample_to_rate(audio: np.ndarray, rate: int, out_rate: int) -> np.ndarray:
    """Mono audio from ``rate`` to ``out_rate`` Hz with ``scipy.signal.resample_poly``."""
    audio = np.asarray(audio, dtype=float)
    if audio.ndim != 1:
        raise ValueError(f"audio: expected (S,), got {audio.shape}")
    if int(rate) == int(out_rate):
        return audio.copy()
    frac = Fraction(int(out_rate), int(rate))
    return signal.resample_poly(audio, frac.numerator, frac.denominator)


def clip_audio(audio: np.ndarray, rate: int, *, t0_c: float, n_samples: int, offset_ms: float,
               drift_ppm: float) -> tuple[np.ndarray, float]:
    """Audio for C3D times ``t0_c + j / rate``, j < n_samples, corrected for offset and drift.

    ``audio`` is already at the output rate ``rate``; the drift's tiny rate change (ppm) is a
    time warp done by cubic interpolation, and samples outside the recording are zero.

    Returns
    -------
    (clip (n_samples,) float32, share of samples that fell outside the recording)
    """
    audio = np.asarray(audio, dtype=float)
    t_c = t0_c + np.arange(n_samples) / rate
    t_a = (t_c - offset_ms / 1000.0) * (1.0 + drift_ppm * 1e-6)
    pos = t_a * rate
    inside = (pos >= 0) & (pos <= audio.size - 1)
    out = np.zeros(n_samples)
    if inside.any() and audio.size >= 4:
        i0 = max(math.floor(pos[inside].min()) - 4, 0)
        i1 = min(math.ceil(pos[inside].max()) + 5, audio.size)
        spline = make_interp_spline(np.arange(i0, i1, dtype=float), audio[i0:i1], k=3)
        out[inside] = spline(pos[inside])
    return out.astype(np.float32), float(1.0 - inside.mean()) if n_samples else 0.0


# --------------------------------------------------------------------------------------------
# The take

def _mono(audio: np.ndarray, params: AlignParams, source: str, take: str | None) -> np.ndarray:
    audio = np.asarray(audio, dtype=float)
    if audio.size == 0:
        raise InputError(source, "WAV holds no samples", take=take)
    if audio.ndim == 2:
        if audio.shape[1] > params.max_audio_channels:
            raise InputError(source, f"WAV has {audio.shape[1]} channels, expected at most "
                             f"{params.max_audio_channels}", take=take)
        audio = audio.mean(axis=1)
    elif audio.ndim != 1:
        raise InputError(source, f"audio array has shape {audio.shape}, expected (S,) or (S, C)",
                         take=take)
    if not np.isfinite(audio).all():
        raise InputError(source, "WAV holds non-finite samples", take=take)
    peak = float(np.max(np.abs(audio)))
    if peak <= 10 ** (params.silence_dbfs / 20):
        level = -np.inf if peak == 0 else 20 * math.log10(peak)
        raise InputError(source, f"WAV is silent (peak {level:.1f} dBFS)", take=take)
    return audio


def align_take(face: np.ndarray, head_pose: np.ndarray, status: np.ndarray,
               labels: list[str] | tuple[str, ...], rate: float, audio: np.ndarray,
               audio_rate: float, *, sentences: list[str] | None, params: AlignParams,
               analogs: np.ndarray | None = None, analog_labels: tuple[str, ...] | list[str] = (),
               analog_rate: float | None = None, ranges: list[list[float]] | None = None,
               manual_offset_ms: float | None = None, timecode_offset_ms: float | None = None,
               source: str = "audio", take: str | None = None) -> tuple[Alignment, np.ndarray]:
    """Offset, drift and sentence segments of one take.

    Parameters
    ----------
    face : (F, M, 3) ndarray
        Head-stabilised markers (mm) at ``rate``.
    head_pose : (F, 4, 4) ndarray
    status : (F, M) uint8 ndarray
    audio : (S,) or (S, C) ndarray
        The WAV's samples at ``audio_rate``.
    sentences : list of str or None
        The take's sentence ids in order; None names every detected sentence ``s01, s02, ...``.
    analogs : (A, N) ndarray, optional
        The C3D's analog channels at ``analog_rate``, searched for a sync channel.
    ranges : list of [t0, t1], optional
        Sentence ranges in C3D seconds from the manifest; replace speech detection.
    manual_offset_ms, timecode_offset_ms : float, optional
        A manual offset (overrides everything) and an offset from timecodes.
    source, take : str
        The WAV's path and take id, for error messages.

    Returns
    -------
    (Alignment, audio at the output rate (S',) float64)

    Raises
    ------
    InputError
        Silent, empty or too short WAV, too many channels, no speech, or speech regions that do
        not match the sentences.
    """
    face = np.asarray(face, dtype=float)
    n_frames = face.shape[0]
    if face.ndim != 3 or face.shape[2] != 3:
        raise ValueError(f"face: expected (F, M, 3), got {face.shape}")
    if np.shape(head_pose) != (n_frames, 4, 4):
        raise ValueError(f"head_pose: expected ({n_frames}, 4, 4), got {np.shape(head_pose)}")
    if np.shape(status) != face.shape[:2]:
        raise ValueError(f"status: expected {face.shape[:2]}, got {np.shape(status)}")
    p = params
    flags: list[str] = []
    details: dict[str, Any] = {}
    mono = _mono(audio, p, source, take)
    take_s = n_frames / rate
    audio_s = mono.size / audio_rate
    if audio_s < p.min_audio_fraction * take_s:
        raise InputError(source, f"WAV lasts {audio_s:.2f} s, much shorter than the take's "
                         f"{take_s:.2f} s", take=take)
    out_audio = resample_to_rate(mono, int(audio_rate), p.audio_rate)
    fs = p.analysis_rate
    env = speech_envelope(out_audio, p.audio_rate, env_rate=fs, smooth_ms=p.envelope_smooth_ms)
    n_ref = math.floor(take_s * fs)

    mouth = None
    try:
        mouth_f = mouth_signal(face, labels)
        mouth = _to_rate(mouth_f, rate, fs, n_ref)
    except ValueError as exc:
        details["mouth"] = str(exc)

    # --- offset: manual > timecode > sync pulse > sync audio > data
    method, offset_ms, confidence = "xcorr", 0.0, 0.0
    reference = mouth
    lag_ms = p.av_lag_ms
    fixed = False
    sync = _sync_offset(analogs, analog_labels, analog_rate, env, fs, p, flags, details)
    if manual_offset_ms is not None:
        method, offset_ms, confidence, fixed = "manual", float(manual_offset_ms), 1.0, True
    elif timecode_offset_ms is not None:
        method, offset_ms, confidence, fixed = "timecode", float(timecode_offset_ms), 1.0, True
    elif sync is not None:
        method, offset_ms, confidence, sync_ref = sync
        fixed = method == "sync_pulse"
        if method == "sync_audio":
            reference, lag_ms = sync_ref, 0.0
    if method == "xcorr":
        if mouth is None:
            raise InputError(source, "no sync signal and no usable mouth markers to estimate "
                             "the offset from", take=take)
        est = estimate_offset(mouth, env, fs, max_offset_ms=p.max_offset_ms, center_ms=p.av_lag_ms)
        offset_ms, confidence = est.offset_ms - p.av_lag_ms, est.confidence
        details["peak_margin"] = round(est.margin, 4)
        if est.at_limit:
            flags.append("offset_at_search_limit")
        elif p.refine_ms > 0:
            fine = refine_offset(mouth, env, fs, offset_ms=est.offset_ms, search_ms=p.refine_ms)
            details["level_offset_ms"] = round(offset_ms, 4)
            details["derivative_r"] = round(fine.confidence, 4)
            if not fine.at_limit:
                offset_ms = fine.offset_ms - p.av_lag_ms

    # --- drift
    drift_ppm = 0.0
    if reference is not None and take_s >= p.drift_min_duration_s:
        d_ppm, new_off, info = estimate_drift(
            reference, env, fs, offset_ms=offset_ms + lag_ms, window_s=p.drift_window_s,
            hop_s=p.drift_hop_s, search_ms=p.drift_search_ms, min_confidence=p.min_confidence,
            min_windows=p.drift_min_windows, fixed_offset=fixed)
        if "reason" not in info and abs(d_ppm) <= p.max_drift_ppm and p.refine_ms > 0:
            # second pass: derivatives, each window searched near the first pass's line
            d2, off2, info2 = estimate_drift(
                reference, env, fs, offset_ms=new_off, window_s=p.drift_window_s,
                hop_s=p.drift_hop_s, search_ms=0.5 * p.refine_ms,
                min_confidence=0.5 * p.min_confidence, min_windows=p.drift_min_windows,
                fixed_offset=fixed, prior_ppm=d_ppm, derivative=True)
            if "reason" not in info2:
                info2["level_pass"] = {k: info[k] for k in ("fit_rms_ms", "drift_se_ppm")}
                info2["level_pass"]["drift_ppm"] = round(d_ppm, 3)
                d_ppm, new_off, info = d2, off2, info2
        details["drift"] = info
        if abs(d_ppm) > p.max_drift_ppm:
            flags.append("drift_out_of_range")
        elif "reason" not in info:
            drift_ppm = d_ppm
            if not fixed:
                offset_ms = new_off - lag_ms
    if confidence < p.min_confidence:
        flags.append("low_confidence")

    # --- segments
    speech = _sentence_times(env, fs, sentences, ranges, p, offset_ms, drift_ppm, source, take)
    if ranges is None and p.refine_bounds:
        speech, notes = _refine_bounds(speech, env, fs, out_audio, p.audio_rate, face, labels,
                                       rate, offset_ms, drift_ppm, p)
        if any(notes):
            details["bounds"] = notes
    names = list(sentences) if sentences else [f"s{i + 1:02d}" for i in range(len(speech))]
    segments = []
    for name, (s0, s1) in zip(names, speech, strict=True):
        pad = 0.0 if ranges is not None else p.padding_s
        f0 = int(np.clip(math.floor((s0 - pad) * rate), 0, n_frames - 1))
        f1 = int(np.clip(math.ceil((s1 + pad) * rate), f0 + 1, n_frames))
        a0 = (f0 / rate - offset_ms / 1000) * (1 + drift_ppm * 1e-6)
        a1 = (f1 / rate - offset_ms / 1000) * (1 + drift_ppm * 1e-6)
        if a0 < 0 or a1 > audio_s:
            flags.append(f"audio_short:{name}")
        segments.append(Segment(name, f0, f1, float(a0), float(a1), (float(s0), float(s1))))
    alignment = Alignment(offset_ms=float(offset_ms), drift_ppm=float(drift_ppm),
                          confidence=float(confidence), method=method, segments=tuple(segments),
                          flags=tuple(flags), details=details)
    return alignment, out_audio


def _sync_offset(analogs, analog_labels, analog_rate, env, fs, p: AlignParams, flags, details):
    """(method, offset_ms, confidence, reference envelope) from a sync channel, or None."""
    if not p.use_sync or analogs is None or analog_rate is None or np.size(analogs) == 0:
        return None
    analogs = np.asarray(analogs, dtype=float)
    labels = list(analog_labels)
    i = find_sync_channel(labels, p.sync_pulse_labels)
    if i is not None:
        off = pulse_offset_ms(analogs[i], analog_rate)
        details["sync_channel"] = labels[i]
        if off is not None:
            return "sync_pulse", off, 1.0, None
        flags.append("sync_channel_unusable")
    i = find_sync_channel(labels, p.sync_audio_labels)
    if i is not None and analog_rate >= 2 * 100:
        details["sync_channel"] = labels[i]
        ch = analogs[i]
        if np.isfinite(ch).all() and np.ptp(ch) > 0:
            ref = speech_envelope(ch, analog_rate, env_rate=min(fs, analog_rate),
                                  smooth_ms=p.envelope_smooth_ms)
            if min(fs, analog_rate) != fs:
                ref = _to_rate(ref, analog_rate, fs, int(ref.size * fs / analog_rate))
            est = estimate_offset(ref, env, fs, max_offset_ms=p.max_offset_ms)
            if est.confidence >= max(p.min_confidence, 0.5) and not est.at_limit:
                return "sync_audio", est.offset_ms, est.confidence, ref
        flags.append("sync_channel_unusable")
    return None


def _sentence_times(env, fs, sentences, ranges, p: AlignParams, offset_ms, drift_ppm, source, take):
    """Sentence speech ranges in C3D seconds, (n, 2)."""
    n = len(sentences) if sentences else None
    if ranges is not None:
        r = np.asarray(ranges, dtype=float).reshape(-1, 2)
        if n is not None and r.shape[0] != n:
            raise InputError(source, f"the manifest gives {r.shape[0]} ranges for {n} sentences",
                             take=take)
        return r
    regions = detect_speech(env, fs, vad_high=p.vad_high, vad_low=p.vad_low,
                            min_snr_db=p.min_snr_db, min_speech_s=p.min_speech_s,
                            merge_gap_s=p.merge_gap_s)
    if regions.shape[0] == 0:
        raise InputError(source, "no speech found in the WAV", take=take)
    if n is None:
        gaps = regions[1:, 0] - regions[:-1, 1]
        n = int(np.sum(gaps >= p.sentence_gap_s)) + 1
    grouped = assign_sentences(regions, n, sentence_gap_s=p.sentence_gap_s, gap_ratio=p.gap_ratio)
    if grouped is None:
        gaps = regions[1:, 0] - regions[:-1, 1]
        raise InputError(source, f"{regions.shape[0]} speech regions (pauses "
                         f"{np.round(gaps, 2).tolist()} s) cannot be matched to {n} sentences",
                         take=take)
    # audio time -> C3D time
    return grouped / (1 + drift_ppm * 1e-6) + offset_ms / 1000.0


_MOUTH_LABELS = ("LIP_UP_MID", "LIP_LO_MID", "LIP_UP_L", "LIP_UP_R", "LIP_LO_L", "LIP_LO_R",
                 "MOUTH_CORNER_L", "MOUTH_CORNER_R", "CHIN", "JAW_L", "JAW_R")


def _half_height_edges(env: np.ndarray, fs: float, start_s: float, end_s: float, *,
                       fraction: float = 0.5, reach_s: float = 0.03) -> tuple[float, float]:
    """Onset and offset of one speech region at ``fraction`` of the level next to each edge.

    The detector's hysteresis thresholds sit far below speech level, so its edges fall early on
    a rising ramp and late on a falling one. A phoneme's acoustic boundary is the middle of its
    amplitude ramp: the first (last) time the envelope reaches ``fraction`` of its peak within
    ``reach_s`` after the start (before the end), linearly interpolated.
    """
    n = env.size
    i0 = int(np.clip(round(start_s * fs), 0, n - 1))
    i1 = int(np.clip(round(end_s * fs), i0 + 1, n))
    reach = max(1, round(reach_s * fs))
    on = start_s
    level = env[i0:min(i0 + reach, i1)].max()
    above = np.flatnonzero(env[i0:i1] >= fraction * level)
    if above.size:
        j = i0 + int(above[0])
        x0, x1 = (env[j - 1], env[j]) if j > 0 else (env[j], env[j])
        frac = (fraction * level - x0) / (x1 - x0) if x1 > x0 else 1.0
        on = (j - 1 + float(np.clip(frac, 0.0, 1.0))) / fs
    off = end_s
    level = env[max(i1 - reach, i0):i1].max()
    above = np.flatnonzero(env[i0:i1] >= fraction * level)
    if above.size:
        j = i0 + int(above[-1])
        x0, x1 = (env[j], env[j + 1]) if j + 1 < n else (env[j], env[j])
        frac = (x0 - fraction * level) / (x0 - x1) if x0 > x1 else 1.0
        off = (j + float(np.clip(frac, 0.0, 1.0))) / fs
    return float(on), float(off)


def _voiceless_onset(audio: np.ndarray, rate: float, t_s: float, *, frame_s: float = 0.015,
                     low_hz: float = 900.0, max_low_share: float = 0.3) -> bool:
    """Whether the sound starting at ``t_s`` (audio seconds) is voiceless (a release or friction).

    Voiced sound (vowels, nasals, liquids, the voice bar of a voiced stop) carries most of its
    energy in F0 and F1, below ~900 Hz; a stop burst, aspiration and frication are noise above
    it. Judged on the ``frame_s`` after the onset, from 80 Hz up (below is room rumble).
    """
    i0 = max(0, round(t_s * rate))
    x = np.asarray(audio[i0:i0 + max(8, round(frame_s * rate))], dtype=float)
    if x.size < 8:
        return False
    x = (x - x.mean()) * np.hanning(x.size)
    spec = np.abs(np.fft.rfft(x, n=max(512, x.size))) ** 2
    freq = np.fft.rfftfreq(max(512, x.size), 1 / rate)
    total = spec[freq >= 80].sum()
    if total <= 0:
        return False
    return bool(spec[(freq >= 80) & (freq < low_hz)].sum() / total < max_low_share)


def _mouth_departure(face: np.ndarray, labels, rate: float,
                     rest: tuple[float, float]) -> tuple[np.ndarray, float] | None:
    """Distance (mm) of the mouth's markers from their rest pose, per frame: ``(dep (F,), noise)``.

    ``rest`` is a C3D time range with the mouth at rest (the pause next to a sentence); the rest
    pose is the markers' median there and ``noise`` the departure's spread in it. None when the
    mouth markers are missing or the range is too short.
    """
    index = {label: i for i, label in enumerate(labels)}
    cols = [index[label] for label in _MOUTH_LABELS if label in index]
    n = face.shape[0]
    r0, r1 = (int(np.clip(round(t * rate), 0, n)) for t in rest)
    if not cols or r1 - r0 < 3:
        return None
    pts = face[:, cols]
    with np.errstate(all="ignore"):
        base = np.nanmedian(pts[r0:r1], axis=0)
    if not np.isfinite(base).all():
        return None
    dep = np.sqrt(np.sum((pts - base) ** 2, axis=(1, 2)))
    return dep, float(np.nanstd(dep[r0:r1]))


def _value_at(x: np.ndarray, rate: float, t: float) -> float:
    """Linear interpolation of a per-frame series at C3D time ``t`` (NaN outside)."""
    pos = t * rate
    k = int(np.floor(pos))
    if not 0 <= k < x.size - 1:
        return float("nan")
    return float(x[k] + (pos - k) * (x[k + 1] - x[k]))


def _crossing(x: np.ndarray, rate: float, t_from: float, level: float, *, direction: int,
              reach_s: float) -> float | None:
    """First time from ``t_from`` (backwards for ``direction`` -1) where ``x`` falls to ``level``."""
    k = int(np.floor(t_from * rate))
    j = k + 1 if direction < 0 else k
    if not 0 <= j < x.size or not np.isfinite(x[j]):
        return None
    for _ in range(round(reach_s * rate)):
        j_next = j + direction
        if not 0 <= j_next < x.size or not np.isfinite(x[j_next]):
            return None
        if x[j_next] <= level:
            frac = (x[j] - level) / (x[j] - x[j_next]) if x[j] > x[j_next] else 0.0
            return float((j + direction * frac) / rate)
        j = j_next
    return None


def _refine_bounds(speech: np.ndarray, env: np.ndarray, fs: float, audio: np.ndarray,
                   audio_rate: float, face: np.ndarray | None, labels, rate: float,
                   offset_ms: float, drift_ppm: float, p: AlignParams) -> tuple[np.ndarray, list]:
    """Sentence bounds (C3D s) as the first phoneme's start and the last one's end.

    This is how the truth of a generated take defines them (``sample_corpus``: first phoneme's
    t0, last phoneme's t1, a stop's closure included), and how a phonetic segmentation would.

    - Acoustic edges at half height (:func:`_half_height_edges`): the synthesizer's (and the
      vocal tract's) amplitude ramps are centred on the phoneme boundary.
    - A sentence that opens with a voiceless release (voiceless sound, voiced within 30 ms: a
      stop's burst) began with a silent closure. The mouth moved into it: the start is where
      the mouth was ``motion_fraction`` of the way from rest to its pose at the burst.
    - A sentence whose mouth is still ``hold_fraction`` of the way from rest ``silent_tail_s``
      after the sound stopped ends in a silent phoneme (a final glottal stop): it ends where
      the mouth has gone ``1 - motion_fraction`` of the way from that held pose to rest.

    ``speech`` (n, 2) are the detector's regions in C3D seconds; returns the refined (n, 2)
    bounds and one dict of notes per sentence (what the motion changed, in ms).
    """
    k = 1 + drift_ppm * 1e-6
    off = offset_ms / 1000.0
    to_audio = lambda t: (t - off) * k  # noqa: E731
    to_c3d = lambda t: t / k + off  # noqa: E731
    out = speech.copy()
    notes = []
    for i, (s0, s1) in enumerate(speech):
        a0, a1 = _half_height_edges(env, fs, to_audio(s0), to_audio(s1), fraction=0.5)
        # a release: the sound opens voiceless and voicing follows within ~30 ms (a fricative
        # stays voiceless longer and is audible from its start)
        release = (_voiceless_onset(audio, audio_rate, to_audio(s0))
                   and not _voiceless_onset(audio, audio_rate, to_audio(s0) + 0.03))
        if release:  # the burst itself is the acoustic onset, not the louder vowel after it
            a0 = to_audio(s0)
        c0, c1 = to_c3d(a0), to_c3d(a1)
        note: dict[str, Any] = {}
        if face is not None:
            prev_end = out[i - 1, 1] if i else -np.inf
            next_start = speech[i + 1, 0] if i + 1 < len(speech) else np.inf
            if release:
                dep = _mouth_departure(face, labels, rate,
                                       (max(c0 - 0.35, prev_end + 0.15, 0.0), c0 - 0.15))
                note["release_onset"] = True
                if dep is not None:
                    x, noise = dep
                    level = p.motion_fraction * _value_at(x, rate, c0)
                    m0 = _crossing(x, rate, c0, level, direction=-1, reach_s=0.2) \
                        if level > 3 * noise else None
                    if m0 is not None and m0 < c0:
                        note["start_from_motion_ms"] = round(float(c0 - m0) * 1000, 1)
                        c0 = m0
            dep = _mouth_departure(face, labels, rate,
                                   (c1 + 0.15, min(c1 + 0.35, next_start - 0.15)))
            if dep is not None:
                # the mouth's pose at the sound's end: its most open one in the last 60 ms
                x, noise = dep
                k1 = int(np.clip(round(c1 * rate), 0, x.size - 1))
                edge = float(np.nanmax(x[max(0, k1 - round(0.06 * rate)):k1 + 1]))
                t_hold = c1 + p.silent_tail_s
                hold = _value_at(x, rate, t_hold)
                # still far from rest well after the sound stopped: a silent last phoneme holds
                # the mouth; it ends when the mouth leaves that pose for rest
                if hold > p.hold_fraction * edge and hold > 3 * noise:
                    m1 = _crossing(x, rate, t_hold, p.motion_fraction * hold, direction=+1,
                                   reach_s=0.25)
                    if m1 is not None:
                        note["end_from_motion_ms"] = round(float(m1 - c1) * 1000, 1)
                        c1 = m1
        out[i] = (c0, c1)
        notes.append(note)
    return out, notes


def cut_clips(alignment: Alignment, face: np.ndarray, head_pose: np.ndarray, status: np.ndarray,
              rate: float, audio: np.ndarray, *, params: AlignParams) -> list[SentenceClip]:
    """Per-sentence clips at the output frame rate and audio rate.

    Parameters
    ----------
    face : (F, M, 3), head_pose : (F, 4, 4), status : (F, M)
        The take at the capture rate.
    audio : (S,) ndarray
        Mono audio at ``params.audio_rate`` (as returned by :func:`align_take`).
    """
    p = params
    clips = []
    for seg in alignment.segments:
        n_out = max(1, round((seg.frame_end - seg.frame_start) / rate * p.fps))
        f = resample_motion(face, rate, p.fps, start_frame=seg.frame_start, n_out=n_out)
        t_src = seg.frame_start / rate + np.arange(n_out) / p.fps
        nearest = np.clip(np.round(t_src * rate).astype(int), 0, face.shape[0] - 1)
        st = np.asarray(status)[nearest].astype(np.uint8)
        missing = (st == _MISSING) | ~np.isfinite(face[nearest]).all(axis=2)
        f[missing] = np.nan
        hp = _resample_pose(head_pose, rate, p.fps, seg.frame_start, n_out)
        n_samples = round(n_out / p.fps * p.audio_rate)
        clip, _ = clip_audio(audio, p.audio_rate, t0_c=seg.frame_start / rate,
                             n_samples=n_samples, offset_ms=alignment.offset_ms,
                             drift_ppm=alignment.drift_ppm)
        clips.append(SentenceClip(seg.sentence, f, hp, st, clip, seg))
    return clips


def _resample_pose(head_pose: np.ndarray, rate: float, fps: float, start: int, n_out: int) -> np.ndarray:
    """Rigid poses at the output rate: translations resampled, rotations by slerp."""
    hp = np.asarray(head_pose, dtype=float)
    out = np.tile(np.eye(4), (n_out, 1, 1))
    ok = np.isfinite(hp).all(axis=(1, 2))
    t_src = start / rate + np.arange(n_out) / fps
    if ok.sum() < 2:
        if ok.any():
            out[:] = hp[np.flatnonzero(ok)[0]]
        return out
    out[:, :3, 3] = resample_motion(np.where(ok[:, None], hp[:, :3, 3], np.nan), rate, fps,
                                    start_frame=start, n_out=n_out)
    times = np.flatnonzero(ok) / rate
    rot = hp[ok, :3, :3]
    u, _, vt = np.linalg.svd(rot)  # re-orthonormalise filtered rotations
    rot = u @ vt
    rot[np.linalg.det(rot) < 0] *= -1
    slerp = Slerp(times, Rotation.from_matrix(rot))
    out[:, :3, :3] = slerp(np.clip(t_src, times[0], times[-1])).as_matrix()
    return out


# --------------------------------------------------------------------------------------------
# Engine entry point

def run_item(ctx: Any) -> dict[str, Any]:
    """Align one take: read raw.npz and clean.npz, write alignment.json and per-sentence clips."""
    import soundfile as sf

    from pipeline.formats.artifacts import atomic_path, load_npz, save_json, save_npz

    params = AlignParams.from_dict(ctx.params)
    take = ctx.take or {}
    take_id = take.get("id")
    raw, raw_meta = load_npz(Path(ctx.inputs["raw"]) / "raw.npz")
    clean, clean_meta = load_npz(Path(ctx.inputs["clean"]) / "clean.npz")
    wav = str(take.get("wav") or raw_meta.get("wav") or "audio")
    labels = list(clean_meta.get("labels") or raw_meta.get("labels") or [])
    rate = float(clean_meta.get("rate") or raw_meta["rate"])
    face = clean["face"]
    head_pose = clean["head_pose"]
    status = clean["status"]
    audio = raw.get("audio")
    if audio is None or np.size(audio) == 0 or not raw_meta.get("audio_rate"):
        raise InputError(wav, "no audio: the WAV is missing or unreadable", take=take_id)
    timecode = None
    if raw_meta.get("timecode_s") is not None and raw_meta.get("audio_timecode_s") is not None:
        timecode = (float(raw_meta["audio_timecode_s"]) - float(raw_meta["timecode_s"])) * 1000
    analogs = raw.get("analogs")
    alignment, out_audio = align_take(
        face, head_pose, status, labels, rate, audio, float(raw_meta["audio_rate"]),
        sentences=list(take.get("sentences") or []) or None, params=params, analogs=analogs,
        analog_labels=tuple(raw_meta.get("analog_labels") or ()),
        analog_rate=raw_meta.get("analog_rate"), ranges=take.get("ranges"),
        manual_offset_ms=take.get("offset_ms"), timecode_offset_ms=timecode, source=wav,
        take=take_id)
    clips = cut_clips(alignment, face, head_pose, status, rate, out_audio, params=params)
    neutral = clean_meta.get("neutral_frame")
    neutral = int(neutral) if neutral is not None else 0
    if not 0 <= neutral < face.shape[0]:
        raise StageError("align", ctx.item, f"neutral_frame {neutral} outside the take")
    neutral_face = np.asarray(face[neutral], dtype=float)
    out = Path(ctx.out_dir)
    for clip in clips:
        seg = clip.segment
        save_npz(out / f"{clip.sentence}.npz", {
            "fps": params.fps, "labels": labels, "sentence": clip.sentence, "take": take_id,
            "frame_range": [seg.frame_start, seg.frame_end],
            "audio_range_s": [seg.audio_start_s, seg.audio_end_s],
            "n_frames": int(clip.face.shape[0]), "audio_rate": params.audio_rate,
        }, face=clip.face, head_pose=clip.head_pose, status=clip.status, neutral_face=neutral_face)
        with atomic_path(out / f"{clip.sentence}.wav") as tmp:
            sf.write(tmp, np.clip(clip.audio, -1.0, 1.0), params.audio_rate, subtype="PCM_16",
                     format="WAV")
    record = alignment.to_dict()
    record.update(take=take_id, rate=rate, fps=params.fps, audio_rate=params.audio_rate)
    save_json(out / "alignment.json", record)
    return {"offset_ms": record["offset_ms"], "drift_ppm": record["drift_ppm"],
            "confidence": record["confidence"], "method": alignment.method,
            "sentences": len(clips), "flags": list(alignment.flags)}
