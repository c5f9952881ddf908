"""C3D labels kept exactly, the lenient read, header-only reads, and the single-file commands.

Oracles: ezc3d and the ``c3d`` package read back what :func:`write_c3d` wrote; the raw bytes of
POINT:LABELS (walked by hand) are compared with the input file's. Real files come from
``shared/data/c3d``: the OptiTrack ARENA facial take (``root-1`` ...), Vicon.c3d (subject prefix
``boite:``), BTS.c3d (labels with spaces).
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.formats import c3d as c3d_io
from pipeline.formats.c3d import (
    read_c3d,
    read_c3d_header,
    read_c3d_headers,
    read_c3d_isolated,
    write_c3d,
)

ezc3d = pytest.importorskip("ezc3d")
c3d_package = pytest.importorskip("c3d")

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "c3d"
ARENA = DATA / "arena-facial-sing-first-half.c3d"
real = pytest.mark.skipif(not DATA.is_dir(), reason=f"real C3D files not found at {DATA}")


def _raw_labels(path: Path) -> list[bytes]:
    """POINT:LABELS, LABELS2, ... as bytes, each without the record's space padding."""
    data = path.read_bytes()
    records, _ = c3d_io._walk_parameters(data)
    used = c3d_io._find(records, "POINT", "USED")
    assert used is not None
    n = struct.unpack_from("<h", used.data)[0]
    out: list[bytes] = []
    for name in ["LABELS", *(f"LABELS{i}" for i in range(2, 10))]:
        rec = c3d_io._find(records, "POINT", name)
        if rec is None:
            break
        width, count = rec.dims[0], int(np.prod(rec.dims[1:]))
        out += [rec.data[i * width : (i + 1) * width].rstrip(b" ") for i in range(count)]
    return out[:n]


def _ezc3d_labels(path: Path) -> list[str]:
    point = ezc3d.c3d(str(path))["parameters"]["POINT"]
    labels = list(point["LABELS"]["value"])
    i = 2
    while f"LABELS{i}" in point:
        labels += list(point[f"LABELS{i}"]["value"])
        i += 1
    return labels


def _package_labels(path: Path) -> list[str]:
    with open(path, "rb") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "No analog data found in file."
        return [str(x).rstrip(" ") for x in c3d_package.Reader(fh).point_labels]


def _markers(frames: int, points: int) -> np.ndarray:
    rng = np.random.default_rng(points)
    return rng.uniform(-200.0, 200.0, size=(1, points, 3)) + rng.normal(size=(frames, points, 3))


# --- labels byte for byte ----------------------------------------------------------------------


@real
@pytest.mark.parametrize("name", ["arena-facial-sing-first-half.c3d", "Vicon.c3d", "BTS.c3d"])
def test_real_labels_survive_read_and_write_byte_for_byte(tmp_path, name):
    src = DATA / name
    data = read_c3d(src)
    expected = _raw_labels(src)
    assert [x.encode() for x in data.labels] == expected  # read exactly as the file spells them
    out = tmp_path / name
    write_c3d(out, data.markers, data.labels, data.rate)
    assert _raw_labels(out) == expected
    assert [x.encode() for x in _ezc3d_labels(out)] == expected
    assert [x.encode() for x in _package_labels(out)] == expected
    assert read_c3d(out).labels == data.labels


@real
def test_the_spellings_that_used_to_be_normalised_are_kept():
    assert read_c3d(ARENA).labels[:2] == ["root-1", "root-2"]
    assert read_c3d(DATA / "Vicon.c3d").labels[0] == "boite:gauche_ext"
    assert "r should" in read_c3d(DATA / "BTS.c3d").labels


def test_more_than_255_labels_go_to_labels2_and_come_back(tmp_path):
    labels = [f"Marker {i}-x" for i in range(300)]
    path = tmp_path / "many.c3d"
    write_c3d(path, _markers(4, 300), labels, 100.0)
    records, _ = c3d_io._walk_parameters(path.read_bytes())
    first, second = c3d_io._find(records, "POINT", "LABELS"), c3d_io._find(records, "POINT", "LABELS2")
    assert first is not None and second is not None
    assert first.dims[1:] == (255,) and second.dims[1:] == (45,)
    assert _raw_labels(path) == [x.encode() for x in labels]
    assert _ezc3d_labels(path) == labels
    assert read_c3d(path).labels == labels
    assert list(read_c3d_header(path).labels) == labels


def test_non_ascii_and_leading_spaces_round_trip_as_utf8(tmp_path):
    labels = ["lèvre-haut", "  indented", "a:b c", "Ω"]
    path = tmp_path / "text.c3d"
    write_c3d(path, _markers(3, 4), labels, 100.0)
    assert _raw_labels(path) == [x.encode("utf-8") for x in labels]
    assert _ezc3d_labels(path) == labels and _package_labels(path) == labels
    assert read_c3d(path).labels == labels


