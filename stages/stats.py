"""Displacement statistics of one sentence on one character, as in the lab paper (Table 2).

Shapes: ``displacements (F, K, 3)`` float (feature-point displacement from the take's neutral
shape), ``table (K, F)`` float (its magnitude ``|d_if|``: one row per feature point, one column per
frame, the layout of the paper's Table 2), ``points (K, 3)`` rest positions.

The take's figure is the paper's: the sample standard deviation (``n - 1``) of *all* values of
the table, rest frame included. On the paper's 13 x 7 tortoise table it is 0.028261.

Character and actor are compared in units of their own size. The *rest size* of a shape is the
RMS distance of its K feature points from their centroid (character units for the character, mm
for the actor's driving markers at the take's neutral frame). ``ratio_std`` is
``(std_char / size_char) / (std_actor / size_actor)``: above 1 the character amplifies the
actor's motion, below 1 it damps it. ``ratio_max`` is the same with the maxima.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError
from pipeline.formats.artifacts import atomic_path, load_json, load_npz, save_json

__all__ = [
    "TableStats",
    "cleaning_figures",
    "displacement_table",
    "feature_regions",
    "format_table_csv",
    "mean_opinion_score",
    "ratio",
    "region_stats",
    "rest_size",
    "run_item",
    "table_stats",
]

UNASSIGNED_REGION = "unassigned"
# Cleaning status codes counted as filled (stages/clean.py: spline, pca, rigid body) and missing.
_FILLED_CODES = (1, 2, 3)
_MISSING_CODE = 255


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


def mean_opinion_score(scores: Sequence[int], groups: Sequence[str] | None = None) -> dict:
    """MOS (eq. 5 of the paper): the mean rating on the 1-5 scale, overall and per group.

    ``sum_w count(w) * w / J`` over the levels w = 1..5 with J ratings is the mean of the ratings.
    The overall MOS is the mean over all ratings (with equal numbers per character, as in the
    paper's Table 5, it equals the mean of the per-character MOS).

    Parameters
    ----------
    scores : sequence of N int in 1..5
    groups : sequence of N str, optional (e.g. the character of each rating)
    """
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1 or s.size == 0:
        raise ValueError(f"Expected a non-empty 1-D `scores`, got shape {s.shape}")
    if np.any((s < 1) | (s > 5) | (s != np.round(s))):
        raise ValueError("Expected `scores` to be integers in 1..5")
    out: dict[str, Any] = {"mos": float(s.mean()), "n_ratings": int(s.size)}
    if groups is not None:
        if len(groups) != s.size:
            raise ValueError(f"Expected {s.size} `groups`, got {len(groups)}")
        g = np.asarray(list(groups), dtype=object)
        out["per_group"] = {str(k): float(s[g == k].mean()) for k in sorted(set(groups))}
    return out


def format_table_csv(table: np.ndarray, feature_names: Sequence[str]) -> str:
    """The table as CSV text: header ``feature_point,0,1,...``; values in shortest round-trip repr.

    Deterministic: the same table gives the same bytes.
    """
    t = np.asarray(table, dtype=np.float64)
    if t.ndim != 2 or len(feature_names) != t.shape[0]:
        raise ValueError(f"Expected `table` (K, F) and K `feature_names`, got {t.shape}")
    lines = [",".join(["feature_point", *(str(f) for f in range(t.shape[1]))])]
    for name, row in zip(feature_names, t, strict=True):
        if "," in str(name) or "\n" in str(name):
            raise ValueError(f"Expected feature names without commas or newlines, got {name!r}")
        lines.append(",".join([str(name), *(repr(float(v)) for v in row)]))
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- run_item and its I/O helpers


def _input_digest(ctx: Any) -> str | None:
    """Digest of the sources behind this item: C3D, WAV, character manifest and mesh contents,
    plus the take's manual overrides. Two runs with the same digest had the same inputs, so a
    change in their figures comes from the code (the QA regression check)."""
    take, character, sentence = ctx.take or {}, ctx.character or {}, ctx.sentence or {}
    sources = getattr(ctx, "source_digests", None) or {}
    if not take and not character:
        return None
    parts = {
        "sentence": sentence.get("id", ctx.partition.get("sentence")),
        "character": character.get("name", ctx.partition.get("character")),
        "take": take.get("id"),
        # as the engine hashed them when planning (ctx.source_digests): never re-read here
        "c3d": sources.get("take.c3d"),
        "wav": sources.get("take.wav"),
        "manifest": sources.get("character.manifest"),
        "mesh": sources.get("character.mesh"),
        "overrides": {k: take.get(k) for k in ("ranges", "offset_ms", "neutral_frame")},
    }
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _num(value: Any) -> float | None:
    if isinstance(value, bool) or value is None:
        return None
    try:
        f = float(value)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _share(value: Any) -> float | None:
    """A share given as a number, or a per-marker dict / list of numbers (averaged)."""
    if isinstance(value, Mapping):
        raw = [_num(v) for v in value.values()]
    elif isinstance(value, (list, tuple)):
        raw = [_num(v) for v in value]
    else:
        return _num(value)
    nums = [v for v in raw if v is not None]
    return float(np.mean(nums)) if nums else None


def _first(report: Mapping[str, Any], *keys: str) -> Any:
    for key in keys:
        if key in report:
            return report[key]
    return None


def cleaning_figures(report: Mapping[str, Any] | None) -> dict[str, float | None]:
    """Take-level gap shares from a cleaning report, tolerant of its layout (None if absent).

    Accepts top-level numbers or per-marker dicts under ``gap_share_before`` / ``gap_share_after``
    (also ``gaps_before`` / ``gaps_after``, or a ``per_marker`` / ``markers`` dict of dicts), and
    ``filled_share`` (or ``fills`` counts per method with ``frames`` x ``markers`` samples).
    """
    report = report or {}
    out: dict[str, float | None] = {
        "gap_share_before": _share(_first(report, "gap_share_before", "gaps_before")),
        "gap_share_after": _share(_first(report, "gap_share_after", "gaps_after")),
        "filled_share": _share(report.get("filled_share")),
    }
    per_marker = _first(report, "per_marker", "markers")
    if isinstance(per_marker, Mapping):
        for key in ("gap_share_before", "gap_share_after", "filled_share"):
            if out[key] is None:
                out[key] = _share(
                    {m: v.get(key) for m, v in per_marker.items() if isinstance(v, Mapping)}
                )
    fills = report.get("fills")
    n_frames, n_markers = _num(report.get("frames")), _num(report.get("n_markers"))
    if out["filled_share"] is None and isinstance(fills, Mapping) and n_frames and n_markers:
        total = sum(v for v in (_num(x) for x in fills.values()) if v is not None)
        out["filled_share"] = total / (n_frames * n_markers)
    return out


def _status_figures(status: np.ndarray | None) -> dict[str, float | None]:
    if status is None or np.asarray(status).size == 0:
        return {"filled_share": None, "missing_share": None}
    s = np.asarray(status)
    return {
        "filled_share": float(np.isin(s, _FILLED_CODES).mean()),
        "missing_share": float((s == _MISSING_CODE).mean()),
    }


def _load_optional_json(path: Path) -> dict | None:
    if not path.exists():
        return None
    try:
        data = load_json(path)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"not valid JSON: {exc}") from exc
    return data if isinstance(data, dict) else None


def run_item(ctx: Any) -> dict:
    """Write ``displacement.csv`` and ``stats.json`` for one sentence on one character."""
    retarget_path = Path(ctx.inputs["retarget"]) / "retarget.npz"
    rig_path = Path(ctx.inputs["rig"]) / "rig.npz"
    take_id = (ctx.take or {}).get("id")
    sentence = (ctx.sentence or {}).get("id") or ctx.partition.get("sentence")
    character = (ctx.character or {}).get("name") or ctx.partition.get("character")
    try:
        ret, ret_meta = load_npz(retarget_path)
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(retarget_path, f"cannot read: {exc}", take=take_id) from exc
    try:
        rig, rig_meta = load_npz(rig_path)
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(rig_path, f"cannot read: {exc}", take=take_id) from exc
    if "displacements" not in ret:
        raise InputError(retarget_path, "no `displacements` array", take=take_id)

    names = list(rig_meta.get("feature_names") or ret_meta.get("feature_names") or [])
    disp = ret["displacements"]
    if disp.ndim != 3 or disp.shape[2] != 3 or disp.shape[0] == 0:
        raise InputError(retarget_path, f"displacements of shape {disp.shape}, expected (F, K, 3)")
    if not names:
        names = [f"fp{k:02d}" for k in range(disp.shape[1])]
    if len(names) != disp.shape[1]:
        raise InputError(
            retarget_path,
            f"{disp.shape[1]} feature points in displacements, {len(names)} in rig feature_names",
            take=take_id,
        )
    table = displacement_table(disp)
    if not np.all(np.isfinite(table)):
        bad = np.argwhere(~np.isfinite(table))
        raise InputError(
            retarget_path, f"{len(bad)} displacement values are NaN or inf (first: feature point "
            f"{names[bad[0][0]]!r}, frame {bad[0][1]})", take=take_id,
        )
    char = table_stats(table, names)

    regions_of_fp = [UNASSIGNED_REGION] * len(names)
    if "feature_vertex" in rig and "vertex_region" in rig:
        regions_of_fp = feature_regions(
            rig["feature_vertex"], rig["vertex_region"], list(rig_meta.get("regions") or [])
        )
    char_regions = region_stats(table, regions_of_fp)
    char_size = rest_size(rig["feature_points"]) if "feature_points" in rig else None

    # The actor's own markers, from the same retarget file; its rest size from the neutral face.
    clip_dir = Path(ctx.inputs["clip"]) if ctx.inputs.get("clip") else None
    clip_npz_arrays: dict[str, np.ndarray] = {}
    clip_npz_meta: dict[str, Any] = {}
    if clip_dir is not None and sentence and (clip_dir / f"{sentence}.npz").exists():
        clip_npz_arrays, clip_npz_meta = load_npz(clip_dir / f"{sentence}.npz")
    actor: dict[str, Any] | None = None
    actor_size = None
    if "actor_displacements" in ret and ret["actor_displacements"].shape == disp.shape:
        actor_table = displacement_table(ret["actor_displacements"])
        actor = table_stats(actor_table, names).to_dict()
        actor["per_region"] = region_stats(actor_table, regions_of_fp)
        markers = list(rig_meta.get("feature_markers") or [])
        labels = list(clip_npz_meta.get("labels") or [])
        neutral = clip_npz_arrays.get("neutral_face")
        if neutral is not None and markers and all(m in labels for m in markers):
            actor_size = rest_size(neutral[[labels.index(m) for m in markers]])
        actor["rest_size_mm"] = actor_size

    alignment = _load_optional_json(clip_dir / "alignment.json") if clip_dir else None
    alignment = alignment or {}
    clean_dir = Path(ctx.inputs["clean"]) if ctx.inputs.get("clean") else None
    report = _load_optional_json(clean_dir / "report.json") if clean_dir else None
    cleaning = cleaning_figures(report)
    sentence_status = _status_figures(clip_npz_arrays.get("status"))
    rbf = ret_meta.get("rbf") or {}

    ratios: dict[str, Any] = {"std": None, "max": None, "per_region": {}}
    if actor is not None:
        ratios["std"] = ratio(char.std, char_size, actor["std"], actor_size)
        ratios["max"] = ratio(char.max, char_size, actor["max"], actor_size)
        ratios["per_region"] = {
            r: ratio(v["std"], char_size, actor["per_region"][r]["std"], actor_size)
            for r, v in char_regions.items()
        }

    stats = {
        "sentence": sentence,
        "character": character,
        "take": take_id or ret_meta.get("take"),
        "fps": _num(ret_meta.get("fps")),
        "n_frames": int(disp.shape[0]),
        "n_feature_points": int(disp.shape[1]),
        **char.to_dict(),
        "per_region": char_regions,
        "feature_regions": dict(zip(names, regions_of_fp, strict=True)),
        "rest_size": char_size,
        "units": rig_meta.get("units"),
        "actor": actor,
        "ratio": ratios,
        "rbf": {
            "condition_number": _num(rbf.get("condition_number")),
            "ill_conditioned": (
                bool(rbf["ill_conditioned"]) if rbf.get("ill_conditioned") is not None else None
            ),
        },
        "alignment": {
            "offset_ms": _num(alignment.get("offset_ms")),
            "confidence": _num(alignment.get("confidence")),
            "flags": list(alignment.get("flags") or []),
        },
        "cleaning": {
            "gap_share_before": cleaning["gap_share_before"],
            "gap_share_after": cleaning["gap_share_after"],
            "take_filled_share": cleaning["filled_share"],
            # The sentence's own share of filled / missing samples, from the clip's status.
            "filled_share": (
                sentence_status["filled_share"]
                if sentence_status["filled_share"] is not None else cleaning["filled_share"]
            ),
            "missing_share": sentence_status["missing_share"],
        },
        "input_digest": _input_digest(ctx),
    }
    with atomic_path(Path(ctx.out_dir) / "displacement.csv") as tmp:
        tmp.write_text(format_table_csv(table, names))
    save_json(Path(ctx.out_dir) / "stats.json", stats)
    return {
        "std": char.std, "max": char.max, "n_frames": stats["n_frames"],
        "ratio_std": ratios["std"],
    }
