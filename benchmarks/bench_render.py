"""Render throughput per worker process: deform + upload + render/readback + antialias + EXR.

A procedural 20k-triangle character (trimesh icosphere(5): 10242 vertices, 20480 faces) with
30 feature points, top-4 weights, smooth random displacements and a swaying head, rendered at
256x256 and 512x512 with the stage's own code path (``pipeline.rendering.frames.render_frames`` and
``pipeline.formats.exr``), once with the old defaults (no antialiasing, EXR written on the
render's thread without OpenEXR's pool) and once with the render stage's defaults (FXAA, the
pool of ``exr_threads``, the background writer). Wall-clock fps and the process's CPU time per
frame (all threads; steadier than wall time on a shared machine). Then one 512x512 frame
written with every compression, with and without the pool.

    .venv/bin/python benchmarks/bench_render.py [--frames 60]
"""


from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.formats import exr as exr_io
from pipeline.rendering import gl as gl_render
from pipeline.rendering.camera import camera_from_dict, framing_camera
from pipeline.rendering.frames import frame_attributes, render_frames
from stages.render import RenderParams


def character(n_features: int = 30, k: int = 4):
    mesh = trimesh.creation.icosphere(5, radius=10.0)
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.faces, np.int32)
    rng = np.random.default_rng(0)
    feats = v[rng.choice(len(v), n_features, replace=False)]
    dist = np.linalg.norm(v[:, None] - feats[None], axis=2)
    w = np.zeros((len(v), n_features), np.float32)
    nearest = np.argsort(dist, axis=1)[:, :k]
    inv = 1.0 / (np.take_along_axis(dist, nearest, 1) + 1e-3)
    np.put_along_axis(w, nearest, (inv / inv.sum(1, keepdims=True)).astype(np.float32), 1)
    return v, f, w


def motion(n_frames: int, n_features: int):
    t = np.arange(n_frames) / 25.0
    rng = np.random.default_rng(1)
    phase = rng.uniform(0, 2 * np.pi, (1, n_features, 3))
    d = 0.5 * np.sin(2 * np.pi * 3 * t[:, None, None] + phase)
    h = np.tile(np.eye(4), (n_frames, 1, 1))
    a = 0.1 * np.sin(2 * np.pi * 0.5 * t)
    h[:, 0, 0], h[:, 0, 2], h[:, 2, 0], h[:, 2, 2] = np.cos(a), np.sin(a), -np.sin(a), np.cos(a)
    return d, h


OLD: dict[str, Any] = {"antialias": "none", "compression": "ZIP", "exr_threads": 0, "background": False}
_STAGE = RenderParams()
NEW: dict[str, Any] = {"antialias": _STAGE.antialias, "compression": _STAGE.compression,
                       "exr_threads": _STAGE.exr_threads, "background": True}


def run(size: int, n_frames: int, out: Path, config: dict) -> dict[str, float]:
    v, f, w = character()
    d, h = motion(n_frames, w.shape[1])
    cam = camera_from_dict(framing_camera(v), width=size, height=size)
    t: dict[str, float] = {}
    exr_io.set_threads(config["exr_threads"])
    # One warm-up frame (shader compile, first allocation) outside the measurement.
    for _ in render_frames(v, f, w, d[:1], cam, head_pose=h[:1], antialias=config["antialias"]):
        pass
    start, cpu = time.perf_counter(), time.process_time()
    with exr_io.ExrWriter() as writer:
        for frame, ch in render_frames(v, f, w, d, cam, head_pose=h, timings=t, antialias=config["antialias"]):
            t0 = time.perf_counter()
            attrs = frame_attributes(cam, sentence="S0001", text="", character="bench",
                                     frame=frame, fps=25.0, stride=1)
            path = out / f"S0001.{frame:04d}.exr"
            if config["background"]:
                writer.write(path, ch, attributes=attrs, compression=config["compression"])
            else:
                exr_io.write_exr(path, ch, attributes=attrs, compression=config["compression"])
            t["exr"] = t.get("exr", 0.0) + time.perf_counter() - t0
    t["total"] = time.perf_counter() - start
    t["cpu"] = time.process_time() - cpu
    t["bytes"] = float(np.mean([p.stat().st_size for p in out.glob("S0001.*.exr")]))
    exr_io.set_threads(0)
    return t


def compressions(size: int, out: Path) -> list[tuple[str, int, float, float, float, float]]:
    v, f, w = character()
    d, h = motion(2, w.shape[1])
    cam = camera_from_dict(framing_camera(v), width=size, height=size)
    frames = list(render_frames(v, f, w, d, cam, head_pose=h))
    ch = frames[1][1]
    rows = []
    for comp in ["NONE", "RLE", "ZIP", "PIZ", "PXR24", "DWAA", "DWAB"]:
        for threads in (0, NEW["exr_threads"]):
            exr_io.set_threads(threads)
            path = out / f"c_{comp}.exr"
            reps = 5
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(reps):
                exr_io.write_exr(path, ch, compression=comp)
            t_write, c_write = (time.perf_counter() - t0) / reps, (time.process_time() - c0) / reps
            t0 = time.perf_counter()
            for _ in range(reps):
                exr_io.read_exr(path)
            t_read = (time.perf_counter() - t0) / reps
            rows.append((comp, threads, path.stat().st_size / 1024, 1000 * t_write, 1000 * c_write, 1000 * t_read))
    exr_io.set_threads(0)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args()
    info = gl_render.context_info()
    print(f"GL: {info['renderer']} | {info['version']} | {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}")
    print(f"mesh: icosphere(5), 10242 vertices, 20480 triangles; {args.frames} frames")
    print("old:", OLD)
    print("new:", NEW)
    print()
    cols = ["deform", "normals", "upload", "draw_readback", "antialias", "convert", "exr"]
    print(f"{'defaults':>8} {'size':>9} {'fps':>6} {'cpu ms':>7} " + " ".join(f"{c + ' ms':>9}" for c in cols)
          + f" {'KiB/frame':>10}")
    for size in (256, 512):
        for label, config in (("old", OLD), ("new", NEW)):
            with tempfile.TemporaryDirectory() as tmp:
                t = run(size, args.frames, Path(tmp), config)
            per = {c: 1000 * t.get(c, 0.0) / args.frames for c in cols}
            fps, cpu = args.frames / t["total"], 1000 * t["cpu"] / args.frames
            print(f"{label:>8} {size:>4}x{size:<4} {fps:6.1f} {cpu:7.1f} "
                  + " ".join(f"{per[c]:9.2f}" for c in cols) + f" {t['bytes'] / 1024:10.1f}")
    print("(exr ms: the time the render's thread spent on the EXR, writing it or, new, waiting for the writer)")
    print()
    print("one 512x512 frame, all 11 channels, by compression and OpenEXR thread pool")
    print(f"{'compression':>11} {'threads':>7} {'KiB':>8} {'write ms':>9} {'cpu ms':>7} {'read ms':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for comp, threads, kib, tw, cw, tr in compressions(512, Path(tmp)):
            print(f"{comp:>11} {threads:>7} {kib:8.1f} {tw:9.2f} {cw:7.2f} {tr:8.2f}")


if __name__ == "__main__":
    main()
