"""Dashboard stage: the QA dashboard's index page and per-character data files.

Corpus partition, run every run after the qa stage (so the statistics database already holds this
run) and after the take pages (the take_page stage, one cached item per take). The site is plain
files that work from ``file://`` and from ``python -m http.server`` on the output folder; nothing
is fetched from the network. Layout under ``out/qa/``: :mod:`pipeline.dashboard.layout`.

Inputs: every ``stats`` item (:class:`~pipeline.artifacts.TakeStats`, of which the index keeps a
:class:`~pipeline.dashboard.index.TakeSummary`), the ``qa`` item (``flags.json``,
``summary.json``), every ``align`` item that succeeded or is held (the engine gives this ``all``
input the held items' folders too: a held take's ``alignment.json`` has ``status: held`` and
becomes a :class:`~pipeline.dashboard.index.WaitingTake`), the statistics database and the take
pages published. The pages are built by
:mod:`pipeline.dashboard.index`. Output: ``site/`` (``index.html``, ``data/<character>.js``,
``assets/``), so a nightly run with nothing changed costs a fraction of a second per thousand
takes here.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pipeline.artifacts import TakeStats
from pipeline.dashboard.index import DashboardParams, TakeSummary, WaitingTake, iter_site, take_history
from pipeline.dashboard.layout import ASSETS_DIR, placement_sheet_name, take_page_name
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError
from pipeline.formats import statsdb
from pipeline.formats.artifacts import load_json

__all__ = ["DashboardParams", "Params", "run_item"]

Params = DashboardParams


def _summary(folder: Path) -> TakeSummary:
    path = folder / TakeStats.FILE
    stats = TakeStats.load(path)
    if not stats.sentence or not stats.character:
        raise InputError(path, "no sentence or character")
    # Only what the index shows: the per-feature-point figures of 9174 takes would be most of
    # this item's memory.
    return TakeSummary.from_stats(stats)


def _waiting(folders: list[Any]) -> list[WaitingTake]:
    """The capture takes the align stage holds for a manual offset (``status: held``)."""
    waiting = []
    for folder in sorted(Path(p) for p in folders):
        path = folder / "alignment.json"
        try:
            record = load_json(path)
        except (OSError, ValueError) as exc:
            raise InputError(path, f"cannot read the align stage's record: {exc}") from exc
        if record.get("status") == "held":
            waiting.append(WaitingTake.from_record(record))
    return waiting


def _history(db: Path, trend_runs: int) -> tuple[list[dict[str, Any]], dict[tuple[str, str], list[float | None]]]:
    """The database's last ``trend_runs`` runs and each take's std in them."""
    if not os.path.lexists(db):  # statsdb.connect would create an empty file (a folder or FIFO there: its error)
        return [], {}
    # Trends show the last runs only, and read one column: the database grows every night.
    runs = statsdb.read_runs(db)[-trend_runs:]
    rows = statsdb.read_figure(db, "std", run_ids=[r["run_id"] for r in runs])
    return runs, take_history(runs, rows)


def _run_info(corpus: Mapping[str, Any], flags: dict[str, Any], runs: list[dict[str, Any]],
              output_dir: Path) -> dict[str, Any]:
    run_id = corpus.get("run_id") or flags.get("run_id")
    started = corpus.get("started_at") or next(
        (r.get("started_at") for r in runs if r["run_id"] == run_id), None)
    return {
        "run_id": run_id,
        "started_at": started,
        "corpus": corpus.get("corpus"),
        "characters": list(corpus.get("characters") or []),
        "n_sentences": len(corpus.get("sentences") or []),
        "n_capture_takes": len(corpus.get("takes") or []),
        # The qa stage's published files beside index.html (it ran first).
        "data_files": [n for n in ("flags.json", "summary.json", "stats.sqlite")
                       if (output_dir / "qa" / n).is_file()],
    }


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Read the stats items, the qa findings and the database; write the site to ``site/``."""
    params: DashboardParams = ctx.params
    corpus = ctx.corpus or {}
    if not corpus.get("output_dir"):
        raise InputError("ctx.corpus", "no output_dir")
    output_dir = Path(corpus["output_dir"])
    qa_dir = Path(ctx.inputs["qa"])
    try:
        flags = load_json(qa_dir / "flags.json")
        summary = load_json(qa_dir / "summary.json")
    except (OSError, ValueError) as exc:
        raise InputError(qa_dir, f"cannot read the qa stage's flags/summary: {exc}") from exc
    takes = sorted((_summary(Path(p)) for p in sorted(ctx.inputs.get("stats") or [])),
                   key=lambda t: (t.character, t.sentence))
    runs, history = _history(Path(summary.get("database") or output_dir / params.db_path), params.trend_runs)
    # The take pages published by the take_page items, which ran first.
    waiting = _waiting(ctx.inputs.get("align") or [])
    takes_dir = output_dir / "qa" / "takes"
    pages = {p.name for p in takes_dir.iterdir()} if takes_dir.is_dir() else set()
    # The placement sheets the rig items published (they ran before the statistics).
    sheets = {str(c) for c in corpus.get("characters") or []
              if (output_dir / placement_sheet_name(str(c))).is_file()}
    site = Path(ctx.out_dir) / "site"
    n_files = 0
    for rel, text in iter_site(takes, run=_run_info(corpus, flags, runs, output_dir),
                               findings=flags.get("findings") or [], checks=flags.get("checks") or [],
                               runs=runs, history=history, pages=pages, waiting=waiting, sheets=sheets):
        path = site / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        # ctx.out_dir is the item's temporary folder, renamed whole: plain writes suffice.
        path.write_text(text, encoding="utf-8")
        n_files += 1
    (site / "assets").mkdir(parents=True, exist_ok=True)
    for asset in sorted(ASSETS_DIR.iterdir()):
        if asset.is_file() and asset.suffix in (".css", ".js"):
            shutil.copyfile(asset, site / "assets" / asset.name)
    return {"files": n_files, "n_takes": len(takes), "n_runs": len(runs),
            "n_take_pages": sum(take_page_name(t.character, t.sentence) in pages for t in takes),
            "n_findings": len(flags.get("findings") or []), "n_waiting": len(waiting)}
