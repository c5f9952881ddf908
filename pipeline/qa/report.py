"""The qa stage's records: one flat row per take, this run's flags and summary documents.

A *row* (:func:`take_row`) is what the statistics database stores per (run, sentence, character)
(:data:`pipeline.formats.statsdb.TAKE_COLUMNS` plus a ``details`` JSON) and what the checks of
:mod:`pipeline.qa.checks` read.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any

import numpy as np

from pipeline.artifacts import TakeStats
from pipeline.qa.checks import CHECKS, Check, Finding

__all__ = ["flags_document", "summary_document", "take_row"]


def take_row(stats: TakeStats) -> dict[str, Any]:
    """The flat database row of one take's statistics (missing figures become None).

    ``input_digest`` is the stats item's cache key (see
    :class:`~pipeline.qa.checks.RegressionAgainstPrevious`). ``std`` is the paper's (over the
    mouth feature points, ``n_mouth_points``; None with ``mouth_reason``), ``std_all_points``
    over every feature point (see :mod:`pipeline.formats.statsdb`). The ``blendshape_*`` figures
    are None without the blendshapes deformer; with it, None figures come with
    ``blendshape_reason`` (the sentence's weights item failed).
    """
    actor, mouth = stats.actor or {}, stats.mouth or {}
    ratio, cleaning, alignment, rbf = stats.ratio or {}, stats.cleaning or {}, stats.alignment or {}, stats.rbf or {}
    ill = rbf.get("ill_conditioned")
    blend = stats.blendshapes or {}     # empty: the corpus chooses no blendshapes deformer
    return {
        "sentence": stats.sentence,
        "character": stats.character,
        "take": stats.take,
        "input_digest": stats.input_digest,
        "n_frames": stats.n_frames,
        "n_feature_points": stats.n_feature_points,
        "fps": stats.fps,
        "std": stats.std,
        "std_all_points": stats.std_all_points,
        "n_mouth_points": mouth.get("n_feature_points"),
        "mouth_reason": mouth.get("reason"),
        "mean": stats.mean,
        "max": stats.max,
        "rest_size": stats.rest_size,
        "actor_std": actor.get("std"),
        "actor_std_all_points": actor.get("std_all_points"),
        "actor_mean": actor.get("mean"),
        "actor_max": actor.get("max"),
        "actor_rest_size_mm": actor.get("rest_size_mm"),
        "ratio_std": ratio.get("std"),
        "ratio_std_all_points": ratio.get("std_all_points"),
        "ratio_max": ratio.get("max"),
        "gap_share_before": cleaning.get("gap_share_before"),
        "gap_share_after": cleaning.get("gap_share_after"),
        "filled_share": cleaning.get("filled_share"),
        "missing_share": cleaning.get("missing_share"),
        "offset_ms": alignment.get("offset_ms"),
        "sync_confidence": alignment.get("confidence"),
        "rbf_condition_number": rbf.get("condition_number"),
        "rbf_ill_conditioned": None if ill is None else int(bool(ill)),
        "blendshape_marker_error_mm": blend.get("marker_error_mm"),
        "blendshape_marker_error_p95_mm": blend.get("marker_error_p95_mm"),
        "blendshape_vertex_error_mm": blend.get("vertex_error_mm"),
        "blendshape_vertex_error_max_mm": blend.get("vertex_error_max_mm"),
        "blendshape_method": blend.get("method"),
        "blendshape_shapes": blend.get("n_shapes"),
        "blendshape_reason": blend.get("reason"),
        "details": {
            "mouth_feature_points": mouth.get("feature_points") or [],
            "per_feature_point": stats.per_feature_point or {},
            "per_region": stats.per_region or {},
            "actor_per_feature_point": actor.get("per_feature_point") or {},
            "actor_per_region": actor.get("per_region") or {},
            "ratio_per_region": ratio.get("per_region") or {},
            "alignment_flags": alignment.get("flags") or [],
            "sync_threshold": alignment.get("threshold"),
            "take_filled_share": cleaning.get("take_filled_share"),
            "mouth_reach": stats.mouth_reach or {},
            "blendshapes": stats.blendshapes,     # with the solver's converged flag
        },
    }


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _character_summary(rows: Sequence[Mapping[str, Any]], findings: Sequence[Finding],
                       character: str) -> dict[str, Any]:
    mine = [r for r in rows if r["character"] == character]
    stds = [r["std"] for r in mine if _finite(r["std"])]
    stds_all = [float(r["std_all_points"]) for r in mine if _finite(r.get("std_all_points"))]
    ratios = [r["ratio_std"] for r in mine if _finite(r["ratio_std"])]
    return {
        "n_takes": len(mine),
        "median_std": float(np.median(stds)) if stds else None,   # the paper's, over the mouth
        "median_std_all_points": float(np.median(stds_all)) if stds_all else None,
        "n_without_mouth_std": len(mine) - len(stds),
        "max": max((r["max"] for r in mine if _finite(r["max"])), default=None),
        "median_ratio_std": float(np.median(ratios)) if ratios else None,
        "n_findings": sum(1 for f in findings if f.character == character),
    }


def summary_document(
    rows: Sequence[Mapping[str, Any]], findings: Sequence[Finding], *, run_id: str, database: str,
    n_previous_compared: int, checks: Sequence[Check] = CHECKS,
) -> dict[str, Any]:
    """``summary.json``: counts per check and per character of this run."""
    by_check = {c.name: 0 for c in checks}
    for f in findings:
        by_check[f.check] = by_check.get(f.check, 0) + 1
    return {
        "run_id": run_id,
        "n_takes": len(rows),
        "n_findings": len(findings),
        "findings_by_check": by_check,
        "per_character": {c: _character_summary(rows, findings, c)
                          for c in sorted({r["character"] for r in rows})},
        "database": database,
        "n_previous_compared": n_previous_compared,
    }


def flags_document(findings: Sequence[Finding], *, run_id: str,
                   checks: Sequence[Check] = CHECKS) -> dict[str, Any]:
    """``flags.json``: the checks run (name, description) and this run's findings."""
    return {
        "run_id": run_id,
        "checks": [{"name": c.name, "description": c.description} for c in checks],
        "findings": [asdict(f) for f in findings],
    }
