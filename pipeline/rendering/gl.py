"""Headless multi-pass rasteriser on moderngl/EGL: the only module that imports ``moderngl``.

Shapes: ``vertices (V, 3)`` float32 world (character) units, ``faces (T, 3)`` int32 (counter-
clockwise seen from outside); cameras are :class:`pipeline.rendering.camera.Camera` (matrices
``(4, 4)`` float64 in the column-vector convention, ``x_cam = view @ x_world``, OpenGL camera
looking down -Z, ``clip = projection @ x_cam``).
Images are ``(H, W)`` with row 0 at the top; pixel ``(x, y)`` covers ``[x, x+1) x [y, y+1)``,
x to the right, y down (EXR's pixel space).

One pass with three render targets gives every channel of a frame:

- ``R, G, B, A`` (float16, linear, premultiplied by coverage): the surface colour (the
  material's base colour x vertex colour x texture, grey without a material) under three lights
  fixed to the camera (key, fill, rim) and an ambient term; A = coverage. With
  ``antialias="fxaa"`` (the default) :func:`pipeline.rendering.antialias.fxaa` smooths the
  edges of R, G, B and A only;
- ``Z`` (float32): distance from the camera centre to the surface, ``inf`` where empty;
- ``N.X, N.Y, N.Z`` (float16): unit camera-space normal of the visible side, 0 where empty;
- ``motion.X, motion.Y`` (float16): this frame's pixel position minus the previous frame's
  position of the same surface point, in pixels (x right, y down), 0 where empty;
- ``id`` (uint32): the object id where covered, 0 where empty.

The data passes (Z, N, motion, id) are never filtered: each pixel holds the surface seen through
its centre, and ``id > 0`` exactly where ``Z`` is finite. Antialiasing touches the beauty only,
so ``A`` may be fractional on the silhouette and reach one pixel beyond ``id > 0``; the FXAA
runs on the CPU at the edge pixels, its edge measure (luma + 1 where covered) written by the main
pass into the fourth channel of the ``Z``/``id`` target.
Materials follow glTF's conventions: ``base_color`` and ``vertex_colors`` are linear, the
texture is sRGB (decoded to linear here), ``uv`` in OpenGL's convention (``(0, 0)`` the bottom
left of the image, v up, as trimesh gives them); the material's alpha is ignored (opaque).
The GL context is made on first use in each process and kept (keyed by pid, never pickled):
llvmpipe on CPU machines, the vendor's EGL driver on GPU nodes.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import time
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
import scipy.sparse

from pipeline.rendering.antialias import fxaa
from pipeline.rendering.camera import Camera

__all__ = [
    "ANTIALIAS",
    "CHANNELS",
    "GREY",
    "THREE_POINT",
    "Material",
    "Renderer",
    "context_info",
    "get_context",
    "vertex_normals",
]

CHANNELS = ("R", "G", "B", "A", "Z", "N.X", "N.Y", "N.Z", "motion.X", "motion.Y", "id")
ANTIALIAS = frozenset({"fxaa", "none"})
GREY = (0.8, 0.8, 0.8)      # linear albedo of a mesh without a material
# (direction towards the light in camera space, intensity): key from the upper left, fill from
# the right, rim from behind and above (lights the silhouette's upper edge)
THREE_POINT: tuple[tuple[tuple[float, float, float], float], ...] = (
    ((-0.45, 0.55, 0.70), 0.70),
    ((0.60, 0.05, 0.80), 0.25),
    ((0.10, 0.55, -0.83), 0.40),
)

_CONTEXTS: dict[int, Any] = {}   # pid -> moderngl.Context


class Material(Protocol):
    """What the beauty pass reads of a mesh's material (``pipeline.formats.mesh``'s material or
    mesh part). Optional too, read when present: ``corner_uv (T, 3, 2)`` (UVs per face corner,
    for seams that do not split vertices; they win over ``uv``) and ``colors`` (the name
    ``vertex_colors`` has in a mesh part). A ``base_color`` of None is white."""

    @property
    def uv(self) -> np.ndarray | None: ...              # (V, 2) float, OpenGL convention
    @property
    def vertex_colors(self) -> np.ndarray | None: ...   # (V, 3 | 4) float 0..1, linear
    @property
    def base_color(self) -> np.ndarray | None: ...      # (4,) float, linear
    @property
    def texture(self) -> np.ndarray | None: ...         # (H, W, 3 | 4) uint8, sRGB, row 0 the top of the image


_VERTEX_SHADER = """
#version 330
uniform mat4 view;
uniform mat4 proj;
in vec3 in_pos;
in vec3 in_prev;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_uv;
out vec3 v_cam;
out vec3 v_normal;
out vec3 v_color;
out vec2 v_uv;
out vec4 v_clip;
out vec4 v_prev_clip;
void main() {
    vec4 cam = view * vec4(in_pos, 1.0);
    v_cam = cam.xyz;
    v_normal = mat3(view) * in_normal;
    v_color = in_color;
    v_uv = in_uv;
    v_clip = proj * cam;
    v_prev_clip = proj * (view * vec4(in_prev, 1.0));
    gl_Position = v_clip;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform vec3 light_dir[3];
uniform float light_power[3];
uniform vec3 base_color;
uniform float ambient;
uniform vec2 viewport;
uniform float object_id;
#ifdef TEXTURED
uniform sampler2D albedo_map;
#endif
in vec3 v_cam;
in vec3 v_normal;
in vec3 v_color;
in vec2 v_uv;
in vec4 v_clip;
in vec4 v_prev_clip;
layout(location = 0) out vec4 o_color;    // RGBA16F: R, G, B, A
layout(location = 1) out vec4 o_normal;   // RGBA16F: N.X, N.Y, N.Z, motion.X
layout(location = 2) out vec4 o_aux;      // RGBA32F: distance, id, motion.Y, luma + 1 (> 0: covered)
vec3 srgb_to_linear(vec3 c) {
    return mix(c / 12.92, pow((c + 0.055) / 1.055, vec3(2.4)), step(0.04045, c));
}
void main() {
    vec3 n = normalize(v_normal);
    if (!gl_FrontFacing) n = -n;
    float light = ambient;
    for (int i = 0; i < 3; ++i) light += light_power[i] * max(dot(n, light_dir[i]), 0.0);
    vec3 albedo = base_color * v_color;
#ifdef TEXTURED
    albedo *= srgb_to_linear(texture(albedo_map, v_uv).rgb);
#endif
    vec3 color = albedo * light;
    o_color = vec4(color, 1.0);
    vec2 cur = v_clip.xy / v_clip.w;
    vec2 prev = v_prev_clip.xy / v_prev_clip.w;
    vec2 motion = 0.5 * (cur - prev) * viewport;
    o_normal = vec4(n, motion.x);
    o_aux = vec4(length(v_cam), object_id, -motion.y, dot(color, vec3(0.299, 0.587, 0.114)) + 1.0);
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
        # np.take gathers the (T, 3, 3) corners four times faster than fancy indexing
        corners = np.take(v, self.faces, axis=0)
        a = corners[:, 0]
        n = np.asarray(self.incidence @ np.cross(corners[:, 1] - a, corners[:, 2] - a), dtype=np.float32)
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


def _gil_free_finish() -> Any:
    """``glFinish`` called through ctypes, which releases the GIL while the driver works
    (moderngl's ``finish`` and ``read`` hold it: llvmpipe's rasterisation would stall every other
    Python thread, the background EXR writer's included); None if EGL does not give it."""
    name = ctypes.util.find_library("EGL") or "libEGL.so.1"
    try:
        egl = ctypes.CDLL(name)
    except OSError:
        return None
    egl.eglGetProcAddress.restype = ctypes.c_void_p
    egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
    address = egl.eglGetProcAddress(b"glFinish")
    return ctypes.CFUNCTYPE(None)(address) if address else None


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
    material : Material, optional
        The mesh's colour (see the module docstring); None: a uniform ``albedo``.
    albedo : (3,) float
        Linear surface colour without a material (the grey fallback :data:`GREY`).
    ambient : float
        Light that reaches every surface, as a fraction of the albedo.
    lights : sequence of ((3,) float, float)
        Direction towards each light in camera space (fixed to the camera) and its intensity;
        default :data:`THREE_POINT`. At most three.
    antialias : {"fxaa", "none"}
        Post-process antialiasing of the beauty (R, G, B, A); the data passes are never filtered.

    Raises
    ------
    ValueError
        Faces, size, material arrays or lights of the wrong shape.
    """

    def __init__(
        self,
        faces: np.ndarray,
        n_vertices: int,
        *,
        width: int,
        height: int,
        material: Material | None = None,
        albedo: Sequence[float] = GREY,
        ambient: float = 0.1,
        lights: Sequence[tuple[Sequence[float], float]] = THREE_POINT,
        antialias: str = "fxaa",
    ):
        f = np.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"`faces` must have shape (T, 3) with T > 0, got {f.shape}")
        if f.min() < 0 or f.max() >= n_vertices:
            raise ValueError(f"`faces` index outside [0, {n_vertices})")
        if width < 1 or height < 1:
            raise ValueError(f"`width` and `height` must be positive, got {width}x{height}")
        if antialias not in ANTIALIAS:
            raise ValueError(f"`antialias` must be one of {sorted(ANTIALIAS)}, got {antialias!r}")
        if not 1 <= len(lights) <= 3:
            raise ValueError(f"`lights` must hold 1 to 3 (direction, intensity) pairs, got {len(lights)}")
        import moderngl

        self.width, self.height, self.n_vertices = int(width), int(height), int(n_vertices)
        self.antialias = antialias
        self._normals = _Normals(f.astype(np.int64), self.n_vertices)
        ctx = self._ctx = get_context()
        colors, uv, texture, base = _surface(material, albedo, self.n_vertices, len(f))
        # Compiled without the texture lookup when there is no texture (llvmpipe would run it).
        fragment = _FRAGMENT_SHADER.replace("#version 330", "#version 330\n#define TEXTURED", 1)
        self._prog = ctx.program(vertex_shader=_VERTEX_SHADER,
                                 fragment_shader=fragment if texture is not None else _FRAGMENT_SHADER)
        dirs = np.zeros((3, 3))
        power = np.zeros(3)
        for i, (direction, intensity) in enumerate(lights):
            d = np.asarray(direction, dtype=np.float64)
            if d.shape != (3,) or not np.linalg.norm(d) > 0:
                raise ValueError(f"light {i}: direction must be a non-zero (3,) vector, got {direction}")
            dirs[i], power[i] = d / np.linalg.norm(d), float(intensity)
        self._prog["light_dir"].write(dirs.astype(np.float32).tobytes())
        self._prog["light_power"].write(power.astype(np.float32).tobytes())
        self._prog["ambient"].value = float(ambient)
        self._prog["viewport"].value = (float(width), float(height))
        self._prog["base_color"].value = tuple(float(x) for x in base)
        # Corner UVs: every face corner is its own GL vertex (positions gathered per frame).
        self._corners = np.ascontiguousarray(f.reshape(-1), dtype=np.int64) if uv.ndim == 3 else None
        if self._corners is not None:
            colors = np.ascontiguousarray(colors[self._corners])
            uv = np.ascontiguousarray(uv.reshape(-1, 2))
        size = 4 * 3 * len(colors)
        self._vbo_pos = ctx.buffer(reserve=size)
        self._vbo_prev = ctx.buffer(reserve=size)
        self._vbo_normal = ctx.buffer(reserve=size)
        self._vbo_color = ctx.buffer(colors.tobytes())
        self._vbo_uv = ctx.buffer(uv.tobytes())
        self._ibo = ctx.buffer(np.ascontiguousarray(f, dtype=np.int32).tobytes())
        self._vao = ctx.vertex_array(
            self._prog,
            [(self._vbo_pos, "3f", "in_pos"), (self._vbo_prev, "3f", "in_prev"),
             (self._vbo_normal, "3f", "in_normal"), (self._vbo_color, "3f", "in_color"),
             *([(self._vbo_uv, "2f", "in_uv")] if texture is not None else [])],
            index_buffer=None if self._corners is not None else self._ibo,
            index_element_size=4,
        )
        self._gl: list[Any] = [self._vao, self._ibo, self._vbo_pos, self._vbo_prev, self._vbo_normal,
                               self._vbo_color, self._vbo_uv, self._prog]
        self._albedo_map = None
        if texture is not None:
            # GL's first row is v = 0, the bottom of the image (OpenGL uv)
            tex = ctx.texture((texture.shape[1], texture.shape[0]), 4,
                              np.ascontiguousarray(texture[::-1]).tobytes())
            tex.build_mipmaps()
            tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            self._prog["albedo_map"].value = 0
            self._albedo_map = tex
            self._gl.append(tex)
        # Half-float targets for the half channels: the driver converts while it writes, and
        # the readback moves half the bytes.
        self._dtypes = ("f2", "f2", "f4")
        self._targets = [ctx.texture((width, height), 4, dtype=dt) for dt in self._dtypes]
        self._depth = ctx.depth_renderbuffer((width, height))
        self._fbo = ctx.framebuffer(color_attachments=self._targets, depth_attachment=self._depth)
        self._gl += [self._fbo, self._depth, *self._targets]
        self._read = [np.empty((height, width, 4), np.dtype(dt)) for dt in self._dtypes]
        self._moderngl = moderngl
        self._finish = _gil_free_finish() or ctx.finish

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
            Accumulates seconds under ``normals``, ``upload``, ``draw`` (llvmpipe rasterises here),
            ``readback``, ``antialias``, ``convert``.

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
        if self._corners is not None:
            v, p, normals = (np.take(a, self._corners, axis=0) for a in (v, p, normals))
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
        if self._albedo_map is not None:
            self._albedo_map.use(location=0)
        self._vao.render(self._moderngl.TRIANGLES)
        # Wait for the draw here, without the GIL (the readback would wait for it holding it).
        self._finish()
        clock("draw")
        for i, (buf, dt) in enumerate(zip(self._read, self._dtypes, strict=True)):
            self._fbo.read_into(buf, components=4, attachment=i, dtype=dt)
        clock("readback")
        if self.antialias == "fxaa":
            self._antialias()
        clock("antialias")
        channels = self._channels()
        clock("convert")
        return channels

    def _antialias(self) -> None:
        """FXAA on the beauty within the covered box (2 pixels more); outside it is empty."""
        covered = self._read[2][..., 3] > 0
        rows, cols = np.flatnonzero(covered.any(axis=1)), np.flatnonzero(covered.any(axis=0))
        if len(rows):
            box = (slice(max(int(rows[0]) - 2, 0), int(rows[-1]) + 3),
                   slice(max(int(cols[0]) - 2, 0), int(cols[-1]) + 3))
            fxaa(self._read[0][box], self._read[2][(*box, 3)], out=self._read[0][box])

    def _channels(self) -> dict[str, np.ndarray]:
        # GL's row 0 is the bottom: flip while splitting the interleaved targets.
        color, normal, aux = (buf[::-1] for buf in self._read)
        covered = aux[..., 3] > 0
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
        for obj in self._gl:
            obj.release()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def _surface(
    material: Material | None, albedo: Sequence[float], n_vertices: int, n_faces: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """Per-vertex colour (V, 3) float32, uv ((V, 2), or (T, 3, 2) for corner UVs) float32, the
    RGBA8 texture or None, and the base colour (3,) of a material (``albedo`` without one)."""
    if material is None:
        base = np.asarray(albedo, dtype=np.float64)
        if base.shape != (3,):
            raise ValueError(f"`albedo` must be 3 numbers, got {albedo}")
        return (np.ones((n_vertices, 3), np.float32), np.zeros((n_vertices, 2), np.float32), None, base)
    given = getattr(material, "base_color", None)
    base = np.ones(3) if given is None else np.asarray(given, dtype=np.float64).reshape(-1)
    if base.shape not in ((3,), (4,)):
        raise ValueError(f"material base_color must be 3 or 4 numbers, got shape {base.shape}")
    colors = np.ones((n_vertices, 3), np.float32)
    vertex_colors = getattr(material, "vertex_colors", None)
    if vertex_colors is None:
        vertex_colors = getattr(material, "colors", None)
    if vertex_colors is not None:
        vc = np.asarray(vertex_colors, dtype=np.float32)
        if vc.ndim != 2 or vc.shape[0] != n_vertices or vc.shape[1] not in (3, 4):
            raise ValueError(f"material vertex_colors must have shape ({n_vertices}, 3 or 4), got {vc.shape}")
        colors = np.ascontiguousarray(vc[:, :3])
    texture = None
    uv = np.zeros((n_vertices, 2), np.float32)
    corner_uv, vertex_uv = getattr(material, "corner_uv", None), getattr(material, "uv", None)
    if getattr(material, "texture", None) is not None and (corner_uv is not None or vertex_uv is not None):
        t = np.asarray(material.texture)
        if t.ndim != 3 or t.shape[2] not in (3, 4) or t.dtype != np.uint8:
            raise ValueError(f"material texture must be an (H, W, 3 or 4) uint8 image, got {t.shape} {t.dtype}")
        if corner_uv is not None:
            uv = np.ascontiguousarray(corner_uv, dtype=np.float32)
            if uv.shape != (n_faces, 3, 2):
                raise ValueError(f"material corner_uv must have shape ({n_faces}, 3, 2), got {uv.shape}")
        else:
            uv = np.ascontiguousarray(vertex_uv, dtype=np.float32)
            if uv.shape != (n_vertices, 2):
                raise ValueError(f"material uv must have shape ({n_vertices}, 2), got {uv.shape}")
        texture = t if t.shape[2] == 4 else np.concatenate([t, np.full((*t.shape[:2], 1), 255, np.uint8)], 2)
    return colors, uv, texture, base[:3]
