"""Open one sentence of the corpus in Blender: the sentence stage, at its frame rate and range, with its WAV.

Usage (``STAGE.usda`` is ``out/<character>/usd/sentences/<S>.usda``)::

    python pipeline/dcc/blender_import.py STAGE.usda [--save OUT.blend] [--keep] [--json]
    blender --python pipeline/dcc/blender_import.py -- STAGE.usda [--save OUT.blend]
    blender --background --python pipeline/dcc/blender_import.py -- STAGE.usda --save OUT.blend

The first needs the ``bpy`` module (``pip install bpy``: Blender as a Python module, CPython 3.11
for Blender 5.0). What it does:

1. Reads the stage's timing and audio (:func:`read_stage_info`): ``timeCodesPerSecond``,
   ``startTimeCode`` and ``endTimeCode`` of the stage's root layer, and the ``filePath`` and
   ``startTime`` of the first ``SpatialAudio`` prim in its layer stack (strongest layer first),
   resolved against the folder of the layer that holds it, as USD resolves a relative asset path.
2. Imports the stage with Blender's own importer (``bpy.ops.wm.usd_import``): the skinned mesh
   becomes a mesh with an armature modifier and one vertex group per joint (UsdSkel skinning),
   UsdSkel blend shapes become shape keys with their animated weights, the head motion the root's
   animation.
3. Sets the scene's rate to the stage's (``render.fps`` and ``render.fps_base``: 25 fps stays 25,
   29.97 becomes 30 / 1.001; Blender's importer leaves its default 24), its frame range to the
   stage's, syncs playback to the audio, and adds the WAV as a sound strip starting at the frame
   of the audio prim's ``startTime``.
4. With ``--save``, writes a ``.blend``. Without ``--keep`` it starts from an empty file, so the
   scene holds the sentence only.

Standalone on purpose: it imports ``bpy`` and the standard library only (not the pipeline, not
``pxr``: the PyPI ``bpy`` has no USD Python module), so it can be copied out of the project. The
sentence stage is ``.usda`` text; the binary ``.usdc`` layers (the animation layer holds the audio
prim) are read by :func:`read_crate`, a small reader of the parts of USD's crate format it needs
(table of contents, tokens, fields, field sets, paths, specs; LZ4 blocks and USD's integer
coding), checked against ``pxr`` in ``tests/test_blender.py``.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import struct
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

try:
    import bpy
except ImportError:   # read_stage_info works without it (and the tests use it so)
    bpy = None

__all__ = ["StageInfo", "import_sentence", "main", "read_crate", "read_stage_info"]


class StageError(ValueError):
    """The stage cannot be opened as a sentence: the message names the file and the cause."""


@dataclass(frozen=True)
class StageInfo:
    """What the script reads from a sentence stage (before Blender imports it)."""

    path: str                         # the stage's root layer
    fps: float                        # timeCodesPerSecond (USD's default 24 when unset)
    start: float                      # startTimeCode
    end: float                        # endTimeCode
    audio: str | None = None          # the SpatialAudio's filePath, resolved (None: no audio prim)
    audio_start: float = 0.0          # its startTime, a time code
    layers: tuple[str, ...] = field(default_factory=tuple)   # the layer stack read, strongest first


# ------------------------------------------------------------------------------ the stage

def read_stage_info(path: str | Path) -> StageInfo:
    """Timing of the stage's root layer and its first ``SpatialAudio`` prim's file.

    Raises
    ------
    StageError
        The file is missing, is not a USD layer, or a sublayer it names is missing.
    """
    root = Path(path).resolve()
    top = _read_layer(root)
    stack = _layer_stack(root, top)
    audio, audio_start = None, 0.0
    for layer_path, layer in stack:
        if layer.get("audio"):
            audio = str((layer_path.parent / layer["audio"]).resolve())
            audio_start = float(layer.get("audio_start", 0.0))
            break
    fps = float(top.get("timeCodesPerSecond", top.get("framesPerSecond", 24.0)))
    if not fps > 0:
        raise StageError(f"{root}: timeCodesPerSecond must be > 0, got {fps}")
    return StageInfo(path=str(root), fps=fps, start=float(top.get("startTimeCode", 0.0)),
                     end=float(top.get("endTimeCode", 0.0)), audio=audio, audio_start=audio_start,
                     layers=tuple(str(p) for p, _ in stack))


def _layer_stack(root: Path, top: dict[str, Any]) -> list[tuple[Path, dict[str, Any]]]:
    """The root layer and its sublayers, strongest first (depth first, as USD composes them)."""
    stack: list[tuple[Path, dict[str, Any]]] = [(root, top)]
    seen = {root}
    for sub in top.get("sublayers", ()):
        sub_path = (root.parent / sub).resolve()
        if sub_path in seen:
            continue
        seen.add(sub_path)
        if not sub_path.is_file():
            raise StageError(f"{root}: sublayer {sub!r} not found ({sub_path})")
        stack.extend(_layer_stack(sub_path, _read_layer(sub_path)))
    return stack


def _read_layer(path: Path) -> dict[str, Any]:
    """A layer's timing metadata, sublayers and first SpatialAudio prim, text or binary."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as exc:
        raise StageError(f"{path}: cannot read the stage: {exc.strerror or exc}") from exc
    if head == b"PXR-USDC":
        return read_crate(path)
    if head.startswith(b"#usda"):
        return _read_usda(path)
    raise StageError(f"{path}: not a USD layer (neither #usda text nor a PXR-USDC crate)")


