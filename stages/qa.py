"""QA stage: the findings of a run from every take's statistics, and the statistics database.

Inputs: every ``stats`` item (:class:`~pipeline.artifacts.TakeStats`). The checks are
:mod:`pipeline.qa.checks`; the rows they judge and the documents written are
:mod:`pipeline.qa.report`. Outputs: ``flags.json`` and ``summary.json`` in ``ctx.out_dir``.

The database (``<output_dir>/qa/stats.sqlite``, see :mod:`pipeline.formats.statsdb`) is the one
output that is not an artifact: the engine publishes artifacts by write-then-rename, but the
database is append-only across runs, so this stage writes it in place, in one transaction per run.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import asdict
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pipeline.artifacts import TakeStats
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError
from pipeline.formats import statsdb
from pipeline.formats.artifacts import save_json
from pipeline.qa import CheckContext, QaParams, flags_document, run_checks, summary_document, take_row
from pipeline.version import code_version

__all__ = ["Params", "QaParams", "run_item"]

Params = QaParams


def _rows(folders: list[Any]) -> list[dict[str, Any]]:
    """The database row of every stats item, by (sentence, character)."""
    rows = []
    for folder in sorted(Path(p) for p in folders):
        row = take_row(TakeStats.load(folder))
        if not row["sentence"] or not row["character"]:
            raise InputError(folder / TakeStats.FILE, "no sentence or character")
        rows.append(row)
    return sorted(rows, key=lambda r: (r["sentence"], r["character"]))


def _previous_rows(db_path: Path, rows: list[dict[str, Any]], run_id: str) -> dict[tuple[str, str], dict[str, Any]]:
    """For each row, the latest earlier run's row of the same take with the same input digest."""
    previous = {}
    conn = statsdb.connect(db_path)
    try:
        for r in rows:
            if r["input_digest"]:
                prev = statsdb.previous_row(conn, sentence=r["sentence"], character=r["character"],
                                            input_digest=r["input_digest"], exclude_run=run_id)
                if prev is not None:
                    previous[(r["sentence"], r["character"])] = prev
    finally:
        conn.close()
    return previous


def _db_path(params: QaParams, corpus: Mapping[str, Any]) -> Path:
    rel = Path(params.db_path)
    if rel.is_absolute():
        return rel
    if not corpus.get("output_dir"):
        raise InputError("ctx.corpus", "no output_dir for the statistics database")
    return Path(corpus["output_dir"]) / rel


def _run_record(corpus: Mapping[str, Any], run_id: str) -> dict[str, Any]:
    return {
        "run_id": run_id,
        "started_at": corpus.get("started_at") or datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": corpus.get("command"),
        "manifest_digest": corpus.get("manifest_digest") or _file_sha256(corpus.get("manifest")),
        "code_version": corpus.get("code_version") or code_version(),
    }


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Read every stats item, check, append this run to the database, write flags and summary."""
    params: QaParams = ctx.params
    corpus = ctx.corpus or {}
    run_id = corpus.get("run_id")
    if not run_id:
        raise InputError("ctx.corpus", "no run_id")
    rows = _rows(ctx.inputs.get("stats") or [])
    db_path = _db_path(params, corpus)
    previous = _previous_rows(db_path, rows, run_id)
    findings = run_checks(rows, CheckContext(params=params, previous=previous))
    statsdb.append_run(db_path, _run_record(corpus, run_id), rows, [asdict(f) for f in findings])
    save_json(Path(ctx.out_dir) / "flags.json", flags_document(findings, run_id=run_id))
    save_json(Path(ctx.out_dir) / "summary.json", summary_document(
        rows, findings, run_id=run_id, database=str(db_path), n_previous_compared=len(previous)))
    return {"n_takes": len(rows), "n_findings": len(findings), "database": str(db_path)}


def _file_sha256(path: Any) -> str | None:
    if not path or not Path(path).is_file():
        return None
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
