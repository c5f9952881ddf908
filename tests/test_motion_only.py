"""Takes without audio (motion only), through the engine on the sample corpus and the real ARENA take.

The sample corpus's takes, four of them re-declared: T002 without ``wav`` or ``ranges`` (segmented
by its mouth's motion), T003 without ``wav`` but with its true ``ranges``, T001 with a silent WAV
and T004 with a WAV missing on disk, both with ``offset_ms`` and ``ranges`` (accepted with a
finding). They run to the USD index, the QA database and the dashboard for one character, with
the other two takes as they are. The real OptiTrack ARENA take (no audio, its own labels) goes
through ingest, clean and align with ranges.
"""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.engine.manifests import load_corpus
from pipeline.engine.planner import Selection
from pipeline.engine.runner import RunOptions, ensure_sample, run_corpus
from pipeline.errors import ManifestError
from pipeline.formats.artifacts import load_json, load_npz
from pipeline.formats.c3d import read_c3d
from pipeline.formats.wav import write_wav
from tests.test_corpus_run import sample_corpus_in
from tests.test_sync_policy import CHEAP_RENDER

CHARACTER = "serpent"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
ARENA = SHARED / "c3d" / "arena-facial-sing-first-half.c3d"


def _final(build: Path) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for line in (build / "runs" / "latest" / "events.jsonl").read_text().splitlines():
        e = json.loads(line)
        if e["event"] in ("ok", "cached", "failed", "upstream-failed", "held", "upstream-held"):
            out[e["item"]] = e
    return out


def _truth(tmp: Path, take: str) -> dict:
    _, meta = load_npz(tmp / "sample" / "takes" / f"{take}.truth.npz")
    return meta


def _run(corpus: Path, build: Path, stages: list[str]) -> tuple[int, str]:
    out = io.StringIO()
    code = run_corpus(RunOptions(corpus=corpus, build_dir=build, scheduler="sync",
                                 selection=Selection(characters=[CHARACTER], stages=stages)), out=out)
    return code, out.getvalue()


@pytest.fixture(scope="module")
def motion_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("motion_only")
    path = sample_corpus_in(tmp)
    ensure_sample(path, out=io.StringIO())
    doc = yaml.safe_load(path.read_text())
    takes = {t["id"]: t for t in doc["takes"]}
    ranges = {tid: [[round(a, 3), round(b, 3)] for a, b in _truth(tmp, tid)["sentence_bounds"]]
              for tid in ("T001", "T003", "T004")}
    del takes["T002"]["wav"]                                   # motion only, by its mouth's motion
    takes["T003"]["wav"] = None                                # motion only, by its ranges
    takes["T003"]["ranges"] = ranges["T003"]
    write_wav(tmp / "silent.wav", np.zeros(16000 * 3), 16000)
    takes["T001"].update(wav="silent.wav", offset_ms=0.0, ranges=ranges["T001"])
    takes["T004"].update(wav="missing.wav", offset_ms=0.0, ranges=ranges["T004"])
    doc["characters"] = [CHARACTER]
    doc["stage_parameters"] = {"render": CHEAP_RENDER}
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    code, text = _run(path, tmp / "build", ["usd_index", "dashboard"])
    return {"tmp": tmp, "corpus": path, "code": code, "text": text, "final": _final(tmp / "build"),
            "out": tmp / "out"}


def _alignment(run: dict, take: str) -> dict:
    return load_json(run["out"] / "takes" / f"{take}.alignment.json")


def test_motion_only_takes_run_to_the_dashboard(motion_run):
    assert motion_run["code"] == 0, motion_run["text"]
    final = motion_run["final"]
    assert {e["event"] for e in final.values()} <= {"ok"}, {k: e for k, e in final.items() if e["event"] != "ok"}
    for sid in ("S0001", "S0002", "S0003", "S0004", "S0005", "S0006", "S0007"):
        assert final[f"usd/{CHARACTER}/{sid}"]["event"] == "ok"
    assert final["dashboard/corpus"]["event"] == "ok"


def test_a_take_without_wav_or_ranges_is_segmented_by_its_mouth_motion(motion_run):
    record = _alignment(motion_run, "T002")
    assert record["status"] == "cut" and record["motion_only"] is True and record["audio_rate"] == 0
    assert record["method"] == "none" and "motion_only" in record["flags"]
    assert record["details"] == {"audio": "none", "segmentation": "mouth_motion"}
    truth = np.asarray(_truth(motion_run["tmp"], "T002")["sentence_bounds"])
    speech = np.array([[s["speech_start_s"], s["speech_end_s"]] for s in record["segments"]])
    assert [s["sentence"] for s in record["segments"]] == ["S0002", "S0003"]
    assert np.abs(speech - truth).max() < 0.25, (speech, truth)


def test_a_take_without_wav_but_with_ranges_is_cut_at_them(motion_run):
    record = _alignment(motion_run, "T003")
    assert record["motion_only"] and record["details"]["segmentation"] == "ranges"
    truth = np.asarray(_truth(motion_run["tmp"], "T003")["sentence_bounds"])
    speech = np.array([[s["speech_start_s"], s["speech_end_s"]] for s in record["segments"]])
    assert np.allclose(speech, truth, atol=1e-3)


@pytest.mark.parametrize(("take", "flag"), [("T001", "audio_silent"), ("T004", "audio_missing")])
def test_a_silent_or_missing_wav_with_offset_and_ranges_is_accepted_with_a_finding(motion_run, take, flag):
    record = _alignment(motion_run, take)
    assert record["motion_only"] and flag in record["flags"] and record["method"] == "manual"
    flags = load_json(next((motion_run["tmp"] / "build" / "artifacts" / "qa" / "corpus").iterdir())
                      / "flags.json")["findings"]
    sid = record["segments"][0]["sentence"]
    found = {(f["check"], f["severity"]) for f in flags if f["sentence"] == sid}
    assert ("audio_unusable", "warning") in found and ("motion_only", "info") in found


