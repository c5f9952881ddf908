"""The statistics database: one SQLite file that every nightly run appends to.

Tables (schema version in ``PRAGMA user_version``, see :data:`SCHEMA_VERSION`):

- ``runs``: one row per run (``run_id`` primary key, ``started_at``, ``command``,
  ``manifest_digest``, ``code_version``, ``written_at``, ``n_takes``);
- ``take_stats``: one row per (``run_id``, ``sentence``, ``character``) with ``input_digest``
  (the stats item's cache key: it covers everything the figures were made from, so two rows with
  the same one were made from the same inputs), the displacement, actor, ratio, cleaning,
  alignment and RBF figures (columns in :data:`TAKE_COLUMNS`) and ``details_digest``, the key
  of its details in ``take_details`` (its own ``details`` column is NULL since version 3);
- ``take_details`` (since version 3): ``digest`` -> ``details`` JSON text (per feature point and
  per region). A nightly run whose takes did not change adds no details, only the small rows:
  for 1529 sentences x 6 characters the details were 75 MB a night;
- ``take_stats_full`` (a view, since version 3): ``take_stats`` with its ``details`` JSON, as the
  table was up to version 2;
- ``qa_flags`` (since version 2): one row per QA finding.

The blendshape reconstruction error (since version 5, :mod:`pipeline.statistics.blendshape`):
``blendshape_marker_error_mm`` and ``blendshape_marker_error_p95_mm`` (the mean and 95th
percentile over frames of the mean driving-marker error), ``blendshape_vertex_error_mm`` and
``blendshape_vertex_error_max_mm`` (mean and max over frames of the mean vertex distance to the
RBF + skinning result), all in the actor's mm, ``blendshape_method`` and ``blendshape_shapes``.
All NULL when the corpus chooses no blendshapes deformer (and in rows written before version 5);
NULL figures with ``blendshape_reason`` when it does but the sentence's weights item failed.

The two standard deviations (since version 4): ``std`` is the lab paper's (Table 2), the sample
std of the displacement magnitudes of the *mouth* feature points only (those driven by the
corpus's ``markerset.mouth`` labels, 13 for Table 1; ``n_mouth_points`` of them), NULL with
``mouth_reason`` when the take has none; ``std_all_points`` is over every feature point
(``n_feature_points``). ``actor_std`` / ``actor_std_all_points`` and ``ratio_std`` /
``ratio_std_all_points`` follow the same rule; ``mean`` and ``max`` are over every feature point.
Up to version 3, ``std`` (and ``actor_std``, ``ratio_std``) were over every feature point: the
3 -> 4 migration moves those values to the ``*_all_points`` columns and leaves ``std`` NULL with
``mouth_reason`` saying so, so one column never holds two measures.

Writes: :func:`append_run` writes one run in a single ``BEGIN IMMEDIATE`` ... ``COMMIT``
transaction; any exception rolls it back, so a killed or failed run leaves no rows. The file is
in WAL journal mode so dashboards can read while a run writes (WAL needs a local file system,
not NFS). Writing a ``run_id`` that is already present replaces that run's rows (a retried QA item
of the same run); rows of other runs are never touched.

Migrations: :data:`_MIGRATIONS` holds the SQL from each version to the next; :func:`connect`
applies the missing ones in one transaction and refuses a file newer than this code.

Errors: every SQLite failure (a damaged or foreign file, a folder or FIFO at the path, a
``-wal`` file that cannot be opened, a disk I/O error, a lock held too long) is raised as
:class:`~pipeline.errors.InputError` naming the database file, SQLite's message and what to do;
only a regular file (or none yet) is opened (:func:`pipeline.formats.files.regular_file`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sqlite3
import sys
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from pipeline.errors import InputError
from pipeline.formats.files import input_file

__all__ = [
    "SCHEMA_VERSION",
    "TAKE_COLUMNS",
    "append_run",
    "connect",
    "previous_row",
    "read_figure",
    "read_flags",
    "read_runs",
    "read_take_stats",
]

# Column -> SQL type of take_stats besides the key (run_id, sentence, character) and details.
TAKE_COLUMNS: dict[str, str] = {
    "take": "TEXT",
    "input_digest": "TEXT",         # the stats item's cache key (the name is schema 1's)
    "n_frames": "INTEGER",
    "n_feature_points": "INTEGER",
    "fps": "REAL",
    "std": "REAL",                  # the paper's: over the mouth feature points (since version 4)
    "std_all_points": "REAL",       # over every feature point (the meaning of std up to version 3)
    "n_mouth_points": "INTEGER",
    "mouth_reason": "TEXT",         # why std is NULL (no mouth declared, none driven, ...)
    "mean": "REAL",
    "max": "REAL",
    "rest_size": "REAL",
    "actor_std": "REAL",
    "actor_std_all_points": "REAL",
    "actor_mean": "REAL",
    "actor_max": "REAL",
    "actor_rest_size_mm": "REAL",
    "ratio_std": "REAL",
    "ratio_std_all_points": "REAL",
    "ratio_max": "REAL",
    "gap_share_before": "REAL",
    "gap_share_after": "REAL",
    "filled_share": "REAL",
    "missing_share": "REAL",
    "offset_ms": "REAL",
    "sync_confidence": "REAL",
    "rbf_condition_number": "REAL",
    "rbf_ill_conditioned": "INTEGER",
    # the blend weights' reconstruction error (since version 5; NULL without the blendshapes deformer)
    "blendshape_marker_error_mm": "REAL",       # mean over frames of the mean driving-marker error
    "blendshape_marker_error_p95_mm": "REAL",   # its 95th percentile over frames
    "blendshape_vertex_error_mm": "REAL",       # mean vertex distance to the RBF + skinning result
    "blendshape_vertex_error_max_mm": "REAL",   # its max over frames
    "blendshape_method": "TEXT",                # the weight solver (nnls, ...)
    "blendshape_shapes": "INTEGER",             # the number of shapes in the basis
    "blendshape_reason": "TEXT",                # why the figures are NULL (the weights item failed, ...)
}
_V5_COLUMNS = tuple(c for c in TAKE_COLUMNS if c.startswith("blendshape_"))
_V4_COLUMNS = ("std_all_points", "n_mouth_points", "mouth_reason", "actor_std_all_points",
               "ratio_std_all_points")
_V4_VIEW = [c for c in TAKE_COLUMNS if c not in _V5_COLUMNS]
_V3_COLUMNS = [c for c in _V4_VIEW if c not in _V4_COLUMNS]
_V1_COLUMNS = [c for c in _V3_COLUMNS if c != "missing_share"]
_OLD_STD_REASON = ("written before schema version 4, when std was over every feature point "
                   "(now std_all_points): the mouth std is unknown")


def _view_sql(columns: Sequence[str]) -> str:
    """``take_stats_full``: take_stats with its details JSON joined back."""
    return ("CREATE VIEW take_stats_full AS SELECT t.run_id, t.sentence, t.character,\n"
            + "".join(f"    t.{c},\n" for c in columns)
            + "    COALESCE(d.details, t.details) AS details\n"
              "    FROM take_stats t LEFT JOIN take_details d ON d.digest = t.details_digest;")


def _move_details(conn: sqlite3.Connection) -> None:
    """2 -> 3: move each row's details JSON into take_details, once per distinct content."""
    rows = conn.execute("SELECT rowid, details FROM take_stats WHERE details IS NOT NULL").fetchall()
    for rowid, details in rows:
        digest = _digest(details)
        conn.execute("INSERT OR IGNORE INTO take_details (digest, details) VALUES (?, ?)",
                     (digest, details))
        conn.execute("UPDATE take_stats SET details_digest = ?, details = NULL WHERE rowid = ?",
                     (digest, rowid))


