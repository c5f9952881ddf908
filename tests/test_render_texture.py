"""A user's textured GLB through the whole engine: ``character init`` on the GLB, a sample
sentence retargeted onto it and rendered by the render stage, and the beauty pass shows the
GLB's own texture where it belongs (a grey copy of the same mesh stays grey)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from PIL import Image

from pipeline.characters.manifest import init_character
from pipeline.engine.planner import Selection
from pipeline.engine.runner import RunOptions, run_corpus
from pipeline.formats.exr import read_exr
from tests.test_corpus_run import sample_corpus_in

PROJECT_ROOT = Path(__file__).resolve().parents[1]
HUMAN = PROJECT_ROOT / "manifests" / "characters" / "meshes" / "human.ply"
LEFT = (200, 30, 30)        # sRGB: the texture's left half (u < 0.5) is red ...
RIGHT = (30, 170, 40)       # ... and its right half green
SIZE = 160

pytestmark = pytest.mark.slow     # two characters through init, retarget and render: ~40 s


def _srgb_to_linear(rgb: tuple[int, int, int]) -> np.ndarray:
    c = np.asarray(rgb, np.float64) / 255
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _glb(path: Path, *, textured: bool) -> Path:
    """The shipped human head (facing +Z, Y up) as a GLB; textured: planar UVs u = x, v = y over
    its bounding box and a texture whose left half is LEFT and right half RIGHT."""
    mesh = trimesh.load_mesh(HUMAN, process=False)
    if textured:
        v = np.asarray(mesh.vertices)
        lo, hi = v.min(0), v.max(0)
        uv = (v[:, :2] - lo[:2]) / (hi[:2] - lo[:2])
        image = np.zeros((64, 64, 3), np.uint8)
        image[:, :32], image[:, 32:] = LEFT, RIGHT
        mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(image))
    else:
        mesh.visual = trimesh.visual.ColorVisuals(mesh)
    mesh.export(path)
    return path


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, np.ndarray]]:
    tmp = tmp_path_factory.mktemp("textured")
    names = {"textured": True, "plain": False}
    for name, textured in names.items():
        glb = _glb(tmp / f"{name}.glb", textured=textured)
        init_character(glb, tmp / "characters" / f"{name}.yaml", name=name, facing="+Z")
    corpus = sample_corpus_in(tmp)
    doc = yaml.safe_load(corpus.read_text())
    doc["characters"] = [f"characters/{n}.yaml" for n in names]
    doc["stage_parameters"] = {"render": {"width": SIZE, "height": SIZE}}
    corpus.write_text(yaml.safe_dump(doc, sort_keys=False))
    out = io.StringIO()
    options = RunOptions(corpus=corpus, build_dir=tmp / "build", scheduler="sync",
                         selection=Selection(sentences=["S0002"], stages=["render"]))
    assert run_corpus(options, out=out) == 0, out.getvalue()
    frames = {}
    for name in names:
        first = sorted((tmp / "out" / name / "renders" / "S0002").glob("*.exr"))[0]
        frames[name] = read_exr(first)[0]
    return frames


def _chroma(ch: dict[str, np.ndarray], mask: np.ndarray) -> np.ndarray:
    """The median colour of the masked pixels, scaled to sum 1 (white lights scale all three
    channels alike, so this is the surface's own colour)."""
    rgb = np.stack([ch[c][mask] for c in "RGB"], axis=1).astype(np.float64)
    rgb = rgb[rgb.sum(1) > 1e-3]
    rgb /= rgb.sum(1, keepdims=True)
    return np.median(rgb, axis=0)


def _halves(ch: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Pixels covered by the head on the image's left and right quarter. The camera looks at the
    face turned 20 degrees to the face's left (+X here): the mesh's -X side, u < 0.5, is the
    narrow band on the image's left."""
    covered = np.isfinite(ch["Z"]) & (ch["A"] > 0.999)
    cols = np.flatnonzero(covered.any(0))
    lo, hi = cols.min(), cols.max()
    x = np.arange(ch["Z"].shape[1])[None, :]
    left = covered & (x < lo + (hi - lo) / 4)
    right = covered & (x > hi - (hi - lo) / 4)
    assert left.sum() > 50 and right.sum() > 50
    return left, right


def test_the_beauty_pass_shows_the_glb_texture_on_each_side(rendered: dict) -> None:
    ch = rendered["textured"]
    left, right = _halves(ch)
    for mask, srgb in ((left, LEFT), (right, RIGHT)):
        want = _srgb_to_linear(srgb)
        np.testing.assert_allclose(_chroma(ch, mask), want / want.sum(), atol=0.02)


def test_the_same_mesh_without_a_texture_renders_grey(rendered: dict) -> None:
    ch = rendered["plain"]
    left, right = _halves(ch)
    for mask in (left, right):
        np.testing.assert_allclose(_chroma(ch, mask), [1 / 3] * 3, atol=1e-3)


def test_the_texture_changes_the_beauty_only(rendered: dict) -> None:
    """Same geometry, same rig: the data passes are identical with or without the texture."""
    textured, plain = rendered["textured"], rendered["plain"]
    for name in ("Z", "N.X", "N.Y", "N.Z"):
        np.testing.assert_array_equal(textured[name], plain[name])
