"""HTML and inline SVG for the QA dashboard: pages, tables and small plots, as plain strings.

Everything here is pure and deterministic: the same data gives the same bytes (coordinates are
written with fixed precision, nothing depends on time, randomness or dict order the caller did
not choose). Pages are well-formed XML as well as HTML (polyglot markup), so tests can parse
them with :mod:`xml.etree.ElementTree`. Nothing refers to the network: styles and scripts are
files shipped beside the pages (``pipeline/dashboard/assets/``), plots are inline SVG.

Shapes: a *series* is ``(name, xs (N,), ys (N,))``; ``ys`` may hold NaN for a missing value
(the line breaks there).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from html import escape
from typing import Any

import numpy as np

__all__ = [
    "BLEND_LABEL",
    "BLEND_TITLE",
    "MISSING",
    "PALETTE",
    "STD_ALL_LABEL",
    "STD_ALL_TITLE",
    "STD_LABEL",
    "STD_TITLE",
    "attr",
    "box_strip_plot",
    "finite_or_none",
    "fmt",
    "line_plot",
    "nice_ticks",
    "page",
    "sparkline",
    "table",
]

# Colour-blind-friendly cycle (Okabe-Ito, then Tableau's muted tones).
PALETTE = (
    "#0072b2", "#e69f00", "#009e73", "#d55e00", "#cc79a7", "#56b4e9", "#f0e442", "#000000",
    "#4e79a7", "#f28e2b", "#59a14f", "#e15759", "#b07aa1", "#9c755f", "#76b7b2", "#bab0ac",
)
MISSING = "\N{EN DASH}"  # shown for an absent figure
_ALIGN = frozenset({"left", "right"})

# The two standard deviations of a take, named alike on every page (the database's ``std`` and
# ``std_all_points``, :mod:`pipeline.formats.statsdb`): the headline is the paper's.
STD_LABEL = "mouth std"
STD_TITLE = ("the lab paper's standard deviation (Table 2): sample std of |d| over the mouth "
             "feature points only (those driven by the corpus's markerset.mouth labels, 13 for "
             "Table 1), rest frame included; the QA outlier check judges this one")
STD_ALL_LABEL = "all-points std"
STD_ALL_TITLE = ("sample std of |d| over every feature point of the character (25 to 33 for "
                 "Table 1), not the paper's figure: shown beside it for comparison")
# The blend weights' reconstruction error (the database's ``blendshape_marker_error_mm``), shown
# only when the corpus chooses the blendshapes deformer.
BLEND_LABEL = "blendshape error (mm)"
BLEND_TITLE = ("the blend weights' mean driving-marker reconstruction error over the sentence's frames, in "
               "the actor's mm (its 95th percentile and the vertex distance to the skinning result in the "
               "cell's tooltip); the QA blendshape_error check judges it")


def attr(value: Any) -> str:
    """``value`` escaped for a double-quoted attribute (or element text)."""
    return escape(str(value), quote=True)


def fmt(value: Any, *, digits: int = 4, percent: bool = False) -> str:
    """A figure for display: ``digits`` significant digits, an en dash for None/NaN, ``%`` optional.

    Examples
    --------
    >>> fmt(0.0282611), fmt(None), fmt(0.05, percent=True), fmt(3)
    ('0.02826', '\u2013', '5%', '3')
    """
    if value is None or isinstance(value, bool):
        return MISSING if value is None else str(value)
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    if not math.isfinite(v):
        return MISSING
    if percent:
        return f"{100 * v:.{max(digits - 2, 1)}g}%"
    return f"{v:.{digits}g}"


def finite_or_none(value: Any) -> float | None:
    """``value`` as a float if it is a finite number (not a bool), else None."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        return None
    return float(value) if math.isfinite(value) else None


def nice_ticks(lo: float, hi: float, *, n: int = 5) -> list[float]:
    """About ``n`` round tick values covering ``[lo, hi]`` (steps of 1, 2 or 5 x 10^k).

    Examples
    --------
    >>> nice_ticks(0.0, 1.0)
    [0.0, 0.2, 0.4, 0.6000000000000001, 0.8, 1.0]
    >>> t = nice_ticks(3.0, 3.0)  # a single value: a round range around it
    >>> t[0] < 3.0 < t[-1]
    True
    """
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"Expected finite `lo` and `hi`, got {lo}, {hi}")
    if n < 1:
        raise ValueError(f"Expected `n` >= 1, got {n}")
    if hi < lo:
        lo, hi = hi, lo
    if hi == lo:
        half = abs(lo) * 0.1 if lo else 1.0
        lo, hi = lo - half, hi + half
    step = _nice_step((hi - lo) / n)
    first = math.floor(lo / step + 1e-9)
    last = math.ceil(hi / step - 1e-9)
    return [k * step for k in range(first, last + 1)]


