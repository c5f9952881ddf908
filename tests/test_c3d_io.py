"""pipeline.formats.c3d: round trips through ezc3d, ARENA quirks, provenance, broken files.

Oracles: ezc3d itself (what plain ezc3d refuses) and the ``c3d`` package (an independent reader).
"""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.formats import c3d as c3d_io
from pipeline.formats.c3d import (
    normalise_label,
    read_c3d,
    read_c3d_isolated,
    repair_parameter_section,
    write_c3d,
)

ezc3d = pytest.importorskip("ezc3d")


def _take(frames: int = 60, points: int = 5, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.uniform(-150.0, 150.0, size=(1, points, 3))
    t = np.arange(frames)[:, None, None] / 50.0
    return base + 10.0 * np.sin(2 * np.pi * t + np.arange(points)[None, :, None])


def _with_gaps(markers: np.ndarray) -> np.ndarray:
    out = markers.copy()
    out[10:17, 1] = np.nan
    out[0, 3] = np.nan
    out[-5:, 4] = np.nan
    return out


def _c3d_package_frames(path: Path) -> tuple[np.ndarray, list[str], float]:
    c3d = pytest.importorskip("c3d")
    with open(path, "rb") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "No analog data found in file."
        reader = c3d.Reader(fh)
        frames = np.array([p for _, p, _ in reader.read_frames()])
        labels = [str(x).strip() for x in reader.point_labels]
        rate = float(reader.point_rate)
    xyz = frames[:, :, :3].copy()
    xyz[frames[:, :, 3] < 0] = np.nan
    return xyz, labels, rate


# --- labels ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("label", "expected"),
    [
        ("boite:gauche_ext", "GAUCHE_EXT"),
        ("r should", "R_SHOULD"),
        ("  Lip Up  Mid ", "LIP_UP_MID"),
        ("actor:sub:HEAD_FL", "HEAD_FL"),
        ("NOSE_TIP", "NOSE_TIP"),
    ],
)
def test_normalise_label(label, expected):
    assert normalise_label(label) == expected


# --- round trips -------------------------------------------------------------------------------


def test_round_trip_keeps_values_gaps_labels_and_non_integer_rate(tmp_path):
    markers = _with_gaps(_take())
    labels = ["actor:Nose Tip", "CHIN", "JAW_L", "JAW_R", "LIP_UP_MID"]
    path = tmp_path / "take.c3d"
    write_c3d(path, markers, labels, 119.88)
    data = read_c3d(path)
    assert data.markers.shape == markers.shape
    assert data.rate == 119.88
    assert data.labels == labels  # exactly as written: prefix, case and spaces kept
    assert data.original_labels == labels  # the alias older callers read
    np.testing.assert_array_equal(data.valid, ~np.isnan(markers).any(axis=2))
    np.testing.assert_array_equal(np.isnan(data.markers), np.isnan(markers))
    np.testing.assert_allclose(data.markers, markers, atol=1e-4, equal_nan=True)  # float32
    assert data.first_frame == 1
    assert data.status is None
    assert data.analogs.shape == (0, 0)
    assert data.warnings == []
    assert data.gap_share == pytest.approx(np.isnan(markers[..., 0]).mean())


def test_round_trip_matches_the_c3d_package(tmp_path):
    markers = _with_gaps(_take())
    path = tmp_path / "take.c3d"
    write_c3d(path, markers, ["A", "B", "C", "D", "E"], 100.0)
    xyz, labels, rate = _c3d_package_frames(path)
    assert labels == ["A", "B", "C", "D", "E"]
    assert rate == 100.0
    np.testing.assert_allclose(xyz, read_c3d(path).markers, atol=0, equal_nan=True)


@pytest.mark.parametrize(("units", "factor"), [("m", 1000.0), ("cm", 10.0), ("mm", 1.0)])
def test_units_are_converted_to_millimetres(tmp_path, units, factor):
    markers_mm = _take() + 2000.0  # 2 m from the origin: plausible in every unit
    path = tmp_path / "take.c3d"
    write_c3d(path, markers_mm / factor, list("ABCDE"), 100.0, units=units)
    data = read_c3d(path)
    assert data.units == "mm" and data.file_units == units
    np.testing.assert_allclose(data.markers, markers_mm, rtol=1e-6)
    assert data.warnings == []


