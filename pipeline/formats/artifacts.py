"""Artifact files between stages: ``.npz`` arrays with a JSON metadata entry, JSON reports.

Every writer here writes to a temporary name in the same folder and renames it into place, so a
reader never sees half a file.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["atomic_path", "load_json", "load_npz", "save_json", "save_npz"]

_META_KEY = "__meta__"
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)   # the earliest a zip member can carry: no run's clock in the bytes


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def save_npz(path: str | Path, meta: dict[str, Any] | None = None, **arrays: np.ndarray) -> None:
    """Write arrays (uncompressed, deterministic) plus a JSON ``meta`` dict to ``path``.

    The same arrays and meta give the same bytes: ``np.savez`` stamps every member with the
    current time, which made every rerun's artifact differ (and defeated the engine's early
    cutoff, which compares what an item made); the members here carry a fixed 1980-01-01 stamp.
    """
    payload: dict[str, Any] = {name: np.asarray(value) for name, value in arrays.items()}
    payload[_META_KEY] = np.frombuffer(
        json.dumps(meta or {}, sort_keys=True).encode(), dtype=np.uint8
    )
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, value in payload.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            info.external_attr = 0o600 << 16      # as np.savez writes them
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, value, allow_pickle=False)


def load_npz(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a file written by :func:`save_npz`: ``(arrays, meta)``."""
    with np.load(path, allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files if name != _META_KEY}
        meta = json.loads(bytes(data[_META_KEY]).decode()) if _META_KEY in data.files else {}
    return arrays, meta


def save_json(path: str | Path, obj: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def load_json(path: str | Path) -> Any:
    return json.loads(Path(path).read_text())


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
