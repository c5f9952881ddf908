"""Render throughput per worker process: deform + upload + render/readback + antialias + EXR.

A procedural 20k-triangle character (trimesh icosphere(5): 10242 vertices, 20480 faces) with
30 feature points, top-4 weights, smooth random displacements and a swaying head, rendered at
256x256 and 512x512 with the stage's own code path (``pipeline.rendering.frames.render_frames`` and
``pipeline.formats.exr``), once with the old defaults (no antialiasing, EXR written on the
render's thread without OpenEXR's pool) and once with the render stage's defaults (FXAA, the
pool of ``exr_threads``, the background writer), then the new defaults with one thing changed
at 512x512. Wall-clock fps (one process, which may use every core: llvmpipe's threads, the
background writer, OpenEXR's pool) and the process's CPU time per frame (all threads; steadier
than wall time on a shared machine), each the median of ``--repeat`` runs. Then one 512x512
frame written with every compression and as two-part files, with and without the pool.

    .venv/bin/python benchmarks/bench_render.py [--frames 60] [--repeat 3] [--no-variants]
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
# the new defaults with one thing changed, at 512x512
_DATA = ["Z", "N.X", "N.Y", "N.Z", "motion.X", "motion.Y", "id"]
VARIANTS: list[tuple[str, dict[str, Any]]] = [
    ("pool 0", {"exr_threads": 0}),
    ("pool 1", {"exr_threads": 1}),
    ("NONE", {"compression": "NONE"}),
    ("ZIP", {"compression": "ZIP"}),
    ("ZSTD", {"compression": "ZSTD"}),
    ("2 parts ZIP+RLE", {"parts": {"beauty": ("ZIP", ["R", "G", "B", "A"]), "data": ("RLE", _DATA)}}),
    ("no antialiasing", {"antialias": "none"}),
]
COLUMNS = ["deform", "normals", "upload", "draw", "readback", "antialias", "convert", "exr"]


def run(size: int, n_frames: int, out: Path, config: dict) -> dict[str, float]:
    v, f, w = character()
    d, h = motion(n_frames, w.shape[1])
    cam = camera_from_dict(framing_camera(v), width=size, height=size)
    t: dict[str, float] = {}
    exr_io.set_threads(config["exr_threads"])
    options = {"compression": config["compression"], "parts": config.get("parts")}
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
                writer.write(path, ch, attributes=attrs, **options)
            else:
                exr_io.write_exr(path, ch, attributes=attrs, **options)
            t["exr"] = t.get("exr", 0.0) + time.perf_counter() - t0
    t["total"] = time.perf_counter() - start
    t["cpu"] = time.process_time() - cpu
    t["bytes"] = float(np.mean([p.stat().st_size for p in out.glob("S0001.*.exr")]))
    exr_io.set_threads(0)
    return t


def measured(size: int, n_frames: int, config: dict, repeat: int) -> dict[str, float]:
    """Per frame, the median over ``repeat`` runs: fps, CPU ms (all threads), each part's ms."""
    runs = []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            t = run(size, n_frames, Path(tmp), config)
        runs.append({"fps": n_frames / t["total"], "cpu": 1000 * t["cpu"] / n_frames,
                     "kib": t["bytes"] / 1024, **{c: 1000 * t.get(c, 0.0) / n_frames for c in COLUMNS}})
    return {k: float(np.median([r[k] for r in runs])) for k in runs[0]}


def _row(label: str, size: int, m: dict[str, float]) -> str:
    return (f"{label:>20} {size:>4}x{size:<4} {m['fps']:6.1f} {m['cpu']:7.1f} "
            + " ".join(f"{m[c]:9.2f}" for c in COLUMNS) + f" {m['kib']:10.1f}")


def compressions(size: int, out: Path, reps: int = 7) -> list[tuple[str, int, float, float, float, float]]:
    """One rendered frame (all 11 channels) written ``reps`` times with each compression, with
    and without the pool, and as two-part files: medians of write wall ms, write CPU ms, read ms."""
    v, f, w = character()
    d, h = motion(2, w.shape[1])
    cam = camera_from_dict(framing_camera(v), width=size, height=size)
    frames = list(render_frames(v, f, w, d, cam, head_pose=h))
    ch = frames[1][1]
    layouts: list[tuple[str, str, dict | None]] = [
        (c, c, None) for c in ["NONE", "RLE", "ZIPS", "ZIP", "PIZ", "ZSTD", "HTJ2K32", "PXR24", "DWAA", "DWAB"]]
    layouts += [(f"{b}+{dc}", "ZIP", {"beauty": (b, ["R", "G", "B", "A"]), "data": (dc, _DATA)})
                for b, dc in [("RLE", "RLE"), ("ZIP", "RLE"), ("DWAA", "RLE"), ("RLE", "NONE"), ("DWAA", "ZIP")]]
    rows = []
    for label, comp, parts in layouts:
        for threads in (0, NEW["exr_threads"]):
            exr_io.set_threads(threads)
            path = out / "c.exr"
            walls, cpus, reads = [], [], []
            for _ in range(reps):
                t0, c0 = time.perf_counter(), time.process_time()
                exr_io.write_exr(path, ch, compression=comp, parts=parts)
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
                t0 = time.perf_counter()
                exr_io.read_exr(path)
                reads.append(time.perf_counter() - t0)
            rows.append((label, threads, path.stat().st_size / 1024, 1000 * float(np.median(walls)),
                         1000 * float(np.median(cpus)), 1000 * float(np.median(reads))))
    exr_io.set_threads(0)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeat", type=int, default=3, help="runs per row; the table gives their median")
    ap.add_argument("--no-variants", action="store_true", help="old and new defaults only")
    args = ap.parse_args()
    info = gl_render.context_info()
    print(f"GL: {info['renderer']} | {info['version']} | {os.cpu_count()} CPUs, "
          f"LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', '(default)')}")
    print(f"mesh: icosphere(5), 10242 vertices, 20480 triangles; {args.frames} frames; median of {args.repeat} runs")
    print("old:", OLD)
    print("new:", NEW)
    print(f"load average at the start: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print()
    print(f"{'defaults':>20} {'size':>9} {'fps':>6} {'cpu ms':>7} " + " ".join(f"{c + ' ms':>9}" for c in COLUMNS)
          + f" {'KiB/frame':>10}")
    for size in (256, 512):
        for label, config in (("old", OLD), ("new", NEW)):
            print(_row(label, size, measured(size, args.frames, config, args.repeat)), flush=True)
    if not args.no_variants:
        for label, change in VARIANTS:
            print(_row(f"new, {label}", 512, measured(512, args.frames, {**NEW, **change}, args.repeat)), flush=True)
    print("(cpu ms: the process's CPU time per frame, every thread; exr ms: the time the render's thread spent on "
          "the EXR, writing it or, new, waiting for the writer; draw: llvmpipe's rasterisation)")
    print(f"load average: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print()
    print("one 512x512 frame, all 11 channels, by compression and OpenEXR thread pool (A+B: two parts, "
          "beauty R,G,B,A in A, data in B)")
    print(f"{'compression':>11} {'threads':>7} {'KiB':>8} {'write ms':>9} {'cpu ms':>7} {'read ms':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for comp, threads, kib, tw, cw, tr in compressions(512, Path(tmp)):
            print(f"{comp:>11} {threads:>7} {kib:8.1f} {tw:9.2f} {cw:7.2f} {tr:8.2f}")
    print(f"load average at the end: {' '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
