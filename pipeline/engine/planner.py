"""Expanding manifests into work items, with cache keys and the reason each item must run.

An item is one stage on one partition, named ``<stage>/<partition path>``: ``clean/T003``,
``rig/serpent``, ``retarget/serpent/S0042``, ``qa/corpus``. Its cache key
(:mod:`pipeline.engine.identity`) is made from its parts: the stage name and version, its
parameters (:mod:`pipeline.engine.settings`, checked before anything runs), the partition, the
manifest fields the stage declares it reads (:mod:`pipeline.engine.reads`), the digests of its
inputs and the versions of the key libraries. Items exchange paths and small metadata only.

The digest of an upstream input is the *output digest* of that upstream item. It is known at plan
time when the upstream item is cached (read in bulk from the state database); an item below one
that must run gets its key only at run time, once that upstream item has finished
(:func:`decide_at_run_time`), and is a cache hit then if its artifact exists: early cutoff. Such
an item is planned as ``runs if <upstream> changes``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.characters.blendshape_rig import blendshape_files
from pipeline.engine.executor import HELD, blocked_status, reuse_item, upstream_failure
from pipeline.engine.identity import META, PARTIAL_META, check_artifact, item_key, library_versions, meta_output_digest
from pipeline.engine.manifests import (
    Corpus,
    StageSpec,
    audio_waivable,
    check_character_name,
    load_yaml,
    missing_wav_reason,
    validate,
)
from pipeline.engine.reads import OWNERS, ReadsSelector
from pipeline.engine.settings import Settings, corpus_stage_params, params_class
from pipeline.engine.state import StateDB
from pipeline.errors import InputError, ManifestError, PipelineError
from pipeline.names import join_under

__all__ = [
    "CUT_OFF",
    "UPSTREAM_CANNOT_RUN",
    "Item",
    "Plan",
    "Selection",
    "corpus_stage_params",
    "decide_at_run_time",
    "deformers",
    "library_versions",
    "load_character_manifest",
    "make_plan",
    "params_class",
    "parse_sentence_selector",
]

DEFAULT_DEFORMERS = ("skinning",)
PARTITIONS = frozenset({"take", "character", "sentence_character", "corpus"})
CUT_OFF = "cut off: inputs unchanged"
UPSTREAM_CANNOT_RUN = "upstream cannot run"     # the reason of an item that fails at plan time, below one


@dataclass
class Item:
    """One work item: everything a worker needs, as plain data (picklable, small)."""

    item: str
    stage: str
    implementation: str
    partition_kind: str
    partition: dict[str, str]
    params: dict[str, Any]
    inputs: dict[str, Any]          # name -> {"path": str} | {"item": id} | {"items": [ids]}
    upstream: list[str]
    key: str                        # "" until settled (its upstream items' outputs are known)
    parts: dict[str, Any]
    artifact: str                   # "" until settled
    outputs: list[str]
    publish: dict[str, str]
    output_dir: str
    context: dict[str, Any]
    cache: bool = True
    resources: dict[str, float] = field(default_factory=dict)   # dask worker resources it holds
    reason: str = ""                # why it must run; "" when cached
    cached: bool = False
    plan_error: dict[str, Any] | None = None
    artifact_dir: str = ""          # <build>/artifacts/<stage>/<partition>: the artifact's parent
    output_digest: str | None = None  # what a cached item made (the key part of the items below)
    waits_on: list[str] = field(default_factory=list)  # it runs only if these upstream outputs change
    forced: bool = False
    reads: tuple[str, ...] = ()     # the manifest fields its stage declares (the context holds those)

    def spec(self) -> dict[str, Any]:
        """The part a worker needs."""
        return {
            "item": self.item, "stage": self.stage, "implementation": self.implementation,
            "partition": self.partition, "params": self.params, "inputs": self.inputs,
            "key": self.key, "parts": self.parts, "artifact": self.artifact, "outputs": self.outputs,
            "publish": self.publish, "output_dir": self.output_dir, "context": self.context,
            "cache": self.cache, "force": self.forced, "reads": list(self.reads),
        }

    def settle(self, digest_of: Callable[[str], str | None]) -> None:
        """Make the key from the output digests of the upstream items (``None``: failed optional)."""
        self.fill_inputs(digest_of)
        self.key = item_key(self.parts)
        self.artifact = os.path.join(self.artifact_dir, self.key)

    def fill_inputs(self, digest_of: Callable[[str], str | None], skip: Collection[str] = ()) -> None:
        """Put the upstream items' output digests into the key parts, but for the inputs in ``skip``."""
        digests = self.parts["inputs"]
        for name, source in self.inputs.items():
            if name in skip:
                continue
            if "item" in source:
                digests[name] = digest_of(source["item"])
            elif "items" in source:
                digests[name] = [digest_of(i) for i in source["items"]]


