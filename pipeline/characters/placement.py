"""Placing the actor's face on any mesh: facing and up estimates, template fit, snapping, units.

Shapes: ``vertices (V, 3)`` float, ``faces (T, 3)`` int, template ``points (K, 3)`` and
``directions (K, 3)`` in mesh coordinates (one row per template marker: the 33 face markers of
:data:`pipeline.mocap.markerset.FACE`, or a marker set's driving markers), ray hits
``locations (H, 3)`` with ``ray (H,)``.

The surface queries (closest points, ray casts) are done by :mod:`pipeline.formats.mesh`; the
functions here take their results as arrays. :func:`pipeline.characters.manifest.init_character`
puts the steps together:

1. :func:`estimate_orientation` (facing and up, when the up is not given) or
   :func:`estimate_facing` (the facing, for a given up), and :func:`fit_template`: the neutral face
   template (Table 1's, or a corpus's own in the same frame) turned to the mesh's axes, scaled to
   its width, its nose tip on the mesh's;
2. rays cast inwards onto each template marker, :func:`choose_hits` keeps the outermost hit;
3. :func:`assign_vertices` gives each marker its own nearest vertex, named by
   :func:`feature_point_names`;
4. :func:`guess_units` for the manifest (no camera: the render frames the head from the feature
   points, :func:`pipeline.rendering.camera.rig_camera`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from pipeline.characters.model import AXES, FACINGS
from pipeline.mocap import markerset

__all__ = [
    "CHIN_DROP_MAX",
    "ELONGATION_MAX",
    "EYE_BAND_MIN",
    "FACING_CONFIDENCE",
    "FLAT_RATIO",
    "MIN_FACES",
    "MIN_VERTICES",
    "ORIENTATION_CONFIDENCE",
    "UP_AXES",
    "FacingEstimate",
    "OrientationEstimate",
    "TemplateFit",
    "assign_vertices",
    "check_axes",
    "choose_hits",
    "estimate_facing",
    "estimate_orientation",
    "feature_point_names",
    "fit_measures",
    "fit_problems",
    "fit_template",
    "guess_facing",
    "guess_units",
    "mesh_components",
    "mesh_problems",
    "nearest_corner",
    "placement_problems",
    "template_size_ratio",
    "up_vector",
]

NEUTRAL_FACE_MM = markerset.NEUTRAL_FACE_MM   # the actor's neutral face (pipeline/mocap/markerset.py)
# Table 1's head centre (between the ears, 20 mm forward) from its nose tip, mm
_TABLE1_HEAD_CENTRE_MM = np.array([0.0, 0.0, 20.0]) - np.array(NEUTRAL_FACE_MM["NOSE_TIP"])
UP_AXES = frozenset({"+Y", "+Z"})
FACING_CONFIDENCE = 0.25  # below it, init asks for --facing (estimate_facing's confidence, 0..1)
ORIENTATION_CONFIDENCE = 0.25  # below it, init asks for --facing and --up (estimate_orientation's, 0..1)
FLAT_RATIO = 1e-3  # an extent below this fraction of the largest is none (a flat mesh)
MIN_FACES = 100  # fewer triangles cannot carry 33 feature points on their own vertices
MIN_VERTICES = 50  # distinct positions the triangles use: a feature point each, and skin between
_ESTIMATE_VERTICES = 4000
_UNITS = (("mm", 0.001), ("cm", 0.01), ("dm", 0.1), ("m", 1.0))


@dataclass(frozen=True)
class TemplateFit:
    """A neutral face template fitted to a mesh (see :func:`fit_template`)."""

    facing: str               # axis the face looks along
    up: str                   # up axis
    basis: np.ndarray         # (3, 3) rows: template X (left), Y (up), Z (forward) in mesh axes
    centre: np.ndarray        # (3,) mesh vertex centroid: the origin of the fit's local frame
    anchor: np.ndarray        # (3,) local position of the template's nose tip
    scale: float              # mesh units per mm of the template
    width: float              # head width at the nose tip's height, mesh units
    points: np.ndarray        # (K, 3) template markers in mesh coordinates
    directions: np.ndarray    # (K, 3) unit outward directions in mesh coordinates
    labels: tuple[str, ...] = markerset.FACE   # (K,) the template's labels, in the order of points
    head_offset: np.ndarray = field(default_factory=lambda: _TABLE1_HEAD_CENTRE_MM.copy())
    # (3,) the head's centre from the nose tip, template mm (where the rays start from, the camera looks)

    @property
    def reach(self) -> float:
        """How far outside the template point a ray starts (half the head width)."""
        return 0.5 * self.width

    @property
    def head_centre(self) -> np.ndarray:
        """(3,) the template head's centre in mesh coordinates (where the camera looks)."""
        return self.centre + (self.anchor + self.scale * self.head_offset) @ self.basis


def check_axes(facing: str | None, up: str, *, ups: frozenset[str] = UP_AXES) -> None:
    """Raise ValueError unless ``facing`` (or None) is an axis of :data:`FACINGS`, ``up`` one of
    ``ups`` (the manifest's :data:`UP_AXES`; :data:`FACINGS` where any axis may be up, as in the
    orientation estimate) and ``facing`` lies across it."""
    if facing is not None and facing not in FACINGS:
        raise ValueError(f"`facing` must be one of {sorted(FACINGS)} or None, got {facing!r}")
    if up not in ups:
        raise ValueError(f"`up` must be one of {sorted(ups)}"
                         + (" (the USD up axes a manifest's up_axis names)" if ups == UP_AXES else "")
                         + f", got {up!r}")
    if facing is not None and facing[1] == up[1]:
        raise ValueError(f"`facing` {facing!r} must be across `up` {up!r}")


def up_vector(up: str) -> np.ndarray:
    """``(3,)`` the unit vector of an axis of :data:`FACINGS`."""
    return np.asarray(AXES[up], float)


