"""Running one item: a fresh temporary folder, the stage's ``run_item``, then rename into the cache.

The stage writes into ``build/artifacts/.tmp/<stage>.<key>.tmp-<pid>-<nonce>/``; the executor
checks the declared outputs, writes ``_meta.json`` last and renames the folder onto
``build/artifacts/<stage>/<partition>/<key>/``. A folder without ``_meta.json`` never counts as
done, so a crash or a kill at any moment leaves either nothing or a temporary folder in the one
``.tmp`` folder, which the runner sweeps (one directory listing, however large the cache).
Before ``_meta.json`` the executor takes the item's output digest (a sha256 over its artifact
files, :func:`pipeline.engine.identity.output_digest`) and records it there and in the result: the
items below key on it (early cutoff).
An item made while one of its ``optional`` upstream items had failed is renamed into place with
``_partial.json`` instead of ``_meta.json``: its outputs are published and readable, but it is not
a cache hit, so it is made again once that upstream item succeeds.
``_meta.json`` records every artifact file's sha256, size and mtime
(:func:`pipeline.engine.identity.hash_files`); a cached artifact is checked against that record
before it is reused or published (:func:`pipeline.engine.identity.check_artifact`) and made again
when a file is missing, truncated or changed.

Deliverables are then published into the output folder by the same write-then-rename rule, their
temporary names in ``<out>/.partial/``. They are copies (a reflink where the file system has one),
never hard links: a deliverable someone edits or truncates is not the cache's file, and the next
run puts the cache's bytes back (a deliverable is up to date when it has the cache file's size and
mtime and is not the same inode). A folder named after the item's partition (the render's
``{character}/renders/{sentence}/``) belongs to the item and is published whole: it is built
complete under ``.partial`` and renamed into place, so it is complete or absent, never 7 frames of
79. An error while publishing (a full disk) fails the item, naming the file and the cause; the
cache keeps the artifact, and the next run publishes it.

An item whose stage raises :class:`~pipeline.errors.WaitingForInput` waits for a person (an audio
offset to give in the manifest): it is ``held``, not failed. Its folder is renamed into place with
``_held.json`` (the error: what it waits for and why) instead of ``_meta.json`` and its
deliverables are published (the align stage's ``alignment.json`` says what the take waits for);
it is not a cache hit, but while its key is unchanged the next run finds it held again without
running it. Its dependents are ``upstream-held``; a corpus item with an ``all: true`` input gets
the held items' folders with those that succeeded (the dashboard lists the waiting takes).

Every result carries ``peak_rss_mb``: the worker process's peak resident memory during the item
(Linux: the high-water mark is reset before the item through ``/proc/self/clear_refs``; elsewhere
the process's lifetime peak), and ``child_peak_rss_mb`` for child processes the item waited for.

:func:`execute_item` never raises: it returns a small result dict with ``status`` ok, failed,
upstream-failed, held or upstream-held, which is what travels between dask tasks. Whether an item
is blocked by its upstream items is decided by one function, :func:`upstream_failure`, and how
(upstream-failed or upstream-held) by :func:`blocked_status`, for the planner, the scheduler and
here.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import glob
import importlib
import json
import os
import re
import shutil
import sys
import time
import traceback
import uuid
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

from pipeline.engine.identity import (
    FILES_KEY,
    HELD_META,
    META,
    PARTIAL_META,
    check_artifact,
    hash_files,
    meta_output_digest,
)
from pipeline.engine.item import Declared, ItemContext
from pipeline.errors import PipelineError, StageError, WaitingForInput
from pipeline.names import join_under
from pipeline.params import StageParams

__all__ = [
    "BLOCKING",
    "FAILED",
    "HELD",
    "HELD_AGAIN",
    "PARTIAL_DIR",
    "PARTIAL_META",
    "TMP_DIR",
    "UPSTREAM_HELD",
    "blocked_status",
    "execute_item",
    "peak_rss_mb",
    "publish_item",
    "published_bytes",
    "reuse_item",
    "sweep_outputs",
    "sweep_temporaries",
    "upstream_failure",
]

TMP_DIR = ".tmp"          # under build/artifacts/: every item's folder while it is written
PARTIAL_DIR = ".partial"  # under the output folder: files being published
FAILED = frozenset({"failed", "upstream-failed"})
HELD, UPSTREAM_HELD = "held", "upstream-held"     # waiting for a person (WaitingForInput), not failed
BLOCKING = FAILED | {HELD, UPSTREAM_HELD}          # an upstream item in one of these blocks its dependents
HELD_AGAIN = "still held: same key, not run again"

Emit = Callable[[dict[str, Any]], None]


def _noop(_event: dict[str, Any]) -> None:
    return None


def upstream_failure(inputs: Mapping[str, dict[str, Any]], status_of: Callable[[str], str | None]) -> list[str]:
    """The upstream items whose failure fails an item (empty: it may run). The one place this is decided.

    ``status_of(item)`` is an upstream item's outcome (``ok``, ``failed``, ``upstream-failed``,
    ``held``, ``upstream-held``) or None while it is not known. A named input (``{"item": ...}``)
    fails the item when its item failed or is held, unless it is ``optional`` (the item then runs
    without it). An ``all: true`` input (``{"items": [...]}``) fails it only when every one of its
    items failed or is held: a corpus or index item runs on the upstream items that succeeded, so
    one bad take never stops the QA of the rest, while a character whose rig failed has no
    sentences to index. An optional ``all`` input never fails it (the dashboard without any take
    page).
    """
    bad: list[str] = []
    for source in inputs.values():
        if source.get("optional"):
            continue
        if "item" in source and status_of(source["item"]) in BLOCKING:
            bad.append(source["item"])
        elif source.get("items") and all(status_of(i) in BLOCKING for i in source["items"]):
            bad.extend(source["items"])
    return bad


def blocked_status(blocking: list[str], status_of: Callable[[str], str | None]) -> str:
    """``upstream-held`` when every blocking upstream item waits for a person (held or itself
    upstream-held), else ``upstream-failed``: a take waiting for its offset is not a crash."""
    held = {HELD, UPSTREAM_HELD}
    return UPSTREAM_HELD if blocking and all(status_of(u) in held for u in blocking) else "upstream-failed"


def execute_item(spec: dict[str, Any], upstream: list[dict[str, Any]], emit: Emit = _noop) -> dict[str, Any]:
    """Run the item described by ``spec`` (from :meth:`pipeline.engine.planner.Item.spec`, settled)."""
    item = spec["item"]
    status = {u["item"]: u.get("status") for u in upstream}
    failed_up = upstream_failure(spec["inputs"], status.get)
    if failed_up:
        return {"item": item, "status": blocked_status(failed_up, status.get), "upstream": failed_up}
    artifact = Path(spec["artifact"])
    corrupt = ""
    if spec.get("cache", True) and not spec.get("force") and (artifact / META).is_file():
        corrupt = check_artifact(artifact)
        if not corrupt:
            return reuse_item(spec)
    if spec.get("cache", True) and not spec.get("force") and (artifact / HELD_META).is_file():
        held = _held_again(spec, artifact)      # same key: it still waits for the same thing
        if held is not None:
            return held
    without = sorted(name for name, source in spec["inputs"].items()
                     if source.get("optional") and "item" in source and status.get(source["item"]) != "ok")
    emit({"event": "running", "item": item, "pid": os.getpid(), "host": os.uname().nodename})
    started = time.time()
    _reset_peak_rss()
    tmp_root = _artifacts_root(artifact) / TMP_DIR
    tmp = tmp_root / f"{spec['stage']}.{artifact.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        artifact.parent.mkdir(parents=True, exist_ok=True)
        tmp_root.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
        # held upstream items' folders reach only ``all: true`` inputs: a named one blocks the item
        ok = [u for u in upstream if u.get("status") in ("ok", HELD) and u.get("artifact")]
        summary, digest, size = _run_stage(spec, ok, tmp, started, without)
        _rename_into_place(tmp, artifact)
        measured = {"bytes": size, "published_bytes": published_bytes(spec)}
        try:
            publish_item(spec)
        except OSError as exc:          # the artifact is cached: the next run publishes it
            raise _publish_error(spec, exc) from exc
        return {"item": item, "status": "ok", "artifact": str(artifact), "summary": summary,
                "output_digest": digest, "duration_s": time.time() - started, **measured,
                **({"without": without} if without else {}),
                **({"reason": f"made again: {corrupt}"} if corrupt else {}), **_memory()}
    except WaitingForInput as exc:
        try:
            return _hold(spec, exc, tmp, artifact, started)
        except Exception as hold_exc:       # the record could not be kept: a failure after all
            return {"item": item, "status": "failed", "duration_s": time.time() - started,
                    "error": _error_dict(hold_exc), **_memory()}
    except (Exception, SystemExit) as exc:  # a stage failure (a full disk too) must never escape into dask
        error = _error_dict(exc)
        if isinstance(exc, OSError) and not exc.filename:    # a failed write names no file: say where
            error.update(file=str(tmp_root), message=f"{exc.strerror or exc} (while the item wrote its artifact "
                                                     f"folder under {tmp_root})")
        return {"item": item, "status": "failed", "duration_s": time.time() - started, "error": error, **_memory()}
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def reuse_item(spec: dict[str, Any], **extra: Any) -> dict[str, Any]:
    """The result of a cached item whose artifact was checked: its deliverables published.

    A failure to publish (a full disk, a read-only output folder) is the item's failure, naming
    the file and the cause: never an exception in the engine's process.
    """
    failed = _publish_or_fail(spec)
    if failed is not None:
        return failed
    artifact = spec["artifact"]
    return {"item": spec["item"], "status": "ok", "cached": True, "artifact": artifact,
            "output_digest": meta_output_digest(artifact), **extra}


def _publish_or_fail(spec: dict[str, Any]) -> dict[str, Any] | None:
    """Publish the item's deliverables; the failed result when that fails, else None."""
    try:
        publish_item(spec)
    except OSError as exc:
        return {"item": spec["item"], "status": "failed", "error": _error_dict(_publish_error(spec, exc))}
    return None