@dataclass
class Selection:
    characters: list[str] | None = None
    sentences: list[str] | None = None
    stages: list[str] | None = None
    items: list[str] | None = None
    force: bool = False


@dataclass
class Plan:
    items: dict[str, Item] = field(default_factory=dict)   # in dependency order
    notes: list[str] = field(default_factory=list)
    parameters: list[str] = field(default_factory=list)    # values not from a class default, and where from

    def to_run(self) -> list[Item]:
        return [it for it in self.items.values() if not it.cached]


def parse_sentence_selector(text: str, known: list[str]) -> list[str]:
    """``S0001,S0003`` or ranges ``S0001-S0005`` or ``1-5`` (1-based positions in the corpus)."""
    chosen: list[str] = []
    index = {sid: i for i, sid in enumerate(known)}
    for token in filter(None, (t.strip() for t in text.split(","))):
        match = re.fullmatch(r"(\S+?)-(\S+)", token)
        if match and token not in index:
            lo, hi = match.groups()
            if lo.isdigit() and hi.isdigit():
                a, b = int(lo) - 1, int(hi) - 1
            elif lo in index and hi in index:
                a, b = index[lo], index[hi]
            else:
                raise ValueError(f"SENTENCES: unknown range {token!r}")
            chosen.extend(known[a : b + 1])
        elif token.isdigit() and token not in index:
            chosen.append(known[int(token) - 1])
        elif token in index:
            chosen.append(token)
        else:
            raise ValueError(f"SENTENCES: unknown sentence {token!r}")
    return list(dict.fromkeys(chosen))


def _stage_order(stages: dict[str, StageSpec]) -> list[str]:
    order: list[str] = []
    state: dict[str, int] = {}

    def visit(name: str, chain: list[str]) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            raise ManifestError(stages[name].file, "inputs", f"dependency cycle: {' -> '.join([*chain, name])}")
        state[name] = 1
        for up in stages[name].upstream():
            visit(up, [*chain, name])
        state[name] = 2
        order.append(name)

    for name in sorted(stages):
        visit(name, [])
    return order


def load_character_manifest(name: str, path: Path) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """The character manifest as a dict with paths resolved, or a plan-time error."""
    try:
        doc = load_yaml(path)
        schema = Path(__file__).resolve().parents[2] / "schemas" / "character.schema.json"
        if schema.is_file():
            validate(doc, "character.schema.json", path)
            check_character_name(doc, path, name)
        if not isinstance(doc, dict) or not isinstance(doc.get("mesh"), str):
            raise ManifestError(path, "mesh", "expected the mesh file name (a string)")
        mesh = (path.parent / doc["mesh"]).resolve()
        return {**doc, "name": name, "manifest": str(path), "mesh": str(mesh),
                "blendshape_files": [str(f) for f in blendshape_files(doc, path)]}, None
    except PipelineError as exc:
        return {"name": name, "manifest": str(path)}, exc.to_dict()


# ------------------------------------------------------------------------------------------
# What the plan covers


@dataclass
class _Scope:
    """The selected sentences, takes, characters (loaded) and stages."""

    sentence_ids: list[str]
    take_ids: list[str]
    characters: dict[str, dict[str, Any]]
    character_errors: dict[str, dict[str, Any]]
    stages: set[str]
    notes: list[str]

    def partitions(self, kind: str, sentence_take: Mapping[str, str]) -> list[dict[str, str]]:
        if kind == "take":
            return [{"take": t} for t in self.take_ids]
        if kind == "character":
            return [{"character": c} for c in self.characters]
        if kind == "sentence_character":
            return [{"character": c, "sentence": s, "take": sentence_take[s]}
                    for c in self.characters for s in self.sentence_ids]
        return [{}]


def _partition_path(kind: str, part: dict[str, str]) -> str:
    if kind == "take":
        return part["take"]
    if kind == "character":
        return part["character"]
    if kind == "sentence_character":
        return f"{part['character']}/{part['sentence']}"
    return "corpus"


