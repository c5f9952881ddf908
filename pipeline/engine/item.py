"""What a stage sees of one work item.

The engine builds an :class:`ItemContext` for every item and calls the stage module's
``run_item(ctx)``. The stage reads its inputs from ``ctx.inputs``, writes every declared output
into ``ctx.out_dir`` (a fresh temporary folder the engine renames into the cache when the item
succeeds) and returns a small JSON-able dict of summary figures. Stage code never imports dask.

Partitions:

- ``take``: ``ctx.take`` is the take's corpus entry (``id``, ``c3d``, ``wav`` as absolute paths,
  ``sentences`` as a list of sentence ids, optional ``ranges``, ``offset_ms``, ...);
- ``character``: ``ctx.character`` is the resolved character manifest (paths absolute);
- ``sentence_character``: ``ctx.sentence`` (``id``, ``text``), ``ctx.take`` and ``ctx.character``;
- ``corpus``: all of the above lists are in ``ctx.corpus``.

``ctx.inputs`` maps each declared input name to a path: a source file, or the artifact folder
of the upstream item it names (for ``corpus`` partitions, a list of folders).

``ctx.take``, ``ctx.sentence``, ``ctx.character``, ``ctx.corpus``, ``ctx.markerset`` and
``ctx.source_digests`` hold only the fields the stage manifest declares under ``reads:``
(:mod:`pipeline.engine.reads`), plus the partition's identity (``id``, ``name``): they are
:class:`Declared` mappings, and reading any other field raises :class:`UndeclaredReadError`,
``.get`` with a default included, so that nothing a stage reads is missing from its cache key.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Declared", "ItemContext", "UndeclaredReadError"]


class UndeclaredReadError(RuntimeError):
    """A stage read a manifest field its stage manifest does not declare under ``reads:``."""


class Declared(Mapping[str, Any]):
    """The declared fields of one context entry (``take``, ``markerset``, ...), read-only.

    Reading an undeclared field raises :class:`UndeclaredReadError`, also through ``get`` and
    ``in``; the mapping is true even when empty, so ``ctx.markerset or {}`` cannot slip past.
    With ``whole`` (``reads: [source_digests]``, ``[markerset]``) every field is declared: the
    mapping behaves as a plain dict.
    """

    __slots__ = ("_owner", "_stage", "_values", "_whole")

    def __init__(self, owner: str, values: Mapping[str, Any], stage: str = "", *, whole: bool = False) -> None:
        self._owner, self._values, self._stage, self._whole = owner, dict(values), stage, whole

    def __getitem__(self, name: str) -> Any:
        try:
            return self._values[name]
        except KeyError:
            if self._whole:
                raise
            declared = ", ".join(f"{self._owner}.{n}" for n in self._values) or "none"
            raise UndeclaredReadError(
                f"stage {self._stage or '?'} read {self._owner}.{name}, which its stage manifest does not "
                f"declare: add it to reads: (declared here: {declared})") from None

    def get(self, name: str, default: Any = None) -> Any:
        if self._whole:
            return self._values.get(name, default)
        return self[name]       # an undeclared field raises, whatever the default

    def __contains__(self, name: object) -> bool:
        if not isinstance(name, str):
            return False
        if self._whole:
            return name in self._values
        self[name]              # an undeclared field raises
        return True

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __bool__(self) -> bool:
        return True

    def __repr__(self) -> str:
        return f"Declared({self._owner!r}, {self._values!r})"


@dataclass(frozen=True)
class ItemContext:
    item: str                      # e.g. "retarget/serpent/S0042"
    stage: str
    partition: dict[str, str]      # e.g. {"character": "serpent", "sentence": "S0042"}
    params: Any                    # the stage's typed ``Params`` (pipeline.params), checked
    inputs: dict[str, Any]         # name -> Path (or list of Paths for corpus partitions)
    out_dir: Path
    markerset: Mapping[str, Any] = field(default_factory=dict)  # labels, head, groups (as declared)
    take: Mapping[str, Any] | None = None
    sentence: Mapping[str, Any] | None = None
    character: Mapping[str, Any] | None = None
    corpus: Mapping[str, Any] | None = None
    # content digests of the source files behind the item (take.c3d, take.wav,
    # character.manifest, character.mesh), as the planner hashed them: no stage re-reads them
    source_digests: Mapping[str, str] = field(default_factory=dict)
    # the corpus's output folder, where the engine publishes deliverables (a stage that links to
    # what upstream items published, like the take pages, looks there; it never writes there)
    output_dir: Path | None = None
    # the item's cache key: the identity of everything it was made from (QA compares runs by it)
    key: str = ""