def _publish_error(spec: dict[str, Any], exc: OSError) -> StageError:
    where = exc.filename or spec["output_dir"]
    return StageError(spec["stage"], spec["item"], f"publishing to {where} failed: {exc.strerror or exc}",
                      file=where)


def _run_stage(spec: dict[str, Any], upstream: list[dict[str, Any]], tmp: Path, started: float,
               without: list[str]) -> tuple[dict[str, Any], str, int]:
    """The stage's ``run_item`` into ``tmp``, its declared outputs checked, its digest, its files'
    record and metadata written last. Returns (summary, output digest, bytes of its files)."""
    module = importlib.import_module(spec["implementation"])
    ctx = _context(spec, upstream, tmp, module.Params)   # every stage has one (checked at plan time)
    summary = module.run_item(ctx) or {}
    missing = [pattern for pattern in spec["outputs"] if not glob.glob(str(tmp / pattern))]
    if missing:
        raise RuntimeError(f"stage {spec['stage']} did not write its declared output(s): {', '.join(missing)}")
    digest, files = hash_files(tmp)
    meta = {
        "item": spec["item"], "key": spec["key"], "parts": spec["parts"], "summary": summary,
        "output_digest": digest, "started": started, "duration_s": time.time() - started, FILES_KEY: files,
    }
    if without:
        meta["without"] = without
    (tmp / (PARTIAL_META if without else META)).write_text(json.dumps(meta, indent=1, sort_keys=True, default=str))
    return summary, digest, sum(f["size"] for f in files.values())


