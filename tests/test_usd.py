"""USD stages: validators, UsdSkel as the skinning oracle, byte-identical reruns, movable output.

The inputs are built here: a curved 14 x 12 grid in centimetres, 6 feature points with sparse
Gaussian weights, smooth displacements, a known rigid head motion and a sine WAV. The pipeline's
deformation oracle is its own ``pipeline.characters.skinning.deform`` (``v_f = v_0 + W d_f``).
"""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from pxr import Sdf, Usd, UsdGeom, UsdMedia, UsdSkel

from pipeline.artifacts import Retargeted, Rig, SentenceClip
from pipeline.characters.skinning import deform, prune_weights
from pipeline.engine.executor import publish_item
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError, ManifestError
from pipeline.formats import usd as usd_io
from pipeline.formats.wav import read_wav, write_wav
from stages import usd as usd_stage
from stages import usd_index, usd_rig

ROOT = Path(__file__).resolve().parents[1]
CHAR = "serpent"
FPS = 25.0
SENTENCES = {"S0001": ("the quick brown fox", 14), "S0002": ("jumps over the lazy dog", 9)}
SR = 16000


def _deform(rest, weights, displacements):
    """The pipeline's own deformation, v_f = v_0 + W d_f (pipeline.characters.skinning.deform)."""
    return deform(rest, weights, displacements)


# ------------------------------------------------------------------------------ test inputs

def _rig_arrays():
    nx, ny = 14, 12
    x, y = np.meshgrid(np.linspace(-8, 8, nx), np.linspace(-10, 10, ny))
    z = 6.0 - 0.05 * (x**2 + 0.5 * y**2)
    # head-sized and near the origin, like the real meshes: USD points are float32, so the
    # 1e-5 agreement holds for coordinates up to ~50 units (float32 spacing 4e-6 there)
    verts = np.stack([x.ravel(), y.ravel() + 5.0, z.ravel()], axis=1)
    quads = [(j * nx + i, j * nx + i + 1, (j + 1) * nx + i + 1, (j + 1) * nx + i)
             for j in range(ny - 1) for i in range(nx - 1)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], dtype=np.int32)
    fv = np.array([15, 24, 60, 75, 130, 150])
    fp = verts[fv]
    dist2 = ((verts[:, None, :] - fp[None]) ** 2).sum(-1)
    w = np.exp(-dist2 / 20.0)
    w[w < 0.05] = 0.0                                   # sparse: most vertices see 1-3 joints
    w[w.sum(1) == 0, 0] = 1.0
    w = (w / w.sum(1, keepdims=True)).astype(np.float32)
    return verts, faces, fp, fv, w


def _displacements(n, k, seed):
    t = np.arange(n)[:, None, None] / FPS
    rng = np.random.default_rng(seed)
    amp, freq = rng.uniform(0.2, 1.5, (1, k, 3)), rng.uniform(1, 4, (1, k, 3))
    d = amp * np.sin(2 * np.pi * freq * t)
    d[0] = 0.0
    return d


