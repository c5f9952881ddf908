"""Hostile C3D files (issue 17, defects 3, 4 and 7): every read isolated, limits checked before
anything is allocated, garbage headers refused naming the parameter, JSON always valid.

Every reproducer is generated: :func:`sample_c3d` writes a small take (5 markers, 50 frames, two
analog channels at twice the point rate, a PROVENANCE group, a TIMECODE group) into ``tmp_path``
and :func:`set_parameter` / :func:`set_header` change one value in its bytes, as the adversarial
pass did. Each mutation's "before" (what the reader did before these checks) is in the table of
``README.md`` (Hostile C3D files).
"""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.formats.c3d import LIMITS, read_c3d, read_c3d_header, read_c3d_headers, read_c3d_isolated, write_c3d

ROOT = Path(__file__).resolve().parents[1]
SAMPLE_FRAMES, SAMPLE_POINTS = 50, 5


def sample_c3d(path: Path, *, markers: np.ndarray | None = None, analogs: np.ndarray | None = None) -> Path:
    """A small valid take at ``path``: 5 markers around (0.5, 0.5, 0.5) m for 50 frames at 100 Hz,
    analog channels A1, A2 at 200 Hz, a PROVENANCE group (samples 10-19 of M1 filled) and a
    TIMECODE group (PAL, 10:00:00:00)."""
    rng = np.random.default_rng(0)
    if markers is None:
        markers = rng.normal(0, 50, (SAMPLE_FRAMES, SAMPLE_POINTS, 3)) + 500
    if analogs is None:
        analogs = rng.normal(0, 1, (2, 2 * markers.shape[0]))
    status = np.zeros(markers.shape[:2], np.uint8)
    status[10:20, 1] = 1
    write_c3d(path, markers, [f"M{i}" for i in range(markers.shape[1])], 100.0, analogs=analogs,
              analog_rate=200.0, status=status,
              parameters={"TIMECODE": {"STANDARD": "PAL", "OFFSETS": [10, 0, 0, 0], "DROP_FRAMES": [0],
                                       "SUBFRAMESPERFRAME": [4]}})
    return path


def parameter_offsets(data: bytes) -> dict[tuple[str, str], tuple[int, int, tuple[int, ...]]]:
    """``(GROUP, NAME) -> (offset of the value's bytes in the file, data type, dimensions)`` for
    every parameter record, walked by the records' offsets (an Intel file)."""
    pos = (data[0] - 1) * 512 + 4
    groups: dict[int, str] = {}
    out: dict[tuple[str, str], tuple[int, int, tuple[int, ...]]] = {}
    while True:
        name_len, group_id = struct.unpack_from("bb", data, pos)
        if name_len == 0:
            return out
        name = data[pos + 2 : pos + 2 + abs(name_len)].decode()
        offset = struct.unpack_from("<h", data, pos + 2 + abs(name_len))[0]
        body = pos + 4 + abs(name_len)
        if group_id < 0:
            groups[-group_id] = name
        else:
            dtype, n_dims = struct.unpack_from("bB", data, body)
            dims = tuple(data[body + 2 : body + 2 + n_dims])
            out[(groups[group_id], name)] = (body + 2 + n_dims, dtype, dims)
        if offset == 0:
            return out
        pos = pos + 2 + abs(name_len) + offset


_FORMATS = {4: "<f", 2: "<h", 1: "<B"}


def set_parameter(data: bytes, group: str, name: str, *values: float) -> bytes:
    """``data`` with the first values of the numeric parameter ``GROUP:NAME`` replaced."""
    offset, dtype, _ = parameter_offsets(data)[(group, name)]
    out = bytearray(data)
    for i, value in enumerate(values):
        struct.pack_into(_FORMATS[dtype], out, offset + i * dtype, value)
    return bytes(out)


def set_header(data: bytes, byte: int, fmt: str, value: float) -> bytes:
    """``data`` with the header field at ``byte`` (``fmt``: ``<h``, ``<H`` or ``<f``) replaced."""
    out = bytearray(data)
    struct.pack_into(fmt, out, byte, value)
    return bytes(out)


def strict_json(text: str):
    """``json.loads`` that refuses NaN and Infinity (Python's accepts them; JSON does not)."""
    def refuse(token: str):
        raise ValueError(f"invalid JSON token {token}")
    return json.loads(text, parse_constant=refuse)


def _cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout, check=False)


@pytest.fixture()
def sample(tmp_path: Path) -> Path:
    return sample_c3d(tmp_path / "sample.c3d")


# --- defect 3: every read in the isolated child ------------------------------------------------

