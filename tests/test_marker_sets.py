"""A lab's own marker set: the declaration (pipeline.engine.manifests), matching labels exactly
(pipeline.mocap.matching), roles (alignment, characters), and USD jointNames.

The oracle for roles is a renaming: the same take or character with every Table 1 label replaced
by a lab's spelling and the roles declared must give what the Table 1 labels give.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

import pipeline.mocap.alignment as al
from pipeline.characters.manifest import check_character, load_character
from pipeline.characters.skinning import feature_sides
from pipeline.engine.manifests import load_corpus
from pipeline.errors import InputError, ManifestError
from pipeline.mocap import markerset
from pipeline.mocap.matching import match_markers
from tests.test_align import _clean_take, _raw_take, synth_take

ROOT = Path(__file__).resolve().parents[1]
CHARACTERS = ROOT / "manifests" / "characters"


def _lab(label: str) -> str:
    """A lab's spelling of a Table 1 label: lower case, dashes, a space."""
    return "Lab " + label.lower().replace("_", "-")


# --------------------------------------------------------------------------------------------
# matching


def test_exact_spelling_wins_over_a_normalised_twin():
    order = match_markers(["root-1", "ROOT-1", "x"], ["ROOT-1", "root-1", "x"]).order
    assert order.tolist() == [1, 0, 2]


def test_a_normalised_match_is_taken_and_noted():
    match = match_markers(["actor:Lip Up Mid", "CHIN"], ["LIP_UP_MID", "CHIN"])
    assert match.order.tolist() == [0, 1]
    assert "'actor:Lip Up Mid' taken as 'LIP_UP_MID'" in match.notes[0]


def test_two_normalised_candidates_are_refused_not_guessed():
    with pytest.raises(InputError, match=r"matches \['a:CHIN', 'b:CHIN'\]"):
        match_markers(["a:CHIN", "b:CHIN"], ["CHIN"], allow_extra_markers=True)


def test_a_missing_label_names_the_nearest_file_labels():
    with pytest.raises(InputError) as info:
        match_markers(["section10-2", "section10-3", "root-1"], ["Section10-1", "root-1"],
                      allow_extra_markers=True)
    assert "missing markers [Section10-1]" in info.value.reason
    hint = info.value.reason.split("nearest to 'Section10-1': ")[1].split(";")[0]
    assert sorted(hint.split(", ")) == ["'section10-2'", "'section10-3'"]   # not 'root-1'
    assert markerset.nearest_labels("Section10-1", ["section10-2", "root-1"]) == ["section10-2"]


def test_optional_markers_may_be_absent():
    match = match_markers(["a", "b"], ["a", "Unlabeled1", "b"], optional=["Unlabeled1"])
    assert match.order.tolist() == [0, -1, 1]
    assert "optional marker 'Unlabeled1'" in match.notes[0]
    with pytest.raises(InputError, match="missing markers"):
        match_markers(["a", "b"], ["a", "Unlabeled1", "b"])


# --------------------------------------------------------------------------------------------
# the declaration


def _corpus(tmp_path: Path, markerset_doc: dict | None) -> Path:
    doc: dict[str, Any] = {"corpus": "t", "sentences": [{"id": "S1", "text": "satu"}],
           "takes": [{"id": "T1", "c3d": "t.c3d", "wav": "t.wav", "sentences": ["S1"]}],
           "characters": ["human"]}
    if markerset_doc is not None:
        doc["markerset"] = markerset_doc
    path = tmp_path / "corpus.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_table1_is_the_default_marker_set(tmp_path):
    ms = load_corpus(_corpus(tmp_path, None), check_files=False, characters_dir=CHARACTERS).markerset
    assert ms["labels"] == list(markerset.LABELS) and ms["head"] == list(markerset.HEAD)
    assert ms["drive"] == list(markerset.FACE) and len(ms["drive"]) == 33
    assert sorted(ms["mouth"]) == sorted(markerset.MOUTH13)
    assert all(ms["roles"][x] == x for x in markerset.LABELS)


ARENA_LIKE = {
    "labels": ["root-1", "root-2", "root-3", "section10-2", "section13-2", "section14-2", "Unlabeled1"],
    "head": ["root-1", "root-2", "root-3"],
    "ignore": ["Unlabeled1"],
    "roles": {"section10-2": "LIP_UP_MID", "section13-2": "LIP_LO_MID", "section14-2": "CHIN"},
}


def test_a_declared_marker_set_keeps_its_spelling(tmp_path):
    ms = load_corpus(_corpus(tmp_path, ARENA_LIKE), check_files=False, characters_dir=CHARACTERS).markerset
    assert ms["labels"] == ARENA_LIKE["labels"]
    assert ms["drive"] == ["section10-2", "section13-2", "section14-2"]
    assert ms["mouth"] == ["section10-2", "section13-2", "section14-2"]   # their roles are mouth markers
    assert ms["groups"]["lips"] == ["section10-2", "section13-2"]