def _hold(spec: dict[str, Any], exc: WaitingForInput, tmp: Path, artifact: Path, started: float) -> dict[str, Any]:
    """A held item: what the stage wrote and ``_held.json`` renamed into place and published."""
    error = _error_dict(exc)
    error.pop("traceback", None)                # not a crash: what it waits for says it all
    meta = {"item": spec["item"], "key": spec["key"], "parts": spec["parts"], "error": error,
            "started": started, "duration_s": time.time() - started}
    (tmp / HELD_META).write_text(json.dumps(meta, indent=1, sort_keys=True, default=str))
    _rename_into_place(tmp, artifact)
    publish_item(spec)
    return {"item": spec["item"], "status": HELD, "artifact": str(artifact), "error": error,
            "duration_s": time.time() - started, **_memory()}


def _held_again(spec: dict[str, Any], artifact: Path) -> dict[str, Any] | None:
    """The result of an item held under the same key before (None if its record is unreadable)."""
    try:
        error = json.loads((artifact / HELD_META).read_text())["error"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    failed = _publish_or_fail(spec)
    if failed is not None:
        return failed
    return {"item": spec["item"], "status": HELD, "artifact": str(artifact), "error": error, "reason": HELD_AGAIN}


def _artifacts_root(artifact: Path) -> Path:
    """``build/artifacts`` from ``build/artifacts/<stage>/<partition...>/<key>``."""
    for parent in artifact.parents:
        if parent.name == "artifacts":
            return parent
    return artifact.parent


def _reset_peak_rss() -> None:
    """Reset this process's resident-memory high-water mark (Linux >= 4.0), so the next reading is the item's."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def peak_rss_mb() -> float:
    """Peak resident memory of this process since the last reset (MB): VmHWM, else ru_maxrss."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        pass
    import resource

    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(rss / (1 << 20 if sys.platform == "darwin" else 1024), 1)


def _memory() -> dict[str, float]:
    import resource

    child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {"peak_rss_mb": peak_rss_mb(),
            "child_peak_rss_mb": round(child / (1 << 20 if sys.platform == "darwin" else 1024), 1)}


def _error_dict(exc: BaseException) -> dict[str, Any]:
    if isinstance(exc, PipelineError):
        error = exc.to_dict()
    else:
        error = {"type": type(exc).__name__, "message": str(exc) or type(exc).__name__,
                 "file": getattr(exc, "filename", None)}
    error["traceback"] = "".join(traceback.format_exception(exc)[-6:])
    return error


def _context(spec: dict[str, Any], upstream: list[dict[str, Any]], out_dir: Path,
             params_cls: type[StageParams]) -> ItemContext:
    artifacts = {u["item"]: Path(u["artifact"]) for u in upstream}
    inputs: dict[str, Any] = {}
    for name, source in spec["inputs"].items():
        if "path" in source:      # a source file; None: an optional one the take declares none of
            inputs[name] = None if source["path"] is None else Path(source["path"])
        elif "paths" in source:   # a list of source files (character.blendshape_files)
            inputs[name] = [Path(p) for p in source["paths"]]
        elif "item" in source:
            inputs[name] = artifacts.get(source["item"])   # None: a failed optional upstream
        else:
            inputs[name] = [artifacts[i] for i in source["items"] if i in artifacts]
    # Only what the stage manifest declares (reads:), as the planner put it in the key: reading
    # anything else raises UndeclaredReadError.
    stage = spec["stage"]
    whole = set(spec.get("reads") or ())
    views = {owner: Declared(owner, values, stage, whole=owner in whole) for owner, values in spec["context"].items()}
    return ItemContext(
        item=spec["item"], stage=stage, partition=dict(spec["partition"]),
        params=params_cls.from_mapping(spec["params"], key=f"{stage} parameters"),
        inputs=inputs, out_dir=out_dir, key=spec["key"],
        markerset=views.get("markerset", Declared("markerset", {}, stage)), take=views.get("take"),
        sentence=views.get("sentence"), character=views.get("character"), corpus=views.get("corpus"),
        source_digests=views.get("source_digests", Declared("source_digests", {}, stage)),
        output_dir=Path(spec["output_dir"]) if spec.get("output_dir") else None,
    )


def _rename_into_place(tmp: Path, final: Path) -> None:
    """Atomic for readers: the final folder appears whole, or not at all."""
    if final.exists():
        # A forced rerun, or a concurrent worker finished first: move the old one aside first.
        old = tmp.parent / f"{tmp.name}.old-{uuid.uuid4().hex[:8]}"
        os.rename(final, old)
        os.rename(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, final)


_FICLONE = 0x40049409          # linux/fs.h: share the source's extents (btrfs, XFS, bcachefs)
_NO_REFLINK = frozenset({errno.EOPNOTSUPP, errno.ENOTTY, errno.EXDEV, errno.EINVAL, errno.EBADF, errno.EPERM})
_FIELD = re.compile(r"{[a-z_]+}")


def _targets(spec: dict[str, Any]) -> list[tuple[list[str], str, bool]]:
    """What the item publishes: (source files, destination, whether it is a whole folder).

    A destination ending in ``/`` is a folder that receives every matched file under its own name;
    it is the item's own (published whole) when its last component names a partition field
    (``{character}/renders/{sentence}/``), else shared (``qa/``: file by file).
    """
    artifact, fields = spec["artifact"], spec["partition"]
    targets = []
    for pattern, template in spec.get("publish", {}).items():
        if glob.has_magic(pattern):
            sources = sorted(glob.glob(os.path.join(artifact, pattern)))
        else:
            sources = [s for s in [os.path.join(artifact, pattern)] if os.path.exists(s)]
        target = join_under(spec["output_dir"], template.format(**fields))   # refused if it leaves the output folder
        target += "/" if template.endswith("/") else ""
        whole = template.endswith("/") and bool(_FIELD.search(template.rstrip("/").rsplit("/", 1)[-1]))
        targets.append((sources, target, whole))
    return targets


def published_bytes(spec: dict[str, Any]) -> int:
    """Bytes the item's deliverables take in the output folder (its published artifact files)."""
    return sum(os.path.getsize(src) for sources, _target, _whole in _targets(spec) for src in sources)


def publish_item(spec: dict[str, Any]) -> list[str]:
    """Publish the item's deliverables from its artifact folder into the output folder.

    ``publish`` maps an artifact file (glob) to a path template under the output folder
    (``{character}/usd/{sentence}.usdc``); a template ending in ``/`` is a folder that receives
    every matched file under its own name (see :func:`_targets`). Each file is copied (reflinked
    where the file system can) to a temporary name under ``<out>/.partial`` and renamed into
    place; a folder of the item's own is built there whole and renamed into place. An up-to-date
    file is left alone. Returns the paths written; raises OSError (the caller fails the item).
    """
    out_root = spec["output_dir"]
    partial = os.path.join(out_root, PARTIAL_DIR)
    written: list[str] = []
    for sources, target, whole in _targets(spec):
        if whole:
            with _naming(target.rstrip("/")):
                written.extend(_publish_folder(sources, target.rstrip("/"), partial))
            continue
        for src in sources:
            dest = os.path.join(target, os.path.basename(src)) if target.endswith("/") else target
            if _up_to_date(os.stat(src), dest):
                continue
            tmp = os.path.join(partial, f"{os.path.basename(dest)}.{uuid.uuid4().hex[:8]}.part")
            try:
                with _naming(dest):
                    os.makedirs(os.path.dirname(dest), exist_ok=True)
                    os.makedirs(partial, exist_ok=True)
                    _copy(src, tmp)
                    os.replace(tmp, dest)
            finally:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
            written.append(dest)
    return written


@contextlib.contextmanager
def _naming(dest: str) -> Iterator[None]:
    """An OSError while publishing names the deliverable (a failed write names no file)."""
    try:
        yield
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror or str(exc), dest) from exc


