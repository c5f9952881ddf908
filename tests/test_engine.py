"""The engine on tiny real stages (tests/fixture_engine): plan, cache, failure isolation, crashes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.engine.planner import Selection
from pipeline.engine.runner import RunOptions, lock, plan_corpus, run_corpus

ROOT = Path(__file__).resolve().parents[1]
FIXTURE_STAGES = ROOT / "tests" / "fixture_engine" / "stages"


def make_corpus(tmp: Path, *, n_takes: int = 3, broken: str | None = None) -> Path:
    (tmp / "takes").mkdir(parents=True, exist_ok=True)
    (tmp / "chars").mkdir(exist_ok=True)
    sentences, takes = [], []
    for t in range(1, n_takes + 1):
        tid = f"T{t:03d}"
        sids = [f"S{2 * t - 1:04d}", f"S{2 * t:04d}"]
        sentences += [{"id": s, "text": f"kalimat {s}"} for s in sids]
        (tmp / "takes" / f"{tid}.c3d").write_text(f"motion of {tid}" + (" BROKEN" if tid == broken else ""))
        (tmp / "takes" / f"{tid}.wav").write_text(f"audio of {tid}")
        takes.append({"id": tid, "c3d": f"takes/{tid}.c3d", "wav": f"takes/{tid}.wav", "sentences": sids})
    template = yaml.safe_load((ROOT / "manifests" / "characters" / "serpent.yaml").read_text())
    for name in ("alpha", "beta"):
        (tmp / "chars" / f"{name}.mesh").write_text(f"mesh of {name}")
        # a schema-valid character manifest (the fixture stages read only its mesh file)
        doc = {**template, "name": name, "mesh": f"{name}.mesh"}
        (tmp / "chars" / f"{name}.yaml").write_text(yaml.safe_dump(doc))
    manifest = {"corpus": "fixture", "sentences": sentences, "takes": takes,
                "characters": ["chars/alpha.yaml", "chars/beta.yaml"], "output": {"dir": "out"}}
    path = tmp / "corpus.yaml"
    path.write_text(yaml.safe_dump(manifest, sort_keys=False))
    return path


def options(corpus: Path, stages_dir: Path = FIXTURE_STAGES, **selection) -> RunOptions:
    return RunOptions(corpus=corpus, stages_dir=stages_dir, build_dir=corpus.parent / "build",
                      selection=Selection(**selection), scheduler="sync")


def run(corpus: Path, stages_dir: Path = FIXTURE_STAGES, **selection) -> int:
    import io

    return run_corpus(options(corpus, stages_dir, **selection), out=io.StringIO())


def plan_reasons(corpus: Path, stages: Path = FIXTURE_STAGES) -> dict[str, str]:
    plan, _ = plan_corpus(options(corpus, stages))
    return {i.item: ("cached" if i.cached else i.reason) for i in plan.items.values()}


@pytest.fixture
def corpus(tmp_path: Path) -> Path:
    return make_corpus(tmp_path)


@pytest.fixture
def stages(tmp_path: Path) -> Path:
    """A private copy of the fixture stage manifests, free to edit."""
    target = tmp_path / "stages"
    target.mkdir()
    for f in FIXTURE_STAGES.glob("*.yaml"):
        (target / f.name).write_text(f.read_text())
    return target


def latest_events(corpus: Path) -> list[dict]:
    path = corpus.parent / "build" / "runs" / "latest" / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_first_run_then_everything_cached(corpus: Path) -> None:
    assert run(corpus) == 0
    out = corpus.parent / "out"
    assert json.loads((out / "alpha" / "S0003.json").read_text())["text"] == "motion of T002"
    reasons = plan_reasons(corpus)
    assert {r for item, r in reasons.items() if not item.startswith("qa/")} == {"cached"}
    assert reasons["qa/corpus"] == "runs every time"
    assert run(corpus) == 0
    statuses = {e["item"]: e["event"] for e in latest_events(corpus) if e["event"] != "planned"}
    assert statuses["retarget/beta/S0006"] == "cached"
    assert statuses["qa/corpus"] == "ok"


def test_new_items_say_new(corpus: Path) -> None:
    reasons = plan_reasons(corpus)
    assert len(reasons) == 3 + 2 + 12 + 1
    assert set(reasons.values()) == {"new", "runs every time"}


def test_changed_source_invalidates_only_its_take(corpus: Path) -> None:
    assert run(corpus) == 0
    c3d = corpus.parent / "takes" / "T002.c3d"
    c3d.write_text("motion of T002, edited")
    reasons = plan_reasons(corpus)
    assert reasons["ingest/T002"] == "input changed (c3d)"
    # keyed on what ingest/T002 makes, which only its run can tell
    assert reasons["retarget/alpha/S0003"] == "runs if ingest/T002 changes"
    assert reasons["ingest/T001"] == "cached"
    assert reasons["retarget/alpha/S0001"] == "cached"
    assert run(corpus) == 0
    assert "edited" in (corpus.parent / "out" / "alpha" / "S0004.json").read_text()


def test_same_content_new_mtime_stays_cached(corpus: Path) -> None:
    assert run(corpus) == 0
    c3d = corpus.parent / "takes" / "T001.c3d"
    text = c3d.read_text()
    c3d.write_text(text)              # same bytes, new mtime: re-hashed, same digest
    os.utime(c3d, (1, 1))
    assert plan_reasons(corpus)["ingest/T001"] == "cached"


def set_corpus(corpus: Path, **changes) -> None:
    """Rewrite the corpus manifest with top-level keys replaced (``stage_parameters={...}``)."""
    doc = yaml.safe_load(corpus.read_text())
    doc.update(changes)
    corpus.write_text(yaml.safe_dump(doc, sort_keys=False))


def test_parameter_and_version_changes(corpus: Path, stages: Path) -> None:
    assert run(corpus, stages) == 0
    set_corpus(corpus, stage_parameters={"retarget": {"gain": 3}})
    reasons = plan_reasons(corpus, stages)
    assert reasons["retarget/alpha/S0001"] == "parameter changed (gain)"
    assert reasons["ingest/T001"] == "cached" and reasons["rig/alpha"] == "cached"
    manifest = stages / "retarget.yaml"
    doc = yaml.safe_load(manifest.read_text())
    doc["version"] = 2
    manifest.write_text(yaml.safe_dump(doc))
    assert plan_reasons(corpus, stages)["retarget/beta/S0002"] == "version changed (1 -> 2)"


def test_changing_one_character_invalidates_only_that_character(corpus: Path) -> None:
    assert run(corpus) == 0
    (corpus.parent / "chars" / "beta.mesh").write_text("a new beta mesh")
    reasons = plan_reasons(corpus)
    assert reasons["rig/beta"] == "input changed (mesh)"
    assert all(r == "runs if rig/beta changes" for i, r in reasons.items() if i.startswith("retarget/beta/"))
    assert all(r == "cached" for i, r in reasons.items() if "/alpha" in i or i.startswith("ingest/"))


def test_failure_isolation_with_one_broken_take(tmp_path: Path) -> None:
    corpus = make_corpus(tmp_path, broken="T002")
    assert run(corpus) == 2
    events = latest_events(corpus)
    final = {e["item"]: e for e in events if e["event"] not in ("planned", "running")}
    assert final["ingest/T002"]["event"] == "failed"
    assert final["ingest/T002"]["error_type"] == "InputError"
    assert final["ingest/T002"]["file"].endswith("T002.c3d")
    assert "broken" in final["ingest/T002"]["message"]
    assert final["retarget/alpha/S0003"]["event"] == "upstream-failed"
    assert final["retarget/alpha/S0005"]["event"] == "ok"
    assert final["qa/corpus"]["event"] == "ok"          # QA of the rest goes on
    qa = json.loads((tmp_path / "out" / "qa" / "summary.json").read_text())
    assert qa["n"] == 8                                  # 2 characters x 4 good sentences
    record = json.loads((tmp_path / "build" / "runs" / "latest" / "run.json").read_text())
    assert record["exit_code"] == 2
    assert "--items ingest/T002" in record["rerun_failures"]
    assert plan_reasons(corpus)["ingest/T002"] == "failed last time"
    # Fix the take: the rerun command's selection runs only the failure and its dependents.
    (tmp_path / "takes" / "T002.c3d").write_text("motion of T002")
    assert run(corpus, items=["ingest/T002"]) == 0
    ran = {e["item"] for e in latest_events(corpus) if e["event"] == "ok"}
    assert "ingest/T002" in ran and "retarget/beta/S0004" in ran
    assert "ingest/T001" not in ran


def test_missing_source_file_fails_only_its_take(corpus: Path) -> None:
    (corpus.parent / "takes" / "T003.wav").unlink()
    assert run(corpus) == 2
    final = {e["item"]: e for e in latest_events(corpus) if e["event"] in ("ok", "failed", "upstream-failed")}
    assert final["ingest/T003"]["event"] == "failed"
    assert "T003.wav" in final["ingest/T003"]["file"] and "not found" in final["ingest/T003"]["message"]
    assert final["retarget/alpha/S0001"]["event"] == "ok"


def test_crash_mid_item_then_rerun_completes(corpus: Path) -> None:
    victim = "retarget/alpha/S0003"
    cmd = [sys.executable, "-m", "pipeline", "run", "--corpus", str(corpus), "--stages-dir",
           str(FIXTURE_STAGES), "--build", str(corpus.parent / "build"), "--scheduler", "sync"]
    env = {**os.environ, "FX_KILL_ITEM": victim, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    artifacts = corpus.parent / "build" / "artifacts" / "retarget" / "alpha" / "S0003"
    assert not any((p / "_meta.json").exists() for p in artifacts.iterdir())   # nothing looks done
    assert not (corpus.parent / "out" / "alpha" / "S0003.json").exists()
    assert plan_reasons(corpus)[victim] == "new"
    env.pop("FX_KILL_ITEM")
    proc = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "removed 1 temporary folder" in proc.stdout
    assert [p.name for p in artifacts.iterdir()] == [p.name for p in artifacts.iterdir() if ".tmp-" not in p.name]
    assert json.loads((corpus.parent / "out" / "alpha" / "S0003.json").read_text())["sentence"] == "S0003"


def test_selectors(corpus: Path) -> None:
    plan, _ = plan_corpus(options(corpus, characters=["beta"], sentences=["S0003"]))
    assert sorted(plan.items) == ["ingest/T002", "qa/corpus", "retarget/beta/S0003", "rig/beta"]
    plan, _ = plan_corpus(options(corpus, stages=["rig"]))
    assert sorted(plan.items) == ["rig/alpha", "rig/beta"]
    assert run(corpus) == 0
    plan, _ = plan_corpus(options(corpus, stages=["ingest"], force=True))
    assert {i.reason for i in plan.items.values()} == {"forced"}


def test_second_run_refuses_while_lock_is_held(corpus: Path) -> None:
    import io

    out = io.StringIO()
    with lock(corpus.parent / "build" / ".lock"):
        assert run_corpus(options(corpus), out=out) == 1
    assert "is held by pid" in out.getvalue()


def test_local_dask_cluster_gives_the_same_outputs(tmp_path: Path) -> None:
    import io

    a = make_corpus(tmp_path / "a")
    b = make_corpus(tmp_path / "b")
    assert run(a) == 0
    opts = options(b)
    opts.scheduler, opts.workers = "local", 2
    assert run_corpus(opts, out=io.StringIO()) == 0
    files_a = sorted(p.relative_to(tmp_path / "a" / "out") for p in (tmp_path / "a" / "out").rglob("*.json"))
    files_b = sorted(p.relative_to(tmp_path / "b" / "out") for p in (tmp_path / "b" / "out").rglob("*.json"))
    assert files_a == files_b and len(files_a) == 13
    for rel in files_a:
        if rel.parts[0] != "qa":
            assert (tmp_path / "a" / "out" / rel).read_bytes() == (tmp_path / "b" / "out" / rel).read_bytes()
    running = [e for e in latest_events(b) if e["event"] == "running"]
    assert len({e["pid"] for e in running}) >= 1 and len(running) == 18


def test_an_all_input_whose_every_item_failed_is_upstream_failed(tmp_path: Path) -> None:
    """qa runs on the good sentences; with no good sentence at all it is upstream-failed."""
    corpus = make_corpus(tmp_path, n_takes=1, broken="T001")
    assert run(corpus) == 2
    final = {e["item"]: e for e in latest_events(corpus) if e["event"] in ("ok", "failed", "upstream-failed")}
    assert final["qa/corpus"]["event"] == "upstream-failed"
    assert "retarget/alpha/S0001" in final["qa/corpus"]["upstream"]


def test_items_carry_the_digests_of_the_sources_behind_them(corpus: Path, stages: Path) -> None:
    """Stages that declare ``source_digests`` get the planner's content digests (no stage re-reads
    source files to hash them)."""
    from pipeline.engine.state import sha256_file

    manifest = stages / "retarget.yaml"
    manifest.write_text(manifest.read_text() + "reads: [source_digests]\n")
    plan, _ = plan_corpus(options(corpus, stages))
    digests = plan.items["retarget/beta/S0003"].context["source_digests"]
    tmp = corpus.parent
    assert digests == {
        "take.c3d": sha256_file(tmp / "takes" / "T002.c3d"),
        "take.wav": sha256_file(tmp / "takes" / "T002.wav"),
        "character.manifest": sha256_file(tmp / "chars" / "beta.yaml"),
        "character.mesh": sha256_file(tmp / "chars" / "beta.mesh"),
    }
    assert "source_digests" not in plan.items["qa/corpus"].context
    assert plan.items["ingest/T001"].context["source_digests"] == {}      # ingest does not declare it


REPORT_STAGE = """\
name: report
version: 1
implementation: tests.fixture_engine.stage_report
partition: sentence_character
inputs:
  rig: {stage: rig}
  result: {stage: retarget, optional: true}
