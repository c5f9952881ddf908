"""The project's CSV tables: the displacement table (the paper's Table 2) and reviewers' ratings.

This is the only module that writes or parses them.

Displacement table
------------------

Layout: a header ``feature_point,0,1,...,F-1`` (frame numbers in order), then one row per feature
point, its name and its ``F`` displacement magnitudes (non-negative, character units). The stats
stage also writes, after the name, a ``marker`` column: the label of the marker driving the feature
point, exactly as the lab spells it (quoted as CSV quotes it when it holds a comma or a quote). Values are
written as the shortest repr that round-trips (``repr(float(v))``), so reading gives back the
exact ``(K, F)`` float64 table, and the same table always gives the same bytes.

Writers: the stats stage (``<character>/stats/<S>.displacement.csv``). Readers: the take page and
``python -m pipeline stats TABLE.csv``, which may be given a table made by hand or by a
spreadsheet, so the reader is tolerant of blank lines, spaces around cells, a UTF-8 byte-order
mark and quoted cells, and strict about everything else: every error is an
:class:`~pipeline.errors.InputError` naming the file, the line and the cause.

Shapes: ``table (K, F)`` float64, ``feature_names`` K str.

Blend weights
-------------
A header ``frame,time_s,<shape>,...`` (the shapes' exported names), then one row per frame: the
weights stage's ``<character>/blendshapes/<S>.weights.csv`` (:func:`write_weights_csv`).

Ratings
-------
A header ``rater,character,score`` (an optional ``sentence`` column may follow), then one row per
rating, the score an integer 1..5 (Very bad .. Very good): the input of
``python -m pipeline mos RATINGS.csv``, read by :func:`read_ratings`.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.formats.artifacts import atomic_path

__all__ = ["Ratings", "format_table", "parse_table", "read_ratings", "read_table", "write_table"]

_HEADER = "feature_point"
_MARKER = "marker"
_RATING_HEADER = ("rater", "character", "score")


def format_table(table: np.ndarray, feature_names: Sequence[str], markers: Sequence[str] | None = None) -> str:
    """The table as CSV text: header ``feature_point,0,1,...``; values in shortest round-trip repr.

    Parameters
    ----------
    table : (K, F) array_like
    feature_names : sequence of K str, without commas or newlines
    markers : sequence of K str, optional
        Each feature point's driving marker label, written as a ``marker`` column after the name.

    Raises
    ------
    ValueError
        ``table`` not 2-D, a name count that is not K, or a name with a comma or newline.

    Examples
    --------
    >>> format_table(np.array([[0.0, 0.5]]), ["lip"])
    'feature_point,0,1\\nlip,0.0,0.5\\n'
    """
    t = np.asarray(table, dtype=np.float64)
    if t.ndim != 2 or len(feature_names) != t.shape[0]:
        raise ValueError(f"Expected `table` (K, F) and K `feature_names`, got {t.shape}")
    if markers is not None and len(markers) != t.shape[0]:
        raise ValueError(f"Expected {t.shape[0]} `markers`, got {len(markers)}")
    extra = [_MARKER] if markers is not None else []
    lines = [",".join([_HEADER, *extra, *(str(f) for f in range(t.shape[1]))])]
    for i, (name, row) in enumerate(zip(feature_names, t, strict=True)):
        if "," in str(name) or "\n" in str(name):
            raise ValueError(f"Expected feature names without commas or newlines, got {name!r}")
        label = [_quoted(str(markers[i]))] if markers is not None else []
        lines.append(",".join([str(name), *label, *(repr(float(v)) for v in row)]))
    return "\n".join(lines) + "\n"


def _quoted(cell: str) -> str:
    """A CSV cell as the csv module reads it back: quoted when it holds a comma, quote, newline
    or surrounding space."""
    if "\n" in cell or "\r" in cell:
        raise ValueError(f"Expected a marker label without newlines, got {cell!r}")
    if any(c in cell for c in ',"') or cell != cell.strip():
        return '"' + cell.replace('"', '""') + '"'
    return cell


def write_table(path: str | Path, table: np.ndarray, feature_names: Sequence[str],
                markers: Sequence[str] | None = None) -> Path:
    """Write :func:`format_table` of the table to ``path`` (atomically); returns ``path``."""
    path = Path(path)
    text = format_table(table, feature_names, markers)
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path


def write_weights_csv(path: str | Path, weights: np.ndarray, names: Sequence[str], *, fps: float) -> Path:
    """Write a sentence's blend weights: columns ``frame``, ``time_s``, then one per shape (its
    exported name), one row per frame; numbers with 9 significant digits. Returns ``path``."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != len(names):
        raise ValueError(f"`weights` must have shape (F, {len(names)}), got {w.shape}")
    lines = [",".join(["frame", "time_s", *(_quoted(str(n)) for n in names)])]
    lines += [",".join([str(f), f"{f / fps:.6f}", *(f"{x:.9g}" for x in row)]) for f, row in enumerate(w)]
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path


