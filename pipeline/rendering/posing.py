"""Where the mesh is in each frame of a sentence: deformed by the displacements, moved by the
head pose. Numpy and scipy only (the render's
resampling to its frame rate is :func:`pipeline.mocap.resample.resample_linear`).

Shapes: ``rest_vertices (V, 3)``, ``weights (V, K)``, ``displacements (F, K, 3)`` (character
units), ``head_pose (F, 4, 4)`` (column-vector convention, ``x_world = head_pose @ x``),
``vertices (F, V, 3)`` float32 posed (deformed, then moved by the head pose).
"""

from __future__ import annotations

import numpy as np

from pipeline.characters.skinning import deform

__all__ = ["posed_vertices"]


def posed_vertices(
    rest_vertices: np.ndarray,
    weights: np.ndarray,
    displacements: np.ndarray,
    head_pose: np.ndarray | None = None,
) -> np.ndarray:
    """Deformed vertices moved by the head pose: ``H_f (v_0 + W d_f)``.

    Parameters
    ----------
    rest_vertices : (V, 3) array_like
    weights : (V, K) array_like
    displacements : (F, K, 3) array_like
    head_pose : (F, 4, 4) array_like, optional
        None: no head motion.

    Returns
    -------
    (F, V, 3) float32 ndarray
    """
    vertices = deform(rest_vertices, weights, displacements)
    if head_pose is None:
        return vertices
    h = np.asarray(head_pose, dtype=np.float32)
    if h.shape != (len(vertices), 4, 4):
        raise ValueError(f"`head_pose` must have shape ({len(vertices)}, 4, 4), got {h.shape}")
    posed = np.matmul(vertices, h[:, :3, :3].transpose(0, 2, 1))
    posed += h[:, None, :3, 3]
    return posed