_NUMBER = r"(-?[0-9.]+(?:[eE][-+]?[0-9]+)?|-?inf|nan)"
_USDA_TIMING = ("timeCodesPerSecond", "framesPerSecond", "startTimeCode", "endTimeCode")


def _read_usda(path: Path) -> dict[str, Any]:
    text = path.read_text(encoding="utf-8", errors="replace")
    out: dict[str, Any] = {}
    # the layer's metadata is the parenthesised block after the header, before any prim
    meta = re.match(r"#usda[^\n]*\n\s*\((.*?)\n\)", text, re.S)
    block = meta.group(1) if meta else ""
    for key in _USDA_TIMING:
        m = re.search(rf"^\s*{key}\s*=\s*{_NUMBER}\s*$", block, re.M)
        if m:
            out[key] = float(m.group(1))
    subs = re.search(r"^\s*subLayers\s*=\s*\[(.*?)\]", block, re.M | re.S)
    if subs:
        out["sublayers"] = re.findall(r"@([^@]+)@", subs.group(1))
    audio = re.search(r'\bdef\s+SpatialAudio\s+"[^"]*"[^{]*\{(.*?)\n\s*\}', text, re.S)
    if audio:
        body = audio.group(1)
        file_path = re.search(r"\basset\s+filePath\s*=\s*@([^@]*)@", body)
        start = re.search(rf"\btimecode\s+startTime\s*=\s*{_NUMBER}", body)
        if file_path:
            out["audio"] = file_path.group(1)
            out["audio_start"] = float(start.group(1)) if start else 0.0
    return out


# ------------------------------------------------------------------- USD's crate (.usdc)

# ValueRep type enum (pxr/usd/sdf/crateDataTypes.h) of the values read here
_TYPE_DOUBLE, _TYPE_TOKEN, _TYPE_ASSET, _TYPE_TIMECODE = 9, 11, 12, 56
_CRATE_TIMING = frozenset(_USDA_TIMING)


def read_crate(path: str | Path) -> dict[str, Any]:
    """Timing metadata and the first ``SpatialAudio`` prim's ``filePath`` / ``startTime`` of a
    binary ``.usdc`` layer (crate version 0.4 or later: compressed sections). Sublayers of a
    binary layer are not followed (the corpus's are leaves).

    Raises
    ------
    StageError
        Not a crate, an older one, or a section that does not decode.
    """
    path = Path(path)
    data = path.read_bytes()
    try:
        return _Crate(data).summary()
    except (struct.error, IndexError, ValueError, KeyError, UnicodeDecodeError) as exc:
        raise StageError(f"{path}: cannot read the USD crate: {exc}") from exc


