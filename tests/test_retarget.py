"""Retargeting: self-retarget known answers, head pose, run_item round trips on real meshes, typed
artifacts refused when their arrays are wrong."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import numpy as np
import pytest

from pipeline.artifacts import ArtifactError, Retargeted, Rig, SentenceClip
from pipeline.characters.model import Character
from pipeline.characters.rbf import IllConditionedWarning, fit_rbf
from pipeline.characters.retargeting import (
    RetargetParams,
    actor_to_character_similarity,
    retarget_clip,
    retarget_sentence,
)
from pipeline.characters.skinning import RigParams, build_rig, deform
from pipeline.engine.item import ItemContext
from pipeline.errors import ManifestError
from pipeline.formats.artifacts import load_npz, save_npz
from pipeline.mocap.markerset import LABELS, MOUTH13
from stages import retarget as retarget_stage

MESHES = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes"
_LOWER = ("LIP_LO", "CHIN", "JAW")


def actor_neutral(seed: int = 0) -> np.ndarray:
    """(37, 3) head-frame neutral markers in mm: a bumpy half-ellipsoid face, deterministic."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-1.2, 1.2, len(LABELS))
    y = rng.uniform(-70.0, 60.0, len(LABELS))
    pts = np.c_[70.0 * np.sin(theta), y, 80.0 * np.cos(theta)]
    for i, label in enumerate(LABELS):
        if label.startswith(("LIP", "MOUTH")):
            pts[i, 1] = -45.0 + rng.uniform(-6.0, 6.0)
    return pts


