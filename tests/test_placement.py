"""Placement that is right or refuses: the facing estimate on real and shipped meshes turned every
way, sanity checks on built meshes, and the exit codes of ``character init`` / ``check``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.characters import placement
from pipeline.characters.manifest import check_character, init_character, place_character
from pipeline.errors import InputError
from pipeline.formats.mesh import load_mesh, write_ply

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "manifests" / "characters" / "meshes"
MESHES = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes"
# (path, facing, up) of every mesh, looked at (all Y up)
TRUTH = {p.stem: (p, "+Z", "+Y") for p in sorted(SHIPPED.glob("*.ply"))}
if MESHES.is_dir():
    TRUTH.update({
        "demosthenes": (MESHES / "demosthenes-low-res.obj", "+Z", "+Y"),
        "goathead": (MESHES / "goathead.obj", "-X", "+Y"),
        "mediapipe": (MESHES / "mediapipe_canonical_face_model.obj", "+Z", "+Y"),
        "penguin": (MESHES / "penguin.obj", "+Z", "+Y"),
        "spot": (MESHES / "spot.obj", "-Z", "+Y"),
    })
# the six facing axes a mesh is turned to, with an up axis across each
TURNS = [("+Z", "+Y"), ("-Z", "+Y"), ("+X", "+Y"), ("-X", "+Y"), ("+Y", "+Z"), ("-Y", "+Z")]


def _frame(facing: str, up: str) -> np.ndarray:
    f, u = placement.up_vector(facing), placement.up_vector(up)
    return np.stack([np.cross(u, f), u, f])


def turned(vertices: np.ndarray, facing: str, up: str, to_facing: str, to_up: str) -> np.ndarray:
    """The vertices rotated (an exact axis permutation) so that ``facing, up`` become ``to_*``."""
    rotation = _frame(to_facing, to_up).T @ _frame(facing, up)
    assert np.isclose(np.linalg.det(rotation), 1.0)
    return vertices @ rotation.T


def test_turning_is_a_rotation_onto_the_axes():
    v = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])  # a facing +Z, up +Y
    assert np.allclose(turned(v, "+Z", "+Y", "-X", "+Y"), [[-1, 0, 0], [0, 1, 0]])
    assert np.allclose(turned(v, "+Z", "+Y", "+Y", "+Z"), [[0, 1, 0], [0, 0, 1]])


@pytest.fixture(scope="module")
def placed(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, int]]:
    """Each mesh's feature point vertex ids, placed with its true facing given."""
    out = tmp_path_factory.mktemp("placed")
    return {name: yaml.safe_load(init_character(path, out / f"{name}.yaml", facing=facing, up=up)
                                 .read_text())["feature_points"]
            for name, (path, facing, up) in TRUTH.items()}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TRUTH))
def test_a_mesh_turned_to_each_facing_is_placed_the_same_or_refused(tmp_path, placed, name):
    path, facing, up = TRUTH[name]
    vertices, faces = load_mesh(path)
    seen = []
    for to_facing, to_up in TURNS:
        v = turned(vertices, facing, up, to_facing, to_up)
        estimate = placement.estimate_facing(v, faces, to_up)
        seen.append((to_facing, estimate.facing, estimate.confidence))
        # right, or refused with the right facing among the two best
        assert estimate.facing == to_facing or not estimate.confident, (to_facing, estimate)
        assert to_facing in (estimate.facing, estimate.runner_up), (to_facing, estimate)
        mesh = write_ply(tmp_path / f"{name}_{to_facing}.ply", v, faces)
        if estimate.confident:
            made = place_character(mesh, tmp_path / f"{name}_{to_facing}.yaml", up=to_up)
            assert made.facing == to_facing and made.facing_guessed
            assert yaml.safe_load(made.manifest.read_text())["feature_points"] == placed[name]
        else:
            with pytest.raises(InputError, match=r"give --facing [-+][XYZ] or --facing [-+][XYZ]"):
                place_character(mesh, tmp_path / f"{name}_{to_facing}.yaml", up=to_up)
            assert not (tmp_path / f"{name}_{to_facing}.yaml").exists()  # nothing written
    # the confidence is a property of the mesh, not of the way it is turned
    assert np.ptp([c for _, _, c in seen]) < 0.05, seen


def test_the_shipped_heads_are_estimated_right_and_confidently():
    for name, (path, facing, up) in TRUTH.items():
        if path.parent != SHIPPED:
            continue
        estimate = placement.estimate_facing(*load_mesh(path), up)
        assert estimate.facing == facing and estimate.confident, (name, estimate)


# --------------------------------------------------------------------------------------------
# built meshes