def _misspelt_analog_scale(sample: Path) -> Path:
    """The adversarial pass's reproducer: one byte of ANALOG:SCALE's name changed (SCALF)."""
    data = bytearray(sample.read_bytes())
    offset = parameter_offsets(bytes(data))[("ANALOG", "SCALE")][0]
    name_at = bytes(data).rindex(b"SCALE", 0, offset)
    data[name_at + 4] = ord("F")
    bad = sample.with_name("scalf.c3d")
    bad.write_bytes(bytes(data))
    return bad


def test_the_misspelt_analog_scale_crashes_ezc3d_in_process(sample):
    """The reproducer is real: ezc3d dies of SIGSEGV reading it in the calling process."""
    bad = _misspelt_analog_scale(sample)
    proc = subprocess.run([sys.executable, "-c", f"import ezc3d; ezc3d.c3d({str(bad)!r})"],
                          capture_output=True, timeout=120, check=False)
    assert proc.returncode < 0, proc.returncode


def test_the_isolated_read_contains_the_crash_naming_the_file_and_the_signal(sample):
    """With our checks skipped (``ignore_bad_formatting``), ezc3d gets the file and crashes in the
    child: the caller gets an InputError, not a signal."""
    bad = _misspelt_analog_scale(sample)
    with pytest.raises(InputError, match=r"ezc3d crashed \(SIGSEGV\)") as info:
        read_c3d_isolated(bad, ignore_bad_formatting=True)
    assert info.value.file == str(bad)


@pytest.mark.slow
def test_inspect_clean_and_align_refuse_the_misspelt_scale_naming_the_file(sample, tmp_path):
    """Before: SIGSEGV (contained in inspect; said to kill align and clean). Now the parameter
    check refuses it before ezc3d sees it, in every command."""
    bad = _misspelt_analog_scale(sample)
    wav = tmp_path / "take.wav"
    from pipeline.formats.wav import write_wav

    write_wav(wav, np.zeros(16000, np.float32), 16000)
    for args in (("inspect", str(bad), "--json"), ("clean", str(bad), str(tmp_path / "out.c3d"), "--json"),
                 ("align", str(bad), str(wav), "--json")):
        proc = _cli(*args)
        assert proc.returncode == 1, (args, proc.returncode, proc.stderr)
        assert "Traceback" not in proc.stderr
        error = strict_json(proc.stdout)
        assert str(bad) in error["file"], (args, error)
        assert "ANALOG:SCALE is missing: ANALOG:USED says 2 channels, one each" in error["error"], (args, error)
    assert not (tmp_path / "out.c3d").exists()


def test_nothing_outside_the_c3d_module_reads_a_c3d_in_process():
    """Every command and stage reads a C3D's data through read_c3d_isolated; the in-process read is
    left to the ingest stage's documented ``isolate: false`` and to benchmarks."""
    allowed = {Path("pipeline/formats/c3d.py"), Path("stages/ingest.py")}
    found = []
    for folder in ("pipeline", "stages"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT)
            text = path.read_text()
            if rel not in allowed and ("read_c3d(" in text or "ezc3d.c3d(" in text):
                found.append(str(rel))
    assert found == []
    ingest = (ROOT / "stages/ingest.py").read_text()
    assert "read_c3d_isolated(c3d_path, timeout_s=p.timeout_s) if p.isolate else read_c3d(c3d_path)" in ingest


# --- defect 4: limits before allocating ---------------------------------------------------------

@pytest.mark.parametrize("length", [2e9, 1e12])
def test_a_provenance_run_length_is_checked_before_it_is_expanded(sample, length):
    """Before: np.repeat asked for 2 GB (2e9) and 931 GiB (1e12), a MemoryError traceback."""
    sample.write_bytes(set_parameter(sample.read_bytes(), "PROVENANCE", "STATUS1", 0.0, length))
    with pytest.raises(InputError, match=r"corrupt PROVENANCE group: PROVENANCE status runs hold \d+ samples, "
                                         r"expected 50x5") as info:
        read_c3d(sample)
    assert info.value.file == str(sample)


@pytest.mark.parametrize(("name", "value", "message"), [
    ("CHUNKS", math.inf, "PROVENANCE:CHUNKS is inf, not a whole"),       # before: OverflowError
    ("CHUNKS", 1e9, "PROVENANCE:CHUNKS is 1000000000 but the group holds another number"),
    ("SHAPE", math.nan, "PROVENANCE:SHAPE is nan, not a whole"),
])
def test_provenance_counts_that_are_not_counts_are_refused(sample, name, value, message):
    sample.write_bytes(set_parameter(sample.read_bytes(), "PROVENANCE", name, value))
    with pytest.raises(InputError, match=message):
        read_c3d(sample)