def _digest(details: str) -> str:
    return hashlib.sha256(details.encode("utf-8")).hexdigest()[:32]


# Version v -> v + 1 is _MIGRATIONS[v]: SQL scripts and Python steps, in order, in one transaction.
_MIGRATIONS: list[list[str | Callable[[sqlite3.Connection], None]]] = [
    # 0 -> 1: runs and take_stats.
    ["""
    CREATE TABLE runs (
        run_id TEXT PRIMARY KEY,
        started_at TEXT,
        command TEXT,
        manifest_digest TEXT,
        code_version TEXT,
        written_at TEXT DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
        n_takes INTEGER
    );
    CREATE TABLE take_stats (
        run_id TEXT NOT NULL REFERENCES runs(run_id) ON DELETE CASCADE,
        sentence TEXT NOT NULL,
        character TEXT NOT NULL,
    """
    + "".join(f"    {c} {TAKE_COLUMNS[c]},\n" for c in _V1_COLUMNS)
    + """
        details TEXT,
        PRIMARY KEY (run_id, sentence, character)
    );
    CREATE INDEX take_stats_lookup ON take_stats (sentence, character, input_digest);
    """],
    # 1 -> 2: QA findings, and the sentence's share of missing samples.
    ["""
    ALTER TABLE take_stats ADD COLUMN missing_share REAL;
    CREATE TABLE qa_flags (
        run_id TEXT NOT NULL REFERENCES runs(run_id) ON DELETE CASCADE,
        sentence TEXT,
        character TEXT,
        check_name TEXT NOT NULL,
        severity TEXT NOT NULL,
        message TEXT NOT NULL,
        value REAL,
        limit_value REAL
    );
    CREATE INDEX qa_flags_run ON qa_flags (run_id, check_name);
    """],
    # 2 -> 3: details stored once per distinct content, and the view with them joined back.
    ["""
    CREATE TABLE take_details (digest TEXT PRIMARY KEY, details TEXT NOT NULL);
    ALTER TABLE take_stats ADD COLUMN details_digest TEXT;
    """ + _view_sql(_V3_COLUMNS), _move_details],
    # 3 -> 4: std is the paper's (over the mouth); the old all-points figures move beside it.
    ["".join(f"ALTER TABLE take_stats ADD COLUMN {c} {TAKE_COLUMNS[c]};\n" for c in _V4_COLUMNS)
     + "UPDATE take_stats SET std_all_points = std, actor_std_all_points = actor_std, "
       "ratio_std_all_points = ratio_std, std = NULL, actor_std = NULL, ratio_std = NULL, "
       f"mouth_reason = '{_OLD_STD_REASON}';\n"
       "DROP VIEW take_stats_full;\n" + _view_sql(_V4_VIEW)],
    # 4 -> 5: the blendshape reconstruction error (NULL in earlier rows: no corpus had blendshapes).
    ["".join(f"ALTER TABLE take_stats ADD COLUMN {c} {TAKE_COLUMNS[c]};\n" for c in _V5_COLUMNS)
     + "DROP VIEW take_stats_full;\n" + _view_sql(list(TAKE_COLUMNS))],
]
SCHEMA_VERSION = len(_MIGRATIONS)
_RUN_COLUMNS = ("run_id", "started_at", "command", "manifest_digest", "code_version", "n_takes")
_FLAG_COLUMNS = ("sentence", "character", "check_name", "severity", "message", "value",
                 "limit_value")


