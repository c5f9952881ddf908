"""Blendshape targets and their USD: the generated basis, the export names, the round trip, the plan.

Oracles: the generated targets against the RBF + skinning path run frame by frame
(:func:`pipeline.characters.retargeting.retarget_clip` and
:func:`pipeline.characters.skinning.deform`), UsdSkel's own blendshape query against weights
applied by hand, and the planner's items for each ``output.deformers``.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from pipeline.characters.blendshape_rig import (
    ARKIT_NAMES,
    TargetSet,
    actor_basis,
    basis_problem,
    character_basis,
    driving_displacements,
    export_names,
    replace_targets,
    retarget_basis,
    solvable,
)
from pipeline.characters.blendshapes import solve_weights
from pipeline.characters.retargeting import retarget_clip
from pipeline.characters.skinning import deform
from pipeline.engine.manifests import PROJECT_ROOT, ManifestError, validate
from pipeline.formats import usd as usd_io

MARKERS = ("LIP_UP_MID", "LIP_LO_MID", "MOUTH_CORNER_L", "MOUTH_CORNER_R", "CHIN", "NOSE_TIP")


def _rig():
    """A curved grid with 6 feature points and smooth skinning weights (as tests/test_usd.py)."""
    nx, ny = 14, 12
    x, y = np.meshgrid(np.linspace(-8, 8, nx), np.linspace(-10, 10, ny))
    verts = np.stack([x.ravel(), y.ravel() + 5.0, (6.0 - 0.05 * (x**2 + 0.5 * y**2)).ravel()], axis=1)
    quads = [(j * nx + i, j * nx + i + 1, (j + 1) * nx + i + 1, (j + 1) * nx + i)
             for j in range(ny - 1) for i in range(nx - 1)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], dtype=np.int32)
    fv = np.array([15, 24, 60, 75, 130, 150])
    w = np.exp(-((verts[:, None] - verts[fv][None]) ** 2).sum(-1) / 20.0)
    w[w < 0.05] = 0.0
    w[w.sum(1) == 0, 0] = 1.0
    return verts, faces, verts[fv], fv, (w / w.sum(1, keepdims=True)).astype(np.float32)


def _performance(seed: int, n: int = 300):
    """An actor neutral (6 markers, mm) and n frames of smooth motion from 7 latent factors."""
    rng = np.random.default_rng(seed)
    neutral = rng.normal(0, 30, (6, 3))
    t = np.arange(n) / 100.0
    latent = np.stack([np.sin(2 * np.pi * f * t + p) for f, p in zip((1.3, 2.1, 0.7, 3.3, 1.7, 2.9, 0.45),
                                                                     range(7), strict=True)], axis=1)
    modes = rng.normal(0, 2.0, (7, 6, 3))
    return neutral, np.einsum("fl,lmc->fmc", latent, modes)


def test_the_generated_basis_reproduces_its_own_source_frames():
    """Each target is its source frame put through the RBF map and the skinning; the weights of
    a source frame are one-hot, and the blended mesh equals the RBF + skinning mesh of it."""
    verts, _, fp, _, w = _rig()
    perfs = []
    for i, take in enumerate(("T001", "T002")):
        neutral, disp = _performance(i)
        disp[5, 2] = np.nan                     # an incomplete frame is never chosen
        perfs.append((take, disp, neutral))
    basis = actor_basis(perfs, 6)
    assert basis.ids == ("pc01_min", "pc01_max", "pc02_min", "pc02_max", "pc03_min", "pc03_max")
    assert all(s.startswith("take T00") for s in basis.sources)
    offsets, feature = retarget_basis(basis, verts, fp, w, MARKERS)
    for s, source in enumerate(basis.sources):
        take, frame = source.split()[1], int(source.split()[3])
        _, disp, neutral = perfs[[p[0] for p in perfs].index(take)]
        np.testing.assert_allclose(basis.displacements[s], disp[frame])
        ret = retarget_clip(neutral[None] + disp[frame][None], neutral, MARKERS, fp, MARKERS)
        skinned = deform(verts, w, ret.displacements)[0] - verts.astype(np.float32)
        np.testing.assert_allclose(offsets[s], skinned, atol=1e-5)
        np.testing.assert_allclose(feature[s], ret.displacements[0], atol=1e-9)
    solved = solve_weights(basis.displacements, basis.displacements, method="nnls")
    np.testing.assert_allclose(solved.weights, np.eye(6), atol=1e-8)
    np.testing.assert_allclose(np.einsum("fs,svc->fvc", solved.weights, offsets), offsets, atol=1e-5)


def test_a_mix_of_basis_frames_gives_the_mix_of_their_targets_in_character_space():
    """Targets from a file (space "character"): the weights of a known mix of the targets'
    feature-point offsets are recovered, and so is the mesh."""
    verts, _, _, fv, _ = _rig()
    rng = np.random.default_rng(3)
    offsets = rng.normal(0, 0.3, (4, len(verts), 3))
    basis = character_basis(offsets, fv)
    known = np.array([[0.2, 0.0, 0.7, 0.1], [0.0, 0.5, 0.0, 0.0]])
    solved = solve_weights(np.einsum("fs,skc->fkc", known, basis), basis, method="nnls")
    np.testing.assert_allclose(solved.weights, known, atol=1e-9)
    still = offsets.copy()
    still[1][fv] = 0.0              # an eye-look shape: no feature point sees it
    b = character_basis(still, fv)
    assert solvable(b).tolist() == [True, False, True, True]
    assert basis_problem(b, ["a", "b", "c", "d"]) is None
    twin = b.copy()
    twin[3] = 2.0 * twin[0]
    assert "a and d" in basis_problem(twin, ["a", "b", "c", "d"])
    assert "no shape moves" in basis_problem(np.zeros_like(b), ["a", "b", "c", "d"])


def test_basis_refusals_name_the_cause():
    neutral, disp = _performance(0, n=4)
    with pytest.raises(ValueError, match="only 4 frames"):
        actor_basis([("T001", disp, neutral)], 6)
    with pytest.raises(ValueError, match="no take"):
        actor_basis([], 2)
    with pytest.raises(ValueError, match="lacks the driving markers"):
        driving_displacements(np.zeros((2, 2, 3)), np.zeros((2, 3)), ["A", "B"], ["A", "C"])
    with pytest.raises(ValueError, match="neutral frame lacks"):
        driving_displacements(np.zeros((2, 2, 3)), np.array([[0, 0, 0], [np.nan, 0, 0]]), ["A", "B"], ["B"])


def test_export_names_and_sculpts():
    ids = ("pc01_min", "pc01_max", "pc02_min")
    assert export_names(ids, {"pc01_max": "jawOpen"}) == ("pc01_min", "jawOpen", "pc02_min")
    with pytest.raises(ValueError, match="not shapes of this character"):
        export_names(ids, {"pc09_max": "jawOpen"})
    with pytest.raises(ValueError, match="two shapes are exported as 'pc01_min'"):
        export_names(ids, {"pc01_max": "pc01_min"})
    assert len(ARKIT_NAMES) == 52 == len(set(ARKIT_NAMES))
    targets = TargetSet(np.zeros((3, 2, 3)), np.zeros((3, 5, 3)), ids, ("a", "b", "c"), "actor")
    sculpt = np.ones((5, 3))
    out = replace_targets(targets, {"pc02_min": (sculpt, "sculpt jaw.obj")})
    np.testing.assert_array_equal(out.offsets[2], sculpt)
    assert out.sources == ("a", "b", "sculpt jaw.obj") and not targets.offsets.any()
    with pytest.raises(ValueError, match="the sculpt for pc01_min has shape"):
        replace_targets(targets, {"pc01_min": (np.ones((4, 3)), "x")})


def test_the_character_schema_takes_only_arkit_names(tmp_path):
    doc = yaml.safe_load((PROJECT_ROOT / "manifests" / "characters" / "serpent.yaml").read_text())
    doc["blendshapes"] = {"names": {"pc01_max": "jawOpen"}, "targets": "generated"}
    validate(doc, "character.schema.json", tmp_path / "serpent.yaml")
    doc["blendshapes"]["names"] = {"pc01_max": "JawOpen"}
    with pytest.raises(ManifestError, match="jawOpen"):
        validate(doc, "character.schema.json", tmp_path / "serpent.yaml")


def _shapes(verts):
    rng = np.random.default_rng(1)
    offsets = np.zeros((3, len(verts), 3))
    offsets[0, :40] = rng.normal(0, 0.5, (40, 3))      # sparse: pointIndices
    offsets[1] = rng.normal(0, 0.2, (len(verts), 3))   # dense
    offsets[2, 100] = [0.0, 0.0, 1.0]
    return offsets


def test_usd_round_trip_and_usdskel_blendshape_query(tmp_path):
    """The rig layer's BlendShapes read back as written (sparse and dense), the animation's
    blendShapeWeights drive them, and UsdSkel's own query gives rest + W offsets + skinning."""
    verts, faces, fp, _, w = _rig()
    offsets = _shapes(verts)
    rig = usd_io.rig_layer(verts, faces, fp, w, character="c", joint_names=list(MARKERS),
                           blend_shapes=["jawOpen", "pc 02", "mouthClose"], blend_offsets=offsets)
    assert rig.blend_shapes == ("jawOpen", "pc_02", "mouthClose")
    rig_path = usd_io.write_rig_layer(tmp_path / "rig.usda", rig)
    back = usd_io.read_rig_layer(rig_path)
    assert back.blend_shapes == rig.blend_shapes
    np.testing.assert_array_equal(back.blend_offsets, offsets.astype(np.float32))
    from pxr import Usd, UsdSkel

    stage = Usd.Stage.Open(str(rig_path))
    sparse = UsdSkel.BlendShape(stage.GetPrimAtPath("/c/Mesh/jawOpen"))
    assert len(sparse.GetPointIndicesAttr().Get()) == 40
    assert not UsdSkel.BlendShape(stage.GetPrimAtPath("/c/Mesh/pc_02")).GetPointIndicesAttr().HasAuthoredValue()

    n = 5
    d = np.zeros((n, len(fp), 3))
    d[:, 2, 1] = np.linspace(0, 1, n)
    bw = np.linspace(0, 1, n)[:, None] * np.array([[1.0, -0.5, 2.0]])
    anim = usd_io.anim_layer(back, d, None, fps=25, sentence="S1", text="t", audio_path=None, blend_weights=bw)
    usd_io.write_anim_layer(tmp_path / "anim.usda", anim)
    usd_io.write_sentence_stage(tmp_path / "s.usda", usd_io.sentence_stage(anim, anim_file="./anim.usda",
                                                                            rig_file="./rig.usda"))
    assert usd_io.validate(tmp_path / "s.usda") == []
    got = usd_io.skinned_points(tmp_path / "s.usda", "/c/Mesh", times=range(n))
    # linear blend skinning by translation adds W d to whatever points it is given
    by_hand = verts + np.einsum("fs,svc->fvc", bw, offsets) + (deform(verts, w, d) - verts.astype(np.float32))
    np.testing.assert_allclose(got, by_hand, atol=1e-5)
    assert np.abs(by_hand - verts).max() > 0.5
    with pytest.raises(ValueError, match="blend_weights"):
        usd_io.anim_layer(back, d, None, fps=25, sentence="S1", text="t", audio_path=None,
                          blend_weights=bw[:, :2])
    plain = usd_io.rig_layer(verts, faces, fp, w, character="c", joint_names=list(MARKERS))
    with pytest.raises(ValueError, match="no blendshapes"):
        usd_io.anim_layer(plain, d, None, fps=25, sentence="S1", text="t", audio_path=None, blend_weights=bw)


