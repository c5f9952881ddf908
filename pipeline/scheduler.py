"""The one module that talks to dask.

It submits one future per item with the upstream futures as arguments, consumes them with
``as_completed`` and hands every result to the caller. Workers report ``running`` through dask's
event topics. ``sync`` runs everything in this process, in dependency order, for debugging.

Schedulers:

- ``local`` (default): a ``LocalCluster`` with one process per core and one thread each;
- ``sync``: in-process, no dask;
- ``tcp://host:8786``: an existing dask scheduler (its workers must see the same files).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable
from typing import Any

from pipeline.executor import execute_item
from pipeline.manifests import PROJECT_ROOT
from pipeline.planner import Item

__all__ = ["EVENT_TOPIC", "run_items"]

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
        upstream = [results[u] for u in item.upstream if u in results]
        result = execute_item(item.spec(), upstream, on_event)
        results[item.item] = result
        on_result(result)


def _run_dask(items: list[Item], known: dict[str, dict[str, Any]], scheduler: str,
              workers: int | None, on_result: OnResult, on_event: OnEvent) -> None:
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler == "local":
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
            dashboard_address=None,
            silence_logs=logging.ERROR,
        )
        client = Client(cluster)
    else:
        client = Client(scheduler, timeout="30s")
    try:
        client.subscribe_topic(EVENT_TOPIC, lambda event: on_event(event[1]))
        futures = {}
        owner = {}
        for item in items:
            deps = [futures[u] for u in item.upstream if u in futures]
            done = [known[u] for u in item.upstream if u not in futures and u in known]
            future = client.submit(
                _run_on_worker, item.spec(), done, *deps,
                key=f"{item.item}@{item.key}", pure=False,
            )
            futures[item.item] = future
            owner[future.key] = item
        failed: set[str] = set()
        for future in as_completed(list(futures.values())):
            item = owner[future.key]
            if future.status == "error":
                bad_up = [u for u in item.upstream if u in failed] or [u for u in item.upstream if u in known and known[u]["status"] != "ok"]
                if bad_up:
                    result = {"item": item.item, "status": "upstream-failed", "upstream": bad_up}
                else:
                    exc = future.exception()
                    result = {"item": item.item, "status": "failed", "error": {
                        "type": type(exc).__name__,
                        "message": f"the dask worker running this item failed: {exc}",
                        "file": None}}
            else:
                result = future.result()
            if result["status"] != "ok":
                failed.add(item.item)
            on_result(result)
            future.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