outputs: [report.json]
publish:
  report.json: "{character}/{sentence}.report.json"
"""


def test_an_optional_input_that_failed_is_run_without_and_not_cached(tmp_path: Path, monkeypatch) -> None:
    """The take page's rule: an item runs after an optional upstream item even when it failed,
    publishes what it made without it, and is made again once that upstream item succeeds (its
    key is the same, so only the missing cache entry can say so)."""
    corpus = make_corpus(tmp_path)
    stages_dir = tmp_path / "stages"
    stages_dir.mkdir()
    for f in FIXTURE_STAGES.glob("*.yaml"):
        (stages_dir / f.name).write_text(f.read_text())
    (stages_dir / "report.yaml").write_text(REPORT_STAGE)
    monkeypatch.setenv("FX_FAIL_ITEM", "retarget/alpha/S0003")
    assert run(corpus, stages_dir) == 2
    final = {e["item"]: e for e in latest_events(corpus) if e["event"] in ("ok", "failed", "upstream-failed")}
    assert final["retarget/alpha/S0003"]["event"] == "failed"
    assert final["report/alpha/S0003"]["event"] == "ok"
    out = tmp_path / "out" / "alpha"
    assert json.loads((out / "S0003.report.json").read_text()) == {"text": None}
    assert json.loads((out / "S0001.report.json").read_text()) == {"text": "motion of T001"}
    reasons = plan_reasons(corpus, stages_dir)
    assert reasons["report/alpha/S0003"] == "made without result last time"
    assert reasons["retarget/alpha/S0003"] == "failed last time"
    assert reasons["report/alpha/S0001"] == "cached"
    # The failure goes away: the retarget item (same key) and the report are made again.
    monkeypatch.delenv("FX_FAIL_ITEM")
    assert run(corpus, stages_dir) == 0
    ran = {e["item"] for e in latest_events(corpus) if e["event"] == "ok"}
    assert {"retarget/alpha/S0003", "report/alpha/S0003"} <= ran and "report/alpha/S0001" not in ran
    assert json.loads((out / "S0003.report.json").read_text()) == {"text": "motion of T002"}
    assert plan_reasons(corpus, stages_dir)["report/alpha/S0003"] == "cached"
