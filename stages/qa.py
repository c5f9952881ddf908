"""QA of the corpus: findings per take from the stats stage's figures, and the statistics database.

Each check is a small class with a ``name``, a one-line ``description`` and ``run(rows, context)``
returning findings; checks collect, they never raise (like OpenUSD's compliance checker). A *row*
is the flat record of one (sentence, character) built by :func:`take_row` from ``stats.json``.

The database (``<output_dir>/qa/stats.sqlite``, see :mod:`pipeline.formats.statsdb`) is the one output
that is not an artifact: the engine publishes artifacts by write-then-rename, but the database is
append-only across runs, so this stage writes it in place, in one transaction per run.
``flags.json`` and ``summary.json`` go into ``ctx.out_dir`` as usual.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

from pipeline.errors import InputError
from pipeline.formats import statsdb
from pipeline.formats.artifacts import load_json, save_json
from pipeline.version import code_version

__all__ = [
    "CHECKS",
    "CheckContext",
    "DisplacementLimit",
    "FilledShare",
    "Finding",
    "IllConditionedRbf",
    "RegressionAgainstPrevious",
    "StdOutlier",
    "SyncConfidence",
    "ThresholdCheck",
    "robust_z",
    "run_checks",
    "run_item",
    "take_row",
]

SEVERITIES = frozenset({"info", "warning", "error"})

DEFAULTS: dict[str, Any] = {
    "std_z_max": 3.5,              # |robust z| above this: outlier (Iglewicz & Hoaglin)
    "std_min_takes": 5,            # fewer takes of a character: no outlier judgement
    "min_sync_confidence": 0.5,
    "max_filled_share": 0.2,
    "max_condition_number": 1e12,
    "max_relative_displacement": 1.0,  # in units of the character's rest size
    "displacement_limits": {},     # character -> max displacement in character units
    "max_change_share": 0.01,      # regression: relative change of a figure with same inputs
    "db_path": "qa/stats.sqlite",  # relative to ctx.corpus["output_dir"]
}
_REGRESSION_FIELDS = ("std", "mean", "max", "actor_std", "ratio_std")


@dataclass(frozen=True)
class Finding:
    """One QA finding on one take (sentence on a character)."""

    check: str
    severity: str
    sentence: str
    character: str
    message: str
    value: float | None = None
    limit: float | None = None

    def __post_init__(self) -> None:
        if self.severity not in SEVERITIES:
            raise ValueError(f"Expected `severity` in {sorted(SEVERITIES)}, got {self.severity!r}")


@dataclass(frozen=True)
class CheckContext:
    """What checks may know besides the rows: parameters and the previous rows by take."""

    params: Mapping[str, Any] = field(default_factory=lambda: dict(DEFAULTS))
    # (sentence, character) -> the previous run's row with the same input digest
    previous: Mapping[tuple[str, str], Mapping[str, Any]] = field(default_factory=dict)

    def param(self, key: str) -> Any:
        return self.params.get(key, DEFAULTS[key])


def _finite(v: Any) -> TypeGuard[float]:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def robust_z(values: Sequence[float]) -> np.ndarray:
    """Modified z-score ``0.6745 (x - median) / MAD``; zeros when the MAD is 0.

    Parameters
    ----------
    values : (N,) sequence of float

    Examples
    --------
    >>> robust_z([1.0, 2.0, 3.0]).round(4).tolist()
    [-0.6745, 0.0, 0.6745]
    """
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"Expected 1-D `values`, got shape {x.shape}")
    if x.size == 0:
        return x
    med = np.median(x)
    mad = np.median(np.abs(x - med))
    if mad == 0:
        return np.zeros_like(x)
    return 0.6745 * (x - med) / mad


class StdOutlier:
    name = "std_outlier"
    description = "take's displacement std far from its character's median (robust z via MAD)"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        z_max, min_takes = float(ctx.param("std_z_max")), int(ctx.param("std_min_takes"))
        out = []
        for character in sorted({r["character"] for r in rows}):
            group = [r for r in rows if r["character"] == character and _finite(r.get("std"))]
            if len(group) < min_takes:
                continue
            z = robust_z([r["std"] for r in group])
            median = float(np.median([r["std"] for r in group]))
            for r, zi in zip(group, z, strict=True):
                if abs(zi) > z_max:
                    out.append(Finding(
                        self.name, "warning", r["sentence"], character,
                        f"std {r['std']:.6g} vs the character's median {median:.6g} "
                        f"(robust z {zi:+.1f})", float(zi), z_max,
                    ))
        return out


_FLAG_WHEN = frozenset({"below", "above"})


class ThresholdCheck:
    """A check that compares one figure of each row with one limit parameter.

    A subclass sets ``field`` (the row's key), ``param`` (the limit's key in
    :data:`DEFAULTS`), ``flag_when`` (``"below"`` or ``"above"`` the limit) and ``message``, a
    format string over ``value``, ``limit``, ``value_pct`` and ``limit_pct`` (percentages).
    Rows without a finite value are not judged.
    """

    name: str
    description: str
    field: str
    param: str
    flag_when: str
    message: str
    severity = "warning"

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.flag_when not in _FLAG_WHEN:
            raise ValueError(f"Expected `flag_when` in {sorted(_FLAG_WHEN)}, got {cls.flag_when!r}")

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        limit = float(ctx.param(self.param))
        out = []
        for r in rows:
            value = r.get(self.field)
            if not _finite(value):
                continue
            if (value < limit) if self.flag_when == "below" else (value > limit):
                text = self.message.format(
                    value=value, limit=limit, value_pct=100 * value, limit_pct=100 * limit
                )
                out.append(Finding(self.name, self.severity, r["sentence"], r["character"], text,
                                   float(value), limit))
        return out


class SyncConfidence(ThresholdCheck):
    name = "sync_confidence"
    description = "audio/motion sync confidence below the minimum"
    field, param, flag_when = "sync_confidence", "min_sync_confidence", "below"
    message = "sync confidence {value:.3g} < {limit:g}"


class FilledShare(ThresholdCheck):
    name = "filled_share"
    description = "too large a share of the take's marker samples filled by cleaning"
    field, param, flag_when = "filled_share", "max_filled_share", "above"
    message = "{value_pct:.1f}% of samples filled (limit {limit_pct:g}%)"


class IllConditionedRbf:
    name = "ill_conditioned_rbf"
    description = "the character's RBF map is flagged ill-conditioned or its condition number huge"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        limit = float(ctx.param("max_condition_number"))
        out = []
        for r in rows:
            cond = r.get("rbf_condition_number")
            big = _finite(cond) and cond > limit
            if r.get("rbf_ill_conditioned") or big:
                text = f"{cond:.3g}" if _finite(cond) else "unknown"
                out.append(Finding(self.name, "error", r["sentence"], r["character"],
                                   f"RBF ill-conditioned (condition number {text})",
                                   float(cond) if _finite(cond) else None, limit))
        return out


class DisplacementLimit:
    name = "displacement_limit"
    description = "a feature point moves farther than the character's limit"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        limits: Mapping[str, float] = ctx.param("displacement_limits") or {}
        relative = ctx.param("max_relative_displacement")
        out = []
        for r in rows:
            limit = limits.get(r["character"])
            if limit is None and _finite(relative) and _finite(r.get("rest_size")):
                limit = float(relative) * float(r["rest_size"])
            if limit is None:
                continue
            per_fp = (r.get("details") or {}).get("per_feature_point") or {}
            over = sorted(
                n for n, s in per_fp.items() if _finite(s.get("max")) and s["max"] > limit
            )
            if over or (_finite(r.get("max")) and r["max"] > limit):
                out.append(Finding(
                    self.name, "warning", r["sentence"], r["character"],
                    f"max displacement {r['max']:.4g} > limit {limit:.4g}"
                    + (f" at {', '.join(over)}" if over else ""),
                    float(r["max"]), float(limit),
                ))
        return out


class RegressionAgainstPrevious:
    name = "regression"
    description = "figures changed against the previous run although the inputs did not"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        share = float(ctx.param("max_change_share"))
        out = []
        for r in rows:
            prev = ctx.previous.get((r["sentence"], r["character"]))
            if prev is None:
                continue
            changes = []
            worst = 0.0
            for key in _REGRESSION_FIELDS:
                new, old = r.get(key), prev.get(key)
                if not (_finite(new) and _finite(old)):
                    continue
                rel = abs(new - old) / max(abs(old), 1e-12)
                if rel > share:
                    changes.append(f"{key} {old:.6g} -> {new:.6g}")
                    worst = max(worst, rel)
            if changes:
                out.append(Finding(
                    self.name, "error", r["sentence"], r["character"],
                    f"same inputs as run {prev.get('run_id')}, but " + "; ".join(changes),
                    worst, share,
                ))
        return out


CHECKS: tuple[Any, ...] = (
    StdOutlier(), SyncConfidence(), FilledShare(), IllConditionedRbf(), DisplacementLimit(),
    RegressionAgainstPrevious(),
)


def run_checks(
    rows: Sequence[Mapping[str, Any]], ctx: CheckContext, *, checks: Sequence[Any] = CHECKS
) -> list[Finding]:
    """Every check's findings, in check order then (sentence, character) order."""
    findings: list[Finding] = []
    for check in checks:
        found = check.run(rows, ctx)
        findings.extend(sorted(found, key=lambda f: (f.sentence, f.character)))
    return findings


