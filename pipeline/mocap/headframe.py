"""The head frame: rigid head poses, markers to and from the head frame, the neutral frame.

Works in ``markers (F, M, 3)`` float64 millimetres (NaN where missing) and poses ``(F, 4, 4)``
with ``actor = pose @ head_frame``: a marker's actor-space position is its head-frame position
rotated by ``pose[:3, :3]`` and moved by ``pose[:3, 3]``. A frame with fewer than 3 head markers
has no pose (NaN).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import ndimage

from pipeline.mocap import gapfill

__all__ = ["find_neutral_frame", "head_poses", "to_actor", "to_head"]


def head_poses(
    markers: np.ndarray, head: Sequence[int], reference: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Rigid head pose of each frame against a reference head shape.

    Parameters
    ----------
    markers : (F, M, 3) ndarray
    head : sequence of K int
        Head marker indices.
    reference : (K, 3) ndarray
        Head marker positions in the head frame.

    Returns
    -------
    pose : (F, 4, 4) ndarray
        ``actor = pose @ head_frame``; NaN where fewer than 3 head markers are present.
    rms : (F,) ndarray
        Fit residual (mm), NaN without a pose.
    """
    pts = np.asarray(markers, dtype=float)[:, list(head)]
    ok = np.isfinite(pts).all(axis=2)
    rot, trans, rms = gapfill.kabsch(reference, pts, ok.astype(float))
    pose = np.zeros((pts.shape[0], 4, 4))
    pose[:, :3, :3] = rot
    pose[:, :3, 3] = trans
    pose[:, 3, 3] = 1.0
    bad = ok.sum(axis=1) < 3
    pose[bad] = np.nan
    rms[bad] = np.nan
    return pose, rms


def to_head(markers: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(F, M, 3) actor-space markers into the head frame of ``pose (F, 4, 4)``."""
    rot, trans = pose[:, :3, :3], pose[:, :3, 3]
    return np.einsum("fji,fmj->fmi", rot, markers - trans[:, None])


def to_actor(face: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(F, M, 3) head-frame markers into actor space: ``pose @ face``."""
    rot, trans = pose[:, :3, :3], pose[:, :3, 3]
    return np.einsum("fij,fmj->fmi", rot, face) + trans[:, None]


def find_neutral_frame(stable: np.ndarray, rate: float, search_s: float) -> int:
    """Lowest-motion frame among the most complete frames of the first ``search_s`` seconds.

    Parameters
    ----------
    stable : (F, M, 3) ndarray
        Head-stabilised face markers, NaN where missing.
    """
    n_frames = stable.shape[0]
    if n_frames < 3:
        return 0
    ok = np.isfinite(stable).all(axis=2)
    span = max(min(n_frames, round(search_s * rate)), 1)
    step = np.linalg.norm(np.diff(stable, axis=0), axis=2)
    good = np.isfinite(step)
    n_good = good.sum(axis=1)
    speed = np.where(good, step, 0.0).sum(axis=1) / np.maximum(n_good, 1)
    speed[n_good == 0] = 1e6
    speed = np.concatenate([speed[:1], speed])
    smooth = ndimage.uniform_filter1d(speed, max(round(0.1 * rate), 1), mode="nearest")
    count = ok[:span].sum(axis=1)
    cand = np.flatnonzero(count == count.max())
    return int(cand[np.argmin(smooth[cand])])
