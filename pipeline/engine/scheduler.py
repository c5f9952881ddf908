"""The one module that talks to dask.

It submits one future per item as soon as the item's upstream results are in (a bounded window
of tasks in flight, upstream results passed as plain data), consumes them with ``as_completed``
and hands every result to the caller. Workers report ``running`` through dask's
event topics. ``sync`` runs everything in this process, in dependency order, for debugging.

Before an item is submitted, with its upstream results in, the planner's
:func:`~pipeline.engine.planner.decide_at_run_time` settles it: upstream-failed, or, for an item
whose key waited for its upstream outputs, its key from their digests and a cache hit when that
artifact exists (early cutoff: it never reaches a worker).

Schedulers:

- ``local`` (default): a ``LocalCluster`` with one process per core and one thread each;
- ``sync``: in-process, no dask;
- ``tcp://host:8786``: an existing dask scheduler (its workers must see the same files).

A stage's ``resources`` (``render: {render: 1}``) become dask worker resources on a cluster whose
workers offer them, so renders go to the workers started with ``--resources render=1``.
"""

from __future__ import annotations

import heapq
import logging
import os
import sys
from collections.abc import Callable, Iterable
from typing import Any

from pipeline.engine.executor import execute_item
from pipeline.engine.manifests import PROJECT_ROOT
from pipeline.engine.planner import Item, decide_at_run_time

__all__ = ["EVENT_TOPIC", "run_items", "worker_resources"]

EVENT_TOPIC = "talkinghead-pipeline"

OnResult = Callable[[dict[str, Any]], None]
OnEvent = Callable[[dict[str, Any]], None]


def _run_on_worker(spec: dict[str, Any], known: list[dict[str, Any]], *upstream: dict[str, Any]) -> dict[str, Any]:
    from distributed import get_worker

    worker = get_worker()

    def emit(event: dict[str, Any]) -> None:
        worker.log_event(EVENT_TOPIC, event)

    return execute_item(spec, [*known, *upstream], emit)


def run_items(
    items: Iterable[Item],
    known: dict[str, dict[str, Any]],
    *,
    scheduler: str = "local",
    workers: int | None = None,
    on_result: OnResult,
    on_event: OnEvent,
) -> None:
    """Run ``items`` (in dependency order); ``known`` holds results of items not run (cached)."""
    items = list(items)
    if not items:
        return
    if scheduler == "sync":
        _run_sync(items, known, on_result, on_event)
    else:
        _run_dask(items, known, scheduler, workers, on_result, on_event)


def _run_sync(items: list[Item], known: dict[str, dict[str, Any]], on_result: OnResult, on_event: OnEvent) -> None:
    results = dict(known)
    for item in items:
        result = decide_at_run_time(item, results)
        if result is None:
            result = execute_item(item.spec(), [results[u] for u in item.upstream if u in results], on_event)
        results[item.item] = result
        on_result(result)


def worker_resources(items: list[Item], offered: set[str]) -> tuple[dict[str, dict[str, float]], list[str]]:
    """The dask resources each stage's items are submitted with, and warnings.

    A stage's ``resources`` (its manifest) are used when the cluster's workers offer every one
    of them; otherwise its items run on any worker (and a warning says so) rather than waiting
    for a worker that may never come.
    """
    by_stage: dict[str, dict[str, float]] = {}
    warnings = []
    for stage, wanted in {i.stage: i.resources for i in items if i.resources}.items():
        missing = sorted(set(wanted) - offered)
        if missing:
            warnings.append(f"stage {stage} asks for worker resource(s) {', '.join(missing)}, which no "
                            f"worker offers (dask worker --resources \"{missing[0]}=1\"): its items run on "
                            "any worker")
        else:
            by_stage[stage] = dict(wanted)
    return by_stage, warnings


