"""The displacement table of one take and its figures, as in the lab paper (Table 2).

Shapes: ``displacements (F, K, 3)`` float (feature-point displacement from the take's neutral
shape), ``table (K, F)`` float (its magnitude ``|d_if|``: one row per feature point, one column per
frame, the layout of the paper's Table 2), ``points (K, 3)`` rest positions.

The take's figure is the paper's: the sample standard deviation (``n - 1``) of all values of
the table's *mouth* rows, rest frame included. The paper's Table 2 has one row per mouth feature
point (13 for Table 1) and its 13 x 7 tortoise table gives 0.028261; a character drives more
feature points than that (25 to 33), so :func:`mouth_selection` picks the rows driven by a label of
the corpus's declared mouth (``markerset.mouth``) and the std over every row is kept beside it
under another name (``std_all_points``), never in its place.

Character and actor are compared in units of their own size. The *rest size* of a shape is the
RMS distance of its K feature points from their centroid (character units for the character, mm
for the actor's driving markers at the take's neutral frame). :func:`ratio` of the standard
deviations, ``(std_char / size_char) / (std_actor / size_actor)``, is above 1 where the character
amplifies the actor's motion and below 1 where it damps it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "UNASSIGNED_REGION",
    "MouthSelection",
    "TableStats",
    "displacement_table",
    "feature_regions",
    "mouth_selection",
    "mouth_std",
    "ratio",
    "region_stats",
    "rest_size",
    "table_stats",
]

UNASSIGNED_REGION = "unassigned"


@dataclass(frozen=True)
class TableStats:
    """Figures of one displacement table (K feature points x F frames).

    ``std`` is the sample standard deviation (ddof=1) of all K*F values, ``None`` when there is
    fewer than two values; ``per_feature_point`` maps each name to its own std (over frames),
    mean and max.
    """

    std: float | None
    mean: float
    max: float
    n_values: int
    per_feature_point: dict[str, dict[str, float | None]]

    def to_dict(self) -> dict[str, Any]:
        return {
            "std": self.std,
            "mean": self.mean,
            "max": self.max,
            "n_values": self.n_values,
            "per_feature_point": self.per_feature_point,
        }


def displacement_table(displacements: np.ndarray) -> np.ndarray:
    """Magnitudes ``|d_if|`` as the paper's table: feature points in rows, frames in columns.

    Parameters
    ----------
    displacements : (F, K, 3) ndarray
        Displacement of each feature point from the neutral shape.

    Returns
    -------
    table : (K, F) ndarray of float64

    Examples
    --------
    >>> displacement_table(np.array([[[3.0, 4.0, 0.0]]]))
    array([[5.]])
    """
    d = np.asarray(displacements, dtype=np.float64)
    if d.ndim != 3 or d.shape[2] != 3:
        raise ValueError(f"Expected `displacements` of shape (F, K, 3), got {d.shape}")
    return np.linalg.norm(d, axis=2).T.copy()


def _std(values: np.ndarray) -> float | None:
    return float(np.std(values, ddof=1)) if values.size >= 2 else None


def table_stats(table: np.ndarray, feature_names: Sequence[str]) -> TableStats:
    """Statistics of a displacement table, rest frame included (the paper's convention).

    Parameters
    ----------
    table : (K, F) ndarray
        Non-negative displacement magnitudes, one row per feature point.
    feature_names : sequence of K str

    Examples
    --------
    >>> s = table_stats(np.array([[0.0, 1.0], [0.0, 3.0]]), ["a", "b"])
    >>> round(s.std, 6), s.max, s.per_feature_point["b"]["max"]
    (1.414214, 3.0, 3.0)
    """
    t = np.asarray(table, dtype=np.float64)
    if t.ndim != 2 or t.size == 0:
        raise ValueError(f"Expected a non-empty `table` of shape (K, F), got {t.shape}")
    if len(feature_names) != t.shape[0]:
        raise ValueError(
            f"Expected {t.shape[0]} `feature_names` (one per table row), got {len(feature_names)}"
        )
    if not np.all(np.isfinite(t)):
        raise ValueError("Expected finite values in `table`, got NaN or inf")
    per_fp = {
        str(name): {"std": _std(row), "mean": float(row.mean()), "max": float(row.max())}
        for name, row in zip(feature_names, t, strict=True)
    }
    return TableStats(
        std=_std(t), mean=float(t.mean()), max=float(t.max()), n_values=int(t.size),
        per_feature_point=per_fp,
    )


@dataclass(frozen=True)
class MouthSelection:
    """The rows of a displacement table that are the paper's mouth feature points.

    ``rows`` index the table's K rows (feature points driven by a declared mouth label, in table
    order); ``feature_points`` and ``labels`` are their names and driving labels; ``reason`` says
    why there is no mouth figure (no row, or too few values), ``None`` when there is one.
    """

    rows: tuple[int, ...]
    feature_points: tuple[str, ...]
    labels: tuple[str, ...]
    reason: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"feature_points": list(self.feature_points), "labels": list(self.labels),
                "n_feature_points": len(self.rows), "reason": self.reason}


def mouth_selection(
    feature_markers: Sequence[str], feature_names: Sequence[str], mouth: Sequence[str],
) -> MouthSelection:
    """The feature points driven by a label of the declared mouth set, or the reason for none.

    Parameters
    ----------
    feature_markers : K str
        The marker label driving each feature point (the rig's ``feature_markers``), or empty
        when the rig does not record them.
    feature_names : K str
    mouth : sequence of str
        The corpus's mouth labels (``markerset.mouth``), spelled as its C3D files spell them.

    Never falls back to every feature point: without a mouth row the selection is empty and
    ``reason`` says why.

    Examples
    --------
    >>> s = mouth_selection(["CHIN", "BROW_L_IN"], ["chin", "brow"], ["CHIN", "LIP_UP_MID"])
    >>> s.rows, s.feature_points, s.reason
    ((0,), ('chin',), None)
    """
    names, mouth = list(feature_names), list(mouth)
    if not mouth:
        return MouthSelection((), (), (), "the marker set declares no mouth markers (markerset.mouth "
                                           "is empty): no mouth std")
    if not feature_markers:
        return MouthSelection((), (), (), "the rig records no driving marker per feature point "
                                           "(rebuild the rig): no mouth std")
    if len(feature_markers) != len(names):
        raise ValueError(f"Expected one `feature_markers` label per feature point ({len(names)}), "
                         f"got {len(feature_markers)}")
    declared = set(mouth)
    rows = tuple(k for k, label in enumerate(feature_markers) if label in declared)
    if not rows:
        shown = ", ".join(repr(m) for m in mouth[:5]) + (", ..." if len(mouth) > 5 else "")
        return MouthSelection((), (), (), f"none of the character's {len(names)} feature points is "
                                           f"driven by a mouth marker (markerset.mouth: {shown}): "
                                           "no mouth std")
    return MouthSelection(rows, tuple(names[k] for k in rows),
                          tuple(feature_markers[k] for k in rows))


def mouth_std(table: np.ndarray, selection: MouthSelection) -> tuple[float | None, str | None]:
    """The paper's std: sample std (ddof=1) of every value of the mouth rows, and why if None.

    Parameters
    ----------
    table : (K, F) ndarray
    selection : :func:`mouth_selection` of the table's feature points

    Examples
    --------
    >>> t = np.array([[0.0, 2.0], [0.0, 100.0]])
    >>> mouth_std(t, MouthSelection((0,), ("lip",), ("LIP_UP_MID",)))
    (1.4142135623730951, None)
    """
    t = np.asarray(table, dtype=np.float64)
    if t.ndim != 2:
        raise ValueError(f"Expected `table` of shape (K, F), got {t.shape}")
    if selection.reason is not None or not selection.rows:
        return None, selection.reason or "no mouth feature point"
    if max(selection.rows) >= t.shape[0]:
        raise ValueError(f"Expected mouth rows below K = {t.shape[0]}, got {max(selection.rows)}")
    values = t[list(selection.rows)]
    std = _std(values)
    if std is None:
        return None, f"{values.size} mouth value (one feature point, one frame): no std"
    return std, None


def feature_regions(
    feature_vertex: np.ndarray, vertex_region: np.ndarray, regions: Sequence[str]
) -> list[str]:
    """Region name of each feature point: the region of its nearest vertex.

    Parameters
    ----------
    feature_vertex : (K,) int ndarray
    vertex_region : (V,) int ndarray, index into ``regions``, -1 for none
    regions : sequence of str

    Returns
    -------
    list of K str; ``"unassigned"`` where the vertex has no region.
    """
    fv = np.asarray(feature_vertex, dtype=np.int64)
    vr = np.asarray(vertex_region, dtype=np.int64)
    if fv.ndim != 1 or vr.ndim != 1:
        raise ValueError(
            f"Expected `feature_vertex` (K,) and `vertex_region` (V,), got {fv.shape}, {vr.shape}"
        )
    if fv.size and (fv.min() < 0 or fv.max() >= vr.size):
        raise ValueError(f"Expected `feature_vertex` in [0, {vr.size}), got {fv.min()}..{fv.max()}")
    out = []
    for r in vr[fv]:
        out.append(str(regions[r]) if 0 <= r < len(regions) else UNASSIGNED_REGION)
    return out


def region_stats(table: np.ndarray, regions_of_rows: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Standard deviation (ddof=1, over every value of the region's rows), mean and max per region.

    Parameters
    ----------
    table : (K, F) ndarray
    regions_of_rows : sequence of K str, the region of each row

    Returns
    -------
    dict region -> {"std", "mean", "max", "n_feature_points"}, regions in sorted order.
    """
    t = np.asarray(table, dtype=np.float64)
    if t.ndim != 2 or len(regions_of_rows) != t.shape[0]:
        raise ValueError(
            f"Expected `table` (K, F) and K `regions_of_rows`, got {t.shape} and "
            f"{len(regions_of_rows)}"
        )
    names = np.asarray(list(regions_of_rows), dtype=object)
    out: dict[str, dict[str, Any]] = {}
    for region in sorted(set(regions_of_rows)):
        rows = t[names == region]
        out[region] = {
            "std": _std(rows), "mean": float(rows.mean()), "max": float(rows.max()),
            "n_feature_points": int(rows.shape[0]),
        }
    return out


def rest_size(points: np.ndarray) -> float:
    """RMS distance of the points from their centroid: the size used to compare motions.

    Parameters
    ----------
    points : (K, 3) ndarray

    Examples
    --------
    >>> rest_size(np.array([[1.0, 0, 0], [-1.0, 0, 0]]))
    1.0
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"Expected `points` of shape (K, 3) with K >= 1, got {p.shape}")
    return float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))))


def ratio(
    character_value: float | None, character_size: float | None,
    actor_value: float | None, actor_size: float | None,
) -> float | None:
    """``(character_value / character_size) / (actor_value / actor_size)``, None if undefined."""
    parts = (character_value, character_size, actor_value, actor_size)
    if any(p is None or not math.isfinite(p) for p in parts):
        return None
    cv, cs, av, asz = (float(p) for p in parts)  # type: ignore[arg-type]
    if cs <= 0 or asz <= 0 or av <= 0:
        return None
    return (cv / cs) / (av / asz)
