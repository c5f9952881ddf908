"""The QA dashboard's index page and per-character data files, pure HTML and JSON.

The index (``qa/index.html``) shows the run's summary, the checks and their findings, and per
character the distribution of the takes' standard deviations, their trend across runs and a
sortable table of the takes; ``qa/data/<character>.js`` holds this run's findings and each take's
standard deviation across runs, which ``assets/dashboard.js`` draws on the take pages
(:mod:`pipeline.dashboard.take_page`). File names are :mod:`pipeline.dashboard.layout`'s.

The index reads one :class:`TakeSummary` per take (a few figures of its
:class:`~pipeline.artifacts.TakeStats`, so 9174 takes stay small in memory), the qa stage's
findings and checks, the statistics database's runs and ``std`` column (the paper's, over the
mouth feature points; ``std_all_points``, over every feature point, is shown beside it), and one
:class:`WaitingTake` per capture take the align stage holds for a manual audio offset
(``on_uncertain_sync: manual``), listed with its estimate and candidate offsets. A take whose
offset is uncertain shows it in its row (the sync confidence marked, the ``sync_uncertain``
finding). A motion-only take (the align stage's ``motion_only`` flag: no usable audio) has a
"motion only" badge in place of its sync confidence and no offset. Output is deterministic apart
from the run id and time.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.artifacts import TakeStats
from pipeline.dashboard.html import (
    BLEND_LABEL,
    BLEND_TITLE,
    MISSING,
    STD_ALL_LABEL,
    STD_ALL_TITLE,
    STD_LABEL,
    STD_TITLE,
    attr,
    box_strip_plot,
    finite_or_none,
    fmt,
    line_plot,
    page,
    sparkline,
    table,
)
from pipeline.dashboard.layout import DATA_PREFIX, data_file_name, placement_sheet_name, take_page_name
from pipeline.params import StageParams, param

__all__ = [
    "DashboardParams",
    "TakeSummary",
    "WaitingTake",
    "build_site",
    "character_data",
    "iter_site",
    "take_history",
]

_SEVERITY_ORDER = {"error": 0, "warning": 1, "info": 2}
SYNC_UNCERTAIN = "sync_uncertain"   # pipeline.mocap.alignment.SYNC_UNCERTAIN, the align stage's flag
MOTION_ONLY = "motion_only"         # pipeline.mocap.alignment.MOTION_ONLY, the align stage's flag
MOTION_ONLY_BADGE = ('<span class="badge motion-only" title="no usable audio: segmented by its ranges or '
                     'mouth motion, no audio published">motion only</span>')
_MAX_TREND_LABELS = 8
_SPARKLINE_RUNS = 20        # the index table's sparkline: this many latest runs
_MAX_TREND_TAKES = 40       # more takes than this: the index trend draws quartiles, not every take
_MAX_TREND_MARKERS = 2000   # a marker per point up to this many points


@dataclass(frozen=True)
class DashboardParams(StageParams):
    """The dashboard stage's parameters."""

    trend_runs: int = param(60, min=1, help="trends show this many latest runs")
    db_path: str = param("qa/stats.sqlite", help="the statistics database, relative to the output dir; "
                                                 "used only if the qa stage's summary.json names none")


