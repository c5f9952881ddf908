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


def test_usdskel_plays_the_blend_weights_applied_by_hand(sample_run: dict) -> None:
    """The corpus chooses both deformers: UsdSkel's blendshape query on <S>.blendshapes.usda gives
    the rest mesh plus the weights (weights.npz) applied by hand to the targets (blendshapes.npz),
    to 1e-5; the weights are NNLS's (never negative) and the result follows the skinning's."""
    from pxr import Usd, UsdGeom

    from pipeline.characters.skinning import deform
    from pipeline.formats import usd as usd_io

    build, out = sample_run["tmp"] / "build", sample_run["tmp"] / "out"
    sid = "S0004"
    shapes, meta = load_npz(next((build / "artifacts" / "blendshapes" / CHARACTER).iterdir()) / "blendshapes.npz")
    weights, _ = load_npz(out / CHARACTER / "blendshapes" / f"{sid}.weights.npz")
    rig, _ = load_npz(next((build / "artifacts" / "rig" / CHARACTER).iterdir()) / "rig.npz")
    w = weights["weights"]
    assert w.shape[1] == shapes["offsets"].shape[0] == len(meta["names"]) > 10
    assert w.min() >= 0.0 and w.max() > 0.1
    by_hand = rig["rest_vertices"][None] + np.einsum("fs,svc->fvc", w, shapes["offsets"].astype(np.float64))
    stage_path = out / CHARACTER / "usd" / "sentences" / f"{sid}.blendshapes.usda"
    stage = Usd.Stage.Open(str(stage_path))
    mesh = next(p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh))
    times = [stage.GetStartTimeCode() + f for f in range(w.shape[0])]
    theirs = usd_io.skinned_points(stage_path, str(mesh.GetPath()), times=times)
    assert np.abs(theirs - by_hand).max() < 1e-5 * max(1.0, np.abs(by_hand).max())
    # the blendshape motion is the skinning motion, up to the basis's reach
    ret, _ = load_npz(next((build / "artifacts" / "retarget" / CHARACTER / sid).iterdir()) / "retarget.npz")
    skinned = deform(rig["rest_vertices"], rig["weights"], ret["displacements"]) - rig["rest_vertices"][None]
    blended = by_hand - rig["rest_vertices"][None]
    motion = np.linalg.norm(skinned, axis=2).mean()
    assert motion > 1e-3
    assert np.linalg.norm(blended - skinned, axis=2).mean() < 0.25 * motion
    header = (out / CHARACTER / "blendshapes" / f"{sid}.weights.csv").read_text().splitlines()[0]
    assert header.split(",") == ["frame", "time_s", *meta["names"]]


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


# -- every sample take's stages against its truth (T00x.truth.npz beside the take) -------------
# Measured on the six takes of the sample corpus: filled samples 0.08-0.43 mm RMSE (worst sample
# 1.2 mm, the first take's 1 s lip gap); the head-frame face 0.16-0.32 mm (published without head
# stabilisation, 3.7-4.7 mm); the head pose carrying the true face 0.10-0.30 mm (worst 0.74 mm);
# the offset 0.2-3.0 ms off; sentence edges 3-18 ms off.


def truth_of(sample_run: dict, take: str) -> tuple[dict, dict]:
    return load_npz(sample_run["tmp"] / "sample" / "takes" / f"{take}.truth.npz")


def clean_of(sample_run: dict, take: str):
    """The take's clean artifact made with the sample's head markers (later tests add others)."""
    from pipeline.artifacts import CleanTake
    from pipeline.mocap.markerset import HEAD

    for folder in sorted((sample_run["tmp"] / "build" / "artifacts" / "clean" / take).iterdir()):
        if (folder / "_meta.json").is_file():
            clean = CleanTake.load(folder / "clean.npz")
            if clean.head_labels == tuple(HEAD):
                return clean
    raise AssertionError(f"no clean artifact of {take} with the sample's head markers")


def alignments_of(sample_run: dict, take: str) -> list[dict]:
    """The take's alignment.json files estimated from the data (later tests add a manual one)."""
    found = []
    for folder in sorted((sample_run["tmp"] / "build" / "artifacts" / "align" / take).iterdir()):
        if (folder / "_meta.json").is_file():
            doc = json.loads((folder / "alignment.json").read_text())
            if doc["method"] != "manual":
                found.append(doc)
    assert found, f"no estimated alignment of {take}"
    return found


