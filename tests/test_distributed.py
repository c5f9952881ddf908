"""A real dask cluster over TCP: ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1.

The 3-sentence corpus run through ``--scheduler tcp://127.0.0.1:PORT`` must publish exactly the
bytes of an in-process run (USD, EXR, statistics, cleaned takes, ...), with items spread over
both workers. Every process is started in its own session and killed at the end, whatever happens.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_determinism import ROOT, env, kinds, leftovers, run_cli, small_corpus, tree_digests

# the ``dask`` command of the interpreter running the tests (its venv's bin/, the worktree or not)
DASK = Path(sys.executable).with_name("dask")


def wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture
def cluster(tmp_path: Path):
    yield from _cluster(tmp_path, [[], []])


@pytest.fixture
def one_plain_worker(tmp_path: Path):
    """One worker offering no resources."""
    yield from _cluster(tmp_path, [[]])


@pytest.fixture
def render_cluster(tmp_path: Path):
    """Two workers; only the second offers the ``render`` resource."""
    yield from _cluster(tmp_path, [[], ["--resources", "render=1"]])


def _cluster(tmp_path: Path, worker_args: list[list[str]]):
    if not DASK.exists():
        pytest.skip(f"no dask command beside {sys.executable} ({DASK} is missing): install distributed into "
                    "that environment (it brings the dask scheduler and worker commands) to run the cluster tests")
    scheduler_file = tmp_path / "scheduler.json"
    logs = tmp_path / "dask-logs"
    logs.mkdir()
    procs: list[subprocess.Popen] = []

    def spawn(name: str, *args: str) -> None:
        fh = open(logs / f"{name}.log", "w")
        procs.append(subprocess.Popen([str(DASK), *args], cwd=ROOT, env={**env(), "LP_NUM_THREADS": "1"},
                                      stdout=fh, stderr=subprocess.STDOUT, start_new_session=True))

    try:
        spawn("scheduler", "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
              "--scheduler-file", str(scheduler_file))
        info = wait_for(lambda: scheduler_file.exists() and scheduler_file.read_text().strip()
                        and json.loads(scheduler_file.read_text()), 60, "the scheduler file")
        for i, extra in enumerate(worker_args):
            spawn(f"worker{i}", "worker", "--scheduler-file", str(scheduler_file), "--nthreads", "1",
                  "--no-dashboard", "--name", f"w{i}", *extra)

        from distributed import Client

        with Client(info["address"], timeout="30s") as client:
            wait_for(lambda: len(client.scheduler_info()["workers"]) == len(worker_args), 60,
                     f"{len(worker_args)} workers")
        yield info["address"]
    finally:
        for proc in procs:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for proc in procs:
            proc.wait(timeout=30)


@pytest.mark.slow
def test_tcp_cluster_run_equals_a_local_run(tmp_path: Path, cluster: str) -> None:
    local = small_corpus(tmp_path / "local", takes=tmp_path / "takes")
    remote = small_corpus(tmp_path / "remote", takes=tmp_path / "takes")
    proc = run_cli(local, "--scheduler", "sync", timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    proc = run_cli(remote, "--scheduler", cluster, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    a, b = tree_digests(local.parent / "out"), tree_digests(remote.parent / "out")
    assert {".usda", ".usdc", ".exr", ".csv"} <= kinds(a)
    assert sorted(a) == sorted(b)
    assert [p for p in a if a[p] != b[p]] == []
    events = [json.loads(line) for line in
              (remote.parent / "build" / "runs" / "latest" / "events.jsonl").read_text().splitlines()]
    pids = {e["pid"] for e in events if e["event"] == "running"}
    assert len(pids) == 2 and os.getpid() not in pids          # both workers took items, none ran here
    assert all("peak_rss_mb" in e for e in events if e["event"] == "ok")
    assert leftovers(remote.parent / "out", remote.parent / "build" / "artifacts") == []


def _worker_pids(address: str) -> dict[str, int]:
    """Worker name -> pid of its worker process."""
    from distributed import Client

    with Client(address, timeout="30s") as client:
        names = {a: w["name"] for a, w in client.scheduler_info()["workers"].items()}
        return {names[a]: pid for a, pid in client.run(os.getpid).items()}


@pytest.mark.slow
def test_renders_run_on_the_workers_that_offer_the_render_resource(tmp_path: Path,
                                                                    render_cluster: str) -> None:
    """The render stage declares resources {render: 1}: on a cluster where one worker offers
    it, every render item runs there, and the other stages use both workers."""
    corpus = small_corpus(tmp_path / "run", takes=tmp_path / "takes")
    proc = run_cli(corpus, "--scheduler", render_cluster, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "warning" not in proc.stderr
    pids = _worker_pids(render_cluster)
    events = [json.loads(line) for line in
              (corpus.parent / "build" / "runs" / "latest" / "events.jsonl").read_text().splitlines()]
    running = [e for e in events if e["event"] == "running"]
    renders = {e["pid"] for e in running if e["item"].startswith("render/")}
    assert len([e for e in running if e["item"].startswith("render/")]) == 3
    assert renders == {pids["w1"]}
    assert {e["pid"] for e in running} == set(pids.values())


def test_a_resource_no_worker_offers_is_not_waited_for() -> None:
    from pipeline.engine.planner import Item

    def item(stage: str, resources: dict) -> Item:
        return Item(item=f"{stage}/x", stage=stage, implementation="m", partition_kind="corpus",
                    partition={}, params={}, inputs={}, upstream=[], key="k", parts={},
                    artifact="a", outputs=[], publish={}, output_dir="o", context={},
                    resources=resources)

    from pipeline.engine.scheduler import worker_resources

    items = [item("render", {"render": 1}), item("stats", {})]
    assert worker_resources(items, {"render", "GPU"}) == ({"render": {"render": 1}}, [])
    by_stage, warnings = worker_resources(items, set())
    assert by_stage == {} and len(warnings) == 1
    assert "stage render" in warnings[0] and "--resources \"render=1\"" in warnings[0]


def test_a_run_whose_stage_wants_a_resource_no_worker_offers_warns_and_finishes(tmp_path: Path,
                                                                                one_plain_worker: str) -> None:
    """The fixture corpus on a one-worker TCP cluster, its retarget stage asking for ``render``:
    the run says so on stderr and in its events, and every item still runs (none waits forever)."""
    from tests.test_engine import FIXTURE_STAGES, make_corpus

    stages = tmp_path / "stages"
    stages.mkdir()
    for f in FIXTURE_STAGES.glob("*.yaml"):
        text = f.read_text()
        (stages / f.name).write_text(text + "resources: {render: 1}\n" if f.name == "retarget.yaml" else text)
    corpus = make_corpus(tmp_path / "c", n_takes=1)
    proc = subprocess.run([sys.executable, "-m", "pipeline", "run", "--corpus", str(corpus), "--stages-dir",
                           str(stages), "--build", str(tmp_path / "c" / "build"), "--scheduler", one_plain_worker],
                          cwd=ROOT, env=env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    warning = ("warning: stage retarget asks for worker resource(s) render, which no worker offers "
               '(dask worker --resources "render=1"): its items run on any worker')
    assert warning in proc.stderr.splitlines()
    events = [json.loads(line) for line in
              (tmp_path / "c" / "build" / "runs" / "latest" / "events.jsonl").read_text().splitlines()]
    assert [e["message"] for e in events if e["event"] == "warning"] == [warning.removeprefix("warning: ")]
    assert {e["item"] for e in events if e["event"] == "ok" and e["item"].startswith("retarget/")} == {
        "retarget/alpha/S0001", "retarget/alpha/S0002", "retarget/beta/S0001", "retarget/beta/S0002"}
