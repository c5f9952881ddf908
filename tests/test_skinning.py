"""Skinning weights, deformation and the one mesh graph: a face-like grid with a mouth slit; UsdSkel
as the oracle."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from pipeline.characters.meshgraph import edge_graph, edges, surface_distances
from pipeline.characters.model import Character
from pipeline.characters.regions import build_regions
from pipeline.characters.skinning import (
    RigParams,
    build_rig,
    deform,
    feature_sides,
    prune_weights,
    skinning_weights,
)
from pipeline.errors import ManifestError


@dataclass(frozen=True)
class SlitFace:
    vertices: np.ndarray
    faces: np.ndarray
    feature_vertex: np.ndarray
    feature_markers: tuple[str, ...]
    regions: dict[str, np.ndarray]


def slit_face(nx: int = 25, ny: int = 25) -> SlitFace:
    """A unit grid in the x-y plane (z bulged) with a horizontal mouth slit in the middle row.

    Slit vertices are duplicated: the originals belong to the upper lip, the copies to the lower
    lip; the slit's two end vertices (mouth corners) are shared. The top three rows are the
    rigid skull.
    """
    xs, ys = np.linspace(-1, 1, nx), np.linspace(-1, 1, ny)
    gx, gy = np.meshgrid(xs, ys)  # gy rows
    verts = np.c_[gx.ravel(), gy.ravel(), 0.3 * (1 - gx.ravel() ** 2)]
    vid = np.arange(nx * ny).reshape(ny, nx)  # vid[row, col]
    j0 = ny // 2
    i0, i1 = nx // 4, nx - 1 - nx // 4           # corners at columns i0 and i1
    slit_cols = np.arange(i0 + 1, i1)
    lower_copy = np.arange(len(verts), len(verts) + len(slit_cols))
    verts = np.vstack([verts, verts[vid[j0, slit_cols]]])
    lower_vid = vid.copy()
    lower_vid[j0, slit_cols] = lower_copy          # row j0 as seen from the cells below
    tris = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            ids = lower_vid if j == j0 - 1 else vid     # cells between rows j0-1 and j0 use copies
            a, b, c, d = ids[j, i], ids[j, i + 1], ids[j + 1, i + 1], ids[j + 1, i]
            tris += [(a, b, c), (a, c, d)]
    faces = np.array(tris, dtype=np.int64)
    mid = nx // 2
    fv = {
        "MOUTH_CORNER_L": vid[j0, i0], "MOUTH_CORNER_R": vid[j0, i1],
        "LIP_UP_MID": vid[j0, mid], "LIP_LO_MID": lower_vid[j0, mid],
        "LIP_UP_L": vid[j0, (i0 + mid) // 2], "LIP_LO_L": lower_vid[j0, (i0 + mid) // 2],
        "LIP_UP_R": vid[j0, (mid + i1) // 2], "LIP_LO_R": lower_vid[j0, (mid + i1) // 2],
        "NOSE_TIP": vid[j0 + 4, mid], "CHIN": vid[j0 - 5, mid],
        "JAW_L": vid[2, 2], "JAW_R": vid[2, nx - 3],
        "PUFF_L": vid[j0 + 1, 2], "PUFF_R": vid[j0 + 1, nx - 3],
    }
    upper = np.unique(np.r_[vid[j0, slit_cols], vid[j0 + 1, i0:i1 + 1]])
    lower = np.unique(np.r_[lower_copy, vid[j0 - 1, i0:i1 + 1]])
    jaw = vid[: j0 - 1].ravel()
    regions = {
        "upper_lip": upper,
        "lower_lip": lower,
        "jaw": jaw,
        "rigid_skull": vid[ny - 3:].ravel(),
    }
    return SlitFace(verts, faces, np.array(list(fv.values())), tuple(fv), regions)


def _assert_still(v: np.ndarray, rest: np.ndarray, ids: np.ndarray) -> None:
    """Every frame of ``v (F, V, 3)`` has vertices ``ids`` exactly at rest."""
    np.testing.assert_array_equal(v[:, ids], np.broadcast_to(rest[ids].astype(np.float32),
                                                             v[:, ids].shape))


@pytest.fixture(scope="module")
def face() -> SlitFace:
    return slit_face()


@pytest.fixture(scope="module")
def weights(face: SlitFace) -> np.ndarray:
    return skinning_weights(
        face.vertices, face.faces, face.feature_vertex,
        feature_side=feature_sides(face.feature_markers), regions=face.regions, k=4,
    )


def test_slit_separates_the_surface(face: SlitFace) -> None:
    up = face.feature_markers.index("LIP_UP_MID")
    lo = face.feature_markers.index("LIP_LO_MID")
    d = surface_distances(face.vertices, face.faces, face.feature_vertex[[up]])[0]
    p = face.vertices[face.feature_vertex]
    straight = np.linalg.norm(p[lo] - p[up])
    assert straight == 0.0                      # the two lips touch in space ...
    assert d[face.feature_vertex[lo]] > 0.5     # ... but are far apart over the surface


def test_weights_in_unit_interval_and_sum_to_one(face: SlitFace, weights: np.ndarray) -> None:
    assert weights.shape == (len(face.vertices), len(face.feature_vertex))
    assert weights.min() >= 0.0 and weights.max() <= 1.0 + 1e-12
    total = weights.sum(axis=1)
    assert total.max() <= 1.0 + 1e-12
    rigid = face.regions["rigid_skull"]
    np.testing.assert_allclose(total[rigid], 0.0)   # all weight on the static skull joint
    # Far from the skull (lower half of the face) every row sums to 1 exactly.
    lower_half = face.vertices[:, 1] < 0.0
    np.testing.assert_allclose(total[lower_half], 1.0, atol=1e-12)
    assert ((weights > 0).sum(axis=1) <= 4).all()


def test_feature_vertex_follows_its_feature_point(face: SlitFace, weights: np.ndarray) -> None:
    for i, v in enumerate(face.feature_vertex):
        assert weights[v, i] == pytest.approx(1.0)


def test_rigid_region_does_not_move(face: SlitFace, weights: np.ndarray) -> None:
    rng = np.random.default_rng(0)
    disp = rng.normal(size=(5, len(face.feature_vertex), 3))
    v = deform(face.vertices, weights, disp)
    rigid = face.regions["rigid_skull"]
    _assert_still(v, face.vertices, rigid)


def test_lower_lip_moves_no_upper_lip_vertex(face: SlitFace, weights: np.ndarray) -> None:
    sides = feature_sides(face.feature_markers)
    disp = np.zeros((3, len(face.feature_vertex), 3))
    disp[:, sides < 0, 1] = -0.2 * np.arange(1, 4)[:, None]   # open the jaw
    v = deform(face.vertices, weights, disp)
    upper = face.regions["upper_lip"]
    lower = face.regions["lower_lip"]
    _assert_still(v, face.vertices, upper)
    drop = face.vertices[lower, 1] - v[-1, lower, 1]
    assert (drop > 0.0).all()                  # every lower-lip vertex follows the jaw ...
    assert np.median(drop) > 0.5 * 0.6         # ... most of the way (corners are shared)
    # and the other way round
    disp = np.zeros_like(disp)
    disp[:, sides > 0, 1] = 0.2
    v = deform(face.vertices, weights, disp)
    _assert_still(v, face.vertices, lower)


def test_weights_are_smooth_across_clusters(face: SlitFace, weights: np.ndarray) -> None:
    # Neighbouring vertices (one grid step) never jump from one cluster to another: the largest
    # change of any weight across an edge stays well below the hard clusters' jump of 1.
    e = np.concatenate([face.faces[:, [0, 1]], face.faces[:, [1, 2]]])
    jump = np.abs(weights[e[:, 0]] - weights[e[:, 1]]).max()
    hard = skinning_weights(face.vertices, face.faces, face.feature_vertex, falloff="nearest")
    assert np.abs(hard[e[:, 0]] - hard[e[:, 1]]).max() == 1.0
    assert jump < 0.75


def test_nearest_is_the_clustering_papers_partition(face: SlitFace) -> None:
    hard = skinning_weights(face.vertices, face.faces, face.feature_vertex, falloff="nearest")
    d = surface_distances(face.vertices, face.faces, face.feature_vertex)  # (K, V)
    ok = (hard.sum(axis=1) == 1.0) & (hard.max(axis=1) == 1.0)             # no ties
    np.testing.assert_array_equal(hard[ok].argmax(axis=1), d[:, ok].argmin(axis=0))


def test_deform_is_eq4(face: SlitFace, weights: np.ndarray) -> None:
    rng = np.random.default_rng(1)
    disp = rng.normal(size=(7, len(face.feature_vertex), 3))
    got = deform(face.vertices, weights, disp)
    want = face.vertices[None] + np.einsum("vk,fkc->fvc", weights, disp)
    assert got.dtype == np.float32 and got.shape == want.shape
    np.testing.assert_allclose(got, want, atol=1e-5)
    out = np.empty_like(got)
    assert deform(face.vertices, weights, disp, out=out) is out
    np.testing.assert_array_equal(out, got)


def test_deform_bad_shapes(face: SlitFace, weights: np.ndarray) -> None:
    with pytest.raises(ValueError, match="displacements"):
        deform(face.vertices, weights, np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="weights"):
        deform(face.vertices, weights[:5], np.zeros((2, weights.shape[1], 3)))
    with pytest.raises(ValueError, match="falloff"):
        skinning_weights(face.vertices, face.faces, face.feature_vertex, falloff="cubic")


def _character(face: SlitFace) -> Character:
    return Character(name="slit", vertices=face.vertices, faces=face.faces,
                     feature_names=tuple(m.lower() for m in face.feature_markers),
                     feature_points=face.vertices[face.feature_vertex], feature_vertex=face.feature_vertex,
                     feature_markers=face.feature_markers, regions=face.regions)


def test_build_rig_regions_and_static_weight(face: SlitFace) -> None:
    rig = build_rig(_character(face))
    assert rig.weights.dtype == np.float32 and rig.faces.dtype == np.int32
    np.testing.assert_allclose(rig.weights.sum(axis=1) + rig.static_weight, 1.0, atol=1e-6)
    assert rig.regions == tuple(face.regions)
    skull = rig.regions.index("rigid_skull")
    np.testing.assert_array_equal(np.flatnonzero(rig.vertex_region == skull),
                                  np.sort(face.regions["rigid_skull"]))
    assert rig.character == "slit" and rig.feature_markers == face.feature_markers
    assert rig.skinning["k"] == 4 and rig.skinning["falloff"] == "shepard"


def test_build_rig_follows_its_parameters(face: SlitFace) -> None:
    hard = build_rig(_character(face), RigParams(falloff="nearest", k=2))
    want = skinning_weights(face.vertices, face.faces, face.feature_vertex,
                            feature_side=feature_sides(face.feature_markers), regions=face.regions, falloff="nearest")
    np.testing.assert_array_equal(hard.weights, want.astype(np.float32))
    assert hard.skinning["falloff"] == "nearest" and hard.skinning["k"] == 2
    no_seam = build_rig(_character(face), RigParams(lip_seam=False))
    seam = build_rig(_character(face))
    assert not np.array_equal(no_seam.weights, seam.weights)


def _usd_skinned(rest: np.ndarray, faces: np.ndarray, joints_rest: np.ndarray,
                 w_full: np.ndarray, disp_full: np.ndarray) -> np.ndarray:
    """UsdSkel LBS: a translating joint per column of ``w_full (V, J)``; ``disp_full (F, J, 3)``."""
    from pxr import Gf, Usd, UsdGeom, UsdSkel, Vt

    n_joints = w_full.shape[1]
    stage = Usd.Stage.CreateInMemory()
    root = UsdSkel.Root.Define(stage, "/Root")
    skel = UsdSkel.Skeleton.Define(stage, "/Root/Skel")
    names = [f"j{i}" for i in range(n_joints)]
    skel.CreateJointsAttr(names)
    rest_x = [Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(*map(float, p))) for p in joints_rest]
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray(rest_x))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray(rest_x))
    anim = UsdSkel.Animation.Define(stage, "/Root/Skel/Anim")
    anim.CreateJointsAttr(names)
    t_attr = anim.CreateTranslationsAttr()
    anim.CreateRotationsAttr().Set(Vt.QuatfArray([Gf.Quatf(1.0)] * n_joints))
    anim.CreateScalesAttr().Set(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * n_joints))
    for f in range(disp_full.shape[0]):
        moved = (joints_rest + disp_full[f]).astype(np.float32)
        t_attr.Set(Vt.Vec3fArray.FromNumpy(moved), float(f))
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])

    mesh = UsdGeom.Mesh.Define(stage, "/Root/Mesh")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(rest.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(faces)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(faces.ravel().tolist()))
    n_inf = int((w_full > 0).sum(axis=1).max())
    order = np.argsort(-w_full, axis=1, kind="stable")[:, :n_inf]
    vals = np.take_along_axis(w_full, order, axis=1)
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    binding.CreateJointIndicesPrimvar(False, n_inf).Set(Vt.IntArray(order.ravel().tolist()))
    flat = vals.astype(np.float32).ravel().tolist()
    binding.CreateJointWeightsPrimvar(False, n_inf).Set(Vt.FloatArray(flat))
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))

    cache = UsdSkel.Cache()
    skel_root = UsdSkel.Root(root.GetPrim())
    cache.Populate(skel_root, Usd.TraverseInstanceProxies())
    skel_query = cache.GetSkelQuery(skel)
    skinning = cache.GetSkinningQuery(mesh.GetPrim())
    out = []
    for f in range(disp_full.shape[0]):
        xforms = skel_query.ComputeSkinningTransforms(float(f))
        pts = Vt.Vec3fArray.FromNumpy(rest.astype(np.float32))
        assert skinning.ComputeSkinnedPoints(xforms, pts, float(f))
        out.append(np.array(pts))
    return np.stack(out)


def test_deform_equals_usdskel_lbs(face: SlitFace, weights: np.ndarray) -> None:
    pytest.importorskip("pxr")
    rng = np.random.default_rng(2)
    n_feat = len(face.feature_vertex)
    disp = rng.normal(scale=0.1, size=(4, n_feat, 3))
    ours = deform(face.vertices, weights, disp)
    # The static skull joint made explicit: its weight 1 - sum(W), its displacement 0.
    static = np.clip(1.0 - weights.sum(axis=1), 0.0, 1.0)
    w_full = np.hstack([weights, static[:, None]])
    joints_rest = np.vstack([face.vertices[face.feature_vertex], [[0.0, 1.0, 0.0]]])
    disp_full = np.concatenate([disp, np.zeros((len(disp), 1, 3))], axis=1)
    usd = _usd_skinned(face.vertices, face.faces, joints_rest, w_full, disp_full)
    np.testing.assert_allclose(ours, usd, atol=1e-5)


# ---- one mesh graph: regions and skinning measure the same surface distances ----------------


def welded_strip(n: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A flat n x n grid cut along its middle column, the two copies of that column stitched back
    by zero-area triangles: every stitch edge has length zero (a welded seam, as exporters leave
    it). Returns vertices, faces, and the (n,) ids of the right-hand copies."""
    xs = np.arange(n, dtype=float) * 0.1
    gx, gy = np.meshgrid(xs, xs)
    verts = np.c_[gx.ravel(), gy.ravel(), np.zeros(n * n)]
    vid = np.arange(n * n).reshape(n, n)
    mid = n // 2
    copies = np.arange(n * n, n * n + n)
    verts = np.vstack([verts, verts[vid[:, mid]]])
    right = vid.copy()
    right[:, mid] = copies                       # cells right of the cut use the copies
    tris = []
    for j in range(n - 1):
        for i in range(n - 1):
            ids = right if i >= mid else vid
            a, b, c, d = ids[j, i], ids[j, i + 1], ids[j + 1, i + 1], ids[j + 1, i]
            tris += [(a, b, c), (a, c, d)]
        a, b, a2, b2 = vid[j, mid], vid[j + 1, mid], copies[j], copies[j + 1]
        tris += [(a, a2, b2), (a, b2, b)]        # zero-area stitch: a-a2 and b-b2 have length 0
    return verts, np.array(tris, dtype=np.int64), copies