def test_metres_labelled_mm_are_detected_and_scaled(tmp_path):
    markers_m = (_take() + 1000.0) / 1000.0  # around 1 m, written as if mm
    path = tmp_path / "take.c3d"
    write_c3d(path, markers_m, list("ABCDE"), 100.0, units="mm")
    data = read_c3d(path)
    np.testing.assert_allclose(data.markers, markers_m * 1000.0, rtol=1e-6)
    assert any("looks like metres" in w for w in data.warnings)


def test_all_negative_residuals_with_coordinates_count_as_measured(tmp_path):
    # golf.c3d's convention, built by hand: every residual word set to -1.0
    markers = _take(frames=20, points=3)
    markers[5, 1] = 0.0  # (0, 0, 0): the usual "no data" coordinates
    path = tmp_path / "take.c3d"
    write_c3d(path, markers, list("ABC"), 100.0)
    raw = bytearray(path.read_bytes())
    start = (struct.unpack_from("<h", raw, 16)[0] - 1) * 512
    block = np.frombuffer(raw, dtype="<f4", count=20 * 3 * 4, offset=start).copy()
    block.reshape(20, 3, 4)[:, :, 3] = -1.0
    raw[start : start + block.nbytes] = block.tobytes()
    path.write_bytes(bytes(raw))
    assert np.isnan(ezc3d.c3d(str(path))["data"]["points"][:3]).all()  # ezc3d: all missing
    data = read_c3d(path)
    expected_valid = np.ones((20, 3), bool)
    expected_valid[5, 1] = False
    np.testing.assert_array_equal(data.valid, expected_valid)
    np.testing.assert_allclose(data.markers[expected_valid], markers[expected_valid], atol=1e-4)
    assert any("every residual is negative" in w for w in data.warnings)


