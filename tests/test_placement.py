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
# the six facing axes and the six up axes a mesh is turned to, each once
TURNS = [("+Z", "+Y"), ("-X", "-Y"), ("+X", "+Z"), ("-Y", "-Z"), ("+Y", "+X"), ("-Z", "-X")]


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
    """Each mesh's feature point vertex ids, placed with its true facing given (but those whose fit
    init refuses, FIT_MEASURES)."""
    out = tmp_path_factory.mktemp("placed")
    return {name: yaml.safe_load(init_character(path, out / f"{name}.yaml", facing=facing, up=up)
                                 .read_text())["feature_points"]
            for name, (path, facing, up) in TRUTH.items() if FIT_MEASURES[name][1] != "refused"}


def _same_vertices(vertices: np.ndarray, faces: np.ndarray, ids: dict[str, int], placed: dict[str, int]) -> None:
    """The same vertices, but for floating-point ties of the ray casts between neighbours (an edge or two apart)."""
    edge = float(np.median(np.linalg.norm(vertices[faces[:, 0]] - vertices[faces[:, 1]], axis=1)))
    same = [k for k in ids if ids[k] == placed[k]]
    apart = max(np.linalg.norm(vertices[ids[k]] - vertices[placed[k]]) for k in ids)
    assert len(same) >= 0.9 * len(ids) and apart < 2.5 * edge, (sorted(set(ids) - set(same)), apart)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TRUTH))
def test_a_mesh_turned_to_each_facing_and_up_is_placed_the_same_or_refused(tmp_path, placed, name):
    """Six turns per mesh (every facing axis once, every up axis once; three for the shipped
    heads, whose estimates the turns do not change, each 30-60 s here): the facing and up
    estimated together, and the facing alone with the up given, are right or refused; init
    places the same vertices when sure, and refuses naming the candidates (or an up no manifest
    has) when not. Never placed with a wrong facing or up."""
    path, facing, up = TRUTH[name]
    vertices, faces = load_mesh(path)
    seen = []
    # the shipped heads (16k vertices, 20-30 s a turn here) in three turns: up -Y, +Z, +X
    for to_facing, to_up in TURNS[1:3] + TURNS[4:5] if path.parent == SHIPPED else TURNS:
        v = turned(vertices, facing, up, to_facing, to_up)
        both = placement.estimate_orientation(v, faces)
        alone = both.facings[to_up]  # estimate_facing's, for the up given
        seen.append((to_facing, to_up, both.facing, both.up, both.confidence, alone.confidence))
        assert (both.facing, both.up) == (to_facing, to_up) or not both.confident, (to_facing, to_up, both)
        assert alone.facing == to_facing or not alone.confident, (to_facing, to_up, alone)
        mesh = write_ply(tmp_path / f"{name}_{to_facing}{to_up}.ply", v, faces)
        out = tmp_path / f"{name}_{to_facing}{to_up}.yaml"
        if FIT_MEASURES[name][1] == "refused" and to_up in placement.UP_AXES and (both.confident or alone.confident):
            with pytest.raises(InputError, match="the template fit is wrong"):  # the same fit, turned
                place_character(mesh, out, up=None if both.confident else to_up)
            continue
        if both.confident and to_up in placement.UP_AXES:
            made = place_character(mesh, out, up=None)
            assert (made.facing, made.up, made.facing_guessed, made.up_guessed) == (to_facing, to_up, True, True)
            _same_vertices(vertices, faces, yaml.safe_load(made.manifest.read_text())["feature_points"], placed[name])
        elif both.confident:
            with pytest.raises(InputError, match=rf"the mesh's up is \{to_up}.*turn the mesh"):
                place_character(mesh, out, up=None)
        elif to_up in placement.UP_AXES and alone.confident:  # sure of the facing once the up is given
            made = place_character(mesh, out, up=to_up)
            assert (made.facing, made.facing_guessed, made.up_guessed) == (to_facing, True, False)
            _same_vertices(vertices, faces, yaml.safe_load(made.manifest.read_text())["feature_points"], placed[name])
        else:
            with pytest.raises(InputError, match=r"cannot tell which way the face looks and which way is up: best "
                                                 r"facing [-+][XYZ] up [-+][XYZ].*then facing [-+][XYZ] up [-+][XYZ]"):
                place_character(mesh, out, up=None)
        assert out.exists() == (to_up in placement.UP_AXES and (both.confident or alone.confident))
    # the confidences are properties of the mesh, not of the way it is turned
    assert np.ptp([s[4] for s in seen]) < 0.05 and np.ptp([s[5] for s in seen]) < 0.05, seen


