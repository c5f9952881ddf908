"""The QA dashboard's page of one take: ``qa/takes/<character>_<sentence>.html``, pure HTML.

On the page: the sentence, the figures of the take (with the blend weights' reconstruction error
when the corpus chooses the blendshapes deformer), cleaning and sync, the renders, audio and
files published for it (relative links into the output folder, present when the page was made,
found by :func:`find_media`), the displacement-versus-frame plot (one line per feature point, the
paper's Figure 13), the per-feature-point and per-region tables and the displacement table. The
findings of the latest run and the standard deviation across runs are drawn by
``assets/dashboard.js`` from ``qa/data/<character>.js``, which the dashboard stage writes every run
(a plain ``<script>``, so it works from ``file://`` as well as over HTTP): nothing on the page
depends on the run, so the take_page stage caches it.

Shapes: ``table (K, F)`` float, the displacement magnitudes of one take as in ``displacement.csv``
(feature points in rows, frames in columns; see :mod:`pipeline.formats.table`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import TakeStats
from pipeline.dashboard.html import (
    BLEND_LABEL,
    MISSING,
    PALETTE,
    STD_ALL_LABEL,
    STD_LABEL,
    attr,
    finite_or_none,
    fmt,
    line_plot,
    page,
    table,
)
from pipeline.dashboard.layout import data_file_name

__all__ = ["TakeView", "find_media", "take_page_html"]

# Shown until dashboard.js fills the section in (and instead, without JavaScript).
_LIVE_NOTE = ('<p class="muted live">Filled in from the latest run by the dashboard\'s script '
              '(<code>../data/</code>); see also <a href="../index.html">the dashboard</a>.</p>')
_UP = "../../"       # from qa/takes/ to the output folder
_SYNC_UNCERTAIN = "sync_uncertain"   # pipeline.mocap.alignment.SYNC_UNCERTAIN, the align stage's flag
_MOTION_ONLY = "motion_only"         # pipeline.mocap.alignment.MOTION_ONLY, the align stage's flag
_NO_AUDIO = {"audio_missing": "its WAV is missing on disk", "audio_silent": "its WAV is silent"}


@dataclass(frozen=True)
class TakeView:
    """What a take's page shows of one sentence on one character.

    ``stats`` is the stats stage's :class:`~pipeline.artifacts.TakeStats`; ``table (K, F)`` and
    ``feature_names`` (K) come from its ``displacement.csv``; ``media`` from :func:`find_media`
    (paths relative to the output folder, posix).
    """

    sentence: str
    character: str
    stats: TakeStats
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


def find_media(
    output_dir: str | Path, character: str, sentence: str, *, take: str | None = None,
    preview: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Published renders, audio and files of one take, as paths relative to the output folder.

    Looks for ``<character>/renders/<sentence>.contact.png``, the EXR frames under
    ``<character>/renders/<sentence>/``, ``<character>/usd/sentences/<sentence>.wav``, and
    under ``files`` (label -> path) the displacement CSV, the USD stage and the capture take's
    alignment and cleaning reports where they are published. ``preview`` is the render record's
    ``preview`` entry (:class:`~pipeline.artifacts.RenderRecord`: frame count, columns, tile size,
    fps); with it, and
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


def _preview_figure(preview: Mapping[str, Any], audio_el: str) -> str:
    # Every rendered frame is a tile of preview.jpg; dashboard.js shows one tile at a time,
    # following the audio. Without the script the first frame shows.
    tw, th = int(preview["tile_width"]), int(preview["tile_height"])
    data = " ".join(f'data-{k.replace("_", "-")}="{attr(fmt(preview[k], digits=6))}"'
                    for k in ("count", "columns", "tile_width", "tile_height", "fps"))
    return (
        f'<figure class="frame-player" {data}><div class="sprite" style="width:{tw}px;'
        f'height:{th}px"><img class="frame" alt="rendered frames" src="{attr(_UP + preview["src"])}"'
        f'/></div><figcaption><button class="play" type="button" hidden="hidden">play</button> '
        f'{int(preview["count"])} frames at {attr(fmt(preview["fps"]))} fps {audio_el}'
        "</figcaption></figure>"
    )


def _media_section(media: Mapping[str, Any]) -> str:
    contact, audio, preview = media.get("contact_sheet"), media.get("audio"), media.get("preview")
    parts = ['<section id="preview"><h2>Preview</h2>']
    if not (contact or audio or preview or media.get("exr_dir")):
        parts.append('<p class="muted">No renders or audio published for this take yet.</p>'
                     "</section>")
        return "\n".join(parts)
    parts.append('<div class="media">')
    # The audio goes with the first of the preview and the contact sheet, else alone.
    audio_el = (f'<audio controls="controls" preload="metadata" src="{attr(_UP + audio)}">'
                "</audio>") if audio else ""
    if preview:
        parts.append(_preview_figure(preview, audio_el))
        audio_el = ""
    if contact:
        parts.append(f'<figure><img class="contact-sheet" alt="contact sheet" '
                     f'src="{attr(_UP + contact)}"/><figcaption>Contact sheet {audio_el}'
                     f"</figcaption></figure>")
        audio_el = ""
    if audio_el:
        parts.append(f"<figure><figcaption>Audio</figcaption>{audio_el}</figure>")
    parts.append("</div>")
    if media.get("exr_dir"):
        parts.append(f'<p><a class="exr" href="{attr(_UP + media["exr_dir"])}">'
                     f'{int(media.get("n_exr", 0))} EXR frames</a></p>')
    parts.append("</section>")
    return "\n".join(parts)


def _units(s: TakeStats) -> str:
    return f" ({s.units})" if s.units else ""


def _figures(t: TakeView) -> list[str]:
    s, u = t.stats, _units(t.stats)
    actor, ratio_, mouth = s.actor or {}, s.ratio or {}, s.mouth or {}
    n_mouth, reason = mouth.get("n_feature_points"), mouth.get("reason")
    mouth_std = fmt(s.std, digits=6) if s.std is not None else f"{MISSING} ({reason or 'no mouth std'})"
    return ["<h2>Figures</h2>", _dl([
        (f"{STD_LABEL} of |d|, the paper's (over {fmt(n_mouth)} mouth feature points){u}", mouth_std),
        (f"{STD_ALL_LABEL} of |d| (over all {fmt(s.n_feature_points)} feature points){u}",
         fmt(s.std_all_points, digits=6)),
        (f"mean (all points){u}", fmt(s.mean, digits=6)),
        (f"max (all points){u}", fmt(s.max, digits=6)),
        ("values", fmt(s.n_values)),
        ("mouth markers (their feature points)", _mouth_names(mouth)),
        (f"rest size{u}", fmt(s.rest_size)),
        (f"actor {STD_LABEL} (mm)", fmt(actor.get("std"))),
        (f"actor {STD_ALL_LABEL} (mm)", fmt(actor.get("std_all_points"))),
        ("actor rest size (mm)", fmt(actor.get("rest_size_mm"))),
        (f"ratio {STD_LABEL}", fmt(ratio_.get("std"))),
        (f"ratio {STD_ALL_LABEL}", fmt(ratio_.get("std_all_points"))),
        ("ratio max", fmt(ratio_.get("max"))),
        *_blendshape_figures(s),
    ], "figures")]


def _blendshape_figures(s: TakeStats) -> list[tuple[str, str]]:
    """The blend weights' reconstruction error (none without the blendshapes deformer; the reason
    when the sentence's weights item failed)."""
    if s.blendshapes is None:
        return []
    b = s.blendshapes
    if b.get("marker_error_mm") is None:
        return [(f"{BLEND_LABEL}, driving markers", f"{MISSING} ({b.get('reason') or 'no weights'})")]
    solver = f"{b.get('method') or MISSING}, {fmt(b.get('n_shapes'))} shapes" + (
        "" if b.get("converged", True) else ", did not converge")
    return [
        (f"{BLEND_LABEL}, driving markers: mean / p95 over frames ({solver})",
         f"{fmt(b['marker_error_mm'])} / {fmt(b.get('marker_error_p95_mm'))}"),
        (f"{BLEND_LABEL}, vertices against the skinning result: mean / max",
         f"{fmt(b.get('vertex_error_mm'))} / {fmt(b.get('vertex_error_max_mm'))}"),
    ]