def _grid(n: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """A flat n x n grid in the XY plane (zero extent along Z)."""
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    vertices = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    ids = np.arange(n * n).reshape(n, n)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel()
    return vertices, np.r_[np.c_[a, b, d], np.c_[a, d, c]]


def test_a_flat_mesh_is_refused(tmp_path):
    mesh = write_ply(tmp_path / "flat.ply", *_grid())
    with pytest.raises(InputError, match=r"flat: no extent along Z") as info:
        init_character(mesh, tmp_path / "flat.yaml", facing="+Z")
    assert Path(info.value.file) == mesh.resolve()
    assert not (tmp_path / "flat.yaml").exists()


def test_a_mesh_of_few_triangles_is_refused(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    assert placement.mesh_problems(v, f) == [f"the mesh has 4 triangles; a head needs at least {placement.MIN_FACES}"]
    with pytest.raises(InputError, match="4 triangles"):
        init_character(write_ply(tmp_path / "tet.ply", v, f), tmp_path / "tet.yaml", facing="+Z")


@pytest.fixture(scope="module")
def human(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("human")
    path = init_character(SHIPPED / "human.ply", out / "human.yaml", facing="+Z")
    return path, yaml.safe_load(path.read_text())


def _manifest(folder: Path, doc: dict, mesh: Path, name: str, **changes: object) -> Path:
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump({**doc, "mesh": str(mesh), **changes}, sort_keys=False))
    return path


def test_a_face_on_the_back_is_an_error(tmp_path, human):
    _, doc = human
    v, f = load_mesh(SHIPPED / "human.ply")
    back = write_ply(tmp_path / "back.ply", v * [-1.0, 1.0, -1.0], f)  # turned 180 deg about Y
    result = check_character(_manifest(tmp_path, doc, back, "back"))  # still declared facing +Z
    assert not result["ok"]
    assert any("not on the front of the head along facing +Z" in e and "-Z" in e for e in result["errors"])
    assert any("left and right are swapped" in e for e in result["errors"])
    assert result["summary"]["facing_estimate"]["facing"] == "-Z"
    # declaring the facing it has makes it right again (the ids are the same, the head is turned)
    again = check_character(_manifest(tmp_path, doc, back, "back_declared", facing="-Z"))
    assert again["ok"], again["errors"]


def test_an_edited_facing_is_checked_against_the_feature_points(tmp_path, human):
    _, doc = human
    result = check_character(_manifest(tmp_path, doc, SHIPPED / "human.ply", "edited", facing="-Z"))
    assert not result["ok"] and any("--facing" in e for e in result["errors"])
    v, f = load_mesh(SHIPPED / "human.ply")
    down = write_ply(tmp_path / "down.ply", v * [-1.0, -1.0, 1.0], f)  # upside down, still looking along +Z
    upside = check_character(_manifest(tmp_path, doc, down, "down"))
    assert any("not below the eyes and brows along up +Y" in e for e in upside["errors"]), upside["errors"]


def test_feature_points_on_another_part_are_an_error(tmp_path, human):
    _, doc = human
    v, f = load_mesh(SHIPPED / "human.ply")
    shift = np.array([3.0 * np.ptp(v[:, 0]), 0.0, 0.0])
    two = write_ply(tmp_path / "two.ply", np.r_[v, v + shift], np.r_[f, f + len(v)])  # two heads side by side
    assert np.bincount(placement.mesh_components(*load_mesh(two))).tolist() == [len(v), len(v)]
    ok = check_character(_manifest(tmp_path, doc, two, "two"))
    assert ok["ok"], ok["errors"]  # every feature point on the first head
    moved = dict(doc["feature_points"], chin=doc["feature_points"]["chin"] + len(v))
    bad = check_character(_manifest(tmp_path, doc, two, "two_bad", feature_points=moved))
    assert any("2 separate parts" in e and "'chin'" in e for e in bad["errors"]), bad["errors"]


# --------------------------------------------------------------------------------------------
# the command line: what it prints and its exit codes


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600)


def test_check_exits_1_on_errors_and_0_with_warnings_only(tmp_path, human):
    path, doc = human
    good = _run("character", "check", str(path))
    assert good.returncode == 0, good.stdout + good.stderr
    assert "placement: facing +Z" in good.stdout and "up +Y" in good.stdout and "units cm" in good.stdout
    v, f = load_mesh(SHIPPED / "human.ply")
    back = write_ply(tmp_path / "back.ply", v * [-1.0, 1.0, -1.0], f)
    bad = _run("character", "check", str(_manifest(tmp_path, doc, back, "back")), "--json")
    assert bad.returncode == 1, bad.stdout + bad.stderr
    result = json.loads(bad.stdout)
    assert not result["ok"] and result["summary"]["facing"] == "+Z" and result["summary"]["up"] == "+Y"


@pytest.mark.skipif(not MESHES.is_dir(), reason=f"shared meshes not found at {MESHES}")
def test_init_exits_1_when_it_refuses_and_names_the_candidates(tmp_path):
    out = tmp_path / "goat.yaml"
    refused = _run("character", "init", str(MESHES / "goathead.obj"), "--out", str(out))
    assert refused.returncode == 1 and not out.exists()
    assert "cannot tell which way the face looks" in refused.stderr and "--facing -X or --facing +X" in refused.stderr
    given = _run("character", "init", str(MESHES / "goathead.obj"), "--out", str(out), "--facing", "-X", "--json")
    assert given.returncode == 0, given.stdout + given.stderr
    d = json.loads(given.stdout)
    assert (d["facing"], d["facing_guessed"], d["up"], d["units"]) == ("-X", False, "+Y", "cm")
    assert d["scale_units_per_mm"] > 0 and d["check"]["ok"]


def test_init_prints_the_estimate_units_and_scale(tmp_path):
    out = tmp_path / "human.yaml"
    run = _run("character", "init", str(SHIPPED / "human.ply"), "--out", str(out), "--up", "+Y")
    assert run.returncode == 0, run.stdout + run.stderr
    assert "facing +Z (estimated, confidence" in run.stdout and "units cm" in run.stdout and "per mm" in run.stdout
    assert "# Facing +Z estimated (confidence" in out.read_text()
    flat = _run("character", "init", str(write_ply(tmp_path / "flat.ply", *_grid())), "--out", str(tmp_path / "f.yaml"),
                "--facing", "+Z")
    assert flat.returncode == 1 and "flat" in flat.stderr