class _Stream:
    """Submits items as their upstream finish, at most ``window`` at a time, deepest first.

    Every task gets its upstream results as plain data (never futures): the scheduler holds only
    the window, not the corpus; a task whose worker died fails alone (dask does not err its
    dependents: they are decided here, upstream-failed or run on what succeeded, as in ``sync``);
    and preferring the latest items in plan order finishes a take's chain before starting new takes.
    """

    def __init__(self, client: Any, items: list[Item], known: dict[str, dict[str, Any]], *, window: int,
                 on_result: OnResult, resources: dict[str, dict[str, float]] | None = None) -> None:
        from distributed import as_completed

        self.client, self.window, self.on_result, self.resources = client, window, on_result, resources or {}
        self.results = dict(known)
        self.order = {item.item: i for i, item in enumerate(items)}
        self.by_id = {item.item: item for item in items}
        self.waiting = {item.item: {u for u in item.upstream if u in self.by_id} for item in items}
        self.dependents: dict[str, list[str]] = {}
        for item in items:
            for u in self.waiting[item.item]:
                self.dependents.setdefault(u, []).append(item.item)
        self.ready = [(-self.order[i], i) for i, w in self.waiting.items() if not w]
        heapq.heapify(self.ready)
        self.pending = as_completed()
        self.owner: dict[Any, Item] = {}

    def run(self) -> None:
        self.fill()
        for future in self.pending:
            item = self.owner.pop(future.key)
            result: dict[str, Any]
            try:
                result = future.result()
            except Exception as exc:  # the worker died running it (KilledWorker) or the result was lost
                result = {"item": item.item, "status": "failed", "error": {
                    "type": type(exc).__name__,
                    "message": f"the dask worker running this item failed: {exc}", "file": None}}
            future.release()
            self.finish(item, result)
            self.fill()

    def finish(self, item: Item, result: dict[str, Any]) -> None:
        self.results[item.item] = result
        self.on_result(result)
        for d in self.dependents.get(item.item, ()):
            self.waiting[d].discard(item.item)
            if not self.waiting[d]:
                heapq.heappush(self.ready, (-self.order[d], d))

    def fill(self) -> None:
        while self.ready and len(self.owner) < self.window:
            item = self.by_id[heapq.heappop(self.ready)[1]]
            decided = decide_at_run_time(item, self.results)
            if decided is not None:
                self.finish(item, decided)
                continue
            done = [self.results[u] for u in item.upstream if u in self.results]
            # "<stage>-<cache key>": dask groups tasks by the key's prefix (the stage) and keeps
            # metrics per prefix for good; a prefix per item grew a worker by ~1 KB an item.
            future = self.client.submit(_run_on_worker, item.spec(), done, key=f"{item.stage}-{item.key}",
                                        pure=False, resources=self.resources.get(item.stage))
            self.owner[future.key] = item
            self.pending.add(future)


def _run_dask(items: list[Item], known: dict[str, dict[str, Any]], scheduler: str,
              workers: int | None, on_result: OnResult, on_event: OnEvent) -> None:
    import dask
    from distributed import Client, LocalCluster

    cluster = None
    if scheduler == "local":
        # Dask's statistical profiler keeps a profile of every second for the last 1000 s in
        # every worker: on a long run that is most of a worker's memory growth (and it samples
        # stacks every 10 ms). Its per-task logs are capped at 1000 entries. External workers
        # take the same setting from DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False.
        dask.config.set({"distributed.worker.profile.enabled": False})
        # Workers are fresh processes: make sure they import this checkout's pipeline and stages.
        path = os.environ.get("PYTHONPATH", "")
        if str(PROJECT_ROOT) not in path.split(os.pathsep):
            os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(PROJECT_ROOT), path) if p)
        # One process per core: the software GL rasteriser (llvmpipe) gets one thread too, as
        # dask already does for the BLAS libraries.
        os.environ.setdefault("LP_NUM_THREADS", "1")
        cluster = LocalCluster(
            n_workers=workers or os.cpu_count() or 1,
            threads_per_worker=1,
            processes=True,
            dashboard_address="127.0.0.1:0",   # no fixed port: runs side by side never collide
            silence_logs=logging.ERROR,
        )
        client = Client(cluster)
    else:
        client = Client(scheduler, timeout="30s")
    try:
        client.subscribe_topic(EVENT_TOPIC, lambda event: on_event(event[1]))
        info = client.scheduler_info().get("workers", {})
        n_workers = workers or len(info) or os.cpu_count() or 1
        resources: dict[str, dict[str, float]] = {}
        warnings: list[str] = []
        if cluster is None:          # the local cluster's workers are all alike
            offered = {name for w in info.values() for name in (w.get("resources") or {})}
            resources, warnings = worker_resources(items, offered)
        for text in warnings:
            sys.stderr.write(f"warning: {text}\n")
            on_event({"event": "warning", "message": text})
        _Stream(client, items, known, window=max(16, 4 * n_workers), on_result=on_result,
                resources=resources).run()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
