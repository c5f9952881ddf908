"""Ingest's marker matching: a capture's markers into the marker set's order, as a ``RawTake``.

Works in ``markers (F, M, 3)`` float64 millimetres (NaN where missing), ``valid (F, M)`` bool,
``analogs (A, N)`` and ``audio (S,) or (S, C)`` float32. File reading lives in
:mod:`pipeline.formats.c3d` and :mod:`pipeline.formats.wav`; their ``C3DData`` and ``WavData``
are what :func:`ingest_take` takes (any object with the same attributes will do: see
:class:`Capture` and :class:`Audio`; their optional ``timecode_s`` and ``timecode_notes`` become
the take's ``c3d_timecode_s``, ``wav_timecode_s`` and ``timecode_notes``). A file label matches a
marker-set label when it is spelt the same (after the stage's ``label_map`` renamed it), else when
their normalised forms (:func:`pipeline.mocap.markerset.normalise_label`) are equal and no other
file label shares that form. Labels are never changed: the take keeps the marker set's labels and
each marker's spelling in the file (``RawTake.file_labels``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from pipeline.artifacts import RawTake
from pipeline.errors import InputError
from pipeline.mocap.markerset import nearest_labels, normalise_label
from pipeline.params import StageParams, param

__all__ = [
    "Audio", "Capture", "IngestParams", "MarkerMatch", "candidate_columns", "capture_take", "ingest_take",
    "match_markers", "resolve_labels",
]


@dataclass(frozen=True)
class IngestParams(StageParams):
    """Parameters of the ``ingest`` stage: label matching, and how the C3D is read."""

    allow_extra_markers: bool = param(
        False, help="true: markers the marker set does not name are dropped, not an error")
    label_map: dict[str, str] = param(
        {}, help="file label -> marker-set label (a key matches a file label exactly, else by normalised form)")
    isolate: bool = param(
        True, help="read the C3D in a child process: an ezc3d crash fails this take only, and a file only "
                   "ezc3d's lenient mode reads is read that way (false: neither)")
    timeout_s: float = param(120.0, help="the child process is given up after this long", above=0.0)


class Capture(Protocol):
    """What :func:`ingest_take` reads of a C3D (``pipeline.formats.c3d.C3DData``)."""

    @property
    def markers(self) -> np.ndarray: ...          # (F, M, 3) mm, NaN where missing
    @property
    def valid(self) -> np.ndarray: ...            # (F, M) bool
    @property
    def labels(self) -> Sequence[str]: ...        # normalised
    @property
    def original_labels(self) -> Sequence[str]: ...
    @property
    def rate(self) -> float: ...
    @property
    def first_frame(self) -> int: ...
    @property
    def analogs(self) -> np.ndarray: ...          # (A, N)
    @property
    def analog_labels(self) -> Sequence[str]: ...
    @property
    def analog_rate(self) -> float: ...
    @property
    def warnings(self) -> Sequence[str]: ...


class Audio(Protocol):
    """What :func:`ingest_take` reads of a WAV (``pipeline.formats.wav.WavData``)."""

    @property
    def audio(self) -> np.ndarray: ...            # (S,) or (S, C)
    @property
    def rate(self) -> int: ...


@dataclass(frozen=True)
class MarkerMatch:
    """Where each marker-set label is in the file, and what the matching has to say.

    Attributes
    ----------
    order : (M,) ndarray
        int64, the file column of each marker-set label, in the marker set's order; -1 for an
        optional label the file lacks.
    extra : tuple of str
        file labels (as the file spells them) that the marker set does not name.
    notes : tuple of str
        labels matched by their normalised form only, and optional labels the file lacks.
    """

    order: np.ndarray
    extra: tuple[str, ...]
    notes: tuple[str, ...] = ()


def match_markers(
    file_labels: Sequence[str],
    labels: Sequence[str],
    *,
    label_map: Mapping[str, str] | None = None,
    allow_extra_markers: bool = False,
    optional: Sequence[str] = (),
    source: str | Path = "<c3d>",
    take: str | None = None,
) -> MarkerMatch:
    """Find every marker-set label among a file's labels: exactly, else by normalised form.

    A marker-set label matches the file label spelt the same (after ``label_map`` renamed it);
    failing that, the one file label whose :func:`~pipeline.mocap.markerset.normalise_label` form
    is the same (``actor:Lip Up`` for ``LIP_UP``), noted in ``notes``; two such file labels are an
    error, never a guess.

    Parameters
    ----------
    file_labels : sequence of str
        the file's labels, as it spells them.
    labels : sequence of M str
        the marker set's labels, in order.
    label_map : mapping of str to str, optional
        file label -> marker-set label; a key matches a file label exactly, else by normalised form.
    allow_extra_markers : bool
        when False, a marker in the file that the marker set does not name is an error.
    optional : sequence of str
        marker-set labels a file may lack (the marker set's ``ignore``): their column is -1.
    source, take : for error messages.

    Raises
    ------
    InputError
        naming the marker set's labels the file lacks (with the nearest file labels), the file's
        extra labels, or labels that two file markers both match.
    ValueError
        on an empty or duplicated ``labels``.
    """
    labels = list(labels)
    if not labels or len(set(labels)) != len(labels):
        raise ValueError(f"`labels` must be non-empty and unique, got {labels}")
    spelled = [str(x) for x in file_labels]
    renamed = [_renamed(x, label_map or {}) for x in spelled]
    doubles = sorted({x for x in renamed if renamed.count(x) > 1})
    if doubles:
        raise InputError(source, f"markers {doubles} occur more than once in the file", take=take)
    order, missing, notes = [], [], []
    for label, found in zip(labels, candidate_columns(renamed, labels), strict=True):
        if len(found) > 1:
            raise InputError(source, f"marker {label!r} matches {[spelled[i] for i in found]} of the file "
                                     "equally (by normalised form): rename them with label_map", take=take)
        if found:
            order.append(found[0])
            if renamed[found[0]] != label:
                notes.append(f"file label {spelled[found[0]]!r} taken as {label!r} (same normalised form)")
        elif label in optional:
            order.append(-1)
            notes.append(f"optional marker {label!r} is not in the file: left missing")
        else:
            order.append(-1)
            missing.append(label)
    used = set(order)
    extra = [spelled[i] for i in range(len(spelled)) if i not in used]
    if missing:
        near = {m: nearest_labels(m, extra) for m in missing[:5]}
        hint = "".join(f"; nearest to {m!r}: {', '.join(map(repr, c))}" for m, c in near.items() if c)
        more = f"; the file has {_listing(extra)} the marker set does not name" if extra else ""
        raise InputError(source, f"missing markers {_listing(missing)} of the marker set{hint}{more}", take=take)
    if extra and not allow_extra_markers:
        raise InputError(
            source,
            f"unexpected markers {_listing(extra)} not in the marker set "
            "(list them in markerset.labels, under markerset.ignore to carry them without using them, "
            "or set ingest's allow_extra_markers to drop them)",
            take=take,
        )
    return MarkerMatch(order=np.array(order, dtype=np.int64), extra=tuple(extra), notes=tuple(notes))


def candidate_columns(file_labels: Sequence[str], wanted: Sequence[str]) -> list[list[int]]:
    """The file columns each wanted label may be, by the matching rule: ``[i]`` for the file label
    spelt the same; else the file labels with the same normalised form that no wanted label is
    spelt as and no earlier wanted label took (one: a match; several: ambiguous; none: missing).

    Examples
    --------
    >>> candidate_columns(["root-1", "ROOT-1", "a:X", "b:X"], ["ROOT-1", "Root 1", "X"])
    [[1], [0], [2, 3]]
    """
    exact = {x: i for i, x in enumerate(file_labels)}
    spelt = set(wanted)
    loose: dict[str, list[int]] = {}
    for i, x in enumerate(file_labels):
        if x not in spelt:
            loose.setdefault(normalise_label(x), []).append(i)
    out: list[list[int]] = []
    taken: set[int] = set()
    for label in wanted:
        found = [exact[label]] if label in exact else \
            [i for i in loose.get(normalise_label(label), []) if i not in taken]
        if len(found) == 1:
            taken.add(found[0])
        out.append(found)
    return out


def resolve_labels(
    wanted: Sequence[str],
    file_labels: Sequence[str],
    *,
    source: str | Path = "<c3d>",
    what: str = "label",
    notes: list[str] | None = None,
    missing_ok: bool = False,
) -> tuple[str, ...]:
    """Each wanted label as the file spells it, by ingest's rule (:func:`candidate_columns`).

    A label matched by its normalised form only is noted in ``notes``; with ``missing_ok`` a label
    matching nothing is left out.

    Raises
    ------
    InputError
        naming ``source`` when a label matches several file labels, or none (unless
        ``missing_ok``), with the nearest file labels.

    Examples
    --------
    >>> resolve_labels(["ROOT-1", "root-2"], ["root-1", "root-2", "root-3"])
    ('root-1', 'root-2')
    """
    out = []
    for label, found in zip(wanted, candidate_columns(file_labels, wanted), strict=True):
        if len(found) > 1:
            raise InputError(source, f"{what} {label!r} matches several of the file's labels "
                                     f"{[file_labels[i] for i in found]}: give one as the file spells it")
        if found:
            out.append(file_labels[found[0]])
            if notes is not None and file_labels[found[0]] != label:
                notes.append(f"{what} {label!r} matched the file's {file_labels[found[0]]!r}")
        elif not missing_ok:
            near = nearest_labels(label, file_labels, n=5) or list(file_labels)[:5]
            raise InputError(source, f"{what} {label!r} is not a label of the file; nearest: "
                                     + ", ".join(repr(x) for x in near))
    return tuple(out)


def _renamed(label: str, label_map: Mapping[str, str]) -> str:
    if label in label_map:
        return str(label_map[label])
    norm = normalise_label(label)
    hits = [v for k, v in label_map.items() if normalise_label(k) == norm]
    return str(hits[0]) if len(hits) == 1 else label


def ingest_take(
    c3d: Capture,
    wav: Audio | None,
    *,
    labels: Sequence[str],
    label_map: Mapping[str, str] | None = None,
    allow_extra_markers: bool = False,
    optional: Sequence[str] = (),
    c3d_file: str | Path = "<c3d>",
    wav_file: str | Path = "",
    take: str | None = None,
) -> RawTake:
    """Match the C3D's markers to the marker set and reorder them into its order.

    Parameters
    ----------
    c3d : Capture
        the C3D's content (``pipeline.formats.c3d.C3DData``).
    wav : Audio or None
        the WAV's content (``pipeline.formats.wav.WavData``); None: the take has no audio
        (``audio`` of shape (0,), ``audio_rate`` 0).
    labels : sequence of M str
        the marker set's labels, in order.
    label_map, allow_extra_markers, optional
        as for :func:`match_markers`; dropped extra markers and the matching's notes are listed in
        ``warnings``.
    c3d_file, wav_file : str or Path
        the source files, recorded in the take and named in errors.
    take : str, optional
        the take id, for errors.

    Returns
    -------
    RawTake
        markers and validity in the marker set's order, ``labels`` as given.

    Raises
    ------
    InputError
        as :func:`match_markers`, and when no marker is measured in any frame.
    ValueError
        on an empty or duplicated ``labels``.
    """
    spelled = getattr(c3d, "original_labels", c3d.labels)    # the file's labels exactly
    match = match_markers(spelled, labels, label_map=label_map, allow_extra_markers=allow_extra_markers,
                          optional=optional, source=c3d_file, take=take)
    warnings = [*c3d.warnings, *match.notes]
    if match.extra:
        warnings.append(f"dropped markers not in the marker set: {_listing(list(match.extra))}")
    raw = _raw_take(c3d, wav, match.order, labels=tuple(labels), warnings=tuple(warnings),
                    c3d_file=c3d_file, wav_file=wav_file)
    if not raw.valid.any():
        raise InputError(
            c3d_file, f"no marker data: every marker is missing in all {raw.valid.shape[0]} frames", take=take
        )
    return raw


def capture_take(c3d: Capture, wav: Audio | None = None, *, c3d_file: str | Path = "",
                 wav_file: str | Path = "") -> RawTake:
    """A C3D's markers as they are (its own labels and order), for the single-item commands.

    Without ``wav`` the take has no audio (``audio`` of shape (0,), ``audio_rate`` 0).
    """
    order = np.arange(len(c3d.labels), dtype=np.int64)
    return _raw_take(c3d, wav, order, labels=tuple(c3d.labels), warnings=tuple(c3d.warnings),
                     c3d_file=c3d_file, wav_file=wav_file)


def _raw_take(c3d: Capture, wav: Audio | None, order: np.ndarray, *, labels: tuple[str, ...],
              warnings: tuple[str, ...], c3d_file: str | Path, wav_file: str | Path) -> RawTake:
    present = order >= 0
    markers = np.full((c3d.markers.shape[0], len(order), 3), np.nan)
    valid = np.zeros((c3d.markers.shape[0], len(order)), dtype=bool)
    markers[:, present] = c3d.markers[:, order[present]]
    valid[:, present] = c3d.valid[:, order[present]]
    markers[~valid] = np.nan
    spelled = getattr(c3d, "original_labels", c3d.labels)
    audio = np.zeros(0, np.float32) if wav is None else np.asarray(wav.audio, dtype=np.float32)
    notes = (*getattr(c3d, "timecode_notes", ()), *getattr(wav, "timecode_notes", ()))
    analogs: Any = c3d.analogs if c3d.analogs.size else np.zeros((0, 0))
    return RawTake(
        markers=markers,
        valid=valid,
        analogs=analogs,
        audio=audio,
        labels=labels,
        file_labels=tuple(spelled[i] if i >= 0 else labels[j] for j, i in enumerate(order)),
        rate=float(c3d.rate),
        frames=int(markers.shape[0]),
        first_frame=int(c3d.first_frame),
        analog_rate=float(c3d.analog_rate),
        analog_labels=tuple(c3d.analog_labels),
        audio_rate=0 if wav is None else int(wav.rate),
        audio_channels=1 if audio.ndim == 1 else int(audio.shape[1]),
        c3d=str(c3d_file),
        wav=str(wav_file),
        warnings=warnings,
        c3d_timecode_s=_time_of_day(getattr(c3d, "timecode_s", None)),
        wav_timecode_s=_time_of_day(getattr(wav, "timecode_s", None)),
        timecode_notes=tuple(str(n) for n in notes),
    )


def _time_of_day(value: Any) -> float | None:
    return None if value is None else float(value)


def _listing(names: Sequence[str], limit: int = 12) -> str:
    shown = ", ".join(names[:limit])
    return f"[{shown}{', ...' if len(names) > limit else ''}] ({len(names)})"
