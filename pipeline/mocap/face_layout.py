"""Any marker set's face layout: the neutral face, its canonical frame, role guesses and checks.

Works on a neutral face ``points (M, 3)`` millimetres (NaN where a marker is missing) with
``labels`` (M exact strings) and ``head`` (the rigid head markers' labels), and on takes
``markers (F, M, 3)``. The canonical frame is the one of
:data:`pipeline.mocap.markerset.NEUTRAL_FACE_MM`: X to the actor's left, Y up, Z forward (out of
the face), millimetres. A role is a Table 1 label (:data:`pipeline.mocap.markerset.LABELS`).

1. :func:`neutral_points`: the neutral frame of a take (given, or the one nearest the median
   head-stabilised face);
2. :func:`canonical_frame`: forward from the face markers' thinnest spread (away from the head
   markers), up toward the head markers, the midline from the face's mirror symmetry;
3. :func:`guess_roles`: the midline (nose tip, lips, chin) from heights and forwardness, the
   other roles by matching Table 1 scaled to that midline, each only where the match is clear;
4. :func:`check_roles`: what is wrong with roles, guessed or declared;
5. :func:`template_frame`: the face turned onto Table 1 by its roles (what ``character init
   --corpus`` fits to a mesh);
6. :func:`face_template`: all of it on a take, the declared roles completed by guesses.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from pipeline.mocap import gapfill, markerset
from pipeline.mocap.headframe import head_poses, to_head

__all__ = [
    "MAX_FLATNESS",
    "FaceFrame",
    "FaceTemplate",
    "canonical_frame",
    "check_roles",
    "face_template",
    "guess_roles",
    "head_stabilised",
    "neutral_frame_index",
    "neutral_points",
    "template_frame",
    "to_canonical",
]

# The face's thinnest spread must be at most this share of the next one (the face is a shell):
# Table 1's template gives 0.79 (its ears and jaw ends wrap round the head), the ARENA take 0.43,
# markers evenly over a ball ~1.
MAX_FLATNESS = 0.9
# Matching Table 1 to a face: the largest distance (share of the nose-tip-to-chin distance) and
# the least ratio of the second-best to the best candidate, on both sides, for a clear match.
_MATCH_REACH = 0.2
_MATCH_MARGIN = 1.6
_DEPTH_WEIGHT = 0.4   # faces differ most in depth (markers nearer the ears, a flatter face)

# An eyelid marker and one just under the brow or on the cheekbone look alike in a neutral
# frame; eyelids are declared, never guessed.
_NOT_GUESSED = frozenset({"LID_UP_L", "LID_UP_R", "LID_LO_L", "LID_LO_R"})

_TABLE1 = markerset.NEUTRAL_FACE_MM
_MIDLINE = ("NOSE_TIP", "LIP_UP_MID", "LIP_LO_MID", "CHIN")


def _right_of(role: str) -> str:
    """``LID_LO_L`` -> ``LID_LO_R``: the word ``L`` of a left role swapped."""
    return "_".join("R" if word == "L" else word for word in role.split("_"))


_PAIRS = tuple((role, _right_of(role)) for role in markerset.FACE if "L" in role.split("_"))


@dataclass(frozen=True)
class FaceFrame:
    """File coordinates to the canonical frame: ``canonical = (points - origin) @ rotation.T``.

    Unpacks as ``rotation, origin = canonical_frame(...)``.

    Attributes
    ----------
    rotation : (3, 3) ndarray
        Rows: the actor's left, up and forward in file coordinates (a proper rotation).
    origin : (3,) ndarray
        On the face's mirror plane, at the face markers' centroid otherwise.
    flatness : float
        The face markers' thinnest spread over the next one (smaller: surer of forward).
    lift : float
        Angle in degrees between forward's opposite and the head markers' direction from the face
        (0: straight behind it, no up; 90: in the face's plane; larger: surer of up).
    symmetry_mm : float
        RMS distance of the mirrored face to the nearest face marker (smaller: surer of left).
    """

    rotation: np.ndarray
    origin: np.ndarray
    flatness: float
    lift: float
    symmetry_mm: float

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.rotation, self.origin))

    def apply(self, points: np.ndarray) -> np.ndarray:
        """``(..., 3)`` file coordinates into the canonical frame."""
        return to_canonical(points, self)


def to_canonical(points: np.ndarray, frame: FaceFrame | tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """``(..., 3)`` file coordinates into the canonical frame of ``frame`` (rotation, origin)."""
    rotation, origin = frame
    return (np.asarray(points, float) - origin) @ np.asarray(rotation).T


# --------------------------------------------------------------------------------------------
# The neutral face


def neutral_frame_index(markers: np.ndarray, *, head: Sequence[int] = ()) -> int:
    """The frame whose markers are all measured and nearest the median face.

    Parameters
    ----------
    markers : (F, M, 3) ndarray
        NaN where missing.
    head : sequence of int
        Head marker indices: with 3 or more the face is head-stabilised before the median.

    Returns
    -------
    int
        Among the frames measuring every marker that is measured in at least half the frames
        (a marker that is almost always missing does not rule out every frame), the one of least
        RMS distance to the median face.

    Raises
    ------
    ValueError
        ``markers`` is not (F, M, 3) or has no frame measuring those markers.
    """
    x = _check_markers(markers)
    stable = head_stabilised(x, head)
    ok = np.isfinite(stable).all(axis=2)
    usual = ok.mean(axis=0) >= 0.5
    complete = ok[:, usual].all(axis=1)
    if not usual.any() or not complete.any():
        raise ValueError("`markers` has no frame in which every usually measured marker is measured")
    median = np.nanmedian(stable[:, usual], axis=0)
    d = np.sqrt(np.mean(np.sum((stable[:, usual] - median) ** 2, axis=2), axis=1))
    d[~complete] = np.inf
    return int(np.argmin(d))


def neutral_points(markers: np.ndarray, frame: int | None = None, *, head: Sequence[int] = ()) -> np.ndarray:
    """The neutral face ``(M, 3)`` in file coordinates: frame ``frame``, else the one nearest the
    median face (:func:`neutral_frame_index`, head-stabilised by ``head`` indices).

    Raises
    ------
    ValueError
        Bad shape, or ``frame`` outside the take.
    """
    x = _check_markers(markers)
    if frame is None:
        frame = neutral_frame_index(x, head=head)
    if not 0 <= frame < x.shape[0]:
        raise ValueError(f"`frame` must be in [0, {x.shape[0]}), got {frame}")
    return x[frame].copy()


def _check_markers(markers: np.ndarray) -> np.ndarray:
    x = np.asarray(markers, dtype=float)
    if x.ndim != 3 or x.shape[2] != 3 or x.shape[0] == 0:
        raise ValueError(f"`markers` must be (F, M, 3) with F > 0, got shape {x.shape}")
    return x


def head_stabilised(markers: np.ndarray, head: Sequence[int]) -> np.ndarray:
    """``(F, M, 3)`` markers in the head frame of the ``head`` indices' mean rigid shape
    (:func:`pipeline.mocap.headframe.head_poses`); as given with fewer than 3 head markers or no
    frame measuring them all. Frames without a head pose are NaN."""
    x = _check_markers(markers)
    if len(head) < 3:
        return x
    reference = gapfill.rigid_reference(x[:, list(head)])
    if reference is None:
        return x
    pose, _ = head_poses(x, head, reference)
    return to_head(x, pose)


# --------------------------------------------------------------------------------------------
# The canonical frame


def canonical_frame(
    points: np.ndarray, labels: Sequence[str], head: Sequence[str], *, max_flatness: float = MAX_FLATNESS
) -> FaceFrame:
    """The rotation and origin taking a neutral face's file coordinates to the template frame.

    Forward is the face markers' thinnest spread (principal axis of least variance), signed away
    from the head markers; up is the head markers' direction from the face, across forward; left
    is ``up x forward``. The lateral axis is then refined to the face's mirror plane (each
    marker paired with the nearest marker to its mirror image, a few rounds), which also puts
    the origin on the midline.

    Parameters
    ----------
    points : (M, 3) ndarray
        The neutral face, file coordinates, mm (NaN rows ignored).
    labels : sequence of M str
    head : sequence of str
        Head marker labels (at least one present: they give forward's sign and up).
    max_flatness : float
        Refuse a face whose thinnest spread is more than this share of the middle one.

    Returns
    -------
    FaceFrame
        ``rotation, origin`` (unpacks as a pair) and how sure each axis is.

    Raises
    ------
    ValueError
        Shapes disagree; fewer than 6 face markers or no head marker measured; the face is not
        flat enough for a forward axis; the head markers lie in the face's plane (no up).
    """
    p, face, head_idx = _split(points, labels, head)
    f = p[face]
    if len(f) < 6:
        raise ValueError(f"canonical_frame needs at least 6 measured face markers, got {len(f)}")
    if not head_idx:
        raise ValueError("canonical_frame needs a measured head marker (for forward's sign and up); "
                         f"none of `head` {list(head)} is measured")
    centre = f.mean(axis=0)
    evals, evecs = np.linalg.eigh(np.cov((f - centre).T))
    spreads = np.sqrt(np.maximum(evals, 0.0))
    flatness = float(spreads[0] / spreads[1]) if spreads[1] > 0 else 1.0
    if flatness > max_flatness:
        raise ValueError(f"the face markers are not laid out as a face: their thinnest spread is "
                         f"{flatness:.2f} of the next ({spreads.round(1).tolist()} mm), over {max_flatness}; "
                         "no forward axis")
    forward = evecs[:, 0]
    to_head_dir = p[head_idx].mean(axis=0) - centre
    depth = float(to_head_dir @ forward)
    if depth > 0:
        forward = -forward
    up = to_head_dir - (to_head_dir @ forward) * forward
    lift = float(np.degrees(np.arctan2(np.linalg.norm(up), abs(depth))))
    if np.linalg.norm(up) < 0.25 * spreads[1]:
        raise ValueError(f"the head markers are straight behind the face ({np.linalg.norm(up):.1f} mm off its "
                         "axis): no up direction")
    up /= np.linalg.norm(up)
    rotation = np.stack([np.cross(up, forward), up, forward])
    rotation, origin, symmetry = _mirror_refine(f, rotation, centre)
    return FaceFrame(rotation=rotation, origin=origin, flatness=flatness, lift=lift, symmetry_mm=symmetry)


def _split(points: np.ndarray, labels: Sequence[str], head: Sequence[str]) -> tuple[np.ndarray, list[int], list[int]]:
    """Points, then indices of the measured face and head markers."""
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"`points` must be (M, 3), got shape {p.shape}")
    if len(labels) != len(p):
        raise ValueError(f"`labels` must have one label per point ({len(p)}), got {len(labels)}")
    heads = set(head)
    ok = np.isfinite(p).all(axis=1)
    face = [i for i, label in enumerate(labels) if ok[i] and label not in heads]
    head_idx = [i for i, label in enumerate(labels) if ok[i] and label in heads]
    return p, face, head_idx


def _mirror_refine(face: np.ndarray, rotation: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Turn the lateral axis to the face's mirror plane; keep forward as close as it was."""
    rot, origin = rotation.copy(), centre.copy()
    tree = cKDTree(face)

    def residual(r: np.ndarray, o: np.ndarray) -> tuple[float, np.ndarray]:
        local = (face - o) @ r.T
        mirrored = local * np.array([-1.0, 1.0, 1.0])
        d, j = tree.query(mirrored @ r + o)
        return float(np.sqrt(np.mean(d**2))), j

    best, pair = residual(rot, origin)
    for _ in range(8):
        diff = face - face[pair]
        mid = 0.5 * (face + face[pair])
        lateral = np.linalg.eigh(diff.T @ diff)[1][:, -1]
        if lateral @ rot[0] < 0:
            lateral = -lateral
        if lateral @ rot[0] < np.cos(np.radians(25.0)):
            break  # a different plane altogether: not a refinement
        forward = rot[2] - (rot[2] @ lateral) * lateral
        forward /= np.linalg.norm(forward)
        new = np.stack([lateral, np.cross(forward, lateral), forward])
        new_origin = centre + (float((mid - centre).mean(axis=0) @ lateral)) * lateral
        score, new_pair = residual(new, new_origin)
        if score >= best - 1e-6:
            break
        rot, origin, best, pair = new, new_origin, score, new_pair
    return rot, origin, best


# --------------------------------------------------------------------------------------------
# Roles


def guess_roles(
    canonical_points: np.ndarray,
    labels: Sequence[str],
    head: Sequence[str],
    *,
    motion: np.ndarray | None = None,
) -> dict[str, str]:
    """Guess each face marker's Table 1 role from the neutral face in the canonical frame.

    The midline (markers within 6 % of the face's width of the mirror plane) gives the nose tip
    (its most forward marker, given when at least two midline markers are below it) and, when
    exactly three are below it, the chin (the lowest) and the lower and upper lip midpoints (the
    next two up; with more than three, only when ``motion`` confirms the lowest three). Table 1's
    template, scaled and moved onto that nose tip and chin, then gives the other roles: each face
    marker and each role are paired by least total distance (depth weighted less, costs made
    mirror-symmetric), and a pair is kept only when it is within reach (20 % of the nose-to-chin
    distance), clearly better than the next candidate on both sides, and, for a left/right role,
    matched by the marker's mirror partner on the other side. Eyelids are never guessed (a lid
    marker and one under the brow or on the cheekbone look alike in a neutral frame). The result
    is checked (:func:`check_roles`): when the lips or chin fail, only the nose tip is given, and a
    matched role a check names is dropped.

    Parameters
    ----------
    canonical_points : (M, 3) ndarray
        Neutral face in the canonical frame (:func:`canonical_frame`), mm; NaN rows ignored.
    labels : sequence of M str
    head : sequence of str
        Head marker labels (never given a role here).
    motion : (F, M, 3) ndarray, optional
        Head-stabilised markers of a take with speech, in any frame: the lower lip must move
        more than the upper relative to the nose tip (it moves with the jaw), else the lips are
        left unassigned.

    Returns
    -------
    dict
        label -> role, only for the markers whose role is clear.

    Raises
    ------
    ValueError
        Shapes disagree.
    """
    p, face, _ = _split(canonical_points, labels, head)
    if motion is not None:
        motion = np.asarray(motion, dtype=float)
        if motion.ndim != 3 or motion.shape[1:] != p.shape:
            raise ValueError(f"`motion` must be (F, {len(p)}, 3), got shape {motion.shape}")
    if len(face) < 4:
        return {}
    f = p[face]
    width = float(np.ptp(f[:, 0]))
    mid = [face[k] for k in np.flatnonzero(np.abs(f[:, 0]) < 0.06 * width)]
    if not mid:
        return {}
    nose = max(mid, key=lambda i: p[i, 2])
    below = sorted((i for i in mid if p[i, 1] < p[nose, 1]), key=lambda i: p[i, 1])
    if len(below) < 2:
        return {}
    only_nose = {labels[nose]: "NOSE_TIP"}
    # three midline markers below the nose tip are lower lip, upper lip and chin; with more (a
    # philtrum, a second chin marker) which three is not clear from the layout: the motion decides
    if len(below) < 3 or (len(below) > 3 and motion is None):
        return only_nose
    chin, lower, upper = below[0], below[1], below[2]
    roles = {**only_nose, labels[upper]: "LIP_UP_MID", labels[lower]: "LIP_LO_MID", labels[chin]: "CHIN"}
    if check_roles(p, labels, roles):
        return only_nose
    if motion is not None and _travel(motion, lower, nose) <= _travel(motion, upper, nose):
        roles = only_nose
    else:
        roles.update(_match_table1(p, labels, [i for i in face if labels[i] not in roles], nose, chin))
    problems = check_roles(p, labels, roles)
    if problems:  # drop the matched roles a check names; the midline passed on its own
        named = {label for label, role in roles.items() if role not in _MIDLINE and any(
            f"{role} ({label!r})" in msg for msg in problems)}
        roles = {label: role for label, role in roles.items() if label not in named}
    return roles


def _travel(motion: np.ndarray, i: int, fixed: int) -> float:
    """RMS distance of marker ``i`` from its median position relative to marker ``fixed`` (what
    is left of the head's motion cancels)."""
    x = motion[:, i] - motion[:, fixed]
    x = x[np.isfinite(x).all(axis=1)]
    return float(np.sqrt(np.mean(np.sum((x - np.median(x, axis=0)) ** 2, axis=1)))) if len(x) else 0.0


def _match_table1(p: np.ndarray, labels: Sequence[str], free: list[int], nose: int, chin: int) -> dict[str, str]:
    """The other roles by Table 1's template scaled onto the nose tip and the chin.

    Costs are made mirror-symmetric (a marker's cost for a left role is averaged with its mirror
    partner's for the right one), and a left/right role is kept only when its partner got the
    other side's: a face's left and right are laid out alike, so one side alone is no evidence."""
    if not free:
        return {}
    t_nose, t_chin = np.array(_TABLE1["NOSE_TIP"]), np.array(_TABLE1["CHIN"])
    scale = float(np.linalg.norm(p[chin] - p[nose]) / np.linalg.norm(t_chin - t_nose))
    candidates = [r for r in markerset.FACE if r not in _MIDLINE and r not in _NOT_GUESSED]
    template = p[nose] + scale * (np.array([_TABLE1[r] for r in candidates]) - t_nose)
    weight = np.array([1.0, 1.0, _DEPTH_WEIGHT])
    cost = np.linalg.norm((p[free][:, None, :] - template[None, :, :]) * weight, axis=2)  # (free, roles)
    reach = _MATCH_REACH * scale * float(np.linalg.norm(t_chin - t_nose))
    partner = _mirror_partners(p[free], 0.5 * reach)
    mirror_role = np.array([candidates.index(_mirror_role(r)) for r in candidates])
    sym = cost.copy()
    has = partner >= 0
    sym[has] = 0.5 * (cost[has] + cost[partner[has]][:, mirror_role])
    rows, cols = linear_sum_assignment(sym)
    chosen = dict(zip(rows.tolist(), cols.tolist(), strict=True))
    out = {}
    for r, c in chosen.items():
        best = sym[r, c]
        other_role = np.delete(sym[r], c).min(initial=np.inf)
        other_point = np.delete(sym[:, c], r).min(initial=np.inf)
        if not (best < reach and other_role > _MATCH_MARGIN * best and other_point > _MATCH_MARGIN * best):
            continue
        if mirror_role[c] != c and (partner[r] < 0 or chosen.get(int(partner[r])) != mirror_role[c]):
            continue
        out[labels[free[r]]] = candidates[c]
    return out


def _mirror_role(role: str) -> str:
    for left, right in _PAIRS:
        if role in (left, right):
            return right if role == left else left
    return role


def _mirror_partners(points: np.ndarray, reach: float) -> np.ndarray:
    """``(N,)`` index of each point's mirror partner across X = 0 (mutual nearest, within
    ``reach``), itself on the midline, -1 without one."""
    mirrored = points * np.array([-1.0, 1.0, 1.0])
    d, j = cKDTree(points).query(mirrored)
    partner = np.where(d < reach, j, -1)
    mutual = partner[np.where(partner >= 0, partner, 0)] == np.arange(len(points))
    return np.where((partner >= 0) & mutual, partner, -1)


def check_roles(canonical_points: np.ndarray, labels: Sequence[str], roles: Mapping[str, str]) -> list[str]:
    """What is wrong with a face's roles (guessed or declared), in the canonical frame.

    Checks: every label is a marker and every role a Table 1 label, no role given twice, the
    upper lip above the lower, the chin below the lips, the nose tip above the lips, each
    left/right pair on its sides (left at larger X), the mouth corners at the lips' height and
    beside them.

    Parameters
    ----------
    canonical_points : (M, 3) ndarray
    labels : sequence of M str
    roles : mapping
        label -> role.

    Returns
    -------
    list of str
        One line per problem, naming the labels and roles; empty when none is found.
    """
    p = np.asarray(canonical_points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(labels) != len(p):
        raise ValueError(f"`canonical_points` must be ({len(labels)}, 3) for the labels given, got {p.shape}")
    index = {label: i for i, label in enumerate(labels)}
    problems: list[str] = []
    by_role: dict[str, str] = {}
    for label, role in roles.items():
        if label not in index:
            problems.append(f"{label!r} (role {role}) is not a marker of the face")
        elif role not in _TABLE1:
            problems.append(f"{label!r} has role {role!r}, which is not a Table 1 label")
        elif role in by_role:
            problems.append(f"role {role} is given twice: {by_role[role]!r} and {label!r}")
        else:
            by_role[role] = label
    at = {role: p[index[label]] for role, label in by_role.items() if np.isfinite(p[index[label]]).all()}

    def name(role: str) -> str:
        return f"{role} ({by_role[role]!r})"

    def above(hi: str, lo: str, what: str) -> None:
        if hi in at and lo in at and at[hi][1] <= at[lo][1]:
            problems.append(f"{what}: {name(lo)} is not below {name(hi)}")

    above("LIP_UP_MID", "LIP_LO_MID", "lower lip above the upper")
    for lip in ("LIP_LO_MID", "LIP_UP_MID"):
        above(lip, "CHIN", "chin above the lips")
        above("NOSE_TIP", lip, "nose tip below the lips")
    mids = [at[r][0] for r in _MIDLINE if r in at]
    midline = float(np.median(mids)) if mids else 0.0
    for left, right in _PAIRS:
        if left in at and right in at and at[left][0] <= at[right][0]:
            problems.append(f"left/right swapped: {name(left)} is not to the actor's left of {name(right)}")
        for role, sign in ((left, 1.0), (right, -1.0)):
            if role in at and sign * (at[role][0] - midline) <= 0 and (left not in at or right not in at):
                problems.append(f"{name(role)} is on the wrong side of the midline")
    if "LIP_UP_MID" in at and "LIP_LO_MID" in at:
        top, bottom = at["LIP_UP_MID"][1], at["LIP_LO_MID"][1]
        gap = max(top - bottom, 1.0)
        lip_x = max((abs(at[r][0] - midline) for r in ("LIP_UP_L", "LIP_UP_R", "LIP_LO_L", "LIP_LO_R") if r in at),
                    default=0.0)
        for corner in ("MOUTH_CORNER_L", "MOUTH_CORNER_R"):
            if corner not in at:
                continue
            c = at[corner]
            if not bottom - 0.5 * gap <= c[1] <= top + 0.5 * gap:
                problems.append(f"mouth corner not beside the lips: {name(corner)} is not at the lips' height")
            elif abs(c[0] - midline) <= max(lip_x, 0.5 * gap):
                problems.append(f"mouth corner not beside the lips: {name(corner)} is not outside the lips")
    return problems


def template_frame(points: np.ndarray, labels: Sequence[str], roles: Mapping[str, str]) -> np.ndarray:
    """The face turned and moved onto Table 1's template by its roles, mm (not scaled).

    The rotation is the best fit (least squares, :meth:`scipy.spatial.transform.Rotation.align_vectors`)
    of the roles' markers about their centroid onto Table 1's same roles, each side scaled to a
    common size first; the translation puts the centroids together. Markers without a role
    follow rigidly.

    Parameters
    ----------
    points : (M, 3) ndarray
        The face in any frame (the canonical frame is a good start), mm.
    labels : sequence of M str
    roles : mapping
        label -> role; at least 3 measured, not on one line.

    Returns
    -------
    (M, 3) ndarray

    Raises
    ------
    ValueError
        Fewer than 3 measured markers with a Table 1 role.
    """
    p = np.asarray(points, dtype=float)
    pairs = [(i, _TABLE1[roles[label]]) for i, label in enumerate(labels)
             if roles.get(label) in _TABLE1 and np.isfinite(p[i]).all()]
    if len(pairs) < 3:
        raise ValueError(f"template_frame needs at least 3 measured markers with a Table 1 role, got {len(pairs)}")
    src = p[[i for i, _ in pairs]]
    dst = np.array([t for _, t in pairs], dtype=float)
    src_c, dst_c = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - src_c, dst - dst_c
    a_size, b_size = np.sqrt((a**2).sum(axis=1).mean()), np.sqrt((b**2).sum(axis=1).mean())
    rotation, _ = Rotation.align_vectors(b / b_size, a / a_size)
    size = a_size / b_size
    return rotation.apply(p - src_c) + dst_c * size


# --------------------------------------------------------------------------------------------
# All of it, on a take


@dataclass(frozen=True)
class FaceTemplate:
    """A marker set's neutral face from a take, with roles (:func:`face_template`).

    Attributes
    ----------
    labels : tuple of K str
        The driving labels, in the order given.
    points : (K, 3) ndarray
        Their neutral positions in Table 1's template frame, mm (:func:`template_frame`).
    roles : dict
        label -> role: the declared ones, then the guesses for the other labels.
    guessed : tuple of str
        The labels whose role was guessed.
    problems : tuple of str
        :func:`check_roles` on ``roles`` (empty when none is found).
    frame : int
        The neutral frame.
    face_frame : FaceFrame
        File coordinates to the canonical frame, and how sure each axis is.
    """

    labels: tuple[str, ...]
    points: np.ndarray
    roles: dict[str, str]
    guessed: tuple[str, ...]
    problems: tuple[str, ...]
    frame: int
    face_frame: FaceFrame


def face_template(
    markers: np.ndarray,
    labels: Sequence[str],
    head: Sequence[str],
    *,
    drive: Sequence[str] | None = None,
    frame: int | None = None,
    declared: Mapping[str, str] | None = None,
) -> FaceTemplate:
    """A take's neutral face in Table 1's frame, its declared roles completed by guesses.

    The neutral frame (``frame``, else :func:`neutral_frame_index` on the head-stabilised take),
    its canonical frame from the head and driving markers (:func:`canonical_frame`), guesses
    (:func:`guess_roles`, the take's head-stabilised motion as evidence) for the driving labels
    ``declared`` does not name and for roles it does not give, the check of them all
    (:func:`check_roles`), and the face turned onto Table 1 by its roles (:func:`template_frame`).

    Parameters
    ----------
    markers : (F, M, 3) ndarray
        The take, mm, NaN where missing.
    labels : sequence of M str
    head : sequence of str
        Rigid head labels (at least 3 for head stabilisation, 1 for the frame).
    drive : sequence of str, optional
        The face's driving labels (default: every label not in ``head``).
    frame : int, optional
    declared : mapping, optional
        label -> role, as the marker set declares them.

    Raises
    ------
    ValueError
        Bad shapes or labels; a driving marker missing in the neutral frame; the face not laid
        out as a face (:func:`canonical_frame`); no marker of role NOSE_TIP.
    """
    x = _check_markers(markers)
    if x.shape[1] != len(labels):
        raise ValueError(f"`markers` has {x.shape[1]} markers but `labels` {len(labels)}")
    drive = [label for label in labels if label not in set(head)] if drive is None else list(drive)
    unknown = [label for label in [*head, *drive] if label not in labels]
    if unknown:
        raise ValueError(f"labels {unknown} of `head` or `drive` are not in `labels`")
    names = [*head, *drive]   # no ignored marker is part of the face's frame or roles
    take = x[:, [list(labels).index(label) for label in names]]
    head_idx = list(range(len(head)))
    if frame is None:
        frame = neutral_frame_index(take, head=head_idx)
    points = neutral_points(take, frame)
    lost = [label for label in drive if not np.isfinite(points[names.index(label)]).all()]
    if lost:
        raise ValueError(f"driving markers {lost} are missing in the neutral frame {frame}; choose another")
    face = canonical_frame(points, names, head)
    canonical = face.apply(points)
    declared = {label: role for label, role in (declared or {}).items() if label in drive}
    taken = set(declared.values())
    guesses = guess_roles(canonical, names, head, motion=head_stabilised(take, head_idx))
    guessed = {label: role for label, role in guesses.items() if label not in declared and role not in taken}
    roles = {**declared, **guessed}
    if "NOSE_TIP" not in roles.values():
        raise ValueError(f"no marker of role NOSE_TIP in the neutral face (frame {frame}): declare it")
    return FaceTemplate(
        labels=tuple(drive),
        points=template_frame(canonical[len(head):], drive, roles),
        roles={label: roles[label] for label in drive if label in roles},
        guessed=tuple(label for label in drive if label in guessed),
        problems=tuple(check_roles(canonical, names, roles)),
        frame=int(frame),
        face_frame=face,
    )