TAKES = [f"T00{i}" for i in range(1, 7)]


def _at_neutral(truth: dict, clean) -> np.ndarray:
    """The true head-frame face placed where ours is: at the neutral frame's head pose."""
    pose = truth["head_pose"][clean.neutral_frame]
    return truth["face_clean"] @ pose[:3, :3].T + pose[:3, 3]


def test_clean_fills_every_gap_of_every_take_near_the_true_trajectories(sample_run: dict) -> None:
    for take in TAKES:
        truth, _ = truth_of(sample_run, take)
        clean = clean_of(sample_run, take)
        gaps = truth["gap_mask"]
        assert gaps.any() and np.isfinite(clean.markers).all(), take
        err = np.linalg.norm(clean.markers - truth["clean_markers"], axis=2)
        assert np.sqrt(np.mean(err[gaps] ** 2)) < 0.6 and err[gaps].max() < 2.0, take
        # measured samples: closer to the truth than the 0.15 mm per-axis noise (0.26 mm 3-D)
        assert np.sqrt(np.mean(err[~gaps] ** 2)) < 0.25, take


def test_the_head_frame_face_is_the_true_face_and_the_pose_the_true_pose(sample_run: dict) -> None:
    """clean's face is the head-frame face at the neutral frame's pose, and its head pose moves the
    true face onto the true trajectories: a face left in actor space (head motion in it) is 4 mm off."""
    for take in TAKES:
        truth, _ = truth_of(sample_run, take)
        clean = clean_of(sample_run, take)
        face = _at_neutral(truth, clean)
        err = np.linalg.norm(clean.face - face, axis=2)
        assert np.sqrt(np.mean(err**2)) < 0.5 and err.max() < 3.0, take
        pose = clean.head_pose
        moved = np.einsum("fij,fmj->fmi", pose[:, :3, :3], face) + pose[:, None, :3, 3]
        err = np.linalg.norm(moved - truth["clean_markers"], axis=2)
        assert np.sqrt(np.mean(err**2)) < 0.45 and err.max() < 1.2, take


def test_align_finds_every_take_s_true_offset(sample_run: dict) -> None:
    for take in TAKES:
        _, meta = truth_of(sample_run, take)
        for alignment in alignments_of(sample_run, take):
            assert alignment["method"] == "xcorr" and not alignment["sync_uncertain"], take
            assert abs(alignment["offset_ms"] - meta["offset_ms"]) < 5.0, (take, alignment["offset_ms"])


def test_align_finds_every_sentence_s_true_bounds(sample_run: dict) -> None:
    for take in TAKES:
        _, meta = truth_of(sample_run, take)
        truth = np.asarray(meta["sentence_bounds"])
        for alignment in alignments_of(sample_run, take):
            segments = alignment["segments"]
            assert [s["sentence"] for s in segments] == meta["sentences"], take
            found = np.array([[s["speech_start_s"], s["speech_end_s"]] for s in segments])
            assert np.abs(found - truth).max() < 0.025, (take, found - truth)


# -- one identity on the real stages (after the complete run above) ----------------------------


def variant(sample_run: dict, name: str, change) -> Path:
    """A copy of the run's corpus manifest beside it (same takes, build and out), edited by ``change``."""
    doc = yaml.safe_load(sample_run["corpus"].read_text())
    change(doc)
    path = sample_run["tmp"] / f"{name}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def plan_of(corpus: Path, build: Path, **selection) -> dict[str, str]:
    from pipeline.engine.runner import plan_corpus

    plan, _ = plan_corpus(RunOptions(corpus=corpus, build_dir=build,
                                     selection=Selection(characters=[CHARACTER], stages=STAGES, **selection)))
    return {i.item: "cached" if i.cached else i.reason for i in plan.items.values()}


