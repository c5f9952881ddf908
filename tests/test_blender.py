"""Blender's own USD importer on our stages, through ``pipeline/dcc/blender_import.py`` as a user runs it.

Blender runs as the PyPI ``bpy`` module in its own virtual environment (``.venv-blender`` beside
the project's ``.venv``, made by ``make test``; ``BLENDER_PYTHON`` names another interpreter): bpy
5.0.1 pins numpy < 2, which the project's environment cannot take, and a separate process keeps
Blender's USD libraries apart from usd-core's. Each test runs the script, then a probe in Blender
that writes what the saved scene holds (JSON, and evaluated vertices as float32), and compares it
with ``pxr`` here. Without a Blender interpreter the Blender tests are skipped, saying why.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from pxr import Gf, Sdf, Usd, UsdGeom, UsdMedia, UsdSkel, Vt

from pipeline.artifacts import Rig
from pipeline.dcc import blender_import
from pipeline.engine.planner import Selection
from pipeline.engine.runner import RunOptions, run_corpus
from pipeline.formats import usd as usd_io
from pipeline.formats.artifacts import load_npz
from tests.test_corpus_run import sample_corpus_in

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "pipeline" / "dcc" / "blender_import.py"
CHARACTER = "serpent"
SENTENCES = ["S0002", "S0003"]          # one take (T002): the cheapest run with two sentences
CAP = 3                                 # rig.max_influences for the run: under the default k + skull
FRAMES = (0, 17, 40)

# The probe runs inside Blender: opens the .blend, writes what the scene holds.
PROBE = r'''
import array, json, sys
from pathlib import Path
import bpy
blend, out, frames = sys.argv[1], Path(sys.argv[2]), [int(f) for f in sys.argv[3].split(",") if f]
bpy.ops.wm.open_mainfile(filepath=blend)
scene = bpy.context.scene
editor = scene.sequence_editor
info = {"fps": scene.render.fps, "fps_base": scene.render.fps_base, "frame_start": scene.frame_start,
        "frame_end": scene.frame_end, "sync_mode": scene.sync_mode, "meshes": {},
        "strips": [] if editor is None else [
            {"type": s.type, "frame_start": s.frame_start, "duration": s.frame_final_duration,
             "file": str(Path(bpy.path.abspath(s.sound.filepath)).resolve())} for s in editor.strips]}
meshes = [o for o in scene.objects if o.type == "MESH"]
for o in meshes:
    keys = o.data.shape_keys
    info["meshes"][o.name] = {
        "vertices": len(o.data.vertices), "modifiers": [m.type for m in o.modifiers],
        "influences": [sum(1 for g in v.groups if g.weight > 0) for v in o.data.vertices],
        "shape_keys": [k.name for k in keys.key_blocks] if keys else [], "key_values": {}}
for f in frames:
    scene.frame_set(f)
    graph = bpy.context.evaluated_depsgraph_get()
    for o in meshes:
        ev = o.evaluated_get(graph)
        mesh = ev.to_mesh()
        co = array.array("f", [0.0]) * (3 * len(mesh.vertices))
        mesh.vertices.foreach_get("co", co)
        (out / f"{o.name}.{f}.f32").write_bytes(co.tobytes())
        ev.to_mesh_clear()
        if o.data.shape_keys:
            info["meshes"][o.name]["key_values"][str(f)] = {k.name: k.value for k in o.data.shape_keys.key_blocks}
(out / "probe.json").write_text(json.dumps(info))
'''


def _blender_python() -> tuple[str | None, str]:
    """The interpreter that has bpy, or None and why not."""
    named = os.environ.get("BLENDER_PYTHON")
    candidate = Path(named) if named else Path(sys.prefix).with_name(".venv-blender") / "bin" / "python"
    if not candidate.exists():
        return None, (f"no Blender Python at {candidate} (make test installs bpy into .venv-blender; "
                      "BLENDER_PYTHON names another)")
    probe = subprocess.run([str(candidate), "-c", "import bpy"], capture_output=True, text=True, timeout=300)
    if probe.returncode:
        return None, f"`import bpy` fails in {candidate}: {probe.stderr.strip().splitlines()[-1:]}"
    return str(candidate), ""


BLENDER, WHY_NOT = _blender_python()
needs_blender = pytest.mark.skipif(BLENDER is None, reason=WHY_NOT)


def _in_blender(stage: Path, tmp: Path, frames: tuple[int, ...] = FRAMES) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run the script on ``stage`` as a user would (saving a .blend), then the probe on the .blend."""
    assert BLENDER is not None
    tmp.mkdir(parents=True, exist_ok=True)
    blend = tmp / "scene.blend"
    run = subprocess.run([BLENDER, str(SCRIPT), str(stage), "--save", str(blend), "--json"], capture_output=True,
                         text=True, timeout=600, cwd=tmp)
    assert run.returncode == 0, run.stderr[-2000:]
    summary = json.loads(run.stdout[run.stdout.index("{"):])
    (tmp / "probe.py").write_text(PROBE)
    probe = subprocess.run([BLENDER, str(tmp / "probe.py"), str(blend), str(tmp), ",".join(map(str, frames))],
                           capture_output=True, text=True, timeout=600, cwd=tmp)
    assert probe.returncode == 0, probe.stderr[-2000:]
    return summary, json.loads((tmp / "probe.json").read_text())


