"""Expanding manifests into work items, with cache keys and the reason each item must run.

An item is one stage on one partition, named ``<stage>/<partition path>``: ``clean/T003``,
``rig/serpent``, ``retarget/serpent/S0042``, ``qa/corpus``. Its cache key is the sha256 of
canonical JSON over the stage name and version, its resolved parameters, the partition and its
manifest entry, the digests of its inputs (content hashes of source files, keys of upstream items)
and the versions of the key libraries. Items exchange paths and small metadata only.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.engine.executor import PARTIAL_META
from pipeline.engine.manifests import Corpus, StageSpec, load_yaml, validate
from pipeline.engine.state import StateDB
from pipeline.errors import InputError, ManifestError, PipelineError
from pipeline.params import StageParams

__all__ = ["Item", "Plan", "Selection", "corpus_stage_params", "library_versions", "make_plan", "params_class",
           "parse_sentence_selector", "resolve_params"]

KEY_LIBRARIES = ("numpy", "scipy", "ezc3d", "usd-core", "OpenEXR")
PARTITIONS = frozenset({"take", "character", "sentence_character", "corpus"})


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
    key: str
    parts: dict[str, Any]
    artifact: str
    outputs: list[str]
    publish: dict[str, str]
    output_dir: str
    context: dict[str, Any]
    cache: bool = True
    resources: dict[str, float] = field(default_factory=dict)   # dask worker resources it holds
    reason: str = ""                # why it must run; "" when cached
    cached: bool = False
    plan_error: dict[str, Any] | None = None

    def spec(self) -> dict[str, Any]:
        """The part a worker needs."""
        return {
            "item": self.item, "stage": self.stage, "implementation": self.implementation,
            "partition": self.partition, "params": self.params, "inputs": self.inputs,
            "key": self.key, "parts": self.parts, "artifact": self.artifact, "outputs": self.outputs,
            "publish": self.publish, "output_dir": self.output_dir, "context": self.context,
            "cache": self.cache, "force": self.reason in ("forced", "upstream forced"),
        }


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

    def to_run(self) -> list[Item]:
        return [it for it in self.items.values() if not it.cached]


def library_versions() -> dict[str, str]:
    versions = {}
    for name in KEY_LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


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


def _load_character(name: str, path: Path) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """The character manifest as a dict with paths resolved, or a plan-time error."""
    try:
        doc = load_yaml(path)
        schema = Path(__file__).resolve().parents[2] / "schemas" / "character.schema.json"
        if schema.is_file():
            validate(doc, "character.schema.json", path)
        if not isinstance(doc, dict) or not isinstance(doc.get("mesh"), str):
            raise ManifestError(path, "mesh", "expected the mesh file name (a string)")
        mesh = (path.parent / doc["mesh"]).resolve()
        return {**doc, "name": name, "manifest": str(path), "mesh": str(mesh)}, None
    except PipelineError as exc:
        return {"name": name, "manifest": str(path)}, exc.to_dict()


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
    """Expand the manifests into items in dependency order, with keys and run reasons."""
    sel = selection or Selection()
    plan = Plan()
    libs = library_versions()

    sentence_ids = [sid for sid in corpus.sentences if sid in corpus.sentence_take]
    unrecorded = [sid for sid in corpus.sentences if sid not in corpus.sentence_take]
    if unrecorded:
        plan.notes.append(f"{len(unrecorded)} sentence(s) are in no take and are skipped: {', '.join(unrecorded[:5])}")
    if sel.sentences is not None:
        chosen = set(sel.sentences)
        sentence_ids = [sid for sid in sentence_ids if sid in chosen]
        spoken = {corpus.sentence_take[s] for s in sentence_ids}
        take_ids = [tid for tid in corpus.takes if tid in spoken]
    else:
        take_ids = list(corpus.takes)

    character_names = list(corpus.characters)
    if sel.characters is not None:
        unknown = [c for c in sel.characters if c not in corpus.characters]
        if unknown:
            raise ManifestError(corpus.file, "characters", f"CHARACTER {', '.join(unknown)} is not in this corpus; "
                                f"known: {', '.join(character_names)}")
        character_names = [c for c in character_names if c in sel.characters]

    characters: dict[str, dict[str, Any]] = {}
    character_errors: dict[str, dict[str, Any]] = {}
    for name in character_names:
        characters[name], error = _load_character(name, corpus.characters[name])
        if error is not None:
            character_errors[name] = error

    wanted_stages = set(stages)
    if sel.stages is not None:
        unknown = [s for s in sel.stages if s not in stages]
        if unknown:
            raise ManifestError(corpus.file, "",
                                f"STAGE {', '.join(unknown)} unknown; stages: {', '.join(sorted(stages))}")
        wanted_stages = set()
        todo = list(sel.stages)
        while todo:
            name = todo.pop()
            if name not in wanted_stages:
                wanted_stages.add(name)
                todo.extend(stages[name].upstream())

    def partitions(kind: str) -> list[dict[str, str]]:
        if kind == "take":
            return [{"take": t} for t in take_ids]
        if kind == "character":
            return [{"character": c} for c in character_names]
        if kind == "sentence_character":
            return [{"character": c, "sentence": s, "take": corpus.sentence_take[s]}
                    for c in character_names for s in sentence_ids]
        return [{}]

    def partition_path(kind: str, part: dict[str, str]) -> str:
        if kind == "take":
            return part["take"]
        if kind == "character":
            return part["character"]
        if kind == "sentence_character":
            return f"{part['character']}/{part['sentence']}"
        return "corpus"

    by_stage: dict[str, list[Item]] = {}
    artifacts_root = os.path.join(str(build_dir), "artifacts")
    indexes: dict[tuple[str, tuple[str, ...]], dict[tuple[str, ...], list[Item]]] = {}

    context_digests: dict[str, str] = {}

    def context_digest(key_context: dict[str, Any], part: dict[str, str], kind: str) -> str:
        """The digest of an item's manifest context: the same for every stage and character on one
        take and sentence, so it is computed once per (take, sentence)."""
        memo = f"{kind == 'corpus'}/{part.get('take')}/{part.get('sentence')}"
        digest = context_digests.get(memo)
        if digest is None:
            digest = context_digests[memo] = _digest(key_context)
        return digest

    def lookup(stage: str, keys: tuple[str, ...], values: tuple[str, ...]) -> list[Item]:
        """Items of ``stage`` whose partition has ``values`` at ``keys`` (an index, built once)."""
        index = indexes.get((stage, keys))
        if index is None:
            index = {}
            for u in by_stage.get(stage, []):
                index.setdefault(tuple(u.partition.get(k, "") for k in keys), []).append(u)
            indexes[stage, keys] = index
        return index.get(values, [])
    corpus_context = {
        "run_id": run_id,
        "output_dir": str(corpus.output_dir),
        "corpus": corpus.name,
        "manifest": str(corpus.file),
        "sentences": [corpus.sentences[s] for s in sentence_ids],
        "takes": [corpus.takes[t] for t in take_ids],
        "characters": character_names,
        "output": corpus.output,
        **(run_info or {}),
    }

    sources_of: dict[str, dict[str, str]] = {}   # item -> content digests of its source files
    for stage_name in _stage_order(stages):
        if stage_name not in wanted_stages:
            continue
        spec = stages[stage_name]
        items_here: list[Item] = []
        for part in partitions(spec.partition):
            pid = f"{stage_name}/{partition_path(spec.partition, part)}"
            layers = [(spec.file, "parameters", spec.parameters),
                      (corpus.file, f"stage_parameters.{stage_name}", corpus.stage_parameters.get(stage_name, {}))]
            context: dict[str, Any] = {"markerset": corpus.markerset, "output": corpus.output}
            key_context: dict[str, Any] = {}
            plan_error: dict[str, Any] | None = None
            if "take" in part:
                take = corpus.takes[part["take"]]
                context["take"] = take
                key_context["take"] = {k: v for k, v in take.items() if k not in ("c3d", "wav")}
            if "sentence" in part:
                context["sentence"] = corpus.sentences[part["sentence"]]
                key_context["sentence"] = context["sentence"]
            if "character" in part:
                character = characters[part["character"]]
                context["character"] = character
                overrides = (character.get("parameters") or {}).get(stage_name, {})
                if overrides:
                    layers.append((character.get("manifest", ""), f"parameters.{stage_name}", overrides))
                if part["character"] in character_errors:
                    plan_error = character_errors[part["character"]]
            if spec.partition == "corpus":
                context["corpus"] = corpus_context
                key_context["corpus"] = {k: corpus_context[k] for k in ("sentences", "takes", "characters")}
                key_context["corpus"]["takes"] = [{k: v for k, v in t.items() if k not in ("c3d", "wav")}
                                                  for t in corpus_context["takes"]]
            else:
                key_context["output"] = corpus.output

            params = resolve_params(spec, layers)
            inputs: dict[str, Any] = {}
            input_digests: dict[str, Any] = {}
            upstream: list[str] = []
            sources: dict[str, str] = {}       # the source files behind this item, by role
            for name, source in spec.inputs.items():
                if "source" in source:
                    owner, _, field_name = source["source"].partition(".")
                    path = None
                    if owner == "take" and "take" in part:
                        path = corpus.takes[part["take"]][field_name]
                    elif owner == "character" and "character" in part:
                        ch = characters[part["character"]]
                        path = ch.get("manifest" if field_name == "manifest" else "mesh")
                    if path is None and owner == "character" and part.get("character") in character_errors:
                        inputs[name] = {"path": None}          # the item fails with the manifest's error
                        input_digests[name] = "unavailable"
                        continue
                    if path is None:
                        raise ManifestError(spec.file, f"inputs.{name}.source",
                                            f"{source['source']} is not available to a {spec.partition} stage")
                    inputs[name] = {"path": str(path)}
                    try:
                        input_digests[name] = sources[source["source"]] = state.file_digest(path)
                    except FileNotFoundError:
                        input_digests[name] = "missing"
                        plan_error = plan_error or InputError(path, "file not found", take=part.get("take")).to_dict()
                    except OSError as exc:
                        input_digests[name] = "unreadable"
                        plan_error = plan_error or InputError(path, f"cannot read: {exc.strerror or exc}").to_dict()
                    continue
                up_spec = stages[source["stage"]]
                up_keys = up_spec_keys(up_spec.partition)
                if source.get("all"):
                    keys = tuple(k for k in part if k in up_keys and k != "take")
                    matched = lookup(source["stage"], keys, tuple(part[k] for k in keys))
                    inputs[name] = {"items": [u.item for u in matched],
                                    **({"optional": True} if source.get("optional") else {})}
                    input_digests[name] = [u.key for u in matched]
                    upstream.extend(u.item for u in matched)
                    continue
                keys = tuple(k for k in up_keys if k in part)
                matched = lookup(source["stage"], keys, tuple(part[k] for k in keys))
                if len(matched) != 1:
                    if source.get("optional"):
                        continue
                    raise ManifestError(spec.file, f"inputs.{name}",
                                        f"{pid} needs exactly one {source['stage']} item, found {len(matched)}")
                inputs[name] = {"item": matched[0].item, **({"optional": True} if source.get("optional") else {})}
                input_digests[name] = matched[0].key
                upstream.append(matched[0].item)
                sources.update(sources_of[matched[0].item])

            parts = {
                "stage": stage_name,
                "version": spec.version,
                "params": params,
                "partition": part,
                "context": context_digest(key_context, part, spec.partition),
                "inputs": input_digests,
                "libs": libs,
            }
            key = _digest(parts)[:24]
            artifact = os.path.join(artifacts_root, stage_name, partition_path(spec.partition, part), key)
            item = Item(
                item=pid, stage=stage_name, implementation=spec.implementation,
                partition_kind=spec.partition, partition=part, params=params, inputs=inputs,
                upstream=list(dict.fromkeys(upstream)), key=key, parts=parts, artifact=str(artifact),
                outputs=list(spec.outputs), publish=spec.publish, output_dir=str(corpus.output_dir),
                context=context, cache=spec.cache, resources=dict(spec.resources), plan_error=plan_error,
            )
            if sources:
                context["source_digests"] = sources_of[pid] = sources
            else:
                sources_of[pid] = sources
            item.cached, item.reason = _reason(item, state, sel)
            items_here.append(item)
            plan.items[pid] = item
        by_stage[stage_name] = items_here

    if sel.items is not None:
        _restrict_to_items(plan, sel.items)
    # An item downstream of one that runs must run too (its upstream key already changed, unless
    # the rerun is forced with identical inputs): propagate so plan and run agree.
    for item in plan.items.values():
        if item.cached and any(not plan.items[u].cached for u in item.upstream if u in plan.items):
            if sel.force:
                item.cached, item.reason = False, "upstream forced"
    return plan


def params_class(spec: StageSpec) -> type[StageParams] | None:
    """The stage module's ``Params`` class (the one home of its parameters), if it declares one."""
    cls = getattr(importlib.import_module(spec.implementation), "Params", None)
    return cls if isinstance(cls, type) and issubclass(cls, StageParams) else None


