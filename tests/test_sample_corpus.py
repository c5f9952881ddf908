"""The sample corpus generator: files read back with ezc3d / soundfile agree with the truth."""

from __future__ import annotations

import itertools
from pathlib import Path

import ezc3d
import numpy as np
import pytest
import soundfile as sf
import yaml

from pipeline.formats import c3d as c3d_io
from pipeline.formats.artifacts import load_npz
from pipeline.mocap import markerset
from pipeline.synthetic import speech
from pipeline.synthetic.corpus import (
    PAPER_SENTENCES,
    generate_corpus,
    main,
    make_take,
    sample_sentences,
)

LABELS = list(markerset.LABELS)
UP, LO = LABELS.index("LIP_UP_MID"), LABELS.index("LIP_LO_MID")
HEAD = [LABELS.index(label) for label in markerset.HEAD]


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sample")
    return generate_corpus(out, n_sentences=3, seed=0, arena_quirks=False)


def _read_points(path: Path) -> tuple[np.ndarray, ezc3d.c3d]:
    c = ezc3d.c3d(str(path))
    return np.transpose(c["data"]["points"][:3], (2, 1, 0)), c


def _takes(manifest: Path) -> list[dict]:
    return yaml.safe_load(manifest.read_text())["takes"]


def _envelope(audio: np.ndarray, rate: int, hop_s: float = 0.005) -> np.ndarray:
    hop = int(rate * hop_s)
    n = len(audio) // hop
    return np.sqrt((audio[: n * hop].reshape(n, hop) ** 2).mean(axis=1))


# ------------------------------------------------------------------------------------------
# sentences and phonemes


def test_sample_sentences_start_with_the_paper_and_are_prefix_stable():
    ten = sample_sentences(10)
    assert [sid for sid, _ in ten] == [f"S{i:04d}" for i in range(1, 11)]
    assert tuple(text for _, text in ten) == PAPER_SENTENCES
    assert ten[0][1] == "saya suka baju yang berwarna merah tua"
    many = sample_sentences(200)
    assert many[:10] == ten
    assert all(4 <= len(text.split()) <= 9 for _, text in many[10:])
    assert len({text for _, text in many}) > 150  # mostly distinct


@pytest.mark.parametrize("n", [0, 1530])
def test_sample_sentences_rejects_out_of_range(n):
    with pytest.raises(ValueError, match="`n`"):
        sample_sentences(n)


def test_g2p_known_answers():
    assert speech.g2p("bunga") == [["b", "u", "ng", "a"]]
    assert speech.g2p("menyirami") == [["m", "e", "ny", "i", "r", "a", "m", "i"]]
    assert speech.g2p("enak") == [["e", "n", "a", "?"]]  # final k is a glottal stop
    assert speech.g2p("syukur khas") == [["sy", "u", "k", "u", "r"], ["kh", "a", "s"]]


def test_visemes_close_lips_on_bilabials_and_open_jaw_on_a():
    rng = np.random.default_rng(0)
    timeline = speech.time_phonemes("mama", rng=rng, start_s=0.5)
    times = np.arange(0.0, 1.5, 0.01)
    controls = speech.viseme_tracks(timeline, times)
    jaw, close = controls[:, 0], controls[:, 2]
    at = {ph: [] for ph in "ma"}
    for ph, t0, t1 in timeline:
        at[ph].append(round(50 * (t0 + t1)))
    assert min(close[at["m"]]) > 0.8 and max(close[at["a"]]) < 0.3
    assert min(jaw[at["a"]]) > 0.6 and max(jaw[at["m"]]) < 0.35
    assert np.abs(controls[:20]).max() < 0.05  # neutral in the leading silence


