"""QA checks: each fires on a crafted take and is quiet on normal ones; the qa stage end to end;
the regression check's identity on the real sample corpus."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

import stages.stats
from pipeline.artifacts import BlendWeights
from pipeline.engine.item import ItemContext
from pipeline.engine.planner import Selection
from pipeline.engine.runner import RunOptions, run_corpus
from pipeline.errors import ManifestError
from pipeline.formats import statsdb
from pipeline.formats.artifacts import save_json
from pipeline.formats.table import read_table
from pipeline.mocap.markerset import MOUTH13
from pipeline.qa import checks as qa
from stages import qa as qa_stage


def _normal(sentence: str, character: str = "tortoise", std: float = 0.03) -> dict:
    return {
        "sentence": sentence, "character": character, "take": "T001", "input_digest": sentence,
        "std": std, "mean": 0.04, "max": 0.09, "rest_size": 1.0, "actor_std": 1.5,
        "ratio_std": 1.1, "sync_confidence": 0.9, "filled_share": 0.02,
        "rbf_condition_number": 1e5, "rbf_ill_conditioned": 0,
        "details": {"per_feature_point": {"lip_up": {"max": 0.09}, "chin": {"max": 0.05}}},
    }


def _corpus(n: int = 10) -> list[dict]:
    # A normal spread: stds 0.028 .. 0.032 (|robust z| <= 1.35).
    return [_normal(f"S{i:04d}", std=0.03 + 0.001 * (i % 5 - 2)) for i in range(n)]


def _names(findings) -> list[tuple[str, str]]:
    return [(f.check, f.sentence) for f in findings]


def test_quiet_on_a_normal_corpus():
    assert qa.run_checks(_corpus(), qa.CheckContext()) == []


def test_every_check_has_a_name_and_one_line_description():
    names = [c.name for c in qa.CHECKS]
    assert len(set(names)) == len(names) == 12
    assert all(c.description and "\n" not in c.description for c in qa.CHECKS)


def test_robust_z():
    z = qa.robust_z([1.0, 1.0, 2.0, 3.0, 100.0])
    assert z[-1] > 3.5 and abs(z[2]) < 1e-12
    assert qa.robust_z([2.0, 2.0, 2.0]).tolist() == [0.0, 0.0, 0.0]


def test_std_outlier_fires():
    rows = _corpus()
    rows[4]["std"] = 0.3
    found = qa.StdOutlier().run(rows, qa.CheckContext())
    assert _names(found) == [("std_outlier", "S0004")]
    assert found[0].value > 3.5
    # Other characters are judged against their own median.
    other = [_normal(f"S{i:04d}", "serpent", std=0.3 + 0.01 * i) for i in range(6)]
    assert qa.StdOutlier().run(_corpus() + other, qa.CheckContext()) == []


def test_std_outlier_judges_the_papers_mouth_std_not_the_all_points_one():
    rows = _corpus()
    for r in rows:
        r["std_all_points"] = 0.2
    rows[3]["std_all_points"] = 5.0            # the whole face moved, the mouth did not
    assert qa.StdOutlier().run(rows, qa.CheckContext()) == []
    rows[6]["std"] = 0.3                       # the mouth moved far more than the others'
    found = qa.StdOutlier().run(rows, qa.CheckContext())
    assert _names(found) == [("std_outlier", "S0006")] and found[0].message.startswith("mouth std 0.3 ")


def test_no_mouth_std_is_a_finding_and_not_judged_as_an_outlier():
    rows = _corpus()
    reason = "the marker set declares no mouth markers (markerset.mouth is empty): no mouth std"
    for r in rows:
        r.update(std=None, std_all_points=5.0 if r["sentence"] == "S0002" else 0.2, mouth_reason=reason)
    found = qa.run_checks(rows, qa.CheckContext())
    assert {f.check for f in found} == {"no_mouth_std"} and len(found) == len(rows)
    assert found[0].message == reason and found[0].severity == "warning"


def test_std_outlier_needs_enough_takes():
    rows = _corpus(4)
    rows[0]["std"] = 10.0
    assert qa.StdOutlier().run(rows, qa.CheckContext()) == []


def test_sync_uncertain_follows_the_align_flag_not_a_second_threshold():
    rows = _corpus()
    rows[2]["sync_confidence"] = 0.1          # low, but align did not flag it: align decides
    rows[3]["sync_confidence"] = 0.41
    rows[3]["offset_ms"] = 120.0
    rows[3]["details"] = {"alignment_flags": ["sync_uncertain"], "sync_threshold": 0.55}
    rows[5]["sync_confidence"] = None         # flagged, figures unknown: still a finding
    rows[5]["details"] = {"alignment_flags": ["audio_short:S0005", "sync_uncertain"]}
    found = qa.SyncUncertain().run(rows, qa.CheckContext())
    assert _names(found) == [("sync_uncertain", "S0003"), ("sync_uncertain", "S0005")]
    first = found[0]
    assert (first.severity, first.value, first.limit) == ("warning", 0.41, 0.55)
    assert first.message == ("sync uncertain: confidence 0.41 < threshold 0.55; the clips were cut at "
                             "+120.0 ms; give offset_ms in take T001's manifest entry")
    assert found[1].value is None and "confidence unknown" in found[1].message
    assert "min_sync_confidence" not in {f.name for f in dataclasses.fields(qa.QaParams)}


def test_filled_share_fires():
    rows = _corpus()
    rows[7]["filled_share"] = 0.45
    found = qa.FilledShare().run(rows, qa.CheckContext())
    assert _names(found) == [("filled_share", "S0007")]
    assert "45.0%" in found[0].message


def test_threshold_checks_keep_their_messages_and_spare_the_limit_itself():
    rows = _corpus()
    rows[4]["filled_share"] = 0.2       # at the limit: not above it
    ctx = qa.CheckContext()
    assert qa.FilledShare().run(rows, ctx) == []
    loose = qa.CheckContext(params=qa.QaParams(max_filled_share=0.01))
    found = qa.FilledShare().run(rows, loose)
    assert len(found) == len(rows) and found[0].message == "2.0% of samples filled (limit 1%)"


def test_a_threshold_check_with_an_unknown_comparison_is_refused():
    with pytest.raises(ValueError, match="flag_when"):
        class _Sideways(qa.ThresholdCheck):
            name, description, field, param = "x", "x", "std", "std_z_max"
            flag_when, message = "beside", "{value}"


def test_ill_conditioned_rbf_fires():
    rows = _corpus()
    rows[1]["rbf_ill_conditioned"] = 1
    rows[5]["rbf_condition_number"] = 1e15
    rows[6]["rbf_ill_conditioned"] = None
    found = qa.IllConditionedRbf().run(rows, qa.CheckContext())
    assert _names(found) == [("ill_conditioned_rbf", "S0001"), ("ill_conditioned_rbf", "S0005")]
    assert all(f.severity == "error" for f in found)


def test_displacement_limit_fires_on_relative_and_absolute_limits():
    rows = _corpus()
    rows[3]["max"] = 1.5
    rows[3]["details"]["per_feature_point"]["chin"]["max"] = 1.5
    found = qa.DisplacementLimit().run(rows, qa.CheckContext())
    assert _names(found) == [("displacement_limit", "S0003")]
    assert "chin" in found[0].message and "lip_up" not in found[0].message
    ctx = qa.CheckContext(params=qa.QaParams(displacement_limits={"tortoise": 0.08}))
    assert len(qa.DisplacementLimit().run(_corpus(), ctx)) == 10
    ctx = qa.CheckContext(params=qa.QaParams(displacement_limits={"tortoise": 0.1}))
    assert qa.DisplacementLimit().run(_corpus(), ctx) == []


def _with_blendshapes(rows: list[dict], errors: list[float | None], reason: str | None = None) -> list[dict]:
    """The rows of a corpus that chooses the blendshapes deformer (24 shapes, NNLS)."""
    return [{**r, "blendshape_marker_error_mm": e, "blendshape_marker_error_p95_mm": None if e is None else 2 * e,
             "blendshape_method": None if e is None else "nnls", "blendshape_shapes": None if e is None else 24,
             "blendshape_reason": reason if e is None else None} for r, e in zip(rows, errors, strict=True)]


def test_blendshape_error_fires_above_the_limit_and_not_at_or_below_it():
    limit = qa.QaParams().max_blendshape_error_mm
    errors = [0.2] * 10
    errors[3], errors[5], errors[7] = limit * 1.01, limit, limit * 0.99
    rows = _with_blendshapes(_corpus(), errors)
    found = qa.run_checks(rows, qa.CheckContext())
    assert _names(found) == [("blendshape_error", "S0003")]
    f = found[0]
    assert (f.severity, f.value, f.limit) == ("warning", limit * 1.01, limit)
    assert f.message.startswith(f"blendshape marker reconstruction error {limit * 1.01:.3g} mm (p95 "
                                f"{2 * limit * 1.01:.3g} mm) above the limit {limit:g} mm (nnls, 24 shapes)")
    # The limit is a QA parameter: a stricter one flags the normal takes too.
    strict = qa.CheckContext(params=qa.QaParams(max_blendshape_error_mm=0.1))
    assert len(qa.BlendshapeError().run(rows, strict)) == 10


def test_blendshape_error_says_when_the_weights_failed_and_ignores_corpora_without_blendshapes():
    reason = "the corpus chooses the blendshapes deformer, but this sentence's weights item did not succeed"
    rows = _with_blendshapes(_corpus(3), [0.2, None, 0.2], reason)
    found = qa.BlendshapeError().run(rows, qa.CheckContext())
    assert _names(found) == [("blendshape_error", "S0001")]
    assert found[0].value is None and found[0].message == f"no blendshape reconstruction error: {reason}"
    # skinning only: no blendshape figure and no reason, nothing to say
    assert qa.BlendshapeError().run(_corpus(), qa.CheckContext()) == []


def test_regression_judges_the_blendshape_error_too():
    rows = _with_blendshapes(_corpus(2), [0.2, 0.2])
    previous = {(r["sentence"], r["character"]): {**r, "run_id": "r0"} for r in rows}
    rows[1] = {**rows[1], "blendshape_marker_error_mm": 0.25}
    found = qa.RegressionAgainstPrevious().run(rows, qa.CheckContext(previous=previous))
    assert _names(found) == [("regression", "S0001")] and "blendshape_marker_error_mm 0.2 -> 0.25" in found[0].message


def test_regression_fires_only_on_a_changed_figure():
    rows = _corpus(3)
    previous = {(r["sentence"], r["character"]): {**r, "run_id": "r0"} for r in rows}
    assert qa.RegressionAgainstPrevious().run(rows, qa.CheckContext(previous=previous)) == []
    rows[1] = {**rows[1], "std": rows[1]["std"] * 1.05}
    found = qa.RegressionAgainstPrevious().run(rows, qa.CheckContext(previous=previous))
    assert _names(found) == [("regression", "S0001")]
    assert "run r0" in found[0].message and found[0].value == pytest.approx(0.05)
    # A change below the set share is not a regression.
    rows[1] = {**rows[1], "std": previous[("S0001", "tortoise")]["std"] * 1.001}
    assert qa.RegressionAgainstPrevious().run(rows, qa.CheckContext(previous=previous)) == []


def test_finding_severity_is_checked():
    with pytest.raises(ValueError, match="severity"):
        qa.Finding("x", "fatal", "S1", "c", "m")


# ------------------------------------------------------------------------- the stage end to end

def _stats_json(folder: Path, sentence: str, std: float, digest: str) -> Path:
    folder.mkdir(parents=True)
    save_json(folder / "stats.json", {
        "sentence": sentence, "character": "tortoise", "take": "T001", "n_frames": 7,
        "n_feature_points": 13, "fps": 30.0, "std": std, "mean": 0.04, "max": 0.09,
        "rest_size": 1.0, "per_feature_point": {"fp1": {"std": 0.02, "mean": 0.03, "max": 0.09}},
        "per_region": {"lips": {"std": std, "mean": 0.04, "max": 0.09, "n_feature_points": 13}},
        "actor": {"std": 1.2, "mean": 2.0, "max": 4.0, "rest_size_mm": 25.0},
        "ratio": {"std": 1.1, "max": 1.0, "per_region": {"lips": 1.1}},
        "rbf": {"condition_number": 1e4, "ill_conditioned": False},
        "alignment": {"offset_ms": 5.0, "confidence": 0.95, "flags": []},
        "cleaning": {"gap_share_before": 0.1, "gap_share_after": 0.0, "filled_share": 0.05},
        "input_digest": digest,
    })
    return folder


def _qa_ctx(tmp_path: Path, run_id: str, stds: list[float]) -> ItemContext:
    folders = [_stats_json(tmp_path / run_id / f"S{i:04d}", f"S{i:04d}", s, f"dig{i}")
               for i, s in enumerate(stds)]
    out = tmp_path / run_id / "_out"
    out.mkdir()
    manifest = tmp_path / "corpus.yaml"
    manifest.write_text("name: sample\n")
    return ItemContext(
        item="qa/corpus", stage="qa", partition={}, params=qa_stage.Params(), inputs={"stats": folders},
        out_dir=out, corpus={"run_id": run_id, "output_dir": str(tmp_path / "out"),
                             "started_at": f"2026-01-0{run_id[-1]}T00:00:00Z",
                             "command": "make corpus", "manifest": str(manifest)},
    )


def test_qa_stage_appends_runs_and_flags_a_regression(tmp_path):
    stds = [0.030, 0.031, 0.029, 0.030, 0.032, 0.028]
    ctx1 = _qa_ctx(tmp_path, "run1", stds)
    summary = qa_stage.run_item(ctx1)
    assert summary == {"n_takes": 6, "n_findings": 0,
                       "database": str(tmp_path / "out" / "qa" / "stats.sqlite")}
    flags = json.loads((ctx1.out_dir / "flags.json").read_text())
    assert flags["findings"] == [] and len(flags["checks"]) == len(qa.CHECKS) == 12

    changed = list(stds)
    changed[2] = 0.029 * 1.2  # same inputs (digests), different figure: a code regression
    ctx2 = _qa_ctx(tmp_path, "run2", changed)
    assert qa_stage.run_item(ctx2)["n_findings"] == 1
    flags = json.loads((ctx2.out_dir / "flags.json").read_text())
    assert [(f["check"], f["sentence"]) for f in flags["findings"]] == [("regression", "S0002")]
    s2 = json.loads((ctx2.out_dir / "summary.json").read_text())
    assert s2["n_previous_compared"] == 6
    assert s2["per_character"]["tortoise"]["n_takes"] == 6

    db = tmp_path / "out" / "qa" / "stats.sqlite"
    runs = statsdb.read_runs(db)
    assert [r["run_id"] for r in runs] == ["run1", "run2"]
    assert runs[0]["manifest_digest"] == hashlib.sha256(b"name: sample\n").hexdigest()
    assert len(statsdb.read_take_stats(db)) == 12
    row = statsdb.read_take_stats(db, "run1")[0]
    assert row["sync_confidence"] == 0.95 and row["actor_rest_size_mm"] == 25.0
    assert row["details"]["ratio_per_region"] == {"lips": 1.1}
    assert [f["check_name"] for f in statsdb.read_flags(db, "run2")] == ["regression"]


def test_qa_parameters_are_typed_and_checked_before_anything_runs():
    assert qa_stage.Params is qa.QaParams
    assert qa_stage.Params().max_change_share == 0.01 and qa_stage.Params().db_path == "qa/stats.sqlite"
    with pytest.raises(ManifestError) as info:
        qa_stage.Params.from_mapping({"max_filled_share": 1.5}, file="corpus.yaml", key="stage_parameters.qa")
    assert info.value.key_path == "stage_parameters.qa.max_filled_share"
    with pytest.raises(ManifestError, match="unknown parameter"):
        qa_stage.Params.from_mapping({"std_z": 3.0}, file="corpus.yaml", key="stage_parameters.qa")
    with pytest.raises(ValueError, match="QaParams field"):
        class _Unknown(qa.ThresholdCheck):
            name, description, field, param = "x", "x", "std", "std_limit"
            flag_when, message = "above", "{value}"


# ------------------------------------------------- the regression check's identity, end to end

def _sample_run(corpus: Path, build: Path, *, stages: tuple[str, ...] = ("qa",),
                force: bool = False) -> tuple[dict, dict]:
    out = io.StringIO()
    options = RunOptions(corpus=corpus, build_dir=build, scheduler="sync", selection=Selection(
        characters=["serpent"], sentences=["S0001"], stages=list(stages), force=force))
    assert run_corpus(options, out=out) == 0, out.getvalue()
    qa_dir = corpus.parent / "out" / "qa"
    return (json.loads((qa_dir / "flags.json").read_text()),
            json.loads((qa_dir / "summary.json").read_text()))


def _regressions(flags: dict) -> list[tuple[str, str]]:
    return [(f["sentence"], f["character"]) for f in flags["findings"] if f["check"] == "regression"]


@pytest.mark.slow
def test_a_parameter_change_is_not_a_regression_but_new_figures_for_the_same_key_are(tmp_path, monkeypatch):
    """On the sample corpus: a retarget parameter changed between two runs changes the figures of
    unchanged capture inputs, which is not a regression (the stats item's key changed with it);
    the same key made again with other figures (code changed without a version bump) is."""
    from tests.test_corpus_run import sample_corpus_in

    corpus = sample_corpus_in(tmp_path)
    build, db = tmp_path / "build", tmp_path / "out" / "qa" / "stats.sqlite"
    flags, summary = _sample_run(corpus, build)
    assert summary["n_takes"] == 1 and summary["n_previous_compared"] == 0
    # Through the engine (markerset.mouth declared by the Table 1 default): the row's std is the
    # paper's, over the 13 mouth rows of the published table; std_all_points over its 25 rows.
    names, table = read_table(tmp_path / "out" / "serpent" / "stats" / "S0001.displacement.csv")
    mouth_rows = [k for k, n in enumerate(names) if n.upper() in MOUTH13]
    row = statsdb.read_take_stats(db)[0]
    assert len(names) == row["n_feature_points"] == 25 and len(mouth_rows) == row["n_mouth_points"] == 13
    assert row["std"] == pytest.approx(np.std(table[mouth_rows], ddof=1), rel=1e-12)
    assert row["std_all_points"] == pytest.approx(np.std(table, ddof=1), rel=1e-12) != row["std"]
    # The sample corpus chooses the blendshapes deformer: the row carries the published weights'
    # reconstruction error, computed here from weights.npz's per-frame errors.
    solved = BlendWeights.load(tmp_path / "out" / "serpent" / "blendshapes" / "S0001.weights.npz")
    marker, vertex = solved.marker_error_mm, solved.vertex_error_mm
    assert len(marker) == row["n_frames"] and row["blendshape_reason"] is None
    assert row["blendshape_marker_error_mm"] == pytest.approx(np.sum(marker) / len(marker), rel=1e-12)
    ranked = np.sort(marker)                     # the 95th percentile, linear between closest ranks
    at = 0.95 * (len(ranked) - 1)
    low = int(np.floor(at))
    p95 = ranked[low] + (at - low) * (ranked[min(low + 1, len(ranked) - 1)] - ranked[low])
    assert row["blendshape_marker_error_p95_mm"] == pytest.approx(p95, rel=1e-12)
    assert row["blendshape_vertex_error_mm"] == pytest.approx(np.sum(vertex) / len(vertex), rel=1e-12)
    assert row["blendshape_vertex_error_max_mm"] == max(vertex.tolist())
    assert (row["blendshape_method"], row["blendshape_shapes"]) == ("nnls", solved.weights.shape[1])
    assert 0 < row["blendshape_marker_error_mm"] < qa.QaParams().max_blendshape_error_mm
    assert [f for f in flags["findings"] if f["check"] == "blendshape_error"] == []

    doc = yaml.safe_load(corpus.read_text())
    doc["stage_parameters"] = {"retarget": {"kernel": "multiquadric_c"}}
    corpus.write_text(yaml.safe_dump(doc, sort_keys=False))
    flags, summary = _sample_run(corpus, build)
    runs = statsdb.read_runs(db)
    first, second = (statsdb.read_take_stats(db, r["run_id"])[0] for r in runs)
    assert first["input_digest"] != second["input_digest"]
    assert abs(second["std"] - first["std"]) > 0.01 * first["std"]     # the figures did change
    assert _regressions(flags) == [] and summary["n_previous_compared"] == 0

    # The same inputs made again (a forced rerun) with other figures: a regression.
    original = stages.stats.take_statistics

    def drifted(*args, **kwargs):
        s = original(*args, **kwargs)
        return dataclasses.replace(s, std=s.std * 1.05)

    monkeypatch.setattr(stages.stats, "take_statistics", drifted)
    flags, summary = _sample_run(corpus, build, stages=("stats", "qa"), force=True)
    assert summary["n_previous_compared"] == 1
    assert _regressions(flags) == [("S0001", "serpent")]
    third = statsdb.read_take_stats(db, statsdb.read_runs(db)[-1]["run_id"])[0]
    assert third["input_digest"] == second["input_digest"]


@pytest.mark.slow
def test_a_failed_weights_item_leaves_the_stats_with_no_figure_and_a_finding(tmp_path, monkeypatch):
    """Through the engine on the sample corpus (blendshapes chosen): the sentence's weights item
    fails, its stats item still runs (the input is optional) and records no blendshape figure with
    the reason; the database row has NULLs, and the QA says so rather than passing it."""
    import stages.weights
    from pipeline.errors import InputError
    from tests.test_corpus_run import sample_corpus_in

    def broken(ctx):
        raise InputError(Path(ctx.inputs["clip"]), "cannot solve blend weights: a test breaks them")

    monkeypatch.setattr(stages.weights, "run_item", broken)
    corpus = sample_corpus_in(tmp_path)
    out = io.StringIO()
    options = RunOptions(corpus=corpus, build_dir=tmp_path / "build", scheduler="sync", selection=Selection(
        characters=["serpent"], sentences=["S0001"], stages=["qa"]))
    assert run_corpus(options, out=out) == 2, out.getvalue()          # the weights item failed, nothing else
    assert "weights/serpent/S0001: InputError" in out.getvalue()
    row = statsdb.read_take_stats(tmp_path / "out" / "qa" / "stats.sqlite")[0]
    assert row["std"] is not None and row["blendshape_marker_error_mm"] is None
    assert row["blendshape_vertex_error_mm"] is None and row["blendshape_shapes"] is None
    assert "weights item did not succeed" in row["blendshape_reason"]
    flags = json.loads((tmp_path / "out" / "qa" / "flags.json").read_text())["findings"]
    found = [f for f in flags if f["check"] == "blendshape_error"]
    assert len(found) == 1 and found[0]["value"] is None and row["blendshape_reason"] in found[0]["message"]
