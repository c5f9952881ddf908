"""The offset from what a lab records for synchronisation: timecode, a clap or slate, a sync channel.

:func:`external_offset` is what :func:`pipeline.mocap.alignment.align_take` asks after a manual
offset and before the data correlation (:mod:`pipeline.mocap.sync`); the first source that
answers, in this order, gives the offset:

1. **timecode** (:func:`timecode_offset`): the C3D's first frame and the WAV's first sample as
   times of day (the C3D's TIMECODE group and the WAV's Broadcast Wave ``bext`` TimeReference,
   read by ingest into ``RawTake.c3d_timecode_s`` and ``wav_timecode_s``);
2. **clap** (:func:`clap_offset`): one sharp broadband transient in the audio (:func:`audio_claps`)
   and one marker's sudden stop after a fast approach (:func:`motion_claps`: hands clapping, a
   slate's stick closing), both in the first or last seconds of their recordings;
3. **sync_pulse** / **sync_audio** (:func:`sync_channel_offset`): an analog channel of the C3D
   holding the audio recorder's start pulse or the sound itself.

A source that is absent falls through quietly (a note in ``details``); one that is present but
inconsistent (timecodes hours apart or of another rate, two claps) falls through with a flag or a
note, never with a wrong offset.

Sign convention (the pipeline's, :mod:`pipeline.mocap.sync`): ``offset_ms`` is positive when the
audio starts later than the motion; an event at C3D time ``t_c`` is at audio time
``t_a = (t_c - offset_ms / 1000) * (1 + drift_ppm * 1e-6)``. A WAV whose first sample was recorded
100 ms after the capture's first frame has ``offset_ms = +100``, and the sound made at C3D time
1.000 s is at 0.900 s in the WAV. So offset = WAV start - C3D start, and for a clap heard at
``t_a`` and seen at ``t_c``, offset = ``t_c - t_a``.

Shapes: ``markers (F, M, 3)`` mm in capture space at ``rate``, ``audio (S,)`` mono at
``audio_rate``, ``envelope (N,)`` at the analysis rate ``fs``, ``analogs (A, N)``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import ndimage, signal

from pipeline.artifacts import RawTake
from pipeline.mocap.resample import resample_signal
from pipeline.mocap.sync import estimate_offset, speech_envelope

if TYPE_CHECKING:
    from pipeline.mocap.alignment import AlignParams

__all__ = [
    "SOURCE_METHODS",
    "TIMECODE_IMPLAUSIBLE",
    "TIMECODE_INCONSISTENT",
    "Clap",
    "SourceOffset",
    "SyncSources",
    "audio_claps",
    "clap_offset",
    "external_offset",
    "find_sync_channel",
    "motion_claps",
    "pulse_offset_ms",
    "sync_channel_offset",
    "timecode_offset",
]

SOURCE_METHODS = frozenset({"timecode", "clap", "sync_pulse", "sync_audio"})
TIMECODE_INCONSISTENT = "timecode_inconsistent"   # a reader's note: rate mismatch, unknown layout
TIMECODE_IMPLAUSIBLE = "timecode_implausible"     # negative, too far apart, or no overlap
_DAY_S = 86400.0

# a clap in the audio: 1 ms blocks; the rise to the peak within _RISE_MS from _RISE_DB below it;
# _QUIET_DB below the peak over the _QUIET_MS before; _DECAY_DB down 50-100 ms after; at least
# _HF_SHARE of the power above 2 kHz at the peak (broadband); about as loud as the loudest speech
_RISE_MS, _RISE_DB = 5, 20.0
_QUIET_MS, _QUIET_DB = 200, 25.0
_DECAY_DB = 15.0
_HF_SHARE = 0.25
_LOUD_DB = 10.0                 # a clap is within this of the recording's 99th percentile level, or louder
_MERGE_S = 0.05                  # candidates closer than this are one event (two hands, echoes)


@dataclass(frozen=True)
class SourceOffset:
    """An offset from one source.

    Attributes
    ----------
    method : str
        one of :data:`SOURCE_METHODS`.
    offset_ms : float
        positive when the audio starts later than the motion.
    confidence : float
        1 for timecode, clap and sync pulse; the correlation's Pearson r for sync_audio.
    reference : (N,) ndarray or None
        sync_audio only: the analog channel's envelope in C3D time at the analysis rate, what
        the drift is measured against.
    """

    method: str
    offset_ms: float
    confidence: float
    reference: np.ndarray | None = None


@dataclass(frozen=True)
class SyncSources:
    """:func:`external_offset`'s answer: the offset (None: fall through to the data correlation),
    the flags for QA and the notes for ``alignment.json`` details."""

    offset: SourceOffset | None
    flags: tuple[str, ...] = ()
    details: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Clap:
    """One clap or slate event: its time (s, in its recording's own time) and what found it
    (``"audio"`` or a marker label)."""

    time_s: float
    source: str


def external_offset(raw: RawTake, audio: np.ndarray, audio_rate: float, envelope: np.ndarray, fs: float,
                    params: AlignParams) -> SyncSources:
    """The offset from timecode, else a clap, else a sync channel; None when none of them answers.

    Parameters
    ----------
    raw : RawTake
        ``markers (F, M, 3)`` at ``rate`` (searched for the clap's marker), the timecodes
        ingest read, ``analogs (A, N)`` at ``analog_rate`` (searched for a sync channel).
    audio : (S,) ndarray
        the WAV, mono, at ``audio_rate``.
    envelope : (N,) ndarray
        the speech envelope at ``fs`` (audio time), for a sync audio channel's correlation.
    params : AlignParams
        ``use_timecode``, ``max_timecode_gap_s``, ``use_clap``, ``clap_*``, ``use_sync`` and the
        sync channel settings.

    Returns
    -------
    SyncSources
    """
    flags: list[str] = []
    details: dict[str, Any] = {}
    take_s = raw.frames / raw.rate if raw.rate else 0.0
    audio_s = np.size(audio) / audio_rate if audio_rate else 0.0
    steps = []
    if params.use_timecode:
        steps.append(lambda: timecode_offset(raw.c3d_timecode_s, raw.wav_timecode_s, take_s=take_s,
                                             audio_s=audio_s, notes=raw.timecode_notes,
                                             max_gap_s=params.max_timecode_gap_s))
    if params.use_clap:
        steps.append(lambda: clap_offset(raw.markers, raw.labels, raw.rate, audio, audio_rate, params))
    if params.use_sync:
        steps.append(lambda: sync_channel_offset(raw, envelope, fs, params))
    for step in steps:
        found = step()
        flags += found.flags
        details.update(found.details)
        if found.offset is not None:
            return SyncSources(found.offset, tuple(flags), details)
    return SyncSources(None, tuple(flags), details)


# --------------------------------------------------------------------------------------------
# timecode

def timecode_offset(c3d_start_s: float | None, wav_start_s: float | None, *, take_s: float, audio_s: float,
                    notes: tuple[str, ...] | list[str] = (), max_gap_s: float = 3600.0) -> SyncSources:
    """``offset = WAV start - C3D start`` from the two recordings' times of day.

    Parameters
    ----------
    c3d_start_s, wav_start_s : float or None
        the C3D's first frame and the WAV's first sample, seconds since midnight.
    take_s, audio_s : float
        the two recordings' durations: an offset with which they do not overlap is implausible.
    notes : sequence of str
        what the readers found wrong with either timecode (a rate mismatch): a flag, no offset.
    max_gap_s : float
        starts further apart are implausible.

    Returns
    -------
    SyncSources
        method ``"timecode"``, confidence 1; None (no flag) when one or both are absent;
        None with :data:`TIMECODE_INCONSISTENT` or :data:`TIMECODE_IMPLAUSIBLE` otherwise.
        A take that crosses midnight is unwrapped (23:59:59 and 00:00:01 are 2 s apart).
    """
    if c3d_start_s is None and wav_start_s is None:
        return SyncSources(None)
    if c3d_start_s is None or wav_start_s is None:
        side = "C3D (TIMECODE group)" if wav_start_s is None else "WAV (bext TimeReference)"
        return SyncSources(None, details={"timecode": f"only the {side} carries a timecode: not used"})
    info: dict[str, Any] = {"c3d_start": _clock(c3d_start_s), "wav_start": _clock(wav_start_s)}
    if notes:
        return SyncSources(None, (TIMECODE_INCONSISTENT,), {"timecode": {**info, "notes": list(notes)}})
    if not (math.isfinite(c3d_start_s) and math.isfinite(wav_start_s)) or min(c3d_start_s, wav_start_s) < 0:
        return SyncSources(None, (TIMECODE_IMPLAUSIBLE,),
                           {"timecode": {**info, "reason": "a negative or non-finite start time"}})
    gap = (wav_start_s - c3d_start_s + _DAY_S / 2) % _DAY_S - _DAY_S / 2   # across midnight
    if abs(gap) > max_gap_s:
        return SyncSources(None, (TIMECODE_IMPLAUSIBLE,),
                           {"timecode": {**info, "reason": f"the starts are {abs(gap):.1f} s apart "
                                                            f"(more than {max_gap_s:g} s)"}})
    if gap >= take_s or gap + audio_s <= 0:
        return SyncSources(None, (TIMECODE_IMPLAUSIBLE,),
                           {"timecode": {**info, "reason": f"with the WAV {gap:+.3f} s from the C3D the "
                                                            "two recordings do not overlap"}})
    return SyncSources(SourceOffset("timecode", gap * 1000.0, 1.0), details={"timecode": info})


def _clock(seconds: float) -> str:
    if not math.isfinite(seconds) or seconds < 0:
        return str(seconds)
    h, rest = divmod(seconds, 3600.0)
    m, s = divmod(rest, 60.0)
    return f"{int(h):02d}:{int(m):02d}:{s:06.3f}"


# --------------------------------------------------------------------------------------------
# clap or slate

def clap_offset(markers: np.ndarray, labels: tuple[str, ...] | list[str], rate: float, audio: np.ndarray,
                audio_rate: float, params: AlignParams) -> SyncSources:
    """``offset = t_c - t_a`` of a clap seen at C3D time ``t_c`` and heard at audio time ``t_a``.

    Used only when both sides are unambiguous: exactly one transient in the audio
    (:func:`audio_claps`) and one marker event (:func:`motion_claps`) in the first or last
    ``params.clap_search_s`` seconds; otherwise None with a note in ``details["clap"]``.
    ``params.clap_labels`` (empty: every marker) names the markers searched.
    """
    labels = list(labels)
    chosen = [i for i, label in enumerate(labels) if not params.clap_labels or label in params.clap_labels]
    heard = audio_claps(audio, audio_rate, search_s=params.clap_search_s, min_snr_db=params.clap_min_snr_db)
    seen = motion_claps(np.asarray(markers, dtype=float)[:, chosen], [labels[i] for i in chosen], rate,
                        search_s=params.clap_search_s, min_speed_mm_s=params.clap_min_speed_mm_s,
                        speed_ratio=params.clap_speed_ratio)
    if len(heard) != 1 or len(seen) != 1:
        def count(events: list[Clap], where: str) -> str:
            if not events:
                return f"none in the {where}"
            return f"{len(events)} in the {where} at " + ", ".join(f"{e.time_s:.3f} s" for e in events)
        note = f"clap: {count(heard, 'audio')}, {count(seen, 'motion')}"
        if heard or seen:
            note += "; one clear clap on each side is needed"
        return SyncSources(None, details={"clap": note})
    a, c = heard[0], seen[0]
    return SyncSources(SourceOffset("clap", (c.time_s - a.time_s) * 1000.0, 1.0),
                       details={"clap": {"audio_s": round(a.time_s, 5), "c3d_s": round(c.time_s, 5),
                                         "marker": c.source}})


def audio_claps(audio: np.ndarray, rate: float, *, search_s: float = 5.0, min_snr_db: float = 30.0) -> list[Clap]:
    """Clap-like transients in the first and last ``search_s`` seconds of a recording.

    A clap is a sharp broadband transient: in 1 ms blocks its level rises by 20 dB within 5 ms
    to a peak at least ``min_snr_db`` above the recording's floor (its 20th percentile, digital
    silence left out) and no more than 10 dB below its 99th percentile; the 200 ms before (at least
    20 ms of them: the recording may start just before) are 25 dB quieter; 50-100 ms later it
    has decayed by 15 dB; at the peak a quarter of the power is above 2 kHz. Speech does not do
    all of that: vowels rise slowly and last, a gated onset lasts, a plosive burst is weaker than
    the vowels and followed by one, a fricative is long.

    Parameters
    ----------
    audio : (S,) ndarray
        mono samples.
    rate : float
        Hz; at least 8 kHz for the band above 2 kHz.

    Returns
    -------
    list of Clap
        onset times (s from the first sample: where the transient's amplitude first reaches
        half its peak, sub-millisecond), in time order; candidates within 50 ms are one.
    """
    x = np.asarray(audio, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"audio: expected (S,), got {x.shape}")
    block = round(rate / 1000.0)
    n = x.size // block if block else 0
    if rate < 8000 or n < 2 * (_QUIET_MS + 100):
        return []
    x = x - x.mean()
    hf = signal.sosfiltfilt(signal.butter(4, 2000.0, "highpass", fs=rate, output="sos"), x)
    power = np.mean(x[: n * block].reshape(n, block) ** 2, axis=1)
    power_hf = np.mean(hf[: n * block].reshape(n, block) ** 2, axis=1)
    if not np.any(power > 0):
        return []
    level = 10 * np.log10(power + 1e-20)
    floor = float(np.percentile(level[power > 0], 20))
    loud = float(np.percentile(level, 99))
    search = max(1, int(search_s * 1000))
    window = np.zeros(n, bool)
    window[:search] = window[-search:] = True
    peaks = np.flatnonzero(window & (level >= max(floor + min_snr_db, loud - _LOUD_DB))
                           & (level == ndimage.maximum_filter1d(level, 41)))
    found: list[Clap] = []
    for i in peaks.tolist():
        top = level[i]
        lo = max(i - _RISE_MS, 0)
        before = np.flatnonzero(level[lo:i] <= top - _RISE_DB)
        if before.size == 0:
            continue                                  # no sharp rise
        onset = lo + int(before[-1]) + 1
        pre = level[max(onset - _QUIET_MS, 0):max(onset - 5, 0)]
        post = level[i + 50:i + 100]
        near = slice(max(i - 5, 0), i + 6)
        if (pre.size < 20 or pre.max() > top - _QUIET_DB or post.size < 50
                or post.mean() > top - _DECAY_DB or power_hf[near].sum() < _HF_SHARE * power[near].sum()):
            continue
        time_s = _half_amplitude_onset(hf, rate, (onset - 2) * block, (i + 1) * block)
        if found and time_s - found[-1].time_s < _MERGE_S:
            continue
        found.append(Clap(time_s, "audio"))
    return found


def _half_amplitude_onset(x: np.ndarray, rate: float, start: int, stop: int) -> float:
    """Time (s) where ``|x|``, smoothed over 0.25 ms, first reaches half its peak in [start, stop)."""
    start = max(start, 0)
    width = max(1, round(rate * 0.00025))
    env = ndimage.uniform_filter1d(np.abs(x[start:stop]), width)
    half = 0.5 * env.max()
    k = int(np.argmax(env >= half))
    if k == 0:
        return start / rate
    frac = (half - env[k - 1]) / max(env[k] - env[k - 1], 1e-20)
    return (start + k - 1 + frac) / rate


def motion_claps(markers: np.ndarray, labels: list[str] | tuple[str, ...], rate: float, *, search_s: float = 5.0,
                 min_speed_mm_s: float = 500.0, speed_ratio: float = 8.0) -> list[Clap]:
    """Clap or slate events of markers in the first and last ``search_s`` seconds of a take.

    An event is a marker's fast approach that stops abruptly (hands meeting, a slate's stick
    closing): its speed peaks at least ``min_speed_mm_s``, ``speed_ratio`` times its own median
    speed and ``speed_ratio`` times the median speed of the other markers at that frame (not a
    head or body movement); the speed is above a quarter of the peak for at least 30 ms and three
    frames up to it (an approach, not a one-frame jump of a label swap), the path up to the stop
    is nearly straight (not a glitch that jumps away and back), and within two frames after the
    peak the speed falls below half of it and stays there for 50 ms. Speech moves no marker that
    fast; the capture rate should be 60 Hz or more for the approach to show.

    Parameters
    ----------
    markers : (F, M, 3) ndarray
        mm in capture space, NaN where missing.
    labels : M str
    rate : float
        capture rate, Hz.

    Returns
    -------
    list of Clap
        stop times (s of C3D time: where the speed falls through half its peak, interpolated
        between frames), in time order; events of several markers within 50 ms are one.
    """
    x = np.asarray(markers, dtype=float)
    if x.ndim != 3 or x.shape[2] != 3 or x.shape[1] != len(labels):
        raise ValueError(f"markers: expected (F, {len(labels)}, 3), got {x.shape}")
    n_frames, n_markers = x.shape[:2]
    if n_frames < 8 or n_markers == 0:
        return []
    speed = np.full((n_frames, n_markers), np.nan)
    speed[1:-1] = np.linalg.norm(x[2:] - x[:-2], axis=2) * rate / 2
    search = max(1, round(search_s * rate))
    window = np.zeros(n_frames, bool)
    window[:search] = window[-search:] = True
    hold = max(2, math.ceil(0.05 * rate))
    events: list[Clap] = []
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # "All-NaN slice": a marker missing throughout
        usual = np.nanmedian(speed, axis=0)
        for m in range(n_markers):
            v = speed[:, m]
            filled = np.where(np.isfinite(v), v, -np.inf)
            top = (window & (v >= min_speed_mm_s) & (v >= speed_ratio * usual[m])
                   & (filled == ndimage.maximum_filter1d(filled, hold * 2 + 1)))
            for f in np.flatnonzero(top).tolist():
                others = np.nanmedian(np.delete(speed[f], m)) if n_markers > 1 else 0.0
                if v[f] < speed_ratio * others:
                    continue                          # the others move too: the head or the body
                time_s = _stop_time(x[:, m], v, f, rate, hold)
                if time_s is not None:
                    events.append(Clap(time_s, str(labels[m])))
    events.sort(key=lambda e: e.time_s)
    merged: list[Clap] = []
    for e in events:
        if not merged or e.time_s - merged[-1].time_s >= _MERGE_S:
            merged.append(e)
    return merged


def _stop_time(x: np.ndarray, v: np.ndarray, f: int, rate: float, hold: int) -> float | None:
    """The stop after speed peak ``f`` of one marker's track ``x (F, 3)``, or None if not a clap."""
    half, quarter = 0.5 * v[f], 0.25 * v[f]
    start = f
    while start > 0 and v[start - 1] >= quarter:
        start -= 1
    if f - start + 1 < 3 or (f - start + 1) / rate < 0.03 or start == 0:
        return None                                   # no approach: a jump (a swap, a glitch)
    stop = f + 1
    while stop < v.size and stop <= f + 2 and not v[stop] < half:
        stop += 1
    after = v[stop:stop + hold]
    if stop >= v.size or stop > f + 2 or after.size < hold or not np.all(after < half):
        return None                                   # no abrupt, lasting stop
    path = x[start - 1:stop + 1]
    if not np.isfinite(path).all():
        return None
    length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
    if np.linalg.norm(path[-1] - path[0]) < 0.7 * length:
        return None                                   # out and back: a tracking glitch
    frac = (v[stop - 1] - half) / max(v[stop - 1] - v[stop], 1e-12)
    return (stop - 1 + frac) / rate


