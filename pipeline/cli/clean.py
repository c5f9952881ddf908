"""Function behind ``python -m pipeline clean IN.c3d OUT.c3d [--json]``.

Cleans any C3D, whatever its marker names: gap filling, spike and swap repair and filtering
always; head stabilisation only where head markers are named (``head_labels`` argument or
parameter). The cleaned markers go to ``OUT.c3d`` with the per-sample status in its PROVENANCE
group; the returned report is the stage's ``report.json`` content.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pipeline.errors import InputError
from pipeline.formats.c3d import read_c3d, write_c3d
from stages.clean import clean_take, report

__all__ = ["clean_file"]


def clean_file(
    in_path: str | Path,
    out_path: str | Path,
    params: dict[str, Any] | None = None,
    *,
    head_labels: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Clean the C3D ``in_path`` into ``out_path`` and return the cleaning report.

    Parameters
    ----------
    in_path, out_path : str or Path
    params : dict, optional
        :class:`stages.clean.CleanParams` fields (defaults for the rest).
    head_labels : sequence of str, optional
        Head markers (normalised labels, see :func:`pipeline.formats.c3d.normalise_label`); without
        them no head stabilisation is done.

    Raises
    ------
    InputError
        The C3D cannot be read, has no points or frames, or the parameters do not fit it.
    """
    params = dict(params or {})
    data = read_c3d(in_path)
    if data.frames == 0 or data.markers.shape[1] == 0:
        raise InputError(in_path, "no point data to clean")
    heads = params.pop("head_labels", None) if head_labels is None else head_labels
    params.pop("head_labels", None)
    try:
        take = clean_take(
            data.markers, data.valid, data.labels, data.rate, params=params,
            head_labels=tuple(heads or ()),
        )
    except ValueError as exc:
        raise InputError(in_path, str(exc)) from exc
    write_c3d(out_path, take.markers, list(take.labels), take.rate, units="mm",
              status=take.status)
    rep = report(data.valid, take)
    rep["input"] = str(in_path)
    rep["output"] = str(out_path)
    return rep
