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

from pipeline.executor import execute_item, required_upstream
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
        results = dict(known)
        futures: dict[str, Any] = {}
        owner: dict[Any, Item] = {}
        pending = as_completed()
        in_run = {item.item for item in items}

        def submit(item: Item) -> None:
            deps = [futures[u] for u in item.upstream if u in futures and u not in results]
            done = [results[u] for u in item.upstream if u in results]
            future = client.submit(_run_on_worker, item.spec(), done, *deps,
                                   key=f"{item.item}@{item.key}", pure=False)
            futures[item.item] = future
            owner[future.key] = item
            pending.add(future)

        # An item with an ``all: true`` input (a corpus or index item) must run on whatever of
        # its upstream succeeded; dask would err it with any upstream task that erred (a killed
        # worker). So it, and what depends on it, is held here and submitted once its upstream
        # results are all in, as plain data.
        held: list[Item] = []
        held_ids: set[str] = set()
        for item in items:
            optional = set(item.upstream) - required_upstream(item.spec())
            if any(u in in_run for u in optional) or any(u in held_ids for u in item.upstream):
                held.append(item)
                held_ids.add(item.item)
            else:
                submit(item)

        def release_held() -> None:
            for item in list(held):
                if all(u in results for u in item.upstream if u in in_run):
                    held.remove(item)
                    submit(item)

        release_held()
        for future in pending:
            item = owner[future.key]
            result: dict[str, Any]
            if future.status == "error":
                bad_up = [u for u in item.upstream
                          if (u in futures and futures[u].status == "error")
                          or results.get(u, {}).get("status") in ("failed", "upstream-failed")]
                if bad_up:
                    result = {"item": item.item, "status": "upstream-failed", "upstream": bad_up}
                else:
                    exc = future.exception()
                    result = {"item": item.item, "status": "failed", "error": {
                        "type": type(exc).__name__,
                        "message": f"the dask worker running this item failed: {exc}",
                        "file": None}}
            else:
                try:
                    result = future.result()
                except Exception as exc:      # lost between finishing and being fetched
                    result = {"item": item.item, "status": "failed", "error": {
                        "type": type(exc).__name__,
                        "message": f"the result of this item was lost with its dask worker: {exc}",
                        "file": None}}
            results[item.item] = result
            on_result(result)
            future.release()
            if held:
                release_held()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
