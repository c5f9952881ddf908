"""Render stage: multi-pass EXR frames of one sentence on one character, a contact sheet and a
preview of every frame for the dashboard.

Inputs: ``rig`` (:class:`~pipeline.artifacts.Rig`) and ``retarget``
(:class:`~pipeline.artifacts.Retargeted`). The clip is resampled to ``fps``, posed
(:mod:`pipeline.rendering.posing`), rendered with the rig's camera (the manifest's when it
gives a position and target, else framed on the feature points:
:func:`pipeline.rendering.camera.rig_camera`; :mod:`pipeline.rendering.frames`, channels as in
:mod:`pipeline.rendering.gl`) and reviewed (:mod:`pipeline.rendering.sheets`). Outputs, in
``ctx.out_dir``: ``frames/<S>.<ffff>.exr`` (every ``stride``-th frame at ``fps``, via
:mod:`pipeline.formats.exr`), ``contact.png`` and ``preview.jpg`` (:mod:`pipeline.formats.image`)
and ``render.json`` (:class:`~pipeline.artifacts.RenderRecord`).

Published layout::

    <character>/renders/<S>/<S>.0000.exr ...
    <character>/renders/<S>.contact.png      every n-th beauty frame, sRGB, in a grid
    <character>/renders/<S>.preview.jpg      every rendered beauty frame, small, in rows of
                                             ``preview_columns``: the dashboard plays it with
                                             the sentence's audio (geometry in render.json)
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import RenderRecord, Retargeted, Rig
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError, StageError
from pipeline.formats import exr as exr_io
from pipeline.formats.image import write_jpeg, write_png
from pipeline.formats.mesh_material import MeshMaterial, load_mesh_material
from pipeline.mocap.resample import resample_linear
from pipeline.params import StageParams, param
from pipeline.rendering import gl as gl_render
from pipeline.rendering.camera import rig_camera
from pipeline.rendering.frames import character_id, frame_attributes, render_frames
from pipeline.rendering.sheets import SheetBuilder

__all__ = ["Params", "RenderParams", "run_item"]


@dataclass(frozen=True)
class RenderParams(StageParams):
    """The render stage's parameters (the EXR compression names are the format module's)."""

    width: int = param(512, min=1, max=16384, help="image width in pixels")
    height: int = param(512, min=1, max=16384, help="image height in pixels")
    fps: float | None = param(25.0, above=0.0, corpus="fps",
                              help="output frame rate; clips at another rate are resampled (slerp for head "
                                   "rotation); null: the clip's own rate")
    stride: int = param(1, min=1, help="render every n-th output frame (motion vectors still refer to frame f-1)")
    compression: str = param("RLE", choices=exr_io.COMPRESSIONS,
                             help="EXR compression (all lossless but PXR24, DWAA, DWAB); RLE costs half ZIP's CPU "
                                  "at 512x512 for files 1.9x larger; ZSTD and HTJ2K32 are smaller but need readers "
                                  "on OpenEXR 3.4+ (benchmarks/bench_render.py, README: Renders)")
    exr_threads: int = param(2, min=0, help="OpenEXR's thread pool (compresses a frame's chunks in parallel; "
                                            "0: on the writing thread); files are written in the background "
                                            "while the next frame renders")
    antialias: str = param("fxaa", choices=gl_render.ANTIALIAS,
                           help="antialiasing of the beauty (R, G, B, A); depth, normals, motion and id are never "
                                "filtered")
    head_motion: bool = param(True, help="move the whole head by head_pose, as the USD layer does")
    contact_tiles: int = param(16, min=1, help="at most this many frames on the contact sheet (every n-th)")
    contact_columns: int = param(4, min=1, help="contact sheet tiles per row")
    contact_tile_width: int = param(128, min=1, help="contact sheet tiles about this wide, in pixels")
    preview_tile_width: int = param(128, min=1, help="preview.jpg: every rendered frame, about this wide, "
                                                     "played by the dashboard")
    preview_columns: int = param(10, min=1, help="preview.jpg tiles per row")
    preview_quality: int = param(85, min=1, max=100, help="JPEG quality of preview.jpg")


Params = RenderParams


def _motion(ret: Retargeted, params: RenderParams, path: Path,
            take: str | None) -> tuple[np.ndarray, np.ndarray | None, float]:
    """The clip's displacements and head pose at the output rate, and that rate."""
    source_fps = float(ret.fps or params.fps or 25.0)
    fps = float(params.fps or source_fps)
    head_pose = ret.head_pose if params.head_motion else None
    try:
        displacements, head_pose = resample_linear(ret.displacements, head_pose, source_fps=source_fps, fps=fps)
    except ValueError as exc:
        raise InputError(path, str(exc), take=take) from exc
    return displacements, head_pose, fps


