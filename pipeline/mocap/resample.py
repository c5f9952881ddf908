"""Resampling in time: motion ``(F, ...)`` (markers ``(F, M, 3)``, displacements ``(F, K, 3)``),
rigid poses ``(F, 4, 4)``, audio ``(S,)`` and 1-D analysis signals ``(N,)``.

Two families:

- **band-limited**, for capture-rate motion into clips (:func:`resample_motion`,
  :func:`resample_poses`): output sample ``k`` is at time ``start_frame / rate + k / fps``; no
  aliasing (polyphase filtering, or a low-pass then a cubic);
- **linear**, for clips already at an output rate (:func:`resample_linear`): frame 0 stays at
  time 0, translations and displacements interpolated linearly, rotations by slerp.

Audio: :func:`resample_audio` changes the sample rate, :func:`clip_audio` cuts a stretch of C3D
time out of a recording on its own clock (offset and drift). :func:`resample_signal` puts a
smooth signal on an analysis grid; :func:`interpolate_nan` bridges missing samples.

Audio limits, checked from a WAV's header before it is read (:func:`pipeline.formats.wav.read_wav`)
and again before a take's audio is resampled (:func:`audio_problem`, :func:`peak_problem`), so
that a damaged header cannot make a multi-gigabyte allocation and garbage is not aligned as
speech:

- sample rate within :data:`AUDIO_RATES`, 8 kHz (telephone speech) to 384 kHz (the highest
  studio rate): a header saying 1 Hz or 100 Hz is damaged, not a recording;
- at most :data:`MAX_AUDIO_S` (one hour) and :data:`MAX_AUDIO_SAMPLES` samples over all channels
  (2**28: 1 GiB as float32, 46 minutes of 48 kHz stereo), at most :data:`MAX_AUDIO_CHANNELS`;
- samples finite and within :data:`MAX_SAMPLE_PEAK` (16, +24 dB over full scale): float samples
  at 1e30, or float files holding integer-scaled samples (full scale 32768), are not audio as
  written.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
from scipy import signal
from scipy.interpolate import make_interp_spline
from scipy.spatial.transform import Rotation, Slerp

__all__ = [
    "AUDIO_RATES",
    "MAX_AUDIO_CHANNELS",
    "MAX_AUDIO_S",
    "MAX_AUDIO_SAMPLES",
    "MAX_SAMPLE_PEAK",
    "audio_problem",
    "clip_audio",
    "interpolate_nan",
    "peak_problem",
    "resample_audio",
    "resample_linear",
    "resample_motion",
    "resample_poses",
    "resample_signal",
]

AUDIO_RATES = (8000, 384000)        # Hz, the plausible recording rates (inclusive)
MAX_AUDIO_S = 3600.0                # one hour
MAX_AUDIO_SAMPLES = 1 << 28         # frames x channels: 1 GiB as float32
MAX_AUDIO_CHANNELS = 64             # a multitrack recorder's polyphonic WAV
MAX_SAMPLE_PEAK = 16.0              # full scale is 1: +24 dB over it


def audio_problem(rate: float, frames: int, channels: int) -> str | None:
    """Why audio of this rate, length and channel count cannot be used (the limits of the module
    docstring), or None. Cheap: for a header, before anything is read or allocated.

    Examples
    --------
    >>> audio_problem(1, 44100, 1)
    'sample rate 1 Hz is outside the plausible 8000..384000 Hz of a recording (a damaged header?)'
    >>> audio_problem(48000, 48000 * 60, 2) is None
    True
    """
    lo, hi = AUDIO_RATES
    if not (math.isfinite(rate) and lo <= rate <= hi):
        return f"sample rate {rate:g} Hz is outside the plausible {lo}..{hi} Hz of a recording (a damaged header?)"
    if not 1 <= channels <= MAX_AUDIO_CHANNELS:
        return f"{channels} channels: expected 1 to {MAX_AUDIO_CHANNELS} (a damaged header?)"
    if frames / rate > MAX_AUDIO_S:
        return (f"{frames / rate / 60:.1f} minutes of audio, more than the {MAX_AUDIO_S / 60:g}-minute limit "
                "of a take's recording; cut the recording to the take")
    if frames * channels > MAX_AUDIO_SAMPLES:
        return (f"{frames} samples x {channels} channels is more than the {MAX_AUDIO_SAMPLES} samples "
                f"a take's audio may hold ({frames / rate / 60:.1f} minutes); cut the recording to the take "
                "or keep only the channels used")
    return None


def peak_problem(peak: float) -> str | None:
    """Why samples whose largest magnitude is ``peak`` are not audio (non-finite, or above
    :data:`MAX_SAMPLE_PEAK` where full scale is 1), or None."""
    if not math.isfinite(peak):
        return "the audio holds non-finite samples (NaN or infinity)"
    if peak > MAX_SAMPLE_PEAK:
        return (f"samples reach {peak:.3g} where full scale is 1 (more than the {MAX_SAMPLE_PEAK:g} limit): not "
                "audio as written (float samples scaled as integers, or garbage); re-export it as PCM")
    return None


def interpolate_nan(x: np.ndarray, *, max_missing: float = 0.5) -> np.ndarray | None:
    """(N,) samples with NaN bridged by linear interpolation; None when more than ``max_missing``
    of them is NaN."""
    x = np.asarray(x, dtype=float).copy()
    bad = ~np.isfinite(x)
    if bad.mean() > max_missing:
        return None
    if bad.any():
        idx = np.arange(x.size)
        x[bad] = np.interp(idx[bad], idx[~bad], x[~bad])
    return x


def resample_signal(x: np.ndarray, rate: float, out_rate: float, n_out: int) -> np.ndarray:
    """Cubic interpolation of a smooth (N,) signal onto ``n_out`` samples at ``out_rate``.

    Output sample ``k`` is at time ``k / out_rate``, held at the last input sample's time beyond
    it. No anti-alias filter: for signals smooth at the output rate (a mouth opening, an envelope).
    """
    t_in = np.arange(x.size) / rate
    t_out = np.clip(np.arange(n_out) / out_rate, 0.0, t_in[-1])
    return make_interp_spline(t_in, x, k=3 if x.size > 3 else 1)(t_out)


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
        # one finite sample is enough at this max_missing, so interpolate_nan never gives None here
        out = interpolate_nan(c, max_missing=1.0 - 1.0 / n_frames) if np.isfinite(c).any() else None
        return np.zeros(n_frames) if out is None else out

    flat = np.stack([filled(c) for c in flat.T], axis=1)
    ud = _rational(fps / rate)
    if ud is not None:
        y = _polyphase(flat, ud, start_frame, n_out)
    else:
        if fps < rate:
            sos = signal.butter(8, 0.45 * fps, fs=rate, output="sos")
            flat = signal.sosfiltfilt(sos, flat, axis=0)
        t_in = np.arange(n_frames) / rate
        t_out = np.clip(start_frame / rate + np.arange(n_out) / fps, 0, t_in[-1])
        y = make_interp_spline(t_in, flat, k=3 if n_frames > 3 else 1, axis=0)(t_out)
    return y.reshape((n_out, *x.shape[1:]))


def _polyphase(flat: np.ndarray, ud: tuple[int, int], start_frame: int, n_out: int) -> np.ndarray:
    """``resample_poly`` by ``up / down`` of (F, C) ``flat`` from ``start_frame``, ``n_out`` samples."""
    up, down = ud
    n_frames = flat.shape[0]
    # context on both sides keeps the filter's edges outside the output; before the take's
    # start and after its end the series is continued by odd reflection (smooth, no step)
    context = 40
    m = math.ceil(context / down)
    lo = start_frame - m * down  # aligned so that output sample m * up is start_frame
    hi = start_frame + math.ceil(n_out * down / up) + context
    pad_lo, pad_hi = max(0, -lo), max(0, hi - n_frames)
    padded = np.pad(flat, ((pad_lo, pad_hi), (0, 0)), mode="reflect", reflect_type="odd")
    y = signal.resample_poly(padded[lo + pad_lo:hi + pad_lo], up, down, axis=0, padtype="line")
    return y[m * up:m * up + n_out]


def resample_poses(head_pose: np.ndarray, rate: float, fps: float, *, start_frame: int = 0,
                   n_out: int) -> np.ndarray:
    """Rigid poses (F, 4, 4) at the output rate: translations by :func:`resample_motion`,
    rotations by slerp (re-orthonormalised first: filtered rotations are not quite rigid).

    Output sample k is at time ``start_frame / rate + k / fps``; frames without a pose (NaN) are
    skipped; with fewer than two poses the one there is (else the identity) is held.

    Returns
    -------
    (n_out, 4, 4) ndarray
    """
    hp = np.asarray(head_pose, dtype=float)
    out = np.tile(np.eye(4), (n_out, 1, 1))
    ok = np.isfinite(hp).all(axis=(1, 2))
    t_src = start_frame / rate + np.arange(n_out) / fps
    if ok.sum() < 2:
        if ok.any():
            out[:] = hp[np.flatnonzero(ok)[0]]
        return out
    out[:, :3, 3] = resample_motion(np.where(ok[:, None], hp[:, :3, 3], np.nan), rate, fps,
                                    start_frame=start_frame, n_out=n_out)
    times = np.flatnonzero(ok) / rate
    rot = hp[ok, :3, :3]
    u, _, vt = np.linalg.svd(rot)  # re-orthonormalise filtered rotations
    rot = u @ vt
    rot[np.linalg.det(rot) < 0] *= -1
    slerp = Slerp(times, Rotation.from_matrix(rot))
    out[:, :3, :3] = slerp(np.clip(t_src, times[0], times[-1])).as_matrix()
    return out


def resample_linear(
    motion: np.ndarray,
    head_pose: np.ndarray | None,
    *,
    source_fps: float,
    fps: float,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Resample a clip from ``source_fps`` to ``fps`` (linear; head rotations by slerp).

    Frame 0 stays at time 0; the result ends at or before the clip's last sample. At equal
    rates both come back unchanged (as float64).

    Parameters
    ----------
    motion : (F, K, 3) array_like
        Displacements or markers.
    head_pose : (F, 4, 4) array_like or None

    Returns
    -------
    motion : (F', K, 3) float64
    head_pose : (F', 4, 4) float64 or None
    """
    d = np.asarray(motion, dtype=np.float64)
    if d.ndim != 3 or d.shape[2] != 3 or d.shape[0] < 1:
        raise ValueError(f"`motion` must have shape (F, K, 3) with F > 0, got {d.shape}")
    if not (source_fps > 0 and fps > 0):
        raise ValueError(f"`source_fps` and `fps` must be positive, got {source_fps}, {fps}")
    if head_pose is not None and np.shape(head_pose) != (len(d), 4, 4):
        raise ValueError(f"`head_pose` must have shape ({len(d)}, 4, 4), got {np.shape(head_pose)}")
    if math.isclose(source_fps, fps, rel_tol=1e-9):
        return d, None if head_pose is None else np.asarray(head_pose, dtype=np.float64)
    n_out = math.floor((len(d) - 1) * fps / source_fps + 1e-9) + 1
    t = np.arange(n_out) * (source_fps / fps)          # in source frames
    i0 = np.minimum(np.floor(t).astype(np.int64), len(d) - 1)
    i1 = np.minimum(i0 + 1, len(d) - 1)
    a = (t - i0)[:, None, None]
    out_d = (1 - a) * d[i0] + a * d[i1]
    if head_pose is None:
        return out_d, None
    h = np.asarray(head_pose, dtype=np.float64)
    out_h = np.tile(np.eye(4), (n_out, 1, 1))
    if len(h) == 1:
        out_h[:] = h[0]
    else:
        out_h[:, :3, :3] = Slerp(np.arange(len(h)), Rotation.from_matrix(h[:, :3, :3]))(
            np.minimum(t, len(h) - 1)).as_matrix()
    out_h[:, :3, 3] = (1 - a[:, :, 0]) * h[i0, :3, 3] + a[:, :, 0] * h[i1, :3, 3]
    return out_d, out_h