def _points(tmp: Path, mesh: str, frame: int) -> np.ndarray:
    return np.fromfile(tmp / f"{mesh}.{frame}.f32", dtype=np.float32).reshape(-1, 3)


def _skinned(stage_path: Path, mesh_path: str, frames: tuple[int, ...]) -> np.ndarray:
    """UsdSkel's answer (the skinning query, as tests/test_usd.py's oracle)."""
    return usd_io.skinned_points(stage_path, mesh_path, times=[float(f) for f in frames])


# ------------------------------------------------------------------ without Blender

def test_script_imports_only_bpy_and_the_standard_library() -> None:
    tree = ast.parse(SCRIPT.read_text())
    tops = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    tops |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert tops - set(sys.stdlib_module_names) - {"__future__"} == {"bpy"}


def test_stage_info_reads_text_and_crate_layers_as_pxr_does(tmp_path: Path) -> None:
    # a binary layer with the audio prim deep among siblings and properties, under a text stage
    sub = tmp_path / "layers"
    sub.mkdir()
    anim = Usd.Stage.CreateNew(str(sub / "anim.usdc"))
    for path in ("/Char/A/x", "/Char/A/y", "/Char/B", "/Other"):
        UsdGeom.Xform.Define(anim, path).GetPrim().CreateAttribute("note", Sdf.ValueTypeNames.String).Set("n")
    decoy = anim.DefinePrim("/Char/B/Clip")
    decoy.CreateAttribute("filePath", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("./not_audio.wav"))
    audio = UsdMedia.SpatialAudio.Define(anim, "/Char/B/Voice")
    audio.CreateFilePathAttr(Sdf.AssetPath("../clips/voice.wav"))
    audio.CreateStartTimeAttr(Sdf.TimeCode(12.5))
    audio.CreateEndTimeAttr(Sdf.TimeCode(80.0))
    anim.SetTimeCodesPerSecond(30000 / 1001)
    anim.GetRootLayer().Save()
    top = Sdf.Layer.CreateNew(str(tmp_path / "S1.usda"))
    top.subLayerPaths = ["./layers/anim.usdc"]
    top.timeCodesPerSecond, top.startTimeCode, top.endTimeCode = 30000 / 1001, 3.0, 96.0
    top.Save()
    info = blender_import.read_stage_info(tmp_path / "S1.usda")
    stage = Usd.Stage.Open(str(tmp_path / "S1.usda"))
    assert (info.fps, info.start, info.end) == (stage.GetTimeCodesPerSecond(), stage.GetStartTimeCode(),
                                                stage.GetEndTimeCode())
    voice = UsdMedia.SpatialAudio(stage.GetPrimAtPath("/Char/B/Voice"))
    assert info.audio == str(Path(voice.GetFilePathAttr().Get().resolvedPath or tmp_path / "clips/voice.wav"))
    assert info.audio_start == 12.5
    assert blender_import.read_crate(sub / "anim.usdc")["timeCodesPerSecond"] == pytest.approx(30000 / 1001)
    assert blender_import.scene_rate(30000 / 1001) == (30, pytest.approx(1.001))
    assert blender_import.scene_rate(25.0) == (25, 1.0)


def test_stage_info_refuses_what_is_not_a_sentence(tmp_path: Path) -> None:
    with pytest.raises(blender_import.StageError, match=r"missing\.usda"):
        blender_import.read_stage_info(tmp_path / "missing.usda")
    (tmp_path / "junk.usda").write_text("hello")
    with pytest.raises(blender_import.StageError, match=r"junk\.usda.*not a USD layer"):
        blender_import.read_stage_info(tmp_path / "junk.usda")
    (tmp_path / "S.usda").write_text('#usda 1.0\n(\n    subLayers = [@./gone.usdc@]\n)\n')
    with pytest.raises(blender_import.StageError, match=r"S\.usda.*gone\.usdc"):
        blender_import.read_stage_info(tmp_path / "S.usda")


# --------------------------------------------------------------------- in Blender