def test_zero_length_edges_keep_the_surface_connected() -> None:
    verts, faces, copies = welded_strip()
    e = edges(faces)
    length = np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1)
    assert (length == 0.0).sum() == len(copies)           # the stitches are there ...
    graph = edge_graph(verts, faces)
    assert graph.nnz == len(e) and graph.data.min() > 0.0  # ... and are edges of the graph
    d = surface_distances(verts, faces, np.array([0]))[0]
    assert np.isfinite(d).all()
    # distances as on the uncut grid: a copy is as far as the vertex it coincides with
    n = len(copies)
    originals = np.arange(n) * n + n // 2
    welded = np.where(faces >= n * n, originals[np.clip(faces - n * n, 0, n - 1)], faces)
    uncut = surface_distances(verts[:n * n], welded[(welded[:, 0] != welded[:, 1]) & (welded[:, 1] != welded[:, 2])
                                                    & (welded[:, 0] != welded[:, 2])], np.array([0]))[0]
    np.testing.assert_allclose(d[:n * n], uncut, rtol=0, atol=1e-9)
    np.testing.assert_allclose(d[copies], uncut[originals], rtol=0, atol=1e-9)
    assert d[n * n - 1] == pytest.approx(0.1 * np.sqrt(2) * (n - 1))


def test_regions_and_skinning_measure_on_one_graph() -> None:
    verts, faces, copies = welded_strip()
    n = len(copies)
    seeds = {"a": 0, "b": n * n - 1, "c": n - 1}
    d = surface_distances(verts, faces, np.array(list(seeds.values())))          # (3, V)
    # a region "within r of a" with r exactly the surface distance of a vertex across the seam
    # holds exactly the vertices the skinning's distances put within r: no per-edge bias
    r = float(d[0, copies[-1]])
    rules: dict[str, Any] = {name: [] for name in ("upper_lip", "lower_lip", "jaw", "brows", "eyelids", "rigid_skull")}
    rules["probe"] = {"within": r, "of": ["a"]}
    regions = build_regions(verts, faces, seeds, rules=rules)
    np.testing.assert_array_equal(regions["probe"], np.flatnonzero(d[0] <= r))
    assert copies[-1] in regions["probe"]
    # and the skinning's hard clusters are the argmin of the same distances
    hard = skinning_weights(verts, faces, np.array(list(seeds.values())), falloff="nearest")
    ok = hard.max(axis=1) == 1.0
    np.testing.assert_array_equal(hard[ok].argmax(axis=1), d[:, ok].argmin(axis=0))


