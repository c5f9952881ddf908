"""Where the mesh is in each frame of a sentence: deformed by the displacements, moved by the
head pose, at the render's frame rate. Numpy and scipy only.

Shapes: ``rest_vertices (V, 3)``, ``weights (V, K)``, ``displacements (F, K, 3)`` (character
units), ``head_pose (F, 4, 4)`` (column-vector convention, ``x_world = head_pose @ x``),
``vertices (F, V, 3)`` float32 posed (deformed, then moved by the head pose).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

# Two temporary homes on this branch, switched at merge: the one skinning function lives with the
# retarget stage here (pipeline.characters.skinning.deform after the characters move), and
# resample_motion below is the render's own (pipeline.mocap.resample's after the mocap move).
from pipeline.characters.skinning import deform

__all__ = ["posed_vertices", "resample_motion"]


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


def resample_motion(
    displacements: np.ndarray,
    head_pose: np.ndarray | None,
    *,
    source_fps: float,
    fps: float,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Resample a clip from ``source_fps`` to ``fps`` (linear; head rotations by slerp).

    Frame 0 stays at time 0; the result ends at or before the clip's last sample.

    Parameters
    ----------
    displacements : (F, K, 3) array_like
    head_pose : (F, 4, 4) array_like or None

    Returns
    -------
    displacements : (F', K, 3) float64
    head_pose : (F', 4, 4) float64 or None
    """
    d = np.asarray(displacements, dtype=np.float64)
    if d.ndim != 3 or d.shape[2] != 3 or d.shape[0] < 1:
        raise ValueError(f"`displacements` must have shape (F, K, 3) with F > 0, got {d.shape}")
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
