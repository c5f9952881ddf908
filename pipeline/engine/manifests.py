"""Reading and validating manifests: the corpus, the stages and the characters it names.

Every manifest is validated against its JSON Schema in ``schemas/`` before anything runs; an
error names the file, the key path and what was expected (:class:`~pipeline.errors.ManifestError`).
Paths inside manifests are relative to the manifest's own folder and are resolved here, once.
A stage manifest has no ``parameters:``: a stage's parameters and their defaults live in its
module's ``Params`` class (:mod:`pipeline.params`), overridden by the corpus's
``stage_parameters.<stage>`` and a character's ``parameters.<stage>``
(:mod:`pipeline.engine.settings`). It declares the manifest fields its stage reads under ``reads:``
(:mod:`pipeline.engine.reads`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema
import yaml

from pipeline.engine.reads import check_reads
from pipeline.errors import ManifestError
from pipeline.mocap import markerset

__all__ = [
    "PROJECT_ROOT",
    "Corpus",
    "StageSpec",
    "audio_waivable",
    "check_take_files",
    "load_corpus",
    "load_stages",
    "load_yaml",
    "missing_wav_reason",
    "nearest_hint",
    "resolve_character_path",
    "sample_pending",
    "set_roles",
    "validate",
]

PROJECT_ROOT = Path(__file__).resolve().parents[2]
SCHEMAS_DIR = PROJECT_ROOT / "schemas"
DEFAULT_STAGES_DIR = PROJECT_ROOT / "manifests" / "stages"
DEFAULT_CHARACTERS_DIR = PROJECT_ROOT / "manifests" / "characters"

@dataclass(frozen=True)
class StageSpec:
    """One stage manifest, validated."""

    name: str
    version: int
    implementation: str
    partition: str
    inputs: dict[str, dict[str, Any]]
    outputs: tuple[str, ...]
    publish: dict[str, str]
    cache: bool
    file: Path
    description: str = ""
    resources: dict[str, float] = field(default_factory=dict)   # dask worker resources per item
    reads: tuple[str, ...] = ()     # the manifest fields the stage reads (pipeline.engine.reads)
    estimate: dict[str, float] = field(default_factory=dict)    # declared per-item figures (plan's estimate)

    def upstream(self) -> list[str]:
        return [spec["stage"] for spec in self.inputs.values() if "stage" in spec]


@dataclass(frozen=True)
class Corpus:
    """The corpus manifest, validated, with every path made absolute."""

    file: Path
    name: str
    sentences: dict[str, dict[str, Any]]          # id -> {"id", "text"}, in manifest order
    takes: dict[str, dict[str, Any]]              # id -> take entry (paths absolute)
    sentence_take: dict[str, str]                 # sentence id -> take id
    markerset: dict[str, Any]
    characters: dict[str, Path]                   # name -> character manifest path
    output_dir: Path
    output: dict[str, Any]
    stage_parameters: dict[str, dict[str, Any]]
    sample: dict[str, Any] | None = None
    raw: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)   # said by plan and run (guessed roles, ...)


def load_yaml(path: Path) -> Any:
    """Parse a YAML file; a syntax error becomes a ManifestError naming the line."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ManifestError(path, "", f"cannot read manifest: {exc.strerror or exc}") from exc
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ManifestError(path, where, f"invalid YAML: {problem}") from exc


@cache
def _schema(name: str) -> dict[str, Any]:
    return json.loads((SCHEMAS_DIR / name).read_text())


def _key_path(parts: Any) -> str:
    out = ""
    for part in parts:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def validate(document: Any, schema_name: str, file: Path) -> None:
    """Validate ``document`` against ``schemas/<schema_name>``; raise on the first error.

    The error reported is jsonschema's most relevant one, with the key path in dotted form
    (``takes[3].c3d``) and what the schema expected.
    """
    validator = jsonschema.Draft202012Validator(_schema(schema_name))
    errors = sorted(validator.iter_errors(document), key=lambda e: list(e.absolute_path))
    if not errors:
        return
    error = jsonschema.exceptions.best_match(errors)
    path = list(error.absolute_path)
    if error.validator == "additionalProperties":
        allowed = sorted(error.schema.get("properties", {}))
        extra = sorted(set(error.instance) - set(allowed)) if isinstance(error.instance, dict) else []
        reason = f"unknown key {', '.join(map(repr, extra))}; expected one of {', '.join(allowed)}"
        if extra:
            path = [*path, extra[0]]
    elif error.validator == "required":
        reason = f"missing required key: {error.message.split(' ')[0]}"
    elif error.validator == "type":
        reason = f"expected {error.validator_value}, got {type(error.instance).__name__} {error.instance!r}"
    elif error.validator == "not" and isinstance(error.schema, dict) and error.schema.get("description"):
        reason = f"not allowed: {error.schema['description']}"   # a key the schema refuses, and why
    else:
        reason = error.message
    raise ManifestError(file, _key_path(path), reason)