@dataclass(frozen=True)
class TakeSummary:
    """One sentence on one character as the index shows it: a few figures of its statistics.

    ``std`` is the paper's (over the ``n_mouth_points`` mouth feature points; None with
    ``mouth_reason``), ``std_all_points`` over every feature point."""

    sentence: str
    character: str
    take: str | None = None
    units: str | None = None
    n_frames: int | None = None
    std: float | None = None
    std_all_points: float | None = None
    n_mouth_points: int | None = None
    mouth_reason: str | None = None
    mean: float | None = None
    max: float | None = None
    ratio_std: float | None = None
    sync_confidence: float | None = None
    offset_ms: float | None = None
    filled_share: float | None = None       # the sentence's share of filled marker samples
    sync_uncertain: bool = False            # the align stage's sync_uncertain flag
    sync_threshold: float | None = None
    motion_only: bool = False               # the align stage's motion_only flag: no audio
    # the blend weights' reconstruction error (mm); blendshapes False: the corpus has none
    blendshapes: bool = False
    blendshape_error_mm: float | None = None
    blendshape_error_p95_mm: float | None = None
    blendshape_vertex_error_mm: float | None = None
    blendshape_reason: str | None = None    # why the error is None (the weights item failed)

    @classmethod
    def from_stats(cls, s: TakeStats) -> TakeSummary:
        """The summary of a take's statistics."""
        al, mouth, blend = s.alignment or {}, s.mouth or {}, s.blendshapes or {}
        return cls(sentence=s.sentence, character=s.character, take=s.take, units=s.units,
                   n_frames=s.n_frames, std=s.std, std_all_points=s.std_all_points,
                   n_mouth_points=mouth.get("n_feature_points"), mouth_reason=mouth.get("reason"),
                   mean=s.mean, max=s.max,
                   ratio_std=(s.ratio or {}).get("std"),
                   sync_confidence=al.get("confidence"), offset_ms=al.get("offset_ms"),
                   filled_share=(s.cleaning or {}).get("filled_share"),
                   sync_uncertain=SYNC_UNCERTAIN in (al.get("flags") or ()),
                   sync_threshold=al.get("threshold"), motion_only=MOTION_ONLY in (al.get("flags") or ()),
                   blendshapes=s.blendshapes is not None, blendshape_error_mm=blend.get("marker_error_mm"),
                   blendshape_error_p95_mm=blend.get("marker_error_p95_mm"),
                   blendshape_vertex_error_mm=blend.get("vertex_error_mm"), blendshape_reason=blend.get("reason"))


@dataclass(frozen=True)
class WaitingTake:
    """A capture take held for a person: its audio offset is uncertain and the corpus asked for a
    manual one (``on_uncertain_sync: manual``). ``candidates`` are ``(offset_ms, score or None)``,
    best first; ``offset_ms`` is the estimate (positive: the audio starts later than the motion)."""

    take: str
    wav: str | None = None
    sentences: tuple[str, ...] = ()
    offset_ms: float | None = None
    confidence: float | None = None
    threshold: float | None = None
    candidates: tuple[tuple[float, float | None], ...] = ()

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> WaitingTake:
        """From a held take's ``alignment.json`` (its ``take`` and ``waiting`` entries)."""
        w = record.get("waiting") or {}
        cands = []
        for c in w.get("candidates") or ():
            off = finite_or_none(c.get("offset_ms")) if isinstance(c, Mapping) else None
            if off is not None:
                cands.append((off, finite_or_none(c.get("score"))))
        return cls(take=str(record.get("take") or w.get("take") or MISSING), wav=w.get("wav"),
                   sentences=tuple(str(x) for x in w.get("sentences") or ()),
                   offset_ms=finite_or_none(w.get("offset_ms", record.get("offset_ms"))),
                   confidence=finite_or_none(w.get("confidence", record.get("confidence"))),
                   threshold=finite_or_none(w.get("threshold", record.get("sync_threshold"))),
                   candidates=tuple(cands))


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


def _summary_section(run: Mapping[str, Any], takes: Sequence[TakeSummary],
                     findings: Sequence[Mapping[str, Any]], n_runs: int,
                     waiting: Sequence[WaitingTake] = ()) -> str:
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
        ("Capture takes waiting for a manual offset",
         f'<span id="n-waiting">{len(waiting)}</span>'
         + (' (<a href="#waiting">listed below</a>)' if waiting else "")),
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


