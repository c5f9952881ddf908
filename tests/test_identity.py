"""One identity: an item is keyed on the manifest fields its stage declares and on what its
upstream items made (early cutoff); a stage reads nothing else; one upstream-failed decision.

On the fixture engine (tests/fixture_engine): ingest writes the C3D text without its ``#``
comment lines, and ignores its ``timeout_s`` parameter, so both change ingest's key but not its
output; retarget writes the text, so a change to it reruns retarget.

The primitives under it (key, output digest, the artifact check) on small real folders: known
answers from hashlib and importlib.metadata, exact refusals naming the file and the cause, and
permissions as an ordinary user sees them (``nobody`` when the tests run as root).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import sqlite3
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from pipeline.engine import identity
from pipeline.engine.executor import upstream_failure
from pipeline.engine.identity import (
    FILES_KEY,
    KEY_LIBRARIES,
    META,
    check_artifact,
    digest,
    hash_files,
    item_key,
    library_versions,
    meta_output_digest,
    output_digest,
)
from pipeline.engine.item import Declared, UndeclaredReadError
from pipeline.engine.manifests import load_stages
from pipeline.engine.runner import plan_corpus
from pipeline.engine.state import StateDB
from pipeline.errors import ManifestError
from tests.test_engine import FIXTURE_STAGES, latest_events, make_corpus, options, plan_reasons, run, set_corpus


@pytest.fixture
def corpus(tmp_path: Path) -> Path:
    return make_corpus(tmp_path)


def final(corpus: Path) -> dict[str, dict]:
    return {e["item"]: e for e in latest_events(corpus) if e["event"] in ("ok", "cached", "failed", "upstream-failed")}


def run_record(corpus: Path) -> dict:
    return json.loads((corpus.parent / "build" / "runs" / "latest" / "run.json").read_text())


def out_bytes(corpus: Path) -> dict[str, bytes]:
    out = corpus.parent / "out"
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*.json")) if "qa" not in p.parts}


# -- early cutoff ------------------------------------------------------------------------------


def test_a_change_that_leaves_the_output_unchanged_stops_the_cascade(corpus: Path, capsys) -> None:
    assert run(corpus) == 0
    before = out_bytes(corpus)
    set_corpus(corpus, stage_parameters={"ingest": {"timeout_s": 60}})
    reasons = plan_reasons(corpus)
    assert {reasons[f"ingest/T00{t}"] for t in (1, 2, 3)} == {"parameter changed (timeout_s)"}
    assert reasons["retarget/alpha/S0003"] == "runs if ingest/T002 changes"
    assert reasons["rig/alpha"] == "cached" and reasons["rig/beta"] == "cached"

    from pipeline.cli.main import main

    assert main(["plan", "--corpus", str(corpus), "--stages-dir", str(FIXTURE_STAGES),
                 "--build", str(corpus.parent / "build")]) == 0
    assert "(12 only if their upstream output changes)" in capsys.readouterr().out

    assert run(corpus) == 0
    events = final(corpus)
    assert {events[f"ingest/T00{t}"]["event"] for t in (1, 2, 3)} == {"ok"}
    retargets = [e for i, e in events.items() if i.startswith("retarget/")]
    assert len(retargets) == 12
    assert all(e["event"] == "cached" and e["reason"] == "cut off: inputs unchanged" for e in retargets)
    assert run_record(corpus)["counts"]["retarget"] == {"cached": 12}
    summary = (corpus.parent / "build" / "runs" / "latest" / "summary.txt").read_text()
    assert "retarget" in summary and "      0      12" in summary
    assert out_bytes(corpus) == before
    # and the next plan finds everything cached, under the new ingest keys
    assert {r for i, r in plan_reasons(corpus).items() if not i.startswith("qa/")} == {"cached"}


def test_an_edit_that_ingest_drops_reruns_ingest_only(corpus: Path) -> None:
    assert run(corpus) == 0
    c3d = corpus.parent / "takes" / "T002.c3d"
    c3d.write_text("# exported by the fixture\n" + c3d.read_text())
    reasons = plan_reasons(corpus)
    assert reasons["ingest/T002"] == "input changed (c3d)"
    assert reasons["retarget/beta/S0004"] == "runs if ingest/T002 changes"
    assert run(corpus) == 0
    events = final(corpus)
    assert events["ingest/T002"]["event"] == "ok"
    assert events["retarget/beta/S0004"]["reason"] == "cut off: inputs unchanged"


def test_a_change_that_alters_the_output_reruns_below(corpus: Path) -> None:
    assert run(corpus) == 0
    (corpus.parent / "takes" / "T002.c3d").write_text("motion of T002, again")
    assert run(corpus) == 0
    events = final(corpus)
    assert events["ingest/T002"]["event"] == "ok"
    assert {events[f"retarget/{c}/S000{s}"]["event"] for c in ("alpha", "beta") for s in (3, 4)} == {"ok"}
    assert events["retarget/alpha/S0001"]["event"] == "cached" and "reason" not in events["retarget/alpha/S0001"]
    assert json.loads((corpus.parent / "out" / "beta" / "S0003.json").read_text())["text"] == "motion of T002, again"


def test_the_output_digest_is_recorded_in_meta_and_state(corpus: Path) -> None:
    assert run(corpus) == 0
    plan, _ = plan_corpus(options(corpus))
    item = plan.items["ingest/T001"]
    meta = json.loads((Path(item.artifact) / "_meta.json").read_text())
    assert meta["output_digest"] == output_digest(item.artifact) == item.output_digest
    db = sqlite3.connect(corpus.parent / "build" / "state.sqlite")
    row = db.execute("SELECT key, output_digest FROM item WHERE item = 'ingest/T001'").fetchone()
    assert row == (item.key, meta["output_digest"])
    # downstream keys are made from it
    assert plan.items["retarget/alpha/S0001"].parts["inputs"]["clip"] == meta["output_digest"]


def test_the_digest_covers_names_and_bytes_but_not_the_metadata(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    (tmp_path / "a.json").write_text("1")
    (tmp_path / "sub" / "b.bin").write_bytes(b"\x00\x01")
    first = output_digest(tmp_path)
    (tmp_path / "_meta.json").write_text('{"started": 1}')
    assert output_digest(tmp_path) == first
    (tmp_path / "sub" / "b.bin").write_bytes(b"\x00\x02")
    assert output_digest(tmp_path) != first
    (tmp_path / "sub" / "b.bin").write_bytes(b"\x00\x01")
    (tmp_path / "a.json").rename(tmp_path / "c.json")
    assert output_digest(tmp_path) != first


def test_a_lost_state_database_reads_the_digests_from_the_artifacts(corpus: Path) -> None:
    assert run(corpus) == 0
    for f in (corpus.parent / "build").glob("state.sqlite*"):
        f.unlink()
    reasons = plan_reasons(corpus)
    assert {r for i, r in reasons.items() if not i.startswith("qa/")} == {"cached"}


def test_a_state_database_from_before_early_cutoff_is_migrated(tmp_path: Path) -> None:
    db = sqlite3.connect(tmp_path / "state.sqlite")
    db.execute("CREATE TABLE item (item TEXT PRIMARY KEY, key TEXT NOT NULL, parts TEXT NOT NULL, "
               "status TEXT NOT NULL, run_id TEXT, updated REAL NOT NULL, error TEXT)")
    db.execute("INSERT INTO item VALUES ('ingest/T001', 'k', '{}', 'ok', 'r', 0, NULL)")
    db.commit()
    db.close()
    state = StateDB(tmp_path / "state.sqlite")
    assert state.outcomes() == {"ingest/T001": ("k", "ok", None)}
    state.record_item("ingest/T001", "k2", {}, "ok", "r2", None, "d")
    assert state.outcomes()["ingest/T001"] == ("k2", "ok", "d")
    state.close()


# -- what a stage reads ----------------------------------------------------------------------


PEEK = """\
name: peek
version: 1
implementation: tests.fixture_engine.stage_peek
partition: take
inputs:
  c3d: {source: take.c3d}