def _nice_step(raw: float) -> float:
    mag = 10.0 ** math.floor(math.log10(raw))
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        if raw <= m * mag * (1 + 1e-9):
            return m * mag
    return 10.0 * mag


def _tick_label(v: float, step: float) -> str:
    if v == 0:
        return "0"
    decimals = max(0, -math.floor(math.log10(step) + 1e-9)) if step > 0 else 0
    if abs(v) >= 1e5 or abs(v) < 1e-4:
        return f"{v:.2g}"
    return f"{v:.{min(decimals + 1, 8)}f}".rstrip("0").rstrip(".")


class _Frame:
    """Linear data -> pixel mapping of one plot area, with its axes drawn as SVG text."""

    def __init__(self, width: int, height: int, xlim: tuple[float, float],
                 ylim: tuple[float, float], *, left: int = 56, right: int = 12, top: int = 24,
                 bottom: int = 40) -> None:
        self.w, self.h = width, height
        self.x0, self.x1 = left, width - right
        self.y0, self.y1 = height - bottom, top
        self.xlim, self.ylim = xlim, ylim

    def x(self, v: float) -> float:
        a, b = self.xlim
        return self.x0 + (v - a) / (b - a) * (self.x1 - self.x0) if b != a else self.x0

    def y(self, v: float) -> float:
        a, b = self.ylim
        return self.y0 - (v - a) / (b - a) * (self.y0 - self.y1) if b != a else self.y0

    def axes(self, xticks: Sequence[float] | None, yticks: Sequence[float],
             x_label: str, y_label: str, *, xtick_labels: Sequence[str] | None = None) -> str:
        out = [f'<rect class="plot-area" x="{self.x0}" y="{self.y1}" '
               f'width="{self.x1 - self.x0}" height="{self.y0 - self.y1}"/>']
        ystep = yticks[1] - yticks[0] if len(yticks) > 1 else 1.0
        for v in yticks:
            py = self.y(v)
            out.append(f'<line class="grid" x1="{self.x0}" x2="{self.x1}" '
                       f'y1="{py:.2f}" y2="{py:.2f}"/>')
            out.append(f'<text class="tick" x="{self.x0 - 4}" y="{py + 3:.2f}" '
                       f'text-anchor="end">{attr(_tick_label(v, ystep))}</text>')
        if xticks is not None:
            xstep = xticks[1] - xticks[0] if len(xticks) > 1 else 1.0
            for i, v in enumerate(xticks):
                px = self.x(v)
                label = xtick_labels[i] if xtick_labels is not None else _tick_label(v, xstep)
                out.append(f'<line class="tickmark" x1="{px:.2f}" x2="{px:.2f}" '
                           f'y1="{self.y0}" y2="{self.y0 + 4}"/>')
                # Edge labels of a named axis grow inwards, so they are never clipped.
                anchor = "middle"
                if xtick_labels is not None and len(xticks) > 1:
                    anchor = "start" if i == 0 else "end" if i == len(xticks) - 1 else "middle"
                out.append(f'<text class="tick" x="{px:.2f}" y="{self.y0 + 15}" '
                           f'text-anchor="{anchor}">{attr(label)}</text>')
        out.append(f'<text class="label" x="{(self.x0 + self.x1) / 2:.1f}" y="{self.h - 6}" '
                   f'text-anchor="middle">{attr(x_label)}</text>')
        cy = (self.y0 + self.y1) / 2
        out.append(f'<text class="label" x="12" y="{cy:.1f}" text-anchor="middle" '
                   f'transform="rotate(-90 12 {cy:.1f})">{attr(y_label)}</text>')
        return "\n".join(out)


def _svg_open(width: int, height: int, css_class: str, title: str) -> str:
    return (f'<svg xmlns="http://www.w3.org/2000/svg" class="plot {css_class}" '
            f'width="{width}" height="{height}" viewBox="0 0 {width} {height}" role="img" '
            f'aria-label="{attr(title)}">\n<title>{attr(title)}</title>')


