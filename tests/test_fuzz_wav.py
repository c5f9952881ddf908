"""WAV fuzz (issue 17): a few hundred seeded mutants of a sample take's WAV through the commands.

Mutants of the sample's PCM WAV and of a float copy of it: header fields (format tag, channels,
rate, byte rate, block align, bits, RIFF and data sizes) set to edge and random values, truncations,
random bytes in the header or anywhere, chunks claiming huge sizes, and float samples set to NaN,
infinity, 1e30 or integer scale. Every mutant goes through ``python -m pipeline inspect`` (the WAV
reader's command path), and a seeded few, accepted and refused, through ``python -m pipeline align``
with the sample's C3D.

All of it runs in one child process under ``RLIMIT_AS`` (:data:`MEMORY_LIMIT`) with an alarm per
command (:data:`HANG_S`); the child reports one JSON line per command. Asserted: the child ends on
its own (no signal), no command raised anything but the commands' own error report (no
traceback, no MemoryError), none hung, a refusal is an InputError naming the mutant, and an
accepted WAV's samples are finite (its peak is finite) at a plausible rate.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SEED = 17
N_MUTANTS = 300
N_ALIGN = 6              # accepted mutants aligned (each reads the C3D in a child: ~2 s)
N_ALIGN_REFUSED = 2
MEMORY_LIMIT = 1 << 30   # bytes of address space in the child (a sound take needs ~0.5 GiB)
HANG_S = 30              # a command taking longer is a hang

pytestmark = pytest.mark.slow   # about 40 s on this project's machine


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    out = tmp_path_factory.mktemp("sample")
    subprocess.run([sys.executable, "-m", "pipeline", "sample", str(out), "--sentences", "1"], cwd=ROOT,
                   check=True, capture_output=True, timeout=300)
    return out / "takes" / "T001.c3d", out / "takes" / "T001.wav"


def _chunks(data: bytes) -> dict[bytes, int]:
    """Offset of each chunk's id in a RIFF WAVE file."""
    found: dict[bytes, int] = {}
    pos = 12
    while pos + 8 <= len(data):
        found.setdefault(data[pos:pos + 4], pos)
        pos += 8 + int.from_bytes(data[pos + 4:pos + 8], "little")
    return found


def _float_copy(pcm: bytes) -> bytes:
    """The PCM_16 mono WAV as a 32-bit float WAV (format 3) of the same samples."""
    data_at = _chunks(pcm)[b"data"]
    samples = np.frombuffer(pcm[data_at + 8:], dtype="<i2").astype("<f4") / 32768
    body = samples.tobytes()
    rate = int.from_bytes(pcm[_chunks(pcm)[b"fmt "] + 12:_chunks(pcm)[b"fmt "] + 16], "little")
    fmt = struct.pack("<HHIIHH", 3, 1, rate, rate * 4, 4, 32)
    return (b"RIFF" + struct.pack("<I", 4 + 8 + len(fmt) + 8 + len(body)) + b"WAVE" + b"fmt "
            + struct.pack("<I", len(fmt)) + fmt + b"data" + struct.pack("<I", len(body)) + body)


_EDGES = {   # fmt chunk field: (offset from the chunk id, struct format, values to try)
    "format": (8, "<H", [0, 1, 2, 3, 6, 7, 0x55, 0xFFFE, 0xFFFF]),
    "channels": (10, "<H", [0, 1, 2, 3, 64, 65, 255, 0xFFFF]),
    "rate": (12, "<I", [0, 1, 100, 7999, 8000, 44100, 384000, 384001, 2**31 - 1, 2**32 - 1]),
    "byte_rate": (16, "<I", [0, 1, 2**32 - 1]),
    "block_align": (20, "<H", [0, 1, 3, 0xFFFF]),
    "bits": (22, "<H", [0, 1, 7, 8, 12, 16, 24, 32, 64, 0xFFFF]),
}


def mutate(base: bytes, rng: np.random.Generator, *, is_float: bool) -> tuple[str, bytes]:
    """One mutant of ``base`` and what was done to it."""
    data = bytearray(base)
    chunks = _chunks(base)
    fmt_at, data_at = chunks[b"fmt "], chunks[b"data"]
    kind = rng.integers(0, 7 if is_float else 6)
    if kind == 0:                                   # a header field: an edge or a random value
        name = str(rng.choice(sorted(_EDGES)))
        offset, form, values = _EDGES[name]
        size = struct.calcsize(form)
        value = int(rng.choice(values)) if rng.random() < 0.7 else int(rng.integers(0, 2 ** (8 * size)))
        data[fmt_at + offset:fmt_at + offset + size] = struct.pack(form, value)
        return f"{name}={value}", bytes(data)
    if kind == 1:                                   # the data or RIFF size
        which = int(rng.choice([4, data_at + 4]))
        value = int(rng.choice([0, 1, 3, len(base), len(base) * 10, 2**31, 2**32 - 1, int(rng.integers(0, 2**32))]))
        data[which:which + 4] = struct.pack("<I", value)
        return f"size@{which}={value}", bytes(data)
    if kind == 2:                                   # cut short
        cut = int(rng.integers(0, len(base)))
        return f"truncated at {cut}", bytes(data[:cut])
    if kind == 3:                                   # random bytes in the header
        n = int(rng.integers(1, 8))
        for at in rng.integers(0, data_at + 8, n):
            data[at] = int(rng.integers(0, 256))
        return f"{n} header bytes", bytes(data)
    if kind == 4:                                   # random bytes anywhere
        n = int(rng.integers(1, 64))
        for at in rng.integers(0, len(data), n):
            data[at] = int(rng.integers(0, 256))
        return f"{n} bytes anywhere", bytes(data)
    if kind == 5:                                   # an extra chunk claiming a huge size
        size = int(rng.choice([2**31, 2**32 - 1, len(base) * 100]))
        at = int(rng.choice([12, fmt_at + 8 + int.from_bytes(base[fmt_at + 4:fmt_at + 8], "little")]))
        return f"junk chunk size {size} at {at}", bytes(data[:at] + b"junk" + struct.pack("<I", size) + data[at:])
    samples = np.frombuffer(bytes(data[data_at + 8:]), dtype="<f4").copy()   # float garbage
    garbage = float(rng.choice([np.nan, np.inf, -np.inf, 1e30, -1e30, 32767.0, 17.0, 1e-40]))
    where = rng.integers(0, len(samples), int(rng.choice([1, 10, len(samples)])))
    samples[where] = garbage
    return f"float samples={garbage} x{len(where)}", bytes(data[:data_at + 8]) + samples.tobytes()


