"""Faults a nightly job meets: the whole job killed and resumed, a worker killed mid-item,
two jobs on the same output tree at once.

The kill-and-resume test runs the real stages on a 3-sentence corpus (renders 64x64, every 5th
frame) on a local dask cluster; the worker and lock tests run the engine's fixture stages, with
this module as the implementation of the retarget stage so that an item can kill its own worker
or take its time.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from tests.fixture_engine.stage_retarget import Params
from tests.test_determinism import (
    ROOT,
    env,
    leftovers,
    pipeline_cmd,
    run_cli,
    small_corpus,
    tree_digests,
)
from tests.test_engine import FIXTURE_STAGES, make_corpus

__all__ = ["Params", "run_item"]     # this module is the fixture retarget stage of fault_stages()


def run_item(ctx):
    """The fixture retarget stage with fault switches (environment variables).

    ``FAULT_KILL_ONCE=<item>:<marker file>``: the first attempt of that item creates the marker
    and kills its own process (SIGKILL); later attempts run normally. ``FAULT_KILL_ALWAYS=<item>``
    kills every attempt. ``FAULT_SLEEP_S=<s>`` sleeps in every item first.
    """
    from tests.fixture_engine.fx_stages import retarget

    if os.environ.get("FAULT_SLEEP_S"):
        time.sleep(float(os.environ["FAULT_SLEEP_S"]))
    once = os.environ.get("FAULT_KILL_ONCE", "")
    if once.partition(":")[0] == ctx.item:
        marker = Path(once.partition(":")[2])
        if not marker.exists():
            marker.write_text(str(os.getpid()))
            (ctx.out_dir / "result.json").write_text('{"half": ')
            os.kill(os.getpid(), signal.SIGKILL)
    if os.environ.get("FAULT_KILL_ALWAYS") == ctx.item:
        os.kill(os.getpid(), signal.SIGKILL)
    return retarget(ctx)


def fault_stages(tmp: Path) -> Path:
    target = tmp / "stages"
    target.mkdir(exist_ok=True)
    for f in FIXTURE_STAGES.glob("*.yaml"):
        doc = yaml.safe_load(f.read_text())
        if doc["name"] == "retarget":
            doc["implementation"] = "tests.test_faults"
        (target / f.name).write_text(yaml.safe_dump(doc, sort_keys=False))
    return target


def fixture_cmd(corpus: Path, stages: Path, *args: str) -> list[str]:
    return [*pipeline_cmd(corpus, "--stages-dir", str(stages)), *args]


def final_events(corpus: Path) -> dict[str, dict]:
    lines = (corpus.parent / "build" / "runs" / "latest" / "events.jsonl").read_text().splitlines()
    return {e["item"]: e for e in map(json.loads, lines) if e["event"] in ("ok", "cached", "failed", "upstream-failed")}


def group_alive(pgid: int) -> list[str]:
    """Processes still in process group ``pgid`` (ps), as 'pid command' lines."""
    ps = subprocess.run(["ps", "-eo", "pid=,pgid=,args="], capture_output=True, text=True, check=True)
    return [line.strip() for line in ps.stdout.splitlines() if line.split()[1] == str(pgid)]


def wait_gone(pgid: int, timeout: float = 20.0) -> list[str]:
    deadline = time.monotonic() + timeout
    while (alive := group_alive(pgid)) and time.monotonic() < deadline:
        time.sleep(0.2)
    return alive


# -- kill the whole job and resume ------------------------------------------------------------


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> dict:
    base = tmp_path_factory.mktemp("faults")
    corpus = small_corpus(base / "ref", takes=base / "takes")
    started = time.monotonic()
    proc = run_cli(corpus, "--scheduler", "local", "--workers", "2")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return {"base": base, "out": corpus.parent / "out", "wall": time.monotonic() - started}


@pytest.mark.slow
def test_killed_job_resumes_to_identical_outputs(reference: dict) -> None:
    base = reference["base"]
    corpus = small_corpus(base / "killed", takes=base / "takes")
    rng = random.Random(9)
    moments = sorted(rng.uniform(0.15, 0.9) * reference["wall"] for _ in range(3))
    killed_mid_run = 0
    for moment in moments:
        proc = subprocess.Popen(pipeline_cmd(corpus, "--scheduler", "local", "--workers", "2"), cwd=ROOT,
                                env=env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        try:
            proc.wait(timeout=moment)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            killed_mid_run += 1
        proc.wait(timeout=30)
        assert wait_gone(proc.pid) == [], "dask processes outlived the killed job"
    assert killed_mid_run >= 1
    final = run_cli(corpus, "--scheduler", "local", "--workers", "2")
    assert final.returncode == 0, final.stdout + final.stderr
    out = corpus.parent / "out"
    assert tree_digests(out) == tree_digests(reference["out"])
    assert leftovers(out, corpus.parent / "build" / "artifacts") == []
    assert not (out / ".partial").exists()
    assert list((corpus.parent / "build" / "artifacts" / ".tmp").iterdir()) == []
    # and the run after that has nothing left to do
    again = run_cli(corpus, "--scheduler", "sync")
    assert again.returncode == 0
    ran = {i for i, e in final_events(corpus).items() if e["event"] == "ok"}
    assert ran <= {"qa/corpus", "dashboard/corpus"}


# -- a worker killed mid-item ---------------------------------------------------------------


def test_worker_killed_once_mid_item_is_retried(tmp_path: Path) -> None:
    corpus = make_corpus(tmp_path)
    stages = fault_stages(tmp_path)
    marker = tmp_path / "killed-once"
    victim = "retarget/alpha/S0003"
    proc = subprocess.run(fixture_cmd(corpus, stages, "--scheduler", "local", "--workers", "2"), cwd=ROOT,
                          env={**env(), "FAULT_KILL_ONCE": f"{victim}:{marker}"}, capture_output=True,
                          text=True, timeout=180)
    assert marker.exists(), "the victim item never ran"
    assert proc.returncode == 0, proc.stdout + proc.stderr
    events = final_events(corpus)
    assert events[victim]["event"] == "ok"
    assert json.loads((tmp_path / "out" / "alpha" / "S0003.json").read_text())["sentence"] == "S0003"
    assert leftovers(tmp_path / "out", tmp_path / "build" / "artifacts") == []


@pytest.mark.slow
def test_worker_killed_every_time_fails_only_that_item(tmp_path: Path) -> None:
    corpus = make_corpus(tmp_path)
    stages = fault_stages(tmp_path)
    victim = "retarget/beta/S0002"
    proc = subprocess.run(fixture_cmd(corpus, stages, "--scheduler", "local", "--workers", "2"), cwd=ROOT,
                          env={**env(), "FAULT_KILL_ALWAYS": victim}, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    events = final_events(corpus)
    assert events[victim]["event"] == "failed"
    assert "worker" in events[victim]["message"]
    others = [e for i, e in events.items() if i != victim]
    # An item queued on the dying worker may be counted as suspicious with it, and fail as
    # KilledWorker too (dask's allowed-failures); anything else must complete.
    bad = [e for e in others if e["event"] not in ("ok", "cached")]
    assert all(e["event"] == "failed" and e["error_type"] == "KilledWorker" for e in bad), bad
    assert len(bad) <= 2, bad
    rerun = re.search(r"--items (\S+)", proc.stdout)
    assert rerun and victim in rerun.group(1).split(",")
    assert leftovers(tmp_path / "out", tmp_path / "build" / "artifacts") == []


# -- two jobs on the same tree ----------------------------------------------------------------


def start(corpus: Path, stages: Path, *args: str, sleep_s: float = 0.3) -> subprocess.Popen:
    return subprocess.Popen(fixture_cmd(corpus, stages, "--scheduler", "sync", *args), cwd=ROOT,
                            env={**env(), "FAULT_SLEEP_S": str(sleep_s)}, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def wait_for_lock_holder(corpus: Path, timeout: float = 30.0) -> None:
    lock = corpus.parent / "build" / ".lock"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if lock.exists() and "pid" in lock.read_text():
            return
        time.sleep(0.05)
    raise AssertionError("the first run never took the lock")


def test_second_job_on_the_same_tree_refuses(tmp_path: Path) -> None:
    corpus = make_corpus(tmp_path)
    stages = fault_stages(tmp_path)
    first = start(corpus, stages)
    try:
        wait_for_lock_holder(corpus)
        second = subprocess.run(fixture_cmd(corpus, stages, "--scheduler", "sync"), cwd=ROOT, env=env(),
                                capture_output=True, text=True, timeout=60)
        first_out, _ = first.communicate(timeout=120)
    finally:
        first.kill()
    assert second.returncode == 1
    assert f"held by pid {first.pid}" in second.stdout + second.stderr
    assert "--wait" in second.stdout + second.stderr
    assert first.returncode == 0, first_out
    runs = [p for p in (tmp_path / "build" / "runs").iterdir() if p.is_dir() and not p.is_symlink()]
    assert len(runs) == 1                        # the refused job left no run record
    assert json.loads((tmp_path / "out" / "beta" / "S0006.json").read_text())["sentence"] == "S0006"


def test_second_job_with_wait_queues_and_finds_it_cached(tmp_path: Path) -> None:
    corpus = make_corpus(tmp_path)
    stages = fault_stages(tmp_path)
    first = start(corpus, stages)
    try:
        wait_for_lock_holder(corpus)
        second = start(corpus, stages, "--wait", sleep_s=0)
        first_out, _ = first.communicate(timeout=120)
        second_out, _ = second.communicate(timeout=120)
    finally:
        first.kill()
        second.kill()
    assert first.returncode == 0, first_out
    assert second.returncode == 0, second_out
    events = final_events(corpus)
    assert {e["event"] for i, e in events.items() if not i.startswith("qa/")} == {"cached"}
    files = sorted((tmp_path / "out").rglob("*.json"))
    assert len(files) == 13 and all(json.loads(f.read_text()) for f in files)
    assert leftovers(tmp_path / "out", tmp_path / "build" / "artifacts") == []