def _cleaning_sync(s: TakeStats) -> list[str]:
    al, cl, rbf = s.alignment or {}, s.cleaning or {}, s.rbf or {}
    none = "none (motion only)" if _motion_only(s) else None
    return ["<h2>Cleaning and sync</h2>", _dl([
        ("gaps before cleaning (take)", fmt(cl.get("gap_share_before"), percent=True)),
        ("gaps after cleaning (take)", fmt(cl.get("gap_share_after"), percent=True)),
        ("filled (take)", fmt(cl.get("take_filled_share"), percent=True)),
        ("filled (sentence)", fmt(cl.get("filled_share"), percent=True)),
        ("missing (sentence)", fmt(cl.get("missing_share"), percent=True)),
        ("audio offset (ms)", none or fmt(al.get("offset_ms"))),
        ("sync confidence", none or fmt(al.get("confidence"))),
        ("sync threshold", none or fmt(al.get("threshold"))),
        ("alignment flags", ", ".join(str(x) for x in al.get("flags") or []) or "none"),
        ("RBF condition number", fmt(rbf.get("condition_number"))),
        ("RBF ill-conditioned", fmt(rbf.get("ill_conditioned"))),
    ], "cleaning-sync")]


def _sync_warning(s: TakeStats) -> str:
    """A banner on a take whose audio offset is not trusted (the align stage's flag), without JS."""
    al = s.alignment or {}
    if _SYNC_UNCERTAIN not in (al.get("flags") or ()):
        return ""
    limit = f" is below the threshold {fmt(al.get('threshold'))}" if al.get("threshold") is not None else ""
    return (f'<p class="sync-uncertain banner" id="sync-uncertain">\u26a0 <b>Sync uncertain</b>: the '
            f"audio offset ({attr(fmt(al.get('offset_ms')))} ms) is not trusted: its confidence "
            f"{attr(fmt(al.get('confidence')))}{attr(limit)}. The clips were cut with it; give "
            f"<code>offset_ms</code> in take {attr(s.take or MISSING)}'s manifest entry to set it "
            "(positive when the audio starts later than the motion).</p>")


