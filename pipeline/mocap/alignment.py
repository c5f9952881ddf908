"""Aligning a take: its audio's offset and drift, its sentences, and the per-sentence clips.

The WAV comes from a separate recorder: it starts at another moment than the C3D, its clock runs
at a slightly different rate, and one take may hold several sentences. :func:`align_take`
estimates, from a :class:`pipeline.artifacts.CleanTake` and the :class:`pipeline.artifacts.RawTake`
holding the audio,

- the **offset** (ms): positive when the audio starts later than the motion (an event at C3D time
  ``t_c`` is at audio time ``t_a = (t_c - offset_ms/1000) * (1 + drift_ppm*1e-6)``: a WAV whose
  first sample was recorded 100 ms after the capture's first frame has ``offset_ms = +100``, and
  the sound made at C3D time 1.000 s is at 0.900 s in the WAV). A manual offset in the take's
  manifest entry wins; else timecode (the C3D's and the WAV's times of day), a clap or slate, a
  sync channel of the capture (a sync pulse on the audio recorder's start, or an analog audio
  channel), in that order (:mod:`pipeline.mocap.sync_sources`); otherwise the articulators'
  features correlated with the speech's (:mod:`pipeline.mocap.features`,
  :func:`pipeline.mocap.sync.feature_offset`), with a calibrated confidence;
- the **drift** (ppm): the audio clock's rate mismatch, from offsets in windows along long takes;
- the **segments**: speech regions assigned in order to the take's sentence ids, each bounded
  like a phonetic segmentation (:mod:`pipeline.mocap.segmentation`);

A take without usable audio is **motion only** (the flag :data:`MOTION_ONLY`, ``details.audio``
says why: ``none`` declared, ``missing`` on disk, ``silent``): no offset is estimated (method
``none``, or ``manual`` when the manifest gives one), it is segmented by its ``ranges``, else by
its mouth's motion (:mod:`pipeline.mocap.motion_activity`, the markers chosen by their Table 1
roles), and its clips have no audio. A declared WAV that is missing or silent is accepted only
when the take gives ``offset_ms`` and ``ranges`` (flag ``audio_missing`` / ``audio_silent``);
else it is an :class:`~pipeline.errors.InputError` saying what to add.

A data-correlation offset whose calibrated confidence is below ``sync_threshold`` gets the flag
:data:`SYNC_UNCERTAIN`; what follows (``on_uncertain_sync``) is :mod:`pipeline.mocap.sync_policy`'s.
:func:`cut_clips` cuts one :class:`pipeline.artifacts.SentenceClip` per sentence at the
output frame rate, with its audio at the output audio rate (:mod:`pipeline.mocap.resample`).
The time model is :mod:`pipeline.mocap.sync`'s.

Shapes: ``face (F, M, 3)`` head-stabilised markers in mm at the capture rate, ``head_pose
(F, 4, 4)``, ``status (F, M) uint8``, ``audio (S,)`` or ``(S, C)`` float32, envelopes ``(N,)`` at
the analysis rate.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.artifacts import CleanTake, RawTake, SentenceClip
from pipeline.errors import InputError
from pipeline.mocap.activity import SpeechActivity, speech_activity
from pipeline.mocap.features import FEATURE_RATE, articulator_features, speech_features
from pipeline.mocap.markerset import role_names
from pipeline.mocap.motion_activity import motion_regions
from pipeline.mocap.resample import (
    audio_problem,
    clip_audio,
    peak_problem,
    resample_audio,
    resample_motion,
    resample_poses,
    resample_signal,
)
from pipeline.mocap.segmentation import Segment, assign_sentences, detect_regions, refine_bounds
from pipeline.mocap.status import Status
from pipeline.mocap.sync import (
    SYNC_THRESHOLD,
    estimate_drift,
    feature_offset,
    mouth_signal,
    refine_offset,
    speech_envelope,
)
from pipeline.mocap.sync_sources import external_offset
from pipeline.params import StageParams, param

__all__ = [
    "AUDIO_MISSING",
    "AUDIO_SILENT",
    "MOTION_ONLY",
    "NO_AUDIO_HINT",
    "ON_UNCERTAIN_SYNC",
    "OUTPUT_FPS",
    "SYNC_METHODS",
    "SYNC_UNCERTAIN",
    "AlignParams",
    "AlignResult",
    "Alignment",
    "SentenceCut",
    "TakeScript",
    "align_take",
    "cut_clips",
]

OUTPUT_FPS = frozenset({25, 30, 60, 100})
# Alignment.method; "none": a motion-only take without a manual offset
SYNC_METHODS = frozenset({"manual", "timecode", "clap", "sync_pulse", "sync_audio", "xcorr", "none"})
ON_UNCERTAIN_SYNC = frozenset({"flag", "fail", "manual"})
SYNC_UNCERTAIN = "sync_uncertain"   # the flag of a take whose offset is not trusted
MOTION_ONLY = "motion_only"         # the flag of a take aligned without audio (its clips have none)
AUDIO_MISSING = "audio_missing"     # ... because its declared WAV is not on disk
AUDIO_SILENT = "audio_silent"       # ... because its WAV is silent
NO_AUDIO_HINT = ("give the take's entry offset_ms and ranges to process it without its audio, or drop "
                 "its wav for a motion-only take")


@dataclass(frozen=True)
class AlignParams(StageParams):
    """Parameters of :func:`align_take` and :func:`cut_clips` (the ``align`` stage)."""

    fps: int = param(25, help="output frame rate", choices=OUTPUT_FPS, corpus="fps")
    audio_rate: int = param(16000, help="output WAV sample rate (Hz)", above=0, corpus="audio_rate")
    padding_s: float = param(
        0.2, help="added before and after each detected sentence (not to manifest ranges)", min=0.0)
    max_offset_ms: float = param(1000.0, help="offset search range, +-", above=0.0)
    analysis_rate: float = param(1000.0, help="rate of the correlated envelopes (Hz)", above=0.0)
    envelope_smooth_ms: float = param(3.0, help="Gaussian smoothing (std) of the speech envelope", min=0.0)
    av_lag_ms: float = param(
        0.0, help="known lag of the mouth behind the sound (negative: the mouth leads), subtracted from the "
        "estimate (takes synchronised by timecode, clap or hand measure it: alignment.json "
        "details.measured_av_lag_ms)")
    refine_ms: float = param(
        10.0, help="+- range of the refinement of the feature offset on the mouth's opening against the speech "
        "envelope at the analysis rate (0: off)", min=0.0)
    drift_min_duration_s: float = param(40.0, help="shorter takes get no drift estimate", min=0.0)
    drift_window_s: float = param(15.0, help="windows whose local offsets give the drift", above=0.0)
    drift_hop_s: float = param(
        2.5, help="overlapping windows (the standard error counts independent ones)", above=0.0)
    drift_search_ms: float = param(40.0, help="local search around the global offset", above=0.0)
    drift_min_windows: int = param(3, help="fewer confident windows: no drift estimate", min=1)
    max_drift_ppm: float = param(500.0, help="larger estimates are flagged and not applied", min=0.0)
    refine_bounds: bool = param(
        True, help="half-height acoustic edges; silent first/last phonemes from the mouth motion")
    motion_fraction: float = param(
        0.4, help="articulation edge: share of the way from rest to the pose at the sound's edge",
        min=0.0, max=1.0)
    silent_tail_s: float = param(0.06, help="this long after the sound stops the mouth is still", min=0.0)
    hold_fraction: float = param(
        0.25, help="this share of the way from rest: a silent last phoneme (glottal stop)", min=0.0, max=1.0)
    vad_high: float = param(
        0.6, help="speech onset: share of the take's dB range above its noise floor", above=0.0, max=1.0)
    vad_low: float = param(0.5, help="region edges: share of the dB range above the floor", above=0.0, max=1.0)
    min_snr_db: float = param(15.0, help="dB range below which the WAV holds no speech", min=0.0)
    min_speech_s: float = param(0.08, help="shorter regions dropped (clicks)", min=0.0)
    merge_gap_s: float = param(0.3, help="shorter pauses never split a sentence", min=0.0)
    sentence_gap_s: float = param(0.5, help="pauses at least this long separate sentences", above=0.0)
    gap_ratio: float = param(
        2.0, help="else the sentence pauses must be this much longer than all others", above=0.0)
    min_confidence: float = param(0.3, help="drift windows and sync-audio channels: minimum Pearson r",
                                  min=0.0, max=1.0)
    sync_threshold: float = param(
        SYNC_THRESHOLD, help="calibrated sync confidence below this: the take is sync_uncertain "
        "(pipeline.mocap.sync.SYNC_THRESHOLD)", min=0.0, max=1.0)
    on_uncertain_sync: str = param(
        "flag", help="a sync_uncertain take: flag (QA finding, clips cut), fail (the take fails), "
        "manual (the take waits for offset_ms in the manifest)", choices=ON_UNCERTAIN_SYNC)
    max_audio_channels: int = param(2, help="more: InputError", min=1)
    min_audio_fraction: float = param(
        0.5, help="WAV shorter than this share of the take: InputError", min=0.0, max=1.0)
    silence_dbfs: float = param(
        -60.0, help="WAV peak below this: silent (InputError, or motion only when the take gives offset_ms "
        "and ranges)", max=0.0)
    motion_min_range_db: float = param(
        12.0, help="motion-only takes without ranges: a mouth speed whose dB range is below this never rests "
        "(no sentences found)", min=0.0)
    motion_smooth_s: float = param(
        0.03, help="motion-only takes without ranges: the mouth markers' positions smoothed over this (std) "
        "before their speed is taken", min=0.0)
    sync_audio_labels: tuple[str, ...] = param(
        ("AUDIO", "MIC", "SOUND", "VOICE"), help="analog channels holding the audio")
    sync_pulse_labels: tuple[str, ...] = param(
        ("SYNC", "TRIG", "PULSE", "TTL"), help="analog channels holding the recorder's start pulse")
    use_sync: bool = param(True, help="look for a sync channel among the C3D's analog channels")
    use_timecode: bool = param(
        True, help="offset from the C3D's TIMECODE group and the WAV's bext TimeReference when both exist")
    max_timecode_gap_s: float = param(
        3600.0, help="timecodes further apart than this: flagged timecode_implausible, not used", above=0.0)
    use_clap: bool = param(True, help="offset from one clap or slate seen in the motion and heard in the audio")
    clap_search_s: float = param(
        5.0, help="the clap is looked for in the first and last this many seconds of each recording",
        above=0.0)
    clap_min_snr_db: float = param(30.0, help="a clap's peak at least this far above the audio's floor", min=0.0)
    clap_min_speed_mm_s: float = param(
        500.0, help="a clap's or slate's marker peaks at least this fast (speech never does)", above=0.0)
    clap_speed_ratio: float = param(
        8.0, help="... and this many times its own median speed and the other markers'", above=1.0)
    clap_labels: tuple[str, ...] = param(
        (), help="markers searched for the clap or slate (empty: every marker of the take)")

    def check(self) -> None:
        """``vad_low <= vad_high < 1``."""
        if not 0 < self.vad_low <= self.vad_high < 1:
            raise ValueError(f"vad_low, vad_high: expected 0 < low <= high < 1, got "
                             f"{self.vad_low}, {self.vad_high}")


@dataclass(frozen=True)
class TakeScript:
    """What the corpus manifest says of a take's speech.

    Attributes
    ----------
    sentences : tuple of str or None
        The take's sentence ids in order; None names every detected sentence ``s01, s02, ...``.
    ranges : tuple of (t0, t1) or None
        Sentence ranges in C3D seconds; they replace speech detection.
    offset_ms : float or None
        A manual offset; it overrides every estimate.
    """

    sentences: tuple[str, ...] | None = None
    ranges: tuple[tuple[float, float], ...] | None = None
    offset_ms: float | None = None

    @classmethod
    def from_entry(cls, entry: Mapping[str, Any] | None) -> TakeScript:
        """From a take's corpus entry (``sentences``, ``ranges``, ``offset_ms``)."""
        entry = entry or {}
        ranges = entry.get("ranges")
        offset = entry.get("offset_ms")
        return cls(
            sentences=tuple(entry.get("sentences") or ()) or None,
            ranges=None if ranges is None else tuple((float(a), float(b)) for a, b in ranges),
            offset_ms=None if offset is None else float(offset),
        )


