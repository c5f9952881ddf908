"""Hostile files (issue 17, defects 2, 4, 7 and 9 for WAV, meshes, hashing and the statistics
database): every one ends quickly with an error that names the file and the cause.

Each case is a small reproducer generated into ``tmp_path``: a FIFO (``os.mkfifo``) and a
symlink to ``/dev/zero`` where a take or mesh should be, WAV headers claiming 1 Hz or two hours,
float WAVs of NaN and 1e30, degenerate and garbage meshes, paths with a NUL byte, a folder and
garbage where the statistics database should be.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from pipeline.errors import InputError
from pipeline.formats import files, statsdb
from pipeline.formats.mesh import load_mesh, write_ply
from pipeline.formats.mesh_material import load_mesh_material
from pipeline.formats.wav import read_wav
from pipeline.mocap import alignment as al
from pipeline.mocap import resample
from tests.test_align import _clean_take, _raw_take, synth_take
from tests.test_engine import FIXTURE_STAGES, make_corpus

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def wav_header(rate: int, channels: int, bits: int, n_bytes: int, *, fmt: int = 1) -> bytes:
    """A RIFF WAVE header (``fmt`` 1 PCM, 3 IEEE float) announcing ``n_bytes`` of data."""
    block = channels * bits // 8
    fmt_chunk = struct.pack("<HHIIHH", fmt, channels, rate, rate * block, block, bits)
    return (b"RIFF" + struct.pack("<I", 4 + 8 + len(fmt_chunk) + 8 + n_bytes) + b"WAVE"
            + b"fmt " + struct.pack("<I", len(fmt_chunk)) + fmt_chunk + b"data" + struct.pack("<I", n_bytes))


def write_raw_wav(path: Path, samples: np.ndarray, rate: int, *, channels: int = 1) -> Path:
    """``samples`` (int16 or float32) written as they are behind a header saying ``rate``."""
    fmt, bits = (3, 32) if samples.dtype == np.float32 else (1, 16)
    path.write_bytes(wav_header(rate, channels, bits, samples.nbytes, fmt=fmt) + samples.tobytes())
    return path


def speech_like(n: int = 16000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (0.3 * np.sin(np.arange(n) * 0.05) + 0.05 * rng.standard_normal(n)).astype(np.float32)


# -- defect 2: hangs on a FIFO or /dev/zero --------------------------------------------------------


@pytest.fixture
def hostile_corpus(tmp_path: Path) -> Path:
    """The fixture engine's corpus with T002.c3d a FIFO, T003.wav a symlink to /dev/zero and
    beta's mesh a FIFO."""
    corpus = make_corpus(tmp_path)
    fifo = tmp_path / "takes" / "T002.c3d"
    fifo.unlink()
    os.mkfifo(fifo)
    zero = tmp_path / "takes" / "T003.wav"
    zero.unlink()
    zero.symlink_to("/dev/zero")
    mesh = tmp_path / "chars" / "beta.mesh"
    mesh.unlink()
    os.mkfifo(mesh)
    return corpus