outputs: [peek.json]
"""


@pytest.fixture
def peek_stages(tmp_path: Path) -> Path:
    stages = tmp_path / "stages"
    stages.mkdir()
    for f in FIXTURE_STAGES.glob("*.yaml"):
        (stages / f.name).write_text(f.read_text())
    return stages


def test_an_undeclared_read_fails_the_item(corpus: Path, peek_stages: Path) -> None:
    (peek_stages / "peek.yaml").write_text(PEEK)
    assert run(corpus, peek_stages) == 2
    event = final(corpus)["peek/T001"]
    assert event["event"] == "failed" and event["error_type"] == "UndeclaredReadError"
    assert "take.offset_ms" in event["message"] and "reads:" in event["message"]


def test_a_declared_field_is_in_the_key_of_that_stage_only(corpus: Path, peek_stages: Path) -> None:
    (peek_stages / "peek.yaml").write_text(PEEK + "reads: [take.offset_ms]\n")
    assert run(corpus, peek_stages) == 0
    import yaml

    doc = yaml.safe_load(corpus.read_text())
    doc["takes"][0]["offset_ms"] = 120
    corpus.write_text(yaml.safe_dump(doc, sort_keys=False))
    reasons = plan_reasons(corpus, peek_stages)
    assert reasons["peek/T001"] == "manifest entry changed (take.offset_ms)"
    assert reasons["ingest/T001"] == "cached"          # ingest does not read it
    assert reasons["peek/T002"] == "cached"
    assert run(corpus, peek_stages) == 0
    assert json.loads((Path(plan_corpus(options(corpus, peek_stages))[0].items["peek/T001"].artifact)
                       / "peek.json").read_text()) == {"offset_ms": 120}


def test_declared_views_refuse_every_undeclared_read() -> None:
    take = Declared("take", {"id": "T001", "offset_ms": None}, "align")
    assert take["id"] == "T001" and take.get("offset_ms") is None and "offset_ms" in take
    for read in (lambda: take["ranges"], lambda: take.get("ranges"), lambda: take.get("ranges", []),
                 lambda: "ranges" in take):
        with pytest.raises(UndeclaredReadError, match=r"stage align read take\.ranges"):
            read()
    empty = Declared("markerset", {}, "ingest")
    with pytest.raises(UndeclaredReadError):
        (empty or {}).get("labels")  # type: ignore[call-overload]  # an empty view is still true
    assert dict(take) == {"id": "T001", "offset_ms": None}
    sources = Declared("source_digests", {"take.c3d": "d"}, "stats", whole=True)   # reads: [source_digests]
    assert sources.get("character.mesh") is None and "take.c3d" in sources


@pytest.mark.parametrize(("reads", "words"), [
    ("[take.offest_ms]", "unknown field 'take.offest_ms'"),
    ("[sentence.text]", "a take stage cannot read 'sentence.text'"),
    ("[markerset.heads]", "unknown field 'markerset.heads'"),
    ("[corpus.run_id]", "a take stage cannot read"),
])
def test_reads_are_checked_against_the_partition(peek_stages: Path, reads: str, words: str) -> None:
    (peek_stages / "peek.yaml").write_text(PEEK + f"reads: {reads}\n")
    with pytest.raises(ManifestError) as info:
        load_stages(peek_stages)
    assert info.value.key_path == "reads[0]" and words in info.value.reason


def test_a_cached_stage_cannot_read_the_run_id(peek_stages: Path) -> None:
    qa = (FIXTURE_STAGES / "qa.yaml").read_text().replace("cache: false\n", "")
    (peek_stages / "qa.yaml").write_text(qa)
    with pytest.raises(ManifestError, match="changes on every run"):
        load_stages(peek_stages)


# -- the upstream-failed decision ----------------------------------------------------------------


def test_one_upstream_failed_decision() -> None:
    status = {"a": "ok", "b": "failed", "c": "upstream-failed", "d": None}.get
    assert upstream_failure({"x": {"item": "a"}}, status) == []
    assert upstream_failure({"x": {"item": "b"}, "y": {"item": "a"}}, status) == ["b"]
    assert upstream_failure({"x": {"item": "b", "optional": True}}, status) == []
    assert upstream_failure({"x": {"item": "d"}}, status) == []              # not known yet
    assert upstream_failure({"x": {"items": ["a", "b"]}}, status) == []     # runs on what succeeded
    assert upstream_failure({"x": {"items": ["b", "c"]}}, status) == ["b", "c"]
    assert upstream_failure({"x": {"items": ["b", "c"], "optional": True}}, status) == []
    assert upstream_failure({"x": {"items": []}}, status) == []



# -- the key and digest primitives, against hashlib and importlib.metadata -------------------------


def test_the_key_is_the_sha256_of_canonical_json() -> None:
    # canonical: sorted keys, no spaces (the bytes every existing artifact folder's name was made of)
    want = hashlib.sha256(b'{"a":"x","b":[1,{"c":null}]}').hexdigest()
    assert digest({"b": [1, {"c": None}], "a": "x"}) == want
    assert item_key({"b": [1, {"c": None}], "a": "x"}) == want[:24]


def test_every_key_library_has_its_installed_version_or_absent(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(identity, "KEY_LIBRARIES", (*KEY_LIBRARIES, "no-such-distribution-in-any-key"))
    assert library_versions() == {**{name: importlib.metadata.version(name) for name in KEY_LIBRARIES},
                                  "no-such-distribution-in-any-key": "absent"}


def make_artifact(folder: Path, files: dict[str, bytes], *, record: bool = True, **meta) -> Path:
    """An artifact folder with these files and a ``_meta.json`` as the executor writes it (the
    per-file record left out with ``record=False``: a folder from before per-file digests)."""
    folder.mkdir()
    for rel, data in files.items():
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        (folder / rel).write_bytes(data)
    found, per_file = hash_files(folder)
    doc = {"item": "ingest/T001", "output_digest": found, **({FILES_KEY: per_file} if record else {}), **meta}
    (folder / META).write_text(json.dumps({k: v for k, v in doc.items() if v is not None}, indent=1, sort_keys=True))
    return folder


def read_meta(folder: Path) -> dict:
    return json.loads((folder / META).read_text())


FILES = {"a.json": b"12345", "sub/b.bin": b"\x00\x01"}


def test_hash_files_records_each_files_sha256_size_and_mtime(tmp_path: Path) -> None:
    folder = make_artifact(tmp_path / "art", FILES)
    found, record = hash_files(folder)
    assert record == {rel: {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data),
                            "mtime_ns": (folder / rel).stat().st_mtime_ns} for rel, data in FILES.items()}
    # the output digest: relative POSIX name, size and bytes of each file, by name
    whole = b"".join(f"{rel}\0{len(data)}\0".encode() + data for rel, data in sorted(FILES.items()))
    assert found == output_digest(folder) == hashlib.sha256(whole).hexdigest()


def test_a_folder_as_made_and_a_touched_file_pass_the_check(tmp_path: Path) -> None:
    folder = make_artifact(tmp_path / "art", FILES)
    assert check_artifact(folder) == ""
    a = folder / "a.json"
    os.utime(a, ns=(a.stat().st_atime_ns, a.stat().st_mtime_ns + 10**9))   # touched: read again, same bytes
    assert check_artifact(folder) == ""


def test_a_file_whose_size_and_mtime_match_is_not_read_again(tmp_path: Path) -> None:
    """One ``stat`` per file: a recorded sha256 is compared only when the mtime changed."""
    folder = make_artifact(tmp_path / "art", FILES)
    meta = read_meta(folder)
    meta[FILES_KEY]["a.json"]["sha256"] = "0" * 64
    (folder / META).write_text(json.dumps(meta))
    assert check_artifact(folder) == ""
    a = folder / "a.json"
    os.utime(a, ns=(a.stat().st_atime_ns, a.stat().st_mtime_ns + 10**9))
    assert check_artifact(folder) == f"{a} was changed after it was made (its sha256 differs from _meta.json's)"


def _same_size_edit(folder: Path) -> None:
    (folder / "a.json").write_bytes(b"54321")
    os.utime(folder / "a.json", ns=(0, 10**9))      # a new mtime however coarse the file system's clock


DAMAGE: list[tuple[Callable[[Path], object], str]] = [
    (lambda f: (f / "a.json").write_bytes(b"12"),
     "{f}/a.json is 2 bytes, 5 when it was made (truncated or overwritten)"),
    (_same_size_edit, "{f}/a.json was changed after it was made (its sha256 differs from _meta.json's)"),
    (lambda f: (f / "sub" / "b.bin").unlink(), "{f}/sub/b.bin is missing"),
    (lambda f: [(f / n).write_bytes(b"?") for n in ("y.bin", "x.bin")],
     "{f}/x.bin is not in _meta.json's record of the artifact's files"),
    (lambda f: (f / META).write_text("[1, 2]"), "{f}/_meta.json is unreadable (not a JSON object)"),
]


@pytest.mark.parametrize(("damage", "words"), DAMAGE, ids=["truncated", "edited", "missing", "stray", "not-an-object"])
def test_a_damaged_artifact_is_refused_naming_the_file_and_the_cause(tmp_path: Path, damage, words: str) -> None:
    folder = make_artifact(tmp_path / "art", FILES)
    damage(folder)
    assert check_artifact(folder) == words.format(f=folder)


def test_a_file_that_cannot_be_read_is_named_with_the_cause(tmp_path: Path) -> None:
    target = tmp_path / "upstream.bin"
    target.write_bytes(b"made upstream")
    folder = make_artifact(tmp_path / "art", FILES)
    (folder / "link.bin").symlink_to(target)           # a stage's link to a file it did not copy
    make_artifact(tmp_path / "old", {}, record=False)  # (the same link in a folder from before the record)
    (tmp_path / "old" / "link.bin").symlink_to(target)
    found, record = hash_files(folder)
    (folder / META).write_text(json.dumps({"output_digest": found, FILES_KEY: record}))
    assert check_artifact(folder) == ""
    target.unlink()
    assert check_artifact(folder) == f"{folder}/link.bin is unreadable (No such file or directory)"
    assert check_artifact(tmp_path / "old") == f"{tmp_path / 'old'} is unreadable (No such file or directory)"


@contextmanager
def without_root() -> Iterator[None]:
    """File permissions as an ordinary user sees them: root ignores them, so a test run as root
    does its checks as ``nobody`` (on relative paths from the folder: its parents are private)."""
    if os.geteuid() != 0:
        yield
        return
    os.seteuid(65534)
    try:
        yield
    finally:
        os.seteuid(0)


def test_a_file_or_folder_without_read_permission_is_named_with_the_cause(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    folder = make_artifact(tmp_path / "art", FILES)
    monkeypatch.chdir(folder)
    a, sub = folder / "a.json", folder / "sub"
    os.utime(a, ns=(0, 10**9))
    a.chmod(0)
    try:
        with without_root():
            assert check_artifact(".") == "./a.json is unreadable (Permission denied)"
        a.chmod(0o644)
        sub.chmod(0)
        with without_root():
            assert check_artifact(".") == ". is unreadable (Permission denied)"
    finally:
        a.chmod(0o644)
        sub.chmod(0o755)


# -- a folder from before the per-file record ------------------------------------------------------


def test_a_folder_from_before_the_record_is_hashed_whole_then_recorded(tmp_path: Path) -> None:
    folder = make_artifact(tmp_path / "art", FILES, record=False, summary={"frames": 3})
    before = read_meta(folder)
    assert check_artifact(folder) == ""
    assert read_meta(folder) == {**before, FILES_KEY: hash_files(folder)[1]}
    assert sorted(p.name for p in folder.iterdir()) == ["_meta.json", "a.json", "sub"]    # no temporary left
    assert check_artifact(folder) == ""                 # from the record now


def test_a_changed_folder_from_before_the_record_is_refused(tmp_path: Path) -> None:
    folder = make_artifact(tmp_path / "art", FILES, record=False)
    before = (folder / META).read_bytes()
    (folder / "a.json").write_bytes(b"54321")
    assert check_artifact(folder) == f"{folder}: its files differ from the output digest _meta.json records"
    assert (folder / META).read_bytes() == before       # no record of what is wrong


def test_a_folder_with_no_digest_at_all_gains_both(tmp_path: Path) -> None:
    """A ``_meta.json`` from before output digests: nothing to compare, the folder is recorded as it is."""
    folder = make_artifact(tmp_path / "art", FILES, record=False, output_digest=None)
    assert "output_digest" not in read_meta(folder)
    assert check_artifact(folder) == ""
    found, record = hash_files(folder)
    assert read_meta(folder) == {"item": "ingest/T001", "output_digest": found, FILES_KEY: record}


def test_a_read_only_folder_from_before_the_record_is_checked_without_it(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """A cache on a read-only share: the record cannot be added, the check still answers."""
    folder = make_artifact(tmp_path / "art", FILES, record=False)
    before = (folder / META).read_bytes()
    monkeypatch.chdir(folder)
    folder.chmod(0o555)
    try:
        with without_root():
            assert check_artifact(".") == ""
    finally:
        folder.chmod(0o755)
    assert (folder / META).read_bytes() == before
    assert sorted(p.name for p in folder.iterdir()) == ["_meta.json", "a.json", "sub"]


# -- the recorded output digest ----------------------------------------------------------------------


def test_the_recorded_output_digest_is_trusted_and_a_missing_one_hashed(tmp_path: Path) -> None:
    folder = make_artifact(tmp_path / "art", FILES, output_digest="as recorded")
    assert meta_output_digest(folder) == "as recorded"          # read, not hashed again
    (folder / META).write_text(json.dumps({"output_digest": ""}))
    assert meta_output_digest(folder) == output_digest(folder)
    (folder / META).unlink()
    assert meta_output_digest(folder) == output_digest(folder) == hash_files(folder)[0]