def _select_sentences(corpus: Corpus, sel: Selection, notes: list[str]) -> tuple[list[str], list[str]]:
    sentence_ids = [sid for sid in corpus.sentences if sid in corpus.sentence_take]
    unrecorded = [sid for sid in corpus.sentences if sid not in corpus.sentence_take]
    if unrecorded:
        notes.append(f"{len(unrecorded)} sentence(s) are in no take and are skipped: {', '.join(unrecorded[:5])}")
    if sel.sentences is None:
        return sentence_ids, list(corpus.takes)
    chosen = set(sel.sentences)
    sentence_ids = [sid for sid in sentence_ids if sid in chosen]
    spoken = {corpus.sentence_take[s] for s in sentence_ids}
    return sentence_ids, [tid for tid in corpus.takes if tid in spoken]


def _select_characters(corpus: Corpus, sel: Selection) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    names = list(corpus.characters)
    if sel.characters is not None:
        unknown = [c for c in sel.characters if c not in corpus.characters]
        if unknown:
            raise ManifestError(corpus.file, "characters", f"CHARACTER {', '.join(unknown)} is not in this corpus; "
                                f"known: {', '.join(names)}")
        names = [c for c in names if c in sel.characters]
    characters, errors = {}, {}
    for name in names:
        characters[name], error = load_character_manifest(name, corpus.characters[name])
        if error is not None:
            errors[name] = error
    return characters, errors


def deformers(corpus: Corpus) -> tuple[str, ...]:
    """The corpus's ``output.deformers`` (default: skinning only)."""
    return tuple(corpus.output.get("deformers") or DEFAULT_DEFORMERS)


def _select_stages(corpus: Corpus, stages: dict[str, StageSpec], sel: Selection) -> set[str]:
    chosen = deformers(corpus)
    off = {name for name, spec in stages.items() if spec.deformer is not None and spec.deformer not in chosen}
    if sel.stages is None:
        return set(stages) - off
    unknown = [s for s in sel.stages if s not in stages]
    if unknown:
        raise ManifestError(corpus.file, "", f"STAGE {', '.join(unknown)} unknown; stages: {', '.join(sorted(stages))}")
    asked_off = sorted(off & set(sel.stages))
    if asked_off:
        raise ManifestError(corpus.file, "output.deformers",
                            f"STAGE {', '.join(asked_off)} makes the {stages[asked_off[0]].deformer} deformer, which "
                            f"this corpus does not choose (output.deformers: {list(chosen)})")
    wanted: set[str] = set()
    todo = list(sel.stages)
    while todo:
        name = todo.pop()
        if name not in wanted:
            wanted.add(name)
            todo.extend(u for u in stages[name].upstream() if u not in off)
    return wanted


def _scope(corpus: Corpus, stages: dict[str, StageSpec], sel: Selection) -> _Scope:
    notes: list[str] = list(corpus.notes)
    sentence_ids, take_ids = _select_sentences(corpus, sel, notes)
    characters, errors = _select_characters(corpus, sel)
    return _Scope(sentence_ids, take_ids, characters, errors, _select_stages(corpus, stages, sel), notes)


def _corpus_context(corpus: Corpus, scope: _Scope, run_id: str, run_info: dict[str, Any] | None) -> dict[str, Any]:
    """What a corpus item may read (``corpus.<field>``, as its stage manifest declares)."""
    return {
        "run_id": run_id,
        "output_dir": str(corpus.output_dir),
        "corpus": corpus.name,
        "manifest": str(corpus.file),
        "sentences": [corpus.sentences[s] for s in scope.sentence_ids],
        "takes": [corpus.takes[t] for t in scope.take_ids],
        "characters": list(scope.characters),
        **(run_info or {}),
    }


# ------------------------------------------------------------------------------------------
# Building the items


