"""Bring-your-own meshes: init_character places feature points on any mesh, which then checks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.characters.manifest import check_character, init_character, load_character, read_character_manifest
from pipeline.characters.placement import guess_facing
from pipeline.formats.mesh import load_mesh
from pipeline.mocap import markerset
from pipeline.synthetic.character_meshes import build_character

ROOT = Path(__file__).resolve().parents[1]
MESHES = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes"
# facing where we know it (looked at the meshes), None: let init_character guess
KNOWN = {
    "mediapipe_canonical_face_model.obj": "+Z",
    "demosthenes-low-res.obj": None,
    "goathead.obj": None,
    "penguin.obj": "+Z",
    "spot.obj": "-Z",
}


def _meshes():
    if not MESHES.is_dir():
        return []
    return sorted(
        p.name for p in MESHES.iterdir() if p.suffix.lower() in {".obj", ".ply", ".glb", ".usd"}
    )


needs_data = pytest.mark.skipif(not MESHES.is_dir(), reason=f"shared meshes not found at {MESHES}")


@needs_data
def test_every_shared_mesh_is_covered():
    assert set(_meshes()) >= set(KNOWN)


@needs_data
@pytest.mark.parametrize("mesh", _meshes() or ["none"])
def test_init_character_gives_a_character_that_checks(tmp_path, mesh):
    out = init_character(MESHES / mesh, tmp_path / "byo.yaml", facing=KNOWN.get(mesh))
    doc = read_character_manifest(out)  # validates against the schema
    assert Path(doc["mesh"]) == (MESHES / mesh).resolve()
    assert set(doc["markers"]) == set(markerset.FACE)
    assert all(isinstance(v, int) for v in doc["feature_points"].values())

    character = load_character(out)
    result = check_character(out)
    assert result["ok"], result["errors"]
    assert set(markerset.MOUTH13) <= set(character.feature_markers)
    assert len(set(character.feature_vertex.tolist())) == 33
    assert len(np.intersect1d(character.regions["upper_lip"], character.regions["lower_lip"])) == 0
    assert len(character.regions["rigid_skull"]) > 0

    # the face is laid out as a face: brows above lids above nose tip above lips above chin
    up = np.zeros(3)
    up["XYZ".index(character.up_axis)] = 1.0
    h = {
        label: float(p @ up)
        for label, p in zip(character.feature_markers, character.feature_points, strict=True)
    }
    assert h["BROW_L_MID"] > h["LID_LO_L"] > h["LIP_LO_MID"] > h["CHIN"]
    assert h["LIP_UP_MID"] > h["CHIN"]


@needs_data
def test_facing_of_a_face_mask_is_guessed():
    v, f = load_mesh(MESHES / "mediapipe_canonical_face_model.obj")
    assert guess_facing(v, f, np.array([0.0, 1.0, 0.0])) == "+Z"


@needs_data
def test_units_of_the_mediapipe_face_are_recognised(tmp_path):
    out = init_character(
        MESHES / "mediapipe_canonical_face_model.obj", tmp_path / "mp.yaml", name="mp"
    )
    doc = yaml.safe_load(out.read_text())
    assert doc["name"] == "mp"
    assert doc["units"] == "cm" and doc["meters_per_unit"] == 0.01


def test_init_character_on_a_procedural_head_lands_near_the_constructed_points(tmp_path):
    mesh = ROOT / "manifests" / "characters" / "meshes" / "human.ply"
    out = init_character(mesh, tmp_path / "human_byo.yaml", facing="+Z")
    assert check_character(out)["ok"]
    c = load_character(out)
    g = build_character("human")
    head = float(np.ptp(g.vertices[:, 1]))
    for label in ("NOSE_TIP", "CHIN", "LIP_UP_MID", "MOUTH_CORNER_L", "EAR_R"):
        placed = c.feature_points[c.feature_markers.index(label)]
        built = g.vertices[g.feature_vertex[label]]
        assert np.linalg.norm(placed - built) < 0.15 * head, label


def test_init_character_rejects_bad_options(tmp_path):
    mesh = ROOT / "manifests" / "characters" / "meshes" / "human.ply"
    with pytest.raises(ValueError, match="facing"):
        init_character(mesh, tmp_path / "x.yaml", facing="forward")
    with pytest.raises(ValueError, match="across"):
        init_character(mesh, tmp_path / "x.yaml", facing="+Y")
