"""The signals audio/motion synchronisation compares: articulator features and speech features.

Both sides are sampled at one feature rate (100 Hz by default) from their own time zero, and
band-passed to the syllable rates (0.5-12 Hz), where speech moves the mouth and modulates the
sound; slower motion (a jaw drifting, a smile, the head settling) and the room's steady noise
fall outside.

- :func:`articulator_features`: lip aperture (middle and sides), mouth width and jaw opening,
  from head-stabilised markers, each the distance between two marker groups (so the head frame's
  orientation does not matter);
- :func:`speech_features`: log energies of the 80-900 Hz (voicing, F1), 900-4000 Hz (F2, F3) and
  4-8 kHz (frication) bands and the whole band, and the spectral flux (onsets), from a short-time
  Fourier transform (25 ms Hann windows);
- :func:`leading_component`: one weighted combination of a side's features, weighted from the take
  itself (the first principal component of the z-scored features, which needs no lag).

Shapes: ``face (F, M, 3)`` mm at the capture rate, ``audio (S,)``, features ``(N,)`` at ``rate``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from scipy import signal

from pipeline.mocap.resample import interpolate_nan, resample_signal

__all__ = ["BAND_HZ", "FEATURE_RATE", "articulator_features", "bandpass", "leading_component", "speech_features"]

FEATURE_RATE = 100.0
BAND_HZ = (0.5, 12.0)   # syllable rates: what speech moves and modulates
_SPEECH_BANDS = {"low": (80.0, 900.0), "mid": (900.0, 4000.0), "high": (4000.0, 8000.0)}


def bandpass(x: np.ndarray, rate: float, band: tuple[float, float] = BAND_HZ) -> np.ndarray:
    """Zero-phase Butterworth band-pass of a (N,) signal (high-pass only where the top is above
    Nyquist); the mean is removed first and the ends are padded by reflection."""
    x = np.asarray(x, dtype=float) - float(np.mean(x))
    lo, hi = band
    nyq = rate / 2
    if x.size < 16:
        return x
    if hi < 0.95 * nyq:
        sos = signal.butter(2, [lo, hi], "bandpass", fs=rate, output="sos")
    else:
        sos = signal.butter(2, lo, "highpass", fs=rate, output="sos")
    pad = min(x.size - 1, round(2 * rate / lo))
    return signal.sosfiltfilt(sos, x, padlen=pad)


def _distance(face: np.ndarray, index: Mapping[str, int], a: Sequence[str], b: Sequence[str]) -> np.ndarray | None:
    if not all(n in index for n in (*a, *b)):
        return None
    pa = np.mean([face[:, index[n]] for n in a], axis=0)
    pb = np.mean([face[:, index[n]] for n in b], axis=0)
    return np.linalg.norm(pa - pb, axis=1)


_ARTICULATORS: tuple[tuple[str, tuple[tuple[tuple[str, ...], tuple[str, ...]], ...]], ...] = (
    ("lips_mid", ((("LIP_UP_MID",), ("LIP_LO_MID",)),)),
    ("lips_side", ((("LIP_UP_L", "LIP_UP_R"), ("LIP_LO_L", "LIP_LO_R")),)),
    ("width", ((("MOUTH_CORNER_L",), ("MOUTH_CORNER_R",)),)),
    ("jaw", ((("CHIN",), ("NOSE_BRIDGE",)), (("CHIN",), ("NOSE_TIP",)), (("CHIN",), ("JAW_L", "JAW_R")))),
)


def articulator_features(face: np.ndarray, labels: Sequence[str], rate: float, *, n_out: int,
                         out_rate: float = FEATURE_RATE) -> dict[str, np.ndarray]:
    """Lip aperture (middle, sides), mouth width and jaw opening, band-passed, at ``out_rate``.

    Parameters
    ----------
    face : (F, M, 3) ndarray
        Head-stabilised markers (mm), NaN where missing.
    labels : M labels
        The marker set's names (``LIP_UP_MID``, ``MOUTH_CORNER_L``, ``CHIN``, ...).
    rate : float
        Capture rate (Hz).
    n_out : int
        Output samples; sample k is at C3D time ``k / out_rate``.

    Returns
    -------
    dict name -> (n_out,) ndarray, z-scored; only the features whose markers exist, are present
    in at least half the frames and move. Empty when none does.
    """
    face = np.asarray(face, dtype=float)
    if face.ndim != 3 or face.shape[2] != 3 or face.shape[1] != len(labels):
        raise ValueError(f"face: expected (F, {len(labels)}, 3), got {face.shape}")
    index = {label: i for i, label in enumerate(labels)}
    out: dict[str, np.ndarray] = {}
    for name, choices in _ARTICULATORS:
        for a, b in choices:
            d = _distance(face, index, a, b)
            x = None if d is None else interpolate_nan(d)
            if x is None or x.size < 4 or np.std(x) < 1e-6:
                continue
            y = bandpass(resample_signal(x, rate, out_rate, n_out), out_rate)
            if np.std(y) > 1e-9:
                out[name] = y / np.std(y)
            break
    return out


def speech_features(audio: np.ndarray, rate: float, *, n_out: int,
                    out_rate: float = FEATURE_RATE) -> dict[str, np.ndarray]:
    """Band log-energies, whole-band log-energy and spectral flux of speech, at ``out_rate``.

    Each log energy is floored 6 dB above its own 5th percentile (the room's noise does not
    modulate with speech), band-passed and z-scored. The flux is the sum over 80 Hz-8 kHz of the
    log spectrum's rises from one frame to the next (an onset detector), band-passed likewise.
    Bands above 0.9 of the Nyquist frequency are left out.

    Parameters
    ----------
    audio : (S,) ndarray
        Mono samples at ``rate`` Hz.
    n_out : int
        Output samples; sample k is centred at audio time ``k / out_rate``.

    Returns
    -------
    dict name -> (n_out,) ndarray: ``low``, ``mid``, ``high``, ``energy``, ``flux`` (those the
    rate allows and that vary).
    """
    x = np.asarray(audio, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"audio: expected (S,), got {x.shape}")
    hop = rate / out_rate
    win = max(16, 1 << math.ceil(math.log2(0.025 * rate)))
    if x.size < win or n_out < 4:
        return {}
    centres = np.round(np.arange(n_out) * hop).astype(int)
    padded = np.pad(x - x.mean(), (win // 2, win // 2 + 1))
    frames = np.lib.stride_tricks.sliding_window_view(padded, win)[np.clip(centres, 0, x.size - 1)]
    spec = np.abs(np.fft.rfft(frames * np.hanning(win), axis=1)) ** 2
    freq = np.fft.rfftfreq(win, 1.0 / rate)
    nyq = rate / 2
    out: dict[str, np.ndarray] = {}

    def add(name: str, power: np.ndarray) -> None:
        db = 10 * np.log10(power + 1e-12)
        db = np.maximum(db, np.percentile(db, 5) + 6.0)
        y = bandpass(db, out_rate)
        if np.std(y) > 1e-9:
            out[name] = y / np.std(y)

    for name, (lo, hi) in _SPEECH_BANDS.items():
        if lo < 0.9 * nyq:
            band = (freq >= lo) & (freq < min(hi, 0.95 * nyq))
            add(name, spec[:, band].sum(axis=1))
    speech = (freq >= 80) & (freq < min(8000.0, 0.95 * nyq))
    add("energy", spec[:, speech].sum(axis=1))
    logspec = np.log10(spec[:, speech] + 1e-10 * max(float(spec.max()), 1e-30))
    flux = np.concatenate([[0.0], np.maximum(np.diff(logspec, axis=0), 0.0).sum(axis=1)])
    y = bandpass(flux, out_rate)
    if np.std(y) > 1e-9:
        out["flux"] = y / np.std(y)
    return out


def leading_component(features: Mapping[str, np.ndarray], *,
                      sign_of: str | None = None) -> tuple[np.ndarray, dict[str, float]]:
    """The first principal component of z-scored features, and each feature's weight.

    The weights come from how the features move together in the take (no lag involved), so
    features that follow speech alike (jaw and lips) add up and one that moves on its own
    (a smile in the mouth's width) weighs little. The component's sign is that of feature
    ``sign_of`` (or of the largest weight).

    Returns
    -------
    (N,) ndarray, unit variance, and name -> weight.
    """
    names = list(features)
    if not names:
        raise ValueError("features: none")
    z = np.stack([features[n] for n in names])
    if len(names) == 1:
        return z[0] / max(float(np.std(z[0])), 1e-12), {names[0]: 1.0}
    cov = np.cov(z)
    _, vecs = np.linalg.eigh(cov)
    w = vecs[:, -1]
    ref = names.index(sign_of) if sign_of in names else int(np.argmax(np.abs(w)))
    if w[ref] < 0:
        w = -w
    y = w @ z
    return y / max(float(np.std(y)), 1e-12), {n: round(float(v), 4) for n, v in zip(names, w, strict=True)}
