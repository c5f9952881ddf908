"""QA checks over the takes of a run: each check a small class that collects findings.

Each check has a ``name``, a one-line ``description`` and ``run(rows, context)`` returning
:class:`Finding` objects; checks collect, they never raise (like OpenUSD's compliance checker). A
*row* is the flat record of one (sentence, character), :func:`pipeline.qa.report.take_row` of its
:class:`~pipeline.artifacts.TakeStats`; :class:`CheckContext` carries the :class:`QaParams` and the
earlier rows the regression check compares with.

To add a check: a class with ``name``, ``description`` and ``run`` here (or a
:class:`ThresholdCheck` subclass for one figure against one limit, its limit a :class:`QaParams`
field), then add an instance to :data:`CHECKS`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeGuard

import numpy as np

from pipeline.params import StageParams, param

__all__ = [
    "AUDIO_UNUSABLE",
    "CHECKS",
    "MOTION_ONLY",
    "SEVERITIES",
    "AudioUnusable",
    "BlendshapeError",
    "Check",
    "CheckContext",
    "DisplacementLimit",
    "FilledShare",
    "Finding",
    "IllConditionedRbf",
    "MotionOnly",
    "MouthReach",
    "NoMouthStd",
    "QaParams",
    "RegionMotionLimit",
    "RegressionAgainstPrevious",
    "StdOutlier",
    "SyncUncertain",
    "ThresholdCheck",
    "robust_z",
    "run_checks",
]

SEVERITIES = frozenset({"info", "warning", "error"})


@dataclass(frozen=True)
class QaParams(StageParams):
    """The qa stage's parameters: the checks' limits and where the database lives."""

    std_z_max: float = param(3.5, above=0.0, help="|robust z| of a take's mouth std (the paper's) among its "
                             "character's takes above this: an outlier (Iglewicz & Hoaglin)")
    std_min_takes: int = param(5, min=1, help="fewer takes of a character: no outlier judgement")
    max_filled_share: float = param(0.2, min=0.0, max=1.0, help="share of the sentence's marker samples "
                                    "filled by cleaning above this: a finding")
    max_condition_number: float = param(1e12, above=0.0, help="RBF condition number above this: "
                                        "ill-conditioned")
    max_relative_displacement: float | None = param(1.0, above=0.0, help="displacement limit in units of "
                                                    "the character's rest size, unless displacement_limits "
                                                    "names the character (null: no relative limit)")
    displacement_limits: dict[str, float] = param({}, help="character -> absolute displacement limit in "
                                                  "character units")
    max_mouth_reach: float = param(3.0, above=0.0, help="the mouth feature points' motion moves a vertex "
                                   "farther than this from the mouth, in units of the character's rest size "
                                   "(pipeline.statistics.reach): a bad rig")
    max_region_motion: float = param(1.0, above=0.0, help="a region's largest feature point displacement above "
                                     "this many rest sizes: a finding")
    max_blendshape_error_mm: float = param(0.35, above=0.0, help="the blend weights' mean driving-marker "
                                           "reconstruction error of a sentence above this (actor mm): a finding "
                                           "(BlendshapeError says what was measured)")
    max_change_share: float = param(0.01, min=0.0, help="regression: relative change of std, std_all_points, "
                                    "mean, max, actor_std, ratio_std or blendshape_marker_error_mm between two "
                                    "runs of the same inputs")
    db_path: str = param("qa/stats.sqlite", help="the statistics database, relative to the output dir")


_QA_FIELDS = frozenset(f.name for f in dataclasses.fields(QaParams))
_REGRESSION_FIELDS = ("std", "std_all_points", "mean", "max", "actor_std", "ratio_std", "blendshape_marker_error_mm")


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

    params: QaParams = field(default_factory=QaParams)
    # (sentence, character) -> the latest earlier row whose input_digest (the stats item's cache
    # key) equals this run's: the same inputs made again
    previous: Mapping[tuple[str, str], Mapping[str, Any]] = field(default_factory=dict)


class Check(Protocol):
    """What a check is: a name, a one-line description, and findings from the rows."""

    name: str
    description: str

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]: ...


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
    """A take whose mouth std (the paper's ``std``, not ``std_all_points``) is far from its
    character's median. Takes without a mouth std are not judged (:class:`NoMouthStd` says so)."""

    name = "std_outlier"
    description = "take's mouth displacement std (the paper's) far from its character's median (robust z via MAD)"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        z_max, min_takes = ctx.params.std_z_max, ctx.params.std_min_takes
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
                        f"mouth std {r['std']:.6g} vs the character's median {median:.6g} "
                        f"(robust z {zi:+.1f})", float(zi), z_max,
                    ))
        return out


