"""Speech activity of a recording: band levels over their noise floors, and voicing.

The speech envelope of :mod:`pipeline.mocap.sync` (80-4000 Hz) is made for correlating with the
mouth; it misses voiceless fricatives (/s/, /sh/, /f/, Mandarin /x/, /c/, /q/ ...), whose energy
sits at 4-8 kHz, and a breath or a click raises it as much as a weak phone. Speech activity is
what the speech detector and the sentence bounds read instead:

- each band (default 80-900, 900-4000, 4000-8000 Hz) has its own level in dB above its own
  noise floor (a low percentile over the take: room noise is loud in the low band and faint in
  the high one, a fricative the other way round), and the activity is the best band's;
- voicing: periodicity at a speaking pitch (2.5-12.5 ms) in the low band for at least 40 ms,
  with the low band well above its floor. A breath (broadband noise) and a click (a few ms) have none, so a region
  without voicing is not speech.

A band that does not fit under the recording's Nyquist frequency is left out (a recording at
8 kHz has no 4-8 kHz band; its activity is that of the bands it has).

Shapes: ``audio (S,)`` mono at ``rate``; levels ``(N,)`` and ``(B, N)`` at ``fs``, sample ``n``
at audio time ``n / fs``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, signal

__all__ = ["BANDS_HZ", "SpeechActivity", "speech_activity"]

BANDS_HZ: tuple[tuple[float, float], ...] = ((80.0, 900.0), (900.0, 4000.0), (4000.0, 8000.0))

_MIN_BAND_OCTAVES = 0.5      # a band narrower than this under Nyquist is left out
_PITCH_LAGS_S = (0.0025, 0.0125)   # 80-400 Hz
_VOICING_FRAME_S = 0.03
_VOICING_HOP_S = 0.005


@dataclass(frozen=True)
class SpeechActivity:
    """A recording's speech activity at ``fs`` (audio time).

    Attributes
    ----------
    level_db : (N,) ndarray
        The activity: the loudest band's level in dB above that band's noise floor (0 in the
        room's noise).
    band_db : (B, N) ndarray
        Each band's level, dB above its own floor.
    voiced : (N,) bool ndarray
        Periodic at a speaking pitch, and the low band at least ``voiced_db`` above its floor.
    fs : float
        Sample rate of the arrays (Hz).
    bands_hz : tuple of (low, high)
        The bands present, in the rows' order.
    """

    level_db: np.ndarray
    band_db: np.ndarray
    voiced: np.ndarray
    fs: float
    bands_hz: tuple[tuple[float, float], ...]


def speech_activity(audio: np.ndarray, rate: float, *, fs: float = 1000.0,
                    bands_hz: Sequence[tuple[float, float]] = BANDS_HZ, smooth_ms: float = 4.0,
                    floor_percentile: float = 5.0, voiced_db: float = 15.0,
                    periodicity: float = 0.7, min_voiced_s: float = 0.04) -> SpeechActivity:
    """Band levels over their noise floors, and voicing, of a mono recording.

    Parameters
    ----------
    audio : (S,) ndarray
        Mono samples at ``rate`` Hz.
    fs : float
        Rate of the output arrays (Hz), at most ``rate``.
    bands_hz : sequence of (low, high)
        Bands in Hz. A band's high edge is capped at 0.95 of the Nyquist frequency; a band left
        narrower than half an octave is dropped. The first band is the voicing band.
    smooth_ms : float
        Standard deviation of the Gaussian smoothing of each band's power.
    floor_percentile : float
        The noise floor of a band: this percentile of its power over the recording (the take's
        pauses must cover more than this share of it).
    voiced_db : float
        Voicing also needs the first band this far above its floor (a periodic hum is part of
        the floor).
    periodicity : float
        Minimum normalised autocorrelation at a pitch lag (2.5-12.5 ms) for voicing (voiced
        speech: 0.9-1 in most frames; a breath's band-passed noise reaches 0.5-0.8 by chance).
    min_voiced_s : float
        Voicing lasts at least this long (shorter runs are chance; a syllable's vowel is longer).

    Returns
    -------
    SpeechActivity

    Raises
    ------
    ValueError
        If ``audio`` is not 1-D, the rates do not fit, or no band fits under Nyquist.
    """
    x = np.asarray(audio, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"audio: expected (S,), got {x.shape}")
    if rate <= 0 or fs <= 0 or fs > rate:
        raise ValueError(f"rate, fs: expected 0 < fs <= rate, got {fs}, {rate}")
    bands = _usable_bands(bands_hz, rate)
    if not bands:
        raise ValueError(f"bands_hz: none of {list(bands_hz)} fits under Nyquist ({rate / 2} Hz)")
    n_out = math.floor(x.size * fs / rate)
    at = np.minimum(np.round(np.arange(n_out) * rate / fs).astype(int), max(x.size - 1, 0))
    x = x - x.mean() if x.size else x
    band_db = np.zeros((len(bands), n_out))
    low_band = x
    for b, (lo, hi) in enumerate(bands):
        y = _bandpass(x, rate, lo, hi)
        if b == 0:
            low_band = y
        # mean power over each output sample's span, then the Gaussian at the output rate
        power = ndimage.uniform_filter1d(y * y, max(1, round(rate / fs)), mode="nearest")[at]
        power = ndimage.gaussian_filter1d(power, smooth_ms * fs / 1000.0, mode="nearest")
        floor = max(float(np.percentile(power, floor_percentile)) if n_out else 0.0, 1e-20)
        band_db[b] = 10.0 * np.log10(np.maximum(power, 1e-20) / floor)
    level = band_db.max(axis=0) if n_out else np.zeros(0)
    periodic = _periodicity(low_band, rate, n_out, fs) >= periodicity
    voiced = periodic & (band_db[0] >= voiced_db)
    run = round(min_voiced_s * fs)
    if run > 1 and voiced.size:
        voiced = ndimage.binary_opening(voiced, structure=np.ones(run, bool))
    return SpeechActivity(level_db=level, band_db=band_db, voiced=voiced, fs=float(fs), bands_hz=bands)


def _usable_bands(bands_hz: Sequence[tuple[float, float]], rate: float) -> tuple[tuple[float, float], ...]:
    top = 0.95 * rate / 2
    out = []
    for lo, hi in bands_hz:
        if not 0 < lo < hi:
            raise ValueError(f"bands_hz: expected 0 < low < high, got ({lo}, {hi})")
        hi = min(float(hi), top)
        if hi > lo * 2 ** _MIN_BAND_OCTAVES:
            out.append((float(lo), hi))
    return tuple(out)


def _bandpass(x: np.ndarray, rate: float, lo: float, hi: float) -> np.ndarray:
    if x.size < 64:
        return x
    sos = signal.butter(4, [lo, hi], "bandpass", fs=rate, output="sos")
    return signal.sosfiltfilt(sos, x)


def _periodicity(x: np.ndarray, rate: float, n_out: int, fs: float) -> np.ndarray:
    """Normalised autocorrelation peak at a pitch lag, per output sample (frames every 5 ms)."""
    frame = round(_VOICING_FRAME_S * rate)
    hop = max(1, round(_VOICING_HOP_S * rate))
    lag0, lag1 = (round(s * rate) for s in _PITCH_LAGS_S)
    if x.size < frame or n_out == 0:
        return np.zeros(n_out)
    frames = np.lib.stride_tricks.sliding_window_view(x, frame)[::hop]
    frames = (frames - frames.mean(axis=1, keepdims=True)) * np.hanning(frame)
    nfft = 1 << math.ceil(math.log2(2 * frame))
    ac = np.fft.irfft(np.abs(np.fft.rfft(frames, nfft, axis=1)) ** 2, nfft, axis=1)[:, :lag1 + 1]
    # the window's own taper lowers long lags: divide it out (the autocorrelation of the window)
    w_ac = np.correlate(np.hanning(frame), np.hanning(frame), "full")[frame - 1:frame + lag1]
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (ac / np.maximum(ac[:, :1], 1e-30)) * (w_ac[0] / w_ac)
    peak = np.nan_to_num(r[:, lag0:lag1 + 1]).max(axis=1)
    centres = (np.arange(peak.size) * hop + frame / 2) / rate
    idx = np.clip(np.searchsorted(centres, np.arange(n_out) / fs), 0, peak.size - 1)
    return peak[idx]
