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
import math
import re
import stat
import string
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path, PurePosixPath
from typing import Any

import jsonschema
import yaml

from pipeline.engine.reads import check_reads
from pipeline.errors import ManifestError, key_part, shorten
from pipeline.mocap import markerset
from pipeline.names import check_name, name_problem

__all__ = [
    "PROJECT_ROOT",
    "Corpus",
    "StageSpec",
    "audio_waivable",
    "check_character_name",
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
    deformer: str | None = None     # planned only when the corpus's output.deformers names it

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


MAX_YAML_BYTES = 8 * 2**20      # a manifest file's size (the 1529-sentence corpus is 122 kB)
MAX_YAML_NODES = 500_000        # nodes once every alias is expanded (that corpus: 16,129)
MAX_YAML_DEPTH = 50             # nesting of mappings and lists (the shipped manifests: 5)


try:
    from yaml._yaml import CParser

    class _SafeLoader(yaml.composer.Composer, CParser, yaml.constructor.SafeConstructor,  # type: ignore[misc]
                      yaml.resolver.Resolver):
        """PyYAML's safe loader with libyaml's scanner and parser (6x faster than PyYAML's own on
        the 1529-sentence corpus) under PyYAML's composer, which :class:`_ManifestLoader` watches."""

        def __init__(self, stream: str) -> None:
            CParser.__init__(self, stream)
            yaml.composer.Composer.__init__(self)
            yaml.constructor.SafeConstructor.__init__(self)
            yaml.resolver.Resolver.__init__(self)
except ImportError:         # a PyYAML built without libyaml
    _SafeLoader = yaml.SafeLoader  # type: ignore[misc,assignment]


class _ManifestLoader(_SafeLoader):
    """PyYAML's safe loader, refusing what a manifest never needs and a hostile one uses.

    Duplicate mapping keys are an error (PyYAML keeps the last one silently), and so are NUL
    characters in a value (``"\\0"``: a path holding one fails later naming no file), nesting
    deeper than :data:`MAX_YAML_DEPTH` and more than :data:`MAX_YAML_NODES` nodes as written;
    :func:`load_yaml` then counts the nodes every alias expands to (a "billion laughs" is a few
    lines that expand to 10^9) before anything is built.
    """

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self.depth = 0
        self.nodes = 0                      # composed, each alias counted once
        self.first_alias: Any = None        # the mark of the first alias, for the error

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.first_alias is None and self.check_event(yaml.AliasEvent):
            self.first_alias = self.peek_event().start_mark
        self.depth += 1
        self.nodes += 1
        try:
            if self.depth > MAX_YAML_DEPTH:
                raise yaml.composer.ComposerError(
                    None, None, f"nested deeper than {MAX_YAML_DEPTH} levels", self.peek_event().start_mark)
            if self.nodes > MAX_YAML_NODES:
                raise yaml.composer.ComposerError(
                    None, None, f"more than {MAX_YAML_NODES:,} nodes", self.peek_event().start_mark)
            return super().compose_node(parent, index)
        finally:
            self.depth -= 1

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, Any] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge" or not isinstance(key_node, yaml.ScalarNode):
                    continue
                key = self.construct_object(key_node)
                if key in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {shorten(key)} (first at line {seen[key].line + 1})",
                        key_node.start_mark)
                seen[key] = key_node.start_mark
        return super().construct_mapping(node, deep=deep)

    def construct_scalar(self, node: Any) -> Any:
        value = super().construct_scalar(node)
        if isinstance(value, str) and "\0" in value:    # no name, id, path or text of a manifest holds one
            raise yaml.constructor.ConstructorError(
                None, None, f"{shorten(value)} holds a NUL character", node.start_mark)
        return value


