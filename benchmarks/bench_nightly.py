"""The nightly no-change rerun: every character of the full corpus, planning and cache checks only.

Builds (once) the cache of the full generated corpus (1529 sentences) for all six characters,
then times a second ``python -m pipeline nightly`` with nothing changed, and a ``plan`` alone.
Every stage by default, renders included (at the reduced setting of ``bench_scale``): building
that cache the first time takes about an hour on 2 cores. ``--stages usd_index,stats,qa`` measures
a smaller cache (no renders, take pages or dashboard).

    .venv/bin/python benchmarks/bench_nightly.py [--sentences 1529] [--build DIR] [--profile]

Reported: items planned, cached and run, wall seconds of the no-change nightly (process start to
exit: manifests, planning with cache keys, cached-artifact checks, publish-skip, the local cluster,
and the two uncached corpus stages qa and dashboard, whose own durations are listed), and of
``plan``. ``--profile`` prints the top functions of an in-process ``make_plan`` under cProfile.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_scale import DEFAULT_ROOT, full_corpus, run_cli, sized_manifest

CHARACTERS = ["human", "tortoise", "shrew", "serpent", "goose", "ape"]


def events(build: Path) -> list[dict]:
    return [json.loads(line) for line in (build / "runs" / "latest" / "events.jsonl").read_text().splitlines()]


def run_nightly(manifest: Path, build: Path, out: Path, stages: str | None, workers: int, log: Path) -> dict:
    args = ["nightly", "--corpus", str(manifest), "--build", str(build), "--out", str(out), "--workers", str(workers)]
    if stages:
        args += ["--stage", stages]
    code, wall, _rss = run_cli(args, log)
    evs = events(build)
    final = Counter(e["event"] for e in evs if e["event"] in ("ok", "cached", "failed", "upstream-failed"))
    ran = {e["item"]: e.get("duration_s", 0.0) for e in evs if e["event"] == "ok"}
    record = json.loads((build / "runs" / "latest" / "run.json").read_text())
    return {"code": code, "wall": wall, "final": dict(final), "ran": ran, "duration": record["duration_s"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sentences", type=int, default=1529)
    ap.add_argument("--root", type=Path, default=DEFAULT_ROOT)
    ap.add_argument("--build", type=Path, default=None, help="cache folder (default ROOT/nightly/build)")
    ap.add_argument("--stages", default="all", help="stage selection, or 'all'")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args(argv)
    stages = None if args.stages == "all" else args.stages

    work = args.root / "nightly"
    build = args.build or work / "build"
    out = work / "out"
    work.mkdir(parents=True, exist_ok=True)
    full = full_corpus(args.root)
    manifest, n = sized_manifest(full, args.sentences, work / "corpus.yaml", characters=CHARACTERS)
    print(f"corpus {manifest}: {n} sentences x {len(CHARACTERS)} characters; stages {args.stages}; build {build}")

    first = run_nightly(manifest, build, out, stages, args.workers, work / "first.log")
    print(f"first nightly (building what is missing): exit {first['code']}, {first['wall']:.1f} s, {first['final']}")
    second = run_nightly(manifest, build, out, stages, args.workers, work / "second.log")
    print(f"\nno-change nightly: exit {second['code']}, wall {second['wall']:.1f} s "
          f"(run record {second['duration']:.1f} s), items {second['final']}")
    for item, secs in sorted(second["ran"].items()):
        print(f"  ran (not cacheable by design): {item} {secs:.1f} s")
    plan_args = ["plan", "--corpus", str(manifest), "--build", str(build), "--out", str(out)]
    if stages:
        plan_args += ["--stage", stages]
    code, wall, _ = run_cli(plan_args, work / "plan.log")
    tail = (work / "plan.log").read_text().strip().splitlines()[-1]
    print(f"plan alone: exit {code}, {wall:.1f} s ({tail})")

    if args.profile:
        from pipeline.engine.manifests import load_corpus, load_stages
        from pipeline.engine.planner import Selection, make_plan
        from pipeline.engine.state import StateDB

        corpus = load_corpus(manifest, output_dir=out)
        specs = load_stages()
        state = StateDB(build / "state.sqlite")
        selection = Selection(stages=stages.split(",") if stages else None)
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.enable()
        plan = make_plan(corpus, specs, state, build_dir=build, selection=selection)
        prof.disable()
        print(f"\nmake_plan in-process: {len(plan.items)} items in {time.perf_counter() - t0:.2f} s (under cProfile)")
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("cumulative").print_stats(15)
        print(buf.getvalue())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