def test_analogs_round_trip(tmp_path):
    markers = _take(frames=30)
    analogs = np.random.default_rng(1).normal(size=(3, 120))
    path = tmp_path / "take.c3d"
    write_c3d(path, markers, list("ABCDE"), 50.0, analogs=analogs,
              analog_labels=["mic", "sync", "x"], analog_rate=200.0)
    data = read_c3d(path)
    assert data.analog_rate == 200.0
    assert data.analog_labels == ["mic", "sync", "x"]
    np.testing.assert_allclose(data.analogs, analogs, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("pattern", ["runs", "alternating"])
def test_status_round_trip(tmp_path, pattern):
    frames, points = 1500, 10
    markers = _take(frames=frames, points=points)
    if pattern == "runs":
        status = np.zeros((frames, points), np.uint8)
        status[100:160, 2] = 1
        status[400:900, 7] = 2
        status[-3:, 0] = 255
    else:  # worst case for run-length coding: several PROVENANCE chunks
        rng = np.random.default_rng(3)
        status = rng.choice(np.array([0, 1, 2, 3, 4, 5, 255], np.uint8), size=(frames, points))
    markers[status == 255] = np.nan
    path = tmp_path / "clean.c3d"
    write_c3d(path, markers, [f"M{i}" for i in range(points)], 100.0, status=status)
    data = read_c3d(path)
    assert data.status is not None and data.status.dtype == np.uint8
    np.testing.assert_array_equal(data.status, status)
    np.testing.assert_array_equal(data.valid, status != 255)


def test_write_is_atomic_and_checks_arguments(tmp_path):
    path = tmp_path / "sub" / "take.c3d"
    write_c3d(path, _take(), list("ABCDE"), 100.0)
    assert sorted(p.name for p in path.parent.iterdir()) == ["take.c3d"]  # no temp left
    with pytest.raises(ValueError, match=r"`markers` must have shape \(F, M, 3\)"):
        write_c3d(path, np.zeros((4, 5)), list("ABCDE"), 100.0)
    with pytest.raises(ValueError, match="`labels` must have 5"):
        write_c3d(path, _take(), list("ABC"), 100.0)
    with pytest.raises(ValueError, match="`units`"):
        write_c3d(path, _take(), list("ABCDE"), 100.0, units="furlong")
    with pytest.raises(ValueError, match="`status` must have shape"):
        write_c3d(path, _take(), list("ABCDE"), 100.0, status=np.zeros((3, 3), np.uint8))


# --- the parameter-section walker and OptiTrack ARENA files -----------------------------------


def test_walker_rebuilds_an_ezc3d_file_byte_for_byte(tmp_path):
    path = tmp_path / "take.c3d"
    write_c3d(path, _take(), list("ABCDE"), 100.0, status=np.zeros((60, 5), np.uint8))
    data = path.read_bytes()
    records, notes = c3d_io._walk_parameters(data)
    assert notes == []
    assert c3d_io._rebuild_file(data, records) == data


def test_arena_quirks_file_is_refused_by_ezc3d_and_read_by_us(tmp_path):
    markers = _with_gaps(_take(frames=100, points=6))
    labels = [f"Actor:M{i}" for i in range(6)]
    plain, quirky = tmp_path / "plain.c3d", tmp_path / "arena.c3d"
    write_c3d(plain, markers, labels, 100.0)
    write_c3d(quirky, markers, labels, 100.0, arena_quirks=True)

    with pytest.raises(Exception, match="not standard"):
        ezc3d.c3d(str(quirky))
    with pytest.raises(Exception, match="Parameter type unrecognized"):
        ezc3d.c3d(str(quirky), ignore_bad_formatting=True)

    ours, reference = read_c3d(quirky), read_c3d(plain)
    np.testing.assert_array_equal(ours.markers, reference.markers)
    np.testing.assert_array_equal(ours.valid, reference.valid)
    assert ours.labels == reference.labels == labels
    assert ours.rate == reference.rate == 100.0
    assert any("ARENA" in w for w in ours.warnings)


def test_arena_quirks_file_has_the_quirks(tmp_path):
    path = tmp_path / "arena.c3d"
    write_c3d(path, _take(), list("ABCDE"), 100.0, arena_quirks=True)
    data = path.read_bytes()
    records, notes = c3d_io._walk_parameters(data)
    groups = [r.name for r in records if r.group_id < 0]
    assert groups == [b"POINT"]
    descriptions = c3d_io._find(records, "POINT", "DESCRIPTIONS")
    assert descriptions is not None and descriptions.dims == (0, 0)
    assert notes == ["parameter LABELS has no description-length byte (OptiTrack ARENA layout); "
                     "inserted one"]
    # block count and data pointer agree with the file
    start = (data[0] - 1) * 512
    assert struct.unpack_from("<h", data, 16)[0] == data[0] + data[start + 2]


def test_c3d_package_refuses_arena_but_reads_the_repaired_bytes(tmp_path):
    c3d = pytest.importorskip("c3d")
    markers = _with_gaps(_take())
    quirky = tmp_path / "arena.c3d"
    write_c3d(quirky, markers, list("ABCDE"), 100.0, arena_quirks=True)
    with open(quirky, "rb") as fh, pytest.raises(Exception):  # noqa: B017
        list(c3d.Reader(fh).read_frames())
    repaired, notes = repair_parameter_section(quirky.read_bytes())
    assert any("description-length" in n for n in notes)
    fixed = tmp_path / "repaired.c3d"
    fixed.write_bytes(repaired)
    xyz, labels, rate = _c3d_package_frames(fixed)
    assert labels == list("ABCDE") and rate == 100.0
    np.testing.assert_allclose(xyz, read_c3d(quirky).markers, atol=0, equal_nan=True)


def test_repair_of_a_standard_file_changes_no_values(tmp_path):
    path = tmp_path / "take.c3d"
    write_c3d(path, _with_gaps(_take()), list("ABCDE"), 100.0)
    repaired, _ = repair_parameter_section(path.read_bytes())
    fixed = tmp_path / "fixed.c3d"
    fixed.write_bytes(repaired)
    np.testing.assert_array_equal(read_c3d(fixed).markers, read_c3d(path).markers)


# --- broken files ------------------------------------------------------------------------------


def test_truncated_file_is_reported(tmp_path):
    path = tmp_path / "take.c3d"
    write_c3d(path, _take(frames=400), list("ABCDE"), 100.0)
    data = path.read_bytes()
    cut = tmp_path / "cut.c3d"
    cut.write_bytes(data[: len(data) - 4000])
    with pytest.raises(InputError, match="truncated: 400 frames") as info:
        read_c3d(cut)
    assert info.value.file == str(cut)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "empty file"),
        (b"\x02\x51" + bytes(2000), "not a C3D file"),
        (bytes(range(256)) * 8, "not a C3D file"),
        (b"RIFF" + bytes(600), "not a C3D file"),
        (b"\x02\x50" + bytes(100), "not a C3D file"),
    ],
)
def test_garbage_files_are_reported(tmp_path, content, message):
    path = tmp_path / "bad.c3d"
    path.write_bytes(content)
    with pytest.raises(InputError, match=message):
        read_c3d(path)


