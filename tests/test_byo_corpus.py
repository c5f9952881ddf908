"""Bring-your-own meshes through the whole engine: a user's character over each real mesh in
../shared/data/meshes is made with `character init`, named in a corpus manifest, and a sample
sentence is retargeted onto it and written as USD, exactly as for a shipped character."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.artifacts import Retargeted, Rig
from pipeline.characters.manifest import init_character
from pipeline.engine.planner import Selection
from pipeline.engine.runner import RunOptions, run_corpus
from tests.test_byo_meshes import KNOWN, MESHES, REFUSED
from tests.test_corpus_run import sample_corpus_in

PLACED = {mesh: facing for mesh, facing in KNOWN.items() if mesh not in REFUSED}  # init refuses the rest

pytestmark = pytest.mark.skipif(not MESHES.is_dir(), reason=f"shared meshes not found at {MESHES}")


@pytest.fixture(scope="module")
def byo_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("byo")
    names = []
    for mesh, facing in sorted(PLACED.items()):
        name = Path(mesh).stem.replace("-", "_")
        init_character(MESHES / mesh, tmp / "characters" / f"{name}.yaml", name=name, facing=facing)
        names.append(name)
    corpus = sample_corpus_in(tmp)
    doc = yaml.safe_load(corpus.read_text())
    doc["characters"] = [f"characters/{n}.yaml" for n in names]
    corpus.write_text(yaml.safe_dump(doc, sort_keys=False))
    out = io.StringIO()
    options = RunOptions(corpus=corpus, build_dir=tmp / "build", scheduler="sync",
                         selection=Selection(sentences=["S0002"], stages=["usd"]))
    code = run_corpus(options, out=out)
    return {"tmp": tmp, "names": names, "code": code, "text": out.getvalue()}


def test_every_real_mesh_gets_the_sentence(byo_run: dict) -> None:
    assert byo_run["code"] == 0, byo_run["text"]
    events = [json.loads(line) for line in
              (byo_run["tmp"] / "build" / "runs" / "latest" / "events.jsonl").read_text().splitlines()]
    ok = {e["item"] for e in events if e["event"] == "ok"}
    for name in byo_run["names"]:
        assert {f"rig/{name}", f"retarget/{name}/S0002", f"usd/{name}/S0002"} <= ok
        assert (byo_run["tmp"] / "out" / name / "usd" / "sentences" / "S0002.usda").is_file()


@pytest.mark.parametrize("mesh", sorted(PLACED))
def test_the_mouth_moves_and_the_skull_stays(byo_run: dict, mesh: str) -> None:
    name = Path(mesh).stem.replace("-", "_")
    build = byo_run["tmp"] / "build" / "artifacts"
    rig = Rig.load(next((build / "rig" / name).iterdir()))
    ret = Retargeted.load(next((build / "retarget" / name / "S0002").iterdir()))
    d = ret.displacements
    assert np.isfinite(d).all() and d.shape[1:] == (len(rig.feature_names), 3)
    names = rig.feature_names
    mouth = [i for i, n in enumerate(names) if n.lower() in ("lip_lo_mid", "chin")]
    brow = [i for i, n in enumerate(names) if n.lower().startswith("brow")]
    motion = np.linalg.norm(d, axis=2).max(axis=0)          # per feature point, over the sentence
    size = np.linalg.norm(rig.rest_vertices.max(0) - rig.rest_vertices.min(0))
    assert motion[mouth].max() > 1e-3 * size                 # speech moves the jaw and lower lip
    if brow:
        assert motion[brow].max() < motion[mouth].max()      # more than it moves the brows
    rows = rig.weights.sum(axis=1) + rig.static_weight
    np.testing.assert_allclose(rows, 1.0, atol=1e-5)
