"""Running one item: a fresh temporary folder, the stage's ``run_item``, then rename into the cache.

The stage writes into ``<artifact>.tmp-<pid>-<nonce>/``; the executor checks the declared outputs,
writes ``_meta.json`` last and renames the folder onto ``build/artifacts/<stage>/<partition>/<key>/``.
A folder without ``_meta.json`` never counts as done, so a crash or a kill at any moment leaves
either nothing or a temporary folder that the next run sweeps away. Deliverables are then
published into the output folder by the same write-then-rename rule.

This function never raises: it returns a small result dict with ``status`` ok, failed or
upstream-failed, which is what travels between dask tasks.
"""

from __future__ import annotations

import glob
import importlib
import json
import os
import shutil
import time
import traceback
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline.errors import PipelineError
from pipeline.item import ItemContext

__all__ = ["execute_item", "publish_item", "required_upstream", "sweep_temporaries"]

Emit = Callable[[dict[str, Any]], None]


def _noop(_event: dict[str, Any]) -> None:
    return None


def execute_item(spec: dict[str, Any], upstream: list[dict[str, Any]], emit: Emit = _noop) -> dict[str, Any]:
    """Run the item described by ``spec`` (from :meth:`pipeline.planner.Item.spec`)."""
    item = spec["item"]
    failed_up = [u["item"] for u in upstream if u.get("status") != "ok" and u["item"] in required_upstream(spec)]
    if failed_up:
        return {"item": item, "status": "upstream-failed", "upstream": failed_up}
    upstream = [u for u in upstream if u.get("status") == "ok"]
    artifact = Path(spec["artifact"])
    if spec.get("cache", True) and not spec.get("force") and (artifact / "_meta.json").is_file():
        publish_item(spec)
        return {"item": item, "status": "ok", "cached": True, "artifact": str(artifact)}

    emit({"event": "running", "item": item, "pid": os.getpid(), "host": os.uname().nodename})
    started = time.time()
    tmp = artifact.parent / f"{artifact.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        tmp.mkdir(parents=True)
        ctx = _context(spec, upstream, tmp)
        module = importlib.import_module(spec["implementation"])
        summary = module.run_item(ctx) or {}
        missing = [pattern for pattern in spec["outputs"] if not glob.glob(str(tmp / pattern))]
        if missing:
            raise RuntimeError(f"stage {spec['stage']} did not write its declared output(s): {', '.join(missing)}")
        meta = {
            "item": item, "key": spec["key"], "parts": spec["parts"], "summary": summary,
            "started": started, "duration_s": time.time() - started,
        }
        (tmp / "_meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True, default=str))
        _rename_into_place(tmp, artifact)
        publish_item(spec)
        return {"item": item, "status": "ok", "artifact": str(artifact), "summary": summary,
                "duration_s": time.time() - started}
    except (Exception, SystemExit) as exc:  # a stage failure must never escape into dask
        return {"item": item, "status": "failed", "duration_s": time.time() - started,
                "error": _error_dict(exc)}
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def required_upstream(spec: dict[str, Any]) -> set[str]:
    """Upstream items whose failure fails this item.

    An ``all: true`` input (``{"items": [...]}``) is not among them: a corpus or index item runs
    on the upstream items that succeeded, so one bad take never stops the QA of the rest.
    """
    return {source["item"] for source in spec["inputs"].values() if "item" in source}


def _error_dict(exc: BaseException) -> dict[str, Any]:
    if isinstance(exc, PipelineError):
        error = exc.to_dict()
    else:
        error = {"type": type(exc).__name__, "message": str(exc) or type(exc).__name__,
                 "file": getattr(exc, "filename", None)}
    error["traceback"] = "".join(traceback.format_exception(exc)[-6:])
    return error


def _context(spec: dict[str, Any], upstream: list[dict[str, Any]], out_dir: Path) -> ItemContext:
    artifacts = {u["item"]: Path(u["artifact"]) for u in upstream}
    inputs: dict[str, Any] = {}
    for name, source in spec["inputs"].items():
        if "path" in source:
            inputs[name] = Path(source["path"])
        elif "item" in source:
            inputs[name] = artifacts[source["item"]]
        else:
            inputs[name] = [artifacts[i] for i in source["items"] if i in artifacts]
    context = spec["context"]
    return ItemContext(
        item=spec["item"], stage=spec["stage"], partition=dict(spec["partition"]),
        params=dict(spec["params"]), inputs=inputs, out_dir=out_dir,
        markerset=context.get("markerset", {}), take=context.get("take"),
        sentence=context.get("sentence"), character=context.get("character"),
        corpus=context.get("corpus"),
    )


def _rename_into_place(tmp: Path, final: Path) -> None:
    """Atomic for readers: the final folder appears whole, or not at all."""
    if final.exists():
        # A forced rerun, or a concurrent worker finished first: move the old one aside first.
        old = final.parent / f"{final.name}.old-{uuid.uuid4().hex[:8]}"
        os.rename(final, old)
        os.rename(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, final)


def publish_item(spec: dict[str, Any]) -> list[str]:
    """Publish the item's deliverables from its artifact folder into the output folder.

    ``publish`` maps an artifact file (glob) to a path template under the output folder
    (``{character}/usd/{sentence}.usdc``); a template ending in ``/`` is a folder that receives
    every matched file under its own name. Each file is hard-linked (or copied) to a temporary
    name and renamed into place; an up-to-date file is left alone.
    """
    artifact = Path(spec["artifact"])
    out_root = Path(spec["output_dir"])
    fields = {k: v for k, v in spec["partition"].items()}
    written = []
    for pattern, template in spec.get("publish", {}).items():
        target = template.format(**fields)
        for src in sorted(glob.glob(str(artifact / pattern))):
            src_path = Path(src)
            dest = out_root / target / src_path.name if target.endswith("/") else out_root / target
            if _same_file(src_path, dest):
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = dest.parent / f".{dest.name}.{uuid.uuid4().hex[:8]}.part"
            try:
                os.link(src_path, tmp)
            except OSError:
                shutil.copyfile(src_path, tmp)
            os.replace(tmp, dest)
            written.append(str(dest))
    return written


def _same_file(src: Path, dest: Path) -> bool:
    try:
        return os.path.samefile(src, dest)
    except OSError:
        return False


def sweep_temporaries(artifacts_root: Path) -> int:
    """Remove temporary folders left by a crashed or killed earlier run. Returns how many."""
    count = 0
    if not artifacts_root.is_dir():
        return 0
    for path in artifacts_root.glob("*/**/*.tmp-*"):
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
            count += 1
    for path in artifacts_root.glob("*/**/*.old-*"):
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
            count += 1
    return count
