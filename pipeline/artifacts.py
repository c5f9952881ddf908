"""Typed artifacts: what one stage writes and the next reads, one frozen dataclass per kind.

An artifact class is a frozen dataclass that subclasses :class:`Artifact` and names its file
(``FILE = "clean.npz"``). Fields declared with :func:`array` are arrays with a shape and a dtype;
every other field is small JSON metadata. :meth:`Artifact.save` writes one ``.npz`` (arrays plus a
JSON meta entry, atomically); :meth:`Artifact.load` reads it back and checks every array's rank,
dtype and the sizes its shape symbols share (``"F"`` is the same frame count in every array that
names it), and names the artifact file in the error when one is wrong. Nobody reads an
artifact's npz by key strings but this module.

Shapes are tuples of symbols and sizes: ``("F", "M", 3)`` is frames x markers x 3. A ``.json``
artifact (``FILE`` ending in ``.json``) is all metadata, written as one JSON object.

The kinds, in pipeline order (the README's "How the stages meet" table):

- :class:`RawTake` ``ingest/<take>/raw.npz``: the take as captured, in the marker set's order;
- :class:`CleanTake` ``clean/<take>/clean.npz``: gaps filled, filtered, head-stabilised;
- :class:`SentenceClip` ``align/<take>/<S>.npz``: one sentence at the output frame rate;
- :class:`Rig` ``rig/<character>/rig.npz``: the character's mesh, feature points and weights;
- :class:`Retargeted` ``retarget/<character>/<S>/retarget.npz``: feature-point displacements;
- :class:`Blendshapes` ``blendshapes/<character>/blendshapes.npz``: the blendshape targets;
- :class:`BlendWeights` ``weights/<character>/<S>/weights.npz``: a sentence's blend weights;
- :class:`UsdSentence` ``usd/<character>/<S>/sentence.json``: what a sentence's USD layers hold;
- :class:`RenderRecord` ``render/<character>/<S>/render.json``: what the render wrote;
- :class:`TakeStats` ``stats/<character>/<S>/stats.json``: the take's displacement statistics.
"""

from __future__ import annotations

import dataclasses
import types
import typing
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np

from pipeline.errors import StageError
from pipeline.formats.artifacts import load_json, load_npz, save_json, save_npz

__all__ = [
    "Artifact",
    "ArtifactError",
    "BlendWeights",
    "Blendshapes",
    "CleanTake",
    "RawTake",
    "RenderRecord",
    "Retargeted",
    "Rig",
    "SentenceClip",
    "TakeStats",
    "UsdSentence",
    "array",
]

A = TypeVar("A", bound="Artifact")
Shape = tuple[Any, ...]   # sizes (int), symbols (str), and a last ``...`` for any further axes


class ArtifactError(StageError):
    """A cached artifact does not have the arrays, shapes or dtypes its type declares."""

    def __init__(self, file: str | Path, reason: str):
        super().__init__("artifact", str(file), reason, file=file)


def array(shape: Shape, dtype: str | type, *, optional: bool = False) -> Any:
    """A field holding an array of ``shape`` (symbols or sizes) and ``dtype`` (checked on load).

    ``optional`` arrays may be ``None`` (not written)."""
    meta = {"shape": tuple(shape), "dtype": np.dtype(dtype), "optional": optional}
    if optional:
        return dataclasses.field(default=None, metadata=meta)
    return dataclasses.field(metadata=meta)


