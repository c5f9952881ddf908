"""The QA dashboard's page of one take: ``qa/takes/<character>_<sentence>.html``.

Sentence-character partition, after the take's stats item and, where they are in the plan, its
render and USD items (``optional`` inputs: a failed render leaves the page without renders, and
the page is made again once the render succeeds). The page is cached like any item, so a nightly
run with nothing changed rewrites none of the corpus's take pages; only the dashboard stage's
index page and its small per-character data files are rebuilt every run.

On the page: the sentence, the figures of the take, cleaning and sync, the renders, audio and
files published for it (relative links into the output folder, present when the page was made),
the displacement-versus-frame plot (one line per feature point, the paper's Figure 13), the
per-feature-point and per-region tables and the displacement table. The findings of the latest
run and the standard deviation across runs are drawn by ``assets/dashboard.js`` from
``qa/data/<character>.js``, which the dashboard stage writes every run (a plain ``<script>``,
so it works from ``file://`` as well as over HTTP).

Shapes: ``table (K, F)`` float, the displacement magnitudes of one take as in ``displacement.csv``
(feature points in rows, frames in columns; see :mod:`stages.stats`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.dashboard.html import MISSING, PALETTE, attr, finite_or_none, fmt, line_plot, page, table
from pipeline.errors import InputError
from pipeline.formats.artifacts import load_json

__all__ = [
    "TakeView",
    "data_file_name",
    "find_media",
    "load_take",
    "parse_table_csv",
    "run_item",
    "take_page_html",
    "take_page_name",
]

# Shown until dashboard.js fills the section in (and instead, without JavaScript).
_LIVE_NOTE = ('<p class="muted live">Filled in from the latest run by the dashboard\'s script '
              '(<code>../data/</code>); see also <a href="../index.html">the dashboard</a>.</p>')


@dataclass(frozen=True)
class TakeView:
    """What a take's page shows of one sentence on one character.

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



def data_file_name(character: str) -> str:
    """File name, under ``qa/data/``, of the dashboard's per-character data for the take pages."""
    return f"{character}.js"


def find_media(
    output_dir: str | Path, character: str, sentence: str, *, take: str | None = None,
    preview: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Published renders, audio and files of one take, as paths relative to the output folder.

    Looks for ``<character>/renders/<sentence>.contact.png``, the EXR frames under
    ``<character>/renders/<sentence>/``, ``<character>/usd/sentences/<sentence>.wav``, and
    under ``files`` (label -> path) the displacement CSV, the USD stage and the capture take's
    alignment and cleaning reports where they are published. ``preview`` is the render stage's
    ``render.json`` ``preview`` entry (frame count, columns, tile size, fps); with it, and
    ``<character>/renders/<sentence>.preview.jpg`` published, ``preview`` is that plus ``src``.
    """
    root = Path(output_dir)
    out: dict[str, Any] = {"contact_sheet": None, "audio": None, "preview": None,
                           "exr_dir": None, "n_exr": 0, "files": {}}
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
    sprite = f"{character}/renders/{sentence}.preview.jpg"
    if preview and (root / sprite).is_file():
        out["preview"] = {"src": sprite, **{k: preview[k] for k in (
            "count", "columns", "tile_width", "tile_height", "fps")}}
    frames_dir = root / character / "renders" / sentence
    if frames_dir.is_dir():
        n_exr = sum(1 for _ in frames_dir.glob("*.exr"))
        if n_exr:
            out["exr_dir"], out["n_exr"] = f"{character}/renders/{sentence}/", n_exr
    return out


def _dl(items: Sequence[tuple[str, str]], css_id: str) -> str:
    return f'<dl class="figures" id="{attr(css_id)}">' + "".join(
        f"<dt>{attr(k)}</dt><dd>{attr(v)}</dd>" for k, v in items) + "</dl>"


def _media_section(media: Mapping[str, Any], up: str) -> str:
    contact, audio, preview = media.get("contact_sheet"), media.get("audio"), media.get("preview")
    parts = ['<section id="preview"><h2>Preview</h2>']
    if not (contact or audio or preview or media.get("exr_dir")):
        parts.append('<p class="muted">No renders or audio published for this take yet.</p>'
                     "</section>")
        return "\n".join(parts)
    parts.append('<div class="media">')
    audio_el = (f'<audio controls="controls" preload="metadata" src="{attr(up + audio)}">'
                "</audio>") if audio else ""
    if preview:
        # Every rendered frame is a tile of preview.jpg; dashboard.js shows one tile at a time,
        # following the audio. Without the script the first frame shows.
        tw, th = int(preview["tile_width"]), int(preview["tile_height"])
        data = " ".join(f'data-{k.replace("_", "-")}="{attr(fmt(preview[k], digits=6))}"'
                        for k in ("count", "columns", "tile_width", "tile_height", "fps"))
        parts.append(
            f'<figure class="frame-player" {data}><div class="sprite" style="width:{tw}px;'
            f'height:{th}px"><img class="frame" alt="rendered frames" src="{attr(up + preview["src"])}"'
            f'/></div><figcaption><button class="play" type="button" hidden="hidden">play</button> '
            f'{int(preview["count"])} frames at {attr(fmt(preview["fps"]))} fps {audio_el}'
            "</figcaption></figure>"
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


def take_page_html(t: TakeView, *, text: str | None = None) -> str:
    """The page of one take (``takes/<character>_<sentence>.html``), HTML.

    Everything on it comes from the take's own statistics and published files. The findings and
    the trend across runs, which change with every run, are drawn by ``assets/dashboard.js`` from
    the dashboard stage's ``data/<character>.js`` (see :func:`stages.dashboard.character_data`).
    """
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
    body.append(f'<section id="take-findings" data-live-take="{attr(t.sentence)}">'
                "<h2>Findings</h2>" + _LIVE_NOTE + "</section>")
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
    body.append(_media_section(t.media, "../../"))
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
        fp_values.append([n, regions.get(n, ""), *(finite_or_none(v) for v in fig)])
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

    body.append('<section id="trend"><h2>Standard deviation across runs</h2>' + _LIVE_NOTE
                + "</section>")
    # Not deferred: it defines QA_DATA before dashboard.js runs (deferred, at DOMContentLoaded).
    body.append(f'<script src="../data/{attr(data_file_name(t.character))}"></script>')
    return page(
        f"{t.sentence} on {t.character}", "\n".join(b for b in body if b), assets="../assets/",
        nav={"← dashboard": "../index.html",
             f"{t.character}": f"../index.html#char-{t.character}"},
    )


def load_take(folder: Path, output_dir: Path, *, render: Path | None = None) -> TakeView:
    """The :class:`TakeView` of a stats item's artifact folder, with the media published under
    ``output_dir`` (``render``: the render item's artifact folder, for the preview's geometry).
    Raises InputError naming the file that cannot be read."""
    preview = None
    if render is not None:
        try:
            preview = load_json(Path(render) / "render.json").get("preview")
        except (OSError, ValueError) as exc:
            raise InputError(Path(render) / "render.json", f"cannot read: {exc}") from exc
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
                                     take=stats.get("take"), preview=preview))


def run_item(ctx: Any) -> dict:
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
