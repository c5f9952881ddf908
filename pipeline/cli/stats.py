"""Functions behind ``python -m pipeline stats TABLE.csv`` and ``python -m pipeline mos R.csv``.

- A displacement table CSV has a header ``feature_point,0,1,2,...`` (frame numbers 0..F-1 in
  order), then one row per feature point: its name and one non-negative displacement per frame
  (the layout of ``displacement.csv`` written by the stats stage and of the paper's Table 2).
- A ratings CSV has a header ``rater,character,score`` (an optional ``sentence`` column may
  follow) and one row per rating, score an integer 1..5 (Very bad .. Very good).

Malformed files raise :class:`pipeline.errors.InputError` naming the file, the line and the cause.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError
from stages.stats import mean_opinion_score, table_stats

__all__ = ["format_mos", "format_stats", "mos_from_csv", "read_table_csv", "stats_from_csv"]

_RATING_HEADER = ("rater", "character", "score")


def _read_rows(path: Path) -> list[tuple[int, list[str]]]:
    """Non-blank CSV rows with their 1-based line numbers."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise InputError(path, f"not UTF-8 text: {exc}") from exc
    rows = []
    reader = csv.reader(text.splitlines())
    for row in reader:
        if any(cell.strip() for cell in row):
            rows.append((reader.line_num, [cell.strip() for cell in row]))
    return rows


def read_table_csv(path: str | Path) -> tuple[list[str], np.ndarray]:
    """Read a displacement table CSV: ``(feature_names, table (K, F))``.

    Raises
    ------
    InputError
        Missing or wrong header, ragged row, non-numeric / non-finite / negative value,
        duplicate feature point name, or no data row.
    """
    path = Path(path)
    rows = _read_rows(path)
    if not rows:
        raise InputError(path, "line 1: empty file, expected a header 'feature_point,0,1,...'")
    line, header = rows[0]
    if header[0] != "feature_point" or len(header) < 2:
        raise InputError(
            path,
            f"line {line}: expected a header 'feature_point,0,1,...', got {','.join(header)!r}",
        )
    expected = [str(i) for i in range(len(header) - 1)]
    if header[1:] != expected:
        raise InputError(
            path, f"line {line}: expected frame numbers 0..{len(header) - 2} in order after "
            f"'feature_point', got {','.join(header[1:])!r}"
        )
    names: list[str] = []
    values: list[list[float]] = []
    for line, row in rows[1:]:
        if len(row) != len(header):
            raise InputError(
                path, f"line {line}: {len(row)} fields, expected {len(header)} (the header's)"
            )
        name = row[0]
        if not name:
            raise InputError(path, f"line {line}: empty feature point name")
        if name in names:
            raise InputError(path, f"line {line}: feature point {name!r} appears twice")
        numbers = []
        for frame, cell in enumerate(row[1:]):
            try:
                v = float(cell)
            except ValueError:
                raise InputError(
                    path, f"line {line}: frame {frame} of {name!r}: {cell!r} is not a number"
                ) from None
            if not math.isfinite(v):
                raise InputError(
                    path, f"line {line}: frame {frame} of {name!r}: {cell!r} is not finite"
                )
            if v < 0:
                raise InputError(
                    path, f"line {line}: frame {frame} of {name!r}: {cell} is negative, "
                    "a displacement magnitude is >= 0"
                )
            numbers.append(v)
        names.append(name)
        values.append(numbers)
    if not names:
        raise InputError(path, f"line {rows[0][0]}: header only, no feature point rows")
    return names, np.asarray(values, dtype=np.float64)


def stats_from_csv(path: str | Path) -> dict[str, Any]:
    """Statistics of a displacement table CSV, the paper's way (sample std of all values).

    Returns
    -------
    dict with ``std``, ``mean``, ``max``, ``n_values``, ``per_feature_point``
    (name -> {"std", "mean", "max"}), plus ``n_feature_points``, ``n_frames`` and ``file``.
    """
    names, table = read_table_csv(path)
    out = table_stats(table, names).to_dict()
    out.update(n_feature_points=len(names), n_frames=int(table.shape[1]), file=str(path))
    return out


