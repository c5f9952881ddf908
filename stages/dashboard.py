"""The QA dashboard: a static site over the corpus's statistics, findings and renders.

Corpus partition, run every run after the qa stage (so the statistics database already holds this
run) and after the take pages (:mod:`stages.take_page`, one cached item per take). The site is
plain files that work from ``file://`` and from ``python -m http.server`` on the output folder;
nothing is fetched from the network (inline SVG plots, one shipped stylesheet and one small script
from ``pipeline/dashboard/assets/``). Layout, published under ``out/qa/``::

    index.html                         summary, findings, per character: distribution, trend, table
    takes/<character>_<sentence>.html  one take (the take_page stage)
    data/<character>.js                this run's findings and each take's standard deviation
                                       across runs, which dashboard.js draws on the take pages
    assets/dashboard.css, dashboard.js

This stage reads each take's ``stats.json`` only (not its displacement table) and writes the index
page and one data file per character, so a nightly run with nothing changed costs a fraction of a
second per thousand takes here. Output is deterministic apart from the run id and time.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.dashboard.html import (
    MISSING,
    attr,
    box_strip_plot,
    finite_or_none,
    fmt,
    line_plot,
    page,
    sparkline,
    table,
)
from pipeline.errors import InputError
from pipeline.formats import statsdb
from pipeline.formats.artifacts import load_json
from stages.take_page import data_file_name, take_page_name

__all__ = [
    "ASSETS_DIR",
    "DATA_PREFIX",
    "TakeStats",
    "build_site",
    "character_data",
    "iter_site",
    "run_item",
    "take_history",
]

ASSETS_DIR = Path(__file__).resolve().parents[1] / "pipeline" / "dashboard" / "assets"
DATA_PREFIX = "window.QA_DATA = "   # data/<character>.js is this, one JSON object, then ";"
_SEVERITY_ORDER = {"error": 0, "warning": 1, "info": 2}
_MAX_TREND_LABELS = 8
_INDEX_FIGURES = ("sentence", "character", "take", "units", "n_frames", "std", "mean", "max")
_INDEX_GROUPS = {"alignment": ("confidence", "offset_ms"), "cleaning": ("filled_share",),
                 "ratio": ("std",)}
_SPARKLINE_RUNS = 20        # the index table's sparkline: this many latest runs
_MAX_TREND_TAKES = 40       # more takes than this: the index trend draws quartiles, not every take
_MAX_TREND_MARKERS = 2000   # a marker per point up to this many points


@dataclass(frozen=True)
class TakeStats:
    """One sentence on one character as the index shows it: the stats stage's ``stats.json``."""

    sentence: str
    character: str
    stats: Mapping[str, Any]


def take_history(
    runs: Sequence[Mapping[str, Any]], rows: Sequence[Mapping[str, Any]], *, key: str = "std"
) -> dict[tuple[str, str], list[float | None]]:
    """Each take's figure across ``runs``, aligned with them (None where the run lacks the take).

    Parameters
    ----------
    runs : :func:`pipeline.formats.statsdb.read_runs` rows (oldest first)
    rows : :func:`pipeline.formats.statsdb.read_take_stats` (or ``read_figure``) rows of those runs

    Returns
    -------
    dict (sentence, character) -> list of len(runs) floats or None. Rows of other runs are
    ignored.
    """
    order = {r["run_id"]: i for i, r in enumerate(runs)}
    out: dict[tuple[str, str], list[float | None]] = {}
    for row in rows:
        i = order.get(row["run_id"])
        if i is None:
            continue
        values = out.setdefault((row["sentence"], row["character"]), [None] * len(runs))
        values[i] = finite_or_none(row.get(key))
    return out


# ---------------------------------------------------------------- page building (pure)

def _findings_by_take(
    findings: Sequence[Mapping[str, Any]],
) -> dict[tuple[str, str], list[Mapping[str, Any]]]:
    out: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for f in findings:
        out.setdefault((str(f.get("sentence")), str(f.get("character"))), []).append(f)
    return out


def _badges(findings: Sequence[Mapping[str, Any]]) -> str:
    return " ".join(
        f'<span class="badge {attr(f.get("severity", ""))}" title="{attr(f.get("message", ""))}">'
        f'{attr(f.get("check", ""))}</span>' for f in findings
    )