def test_plan_refuses_a_fifo_and_dev_zero_quickly_naming_them(hostile_corpus: Path) -> None:
    tmp = hostile_corpus.parent
    proc = subprocess.run(
        [PY, "-m", "pipeline", "plan", "--corpus", str(hostile_corpus), "--stages-dir", str(FIXTURE_STAGES),
         "--build", str(tmp / "build"), "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=120)   # hashed forever before
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    reasons = {i["item"]: i["reason"] for i in json.loads(proc.stdout)["items"]}
    assert f"{tmp / 'takes' / 'T002.c3d'}: cannot read: is a FIFO (named pipe), not a regular file" in \
        reasons["ingest/T002"]
    assert "take T002" in reasons["ingest/T002"]
    assert "/dev/zero: cannot read: is a character device, not a regular file" in reasons["ingest/T003"]
    assert "beta.mesh: cannot read: is a FIFO (named pipe)" in reasons["rig/beta"]
    assert reasons["ingest/T001"] == "new"


def test_run_fails_the_items_and_releases_the_lock(hostile_corpus: Path) -> None:
    tmp = hostile_corpus.parent
    cmd = [PY, "-m", "pipeline", "run", "--corpus", str(hostile_corpus), "--stages-dir", str(FIXTURE_STAGES),
           "--build", str(tmp / "build"), "--scheduler", "sync"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 2, proc.stdout + proc.stderr      # some items failed, the rest published
    assert "Traceback" not in proc.stderr
    record = json.loads((tmp / "build" / "runs" / "latest" / "run.json").read_text())
    failed = {f["item"]: f for f in record["failures"]}
    assert "FIFO" in failed["ingest/T002"]["message"] and failed["ingest/T002"]["file"].endswith("T002.c3d")
    assert "character device" in failed["ingest/T003"]["message"]
    assert (tmp / "out" / "alpha" / "S0001.json").is_file()       # T001 went through
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert again.returncode == 2, again.stderr                     # the lock was released


def test_hashing_refuses_what_is_not_a_regular_file(tmp_path: Path) -> None:
    from pipeline.engine.state import StateDB, sha256_file

    data = tmp_path / "take.c3d"
    data.write_bytes(b"x" * 3000)
    assert sha256_file(data) == hashlib.sha256(b"x" * 3000).hexdigest()
    fifo = tmp_path / "fifo.c3d"
    os.mkfifo(fifo)
    link = tmp_path / "zero.wav"
    link.symlink_to("/dev/zero")
    for path, what in [(fifo, "a FIFO"), (link, "a character device (a symlink to /dev/zero)"),
                       (tmp_path, "a folder")]:
        with pytest.raises(files.FileRefused, match=f"is {re.escape(what)}") as info:
            sha256_file(path)
        assert info.value.filename == str(path)
    with pytest.raises(files.FileRefused, match="NUL byte"):
        sha256_file(str(data) + "\0.c3d")
    with pytest.raises(files.FileRefused, match="more than the 1000 B"):
        sha256_file(data, limit=1000)
    state = StateDB(tmp_path / "state.sqlite")
    assert state.file_digest(data) == sha256_file(data)
    with pytest.raises(files.FileRefused, match="FIFO"):
        state.file_digest(fifo)
    with pytest.raises(FileNotFoundError):
        state.file_digest(tmp_path / "missing.c3d")
    state.close()


def test_a_file_giving_more_than_the_limit_is_cut_off(tmp_path: Path) -> None:
    # /proc files report size 0 and give data: the limit is counted while reading
    with files.open_regular("/proc/self/status") as fh, pytest.raises(files.FileRefused, match="gives more than"):
        b"".join(files.read_limited(fh, "/proc/self/status", limit=10))


# -- defect 4 and 7: WAV memory bombs and garbage ----------------------------------------------------


def test_a_wav_claiming_1_hz_is_refused_from_its_header(tmp_path: Path) -> None:
    # resample_poly to 16 kHz allocated 7 GiB for this before
    pcm = (speech_like(60000) * 32767).astype(np.int16)
    for rate in (1, 100, 500_000):
        path = write_raw_wav(tmp_path / f"r{rate}.wav", pcm, rate)
        with pytest.raises(InputError, match=f"sample rate {rate} Hz is outside the plausible 8000..384000") as info:
            read_wav(path)
        assert info.value.file == str(path)
    assert read_wav(write_raw_wav(tmp_path / "ok.wav", pcm, 8000)).rate == 8000


def test_two_hours_of_silence_are_refused_before_any_sample_is_read(tmp_path: Path) -> None:
    path = tmp_path / "silence.wav"
    n = 2 * 3600 * 44100 * 2
    with open(path, "wb") as fh:                    # sparse: 635 MB that take no disk
        fh.write(wav_header(44100, 1, 16, n))
        fh.truncate(fh.tell() + n)
    code = ("import resource, sys\n"
            "resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))\n"   # a float32 read alone is 1.2 GiB
            "from pipeline.formats.wav import read_wav\n"
            "from pipeline.errors import InputError\n"
            "try:\n    read_wav(sys.argv[1])\nexcept InputError as exc:\n    print(exc)\n")
    proc = subprocess.run([PY, "-c", code, str(path)], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == (f"{path}: 120.0 minutes of audio, more than the 60-minute limit of a take's "
                                   "recording; cut the recording to the take (header: 44100 Hz, 1 channel, "
                                   "317520000 frames)")


def test_channel_count_and_sample_limits(tmp_path: Path) -> None:
    assert str(resample.audio_problem(48000, 1000, 65)).startswith("65 channels: expected 1 to 64")
    assert "more than the 268435456 samples" in str(resample.audio_problem(48000, 48000 * 1800, 8))
    assert resample.audio_problem(384000, 384000 * 60, 2) is None
    path = tmp_path / "c65.wav"
    path.write_bytes(wav_header(16000, 65, 16, 65 * 2 * 100) + bytes(65 * 2 * 100))
    with pytest.raises(InputError, match="65 channels"):
        read_wav(path)


@pytest.mark.parametrize(("bad", "message"), [
    (np.nan, "non-finite samples"), (np.inf, "non-finite samples"), (-np.inf, "non-finite samples"),
    (1e30, "samples reach 1e\\+30 where full scale is 1"), (32767.0, "samples reach 3.28e\\+04"),
])
def test_float_wav_garbage_is_refused_naming_where(tmp_path: Path, bad: float, message: str) -> None:
    audio = speech_like(600_000)            # three blocks: the bad sample in the third
    audio[555_555] = bad
    path = tmp_path / "bad.wav"
    sf.write(path, audio, 16000, subtype="FLOAT")
    with pytest.raises(InputError, match=message) as info:
        read_wav(path)
    assert info.value.file == str(path)
    assert "samples 524288 to 600000" in info.value.reason


def test_float_overs_within_the_limit_are_audio(tmp_path: Path) -> None:
    audio = speech_like() * 5.0             # +14 dB over full scale: loud, not garbage
    sf.write(tmp_path / "loud.wav", audio, 16000, subtype="FLOAT")
    assert np.array_equal(read_wav(tmp_path / "loud.wav").audio, audio)


@pytest.mark.parametrize(("channels", "subtype"), [(1, "PCM_16"), (2, "FLOAT"), (3, "PCM_24")])
def test_the_block_read_equals_soundfiles_whole_read(tmp_path: Path, channels: int, subtype: str) -> None:
    rng = np.random.default_rng(channels)
    audio = rng.uniform(-0.9, 0.9, (3 * (1 << 18) + 12345, channels))
    path = tmp_path / "long.wav"
    sf.write(path, audio[:, 0] if channels == 1 else audio, 22050, subtype=subtype)
    expected, _ = sf.read(path, dtype="float32", always_2d=False)
    got = read_wav(path)
    assert got.audio.dtype == np.float32 and got.audio.shape == expected.shape and got.audio.flags.c_contiguous
    assert np.array_equal(got.audio, expected)
    assert got.frames == len(expected) and got.channels == channels


def test_only_regular_wav_files_are_opened(tmp_path: Path) -> None:
    fifo = tmp_path / "take.wav"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="is a FIFO"):
        read_wav(fifo)
    link = tmp_path / "zero.wav"
    link.symlink_to("/dev/zero")
    with pytest.raises(InputError, match="is a character device"):
        read_wav(link)
    with pytest.raises(InputError, match="NUL byte") as info:
        read_wav(str(tmp_path / "a\0b.wav"))
    assert str(info.value.file).endswith("a\\0b.wav")


def test_align_refuses_audio_outside_the_limits_before_resampling() -> None:
    take = synth_take(n_sentences=1)
    clean = _clean_take(take)
    params = al.AlignParams()
    cases = [
        (_raw_take(take, audio=take["audio"]), {"audio_rate": 1}, "sample rate 1 Hz is outside"),
        (_raw_take(take, audio=take["audio"]), {"audio_rate": 100}, "sample rate 100 Hz is outside"),
        (_raw_take(take, audio=np.full(1000, 1e30, np.float32)), {}, "samples reach 1e\\+30"),
        (_raw_take(take, audio=np.r_[take["audio"][:10], np.nan].astype(np.float32)), {}, "non-finite samples"),
    ]
    for raw, change, message in cases:
        if change:
            raw = dataclasses.replace(raw, audio_rate=change["audio_rate"])
        with pytest.raises(InputError, match=message) as info:
            al.align_take(clean, raw, params, source="T.wav", take="T")
        assert info.value.file == "T.wav" and info.value.take == "T"


def test_resample_audio_checks_rates_and_output_size_first() -> None:
    x = np.zeros(100)
    with pytest.raises(ValueError, match="rate: expected an integer from 8000 to 384000 Hz, got 1"):
        resample.resample_audio(x, 1, 16000)
    with pytest.raises(ValueError, match="out_rate: expected an integer"):
        resample.resample_audio(x, 16000, 16000.5)       # type: ignore[arg-type]
    y = resample.resample_audio(np.sin(np.arange(4800) / 10), 48000, 16000)
    assert y.shape == (1600,) and np.isfinite(y).all()


# -- defect 9: meshes whose errors named nothing ----------------------------------------------------------


def _obj(path: Path, vertices: list[tuple[float, float, float]], faces: list[tuple[int, int, int]]) -> Path:
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in vertices)
                    + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces))
    return path