def resample_audio(audio: np.ndarray, rate: int, out_rate: int) -> np.ndarray:
    """Mono audio (S,) from ``rate`` to ``out_rate`` Hz with ``scipy.signal.resample_poly``.

    Raises
    ------
    ValueError
        ``rate`` or ``out_rate`` not an integer within :data:`AUDIO_RATES`, or an output longer
        than :data:`MAX_AUDIO_SAMPLES` (checked before the filter or the output is allocated).
    """
    audio = np.asarray(audio, dtype=float)
    if audio.ndim != 1:
        raise ValueError(f"audio: expected (S,), got {audio.shape}")
    lo, hi = AUDIO_RATES
    for name, value in (("rate", rate), ("out_rate", out_rate)):
        if not (float(value).is_integer() and lo <= value <= hi):
            raise ValueError(f"{name}: expected an integer from {lo} to {hi} Hz, got {value!r}")
    if audio.size * out_rate / rate > MAX_AUDIO_SAMPLES:
        raise ValueError(f"audio: {audio.size} samples at {rate} Hz make more than {MAX_AUDIO_SAMPLES} at "
                         f"{out_rate} Hz")
    if int(rate) == int(out_rate):
        return audio.copy()
    frac = Fraction(int(out_rate), int(rate))
    return signal.resample_poly(audio, frac.numerator, frac.denominator)


def clip_audio(audio: np.ndarray, rate: int, *, t0_c: float, n_samples: int, offset_ms: float,
               drift_ppm: float) -> tuple[np.ndarray, float]:
    """Audio for C3D times ``t0_c + j / rate``, j < n_samples, corrected for offset and drift.

    ``audio`` is already at the output rate ``rate``; the drift's tiny rate change (ppm) is a
    time warp done by cubic interpolation, and samples outside the recording are zero. The time
    model is :mod:`pipeline.mocap.sync`'s: ``t_a = (t_c - offset) (1 + drift)``.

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
