"""The statistics database: appends across runs, migrations, transactions."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from pipeline.formats import statsdb


def _row(sentence: str, character: str = "tortoise", std: float = 0.03, **extra) -> dict:
    return {"sentence": sentence, "character": character, "std": std, "max": 0.09,
            "input_digest": f"d-{sentence}", "details": {"per_region": {"lips": {"std": std}}},
            **extra}


def _run(run_id: str, started_at: str) -> dict:
    return {"run_id": run_id, "started_at": started_at, "command": "make corpus",
            "manifest_digest": "m1", "code_version": "0.1.0"}


def test_append_across_two_runs_keeps_both(tmp_path):
    db = tmp_path / "qa" / "stats.sqlite"
    statsdb.append_run(db, _run("r1", "2026-01-01T00:00:00Z"), [_row("S1"), _row("S2")])
    statsdb.append_run(db, _run("r2", "2026-01-02T00:00:00Z"), [_row("S1", std=0.04)])
    assert [r["run_id"] for r in statsdb.read_runs(db)] == ["r1", "r2"]
    assert [r["n_takes"] for r in statsdb.read_runs(db)] == [2, 1]
    rows = statsdb.read_take_stats(db)
    keys = [(r["run_id"], r["sentence"]) for r in rows]
    assert keys == [("r1", "S1"), ("r1", "S2"), ("r2", "S1")]
    assert statsdb.read_take_stats(db, "r2")[0]["std"] == 0.04
    assert rows[0]["details"] == {"per_region": {"lips": {"std": 0.03}}}


def test_same_run_id_replaces_only_that_run(tmp_path):
    db = tmp_path / "stats.sqlite"
    statsdb.append_run(db, _run("r1", "2026-01-01"), [_row("S1")])
    statsdb.append_run(db, _run("r2", "2026-01-02"), [_row("S1"), _row("S2")],
                       [{"check": "regression", "severity": "error", "message": "m"}])
    statsdb.append_run(db, _run("r2", "2026-01-02"), [_row("S3")])  # the QA item retried
    assert [r["sentence"] for r in statsdb.read_take_stats(db, "r2")] == ["S3"]
    assert [r["sentence"] for r in statsdb.read_take_stats(db, "r1")] == ["S1"]
    assert statsdb.read_flags(db, "r2") == []


def test_schema_version_and_wal(tmp_path):
    db = tmp_path / "stats.sqlite"
    statsdb.connect(db).close()
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == statsdb.SCHEMA_VERSION == 5
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    conn.close()


def test_migration_from_version_1_keeps_rows(tmp_path):
    db = tmp_path / "stats.sqlite"
    conn = statsdb.connect(db, target_version=1)
    conn.execute("INSERT INTO runs (run_id, started_at) VALUES ('old', '2025-12-31')")
    conn.execute("INSERT INTO take_stats (run_id, sentence, character, std) "
                 "VALUES ('old', 'S1', 'human', 0.5)")
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 1
    assert "qa_flags" not in {r[0] for r in conn.execute("SELECT name FROM sqlite_master")}
    conn.close()

    statsdb.append_run(db, _run("new", "2026-01-01"), [_row("S1", missing_share=0.1)],
                       [{"check": "sync_confidence", "severity": "warning", "message": "low",
                         "sentence": "S1", "character": "tortoise", "value": 0.2, "limit": 0.5}])
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == statsdb.SCHEMA_VERSION
    conn.close()
    old = statsdb.read_take_stats(db, "old")
    # Schema 1's std was over every feature point: version 4 keeps it under that name.
    assert old[0]["std"] is None and old[0]["std_all_points"] == 0.5
    assert old[0]["missing_share"] is None
    assert statsdb.read_take_stats(db, "new")[0]["missing_share"] == 0.1
    assert statsdb.read_flags(db, "new")[0]["limit_value"] == 0.5


def test_newer_schema_is_refused(tmp_path):
    db = tmp_path / "stats.sqlite"
    conn = sqlite3.connect(db)
    conn.execute("PRAGMA user_version = 99")
    conn.close()
    with pytest.raises(ValueError, match="schema version 99 is newer"):
        statsdb.connect(db)


def test_exception_mid_insert_leaves_no_rows_of_that_run(tmp_path):
    db = tmp_path / "stats.sqlite"
    statsdb.append_run(db, _run("r1", "2026-01-01"), [_row("S1")])
    bad = [_row("S1"), _row("S2"), {"character": "tortoise", "std": 1.0}]  # no sentence
    with pytest.raises(ValueError, match="'sentence' and 'character'"):
        statsdb.append_run(db, _run("r2", "2026-01-02"), bad)
    assert [r["run_id"] for r in statsdb.read_runs(db)] == ["r1"]
    assert [r["run_id"] for r in statsdb.read_take_stats(db)] == ["r1"]
    # A bad flag after all rows were inserted rolls the rows back too.
    with pytest.raises(ValueError, match="flag"):
        statsdb.append_run(db, _run("r2", "2026-01-02"), [_row("S1")], [{"check": "x"}])
    assert statsdb.read_take_stats(db, "r2") == []


def test_killed_process_mid_insert_leaves_no_rows(tmp_path):
    db = tmp_path / "stats.sqlite"
    statsdb.append_run(db, _run("r1", "2026-01-01"), [_row("S1")])
    script = textwrap.dedent(f"""
        import os
        from collections.abc import Mapping
        from pipeline.formats import statsdb

        class Dies(Mapping):
            def __getitem__(self, key):
                os._exit(9)  # the process is killed while the transaction is open
            def __iter__(self):
                return iter(["sentence"])
            def __len__(self):
                return 1

        rows = [{{"sentence": f"S{{i}}", "character": "c", "std": 1.0}} for i in range(50)]
        statsdb.append_run({str(db)!r}, {{"run_id": "killed"}}, [*rows, Dies()])
    """)
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", script], cwd=root, check=False)
    assert proc.returncode == 9
    assert [r["run_id"] for r in statsdb.read_runs(db)] == ["r1"]
    assert len(statsdb.read_take_stats(db)) == 1


def test_previous_row_matches_input_digest(tmp_path):
    db = tmp_path / "stats.sqlite"
    statsdb.append_run(db, _run("r1", "2026-01-01"), [_row("S1", std=0.1)])
    statsdb.append_run(db, _run("r2", "2026-01-02"), [_row("S1", std=0.2, input_digest="other")])
    statsdb.append_run(db, _run("r3", "2026-01-03"), [_row("S1", std=0.3)])
    conn = statsdb.connect(db)
    try:
        prev = statsdb.previous_row(conn, sentence="S1", character="tortoise",
                                    input_digest="d-S1", exclude_run="r4")
        assert prev["run_id"] == "r3" and prev["std"] == 0.3
        prev = statsdb.previous_row(conn, sentence="S1", character="tortoise",
                                    input_digest="d-S1", exclude_run="r3")
        assert prev["run_id"] == "r1"
        assert statsdb.previous_row(conn, sentence="S9", character="tortoise",
                                    input_digest="d-S1") is None
    finally:
        conn.close()


def test_run_without_id_is_refused(tmp_path):
    with pytest.raises(ValueError, match="run_id"):
        statsdb.append_run(tmp_path / "s.sqlite", {}, [])


def test_read_figure_reads_one_column_of_the_chosen_runs(tmp_path):
    db = tmp_path / "qa" / "stats.sqlite"
    statsdb.append_run(db, _run("r1", "2026-01-01T00:00:00Z"), [_row("S1", std=0.01), _row("S2", std=0.02)])
    statsdb.append_run(db, _run("r2", "2026-01-02T00:00:00Z"), [_row("S1", std=0.04)])
    rows = statsdb.read_figure(db, "std")
    assert [(r["run_id"], r["sentence"], r["std"]) for r in rows] == [
        ("r1", "S1", 0.01), ("r1", "S2", 0.02), ("r2", "S1", 0.04)]
    assert set(rows[0]) == {"run_id", "sentence", "character", "std"}       # no details
    assert [r["std"] for r in statsdb.read_figure(db, "std", run_ids=["r2"])] == [0.04]
    with pytest.raises(ValueError, match="take_stats columns"):
        statsdb.read_figure(db, "std; DROP TABLE runs")


def test_migration_from_version_2_moves_details_once_per_content(tmp_path):
    db = tmp_path / "stats.sqlite"
    conn = statsdb.connect(db, target_version=2)
    conn.execute("INSERT INTO runs (run_id, started_at) VALUES ('a', '2026-01-01'), "
                 "('b', '2026-01-02')")
    same = '{"per_region": {"lips": {"std": 0.5}}}'
    for run, sentence, details in (("a", "S1", same), ("b", "S1", same),
                                   ("b", "S2", '{"per_region": {}}'), ("b", "S3", None)):
        conn.execute("INSERT INTO take_stats (run_id, sentence, character, std, details) "
                     "VALUES (?, ?, 'ape', 0.5, ?)", (run, sentence, details))
    conn.close()
    rows = {(r["run_id"], r["sentence"]): r["details"] for r in statsdb.read_take_stats(db)}
    assert rows == {("a", "S1"): {"per_region": {"lips": {"std": 0.5}}},
                    ("b", "S1"): {"per_region": {"lips": {"std": 0.5}}},
                    ("b", "S2"): {"per_region": {}}, ("b", "S3"): None}
    conn = sqlite3.connect(db)
    assert conn.execute("SELECT count(*) FROM take_details").fetchone()[0] == 2
    assert conn.execute("SELECT count(*) FROM take_stats WHERE details IS NOT NULL").fetchone()[0] == 0
    conn.close()


def test_unchanged_takes_add_no_details(tmp_path):
    """A no-change nightly appends only the small rows: each distinct details text is kept once."""
    db = tmp_path / "stats.sqlite"
    for i in range(3):
        statsdb.append_run(db, _run(f"r{i}", f"2026-01-0{i + 1}"), [_row("S1"), _row("S2", std=0.05)])
    statsdb.append_run(db, _run("r3", "2026-01-04"), [_row("S1", std=0.07), _row("S2", std=0.05)])
    conn = sqlite3.connect(db)
    assert conn.execute("SELECT count(*) FROM take_details").fetchone()[0] == 3
    assert conn.execute("SELECT count(*) FROM take_stats").fetchone()[0] == 8
    conn.close()
    latest = statsdb.read_take_stats(db, "r3")
    assert [r["details"] for r in latest] == [{"per_region": {"lips": {"std": 0.07}}},
                                              {"per_region": {"lips": {"std": 0.05}}}]


def test_migration_from_version_3_moves_the_all_points_std_beside_the_papers(tmp_path):
    """Up to version 3 ``std`` (and actor_std, ratio_std) were over every feature point; version 4's
    ``std`` is the paper's, over the mouth. The old values move to the *_all_points columns, the
    mouth std of those rows is unknown (NULL, with the reason), so one column holds one measure."""
    db = tmp_path / "stats.sqlite"
    conn = statsdb.connect(db, target_version=3)
    conn.execute("INSERT INTO runs (run_id, started_at) VALUES ('old', '2026-01-01')")
    conn.execute("INSERT INTO take_stats (run_id, sentence, character, std, actor_std, ratio_std, max) "
                 "VALUES ('old', 'S1', 'ape', 0.19, 5.7, 1.1, 0.6)")
    conn.close()
    statsdb.append_run(db, _run("new", "2026-01-02"), [_row("S1", std=0.028, std_all_points=0.19,
                                                            n_mouth_points=13)])
    new, old = statsdb.read_take_stats(db)          # by run_id
    assert (old["std"], old["std_all_points"]) == (None, 0.19)
    assert (old["actor_std"], old["actor_std_all_points"]) == (None, 5.7)
    assert (old["ratio_std"], old["ratio_std_all_points"]) == (None, 1.1) and old["max"] == 0.6
    assert "before schema version 4" in old["mouth_reason"]
    assert (new["std"], new["std_all_points"], new["n_mouth_points"]) == (0.028, 0.19, 13)
    assert new["mouth_reason"] is None
    # The trend reads the paper's std only: the old run has none rather than another measure.
    assert [r["std"] for r in statsdb.read_figure(db, "std")] == [0.028, None]
    assert [r["std_all_points"] for r in statsdb.read_figure(db, "std_all_points")] == [0.19, 0.19]
    # Code of schema 3 refuses the migrated file with a message saying why.
    with pytest.raises(ValueError, match=f"schema version {statsdb.SCHEMA_VERSION} is newer than this code's 3"):
        statsdb.connect(db, target_version=3)


_BLEND = {"blendshape_marker_error_mm": 0.41, "blendshape_marker_error_p95_mm": 0.93,
          "blendshape_vertex_error_mm": 0.27, "blendshape_vertex_error_max_mm": 1.6,
          "blendshape_method": "nnls", "blendshape_shapes": 24, "blendshape_reason": None}


def test_blendshape_figures_round_trip_and_read_as_figures(tmp_path):
    db = tmp_path / "stats.sqlite"
    failed = {**dict.fromkeys(_BLEND), "blendshape_reason": "the weights item did not succeed"}
    statsdb.append_run(db, _run("r1", "2026-01-01"), [_row("S1", **_BLEND), _row("S2", **failed), _row("S3")])
    s1, s2, s3 = statsdb.read_take_stats(db, "r1")
    assert {k: s1[k] for k in _BLEND} == _BLEND
    assert {k: s2[k] for k in _BLEND} == failed
    assert all(s3[k] is None for k in _BLEND)              # no blendshapes deformer: NULL, and no reason
    assert "blendshape_marker_error_mm" not in s1["details"]  # a column, not details
    assert [r["blendshape_marker_error_mm"] for r in statsdb.read_figure(db, "blendshape_marker_error_mm")] == [
        0.41, None, None]
    assert [r["blendshape_shapes"] for r in statsdb.read_figure(db, "blendshape_shapes")] == [24, None, None]


def test_migration_from_version_4_adds_the_blendshape_columns_null_in_old_rows(tmp_path):
    """A database of schema 4 (before blendshapes) keeps its rows; they have no blendshape figures
    (NULL: no corpus had the deformer), the view shows the new columns, new rows fill them."""
    db = tmp_path / "stats.sqlite"
    conn = statsdb.connect(db, target_version=4)
    conn.execute("INSERT INTO runs (run_id, started_at) VALUES ('old', '2026-01-01')")
    conn.execute("INSERT INTO take_stats (run_id, sentence, character, std, std_all_points, n_mouth_points) "
                 "VALUES ('old', 'S1', 'serpent', 0.028, 0.19, 13)")
    view = [r[1] for r in conn.execute("PRAGMA table_info(take_stats_full)")]
    assert "std_all_points" in view and not any(c.startswith("blendshape_") for c in view)
    conn.close()
    statsdb.append_run(db, _run("new", "2026-01-02"), [_row("S1", std=0.028, **_BLEND)])
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == 5
    view = [r[1] for r in conn.execute("PRAGMA table_info(take_stats_full)")]
    assert view == ["run_id", "sentence", "character", *statsdb.TAKE_COLUMNS, "details"]
    conn.close()
    new, old = statsdb.read_take_stats(db)                 # by run_id
    assert (old["std"], old["std_all_points"], old["n_mouth_points"]) == (0.028, 0.19, 13)
    assert all(old[k] is None for k in _BLEND)
    assert {k: new[k] for k in _BLEND} == _BLEND
    with pytest.raises(ValueError, match="schema version 5 is newer than this code's 4"):
        statsdb.connect(db, target_version=4)


def test_every_version_migrates_to_the_same_schema_as_a_new_file(tmp_path):
    """Each old version, migrated, has the columns and view of a file made at the current one."""
    def schema(path: Path) -> tuple[list, list]:
        conn = sqlite3.connect(path)
        try:
            return ([r[1] for r in conn.execute("PRAGMA table_info(take_stats_full)")],
                    sorted(r[1] for r in conn.execute("PRAGMA table_info(take_stats)")))
        finally:
            conn.close()

    statsdb.connect(tmp_path / "new.sqlite").close()
    for version in range(1, statsdb.SCHEMA_VERSION):
        path = tmp_path / f"v{version}.sqlite"
        statsdb.connect(path, target_version=version).close()
        statsdb.connect(path).close()
        view, columns = schema(path)
        assert view == schema(tmp_path / "new.sqlite")[0], version
        assert set(statsdb.TAKE_COLUMNS) <= set(columns), version
