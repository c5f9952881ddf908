"""Preflight: the takes' C3D headers and the characters checked against the marker set, before a run.

``validate`` and ``plan`` call :func:`check_marker_sets`. It reads only the C3D headers (labels,
rate, frames: :func:`pipeline.formats.c3d.read_c3d_headers`, one child process for all takes) and
reports, per take and per character, what ingest or retargeting would otherwise refuse after the
stages before them had run:

- a take whose labels do not match the corpus's ``markerset`` (a marker missing, one the marker
  set does not name, two that match one label), with the nearest names
  (:func:`pipeline.mocap.matching.match_markers`, the rule ingest applies);
- a character driven by a label the marker set does not list under ``drive``, and for each take,
  a character's driving marker the take's file lacks.

Each problem names the file and the key path (``takes[2].c3d``, ``markers.<label>``) and, for a
take and a character, both.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.engine.manifests import Corpus, nearest_hint
from pipeline.errors import InputError
from pipeline.formats import c3d as c3d_io
from pipeline.mocap.matching import match_markers

__all__ = ["MarkerReport", "check_marker_sets", "complete_roles", "preflight"]


@dataclass(frozen=True)
class MarkerReport:
    """What :func:`check_marker_sets` found: ``errors`` (each a sentence naming the file) and
    ``takes`` (take id -> ``{"labels", "rate", "frames"}`` of its header, or ``{"error"}``)."""

    errors: tuple[str, ...]
    takes: Mapping[str, Mapping[str, Any]]


def check_marker_sets(corpus: Corpus, characters: Mapping[str, Mapping[str, Any]], *,
                      label_map: Mapping[str, str] | None = None,
                      allow_extra_markers: bool = False) -> MarkerReport:
    """Check every take's C3D labels and every character's driving markers against the marker set.

    Parameters
    ----------
    corpus : Corpus
        The loaded corpus (its takes' files must exist: see
        :func:`pipeline.engine.manifests.check_take_files`).
    characters : mapping
        Character name -> its manifest as read (``markers``, ``manifest``).
    label_map, allow_extra_markers
        Ingest's parameters of the same names, so the check applies ingest's rule.
    """
    ms = corpus.markerset
    labels, drive = list(ms["labels"]), set(ms["drive"])
    errors: list[str] = []
    for name, doc in characters.items():
        errors.extend(_character_errors(name, doc, labels, drive, corpus.file))
    ids = list(corpus.takes)
    paths = [Path(corpus.takes[t]["c3d"]) for t in ids]
    headers = c3d_io.read_c3d_headers(paths)
    takes: dict[str, dict[str, Any]] = {}
    for i, (take_id, path) in enumerate(zip(ids, paths, strict=True)):
        key = f"{corpus.file}: takes[{i}].c3d ({take_id}, {path})"
        header = headers[path]
        if isinstance(header, InputError):
            takes[take_id] = {"error": header.reason}
            errors.append(f"{key}: {header.reason}")
            continue
        takes[take_id] = {"labels": list(header.labels), "rate": header.rate, "frames": header.frames}
        try:
            match_markers(header.labels, labels, label_map=label_map, optional=ms.get("ignore", ()),
                          allow_extra_markers=allow_extra_markers, source=path, take=take_id)
        except InputError as exc:
            errors.append(f"{key}: {exc.reason}")
        try:   # which labels the file has, whatever else is wrong with it
            found = match_markers(header.labels, labels, label_map=label_map, optional=labels,
                                  allow_extra_markers=True, source=path, take=take_id).order
        except InputError:
            continue
        present = {label for label, j in zip(labels, found, strict=True) if j >= 0}
        for name, doc in characters.items():
            lacking = [x for x in doc.get("markers", {}) if x in drive and x not in present]
            if lacking:
                errors.append(f"{key}: character {name!r} ({doc.get('manifest', '')}) needs driving markers "
                              f"{lacking} that the take's C3D lacks")
    return MarkerReport(errors=tuple(errors), takes=takes)


def _character_errors(name: str, doc: Mapping[str, Any], labels: list[str], drive: set[str],
                      corpus_file: Path) -> list[str]:
    """One line per driving label the marker set does not drive (with the nearest names); one
    line for a character made for another marker set altogether."""
    where = f"character {name!r} ({doc.get('manifest', '')})"
    markers = list(doc.get("markers", {}))
    wrong = [x for x in markers if x not in drive]
    if markers and len(wrong) == len(markers):
        return [f"{where}: none of its {len(markers)} driving markers ({', '.join(markers[:4])}, ...) is a "
                f"driving marker of the marker set of {corpus_file}: the character is made for another marker "
                f"set (make one for this corpus with `python -m pipeline character init MESH --corpus "
                f"{corpus_file}`)"]
    out = []
    for label in wrong:
        kind = "a head or ignored marker" if label in labels else "not in markerset.labels"
        out.append(f"{where}: markers.{label}: {label!r} is not a driving marker of the corpus's marker set "
                   f"({kind}){nearest_hint(label, sorted(drive))}")
    return out


def preflight(corpus: Corpus, stages: Mapping[str, Any]) -> MarkerReport:
    """:func:`check_marker_sets` for every character of the corpus that loads, with ingest's
    parameters; nothing to check while the sample takes are still to be generated."""
    from pipeline.engine.manifests import sample_pending
    from pipeline.engine.planner import load_character_manifest
    from pipeline.engine.settings import corpus_stage_params
    from pipeline.errors import ManifestError

    ingest_spec = stages.get("ingest")
    if sample_pending(corpus) or getattr(ingest_spec, "implementation", None) != "stages.ingest":
        return MarkerReport(errors=(), takes={})   # the takes are not read by our ingest: its rule does not apply
    characters = {}
    for name, path in corpus.characters.items():
        doc, error = load_character_manifest(name, path)
        if error is None:
            characters[name] = doc
    try:
        ingest = corpus_stage_params(corpus, stages, "ingest")
    except ManifestError:   # a bad ingest parameter: check_parameters reports it; match by the defaults
        ingest = None
    return check_marker_sets(corpus, characters, label_map=getattr(ingest, "label_map", None) or None,
                             allow_extra_markers=bool(getattr(ingest, "allow_extra_markers", False)))


def complete_roles(corpus: Corpus, *, check_declared: bool = False) -> list[str]:
    """Guess the roles a marker set does not declare, from its neutral face; notes to show.

    Driving labels without a role (none declared for them, and not Table 1 labels) get the roles
    :func:`pipeline.characters.manifest.corpus_template` guesses on the neutral take (only the clear
    ones; see :func:`pipeline.mocap.face_layout.guess_roles`); declared roles always win, as in
    ``character init --corpus``. ``corpus.markerset`` is updated in place, with the defaults that
    follow (``mouth``). The notes say what was guessed (to paste into the manifest and correct)
    and what the role check found. With ``check_declared`` the roles are checked even when all are
    declared (``validate``). Nothing is read while the sample takes are still to be generated.
    """
    from pipeline.characters.manifest import corpus_template
    from pipeline.engine.manifests import sample_pending, set_roles
    from pipeline.errors import ManifestError

    ms = corpus.markerset
    declared = dict(corpus.raw.get("markerset") or {})
    unroled = [x for x in ms["drive"] if x not in ms["roles"]]
    if sample_pending(corpus) or not (unroled or (check_declared and "roles" in declared)):
        return []
    try:
        template = corpus_template(corpus)
    except (InputError, ManifestError) as exc:
        what = "some driving markers have no role and none could be guessed" if unroled \
            else "the declared roles cannot be checked"
        return [f"markerset.roles: {what}: {exc}. Alignment's mouth features and the characters' regions "
                "need the lips, corners, chin and nose: declare markerset.roles"]
    notes = []
    guessed = {x: template.roles[x] for x in unroled if x in template.roles}
    if guessed:
        set_roles(ms, {**guessed, **ms["roles"]}, declared)
        shown = ", ".join(f"{label}: {role}" for label, role in guessed.items())
        notes.append(f"markerset.roles guessed from {template.source} for {len(guessed)} of the "
                     f"{len(unroled)} driving markers without a declared role (declare them in the manifest "
                     f"to fix or correct them): {{{shown}}}")
    left = [x for x in unroled if x not in guessed]
    if left:
        notes.append(f"markerset.roles: no role for {left} (they drive their feature points, and are never "
                     "taken for lips or jaw)")
    notes += [f"markerset.roles check: {problem}" for problem in template.problems]
    return notes
