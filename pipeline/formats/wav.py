"""WAV files in and out through soundfile: ``audio (S,)`` mono or ``(S, C)`` float32.

The one place where soundfile's layout meets ours. Samples are float32 in [-1, 1] whatever the
file's subtype; the subtype (``PCM_16``, ``FLOAT``, ...) is kept for reports. A sample rate is
read as it is (align resamples) within the audio limits of :mod:`pipeline.mocap.resample` (8 kHz to
384 kHz, an hour, 2**28 samples, 64 channels; float samples finite and within 16 times full
scale), checked from the header before any sample is read; only regular files are opened
(:mod:`pipeline.formats.files`). Compressed subtypes (u-law, ADPCM, GSM, MP3, Vorbis, ...) and WAV
files cut short (the header announces more audio than the file holds) are bad inputs: libsndfile
would decode them silently, lossy or padded to a codec block or shorter than recorded, and the
alignment would measure that clock instead of the recording's.

A Broadcast Wave file's ``bext`` chunk (EBU Tech 3285) carries the recording's start as
TimeReference, samples since midnight at the file's rate; :func:`read_wav` reads it with
``wavinfo`` (soundfile does not expose it) into ``WavData.time_reference``.
"""

from __future__ import annotations

import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.formats.files import input_file
from pipeline.mocap.resample import audio_problem, peak_problem

__all__ = ["WavData", "read_wav", "write_wav"]

_SUBTYPES = frozenset({"PCM_16", "PCM_24", "PCM_32", "FLOAT", "DOUBLE"})
# what read_wav accepts: uncompressed integer PCM and float, in any container libsndfile reads
_READ_SUBTYPES = _SUBTYPES | {"PCM_S8", "PCM_U8"}
_FLOAT_SUBTYPES = frozenset({"FLOAT", "DOUBLE"})   # the only ones that can hold NaN, inf or 1e30
_BLOCK_FRAMES = 1 << 18   # frames read at a time (a 1 MiB block of mono float32)


@dataclass(frozen=True)
class WavData:
    """One audio file.

    Attributes
    ----------
    audio : (S,) or (S, C) ndarray
        float32 samples in [-1, 1]; one dimension for mono files.
    rate : int
        samples per second.
    channels : int
    frames : int
        S, samples per channel.
    subtype : str
        soundfile's subtype name, e.g. ``"PCM_16"``.
    time_reference : int or None
        the ``bext`` chunk's TimeReference: the first sample's time as samples since midnight at
        ``rate``; None without a bext chunk or with TimeReference 0 (writers put 0 when no
        timecode was given).
    timecode_notes : tuple of str
        why the time reference cannot be trusted (its CodingHistory names another sample rate,
        an unreadable bext chunk).
    """

    audio: np.ndarray
    rate: int
    channels: int
    frames: int
    subtype: str
    time_reference: int | None = None
    timecode_notes: tuple[str, ...] = ()

    @property
    def duration_s(self) -> float:
        return self.frames / self.rate if self.rate else 0.0

    @property
    def timecode_s(self) -> float | None:
        """The first sample's time of day (seconds since midnight) from the bext chunk, or None."""
        return None if self.time_reference is None else self.time_reference / self.rate