@dataclasses.dataclass(frozen=True)
class Artifact:
    """Base of the artifact types; see the module docstring."""

    FILE: ClassVar[str] = ""

    # -- the two ends -------------------------------------------------------------------------
    def save(self, folder: str | Path, *, name: str | None = None) -> Path:
        """Write the artifact as ``folder / (name or FILE)``; returns the path."""
        path = Path(folder) / (name or self.FILE)
        if path.suffix == ".json":
            save_json(path, {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)})
            return path
        arrays: dict[str, np.ndarray] = {}
        meta: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if "shape" in f.metadata:
                if value is not None:
                    arrays[f.name] = np.ascontiguousarray(value, dtype=f.metadata["dtype"])
            else:
                meta[f.name] = _plain(value)
        self.check(arrays, path)
        save_npz(path, meta, **arrays)
        return path

    @classmethod
    def load(cls: type[A], path: str | Path) -> A:
        """Read ``path`` (the file, or the folder holding ``FILE``) and check it."""
        path = Path(path)
        if path.is_dir():
            path = path / cls.FILE
        try:
            arrays: dict[str, np.ndarray] = {}
            if path.suffix == ".json":
                meta = load_json(path)
                if not isinstance(meta, dict):
                    raise ValueError("expected a JSON object")
            else:
                arrays, meta = load_npz(path)
        except FileNotFoundError:
            raise ArtifactError(path, f"{cls.__name__}: file not found") from None
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:   # truncated or corrupt
            raise ArtifactError(path, f"{cls.__name__}: unreadable ({type(exc).__name__}: {exc})") from None
        cls.check(arrays, path)
        hints = typing.get_type_hints(cls)
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if "shape" in f.metadata:
                values[f.name] = arrays.get(f.name)
            elif f.name in meta:
                values[f.name] = _typed(meta[f.name], hints.get(f.name))
            elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ArtifactError(path, f"{cls.__name__}: metadata lacks {f.name!r}")
        return cls(**values)

    @classmethod
    def check(cls, arrays: dict[str, np.ndarray], path: str | Path) -> None:
        """Every declared array present (unless optional), with its rank, sizes and dtype."""
        sizes: dict[str, tuple[int, str]] = {}
        for f in dataclasses.fields(cls):
            if "shape" not in f.metadata:
                continue
            shape: Shape = f.metadata["shape"]
            dtype: np.dtype = f.metadata["dtype"]
            if f.name not in arrays:
                if f.metadata["optional"]:
                    continue
                raise ArtifactError(path, f"{cls.__name__}: array {f.name!r} missing")
            a = arrays[f.name]
            if a.dtype != dtype:
                raise ArtifactError(path, f"{cls.__name__}: {f.name} has dtype {a.dtype}, expected {dtype}")
            if shape and shape[-1] is Ellipsis:
                shape = shape[:-1]
                if a.ndim < len(shape):
                    raise ArtifactError(path, f"{cls.__name__}: {f.name} has shape {a.shape}, "
                                        f"expected {_shape_text((*shape, ...))}")
            elif a.ndim != len(shape):
                raise ArtifactError(path, f"{cls.__name__}: {f.name} has shape {a.shape}, "
                                    f"expected {_shape_text(shape)}")
            for axis, (want, got) in enumerate(zip(shape, a.shape[:len(shape)], strict=True)):
                if isinstance(want, int):
                    if got != want:
                        raise ArtifactError(path, f"{cls.__name__}: {f.name} has shape {a.shape}, "
                                            f"expected {_shape_text(shape)}")
                elif want in sizes and sizes[want][0] != got:
                    raise ArtifactError(path, f"{cls.__name__}: {f.name} axis {axis} is {got}, but "
                                        f"{sizes[want][1]} says {want} = {sizes[want][0]}")
                else:
                    sizes.setdefault(want, (got, f.name))


def _shape_text(shape: Shape) -> str:
    return "(" + ", ".join("..." if s is Ellipsis else str(s) for s in shape) + ")"


