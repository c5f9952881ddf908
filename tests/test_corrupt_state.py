"""Corrupt caches and state (issue 17, defect 6): a damaged cached artifact is found and made again,
deliverables never share an inode with the cache, and a corrupt ``state.sqlite`` is rebuilt.

Reproducers: a truncated cached file (a real ``clean.npz`` and a fixture one), an edited
deliverable, a deliverable hard-linked into the cache as the engine published them before, an
artifact from before per-file digests, and a state database overwritten, truncated or scrambled.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.artifacts import CleanTake
from pipeline.engine.identity import FILES_KEY, META, check_artifact
from pipeline.engine.state import StateDB
from tests.test_determinism import run_cli, small_corpus
from tests.test_engine import FIXTURE_STAGES, ROOT, latest_events, plan_reasons, run


def artifact_of(corpus: Path, item: str) -> Path:
    """The complete artifact folder of ``item`` (its newest key)."""
    folders = [p.parent for p in (corpus.parent / "build" / "artifacts" / item).glob(f"*/{META}")]
    assert folders, item
    return max(folders, key=lambda p: (p / META).stat().st_mtime_ns)


def final_status(corpus: Path) -> dict[str, str]:
    return {e["item"]: e["event"] for e in latest_events(corpus) if e["event"] not in ("planned", "running")}


@pytest.fixture
def corpus(tmp_path: Path) -> Path:
    from tests.test_engine import make_corpus

    path = make_corpus(tmp_path)
    assert run(path) == 0
    return path


def test_a_truncated_cached_file_is_found_and_made_again(corpus: Path) -> None:
    data = artifact_of(corpus, "ingest/T001") / "data.json"
    whole = data.read_bytes()
    with open(data, "r+b") as fh:
        fh.truncate(len(whole) // 2)
    reasons = plan_reasons(corpus)
    assert reasons["ingest/T001"].startswith("cached artifact is corrupt, made again: ")
    assert str(data) in reasons["ingest/T001"] and "truncated" in reasons["ingest/T001"]
    assert reasons["ingest/T002"] == "cached"
    assert run(corpus) == 0
    status = final_status(corpus)
    assert status["ingest/T001"] == "ok"                  # made again, not "cached"
    assert status["retarget/alpha/S0001"] == "cached"     # the same bytes again: cut off below
    assert data.read_bytes() == whole
    assert check_artifact(data.parent) == ""


def test_a_changed_or_added_file_is_found(corpus: Path) -> None:
    folder = artifact_of(corpus, "retarget/alpha/S0001")
    result = folder / "result.json"
    size = result.stat().st_size
    result.write_text("x" * size)                         # same size, other bytes, new mtime
    assert "was changed after it was made" in check_artifact(folder)
    assert run(corpus) == 0
    assert check_artifact(artifact_of(corpus, "retarget/alpha/S0001")) == ""
    (folder / "stray.bin").write_bytes(b"?")
    assert "stray.bin is not in" in check_artifact(folder)
    os.utime(result)                                      # touched only: hashed again, still good
    (folder / "stray.bin").unlink()
    assert check_artifact(folder) == ""


def test_an_unreadable_meta_is_not_a_cache_hit(corpus: Path) -> None:
    meta = artifact_of(corpus, "ingest/T002") / META
    meta.write_text('{"item": ')
    assert "is unreadable" in plan_reasons(corpus)["ingest/T002"]
    assert run(corpus) == 0
    assert final_status(corpus)["ingest/T002"] == "ok"


def test_an_artifact_from_before_file_digests_is_checked_whole_then_recorded(corpus: Path) -> None:
    folder = artifact_of(corpus, "ingest/T001")
    meta = json.loads((folder / META).read_text())
    (folder / META).write_text(json.dumps({k: v for k, v in meta.items() if k != FILES_KEY}))
    assert check_artifact(folder) == ""
    assert json.loads((folder / META).read_text())[FILES_KEY] == meta[FILES_KEY]
    (folder / META).write_text(json.dumps({k: v for k, v in meta.items() if k != FILES_KEY}))
    (folder / "data.json").write_text("{}")
    assert "differ from the output digest" in check_artifact(folder)


def published(corpus: Path, character: str = "alpha", sentence: str = "S0001") -> Path:
    return corpus.parent / "out" / character / f"{sentence}.json"


def test_deliverables_are_copies_and_an_edited_one_is_put_back(corpus: Path) -> None:
    deliverable = published(corpus)
    cached = artifact_of(corpus, "retarget/alpha/S0001") / "result.json"
    assert not os.path.samefile(deliverable, cached)
    original = cached.read_bytes()
    assert deliverable.read_bytes() == original
    with open(deliverable, "a") as fh:                    # someone edits the deliverable
        fh.write("edited")
    assert cached.read_bytes() == original                # the cache is not touched
    assert plan_reasons(corpus)["retarget/alpha/S0001"] == "cached"
    assert run(corpus) == 0
    assert deliverable.read_bytes() == original           # the next run puts the cache's bytes back


def test_a_deliverable_hard_linked_into_the_cache_is_replaced_by_a_copy(corpus: Path) -> None:
    deliverable = published(corpus)
    cached = artifact_of(corpus, "retarget/alpha/S0001") / "result.json"
    deliverable.unlink()
    os.link(cached, deliverable)                          # as the engine published before
    assert run(corpus) == 0
    assert not os.path.samefile(deliverable, cached)
    assert deliverable.read_bytes() == cached.read_bytes()


def cli(corpus: Path, command: str, *args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "pipeline", command, "--corpus", str(corpus), "--stages-dir", str(FIXTURE_STAGES),
           "--build", str(corpus.parent / "build"), *args]
    return subprocess.run(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True,
                          text=True, timeout=120)


def _overwrite(path: Path) -> None:
    path.write_bytes(b"this is not a database\n" * 50)


def _truncate(path: Path) -> None:
    os.truncate(path, 3000)


def _scramble(path: Path) -> None:
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 2048] = bytes((7 * i + 3) % 256 for i in range(2048))
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", [_overwrite, _truncate, _scramble])
def test_a_corrupt_state_database_is_moved_aside_and_rebuilt(corpus: Path, damage) -> None:
    state = corpus.parent / "build" / "state.sqlite"
    db = StateDB(state)        # enough rows that damage in the middle hits a table page
    for i in range(300):
        db.record_item(f"x/{i}", "0" * 24, {"pad": "p" * 300}, "ok", "run", None, None)
    db.commit()
    db._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    db.close()
    damage(state)
    for command, args in (("plan", ()), ("run", ("--scheduler", "sync"))):
        proc = cli(corpus, command, *args)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        assert "Traceback" not in proc.stderr
        warnings = [line for line in proc.stderr.splitlines() if line.startswith("warning:")]
        if command == "plan":
            assert len(warnings) == 1 and str(state) in warnings[0] and "rebuilt" in warnings[0]
        else:
            assert warnings == []                         # rebuilt once, by plan
    assert list(state.parent.glob("state.sqlite.corrupt-*"))
    assert "all items succeeded" in proc.stdout
    # the cache survived: the artifacts are found by their _meta.json
    counts = json.loads((corpus.parent / "build" / "runs" / "latest" / "run.json").read_text())["counts"]
    assert counts["ingest"] == {"cached": 3}


@pytest.mark.slow
def test_a_truncated_real_clean_npz_is_made_again(tmp_path: Path) -> None:
    """The issue's reproducer: ingest and clean of a real (generated) take, its clean.npz truncated."""
    corpus = small_corpus(tmp_path, n_sentences=1)
    assert run_cli(corpus, "--stage", "clean", "--scheduler", "sync").returncode == 0
    [take] = [p.name for p in (tmp_path / "build" / "artifacts" / "clean").iterdir()]
    npz = artifact_of(corpus, f"clean/{take}") / "clean.npz"
    whole = npz.read_bytes()
    os.truncate(npz, len(whole) - 1000)
    proc = run_cli(corpus, "--stage", "clean", "--scheduler", "sync")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert npz.read_bytes() == whole
    CleanTake.load(npz)
    events = latest_events(corpus)
    clean = [e for e in events if e["item"].startswith("clean/") and e["event"] == "planned"]
    assert clean and clean[0]["reason"].startswith("cached artifact is corrupt")
