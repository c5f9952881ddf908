"""What follows from an uncertain sync (issue 14): ``on_uncertain_sync: flag | fail | manual``.

The flag is forced with a high ``sync_threshold`` (0.99995) on takes whose offset is otherwise
found: a synthetic take of tests/test_align.py through the align stage's ``run_item``, and the
sample corpus's takes through real engine runs (a corpus of two takes, one with a manual offset,
which is never uncertain): ``fail`` fails the one take naming its WAV while the other completes;
``manual`` holds it (not a failure: status held, its dependents upstream-held, exit code 3, listed
in the run summary, run.json and the dashboard with the candidate offsets) until the manifest gives
``offset_ms`` (the rerun of a held take goes through ``python -m pipeline run``: exit code 3 in a shell),
and then it proceeds; ``flag`` cuts its clips and QA reports ``sync_uncertain``.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.dashboard import index as dashboard_index
from pipeline.dashboard import take_page
from pipeline.engine.executor import HELD_AGAIN, blocked_status, upstream_failure
from pipeline.engine.planner import Selection
from pipeline.engine.runner import RunOptions, ensure_sample, run_corpus
from pipeline.errors import InputError, WaitingForInput
from pipeline.formats.artifacts import load_json, load_npz
from pipeline.mocap import alignment as al
from pipeline.mocap import sync_policy
from pipeline.qa import checks as qa_checks
from stages import align as align_stage
from tests.test_align import _ctx, _write_inputs, synth_take
from tests.test_corpus_run import sample_corpus_in

ROOT = Path(__file__).resolve().parents[1]

FORCED = {"sync_threshold": 0.99995}      # every data-correlation offset is uncertain


# --------------------------------------------------------------------------------------------
# the policy, pure


def _alignment(*, flags=("sync_uncertain",), details=None, offset_ms=120.0, confidence=0.3) -> al.Alignment:
    return al.Alignment(offset_ms=offset_ms, drift_ppm=0.0, confidence=confidence, method="xcorr",
                        segments=(), flags=tuple(flags), details=details or {})


def test_every_policy_has_an_action_and_the_flag_names_agree():
    assert set(sync_policy.ACTIONS) == al.ON_UNCERTAIN_SYNC
    assert qa_checks.SYNC_UNCERTAIN == dashboard_index.SYNC_UNCERTAIN == al.SYNC_UNCERTAIN
    assert take_page._SYNC_UNCERTAIN == al.SYNC_UNCERTAIN


@pytest.mark.parametrize(("policy", "action"), [("flag", "cut"), ("fail", "fail"), ("manual", "hold")])
def test_an_uncertain_take_goes_where_the_policy_says_and_a_certain_one_is_cut(policy, action):
    p = al.AlignParams(on_uncertain_sync=policy)
    assert sync_policy.sync_verdict(_alignment(), p).action == action
    certain = sync_policy.sync_verdict(_alignment(flags=("audio_short:S1",), confidence=0.9), p)
    assert certain.action == "cut" and not certain.uncertain


def test_the_candidates_and_threshold_come_from_the_estimator_s_details_when_it_gives_them():
    details = {"sync": {"confidence": 0.41, "threshold": 0.62, "candidates": [
        {"offset_ms": 118.0, "score": 0.41}, {"offset_ms": -880.5, "score": 0.39}, {"score": 0.2},
        "junk", {"offset_ms": 35.0}]}}
    v = sync_policy.sync_verdict(_alignment(details=details), al.AlignParams(on_uncertain_sync="fail"))
    assert (v.confidence, v.threshold) == (0.41, 0.62)
    assert [(c.offset_ms, c.score) for c in v.candidates] == [(118.0, 0.41), (-880.5, 0.39), (35.0, None)]
    text = v.reason()
    for part in ("0.410 is below the threshold 0.62", "+118.0 ms (score 0.41)", "-880.5 ms (score 0.39)",
                 "+35.0 ms", "offset_ms", "positive when the audio starts later", "on_uncertain_sync: flag"):
        assert part in text, part
    # Without them: the estimate alone, the parameter's threshold.
    bare = sync_policy.sync_verdict(_alignment(), al.AlignParams(sync_threshold=0.7))
    assert bare.threshold == 0.7 and [(c.offset_ms, c.score) for c in bare.candidates] == [(120.0, 0.3)]
    assert "estimate +120.0 ms (no runner-up candidates recorded)" in bare.explain()


def test_a_held_upstream_holds_its_dependents_and_a_failed_one_fails_them():
    inputs = {"clip": {"item": "align/T1"}, "rig": {"item": "rig/c"}}
    for statuses, expected in [({"align/T1": "held", "rig/c": "ok"}, "upstream-held"),
                               ({"align/T1": "upstream-held", "rig/c": "ok"}, "upstream-held"),
                               ({"align/T1": "held", "rig/c": "failed"}, "upstream-failed"),
                               ({"align/T1": "failed", "rig/c": "ok"}, "upstream-failed")]:
        blocking = upstream_failure(inputs, statuses.get)
        assert blocked_status(blocking, statuses.get) == expected, statuses
    # A corpus item runs on what succeeded: a held take does not stop the QA of the others.
    corpus_input = {"stats": {"items": ["stats/a", "stats/b"]}}
    assert upstream_failure(corpus_input, {"stats/a": "upstream-held", "stats/b": "ok"}.get) == []


# --------------------------------------------------------------------------------------------
# the align stage's run_item


@pytest.fixture(scope="module")
def take() -> dict:
    return synth_take(n_sentences=2, offset_ms=-120.0, seed=11)


def _run(tmp_path: Path, take: dict, **params):
    inputs = _write_inputs(tmp_path, take)
    ctx = _ctx(tmp_path, inputs, sentences=["S0001", "S0002"], params={**FORCED, **params})
    return ctx


def test_flag_cuts_the_clips_and_the_record_carries_the_flag(tmp_path, take):
    ctx = _run(tmp_path, take, on_uncertain_sync="flag")
    summary = align_stage.run_item(ctx)
    record = load_json(ctx.out_dir / "alignment.json")
    assert al.SYNC_UNCERTAIN in summary["flags"] and al.SYNC_UNCERTAIN in record["flags"]
    assert record["status"] == "cut" and record["sync_uncertain"] is True
    assert record["sync_threshold"] == 0.99995 and record["on_uncertain_sync"] == "flag"
    assert abs(record["offset_ms"] + 120.0) < 5.0                     # the estimate, still used
    assert sorted(p.name for p in ctx.out_dir.glob("*.npz")) == ["S0001.npz", "S0002.npz"]


def test_the_default_threshold_does_not_flag_a_clear_take(tmp_path, take):
    inputs = _write_inputs(tmp_path, take)
    ctx = _ctx(tmp_path, inputs, sentences=["S0001", "S0002"], params={"on_uncertain_sync": "fail"})
    align_stage.run_item(ctx)
    record = load_json(ctx.out_dir / "alignment.json")
    assert record["sync_uncertain"] is False and al.SYNC_UNCERTAIN not in record["flags"]


def test_fail_names_the_wav_the_confidence_the_threshold_the_candidates_and_what_to_do(tmp_path, take):
    ctx = _run(tmp_path, take, on_uncertain_sync="fail")
    with pytest.raises(InputError) as caught:
        align_stage.run_item(ctx)
    err = caught.value
    assert err.file == "/data/T001.wav" and err.take == "T001"
    text = str(err)
    assert text.startswith("take T001: /data/T001.wav: the audio offset is uncertain: sync confidence")
    assert "below the threshold 0.99995" in text and "estimate -1" in text
    assert "offset_ms in this take's entry of the corpus manifest" in text
    assert not list(ctx.out_dir.glob("*.npz"))


def test_manual_holds_the_take_then_a_manual_offset_wins(tmp_path, take):
    ctx = _run(tmp_path, take, on_uncertain_sync="manual")
    with pytest.raises(WaitingForInput) as caught:
        align_stage.run_item(ctx)
    err = caught.value
    assert not isinstance(err, InputError)                   # not a bad input: a person decides
    assert err.file == "/data/T001.wav" and err.needs == "take.offset_ms"
    assert "waits for a manual audio offset" in str(err) and "proceeds on the next run" in str(err)
    record = load_json(ctx.out_dir / "alignment.json")
    assert record["status"] == "held" and not list(ctx.out_dir.glob("*.npz"))
    waiting = record["waiting"]
    assert waiting == err.details and waiting["threshold"] == 0.99995 and waiting["needs"] == "offset_ms"
    assert waiting["sentences"] == ["S0001", "S0002"] and waiting["wav"] == "/data/T001.wav"
    assert abs(waiting["candidates"][0]["offset_ms"] + 120.0) < 5.0
    assert err.to_dict()["details"] == waiting
    # The person gives the offset: the take is aligned with it, never uncertain.
    given = _ctx(tmp_path / "given", _write_inputs(tmp_path / "given", take), sentences=["S0001", "S0002"],
                 offset_ms=-118.0, params={**FORCED, "on_uncertain_sync": "manual"})
    summary = align_stage.run_item(given)
    assert summary["method"] == "manual" and summary["offset_ms"] == -118.0
    assert al.SYNC_UNCERTAIN not in summary["flags"] and summary["sentences"] == 2
    record = load_json(given.out_dir / "alignment.json")
    assert record["status"] == "cut" and record["sync_uncertain"] is False


# --------------------------------------------------------------------------------------------
# through the engine: a corpus of two takes on one character


CHARACTER = "serpent"
CHEAP_RENDER = {"width": 48, "height": 48, "stride": 25}


def _events(build: Path) -> list[dict]:
    return [json.loads(line) for line in (build / "runs" / "latest" / "events.jsonl").read_text().splitlines()]


def _final(build: Path) -> dict[str, dict]:
    """Each item's last outcome in the latest run."""
    out = {}
    for e in _events(build):
        if e["event"] not in ("planned", "running"):
            out[e["item"]] = e
    return out


