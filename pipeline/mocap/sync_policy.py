"""What follows from an uncertain sync: the corpus's ``on_uncertain_sync`` applied to one take.

:func:`pipeline.mocap.alignment.align_take` puts :data:`~pipeline.mocap.alignment.SYNC_UNCERTAIN`
in ``Alignment.flags`` when the data-correlation offset's calibrated confidence is below
``AlignParams.sync_threshold`` (a manual offset or a sync channel is never uncertain). The corpus
decides what happens then, with ``AlignParams.on_uncertain_sync``:

- ``flag``: the clips are cut with the estimate; the take carries the flag to QA (the
  ``sync_uncertain`` finding) and the dashboard;
- ``fail``: the take fails with an error naming its WAV, the confidence, the threshold, the best
  candidate offsets and what to do (give ``offset_ms`` in the take's manifest entry);
- ``manual``: the take is held for a person: no clips, reported as waiting for a manual offset with
  the estimate and the candidates, until its manifest entry gives ``offset_ms`` (a manual offset
  always wins and is never uncertain).

:func:`sync_verdict` says which (``cut``, ``fail`` or ``hold``) and carries what a person needs to
decide. The candidates are ``details["sync"]["candidates"]`` (``[{"offset_ms", "score"}, ...]``,
best first) where ``align_take`` gives them, else the estimate alone.

Sign convention: ``offset_ms`` is positive when the audio starts later than the motion; an event at
C3D time ``t_c`` is at audio time ``t_a = (t_c - offset_ms/1000) * (1 + drift_ppm*1e-6)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from pipeline.mocap.alignment import SYNC_UNCERTAIN, Alignment, AlignParams

__all__ = ["ACTIONS", "CUT", "FAIL", "HOLD", "Candidate", "SyncVerdict", "sync_verdict"]

CUT, FAIL, HOLD = "cut", "fail", "hold"
# on_uncertain_sync -> what becomes of an uncertain take (a certain one is always cut)
ACTIONS: Mapping[str, str] = {"flag": CUT, "fail": FAIL, "manual": HOLD}
_MAX_CANDIDATES = 5


@dataclass(frozen=True)
class Candidate:
    """One candidate audio offset (ms, positive: the audio starts later) and its score."""

    offset_ms: float
    score: float | None = None

    def text(self) -> str:
        score = "" if self.score is None else f" (score {self.score:.2f})"
        return f"{self.offset_ms:+.1f} ms{score}"


@dataclass(frozen=True)
class SyncVerdict:
    """What the policy makes of one take's alignment, and what a person needs to decide."""

    action: str                          # CUT, FAIL or HOLD
    uncertain: bool
    policy: str                          # the on_uncertain_sync in force
    method: str
    offset_ms: float                     # the estimate
    confidence: float
    threshold: float
    candidates: tuple[Candidate, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "action": self.action, "uncertain": self.uncertain, "policy": self.policy,
            "method": self.method, "offset_ms": round(self.offset_ms, 4),
            "confidence": round(self.confidence, 4), "threshold": self.threshold,
            "candidates": [{"offset_ms": round(c.offset_ms, 4), "score": c.score} for c in self.candidates],
        }

    def record_fields(self) -> dict[str, Any]:
        """What ``alignment.json`` says of the verdict: the threshold the confidence was judged
        against, whether the take is uncertain, and the policy in force."""
        return {"sync_threshold": self.threshold, "sync_uncertain": self.uncertain,
                "on_uncertain_sync": self.policy}

    def explain(self) -> str:
        """Why the offset is not trusted, with the numbers: one line."""
        head = (f"the audio offset is uncertain: sync confidence {self.confidence:.3f} is below the "
                f"threshold {self.threshold:g} (align.sync_threshold); estimate {self.offset_ms:+.1f} ms")
        if len(self.candidates) == 1 and self.candidates[0].offset_ms == self.offset_ms:
            return f"{head} (no runner-up candidates recorded)"
        return f"{head}; best candidate offsets {', '.join(c.text() for c in self.candidates)}"

    def reason(self) -> str:
        """The whole message of a failed or held take: why, and what to do."""
        todo = ("give the right offset as offset_ms in this take's entry of the corpus manifest (ms, "
                "positive when the audio starts later than the motion: a WAV that started 100 ms after "
                "the capture is offset_ms: 100)")
        if self.action == HOLD:
            return f"waits for a manual audio offset: {self.explain()}; {todo}, and the take proceeds on the next run"
        return (f"{self.explain()}; {todo} (or set stage_parameters.align.on_uncertain_sync: flag to cut "
                "the clips with the estimate and flag the take)")


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return float(value)


def _candidates(sync: Mapping[str, Any], alignment: Alignment) -> tuple[Candidate, ...]:
    found = []
    for c in sync.get("candidates") or ():
        offset = _number(c.get("offset_ms")) if isinstance(c, Mapping) else None
        if offset is not None:
            found.append(Candidate(offset, _number(c.get("score"))))
    if not found:
        found = [Candidate(alignment.offset_ms, _number(alignment.confidence))]
    return tuple(found[:_MAX_CANDIDATES])


def sync_verdict(alignment: Alignment, params: AlignParams) -> SyncVerdict:
    """The policy's verdict on one aligned take.

    Parameters
    ----------
    alignment : Alignment
        :func:`~pipeline.mocap.alignment.align_take`'s; its ``flags`` say whether the take is
        uncertain, its ``details["sync"]`` (optional) the confidence, threshold and candidates.
    params : AlignParams
        ``on_uncertain_sync`` and ``sync_threshold`` (used where ``details["sync"]`` has none).

    Returns
    -------
    SyncVerdict
        ``action`` CUT for a take that is not uncertain, else the policy's.

    Examples
    --------
    >>> a = Alignment(offset_ms=120.0, drift_ppm=0.0, confidence=0.3, method="xcorr", segments=(),
    ...               flags=("sync_uncertain",))
    >>> v = sync_verdict(a, AlignParams(on_uncertain_sync="fail"))
    >>> v.action, v.threshold, v.candidates[0].text()
    ('fail', 0.5, '+120.0 ms (score 0.30)')
    """
    sync = alignment.details.get("sync") if isinstance(alignment.details, Mapping) else None
    sync = sync if isinstance(sync, Mapping) else {}
    uncertain = SYNC_UNCERTAIN in alignment.flags
    confidence = _number(sync.get("confidence"))
    threshold = _number(sync.get("threshold"))
    return SyncVerdict(
        action=ACTIONS[params.on_uncertain_sync] if uncertain else CUT,
        uncertain=uncertain, policy=params.on_uncertain_sync, method=alignment.method,
        offset_ms=float(alignment.offset_ms),
        confidence=float(alignment.confidence) if confidence is None else confidence,
        threshold=params.sync_threshold if threshold is None else threshold,
        candidates=_candidates(sync, alignment),
    )