def _head_pose(n):
    poses = np.tile(np.eye(4), (n, 1, 1))
    for f in range(n):
        a = 0.03 * f
        poses[f, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        poses[f, :3, 3] = [0.1 * f, -0.05 * f, 0.2]
    return poses


def _write_inputs(root: Path, *, max_influences: int | None = None):
    verts, faces, fp, fv, w = _rig_arrays()
    uncapped = w
    if max_influences is not None:   # capped in the rig, as the rig stage does (RigParams.max_influences)
        w = prune_weights(w, max_influences=max_influences)[0].astype(np.float32)
    names = [f"lip {i}" for i in range(len(fp) - 1)] + ["1jaw"]      # names USD must sanitise
    rig_dir = root / "rig"
    # no rigid region: static_weight 0, so the rig layer has no static joint
    Rig(rest_vertices=verts, faces=faces, feature_points=fp, weights=w, static_weight=np.zeros(len(verts)),
        feature_vertex=fv, vertex_region=np.full(len(verts), -1, np.int8), character=CHAR,
        feature_names=tuple(names), units="cm", meters_per_unit=0.01, up_axis="Y").save(rig_dir)
    retargets = {}
    for i, (sid, (_, n)) in enumerate(SENTENCES.items()):
        d = _displacements(n, len(fp), seed=i)
        ret_dir = root / "retarget" / sid
        Retargeted(displacements=d, mapped=fp[None] + d, head_pose=_head_pose(n), actor_displacements=d * 10,
                   fps=int(FPS), sentence=sid, take="T001", character=CHAR, feature_names=tuple(names)).save(ret_dir)
        retargets[sid] = ret_dir
        clip = root / "align"
        s = np.arange(int(SR * n / FPS))
        tone = (0.2 * np.sin(2 * np.pi * 220 * s / SR)).astype(np.float32)
        write_wav(clip / f"{sid}.wav", tone, SR)
        _sentence_clip(sid, n, SR).save(clip, name=f"{sid}.npz")
    return {"rig": rig_dir, "retarget": retargets, "align": root / "align",
            "arrays": {"verts": verts, "faces": faces, "fp": fp, "w": w, "w_uncapped": uncapped}}


def _sentence_clip(sid: str, n: int, audio_rate: int) -> SentenceClip:
    """The align stage's clip of a sentence (one marker, still): the USD stage reads its audio rate."""
    return SentenceClip(face=np.zeros((n, 1, 3)), head_pose=np.tile(np.eye(4), (n, 1, 1)),
                        status=np.zeros((n, 1), np.uint8), neutral_face=np.zeros((1, 3)), sentence=sid,
                        take="T001", labels=("M",), fps=int(FPS), audio_rate=audio_rate, n_frames=n)


def _publish(stage: str, artifact: Path, partition: dict, out: Path):
    manifest = yaml.safe_load((ROOT / "manifests" / "stages" / f"{stage}.yaml").read_text())
    publish_item({"artifact": str(artifact), "output_dir": str(out), "partition": partition,
                  "publish": manifest["publish"]})


def _params(stage, **over):
    """The stage's typed parameters, defaults overridden as a corpus manifest would."""
    return stage.Params.from_mapping(over, file="test", key=f"stage_parameters.{stage.__name__.split('.')[-1]}")


def _build(root: Path, *, fmt="usdc", bake=False, max_influences=None):
    """Run the three stages on the test inputs and publish them into root/out."""
    src = _write_inputs(root / "in", max_influences=max_influences)
    out = root / "out"
    art = root / "artifacts"
    rig_art = art / "usd_rig"
    rig_art.mkdir(parents=True)
    usd_rig.run_item(ItemContext(
        item=f"usd_rig/{CHAR}", stage="usd_rig", partition={"character": CHAR},
        params=_params(usd_rig, format=fmt),
        inputs={"rig": src["rig"]}, out_dir=rig_art, character={"name": CHAR}))
    _publish("usd_rig", rig_art, {"character": CHAR}, out)
    usd_dirs = []
    for sid, (text, _) in SENTENCES.items():
        d = art / "usd" / sid
        d.mkdir(parents=True)
        part = {"character": CHAR, "sentence": sid}
        usd_stage.run_item(ItemContext(
            item=f"usd/{CHAR}/{sid}", stage="usd", partition=part,
            params=_params(usd_stage, format=fmt, bake_points=bake),
            inputs={"usd_rig": rig_art, "retarget": src["retarget"][sid], "clip": src["align"]},
            out_dir=d, sentence={"id": sid, "text": text}, take={"id": "T001"},
            character={"name": CHAR}))
        _publish("usd", d, part, out)
        usd_dirs.append(d)
    idx_art = art / "usd_index"
    idx_art.mkdir()
    usd_index.run_item(ItemContext(
        item=f"usd_index/{CHAR}", stage="usd_index", partition={"character": CHAR},
        params=_params(usd_index), inputs={"usd": usd_dirs}, out_dir=idx_art,
        character={"name": CHAR}))
    _publish("usd_index", idx_art, {"character": CHAR}, out)
    return out, src


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("usd")
    out, src = _build(root)
    return out, src


def _layers(out: Path) -> list[Path]:
    return sorted(p for p in out.rglob("*") if p.suffix in {".usdc", ".usda"})


# -------------------------------------------------------------------------------------- tests

def test_published_layout(built):
    out, _ = built
    base = out / CHAR / "usd"
    expected = {"rig.usdc", "index.usda"} | {
        f"sentences/{s}{ext}" for s in SENTENCES for ext in (".anim.usdc", ".usda", ".wav")
    }
    assert {str(p.relative_to(base)) for p in base.rglob("*") if p.is_file()} == expected
    assert (base / "rig.usdc").read_bytes()[:8] == b"PXR-USDC"


def test_every_layer_passes_usd_validators(built):
    out, _ = built
    layers = _layers(out)
    assert len(layers) == 2 + 2 * len(SENTENCES)
    for path in layers:
        assert usd_io.validate(path) == [], path.name


def test_validators_catch_a_broken_stage(built, tmp_path):
    # the check above can fail: a sentence stage whose rig layer is gone does not pass
    out, _ = built
    moved = tmp_path / "out"
    shutil.copytree(out, moved)
    (moved / CHAR / "usd" / "rig.usdc").unlink()
    findings = usd_io.validate(moved / CHAR / "usd" / "sentences" / "S0001.usda")
    assert any(f["type"] == "Error" for f in findings)


@pytest.mark.parametrize("sid", list(SENTENCES))
def test_usdskel_skinning_equals_pipeline_deformation(built, sid):
    out, src = built
    a = src["arrays"]
    n = SENTENCES[sid][1]
    stage = out / CHAR / "usd" / "sentences" / f"{sid}.usda"
    points = usd_io.skinned_points(stage, f"/{CHAR}/Mesh", times=range(n))
    d = _displacements(n, len(a["fp"]), seed=list(SENTENCES).index(sid))
    expected = _deform(a["verts"], a["w"], d)
    assert points.shape == expected.shape == (n, len(a["verts"]), 3)
    np.testing.assert_allclose(points, expected, rtol=0, atol=1e-5)
    # and the motion is real: the check would fail on a still mesh
    assert np.abs(expected[1:] - expected[0]).max() > 0.1


def _select(index: Path, sid: str, tmp: Path) -> Path:
    """A stage over the index that selects sentence ``sid`` (as a session layer or a DCC would)."""
    over = tmp / f"select_{sid}.usda"
    # the same timeCodesPerSecond as the index, or USD rescales the sublayer's time samples
    over.write_text(f'#usda 1.0\n(\n    subLayers = [@{index}@]\n    timeCodesPerSecond = {FPS}\n)\n\n'
                    f'over "{CHAR}_corpus"\n{{\n'
                    f'    over "{CHAR}" (variants = {{ string sentence = "{sid}" }})\n    {{\n    }}\n}}\n')
    return over


def test_index_is_one_sentence_at_a_time(built, tmp_path):
    out, src = built
    index = out / CHAR / "usd" / "index.usda"
    stage = Usd.Stage.Open(str(index))
    root = stage.GetDefaultPrim()
    assert [c.GetName() for c in root.GetChildren()] == [CHAR]          # one prim, not one per sentence
    prim = root.GetChild(CHAR)
    variants = prim.GetVariantSets().GetVariantSet(usd_io.INDEX_VARIANT_SET)
    assert variants.GetVariantNames() == sorted(SENTENCES)
    assert variants.GetVariantSelection() == sorted(SENTENCES)[0]      # the first sentence by default
    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert [str(p.GetPath()) for p in meshes] == [f"/{CHAR}_corpus/{CHAR}/Mesh"]
    a = src["arrays"]
    for i, (sid, (text, n)) in enumerate(SENTENCES.items()):
        selected = Usd.Stage.Open(str(_select(index, sid, tmp_path)))
        prim = selected.GetPrimAtPath(f"/{CHAR}_corpus/{CHAR}")
        assert prim.GetDocumentation() == text
        assert prim.GetCustomDataByKey("sentence") == sid
        assert prim.GetCustomDataByKey("frames") == n
        assert prim.GetTypeName() == "SkelRoot"
        points = usd_io.skinned_points(_select(index, sid, tmp_path), f"/{CHAR}_corpus/{CHAR}/Mesh", times=range(n))
        expected = _deform(a["verts"], a["w"], _displacements(n, len(a["fp"]), seed=i))
        np.testing.assert_allclose(points, expected, rtol=0, atol=1e-5)
    # opened unloaded, the sentence is not read (payloads)
    unloaded = Usd.Stage.Open(str(index), Usd.Stage.LoadNone)
    assert not unloaded.GetPrimAtPath(f"/{CHAR}_corpus/{CHAR}/Mesh").IsValid()


def test_head_motion_timing_audio_and_metadata(built):
    out, _ = built
    sid, (text, n) = "S0001", SENTENCES["S0001"]
    stage = Usd.Stage.Open(str(out / CHAR / "usd" / "sentences" / f"{sid}.usda"))
    assert stage.GetTimeCodesPerSecond() == FPS
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, n - 1)
    assert UsdGeom.GetStageUpAxis(stage) == "Y"
    assert UsdGeom.GetStageMetersPerUnit(stage) == 0.01
    assert stage.GetDefaultPrim().GetName() == CHAR
    data = stage.GetRootLayer().customLayerData
    assert (data["sentence"], data["text"], data["take"]) == (sid, text, "T001")

    mesh = UsdGeom.Xformable(stage.GetPrimAtPath(f"/{CHAR}/Mesh"))
    poses = _head_pose(n)
    for f in range(n):
        world = np.array(mesh.ComputeLocalToWorldTransform(f))
        np.testing.assert_allclose(world.T, poses[f], atol=1e-12)

    anim = stage.GetPrimAtPath(f"/{CHAR}/Anim")
    assert anim.GetCustomDataByKey("text") == text
    assert len(UsdSkel.Animation(anim).GetTranslationsAttr().GetTimeSamples()) == n

    audio = UsdMedia.SpatialAudio(stage.GetPrimAtPath(f"/{CHAR}/Audio"))
    assert audio.GetStartTimeAttr().Get().GetValue() == 0.0
    assert audio.GetEndTimeAttr().Get().GetValue() == pytest.approx(n)   # the clip lasts n frames
    assert audio.GetAuralModeAttr().Get() == UsdMedia.Tokens.nonSpatial
    assert audio.GetFilePathAttr().Get().path == f"./{sid}.wav"


