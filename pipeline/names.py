"""The one rule for names that become path components, and the one way to join them under a root.

Ids of takes and sentences, character names and stage names become file and folder names:
``build/artifacts/<stage>/<take>``, ``out/<character>/usd/sentences/<sentence>.usda``,
``out/qa/takes/<character>_<sentence>.html``. Every such name is checked by :func:`name_problem`
where it enters the pipeline (the corpus, stage and character manifests): at most
:data:`MAX_NAME_LENGTH` characters of ``A-Z a-z 0-9 _ -``, starting with a letter or a digit. That
leaves out ``.`` and ``..``, hidden files, path separators, NUL, newlines and other control
characters, spaces, shell and glob characters, and names a file system would refuse as too long
once a suffix is added. The schemas say the same per kind (stricter where they are: a character
name is lower case), so ``validate`` refuses such a name before anything runs.

:func:`join_under` is how the engine places files under a root from such names and from the stage
manifests' path templates (an item's artifact folder, a published deliverable): the joined path is
resolved and must stay under the resolved root, else :class:`~pipeline.errors.UnsafePathError`.

Examples
--------
>>> name_problem("S0001") is None
True
>>> name_problem("..")
"'..' is not a name: a name is 1 to 64 characters of A-Z a-z 0-9 _ -, starting with a letter or a digit"
>>> join_under("/srv/out", "serpent/usd", "rig.usdc")
'/srv/out/serpent/usd/rig.usdc'
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from pipeline.errors import ManifestError, UnsafePathError, shorten

__all__ = ["MAX_NAME_LENGTH", "NAME_PATTERN", "check_name", "join_under", "name_problem"]

MAX_NAME_LENGTH = 64
NAME_PATTERN = "^[A-Za-z0-9][A-Za-z0-9_-]*$"     # as the schemas write it (their `$` is the end of the string)
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*")
_RULE = f"a name is 1 to {MAX_NAME_LENGTH} characters of A-Z a-z 0-9 _ -, starting with a letter or a digit"


def name_problem(value: object) -> str | None:
    """Why ``value`` cannot be a path component, or None when it can."""
    if not isinstance(value, str):
        return f"expected a name (a string), got {type(value).__name__} {shorten(value)}"
    if len(value) > MAX_NAME_LENGTH:
        return f"{shorten(value)} is {len(value)} characters long: {_RULE}"
    if _NAME.fullmatch(value) is None:
        return f"{shorten(value)} is not a name: {_RULE}"
    return None


def check_name(value: object, *, file: str | Path, key: str, what: str = "name") -> str:
    """``value`` if it can be a path component (:func:`name_problem`), else a ManifestError.

    Parameters
    ----------
    value
        The name as the manifest gives it.
    file, key
        The manifest and the key path it is at (``sentences[3].id``), for the error.
    what
        What the name is (``take id``), to start the error's reason.

    Raises
    ------
    ManifestError
        Naming ``file``, ``key``, the value (shortened) and the rule.
    """
    problem = name_problem(value)
    if problem is not None:
        raise ManifestError(file, key, f"{what}: {problem} (it becomes a file name)")
    return str(value)


def join_under(root: str | Path, *parts: str, follow_links: bool = True) -> str:
    """``root / parts...`` as a string, refused unless it stays under ``root``.

    ``parts`` may hold several components (``"serpent/usd/rig.usdc"``). Root and path are resolved,
    following symbolic links as they are at the call, so a link inside ``root`` that points out of
    it is refused as well. ``follow_links=False`` normalises both without looking at the disk
    (``..`` and absolute parts are still refused): for the folders the engine makes itself in a
    tree it owns, where the planner joins tens of thousands of them (2 µs each instead of 200).

    Raises
    ------
    UnsafePathError
        A part is absolute, holds a NUL or a line break, or the path leaves ``root``.
    """
    base = os.path.realpath(root) if follow_links else os.path.abspath(root)
    for part in parts:
        if "\0" in part or "\n" in part or "\r" in part:
            raise UnsafePathError(base, f"path part {shorten(part)} holds a NUL or a line break")
        if os.path.isabs(part):
            raise UnsafePathError(base, f"path part {shorten(part)} is absolute: it must be relative to {base}")
    joined = os.path.join(base, *parts)
    target = os.path.realpath(joined) if follow_links else os.path.normpath(joined)
    if target != base and not target.startswith(base if base.endswith(os.sep) else base + os.sep):
        raise UnsafePathError(base, f"{shorten('/'.join(parts))} leaves {base} (it is {shorten(target)})")
    return target
