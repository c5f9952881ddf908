"""The engine's small state database under ``build/``: file digests and each item's last outcome.

File digests are content hashes (sha256), remembered by (path, size, mtime) so that a nightly run
does not re-read unchanged sources; a file whose size or mtime changed is hashed again. The cache
key never uses mtime alone. Item records hold the last key and its parts so that ``plan`` can say
why an item must run, and the digest of the item's output (its artifact files), from which the
keys of the items below it are made (early cutoff): :meth:`StateDB.outcomes` reads them all in
one query.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import time
from pathlib import Path
from typing import Any

from pipeline.formats.files import MAX_INPUT_BYTES, open_regular, read_limited, regular_file

__all__ = ["StateDB", "sha256_file"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS file_digest (
    path TEXT PRIMARY KEY, size INTEGER NOT NULL, mtime_ns INTEGER NOT NULL, sha256 TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS item (
    item TEXT PRIMARY KEY, key TEXT NOT NULL, parts TEXT NOT NULL, status TEXT NOT NULL,
    run_id TEXT, updated REAL NOT NULL, error TEXT, output_digest TEXT
);
"""


def sha256_file(path: str | Path, chunk: int = 1 << 20, *, limit: int = MAX_INPUT_BYTES) -> str:
    """The sha256 of a regular file of at most ``limit`` bytes (:mod:`pipeline.formats.files`).

    Raises
    ------
    FileNotFoundError
        Nothing at ``path``.
    FileRefused
        An ``OSError``: a device, FIFO, socket, folder (or a symlink to one), a NUL in the path,
        or more than ``limit`` bytes; ``strerror`` says which. Nothing blocks or reads forever.
    """
    digest = hashlib.sha256()
    with open_regular(path, limit=limit) as fh:
        for block in read_limited(fh, path, limit=limit, chunk=chunk):
            digest.update(block)
    return digest.hexdigest()


class StateDB:
    """SQLite file written only by the engine's main process."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, timeout=60)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.executescript(_SCHEMA)
        columns = {row[1] for row in self._db.execute("PRAGMA table_info(item)")}
        if "output_digest" not in columns:      # a state database from before early cutoff
            self._db.execute("ALTER TABLE item ADD COLUMN output_digest TEXT")
        self._db.commit()
        self._digests = {
            row[0]: (row[1], row[2], row[3])
            for row in self._db.execute("SELECT path, size, mtime_ns, sha256 FROM file_digest")
        }

    def close(self) -> None:
        self._db.close()

    def file_digest(self, path: str | Path) -> str:
        """Content digest of a source file, re-hashed only when its size or mtime changed.

        Raises
        ------
        FileNotFoundError, FileRefused
            As :func:`sha256_file`, before anything is read: a path that is not a regular file
            is refused even when a digest of it is remembered.
        """
        st = regular_file(path)
        path = str(Path(path).resolve())
        known = self._digests.get(path)
        if known is not None and known[0] == st.st_size and known[1] == st.st_mtime_ns:
            return known[2]
        digest = sha256_file(path)
        self._digests[path] = (st.st_size, st.st_mtime_ns, digest)
        self._db.execute(
            "INSERT OR REPLACE INTO file_digest VALUES (?, ?, ?, ?)",
            (path, st.st_size, st.st_mtime_ns, digest),
        )
        return digest

    def commit(self) -> None:
        self._db.commit()

    def items(self) -> dict[str, dict[str, Any]]:
        rows = self._db.execute("SELECT item, key, parts, status, error FROM item")
        return {
            item: {"key": key, "parts": json.loads(parts), "status": status, "error": error}
            for item, key, parts, status, error in rows
        }

    def item(self, item: str) -> dict[str, Any] | None:
        """The last record of one item (key, parts, status, error), or None."""
        row = self._db.execute("SELECT key, parts, status, error FROM item WHERE item = ?", (item,)).fetchone()
        if row is None:
            return None
        key, parts, status, error = row
        return {"key": key, "parts": json.loads(parts), "status": status, "error": error}

    def outcomes(self) -> dict[str, tuple[str, str, str | None]]:
        """Every item's last ``(key, status, output digest)``, in one query (parts left unparsed)."""
        rows = self._db.execute("SELECT item, key, status, output_digest FROM item")
        return {item: (key, status, digest) for item, key, status, digest in rows}

    def record_item(self, item: str, key: str, parts: dict[str, Any], status: str,
                    run_id: str, error: str | None = None, output_digest: str | None = None) -> None:
        """Record an item's outcome: its key and parts, status, and the digest of what it made."""
        self._db.execute(
            "INSERT OR REPLACE INTO item (item, key, parts, status, run_id, updated, error, output_digest) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (item, key, json.dumps(parts, sort_keys=True), status, run_id, time.time(), error, output_digest),
        )