# ---- pruning negligible weights, capping influences ------------------------------------------


def test_prune_weights_known_answer() -> None:
    w = np.array([[0.5, 0.3, 0.19995, 0.00005],       # one weight under 1e-4 of the total
                  [0.25, 0.25, 0.25, 0.0],            # total 0.75, the skull the rest
                  [1.0, 0.0, 0.0, 0.0],
                  [0.4, 0.3, 0.2, 0.1]])
    static = np.array([0.0, 0.25, 1e-16, 0.0])        # 1e-16: the rounding residue of 1 - sum
    pw, ps = prune_weights(w, static, threshold=1e-4)
    np.testing.assert_allclose(pw[0], np.array([0.5, 0.3, 0.19995, 0.0]) / 0.99995)
    np.testing.assert_array_equal(pw[1:], w[1:])      # nothing negligible: unchanged
    np.testing.assert_array_equal(ps, [0.0, 0.25, 0.0, 0.0])
    # the cap: the 2 largest influences, the skull counting as one, ties in joint order
    cw, cs = prune_weights(w, static, threshold=1e-4, max_influences=2)
    want = np.array([[0.625, 0.375, 0, 0], [0.5, 0.5, 0, 0], [1, 0, 0, 0], [4 / 7, 3 / 7, 0, 0]])
    np.testing.assert_allclose(cw, want)
    np.testing.assert_array_equal(cs, 0.0)           # row 1: four ties, the first two joints win


