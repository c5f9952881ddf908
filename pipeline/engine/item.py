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
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["ItemContext"]


@dataclass(frozen=True)
class ItemContext:
    item: str                      # e.g. "retarget/serpent/S0042"
    stage: str
    partition: dict[str, str]      # e.g. {"character": "serpent", "sentence": "S0042"}
    params: Any                    # the stage's typed ``Params`` (pipeline.params), or a dict
    inputs: dict[str, Any]         # name -> Path (or list of Paths for corpus partitions)
    out_dir: Path
    markerset: dict[str, Any] = field(default_factory=dict)  # labels, head, groups
    take: dict[str, Any] | None = None
    sentence: dict[str, Any] | None = None
    character: dict[str, Any] | None = None
    corpus: dict[str, Any] | None = None
    # content digests of the source files behind the item (take.c3d, take.wav,
    # character.manifest, character.mesh), as the planner hashed them: no stage re-reads them
    source_digests: dict[str, str] = field(default_factory=dict)
    # the corpus's output folder, where the engine publishes deliverables (a stage that links to
    # what upstream items published, like the take pages, looks there; it never writes there)
    output_dir: Path | None = None
    # the item's cache key: the identity of everything it was made from (QA compares runs by it)
    key: str = ""