def test_sentence_stage_moves_with_the_folder(built, tmp_path):
    out, src = built
    moved = tmp_path / "elsewhere" / "deliverables"
    shutil.copytree(out, moved)
    path = moved / CHAR / "usd" / "sentences" / "S0001.usda"
    stage = Usd.Stage.Open(str(path))
    used = [Path(layer.realPath) for layer in stage.GetUsedLayers() if layer.realPath]
    assert all(moved in p.parents for p in used), used
    assert Path(moved / CHAR / "usd" / "rig.usdc") in used
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/{CHAR}/Mesh"))
    assert len(mesh.GetPointsAttr().Get()) == len(src["arrays"]["verts"])
    audio = UsdMedia.SpatialAudio(stage.GetPrimAtPath(f"/{CHAR}/Audio"))
    resolved = Path(audio.GetFilePathAttr().Get().resolvedPath)
    assert resolved == moved / CHAR / "usd" / "sentences" / "S0001.wav"
    assert read_wav(resolved).rate == SR
    assert usd_io.validate(path) == []


def test_rerun_is_byte_identical(built, tmp_path):
    out, _ = built
    again, _ = _build(tmp_path)
    first = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    second = {p.relative_to(again): p.read_bytes() for p in again.rglob("*") if p.is_file()}
    assert first.keys() == second.keys()
    for rel, data in first.items():
        assert data == second[rel], rel