def test_a_provenance_value_that_is_no_status_code_is_refused(sample):
    sample.write_bytes(set_parameter(sample.read_bytes(), "PROVENANCE", "STATUS1", 7.0))
    with pytest.raises(InputError, match=r"status value 7\.0 is not a status code"):
        read_c3d(sample)


def test_a_provenance_bomb_is_refused_under_a_memory_limit(sample):
    """The 1e12 run through the isolated read, in a process limited to 1 GiB of address space."""
    sample.write_bytes(set_parameter(sample.read_bytes(), "PROVENANCE", "STATUS1", 0.0, 1e12))
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (2**30, 2**30)); "
            "from pipeline.formats.c3d import read_c3d_isolated; from pipeline.errors import InputError\n"
            f"try: read_c3d_isolated({str(sample)!r})\n"
            "except InputError as e: print(e.reason)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                          timeout=120, check=False, env={"PATH": "/usr/bin:/bin", "OPENBLAS_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr
    assert "corrupt PROVENANCE group" in proc.stdout and "MemoryError" not in proc.stdout


HEADER_POINTS, HEADER_ANALOG, HEADER_LAST, HEADER_SCALE, HEADER_DATA, HEADER_RATE = 2, 4, 10, 12, 16, 20


@pytest.mark.parametrize(("mutation", "message"), [
    # limits (LIMITS): before, ezc3d sized its arrays from these
    (("POINT", "USED", 30000), "POINT:USED is 30000, outside the limits 0 to 10000"),
    (("ANALOG", "USED", 30000), "ANALOG:USED is 30000, outside the limits 0 to 4096"),
    (("POINT", "FRAMES", 30000), "truncated: 30000 frames announced"),
    (("header", HEADER_POINTS, "<h", -5), "POINT:USED is 5 but the header says -5 points"),
    # garbage (defect 7): before, each of these returned wrong numbers without a warning
    (("POINT", "RATE", math.inf), "POINT:RATE is inf: not a finite number"),
    (("POINT", "RATE", 0.0), "POINT:RATE is 0, outside the limits 1 to 10000"),
    (("POINT", "RATE", 1e5), "POINT:RATE is 100000, outside the limits 1 to 10000"),
    (("header", HEADER_RATE, "<f", math.inf), "the header's point rate is inf"),
    (("header", HEADER_RATE, "<f", 50.0), "POINT:RATE is 100 Hz but the header says 50 Hz"),
    (("POINT", "SCALE", 0.0), "POINT:SCALE is 0.0: it must be a finite, non-zero number"),
    (("POINT", "SCALE", math.nan), "POINT:SCALE is nan"),
    (("header", HEADER_SCALE, "<f", 0.0), "the header's scale factor is 0.0"),
    (("POINT", "SCALE", 1.0), r"POINT:SCALE \(1\) and the header's scale factor \(-1\) disagree"),
    (("ANALOG", "RATE", 0.0), "ANALOG:RATE is 0, outside the limits"),
    (("ANALOG", "RATE", math.inf), "ANALOG:RATE is inf"),
    (("ANALOG", "RATE", 150.0), r"ANALOG:RATE \(150 Hz\) is not a whole multiple of POINT:RATE \(100 Hz\)"),
    (("header", HEADER_ANALOG, "<h", 0), "the header says 0 analog samples per frame, .* gives 4"),
    (("header", HEADER_DATA, "<h", 0), r"the header's data start \(block 0\) is not after the parameter"),
    (("header", HEADER_DATA, "<h", 1), r"the header's data start \(block 1\) is not after the parameter"),
])
def test_garbage_header_values_are_refused_naming_the_parameter(sample, mutation, message):
    data = sample.read_bytes()
    if mutation[0] == "header":
        data = set_header(data, *mutation[1:])
    else:
        data = set_parameter(data, *mutation)
    sample.write_bytes(data)
    # the header-only read (validate, plan) and the full read refuse it alike, before ezc3d runs
    for read in (read_c3d_header, read_c3d):
        with pytest.raises(InputError, match=message) as info:
            read(sample)
        assert info.value.file == str(sample)
    assert isinstance(read_c3d_headers([sample])[sample], InputError)


def test_the_limits_are_documented_in_the_readme():
    readme = (ROOT / "README.md").read_text()
    for name in LIMITS:
        assert f"`{name}`" in readme, name


def test_refused_headers_are_refused_in_the_caller_before_a_child_starts(sample):
    """read_c3d_isolated runs the header checks itself: the error is raised by the caller's own
    walk of the header (a child's error would come back through the child's stderr)."""
    sample.write_bytes(set_parameter(sample.read_bytes(), "POINT", "RATE", math.inf))
    with pytest.raises(InputError, match="POINT:RATE is inf") as info:
        read_c3d_isolated(sample)
    assert "_section_fields" in [entry.name for entry in info.traceback]


