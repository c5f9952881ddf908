"""Typed pipeline failures.

A user reading a run summary should know which file to open and why, so every error carries
the file (and, for manifests, the key path) it is about.
"""

from __future__ import annotations

import reprlib
from pathlib import Path

__all__ = ["InputError", "ManifestError", "PipelineError", "StageError", "UnsafePathError", "WaitingForInput",
           "key_part", "shorten"]

MAX_REASON = 2000   # characters of a reason kept in a message (the rest is cut, and counted)
_REPR = reprlib.Repr()   # how much of an offending value a message shows
_REPR.maxstring = _REPR.maxother = 60
_REPR.maxlong = 40
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 6
_REPR.maxlevel = 3


def shorten(value: object) -> str:
    """``repr(value)`` bounded: long strings, lists, mappings and numbers are cut (:mod:`reprlib`).

    Every message that quotes a value from a file goes through this, so a 5000-character id or
    an expanded YAML anchor gives a message of a line, not of megabytes (and costs no more).
    """
    shown = _REPR.repr(value)
    if isinstance(value, str) and len(value) > _REPR.maxstring:
        shown += f" ({len(value)} characters)"
    return shown


def key_part(key: object) -> str:
    """A mapping key as a key path shows it (``stage_parameters.rig.k``): itself, or shortened
    (:func:`shorten`) when it is long."""
    text = str(key)
    return text if len(text) <= _REPR.maxstring else shorten(key)


def _bounded(reason: str) -> str:
    if len(reason) <= MAX_REASON:
        return reason
    return f"{reason[:MAX_REASON]}... ({len(reason) - MAX_REASON} more characters)"


class PipelineError(Exception):
    """Base of every error the pipeline raises on purpose."""

    file: str | None = None

    def to_dict(self) -> dict:
        return {"type": type(self).__name__, "message": str(self), "file": self.file}


class ManifestError(PipelineError):
    """A manifest does not validate: names the file, the key path and what was expected."""

    def __init__(self, file: str | Path, key_path: str, reason: str):
        self.file = str(file)
        self.key_path = key_path
        self.reason = _bounded(reason)
        where = f" at {key_path}" if key_path else ""
        super().__init__(f"{self.file}{where}: {self.reason}")


class InputError(PipelineError):
    """An input file (C3D, WAV, mesh) cannot be used: names the take, the file and the cause."""

    def __init__(self, file: str | Path, reason: str, *, take: str | None = None):
        self.file = str(file)
        self.take = take
        self.reason = reason
        prefix = f"take {take}: " if take else ""
        super().__init__(f"{prefix}{self.file}: {reason}")


class StageError(PipelineError):
    """A stage failed on an item for a reason that is not a bad input."""

    def __init__(self, stage: str, item: str, reason: str, *, file: str | Path | None = None):
        self.stage = stage
        self.item = item
        self.reason = reason
        self.file = None if file is None else str(file)
        super().__init__(f"{item}: {reason}")


class WaitingForInput(PipelineError):
    """An item waits for a person to give something in a manifest: not a failure of the data or
    the code (the engine's status ``held``, its dependents ``upstream-held``).

    The stage found that it cannot decide alone (an audio offset it does not trust, when the corpus
    asks for ``on_uncertain_sync: manual``). ``needs`` names the manifest field to set (in the
    item's cache key, so the item runs again once it is set); ``details`` is what a person needs
    to decide (for a sync: the estimate, its confidence and threshold, the candidate offsets).
    """

    def __init__(self, file: str | Path, reason: str, *, needs: str, take: str | None = None,
                 details: dict | None = None):
        self.file = str(file)
        self.take = take
        self.reason = reason
        self.needs = needs
        self.details = dict(details or {})
        prefix = f"take {take}: " if take else ""
        super().__init__(f"{prefix}{self.file}: {reason}")

    def to_dict(self) -> dict:
        return {**super().to_dict(), "take": self.take, "needs": self.needs, "details": self.details}


class UnsafePathError(PipelineError):
    """A path built from manifest data would leave the folder it belongs under (``..``, an
    absolute part, a link out of it): refused before anything is written there."""

    def __init__(self, root: str | Path, reason: str):
        self.file = str(root)
        self.reason = reason
        super().__init__(f"{self.file}: {reason}")
