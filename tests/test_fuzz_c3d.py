"""Fuzz: a few hundred seeded mutants of two sample C3Ds through ``inspect`` and ``align``.

The bases are :func:`tests.test_hostile_c3d.sample_c3d` (analog channels, PROVENANCE, TIMECODE)
and the synthetic corpus's first take (OptiTrack ARENA's layout, with its WAV, for ``align``).
Mutations: bytes changed in the header, the parameter section and the data; truncations; numeric
parameter values and header fields set to 0, -1, NaN, infinity and huge values.

Every mutant runs through the command-line entry point (``pipeline.cli.main.main``, what
``python -m pipeline`` runs) in one driver process, so that Python's start-up is paid once; the
C3D read is the real isolated child each time. A few mutants also run as ``python -m pipeline
inspect`` processes of their own. The driver and every child run under an address-space limit
(``RLIMIT_AS``, :data:`MEMORY_LIMIT`), each mutant under an alarm. Asserted for every mutant: exit
code 0 or 1, no Python traceback on stderr or escaping the command, no death by a signal, no
hang, no MemoryError, valid JSON (no NaN or Infinity); and for every accepted one, finite data
within :data:`pipeline.formats.c3d.LIMITS` (read again in the driver).

``FUZZ_C3D_MUTANTS`` (default 300) and ``FUZZ_C3D_ALIGN_MUTANTS`` (default 8) set the counts.
"""

from __future__ import annotations

import json
import math
import os
import resource
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.test_hostile_c3d import parameter_offsets, sample_c3d, strict_json

ROOT = Path(__file__).resolve().parents[1]
MUTANTS = int(os.environ.get("FUZZ_C3D_MUTANTS", "300"))
ALIGN_MUTANTS = int(os.environ.get("FUZZ_C3D_ALIGN_MUTANTS", "8"))
SEED = 17
MEMORY_LIMIT = 2 * 1024**3      # bytes of address space for the driver and each of its children
PER_MUTANT_S = 90               # alarm per mutant: a hang fails it (the reader's own timeout is 120 s)
OWN_PROCESSES = 6               # mutants that also run as a `python -m pipeline inspect` of their own
DRIVERS = 2                     # driver processes at once (the machine's cores)

_EXTREMES = (0.0, -1.0, math.nan, math.inf, -math.inf, 1e30, 3.0e38, 2.0**31)
_INT_EXTREMES = (0, -1, 32767, -32768, 255)
# header fields (byte, format): points, analog samples per frame, first and last frame, max gap,
# scale, data start, analog samples per channel, rate
_HEADER_FIELDS = ((2, "<h"), (4, "<h"), (6, "<H"), (8, "<H"), (10, "<H"), (12, "<f"), (16, "<h"),
                  (18, "<h"), (20, "<f"))


def mutants(base: bytes, rng: np.random.Generator, count: int, prefix: str) -> list[tuple[str, bytes]]:
    """``count`` mutants of ``base``, kinds in turn: a header byte, a parameter byte, data bytes, a
    truncation, a numeric parameter value, a header field."""
    params = [(key, offset, dtype) for key, (offset, dtype, dims) in parameter_offsets(base).items()
              if dtype in (2, 4) and math.prod(dims) >= 1]
    param_end = (struct.unpack_from("<h", base, 16)[0] - 1) * 512
    out = []
    for i in range(count):
        data = bytearray(base)
        kind = ("header", "param", "data", "truncate", "value", "field")[i % 6]
        if kind == "header":
            at = int(rng.integers(0, 512))
            data[at] = int(rng.integers(0, 256))
            what = f"byte {at}"
        elif kind == "param":
            at = int(rng.integers(512, param_end))
            data[at] = int(rng.integers(0, 256))
            what = f"byte {at}"
        elif kind == "data":
            spots = rng.integers(param_end, len(base), size=int(rng.integers(1, 9)))
            for at in spots:
                data[int(at)] ^= 1 << int(rng.integers(0, 8))
            what = f"{len(spots)} bits"
        elif kind == "truncate":
            size = int(rng.integers(0, len(base)))
            del data[size:]
            what = f"at {size}"
        elif kind == "value":
            (group, name), offset, dtype = params[int(rng.integers(0, len(params)))]
            if dtype == 4:
                value = _EXTREMES[int(rng.integers(0, len(_EXTREMES)))]
                struct.pack_into("<f", data, offset, value)
            else:
                value = _INT_EXTREMES[int(rng.integers(0, len(_INT_EXTREMES)))]
                struct.pack_into("<h", data, offset, value)
            what = f"{group}:{name}={value}"
        else:
            at, fmt = _HEADER_FIELDS[int(rng.integers(0, len(_HEADER_FIELDS)))]
            value = (_EXTREMES if fmt == "<f" else _INT_EXTREMES)[int(rng.integers(0, 5))]
            struct.pack_into(fmt, data, at, int(value) % 65536 if fmt == "<H" else value)
            what = f"header word at {at}={value}"
        out.append((f"{prefix}{i:03d}-{kind}-{what}", bytes(data)))
    return out


