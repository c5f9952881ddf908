"""The sync sources other than the data correlation (pipeline.mocap.sync_sources), each on a file
that has it: a C3D with a TIMECODE group, a Broadcast Wave file with a bext chunk, real speech
with a clap added and a slate marker that stops at the clap; and the takes that have none.

Sign convention: offset_ms > 0 when the audio starts later than the motion; an event at C3D time
t_c is at WAV time t_c - offset_ms / 1000.
"""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import numpy as np
import pytest

from pipeline.artifacts import CleanTake, RawTake
from pipeline.formats.artifacts import load_npz, save_npz
from pipeline.formats.c3d import read_c3d, read_c3d_isolated, write_c3d
from pipeline.formats.wav import read_wav, write_wav
from pipeline.mocap import alignment as al
from pipeline.mocap import sync_sources as ss
from pipeline.mocap.markerset import LABELS
from pipeline.mocap.matching import ingest_take
from pipeline.mocap.status import Status

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
SPEECH = SHARED / "speech"
C3D_DIR = SHARED / "c3d"
real_speech = pytest.mark.skipif(not SPEECH.is_dir(), reason=f"real speech takes not found at {SPEECH}")
real_c3d = pytest.mark.skipif(not C3D_DIR.is_dir(), reason=f"real C3D files not found at {C3D_DIR}")

RATE = 100.0            # capture rate of the test takes
FS = 16000              # the speech WAVs' rate
PAL = {"STANDARD": "PAL", "SUBFRAMESPERFRAME": [4], "DROP_FRAMES": [0], "FIELD_NUMBERS": [0]}


# --------------------------------------------------------------------------------------------
# test takes from the real speech: the mouth markers driven by the solved weights (its README)

def speech_markers(take: str, seconds: float, *, lead_s: float = 0.0, seed: int = 0) -> np.ndarray:
    """(F, 37, 3) mm at RATE: the marker set, its mouth driven by the take's jaw, lower-lip and
    funnel weights from its start, after ``lead_s`` seconds of rest."""
    data = np.load(SPEECH / f"{take}.npz")
    w = np.asarray(data["weights"], dtype=float)
    t_w = np.arange(w.shape[0]) / float(data["fps"])
    n = round((lead_s + seconds) * RATE)
    t = np.arange(n) / RATE - lead_s
    def weight(idx) -> np.ndarray:
        return np.interp(t, t_w, w[:, np.atleast_1d(idx)].mean(axis=1), left=0.0, right=0.0)
    jaw, lip, funnel = weight(int(data["jaw_open_index"])), weight([59, 60]), weight(data["lip_funnel_index"])
    rng = np.random.default_rng(seed)
    idx = {label: i for i, label in enumerate(LABELS)}
    x = np.tile(rng.normal(0, 40, (len(LABELS), 3)), (n, 1, 1))
    x[:, idx["CHIN"], 1] -= 12.0 * jaw
    x[:, idx["LIP_LO_MID"], 1] -= 12.0 * jaw + 4.0 * lip
    x[:, idx["LIP_UP_MID"], 1] += 1.0 * jaw
    for side, sign in (("L", 1.0), ("R", -1.0)):
        x[:, idx[f"MOUTH_CORNER_{side}"], 0] -= sign * 5.0 * funnel
        x[:, idx[f"JAW_{side}"], 1] -= 3.0 * jaw
    return x + rng.normal(0, 0.05, x.shape)


def speech_audio(take: str, seconds: float, *, lead_s: float = 0.0, seed: int = 0) -> np.ndarray:
    """The take's first ``seconds`` after ``lead_s`` s of room noise, on the motion's clock; the
    gated silences filled with noise too (-60 dBFS)."""
    x = read_wav(SPEECH / f"{take}.wav").audio.astype(float)[: int(seconds * FS)]
    x = np.r_[np.zeros(round(lead_s * FS)), x]
    return x + np.random.default_rng(seed).normal(0, 1e-3, x.size)


def heard_at(audio_c3d: np.ndarray, offset_ms: float) -> np.ndarray:
    """What a recorder starting ``offset_ms`` after the capture holds: trim (later) or pad (earlier)."""
    k = round(offset_ms * FS / 1000)
    return audio_c3d[k:] if k >= 0 else np.r_[np.random.default_rng(9).normal(0, 1e-3, -k), audio_c3d]