class _Crate:
    def __init__(self, data: bytes) -> None:
        if data[:8] != b"PXR-USDC":
            raise ValueError("no PXR-USDC header")
        if tuple(data[8:11]) < (0, 4, 0):
            raise ValueError(f"crate version {data[8]}.{data[9]}.{data[10]} is older than 0.4")
        self.data = data
        toc = struct.unpack_from("<q", data, 16)[0]
        n = struct.unpack_from("<Q", data, toc)[0]
        self.sections = {}
        for k in range(n):
            name, start, _size = struct.unpack_from("<16sqq", data, toc + 8 + 32 * k)
            self.sections[name.rstrip(b"\0").decode()] = start
        self.tokens = self._tokens()
        self.fields = self._fields()
        self.fieldsets = self._ints_section("FIELDSETS")
        self.path_names, self.path_parent, self.root = self._paths()
        self.specs = self._specs()

    # sections
    def _tokens(self) -> list[str]:
        p = self.sections["TOKENS"]
        count, _size, csize = struct.unpack_from("<QQQ", self.data, p)
        raw = _fast_decompress(self.data[p + 24:p + 24 + csize])
        return [t.decode("utf-8") for t in raw.split(b"\0")[:count]]

    def _fields(self) -> list[tuple[str, int]]:
        p = self.sections["FIELDS"]
        count = struct.unpack_from("<Q", self.data, p)[0]
        names, p = self._ints(p + 8, count)
        size = struct.unpack_from("<Q", self.data, p)[0]
        reps = struct.unpack_from(f"<{count}Q", _fast_decompress(self.data[p + 8:p + 8 + size]))
        return [(self.tokens[i], r) for i, r in zip(names, reps, strict=True)]

    def _ints_section(self, name: str) -> list[int]:
        p = self.sections[name]
        count = struct.unpack_from("<Q", self.data, p)[0]
        return self._ints(p + 8, count)[0]

    def _paths(self) -> tuple[dict[int, str], dict[int, int], int]:
        """Each path's last element (a property's name, a prim's name), its parent path, and the
        pseudo-root's index."""
        p = self.sections["PATHS"] + 8            # the total count, then the encoded count
        count = struct.unpack_from("<Q", self.data, p)[0]
        indexes, p = self._ints(p + 8, count)
        elements, p = self._ints(p, count)
        jumps, p = self._ints(p, count)
        names: dict[int, str] = {}
        parent: dict[int, int] = {}
        # depth-first: a path's child follows it (jump -1, or > 0 with a sibling at +jump);
        # jump 0 means only a sibling follows, -2 a leaf
        stack: list[int] = []                     # parents of the next path
        owner = -1
        for i in range(count):
            names[indexes[i]] = self.tokens[abs(elements[i])] if i else ""
            parent[indexes[i]] = owner
            if jumps[i] > 0:
                stack.append(owner)
            if jumps[i] == -1 or jumps[i] > 0:
                owner = indexes[i]                # the next one is its child
            elif jumps[i] == -2:                  # a leaf: the next one is a pending sibling
                owner = stack.pop() if stack else -1
        return names, parent, indexes[0]

    def _specs(self) -> list[tuple[int, int]]:
        p = self.sections["SPECS"]
        count = struct.unpack_from("<Q", self.data, p)[0]
        paths, p = self._ints(p + 8, count)
        fieldsets, p = self._ints(p, count)
        return list(zip(paths, fieldsets, strict=True))

    def _ints(self, p: int, count: int) -> tuple[list[int], int]:
        size = struct.unpack_from("<Q", self.data, p)[0]
        return _decode_ints(self.data[p + 8:p + 8 + size], count), p + 8 + size

    # values
    def _spec_fields(self, fieldset: int) -> dict[str, int]:
        out = {}
        for k in self.fieldsets[fieldset:]:
            if k < 0 or k == 0xFFFFFFFF:
                break
            name, rep = self.fields[k]
            out[name] = rep
        return out

    def _value(self, rep: int) -> Any:
        kind, inlined, payload = (rep >> 48) & 0xFF, bool(rep >> 62 & 1), rep & ((1 << 48) - 1)
        if kind in (_TYPE_TOKEN, _TYPE_ASSET) and inlined:
            return self.tokens[payload]
        if kind in (_TYPE_DOUBLE, _TYPE_TIMECODE):
            if inlined:   # stored as a float32
                return struct.unpack("<f", struct.pack("<I", payload & 0xFFFFFFFF))[0]
            return struct.unpack_from("<d", self.data, payload)[0]
        return None

    def summary(self) -> dict[str, Any]:
        by_path = {path: self._spec_fields(fs) for path, fs in self.specs}
        out: dict[str, Any] = {}
        root = by_path.get(self.root, {})
        for key in _CRATE_TIMING & root.keys():
            value = self._value(root[key])
            if value is not None:
                out[key] = float(value)
        audio_prims = {p for p, f in by_path.items()
                       if "typeName" in f and self._value(f["typeName"]) == "SpatialAudio"}
        for prim in sorted(audio_prims):
            props = {self.path_names[p]: f for p, f in by_path.items() if self.path_parent.get(p) == prim}
            file_path = props.get("filePath", {}).get("default")
            if file_path is None:
                continue
            out["audio"] = self._value(file_path)
            start = props.get("startTime", {}).get("default")
            out["audio_start"] = float(self._value(start) or 0.0) if start is not None else 0.0
            break
        return out


