"""Clean stage: ``raw.npz`` (a RawTake) -> ``clean.npz`` (a CleanTake), ``clean.c3d``, ``report.json``.

The cleaning itself is :func:`pipeline.mocap.cleaning.clean_take`; this adapter picks the head
markers (the parameters', else the corpus marker set's) and the neutral frame (the parameters',
else the take's ``neutral_frame``), and writes the cleaned C3D with its per-sample status.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from pipeline.artifacts import ArtifactError, RawTake
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError, StageError
from pipeline.formats import c3d as c3d_io
from pipeline.formats.artifacts import save_json
from pipeline.mocap.cleaning import CleanParams, clean_take, cleaning_report
from pipeline.mocap.matching import resolve_labels

__all__ = ["Params", "run_item"]

Params = CleanParams


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Engine entry point: ``raw/raw.npz`` -> ``clean.npz``, ``clean.c3d``, ``report.json``.

    Errors name the take's C3D (the file a user can open; ``raw.npz`` when that cannot be read).
    """
    take_entry = ctx.take or {}
    take_id = take_entry.get("id")
    raw_path = Path(ctx.inputs["raw"]) / RawTake.FILE
    try:
        raw = RawTake.load(raw_path)
    except ArtifactError as exc:
        raise InputError(raw_path, f"cannot read the ingested take: {exc.reason}", take=take_id) from exc
    source = raw.c3d or raw_path      # the take's C3D, as ingest read it: the file a user can open
    p: CleanParams = ctx.params
    if p.head_labels is not None:   # the parameters' spelling may be the file's or another: resolve it
        heads = resolve_labels(p.head_labels, raw.labels, source=source, what="clean.head_labels")
    else:
        heads = tuple((ctx.markerset or {}).get("head", ()))   # the marker set's: the take's labels
    neutral = p.neutral_frame if p.neutral_frame is not None else take_entry.get("neutral_frame")
    p = dataclasses.replace(p, head_labels=heads, neutral_frame=neutral)
    try:
        result = clean_take(raw, p)
    except ValueError as exc:
        raise StageError(ctx.stage, ctx.item, f"cleaning {raw_path}: {exc}", file=source) from exc
    rep = cleaning_report(raw.valid, result)
    if take_id:
        rep["take"] = take_id
    result.save(ctx.out_dir)
    # In a child process: ezc3d's writer leaks ~1.5 MB per file, and a worker cleans many takes.
    # The labels as the take's C3D spells them, so the cleaned file matches the lab's own tools.
    spelled = list(raw.file_labels) if len(raw.file_labels) == len(result.labels) else list(result.labels)
    try:
        c3d_io.write_c3d_isolated(ctx.out_dir / "clean.c3d", result.markers, spelled, result.rate,
                                  units="mm", status=result.status)
    except ValueError as exc:   # a label no C3D can hold exactly
        raise InputError(source, f"cannot write the cleaned C3D with the take's labels: {exc}", take=take_id) from exc
    save_json(ctx.out_dir / "report.json", rep)
    return {
        "frames": rep["frames"],
        "gap_share_before": rep["gap_share_before"],
        "gap_share_after": rep["gap_share_after"],
        "spikes": rep["spikes"],
        "swaps": rep["swaps"],
        "cutoff_hz": rep["cutoff_hz"],
        "head_fit_rms_mm": rep["head_fit_rms_mm"]["mean"],
    }
