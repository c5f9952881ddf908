"""A full output volume (issue 17, defect 5): the run fails cleanly, writes its record, and leaves
no deliverable that looks finished but is not.

The output folder (and in one test the build folder too) is a small tmpfs mounted for the test
(``mount -t tmpfs -o size=...``: root here and in CI; skipped, saying why, where mounting is not
permitted). The corpus is the engine's fixture corpus plus a ``frames`` stage defined in this
module: a render-like item that writes ``frames/<S>.<ffff>.bin`` of random bytes and publishes
them as the folder ``{character}/frames/{sentence}/``, which must be complete or absent.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from pipeline.formats import exr as exr_io
from pipeline.params import StageParams, param
from tests.test_engine import FIXTURE_STAGES, ROOT, make_corpus

__all__ = ["Params", "run_item"]   # this module is the fixture ``frames`` stage


@dataclass(frozen=True)
class Params(StageParams):
    frames: int = param(12, min=1, help="frames per sentence")
    frame_kb: int = param(64, min=1, help="size of one frame")


def run_item(ctx) -> dict:
    """``frames/<S>.<ffff>.bin``: ``frames`` files of ``frame_kb`` random kB (incompressible)."""
    sentence = ctx.partition["sentence"]
    folder = ctx.out_dir / "frames"
    folder.mkdir()
    rng = __import__("numpy").random.default_rng(int(sentence[1:]))
    for f in range(ctx.params.frames):
        (folder / f"{sentence}.{f:04d}.bin").write_bytes(rng.bytes(ctx.params.frame_kb * 1024))
    return {"frames": ctx.params.frames}


FRAMES_STAGE = f"""name: frames
version: 1
implementation: {__name__}
partition: sentence_character
inputs:
  clip: {{stage: ingest}}
outputs: ["frames/*.bin"]
publish:
  "frames/*.bin": "{{character}}/frames/{{sentence}}/"
