"""Ingest (pipeline.mocap.matching and the ingest stage) and pipeline.cli.inspect: marker matching,
raw.npz as the README's "How the stages meet" says, typed parameters and artifact, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.artifacts import ArtifactError, RawTake
from pipeline.cli.inspect import format_inspection, inspect_path
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError, ManifestError
from pipeline.formats.artifacts import load_npz, save_npz
from pipeline.formats.c3d import read_c3d, write_c3d
from pipeline.formats.wav import read_wav, write_wav
from pipeline.mocap.markerset import LABELS, normalise_label
from pipeline.mocap.matching import IngestParams, capture_take, ingest_take, match_markers
from stages import ingest as ingest_stage
from stages.ingest import run_item

RATE = 100.0
AUDIO_RATE = 16000


def _markers(frames: int, labels: list[str], seed: int = 0) -> np.ndarray:
    """Each marker's x coordinate encodes its index in ``labels``: easy to check an order."""
    rng = np.random.default_rng(seed)
    out = rng.normal(scale=2.0, size=(frames, len(labels), 3)) + 500.0
    out[:, :, 0] = 1000.0 + 10.0 * np.arange(len(labels))[None, :]
    return out


def _files(tmp_path: Path, file_labels: list[str], *, frames: int = 50, gaps: bool = True):
    markers = _markers(frames, file_labels)
    if gaps:
        markers[5:9, 2] = np.nan
    c3d = tmp_path / "take.c3d"
    write_c3d(c3d, markers, file_labels, RATE)
    wav = tmp_path / "take.wav"
    t = np.arange(int(frames / RATE * AUDIO_RATE)) / AUDIO_RATE
    write_wav(wav, 0.3 * np.sin(2 * np.pi * 220 * t), AUDIO_RATE)
    return c3d, wav, markers


def test_markers_are_reordered_into_the_marker_set_order(tmp_path):
    canon = list(LABELS)
    shuffled = [canon[i] for i in np.random.default_rng(1).permutation(len(canon))]
    file_labels = [f"actor01:{x}" for x in shuffled]
    c3d, wav, markers = _files(tmp_path, file_labels)
    raw = ingest_take(read_c3d(c3d), read_wav(wav), labels=canon)
    assert isinstance(raw, RawTake)
    assert raw.labels == tuple(canon)
    for i, label in enumerate(canon):
        j = shuffled.index(label)
        np.testing.assert_allclose(raw.markers[:, i], markers[:, j], atol=1e-3, equal_nan=True)
    assert raw.file_labels == tuple(f"actor01:{x}" for x in canon)
    assert raw.gap_share == pytest.approx(4 / (50 * 37))
    assert raw.audio.dtype == np.float32 and raw.audio_rate == AUDIO_RATE


def test_missing_markers_are_named(tmp_path):
    labels = ["HEAD_FL", "HEAD_FR", "CHIN", "NOSE_TIP"]
    c3d, wav, _ = _files(tmp_path, ["HEAD_FL", "CHIN", "NOSE_TIP"])
    with pytest.raises(InputError, match=r"missing markers \[HEAD_FR\]") as info:
        ingest_take(read_c3d(c3d), read_wav(wav), labels=labels, c3d_file=c3d, take="T007")
    assert info.value.take == "T007" and info.value.file == str(c3d)


def test_unexpected_markers_are_an_error_unless_allowed(tmp_path):
    labels = ["HEAD_FL", "CHIN", "NOSE_TIP"]
    c3d, wav, markers = _files(tmp_path, ["HEAD_FL", "CHIN", "Wand:Tip", "NOSE_TIP"])
    data, audio = read_c3d(c3d), read_wav(wav)
    with pytest.raises(InputError, match=r"unexpected markers \[Wand:Tip\]"):
        ingest_take(data, audio, labels=labels)
    raw = ingest_take(data, audio, labels=labels, allow_extra_markers=True)
    np.testing.assert_allclose(raw.markers[:, 2], markers[:, 3], atol=1e-3)
    assert any("Wand:Tip" in w for w in raw.warnings)


def test_label_map_renames_file_labels(tmp_path):
    labels = ["HEAD_FL", "CHIN", "NOSE_TIP"]
    c3d, wav, markers = _files(tmp_path, ["Head FL", "chin", "Nose"], gaps=False)
    raw = ingest_take(read_c3d(c3d), read_wav(wav), labels=labels, label_map={"Nose": "NOSE_TIP"})
    np.testing.assert_allclose(raw.markers, markers, atol=1e-3)