# --- defect 7: implausible data ----------------------------------------------------------------

def test_a_few_coordinates_beyond_100_m_are_marked_missing_with_a_warning(tmp_path):
    markers = np.random.default_rng(1).normal(0, 50, (SAMPLE_FRAMES, SAMPLE_POINTS, 3)) + 500
    markers[7, 2] = [1e19, 0.0, 0.0]          # one corrupt word: 1 of 250 samples
    path = sample_c3d(tmp_path / "spike.c3d", markers=markers)
    data = read_c3d(path)
    assert not data.valid[7, 2] and np.isnan(data.markers[7, 2]).all()
    assert data.valid.sum() == SAMPLE_FRAMES * SAMPLE_POINTS - 1
    assert any("1 samples lie beyond 100 m (up to 1e+19 mm): marked missing" in w for w in data.warnings)
    assert np.abs(data.markers[data.valid]).max() < 1e5


def test_many_coordinates_beyond_100_m_refuse_the_file(tmp_path):
    markers = np.full((SAMPLE_FRAMES, SAMPLE_POINTS, 3), 500.0)
    markers[:, 0] = 2e5                         # a whole marker at 200 m: 20% of the samples
    path = sample_c3d(tmp_path / "far.c3d", markers=markers)
    with pytest.raises(InputError, match=r"50 of 250 measured samples \(20.0%\) lie beyond 100 m"):
        read_c3d(path)


def test_analog_channels_with_non_finite_samples_are_dropped_with_a_warning(tmp_path):
    analogs = np.random.default_rng(2).normal(0, 1, (2, 2 * SAMPLE_FRAMES))
    analogs[1, 5] = np.inf
    data = read_c3d(sample_c3d(tmp_path / "analog.c3d", analogs=analogs))
    assert data.analog_labels == ["A1"] and data.analogs.shape == (1, 2 * SAMPLE_FRAMES)
    assert np.isfinite(data.analogs).all()
    assert any("analog channel(s) A2 hold non-finite samples" in w for w in data.warnings)


def test_analog_gen_scale_nan_drops_every_channel_and_the_analog_rate(sample):
    sample.write_bytes(set_parameter(sample.read_bytes(), "ANALOG", "GEN_SCALE", math.nan))
    data = read_c3d(sample)
    assert data.analogs.shape == (0, 0) and data.analog_labels == [] and data.analog_rate == 0.0
    assert np.isfinite(data.markers[data.valid]).all() and data.valid.all()


@pytest.mark.parametrize(("name", "values"), [("OFFSETS", (math.inf,)), ("SUBFRAMESPERFRAME", (math.nan,)),
                                              ("DROP_FRAMES", (-math.inf,))])
def test_a_non_finite_timecode_gives_a_note_and_no_time(sample, name, values):
    """Before: round(inf) raised OverflowError in the reader (a traceback in the child)."""
    sample.write_bytes(set_parameter(sample.read_bytes(), "TIMECODE", name, *values))
    data = read_c3d(sample)
    assert data.timecode_s is None
    assert data.timecode_notes and f"TIMECODE:{name}" in data.timecode_notes[0]


def test_the_sample_itself_is_read_whole(sample):
    """The reproducers' base reads cleanly: what the mutants break is theirs alone."""
    data = read_c3d(sample)
    assert data.frames == SAMPLE_FRAMES and data.markers.shape[1] == SAMPLE_POINTS and data.valid.all()
    assert data.rate == 100.0 and data.analog_rate == 200.0 and data.analogs.shape == (2, 100)
    assert data.status is not None and int(data.status.sum()) == 10
    assert data.timecode_s == 36000.0 and data.warnings == []


# --- JSON is always valid ----------------------------------------------------------------------

def test_inspect_json_of_an_infinite_rate_is_valid_json_with_the_error(sample):
    """Before: exit 0 and ``"rate": Infinity``, which no JSON parser but Python's reads."""
    sample.write_bytes(set_parameter(sample.read_bytes(), "POINT", "RATE", math.inf))
    proc = _cli("inspect", str(sample), "--json", timeout=120)
    out = strict_json(proc.stdout)
    assert proc.returncode == 1 and out["file"] == str(sample) and "POINT:RATE is inf" in out["error"]


def test_a_command_result_holding_nan_is_an_error_not_invalid_json():
    from pipeline.cli.main import _strict_json

    with pytest.raises(ValueError, match="not finite"):
        _strict_json({"rate": float("inf")})
    assert strict_json(_strict_json({"rate": 100.0})) == {"rate": 100.0}