# the (facing, up) estimated together and the facing alone for the true up, with their
# confidences, measured on every shipped and shared mesh as it comes (the README's table):
# right and sure, or refused (below 0.25); never wrong and sure
ESTIMATES = {
    "ape": (("+Z", "+Y", 0.46), ("+Z", 0.46)),
    "goose": (("+Z", "+Y", 0.45), ("+Z", 0.60)),
    "human": (("+Z", "+Y", 0.35), ("+Z", 0.35)),
    "serpent": (("+Z", "+Y", 0.41), ("+Z", 0.41)),
    "shrew": (("+Z", "+Y", 0.73), ("+Z", 0.81)),
    "tortoise": (("+Z", "+Y", 0.27), ("+Z", 0.27)),
    "demosthenes": (("+Z", "+Y", 0.13), ("+Z", 0.13)),
    "goathead": (("-X", "+Y", 0.0), ("-X", 0.37)),   # closed: no up cue (its twin -X, -Y ties)
    "mediapipe": (("+Z", "+X", 0.0), ("+Z", 0.63)),  # a mask: its four ups tie
    "penguin": (("-Z", "+Y", 0.0), ("-Z", 0.09)),    # closed; its head is turned 25 deg from +Z
    "spot": (("-Z", "+Y", 0.0), ("-Z", 0.19)),       # closed
}


@pytest.mark.slow
def test_every_mesh_is_estimated_as_measured_right_or_refused():
    """About 30 s: each mesh once, as it comes, against the measured table above."""
    assert set(ESTIMATES) == set(TRUTH)
    for name, (path, facing, up) in TRUTH.items():
        both = placement.estimate_orientation(*load_mesh(path))
        alone = both.facings[up]
        (f2, u2, c2), (f1, c1) = ESTIMATES[name]
        assert (both.facing, both.up, alone.facing) == (f2, u2, f1), (name, both, alone)
        assert np.isclose(both.confidence, c2, atol=0.01) and np.isclose(alone.confidence, c1, atol=0.01), name
        assert (both.facing, both.up) == (facing, up) or not both.confident, (name, both)
        assert alone.facing == facing or not alone.confident, (name, alone)


def _closed_slit(name: str) -> tuple[np.ndarray, np.ndarray]:
    """A shipped head with its mouth slit closed (the lower lip's edge welded to the upper's)."""
    from pipeline.synthetic.character_meshes import build_character

    head = build_character(name)
    weld = np.arange(len(head.vertices))
    weld[head.lower_slit] = head.upper_slit
    f = weld[head.faces]
    return head.vertices, f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]


def test_a_closed_head_is_never_sure_of_its_up_and_a_bust_cut_tells_it():
    v, f = _closed_slit("ape")  # closed, the ape turned upside down was sure of it by the facing cues alone
    for vertices in (v, v * [-1.0, -1.0, 1.0]):
        both = placement.estimate_orientation(vertices, f)
        assert both.confidence == 0.0 and {both.up, both.runner_up[1]} == {"+Y", "-Y"}, both
        assert both.facing == both.runner_up[0] == "+Z" and both.facings["+Y"].facing == "+Z"
    # cut below the chin (a bust's cut, a wide hole opening downwards): sure, either way up
    keep = (v[f][:, :, 1] > v[:, 1].min() + 0.15 * np.ptp(v[:, 1])).all(1)
    for vertices, up in ((v, "+Y"), (v * [-1.0, -1.0, 1.0], "-Y")):
        both = placement.estimate_orientation(vertices, f[keep])
        assert (both.facing, both.up) == ("+Z", up) and both.confident and both.cues["up_margin"] > 1.0, both