def _plain(value: Any) -> Any:
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def _typed(value: Any, tp: Any) -> Any:
    """JSON lists back into the tuples a field's annotation asks for (one level deep suffices here)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        return value if value is None or len(members) != 1 else _typed(value, members[0])
    if origin is tuple and isinstance(value, list):
        args = typing.get_args(tp)
        inner = args[0] if args else None
        return tuple(_typed(v, inner) for v in value)
    return value


# ---------------------------------------------------------------------------------------------
# The artifact kinds


@dataclass(frozen=True)
class RawTake(Artifact):
    """A take as captured, markers in the marker set's order (``ingest``)."""

    FILE = "raw.npz"
    markers: np.ndarray = array(("F", "M", 3), np.float64)     # mm, NaN where missing
    valid: np.ndarray = array(("F", "M"), np.bool_)
    analogs: np.ndarray = array(("A", "N"), np.float64)        # (0, 0) without analog channels
    audio: np.ndarray = array(("S", ...), np.float32)          # (S,) mono or (S, C)
    labels: tuple[str, ...] = ()                  # the marker set's labels, in its order
    file_labels: tuple[str, ...] = ()             # each marker's label as the C3D spells it
    rate: float = 0.0                             # capture rate, Hz
    units: str = "mm"
    frames: int = 0
    first_frame: int = 1                          # the C3D header's first frame number
    analog_rate: float = 0.0
    analog_labels: tuple[str, ...] = ()
    audio_rate: int = 0
    audio_channels: int = 1
    c3d: str = ""                                 # the source files
    wav: str = ""
    warnings: tuple[str, ...] = ()                # from the C3D reader and from matching
    c3d_timecode_s: float | None = None           # first frame's time of day (s since midnight), TIMECODE group
    wav_timecode_s: float | None = None           # first sample's time of day, the WAV's bext TimeReference
    timecode_notes: tuple[str, ...] = ()          # why either timecode cannot be trusted (rate mismatch, ...)

    @property
    def gap_share(self) -> float:
        return float(1.0 - self.valid.mean()) if self.valid.size else 0.0


@dataclass(frozen=True)
class CleanTake(Artifact):
    """A cleaned take (``clean``): ``markers == head_pose @ face`` where the pose is known."""

    FILE = "clean.npz"
    markers: np.ndarray = array(("F", "M", 3), np.float64)     # actor space, NaN where still missing
    face: np.ndarray = array(("F", "M", 3), np.float64)        # head frame
    head_pose: np.ndarray = array(("F", 4, 4), np.float64)     # identity without head markers
    status: np.ndarray = array(("F", "M"), np.uint8)           # pipeline.mocap.status codes
    confidence: np.ndarray = array(("F", "M"), np.float32)     # in [0, 1]
    head_rms_mm: np.ndarray | None = array(("F",), np.float64, optional=True)  # head fit, mm; NaN: no pose
    labels: tuple[str, ...] = ()
    rate: float = 0.0
    neutral_frame: int = 0
    head_labels: tuple[str, ...] = ()
    cutoff_hz: float = 0.0
    n_swaps: int = 0                              # label swaps repaired
    n_spikes: int = 0                             # spikes removed (and refilled where possible)
    left_missing: tuple[dict[str, Any], ...] = ()  # gaps still open: label, start, stop, reason