def test_two_markers_mapped_to_one_label_are_an_error(tmp_path):
    c3d, wav, _ = _files(tmp_path, ["A", "B", "C"])
    with pytest.raises(InputError, match="more than once"):
        ingest_take(read_c3d(c3d), read_wav(wav), labels=["A", "C"], label_map={"B": "A"})


def test_bad_labels_argument_is_a_value_error(tmp_path):
    c3d, wav, _ = _files(tmp_path, ["A", "B", "C"])
    with pytest.raises(ValueError, match="`labels`"):
        ingest_take(read_c3d(c3d), read_wav(wav), labels=["A", "A"])


def _ctx(tmp_path: Path, c3d: Path, wav: Path, **params) -> ItemContext:
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    return ItemContext(
        item="ingest/T001",
        stage="ingest",
        partition={"take": "T001"},
        params=IngestParams(**params),
        inputs={"c3d": c3d, "wav": wav},
        out_dir=out,
        markerset={"labels": list(LABELS)},
        take={"id": "T001", "c3d": str(c3d), "wav": str(wav), "sentences": ["S0001"]},
    )


@pytest.mark.parametrize("isolate", [True, False])
def test_run_item_writes_raw_npz_as_the_interfaces_say(tmp_path, isolate):
    c3d, wav, markers = _files(tmp_path, list(LABELS))
    summary = run_item(_ctx(tmp_path, c3d, wav, isolate=isolate))
    arrays, meta = load_npz(tmp_path / "out" / "raw.npz")
    assert set(arrays) == {"markers", "valid", "analogs", "audio"}
    assert arrays["markers"].shape == (50, 37, 3) and arrays["markers"].dtype == np.float64
    assert arrays["valid"].dtype == bool and arrays["valid"].shape == (50, 37)
    assert arrays["analogs"].shape == (0, 0)
    assert arrays["audio"].dtype == np.float32 and arrays["audio"].ndim == 1
    np.testing.assert_allclose(arrays["markers"], markers, atol=1e-3, equal_nan=True)
    required = {"labels", "rate", "units", "frames", "analog_rate", "analog_labels",
                "audio_rate", "audio_channels", "c3d", "wav", "first_frame"}
    assert required <= set(meta)
    assert meta["labels"] == list(LABELS) and meta["units"] == "mm" and meta["rate"] == RATE
    assert meta["frames"] == 50 and meta["audio_rate"] == AUDIO_RATE
    assert meta["audio_channels"] == 1 and meta["c3d"] == str(c3d) and meta["first_frame"] == 1
    assert summary["frames"] == 50 and summary["rate"] == RATE
    assert summary["duration_s"] == pytest.approx(0.5)
    assert summary["audio_duration_s"] == pytest.approx(0.5)
    assert summary["gap_share"] == pytest.approx(4 / (50 * 37))
    raw = RawTake.load(tmp_path / "out")
    assert raw.labels == tuple(LABELS) and raw.c3d == str(c3d) and raw.wav == str(wav)
    np.testing.assert_array_equal(raw.valid, arrays["valid"])


def test_raw_take_refuses_a_wrong_dtype_or_a_missing_array(tmp_path):
    c3d, wav, _ = _files(tmp_path, list(LABELS))
    run_item(_ctx(tmp_path, c3d, wav, isolate=False))
    arrays, meta = load_npz(tmp_path / "out" / "raw.npz")
    bad = tmp_path / "bad" / "raw.npz"
    save_npz(bad, meta, **{**arrays, "audio": arrays["audio"].astype(np.float64)})
    with pytest.raises(ArtifactError, match=r"raw\.npz.*audio has dtype float64, expected float32") as info:
        RawTake.load(bad)
    assert info.value.file == str(bad)
    save_npz(bad, meta, **{k: v for k, v in arrays.items() if k != "valid"})
    with pytest.raises(ArtifactError, match="array 'valid' missing"):
        RawTake.load(bad)
    save_npz(bad, meta, **{**arrays, "valid": arrays["valid"][:10]})
    with pytest.raises(ArtifactError, match="valid axis 0 is 10, but markers says F = 50"):
        RawTake.load(bad)