_HINTS = {   # SQLite's message -> what it means here
    "file is not a database": "not an SQLite database (damaged, or another file at this path): move it "
                              "aside, the next run starts a new one",
    "database disk image is malformed": "the database is damaged: move it aside (and its -wal and -shm "
                                        "files), the next run starts a new one",
    "unable to open database file": "cannot open it or its -wal/-shm file beside it (a folder missing or "
                                    "not writable, or a folder at one of those paths)",
    "disk I/O error": "the disk failed a read or write (full, read-only, removed, or a damaged -wal/-shm "
                      "file beside it)",
    "attempt to write a readonly database": "it, its folder or its -shm file is read-only",
    "database is locked": "another process has held it for over 30 s",
}


@contextlib.contextmanager
def _errors(path: Path) -> Iterator[None]:
    """SQLite failures on the database at ``path`` as InputError naming it."""
    try:
        yield
    except sqlite3.Error as exc:
        message = str(exc)
        hint = next((h for m, h in _HINTS.items() if m in message), "")
        raise InputError(path, f"statistics database: {message}" + (f": {hint}" if hint else "")) from exc


@contextlib.contextmanager
def _opened(path: str | Path) -> Iterator[sqlite3.Connection]:
    """:func:`connect`, its SQLite failures as InputError naming the file, closed at the end."""
    conn = connect(path)
    try:
        with _errors(Path(path)):
            yield conn
    finally:
        conn.close()


def connect(path: str | Path, *, target_version: int = SCHEMA_VERSION) -> sqlite3.Connection:
    """Open (creating if needed) the database at ``path`` and migrate it to ``target_version``.

    The connection is in autocommit mode (``isolation_level=None``); writers open their own
    transactions. Rows come back as :class:`sqlite3.Row`.

    Raises
    ------
    ValueError
        If the file's schema is newer than ``target_version`` (written by newer code).
    InputError
        Naming the file: not a regular file (a folder, FIFO, device), not an SQLite database, or
        any other SQLite failure (see the module docstring).
    """
    if not 0 <= target_version <= SCHEMA_VERSION:
        raise ValueError(f"Expected `target_version` in 0..{SCHEMA_VERSION}, got {target_version}")
    path = Path(path)
    if "\0" in str(path) or os.path.lexists(path):   # a new file is created; an existing one must be a file
        input_file(path, what="statistics database", limit=sys.maxsize)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _errors(path):
        conn = sqlite3.connect(str(path), isolation_level=None, timeout=30.0)
        try:
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA foreign_keys = ON")
            conn.execute("PRAGMA journal_mode = WAL")
            _migrate(conn, path, target_version)
        except BaseException:
            conn.close()
            raise
    return conn


