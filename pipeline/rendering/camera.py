"""Pinhole cameras in the pipeline's conventions, numpy only.

Matrices are ``(4, 4)`` float64 in the column-vector convention (``x_cam = view @ x_world``, the
OpenGL camera looking down -Z, ``clip = projection @ x_cam``). Pixel ``(x, y)`` covers
``[x, x+1) x [y, y+1)``, x to the right, y down, row 0 at the top (EXR's pixel space). A camera
is given in manifests as a dict ``position, target, up, fov_deg, near, far`` (character units);
:func:`rig_camera` is the render's choice: the character's camera where the manifest gives one
(its ``position`` and ``target`` both: that is what "given" means), else :func:`head_camera`,
framed on the feature points' bounding box from the front of the face (other keys, such as
``fov_deg``, still apply). ``character init`` writes no camera, so a hand-written one is the
only kind that wins.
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
    "estimate_facing",
    "framing_camera",
    "head_camera",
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


_UP = {"Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}


def estimate_facing(feature_points: np.ndarray, vertices: np.ndarray, *, up: ArrayLike) -> np.ndarray:
    """(3,) unit direction the face looks along, perpendicular to ``up``.

    The feature points lie on the front of the head: the direction is from the centre of the
    mesh's vertices near the face (within 1.2 times the features' radius of their centroid, so
    a body below does not count) to the features' centroid, snapped to the nearest axis within
    30 degrees.

    Raises
    ------
    ValueError
        Fewer than three feature points, or no direction (the features surround the centre).
    """
    p = np.asarray(feature_points, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise ValueError(f"`feature_points` must have shape (K, 3) with K >= 3, got {p.shape}")
    u = _unit(up, "up")
    centroid = p.mean(0)
    radius = 1.2 * float(np.linalg.norm(p - centroid, axis=1).max())
    near = v[np.linalg.norm(v - centroid, axis=1) <= radius]
    centre = near.mean(0) if len(near) else v.mean(0)
    f = centroid - centre
    f -= (f @ u) * u
    if not np.linalg.norm(f) > 1e-9 * max(radius, 1e-12):
        raise ValueError("cannot tell the facing: the feature points' centroid is the head's centre")
    f /= np.linalg.norm(f)
    axis = np.eye(3)[np.argmax(np.abs(f))] * np.sign(f[np.argmax(np.abs(f))])
    if f @ axis > math.cos(math.radians(30)) and abs(axis @ u) < 0.5:
        return axis
    return f


def head_camera(
    feature_points: np.ndarray,
    vertices: np.ndarray,
    *,
    up: ArrayLike,
    facing: ArrayLike | None = None,
    fov_deg: float = 30.0,
    aspect: float = 1.0,
    margin: float = 1.5,
    turn_deg: float = 20.0,
    elevation_deg: float = 8.0,
) -> dict[str, Any]:
    """A camera dict (the manifest's keys) in front of the face, framing it.

    The camera sits on ``facing`` turned by ``turn_deg`` about ``up`` (to the face's left, a
    slight three-quarter view that shows the profile of a snout) and raised by
    ``elevation_deg``; the feature points' bounding box in the view's axes fills the image's
    height or width to ``1 / margin``; the camera looks at the box's centre; near and far
    enclose the mesh in front of the camera.

    Parameters
    ----------
    feature_points : (K, 3) array_like
    vertices : (V, 3) array_like
        The rest mesh (the facing estimate, near and far).
    up : (3,) array_like
    facing : (3,) array_like, optional
        Where the face looks; default :func:`estimate_facing`.
    fov_deg : float
        Vertical field of view.
    aspect : float
        Image width / height.
    margin : float
        How much larger than the features' box the view is (the forehead and chin fit).
    turn_deg, elevation_deg : float
        The view's direction from the face's front: 0, 0 is straight on.
    """
    p = np.asarray(feature_points, dtype=np.float64)
    u = _unit(up, "up")
    f = estimate_facing(p, vertices, up=u) if facing is None else _unit(facing, "facing")
    f = f - (f @ u) * u
    if not np.linalg.norm(f) > 1e-6:
        raise ValueError("camera `facing` must not be parallel to `up`")
    f /= np.linalg.norm(f)
    side = np.cross(u, f)                              # the face's left, seen from the front
    turn, rise = math.radians(turn_deg), math.radians(elevation_deg)
    f = math.cos(rise) * (math.cos(turn) * f + math.sin(turn) * side) + math.sin(rise) * u
    up_view = u - (u @ f) * f
    up_view /= np.linalg.norm(up_view)
    right = np.cross(-f, up_view)
    axes = np.stack([right, up_view, f])               # rows: the view's axes
    local = p @ axes.T
    lo, hi = local.min(0), local.max(0)
    target = 0.5 * (lo + hi) @ axes
    half_w, half_h, half_d = 0.5 * (hi - lo)
    half = margin * max(half_h, half_w / aspect, 1e-9)
    distance = half / math.tan(math.radians(fov_deg) / 2) + half_d
    position = target + distance * f
    depth = (position - np.asarray(vertices, dtype=np.float64)) @ f    # along the view
    near = max(0.8 * float(depth.min()), 0.02 * distance)
    far = max(1.2 * float(depth.max()), 2.0 * distance)
    return {
        "position": position.tolist(),
        "target": target.tolist(),
        "up": u.tolist(),
        "fov_deg": float(fov_deg),
        "near": near,
        "far": far,
    }


def _unit(vector: ArrayLike, name: str) -> np.ndarray:
    a = np.asarray(vector, dtype=np.float64)
    if a.shape != (3,) or not np.linalg.norm(a) > 0:
        raise ValueError(f"`{name}` must be a non-zero (3,) vector, got {a.tolist()}")
    return a / np.linalg.norm(a)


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
    camera: Mapping[str, Any] | None,
    rest_vertices: np.ndarray,
    *,
    feature_points: np.ndarray | None = None,
    facing: ArrayLike | None = None,
    up_axis: str = "Y",
    width: int,
    height: int,
) -> Camera:
    """The render camera of a character: its manifest camera when that gives ``position`` and
    ``target``; else framed on the head (:func:`head_camera` on the feature points), or on the
    whole mesh (:func:`framing_camera`) without feature points. The manifest's other keys
    (``fov_deg``, ``up``, ``near``, ``far``) still apply.

    Parameters
    ----------
    camera : mapping or None
        The rig's camera dict.
    rest_vertices : (V, 3) array_like
        The rest mesh.
    feature_points : (K, 3) array_like, optional
        The rig's feature points on the rest mesh.
    facing : (3,) array_like, optional
        Where the face looks (the manifest's ``facing``); default estimated from the features.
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
        axis = up_axis.upper()
        if axis not in _UP:
            raise ValueError(f"`up_axis` must be 'Y' or 'Z', got {up_axis!r}")
        fov = float(cam.get("fov_deg", 30.0))
        if feature_points is not None and len(feature_points) >= 3:
            framed = head_camera(feature_points, rest_vertices, up=cam.get("up", _UP[axis]), facing=facing,
                                 fov_deg=fov, aspect=width / height)
        else:
            framed = framing_camera(rest_vertices, up_axis=axis, fov_deg=fov)
        cam = {**framed, **cam}
    return camera_from_dict(cam, width=width, height=height)