@dataclass(frozen=True)
class Alignment:
    """A take's alignment: what ``alignment.json`` holds (:meth:`to_dict`)."""

    offset_ms: float
    drift_ppm: float
    confidence: float
    method: str                      # one of SYNC_METHODS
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

    @property
    def motion_only(self) -> bool:
        """Aligned without audio: the clips have none."""
        return MOTION_ONLY in self.flags


@dataclass(frozen=True)
class AlignResult:
    """:func:`align_take`'s result: the alignment, and the take's audio at the output rate.

    ``audio`` is mono (S,) float64 at ``AlignParams.audio_rate`` in the recording's own time
    (what :func:`cut_clips` cuts the sentences' audio from); (0,) for a motion-only take."""

    alignment: Alignment
    audio: np.ndarray


@dataclass(frozen=True)
class SentenceCut:
    """One sentence's clip and its audio: (S,) float32 at the output rate from frame 0's time, or
    None for a motion-only take (no audio file is written for it)."""

    clip: SentenceClip
    audio: np.ndarray | None


@dataclass(frozen=True)
class _Signals:
    """The take's signals at the analysis rate ``fs``."""

    audio: np.ndarray               # (S,) mono at params.audio_rate
    envelope: np.ndarray            # (N,) speech envelope, audio time
    mouth: np.ndarray | None        # (N,) mouth opening, C3D time; None without mouth markers
    motion_features: dict[str, np.ndarray]   # articulators at FEATURE_RATE, C3D time
    speech_features: dict[str, np.ndarray]   # speech at FEATURE_RATE, audio time
    fs: float
    take_s: float                   # durations
    audio_s: float