def _motion_only(s: TakeStats) -> bool:
    return _MOTION_ONLY in ((s.alignment or {}).get("flags") or ())


def _motion_only_banner(s: TakeStats) -> str:
    """The "motion only" badge and why, on a take without usable audio (no player on the page)."""
    if not _motion_only(s):
        return ""
    flags = (s.alignment or {}).get("flags") or ()
    why = " and ".join(text for flag, text in _NO_AUDIO.items() if flag in flags) or "it declares no audio"
    return (f'<p class="motion-only banner" id="motion-only"><span class="badge motion-only">motion only'
            f"</span> Take {attr(s.take or MISSING)} has no usable audio ({attr(why)}): it was segmented by "
            "its ranges or its mouth's motion, and no audio is published for it.</p>")


def _files(media: Mapping[str, Any]) -> list[str]:
    files = media.get("files") or {}
    if not files:
        return []
    return ['<p id="files">Published files: ' + ", ".join(
        f'<a href="{_UP}{attr(path)}">{attr(label)}</a>' for label, path in files.items()) + "</p>"]


def _plot(t: TakeView, tab: np.ndarray) -> list[str]:
    frames = list(range(tab.shape[1]))
    parts = []
    if tab.shape[1]:
        parts.append(line_plot(
            [(n, frames, row) for n, row in zip(t.feature_names, tab, strict=True)],
            title=f"{t.sentence} on {t.character}: |d| per feature point",
            x_label="frame", y_label=f"|d|{_units(t.stats)}", css_class="line-plot displacement",
        ))
    parts.append('<ul class="legend">' + "".join(
        f'<li><span style="background:{PALETTE[i % len(PALETTE)]}"></span>{attr(n)}</li>'
        for i, n in enumerate(t.feature_names)) + "</ul>")
    return parts


def _feature_point_table(t: TakeView) -> list[str]:
    per_fp, regions = t.stats.per_feature_point or {}, t.stats.feature_regions or {}
    fp_rows, fp_values = [], []
    for n in t.feature_names:
        d = per_fp.get(n) or {}
        fig = [d.get("std"), d.get("mean"), d.get("max")]
        fp_rows.append([attr(n), attr(regions.get(n, MISSING)), *(attr(fmt(v)) for v in fig)])
        fp_values.append([n, regions.get(n, ""), *(finite_or_none(v) for v in fig)])
    return ["<h3>Per feature point</h3>", table(
        ["Feature point", "Region", "std", "mean", "max"], fp_rows, css_class="feature-points",
        sort_keys=["text", "text", "number", "number", "number"], sort_values=fp_values,
        align=["left", "left", "right", "right", "right"])]