class _Builder:
    """Adds each stage's items to a plan: inputs, declared context, parameters, key parts."""

    def __init__(self, corpus: Corpus, stages: dict[str, StageSpec], state: StateDB, scope: _Scope,
                 settings: Settings, artifacts_root: str, corpus_context: dict[str, Any]) -> None:
        self.corpus, self.stages, self.state, self.scope = corpus, stages, state, scope
        self.settings, self.artifacts_root, self.corpus_context = settings, artifacts_root, corpus_context
        self.libs = library_versions()
        self.reads = ReadsSelector()
        self.by_stage: dict[str, list[Item]] = {}
        self.indexes: dict[tuple[str, tuple[str, ...]], dict[tuple[str, ...], list[Item]]] = {}
        self.sources_of: dict[str, dict[str, str]] = {}   # item -> content digests of its source files

    def add_stage(self, spec: StageSpec, plan: Plan) -> None:
        items = [self._item(spec, part) for part in self.scope.partitions(spec.partition, self.corpus.sentence_take)]
        for item in items:
            plan.items[item.item] = item
        self.by_stage[spec.name] = items

    def _lookup(self, stage: str, keys: tuple[str, ...], values: tuple[str, ...]) -> list[Item]:
        """Items of ``stage`` whose partition has ``values`` at ``keys`` (an index, built once)."""
        index = self.indexes.get((stage, keys))
        if index is None:
            index = {}
            for u in self.by_stage.get(stage, []):
                index.setdefault(tuple(u.partition.get(k, "") for k in keys), []).append(u)
            self.indexes[stage, keys] = index
        return index.get(values, [])

    def _owners(self, spec: StageSpec, part: dict[str, str], sources: dict[str, str]
                ) -> dict[str, tuple[str, Mapping[str, Any]]]:
        """What the item's partition can read, by owner: (identity, values)."""
        corpus = self.corpus
        available: dict[str, tuple[str, Mapping[str, Any]]] = {
            "take": (part.get("take", ""), corpus.takes.get(part.get("take", ""), {})),
            "sentence": (part.get("sentence", ""), corpus.sentences.get(part.get("sentence", ""), {})),
            "character": (part.get("character", ""), self.scope.characters.get(part.get("character", ""), {})),
            "corpus": ("corpus", self.corpus_context),
            "markerset": ("markerset", corpus.markerset),
            "source_digests": ("", sources),
        }
        return {owner: available[owner] for owner in OWNERS[spec.partition]}

    def _item(self, spec: StageSpec, part: dict[str, str]) -> Item:
        path = _partition_path(spec.partition, part)
        pid = f"{spec.name}/{path}"
        got = _Inputs(error=self.scope.character_errors.get(part.get("character", "")))
        for name, source in spec.inputs.items():
            if "source" in source:
                self._source_input(spec, part, name, source, got)
            else:
                self._stage_input(spec, part, pid, name, source, got)
        context, read_key = self.reads.select(spec.reads, self._owners(spec, part, got.sources))
        params = self.settings.params(spec.name, part.get("character"))
        parts = {"stage": spec.name, "version": spec.version, "params": params, "partition": part,
                 "reads": read_key, "inputs": got.digests, "libs": self.libs}
        self.sources_of[pid] = got.sources
        return Item(
            item=pid, stage=spec.name, implementation=spec.implementation, partition_kind=spec.partition,
            partition=part, params=params, inputs=got.inputs, upstream=list(dict.fromkeys(got.upstream)), key="",
            parts=parts, artifact="", outputs=list(spec.outputs), publish=spec.publish,
            output_dir=str(self.corpus.output_dir), context=context, cache=spec.cache,
            resources=dict(spec.resources), plan_error=got.error,
            artifact_dir=join_under(self.artifacts_root, spec.name, path, follow_links=False), reads=spec.reads,
        )

    def _source_input(self, spec: StageSpec, part: dict[str, str], name: str, source: dict[str, Any],
                      got: _Inputs) -> None:
        """A source file input: its path and content digest (or the plan-time error it makes)."""
        owner, _, field_name = source["source"].partition(".")
        if field_name == "blendshape_files":
            self._files_input(part, name, source, got)
            return
        path = None
        if owner == "take" and "take" in part:
            path = self.corpus.takes[part["take"]][field_name]
        elif owner == "character" and "character" in part:
            path = self.scope.characters[part["character"]].get("manifest" if field_name == "manifest" else "mesh")
        if path is None and owner == "character" and part.get("character") in self.scope.character_errors:
            got.inputs[name], got.digests[name] = {"path": None}, "unavailable"   # fails with the manifest's error
            return
        take = self.corpus.takes.get(part.get("take", ""), {})
        if path is None and owner == "take" and source.get("optional") and field_name in take:
            # the take declares none (a take without ``wav``: motion only): the input is null
            got.inputs[name], got.digests[name] = {"path": None}, "none"
            return
        if path is None:
            raise ManifestError(spec.file, f"inputs.{name}.source",
                                f"{source['source']} is not available to a {spec.partition} stage")
        got.inputs[name] = {"path": str(path)}
        try:
            got.digests[name] = got.sources[source["source"]] = self.state.file_digest(path)
        except FileNotFoundError:
            # "missing" is in the key: the item runs again once the file is there
            got.digests[name] = "missing"
            if source.get("optional") and field_name == "wav" and audio_waivable(take):
                return          # the take can do without its audio (offset_ms and ranges): ingest notes it
            reason = missing_wav_reason() if field_name == "wav" else "file not found"
            got.error = got.error or InputError(path, reason, take=part.get("take")).to_dict()
        except OSError as exc:
            got.digests[name] = "unreadable"
            got.error = got.error or InputError(path, f"cannot read: {exc.strerror or exc}",
                                                take=part.get("take")).to_dict()

    def _files_input(self, part: dict[str, str], name: str, source: dict[str, Any], got: _Inputs) -> None:
        """A list of source files (a character's sculpted blendshape targets): their paths, and
        one digest over their names and contents."""
        files = self.scope.characters.get(part.get("character", ""), {}).get("blendshape_files") or []
        got.inputs[name] = {"paths": list(files)}
        digests = []
        for file in files:
            try:
                digests.append(f"{file}:{self.state.file_digest(file)}")
            except FileNotFoundError:
                digests.append(f"{file}:missing")
                got.error = got.error or InputError(file, "file not found (named by the character's "
                                                          "blendshapes section)").to_dict()
            except OSError as exc:
                digests.append(f"{file}:unreadable")
                got.error = got.error or InputError(file, f"cannot read: {exc.strerror or exc}").to_dict()
        got.digests[name] = hashlib.sha256("\n".join(digests).encode()).hexdigest()
        got.sources[source["source"]] = got.digests[name]

    def _stage_input(self, spec: StageSpec, part: dict[str, str], pid: str, name: str, source: dict[str, Any],
                     got: _Inputs) -> None:
        """An upstream input: the item(s) it names (their output digests join the key when known)."""
        up_keys = _UP_KEYS[self.stages[source["stage"]].partition]
        optional = {"optional": True} if source.get("optional") else {}
        if source.get("all"):
            keys = tuple(k for k in part if k in up_keys and k != "take")
            matched = self._lookup(source["stage"], keys, tuple(part[k] for k in keys))
            got.inputs[name] = {"items": [u.item for u in matched], **optional}
            got.upstream.extend(u.item for u in matched)
            return
        keys = tuple(k for k in up_keys if k in part)
        matched = self._lookup(source["stage"], keys, tuple(part[k] for k in keys))
        if len(matched) != 1:
            if optional:
                return
            raise ManifestError(spec.file, f"inputs.{name}",
                                f"{pid} needs exactly one {source['stage']} item, found {len(matched)}")
        got.inputs[name] = {"item": matched[0].item, **optional}
        got.upstream.append(matched[0].item)
        got.sources.update(self.sources_of[matched[0].item])