def test_a_head_upside_down_is_refused_with_what_to_do(tmp_path):
    v, f = load_mesh(SHIPPED / "human.ply")
    down = v * [-1.0, -1.0, 1.0]  # turned 180 deg about Z: up -Y, still looking along +Z
    both = placement.estimate_orientation(down, f)
    assert (both.facing, both.up) == ("+Z", "-Y") and both.confident, both
    with pytest.raises(InputError, match=r"the mesh's up is -Y \(facing \+Z.*turn the mesh so that its up is \+Y "
                                         r"or \+Z.*or give --up \+Y or --up \+Z"):
        place_character(write_ply(tmp_path / "down.ply", down, f), tmp_path / "down.yaml", up=None)
    assert not (tmp_path / "down.yaml").exists()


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
    assert any("the mesh's up looks like -Y (facing +Z, confidence 0.35), the manifest says up +Y" in w
               for w in upside["warnings"]), upside["warnings"]
    assert upside["summary"]["orientation_estimate"]["up"] == "-Y"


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
# the fit: a face crowded onto a bill, or its chin on the body, is refused; a stretched one warned

# fit_measures of Table 1's face placed by init's steps on every mesh, with its orientation
# (TRUTH): eye band, chin drop, elongation; and what fit_problems says (looked at on the sheets)
FIT_MEASURES = {
    "ape": ((0.375, 0.082, 0.947), "placed"),
    "goose": ((0.182, 0.056, 0.717), "refused"),     # every point on the tip of the bill
    "human": ((0.436, 0.37, 0.831), "placed"),
    "serpent": ((0.266, -0.024, 0.791), "placed"),
    "shrew": ((0.008, np.nan, -0.069), "refused"),   # a scrambled ring on the tip of the snout
    "tortoise": ((0.436, 0.173, 0.904), "placed"),
    "demosthenes": ((0.403, 0.562, 0.803), "placed"),
    "goathead": ((0.28, 0.4, 1.335), "warned"),      # eyes and orbits on the forehead
    "mediapipe": ((0.407, 0.514, 0.982), "placed"),
    "penguin": ((0.372, 2.843, 0.475), "refused"),   # jaw and chin on the body
    "spot": ((0.461, 0.21, 0.888), "placed"),
}


def _fit_verdict(measures: dict[str, float | None]) -> str:
    errors, warnings = placement.fit_problems(measures)
    return "refused" if errors else "warned" if warnings else "placed"


def test_the_fit_measures_tell_the_wrong_placements_from_the_right_ones():
    """Init's fit on every mesh as measured (FIT_MEASURES), and the shipped characters' own
    (built) feature points, side eyes and all, pass."""
    from pipeline.characters.manifest import load_character
    from pipeline.formats import mesh as mesh_io

    seen = {}
    for name, (path, facing, up) in TRUTH.items():
        v, f = load_mesh(path)
        fit = placement.fit_template(v, f, facing=facing, up=up)
        locations, ray = mesh_io.ray_hits(v, f, fit.points + fit.reach * fit.directions, -fit.directions)
        snapped = placement.choose_hits(fit, locations, ray, mesh_io.closest_points(v, f, fit.points)[0])
        names = placement.feature_point_names(fit.labels)
        ids = placement.assign_vertices(v, snapped, names)
        m = placement.fit_measures(v, f, np.array([ids[n] for n in names]), fit.labels, facing=facing, up=up)
        seen[name] = (tuple(np.nan if x is None else x for x in m.values()), _fit_verdict(m))
    for name, (measures, verdict) in FIT_MEASURES.items():
        if name in seen:
            np.testing.assert_allclose(seen[name][0], measures, atol=0.01, err_msg=name)
            assert seen[name][1] == verdict, (name, seen[name])
    for path in sorted((ROOT / "manifests" / "characters").glob("*.yaml")):
        c = load_character(path)
        m = placement.fit_measures(c.vertices, c.faces, c.feature_vertex, c.roles, facing=c.facing,
                                   up="+" + c.up_axis)
        assert _fit_verdict(m) == "placed", (path.name, m)


def test_the_fit_measures_do_not_change_when_the_mesh_is_turned_or_scaled(human):
    _, doc = human
    v, f = load_mesh(SHIPPED / "human.ply")
    ids = np.array([doc["feature_points"][doc["markers"][x]] for x in doc["markers"]])
    roles = list(doc["markers"])
    before = placement.fit_measures(v, f, ids, roles, facing="+Z", up="+Y")
    after = placement.fit_measures(100.0 * turned(v, "+Z", "+Y", "-X", "+Z"), f, ids, roles, facing="-X", up="+Z")
    assert before == after and before["eye_band"] > placement.EYE_BAND_MIN


