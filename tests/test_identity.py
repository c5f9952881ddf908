"""One identity: an item is keyed on the manifest fields its stage declares and on what its
upstream items made (early cutoff); a stage reads nothing else; one upstream-failed decision.

On the fixture engine (tests/fixture_engine): ingest writes the C3D text without its ``#``
comment lines, and ignores its ``timeout_s`` parameter, so both change ingest's key but not its
output; retarget writes the text, so a change to it reruns retarget.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest

from pipeline.engine.executor import upstream_failure
from pipeline.engine.identity import output_digest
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

