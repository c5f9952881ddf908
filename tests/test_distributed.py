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
import time
from pathlib import Path

import pytest

from tests.test_determinism import ROOT, env, kinds, leftovers, run_cli, small_corpus, tree_digests

DASK = ROOT / ".venv" / "bin" / "dask"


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
    if not DASK.exists():
        pytest.skip(f"{DASK} is not installed")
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
        for i in range(2):
            spawn(f"worker{i}", "worker", "--scheduler-file", str(scheduler_file), "--nthreads", "1",
                  "--no-dashboard", "--name", f"w{i}")

        from distributed import Client

        with Client(info["address"], timeout="30s") as client:
            wait_for(lambda: len(client.scheduler_info()["workers"]) == 2, 60, "two workers")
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