def sentence_face(neutral: np.ndarray, n_frames: int = 60, seed: int = 1) -> np.ndarray:
    """(F, 37, 3): the jaw opens and closes twice, lips round a little, small noise."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, n_frames)
    face = np.repeat(neutral[None], n_frames, axis=0)
    opening = 8.0 * np.sin(2 * np.pi * t) ** 2
    for i, label in enumerate(LABELS):
        if label.startswith(_LOWER):
            face[:, i, 1] -= opening
        if label.startswith("MOUTH_CORNER"):
            face[:, i, 0] *= 1.0 - 0.05 * np.sin(2 * np.pi * t) ** 2
    face[1:] += rng.normal(scale=0.2, size=face[1:].shape)
    return face


def test_self_retarget_with_polynomial_reproduces_every_frame() -> None:
    neutral = actor_neutral()
    face = sentence_face(neutral)
    drive = [LABELS.index(m) for m in MOUTH13]
    res = retarget_clip(face, neutral, LABELS, neutral[drive], MOUTH13, polynomial=True)
    np.testing.assert_allclose(res.mapped, face[:, drive], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.displacements, res.actor_displacements, rtol=0, atol=1e-9)
    assert res.scale_actor_to_character == pytest.approx(1.0)


def test_self_retarget_without_polynomial(record_property) -> None:
    """Without the linear term the map only approximates the identity away from the neutral. The
    error is bounded per sample by Taylor's theorem about the centre the marker starts from:
    ``y(x_k + d) - (x_k + d) = (J_k - I) d + R`` with ``J_k`` the map's Jacobian at ``x_k`` (the
    interpolant passes through ``x_k`` exactly) and ``|R| <= 1/2 sum_j |w_j| max|H_j| |d|^2``;
    the multiquadric ``phi = sqrt(1 + (eps r)^2)`` has Hessian eigenvalues ``eps^2 / phi`` and
    ``eps^2 / phi^3``, so on the segment from ``x_k`` to ``x_k + d`` (at least ``|x_k - x_j| - |d|``
    from ``x_j``) ``max|H_j| <= eps^2 / sqrt(1 + eps^2 max(|x_k - x_j| - |d|, 0)^2)``. And the
    mapped points are scipy's interpolant of the same data, kernel and epsilon, without its
    polynomial (``degree=-1``)."""
    from scipy.interpolate import RBFInterpolator

    neutral = actor_neutral()
    face = sentence_face(neutral)
    face[0] = neutral
    drive = [LABELS.index(m) for m in MOUTH13]
    res = retarget_clip(face, neutral, LABELS, neutral[drive], MOUTH13, polynomial=False)
    np.testing.assert_allclose(res.mapped[0], neutral[drive], rtol=0, atol=1e-9)  # rest frame exact
    x, moved = neutral[drive], face[:, drive]
    eps = float(res.rbf["epsilon"])
    scipy_map = RBFInterpolator(x, x, kernel="multiquadric", epsilon=eps, degree=-1)
    np.testing.assert_allclose(res.mapped, scipy_map(moved.reshape(-1, 3)).reshape(moved.shape), rtol=0, atol=1e-9)

    w = np.linalg.solve(np.sqrt(1.0 + (eps * np.linalg.norm(x[:, None] - x[None], axis=2)) ** 2), x)
    diff = x[:, None] - x[None]                                              # (k, j, 3)
    grad = eps**2 * diff / np.sqrt(1.0 + eps**2 * (diff**2).sum(-1))[..., None]
    jac = np.einsum("ja,kjb->kab", w, grad)                                  # (K, 3, 3)
    d = moved - x                                                            # (F, K, 3)
    step = np.linalg.norm(d, axis=2)
    near = np.maximum(np.linalg.norm(diff, axis=2)[None] - step[..., None], 0.0)   # (F, K, J)
    hess = (np.linalg.norm(w, axis=1) * eps**2 / np.sqrt(1.0 + (eps * near) ** 2)).sum(-1)
    remainder = 0.5 * hess * step**2
    err_vec = res.mapped - moved
    linear = np.einsum("kab,fkb->fka", jac - np.eye(3), d)
    assert np.all(np.linalg.norm(err_vec - linear, axis=2) <= remainder + 1e-9)
    err = np.linalg.norm(err_vec, axis=2)
    # Recorded, not hidden (mm; measured 3.4 mm at most, 40 % of the largest 8.5 mm motion).
    record_property("self_retarget_no_poly_max_err_mm", float(err.max()))
    record_property("self_retarget_no_poly_rel_err", float(err.max() / step.max()))
    assert err.max() > 0.1


def _similar_character(neutral: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """``(s, Q, b, vertices)``: the actor's 37 neutral markers moved by a known similarity (a 3.7 %
    sized, rotated, shifted copy: a character that is the actor, in its own units)."""
    q, _ = np.linalg.qr(np.random.default_rng(11).normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    s, b = 0.037, np.array([4.0, -1.5, 2.5])
    return s, q, b, s * neutral @ q.T + b


def test_a_character_similar_to_the_actor_moves_by_the_similarity_of_the_actor(tmp_path: Path) -> None:
    """Feature points ``s Q x + b`` of the actor's neutral ``x``: the linear term reproduces the
    similarity, so the published displacements (the stage's ``retarget.npz``) are exactly ``s Q``
    times the actor's marker motion; the jaw opens when the actor's does."""
    from scipy.spatial import Delaunay

    neutral = actor_neutral()
    s, q, b, vertices = _similar_character(neutral)
    drive = np.array([LABELS.index(m) for m in MOUTH13])
    faces = Delaunay(neutral[:, :2]).simplices
    inputs = _write_inputs(tmp_path, vertices, faces, drive, {})
    np.testing.assert_allclose(Rig.load(inputs["rig"]).feature_points, s * neutral[drive] @ q.T + b, rtol=0, atol=1e-12)
    retarget_stage.run_item(_ctx(inputs, tmp_path / "out"))
    ret = Retargeted.load(tmp_path / "out")
    actor = sentence_face(neutral, n_frames=40)[:, drive] - neutral[drive]       # (F, K, 3) mm
    np.testing.assert_allclose(ret.displacements, s * actor @ q.T, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ret.mapped, vertices[drive] + s * actor @ q.T, rtol=0, atol=1e-9)
    assert ret.scale_actor_to_character == pytest.approx(s, rel=1e-12)
    # The sign, on its own: the actor's lower lip goes down (-y), the character's along s Q (-y).
    lip = MOUTH13.index("LIP_LO_MID")
    opening = -actor[:, lip, 1]
    down = s * q @ np.array([0.0, -1.0, 0.0])
    along = ret.displacements[:, lip] @ down / (down @ down)
    wide = opening > 2.0
    assert wide.sum() > 10 and np.all(along[wide] > 0)
    np.testing.assert_allclose(along[wide], opening[wide], rtol=0.1)   # noise is 0.2 mm a sample


def test_head_pose_is_conjugated_into_character_space() -> None:
    neutral = actor_neutral()
    face = sentence_face(neutral, n_frames=5)
    drive = [LABELS.index(m) for m in MOUTH13]
    q0, _ = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))
    q0 *= np.sign(np.linalg.det(q0))
    s0, b0 = 0.02, np.array([1.0, 5.0, -2.0])       # mm -> a 2 % sized character, rotated
    feature_points = s0 * neutral[drive] @ q0.T + b0
    angles = np.linspace(0.0, 0.3, 5)
    pose = np.tile(np.eye(4), (5, 1, 1))
    pose[:, 0, 0] = pose[:, 1, 1] = np.cos(angles)
    pose[:, 0, 1], pose[:, 1, 0] = -np.sin(angles), np.sin(angles)
    pose[:, :3, 3] = np.c_[angles * 10.0, 0.0 * angles, -angles * 5.0]
    res = retarget_clip(face, neutral, LABELS, feature_points, MOUTH13, head_pose=pose)
    s, q, b = actor_to_character_similarity(neutral[drive], feature_points)
    assert s == pytest.approx(s0) and np.allclose(q, q0) and np.allclose(b, b0)
    np.testing.assert_allclose(res.head_pose[0], np.eye(4), atol=1e-12)
    # Moving a point with the actor's head then mapping it equals mapping then moving it.
    x = neutral[drive]
    lab = x @ pose[:, :3, :3].transpose(0, 2, 1) + pose[:, None, :3, 3]
    char_of_lab = s * lab @ q.T + b
    char = s * x @ q.T + b
    moved = char @ res.head_pose[:, :3, :3].transpose(0, 2, 1) + res.head_pose[:, None, :3, 3]
    np.testing.assert_allclose(moved, char_of_lab, atol=1e-9)


def test_nan_samples_are_held_at_neutral_and_counted() -> None:
    neutral = actor_neutral()
    face = sentence_face(neutral, n_frames=10)
    drive = [LABELS.index(m) for m in MOUTH13]
    # a character unlike the actor (scaled, shifted, one axis squashed), so "rest" is not "actor"
    feature_points = 0.02 * neutral[drive] * np.array([1.0, 0.7, 1.0]) + [1.0, 5.0, -2.0]
    whole = retarget_clip(face, neutral, LABELS, feature_points, MOUTH13)
    face[3, drive[2]] = np.nan
    res = retarget_clip(face, neutral, LABELS, feature_points, MOUTH13)
    assert res.filled_samples == 1 and whole.filled_samples == 0 and np.isfinite(res.displacements).all()
    # held at neutral: the actor sample does not move and its feature point sits at rest
    np.testing.assert_array_equal(res.actor_displacements[3, 2], 0.0)
    assert np.abs(whole.actor_displacements[3, 2]).max() > 0.1  # it moved before the NaN
    np.testing.assert_allclose(res.mapped[3, 2], feature_points[2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.displacements[3, 2], 0.0, rtol=0, atol=1e-9)
    # and nothing else changes: each marker is mapped on its own
    keep = np.ones(res.mapped.shape[:2], bool)
    keep[3, 2] = False
    np.testing.assert_allclose(res.mapped[keep], whole.mapped[keep], rtol=0, atol=1e-12)


def test_bad_inputs() -> None:
    neutral = actor_neutral()
    face = sentence_face(neutral, n_frames=4)
    drive = [LABELS.index(m) for m in MOUTH13]
    with pytest.raises(ValueError, match="driving markers"):
        retarget_clip(face, neutral, LABELS, neutral[drive], (*MOUTH13[:-1], "NOPE"))
    with pytest.raises(ValueError, match="distinct"):
        retarget_clip(face, neutral, LABELS, neutral[drive], (*MOUTH13[:-1], MOUTH13[0]))
    with pytest.raises(ValueError, match="neutral_face"):
        retarget_clip(face, neutral[:5], LABELS, neutral[drive], MOUTH13)


def test_similarity_of_a_mirrored_character_is_a_proper_rotation() -> None:
    """A character that is the actor mirrored (x -> -x) and halved: the best rotation (Kabsch, no
    reflection) is scipy's Rotation.align_vectors of the centred sets, det Q = +1."""
    from scipy.spatial.transform import Rotation

    x = actor_neutral()[[LABELS.index(m) for m in MOUTH13]]
    y = 0.5 * x * np.array([-1.0, 1.0, 1.0]) + [1.0, 2.0, 3.0]
    s, q, b = actor_to_character_similarity(x, y)
    assert s == pytest.approx(0.5, rel=1e-12)
    assert np.linalg.det(q) == pytest.approx(1.0, abs=1e-12)
    rot, _ = Rotation.align_vectors(y - y.mean(axis=0), x - x.mean(axis=0))
    np.testing.assert_allclose(q, rot.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(b, y.mean(axis=0) - s * q @ x.mean(axis=0), atol=1e-12)


def test_similarity_in_float64_in_any_unit_and_refused_without_spread() -> None:
    x = actor_neutral()[[LABELS.index(m) for m in MOUTH13]]
    y = 0.02 * x @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).T + [1.0, 5.0, -2.0]
    x32, y32 = x.astype(np.float32), y.astype(np.float32)
    want = actor_to_character_similarity(x32.astype(np.float64), y32.astype(np.float64))
    got = actor_to_character_similarity(x32, y32)
    assert got[0] == pytest.approx(want[0], rel=1e-13)
    np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-13)
    np.testing.assert_allclose(got[2], want[2], rtol=0, atol=1e-13)
    # the actor in metres (spread below 1): the scale is a thousand times the one from mm
    assert actor_to_character_similarity(x, y)[0] == pytest.approx(0.02, rel=1e-12)
    assert actor_to_character_similarity(x / 1000.0, y)[0] == pytest.approx(20.0, rel=1e-12)
    with pytest.raises(ValueError, match=r"^`source` points all coincide: no scale$"):
        actor_to_character_similarity(np.ones((13, 3)), y)


