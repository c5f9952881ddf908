"""Corpus cost at scale: wall time and peak memory per stage at 10, 100 and 1529 sentences.

Generates the full synthetic corpus once (``python -m pipeline sample``, 1529 sentences, 3-4 s
each), derives a corpus manifest per size (the first takes covering N sentences, renders at a
reduced setting through ``stage_parameters``), runs each size from an empty cache for one
character through the real CLI (a local dask cluster), and reads the per-item durations and
per-item worker peak RSS from ``build/runs/<id>/events.jsonl``. Then the speed-up from 1 to 2
worker processes at one size, in the same invocation.

    .venv/bin/python benchmarks/bench_scale.py                      # 10 and 100, speed-up at 100
    .venv/bin/python benchmarks/bench_scale.py --sizes 1529 --no-speedup   # the full corpus (long)

Per stage: items, item-seconds (sum of item durations over all workers), seconds per item, and the
largest per-item peak RSS of a worker process (MB; child processes such as ingest's isolated C3D
reader separately). ``wall`` is the whole command, planning and cluster start included. The drift
line compares the median per-item worker RSS early and late in the run (growth with the corpus).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
DEFAULT_ROOT = ROOT / "build" / "bench"
RENDER = {"width": 128, "height": 128, "stride": 5}


def full_corpus(root: Path, n: int = 1529) -> Path:
    """The generated corpus of ``n`` sentences under ``root/full`` (idempotent)."""
    from pipeline.synthetic import corpus as sample_corpus

    return sample_corpus.generate_corpus(root / "full", n_sentences=n)


def sized_manifest(full: Path, n: int, target: Path, *, characters: list[str] | None = None,
                   render: dict | None = None, out: Path | None = None) -> tuple[Path, int]:
    """A manifest over the first takes of ``full`` covering ``n`` sentences; returns (path, sentences)."""
    doc = yaml.safe_load(full.read_text())
    takes, count = [], 0
    for take in doc["takes"]:
        if count >= n:
            break
        takes.append({**take, "c3d": str((full.parent / take["c3d"]).resolve()),
                      "wav": str((full.parent / take["wav"]).resolve())})
        count += len(take["sentences"])
    wanted = {s for t in takes for s in t["sentences"]}
    doc["takes"] = takes
    doc["sentences"] = [s for s in doc["sentences"] if s["id"] in wanted]
    if characters is not None:
        doc["characters"] = characters
    doc["stage_parameters"] = {"render": dict(render or RENDER)}
    if out is not None:
        doc["output"] = {**(doc.get("output") or {}), "dir": str(out)}
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100))
    return target, count


def run_cli(args: list[str], log: Path) -> tuple[int, float, float]:
    """Run ``python -m pipeline ARGS``; (exit code, wall seconds, peak RSS MB of the main process)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    started = time.perf_counter()
    with open(log, "w") as fh:
        proc = subprocess.Popen([PY, "-m", "pipeline", *args], cwd=ROOT, env=env, stdout=fh,
                                stderr=subprocess.STDOUT)
        _pid, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - started
    return os.waitstatus_to_exitcode(status), wall, usage.ru_maxrss / 1024


def stage_table(build: Path) -> dict[str, dict[str, float]]:
    """Per stage: items, item-seconds, worker peak RSS (MB), child peak RSS (MB), from the latest run."""
    events = (build / "runs" / "latest" / "events.jsonl").read_text().splitlines()
    table: dict[str, dict[str, float]] = defaultdict(lambda: {"items": 0, "seconds": 0.0, "rss": 0.0, "child": 0.0,
                                                              "failed": 0})
    for line in events:
        e = json.loads(line)
        if e["event"] not in ("ok", "failed"):
            continue
        row = table[e["item"].split("/")[0]]
        row["items"] += 1
        row["failed"] += e["event"] == "failed"
        row["seconds"] += e.get("duration_s", 0.0)
        row["rss"] = max(row["rss"], e.get("peak_rss_mb", 0.0))
        row["child"] = max(row["child"], e.get("child_peak_rss_mb", 0.0))
    return dict(table)


def measure(full: Path, n: int, workers: int, root: Path, character: str) -> dict:
    work = root / f"scale-{n}-w{workers}"
    shutil.rmtree(work, ignore_errors=True)
    manifest, count = sized_manifest(full, n, work / "corpus.yaml", characters=[character])
    build, out = work / "build", work / "out"
    code, wall, main_rss = run_cli(["run", "--corpus", str(manifest), "--build", str(build), "--out", str(out),
                                    "--character", character, "--workers", str(workers)], work / "run.log")
    return {"n": count, "workers": workers, "code": code, "wall": wall, "main_rss": main_rss,
            "stages": stage_table(build), "drift": rss_drift(build), "log": str(work / "run.log")}