def _waiting_section(waiting: Sequence[WaitingTake]) -> str:
    """The capture takes held for a manual audio offset, with the estimate and the candidates."""
    if not waiting:
        return ""
    rows, values = [], []
    for w in sorted(waiting, key=lambda w: w.take):
        cands = "<br/>".join(
            f'<span class="candidate">{attr(f"{off:+.1f}")}</span>'
            + (f' <span class="muted">(score {attr(fmt(score, digits=2))})</span>' if score is not None else "")
            for off, score in w.candidates) or MISSING
        rows.append([f"<b>{attr(w.take)}</b>", f"<code>{attr(w.wav or MISSING)}</code>",
                     attr(", ".join(w.sentences) or MISSING),
                     attr(MISSING if w.offset_ms is None else f"{w.offset_ms:+.1f}"),
                     attr(fmt(w.confidence)), attr(fmt(w.threshold)), cands])
        values.append([w.take, w.wav or "", ", ".join(w.sentences), w.offset_ms, w.confidence,
                       w.threshold, None])
    return ('<section id="waiting"><h2>Takes waiting for a manual audio offset</h2>\n'
            f'<p class="waiting-note">{len(waiting)} capture take(s) have an audio offset the align stage '
            "does not trust, and the corpus holds them for a person (<code>on_uncertain_sync: "
            "manual</code>): they have no clips and no statistics until their entry in the corpus "
            "manifest gives <code>offset_ms</code> (ms, positive when the audio starts later than "
            "the motion: a WAV that started 100 ms after the capture is <code>offset_ms: 100</code>); "
            "the next run then proceeds with it.</p>\n"
            + table(["Take", "WAV", "Sentences", "Estimate (ms)", "Confidence", "Threshold",
                     "Candidate offsets (ms)"], rows, css_class="waiting",
                    sort_keys=["text", "text", "text", "number", "number", "number", None],
                    sort_values=values, align=["left", "left", "left", "right", "right", "right", "left"])
            + "</section>")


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


def _trend_plot(character: str, takes: Sequence[TakeSummary], flagged_idx: Sequence[int],
                history: Mapping[tuple[str, str], Sequence[float | None]],
                runs: Sequence[Mapping[str, Any]], unit_text: str) -> list[str]:
    """The character's median std per run, and each take's line (or quartiles past 40 takes)."""
    run_ids = [r["run_id"] for r in runs]
    if not run_ids:
        return []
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
        shown = list(flagged_idx[:_MAX_TREND_TAKES])
        extra = [("upper quartile of the takes", xs, quantile(0.75)),
                 ("lower quartile of the takes", xs, quantile(0.25))]
        note = "bold: median of the takes; thin dark: quartiles; grey: the takes with findings"
    series = [(takes[i].sentence, xs, values[i]) for i in shown]
    all_series = [("median of the takes", xs, quantile(0.5)), *extra, *series]
    return ["<h3>Trend across runs</h3>", line_plot(
        all_series,
        title=f"{character}: {STD_LABEL} (the paper's) per run ({note})",
        x_label="run", y_label=f"{STD_LABEL} of |d|{unit_text}",
        markers=len(all_series) * len(run_ids) <= _MAX_TREND_MARKERS, height=240,
        series_classes=["median", *(["quartile"] * len(extra)), *(["take"] * len(series))],
        xtick_labels=_trend_labels(runs),
        css_class="line-plot trend",
    )]


# The figure columns of the takes table (after Sentence and Take): header, tooltip. The blendshape
# column stands beside the two stds, and only in a corpus that chooses the blendshapes deformer.
_FIGURE_COLUMNS = (
    ("Frames", None),
    (STD_LABEL, STD_TITLE),
    (STD_ALL_LABEL, STD_ALL_TITLE),
    (BLEND_LABEL, BLEND_TITLE),
    ("mean", "mean |d| over every feature point"),
    ("max", "max |d| over every feature point"),
    ("ratio std", f"the character's {STD_LABEL} over the actor's, each in units of its rest size"),
    ("sync conf.", None),
    ("offset ms", None),
    ("filled", None),
)


def _figure_columns(blendshapes: bool) -> list[tuple[str, str | None]]:
    return [c for c in _FIGURE_COLUMNS if blendshapes or c[0] != BLEND_LABEL]