def add_clap(audio: np.ndarray, at_s: float, *, seed: int = 1) -> np.ndarray:
    """A hand clap at ``at_s``: an 80 ms burst of white noise (broadband), -4 dBFS peak, 6 ms decay."""
    n = int(0.08 * FS)
    burst = np.random.default_rng(seed).normal(0, 0.25, n) * np.exp(-np.arange(n) / (0.006 * FS))
    out = audio.copy()
    i = round(at_s * FS)
    out[i:i + n] += burst
    return out


def slate_track(n_frames: int, stop_s: float, *, start=(300.0, -200.0, 400.0), travel=(0.0, 0.0, -150.0),
                approach_s: float = 0.15) -> np.ndarray:
    """(F, 3) mm: a slate stick (or a hand) at rest, closing over ``approach_s`` faster and
    faster, stopping dead at ``stop_s`` (the clap), then at rest."""
    t = np.arange(n_frames) / RATE
    u = np.clip((t - (stop_s - approach_s)) / approach_s, 0.0, 1.0) ** 3
    return np.asarray(start) + u[:, None] * np.asarray(travel)


def make_take(markers: np.ndarray, audio: np.ndarray, labels=LABELS, **raw_fields) -> tuple[CleanTake, RawTake]:
    face = np.asarray(markers, dtype=float)
    n = face.shape[0]
    status = np.full(face.shape[:2], Status.MEASURED, np.uint8)
    clean = CleanTake(markers=face, face=face, head_pose=np.tile(np.eye(4), (n, 1, 1)), status=status,
                      confidence=np.ones(face.shape[:2], np.float32), labels=tuple(labels), rate=RATE)
    raw = RawTake(markers=face, valid=np.isfinite(face).all(axis=2), analogs=np.zeros((0, 0)),
                  audio=np.asarray(audio, np.float32), labels=tuple(labels), rate=RATE, frames=n,
                  audio_rate=FS, wav="T.wav", **raw_fields)
    return clean, raw


def align(clean: CleanTake, raw: RawTake, **params) -> al.Alignment:
    p = al.AlignParams.from_mapping(params)
    return al.align_take(clean, raw, p, source="T.wav", take="T").alignment


# --------------------------------------------------------------------------------------------
# timecode: the C3D's TIMECODE group

def _tc_file(tmp_path: Path, timecode: dict, *, rate: float = RATE, trial=None, name="tc.c3d") -> Path:
    markers = np.random.default_rng(0).normal(0, 100, (30, 2, 3))
    groups = {"TIMECODE": timecode, **({"TRIAL": trial} if trial else {})}
    write_c3d(tmp_path / name, markers, ["A", "B"], rate, parameters=groups)
    return tmp_path / name


def test_c3d_timecode_of_the_first_frame(tmp_path):
    # frame 1 is at 10:20:30:12 PAL (12/25 s); the file starts at frame 177: 1.76 s later
    path = _tc_file(tmp_path, {**PAL, "OFFSETS": [10, 20, 30, 12]},
                    trial={"ACTUAL_START_FIELD": [177, 0], "ACTUAL_END_FIELD": [206, 0]})
    data = read_c3d(path)
    assert data.timecode_notes == []
    assert data.timecode_s == pytest.approx((10 * 60 + 20) * 60 + 30 + 12 / 25 + 176 / RATE, abs=1e-9)
    # the child-process reader hands it over too
    assert read_c3d_isolated(path).timecode_s == pytest.approx(data.timecode_s, abs=1e-9)


def test_c3d_timecode_as_text_with_subframe_and_ntsc_drop_frame(tmp_path):
    # 01:00:00;00 drop frame is frame 107892 of 29.97 fps: 3599.9964 s; subframe 2 of 4 at 119.88 Hz
    path = _tc_file(tmp_path, {"STANDARD": "NTSC", "DROP_FRAMES": [1], "SUBFRAMESPERFRAME": [4],
                               "OFFSETS": "01:00:00;00.2"}, rate=119.88)
    expected = 107892 * 1001 / 30000 + 2 / (4 * 30000 / 1001)
    assert read_c3d(path).timecode_s == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("timecode, words", [
    ({**PAL, "SUBFRAMESPERFRAME": [5], "OFFSETS": [10, 0, 0, 0]}, "SUBFRAMESPERFRAME 5"),   # 125 Hz, not 100
    ({**PAL, "OFFSETS": [10, 0, 0, 30]}, "out of range"),                                   # FF 30 in PAL
    ({**PAL, "OFFSETS": [1, 2]}, "not a timecode"),                                         # unknown layout
    ({**PAL, "STANDARD": "MARS", "OFFSETS": [10, 0, 0, 0]}, "not a known timecode standard"),
    ({**PAL, "DROP_FRAMES": [1], "OFFSETS": [10, 0, 0, 0]}, "drop frame"),
])
def test_c3d_timecode_that_does_not_fit_gives_a_note_and_no_time(tmp_path, timecode, words):
    data = read_c3d(_tc_file(tmp_path, timecode))
    assert data.timecode_s is None
    assert len(data.timecode_notes) == 1 and words in data.timecode_notes[0]


