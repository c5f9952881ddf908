"""The real stages on the real sample corpus, end to end, for one character.

Renders are left out here (tests/test_render.py covers them); the run goes up to the USD index
and the QA database, through the engine with the in-process scheduler.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.engine.manifests import PROJECT_ROOT
from pipeline.engine.planner import Selection
from pipeline.engine.runner import RunOptions, run_corpus
from pipeline.formats.artifacts import load_npz

CHARACTER = "serpent"
STAGES = ["usd_index", "stats", "qa"]


def sample_corpus_in(tmp: Path) -> Path:
    """manifests/corpus.yaml, with the generated takes under ``tmp`` instead of build/."""
    doc = yaml.safe_load((PROJECT_ROOT / "manifests" / "corpus.yaml").read_text())
    doc["sample"]["dir"] = "sample"
    for take in doc["takes"]:
        take["c3d"] = f"sample/takes/{take['id']}.c3d"
        take["wav"] = f"sample/takes/{take['id']}.wav"
    doc["output"]["dir"] = "out"
    path = tmp / "corpus.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def run(corpus: Path, build: Path, **selection) -> tuple[int, str]:
    out = io.StringIO()
    options = RunOptions(corpus=corpus, build_dir=build, scheduler="sync",
                         selection=Selection(characters=[CHARACTER], stages=STAGES, **selection))
    return run_corpus(options, out=out), out.getvalue()


@pytest.fixture(scope="module")
def sample_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("corpus")
    corpus = sample_corpus_in(tmp)
    code, text = run(corpus, tmp / "build")
    return {"tmp": tmp, "corpus": corpus, "code": code, "text": text}


def events(build: Path) -> list[dict]:
    return [json.loads(line) for line in (build / "runs" / "latest" / "events.jsonl").read_text().splitlines()]


def test_every_item_succeeds(sample_run: dict) -> None:
    assert sample_run["code"] == 0, sample_run["text"]
    final = [e for e in events(sample_run["tmp"] / "build") if e["event"] in ("ok", "failed", "upstream-failed")]
    assert {e["event"] for e in final} == {"ok"}
    items = {e["item"] for e in final}
    assert {f"clean/T00{i}" for i in range(1, 7)} <= items
    assert {f"retarget/{CHARACTER}/S{i:04d}" for i in range(1, 11)} <= items


def test_deliverables_are_published(sample_run: dict) -> None:
    out = sample_run["tmp"] / "out"
    for take in range(1, 7):
        assert (out / "takes" / f"T00{take}.clean.c3d").is_file()
    for s in range(1, 11):
        sid = f"S{s:04d}"
        for rel in (f"usd/sentences/{sid}.usda", f"usd/sentences/{sid}.anim.usdc",
                    f"usd/sentences/{sid}.wav", f"stats/{sid}.displacement.csv"):
            assert (out / CHARACTER / rel).is_file(), rel
    assert (out / CHARACTER / "usd" / "rig.usdc").is_file()
    assert (out / CHARACTER / "usd" / "index.usda").is_file()
    assert (out / "qa" / "stats.sqlite").is_file()


def test_usdskel_plays_what_the_pipeline_deforms(sample_run: dict) -> None:
    """UsdSkel's skinning of the published rig + animation equals the pipeline's own deformation."""
    from pxr import Usd, UsdGeom

    from pipeline.characters.skinning import deform
    from pipeline.formats import usd as usd_io

    build, out = sample_run["tmp"] / "build", sample_run["tmp"] / "out"
    sid = "S0003"
    rig_dir = next((build / "artifacts" / "rig" / CHARACTER).iterdir())
    ret_dir = next((build / "artifacts" / "retarget" / CHARACTER / sid).iterdir())
    rig, _ = load_npz(rig_dir / "rig.npz")
    ret, _ = load_npz(ret_dir / "retarget.npz")
    ours = deform(rig["rest_vertices"], rig["weights"], ret["displacements"])
    stage_path = out / CHARACTER / "usd" / "sentences" / f"{sid}.usda"
    stage = Usd.Stage.Open(str(stage_path))
    mesh = next(p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh))
    start = stage.GetStartTimeCode()
    times = [start + f for f in range(ours.shape[0])]
    theirs = usd_io.skinned_points(stage_path, str(mesh.GetPath()), times=times)
    assert theirs.shape == ours.shape
    assert np.abs(theirs - ours).max() < 1e-5 * max(1.0, np.abs(ours).max())
    assert np.abs(ours - rig["rest_vertices"][None]).max() > 1e-3      # it does move


def test_published_usd_passes_usd_validators(sample_run: dict) -> None:
    from pipeline.formats import usd as usd_io

    usd_dir = sample_run["tmp"] / "out" / CHARACTER / "usd"
    for path in [usd_dir / "rig.usdc", usd_dir / "index.usda", *sorted((usd_dir / "sentences").glob("*.usd*"))]:
        assert usd_io.validate(path) == [], path


def test_second_run_finds_everything_cached(sample_run: dict) -> None:
    code, text = run(sample_run["corpus"], sample_run["tmp"] / "build")
    assert code == 0, text
    final = [e for e in events(sample_run["tmp"] / "build") if e["event"] in ("ok", "cached", "failed")]
    ran = {e["item"] for e in final if e["event"] == "ok"}
    assert ran == {"qa/corpus"}                     # the database append runs every time