def _region_table(s: TakeStats) -> list[str]:
    reg = s.per_region or {}
    if not reg:
        return []
    ratio_reg = (s.ratio or {}).get("per_region") or {}
    return ["<h3>Per region</h3>", table(
        ["Region", "feature points", "std", "mean", "max", "ratio std"],
        [[attr(r), attr(fmt(v.get("n_feature_points"))), attr(fmt(v.get("std"))),
          attr(fmt(v.get("mean"))), attr(fmt(v.get("max"))),
          attr(fmt(ratio_reg.get(r)))] for r, v in sorted(reg.items())],
        css_class="regions", align=["left", "right", "right", "right", "right", "right"])]


def _displacement_table(t: TakeView, tab: np.ndarray) -> list[str]:
    head = "".join(f"<th class=\"right\">{f}</th>" for f in range(tab.shape[1]))
    rows = "\n".join(
        f"<tr><th>{attr(n)}</th>" + "".join(f'<td class="right">{fmt(v)}</td>' for v in row)
        + "</tr>" for n, row in zip(t.feature_names, tab, strict=True))
    return ["<h3>Displacement table |d| (feature points \u00d7 frames)</h3>",
            f'<div class="scroll"><table class="displacement-table"><thead><tr>'
            f"<th>feature point</th>{head}</tr></thead><tbody>\n{rows}\n</tbody></table>"
            "</div></section>"]


def take_page_html(t: TakeView, *, text: str | None = None) -> str:
    """The page of one take (``takes/<character>_<sentence>.html``), HTML.

    Everything on it comes from the take's own statistics and published files. The findings and
    the trend across runs, which change with every run, are drawn by ``assets/dashboard.js`` from
    the dashboard stage's ``data/<character>.js`` (see
    :func:`pipeline.dashboard.index.character_data`).
    """
    s = t.stats
    tab = np.asarray(t.table, dtype=np.float64)
    body = [
        f'<p class="sentence-text">{attr(text or "")}</p>' if text else "",
        f"<p>Take <b>{attr(s.take or MISSING)}</b>, character "
        f"<b>{attr(t.character)}</b>, {attr(fmt(s.n_frames))} frames at "
        f"{attr(fmt(s.fps))} fps, {len(t.feature_names)} feature points.</p>",
        _sync_warning(s),
        _motion_only_banner(s),
        f'<section id="take-findings" data-live-take="{attr(t.sentence)}">'
        "<h2>Findings</h2>" + _LIVE_NOTE + "</section>",
        *_figures(t),
        *_cleaning_sync(s),
        _media_section({**t.media, "audio": None} if _motion_only(s) else t.media),
        *_files(t.media),
        '<section id="displacement"><h2>Displacement versus frame</h2>',
        *_plot(t, tab),
        *_feature_point_table(t),
        *_region_table(s),
        *_displacement_table(t, tab),
        '<section id="trend"><h2>Mouth std (the paper\'s) across runs</h2>' + _LIVE_NOTE + "</section>",
        # Not deferred: it defines QA_DATA before dashboard.js runs (deferred, at DOMContentLoaded).
        f'<script src="../data/{attr(data_file_name(t.character))}"></script>',
    ]
    return page(
        f"{t.sentence} on {t.character}", "\n".join(b for b in body if b), assets="../assets/",
        nav={"\u2190 dashboard": "../index.html",
             f"{t.character}": f"../index.html#char-{t.character}"},
    )


def _mouth_names(mouth: dict) -> str:
    """The mouth's driving labels exactly, each with its feature point's name when that differs."""
    labels, names = list(mouth.get("labels") or []), list(mouth.get("feature_points") or [])
    if len(labels) != len(names):
        return ", ".join(names or labels) or MISSING
    return ", ".join(x if x == n or x.lower() == n else f"{x} ({n})" for x, n in zip(labels, names, strict=True)) \
        or MISSING
