"""What a plan would cost: the bytes it writes to the cache and the output folder, its run time,
and whether the volumes have the room.

Every item to run gets three figures, ``bytes`` (its artifact files, in ``build/artifacts``),
``published_bytes`` (its deliverables, in the output folder) and ``seconds``, from the first of:

1. ``measured``: what the same item measured the last time it ran (the state database);
2. ``stage mean``: the mean of what the stage's items measured, for an item that never ran;
3. ``declared``: the stage manifest's ``estimate:`` (``output_mb``, ``published_mb``,
   ``seconds`` per item, measured on the sample corpus at the default parameters);
4. none: the item counts as unknown.

Items planned as ``runs if <upstream> changes`` are added up apart: they run only when an
upstream output comes out different. Seconds are item-seconds; the wall time is about that over
the number of workers.
"""

from __future__ import annotations

import os
import shutil
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.engine.manifests import StageSpec
from pipeline.engine.planner import UPSTREAM_CANNOT_RUN, Plan

__all__ = ["SOURCES", "Estimate", "estimate_plan", "format_estimate", "free_bytes", "space_warnings"]

SOURCES = ("measured", "stage mean", "declared", "unknown")
_MB = 1_000_000


@dataclass
class Estimate:
    """The summed figures of the items a plan would run (``maybe_*``: those that run only if an
    upstream output changes), and how many items each figure came from, by source."""

    items: int = 0
    bytes: float = 0.0
    published_bytes: float = 0.0
    seconds: float = 0.0
    maybe_items: int = 0
    maybe_bytes: float = 0.0
    maybe_published_bytes: float = 0.0
    maybe_seconds: float = 0.0
    sources: Counter = field(default_factory=Counter)
    declared_stages: list[str] = field(default_factory=list)   # the stages whose declared figures were used

    def as_dict(self) -> dict[str, Any]:
        return {"items": self.items, "bytes": round(self.bytes), "published_bytes": round(self.published_bytes),
                "seconds": round(self.seconds, 1), "maybe_items": self.maybe_items,
                "maybe_bytes": round(self.maybe_bytes), "maybe_published_bytes": round(self.maybe_published_bytes),
                "maybe_seconds": round(self.maybe_seconds, 1), "sources": {s: self.sources[s] for s in SOURCES},
                "declared_stages": self.declared_stages}


def _declared(spec: StageSpec | None) -> dict[str, float] | None:
    if spec is None or not spec.estimate:
        return None
    e = spec.estimate
    return {"bytes": float(e.get("output_mb", 0.0)) * _MB, "published_bytes": float(e.get("published_mb", 0.0)) * _MB,
            "duration_s": float(e.get("seconds", 0.0))}


def estimate_plan(plan: Plan, stages: Mapping[str, StageSpec],
                  measurements: Mapping[str, Mapping[str, float]]) -> Estimate:
    """Add up the figures of every item ``plan`` would run (see the module docstring)."""
    by_stage: dict[str, list[Mapping[str, float]]] = {}
    for name, m in measurements.items():
        by_stage.setdefault(name.split("/", 1)[0], []).append(m)
    means = {stage: {k: sum(m.get(k, 0.0) for m in rows) / len(rows) for k in ("bytes", "published_bytes",
                                                                            "duration_s")}
             for stage, rows in by_stage.items()}
    est = Estimate()
    declared: set[str] = set()
    for item in plan.items.values():
        if item.cached or item.plan_error is not None or item.reason.startswith(UPSTREAM_CANNOT_RUN):
            continue
        figures, source = measurements.get(item.item), "measured"
        if figures is None:
            figures, source = means.get(item.stage), "stage mean"
        if figures is None:
            figures, source = _declared(stages.get(item.stage)), "declared"
            if figures is not None:
                declared.add(item.stage)
        if figures is None:
            figures, source = {}, "unknown"
        est.sources[source] += 1
        size, published, seconds = (float(figures.get(k, 0.0)) for k in ("bytes", "published_bytes", "duration_s"))
        if item.waits_on:
            est.maybe_items += 1
            est.maybe_bytes += size
            est.maybe_published_bytes += published
            est.maybe_seconds += seconds
        else:
            est.items += 1
            est.bytes += size
            est.published_bytes += published
            est.seconds += seconds
    est.declared_stages = sorted(declared)
    return est


