"""Render stage: every pass checked against the geometry, determinism, read-back by two readers.

Small icospheres at 64x64 on the headless EGL context (llvmpipe here).
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import trimesh
import trimesh.ray.ray_triangle
from PIL import Image

from pipeline.artifacts import RenderRecord, Retargeted, Rig
from pipeline.engine.item import ItemContext
from pipeline.errors import ManifestError
from pipeline.formats import exr as exr_io
from pipeline.formats import image as image_io
from pipeline.mocap.resample import resample_linear
from pipeline.rendering import antialias, posing, sheets
from pipeline.rendering import camera as camera_mod
from pipeline.rendering import frames as frames_mod
from pipeline.rendering import gl as gl_render
from stages import render

W = H = 64


def _sphere(subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int32)


def _camera(vertices: np.ndarray, width: int = W, height: int = H) -> camera_mod.Camera:
    cam = camera_mod.framing_camera(vertices)
    cam.update(position=[0.8, 0.5, 4.0], fov_deg=40.0)   # off-axis: x and y both matter
    return camera_mod.camera_from_dict(cam, width=width, height=height)


N = 65                  # odd: the image centre is a pixel centre


def _camera_on(point: np.ndarray, *, distance: float) -> camera_mod.Camera:
    """A camera on the ray from the origin through ``point``, looking at it, N x N pixels."""
    direction = point / np.linalg.norm(point)
    up = [0.0, 0.0, 1.0] if abs(direction[1]) > 0.9 else [0.0, 1.0, 0.0]
    return camera_mod.camera_from_dict(
        {"position": (point + distance * direction).tolist(), "target": point.tolist(), "up": up,
         "fov_deg": 40.0, "near": 0.5, "far": 10.0}, width=N, height=N)


def _render(vertices, faces, camera, previous=None, object_id=5, **options):
    with gl_render.Renderer(faces, len(vertices), width=camera.width,
                            height=camera.height, **options) as r:
        return r.render(vertices, camera, previous=previous, object_id=object_id)


def _pixel_rays(camera: camera_mod.Camera) -> tuple[np.ndarray, np.ndarray]:
    """World-space unit rays through every pixel centre, row-major from the top-left."""
    y, x = np.mgrid[0:camera.height, 0:camera.width] + 0.5
    ndc_x = 2 * x / camera.width - 1
    ndc_y = 1 - 2 * y / camera.height
    d_cam = np.stack([ndc_x / camera.projection[0, 0], ndc_y / camera.projection[1, 1],
                      -np.ones_like(ndc_x)], -1).reshape(-1, 3)
    d = d_cam @ camera.view[:3, :3]              # R^T d for each row
    return np.broadcast_to(camera.position, d.shape), d / np.linalg.norm(d, axis=1, keepdims=True)


def _visible_vertices(vertices, camera, min_facing=0.5):
    to_cam = camera.position - vertices
    normals = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    facing = np.sum(normals * to_cam, 1) / np.linalg.norm(to_cam, axis=1)
    return np.flatnonzero(facing > min_facing)


def test_depth_matches_ray_casting_and_vertex_distance():
    v, f = _sphere()
    cam = _camera(v)
    ch = _render(v, f, cam)
    z = ch["Z"]
    origins, dirs = _pixel_rays(cam)
    hits, ray, _ = trimesh.ray.ray_triangle.RayMeshIntersector(
        trimesh.Trimesh(v, f, process=False)).intersects_location(origins, dirs,
                                                                  multiple_hits=False)
    expected = np.full(W * H, np.inf)
    expected[ray] = np.linalg.norm(hits - cam.position, axis=1)
    expected = expected.reshape(H, W)
    both = np.isfinite(expected) & np.isfinite(z)
    # Coverage differs at most on a few silhouette pixels whose centre grazes an edge.
    assert np.sum(np.isfinite(expected) != np.isfinite(z)) <= 0.02 * both.sum()
    np.testing.assert_allclose(z[both], expected[both], rtol=1e-5)



@pytest.mark.parametrize("vertex", [0, 7, 40, 101])
def test_depth_at_the_pixel_under_a_vertex_is_its_camera_distance(vertex):
    v, f = _sphere()
    cam = _camera_on(v[vertex], distance=2.5)
    ch = _render(v, f, cam)
    xy, dist = camera_mod.project(v[[vertex]], cam)
    np.testing.assert_allclose(xy[0], [N // 2 + 0.5, N // 2 + 0.5], atol=1e-9)
    assert dist[0] == pytest.approx(2.5)
    assert ch["Z"][N // 2, N // 2] == pytest.approx(2.5, abs=2e-6)


def test_normals_are_unit_camera_space_and_match_the_sphere():
    v, f = _sphere(4)
    cam = _camera(v)
    ch = _render(v, f, cam)
    covered = np.isfinite(ch["Z"])
    n = np.stack([ch[c].astype(np.float32) for c in ("N.X", "N.Y", "N.Z")], -1)
    np.testing.assert_allclose(np.linalg.norm(n[covered], axis=1), 1.0, atol=2e-3)
    assert not n[~covered].any()
    # The surface point of each pixel (camera + Z * ray) on a unit sphere has normal = point.
    origins, dirs = _pixel_rays(cam)
    points = (origins + ch["Z"].reshape(-1, 1) * dirs).reshape(H, W, 3)[covered]
    expected = points / np.linalg.norm(points, axis=1, keepdims=True) @ cam.view[:3, :3].T
    cos = np.sum(n[covered] * expected, 1)
    assert cos.min() > np.cos(np.radians(3.0))
    assert np.all(n[covered][:, 2] > -0.05)      # camera space: the visible side faces +Z


def test_motion_vectors_match_projected_vertex_displacement():
    v, f = _sphere()
    rng = np.random.default_rng(4)
    prev = v - rng.normal(0, 0.03, v.shape)          # every vertex moved its own way
    for vertex in (3, 50, 120):
        cam = _camera_on(v[vertex], distance=2.5)
        ch = _render(v, f, cam, previous=prev)
        xy, _ = camera_mod.project(v[[vertex]], cam)
        xy_prev, _ = camera_mod.project(prev[[vertex]], cam)
        want = xy[0] - xy_prev[0]
        assert np.abs(want).max() > 0.3
        got = [ch["motion.X"][N // 2, N // 2], ch["motion.Y"][N // 2, N // 2]]
        np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=2e-3, atol=2e-3)
    # A rigid shift: every visible vertex's pixel carries about its own projected displacement.
    cam = _camera(v)
    prev = v - np.array([0.08, -0.05, 0.1])
    ch = _render(v, f, cam, previous=prev)
    xy, _ = camera_mod.project(v, cam)
    xy_prev, _ = camera_mod.project(prev, cam)
    for i in _visible_vertices(v, cam):
        px, py = np.floor(xy[i]).astype(int)
        got = np.array([ch["motion.X"][py, px], ch["motion.Y"][py, px]], np.float64)
        np.testing.assert_allclose(got, xy[i] - xy_prev[i], atol=0.03)
    empty = ~np.isfinite(ch["Z"])
    assert not ch["motion.X"][empty].any() and not ch["motion.Y"][empty].any()
    still = _render(v, f, cam)
    assert not still["motion.X"].any() and not still["motion.Y"].any()


def test_id_covers_exactly_the_silhouette():
    v, f = _sphere()
    ch = _render(v, f, _camera(v), object_id=123457, antialias="none")
    finite = np.isfinite(ch["Z"])
    assert 0.1 * W * H < finite.sum() < 0.9 * W * H
    np.testing.assert_array_equal(ch["id"] > 0, finite)
    assert set(np.unique(ch["id"][finite])) == {123457}
    np.testing.assert_array_equal(ch["A"] == 1, finite)
    assert not ch["R"][~finite].any()
    assert ch["R"][finite].max() > 0.5                 # lit side
    assert ch["id"].dtype == np.uint32 and ch["Z"].dtype == np.float32
    assert ch["R"].dtype == np.float16


def test_antialiasing_smooths_the_beauty_only():
    """FXAA: fractional coverage on the silhouette, the interior and the far background as
    without it; Z, normals, motion and id bit for bit those of the unfiltered render."""
    from scipy import ndimage

    v, f = _sphere()
    cam = _camera(v)
    prev = v - np.array([0.05, 0.02, 0.0])
    sharp = _render(v, f, cam, previous=prev, antialias="none")
    smooth = _render(v, f, cam, previous=prev)
    for name in ("Z", "N.X", "N.Y", "N.Z", "motion.X", "motion.Y", "id"):
        np.testing.assert_array_equal(smooth[name], sharp[name], err_msg=name)
    finite = np.isfinite(sharp["Z"])
    a = smooth["A"].astype(np.float32)
    assert a.min() >= 0 and a.max() <= 1
    interior = ndimage.binary_erosion(finite, iterations=2)
    assert np.all(a[interior] == 1)
    np.testing.assert_array_equal(smooth["R"][interior], sharp["R"][interior])
    far = ~ndimage.binary_dilation(finite, iterations=2)
    assert not a[far].any() and not smooth["R"][far].any()
    rim = finite & ~ndimage.binary_erosion(finite)
    assert np.mean((a[rim] > 0) & (a[rim] < 1)) > 0.3        # most edge pixels are blended
    # premultiplied: colour never exceeds what the coverage allows
    assert np.all(smooth["R"].astype(np.float32) <= a * sharp["R"].astype(np.float32).max() + 1e-3)


DATA_CHANNELS = ("Z", "N.X", "N.Y", "N.Z", "motion.X", "motion.Y", "id")


@pytest.mark.parametrize("compression", ["NONE", "RLE", "ZIPS", "ZIP", "PIZ", "ZSTD", "HTJ2K32", "beauty DWAA"])
def test_rendered_data_channels_come_back_bit_for_bit(tmp_path, compression):
    """A rendered frame (inf depth where empty, half normals and motion, uint id) through every
    lossless compression, and a two-part file with a lossy beauty: the data passes exact."""
    v, f = _sphere()
    cam = _camera(v)
    ch = _render(v, f, cam, previous=v - np.array([0.05, 0.02, 0.0]))
    assert np.isinf(ch["Z"]).any() and ch["motion.X"].any()
    parts = {"beauty": ("DWAA", ["R", "G", "B", "A"]), "data": ("RLE", list(DATA_CHANNELS))} \
        if compression == "beauty DWAA" else None
    exr_io.write_exr(tmp_path / "f.exr", ch, compression=compression if parts is None else "ZIP", parts=parts)
    back, _ = exr_io.read_exr(tmp_path / "f.exr")
    for name in DATA_CHANNELS if parts else gl_render.CHANNELS:
        assert back[name].dtype == ch[name].dtype and back[name].tobytes() == ch[name].tobytes(), name


def test_fxaa_in_place_equals_the_copy():
    v, f = _sphere()
    sharp = _render(v, f, _camera(v), antialias="none")
    rgba = np.stack([sharp[c] for c in "RGBA"], -1)
    copy = antialias.fxaa(rgba)
    assert not np.array_equal(copy, rgba)
    same = rgba.copy()
    assert antialias.fxaa(same, out=same) is same
    np.testing.assert_array_equal(same, copy)


def test_fxaa_brings_a_jagged_edge_closer_to_its_true_coverage():
    """A half-plane at a shallow slope, rasterised at pixel centres: after FXAA, the alpha is
    nearer the exact area coverage (by 16x16 supersampling); a flat image comes back unchanged."""
    from pipeline.rendering.antialias import fxaa

    n, slope = 48, 0.3
    def inside(y, x):
        return y > slope * x + 10.3
    yc, xc = np.mgrid[0:n, 0:n] + 0.5
    sharp = inside(yc, xc).astype(np.float32)
    sub = (np.arange(16) + 0.5) / 16
    exact = np.mean([inside(yc - 0.5 + a, xc - 0.5 + b) for a in sub for b in sub], axis=0)
    rgba = np.repeat(sharp[..., None], 4, axis=2) * [0.6, 0.5, 0.4, 1.0]
    smooth = fxaa(rgba.astype(np.float16))
    assert smooth.dtype == np.float16
    alpha = smooth[..., 3].astype(np.float32)
    edge = np.abs(sharp - exact) > 0.05
    before = np.sqrt(np.mean((sharp[edge] - exact[edge]) ** 2))
    after = np.sqrt(np.mean((alpha[edge] - exact[edge]) ** 2))
    assert after < 0.75 * before
    np.testing.assert_allclose(smooth[..., 0].astype(np.float32), 0.6 * alpha, atol=2e-3)   # premultiplied
    flat = np.full((8, 8, 4), 0.25, np.float32)
    np.testing.assert_array_equal(fxaa(flat), flat)


def _quad() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A unit quad in the z = 0 plane facing +Z, its faces and OpenGL uv (v up)."""
    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    uv = (v[:, :2] + 1) / 2
    return v, f, uv