def _clip_and_rig() -> tuple[SentenceClip, Rig]:
    """A 12-frame clip with a turning head at 30 fps and a rig on a small grid mesh (no files)."""
    vertices, faces = _grid()
    feature_vertex = _pick_features(vertices, len(MOUTH13))
    rig = build_rig(Character(name="grid", vertices=vertices, faces=faces,
                              feature_names=tuple(m.lower() for m in MOUTH13),
                              feature_points=vertices[feature_vertex], feature_vertex=feature_vertex,
                              feature_markers=MOUTH13))
    neutral = actor_neutral()
    face = sentence_face(neutral, n_frames=12)
    angles = np.linspace(0.0, 0.2, 12)
    pose = np.tile(np.eye(4), (12, 1, 1))
    pose[:, 0, 0] = pose[:, 2, 2] = np.cos(angles)
    pose[:, 0, 2], pose[:, 2, 0] = np.sin(angles), -np.sin(angles)
    pose[:, :3, 3] = np.c_[angles * 20.0, angles, -angles * 3.0]
    clip = SentenceClip(face=face, head_pose=pose, status=np.zeros(face.shape[:2], np.uint8),
                        neutral_face=neutral, sentence="S0007", take="T003", labels=LABELS, fps=30,
                        n_frames=12)
    return clip, rig


