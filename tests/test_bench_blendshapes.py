"""The blendshape benchmark's measures on a tiny rig (benchmarks/bench_blendshapes.py; the bench
itself runs on the real ARENA take and the sample corpus and is not a test).

Known answers: held-out frames that are the basis's own source frames are reproduced by the
unconstrained solve with no marker error and no vertex error against RBF + skinning (the
generated targets are those frames through the same RBF fit and skinning); on any frames the
squared marker error grows from lstsq to nnls to convex (nested feasible sets on one basis).
"""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest

from pipeline.artifacts import Rig
from pipeline.characters.blendshape_rig import actor_basis, vertex_error
from pipeline.engine.manifests import PROJECT_ROOT
from tests.test_blendshape_rig import MARKERS, _performance, _rig

BENCH = PROJECT_ROOT / "benchmarks" / "bench_blendshapes.py"
_spec = importlib.util.spec_from_file_location("bench_blendshapes", BENCH)
assert _spec is not None and _spec.loader is not None
bench = importlib.util.module_from_spec(_spec)
sys.modules["bench_blendshapes"] = bench
_spec.loader.exec_module(bench)


def _case(held_frames: np.ndarray | None = None, full: int = 6):
    """A grid rig driven by a 7-factor performance: basis from frames 0-199, held out 200-299
    (or ``held_frames`` of the basis part)."""
    verts, faces, fp, fv, w = _rig()
    rig = Rig(rest_vertices=verts, faces=faces, feature_points=fp, weights=w,
              static_weight=np.zeros(len(verts), np.float32), feature_vertex=fv,
              vertex_region=np.full(len(verts), -1, np.int8), feature_markers=MARKERS)
    neutral, disp = _performance(3)

    def perf(x: np.ndarray):
        return bench.Performance("T", x, neutral, neutral[None] + x, neutral, MARKERS)
    basis = [perf(disp[:200])]
    held = [perf(disp[200:] if held_frames is None else disp[:200][held_frames])]
    skinned, scale = bench.skinning_offsets(rig, held[0])
    return bench.Setup("tiny", rig, basis, held, [skinned], scale)


def test_basis_frames_held_out_are_reproduced_by_lstsq_with_no_vertex_error():
    neutral, disp = _performance(3)
    frames = actor_basis([("T", disp[:200], neutral)], 6).displacements
    chosen = [int(np.flatnonzero((disp[:200] == f).all(axis=(1, 2)))[0]) for f in frames]
    case = _case(np.array(chosen))
    lstsq = next(r for r in bench.evaluate(case, 6, 50, shares=(1.0,)) if r.method == "lstsq")
    np.testing.assert_allclose(lstsq.weights, np.eye(6), atol=1e-8)
    assert lstsq.marker.max() < 1e-9
    moved = np.linalg.norm(case.skinned[0], axis=2).max() / case.scale     # actor mm
    assert moved > 1.0 and lstsq.vertex[1] < 1e-5 * moved


def test_the_rows_cover_every_solver_and_the_constraints_cost_marker_error():
    rows = bench.evaluate(_case(), 6, 50, shares=(0.5, 1.0))
    assert [r.shapes for r in rows] == [3] * 7 + [6] * 7
    assert {r.method.split(" (")[0] for r in rows} == {
        "lstsq", "nnls", "convex", "euclidean", "pca", "nnls, smoothness 200", "convex + Choe-Ko"}
    for k in (3, 6):
        err = {r.method: float(np.mean(r.marker**2)) for r in rows if r.shapes == k}
        assert err["lstsq"] <= err["nnls"] * (1 + 1e-9) <= err["convex (QP only)"] * (1 + 1e-9)
        assert all(r.weights.min() >= 0 for r in rows if r.method != "lstsq")
    assert all(r.us_per_frame > 0 and np.isfinite(r.vertex).all() for r in rows)
    assert len({len(line) for line in bench.table(rows)[:2]}) == 1      # header and rule aligned


def test_vertex_distances_average_to_the_weights_stages_vertex_error():
    rng = np.random.default_rng(0)
    w, offsets, skinned = rng.normal(size=(70, 4)), rng.normal(size=(4, 30, 3)), rng.normal(size=(70, 30, 3))
    d = bench.vertex_distances(w, offsets, skinned)
    np.testing.assert_allclose(d.mean(axis=1), vertex_error(w, offsets, skinned), rtol=1e-12)
    assert bench.vertex_distances(w, offsets, np.einsum("fs,svc->fvc", w, offsets)).max() == pytest.approx(0, abs=1e-12)