def take_row(stats: Mapping[str, Any]) -> dict[str, Any]:
    """The flat database row of one ``stats.json`` (missing figures become None)."""
    actor = stats.get("actor") or {}
    ratio = stats.get("ratio") or {}
    cleaning = stats.get("cleaning") or {}
    alignment = stats.get("alignment") or {}
    rbf = stats.get("rbf") or {}
    ill = rbf.get("ill_conditioned")
    return {
        "sentence": stats.get("sentence"),
        "character": stats.get("character"),
        "take": stats.get("take"),
        "input_digest": stats.get("input_digest"),
        "n_frames": stats.get("n_frames"),
        "n_feature_points": stats.get("n_feature_points"),
        "fps": stats.get("fps"),
        "std": stats.get("std"),
        "mean": stats.get("mean"),
        "max": stats.get("max"),
        "rest_size": stats.get("rest_size"),
        "actor_std": actor.get("std"),
        "actor_mean": actor.get("mean"),
        "actor_max": actor.get("max"),
        "actor_rest_size_mm": actor.get("rest_size_mm"),
        "ratio_std": ratio.get("std"),
        "ratio_max": ratio.get("max"),
        "gap_share_before": cleaning.get("gap_share_before"),
        "gap_share_after": cleaning.get("gap_share_after"),
        "filled_share": cleaning.get("filled_share"),
        "missing_share": cleaning.get("missing_share"),
        "offset_ms": alignment.get("offset_ms"),
        "sync_confidence": alignment.get("confidence"),
        "rbf_condition_number": rbf.get("condition_number"),
        "rbf_ill_conditioned": None if ill is None else int(bool(ill)),
        "details": {
            "per_feature_point": stats.get("per_feature_point") or {},
            "per_region": stats.get("per_region") or {},
            "actor_per_feature_point": actor.get("per_feature_point") or {},
            "actor_per_region": actor.get("per_region") or {},
            "ratio_per_region": ratio.get("per_region") or {},
            "alignment_flags": alignment.get("flags") or [],
            "take_filled_share": cleaning.get("take_filled_share"),
        },
    }