@real_c3d
@pytest.mark.parametrize("name", ["Vicon.c3d", "Qualisys.c3d", "BTS.c3d", "128analogchannels.c3d",
                                  "arena-facial-sing-first-half.c3d"])
def test_real_files_carry_no_timecode(name):
    # Vicon and 128analogchannels have TRIAL:ACTUAL_START_FIELD, a frame number, BTS a TRIAL:TIME
    # to the second: neither is a timecode
    data = read_c3d(C3D_DIR / name)
    assert data.timecode_s is None and data.timecode_notes == []


@real_c3d
def test_a_real_take_rewritten_with_a_timecode_group(tmp_path):
    real = read_c3d(C3D_DIR / "arena-facial-sing-first-half.c3d")
    out = tmp_path / "sing_tc.c3d"
    write_c3d(out, real.markers, real.original_labels, real.rate,
              parameters={"TIMECODE": {**PAL, "OFFSETS": "14:03:59:24"}})
    back = read_c3d(out)
    assert back.timecode_s == pytest.approx(14 * 3600 + 3 * 60 + 59 + 24 / 25, abs=1e-9)
    np.testing.assert_array_equal(np.isnan(back.markers), np.isnan(real.markers))


# --------------------------------------------------------------------------------------------
# timecode: the WAV's bext chunk

def _bext(time_reference: int, coding_history: str = "") -> bytes:
    """A bext chunk (EBU Tech 3285 v1) laid out by hand: 602 bytes fixed, TimeReference low and
    high 32 bits at offsets 338 and 342 of the chunk data, then the CodingHistory."""
    data = bytearray(602)
    data[0:11] = b"test take 1"                           # Description (256)
    data[256:263] = b"pytest "                            # Originator (32)
    data[320:330] = b"2024-05-06"                         # OriginationDate (10)
    data[330:338] = b"10:20:30"                           # OriginationTime (8)
    data[338:342] = struct.pack("<I", time_reference & 0xFFFFFFFF)
    data[342:346] = struct.pack("<I", time_reference >> 32)
    data[346:348] = struct.pack("<H", 1)                  # Version
    data += coding_history.encode("ascii")
    if len(data) % 2:
        data += b"\0"
    return b"bext" + struct.pack("<I", len(data)) + bytes(data)


def write_bwf(path: Path, audio: np.ndarray, rate: int, time_reference: int, coding_history: str = "") -> Path:
    """A WAV written by soundfile with a bext chunk put in after its fmt chunk."""
    write_wav(path, audio, rate)
    raw = path.read_bytes()
    assert raw[:4] == b"RIFF" and raw[12:16] == b"fmt "
    fmt_end = 20 + struct.unpack("<I", raw[16:20])[0]
    body = raw[12:fmt_end] + _bext(time_reference, coding_history) + raw[fmt_end:]
    path.write_bytes(b"RIFF" + struct.pack("<I", 4 + len(body)) + b"WAVE" + body)
    return path


def test_bwf_time_reference_is_read(tmp_path):
    audio = np.sin(np.arange(4800) / 10.0) * 0.5
    ref = 48000 * 37230 + 12345            # beyond 2**31: the high word matters
    path = write_bwf(tmp_path / "a.wav", audio, 48000, ref, "A=PCM,F=48000,W=16,M=mono,T=pytest\r\n")
    wav = read_wav(path)
    assert wav.time_reference == ref and wav.timecode_notes == ()
    assert wav.timecode_s == pytest.approx(37230 + 12345 / 48000)
    np.testing.assert_allclose(wav.audio, audio, atol=1 / 32767)       # soundfile still reads it
    big = write_bwf(tmp_path / "b.wav", audio, 48000, 2**33 + 7)
    assert read_wav(big).time_reference == 2**33 + 7


