"""The frames of one sentence's render: rendered in chunks, with their EXR header attributes.

Each rendered frame ``f`` (every ``stride``-th frame at ``fps``) carries header attributes
``sentence``, ``text``, ``character``, ``characterId``, ``frame``, ``fps``, ``frameStride``; the
camera as ``view`` and ``projection`` (M44f, column-vector convention as in the rest of the
pipeline: ``clip = projection @ view @ x``) and as OpenEXR's standard ``worldToCamera`` and
``worldToNDC`` (M44f in Imath's row-vector convention, i.e. transposed). Motion vectors always
refer to frame ``f - 1`` at ``fps`` (whatever the stride). Channels and pixel conventions are in
:mod:`pipeline.rendering.gl`.
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from pipeline.rendering import gl as gl_render
from pipeline.rendering.camera import Camera
from pipeline.rendering.posing import posed_vertices

__all__ = ["character_id", "frame_attributes", "render_frames"]

_CHUNK = 32                 # frames deformed at once


def character_id(name: str) -> int:
    """A stable object id in ``[1, 2**24)`` for a character name (CRC-32 based)."""
    return zlib.crc32(name.encode("utf-8")) % (2**24 - 1) + 1


def render_frames(
    rest_vertices: np.ndarray,
    faces: np.ndarray,
    weights: np.ndarray,
    displacements: np.ndarray,
    camera: Camera,
    *,
    head_pose: np.ndarray | None = None,
    frames: Sequence[int] | np.ndarray | None = None,
    object_id: int = 1,
    timings: dict[str, float] | None = None,
    antialias: str = "fxaa",
    material: gl_render.Material | None = None,
) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """Render the given frames: yields ``(frame, channels)`` in order.

    Vertices are deformed in chunks; motion always refers to frame ``f - 1``.

    Parameters
    ----------
    rest_vertices, faces, weights, displacements, head_pose
        See :func:`posed_vertices`.
    camera : Camera
    frames : sequence of int, optional
        Increasing frame indices into ``displacements``; default every frame.
    object_id : int
    timings : dict, optional
        Accumulates seconds under ``"deform"`` and ``"render"`` (and the renderer's parts).
    antialias : {"fxaa", "none"}
    material : Material, optional
        The mesh's colour; None: grey. Both as in :class:`pipeline.rendering.gl.Renderer`.
    """
    d = np.asarray(displacements)
    n = len(d)
    idx = np.arange(n) if frames is None else np.asarray(frames, dtype=np.int64)
    if idx.ndim != 1 or (len(idx) and (idx.min() < 0 or idx.max() >= n or np.any(np.diff(idx) <= 0))):
        raise ValueError(f"`frames` must be increasing indices in [0, {n})")
    h = None if head_pose is None else np.asarray(head_pose)
    w = np.asarray(weights, dtype=np.float32)
    t = timings if timings is not None else {}
    with gl_render.Renderer(faces, len(rest_vertices), width=camera.width,
                            height=camera.height, antialias=antialias, material=material) as renderer:
        for start in range(0, len(idx), _CHUNK):
            chunk = idx[start:start + _CHUNK]
            need = np.union1d(chunk, chunk[chunk > 0] - 1)
            t0 = time.perf_counter()
            posed = posed_vertices(rest_vertices, w, d[need], None if h is None else h[need])
            row = {int(f): i for i, f in enumerate(need)}
            t1 = time.perf_counter()
            t["deform"] = t.get("deform", 0.0) + t1 - t0
            for f in chunk:
                prev = posed[row[int(f) - 1]] if f > 0 else None
                t1 = time.perf_counter()
                channels = renderer.render(posed[row[int(f)]], camera, previous=prev,
                                           object_id=object_id, timings=t)
                t["render"] = t.get("render", 0.0) + time.perf_counter() - t1
                yield int(f), channels


def frame_attributes(
    camera: Camera,
    *,
    sentence: str,
    text: str,
    character: str,
    frame: int,
    fps: float,
    stride: int,
) -> dict[str, Any]:
    """The EXR header attributes of one frame (see the module docstring)."""
    view = camera.view.astype(np.float32)
    proj = camera.projection.astype(np.float32)
    return {
        "sentence": sentence,
        "text": text,
        "character": character,
        "characterId": character_id(character),
        "frame": int(frame),
        "fps": float(fps),
        "frameStride": int(stride),
        "view": view,
        "projection": proj,
        "worldToCamera": np.ascontiguousarray(view.T),
        "worldToNDC": np.ascontiguousarray((camera.projection @ camera.view).T.astype(np.float32)),
    }