@dataclass(frozen=True)
class _Offset:
    method: str
    offset_ms: float
    confidence: float
    reference: np.ndarray | None    # the signal the drift is measured against (C3D time)
    lag_ms: float                   # known lag of the envelope behind that reference
    fixed: bool                     # from a manual offset or a sync pulse: kept by the drift fit


def align_take(clean: CleanTake, raw: RawTake, params: AlignParams, *, script: TakeScript | None = None,
               source: str | None = None, take: str | None = None,
               roles: Mapping[str, str] | None = None) -> AlignResult:
    """Offset, drift and sentence segments of one take.

    Parameters
    ----------
    clean : CleanTake
        ``face (F, M, 3)`` head-stabilised markers (mm) at ``rate``, ``head_pose``, ``status``.
    raw : RawTake
        ``audio (S,) or (S, C)`` at ``audio_rate``; ``analogs (A, N)`` at ``analog_rate``,
        searched for a sync channel.
    params : AlignParams
    script : TakeScript, optional
        The take's sentences, ranges and manual offset from the manifest.
    source, take : str, optional
        The WAV's path (default ``raw.wav``) and the take id, for error messages.
    roles : mapping of label to Table 1 role, optional
        The marker set's roles (``markerset.roles``): which markers are lips, jaw and nose for
        the mouth features, and for segmenting a motion-only take without ranges by its mouth.
        None: the labels are Table 1's.

    Returns
    -------
    AlignResult
        A take without audio (``raw.wav`` empty and no samples), or whose WAV is missing or silent
        while the script gives ``offset_ms`` and ``ranges``, is motion only (flag
        :data:`MOTION_ONLY`).

    Raises
    ------
    InputError
        Silent or empty WAV without a manual offset and ranges, audio outside the limits of
        :mod:`pipeline.mocap.resample` (a rate outside 8..384 kHz, over an hour, non-finite
        samples or samples far beyond full scale), too short a WAV, too many channels, no
        speech, or speech regions (or, motion only, regions of mouth motion) that do not match
        the sentences.
    ValueError
        On arrays whose shapes do not fit together.
    """
    script = script or TakeScript()
    source = source or raw.wav or "audio"
    if roles is not None:   # the analysis names markers by role; the clips keep the labels
        named = tuple(role_names(clean.labels, roles))
        raw = dataclasses.replace(raw, labels=named) if tuple(raw.labels) == tuple(clean.labels) else raw
        clean = dataclasses.replace(clean, labels=named)
    face = np.asarray(clean.face, dtype=float)
    _check_shapes(face, clean)
    no_audio = _no_audio(raw, params, script, source=source, take=take)
    if no_audio is not None:
        return _align_motion_only(face, clean, params, script, no_audio, source=raw.c3d or source, take=take)
    flags: list[str] = []
    details: dict[str, Any] = {}
    sig = _signals(face, clean, raw, params, details, source=source, take=take)
    off = _offset(sig, raw, params, script, flags, details, source=source, take=take)
    if off.method != "xcorr":
        _measure_av_lag(sig, off.offset_ms, details)
    drift_ppm, offset_ms = _drift(sig, off, params, flags, details)
    if off.method == "xcorr" and off.confidence < params.sync_threshold:
        flags.append(SYNC_UNCERTAIN)
    segments = _segments(sig, face, clean, params, script, offset_ms, drift_ppm, flags, details,
                         source=source, take=take)
    alignment = Alignment(offset_ms=float(offset_ms), drift_ppm=float(drift_ppm),
                          confidence=float(off.confidence), method=off.method, segments=tuple(segments),
                          flags=tuple(flags), details=details)
    return AlignResult(alignment=alignment, audio=sig.audio)


