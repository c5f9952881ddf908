"""Per-sample status codes of a cleaned take: ``status (F, M) uint8``, one code per marker sample.

The codes are stored in ``clean.npz`` and in the cleaned C3D's ``PROVENANCE`` parameters, so
their values never change: 0 measured, 1-3 filled (spline, PCA from donor markers, rigid from
the head), 4-5 repaired, 255 still missing.
"""

from __future__ import annotations

import enum

__all__ = ["FILLED", "Status"]


class Status(enum.IntEnum):
    """What happened to one marker sample."""

    MEASURED = 0
    FILLED_SPLINE = 1
    FILLED_PCA = 2
    FILLED_RIGID = 3
    REPAIRED_SPIKE = 4
    REPAIRED_SWAP = 5
    MISSING = 255

    @property
    def label(self) -> str:
        """The name used in reports: ``filled_spline``."""
        return self.name.lower()


FILLED = (Status.FILLED_SPLINE, Status.FILLED_PCA, Status.FILLED_RIGID)   # codes that count as filled