def test_ingest_params_are_typed_and_a_typo_names_the_key():
    assert ingest_stage.Params is IngestParams
    assert IngestParams().to_dict() == {"allow_extra_markers": False, "label_map": {}, "isolate": True,
                                        "timeout_s": 120.0}
    p = IngestParams.from_mapping({"label_map": {"Nose": "NOSE_TIP"}, "timeout_s": 30})
    assert p.label_map == {"Nose": "NOSE_TIP"} and p.timeout_s == 30.0
    with pytest.raises(ManifestError) as info:
        IngestParams.from_mapping({"isolated": False}, file="corpus.yaml", key="stage_parameters.ingest")
    assert info.value.key_path == "stage_parameters.ingest.isolated"
    with pytest.raises(ManifestError, match=r"expected a value > 0\.0"):
        IngestParams.from_mapping({"timeout_s": 0})


def test_match_markers_and_the_label_rule():
    assert normalise_label(" actor01:Lip  Up Mid ") == "LIP_UP_MID"
    match = match_markers(["s:b", "A", "wand"], ["A", "B"], allow_extra_markers=True)
    assert match.order.tolist() == [1, 0] and match.extra == ("wand",)
    with pytest.raises(InputError, match=r"missing markers \[C\]") as info:
        match_markers(["A", "B"], ["A", "C"], source="x.c3d", take="T9")
    assert info.value.file == "x.c3d" and info.value.take == "T9"


def test_capture_take_keeps_the_file_s_own_labels(tmp_path):
    c3d, wav, markers = _files(tmp_path, ["s:A", "B", "C"])
    raw = capture_take(read_c3d(c3d), read_wav(wav), c3d_file=c3d, wav_file=wav)
    assert raw.labels == raw.file_labels == ("s:A", "B", "C")  # exactly as the file spells them
    np.testing.assert_allclose(raw.markers, markers, atol=1e-3, equal_nan=True)
    assert raw.audio_rate == AUDIO_RATE and raw.frames == 50
    silent = capture_take(read_c3d(c3d))
    assert silent.audio.shape == (0,) and silent.audio_rate == 0


def test_run_item_errors_name_the_take_and_the_file(tmp_path):
    c3d, _, _ = _files(tmp_path, list(LABELS))
    empty = tmp_path / "empty.wav"
    empty.write_bytes(b"")
    with pytest.raises(InputError, match="empty file") as info:
        run_item(_ctx(tmp_path, c3d, empty))
    assert info.value.take == "T001" and info.value.file == str(empty)
    broken = tmp_path / "broken.c3d"
    broken.write_bytes(b"not a c3d at all" * 64)
    with pytest.raises(InputError, match="not a C3D file") as info:
        run_item(_ctx(tmp_path, broken, tmp_path / "take.wav"))
    assert info.value.take == "T001" and info.value.file == str(broken)


# --- wav_io ------------------------------------------------------------------------------------


def test_wav_round_trip_and_errors(tmp_path):
    stereo = np.stack([np.linspace(-0.5, 0.5, 800), np.zeros(800)], axis=1)
    path = tmp_path / "a.wav"
    write_wav(path, stereo, 8000, subtype="FLOAT")
    wav = read_wav(path)
    assert wav.audio.shape == (800, 2) and wav.channels == 2 and wav.subtype == "FLOAT"
    np.testing.assert_allclose(wav.audio, stereo, atol=1e-7)
    assert wav.duration_s == pytest.approx(0.1)
    (tmp_path / "e.wav").write_bytes(b"")
    (tmp_path / "g.wav").write_bytes(b"RIFF" + bytes(100))
    import soundfile as sf

    sf.write(tmp_path / "z.wav", np.zeros(0), 8000)
    for name, message in [("e.wav", "empty file"), ("g.wav", "not a readable audio file"),
                          ("z.wav", "no samples"), ("missing.wav", "file not found")]:
        with pytest.raises(InputError, match=message):
            read_wav(tmp_path / name)
    with pytest.raises(ValueError, match="`subtype`"):
        write_wav(path, stereo, 8000, subtype="MP3")


