"""The QA dashboard: a static site over the corpus's statistics, findings and renders.

Corpus partition, run after the qa stage (so the statistics database already holds this run).
The site is plain files that work from ``file://`` and from ``python -m http.server`` on the
output folder; nothing is fetched from the network (inline SVG plots, one shipped stylesheet and
one small script from ``pipeline/dashboard_assets/``). Layout, published under ``out/qa/``::

    index.html                         summary, findings, per character: distribution, trend, table
    takes/<character>_<sentence>.html  one take: displacement-versus-frame plot (one line per
                                       feature point, the paper's Figure 13), the table, cleaning
                                       and sync figures, trend across runs, renders and audio
    assets/dashboard.css, dashboard.js

Links to renders and audio are relative paths into the output folder
(``../<character>/renders/<sentence>.contact.png`` from ``qa/``) and appear only where the file
exists when the site is built. Output is deterministic apart from the run id and time.

Shapes: ``table (K, F)`` float, the displacement magnitudes of one take as in ``displacement.csv``
(feature points in rows, frames in columns; see :mod:`stages.stats`).
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import statsdb
from pipeline.artifact_io import load_json
from pipeline.dashboard_html import (
    MISSING,
    PALETTE,
    attr,
    box_strip_plot,
    fmt,
    line_plot,
    page,
    sparkline,
    table,
)
from pipeline.errors import InputError

__all__ = [
    "ASSETS_DIR",
    "TakeView",
    "build_site",
    "find_media",
    "iter_site",
    "parse_table_csv",
    "run_item",
    "take_history",
    "take_page_name",
]

ASSETS_DIR = Path(__file__).resolve().parents[1] / "pipeline" / "dashboard_assets"
_SEVERITY_ORDER = {"error": 0, "warning": 1, "info": 2}
_MAX_TREND_LABELS = 8


@dataclass(frozen=True)
class TakeView:
    """What the dashboard shows of one sentence on one character.

    ``stats`` is the stats stage's ``stats.json``; ``table (K, F)`` and ``feature_names`` (K)
    come from its ``displacement.csv``; ``media`` from :func:`find_media` (paths relative to the
    output folder, posix).
    """

    sentence: str
    character: str
    stats: Mapping[str, Any]
    feature_names: Sequence[str]
    table: np.ndarray
    media: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.asarray(self.table)
        if t.ndim != 2 or t.shape[0] != len(self.feature_names):
            raise ValueError(
                f"Expected `table` of shape (K, F) with K = {len(self.feature_names)} feature "
                f"names, got {t.shape}"
            )


def take_page_name(character: str, sentence: str) -> str:
    """File name of a take's page under ``takes/``."""
    return f"{character}_{sentence}.html"


def parse_table_csv(text: str) -> tuple[list[str], np.ndarray]:
    """Feature names (K) and the ``(K, F)`` table of a ``displacement.csv`` text.

    The inverse of :func:`stages.stats.format_table_csv` (exact: values are round-trip reprs).
    """
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines or not lines[0].startswith("feature_point"):
        raise ValueError("Expected `text` to start with a 'feature_point,0,1,...' header")
    n_frames = len(lines[0].split(",")) - 1
    names, rows = [], []
    for i, line in enumerate(lines[1:], start=2):
        parts = line.split(",")
        if len(parts) != n_frames + 1:
            raise ValueError(f"Expected {n_frames + 1} fields on line {i} of `text`, got "
                             f"{len(parts)}")
        names.append(parts[0].strip())
        rows.append([float(p) for p in parts[1:]])
    return names, np.array(rows, dtype=np.float64).reshape(len(names), n_frames)


