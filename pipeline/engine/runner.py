"""A corpus run from start to end: lock, plan, schedule, record, summarise.

Run records go to ``build/runs/<run-id>/``: ``run.json`` (command, selectors, manifest digests,
counts) and ``events.jsonl`` (one line per item state change: planned, cached, running, ok,
failed, upstream-failed, with duration and, for failures, error type, message and file);
``build/runs/latest`` points at the newest. Exit codes: 0 all items succeeded, 2 some failed,
3 none failed but some are held (waiting for a person: a take's manual audio offset; ``run.json``
``held`` and the summary list them with what they wait for), 1 the engine itself could not run.

An error of the file system (a full disk, a read-only folder, a database that cannot be written)
is never a traceback: while an item is made or published it fails that item (naming the file and
the cause); anywhere else in the engine it ends the run with exit code 1 and the run record
(``run.json`` with ``engine_error``, ``summary.txt``, ``latest``) written where it can be.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import os
import shlex
import sqlite3
import sys
import threading
import time
from collections import Counter, defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from pipeline.engine.estimate import Estimate, estimate_plan
from pipeline.engine.executor import HELD, UPSTREAM_HELD, reuse_item, sweep_outputs, sweep_temporaries
from pipeline.engine.manifests import PROJECT_ROOT, Corpus, load_corpus, load_stages
from pipeline.engine.planner import Plan, Selection, make_plan
from pipeline.engine.preflight import complete_roles
from pipeline.engine.state import StateDB, sha256_file
from pipeline.version import code_version

__all__ = ["RunOptions", "ensure_sample", "lock", "plan_and_estimate", "plan_corpus", "run_corpus"]

EXIT_OK, EXIT_ENGINE, EXIT_FAILED, EXIT_HELD = 0, 1, 2, 3


@dataclass
class RunOptions:
    corpus: Path = PROJECT_ROOT / "manifests" / "corpus.yaml"
    stages_dir: Path | None = None
    build_dir: Path = PROJECT_ROOT / "build"
    output_dir: Path | None = None
    selection: Selection = field(default_factory=Selection)
    scheduler: str = "local"
    workers: int | None = None
    wait_for_lock: bool = False
    keep_runs: int = 30
    argv: list[str] = field(default_factory=list)


class LockHeld(RuntimeError):
    pass


@contextlib.contextmanager
def lock(path: Path, *, wait: bool = False) -> Iterator[None]:
    """An exclusive lock on ``path`` (flock): a second run on the same tree waits or refuses."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fh = open(path, "a+")
    try:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another run"
            raise LockHeld(f"{path} is held by {holder}; wait for it to finish (or pass --wait)") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()} since {dt.datetime.now().isoformat(timespec='seconds')}\n")
        fh.flush()
        yield
    finally:
        fh.close()


def ensure_sample(corpus_path: Path, out: TextIO | None = None) -> None:
    """Generate the embedded sample corpus on first use (the manifest's ``sample:`` section);
    ``out`` (default: ``sys.stdout`` at the call, not at import) says so."""
    out = out or sys.stdout
    from pipeline.engine.manifests import load_yaml

    doc = load_yaml(corpus_path)
    sample = doc.get("sample") if isinstance(doc, dict) else None
    if not sample:
        return
    from pipeline.synthetic import corpus as sample_corpus

    target = (corpus_path.parent / sample["dir"]).resolve()
    marker = target / ".complete"
    if not marker.exists():
        print(f"generating the sample corpus into {target} (first use) ...", file=out, flush=True)
    sample_corpus.generate_corpus(target, n_sentences=sample.get("sentences", 10), seed=sample.get("seed", 0))


def _load(options: RunOptions, *, check_files: bool = False) -> tuple[Corpus, dict]:
    ensure_sample(Path(options.corpus).resolve())
    corpus = load_corpus(options.corpus, check_files=check_files, output_dir=options.output_dir)
    corpus.notes.extend(complete_roles(corpus))   # a lab's marker set declaring no roles: guessed
    stages = load_stages(options.stages_dir)
    return corpus, stages


def plan_corpus(options: RunOptions) -> tuple[Plan, Corpus]:
    plan, corpus, _estimate = plan_and_estimate(options)
    return plan, corpus


