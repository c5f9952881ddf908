"""Sentences per second writing USD animation layers (plus each sentence's small stage).

One synthetic character (V = 10000 vertices, K = 33 feature points, lossless weights), sentences
of 3.5 s at 25 fps (88 frames) with synthetic displacements and head motion. Cases: the
10-sentence sample and a 1529-sentence corpus in .usdc; the sample also in .usda and with baked
points. Run: ``.venv/bin/python benchmarks/bench_usd.py``.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.characters.skinning import deform
from pipeline.formats import usd as usd_io

V, K, FPS, SECONDS = 10_000, 33, 25.0, 3.5
N_FRAMES = round(SECONDS * FPS)


def _rig(rng: np.random.Generator) -> usd_io.RigLayer:
    side = int(np.ceil(np.sqrt(V)))
    x, y = np.meshgrid(np.linspace(-8, 8, side), np.linspace(-10, 10, side))
    verts = np.stack([x.ravel(), y.ravel(), 6 - 0.05 * (x.ravel() ** 2)], axis=1)[:V]
    faces = np.array([(j * side + i, j * side + i + 1, (j + 1) * side + i)
                      for j in range(side - 1) for i in range(side - 1)
                      if (j + 1) * side + i < V], dtype=np.int32)
    fp = verts[rng.choice(V, K, replace=False)]
    d2 = ((verts[:, None] - fp[None]) ** 2).sum(-1)
    w = np.exp(-d2 / 8.0)
    w[w < 1e-3] = 0
    w[w.sum(1) == 0, 0] = 1
    w = (w / w.sum(1, keepdims=True)).astype(np.float32)
    return usd_io.rig_layer(verts, faces, fp, w, character="bench",
                            joint_names=[f"fp{i:02d}" for i in range(K)])


def _sentence(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(N_FRAMES)[:, None, None] / FPS
    d = rng.uniform(0.1, 1, (1, K, 3)) * np.sin(2 * np.pi * rng.uniform(1, 5, (1, K, 3)) * t)
    head = np.tile(np.eye(4), (N_FRAMES, 1, 1))
    head[:, :3, 3] = rng.normal(0, 0.1, (N_FRAMES, 3)).cumsum(0)
    return d, head


def _run(rig: usd_io.RigLayer, n: int, folder: Path, *, fmt: str, bake: bool) -> dict:
    rng = np.random.default_rng(1)
    inputs = [_sentence(rng) for _ in range(n)]
    rows = []
    start = time.perf_counter()
    for i, (d, head) in enumerate(inputs):
        sid = f"S{i + 1:04d}"
        baked = deform(rig.points, usd_io.stored_weights(rig), d) if bake else None
        anim = usd_io.anim_layer(rig, d, head, fps=FPS, sentence=sid, text="synthetic",
                                 audio_path=f"./{sid}.wav", audio_duration_s=SECONDS,
                                 baked_points=baked)
        usd_io.write_anim_layer(folder / f"{sid}.anim.{fmt}", anim)
        usd_io.write_sentence_stage(folder / f"{sid}.usda", usd_io.sentence_stage(
            anim, anim_file=f"./{sid}.anim.{fmt}", rig_file="../rig.usdc"))
        rows.append({"sentence": sid, "text": "synthetic", "fps": FPS, "n_frames": N_FRAMES,
                     "stage": f"{sid}.usda"})
    elapsed = time.perf_counter() - start
    t0 = time.perf_counter()
    usd_io.write_index_stage(folder.parent / "index.usda",
                             usd_io.index_stage(rows, character="bench"))
    index_s = time.perf_counter() - t0
    size = sum(p.stat().st_size for p in folder.iterdir())
    return {"elapsed": elapsed, "index": index_s, "bytes": size}


def main() -> None:
    rng = np.random.default_rng(0)
    rig = _rig(rng)
    cases = [("sample, usdc", 10, "usdc", False), ("sample, usda", 10, "usda", False),
             ("sample, usdc + baked points", 10, "usdc", True),
             ("corpus, usdc", 1529, "usdc", False)]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        usd_io.write_rig_layer(Path(tmp) / "rig.usdc", rig)
        rig_s = time.perf_counter() - t0
        print(f"V={V} K={K} E={rig.joint_indices.shape[1]} influences/vertex, "
              f"{N_FRAMES} frames per sentence at {FPS:g} fps; rig layer written in "
              f"{rig_s * 1e3:.0f} ms ({(Path(tmp) / 'rig.usdc').stat().st_size / 1e6:.2f} MB)")
        print(f"{'case':<30} {'sentences':>9} {'total s':>8} {'sent/s':>8} {'ms/sent':>8} "
              f"{'kB/sent':>8} {'index s':>8}")
        for name, n, fmt, bake in cases:
            folder = Path(tmp) / name.replace(" ", "_").replace(",", "") / "sentences"
            folder.mkdir(parents=True)
            r = _run(rig, n, folder, fmt=fmt, bake=bake)
            print(f"{name:<30} {n:>9} {r['elapsed']:>8.2f} {n / r['elapsed']:>8.1f} "
                  f"{r['elapsed'] / n * 1e3:>8.2f} {r['bytes'] / n / 1e3:>8.1f} "
                  f"{r['index']:>8.3f}")


if __name__ == "__main__":
    main()
