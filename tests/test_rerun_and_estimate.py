"""The summary's rerun command, ``--items --force``, the progress counts (issue 17, defect 8) and
``plan``'s estimate of size, time and free space (the issue's last paragraph), through the real
commands on the engine's fixture corpus."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.engine.estimate import Estimate, estimate_plan, space_warnings
from pipeline.engine.manifests import load_stages
from pipeline.engine.runner import plan_corpus
from pipeline.engine.state import StateDB
from tests.test_disk_full import stages_with_frames
from tests.test_engine import FIXTURE_STAGES, ROOT, make_corpus, options, run

ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def cli(corpus: Path, command: str, *args: str, stages: Path = FIXTURE_STAGES) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "pipeline", command, "--corpus", str(corpus), "--stages-dir", str(stages),
           "--build", str(corpus.parent / "build"), *args]
    return subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)


def record(corpus: Path) -> dict:
    return json.loads((corpus.parent / "build" / "runs" / "latest" / "run.json").read_text())


def planned(corpus: Path) -> list[str]:
    events = (corpus.parent / "build" / "runs" / "latest" / "events.jsonl").read_text().splitlines()
    return [e["item"] for e in map(json.loads, events) if e["event"] == "planned"]


def test_the_rerun_command_keeps_the_runs_scope_and_reruns_only_the_failures(tmp_path: Path) -> None:
    corpus = make_corpus(tmp_path / "c", n_takes=3, broken="T002")
    proc = cli(corpus, "run", "--scheduler", "sync", "--character", "alpha", "--sentences", "S0001-S0004")
    assert proc.returncode == 2, proc.stdout + proc.stderr
    first = planned(corpus)
    rerun = record(corpus)["rerun_failures"]
    words = shlex.split(rerun)
    for option, value in (("--character", "alpha"), ("--sentences", "S0001-S0004"), ("--items", "ingest/T002"),
                          ("--build", str(corpus.parent / "build")), ("--stages-dir", str(FIXTURE_STAGES))):
        assert words[words.index(option) + 1] == value, rerun
    assert rerun in proc.stdout                                # the summary prints the same command
    (corpus.parent / "takes" / "T002.c3d").write_text("motion of T002")   # the take is fixed
    again = subprocess.run(words, cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stdout + again.stderr
    # the failure, what follows it and what it needs, inside the first run's scope: not the corpus
    assert set(planned(corpus)) <= set(first)
    assert not any("beta" in i or "S0005" in i for i in planned(corpus))
    counts = record(corpus)["counts"]
    assert counts["ingest"] == {"ok": 1, "cached": 1} and counts["retarget"] == {"ok": 2, "cached": 2}


def test_items_with_force_forces_only_the_named_items(tmp_path: Path) -> None:
    corpus = make_corpus(tmp_path / "c")
    assert run(corpus) == 0
    proc = cli(corpus, "plan", "--json", "--items", "ingest/T001", "--force")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    reasons = {r["item"]: r["reason"] for r in json.loads(proc.stdout)["items"]}
    assert reasons["ingest/T001"] == "forced"
    assert [i for i, r in reasons.items() if r == "forced"] == ["ingest/T001"]
    assert reasons["rig/alpha"] == "cached"
    assert reasons["retarget/alpha/S0001"] == "runs if ingest/T001 changes"
    proc = cli(corpus, "run", "--scheduler", "sync", "--items", "ingest/T001", "--force")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    counts = record(corpus)["counts"]
    assert counts["ingest"]["ok"] == 1 and counts["rig"] == {"cached": 2}
    assert "ok" not in counts["retarget"]                     # the same output: cut off below


def test_progress_counts_upstream_failed_apart_from_failed(tmp_path: Path) -> None:
    corpus = make_corpus(tmp_path / "c", n_takes=3, broken="T002")
    proc = cli(corpus, "run", "--scheduler", "sync")
    assert proc.returncode == 2
    progress = [line for line in proc.stdout.splitlines() if line.startswith("  [")]
    # one take failed; its 2 sentences on 2 characters did not run
    assert "; failed 1, upstream-failed 4;" in progress[-1], progress[-1]


def test_plan_estimates_from_the_last_runs_measurements(tmp_path: Path) -> None:
    corpus = make_corpus(tmp_path / "c")
    assert run(corpus, stages_dir=FIXTURE_STAGES) == 0
    state = StateDB(corpus.parent / "build" / "state.sqlite")
    measured = state.measurements()
    state.close()
    artifacts = corpus.parent / "build" / "artifacts" / "ingest" / "T001"
    [folder] = [p for p in artifacts.iterdir()]
    assert measured["ingest/T001"]["bytes"] == (folder / "data.json").stat().st_size
    assert measured["retarget/alpha/S0001"]["published_bytes"] == measured["retarget/alpha/S0001"]["bytes"] > 0
    plan, _ = plan_corpus(options(corpus))
    est = estimate_plan(plan, load_stages(FIXTURE_STAGES), measured)
    assert est.items == 1 and est.sources["measured"] == 1        # qa runs every time
    for item in plan.items.values():
        item.cached, item.waits_on = False, []                     # as if everything were to run
    est = estimate_plan(plan, load_stages(FIXTURE_STAGES), measured)
    assert est.items == len(plan.items)
    assert est.bytes == pytest.approx(sum(m["bytes"] for m in measured.values()))
    new = {k: v for k, v in measured.items() if k != "ingest/T003"}
    est = estimate_plan(plan, load_stages(FIXTURE_STAGES), new)   # an item that never ran: its stage's mean
    assert est.sources["stage mean"] == 1


def test_space_warnings_from_given_free_space() -> None:
    est = Estimate(items=10, bytes=300e6, published_bytes=453e6, seconds=600.0)
    build, out = Path("/b"), Path("/o")
    def volumes(figures: dict[Path, tuple[float, int]]):
        return lambda path: (int(figures[path][0]), figures[path][1])

    apart = volumes({build: (10e9, 1), out: (100e6, 2)})
    [warning] = space_warnings(est, build_dir=build, output_dir=out, free_of=apart)
    assert warning.startswith("/o has 100.0 MB free; the run would publish about 453.0 MB")
    one = volumes({build: (600e6, 1), out: (600e6, 1)})   # one volume: the cache and the deliverables add up
    [warning] = space_warnings(est, build_dir=build, output_dir=out, free_of=one)
    assert "one volume with 600.0 MB free" in warning and "753.0 MB" in warning
    roomy = volumes({build: (1e12, 1), out: (1e12, 1)})
    assert space_warnings(est, build_dir=build, output_dir=out, free_of=roomy) == []


def test_plan_warns_when_the_output_volume_is_short(tmp_path: Path) -> None:
    from tests.test_disk_full import FRAMES_STAGE

    corpus = make_corpus(tmp_path / "c")
    stages = stages_with_frames(tmp_path)
    (stages / "frames.yaml").write_text(FRAMES_STAGE + "estimate: {output_mb: 5, published_mb: 5, seconds: 2}\n")
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(out)], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs (needs root or CAP_SYS_ADMIN): {proc.stderr.strip()}")
    try:
        proc = cli(corpus, "plan", "--out", str(out), stages=stages)
    finally:
        subprocess.run(["umount", "-l", str(out)], check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = proc.stdout.splitlines()
    [estimate] = [line for line in lines if line.startswith("estimate:")]
    assert "publish 60.0 MB to" in estimate and "24 s of work" in estimate     # 12 frames items x 5 MB, 2 s
    [figures] = [line for line in lines if line.startswith("  figures:")]
    assert "12 from the stage manifests' declared figures (frames)" in figures
    [warning] = [line for line in lines if line.startswith("warning:")]
    assert f"{out} has 1.0 MB free; the run would publish about 60.0 MB" in warning
    json_plan = cli(corpus, "plan", "--json", stages=stages)
    assert json.loads(json_plan.stdout)["estimate"]["sources"]["declared"] == 12


def test_selection_force_without_items_still_forces_the_selected_stages(tmp_path: Path) -> None:
    corpus = make_corpus(tmp_path / "c")
    assert run(corpus) == 0
    plan, _ = plan_corpus(options(corpus, stages=["retarget"], force=True))
    forced = {i.item for i in plan.items.values() if i.reason == "forced"}
    assert forced == {i.item for i in plan.items.values() if i.stage == "retarget"}