def plan_and_estimate(options: RunOptions) -> tuple[Plan, Corpus, Estimate]:
    """The plan (a dry run) and what it would cost (:mod:`pipeline.engine.estimate`)."""
    corpus, stages = _load(options)
    state = StateDB(Path(options.build_dir) / "state.sqlite")
    try:
        plan = make_plan(corpus, stages, state, build_dir=Path(options.build_dir), selection=options.selection)
        state.commit()
        measured = state.measurements()
    finally:
        state.close()
    return plan, corpus, estimate_plan(plan, stages, measured)


class _EventLog:
    def __init__(self, path: Path):
        self._fh = open(path, "a", buffering=1 << 16)
        self._lock = threading.Lock()

    def write(self, event: dict[str, Any], *, flush: bool = True) -> None:
        """Append one event; ``flush=False`` for the many plan-time events, flushed together."""
        event = {"t": round(time.time(), 3), **event}
        with self._lock:
            self._fh.write(json.dumps(event, sort_keys=True, default=str) + "\n")
            if flush:
                self._fh.flush()

    def flush(self) -> None:
        with self._lock:
            self._fh.flush()

    def close(self) -> None:
        self._fh.close()


class _Progress:
    """Items done per stage, failures and rate, printed at most every few seconds.

    An item that failed is counted as failed; one that did not run because an item above it
    failed (upstream-failed) is counted apart, as the summary does.
    """

    def __init__(self, totals: Counter, out: TextIO, every_s: float = 5.0):
        self.totals, self.out, self.every_s = totals, out, every_s
        self.done: Counter = Counter()
        self.outcomes: Counter = Counter()
        self.started = time.time()
        self.last = 0.0

    def update(self, stage: str, status: str) -> None:
        self.done[stage] += 1
        self.outcomes[status] += 1
        now = time.time()
        finished = sum(self.done.values()) == sum(self.totals.values())
        if now - self.last >= self.every_s or finished:
            self.last = now
            print(f"  [{time.strftime('%H:%M:%S')}] {self.line(now)}", file=self.out, flush=True)

    def line(self, now: float) -> str:
        rate = sum(self.done.values()) / max(now - self.started, 1e-9)
        stages = ", ".join(f"{s} {self.done[s]}/{n}" for s, n in self.totals.items())
        upstream = self.outcomes["upstream-failed"]
        return (f"{stages}; failed {self.outcomes['failed']}"
                + (f", upstream-failed {upstream}" if upstream else "") + f"; {rate:.1f} items/s")


_ENGINE_ERRORS = (OSError, sqlite3.Error)   # a full disk, a read-only folder, a database it cannot write


def run_corpus(options: RunOptions, out: TextIO | None = None) -> int:
    """Run the corpus; return the exit code (0 ok, 2 some items failed, 1 engine could not run).
    ``out`` (default: ``sys.stdout`` at the call) gets the progress and the summary."""
    out = out or sys.stdout
    build = Path(options.build_dir)
    try:
        with lock(build / ".lock", wait=options.wait_for_lock):
            corpus, stages = _load(options)
            out_lock = corpus.output_dir / ".lock"
            with lock(out_lock, wait=options.wait_for_lock):
                return _run_locked(options, corpus, stages, out)
    except LockHeld as exc:
        print(f"error: {exc}", file=out)
        return EXIT_ENGINE
    except _ENGINE_ERRORS as exc:     # before the run had a record folder (the build folder unwritable)
        print(f"error: the run could not start: {_describe(exc)}", file=out)
        return EXIT_ENGINE


def _describe(exc: BaseException) -> str:
    """An engine error as one line naming the file: ``<file>: <cause>``."""
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror or exc}"
    return f"{type(exc).__name__}: {exc}"


def _run_locked(options: RunOptions, corpus: Corpus, stages: dict, out: TextIO) -> int:
    run = _Run(options, corpus, stages, out)
    try:
        plan = run.plan()
        to_run = run.take_planned(plan)
        run.execute(plan, to_run)
        return run.finish()
    except _ENGINE_ERRORS as exc:
        return run.abort(exc)
    finally:
        run.close()