@dataclass(frozen=True)
class FacingEstimate:
    """Where a mesh's face looks, with how sure the estimate is (see :func:`estimate_facing`)."""

    facing: str                                   # the best candidate
    confidence: float                             # 0 (a guess) .. 1 (certain); refuse below FACING_CONFIDENCE
    ranking: tuple[tuple[str, float], ...]        # every candidate across up with its score, best first
    cues: dict[str, float] = field(default_factory=dict)  # the margins the confidence is made of

    @property
    def runner_up(self) -> str:
        """The second best candidate (what to try when the best is wrong)."""
        return self.ranking[1][0]

    @property
    def confident(self) -> bool:
        """Whether the estimate is sure enough to place the face without asking."""
        return self.confidence >= FACING_CONFIDENCE


def estimate_facing(vertices: np.ndarray, faces: np.ndarray, up: str = "+Y") -> FacingEstimate:
    """Estimate the axis a head looks along, of the four across ``up``, with a confidence.

    An open surface (a face mask: area-weighted normals that do not cancel) looks along its mean
    normal; the confidence is how much more the best axis has of it than the next. A closed mesh:

    1. the lateral axis is the one the mesh is mirror-symmetric across (median distance of the
       mirrored vertices to the mesh); its margin ``symmetry = 1 - best / other``;
    2. of the two ways along the remaining axis, the face is where the features are, by three
       cues each a margin in [-1, 1] (positive: the face looks that way): ``profile``, the
       concavity of the upper mid-sagittal profile (between nose, lips and chin); ``hollows``,
       how deep inside the convex hull the front half's mid band lies (eye sockets, the mouth);
       ``nose``, how far the forward tip of the upper half stands out of the surface a fifth of
       the head's width beside it (a nose, snout or beak, not the round back of a skull).
       Their mean is ``sign``.

    The confidence is ``min(symmetry, |sign|)``. Measured on the shared and shipped meshes
    (tests/test_placement.py): every shipped head is above :data:`FACING_CONFIDENCE` and right;
    the real third-party meshes whose cues disagree (a bust with sculpted hair, horns on the back
    of a goat) come out below it, with the right facing among the two best.
    :func:`estimate_orientation` estimates the up axis too.

    Parameters
    ----------
    vertices : (V, 3) ndarray
    faces : (T, 3) int ndarray
    up : str
        The up axis, any of :data:`FACINGS`.

    Returns
    -------
    FacingEstimate
    """
    check_axes(None, up, ups=FACINGS)
    return _Shape.of(vertices, faces).facing_estimate(up)


def guess_facing(vertices: np.ndarray, faces: np.ndarray, up: np.ndarray | str) -> str:
    """The best facing of :func:`estimate_facing` (``up`` an axis name or its unit vector)."""
    if not isinstance(up, str):
        up = next(k for k, a in AXES.items() if np.allclose(a, up))
    return estimate_facing(vertices, faces, up).facing


@dataclass(frozen=True)
class OrientationEstimate:
    """Where a mesh's face looks and which way is up, with how sure (see :func:`estimate_orientation`)."""

    facing: str                                        # the best (facing, up) pair
    up: str
    confidence: float                                  # 0 .. 1; refuse below ORIENTATION_CONFIDENCE
    ranking: tuple[tuple[str, str, float], ...]        # every (facing, up, score), best first
    cues: dict[str, float] = field(default_factory=dict)  # the margins the confidence is made of
    facings: Mapping[str, FacingEstimate] = field(default_factory=dict)  # up -> estimate_facing's (facing not given)

    @property
    def runner_up(self) -> tuple[str, str]:
        """The second best ``(facing, up)`` (what to try when the best is wrong)."""
        return self.ranking[1][0], self.ranking[1][1]

    @property
    def confident(self) -> bool:
        """Whether the estimate is sure enough to place the face without asking."""
        return self.confidence >= ORIENTATION_CONFIDENCE