def load_stages(stages_dir: Path | None = None) -> dict[str, StageSpec]:
    """Every ``*.yaml`` in the stages folder, validated and checked for consistency."""
    stages_dir = Path(stages_dir or DEFAULT_STAGES_DIR)
    specs: dict[str, StageSpec] = {}
    for file in sorted(stages_dir.glob("*.yaml")):
        doc = load_yaml(file)
        validate(doc, "stage.schema.json", file)
        if doc["name"] != file.stem:
            raise ManifestError(file, "name", f"stage name {doc['name']!r} must equal the file name {file.stem!r}")
        cache_it = doc.get("cache", True)
        specs[doc["name"]] = StageSpec(
            name=doc["name"],
            version=doc["version"],
            implementation=doc["implementation"],
            partition=doc["partition"],
            inputs=doc.get("inputs") or {},
            outputs=tuple(doc["outputs"]),
            publish=doc.get("publish") or {},
            cache=cache_it,
            file=file,
            description=doc.get("description", ""),
            resources=dict(doc.get("resources") or {}),
            reads=check_reads(doc.get("reads"), partition=doc["partition"], cache=cache_it, file=file),
            estimate=dict(doc.get("estimate") or {}),
        )
    for spec in specs.values():
        for name, source in spec.inputs.items():
            upstream = source.get("stage")
            if upstream is not None and upstream not in specs:
                raise ManifestError(spec.file, f"inputs.{name}.stage",
                                    f"unknown stage {upstream!r}; known: {', '.join(sorted(specs))}")
            if upstream is not None and specs[upstream].partition == "corpus" and spec.partition != "corpus":
                raise ManifestError(spec.file, f"inputs.{name}.stage",
                                    "only corpus stages may depend on a corpus stage")
    return specs


def resolve_character_path(entry: str, base: Path, characters_dir: Path | None = None) -> Path:
    """A character given by name (``serpent``) or by a manifest path relative to ``base``."""
    if entry.endswith((".yaml", ".yml")) or "/" in entry:
        return (base / entry).resolve()
    return (Path(characters_dir or DEFAULT_CHARACTERS_DIR) / f"{entry}.yaml").resolve()


def _sentences(doc: dict[str, Any], path: Path) -> dict[str, dict[str, Any]]:
    sentences: dict[str, dict[str, Any]] = {}
    for i, sentence in enumerate(doc["sentences"]):
        if sentence["id"] in sentences:
            raise ManifestError(path, f"sentences[{i}].id", f"duplicate sentence id {sentence['id']!r}")
        sentences[sentence["id"]] = {"id": sentence["id"], "text": sentence["text"]}
    return sentences


def _takes(doc: dict[str, Any], path: Path, sentences: dict[str, dict[str, Any]]
           ) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """Take entries (paths absolute, every optional key present) and sentence id -> take id.

    A take without ``wav`` (absent or null) has ``"wav": None``: it has no audio (motion only).
    """
    takes: dict[str, dict[str, Any]] = {}
    sentence_take: dict[str, str] = {}
    for i, take in enumerate(doc["takes"]):
        where = f"takes[{i}]"
        if take["id"] in takes:
            raise ManifestError(path, f"{where}.id", f"duplicate take id {take['id']!r}")
        for j, sid in enumerate(take["sentences"]):
            if sid not in sentences:
                raise ManifestError(path, f"{where}.sentences[{j}]", f"unknown sentence id {sid!r}")
            if sid in sentence_take:
                raise ManifestError(path, f"{where}.sentences[{j}]",
                                    f"sentence {sid!r} is already in take {sentence_take[sid]!r}")
            sentence_take[sid] = take["id"]
        ranges = take.get("ranges")
        if ranges is not None and len(ranges) != len(take["sentences"]):
            raise ManifestError(path, f"{where}.ranges",
                                f"expected {len(take['sentences'])} ranges (one per sentence), got {len(ranges)}")
        takes[take["id"]] = {
            "id": take["id"],
            "c3d": str((path.parent / take["c3d"]).resolve()),
            "wav": None if take.get("wav") is None else str((path.parent / take["wav"]).resolve()),
            "sentences": list(take["sentences"]),
            "ranges": ranges,
            "offset_ms": take.get("offset_ms"),
            "neutral_frame": take.get("neutral_frame"),
        }
    return takes, sentence_take


