"""Headless multi-pass rasteriser on moderngl/EGL: the only module that imports ``moderngl``.

Shapes: ``vertices (V, 3)`` float32 world (character) units, ``faces (T, 3)`` int32 (counter-
clockwise seen from outside); cameras are :class:`pipeline.rendering.camera.Camera` (matrices
``(4, 4)`` float64 in the column-vector convention, ``x_cam = view @ x_world``, OpenGL camera
looking down -Z, ``clip = projection @ x_cam``).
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

import os
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.sparse

from pipeline.rendering.camera import Camera

__all__ = [
    "CHANNELS",
    "Renderer",
    "context_info",
    "get_context",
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
