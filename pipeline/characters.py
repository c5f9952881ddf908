"""Character manifests: loading the mesh, snapping feature points, checking a character.

Shapes: ``vertices (V, 3)`` float64, ``faces (T, 3)`` int, ``feature_points (K, 3)`` float64.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["Character"]


@dataclass(frozen=True)
class Character:
    name: str
    vertices: np.ndarray                 # (V, 3) float64, character units
    faces: np.ndarray                    # (T, 3) int64
    feature_names: tuple[str, ...]       # (K,)
    feature_points: np.ndarray           # (K, 3) float64, on the surface
    feature_vertex: np.ndarray           # (K,) int64, nearest vertex of each feature point
    feature_markers: tuple[str, ...]     # (K,) actor marker label driving each feature point
    regions: dict[str, np.ndarray] = field(default_factory=dict)  # name -> vertex ids
    camera: dict[str, Any] = field(default_factory=dict)
    units: str = "cm"
    meters_per_unit: float = 0.01
    up_axis: str = "Y"
