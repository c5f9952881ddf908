"""The statistics of one sentence on one character: everything the stats stage records.

:func:`take_statistics` turns the typed inputs of one (sentence, character) into a
:class:`pipeline.artifacts.TakeStats`: the character's displacement table figures (overall, per
feature point, per region), the same for the actor's driving markers, their ratio in units of
each shape's rest size (see :mod:`pipeline.statistics.displacement`), the RBF's condition, and
the take's alignment and cleaning figures.

Two standard deviations, never confused: ``std`` is the paper's (Table 2), over the *mouth*
feature points only (those driven by a label of the corpus's ``markerset.mouth``, 13 for Table
1), ``None`` with ``mouth["reason"]`` when there is none; ``std_all_points`` is over every
feature point. ``mean`` and ``max`` are over every feature point. The actor's and the ratio's
``std`` / ``std_all_points`` follow the same rule.

Shapes: ``table (K, F)`` float64 (the take's displacement magnitudes, see
:func:`~pipeline.statistics.displacement.displacement_table`), ``status (F, M)`` uint8
(:mod:`pipeline.mocap.status` codes).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from pipeline.artifacts import Retargeted, Rig, SentenceClip, TakeStats
from pipeline.mocap.status import FILLED, Status
from pipeline.statistics.displacement import (
    MouthSelection,
    displacement_table,
    feature_regions,
    mouth_selection,
    mouth_std,
    ratio,
    region_stats,
    rest_size,
    table_stats,
)
from pipeline.statistics.reach import mouth_reach

__all__ = [
    "checked_table",
    "cleaning_figures",
    "feature_names",
    "status_figures",
    "take_statistics",
]


def feature_names(retargeted: Retargeted, rig: Rig) -> list[str]:
    """The K feature point names: the rig's, else the retarget result's, else ``fp00``, ``fp01``...

    Raises
    ------
    ValueError
        The names do not match the K feature points of the displacements.
    """
    k = retargeted.displacements.shape[1]
    names = list(rig.feature_names or retargeted.feature_names or [])
    if not names:
        names = [f"fp{i:02d}" for i in range(k)]
    if len(names) != k:
        raise ValueError(f"{k} feature points in displacements, {len(names)} in rig feature_names")
    return names


def checked_table(displacements: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """The ``(K, F)`` displacement table, refused when empty or not finite (naming where).

    Raises
    ------
    ValueError
        No frame, or a NaN / inf value (the message names the first feature point and frame).
    """
    d = np.asarray(displacements)
    if d.ndim != 3 or d.shape[2] != 3 or d.shape[0] == 0:
        raise ValueError(f"displacements of shape {d.shape}, expected (F, K, 3)")
    table = displacement_table(d)
    if not np.all(np.isfinite(table)):
        bad = np.argwhere(~np.isfinite(table))
        raise ValueError(f"{len(bad)} displacement values are NaN or inf (first: feature point "
                         f"{names[bad[0][0]]!r}, frame {bad[0][1]})")
    return table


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


def status_figures(status: np.ndarray | None) -> dict[str, float | None]:
    """Shares of a clip's marker samples filled by cleaning and still missing (None without one).

    Parameters
    ----------
    status : (F, M) uint8 ndarray of :class:`pipeline.mocap.status.Status` codes, or None

    Examples
    --------
    >>> status_figures(np.array([[0, 1], [255, 0]], dtype=np.uint8))
    {'filled_share': 0.25, 'missing_share': 0.25}
    """
    if status is None or np.asarray(status).size == 0:
        return {"filled_share": None, "missing_share": None}
    s = np.asarray(status)
    return {
        "filled_share": float(np.isin(s, [int(c) for c in FILLED]).mean()),
        "missing_share": float((s == int(Status.MISSING)).mean()),
    }


def _actor_figures(
    retargeted: Retargeted, rig: Rig, clip: SentenceClip | None,
    names: Sequence[str], regions_of_fp: Sequence[str], mouth: MouthSelection,
) -> dict[str, Any]:
    """The actor's table figures (mm) and its rest size from the clip's neutral face, if known.

    ``std`` is over the mouth rows (the driving markers of the mouth feature points),
    ``std_all_points`` over every row, as the character's."""
    actor_table = displacement_table(retargeted.actor_displacements)
    actor = table_stats(actor_table, names).to_dict()
    actor["std_all_points"] = actor["std"]
    actor["std"] = mouth_std(actor_table, mouth)[0]
    actor["per_region"] = region_stats(actor_table, regions_of_fp)
    markers = list(rig.feature_markers)
    labels = list(clip.labels) if clip is not None else []
    size = None
    if clip is not None and markers and all(m in labels for m in markers):
        size = rest_size(clip.neutral_face[[labels.index(m) for m in markers]])
    actor["rest_size_mm"] = size
    return actor


