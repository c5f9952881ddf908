"""Retarget + deform throughput on one core: a 10,000-vertex mesh, 33 feature points.

Beside it, in the same run: a naive per-frame loop (scipy RBFInterpolator called per frame plus a
per-frame weight product) and the machine's rate of merely writing the same (F, V, 3) float32
output (fill and copy into a preallocated array).

    .venv/bin/python benchmarks/bench_retarget.py [--frames 4000] [--naive-frames 200]
"""

from __future__ import annotations

import os

# One core: set before numpy is imported so BLAS starts single-threaded.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.interpolate import RBFInterpolator  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.characters.rbf import apply_rbf, default_epsilon, fit_rbf  # noqa: E402
from pipeline.characters.skinning import deform, skinning_weights  # noqa: E402
from pipeline.mocap.markerset import FACE  # noqa: E402


def grid_mesh(n: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """(n*n, 3) vertices of a bulged unit grid and its (2 (n-1)^2, 3) triangles."""
    g = np.linspace(-1.0, 1.0, n)
    x, y = np.meshgrid(g, g)
    verts = np.c_[x.ravel(), y.ravel(), 0.3 * (1.0 - x.ravel() ** 2)]
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1], ids[:-1, 1:], ids[1:, 1:], ids[1:, :-1]
    faces = np.concatenate([np.c_[a.ravel(), b.ravel(), c.ravel()],
                            np.c_[a.ravel(), c.ravel(), d.ravel()]])
    return verts, faces


def best_of(fn: Callable[[], object], repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=4000)
    parser.add_argument("--naive-frames", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    n_frames, n_naive = args.frames, args.naive_frames

    rng = np.random.default_rng(0)
    verts, faces = grid_mesh(100)
    n_vert, n_feat = len(verts), len(FACE)
    feature_vertex = rng.choice(n_vert, n_feat, replace=False)
    feature_points = verts[feature_vertex]
    weights = skinning_weights(verts, faces, feature_vertex, k=4).astype(np.float32)
    neutral = rng.normal(scale=30.0, size=(n_feat, 3))               # actor mm
    face = neutral[None] + rng.normal(scale=2.0, size=(n_frames, n_feat, 3))

    out = np.empty((n_frames, n_vert, 3), np.float32)
    out.fill(0.0)                                                    # touch the pages once
    src = np.ones_like(out)

    def ours_retarget() -> np.ndarray:
        m = fit_rbf(neutral, feature_points, polynomial=True)
        return apply_rbf(m, face) - feature_points

    disp = ours_retarget()

    def ours_total() -> None:
        deform(verts, weights, ours_retarget(), out=out)

    t_ret = best_of(ours_retarget, args.repeat)
    t_def = best_of(lambda: deform(verts, weights, disp, out=out), args.repeat)
    t_tot = best_of(ours_total, args.repeat)
    t_fill = best_of(lambda: out.fill(1.0), args.repeat)
    t_copy = best_of(lambda: np.copyto(out, src), args.repeat)

    # Naive: scipy's interpolator evaluated frame by frame, then a per-frame weight product.
    eps = default_epsilon(neutral)
    w64 = weights.astype(np.float64)

    def naive() -> None:
        interp = RBFInterpolator(neutral, feature_points, kernel="multiquadric", epsilon=eps,
                                 degree=1)
        for f in range(n_naive):
            d = interp(face[f]) - feature_points
            out[f] = verts + w64 @ d

    t_naive = best_of(naive, 1) * n_frames / n_naive

    # Same answer (float32 output).
    deform(verts, weights, disp, out=out)
    interp = RBFInterpolator(neutral, feature_points, kernel="multiquadric", epsilon=eps, degree=1)
    ref = verts + w64 @ (interp(face[-1]) - feature_points)
    err = float(np.abs(out[-1] - ref).max())

    fps = {name: n_frames / t for name, t in [
        ("retarget (RBF fit + map, all frames)", t_ret),
        ("deform (v0 + W d, blocked BLAS)", t_def),
        ("retarget + deform", t_tot),
        ("naive: RBFInterpolator + W @ d per frame", t_naive),
        ("write only: out.fill", t_fill),
        ("write only: np.copyto", t_copy),
    ]}
    write_rate = max(n_frames / t_fill, n_frames / t_copy)
    lines = [
        f"bench_retarget: V={n_vert} vertices, K={n_feat} feature points, F={n_frames} frames "
        f"(naive timed on {n_naive}), float32 output {out.nbytes / 1e6:.0f} MB, 1 thread",
        f"{'step':44s} {'frames/s':>12s} {'vs naive':>9s} {'of write':>9s}",
    ]
    naive_rate = n_frames / t_naive
    for name, rate in fps.items():
        lines.append(f"{name:44s} {rate:12,.0f} {rate / naive_rate:8.1f}x {rate / write_rate:8.0%}")
    lines.append(f"max |ours - naive| on the last frame: {err:.2e} (float32 output)")
    sys.stdout.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