class _Material:
    def __init__(self, *, uv=None, vertex_colors=None, base_color=(1.0, 1.0, 1.0, 1.0), texture=None,
                 corner_uv=None):
        self.uv, self.vertex_colors, self.texture, self.corner_uv = uv, vertex_colors, texture, corner_uv
        self.base_color = np.asarray(base_color, np.float64)


def _front_camera(size: int = N) -> camera_mod.Camera:
    return camera_mod.camera_from_dict({"position": [0, 0, 5.0], "target": [0, 0, 0], "up": [0, 1, 0],
                                        "fov_deg": 30.0, "near": 0.5, "far": 10.0}, width=size, height=size)


def _srgb_to_linear(c):
    c = np.asarray(c, np.float64) / 255
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


@pytest.mark.parametrize("per_corner", [False, True])
def test_a_textured_quad_shows_its_texture_in_the_right_place(per_corner):
    """Four coloured quadrants (image row 0 the top): the render's quadrants have their colours,
    each the texture's (sRGB decoded) times the same lighting as the untextured white quad; the
    same with the UVs given per face corner (as a mesh with seams has them), data passes alike."""
    v, f, uv = _quad()
    colours = np.array([[[200, 30, 30], [30, 200, 30]], [[30, 30, 200], [220, 220, 40]]], np.uint8)
    texture = np.repeat(np.repeat(colours, 32, 0), 32, 1)      # (64, 64, 3): TL red, TR green, ...
    cam = _front_camera()
    lit = _render(v, f, cam, antialias="none", albedo=(1.0, 1.0, 1.0))
    material = _Material(corner_uv=uv[f], texture=texture) if per_corner else _Material(uv=uv, texture=texture)
    ch = _render(v, f, cam, antialias="none", material=material)
    for name in ("Z", "N.X", "N.Y", "N.Z", "id"):
        np.testing.assert_array_equal(ch[name], lit[name])
    xy, _ = camera_mod.project(np.array([[-0.5, 0.5, 0], [0.5, 0.5, 0], [-0.5, -0.5, 0], [0.5, -0.5, 0]]), cam)
    for (x, y), rgb in zip(xy.astype(int), colours.reshape(4, 3), strict=True):
        got = np.array([ch[c][y, x] for c in "RGB"], np.float64)
        want = _srgb_to_linear(rgb) * float(lit["R"][y, x])
        np.testing.assert_allclose(got, want, rtol=0.01, atol=2e-3)