"""


def stages_with_frames(tmp: Path) -> Path:
    target = tmp / "stages"
    target.mkdir()
    for f in FIXTURE_STAGES.glob("*.yaml"):
        (target / f.name).write_text(f.read_text())
    (target / "frames.yaml").write_text(FRAMES_STAGE)
    return target


@pytest.fixture
def small_volume(tmp_path: Path):
    """Mount a tmpfs of the given size at a new folder; unmounted after the test."""
    mounted: list[Path] = []

    def mount(name: str, size: str) -> Path:
        point = tmp_path / name
        point.mkdir()
        proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(point)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs to fill (needs root or CAP_SYS_ADMIN): {proc.stderr.strip()}")
        mounted.append(point)
        return point

    yield mount
    for point in mounted:
        subprocess.run(["umount", "-l", str(point)], check=False)


def run_cli(corpus: Path, stages: Path, *args: str, build: Path | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "pipeline", "run", "--corpus", str(corpus), "--stages-dir", str(stages),
           "--build", str(build or corpus.parent / "build"), "--scheduler", "sync", *args]
    return subprocess.run(cmd, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True,
                          text=True, timeout=300)


def frame_folders_complete_or_absent(out: Path, expected: int) -> dict[str, int]:
    """Every published frames folder, with its file count; asserts each is complete."""
    found = {}
    for folder in sorted(out.glob("*/frames/*")):
        files = [p for p in folder.iterdir()]
        found[str(folder.relative_to(out))] = len(files)
        assert len(files) == expected, f"{folder} holds {len(files)} of {expected} frames"
    return found


def latest_record(build: Path) -> dict:
    return json.loads((build / "runs" / "latest" / "run.json").read_text())


def test_full_output_volume_fails_items_cleanly_and_keeps_the_record(tmp_path: Path, small_volume) -> None:
    corpus = make_corpus(tmp_path / "c", n_takes=3)
    stages = stages_with_frames(tmp_path)
    out = small_volume("out", "2m")
    # 6 sentences x 2 characters x 12 frames x 64 kB = 9 MB of deliverables for a 2 MB volume
    proc = run_cli(corpus, stages, "--out", str(out))
    text = proc.stdout + proc.stderr
    assert proc.returncode == 2, text
    assert "Traceback" not in text
    record = latest_record(corpus.parent / "build")
    assert record["exit_code"] == 2
    full = [f for f in record["failures"] if "No space left on device" in (f["message"] or "")]
    assert full, record["failures"]
    assert all(f["item"].startswith("frames/") for f in full)
    assert all(str(out) in f["file"] for f in full)          # names the deliverable it could not write
    assert record["rerun_failures"] and "--out" in record["rerun_failures"]
    published = frame_folders_complete_or_absent(out, expected=12)
    assert len(published) < 12                                # some did not fit ...
    assert not (out / ".partial").exists() or not any((out / ".partial").iterdir())   # ... and left nothing
    # the cache holds every item: a run with room publishes everything without making anything again
    shutil.rmtree(out / "alpha", ignore_errors=True)
    roomy = tmp_path / "roomy"
    proc = run_cli(corpus, stages, "--out", str(roomy))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert latest_record(corpus.parent / "build")["counts"]["frames"] == {"cached": 12}
    assert len(frame_folders_complete_or_absent(roomy, expected=12)) == 12


def test_publishing_cached_items_onto_a_full_volume_is_a_failed_item_not_a_traceback(
        tmp_path: Path, small_volume) -> None:
    corpus = make_corpus(tmp_path / "c", n_takes=3)
    stages = stages_with_frames(tmp_path)
    assert run_cli(corpus, stages, "--out", str(tmp_path / "first")).returncode == 0
    out = small_volume("out", "1m")
    proc = run_cli(corpus, stages, "--out", str(out))      # every item cached: publishing in the main process
    text = proc.stdout + proc.stderr
    assert proc.returncode == 2, text
    assert "Traceback" not in text
    record = latest_record(corpus.parent / "build")
    assert record["exit_code"] == 2 and record["command"]
    assert {f["item"].split("/")[0] for f in record["failures"]} == {"frames"}
    assert all(f["type"] == "StageError" and "No space left" in f["message"] for f in record["failures"])
    assert os.readlink(corpus.parent / "build" / "runs" / "latest") == record["run_id"]
    frame_folders_complete_or_absent(out, expected=12)
    summary = (corpus.parent / "build" / "runs" / "latest" / "summary.txt").read_text()
    assert "rerun only the failures" in summary


def test_full_build_volume_ends_the_run_cleanly(tmp_path: Path, small_volume) -> None:
    """The cache's volume fills while items are made: failed items or a clean engine error."""
    corpus = make_corpus(tmp_path / "c", n_takes=3)
    stages = stages_with_frames(tmp_path)
    build = small_volume("build", "1m")
    proc = run_cli(corpus, stages, "--out", str(tmp_path / "out"), build=build)
    text = proc.stdout + proc.stderr
    assert proc.returncode in (1, 2), text
    assert "Traceback" not in text
    assert "No space left on device" in text
    record_path = build / "runs" / "latest" / "run.json"
    if record_path.exists():
        assert json.loads(record_path.read_text())["exit_code"] == proc.returncode
    else:
        assert "the run record could not be written" in text
    frame_folders_complete_or_absent(tmp_path / "out", expected=12)
    assert not list((build / "artifacts" / ".tmp").glob("*")) if (build / "artifacts" / ".tmp").exists() else True


def test_an_exr_write_onto_a_full_volume_is_an_oserror_naming_the_file(tmp_path: Path, small_volume) -> None:
    """OpenEXR reports a full disk as a RuntimeError: the format module gives the engine an
    OSError (ENOSPC, the file) it turns into a failed item, not a "GL rendering failed"."""
    volume = small_volume("exr", "256k")
    rng = np.random.default_rng(0)
    channels = {c: rng.random((256, 256), dtype=np.float32) for c in "RGBA"}    # ~1 MiB, incompressible
    target = volume / "frame.0000.exr"
    with pytest.raises(OSError) as info:
        exr_io.write_exr(target, channels, compression="NONE")
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(target)
    assert not target.exists() and not list(volume.iterdir())   # no half-written frame left
