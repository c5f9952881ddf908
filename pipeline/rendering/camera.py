"""Pinhole cameras in the pipeline's conventions, numpy only.

Matrices are ``(4, 4)`` float64 in the column-vector convention (``x_cam = view @ x_world``, the
OpenGL camera looking down -Z, ``clip = projection @ x_cam``). Pixel ``(x, y)`` covers
``[x, x+1) x [y, y+1)``, x to the right, y down, row 0 at the top (EXR's pixel space). A camera
is given in manifests as a dict ``position, target, up, fov_deg, near, far`` (character units);
:func:`rig_camera` is the render's choice: the character's camera, framed on the mesh where the
manifest gives no position or target.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "Camera",
    "camera_from_dict",
    "framing_camera",
    "look_at",
    "perspective",
    "project",
    "rig_camera",
]


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: world -> camera ``view`` and camera -> clip ``projection``."""

    view: np.ndarray          # (4, 4) float64, rigid
    projection: np.ndarray    # (4, 4) float64, OpenGL perspective
    width: int
    height: int

    @property
    def position(self) -> np.ndarray:
        """(3,) camera centre in world units."""
        r, t = self.view[:3, :3], self.view[:3, 3]
        return -r.T @ t


def look_at(position: ArrayLike, target: ArrayLike, up: ArrayLike) -> np.ndarray:
    """(4, 4) view matrix of a camera at ``position`` looking at ``target`` (OpenGL: -Z forward)."""
    eye = np.asarray(position, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - eye
    if not np.linalg.norm(forward) > 0:
        raise ValueError("camera `position` and `target` must differ")
    forward /= np.linalg.norm(forward)
    side = np.cross(forward, np.asarray(up, dtype=np.float64))
    if not np.linalg.norm(side) > 1e-9:
        raise ValueError("camera `up` must not be parallel to the viewing direction")
    side /= np.linalg.norm(side)
    true_up = np.cross(side, forward)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = side, true_up, -forward
    view[:3, 3] = -view[:3, :3] @ eye
    return view


def perspective(fov_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    """(4, 4) OpenGL projection; ``fov_deg`` is the vertical field of view."""
    if not (0 < fov_deg < 180 and aspect > 0 and 0 < near < far):
        raise ValueError(
            f"need 0 < fov_deg < 180, aspect > 0 and 0 < near < far, got "
            f"fov_deg={fov_deg}, aspect={aspect}, near={near}, far={far}"
        )
    f = 1.0 / math.tan(math.radians(fov_deg) / 2)
    proj = np.zeros((4, 4))
    proj[0, 0] = f / aspect
    proj[1, 1] = f
    proj[2, 2] = (far + near) / (near - far)
    proj[2, 3] = 2 * far * near / (near - far)
    proj[3, 2] = -1.0
    return proj


def framing_camera(
    vertices: np.ndarray, *, up_axis: str = "Y", fov_deg: float = 30.0, margin: float = 1.1
) -> dict[str, Any]:
    """A frontal camera dict (the manifest's keys) whose view holds the mesh's bounding sphere.

    Front is +Z for a Y-up character and -Y for a Z-up one.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"`vertices` must have shape (V, 3) with V > 0, got {v.shape}")
    lo, hi = v.min(0), v.max(0)
    target = 0.5 * (lo + hi)
    radius = max(float(np.linalg.norm(v - target, axis=1).max()), 1e-6)
    distance = margin * radius / math.sin(math.radians(fov_deg) / 2)
    up, front = ([0.0, 0.0, 1.0], np.array([0.0, -1.0, 0.0])) if up_axis.upper() == "Z" else (
        [0.0, 1.0, 0.0], np.array([0.0, 0.0, 1.0]))
    return {
        "position": (target + distance * front).tolist(),
        "target": target.tolist(),
        "up": up,
        "fov_deg": float(fov_deg),
        "near": max(distance - 2 * radius, 0.01 * distance),
        "far": distance + 2 * radius,
    }


def camera_from_dict(camera: Mapping[str, Any], *, width: int, height: int) -> Camera:
    """A :class:`Camera` from a manifest dict (``position, target, up, fov_deg, near, far``).

    Raises
    ------
    ValueError
        A key is missing or the values describe no camera.
    """
    missing = [k for k in ("position", "target") if k not in camera]
    if missing:
        raise ValueError(f"camera dict lacks {missing}")
    if width < 1 or height < 1:
        raise ValueError(f"`width` and `height` must be positive, got {width}x{height}")
    position = np.asarray(camera["position"], dtype=np.float64)
    target = np.asarray(camera["target"], dtype=np.float64)
    distance = float(np.linalg.norm(target - position))
    view = look_at(position, target, camera.get("up", (0.0, 1.0, 0.0)))
    near = float(camera.get("near") or 0.01 * distance)
    far = float(camera.get("far") or 100.0 * distance)
    proj = perspective(float(camera.get("fov_deg", 30.0)), width / height, near, far)
    return Camera(view=view, projection=proj, width=int(width), height=int(height))


def project(points: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Pixel positions and camera distances of world points.

    Parameters
    ----------
    points : (N, 3) array_like

    Returns
    -------
    xy : (N, 2) float64
        Continuous pixel coordinates (x right, y down; pixel centres at ``i + 0.5``).
    distance : (N,) float64
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"`points` must have shape (N, 3), got {p.shape}")
    cam = p @ camera.view[:3, :3].T + camera.view[:3, 3]
    clip = np.c_[cam, np.ones(len(p))] @ camera.projection.T
    ndc = clip[:, :2] / clip[:, 3:4]
    xy = np.c_[(ndc[:, 0] + 1) * 0.5 * camera.width, (1 - ndc[:, 1]) * 0.5 * camera.height]
    return xy, np.linalg.norm(cam, axis=1)


def rig_camera(
    camera: Mapping[str, Any] | None, rest_vertices: np.ndarray, *, up_axis: str = "Y", width: int, height: int,
) -> Camera:
    """The render camera of a character: its manifest camera, framed on the mesh when that lacks
    ``position`` or ``target`` (its other keys, such as ``fov_deg``, still apply).

    Parameters
    ----------
    camera : mapping or None
        The rig's camera dict.
    rest_vertices : (V, 3) array_like
        The rest mesh, for :func:`framing_camera`.
    up_axis : {"Y", "Z"}
    width, height : int
        Image size in pixels.

    Raises
    ------
    ValueError
        The values describe no camera.
    """
    cam = dict(camera or {})
    if not {"position", "target"} <= set(cam):
        cam = {**framing_camera(rest_vertices, up_axis=up_axis), **cam}
    return camera_from_dict(cam, width=width, height=height)