def _migrate(conn: sqlite3.Connection, path: Path, target_version: int) -> None:
    conn.execute("BEGIN IMMEDIATE")
    try:
        version = conn.execute("PRAGMA user_version").fetchone()[0]
        if version > target_version:
            raise ValueError(
                f"{path}: schema version {version} is newer than this code's {target_version}"
            )
        for v in range(version, target_version):
            for step in _MIGRATIONS[v]:
                if callable(step):
                    step(conn)
                    continue
                for statement in step.split(";"):
                    if statement.strip():
                        conn.execute(statement)
        conn.execute(f"PRAGMA user_version = {int(target_version)}")
        conn.execute("COMMIT")
    except BaseException:
        _rollback(conn)
        raise


def _rollback(conn: sqlite3.Connection) -> None:
    """Roll back an open transaction; one that failed to begin has nothing to roll back (and its
    error, not "no transaction is active", is the one to report)."""
    if conn.in_transaction:
        conn.execute("ROLLBACK")


def append_run(
    path: str | Path,
    run: Mapping[str, Any],
    rows: Iterable[Mapping[str, Any]],
    flags: Iterable[Mapping[str, Any]] = (),
) -> int:
    """Write one run, its take rows and its QA findings in one transaction.

    Parameters
    ----------
    path : database file
    run : mapping with ``run_id`` (required), ``started_at``, ``command``, ``manifest_digest``,
        ``code_version``
    rows : mappings with ``sentence``, ``character`` and any of :data:`TAKE_COLUMNS`; other keys
        go into the ``details`` JSON (or give ``details`` directly)
    flags : mappings with ``check_name`` (or ``check``), ``severity``, ``message``, ``sentence``,
        ``character``, ``value``, ``limit_value`` (or ``limit``)

    Returns
    -------
    int : the number of take rows written.
    """
    if not run.get("run_id"):
        raise ValueError("Expected `run` to have a non-empty 'run_id'")
    run_id = str(run["run_id"])
    rows = list(rows)
    with _opened(path) as conn:
        conn.execute("BEGIN IMMEDIATE")
        try:
            conn.execute("DELETE FROM runs WHERE run_id = ?", (run_id,))  # cascades
            run_values = {**{c: run.get(c) for c in _RUN_COLUMNS}, "run_id": run_id,
                          "n_takes": len(rows)}
            conn.execute(
                f"INSERT INTO runs ({', '.join(_RUN_COLUMNS)}) "
                f"VALUES ({', '.join('?' * len(_RUN_COLUMNS))})",
                [run_values[c] for c in _RUN_COLUMNS],
            )
            columns = ["run_id", "sentence", "character", *TAKE_COLUMNS, "details_digest"]
            sql = (f"INSERT INTO take_stats ({', '.join(columns)}) "
                   f"VALUES ({', '.join('?' * len(columns))})")
            details_sql = "INSERT OR IGNORE INTO take_details (digest, details) VALUES (?, ?)"
            for row in rows:
                values, details = _take_values(run_id, row)
                digest = _digest(details)
                conn.execute(details_sql, (digest, details))
                conn.execute(sql, [*values, digest])
            flag_sql = (f"INSERT INTO qa_flags (run_id, {', '.join(_FLAG_COLUMNS)}) "
                        f"VALUES ({', '.join('?' * (len(_FLAG_COLUMNS) + 1))})")
            for flag in flags:
                conn.execute(flag_sql, _flag_values(run_id, flag))
            conn.execute("COMMIT")
        except BaseException:
            _rollback(conn)
            raise
    return len(rows)


