"""Shipped characters: manifests validate and check, meshes have a mouth slit, faces differ."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.characters.manifest import check_character, load_character, read_character_manifest
from pipeline.errors import ManifestError
from pipeline.formats.mesh import load_mesh
from pipeline.mocap import markerset
from pipeline.synthetic.character_meshes import (
    CHARACTER_NAMES,
    build_character,
    character_manifest,
    write_characters,
)

ROOT = Path(__file__).resolve().parents[1]
CHARACTERS = ROOT / "manifests" / "characters"


@pytest.fixture(scope="module")
def loaded():
    return {name: load_character(CHARACTERS / f"{name}.yaml") for name in CHARACTER_NAMES}


def _point(character, label):
    return character.feature_points[character.feature_markers.index(label)]


def test_six_characters_ship():
    assert set(CHARACTER_NAMES) == {"human", "tortoise", "shrew", "serpent", "goose", "ape"}
    assert sorted(p.stem for p in CHARACTERS.glob("*.yaml")) == sorted(CHARACTER_NAMES)


@pytest.mark.parametrize("name", CHARACTER_NAMES)
def test_shipped_character_checks_ok(name):
    result = check_character(CHARACTERS / f"{name}.yaml")
    assert result["ok"], result["errors"]
    assert result["errors"] == []
    assert result["summary"]["mouth_slit"] is True
    assert 5000 <= result["summary"]["vertices"] <= 25000


@pytest.mark.parametrize("name", CHARACTER_NAMES)
def test_mouth_slit_separates_the_lips(loaded, name):
    c = loaded[name]
    up, lo = c.regions["upper_lip"], c.regions["lower_lip"]
    assert len(up) > 10 and len(lo) > 10
    assert len(np.intersect1d(up, lo)) == 0
    e = np.concatenate([c.faces[:, [0, 1]], c.faces[:, [1, 2]], c.faces[:, [2, 0]]])
    across = (np.isin(e[:, 0], up) & np.isin(e[:, 1], lo)) | (
        np.isin(e[:, 0], lo) & np.isin(e[:, 1], up)
    )
    assert not across.any()
    # the lip feature points sit on their own side
    for label, vid in zip(c.feature_markers, c.feature_vertex, strict=True):
        if label in ("LIP_UP_MID", "LIP_UP_L", "LIP_UP_R"):
            assert vid in up
        if label in ("LIP_LO_MID", "LIP_LO_L", "LIP_LO_R"):
            assert vid in lo


@pytest.mark.parametrize("name", CHARACTER_NAMES)
def test_slit_is_open_in_the_mesh(name):
    g = build_character(name)
    # the two edges of the slit are distinct vertices except at the two corners
    assert len(np.intersect1d(g.upper_slit, g.lower_slit)) == 2
    e = {
        tuple(sorted(x))
        for x in np.concatenate(
            [g.faces[:, [0, 1]], g.faces[:, [1, 2]], g.faces[:, [2, 0]]]
        ).tolist()
    }
    inner_up, inner_lo = g.upper_slit[1:-1], g.lower_slit[1:-1]
    assert not any((min(a, b), max(a, b)) in e for a in inner_up for b in inner_lo)
    # moving the lower sheet down opens a hole: the mesh has boundary edges only along the slit
    counts = {}
    for f in g.faces.tolist():
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            k = (min(a, b), max(a, b))
            counts[k] = counts.get(k, 0) + 1
    boundary = {v for k, n in counts.items() if n == 1 for v in k}
    assert boundary == set(g.upper_slit.tolist()) | set(g.lower_slit.tolist())


@pytest.mark.parametrize("name", CHARACTER_NAMES)
def test_mouth_markers_mapped(loaded, name):
    c = loaded[name]
    assert set(markerset.MOUTH13) <= set(c.feature_markers)
    assert set(c.feature_markers) <= set(markerset.FACE)
    assert len(set(c.feature_vertex.tolist())) == len(c.feature_vertex)


def test_serpent_has_no_brows_human_has_every_face_marker(loaded):
    assert not set(markerset.AREAS["eyebrow"]) & set(loaded["serpent"].feature_markers)
    assert len(loaded["serpent"].regions["brows"]) == 0
    assert set(loaded["human"].feature_markers) == set(markerset.FACE)
    assert len(loaded["human"].regions["brows"]) > 0


def _ratios(c):
    width = float(np.ptp(c.vertices[:, 0]))
    corners = 0.5 * (_point(c, "MOUTH_CORNER_L") + _point(c, "MOUTH_CORNER_R"))
    mouth = float(np.linalg.norm(_point(c, "MOUTH_CORNER_L") - _point(c, "MOUTH_CORNER_R"))) / width
    snout = float(c.vertices[:, 2].max() - corners[2]) / width
    return mouth, snout


def test_faces_differ_as_specified(loaded):
    r = {name: _ratios(c) for name, c in loaded.items()}
    mouth = {k: v[0] for k, v in r.items()}
    snout = {k: v[1] for k, v in r.items()}
    assert mouth["serpent"] > 2.5 * mouth["human"]  # a serpent's wide mouth
    assert mouth["serpent"] == max(mouth.values())
    assert mouth["shrew"] < 0.5 * mouth["serpent"]  # a shrew's small mouth ...
    assert snout["shrew"] > 3.0 * snout["human"]  # ... under a long snout
    assert snout["serpent"] > 3.0 * snout["human"]
    assert snout["goose"] > 3.0 * snout["human"]  # the bill
    # tortoise: beak-like mouth hooked down at the middle, small nose
    t = loaded["tortoise"]
    assert _point(t, "LIP_UP_MID")[1] < _point(t, "MOUTH_CORNER_L")[1] - 0.5
    # goose: the bill is much flatter than it is wide
    g = loaded["goose"]
    tip = g.vertices[g.vertices[:, 2] > g.vertices[:, 2].max() - 2.0]
    assert np.ptp(tip[:, 1]) < 0.6 * np.ptp(tip[:, 0])

    # ape: the muzzle protrudes past the brow line, a human's mouth sits behind its nose bridge
    def muzzle(c):
        return float(_point(c, "LIP_UP_MID")[2] - _point(c, "NOSE_BRIDGE")[2])

    assert muzzle(loaded["ape"]) > 2.0
    assert muzzle(loaded["human"]) < 0.0


def test_coordinate_feature_points_snap_to_the_constructed_vertex(loaded):
    human = loaded["human"]
    g = build_character("human")
    for name in ("brow_l_in", "ear_r", "nose_bridge"):
        k = human.feature_names.index(name)
        assert human.snap_distance[k] < 1e-3
        assert human.feature_vertex[k] == g.feature_vertex[name.upper()]


def test_regeneration_is_deterministic(tmp_path):
    write_characters(tmp_path)
    for name in CHARACTER_NAMES:
        v_new, f_new = load_mesh(tmp_path / f"{name}.ply")
        v_old, f_old = load_mesh(CHARACTERS / "meshes" / f"{name}.ply")
        np.testing.assert_allclose(v_new, v_old, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(f_new, f_old)
        committed = yaml.safe_load((CHARACTERS / f"{name}.yaml").read_text())
        generated = character_manifest(build_character(name), mesh=f"meshes/{name}.ply")
        assert committed == generated


# ---- the schema rejects typical mistakes, naming the key path


def _variant(tmp_path, edit, name="human"):
    doc = yaml.safe_load((CHARACTERS / f"{name}.yaml").read_text())
    doc["mesh"] = str(CHARACTERS / doc["mesh"])
    edit(doc)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@pytest.mark.parametrize(
    ("edit", "key_path", "words"),
    [
        (lambda d: d.update(colour="green"), "colour", "unknown key"),
        (lambda d: d.update(meters_per_unit="cm"), "meters_per_unit", "number"),
        (lambda d: d["camera"].update(zoom=2), "camera.zoom", "unknown key"),
        (lambda d: d.update(mesh="meshes/nothing_here.ply"), "mesh", "not found"),
        (
            lambda d: d.update(roles={"CHIN": "CHINN"}),
            "roles.CHIN",
            "unknown role",
        ),
        (lambda d: d["markers"].update(CHIN="chin_point"), "markers.CHIN", "not defined"),
        (lambda d: d["feature_points"].update(chin=10**7), "feature_points.chin", "out of range"),
        (lambda d: d["regions"].update(lips="automatic"), "regions.lips", "unknown key"),
        (
            lambda d: d["regions"]["brows"].update(of=["brow_l_in", "nose_hair"]),
            "regions.brows.of[1]",
            "not defined",
        ),
    ],
)
def test_manifest_mistakes_raise_manifest_error(tmp_path, edit, key_path, words):
    path = _variant(tmp_path, edit)
    with pytest.raises(ManifestError) as info:
        load_character(path)
    assert info.value.key_path == key_path
    assert words in info.value.reason
    assert info.value.file == str(path)
    result = check_character(path)
    assert not result["ok"] and key_path in result["errors"][0]


def test_check_names_a_feature_point_off_the_surface(tmp_path):
    def lift(d):
        d["feature_points"]["brow_l_in"][2] += 3.0

    result = check_character(_variant(tmp_path, lift))
    assert not result["ok"]
    assert any("'brow_l_in'" in e and "off the surface" in e for e in result["errors"])


def test_check_flags_lips_sharing_vertices(tmp_path):
    def overlap(d):
        d["regions"]["upper_lip"] = [
            d["feature_points"]["lip_up_mid"],
            d["feature_points"]["lip_lo_mid"],
        ]
        d["regions"]["lower_lip"] = [d["feature_points"]["lip_lo_mid"]]

    result = check_character(_variant(tmp_path, overlap))
    assert not result["ok"]
    assert any("share" in e for e in result["errors"])
    assert any("lip_up_l" in e and "neither" in e for e in result["errors"])


def test_read_character_manifest_resolves_paths():
    doc = read_character_manifest(CHARACTERS / "serpent.yaml")
    assert doc["mesh"] == str((CHARACTERS / "meshes" / "serpent.ply").resolve())
    assert doc["manifest"] == str((CHARACTERS / "serpent.yaml").resolve())


def test_usd_mesh_loads_like_the_ply(tmp_path):
    from pxr import Usd, UsdGeom, Vt

    v, f = load_mesh(CHARACTERS / "meshes" / "shrew.ply")
    stage = Usd.Stage.CreateNew(str(tmp_path / "shrew.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    xf = UsdGeom.Xform.Define(stage, "/shrew")
    xf.AddTranslateOp().Set((1.0, 2.0, 3.0))
    mesh = UsdGeom.Mesh.Define(stage, "/shrew/head")
    mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(v.astype(np.float32)))
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(f), 3, dtype=np.int32)))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(f.reshape(-1).astype(np.int32)))
    stage.GetRootLayer().Save()
    path = _variant(tmp_path, lambda d: d.update(mesh=str(tmp_path / "shrew.usda")), name="shrew")
    c = load_character(path)
    np.testing.assert_allclose(c.vertices, v + np.array([1.0, 2.0, 3.0]), atol=1e-5)
    np.testing.assert_array_equal(c.faces, f)
    assert check_character(path)["ok"]


def test_init_names_the_character_after_its_manifest_file(tmp_path):
    """A corpus names a character by its manifest's file stem (and refuses a differing ``name:``):
    init's default name is that stem, so what it writes is usable as it is."""
    from pipeline.characters.manifest import init_character
    from pipeline.engine.manifests import check_character_name

    path = init_character(CHARACTERS / "meshes" / "human.ply", tmp_path / "my-head.yaml", facing="+Z")
    assert yaml.safe_load(path.read_text())["name"] == "my-head"
    check_character_name(yaml.safe_load(path.read_text()), path, path.stem)     # raises if they differ


def test_init_writes_no_camera_so_the_render_frames_the_head(tmp_path):
    from pipeline.characters.manifest import init_character
    from pipeline.rendering.camera import rig_camera

    path = init_character(CHARACTERS / "meshes" / "human.ply", tmp_path / "h.yaml", name="h", facing="+Z")
    assert "camera" not in yaml.safe_load(path.read_text())
    character = load_character(path)
    assert character.camera == {}
    # the head on a body three times its height (a koala): the body must not shrink the face
    v = character.vertices
    body = v.mean(axis=0) + (v - v.mean(axis=0)) * 3.0 - [0.0, 3.0 * float(np.ptp(v[:, 1])), 0.0]
    with_body = np.concatenate([v, body])
    head = rig_camera(character.camera, with_body, feature_points=character.feature_points, width=64, height=64)
    whole = rig_camera(character.camera, with_body, width=64, height=64)


    def extent(camera) -> float:   # how much of the image the feature points span
        p = np.c_[character.feature_points, np.ones(len(character.feature_points))] @ (
            camera.projection @ camera.view).T
        return float(np.ptp(p[:, :2] / p[:, 3:], axis=0).max())

    assert extent(head) > 2.0 * extent(whole)   # framed on the face, not the whole mesh