def test_retarget_sentence_is_retarget_clip_with_the_clip_the_rig_and_the_parameters() -> None:
    clip, rig = _clip_and_rig()
    params = RetargetParams(kernel="multiquadric_c", polynomial=False, max_condition=10.0)
    with pytest.warns(IllConditionedWarning):            # max_condition 10: every map is "ill"
        got = retarget_sentence(clip, rig, params)
    with pytest.warns(IllConditionedWarning):
        want = retarget_clip(clip.face, clip.neutral_face, clip.labels, rig.feature_points, rig.feature_markers,
                             head_pose=clip.head_pose, kernel="multiquadric_c", polynomial=False,
                             max_condition=10.0)
    assert got.rbf == want.rbf
    assert got.rbf["kernel"] == "multiquadric_c" and got.rbf["polynomial"] is False
    assert got.rbf["ill_conditioned"] is True
    for name in ("displacements", "mapped", "head_pose", "actor_displacements"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    assert np.abs(got.head_pose - np.eye(4)).max() > 0.1          # the head turned
    assert (got.fps, got.sentence, got.take, got.character) == (30, "S0007", "T003", "grid")
    assert got.feature_names == tuple(m.lower() for m in MOUTH13) and got.feature_markers == MOUTH13


def test_defaults_are_the_stage_parameters() -> None:
    """The domain functions' defaults and RetargetParams' are one setting: a direct call and the
    stage with no parameters give the same map."""
    defaults = RetargetParams().to_dict()
    for fn in (retarget_clip, fit_rbf):
        sig = inspect.signature(fn).parameters
        assert {k: sig[k].default for k in defaults} == defaults, fn.__name__
    neutral = actor_neutral()
    face = sentence_face(neutral, n_frames=8)
    drive = [LABELS.index(m) for m in MOUTH13]
    res = retarget_clip(face, neutral, LABELS, neutral[drive], MOUTH13)    # defaults: with the linear term
    np.testing.assert_allclose(res.mapped, face[:, drive], rtol=0, atol=1e-9)
    assert res.rbf["polynomial"] is True and res.rbf["kernel"] == "multiquadric"


def test_retarget_clip_passes_kernel_and_max_condition_to_the_fit() -> None:
    neutral = actor_neutral()
    face = sentence_face(neutral, n_frames=6)
    drive = [LABELS.index(m) for m in MOUTH13]
    feature_points = 0.02 * neutral[drive] * np.array([1.0, 0.7, 1.0])
    res = retarget_clip(face, neutral, LABELS, feature_points, MOUTH13, kernel="multiquadric_c")
    m = fit_rbf(neutral[drive], feature_points, kernel="multiquadric_c")
    assert res.rbf == m.settings() and res.rbf["kernel"] == "multiquadric_c"
    with pytest.warns(IllConditionedWarning):
        res = retarget_clip(face, neutral, LABELS, feature_points, MOUTH13, max_condition=10.0)
    assert res.rbf["ill_conditioned"] is True


def test_filled_samples_counts_every_held_sample() -> None:
    neutral = actor_neutral()
    face = sentence_face(neutral, n_frames=10)
    drive = [LABELS.index(m) for m in MOUTH13]
    face[2, drive[0]] = np.nan
    face[5, drive[4], 1] = np.nan           # one coordinate missing: one sample held
    face[5, drive[7]] = np.nan
    res = retarget_clip(face, neutral, LABELS, neutral[drive], MOUTH13)
    assert res.filled_samples == 3
    assert res.actor_displacements[5, 4, 1] == 0.0 and np.isfinite(res.mapped).all()


def test_neutral_pose_is_the_reference_of_the_head_motion() -> None:
    clip, _ = _clip_and_rig()
    drive = [LABELS.index(m) for m in MOUTH13]
    feature_points = 0.03 * clip.neutral_face[drive] + [0.5, 1.0, 2.0]
    ref = clip.head_pose[4]
    res = retarget_clip(clip.face, clip.neutral_face, LABELS, feature_points, MOUTH13, head_pose=clip.head_pose,
                        neutral_pose=ref)
    np.testing.assert_allclose(res.head_pose[4], np.eye(4), atol=1e-12)
    # S H_n^-1 H_f S^-1 is the result without neutral_pose for the poses H_n^-1 H_f
    rel = np.linalg.inv(ref) @ clip.head_pose
    want = retarget_clip(clip.face, clip.neutral_face, LABELS, feature_points, MOUTH13, head_pose=rel)
    np.testing.assert_allclose(res.head_pose, want.head_pose, rtol=0, atol=1e-12)
    assert np.abs(res.head_pose[0] - np.eye(4)).max() > 0.01


def test_outputs_are_float64_whatever_the_input_dtype() -> None:
    """float32 and long double inputs give the float64 arrays of the same values in float64."""
    clip, _ = _clip_and_rig()
    drive = [LABELS.index(m) for m in MOUTH13]
    feature_points = 0.03 * clip.neutral_face[drive] + [0.5, 1.0, 2.0]
    args = (clip.face, clip.neutral_face, feature_points, clip.head_pose, clip.head_pose[3])
    for dtype in (np.float32, np.longdouble):
        face, neutral, points, pose, ref = (a.astype(dtype) for a in args)
        got = retarget_clip(face, neutral, LABELS, points, MOUTH13, head_pose=pose, neutral_pose=ref)
        f64 = (a.astype(np.float64) for a in (face, neutral, points, pose, ref))
        face, neutral, points, pose, ref = f64
        want = retarget_clip(face, neutral, LABELS, points, MOUTH13, head_pose=pose, neutral_pose=ref)
        for name in ("displacements", "mapped", "head_pose", "actor_displacements"):
            assert getattr(got, name).dtype == np.float64, (dtype, name)
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))


