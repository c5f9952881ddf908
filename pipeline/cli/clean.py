"""Function behind ``python -m pipeline clean IN.c3d OUT.c3d [--corpus CORPUS.yaml] [--json]``.

Cleans any C3D, whatever its marker names: gap filling, spike and swap repair and filtering
always; head stabilisation only where head markers are named. The cleaned markers go to
``OUT.c3d`` with the per-sample status in its PROVENANCE group; the returned report is the
stage's ``report.json`` content.

Parameters come from :class:`pipeline.mocap.cleaning.CleanParams`' defaults, or with a corpus
manifest from what a run of that corpus gives the ``clean`` stage
(:func:`pipeline.engine.planner.corpus_stage_params`), then from ``params`` overrides. Head
markers: ``head_labels`` when given; else the parameters' ``head_labels``; else, with a corpus,
its marker set's head markers (with a corpus, as in the stage, those the file lacks are left out).

Labels are the file's exactly, in the report and in ``OUT.c3d``. A head label is looked up as
given; failing that, it is the one file label with the same normalised form
(:func:`pipeline.mocap.markerset.normalise_label`: ``ROOT-1`` finds ``root-1``), and the report's
``label_notes`` says so; a label matching none or several is refused with the nearest names.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pipeline.errors import InputError
from pipeline.formats.c3d import read_c3d_isolated, write_c3d
from pipeline.mocap.cleaning import CleanParams, clean_take, cleaning_report
from pipeline.mocap.matching import capture_take, resolve_labels

__all__ = ["clean_file", "corpus_params"]


def corpus_params(corpus_path: str | Path, stage: str) -> tuple[Any, dict[str, Any]]:
    """A corpus's resolved parameters for ``stage`` (typed) and its marker set.

    Raises
    ------
    ManifestError
        The corpus or a stage manifest is not valid, or its ``stage_parameters`` are not.
    """
    from pipeline.engine.manifests import load_corpus, load_stages
    from pipeline.engine.planner import corpus_stage_params
    from pipeline.engine.preflight import complete_roles

    corpus = load_corpus(Path(corpus_path), check_files=False)
    complete_roles(corpus)   # the roles a run would use (guessed where none is declared)
    return corpus_stage_params(corpus, load_stages(), stage), dict(corpus.markerset)


def clean_file(
    in_path: str | Path,
    out_path: str | Path,
    params: Mapping[str, Any] | None = None,
    *,
    head_labels: Sequence[str] | None = None,
    corpus: str | Path | None = None,
) -> dict[str, Any]:
    """Clean the C3D ``in_path`` into ``out_path`` and return the cleaning report.

    Parameters
    ----------
    in_path, out_path : str or Path
    params : mapping, optional
        :class:`~pipeline.mocap.cleaning.CleanParams` fields overriding the defaults (or the
        corpus's values), checked by :meth:`CleanParams.from_mapping`.
    head_labels : sequence of str, optional
        Head markers, as the file spells them (or, failing that, in a spelling whose normalised
        form matches exactly one file label).
    corpus : str or Path, optional
        A corpus manifest whose ``clean`` parameters and marker set to use.

    Raises
    ------
    InputError
        The C3D cannot be read, has no points or frames, a head label is not the file's, or the
        parameters do not fit it.
    ManifestError
        The corpus is not valid, or a parameter is unknown or has a bad value.
    """
    p, corpus_heads = CleanParams(), None
    if corpus is not None:
        p, markerset = corpus_params(corpus, "clean")
        corpus_heads = tuple(markerset.get("head") or ())
    if params:
        p = CleanParams.from_mapping({**p.to_dict(), **params}, file="--params", key="clean")
    data = read_c3d_isolated(in_path)   # a child process: an ezc3d crash, and the lenient read
    if data.frames == 0 or data.markers.shape[1] == 0:
        raise InputError(in_path, "no point data to clean")
    notes: list[str] = []
    if head_labels is not None:
        heads = resolve_labels(head_labels, data.labels, source=in_path, what="--head-labels", notes=notes)
    elif corpus_heads is not None:   # as the stage: the parameters' or the marker set's, those present
        chosen = p.head_labels if p.head_labels is not None else corpus_heads
        heads = resolve_labels(chosen, data.labels, source=in_path, what="head label", notes=notes,
                               missing_ok=True)
    else:
        heads = resolve_labels(p.head_labels or (), data.labels, source=in_path, what="head_labels",
                               notes=notes)
    try:
        take = clean_take(capture_take(data, c3d_file=in_path), dataclasses.replace(p, head_labels=heads))
    except ValueError as exc:
        raise InputError(in_path, str(exc)) from exc
    write_c3d(out_path, take.markers, list(take.labels), take.rate, units="mm", status=take.status)
    rep = cleaning_report(data.valid, take)
    rep["input"] = str(in_path)
    rep["output"] = str(out_path)
    rep["label_notes"] = notes
    return rep


