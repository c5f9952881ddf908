"""Bring-your-own meshes: init_character places feature points on any mesh, which then checks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.characters import placement
from pipeline.characters.manifest import check_character, init_character, load_character, read_character_manifest
from pipeline.characters.placement import guess_facing
from pipeline.errors import InputError
from pipeline.formats.mesh import load_mesh
from pipeline.mocap import markerset
from pipeline.synthetic.character_meshes import build_character

ROOT = Path(__file__).resolve().parents[1]
MESHES = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes"
# the facing of each shared mesh, looked at (estimate_facing refuses all but the mask: see test_placement)
KNOWN = {
    "mediapipe_canonical_face_model.obj": "+Z",
    "demosthenes-low-res.obj": "+Z",
    "goathead.obj": "-X",
    "penguin.obj": "+Z",
    "spot.obj": "-Z",
}
# init refuses these (the fit check, test_placement's FIT_MEASURES): why
REFUSED = {"penguin.obj": "the chin or jaw is on the neck or body"}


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
    if mesh in REFUSED:
        with pytest.raises(InputError, match=REFUSED[mesh]):
            init_character(MESHES / mesh, tmp_path / "byo.yaml", facing=KNOWN.get(mesh))
        assert not (tmp_path / "byo.yaml").exists()
        return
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


# --------------------------------------------------------------------------------------------
# character init --corpus: a lab's own marker set (the real OptiTrack ARENA take) on real meshes

ARENA = Path(__file__).resolve().parents[2] / "shared" / "data" / "c3d" / "arena-facial-sing-first-half.c3d"
needs_arena = pytest.mark.skipif(not (ARENA.is_file() and MESHES.is_dir()),
                                 reason=f"real ARENA take or shared meshes not found ({ARENA}, {MESHES})")
ARENA_HEAD = [f"root-{i}" for i in range(1, 7)]
ARENA_FACE = [f"section{s}-{k}" for s in range(1, 15) for k in (1, 2, 3)
              if k < 3 or s in (10, 13, 14)]
# the facing of each mesh, looked at (guess_facing gets demosthenes and the goat wrong)
FACING = {
    "human": (ROOT / "manifests" / "characters" / "meshes" / "human.ply", "+Z"),
    "demosthenes": (MESHES / "demosthenes-low-res.obj", "+Z"),
    "mediapipe": (MESHES / "mediapipe_canonical_face_model.obj", "+Z"),
    "goathead": (MESHES / "goathead.obj", "-X"),
}
LIP_ROLES = ("LIP_UP_MID", "LIP_LO_MID", "LIP_UP_L", "LIP_UP_R", "LIP_LO_L", "LIP_LO_R",
             "MOUTH_CORNER_L", "MOUTH_CORNER_R")


def arena_corpus(folder: Path, **markerset_keys: object) -> Path:
    """A corpus manifest over the real ARENA take, its labels exactly as the file spells them."""
    doc = {
        "corpus": "arena",
        "sentences": [{"id": "S0001", "text": "singing"}],
        "takes": [{"id": "sing", "c3d": str(ARENA), "wav": "sing.wav", "sentences": ["S0001"]}],
        "markerset": {"name": "optitrack-arena-facial", "labels": [*ARENA_HEAD, *ARENA_FACE, "Unlabeled1"],
                      "head": ARENA_HEAD, "ignore": ["Unlabeled1"], "neutral": {"take": "sing"},
                      **markerset_keys},
    }
    path = folder / "arena.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def arena_template(tmp_path_factory: pytest.TempPathFactory):
    from pipeline.characters.manifest import corpus_template

    return corpus_template(arena_corpus(tmp_path_factory.mktemp("arena")))


@needs_arena
def test_arena_template_is_the_takes_own_face_with_its_roles(arena_template):
    t = arena_template
    assert list(t.points) == ARENA_FACE  # the driving labels, exactly, in the marker set's order
    assert "frame" in t.source and ARENA.name in t.source
    for label, role in {"section7-2": "NOSE_TIP", "section10-2": "LIP_UP_MID", "section13-2": "LIP_LO_MID",
                        "section14-2": "CHIN", "section11-1": "MOUTH_CORNER_L",
                        "section12-1": "MOUTH_CORNER_R"}.items():
        assert t.roles[label] == role
    assert t.problems == ()
    # in Table 1's frame: the nose tip in front, the lips below it, the chin lowest, left at +X
    p = {t.roles[x]: np.array(t.points[x]) for x in t.roles}
    assert p["NOSE_TIP"][2] > p["LIP_UP_MID"][2] and p["NOSE_TIP"][1] > p["LIP_UP_MID"][1] > p["CHIN"][1]
    assert p["MOUTH_CORNER_L"][0] > p["MOUTH_CORNER_R"][0]


@needs_arena
def test_declared_roles_win_over_guesses(tmp_path):
    from pipeline.characters.manifest import corpus_template

    # the lab says section11-2 is a puffer and section7-2 its nose tip
    from pipeline.engine.manifests import load_corpus

    path = arena_corpus(tmp_path, roles={"section11-2": "PUFF_L", "section7-2": "NOSE_TIP"})
    t = corpus_template(path)
    assert t.roles["section11-2"] == "PUFF_L" and "section11-2" not in t.guessed
    assert "section7-2" not in t.guessed and "section10-2" in t.guessed
    assert corpus_template(load_corpus(path, check_files=False)) == t  # a loaded corpus gives the same


@needs_arena
def test_a_neutral_frame_missing_a_driving_marker_is_refused(tmp_path):
    from pipeline.characters.manifest import corpus_template
    from pipeline.errors import InputError
    from pipeline.formats.c3d import read_c3d_isolated

    data = read_c3d_isolated(ARENA)
    column = data.original_labels.index("section4-2")
    frame = int(np.flatnonzero(~data.valid[:, column])[0])
    with pytest.raises(InputError, match=r"section4-2.*missing in the neutral frame") as info:
        corpus_template(arena_corpus(tmp_path, neutral={"take": "sing", "frame": frame}))
    assert Path(info.value.file).resolve() == ARENA.resolve()


@needs_arena
@pytest.mark.parametrize("name", sorted(FACING))
def test_arena_face_lands_on_the_mesh_where_table1s_does(tmp_path, arena_template, name):
    mesh, facing = FACING[name]
    out = init_character(mesh, tmp_path / f"{name}_arena.yaml", facing=facing, template=arena_template)
    table1 = init_character(mesh, tmp_path / f"{name}_t1.yaml", facing=facing)
    doc = read_character_manifest(out)  # validates against the schema
    assert list(doc["markers"]) == ARENA_FACE
    assert doc["markers"]["section10-2"] == "section10_2"
    assert doc["roles"] == arena_template.roles
    assert len(set(doc["feature_points"].values())) == len(ARENA_FACE)
    result = check_character(out)
    assert result["ok"], result["errors"]
    character = load_character(out)  # regions by role: the lips are found from the ARENA labels' roles
    assert len(character.regions["upper_lip"]) and len(character.regions["lower_lip"])
    assert len(np.intersect1d(character.regions["upper_lip"], character.regions["lower_lip"])) == 0

    vertices, _ = load_mesh(mesh)
    t1 = yaml.safe_load(table1.read_text())
    mine = {role: vertices[doc["feature_points"][doc["markers"][label]]] for label, role in doc["roles"].items()}
    theirs = {label: vertices[vid] for label, vid in t1["feature_points"].items()}
    # Table 1 mm on this mesh: the fitted head width is Table 1's 154 mm
    per_mm = placement.fit_template(vertices, load_mesh(mesh)[1], facing=facing).scale
    far = {role: float(np.linalg.norm(mine[role] - theirs[role.lower()])) / per_mm for role in LIP_ROLES}
    assert np.median(list(far.values())) < 10.0, far
    assert max(far.values()) < 25.0, far
    # each ARENA lip marker is nearer its own Table 1 point than any other Table 1 face point but one
    names = list(theirs)
    for role in (*LIP_ROLES, "CHIN", "NOSE_TIP"):
        d = np.linalg.norm(np.array([theirs[n] for n in names]) - mine[role], axis=1)
        assert role.lower() in [names[i] for i in np.argsort(d)[:2]], (role, [names[i] for i in np.argsort(d)[:3]])


@needs_arena
def test_cli_character_init_with_a_corpus(tmp_path, capsys):
    import json

    from pipeline.cli.main import main

    corpus = arena_corpus(tmp_path)
    out = tmp_path / "human_arena.yaml"
    mesh = ROOT / "manifests" / "characters" / "meshes" / "human.ply"
    code = main(["character", "init", str(mesh), "--corpus", str(corpus), "--out", str(out),
                 "--facing", "+Z", "--name", "human_arena", "--json"])
    result = json.loads(capsys.readouterr().out)
    assert code == 0, result
    assert result["manifest"] == str(out) and result["roles"]["section13-2"] == "LIP_LO_MID"
    assert result["facing"] == "+Z" and result["facing_guessed"] is False
    doc = read_character_manifest(out)
    assert doc["name"] == "human_arena" and "section10-2" in doc["markers"]
    assert "# Guessed roles (check them):" in out.read_text()
    # without --corpus it fits Table 1, as before
    code = main(["character", "init", str(mesh), "--out", str(tmp_path / "t1.yaml"), "--facing", "+Z", "--json"])
    assert code == 0 and set(read_character_manifest(tmp_path / "t1.yaml")["markers"]) == set(markerset.FACE)
    assert json.loads(capsys.readouterr().out)["template"] == "table1"


def test_template_without_a_nose_tip_or_sizing_roles_is_refused():
    mesh = ROOT / "manifests" / "characters" / "meshes" / "human.ply"
    vertices, faces = load_mesh(mesh)
    template = {"a": (0.0, 0.0, 0.0), "b": (0.0, -30.0, 0.0), "c": (10.0, -30.0, 0.0)}
    with pytest.raises(ValueError, match="NOSE_TIP"):
        placement.fit_template(vertices, faces, facing="+Z", template=template, roles={"b": "LIP_UP_MID"})
    with pytest.raises(ValueError, match="two Table 1 roles"):
        placement.fit_template(vertices, faces, facing="+Z", template=template,
                               roles={"a": "NOSE_TIP", "b": "LIP_UP_MID"})


def test_table1_as_an_explicit_template_is_the_default_fit():
    mesh = ROOT / "manifests" / "characters" / "meshes" / "human.ply"
    vertices, faces = load_mesh(mesh)
    default = placement.fit_template(vertices, faces, facing="+Z")
    template = {label: markerset.NEUTRAL_FACE_MM[label] for label in markerset.FACE}
    explicit = placement.fit_template(vertices, faces, facing="+Z", template=template)
    assert np.allclose(default.points, explicit.points) and default.scale == explicit.scale
    # a face 20 % larger in mm is the same face on the mesh: it lands on the same points
    bigger = placement.fit_template(vertices, faces, facing="+Z",
                                    template={k: tuple(1.2 * np.array(v)) for k, v in template.items()})
    assert np.allclose(bigger.points, default.points) and np.isclose(bigger.scale * 1.2, default.scale)
    assert np.allclose(bigger.head_centre, default.head_centre)


def test_feature_point_names_are_valid_and_unique():
    import re

    names = placement.feature_point_names(["section10-2", "Lip Up", "lip-up", "LIP_UP", "9x", "ÄB"])
    assert len(set(names)) == len(names)
    assert all(re.fullmatch(r"[a-z][a-z0-9_]*", n) for n in names), names
    assert names[:2] == ["section10_2", "lip_up"]


def test_a_table1_corpus_own_face_lands_where_table1_does(tmp_path):
    from pipeline.characters.manifest import corpus_template
    from pipeline.synthetic.corpus import generate_corpus

    corpus = generate_corpus(tmp_path / "sample", n_sentences=1)  # the synthetic actor wears Table 1
    template = corpus_template(corpus)
    assert template.guessed == () and template.problems == ()  # a Table 1 label is its own role
    mesh = ROOT / "manifests" / "characters" / "meshes" / "human.ply"
    own = yaml.safe_load(init_character(mesh, tmp_path / "own.yaml", facing="+Z", template=template).read_text())
    t1 = yaml.safe_load(init_character(mesh, tmp_path / "t1.yaml", facing="+Z").read_text())
    assert own["markers"] == t1["markers"] and set(own["roles"]) == set(markerset.FACE)
    vertices, _ = load_mesh(mesh)
    d = [np.linalg.norm(vertices[own["feature_points"][k]] - vertices[t1["feature_points"][k]])
         for k in t1["feature_points"]]
    assert np.median(d) < 0.01 * np.ptp(vertices[:, 1]) and max(d) < 0.05 * np.ptp(vertices[:, 1])