@pytest.mark.parametrize(("vertices", "message"), [
    ([(1.0, 2.0, 3.0)] * 300, "the mesh is flat: no extent along X, Y, Z"),                 # ZeroDivisionError
    ([(0.0, 0.0, 0.0), (1.0, 1.0, 0.0), (0.0, 1.0, 1.0)] * 100, "triangles use 3 distinct vertex positions"),
])
def test_character_init_refuses_a_degenerate_mesh(tmp_path: Path, vertices, message: str) -> None:
    from pipeline.characters.manifest import init_character

    mesh = _obj(tmp_path / "degenerate.obj", vertices, [(i, i + 1, i + 2) for i in range(len(vertices) - 2)])
    for facing in (None, "+Z"):                         # --facing +Z went on to StopIteration
        with pytest.raises(InputError, match=message) as info:
            init_character(mesh, tmp_path / "c.yaml", facing=facing)
        assert Path(str(info.value.file)) == mesh.resolve()
    assert not (tmp_path / "c.yaml").exists()


@pytest.mark.parametrize("suffix", [".obj", ".stl", ".off"])
def test_garbage_text_meshes_name_the_file_and_the_cause(tmp_path: Path, suffix: str) -> None:
    # trimesh guessed the encoding with charset_normalizer, which is not installed
    path = tmp_path / f"garbage{suffix}"
    path.write_bytes(np.random.default_rng(1).bytes(3000))
    with pytest.raises(InputError, match=f"not a text {suffix[1:].upper()} file: it holds binary data") as info:
        load_mesh(path)
    assert info.value.file == str(path)