@dataclass
class _Inputs:
    """An item's inputs as they are gathered: specs, key digests, upstream items, source digests."""

    inputs: dict[str, Any] = field(default_factory=dict)
    digests: dict[str, Any] = field(default_factory=dict)
    upstream: list[str] = field(default_factory=list)
    sources: dict[str, str] = field(default_factory=dict)
    error: dict[str, Any] | None = None       # a plan-time error: the item fails without running


_UP_KEYS = {"take": ("take",), "character": ("character",), "sentence_character": ("character", "sentence"),
            "corpus": ()}


def make_plan(
    corpus: Corpus,
    stages: dict[str, StageSpec],
    state: StateDB,
    *,
    build_dir: Path,
    selection: Selection | None = None,
    run_id: str = "",
    run_info: dict[str, Any] | None = None,
) -> Plan:
    """Expand the manifests into items in dependency order, with keys (where known) and run reasons.

    Every stage's parameters are resolved for every selected character first: a bad one raises a
    ManifestError before any item is made.
    """
    sel = selection or Selection()
    scope = _scope(corpus, stages, sel)
    loaded = {n: c for n, c in scope.characters.items() if n not in scope.character_errors}
    settings = Settings(corpus, stages, loaded)
    plan = Plan(notes=list(scope.notes))
    builder = _Builder(corpus, stages, state, scope, settings, os.path.join(str(build_dir), "artifacts"),
                       _corpus_context(corpus, scope, run_id, run_info))
    for name in _stage_order(stages):
        if name in scope.stages:
            builder.add_stage(stages[name], plan)
    _check_publish_targets(plan, stages)
    if sel.items is not None:
        _restrict_to_items(plan, sel.items)
    plan.parameters = settings.overrides({i.stage for i in plan.items.values()})
    _Decider(plan, state, sel, run_id).decide_all()
    return plan