@dataclass(frozen=True)
class SentenceClip(Artifact):
    """One sentence at the output frame rate (``align``); frame 0 is the sentence's first frame.

    Saved as ``<sentence>.npz`` (``save(folder, name=f"{sentence}.npz")``) beside its WAV."""

    FILE = ""
    face: np.ndarray = array(("F", "M", 3), np.float64)        # head frame, mm
    head_pose: np.ndarray = array(("F", 4, 4), np.float64)
    status: np.ndarray = array(("F", "M"), np.uint8)
    neutral_face: np.ndarray = array(("M", 3), np.float64)     # the take's neutral, head frame
    sentence: str = ""
    take: str | None = None
    labels: tuple[str, ...] = ()
    fps: int = 25
    audio_rate: int = 16000                        # of <sentence>.wav; 0: motion only, no WAV
    n_frames: int = 0
    frame_range: tuple[int, int] = (0, 0)          # in the take's frames
    audio_range_s: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class Rig(Artifact):
    """A character's rig (``rig``): rows of ``[weights, static_weight]`` sum to 1.

    Made by :func:`pipeline.characters.skinning.build_rig`; ``static_weight`` is the weight of the
    rigid skull's static joint (0 everywhere without a rigid region)."""

    FILE = "rig.npz"
    rest_vertices: np.ndarray = array(("V", 3), np.float64)
    faces: np.ndarray = array(("T", 3), np.int32)
    feature_points: np.ndarray = array(("K", 3), np.float64)
    weights: np.ndarray = array(("V", "K"), np.float32)
    static_weight: np.ndarray = array(("V",), np.float32)      # the rigid skull's weight
    feature_vertex: np.ndarray = array(("K",), np.int64)
    vertex_region: np.ndarray = array(("V",), np.int8)         # index into regions, -1 none
    character: str = ""
    feature_names: tuple[str, ...] = ()
    feature_markers: tuple[str, ...] = ()          # the actor marker driving each feature point
    units: str = ""
    meters_per_unit: float = 1.0
    up_axis: str = "Y"
    regions: tuple[str, ...] = ()
    camera: dict[str, Any] = dataclasses.field(default_factory=dict)
    rbf: dict[str, Any] = dataclasses.field(default_factory=dict)
    skinning: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclass(frozen=True)
class Retargeted(Artifact):
    """One sentence on one character (``retarget``), made by
    :func:`pipeline.characters.retargeting.retarget_sentence`; the mesh follows by
    :func:`pipeline.characters.skinning.deform` with the :class:`Rig`'s weights."""

    FILE = "retarget.npz"
    displacements: np.ndarray = array(("F", "K", 3), np.float64)         # character units
    mapped: np.ndarray = array(("F", "K", 3), np.float64)                # feature points + displacements
    head_pose: np.ndarray = array(("F", 4, 4), np.float64)               # character units, from the neutral
    actor_displacements: np.ndarray = array(("F", "K", 3), np.float64)   # mm, driving markers
    fps: int = 25
    sentence: str = ""
    take: str | None = None
    character: str = ""
    feature_names: tuple[str, ...] = ()
    feature_markers: tuple[str, ...] = ()
    rbf: dict[str, Any] = dataclasses.field(default_factory=dict)        # settings, condition number
    scale_actor_to_character: float = 1.0
    filled_samples: int = 0


@dataclass(frozen=True)
class Blendshapes(Artifact):
    """A character's blendshape targets (``blendshapes``), shape by shape: the basis the weights
    are solved against and the offsets on the mesh (:mod:`pipeline.characters.blendshape_rig`)."""

    FILE = "blendshapes.npz"
    basis: np.ndarray = array(("S", "K", 3), np.float64)      # actor mm ("actor") or character units
    offsets: np.ndarray = array(("S", "V", 3), np.float32)    # from the rest mesh, character units
    ids: tuple[str, ...] = ()                      # pc01_min, ... or the file's target names
    names: tuple[str, ...] = ()                    # exported names (blendshapes.names, e.g. ARKit's)
    sources: tuple[str, ...] = ()                  # "take T001 frame 412", a sculpt's file, the mesh
    space: str = "actor"                           # the basis's space: "actor" or "character"
    feature_markers: tuple[str, ...] = ()          # the basis's K points: these driving markers
    character: str = ""
    units: str = ""


@dataclass(frozen=True)
class BlendWeights(Artifact):
    """One sentence's blend weights on one character (``weights``) and how well they fit."""

    FILE = "weights.npz"
    weights: np.ndarray = array(("F", "S"), np.float64)
    marker_error_mm: np.ndarray = array(("F",), np.float64)   # mean driving-marker error per frame
    vertex_error_mm: np.ndarray = array(("F",), np.float64)   # mean vertex distance to the skinning result
    names: tuple[str, ...] = ()
    method: str = ""
    sentence: str = ""
    take: str | None = None
    character: str = ""
    fps: int = 25
    converged: bool = True


