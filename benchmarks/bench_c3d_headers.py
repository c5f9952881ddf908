"""Time per file of the header-only C3D read that ``validate`` and ``plan`` run on every take.

For each real file in ../shared/data/c3d (and a corpus-sized list: the ARENA take copied
``--takes`` times into a temporary folder, so that the file system is read as in a corpus), three
ways to learn a take's labels, rate and frame count:

- ``header``: :func:`pipeline.formats.c3d.read_c3d_header` (the header and parameter blocks only,
  walked in Python; what preflight uses);
- ``ezc3d``: ``ezc3d.c3d(path)`` in-process (ezc3d 1.7 has no header-only mode: it reads the data);
- ``isolated``: :func:`pipeline.formats.c3d.read_c3d_isolated` (a child process per file, as
  ingest reads a take).

Median of ``--repeat`` runs, milliseconds per file.

    .venv/bin/python benchmarks/bench_c3d_headers.py [--takes 1529] [--repeat 5]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "c3d"


def _ms(run: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(times)


def _ezc3d(path: Path) -> Callable[[], object]:
    import ezc3d

    return lambda: ezc3d.c3d(str(path))


def main() -> None:
    from pipeline.errors import InputError
    from pipeline.formats.c3d import read_c3d_header, read_c3d_headers, read_c3d_isolated

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--takes", type=int, default=1529, help="copies of the ARENA take in the list")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()

    print(f"{'file':<34}{'MB':>7}{'header ms':>11}{'ezc3d ms':>10}{'isolated ms':>13}  note")
    for path in sorted(DATA.glob("*.c3d")):
        try:
            header = read_c3d_header(path)
            note = f"{header.points} points, {header.frames} frames"
        except InputError as exc:
            print(f"{path.name:<34}{path.stat().st_size / 1e6:>7.2f}"
                  f"{_ms(partial(read_c3d_headers, [path]), args.repeat):>11.3f}"
                  f"{'-':>10}{'-':>13}  refused: {exc.reason[:40]}")
            continue
        head = _ms(partial(read_c3d_header, path), args.repeat)
        try:
            ez = f"{_ms(_ezc3d(path), args.repeat):>10.2f}"
        except Exception:  # ezc3d refuses it (ARENA layout before repair, MIPS)
            ez = f"{'refuses':>10}"
        iso = _ms(partial(read_c3d_isolated, path), 1)
        print(f"{path.name:<34}{path.stat().st_size / 1e6:>7.2f}{head:>11.3f}{ez}{iso:>13.0f}  {note}")

    arena = DATA / "arena-facial-sing-first-half.c3d"
    with tempfile.TemporaryDirectory(prefix="bench_c3d_headers_") as tmp:
        paths = []
        for i in range(args.takes):
            paths.append(Path(tmp) / f"take{i:04d}.c3d")
            shutil.copyfile(arena, paths[-1])
        start = time.perf_counter()
        found = read_c3d_headers(paths)
        total = time.perf_counter() - start
        bad = sum(isinstance(v, InputError) for v in found.values())
        print(f"\nread_c3d_headers over {args.takes} copies of the ARENA take: {total:.2f} s, "
              f"{1000 * total / args.takes:.3f} ms a file ({bad} refused)")


if __name__ == "__main__":
    main()