def test_bwf_time_reference_at_another_rate_is_noted(tmp_path):
    # the CodingHistory says the last process wrote 48 kHz, the file is 44.1 kHz
    path = write_bwf(tmp_path / "a.wav", np.zeros(441) + 0.1, 44100, 44100 * 100,
                     "A=PCM,F=48000,W=24,M=mono\r\nA=PCM,F=48000,W=16,M=mono\r\n")
    wav = read_wav(path)
    assert wav.time_reference == 44100 * 100
    assert len(wav.timecode_notes) == 1 and "F=48000" in wav.timecode_notes[0]


def test_wav_without_bext_or_with_time_reference_0_has_no_timecode(tmp_path):
    write_wav(tmp_path / "plain.wav", np.zeros(100) + 0.1, 16000)
    assert read_wav(tmp_path / "plain.wav").time_reference is None
    assert read_wav(write_bwf(tmp_path / "zero.wav", np.zeros(100) + 0.1, 16000, 0)).time_reference is None


@real_speech
def test_real_speech_wavs_have_no_bext():
    for wav in sorted(SPEECH.glob("*.wav")):
        assert read_wav(wav).time_reference is None


def test_raw_take_carries_the_timecodes_and_old_artifacts_still_load(tmp_path):
    _, raw = make_take(np.zeros((5, 37, 3)), np.zeros(800), c3d_timecode_s=100.5, wav_timecode_s=100.75,
                       timecode_notes=("x",))
    raw.save(tmp_path)
    back = RawTake.load(tmp_path)
    assert (back.c3d_timecode_s, back.wav_timecode_s, back.timecode_notes) == (100.5, 100.75, ("x",))
    arrays, meta = load_npz(tmp_path / "raw.npz")
    for key in ("c3d_timecode_s", "wav_timecode_s", "timecode_notes"):
        del meta[key]
    save_npz(tmp_path / "old" / "raw.npz", meta, **arrays)
    old = RawTake.load(tmp_path / "old")
    assert (old.c3d_timecode_s, old.wav_timecode_s, old.timecode_notes) == (None, None, ())


# --------------------------------------------------------------------------------------------
# timecode: the offset

def test_timecode_offset_sign_convention():
    # the WAV's first sample recorded 100 ms after the capture's first frame: +100 ms
    found = ss.timecode_offset(36000.0, 36000.1, take_s=10.0, audio_s=10.0)
    assert found.offset is not None and found.offset.method == "timecode"
    assert found.offset.offset_ms == pytest.approx(100.0, abs=1e-6) and found.offset.confidence == 1.0
    assert ss.timecode_offset(36000.1, 36000.0, take_s=10, audio_s=10).offset.offset_ms == pytest.approx(-100.0)
    # across midnight: 23:59:59.5 and 00:00:00.25 are 0.75 s apart
    assert ss.timecode_offset(86399.5, 0.25, take_s=10, audio_s=10).offset.offset_ms == pytest.approx(750.0)


@pytest.mark.parametrize("c3d_s, wav_s, notes, flag", [
    (36000.0, 36000.0 + 7200, (), ss.TIMECODE_IMPLAUSIBLE),     # two hours apart
    (36000.0, 36000.0 + 30, (), ss.TIMECODE_IMPLAUSIBLE),       # 30 s later: a 10 s take never meets it
    (36000.0, 35960.0, (), ss.TIMECODE_IMPLAUSIBLE),            # a 10 s WAV ended 30 s before
    (-5.0, 36000.0, (), ss.TIMECODE_IMPLAUSIBLE),               # negative
    (36000.0, 36000.1, ("rate",), ss.TIMECODE_INCONSISTENT),    # a reader's note
])
def test_timecodes_that_do_not_fit_give_a_flag_and_no_offset(c3d_s, wav_s, notes, flag):
    found = ss.timecode_offset(c3d_s, wav_s, take_s=10.0, audio_s=10.0, notes=notes)
    assert found.offset is None and found.flags == (flag,)
    assert "timecode" in found.details


def test_timecode_on_one_side_only_falls_through_quietly():
    for c3d_s, wav_s in ((36000.0, None), (None, 36000.0)):
        found = ss.timecode_offset(c3d_s, wav_s, take_s=10, audio_s=10)
        assert found.offset is None and found.flags == () and "only the" in found.details["timecode"]
    assert ss.timecode_offset(None, None, take_s=10, audio_s=10) == ss.SyncSources(None)


