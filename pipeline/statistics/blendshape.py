"""How well one sentence's blend weights reconstruct it: the figures the stats stage records.

The ``weights`` stage (planned when the corpus's ``output.deformers`` names ``blendshapes``)
writes per frame the mean driving-marker reconstruction error and the mean vertex distance to the
RBF + skinning result, both in the actor's mm (:class:`pipeline.artifacts.BlendWeights`);
:func:`blendshape_figures` reduces them to the sentence's mean and 95th percentile (markers) and
mean and max (vertices), with the solver and the shape count. A sentence whose weights item did
not succeed gets the same keys with every figure ``None`` and a ``reason`` (never a 0, which would
read as a perfect fit).

Shapes: ``marker_error_mm (F,)``, ``vertex_error_mm (F,)`` float64; ``weights (F, S)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.artifacts import BlendWeights

__all__ = ["FIGURES", "NO_WEIGHTS_REASON", "blendshape_figures"]

# the figures of a sentence's reconstruction, each None when unknown (then ``reason`` says why)
FIGURES = ("marker_error_mm", "marker_error_p95_mm", "vertex_error_mm", "vertex_error_max_mm", "method",
           "n_shapes", "converged")
NO_WEIGHTS_REASON = ("the corpus chooses the blendshapes deformer, but this sentence's weights item did not "
                     "succeed (its error is in the run summary): no reconstruction error")


def _unknown(reason: str) -> dict[str, Any]:
    return {**dict.fromkeys(FIGURES), "reason": reason}


def blendshape_figures(solved: BlendWeights | None, *, n_frames: int | None = None) -> dict[str, Any]:
    """The sentence's blendshape reconstruction figures from its weights item (mm).

    Parameters
    ----------
    solved : the sentence's :class:`~pipeline.artifacts.BlendWeights`, or None when its weights
        item failed (every figure None, ``reason`` :data:`NO_WEIGHTS_REASON`)
    n_frames : the sentence's frame count (its retarget result's); the weights must have as many

    Returns
    -------
    dict with :data:`FIGURES` and ``reason``: ``marker_error_mm`` and ``marker_error_p95_mm`` the
    mean and the 95th percentile (linear interpolation, :func:`numpy.percentile`) over frames of
    the per-frame mean driving-marker error; ``vertex_error_mm`` and ``vertex_error_max_mm`` the
    mean and the max over frames of the per-frame mean vertex distance to the skinning result;
    ``method`` the solver; ``n_shapes`` S; ``converged`` the solver's flag. Errors that are not
    finite give None figures with the reason (how many frames).

    Raises
    ------
    ValueError
        The weights have another frame count than ``n_frames`` (they are not this sentence's).

    Examples
    --------
    >>> blendshape_figures(None)["marker_error_mm"] is None
    True
    """
    if solved is None:
        return _unknown(NO_WEIGHTS_REASON)
    marker = np.asarray(solved.marker_error_mm, dtype=np.float64)
    vertex = np.asarray(solved.vertex_error_mm, dtype=np.float64)
    frames = int(solved.weights.shape[0])
    if n_frames is not None and frames != n_frames:
        raise ValueError(f"{frames} frames of blend weights, but the sentence has {n_frames}")
    if frames == 0:
        return _unknown("the weights item solved no frame: no reconstruction error")
    bad = int(np.count_nonzero(~np.isfinite(marker) | ~np.isfinite(vertex)))
    if bad:
        return _unknown(f"{bad} of {frames} frames have a reconstruction error that is not finite")
    return {
        "marker_error_mm": float(marker.mean()),
        "marker_error_p95_mm": float(np.percentile(marker, 95)),
        "vertex_error_mm": float(vertex.mean()),
        "vertex_error_max_mm": float(vertex.max()),
        "method": solved.method or None,
        "n_shapes": int(solved.weights.shape[1]),
        "converged": bool(solved.converged),
        "reason": None,
    }