def _expansion_problem(root: Any) -> str | None:
    """Why ``root`` with every alias expanded is too big for a manifest, or None.

    Each node is measured once (its expanded size and height are kept), so a bomb costs what its
    few lines are, not what they expand to.
    """
    measured: dict[int, tuple[int, int]] = {}      # id(node) -> (expanded nodes, height)
    open_nodes: set[int] = set()

    def measure(node: Any, depth: int) -> tuple[int, int]:
        known = measured.get(id(node))
        if known is None:
            if id(node) in open_nodes:
                raise _Refused("an alias refers to a node that holds it (a recursive structure)")
            if depth > MAX_YAML_DEPTH:
                raise _Refused(f"its aliases expand deeper than {MAX_YAML_DEPTH} levels")
            open_nodes.add(id(node))
            children = node.value if isinstance(node, yaml.SequenceNode) else \
                [n for pair in node.value for n in pair] if isinstance(node, yaml.MappingNode) else []
            total, height = 1, 0
            for child in children:
                n, h = measure(child, depth + 1)
                total, height = total + n, max(height, h + 1)
                if total > MAX_YAML_NODES:
                    raise _Refused(f"it is more than {MAX_YAML_NODES:,} nodes once its aliases are expanded")
            open_nodes.discard(id(node))
            known = measured[id(node)] = (total, height)
        if depth + known[1] > MAX_YAML_DEPTH:
            raise _Refused(f"its aliases expand deeper than {MAX_YAML_DEPTH} levels")
        return known

    try:
        measure(root, 0)
    except _Refused as exc:
        return str(exc)
    return None


class _Refused(Exception):
    pass


def load_yaml(path: Path) -> Any:
    """Parse a manifest's YAML; anything wrong is a ManifestError naming the file (and the line).

    Refused: a file that is not a regular file or is over :data:`MAX_YAML_BYTES`, text that is
    not UTF-8, a YAML error, a duplicate key, nesting deeper than :data:`MAX_YAML_DEPTH`, aliases
    that expand to more than :data:`MAX_YAML_NODES` nodes or into themselves.
    """
    path = Path(path)
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ManifestError(path, "", "not a regular file (a manifest is a YAML file)")
        if st.st_size > MAX_YAML_BYTES:
            raise ManifestError(path, "", f"the file is {st.st_size} bytes: a manifest is at most {MAX_YAML_BYTES}")
        with path.open("rb") as f:
            data = f.read(MAX_YAML_BYTES + 1)
    except OSError as exc:
        raise ManifestError(path, "", f"cannot read manifest: {exc.strerror or exc}") from exc
    if len(data) > MAX_YAML_BYTES:
        raise ManifestError(path, "", f"the file is over {MAX_YAML_BYTES} bytes: a manifest is at most that")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ManifestError(path, "", f"not UTF-8 text (byte {exc.start} is {data[exc.start]:#04x})") from None
    loader = _ManifestLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        # without an alias the composer's limits on depth and nodes are the document's
        problem = None if loader.first_alias is None else _expansion_problem(node)
        if problem is not None:
            mark = loader.first_alias
            raise ManifestError(path, f"line {mark.line + 1}" if mark is not None else "",
                                f"{problem}: a manifest is limited to that (write the values out)")
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ManifestError(path, where, f"invalid YAML: {problem}") from None
    finally:
        loader.dispose()


@cache
def _schema(name: str) -> dict[str, Any]:
    return json.loads((SCHEMAS_DIR / name).read_text())


def _key_path(parts: Any) -> str:
    out = ""
    for part in parts:
        part = part if isinstance(part, int) else key_part(part)
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


@cache
def _ecma_pattern(pattern: str) -> re.Pattern[str]:
    """``pattern`` as JSON Schema means it (ECMA-262): ``$`` is the end of the string.

    jsonschema runs ``pattern`` with Python's ``re.search``, where ``$`` also matches before a
    final newline: ``^[a-z]+$`` would take ``"serpent\\n"``. Every ``$`` outside a character class
    and not escaped becomes ``\\Z``.
    """
    out, in_class, escaped = [], False, False
    for ch in pattern:
        if escaped:
            out.append(ch)
            escaped = False
        elif ch == "\\":
            out.append(ch)
            escaped = True
        elif ch == "[" and not in_class:
            in_class = True
            out.append(ch)
        elif ch == "]" and in_class:
            in_class = False
            out.append(ch)
        else:
            out.append("\\Z" if ch == "$" and not in_class else ch)
    return re.compile("".join(out))