@pytest.mark.parametrize(("edit", "key_path", "words"), [
    (lambda d: d.update(head=["Root-1"]), "markerset.head[0]", "did you mean 'root-1'"),
    (lambda d: d.update(drive=["root-1"]), "markerset.drive[0]", "head marker"),
    (lambda d: d.update(roles={"section10-2": "UPPER_LIP"}), "markerset.roles.section10-2", "unknown role"),
    (lambda d: d.update(roles={"section10-9": "CHIN"}), "markerset.roles.section10-9", "not in markerset.labels"),
    (lambda d: d.update(mouth=["section13-3"]), "markerset.mouth[0]", "did you mean 'section13-2'"),
])
def test_declaration_mistakes_name_the_key(tmp_path, edit, key_path, words):
    doc = yaml.safe_load(yaml.safe_dump(ARENA_LIKE))
    edit(doc)
    with pytest.raises(ManifestError) as info:
        load_corpus(_corpus(tmp_path, doc), check_files=False, characters_dir=CHARACTERS)
    assert info.value.key_path == key_path
    assert words in info.value.reason


def test_role_names_never_confuse_a_label_without_role_for_a_role():
    assert markerset.role_names(["CHIN", "chin"], {"chin": "CHIN"}) == ["?CHIN", "CHIN"]


# --------------------------------------------------------------------------------------------
# roles in alignment


def test_alignment_by_roles_equals_alignment_by_table1_labels():
    take = synth_take(offset_ms=123.0, seed=5)
    script = al.TakeScript(sentences=("S0", "S1"))
    table1 = al.align_take(_clean_take(take), _raw_take(take), al.AlignParams(), script=script)
    renamed = {**take, "labels": tuple(_lab(x) for x in take["labels"])}
    roles = {_lab(x): x for x in markerset.LABELS}
    lab = al.align_take(_clean_take(renamed), _raw_take(renamed), al.AlignParams(), script=script, roles=roles)
    assert lab.alignment.offset_ms == pytest.approx(table1.alignment.offset_ms, abs=1e-9)
    assert lab.alignment.segments == table1.alignment.segments
    with pytest.raises(InputError):   # without the roles the lab's labels name no mouth
        al.align_take(_clean_take(renamed), _raw_take(renamed), al.AlignParams(), script=script, roles={})


# --------------------------------------------------------------------------------------------
# roles in characters


def _renamed_character(tmp_path: Path, name: str, *, roles: bool) -> Path:
    doc = yaml.safe_load((CHARACTERS / f"{name}.yaml").read_text())
    doc["mesh"] = str(CHARACTERS / doc["mesh"])
    doc["markers"] = {_lab(label): feature for label, feature in doc["markers"].items()}
    if roles:
        doc["roles"] = {_lab(label): label for label in markerset.LABELS if _lab(label) in doc["markers"]}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@pytest.mark.parametrize("name", ["human", "serpent"])
def test_a_character_keyed_by_lab_labels_with_roles_is_the_same_character(tmp_path, name):
    table1 = load_character(CHARACTERS / f"{name}.yaml")
    lab = load_character(_renamed_character(tmp_path, name, roles=True))
    assert lab.feature_markers == tuple(_lab(x) for x in table1.feature_markers)
    assert lab.roles == table1.feature_markers
    np.testing.assert_array_equal(lab.feature_vertex, table1.feature_vertex)
    for region, ids in table1.regions.items():
        np.testing.assert_array_equal(lab.regions[region], ids, err_msg=region)
    np.testing.assert_array_equal(feature_sides(lab.roles), feature_sides(table1.roles))
    assert check_character(_renamed_character(tmp_path, name, roles=True))["ok"]


def test_without_roles_the_lips_are_unknown_and_check_says_so(tmp_path):
    lab = load_character(_renamed_character(tmp_path, "human", roles=False))
    assert len(lab.regions["upper_lip"]) == 0 and len(lab.regions["lower_lip"]) == 0
    warnings = check_character(_renamed_character(tmp_path, "human", roles=False))["warnings"]
    assert any("0 of the 13 mouth markers" in w for w in warnings)


# --------------------------------------------------------------------------------------------
# USD: joints are identifiers, jointNames the labels exactly


def test_usd_joints_are_identifiers_and_joint_names_the_labels(tmp_path):
    from pxr import Usd, UsdSkel

    from pipeline.formats import usd as usd_io

    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    labels = ["section10-2", "Lip Up:mid", "skull"]
    weights = np.zeros((4, 3))
    weights[[0, 1, 2, 3], [0, 1, 2, 0]] = 1.0
    layer = usd_io.rig_layer(vertices, faces, vertices[:3], weights, character="c",
                             joint_names=["section10_2", "lip up", "skull"], joint_labels=labels)
    path = usd_io.write_rig_layer(tmp_path / "rig.usda", layer)
    stage = Usd.Stage.Open(str(path))
    skel = UsdSkel.Skeleton.Get(stage, "/c/Skel")
    assert list(skel.GetJointsAttr().Get()) == ["section10_2", "lip_up", "skull"]
    assert list(skel.GetJointNamesAttr().Get()) == labels
    assert usd_io.read_rig_layer(path).joint_labels == tuple(labels)
    assert not usd_io.validate(path)