_DRIVER = r'''
import contextlib, io, json, signal, sys, traceback
import numpy as np
from pipeline.cli.main import main
from pipeline.formats.c3d import LIMITS, read_c3d

class Hang(Exception):
    pass

def alarm(signum, frame):
    raise Hang("no answer within the alarm")

signal.signal(signal.SIGALRM, alarm)
jobs = json.load(open(sys.argv[1]))
progress = open(sys.argv[2], "w")
with open(sys.argv[3], "w") as results:
    for job in jobs:
        progress.write(job["name"] + "\n"); progress.flush()
        out, err = io.StringIO(), io.StringIO()
        escaped, code = None, None
        signal.alarm(int(sys.argv[4]))
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                code = main(job["argv"])
        except BaseException:
            escaped = traceback.format_exc()
        finally:
            signal.alarm(0)
        record = {"name": job["name"], "code": code, "stdout": out.getvalue(), "stderr": err.getvalue(),
                  "escaped": escaped}
        if code == 0 and job["argv"][0] == "inspect":
            c3d = read_c3d(job["argv"][1], lenient=True)
            low, high = LIMITS["coordinate_mm"]
            measured = c3d.markers[c3d.valid]
            record["finite"] = bool(np.isfinite(measured).all() and np.isfinite(c3d.analogs).all()
                                    and ((measured >= low) & (measured <= high)).all()
                                    and np.isnan(c3d.markers[~c3d.valid]).all())
            record["rate"] = c3d.rate
        results.write(json.dumps(record) + "\n"); results.flush()
'''


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def _drive(jobs: list[dict], tmp: Path, *, drivers: int = DRIVERS) -> list[dict]:
    """Run the jobs in ``drivers`` driver processes at once (jobs dealt round-robin), results in
    job order; a driver killed by a signal fails naming the mutant it was on."""
    procs = []
    for d in range(drivers):
        folder = tmp / f"driver{d}"
        folder.mkdir()
        (folder / "jobs.json").write_text(json.dumps(jobs[d::drivers]))
        procs.append((folder, subprocess.Popen(
            [sys.executable, "-c", _DRIVER, str(folder / "jobs.json"), str(folder / "progress.txt"),
             str(folder / "results.jsonl"), str(PER_MUTANT_S)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=_env(),
            preexec_fn=_limit_memory,
        )))
    results: list[list[dict]] = []
    for folder, proc in procs:
        try:
            _, stderr = proc.communicate(timeout=PER_MUTANT_S * len(jobs) + 60)
        finally:
            proc.kill()
        progress = folder / "progress.txt"
        last = progress.read_text().splitlines()[-1:] if progress.exists() else []
        assert proc.returncode == 0, f"the driver ended with {proc.returncode} while on {last}: {stderr[-2000:]}"
        results.append([json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines()])
    return [results[i % drivers][i // drivers] for i in range(sum(len(r) for r in results))]


def _problems(record: dict) -> list[str]:
    """What is wrong with one mutant's run (nothing: an empty list)."""
    found = []
    if record["escaped"]:
        found.append("escaped: " + record["escaped"].strip().splitlines()[-1])
    if record["code"] not in (0, 1):
        found.append(f"exit code {record['code']}")
    for stream in ("stdout", "stderr"):
        text = record[stream]
        if "Traceback" in text or "MemoryError" in text:
            found.append(f"{stream}: {text.strip()[-300:]}")
    if record["code"] in (0, 1):
        try:
            answer = strict_json(record["stdout"])
        except ValueError as exc:
            found.append(f"not valid JSON ({exc}): {record['stdout'][:200]}")
        else:
            error = str(answer.get("error", "")) if isinstance(answer, dict) else ""
            # an error no check foresaw (the child's catch-all) or a crash is a finding too
            if "the C3D reader failed" in error or "crashed" in error or "took longer" in error:
                found.append(f"error: {error[:300]}")
    if record.get("finite") is False:
        found.append("accepted with non-finite or out-of-limits data")
    return found


@pytest.fixture(scope="module")
def bases(tmp_path_factory) -> dict[str, Path]:
    from pipeline.synthetic.corpus import generate_corpus

    root = tmp_path_factory.mktemp("fuzz_bases")
    generate_corpus(root / "corpus", n_sentences=1, seed=3)
    return {"sample": sample_c3d(root / "sample.c3d"), "arena": root / "corpus" / "takes" / "T001.c3d",
            "wav": root / "corpus" / "takes" / "T001.wav"}


@pytest.mark.slow
def test_fuzzed_c3ds_never_crash_hang_allocate_or_lie(bases, tmp_path):
    rng = np.random.default_rng(SEED)
    cases = [
        *mutants(bases["sample"].read_bytes(), rng, MUTANTS - MUTANTS // 3, "sample"),
        *mutants(bases["arena"].read_bytes(), rng, MUTANTS // 3, "arena"),
    ]
    align_cases = mutants(bases["arena"].read_bytes(), rng, ALIGN_MUTANTS, "align")
    folder = tmp_path / "mutants"
    folder.mkdir()
    jobs = []
    for i, (name, data) in enumerate(cases + align_cases):
        path = folder / f"m{i:04d}.c3d"
        path.write_bytes(data)
        argv = (["inspect", str(path), "--json"] if i < len(cases)
                else ["align", str(path), str(bases["wav"]), "--json"])
        jobs.append({"name": name, "argv": argv})
    records = _drive(jobs, tmp_path)
    assert len(records) == len(jobs)
    for job in jobs[:: max(len(cases) // OWN_PROCESSES, 1)][:OWN_PROCESSES]:   # as processes of their own
        proc = subprocess.run([sys.executable, "-m", "pipeline", *job["argv"]], capture_output=True, text=True,
                              cwd=ROOT, env=_env(), preexec_fn=_limit_memory, timeout=PER_MUTANT_S, check=False)
        records.append({"name": job["name"] + " (own process)", "code": proc.returncode, "stdout": proc.stdout,
                        "stderr": proc.stderr, "escaped": None})
    failures = [(r["name"], p) for r in records for p in _problems(r)]
    assert failures == [], f"{len(failures)} problems, first: {failures[:10]}"
    accepted = [r for r in records[: len(cases)] if r["code"] == 0]
    refused = [r for r in records[: len(cases)] if r["code"] == 1]
    # the mutants reach both sides: some are read (data bytes), most are refused with a cause
    assert accepted and refused
    assert all(json.loads(r["stdout"])["file"] for r in refused)
