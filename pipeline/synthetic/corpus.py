"""A deterministic sample corpus: a synthetic actor "records" Indonesian sentences as C3D + WAV.

The actor wears the lab's 37 markers (:mod:`pipeline.mocap.markerset`: 4 on a headband, 33 on the face)
and speaks the paper's 10 test sentences (Table 3 of the lab paper), then, for larger corpora,
generated Indonesian-looking sentences. Every take is written as

- ``takes/T###.c3d``: markers (F, M, 3) in millimetres at 100 fps, with speech-driven jaw and lip
  motion, blinks, brow raises, rigid head motion, 0.15 mm noise and occlusion gaps (NaN);
- ``takes/T###.wav``: 16-bit mono speech from :mod:`pipeline.synthetic.speech` on the same phoneme timeline,
  started ``offset_ms`` after the motion (positive = audio starts later), optionally drifting;
- ``takes/T###.truth.npz``: the ground truth (clean markers, gap mask, head pose, head-frame face,
  offset, drift, sentence boundaries and phoneme timings in C3D time).

and ``corpus.yaml`` lists sentences, takes, marker set and characters. The same call gives
byte-identical files.

Time: an event at C3D time ``t`` (seconds from frame 0) is in the WAV at
``t_wav = (t - offset_ms / 1000) * (1 + drift_ppm * 1e-6)``.

Head frame (mm): origin midway between the ears, +x the actor's left, +y up, +z forward (out of
the face). Actor space: ``actor = head_pose @ head_frame`` with a headrest-height base pose.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pipeline.formats.artifacts import atomic_path, save_npz
from pipeline.formats.c3d import write_c3d
from pipeline.formats.wav import write_wav
from pipeline.mocap import markerset
from pipeline.synthetic import speech

__all__ = [
    "CHARACTERS",
    "NEUTRAL",
    "PAPER_SENTENCES",
    "generate_corpus",
    "main",
    "make_take",
    "sample_sentences",
]

GENERATOR_VERSION = 1
RATE = 100.0
NOISE_MM = 0.15
MAX_SENTENCES = 1529
CHARACTERS: tuple[str, ...] = ("human", "tortoise", "shrew", "serpent", "goose", "ape")

PAPER_SENTENCES: tuple[str, ...] = (
    "saya suka baju yang berwarna merah tua",
    "boneka beruang di toko itu lucu sekali",
    "sepatuku kotor belum aku cuci dari kemarin",
    "jalan itu ramai sekali setiap pagi hari",
    "lusa aku akan pergi ke rumah paman",
    "besok saya pergi ke toko baju bersama ibu",
    "toko itu buka mulai jam enam pagi",
    "ibu menyirami bunga di halaman setiap sore",
    "buanglah sampah di tempat yang telah disediakan",
    "masakan nenek paling enak di rumah kami",
)

NEUTRAL = markerset.NEUTRAL_FACE_MM   # the actor's neutral face, shared with init_character

_LABELS = markerset.LABELS
_IDX = {label: i for i, label in enumerate(_LABELS)}
_JAW_PIVOT = np.array([0.0, -10.0, 5.0])  # near the temporomandibular joints
_JAW_MAX_RAD = math.radians(9.0)
_JAW_WEIGHT = {
    "CHIN": 1.0,
    "JAW_L": 1.0,
    "JAW_R": 1.0,
    "LIP_LO_MID": 0.9,
    "LIP_LO_L": 0.85,
    "LIP_LO_R": 0.85,
    "MOUTH_CORNER_L": 0.45,
    "MOUTH_CORNER_R": 0.45,
    "PUFF_L": 0.3,
    "PUFF_R": 0.3,
    "LIP_UP_MID": 0.05,
    "LIP_UP_L": 0.05,
    "LIP_UP_R": 0.05,
}

# ------------------------------------------------------------------------------------------
# sentences

_SUBJECTS = (
    "saya",
    "aku",
    "kami",
    "kita",
    "dia",
    "mereka",
    "ibu",
    "ayah",
    "adik",
    "kakak",
    "nenek",
    "kakek",
    "paman",
    "bibi",
    "teman saya",
    "guru kami",
    "anak itu",
    "tetangga kami",
)
_VERBS_OBJ = (
    ("makan", ("nasi", "roti", "ikan", "sayur", "buah", "kue")),
    ("minum", ("air", "kopi", "teh", "susu")),
    ("membeli", ("baju", "sepatu", "buku", "beras", "sayur", "tas baru")),
    ("membaca", ("buku", "koran", "surat", "cerita")),
    ("menulis", ("surat", "cerita", "nama", "pesan")),
    ("mencuci", ("baju", "piring", "sepatu", "mobil")),
    ("memasak", ("nasi", "sayur", "ikan", "sup")),
    ("membawa", ("tas", "payung", "bunga", "buku")),
    ("melihat", ("burung", "kucing", "bulan", "gunung")),
    ("mencari", ("kunci", "kucing", "buku", "jalan")),
)
_VERBS_INTRANS = ("pergi", "pulang", "tidur", "bekerja", "belajar", "bermain", "duduk", "datang")
_VERBS_MOTION = frozenset({"pergi", "pulang", "datang"})
_PLACES_AT = (
    "di rumah",
    "di pasar",
    "di sekolah",
    "di kantor",
    "di taman",
    "di dapur",
    "di halaman",
    "di rumah nenek",
    "di kota",
)
_PLACES_TO = ("ke pasar", "ke sekolah", "ke kota", "ke rumah nenek", "ke kantor", "ke taman")
_TIMES = (
    "pagi ini",
    "besok",
    "kemarin",
    "setiap hari",
    "nanti malam",
    "sore ini",
    "minggu depan",
    "tadi pagi",
    "setiap sore",
    "hari ini",
)
_TAILS = ("bersama ibu", "dengan cepat", "sekali lagi", "bersama teman", "sendiri", "lagi")


def _generated_sentence(index: int, attempt: int = 0) -> str:
    """Sentence number ``index`` (0-based, beyond the paper's ten), 5-9 words, deterministic.

    Subject, verb (with an object for transitive verbs), then optional place (``ke`` only after
    verbs of motion), time and manner phrases.
    """
    rng = np.random.default_rng([0x1D0, index, attempt])
    for _ in range(50):
        parts = [str(rng.choice(_SUBJECTS))]
        if rng.random() < 0.7:
            verb, objects = _VERBS_OBJ[int(rng.integers(len(_VERBS_OBJ)))]
            parts += [verb, str(rng.choice(objects))]
            places: tuple[str, ...] = _PLACES_AT
        else:
            verb = str(rng.choice(_VERBS_INTRANS))
            parts.append(verb)
            places = _PLACES_TO + _PLACES_AT if verb in _VERBS_MOTION else _PLACES_AT
        if rng.random() < 0.8:
            parts.append(str(rng.choice(places)))
        if rng.random() < 0.7:
            parts.append(str(rng.choice(_TIMES)))
        if rng.random() < 0.4:
            parts.append(str(rng.choice(_TAILS)))
        text = " ".join(parts)
        if 5 <= len(text.split()) <= 9:
            return text
    return "saya pergi ke pasar besok pagi"


def sample_sentences(n: int) -> list[tuple[str, str]]:
    """The first ``n`` sentences of the sample corpus as ``(id, text)``.

    The paper's ten test sentences come first (S0001..S0010), then distinct generated sentences of
    5-9 common Indonesian words. ``sample_sentences(n)[:k] == sample_sentences(k)``.

    Raises
    ------
    ValueError
        if ``n`` is not in 1..1529.
    """
    if not (1 <= int(n) <= MAX_SENTENCES):
        raise ValueError(f"`n` must be in 1..{MAX_SENTENCES} sentences, got {n!r}")
    texts = list(PAPER_SENTENCES[: int(n)])
    seen = set(texts)
    for i in range(len(texts), int(n)):
        attempt = 0
        text = _generated_sentence(i)
        while text in seen:  # every sentence once
            attempt += 1
            text = _generated_sentence(i, attempt)
        seen.add(text)
        texts.append(text)
    return [(f"S{i + 1:04d}", text) for i, text in enumerate(texts)]


def _group_takes(n: int, sentences_per_take: int | Sequence[int] | None) -> list[int]:
    """Sentence counts per take: cycles 1, 2, 3 by default (10 sentences -> 6 takes)."""
    if sentences_per_take is None:
        pattern: list[int] = [1, 2, 3]
    elif isinstance(sentences_per_take, int):
        pattern = [sentences_per_take]
    else:
        pattern = [int(k) for k in sentences_per_take]
    if not pattern or min(pattern) < 1:
        raise ValueError(
            "`sentences_per_take` must be a positive int or a sequence of them, "
            f"got {sentences_per_take!r}"
        )
    counts: list[int] = []
    left = n
    while left > 0:
        k = min(pattern[len(counts) % len(pattern)], left)
        counts.append(k)
        left -= k
    return counts


def _default_offsets(n_takes: int, seed: int) -> list[float]:
    """Offsets spread over -500..+500 ms by a golden-ratio sequence (0.1 ms steps)."""
    golden = 0.6180339887498949
    start = (0.5 + 0.37 * seed) % 1.0
    return [round(-500.0 + 1000.0 * ((start + k * golden) % 1.0), 1) for k in range(n_takes)]


# ------------------------------------------------------------------------------------------
# small deterministic maths (scalar libm, no SIMD transcendental ufuncs)

_vsin = np.frompyfunc(math.sin, 1, 1)
_vcos = np.frompyfunc(math.cos, 1, 1)


def _sin(x: np.ndarray) -> np.ndarray:
    return np.asarray(_vsin(np.asarray(x, dtype=np.float64)), dtype=np.float64)


def _cos(x: np.ndarray) -> np.ndarray:
    return np.asarray(_vcos(np.asarray(x, dtype=np.float64)), dtype=np.float64)


def _euler(rx: np.ndarray, ry: np.ndarray, rz: np.ndarray) -> np.ndarray:
    """(F,) angles (rad) -> (F, 3, 3) rotations ``Rz @ Ry @ Rx``, element by element."""
    cx, sx, cy, sy, cz, sz = _cos(rx), _sin(rx), _cos(ry), _sin(ry), _cos(rz), _sin(rz)
    r = np.empty((len(cx), 3, 3))
    r[:, 0, 0] = cz * cy
    r[:, 0, 1] = cz * sy * sx - sz * cx
    r[:, 0, 2] = cz * sy * cx + sz * sx
    r[:, 1, 0] = sz * cy
    r[:, 1, 1] = sz * sy * sx + cz * cx
    r[:, 1, 2] = sz * sy * cx - cz * sx
    r[:, 2, 0] = -sy
    r[:, 2, 1] = cy * sx
    r[:, 2, 2] = cy * cx
    return r


def _matmul33(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3, 3) @ (..., 3, 3) with explicit sums (no BLAS: same bits on every machine)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    for i in range(3):
        for j in range(3):
            out[..., i, j] = (
                a[..., i, 0] * b[..., 0, j]
                + a[..., i, 1] * b[..., 1, j]
                + a[..., i, 2] * b[..., 2, j]
            )
    return out


def apply_pose(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(F, 4, 4) poses applied to (F, M, 3) points."""
    r = pose[:, None, :3, :3]
    t = pose[:, None, :3, 3]
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    out = np.empty_like(points)
    for i in range(3):
        out[..., i] = r[..., i, 0] * x + r[..., i, 1] * y + r[..., i, 2] * z + t[..., i]
    return out


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def bump(t: np.ndarray, centre: float, half_width: float) -> np.ndarray:
    u = np.clip((t - centre) / half_width, -1.0, 1.0)
    q = 1.0 - u * u
    return q * q


# ------------------------------------------------------------------------------------------
# the synthetic actor


def face_motion(controls: np.ndarray, blink: np.ndarray, brow: np.ndarray) -> np.ndarray:
    """Head-frame marker positions (F, M, 3) from mouth controls (F, 4), blink (F,), brow (F,)."""
    neutral = np.array([NEUTRAL[label] for label in _LABELS])
    n_frames = controls.shape[0]
    jaw, rnd, close, spread = (controls[:, k] for k in range(4))
    face = np.broadcast_to(neutral, (n_frames, *neutral.shape)).copy()

    # jaw: rotation about the ear axis, opening moves the chin down and back
    phi = jaw * _JAW_MAX_RAD
    c = 1.0 - phi * phi / 2.0 + phi**4 / 24.0
    s = phi - phi**3 / 6.0 + phi**5 / 120.0
    jaw_disp = np.zeros_like(face)
    for label, w in _JAW_WEIGHT.items():
        m = _IDX[label]
        ry, rz = neutral[m, 1] - _JAW_PIVOT[1], neutral[m, 2] - _JAW_PIVOT[2]
        jaw_disp[:, m, 1] = w * (ry * c - rz * s - ry)
        jaw_disp[:, m, 2] = w * (ry * s + rz * c - rz)
    face += jaw_disp

    def add(label: str, dx: Any = 0.0, dy: Any = 0.0, dz: Any = 0.0) -> None:
        m = _IDX[label]
        face[:, m, 0] += dx
        face[:, m, 1] += dy
        face[:, m, 2] += dz

    for side, sign in (("L", 1.0), ("R", -1.0)):
        x_corner = NEUTRAL[f"MOUTH_CORNER_{side}"][0]
        x_lip = NEUTRAL[f"LIP_UP_{side}"][0]
        # rounding narrows and protrudes, spreading widens and pulls back
        add(
            f"MOUTH_CORNER_{side}",
            -0.22 * x_corner * rnd + sign * 4.0 * spread,
            1.0 * spread,
            3.0 * rnd - 2.0 * spread,
        )
        for lip in (f"LIP_UP_{side}", f"LIP_LO_{side}"):
            add(lip, -0.25 * x_lip * rnd + sign * 1.5 * spread, 0.0, 5.0 * rnd - 0.8 * spread)
        add(f"PUFF_{side}", -1.0 * sign * rnd + 0.6 * sign * close, 1.0 * spread)
        add(f"NOSTRIL_{side}", 0.0, 0.3 * spread)
        # eyes and brows
        add(f"LID_UP_{side}", 0.0, -8.0 * blink + 0.8 * brow, 1.0 * blink)
        add(f"LID_LO_{side}", 0.0, 1.5 * blink)
        add(f"ORB_UP_{side}", 0.0, 1.2 * brow - 0.4 * blink)
        add(f"BROW_{side}_IN", 0.0, 3.5 * brow, 0.6 * brow)
        add(f"BROW_{side}_MID", 0.0, 4.5 * brow, 0.6 * brow)
        add(f"BROW_{side}_OUT", 0.0, 3.0 * brow, 0.4 * brow)
    add("LIP_UP_MID", 0.0, 0.8 * rnd, 6.0 * rnd)
    add("LIP_LO_MID", 0.0, -0.5 * rnd, 6.0 * rnd)

    # bilabial closure: lower lip back up against the jaw's drop and pressed, upper lip down
    for label in ("LIP_LO_L", "LIP_LO_R", "LIP_LO_MID"):
        m = _IDX[label]
        face[:, m, 1] += close * (2.0 - jaw_disp[:, m, 1])
        face[:, m, 2] -= close * jaw_disp[:, m, 2]
    for label in ("LIP_UP_L", "LIP_UP_R", "LIP_UP_MID"):
        add(label, 0.0, -1.5 * close, -0.3 * close)
    return face


def _blinks(t: np.ndarray, rng: np.random.Generator, start_s: float) -> np.ndarray:
    out = np.zeros_like(t)
    tb = start_s + float(rng.uniform(0.3, 2.0))
    while tb < t[-1] - 0.3:
        close_s, hold_s, open_s = (
            float(rng.uniform(a, b)) for a, b in ((0.06, 0.09), (0.02, 0.05), (0.12, 0.18))
        )
        down = _smoothstep((t - tb) / close_s)
        up = 1.0 - _smoothstep((t - tb - close_s - hold_s) / open_s)
        out = np.maximum(out, np.minimum(down, up))
        tb += close_s + hold_s + open_s + float(rng.uniform(1.5, 5.0))
    return out


def _brows(
    t: np.ndarray, rng: np.random.Generator, bounds: list[tuple[float, float]]
) -> np.ndarray:
    out = np.zeros_like(t)
    for t0, t1 in bounds:
        if rng.random() < 0.7:
            out += float(rng.uniform(0.3, 0.9)) * bump(
                t, t0 + float(rng.uniform(0.0, 0.4)), float(rng.uniform(0.4, 0.8))
            )
        for _ in range(int(rng.integers(0, 2))):
            out += float(rng.uniform(0.2, 0.5)) * bump(
                t, float(rng.uniform(t0, t1)), float(rng.uniform(0.3, 0.6))
            )
    return np.clip(out, 0.0, 1.0)


def head_pose_track(t: np.ndarray, rng: np.random.Generator, still_s: float) -> np.ndarray:
    """(F, 4, 4): a base pose at headrest height plus slow rotations (~2-3 deg) and translations
    (~2-4 mm), faded in so that the first ``still_s`` seconds hold still."""
    env = _smoothstep((t - 0.5 * still_s) / max(0.5 * still_s, 1e-3))

    def wobble(amplitudes: tuple[float, ...]) -> np.ndarray:
        out = np.zeros_like(t)
        for a in amplitudes:
            f = float(rng.uniform(0.08, 0.5))
            ph = float(rng.uniform(0.0, 2.0 * math.pi))
            out += (
                a * float(rng.uniform(0.5, 1.0)) * (_sin(2.0 * math.pi * f * t + ph) - math.sin(ph))
            )
        return out * env

    deg = math.pi / 180.0
    rot = _euler(
        wobble((1.5, 0.8, 0.4)) * deg, wobble((1.8, 0.8, 0.4)) * deg, wobble((0.8, 0.4)) * deg
    )
    base = _euler(*(np.array([float(rng.uniform(-lim, lim))]) * deg for lim in (3.0, 8.0, 2.0)))
    pose = np.zeros((len(t), 4, 4))
    pose[:, :3, :3] = _matmul33(base, rot)
    pose[:, 0, 3] = float(rng.uniform(-30.0, 30.0)) + wobble((2.5, 1.0))
    pose[:, 1, 3] = 1150.0 + float(rng.uniform(-20.0, 20.0)) + wobble((1.5, 0.8))
    pose[:, 2, 3] = float(rng.uniform(-30.0, 30.0)) + wobble((3.0, 1.0))
    pose[:, 3, 3] = 1.0
    return pose


def marker_gaps(n_frames: int, rng: np.random.Generator, *, long_gap: bool, rate: float) -> np.ndarray:
    """(F, M) bool: a few short face gaps (0.05-0.3 s), sometimes a long one (0.5-1.0 s) on the
    face, lips included, and sometimes a short gap on one head marker (never two at once)."""
    mask = np.zeros((n_frames, len(_LABELS)), dtype=bool)
    first = round(0.3 * rate)  # keep the neutral start complete
    lips = [_IDX[label] for label in markerset.LIPS]
    face = [_IDX[label] for label in markerset.FACE]
    head = [_IDX[label] for label in markerset.HEAD]

    def place(markers: list[int], lo_s: float, hi_s: float) -> tuple[int, int, int] | None:
        length = round(float(rng.uniform(lo_s, hi_s)) * rate)
        if n_frames - first - length < 2:
            return None
        start = int(rng.integers(first, n_frames - length))
        m = markers[int(rng.integers(len(markers)))]
        return m, start, start + length

    duration_s = n_frames / rate
    spans = []
    for _ in range(1 + int(rng.poisson(duration_s / 3.0))):
        spans.append(place(lips if rng.random() < 0.35 else face, 0.05, 0.3))
    if long_gap or rng.random() < 0.3:
        spans.append(place(lips if long_gap or rng.random() < 0.5 else face, 0.5, 1.0))
    for span in spans:
        if span is not None:
            mask[span[1] : span[2], span[0]] = True
    if rng.random() < 0.3:
        span = place(head, 0.05, 0.3)
        if span is not None:
            mask[span[1] : span[2], span[0]] = True
    assert mask[:, head].sum(axis=1).max(initial=0) <= 1
    return mask


def make_take(
    texts: Sequence[str],
    *,
    seed: int,
    take_index: int,
    offset_ms: float,
    drift_ppm: float = 0.0,
    audio_rate: int = 16000,
    rate: float = RATE,
    long_gap: bool = False,
    av_lag_ms: float = 0.0,
) -> dict[str, Any]:
    """Simulate one take of the synthetic actor speaking ``texts`` (pure: no file I/O).

    ``av_lag_ms`` is a lag between mouth and sound, in the sign of ``align.av_lag_ms`` (what the
    mouth-to-speech correlation adds to the clock offset): the mouth shapes every sound that long
    after it is heard (negative: before, as when the articulators lead). The clock offset
    ``offset_ms`` stays the truth of the C3D-to-WAV timing: ``t_wav = (t_sound - offset_ms / 1000)
    * (1 + drift_ppm * 1e-6)`` with ``t_sound = t_mouth - av_lag_ms / 1000``. The phonemes and
    sentence bounds are the mouth's.

    Returns
    -------
    dict with
        markers : (F, M, 3) float64 mm, NaN in gaps (what the C3D holds);
        clean_markers : (F, M, 3) float64 mm, before noise and gaps;
        gap_mask : (F, M) bool;
        head_pose : (F, 4, 4) float64 (actor = head_pose @ head frame);
        face_clean : (F, M, 3) float64 mm, head frame;
        controls : (F, 4) mouth controls ``speech.CONTROLS``;
        audio : (S,) int16;
        phonemes : list of [phoneme, t0, t1] (C3D seconds);
        sentence_bounds : list of [t0, t1] (C3D seconds).
    """
    if not texts:
        raise ValueError("`texts` must hold at least one sentence")
    if audio_rate < 8000:
        raise ValueError(f"`audio_rate` must be >= 8000 Hz, got {audio_rate!r}")
    if not (math.isfinite(float(av_lag_ms)) and abs(float(av_lag_ms)) <= 250.0):
        raise ValueError(f"`av_lag_ms` must be a finite number within +-250, got {av_lag_ms!r}")
    root = np.random.SeedSequence([int(seed), int(take_index)])
    r_time, r_face, r_head, r_noise, r_gap, r_audio = (
        np.random.default_rng(s) for s in root.spawn(6)
    )
    offset_s = float(offset_ms) / 1000.0
    stretch = 1.0 + float(drift_ppm) * 1e-6

    # timeline in C3D time: still neutral lead, sentences with pauses, tail
    audio_lead = float(r_time.uniform(0.3, 0.6))
    start = max(audio_lead + offset_s, float(r_time.uniform(0.5, 0.7)))
    phonemes: list[tuple[str, float, float]] = []
    bounds: list[tuple[float, float]] = []
    t = start
    for k, text in enumerate(texts):
        if k:
            t += float(r_time.uniform(0.6, 1.0))
        tl = speech.time_phonemes(
            text, rng=r_time, start_s=t, rate_scale=float(r_time.uniform(0.95, 1.08))
        )
        phonemes += tl
        bounds.append((tl[0][1], tl[-1][2]))
        t = tl[-1][2]
    end = t + float(r_time.uniform(0.4, 0.7))
    n_frames = math.ceil(end * rate)
    times = np.arange(n_frames) / rate

    controls = speech.viseme_tracks(phonemes, times)
    blink = _blinks(times, r_face, start_s=start)
    brow = _brows(times, r_face, bounds)
    face_clean = face_motion(controls, blink, brow)
    head_pose = head_pose_track(times, r_head, still_s=min(start, 0.5))
    clean = apply_pose(head_pose, face_clean)
    markers = clean + r_noise.normal(0.0, NOISE_MM, clean.shape)
    gap_mask = marker_gaps(n_frames, r_gap, long_gap=long_gap, rate=rate)
    markers[gap_mask] = np.nan

    # audio on its own clock: t_wav = (t - lag - offset) * (1 + drift)
    heard_s = -float(av_lag_ms) / 1000.0 - offset_s
    wav_tl = [(ph, (t0 + heard_s) * stretch, (t1 + heard_s) * stretch) for ph, t0, t1 in phonemes]
    wav_end = wav_tl[-1][2] + float(r_audio.uniform(0.3, 0.6))
    audio = speech.synthesize(wav_tl, wav_end, rate=audio_rate, rng=r_audio)
    pcm = np.round(audio.astype(np.float64) * 32767.0).astype(np.int16)
    return {
        "markers": markers,
        "clean_markers": clean,
        "gap_mask": gap_mask,
        "head_pose": head_pose,
        "face_clean": face_clean,
        "controls": controls,
        "audio": pcm,
        "phonemes": [[ph, t0, t1] for ph, t0, t1 in phonemes],
        "sentence_bounds": [[t0, t1] for t0, t1 in bounds],
    }


# ------------------------------------------------------------------------------------------
# files



def _publish(path: Path) -> None:
    """Temporary files are created 0600; a corpus is for sharing, so give the usual mode."""
    path.chmod(0o644)


def _normalise_offsets(
    offsets_ms: float | Sequence[float] | None, n_takes: int, seed: int
) -> list[float]:
    if offsets_ms is None:
        return _default_offsets(n_takes, seed)
    if isinstance(offsets_ms, (int, float)):
        return [float(offsets_ms)] * n_takes
    out = [float(x) for x in offsets_ms]
    if len(out) != n_takes:
        raise ValueError(f"`offsets_ms` must hold one offset per take ({n_takes}), got {len(out)}")
    return out


def generate_corpus(
    out_dir: str | Path,
    *,
    n_sentences: int = 10,
    seed: int = 0,
    sentences_per_take: int | Sequence[int] | None = None,
    offsets_ms: float | Sequence[float] | None = None,
    drift_ppm: float = 0.0,
    audio_rate: int = 16000,
    arena_quirks: bool = True,
) -> Path:
    """Write the sample corpus into ``out_dir`` and return the path of ``corpus.yaml``.

    Parameters
    ----------
    out_dir : str or Path
    n_sentences : int
        1..1529; the paper's ten sentences come first.
    seed : int
        actor seed (timing, face, head, noise, gaps, audio).
    sentences_per_take : int or sequence of int, optional
        sentences per take (a sequence is cycled); default cycles 1, 2, 3.
    offsets_ms : float or sequence of float, optional
        audio start minus motion start per take (positive = audio later); default spread over
        -500..+500 ms.
    drift_ppm : float
        audio clock drift: ``t_wav = (t_c3d - offset) * (1 + drift_ppm * 1e-6)``.
    audio_rate : int
        WAV sample rate, Hz.
    arena_quirks : bool
        write C3D files the way OptiTrack ARENA does (:func:`pipeline.formats.c3d.write_c3d` with
        ``arena_quirks``); plain files otherwise. The truth's meta records which.

    Returns
    -------
    Path
        ``out_dir/corpus.yaml``.

    Notes
    -----
    Idempotent: when ``out_dir/.complete`` records the same settings, nothing is written. Every
    file is written under a temporary name and renamed; ``.complete`` is written last.
    """
    out_dir = Path(out_dir)
    sentences = sample_sentences(n_sentences)
    counts = _group_takes(len(sentences), sentences_per_take)
    offsets = _normalise_offsets(offsets_ms, len(counts), seed)
    if not math.isfinite(float(drift_ppm)) or abs(float(drift_ppm)) > 1e4:
        raise ValueError(f"`drift_ppm` must be a finite number within +-10000, got {drift_ppm!r}")
    quirks = bool(arena_quirks)
    settings = {
        "version": GENERATOR_VERSION,
        "n_sentences": len(sentences),
        "seed": int(seed),
        "takes": counts,
        "offsets_ms": offsets,
        "drift_ppm": float(drift_ppm),
        "audio_rate": int(audio_rate),
        "arena_quirks": quirks,
    }
    manifest_path = out_dir / "corpus.yaml"
    complete = out_dir / ".complete"
    if complete.exists() and manifest_path.exists():
        try:
            if json.loads(complete.read_text()) == settings:
                return manifest_path
        except json.JSONDecodeError:
            pass
    complete.unlink(missing_ok=True)
    takes_dir = out_dir / "takes"
    takes_dir.mkdir(parents=True, exist_ok=True)

    take_entries = []
    pos = 0
    for k, count in enumerate(counts):
        take_id = f"T{k + 1:03d}"
        items = sentences[pos : pos + count]
        pos += count
        take = make_take(
            [text for _, text in items],
            seed=seed,
            take_index=k,
            offset_ms=offsets[k],
            drift_ppm=drift_ppm,
            audio_rate=audio_rate,
            long_gap=(k == 0),
        )
        write_c3d(
            takes_dir / f"{take_id}.c3d", take["markers"], list(_LABELS), RATE, units="mm",
            arena_quirks=quirks,
        )
        write_wav(takes_dir / f"{take_id}.wav", take["audio"], audio_rate, subtype="PCM_16")
        meta = {
            "take": take_id,
            "offset_ms": offsets[k],
            "drift_ppm": float(drift_ppm),
            "rate": RATE,
            "audio_rate": int(audio_rate),
            "labels": list(_LABELS),
            "units": "mm",
            "sentences": [sid for sid, _ in items],
            "texts": [text for _, text in items],
            "sentence_bounds": take["sentence_bounds"],
            "phonemes": take["phonemes"],
            "neutral_frame": 0,
            "frames": int(take["markers"].shape[0]),
            "audio_samples": int(take["audio"].shape[0]),
            "noise_mm": NOISE_MM,
            "audio_time": "t_wav = (t_c3d - offset_ms / 1000) * (1 + drift_ppm * 1e-6)",
            "head_frame": "origin between the ears, +x actor's left, +y up, +z forward",
            "seed": int(seed),
            "generator_version": GENERATOR_VERSION,
            "arena_quirks": quirks,
        }
        save_npz(
            takes_dir / f"{take_id}.truth.npz",
            meta,
            clean_markers=take["clean_markers"],
            gap_mask=take["gap_mask"],
            head_pose=take["head_pose"],
            face_clean=take["face_clean"],
            controls=take["controls"],
        )
        take_entries.append(
            {
                "id": take_id,
                "c3d": f"takes/{take_id}.c3d",
                "wav": f"takes/{take_id}.wav",
                "sentences": [sid for sid, _ in items],
            }
        )
        for suffix in (".c3d", ".wav", ".truth.npz"):
            _publish(takes_dir / f"{take_id}{suffix}")

    # files of an earlier, larger corpus in the same folder would be mistaken for takes
    keep = {entry["id"] for entry in take_entries}
    for stale in takes_dir.iterdir():
        m = re.fullmatch(r"(T\d{3,})\.(c3d|wav|truth\.npz)", stale.name)
        if m and m.group(1) not in keep:
            stale.unlink()

    manifest = {
        "corpus": "sample",
        "sentences": [{"id": sid, "text": text} for sid, text in sentences],
        "takes": take_entries,
        "markerset": {"labels": list(_LABELS), "head": list(markerset.HEAD)},
        "characters": list(CHARACTERS),
    }
    with atomic_path(manifest_path) as tmp:
        tmp.write_text(
            yaml.safe_dump(manifest, sort_keys=False, default_flow_style=None, width=100)
        )
    with atomic_path(complete) as tmp:
        tmp.write_text(json.dumps(settings, sort_keys=True))
    _publish(manifest_path)
    _publish(complete)
    return manifest_path


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m pipeline.synthetic.corpus OUT_DIR [--sentences N] [--seed S] [--drift-ppm X]``."""
    parser = argparse.ArgumentParser(
        prog="python -m pipeline.synthetic.corpus",
        description="Write the deterministic sample corpus (C3D, WAV, ground truth, corpus.yaml).",
    )
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--sentences", type=int, default=10, help="1..1529 (default 10)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--drift-ppm", type=float, default=0.0)
    parser.add_argument("--audio-rate", type=int, default=16000)
    parser.add_argument("--sentences-per-take", type=int, default=None)
    parser.add_argument("--no-arena-quirks", action="store_true", help="write plain C3D files")
    args = parser.parse_args(argv)
    try:
        path = generate_corpus(
            args.out_dir,
            n_sentences=args.sentences,
            seed=args.seed,
            drift_ppm=args.drift_ppm,
            audio_rate=args.audio_rate,
            sentences_per_take=args.sentences_per_take,
            arena_quirks=not args.no_arena_quirks,
        )
    except ValueError as exc:
        parser.error(str(exc))
    sys.stdout.write(f"{path}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
