"""Take-page stage: the QA dashboard's page of one take, ``qa/takes/<character>_<sentence>.html``.

Sentence-character partition, after the take's stats item and, where they are in the plan, its
render and USD items (``optional`` inputs: a failed render leaves the page without renders, and
the page is made again once the render succeeds). The page is cached like any item, so a nightly
run with nothing changed rewrites none of the corpus's take pages; only the dashboard stage's
index page and its small per-character data files are rebuilt every run.

Inputs: ``stats`` (:class:`~pipeline.artifacts.TakeStats` and ``displacement.csv``, read by
:mod:`pipeline.formats.table`), ``renders`` (:class:`~pipeline.artifacts.RenderRecord`, for the
preview's geometry; optional) and what is published under ``ctx.output_dir``. The page is built by
:mod:`pipeline.dashboard.take_page`. Output: ``page.html``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.artifacts import RenderRecord, TakeStats
from pipeline.dashboard.take_page import TakeView, find_media, take_page_html
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError
from pipeline.formats.table import read_table
from pipeline.params import StageParams

__all__ = ["Params", "TakePageParams", "load_take", "run_item"]


@dataclass(frozen=True)
class TakePageParams(StageParams):
    """The take_page stage has no parameters: the page shows everything of the take."""


Params = TakePageParams


def load_take(folder: Path, output_dir: Path, *, render: Path | None = None) -> TakeView:
    """The :class:`~pipeline.dashboard.take_page.TakeView` of a stats item's artifact folder, with
    the media published under ``output_dir`` (``render``: the render item's artifact folder, for
    the preview's geometry). Raises InputError (or ArtifactError) naming the file that cannot be
    read."""
    preview = RenderRecord.load(render).preview if render is not None else None
    stats = TakeStats.load(folder)
    names, tab = read_table(folder / "displacement.csv")
    if not stats.sentence or not stats.character:
        raise InputError(folder / TakeStats.FILE, "no sentence or character")
    return TakeView(sentence=stats.sentence, character=stats.character, stats=stats,
                    feature_names=names, table=tab,
                    media=find_media(output_dir, stats.character, stats.sentence,
                                     take=stats.take, preview=preview))


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Write ``page.html`` for the item's take from its stats item and the published media."""
    if ctx.output_dir is None:
        raise InputError("ctx.output_dir", "no output folder to find the published media in")
    render = ctx.inputs.get("renders")
    take = load_take(Path(ctx.inputs["stats"]), Path(ctx.output_dir),
                     render=Path(render) if render is not None else None)
    text = (ctx.sentence or {}).get("text")
    html = take_page_html(take, text=str(text) if text else None)
    (Path(ctx.out_dir) / "page.html").write_text(html, encoding="utf-8")
    media = take.media
    return {"preview_frames": int((media.get("preview") or {}).get("count") or 0),
            "audio": bool(media.get("audio")),
            "contact_sheet": bool(media.get("contact_sheet"))}
