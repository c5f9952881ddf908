"""pipeline.artifacts: one save and one load per artifact type, shapes and dtypes checked."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from pipeline.artifacts import Artifact, ArtifactError, array
from pipeline.formats.artifacts import load_npz, save_npz


@dataclass(frozen=True)
class Clip(Artifact):
    FILE = "clip.npz"
    face: np.ndarray = array(("F", "M", 3), np.float64)
    status: np.ndarray = array(("F", "M"), np.uint8)
    weights: np.ndarray | None = array(("M",), np.float32, optional=True)
    labels: tuple[str, ...] = ()
    fps: float = 25.0


def _clip(frames=4, markers=2):
    return Clip(face=np.zeros((frames, markers, 3)), status=np.zeros((frames, markers), np.uint8),
                labels=tuple(f"M{i}" for i in range(markers)))


def test_round_trip(tmp_path):
    clip = _clip()
    path = clip.save(tmp_path)
    assert path == tmp_path / "clip.npz"
    back = Clip.load(tmp_path)
    assert back.labels == ("M0", "M1") and back.fps == 25.0 and back.weights is None
    np.testing.assert_array_equal(back.face, clip.face)


def test_shape_symbols_must_agree(tmp_path):
    save_npz(tmp_path / "clip.npz", {"labels": []}, face=np.zeros((4, 2, 3)), status=np.zeros((5, 2), np.uint8))
    with pytest.raises(ArtifactError, match=r"status axis 0 is 5, but face says F = 4"):
        Clip.load(tmp_path)


@pytest.mark.parametrize(("arrays", "words"), [
    ({"face": np.zeros((4, 2, 3))}, "array 'status' missing"),
    ({"face": np.zeros((4, 2, 3), np.float32), "status": np.zeros((4, 2), np.uint8)}, "dtype float32"),
    ({"face": np.zeros((4, 2, 2)), "status": np.zeros((4, 2), np.uint8)}, "expected (F, M, 3)"),
])
def test_bad_arrays_name_the_file(tmp_path, arrays, words):
    save_npz(tmp_path / "clip.npz", {}, **arrays)
    with pytest.raises(ArtifactError) as info:
        Clip.load(tmp_path)
    assert words in str(info.value)
    assert info.value.file == str(tmp_path / "clip.npz")


def test_truncated_file_is_an_artifact_error(tmp_path):
    path = _clip().save(tmp_path)
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ArtifactError, match="unreadable"):
        Clip.load(path)


def test_saved_arrays_are_the_declared_dtype(tmp_path):
    Clip(face=np.zeros((1, 1, 3), np.float32), status=np.zeros((1, 1), int)).save(tmp_path)
    arrays, meta = load_npz(tmp_path / "clip.npz")
    assert arrays["face"].dtype == np.float64 and arrays["status"].dtype == np.uint8
    assert meta == {"labels": [], "fps": 25.0}