def take_history(
    runs: Sequence[Mapping[str, Any]], rows: Sequence[Mapping[str, Any]], *, key: str = "std"
) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Each take's figure across runs, oldest run first (the database's run order).

    Parameters
    ----------
    runs : :func:`pipeline.statsdb.read_runs` rows (oldest first)
    rows : :func:`pipeline.statsdb.read_take_stats` rows of all runs

    Returns
    -------
    dict (sentence, character) -> list of {"run_id", "started_at", "value"}, one per run that
    has the take.
    """
    order = {r["run_id"]: i for i, r in enumerate(runs)}
    started = {r["run_id"]: r.get("started_at") for r in runs}
    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in sorted(rows, key=lambda r: (order.get(r["run_id"], len(order)), r["run_id"])):
        value = row.get(key)
        out.setdefault((row["sentence"], row["character"]), []).append({
            "run_id": row["run_id"],
            "started_at": started.get(row["run_id"]),
            "value": float(value) if isinstance(value, (int, float)) else None,
        })
    return out


def find_media(
    output_dir: str | Path, character: str, sentence: str, *, take: str | None = None
) -> dict[str, Any]:
    """Published renders, audio and files of one take, as paths relative to the output folder.

    Looks for ``<character>/renders/<sentence>.contact.png``, PNG and EXR frames under
    ``<character>/renders/<sentence>/``, ``<character>/usd/sentences/<sentence>.wav``, and
    under ``files`` (label -> path) the displacement CSV, the USD stage and the capture take's
    alignment and cleaning reports where they are published.
    """
    root = Path(output_dir)
    out: dict[str, Any] = {"contact_sheet": None, "audio": None, "frames": [], "exr_dir": None,
                           "n_exr": 0, "files": {}}
    candidates = {
        "displacement table (CSV)": f"{character}/stats/{sentence}.displacement.csv",
        "USD stage": f"{character}/usd/sentences/{sentence}.usda",
    }
    if take:
        candidates[f"{take} alignment"] = f"takes/{take}.alignment.json"
        candidates[f"{take} cleaning report"] = f"takes/{take}.clean.json"
    out["files"] = {k: v for k, v in candidates.items() if (root / v).is_file()}
    contact = f"{character}/renders/{sentence}.contact.png"
    if (root / contact).is_file():
        out["contact_sheet"] = contact
    audio = f"{character}/usd/sentences/{sentence}.wav"
    if (root / audio).is_file():
        out["audio"] = audio
    frames_dir = root / character / "renders" / sentence
    if frames_dir.is_dir():
        rel = f"{character}/renders/{sentence}"
        out["frames"] = [f"{rel}/{p.name}" for p in sorted(frames_dir.glob("*.png"))]
        n_exr = len(list(frames_dir.glob("*.exr")))
        if n_exr:
            out["exr_dir"], out["n_exr"] = rel + "/", n_exr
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


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v) if math.isfinite(v) else None


def _trend_labels(history: Sequence[Mapping[str, Any]]) -> list[str]:
    every = max(1, math.ceil(len(history) / _MAX_TREND_LABELS))
    labels = []
    for i, h in enumerate(history):
        text = str(h.get("started_at") or h["run_id"])[:16].replace("T", " ")
        labels.append(text if i % every == 0 or i == len(history) - 1 else "")
    return labels


def _summary_section(run: Mapping[str, Any], takes: Sequence[TakeView],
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


def _character_section(character: str, takes: Sequence[TakeView],
                       by_take: Mapping[tuple[str, str], Sequence[Mapping[str, Any]]],
                       history: Mapping[tuple[str, str], Sequence[Mapping[str, Any]]],
                       runs: Sequence[Mapping[str, Any]]) -> str:
    cid = f"char-{character}"
    head = f'<section class="character" id="{attr(cid)}" data-character="{attr(character)}">' \
           f"<h2>{attr(character)}</h2>"
    if not takes:
        return head + '<p class="muted">No statistics for this character in this run.</p>' \
                      "</section>"
    units = next((t.stats.get("units") for t in takes if t.stats.get("units")), None)
    unit_text = f" ({units})" if units else ""
    stds = [_num(t.stats.get("std")) for t in takes]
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
        per_run: dict[str, list[float]] = {rid: [] for rid in run_ids}
        series = []
        for t in takes:
            hist = {h["run_id"]: h["value"] for h in history.get((t.sentence, t.character), [])}
            ys = [hist.get(rid) for rid in run_ids]
            for rid, y in zip(run_ids, ys, strict=True):
                if y is not None:
                    per_run[rid].append(y)
            series.append((t.sentence, list(range(len(run_ids))),
                           [math.nan if y is None else y for y in ys]))
        medians = [float(np.median(per_run[rid])) if per_run[rid] else math.nan
                   for rid in run_ids]
        parts.append("<h3>Trend across runs</h3>")
        parts.append(line_plot(
            [("median of the takes", list(range(len(run_ids))), medians), *series],
            title=f"{character}: standard deviation per run (bold: median of the takes)",
            x_label="run", y_label=f"std of |d|{unit_text}", markers=True, height=240,
            series_classes=["median", *(["take"] * len(series))],
            xtick_labels=_trend_labels([{"run_id": r["run_id"],
                                         "started_at": r.get("started_at")} for r in runs]),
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
        past = history.get((t.sentence, t.character), [])
        spark = sparkline([h["value"] if h["value"] is not None else math.nan for h in past],
                          titles=[f"{h['run_id']}: {fmt(h['value'])}" for h in past]) \
            if past else ""
        figures = [s.get("n_frames"), s.get("std"), s.get("mean"), s.get("max"), ra.get("std"),
                   al.get("confidence"), al.get("offset_ms"), cl.get("filled_share")]
        name = take_page_name(t.character, t.sentence)
        rows.append([
            f'<a href="takes/{attr(name)}">{attr(t.sentence)}</a>', attr(s.get("take") or MISSING),
            *(attr(fmt(v, percent=(i == 7))) for i, v in enumerate(figures)),
            _badges(found) or f'<span class="muted">{MISSING}</span>', spark,
        ])
        values.append([t.sentence, s.get("take") or "", *(_num(v) for v in figures), len(found),
                       None])
        sev = {x.get("severity") for x in found}
        classes.append("error" if "error" in sev else "flagged" if found else "")
    parts.append("<h3>Takes</h3>")
    parts.append('<div class="scroll">' + table(
        headers, rows, css_class="takes", sort_keys=sort_keys, sort_values=values, align=align,
        row_classes=classes) + "</div>")
    parts.append("</section>")
    return "\n".join(parts)


def _index_page(takes: Sequence[TakeView], run: Mapping[str, Any],
                findings: Sequence[Mapping[str, Any]], checks: Sequence[Mapping[str, Any]],
                history: Mapping[tuple[str, str], Sequence[Mapping[str, Any]]],
                runs: Sequence[Mapping[str, Any]]) -> str:
    by_take = _findings_by_take(findings)
    characters = list(run.get("characters") or [])
    for t in takes:
        if t.character not in characters:
            characters.append(t.character)
    pages = {take_page_name(t.character, t.sentence) for t in takes}
    body = [_summary_section(run, takes, findings, len(runs)), _checks_section(checks, findings)]
    body.append('<nav class="characters"><h2>Characters</h2><ul>' + "".join(
        f'<li><a href="#char-{attr(c)}">{attr(c)}</a></li>' for c in characters) + "</ul></nav>")
    for c in characters:
        mine = sorted((t for t in takes if t.character == c), key=lambda t: t.sentence)
        body.append(_character_section(c, mine, by_take, history, runs))
    body.append(_findings_section(findings, pages))
    return page("QA dashboard", "\n".join(body), assets="assets/")


def _dl(items: Sequence[tuple[str, str]], css_id: str) -> str:
    return f'<dl class="figures" id="{attr(css_id)}">' + "".join(
        f"<dt>{attr(k)}</dt><dd>{attr(v)}</dd>" for k, v in items) + "</dl>"


def _media_section(media: Mapping[str, Any], fps: float | None, up: str) -> str:
    contact, audio, frames = media.get("contact_sheet"), media.get("audio"), media.get("frames")
    parts = ['<section id="preview"><h2>Preview</h2>']
    if not (contact or audio or frames or media.get("exr_dir")):
        parts.append('<p class="muted">No renders or audio published for this take yet.</p>'
                     "</section>")
        return "\n".join(parts)
    parts.append('<div class="media">')
    audio_el = (f'<audio controls="controls" preload="metadata" src="{attr(up + audio)}">'
                "</audio>") if audio else ""
    if frames:
        frame_urls = json.dumps([up + f for f in frames])
        parts.append(
            f'<figure class="frame-player" data-fps="{attr(fmt(fps or 30.0, digits=6))}" '
            f'data-frames="{attr(frame_urls)}"><img class="frame" alt="rendered frame" '
            f'src="{attr(up + frames[0])}"/><figcaption><button class="play" type="button" '
            f'hidden="hidden">play</button> {len(frames)} frames {audio_el}</figcaption></figure>'
        )
        audio_el = ""
    if contact:
        parts.append(f'<figure><img class="contact-sheet" alt="contact sheet" '
                     f'src="{attr(up + contact)}"/><figcaption>Contact sheet {audio_el}'
                     f"</figcaption></figure>")
        audio_el = ""
    if audio_el:
        parts.append(f"<figure><figcaption>Audio</figcaption>{audio_el}</figure>")
    parts.append("</div>")
    if media.get("exr_dir"):
        parts.append(f'<p><a class="exr" href="{attr(up + media["exr_dir"])}">'
                     f'{int(media.get("n_exr", 0))} EXR frames</a></p>')
    parts.append("</section>")
    return "\n".join(parts)


def _take_page(t: TakeView, *, text: str | None, findings: Sequence[Mapping[str, Any]],
               history: Sequence[Mapping[str, Any]]) -> str:
    s = t.stats
    units = s.get("units")
    u = f" ({units})" if units else ""
    actor, ratio_ = s.get("actor") or {}, s.get("ratio") or {}
    al, cl, rbf = s.get("alignment") or {}, s.get("cleaning") or {}, s.get("rbf") or {}
    body = []
    body.append(f'<p class="sentence-text">{attr(text or "")}</p>' if text else "")
    body.append(f"<p>Take <b>{attr(s.get('take') or MISSING)}</b>, character "
                f"<b>{attr(t.character)}</b>, {attr(fmt(s.get('n_frames')))} frames at "
                f"{attr(fmt(s.get('fps')))} fps, {len(t.feature_names)} feature points.</p>")
    if findings:
        body.append('<section id="take-findings"><h2>Findings</h2><ul>' + "".join(
            f'<li><span class="badge {attr(f.get("severity"))}">{attr(f.get("check"))}</span> '
            f'{attr(f.get("message"))}</li>' for f in findings) + "</ul></section>")
    else:
        body.append('<p id="take-findings" class="muted">No findings.</p>')
    body.append("<h2>Figures</h2>")
    body.append(_dl([
        (f"std of |d|{u}", fmt(s.get("std"), digits=6)),
        (f"mean{u}", fmt(s.get("mean"), digits=6)),
        (f"max{u}", fmt(s.get("max"), digits=6)),
        ("values", fmt(s.get("n_values"))),
        (f"rest size{u}", fmt(s.get("rest_size"))),
        ("actor std (mm)", fmt(actor.get("std"))),
        ("actor rest size (mm)", fmt(actor.get("rest_size_mm"))),
        ("ratio std", fmt(ratio_.get("std"))),
        ("ratio max", fmt(ratio_.get("max"))),
    ], "figures"))
    body.append("<h2>Cleaning and sync</h2>")
    body.append(_dl([
        ("gaps before cleaning (take)", fmt(cl.get("gap_share_before"), percent=True)),
        ("gaps after cleaning (take)", fmt(cl.get("gap_share_after"), percent=True)),
        ("filled (take)", fmt(cl.get("take_filled_share"), percent=True)),
        ("filled (sentence)", fmt(cl.get("filled_share"), percent=True)),
        ("missing (sentence)", fmt(cl.get("missing_share"), percent=True)),
        ("audio offset (ms)", fmt(al.get("offset_ms"))),
        ("sync confidence", fmt(al.get("confidence"))),
        ("alignment flags", ", ".join(str(x) for x in al.get("flags") or []) or "none"),
        ("RBF condition number", fmt(rbf.get("condition_number"))),
        ("RBF ill-conditioned", fmt(rbf.get("ill_conditioned"))),
    ], "cleaning-sync"))
    body.append(_media_section(t.media, _num(s.get("fps")), "../../"))
    files = t.media.get("files") or {}
    if files:
        body.append('<p id="files">Published files: ' + ", ".join(
            f'<a href="../../{attr(path)}">{attr(label)}</a>' for label, path in files.items())
            + "</p>")

    tab = np.asarray(t.table, dtype=np.float64)
    frames = list(range(tab.shape[1]))
    body.append('<section id="displacement"><h2>Displacement versus frame</h2>')
    if tab.shape[1]:
        body.append(line_plot(
            [(n, frames, row) for n, row in zip(t.feature_names, tab, strict=True)],
            title=f"{t.sentence} on {t.character}: |d| per feature point",
            x_label="frame", y_label=f"|d|{u}", css_class="line-plot displacement",
        ))
    body.append('<ul class="legend">' + "".join(
        f'<li><span style="background:{PALETTE[i % len(PALETTE)]}"></span>{attr(n)}</li>'
        for i, n in enumerate(t.feature_names)) + "</ul>")
    per_fp = s.get("per_feature_point") or {}
    regions = s.get("feature_regions") or {}
    fp_rows, fp_values = [], []
    for n in t.feature_names:
        d = per_fp.get(n) or {}
        fig = [d.get("std"), d.get("mean"), d.get("max")]
        fp_rows.append([attr(n), attr(regions.get(n, MISSING)), *(attr(fmt(v)) for v in fig)])
        fp_values.append([n, regions.get(n, ""), *(_num(v) for v in fig)])
    body.append("<h3>Per feature point</h3>")
    body.append(table(["Feature point", "Region", "std", "mean", "max"], fp_rows,
                      css_class="feature-points", sort_keys=["text", "text", "number", "number",
                                                             "number"],
                      sort_values=fp_values, align=["left", "left", "right", "right", "right"]))
    reg = s.get("per_region") or {}
    if reg:
        ratio_reg = ratio_.get("per_region") or {}
        body.append("<h3>Per region</h3>")
        body.append(table(
            ["Region", "feature points", "std", "mean", "max", "ratio std"],
            [[attr(r), attr(fmt(v.get("n_feature_points"))), attr(fmt(v.get("std"))),
              attr(fmt(v.get("mean"))), attr(fmt(v.get("max"))),
              attr(fmt(ratio_reg.get(r)))] for r, v in sorted(reg.items())],
            css_class="regions", align=["left", "right", "right", "right", "right", "right"]))
    body.append("<h3>Displacement table |d| (feature points \u00d7 frames)</h3>")
    head = "".join(f"<th class=\"right\">{f}</th>" for f in frames)
    rows = "\n".join(
        f"<tr><th>{attr(n)}</th>" + "".join(f'<td class="right">{fmt(v)}</td>' for v in row)
        + "</tr>" for n, row in zip(t.feature_names, tab, strict=True))
    body.append(f'<div class="scroll"><table class="displacement-table"><thead><tr>'
                f"<th>feature point</th>{head}</tr></thead><tbody>\n{rows}\n</tbody></table>"
                "</div></section>")

    body.append('<section id="trend"><h2>Standard deviation across runs</h2>')
    if history:
        body.append(line_plot(
            [("std", list(range(len(history))),
              [h["value"] if h["value"] is not None else math.nan for h in history])],
            title=f"{t.sentence} on {t.character}: std per run", x_label="run",
            y_label=f"std of |d|{u}", markers=True, height=220,
            xtick_labels=_trend_labels(history), css_class="line-plot trend",
        ))
        body.append(table(
            ["Run", "Started", "std"],
            [[f"<code>{attr(h['run_id'])}</code>", attr(h.get("started_at") or MISSING),
              attr(fmt(h["value"], digits=6))] for h in history],
            css_class="runs", align=["left", "left", "right"]))
    else:
        body.append('<p class="muted">No runs in the statistics database.</p>')
    body.append("</section>")
    return page(
        f"{t.sentence} on {t.character}", "\n".join(b for b in body if b), assets="../assets/",
        nav={"← dashboard": "../index.html",
             f"{t.character}": f"../index.html#char-{t.character}"},
    )


def build_site(takes: Sequence[TakeView], **options: Any) -> dict[str, str]:
    """Every page of the site: relative path (``index.html``, ``takes/<c>_<s>.html``) -> HTML.

    The options are those of :func:`iter_site`, which makes the same pages one at a time.
    """
    return dict(iter_site(takes, **options))


def iter_site(
    takes: Sequence[TakeView],
    *,
    run: Mapping[str, Any],
    findings: Sequence[Mapping[str, Any]] = (),
    checks: Sequence[Mapping[str, Any]] = (),
    runs: Sequence[Mapping[str, Any]] = (),
    history: Mapping[tuple[str, str], Sequence[Mapping[str, Any]]] | None = None,
    sentence_texts: Mapping[str, str] | None = None,
) -> Iterator[tuple[str, str]]:
    """The pages of the site one at a time, so a 1529-sentence corpus's pages are written as
    they are made instead of being held in memory together.

    Parameters
    ----------
    takes : the takes with statistics
    run : ``run_id``, ``started_at``, ``corpus``, ``characters`` (ordered), ``n_sentences``,
        ``n_capture_takes``, ``data_files`` (names beside ``index.html`` to link, optional)
    findings : the qa stage's findings (``flags.json`` ``findings``)
    checks : the qa stage's checks (name, description)
    runs : the database's runs, oldest first; history : :func:`take_history`
    sentence_texts : sentence id -> text

    Yields ``(relative path, HTML)``. The assets (``assets/dashboard.css``,
    ``assets/dashboard.js``) are not included: they are files in :data:`ASSETS_DIR`.
    """
    keys = [(t.character, t.sentence) for t in takes]
    if len(set(keys)) != len(keys):
        raise ValueError("Expected each (character, sentence) once in `takes`")
    history = history or {}
    texts = sentence_texts or {}
    by_take = _findings_by_take(findings)
    yield "index.html", _index_page(takes, run, findings, checks, history, runs)
    for t in sorted(takes, key=lambda t: (t.character, t.sentence)):
        yield f"takes/{take_page_name(t.character, t.sentence)}", _take_page(
            t, text=texts.get(t.sentence), findings=by_take.get((t.sentence, t.character), []),
            history=list(history.get((t.sentence, t.character), [])),
        )


# ---------------------------------------------------------------- run_item and its I/O

def _load_take(folder: Path, output_dir: Path) -> TakeView:
    stats_path, csv_path = folder / "stats.json", folder / "displacement.csv"
    try:
        stats = load_json(stats_path)
    except (OSError, ValueError) as exc:
        raise InputError(stats_path, f"cannot read stats: {exc}") from exc
    try:
        names, tab = parse_table_csv(csv_path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(csv_path, f"cannot read the displacement table: {exc}") from exc
    sentence, character = stats.get("sentence"), stats.get("character")
    if not sentence or not character:
        raise InputError(stats_path, "no sentence or character")
    return TakeView(sentence=str(sentence), character=str(character), stats=stats,
                    feature_names=names, table=tab,
                    media=find_media(output_dir, str(character), str(sentence),
                                     take=stats.get("take")))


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
    takes = [_load_take(Path(p), output_dir) for p in sorted(ctx.inputs.get("stats") or [])]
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
    texts = {str(s["id"]): str(s.get("text") or "") for s in sentences if isinstance(s, Mapping)}
    pages = iter_site(takes, run=run, findings=flags.get("findings") or [],
                      checks=flags.get("checks") or [], runs=runs, history=history,
                      sentence_texts=texts)
    site = Path(ctx.out_dir) / "site"
    n_pages = 0
    for rel, text in pages:
        path = site / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        # ctx.out_dir is the item's temporary folder, renamed whole: plain writes suffice.
        path.write_text(text, encoding="utf-8")
        n_pages += 1
    (site / "assets").mkdir(parents=True, exist_ok=True)
    for asset in sorted(ASSETS_DIR.iterdir()):
        if asset.is_file() and asset.suffix in (".css", ".js"):
            shutil.copyfile(asset, site / "assets" / asset.name)
    return {"pages": n_pages, "n_takes": len(takes), "n_runs": len(runs),
            "n_findings": len(flags.get("findings") or [])}
