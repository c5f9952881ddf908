"""Functions behind ``python -m pipeline stats TABLE.csv`` and ``python -m pipeline mos R.csv``.

- A displacement table CSV has a header ``feature_point,0,1,2,...`` (frame numbers 0..F-1 in
  order), then one row per feature point: its name and one non-negative displacement per frame
  (the layout of ``displacement.csv`` written by the stats stage and of the paper's Table 2; read
  by :func:`pipeline.formats.table.read_table`).
- A ratings CSV has a header ``rater,character,score`` (an optional ``sentence`` column may
  follow) and one row per rating, score an integer 1..5 (Very bad .. Very good) (read by
  :func:`pipeline.formats.table.read_ratings`).

Malformed files raise :class:`pipeline.errors.InputError` naming the file, the line and the cause.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.formats.table import read_ratings, read_table
from pipeline.statistics import mean_opinion_score, table_stats

__all__ = ["format_mos", "format_stats", "mos_from_csv", "stats_from_csv"]


def stats_from_csv(path: str | Path) -> dict[str, Any]:
    """Statistics of a displacement table CSV, the paper's way (sample std of all values).

    Returns
    -------
    dict with ``std``, ``mean``, ``max``, ``n_values``, ``per_feature_point``
    (name -> {"std", "mean", "max"}), plus ``n_feature_points``, ``n_frames`` and ``file``.
    """
    names, table = read_table(path)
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
    ratings = read_ratings(path)
    characters, scores = ratings.characters, ratings.scores
    by_character = mean_opinion_score(scores, characters)
    out: dict[str, Any] = {
        "mos": by_character["mos"],
        "per_character": by_character["per_group"],
        "n_ratings": by_character["n_ratings"],
        "n_raters": len(set(ratings.raters)),
        "counts": {
            c: [sum(1 for ch, s in zip(characters, scores, strict=True) if ch == c and s == w)
                for w in range(1, 6)]
            for c in by_character["per_group"]
        },
    }
    if ratings.sentences:
        out["per_sentence"] = mean_opinion_score(scores, ratings.sentences)["per_group"]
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
