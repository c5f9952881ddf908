"""The placement sheet (pipeline/rendering/placement_sheet.py): its size, dots where the feature
points project, region colours, the lip seam, the labels; `character check --sheet`, the rig
stage's sheet.png, the dashboard's link; a clear error without GL.

Rendered on the headless EGL context (llvmpipe here) from the shipped human, at a small size.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pytest

from pipeline.characters.manifest import load_character
from pipeline.characters.model import Character
from pipeline.formats.image import TextPainter, read_image
from pipeline.rendering import placement_sheet as ps
from pipeline.rendering.camera import project

ROOT = Path(__file__).resolve().parents[1]
HUMAN = ROOT / "manifests" / "characters" / "human.yaml"
SIZE = 320


@pytest.fixture(scope="module")
def human() -> Character:
    return load_character(HUMAN)


@pytest.fixture(scope="module")
def sheet(human: Character) -> ps.PlacementSheet:
    return ps.placement_sheet(human, TextPainter(), size=SIZE)


class _Silent:
    """Lays the labels out as the real painter does and writes nothing."""

    def __init__(self) -> None:
        self.real = TextPainter()

    def size(self, text: str) -> tuple[int, int]:
        return self.real.size(text)

    def draw(self, rgb: np.ndarray, items: Iterable[ps.TextItem]) -> np.ndarray:
        return rgb.copy()


def _panel(image: np.ndarray, view: int) -> np.ndarray:
    return image[44:44 + SIZE, view * SIZE:(view + 1) * SIZE]


def _shaded_share(panel: np.ndarray, colour: tuple[int, int, int]) -> int:
    """How many pixels are ``colour`` times some shade in (0.2, 1] (to rounding)."""
    c = np.asarray(colour, np.float64)
    p = panel.reshape(-1, 3).astype(np.float64)
    s = p @ c / (c @ c)
    return int(((np.abs(p - s[:, None] * c).max(axis=1) <= 2.0) & (s > 0.2) & (s <= 1.01)).sum())


def test_the_sheet_has_three_views_of_the_expected_size(sheet: ps.PlacementSheet, human: Character) -> None:
    assert sheet.image.shape == (44 + SIZE + 40, 3 * SIZE, 3)
    assert sheet.image.dtype == np.uint8
    assert [v.name for v in sheet.views] == list(ps.VIEWS)
    for v in sheet.views:
        assert v.dots.shape == (len(human.feature_names), 2)


def test_visible_dots_are_at_the_projected_feature_points(sheet: ps.PlacementSheet, human: Character) -> None:
    cameras = ps.view_cameras(human, size=SIZE)
    checked = 0
    for i, view in enumerate(sheet.views):
        xy, _ = project(human.feature_points, cameras[view.name])
        np.testing.assert_allclose(view.dots, xy + view.origin)
        for k in np.flatnonzero(view.visible):
            others = np.delete(xy, k, axis=0)
            x, y = xy[k]
            in_label = any(b[0] - 1 <= x + view.origin[0] <= b[2] + 1 and b[1] - 1 <= y + 44 <= b[3] + 1
                           for b in sheet.label_boxes)
            if np.min(np.hypot(*(others - xy[k]).T)) < 12 or in_label:
                continue      # another dot's rim or a label may cover this one's centre
            assert tuple(_panel(sheet.image, i)[int(y), int(x)]) == ps.DOT_COLOUR, (view.name, human.feature_markers[k])
            checked += 1
    assert checked >= 15
    # the front view sees the mouth
    front = sheet.views[0]
    mouth = [k for k, m in enumerate(human.feature_markers) if m.startswith(("LIP_", "MOUTH_CORNER"))]
    assert front.visible[mouth].all()


def test_a_face_on_the_back_shows_its_points_hidden(human: Character) -> None:
    # the manifest says the face looks along -Z: the "front" view sees the back of the skull
    back = ps.placement_sheet(dataclasses.replace(human, facing="-Z"), TextPainter(), size=SIZE)
    front = back.views[0]
    mouth = [k for k, m in enumerate(human.feature_markers) if m.startswith(("LIP_", "MOUTH_CORNER", "NOSE"))]
    assert not front.visible[mouth].any()
    xy = front.dots - front.origin
    for k in mouth:     # rings: the centre keeps the surface's colour
        assert tuple(_panel(back.image, 0)[int(xy[k, 1]), int(xy[k, 0])]) != ps.DOT_COLOUR
    assert _shaded_share(_panel(back.image, 0), ps.REGION_COLOURS["rigid_skull"]) > 0.3 * SIZE * SIZE * 0.3


def test_the_regions_and_the_lip_seam_are_coloured(sheet: ps.PlacementSheet, human: Character) -> None:
    front = _panel(sheet.image, 0)
    for name in ("upper_lip", "lower_lip", "jaw", "brows", "eyelids"):
        assert len(human.regions[name]) > 0
        assert _shaded_share(front, ps.REGION_COLOURS[name]) > 20, name
    side = _panel(sheet.image, 2)
    assert _shaded_share(side, ps.REGION_COLOURS["rigid_skull"]) > 500
    # the seam runs between the lips: near the mid-lip points, across the mouth
    seam = np.argwhere((front == ps.SEAM_COLOUR).all(axis=2))
    assert len(seam) > 20
    xy = sheet.views[0].dots - sheet.views[0].origin
    at = {m: xy[k] for k, m in enumerate(human.feature_markers)}
    mid = 0.5 * (at["LIP_UP_MID"] + at["LIP_LO_MID"])
    right, left = at["MOUTH_CORNER_R"], at["MOUTH_CORNER_L"]     # the character's right: the image's left
    assert right[0] < mid[0] < left[0]
    assert abs(np.median(seam[:, 0]) - mid[1]) < 6
    assert seam[:, 1].min() < mid[0] - 0.5 * (mid[0] - right[0])
    assert seam[:, 1].max() > mid[0] + 0.5 * (left[0] - mid[0])


def test_every_feature_point_is_labelled_in_the_front_view(sheet: ps.PlacementSheet, human: Character) -> None:
    silent = ps.placement_sheet(human, _Silent(), size=SIZE)
    assert silent.label_boxes == sheet.label_boxes
    front_labels = [t for t in sheet.texts if t[2] in human.feature_markers and t[0] < SIZE]
    assert sorted(t[2] for t in front_labels) == sorted(human.feature_markers)
    for x0, y0, x1, y1 in sheet.label_boxes:
        # white text, anti-aliased over its dark outline: near-white pixels, which nothing else has
        drawn = (sheet.image[y0:y1, x0:x1].min(axis=2) >= 225).sum()
        blank = (silent.image[y0:y1, x0:x1].min(axis=2) >= 225).sum()
        assert blank == 0 and drawn >= 5
    n_visible = sum(int(v.visible.sum()) for v in sheet.views[1:])
    assert len(sheet.label_boxes) == len(human.feature_names) + n_visible


def test_views_follow_the_manifests_facing(human: Character) -> None:
    cams = ps.view_cameras(dataclasses.replace(human, facing="-X"), size=64)
    # camera -Z (view row 2 is the camera's +Z, towards the camera): front from -X, side from the left
    np.testing.assert_allclose(cams["front"].view[2, :3], [-1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(cams["side"].view[2, :3], [0, 0, 1], atol=1e-9)   # up Y x facing -X = +Z
    np.testing.assert_allclose(cams["front"].view[1, :3], [0, 1, 0], atol=1e-9)
    with pytest.raises(ValueError, match="parallel"):
        ps.view_cameras(dataclasses.replace(human, facing="+Y"), size=64)


def test_check_sheet_writes_the_png(tmp_path: Path) -> None:
    from pipeline.cli.main import main

    out = tmp_path / "sheets" / "human.png"
    assert main(["character", "check", str(HUMAN), "--sheet", str(out)]) == 0
    image = read_image(out)
    assert image.shape == (44 + 640 + 40, 3 * 640, 3)
    assert (image == ps.DOT_COLOUR).all(axis=2).sum() > 100


def test_the_rig_stage_writes_the_sheet_and_the_dashboard_shows_it(tmp_path: Path) -> None:
    from pipeline.characters.skinning import RigParams
    from pipeline.dashboard.index import build_site
    from pipeline.engine.item import ItemContext
    from stages import rig as rig_stage

    out = tmp_path / "out"
    out.mkdir()
    ctx = ItemContext(item="rig/human", stage="rig", partition={"character": "human"}, params=RigParams(),
                      inputs={"manifest": HUMAN}, out_dir=out,
                      character={"name": "human", "manifest": str(HUMAN), "mesh": "meshes/human.ply"})
    result = rig_stage.run_item(ctx)
    assert result["sheet"] == "rendered"
    assert read_image(out / rig_stage.SHEET).shape == (724, 1920, 3)
    run = {"run_id": "r1", "characters": ["human", "ape"]}
    html = build_site([], run=run, sheets={"human"})["index.html"]
    assert html.count('src="../human/placement.png"') == 1 and "ape/placement.png" not in html


def test_without_gl_the_sheet_is_a_clear_error(tmp_path: Path) -> None:
    # glvnd finds no EGL vendor library: a real failure of the real driver stack, in a child process
    env = {**os.environ, "__EGL_VENDOR_LIBRARY_FILENAMES": str(tmp_path / "no-such-vendor.json")}
    probe = subprocess.run([sys.executable, "-c", "from pipeline.rendering import gl; gl.get_context()"],
                           env=env, cwd=ROOT, capture_output=True, text=True)
    if probe.returncode == 0:
        pytest.skip("EGL does not go through glvnd here: cannot take the driver away")
    out = tmp_path / "sheet.png"
    run = subprocess.run([sys.executable, "-m", "pipeline", "character", "check", str(HUMAN), "--sheet", str(out),
                          "--json"], env=env, cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 1, run.stderr
    error = json.loads(run.stdout)
    assert error["type"] == "RenderUnavailable"
    assert "no headless GL context" in error["error"] and "'human'" in error["error"]
    assert not out.exists()


def test_the_seam_is_the_ring_between_the_lips() -> None:
    # a 5 x 5 grid: the upper lip its top two rows, the lower lip its bottom two; the seam the middle row
    n = 5
    gy, gx = np.mgrid[0:n, 0:n]
    vertices = np.c_[gx.ravel(), -gy.ravel(), np.zeros(n * n)].astype(np.float64)
    quads = [(r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1)
             for r in range(n - 1) for c in range(n - 1)]
    faces = np.array([f for a, b, c, d in quads for f in ((a, c, b), (b, c, d))], dtype=np.int64)
    rows = gy.ravel()
    grid = Character(name="grid", vertices=vertices, faces=faces, feature_names=(), feature_points=np.zeros((0, 3)),
                     feature_vertex=np.zeros(0, np.int64), feature_markers=(),
                     regions={"upper_lip": np.flatnonzero(rows <= 1), "lower_lip": np.flatnonzero(rows >= 3)})
    np.testing.assert_array_equal(np.flatnonzero(ps.seam_vertices(grid)), np.flatnonzero(rows == 2))
    no_lower = dataclasses.replace(grid, regions={"upper_lip": np.flatnonzero(rows <= 1)})
    assert not ps.seam_vertices(no_lower).any()


def test_without_gl_the_rig_stage_writes_a_sheet_saying_why(tmp_path: Path) -> None:
    env = {**os.environ, "__EGL_VENDOR_LIBRARY_FILENAMES": str(tmp_path / "no-such-vendor.json")}
    script = (
        "import json, sys\n"
        "from pathlib import Path\n"
        "from pipeline.characters.skinning import RigParams\n"
        "from pipeline.engine.item import ItemContext\n"
        "from stages import rig\n"
        "out = Path(sys.argv[1])\n"
        "ctx = ItemContext(item='rig/human', stage='rig', partition={'character': 'human'}, params=RigParams(),\n"
        "                  inputs={'manifest': Path(sys.argv[2])}, out_dir=out)\n"
        "print(json.dumps(rig.run_item(ctx)))\n"
    )
    out = tmp_path / "out"
    out.mkdir()
    run = subprocess.run([sys.executable, "-c", script, str(out), str(HUMAN)], env=env, cwd=ROOT,
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout.strip().splitlines()[-1])
    if result["sheet"] == "rendered":
        pytest.skip("EGL does not go through glvnd here: cannot take the driver away")
    assert result["sheet"].startswith("not rendered: ") and "no headless GL context" in result["sheet"]
    image = read_image(out / "sheet.png")
    assert image.shape == (48, 1280, 3) and (image.min(axis=2) >= 225).sum() > 50   # the reason, written
    assert (out / "rig.npz").is_file()


def test_the_dashboard_stage_shows_the_sheets_the_rig_items_published(tmp_path: Path) -> None:
    from pipeline.engine.item import ItemContext
    from pipeline.formats.artifacts import save_json
    from pipeline.formats.image import write_png
    from stages import dashboard as dashboard_stage

    qa_dir = tmp_path / "qa"
    save_json(qa_dir / "flags.json", {"run_id": "r", "checks": [], "findings": []})
    save_json(qa_dir / "summary.json", {"run_id": "r", "database": str(tmp_path / "no.sqlite")})
    output = tmp_path / "out"
    write_png(output / "ape" / "placement.png", np.zeros((4, 4, 3), np.uint8))   # as rig.yaml publishes it
    art = tmp_path / "art"
    art.mkdir()
    dashboard_stage.run_item(ItemContext(
        item="dashboard/corpus", stage="dashboard", partition={}, params=dashboard_stage.Params(),
        inputs={"stats": [], "qa": qa_dir}, out_dir=art,
        corpus={"run_id": "r", "output_dir": str(output), "characters": ["ape", "human"]}))
    html = (art / "site" / "index.html").read_text()
    assert html.count('<img src="../ape/placement.png"') == 1 and "human/placement.png" not in html
    # the link resolves from where the index is published (out/qa/index.html), where rig.yaml publishes
    assert (output / "qa" / "../ape/placement.png").resolve().is_file()
    import yaml

    from pipeline.dashboard.layout import placement_sheet_name

    rig = yaml.safe_load((ROOT / "manifests" / "stages" / "rig.yaml").read_text())
    assert rig["publish"]["sheet.png"] == placement_sheet_name("{character}")
    assert "sheet.png" in rig["outputs"]