class _Corpus:
    """The sample corpus cut to T001 (S0001) and T004 (S0007); T004 has its true offset."""

    def __init__(self, tmp: Path) -> None:
        self.tmp, self.build = tmp, tmp / "build"
        self.path = sample_corpus_in(tmp)
        ensure_sample(self.path, out=io.StringIO())      # the takes and their truth, generated
        self.doc = yaml.safe_load(self.path.read_text())
        self.doc["takes"] = [t for t in self.doc["takes"] if t["id"] in ("T001", "T004")]
        self.doc["sentences"] = [s for s in self.doc["sentences"] if s["id"] in ("S0001", "S0007")]
        self.doc["characters"] = [CHARACTER]

    def truth(self, take: str) -> float:
        _, meta = load_npz(self.tmp / "sample" / "takes" / f"{take}.truth.npz")
        return float(meta["offset_ms"])

    def run(self, policy: str, *, offsets: dict[str, float], cli: bool = False) -> tuple[int, str]:
        """Run the corpus to the dashboard, through ``run_corpus`` or (``cli``) ``python -m pipeline run``."""
        for t in self.doc["takes"]:
            t.pop("offset_ms", None)
            if t["id"] in offsets:
                t["offset_ms"] = offsets[t["id"]]
        self.doc["stage_parameters"] = {"align": {**FORCED, "on_uncertain_sync": policy},
                                        "render": CHEAP_RENDER}
        self.path.write_text(yaml.safe_dump(self.doc, sort_keys=False))
        if cli:
            proc = subprocess.run([sys.executable, "-m", "pipeline", "run", "--corpus", str(self.path),
                                   "--build", str(self.build), "--scheduler", "sync", "--stage", "dashboard"],
                                  cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                                  capture_output=True, text=True, timeout=600, check=False)
            return proc.returncode, proc.stdout + proc.stderr
        out = io.StringIO()
        code = run_corpus(RunOptions(corpus=self.path, build_dir=self.build, scheduler="sync",
                                     selection=Selection(stages=["dashboard"])), out=out)
        return code, out.getvalue()


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> _Corpus:
    return _Corpus(tmp_path_factory.mktemp("sync_policy"))