def test_a_chin_on_the_body_is_an_error_and_init_refuses_a_crowded_face(tmp_path, human):
    _, doc = human
    v, f = load_mesh(SHIPPED / "human.ply")
    body = 2.0 * v - [0.0, 2.0 * np.ptp(v[:, 1]), 0.0]  # a body twice the head's size below it
    mesh = write_ply(tmp_path / "body.ply", np.r_[v, body], np.r_[f, f + len(v)])
    moved = dict(doc["feature_points"], chin=len(v) + int(np.argmax(body[:, 2])))  # the body's front
    result = check_character(_manifest(tmp_path, doc, mesh, "chin", feature_points=moved))
    assert not result["ok"] and any("the chin or jaw is on the neck or body" in e for e in result["errors"]), result
    assert result["summary"]["fit"]["chin_drop"] > placement.CHIN_DROP_MAX
    out = tmp_path / "goose.yaml"
    refused = _run("character", "init", str(SHIPPED / "goose.ply"), "--out", str(out), "--facing", "+Z", "--up", "+Y")
    assert refused.returncode == 1 and not out.exists(), refused.stdout + refused.stderr
    assert "the template fit is wrong (facing +Z, up +Y): the face is crowded: the eyes span 18%" in refused.stderr
    assert "place the feature points by hand" in refused.stderr
    # --draft writes it, marked, to correct by hand; it does not check until then: exit 1
    draft = _run("character", "init", str(SHIPPED / "goose.ply"), "--out", str(out), "--facing", "+Z", "--up", "+Y",
                 "--draft")
    assert draft.returncode == 1 and out.exists(), draft.stdout + draft.stderr
    assert "# DRAFT: the template fit is wrong" in out.read_text() and "the face is crowded" in draft.stdout
    assert _run("character", "check", str(out)).returncode == 1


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
    # closed: no up cue; the facing is the same both ways up, the upside-down twin no manifest's up
    assert "cannot tell which way the face looks and which way is up: best facing -X up +Y" in refused.stderr
    assert ("give --facing -X --up +Y or facing -X with up -Y (turn the mesh so that its up is +Y or +Z)"
            in refused.stderr), refused.stderr
    given = _run("character", "init", str(MESHES / "goathead.obj"), "--out", str(out), "--up", "+Y", "--json")
    assert given.returncode == 0, given.stdout + given.stderr
    d = json.loads(given.stdout)  # with the up given, the facing is sure (the horns are no nose)
    assert (d["facing"], d["facing_guessed"], d["up"], d["up_guessed"], d["units"]) == ("-X", True, "+Y", False, "cm")
    assert d["scale_units_per_mm"] > 0 and d["check"]["ok"] and d["confidence"] >= placement.FACING_CONFIDENCE
    checked = _run("character", "check", str(out))  # warnings only (2763 vertices): exit 0
    assert checked.returncode == 0 and "warning: mesh has 2763 vertices" in checked.stdout, checked.stdout
    assert "(the mesh alone: facing -X up +Y, confidence 0.00)" in checked.stdout, checked.stdout


def test_init_prints_the_estimate_units_and_scale(tmp_path):
    out = tmp_path / "human.yaml"
    run = _run("character", "init", str(SHIPPED / "human.ply"), "--out", str(out))
    assert run.returncode == 0, run.stdout + run.stderr
    assert "facing +Z and up +Y (estimated, confidence 0.35, then facing -Y up -Z" in run.stdout, run.stdout
    assert "units cm" in run.stdout and "per mm" in run.stdout
    assert "# Facing +Z and up +Y estimated (confidence 0.35; then facing -Y up -Z)" in out.read_text()
    flat = _run("character", "init", str(write_ply(tmp_path / "flat.ply", *_grid())), "--out", str(tmp_path / "f.yaml"),
                "--facing", "+Z")
    assert flat.returncode == 1 and "flat" in flat.stderr


# --------------------------------------------------------------------------------------------
# QA that sees a bad rig: the mouth's motion moving vertices far from the mouth, wild regions