def test_corrupt_parameter_section_is_reported(tmp_path):
    path = tmp_path / "take.c3d"
    write_c3d(path, _take(), list("ABCDE"), 100.0)
    data = bytearray(path.read_bytes())
    start = (data[0] - 1) * 512
    data[start + 30 : start + 60] = b"\xff" * 30  # smash records after POINT:USED
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match="corrupt parameter section"):
        read_c3d(path)


def test_missing_file_is_reported(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        read_c3d(tmp_path / "nope.c3d")


def test_no_frames_and_no_points_are_reported(tmp_path):
    path = tmp_path / "empty_take.c3d"
    with pytest.raises(ValueError, match="at least one frame"):
        write_c3d(path, np.zeros((0, 3, 3)), list("ABC"), 100.0)
    # a zero-frame file: header frames 3..2, POINT:FRAMES 0, no data block
    write_c3d(path, np.ones((1, 3, 3)), list("ABC"), 100.0)
    data = bytearray(path.read_bytes())
    struct.pack_into("<HH", data, 6, 3, 2)
    records, _ = c3d_io._walk_parameters(bytes(data))
    frames = c3d_io._find(records, "POINT", "FRAMES")
    assert frames is not None
    frames.data = b"\x00\x00"
    path.write_bytes(c3d_io._rebuild_file(bytes(data), records)[:-512])
    with pytest.raises(InputError, match="no frames"):
        read_c3d(path)
    write_c3d(path, np.zeros((10, 0, 3)), [], 100.0)
    with pytest.raises(InputError, match="no points"):
        read_c3d(path)


# --- isolation ---------------------------------------------------------------------------------


def test_isolated_read_equals_in_process_read(tmp_path):
    path = tmp_path / "take.c3d"
    status = np.zeros((60, 5), np.uint8)
    status[3:9, 2] = 1
    write_c3d(path, _with_gaps(_take()), ["s:A", "B", "C", "D", "E"], 119.88, status=status,
              analogs=np.ones((2, 60)), analog_labels=["a", "b"])
    here, there = read_c3d(path), read_c3d_isolated(path)
    np.testing.assert_array_equal(here.markers, there.markers)
    np.testing.assert_array_equal(here.valid, there.valid)
    np.testing.assert_array_equal(here.analogs, there.analogs)
    np.testing.assert_array_equal(here.status, there.status)
    for name in ("labels", "original_labels", "rate", "first_frame", "analog_labels",
                 "analog_rate", "warnings", "file_units"):
        assert getattr(here, name) == getattr(there, name), name


def test_isolated_read_passes_the_child_s_input_error(tmp_path):
    path = tmp_path / "bad.c3d"
    path.write_bytes(b"")
    with pytest.raises(InputError, match="empty file") as info:
        read_c3d_isolated(path)
    assert info.value.file == str(path)


def test_isolated_writer_writes_the_same_bytes(tmp_path):
    """write_c3d_isolated (a child process, so ezc3d's per-file leak dies with it) = write_c3d."""
    from pipeline.formats.c3d import write_c3d_isolated

    rng = np.random.default_rng(3)
    markers = rng.normal(size=(120, 5, 3)) * 50
    markers[10:30, 2] = np.nan
    status = np.zeros((120, 5), np.uint8)
    status[10:30, 2] = 255
    labels = ["A", "B", "C", "D", "E"]
    write_c3d(tmp_path / "in.c3d", markers, labels, 119.88, status=status)
    write_c3d_isolated(tmp_path / "child.c3d", markers, labels, 119.88, status=status)
    assert (tmp_path / "in.c3d").read_bytes() == (tmp_path / "child.c3d").read_bytes()
    back = read_c3d(tmp_path / "child.c3d")
    np.testing.assert_array_equal(back.status, status)
    with pytest.raises(OSError, match="C3D writer"):
        write_c3d_isolated(tmp_path / "bad.c3d", markers, labels[:2], 100.0)
