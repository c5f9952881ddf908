"""Placing the actor's face on any mesh: facing guess, template fit, snapping, units, camera.

Shapes: ``vertices (V, 3)`` float, ``faces (T, 3)`` int, template ``points (K, 3)`` and
``directions (K, 3)`` in mesh coordinates (one row per template marker: the 33 face markers of
:data:`pipeline.mocap.markerset.FACE`, or a marker set's driving markers), ray hits
``locations (H, 3)`` with ``ray (H,)``.

The surface queries (closest points, ray casts) are done by :mod:`pipeline.formats.mesh`; the
functions here take their results as arrays. :func:`pipeline.characters.manifest.init_character`
puts the steps together:

1. :func:`guess_facing` (when the facing is not given) and :func:`fit_template`: the neutral face
   template (Table 1's, or a corpus's own in the same frame) turned to the mesh's axes, scaled to
   its width, its nose tip on the mesh's;
2. rays cast inwards onto each template marker, :func:`choose_hits` keeps the outermost hit;
3. :func:`assign_vertices` gives each marker its own nearest vertex, named by
   :func:`feature_point_names`;
4. :func:`guess_units` and :func:`framing_camera` for the manifest.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from pipeline.characters.model import AXES, FACINGS
from pipeline.mocap import markerset

__all__ = [
    "TemplateFit",
    "assign_vertices",
    "check_axes",
    "choose_hits",
    "feature_point_names",
    "fit_template",
    "framing_camera",
    "guess_facing",
    "guess_units",
    "nearest_corner",
    "template_size_ratio",
]

NEUTRAL_FACE_MM = markerset.NEUTRAL_FACE_MM   # the actor's neutral face (pipeline/mocap/markerset.py)
# Table 1's head centre (between the ears, 20 mm forward) from its nose tip, mm
_TABLE1_HEAD_CENTRE_MM = np.array([0.0, 0.0, 20.0]) - np.array(NEUTRAL_FACE_MM["NOSE_TIP"])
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


def check_axes(facing: str | None, up: str) -> None:
    """Raise ValueError unless ``facing`` (or None) and ``up`` are axes of :data:`FACINGS`,
    ``up`` is a Y or Z axis and ``facing`` lies across it."""
    if facing is not None and facing not in FACINGS:
        raise ValueError(f"`facing` must be one of {sorted(FACINGS)} or None, got {facing!r}")
    if up not in FACINGS:
        raise ValueError(f"`up` must be one of {sorted(FACINGS)}, got {up!r}")
    if up[1] == "X":
        raise ValueError(f"`up` must be a Y or Z axis (USD up axes), got {up!r}")
    if facing is not None and facing[1] == up[1]:
        raise ValueError(f"`facing` {facing!r} must be across `up` {up!r}")


def guess_facing(vertices: np.ndarray, faces: np.ndarray, up: np.ndarray) -> str:
    """Guess the axis a head looks along, for a mesh whose up axis is known (a heuristic).

    An open surface (a face mask) looks along its area-weighted mean normal. Otherwise, of the
    four axes across ``up`` whose lateral axis is a mirror axis of the mesh (heads are left-right
    symmetric), the face looks where the upper half of the mesh ends in the thinnest tip (the
    fewest vertices near the extreme: a nose, snout or beak rather than the back of a skull).

    Parameters
    ----------
    vertices : (V, 3) ndarray
    faces : (T, 3) int ndarray
    up : (3,) ndarray
        Unit up axis.

    Returns
    -------
    str
        One of :data:`FACINGS`.
    """
    candidates = [k for k, a in AXES.items() if abs(np.dot(a, up)) < 0.5]
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(0)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    if np.linalg.norm(normal) > 0.2 * 2.0 * area:
        return max(candidates, key=lambda k: float(np.dot(normal, AXES[k])))

    centred = vertices - vertices.mean(0)
    diag = float(np.linalg.norm(np.ptp(vertices, axis=0)))
    tree = cKDTree(centred)
    symmetry = {}
    for k in candidates:
        lateral = np.cross(up, AXES[k])
        mirrored = centred - 2.0 * np.outer(centred @ lateral, lateral)
        symmetry[k] = float(np.median(tree.query(mirrored)[0])) / diag
    heights = centred @ up
    top = centred[heights >= np.median(heights)]
    tip = {}
    for k in candidates:
        reach = top @ np.asarray(AXES[k], float)
        tip[k] = float(np.mean(reach >= reach.max() - 0.1 * np.ptp(reach)))
    best = min(symmetry.values())
    plausible = [k for k in candidates if symmetry[k] <= 1.5 * best + 1e-3]
    return min(plausible, key=lambda k: tip[k])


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

    u = np.asarray(AXES[up], float)
    facing = facing or guess_facing(vertices, faces, u)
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


def _nose_tip_and_width(local: np.ndarray) -> tuple[np.ndarray, float]:
    """The local anchor ``(lateral centre, tip height, tip forward)`` and the head width there.

    ``local (V, 3)``: vertices in (left, up, forward) about their centroid."""
    height = local[:, 1]
    upper_half = np.flatnonzero(height >= np.median(height))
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


def framing_camera(vertices: np.ndarray, fit: TemplateFit, *, fov_deg: float = 30.0) -> dict[str, Any]:
    """A render camera in front of the face (slightly above), framing 1.2 head widths."""
    lo, hi = vertices.min(0), vertices.max(0)
    head = fit.head_centre
    u = np.asarray(AXES[fit.up], float)
    f = np.asarray(AXES[fit.facing], float)
    distance = 1.2 * fit.width / math.sin(math.radians(fov_deg / 2))
    position = head + distance * (f + 0.15 * u)
    return {
        "position": [round(float(x), 6) for x in position],
        "target": [round(float(x), 6) for x in head],
        "up": [float(x) for x in u],
        "fov_deg": fov_deg,
        "near": round(0.02 * distance, 6),
        "far": round(4.0 * distance + float(np.linalg.norm(hi - lo)), 6),
    }
