"""Rig stage: skinning weights of a character's vertices to its feature points.

Shapes: ``vertices (V, 3)``, ``faces (T, 3)`` int, ``feature_vertex (K,)`` int (vertex id of each
feature point), ``weights (V, K)`` float in [0, 1].

Weights (lab paper ``000_*`` eq. 4 needs ``W_i in [0, 1]``, ``sum_i W_i = 1``):

1. Distances are measured over the surface: Dijkstra on the mesh edge graph (edge length
   weights), so the two sides of a mouth slit are far apart even where they touch in space.
   Vertices on a component with no feature point fall back to straight-line distance.
2. ``falloff="nearest"`` is the clustering paper's hard feature-point clusters (``001_*`` eq.
   7-8): a vertex belongs to its nearest feature point. The default ``"shepard"`` blends the
   ``k`` nearest with Franke-Little modified Shepard weights ``((R - d) / (R d))^2``, ``R`` the
   distance to the (k+1)-th nearest, normalised: continuous everywhere (a feature point's weight
   reaches 0 exactly when it leaves the k nearest), 1 at the feature point's own vertex.
   ``"linear"`` uses ``1 - d / R``.
3. Lip seam: a vertex on the upper-lip side (region ``upper_lip``) takes no weight from
   lower-side feature points and a vertex on the lower side (``lower_lip``, ``jaw``) none from
   upper-side ones (:func:`feature_sides`), so the mouth opens.
4. Rigid regions (``rigid_skull``): an implicit static *skull* joint with zero displacement
   competes in the blend like a feature point (its distance is the surface distance to the
   nearest rigid vertex). Rigid vertices get skull weight 1, i.e. a zero row in ``weights``.
   The skull's weight is ``1 - weights.sum(axis=1)`` (stored as ``static_weight`` in rig.npz):
   rows of ``[weights, static_weight]`` sum to 1 and vertices away from the skull have rows of
   ``weights`` summing to 1. Because its displacement is 0 it adds nothing to
   ``v_f = v_0 + sum_i W_i d_if`` and ``deform`` needs no extra column.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse
from scipy.sparse.csgraph import dijkstra
from scipy.spatial.distance import cdist

from pipeline.engine.item import ItemContext
from pipeline.errors import InputError, StageError
from pipeline.formats.artifacts import save_npz

__all__ = [
    "FALLOFFS",
    "LOWER_REGIONS",
    "UPPER_REGIONS",
    "Rig",
    "build_rig",
    "feature_sides",
    "run_item",
    "skinning_weights",
    "surface_distances",
]

FALLOFFS = frozenset({"nearest", "linear", "shepard"})
UPPER_REGIONS = ("upper_lip",)
LOWER_REGIONS = ("lower_lip", "jaw")
RIGID_REGION = "rigid_skull"

# Marker label prefixes of the lower side of the mouth seam; mouth corners and cheeks (puffers)
# sit on the seam and may drive both lips; everything else is above the mouth.
_LOWER_PREFIXES = ("LIP_LO", "CHIN", "JAW")
_BOTH_PREFIXES = ("MOUTH_CORNER", "PUFF", "EAR")


@dataclass(frozen=True)
class Rig:
    """What rig.npz holds (see /tmp/spec/INTERFACES.md)."""

    rest_vertices: np.ndarray      # (V, 3) float64
    faces: np.ndarray              # (T, 3) int32
    feature_points: np.ndarray     # (K, 3) float64
    weights: np.ndarray            # (V, K) float32
    static_weight: np.ndarray      # (V,) float32, weight of the static skull joint
    feature_vertex: np.ndarray     # (K,) int64
    vertex_region: np.ndarray      # (V,) int8, index into region_names, -1 none
    region_names: tuple[str, ...]


def feature_sides(feature_markers: Sequence[str]) -> np.ndarray:
    """Side of the mouth seam of each feature point from the marker driving it.

    Returns
    -------
    (K,) int8 ndarray
        ``-1`` lower (lower lip, chin, jaw), ``+1`` upper (upper lip and everything above the
        mouth), ``0`` on the seam (mouth corners, cheeks, ears): usable by both lips.
    """
    sides = np.ones(len(feature_markers), dtype=np.int8)
    for i, label in enumerate(feature_markers):
        if label.startswith(_LOWER_PREFIXES):
            sides[i] = -1
        elif label.startswith(_BOTH_PREFIXES):
            sides[i] = 0
    return sides


def surface_distances(
    vertices: np.ndarray, faces: np.ndarray, sources: np.ndarray, *, min_only: bool = False
) -> np.ndarray:
    """Shortest-path distances over the mesh edge graph from vertex ids ``sources (S,)``.

    Returns ``(S, V)`` float64 (``inf`` where unreachable), or ``(V,)`` distance to the nearest
    source with ``min_only=True``.
    """
    vertices, faces = _check_mesh(vertices, faces)
    graph = _edge_graph(vertices, faces)
    return dijkstra(graph, directed=False, indices=np.asarray(sources), min_only=min_only)


def skinning_weights(
    vertices: np.ndarray,
    faces: np.ndarray,
    feature_vertex: np.ndarray,
    *,
    feature_side: np.ndarray | None = None,
    regions: Mapping[str, np.ndarray] | None = None,
    rigid: np.ndarray | None = None,
    k: int = 4,
    falloff: str = "shepard",
) -> np.ndarray:
    """Blend weights of every vertex to the feature points (see the module docstring).

    Parameters
    ----------
    vertices : (V, 3) array_like
    faces : (T, 3) array_like of int
    feature_vertex : (K,) array_like of int
        Vertex id of each feature point.
    feature_side : (K,) array_like of int, optional
        ``+1`` upper, ``-1`` lower, ``0`` either (:func:`feature_sides`). None: no seam rule.
    regions : mapping of str to vertex ids, optional
        ``upper_lip`` -> upper side; ``lower_lip``, ``jaw`` -> lower side; ``rigid_skull`` ->
        ``rigid`` when ``rigid`` is None.
    rigid : (R,) array_like of int, optional
        Vertices that never move (weight to the static skull joint).
    k : int
        Feature points blended per vertex (>= 1); ``falloff="nearest"`` uses 1.
    falloff : {"shepard", "linear", "nearest"}

    Returns
    -------
    (V, K) float64 ndarray
        In [0, 1]; ``1 - row sum`` is the static skull joint's weight (0 without rigid vertices).
    """
    if falloff not in FALLOFFS:
        raise ValueError(f"`falloff` must be one of {sorted(FALLOFFS)}, got {falloff!r}")
    if int(k) < 1:
        raise ValueError(f"`k` must be >= 1, got {k}")
    vertices, faces = _check_mesh(vertices, faces)
    n_vert = vertices.shape[0]
    feature_vertex = _check_ids(feature_vertex, n_vert, "feature_vertex")
    n_feat = feature_vertex.shape[0]
    regions = dict(regions or {})
    if rigid is None and RIGID_REGION in regions:
        rigid = regions[RIGID_REGION]
    rigid = np.zeros(0, np.int64) if rigid is None else _check_ids(rigid, n_vert, "rigid")

    graph = _edge_graph(vertices, faces)
    dist = dijkstra(graph, directed=False, indices=feature_vertex).T  # (V, K)
    cand = [dist]
    if rigid.size:
        cand.append(dijkstra(graph, directed=False, indices=rigid, min_only=True)[:, None])
    dist = np.hstack(cand)  # (V, K) or (V, K + 1); last column the skull

    # A vertex no feature point reaches over the surface (a loose part: eyeball, tooth) falls
    # back to straight-line distances.
    lost = ~np.isfinite(dist).any(axis=1)
    if lost.any():
        euclid = cdist(vertices[lost], vertices[feature_vertex])
        if rigid.size:
            skull = cdist(vertices[lost], vertices[rigid]).min(axis=1)
            euclid = np.hstack([euclid, skull[:, None]])
        dist[lost] = euclid

    if feature_side is not None:
        side = np.asarray(feature_side).astype(np.int8).ravel()
        if side.shape != (n_feat,):
            raise ValueError(f"`feature_side` must have shape ({n_feat},), got {side.shape}")
        vside = np.zeros(n_vert, np.int8)
        for name in UPPER_REGIONS:
            if name in regions:
                vside[_check_ids(regions[name], n_vert, f"regions[{name!r}]")] = 1
        for name in LOWER_REGIONS:
            if name in regions:
                vside[_check_ids(regions[name], n_vert, f"regions[{name!r}]")] = -1
        forbidden = (vside[:, None] * side[None, :]) < 0  # opposite sides of the seam
        dist[:, :n_feat][forbidden] = np.inf
    if rigid.size:
        dist[rigid] = np.inf
        dist[rigid, -1] = 0.0

    w = _falloff_weights(dist, 1 if falloff == "nearest" else int(k), falloff)
    return w[:, :n_feat]


def build_rig(
    vertices: np.ndarray,
    faces: np.ndarray,
    feature_points: np.ndarray,
    feature_vertex: np.ndarray,
    feature_markers: Sequence[str],
    *,
    regions: Mapping[str, np.ndarray] | None = None,
    k: int = 4,
    falloff: str = "shepard",
    lip_seam: bool = True,
) -> Rig:
    """Weights plus everything rig.npz stores, from a character's arrays."""
    vertices, faces = _check_mesh(vertices, faces)
    feature_points = np.asarray(feature_points, dtype=np.float64)
    feature_vertex = _check_ids(feature_vertex, vertices.shape[0], "feature_vertex")
    n_feat = feature_vertex.shape[0]
    if feature_points.shape != (n_feat, 3):
        raise ValueError(
            f"`feature_points` must have shape ({n_feat}, 3), got {feature_points.shape}"
        )
    if len(feature_markers) != n_feat:
        raise ValueError(f"`feature_markers` must have {n_feat} labels, got {len(feature_markers)}")
    ids, counts = np.unique(feature_vertex, return_counts=True)
    if (counts > 1).any():
        # two joints on one vertex would share one weight column: neither moves it alone
        shared = int(ids[counts > 1][0])
        who = [str(feature_markers[i]) for i in np.flatnonzero(feature_vertex == shared)]
        raise ValueError(
            f"`feature_vertex` must be distinct: feature points {who} share vertex {shared}"
        )
    regions = dict(regions or {})
    w = skinning_weights(
        vertices, faces, feature_vertex,
        feature_side=feature_sides(feature_markers) if lip_seam else None,
        regions=regions, k=k, falloff=falloff,
    )
    weights = w.astype(np.float32)
    names = tuple(regions)
    vertex_region = np.full(vertices.shape[0], -1, np.int8)
    for i, name in enumerate(names):  # later regions win where they overlap
        vertex_region[_check_ids(regions[name], vertices.shape[0], f"regions[{name!r}]")] = i
    return Rig(
        rest_vertices=vertices,
        faces=faces.astype(np.int32),
        feature_points=feature_points,
        weights=weights,
        static_weight=np.clip(1.0 - w.sum(axis=1), 0.0, 1.0).astype(np.float32),
        feature_vertex=feature_vertex,
        vertex_region=vertex_region,
        region_names=names,
    )


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Character partition: load the character, write rig.npz.

    Raises
    ------
    InputError
        the manifest does not load, a feature point is off the surface, or the mesh cannot be
        rigged (face indices out of range, two feature points on one vertex): names the file.
    StageError
        a bad ``k`` or ``falloff`` parameter.
    """
    from pipeline.characters.manifest import load_character

    if ctx.character is None:
        raise StageError("rig", ctx.item, "no character in the item context")
    path = ctx.inputs.get("manifest") or ctx.character.get("manifest")
    try:
        char = load_character(path)
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(path, f"cannot load character: {exc}") from exc
    _check_on_surface(char, path)
    params = ctx.params
    falloff = str(params.get("falloff", "shepard"))
    if falloff not in FALLOFFS:
        raise StageError("rig", ctx.item, f"parameter falloff must be one of {sorted(FALLOFFS)}")
    if int(params.get("k", 4)) < 1:
        raise StageError("rig", ctx.item, f"parameter k must be >= 1, got {params.get('k')}")
    try:
        rig = build_rig(
            char.vertices, char.faces, char.feature_points, char.feature_vertex,
            char.feature_markers, regions=char.regions, k=int(params.get("k", 4)),
            falloff=falloff, lip_seam=bool(params.get("lip_seam", True)),
        )
    except ValueError as exc:
        # the parameters are checked above: what is left is the character's mesh or its points
        mesh = char.mesh_path or path
        raise InputError(mesh, f"cannot rig the character {char.name!r}: {exc}") from exc
    meta = {
        "character": char.name,
        "feature_names": list(char.feature_names),
        "feature_markers": list(char.feature_markers),
        "units": char.units,
        "meters_per_unit": float(char.meters_per_unit),
        "up_axis": char.up_axis,
        "regions": list(rig.region_names),
        "camera": char.camera,
        # The map itself depends on the take's actor neutral, so retarget fits it per sentence.
        "rbf": {"fitted_in": "retarget"},
        "skinning": {
            "k": int(params.get("k", 4)),
            "falloff": str(params.get("falloff", "shepard")),
            "lip_seam": bool(params.get("lip_seam", True)),
            "distance": "mesh edge graph (dijkstra)",
            "static_joint": "skull: weight 1 - sum(weights) = static_weight",
        },
    }
    save_npz(
        ctx.out_dir / "rig.npz", meta,
        rest_vertices=rig.rest_vertices, faces=rig.faces, feature_points=rig.feature_points,
        weights=rig.weights, static_weight=rig.static_weight, feature_vertex=rig.feature_vertex,
        vertex_region=rig.vertex_region,
    )
    nnz = (rig.weights > 0).sum(axis=1)
    return {
        "vertices": int(rig.rest_vertices.shape[0]),
        "feature_points": int(rig.feature_points.shape[0]),
        "max_influences": int(nnz.max()),
        "rigid_vertices": int((rig.static_weight >= 1.0).sum()),
    }


def _check_on_surface(char: Any, path: Any) -> None:
    """Feature points given as coordinates must lie on the mesh (as ``character check`` demands)."""
    from pipeline.characters.manifest import _SURFACE_TOLERANCE

    diag = float(np.linalg.norm(np.ptp(char.vertices, axis=0)))
    tol = _SURFACE_TOLERANCE * diag
    off = [f"{name!r} ({d:.4g} {char.units})" for name, d in zip(char.feature_names, char.snap_distance, strict=True)
           if d > tol]
    if off:
        raise InputError(path, f"feature point(s) off the mesh surface (tolerance {tol:.3g} {char.units}): "
                               + ", ".join(off[:5]) + (f" and {len(off) - 5} more" if len(off) > 5 else ""))


def _falloff_weights(dist: np.ndarray, k: int, falloff: str) -> np.ndarray:
    """Normalised weights from ``dist (V, C)`` (inf = excluded) over the k nearest candidates."""
    n_vert, n_cand = dist.shape
    if k < n_cand:
        part = np.partition(dist, k, axis=1)
        radius = part[:, k]                     # (k+1)-th nearest: weights reach 0 there
        kth = part[:, k - 1]
    else:
        radius = np.full(n_vert, np.inf)
        kth = dist.max(axis=1)
    keep = np.isfinite(dist) & (dist <= kth[:, None]) & (dist < radius[:, None])
    with np.errstate(divide="ignore", invalid="ignore"):
        if falloff == "nearest":
            w = (dist == dist.min(axis=1, keepdims=True)) & np.isfinite(dist)
            w = w.astype(np.float64)
        elif falloff == "linear":
            w = np.where(keep, 1.0 - dist / radius[:, None], 0.0)
            w = np.where(keep & ~np.isfinite(radius)[:, None], 1.0, w)
        else:  # shepard
            w = np.where(keep, (1.0 / dist - 1.0 / radius[:, None]) ** 2, 0.0)
    # A vertex sitting on a candidate takes it whole.
    hit = keep & (dist == 0.0)
    rows = hit.any(axis=1)
    w[rows] = hit[rows] / hit[rows].sum(axis=1, keepdims=True)
    total = w.sum(axis=1, keepdims=True)
    np.divide(w, total, out=w, where=total > 0)
    return w


def _edge_graph(vertices: np.ndarray, faces: np.ndarray) -> scipy.sparse.csr_matrix:
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    edges = edges[edges[:, 0] != edges[:, 1]]
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    # Coincident vertices (welded seams) must stay connected: a zero weight means "no edge".
    length = np.maximum(length, 1e-12 * max(float(np.ptp(vertices)), 1.0))
    n = vertices.shape[0]
    return scipy.sparse.csr_matrix((length, (edges[:, 0], edges[:, 1])), shape=(n, n))


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"`vertices` must have shape (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"`faces` must be an integer array of shape (T, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= vertices.shape[0]):
        raise ValueError(f"`faces` must index vertices 0..{vertices.shape[0] - 1}")
    return vertices, faces.astype(np.int64)


def _check_ids(ids: np.ndarray, n: int, name: str) -> np.ndarray:
    ids = np.asarray(ids).astype(np.int64).ravel()
    if ids.size and (ids.min() < 0 or ids.max() >= n):
        raise ValueError(f"`{name}` must hold vertex ids in 0..{n - 1}")
    return ids
