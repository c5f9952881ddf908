"""Character manifests: loading the mesh, snapping feature points, checking a character.

A character manifest (``manifests/characters/<name>.yaml``, schema
``schemas/character.schema.json``) names a mesh, feature points on it (3D coordinates snapped
to the surface, or vertex ids), the actor marker that drives each feature point, deformation
regions (vertex ids, rules, or ``automatic``), a render camera and the units.

- :func:`load_character` validates a manifest and returns the frozen :class:`Character`;
- :func:`check_character` collects findings (``ok``, ``errors``, ``warnings``, ``summary``);
- :func:`init_character` writes a manifest for any mesh by fitting :data:`NEUTRAL_FACE_MM`.

Shapes: ``vertices (V, 3)`` float64, ``faces (T, 3)`` int, ``feature_points (K, 3)`` float64.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import yaml

from pipeline.errors import InputError, ManifestError
from pipeline.mocap import markerset

__all__ = [
    "FACINGS",
    "MESH_SUFFIXES",
    "NEUTRAL_FACE_MM",
    "REGION_NAMES",
    "Character",
    "build_regions",
    "check_character",
    "format_check",
    "init_character",
    "load_character",
    "load_mesh",
    "read_character_manifest",
]


@dataclass(frozen=True)
class Character:
    name: str
    vertices: np.ndarray  # (V, 3) float64, character units
    faces: np.ndarray  # (T, 3) int64
    feature_names: tuple[str, ...]  # (K,)
    feature_points: np.ndarray  # (K, 3) float64, on the surface
    feature_vertex: np.ndarray  # (K,) int64, nearest vertex of each feature point
    feature_markers: tuple[str, ...]  # (K,) actor marker label driving each feature point
    regions: dict[str, np.ndarray] = field(default_factory=dict)  # name -> vertex ids
    camera: dict[str, Any] = field(default_factory=dict)
    units: str = "cm"
    meters_per_unit: float = 0.01
    up_axis: str = "Y"
    manifest: str = ""  # absolute path of the manifest
    mesh_path: str = ""  # absolute path of the mesh file
    facing: str = "+Z"  # axis the face looks along
    snap_distance: np.ndarray = field(
        default_factory=lambda: np.zeros(0)
    )  # (K,) manifest point to surface


REGION_NAMES: tuple[str, ...] = ("upper_lip", "lower_lip", "jaw", "brows", "eyelids", "rigid_skull")
MESH_SUFFIXES = frozenset(
    {".obj", ".ply", ".glb", ".gltf", ".stl", ".off", ".usd", ".usda", ".usdc"}
)
FACINGS = frozenset({"+X", "-X", "+Y", "-Y", "+Z", "-Z"})
_USD_SUFFIXES = frozenset({".usd", ".usda", ".usdc"})
_SURFACE_TOLERANCE = 0.005  # feature point to surface, as a fraction of the bounding-box diagonal

_UPPER_LIP = ("LIP_UP_MID", "LIP_UP_L", "LIP_UP_R")
_LOWER_LIP = ("LIP_LO_MID", "LIP_LO_L", "LIP_LO_R")
_CORNERS = ("MOUTH_CORNER_L", "MOUTH_CORNER_R")
_JAW = (*_LOWER_LIP, "CHIN", "JAW_L", "JAW_R")
_BROWS = markerset.AREAS["eyebrow"]
_LIDS = markerset.AREAS["eyelids"]

NEUTRAL_FACE_MM = markerset.NEUTRAL_FACE_MM   # the actor's neutral face (pipeline/markerset.py)


# --------------------------------------------------------------------------------------------
# Mesh I/O (the one place that talks to trimesh's and pxr's layouts)


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh, keeping the file's vertex order.

    Parameters
    ----------
    path : OBJ, PLY, GLB/glTF, STL, OFF (trimesh) or USD/USDA/USDC (pxr; every ``UsdGeom.Mesh``
        in world space, polygons fan-triangulated).

    Returns
    -------
    vertices : (V, 3) float64
    faces : (T, 3) int64

    Raises
    ------
    InputError
        The file is missing, cannot be parsed or holds no triangles.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(
            path, f"unsupported mesh format {suffix!r}; expected one of {sorted(MESH_SUFFIXES)}"
        )
    if not path.is_file():
        raise InputError(path, "mesh file not found")
    try:
        if suffix in _USD_SUFFIXES:
            vertices, faces = _load_usd(path)
        elif suffix == ".obj":
            vertices, faces = _load_obj(path)
        else:
            import trimesh

            loaded = trimesh.load(str(path), process=False, force="mesh")
            vertices = np.asarray(loaded.vertices)  # type: ignore[attr-defined]
            faces = np.asarray(loaded.faces)  # type: ignore[attr-defined]
    except InputError:
        raise
    except Exception as exc:  # any parser failure is a bad input file
        raise InputError(path, f"cannot read mesh: {exc}") from exc
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0 or len(vertices) < 3:
        raise InputError(path, "mesh has no triangles")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(path, "mesh faces index vertices that do not exist")
    if not np.isfinite(vertices).all():
        raise InputError(path, "mesh has non-finite vertex coordinates")
    return vertices, faces


def _load_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    # trimesh.load would load the materials (and needs PIL for textures); geometry is enough.
    import trimesh

    with open(path, "rb") as fh:
        kwargs = trimesh.exchange.obj.load_obj(
            fh, skip_materials=True, maintain_order=True, group_material=False
        )
    vertices, faces, offset = [], [], 0
    for geometry in kwargs["geometry"].values():
        v = np.asarray(geometry["vertices"], dtype=np.float64)
        vertices.append(v)
        faces.append(np.asarray(geometry["faces"], dtype=np.int64) + offset)
        offset += len(v)
    if not vertices:
        raise InputError(path, "OBJ file holds no geometry")
    return np.concatenate(vertices), np.concatenate(faces)


def _load_usd(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise InputError(path, "cannot open USD stage")
    vertices, faces, offset = [], [], 0
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(prim)
        points = np.asarray(mesh.GetPointsAttr().Get() or [], dtype=np.float64).reshape(-1, 3)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get() or [], dtype=np.int64)
        indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get() or [], dtype=np.int64)
        if len(points) == 0 or len(counts) == 0:
            continue
        xf = np.asarray(
            UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
        )
        points = points @ xf[:3, :3] + xf[3, :3]  # USD matrices act on row vectors
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        tris = [
            indices[[s, s + k, s + k + 1]]
            for s, n in zip(starts, counts, strict=True)
            for k in range(1, n - 1)
        ]
        vertices.append(points)
        faces.append(np.asarray(tris, dtype=np.int64).reshape(-1, 3) + offset)
        offset += len(points)
    if not vertices:
        raise InputError(path, "USD file holds no UsdGeom.Mesh with faces")
    return np.concatenate(vertices), np.concatenate(faces)


# --------------------------------------------------------------------------------------------
# Manifest reading


def read_character_manifest(path: str | Path) -> dict[str, Any]:
    """Read and validate a character manifest; return it as a dict with paths made absolute.

    The dict is the manifest plus ``manifest`` (absolute path of the file) and ``mesh``
    (absolute path of the mesh). Checks beyond the schema: the mesh file exists and has a known
    suffix, every ``markers`` key is a label of :mod:`pipeline.mocap.markerset` and every value names
    a feature point, and every feature point named by a region rule exists.

    Raises
    ------
    ManifestError
        Naming the file, the key path and what was expected.
    """
    from pipeline.engine.manifests import load_yaml, validate

    path = Path(path).resolve()
    doc = load_yaml(path)
    validate(doc, "character.schema.json", path)
    mesh = Path(doc["mesh"])
    mesh = (mesh if mesh.is_absolute() else path.parent / mesh).resolve()
    if mesh.suffix.lower() not in MESH_SUFFIXES:
        raise ManifestError(
            path,
            "mesh",
            f"unsupported mesh format {mesh.suffix!r}; expected one of "
            f"{', '.join(sorted(MESH_SUFFIXES))}",
        )
    if not mesh.is_file():
        raise ManifestError(path, "mesh", f"mesh file not found: {mesh}")
    features = doc["feature_points"]
    for label, feature in doc["markers"].items():
        if label not in markerset.LABELS:
            raise ManifestError(
                path,
                f"markers.{label}",
                f"unknown marker label {label!r}; expected one of the 37 labels of "
                "pipeline/markerset.py (e.g. LIP_UP_MID, MOUTH_CORNER_L)",
            )
        if feature not in features:
            raise ManifestError(
                path,
                f"markers.{label}",
                f"feature point {feature!r} is not defined under feature_points",
            )
    for region, rule in doc.get("regions", {}).items():
        if not isinstance(rule, dict):
            continue
        for key in ("of", "closer_than"):
            names = rule.get(key, [])
            if names == "all":
                continue
            for i, name in enumerate(names):
                if name not in features:
                    raise ManifestError(
                        path,
                        f"regions.{region}.{key}[{i}]",
                        f"feature point {name!r} is not defined under feature_points",
                    )
    out = dict(doc)
    out["manifest"] = str(path)
    out["mesh"] = str(mesh)
    return out


# --------------------------------------------------------------------------------------------
# Geometry helpers


def _edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _graph(vertices: np.ndarray, faces: np.ndarray) -> scipy.sparse.csr_matrix:
    e = _edges(faces)
    length = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1) + 1e-12
    n = len(vertices)
    return scipy.sparse.coo_matrix((length, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()


def _geodesic(
    graph: scipy.sparse.csr_matrix, seeds: np.ndarray, limit: float = np.inf
) -> np.ndarray:
    """(V,) edge-path distance to the nearest seed (inf beyond ``limit`` or unreachable)."""
    if len(seeds) == 0:
        return np.full(graph.shape[0], np.inf)
    return scipy.sparse.csgraph.dijkstra(
        graph, directed=False, indices=np.unique(seeds), min_only=True, limit=limit
    )


def _euclidean(vertices: np.ndarray, points: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return np.full(len(vertices), np.inf)
    return cKDTree(points).query(vertices)[0]


def _neighbours(vertices: int, faces: np.ndarray) -> scipy.sparse.csr_matrix:
    e = _edges(faces)
    ones = np.ones(len(e), dtype=np.int8)
    adj = scipy.sparse.coo_matrix((ones, (e[:, 0], e[:, 1])), shape=(vertices, vertices))
    return (adj + adj.T).tocsr()


def _split_lips(
    vertices: np.ndarray,
    faces: np.ndarray,
    graph: scipy.sparse.csr_matrix,
    upper: np.ndarray,
    lower: np.ndarray,
    corners: np.ndarray,
    radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Upper and lower lip vertex ids, disjoint and (where the mesh allows) not edge-joined."""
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
    adj = _neighbours(len(vertices), faces)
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


