"""The manifest fields a stage reads: declared in its manifest, in its key, and all it is given.

A stage manifest lists them under ``reads:`` (``[take.sentences, take.offset_ms, markerset.head]``).
The planner puts exactly those values into the item's cache key, and the executor gives the stage
exactly those in its :class:`~pipeline.engine.item.ItemContext`: reading any other field fails
(:class:`~pipeline.engine.item.UndeclaredReadError`), so a stage cannot depend on something that
is not in its key. The partition's own identity (``take.id``, ``sentence.id``,
``character.name``) is always given: it is the partition, already in the key.

Fields, by the partitions that can read them:

- ``take.<field>`` (``take``, ``sentence_character``): ``c3d``, ``wav`` (absolute paths),
  ``sentences``, ``ranges``, ``offset_ms``, ``neutral_frame``;
- ``sentence.text`` (``sentence_character``);
- ``character.<field>`` (``character``, ``sentence_character``): any top-level key of the
  character manifest (``schemas/character.schema.json``, ``parameters`` aside: those reach the
  stage as ``ctx.params``), with ``mesh`` and ``manifest`` as absolute paths;
- ``markerset`` or ``markerset.<labels|head|groups>`` (every partition);
- ``source_digests`` (all but ``corpus``): the content digests of the source files behind the item;
- ``corpus.<field>`` (``corpus``): ``corpus`` (the name), ``manifest``, ``output_dir``,
  ``sentences``, ``takes``, ``characters``, and the run's own facts ``run_id``, ``started_at``,
  ``command``, ``code_version``, ``manifest_digest``, which only a stage with ``cache: false``
  may read (they change on every run).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from functools import cache
from pathlib import Path
from typing import Any

from pipeline.engine.identity import digest
from pipeline.errors import ManifestError

__all__ = ["IDENTITY", "OWNERS", "RUN_FIELDS", "ReadsSelector", "check_reads"]

IDENTITY = {"take": "id", "sentence": "id", "character": "name"}
OWNERS = {
    "take": ("take", "markerset", "source_digests"),
    "character": ("character", "markerset", "source_digests"),
    "sentence_character": ("take", "sentence", "character", "markerset", "source_digests"),
    "corpus": ("corpus", "markerset"),
}
RUN_FIELDS = frozenset({"run_id", "started_at", "command", "code_version", "manifest_digest"})
_FIELDS = {
    "take": frozenset({"c3d", "wav", "sentences", "ranges", "offset_ms", "neutral_frame"}),
    "sentence": frozenset({"text"}),
    "markerset": frozenset({"name", "labels", "head", "drive", "ignore", "mouth", "roles", "neutral", "groups"}),
    "corpus": frozenset({"corpus", "manifest", "output_dir", "sentences", "takes", "characters"}) | RUN_FIELDS,
}
_WHOLE = frozenset({"markerset", "source_digests"})   # owners read as a whole


@cache
def _character_fields() -> frozenset[str]:
    schema = Path(__file__).resolve().parents[2] / "schemas" / "character.schema.json"
    names = set(json.loads(schema.read_text()).get("properties", {})) if schema.is_file() else set()
    return frozenset((names | {"manifest", "mesh"}) - {"parameters"})


def _known(owner: str) -> frozenset[str]:
    return _character_fields() if owner == "character" else _FIELDS.get(owner, frozenset())


def check_reads(reads: Any, *, partition: str, cache: bool, file: Path) -> tuple[str, ...]:
    """The ``reads:`` list of a stage manifest, checked against what its partition can read."""
    out: list[str] = []
    for i, entry in enumerate(reads or []):
        where = f"reads[{i}]"
        owner, _, name = str(entry).partition(".")
        if owner not in OWNERS[partition]:
            readable = ", ".join(OWNERS[partition])
            raise ManifestError(file, where, f"a {partition} stage cannot read {entry!r}; it reads from {readable}")
        if owner in _WHOLE and name and (owner == "source_digests" or name not in _FIELDS[owner]):
            raise ManifestError(file, where, f"unknown field {entry!r}; expected {owner}"
                                + (f" or {owner}.<{'|'.join(sorted(_FIELDS[owner]))}>" if owner in _FIELDS else ""))
        if owner not in _WHOLE and name not in _known(owner):
            known = ", ".join(sorted(_known(owner)))
            raise ManifestError(file, where, f"unknown field {entry!r}; {owner} fields: {known}")
        if owner == "corpus" and name in RUN_FIELDS and cache:
            raise ManifestError(file, where, f"{entry} changes on every run: only a stage with cache: false "
                                "may read it")
        out.append(str(entry))
    return tuple(dict.fromkeys(out))


class ReadsSelector:
    """Builds an item's context (the declared fields) and its key part (a digest per field).

    Values and digests are remembered per owner (``take`` T003, ``sentence`` S0042, ...), so a
    field shared by many items is copied and hashed once.
    """

    def __init__(self) -> None:
        self._digests: dict[tuple[str, str], str] = {}
        self._views: dict[tuple[str, str, tuple[str, ...]], dict[str, Any]] = {}

    def select(self, reads: Sequence[str], owners: Mapping[str, tuple[str, Mapping[str, Any]]]
               ) -> tuple[dict[str, dict[str, Any]], dict[str, str]]:
        """``owners``: owner -> (its identity, its values). Returns (context, key part)."""
        wanted: dict[str, list[str]] = {owner: [] for owner in owners}
        key: dict[str, str] = {}
        for entry in reads:
            owner, _, name = entry.partition(".")
            ident, values = owners[owner]
            if owner in _WHOLE and not name:
                wanted[owner].extend(values)
                key[entry] = self._digest(entry, ident, dict(values))
            else:
                wanted[owner].append(name)
                key[entry] = self._digest(entry, ident, values.get(name))
        context = {owner: self._view(owner, ident, values, wanted[owner])
                   for owner, (ident, values) in owners.items()}
        return context, key

    def _digest(self, entry: str, ident: str, value: Any) -> str:
        if entry == "source_digests":         # different for every item: nothing to share
            return digest(value)[:16]
        memo = (entry, ident)
        found = self._digests.get(memo)
        if found is None:
            found = self._digests[memo] = digest(value)[:16]
        return found

    def _view(self, owner: str, ident: str, values: Mapping[str, Any], names: list[str]) -> dict[str, Any]:
        identity = IDENTITY.get(owner)
        fields = tuple(dict.fromkeys(([identity] if identity else []) + names))
        if owner == "source_digests":
            return {name: values[name] for name in fields if name in values}
        memo = (owner, ident, fields)
        view = self._views.get(memo)
        if view is None:
            view = self._views[memo] = {name: values.get(name) for name in fields}
        return view