def _check_shapes(face: np.ndarray, clean: CleanTake) -> None:
    n_frames = face.shape[0]
    if face.ndim != 3 or face.shape[2] != 3:
        raise ValueError(f"face: expected (F, M, 3), got {face.shape}")
    if np.shape(clean.head_pose) != (n_frames, 4, 4):
        raise ValueError(f"head_pose: expected ({n_frames}, 4, 4), got {np.shape(clean.head_pose)}")
    if np.shape(clean.status) != face.shape[:2]:
        raise ValueError(f"status: expected {face.shape[:2]}, got {np.shape(clean.status)}")


def _mono(audio: np.ndarray, params: AlignParams, source: str, take: str | None) -> np.ndarray:
    """The WAV mixed down to mono, checked: not too many channels, finite (:func:`_no_audio` has
    seen that it holds samples and is not silent)."""
    audio = np.asarray(audio)
    if audio.ndim == 2:
        if audio.shape[1] > params.max_audio_channels:
            raise InputError(source, f"WAV has {audio.shape[1]} channels, expected at most "
                             f"{params.max_audio_channels}", take=take)
        audio = audio.mean(axis=1, dtype=np.float64)   # no float64 copy of every channel first
    elif audio.ndim != 1:
        raise InputError(source, f"audio array has shape {audio.shape}, expected (S,) or (S, C)",
                         take=take)
    audio = np.asarray(audio, dtype=float)
    if not np.isfinite(audio).all():
        raise InputError(source, "WAV holds non-finite samples", take=take)
    return audio