def _trend_labels(runs: Sequence[Mapping[str, Any]]) -> list[str]:
    every = max(1, math.ceil(len(runs) / _MAX_TREND_LABELS))
    labels = []
    for i, h in enumerate(runs):
        text = str(h.get("started_at") or h["run_id"])[:16].replace("T", " ")
        labels.append(text if i % every == 0 or i == len(runs) - 1 else "")
    return labels


def _summary_section(run: Mapping[str, Any], takes: Sequence[TakeStats],
                     findings: Sequence[Mapping[str, Any]], n_runs: int) -> str:
    severities: dict[str, int] = {}
    for f in findings:
        sev = str(f.get("severity"))
        severities[sev] = severities.get(sev, 0) + 1
    sev_text = ", ".join(f"{severities[s]} {s}" for s in sorted(severities, key=lambda s:
                         (_SEVERITY_ORDER.get(s, 9), str(s)))) or "none"
    characters = list(run.get("characters") or sorted({t.character for t in takes}))
    rows = [
        ("Run", f'<code id="run-id">{attr(run.get("run_id"))}</code>'),
        ("Started", attr(run.get("started_at") or MISSING)),
        ("Corpus", attr(run.get("corpus") or MISSING)),
        ("Characters", f'<span id="n-characters">{len(characters)}</span> '
                       f'({attr(", ".join(characters))})'),
        ("Sentences", f'<span id="n-sentences">{fmt(run.get("n_sentences"))}</span>'),
        ("Capture takes",
         f'<span id="n-capture-takes">{fmt(run.get("n_capture_takes"))}</span>'),
        ("Sentence \u00d7 character takes with statistics",
         f'<span id="n-takes">{len(takes)}</span>'),
        ("Findings", f'<span id="n-findings">{len(findings)}</span> ({attr(sev_text)})'),
        ("Runs in the database", f'<span id="n-runs">{n_runs}</span>'),
    ]
    files = [f for f in run.get("data_files") or []]
    if files:
        rows.append(("Data", " ".join(f'<a href="{attr(f)}">{attr(f)}</a>' for f in files)))
    body = "\n".join(f"<tr><td>{attr(k)}</td><td>{v}</td></tr>" for k, v in rows)
    return f'<section id="summary"><h2>Summary</h2>\n<table class="summary">\n{body}\n</table>' \
           f"</section>"


def _checks_section(checks: Sequence[Mapping[str, Any]],
                    findings: Sequence[Mapping[str, Any]]) -> str:
    counts: dict[str, int] = {}
    for f in findings:
        counts[str(f.get("check"))] = counts.get(str(f.get("check")), 0) + 1
    rows = [[attr(c.get("name")), attr(c.get("description", "")), str(counts.get(c["name"], 0))]
            for c in checks]
    return ('<section id="checks"><h2>Checks</h2>\n'
            + table(["Check", "Description", "Findings"], rows, css_class="checks",
                    align=["left", "left", "right"]) + "</section>")


def _findings_section(findings: Sequence[Mapping[str, Any]], pages: set[str]) -> str:
    if not findings:
        return '<section id="findings"><h2>Findings</h2><p>No findings in this run.</p></section>'
    ordered = sorted(findings, key=lambda f: (
        _SEVERITY_ORDER.get(str(f.get("severity")), 9), str(f.get("character")),
        str(f.get("sentence")), str(f.get("check"))))
    rows = []
    for f in ordered:
        name = take_page_name(str(f.get("character")), str(f.get("sentence")))
        sentence = attr(f.get("sentence"))
        link = f'<a href="takes/{attr(name)}">{sentence}</a>' if name in pages else sentence
        rows.append([f'<span class="badge {attr(f.get("severity"))}">{attr(f.get("severity"))}'
                     "</span>", attr(f.get("character")), link, attr(f.get("check")),
                     attr(f.get("message"))])
    return ('<section id="findings"><h2>Findings</h2>\n'
            + table(["Severity", "Character", "Sentence", "Check", "Message"], rows,
                    css_class="findings", sort_keys=["text", "text", "text", "text", None])
            + "</section>")