def _publish_folder(sources: list[str], folder: str, partial: str) -> list[str]:
    """Make ``folder`` hold exactly ``sources`` (by name): built whole aside, renamed into place."""
    names = [os.path.basename(src) for src in sources]
    try:
        present = set(os.listdir(folder))
    except FileNotFoundError:
        present = None
    if present == set(names) and all(_up_to_date(os.stat(s), os.path.join(folder, n))
                                     for s, n in zip(sources, names, strict=True)):
        return []
    os.makedirs(partial, exist_ok=True)
    nonce = uuid.uuid4().hex[:8]
    tmp = os.path.join(partial, f"{os.path.basename(folder)}.{nonce}.part")
    old = os.path.join(partial, f"{os.path.basename(folder)}.{nonce}.old-part")
    try:
        os.mkdir(tmp)
        for src, name in zip(sources, names, strict=True):
            current = os.path.join(folder, name)
            if present and name in present and _up_to_date(os.stat(src), current):
                os.link(current, os.path.join(tmp, name))     # a deliverable already, not the cache's
            else:
                _copy(src, os.path.join(tmp, name))
        os.makedirs(os.path.dirname(folder), exist_ok=True)
        if present is not None:
            os.rename(folder, old)
        os.rename(tmp, folder)
    finally:
        for leftover in (tmp, old):
            if os.path.isdir(leftover):
                shutil.rmtree(leftover, ignore_errors=True)
    return [os.path.join(folder, n) for n in names]