def _bad(**change):
    neutral = actor_neutral()
    args = {"face": sentence_face(neutral, n_frames=4), "neutral_face": neutral, "labels": LABELS,
            "feature_points": neutral[[LABELS.index(m) for m in MOUTH13]], "feature_markers": MOUTH13}
    kwargs = {k: change.pop(k) for k in ("head_pose", "neutral_pose") if k in change}
    args.update(change)
    return lambda: retarget_clip(*args.values(), **kwargs)


def _nan_neutral() -> np.ndarray:
    neutral = actor_neutral()
    neutral[LABELS.index(MOUTH13[3]), 2] = np.nan
    return neutral


@pytest.mark.parametrize(("call", "message"), [
    (_bad(face=np.zeros((4, 37))), "`face` must have shape (F, M, 3), got (4, 37)"),
    (_bad(face=np.zeros((4, 37, 2))), "`face` must have shape (F, M, 3), got (4, 37, 2)"),
    (_bad(neutral_face=np.zeros((36, 3))), "`neutral_face` must have shape (37, 3), got (36, 3)"),
    (_bad(labels=LABELS[:-1]), "`labels` must have 37 entries, got 36"),
    (_bad(feature_points=np.zeros((12, 3))), "`feature_points` must have shape (13, 3), got (12, 3)"),
    (_bad(feature_markers=(*MOUTH13[:-1], MOUTH13[0])),
     "`feature_markers` must be distinct: one marker drives one feature point"),
    (_bad(neutral_face=_nan_neutral()), "`neutral_face` has NaN at driving markers"),
    (_bad(head_pose=np.tile(np.eye(4), (3, 1, 1))), "`head_pose` must have shape (4, 4, 4), got (3, 4, 4)"),
    (_bad(neutral_pose=np.eye(3)), "`neutral_pose` must have shape (4, 4), got (3, 3)"),
], ids=["face-2d", "face-xy", "neutral", "labels", "feature-points", "distinct", "neutral-nan", "head-pose",
        "neutral-pose"])