def test_no_clip_wav_and_no_usd_audio_for_a_motion_only_sentence(motion_run):
    from pxr import Usd, UsdMedia

    usd = motion_run["out"] / CHARACTER / "usd" / "sentences"
    for sid, has_audio in (("S0002", False), ("S0004", False), ("S0001", False), ("S0008", True)):
        assert (usd / f"{sid}.wav").is_file() is has_audio, sid
        stage = Usd.Stage.Open(str(usd / f"{sid}.usda"))
        prims = [p for p in stage.Traverse() if p.IsA(UsdMedia.SpatialAudio)]
        assert bool(prims) is has_audio, sid
    align_dirs = list((motion_run["tmp"] / "build" / "artifacts" / "align" / "T002").iterdir())
    assert sorted(p.name for p in align_dirs[0].glob("*.wav")) == []
    assert sorted(p.name for p in align_dirs[0].glob("*.npz")) == ["S0002.npz", "S0003.npz"]
    sentence = load_json(next((motion_run["tmp"] / "build" / "artifacts" / "usd" / CHARACTER / "S0002").iterdir())
                         / "sentence.json")
    assert sentence["motion_only"] is True and sentence["audio_duration_s"] == 0.0


def test_qa_marks_every_motion_only_sentence(motion_run):
    from pipeline.formats import statsdb

    db = motion_run["out"] / "qa" / "stats.sqlite"
    run_id = statsdb.read_runs(db)[-1]["run_id"]
    motion = {f["sentence"] for f in statsdb.read_flags(db, run_id) if f["check_name"] == "motion_only"}
    assert motion == {"S0001", "S0002", "S0003", "S0004", "S0005", "S0006", "S0007"}
    assert all(f["severity"] == "info" for f in statsdb.read_flags(db, run_id) if f["check_name"] == "motion_only")


def test_the_dashboard_marks_motion_only_takes_and_plays_no_audio(motion_run):
    qa = motion_run["out"] / "qa"
    index = (qa / "index.html").read_text()
    rows = {m.group(1): m.group(0) for m in re.finditer(r"<tr[^>]*>.*?>(S\d{4})</a>.*?</tr>", index, re.S)}
    assert "motion only" in rows["S0002"] and "motion only" not in rows["S0008"]
    page = (qa / "takes" / f"{CHARACTER}_S0002.html").read_text()
    assert 'id="motion-only"' in page and "<audio" not in page and "none (motion only)" in page
    silent = (qa / "takes" / f"{CHARACTER}_S0001.html").read_text()
    assert "its WAV is silent" in silent and "<audio" not in silent
    assert "<audio" in (qa / "takes" / f"{CHARACTER}_S0008.html").read_text()


def test_a_missing_wav_without_offset_and_ranges_fails_validation(motion_run, tmp_path):
    doc = yaml.safe_load(motion_run["corpus"].read_text())
    doc["takes"][0].pop("offset_ms")
    for take in doc["takes"]:
        take["c3d"] = str(motion_run["tmp"] / take["c3d"])
    doc.pop("sample")
    doc["takes"][0]["wav"] = "gone.wav"
    path = tmp_path / "corpus.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(ManifestError, match=r"takes\[0\]\.wav.*gone\.wav.*offset_ms and ranges"):
        load_corpus(path)


# --------------------------------------------------------------------------------------------
# the real ARENA take: its own labels, no audio, cut at its ranges


@pytest.mark.skipif(not ARENA.is_file(), reason="shared ARENA take not available")
def test_real_arena_take_without_audio_is_ingested_cleaned_and_aligned(tmp_path):
    labels = list(read_c3d(ARENA).original_labels)
    ranges = [[1.0, 4.5], [5.5, 9.0], [10.0, 14.0]]
    doc = {
        "corpus": "arena",
        "sentences": [{"id": f"A{i}", "text": f"bagian {i}"} for i in range(1, 4)],
        "takes": [{"id": "sing", "c3d": str(ARENA), "sentences": ["A1", "A2", "A3"], "ranges": ranges}],
        "markerset": {"name": "arena-facial", "labels": labels,
                      "head": ["root-1", "root-2", "root-3", "root-4"], "ignore": ["Unlabeled1"]},
        "output": {"dir": "out", "fps": 25},
    }
    path = tmp_path / "corpus.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    out = io.StringIO()
    code = run_corpus(RunOptions(corpus=path, build_dir=tmp_path / "build", scheduler="sync",
                                 selection=Selection(stages=["align"])), out=out)
    assert code == 0, out.getvalue()
    record = load_json(tmp_path / "out" / "takes" / "sing.alignment.json")
    assert record["motion_only"] and record["details"]["audio"] == "none" and record["method"] == "none"
    assert [[s["speech_start_s"], s["speech_end_s"]] for s in record["segments"]] == ranges
    assert [(s["frame_start"], s["frame_end"]) for s in record["segments"]] == [(100, 450), (550, 900), (1000, 1400)]
    clips = next((tmp_path / "build" / "artifacts" / "align" / "sing").iterdir())
    assert not list(clips.glob("*.wav"))
    arrays, meta = load_npz(clips / "A2.npz")
    assert meta["audio_rate"] == 0 and tuple(meta["labels"]) == tuple(labels)
    assert arrays["face"].shape == (round(3.5 * 25), len(labels), 3)
    raw_meta = load_npz(next((tmp_path / "build" / "artifacts" / "ingest" / "sing").iterdir()) / "raw.npz")[1]
    assert raw_meta["audio_rate"] == 0 and raw_meta["wav"] == ""