_FLAG_WHEN = frozenset({"below", "above"})


class ThresholdCheck:
    """A check that compares one figure of each row with one limit parameter.

    A subclass sets ``field`` (the row's key), ``param`` (the limit's field of
    :class:`QaParams`), ``flag_when`` (``"below"`` or ``"above"`` the limit) and ``message``, a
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
        if cls.param not in _QA_FIELDS:
            raise ValueError(f"Expected `param` to be a QaParams field, got {cls.param!r}")

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        limit = float(getattr(ctx.params, self.param))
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


SYNC_UNCERTAIN = "sync_uncertain"   # pipeline.mocap.alignment.SYNC_UNCERTAIN (qa imports numpy only)


class SyncUncertain:
    """The take's audio offset is not trusted: the align stage's ``sync_uncertain`` flag.

    The align stage decides it (its calibrated confidence below ``align.sync_threshold``), once;
    this check only reports it, with the confidence and the threshold, so there is one threshold
    and one decision (a take of a corpus with ``on_uncertain_sync: flag``: the clips were cut with
    the estimate).
    """

    name = SYNC_UNCERTAIN
    description = "the audio offset is not trusted (align's calibrated sync confidence below its threshold)"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        out = []
        for r in rows:
            details = r.get("details") or {}
            if SYNC_UNCERTAIN not in (details.get("alignment_flags") or ()):
                continue
            conf, limit, offset = r.get("sync_confidence"), details.get("sync_threshold"), r.get("offset_ms")
            figures = (f"confidence {conf:.3g}" if _finite(conf) else "confidence unknown") + (
                f" < threshold {limit:g}" if _finite(limit) else "")
            at = f"; the clips were cut at {offset:+.1f} ms" if _finite(offset) else ""
            out.append(Finding(
                self.name, "warning", r["sentence"], r["character"],
                f"sync uncertain: {figures}{at}; give offset_ms in take {r.get('take') or '?'}'s "
                "manifest entry", float(conf) if _finite(conf) else None,
                float(limit) if _finite(limit) else None,
            ))
        return out


class NoMouthStd:
    """A take without the paper's std: the marker set declares no mouth, or the character drives
    none of its labels. Said once per take, with the stats stage's reason, rather than judging
    the all-points figure in its place."""

    name = "no_mouth_std"
    description = "no mouth std (the paper's): no mouth declared, or the character drives no mouth marker"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        return [Finding(self.name, "warning", r["sentence"], r["character"],
                        str(r.get("mouth_reason") or "no mouth std"))
                for r in rows if not _finite(r.get("std")) and "mouth_reason" in r]


MOTION_ONLY = "motion_only"        # pipeline.mocap.alignment.MOTION_ONLY
AUDIO_UNUSABLE = "audio_unusable"  # this check's name; the align flags it reports:
_AUDIO_FLAGS = {"audio_missing": "its WAV is missing on disk", "audio_silent": "its WAV is silent"}


def _alignment_flags(row: Mapping[str, Any]) -> Sequence[str]:
    return (row.get("details") or {}).get("alignment_flags") or ()


class MotionOnly:
    """The take was aligned and published without audio (the align stage's ``motion_only`` flag):
    segmented by its ranges or its mouth's motion, no audio in USD or on the dashboard."""

    name = MOTION_ONLY
    description = "motion only: the take has no usable audio (none declared, or a missing or silent WAV)"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        return [Finding(self.name, "info", r["sentence"], r["character"],
                        f"motion only: take {r.get('take') or '?'} has no usable audio; the sentence has no "
                        "audio in USD or on the dashboard")
                for r in rows if MOTION_ONLY in _alignment_flags(r)]


class AudioUnusable:
    """A declared WAV that is missing on disk or silent, accepted because the take gives
    ``offset_ms`` and ``ranges`` (the align flags ``audio_missing`` and ``audio_silent``)."""

    name = AUDIO_UNUSABLE
    description = "the take's declared WAV is missing or silent; it was processed from its offset_ms and ranges"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        out = []
        for r in rows:
            why = [text for flag, text in _AUDIO_FLAGS.items() if flag in _alignment_flags(r)]
            if why:
                out.append(Finding(self.name, "warning", r["sentence"], r["character"],
                                   f"take {r.get('take') or '?'}: {' and '.join(why)}; processed without audio "
                                   "from the manifest's offset_ms and ranges (replace the WAV, or drop wav from "
                                   "the take's entry if it has none)"))
        return out


class FilledShare(ThresholdCheck):
    name = "filled_share"
    description = "too large a share of the take's marker samples filled by cleaning"
    field, param, flag_when = "filled_share", "max_filled_share", "above"
    message = "{value_pct:.1f}% of samples filled (limit {limit_pct:g}%)"


class IllConditionedRbf:
    name = "ill_conditioned_rbf"
    description = "the character's RBF map is flagged ill-conditioned or its condition number huge"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        limit = ctx.params.max_condition_number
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
        limits: Mapping[str, float] = ctx.params.displacement_limits
        relative = ctx.params.max_relative_displacement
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


class MouthReach:
    """The mouth feature points' motion moves vertices far from the mouth: the rig's weights
    reach too far (the legs, a flipper, the back of the head move with the lips).

    The stats stage measures it (:func:`pipeline.statistics.reach.mouth_reach`: a vertex moves
    when it moves a tenth of the mouth's largest motion); the limit is in rest sizes. Measured:
    1.5 to 2.4 on the six shipped characters, 1.7 to 1.9 on the shared bust, goat head and cow,
    3.6 on the penguin, whose flipper moves with its beak. (Moving vertices in no region are
    counted, not judged: every healthy rig has some between its regions.)"""

    name = "mouth_reach"
    description = "the mouth's motion moves vertices far from the mouth (a bad rig)"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        limit = ctx.params.max_mouth_reach
        out = []
        for r in rows:
            reach = (r.get("details") or {}).get("mouth_reach") or {}
            far = reach.get("reach")
            if _finite(far) and far > limit:
                out.append(Finding(self.name, "error", r["sentence"], r["character"],
                                   f"mouth motion reaches too far: it moves vertex {reach.get('farthest_vertex')} "
                                   f"at {far:.2f} rest sizes from the mouth (limit {limit:g}); check the "
                                   "character's feature points and regions (`character check`)", float(far), limit))
        return out


class RegionMotionLimit:
    """A region whose largest feature point displacement exceeds a limit relative to the head's
    size (the character's rest size): a wild region, whatever the limit of single points."""

    name = "region_motion"
    description = "a region's largest displacement is too large for the head's size"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        limit = ctx.params.max_region_motion
        out = []
        for r in rows:
            size = r.get("rest_size")
            if not (_finite(size) and size > 0):
                continue
            regions = (r.get("details") or {}).get("per_region") or {}
            over = {name: s["max"] / size for name, s in sorted(regions.items())
                    if _finite(s.get("max")) and s["max"] / size > limit}
            if over:
                worst = max(over.values())
                out.append(Finding(self.name, "warning", r["sentence"], r["character"],
                                   "regions moving more than the limit for the head's size: "
                                   + ", ".join(f"{k} {v:.2f}" for k, v in over.items())
                                   + f" rest sizes (limit {limit:g})", float(worst), limit))
        return out


class BlendshapeError:
    """The sentence's blend weights reconstruct its driving markers badly: a basis too small or
    not spanning the performance, or a solver that did not fit (the corpus chooses the
    blendshapes deformer; rows without it are not judged).

    The figure is the weights stage's mean over frames of the mean driving-marker error, in the
    actor's mm (:mod:`pipeline.statistics.blendshape`). A sentence whose weights item failed has
    no figure: it is a finding too, with the stats stage's reason, not a pass.

    The limit (0.35 mm) from the sample corpus's 10 sentences on serpent, NNLS on the generated
    basis: 0.14 to 0.23 mm with the default 24 shapes, 0.18 to 0.30 with 12, 0.18 to 0.40 with 8,
    0.37 to 0.47 with 4 and 0.41 to 0.67 with 2, against a mean marker motion of 1.6 to 2.0 mm
    (the error of zero weights). It passes every sentence of the default basis with a margin of
    1.5 and flags every one of a basis of 4 or 2 shapes. It is absolute: an actor who moves much
    more than the sample's may need a larger one (``stage_parameters.qa``)."""

    name = "blendshape_error"
    description = "the blend weights reconstruct the sentence's driving markers worse than the limit (mm)"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        limit = ctx.params.max_blendshape_error_mm
        return [f for f in (self._judge(r, limit) for r in rows) if f is not None]

    def _judge(self, r: Mapping[str, Any], limit: float) -> Finding | None:
        value, reason = r.get("blendshape_marker_error_mm"), r.get("blendshape_reason")
        if not _finite(value):      # no figure: a finding when the stats stage says why (weights failed)
            return Finding(self.name, "warning", r["sentence"], r["character"],
                           f"no blendshape reconstruction error: {reason}", None, limit) if reason else None
        if value <= limit:
            return None
        p95 = r.get("blendshape_marker_error_p95_mm")
        at = f" (p95 {p95:.3g} mm)" if _finite(p95) else ""
        basis = f"{r.get('blendshape_method') or '?'}, {r.get('blendshape_shapes') or '?'} shapes"
        return Finding(self.name, "warning", r["sentence"], r["character"],
                       f"blendshape marker reconstruction error {value:.3g} mm{at} above the limit {limit:g} mm "
                       f"({basis}): the basis does not span this sentence (more shapes, or a range-of-motion take)",
                       float(value), limit)


class RegressionAgainstPrevious:
    """Figures that differ from an earlier run's row with the same ``input_digest``.

    The digest is the stats item's cache key, which covers everything upstream of it (parameters,
    inputs, code versions): equal keys mean the same inputs were made again (a forced rerun, a
    cleared cache, code changed without a version bump), so different figures are a regression.
    A parameter or input change gives a new key and is never compared.
    """

    name = "regression"
    description = "figures changed against the previous run although the inputs did not"

    def run(self, rows: Sequence[Mapping[str, Any]], ctx: CheckContext) -> list[Finding]:
        share = ctx.params.max_change_share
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


CHECKS: tuple[Check, ...] = (
    StdOutlier(), NoMouthStd(), SyncUncertain(), MotionOnly(), AudioUnusable(), FilledShare(),
    IllConditionedRbf(), DisplacementLimit(), MouthReach(), RegionMotionLimit(), BlendshapeError(),
    RegressionAgainstPrevious(),
)


def run_checks(
    rows: Sequence[Mapping[str, Any]], ctx: CheckContext, *, checks: Sequence[Check] = CHECKS
) -> list[Finding]:
    """Every check's findings, in check order then (sentence, character) order."""
    findings: list[Finding] = []
    for check in checks:
        found = check.run(rows, ctx)
        findings.extend(sorted(found, key=lambda f: (f.sentence, f.character)))
    return findings
