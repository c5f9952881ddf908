"""Blend-weight solvers on a real performance: frames/s on one core and marker error in mm.

The framework paper's evaluation (``004_*`` Tables I-IV: error in mm and time per basis size
25/50/75/100 %) on the ARENA facial take: markers head-stabilised with
:func:`pipeline.mocap.face_layout.head_stabilised` on the ``root-*`` markers, face markers
``section*``, displacements from the first complete frame (the paper's neutral is the first
frame captured). Frames with any face marker missing are dropped. Chuang and Bregler's basis
(:func:`pipeline.characters.blendshapes.choose_basis`) is chosen from the first two thirds of the
frames; the error is measured on the last third (never used to build the basis); a smaller basis
is the first ``k`` shapes of the full one (the leading principal components' extremes). The
frames/s column times the same held-out frames repeated to ``--frames`` (continuous within a
repeat); the naive scipy NNLS (``scipy.optimize.nnls`` per frame) and Choe and Ko's iterated
correction (which re-solves every frame each round) are timed on the held-out frames once.

    .venv/bin/python benchmarks/bench_blendshapes.py [--basis 60] [--frames 20000]
"""

from __future__ import annotations

import os

# One core: set before numpy is imported so BLAS starts single-threaded.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import nnls  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.characters.blendshapes import choose_basis, solve_weights  # noqa: E402
from pipeline.formats.c3d import read_c3d_isolated  # noqa: E402
from pipeline.mocap.face_layout import head_stabilised  # noqa: E402

TAKE = Path(__file__).resolve().parents[2] / "shared" / "data" / "c3d" / "arena-facial-sing-first-half.c3d"


def face_displacements(path: Path) -> tuple[np.ndarray, int, int]:
    """``(F, M, 3)`` head-frame face-marker displacements from the first complete frame, the
    complete frames only; also the take's frame count and the number of head markers."""
    take = read_c3d_isolated(path)
    head = [i for i, name in enumerate(take.labels) if name.lower().startswith("root")]
    face = [i for i, name in enumerate(take.labels) if name.lower().startswith("section")]
    x = head_stabilised(take.markers, head)[:, face]
    x = x[np.isfinite(x).all(axis=(1, 2))]
    return x - x[0], take.markers.shape[0], len(head)


def naive_nnls(targets: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """The baseline: :func:`scipy.optimize.nnls` on the full system, frame by frame."""
    b = basis.reshape(basis.shape[0], -1).T
    return np.array([nnls(b, t)[0] for t in targets.reshape(len(targets), -1)])


def error_mm(weights: np.ndarray, basis: np.ndarray, targets: np.ndarray) -> tuple[float, float]:
    """Mean and 95th-percentile per-marker distance between ``W B`` and the targets, mm."""
    d = np.linalg.norm(np.einsum("fk,kmc->fmc", weights, basis) - targets, axis=2)
    return float(d.mean()), float(np.percentile(d, 95))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--take", type=Path, default=TAKE)
    parser.add_argument("--basis", type=int, default=60, help="full basis size (100%%)")
    parser.add_argument("--frames", type=int, default=20000, help="frames timed per fast method")
    parser.add_argument("--smoothness", type=float, default=200.0)
    args = parser.parse_args()

    disp, total, n_head = face_displacements(args.take)
    split = 2 * len(disp) // 3
    choice = choose_basis(disp[:split], args.basis)
    full = disp[:split][choice.frames]
    held = disp[split:]
    repeat = max(1, -(-args.frames // len(held)))
    long = np.tile(held, (repeat, 1, 1))[: args.frames]
    print(f"take {args.take.name}: {total} frames, {len(disp)} complete, {held.shape[1]} face "
          f"markers, {n_head} head markers; basis of {args.basis} from frames 0-{split - 1}, "
          f"error on the {len(held)} frames after; frames/s on {len(long)} frames "
          f"(naive nnls and convex+correction: {len(held)}), one core")
    print(f"{'method':<26} {'K':>3} {'frames/s':>10} {'err mm':>8} {'p95 mm':>8} "
          f"{'w min':>7} {'w max':>7} {'sum max':>7} {'err on given basis':>18}")

    def row(name: str, k: int, fps: float, w: np.ndarray, err: tuple[float, float],
            given: str = "") -> None:
        print(f"{name:<26} {k:>3} {fps:>10.0f} {err[0]:>8.3f} {err[1]:>8.3f} {w.min():>7.2f} "
              f"{w.max():>7.2f} {w.sum(axis=1).max():>7.2f} {given:>18}")

    def fast(basis: np.ndarray, method: str, smoothness: float = 0.0) -> tuple[np.ndarray, float]:
        """Weights of the held-out frames (the first repeat: every fast method is per frame or
        causal, so they equal a solve of the held-out frames alone) and frames/s on all."""
        start = time.perf_counter()
        w = solve_weights(long, basis, method=method, smoothness=smoothness,
                          correction_iterations=0).weights
        return w[: len(held)], len(long) / (time.perf_counter() - start)

    def naive(basis: np.ndarray) -> tuple[np.ndarray, float]:
        start = time.perf_counter()
        w = naive_nnls(held, basis)
        return w, len(held) / (time.perf_counter() - start)

    for share in (0.25, 0.5, 0.75, 1.0):
        k = max(1, round(share * args.basis))
        basis = full[:k]
        for method in ("lstsq", "nnls", "convex", "euclidean", "pca"):
            w, fps = fast(basis, method)
            row(method + (" (QP only)" if method == "convex" else ""), k, fps, w, error_mm(w, basis, held))
        w, fps = naive(basis)
        row("nnls, naive scipy", k, fps, w, error_mm(w, basis, held))
        start = time.perf_counter()
        solved = solve_weights(held, basis, method="convex")
        fps = len(held) / (time.perf_counter() - start)
        given = error_mm(solved.weights, basis, held)
        row(f"convex+correction ({solved.corrections}{'' if solved.converged else '!'})", k, fps,
            solved.weights, error_mm(solved.weights, solved.basis, held), f"{given[0]:.3f}")
        # generalisation: the basis corrected on the frames it was chosen from, then the QP on
        # the held-out frames with it
        trained = solve_weights(disp[:split], basis, method="convex").basis
        w, fps = fast(trained, "convex")
        row("convex, trained correction", k, fps, w, error_mm(w, trained, held))
        w, fps = fast(basis, "nnls", smoothness=args.smoothness)
        row(f"nnls, smoothness {args.smoothness:g}", k, fps, w, error_mm(w, basis, held))
    if args.basis >= 50:   # the speed target: 50 shapes (this take has 31 face markers)
        basis = full[:50]
        w, fps = fast(basis, "nnls")
        row("nnls (speed check)", 50, fps, w, error_mm(w, basis, held))
        w, fps = naive(basis)
        row("nnls, naive scipy", 50, fps, w, error_mm(w, basis, held))
    print("err: mean per-marker distance W B - t on the held-out frames; p95 its 95th percentile;"
          " convex+correction (rounds, ! = not converged) measured on its corrected basis, and"
          " on the given basis (what reaches the target's blendshapes) in the last column; trained"
          " correction: the basis corrected on the basis-building frames, the QP alone on the"
          " held-out frames")


if __name__ == "__main__":
    main()