def read_table(path: str | Path) -> tuple[list[str], np.ndarray]:
    """Read a displacement table CSV: ``(feature_names, table (K, F) float64)``.

    Raises
    ------
    InputError
        Unreadable file; missing or wrong header; ragged row; empty, duplicate name;
        non-numeric, non-finite or negative value; no data row. The message names the line.
    """
    path = Path(path)
    return parse_table(_read_text(path), file=path)


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise InputError(path, f"not UTF-8 text: {exc}") from exc


def parse_table(text: str, *, file: str | Path = "<table>") -> tuple[list[str], np.ndarray]:
    """:func:`read_table` of CSV text; errors name ``file``. A ``marker`` column is skipped."""
    rows = _rows(text)
    if not rows:
        raise InputError(file, "line 1: empty file, expected a header 'feature_point,0,1,...'")
    line, header = rows[0]
    if len(header) > 1 and header[1] == _MARKER:
        rows = [(n, [row[0], *row[2:]]) for n, row in rows]
        line, header = rows[0]
    _check_header(header, line, file)
    names: list[str] = []
    values: list[list[float]] = []
    for line, row in rows[1:]:
        if len(row) != len(header):
            raise InputError(file, f"line {line}: {len(row)} fields, expected {len(header)} (the header's)")
        name = row[0]
        if not name:
            raise InputError(file, f"line {line}: empty feature point name")
        if name in names:
            raise InputError(file, f"line {line}: feature point {name!r} appears twice")
        values.append([_value(cell, line, frame, name, file) for frame, cell in enumerate(row[1:])])
        names.append(name)
    if not names:
        raise InputError(file, f"line {rows[0][0]}: header only, no feature point rows")
    return names, np.asarray(values, dtype=np.float64).reshape(len(names), len(header) - 1)


def _rows(text: str) -> list[tuple[int, list[str]]]:
    """Non-blank CSV rows, cells stripped, with their 1-based line numbers."""
    rows = []
    reader = csv.reader(text.splitlines())
    for row in reader:
        if any(cell.strip() for cell in row):
            rows.append((reader.line_num, [cell.strip() for cell in row]))
    return rows


def _check_header(header: list[str], line: int, file: str | Path) -> None:
    if header[0] != _HEADER or len(header) < 2:
        raise InputError(file, f"line {line}: expected a header 'feature_point,0,1,...', got {','.join(header)!r}")
    if header[1:] != [str(i) for i in range(len(header) - 1)]:
        raise InputError(file, f"line {line}: expected frame numbers 0..{len(header) - 2} in order after "
                         f"'feature_point', got {','.join(header[1:])!r}")


def _value(cell: str, line: int, frame: int, name: str, file: str | Path) -> float:
    where = f"line {line}: frame {frame} of {name!r}"
    try:
        v = float(cell)
    except ValueError:
        raise InputError(file, f"{where}: {cell!r} is not a number") from None
    if not math.isfinite(v):
        raise InputError(file, f"{where}: {cell!r} is not finite")
    if v < 0:
        raise InputError(file, f"{where}: {cell} is negative, a displacement magnitude is >= 0")
    return v


@dataclass(frozen=True)
class Ratings:
    """The N ratings of a ratings CSV, in file order (``sentences`` empty without that column)."""

    raters: tuple[str, ...]
    characters: tuple[str, ...]
    scores: tuple[int, ...]
    sentences: tuple[str, ...] = ()


def read_ratings(path: str | Path) -> Ratings:
    """Read a ratings CSV (see the module docstring).

    Raises
    ------
    InputError
        Missing or wrong header, ragged row, empty field, score not an integer in 1..5, or no
        rating. The message names the line.
    """
    path = Path(path)
    rows = _rows(_read_text(path))
    if not rows:
        raise InputError(path, "line 1: empty file, expected a header 'rater,character,score'")
    line, header = rows[0]
    has_sentence = tuple(header) == (*_RATING_HEADER, "sentence")
    if tuple(header) != _RATING_HEADER and not has_sentence:
        raise InputError(path, f"line {line}: expected a header 'rater,character,score' (optionally "
                         f"',sentence'), got {','.join(header)!r}")
    columns: list[list[str]] = [[] for _ in header]
    scores = []
    for line, row in rows[1:]:
        if len(row) != len(header):
            raise InputError(path, f"line {line}: {len(row)} fields, expected {len(header)} (the header's)")
        for column, cell in zip(header, row, strict=True):
            if not cell:
                raise InputError(path, f"line {line}: empty {column!r}")
        scores.append(_score(row[2], line, path))
        for values, cell in zip(columns, row, strict=True):
            values.append(cell)
    if not scores:
        raise InputError(path, f"line {rows[0][0]}: header only, no ratings")
    return Ratings(raters=tuple(columns[0]), characters=tuple(columns[1]), scores=tuple(scores),
                   sentences=tuple(columns[3]) if has_sentence else ())


def _score(cell: str, line: int, file: Path) -> int:
    try:
        score = float(cell)
    except ValueError:
        raise InputError(file, f"line {line}: score {cell!r} is not a number") from None
    if score not in (1, 2, 3, 4, 5):
        raise InputError(file, f"line {line}: score {cell!r} is not an integer in 1..5")
    return int(score)