def _no_audio(raw: RawTake, p: AlignParams, script: TakeScript, *, source: str, take: str | None) -> str | None:
    """Why the take is motion only (``"none"``, ``"missing"``, ``"silent"``), or None: its audio is used.

    ``none``: no WAV declared (``raw.wav`` empty, no samples). A declared WAV without samples
    (ingest found it missing on disk) or a silent one makes the take motion only when the script
    gives ``offset_ms`` and ``ranges``; else an InputError says what to add.
    """
    if not raw.wav and np.size(raw.audio) == 0:
        return "none"
    waivable = script.offset_ms is not None and script.ranges is not None
    if np.size(raw.audio) == 0 or not raw.audio_rate:
        if waivable:
            return "missing"
        raise InputError(source, f"WAV holds no samples (missing or unreadable); {NO_AUDIO_HINT}", take=take)
    _check_audio(raw, source, take)
    audio = np.asarray(raw.audio)
    peak = float(np.maximum(np.max(audio), -np.min(audio)))   # max |x| without a copy; NaN propagates
    problem = peak_problem(peak)
    if problem is not None:
        raise InputError(source, f"WAV: {problem}", take=take)
    if peak <= 10 ** (p.silence_dbfs / 20):
        if waivable:
            return "silent"
        level = -np.inf if peak == 0 else 20 * math.log10(peak)
        raise InputError(source, f"WAV is silent (peak {level:.1f} dBFS); {NO_AUDIO_HINT}", take=take)
    return None


def _check_audio(raw: RawTake, source: str, take: str | None) -> None:
    """The audio's rate, length and channels within the limits
    (:func:`pipeline.mocap.resample.audio_problem`), before anything is resampled or copied."""
    shape = np.shape(raw.audio)
    channels = shape[1] if len(shape) == 2 else 1
    problem = audio_problem(float(raw.audio_rate), int(shape[0]) if shape else 0, int(channels))
    if problem is not None:
        raise InputError(source, f"WAV: {problem}", take=take)


def _align_motion_only(face: np.ndarray, clean: CleanTake, p: AlignParams, script: TakeScript, why: str, *,
                       source: str, take: str | None) -> AlignResult:
    """A take without usable audio: segments from its ranges, else from its mouth's motion; no audio.

    ``clean.labels`` are the Table 1 roles already (:func:`align_take` renames them by the marker
    set's roles), so the mouth's markers are found by name.

    The offset is the manual one when given (method ``manual``), else 0 (method ``none``, confidence
    0); the segments' audio times are 0.
    """
    flags = [MOTION_ONLY] + ({"missing": [AUDIO_MISSING], "silent": [AUDIO_SILENT]}.get(why) or [])
    details: dict[str, Any] = {"audio": why}
    if script.ranges is not None:
        speech = _sentence_times(None, script, p, 0.0, 0.0, source=source, take=take)
        details["segmentation"] = "ranges"
    else:
        try:
            regions = motion_regions(face, clean.labels, clean.rate, vad_high=p.vad_high,
                                     vad_low=p.vad_low, min_range_db=p.motion_min_range_db,
                                     min_speech_s=p.min_speech_s, merge_gap_s=p.merge_gap_s,
                                     smooth_s=p.motion_smooth_s)
        except ValueError as exc:
            raise InputError(source, f"no audio and no ranges, and the mouth's motion cannot segment it: "
                             f"{exc}; give the take's ranges", take=take) from exc
        speech = _group_regions(regions, script, p, what="regions of mouth motion",
                                none_found="the mouth does not move like speech anywhere in the take, or "
                                "never rests (no audio, no ranges); give the take's ranges",
                                source=source, take=take)
        details["segmentation"] = "mouth_motion"
    pad = 0.0 if script.ranges is not None else p.padding_s
    segments = _to_segments(speech, script, clean.rate, face.shape[0], pad)
    manual = script.offset_ms is not None
    alignment = Alignment(offset_ms=float(script.offset_ms or 0.0), drift_ppm=0.0,
                          confidence=1.0 if manual else 0.0, method="manual" if manual else "none",
                          segments=tuple(segments), flags=tuple(flags), details=details)
    return AlignResult(alignment=alignment, audio=np.zeros(0))