def resolve_params(spec: StageSpec, layers: list[tuple[Any, str, dict[str, Any]]]) -> dict[str, Any]:
    """The stage's parameters: its class's defaults, overridden layer by layer (file, key path,
    values), each layer checked against the class so an error names its file and key."""
    memo = (spec.name, spec.implementation, json.dumps(layers, sort_keys=True, default=str))
    if memo not in _RESOLVED:
        _RESOLVED[memo] = _resolve_params(spec, layers)
    return dict(_RESOLVED[memo])


_RESOLVED: dict[tuple[str, str, str], dict[str, Any]] = {}


def _resolve_params(spec: StageSpec, layers: list[tuple[Any, str, dict[str, Any]]]) -> dict[str, Any]:
    cls = params_class(spec)
    merged: dict[str, Any] = {}
    for file, key, values in layers:
        if cls is not None and values:
            cls.from_mapping(values, file=file, key=key)
        merged.update(values or {})
    if cls is None:
        return merged
    return cls.from_mapping(merged, file=spec.file, key="parameters").to_dict()


def corpus_stage_params(corpus: Corpus, stages: dict[str, StageSpec], stage: str) -> Any:
    """The typed parameters a corpus run gives ``stage`` (before any character's overrides): what
    the single-item commands (``align --corpus``, ``clean --corpus``) use."""
    if stage not in stages:
        raise ManifestError(corpus.file, "", f"no stage {stage!r}; stages: {', '.join(sorted(stages))}")
    spec = stages[stage]
    layers = [(spec.file, "parameters", spec.parameters),
              (corpus.file, f"stage_parameters.{stage}", corpus.stage_parameters.get(stage, {}))]
    resolved = resolve_params(spec, layers)
    cls = params_class(spec)
    return cls.from_mapping(resolved, file=spec.file) if cls is not None else resolved