def _limits(values: np.ndarray, *, include_zero: bool = False) -> tuple[float, float]:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return (0.0, 1.0)
    lo, hi = float(finite.min()), float(finite.max())
    if include_zero:
        lo, hi = min(lo, 0.0), max(hi, 0.0)
    return (lo, hi)


def _path_points(frame: _Frame, xs: np.ndarray, ys: np.ndarray) -> list[str]:
    """Runs of finite points as 'x,y x,y ...' strings (a NaN breaks the line)."""
    runs, current = [], []
    for xv, yv in zip(xs, ys, strict=True):
        if math.isfinite(xv) and math.isfinite(yv):
            current.append(f"{frame.x(xv):.2f},{frame.y(yv):.2f}")
        elif current:
            runs.append(" ".join(current))
            current = []
    if current:
        runs.append(" ".join(current))
    return runs


def line_plot(
    series: Sequence[tuple[str, Sequence[float], Sequence[float]]],
    *,
    title: str,
    x_label: str,
    y_label: str,
    width: int = 720,
    height: int = 300,
    markers: bool = False,
    xtick_labels: Sequence[str] | None = None,
    series_classes: Sequence[str] | None = None,
    css_class: str = "line-plot",
) -> str:
    """Inline SVG with one polyline per series (the paper's Figure 13 layout when ys are |d|).

    Parameters
    ----------
    series : sequence of (name, xs (N,), ys (N,))
        NaN in ``ys`` breaks the line. Each series becomes ``<g class="series"
        data-name=...>`` holding its polyline(s) (and circles when ``markers``).
    xtick_labels : optional labels for integer xs 0..N-1 (e.g. run ids); replaces numeric ticks.
    series_classes : optional CSS class per series added to ``series`` (e.g. ``"median"``).

    Returns
    -------
    str : an ``<svg>`` element.
    """
    if not series:
        raise ValueError("Expected at least one series in `series`, got none")
    arrays = []
    for name, xs, ys in series:
        x = np.asarray(xs, dtype=np.float64)
        y = np.asarray(ys, dtype=np.float64)
        if x.ndim != 1 or x.shape != y.shape:
            raise ValueError(
                f"Expected xs and ys of the same (N,) shape in series {name!r}, got "
                f"{x.shape} and {y.shape}"
            )
        arrays.append((str(name), x, y))
    if series_classes is not None and len(series_classes) != len(arrays):
        raise ValueError(f"Expected {len(arrays)} `series_classes`, got {len(series_classes)}")
    all_x = np.concatenate([a[1] for a in arrays])
    all_y = np.concatenate([a[2] for a in arrays])
    ylo, yhi = _limits(all_y, include_zero=not markers)
    yticks = nice_ticks(ylo, yhi)
    xlo, xhi = _limits(all_x)
    if xtick_labels is not None:
        xticks: list[float] = [float(i) for i in range(len(xtick_labels))]
        xlo, xhi = (-0.5, len(xtick_labels) - 0.5) if len(xtick_labels) <= 1 else (0.0, xhi)
    else:
        xticks = nice_ticks(xlo, xhi)
        xlo, xhi = xticks[0], xticks[-1]
    frame = _Frame(width, height, (xlo, xhi), (yticks[0], yticks[-1]))
    out = [_svg_open(width, height, css_class, title),
           frame.axes(xticks, yticks, x_label, y_label, xtick_labels=xtick_labels)]
    for i, (name, x, y) in enumerate(arrays):
        colour = PALETTE[i % len(PALETTE)]
        extra = f" {attr(series_classes[i])}" if series_classes and series_classes[i] else ""
        out.append(f'<g class="series{extra}" data-name="{attr(name)}" stroke="{colour}" '
                   f'fill="{colour}"><title>{attr(name)}</title>')
        for pts in _path_points(frame, x, y):
            out.append(f'<polyline fill="none" points="{pts}"/>')
        if markers:
            for xv, yv in zip(x, y, strict=True):
                if math.isfinite(xv) and math.isfinite(yv):
                    out.append(f'<circle cx="{frame.x(xv):.2f}" cy="{frame.y(yv):.2f}" r="3">'
                               f'<title>{attr(name)}: {attr(fmt(yv))}</title></circle>')
        out.append("</g>")
    out.append("</svg>")
    return "\n".join(out)


def _quartiles(v: np.ndarray) -> tuple[float, float, float]:
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return float(q1), float(med), float(q3)