@pytest.mark.parametrize(
    ("label", "message"),
    [
        ("x" * 256, "256 bytes long; a C3D label holds at most 255"),
        ("é" * 128, "256 bytes long"),
        ("trailing ", "ends in a space"),
        ("", "is empty"),
        ("bell\x07", "control characters"),
        ("\udce9lip", "not UTF-8"),
    ],
)
def test_labels_a_c3d_cannot_give_back_are_refused(tmp_path, label, message):
    path = tmp_path / "bad.c3d"
    with pytest.raises(ValueError, match=message) as info:
        write_c3d(path, _markers(3, 2), ["ok", label], 100.0)
    assert "`labels`[1]" in str(info.value)
    assert not path.exists()
    write_c3d(path, _markers(3, 2), ["ok", "x" * 255], 100.0)  # the longest that fits
    assert read_c3d(path).labels == ["ok", "x" * 255]
    write_c3d(path, _markers(3, 2), ["tab\there", "nose\t"], 100.0)   # a tab is kept, by ezc3d too
    assert read_c3d(path).labels == ["tab\there", "nose\t"]


def test_a_label_the_file_repeats_is_made_unique_with_a_warning(tmp_path):
    path = tmp_path / "twice.c3d"
    write_c3d(path, _markers(3, 4), ["root-1", "root-1", "Root-1", "root-1_2"], 100.0)
    data = read_c3d(path)
    # case differs: not a repeat; the renamed one skips the name the file already has
    assert data.labels == ["root-1", "root-1_3", "Root-1", "root-1_2"]
    assert any("'root-1' occurs more than once" in w for w in data.warnings)
    assert list(read_c3d_header(path).labels) == data.labels


# --- the lenient read --------------------------------------------------------------------------


def _offsets_from_record_start(data: bytes) -> bytes:
    """Break a file the way some writers do: every record's offset to the next record counted
    from the start of the record instead of from the offset word (2 + name length too many)."""
    out = bytearray(data)
    pos = c3d_io._param_start(data) + 4
    while True:
        name_len = struct.unpack_from("b", out, pos)[0]
        if name_len == 0:
            break
        off_pos = pos + 2 + abs(name_len)
        offset = struct.unpack_from("<h", out, off_pos)[0]
        if offset <= 0:
            break
        struct.pack_into("<h", out, off_pos, offset + 2 + abs(name_len))
        pos = off_pos + offset
    return bytes(out)


@pytest.fixture(scope="module")
def lenient_file(tmp_path_factory) -> tuple[Path, Path]:
    """(the broken file, the real file it was made from)."""
    src = DATA / "Vicon.c3d"
    if not src.exists():
        pytest.skip(f"real C3D not available at {src}")
    path = tmp_path_factory.mktemp("lenient") / "vicon-offsets.c3d"
    path.write_bytes(_offsets_from_record_start(src.read_bytes()))
    return path, src


@real
def test_the_built_file_needs_ezc3d_s_lenient_mode(lenient_file):
    path, src = lenient_file
    with pytest.raises(Exception, match="format is not standard"):
        ezc3d.c3d(str(path))
    loose, original = ezc3d.c3d(str(path), ignore_bad_formatting=True), ezc3d.c3d(str(src))
    np.testing.assert_array_equal(loose["data"]["points"], original["data"]["points"])
    assert list(loose["parameters"]["POINT"]["LABELS"]["value"]) == _ezc3d_labels(src)
    with pytest.raises(InputError, match="corrupt parameter section"):  # our walk, by offsets
        c3d_io._check_header(path, path.read_bytes())


@real
def test_the_lenient_read_gives_the_original_data_with_a_warning(lenient_file):
    path, src = lenient_file
    with pytest.raises(InputError, match="offsets do not follow the records") as info:
        read_c3d(path)  # in-process: not lenient unless asked
    assert info.value.file == str(path)
    original = read_c3d(src)
    for data in (read_c3d(path, lenient=True), read_c3d_isolated(path)):
        np.testing.assert_array_equal(data.markers, original.markers)
        np.testing.assert_array_equal(data.analogs, original.analogs)
        assert data.labels == original.labels and data.rate == original.rate == 100.0
        note = " | ".join(data.warnings)
        assert "ignore_bad_formatting" in note and "offsets do not follow the records" in note
        assert "71 of 71 records give an offset to the next record that is not where" in note
    header = read_c3d_header(path)
    assert list(header.labels) == original.labels and header.frames == original.frames == 580
    assert any("ignore_bad_formatting" in w for w in header.warnings)


