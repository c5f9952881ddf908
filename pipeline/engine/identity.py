"""What makes an item what it is: its cache key, and the digest of what it made.

An item's key is the sha256 of canonical JSON over its *parts*: the stage name and version, the
resolved parameters, the partition, the manifest fields the stage declares it reads (``reads:``),
the digests of its inputs and the versions of the key libraries. The digest of an input is the
content digest of a source file, or the **output digest** of the upstream item: a sha256 over
that item's artifact files (relative names, sizes and bytes; ``_meta.json`` and
``_partial.json`` left out). Keying on what an upstream item made rather than on its key is early
cutoff, as in Bazel or Shake: an upstream item that runs again and makes the same bytes leaves
every item below it cached.

``_meta.json`` also records every artifact file's sha256, size and mtime
(:func:`hash_files`), and :func:`check_artifact` compares a folder with that record before it is
reused or published: a file whose size differs, or whose mtime differs and whose bytes no longer
hash the same, is corrupt (a truncated ``clean.npz``, an edited file), and the item is made
again. Only a file whose mtime changed is read again, so checking a cached corpus costs one
``stat`` per file.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
from pathlib import Path
from typing import Any

__all__ = [
    "FILES_KEY",
    "HELD_META",
    "KEY_LIBRARIES",
    "META",
    "PARTIAL_META",
    "check_artifact",
    "digest",
    "hash_files",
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
FILES_KEY = "files"             # in _meta.json: {relative name: {"sha256", "size", "mtime_ns"}}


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


def _artifact_files(root: str | Path) -> dict[str, os.DirEntry[str]]:
    """Every file under ``root`` but the metadata, by relative POSIX name (as ``os.walk`` finds
    them: a symlink to a folder is not followed). Plain strings and ``scandir``: this runs once
    per cached item on every plan."""
    found: dict[str, os.DirEntry[str]] = {}
    stack = [("", os.fspath(root))]
    while stack:
        prefix, folder = stack.pop()
        with os.scandir(folder) as entries:
            for entry in entries:
                rel = prefix + entry.name
                if entry.is_dir():
                    if not entry.is_symlink():
                        stack.append((rel + "/", entry.path))
                elif rel not in _NOT_OUTPUT:
                    found[rel] = entry
    return found


def hash_files(folder: str | Path, chunk: int = 1 << 20) -> tuple[str, dict[str, dict[str, Any]]]:
    """The output digest of ``folder`` and every file's ``{"sha256", "size", "mtime_ns"}``, in one
    read of each file.

    The output digest is a sha256 over every file but the metadata: relative name, size, bytes.
    """
    h = hashlib.sha256()
    record: dict[str, dict[str, Any]] = {}
    files = _artifact_files(folder)
    for rel in sorted(files):          # by relative name: not the file system's listing order
        path = files[rel].path
        st = os.stat(path)
        h.update(f"{rel}\0{st.st_size}\0".encode())
        one = hashlib.sha256()
        with open(path, "rb") as fh:
            while block := fh.read(chunk):
                h.update(block)
                one.update(block)
        record[rel] = {"sha256": one.hexdigest(), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    return h.hexdigest(), record


def output_digest(folder: str | Path) -> str:
    """sha256 over every file under ``folder`` but the metadata: relative name, size, bytes."""
    return hash_files(folder)[0]


def _file_sha256(path: str, chunk: int = 1 << 20) -> str:
    one = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            one.update(block)
    return one.hexdigest()


def check_artifact(folder: str | Path, meta_name: str = META) -> str:
    """What is wrong with a complete artifact folder, or "" when it is as its metadata records.

    Every file ``_meta.json`` lists must be there with its size; one whose mtime changed is
    hashed again and must have its sha256; no other file may be there. A folder from before the
    per-file record is hashed whole and compared with its recorded output digest (and, when it
    matches, its ``_meta.json`` gains the record, so the next check is one ``stat`` per file).
    The answer names the file and the cause.
    """
    root = os.fspath(folder)
    meta_path = os.path.join(root, meta_name)
    try:
        with open(meta_path) as fh:
            meta = json.load(fh)
        if not isinstance(meta, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as exc:
        return f"{meta_path} is unreadable ({exc})"
    record = meta.get(FILES_KEY)
    if not isinstance(record, dict):
        return _check_whole(Path(root), Path(meta_path), meta)
    try:
        present = _artifact_files(root)
    except OSError as exc:
        return f"{root} is unreadable ({exc.strerror or exc})"
    extra = sorted(set(present) - set(record))
    if extra:
        return f"{os.path.join(root, extra[0])} is not in {meta_name}'s record of the artifact's files"
    for rel, want in sorted(record.items()):
        path = os.path.join(root, rel)
        entry = present.get(rel)
        if entry is None:
            return f"{path} is missing"
        try:
            st = entry.stat()
        except OSError as exc:
            return f"{path} is unreadable ({exc.strerror or exc})"
        if st.st_size != want.get("size"):
            return f"{path} is {st.st_size} bytes, {want.get('size')} when it was made (truncated or overwritten)"
        if st.st_mtime_ns != want.get("mtime_ns"):
            try:
                same = _file_sha256(path) == want.get("sha256")
            except OSError as exc:
                return f"{path} is unreadable ({exc.strerror or exc})"
            if not same:
                return f"{path} was changed after it was made (its sha256 differs from {meta_name}'s)"
    return ""


def _check_whole(root: Path, meta_path: Path, meta: dict[str, Any]) -> str:
    """An artifact recorded before per-file digests: its output digest, then the record added."""
    try:
        found, record = hash_files(root)
    except OSError as exc:
        return f"{root} is unreadable ({exc.strerror or exc})"
    recorded = meta.get("output_digest")
    if isinstance(recorded, str) and recorded and found != recorded:
        return f"{root}: its files differ from the output digest {meta_path.name} records"
    tmp = meta_path.with_name(f".{meta_path.name}.{os.getpid()}.part")
    try:        # best effort: without the record, the next check hashes the folder again
        tmp.write_text(json.dumps({**meta, FILES_KEY: record, "output_digest": found}, indent=1, sort_keys=True))
        os.replace(tmp, meta_path)
    except OSError:
        tmp.unlink(missing_ok=True)
    return ""


def meta_output_digest(artifact: str | Path) -> str:
    """The output digest an artifact folder's ``_meta.json`` records (hashed again if it has none)."""
    try:
        with open(os.path.join(artifact, META)) as fh:
            recorded = json.load(fh).get("output_digest")
    except (OSError, ValueError):
        recorded = None
    return recorded if isinstance(recorded, str) and recorded else output_digest(artifact)
