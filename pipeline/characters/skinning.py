"""Skinning: weights of a character's vertices to its feature points, and the deformation.

Shapes: ``vertices (V, 3)``, ``faces (T, 3)`` int, ``feature_vertex (K,)`` int (vertex id of each
feature point), ``weights (V, K)`` float in [0, 1], ``displacements (F, K, 3)``, deformed
``(F, V, 3)`` float32.

Weights (lab paper ``000_*`` eq. 4 needs ``W_i in [0, 1]``, ``sum_i W_i = 1``):

1. Distances are measured over the surface: Dijkstra on the mesh edge graph
   (:mod:`pipeline.characters.meshgraph`, edge length weights), so the two sides of a mouth slit
   are far apart even where they touch in space. Vertices on a component with no feature point
   fall back to straight-line distance.
2. ``falloff="nearest"`` is the clustering paper's hard feature-point clusters (``001_*`` eq.
   7-8): a vertex belongs to its nearest feature point. The default ``"shepard"`` blends the
   ``k`` nearest with Franke-Little modified Shepard weights ``((R - d) / (R d))^2``, ``R`` the
   distance to the (k+1)-th nearest, normalised: continuous everywhere (a feature point's weight
   reaches 0 exactly when it leaves the k nearest), 1 at the feature point's own vertex.
   ``"linear"`` uses ``1 - d / R``. Where the k nearest are all as far as the (k+1)-th (with
   ``k = 1``: the two nearest at one distance) both give 0, and the nearest share the vertex
   equally, as with ``"nearest"``.
3. Lip seam: a vertex on the upper-lip side (region ``upper_lip``) takes no weight from
   lower-side feature points and a vertex on the lower side (``lower_lip``, ``jaw``) none from
   upper-side ones (:func:`feature_sides`), so the mouth opens.
4. Rigid regions (``rigid_skull``): an implicit static *skull* joint with zero displacement
   competes in the blend like a feature point (its distance is the surface distance to the
   nearest rigid vertex). Rigid vertices get skull weight 1, i.e. a zero row in ``weights``.
   The skull's weight is ``1 - weights.sum(axis=1)`` (stored as ``static_weight`` in the
   :class:`pipeline.artifacts.Rig`): rows of ``[weights, static_weight]`` sum to 1 and vertices
   away from the skull have rows of ``weights`` summing to 1. Because its displacement is 0 it
   adds nothing to ``v_f = v_0 + sum_i W_i d_if`` and :func:`deform` needs no extra column. A
   consumer that needs every joint explicit (UsdSkel does not renormalise) uses
   :func:`with_static_joint`, which names it :data:`STATIC_JOINT`.
5. Negligible weights are pruned (:func:`prune_weights`, ``RigParams.prune_below``, default
   :data:`PRUNE_BELOW` = 1e-4 of the vertex's total weight): the falloff reaches 0 smoothly, so
   a blend leaves weights as small as 1e-16, and ``1 - sum`` leaves the skull a rounding residue
   of 1e-16 on vertices it does not reach. Stored, each is one more influence per vertex for
   every consumer (Blender's USD importer drops weights under about 1e-5 and keeps the rest,
   engines cap vertices at 4 or 8 influences). The vertex's other weights are scaled so its
   total (static weight included) is unchanged; on the shipped characters and the sample's
   sentences no vertex moves by more than 1.7e-4 of the largest feature point displacement
   (5.6e-4 cm on the serpent; README, Skinning).
   ``RigParams.max_influences`` also keeps only the N largest weights per vertex (the skull
   counting as one), renormalised the same way: the one place the influences are capped, so
   every consumer (``deform``, the USD rig, the renders) uses the same weights.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse
from scipy.spatial.distance import cdist

from pipeline.artifacts import Rig
from pipeline.characters import meshgraph
from pipeline.characters.model import Character
from pipeline.params import StageParams, param

__all__ = [
    "FALLOFFS",
    "LOWER_REGIONS",
    "PRUNE_BELOW",
    "RIGID_REGION",
    "STATIC_JOINT",
    "UPPER_REGIONS",
    "RigParams",
    "build_rig",
    "deform",
    "feature_sides",
    "prune_weights",
    "skinning_weights",
    "with_static_joint",
]

FALLOFFS = frozenset({"nearest", "linear", "shepard"})
UPPER_REGIONS = ("upper_lip",)
LOWER_REGIONS = ("lower_lip", "jaw")
RIGID_REGION = "rigid_skull"
STATIC_JOINT = "static_skull"   # the joint of the rig's rigid region: never moves
# Weights under this share of a vertex's total are dropped (module docstring, point 5): 10x above
# Blender's ~1e-5 cut, so what Blender imports is what the rig holds, and ~40x under an 8-bit
# engine weight's step (1/255), which would round them away anyway.
PRUNE_BELOW = 1e-4

# Marker label prefixes of the lower side of the mouth seam; mouth corners and cheeks (puffers)
# sit on the seam and may drive both lips; everything else is above the mouth.
_LOWER_PREFIXES = ("LIP_LO", "CHIN", "JAW")
_BOTH_PREFIXES = ("MOUTH_CORNER", "PUFF", "EAR")

# Bytes of one block's product in deform: small enough to stay in L2 while it is interleaved
# into the (F, V, 3) output (16 frames of a 10,000-vertex mesh).
_DEFORM_BLOCK_BYTES = 2 << 20


@dataclass(frozen=True)
class RigParams(StageParams):
    """Parameters of the ``rig`` stage (``stage_parameters.rig`` / a character's ``parameters.rig``)."""

    k: int = param(4, help="feature points blended per vertex (top-k; weights are 0 beyond)", min=1)
    falloff: str = param("shepard", help="shepard | linear | nearest (nearest = the clustering paper's hard "
                                         "clusters)", choices=FALLOFFS)
    lip_seam: bool = param(True, help="upper-lip vertices never follow lower-side feature points, and back")
    prune_below: float = param(PRUNE_BELOW, help="weights under this share of the vertex's total weight are set "
                                                 "to 0 and the rest renormalised (0: keep every nonzero weight)",
                               min=0.0, max=0.01)
    max_influences: int | None = param(None, help="null: no cap; an int keeps the N largest weights per vertex "
                                                  "(the static skull counting as one), renormalised; engines "
                                                  "expect 4 or 8", min=1)


def feature_sides(feature_markers: Sequence[str]) -> np.ndarray:
    """Side of the mouth seam of each feature point from the role (Table 1 label) of the marker
    driving it; a marker without a role (``"?label"``) counts as upper.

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

    Raises
    ------
    ValueError
        Unknown ``falloff``, ``k < 1``, bad shapes or vertex ids out of range.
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

    graph = meshgraph.edge_graph(vertices, faces)
    dist = _candidate_distances(vertices, graph, feature_vertex, rigid)
    if feature_side is not None:
        forbidden = _across_the_seam(feature_side, regions, n_vert, n_feat)
        dist[:, :n_feat][forbidden] = np.inf
    if rigid.size:
        dist[rigid] = np.inf
        dist[rigid, -1] = 0.0

    w = _falloff_weights(dist, 1 if falloff == "nearest" else int(k), falloff)
    return w[:, :n_feat]


def prune_weights(
    weights: np.ndarray,
    static_weight: np.ndarray | None = None,
    *,
    threshold: float = PRUNE_BELOW,
    max_influences: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Drop negligible weights (and those past the ``max_influences`` largest) per vertex.

    The static skull's weight is one influence like a feature point's. A weight is dropped when
    it is under ``threshold`` times the vertex's total weight, or not among the vertex's
    ``max_influences`` largest (ties kept in joint order); the vertex's largest weight is always
    kept. The kept weights are scaled so that the vertex's total is what it was.

    Parameters
    ----------
    weights : (V, K) array_like
        Feature point weights, >= 0.
    static_weight : (V,) array_like, optional
        The static skull joint's weight (0 when None).
    threshold : float
        In [0, 1); 0 drops nothing but exact zeros.
    max_influences : int, optional
        At most this many nonzero weights per vertex, the skull included (None: no cap).

    Returns
    -------
    weights : (V, K) float64 ndarray
    static_weight : (V,) float64 ndarray
        Rows of ``[weights, static_weight]`` have the input's totals (to float64 rounding).

    Raises
    ------
    ValueError
        Bad shapes, negative or non-finite weights, ``threshold`` outside [0, 1),
        ``max_influences < 1``.

    Examples
    --------
    >>> w, s = prune_weights([[0.6, 0.39995, 0.00005]], [0.0], threshold=1e-4)
    >>> w.round(6).tolist(), s.tolist()
    ([[0.60003, 0.39997, 0.0]], [0.0])
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2:
        raise ValueError(f"`weights` must have shape (V, K), got {w.shape}")
    n_vert = w.shape[0]
    s = np.zeros(n_vert) if static_weight is None else np.asarray(static_weight, dtype=np.float64)
    if s.shape != (n_vert,):
        raise ValueError(f"`static_weight` must have shape ({n_vert},), got {s.shape}")
    if not 0.0 <= threshold < 1.0:
        raise ValueError(f"`threshold` must be in [0, 1), got {threshold}")
    if max_influences is not None and int(max_influences) < 1:
        raise ValueError(f"`max_influences` must be >= 1 or None, got {max_influences}")
    full = np.hstack([w, s[:, None]])                                   # (V, K + 1), skull last
    if not np.isfinite(full).all() or (full < 0).any():
        raise ValueError("`weights` and `static_weight` must be finite and >= 0")
    total = full.sum(axis=1)
    keep = (full > 0) & (full >= threshold * total[:, None])
    if max_influences is not None and int(max_influences) < full.shape[1]:
        order = np.argsort(-full, axis=1, kind="stable")
        rank = np.empty_like(order)
        np.put_along_axis(rank, order, np.arange(full.shape[1])[None], axis=1)
        keep &= rank < int(max_influences)
    keep[np.arange(n_vert), full.argmax(axis=1)] |= total > 0           # never an empty row
    kept = np.where(keep, full, 0.0)
    kept_total = kept.sum(axis=1)
    scale = np.divide(total, kept_total, out=np.zeros_like(total), where=kept_total > 0)
    kept *= scale[:, None]
    return kept[:, :-1], kept[:, -1]


def _candidate_distances(
    vertices: np.ndarray, graph: scipy.sparse.csr_matrix, feature_vertex: np.ndarray, rigid: np.ndarray
) -> np.ndarray:
    """``(V, K)`` surface distances to the feature points, plus a last column to the nearest
    rigid vertex when there are rigid vertices (the skull joint)."""
    cand = [meshgraph.graph_distances(graph, feature_vertex).T]  # (V, K)
    if rigid.size:
        cand.append(meshgraph.graph_distances(graph, rigid, min_only=True)[:, None])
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
    return dist


def _across_the_seam(
    feature_side: np.ndarray, regions: Mapping[str, np.ndarray], n_vert: int, n_feat: int
) -> np.ndarray:
    """``(V, K)`` bool: vertex and feature point on opposite sides of the mouth seam."""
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
    return (vside[:, None] * side[None, :]) < 0


def build_rig(character: Character, params: RigParams | None = None) -> Rig:
    """The character's rig artifact: weights, the static skull's weight, regions, metadata.

    Parameters
    ----------
    character : Character
        Its ``regions`` drive the lip seam and the rigid skull; ``feature_markers`` the seam
        sides (with ``params.lip_seam``).
    params : RigParams, optional
        Defaults when None. Its ``prune_below`` and ``max_influences`` go to :func:`prune_weights`.

    Returns
    -------
    Rig
        ``weights`` float32 (V, K), ``static_weight`` float32 (V,) (both pruned: no weight under
        ``prune_below`` of its vertex's total, at most ``max_influences`` nonzero per row of
        ``[weights, static_weight]``), ``faces`` int32, ``vertex_region``
        int8 (index into ``regions``, later regions winning where they overlap, -1 none).

    Raises
    ------
    ValueError
        The mesh or the feature points cannot be rigged: bad shapes, face or vertex ids out of
        range, two feature points on one vertex.
    """
    params = params or RigParams()
    vertices, faces = _check_mesh(character.vertices, character.faces)
    feature_points, feature_vertex = _check_features(character, vertices.shape[0])
    regions = dict(character.regions)
    w = skinning_weights(
        vertices, faces, feature_vertex,
        feature_side=feature_sides(character.roles) if params.lip_seam else None,
        regions=regions, k=params.k, falloff=params.falloff,
    )
    w, static = prune_weights(w, np.clip(1.0 - w.sum(axis=1), 0.0, 1.0), threshold=params.prune_below,
                              max_influences=params.max_influences)
    names = tuple(regions)
    vertex_region = np.full(vertices.shape[0], -1, np.int8)
    for i, name in enumerate(names):  # later regions win where they overlap
        vertex_region[_check_ids(regions[name], vertices.shape[0], f"regions[{name!r}]")] = i
    return Rig(
        rest_vertices=vertices,
        faces=faces.astype(np.int32),
        feature_points=feature_points,
        weights=w.astype(np.float32),
        static_weight=static.astype(np.float32),
        feature_vertex=feature_vertex,
        vertex_region=vertex_region,
        character=character.name,
        feature_names=tuple(character.feature_names),
        feature_markers=tuple(character.feature_markers),
        units=character.units,
        meters_per_unit=float(character.meters_per_unit),
        up_axis=character.up_axis,
        regions=names,
        camera=dict(character.camera),
        # The map itself depends on the take's actor neutral, so retarget fits it per sentence.
        rbf={"fitted_in": "retarget"},
        skinning=_skinning_record(params),
    )


def _skinning_record(params: RigParams) -> dict[str, Any]:
    return {
        "k": params.k,
        "falloff": params.falloff,
        "lip_seam": params.lip_seam,
        "prune_below": params.prune_below,
        "max_influences": params.max_influences,
        "distance": "mesh edge graph (dijkstra)",
        "static_joint": "skull: weight 1 - sum(weights) = static_weight",
    }


def _check_features(character: Character, n_vert: int) -> tuple[np.ndarray, np.ndarray]:
    feature_points = np.asarray(character.feature_points, dtype=np.float64)
    feature_vertex = _check_ids(character.feature_vertex, n_vert, "feature_vertex")
    markers = character.feature_markers
    n_feat = feature_vertex.shape[0]
    if feature_points.shape != (n_feat, 3):
        raise ValueError(f"`feature_points` must have shape ({n_feat}, 3), got {feature_points.shape}")
    if len(markers) != n_feat:
        raise ValueError(f"`feature_markers` must have {n_feat} labels, got {len(markers)}")
    if len(character.feature_names) != n_feat:
        raise ValueError(f"`feature_names` must have {n_feat} names, got {len(character.feature_names)}")
    ids, counts = np.unique(feature_vertex, return_counts=True)
    if (counts > 1).any():
        # two joints on one vertex would share one weight column: neither moves it alone
        shared = int(ids[counts > 1][0])
        who = [str(markers[i]) for i in np.flatnonzero(feature_vertex == shared)]
        raise ValueError(f"`feature_vertex` must be distinct: feature points {who} share vertex {shared}")
    return feature_points, feature_vertex


def with_static_joint(rig: Rig) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Every joint explicit: the feature points plus, when the rig has a rigid region, the
    static skull joint (:data:`STATIC_JOINT`, at the rest mesh's centroid, weight ``static_weight``).

    Returns
    -------
    weights : (V, J) ndarray
        ``rig.weights`` with the static joint's column appended (J = K + 1) or as they are (J = K).
    joint_positions : (J, 3) float64 ndarray
    joint_names : list of J str
        The feature names (``fp00``, ``fp01``, ... when the rig has none).
    """
    weights, positions = rig.weights, rig.feature_points
    names = list(rig.feature_names or [f"fp{i:02d}" for i in range(len(positions))])
    static = rig.static_weight
    if static is not None and float(np.max(static, initial=0.0)) > 0.0:
        weights = np.concatenate([weights, static[:, None].astype(weights.dtype)], axis=1)
        positions = np.concatenate([positions, rig.rest_vertices.mean(axis=0)[None]])
        names.append(STATIC_JOINT)
    return weights, positions, names


def deform(
    rest_vertices: np.ndarray,
    weights: np.ndarray,
    displacements: np.ndarray,
    *,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Linear blend skinning by translation: ``v_f = v_0 + sum_i W_i d_if`` for every frame.

    One BLAS product ``[W | v0] (V, K+3) @ [d ; I] (K+3, 3 Fb)`` per block of Fb frames (Fb ~ 16
    for V = 10,000), interleaved into the output; no Python loop per frame. Dense weights on
    purpose: for K ~ 33 one BLAS product beats scipy's sparse top-k product several times over
    (benchmarks/bench_retarget.py).

    Parameters
    ----------
    rest_vertices : (V, 3) array_like
    weights : (V, K) array_like
    displacements : (F, K, 3) array_like
    out : (F, V, 3) float32 ndarray, optional
        Preallocated C-contiguous result.

    Returns
    -------
    (F, V, 3) float32 ndarray
    """
    rest = np.asarray(rest_vertices, dtype=np.float32)
    w = np.asarray(weights, dtype=np.float32)
    d = np.asarray(displacements, dtype=np.float32)
    if rest.ndim != 2 or rest.shape[1] != 3:
        raise ValueError(f"`rest_vertices` must have shape (V, 3), got {rest.shape}")
    n_vert = rest.shape[0]
    if w.ndim != 2 or w.shape[0] != n_vert:
        raise ValueError(f"`weights` must have shape ({n_vert}, K), got {w.shape}")
    n_feat = w.shape[1]
    if d.ndim != 3 or d.shape[1:] != (n_feat, 3):
        raise ValueError(f"`displacements` must have shape (F, {n_feat}, 3), got {d.shape}")
    n_frames = d.shape[0]
    if out is None:
        out = np.empty((n_frames, n_vert, 3), np.float32)
    elif out.shape != (n_frames, n_vert, 3) or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(f"`out` must be a C-contiguous float32 array of shape {(n_frames, n_vert, 3)}")
    # Rest positions folded into the product: [W | v0] (V, K+3) times [d_f ; I3] per frame.
    w_aug = np.ascontiguousarray(np.hstack([w, rest]))                     # (V, K + 3)
    d_aug = np.empty((n_feat + 3, n_frames, 3), np.float32)                # columns (f, c)
    d_aug[:n_feat] = d.transpose(1, 0, 2)
    d_aug[n_feat:] = np.eye(3, dtype=np.float32)[:, None, :]
    d_aug = d_aug.reshape(n_feat + 3, n_frames * 3)
    # A block's product is (V, Fb, 3); it is interleaved into (Fb, V, 3) as a 2-D transpose of
    # 12-byte (x, y, z) items while it is still in cache.
    out_xyz = out.view(np.dtype((np.void, 12)))[..., 0]                     # (F, V)
    block = max(1, _DEFORM_BLOCK_BYTES // max(1, 12 * n_vert))
    for f0 in range(0, n_frames, block):
        f1 = min(n_frames, f0 + block)
        prod = w_aug @ d_aug[:, 3 * f0:3 * f1]                             # (V, 3 (f1 - f0))
        prod_xyz = prod.reshape(n_vert, f1 - f0, 3).view(np.dtype((np.void, 12)))[..., 0]
        np.copyto(out_xyz[f0:f1], prod_xyz.T)
    return out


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
    nearest = (dist == dist.min(axis=1, keepdims=True)) & np.isfinite(dist)
    with np.errstate(divide="ignore", invalid="ignore"):
        if falloff == "nearest":
            w = nearest.astype(np.float64)
        elif falloff == "linear":
            w = np.where(keep, 1.0 - dist / radius[:, None], 0.0)
            w = np.where(keep & ~np.isfinite(radius)[:, None], 1.0, w)
        else:  # shepard
            w = np.where(keep, (1.0 / dist - 1.0 / radius[:, None]) ** 2, 0.0)
    # A vertex sitting on a candidate takes it whole.
    hit = keep & (dist == 0.0)
    rows = hit.any(axis=1)
    w[rows] = hit[rows] / hit[rows].sum(axis=1, keepdims=True)
    # The k nearest all as far as the (k+1)-th (k = 1: the two nearest at one distance; 1-2
    # vertices on 4 of the 6 shipped characters): the falloff gives each 0, so the nearest share
    # the vertex equally (as "nearest" does) instead of leaving it to the static skull.
    tied = ~w.any(axis=1)
    w[tied] = nearest[tied]
    total = w.sum(axis=1, keepdims=True)
    np.divide(w, total, out=w, where=total > 0)
    return w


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