def _markerset(doc: dict[str, Any], path: Path) -> dict[str, Any]:
    """The corpus's marker set, as declared (``schemas/corpus.schema.json``, ``markerset``).

    Defaults from Table 1 (:mod:`pipeline.mocap.markerset`): its 37 labels, its 4 head markers,
    every other label driving, each Table 1 label its own role, the mouth the driving labels whose
    role is one of the 13 mouth markers. Keys: ``name``, ``labels``, ``head``, ``drive``,
    ``ignore``, ``mouth``, ``roles``, ``neutral`` and ``groups``.
    """
    ms = doc.get("markerset") or {}
    labels = list(ms.get("labels", markerset.LABELS))
    known = set(labels)
    head = list(ms.get("head", [h for h in markerset.HEAD if h in known]))
    ignore = list(ms.get("ignore", []))
    for key, listed in (("head", head), ("ignore", ignore), ("drive", ms.get("drive", [])),
                        ("mouth", ms.get("mouth", [])), ("roles", list(ms.get("roles", {})))):
        for j, label in enumerate(listed):
            if label not in known:
                where = f"markerset.{key}[{j}]" if key != "roles" else f"markerset.roles.{label}"
                raise ManifestError(path, where, f"{label!r} is not in markerset.labels"
                                                 f"{nearest_hint(label, labels)}")
    drive = list(ms.get("drive", [x for x in labels if x not in set(head) | set(ignore)]))
    for j, label in enumerate(drive):
        if label in head:
            raise ManifestError(path, f"markerset.drive[{j}]", f"{label!r} is a head marker: head markers "
                                                               "are rigid and cannot drive a character")
    roles = {x: x for x in labels if x in markerset.LABELS}
    roles.update(ms.get("roles", {}))
    holder: dict[str, str] = {}
    for label, role in roles.items():
        if role not in markerset.LABELS:
            raise ManifestError(path, f"markerset.roles.{label}", f"unknown role {role!r}; a role is a label of "
                                f"Table 1 (pipeline/mocap/markerset.py){nearest_hint(role, markerset.LABELS)}")
        if role in holder:
            raise ManifestError(path, f"markerset.roles.{label}", f"role {role!r} is given to {holder[role]!r} "
                                                                  "too: one marker plays each role")
        holder[role] = label
    neutral = dict(ms["neutral"]) if ms.get("neutral") else None
    out = {"name": ms.get("name", "table1" if "markerset" not in doc else "declared"), "labels": labels,
           "head": head, "drive": drive, "ignore": ignore, "neutral": neutral}
    return set_roles(out, roles, ms)


def set_roles(marker_set: dict[str, Any], roles: Mapping[str, str], declared: Mapping[str, Any]) -> dict[str, Any]:
    """``marker_set`` with these ``roles``, and the defaults that follow from them (``mouth``, the
    ``lips`` and ``mouth13`` groups) unless the manifest's ``markerset`` (``declared``) gives them."""
    drive = marker_set["drive"]
    mouth = list(declared.get("mouth", [x for x in drive if roles.get(x) in markerset.MOUTH13]))
    groups = dict(declared.get("groups") or {})
    groups.setdefault("lips", [x for x in drive if roles.get(x) in markerset.LIPS])
    groups.setdefault("mouth13", mouth)
    marker_set.update(roles=dict(roles), mouth=mouth, groups=groups)
    return marker_set