@pytest.fixture(scope="module")
def failed_run(corpus: _Corpus) -> dict:
    code, text = corpus.run("fail", offsets={"T004": corpus.truth("T004")})
    return {"code": code, "text": text, "final": _final(corpus.build)}


def test_fail_fails_the_take_naming_its_wav_and_the_others_complete(corpus, failed_run):
    final = failed_run["final"]
    assert failed_run["code"] == 2, failed_run["text"]
    bad = final["align/T001"]
    assert bad["event"] == "failed" and bad["error_type"] == "InputError"
    assert bad["file"].endswith("sample/takes/T001.wav") and "T001.wav" in bad["message"]
    assert "below the threshold 0.99995" in bad["message"] and "offset_ms" in bad["message"]
    assert final["retarget/serpent/S0001"]["event"] == "upstream-failed"
    for item in ("align/T004", "stats/serpent/S0007", "take_page/serpent/S0007", "qa/corpus", "dashboard/corpus"):
        assert final[item]["event"] in ("ok", "cached"), (item, final[item])
    assert "align/T001: InputError: take T001:" in failed_run["text"]
    assert "rerun only the failures" in failed_run["text"]


@pytest.fixture(scope="module")
def held_runs(corpus: _Corpus, failed_run: dict) -> dict:
    first = corpus.run("manual", offsets={"T004": corpus.truth("T004")})
    final_first = _final(corpus.build)
    run_json = json.loads((corpus.build / "runs" / "latest" / "run.json").read_text())
    index = (corpus.tmp / "out" / "qa" / "index.html").read_text()
    published = load_json(corpus.tmp / "out" / "takes" / "T001.alignment.json")
    again = corpus.run("manual", offsets={"T004": corpus.truth("T004")}, cli=True)   # the exit code a shell sees
    planned = {e["item"]: e["reason"] for e in _events(corpus.build) if e["event"] == "planned"}
    return {"first": first, "final": final_first, "run_json": run_json, "index": index,
            "published": published, "again": again, "final_again": _final(corpus.build),
            "planned_again": planned}