def _takes_table(takes: Sequence[TakeSummary],
                 by_take: Mapping[tuple[str, str], Sequence[Mapping[str, Any]]],
                 history: Mapping[tuple[str, str], Sequence[float | None]],
                 runs: Sequence[Mapping[str, Any]], pages: set[str]) -> list[str]:
    """The sortable table of the character's takes, with findings and a sparkline of std (and
    the blendshape reconstruction error when the takes have one)."""
    columns = _figure_columns(any(t.blendshapes for t in takes))
    names = [c[0] for c in columns]
    headers = ["Sentence", "Take", *names, "findings", f"{STD_LABEL} per run"]
    n = len(columns)
    rows, values, classes = [], [], []
    for t in takes:
        found = by_take.get((t.sentence, t.character), [])
        past = [(r["run_id"], v) for r, v in zip(
            runs, history.get((t.sentence, t.character)) or [], strict=False)
            if v is not None][-_SPARKLINE_RUNS:]
        spark = sparkline([v for _, v in past], titles=[f"{rid}: {fmt(v)}" for rid, v in past]) \
            if past else ""
        sync = (None, None) if t.motion_only else (t.sync_confidence, t.offset_ms)
        by_name = dict(zip((c[0] for c in _FIGURE_COLUMNS), (
            t.n_frames, t.std, t.std_all_points, t.blendshape_error_mm, t.mean, t.max, t.ratio_std, *sync,
            t.filled_share), strict=True))
        figures = [by_name[c] for c in names]
        name = take_page_name(t.character, t.sentence)
        link = f'<a href="takes/{attr(name)}">{attr(t.sentence)}</a>' if name in pages \
            else attr(t.sentence)
        cells = [attr(fmt(v, percent=(c == "filled"))) for c, v in zip(names, figures, strict=True)]
        cells[names.index(STD_LABEL)] = _mouth_std_cell(t)
        if BLEND_LABEL in names:
            cells[names.index(BLEND_LABEL)] = _blendshape_cell(t)
        sync_col = names.index("sync conf.")
        if t.sync_uncertain:
            cells[sync_col] = _uncertain_cell(t)
        if t.motion_only:
            cells[sync_col] = MOTION_ONLY_BADGE
        rows.append([
            link, attr(t.take or MISSING), *cells,
            _badges(found) or f'<span class="muted">{MISSING}</span>', spark,
        ])
        values.append([t.sentence, t.take or "", *(finite_or_none(v) for v in figures), len(found), None])
        sev = {x.get("severity") for x in found}
        classes.append("error" if "error" in sev else "flagged" if found else "")
    return ["<h3>Takes</h3>", '<div class="scroll">' + table(
        headers, rows, css_class="takes", sort_keys=["text", "text", *["number"] * n, "number", None],
        sort_values=values, align=["left", "left", *["right"] * n, "left", "left"], row_classes=classes,
        titles=[None, None, *(c[1] for c in columns), None, f"{STD_LABEL} in the database's latest runs"],
    ) + "</div>"]


def _blendshape_cell(t: TakeSummary) -> str:
    """A take's blendshape reconstruction error, its p95 and vertex error in the title; the
    reason when it has none (its weights item failed)."""
    if t.blendshape_error_mm is None:
        reason = t.blendshape_reason or "no blendshape reconstruction error"
        return f'<span class="no-blendshape-error" title="{attr(reason)}">{MISSING} no weights</span>'
    title = (f"marker error mean {fmt(t.blendshape_error_mm)} mm, p95 {fmt(t.blendshape_error_p95_mm)} mm; "
             f"vertex distance to the skinning result, mean {fmt(t.blendshape_vertex_error_mm)} mm")
    return f'<span class="blendshape-error" title="{attr(title)}">{attr(fmt(t.blendshape_error_mm))}</span>'


def _mouth_std_cell(t: TakeSummary) -> str:
    """The paper's std of a take, its mouth feature points in the title; the reason when absent."""
    if t.std is None:
        reason = t.mouth_reason or "no mouth std"
        return f'<span class="no-mouth-std" title="{attr(reason)}">{MISSING} no mouth</span>'
    n = f" over {t.n_mouth_points} mouth feature points" if t.n_mouth_points else ""
    return f'<span title="{attr(STD_LABEL + n)}">{attr(fmt(t.std))}</span>'