def test_usda_format_and_baked_points(tmp_path):
    out, src = _build(tmp_path, fmt="usda", bake=True)
    base = out / CHAR / "usd"
    assert (base / "rig.usda").read_text().startswith("#usda 1.0")
    assert not (base / "rig.usdc").exists()
    stage_path = base / "sentences" / "S0001.usda"
    assert "@../rig.usda@" in stage_path.read_text()
    for path in _layers(out):
        assert usd_io.validate(path) == [], path.name
    a, n = src["arrays"], SENTENCES["S0001"][1]
    expected = _deform(a["verts"], a["w"], _displacements(n, len(a["fp"]), seed=0))
    baked = usd_io.mesh_points(stage_path, f"/{CHAR}/Baked", times=range(n))
    np.testing.assert_allclose(baked, expected, rtol=0, atol=1e-5)
    skinned = usd_io.skinned_points(stage_path, f"/{CHAR}/Mesh", times=range(n))
    np.testing.assert_allclose(skinned, expected, rtol=0, atol=1e-5)


def test_capped_rig_weights_are_the_ones_usdskel_uses(tmp_path):
    # the rig caps the influences (one home: RigParams.max_influences); usd_rig stores them as they are
    out, src = _build(tmp_path, max_influences=1, bake=True)
    a, n = src["arrays"], SENTENCES["S0001"][1]
    rig = usd_io.read_rig_layer(out / CHAR / "usd" / "rig.usdc")
    assert rig.joint_indices.shape == (len(a["verts"]), 1)
    stored = usd_io.stored_weights(rig)
    np.testing.assert_array_equal(stored, a["w"])
    assert np.abs(stored - a["w_uncapped"]).max() > 0.1         # the cap did change them
    with pytest.raises(ManifestError, match="max_influences"):   # one home: the rig stage's parameter
        _params(usd_rig, max_influences=4)
    d = _displacements(n, len(a["fp"]), seed=0)
    stage = out / CHAR / "usd" / "sentences" / "S0001.usda"
    skinned = usd_io.skinned_points(stage, f"/{CHAR}/Mesh", times=range(n))
    np.testing.assert_allclose(skinned, _deform(a["verts"], stored, d), rtol=0, atol=1e-5)
    # baked points are deformed with the weights the layer stores, so they agree with UsdSkel
    baked = usd_io.mesh_points(stage, f"/{CHAR}/Baked", times=range(n))
    np.testing.assert_allclose(baked, skinned, rtol=0, atol=1e-5)