def box_strip_plot(
    values: Sequence[float],
    *,
    title: str,
    x_label: str,
    labels: Sequence[str] | None = None,
    flagged: Iterable[int] = (),
    width: int = 720,
    height: int = 120,
) -> str:
    """Horizontal box plot (quartiles, median, whiskers to min/max) with every value as a dot.

    Dots are spread vertically by a fixed low-discrepancy sequence (not random), so the plot is
    deterministic. Flagged values (indices into ``values``) are drawn in the ``flagged`` class.

    Parameters
    ----------
    values : (N,) sequence of float; non-finite values are left out
    labels : optional N str, each dot's tooltip
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"Expected `values` of shape (N,), got {v.shape}")
    if labels is not None and len(labels) != v.size:
        raise ValueError(f"Expected {v.size} `labels`, got {len(labels)}")
    flagged_set = set(flagged)
    finite = np.isfinite(v)
    xlo, xhi = _limits(v)
    xticks = nice_ticks(xlo, xhi)
    frame = _Frame(width, height, (xticks[0], xticks[-1]), (0.0, 1.0), left=16, top=10)
    out = [_svg_open(width, height, "box-strip", title), frame.axes(xticks, [], x_label, "")]
    if finite.any():
        q1, med, q3 = _quartiles(v[finite])
        lo, hi = float(v[finite].min()), float(v[finite].max())
        ya, yb = frame.y(0.8), frame.y(0.2)
        ym = (ya + yb) / 2
        out.append(f'<line class="whisker" x1="{frame.x(lo):.2f}" x2="{frame.x(hi):.2f}" '
                   f'y1="{ym:.2f}" y2="{ym:.2f}"/>')
        out.append(f'<rect class="box" x="{frame.x(q1):.2f}" y="{ya:.2f}" '
                   f'width="{frame.x(q3) - frame.x(q1):.2f}" height="{yb - ya:.2f}"/>')
        out.append(f'<line class="median" data-value="{med!r}" x1="{frame.x(med):.2f}" '
                   f'x2="{frame.x(med):.2f}" y1="{ya:.2f}" y2="{yb:.2f}"/>')
    for i in np.flatnonzero(finite):
        jitter = 0.25 + 0.5 * ((i * 0.6180339887498949) % 1.0)
        cls = "dot flagged" if int(i) in flagged_set else "dot"
        tip = f"{labels[int(i)]}: {fmt(v[i])}" if labels is not None else fmt(v[i])
        out.append(f'<circle class="{cls}" cx="{frame.x(v[i]):.2f}" cy="{frame.y(jitter):.2f}" '
                   f'r="3.5"><title>{attr(tip)}</title></circle>')
    out.append("</svg>")
    return "\n".join(out)


def sparkline(values: Sequence[float], *, titles: Sequence[str] | None = None,
              width: int = 96, height: int = 22) -> str:
    """A small inline trend line (one point per run, oldest first); the last point is marked.

    Only the last point is a circle (``titles[-1]`` its tooltip): the whole series is in the
    tooltip of the plot, which keeps a table of 1529 rows x 60 runs small.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"Expected `values` of shape (N,), got {v.shape}")
    if titles is not None and len(titles) != v.size:
        raise ValueError(f"Expected {v.size} `titles`, got {len(titles)}")
    lo, hi = _limits(v)
    if hi == lo:
        lo, hi = lo - 1.0, hi + 1.0
    n = max(v.size - 1, 1)
    pad = 3.0

    def px(i: int) -> float:
        return pad + i / n * (width - 2 * pad) if v.size > 1 else width / 2

    def py(y: float) -> float:
        return height - pad - (y - lo) / (hi - lo) * (height - 2 * pad)

    text = ", ".join(fmt(x) for x in v)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" class="sparkline" width="{width}" '
           f'height="{height}" viewBox="0 0 {width} {height}" role="img">'
           f"<title>{attr(text)}</title>"]     # the title is the accessible name too
    pts = [f"{px(i):.2f},{py(y):.2f}" for i, y in enumerate(v) if math.isfinite(y)]
    if len(pts) > 1:
        out.append(f'<polyline fill="none" points="{" ".join(pts)}"/>')
    finite = [i for i, y in enumerate(v) if math.isfinite(y)]
    if len(pts) == 1 or (finite and finite[-1] == v.size - 1):
        i = finite[-1]
        tip = titles[i] if titles is not None else fmt(v[i])
        cls = "last" if i == v.size - 1 else "run"
        out.append(f'<circle class="{cls}" cx="{px(i):.2f}" cy="{py(v[i]):.2f}" r="2">'
                   f'<title>{attr(tip)}</title></circle>')
    out.append("</svg>")
    return "".join(out)