def test_refusals_name_the_argument_and_the_shape(call, message: str) -> None:
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        call()


# ---- real meshes ---------------------------------------------------------------------------

def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Positions and fan-triangulated faces of an OBJ (the test needs no materials)."""
    verts, faces = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            ids = [int(tok.split("/")[0]) - 1 for tok in line.split()[1:]]
            faces += [(ids[0], ids[i], ids[i + 1]) for i in range(1, len(ids) - 1)]
    return np.array(verts), np.array(faces, dtype=np.int64)


def _pick_features(vertices: np.ndarray, n: int) -> np.ndarray:
    """Farthest-point sampling from the vertex nearest the centroid: deterministic, well spread."""
    chosen = [int(np.argmin(np.linalg.norm(vertices - vertices.mean(axis=0), axis=1)))]
    d = np.linalg.norm(vertices - vertices[chosen[0]], axis=1)
    for _ in range(n - 1):
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(vertices - vertices[chosen[-1]], axis=1))
    return np.array(chosen)


def _write_inputs(root: Path, vertices, faces, feature_vertex, regions) -> dict[str, Path]:
    character = Character(name="test", vertices=vertices, faces=faces, feature_names=MOUTH13,
                          feature_points=vertices[feature_vertex], feature_vertex=feature_vertex,
                          feature_markers=MOUTH13, regions=regions)
    rig_dir, clip_dir = root / "rig", root / "clip"
    build_rig(character).save(rig_dir)
    neutral = actor_neutral()
    face = sentence_face(neutral, n_frames=40)
    SentenceClip(face=face, head_pose=np.tile(np.eye(4), (len(face), 1, 1)),
                 status=np.zeros(face.shape[:2], np.uint8), neutral_face=neutral, sentence="S0001",
                 take="T001", labels=LABELS, fps=25, n_frames=len(face)).save(clip_dir, name="S0001.npz")
    return {"rig": rig_dir, "clip": clip_dir}


def _ctx(inputs: dict[str, Path], out: Path, **params) -> ItemContext:
    out.mkdir(parents=True, exist_ok=True)
    return ItemContext(
        item="retarget/test/S0001", stage="retarget",
        partition={"character": "test", "sentence": "S0001"},
        params=RetargetParams(**params), inputs=inputs, out_dir=out, sentence={"id": "S0001", "text": ""},
        take={"id": "T001"}, character={"name": "test"},
    )


@pytest.mark.parametrize(
    "mesh", ["demosthenes-low-res.obj", "goathead.obj", "penguin.obj", "spot.obj",
             "mediapipe_canonical_face_model.obj"],
)
def test_retarget_run_item_on_real_meshes(tmp_path: Path, mesh: str) -> None:
    path = MESHES / mesh
    if not path.exists():
        pytest.skip(f"{path} not present")
    vertices, faces = _read_obj(path)
    feature_vertex = _pick_features(vertices, len(MOUTH13))
    up = vertices[:, 1]
    regions = {"rigid_skull": np.flatnonzero(up > np.quantile(up, 0.9))}
    regions["rigid_skull"] = np.setdiff1d(regions["rigid_skull"], feature_vertex)
    inputs = _write_inputs(tmp_path, vertices, faces, feature_vertex, regions)
    summary = retarget_stage.run_item(_ctx(inputs, tmp_path / "out"))
    ret = Retargeted.load(tmp_path / "out")
    f, k = 40, len(MOUTH13)
    for name in ("displacements", "mapped", "actor_displacements"):
        assert getattr(ret, name).shape == (f, k, 3) and np.isfinite(getattr(ret, name)).all()
    assert ret.head_pose.shape == (f, 4, 4)
    assert ret.rbf["kernel"] == "multiquadric" and ret.rbf["polynomial"] is True
    assert (ret.sentence, ret.take, ret.character, ret.fps) == ("S0001", "T001", "test", 25)
    assert ret.feature_markers == MOUTH13
    assert summary["max_displacement"] > 0.0 and np.isfinite(summary["condition_number"])
    rig = Rig.load(inputs["rig"])
    verts = deform(rig.rest_vertices, rig.weights, ret.displacements)
    assert verts.shape == (f, len(vertices), 3) and np.isfinite(verts).all()
    np.testing.assert_array_equal(verts[:, regions["rigid_skull"]],
                                  np.broadcast_to(vertices[regions["rigid_skull"]].astype(np.float32),
                                                  verts[:, regions["rigid_skull"]].shape))


def test_run_item_records_ill_conditioning_without_raising(tmp_path: Path) -> None:
    path = MESHES / "goathead.obj"
    if not path.exists():
        pytest.skip(f"{path} not present")
    vertices, faces = _read_obj(path)
    inputs = _write_inputs(tmp_path, vertices, faces, _pick_features(vertices, 13), {})
    summary = retarget_stage.run_item(_ctx(inputs, tmp_path / "out", epsilon=1e-6))
    assert summary["ill_conditioned"] is True
    ret = Retargeted.load(tmp_path / "out" / "retarget.npz")
    assert ret.rbf["ill_conditioned"] is True
    assert ret.rbf["condition_number"] > 1e12


# ---- rig stage errors ----------------------------------------------------------------------

CHARACTERS = Path(__file__).resolve().parents[1] / "manifests" / "characters"


def _rig_ctx(tmp_path: Path, doc: dict, **params) -> ItemContext:
    import yaml

    manifest = tmp_path / f"{doc['name']}.yaml"
    manifest.write_text(yaml.safe_dump(doc))
    out = tmp_path / "out"
    out.mkdir()
    return ItemContext(
        item=f"rig/{doc['name']}", stage="rig", partition={"character": doc["name"]},
        params=RigParams(**params), inputs={"manifest": manifest}, out_dir=out,
        character={"name": doc["name"], "manifest": str(manifest), "mesh": doc["mesh"]},
    )


def _tortoise() -> dict:
    import yaml

    doc = yaml.safe_load((CHARACTERS / "tortoise.yaml").read_text())
    doc["mesh"] = str((CHARACTERS / doc["mesh"]).resolve())
    return doc


def test_rig_run_item_names_the_mesh_when_two_feature_points_share_a_vertex(tmp_path) -> None:
    from pipeline.errors import InputError
    from stages import rig as rig_stage

    doc = _tortoise()
    doc["feature_points"]["lip_up_l"] = doc["feature_points"]["lip_up_mid"]
    with pytest.raises(InputError, match=r"share vertex \d+") as info:
        rig_stage.run_item(_rig_ctx(tmp_path, doc))
    assert info.value.file == doc["mesh"]
    assert "LIP_UP_L" in info.value.reason and "LIP_UP_MID" in info.value.reason
    assert list((tmp_path / "out").iterdir()) == []


def _tiny(vertices, faces, feature_vertex, markers) -> Character:
    feature_vertex = np.asarray(feature_vertex)
    return Character(name="tiny", vertices=vertices, faces=faces, feature_names=tuple(m.lower() for m in markers),
                     feature_points=vertices[feature_vertex], feature_vertex=feature_vertex,
                     feature_markers=tuple(markers))


def test_build_rig_rejects_shared_feature_vertices_and_bad_faces() -> None:
    vertices, faces = np.eye(3), np.array([[0, 1, 2]])
    with pytest.raises(ValueError, match="`feature_vertex` must be distinct"):
        build_rig(_tiny(vertices, faces, [0, 0], ["CHIN", "JAW_L"]))
    with pytest.raises(ValueError, match="`faces` must index vertices"):
        build_rig(_tiny(vertices, faces + 1, [0, 1], ["CHIN", "JAW_L"]))


@pytest.mark.parametrize(("values", "key", "words"), [
    ({"falloff": "cubic"}, "falloff", "expected one of linear, nearest, shepard"),
    ({"k": 0}, "k", ">= 1"),
    ({"k": 2.5}, "k", "an integer"),
    ({"lip_seem": False}, "lip_seem", "unknown parameter"),
])
def test_rig_bad_parameters_are_refused_naming_file_and_key(values, key, words) -> None:
    # checked when the plan is made (the planner resolves every layer through the class), so
    # the stage never runs with them
    with pytest.raises(ManifestError) as info:
        RigParams.from_mapping(values, file="corpus.yaml", key="stage_parameters.rig")
    assert info.value.file == "corpus.yaml"
    assert info.value.key_path == f"stage_parameters.rig.{key}"
    assert words in info.value.reason


@pytest.mark.parametrize(("values", "key"), [
    ({"kernel": "gaussian"}, "kernel"), ({"epsilon": 0.0}, "epsilon"), ({"epsilon": "auto"}, "epsilon"),
    ({"max_condition": -1.0}, "max_condition"), ({"kernal": "multiquadric"}, "kernal"),
])
def test_retarget_bad_parameters_are_refused_naming_the_key(values, key) -> None:
    with pytest.raises(ManifestError) as info:
        RetargetParams.from_mapping(values, file="serpent.yaml", key="parameters.retarget")
    assert info.value.key_path == f"parameters.retarget.{key}"


def test_parameter_defaults_are_todays() -> None:
    assert RigParams().to_dict() == {"k": 4, "falloff": "shepard", "lip_seam": True, "prune_below": 1e-4,
                                     "max_influences": None}
    assert RetargetParams().to_dict() == {"kernel": "multiquadric", "epsilon": None, "polynomial": True,
                                          "max_condition": 1e12}


# ---- typed artifacts: a wrong rig.npz is refused, naming the file ---------------------------


def _wrong_dtype_rig(tmp_path: Path) -> dict[str, Path]:
    vertices, faces = _grid()
    inputs = _write_inputs(tmp_path, vertices, faces, _pick_features(vertices, len(MOUTH13)), {})
    arrays, meta = load_npz(inputs["rig"] / "rig.npz")
    arrays["weights"] = arrays["weights"].astype(np.float64)          # float32 expected
    save_npz(inputs["rig"] / "rig.npz", meta, **arrays)
    return inputs


def _grid(n: int = 12) -> tuple[np.ndarray, np.ndarray]:
    g = np.linspace(-1.0, 1.0, n)
    x, y = np.meshgrid(g, g)
    verts = np.c_[x.ravel(), y.ravel(), 0.3 * (1.0 - x.ravel() ** 2)]
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1], ids[:-1, 1:], ids[1:, 1:], ids[1:, :-1]
    faces = np.concatenate([np.c_[a.ravel(), b.ravel(), c.ravel()], np.c_[a.ravel(), c.ravel(), d.ravel()]])
    return verts, faces


def test_retarget_refuses_a_rig_with_the_wrong_dtype(tmp_path: Path) -> None:
    inputs = _wrong_dtype_rig(tmp_path)
    with pytest.raises(ArtifactError) as info:
        retarget_stage.run_item(_ctx(inputs, tmp_path / "out"))
    assert info.value.file == str(inputs["rig"] / "rig.npz")
    assert "weights has dtype float64, expected float32" in str(info.value)
    assert list((tmp_path / "out").iterdir()) == []


def test_usd_rig_refuses_a_rig_with_the_wrong_dtype(tmp_path: Path) -> None:
    from stages import usd_rig

    inputs = _wrong_dtype_rig(tmp_path)
    out = tmp_path / "usd_rig"
    out.mkdir()
    ctx = ItemContext(item="usd_rig/test", stage="usd_rig", partition={"character": "test"},
                      params=usd_rig.Params(), inputs={"rig": inputs["rig"]}, out_dir=out)
    with pytest.raises(ArtifactError, match="weights has dtype float64") as info:
        usd_rig.run_item(ctx)
    assert info.value.file == str(inputs["rig"] / "rig.npz")
    assert list(out.iterdir()) == []


def test_retarget_refuses_a_clip_missing_an_array(tmp_path: Path) -> None:
    vertices, faces = _grid()
    inputs = _write_inputs(tmp_path, vertices, faces, _pick_features(vertices, len(MOUTH13)), {})
    arrays, meta = load_npz(inputs["clip"] / "S0001.npz")
    del arrays["neutral_face"]
    save_npz(inputs["clip"] / "S0001.npz", meta, **arrays)
    with pytest.raises(ArtifactError, match="array 'neutral_face' missing") as info:
        retarget_stage.run_item(_ctx(inputs, tmp_path / "out"))
    assert info.value.file == str(inputs["clip"] / "S0001.npz")