@pytest.mark.parametrize(("threshold", "cap"), [(1e-4, None), (1e-3, None), (1e-4, 2), (0.0, 1), (0.01, 3)])
def test_prune_weights_properties(face: SlitFace, weights: np.ndarray, threshold: float, cap: int | None) -> None:
    static = np.clip(1.0 - weights.sum(axis=1), 0.0, 1.0)
    full = np.hstack([weights, static[:, None]])
    pw, ps = prune_weights(weights, static, threshold=threshold, max_influences=cap)
    out = np.hstack([pw, ps[:, None]])
    np.testing.assert_allclose(out.sum(axis=1), full.sum(axis=1), rtol=0, atol=1e-12)   # totals kept
    kept = out > 0
    assert (out[kept] >= threshold * np.broadcast_to(out.sum(axis=1, keepdims=True), out.shape)[kept]).all()
    assert not (kept & (full == 0)).any()             # no new influence appears
    if cap is not None:
        assert kept.sum(axis=1).max() <= cap
    rows = np.arange(len(full))
    assert kept[rows, full.argmax(axis=1)].all()      # the largest influence always stays
    assert (out >= full - 1e-12)[kept].all()          # the kept ones only grow


def test_prune_weights_refuses_bad_input() -> None:
    with pytest.raises(ValueError, match="threshold"):
        prune_weights(np.ones((2, 2)) / 2, threshold=1.0)
    with pytest.raises(ValueError, match="max_influences"):
        prune_weights(np.ones((2, 2)) / 2, max_influences=0)
    with pytest.raises(ValueError, match=r"static_weight.*\(2,\)"):
        prune_weights(np.ones((2, 2)) / 2, np.zeros(3))
    with pytest.raises(ValueError, match=">= 0"):
        prune_weights(np.array([[1.5, -0.5]]))