def _character_section(character: str, takes: Sequence[TakeStats],
                       by_take: Mapping[tuple[str, str], Sequence[Mapping[str, Any]]],
                       history: Mapping[tuple[str, str], Sequence[float | None]],
                       runs: Sequence[Mapping[str, Any]], pages: set[str]) -> str:
    cid = f"char-{character}"
    head = f'<section class="character" id="{attr(cid)}" data-character="{attr(character)}">' \
           f"<h2>{attr(character)}</h2>"
    if not takes:
        return head + '<p class="muted">No statistics for this character in this run.</p>' \
                      "</section>"
    units = next((t.stats.get("units") for t in takes if t.stats.get("units")), None)
    unit_text = f" ({units})" if units else ""
    stds = [finite_or_none(t.stats.get("std")) for t in takes]
    finite = [s for s in stds if s is not None]
    median = float(np.median(finite)) if finite else None
    flagged_idx = [i for i, t in enumerate(takes) if by_take.get((t.sentence, t.character))]
    parts = [head, f'<p>{len(takes)} takes; median standard deviation {attr(fmt(median))}'
                   f"{attr(unit_text)}; {len(flagged_idx)} with findings.</p>"]

    parts.append("<h3>Distribution of the standard deviation</h3>")
    parts.append(box_strip_plot(
        [s if s is not None else math.nan for s in stds],
        title=f"{character}: standard deviation of |d| per take",
        x_label=f"standard deviation of |d|{unit_text}",
        labels=[t.sentence for t in takes], flagged=flagged_idx,
    ))

    # Trend: the character's median std per run, and each take's line.
    run_ids = [r["run_id"] for r in runs]
    if len(run_ids) >= 1:
        values = np.array([[math.nan if y is None else y
                            for y in history.get((t.sentence, t.character)) or [None] * len(runs)]
                           for t in takes], dtype=np.float64).reshape(len(takes), len(runs))
        xs = list(range(len(run_ids)))
        present = ~np.isnan(values)

        def quantile(q: float) -> list[float]:
            return [float(np.quantile(values[present[:, j], j], q)) if present[:, j].any()
                    else math.nan for j in range(len(run_ids))]

        # A line per take while they can be told apart; past that the quartiles of the takes and
        # the lines of the takes with findings (the page must stay small for 1529 takes x 60 runs).
        if len(takes) <= _MAX_TREND_TAKES:
            shown = list(range(len(takes)))
            extra: list[tuple[str, list[int], Any]] = []
            note = "bold: median of the takes"
        else:
            shown = flagged_idx[:_MAX_TREND_TAKES]
            extra = [("upper quartile of the takes", xs, quantile(0.75)),
                     ("lower quartile of the takes", xs, quantile(0.25))]
            note = "bold: median of the takes; thin dark: quartiles; grey: the takes with findings"
        series = [(takes[i].sentence, xs, values[i]) for i in shown]
        all_series = [("median of the takes", xs, quantile(0.5)), *extra, *series]
        parts.append("<h3>Trend across runs</h3>")
        parts.append(line_plot(
            all_series,
            title=f"{character}: standard deviation per run ({note})",
            x_label="run", y_label=f"std of |d|{unit_text}",
            markers=len(all_series) * len(run_ids) <= _MAX_TREND_MARKERS, height=240,
            series_classes=["median", *(["quartile"] * len(extra)), *(["take"] * len(series))],
            xtick_labels=_trend_labels(runs),
            css_class="line-plot trend",
        ))

    headers = ["Sentence", "Take", "Frames", "std", "mean", "max", "ratio std",
               "sync conf.", "offset ms", "filled", "findings", "std per run"]
    sort_keys = ["text", "text", "number", "number", "number", "number", "number", "number",
                 "number", "number", "number", None]
    align = ["left", "left", "right", "right", "right", "right", "right", "right", "right",
             "right", "left", "left"]
    rows, values, classes = [], [], []
    for t in takes:
        s = t.stats
        al, cl, ra = s.get("alignment") or {}, s.get("cleaning") or {}, s.get("ratio") or {}
        found = by_take.get((t.sentence, t.character), [])
        past = [(r["run_id"], v) for r, v in zip(
            runs, history.get((t.sentence, t.character)) or [], strict=False)
            if v is not None][-_SPARKLINE_RUNS:]
        spark = sparkline([v for _, v in past], titles=[f"{rid}: {fmt(v)}" for rid, v in past]) \
            if past else ""
        figures = [s.get("n_frames"), s.get("std"), s.get("mean"), s.get("max"), ra.get("std"),
                   al.get("confidence"), al.get("offset_ms"), cl.get("filled_share")]
        name = take_page_name(t.character, t.sentence)
        link = f'<a href="takes/{attr(name)}">{attr(t.sentence)}</a>' if name in pages \
            else attr(t.sentence)
        rows.append([
            link, attr(s.get("take") or MISSING),
            *(attr(fmt(v, percent=(i == 7))) for i, v in enumerate(figures)),
            _badges(found) or f'<span class="muted">{MISSING}</span>', spark,
        ])
        values.append([t.sentence, s.get("take") or "", *(finite_or_none(v) for v in figures), len(found),
                       None])
        sev = {x.get("severity") for x in found}
        classes.append("error" if "error" in sev else "flagged" if found else "")
    parts.append("<h3>Takes</h3>")
    parts.append('<div class="scroll">' + table(
        headers, rows, css_class="takes", sort_keys=sort_keys, sort_values=values, align=align,
        row_classes=classes) + "</div>")
    parts.append("</section>")
    return "\n".join(parts)