def estimate_orientation(vertices: np.ndarray, faces: np.ndarray, *, facing: str | None = None
                         ) -> OrientationEstimate:
    """Estimate the facing and the up axis of a head together, over the 24 axis-aligned pairs.

    Each pair ``(facing, up)`` (``facing`` across ``up``) scores the facing cues of
    :func:`estimate_facing`: the mirror symmetry across ``up x facing`` and the feature ``sign``,
    here the mean of the signs taken with ``up`` and with its opposite, so that they choose the
    facing axis and its way but say nothing of which way is up (a snout below the middle of the
    head stands out more with the head upside down); plus the up cue ``boundary`` (weight
    :data:`_W_BOUNDARY`), where the mesh is open: a slit (a hole of little area for its rim: a
    mouth) lies on the front and low, more front than low: its centre's offset from the box
    centre along ``facing`` twice, minus that along ``up``, per box extent (a mouth as much
    front as low, as on the shipped heads, would tell a head lying on its back from an upright
    one by the facing cues alone); a wide hole (a bust's or a neck's cut)
    opens downwards: its opening direction against ``up``, when within 45 deg of it (a mask's
    rim is its outline and tells nothing). A closed mesh has no up cue: its up is never sure.

    Measured and rejected as up cues (tests/test_placement.py's meshes, and the shipped heads
    with their mouth slits closed): the fit residual of Table 1's face in each orientation (a
    snout fits worse the right way up than a round skull the wrong way), the hull depth below
    against above, and a flat, wide footprint below (the flat back of a head made it lie on it).

    The confidence is ``min(symmetry, sign, up_margin)``: the facing's two margins of
    :func:`estimate_facing` for the best pair's up and how far the best pair's score is above
    the best pair with another up. An open surface (a mask) looks along its mean normal (its margin
    over the next axis is ``symmetry`` and ``sign``); only the up cue ranks its ups. With
    ``facing`` given, only its four ups are ranked and the confidence is ``up_margin``.

    Parameters
    ----------
    vertices : (V, 3) ndarray
    faces : (T, 3) int ndarray
    facing : str, optional
        The facing, when known (an axis of :data:`FACINGS`).

    Returns
    -------
    OrientationEstimate
    """
    if facing is not None and facing not in FACINGS:
        raise ValueError(f"`facing` must be one of {sorted(FACINGS)} or None, got {facing!r}")
    shape = _Shape.of(vertices, faces)
    pairs = [(f, u) for u in AXES for f in AXES if f[1] != u[1] and facing in (None, f)]
    up_cues = {p: _W_BOUNDARY * shape.boundary(*p) for p in pairs}
    if shape.open_normal is not None:  # the mean normal decides the facing: the up cues only rank its ups
        normal = {k: float(np.dot(shape.open_normal, a)) for k, a in AXES.items()}
        score = {p: _W_OPEN * normal[p[0]] + up_cues[p] for p in pairs}
    else:
        sign = {p: shape.either_up_sign(*p) for p in pairs}
        score = {p: shape.symmetric(*p) + sign[p][0] + up_cues[p] for p in pairs}
    ranking = tuple(sorted(((f, u, round(v, 6)) for (f, u), v in score.items()), key=lambda r: (-r[2], r[0], r[1])))
    best, up = ranking[0][0], ranking[0][1]
    up_margin = ranking[0][2] - max(r[2] for r in ranking if r[1] != up)
    if shape.open_normal is not None:
        symmetry = sign_best = normal[best] - max(x for k, x in normal.items() if k != best)
        cues = {"open_surface": round(float(np.linalg.norm(shape.open_normal)), 4)}
    else:
        # the facing's sign for the up chosen (the up decided by the up cue alone, as between a pair
        # and its upside-down twin the either-up signs are equal)
        sign_best, at_up = shape.sign(best, up)
        symmetry = shape.symmetry_margin(best, up)
        cues = {c: round(x, 4) for c, x in at_up.items()}
    confidence = max(0.0, min(up_margin, 1.0) if facing else min(symmetry, sign_best, up_margin, 1.0))
    return OrientationEstimate(
        facing=best, up=up, confidence=round(float(confidence), 4), ranking=ranking,
        cues={"symmetry": round(float(symmetry), 4), "sign": round(float(sign_best), 4),
              "up_margin": round(float(up_margin), 4), "boundary": round(shape.boundary(best, up), 4), **cues},
        facings={} if facing else {u: shape.facing_estimate(u) for u in AXES})


_W_BOUNDARY = 3.0   # the up cue's weight against the facing cues (each in [-1, 1]; symmetry in [0, 1])
_W_OPEN = 10.0      # an open surface's mean normal against the up cues: it alone decides the facing
_OPENS_ALONG = 0.7  # a wide hole tells up when it opens within 45 deg of the axis (a cut, not a tilted rim)
_SLIT = 0.02        # a hole whose opening area is below this fraction of its rim length squared is a slit