def _take_values(run_id: str, row: Mapping[str, Any]) -> tuple[list[Any], str]:
    """The row's key and TAKE_COLUMNS values, and its details as JSON text."""
    if not row.get("sentence") or not row.get("character"):
        raise ValueError(f"Expected each row to have 'sentence' and 'character', got {dict(row)}")
    details = row.get("details")
    if details is None:
        known = {"run_id", "sentence", "character", *TAKE_COLUMNS}
        details = {k: v for k, v in row.items() if k not in known}
    values: list[Any] = [run_id, str(row["sentence"]), str(row["character"])]
    for column, kind in TAKE_COLUMNS.items():
        v = row.get(column)
        if v is not None and kind == "INTEGER":
            v = int(v)
        elif v is not None and kind == "REAL":
            v = float(v)
        values.append(v)
    return values, json.dumps(details, sort_keys=True, default=str)


def _flag_values(run_id: str, flag: Mapping[str, Any]) -> list[Any]:
    f = dict(flag)
    f.setdefault("check_name", f.get("check"))
    f.setdefault("limit_value", f.get("limit"))
    if not f.get("check_name") or not f.get("severity") or f.get("message") is None:
        raise ValueError(f"Expected a flag with 'check_name', 'severity', 'message', got {flag}")
    return [run_id, *(f.get(c) for c in _FLAG_COLUMNS)]


def _row_dict(row: sqlite3.Row) -> dict[str, Any]:
    d = dict(row)
    if isinstance(d.get("details"), str):
        d["details"] = json.loads(d["details"])
    return d


def read_runs(path: str | Path) -> list[dict[str, Any]]:
    """Every run, oldest first (by ``started_at``, then insertion order)."""
    with _opened(path) as conn:
        rows = conn.execute("SELECT * FROM runs ORDER BY started_at, rowid").fetchall()
        return [dict(r) for r in rows]


def read_take_stats(path: str | Path, run_id: str | None = None) -> list[dict[str, Any]]:
    """Take rows (``details`` decoded) of one run or of all, by (run, sentence, character)."""
    with _opened(path) as conn:
        if run_id is None:
            cur = conn.execute("SELECT * FROM take_stats_full ORDER BY run_id, sentence, character")
        else:
            cur = conn.execute(
                "SELECT * FROM take_stats_full WHERE run_id = ? ORDER BY sentence, character",
                (run_id,))
        return [_row_dict(r) for r in cur.fetchall()]


def read_figure(path: str | Path, column: str, *, run_ids: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """One figure of every take: ``{"run_id", "sentence", "character", column}`` rows.

    The light read for trends: no ``details`` and no other column, so a database of many
    nightly runs of a large corpus reads in little memory. ``run_ids`` limits it to those runs.
    """
    if column not in TAKE_COLUMNS:
        raise ValueError(f"`column` must be one of the take_stats columns {sorted(TAKE_COLUMNS)}, got {column!r}")
    with _opened(path) as conn:
        sql = f"SELECT run_id, sentence, character, {column} FROM take_stats"
        args: tuple[str, ...] = ()
        if run_ids is not None:
            sql += f" WHERE run_id IN ({', '.join('?' * len(run_ids))})"
            args = tuple(run_ids)
        cur = conn.execute(sql + " ORDER BY run_id, sentence, character", args)
        return [dict(r) for r in cur.fetchall()]


def read_flags(path: str | Path, run_id: str) -> list[dict[str, Any]]:
    with _opened(path) as conn:
        cur = conn.execute("SELECT * FROM qa_flags WHERE run_id = ? ORDER BY rowid", (run_id,))
        return [dict(r) for r in cur.fetchall()]


def previous_row(
    conn: sqlite3.Connection, *, sentence: str, character: str, input_digest: str,
    exclude_run: str | None = None,
) -> dict[str, Any] | None:
    """The latest earlier row of (sentence, character) with the same input digest, or None.

    ``input_digest`` is the stats item's cache key: a row with the same one was made from the
    same inputs (parameters, upstream artifacts, code versions), which is what the QA regression
    check compares against."""
    with _errors(_file_of(conn)):
        row = conn.execute(
            """
        SELECT t.* FROM take_stats_full t JOIN runs r ON r.run_id = t.run_id
        WHERE t.sentence = ? AND t.character = ? AND t.input_digest = ? AND t.run_id IS NOT ?
        ORDER BY r.started_at DESC, r.rowid DESC LIMIT 1
        """,
            (sentence, character, input_digest, exclude_run),
        ).fetchone()
    return None if row is None else _row_dict(row)


def _file_of(conn: sqlite3.Connection) -> Path:
    """The file of a connection's main database (for error messages)."""
    try:
        return Path(conn.execute("PRAGMA database_list").fetchone()[2])
    except sqlite3.Error:
        return Path("statistics database")
