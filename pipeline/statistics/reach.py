"""How far a take's mouth motion reaches over the mesh: a bad rig moves the legs with the lips.

Shapes: ``rest_vertices (V, 3)``, ``weights (V, K)``, ``displacements (F, K, 3)`` character units,
``vertex_region (V,)`` int (index into the rig's regions, -1 none), ``mouth (M,)`` feature point
rows. The QA check :class:`pipeline.qa.checks.MouthReach` judges the figures.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["MOVING_SHARE", "mouth_reach"]

MOVING_SHARE = 0.1  # a vertex moves with the mouth when it moves this share of the mouth's largest motion


def mouth_reach(
    rest_vertices: np.ndarray,
    weights: np.ndarray,
    displacements: np.ndarray,
    mouth: Sequence[int],
    feature_vertex: np.ndarray,
    vertex_region: np.ndarray,
    *,
    size: float,
    moving_share: float = MOVING_SHARE,
    block: int = 64,
) -> dict[str, Any]:
    """Which vertices the mouth feature points' motion moves, and how far they are from the mouth.

    Each vertex's motion from the mouth feature points alone (their weights times their
    displacements, the other feature points held still) at its largest over the frames; a vertex
    *moves* when that is at least ``moving_share`` of the largest mouth feature point motion.

    Parameters
    ----------
    rest_vertices : (V, 3) ndarray
    weights : (V, K) ndarray
    displacements : (F, K, 3) ndarray
    mouth : (M,) sequence of int
        The mouth feature points (rows of ``weights``' columns).
    feature_vertex : (K,) int ndarray
        Each feature point's vertex (the mouth's centre is its mouth vertices' mean).
    vertex_region : (V,) int ndarray
        -1 for a vertex in no region (not part of the head's regions).
    size : float
        The head's size (:func:`pipeline.statistics.rest_size` of the feature points).

    Returns
    -------
    dict
        ``reach`` (the farthest moving vertex from the mouth's centre, in ``size`` units; None
        without mouth points or motion), ``farthest_vertex``, ``n_moving``,
        ``n_moving_outside_regions`` (moving vertices in no region), ``moving_share``.
    """
    w = np.asarray(weights, dtype=np.float64)
    d = np.asarray(displacements, dtype=np.float64)
    rest = np.asarray(rest_vertices, dtype=np.float64)
    m = np.asarray(list(mouth), dtype=np.int64)
    if w.ndim != 2 or d.ndim != 3 or d.shape[1:] != (w.shape[1], 3) or rest.shape != (w.shape[0], 3):
        raise ValueError(f"Expected `rest_vertices` (V, 3), `weights` (V, K), `displacements` (F, K, 3); got "
                         f"{rest.shape}, {w.shape}, {d.shape}")
    out: dict[str, Any] = {"reach": None, "farthest_vertex": None, "n_moving": 0, "n_moving_outside_regions": 0,
                           "moving_share": moving_share}
    if len(m) == 0 or d.shape[0] == 0 or not size > 0:
        return out
    dm = np.nan_to_num(d[:, m])                                      # (F, M, 3)
    peak = float(np.linalg.norm(dm, axis=2).max())
    if peak == 0:
        return out
    motion = np.zeros(len(rest))
    wm = w[:, m]                                                     # (V, M)
    for f0 in range(0, len(dm), block):
        moved = np.einsum("vm,fmc->fvc", wm, dm[f0:f0 + block])      # (Fb, V, 3)
        motion = np.maximum(motion, np.linalg.norm(moved, axis=2).max(0))
    moving = np.flatnonzero(motion >= moving_share * peak)
    centre = rest[np.asarray(feature_vertex, dtype=np.int64)[m]].mean(0)
    distance = np.linalg.norm(rest[moving] - centre, axis=1) / size
    far = int(np.argmax(distance))
    out.update({"reach": float(distance[far]), "farthest_vertex": int(moving[far]), "n_moving": len(moving),
                "n_moving_outside_regions": int((np.asarray(vertex_region)[moving] < 0).sum())})
    return out
