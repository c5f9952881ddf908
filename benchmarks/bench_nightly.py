"""The nightly no-change rerun: every character of the full corpus, planning and cache checks only.

Builds (once) the cache of the full generated corpus (1529 sentences) for all six characters,
then times a second ``python -m pipeline nightly`` with nothing changed, and a ``plan`` alone.
Every stage by default, renders included (at the reduced setting of ``bench_scale``): building
that cache the first time takes about an hour on 2 cores. ``--stages usd_index,stats,qa`` measures
a smaller cache (no renders, take pages or dashboard).

    .venv/bin/python benchmarks/bench_nightly.py [--sentences 1529] [--build DIR] [--profile]
    .venv/bin/python benchmarks/bench_nightly.py --synthetic [--sentences 1529] [--profile]

Reported: items planned, cached and run, wall seconds of the no-change nightly (process start to
exit: manifests, planning with cache keys, cached-artifact checks, publish-skip, the local cluster,
and the two uncached corpus stages qa and dashboard, whose own durations are listed), and of
``plan``. ``--profile`` prints the top functions of an in-process ``make_plan`` under cProfile.

``--synthetic`` measures the planning alone in seconds instead of an hour: take files of a few
bytes and a cache in which every item of every stage is complete (empty artifact folders with
their ``_meta.json`` and output digest, recorded in ``state.sqlite`` as a run leaves them), so the
plan computes every key from the recorded output digests, as a no-change nightly does.
"""

from __future__ import annotations

import argparse
import cProfile
import hashlib
import io
import json
import os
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


def synthetic_cache(work: Path, n: int) -> tuple[Path, Path, Path]:
    """A corpus of ``n`` sentences (takes of 1, 2, 3 sentences, files of a few bytes) for the six
    characters, and a build folder where every item is cached. Returns (manifest, build, out)."""
    import yaml

    from pipeline.engine.manifests import PROJECT_ROOT, load_corpus, load_stages
    from pipeline.engine.planner import make_plan
    from pipeline.engine.state import StateDB

    takes_dir, build, out = work / "takes", work / "build", work / "out"
    manifest = work / "corpus.yaml"
    if (build / ".synthetic-complete").exists():
        return manifest, build, out
    takes_dir.mkdir(parents=True, exist_ok=True)
    doc = yaml.safe_load((PROJECT_ROOT / "manifests" / "corpus.yaml").read_text())
    doc.pop("sample")
    doc["sentences"], doc["takes"] = [], []
    s = 0
    while s < n:
        tid = f"T{len(doc['takes']) + 1:04d}"
        per_take = len(doc["takes"]) % 3 + 1            # 1, 2, 3 sentences, as the generator
        sids = [f"S{i:04d}" for i in range(s + 1, min(n, s + per_take) + 1)]
        s += len(sids)
        doc["sentences"] += [{"id": sid, "text": f"kalimat {sid}"} for sid in sids]
        for kind in ("c3d", "wav"):
            (takes_dir / f"{tid}.{kind}").write_text(f"{kind} of {tid}")
        doc["takes"].append({"id": tid, "c3d": f"takes/{tid}.c3d", "wav": f"takes/{tid}.wav", "sentences": sids})
    doc["characters"], doc["output"] = CHARACTERS, {**doc["output"], "dir": "out"}
    manifest.write_text(yaml.safe_dump(doc, sort_keys=False))
    state = StateDB(build / "state.sqlite")
    plan = make_plan(load_corpus(manifest), load_stages(), state, build_dir=build)
    digests: dict[str, str] = {}
    for item in plan.items.values():            # dependency order: upstream digests are known
        if not item.key:
            item.settle(digests.__getitem__)
        digests[item.item] = hashlib.sha256(item.item.encode()).hexdigest()
        if item.cache:
            os.makedirs(item.artifact, exist_ok=True)
            # an empty artifact: its (empty) record of files, checked as a cached artifact is
            (Path(item.artifact) / "_meta.json").write_text(json.dumps({"output_digest": digests[item.item],
                                                                        "files": {}}))
        state.record_item(item.item, item.key, item.parts, "ok", "synthetic", None, digests[item.item])
    state.commit()
    state.close()
    (build / ".synthetic-complete").write_text("")
    return manifest, build, out


def plan_in_process(manifest: Path, build: Path, out: Path, stages: str | None, *, profile: bool) -> None:
    from pipeline.engine.manifests import load_corpus, load_stages
    from pipeline.engine.planner import Selection, make_plan
    from pipeline.engine.state import StateDB

    corpus = load_corpus(manifest, output_dir=out)
    specs = load_stages()
    state = StateDB(build / "state.sqlite")
    selection = Selection(stages=stages.split(",") if stages else None)
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    if profile:
        prof.enable()
    plan = make_plan(corpus, specs, state, build_dir=build, selection=selection)
    if profile:
        prof.disable()
    cached = sum(i.cached for i in plan.items.values())
    print(f"\nmake_plan in-process: {len(plan.items)} items ({cached} cached) in {time.perf_counter() - t0:.2f} s"
          + (" (under cProfile)" if profile else ""))
    state.close()
    if profile:
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("cumulative").print_stats(15)
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(15)
        print(buf.getvalue())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sentences", type=int, default=1529)
    ap.add_argument("--root", type=Path, default=DEFAULT_ROOT)
    ap.add_argument("--build", type=Path, default=None, help="cache folder (default ROOT/nightly/build)")
    ap.add_argument("--stages", default="all", help="stage selection, or 'all'")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--synthetic", action="store_true", help="plan only, over a synthetic complete cache")
    args = ap.parse_args(argv)
    stages = None if args.stages == "all" else args.stages

    if args.synthetic:
        work = args.root / f"synthetic-{args.sentences}"
        started = time.perf_counter()
        manifest, build, out = synthetic_cache(work, args.sentences)
        print(f"synthetic cache {build} ready in {time.perf_counter() - started:.1f} s")
        plan_args = ["plan", "--corpus", str(manifest), "--build", str(build), "--out", str(out)]
        code, wall, rss = run_cli(plan_args, work / "plan.log")
        tail = (work / "plan.log").read_text().strip().splitlines()[-1]
        print(f"plan alone: exit {code}, {wall:.1f} s, {rss:.0f} MB ({tail})")
        plan_in_process(manifest, build, out, stages, profile=args.profile)
        return 0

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
        plan_in_process(manifest, build, out, stages, profile=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
