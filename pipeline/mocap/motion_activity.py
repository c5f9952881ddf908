"""Speech activity from the mouth's motion, for takes without audio (motion only).

A take that declares no WAV (or whose WAV is missing or silent) and gives no ``ranges`` is
segmented by how fast its mouth moves: the head-stabilised speed of the lips, mouth corners,
chin and jaw markers (chosen by their Table 1 *role*, so any marker set that declares or guesses
roles works), smoothed, is an activity envelope whose regions are found by the same hysteresis
as the audio's (:func:`pipeline.mocap.segmentation.detect_speech`) and grouped into the take's
sentences by their pauses (:func:`pipeline.mocap.segmentation.assign_sentences`). Speech moves
the mouth at tens of mm/s; a mouth at rest moves at the marker noise's fraction of a mm/s, so the
envelope's range in dB is wide wherever the actor pauses between sentences.

Shapes: ``face (F, M, 3)`` head-stabilised markers in mm at the capture rate, NaN where missing;
the envelope ``(F,)`` in mm/s at the capture rate. Times in C3D seconds.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from scipy.ndimage import gaussian_filter1d

from pipeline.mocap.segmentation import detect_speech

__all__ = ["MOUTH_ROLES", "motion_regions", "mouth_columns", "mouth_speed"]

# Table 1 roles whose markers move with speech: the lips, the mouth's corners, the chin and jaw.
MOUTH_ROLES = frozenset({
    "LIP_UP_MID", "LIP_LO_MID", "LIP_UP_L", "LIP_UP_R", "LIP_LO_L", "LIP_LO_R",
    "MOUTH_CORNER_L", "MOUTH_CORNER_R", "CHIN", "JAW_L", "JAW_R",
})


def mouth_columns(labels: Sequence[str], roles: Mapping[str, str] | None = None) -> list[int]:
    """Indices of the markers whose role is in :data:`MOUTH_ROLES`.

    Parameters
    ----------
    labels : sequence of M str
        The take's labels, in its column order.
    roles : mapping of label to Table 1 role, optional
        The marker set's roles (``markerset.roles``); absent: each label is its own role (Table 1).
    """
    roles = {label: label for label in labels} if roles is None else roles
    return [i for i, label in enumerate(labels) if roles.get(label) in MOUTH_ROLES]


def mouth_speed(face: np.ndarray, rate: float, columns: Sequence[int], *, smooth_s: float = 0.03) -> np.ndarray:
    """The mouth markers' mean speed (mm/s) per frame, from positions Gaussian-smoothed over time.

    The positions are smoothed (std ``smooth_s``) before they are differentiated: marker noise of
    0.15 mm at 100 Hz alone is a speed of about 20 mm/s, as fast as speech moves the lips, and the
    smoothing takes it to a few mm/s. A marker's gaps are bridged linearly; a marker missing in
    every frame is left out.

    Raises
    ------
    ValueError
        ``face`` is not (F, M, 3), ``rate`` not positive, ``columns`` empty or out of range, or
        every marker of ``columns`` missing in every frame.
    """
    face = np.asarray(face, dtype=float)
    if face.ndim != 3 or face.shape[2] != 3:
        raise ValueError(f"`face` must have shape (F, M, 3), got {face.shape}")
    if not rate > 0:
        raise ValueError(f"`rate` must be positive, got {rate!r}")
    cols = list(columns)
    if not cols or min(cols) < 0 or max(cols) >= face.shape[1]:
        raise ValueError(f"`columns` must name 1..{face.shape[1]} markers of `face`, got {cols}")
    n = face.shape[0]
    frames = np.arange(n)
    tracks = []
    for c in cols:
        xyz = face[:, c]
        ok = np.isfinite(xyz).all(axis=1)
        if ok.sum() < 2:
            continue
        filled = np.stack([np.interp(frames, frames[ok], xyz[ok, k]) for k in range(3)], axis=1)
        tracks.append(gaussian_filter1d(filled, smooth_s * rate, axis=0) if smooth_s > 0 else filled)
    if not tracks:
        raise ValueError("every mouth marker is missing in (almost) every frame")
    pts = np.stack(tracks, axis=1)                                  # (F, K, 3)
    return np.linalg.norm(np.gradient(pts, axis=0), axis=2).mean(axis=1) * rate


def motion_regions(face: np.ndarray, labels: Sequence[str], rate: float, *,
                   roles: Mapping[str, str] | None = None, vad_high: float = 0.6, vad_low: float = 0.5,
                   min_range_db: float = 12.0, min_speech_s: float = 0.08, merge_gap_s: float = 0.3,
                   smooth_s: float = 0.03) -> np.ndarray:
    """Regions where the mouth moves as in speech, ``(R, 2)`` C3D seconds ``[start, end)``.

    Hysteresis on the mouth's speed in dB (:func:`pipeline.mocap.segmentation.detect_speech`,
    floor its 10th percentile): a region starts above ``floor + vad_high * range`` and lasts
    while above ``floor + vad_low * range``; pauses shorter than ``merge_gap_s`` are merged and
    regions shorter than ``min_speech_s`` dropped. ``(0, 2)`` when the speed's range is below
    ``min_range_db`` (a still mouth, or one that never rests).

    Raises
    ------
    ValueError
        No marker has a mouth role (the message lists the roles looked for), or as
        :func:`mouth_speed`.
    """
    cols = mouth_columns(labels, roles)
    if not cols:
        raise ValueError(f"no marker has a mouth role ({', '.join(sorted(MOUTH_ROLES))}): declare "
                         "markerset.roles for the lips and jaw")
    speed = mouth_speed(face, rate, cols, smooth_s=smooth_s)
    return detect_speech(speed, rate, vad_high=vad_high, vad_low=vad_low, min_snr_db=min_range_db,
                         min_speech_s=min_speech_s, merge_gap_s=merge_gap_s)
