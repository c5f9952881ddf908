"""Deformation regions of a character: lips (split along the mouth slit), jaw, brows, eyelids, skull.

Shapes: ``vertices (V, 3)`` float, ``faces (T, 3)`` int, regions as sorted ``(N,)`` int64 vertex
ids. Distances are surface distances on the one mesh graph of :mod:`pipeline.characters.meshgraph`
(``geodesic`` in the manifest's rules) or straight-line distances (``euclidean``).

:func:`build_regions` resolves a manifest's region rules (``schemas/character.schema.json``):
explicit vertex lists, distance rules, or ``automatic``; the automatic rules are written in the
driving markers' labels (:data:`UPPER_LIP`, :data:`LOWER_LIP`, ...).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import scipy.sparse
from scipy.spatial import cKDTree

from pipeline.characters import meshgraph
from pipeline.characters.model import REGION_NAMES
from pipeline.mocap import markerset

__all__ = [
    "BROWS",
    "CORNERS",
    "JAW",
    "LIDS",
    "LOWER_LIP",
    "UPPER_LIP",
    "build_regions",
    "has_slit",
    "mouth_scale",
    "split_lips",
]

UPPER_LIP = ("LIP_UP_MID", "LIP_UP_L", "LIP_UP_R")
LOWER_LIP = ("LIP_LO_MID", "LIP_LO_L", "LIP_LO_R")
CORNERS = ("MOUTH_CORNER_L", "MOUTH_CORNER_R")
JAW = (*LOWER_LIP, "CHIN", "JAW_L", "JAW_R")
BROWS = markerset.AREAS["eyebrow"]
LIDS = markerset.AREAS["eyelids"]


def build_regions(
    vertices: np.ndarray,
    faces: np.ndarray,
    feature_vertex: dict[str, int],
    *,
    rules: Mapping[str, Any] | None = None,
    feature_labels: Mapping[str, str] | None = None,
) -> dict[str, np.ndarray]:
    """Resolve deformation regions to vertex id arrays.

    Parameters
    ----------
    vertices : (V, 3) float ndarray
    faces : (T, 3) int ndarray
    feature_vertex : dict
        Feature point name -> vertex id.
    rules : mapping, optional
        Region name -> rule (see ``schemas/character.schema.json``); regions not named are
        ``automatic``.
    feature_labels : mapping, optional
        Feature point name -> its driving marker's Table 1 role (the automatic rules are written in
        Table 1 labels; a feature point without a role, ``"?label"``, counts only as a face point;
        without the mapping feature names are taken to be roles).

    Returns
    -------
    dict
        Region name -> sorted (N,) int64 vertex ids, for every name of :data:`REGION_NAMES`
        (then the other rules' names, sorted).

    Notes
    -----
    Automatic rules, with ``s`` the larger of the lower lip to chin distance and 0.3 x mouth width:

    - ``upper_lip`` / ``lower_lip``: vertices within geodesic (edge path) distance ``0.35 s`` of
      the lip feature points, on the side whose lip points are geodesically nearer. Where the
      mesh has a mouth slit the two sheets are far apart along the surface, so the split follows
      the slit; the corners belong to the upper lip and a one-ring buffer keeps the two regions
      from sharing an edge.
    - ``jaw``: within ``1.2 s`` of the lower lip, chin and jaw points and nearer to them than to
      every other feature point.
    - ``brows``: within ``0.35 s`` of the brow points, nearer to them than to the eyelid points.
    - ``eyelids``: within ``max(0.15 s, 0.6 * lid opening)`` of the eyelid points.
    - ``rigid_skull``: farther than ``1.5 s`` (Euclidean) from every face feature point; on a
      mesh with no such vertex (a face mask) the 10% of vertices farthest from them.
    """
    rules = dict(rules or {})
    graph = meshgraph.edge_graph(vertices, faces)
    label_of = feature_labels or {name: name for name in feature_vertex}
    by_label = {label_of[name]: vid for name, vid in feature_vertex.items()}
    automatic = [r for r in REGION_NAMES if rules.get(r, "automatic") == "automatic"]
    out = _automatic_regions(vertices, faces, graph, by_label, automatic)
    for name, rule in rules.items():
        if rule == "automatic":
            continue
        if isinstance(rule, list):
            out[name] = np.asarray(rule, dtype=np.int64)
        else:
            out[name] = _rule_region(vertices, graph, feature_vertex, rule)
    return {
        name: np.unique(np.asarray(out.get(name, []), dtype=np.int64))
        for name in (*REGION_NAMES, *sorted(set(out) - set(REGION_NAMES)))
    }


def _automatic_regions(
    vertices: np.ndarray,
    faces: np.ndarray,
    graph: scipy.sparse.csr_matrix,
    by_label: dict[str, int],
    names: list[str],
) -> dict[str, np.ndarray]:
    """The automatic rules of :func:`build_regions` for the region ``names`` asked for."""
    points = {label: vertices[vid] for label, vid in by_label.items()}
    s = mouth_scale(points, vertices)

    def ids(labels: tuple[str, ...]) -> np.ndarray:
        return np.array([by_label[x] for x in labels if x in by_label], dtype=np.int64)

    out: dict[str, np.ndarray] = {}
    if "upper_lip" in names or "lower_lip" in names:
        out["upper_lip"], out["lower_lip"] = split_lips(
            vertices, faces, graph, ids(UPPER_LIP), ids(LOWER_LIP), ids(CORNERS), 0.35 * s
        )
    if "jaw" in names:
        others = np.array([v for label, v in by_label.items() if label not in JAW and label not in markerset.HEAD],
                          dtype=np.int64)
        out["jaw"] = _jaw(graph, ids(JAW), others, s)
    if "brows" in names:
        d_b = _geodesic(graph, ids(BROWS), 0.35 * s)
        d_l = _geodesic(graph, ids(LIDS), 0.7 * s)
        out["brows"] = np.flatnonzero((d_b <= 0.35 * s) & (d_b < d_l))
    if "eyelids" in names:
        opening = 0.0
        if "LID_UP_L" in points and "LID_LO_L" in points:
            opening = float(np.linalg.norm(points["LID_UP_L"] - points["LID_LO_L"]))
        r = max(0.15 * s, 0.6 * opening)
        out["eyelids"] = np.flatnonzero(_geodesic(graph, ids(LIDS), r) <= r)
    if "rigid_skull" in names:
        face = np.array([v for label, v in by_label.items() if label not in markerset.HEAD], dtype=np.int64)
        out["rigid_skull"] = _skull(vertices, face, s)
    return out


def _jaw(graph: scipy.sparse.csr_matrix, jaw: np.ndarray, others: np.ndarray, s: float) -> np.ndarray:
    """Within ``1.2 s`` of the jaw points and nearer to them than to every other face point."""
    if len(jaw) == 0:
        return np.zeros(0, np.int64)
    d_jaw = _geodesic(graph, jaw, 1.2 * s)
    d_other = _geodesic(graph, others, 3.0 * s)
    return np.flatnonzero((d_jaw <= 1.2 * s) & (d_jaw < d_other))


def _skull(vertices: np.ndarray, face: np.ndarray, s: float) -> np.ndarray:
    """Farther than ``1.5 s`` from every face point; else (a face mask) the farthest 10%."""
    d = _euclidean(vertices, vertices[face])
    skull = np.flatnonzero(d > 1.5 * s)
    if len(skull) == 0:  # a face mask has no skull: anchor its outer rim instead
        skull = np.flatnonzero(d >= np.quantile(d, 0.9))
    return skull


def _rule_region(
    vertices: np.ndarray,
    graph: scipy.sparse.csr_matrix,
    feature_vertex: dict[str, int],
    rule: Mapping[str, Any],
) -> np.ndarray:
    """A distance rule: ``within`` r of the ``of`` points (optionally ``closer_than`` rivals), or
    ``beyond`` r of them; ``metric`` geodesic (default with ``within``) or euclidean."""
    of = list(feature_vertex) if rule["of"] == "all" else rule["of"]
    seeds = np.array([feature_vertex[n] for n in of], dtype=np.int64)
    metric = rule.get("metric", "geodesic" if "within" in rule else "euclidean")

    def distance(ids: np.ndarray, limit: float = np.inf) -> np.ndarray:
        return _geodesic(graph, ids, limit) if metric == "geodesic" else _euclidean(vertices, vertices[ids])

    if "within" not in rule:
        return np.flatnonzero(distance(seeds) > float(rule["beyond"]))
    r = float(rule["within"])
    d = distance(seeds, r)
    keep = d <= r
    if rule.get("closer_than"):
        rival = np.array([feature_vertex[n] for n in rule["closer_than"]], dtype=np.int64)
        keep &= d < distance(rival, 3 * r)
    return np.flatnonzero(keep)


def split_lips(
    vertices: np.ndarray,
    faces: np.ndarray,
    graph: scipy.sparse.csr_matrix,
    upper: np.ndarray,
    lower: np.ndarray,
    corners: np.ndarray,
    radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Upper and lower lip vertex ids, disjoint and (where the mesh allows) not edge-joined.

    Parameters
    ----------
    graph : (V, V) sparse matrix
        :func:`pipeline.characters.meshgraph.edge_graph` of the mesh.
    upper, lower, corners : (N,) int ndarray
        Vertex ids of the upper-lip, lower-lip and mouth-corner feature points.
    radius : float
        Surface distance from the lip points that the lip regions reach.

    Returns
    -------
    upper_ids, lower_ids : (N,) int64 ndarray
    """
    d_up = _geodesic(graph, upper, 3 * radius)
    d_lo = _geodesic(graph, lower, 3 * radius)
    d_co = _geodesic(graph, corners, 3 * radius)
    band = np.minimum(np.minimum(d_up, d_lo), d_co) <= radius
    is_up = band & (d_up < d_lo)
    is_lo = band & (d_lo < d_up)
    is_up[upper] = True
    is_up[corners] = True
    is_lo[upper] = False
    is_lo[corners] = False
    is_lo[lower] = ~is_up[lower]
    # One-ring buffer: at the corners (and on meshes without a slit) the two sides meet.
    adj = meshgraph.adjacency(len(vertices), faces)
    seeds_lo = np.zeros(len(vertices), bool)
    seeds_lo[lower] = True
    touch = (adj @ is_up.astype(np.int32)) > 0
    is_lo &= ~touch | seeds_lo
    seeds_up = np.zeros(len(vertices), bool)
    seeds_up[upper] = True
    seeds_up[corners] = True
    touch = (adj @ is_lo.astype(np.int32)) > 0
    is_up &= ~touch | seeds_up
    return np.flatnonzero(is_up), np.flatnonzero(is_lo)


def mouth_scale(points: Mapping[str, np.ndarray], vertices: np.ndarray) -> float:
    """A length for region radii: the larger of lower lip to chin and 0.3 x mouth width (else
    5% of the bounding-box diagonal). ``points``: marker label -> (3,) position."""
    s = 0.0
    if "LIP_LO_MID" in points and "CHIN" in points:
        s = float(np.linalg.norm(points["LIP_LO_MID"] - points["CHIN"]))
    if all(c in points for c in CORNERS):
        s = max(s, 0.3 * float(np.linalg.norm(points["MOUTH_CORNER_L"] - points["MOUTH_CORNER_R"])))
    return s if s > 0 else 0.05 * float(np.linalg.norm(np.ptp(vertices, axis=0)))


def has_slit(faces: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> bool:
    """Upper and lower lip are non-empty, disjoint, and no edge joins them (a mouth slit)."""
    if len(upper) == 0 or len(lower) == 0 or len(np.intersect1d(upper, lower)):
        return False
    e = meshgraph.edges(faces)
    up = np.isin(e, upper)
    lo = np.isin(e, lower)
    return not bool(((up[:, 0] & lo[:, 1]) | (up[:, 1] & lo[:, 0])).any())


def _geodesic(graph: scipy.sparse.csr_matrix, seeds: np.ndarray, limit: float = np.inf) -> np.ndarray:
    """(V,) edge-path distance to the nearest seed (inf beyond ``limit`` or unreachable)."""
    return meshgraph.graph_distances(graph, seeds, min_only=True, limit=limit)


def _euclidean(vertices: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(V,) straight-line distance to the nearest of ``points`` (inf without points)."""
    if len(points) == 0:
        return np.full(len(vertices), np.inf)
    return cKDTree(points).query(vertices)[0]