def _signals(face: np.ndarray, clean: CleanTake, raw: RawTake, p: AlignParams, details: dict[str, Any], *,
             source: str, take: str | None) -> _Signals:
    """The audio at the output rate, its envelope and the mouth's opening at the analysis rate."""
    mono = _mono(raw.audio, p, source, take)
    take_s = face.shape[0] / clean.rate
    audio_s = mono.size / raw.audio_rate
    if audio_s < p.min_audio_fraction * take_s:
        raise InputError(source, f"WAV lasts {audio_s:.2f} s, much shorter than the take's "
                         f"{take_s:.2f} s", take=take)
    out_audio = resample_audio(mono, int(raw.audio_rate), p.audio_rate)
    fs = p.analysis_rate
    env = speech_envelope(out_audio, p.audio_rate, env_rate=fs, smooth_ms=p.envelope_smooth_ms)
    mouth = None
    try:
        mouth = resample_signal(mouth_signal(face, clean.labels), clean.rate, fs, math.floor(take_s * fs))
    except ValueError as exc:
        details["mouth"] = str(exc)
    motion = articulator_features(_measured_face(face, clean, raw), clean.labels, clean.rate,
                                  n_out=math.floor(take_s * FEATURE_RATE))
    speech = speech_features(out_audio, p.audio_rate, n_out=math.floor(audio_s * FEATURE_RATE))
    return _Signals(audio=out_audio, envelope=env, mouth=mouth, motion_features=motion, speech_features=speech,
                    fs=fs, take_s=take_s, audio_s=audio_s)


def _measured_face(face: np.ndarray, clean: CleanTake, raw: RawTake) -> np.ndarray:
    """The head-frame markers before the clean stage's low-pass, where they were measured.

    The features band-pass the motion themselves; the clean stage's cut-off is chosen for the
    whole face and may lie below the articulators' band (at a 30 Hz capture it can be 3 Hz).
    Samples the clean stage filled or repaired keep its values.
    """
    if tuple(raw.labels) != tuple(clean.labels) or np.shape(raw.markers) != face.shape:
        return face
    pose = np.asarray(clean.head_pose, dtype=float)
    rot, shift = pose[:, :3, :3], pose[:, :3, 3]
    # markers = R @ face + t  ->  face = R^T (markers - t)
    measured = np.einsum("fji,fmj->fmi", rot, np.asarray(raw.markers, dtype=float) - shift[:, None, :])
    use = (np.asarray(clean.status) == Status.MEASURED) & np.isfinite(measured).all(axis=2)
    return np.where(use[..., None], measured, face)


def _offset(sig: _Signals, raw: RawTake, p: AlignParams, script: TakeScript, flags: list[str],
            details: dict[str, Any], *, source: str, take: str | None) -> _Offset:
    """The offset: manual > timecode > clap > sync pulse > sync audio > the mouth against the envelope."""
    if script.offset_ms is not None:
        return _Offset("manual", float(script.offset_ms), 1.0, sig.mouth, p.av_lag_ms, True)
    found = external_offset(raw, sig.audio, p.audio_rate, sig.envelope, sig.fs, p)
    flags.extend(found.flags)
    details.update(found.details)
    if found.offset is not None:
        src = found.offset
        if src.method == "sync_audio":
            return _Offset(src.method, src.offset_ms, src.confidence, src.reference, 0.0, False)
        return _Offset(src.method, src.offset_ms, src.confidence, sig.mouth, p.av_lag_ms, True)
    mouth, env, fs = sig.mouth, sig.envelope, sig.fs
    if mouth is None or not sig.motion_features:
        raise InputError(source, "no sync signal and no usable mouth markers to estimate the offset from",
                         take=take)
    if not sig.speech_features:
        raise InputError(source, "the WAV is too short to estimate the offset from", take=take)
    est = feature_offset(sig.motion_features, sig.speech_features, FEATURE_RATE,
                         max_offset_ms=p.max_offset_ms, center_ms=p.av_lag_ms)
    offset_ms, confidence = est.offset_ms - p.av_lag_ms, est.confidence
    details["sync"] = {
        "confidence": round(confidence, 4), "threshold": p.sync_threshold, "score": round(est.score, 3),
        "margin": round(est.margin, 3), "agreement": round(est.agreement, 3),
        "support": round(est.support, 3),
        "candidates": [{"offset_ms": round(o - p.av_lag_ms, 3), "score": sc} for o, sc in est.candidates],
        **est.details,
    }
    if est.at_limit:
        flags.append("offset_at_search_limit")
    elif p.refine_ms > 0:
        fine = refine_offset(mouth, env, fs, offset_ms=est.offset_ms, search_ms=p.refine_ms)
        details["feature_offset_ms"] = round(offset_ms, 4)
        details["derivative_r"] = round(fine.confidence, 4)
        if not fine.at_limit:
            offset_ms = fine.offset_ms - p.av_lag_ms
    return _Offset("xcorr", offset_ms, confidence, mouth, p.av_lag_ms, False)


