"""A small deterministic Indonesian speech model: spelling -> phonemes -> timings -> audio, visemes.

Indonesian spelling is nearly phonemic, so :func:`g2p` is a handful of rules (digraphs ``ng``,
``ny``, ``sy``, ``kh``; word-final ``k`` is a glottal stop). :func:`time_phonemes` lays a sentence
out on a time axis, :func:`synthesize` renders a phoneme timeline with a formant (source-filter)
synthesizer, and :func:`viseme_tracks` turns the same timeline into coarticulated mouth controls.
Audio and mouth motion built from one timeline share their timing exactly, which is what lets a
later stage align a take's WAV and C3D by cross-correlating speech envelope and mouth opening.

Shapes: ``audio (S,) float32`` in [-1, 1]; ``controls (T, 4) float64`` (jaw, round, close,
spread) in [0, 1]. A timeline is a list of ``(phoneme, t0, t1)`` in seconds, silences left out.

Determinism: only IEEE arithmetic, ``math`` functions on scalars, ``numpy.random.Generator`` and
``scipy.signal.sosfilt`` touch the signal (no SIMD transcendental ufuncs, no BLAS), so the same
call gives the same samples on every machine.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, sosfilt

__all__ = [
    "CONTROLS",
    "PHONES",
    "VISEMES",
    "Phone",
    "g2p",
    "speak",
    "synthesize",
    "time_phonemes",
    "viseme_tracks",
]

Timeline = list[tuple[str, float, float]]

CONTROLS: tuple[str, ...] = ("jaw", "round", "close", "spread")
_KINDS = frozenset(
    {"vowel", "nasal", "stop", "fricative", "affricate", "liquid", "glide", "glottal"}
)
_NOISES = ("s", "sh", "f", "h", "burst")


@dataclass(frozen=True)
class Phone:
    """One phoneme of the inventory.

    Attributes
    ----------
    kind : str
        one of vowel, nasal, stop, fricative, affricate, liquid, glide, glottal.
    voiced : bool
    duration_s : float
        mean duration in running speech.
    formants : (3,) tuple of float
        F1, F2, F3 in Hz (the vocal-tract shape while the phoneme sounds or is held).
    noise : str or None
        frication band (``s``, ``sh``, ``f``, ``h``) or None.
    """

    kind: str
    voiced: bool
    duration_s: float
    formants: tuple[float, float, float]
    noise: str | None = None


def _p(
    kind: str, voiced: bool, dur: float, f: tuple[float, float, float], noise: str | None = None
):
    assert kind in _KINDS
    return Phone(kind, voiced, dur, f, noise)


PHONES: dict[str, Phone] = {
    "a": _p("vowel", True, 0.095, (750.0, 1300.0, 2600.0)),
    "e": _p("vowel", True, 0.080, (480.0, 1750.0, 2600.0)),
    "i": _p("vowel", True, 0.075, (300.0, 2250.0, 3000.0)),
    "o": _p("vowel", True, 0.085, (500.0, 900.0, 2500.0)),
    "u": _p("vowel", True, 0.075, (320.0, 800.0, 2350.0)),
    "m": _p("nasal", True, 0.065, (250.0, 1000.0, 2300.0)),
    "n": _p("nasal", True, 0.060, (250.0, 1450.0, 2500.0)),
    "ny": _p("nasal", True, 0.070, (250.0, 2000.0, 2800.0)),
    "ng": _p("nasal", True, 0.070, (250.0, 1900.0, 2300.0)),
    "p": _p("stop", False, 0.075, (400.0, 900.0, 2200.0)),
    "b": _p("stop", True, 0.065, (300.0, 900.0, 2200.0)),
    "t": _p("stop", False, 0.070, (400.0, 1700.0, 2600.0)),
    "d": _p("stop", True, 0.060, (300.0, 1700.0, 2600.0)),
    "k": _p("stop", False, 0.075, (400.0, 1900.0, 2300.0)),
    "g": _p("stop", True, 0.065, (300.0, 1900.0, 2300.0)),
    "?": _p("glottal", False, 0.050, (500.0, 1500.0, 2500.0)),
    "c": _p("affricate", False, 0.100, (400.0, 2000.0, 2800.0), "sh"),
    "j": _p("affricate", True, 0.085, (300.0, 2000.0, 2800.0), "sh"),
    "s": _p("fricative", False, 0.095, (400.0, 1700.0, 2600.0), "s"),
    "z": _p("fricative", True, 0.085, (300.0, 1700.0, 2600.0), "s"),
    "sy": _p("fricative", False, 0.095, (400.0, 2000.0, 2800.0), "sh"),
    "f": _p("fricative", False, 0.080, (400.0, 1100.0, 2400.0), "f"),
    "v": _p("fricative", True, 0.070, (300.0, 1100.0, 2400.0), "f"),
    "h": _p("fricative", False, 0.060, (600.0, 1500.0, 2500.0), "h"),
    "kh": _p("fricative", False, 0.080, (500.0, 1500.0, 2400.0), "h"),
    "l": _p("liquid", True, 0.060, (350.0, 1100.0, 2700.0)),
    "r": _p("liquid", True, 0.060, (450.0, 1300.0, 1700.0)),
    "w": _p("glide", True, 0.050, (300.0, 700.0, 2300.0)),
    "y": _p("glide", True, 0.050, (280.0, 2200.0, 3000.0)),
}

# Mouth targets (jaw, round, close, spread) in [0, 1] and their dominance (how strongly the
# phoneme pulls each control towards its target against its neighbours: coarticulation).
# Vowels own the jaw; bilabials own lip closure; consonants mostly inherit from the vowels.
_VOWEL_DOM = (1.0, 1.0, 1.0, 0.8)
_CONS_DOM = (0.25, 0.15, 0.4, 0.2)
_BILABIAL_DOM = (0.6, 0.3, 3.0, 0.3)
_SIL_DOM = (0.8, 0.8, 0.8, 0.8)
VISEMES: dict[str, tuple[tuple[float, float, float, float], tuple[float, float, float, float]]] = {
    "a": ((0.80, 0.00, 0.0, 0.10), _VOWEL_DOM),
    "e": ((0.50, 0.00, 0.0, 0.40), _VOWEL_DOM),
    "i": ((0.22, 0.00, 0.0, 0.80), _VOWEL_DOM),
    "o": ((0.50, 0.65, 0.0, 0.00), _VOWEL_DOM),
    "u": ((0.25, 1.00, 0.0, 0.00), _VOWEL_DOM),
    "m": ((0.05, 0.00, 1.0, 0.00), _BILABIAL_DOM),
    "b": ((0.05, 0.00, 1.0, 0.00), _BILABIAL_DOM),
    "p": ((0.05, 0.00, 1.0, 0.00), _BILABIAL_DOM),
    "f": ((0.12, 0.00, 0.55, 0.10), (0.5, 0.3, 1.5, 0.3)),
    "v": ((0.12, 0.00, 0.55, 0.10), (0.5, 0.3, 1.5, 0.3)),
    "w": ((0.15, 0.90, 0.0, 0.00), (0.5, 1.5, 0.4, 0.5)),
    "y": ((0.15, 0.00, 0.0, 0.60), (0.4, 0.3, 0.4, 0.8)),
    "s": ((0.10, 0.00, 0.0, 0.40), (0.6, 0.2, 0.4, 0.5)),
    "z": ((0.10, 0.00, 0.0, 0.40), (0.6, 0.2, 0.4, 0.5)),
    "sy": ((0.12, 0.30, 0.0, 0.10), (0.6, 0.6, 0.4, 0.4)),
    "c": ((0.12, 0.20, 0.0, 0.20), (0.6, 0.5, 0.4, 0.4)),
    "j": ((0.12, 0.20, 0.0, 0.20), (0.6, 0.5, 0.4, 0.4)),
    "t": ((0.15, 0.00, 0.0, 0.20), _CONS_DOM),
    "d": ((0.15, 0.00, 0.0, 0.20), _CONS_DOM),
    "n": ((0.15, 0.00, 0.0, 0.20), _CONS_DOM),
    "ny": ((0.15, 0.00, 0.0, 0.30), _CONS_DOM),
    "l": ((0.25, 0.00, 0.0, 0.10), _CONS_DOM),
    "r": ((0.25, 0.00, 0.0, 0.00), _CONS_DOM),
    "k": ((0.25, 0.00, 0.0, 0.00), _CONS_DOM),
    "g": ((0.25, 0.00, 0.0, 0.00), _CONS_DOM),
    "ng": ((0.25, 0.00, 0.0, 0.00), _CONS_DOM),
    "?": ((0.25, 0.00, 0.0, 0.00), _CONS_DOM),
    "h": ((0.35, 0.00, 0.0, 0.00), (0.15, 0.1, 0.3, 0.1)),
    "kh": ((0.25, 0.00, 0.0, 0.00), _CONS_DOM),
    "sil": ((0.0, 0.0, 0.0, 0.0), _SIL_DOM),
}
assert set(PHONES) | {"sil"} == set(VISEMES)

_DIGRAPHS = ("ng", "ny", "sy", "kh")
_LETTERS = {
    "a": "a",
    "b": "b",
    "c": "c",
    "d": "d",
    "e": "e",
    "f": "f",
    "g": "g",
    "h": "h",
    "i": "i",
    "j": "j",
    "k": "k",
    "l": "l",
    "m": "m",
    "n": "n",
    "o": "o",
    "p": "p",
    "q": "k",
    "r": "r",
    "s": "s",
    "t": "t",
    "u": "u",
    "v": "f",
    "w": "w",
    "y": "y",
    "z": "z",
}


def g2p(text: str) -> list[list[str]]:
    """Indonesian spelling to phonemes, one list per word.

    Rules: digraphs ``ng`` ``ny`` ``sy`` ``kh`` are single phonemes, ``x`` is ``k s``, ``q`` is
    ``k``, ``v`` is ``f``; a word-final ``k`` after a vowel is a glottal stop ``?``; ``e`` stands
    for both /e/ and /ə/ (the spelling does not tell them apart). Other characters separate words.

    Examples
    --------
    >>> g2p("bunga enak")
    [['b', 'u', 'ng', 'a'], ['e', 'n', 'a', '?']]
    """
    words = re.findall(r"[a-z]+", text.lower())
    out: list[list[str]] = []
    for word in words:
        phones: list[str] = []
        i = 0
        while i < len(word):
            pair = word[i : i + 2]
            if pair in _DIGRAPHS:
                phones.append(pair)
                i += 2
                continue
            ch = word[i]
            if ch == "x":
                phones.extend(("k", "s"))
            else:
                phones.append(_LETTERS[ch])
            i += 1
        if len(phones) > 1 and phones[-1] == "k" and PHONES[phones[-2]].kind == "vowel":
            phones[-1] = "?"
        out.append(phones)
    return out


def time_phonemes(
    text: str, *, rng: np.random.Generator, start_s: float = 0.0, rate_scale: float = 1.0
) -> Timeline:
    """Lay a sentence's phonemes out on a time axis.

    Durations are each phoneme's mean, jittered by +-15 %, lengthened 20 % at the end of a word and
    40 % in the sentence's last syllable, and scaled by ``rate_scale`` (> 1 is slower speech).

    Returns
    -------
    list of (phoneme, t0, t1)
        contiguous, in seconds from ``start_s``.
    """
    if rate_scale <= 0:
        raise ValueError(f"`rate_scale` must be positive, got {rate_scale!r}")
    words = g2p(text)
    if not words:
        raise ValueError(f"`text` holds no Indonesian letters: {text!r}")
    timeline: Timeline = []
    t = float(start_s)
    for w, word in enumerate(words):
        last_word = w == len(words) - 1
        last_vowel = max((i for i, ph in enumerate(word) if PHONES[ph].kind == "vowel"), default=0)
        for i, ph in enumerate(word):
            dur = PHONES[ph].duration_s * float(rng.uniform(0.85, 1.15)) * rate_scale
            if i >= len(word) - 2:
                dur *= 1.2
            if last_word and i >= last_vowel - 1:
                dur *= 1.4
            dur = round(dur, 4)
            timeline.append((ph, round(t, 4), round(t + dur, 4)))
            t += dur
    return timeline


# ------------------------------------------------------------------------------------------
# visemes


def viseme_tracks(timeline: Sequence[tuple[str, float, float]], times: np.ndarray) -> np.ndarray:
    """Coarticulated mouth controls (jaw, round, close, spread) sampled at ``times``.

    Each phoneme (and each silence between, before and after them) pulls every control towards
    its target with a dominance that is flat over the middle of the phoneme and falls off as
    ``1 / (1 + (d / tau)**2)**2`` outside it (Cohen & Massaro style blending), so rounding from a
    ``u`` spreads over neighbouring consonants while bilabial closure stays sharp.

    Parameters
    ----------
    timeline : list of (phoneme, t0, t1)
        seconds, sorted; silences between entries are filled with ``sil``.
    times : (T,) ndarray
        sample times in seconds.

    Returns
    -------
    controls : (T, 4) ndarray
        float64 in [0, 1], columns ``CONTROLS``.
    """
    times = np.asarray(times, dtype=np.float64)
    if times.ndim != 1:
        raise ValueError(f"`times` must have shape (T,), got {times.shape}")
    segments: list[tuple[str, float, float]] = []
    t_prev = min(float(times[0]), timeline[0][1]) - 0.5 if len(times) and timeline else 0.0
    for ph, t0, t1 in timeline:
        if ph not in VISEMES:
            raise ValueError(f"`timeline` holds an unknown phoneme {ph!r}")
        if t0 > t_prev + 1e-6:
            segments.append(("sil", t_prev, t0))
        segments.append((ph, t0, t1))
        t_prev = t1
    t_end = max(float(times[-1]) if len(times) else t_prev, t_prev) + 0.5
    segments.append(("sil", t_prev, t_end))

    num = np.zeros((times.size, 4))
    den = np.full((times.size, 4), 1e-9)
    for ph, t0, t1 in segments:
        target, dom = VISEMES[ph]
        centre = 0.5 * (t0 + t1)
        half = 0.5 * (t1 - t0)
        # flat over the middle half for phonemes, over all but 60 ms at each end for silences
        flat = max(half - 0.06, 0.0) if ph == "sil" else 0.5 * half
        tau = 0.045 if ph == "sil" else 0.035
        lo, hi = np.searchsorted(times, [t0 - 0.4, t1 + 0.4])
        if hi <= lo:
            continue
        d = np.maximum(np.abs(times[lo:hi] - centre) - flat, 0.0) / tau
        q = 1.0 + d * d
        w = 1.0 / (q * q)
        num[lo:hi] += w[:, None] * (np.asarray(dom) * np.asarray(target))
        den[lo:hi] += w[:, None] * np.asarray(dom)
    return np.clip(num / den, 0.0, 1.0)


# ------------------------------------------------------------------------------------------
# synthesis


def _noise_filters(rate: int) -> dict[str, np.ndarray]:
    nyq = 0.5 * rate
    bands = {
        "s": (3800.0, 7600.0),
        "sh": (2200.0, 6000.0),
        "f": (1200.0, 7600.0),
        "h": (500.0, 4000.0),
        "burst": (800.0, 6500.0),
    }
    out = {}
    for name, (lo, hi) in bands.items():
        hi = min(hi, 0.92 * nyq)
        lo = min(lo, 0.5 * hi)
        out[name] = butter(2, [lo / nyq, hi / nyq], btype="band", output="sos")
    return out


def _resonator_sos(freq: float, bw: float, rate: int) -> list[float]:
    """One second-order resonance section (unity gain at DC removed), sosfilt layout."""
    r = math.exp(-math.pi * bw / rate)
    c = 2.0 * r * math.cos(2.0 * math.pi * freq / rate)
    gain = 1.0 - c + r * r  # unit gain at 0 Hz, as in Klatt's resonators
    return [gain, 0.0, 0.0, 1.0, -c, r * r]


def _smooth(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over ``n`` samples along axis 0 (edge-padded)."""
    if n <= 1:
        return x
    pad = np.concatenate(
        [np.repeat(x[:1], n // 2, axis=0), x, np.repeat(x[-1:], n - 1 - n // 2, axis=0)]
    )
    c = np.cumsum(pad, axis=0)
    c = np.concatenate([np.zeros_like(c[:1]), c])
    return (c[n:] - c[:-n]) / n


def synthesize(
    timeline: Sequence[tuple[str, float, float]],
    duration_s: float,
    *,
    rate: int = 16000,
    rng: np.random.Generator,
    f0_hz: float = 118.0,
    level: float = 0.3,
) -> np.ndarray:
    """Render a phoneme timeline with a formant synthesizer.

    A Rosenberg glottal pulse train (f0 falling over each phrase, small jitter) passes through
    three cascaded formant resonators updated every 5 ms; fricatives add band-passed noise,
    stops are a closure (silent, or a low voice bar when voiced) and a burst, ``h`` is aspiration.
    Gaps in the timeline are silence (faint room noise).

    Parameters
    ----------
    timeline : list of (phoneme, t0, t1)
        seconds of this audio's own time axis.
    duration_s : float
        length of the output.
    rate : int
        sample rate, Hz (>= 8000).
    rng : numpy Generator
        source of the jitter and noise.
    f0_hz : float
        pitch at the start of a phrase.
    level : float
        peak-ish amplitude of a loud vowel.

    Returns
    -------
    audio : (S,) ndarray
        float32 in [-1, 1], ``S = round(duration_s * rate)``.
    """
    if rate < 8000:
        raise ValueError(f"`rate` must be >= 8000 Hz, got {rate!r}")
    n = round(duration_s * rate)
    if n <= 0:
        raise ValueError(f"`duration_s` must be positive, got {duration_s!r}")
    block = rate // 200
    n_blocks = -(-n // block)
    tb = (np.arange(n_blocks) + 0.5) * block / rate  # block centres

    # per-block parameters: formants, voicing, noise amplitude per band
    formants = np.tile(np.array([500.0, 1500.0, 2500.0]), (n_blocks, 1))
    av = np.zeros(n_blocks)
    an = {name: np.zeros(n_blocks) for name in _NOISES}
    phrase_start = np.zeros(n_blocks)
    phrase_t0 = None
    prev_end = -1.0
    for ph, t0, t1 in timeline:
        spec = PHONES[ph]
        if phrase_t0 is None or t0 - prev_end > 0.2:
            phrase_t0 = t0
        prev_end = t1
        lo, hi = np.searchsorted(tb, [t0, t1])
        if hi <= lo:
            continue
        formants[lo:hi] = spec.formants
        phrase_start[lo:hi] = phrase_t0
        u = (tb[lo:hi] - t0) / max(t1 - t0, 1e-6)  # 0..1 within the phoneme
        if spec.kind == "vowel":
            av[lo:hi] = 1.0
        elif spec.kind in ("nasal", "liquid", "glide"):
            av[lo:hi] = {"nasal": 0.45, "liquid": 0.6, "glide": 0.7}[spec.kind]
            if ph == "r":  # a tongue-tip trill: voicing interrupted at ~25 Hz
                av[lo:hi] *= 0.55 + 0.45 * (np.floor(u * (t1 - t0) * 50.0) % 2)
        elif spec.kind == "stop":
            closure = u < 0.7
            av[lo:hi] = np.where(closure, 0.12 if spec.voiced else 0.0, 0.5 if spec.voiced else 0.0)
            an["burst"][lo:hi] = np.where((u >= 0.7) & (u < 0.85), 0.8, 0.0)
            if not spec.voiced:
                an["h"][lo:hi] = np.where(u >= 0.85, 0.25, 0.0)
        elif spec.kind == "glottal":
            av[lo:hi] = 0.0
        elif spec.kind == "affricate":
            av[lo:hi] = np.where(
                u < 0.4, 0.12 if spec.voiced else 0.0, 0.35 if spec.voiced else 0.0
            )
            an["burst"][lo:hi] = np.where((u >= 0.4) & (u < 0.5), 0.6, 0.0)
            an["sh"][lo:hi] = np.where(u >= 0.4, 0.7, 0.0)
        else:  # fricative
            av[lo:hi] = 0.3 if spec.voiced else 0.0
            strength = {"s": 0.8, "sh": 0.75, "f": 0.35, "h": 0.35}[spec.noise or "h"]
            if ph == "kh":
                strength = 0.55
            an[spec.noise or "h"][lo:hi] = strength

    # coarticulation of the vocal tract: formants glide over ~25 ms, amplitudes ramp over ~10 ms
    formants = _smooth(formants, 5)
    av = _smooth(av, 3)
    an = {name: _smooth(a, 2) for name, a in an.items()}

    # glottal source: Rosenberg pulse, its derivative (lip radiation) drives the tract
    t_s = np.arange(n) / rate
    t_phrase = np.interp(t_s, tb, tb - phrase_start)
    f0 = f0_hz * (1.0 - 0.18 * np.minimum(t_phrase / 3.0, 1.0))
    f0 = f0 * (1.0 + 0.01 * np.interp(t_s, tb, rng.standard_normal(n_blocks)))
    phase = np.cumsum(f0 / rate) % 1.0
    open_q, close_q = 0.45, 0.6
    x = phase / open_q
    y = (phase - open_q) / (close_q - open_q)
    pulse = np.where(
        phase < open_q, x * x * (3.0 - 2.0 * x), np.where(phase < close_q, 1.0 - y * y, 0.0)
    )
    source = np.diff(pulse, prepend=pulse[0]) * 8.0
    source += 0.02 * rng.standard_normal(n)  # breathiness
    source *= np.interp(t_s, tb, av)

    bws = (80.0, 100.0, 150.0)
    voiced = np.empty(n)
    zi = np.zeros((3, 2))
    for b in range(n_blocks):
        lo, hi = b * block, min((b + 1) * block, n)
        sos = np.array([_resonator_sos(formants[b, i], bws[i], rate) for i in range(3)])
        voiced[lo:hi], zi = sosfilt(sos, source[lo:hi], zi=zi)

    out = voiced
    filters = _noise_filters(rate)
    white = rng.standard_normal(n)
    for name in _NOISES:
        if not an[name].any():
            continue
        out = out + 0.25 * np.interp(t_s, tb, an[name]) * sosfilt(filters[name], white)
    out = out * level + 3e-4 * rng.standard_normal(n)  # room noise, about -70 dBFS
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def speak(
    text: str,
    *,
    rate: int = 16000,
    seed: int = 0,
    lead_s: float = 0.4,
    tail_s: float = 0.4,
) -> tuple[np.ndarray, Timeline]:
    """Synthesize one sentence with silence around it: ``(audio (S,) float32, timeline)``.

    The timeline's times are seconds into the returned audio.

    Examples
    --------
    >>> audio, timeline = speak("saya suka baju")
    >>> timeline[0][0], round(timeline[0][1], 1)
    ('s', 0.4)
    """
    rng = np.random.default_rng(seed)
    timeline = time_phonemes(text, rng=rng, start_s=lead_s)
    audio = synthesize(timeline, timeline[-1][2] + tail_s, rate=rate, rng=rng)
    return audio, timeline