def test_manual_holds_the_take_without_a_failure(held_runs):
    code, text = held_runs["first"]
    final = held_runs["final"]
    assert code == 3, text
    assert final["align/T001"]["event"] == "held" and final["align/T001"]["needs"] == "take.offset_ms"
    assert final["align/T001"]["file"].endswith("T001.wav")
    for item in ("retarget/serpent/S0001", "stats/serpent/S0001", "take_page/serpent/S0001"):
        assert final[item]["event"] == "upstream-held", (item, final[item])
    assert not [e for e in final.values() if e["event"] in ("failed", "upstream-failed")]
    for item in ("stats/serpent/S0007", "qa/corpus", "dashboard/corpus"):
        assert final[item]["event"] in ("ok", "cached")
    # The summary says it waits, with the estimate and candidates, and offers no failure rerun.
    assert "1 item(s) held, waiting for a person (not failures)" in text
    assert "align/T001: take T001:" in text and "waits for a manual audio offset" in text
    assert "estimate" in text and "rerun only the failures" not in text
    (held,) = held_runs["run_json"]["held"]
    assert held_runs["run_json"]["exit_code"] == 3 and held_runs["run_json"]["failures"] == []
    assert held["item"] == "align/T001" and held["take"] == "T001" and held["details"]["candidates"]
    # The published alignment.json says what the take waits for.
    assert held_runs["published"]["status"] == "held"
    assert held_runs["published"]["waiting"]["needs"] == "offset_ms"