def _measure_av_lag(sig: _Signals, offset_ms: float, details: dict[str, Any]) -> None:
    """With the offset known from another source, what the correlation would add to it.

    The features' correlation measures when the mouth moves against when the sound changes; a
    mouth that moves ``L`` ms after its sound makes the estimate ``L`` ms larger than the clock
    offset (articulators that lead the sound: smaller). This is that ``L``, as ``align.av_lag_ms``
    takes it (``details["measured_av_lag_ms"]``; the median over the takes a lab synchronised by
    timecode, clap or hand is the value for its takes that have nothing but the correlation).
    """
    if not sig.motion_features or not sig.speech_features:
        return
    est = feature_offset(sig.motion_features, sig.speech_features, FEATURE_RATE, max_offset_ms=150.0,
                         center_ms=offset_ms)
    if not est.at_limit:
        details["measured_av_lag_ms"] = round(est.offset_ms - offset_ms, 2)
        details["measured_av_lag_confidence"] = round(est.confidence, 4)


def _drift(sig: _Signals, off: _Offset, p: AlignParams, flags: list[str],
           details: dict[str, Any]) -> tuple[float, float]:
    """``(drift_ppm, offset_ms)``: a level pass, then a derivative pass near its line; long takes only."""
    offset_ms = off.offset_ms
    reference, env, fs, fixed = off.reference, sig.envelope, sig.fs, off.fixed
    if reference is None or sig.take_s < p.drift_min_duration_s:
        return 0.0, offset_ms
    d_ppm, new_off, info = estimate_drift(
        reference, env, fs, offset_ms=offset_ms + off.lag_ms, window_s=p.drift_window_s,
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
        return 0.0, offset_ms
    if "reason" in info:
        return 0.0, offset_ms
    return d_ppm, offset_ms if fixed else new_off - off.lag_ms


def _segments(sig: _Signals, face: np.ndarray, clean: CleanTake, p: AlignParams, script: TakeScript,
              offset_ms: float, drift_ppm: float, flags: list[str], details: dict[str, Any], *,
              source: str, take: str | None) -> list[Segment]:
    """One segment per sentence: its speech, bounded, padded and in capture frames and audio time."""
    rate, n_frames, ranges = clean.rate, face.shape[0], script.ranges
    activity = None if ranges is not None else speech_activity(sig.audio, p.audio_rate, fs=sig.fs)
    speech = _sentence_times(activity, script, p, offset_ms, drift_ppm, source=source, take=take)
    if activity is not None and p.refine_bounds:
        speech, notes = refine_bounds(
            speech, activity, sig.audio, p.audio_rate, face=face, labels=clean.labels, rate=rate,
            offset_ms=offset_ms, drift_ppm=drift_ppm, motion_fraction=p.motion_fraction,
            silent_tail_s=p.silent_tail_s, hold_fraction=p.hold_fraction)
        if any(notes):
            details["bounds"] = notes
    pad = 0.0 if ranges is not None else p.padding_s
    segments = _to_segments(speech, script, rate, n_frames, pad, offset_ms=offset_ms, drift_ppm=drift_ppm)
    flags.extend(f"audio_short:{s.sentence}" for s in segments if s.audio_start_s < 0 or s.audio_end_s > sig.audio_s)
    return segments


def _to_segments(speech: np.ndarray, script: TakeScript, rate: float, n_frames: int, pad: float, *,
                 offset_ms: float | None = None, drift_ppm: float = 0.0) -> list[Segment]:
    """The sentences' speech (C3D s, (n, 2)) padded into capture frames, named by the script (else
    ``s01, s02, ...``), with their audio times (0 without an offset: a motion-only take)."""
    names = list(script.sentences) if script.sentences else [f"s{i + 1:02d}" for i in range(len(speech))]
    segments = []
    for name, (s0, s1) in zip(names, speech, strict=True):
        f0 = int(np.clip(math.floor((s0 - pad) * rate), 0, n_frames - 1))
        f1 = int(np.clip(math.ceil((s1 + pad) * rate), f0 + 1, n_frames))
        a0 = a1 = 0.0
        if offset_ms is not None:
            a0 = (f0 / rate - offset_ms / 1000) * (1 + drift_ppm * 1e-6)
            a1 = (f1 / rate - offset_ms / 1000) * (1 + drift_ppm * 1e-6)
        segments.append(Segment(name, f0, f1, float(a0), float(a1), (float(s0), float(s1))))
    return segments


def _sentence_times(activity: SpeechActivity | None, script: TakeScript, p: AlignParams, offset_ms: float,
                    drift_ppm: float, *, source: str, take: str | None) -> np.ndarray:
    """Sentence speech ranges in C3D seconds, (n, 2): the manifest's, else detected in the
    speech activity (which sees fricatives; breaths and clicks are unvoiced) and grouped."""
    n = len(script.sentences) if script.sentences else None
    if script.ranges is not None or activity is None:
        r = np.asarray(script.ranges, dtype=float).reshape(-1, 2)
        if n is not None and r.shape[0] != n:
            raise InputError(source, f"the manifest gives {r.shape[0]} ranges for {n} sentences", take=take)
        return r
    regions = detect_regions(activity, vad_high=p.vad_high, vad_low=p.vad_low, min_snr_db=p.min_snr_db,
                             min_speech_s=p.min_speech_s, merge_gap_s=p.merge_gap_s)
    grouped = _group_regions(regions, script, p, what="speech regions", none_found="no speech found in the WAV",
                             source=source, take=take)
    # audio time -> C3D time
    return grouped / (1 + drift_ppm * 1e-6) + offset_ms / 1000.0


def _group_regions(regions: np.ndarray, script: TakeScript, p: AlignParams, *, what: str, none_found: str,
                   source: str, take: str | None) -> np.ndarray:
    """Regions ``(R, 2)`` grouped into the script's sentences by their pauses (as many sentences
    as long pauses allow when the script names none), or an InputError naming what was found."""
    if regions.shape[0] == 0:
        raise InputError(source, none_found, take=take)
    gaps = regions[1:, 0] - regions[:-1, 1]
    n = len(script.sentences) if script.sentences else int(np.sum(gaps >= p.sentence_gap_s)) + 1
    grouped = assign_sentences(regions, n, sentence_gap_s=p.sentence_gap_s, gap_ratio=p.gap_ratio)
    if grouped is None:
        raise InputError(source, f"{regions.shape[0]} {what} (pauses {np.round(gaps, 2).tolist()} s) cannot "
                         f"be matched to {n} sentences", take=take)
    return grouped


def cut_clips(result: AlignResult, clean: CleanTake, params: AlignParams, *,
              take: str | None = None) -> list[SentenceCut]:
    """One clip per segment at the output frame rate, with its audio at the output audio rate.

    Motion by :func:`pipeline.mocap.resample.resample_motion` (samples still missing in the
    take, or without a face, are NaN), head poses by
    :func:`~pipeline.mocap.resample.resample_poses`, the status of the nearest capture frame, the
    audio corrected for offset and drift (none for a motion-only take: ``audio`` None, the clip's
    ``audio_rate`` 0); every clip carries the take's neutral face.

    Raises
    ------
    ValueError
        When the clean take's neutral frame lies outside it.
    """
    p, rate, alignment = params, clean.rate, result.alignment
    face = np.asarray(clean.face)
    status = np.asarray(clean.status)
    cuts = []
    for seg in alignment.segments:
        n_out = max(1, round((seg.frame_end - seg.frame_start) / rate * p.fps))
        f = resample_motion(face, rate, p.fps, start_frame=seg.frame_start, n_out=n_out)
        t_src = seg.frame_start / rate + np.arange(n_out) / p.fps
        nearest = np.clip(np.round(t_src * rate).astype(int), 0, face.shape[0] - 1)
        st = status[nearest].astype(np.uint8)
        missing = (st == Status.MISSING) | ~np.isfinite(face[nearest]).all(axis=2)
        f[missing] = np.nan
        hp = resample_poses(clean.head_pose, rate, p.fps, start_frame=seg.frame_start, n_out=n_out)
        audio = None
        if not alignment.motion_only:
            n_samples = round(n_out / p.fps * p.audio_rate)
            audio, _ = clip_audio(result.audio, p.audio_rate, t0_c=seg.frame_start / rate, n_samples=n_samples,
                                  offset_ms=alignment.offset_ms, drift_ppm=alignment.drift_ppm)
        cuts.append((seg, f, hp, st, audio))
    neutral = clean.neutral_frame
    if not 0 <= neutral < face.shape[0]:
        raise ValueError(f"neutral_frame {neutral} outside the take")
    neutral_face = np.asarray(face[neutral], dtype=float)
    return [
        SentenceCut(
            clip=SentenceClip(
                face=f, head_pose=hp, status=st, neutral_face=neutral_face, sentence=seg.sentence, take=take,
                labels=tuple(clean.labels), fps=p.fps, audio_rate=0 if audio is None else p.audio_rate,
                n_frames=int(f.shape[0]),
                frame_range=(seg.frame_start, seg.frame_end), audio_range_s=(seg.audio_start_s, seg.audio_end_s),
            ),
            audio=audio,
        )
        for seg, f, hp, st, audio in cuts
    ]
