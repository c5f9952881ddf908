"""Bad inputs in a real corpus: each fails its own take (or character) with an error naming the
file and the cause, in the run summary and the event log; the other takes complete; the outputs
of the earlier good run are left untouched. Manifest typos stop the run before anything runs.

One good run of a 10-take corpus (one sentence per take, two characters, renders left out), then
one run with nine takes and one character broken in different ways.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import wave
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.engine.manifests import PROJECT_ROOT
from tests.test_determinism import run_cli

STAGES = "usd_index,stats,qa"
CHARS = PROJECT_ROOT / "manifests" / "characters"


def take_file(corpus: Path, take: str, kind: str) -> Path:
    return corpus.parent / "sample" / "takes" / f"{take}.{kind}"


def write_c3d(path: Path, markers: np.ndarray, labels: list[str]) -> None:
    from pipeline.formats import c3d as c3d_io
    from pipeline.synthetic.corpus import RATE

    c3d_io.write_c3d(path, markers, labels, RATE)


def truth_markers(corpus: Path, take: str) -> tuple[np.ndarray, list[str]]:
    from pipeline.formats.artifacts import load_npz

    arrays, meta = load_npz(take_file(corpus, take, "truth.npz"))
    return arrays["clean_markers"], list(meta["labels"])


def write_wav(path: Path, pcm: np.ndarray, rate: int = 16000) -> None:
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(pcm.astype("<i2").tobytes())


def break_inputs(corpus: Path) -> dict[str, tuple[str, str]]:
    """Break takes T002..T010 and one character; returns item -> (file name, words of the cause)."""
    expected: dict[str, tuple[str, str]] = {}

    def c3d(take: str) -> Path:
        return take_file(corpus, take, "c3d")

    def wav(take: str) -> Path:
        return take_file(corpus, take, "wav")

    data = c3d("T002").read_bytes()                                   # truncated C3D
    c3d("T002").write_bytes(data[: len(data) // 3])
    expected["ingest/T002"] = ("T002.c3d", "truncated")
    c3d("T003").write_bytes(b"\x02P" + bytes(range(256)) * 40)       # corrupt C3D
    expected["ingest/T003"] = ("T003.c3d", "not a C3D file")
    c3d("T004").write_bytes(b"")                                      # empty C3D
    expected["ingest/T004"] = ("T004.c3d", "empty")
    markers, labels = truth_markers(corpus, "T005")                   # wrong marker set
    write_c3d(c3d("T005"), markers, [f"M{i:02d}" for i in range(len(labels))])
    expected["ingest/T005"] = ("T005.c3d", "missing markers")
    markers, labels = truth_markers(corpus, "T006")                   # every marker missing
    write_c3d(c3d("T006"), np.full_like(markers, np.nan), labels)
    expected["ingest/T006"] = ("T006.c3d", "every marker is missing")
    wav("T007").unlink()                                              # missing WAV
    expected["ingest/T007"] = ("T007.wav", "not found")
    wav("T008").write_bytes(b"RIFF\x00\x00\x00\x00WAVEjunkjunkjunk")   # unreadable WAV
    expected["ingest/T008"] = ("T008.wav", "not a readable audio file")
    write_wav(wav("T009"), np.zeros(16000 * 4))                       # silent WAV
    expected["align/T009"] = ("T009.wav", "silent")
    data = wav("T010").read_bytes()                                   # truncated WAV (header says more)
    wav("T010").write_bytes(data[: 44 + (len(data) - 44) // 5])
    expected["ingest/T010"] = ("T010.wav", "truncated")
    # a character whose feature points are off the surface
    doc = yaml.safe_load((CHARS / "tortoise.yaml").read_text())
    first = sorted(doc["feature_points"])[0]
    doc["feature_points"][first] = [1.0e4, 1.0e4, 1.0e4]
    doc["mesh"] = str((CHARS / doc["mesh"]).resolve())
    (corpus.parent / "tortoise.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    expected["rig/tortoise"] = ("tortoise.yaml", "off the mesh surface")
    return expected


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict:
    from pipeline.synthetic import corpus as sample_corpus

    tmp = tmp_path_factory.mktemp("bad")
    generated = sample_corpus.generate_corpus(tmp / "sample", n_sentences=10, sentences_per_take=1)
    doc = yaml.safe_load(generated.read_text())
    for take in doc["takes"]:
        take["c3d"] = f"sample/{take['c3d']}"
        take["wav"] = f"sample/{take['wav']}"
    doc["characters"] = ["serpent", "tortoise.yaml"]
    doc["output"] = {"dir": "out"}
    corpus = tmp / "corpus.yaml"
    corpus.write_text(yaml.safe_dump(doc, sort_keys=False))
    shutil.copy(CHARS / "tortoise.yaml", tmp / "tortoise.yaml")
    doc_t = yaml.safe_load((tmp / "tortoise.yaml").read_text())
    doc_t["mesh"] = str((CHARS / doc_t["mesh"]).resolve())
    (tmp / "tortoise.yaml").write_text(yaml.safe_dump(doc_t, sort_keys=False))

    good = run_cli(corpus, "--scheduler", "sync", "--stage", STAGES, timeout=900)
    assert good.returncode == 0, good.stdout + good.stderr
    before = {str(p): hashlib.sha256(p.read_bytes()).hexdigest()
              for p in sorted((tmp / "out").rglob("*")) if p.is_file() and "qa" not in p.parts and p.name != ".lock"}
    expected = break_inputs(corpus)
    bad = run_cli(corpus, "--scheduler", "sync", "--stage", STAGES, timeout=900)
    lines = (tmp / "build" / "runs" / "latest" / "events.jsonl").read_text().splitlines()
    final = {e["item"]: e for e in map(json.loads, lines)
             if e["event"] in ("ok", "cached", "failed", "upstream-failed")}
    return {"tmp": tmp, "corpus": corpus, "bad": bad, "final": final, "expected": expected, "before": before}


@pytest.mark.slow
def test_each_bad_input_fails_its_item_naming_file_and_cause(runs: dict) -> None:
    assert runs["bad"].returncode == 2, runs["bad"].stdout + runs["bad"].stderr
    problems = []
    for item, (name, words) in runs["expected"].items():
        event = runs["final"].get(item, {})
        if event.get("event") != "failed":
            problems.append(f"{item}: {event.get('event')} (expected failed)")
            continue
        if not (event.get("file") or "").endswith(name):
            problems.append(f"{item}: file {event.get('file')!r} does not name {name}")
        if words.lower() not in (event.get("message") or "").lower() or not event.get("message"):
            problems.append(f"{item}: message {event.get('message')!r} lacks {words!r}")
        if f"{item}: " not in runs["bad"].stdout:
            problems.append(f"{item}: not in the run summary")
    assert problems == [], "\n".join(problems)


@pytest.mark.slow
def test_good_take_and_character_complete(runs: dict) -> None:
    final = runs["final"]
    assert final["stats/serpent/S0001"]["event"] in ("ok", "cached")
    assert final["usd_index/serpent"]["event"] == "ok"          # the index of the sentences that remain
    assert final["qa/corpus"]["event"] == "ok"
    assert all(e["event"] == "upstream-failed" for i, e in final.items() if i.startswith("retarget/tortoise/"))


@pytest.mark.slow
def test_outputs_of_the_earlier_run_are_untouched(runs: dict) -> None:
    after = {p: hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in runs["before"] if Path(p).is_file()}
    index = str(runs["tmp"] / "out" / "serpent" / "usd" / "index.usda")
    changed = [p for p in runs["before"] if p != index and after.get(p) != runs["before"][p]]
    assert changed == []


def test_manifest_typo_names_file_and_key(tmp_path: Path) -> None:
    from tests.test_determinism import small_corpus

    corpus = small_corpus(tmp_path, n_sentences=1)
    doc = yaml.safe_load(corpus.read_text())
    doc["takes"][0]["wavv"] = doc["takes"][0].pop("wav")
    corpus.write_text(yaml.safe_dump(doc, sort_keys=False))
    proc = run_cli(corpus, "--scheduler", "sync", timeout=120)
    assert proc.returncode == 1
    assert str(corpus) in proc.stderr and "takes[0]" in proc.stderr, proc.stderr


def test_missing_take_file_in_manifest_fails_that_take(tmp_path: Path) -> None:
    from tests.test_determinism import small_corpus

    corpus = small_corpus(tmp_path, n_sentences=1)
    doc = yaml.safe_load(corpus.read_text())
    doc["takes"][0]["c3d"] = str(tmp_path / "no-such-take.c3d")
    corpus.write_text(yaml.safe_dump(doc, sort_keys=False))
    proc = run_cli(corpus, "--scheduler", "sync", "--stage", "ingest", timeout=120)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "no-such-take.c3d" in proc.stdout and "not found" in proc.stdout


def test_unknown_character_name_is_a_manifest_error(tmp_path: Path) -> None:
    from tests.test_determinism import small_corpus

    corpus = small_corpus(tmp_path, n_sentences=1, characters=["serpnet"])
    proc = run_cli(corpus, "--scheduler", "sync", timeout=120)
    assert proc.returncode == 1
    assert "characters[0]" in proc.stderr and "serpnet" in proc.stderr, proc.stderr
