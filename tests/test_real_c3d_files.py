"""Every real C3D file in ``shared/data/c3d`` loads with the right figures or fails clearly.

Figures come from ``shared/data/README.md``; the ``c3d`` package is an independent oracle where
it reads the file. All reads go through :func:`read_c3d_isolated`, so that a crashing file cannot
take the test process down.
"""

from __future__ import annotations

import functools
import warnings
from pathlib import Path

import numpy as np
import pytest

from pipeline.engine.item import ItemContext
from pipeline.errors import InputError
from pipeline.formats import c3d as c3d_io
from pipeline.formats.c3d import normalise_label, read_c3d_isolated
from pipeline.formats.wav import write_wav
from pipeline.mocap.markerset import LABELS
from pipeline.mocap.matching import IngestParams
from stages import ingest

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "c3d"

# file -> (frames, points, rate, analog channels, analog rate); gap shares come from oracles below
LOADS = {
    "Vicon.c3d": (580, 51, 100.0, 38, 2000.0),
    "Qualisys.c3d": (340, 55, 200.0, 69, 2000.0),
    "BTS.c3d": (675, 22, 100.0, 44, 1000.0),
    "Optotrak.c3d": (29, 54, 30.0, 0, 0.0),
    "read_NOTworking2.c3d": (670, 23, 25.0, 0, 0.0),
    "Eb015pi.c3d": (450, 26, 50.0, 16, 200.0),
    "Eb015vr.c3d": (450, 26, 50.0, 16, 200.0),
    "sgi_real.c3d": (89, 36, 50.0, 16, 200.0),
    "golf.c3d": (137, 21, 200.0, 0, 0.0),
    "bigparlove.c3d": (323, 205, 200.0, 30, 1000.0),
    "128analogchannels.c3d": (4038, 10, 160.0, 128, 160.0),
    "MyCube.c3d": (1, 14, 50.0, 0, 0.0),
    "arena-facial-sing-first-half.c3d": (1500, 38, 100.0, 0, 0.0),
}
FAILS = {
    "bad_parameter_section.c3d": "corrupt parameter section",
    "Empty.c3d": "empty file (0 bytes)",
}
# files the c3d package reads (bigparlove: "Parameter already exists with key MARKERDIAMETER")
ORACLE = sorted(set(LOADS) - {"bigparlove.c3d"})

pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"real C3D files not found at {DATA}")


def test_every_file_in_the_folder_is_covered():
    assert sorted(p.name for p in DATA.glob("*.c3d")) == sorted({*LOADS, *FAILS})


@pytest.fixture(scope="module")
def loaded():
    cache: dict[str, c3d_io.C3DData] = {}

    def get(name: str) -> c3d_io.C3DData:
        if name not in cache:
            cache[name] = read_c3d_isolated(DATA / name)
        return cache[name]

    return get


@pytest.mark.parametrize("name", sorted(LOADS))
def test_file_loads_with_the_known_figures(loaded, name):
    frames, points, rate, channels, analog_rate = LOADS[name]
    data = loaded(name)
    assert data.markers.shape == (frames, points, 3)
    assert data.valid.shape == (frames, points)
    assert data.rate == rate
    assert data.analogs.shape[0] == channels
    assert data.analog_rate == analog_rate
    assert len(data.labels) == len(data.original_labels) == points
    assert len(set(data.labels)) == points
    assert np.isnan(data.markers[~data.valid]).all()
    assert np.isfinite(data.markers[data.valid]).all()
    assert data.units == "mm"


@pytest.mark.parametrize("name", sorted(FAILS))
def test_file_fails_with_a_clear_message(name):
    with pytest.raises(InputError) as info:
        read_c3d_isolated(DATA / name)
    assert FAILS[name] in info.value.reason
    assert info.value.file == str(DATA / name)