def test_junk_between_records_is_skipped_by_the_offsets_and_repaired(tmp_path):
    # the other way offsets and records can disagree: bytes that are no record between two
    # records, the offset pointing past them (ezc3d refuses it; our walk follows the offsets)
    path = tmp_path / "take.c3d"
    write_c3d(path, _markers(20, 3), ["root-1", "b", "c"], 100.0)
    data = bytearray(path.read_bytes())
    first = c3d_io._param_start(data) + 4  # the first record: a group, description empty
    name_len = abs(struct.unpack_from("b", data, first)[0])
    off_pos = first + 2 + name_len
    end = off_pos + struct.unpack_from("<h", data, off_pos)[0]
    struct.pack_into("<h", data, off_pos, end - off_pos + 3)
    data_start = (struct.unpack_from("<h", data, 16)[0] - 1) * 512
    assert data[data_start - 3 : data_start] == bytes(3)  # the section's padding, given up
    del data[data_start - 3 : data_start]
    data[end:end] = b"\xff\xfe\xfd"
    junk = tmp_path / "junk.c3d"
    junk.write_bytes(bytes(data))
    with pytest.raises(Exception, match="format is not standard"):
        ezc3d.c3d(str(junk))
    back, original = read_c3d(junk), read_c3d(path)
    np.testing.assert_array_equal(back.markers, original.markers)
    assert back.labels == original.labels
    assert any("repaired in memory" in w for w in back.warnings)


@real
def test_ingest_reads_the_built_file_leniently_and_keeps_its_labels(tmp_path, lenient_file):
    from pipeline.artifacts import RawTake
    from pipeline.engine.item import ItemContext
    from pipeline.formats.wav import write_wav
    from pipeline.mocap.matching import IngestParams
    from stages import ingest

    path, src = lenient_file
    wav = tmp_path / "take.wav"
    write_wav(wav, np.zeros(16000), 16000)
    labels = read_c3d(src).labels  # the marker set declared in the file's own spelling
    ctx = ItemContext(item="ingest/T001", stage="ingest", partition={"take": "T001"},
                      params=IngestParams(), inputs={"c3d": path, "wav": wav}, out_dir=tmp_path,
                      markerset={"labels": labels},
                      take={"id": "T001", "c3d": str(path), "wav": str(wav), "sentences": ["S0001"]})
    summary = ingest.run_item(ctx)
    raw = RawTake.load(tmp_path)
    assert raw.file_labels == tuple(labels) and raw.frames == 580
    assert summary["warnings"] == len(raw.warnings)
    assert any("ignore_bad_formatting" in w for w in raw.warnings)


@real
def test_a_section_the_lenient_walk_cannot_follow_is_refused_without_calling_ezc3d():
    path = DATA / "bad_parameter_section.c3d"
    with pytest.raises(InputError) as info:
        read_c3d_isolated(path)  # lenient by default: refused at once, not a minute then SIGSEGV
    assert info.value.file == str(path)
    assert "corrupt parameter section" in info.value.reason
    assert "lenient mode (records read one after another) was not tried" in info.value.reason
    assert isinstance(read_c3d_headers([path])[path], InputError)


# --- header-only reads -------------------------------------------------------------------------


@real
def test_headers_of_every_real_file_agree_with_the_full_read():
    paths = sorted(DATA.glob("*.c3d"))
    headers = read_c3d_headers(paths)
    assert list(headers) == paths
    for path, header in headers.items():
        try:
            full = read_c3d_isolated(path)
        except InputError as exc:
            assert isinstance(header, InputError), path.name
            assert header.file == str(path) and header.reason == exc.reason, path.name
            continue
        assert not isinstance(header, InputError), f"{path.name}: {header}"
        assert header.file == path
        assert list(header.labels) == full.labels, path.name
        assert (header.rate, header.frames, header.first_frame, header.points) == (
            full.rate, full.frames, full.first_frame, full.markers.shape[1]), path.name
        assert set(header.warnings) <= set(full.warnings), path.name


def test_headers_never_open_what_is_not_a_regular_file(tmp_path):
    fifo = tmp_path / "take.c3d"
    os.mkfifo(fifo)  # opening it for reading would block until a writer came
    good = tmp_path / "good.c3d"
    write_c3d(good, _markers(5, 2), ["root-1", "Lip Up"], 120.0)
    found = read_c3d_headers([fifo, Path("/dev/zero"), tmp_path, tmp_path / "none.c3d", good])
    assert isinstance(found[fifo], InputError) and "not a regular file" in found[fifo].reason
    assert isinstance(found[Path("/dev/zero")], InputError)
    assert "not a regular file" in found[Path("/dev/zero")].reason
    assert "folder" in found[tmp_path].reason  # type: ignore[union-attr]
    assert found[tmp_path / "none.c3d"].reason == "file not found"  # type: ignore[union-attr]
    header = found[good]
    assert not isinstance(header, InputError)
    assert header.labels == ("root-1", "Lip Up") and header.rate == 120.0 and header.frames == 5
    with pytest.raises(InputError, match="not a regular file"):
        read_c3d(fifo)