def test_build_rig_prunes_and_caps(face: SlitFace) -> None:
    raw = build_rig(_character(face), RigParams(prune_below=0.0))
    raw_full = np.hstack([raw.weights, raw.static_weight[:, None]])
    assert ((raw_full > 0) & (raw_full < 1e-4)).any()             # the blend leaves tiny weights ...
    rig = build_rig(_character(face))
    full = np.hstack([rig.weights, rig.static_weight[:, None]]).astype(np.float64)
    assert not ((full > 0) & (full < 1e-4)).any()                 # ... pruning removes them
    np.testing.assert_allclose(full.sum(axis=1), 1.0, rtol=0, atol=1e-6)
    assert rig.skinning["prune_below"] == 1e-4 and rig.skinning["max_influences"] is None
    capped = build_rig(_character(face), RigParams(max_influences=2))
    cfull = np.hstack([capped.weights, capped.static_weight[:, None]])
    assert (cfull > 0).sum(axis=1).max() == 2 < (full > 0).sum(axis=1).max()
    np.testing.assert_allclose(cfull.sum(axis=1), 1.0, rtol=0, atol=1e-6)
    with pytest.raises(ManifestError, match="max_influences"):
        RigParams.from_mapping({"max_influences": 0}, file="c.yaml", key="parameters.rig")