@dataclass(frozen=True)
class UsdSentence(Artifact):
    """What one sentence's USD item wrote (``usd``); the character's index (``usd_index``) lists it."""

    FILE = "sentence.json"
    sentence: str = ""
    text: str = ""
    take: str | None = None
    character: str = ""
    fps: float = 25.0
    n_frames: int = 0
    anim: str = ""                                 # the animation layer's file in the artifact
    stage: str = ""                                # the sentence stage's published name, <S>.usda
    audio_duration_s: float = 0.0
    baked: bool = False                            # time-sampled mesh points written too
    up_axis: str = "Y"
    meters_per_unit: float = 0.01
    motion_only: bool = False                      # no audio (no SpatialAudio prim, no WAV)


@dataclass(frozen=True)
class RenderRecord(Artifact):
    """What one sentence's render wrote (``render``): frames, sizes, camera, preview geometry.

    ``preview`` is :meth:`pipeline.rendering.sheets.SheetBuilder.preview_geometry` (``file``,
    ``count``, ``columns``, ``tile_width``, ``tile_height``, ``fps``); ``camera`` holds the
    ``view`` and ``projection`` matrices as nested lists."""

    FILE = "render.json"
    sentence: str = ""
    character: str = ""
    character_id: int = 0
    fps: float = 25.0
    stride: int = 1
    width: int = 0
    height: int = 0
    compression: str = ""
    n_frames: int = 0
    frames: tuple[str, ...] = ()
    contact_every: int = 1
    preview: dict[str, Any] = dataclasses.field(default_factory=dict)
    bytes: int = 0
    camera: dict[str, Any] = dataclasses.field(default_factory=dict)
    gl_renderer: str = ""


@dataclass(frozen=True)
class TakeStats(Artifact):
    """The displacement statistics of one sentence on one character (``stats``), made by
    :func:`pipeline.statistics.take_statistics`; ``displacement.csv`` beside it holds the table.

    ``std`` is the paper's figure, over the mouth feature points only (``mouth``: their names,
    driving labels, count, and the ``reason`` when ``std`` is None); ``std_all_points`` is over
    every feature point; ``mean`` and ``max`` are over every feature point."""

    FILE = "stats.json"
    sentence: str = ""
    character: str = ""
    take: str | None = None
    fps: float | None = None
    n_frames: int = 0
    n_feature_points: int = 0
    n_values: int = 0
    std: float | None = None                       # the paper's: over the mouth feature points
    std_all_points: float | None = None            # over every feature point
    mean: float | None = None
    max: float | None = None
    mouth: dict[str, Any] = dataclasses.field(default_factory=dict)
    per_feature_point: dict[str, Any] = dataclasses.field(default_factory=dict)
    per_region: dict[str, Any] = dataclasses.field(default_factory=dict)
    feature_regions: dict[str, str] = dataclasses.field(default_factory=dict)
    rest_size: float | None = None
    units: str | None = None
    actor: dict[str, Any] | None = None
    ratio: dict[str, Any] = dataclasses.field(default_factory=dict)
    rbf: dict[str, Any] = dataclasses.field(default_factory=dict)
    alignment: dict[str, Any] = dataclasses.field(default_factory=dict)
    cleaning: dict[str, Any] = dataclasses.field(default_factory=dict)
    # how far the mouth feature points' motion reaches over the mesh (pipeline.statistics.reach)
    mouth_reach: dict[str, Any] = dataclasses.field(default_factory=dict)
    # the blend weights' reconstruction error (pipeline.statistics.blendshape.blendshape_figures):
    # None when the corpus chooses no blendshapes deformer; figures None with a reason when the
    # sentence's weights item failed
    blendshapes: dict[str, Any] | None = None
    # The stats item's cache key (everything upstream: parameters, inputs, code versions); the
    # QA regression check compares only rows whose key is equal, i.e. the same inputs made again.
    input_digest: str | None = None