def _pattern(validator: Any, pattern: str, instance: Any, schema: Any) -> Any:
    if validator.is_type(instance, "string") and not _ecma_pattern(pattern).search(instance):
        yield jsonschema.ValidationError(f"{shorten(instance)} does not match {pattern!r}")


def _is_finite_number(checker: Any, instance: Any) -> bool:
    """JSON has no NaN or infinity, but YAML's ``.nan`` and ``.inf`` are floats: not a ``number`` here."""
    return jsonschema.Draft202012Validator.TYPE_CHECKER.is_type(instance, "number") and \
        (not isinstance(instance, float) or math.isfinite(instance))


_Validator = jsonschema.validators.extend(
    jsonschema.Draft202012Validator,
    validators={"pattern": _pattern},
    type_checker=jsonschema.Draft202012Validator.TYPE_CHECKER.redefine("number", _is_finite_number),
)


def _reason(error: Any) -> str:
    """One line on what the schema expected and what it got (the value shortened)."""
    instance, expected = error.instance, error.validator_value
    if error.validator == "type":
        if isinstance(instance, float) and not math.isfinite(instance):
            return f"expected a finite number, got {instance}"
        return f"expected {expected}, got {type(instance).__name__} {shorten(instance)}"
    if error.validator == "pattern":
        return f"expected a string matching {expected}, got {shorten(instance)}"
    if error.validator == "maxLength":
        return f"{shorten(instance)} is {len(instance)} characters long: at most {expected}"
    if error.validator in ("maxItems", "minItems"):
        bound = "at most" if error.validator == "maxItems" else "at least"
        return f"expected {bound} {expected} items, got {len(instance)}"
    if error.validator in ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum"):
        relation = {"minimum": ">=", "maximum": "<=", "exclusiveMinimum": ">", "exclusiveMaximum": "<"}
        return f"expected a value {relation[error.validator]} {expected}, got {shorten(instance)}"
    if error.validator == "enum":
        return f"expected one of {', '.join(map(str, expected))}, got {shorten(instance)}"
    if error.validator == "not" and isinstance(error.schema, dict) and error.schema.get("description"):
        return f"not allowed: {error.schema['description']}"   # a key the schema refuses, and why
    return error.message


def validate(document: Any, schema_name: str, file: Path) -> None:
    """Validate ``document`` against ``schemas/<schema_name>``; raise on the first error.

    The error reported is jsonschema's most relevant one, with the key path in dotted form
    (``takes[3].c3d``), what the schema expected and the value (shortened: a message is a line).
    As JSON Schema means them, ``$`` in a ``pattern`` is the end of the string (Python's also
    matches before a final newline) and a ``number`` is finite (YAML's ``.nan`` and ``.inf`` are not).
    """
    validator = _Validator(_schema(schema_name))
    errors = sorted(validator.iter_errors(document), key=lambda e: list(e.absolute_path))
    if not errors:
        return
    error = jsonschema.exceptions.best_match(errors)
    path = list(error.absolute_path)
    if error.validator == "additionalProperties":
        allowed = sorted(error.schema.get("properties", {}))
        extra = sorted(set(error.instance) - set(allowed)) if isinstance(error.instance, dict) else []
        reason = f"unknown key {', '.join(map(shorten, extra[:5]))}; expected one of {', '.join(allowed)}"
        if extra:
            path = [*path, extra[0]]
    elif error.validator == "required":
        reason = f"missing required key: {error.message.split(' ')[0]}"
    else:
        reason = _reason(error)
    raise ManifestError(file, _key_path(path), reason)