def _alignment(al: Mapping[str, Any]) -> dict[str, Any]:
    """The take's offset, sync confidence, threshold and flags; a motion-only take has no measured
    offset or confidence (None, not 0), only a manual offset when the manifest gave one."""
    flags = list(al.get("flags") or [])
    motion_only = "motion_only" in flags
    manual = al.get("method") == "manual"
    return {"offset_ms": None if motion_only and not manual else _num(al.get("offset_ms")),
            "confidence": None if motion_only else _num(al.get("confidence")),
            "threshold": None if motion_only else _num(al.get("sync_threshold")), "flags": flags}


def _cleaning(report: Mapping[str, Any] | None, clip: SentenceClip | None) -> dict[str, float | None]:
    take_level = cleaning_figures(report)
    # The sentence's own share of filled / missing samples, from the clip's status.
    sentence = status_figures(clip.status if clip is not None else None)
    return {
        "gap_share_before": take_level["gap_share_before"],
        "gap_share_after": take_level["gap_share_after"],
        "take_filled_share": take_level["filled_share"],
        "filled_share": (sentence["filled_share"] if sentence["filled_share"] is not None
                         else take_level["filled_share"]),
        "missing_share": sentence["missing_share"],
    }


def take_statistics(
    table: np.ndarray,
    names: Sequence[str],
    retargeted: Retargeted,
    rig: Rig,
    *,
    mouth: Sequence[str],
    clip: SentenceClip | None = None,
    alignment: Mapping[str, Any] | None = None,
    cleaning_report: Mapping[str, Any] | None = None,
    sentence: str,
    character: str,
    take: str | None = None,
    input_digest: str | None = None,
    blendshapes: Mapping[str, Any] | None = None,
) -> TakeStats:
    """Every figure of one sentence on one character (the stats stage's ``stats.json``).

    Parameters
    ----------
    table : (K, F) ndarray
        :func:`checked_table` of ``retargeted.displacements``.
    names : K str, :func:`feature_names`
    retargeted, rig : the sentence's retarget result and the character's rig
    mouth : the corpus's mouth labels (``markerset.mouth``); the headline ``std`` is over the
        feature points they drive (``rig.feature_markers``), ``None`` with a reason in
        ``mouth["reason"]`` when they drive none (never the all-points figure instead)
    clip : the sentence's clip (its neutral face gives the actor's rest size, its status the
        sentence's filled and missing shares), optional
    alignment : the take's ``alignment.json`` (``offset_ms``, ``confidence``, ``sync_threshold``, ``flags``), optional
    cleaning_report : the take's cleaning ``report.json``, optional (see :func:`cleaning_figures`)
    sentence, character, take : what the figures are of
    input_digest : the stats item's cache key (the identity the QA regression check compares)
    blendshapes : the sentence's blendshape reconstruction figures
        (:func:`~pipeline.statistics.blendshape.blendshape_figures`), None when the corpus chooses
        no blendshapes deformer
    """
    char = table_stats(table, names)
    selection = mouth_selection(rig.feature_markers or retargeted.feature_markers, names, mouth)
    std, reason = mouth_std(table, selection)
    regions_of_fp = feature_regions(rig.feature_vertex, rig.vertex_region, list(rig.regions))
    char_regions = region_stats(table, regions_of_fp)
    char_size = rest_size(rig.feature_points)
    reach = mouth_reach(rig.rest_vertices, rig.weights, retargeted.displacements, selection.rows, rig.feature_vertex,
                        rig.vertex_region, size=char_size)
    actor = _actor_figures(retargeted, rig, clip, names, regions_of_fp, selection)
    actor_size = actor["rest_size_mm"]
    ratios = {
        "std": ratio(std, char_size, actor["std"], actor_size),
        "std_all_points": ratio(char.std, char_size, actor["std_all_points"], actor_size),
        "max": ratio(char.max, char_size, actor["max"], actor_size),
        "per_region": {r: ratio(v["std"], char_size, actor["per_region"][r]["std"], actor_size)
                       for r, v in char_regions.items()},
    }
    rbf, al = retargeted.rbf or {}, alignment or {}
    ill = rbf.get("ill_conditioned")
    return TakeStats(
        sentence=sentence, character=character, take=take or retargeted.take,
        fps=_num(retargeted.fps), n_frames=int(table.shape[1]), n_feature_points=int(table.shape[0]),
        n_values=char.n_values, std=std, std_all_points=char.std, mean=char.mean, max=char.max,
        mouth={**selection.to_dict(), "reason": reason},
        per_feature_point=char.per_feature_point, per_region=char_regions,
        feature_regions=dict(zip(names, regions_of_fp, strict=True)),
        rest_size=char_size, units=rig.units or None, actor=actor, ratio=ratios, mouth_reach=reach,
        rbf={"condition_number": _num(rbf.get("condition_number")),
             "ill_conditioned": bool(ill) if ill is not None else None},
        alignment=_alignment(al),
        cleaning=_cleaning(cleaning_report, clip),
        input_digest=input_digest,
        blendshapes=dict(blendshapes) if blendshapes is not None else None,
    )