class _Run:
    """One run under the locks: its record folder, events, counts, and the state database."""

    def __init__(self, options: RunOptions, corpus: Corpus, stages: dict, out: TextIO) -> None:
        self.options, self.corpus, self.stages, self.out = options, corpus, stages, out
        self.build = Path(options.build_dir)
        self.started = time.time()
        self.run_id = dt.datetime.now().strftime("%Y%m%dT%H%M%S.%f") + f"-{os.getpid()}"
        self.run_dir = self.build / "runs" / self.run_id
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.swept = sweep_temporaries(self.build / "artifacts") + sweep_outputs(corpus.output_dir)
        self.state = StateDB(self.build / "state.sqlite")
        self.events = _EventLog(self.run_dir / "events.jsonl")
        self.counts: dict[str, Counter] = defaultdict(Counter)
        self.results: dict[str, dict[str, Any]] = {}
        self.failures: list[dict[str, Any]] = []
        self.held: list[dict[str, Any]] = []      # items waiting for a person (not failures)
        self.items: dict[str, Any] = {}

    def close(self) -> None:
        for close in (self.events.close, self.state.close):
            with contextlib.suppress(*_ENGINE_ERRORS):
                close()

    def plan(self) -> Plan:
        run_info = {
            "started_at": dt.datetime.fromtimestamp(self.started, dt.timezone.utc).isoformat(timespec="seconds"),
            "command": shlex.join(self.options.argv or sys.argv),
            "code_version": code_version(),
            "manifest_digest": sha256_file(self.corpus.file),
        }
        plan = make_plan(self.corpus, self.stages, self.state, build_dir=self.build,
                         selection=self.options.selection, run_id=self.run_id, run_info=run_info)
        self.state.commit()
        self.items = plan.items
        for note in plan.notes:
            print(f"note: {note}", file=self.out)
        if plan.parameters:
            print(f"parameters: {', '.join(plan.parameters)}", file=self.out)
        if self.swept:
            print(f"note: removed {self.swept} temporary folder(s) left by an interrupted run", file=self.out)
        return plan

    def take_planned(self, plan: Plan) -> list[Any]:
        """Publish the cached items and fail those that cannot run; the rest is to run."""
        to_run = []
        for item in plan.items.values():
            self.events.write({"event": "planned", "item": item.item, "key": item.key or None,
                               "reason": item.reason or "cached"}, flush=False)
            if item.cached:
                result = reuse_item(item.spec())    # checked by the plan; a full disk fails it here
                if result["status"] != "ok":
                    self.on_result(result)
                    continue
                self.results[item.item] = {"item": item.item, "status": "ok", "cached": True,
                                           "artifact": item.artifact, "output_digest": item.output_digest}
                self.counts[item.stage]["cached"] += 1
                self.events.write({"event": "cached", "item": item.item}, flush=False)
            elif item.plan_error is not None:
                self.on_result({"item": item.item, "status": "failed", "error": item.plan_error})
            else:
                to_run.append(item)
        self.events.flush()
        waiting = sum(bool(i.waits_on) for i in to_run)
        print(f"run {self.run_id}: {len(plan.items)} items, {len(plan.items) - len(to_run)} cached or decided, "
              f"{len(to_run)} to run on {self.options.scheduler}"
              + (f" ({waiting} only if their upstream output changes)" if waiting else ""), file=self.out, flush=True)
        return to_run

    def execute(self, plan: Plan, to_run: list[Any]) -> None:
        from pipeline.engine.scheduler import run_items

        progress = _Progress(Counter(i.stage for i in to_run), self.out)

        def on_result(result: dict[str, Any]) -> None:
            self.on_result(result)
            progress.update(plan.items[result["item"]].stage, result["status"])

        try:
            run_items(to_run, self.results, scheduler=self.options.scheduler, workers=self.options.workers,
                      on_result=on_result, on_event=self.events.write)
        finally:
            self.state.commit()
            # Items whose worker died mid-way (and was retried elsewhere) left their folders.
            sweep_temporaries(self.build / "artifacts")
            sweep_outputs(self.corpus.output_dir)

    def on_result(self, result: dict[str, Any]) -> None:
        item = self.items[result["item"]]
        self.results[item.item] = result
        _record(result, item, self.state, self.run_id, self.counts, self.failures, self.events, self.held)

    def finish(self) -> int:
        exit_code = EXIT_FAILED if self.failures else EXIT_HELD if self.held else EXIT_OK
        summary = self._summary()
        print(summary, file=self.out, flush=True)
        try:
            self._write_record(exit_code, summary)
        except _ENGINE_ERRORS as exc:
            print(f"error: the run record could not be written: {_describe(exc)}", file=self.out, flush=True)
            return EXIT_ENGINE
        return exit_code

    def abort(self, exc: BaseException) -> int:
        """The engine could not go on (a full disk outside any item): say why, keep the record."""
        with contextlib.suppress(*_ENGINE_ERRORS):
            self.state.commit()      # what finished is remembered, when the database can be written
        message = _describe(exc) if isinstance(exc, OSError) else f"{self.state.path}: {_describe(exc)}"
        summary = self._summary() + f"\n  the engine stopped: {message}"
        print(summary, file=self.out, flush=True)
        print(f"error: {message}", file=self.out, flush=True)
        error = {"type": type(exc).__name__, "message": message, "file": getattr(exc, "filename", None)}
        try:
            self._write_record(EXIT_ENGINE, summary, engine_error=error)
        except _ENGINE_ERRORS as again:
            print(f"error: the run record could not be written either: {_describe(again)}", file=self.out)
        return EXIT_ENGINE

    def _summary(self) -> str:
        return _summary(self.counts, self.failures, self.rerun_command(), time.time() - self.started, self.held)

    def rerun_command(self) -> str | None:
        return _rerun_command(self.failures, self.options, list(self.corpus.sentences))

    def _write_record(self, exit_code: int, summary: str, **extra: Any) -> None:
        """``run.json``, ``summary.txt``, ``latest`` and the pruning of old records."""
        options, corpus = self.options, self.corpus
        run_record = {
            "run_id": self.run_id,
            "command": options.argv or sys.argv,
            "cwd": os.getcwd(),
            "corpus": str(corpus.file),
            "output_dir": str(corpus.output_dir),
            "scheduler": options.scheduler,
            "selection": vars(options.selection),
            "manifest_digests": _manifest_digests(corpus, self.stages),
            "counts": {stage: dict(c) for stage, c in self.counts.items()},
            "failures": self.failures,
            "held": self.held,
            "started": self.started,
            "duration_s": time.time() - self.started,
            "exit_code": exit_code,
            "rerun_failures": self.rerun_command(),
            **extra,
        }
        with contextlib.suppress(*_ENGINE_ERRORS):
            self.events.flush()
        _write_atomic(self.run_dir / "run.json", json.dumps(run_record, indent=2, sort_keys=True, default=str))
        _write_atomic(self.run_dir / "summary.txt", summary + "\n")
        _point_latest(self.build / "runs", self.run_id)
        _prune_runs(self.build / "runs", options.keep_runs)


