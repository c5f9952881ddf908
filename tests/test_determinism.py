"""Two clean runs of a small real corpus give byte-identical USD, EXR and statistics files.

Also the helpers the fault, distributed and bad-input tests share: a 3-sentence generated corpus
rendered at 64x64 every 5th frame, a subprocess runner of ``python -m pipeline`` and a tree
comparison of the deliverables.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
CHARACTER = "serpent"
RENDER = {"width": 64, "height": 64, "stride": 5}
# qa/ holds the run's id, time and the append-only database: different by design on every run;
# except qa/takes/, the take pages, which are cached across runs and so must not differ.
RUN_SPECIFIC = ("qa",)
DELIVERABLE_SUFFIXES = (".usda", ".usdc", ".exr", ".csv", ".c3d", ".wav", ".json", ".png")


def small_corpus(tmp: Path, *, n_sentences: int = 3, takes: Path | None = None, **extra) -> Path:
    """A generated corpus of ``n_sentences`` (takes under ``takes`` or ``tmp/sample``), one character."""
    from pipeline.synthetic import corpus as sample_corpus

    sample = takes or (tmp / "sample")
    generated = sample_corpus.generate_corpus(sample, n_sentences=n_sentences)
    doc = yaml.safe_load(generated.read_text())
    for take in doc["takes"]:
        take["c3d"] = str((generated.parent / take["c3d"]).resolve())
        take["wav"] = str((generated.parent / take["wav"]).resolve())
    doc["characters"] = [CHARACTER]
    doc["output"] = {"dir": "out"}
    doc["stage_parameters"] = {"render": dict(RENDER)}
    doc.update(extra)
    tmp.mkdir(parents=True, exist_ok=True)
    path = tmp / "corpus.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def pipeline_cmd(corpus: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "pipeline", "run", "--corpus", str(corpus), "--build",
            str(corpus.parent / "build"), *args]


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def run_cli(corpus: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(pipeline_cmd(corpus, *args), cwd=ROOT, env=env(), capture_output=True,
                          text=True, timeout=timeout)


def tree_digests(out: Path, *, skip: tuple[str, ...] = RUN_SPECIFIC) -> dict[str, str]:
    """sha256 of every file under ``out`` (relative path -> digest), run-specific folders left out."""
    digests = {}
    for path in sorted(out.rglob("*")):
        rel = path.relative_to(out)
        run_specific = rel.parts[0] in skip and rel.parts[:2] != ("qa", "takes")
        if path.is_file() and not run_specific and not rel.name.startswith(".lock"):
            digests[str(rel)] = hashlib.sha256(path.read_bytes()).hexdigest()
    return digests


def leftovers(*roots: Path) -> list[str]:
    """Partial or orphaned files: ``*.part``, ``*.tmp-*``, ``*.old-*``, and non-empty temp folders."""
    found = []
    for root in roots:
        if not root.exists():
            continue
        for path in root.rglob("*"):
            name = path.name
            if name.endswith(".part") or ".tmp-" in name or ".old-" in name:
                found.append(str(path))
    return found


def kinds(digests: dict[str, str]) -> set[str]:
    return {Path(p).suffix for p in digests}


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("determinism")
    takes = base / "takes"
    a = small_corpus(base / "a", takes=takes)
    b = small_corpus(base / "b", takes=takes)
    for corpus, scheduler in ((a, "sync"), (b, "local")):
        proc = run_cli(corpus, "--scheduler", scheduler, "--workers", "2")
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return {"a": a.parent / "out", "b": b.parent / "out"}


@pytest.mark.slow
def test_two_clean_runs_are_byte_identical(two_runs: dict[str, Path]) -> None:
    a, b = tree_digests(two_runs["a"]), tree_digests(two_runs["b"])
    assert {".usda", ".usdc", ".exr", ".csv", ".html"} <= kinds(a)
    assert sorted(a) == sorted(b)
    different = [p for p in a if a[p] != b[p]]
    assert different == []


@pytest.mark.slow
def test_runs_leave_no_temporaries(two_runs: dict[str, Path]) -> None:
    for out in two_runs.values():
        assert leftovers(out, out.parent / "build" / "artifacts") == []
