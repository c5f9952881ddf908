"""The engine's small state database under ``build/``: file digests and each item's last outcome.

File digests are content hashes (sha256), remembered by (path, size, mtime) so that a nightly run
does not re-read unchanged sources; a file whose size or mtime changed is hashed again. The cache
key never uses mtime alone. Item records hold the last key and its parts so that ``plan`` can say
why an item must run, and the digest of the item's output (its artifact files), from which the
keys of the items below it are made (early cutoff): :meth:`StateDB.outcomes` reads them all in
one query. An item that ran also leaves what it measured: the bytes of its artifact files, of its
published deliverables, and its duration (:meth:`StateDB.measurements`, which ``plan``'s estimate
uses).

The database is a cache: a file SQLite cannot read (truncated, overwritten, not a database) is
moved aside to ``state.sqlite.corrupt-<time>`` with a one-line warning on stderr, and a new one is
made; the plan then rebuilds it (cached artifacts are found by their ``_meta.json``, source files
are hashed again).
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import sys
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
    run_id TEXT, updated REAL NOT NULL, error TEXT, output_digest TEXT,
    bytes INTEGER, published_bytes INTEGER, duration_s REAL
);
"""
_MEASURED = ("bytes", "published_bytes", "duration_s")   # what an item that ran measured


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
        try:
            self._open()
        except sqlite3.DatabaseError as exc:     # not OperationalError alone: "file is not a database"
            if isinstance(exc, sqlite3.OperationalError) and not _corrupt(exc):
                raise                            # locked, disk full, read-only: not for us to delete
            aside = self._move_aside()
            sys.stderr.write(f"warning: {self.path} is corrupt ({exc}); moved to {aside.name} and rebuilt "
                             "(it is a cache: sources are hashed again)\n")
            self._open()

    def _open(self) -> None:
        self._db = sqlite3.connect(self.path, timeout=60)
        try:
            check = [row[0] for row in self._db.execute("PRAGMA quick_check(3)")]
            if check != ["ok"]:
                found = " ".join(" ".join(check).split()).replace("*** in database main *** ", "")
                raise sqlite3.DatabaseError(f"quick_check: {found[:200] or 'no answer'}")
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.executescript(_SCHEMA)
            columns = {row[1] for row in self._db.execute("PRAGMA table_info(item)")}
            if "output_digest" not in columns:      # a state database from before early cutoff
                self._db.execute("ALTER TABLE item ADD COLUMN output_digest TEXT")
            for name, kind in zip(_MEASURED, ("INTEGER", "INTEGER", "REAL"), strict=True):
                if name not in columns:             # from before plan's estimate
                    self._db.execute(f"ALTER TABLE item ADD COLUMN {name} {kind}")
            self._db.commit()
            self._digests = {
                row[0]: (row[1], row[2], row[3])
                for row in self._db.execute("SELECT path, size, mtime_ns, sha256 FROM file_digest")
            }
        except BaseException:
            self._db.close()
            raise

    def _move_aside(self) -> Path:
        """Rename the corrupt database (and its WAL and shared-memory files) out of the way."""
        aside = self.path.with_name(f"{self.path.name}.corrupt-{time.strftime('%Y%m%dT%H%M%S')}")
        for suffix in ("", "-wal", "-shm"):
            old = Path(f"{self.path}{suffix}")
            if old.exists():
                os.replace(old, Path(f"{aside}{suffix}"))
        return aside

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
                    run_id: str, error: str | None = None, output_digest: str | None = None,
                    measured: dict[str, float] | None = None) -> None:
        """Record an item's outcome: its key and parts, status, and the digest of what it made.

        ``measured`` (``bytes``, ``published_bytes``, ``duration_s``) is what the item measured when
        it ran; without it (a cached item, a failure) the last measurements are kept.
        """
        m = measured or {}
        self._db.execute(
            "INSERT INTO item (item, key, parts, status, run_id, updated, error, output_digest, bytes, "
            "published_bytes, duration_s) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) "
            "ON CONFLICT(item) DO UPDATE SET key = excluded.key, parts = excluded.parts, status = excluded.status, "
            "run_id = excluded.run_id, updated = excluded.updated, error = excluded.error, "
            "output_digest = excluded.output_digest, "
            + ", ".join(f"{n} = COALESCE(excluded.{n}, {n})" for n in _MEASURED),
            (item, key, json.dumps(parts, sort_keys=True), status, run_id, time.time(), error, output_digest,
             *(m.get(n) for n in _MEASURED)),
        )

    def measurements(self) -> dict[str, dict[str, float]]:
        """What each item measured the last time it ran: ``bytes``, ``published_bytes``, ``duration_s``."""
        rows = self._db.execute(f"SELECT item, {', '.join(_MEASURED)} FROM item WHERE duration_s IS NOT NULL")
        return {row[0]: {n: v for n, v in zip(_MEASURED, row[1:], strict=True) if v is not None} for row in rows}


def _corrupt(exc: sqlite3.OperationalError) -> bool:
    """An OperationalError that says the file is damaged (not locked, full or read-only)."""
    text = str(exc).lower()
    return "malformed" in text or "not a database" in text or "corrupt" in text