def nearest_hint(name: str, choices: Sequence[str]) -> str:
    """``"; did you mean 'x'?"`` for the nearest of ``choices`` (case-insensitive), else ``""``."""
    close = markerset.nearest_labels(name, choices)
    return f"; did you mean {', '.join(map(repr, close))}?" if close else ""


def load_corpus(
    path: Path,
    *,
    check_files: bool = True,
    check_characters: bool = True,
    characters_dir: Path | None = None,
    output_dir: Path | None = None,
) -> Corpus:
    """Load and validate the corpus manifest at ``path``.

    Checks beyond the schema, each naming its key path: sentence and take ids are unique, every
    sentence a take lists exists and is spoken in exactly one take, ``ranges`` has one entry per
    sentence, every named character has a manifest (unless ``check_characters`` is False:
    ``character init --corpus`` makes one for a corpus that already names it), and (with
    ``check_files``) every C3D and WAV file exists (:func:`check_take_files`). ``output`` is kept
    as written: ``output.fps`` and
    ``output.audio_rate`` override the stage parameters declared ``corpus="fps"`` /
    ``corpus="audio_rate"`` only when the corpus sets them (no default here).
    """
    path = Path(path).resolve()
    doc = load_yaml(path)
    validate(doc, "corpus.schema.json", path)
    base = path.parent
    sentences = _sentences(doc, path)
    takes, sentence_take = _takes(doc, path, sentences)
    marker_info = _markerset(doc, path)
    characters: dict[str, Path] = {}
    for i, entry_name in enumerate(doc.get("characters") or []):
        char_path = resolve_character_path(entry_name, base, characters_dir)
        if check_characters and not char_path.is_file():
            raise ManifestError(path, f"characters[{i}]",
                                f"no character manifest for {entry_name!r} (looked for {char_path})")
        characters[char_path.stem] = char_path

    output = dict(doc.get("output") or {})
    if output_dir is None:
        output_dir = (base / output["dir"]).resolve() if "dir" in output else PROJECT_ROOT / "out"

    sample = doc.get("sample")
    if sample is not None:
        sample = {**sample, "dir": str((base / sample["dir"]).resolve())}

    corpus = Corpus(
        file=path,
        name=doc["corpus"],
        sentences=sentences,
        takes=takes,
        sentence_take=sentence_take,
        markerset=marker_info,
        characters=characters,
        output_dir=Path(output_dir).resolve(),
        output=output,
        stage_parameters=dict(doc.get("stage_parameters") or {}),
        sample=sample,
        raw=doc,
    )
    if check_files:
        check_take_files(corpus)
    return corpus


def check_take_files(corpus: Corpus) -> None:
    """Every take's C3D and declared WAV file exists; else a ManifestError naming ``takes[i].c3d``.

    A take without ``wav`` is motion only and has no WAV to check. A declared WAV that is missing
    is accepted when the take can do without its audio (:func:`audio_waivable`: ``offset_ms`` and
    ``ranges`` given); else the error says what to add.
    """
    for i, take in enumerate(corpus.takes.values()):
        if not Path(take["c3d"]).is_file():
            raise ManifestError(corpus.file, f"takes[{i}].c3d", f"file not found: {take['c3d']}")
        wav = take.get("wav")
        if wav is not None and not Path(wav).is_file() and not audio_waivable(take):
            raise ManifestError(corpus.file, f"takes[{i}].wav", f"{wav}: {missing_wav_reason()}")


def audio_waivable(take: Mapping[str, Any]) -> bool:
    """True when a take can be processed without its WAV: its entry gives ``offset_ms`` and ``ranges``.

    Such a take whose WAV is missing on disk or silent is aligned by its ranges alone (motion
    only, with a QA finding) instead of failing.
    """
    return take.get("offset_ms") is not None and take.get("ranges") is not None


def missing_wav_reason() -> str:
    """The reason a missing WAV fails a take, with what to add to the manifest instead."""
    return ("file not found (give the take's entry offset_ms and ranges to process it without its "
            "audio, or drop its wav for a motion-only take)")


def sample_pending(corpus: Corpus) -> bool:
    """True when the corpus's takes are generated at first use (``sample:``) and are not yet."""
    return corpus.sample is not None and not (Path(corpus.sample["dir"]) / ".complete").exists()