def free_bytes(path: str | Path) -> tuple[int, int]:
    """Free bytes on the volume that holds ``path`` (or would: its nearest existing parent), and
    that volume's device number."""
    p = Path(path).resolve()
    while not p.exists() and p != p.parent:
        p = p.parent
    return shutil.disk_usage(p).free, os.stat(p).st_dev


def space_warnings(est: Estimate, *, build_dir: Path, output_dir: Path,
                   free_of: Callable[[Path], tuple[int, int]] = free_bytes) -> list[str]:
    """A warning for each volume whose free space is short of what the plan writes there.

    ``free_of(path) -> (free bytes, device)`` (:func:`free_bytes`, or a figure given by a test);
    the cache and the output folder on one device need their sum.
    """
    (build_free, build_dev), (out_free, out_dev) = free_of(build_dir), free_of(output_dir)
    need_build, need_out = est.bytes + est.maybe_bytes, est.published_bytes + est.maybe_published_bytes
    if build_dev == out_dev:
        need = need_build + need_out
        if need > out_free:
            return [f"{output_dir} and {build_dir} are on one volume with {_size(out_free)} free; the run "
                    f"would write about {_size(need)} there ({_size(need_out)} of deliverables, "
                    f"{_size(need_build)} of cache): free some space, or give --out / --build on another volume"]
        return []
    warnings = []
    if need_out > out_free:
        warnings.append(f"{output_dir} has {_size(out_free)} free; the run would publish about {_size(need_out)} "
                        "there: free some space, or give --out on a larger volume")
    if need_build > build_free:
        warnings.append(f"{build_dir} has {_size(build_free)} free; the run would cache about {_size(need_build)} "
                        "there: free some space, or give --build on a larger volume")
    return warnings


def format_estimate(est: Estimate, *, build_dir: Path, output_dir: Path, workers: int,
                    free_of: Callable[[Path], tuple[int, int]] = free_bytes) -> str:
    """Two lines: what the run writes where and how long it takes, then where the figures come from."""
    if not est.items and not est.maybe_items:
        return "estimate: nothing to run"
    maybe = (f" (and up to {_size(est.maybe_bytes)} / {_size(est.maybe_published_bytes)} / "
             f"{_duration(est.maybe_seconds)} more for the {est.maybe_items} item(s) that run only if their "
             "upstream output changes)") if est.maybe_items else ""
    wall = est.seconds / max(workers, 1)
    lines = [f"estimate: {est.items} item(s) write about {_size(est.bytes)} to {build_dir} "
             f"({_size(free_of(build_dir)[0])} free) and publish {_size(est.published_bytes)} to {output_dir} "
             f"({_size(free_of(output_dir)[0])} free), {_duration(est.seconds)} of work "
             f"(about {_duration(wall)} on {workers} worker(s)){maybe}"]
    parts = [f"{est.sources['measured']} from what the same item measured last time",
             f"{est.sources['stage mean']} from its stage's measured mean"]
    declared = est.sources["declared"]
    parts.append(f"{declared} from the stage manifests' declared figures"
                 + (f" ({', '.join(est.declared_stages)})" if declared else ""))
    if est.sources["unknown"]:
        parts.append(f"{est.sources['unknown']} unknown (counted as 0)")
    lines.append(f"  figures: {'; '.join(parts)}")
    return "\n".join(lines)


def _size(n: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n:.0f} B"


def _duration(s: float) -> str:
    if s >= 3600:
        return f"{s / 3600:.1f} h"
    if s >= 60:
        return f"{s / 60:.1f} min"
    return f"{s:.0f} s"
