"""Test takes from real speech: a recording's mouth weights drive the synthetic actor's markers.

A :class:`Recording` is real speech with a mouth-motion signal recorded together with it (the
FACEGOOD takes of ``shared/data/speech``: a blendshape solve from video of the speaker's mouth at
30 fps and the 16 kHz WAV, in sync). :func:`make_speech_take` turns a stretch of it into a capture
take of the project's marker layout with a known audio offset, and makes it as hard as a lab's:

- the mouth markers follow the recording's weights (jaw, lip rounding, lip suck/closure, corner
  pull, lower-lip depress, upper-lip raise) through the synthetic actor's face
  (:func:`pipeline.synthetic.corpus.face_motion`), at the capture rate;
- speech-unrelated motion of about a millimetre: slow jaw drift, swallows, smiles, and the head's
  nods and sway (removed again by cleaning's head stabilisation, up to its error);
- marker noise and gaps as in the generated corpus;
- the WAV starts ``offset_ms`` after the capture's first frame (the time model of
  :mod:`pipeline.mocap.sync`: ``t_wav = t_c3d - offset_ms / 1000``), covers the take's end plus a
  little, and has room noise (:func:`pipeline.synthetic.room.room_noise`) over the recording's
  gated digital silence.

The truth is the shift: the recording's own motion-to-sound lag (about one video frame) is not in
it, so a benchmark measures it on the unshifted recording and adds it.

Shapes: ``weights (F, K)`` at ``fps``; ``controls (F, 6)``; ``markers (F, M, 3)`` mm.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import signal

from pipeline.artifacts import RawTake
from pipeline.formats.wav import read_wav
from pipeline.mocap import markerset
from pipeline.synthetic.corpus import NOISE_MM, apply_pose, bump, face_motion, head_pose_track, marker_gaps
from pipeline.synthetic.room import room_noise

__all__ = ["CONTROLS", "Recording", "SpeechTake", "facegood_controls", "load_facegood", "make_speech_take",
           "speech_share"]

CONTROLS = ("jaw", "round", "close", "spread", "lower_lip_down", "upper_lip_up")

_LABELS = markerset.LABELS
_IDX = {label: i for i, label in enumerate(_LABELS)}


@dataclass(frozen=True)
class Recording:
    """Real speech and the mouth motion recorded with it, in sync."""

    name: str
    controls: np.ndarray     # (F, 6) in CONTROLS order, 0..1, frame i at t = i / fps
    fps: float
    audio: np.ndarray        # (S,) float64 in [-1, 1]
    audio_rate: int

    @property
    def duration_s(self) -> float:
        return min(self.controls.shape[0] / self.fps, self.audio.size / self.audio_rate)


@dataclass(frozen=True)
class SpeechTake:
    """One generated capture take and its WAV, with the truth."""

    markers: np.ndarray      # (F, M, 3) mm, world frame, NaN in gaps
    labels: tuple[str, ...]
    rate: float
    audio: np.ndarray        # (S,) float64
    audio_rate: int
    offset_ms: float         # the shift applied (the recording's own lag not included)
    window_s: tuple[float, float]   # the stretch of the recording the capture covers

    def raw_take(self, *, wav: str = "speech.wav") -> RawTake:
        """The take as ingest gives it: markers, validity, the mono audio (float32)."""
        valid = np.isfinite(self.markers).all(axis=2)
        return RawTake(markers=self.markers, valid=valid, analogs=np.zeros((0, 0)),
                       audio=self.audio.astype(np.float32), labels=self.labels, rate=self.rate,
                       frames=int(self.markers.shape[0]), audio_rate=self.audio_rate, wav=wav)


def facegood_controls(weights: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """The six mouth controls from FACEGOOD rig weights (F, K) and their channel names.

    jaw: ``mouth_stretch_c`` (FACEGOOD's jawOpen); round: funnel (mean of the four) and
    ``mouth_oh_c``; close: lip suck (mean of the four); spread: ``mouth_lipCornerPull``;
    lower/upper lip: ``mouth_lowerLipDepress`` / ``mouth_upperLipRaise`` (means of the sides).
    """
    w = np.asarray(weights, dtype=float)
    index = {str(n): i for i, n in enumerate(names)}

    def mean(*channels: str) -> np.ndarray:
        missing = [c for c in channels if c not in index]
        if missing:
            raise ValueError(f"weights: no channel {missing[0]!r}")
        return np.mean([w[:, index[c]] for c in channels], axis=0)

    funnel = mean("mouth_funnel_dl", "mouth_funnel_dr", "mouth_funnel_ul", "mouth_funnel_ur")
    controls = np.stack([
        mean("mouth_stretch_c"),
        np.clip(0.8 * funnel + 0.5 * mean("mouth_oh_c"), 0.0, 1.0),
        mean("mouth_suck_dl", "mouth_suck_dr", "mouth_suck_ul", "mouth_suck_ur"),
        mean("mouth_lipCornerPull_l", "mouth_lipCornerPull_r"),
        mean("mouth_lowerLipDepress_l", "mouth_lowerLipDepress_r"),
        mean("mouth_upperLipRaise_l", "mouth_upperLipRaise_r"),
    ], axis=1)
    return np.clip(controls, 0.0, 1.0)


def load_facegood(npz: str | Path, wav: str | Path) -> Recording:
    """A FACEGOOD take of ``shared/data/speech``: its weights (``.npz``) and WAV."""
    with np.load(npz) as data:
        weights, names, fps = data["weights"], [str(n) for n in data["names"]], float(data["fps"])
    audio = read_wav(wav)
    mono = audio.audio if audio.audio.ndim == 1 else audio.audio.mean(axis=1)
    return Recording(name=Path(npz).stem, controls=facegood_controls(weights, names), fps=fps,
                     audio=np.asarray(mono, dtype=float), audio_rate=int(audio.rate))


def speech_share(rec: Recording, t0: float, t1: float) -> float:
    """Share of [t0, t1) (recording seconds) where the recording's audio is not gated silence."""
    a = rec.audio[max(0, round(t0 * rec.audio_rate)):max(0, round(t1 * rec.audio_rate))]
    if a.size == 0:
        return 0.0
    hop = max(1, rec.audio_rate // 100)
    n = a.size // hop
    frames = np.abs(a[:n * hop]).reshape(n, hop).max(axis=1)
    return float(np.mean(frames > 1e-4))


def _smooth_noise(rng: np.random.Generator, n: int, rate: float, corner_hz: float) -> np.ndarray:
    """Unit-variance noise low-passed at ``corner_hz``."""
    if n < 16:
        return np.zeros(n)
    x = rng.normal(0.0, 1.0, n + 64)
    sos = signal.butter(2, min(corner_hz / (rate / 2), 0.99), output="sos")
    y = signal.sosfiltfilt(sos, x)[32:32 + n]
    return y / max(float(np.std(y)), 1e-12)


def _bumps(t: np.ndarray, rng: np.random.Generator, per_s: float, width_s: tuple[float, float]) -> np.ndarray:
    """A sum of smooth 0..1 bumps at random times (Poisson, ``per_s`` a second)."""
    out = np.zeros_like(t)
    duration = float(t[-1] - t[0]) if t.size else 0.0
    for _ in range(int(rng.poisson(per_s * duration))):
        c = float(rng.uniform(t[0], t[-1]))
        out += bump(t, c, 0.5 * float(rng.uniform(*width_s)))
    return np.clip(out, 0.0, 1.0)


def _nuisance(face: np.ndarray, t: np.ndarray, rng: np.random.Generator, rate: float, scale_mm: float) -> None:
    """Speech-unrelated mouth motion of about ``scale_mm``, added in place (head frame)."""
    if scale_mm <= 0:
        return
    n = t.size
    drift = scale_mm * _smooth_noise(rng, n, rate, 0.3)                    # slow jaw drift
    swallow = 2.5 * scale_mm * _bumps(t, rng, 0.08, (0.5, 0.9))           # jaw and lips up and back
    smile = 2.5 * scale_mm * _bumps(t, rng, 0.15, (1.0, 2.5))             # corners out and up
    for label, w in (("CHIN", 1.0), ("JAW_L", 0.9), ("JAW_R", 0.9), ("LIP_LO_MID", 0.8),
                     ("LIP_LO_L", 0.8), ("LIP_LO_R", 0.8)):
        m = _IDX[label]
        face[:, m, 1] += w * (drift + swallow)
        face[:, m, 2] -= 0.5 * w * swallow
    for side, sign in (("L", 1.0), ("R", -1.0)):
        m = _IDX[f"MOUTH_CORNER_{side}"]
        face[:, m, 0] += sign * smile
        face[:, m, 1] += 0.6 * smile
        for lip in (f"LIP_UP_{side}", f"LIP_LO_{side}"):
            face[:, _IDX[lip], 0] += 0.4 * sign * smile


def make_speech_take(rec: Recording, *, start_s: float, duration_s: float, offset_ms: float,
                     rate: float = 100.0, seed: int = 0, nuisance_mm: float = 1.0,
                     noise_dbfs: float = -55.0, gaps: bool = True) -> SpeechTake:
    """A capture take of ``rec`` from ``start_s`` for ``duration_s``, its WAV ``offset_ms`` late.

    Parameters
    ----------
    rec : Recording
    start_s, duration_s : float
        The stretch of the recording the capture covers (recording seconds).
    offset_ms : float
        The WAV's first sample is at C3D time ``offset_ms / 1000`` (positive: the audio starts
        later). Before the recording's start or after its end the WAV holds room noise only.
    rate : float
        Capture rate (Hz); the weights are interpolated linearly to it.
    seed : int
        Everything random (nuisance motion, head motion, noise, gaps, the WAV's tail).
    nuisance_mm : float
        Scale of the speech-unrelated mouth motion (0: none).
    noise_dbfs : float
        Room noise level added to the whole WAV (``-inf``: none).
    gaps : bool
        Marker gaps as in the generated corpus.

    Returns
    -------
    SpeechTake
    """
    if duration_s <= 0 or rate <= 0:
        raise ValueError(f"duration_s, rate: expected > 0, got {duration_s}, {rate}")
    rng = np.random.default_rng(seed)
    n_frames = max(2, math.floor(duration_s * rate))
    t = np.arange(n_frames) / rate
    t_rec = start_s + t
    src_t = np.arange(rec.controls.shape[0]) / rec.fps
    controls = np.stack([np.interp(t_rec, src_t, rec.controls[:, k], left=0.0, right=0.0)
                         for k in range(rec.controls.shape[1])], axis=1)
    face = face_motion(controls[:, :4], np.zeros(n_frames), np.zeros(n_frames))
    for side in ("L", "R", "MID"):
        face[:, _IDX[f"LIP_LO_{side}"], 1] -= 4.0 * controls[:, 4]
        face[:, _IDX[f"LIP_UP_{side}"], 1] += 3.0 * controls[:, 5]
    _nuisance(face, t, rng, rate, nuisance_mm)
    pose = head_pose_track(t, rng, still_s=0.3)
    markers = apply_pose(pose, face) + rng.normal(0.0, NOISE_MM, face.shape)
    if gaps:
        markers[marker_gaps(n_frames, rng, long_gap=False, rate=rate)] = np.nan

    # the WAV: sample 0 at C3D time offset, i.e. recording time start_s + offset; to the take's end
    # plus 0.1-0.5 s
    off_s = offset_ms / 1000.0
    wav_s = duration_s + float(rng.uniform(0.1, 0.5)) - off_s
    n_audio = max(1, round(wav_s * rec.audio_rate))
    first = round((start_s + off_s) * rec.audio_rate)
    audio = np.zeros(n_audio)
    lo, hi = max(first, 0), min(first + n_audio, rec.audio.size)
    if hi > lo:
        audio[lo - first:hi - first] = rec.audio[lo:hi]
    if math.isfinite(noise_dbfs):
        audio += room_noise(n_audio, rec.audio_rate, level_dbfs=noise_dbfs, rng=rng)
    return SpeechTake(markers=markers, labels=tuple(_LABELS), rate=float(rate), audio=audio,
                      audio_rate=int(rec.audio_rate), offset_ms=float(offset_ms),
                      window_s=(float(start_s), float(start_s + duration_s)))