def test_vertex_colours_and_base_colour_multiply():
    v, f, _ = _quad()
    colours = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    cam = _front_camera()
    lit = _render(v, f, cam, antialias="none", albedo=(1.0, 1.0, 1.0))
    ch = _render(v, f, cam, antialias="none",
                 material=_Material(vertex_colors=colours, base_color=(0.5, 1.0, 1.0, 1.0)))
    xy, _ = camera_mod.project(v * 0.98, cam)          # just inside each corner
    for (x, y), c in zip(np.floor(xy).astype(int), colours, strict=True):
        got = np.array([ch[k][y, x] for k in "RGB"], np.float64)
        np.testing.assert_allclose(got, c * [0.5, 1, 1] * float(lit["R"][y, x]), atol=0.03)
    # no material: the grey fallback, R = G = B
    grey = _render(v, f, cam)
    covered = np.isfinite(grey["Z"])
    np.testing.assert_array_equal(grey["R"][covered], grey["B"][covered])
    assert float(grey["R"][N // 2, N // 2]) == pytest.approx(
        gl_render.GREY[0] * float(lit["R"][N // 2, N // 2]), rel=2e-3)


def test_three_point_lighting_lights_the_silhouette_from_behind():
    """The rim light reaches surfaces facing away from the key: a sphere's upper silhouette is
    brighter with it than under the key and fill alone."""
    v, f = _sphere(4)
    cam = _front_camera(129)
    full = _render(v, f, cam, antialias="none")
    no_rim = _render(v, f, cam, antialias="none", lights=gl_render.THREE_POINT[:2])
    finite = np.isfinite(full["Z"])
    rows = np.flatnonzero(finite.any(1))
    top = rows[0] + 1
    cols = np.flatnonzero(finite[top])
    assert np.all(full["R"][top, cols] > no_rim["R"][top, cols])
    centre = 64
    assert full["R"][centre, centre] == no_rim["R"][centre, centre]


def test_material_arrays_of_the_wrong_shape_are_refused():
    _, f, uv = _quad()
    with pytest.raises(ValueError, match="vertex_colors"):
        gl_render.Renderer(f, 4, width=8, height=8, material=_Material(vertex_colors=np.ones((3, 3))))
    with pytest.raises(ValueError, match="uv"):
        gl_render.Renderer(f, 4, width=8, height=8,
                           material=_Material(uv=uv[:3], texture=np.zeros((4, 4, 3), np.uint8)))
    with pytest.raises(ValueError, match="corner_uv"):
        gl_render.Renderer(f, 4, width=8, height=8,
                           material=_Material(corner_uv=uv[:3], texture=np.zeros((4, 4, 3), np.uint8)))
    with pytest.raises(ValueError, match="antialias"):
        gl_render.Renderer(f, 4, width=8, height=8, antialias="msaa")


def _head_on_a_body(facing_axis: int = 2, sign: float = 1.0):
    """A unit-sphere head on a large box body below it, 12 feature points on the face's cap
    (looking along +/- axis ``facing_axis``); Y up."""
    head, hf = _sphere(3)
    body = trimesh.creation.box(extents=(4.0, 6.0, 3.0))
    bv = np.asarray(body.vertices) - [0, 4.2, 0]
    v = np.r_[head, bv]
    f = np.r_[hf, np.asarray(body.faces) + len(head)].astype(np.int32)
    front = np.zeros(3)
    front[facing_axis] = sign
    cap = np.flatnonzero(head @ front > 0.75)
    features = head[cap[np.linspace(0, len(cap) - 1, 12).astype(int)]]
    return v, f, features, front


@pytest.mark.parametrize(("axis", "sign"), [(2, 1.0), (0, -1.0), (0, 1.0), (2, -1.0)])
def test_facing_is_estimated_from_the_features_even_on_a_body(axis, sign):
    v, _, features, front = _head_on_a_body(axis, sign)
    np.testing.assert_array_equal(camera_mod.estimate_facing(features, v, up=[0, 1, 0]), front)


def test_head_camera_frames_the_face_not_the_body():
    """Without a manifest camera, the feature points fill the frame (to about 1 / margin) and
    sit inside it; framing the whole mesh, as before, made them small."""
    v, f, features, front = _head_on_a_body()
    cam = camera_mod.rig_camera({}, v, feature_points=features, width=96, height=64)
    xy, _ = camera_mod.project(features, cam)
    assert np.all((xy > 0) & (xy < [96, 64]))
    span = np.ptp(xy, axis=0) / [96, 64]
    assert 0.6 / 1.5 < span.max() < 1 / 1.5 + 1e-6
    whole = camera_mod.rig_camera({}, v, width=96, height=64)
    assert np.ptp(camera_mod.project(features, whole)[0], axis=0).max() / 64 < 0.5 * span.max()
    # from the front of the face: the camera is on the features' side, turned by 20 degrees
    look = -cam.view[2, :3]                                  # the camera's forward in world axes
    assert np.degrees(np.arccos(-look @ front)) == pytest.approx(np.hypot(20.0, 8.0), abs=1.5)
    ch = _render(v, f, cam)
    assert np.isfinite(ch["Z"]).mean() > 0.25
    # straight on: the target is on the axis through the camera, and turned to the face's left
    straight = camera_mod.head_camera(features, v, up=[0, 1, 0], turn_deg=0, elevation_deg=0)
    d = np.subtract(straight["position"], straight["target"])
    np.testing.assert_allclose(d / np.linalg.norm(d), front, atol=1e-12)
    left = camera_mod.head_camera(features, v, up=[0, 1, 0], turn_deg=30, elevation_deg=0)
    assert np.subtract(left["position"], left["target"])[0] > 0      # +X is the face's left


def test_a_manifest_camera_with_position_and_target_wins():
    v, _, features, _ = _head_on_a_body()
    given = {"position": [3.0, 1.0, 9.0], "target": [0.0, 0.5, 0.0], "up": [0, 1, 0], "fov_deg": 25.0,
             "near": 1.0, "far": 50.0}
    cam = camera_mod.rig_camera(given, v, feature_points=features, width=32, height=32)
    want = camera_mod.camera_from_dict(given, width=32, height=32)
    np.testing.assert_array_equal(cam.view, want.view)
    np.testing.assert_array_equal(cam.projection, want.projection)
    # a camera with only some keys: framed on the head, its field of view kept
    narrow = camera_mod.rig_camera({"fov_deg": 15.0}, v, feature_points=features, width=32, height=32)
    assert narrow.projection[1, 1] == pytest.approx(1 / np.tan(np.radians(7.5)))
    xy, _ = camera_mod.project(features, narrow)
    assert np.all((xy > 0) & (xy < 32))


def test_posed_vertices_apply_deformation_then_head_pose():
    v, _ = _sphere(1)
    rng = np.random.default_rng(0)
    w = rng.uniform(0, 1, (len(v), 3)).astype(np.float32)
    w /= w.sum(1, keepdims=True)
    d = rng.normal(0, 0.1, (4, 3, 3))
    angle = np.radians(20)
    h = np.tile(np.eye(4), (4, 1, 1))
    h[2, :3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    h[2, :3, 3] = [0.1, 0.2, -0.3]
    got = posing.posed_vertices(v, w, d, h)
    deformed = v[None] + np.einsum("vk,fkc->fvc", w, d)
    want = np.einsum("fij,fvj->fvi", h[:, :3, :3], deformed) + h[:, None, :3, 3]
    assert got.shape == (4, len(v), 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(posing.posed_vertices(v, w, d), deformed, atol=1e-5)


def test_resample_linear():
    d = np.arange(11, dtype=np.float64)[:, None, None] * np.ones((1, 2, 3))
    same, none = resample_linear(d, None, source_fps=25, fps=25)
    np.testing.assert_array_equal(same, d)
    assert none is None
    half, _ = resample_linear(d, None, source_fps=50, fps=25)
    np.testing.assert_allclose(half[:, 0, 0], np.arange(0, 11, 2))
    h = np.tile(np.eye(4), (2, 1, 1))
    h[1, :3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]       # 90 degrees about z
    h[1, :3, 3] = [2, 0, 0]
    d2, h2 = resample_linear(d[:2], h, source_fps=1, fps=2)
    assert len(d2) == 3 and h2 is not None
    c = np.cos(np.radians(45))
    np.testing.assert_allclose(h2[1, :3, :3], [[c, -c, 0], [c, c, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(h2[1, :3, 3], [1, 0, 0])
    np.testing.assert_allclose(h2[2], h[1], atol=1e-12)


def test_png_and_contact_sheet_read_back(tmp_path):
    oiio = pytest.importorskip("OpenImageIO")
    rng = np.random.default_rng(1)
    tiles = [rng.integers(0, 256, (6, 8, 3)).astype(np.uint8) for _ in range(5)]
    sheet = sheets.contact_sheet(tiles, columns=2, gap=1)
    assert sheet.shape == (3 * 7 + 1, 2 * 9 + 1, 3)
    np.testing.assert_array_equal(sheet[8:14, 10:18], tiles[3])
    data = image_io.encode_png(sheet)
    assert zlib.crc32(data) == zlib.crc32(image_io.encode_png(sheet))
    path = image_io.write_png(tmp_path / "s.png", sheet)
    assert path.read_bytes() == data
    buf = oiio.ImageBuf(str(path))
    np.testing.assert_array_equal(buf.get_pixels(oiio.UINT8), sheet)
    np.testing.assert_array_equal(image_io.read_image(path), sheet)


def _old_encode_png(rgb: np.ndarray) -> bytes:
    """The hand-written encoder the render stage used before Pillow (kept here only to compare)."""
    h, w = rgb.shape[:2]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, 3 * w)], axis=1).tobytes()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(
            ">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


@pytest.mark.parametrize("shape", [(1, 1), (7, 13), (40, 31)])
def test_pillow_png_has_the_pixels_the_old_encoder_wrote(tmp_path, shape):
    """The contact sheets changed bytes, not pixels: both decode (with Pillow) to the same image."""
    rng = np.random.default_rng(sum(shape))
    rgb = rng.integers(0, 256, (*shape, 3)).astype(np.uint8)
    rgb[: shape[0] // 2] = 40                      # flat areas, as on a contact sheet's ground
    old, new = tmp_path / "old.png", image_io.write_png(tmp_path / "new.png", rgb)
    old.write_bytes(_old_encode_png(rgb))
    with Image.open(old) as a, Image.open(new) as b:
        assert a.mode == b.mode == "RGB" and a.size == b.size == (shape[1], shape[0])
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(image_io.read_image(new), rgb)


def test_image_encoders_refuse_what_is_not_rgb8():
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        image_io.encode_png(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        image_io.encode_jpeg(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="quality"):
        image_io.encode_jpeg(np.zeros((4, 4, 3), np.uint8), quality=0)


# ---------------------------------------------------------------- run_item

def _inputs(root: Path, *, n_frames: int = 6, camera: bool = True) -> dict[str, Path]:
    v, f = _sphere(2)
    cam = {}
    if camera:
        cam = {"position": [0.5, 0.3, 3.5], "target": [0, 0, 0], "up": [0, 1, 0],
               "fov_deg": 40.0, "near": 0.5, "far": 10.0}
    weights = np.zeros((len(v), 2), np.float32)
    upper = v[:, 1] > 0
    weights[upper, 0], weights[~upper, 1] = 1, 1
    Rig(rest_vertices=v, faces=f, feature_points=np.array([[0, 1.0, 0], [0, -1.0, 0]]), weights=weights,
        static_weight=np.zeros(len(v), np.float32), feature_vertex=np.array([0, 1]),
        vertex_region=np.full(len(v), -1, np.int8), character="ball", units="cm", up_axis="Y",
        camera=cam).save(root / "rig")
    d = np.zeros((n_frames, 2, 3))
    d[:, 1, 1] = -0.1 * np.arange(n_frames)                 # the jaw drops
    h = np.tile(np.eye(4), (n_frames, 1, 1))
    h[:, 0, 3] = 0.05 * np.arange(n_frames)                 # the head moves right
    Retargeted(displacements=d, mapped=np.zeros_like(d), head_pose=h, actor_displacements=np.zeros_like(d),
               fps=25, character="ball").save(root / "ret")
    return {"rig": root / "rig", "retarget": root / "ret"}


def _ctx(inputs, out: Path, **params) -> ItemContext:
    out.mkdir(parents=True)
    return ItemContext(
        item="render/ball/S0007", stage="render",
        partition={"character": "ball", "sentence": "S0007"},
        params=render.Params.from_mapping({"width": W, "height": H, "contact_tile_width": 32, **params}),
        inputs=inputs, out_dir=out, sentence={"id": "S0007", "text": "a ball speaks"},
        character={"name": "ball"},
    )


def test_run_item_writes_frames_contact_sheet_and_is_byte_identical(tmp_path):
    inputs = _inputs(tmp_path)
    a = render.run_item(_ctx(inputs, tmp_path / "a"))
    render.run_item(_ctx(inputs, tmp_path / "b"))
    names = sorted(p.name for p in (tmp_path / "a" / "frames").iterdir())
    assert names == [f"S0007.{i:04d}.exr" for i in range(6)]
    assert a["n_rendered"] == 6 and a["compression"] == "RLE"
    for rel in [*(f"frames/{n}" for n in names), "contact.png", "preview.jpg", "render.json"]:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    channels, header = exr_io.read_exr(tmp_path / "a" / "frames" / names[3])
    assert set(channels) == set(gl_render.CHANNELS)
    assert header["compression"] == "RLE"
    assert (header["sentence"], header["character"], header["frame"]) == ("S0007", "ball", 3)
    assert header["fps"] == 25.0 and header["characterId"] == frames_mod.character_id("ball")
    assert header["view"].dtype == np.float32 and header["projection"].shape == (4, 4)
    np.testing.assert_allclose(header["worldToNDC"].T, header["projection"] @ header["view"],
                               rtol=1e-5, atol=1e-6)
    assert (tmp_path / "a" / "contact.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_run_item_frames_follow_the_head_and_the_camera_in_the_header(tmp_path):
    inputs = _inputs(tmp_path)
    render.run_item(_ctx(inputs, tmp_path / "a"))
    render.run_item(_ctx(inputs, tmp_path / "still", head_motion=False))
    ch, header = exr_io.read_exr(tmp_path / "a" / "frames" / "S0007.0005.exr")
    still, _ = exr_io.read_exr(tmp_path / "still" / "frames" / "S0007.0005.exr")
    cam = camera_mod.Camera(view=header["view"].astype(np.float64),
                           projection=header["projection"].astype(np.float64), width=W, height=H)
    # The top vertex is moved by the head only (x += 0.25): its pixel and distance agree.
    top = np.array([[0.25, 1.0, 0.0]])
    (x, y), = camera_mod.project(top, cam)[0]
    cols = np.flatnonzero(np.isfinite(ch["Z"][int(y) + 1]))
    still_cols = np.flatnonzero(np.isfinite(still["Z"][int(y) + 1]))
    assert cols.mean() > still_cols.mean() + 1
    assert cols.min() <= x <= cols.max() + 1
    # Frame 0 has no motion; later frames move right (head) and, below, down (jaw).
    first, _ = exr_io.read_exr(tmp_path / "a" / "frames" / "S0007.0000.exr")
    assert not first["motion.X"].any() and not first["motion.Y"].any()
    covered = np.isfinite(ch["Z"])
    assert np.median(ch["motion.X"][covered].astype(np.float32)) > 0.3


def test_run_item_stride_and_oiio_reader_agree(tmp_path):
    oiio = pytest.importorskip("OpenImageIO")
    inputs = _inputs(tmp_path)
    render.run_item(_ctx(inputs, tmp_path / "all"))
    render.run_item(_ctx(inputs, tmp_path / "odd", stride=2, compression="PIZ"))
    names = sorted(p.name for p in (tmp_path / "odd" / "frames").iterdir())
    assert names == ["S0007.0000.exr", "S0007.0002.exr", "S0007.0004.exr"]
    full, _ = exr_io.read_exr(tmp_path / "all" / "frames" / "S0007.0002.exr")
    sparse, header = exr_io.read_exr(tmp_path / "odd" / "frames" / "S0007.0002.exr")
    assert header["compression"] == "PIZ" and header["frameStride"] == 2
    for name in gl_render.CHANNELS:                 # motion still refers to frame 1
        np.testing.assert_array_equal(sparse[name], full[name])
    inp = oiio.ImageInput.open(str(tmp_path / "odd" / "frames" / "S0007.0002.exr"))
    try:
        spec = inp.spec()
        assert sorted(spec.channelnames) == sorted(gl_render.CHANNELS)
        assert spec.getattribute("sentence") == "S0007" and spec.getattribute("frame") == 2
        formats = [str(f) for f in spec.channelformats]
        for i, name in enumerate(spec.channelnames):
            pixels = np.squeeze(inp.read_image(0, 0, i, i + 1, formats[i]), -1)
            np.testing.assert_array_equal(pixels, sparse[name])
    finally:
        inp.close()


def test_run_item_frames_a_mesh_without_a_manifest_camera(tmp_path):
    inputs = _inputs(tmp_path, n_frames=2, camera=False)
    render.run_item(_ctx(inputs, tmp_path / "a"))
    ch, _ = exr_io.read_exr(tmp_path / "a" / "frames" / "S0007.0000.exr")
    rows, cols = np.nonzero(np.isfinite(ch["Z"]))
    assert rows.min() > 0 and cols.min() > 0 and rows.max() < H - 1 and cols.max() < W - 1
    assert len(rows) > 0.3 * W * H                   # the head fills the frame


def test_parameters_are_checked_before_anything_runs():
    """An unknown compression or a size out of range is a manifest error naming the key (the
    stage used to find out only when the item ran)."""
    with pytest.raises(ManifestError, match="one of DWAA") as info:
        render.Params.from_mapping({"compression": "B44"}, file="corpus.yaml", key="stage_parameters.render")
    assert info.value.key_path == "stage_parameters.render.compression"
    for key, value in (("width", 0), ("stride", 0), ("preview_quality", 101), ("fps", 0.0)):
        with pytest.raises(ManifestError) as info:
            render.Params.from_mapping({key: value}, file="corpus.yaml", key="stage_parameters.render")
        assert info.value.key_path == f"stage_parameters.render.{key}"
    assert render.Params.corpus_fields() == {"fps": "fps"}
    assert render.Params().to_dict() == {
        "width": 512, "height": 512, "fps": 25.0, "stride": 1, "compression": "RLE", "exr_threads": 2,
        "antialias": "fxaa", "head_motion": True,
        "contact_tiles": 16, "contact_columns": 4, "contact_tile_width": 128, "preview_tile_width": 128,
        "preview_columns": 10, "preview_quality": 85}


def test_context_is_made_once_per_process():
    assert gl_render.get_context() is gl_render.get_context()
    assert "renderer" in gl_render.context_info()


def test_run_item_preview_holds_every_rendered_frame_in_order(tmp_path):
    """preview.jpg (decoded by OpenImageIO) has the beauty of rendered frame i as tile i, in rows
    of ``preview_columns``, as render.json says; the dashboard plays it with the audio."""
    oiio = pytest.importorskip("OpenImageIO")
    inputs = _inputs(tmp_path, n_frames=7)
    render.run_item(_ctx(inputs, tmp_path / "a", stride=2, preview_columns=3,
                         preview_tile_width=W // 2))
    record = RenderRecord.load(tmp_path / "a")
    assert record.frames == tuple(f"S0007.{f:04d}.exr" for f in (0, 2, 4, 6)) and record.stride == 2
    meta = json.loads((tmp_path / "a" / "render.json").read_text())["preview"]
    assert record.preview == meta
    assert meta == {"file": "preview.jpg", "count": 4, "columns": 3, "tile_width": W // 2,
                    "tile_height": H // 2, "fps": 12.5}
    sheet = oiio.ImageBuf(str(tmp_path / "a" / "preview.jpg")).get_pixels(oiio.UINT8)
    assert sheet.shape == (2 * (H // 2), 3 * (W // 2), 3)
    for i, f in enumerate((0, 2, 4, 6)):
        channels, _ = exr_io.read_exr(tmp_path / "a" / "frames" / f"S0007.{f:04d}.exr")
        want = sheets.thumbnail(channels, width=W // 2).astype(np.float64)
        r, c = divmod(i, 3)
        tile = sheet[r * (H // 2):(r + 1) * (H // 2), c * (W // 2):(c + 1) * (W // 2)]
        assert np.abs(tile - want).mean() < 3.0       # JPEG at quality 85
    # The frames differ (the jaw drops, the head moves), so the order is checked too.
    first = sheet[:H // 2, :W // 2].astype(np.float64)
    last = sheet[H // 2:, :W // 2].astype(np.float64)
    assert np.abs(first - last).mean() > 3.0


def test_sheet_builder_takes_every_nth_frame_for_the_contact_sheet_and_every_frame_for_the_preview():
    frames = [{c: np.full((8, 8), i / 10, np.float16) for c in ("R", "G", "B")} for i in range(7)]
    sb = sheets.SheetBuilder(len(frames), contact_tiles=3, contact_columns=2, contact_tile_width=4,
                             preview_columns=5, preview_tile_width=2)
    for ch in frames:
        sb.add(ch)
    assert sb.every == 3 and len(sb.tiles) == 3 and len(sb.previews) == 7
    for tile, i in zip(sb.tiles, (0, 3, 6), strict=True):
        np.testing.assert_array_equal(tile, sheets.thumbnail(frames[i], width=4))
    assert sb.contact_sheet().shape == (2 * (4 + 2) + 2, 2 * (4 + 2) + 2, 3)
    assert sb.preview().shape == (2 * 2, 5 * 2, 3)
    assert sb.preview_geometry(file="p.jpg", fps=12.5) == {
        "file": "p.jpg", "count": 7, "columns": 5, "tile_width": 2, "tile_height": 2, "fps": 12.5}
    short = sheets.SheetBuilder(2, preview_columns=10)
    short.add(frames[0])
    short.add(frames[1])
    assert short.columns == 2 and short.tiles[0] is short.previews[0]   # same widths: one thumbnail


# ---------------------------------------------------------------- beauty against Lambert's law

PAINT = (0.8, 0.4, 0.2)         # k / 255 each: exact through the MTL reader's 8-bit colour


def _painted_ball(root: Path) -> dict[str, Path]:
    """A unit UV sphere as an OBJ with an MTL colour (``PAINT``), its rig (no features that move)
    and a one-frame still clip: the render stage's inputs."""
    m = trimesh.creation.uv_sphere(radius=1.0, count=[64, 64])
    v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int32)
    (root / "ball.mtl").write_text("newmtl paint\nKd {} {} {}\n".format(*PAINT))
    (root / "ball.obj").write_text("\n".join(
        ["mtllib ball.mtl", "usemtl paint", *(f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in v),
         *(f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f)]) + "\n")
    cam = {"position": [0.9, 1.1, 3.4], "target": [0, 0, 0], "up": [0, 1, 0], "fov_deg": 40.0,
           "near": 0.5, "far": 10.0}
    Rig(rest_vertices=v, faces=f, feature_points=v[:1], weights=np.zeros((len(v), 1), np.float32),
        static_weight=np.zeros(len(v), np.float32), feature_vertex=np.array([0]),
        vertex_region=np.full(len(v), -1, np.int8), character="ball", units="cm", up_axis="Y",
        camera=cam).save(root / "rig")
    still = np.zeros((1, 1, 3))
    Retargeted(displacements=still, mapped=still, head_pose=np.eye(4)[None], actor_displacements=still,
               fps=25, character="ball").save(root / "ret")
    return {"rig": root / "rig", "retarget": root / "ret", "mesh": root / "ball.obj"}


def test_the_beauty_is_lambert_shading_of_the_material_colour(tmp_path):
    """The render stage's beauty of a painted unit sphere equals, per pixel and per channel,
    ``paint * (ambient + sum_i power_i max(n . l_i, 0))`` for the renderer's default lights (fixed
    to the camera) and ambient, ``n`` the EXR's normal pass, which is itself within half a degree
    of the sphere's analytic normal where each pixel's ray meets the sphere."""
    import inspect

    size = 96
    inputs = _painted_ball(tmp_path)
    render.run_item(_ctx(inputs, tmp_path / "out", width=size, height=size))
    ch, header = exr_io.read_exr(tmp_path / "out" / "frames" / "S0007.0000.exr")
    cam = camera_mod.Camera(view=header["view"].astype(np.float64),
                            projection=header["projection"].astype(np.float64), width=size, height=size)
    origins, dirs = _pixel_rays(cam)
    od = np.sum(origins * dirs, 1)                       # ray-sphere |o + t d| = 1, the nearer root
    disc = od**2 - (np.sum(origins**2, 1) - 1.0)
    t = -od - np.sqrt(np.maximum(disc, 0.0))
    sphere_normal = ((origins + t[:, None] * dirs) @ cam.view[:3, :3].T).reshape(size, size, 3)
    facing = (-(dirs * (origins + t[:, None] * dirs)).sum(1)).reshape(size, size)
    # Away from the rim: covered here and two pixels around (FXAA and coverage touch the rim
    # only) and facing the camera.
    covered = ch["A"].astype(np.float64) > 0
    inner = (disc.reshape(size, size) > 0) & (facing > 0.3) & ~np.any(
        [np.roll(~covered, (dy, dx), (0, 1)) for dy in range(-2, 3) for dx in range(-2, 3)], 0)
    assert inner.sum() > 3000
    normal = np.stack([ch[c].astype(np.float64) for c in ("N.X", "N.Y", "N.Z")], -1)[inner]
    cos = np.sum(normal * sphere_normal[inner], 1) / np.linalg.norm(normal, axis=1)
    assert np.degrees(np.arccos(np.minimum(cos, 1.0))).max() < 0.5     # the 64 x 64 mesh: 0.47 deg
    ambient = inspect.signature(gl_render.Renderer).parameters["ambient"].default
    light = np.full(len(normal), ambient)
    for direction, power in gl_render.THREE_POINT:
        light += power * np.maximum(normal @ (np.asarray(direction) / np.linalg.norm(direction)), 0.0)
    # Tolerance: the shader lights the float32 normal the N pass holds rounded to half (each
    # component within 2^-11 of it, so n . l within sqrt(3) 2^-11 for each light), and the beauty
    # is half float computed in float32 (2^-10 relative).
    total = sum(power for _, power in gl_render.THREE_POINT)
    for i, c in enumerate("RGB"):
        expected = PAINT[i] * light
        tol = PAINT[i] * total * np.sqrt(3) * 2.0**-11 + expected * 2.0**-10
        err = np.abs(ch[c].astype(np.float64)[inner] - expected)
        assert np.all(err <= tol), (c, float(err.max()), float((err / tol).max()))   # 0.35 tol at most
