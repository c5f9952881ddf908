"""A lab's own marker set end to end, on the real OptiTrack ARENA facial take.

The corpus declares the take's own labels (``root-1`` .. ``section14-3``, ``Unlabeled1``) with no
renaming and no roles, and no audio; two characters are made for it with ``character init
--corpus``. The run must exit 0, the cleaned C3D's labels must be byte-equal to the input's (read
by ezc3d, not by us), the USD skeletons must carry the labels, and the roles guessed from the take
must name the lips and chin where a person reading the marker positions puts them.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.artifacts import Retargeted, Rig
from pipeline.engine.planner import Selection
from pipeline.engine.runner import RunOptions, run_corpus

ROOT = Path(__file__).resolve().parents[1]
ARENA = ROOT.parent / "shared" / "data" / "c3d" / "arena-facial-sing-first-half.c3d"
MESHES = ROOT / "manifests" / "characters" / "meshes"

pytestmark = pytest.mark.skipif(not ARENA.is_file(), reason=f"real ARENA take not found at {ARENA}")


def _ezc3d_labels(path: Path) -> list[str]:
    import ezc3d

    return list(ezc3d.c3d(str(path))["parameters"]["POINT"]["LABELS"]["value"])


@pytest.fixture(scope="module")
def arena_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("arena")
    labels = _ezc3d_labels(ARENA)
    corpus = tmp / "corpus.yaml"
    corpus.write_text(yaml.safe_dump({
        "corpus": "arena",
        "sentences": [{"id": "S1", "text": "satu"}, {"id": "S2", "text": "dua"}],
        "takes": [{"id": "sing", "c3d": str(ARENA), "sentences": ["S1", "S2"], "ranges": [[0.5, 7.0], [7.5, 14.5]]}],
        "markerset": {"name": "arena", "labels": labels, "head": ["root-1", "root-2", "root-3", "root-4"],
                      "ignore": ["Unlabeled1"]},
        "characters": ["characters/human.yaml", "characters/ape.yaml"],
        "output": {"dir": "out", "fps": 25},
    }, sort_keys=False))
    inits = {}
    for name in ("human", "ape"):
        proc = subprocess.run(
            [sys.executable, "-m", "pipeline", "character", "init", str(MESHES / f"{name}.ply"),
             "--corpus", str(corpus), "--out", str(tmp / "characters" / f"{name}.yaml"), "--name", name,
             "--facing", "+Z"],
            capture_output=True, text=True, cwd=ROOT, timeout=600)
        inits[name] = proc
    validate = subprocess.run([sys.executable, "-m", "pipeline", "validate", "--corpus", str(corpus), "--json"],
                              capture_output=True, text=True, cwd=ROOT, timeout=600)
    out = io.StringIO()
    options = RunOptions(corpus=corpus, build_dir=tmp / "build", scheduler="sync",
                         selection=Selection(stages=["usd", "stats"]))
    code = run_corpus(options, out=out)
    return {"tmp": tmp, "labels": labels, "inits": inits, "validate": validate, "code": code, "text": out.getvalue()}


def test_the_take_runs_for_two_characters_with_its_own_labels(arena_run: dict) -> None:
    for name, proc in arena_run["inits"].items():
        assert proc.returncode == 0, (name, proc.stdout, proc.stderr)
    assert arena_run["validate"].returncode == 0, arena_run["validate"].stdout
    assert arena_run["code"] == 0, arena_run["text"]
    for character in ("human", "ape"):
        for sentence in ("S1", "S2"):
            assert (arena_run["tmp"] / "out" / character / "usd" / "sentences" / f"{sentence}.usda").is_file()


def test_the_cleaned_c3d_keeps_the_labels_byte_for_byte(arena_run: dict) -> None:
    cleaned = arena_run["tmp"] / "out" / "takes" / "sing.clean.c3d"
    assert _ezc3d_labels(cleaned) == arena_run["labels"]
    assert [x.encode() for x in _ezc3d_labels(cleaned)] == [x.encode() for x in _ezc3d_labels(ARENA)]
    assert "Unlabeled1" in _ezc3d_labels(cleaned) and "section10-2" in _ezc3d_labels(cleaned)


def test_usd_joints_carry_the_original_labels(arena_run: dict) -> None:
    from pxr import Usd, UsdSkel

    for character in ("human", "ape"):
        doc = yaml.safe_load((arena_run["tmp"] / "characters" / f"{character}.yaml").read_text())
        stage = Usd.Stage.Open(str(arena_run["tmp"] / "out" / character / "usd" / "rig.usdc"))
        skel = UsdSkel.Skeleton.Get(stage, f"/{character}/Skel")
        names = [str(x) for x in skel.GetJointNamesAttr().Get()]
        joints = [str(x) for x in skel.GetJointsAttr().Get()]
        assert set(doc["markers"]) <= set(names) and "section10-2" in names
        assert all(j.isidentifier() for j in joints)
        assert joints[names.index("section10-2")] == doc["markers"]["section10-2"] == "section10_2"


def test_roles_are_guessed_from_the_take_and_said(arena_run: dict) -> None:
    notes = json.loads(arena_run["validate"].stdout)["notes"]
    guessed = next(n for n in notes if n.startswith("markerset.roles guessed"))
    for pair in ("section10-2: LIP_UP_MID", "section13-2: LIP_LO_MID", "section14-2: CHIN", "section7-2: NOSE_TIP"):
        assert pair in guessed
    assert "markerset.roles guessed" in arena_run["text"]      # the run says so too


def test_the_take_is_motion_only_and_cut_at_its_ranges(arena_run: dict) -> None:
    alignment = json.loads((arena_run["tmp"] / "out" / "takes" / "sing.alignment.json").read_text())
    assert "motion_only" in alignment["flags"]
    assert [s["sentence"] for s in alignment["segments"]] == ["S1", "S2"]


@pytest.mark.parametrize("character", ["human", "ape"])
def test_the_lower_lip_moves_more_than_the_brows(arena_run: dict, character: str) -> None:
    build = arena_run["tmp"] / "build" / "artifacts"
    rig = Rig.load(next((build / "rig" / character).iterdir()))
    moved: dict[str, float] = {}
    for sentence in ("S1", "S2"):
        ret = Retargeted.load(next((build / "retarget" / character / sentence).iterdir()))
        assert np.isfinite(ret.displacements).all()
        motion = np.linalg.norm(ret.displacements, axis=2).std(axis=0)
        for label, m in zip(rig.feature_markers, motion, strict=True):
            moved[label] = max(moved.get(label, 0.0), float(m))
    assert moved["section13-2"] > moved["section1-1"] and moved["section14-2"] > moved["section2-1"]


def test_the_statistics_use_the_guessed_mouth(arena_run: dict) -> None:
    build = arena_run["tmp"] / "build" / "artifacts"
    for character in ("human", "ape"):
        stats = json.loads((next((build / "stats" / character / "S1").iterdir()) / "stats.json").read_text())
        assert stats["std"] is not None and stats["std_all_points"] is not None
        assert "section13-2" in stats["mouth"]["labels"]
        assert stats["alignment"]["confidence"] is None and stats["alignment"]["offset_ms"] is None  # not measured


def test_the_displacement_csv_names_each_driving_label_exactly(arena_run: dict) -> None:
    import csv

    build = arena_run["tmp"] / "build" / "artifacts"
    for character in ("human", "ape"):
        rig = Rig.load(next((build / "rig" / character).iterdir()))
        rows = list(csv.reader((arena_run["tmp"] / "out" / character / "stats" / "S1.displacement.csv")
                               .read_text().splitlines()))
        assert rows[0][:2] == ["feature_point", "marker"]
        assert [r[1] for r in rows[1:]] == list(rig.feature_markers)
        assert "section13-2" in [r[1] for r in rows[1:]]


def _arena_corpus(tmp: Path, **markerset: object) -> Path:
    corpus = tmp / "corpus.yaml"
    corpus.write_text(yaml.safe_dump({
        "corpus": "arena", "sentences": [{"id": "S1", "text": "satu"}],
        "takes": [{"id": "sing", "c3d": str(ARENA), "sentences": ["S1"]}],
        "markerset": {"labels": _ezc3d_labels(ARENA), "head": ["root-1", "root-2", "root-3", "root-4"],
                      "ignore": ["Unlabeled1"], **markerset},
        "characters": ["human"]}, sort_keys=False))
    return corpus


def test_declared_roles_win_and_the_others_are_still_guessed(tmp_path: Path) -> None:
    from pipeline.engine.manifests import load_corpus
    from pipeline.engine.preflight import complete_roles

    full = load_corpus(_arena_corpus(tmp_path))
    complete_roles(full)
    partial = load_corpus(_arena_corpus(tmp_path, roles={"section14-1": "JAW_L", "section14-3": "JAW_R"}))
    notes = complete_roles(partial)
    roles = partial.markerset["roles"]
    assert roles["section14-1"] == "JAW_L" and roles["section14-3"] == "JAW_R"      # declared
    assert roles["section13-2"] == full.markerset["roles"]["section13-2"] == "LIP_LO_MID"  # guessed
    assert set(partial.markerset["mouth"]) == set(full.markerset["mouth"]) | {"section14-1", "section14-3"}
    assert any("guessed" in n and "section13-2: LIP_LO_MID" in n for n in notes)


def test_align_with_the_corpus_uses_the_guessed_roles(tmp_path: Path) -> None:
    wav = ROOT.parent / "shared" / "data" / "speech" / "1114_3_15.wav"
    proc = subprocess.run([sys.executable, "-m", "pipeline", "align", str(ARENA), str(wav), "--corpus",
                           str(_arena_corpus(tmp_path)), "--json"], capture_output=True, text=True, cwd=ROOT,
                          timeout=600)
    result = json.loads(proc.stdout)
    assert "no usable mouth markers" not in result.get("error", ""), result
    assert proc.returncode == 0 and result["method"] == "xcorr"    # the mouth was found by its roles