@real_speech
@pytest.mark.parametrize("offset_ms", [123.4375, -287.0625])     # whole samples at 16 kHz
def test_align_takes_the_offset_from_a_timecoded_c3d_and_bwf(tmp_path, offset_ms):
    # the real files' path: a C3D with a TIMECODE group and a BWF with a bext chunk, through
    # ingest, then align; the WAV really is offset, so the data correlation would agree roughly
    seconds = 6.0
    markers = speech_markers("1114_3_16", seconds, lead_s=1.0)
    audio = heard_at(speech_audio("1114_3_16", seconds, lead_s=1.0), offset_ms)
    c3d_start = (13 * 60 + 5) * 60 + 10 + 7 / 25                 # 13:05:10:07, frame 1
    write_c3d(tmp_path / "t.c3d", markers, LABELS, RATE, parameters={"TIMECODE": {**PAL, "OFFSETS": [13, 5, 10, 7]}})
    reference = round((c3d_start + offset_ms / 1000) * FS)
    write_bwf(tmp_path / "t.wav", np.clip(audio, -1, 1), FS, reference, "A=PCM,F=16000,W=16,M=mono\r\n")
    raw = ingest_take(read_c3d(tmp_path / "t.c3d"), read_wav(tmp_path / "t.wav"), labels=LABELS)
    assert raw.c3d_timecode_s == pytest.approx(c3d_start) and raw.wav_timecode_s == pytest.approx(reference / FS)
    clean, _ = make_take(raw.markers, raw.audio)
    alignment = align(clean, raw)
    assert alignment.method == "timecode" and alignment.confidence == 1.0
    assert alignment.offset_ms == pytest.approx(offset_ms, abs=1.0)
    assert not any(f.startswith("timecode") for f in alignment.flags)
    # the timecode switched off: the data correlation finds about the same
    assert align(clean, raw, use_timecode=False).method != "timecode"


@real_speech
def test_align_with_timecode_on_one_side_or_implausible_falls_through(tmp_path):
    seconds = 6.0
    markers = speech_markers("1114_3_16", seconds, lead_s=1.0)
    audio = heard_at(speech_audio("1114_3_16", seconds, lead_s=1.0), 150.0)
    clean, raw = make_take(markers, audio, c3d_timecode_s=47000.0)
    one_sided = align(clean, raw)
    assert one_sided.method == "xcorr" and "only the C3D" in one_sided.details["timecode"]
    clean, raw = make_take(markers, audio, c3d_timecode_s=47000.0, wav_timecode_s=47000.0 + 5400)
    far = align(clean, raw)
    assert far.method == "xcorr" and ss.TIMECODE_IMPLAUSIBLE in far.flags


# --------------------------------------------------------------------------------------------
# clap or slate

@real_speech
@pytest.mark.parametrize("take", ["1114_2_01", "1114_3_15", "1114_3_16"])
def test_no_clap_in_real_speech(take):
    # the whole recording searched, as it is and with its gated pauses filled with noise
    audio = read_wav(SPEECH / f"{take}.wav").audio.astype(float)
    assert ss.audio_claps(audio, FS, search_s=1e4) == []
    assert ss.audio_claps(speech_audio(take, 1e4), FS, search_s=1e4) == []
    markers = speech_markers(take, 30.0)
    assert ss.motion_claps(markers, LABELS, RATE, search_s=1e4) == []


@real_c3d
@pytest.mark.parametrize("name", ["arena-facial-sing-first-half.c3d", "Vicon.c3d", "Qualisys.c3d",
                                  "bigparlove.c3d", "128analogchannels.c3d"])
def test_no_clap_in_real_captures(name):
    # real raw marker data, the whole take searched: a person singing (label swaps, gaps), gait,
    # a many-marker take
    data = read_c3d(C3D_DIR / name)
    assert ss.motion_claps(data.markers, data.labels, data.rate, search_s=1e4) == []


def test_no_clap_in_the_synthetic_takes():
    from tests.test_align import synth_take

    for seed in range(3):
        take = synth_take(seed=seed, offset_ms=100.0 * seed)
        assert ss.audio_claps(take["audio"].astype(float), take["audio_rate"], search_s=1e4) == []
        assert ss.motion_claps(take["face"], take["labels"], take["rate"], search_s=1e4) == []


@real_speech
def test_a_clap_added_to_real_speech_is_found_once_at_its_onset():
    audio = add_clap(speech_audio("1114_2_01", 8.0, lead_s=1.5), 0.6123)
    claps = ss.audio_claps(audio, FS)
    assert len(claps) == 1 and claps[0].time_s == pytest.approx(0.6123, abs=0.001)


