"""The rig around the skinning weights: build_rig's artifact, the refusals of bad meshes and
feature points, prune_weights' edge cases, deform's checks and with_static_joint (the usd_rig
stage's explicit skull joint, UsdSkel as the oracle). The slit face of tests/test_skinning.py."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from pipeline.artifacts import Rig
from pipeline.characters.model import Character
from pipeline.characters.skinning import (
    STATIC_JOINT,
    RigParams,
    build_rig,
    deform,
    prune_weights,
    with_static_joint,
)
from tests.test_skinning import SlitFace, _character, _usd_skinned, slit_face


@pytest.fixture(scope="module")
def face() -> SlitFace:
    return slit_face()


@pytest.fixture(scope="module")
def rig(face: SlitFace) -> Rig:
    return build_rig(_character(face))


def _tiny(**change: Any) -> Character:
    """Two triangles, feature points on vertices 0 and 2; ``change`` replaces fields."""
    vertices = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    fv = np.array([0, 2])
    c = Character(name="tiny", vertices=vertices, faces=np.array([[0, 1, 2], [0, 2, 3]]),
                  feature_names=("chin", "jaw_l"), feature_points=vertices[fv], feature_vertex=fv,
                  feature_markers=("CHIN", "JAW_L"))
    return dataclasses.replace(c, **change)


# ---- build_rig: the artifact ------------------------------------------------------------------


def test_build_rig_arrays_have_the_dtypes_rig_declares(face: SlitFace) -> None:
    # a character read as float32 / int32 still gives the rig Rig declares (the in-memory rig
    # is what the rig stage's summary and the tests read before it is saved)
    c = dataclasses.replace(_character(face), vertices=face.vertices.astype(np.float32),
                            feature_points=face.vertices[face.feature_vertex].astype(np.float32),
                            faces=face.faces.astype(np.int32), feature_vertex=face.feature_vertex.astype(np.int32))
    rig = build_rig(c)
    for f in dataclasses.fields(Rig):
        if "dtype" in f.metadata:
            assert getattr(rig, f.name).dtype == f.metadata["dtype"], f.name


def test_build_rig_k_is_the_blend_size(face: SlitFace) -> None:
    rig = build_rig(_character(face), RigParams(k=2))
    assert (rig.weights > 0).sum(axis=1).max() == 2
    assert (build_rig(_character(face)).weights > 0).sum(axis=1).max() == 4


def test_build_rig_vertex_region_later_regions_win(face: SlitFace) -> None:
    regions = dict(face.regions)
    regions["brows"] = np.r_[face.regions["upper_lip"][:5], face.regions["rigid_skull"][:7]]   # overlaps two
    rig = build_rig(dataclasses.replace(_character(face), regions=regions))
    names = list(regions)
    members = [set(map(int, regions[n])) for n in names]
    want = [max((i for i, m in enumerate(members) if v in m), default=-1) for v in range(len(face.vertices))]
    assert rig.regions == tuple(names)
    np.testing.assert_array_equal(rig.vertex_region, want)
    assert (rig.vertex_region == -1).sum() > 100            # most of the face is in no region


def test_build_rig_carries_the_characters_metadata(face: SlitFace, tmp_path) -> None:
    c = dataclasses.replace(_character(face), units="mm", meters_per_unit=0.001, up_axis="Z",
                            camera={"distance": 42.0, "fov": 30.0})
    rig = Rig.load(build_rig(c, RigParams(k=3, lip_seam=False, prune_below=1e-3, max_influences=3)).save(tmp_path))
    assert rig.character == "slit"
    assert rig.feature_names == c.feature_names and rig.feature_markers == c.feature_markers
    assert (rig.units, rig.meters_per_unit, rig.up_axis) == ("mm", 0.001, "Z")
    assert rig.camera == {"distance": 42.0, "fov": 30.0}
    assert rig.rbf == {"fitted_in": "retarget"}             # the RBF is per sentence, not in the rig
    # the record names every parameter the weights were made with, and how
    assert rig.skinning == {"k": 3, "falloff": "shepard", "lip_seam": False, "prune_below": 1e-3,
                            "max_influences": 3, "distance": "mesh edge graph (dijkstra)",
                            "static_joint": "skull: weight 1 - sum(weights) = static_weight"}
    assert set(RigParams().to_dict()) <= set(rig.skinning)


# ---- build_rig: refusals (the rig stage turns them into an InputError naming the mesh) ----------


@pytest.mark.parametrize(("change", "message"), [
    ({"vertices": np.zeros((4, 2))}, r"^`vertices` must have shape \(V, 3\), got \(4, 2\)$"),
    ({"vertices": np.zeros((4, 3, 1))}, r"^`vertices` must have shape \(V, 3\), got \(4, 3, 1\)$"),
    ({"faces": np.array([[0.0, 1, 2]])}, r"^`faces` must be an integer array of shape \(T, 3\), got \(1, 3\)$"),
    ({"faces": np.array([[0, 1, 2, 3]])}, r"^`faces` must be an integer array of shape \(T, 3\), got \(1, 4\)$"),
    ({"faces": np.array([0, 1, 2])}, r"^`faces` must be an integer array of shape \(T, 3\), got \(3,\)$"),
    ({"faces": np.array([[0, 1, 4]])}, r"^`faces` must index vertices 0\.\.3$"),
    ({"faces": np.array([[0, 1, -1]])}, r"^`faces` must index vertices 0\.\.3$"),
    ({"feature_vertex": np.array([0, 4])}, r"^`feature_vertex` must hold vertex ids in 0\.\.3$"),
    ({"feature_vertex": np.array([-1, 2])}, r"^`feature_vertex` must hold vertex ids in 0\.\.3$"),
    ({"feature_points": np.zeros((2, 2))}, r"^`feature_points` must have shape \(2, 3\), got \(2, 2\)$"),
    ({"feature_markers": ("CHIN",)}, r"^`feature_markers` must have 2 labels, got 1$"),
    ({"feature_names": ("a", "b", "c")}, r"^`feature_names` must have 2 names, got 3$"),
    ({"regions": {"brows": np.array([1, 4])}}, r"^`regions\['brows'\]` must hold vertex ids in 0\.\.3$"),
], ids=["vertices-2d", "vertices-3d", "faces-float", "faces-quads", "faces-flat", "faces-past-end", "faces-negative",
        "feature-vertex-past-end", "feature-vertex-negative", "feature-points-2d", "markers-short", "names-long",
        "region-past-end"])
def test_build_rig_refuses_what_it_cannot_rig(change: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build_rig(_tiny(**change))


def test_build_rig_takes_the_last_vertex() -> None:
    # ids up to V - 1 are vertices: the refusal's bound is not off by one
    rig = build_rig(_tiny(feature_vertex=np.array([0, 3]), faces=np.array([[0, 1, 3], [1, 2, 3]]),
                          regions={"brows": np.array([3])}))
    assert rig.weights[3, 1] == 1.0 and rig.vertex_region[3] == 0


# ---- prune_weights: edge cases ----------------------------------------------------------------


def test_prune_weights_returns_float64_whatever_it_is_given() -> None:
    w = np.array([[0.75, 0.25], [0.5, 0.5]])
    for dtype in (np.float32, np.longdouble, np.int64):
        pw, ps = prune_weights((w * 4).astype(dtype), np.array([0, 0], dtype))
        assert pw.dtype == np.float64 and ps.dtype == np.float64, dtype
        np.testing.assert_array_equal(pw, w * 4)


def test_prune_weights_threshold_is_a_share_of_the_total() -> None:
    # total 1.51 (not normalised): 0.01 is under 1e-2 x 1.51, so it goes and the rest grow to 1.51
    pw, ps = prune_weights(np.array([[1.0, 0.5, 0.01]]), threshold=1e-2)
    np.testing.assert_allclose(pw, [[1.0 * 1.51 / 1.5, 0.5 * 1.51 / 1.5, 0.0]], rtol=1e-15)
    np.testing.assert_array_equal(ps, [0.0])
    # a weight exactly at the threshold stays ("under" is strict)
    pw, ps = prune_weights(np.array([[0.5, 0.25]]), np.array([0.25]), threshold=0.25)
    np.testing.assert_array_equal(pw, [[0.5, 0.25]])
    np.testing.assert_array_equal(ps, [0.25])


def test_prune_weights_keeps_the_largest_when_all_are_under_the_threshold() -> None:
    # every weight under 0.9 of the total: the largest (the first of equal ones) takes it all
    pw, ps = prune_weights(np.array([[0.3, 0.4, 0.3], [0.5, 0.5, 0.0]]), np.zeros(2), threshold=0.9)
    np.testing.assert_array_equal(pw, [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_array_equal(ps, [0.0, 0.0])


def test_prune_weights_zero_rows_stay_zero() -> None:
    # a vertex with no weight at all (a rigid vertex without its static weight) stays all zero
    w = np.array([[0.0, 0.0, 0.0], [0.6, 0.4, 0.0]])
    for cap in (None, 1):
        pw, ps = prune_weights(w, threshold=1e-4, max_influences=cap)
        assert np.isfinite(pw).all()
        np.testing.assert_array_equal(pw[0], 0.0)
        np.testing.assert_array_equal(ps, 0.0)


def test_prune_weights_cap_ties_in_joint_order_on_a_wide_row() -> None:
    # 20 joints, 13 tied at the largest weight: the cap keeps the first three in joint order
    # (a sort that is not stable picks others on rows this wide)
    row = np.where(np.arange(20) % 3 == 0, 0.25, 0.5)
    pw, ps = prune_weights(row[None, :-1], row[-1:], threshold=0.0, max_influences=3)
    want = np.zeros(19)
    want[[1, 2, 4]] = row.sum() / 3
    np.testing.assert_allclose(pw[0], want, rtol=1e-15)
    np.testing.assert_array_equal(ps, [0.0])


def test_prune_weights_refusals_name_the_argument() -> None:
    with pytest.raises(ValueError, match=r"^`weights` must have shape \(V, K\), got \(3,\)$"):
        prune_weights(np.ones(3))
    for bad in ([[0.5, np.nan]], [[1.5, -0.5]], [[np.inf, 0.0]]):
        with pytest.raises(ValueError, match=r"^`weights` and `static_weight` must be finite and >= 0$"):
            prune_weights(np.array(bad))
    with pytest.raises(ValueError, match=r"^`weights` and `static_weight` must be finite and >= 0$"):
        prune_weights(np.array([[0.5, 0.5]]), np.array([-0.1]))


# ---- deform: its checks -----------------------------------------------------------------------


def test_deform_refuses_bad_rest_vertices_and_out() -> None:
    rest, w, d = np.zeros((5, 3)), np.full((5, 2), 0.5), np.zeros((2, 2, 3))
    with pytest.raises(ValueError, match=r"^`rest_vertices` must have shape \(V, 3\), got \(5, 2\)$"):
        deform(np.zeros((5, 2)), w, d)
    with pytest.raises(ValueError, match=r"^`rest_vertices` must have shape \(V, 3\), got \(15,\)$"):
        deform(np.zeros(15), w, d)
    message = r"^`out` must be a C-contiguous float32 array of shape \(2, 5, 3\)$"
    for out in (np.empty((2, 5, 3), np.float64),                 # wrong dtype
                np.empty((2, 6, 3), np.float32),                 # wrong shape
                np.empty((3, 5, 2), np.float32).transpose(2, 1, 0)[:, :, :],   # (2, 5, 3) but not C order
                np.empty((2, 5, 3), np.float32, order="F")):
        with pytest.raises(ValueError, match=message):
            deform(rest, w, d, out=out)



def test_deform_covers_every_frame_of_a_take_longer_than_several_blocks() -> None:
    """A mesh large enough that a block holds few frames (2 MiB / 12 V = 8 at V = 20,000): every
    frame of a 43-frame take equals v0 + W d, the last block a short one."""
    rng = np.random.default_rng(7)
    n_vert, n_feat, n_frames = 20_000, 5, 43
    rest = rng.normal(size=(n_vert, 3))
    w = rng.dirichlet(np.ones(n_feat), size=n_vert)
    d = rng.normal(size=(n_frames, n_feat, 3))
    want = rest[None] + np.einsum("vk,fkc->fvc", w, d)
    np.testing.assert_allclose(deform(rest, w, d), want, rtol=0, atol=1e-4)

# ---- with_static_joint: the usd_rig stage's joints ---------------------------------------------


def test_with_static_joint_appends_the_skull(face: SlitFace, rig: Rig) -> None:
    weights, positions, names = with_static_joint(rig)
    k = len(face.feature_vertex)
    assert weights.shape == (len(face.vertices), k + 1) and weights.dtype == rig.weights.dtype
    np.testing.assert_array_equal(weights[:, :k], rig.weights)
    np.testing.assert_array_equal(weights[:, k], rig.static_weight)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, rtol=0, atol=1e-6)   # UsdSkel does not renormalise
    assert positions.shape == (k + 1, 3)
    np.testing.assert_array_equal(positions[:k], rig.feature_points)
    np.testing.assert_allclose(positions[k], face.vertices.mean(axis=0), rtol=0, atol=1e-12)   # the centroid
    assert names == [*rig.feature_names, STATIC_JOINT]


def test_with_static_joint_without_a_rigid_region(face: SlitFace) -> None:
    regions = {n: ids for n, ids in face.regions.items() if n != "rigid_skull"}
    rig = build_rig(dataclasses.replace(_character(face), regions=regions))
    assert not rig.static_weight.any()
    weights, positions, names = with_static_joint(rig)
    assert weights is rig.weights and positions is rig.feature_points
    assert names == list(rig.feature_names)
    # a rig without feature names (as an older rig.npz) numbers its joints
    _, _, names = with_static_joint(dataclasses.replace(rig, feature_names=()))
    assert names == [f"fp{i:02d}" for i in range(len(face.feature_vertex))]
    _, _, names = with_static_joint(dataclasses.replace(build_rig(_character(face)), feature_names=()))
    assert names == [*(f"fp{i:02d}" for i in range(len(face.feature_vertex))), STATIC_JOINT]


def test_with_static_joint_skins_as_deform_in_usdskel(face: SlitFace) -> None:
    # UsdSkel with with_static_joint's joints (the skull not moving) moves every vertex as deform
    # does with the rig's weights alone
    pytest.importorskip("pxr")
    rig = build_rig(_character(face), RigParams(max_influences=3))
    weights, positions, _ = with_static_joint(rig)
    rng = np.random.default_rng(7)
    disp = rng.normal(scale=0.1, size=(3, len(face.feature_vertex), 3))
    disp_full = np.concatenate([disp, np.zeros((len(disp), 1, 3))], axis=1)
    usd = _usd_skinned(face.vertices, face.faces, positions, weights, disp_full)
    ours = deform(face.vertices, rig.weights, disp)
    np.testing.assert_allclose(ours, usd, rtol=0, atol=1e-5)
    rigid = face.regions["rigid_skull"]
    np.testing.assert_allclose(usd[:, rigid], np.broadcast_to(face.vertices[rigid], usd[:, rigid].shape), atol=1e-6)