def test_static_skull_joint_stays_at_rest(tmp_path):
    # a rig with a rigid region: the skull's weight becomes an explicit joint that never moves
    from pipeline.characters.skinning import STATIC_JOINT

    src = _write_inputs(tmp_path / "in")
    a = src["arrays"]
    skull = a["verts"][:, 1] > 12.0                              # the top rows
    static = np.where(skull, 1.0, 0.0).astype(np.float32)
    w = a["w"] * (1.0 - static)[:, None]
    dataclasses.replace(Rig.load(src["rig"]), weights=w, static_weight=static).save(src["rig"])
    rig_art, d_art = tmp_path / "usd_rig", tmp_path / "usd"
    rig_art.mkdir()
    d_art.mkdir()
    usd_rig.run_item(ItemContext(item=f"usd_rig/{CHAR}", stage="usd_rig", partition={"character": CHAR},
                                 params=usd_rig.Params(), inputs={"rig": src["rig"]}, out_dir=rig_art))
    layer = usd_io.read_rig_layer(rig_art / "rig.usdc")
    assert layer.joints[-1] == STATIC_JOINT and len(layer.joints) == len(a["fp"]) + 1
    np.testing.assert_allclose(usd_io.stored_weights(layer)[:, -1], static)
    sid, (text, n) = "S0001", SENTENCES["S0001"]
    summary = usd_stage.run_item(ItemContext(
        item=f"usd/{CHAR}/{sid}", stage="usd", partition={"character": CHAR, "sentence": sid},
        params=usd_stage.Params(), inputs={"usd_rig": rig_art, "retarget": src["retarget"][sid], "clip": src["align"]},
        out_dir=d_art, sentence={"id": sid, "text": text}))
    assert summary["n_frames"] == n and summary["take"] == "T001"
    pub = tmp_path / "out"
    _publish("usd_rig", rig_art, {"character": CHAR}, pub)
    _publish("usd", d_art, {"character": CHAR, "sentence": sid}, pub)
    points = usd_io.skinned_points(pub / CHAR / "usd" / "sentences" / f"{sid}.usda", f"/{CHAR}/Mesh",
                                   times=range(n))
    expected = _deform(a["verts"], w, _displacements(n, len(a["fp"]), seed=0))
    np.testing.assert_allclose(points, expected, rtol=0, atol=1e-5)
    np.testing.assert_allclose(points[:, skull], np.broadcast_to(a["verts"][skull], points[:, skull].shape),
                               rtol=0, atol=1e-5)