@pytest.fixture(scope="module")
def sample_out(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The pipeline on the sample corpus for one character and two sentences, the rig capped."""
    if BLENDER is None:
        pytest.skip(WHY_NOT)
    tmp = tmp_path_factory.mktemp("blender_corpus")
    corpus = sample_corpus_in(tmp)
    doc = yaml.safe_load(corpus.read_text())
    doc.setdefault("stage_parameters", {}).setdefault("rig", {})["max_influences"] = CAP
    corpus.write_text(yaml.safe_dump(doc, sort_keys=False))
    options = RunOptions(corpus=corpus, build_dir=tmp / "build", scheduler="sync",
                         selection=Selection(characters=[CHARACTER], stages=["usd_index"], sentences=SENTENCES))
    assert run_corpus(options, out=open(os.devnull, "w")) == 0
    rig = next((tmp / "build" / "artifacts" / "rig" / CHARACTER).glob(f"*/{Rig.FILE}"))
    return {"usd": tmp / "out" / CHARACTER / "usd", "rig": rig, "tmp": tmp}


@pytest.mark.slow
@needs_blender
def test_sentence_in_blender_plays_as_the_stage(sample_out: dict[str, Path], tmp_path: Path) -> None:
    sid = SENTENCES[0]
    stage_path = sample_out["usd"] / "sentences" / f"{sid}.usda"
    summary, scene = _in_blender(stage_path, tmp_path)
    stage = Usd.Stage.Open(str(stage_path))
    # the rate and range of the stage (Blender's importer alone leaves 24 fps)
    assert stage.GetTimeCodesPerSecond() == 25.0
    assert scene["fps"] / scene["fps_base"] == 25.0 and scene["fps"] == 25
    assert (scene["frame_start"], scene["frame_end"]) == (stage.GetStartTimeCode(), stage.GetEndTimeCode())
    # the SpatialAudio's WAV, as USD resolves it, at its start frame, as long as the clip
    audio = next(UsdMedia.SpatialAudio(p) for p in stage.Traverse() if p.IsA(UsdMedia.SpatialAudio))
    wav = Path(audio.GetFilePathAttr().Get().resolvedPath)
    assert wav.is_file() and summary["sound"]["file"] == str(wav)
    [strip] = scene["strips"]
    assert strip["type"] == "SOUND" and Path(strip["file"]) == wav
    assert strip["frame_start"] == audio.GetStartTimeAttr().Get().GetValue() == 0
    assert abs(strip["duration"] - audio.GetEndTimeAttr().Get().GetValue()) <= 1
    assert scene["sync_mode"] == "AUDIO_SYNC"
    # the mesh Blender deforms is UsdSkel's: coordinates up to ~15 cm in float32 (spacing 1e-6);
    # Blender's armature modifier works in float32 through object space and normalises by the
    # weight sum, a few ulps (3.8e-6 measured); 2e-5 is 20 ulps and far under the motion checked
    [(name, mesh)] = scene["meshes"].items()
    assert mesh["modifiers"] == ["ARMATURE"]
    want = _skinned(stage_path, f"/{CHARACTER}/Mesh", FRAMES)
    for i, frame in enumerate(FRAMES):
        np.testing.assert_allclose(_points(tmp_path, name, frame), want[i], rtol=0, atol=2e-5)
    assert np.abs(want[2] - want[1]).max() > 0.05                      # the check can fail: it moves
    # every influence the rig holds reached Blender, none over the rig's cap
    rig = Rig.load(sample_out["rig"])
    held = (rig.weights > 0).sum(axis=1) + (rig.static_weight > 0)
    assert rig.skinning["max_influences"] == CAP and held.max() == CAP
    np.testing.assert_array_equal(mesh["influences"], held)


@pytest.mark.slow
@needs_blender
def test_index_shows_one_sentence_in_blender(sample_out: dict[str, Path], tmp_path: Path) -> None:
    index = sample_out["usd"] / "index.usda"
    summary, scene = _in_blender(index, tmp_path, frames=(10,))
    assert list(scene["meshes"]) == ["Mesh"]                         # one sentence, not every one
    assert summary["objects"].count("Mesh") == 1
    stage = Usd.Stage.Open(str(index))
    prim = stage.GetPrimAtPath(f"/{CHARACTER}_corpus/{CHARACTER}")
    assert prim.GetVariantSets().GetVariantSet("sentence").GetVariantSelection() == SENTENCES[0]
    want = _skinned(index, f"{prim.GetPath()}/Mesh", (10,))[0]
    np.testing.assert_allclose(_points(tmp_path, "Mesh", 10), want, rtol=0, atol=2e-5)
    other = _skinned(sample_out["usd"] / "sentences" / f"{SENTENCES[1]}.usda", f"/{CHARACTER}/Mesh", (10,))[0]
    assert np.abs(other - want).max() > 1e-3                         # and it is the selected sentence


def _blendshape_stage(path: Path) -> None:
    """A skinned quad with one BlendShape target and animated blendShapeWeights, at 25 fps."""
    stage = Usd.Stage.CreateNew(str(path))
    stage.SetTimeCodesPerSecond(25)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(10)
    root = UsdSkel.Root.Define(stage, "/Char")
    stage.SetDefaultPrim(root.GetPrim())
    skel = UsdSkel.Skeleton.Define(stage, "/Char/Skel")
    skel.CreateJointsAttr(["j0"])
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray([Gf.Matrix4d(1.0)]))
    anim = UsdSkel.Animation.Define(stage, "/Char/Anim")
    anim.CreateJointsAttr(["j0"])
    anim.CreateTranslationsAttr().Set(Vt.Vec3fArray([Gf.Vec3f(0, 0, 0)]))
    anim.CreateRotationsAttr().Set(Vt.QuatfArray([Gf.Quatf(1)]))
    anim.CreateScalesAttr().Set(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)]))
    anim.CreateBlendShapesAttr(["smile"])
    weights = anim.CreateBlendShapeWeightsAttr()
    for t, w in ((0, 0.0), (2, 0.25), (8, 0.75), (10, 1.0)):
        weights.Set(Vt.FloatArray([w]), t)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    mesh = UsdGeom.Mesh.Define(stage, "/Char/Mesh")
    mesh.CreatePointsAttr(Vt.Vec3fArray([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]))
    mesh.CreateFaceVertexCountsAttr([4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    binding.CreateJointIndicesPrimvar(True, 1).Set([0])
    binding.CreateJointWeightsPrimvar(True, 1).Set([1.0])
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
    binding.CreateBlendShapesAttr(["smile"])
    shape = UsdSkel.BlendShape.Define(stage, "/Char/Mesh/smile")
    shape.CreateOffsetsAttr(Vt.Vec3fArray([(0, 0.5, 0), (0, 0.2, 0)]))
    shape.CreatePointIndicesAttr(Vt.IntArray([2, 3]))
    binding.CreateBlendShapeTargetsRel().SetTargets([shape.GetPath()])
    stage.GetRootLayer().Save()


@needs_blender
def test_blendshapes_become_animated_shape_keys(tmp_path: Path) -> None:
    path = tmp_path / "shapes.usda"
    _blendshape_stage(path)
    summary, scene = _in_blender(path, tmp_path / "blender", frames=(2, 8))
    assert summary["sound"] is None and scene["fps"] == 25
    mesh = scene["meshes"]["Mesh"]
    assert mesh["shape_keys"] == ["Basis", "smile"]
    assert mesh["key_values"]["2"]["smile"] == pytest.approx(0.25)
    assert mesh["key_values"]["8"]["smile"] == pytest.approx(0.75)
    rest = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], np.float32)
    offsets = np.array([(0, 0, 0), (0, 0, 0), (0, 0.5, 0), (0, 0.2, 0)], np.float32)
    for frame, weight in ((2, 0.25), (8, 0.75)):   # the shape's offsets times its weight, on the still joint
        np.testing.assert_allclose(_points(tmp_path / "blender", "Mesh", frame), rest + weight * offsets,
                                   rtol=0, atol=1e-6)


@pytest.mark.slow
@needs_blender
def test_sentence_blend_weights_in_blender(sample_out: dict[str, Path], tmp_path: Path) -> None:
    """The pipeline's own blendshape layer (the sample corpus chooses both deformers): Blender gets
    one shape key per target, keyed to the weights the weights stage solved, and deforms the mesh
    as UsdSkel's blendshape query does."""
    sid = SENTENCES[1]
    stage_path = sample_out["usd"] / "sentences" / f"{sid}.blendshapes.usda"
    _, scene = _in_blender(stage_path, tmp_path)
    weights, meta = load_npz(sample_out["tmp"] / "out" / CHARACTER / "blendshapes" / f"{sid}.weights.npz")
    [(name, mesh)] = scene["meshes"].items()
    assert mesh["shape_keys"] == ["Basis", *meta["names"]]
    for frame in FRAMES:
        got = mesh["key_values"][str(frame)]
        np.testing.assert_allclose([got[n] for n in meta["names"]], weights["weights"][frame], rtol=0, atol=1e-6)
    want = _skinned(stage_path, f"/{CHARACTER}/Mesh", FRAMES)
    for i, frame in enumerate(FRAMES):
        np.testing.assert_allclose(_points(tmp_path, name, frame), want[i], rtol=0, atol=2e-5)
    assert np.abs(want[2] - want[1]).max() > 0.05
