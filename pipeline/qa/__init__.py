"""Quality checks of a run, numpy only: the checks (:mod:`~pipeline.qa.checks`, one small class
per check) and the records the qa stage writes (:mod:`~pipeline.qa.report`)."""

from pipeline.qa.checks import (
    CHECKS,
    Check,
    CheckContext,
    Finding,
    QaParams,
    robust_z,
    run_checks,
)
from pipeline.qa.report import flags_document, summary_document, take_row

__all__ = [
    "CHECKS",
    "Check",
    "CheckContext",
    "Finding",
    "QaParams",
    "flags_document",
    "robust_z",
    "run_checks",
    "summary_document",
    "take_row",
]