def test_sparse_weights_lossless_and_truncated():
    w = np.array([[0.5, 0.0, 0.3, 0.2], [0.0, 1.0, 0.0, 0.0], [0.25, 0.25, 0.25, 0.25]],
                 dtype=np.float32)
    idx, val = usd_io.sparse_weights(w)
    assert idx.shape == val.shape == (3, 4)
    dense = np.zeros_like(w)
    np.add.at(dense, (np.repeat(np.arange(3), 4), idx.ravel()), val.ravel())
    np.testing.assert_array_equal(dense, w)
    idx2, val2 = usd_io.sparse_weights(w, max_influences=2)
    np.testing.assert_array_equal(idx2, [[0, 2], [1, 0], [0, 1]])
    np.testing.assert_allclose(val2, [[0.625, 0.375], [1.0, 0.0], [0.5, 0.5]])
    with pytest.raises(ValueError, match="weights"):
        usd_io.sparse_weights(np.ones(4))


def test_joint_names_are_valid_and_unique():
    tokens = usd_io.joint_tokens(["lip 1", "lip_1", "1jaw", "lip 1"])
    assert tokens == ("lip_1", "lip_1_1", "_jaw", "lip_1_2")
    assert all(Sdf.Path.IsValidIdentifier(t) for t in tokens)


def test_bad_inputs_raise_named_errors(built, tmp_path):
    _, src = built
    verts, faces, fp, w = (src["arrays"][k] for k in ("verts", "faces", "fp", "w"))
    rig = usd_io.rig_layer(verts, faces, fp, w, character=CHAR,
                           joint_names=[f"f{i}" for i in range(len(fp))])
    with pytest.raises(ValueError, match=r"displacements.*\(F, 6, 3\)"):
        usd_io.anim_layer(rig, np.zeros((5, 4, 3)), None, fps=FPS, sentence="S", text="",
                          audio_path=None)
    with pytest.raises(ValueError, match="weights"):
        usd_io.rig_layer(verts, faces, fp, w[:, :3], character=CHAR,
                         joint_names=["a", "b", "c"])
    with pytest.raises(ValueError, match="path"):
        usd_io.write_rig_layer(tmp_path / "rig.usd", rig)
    rig_art = tmp_path / "rig_art"
    usd_io.write_rig_layer(rig_art / "rig.usdc", rig)
    _sentence_clip("S9", 3, SR).save(tmp_path, name="S9.npz")      # a clip with audio, its WAV missing
    with pytest.raises(InputError, match="audio clip"):
        usd_stage.run_item(ItemContext(
            item="usd/x/S9", stage="usd", partition={"character": CHAR, "sentence": "S9"},
            params=usd_stage.Params(), inputs={"usd_rig": rig_art, "retarget": src["retarget"]["S0001"],
                               "clip": tmp_path}, out_dir=tmp_path / "o",
            sentence={"id": "S9", "text": ""}))