def table(
    headers: Sequence[str],
    rows: Sequence[Sequence[Any]],
    *,
    css_class: str = "",
    sort_keys: Sequence[str | None] | None = None,
    sort_values: Sequence[Sequence[Any]] | None = None,
    align: Sequence[str] | None = None,
    row_classes: Sequence[str] | None = None,
    titles: Sequence[str | None] | None = None,
) -> str:
    """An HTML table; cells are HTML strings already (escape text with :func:`attr`).

    Parameters
    ----------
    headers : C column titles (text, escaped here)
    rows : R rows of C cells (HTML)
    sort_keys : optional C of ``"number"``, ``"text"`` or None: which columns the shipped
        script may sort (headers become buttons; the table reads the same without JS)
    sort_values : optional R rows of C values written as ``data-value`` for sorting (numbers
        as ``repr`` floats; None sorts last)
    align : optional C of ``"left"`` / ``"right"``
    titles : optional C of header tooltips (text, escaped here) or None
    """
    c = len(headers)
    for name, seq in (("sort_keys", sort_keys), ("align", align), ("titles", titles)):
        if seq is not None and len(seq) != c:
            raise ValueError(f"Expected {c} `{name}` (one per header), got {len(seq)}")
    if any(len(r) != c for r in rows):
        raise ValueError(f"Expected every row of `rows` to have {c} cells")
    if sort_values is not None and (len(sort_values) != len(rows)
                                    or any(len(r) != c for r in sort_values)):
        raise ValueError(f"Expected `sort_values` of shape ({len(rows)}, {c})")
    if align is not None and not set(align) <= _ALIGN:
        raise ValueError(f"Expected `align` values in {sorted(_ALIGN)}, got {sorted(set(align))}")
    cls = f' class="{attr(css_class)}"' if css_class else ""
    out = [f"<table{cls}>", "<thead><tr>"]
    for j, h in enumerate(headers):
        kind = sort_keys[j] if sort_keys is not None else None
        a = f' class="{align[j]}"' if align is not None else ""
        if titles is not None and titles[j]:
            a += f' title="{attr(titles[j])}"'
        if kind:
            out.append(f'<th{a} data-sort="{attr(kind)}" aria-sort="none">'
                       f'<button type="button">{attr(h)}</button></th>')
        else:
            out.append(f"<th{a}>{attr(h)}</th>")
    out.append("</tr></thead>")
    out.append("<tbody>")
    for i, r in enumerate(rows):
        rc = f' class="{attr(row_classes[i])}"' if row_classes and row_classes[i] else ""
        cells = []
        for j, cell in enumerate(r):
            a = f' class="{align[j]}"' if align is not None else ""
            dv = ""
            if sort_values is not None:
                val = sort_values[i][j]
                if val is not None and not (isinstance(val, float) and not math.isfinite(val)):
                    dv = f' data-value="{attr(repr(float(val)) if _is_num(val) else val)}"'
            cells.append(f"<td{a}{dv}>{cell}</td>")
        out.append(f"<tr{rc}>{''.join(cells)}</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def page(
    title: str,
    body: str,
    *,
    assets: str = "assets/",
    nav: Mapping[str, str] | None = None,
) -> str:
    """A complete page: doctype, UTF-8, the shipped stylesheet and script, an empty favicon
    (so no request fails), a header with ``nav`` links (label -> href) and ``body`` (HTML)."""
    links = ""
    if nav:
        links = "<nav>" + " ".join(
            f'<a href="{attr(href)}">{attr(label)}</a>' for label, href in nav.items()
        ) + "</nav>"
    return (
        "<!DOCTYPE html>\n"
        '<html xmlns="http://www.w3.org/1999/xhtml" lang="en">\n<head>\n'
        '<meta charset="utf-8"/>\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1"/>\n'
        f"<title>{attr(title)}</title>\n"
        '<link rel="icon" href="data:,"/>\n'
        f'<link rel="stylesheet" href="{attr(assets)}dashboard.css"/>\n'
        f'<script src="{attr(assets)}dashboard.js" defer="defer"></script>\n'
        "</head>\n<body>\n"
        f"<header>{links}<h1>{attr(title)}</h1></header>\n<main>\n{body}\n</main>\n"
        "</body>\n</html>\n"
    )