def test_mouth_reach_of_a_built_rig_is_the_farthest_moving_vertex():
    from pipeline.statistics.reach import mouth_reach

    rest = np.array([[0.0, 0, 0], [1, 0, 0], [0, 5, 0], [0, 0, 9]])
    weights = np.array([[1.0, 0], [0.5, 0], [0.2, 0.8], [0.05, 1.0]])  # column 0 the mouth point
    d = np.zeros((3, 2, 3))
    d[1, 0] = [0, -2.0, 0]
    d[2, 1] = [0, 0, 7.0]  # the other feature point's motion is not the mouth's
    r = mouth_reach(rest, weights, d, [0], np.array([0, 3]), np.array([0, 0, -1, 0]), size=2.5)
    # vertex 2 moves 0.2 x 2 = 0.4 >= a tenth of 2; vertex 3 only 0.1 x ... = 0.1 < 0.2
    assert r["farthest_vertex"] == 2 and np.isclose(r["reach"], 5.0 / 2.5)
    assert r["n_moving"] == 3 and r["n_moving_outside_regions"] == 1
    assert mouth_reach(rest, weights, np.zeros((2, 2, 3)), [0], np.array([0, 3]), np.zeros(4, int),
                       size=2.5)["reach"] is None  # no motion: nothing to judge


def _reach_row(character, weights):
    from pipeline.characters.skinning import build_rig
    from pipeline.mocap import markerset
    from pipeline.statistics import rest_size
    from pipeline.statistics.reach import mouth_reach

    rig = build_rig(character)
    mouth = [i for i, r in enumerate(character.roles) if r in markerset.MOUTH13]
    size = rest_size(rig.feature_points)
    d = np.zeros((2, len(character.roles), 3))
    d[1, mouth, 1] = -0.1 * size  # the jaw drops a tenth of the face's size
    w = weights(rig.weights.copy(), rig.rest_vertices, mouth)
    reach = mouth_reach(rig.rest_vertices, w, d, mouth, rig.feature_vertex, rig.vertex_region, size=size)
    return {"sentence": "S0001", "character": character.name, "rest_size": size,
            "details": {"mouth_reach": reach, "per_region": {}}}


def test_qa_flags_a_rig_whose_mouth_moves_the_far_end_of_the_mesh(tmp_path, human):
    from pipeline.characters.manifest import load_character
    from pipeline.qa import checks as qa

    _, doc = human
    v, f = load_mesh(SHIPPED / "human.ply")
    below = np.array([0.0, -2.0 * np.ptp(v[:, 1]), 0.0])  # a second part well below the head: a body
    body = write_ply(tmp_path / "body.ply", np.r_[v, v + below], np.r_[f, f + len(v)])
    character = load_character(_manifest(tmp_path, doc, body, "with_body"))
    healthy = _reach_row(character, lambda w, v, mouth: w)
    assert qa.MouthReach().run([healthy], qa.CheckContext()) == []
    assert healthy["details"]["mouth_reach"]["reach"] < qa.QaParams().max_mouth_reach

    def bad(w, vertices, mouth):  # the body's feet follow the lips
        feet = np.flatnonzero(vertices[:, 1] < vertices[:, 1].min() + 0.05 * np.ptp(vertices[:, 1]))
        w[np.ix_(feet, mouth)] = 0.5 / len(mouth)
        return w

    findings = qa.MouthReach().run([_reach_row(character, bad)], qa.CheckContext())
    assert [f.check for f in findings] == ["mouth_reach"] and findings[0].severity == "error"
    assert findings[0].value > qa.QaParams().max_mouth_reach and "rest sizes from the mouth" in findings[0].message


def test_qa_flags_a_region_moving_too_much_for_the_heads_size():
    from pipeline.qa import checks as qa

    row = {"sentence": "S0001", "character": "c", "rest_size": 2.0,
           "details": {"per_region": {"jaw": {"max": 1.0}, "upper_lip": {"max": 3.0}}}}
    findings = qa.RegionMotionLimit().run([row], qa.CheckContext())
    assert len(findings) == 1 and "upper_lip 1.50" in findings[0].message and "jaw" not in findings[0].message
    assert qa.RegionMotionLimit().run([row], qa.CheckContext(params=qa.QaParams(max_region_motion=2.0))) == []