@functools.cache
def _oracle(name: str) -> tuple[np.ndarray, np.ndarray, list[str], float, np.ndarray]:
    """The ``c3d`` package's reading: points (F, M, 5) (x, y, z, residual, cameras), analogs
    (A, N), labels, point rate and ANALOG:OFFSET."""
    c3d = pytest.importorskip("c3d")
    with open(DATA / name, "rb") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "No analog data found in file."
        reader = c3d.Reader(fh)
        frames = list(reader.read_frames())
        labels = [str(x) for x in reader.point_labels]
        rate = float(reader.point_rate)
        offsets = reader.get("ANALOG").get("OFFSET") if reader.get("ANALOG") else None
        offsets = offsets.int16_array if offsets is not None else np.zeros(0)
    points = np.array([p for _, p, _ in frames])
    has_analogs = frames and np.ndim(frames[0][2]) == 2 and np.size(frames[0][2])
    analogs = np.concatenate([a for _, _, a in frames], axis=1) if has_analogs else np.zeros((0, 0))
    return points, analogs, labels, rate, np.asarray(offsets)


@pytest.mark.parametrize("name", ORACLE)
def test_values_labels_and_rate_agree_with_the_c3d_package(loaded, name):
    points, analogs, labels, rate, offsets = _oracle(name)
    data = loaded(name)
    xyz = points[:, :, :3].copy()
    if name == "golf.c3d":
        # every residual is -1: the c3d package calls all missing; we take the coordinates,
        # which are metres although the file says mm
        np.testing.assert_allclose(data.markers, xyz * 1000.0, rtol=1e-6)
    else:
        xyz[points[:, :, 3] < 0] = np.nan
        np.testing.assert_array_equal(data.valid, ~np.isnan(xyz[:, :, 0]))
        # integer files: the two readers round the scaled value differently (< 1e-3 mm)
        np.testing.assert_allclose(data.markers, xyz, rtol=0, atol=1e-3, equal_nan=True)
    n = data.markers.shape[1]
    assert data.labels == [x.rstrip(" ") for x in labels[:n]]  # exactly, less the record's padding
    assert data.rate == rate
    if data.analogs.size:
        keep = np.ones(analogs.shape[0], bool)
        if name == "128analogchannels.c3d":
            # ANALOG:FORMAT UNSIGNED with negative OFFSET entries: ezc3d and the c3d package
            # disagree on those channels (int16 vs uint16 offsets); compare the others
            keep = offsets[: analogs.shape[0]] >= 0
        np.testing.assert_allclose(data.analogs[keep], analogs[keep], rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("name", sorted(set(ORACLE) - {"golf.c3d"}))
def test_gap_share_is_the_c3d_package_s_missing_share(loaded, name):
    points = _oracle(name)[0]
    missing = (points[:, :, 3] < 0) | np.isnan(points[:, :, :3]).any(axis=2)
    assert loaded(name).gap_share == pytest.approx(missing.mean(), abs=1e-12)


def test_golf_gap_share_follows_the_documented_residual_rule(loaded):
    # every residual is -1 (the c3d package calls every sample missing); read_c3d ignores such
    # residuals and calls a sample missing only where its coordinates are all zero
    points = _oracle("golf.c3d")[0]
    assert (points[:, :, 3] < 0).all()
    missing = (points[:, :, :3] == 0).all(axis=2) | np.isnan(points[:, :, :3]).any(axis=2)
    assert loaded("golf.c3d").gap_share == pytest.approx(missing.mean(), abs=1e-12)


def test_bigparlove_gap_share_is_ezc3d_s_nan_share(loaded):
    # the c3d package refuses this file and the README gives no gap figure for it: the oracle
    # is ezc3d's own array (NaN in any coordinate), read here without pipeline.formats.c3d
    ezc3d = pytest.importorskip("ezc3d")
    points = ezc3d.c3d(str(DATA / "bigparlove.c3d"))["data"]["points"]
    share = np.isnan(points[:3]).any(axis=0).mean()
    assert 0.0 < share < 0.1
    assert loaded("bigparlove.c3d").gap_share == pytest.approx(share, abs=1e-12)


@pytest.mark.parametrize(("name", "share"), [("Vicon.c3d", 0.01), ("BTS.c3d", 0.52)])
def test_gap_share_matches_the_data_readme(loaded, name, share):
    # shared/data/README.md gives these to the percent
    assert loaded(name).gap_share == pytest.approx(share, abs=0.005)


def test_subject_prefixes_spaces_and_case_are_kept(loaded):
    vicon = loaded("Vicon.c3d")
    assert vicon.labels[0] == "boite:gauche_ext" and vicon.original_labels == vicon.labels
    assert "r should" in loaded("BTS.c3d").labels
    arena = loaded("arena-facial-sing-first-half.c3d")
    assert arena.labels[:6] == [f"root-{i}" for i in range(1, 7)]
    assert "section10-2" in arena.labels and "Unlabeled1" in arena.labels


def test_intel_integer_and_dec_real_files_hold_the_same_recording(loaded):
    pi, vr = loaded("Eb015pi.c3d"), loaded("Eb015vr.c3d")
    np.testing.assert_array_equal(pi.valid, vr.valid)
    np.testing.assert_allclose(pi.markers, vr.markers, atol=1e-3, equal_nan=True)
    np.testing.assert_allclose(pi.analogs, vr.analogs, atol=1e-9)


def test_golf_conventions_are_reported(loaded):
    golf = loaded("golf.c3d")
    text = " | ".join(golf.warnings)
    assert "every residual is negative" in text
    assert "looks like metres" in text
    assert golf.valid.all()


def test_sgi_file_is_converted_and_reported(loaded):
    sgi = loaded("sgi_real.c3d")
    assert any("SGI/MIPS" in w for w in sgi.warnings)
    assert sgi.labels[:3] == ["RFT1", "RFT2", "RFT3"]


def test_header_overstating_frames_is_reported(loaded):
    assert any("announces 1149 frames" in w for w in loaded("Optotrak.c3d").warnings)


def test_qualisys_first_frame_is_the_header_s(loaded):
    assert loaded("Qualisys.c3d").first_frame == 705


@pytest.mark.parametrize("name", sorted(set(LOADS) - {"sgi_real.c3d"}))
def test_rebuilding_the_parameter_section_keeps_every_value(tmp_path, loaded, name):
    data = (DATA / name).read_bytes()
    records, notes = c3d_io._walk_parameters(data)
    assert notes == []
    path = tmp_path / name
    path.write_bytes(c3d_io._rebuild_file(data, records, processor=data[(data[0] - 1) * 512 + 3]))
    again, original = read_c3d_isolated(path), loaded(name)
    np.testing.assert_array_equal(again.markers, original.markers)
    np.testing.assert_array_equal(again.analogs, original.analogs)
    assert again.labels == original.labels


@pytest.mark.parametrize("name", sorted(p.name for p in DATA.glob("*.c3d")))
def test_ingest_of_every_real_file_fails_typed_and_named(tmp_path, loaded, name):
    # none of these files carries the project's 37-marker set: the ingest item must fail with an
    # InputError naming the take and the file, listing what is missing (or why it does not load)
    wav = tmp_path / "take.wav"
    write_wav(wav, np.zeros(1600), 16000)
    out = tmp_path / "out"
    out.mkdir()
    path = DATA / name
    ctx = ItemContext(
        item="ingest/T001",
        stage="ingest",
        partition={"take": "T001"},
        params=IngestParams(isolate=True),
        inputs={"c3d": path, "wav": wav},
        out_dir=out,
        markerset={"labels": list(LABELS)},
        take={"id": "T001", "c3d": str(path), "wav": str(wav), "sentences": ["S0001"]},
    )
    with pytest.raises(InputError) as info:
        ingest.run_item(ctx)
    assert info.value.take == "T001" and info.value.file == str(path)
    assert str(info.value).startswith(f"take T001: {path}: ")
    if name in FAILS:
        assert FAILS[name] in info.value.reason
    else:
        present = {normalise_label(x) for x in loaded(name).labels}
        missing = [x for x in LABELS if normalise_label(x) not in present]
        assert missing, f"{name} unexpectedly holds every marker of the set"
        assert info.value.reason.startswith(f"missing markers [{', '.join(missing[:3])}")
        assert f"({len(missing)})" in info.value.reason
    assert list(out.iterdir()) == []


@pytest.mark.slow
def test_ezc3d_crash_is_contained_and_named():
    # ezc3d's lenient mode dies with SIGSEGV on this file (after about a minute); the lenient
    # read of read_c3d_isolated never asks for it (tests/test_c3d_labels.py), forcing it does
    path = DATA / "bad_parameter_section.c3d"
    with pytest.raises(InputError) as info:
        read_c3d_isolated(path, ignore_bad_formatting=True, timeout_s=600)
    reason = info.value.reason
    assert reason.startswith("ezc3d crashed (SIGSEGV) while reading the file in its lenient mode")
    assert "parameter LABELS claims 192 bytes" in reason and info.value.file == str(path)
