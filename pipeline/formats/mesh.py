"""Triangle meshes: the one module that talks to trimesh's (and, for USD meshes, pxr's) layout.

Shapes: ``vertices (V, 3)`` float64, ``faces (T, 3)`` int64, query ``points (K, 3)``.

- :func:`load_mesh` reads OBJ, PLY, GLB/glTF, STL, OFF (trimesh) and USD/USDA/USDC (pxr) files
  in the file's vertex order (the order defines a character's vertex ids);
- :func:`write_ply` writes a binary PLY (the shipped characters' meshes);
- :func:`closest_points` and :func:`ray_hits` are the surface queries character placement needs
  (trimesh's closest-point search and ray-triangle intersector), returned as plain arrays so the
  domain code in :mod:`pipeline.characters` stays numpy/scipy only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError

__all__ = ["MESH_SUFFIXES", "closest_points", "load_mesh", "ray_hits", "write_ply"]

MESH_SUFFIXES = frozenset({".obj", ".ply", ".glb", ".gltf", ".stl", ".off", ".usd", ".usda", ".usdc"})
_USD_SUFFIXES = frozenset({".usd", ".usda", ".usdc"})


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh, keeping the file's vertex order.

    Parameters
    ----------
    path : str or Path
        OBJ, PLY, GLB/glTF, STL, OFF (trimesh) or USD/USDA/USDC (pxr; every ``UsdGeom.Mesh`` in
        world space, polygons fan-triangulated).

    Returns
    -------
    vertices : (V, 3) float64 ndarray
    faces : (T, 3) int64 ndarray

    Raises
    ------
    InputError
        The file is missing, cannot be parsed or holds no triangles.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(path, f"unsupported mesh format {suffix!r}; expected one of {sorted(MESH_SUFFIXES)}")
    if not path.is_file():
        raise InputError(path, "mesh file not found")
    try:
        if suffix in _USD_SUFFIXES:
            vertices, faces = _load_usd(path)
        elif suffix == ".obj":
            vertices, faces = _load_obj(path)
        else:
            vertices, faces = _load_trimesh(path)
    except InputError:
        raise
    except Exception as exc:  # any parser failure is a bad input file
        raise InputError(path, f"cannot read mesh: {exc}") from exc
    return _checked(path, vertices, faces)


def _checked(path: Path, vertices: Any, faces: Any) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0 or len(vertices) < 3:
        raise InputError(path, "mesh has no triangles")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(path, "mesh faces index vertices that do not exist")
    if not np.isfinite(vertices).all():
        raise InputError(path, "mesh has non-finite vertex coordinates")
    return vertices, faces


def _load_trimesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    loaded = trimesh.load(str(path), process=False, force="mesh")
    return np.asarray(loaded.vertices), np.asarray(loaded.faces)  # type: ignore[attr-defined]


def _load_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    # trimesh.load would load the materials (and needs PIL for textures); geometry is enough.
    import trimesh

    with open(path, "rb") as fh:
        kwargs = trimesh.exchange.obj.load_obj(fh, skip_materials=True, maintain_order=True, group_material=False)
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
        xf = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
        points = points @ xf[:3, :3] + xf[3, :3]  # USD matrices act on row vectors
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        tris = [indices[[s, s + k, s + k + 1]] for s, n in zip(starts, counts, strict=True) for k in range(1, n - 1)]
        vertices.append(points)
        faces.append(np.asarray(tris, dtype=np.int64).reshape(-1, 3) + offset)
        offset += len(points)
    if not vertices:
        raise InputError(path, "USD file holds no UsdGeom.Mesh with faces")
    return np.concatenate(vertices), np.concatenate(faces)


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write a binary PLY (vertices and faces only) atomically; returns the path.

    Parameters
    ----------
    vertices : (V, 3) array_like
    faces : (T, 3) array_like of int
    """
    import trimesh

    path = Path(path)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", include_attributes=False)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return path


def closest_points(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The surface point closest to each query point.

    Parameters
    ----------
    vertices : (V, 3) ndarray
    faces : (T, 3) int ndarray
    points : (K, 3) ndarray

    Returns
    -------
    closest : (K, 3) float64 ndarray
    distance : (K,) float64 ndarray
    triangle : (K,) int64 ndarray
        Index into ``faces`` of the triangle each closest point lies on.
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    closest, distance, triangle = trimesh.proximity.closest_point(mesh, points)
    return np.asarray(closest), np.asarray(distance), np.asarray(triangle, dtype=np.int64)


def ray_hits(
    vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Every intersection of the rays ``origins (K, 3) + t directions (K, 3)`` with the surface.

    Returns
    -------
    locations : (H, 3) float64 ndarray
        The hit points, in no particular order.
    ray : (H,) int64 ndarray
        The ray each hit belongs to.
    """
    import trimesh
    import trimesh.ray.ray_triangle

    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    intersector = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    locations, ray, _ = intersector.intersects_location(origins, directions, multiple_hits=True)
    return np.asarray(locations, dtype=np.float64).reshape(-1, 3), np.asarray(ray, dtype=np.int64)