def _check_publish_targets(plan: Plan, stages: dict[str, StageSpec]) -> None:
    """No two items publish to one path: ``qa/takes/{character}_{sentence}.html`` is one file for
    character ``a_b`` with sentence ``c`` and ``a`` with ``b_c``. Refused before anything runs,
    rather than one deliverable silently replacing the other."""
    owner: dict[str, str] = {}
    for item in plan.items.values():
        for pattern, template in item.publish.items():
            target = template.format(**item.partition)
            other = owner.setdefault(target, item.item)
            if other != item.item:
                raise ManifestError(stages[item.stage].file, f"publish.{pattern}",
                                    f"{other} and {item.item} would both publish {target}: their ids make one "
                                    "path (rename one of them)")


# ------------------------------------------------------------------------------------------
# Deciding: cached, to run (and why), or run only if an upstream output changes


class _Decider:
    """Goes through the plan in dependency order; the state database is read in bulk, once."""

    def __init__(self, plan: Plan, state: StateDB, sel: Selection, run_id: str) -> None:
        self.plan, self.state, self.sel, self.run_id = plan, state, sel, run_id
        self.outcomes: dict[str, tuple[str, str, str | None]] | None = None
        self.status: dict[str, str] = {}      # plan-time outcome: ok (cached), failed, upstream-failed

    def decide_all(self) -> None:
        for item in self.plan.items.values():
            self.decide(item)

    def decide(self, item: Item) -> None:
        if item.plan_error is not None:
            item.reason, self.status[item.item] = f"cannot run: {item.plan_error['message']}", "failed"
            return
        failed = upstream_failure(item.inputs, self.status.get)
        if failed:
            more = f" and {len(failed) - 3} more" if len(failed) > 3 else ""
            item.reason = f"{UPSTREAM_CANNOT_RUN} ({', '.join(failed[:3])}{more})"
            self.status[item.item] = "upstream-failed"
            return
        unknown = self._unknown_inputs(item)
        if unknown:
            item.fill_inputs(lambda u: self.plan.items[u].output_digest, skip=unknown)
        else:
            item.settle(lambda u: self.plan.items[u].output_digest)
        # --force forces what was selected: the named items (not what they need upstream or what
        # follows them: those run when their inputs change), else the selected stages' items
        sel = self.sel
        item.forced = sel.force and (item.item in sel.items if sel.items is not None
                                     else sel.stages is None or item.stage in sel.stages)
        if item.forced:
            item.reason = "forced"
        elif not item.cache:
            item.reason = "runs every time"
        elif item.key and os.path.isfile(os.path.join(item.artifact, META)):
            corrupt = check_artifact(item.artifact)      # one stat per file unless one changed
            if corrupt:
                item.reason = f"cached artifact is corrupt, made again: {corrupt}"
            else:
                item.cached, item.output_digest, self.status[item.item] = True, self._cached_digest(item), "ok"
        else:
            item.reason = _why(item, self.state.item(item.item), unknown)
            if not item.reason:
                item.waits_on = [u for name in unknown for u in _items_of(item.inputs[name])
                                 if not self.plan.items[u].cached]
                item.reason = _runs_if(item.waits_on)

    def _unknown_inputs(self, item: Item) -> set[str]:
        """Inputs whose upstream output is not known yet (an upstream item must run first)."""
        return {name for name, source in item.inputs.items()
                if any(not self.plan.items[u].cached for u in _items_of(source))}

    def _cached_digest(self, item: Item) -> str:
        """A cached item's output digest: from the bulk read, else its ``_meta.json`` (recorded)."""
        if self.outcomes is None:
            self.outcomes = self.state.outcomes()
        known = self.outcomes.get(item.item)
        if known is not None and known[0] == item.key and known[1] == "ok" and known[2]:
            return known[2]
        found = meta_output_digest(item.artifact)
        self.state.record_item(item.item, item.key, item.parts, "ok", self.run_id, None, found)
        return found