def test_the_deformers_choose_the_planned_stages(tmp_path):
    """output.deformers [skinning] plans no blendshapes or weights item, and asking for one is
    refused naming the setting; with blendshapes each character gets one and each sentence one."""
    from pipeline.engine.manifests import load_corpus, load_stages
    from pipeline.engine.planner import Selection, make_plan
    from pipeline.engine.state import StateDB

    doc = yaml.safe_load((PROJECT_ROOT / "manifests" / "corpus.yaml").read_text())
    stages = load_stages()
    plans = {}
    for name, chosen in (("skin", ["skinning"]), ("both", ["skinning", "blendshapes"])):
        doc["output"]["deformers"] = chosen
        doc["sample"]["dir"] = str(PROJECT_ROOT / "build" / "sample")
        for take in doc["takes"]:
            take["c3d"], take["wav"] = (str(PROJECT_ROOT / "manifests" / take[k]) for k in ("c3d", "wav"))
        path = tmp_path / f"{name}.yaml"
        path.write_text(yaml.safe_dump(doc, sort_keys=False))
        corpus = load_corpus(path, check_files=False)
        state = StateDB(tmp_path / name / "state.sqlite")
        try:
            plans[name] = make_plan(corpus, stages, state, build_dir=tmp_path / name,
                                    selection=Selection(characters=["serpent"]))
            if name == "skin":
                with pytest.raises(ManifestError, match=r"output\.deformers"):
                    make_plan(corpus, stages, state, build_dir=tmp_path / name,
                              selection=Selection(characters=["serpent"], stages=["weights"]))
        finally:
            state.close()
    skin = {i.split("/")[0] for i in plans["skin"].items}
    both = [i for i in plans["both"].items]
    assert "blendshapes" not in skin and "weights" not in skin and "usd" in skin
    assert sum(i.startswith("blendshapes/") for i in both) == 1
    assert sum(i.startswith("weights/") for i in both) == 10
    assert plans["both"].items["usd/serpent/S0001"].params["deformers"] == ["skinning", "blendshapes"]
    assert plans["skin"].items["usd/serpent/S0001"].params["deformers"] == ["skinning"]
    # stats reads the sentence's weights (its reconstruction error) only when they are planned
    assert plans["both"].items["stats/serpent/S0001"].inputs["weights"] == {"item": "weights/serpent/S0001",
                                                                            "optional": True}
    assert "weights" not in plans["skin"].items["stats/serpent/S0001"].inputs