def test_a_slate_that_stops_is_found_and_a_glitch_is_not():
    n = 600
    still = np.random.default_rng(0).normal(0, 0.05, (n, 4, 3)) + np.arange(4)[None, :, None] * 100
    markers = still.copy()
    markers[:, 3] += slate_track(n, 0.8)
    (clap,) = ss.motion_claps(markers, ["A", "B", "C", "SLATE"], RATE)
    assert clap.source == "SLATE" and clap.time_s == pytest.approx(0.8, abs=1 / RATE)
    # tracking glitches: a marker jumps 80 mm away for two frames and back; a label swap jumps
    # 60 mm in one frame and stays (as two markers of the real ARENA take do at 8.2 s)
    glitch = still.copy()
    glitch[50:52, 2] += 80.0
    glitch[400:, 1] += 60.0
    assert ss.motion_claps(glitch, ["A", "B", "C", "D"], RATE) == []
    # the whole head nodding fast moves every marker: not a clap
    nod = still + slate_track(n, 0.8)[:, None, :]
    assert ss.motion_claps(nod, ["A", "B", "C", "D"], RATE) == []


def _clap_take(offset_ms: float, *, claps_s=(0.7,), slate_s: float | None = 0.7, take="1114_2_01",
               seconds=6.0, lead_s=1.5):
    markers = speech_markers(take, seconds, lead_s=lead_s)
    audio = speech_audio(take, seconds, lead_s=lead_s)
    for i, at in enumerate(claps_s):
        audio = add_clap(audio, at, seed=i + 1)
    slate = slate_track(markers.shape[0], slate_s) if slate_s is not None else slate_track(markers.shape[0], 99.0)
    markers = np.concatenate([markers, slate[:, None, :]], axis=1)
    return make_take(markers, heard_at(audio, offset_ms), labels=(*LABELS, "SLATE"))


@real_speech
@pytest.mark.parametrize("offset_ms, take", [(-412.3, "1114_2_01"), (0.0, "1114_3_15"), (187.6, "1114_3_16"),
                                             (655.0, "1114_3_16")])
def test_align_takes_the_offset_from_a_clap(offset_ms, take):
    # 1114_3_16's speech is loud: the clap's 1 ms peak is just below the take's 99th percentile
    clean, raw = _clap_take(offset_ms, take=take)
    alignment = align(clean, raw)
    assert alignment.method == "clap"
    assert alignment.offset_ms == pytest.approx(offset_ms, abs=1000 / RATE)     # one capture frame
    assert alignment.details["clap"]["marker"] == "SLATE"


@real_speech
def test_align_without_a_clear_clap_falls_through():
    # two claps heard, one seen; a clap heard but none seen; a plain speech take
    for kwargs in ({"claps_s": (0.5, 1.0)}, {"slate_s": None}):
        clean, raw = _clap_take(200.0, **kwargs)
        alignment = align(clean, raw)
        assert alignment.method == "xcorr" and "one clear clap on each side" in alignment.details["clap"]
    clean, raw = make_take(speech_markers("1114_3_15", 6.0), heard_at(speech_audio("1114_3_15", 6.0), 200.0))
    plain = align(clean, raw)
    assert plain.method == "xcorr" and plain.details["clap"] == "clap: none in the audio, none in the motion"


@real_speech
def test_priority_manual_then_timecode_then_clap_then_sync_pulse():
    clean, raw = _clap_take(187.6)
    pulse = np.where(np.arange(int(raw.frames * 10)) / 1000.0 >= 0.250, 5.0, 0.0)    # says +250 ms
    raw = dataclasses.replace(raw, analogs=pulse[None], analog_labels=("SYNC",), analog_rate=1000.0)
    assert align(clean, raw).method == "clap"
    pulsed = align(clean, raw, use_clap=False)
    assert pulsed.method == "sync_pulse" and pulsed.offset_ms == pytest.approx(250.0, abs=1.0)
    timed = dataclasses.replace(raw, c3d_timecode_s=40000.0, wav_timecode_s=40000.1876)
    result = align(clean, timed)
    assert result.method == "timecode" and result.offset_ms == pytest.approx(187.6, abs=0.01)
    manual = al.align_take(clean, timed, al.AlignParams(), script=al.TakeScript(offset_ms=10.0)).alignment
    assert manual.method == "manual"
