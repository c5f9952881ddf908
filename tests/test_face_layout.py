"""Any marker set's face layout: canonical frame, role guesses and checks, the neutral frame.

Known answers: Table 1's template turned and moved arbitrarily must come back with its own roles;
the real OptiTrack ARENA take (looked at marker by marker, see pipeline/mocap/face_layout.py) must
give its lips, corners, chin and nose tip.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.mocap import face_layout, markerset
from pipeline.mocap.face_layout import canonical_frame, check_roles, guess_roles, neutral_points

ARENA = Path(__file__).resolve().parents[2] / "shared" / "data" / "c3d" / "arena-facial-sing-first-half.c3d"
needs_arena = pytest.mark.skipif(not ARENA.is_file(), reason=f"real ARENA take not found at {ARENA}")

LABELS = list(markerset.NEUTRAL_FACE_MM)
TABLE1 = np.array([markerset.NEUTRAL_FACE_MM[label] for label in LABELS])
HEAD = list(markerset.HEAD)
REQUIRED = {"NOSE_TIP", "LIP_UP_MID", "LIP_LO_MID", "MOUTH_CORNER_L", "MOUTH_CORNER_R", "CHIN"}

# what the ARENA take's markers are (their positions read one by one, the lower lip's motion)
ARENA_ROLES = {
    "section7-2": "NOSE_TIP", "section7-1": "NOSE_BRIDGE",
    "section10-1": "LIP_UP_L", "section10-2": "LIP_UP_MID", "section10-3": "LIP_UP_R",
    "section13-1": "LIP_LO_L", "section13-2": "LIP_LO_MID", "section13-3": "LIP_LO_R",
    "section11-1": "MOUTH_CORNER_L", "section12-1": "MOUTH_CORNER_R", "section14-2": "CHIN",
}


def _moved(seed: int, points: np.ndarray = TABLE1) -> tuple[np.ndarray, np.ndarray]:
    rotation = Rotation.random(random_state=seed).as_matrix()
    shift = np.random.default_rng(seed).normal(0.0, 800.0, 3)
    return points @ rotation.T + shift, rotation


@pytest.mark.parametrize("seed", range(6))
def test_table1_turned_and_moved_gives_back_its_own_roles(seed):
    points, rotation = _moved(seed)
    frame = canonical_frame(points, LABELS, HEAD)
    # the frame undoes the turn, up to how Table 1's own face plane leans (a few degrees)
    assert np.degrees(Rotation.from_matrix(frame.rotation @ rotation).magnitude()) < 6.0
    assert frame.flatness < face_layout.MAX_FLATNESS
    roles = guess_roles(frame.apply(points), LABELS, HEAD)
    assert REQUIRED <= set(roles.values())
    assert all(label == role for label, role in roles.items())
    assert not set(roles) & set(HEAD)
    assert check_roles(frame.apply(points), LABELS, roles) == []


def test_roles_do_not_depend_on_size_noise_or_order():
    rng = np.random.default_rng(3)
    points, _ = _moved(11, 1.3 * TABLE1 + rng.normal(0.0, 1.0, TABLE1.shape))
    order = rng.permutation(len(LABELS))
    labels = [LABELS[i] for i in order]
    frame = canonical_frame(points[order], labels, HEAD)
    roles = guess_roles(frame.apply(points[order]), labels, HEAD)
    assert REQUIRED <= set(roles.values())
    assert all(label == role for label, role in roles.items())


def test_unpacks_as_rotation_and_origin():
    points, _ = _moved(1)
    rotation, origin = canonical_frame(points, LABELS, HEAD)
    assert np.allclose(rotation @ rotation.T, np.eye(3)) and np.isclose(np.linalg.det(rotation), 1.0)
    assert np.allclose(face_layout.to_canonical(points, (rotation, origin)),
                       canonical_frame(points, LABELS, HEAD).apply(points))


def test_a_ball_of_markers_is_refused():
    k = np.arange(40) + 0.5  # evenly over a sphere (a Fibonacci lattice), the head above it
    z, phi = 1.0 - 2.0 * k / 40, np.pi * (1.0 + 5.0**0.5) * k
    ball = 80.0 * np.stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z], axis=1)
    points = np.vstack([ball, [[0.0, 150.0, 0.0], [30.0, 150.0, 0.0], [0.0, 150.0, 30.0]]])
    labels = [f"m{i}" for i in range(43)]
    with pytest.raises(ValueError, match="not laid out as a face"):
        canonical_frame(points, labels, labels[40:])


def test_head_markers_straight_behind_the_face_give_no_up():
    points = TABLE1.copy()
    face = [i for i, label in enumerate(LABELS) if label not in HEAD]
    centre = points[face].mean(axis=0)
    behind = np.array([[0, 0, -100], [1, 0, -100], [0, 1, -100], [1, 1, -100]])
    points[[LABELS.index(h) for h in HEAD]] = centre + behind
    with pytest.raises(ValueError, match="no up direction"):
        canonical_frame(points, LABELS, HEAD)


def test_without_a_measured_head_marker_it_is_refused():
    points = TABLE1.copy()
    points[[LABELS.index(h) for h in HEAD]] = np.nan
    with pytest.raises(ValueError, match="head marker"):
        canonical_frame(points, LABELS, HEAD)


def test_a_missing_midline_marker_leaves_the_lips_unassigned():
    points = TABLE1.copy()
    points[LABELS.index("CHIN")] = np.nan
    frame = canonical_frame(points, LABELS, HEAD)
    roles = guess_roles(frame.apply(points), LABELS, HEAD)
    assert roles == {"NOSE_TIP": "NOSE_TIP"}  # the lips and the chin are not clear without it


def test_a_fourth_midline_marker_below_the_nose_needs_the_motion():
    labels = [*LABELS, "PHILTRUM"]
    points = np.vstack([TABLE1, [[0.0, -40.0, 112.0]]])  # between the nose tip and the upper lip
    frame = canonical_frame(points, labels, HEAD)
    assert guess_roles(frame.apply(points), labels, HEAD) == {"NOSE_TIP": "NOSE_TIP"}
    # speech: the jaw carries the lower lip and the chin, the upper lip moves a little
    t = np.linspace(0.0, 2.0 * np.pi, 50)
    motion = np.repeat(points[None], len(t), axis=0)
    for label, amplitude in (("LIP_LO_MID", 6.0), ("CHIN", 7.0), ("LIP_UP_MID", 1.0)):
        motion[:, labels.index(label), 1] -= amplitude * (1 - np.cos(t))
    roles = guess_roles(frame.apply(points), labels, HEAD, motion=motion)
    assert {roles.get(x) for x in ("LIP_UP_MID", "LIP_LO_MID", "CHIN")} == {"LIP_UP_MID", "LIP_LO_MID", "CHIN"}
    assert "PHILTRUM" not in roles


# --------------------------------------------------------------------------------------------
# check_roles


def _identity() -> dict[str, str]:
    return {label: label for label in markerset.FACE}


def test_table1_roles_check():
    assert check_roles(TABLE1, LABELS, _identity()) == []


@pytest.mark.parametrize(("swap", "problem"), [
    (("LIP_UP_MID", "LIP_LO_MID"), "lower lip above the upper"),
    (("CHIN", "LIP_LO_MID"), "chin above the lips"),
    (("MOUTH_CORNER_L", "MOUTH_CORNER_R"), "left/right swapped"),
    (("MOUTH_CORNER_L", "PUFF_L"), "mouth corner not beside the lips"),
    (("MOUTH_CORNER_R", "LIP_UP_R"), "mouth corner not beside the lips"),
    (("NOSE_TIP", "LIP_UP_MID"), "nose tip below the lips"),
])
def test_check_roles_finds_swapped_roles(swap, problem):
    roles = _identity()
    a, b = swap
    roles[a], roles[b] = roles[b], roles[a]
    problems = check_roles(TABLE1, LABELS, roles)
    assert any(problem in p for p in problems), problems


def test_check_roles_finds_a_role_given_twice_and_unknown_names():
    roles = {**_identity(), "PUFF_L": "CHIN"}
    assert any("role CHIN is given twice" in p for p in check_roles(TABLE1, LABELS, roles))
    assert any("not a marker" in p for p in check_roles(TABLE1, LABELS, {"nose": "NOSE_TIP"}))
    assert any("not a Table 1 label" in p for p in check_roles(TABLE1, LABELS, {"CHIN": "JAW"}))


def test_one_sided_role_on_the_wrong_side():
    assert any("wrong side" in p for p in check_roles(TABLE1, LABELS, {"NOSE_TIP": "NOSE_TIP",
                                                                       "PUFF_R": "PUFF_L"}))


# --------------------------------------------------------------------------------------------
# template_frame


def test_template_frame_puts_a_turned_face_back_on_table1():
    points, _ = _moved(4)
    back = face_layout.template_frame(points, LABELS, _identity())
    assert np.allclose(back, TABLE1, atol=1e-6)


def test_template_frame_keeps_the_face_size():
    points, _ = _moved(5, 1.2 * TABLE1)
    back = face_layout.template_frame(points, LABELS, _identity())
    assert np.allclose(back, 1.2 * TABLE1, atol=1e-6)


# --------------------------------------------------------------------------------------------
# neutral_points and face_template


def _table1_take(n: int = 41, neutral: int = 17, seed: int = 2) -> np.ndarray:
    """A take of Table 1's face: the jaw opens and closes around the neutral frame while the
    head turns and moves; frame ``neutral`` is exactly the template (turned and moved)."""
    rng = np.random.default_rng(seed)
    change = np.zeros((len(LABELS), 3))
    change[[LABELS.index(x) for x in ("LIP_LO_MID", "CHIN", "LIP_LO_L", "LIP_LO_R")], 1] = -6.0
    sign = np.insert(rng.permutation(np.r_[1.0, -1.0].repeat(n // 2)) * rng.uniform(0.5, 1.0, n - 1),
                     neutral, 0.0)
    faces = TABLE1[None] + sign[:, None, None] * change[None]
    turns = Rotation.from_rotvec(rng.normal(0.0, 0.2, (n, 3))).as_matrix()
    return np.einsum("fij,fmj->fmi", turns, faces) + rng.normal(0.0, 50.0, (n, 1, 3))


def test_neutral_frame_is_the_one_nearest_the_median_head_stabilised_face():
    # the face opens in 20 frames and closes in 20, neutral in frame 17; the whole head turns
    # and moves in every frame, so only head stabilisation finds it; a marker nearly never seen.
    n = 41
    markers = _table1_take(n, 17)
    extra = np.full((n, 1, 3), np.nan)
    extra[3] = 0.0
    markers = np.concatenate([markers, extra], axis=1)
    head = [LABELS.index(h) for h in HEAD]
    assert face_layout.neutral_frame_index(markers, head=head) == 17
    assert np.allclose(neutral_points(markers, head=head), markers[17], equal_nan=True)
    assert face_layout.neutral_frame_index(markers) != 17  # without the head frame, the turns hide it
    assert np.allclose(neutral_points(markers, 5), markers[5], equal_nan=True)
    with pytest.raises(ValueError, match="frame"):
        neutral_points(markers, n)
    with pytest.raises(ValueError, match=r"\(F, M, 3\)"):
        neutral_points(markers[0])


def test_face_template_of_a_table1_take_is_table1():
    take = _table1_take()
    t = face_layout.face_template(take, LABELS, HEAD)
    assert t.frame == 17 and t.labels == tuple(markerset.FACE)
    assert np.allclose(t.points, TABLE1[len(HEAD):], atol=1e-6)
    assert all(label == role for label, role in t.roles.items()) and REQUIRED <= set(t.roles.values())
    assert set(t.guessed) == set(t.roles) and t.problems == ()


def test_face_template_keeps_declared_roles_and_needs_a_nose_tip():
    take = _table1_take()
    t = face_layout.face_template(take, LABELS, HEAD, frame=17, declared={"PUFF_L": "PUFF_L", "HEAD_FL": "CHIN"})
    assert t.roles["PUFF_L"] == "PUFF_L" and "PUFF_L" not in t.guessed
    assert "HEAD_FL" not in t.roles  # a head marker drives nothing, so it has no role here
    drive = [x for x in markerset.FACE if x not in ("CHIN", "LIP_LO_MID")]  # one midline marker under the nose
    with pytest.raises(ValueError, match="NOSE_TIP"):
        face_layout.face_template(take, LABELS, HEAD, drive=drive)
    take[17, LABELS.index("CHIN")] = np.nan
    with pytest.raises(ValueError, match=r"\['CHIN'\] are missing in the neutral frame 17"):
        face_layout.face_template(take, LABELS, HEAD, frame=17)


# --------------------------------------------------------------------------------------------
# the real ARENA take


@pytest.fixture(scope="module")
def arena():
    from pipeline.formats.c3d import read_c3d_isolated

    data = read_c3d_isolated(ARENA)
    labels = list(data.original_labels)
    head = [label for label in labels if label.startswith("root-")]
    return data.markers, labels, head


@needs_arena
def test_arena_canonical_frame_looks_along_minus_y_with_z_up(arena):
    markers, labels, head = arena
    index = [labels.index(h) for h in head]
    frame = canonical_frame(neutral_points(markers, head=index), labels, head)
    _left, up, forward = frame.rotation
    assert forward @ np.array([0.0, -1.0, 0.0]) > 0.9
    assert up @ np.array([0.0, 0.0, 1.0]) > 0.9
    assert frame.flatness < 0.5 and frame.lift > 30.0


@needs_arena
def test_arena_roles_are_guessed_and_the_lower_lip_moves_with_the_jaw(arena):
    markers, labels, head = arena
    index = [labels.index(h) for h in head]
    neutral = neutral_points(markers, head=index)
    frame = canonical_frame(neutral, labels, head)
    canonical = frame.apply(neutral)
    stable = face_layout.head_stabilised(markers, index)
    roles = guess_roles(canonical, labels, head, motion=stable)
    for label, role in ARENA_ROLES.items():
        assert roles.get(label) == role, (label, roles.get(label))
    assert "Unlabeled1" not in roles and not set(roles) & set(head)
    assert check_roles(canonical, labels, roles) == []
    # the evidence from the motion: swap the lips' motion and the lips are not trusted
    swapped = stable.copy()
    up, lo = labels.index("section10-2"), labels.index("section13-2")
    swapped[:, [up, lo]] = swapped[:, [lo, up]]
    assert "LIP_UP_MID" not in guess_roles(canonical, labels, head, motion=swapped).values()
