"""Mean opinion score (eq. 5 of the lab paper) from reviewers' ratings on the 1-5 scale."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["mean_opinion_score"]


def mean_opinion_score(scores: Sequence[int], groups: Sequence[str] | None = None) -> dict[str, Any]:
    """MOS (eq. 5 of the paper): the mean rating on the 1-5 scale, overall and per group.

    ``sum_w count(w) * w / J`` over the levels w = 1..5 with J ratings is the mean of the ratings.
    The overall MOS is the mean over all ratings (with equal numbers per character, as in the
    paper's Table 5, it equals the mean of the per-character MOS).

    Parameters
    ----------
    scores : sequence of N int in 1..5
    groups : sequence of N str, optional (e.g. the character of each rating)

    Returns
    -------
    dict with ``mos``, ``n_ratings`` and, given ``groups``, ``per_group`` (group -> MOS, sorted).

    Examples
    --------
    >>> mean_opinion_score([5, 4, 3, 4], ["a", "a", "b", "b"])
    {'mos': 4.0, 'n_ratings': 4, 'per_group': {'a': 4.5, 'b': 3.5}}
    """
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1 or s.size == 0:
        raise ValueError(f"Expected a non-empty 1-D `scores`, got shape {s.shape}")
    if np.any((s < 1) | (s > 5) | (s != np.round(s))):
        raise ValueError("Expected `scores` to be integers in 1..5")
    out: dict[str, Any] = {"mos": float(s.mean()), "n_ratings": int(s.size)}
    if groups is not None:
        if len(groups) != s.size:
            raise ValueError(f"Expected {s.size} `groups`, got {len(groups)}")
        g = np.asarray(list(groups), dtype=object)
        out["per_group"] = {str(k): float(s[g == k].mean()) for k in sorted(set(groups))}
    return out