def _db_path(ctx: Any) -> Path:
    rel = Path(ctx.params.get("db_path", DEFAULTS["db_path"]))
    if rel.is_absolute():
        return rel
    corpus = ctx.corpus or {}
    if not corpus.get("output_dir"):
        raise InputError("ctx.corpus", "no output_dir for the statistics database")
    return Path(corpus["output_dir"]) / rel


def run_item(ctx: Any) -> dict:
    """Read every stats item, check, append this run to the database, write flags and summary."""
    corpus = ctx.corpus or {}
    run_id = corpus.get("run_id")
    if not run_id:
        raise InputError("ctx.corpus", "no run_id")
    rows = []
    for folder in sorted(Path(p) for p in ctx.inputs.get("stats") or []):
        path = folder / "stats.json"
        try:
            rows.append(take_row(load_json(path)))
        except (OSError, ValueError) as exc:
            raise InputError(path, f"cannot read stats: {exc}") from exc
        if not rows[-1]["sentence"] or not rows[-1]["character"]:
            raise InputError(path, "no sentence or character")
    rows.sort(key=lambda r: (r["sentence"], r["character"]))

    db_path = _db_path(ctx)
    conn = statsdb.connect(db_path)
    try:
        previous = {}
        for r in rows:
            if r["input_digest"]:
                prev = statsdb.previous_row(
                    conn, sentence=r["sentence"], character=r["character"],
                    input_digest=r["input_digest"], exclude_run=run_id,
                )
                if prev is not None:
                    previous[(r["sentence"], r["character"])] = prev
    finally:
        conn.close()

    params = {**DEFAULTS, **(ctx.params or {})}
    findings = run_checks(rows, CheckContext(params=params, previous=previous))
    run = {
        "run_id": run_id,
        "started_at": corpus.get("started_at")
        or datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": corpus.get("command"),
        "manifest_digest": corpus.get("manifest_digest") or _file_sha256(corpus.get("manifest")),
        "code_version": corpus.get("code_version") or code_version(),
    }
    statsdb.append_run(db_path, run, rows, [asdict(f) for f in findings])

    by_check = {c.name: 0 for c in CHECKS}
    for f in findings:
        by_check[f.check] = by_check.get(f.check, 0) + 1
    per_character = {}
    for character in sorted({r["character"] for r in rows}):
        stds = [r["std"] for r in rows if r["character"] == character and _finite(r["std"])]
        ratios = [r["ratio_std"] for r in rows
                  if r["character"] == character and _finite(r["ratio_std"])]
        per_character[character] = {
            "n_takes": sum(1 for r in rows if r["character"] == character),
            "median_std": float(np.median(stds)) if stds else None,
            "max": max((r["max"] for r in rows
                        if r["character"] == character and _finite(r["max"])), default=None),
            "median_ratio_std": float(np.median(ratios)) if ratios else None,
            "n_findings": sum(1 for f in findings if f.character == character),
        }
    flags = {
        "run_id": run_id,
        "checks": [{"name": c.name, "description": c.description} for c in CHECKS],
        "findings": [asdict(f) for f in findings],
    }
    summary = {
        "run_id": run_id,
        "n_takes": len(rows),
        "n_findings": len(findings),
        "findings_by_check": by_check,
        "per_character": per_character,
        "database": str(db_path),
        "n_previous_compared": len(previous),
    }
    save_json(Path(ctx.out_dir) / "flags.json", flags)
    save_json(Path(ctx.out_dir) / "summary.json", summary)
    return {"n_takes": len(rows), "n_findings": len(findings), "database": str(db_path)}


def _file_sha256(path: Any) -> str | None:
    if not path or not Path(path).is_file():
        return None
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