def test_the_dashboard_lists_the_waiting_take_with_its_candidates(held_runs):
    index = held_runs["index"]
    assert '<section id="waiting">' in index and '<span id="n-waiting">1</span>' in index
    section = index.split('<section id="waiting">')[1].split("</section>")[0]
    first = held_runs["run_json"]["held"][0]["details"]["candidates"][0]["offset_ms"]
    assert "<b>T001</b>" in section and "T001.wav" in section and "S0001" in section
    assert f'<span class="candidate">{first:+.1f}</span>' in section


def test_a_held_take_stays_held_without_running_again(held_runs):
    code, text = held_runs["again"]
    assert code == 3, text
    assert held_runs["final_again"]["align/T001"]["event"] == "held"
    assert held_runs["final_again"]["align/T001"]["reason"] == HELD_AGAIN
    assert held_runs["planned_again"]["align/T001"] == "held last time (waits for a manual input)"


def test_the_held_take_proceeds_once_the_manifest_gives_offset_ms(corpus, held_runs):
    truth = corpus.truth("T001")
    code, text = corpus.run("manual", offsets={"T001": truth, "T004": corpus.truth("T004")})
    assert code == 0, text
    final = _final(corpus.build)
    assert final["align/T001"]["event"] == "ok"
    assert final["align/T004"]["event"] == "cached"               # its key did not change
    for item in ("retarget/serpent/S0001", "stats/serpent/S0001", "take_page/serpent/S0001"):
        assert final[item]["event"] == "ok", (item, final[item])
    record = load_json(corpus.tmp / "out" / "takes" / "T001.alignment.json")
    assert record["status"] == "cut" and record["method"] == "manual" and record["offset_ms"] == truth
    index = (corpus.tmp / "out" / "qa" / "index.html").read_text()
    assert '<section id="waiting">' not in index and '<span id="n-waiting">0</span>' in index


def test_flag_cuts_the_clips_and_qa_reports_sync_uncertain(corpus, held_runs):
    code, text = corpus.run("flag", offsets={"T004": corpus.truth("T004")})
    assert code == 0, text
    final = _final(corpus.build)
    assert final["align/T001"]["event"] == "ok" and final["stats/serpent/S0001"]["event"] == "ok"
    findings = load_json(corpus.tmp / "out" / "qa" / "flags.json")["findings"]
    uncertain = [f for f in findings if f["check"] == "sync_uncertain"]
    assert [(f["sentence"], f["character"]) for f in uncertain] == [("S0001", CHARACTER)]
    assert uncertain[0]["limit"] == 0.99995 and "threshold 0.99995" in uncertain[0]["message"]
    index = (corpus.tmp / "out" / "qa" / "index.html").read_text()
    assert index.count('class="sync-uncertain"') == 1
    page = (corpus.tmp / "out" / "qa" / "takes" / f"{CHARACTER}_S0001.html").read_text()
    assert 'id="sync-uncertain"' in page


def test_the_align_command_says_what_a_corpus_run_would_do(corpus):
    from pipeline.cli.align import align_files, format_alignment

    takes = corpus.tmp / "sample" / "takes"
    result = align_files(takes / "T001.c3d", takes / "T001.wav", {**FORCED, "on_uncertain_sync": "manual"},
                         sentences=["S0001"])
    assert result["sync_uncertain"] is True and result["sync_threshold"] == 0.99995
    assert result["sync_verdict"]["action"] == "hold" and result["sync_verdict"]["candidates"]
    text = format_alignment(result)
    assert "in a corpus run (on_uncertain_sync: manual) this take would be held" in text
    clear = align_files(takes / "T001.c3d", takes / "T001.wav", sentences=["S0001"])
    assert clear["sync_uncertain"] is False and "sync_verdict" not in clear
