"""The character model: a mesh with feature points, the markers that drive them, regions, units.

Shapes: ``vertices (V, 3)`` float64, ``faces (T, 3)`` int64, ``feature_points (K, 3)`` float64,
``feature_vertex (K,)`` int64, region vertex ids ``(N,)`` int64.

:func:`pipeline.characters.manifest.load_character` makes a :class:`Character` from a manifest;
everything downstream (regions, skinning, the rig stage) works on it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["AXES", "FACINGS", "REGION_NAMES", "SURFACE_TOLERANCE", "Character", "off_surface", "surface_tolerance"]

REGION_NAMES: tuple[str, ...] = ("upper_lip", "lower_lip", "jaw", "brows", "eyelids", "rigid_skull")
AXES: dict[str, tuple[int, int, int]] = {
    "+X": (1, 0, 0),
    "-X": (-1, 0, 0),
    "+Y": (0, 1, 0),
    "-Y": (0, -1, 0),
    "+Z": (0, 0, 1),
    "-Z": (0, 0, -1),
}
FACINGS = frozenset(AXES)
SURFACE_TOLERANCE = 0.005  # feature point to surface, as a fraction of the bounding-box diagonal


@dataclass(frozen=True)
class Character:
    """One character, its feature points ordered as their driving markers are in the marker set."""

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
    mesh_part: str | None = None  # the face part of a multi-part mesh file (manifest's mesh_part)
    facing: str = "+Z"  # axis the face looks along
    snap_distance: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K,) manifest point to surface
    feature_roles: tuple[str, ...] = ()  # (K,) Table 1 role of each driving marker, "?label" when none

    @property
    def roles(self) -> tuple[str, ...]:
        """``(K,)`` each feature point's role (Table 1 label); its marker's label when none given
        and the character has no roles (a Table 1 character)."""
        return self.feature_roles or self.feature_markers


def surface_tolerance(character: Character) -> float:
    """How far a feature point may lie off the surface: :data:`SURFACE_TOLERANCE` x diagonal."""
    return SURFACE_TOLERANCE * float(np.linalg.norm(np.ptp(character.vertices, axis=0)))


def off_surface(character: Character) -> list[tuple[str, float]]:
    """``(name, distance)`` of every feature point farther than :func:`surface_tolerance` from
    the surface (coordinate feature points are snapped on load; vertex ids are on it)."""
    if len(character.snap_distance) == 0:
        return []
    tol = surface_tolerance(character)
    return [(name, float(d)) for name, d in zip(character.feature_names, character.snap_distance, strict=True)
            if d > tol]