def _uncertain_cell(t: TakeSummary) -> str:
    """The sync confidence of a take whose offset is not trusted: marked, the threshold in its title."""
    limit = f" < threshold {fmt(t.sync_threshold)}" if t.sync_threshold is not None else ""
    return (f'<span class="sync-uncertain" title="sync uncertain: confidence {attr(fmt(t.sync_confidence))}'
            f'{attr(limit)}">{attr(fmt(t.sync_confidence))} \u26a0 uncertain</span>')


def _character_section(character: str, takes: Sequence[TakeSummary],
                       by_take: Mapping[tuple[str, str], Sequence[Mapping[str, Any]]],
                       history: Mapping[tuple[str, str], Sequence[float | None]],
                       runs: Sequence[Mapping[str, Any]], pages: set[str], *, sheet: bool = False) -> str:
    cid = f"char-{character}"
    head = f'<section class="character" id="{attr(cid)}" data-character="{attr(character)}">' \
           f"<h2>{attr(character)}</h2>"
    if sheet:
        head += _sheet_figure(character)
    if not takes:
        return head + '<p class="muted">No statistics for this character in this run.</p>' \
                      "</section>"
    units = next((t.units for t in takes if t.units), None)
    unit_text = f" ({units})" if units else ""
    stds = [finite_or_none(t.std) for t in takes]
    finite = [s for s in stds if s is not None]
    median = float(np.median(finite)) if finite else None
    flagged_idx = [i for i, t in enumerate(takes) if by_take.get((t.sentence, t.character))]
    all_points = [v for v in (finite_or_none(t.std_all_points) for t in takes) if v is not None]
    median_all = float(np.median(all_points)) if all_points else None
    n_mouth = sorted({t.n_mouth_points for t in takes if t.n_mouth_points})
    over = f" over {'/'.join(str(n) for n in n_mouth)} mouth feature points" if n_mouth else ""
    without = len(takes) - len(finite)
    parts = [head, f'<p>{len(takes)} takes; median {attr(STD_LABEL)} (the paper\'s{attr(over)}) '
                   f'<span class="median-std">{attr(fmt(median))}</span>{attr(unit_text)}; median '
                   f"{attr(STD_ALL_LABEL)} {attr(fmt(median_all))}{attr(unit_text)}; "
                   + _median_blendshape_error(takes) + f"{len(flagged_idx)} with findings"
                   + (f"; {without} without a {attr(STD_LABEL)}" if without else "") + ".</p>"]
    parts.append(f"<h3>Distribution of the {attr(STD_LABEL)}</h3>")
    parts.append(box_strip_plot(
        [s if s is not None else math.nan for s in stds],
        title=f"{character}: {STD_LABEL} (the paper's) of |d| per take",
        x_label=f"{STD_LABEL} of |d|{unit_text}",
        labels=[t.sentence for t in takes], flagged=flagged_idx,
    ))
    parts.extend(_trend_plot(character, takes, flagged_idx, history, runs, unit_text))
    parts.extend(_takes_table(takes, by_take, history, runs, pages))
    parts.append("</section>")
    return "\n".join(parts)


def _median_blendshape_error(takes: Sequence[TakeSummary]) -> str:
    """``median blendshape error (mm) x; `` of the takes (nothing without the blendshapes deformer)."""
    if not any(t.blendshapes for t in takes):
        return ""
    errors = [e for e in (finite_or_none(t.blendshape_error_mm) for t in takes) if e is not None]
    median = float(np.median(errors)) if errors else None
    return f'median {attr(BLEND_LABEL)} <span class="median-blendshape-error">{attr(fmt(median))}</span>; '