# --------------------------------------------------------------------------------------------
# preflight: validate and plan read the C3D headers


def _table1_corpus_with_a_take_lacking(tmp_path: Path, lacking: str) -> Path:
    from pipeline.formats.c3d import write_c3d
    from pipeline.formats.wav import write_wav

    rng = np.random.default_rng(0)
    takes = []
    for take_id, labels in (("T1", list(markerset.LABELS)), ("T2", [x for x in markerset.LABELS if x != lacking])):
        write_c3d(tmp_path / f"{take_id}.c3d", 500.0 + rng.normal(size=(20, len(labels), 3)), labels, 100.0)
        write_wav(tmp_path / f"{take_id}.wav", 0.1 * rng.normal(size=3200), 16000)
        takes.append({"id": take_id, "c3d": f"{take_id}.c3d", "wav": f"{take_id}.wav", "sentences": [f"S{take_id}"]})
    doc = {"corpus": "t", "sentences": [{"id": "ST1", "text": "satu"}, {"id": "ST2", "text": "dua"}],
           "takes": takes, "characters": ["human", "serpent"]}
    path = tmp_path / "corpus.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def _cli(*args: str) -> tuple[int, dict]:
    import json
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "pipeline", *args, "--json"], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    return proc.returncode, json.loads(proc.stdout)


def test_validate_names_the_take_the_character_and_the_marker_before_running(tmp_path):
    corpus = _table1_corpus_with_a_take_lacking(tmp_path, "CHIN")
    code, result = _cli("validate", "--corpus", str(corpus))
    assert code == 1
    take_errors = [e for e in result["errors"] if "takes[1].c3d (T2," in e]
    assert any("missing markers [CHIN]" in e for e in take_errors)
    for character in ("human", "serpent"):
        assert any(f"character {character!r}" in e and "['CHIN']" in e for e in take_errors), character
    assert not any("takes[0]" in e for e in result["errors"])
    code, plan = _cli("plan", "--corpus", str(corpus), "--build", str(tmp_path / "build"))
    assert code == 1 and set(plan["errors"]) == set(result["errors"])
    assert not (tmp_path / "build" / "artifacts").exists()   # nothing ran


def test_a_character_of_another_marker_set_is_named_once(tmp_path):
    from pipeline.engine.manifests import load_corpus, load_stages
    from pipeline.engine.preflight import preflight

    corpus = _table1_corpus_with_a_take_lacking(tmp_path, "CHIN")
    doc = yaml.safe_load(corpus.read_text())
    doc["characters"] = [str(_renamed_character(tmp_path, "human", roles=True))]
    corpus.write_text(yaml.safe_dump(doc))
    errors = preflight(load_corpus(corpus), load_stages()).errors
    mine = [e for e in errors if "character 'human'" in e]
    assert len(mine) == 1 and "made for another marker set" in mine[0] and "--corpus" in mine[0]


def test_the_displacement_table_keeps_each_driving_label_exactly(tmp_path):
    from pipeline.formats.table import read_table, write_table

    labels = ["section10-2", "Lip, Up \"mid\"", "Unlabeled 1"]
    path = write_table(tmp_path / "t.csv", np.array([[0.0, 1.5], [2.0, 0.25], [1.0, 1.0]]), ["a", "b", "c"], labels)
    import csv

    rows = list(csv.reader(path.read_text().splitlines()))
    assert rows[0][:3] == ["feature_point", "marker", "0"]
    assert [r[1] for r in rows[1:]] == labels                       # the csv module's reading
    names, table = read_table(path)                                 # and ours skips the column
    assert names == ["a", "b", "c"] and table.tolist() == [[0.0, 1.5], [2.0, 0.25], [1.0, 1.0]]


def test_one_file_marker_is_never_taken_for_two_labels():
    with pytest.raises(InputError, match=r"missing markers \[lip_up\]"):
        match_markers(["LIP UP", "B"], ["Lip Up", "lip_up", "B"])


def test_a_role_given_twice_is_refused(tmp_path):
    doc = yaml.safe_load(yaml.safe_dump(ARENA_LIKE))
    doc["roles"]["section14-2"] = "LIP_LO_MID"
    with pytest.raises(ManifestError, match="role 'LIP_LO_MID' is given to 'section13-2' too"):
        load_corpus(_corpus(tmp_path, doc), check_files=False, characters_dir=CHARACTERS)