def _write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` by a temporary name and a rename: never half a record."""
    tmp = path.with_name(f".{path.name}.part")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _record(result: dict[str, Any], item, state: StateDB, run_id: str, counts, failures, events,
            held: list[dict[str, Any]]) -> None:
    """Count, log and remember one item's outcome (an upstream-failed or upstream-held item did not
    run: the state keeps its last real outcome, which says next time whether it must run)."""
    status = result["status"]
    cached = result.get("cached")
    counts[item.stage]["cached" if cached else status] += 1
    event = {"event": "cached" if cached else status, "item": item.item}
    if result.get("reason"):
        event["reason"] = result["reason"]          # "cut off: inputs unchanged"
    if "duration_s" in result:
        event["duration_s"] = round(result["duration_s"], 4)
    for name in ("peak_rss_mb", "child_peak_rss_mb"):
        if name in result:
            event[name] = result[name]
    if status == "failed":
        error = result.get("error") or {}
        event.update({"error_type": error.get("type"), "message": error.get("message"), "file": error.get("file")})
        failures.append({"item": item.item, "type": error.get("type"), "message": error.get("message"),
                         "file": error.get("file")})
    elif status == HELD:
        error = result.get("error") or {}
        event.update({"message": error.get("message"), "file": error.get("file"), "needs": error.get("needs")})
        held.append({"item": item.item, "take": error.get("take"), "file": error.get("file"),
                     "message": error.get("message"), "needs": error.get("needs"),
                     "details": error.get("details") or {}})
    elif status in ("upstream-failed", UPSTREAM_HELD):
        event["upstream"] = result.get("upstream")
    events.write(event)
    if status not in ("upstream-failed", UPSTREAM_HELD) and item.key:
        measured: dict[str, float] | None = {n: result[n] for n in ("bytes", "published_bytes", "duration_s")
                    if n in result} if status == "ok" and not cached else None
        state.record_item(item.item, item.key, item.parts, status, run_id,
                          None if status == "ok" else json.dumps(result.get("error")), result.get("output_digest"),
                          measured)


def _summary(counts, failures, rerun: str | None, duration: float, held: Sequence[dict[str, Any]] = ()) -> str:
    header = f"  {'stage':<14}{'ok':>7}{'cached':>8}{'failed':>8}{'upstream-failed':>17}{'held':>6}"
    lines = ["", f"summary ({duration:.1f} s):", header]
    for stage, c in counts.items():
        lines.append(f"  {stage:<14}{c['ok']:>7}{c['cached']:>8}{c['failed']:>8}{c['upstream-failed']:>17}"
                     f"{c[HELD] + c[UPSTREAM_HELD]:>6}")
    if held:
        below = sum(c[UPSTREAM_HELD] for c in counts.values())
        lines.append(f"  {len(held)} item(s) held, waiting for a person (not failures)"
                     + (f"; {below} item(s) below them wait too:" if below else ":"))
        for h in held[:50]:
            lines.append(f"    {h['item']}: {h['message']}")
        if len(held) > 50:
            lines.append(f"    ... and {len(held) - 50} more (see run.json)")
    if failures:
        lines.append(f"  {len(failures)} item(s) failed:")
        for f in failures[:50]:
            lines.append(f"    {f['item']}: {f['type']}: {f['message']}")
        if len(failures) > 50:
            lines.append(f"    ... and {len(failures) - 50} more (see run.json)")
        lines.append("  rerun only the failures with:")
        lines.append(f"    {rerun}")
    elif not held:
        lines.append("  all items succeeded")
    return "\n".join(lines)


def _rerun_command(failures, options: RunOptions, sentence_order: Sequence[str] = ()) -> str | None:
    """The command that reruns only the failed items, in the same scope as this run: the same
    corpus, stages, build and output folders, characters, sentences and stages (without them a
    corpus item below a failure, the QA or the dashboard, would pull in every other character's
    and sentence's items)."""
    if not failures:
        return None
    sel = options.selection
    parts = [sys.executable, "-m", "pipeline", "run", "--corpus", str(options.corpus),
             "--build", str(options.build_dir)]
    if options.stages_dir is not None:
        parts += ["--stages-dir", str(Path(options.stages_dir).resolve())]
    if options.output_dir is not None:
        parts += ["--out", str(options.output_dir)]
    if sel.characters is not None:
        parts += ["--character", ",".join(sel.characters)]
    if sel.sentences is not None:
        parts += ["--sentences", _sentence_ranges(sel.sentences, sentence_order)]
    if sel.stages is not None:
        parts += ["--stage", ",".join(sel.stages)]
    parts += ["--items", ",".join(f["item"] for f in failures)]
    if options.scheduler != "local":
        parts += ["--scheduler", options.scheduler]
    if options.workers is not None:
        parts += ["--workers", str(options.workers)]
    return shlex.join(parts)


def _sentence_ranges(chosen: Sequence[str], order: Sequence[str]) -> str:
    """Sentence ids as ``--sentences`` takes them, runs of three or more consecutive ones (in the
    corpus's order) as ranges: ``S0001-S0040,S0042``."""
    index = {sid: i for i, sid in enumerate(order)}
    if any(sid not in index or "-" in sid for sid in chosen):     # "-" in an id: no range can say it
        return ",".join(chosen)
    positions = sorted(index[sid] for sid in chosen)
    tokens, start = [], 0
    for i in range(1, len(positions) + 1):
        if i == len(positions) or positions[i] != positions[i - 1] + 1:
            run = positions[start:i]
            tokens.append(f"{order[run[0]]}-{order[run[-1]]}" if len(run) >= 3
                          else ",".join(order[j] for j in run))
            start = i
    return ",".join(tokens)


def _manifest_digests(corpus: Corpus, stages: dict) -> dict[str, str]:
    files = [corpus.file, *corpus.characters.values(), *(s.file for s in stages.values())]
    return {str(f): sha256_file(f) for f in files if Path(f).is_file()}


def _point_latest(runs: Path, run_id: str) -> None:
    link = runs / "latest"
    tmp = runs / f".latest-{os.getpid()}"
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    tmp.symlink_to(run_id)
    os.replace(tmp, link)


def _prune_runs(runs: Path, keep: int) -> None:
    import shutil

    records = sorted(p for p in runs.iterdir() if p.is_dir() and not p.is_symlink())
    for old in records[:-keep] if keep > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