def test_synthesizer_puts_formants_and_frication_where_phonetics_says():
    timeline = [("a", 0.2, 0.5), ("s", 0.5, 0.8), ("i", 0.8, 1.1), ("m", 1.1, 1.3)]
    audio = speech.synthesize(timeline, 1.8, rate=16000, rng=np.random.default_rng(0))
    assert audio.dtype == np.float32 and audio.shape == (28800,)
    again = speech.synthesize(timeline, 1.8, rate=16000, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(audio, again)
    freqs = np.fft.rfftfreq(2048, 1 / 16000)

    def spectrum(t0: float) -> np.ndarray:
        seg = audio[int(t0 * 16000) : int(t0 * 16000) + 2048].astype(np.float64)
        power = np.abs(np.fft.rfft(seg * np.hanning(seg.size))) ** 2
        return np.convolve(power, np.ones(31), "same")

    a, s, i = spectrum(0.3), spectrum(0.6), spectrum(0.9)
    assert 600 < freqs[np.argmax(a)] < 900  # F1 of /a/ ~750 Hz
    assert 200 < freqs[np.argmax(i)] < 400  # F1 of /i/ ~300 Hz
    band = (freqs > 1900) & (freqs < 2600)  # F2 of /i/ ~2250 Hz stands out of the valley
    valley = (freqs > 1200) & (freqs < 1700)
    assert i[band].max() > 4 * i[valley].max()
    assert s[freqs > 3500].sum() > 0.8 * s.sum()  # /s/ is high-frequency noise
    quiet = audio[int(1.4 * 16000) :].astype(np.float64)
    assert np.sqrt((quiet**2).mean()) < 1e-3  # silence after the last phoneme


# ------------------------------------------------------------------------------------------
# the written corpus


def test_manifest_has_exactly_the_agreed_keys(corpus):
    doc = yaml.safe_load(corpus.read_text())
    assert list(doc) == ["corpus", "sentences", "takes", "markerset", "characters"]
    assert doc["corpus"] == "sample"
    assert doc["sentences"] == [{"id": sid, "text": text} for sid, text in sample_sentences(3)]
    assert [t["id"] for t in doc["takes"]] == ["T001", "T002"]
    assert [t["sentences"] for t in doc["takes"]] == [["S0001"], ["S0002", "S0003"]]
    for take in doc["takes"]:
        assert list(take) == ["id", "c3d", "wav", "sentences"]
        assert (corpus.parent / take["c3d"]).is_file() and (corpus.parent / take["wav"]).is_file()
    assert doc["markerset"] == {"labels": LABELS, "head": list(markerset.HEAD)}
    assert doc["characters"] == ["human", "tortoise", "shrew", "serpent", "goose", "ape"]


def test_c3d_reads_back_with_ezc3d(corpus):
    for take in _takes(corpus):
        points, c = _read_points(corpus.parent / take["c3d"])
        arrays, meta = load_npz(corpus.parent / f"takes/{take['id']}.truth.npz")
        assert c["parameters"]["POINT"]["LABELS"]["value"] == LABELS
        assert c["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(100.0)
        assert c["parameters"]["POINT"]["UNITS"]["value"] == ["mm"]
        assert points.shape == (meta["frames"], 37, 3) == arrays["clean_markers"].shape
        assert arrays["head_pose"].shape == (meta["frames"], 4, 4)
        # the file holds the clean markers plus sub-millimetre noise (float32 storage)
        err = (points - arrays["clean_markers"])[~arrays["gap_mask"]]
        assert 0.1 < err.std() < 0.2 and np.abs(err).max() < 1.5


def test_gaps_are_where_the_truth_says(corpus):
    long_gap_on_lips = False
    for take in _takes(corpus):
        points, c = _read_points(corpus.parent / take["c3d"])
        arrays, meta = load_npz(corpus.parent / f"takes/{take['id']}.truth.npz")
        gaps = arrays["gap_mask"]
        assert gaps.any()
        np.testing.assert_array_equal(np.isnan(points).any(axis=2), gaps)
        residuals = c["data"]["meta_points"]["residuals"][0].T
        assert (residuals[gaps] < 0).all()
        assert not gaps[: int(0.3 * meta["rate"])].any()  # the neutral start is complete
        assert gaps[:, HEAD].sum(axis=1).max() <= 1
        for m in np.flatnonzero(gaps.any(axis=0)):
            runs = np.diff(np.r_[0, gaps[:, m].astype(int), 0])
            lengths = np.flatnonzero(runs == -1) - np.flatnonzero(runs == 1)
            assert (lengths >= 5).all() and (lengths <= 100).all()  # 0.05 .. 1.0 s
            if LABELS[m] in markerset.LIPS and lengths.max() >= 50:
                long_gap_on_lips = True
    assert long_gap_on_lips


def test_speech_in_the_wav_starts_and_ends_where_the_truth_says(corpus):
    for take in _takes(corpus):
        audio, rate = sf.read(corpus.parent / take["wav"], dtype="float64")
        info = sf.info(str(corpus.parent / take["wav"]))
        assert (rate, info.channels, info.subtype) == (16000, 1, "PCM_16")
        _, meta = load_npz(corpus.parent / f"takes/{take['id']}.truth.npz")
        offset_s = meta["offset_ms"] / 1000.0
        env = _envelope(audio, rate)
        loud = np.flatnonzero(env > 0.01) * 0.005
        first, last = meta["phonemes"][0], meta["phonemes"][-1]
        # a stop's closure is silent, so the sound begins between the phoneme's start and end
        assert first[1] - offset_s - 0.01 <= loud[0] <= first[2] - offset_s + 0.01
        assert last[1] - offset_s - 0.01 <= loud[-1] <= last[2] - offset_s + 0.03
        assert loud[0] >= 0.29  # 0.3 s or more of silence before speech
        # silence between sentences
        for (_, t1), (t0, _) in itertools.pairwise(meta["sentence_bounds"]):
            pause = env[int((t1 - offset_s + 0.05) / 0.005) : int((t0 - offset_s - 0.02) / 0.005)]
            assert t0 - t1 >= 0.6 and pause.size and pause.max() < 0.005


def test_offset_is_recovered_by_cross_correlating_mouth_and_sound(corpus):
    """What the align stage will do: lip aperture (C3D) against the log speech envelope (WAV)."""
    for take in _takes(corpus):
        points, _ = _read_points(corpus.parent / take["c3d"])
        _, meta = load_npz(corpus.parent / f"takes/{take['id']}.truth.npz")
        ap = np.linalg.norm(points[:, UP] - points[:, LO], axis=1)
        ok = np.isfinite(ap)
        ap = np.interp(np.arange(ap.size), np.flatnonzero(ok), ap[ok])
        audio, rate = sf.read(corpus.parent / take["wav"], dtype="float64")
        env = np.log(_envelope(audio, rate, hop_s=0.01) + 1e-3)
        x = (ap - ap.mean()) / ap.std()
        y = (env - env.mean()) / env.std()
        scores = {}
        for lag in range(-80, 81):  # audio frame j is C3D frame j + lag
            i0 = max(0, lag)
            k = min(x.size - i0, y.size - (i0 - lag))
            scores[lag] = float(x[i0 : i0 + k] @ y[i0 - lag : i0 - lag + k]) / k
        best = max(scores, key=scores.__getitem__)
        assert best * 10.0 == pytest.approx(meta["offset_ms"], abs=40.0)


def test_mouth_opens_on_open_vowels_and_closes_on_bilabials(corpus):
    for take in _takes(corpus):
        arrays, meta = load_npz(corpus.parent / f"takes/{take['id']}.truth.npz")
        face = arrays["face_clean"]
        aperture = np.linalg.norm(face[:, UP] - face[:, LO], axis=1)
        mid = {ph: [] for ph in ("a", "m", "b", "p")}
        for ph, t0, t1 in meta["phonemes"]:
            if ph in mid:
                mid[ph].append(aperture[round(50 * (t0 + t1))])
        open_vowels = np.array(mid["a"])
        bilabials = np.array(mid["m"] + mid["b"] + mid["p"])
        assert open_vowels.size and bilabials.size
        assert open_vowels.min() > bilabials.max() + 5.0
        assert aperture[meta["neutral_frame"]] == pytest.approx(
            np.linalg.norm(np.subtract(face[0, UP], face[0, LO]))
        )


def test_head_markers_move_rigidly_and_the_truth_is_consistent(corpus):
    for take in _takes(corpus):
        points, _ = _read_points(corpus.parent / take["c3d"])
        arrays, _ = load_npz(corpus.parent / f"takes/{take['id']}.truth.npz")
        pose, face = arrays["head_pose"], arrays["face_clean"]
        # actor = head_pose @ head frame
        actor = np.einsum("fij,fmj->fmi", pose[:, :3, :3], face) + pose[:, None, :3, 3]
        np.testing.assert_allclose(actor, arrays["clean_markers"], atol=1e-9)
        np.testing.assert_allclose(
            face[:, HEAD], np.broadcast_to(face[:1, HEAD], face[:, HEAD].shape)
        )
        # the head moves (a few degrees, a few mm) ...
        assert np.ptp(pose[:, :3, 3], axis=0).max() > 1.0
        assert np.abs(pose[:, :3, :3] - pose[:1, :3, :3]).max() > 0.01
        # ... but the headband stays rigid in the noisy file: pairwise distances up to noise
        for a, b in itertools.combinations(HEAD, 2):
            d = np.linalg.norm(points[:, a] - points[:, b], axis=1)
            d = d[np.isfinite(d)]
            assert d.std() < 0.3 and np.ptp(d) < 2.0


def test_same_call_twice_gives_identical_bytes(corpus, tmp_path):
    again = generate_corpus(tmp_path, n_sentences=3, seed=0, arena_quirks=False)
    assert again.read_bytes() == corpus.read_bytes()
    for take in _takes(corpus):
        for name in (take["c3d"], take["wav"], f"takes/{take['id']}.truth.npz"):
            assert (again.parent / name).read_bytes() == (corpus.parent / name).read_bytes(), name


def test_generation_is_idempotent_and_settings_matter(tmp_path):
    manifest = generate_corpus(
        tmp_path, n_sentences=1, seed=3, offsets_ms=120.0, arena_quirks=False
    )
    wav = tmp_path / "takes" / "T001.wav"
    stamp = wav.stat().st_mtime_ns
    assert (
        generate_corpus(tmp_path, n_sentences=1, seed=3, offsets_ms=120.0, arena_quirks=False)
        == manifest
    )
    assert wav.stat().st_mtime_ns == stamp
    _, meta = load_npz(tmp_path / "takes" / "T001.truth.npz")
    assert meta["offset_ms"] == 120.0
    before = wav.read_bytes()
    generate_corpus(tmp_path, n_sentences=1, seed=4, offsets_ms=120.0, arena_quirks=False)
    assert wav.read_bytes() != before
    assert not list(tmp_path.rglob("*.part"))


def test_drift_stretches_the_audio_clock():
    texts = ["saya suka baju"]
    plain = make_take(texts, seed=1, take_index=0, offset_ms=100.0)
    drifted = make_take(texts, seed=1, take_index=0, offset_ms=100.0, drift_ppm=20000.0)
    assert plain["phonemes"] == drifted["phonemes"]  # the C3D timeline does not change
    np.testing.assert_array_equal(plain["markers"], drifted["markers"])
    speech_s = plain["phonemes"][-1][2] - 0.1
    assert drifted["audio"].size - plain["audio"].size == pytest.approx(
        16000 * speech_s * 0.02, abs=16000 * 0.35
    )


def test_arena_quirks_files_read_back_through_c3d_io(tmp_path):
    manifest = generate_corpus(tmp_path, n_sentences=1, seed=0)
    data = c3d_io.read_c3d(tmp_path / "takes" / "T001.c3d")
    arrays, _meta = load_npz(tmp_path / "takes" / "T001.truth.npz")
    assert manifest.is_file() and data.labels == LABELS and data.rate == pytest.approx(100.0)
    np.testing.assert_array_equal(~data.valid, arrays["gap_mask"])
    np.testing.assert_allclose(
        data.markers[data.valid], arrays["clean_markers"][data.valid], atol=1.5
    )


def test_cli_writes_a_corpus(tmp_path, capsys):
    assert main([str(tmp_path / "c"), "--sentences", "1", "--seed", "2", "--no-arena-quirks"]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "c" / "corpus.yaml")
    assert (tmp_path / "c" / ".complete").is_file()