def test_a_nightly_where_one_take_offset_changes(sample_run: dict) -> None:
    """offset_ms is read by align (and stats) only: ingest and clean of that take stay cached, align
    and below run, nothing of the other takes runs."""
    build = sample_run["tmp"] / "build"
    estimated = json.loads((sample_run["tmp"] / "out" / "takes" / "T002.alignment.json").read_text())["offset_ms"]

    def set_offset(doc: dict) -> None:
        doc["takes"][1]["offset_ms"] = round(estimated) + 100

    corpus = variant(sample_run, "offset", set_offset)
    reasons = plan_of(corpus, build)
    assert reasons["ingest/T002"] == "cached" and reasons["clean/T002"] == "cached"
    assert reasons["align/T002"] == "manifest entry changed (take.offset_ms)"
    for sid in ("S0002", "S0003"):
        assert reasons[f"retarget/{CHARACTER}/{sid}"] == "runs if align/T002 changes"
        assert reasons[f"stats/{CHARACTER}/{sid}"] != "cached"
        assert reasons[f"usd/{CHARACTER}/{sid}"] != "cached"
    others = {i: r for i, r in reasons.items()
              if not any(s in i for s in ("T002", "S0002", "S0003", "usd_index/", "qa/"))}
    assert set(others.values()) == {"cached"}, others

    code, text = run(corpus, build)
    assert code == 0, text
    ran = {e["item"] for e in events(build) if e["event"] == "ok"}
    below = {f"{stage}/{CHARACTER}/{sid}" for stage in ("retarget", "stats", "usd", "weights")
             for sid in ("S0002", "S0003")}
    assert ran == {"align/T002", "qa/corpus", f"usd_index/{CHARACTER}", *below}
    alignment = json.loads((sample_run["tmp"] / "out" / "takes" / "T002.alignment.json").read_text())
    assert alignment["method"] == "manual" and alignment["offset_ms"] == round(estimated) + 100


def test_the_markerset_is_in_the_keys_of_the_stages_that_read_it(sample_run: dict) -> None:
    """clean reads markerset.head, ingest markerset.labels: a change reruns the stage that reads it."""
    build = sample_run["tmp"] / "build"
    three = ["HEAD_FL", "HEAD_FR", "HEAD_BL"]
    corpus = variant(sample_run, "head", lambda doc: doc["markerset"].update(head=three))
    reasons = plan_of(corpus, build)
    for take in range(1, 7):
        assert reasons[f"clean/T00{take}"] == "manifest entry changed (markerset.head)"
        assert reasons[f"ingest/T00{take}"] == "cached"          # it reads the labels, not the head
        if take != 2:           # the offset test above left align/T002 made with an offset
            assert reasons[f"align/T00{take}"] == f"runs if clean/T00{take} changes"
    from pipeline.engine.runner import run_corpus

    out = io.StringIO()
    code = run_corpus(RunOptions(corpus=corpus, build_dir=build, scheduler="sync",
                                 selection=Selection(characters=[CHARACTER], stages=["clean"], sentences=["S0001"])),
                      out=out)
    assert code == 0, out.getvalue()
    clean_dir = next(p for p in (build / "artifacts" / "clean" / "T001").iterdir()
                     if load_npz(p / "clean.npz")[1].get("head_labels") == three)
    assert (clean_dir / "_meta.json").is_file()

    reordered = variant(sample_run, "labels",
                        lambda doc: doc["markerset"].update(labels=doc["markerset"]["labels"][::-1]))
    assert plan_of(reordered, build)["ingest/T001"] == "manifest entry changed (markerset.labels)"


def test_output_fps_changes_the_clips_frame_count(sample_run: dict) -> None:
    build = sample_run["tmp"] / "build"
    corpus = variant(sample_run, "fps30", lambda doc: doc["output"].update(fps=30))
    from pipeline.engine.runner import plan_corpus, run_corpus

    selection = Selection(characters=[CHARACTER], stages=["align"], sentences=["S0001"])
    plan, _ = plan_corpus(RunOptions(corpus=corpus, build_dir=build, selection=selection))
    assert "align.fps = 30 (corpus output.fps)" in plan.parameters
    before = next(p for p in (build / "artifacts" / "align" / "T001").iterdir() if (p / "_meta.json").is_file())
    out = io.StringIO()
    assert run_corpus(RunOptions(corpus=corpus, build_dir=build, scheduler="sync", selection=selection), out=out) == 0
    after = next(p for p in (build / "artifacts" / "align" / "T001").iterdir()
                 if p != before and (p / "_meta.json").is_file())
    n25 = load_npz(before / "S0001.npz")[1]["n_frames"]
    n30 = load_npz(after / "S0001.npz")[1]["n_frames"]
    assert abs(n30 - n25 * 30 / 25) <= 1.5, (n25, n30)