# --------------------------------------------------------------------------------------------
# sync channel

def sync_channel_offset(raw: RawTake, envelope: np.ndarray, fs: float, params: AlignParams) -> SyncSources:
    """The offset from an analog channel of the C3D: the recorder's start pulse, else its audio.

    A pulse channel (label containing one of ``params.sync_pulse_labels``) gives method
    ``"sync_pulse"`` at its first rising edge (:func:`pulse_offset_ms`); an audio channel
    (``params.sync_audio_labels``, analog rate at least 200 Hz) is correlated with the WAV's
    envelope (method ``"sync_audio"``, kept when r >= max(min_confidence, 0.5) and not at the
    search limit). A channel found but unusable gives the ``sync_channel_unusable`` flag.
    """
    analog_rate = raw.analog_rate
    if not analog_rate or np.size(raw.analogs) == 0:
        return SyncSources(None)
    analogs = np.asarray(raw.analogs, dtype=float)
    labels = list(raw.analog_labels)
    flags: list[str] = []
    details: dict[str, Any] = {}
    i = find_sync_channel(labels, params.sync_pulse_labels)
    if i is not None:
        off = pulse_offset_ms(analogs[i], analog_rate)
        details["sync_channel"] = labels[i]
        if off is not None:
            return SyncSources(SourceOffset("sync_pulse", off, 1.0), details=details)
        flags.append("sync_channel_unusable")
    i = find_sync_channel(labels, params.sync_audio_labels)
    if i is not None and analog_rate >= 2 * 100:
        details["sync_channel"] = labels[i]
        ch = analogs[i]
        if np.isfinite(ch).all() and np.ptp(ch) > 0:
            ref = speech_envelope(ch, analog_rate, env_rate=min(fs, analog_rate),
                                  smooth_ms=params.envelope_smooth_ms)
            if min(fs, analog_rate) != fs:
                ref = resample_signal(ref, analog_rate, fs, int(ref.size * fs / analog_rate))
            est = estimate_offset(ref, envelope, fs, max_offset_ms=params.max_offset_ms)
            if est.confidence >= max(params.min_confidence, 0.5) and not est.at_limit:
                return SyncSources(SourceOffset("sync_audio", est.offset_ms, est.confidence, ref),
                                   tuple(flags), details)
        flags.append("sync_channel_unusable")
    return SyncSources(None, tuple(flags), details)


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