def test_the_header_of_an_arena_layout_file_needs_no_repair(tmp_path):
    path = tmp_path / "arena.c3d"
    labels = ["root-1", "section1-1", "Unlabeled1"]
    write_c3d(path, _markers(30, 3), labels, 100.0, arena_quirks=True)
    header, full = read_c3d_header(path), read_c3d(path)
    assert list(header.labels) == full.labels == labels and header.frames == full.frames == 30
    assert any("ARENA" in w for w in header.warnings)


def test_a_truncated_file_is_caught_from_its_size(tmp_path):
    path = tmp_path / "take.c3d"
    write_c3d(path, _markers(400, 5), list("ABCDE"), 100.0)
    cut = tmp_path / "cut.c3d"
    cut.write_bytes(path.read_bytes()[:-4000])
    with pytest.raises(InputError, match="truncated: 400 frames announced"):
        read_c3d_header(cut)
    with pytest.raises(InputError, match="truncated"):
        read_c3d(cut)


# --- the single-file commands on the ARENA take ------------------------------------------------


def _pipeline(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, check=False)


@real
def test_inspect_shows_the_arena_labels_as_the_file_spells_them():
    as_json = _pipeline("inspect", ARENA, "--json")
    assert as_json.returncode == 0, as_json.stderr
    info = json.loads(as_json.stdout)
    assert info["labels"] == [x.decode() for x in _raw_labels(ARENA)]
    assert info["labels"][:6] == [f"root-{i}" for i in range(1, 7)] and "Unlabeled1" in info["labels"]
    assert set(info["gap_share_per_marker"]) == set(info["labels"])
    assert "original_labels" not in info
    text = _pipeline("inspect", ARENA)
    assert text.returncode == 0 and "root-1 0%" in text.stdout and "ROOT" not in text.stdout


@real
def test_clean_keeps_the_arena_labels_and_takes_head_labels_in_the_file_s_spelling(tmp_path):
    out = tmp_path / "clean.c3d"
    proc = _pipeline("clean", ARENA, out, "--head-labels", "root-1,root-2,root-3,root-4", "--json")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(proc.stdout)
    assert rep["head_labels"] == ["root-1", "root-2", "root-3", "root-4"] and rep["label_notes"] == []
    assert _raw_labels(out) == _raw_labels(ARENA)
    assert [x.encode() for x in _ezc3d_labels(out)] == _raw_labels(ARENA)
    assert [x.encode() for x in _package_labels(out)] == _raw_labels(ARENA)
    assert rep["markers"] == 38


@real
def test_clean_resolves_another_spelling_and_refuses_an_unknown_label(tmp_path):
    other = _pipeline("clean", ARENA, tmp_path / "a.c3d", "--head-labels", "ROOT-1,Root-2,root-3", "--json")
    assert other.returncode == 0, other.stderr
    rep = json.loads(other.stdout)
    assert rep["head_labels"] == ["root-1", "root-2", "root-3"]
    assert rep["label_notes"] == ["--head-labels 'ROOT-1' matched the file's 'root-1'",
                                  "--head-labels 'Root-2' matched the file's 'root-2'"]

    unknown = _pipeline("clean", ARENA, tmp_path / "b.c3d", "--head-labels", "root-1,root-9,root-3", "--json")
    assert unknown.returncode == 1
    error = json.loads(unknown.stdout)
    assert error["type"] == "InputError" and error["file"] == str(ARENA)
    assert "--head-labels 'root-9' is not a label of the file; nearest: 'root-6'" in error["error"]
    assert not (tmp_path / "b.c3d").exists()

    from pipeline.cli.clean import clean_file

    with pytest.raises(InputError, match="'section1-1' matches several of the file's labels"):
        clean_file(_twice(tmp_path), tmp_path / "c.c3d", head_labels=["section1-1"])


def _twice(tmp_path: Path) -> Path:
    """A take whose labels differ only in case: another spelling cannot choose between them."""
    path = tmp_path / "twice.c3d"
    write_c3d(path, _markers(50, 4), ["Section1-1", "SECTION1-1", "root-1", "root-2"], 100.0)
    return path
