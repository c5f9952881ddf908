"""Source files opened safely: regular files only, under a size limit.

A path in a manifest may name something that is not a file: ``/dev/zero`` (endless), a FIFO (a
read blocks until a writer comes: forever), a socket, a terminal, a folder, a symlink to any of
them, or a regular file too large to read (a sparse terabyte). Hashing or reading one would hang
``plan``, ``run`` and ``nightly`` while they hold the lock, or exhaust the memory. Every source
file (C3D, WAV, mesh, manifest digests) is therefore checked here before it is hashed or read:

- the path holds no NUL byte (the operating system cannot name it);
- it exists and, after following symlinks, is a regular file: devices, FIFOs, sockets and folders
  are refused (the message names what the path is, and the symlink's target);
- it holds at most a limit of bytes: :data:`MAX_INPUT_BYTES` (8 GiB) for hashing any source file,
  :data:`MAX_MESH_BYTES` (1 GiB) for meshes; the WAV reader bounds audio by its header (rate,
  duration, samples: :func:`pipeline.mocap.resample.audio_problem`) and reads it under
  :data:`MAX_INPUT_BYTES`. The limit is counted while reading too, so a file that grows or a
  ``/proc`` file that reports size 0 cannot run on.

:func:`open_regular` opens without blocking (``O_NONBLOCK``, so a FIFO swapped in after a check
cannot hang the open) and checks the open file itself (``fstat``); :func:`regular_file` is the
check alone, for libraries that open by path (libsndfile, trimesh, pxr, ezc3d). Both raise
:class:`FileRefused`, an ``OSError`` whose ``strerror`` says why (code that handles unreadable
files handles it), or ``FileNotFoundError``; :func:`input_file` raises
:class:`~pipeline.errors.InputError` naming the file instead, for readers.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path
from typing import BinaryIO

from pipeline.errors import InputError

__all__ = [
    "MAX_INPUT_BYTES",
    "MAX_MESH_BYTES",
    "FileRefused",
    "input_file",
    "open_regular",
    "read_limited",
    "regular_file",
]

MAX_INPUT_BYTES = 8 << 30   # any source file: above an hour of 8-channel 96 kHz 32-bit audio
MAX_MESH_BYTES = 1 << 30    # a mesh: ~40 M vertices as binary PLY; a head needs 5 k to 200 k


class FileRefused(OSError):
    """A path that is not a regular file, or too large: ``strerror`` says which, ``filename`` names it."""


def _gib(n: int) -> str:
    if n >= 1 << 30:
        return f"{n / (1 << 30):.3g} GiB"
    return f"{n / (1 << 20):.3g} MiB" if n >= 1 << 20 else f"{n} B"


def _what(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _refuse(path: str, st: os.stat_result, limit: int) -> None:
    if not stat.S_ISREG(st.st_mode):
        target = os.path.realpath(path)
        via = f" (a symlink to {target})" if target != os.path.abspath(path) else ""
        code = errno.EISDIR if stat.S_ISDIR(st.st_mode) else errno.EINVAL
        raise FileRefused(code, f"is {_what(st.st_mode)}{via}, not a regular file: only regular files "
                                "are read", path)
    if st.st_size > limit:
        raise FileRefused(errno.EFBIG, f"holds {_gib(st.st_size)}, more than the {_gib(limit)} limit "
                                       "for this kind of file", path)


def _name(path: str | Path) -> str:
    name = os.fspath(path)
    if "\0" in name:
        raise FileRefused(errno.EINVAL, "the path holds a NUL byte (no file can have that name)",
                          name.replace("\0", "\\0"))
    return name


def regular_file(path: str | Path, *, limit: int = MAX_INPUT_BYTES) -> os.stat_result:
    """Check that ``path`` is (or links to) a regular file of at most ``limit`` bytes.

    Returns
    -------
    os.stat_result
        The file's own (symlinks followed).

    Raises
    ------
    FileNotFoundError
        Nothing at ``path`` (or a dangling symlink).
    FileRefused
        A NUL in the path, a folder, device, FIFO or socket, or more than ``limit`` bytes.
    OSError
        The file cannot be examined (permissions, a symlink loop).
    """
    name = _name(path)
    st = os.stat(name)
    _refuse(name, st, limit)
    return st


def open_regular(path: str | Path, *, limit: int = MAX_INPUT_BYTES) -> BinaryIO:
    """Open a regular file of at most ``limit`` bytes for binary reading, never blocking on a FIFO.

    Raises
    ------
    FileNotFoundError, FileRefused, OSError
        As :func:`regular_file`.
    """
    name = _name(path)
    regular_file(name, limit=limit)     # refuse a device before opening it (opening can act)
    fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | getattr(os, "O_CLOEXEC", 0))
    try:
        _refuse(name, os.fstat(fd), limit)     # what was opened, in case the path changed
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_limited(fh: BinaryIO, path: str | Path, *, limit: int = MAX_INPUT_BYTES, chunk: int = 1 << 20):
    """The blocks of an open file, refusing it once more than ``limit`` bytes came out.

    Yields
    ------
    bytes
        Blocks of at most ``chunk`` bytes.

    Raises
    ------
    FileRefused
        The file gave more than ``limit`` bytes (it grows, or reports a false size).
    """
    total = 0
    while block := fh.read(chunk):
        total += len(block)
        if total > limit:
            raise FileRefused(errno.EFBIG, f"gives more than the {_gib(limit)} limit for this kind of file "
                                           "(it grows while read, or is not what its size says)",
                              os.fspath(path))
        yield block


def input_file(path: str | Path, *, what: str = "file", limit: int = MAX_INPUT_BYTES) -> Path:
    """``path`` checked as :func:`regular_file` does, for readers: every refusal is an InputError.

    Parameters
    ----------
    what : str
        What the file should be, for the message (``"audio file"``, ``"mesh file"``).

    Raises
    ------
    InputError
        Naming the file: not found, a NUL in the path, not a regular file, too large, unreadable.
    """
    shown = os.fspath(path).replace("\0", "\\0")
    try:
        regular_file(path, limit=limit)
    except FileNotFoundError as exc:
        raise InputError(shown, f"{what} not found") from exc
    except FileRefused as exc:
        raise InputError(shown, str(exc.strerror)) from exc
    except OSError as exc:
        raise InputError(shown, f"cannot read the {what}: {exc.strerror or exc}") from exc
    return Path(path)
