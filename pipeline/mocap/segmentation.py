"""Speech segmentation of a take: speech regions, their sentences, and each sentence's bounds.

The audio's speech regions are found by hysteresis on the level of its speech activity
(:mod:`pipeline.mocap.activity`: band levels over their own noise floors, so fricatives count;
unvoiced regions such as breaths and clicks dropped; :func:`detect_regions`,
:func:`detect_speech`), grouped in order into the take's sentences by their pauses
(:func:`assign_sentences`), and each sentence is then bounded like a phonetic segmentation
(:func:`refine_bounds`): from the first phoneme's start (a voiceless stop's silent closure
included, seen in the mouth's motion) to the last one's end (a silent final glottal stop
included). A :class:`Segment` is one sentence's stretch of the take.

Times are in seconds: envelope time for the detector, C3D time for the bounds (the time model of
:mod:`pipeline.mocap.sync`). Shapes: envelope ``(N,)`` at its analysis rate, ``face (F, M, 3)``
head-stabilised markers in mm at the capture rate.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.mocap.activity import SpeechActivity

__all__ = ["Segment", "activity_edges", "assign_sentences", "detect_regions", "detect_speech", "refine_bounds"]


@dataclass(frozen=True)
class Segment:
    """One sentence of a take: its capture frames, its audio time, and the speech in it."""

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


# --------------------------------------------------------------------------------------------
# Speech regions and sentences


def detect_speech(envelope: np.ndarray, rate: float, *, vad_high: float = 0.6,
                  vad_low: float = 0.5, min_snr_db: float = 15.0, min_speech_s: float = 0.08,
                  merge_gap_s: float = 0.3, voiced: np.ndarray | None = None,
                  max_unvoiced_s: float = 0.25, closure_s: float = 0.12) -> np.ndarray:
    """Speech regions of an envelope by hysteresis on its level in dB.

    A region starts where the level exceeds ``floor + vad_high * range`` and extends while it
    stays above ``floor + vad_low * range`` (floor: 10th percentile; range: to the 99.5th).
    With ``voiced`` ((N,) bool), a region holding no voiced sample is speech only as a voiceless
    phone next to voiced speech: at most ``max_unvoiced_s`` long and at most ``closure_s`` from
    a voiced region (a final stop's burst after its closure, a fricative after a short pause);
    otherwise it is a breath, a click or a cough's noise and is dropped. Pauses shorter than
    ``merge_gap_s`` are then merged and regions shorter than ``min_speech_s`` dropped.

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
    if voiced is not None and np.shape(voiced) != env.shape:
        raise ValueError(f"voiced: expected {env.shape}, got {np.shape(voiced)}")
    regions = [(int(s), int(e)) for s, e in zip(starts, ends, strict=True) if high[s:e].any()]
    if voiced is not None:
        regions = _voiced_or_next_to_it(regions, voiced, rate, max_unvoiced_s, closure_s)
    merged: list[list[int]] = []
    for s, e in regions:
        if merged and (s - merged[-1][1]) / rate < merge_gap_s:
            merged[-1][1] = e
        else:
            merged.append([s, e])
    out = [(s / rate, e / rate) for s, e in merged if (e - s) / rate >= min_speech_s]
    return np.asarray(out, dtype=float).reshape(-1, 2)


def _voiced_or_next_to_it(regions: list[tuple[int, int]], voiced: np.ndarray, rate: float,
                          max_unvoiced_s: float, closure_s: float) -> list[tuple[int, int]]:
    """The regions with voicing, and the short unvoiced ones close to one of those."""
    has = [bool(voiced[s:e].any()) for s, e in regions]
    keep = []
    for k, (s, e) in enumerate(regions):
        near = any(has[j] and max(regions[j][0] - e, s - regions[j][1]) <= closure_s * rate
                   for j in (k - 1, k + 1) if 0 <= j < len(regions))
        if has[k] or (near and e - s <= max_unvoiced_s * rate):
            keep.append((s, e))
    return keep


def detect_regions(activity: SpeechActivity, *, vad_high: float = 0.6, vad_low: float = 0.5,
                   min_snr_db: float = 15.0, min_speech_s: float = 0.08,
                   merge_gap_s: float = 0.3) -> np.ndarray:
    """Speech regions of a recording's speech activity (:func:`detect_speech` on its level).

    The level is the best band's above its own noise floor, so a fricative counts as much as a
    vowel; regions without voicing (breaths, clicks) are dropped.

    Returns
    -------
    (R, 2) ndarray of [start, end) audio seconds.
    """
    return detect_speech(10.0 ** (activity.level_db / 20.0), activity.fs, vad_high=vad_high,
                         vad_low=vad_low, min_snr_db=min_snr_db, min_speech_s=min_speech_s,
                         merge_gap_s=merge_gap_s, voiced=activity.voiced)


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
# Bounds

_MOUTH_LABELS = ("LIP_UP_MID", "LIP_LO_MID", "LIP_UP_L", "LIP_UP_R", "LIP_LO_L", "LIP_LO_R",
                 "MOUTH_CORNER_L", "MOUTH_CORNER_R", "CHIN", "JAW_L", "JAW_R")


def _half_height_edges(env: np.ndarray, fs: float, start_s: float, end_s: float, *,
                       fraction: float = 0.5, reach_s: float = 0.03,
                       level_s: tuple[float, float] | None = None) -> tuple[float, float]:
    """Onset and offset of one speech region at ``fraction`` of the level next to each edge.

    The detector's hysteresis thresholds sit far below speech level, so its edges fall early on
    a rising ramp and late on a falling one. A phoneme's acoustic boundary is the middle of its
    amplitude ramp: the first (last) time the envelope reaches ``fraction`` of its peak within
    ``reach_s`` after the start (before the end), linearly interpolated. With ``level_s``
    (inner edges, inside the region), the peak is taken from the start to ``reach_s`` after
    ``level_s[0]`` (from ``reach_s`` before ``level_s[1]`` to the end): a region widened into
    its faint tails keeps the level of its sound.
    """
    n = env.size
    i0 = int(np.clip(round(start_s * fs), 0, n - 1))
    i1 = int(np.clip(round(end_s * fs), i0 + 1, n))
    k0, k1 = (i0, i1) if level_s is None else (round(level_s[0] * fs), round(level_s[1] * fs))
    reach = max(1, round(reach_s * fs))
    on = start_s
    level = env[i0:min(max(k0, i0) + reach, i1)].max()
    above = np.flatnonzero(env[i0:i1] >= fraction * level)
    if above.size:
        j = i0 + int(above[0])
        x0, x1 = (env[j - 1], env[j]) if j > 0 else (env[j], env[j])
        frac = (fraction * level - x0) / (x1 - x0) if x1 > x0 else 1.0
        on = (j - 1 + float(np.clip(frac, 0.0, 1.0))) / fs
    off = end_s
    level = env[max(min(k1, i1) - reach, i0):i1].max()
    above = np.flatnonzero(env[i0:i1] >= fraction * level)
    if above.size:
        j = i0 + int(above[-1])
        x0, x1 = (env[j], env[j + 1]) if j + 1 < n else (env[j], env[j])
        frac = (x0 - fraction * level) / (x0 - x1) if x0 > x1 else 1.0
        off = (j + float(np.clip(frac, 0.0, 1.0))) / fs
    return float(on), float(off)


def activity_edges(act: SpeechActivity, start_s: float, end_s: float, *, fraction: float = 0.1,
                   reach_s: float = 0.03, present_db: float = 12.0,
                   band_range_db: float = 20.0, edge_db: float = 6.0,
                   max_unvoiced_s: float = 0.3) -> tuple[float, float]:
    """A speech region's acoustic onset and offset (audio seconds), seen in every band.

    The onset is the first phone's start: the earliest, over the bands present at the region's
    edge (at least ``present_db`` above their floor within ``reach_s`` of the detector's edge,
    and within ``band_range_db`` of the strongest band there), of the moment the band first
    reaches ``fraction`` of its level next to the detector's edge (in amplitude), searched from
    where the activity first rose ``edge_db`` above the noise. The offset, the last phone's end,
    likewise backwards from the end. A fricative's band gives the edge of a region that opens or
    closes with /s/; a vowel's the edge of a voiced one.

    Real phones rise from their start over 20-50 ms (a fricative's noise builds up with the
    airflow, a vowel's voice within a few periods) and die away as slowly, so ``fraction`` is a
    tenth (-20 dB): the edge where the phone becomes audible over the next ones' level. On an
    amplitude ramp centred on the boundary (the synthetic actor's, 10 ms) that is ~4 ms
    outside it, on an abrupt step ~11 ms (the 4 ms smoothing); at half height (0.5) real
    edges come 15-45 ms inside. The widening stops ``max_unvoiced_s`` before the first voicing
    and after the last (further unvoiced sound is a breath, not a fricative).

    Parameters
    ----------
    act : SpeechActivity
    start_s, end_s : float
        The detector's region, audio seconds; it is first widened to where the activity falls
        to ``edge_db`` (dB above the noise floors).

    Returns
    -------
    (onset, offset) : tuple of float
        Audio seconds. The region's own edges when no band is present.
    """
    fs, n = act.fs, act.level_db.size
    i0 = int(np.clip(round(start_s * fs), 0, max(n - 1, 0)))
    i1 = int(np.clip(round(end_s * fs), i0 + 1, n))
    quiet = act.level_db < edge_db
    before = np.flatnonzero(quiet[:i0])
    after = np.flatnonzero(quiet[i1:])
    w0 = int(before[-1]) + 1 if before.size else 0
    w1 = i1 + int(after[0]) if after.size else n
    # a voiceless phone (a fricative, aspiration) is a short lead-in to voicing or tail after it;
    # unvoiced sound further away is a breath joined to the region
    voiced = np.flatnonzero(act.voiced[w0:w1])
    if voiced.size:
        v0, v1 = w0 + int(voiced[0]), w0 + int(voiced[-1]) + 1
        w0, w1 = max(w0, v0 - round(max_unvoiced_s * fs)), min(w1, v1 + round(max_unvoiced_s * fs))
    reach = max(1, round(reach_s * fs))
    # each band's level next to each edge: where the detector put it, and out to the widened one
    near = np.array([[band[w0:min(max(i0, w0) + reach, w1)].max(initial=-np.inf),
                      band[max(min(i1, w1) - reach, w0):w1].max(initial=-np.inf)] for band in act.band_db])
    present = (near >= present_db) & (near >= near.max(axis=0) - band_range_db)
    onsets, offsets = [], []
    for b, band in enumerate(act.band_db):
        if not present[b].any():
            continue
        on, off = _half_height_edges(10.0 ** (band / 20.0), fs, w0 / fs, w1 / fs, fraction=fraction,
                                     reach_s=reach_s, level_s=(i0 / fs, i1 / fs))
        if present[b, 0]:
            onsets.append(on)
        if present[b, 1]:
            offsets.append(off)
    return (min(onsets) if onsets else w0 / fs, max(offsets) if offsets else w1 / fs)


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


def _mouth_departure(face: np.ndarray, labels: Sequence[str], rate: float,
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
    if not np.isfinite(pts[r0:r1]).any(axis=0).all():   # a marker missing all through the rest
        return None
    base = np.nanmedian(pts[r0:r1], axis=0)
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


def refine_bounds(speech: np.ndarray, activity: SpeechActivity, audio: np.ndarray,
                  audio_rate: float, *, face: np.ndarray | None, labels: Sequence[str], rate: float,
                  offset_ms: float, drift_ppm: float, motion_fraction: float = 0.4,
                  silent_tail_s: float = 0.06, hold_fraction: float = 0.25) -> tuple[np.ndarray, list]:
    """Sentence bounds (C3D s) as the first phoneme's start and the last one's end.

    This is how the truth of a generated take defines them (``pipeline.synthetic.corpus``: first
    phoneme's t0, last phoneme's t1, a stop's closure included), and how a phonetic segmentation
    would.

    - Acoustic edges in the speech activity (:func:`activity_edges`): where the first (last)
      phone's own band is at a tenth of its level, so a sentence opening or closing with /s/ is
      bounded by its frication, one with a vowel by the vowel. A phone that stays under the room's
      noise in every band cannot be seen: on a slow decay the end comes early by that tail.
    - A sentence that opens with a voiceless release (voiceless sound, voiced within 30 ms: a
      stop's burst) began with a silent closure. The mouth moved into it: the start is where
      the mouth was ``motion_fraction`` of the way from rest to its pose at the burst.
    - A sentence whose mouth is still ``hold_fraction`` of the way from rest ``silent_tail_s``
      after the sound stopped ends in a silent phoneme (a final glottal stop): it ends where
      the mouth has gone ``1 - motion_fraction`` of the way from that held pose to rest.

    Parameters
    ----------
    speech : (n, 2) ndarray
        The detector's sentence regions in C3D seconds.
    activity : SpeechActivity
        The audio's speech activity (:func:`pipeline.mocap.activity.speech_activity`), in
        audio time.
    audio : (S,) ndarray
        Mono audio at ``audio_rate``, in audio time.
    face : (F, M, 3) ndarray or None
        Head-stabilised markers at ``rate``; None: acoustic edges only.
    offset_ms, drift_ppm : float
        The take's alignment (:mod:`pipeline.mocap.sync`'s time model).

    Returns
    -------
    bounds : (n, 2) ndarray
        The refined bounds, C3D seconds.
    notes : list of dict
        One per sentence: what the motion changed (``release_onset``, ``start_from_motion_ms``,
        ``end_from_motion_ms``).
    """
    k = 1 + drift_ppm * 1e-6
    off = offset_ms / 1000.0
    to_audio = lambda t: (t - off) * k  # noqa: E731
    to_c3d = lambda t: t / k + off  # noqa: E731
    out = speech.copy()
    notes = []
    for i, (s0, s1) in enumerate(speech):
        a0, a1 = activity_edges(activity, to_audio(s0), to_audio(s1))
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
                note["release_onset"] = True
                c0 = _start_from_motion(face, labels, rate, c0, prev_end, motion_fraction, note)
            c1 = _end_from_motion(face, labels, rate, c1, next_start, motion_fraction=motion_fraction,
                                  silent_tail_s=silent_tail_s, hold_fraction=hold_fraction, note=note)
        out[i] = (c0, c1)
        notes.append(note)
    return out, notes


def _start_from_motion(face: np.ndarray, labels: Sequence[str], rate: float, c0: float, prev_end: float,
                       motion_fraction: float, note: dict[str, Any]) -> float:
    """A release's start moved back to where the mouth moved into the closure (noted in ``note``)."""
    dep = _mouth_departure(face, labels, rate, (max(c0 - 0.35, prev_end + 0.15, 0.0), c0 - 0.15))
    if dep is None:
        return c0
    x, noise = dep
    level = motion_fraction * _value_at(x, rate, c0)
    m0 = _crossing(x, rate, c0, level, direction=-1, reach_s=0.2) if level > 3 * noise else None
    if m0 is not None and m0 < c0:
        note["start_from_motion_ms"] = round(float(c0 - m0) * 1000, 1)
        return m0
    return c0


def _end_from_motion(face: np.ndarray, labels: Sequence[str], rate: float, c1: float, next_start: float, *,
                     motion_fraction: float, silent_tail_s: float, hold_fraction: float,
                     note: dict[str, Any]) -> float:
    """The end moved on to where a silent last phoneme's held mouth leaves for rest (noted)."""
    dep = _mouth_departure(face, labels, rate, (c1 + 0.15, min(c1 + 0.35, next_start - 0.15)))
    if dep is None:
        return c1
    # the mouth's pose at the sound's end: its most open one in the last 60 ms
    x, noise = dep
    k1 = int(np.clip(round(c1 * rate), 0, x.size - 1))
    tail = x[max(0, k1 - round(0.06 * rate)):k1 + 1]
    if not np.isfinite(tail).any():   # the mouth's markers missing there
        return c1
    edge = float(np.nanmax(tail))
    t_hold = c1 + silent_tail_s
    hold = _value_at(x, rate, t_hold)
    # still far from rest well after the sound stopped: a silent last phoneme holds
    # the mouth; it ends when the mouth leaves that pose for rest
    if hold > hold_fraction * edge and hold > 3 * noise:
        m1 = _crossing(x, rate, t_hold, motion_fraction * hold, direction=+1, reach_s=0.25)
        if m1 is not None:
            note["end_from_motion_ms"] = round(float(m1 - c1) * 1000, 1)
            return m1
    return c1