def load_stages(stages_dir: Path | None = None) -> dict[str, StageSpec]:
    """Every ``*.yaml`` in the stages folder, validated and checked for consistency."""
    stages_dir = Path(stages_dir or DEFAULT_STAGES_DIR)
    specs: dict[str, StageSpec] = {}
    for file in sorted(stages_dir.glob("*.yaml")):
        doc = load_yaml(file)
        validate(doc, "stage.schema.json", file)
        check_name(doc["name"], file=file, key="name", what="stage name")
        if doc["name"] != file.stem:
            raise ManifestError(file, "name", f"stage name {doc['name']!r} must equal the file name {file.stem!r}")
        _check_paths(doc, file)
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
            deformer=doc.get("deformer"),
        )
    for spec in specs.values():
        for name, source in spec.inputs.items():
            upstream = source.get("stage")
            if upstream is not None and upstream not in specs:
                raise ManifestError(spec.file, f"inputs.{name}.stage",
                                    f"unknown stage {shorten(upstream)}; known: {', '.join(sorted(specs))}")
            if upstream is not None and specs[upstream].partition == "corpus" and spec.partition != "corpus":
                raise ManifestError(spec.file, f"inputs.{name}.stage",
                                    "only corpus stages may depend on a corpus stage")
    return specs


PARTITION_FIELDS = {"take": ("take",), "character": ("character",),
                    "sentence_character": ("character", "sentence", "take"), "corpus": ()}


def _check_paths(doc: dict[str, Any], file: Path) -> None:
    """A stage's ``outputs`` and ``publish`` are relative paths that stay in their folder (no
    absolute path, no ``..``), and its publish templates use only its partition's fields, bare
    (``{sentence}``: no attribute, index, conversion or format spec)."""
    fields = PARTITION_FIELDS[doc["partition"]]
    for i, output in enumerate(doc["outputs"]):
        _relative(output, file=file, key=f"outputs[{i}]")
    for pattern, template in (doc.get("publish") or {}).items():
        key = f"publish.{key_part(pattern)}"
        _relative(pattern, file=file, key=key)
        try:
            parsed = list(string.Formatter().parse(template))
        except ValueError as exc:
            raise ManifestError(file, key, f"{shorten(template)}: {exc}") from None
        for _, field_name, spec, conversion in parsed:
            if field_name is not None and (field_name not in fields or spec or conversion):
                allowed = ", ".join("{" + f + "}" for f in fields) or "no field"
                raise ManifestError(file, key, f"{shorten(template)}: a {doc['partition']} stage's template may "
                                               f"use {allowed}, got {shorten('{' + field_name + '}')}")
        _relative(template.format(**{f: "x" for f in fields}), file=file, key=key)


def _relative(path: str, *, file: Path, key: str) -> None:
    pure = PurePosixPath(path)
    if pure.is_absolute() or ".." in pure.parts or "\0" in path or "\n" in path:
        raise ManifestError(file, key, f"{shorten(path)} must be a relative path that stays in its folder "
                                       "(no leading /, no .., no NUL or line break)")


def resolve_character_path(entry: str, base: Path, characters_dir: Path | None = None) -> Path:
    """A character given by name (``serpent``) or by a manifest path relative to ``base``."""
    if entry.endswith((".yaml", ".yml")) or "/" in entry:
        return (base / entry).resolve()
    return (Path(characters_dir or DEFAULT_CHARACTERS_DIR) / f"{entry}.yaml").resolve()


def check_character_name(doc: Mapping[str, Any], file: Path, name: str) -> None:
    """A corpus's character ``name`` (its manifest's file stem) equals the manifest's ``name:``.

    The name is in every path the character's outputs take (``out/<name>/usd/rig.usdc``), in its
    items (``rig/<name>``) and in ``--character``; a manifest whose ``name:`` says otherwise is
    refused rather than one of the two silently winning.
    """
    given = doc.get("name")
    if given != name:
        raise ManifestError(file, "name", f"name {shorten(given)} differs from the manifest's file name "
                            f"{shorten(Path(file).name)}: a character is named by its file (its outputs go to "
                            f"out/{name}/); rename the file to {given}.yaml (and the corpus entry) or set name: {name}")


def _sentences(doc: dict[str, Any], path: Path) -> dict[str, dict[str, Any]]:
    sentences: dict[str, dict[str, Any]] = {}
    seen: dict[str, str] = {}
    for i, sentence in enumerate(doc["sentences"]):
        sid = _unique_name(sentence["id"], seen, file=path, key=f"sentences[{i}].id", what="sentence id")
        sentences[sid] = {"id": sid, "text": sentence["text"]}
    return sentences