def test_pruned_and_capped_rig_deforms_as_usdskel(face: SlitFace) -> None:
    # UsdSkel (which does not renormalise) with the rig's pruned, capped weights and the skull made
    # explicit moves every vertex exactly as deform does with the rig's weights
    pytest.importorskip("pxr")
    rig = build_rig(_character(face), RigParams(max_influences=2))
    rng = np.random.default_rng(5)
    n_feat = len(face.feature_vertex)
    disp = rng.normal(scale=0.1, size=(3, n_feat, 3))
    w_full = np.hstack([rig.weights, rig.static_weight[:, None]])
    joints_rest = np.vstack([face.vertices[face.feature_vertex], [[0.0, 1.0, 0.0]]])
    disp_full = np.concatenate([disp, np.zeros((len(disp), 1, 3))], axis=1)
    usd = _usd_skinned(face.vertices, face.faces, joints_rest, w_full, disp_full)
    np.testing.assert_allclose(deform(face.vertices, rig.weights, disp), usd, rtol=0, atol=1e-5)
    # and the cap changed the deformation (the check can fail)
    assert np.abs(deform(face.vertices, build_rig(_character(face)).weights, disp) - usd).max() > 1e-3


# ---- the weights themselves: known answers and the documented rules, computed independently ----


def test_feature_sides_known_answer() -> None:
    labels = ["LIP_LO_MID", "CHIN", "JAW_L", "MOUTH_CORNER_R", "PUFF_L", "EAR_R", "LIP_UP_MID",
              "NOSE_TIP", "?label"]
    sides = feature_sides(labels)
    assert sides.dtype == np.int8                      # as documented
    np.testing.assert_array_equal(sides, [-1, -1, -1, 0, 0, 0, 1, 1, 1])


