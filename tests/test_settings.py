"""Stage parameters are checked before anything runs, and the corpus's output.fps drives the stages.

On the fixture engine (tests/fixture_engine), whose stages have typed ``Params`` classes:
``ingest`` (``scale > 0``, ``timeout_s``) and ``retarget`` (``0 <= gain <= 10``, ``fps``
declared ``corpus="fps"``).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from pipeline.cli.main import main
from pipeline.engine.manifests import PROJECT_ROOT, load_corpus, load_stages
from pipeline.engine.runner import plan_corpus
from pipeline.errors import ManifestError
from tests.test_engine import FIXTURE_STAGES, make_corpus, options, run, set_corpus


@pytest.fixture
def corpus(tmp_path: Path) -> Path:
    return make_corpus(tmp_path)


def cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def fixture_cli(capsys: pytest.CaptureFixture[str], command: str, corpus: Path, *argv: str) -> tuple[int, str]:
    return cli(capsys, command, "--corpus", str(corpus), "--stages-dir", str(FIXTURE_STAGES),
               "--build", str(corpus.parent / "build"), *argv)


BAD_OVERRIDES = [
    ({"retarget": {"gian": 3}}, "stage_parameters.retarget.gian", "unknown parameter (known: gain, fps)"),
    ({"retarget": {"gain": "3"}}, "stage_parameters.retarget.gain", "expected a number"),
    ({"retarget": {"gain": 11}}, "stage_parameters.retarget.gain", "expected a value >= 0.0 and <= 10.0"),
    ({"ingest": {"scale": 0}}, "stage_parameters.ingest.scale", "> 0.0"),
    ({"retargte": {"gain": 3}}, "stage_parameters.retargte", "unknown stage"),
]


@pytest.mark.parametrize(("overrides", "key", "words"), BAD_OVERRIDES, ids=lambda v: str(v)[:30])
def test_a_bad_stage_override_fails_validate_naming_file_and_key(corpus: Path, capsys, overrides, key, words) -> None:
    set_corpus(corpus, stage_parameters=overrides)
    code, text = fixture_cli(capsys, "validate", corpus)
    assert code == 1, text
    assert f"{corpus} at {key}: " in text and words in text, text


@pytest.mark.parametrize(("overrides", "key", "words"), BAD_OVERRIDES[:2], ids=["typo", "type"])
def test_a_bad_stage_override_stops_plan_and_run_before_anything_runs(corpus: Path, capsys, overrides, key,
                                                                      words) -> None:
    set_corpus(corpus, stage_parameters=overrides)
    for command in ("plan", "run"):
        code, text = fixture_cli(capsys, command, corpus, *(["--scheduler", "sync"] if command == "run" else []))
        assert code == 1, text
        assert f"{corpus} at {key}: {words}" in text, text
    assert not (corpus.parent / "build" / "artifacts").exists()


def write_character_override(corpus: Path, name: str, parameters: dict) -> Path:
    path = corpus.parent / "chars" / f"{name}.yaml"
    doc = yaml.safe_load(path.read_text())
    doc["parameters"] = parameters
    path.write_text(yaml.safe_dump(doc))
    return path


def test_a_bad_character_override_fails_validate_naming_its_file_and_key(corpus: Path, capsys) -> None:
    manifest = write_character_override(corpus, "beta", {"retarget": {"gain": -1}})
    code, text = fixture_cli(capsys, "validate", corpus)
    assert code == 1, text
    assert f"{manifest} at parameters.retarget.gain: expected a value >= 0.0" in text, text
    write_character_override(corpus, "beta", {"retraget": {"gain": 1}})
    code, text = fixture_cli(capsys, "validate", corpus)
    assert code == 1 and f"{manifest} at parameters.retraget: unknown stage" in text, text


def test_validate_reports_every_problem(corpus: Path, capsys) -> None:
    set_corpus(corpus, stage_parameters={"retarget": {"gian": 3}, "ingest": {"scale": -1.0}})
    write_character_override(corpus, "alpha", {"retarget": {"fps": 0}})
    code, text = fixture_cli(capsys, "validate", corpus)
    assert code == 1
    assert "3 manifest error(s)" in text, text


def test_character_overrides_apply_to_that_character_only(corpus: Path, capsys) -> None:
    manifest = write_character_override(corpus, "alpha", {"retarget": {"gain": 4}})
    code, text = fixture_cli(capsys, "validate", corpus)
    assert code == 0, text
    plan, _ = plan_corpus(options(corpus))
    assert plan.items["retarget/alpha/S0001"].params["gain"] == 4.0
    assert plan.items["retarget/beta/S0001"].params["gain"] == 2.0
    assert "retarget.gain = 4.0 (character alpha parameters.retarget)" in plan.parameters
    assert run(corpus) == 0
    out = corpus.parent / "out"
    assert json.loads((out / "alpha" / "S0002.json").read_text())["gain"] == 4.0
    assert json.loads((out / "beta" / "S0002.json").read_text())["gain"] == 2.0
    assert manifest.is_file()


def test_output_fps_drives_the_fields_declared_corpus_fps_and_plan_shows_it(corpus: Path, capsys) -> None:
    set_corpus(corpus, output={"dir": "out", "fps": 30})
    code, text = fixture_cli(capsys, "plan", corpus)
    assert code == 0, text
    assert "parameters: retarget.fps = 30.0 (corpus output.fps)" in text.splitlines(), text
    assert run(corpus) == 0
    assert json.loads((corpus.parent / "out" / "alpha" / "S0001.json").read_text())["fps"] == 30.0
    # stage_parameters wins over output.fps; a character's parameters win over both
    set_corpus(corpus, stage_parameters={"retarget": {"fps": 50}})
    write_character_override(corpus, "beta", {"retarget": {"fps": 60}})
    items = plan_corpus(options(corpus))[0].items
    assert (items["retarget/alpha/S0001"].reason, items["retarget/alpha/S0001"].params["fps"]) == \
        ("parameter changed (fps)", 50.0)
    assert (items["retarget/beta/S0001"].reason, items["retarget/beta/S0001"].params["fps"]) == \
        ("parameter changed (fps)", 60.0)
    assert items["ingest/T001"].cached and items["rig/alpha"].cached


def test_output_fps_unset_leaves_the_class_default(corpus: Path) -> None:
    plan, loaded = plan_corpus(options(corpus))
    assert "fps" not in loaded.output                    # no hidden default in the manifest loader
    assert plan.items["retarget/alpha/S0001"].params["fps"] == 25.0
    assert plan.parameters == []


def test_output_fps_of_the_wrong_type_names_output_fps(tmp_path: Path) -> None:
    from pipeline.params import Layer
    from tests.fixture_engine.stage_retarget import Params

    with pytest.raises(ManifestError) as info:
        Params.from_layers([Layer("corpus.yaml", "output", {"fps": "fast"}, keys={"fps": "output.fps"})])
    assert (info.value.file, info.value.key_path) == ("corpus.yaml", "output.fps")


def test_a_stage_manifest_with_parameters_is_refused(tmp_path: Path) -> None:
    for f in FIXTURE_STAGES.glob("*.yaml"):
        (tmp_path / f.name).write_text(f.read_text())
    (tmp_path / "retarget.yaml").write_text((FIXTURE_STAGES / "retarget.yaml").read_text() + "parameters: {gain: 3}\n")
    with pytest.raises(ManifestError) as info:
        load_stages(tmp_path)
    assert info.value.key_path == "parameters"
    assert "Params class" in info.value.reason and "stage_parameters.<stage>" in info.value.reason
    assert "parameters.<stage>" in info.value.reason


def test_a_stage_without_a_params_class_is_an_error_at_plan_time(corpus: Path, tmp_path: Path) -> None:
    stages = tmp_path / "stages"
    stages.mkdir()
    for f in FIXTURE_STAGES.glob("*.yaml"):
        (stages / f.name).write_text(f.read_text())
    (stages / "peek.yaml").write_text("name: peek\nversion: 1\nimplementation: tests.fixture_engine.stage_untyped\n"
                                      "partition: take\noutputs: [peek.json]\n")
    with pytest.raises(ManifestError) as info:
        plan_corpus(options(corpus, stages))
    assert info.value.file == str(stages / "peek.yaml") and info.value.key_path == "implementation"
    assert "no Params class" in info.value.reason


def test_validate_does_not_generate_the_sample_corpus(tmp_path: Path, capsys) -> None:
    doc = yaml.safe_load((PROJECT_ROOT / "manifests" / "corpus.yaml").read_text())
    doc["sample"]["dir"] = "sample"
    for take in doc["takes"]:
        take["c3d"], take["wav"] = f"sample/takes/{take['id']}.c3d", f"sample/takes/{take['id']}.wav"
    corpus = tmp_path / "corpus.yaml"
    corpus.write_text(yaml.safe_dump(doc, sort_keys=False))
    code, text = cli(capsys, "validate", "--corpus", str(corpus))
    assert code == 0, text
    assert "generated" in text and "all manifests valid" in text
    assert not (tmp_path / "sample").exists()


def test_params_lists_every_stage(capsys) -> None:
    code, text = cli(capsys, "params", "--stages-dir", str(FIXTURE_STAGES), "--json")
    assert code == 0
    listing = {entry["stage"]: entry for entry in json.loads(text)}
    assert set(listing) == {"ingest", "qa", "retarget", "rig"}
    rows = {r["name"]: r for r in listing["retarget"]["parameters"]}
    assert rows["fps"] == {"name": "fps", "type": "a number", "default": 25.0, "limits": "> 0.0",
                           "corpus": "output.fps", "help": "output frame rate, written into result.json"}
    assert rows["gain"]["limits"] == ">= 0.0, <= 10.0"
    code, text = cli(capsys, "params", "retarget", "--stages-dir", str(FIXTURE_STAGES))
    assert code == 0
    assert text.splitlines()[0] == "retarget (tests.fixture_engine.stage_retarget)"
    assert "corpus output.fps overrides the default" in text
    code, text = cli(capsys, "params", "retraget", "--stages-dir", str(FIXTURE_STAGES))
    assert code == 1 and "no stage 'retraget'" in text


def test_corpus_stage_params_are_typed_with_the_corpus_layers(corpus: Path) -> None:
    from pipeline.engine.settings import corpus_stage_params

    set_corpus(corpus, output={"dir": "out", "fps": 30}, stage_parameters={"retarget": {"gain": 1}})
    loaded = load_corpus(corpus)
    params = corpus_stage_params(loaded, load_stages(FIXTURE_STAGES), "retarget")
    assert (type(params).__name__, params.gain, params.fps) == ("Params", 1.0, 30.0)