def test_a_truncated_wav_is_an_input_error_naming_the_file(tmp_path):
    # the header announces 16000 samples; the file is cut in the middle of its data chunk
    whole = tmp_path / "whole.wav"
    write_wav(whole, 0.3 * np.sin(np.arange(16000) / 10.0), AUDIO_RATE)
    data = whole.read_bytes()
    cut = tmp_path / "cut.wav"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated WAV: the header announces 32000 bytes") as info:
        read_wav(cut)
    assert info.value.file == str(cut)
    assert read_wav(whole).frames == 16000  # the check does not fire on a whole file


def test_a_truncated_wav_fails_the_ingest_item_with_the_take_and_the_file(tmp_path):
    c3d, wav, _ = _files(tmp_path, list(LABELS))
    data = wav.read_bytes()
    cut = tmp_path / "cut.wav"
    cut.write_bytes(data[:-100])
    with pytest.raises(InputError, match="truncated WAV") as info:
        run_item(_ctx(tmp_path, c3d, cut, isolate=False))
    assert info.value.take == "T001" and info.value.file == str(cut)
    assert not (tmp_path / "out" / "raw.npz").exists()


@pytest.mark.parametrize("rate", [8000, 22050, 44100, 48000])
def test_ingest_takes_any_audio_rate_as_it_is(tmp_path, rate):
    # ingest does not resample (align does): the rate is the file's, the samples all there
    c3d, _, _ = _files(tmp_path, list(LABELS))
    wav = tmp_path / f"r{rate}.wav"
    samples = int(0.5 * rate)
    write_wav(wav, 0.3 * np.sin(2 * np.pi * 220 * np.arange(samples) / rate), rate)
    summary = run_item(_ctx(tmp_path, c3d, wav, isolate=False))
    arrays, meta = load_npz(tmp_path / "out" / "raw.npz")
    assert meta["audio_rate"] == rate and arrays["audio"].shape == (samples,)
    assert summary["audio_duration_s"] == pytest.approx(0.5)


@pytest.mark.parametrize("subtype", ["FLOAT", "DOUBLE", "PCM_24", "PCM_U8"])
def test_uncompressed_subtypes_are_read_as_float32(tmp_path, subtype):
    import soundfile as sf

    path = tmp_path / f"{subtype}.wav"
    samples = 0.5 * np.sin(np.arange(800) / 7.0)
    sf.write(path, samples, 8000, subtype=subtype)
    wav = read_wav(path)
    assert wav.subtype == subtype and wav.audio.dtype == np.float32 and wav.frames == 800
    np.testing.assert_allclose(wav.audio, samples, atol=1.0 / 100)  # PCM_U8 steps are 1/128


@pytest.mark.parametrize("subtype", ["ULAW", "IMA_ADPCM", "GSM610"])
def test_compressed_subtypes_are_an_input_error_naming_the_file(tmp_path, subtype):
    # libsndfile decodes these silently, lossy and (ADPCM, GSM) padded to the codec's block
    import soundfile as sf

    path = tmp_path / f"{subtype}.wav"
    sf.write(path, 0.5 * np.sin(np.arange(8000) / 7.0), 8000, subtype=subtype)
    with pytest.raises(InputError, match=f"compressed audio \\({subtype}") as info:
        read_wav(path)
    assert info.value.file == str(path)
    assert "re-export the recording as PCM WAV" in info.value.reason


# --- inspect -----------------------------------------------------------------------------------


def test_inspect_c3d_wav_and_a_broken_file(tmp_path):
    c3d, wav, _ = _files(tmp_path, ["s:A", "B", "C"])
    info = inspect_path(c3d)
    assert info["kind"] == "c3d" and info["labels"] == ["s:A", "B", "C"]  # as the file spells them
    assert info["frames"] == 50 and info["rate"] == RATE and info["points"] == 3
    assert info["gap_share_per_marker"]["C"] == pytest.approx(4 / 50)
    assert info["analog_channels"] == 0 and info["first_frame"] == 1
    text = format_inspection(info)
    assert "3 markers, 50 frames at 100 Hz" in text and "C 8%" in text

    audio = inspect_path(wav)
    assert audio["kind"] == "audio" and audio["rate"] == AUDIO_RATE and audio["channels"] == 1
    assert audio["duration_s"] == pytest.approx(0.5)
    assert "16000 Hz" in format_inspection(audio)

    bad = tmp_path / "bad.c3d"
    bad.write_bytes(b"")
    assert inspect_path(bad) == {"error": "empty file (0 bytes)", "file": str(bad)}
    assert "cannot be used: empty file" in format_inspection(inspect_path(bad))