@pytest.fixture(scope="module")
def serpent_rig(tmp_path_factory):
    """The shipped serpent's rig, built as the rig stage builds it."""
    from pipeline.characters.manifest import load_character
    from pipeline.characters.skinning import build_rig

    folder = tmp_path_factory.mktemp("rig")
    build_rig(load_character(PROJECT_ROOT / "manifests" / "characters" / "serpent.yaml")).save(folder)
    return folder


def _run_blendshapes(tmp_path, rig_folder, section):
    """The blendshapes stage on a copy of the serpent's manifest with ``section`` as its blendshapes."""
    from pipeline.artifacts import Blendshapes
    from pipeline.engine.item import ItemContext
    from stages import blendshapes as stage

    doc = yaml.safe_load((PROJECT_ROOT / "manifests" / "characters" / "serpent.yaml").read_text())
    doc["mesh"] = str((PROJECT_ROOT / "manifests" / "characters" / doc["mesh"]).resolve())
    doc["blendshapes"] = section
    tmp_path.mkdir(parents=True, exist_ok=True)
    manifest = tmp_path / "serpent.yaml"
    manifest.write_text(yaml.safe_dump(doc, sort_keys=False))
    out = tmp_path / "art"
    out.mkdir()
    summary = stage.run_item(ItemContext(
        item="blendshapes/serpent", stage="blendshapes", partition={"character": "serpent"},
        params=stage.Params(), inputs={"rig": rig_folder, "manifest": manifest, "clean": [], "files": []},
        out_dir=out))
    return Blendshapes.load(out), out, summary