@dataclass(frozen=True)
class _Shape:
    """What the orientation cues need of a mesh, computed once for every (facing, up) pair."""

    centred: np.ndarray               # (V, 3) vertices about their centroid
    few: np.ndarray                   # (S, 3) a sample of them (medians and means: 10x faster)
    depth: np.ndarray                 # (S,) the sample's depth inside the convex hull / diagonal
    asym: dict[str, float]            # lateral axis letter -> median mirror distance / diagonal
    holes: tuple[tuple[np.ndarray, np.ndarray, bool], ...]  # per boundary loop: centre, opening, slit
    open_normal: np.ndarray | None    # (3,) mean normal / area of an open surface (a mask), else None
    cache: dict[tuple[str, str], dict[str, float]] = field(default_factory=dict)

    @classmethod
    def of(cls, vertices: np.ndarray, faces: np.ndarray) -> _Shape:
        tri = vertices[faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normal = cross.sum(0)
        area2 = float(np.linalg.norm(cross, axis=1).sum())
        is_open = area2 > 0 and np.linalg.norm(normal) > 0.4 * area2
        centred = vertices - vertices.mean(0)
        diag = float(np.linalg.norm(np.ptp(vertices, axis=0))) or 1.0
        few = centred[:: -(-len(vertices) // _ESTIMATE_VERTICES)]
        asym = {}
        if not is_open:
            tree = cKDTree(centred)
            for a in "XYZ":
                lateral = np.asarray(AXES["+" + a], float)
                mirrored = few - 2.0 * np.outer(few @ lateral, lateral)
                asym[a] = float(np.median(tree.query(mirrored)[0])) / diag
        depth = np.zeros(len(few)) if is_open else _hull_depth(centred, few) / diag
        return cls(centred=centred, few=few, depth=depth, asym=asym, holes=_holes(vertices, faces),
                   open_normal=normal / area2 if is_open else None)

    def facing_estimate(self, up: str) -> FacingEstimate:
        """:func:`estimate_facing` for ``up``."""
        candidates = [k for k in AXES if k[1] != up[1]]
        if self.open_normal is not None:
            score = {k: float(np.dot(self.open_normal, AXES[k])) for k in candidates}
            ranked = tuple(sorted(score.items(), key=lambda kv: -kv[1]))
            return FacingEstimate(facing=ranked[0][0], confidence=min(1.0, ranked[0][1] - ranked[1][1]),
                                  ranking=ranked, cues={"open_surface": float(np.linalg.norm(self.open_normal))})
        sign = {k: self.sign(k, up) for k in candidates}
        ranking = tuple(sorted(((k, round(self.symmetric(k, up) + sign[k][0], 6)) for k in candidates),
                               key=lambda kv: -kv[1]))
        best = ranking[0][0]
        symmetry = self.symmetry_margin(best, up, up_known=True)
        confidence = max(0.0, min(symmetry, sign[best][0]))
        return FacingEstimate(facing=best, confidence=round(float(confidence), 4), ranking=ranking,
                              cues={"symmetry": round(symmetry, 4), "sign": round(sign[best][0], 4),
                                    **{c: round(x, 4) for c, x in sign[best][1].items()}})

    def _raw(self, facing: str, up: str) -> dict[str, float]:
        if (facing, up) not in self.cache:
            u, f = up_vector(up), up_vector(facing)
            self.cache[facing, up] = {"profile": _profile_concavity(self.centred, u, f),
                                      "nose": _nose_standout(self.centred, u, f),
                                      "hollows": _front_hollows(self.few, self.depth, u, f)}
        return self.cache[facing, up]

    def sign(self, facing: str, up: str) -> tuple[float, dict[str, float]]:
        """The mean of the facing cues' margins (``facing`` against its opposite) and the margins."""
        mine, back = self._raw(facing, up), self._raw(_opposite(facing), up)
        floors = {"profile": 0.02, "nose": 0.1, "hollows": 0.01}
        cues = {c: (mine[c] - back[c]) / max(abs(mine[c]) + abs(back[c]), floors[c]) for c in mine}
        return float(np.mean(list(cues.values()))), cues

    def either_up_sign(self, facing: str, up: str) -> tuple[float, dict[str, float]]:
        """:meth:`sign` averaged over ``up`` and its opposite: the facing cues' say on the facing
        axis and way, with nothing on which way is up."""
        (mine, cues), (flipped, other) = self.sign(facing, up), self.sign(facing, _opposite(up))
        return 0.5 * (mine + flipped), {c: 0.5 * (x + other[c]) for c, x in cues.items()}

    def _lateral(self, facing: str, up: str) -> str:
        return ({"X", "Y", "Z"} - {facing[1], up[1]}).pop()

    def symmetric(self, facing: str, up: str) -> float:
        """``1 - asym / worst`` of the lateral axis ``up x facing`` (1: the most mirror-symmetric)."""
        worst = max(self.asym.values())
        return 1.0 - self.asym[self._lateral(facing, up)] / worst if worst > 0 else 0.0

    def symmetry_margin(self, facing: str, up: str, *, up_known: bool = False) -> float:
        """``1 - best / other``: how much more symmetric the mesh is across ``up x facing`` than
        across the more symmetric of the other two axes (``up_known``: than across ``facing``,
        the other lateral axis there is when the up is given)."""
        lateral = self._lateral(facing, up)
        other = self.asym[facing[1]] if up_known else min(x for a, x in self.asym.items() if a != lateral)
        return 1.0 - self.asym[lateral] / other if other > 0 else 0.0

    def boundary(self, facing: str, up: str) -> float:
        """The ``boundary`` up cue of :func:`estimate_orientation`: a slit low on the front, a
        wide hole opening downwards (the mean over the holes; 0 for a closed mesh)."""
        if not self.holes:
            return 0.0
        f, u = up_vector(facing), up_vector(up)
        cue = [2.0 * c @ f - c @ u if slit else -(opening @ u) if abs(opening @ u) > _OPENS_ALONG else 0.0
               for c, opening, slit in self.holes if slit or self.open_normal is None]  # a mask's rim is its outline
        return float(np.mean(cue)) if cue else 0.0


def _holes(vertices: np.ndarray, faces: np.ndarray) -> tuple[tuple[np.ndarray, np.ndarray, bool], ...]:
    """Per boundary loop: its centre's offset from the box centre per box extent ``(3,)``, the
    unit direction its hole opens to ``(3,)`` (outwards, by the faces' winding) and whether it
    is a slit (opening area below :data:`_SLIT` of its rim length squared)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    _, inverse, count = np.unique(np.sort(edges, axis=1), axis=0, return_inverse=True, return_counts=True)
    rim = edges[count[inverse.ravel()] == 1]  # each directed as its one face has it
    if not len(rim):
        return ()
    extent = np.where(np.ptp(vertices, axis=0) > 0, np.ptp(vertices, axis=0), 1.0)
    middle = 0.5 * (vertices.max(0) + vertices.min(0))
    n = len(vertices)
    _, loop = connected_components(coo_matrix((np.ones(len(rim)), (rim[:, 0], rim[:, 1])), shape=(n, n)),
                                   directed=False)
    out = []
    for i in np.unique(loop[rim[:, 0]]):
        mine = rim[loop[rim[:, 0]] == i]
        ids = np.unique(mine)
        centre = vertices[ids].mean(0)
        a, b = vertices[mine[:, 0]] - centre, vertices[mine[:, 1]] - centre
        opening = 0.5 * np.cross(b, a).sum(0)  # the rim walked against its faces: the hole's outward area
        length = float(np.linalg.norm(b - a, axis=1).sum())
        area = float(np.linalg.norm(opening))
        out.append(((centre - middle) / extent, opening / area if area > 0 else np.zeros(3),
                    area < _SLIT * length**2))
    return tuple(out)


def _hull_depth(points: np.ndarray, query: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """``(Q,)`` how far inside the convex hull of ``points (V, 3)`` each of ``query (Q, 3)`` is."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        eq = ConvexHull(points).equations
    except (QhullError, ValueError):  # flat: every point on the hull
        return np.zeros(len(query))
    out = np.empty(len(query))
    for i in range(0, len(query), chunk):
        out[i:i + chunk] = np.maximum(0.0, -(query[i:i + chunk] @ eq[:, :3].T + eq[:, 3]).max(1))
    return out


def _front_hollows(centred: np.ndarray, depth: np.ndarray, u: np.ndarray, f: np.ndarray) -> float:
    """Mean hull depth of the mid band (half the width) of the half of the mesh ahead along ``f``."""
    lateral = centred @ np.cross(u, f)
    ahead = centred @ f
    band = np.abs(lateral - np.median(lateral)) < 0.25 * np.ptp(lateral)
    sel = band & (ahead > np.median(ahead))
    return float(depth[sel].mean()) if sel.any() else 0.0


def _profile_concavity(centred: np.ndarray, u: np.ndarray, f: np.ndarray, bins: int = 40) -> float:
    """How far the upper half's mid-sagittal profile, seen along ``f``, lies inside its convex
    envelope (mean, as a fraction of the height): the hollows between nose, lips and chin."""
    lateral, height, ahead = centred @ np.cross(u, f), centred @ u, centred @ f
    sel = (np.abs(lateral - np.median(lateral)) < 0.05 * np.ptp(lateral)) & (height >= np.median(height))
    if sel.sum() < 3 or np.ptp(height) == 0:
        return 0.0
    h, d = height[sel], ahead[sel]
    edges = np.linspace(h.min(), h.max(), bins + 1)
    which = np.clip(np.digitize(h, edges) - 1, 0, bins - 1)
    filled = np.unique(which)
    y = edges[filled]
    x = np.array([d[which == b].max() for b in filled])
    if len(y) < 3:
        return 0.0
    envelope = _upper_envelope(y, x)
    return float(np.mean(envelope - x) / np.ptp(height))


def _upper_envelope(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The concave-down hull of the profile ``x(y)`` (``y`` increasing), evaluated at ``y``."""
    hull: list[int] = []
    for i in range(len(y)):  # Andrew's monotone chain, the upper part
        while len(hull) >= 2:
            a, b = hull[-2], hull[-1]
            if (y[b] - y[a]) * (x[i] - x[a]) - (x[b] - x[a]) * (y[i] - y[a]) >= 0:
                hull.pop()
            else:
                break
        hull.append(i)
    return np.interp(y, y[hull], x[hull])


def _nose_standout(centred: np.ndarray, u: np.ndarray, f: np.ndarray) -> float:
    """How far the upper half's forward tip along ``f`` on the mid-plane stands out of the surface
    a fifth of the head's width to either side of it, at its height (a fraction of that width).

    The tip is sought within a tenth of the width of the mid-plane: a nose, snout or beak is on
    it, a pair of horns or ears is not (a goat's horns made the back of its head a nose)."""
    basis = np.stack([np.cross(u, f), u, f])
    local = centred @ basis.T
    anchor, width = _nose_tip_and_width(local, midline=True)
    if width <= 0:
        return 0.0
    height = np.ptp(local[:, 1])
    beside = ((np.abs(local[:, 1] - anchor[1]) < 0.05 * height)
              & (np.abs(np.abs(local[:, 0] - anchor[0]) - 0.2 * width) < 0.05 * width))
    return float((anchor[2] - local[beside, 2].max()) / width) if beside.any() else 0.0


def fit_template(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    facing: str | None = None,
    up: str = "+Y",
    template: Mapping[str, Sequence[float]] | None = None,
    roles: Mapping[str, str] | None = None,
) -> TemplateFit:
    """Turn, scale and place a neutral face template on a mesh.

    The template (Table 1's face markers of :data:`NEUTRAL_FACE_MM` by default, or a marker
    set's own neutral face in the same frame: X to the actor's left, Y up, Z forward, mm) is
    turned to the mesh's axes (``facing`` the way the face looks, guessed by
    :func:`guess_facing` when ``None``; ``up``) and its marker of role ``NOSE_TIP`` put on the
    mesh's most forward point in the upper half (the nose or snout tip). Table 1 is scaled so
    that its width matches the mesh's width there; another template by the same scale times how
    much smaller it is than Table 1 over the roles both have (:func:`template_size_ratio`), so
    that its face covers the mesh's face as Table 1's would. Each marker gets the outward
    direction rays are cast along.

    Parameters
    ----------
    vertices : (V, 3) ndarray
    faces : (T, 3) int ndarray
    facing, up : str
        Axes of :data:`pipeline.characters.model.FACINGS` (``facing`` may be None).
    template : mapping, optional
        label -> ``(x, y, z)`` mm in the template frame (every label a face marker).
    roles : mapping, optional
        label -> Table 1 role for ``template``'s labels (a Table 1 label is its own role by
        default); one must be ``NOSE_TIP``, and at least two others Table 1 roles.

    Raises
    ------
    ValueError
        Bad ``facing`` or ``up`` (:func:`check_axes`); a template without a nose tip or with too
        few roles to size it.
    """
    check_axes(facing, up)
    if template is None:
        template = {label: NEUTRAL_FACE_MM[label] for label in markerset.FACE}
    labels = tuple(template)
    q = np.array([template[label] for label in labels], dtype=float).reshape(-1, 3)  # (K, 3) mm
    roles = dict(roles) if roles is not None else {label: label for label in labels if label in NEUTRAL_FACE_MM}
    nose = [label for label in labels if roles.get(label) == "NOSE_TIP"]
    if len(nose) != 1 or not np.isfinite(q).all():
        raise ValueError(f"`template` must give every marker a position and have one marker of role NOSE_TIP "
                         f"(got {nose or 'none'})")
    ratio = template_size_ratio(template, roles)

    u = up_vector(up)
    facing = facing or estimate_facing(vertices, faces, up).facing
    f = np.asarray(AXES[facing], float)
    basis = np.stack([np.cross(u, f), u, f])  # template X, Y, Z in mesh coordinates
    centre = vertices.mean(0)
    local = (vertices - centre) @ basis.T  # (V, 3) in left, up, forward
    anchor, width = _nose_tip_and_width(local)
    scale = width / (2.0 * NEUTRAL_FACE_MM["EAR_L"][0] + 10.0) * ratio  # mesh units per template mm

    q = q - q[labels.index(nose[0])]
    head_offset = _TABLE1_HEAD_CENTRE_MM / ratio
    points = centre + (anchor + scale * q) @ basis
    outward = q - head_offset
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    outward[:, 2] += 0.3  # lean towards the face: markers sit on its front
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    return TemplateFit(facing=facing, up=up, basis=basis, centre=centre, anchor=anchor, scale=scale,
                       width=width, points=points, directions=outward @ basis, labels=labels,
                       head_offset=head_offset)


def template_size_ratio(template: Mapping[str, Sequence[float]], roles: Mapping[str, str]) -> float:
    """How much larger Table 1's face is than ``template``'s (1 for Table 1 itself).

    The RMS distance from the nose tip to the markers of the other roles both have, Table 1's
    over the template's (in mm both: a marker set's face in the template frame).

    Raises
    ------
    ValueError
        No ``NOSE_TIP`` role, or fewer than two other Table 1 roles in ``template``.
    """
    by_role = {role: label for label, role in roles.items() if label in template and role in NEUTRAL_FACE_MM}
    if "NOSE_TIP" not in by_role:
        raise ValueError("`roles` must name the template's NOSE_TIP marker (the fit's anchor)")
    shared = [role for role in by_role if role != "NOSE_TIP"]
    if len(shared) < 2:
        raise ValueError(f"`roles` must give at least two Table 1 roles beside NOSE_TIP to size the template, "
                         f"got {shared}")
    nose_t = np.asarray(template[by_role["NOSE_TIP"]], float)
    mine = np.array([template[by_role[r]] for r in shared], dtype=float) - nose_t
    table1 = np.array([NEUTRAL_FACE_MM[r] for r in shared]) - np.array(NEUTRAL_FACE_MM["NOSE_TIP"])
    return float(np.sqrt((table1**2).sum(1).mean() / (mine**2).sum(1).mean()))


def _nose_tip_and_width(local: np.ndarray, *, midline: bool = False) -> tuple[np.ndarray, float]:
    """The local anchor ``(lateral centre, tip height, tip forward)`` and the head width there.

    ``local (V, 3)``: vertices in (left, up, forward) about their centroid. The tip is the most
    forward vertex of the upper half (``midline``: of those within a tenth of the lateral extent
    of the median lateral position)."""
    height = local[:, 1]
    keep = height >= np.median(height)
    if midline:
        keep &= np.abs(local[:, 0] - np.median(local[:, 0])) < 0.1 * np.ptp(local[:, 0])
    upper_half = np.flatnonzero(keep) if keep.any() else np.flatnonzero(height >= np.median(height))
    tip = upper_half[np.argmax(local[upper_half, 2])]
    tip_up, tip_fwd = local[tip, 1], local[tip, 2]
    extent = np.ptp(local, axis=0)
    slab = np.abs(height - tip_up) < 0.08 * extent[1]
    width = float(np.ptp(local[slab, 0])) if slab.sum() > 2 else float(extent[0])
    for _ in range(3):  # keep the slab to the head: not deeper behind the tip than a head is long
        near = slab & (local[:, 2] > tip_fwd - 1.1 * width)
        if near.sum() > 2:
            width = float(np.ptp(local[near, 0]))
    head = slab & (local[:, 2] > tip_fwd - 1.1 * width)
    lateral_centre = float(np.median(local[head, 0])) if head.sum() else 0.0
    return np.array([lateral_centre, tip_up, tip_fwd]), width


def choose_hits(
    fit: TemplateFit, locations: np.ndarray, ray: np.ndarray, closest: np.ndarray
) -> np.ndarray:
    """Each marker's surface point: the outermost hit of its inward ray, else ``closest``.

    Parameters
    ----------
    fit : TemplateFit
        Rays start at ``fit.points + fit.reach * fit.directions`` and go along ``-directions``.
    locations : (H, 3) ndarray
        Every hit of those rays (:func:`pipeline.formats.mesh.ray_hits`).
    ray : (H,) int ndarray
        The ray of each hit.
    closest : (K, 3) ndarray
        The surface points closest to ``fit.points``: where a ray hits nothing usable.

    Returns
    -------
    (K, 3) float64 ndarray
    """
    origins = fit.points + fit.reach * fit.directions
    out = np.array(closest, dtype=np.float64)
    for k in range(len(fit.points)):
        hits = locations[ray == k]
        if len(hits) == 0:
            continue
        hit = hits[np.argmin(np.linalg.norm(hits - origins[k], axis=1))]
        # an outer hit far from the template point is another part of the body (a shoulder)
        if np.linalg.norm(hit - fit.points[k]) < 0.6 * fit.reach:
            out[k] = hit
    return out


def assign_vertices(vertices: np.ndarray, snapped: np.ndarray, names: Sequence[str]) -> dict[str, int]:
    """Feature point name -> the vertex nearest its ``snapped (K, 3)`` point that no earlier one took."""
    tree = cKDTree(vertices)
    k = min(32, len(vertices))
    used: set[int] = set()
    feature_points: dict[str, int] = {}
    for name, p in zip(names, snapped, strict=True):
        _, candidates = tree.query(p, k=k)
        vid = next(int(c) for c in np.atleast_1d(candidates) if int(c) not in used)
        used.add(vid)
        feature_points[name] = vid
    return feature_points


def feature_point_names(labels: Sequence[str]) -> list[str]:
    """A feature point name per marker label: lower case, every run of other characters ``_``
    (names match ``^[a-z][a-z0-9_]*$``), ``m_`` before one not starting with a letter, ``_2``,
    ``_3`` ... after a name already taken.

    Examples
    --------
    >>> feature_point_names(["LIP_UP_MID", "section10-2", "Lip Up", "lip-up", "3"])
    ['lip_up_mid', 'section10_2', 'lip_up', 'lip_up_2', 'm_3']
    """
    out: list[str] = []
    for label in labels:
        name = re.sub(r"[^a-z0-9]+", "_", label.lower()).strip("_")
        if not name or not name[0].isalpha():
            name = "m_" + name
        base, n = name, 1
        while name in out:
            n += 1
            name = f"{base}_{n}"
        out.append(name)
    return out


def nearest_corner(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, triangle: np.ndarray) -> np.ndarray:
    """``(K,)`` int64: of the triangle each surface point lies on, the vertex nearest to it."""
    corners = faces[triangle]  # (K, 3)
    d = np.linalg.norm(vertices[corners] - points[:, None, :], axis=2)
    return corners[np.arange(len(points)), np.argmin(d, axis=1)].astype(np.int64)


def guess_units(scale: float) -> tuple[str, float]:
    """``(units, meters_per_unit)`` from the fitted scale (mesh units per mm of the actor):
    the metric unit within a factor ~2.2 of it, else ``("unit", that figure)``."""
    meters_per_unit = 0.001 / scale
    units = "unit"
    for unit, mpu in _UNITS:
        if abs(math.log10(meters_per_unit / mpu)) < 0.35:
            units, meters_per_unit = unit, mpu
    return units, meters_per_unit


def mesh_problems(vertices: np.ndarray, faces: np.ndarray) -> list[str]:
    """Why a mesh cannot be a head, if it cannot: flat (no extent along an axis, next to the
    largest: below :data:`FLAT_RATIO` of it), fewer than :data:`MIN_FACES` triangles, or enough
    triangles on fewer than :data:`MIN_VERTICES` distinct vertex positions (repeated or
    coincident vertices: each feature point needs a vertex of its own)."""
    problems = []
    extent = np.ptp(vertices, axis=0)
    flat = [axis for axis, e in zip("XYZ", extent, strict=True) if e <= FLAT_RATIO * extent.max()]
    if flat:
        problems.append(f"the mesh is flat: no extent along {', '.join(flat)} (extent {np.round(extent, 6).tolist()}); "
                        "a head has depth on every axis")
    if len(faces) < MIN_FACES:
        problems.append(f"the mesh has {len(faces)} triangles; a head needs at least {MIN_FACES}")
    if not problems and (distinct := len(np.unique(np.asarray(vertices)[np.unique(faces)], axis=0))) < MIN_VERTICES:
        problems.append(f"the mesh's triangles use {distinct} distinct vertex positions; a head needs at least "
                        f"{MIN_VERTICES} (a vertex for each feature point)")
    return problems


def mesh_components(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``(V,)`` int: the connected part (by edges) each vertex is on, 0 the largest part."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(vertices)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    order = np.argsort(-np.bincount(labels), kind="stable")  # relabel: largest part first
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return rank[labels]


def placement_problems(
    vertices: np.ndarray,
    faces: np.ndarray,
    names: Sequence[str],
    vertex: np.ndarray,
    roles: Sequence[str],
    *,
    facing: str,
    up: str,
) -> list[str]:
    """What is wrong with where the feature points are, for a head looking along ``facing``.

    - the feature points are on more than one connected part of the mesh (the face is one part);
    - the mouth is not on the front of the head: at its height, it lies in the back half of the
      face's part along ``facing`` (the face is on the back, or ``facing`` is wrong; measured on
      the shipped characters: at 74-90 % from the back when right, 10-26 % when turned round);
    - the mouth is not below the eyes and brows along ``up``;
    - left and right are swapped: most ``*_L`` points lie right of their ``*_R`` twins
      (left is ``up x facing``, the actor's left as Table 1's X).

    Parameters
    ----------
    vertices : (V, 3) ndarray
    faces : (T, 3) int ndarray
    names : (K,) sequence of str
        Feature point names (for the messages).
    vertex : (K,) int ndarray
        Each feature point's vertex.
    roles : (K,) sequence of str
        Each feature point's Table 1 role (``"?label"`` when none).
    facing, up : str
        The axes the manifest declares (:func:`check_axes`).

    Returns
    -------
    list of str
        Empty when the placement is plausible.
    """
    check_axes(facing, up)
    problems: list[str] = []
    part = mesh_components(vertices, faces)
    on = part[vertex]
    if len(set(on.tolist())) > 1:
        main = int(np.bincount(on).argmax())
        stray = [n for n, p in zip(names, on, strict=True) if p != main]
        problems.append(f"the feature points are on {len(set(on.tolist()))} separate parts of the mesh "
                        f"({stray[:6]} are not on the face's part, {int((part == main).sum())} vertices); "
                        "the face must be one connected part: join the parts, or give the head alone")
    f, u = up_vector(facing), up_vector(up)
    left = np.cross(u, f)
    p = vertices[vertex]
    role = list(roles)
    mouth = np.array([r in markerset.LIPS for r in role])
    eyes = np.array([r.startswith(("BROW", "LID", "ORB")) for r in role])
    face = vertices[part == int(np.bincount(on).argmax())]
    if mouth.any():
        m = p[mouth].mean(0)
        height = face @ u
        size = float(np.ptp(p @ u)) or float(np.ptp(height))
        slab = np.abs(height - m @ u) < 0.1 * size
        depth = face[slab] @ f
        where = float((m @ f - depth.min()) / np.ptp(depth)) if slab.sum() > 1 and np.ptp(depth) > 0 else 1.0
        if where < 0.5:
            problems.append(f"the mouth is not on the front of the head along facing {facing}: it sits at "
                            f"{where:.0%} of the head's depth at its height, from the back (the face looks along "
                            f"{_opposite(facing)}, or another axis: re-run `character init MESH --facing AXIS`)")
        if eyes.any() and m @ u >= p[eyes].mean(0) @ u:
            problems.append(f"the mouth is not below the eyes and brows along up {up} (is the mesh's up another "
                            "axis? re-run `character init MESH --up AXIS`)")
    pairs = [(i, role.index(r[:-2] + "_R")) for i, r in enumerate(role)
             if r.endswith("_L") and r[:-2] + "_R" in role]
    swapped = [names[i] for i, j in pairs if (p[i] - p[j]) @ left < 0]
    if pairs and len(swapped) > len(pairs) / 2:
        problems.append(f"left and right are swapped: {len(swapped)} of {len(pairs)} left feature points "
                        f"(e.g. {swapped[0]!r}) lie on the right of their twins for facing {facing}, up {up}")
    return problems


def _opposite(axis: str) -> str:
    return ("-" if axis[0] == "+" else "+") + axis[1]


# The fit's sanity limits, from the table of the 11 meshes (6 shipped, 5 shared) in
# tests/test_placement.py's FIT_MEASURES: the right placements against the wrong ones.
EYE_BAND_MIN = 0.21    # eye span / head width at the eyes: right 0.25 (ape, shipped) .. 0.84; goose's bill 0.18
CHIN_DROP_MAX = 1.2    # (mouth - lowest of chin, jaw) / (eyes - mouth): right -0.02 .. 0.67; penguin's body 2.8
ELONGATION_MAX = 1.2  # (eyes - mouth) / eye span: right 0.26 (side eyes) .. 1.05; goat's forehead 1.34


def fit_measures(
    vertices: np.ndarray,
    faces: np.ndarray,
    vertex: np.ndarray,
    roles: Sequence[str],
    *,
    facing: str,
    up: str,
) -> dict[str, float | None]:
    """How a placed face spreads over its head: what tells a crowded or misplaced face from a right one.

    Heights are along ``up``, widths along ``up x facing`` (the actor's left); the eyes are the
    mean of the ``LID_*`` and ``ORB_*`` points of each side, the mouth the mean of the lip points
    (:data:`pipeline.mocap.markerset.LIPS`).

    - ``eye_band``: the span between the two eyes over the width of the head at their height
      (the vertices of the face's connected part within 5 % of its height): a face crowded onto
      the tip of a bill or snout spans a small part of the head behind it;
    - ``chin_drop``: how far the lowest of ``CHIN``, ``JAW_L``, ``JAW_R`` lies below the mouth,
      over the eyes' height above it: a chin or jaw on the neck or the body drops far;
    - ``elongation``: the eyes' height above the mouth over the eye span: a face stretched from a
      muzzle's end to its forehead (side eyes, far apart, make it small: 0.26 on the shipped goose).

    A measure whose points are missing (no eyes on one side, no lips, no chin nor jaw, the eyes
    not above the mouth) is None.

    Parameters
    ----------
    vertices : (V, 3) ndarray
    faces : (T, 3) int ndarray
    vertex : (K,) int ndarray
        Each feature point's vertex.
    roles : (K,) sequence of str
        Each feature point's Table 1 role (``"?label"`` when none).
    facing, up : str
        The axes the face looks along and up (:func:`check_axes`).

    Returns
    -------
    dict
        ``eye_band``, ``chin_drop``, ``elongation`` (floats rounded to 3 digits, or None).
    """
    check_axes(facing, up)
    u = up_vector(up)
    left = np.cross(u, up_vector(facing))
    vertex = np.asarray(vertex, dtype=np.int64)
    p = vertices[vertex]
    role = list(roles)

    def mean_of(select: Sequence[bool]) -> np.ndarray | None:
        mask = np.asarray(select, dtype=bool)
        return p[mask].mean(0) if mask.any() else None

    eye_l = mean_of([r.startswith(("LID", "ORB")) and r.endswith("_L") for r in role])
    eye_r = mean_of([r.startswith(("LID", "ORB")) and r.endswith("_R") for r in role])
    mouth = mean_of([r in markerset.LIPS for r in role])
    low = [p[i] @ u for i, r in enumerate(role) if r in ("CHIN", "JAW_L", "JAW_R")]
    out = {"eye_band": math.nan, "chin_drop": math.nan, "elongation": math.nan}
    if eye_l is None or eye_r is None:
        return dict.fromkeys(out)
    span = abs(float((eye_l - eye_r) @ left))  # left and right swapped is placement_problems' error
    eyes = 0.5 * (eye_l + eye_r)
    part = mesh_components(vertices, faces)
    head = vertices[part == int(np.bincount(part[vertex]).argmax())]
    height = head @ u
    slab = np.abs(height - eyes @ u) < 0.05 * np.ptp(height)
    width = float(np.ptp(head[slab] @ left)) if slab.sum() > 1 else 0.0
    out["eye_band"] = span / width if width > 0 else math.nan
    if mouth is not None:
        rise = float((eyes - mouth) @ u)
        out["elongation"] = rise / span if span > 0 else math.nan
        if low and rise > 0:
            out["chin_drop"] = (float(mouth @ u) - min(low)) / rise
    return {k: round(float(x), 3) if math.isfinite(x) else None for k, x in out.items()}


def fit_problems(measures: Mapping[str, float | None]) -> tuple[list[str], list[str]]:
    """``(errors, warnings)``: what :func:`fit_measures` says is wrong with a placed face.

    Errors (``init`` refuses, ``check`` fails): the eyes span less than :data:`EYE_BAND_MIN` of
    the head's width at their height (the face crowds the tip of a bill or snout); the chin or
    jaw drops more than :data:`CHIN_DROP_MAX` times the eyes' height above the mouth (on the neck
    or body). A warning: the eyes' height above the mouth more than :data:`ELONGATION_MAX` times
    their span (the face stretched from the end of a muzzle to its forehead).
    A missing (None) measure says nothing.
    """
    errors: list[str] = []
    warnings: list[str] = []
    by_hand = "place the feature points by hand (a manifest's feature_points: vertex ids or [x, y, z])"
    band, drop, stretch = (measures.get(k) for k in ("eye_band", "chin_drop", "elongation"))
    if band is not None and band < EYE_BAND_MIN:
        errors.append(f"the face is crowded: the eyes span {band:.0%} of the head's width at their height (a face "
                      f"spans at least {EYE_BAND_MIN:.0%}); the template was sized to a bill or snout, not the "
                      f"head: {by_hand}")
    if drop is not None and drop > CHIN_DROP_MAX:
        errors.append(f"the chin or jaw is on the neck or body: it lies below the mouth {drop:.1f} times as far as "
                      f"the eyes lie above it (at most {CHIN_DROP_MAX}); give the head alone (cut off the neck and "
                      f"body), or {by_hand}")
    if stretch is not None and stretch > ELONGATION_MAX:
        warnings.append(f"the face looks stretched: the eyes are {stretch:.2f} times their span above the mouth "
                        f"(a face: at most {ELONGATION_MAX}); eye points on the forehead of a long muzzle, the eyes "
                        "behind? look at the placement sheet (character check --sheet)")
    return errors, warnings
