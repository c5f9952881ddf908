"""Multi-pass EXR renders of one sentence on one character, plus a contact sheet.

Shapes: ``rest_vertices (V, 3)``, ``faces (T, 3)`` int, ``weights (V, K)``, ``displacements
(F, K, 3)`` (character units, output fps), ``head_pose (F, 4, 4)`` (column-vector convention,
``x_world = head_pose @ x``), ``vertices (F, V, 3)`` float32 posed (deformed, then moved by the head
pose). Channels and pixel conventions are in :mod:`pipeline.rendering.gl`.

Each rendered frame ``f`` (every ``stride``-th frame at ``fps``) is ``frames/<S>.<ffff>.exr`` with
header attributes ``sentence``, ``text``, ``character``, ``characterId``, ``frame``, ``fps``,
``frameStride``; the camera as ``view`` and ``projection`` (M44f, column-vector convention as in
the rest of the pipeline: ``clip = projection @ view @ x``) and as OpenEXR's standard
``worldToCamera`` and ``worldToNDC`` (M44f in Imath's row-vector convention, i.e. transposed).
Motion vectors always refer to frame ``f - 1`` at ``fps`` (whatever the stride).

Published layout::

    <character>/renders/<S>/<S>.0000.exr ...
    <character>/renders/<S>.contact.png      every n-th beauty frame, sRGB, in a grid
    <character>/renders/<S>.preview.jpg      every rendered beauty frame, small, in rows of
                                             ``preview_columns``: the dashboard plays it with
                                             the sentence's audio (geometry in render.json)
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.characters.skinning import deform
from pipeline.errors import InputError, StageError
from pipeline.formats import exr as exr_io
from pipeline.formats.artifacts import load_npz, save_json
from pipeline.rendering import gl as gl_render

__all__ = [
    "DEFAULTS",
    "character_id",
    "contact_sheet",
    "encode_jpeg",
    "encode_png",
    "frame_attributes",
    "posed_vertices",
    "render_frames",
    "resample_motion",
    "run_item",
    "thumbnail",
]

DEFAULTS: dict[str, Any] = {
    "width": 512,
    "height": 512,
    "fps": 25.0,            # output frame rate; the clip is resampled when its own rate differs
    "stride": 1,            # render every n-th output frame
    "compression": "ZIP",
    "head_motion": True,    # move the whole head by head_pose (as the USD layer does)
    "contact_tiles": 16,    # at most this many frames on the contact sheet
    "contact_columns": 4,
    "contact_tile_width": 128,
    "preview_tile_width": 128,   # about this wide, each frame of preview.jpg
    "preview_columns": 10,
    "preview_quality": 85,       # JPEG quality
}
_CHUNK = 32                 # frames deformed at once


def character_id(name: str) -> int:
    """A stable object id in ``[1, 2**24)`` for a character name (CRC-32 based)."""
    return zlib.crc32(name.encode("utf-8")) % (2**24 - 1) + 1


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
    from scipy.spatial.transform import Rotation, Slerp

    h = np.asarray(head_pose, dtype=np.float64)
    out_h = np.tile(np.eye(4), (n_out, 1, 1))
    if len(h) == 1:
        out_h[:] = h[0]
    else:
        out_h[:, :3, :3] = Slerp(np.arange(len(h)), Rotation.from_matrix(h[:, :3, :3]))(
            np.minimum(t, len(h) - 1)).as_matrix()
    out_h[:, :3, 3] = (1 - a[:, :, 0]) * h[i0, :3, 3] + a[:, :, 0] * h[i1, :3, 3]
    return out_d, out_h


def render_frames(
    rest_vertices: np.ndarray,
    faces: np.ndarray,
    weights: np.ndarray,
    displacements: np.ndarray,
    camera: gl_render.Camera,
    *,
    head_pose: np.ndarray | None = None,
    frames: Sequence[int] | None = None,
    object_id: int = 1,
    timings: dict[str, float] | None = None,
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
    """
    import time

    d = np.asarray(displacements)
    n = len(d)
    idx = np.arange(n) if frames is None else np.asarray(frames, dtype=np.int64)
    if idx.ndim != 1 or (len(idx) and (idx.min() < 0 or idx.max() >= n or np.any(np.diff(idx) <= 0))):
        raise ValueError(f"`frames` must be increasing indices in [0, {n})")
    h = None if head_pose is None else np.asarray(head_pose)
    w = np.asarray(weights, dtype=np.float32)
    t = timings if timings is not None else {}
    with gl_render.Renderer(faces, len(rest_vertices), width=camera.width,
                            height=camera.height) as renderer:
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
    camera: gl_render.Camera,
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