def test_real_mesh_skinning_equals_pipeline_deformation(tmp_path):
    mesh_file = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes" / "goathead.obj"
    if not mesh_file.exists():
        pytest.skip(f"real mesh not found: {mesh_file}")
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.load(mesh_file, force="mesh", process=False)
    verts, faces = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
    rng = np.random.default_rng(7)
    fv = rng.choice(len(verts), size=33, replace=False)
    dist2 = ((verts[:, None, :] - verts[fv][None]) ** 2).sum(-1)
    w = np.exp(-dist2 / 4.0)
    w = (w / w.sum(1, keepdims=True)).astype(np.float32)         # dense: all 33 influences
    rig = usd_io.rig_layer(verts, faces, verts[fv], w, character="goat",
                           joint_names=[f"fp{i}" for i in range(33)])
    n = 20
    d = _displacements(n, 33, seed=3)
    anim = usd_io.anim_layer(rig, d, _head_pose(n), fps=FPS, sentence="S1", text="baa",
                             audio_path=None)
    usd_io.write_rig_layer(tmp_path / "rig.usdc", rig)
    usd_io.write_anim_layer(tmp_path / "s" / "S1.anim.usdc", anim)
    usd_io.write_sentence_stage(tmp_path / "s" / "S1.usda", usd_io.sentence_stage(
        anim, anim_file="./S1.anim.usdc", rig_file="../rig.usdc"))
    assert usd_io.validate(tmp_path / "s" / "S1.usda") == []
    points = usd_io.skinned_points(tmp_path / "s" / "S1.usda", "/goat/Mesh", times=range(n))
    np.testing.assert_allclose(points, _deform(verts, w, d), rtol=0, atol=1e-5)


def test_index_with_references_composes_too(built, tmp_path):
    # written into a copy: other tests compare the module's `built` tree byte for byte
    out, _ = built
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    rows = [{"sentence": sid, "text": text, "fps": FPS, "n_frames": n, "stage": f"{sid}.usda"}
            for sid, (text, n) in SENTENCES.items()]
    spec = usd_io.index_stage(rows, character=CHAR, arc="reference")
    path = copy / CHAR / "usd" / "index_refs.usda"
    usd_io.write_index_stage(path, spec)
    assert "references = @./sentences/S0001.usda@" in path.read_text()
    assert usd_io.validate(path) == []
    stage = Usd.Stage.Open(str(path), Usd.Stage.LoadNone)        # references ignore loading
    assert stage.GetPrimAtPath(f"/{spec.root}/{CHAR}/Mesh").IsValid()
    with pytest.raises(ValueError, match="arc"):
        usd_io.index_stage(rows, character=CHAR, arc="inherit")
    with pytest.raises(ValueError, match="fps"):
        usd_io.index_stage([rows[0], {**rows[1], "fps": 30.0}], character=CHAR)


def test_usdc_bytes_do_not_depend_on_the_process(built, tmp_path):
    # a fresh interpreter writes the same rig layer byte for byte (no time stamps, no hash order)
    _, src = built
    a = src["arrays"]
    np.savez(tmp_path / "a.npz", **a)
    script = (
        "import sys, numpy as np\n"
        "from pipeline.formats import usd as usd_io\n"
        "a = np.load(sys.argv[1])\n"
        "rig = usd_io.rig_layer(a['verts'], a['faces'], a['fp'], a['w'], character='c',"
        " joint_names=[f'f{i}' for i in range(len(a['fp']))])\n"
        "usd_io.write_rig_layer(sys.argv[2], rig)\n"
    )
    subprocess.run([sys.executable, "-c", script, str(tmp_path / "a.npz"),
                    str(tmp_path / "other.usdc")], check=True, cwd=ROOT)
    rig = usd_io.rig_layer(a["verts"], a["faces"], a["fp"], a["w"], character="c",
                           joint_names=[f"f{i}" for i in range(len(a["fp"]))])
    usd_io.write_rig_layer(tmp_path / "here.usdc", rig)
    assert (tmp_path / "here.usdc").read_bytes() == (tmp_path / "other.usdc").read_bytes()