def _unique_name(name: str, seen: dict[str, str], *, file: Path, key: str, what: str) -> str:
    """``name`` checked as a path component (:func:`pipeline.names.check_name`) and unique in
    ``seen`` (folded names -> names so far) even where a file system ignores case."""
    check_name(name, file=file, key=key, what=what)
    other = seen.get(name.casefold())
    if other is not None:
        same = "" if other == name else f" ({other!r}: the same file name where case is ignored)"
        raise ManifestError(file, key, f"duplicate {what} {name!r}{same}")
    seen[name.casefold()] = name
    return name


def _takes(doc: dict[str, Any], path: Path, sentences: dict[str, dict[str, Any]]
           ) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
    """Take entries (paths absolute, every optional key present) and sentence id -> take id.

    A take without ``wav`` (absent or null) has ``"wav": None``: it has no audio (motion only).
    """
    takes: dict[str, dict[str, Any]] = {}
    sentence_take: dict[str, str] = {}
    seen: dict[str, str] = {}
    for i, take in enumerate(doc["takes"]):
        where = f"takes[{i}]"
        _unique_name(take["id"], seen, file=path, key=f"{where}.id", what="take id")
        for j, sid in enumerate(take["sentences"]):
            if sid not in sentences:
                raise ManifestError(path, f"{where}.sentences[{j}]", f"unknown sentence id {shorten(sid)}")
            if sid in sentence_take:
                raise ManifestError(path, f"{where}.sentences[{j}]",
                                    f"sentence {sid!r} is already in take {sentence_take[sid]!r}")
            sentence_take[sid] = take["id"]
        ranges = take.get("ranges")
        if ranges is not None and len(ranges) != len(take["sentences"]):
            raise ManifestError(path, f"{where}.ranges",
                                f"expected {len(take['sentences'])} ranges (one per sentence), got {len(ranges)}")
        for j, (start, end) in enumerate(ranges or []):
            if not start < end:
                raise ManifestError(path, f"{where}.ranges[{j}]", f"expected [start, end] with start < end (seconds), "
                                                                  f"got [{start}, {end}]")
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
                where = f"markerset.{key}[{j}]" if key != "roles" else f"markerset.roles.{key_part(label)}"
                raise ManifestError(path, where, f"{shorten(label)} is not in markerset.labels"
                                                 f"{nearest_hint(label, labels)}")
    drive = list(ms.get("drive", [x for x in labels if x not in set(head) | set(ignore)]))
    for j, label in enumerate(drive):
        if label in head:
            raise ManifestError(path, f"markerset.drive[{j}]", f"{shorten(label)} is a head marker: head markers "
                                                               "are rigid and cannot drive a character")
    roles = {x: x for x in labels if x in markerset.LABELS}
    roles.update(ms.get("roles", {}))
    holder: dict[str, str] = {}
    for label, role in roles.items():
        if role not in markerset.LABELS:
            raise ManifestError(path, f"markerset.roles.{key_part(label)}",
                                f"unknown role {shorten(role)}; a role is a label of Table 1 "
                                f"(pipeline/mocap/markerset.py){nearest_hint(role, markerset.LABELS)}")
        if role in holder:
            raise ManifestError(path, f"markerset.roles.{key_part(label)}",
                                f"role {role!r} is given to {shorten(holder[role])} too: one marker plays each role")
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
    seen: dict[str, str] = {}
    for i, entry_name in enumerate(doc.get("characters") or []):
        char_path = resolve_character_path(entry_name, base, characters_dir)
        problem = name_problem(char_path.stem)
        if problem is not None:
            raise ManifestError(path, f"characters[{i}]", f"a character is named by its manifest's file name, and "
                                f"{shorten(char_path.name)} gives none: {problem} (rename the file)")
        _unique_name(char_path.stem, seen, file=path, key=f"characters[{i}]", what="character")
        if check_characters and not char_path.is_file():
            raise ManifestError(path, f"characters[{i}]",
                                f"no character manifest for {shorten(entry_name)} (looked for {char_path})")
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