def read_wav(path: str | Path) -> WavData:
    """Read an audio file (WAV, or anything libsndfile reads) as float32.

    The file must be a regular file (:func:`pipeline.formats.files.input_file`); its header is
    checked against the audio limits (:func:`pipeline.mocap.resample.audio_problem`: rate,
    channels, duration, samples) before any sample is read, and the samples are read in blocks
    of :data:`_BLOCK_FRAMES` into the one output array, each float block checked for non-finite
    or absurd values (:func:`pipeline.mocap.resample.peak_problem`) as it comes.

    Raises
    ------
    InputError
        the file is missing, not a regular file (a folder, FIFO, device or a symlink to one),
        empty (0 bytes), not audio soundfile can read, compressed (a subtype other than
        uncompressed PCM or float), truncated (a WAV whose ``data`` chunk announces more bytes than
        the file holds), has no samples, a header outside the audio limits (a rate of 1 Hz,
        hours of audio), or float samples that are NaN, infinite or far beyond full scale.
    """
    import soundfile as sf

    path = input_file(path, what="audio file")
    if path.stat().st_size == 0:
        raise InputError(path, "empty file (0 bytes)")
    try:
        info = sf.info(str(path))
    except (sf.LibsndfileError, RuntimeError, OSError) as exc:
        raise InputError(path, f"not a readable audio file ({_short(exc)})") from exc
    if info.subtype not in _READ_SUBTYPES:
        raise InputError(
            path,
            f"compressed audio ({info.subtype}: {info.subtype_info}); ingest takes uncompressed "
            f"PCM or float audio, re-export the recording as PCM WAV",
        )
    shortfall = _riff_data_shortfall(path)
    if shortfall is not None:
        declared, present = shortfall
        raise InputError(
            path,
            f"truncated WAV: the header announces {declared} bytes of audio data but the file "
            f"holds {present} ({1.0 - present / declared:.0%} missing); copy or export it again",
        )
    if info.frames <= 0:
        raise InputError(path, "the audio file holds no samples (zero length)")
    problem = audio_problem(info.samplerate, info.frames, info.channels)
    if problem is not None:
        channels = f"{info.channels} channel" + ("s" if info.channels != 1 else "")
        raise InputError(path, f"{problem} (header: {info.samplerate} Hz, {channels}, {info.frames} frames)")
    # uncompressed: at least a byte per sample, so a header cannot make more room than the file fills
    frames = min(int(info.frames), path.stat().st_size // int(info.channels))
    audio = _read_samples(path, frames, int(info.channels), check=info.subtype in _FLOAT_SUBTYPES)
    time_reference, notes = _time_reference(path, int(info.samplerate))
    return WavData(
        audio=audio,
        rate=int(info.samplerate),
        channels=int(info.channels),
        frames=int(audio.shape[0]),
        subtype=str(info.subtype),
        time_reference=time_reference,
        timecode_notes=notes,
    )


def _read_samples(path: Path, frames: int, channels: int, *, check: bool) -> np.ndarray:
    """``(S,)`` or ``(S, C)`` float32, read block by block into one array (no second copy).

    ``check``: float samples, each block checked by :func:`peak_problem` as it is read. Fewer
    frames than the header's (a stream cut short) give the frames there are.
    """
    import soundfile as sf

    out = np.empty((frames,) if channels == 1 else (frames, channels), dtype=np.float32)
    n = 0
    try:
        with sf.SoundFile(str(path)) as fh:
            while n < frames:
                block = fh.read(min(_BLOCK_FRAMES, frames - n), dtype="float32", always_2d=channels > 1,
                                out=out[n:n + _BLOCK_FRAMES])
                if len(block) == 0:
                    break
                if check:   # NaN propagates through max: peak_problem names it
                    problem = peak_problem(float(np.max(np.abs(block))))
                    if problem is not None:
                        raise InputError(path, f"{problem} (in samples {n} to {n + len(block)} of {frames})")
                n += len(block)
    except (sf.LibsndfileError, RuntimeError, OSError) as exc:
        raise InputError(path, f"not a readable audio file ({_short(exc)})") from exc
    if n == 0:
        raise InputError(path, "the audio file holds no samples (zero length)")
    return out[:n]


def _time_reference(path: Path, rate: int) -> tuple[int | None, tuple[str, ...]]:
    """The bext TimeReference (samples since midnight) of a RIFF/RF64 WAVE file, and notes.

    The CodingHistory's last ``F=`` (the sample rate the last process wrote) must be the file's
    rate: else the TimeReference may count samples of another rate, a note says so.
    """
    from wavinfo import WavInfoReader

    with open(path, "rb") as fh:
        head = fh.read(12)
    if head[:4] not in (b"RIFF", b"RF64") or head[8:12] != b"WAVE":
        return None, ()
    try:
        bext = WavInfoReader(str(path)).bext
    except Exception as exc:   # a damaged metadata chunk (bext, iXML, ...) must not fail the audio
        return None, (f"metadata chunks unreadable ({type(exc).__name__}: {exc}): no time reference",)
    if bext is None or not bext.time_reference:
        return None, ()
    rates = re.findall(r"F=(\d+)", bext.coding_history or "")
    if rates and int(rates[-1]) != rate:
        return int(bext.time_reference), (
            f"bext CodingHistory gives F={rates[-1]} but the file's rate is {rate} Hz: the "
            "TimeReference may count samples at another rate",)
    return int(bext.time_reference), ()


def write_wav(
    path: str | Path, audio: np.ndarray, rate: int, *, subtype: str = "PCM_16"
) -> None:
    """Write ``audio`` to a WAV file atomically (temporary file renamed into place).

    Parameters
    ----------
    audio : (S,) or (S, C) ndarray
        float samples in [-1, 1] (clipped on integer subtypes by libsndfile).
    rate : int
        samples per second.
    subtype : {"PCM_16", "PCM_24", "PCM_32", "FLOAT", "DOUBLE"}

    Raises
    ------
    ValueError
        on a bad shape, rate or subtype.
    """
    import soundfile as sf

    audio = np.asarray(audio)
    if audio.ndim not in (1, 2) or audio.shape[0] == 0:
        raise ValueError(f"`audio` must have shape (S,) or (S, C) with S > 0, got {audio.shape}")
    if int(rate) != rate or rate <= 0:
        raise ValueError(f"`rate` must be a positive integer, got {rate!r}")
    if subtype not in _SUBTYPES:
        raise ValueError(f"`subtype` must be one of {sorted(_SUBTYPES)}, got {subtype!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".wav", dir=path.parent)
    os.close(fd)
    try:
        sf.write(tmp, audio, int(rate), subtype=subtype, format="WAV")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _riff_data_shortfall(path: Path) -> tuple[int, int] | None:
    """``(declared, present)`` bytes of a RIFF WAVE ``data`` chunk cut short, else None.

    Only little-endian RIFF WAVE files are walked; a size of 0 or 0xFFFFFFFF is a streaming
    writer's placeholder, not a claim, and is left to libsndfile.
    """
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(12)
        if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"WAVE":
            return None
        pos = 12
        while pos + 8 <= size:
            fh.seek(pos)
            chunk = fh.read(8)
            n = int.from_bytes(chunk[4:8], "little")
            if chunk[:4] == b"data":
                present = size - (pos + 8)
                if n in (0, 0xFFFFFFFF) or n <= present:
                    return None
                return n, present
            pos += 8 + n + (n & 1)
    return None


def _short(exc: BaseException) -> str:
    text = str(exc).strip()
    if text.startswith("Error opening"):
        return text.split(": ", 1)[-1]
    return text or type(exc).__name__
