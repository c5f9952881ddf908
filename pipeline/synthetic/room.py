"""Real gated speech made into a room recording with known speech regions.

A gated recording (pauses are digital silence, as in ``../shared/data/speech``) holds its own
truth: each stretch of non-zero samples is a speech region, from the first phone's start to the
last one's end (:func:`gate_regions`). :func:`room_take` fills it with what a room adds, so a
speech detector can be scored against that truth: room noise under everything (pink and brown
noise and a mains hum, :func:`room_noise`), breaths before some onsets (band-passed noise,
weaker and longer than a fricative, not followed by voicing within their own length) and clicks
(a few ms) in the pauses.

Shapes: ``audio (S,)`` mono float64 at ``rate``; regions ``(R, 2)`` [start, end) seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

__all__ = ["RoomTake", "edge_hf_share", "gate_regions", "phone_edges", "room_noise", "room_take"]

# Paul Kellet's pink-noise filter (1/f within 0.05 dB over the audio band)
_PINK_B = (0.049922035, -0.095993537, 0.050612699, -0.004408786)
_PINK_A = (1.0, -2.494956002, 2.017265875, -0.522189400)


@dataclass(frozen=True)
class RoomTake:
    """A gated recording with room sound added, and where its speech, breaths and clicks are.

    Attributes
    ----------
    audio : (S,) ndarray
        The recording plus noise, breaths and clicks.
    rate : float
    regions : (R, 2) ndarray
        The speech regions (the gate's), seconds.
    phones : (R, 2) ndarray
        The same regions from their first phone's start to their last one's end
        (:func:`phone_edges`).
    breaths, clicks : (K, 2) ndarray
        Where the breaths and clicks were put, seconds.
    noise_dbfs : float
        RMS of the room noise (hum included), dBFS.
    """

    audio: np.ndarray
    rate: float
    regions: np.ndarray
    phones: np.ndarray
    breaths: np.ndarray
    clicks: np.ndarray
    noise_dbfs: float


def gate_regions(audio: np.ndarray, rate: float, *, min_silence_s: float = 0.00125,
                 min_peak_db: float = -30.0) -> np.ndarray:
    """Speech regions of a gated recording: its stretches of non-zero samples.

    Stretches are split by runs of exact zeros at least ``min_silence_s`` long (shorter ones are
    zero crossings). A closed gate still lets through isolated blips tens of dB below the speech
    (in the development set: 1-20 ms, peaks under -54 dBFS); stretches whose peak is more than
    ``-min_peak_db`` dB under the recording's peak are not speech.

    Returns
    -------
    (R, 2) ndarray of [start, end) seconds.
    """
    x = np.asarray(audio, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"audio: expected (S,), got {x.shape}")
    zero = np.concatenate([[False], x == 0, [False]])
    edges = np.diff(zero.astype(np.int8))
    z0, z1 = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    long_ = (z1 - z0) >= max(1, round(min_silence_s * rate))
    starts = np.concatenate([[0], z1[long_]])
    ends = np.concatenate([z0[long_], [x.size]])
    keep = ends > starts
    starts, ends = starts[keep], ends[keep]
    if starts.size == 0:
        return np.zeros((0, 2))
    level = np.abs(x).max() * 10 ** (min_peak_db / 20)
    loud = np.array([np.abs(x[a:b]).max() >= level for a, b in zip(starts, ends, strict=True)])
    return np.stack([starts[loud], ends[loud]], axis=1) / rate


def phone_edges(audio: np.ndarray, rate: float, regions: np.ndarray, *, below_peak_db: float = 45.0,
                frame_s: float = 0.005) -> np.ndarray:
    """Each gated region narrowed to its phones: where its sound is within ``below_peak_db`` of
    its loudest frame.

    A gate does not open exactly at the first phone: in the development set it opens on room
    sound at -75..-85 dBFS (mostly below 80 Hz) up to 300 ms before the first phone rises out of
    it by 20-30 dB, and closes as late after the last. The phones' edges are where the level
    (above 80 Hz, ``frame_s`` frames) first and last comes within ``below_peak_db`` of the
    region's peak (50 dB: -65 dBFS for speech peaking at -15 dBFS, between that room sound and a
    fricative's first 20 ms).

    Returns
    -------
    (R, 2) ndarray of [start, end) seconds, inside ``regions``.
    """
    x = np.asarray(audio, dtype=float)
    if rate / 2 > 100:
        x = signal.sosfiltfilt(signal.butter(4, 80.0, "highpass", fs=rate, output="sos"), x)
    n = max(1, round(frame_s * rate))
    out = np.array(regions, dtype=float).reshape(-1, 2)
    for k, (t0, t1) in enumerate(out):
        a, b = round(t0 * rate), round(t1 * rate)
        m = (b - a) // n
        if m < 1:
            continue
        db = 10 * np.log10(np.mean(x[a:a + m * n].reshape(m, n) ** 2, axis=1) + 1e-20)
        loud = np.flatnonzero(db >= db.max() - below_peak_db)
        out[k] = (a + loud[0] * n) / rate, min(b, a + (loud[-1] + 1) * n) / rate
    return out


def edge_hf_share(audio: np.ndarray, rate: float, regions: np.ndarray, *, window_s: float = 0.04,
                  split_hz: float = 4000.0) -> np.ndarray:
    """Share of each region's energy above ``split_hz`` in its first and last ``window_s``.

    A share above about 0.3 marks a voiceless fricative (/s/, /sh/, Mandarin /x/, /c/, /q/ ...)
    at that edge; vowels, nasals and stops' closures stay under 0.15.

    Returns
    -------
    (R, 2) ndarray: (start share, end share); NaN where the band is above Nyquist.
    """
    x = np.asarray(audio, dtype=float)
    out = np.full((len(regions), 2), np.nan)
    if split_hz >= rate / 2:
        return out
    n = max(16, round(window_s * rate))
    freq = np.fft.rfftfreq(n, 1 / rate)
    for k, (t0, t1) in enumerate(np.asarray(regions, dtype=float)):
        a, b = round(t0 * rate), round(t1 * rate)
        for j, seg in enumerate((x[a:a + n], x[max(b - n, 0):b])):
            if seg.size < n:
                continue
            power = np.abs(np.fft.rfft((seg - seg.mean()) * np.hanning(n))) ** 2
            total = power[freq >= 80].sum()
            out[k, j] = power[freq >= split_hz].sum() / total if total > 0 else np.nan
    return out


def room_noise(n: int, rate: float, *, level_dbfs: float, rng: np.random.Generator,
               hum_hz: float = 50.0, hum_db: float = -6.0) -> np.ndarray:
    """Room noise: pink and brown noise of equal power plus a mains hum, at ``level_dbfs`` RMS.

    The hum (``hum_hz`` and its 2nd and 3rd harmonics) is ``hum_db`` under the noise.
    """
    white = rng.standard_normal((2, n))
    pink = signal.lfilter(_PINK_B, _PINK_A, white[0])
    # brown: integrated white noise, leaky below 20 Hz so that it does not wander off
    brown = signal.lfilter([1.0], [1.0, -np.exp(-2 * np.pi * 20.0 / rate)], white[1])
    t = np.arange(n) / rate
    hum = np.sum([a * np.sin(2 * np.pi * k * hum_hz * t + rng.uniform(0, 2 * np.pi))
                  for k, a in ((1, 1.0), (2, 0.5), (3, 0.3))], axis=0)
    # pink and brown at RMS 1 each (together sqrt 2), the hum hum_db under them
    parts = [_at_rms(pink, 1.0), _at_rms(brown, 1.0), _at_rms(hum, np.sqrt(2) * 10 ** (hum_db / 20))]
    return _at_rms(np.sum(parts, axis=0), 10 ** (level_dbfs / 20))


def _at_rms(x: np.ndarray, rms: float) -> np.ndarray:
    now = float(np.sqrt(np.mean(x * x)))
    return x * (rms / now) if now > 0 else x


def room_take(audio: np.ndarray, rate: float, *, rng: np.random.Generator,
              noise_dbfs: float = -55.0, breath_db: float = -40.0, breath_share: float = 0.5,
              clicks: int = 10, click_db: float = -20.0) -> RoomTake:
    """A gated recording with room noise, breaths and clicks added (:class:`RoomTake`).

    Parameters
    ----------
    audio : (S,) ndarray
        A gated recording (:func:`gate_regions` finds its speech).
    noise_dbfs : float
        Room noise RMS (:func:`room_noise`).
    breath_db : float
        A breath's peak amplitude relative to the recording's peak: band-passed noise
        (300-3000 Hz), 250-500 ms long, ending 150-400 ms before an onset; put before
        ``breath_share`` of the onsets whose pause has room for one.
    clicks : int
        How many clicks (1-4 ms decaying broadband bursts, peak ``click_db`` under the
        recording's peak) to put in the middle of the longest pauses.
    """
    x = np.asarray(audio, dtype=float)
    regions = gate_regions(x, rate)
    peak = float(np.abs(x).max())
    out = x + room_noise(x.size, rate, level_dbfs=noise_dbfs, rng=rng)
    sos = signal.butter(4, [300.0, min(3000.0, 0.45 * rate)], "bandpass", fs=rate, output="sos")
    phones = phone_edges(x, rate, regions)
    breaths = []
    prev_end = 0.0
    for t0, t1 in phones:
        dur, gap = rng.uniform(0.25, 0.5), rng.uniform(0.15, 0.4)
        room = t0 - prev_end - 0.1
        if dur + gap > room:    # a shorter breath closer to the onset, if that fits
            dur, gap = 0.25, 0.15
        b0 = t0 - gap - dur
        if b0 > prev_end + 0.1 and rng.uniform() < breath_share:
            n = round(dur * rate)
            shape = np.sin(np.pi * np.linspace(0, 1, n)) ** 1.5   # swells and fades
            noise = signal.sosfilt(sos, rng.standard_normal(n + 2000))[2000:]
            burst = shape * noise / np.abs(noise).max() * peak * 10 ** (breath_db / 20)
            i = round(b0 * rate)
            out[i:i + n] += burst
            breaths.append((b0, b0 + dur))
        prev_end = t1
    pauses = [(phones[k, 1], phones[k + 1, 0]) for k in range(len(phones) - 1)]
    pauses.sort(key=lambda p: p[0] - p[1])  # longest first
    placed = []
    for p0, p1 in pauses[:clicks]:
        mid = 0.5 * (p0 + p1)
        if any(b0 - 0.05 < mid < b1 + 0.05 for b0, b1 in breaths):
            mid = p0 + 0.25 * (p1 - p0)
        n = round(rng.uniform(0.001, 0.004) * rate)
        burst = rng.standard_normal(n) * np.exp(-np.arange(n) / (0.3 * n))
        burst *= peak * 10 ** (click_db / 20) / np.abs(burst).max()
        i = round(mid * rate)
        out[i:i + n] += burst
        placed.append((mid, mid + n / rate))
    return RoomTake(audio=out, rate=float(rate), regions=regions, phones=phones,
                    breaths=np.asarray(breaths, dtype=float).reshape(-1, 2),
                    clicks=np.asarray(sorted(placed), dtype=float).reshape(-1, 2),
                    noise_dbfs=float(noise_dbfs))