def _write_frames(
    stream: Iterator[tuple[int, dict[str, np.ndarray]]], folder: Path, *,
    name: Callable[[int], str], attributes: Callable[[int], dict[str, Any]], compression: str,
    sheets: SheetBuilder, timings: dict[str, float],
) -> tuple[list[str], int]:
    """Write each rendered frame as EXR (in the background) and give it to the sheets: (file names,
    total bytes). ``timings["exr_wait"]``: the time the render waited for the writer."""
    with exr_io.ExrWriter() as writer:
        for f, channels in stream:
            t0 = time.perf_counter()
            writer.write(folder / name(f), channels, attributes=attributes(f), compression=compression)
            timings["exr_wait"] = timings.get("exr_wait", 0.0) + time.perf_counter() - t0
            sheets.add(channels)
    return [p.name for p in writer.paths], sum(p.stat().st_size for p in writer.paths)


def _material(ctx: ItemContext, n_vertices: int, take: str | None) -> MeshMaterial | None:
    """The character mesh's own material (colour, vertex colours, texture) for the beauty pass,
    per vertex id of the rig; None (grey) when the file gives none."""
    mesh = ctx.inputs.get("mesh")
    if not mesh:
        return None
    material = load_mesh_material(mesh, part=(ctx.character or {}).get("mesh_part"))
    if not material.given:
        return None
    n = len(material.uv) if material.uv is not None else len(material.vertex_colors) \
        if material.vertex_colors is not None else n_vertices
    if n != n_vertices:
        raise InputError(Path(mesh), f"the mesh's material has {n} vertices, the rig {n_vertices}", take=take)
    return material


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Write ``frames/<S>.<ffff>.exr``, ``contact.png``, ``preview.jpg`` and ``render.json`` for
    one sentence."""
    params: RenderParams = ctx.params
    take = (ctx.take or {}).get("id")
    sentence = str((ctx.sentence or {}).get("id") or ctx.partition.get("sentence"))
    text = str((ctx.sentence or {}).get("text", ""))
    rig = Rig.load(ctx.inputs["rig"])
    ret = Retargeted.load(ctx.inputs["retarget"])
    character = str((ctx.character or {}).get("name") or rig.character or ctx.partition.get("character"))
    displacements, head_pose, fps = _motion(ret, params, Path(ctx.inputs["retarget"]), take)
    try:
        camera = rig_camera(rig.camera, rig.rest_vertices, feature_points=rig.feature_points, up_axis=rig.up_axis,
                            width=params.width, height=params.height)
    except ValueError as exc:
        raise InputError(Path(ctx.inputs["retarget"]), str(exc), take=take) from exc

    material = _material(ctx, len(rig.rest_vertices), take)
    out = Path(ctx.out_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    frames = np.arange(0, len(displacements), params.stride)
    sheets = SheetBuilder(len(frames), contact_tiles=params.contact_tiles, contact_columns=params.contact_columns,
                          contact_tile_width=params.contact_tile_width, preview_columns=params.preview_columns,
                          preview_tile_width=params.preview_tile_width)
    timings: dict[str, float] = {}
    oid = character_id(character)
    exr_io.set_threads(params.exr_threads)
    try:
        stream = render_frames(rig.rest_vertices, rig.faces, rig.weights, displacements, camera,
                               head_pose=head_pose, frames=frames, object_id=oid, timings=timings,
                               antialias=params.antialias, material=material)
        names, size = _write_frames(
            stream, out / "frames", name=lambda f: f"{sentence}.{f:04d}.exr",
            attributes=lambda f: frame_attributes(camera, sentence=sentence, text=text, character=character,
                                                  frame=f, fps=fps, stride=params.stride),
            compression=params.compression, sheets=sheets, timings=timings)
    except ValueError as exc:
        raise InputError(Path(ctx.inputs["rig"]), str(exc), take=take) from exc
    except RuntimeError as exc:      # no EGL display / context, shader or driver failure
        raise StageError("render", ctx.item, f"GL rendering failed: {exc}") from exc
    write_png(out / "contact.png", sheets.contact_sheet())
    write_jpeg(out / "preview.jpg", sheets.preview(), quality=params.preview_quality)
    record = RenderRecord(
        sentence=sentence, character=character, character_id=oid, fps=fps, stride=params.stride,
        width=params.width, height=params.height, compression=params.compression,
        n_frames=len(displacements), frames=tuple(names), contact_every=sheets.every,
        # preview.jpg: rendered frame i (at fps / stride) is the tile in row i // columns,
        # column i % columns
        preview=sheets.preview_geometry(file="preview.jpg", fps=fps / params.stride),
        bytes=size, camera={"view": camera.view.tolist(), "projection": camera.projection.tolist()},
        gl_renderer=gl_render.context_info()["renderer"],
    )
    record.save(out)
    summary = {k: v for k, v in dataclasses.asdict(record).items() if k not in ("frames", "camera")}
    return {**summary, "n_rendered": len(names), "seconds": {k: round(v, 3) for k, v in timings.items()}}