def _sheet_figure(character: str) -> str:
    """The character's placement sheet (published by the rig stage), linked full size."""
    href = attr("../" + placement_sheet_name(character))
    return (f'<figure class="placement-sheet"><a href="{href}"><img src="{href}" loading="lazy" '
            f'style="max-width:100%" alt="placement sheet of {attr(character)}"></a>'
            f"<figcaption>Placement sheet: front, three-quarter and side; regions coloured, lip seam in cyan, "
            f"feature points labelled with their markers (rings: hidden in that view).</figcaption></figure>")


def _index_page(takes: Sequence[TakeSummary], run: Mapping[str, Any],
                findings: Sequence[Mapping[str, Any]], checks: Sequence[Mapping[str, Any]],
                history: Mapping[tuple[str, str], Sequence[float | None]],
                runs: Sequence[Mapping[str, Any]], pages: set[str],
                waiting: Sequence[WaitingTake] = (), sheets: frozenset[str] = frozenset()) -> str:
    by_take = _findings_by_take(findings)
    characters = list(run.get("characters") or [])
    for t in takes:
        if t.character not in characters:
            characters.append(t.character)
    body = [_summary_section(run, takes, findings, len(runs), waiting)]
    if waiting:
        body.append(_waiting_section(waiting))
    body.append(_checks_section(checks, findings))
    body.append('<nav class="characters"><h2>Characters</h2><ul>' + "".join(
        f'<li><a href="#char-{attr(c)}">{attr(c)}</a></li>' for c in characters) + "</ul></nav>")
    for c in characters:
        mine = sorted((t for t in takes if t.character == c), key=lambda t: t.sentence)
        body.append(_character_section(c, mine, by_take, history, runs, pages, sheet=c in sheets))
    body.append(_findings_section(findings, pages))
    return page("QA dashboard", "\n".join(body), assets="assets/")


def character_data(
    character: str,
    takes: Sequence[TakeSummary],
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
    units = next((t.units for t in mine if t.units), None)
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


def build_site(takes: Sequence[TakeSummary], **options: Any) -> dict[str, str]:
    """Every file :func:`iter_site` makes: relative path -> text."""
    return dict(iter_site(takes, **options))


def iter_site(
    takes: Sequence[TakeSummary],
    *,
    run: Mapping[str, Any],
    findings: Sequence[Mapping[str, Any]] = (),
    checks: Sequence[Mapping[str, Any]] = (),
    runs: Sequence[Mapping[str, Any]] = (),
    history: Mapping[tuple[str, str], Sequence[float | None]] | None = None,
    pages: set[str] | None = None,
    waiting: Sequence[WaitingTake] = (),
    sheets: Iterable[str] = (),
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
    pages : names of the take pages that exist (:func:`~pipeline.dashboard.layout.take_page_name`);
        the index links only those. Default: every take's.
    waiting : the capture takes held for a manual audio offset (listed after the summary)
    sheets : the characters whose placement sheet is published
        (:func:`~pipeline.dashboard.layout.placement_sheet_name`); their sections show it

    Yields ``(relative path, text)``: ``index.html``, ``data/<character>.js``. The assets
    (``assets/dashboard.css``, ``assets/dashboard.js``) are the files of
    :data:`pipeline.dashboard.layout.ASSETS_DIR`.
    """
    keys = [(t.character, t.sentence) for t in takes]
    if len(set(keys)) != len(keys):
        raise ValueError("Expected each (character, sentence) once in `takes`")
    history = history or {}
    if pages is None:
        pages = {take_page_name(t.character, t.sentence) for t in takes}
    yield "index.html", _index_page(takes, run, findings, checks, history, runs, pages, waiting, frozenset(sheets))
    characters = list(dict.fromkeys([*(run.get("characters") or []), *(t.character for t in takes)]))
    for c in characters:
        data = character_data(c, takes, run=run, findings=findings, runs=runs, history=history)
        # </ never appears in the JSON text unescaped, so it cannot close a script element.
        text = json.dumps(data, sort_keys=True, separators=(",", ":")).replace("</", "<\\/")
        yield f"data/{data_file_name(c)}", f"{DATA_PREFIX}{text};\n"