def _mouth_scale(points: dict[str, np.ndarray], vertices: np.ndarray) -> float:
    """A length for region radii: the larger of lower lip to chin and 0.3 x mouth width."""
    s = 0.0
    if "LIP_LO_MID" in points and "CHIN" in points:
        s = float(np.linalg.norm(points["LIP_LO_MID"] - points["CHIN"]))
    if all(c in points for c in _CORNERS):
        s = max(s, 0.3 * float(np.linalg.norm(points["MOUTH_CORNER_L"] - points["MOUTH_CORNER_R"])))
    return s if s > 0 else 0.05 * float(np.linalg.norm(np.ptp(vertices, axis=0)))


def build_regions(
    vertices: np.ndarray,
    faces: np.ndarray,
    feature_vertex: dict[str, int],
    *,
    rules: dict[str, Any] | None = None,
    feature_labels: dict[str, str] | None = None,
) -> dict[str, np.ndarray]:
    """Resolve deformation regions to vertex id arrays.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (T, 3) int
    feature_vertex : feature point name -> vertex id
    rules : region name -> rule (see ``schemas/character.schema.json``); regions not named are
        ``automatic``.
    feature_labels : feature point name -> driving marker label (the automatic rules are written
        in marker labels; without it feature names are taken to be labels).

    Returns
    -------
    dict region name -> sorted (N,) int64 vertex ids, for every name of :data:`REGION_NAMES`.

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
    graph = _graph(vertices, faces)
    label_of = feature_labels or {name: name for name in feature_vertex}
    by_label = {label_of[name]: vid for name, vid in feature_vertex.items()}
    points = {label: vertices[vid] for label, vid in by_label.items()}
    s = _mouth_scale(points, vertices)

    def ids(labels: tuple[str, ...]) -> np.ndarray:
        return np.array([by_label[x] for x in labels if x in by_label], dtype=np.int64)

    out: dict[str, np.ndarray] = {}
    automatic = [r for r in REGION_NAMES if rules.get(r, "automatic") == "automatic"]
    if "upper_lip" in automatic or "lower_lip" in automatic:
        up, lo = _split_lips(
            vertices, faces, graph, ids(_UPPER_LIP), ids(_LOWER_LIP), ids(_CORNERS), 0.35 * s
        )
        out["upper_lip"], out["lower_lip"] = up, lo
    if "jaw" in automatic:
        jaw = ids(_JAW)
        others = np.array(
            [v for label, v in by_label.items() if label not in _JAW and label in markerset.FACE],
            dtype=np.int64,
        )
        d_jaw = _geodesic(graph, jaw, 1.2 * s)
        d_other = _geodesic(graph, others, 3.0 * s)
        out["jaw"] = (
            np.flatnonzero((d_jaw <= 1.2 * s) & (d_jaw < d_other))
            if len(jaw)
            else np.zeros(0, np.int64)
        )
    if "brows" in automatic:
        d_b = _geodesic(graph, ids(_BROWS), 0.35 * s)
        d_l = _geodesic(graph, ids(_LIDS), 0.7 * s)
        out["brows"] = np.flatnonzero((d_b <= 0.35 * s) & (d_b < d_l))
    if "eyelids" in automatic:
        lids = ids(_LIDS)
        opening = 0.0
        if "LID_UP_L" in points and "LID_LO_L" in points:
            opening = float(np.linalg.norm(points["LID_UP_L"] - points["LID_LO_L"]))
        r = max(0.15 * s, 0.6 * opening)
        out["eyelids"] = np.flatnonzero(_geodesic(graph, lids, r) <= r)
    if "rigid_skull" in automatic:
        face = ids(tuple(label for label in markerset.FACE))
        d = _euclidean(vertices, vertices[face])
        skull = np.flatnonzero(d > 1.5 * s)
        if len(skull) == 0:  # a face mask has no skull: anchor its outer rim instead
            skull = np.flatnonzero(d >= np.quantile(d, 0.9))
        out["rigid_skull"] = skull

    for name, rule in rules.items():
        if rule == "automatic":
            continue
        if isinstance(rule, list):
            out[name] = np.asarray(rule, dtype=np.int64)
            continue
        of = list(feature_vertex) if rule["of"] == "all" else rule["of"]
        seeds = np.array([feature_vertex[n] for n in of], dtype=np.int64)
        metric = rule.get("metric", "geodesic" if "within" in rule else "euclidean")
        if "within" in rule:
            r = float(rule["within"])
            d = (
                _geodesic(graph, seeds, r)
                if metric == "geodesic"
                else _euclidean(vertices, vertices[seeds])
            )
            keep = d <= r
            if rule.get("closer_than"):
                rival = np.array([feature_vertex[n] for n in rule["closer_than"]], dtype=np.int64)
                d_rival = (
                    _geodesic(graph, rival, 3 * r)
                    if metric == "geodesic"
                    else _euclidean(vertices, vertices[rival])
                )
                keep &= d < d_rival
            out[name] = np.flatnonzero(keep)
        else:
            r = float(rule["beyond"])
            d = (
                _geodesic(graph, seeds)
                if metric == "geodesic"
                else _euclidean(vertices, vertices[seeds])
            )
            out[name] = np.flatnonzero(d > r)
    return {
        name: np.unique(np.asarray(out.get(name, []), dtype=np.int64))
        for name in (*REGION_NAMES, *sorted(set(out) - set(REGION_NAMES)))
    }


def _snap(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface points (K, 3), distances (K,), nearest vertex of the hit triangle (K,)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    closest, distance, tri = trimesh.proximity.closest_point(mesh, points)
    corners = faces[tri]  # (K, 3)
    d = np.linalg.norm(vertices[corners] - closest[:, None, :], axis=2)
    nearest = corners[np.arange(len(points)), np.argmin(d, axis=1)]
    return np.asarray(closest), np.asarray(distance), nearest.astype(np.int64)


# --------------------------------------------------------------------------------------------
# Loading


def load_character(path: str | Path) -> Character:
    """Validate a character manifest, load its mesh and resolve feature points and regions.

    Coordinate feature points are snapped to the closest surface point (``snap_distance`` keeps
    how far they were); ``feature_vertex`` is the nearest vertex of the triangle they land on.
    Feature points are ordered as the driving markers are in :data:`pipeline.mocap.markerset.LABELS`;
    feature points that no marker drives are left out.

    Raises
    ------
    ManifestError
        The manifest does not validate, or names a vertex the mesh does not have.
    InputError
        The mesh file cannot be read.
    """
    doc = read_character_manifest(path)
    file = doc["manifest"]
    vertices, faces = load_mesh(doc["mesh"])
    features: dict[str, Any] = doc["feature_points"]
    label_of = {feature: label for label, feature in doc["markers"].items()}
    driven = [
        feature
        for label in markerset.LABELS
        for feature in [doc["markers"].get(label)]
        if feature is not None
    ]
    if len(set(driven)) != len(driven):
        twice = sorted({f for f in driven if driven.count(f) > 1})
        raise ManifestError(
            file, "markers", f"feature point(s) {twice} driven by more than one marker"
        )

    points = np.zeros((len(driven), 3))
    vertex = np.zeros(len(driven), dtype=np.int64)
    snap = np.zeros(len(driven))
    coord = [i for i, f in enumerate(driven) if isinstance(features[f], list)]
    for i, f in enumerate(driven):
        value = features[f]
        if isinstance(value, int):
            if not 0 <= value < len(vertices):
                raise ManifestError(
                    file,
                    f"feature_points.{f}",
                    f"vertex id {value} out of range; the mesh has {len(vertices)} vertices",
                )
            vertex[i] = value
            points[i] = vertices[value]
    if coord:
        raw = np.array([features[driven[i]] for i in coord], dtype=np.float64)
        closest, distance, nearest = _snap(vertices, faces, raw)
        points[coord], snap[coord], vertex[coord] = closest, distance, nearest

    all_vertex = {f: int(vertex[i]) for i, f in enumerate(driven)}
    regions = build_regions(
        vertices,
        faces,
        all_vertex,
        rules=doc.get("regions", {}),
        feature_labels={f: label_of[f] for f in driven},
    )
    for name, ids in regions.items():
        if len(ids) and (ids.min() < 0 or ids.max() >= len(vertices)):
            raise ManifestError(
                file,
                f"regions.{name}",
                f"vertex ids must be in 0..{len(vertices) - 1}, got {int(ids.max())}",
            )
    return Character(
        name=doc["name"],
        vertices=vertices,
        faces=faces,
        feature_names=tuple(driven),
        feature_points=points,
        feature_vertex=vertex,
        feature_markers=tuple(label_of[f] for f in driven),
        regions=regions,
        camera=dict(doc["camera"]),
        units=doc["units"],
        meters_per_unit=float(doc["meters_per_unit"]),
        up_axis=doc["up_axis"],
        manifest=file,
        mesh_path=doc["mesh"],
        facing=doc.get("facing", "+Z"),
        snap_distance=snap,
    )


# --------------------------------------------------------------------------------------------
# Checking


def _has_slit(faces: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> bool:
    """Upper and lower lip are disjoint and no edge joins them."""
    if len(upper) == 0 or len(lower) == 0 or len(np.intersect1d(upper, lower)):
        return False
    e = _edges(faces)
    up = np.isin(e, upper)
    lo = np.isin(e, lower)
    return not bool(((up[:, 0] & lo[:, 1]) | (up[:, 1] & lo[:, 0])).any())


def check_character(path: str | Path) -> dict[str, Any]:
    """Check a character manifest and its mesh; findings, never an exception.

    Errors: the manifest or mesh does not load; a coordinate feature point lies farther than
    0.5% of the bounding-box diagonal from the surface; a lip feature point's vertex is in
    neither lip region; the lip regions share vertices; two feature points share a vertex.
    Warnings: fewer than 5000 vertices; fewer than the 13 mouth markers mapped; an empty region
    although its feature points are mapped; no mouth slit.

    Returns
    -------
    dict with ``ok`` (bool), ``errors`` and ``warnings`` (lists of str), ``summary`` (dict).
    """
    errors: list[str] = []
    warnings: list[str] = []
    summary: dict[str, Any] = {"manifest": str(path)}
    try:
        character = load_character(path)
    except (ManifestError, InputError) as exc:
        return {"ok": False, "errors": [str(exc)], "warnings": [], "summary": summary}

    v = character.vertices
    diag = float(np.linalg.norm(np.ptp(v, axis=0)))
    tol = _SURFACE_TOLERANCE * diag
    for name, d in zip(character.feature_names, character.snap_distance, strict=True):
        if d > tol:
            errors.append(
                f"feature point {name!r} is {d:.4g} {character.units} off the surface "
                f"(tolerance {tol:.3g})"
            )
    regions = character.regions
    up, lo = (
        regions.get("upper_lip", np.zeros(0, np.int64)),
        regions.get("lower_lip", np.zeros(0, np.int64)),
    )
    lips = set(up.tolist()) | set(lo.tolist())
    for name, label, vid in zip(
        character.feature_names, character.feature_markers, character.feature_vertex, strict=True
    ):
        if label in markerset.LIPS and int(vid) not in lips:
            errors.append(
                f"lip feature point {name!r} ({label}) vertex {int(vid)} is in neither "
                "upper_lip nor lower_lip"
            )
    shared = np.intersect1d(up, lo)
    if len(shared):
        errors.append(
            f"upper_lip and lower_lip share {len(shared)} vertices (e.g. {int(shared[0])})"
        )
    seen: dict[int, str] = {}
    for name, vid in zip(character.feature_names, character.feature_vertex, strict=True):
        if int(vid) in seen:
            errors.append(f"feature points {seen[int(vid)]!r} and {name!r} share vertex {int(vid)}")
        seen[int(vid)] = name

    if len(v) < 5000:
        warnings.append(f"mesh has {len(v)} vertices; at least 5000 deform smoothly")
    missing = [m for m in markerset.MOUTH13 if m not in character.feature_markers]
    if missing:
        warnings.append(f"{13 - len(missing)} of the 13 mouth markers mapped; missing {missing}")
    groups = {"brows": _BROWS, "eyelids": _LIDS, "jaw": _JAW}
    for region, labels in groups.items():
        if (
            any(x in character.feature_markers for x in labels)
            and len(regions.get(region, [])) == 0
        ):
            warnings.append(f"region {region!r} is empty although its feature points are mapped")
    slit = _has_slit(character.faces, up, lo)
    if not slit:
        warnings.append(
            "no mouth slit: upper and lower lip regions are joined by edges, "
            "so the lips cannot part cleanly"
        )

    summary.update(
        {
            "name": character.name,
            "mesh": character.mesh_path,
            "vertices": len(v),
            "faces": len(character.faces),
            "feature_points": len(character.feature_names),
            "mouth_markers": 13 - len(missing),
            "regions": {k: len(x) for k, x in regions.items()},
            "extent": [round(float(x), 4) for x in np.ptp(v, axis=0)],
            "units": character.units,
            "meters_per_unit": character.meters_per_unit,
            "max_snap_distance": float(character.snap_distance.max())
            if len(character.snap_distance)
            else 0.0,
            "surface_tolerance": tol,
            "mouth_slit": slit,
        }
    )
    return {"ok": not errors, "errors": errors, "warnings": warnings, "summary": summary}


def format_check(d: dict[str, Any]) -> str:
    """Human-readable form of a :func:`check_character` result."""
    s = d.get("summary", {})
    lines = [
        f"character {s.get('name', '?')}: {'OK' if d['ok'] else 'FAILED'}"
        f"  ({s.get('manifest', '')})"
    ]
    if "vertices" in s:
        lines.append(
            f"  mesh {s['mesh']}: {s['vertices']} vertices, {s['faces']} triangles, "
            f"extent {s['extent']} {s['units']}"
        )
        lines.append(
            f"  {s['feature_points']} feature points ({s['mouth_markers']}/13 mouth markers), "
            f"mouth slit: {'yes' if s['mouth_slit'] else 'no'}"
        )
        lines.append("  regions: " + ", ".join(f"{k} {n}" for k, n in s["regions"].items()))
    lines += [f"  error: {e}" for e in d["errors"]]
    lines += [f"  warning: {w}" for w in d["warnings"]]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Bring your own mesh

_AXES = {
    "+X": (1, 0, 0),
    "-X": (-1, 0, 0),
    "+Y": (0, 1, 0),
    "-Y": (0, -1, 0),
    "+Z": (0, 0, 1),
    "-Z": (0, 0, -1),
}


def _guess_facing(vertices: np.ndarray, faces: np.ndarray, up: np.ndarray) -> str:
    """Guess the axis a head looks along, for a mesh whose up axis is known (a heuristic).

    An open surface (a face mask) looks along its area-weighted mean normal. Otherwise, of the
    four axes across ``up`` whose lateral axis is a mirror axis of the mesh (heads are left-right
    symmetric), the face looks where the upper half of the mesh ends in the thinnest tip (the
    fewest vertices near the extreme: a nose, snout or beak rather than the back of a skull).
    """
    from scipy.spatial import cKDTree

    candidates = [k for k, a in _AXES.items() if abs(np.dot(a, up)) < 0.5]
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(0)
    area = (
        0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    )
    if np.linalg.norm(normal) > 0.2 * 2.0 * area:
        return max(candidates, key=lambda k: float(np.dot(normal, _AXES[k])))

    centred = vertices - vertices.mean(0)
    diag = float(np.linalg.norm(np.ptp(vertices, axis=0)))
    tree = cKDTree(centred)
    symmetry = {}
    for k in candidates:
        lateral = np.cross(up, _AXES[k])
        mirrored = centred - 2.0 * np.outer(centred @ lateral, lateral)
        symmetry[k] = float(np.median(tree.query(mirrored)[0])) / diag
    heights = centred @ up
    top = centred[heights >= np.median(heights)]
    tip = {}
    for k in candidates:
        reach = top @ np.asarray(_AXES[k], float)
        tip[k] = float(np.mean(reach >= reach.max() - 0.1 * np.ptp(reach)))
    best = min(symmetry.values())
    plausible = [k for k in candidates if symmetry[k] <= 1.5 * best + 1e-3]
    return min(plausible, key=lambda k: tip[k])


def _ray_snap(
    vertices: np.ndarray,
    faces: np.ndarray,
    points: np.ndarray,
    directions: np.ndarray,
    reach: float,
) -> np.ndarray:
    """Surface points hit by rays cast inwards onto ``points`` (outermost hit, else closest)."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    origins = points + reach * directions
    intersector = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    locations, ray_index, _ = intersector.intersects_location(
        origins, -directions, multiple_hits=True
    )
    out, _, _ = _snap(vertices, faces, points)
    for k in range(len(points)):
        hits = locations[ray_index == k]
        if len(hits) == 0:
            continue
        d_origin = np.linalg.norm(hits - origins[k], axis=1)
        hit = hits[np.argmin(d_origin)]
        # an outer hit far from the template point is another part of the body (a shoulder)
        if np.linalg.norm(hit - points[k]) < 0.6 * reach:
            out[k] = hit
    return out


