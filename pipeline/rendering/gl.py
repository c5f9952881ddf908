"""Headless multi-pass rasteriser on moderngl/EGL: the only module that imports ``moderngl``.

Shapes: ``vertices (V, 3)`` float32 world (character) units, ``faces (T, 3)`` int32 (counter-
clockwise seen from outside), matrices ``(4, 4)`` float64 in the column-vector convention
(``x_cam = view @ x_world``, OpenGL camera looking down -Z, ``clip = projection @ x_cam``).
Images are ``(H, W)`` with row 0 at the top; pixel ``(x, y)`` covers ``[x, x+1) x [y, y+1)``,
x to the right, y down (EXR's pixel space).

One pass with five outputs (multiple render targets) gives every channel of a frame:

- ``R, G, B, A`` (float16): Lambert + ambient under a light fixed to the camera, A = coverage;
- ``Z`` (float32): distance from the camera centre to the surface, ``inf`` where empty;
- ``N.X, N.Y, N.Z`` (float16): unit camera-space normal of the visible side, 0 where empty;
- ``motion.X, motion.Y`` (float16): this frame's pixel position minus the previous frame's
  position of the same surface point, in pixels (x right, y down), 0 where empty;
- ``id`` (uint32): the object id where covered, 0 where empty.

No multisampling, so a pixel is covered or not and ``id > 0`` exactly where ``Z`` is finite.
The GL context is made on first use in each process and kept (keyed by pid, never pickled):
llvmpipe on CPU machines, the vendor's EGL driver on GPU nodes.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse
from numpy.typing import ArrayLike

__all__ = [
    "CHANNELS",
    "Camera",
    "Renderer",
    "camera_from_dict",
    "context_info",
    "framing_camera",
    "get_context",
    "look_at",
    "perspective",
    "project",
    "vertex_normals",
]

CHANNELS = ("R", "G", "B", "A", "Z", "N.X", "N.Y", "N.Z", "motion.X", "motion.Y", "id")

_CONTEXTS: dict[int, Any] = {}   # pid -> moderngl.Context

_VERTEX_SHADER = """
#version 330
uniform mat4 view;
uniform mat4 proj;
in vec3 in_pos;
in vec3 in_prev;
in vec3 in_normal;
out vec3 v_cam;
out vec3 v_normal;
out vec4 v_clip;
out vec4 v_prev_clip;
void main() {
    vec4 cam = view * vec4(in_pos, 1.0);
    v_cam = cam.xyz;
    v_normal = mat3(view) * in_normal;
    v_clip = proj * cam;
    v_prev_clip = proj * (view * vec4(in_prev, 1.0));
    gl_Position = v_clip;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform vec3 light_dir;
uniform vec3 albedo;
uniform float ambient;
uniform vec2 viewport;
uniform float object_id;
in vec3 v_cam;
in vec3 v_normal;
in vec4 v_clip;
in vec4 v_prev_clip;
layout(location = 0) out vec4 o_color;    // RGBA16F: R, G, B, A
layout(location = 1) out vec4 o_normal;   // RGBA16F: N.X, N.Y, N.Z, motion.X
layout(location = 2) out vec4 o_aux;      // RGBA32F: distance, id, motion.Y, 1
void main() {
    vec3 n = normalize(v_normal);
    if (!gl_FrontFacing) n = -n;
    float lambert = max(dot(n, light_dir), 0.0);
    o_color = vec4(albedo * (ambient + (1.0 - ambient) * lambert), 1.0);
    vec2 cur = v_clip.xy / v_clip.w;
    vec2 prev = v_prev_clip.xy / v_prev_clip.w;
    vec2 motion = 0.5 * (cur - prev) * viewport;
    o_normal = vec4(n, motion.x);
    o_aux = vec4(length(v_cam), object_id, -motion.y, 1.0);
}
"""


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


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float32 unit area-weighted vertex normals (``(0, 0, 1)`` for isolated vertices)."""
    return _Normals(np.asarray(faces), len(vertices))(vertices)


class _Normals:
    """Vertex normals by one sparse product with the (V, T) vertex-face incidence."""

    def __init__(self, faces: np.ndarray, n_vertices: int):
        t = len(faces)
        self.faces = faces
        self.incidence = scipy.sparse.csr_matrix(
            (np.ones(3 * t, np.float32), (faces.reshape(-1), np.repeat(np.arange(t), 3))),
            shape=(n_vertices, t),
        )

    def __call__(self, vertices: np.ndarray) -> np.ndarray:
        v = np.asarray(vertices, dtype=np.float32)
        a, b, c = v[self.faces[:, 0]], v[self.faces[:, 1]], v[self.faces[:, 2]]
        n = np.asarray(self.incidence @ np.cross(b - a, c - a), dtype=np.float32)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
        n[length[:, 0] == 0] = (0.0, 0.0, 1.0)
        return n


def get_context() -> Any:
    """This process's headless GL context (made on first use: EGL, GL 3.3 core)."""
    pid = os.getpid()
    ctx = _CONTEXTS.get(pid)
    if ctx is None:
        import moderngl

        ctx = moderngl.create_context(standalone=True, backend="egl", require=330)  # type: ignore[arg-type]
        _CONTEXTS.clear()           # contexts inherited through fork are not ours to use
        _CONTEXTS[pid] = ctx
    return ctx


def context_info() -> dict[str, str]:
    """The GL vendor, renderer and version of this process's context."""
    info = get_context().info
    return {k.split("_", 1)[1].lower(): str(info[k]) for k in ("GL_VENDOR", "GL_RENDERER", "GL_VERSION")}


class _Clock:
    """Adds the seconds since the previous call to ``timings[name]`` (no-op without a dict)."""

    def __init__(self, timings: dict[str, float] | None):
        self.timings = timings
        self.last = time.perf_counter()

    def __call__(self, name: str) -> None:
        if self.timings is not None:
            now = time.perf_counter()
            self.timings[name] = self.timings.get(name, 0.0) + now - self.last
            self.last = now


class Renderer:
    """Renders one mesh topology at one resolution; reuse it for every frame of a sentence.

    Parameters
    ----------
    faces : (T, 3) array_like of int
    n_vertices : int
    width, height : int
    albedo : (3,) float
        Linear grey-ish surface colour.
    ambient : float
        Fraction of the albedo lit without the key light.
    light_dir : (3,) float
        Direction towards the key light in camera space (fixed to the camera).
    """

    def __init__(
        self,
        faces: np.ndarray,
        n_vertices: int,
        *,
        width: int,
        height: int,
        albedo: Sequence[float] = (0.8, 0.8, 0.8),
        ambient: float = 0.15,
        light_dir: Sequence[float] = (-0.4, 0.5, 0.75),
    ):
        f = np.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"`faces` must have shape (T, 3) with T > 0, got {f.shape}")
        if f.min() < 0 or f.max() >= n_vertices:
            raise ValueError(f"`faces` index outside [0, {n_vertices})")
        if width < 1 or height < 1:
            raise ValueError(f"`width` and `height` must be positive, got {width}x{height}")
        import moderngl

        self.width, self.height, self.n_vertices = int(width), int(height), int(n_vertices)
        self._normals = _Normals(f.astype(np.int64), self.n_vertices)
        ctx = self._ctx = get_context()
        self._prog = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        light = np.asarray(light_dir, dtype=np.float64)
        self._prog["light_dir"].value = tuple(float(x) for x in light / np.linalg.norm(light))
        self._prog["albedo"].value = tuple(float(x) for x in albedo)
        self._prog["ambient"].value = float(ambient)
        self._prog["viewport"].value = (float(width), float(height))
        size = 4 * 3 * self.n_vertices
        self._vbo_pos = ctx.buffer(reserve=size)
        self._vbo_prev = ctx.buffer(reserve=size)
        self._vbo_normal = ctx.buffer(reserve=size)
        self._ibo = ctx.buffer(np.ascontiguousarray(f, dtype=np.int32).tobytes())
        self._vao = ctx.vertex_array(
            self._prog,
            [(self._vbo_pos, "3f", "in_pos"), (self._vbo_prev, "3f", "in_prev"),
             (self._vbo_normal, "3f", "in_normal")],
            index_buffer=self._ibo,
            index_element_size=4,
        )
        # Half-float targets for the half channels: the driver converts while it writes, and
        # the readback moves half the bytes.
        self._dtypes = ("f2", "f2", "f4")
        self._targets = [ctx.texture((width, height), 4, dtype=dt) for dt in self._dtypes]
        self._depth = ctx.depth_renderbuffer((width, height))
        self._fbo = ctx.framebuffer(color_attachments=self._targets, depth_attachment=self._depth)
        self._read = [np.empty((height, width, 4), np.dtype(dt)) for dt in self._dtypes]
        self._moderngl = moderngl

    def render(
        self,
        vertices: np.ndarray,
        camera: Camera,
        *,
        previous: np.ndarray | None = None,
        object_id: int = 1,
        timings: dict[str, float] | None = None,
    ) -> dict[str, np.ndarray]:
        """Every channel of one frame (see the module docstring).

        Parameters
        ----------
        vertices : (V, 3) array_like
            This frame's world positions.
        camera : Camera
            Of this renderer's width and height.
        previous : (V, 3) array_like, optional
            The previous frame's positions; None (frame 0): no motion.
        object_id : int
            In ``[1, 2**24)`` (exact as a float32 on the GPU).
        timings : dict, optional
            Accumulates seconds under ``normals``, ``upload``, ``draw_readback``, ``convert``.

        Returns
        -------
        dict of str to (H, W) ndarray
            Keys :data:`CHANNELS`; float16 except ``Z`` (float32) and ``id`` (uint32).
        """
        v = np.ascontiguousarray(vertices, dtype=np.float32)
        if v.shape != (self.n_vertices, 3):
            raise ValueError(f"`vertices` must have shape ({self.n_vertices}, 3), got {v.shape}")
        p = v if previous is None else np.ascontiguousarray(previous, dtype=np.float32)
        if p.shape != v.shape:
            raise ValueError(f"`previous` must have shape {v.shape}, got {p.shape}")
        if (camera.width, camera.height) != (self.width, self.height):
            raise ValueError(
                f"`camera` is {camera.width}x{camera.height}, the renderer {self.width}x{self.height}"
            )
        if not 1 <= int(object_id) < 2**24:
            raise ValueError(f"`object_id` must be in [1, 2**24), got {object_id}")
        clock = _Clock(timings)
        normals = self._normals(v)
        clock("normals")
        self._vbo_pos.write(v.tobytes())
        self._vbo_prev.write(p.tobytes())
        self._vbo_normal.write(normals.tobytes())
        self._prog["view"].write(camera.view.T.astype(np.float32).tobytes())
        self._prog["proj"].write(camera.projection.T.astype(np.float32).tobytes())
        self._prog["object_id"].value = float(object_id)

        clock("upload")
        ctx = self._ctx
        self._fbo.use()
        ctx.viewport = (0, 0, self.width, self.height)
        ctx.enable_only(self._moderngl.DEPTH_TEST)
        self._fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self._vao.render(self._moderngl.TRIANGLES)
        for i, (buf, dt) in enumerate(zip(self._read, self._dtypes, strict=True)):
            self._fbo.read_into(buf, components=4, attachment=i, dtype=dt)
        clock("draw_readback")
        channels = self._channels()
        clock("convert")
        return channels

    def _channels(self) -> dict[str, np.ndarray]:
        # GL's row 0 is the bottom: flip while splitting the interleaved targets.
        color, normal, aux = (buf[::-1] for buf in self._read)
        covered = color[..., 3] > 0
        split = {
            "R": color[..., 0], "G": color[..., 1], "B": color[..., 2], "A": color[..., 3],
            "Z": np.where(covered, aux[..., 0], np.float32(np.inf)).astype(np.float32),
            "N.X": normal[..., 0], "N.Y": normal[..., 1], "N.Z": normal[..., 2],
            "motion.X": normal[..., 3], "motion.Y": aux[..., 2].astype(np.float16),
            "id": aux[..., 1].astype(np.uint32),
        }
        return {name: np.ascontiguousarray(split[name]) for name in CHANNELS}

    def release(self) -> None:
        """Free the GL objects (the context stays for the next renderer)."""
        for obj in (self._fbo, self._depth, *self._targets, self._vao, self._ibo,
                    self._vbo_pos, self._vbo_prev, self._vbo_normal, self._prog):
            obj.release()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