def test_folder_targets_names_and_a_sculpt_through_the_stage(tmp_path, serpent_rig):
    """A folder of OBJ targets (the mesh's topology) becomes a "character"-space set whose basis is
    the targets at the feature points; names export under ARKit's; a sculpt replaces one target
    and the exported OBJ files read back as the targets."""
    from pipeline.artifacts import Rig
    from pipeline.formats.mesh import load_mesh, write_obj

    rig = Rig.load(serpent_rig)
    rest, faces = rig.rest_vertices, rig.faces
    rng = np.random.default_rng(7)
    known = {"jaw": rng.normal(0, 0.05, rest.shape), "smile": rng.normal(0, 0.05, rest.shape)}
    folder = tmp_path / "targets"
    folder.mkdir()
    for name, off in known.items():
        write_obj(folder / f"{name}.obj", rest + off, faces)
    sculpt = rng.normal(0, 0.05, rest.shape)
    write_obj(tmp_path / "smile_sculpt.obj", rest + sculpt, faces)
    shapes, out, summary = _run_blendshapes(tmp_path, serpent_rig, {
        "targets": "targets", "names": {"jaw": "jawOpen"}, "replace": {"smile": "smile_sculpt.obj"}})
    assert shapes.space == "character" and shapes.ids == ("jaw", "smile") and shapes.names == ("jawOpen", "smile")
    np.testing.assert_allclose(shapes.offsets[0], known["jaw"], atol=1e-6)
    np.testing.assert_allclose(shapes.offsets[1], sculpt, atol=1e-6)
    np.testing.assert_allclose(shapes.basis, shapes.offsets[:, rig.feature_vertex], atol=1e-12)
    assert summary["replaced"] == ["smile"] and shapes.sources[1] == "sculpt smile_sculpt.obj"
    back, _ = load_mesh(out / "targets" / "jawOpen.obj")
    np.testing.assert_allclose(back - rest, known["jaw"], atol=1e-6)


def test_bad_blendshape_sections_are_refused_naming_the_file(tmp_path, serpent_rig):
    from pipeline.errors import InputError

    with pytest.raises(InputError, match="no blendshape targets"):
        _run_blendshapes(tmp_path / "a", serpent_rig, {"targets": "mesh"})
    (tmp_path / "b" / "t").mkdir(parents=True)
    with pytest.raises(InputError, match="t"):
        _run_blendshapes(tmp_path / "b", serpent_rig, {"targets": "t"})
    with pytest.raises(InputError, match="no take"):
        _run_blendshapes(tmp_path / "c", serpent_rig, {"targets": "generated"})
    from pipeline.artifacts import Rig
    from pipeline.formats.mesh import write_obj

    rig = Rig.load(serpent_rig)
    folder = tmp_path / "d" / "t"
    folder.mkdir(parents=True)
    off = np.zeros_like(rig.rest_vertices)
    off[rig.feature_vertex[:3]] = 0.1
    write_obj(folder / "a.obj", rig.rest_vertices + off, rig.faces)
    write_obj(folder / "b.obj", rig.rest_vertices + 3 * off, rig.faces)     # the same shape, scaled
    with pytest.raises(InputError, match="a and b"):
        _run_blendshapes(tmp_path / "d", serpent_rig, {"targets": "t"})
