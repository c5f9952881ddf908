"""What makes an item what it is: its cache key, and the digest of what it made.

An item's key is the sha256 of canonical JSON over its *parts*: the stage name and version, the
resolved parameters, the partition, the manifest fields the stage declares it reads (``reads:``),
the digests of its inputs and the versions of the key libraries. The digest of an input is the
content digest of a source file, or the **output digest** of the upstream item: a sha256 over
that item's artifact files (relative names, sizes and bytes; ``_meta.json`` and
``_partial.json`` left out). Keying on what an upstream item made rather than on its key is early
cutoff, as in Bazel or Shake: an upstream item that runs again and makes the same bytes leaves
every item below it cached.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
from pathlib import Path
from typing import Any

__all__ = [
    "HELD_META",
    "KEY_LIBRARIES",
    "META",
    "PARTIAL_META",
    "digest",
    "item_key",
    "library_versions",
    "meta_output_digest",
    "output_digest",
]

KEY_LIBRARIES = ("numpy", "scipy", "ezc3d", "usd-core", "OpenEXR")
META = "_meta.json"             # written last: the artifact folder is complete (a cache hit)
PARTIAL_META = "_partial.json"  # instead of _meta.json: made without a failed optional upstream
HELD_META = "_held.json"        # instead of _meta.json: the item waits for a person (WaitingForInput)
_NOT_OUTPUT = frozenset({META, PARTIAL_META, HELD_META})


def digest(obj: Any) -> str:
    """sha256 of ``obj`` as canonical JSON (sorted keys, no spaces)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def item_key(parts: dict[str, Any]) -> str:
    """The cache key of an item with these parts (24 hex digits: the artifact folder's name)."""
    return digest(parts)[:24]


def library_versions() -> dict[str, str]:
    """Installed versions of the libraries whose upgrade changes outputs (part of every key)."""
    versions = {}
    for name in KEY_LIBRARIES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


def output_digest(folder: str | Path, chunk: int = 1 << 20) -> str:
    """sha256 over every file under ``folder`` but the metadata: relative name, size, bytes.

    Files are taken in the order of their relative POSIX names, so the digest does not depend on
    the file system's listing order.
    """
    root = Path(folder)
    files = []
    for dirpath, _dirs, names in os.walk(root):
        for name in names:
            path = Path(dirpath) / name
            rel = path.relative_to(root).as_posix()
            if rel not in _NOT_OUTPUT:
                files.append((rel, path))
    h = hashlib.sha256()
    for rel, path in sorted(files):
        h.update(f"{rel}\0{path.stat().st_size}\0".encode())
        with open(path, "rb") as fh:
            while block := fh.read(chunk):
                h.update(block)
    return h.hexdigest()


def meta_output_digest(artifact: str | Path) -> str:
    """The output digest an artifact folder's ``_meta.json`` records (hashed again if it has none)."""
    try:
        with open(os.path.join(artifact, META)) as fh:
            recorded = json.load(fh).get("output_digest")
    except (OSError, ValueError):
        recorded = None
    return recorded if isinstance(recorded, str) and recorded else output_digest(artifact)
