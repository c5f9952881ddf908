"""The corpus index of one character: one prim per sentence, each a payload of its stage.

Published as ``<character>/usd/index.usda`` beside ``sentences/``; opening it with payloads
unloaded lists the corpus (the sentence text is each prim's documentation and customData), and
loading a prim plays that sentence. Every sentence prim composes the whole character at the
origin, so load one at a time (or a few, and move them apart).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pipeline.errors import InputError, StageError
from pipeline.formats import usd as usd_io
from pipeline.formats.artifacts import load_json

__all__ = ["ARCS", "index_stage", "run_item"]

ARCS = frozenset({"payload", "reference"})
SENTENCES_DIR = "./sentences"


def index_stage(
    sentences: Sequence[Mapping[str, Any]],
    *,
    character: str,
    arc: str = "payload",
    up_axis: str = "Y",
    meters_per_unit: float = 0.01,
) -> usd_io.IndexStage:
    """The index stage's content.

    Parameters
    ----------
    sentences : sequence of mappings
        One per sentence, with ``sentence``, ``text``, ``fps``, ``n_frames`` and ``stage`` (the
        sentence stage's file name in the sentences folder); ``take`` if known.
    character : str
    arc : {"payload", "reference"}
        Payloads let a DCC list the corpus without loading every sentence.

    Raises
    ------
    ValueError
        If there are no sentences, a sentence is listed twice, or the frame rates differ (a
        stage has a single timeCodesPerSecond).
    """
    if arc not in ARCS:
        raise ValueError(f"`arc` must be one of {sorted(ARCS)}, got {arc!r}")
    if not sentences:
        raise ValueError("`sentences` must hold at least one sentence, got none")
    rows = sorted(sentences, key=lambda s: str(s["sentence"]))
    ids = [str(s["sentence"]) for s in rows]
    names = [usd_io.prim_name(i) for i in ids]
    if len(set(names)) != len(names):
        raise ValueError(f"`sentences` lists a sentence twice: {sorted(ids)}")
    rates = {float(s["fps"]) for s in rows}
    if len(rates) != 1:
        raise ValueError(f"`sentences` must share one fps, got {sorted(rates)}")
    entries = tuple(
        usd_io.IndexEntry(
            name=name,
            asset=f"{SENTENCES_DIR}/{s['stage']}",
            text=str(s.get("text", "")),
            data={"sentence": str(s["sentence"]), "take": str(s.get("take") or ""),
                  "frames": int(s["n_frames"])},
        )
        for name, s in zip(names, rows, strict=True)
    )
    root = usd_io.prim_name(f"{character}_corpus")
    return usd_io.IndexStage(
        root=root,
        fps=rates.pop(),
        end_time=float(max(int(s["n_frames"]) for s in rows) - 1),
        entries=entries,
        arc=arc,
        up_axis=up_axis,
        meters_per_unit=float(meters_per_unit),
        metadata={"character": character, "sentences": len(entries)},
    )


def run_item(ctx: Any) -> dict:
    """Write ``index.usda`` from every ``usd`` item of this character (``sentence.json``)."""
    arc = str(ctx.params.get("arc", "payload"))
    if arc not in ARCS:
        raise ValueError(f"parameter `arc` must be one of {sorted(ARCS)}, got {arc!r}")
    folders = ctx.inputs["usd"]
    folders = [folders] if isinstance(folders, (str, Path)) else list(folders)
    rows = []
    for folder in folders:
        path = Path(folder) / "sentence.json"
        try:
            rows.append(load_json(path))
        except (OSError, ValueError) as exc:
            raise InputError(path, f"cannot read: {exc}") from exc
    character = (ctx.character or {}).get("name") or ctx.partition.get("character", "character")
    if not rows:
        raise StageError(ctx.stage, ctx.item, "no sentences to index")
    try:
        spec = index_stage(
            rows, character=character, arc=arc, up_axis=rows[0].get("up_axis", "Y"),
            meters_per_unit=float(rows[0].get("meters_per_unit", 0.01)),
        )
    except ValueError as exc:
        raise StageError(ctx.stage, ctx.item, str(exc)) from exc
    usd_io.write_index_stage(Path(ctx.out_dir) / "index.usda", spec)
    return {"sentences": len(spec.entries), "fps": spec.fps, "end_time": spec.end_time}