def rss_drift(build: Path) -> tuple[float, float]:
    """Median per-item worker peak RSS (MB) over the first and over the last eighth of the
    sentence items in completion order: equal when a worker's memory does not grow with the corpus."""
    events = (build / "runs" / "latest" / "events.jsonl").read_text().splitlines()
    rss = [e["peak_rss_mb"] for e in map(json.loads, events)
           if e["event"] == "ok" and "peak_rss_mb" in e and e["item"].count("/") == 2]
    if len(rss) < 16:
        return (float("nan"), float("nan"))
    q = len(rss) // 8
    return (sorted(rss[:q])[q // 2], sorted(rss[-q:])[q // 2])


def _item_s(r: dict) -> float:
    return sum(x["seconds"] for x in r["stages"].values())


def print_run(r: dict) -> None:
    print(f"\n{r['n']} sentences, 1 character, {r['workers']} worker process(es): wall {r['wall']:.1f} s, "
          f"exit {r['code']}, process tree peak RSS {r['main_rss']:.0f} MB  (log {r['log']})")
    print(f"  {'stage':<11}{'items':>7}{'item-s':>10}{'s/item':>9}{'peak RSS MB':>13}{'child MB':>10}{'failed':>8}")
    total_s, total_rss = 0.0, 0.0
    for stage, row in r["stages"].items():
        total_s += row["seconds"]
        total_rss = max(total_rss, row["rss"])
        print(f"  {stage:<11}{row['items']:>7}{row['seconds']:>10.1f}{row['seconds'] / max(row['items'], 1):>9.3f}"
              f"{row['rss']:>13.0f}{row['child']:>10.0f}{row['failed']:>8}")
    print(f"  {'total':<11}{sum(x['items'] for x in r['stages'].values()):>7}{total_s:>10.1f}{'':>9}{total_rss:>13.0f}")
    first, last = r["drift"]
    print(f"  worker RSS per sentence item, median of the first / last eighth of the run: {first:.0f} / {last:.0f} MB")


def _spin(n: int) -> float:
    t = time.perf_counter()
    x = 0
    for i in range(n):
        x += i
    return time.perf_counter() - t


def parallel_ceiling(n: int = 20_000_000) -> float:
    """What 2 processes gain over 1 on pure Python arithmetic right now (other users' load included)."""
    import multiprocessing as mp

    one = _spin(n)
    with mp.get_context("spawn").Pool(2) as pool:
        t = time.perf_counter()
        pool.map(_spin, [n, n])
        two = time.perf_counter() - t
    return 2 * one / two


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="10,100", help="sentence counts, comma-separated (up to 1529)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--speedup-size", type=int, default=100, help="size of the 1 vs 2 workers comparison")
    ap.add_argument("--no-speedup", action="store_true")
    ap.add_argument("--character", default="serpent")
    ap.add_argument("--root", type=Path, default=DEFAULT_ROOT)
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]

    t0 = time.perf_counter()
    full = full_corpus(args.root)
    print(f"corpus: {full} (generated or found in {time.perf_counter() - t0:.0f} s); renders at "
          f"{RENDER['width']}x{RENDER['height']}, every {RENDER['stride']}th frame; "
          f"{os.cpu_count()} cores; scheduler local")
    results = []
    for n in sizes:
        r = measure(full, n, args.workers, args.root, args.character)
        print_run(r)
        results.append(r)
    if len(results) > 1:
        print("\nlinearity: item-seconds per sentence and largest worker peak RSS, by size")
        for r in results:
            secs = sum(x["seconds"] for x in r["stages"].values())
            rss = max(x["rss"] for x in r["stages"].values())
            print(f"  {r['n']:>6} sentences: {secs / r['n']:.3f} item-s/sentence, wall {r['wall'] / r['n']:.3f} "
                  f"s/sentence, worker peak {rss:.0f} MB, tree {r['main_rss']:.0f} MB")
    if not args.no_speedup:
        one = measure(full, args.speedup_size, 1, args.root, args.character)
        two = next((r for r in results if r["n"] == one["n"] and r["workers"] == 2), None) \
            or measure(full, args.speedup_size, 2, args.root, args.character)
        print_run(one)
        ceiling = parallel_ceiling()
        with open("/proc/loadavg") as fh:
            load = fh.read().split()[:3]
        print(f"\nspeed-up 1 -> 2 worker processes at {one['n']} sentences: {one['wall']:.1f} s / "
              f"{two['wall']:.1f} s = {one['wall'] / two['wall']:.2f}x (item-seconds {_item_s(one):.1f} vs "
              f"{_item_s(two):.1f}); this machine's ceiling now: 2 spinning processes do {ceiling:.2f}x the work "
              f"of 1 (load average {' '.join(load)})")
        results.append(one)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