def _index_page(takes: Sequence[TakeStats], run: Mapping[str, Any],
                findings: Sequence[Mapping[str, Any]], checks: Sequence[Mapping[str, Any]],
                history: Mapping[tuple[str, str], Sequence[float | None]],
                runs: Sequence[Mapping[str, Any]], pages: set[str]) -> str:
    by_take = _findings_by_take(findings)
    characters = list(run.get("characters") or [])
    for t in takes:
        if t.character not in characters:
            characters.append(t.character)
    body = [_summary_section(run, takes, findings, len(runs)), _checks_section(checks, findings)]
    body.append('<nav class="characters"><h2>Characters</h2><ul>' + "".join(
        f'<li><a href="#char-{attr(c)}">{attr(c)}</a></li>' for c in characters) + "</ul></nav>")
    for c in characters:
        mine = sorted((t for t in takes if t.character == c), key=lambda t: t.sentence)
        body.append(_character_section(c, mine, by_take, history, runs, pages))
    body.append(_findings_section(findings, pages))
    return page("QA dashboard", "\n".join(body), assets="assets/")


def character_data(
    character: str,
    takes: Sequence[TakeStats],
    *,
    run: Mapping[str, Any],
    findings: Sequence[Mapping[str, Any]] = (),
    runs: Sequence[Mapping[str, Any]] = (),
    history: Mapping[tuple[str, str], Sequence[float | None]] | None = None,
) -> dict[str, Any]:
    """What the take pages of ``character`` draw from ``data/<character>.js``.

    ``{"character", "run_id", "units", "runs": [{"run_id", "started_at"}], "takes": {sentence:
    {"std": [one value or None per run], "findings": [{"severity", "check", "message"}]}}}``
    """
    history = history or {}
    by_take = _findings_by_take(findings)
    mine = sorted((t for t in takes if t.character == character), key=lambda t: t.sentence)
    units = next((t.stats.get("units") for t in mine if t.stats.get("units")), None)
    return {
        "character": character,
        "run_id": run.get("run_id"),
        "units": units,
        "runs": [{"run_id": r["run_id"], "started_at": r.get("started_at")} for r in runs],
        "takes": {t.sentence: {
            "std": list(history.get((t.sentence, character)) or [None] * len(runs)),
            "findings": [{k: f.get(k) for k in ("severity", "check", "message")}
                         for f in by_take.get((t.sentence, character), [])],
        } for t in mine},
    }


def build_site(takes: Sequence[TakeStats], **options: Any) -> dict[str, str]:
    """Every file :func:`iter_site` makes: relative path -> text."""
    return dict(iter_site(takes, **options))