def up_spec_keys(kind: str) -> tuple[str, ...]:
    return {"take": ("take",), "character": ("character",),
            "sentence_character": ("character", "sentence"), "corpus": ()}[kind]


def _reason(item: Item, state: StateDB, sel: Selection) -> tuple[bool, str]:
    """(cached, reason to run). The state database is read only for items that must run."""
    if item.plan_error is not None:
        return False, f"cannot run: {item.plan_error['message']}"
    forced = sel.force and (sel.stages is None or item.stage in sel.stages)
    if forced:
        return False, "forced"
    if not item.cache:
        return False, "runs every time"
    if os.path.isfile(os.path.join(item.artifact, "_meta.json")):
        return True, ""
    prev = state.item(item.item)
    if prev is None:
        return False, "new"
    if prev["key"] == item.key:
        if prev["status"] != "ok":
            return False, "failed last time"
        try:
            with open(os.path.join(item.artifact, PARTIAL_META)) as fh:
                without = json.load(fh).get("without") or []
            return False, f"made without {', '.join(without)} last time"
        except (OSError, ValueError):
            return False, "output missing"
    old = prev["parts"]
    if old.get("version") != item.parts["version"]:
        return False, f"version changed ({old.get('version')} -> {item.parts['version']})"
    if old.get("params") != item.parts["params"]:
        names = sorted(k for k in set(old.get("params", {})) | set(item.params)
                       if old.get("params", {}).get(k) != item.params.get(k))
        return False, f"parameter changed ({', '.join(names)})"
    if old.get("inputs") != item.parts["inputs"]:
        names = sorted(k for k in set(old.get("inputs", {})) | set(item.parts["inputs"])
                       if old.get("inputs", {}).get(k) != item.parts["inputs"].get(k))
        return False, f"input changed ({', '.join(names)})"
    if old.get("libs") != item.parts["libs"]:
        return False, "library version changed"
    if old.get("context") != item.parts["context"]:
        return False, "manifest entry changed"
    return False, "key changed"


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