def thumbnail(channels: dict[str, np.ndarray], *, width: int) -> np.ndarray:
    """Tone-mapped beauty, box-filtered down by an integer factor to about ``width``.

    Returns
    -------
    (h, w, 3) uint8 ndarray
        sRGB-encoded, values clipped to [0, 1] first.
    """
    rgb = np.stack([channels[c].astype(np.float32) for c in ("R", "G", "B")], axis=-1)
    k = max(1, rgb.shape[1] // max(1, int(width)))
    hh, ww = rgb.shape[0] // k, rgb.shape[1] // k
    rgb = rgb[:hh * k, :ww * k].reshape(hh, k, ww, k, 3).mean(axis=(1, 3))
    lin = np.clip(rgb, 0.0, 1.0)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def contact_sheet(tiles: Sequence[np.ndarray], *, columns: int = 4, gap: int = 2) -> np.ndarray:
    """Thumbnails in rows of ``columns`` on a dark grey ground.

    Parameters
    ----------
    tiles : sequence of (h, w, 3) uint8 ndarray, all the same shape

    Returns
    -------
    (H, W, 3) uint8 ndarray
    """
    if not tiles:
        raise ValueError("`tiles` must hold at least one (h, w, 3) image")
    th, tw = tiles[0].shape[:2]
    cols = max(1, min(int(columns), len(tiles)))
    rows = -(-len(tiles) // cols)
    sheet = np.full((rows * (th + gap) + gap, cols * (tw + gap) + gap, 3), 40, np.uint8)
    for i, tile in enumerate(tiles):
        if tile.shape != (th, tw, 3):
            raise ValueError(f"tile {i} has shape {tile.shape}, the first {(th, tw, 3)}")
        r, c = divmod(i, cols)
        y, x = gap + r * (th + gap), gap + c * (tw + gap)
        sheet[y:y + th, x:x + tw] = tile
    return sheet


def encode_png(rgb: np.ndarray) -> bytes:
    """A truecolour 8-bit PNG of an ``(H, W, 3) uint8`` image (zlib, no filter; deterministic)."""
    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"`rgb` must be an (H, W, 3) uint8 array, got {a.shape} {a.dtype}")
    h, w = a.shape[:2]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), a.reshape(h, 3 * w)], axis=1).tobytes()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(
            ">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def encode_jpeg(rgb: np.ndarray, *, quality: int = 85) -> bytes:
    """A baseline JPEG of an ``(H, W, 3) uint8`` image (Pillow's libjpeg; the same bytes for the
    same pixels and settings)."""
    import io

    from PIL import Image

    a = np.asarray(rgb)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
        raise ValueError(f"`rgb` must be an (H, W, 3) uint8 array, got {a.shape} {a.dtype}")
    buf = io.BytesIO()
    Image.fromarray(a, mode="RGB").save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


def run_item(ctx: Any) -> dict[str, Any]:
    """Write ``frames/<S>.<ffff>.exr``, ``contact.png``, ``preview.jpg`` and ``render.json`` for
    one sentence.

    Inputs: ``rig`` (folder with ``rig.npz``), ``retarget`` (folder with ``retarget.npz``).
    """
    import time

    p = {**DEFAULTS, **(ctx.params or {})}
    width, height, stride = int(p["width"]), int(p["height"]), int(p["stride"])
    compression = str(p["compression"])
    if compression not in exr_io.COMPRESSIONS:
        raise StageError("render", ctx.item, f"parameter compression must be one of "
                         f"{sorted(exr_io.COMPRESSIONS)}, got {compression!r}")
    if width < 1 or height < 1 or stride < 1:
        raise StageError("render", ctx.item, f"parameters width, height and stride must be "
                         f"positive, got {width}, {height}, {stride}")
    take = (ctx.take or {}).get("id")
    sentence = (ctx.sentence or {}).get("id") or ctx.partition.get("sentence")
    text = str((ctx.sentence or {}).get("text", ""))

    rig, rig_meta = _load(ctx.inputs["rig"], "rig.npz", take)
    ret, ret_meta = _load(ctx.inputs["retarget"], "retarget.npz", take)
    character = str((ctx.character or {}).get("name") or rig_meta.get("character")
                    or ctx.partition.get("character"))
    try:
        rest, faces, weights = rig["rest_vertices"], rig["faces"], rig["weights"]
        displacements = ret["displacements"]
    except KeyError as exc:
        raise InputError(ctx.inputs["rig"], f"missing array {exc}", take=take) from exc
    head_pose = ret.get("head_pose") if bool(p["head_motion"]) else None
    source_fps = float(ret_meta.get("fps") or p["fps"] or 25.0)
    fps = float(p["fps"] or source_fps)
    try:
        displacements, head_pose = resample_motion(displacements, head_pose,
                                                   source_fps=source_fps, fps=fps)
        cam_dict = rig_meta.get("camera") or {}
        if not {"position", "target"} <= set(cam_dict):
            cam_dict = {**gl_render.framing_camera(rest, up_axis=str(rig_meta.get("up_axis", "Y"))),
                        **cam_dict}
        camera = gl_render.camera_from_dict(cam_dict, width=width, height=height)
    except ValueError as exc:
        raise InputError(Path(ctx.inputs["retarget"]), str(exc), take=take) from exc

    out = Path(ctx.out_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    frames = np.arange(0, len(displacements), stride)
    every = max(1, -(-len(frames) // max(1, int(p["contact_tiles"]))))
    timings: dict[str, float] = {}
    tiles, previews, sizes, names = [], [], [], []
    oid = character_id(character)
    try:
        stream = render_frames(rest, faces, weights, displacements, camera, head_pose=head_pose,
                               frames=frames, object_id=oid, timings=timings)
        for k, (f, channels) in enumerate(stream):
            t0 = time.perf_counter()
            name = f"{sentence}.{f:04d}.exr"
            attrs = frame_attributes(camera, sentence=sentence, text=text, character=character,
                                     frame=f, fps=fps, stride=stride)
            exr_io.write_exr(out / "frames" / name, channels, attributes=attrs,
                             compression=compression)
            timings["exr"] = timings.get("exr", 0.0) + time.perf_counter() - t0
            sizes.append((out / "frames" / name).stat().st_size)
            names.append(name)
            previews.append(thumbnail(channels, width=int(p["preview_tile_width"])))
            if k % every == 0:      # the same tile when both widths agree (the defaults)
                tiles.append(previews[-1] if p["contact_tile_width"] == p["preview_tile_width"]
                             else thumbnail(channels, width=int(p["contact_tile_width"])))
    except ValueError as exc:
        raise InputError(Path(ctx.inputs["rig"]), str(exc), take=take) from exc
    except RuntimeError as exc:      # no EGL display / context, shader or driver failure
        raise StageError("render", ctx.item, f"GL rendering failed: {exc}") from exc
    (out / "contact.png").write_bytes(encode_png(contact_sheet(tiles, columns=int(p["contact_columns"]))))
    preview_columns = max(1, min(int(p["preview_columns"]), len(previews)))
    (out / "preview.jpg").write_bytes(encode_jpeg(
        contact_sheet(previews, columns=preview_columns, gap=0), quality=int(p["preview_quality"])))
    gl = gl_render.context_info()
    summary = {
        "sentence": sentence,
        "character": character,
        "character_id": oid,
        "fps": fps,
        "stride": stride,
        "width": width,
        "height": height,
        "compression": compression,
        "n_frames": len(displacements),
        "frames": names,
        "contact_every": every,
        # preview.jpg: frame i of the rendered frames (at fps / stride) is the tile in row
        # i // columns, column i % columns
        "preview": {"file": "preview.jpg", "count": len(previews), "columns": preview_columns,
                    "tile_width": int(previews[0].shape[1]), "tile_height": int(previews[0].shape[0]),
                    "fps": fps / stride},
        "bytes": int(sum(sizes)),
        "camera": {"view": camera.view.tolist(), "projection": camera.projection.tolist()},
        "gl_renderer": gl["renderer"],
    }
    save_json(out / "render.json", summary)
    return {**{k: v for k, v in summary.items() if k not in ("frames", "camera")},
            "n_rendered": len(names), "seconds": {k: round(v, 3) for k, v in timings.items()}}


def _load(path: Any, name: str, take: str | None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    file = Path(path)
    if file.is_dir():
        file = file / name
    try:
        return load_npz(file)
    except (OSError, ValueError) as exc:
        raise InputError(file, f"cannot read: {exc}", take=take) from exc