def iter_site(
    takes: Sequence[TakeStats],
    *,
    run: Mapping[str, Any],
    findings: Sequence[Mapping[str, Any]] = (),
    checks: Sequence[Mapping[str, Any]] = (),
    runs: Sequence[Mapping[str, Any]] = (),
    history: Mapping[tuple[str, str], Sequence[float | None]] | None = None,
    pages: set[str] | None = None,
) -> Iterator[tuple[str, str]]:
    """The index page, then one data file per character, one at a time.

    Parameters
    ----------
    takes : the takes with statistics
    run : ``run_id``, ``started_at``, ``corpus``, ``characters`` (ordered), ``n_sentences``,
        ``n_capture_takes``, ``data_files`` (names beside ``index.html`` to link, optional)
    findings : the qa stage's findings (``flags.json`` ``findings``)
    checks : the qa stage's checks (name, description)
    runs : the database's runs, oldest first; history : :func:`take_history` of them
    pages : names of the take pages that exist (``<character>_<sentence>.html``); the index
        links only those. Default: every take's.

    Yields ``(relative path, text)``: ``index.html``, ``data/<character>.js``. The assets
    (``assets/dashboard.css``, ``assets/dashboard.js``) are files in :data:`ASSETS_DIR`.
    """
    keys = [(t.character, t.sentence) for t in takes]
    if len(set(keys)) != len(keys):
        raise ValueError("Expected each (character, sentence) once in `takes`")
    history = history or {}
    if pages is None:
        pages = {take_page_name(t.character, t.sentence) for t in takes}
    yield "index.html", _index_page(takes, run, findings, checks, history, runs, pages)
    characters = list(dict.fromkeys([*(run.get("characters") or []), *(t.character for t in takes)]))
    for c in characters:
        data = character_data(c, takes, run=run, findings=findings, runs=runs, history=history)
        # </ never appears in the JSON text unescaped, so it cannot close a script element.
        text = json.dumps(data, sort_keys=True, separators=(",", ":")).replace("</", "<\\/")
        yield f"data/{data_file_name(c)}", f"{DATA_PREFIX}{text};\n"


# ---------------------------------------------------------------- run_item and its I/O

def _load_stats(folder: Path) -> TakeStats:
    path = folder / "stats.json"
    try:
        stats = load_json(path)
    except (OSError, ValueError) as exc:
        raise InputError(path, f"cannot read stats: {exc}") from exc
    sentence, character = stats.get("sentence"), stats.get("character")
    if not sentence or not character:
        raise InputError(path, "no sentence or character")
    # Only what the index shows: the per-feature-point figures of 9174 takes would be most of
    # this item's memory.
    kept = {k: stats.get(k) for k in _INDEX_FIGURES}
    for group, names in _INDEX_GROUPS.items():
        kept[group] = {n: (stats.get(group) or {}).get(n) for n in names}
    return TakeStats(sentence=str(sentence), character=str(character), stats=kept)


def run_item(ctx: Any) -> dict:
    """Read the stats items, the qa findings and the database; write the site to ``site/``."""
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
    takes = [_load_stats(Path(p)) for p in sorted(ctx.inputs.get("stats") or [])]
    takes.sort(key=lambda t: (t.character, t.sentence))

    db = summary.get("database") or (output_dir / ctx.params.get("db_path", "qa/stats.sqlite"))
    db = Path(db)
    runs: list[dict[str, Any]] = []
    rows: list[dict[str, Any]] = []
    if db.is_file():  # statsdb.connect would create an empty file otherwise
        # Trends show the last runs only, and read one column: the database grows every night.
        runs = statsdb.read_runs(db)[-int(ctx.params.get("trend_runs", 60)):]
        rows = statsdb.read_figure(db, "std", run_ids=[r["run_id"] for r in runs])
    history = take_history(runs, rows)
    del rows
    run_id = corpus.get("run_id") or flags.get("run_id")
    started = corpus.get("started_at") or next(
        (r.get("started_at") for r in runs if r["run_id"] == run_id), None)
    sentences = corpus.get("sentences") or []
    run = {
        "run_id": run_id,
        "started_at": started,
        "corpus": corpus.get("corpus"),
        "characters": list(corpus.get("characters") or []),
        "n_sentences": len(sentences),
        "n_capture_takes": len(corpus.get("takes") or []),
        # The qa stage's published files beside index.html (it ran first).
        "data_files": [n for n in ("flags.json", "summary.json", "stats.sqlite")
                       if (output_dir / "qa" / n).is_file()],
    }
    # The take pages published by the take_page items, which ran first.
    takes_dir = output_dir / "qa" / "takes"
    pages = {p.name for p in takes_dir.iterdir()} if takes_dir.is_dir() else set()
    site = Path(ctx.out_dir) / "site"
    n_files = 0
    for rel, text in iter_site(takes, run=run, findings=flags.get("findings") or [],
                               checks=flags.get("checks") or [], runs=runs, history=history,
                               pages=pages):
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
            "n_findings": len(flags.get("findings") or [])}