def _fmt(v: float | None, digits: int = 6) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def format_stats(d: dict[str, Any]) -> str:
    """Human-readable summary of :func:`stats_from_csv`'s result."""
    lines = [
        f"std (n-1, all values) {_fmt(d['std'])}",
        f"mean                  {_fmt(d['mean'])}",
        f"max                   {_fmt(d['max'])}",
        f"values                {d['n_values']}",
        "",
        f"{'feature point':<20} {'std':>10} {'mean':>10} {'max':>10}",
    ]
    for name, s in d.get("per_feature_point", {}).items():
        lines.append(f"{name:<20} {_fmt(s['std']):>10} {_fmt(s['mean']):>10} {_fmt(s['max']):>10}")
    return "\n".join(lines)


def mos_from_csv(path: str | Path) -> dict[str, Any]:
    """MOS (eq. 5 of the paper) from a ratings CSV.

    Returns
    -------
    dict with ``mos`` (mean of all ratings), ``per_character`` (name -> MOS), ``n_ratings``,
    ``n_raters``, ``counts`` (name -> [n of score 1, ..., n of score 5]) and, when the file has
    a ``sentence`` column, ``per_sentence``.

    Raises
    ------
    InputError
        Missing or wrong header, ragged row, empty field, score not an integer in 1..5, or no
        rating.
    """
    path = Path(path)
    rows = _read_rows(path)
    if not rows:
        raise InputError(path, "line 1: empty file, expected a header 'rater,character,score'")
    line, header = rows[0]
    has_sentence = tuple(header) == (*_RATING_HEADER, "sentence")
    if tuple(header) != _RATING_HEADER and not has_sentence:
        raise InputError(
            path, f"line {line}: expected a header 'rater,character,score' (optionally "
            f"',sentence'), got {','.join(header)!r}"
        )
    raters, characters, sentences, scores = [], [], [], []
    for line, row in rows[1:]:
        if len(row) != len(header):
            raise InputError(
                path, f"line {line}: {len(row)} fields, expected {len(header)} (the header's)"
            )
        for column, cell in zip(header, row, strict=True):
            if not cell:
                raise InputError(path, f"line {line}: empty {column!r}")
        try:
            score = float(row[2])
        except ValueError:
            raise InputError(path, f"line {line}: score {row[2]!r} is not a number") from None
        if score not in (1, 2, 3, 4, 5):
            raise InputError(path, f"line {line}: score {row[2]!r} is not an integer in 1..5")
        raters.append(row[0])
        characters.append(row[1])
        scores.append(int(score))
        if has_sentence:
            sentences.append(row[3])
    if not scores:
        raise InputError(path, f"line {rows[0][0]}: header only, no ratings")
    by_character = mean_opinion_score(scores, characters)
    out: dict[str, Any] = {
        "mos": by_character["mos"],
        "per_character": by_character["per_group"],
        "n_ratings": by_character["n_ratings"],
        "n_raters": len(set(raters)),
        "counts": {
            c: [sum(1 for ch, s in zip(characters, scores, strict=True) if ch == c and s == w)
                for w in range(1, 6)]
            for c in by_character["per_group"]
        },
    }
    if has_sentence:
        out["per_sentence"] = mean_opinion_score(scores, sentences)["per_group"]
    return out


def format_mos(d: dict[str, Any]) -> str:
    """Human-readable summary of :func:`mos_from_csv`'s result."""
    lines = [
        f"MOS {d['mos']:.3f} from {d['n_ratings']} ratings",
        "",
        f"{'character':<16} {'MOS':>6}  counts 1..5",
    ]
    for name, mos in d["per_character"].items():
        counts = " ".join(f"{c:>3}" for c in d.get("counts", {}).get(name, []))
        lines.append(f"{name:<16} {mos:>6.3f}  {counts}")
    return "\n".join(lines)