def _items_of(source: dict[str, Any]) -> list[str]:
    return [source["item"]] if "item" in source else list(source.get("items") or [])


def _runs_if(waits_on: list[str]) -> str:
    names = ", ".join(waits_on[:3]) + (f" and {len(waits_on) - 3} more" if len(waits_on) > 3 else "")
    return f"runs if {names} change{'s' if len(waits_on) == 1 else ''}"


def _changed(old: Mapping[str, Any], new: Mapping[str, Any], skip: Collection[str] = ()) -> list[str]:
    return sorted(k for k in set(old) | set(new) if k not in skip and old.get(k) != new.get(k))


def _why(item: Item, prev: dict[str, Any] | None, unknown: set[str]) -> str:
    """Why an item that is not cached must run; "" when only its upstream output can tell."""
    if prev is None:
        return "new"
    old, parts = prev["parts"], item.parts
    if item.key and prev["key"] == item.key:
        return _again(item, prev) or "output missing"
    if "reads" not in old:
        return "cache key made before early cutoff"
    if old.get("version") != parts["version"]:
        return f"version changed ({old.get('version')} -> {parts['version']})"
    if names := _changed(old.get("params", {}), parts["params"]):
        return f"parameter changed ({', '.join(names)})"
    if names := _changed(old.get("inputs", {}), parts["inputs"], unknown):
        return f"input changed ({', '.join(names)})"
    if old.get("libs") != parts["libs"]:
        return "library version changed"
    if names := _changed(old.get("reads", {}), parts["reads"]):
        fields = [n for n in names if n != "source_digests"]
        return f"manifest entry changed ({', '.join(fields)})" if fields else "source file changed"
    if item.key:
        return "key changed"
    # Same as last time but for upstream outputs not made yet: if they come out unchanged, the key
    # is the last one, so the item runs only if that did not leave a complete artifact.
    if again := _again(item, prev):
        return again
    return "" if os.path.isfile(os.path.join(item.artifact_dir, prev["key"], META)) else "output missing"


def _again(item: Item, prev: dict[str, Any]) -> str:
    """The reason an item with its last key runs again: it failed or was held, or was made
    without an input."""
    if prev["status"] == HELD:
        return "held last time (waits for a manual input)"
    if prev["status"] != "ok":
        return "failed last time"
    try:
        with open(os.path.join(item.artifact_dir, prev["key"], PARTIAL_META)) as fh:
            without = json.load(fh).get("without") or []
        return f"made without {', '.join(without)} last time"
    except (OSError, ValueError):
        return ""


def decide_at_run_time(item: Item, results: Mapping[str, dict[str, Any]]) -> dict[str, Any] | None:
    """Before an item is handed to a worker, with every upstream result in: the result it gets
    without running (upstream-failed or upstream-held, or cached when its inputs came out
    unchanged), or None.

    An item whose key waited for its upstream items is settled here from their output digests
    (``None`` for a failed optional one); if that artifact exists it is a cache hit: cut off.
    """
    def status_of(u: str) -> str | None:
        return results.get(u, {}).get("status")

    failed = upstream_failure(item.inputs, status_of)
    if failed:
        return {"item": item.item, "status": blocked_status(failed, status_of), "upstream": failed}
    if item.key:
        return None
    item.settle(lambda u: results[u].get("output_digest") if results.get(u, {}).get("status") == "ok" else None)
    if item.cache and not item.forced and os.path.isfile(os.path.join(item.artifact, META)) \
            and not check_artifact(item.artifact):
        return reuse_item(item.spec(), reason=CUT_OFF)
    return None


def _restrict_to_items(plan: Plan, wanted: list[str]) -> None:
    """Keep the named items, everything downstream of them, and what they need upstream."""
    unknown = [w for w in wanted if w not in plan.items]
    if unknown:
        raise ValueError(f"ITEMS: unknown item(s) {', '.join(unknown)}")
    keep = set(wanted)
    for item in plan.items.values():            # dependency order: downstream follows
        if any(u in keep for u in item.upstream):
            keep.add(item.item)
    for name in reversed(list(plan.items)):     # upstream of kept items, as they are
        if name in keep:
            keep.update(plan.items[name].upstream)
    for name in list(plan.items):
        if name not in keep:
            del plan.items[name]