def init_character(
    mesh_path: str | Path,
    out_yaml: str | Path,
    *,
    name: str | None = None,
    facing: str | None = None,
    up: str = "+Y",
) -> Path:
    """Write a character manifest for any mesh, placing the 33 face feature points automatically.

    The neutral face template (:data:`NEUTRAL_FACE_MM`) is turned to the mesh's axes (``facing``
    the way the face looks, guessed by :func:`_guess_facing` when ``None``; ``up``), scaled so
    its width matches the mesh's width at the height of its most forward point in the upper
    half (the nose or snout tip, which the template's nose tip is put on), and each marker is
    projected onto the surface along its outward direction. Feature points are written as vertex
    ids, each marker on its own vertex; regions are ``automatic``; the units are guessed from
    the fitted scale.

    Parameters
    ----------
    mesh_path : a mesh :func:`load_mesh` reads
    out_yaml : the manifest to write (its folder is created)
    name : character name (default: the mesh file's stem, lower case)
    facing, up : one of ``FACINGS``

    Returns
    -------
    Path of the manifest written.
    """
    if facing is not None and facing not in FACINGS:
        raise ValueError(f"`facing` must be one of {sorted(FACINGS)} or None, got {facing!r}")
    if up not in FACINGS:
        raise ValueError(f"`up` must be one of {sorted(FACINGS)}, got {up!r}")
    if up[1] == "X":
        raise ValueError(f"`up` must be a Y or Z axis (USD up axes), got {up!r}")
    if facing is not None and facing[1] == up[1]:
        raise ValueError(f"`facing` {facing!r} must be across `up` {up!r}")
    mesh_path = Path(mesh_path).resolve()
    out_yaml = Path(out_yaml).resolve()
    vertices, faces = load_mesh(mesh_path)
    u = np.asarray(_AXES[up], float)
    facing = facing or _guess_facing(vertices, faces, u)
    f = np.asarray(_AXES[facing], float)
    left = np.cross(u, f)
    basis = np.stack([left, u, f])  # template X, Y, Z in mesh coordinates

    local = (vertices - vertices.mean(0)) @ basis.T  # (V, 3) in left, up, forward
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
    lateral_centre = (
        float(np.median(local[slab & (local[:, 2] > tip_fwd - 1.1 * width), 0]))
        if (slab & (local[:, 2] > tip_fwd - 1.1 * width)).sum()
        else 0.0
    )
    template_width = 2.0 * NEUTRAL_FACE_MM["EAR_L"][0] + 10.0
    scale = width / template_width  # mesh units per mm

    face_labels = markerset.FACE
    q = np.array([NEUTRAL_FACE_MM[label] for label in face_labels])  # (33, 3) mm
    q = q - np.array(NEUTRAL_FACE_MM["NOSE_TIP"])
    centre_mm = np.array([0.0, 0.0, 20.0]) - np.array(NEUTRAL_FACE_MM["NOSE_TIP"])
    anchor = np.array([lateral_centre, tip_up, tip_fwd])
    target_local = anchor + scale * q
    points = vertices.mean(0) + target_local @ basis
    outward = q - centre_mm
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    outward[:, 2] += 0.3  # lean towards the face: markers sit on its front
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    directions = outward @ basis
    snapped = _ray_snap(vertices, faces, points, directions, reach=0.5 * width)

    from scipy.spatial import cKDTree

    tree = cKDTree(vertices)
    k = min(32, len(vertices))
    used: set[int] = set()
    feature_points: dict[str, int] = {}
    for label, p in zip(face_labels, snapped, strict=True):
        _, candidates = tree.query(p, k=k)
        vid = next(int(c) for c in np.atleast_1d(candidates) if int(c) not in used)
        used.add(vid)
        feature_points[label.lower()] = vid

    meters_per_unit = 0.001 / scale
    units = "unit"
    for unit, mpu in (("mm", 0.001), ("cm", 0.01), ("dm", 0.1), ("m", 1.0)):
        if abs(math.log10(meters_per_unit / mpu)) < 0.35:
            units, meters_per_unit = unit, mpu
    lo, hi = vertices.min(0), vertices.max(0)
    head = vertices.mean(0) + (anchor + scale * centre_mm) @ basis
    radius = 1.2 * width
    fov = 30.0
    distance = radius / math.sin(math.radians(fov / 2))
    position = head + distance * (f + 0.15 * u)
    camera = {
        "position": [round(float(x), 6) for x in position],
        "target": [round(float(x), 6) for x in head],
        "up": [float(x) for x in u],
        "fov_deg": fov,
        "near": round(0.02 * distance, 6),
        "far": round(4.0 * distance + float(np.linalg.norm(hi - lo)), 6),
    }
    try:
        mesh_ref = os.path.relpath(mesh_path, out_yaml.parent)
    except ValueError:  # another drive on Windows
        mesh_ref = str(mesh_path)
    doc = {
        "name": name or _slug(mesh_path.stem),
        "description": f"Bring-your-own mesh {mesh_path.name}, feature points by init_character.",
        "source": str(mesh_path.name),
        "mesh": mesh_ref,
        "units": units,
        "meters_per_unit": meters_per_unit,
        "up_axis": up[1],
        "facing": facing,
        "feature_points": feature_points,
        "markers": {label: label.lower() for label in face_labels},
        "regions": dict.fromkeys(REGION_NAMES, "automatic"),
        "camera": camera,
    }
    out_yaml.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_yaml.with_name(out_yaml.name + ".tmp")
    tmp.write_text(
        f"# Written by pipeline.characters.manifest.init_character from {mesh_path.name}.\n"
        + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100)
    )
    tmp.replace(out_yaml)
    return out_yaml


def _slug(text: str) -> str:
    out = "".join(ch if ch.isalnum() else "_" for ch in text.lower()).strip("_")
    if not out or not out[0].isalpha():
        out = "c_" + out
    return out