def strip(n: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Unit-wide strip of n x 2 vertices: bottom row ids 0..n-1 at x = id, y = 0; top row n..2n-1 at
    y = 1. The surface distance between bottom vertices is exactly the difference of their x."""
    verts = np.array([(x, y, 0.0) for y in (0.0, 1.0) for x in range(n)])
    tris = []
    for i in range(n - 1):
        tris += [(i, i + 1, n + i + 1), (i, n + i + 1, n + i)]
    return verts, np.array(tris, dtype=np.int64)


# Feature points on the strip's bottom vertices 0, 3, 5: vertex 1 is 1, 2, 4 away, vertex 2 is 2, 1,
# 3 away, vertex 4 is 3, 1, 1 away. Franke-Little by hand, R the (k+1)-th nearest distance:
# ((R - d) / (R d))^2, linear 1 - d / R, R = inf (k >= 3): 1 / d^2 and 1; normalised.
_STRIP_FEATURES = np.array([0, 3, 5])
_STRIP_KNOWN = [
    ("shepard", 2, 1, [0.9, 0.1, 0.0]),                # 9/16, 1/16
    ("linear", 2, 1, [0.6, 0.4, 0.0]),                 # 3/4, 1/2
    ("shepard", 2, 2, [1 / 17, 16 / 17, 0.0]),         # R = 3: 1/36, 16/36
    ("shepard", 3, 1, [16 / 21, 4 / 21, 1 / 21]),      # k = K: inverse distance squared
    ("shepard", 9, 1, [16 / 21, 4 / 21, 1 / 21]),      # k > K: the same
    ("linear", 3, 1, [1 / 3, 1 / 3, 1 / 3]),
    ("shepard", 1, 1, [1.0, 0.0, 0.0]),
    ("nearest", 4, 1, [1.0, 0.0, 0.0]),
    ("shepard", 1, 0, [1.0, 0.0, 0.0]),                # on its own feature point
    # ties: vertex 4 is 1 from both feature points 3 and 5, which share it (k = 1: R = d = 1,
    # the falloff alone would give both 0 and leave the vertex to nobody)
    ("shepard", 1, 4, [0.0, 0.5, 0.5]),
    ("linear", 1, 4, [0.0, 0.5, 0.5]),
    ("nearest", 1, 4, [0.0, 0.5, 0.5]),
    ("shepard", 2, 4, [0.0, 0.5, 0.5]),                # R = 3: 4/9 each
]


@pytest.mark.parametrize(("falloff", "k", "vertex", "want"), _STRIP_KNOWN)
def test_falloff_known_answers(falloff: str, k: int, vertex: int, want: list[float]) -> None:
    verts, faces = strip()
    w = skinning_weights(verts, faces, _STRIP_FEATURES, k=k, falloff=falloff)
    np.testing.assert_allclose(w[vertex], want, rtol=1e-12, atol=1e-15)
    # no rigid region: no static skull, every vertex's weights sum to 1
    np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=0, atol=1e-12)


def test_a_vertex_no_feature_point_may_reach_stays_still() -> None:
    # every feature point on the lower side, vertices 1 and 2 on the upper lip: they get no weight
    # (zeros, not NaN), the others blend as without the seam
    verts, faces = strip()
    lip = {"upper_lip": np.array([1, 2])}
    w = skinning_weights(verts, faces, _STRIP_FEATURES, feature_side=np.array([-1, -1, 0]), regions=lip,
                         k=2, falloff="linear")
    np.testing.assert_array_equal(w[[1, 2], :2], 0.0)
    np.testing.assert_array_equal(w[[1, 2], 2], 1.0)       # the seam's feature point may drive both
    w = skinning_weights(verts, faces, _STRIP_FEATURES, feature_side=np.array([-1, -1, -1]), regions=lip)
    assert np.isfinite(w).all()
    np.testing.assert_array_equal(w[[1, 2]], 0.0)
    np.testing.assert_allclose(np.delete(w, [1, 2], axis=0).sum(axis=1), 1.0, rtol=0, atol=1e-12)


def _reference_row(d: np.ndarray, k: int, falloff: str) -> np.ndarray:
    """One vertex's weights by the module docstring's rules, from its candidate distances ``d``."""
    r = np.sort(d)[k] if k < len(d) else np.inf           # the (k+1)-th nearest
    near = np.isfinite(d) & (d < r)                       # the k nearest, less ties at R
    w = np.zeros(len(d))
    if (d[near] == 0.0).any():
        w[near & (d == 0.0)] = 1.0
    elif falloff == "nearest" or not near.any():
        w[np.isfinite(d) & (d == d.min())] = 1.0
    elif falloff == "shepard":
        w[near] = ((r - d[near]) / (r * d[near])) ** 2 if np.isfinite(r) else d[near] ** -2.0
    else:
        w[near] = 1.0 - d[near] / r
    return w / w.sum() if w.sum() > 0 else w


def _reference_weights(vertices: np.ndarray, faces: np.ndarray, fv: np.ndarray, markers: tuple[str, ...],
                       regions: dict[str, np.ndarray], k: int, falloff: str,
                       loose: np.ndarray | None = None) -> np.ndarray:
    """Surface distances (Dijkstra), the seam (a vertex never takes a feature point of the other
    side), a skull candidate at the surface distance of the nearest rigid vertex, rigid vertices all
    skull; ``loose`` vertices (no feature point on their part) measured in straight lines."""
    d = surface_distances(vertices, faces, fv).T
    rigid = regions["rigid_skull"]
    skull = surface_distances(vertices, faces, rigid).min(axis=0)
    if loose is not None:
        d[loose] = np.linalg.norm(vertices[loose, None] - vertices[fv][None], axis=2)
        skull[loose] = np.linalg.norm(vertices[loose, None] - vertices[rigid][None], axis=2).min(axis=1)
    vside = np.zeros(len(vertices))
    vside[regions["upper_lip"]] = 1
    vside[np.r_[regions["lower_lip"], regions["jaw"]]] = -1
    d[vside[:, None] * feature_sides(markers)[None] < 0] = np.inf
    cand = np.c_[d, skull]
    cand[rigid] = np.inf
    cand[rigid, -1] = 0.0
    return np.array([_reference_row(row, 1 if falloff == "nearest" else k, falloff) for row in cand])[:, :len(fv)]


@pytest.mark.parametrize(("falloff", "k"), [("shepard", 4), ("shepard", 2), ("shepard", 1), ("linear", 4),
                                            ("linear", 1), ("nearest", 4), ("shepard", 14), ("shepard", 15),
                                            ("linear", 14), ("linear", 15)])
def test_weights_follow_the_documented_rules(face: SlitFace, falloff: str, k: int) -> None:
    # 14 feature points + the skull = 15 candidates: k = 14 and 15 are the edges of the top-k
    want = _reference_weights(face.vertices, face.faces, face.feature_vertex, face.feature_markers,
                              face.regions, k, falloff)
    got = skinning_weights(face.vertices, face.faces, face.feature_vertex,
                           feature_side=feature_sides(face.feature_markers), regions=face.regions, k=k,
                           falloff=falloff)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-13)
    assert (got.sum(axis=1) > 0.5).mean() > 0.6          # the check is not a comparison of zeros


def test_default_k_is_4(face: SlitFace, weights: np.ndarray) -> None:
    w = skinning_weights(face.vertices, face.faces, face.feature_vertex,
                         feature_side=feature_sides(face.feature_markers), regions=face.regions)
    np.testing.assert_array_equal(w, weights)


def test_loose_parts_fall_back_to_straight_lines(face: SlitFace) -> None:
    # two loose triangles (an eyeball in front of the nose, a tooth against the skull): no surface
    # path reaches them, so they are weighted by straight-line distances
    nose = face.vertices[face.feature_vertex[face.feature_markers.index("NOSE_TIP")]]
    tri = np.array([[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.0, 0.02, 0.0]])
    eye, tooth = tri + nose + np.array([0.01, 0.01, 0.05]), tri + np.array([0.0, 1.0, 0.05])
    n = len(face.vertices)
    verts = np.vstack([face.vertices, eye, tooth])
    faces = np.vstack([face.faces, [[n, n + 1, n + 2], [n + 3, n + 4, n + 5]]])
    loose = np.arange(n, n + 6)
    for falloff in ("shepard", "nearest"):
        got = skinning_weights(verts, faces, face.feature_vertex, feature_side=feature_sides(face.feature_markers),
                               regions=face.regions, falloff=falloff)
        want = _reference_weights(verts, faces, face.feature_vertex, face.feature_markers, face.regions, 4, falloff,
                                  loose=loose)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(got[:n], skinning_weights(face.vertices, face.faces, face.feature_vertex,
                                                             feature_side=feature_sides(face.feature_markers),
                                                             regions=face.regions, falloff=falloff),
                                   rtol=0, atol=1e-15)
    assert (got[loose[:3]].argmax(axis=1) == face.feature_markers.index("NOSE_TIP")).all()
    np.testing.assert_array_equal(got[loose[3:]], 0.0)       # the tooth: the static skull's


def test_skinning_weights_refuses_bad_input() -> None:
    verts, faces = strip()
    with pytest.raises(ValueError, match=r"`k` must be >= 1, got 0"):
        skinning_weights(verts, faces, _STRIP_FEATURES, k=0)
    with pytest.raises(ValueError, match=r"`feature_vertex` must hold vertex ids in 0\.\.11"):
        skinning_weights(verts, faces, np.array([0, 12]))
    with pytest.raises(ValueError, match=r"`rigid` must hold vertex ids in 0\.\.11"):
        skinning_weights(verts, faces, _STRIP_FEATURES, rigid=np.array([-1]))
    with pytest.raises(ValueError, match=r"`feature_side` must have shape \(3,\), got \(2,\)"):
        skinning_weights(verts, faces, _STRIP_FEATURES, feature_side=np.array([1, -1]))
    for name in ("upper_lip", "jaw"):
        with pytest.raises(ValueError, match=rf"`regions\['{name}'\]` must hold vertex ids in 0\.\.11"):
            skinning_weights(verts, faces, _STRIP_FEATURES, feature_side=np.array([1, -1, 0]),
                             regions={name: np.array([3, 40])})
