"""Render throughput per worker process: deform + upload + render/readback + EXR write.

A procedural 20k-triangle character (trimesh icosphere(5): 10242 vertices, 20480 faces) with
30 feature points, top-4 weights, smooth random displacements and a swaying head, rendered at
256x256 and 512x512 with the stage's own code path (``pipeline.rendering.frames.render_frames`` and
``pipeline.formats.exr.write_exr``). Then one 512x512 frame written with every compression.

    .venv/bin/python benchmarks/bench_render.py [--frames 60]
"""


from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.formats import exr as exr_io
from pipeline.rendering import gl as gl_render
from pipeline.rendering.camera import camera_from_dict, framing_camera
from pipeline.rendering.frames import frame_attributes, render_frames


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


def run(size: int, n_frames: int, out: Path, compression: str = "ZIP") -> dict[str, float]:
    v, f, w = character()
    d, h = motion(n_frames, w.shape[1])
    cam = camera_from_dict(framing_camera(v), width=size, height=size)
    t: dict[str, float] = {}
    # One warm-up frame (shader compile, first allocation) outside the measurement.
    for _ in render_frames(v, f, w, d[:1], cam, head_pose=h[:1]):
        pass
    start = time.perf_counter()
    for frame, ch in render_frames(v, f, w, d, cam, head_pose=h, timings=t):
        t0 = time.perf_counter()
        attrs = frame_attributes(cam, sentence="S0001", text="", character="bench",
                                 frame=frame, fps=25.0, stride=1)
        exr_io.write_exr(out / f"S0001.{frame:04d}.exr", ch, attributes=attrs,
                         compression=compression)
        t["exr"] = t.get("exr", 0.0) + time.perf_counter() - t0
    t["total"] = time.perf_counter() - start
    t["bytes"] = float(np.mean([p.stat().st_size for p in out.glob("S0001.*.exr")]))
    return t


def compressions(size: int, out: Path) -> list[tuple[str, float, float, float]]:
    v, f, w = character()
    d, h = motion(2, w.shape[1])
    cam = camera_from_dict(framing_camera(v), width=size, height=size)
    frames = list(render_frames(v, f, w, d, cam, head_pose=h))
    ch = frames[1][1]
    rows = []
    for comp in ["NONE", "RLE", "ZIP", "PIZ", "PXR24", "DWAA", "DWAB"]:
        path = out / f"c_{comp}.exr"
        reps = 5
        t0 = time.perf_counter()
        for _ in range(reps):
            exr_io.write_exr(path, ch, compression=comp)
        t_write = (time.perf_counter() - t0) / reps
        t0 = time.perf_counter()
        for _ in range(reps):
            exr_io.read_exr(path)
        t_read = (time.perf_counter() - t0) / reps
        rows.append((comp, path.stat().st_size / 1024, 1000 * t_write, 1000 * t_read))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    args = ap.parse_args()
    info = gl_render.context_info()
    print(f"GL: {info['renderer']} | {info['version']}")
    print(f"mesh: icosphere(5), 10242 vertices, 20480 triangles; {args.frames} frames, ZIP")
    print()
    cols = ["deform", "normals", "upload", "draw_readback", "convert", "exr"]
    print(f"{'size':>9} {'fps':>7} " + " ".join(f"{c + ' ms':>17}" for c in cols) + f" {'KiB/frame':>10}")
    for size in (256, 512):
        with tempfile.TemporaryDirectory() as tmp:
            t = run(size, args.frames, Path(tmp))
        per = {c: 1000 * t.get(c, 0.0) / args.frames for c in cols}
        print(f"{size:>4}x{size:<4} {args.frames / t['total']:7.1f} "
              + " ".join(f"{per[c]:17.2f}" for c in cols) + f" {t['bytes'] / 1024:10.1f}")
    print()
    print("one 512x512 frame, all 11 channels, by compression")
    print(f"{'compression':>11} {'KiB':>8} {'write ms':>9} {'read ms':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        for comp, kib, tw, tr in compressions(512, Path(tmp)):
            print(f"{comp:>11} {kib:8.1f} {tw:9.2f} {tr:8.2f}")


if __name__ == "__main__":
    main()
