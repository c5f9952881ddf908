"""Stats stage: the displacement table (paper Table 2) and the figures of one sentence on one
character.

Inputs: ``retarget`` (:class:`~pipeline.artifacts.Retargeted`), ``rig``
(:class:`~pipeline.artifacts.Rig`), ``clip`` (the align item: ``<S>.npz``, a
:class:`~pipeline.artifacts.SentenceClip`, and ``alignment.json``, both optional) and ``clean``
(its ``report.json``, optional) and ``weights`` (the sentence's
:class:`~pipeline.artifacts.BlendWeights`, an optional input planned only when the corpus's
``output.deformers`` names ``blendshapes``). Outputs: ``displacement.csv`` (:mod:`pipeline.formats.table`) and
``stats.json`` (:class:`~pipeline.artifacts.TakeStats`, whose ``input_digest`` is this item's cache
key). The figures are computed by :mod:`pipeline.statistics`.

The headline ``std`` is the paper's, over the feature points driven by the corpus's declared
mouth labels (``ctx.markerset["mouth"]``, declared under ``reads:``); ``std_all_points`` is over
every feature point. ``displacement.csv`` holds every feature point's row.

``blendshapes`` in ``stats.json`` (:func:`pipeline.statistics.blendshape_figures`) is absent
(None) when the corpus has no blendshapes deformer (no ``weights`` input planned); when it has one
but the sentence's weights item failed (the input is planned but None), its figures are None with
the reason, never 0.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.artifacts import BlendWeights, Retargeted, Rig, SentenceClip
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError
from pipeline.formats.artifacts import load_json
from pipeline.formats.table import write_table
from pipeline.params import StageParams
from pipeline.statistics import blendshape_figures, checked_table, feature_names, take_statistics

__all__ = ["Params", "StatsParams", "run_item"]


@dataclass(frozen=True)
class StatsParams(StageParams):
    """The stats stage has no parameters: its figures are the paper's."""


Params = StatsParams


def _optional_json(path: Path | None) -> dict[str, Any] | None:
    if path is None or not path.exists():
        return None
    try:
        data = load_json(path)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"not valid JSON: {exc}") from exc
    return data if isinstance(data, dict) else None


def _optional_clip(folder: Path | None, sentence: str | None) -> SentenceClip | None:
    if folder is None or not sentence or not (folder / f"{sentence}.npz").exists():
        return None
    return SentenceClip.load(folder / f"{sentence}.npz")


def _blendshapes(ctx: ItemContext, n_frames: int, take: str | None) -> dict[str, Any] | None:
    """The blend weights' reconstruction figures; None when the corpus chooses no blendshapes
    (the planner gives no ``weights`` input), null figures when the weights item failed (None)."""
    if "weights" not in ctx.inputs:
        return None
    folder = ctx.inputs["weights"]
    solved = BlendWeights.load(folder) if folder is not None else None
    try:
        return blendshape_figures(solved, n_frames=n_frames)
    except ValueError as exc:
        raise InputError(Path(folder) / BlendWeights.FILE, str(exc), take=take) from exc


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Write ``displacement.csv`` and ``stats.json`` for one sentence on one character."""
    retarget_path = Path(ctx.inputs["retarget"]) / Retargeted.FILE
    take_id = (ctx.take or {}).get("id")
    sentence = (ctx.sentence or {}).get("id") or ctx.partition.get("sentence")
    character = (ctx.character or {}).get("name") or ctx.partition.get("character")
    retargeted = Retargeted.load(retarget_path)
    rig = Rig.load(ctx.inputs["rig"])
    clip_dir = Path(ctx.inputs["clip"]) if ctx.inputs.get("clip") else None
    clean_dir = Path(ctx.inputs["clean"]) if ctx.inputs.get("clean") else None
    try:
        names = feature_names(retargeted, rig)
        table = checked_table(retargeted.displacements, names)
    except ValueError as exc:
        raise InputError(retarget_path, str(exc), take=take_id) from exc
    stats = take_statistics(
        table, names, retargeted, rig,
        mouth=list(ctx.markerset["mouth"]),
        clip=_optional_clip(clip_dir, sentence),
        alignment=_optional_json(clip_dir / "alignment.json" if clip_dir else None),
        cleaning_report=_optional_json(clean_dir / "report.json" if clean_dir else None),
        sentence=str(sentence or ""), character=str(character or ""), take=take_id,
        # The item's cache key covers everything upstream of it (parameters, inputs, versions):
        # two rows with the same key were made from the same inputs (the QA regression check).
        input_digest=ctx.key or None,
        blendshapes=_blendshapes(ctx, int(table.shape[1]), take_id),
    )
    markers = list(rig.feature_markers) if len(rig.feature_markers) == len(names) else None
    write_table(Path(ctx.out_dir) / "displacement.csv", table, names, markers)
    stats.save(ctx.out_dir)
    return {"std": stats.std, "std_all_points": stats.std_all_points,
            "n_mouth_points": stats.mouth["n_feature_points"], "max": stats.max,
            "n_frames": stats.n_frames, "ratio_std": stats.ratio["std"],
            **({"blendshape_marker_error_mm": stats.blendshapes["marker_error_mm"]} if stats.blendshapes else {})}