def _decode_ints(buf: bytes, count: int) -> list[int]:
    """USD's integer coding (Usd_IntegerCompression, 32 bit): LZ4, then the most common delta,
    2-bit codes per value (common, int8, int16, int32 delta), the deltas, a running sum."""
    raw = _fast_decompress(buf)
    common = struct.unpack_from("<i", raw, 0)[0]
    n_codes = (count * 2 + 7) // 8
    codes, p = raw[4:4 + n_codes], 4 + n_codes
    out, value = [], 0
    sizes = {1: ("<b", 1), 2: ("<h", 2), 3: ("<i", 4)}
    for k in range(count):
        code = (codes[k // 4] >> (2 * (k % 4))) & 3
        if code == 0:
            delta = common
        else:
            fmt, size = sizes[code]
            delta = struct.unpack_from(fmt, raw, p)[0]
            p += size
        value += delta
        out.append(value)
    return out


def _fast_decompress(buf: bytes) -> bytes:
    """TfFastCompression: a chunk count byte (0: one LZ4 block follows), else int32-sized chunks."""
    chunks = buf[0]
    if chunks == 0:
        return _lz4_block(buf[1:])
    out, p = bytearray(), 1
    for _ in range(chunks):
        size = struct.unpack_from("<i", buf, p)[0]
        out += _lz4_block(buf[p + 4:p + 4 + size])
        p += 4 + size
    return bytes(out)


def _lz4_length(src: bytes, i: int, length: int) -> tuple[int, int]:
    """An LZ4 length nibble extended by the bytes after it (15 means: add bytes up to one under
    255); the length and the index after them."""
    if length == 15:
        while True:
            b = src[i]
            i += 1
            length += b
            if b != 255:
                break
    return length, i


def _lz4_block(src: bytes) -> bytes:
    """Decode one LZ4 block (the raw block format, no frame)."""
    dst, i, n = bytearray(), 0, len(src)
    while i < n:
        token = src[i]
        i += 1
        length, i = _lz4_length(src, i, token >> 4)
        dst += src[i:i + length]
        i += length
        if i >= n:        # the last sequence has literals only
            break
        offset = src[i] | (src[i + 1] << 8)
        i += 2
        if offset == 0 or offset > len(dst):
            raise ValueError(f"LZ4 match offset {offset} outside the {len(dst)} bytes decoded")
        match, i = _lz4_length(src, i, token & 15)
        match += 4
        start = len(dst) - offset
        if offset >= match:
            dst += dst[start:start + match]
        else:             # overlapping copy: repeats the last `offset` bytes
            for k in range(match):
                dst.append(dst[start + k])
    return bytes(dst)


# ------------------------------------------------------------------------------- Blender

def scene_rate(fps: float) -> tuple[int, float]:
    """Blender's ``(render.fps, render.fps_base)`` for a rate: ``fps / fps_base`` is the rate."""
    whole = max(1, round(fps))
    return whole, whole / fps


def import_sentence(path: str | Path, *, keep: bool = False) -> dict[str, Any]:
    """Import the sentence stage into Blender's current scene (see the module docstring).

    Returns
    -------
    dict
        What was set: the stage's timing and audio, the scene's fps, fps_base and frame range,
        the sound strip's file and frame, the imported objects.

    Raises
    ------
    StageError
        The stage cannot be read, Blender's importer fails, or the audio file is missing.
    """
    if bpy is None:
        raise StageError("this needs Blender's Python module: run it in Blender or pip install bpy")
    info = read_stage_info(path)
    if info.audio is not None and not Path(info.audio).is_file():
        raise StageError(f"{info.path}: the audio file {info.audio} named by its SpatialAudio prim is missing")
    if not keep:
        bpy.ops.wm.read_homefile(use_empty=True)
    before = set(bpy.data.objects)
    result = bpy.ops.wm.usd_import(filepath=info.path, set_frame_range=True, import_skeletons=True,
                                   import_blendshapes=True)
    if "FINISHED" not in result:
        raise StageError(f"{info.path}: Blender's USD importer did not finish ({sorted(result)})")
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = scene_rate(info.fps)
    scene.frame_start, scene.frame_end = math.floor(info.start), math.ceil(info.end)
    sound = None
    if info.audio is not None:
        editor = scene.sequence_editor or scene.sequence_editor_create()
        strips = editor.strips if hasattr(editor, "strips") else editor.sequences   # 'sequences' before 4.4
        frame = round(info.audio_start)
        strip = strips.new_sound(Path(info.audio).stem, info.audio, 1, frame)
        scene.sync_mode = "AUDIO_SYNC"
        sound = {"file": info.audio, "frame": int(strip.frame_start), "name": strip.name}
    scene.frame_set(scene.frame_start)
    objects = sorted(o.name for o in set(bpy.data.objects) - before)
    return {"stage": asdict(info), "fps": scene.render.fps, "fps_base": scene.render.fps_base,
            "frame_start": scene.frame_start, "frame_end": scene.frame_end, "sound": sound, "objects": objects}


def _arguments(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="blender_import.py", description="Open a sentence stage of the corpus in Blender: scene rate and "
        "range from the stage, its WAV as a sound strip.")
    parser.add_argument("stage", help="out/<character>/usd/sentences/<S>.usda")
    parser.add_argument("--save", metavar="OUT.blend", help="save the scene as a .blend file")
    parser.add_argument("--keep", action="store_true", help="import into the open file instead of an empty one")
    parser.add_argument("--json", action="store_true", help="print what was set as JSON")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Command line (``blender --python`` passes the arguments after ``--``)."""
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    args = _arguments(argv)
    try:
        summary = import_sentence(args.stage, keep=args.keep)
        if args.save:
            out = Path(args.save).resolve()
            out.parent.mkdir(parents=True, exist_ok=True)
            bpy.ops.wm.save_as_mainfile(filepath=str(out), check_existing=False)
            summary["saved"] = str(out)
    except (StageError, OSError, RuntimeError) as exc:
        print(f"blender_import: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        sound = summary["sound"]
        print(f"blender_import: {summary['stage']['path']}: {summary['fps'] / summary['fps_base']:g} fps, frames "
              f"{summary['frame_start']}-{summary['frame_end']}, "
              + (f"sound {sound['file']} at frame {sound['frame']}" if sound else "no audio")
              + (f"; saved {summary['saved']}" if "saved" in summary else ""))
    return 0


if __name__ == "__main__":
    code = main()
    if code or bpy is None or bpy.app.background:
        sys.exit(code)   # in Blender's UI, a failure is printed and Blender stays open