def _copy(src: str, dest: str) -> None:
    """Copy ``src`` to ``dest`` (a reflink where the file system shares extents), with its mtime.

    Never a hard link: the deliverable and the cache file are different inodes, so editing one
    cannot change the other.
    """
    with open(src, "rb") as fin, open(dest, "wb") as fout:
        try:
            fcntl.ioctl(fout.fileno(), _FICLONE, fin.fileno())
            cloned = True
        except OSError as exc:
            if exc.errno not in _NO_REFLINK:
                raise
            cloned = False
        st = os.fstat(fin.fileno())
    if not cloned:
        shutil.copyfile(src, dest)          # sendfile: in the kernel, no Python-level buffers
    os.utime(dest, ns=(st.st_atime_ns, st.st_mtime_ns))


def _up_to_date(src_stat: os.stat_result, dest: str) -> bool:
    """A deliverable that is a copy of the cache file: same size and mtime, another inode."""
    try:
        st = os.stat(dest)
    except OSError:
        return False
    if st.st_ino == src_stat.st_ino and st.st_dev == src_stat.st_dev:
        return False        # a hard link into the cache (published before copies): replace it
    return st.st_size == src_stat.st_size and st.st_mtime_ns == src_stat.st_mtime_ns


def sweep_temporaries(artifacts_root: Path) -> int:
    """Remove the temporary item folders left by a crashed or killed run. Returns how many.

    Call it only while holding the build lock and with no item of this tree running: every
    folder in ``artifacts/.tmp`` then belongs to an item that will never finish.
    """
    tmp_root = Path(artifacts_root) / TMP_DIR
    count = 0
    if tmp_root.is_dir():
        for path in tmp_root.iterdir():
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            count += 1
    return count


def sweep_outputs(output_dir: Path) -> int:
    """Remove half-published files (``<out>/.partial/*.part``) left by a killed run. Returns how many."""
    partial = Path(output_dir) / PARTIAL_DIR
    count = 0
    if partial.is_dir():
        for path in partial.iterdir():
            if path.is_dir():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            count += 1
        with contextlib.suppress(OSError):
            partial.rmdir()
    return count
