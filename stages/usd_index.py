"""USD index stage: the corpus index of one character, one variant per sentence.

Published as ``<character>/usd/index.usda`` beside ``sentences/``: one prim (named after the
character) with a variant set ``sentence``, one variant per sentence, each holding a payload of
that sentence's stage and its text (the prim's documentation and customData), the first sentence
selected. Every DCC shows one sentence at a time (Blender's importer, which loads every payload,
imports the selected one only); switching the variant (usdview's Metadata tab) plays another.
Reads every ``usd`` item's :class:`pipeline.artifacts.UsdSentence`; the layer's content is
:func:`pipeline.formats.usd.index_stage`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.artifacts import UsdSentence
from pipeline.engine.item import ItemContext
from pipeline.errors import StageError
from pipeline.formats import usd as usd_io
from pipeline.params import StageParams, param

__all__ = ["Params", "UsdIndexParams", "run_item"]


@dataclass(frozen=True)
class UsdIndexParams(StageParams):
    """Parameters of the ``usd_index`` stage."""

    arc: str = param("payload", help="payload | reference", choices=usd_io.ARCS)


Params = UsdIndexParams


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Write ``index.usda`` from every ``usd`` item of this character (``sentence.json``)."""
    params: UsdIndexParams = ctx.params
    folders = ctx.inputs["usd"]
    folders = [folders] if isinstance(folders, (str, Path)) else list(folders)
    rows = [UsdSentence.load(folder) for folder in folders]
    if not rows:
        raise StageError(ctx.stage, ctx.item, "no sentences to index")
    try:
        spec = usd_io.index_stage(
            [dataclasses.asdict(r) for r in rows], character=ctx.partition["character"], arc=params.arc,
            up_axis=rows[0].up_axis, meters_per_unit=float(rows[0].meters_per_unit),
        )
    except ValueError as exc:
        raise StageError(ctx.stage, ctx.item, str(exc)) from exc
    usd_io.write_index_stage(Path(ctx.out_dir) / "index.usda", spec)
    return {"sentences": len(spec.entries), "fps": spec.fps, "end_time": spec.end_time, "default": spec.default}
