"""Every shipped manifest validates; the schemas reject the typical mistakes with a clear error."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from pipeline.engine.manifests import PROJECT_ROOT, load_corpus, load_stages, load_yaml, validate
from pipeline.errors import ManifestError

STAGES = PROJECT_ROOT / "manifests" / "stages"
CHARACTERS = PROJECT_ROOT / "manifests" / "characters"


def test_every_shipped_stage_manifest_validates() -> None:
    stages = load_stages(STAGES)
    assert {"ingest", "clean", "align", "rig", "retarget"} <= set(stages)
    for spec in stages.values():
        assert spec.file.stem == spec.name
        module = __import__(spec.implementation, fromlist=["run_item"])
        assert callable(module.run_item), spec.implementation


@pytest.mark.parametrize("path", sorted(CHARACTERS.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_shipped_character_manifest_validates(path: Path) -> None:
    validate(load_yaml(path), "character.schema.json", path)


def test_shipped_corpus_manifest_validates() -> None:
    corpus = load_corpus(PROJECT_ROOT / "manifests" / "corpus.yaml", check_files=False)
    assert len(corpus.sentences) == 10
    assert corpus.sentences["S0001"]["text"] == "saya suka baju yang berwarna merah tua"
    assert set(corpus.characters) == {"human", "tortoise", "shrew", "serpent", "goose", "ape"}
    assert len(corpus.markerset["labels"]) == 37 and len(corpus.markerset["head"]) == 4


def write(tmp_path: Path, doc: dict) -> Path:
    (tmp_path / "a.c3d").write_bytes(b"x")
    (tmp_path / "a.wav").write_bytes(b"x")
    path = tmp_path / "corpus.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def good() -> dict:
    return {
        "corpus": "t",
        "sentences": [{"id": "S1", "text": "saya suka"}, {"id": "S2", "text": "ibu"}],
        "takes": [{"id": "T1", "c3d": "a.c3d", "wav": "a.wav", "sentences": ["S1", "S2"]}],
    }


def error_of(tmp_path: Path, doc: dict, **kw) -> ManifestError:
    with pytest.raises(ManifestError) as info:
        load_corpus(write(tmp_path, doc), **kw)
    assert str(tmp_path / "corpus.yaml") in str(info.value)      # names the file
    return info.value


def test_good_corpus_loads(tmp_path: Path) -> None:
    corpus = load_corpus(write(tmp_path, good()))
    assert corpus.sentence_take == {"S1": "T1", "S2": "T1"}
    assert Path(corpus.takes["T1"]["c3d"]).is_absolute()


def test_unknown_key_is_named(tmp_path: Path) -> None:
    doc = good()
    doc["takes"][0]["c3d_file"] = "a.c3d"
    err = error_of(tmp_path, doc)
    assert err.key_path == "takes[0].c3d_file"
    assert "unknown key 'c3d_file'" in err.reason and "c3d" in err.reason


def test_wrong_type_is_named(tmp_path: Path) -> None:
    doc = good()
    doc["takes"][0]["sentences"] = "S1"
    err = error_of(tmp_path, doc)
    assert err.key_path == "takes[0].sentences"
    assert "expected array" in err.reason


def test_missing_required_key(tmp_path: Path) -> None:
    doc = good()
    del doc["takes"][0]["c3d"]
    err = error_of(tmp_path, doc)
    assert err.key_path == "takes[0]" and "c3d" in err.reason


def test_a_take_without_wav_is_motion_only(tmp_path: Path) -> None:
    doc = good()
    del doc["takes"][0]["wav"]
    assert load_corpus(write(tmp_path, doc), check_files=False).takes["T1"]["wav"] is None


def test_missing_file_is_named(tmp_path: Path) -> None:
    doc = good()
    doc["takes"][0]["wav"] = "nowhere.wav"
    err = error_of(tmp_path, doc)
    assert err.key_path == "takes[0].wav" and "nowhere.wav" in err.reason
    load_corpus(write(tmp_path, doc), check_files=False)     # a run reports it per take instead


def test_unknown_sentence_and_duplicates(tmp_path: Path) -> None:
    doc = good()
    doc["takes"][0]["sentences"] = ["S1", "S9"]
    assert error_of(tmp_path, doc).key_path == "takes[0].sentences[1]"
    doc = good()
    doc["sentences"].append({"id": "S1", "text": "lagi"})
    assert "duplicate sentence id" in error_of(tmp_path, doc).reason
    doc = good()
    doc["takes"][0]["ranges"] = [[0, 1]]
    assert error_of(tmp_path, doc).key_path == "takes[0].ranges"


def test_unknown_character(tmp_path: Path) -> None:
    doc = {**good(), "characters": ["dragon"]}
    err = error_of(tmp_path, doc)
    assert err.key_path == "characters[0]" and "dragon" in err.reason


def test_bad_yaml_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "corpus.yaml"
    path.write_text("corpus: t\nsentences: [\n  {id: S1\n")
    with pytest.raises(ManifestError) as info:
        load_corpus(path)
    assert "line" in info.value.key_path and "invalid YAML" in info.value.reason


def test_stage_manifest_mistakes(tmp_path: Path) -> None:
    base = {"name": "clean", "version": 1, "implementation": "stages.clean", "partition": "take",
            "outputs": ["clean.npz"]}
    f = tmp_path / "clean.yaml"
    for change, where in (({"partition": "per_take"}, "partition"), ({"version": "1"}, "version"),
                          ({"inputs": {"raw": {"stage": "ingest", "from": "x"}}}, "inputs.raw.from"),
                          ({"paramters": {}}, "paramters")):
        f.write_text(yaml.safe_dump({**base, **change}))
        with pytest.raises(ManifestError) as info:
            load_stages(tmp_path)
        assert info.value.key_path == where, (change, info.value)
    f.write_text(yaml.safe_dump({**base, "inputs": {"raw": {"stage": "ingest"}}}))
    with pytest.raises(ManifestError, match="unknown stage 'ingest'"):
        load_stages(tmp_path)


def test_stage_manifests_refuse_a_parameters_block(tmp_path: Path) -> None:
    base = {"name": "peek", "version": 1, "implementation": "tests.fixture_engine.stage_peek", "partition": "take",
            "outputs": ["peek.json"], "parameters": {"k": 1}}
    (tmp_path / "peek.yaml").write_text(yaml.safe_dump(base))
    with pytest.raises(ManifestError) as info:
        load_stages(tmp_path)
    assert info.value.key_path == "parameters"
    assert "Params class" in info.value.reason
    assert "stage_parameters.<stage>" in info.value.reason and "parameters.<stage>" in info.value.reason


def test_every_shipped_stage_declares_what_it_reads() -> None:
    stages = load_stages(STAGES)
    assert stages["align"].reads == ("take.sentences", "take.ranges", "take.offset_ms", "markerset.roles")
    assert stages["clean"].reads == ("take.neutral_frame", "markerset.head")
    assert stages["ingest"].reads == ("markerset.labels", "markerset.ignore")
    assert stages["stats"].reads == ("markerset.mouth",)      # the paper's std is over the mouth
    assert stages["usd_rig"].reads == ()


def test_every_real_stage_has_a_params_class() -> None:
    from pipeline.engine.settings import params_class

    stages = load_stages(STAGES)
    assert [s.name for s in stages.values() if params_class(s) is None] == []


def test_the_shipped_corpus_sets_output_rates_only_as_written() -> None:
    corpus = load_corpus(PROJECT_ROOT / "manifests" / "corpus.yaml", check_files=False)
    assert corpus.output == {"fps": 25, "audio_rate": 16000, "deformers": ["skinning", "blendshapes"]}
    doc = yaml.safe_load((PROJECT_ROOT / "manifests" / "corpus.yaml").read_text())
    assert doc["output"] == corpus.output