def test_a_latin1_obj_reads_without_an_encoding_guess(tmp_path: Path) -> None:
    v, f = _tetra()
    text = "# t\xeate de d\xe9mo\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in v) + \
        "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f)
    path = tmp_path / "latin1.obj"
    path.write_bytes(text.encode("latin-1"))
    vertices, faces = load_mesh(path)
    assert np.array_equal(vertices, v) and np.array_equal(faces, f)


def _tetra() -> tuple[np.ndarray, np.ndarray]:
    return (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float),
            np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))


def test_garbage_gltf_usd_and_ply_give_short_causes(tmp_path: Path) -> None:
    junk = np.random.default_rng(2).bytes(3000)
    expected = {".gltf": "not a glTF file: it is not JSON", ".glb": "incorrect header on GLB file",
                ".usda": "is not a valid usda layer", ".usdc": "crate bootstrap section corrupt",
                ".ply": "Not a ply file"}
    for suffix, message in expected.items():
        path = tmp_path / f"junk{suffix}"
        path.write_bytes(junk)
        with pytest.raises(InputError, match=message) as info:
            load_mesh(path)
        assert info.value.file == str(path) and "\n" not in str(info.value) and len(str(info.value)) < 500


def test_meshes_and_the_files_they_name_must_be_regular_files(tmp_path: Path) -> None:
    fifo = tmp_path / "head.ply"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="is a FIFO"):
        load_mesh(fifo)
    with pytest.raises(InputError, match="NUL byte"):
        load_mesh(str(tmp_path / "a\0.obj"))
    # an OBJ whose MTL, and a PLY whose texture, is a FIFO: trimesh read it forever
    v, f = _tetra()
    os.mkfifo(tmp_path / "skin.mtl")
    obj = tmp_path / "head.obj"
    obj.write_text("mtllib skin.mtl\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in v)
                   + "usemtl skin\n" + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f))
    code = ("import sys\nfrom pipeline.formats.mesh_material import load_mesh_material\n"
            "m = load_mesh_material(sys.argv[1])\nprint(sorted(m.given))\n")
    proc = subprocess.run([PY, "-c", code, str(obj)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"                     # the material is the default grey
    write_ply(tmp_path / "plain.ply", v, f)
    assert load_mesh_material(tmp_path / "plain.ply").given == frozenset()


# -- defect 9: the statistics database ------------------------------------------------------------------


def test_statistics_database_errors_name_the_file(tmp_path: Path) -> None:
    folder = tmp_path / "folder.sqlite"
    folder.mkdir()
    garbage = tmp_path / "garbage.sqlite"
    garbage.write_bytes(np.random.default_rng(3).bytes(5000))
    fifo = tmp_path / "fifo.sqlite"
    os.mkfifo(fifo)
    wal_folder = tmp_path / "wal.sqlite"
    statsdb.append_run(wal_folder, {"run_id": "r1"}, [{"sentence": "S1", "character": "c", "std": 1.0}])
    for extra in (".sqlite-wal", ".sqlite-shm"):
        (tmp_path / f"wal{extra}").unlink(missing_ok=True)
    (tmp_path / "wal.sqlite-wal").mkdir()
    cases = [(folder, "is a folder, not a regular file"),
             (garbage, "statistics database: file is not a database: not an SQLite database"),
             (fifo, "is a FIFO"),
             (wal_folder, "statistics database: unable to open database file: cannot open it or its -wal"),
             (Path(str(tmp_path / "a\0.sqlite")), "NUL byte")]
    for path, message in cases:
        for call in (statsdb.read_runs, lambda p: statsdb.append_run(p, {"run_id": "r2"}, []),
                     lambda p: statsdb.read_figure(p, "std")):
            with pytest.raises(InputError, match=message) as info:
                call(path)
            assert info.value.file == str(path).replace("\0", "\\0")


def test_a_truncated_database_is_named(tmp_path: Path) -> None:
    db = tmp_path / "stats.sqlite"
    statsdb.append_run(db, {"run_id": "r1"}, [{"sentence": f"S{i}", "character": "c", "std": 1.0}
                                              for i in range(200)])
    os.truncate(db, 4096 + 100)            # cut short mid-page (a copy interrupted)
    with pytest.raises(InputError, match="statistics database: database disk image is malformed") as info:
        statsdb.read_take_stats(db)
    assert info.value.file == str(db)