_CHILD = r"""
import contextlib, io, json, resource, signal, sys, traceback
resource.setrlimit(resource.RLIMIT_AS, (int(sys.argv[1]), int(sys.argv[1])))
hang_s, plan = int(sys.argv[2]), json.load(open(sys.argv[3]))

class Hang(Exception):
    pass

def on_alarm(signum, frame):
    raise Hang()

signal.signal(signal.SIGALRM, on_alarm)
from pipeline.cli.main import main

for step in plan:
    out = io.StringIO()
    signal.alarm(hang_s)
    try:
        with contextlib.redirect_stdout(out):
            code = main(step["argv"])
        signal.alarm(0)
        report = {"code": code, "out": out.getvalue()}
    except Hang:
        report = {"hang": True}
    except BaseException as exc:
        signal.alarm(0)
        report = {"traceback": "".join(traceback.format_exception(exc))[-3000:]}
    print(json.dumps({**step, **report}), flush=True)
"""


def _run_child(plan: list[dict], tmp: Path, timeout: float) -> list[dict]:
    plan_file = tmp / "plan.json"
    plan_file.write_text(json.dumps(plan))
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(MEMORY_LIMIT), str(HANG_S), str(plan_file)], cwd=ROOT,
        capture_output=True, text=True, timeout=timeout, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    lines = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert proc.returncode == 0, (f"the child ended with {proc.returncode} (a negative code is a signal) after "
                                  f"{len(lines)} of {len(plan)} commands; next: {plan[len(lines)]}\n"
                                  f"{proc.stderr[-3000:]}")
    assert len(lines) == len(plan)
    return lines


def _check(report: dict) -> str:
    """``"accepted"`` or ``"refused"``; fails on a traceback, a hang or an error that names nothing."""
    what = f"{report['argv'][0]} of mutant {report['mutant']} ({report['how']})"
    assert "hang" not in report, f"{what} hung"
    assert "traceback" not in report, f"{what} raised:\n{report.get('traceback')}"
    doc = json.loads(report["out"])
    wav = report["argv"][-2]
    if "error" in doc:
        assert report["code"] == 1, what
        assert doc.get("type", "InputError") == "InputError", f"{what}: {doc}"
        assert doc["file"] in (wav, report["argv"][1]), f"{what}: the error names {doc['file']}"
        assert len(doc["error"]) < 2000, f"{what}: a {len(doc['error'])}-character message"
        return "refused"
    assert report["code"] == 0, what
    if report["argv"][0] == "inspect":
        assert doc["kind"] == "audio" and np.isfinite(doc["peak"]) and doc["peak"] <= 16, f"{what}: {doc}"
        assert 8000 <= doc["rate"] <= 384000 and doc["frames"] > 0, f"{what}: {doc}"
    else:
        assert np.isfinite(doc["offset_ms"]) and np.isfinite(doc["confidence"]), f"{what}: {doc}"
        assert all(np.isfinite(s["audio_start_s"]) for s in doc["segments"]), f"{what}: {doc}"
    return "accepted"


def test_wav_mutants_through_inspect_and_align(sample: tuple[Path, Path], tmp_path: Path) -> None:
    c3d, wav = sample
    rng = np.random.default_rng(SEED)
    bases = [(wav.read_bytes(), False), (_float_copy(wav.read_bytes()), True)]
    plan = []
    for i in range(N_MUTANTS):
        base, is_float = bases[i % 2]
        how, data = mutate(base, rng, is_float=is_float)
        path = tmp_path / f"m{i:03d}.wav"
        path.write_bytes(data)
        plan.append({"mutant": i, "how": how, "argv": ["inspect", str(path), "--json"]})
    inspected = _run_child(plan, tmp_path, timeout=N_MUTANTS * 2 + 60)
    outcome = {r["mutant"]: _check(r) for r in inspected}
    accepted = [i for i, o in outcome.items() if o == "accepted"]
    refused = [i for i, o in outcome.items() if o == "refused"]
    assert len(accepted) >= 30 and len(refused) >= 100, (len(accepted), len(refused))   # the fuzz bites

    chosen = [*rng.choice(accepted, N_ALIGN, replace=False), *rng.choice(refused, N_ALIGN_REFUSED, replace=False)]
    aligned = _run_child([{"mutant": int(i), "how": plan[i]["how"],
                           "argv": ["align", str(c3d), plan[i]["argv"][1], "--json"]} for i in chosen],
                         tmp_path, timeout=len(chosen) * (HANG_S + 10) + 60)
    results = [_check(r) for r in aligned]
    assert results[N_ALIGN:] == ["refused"] * N_ALIGN_REFUSED   # what inspect refuses, align refuses
