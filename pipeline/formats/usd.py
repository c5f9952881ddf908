"""USD layers of the corpus: the one module that writes (and reads back) ``pxr`` data.

Layout of one character's published tree (all asset paths inside layers are relative)::

    <character>/usd/rig.usdc                  rig layer: SkelRoot, Skeleton, skinned Mesh
    <character>/usd/sentences/<S>.anim.usdc   animation layer: SkelAnimation, head xform, audio
    <character>/usd/sentences/<S>.usda        sentence stage: sublayers <S>.anim.usdc, ../rig.usdc
    <character>/usd/sentences/<S>.wav         the sentence's audio clip (none: motion only)
    <character>/usd/index.usda                corpus index: variant set "sentence", one payload per variant

Prim paths (identical in the rig and animation layers, so the sentence stage composes them by
sublayering)::

    /<Char>            SkelRoot (kind component); head motion as time-sampled xformOp:transform
    /<Char>/Skel       Skeleton: one root joint per feature point, bind = rest = translate(p_k);
                       joints are the feature point names made valid identifiers
                       (Tf.MakeValidIdentifier, then unique), jointNames the driving markers'
                       labels exactly as the lab's files spell them (the static skull joint: its name)
    /<Char>/Mesh       Mesh bound to /<Char>/Skel (jointIndices / jointWeights primvars)
    /<Char>/Anim       SkelAnimation: translations time-sampled, rotations / scales constant
    /<Char>/Audio      SpatialAudio (nonSpatial, onceFromStartToEnd)
    /<Char>/Baked      optional Mesh with time-sampled points, for consumers without UsdSkel

Why this reproduces the pipeline's deformation ``v_f = v_0 + W d_f``: with a flat skeleton whose
joint k sits at ``p_k`` at bind time and at ``p_k + d_fk`` at frame f, the skinning transform
``M_fk = B_k^-1 T_fk`` is a pure translation by ``d_fk``, so linear blend skinning gives
``sum_k w_vk (v_0 + d_fk) = v_0 + sum_k w_vk d_fk`` for rows of ``W`` that sum to one.

Shapes: ``points (V, 3)`` float32, ``faces (T, 3)`` int, ``joint_indices / joint_weights (V, E)``
(E influences per vertex), ``joint_translations (F, K, 3)`` float32, ``head_pose (F, 4, 4)``
float64 in the column-vector convention (``x_world = head_pose @ x``; USD's row-vector matrices
are its transpose).

Each layer is described by a frozen spec (:class:`RigLayer`, :class:`AnimLayer`,
:class:`SentenceStage`, :class:`IndexStage`) that :func:`rig_layer`, :func:`anim_layer`,
:func:`sentence_stage` and :func:`index_stage` make from the pipeline's arrays (sparse joint
weights, valid and unique joint names) and the ``write_*`` functions write. A joint is a feature
point, or the rig's static skull joint (:data:`pipeline.characters.skinning.STATIC_JOINT`), which
the ``usd_rig`` stage adds when the rig has a rigid region.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pxr import Gf, Kind, Sdf, Tf, Usd, UsdGeom, UsdMedia, UsdSkel, UsdValidation, Vt

__all__ = [
    "ARCS",
    "DEFORMERS",
    "FORMATS",
    "INDEX_VARIANT_SET",
    "RIG_DIR",
    "SENTENCES_DIR",
    "AnimLayer",
    "IndexEntry",
    "IndexStage",
    "RigLayer",
    "SentenceStage",
    "anim_layer",
    "check_deformers",
    "check_displacements",
    "dense_weights",
    "index_stage",
    "joint_tokens",
    "mesh_points",
    "prim_name",
    "read_rig_layer",
    "rig_layer",
    "sentence_stage",
    "skinned_points",
    "sparse_weights",
    "stored_weights",
    "validate",
    "write_anim_layer",
    "write_index_stage",
    "write_rig_layer",
    "write_sentence_stage",
]

FORMATS = frozenset({"usdc", "usda"})
ARCS = frozenset({"payload", "reference"})   # how the index composes a sentence stage
DEFORMERS = frozenset({"skinning", "blendshapes"})   # what moves the mesh in an animation layer
INDEX_VARIANT_SET = "sentence"                 # the index's variant set: one variant per sentence
_UP_AXES = frozenset({"Y", "Z"})

RIG_DIR = ".."                 # the rig layer's folder, seen from the sentences folder
SENTENCES_DIR = "./sentences"  # the sentences folder, seen from the index

SKEL = "Skel"
MESH = "Mesh"
ANIM = "Anim"
AUDIO = "Audio"
BAKED = "Baked"


# ----------------------------------------------------------------------------------- names

def prim_name(name: str) -> str:
    """A valid USD prim / joint name for ``name`` (``Tf.MakeValidIdentifier``)."""
    return Tf.MakeValidIdentifier(str(name))


def joint_tokens(feature_names: Sequence[str]) -> tuple[str, ...]:
    """Unique, valid joint names for the feature points, in order (``(K,)``)."""
    out: list[str] = []
    seen: set[str] = set()
    for name in feature_names:
        base = prim_name(name)
        token, n = base, 1
        while token in seen:
            token, n = f"{base}_{n}", n + 1
        seen.add(token)
        out.append(token)
    return tuple(out)


def sparse_weights(
    weights: np.ndarray, *, max_influences: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Dense ``(V, K)`` weights to UsdSkel's ``(V, E)`` joint indices and weights.

    Parameters
    ----------
    weights : (V, K) ndarray
        Rows sum to one.
    max_influences : int, optional
        Keep the ``E`` largest weights per vertex and renormalise the rows. ``None`` keeps every
        nonzero weight (``E`` = the largest number of nonzeros in a row), which is lossless.

    Returns
    -------
    indices : (V, E) int32
        Joint index per influence, sorted by decreasing weight; padding uses index 0, weight 0.
    values : (V, E) float32
    """
    weights = np.asarray(weights)
    if weights.ndim != 2 or weights.shape[1] < 1:
        raise ValueError(f"`weights` must have shape (V, K), got {weights.shape}")
    if max_influences is not None and max_influences < 1:
        raise ValueError(f"`max_influences` must be >= 1 or None, got {max_influences}")
    nonzero = int((weights != 0).sum(axis=1).max(initial=1))
    e = max(1, nonzero if max_influences is None else min(max_influences, nonzero))
    # stable sort on -w keeps ties in joint order, so the result does not depend on the platform
    order = np.argsort(-weights, axis=1, kind="stable")[:, :e]
    values = np.take_along_axis(weights, order, axis=1).astype(np.float64)
    values[values < 0] = 0.0
    if e < nonzero:
        sums = values.sum(axis=1, keepdims=True)
        values = np.divide(values, sums, out=np.zeros_like(values), where=sums > 0)
    indices = np.where(values > 0, order, 0).astype(np.int32)
    return indices, values.astype(np.float32)


def dense_weights(indices: np.ndarray, values: np.ndarray, n_joints: int) -> np.ndarray:
    """The inverse of :func:`sparse_weights`: ``(V, E)`` indices and weights to ``(V, K)``."""
    indices, values = np.asarray(indices), np.asarray(values)
    if indices.ndim != 2 or values.shape != indices.shape:
        raise ValueError(
            f"`indices` and `values` must both have shape (V, E), got {indices.shape} and "
            f"{values.shape}"
        )
    v, e = indices.shape
    dense = np.zeros((v, n_joints), dtype=np.float32)
    np.add.at(dense, (np.repeat(np.arange(v), e), indices.ravel()), values.ravel())
    return dense


# ------------------------------------------------------------------------------ layer specs

@dataclass(frozen=True)
class RigLayer:
    """Everything the rig layer holds (see the module docstring for prim paths)."""

    character: str                      # root prim name (valid identifier)
    points: np.ndarray                  # (V, 3) float32 rest vertices
    faces: np.ndarray                   # (T, 3) int32
    joints: tuple[str, ...]             # (K,) joint tokens
    joint_positions: np.ndarray         # (K, 3) float64 feature points at rest
    joint_indices: np.ndarray           # (V, E) int32
    joint_weights: np.ndarray           # (V, E) float32
    display_color: tuple[float, float, float] = (0.8, 0.7, 0.6)
    up_axis: str = "Y"
    meters_per_unit: float = 0.01
    metadata: Mapping[str, Any] = field(default_factory=dict)   # customLayerData
    joint_labels: tuple[str, ...] = ()  # (K,) each joint's driving marker label exactly (Skeleton jointNames)
    blend_shapes: tuple[str, ...] = ()  # (S,) BlendShape tokens (the mesh's skel:blendShapes)
    blend_offsets: np.ndarray | None = None   # (S, V, 3) float32 offsets from the rest points


@dataclass(frozen=True)
class AnimLayer:
    """One sentence on one character: joint motion, head motion, audio, sentence metadata."""

    character: str
    fps: float
    joints: tuple[str, ...]             # (K,) same tokens as the rig's skeleton
    joint_translations: np.ndarray      # (F, K, 3) float32: p_k + d_fk
    head_pose: np.ndarray | None        # (F, 4, 4) float64, column-vector convention
    audio_path: str | None              # relative to this layer, e.g. "./S0001.wav"
    audio_end: float                    # time code where the clip ends (starts at 0)
    sentence: str
    text: str
    up_axis: str = "Y"
    meters_per_unit: float = 0.01
    metadata: Mapping[str, Any] = field(default_factory=dict)
    baked_points: np.ndarray | None = None   # (F, V, 3) float32
    faces: np.ndarray | None = None          # (T, 3) int32, needed with baked_points
    blend_shapes: tuple[str, ...] = ()       # (S,) the rig's BlendShape tokens
    blend_weights: np.ndarray | None = None  # (F, S) float32, time-sampled blendShapeWeights


@dataclass(frozen=True)
class SentenceStage:
    """The small stage that plays one sentence: sublayers (strongest first) and timing."""

    character: str
    fps: float
    n_frames: int
    sublayers: tuple[str, ...]          # relative asset paths, strongest first
    up_axis: str = "Y"
    meters_per_unit: float = 0.01
    metadata: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class IndexEntry:
    name: str                           # prim name (valid identifier)
    asset: str                          # relative path of the sentence stage
    text: str
    data: Mapping[str, Any] = field(default_factory=dict)   # prim customData


@dataclass(frozen=True)
class IndexStage:
    """The corpus index: ``/<root>/<prim>`` with a variant set ``sentence``, one variant per entry."""

    root: str
    fps: float
    end_time: float
    entries: tuple[IndexEntry, ...]
    arc: str = "payload"                # "payload" (load on demand) or "reference"
    prim: str = "sentence"              # the prim the variants compose (the character's name)
    default: str = ""                   # the variant selected (the first entry when empty)
    up_axis: str = "Y"
    meters_per_unit: float = 0.01
    metadata: Mapping[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------- layer content from our arrays

def rig_layer(
    rest_vertices: np.ndarray,
    faces: np.ndarray,
    joint_positions: np.ndarray,
    weights: np.ndarray,
    *,
    character: str,
    joint_names: Sequence[str],
    up_axis: str = "Y",
    meters_per_unit: float = 0.01,
    max_influences: int | None = None,
    display_color: Sequence[float] = (0.8, 0.7, 0.6),
    metadata: Mapping[str, Any] | None = None,
    joint_labels: Sequence[str] = (),
    blend_shapes: Sequence[str] = (),
    blend_offsets: np.ndarray | None = None,
) -> RigLayer:
    """The rig layer's content from a rig's arrays (every joint explicit).

    By default every nonzero weight is stored (``E`` = the largest number of nonzero weights of a
    vertex), so UsdSkel deforms exactly like the pipeline's ``v_f = v_0 + W d_f``. With
    ``max_influences`` set lower, the rows are truncated and renormalised; consumers that must
    agree with the layer deform with :func:`stored_weights`.

    Parameters
    ----------
    rest_vertices : (V, 3) ndarray
    faces : (T, 3) int ndarray
    joint_positions : (K, 3) ndarray
        Joint positions at bind and rest time (the feature points, and the static joint if any).
    weights : (V, K) ndarray
        Deformation weights, rows summing to one.
    character : str
        Root prim name (made a valid identifier).
    joint_names : sequence of str, length K
        Joint names (made valid and unique).
    max_influences : int, optional
        Keep this many weights per vertex (``None``: all nonzero ones, lossless).
    joint_labels : sequence of str, length K, optional
        Each joint's driving marker label as the lab spells it (any characters): written as the
        Skeleton's ``jointNames``, beside the identifier-valid ``joints``.
    blend_shapes : sequence of str, length S, optional
        Blendshape names (made valid and unique): ``UsdSkel.BlendShape`` prims under the mesh,
        listed in its ``skel:blendShapes``.
    blend_offsets : (S, V, 3) ndarray, optional
        Each blendshape's offsets from the rest points (stored sparse: the vertices it moves).

    Raises
    ------
    ValueError
        On inconsistent shapes.
    """
    rest_vertices = np.asarray(rest_vertices, dtype=np.float64)
    joint_positions = np.asarray(joint_positions, dtype=np.float64)
    weights = np.asarray(weights)
    faces = np.asarray(faces)
    v = _check_points(rest_vertices, "rest_vertices")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"`faces` must have shape (T, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= v):
        raise ValueError(f"`faces` must index the {v} vertices, got range [{faces.min()}, {faces.max()}]")
    if joint_positions.ndim != 2 or joint_positions.shape[1] != 3:
        raise ValueError(f"`joint_positions` must have shape (K, 3), got {joint_positions.shape}")
    k = joint_positions.shape[0]
    if weights.shape != (v, k):
        raise ValueError(f"`weights` must have shape ({v}, {k}), got {weights.shape}")
    if len(joint_names) != k:
        raise ValueError(f"`joint_names` must have length {k}, got {len(joint_names)}")
    if len(display_color) != 3:
        raise ValueError(f"`display_color` must have 3 components, got {len(display_color)}")
    if joint_labels and len(joint_labels) != k:
        raise ValueError(f"`joint_labels` must have length {k}, got {len(joint_labels)}")
    offsets = None
    if len(blend_shapes) or blend_offsets is not None:
        offsets = np.asarray(blend_offsets, dtype=np.float32)
        if offsets.shape != (len(blend_shapes), v, 3) or not np.isfinite(offsets).all():
            raise ValueError(f"`blend_offsets` must be finite with shape ({len(blend_shapes)}, {v}, 3), "
                             f"got {offsets.shape}")
    indices, values = sparse_weights(weights, max_influences=max_influences)
    return RigLayer(
        character=prim_name(character),
        points=rest_vertices.astype(np.float32),
        faces=faces.astype(np.int32),
        joints=joint_tokens(joint_names),
        joint_positions=joint_positions,
        joint_indices=indices,
        joint_weights=values,
        display_color=(float(display_color[0]), float(display_color[1]), float(display_color[2])),
        up_axis=up_axis,
        meters_per_unit=float(meters_per_unit),
        metadata=dict(metadata or {}),
        joint_labels=tuple(str(x) for x in joint_labels),
        blend_shapes=joint_tokens(blend_shapes) if len(blend_shapes) else (),
        blend_offsets=offsets,
    )


def check_deformers(deformers: Sequence[str]) -> None:
    """ValueError unless ``deformers`` is a non-empty set of :data:`DEFORMERS`."""
    bad = [d for d in deformers if d not in DEFORMERS]
    if not deformers or bad or len(set(deformers)) != len(deformers):
        raise ValueError(f"deformers must be one or both of {', '.join(sorted(DEFORMERS))}, each once; "
                         f"got {list(deformers)}")


def stored_weights(rig: RigLayer) -> np.ndarray:
    """The dense ``(V, K)`` float32 weights the rig layer actually stores."""
    return dense_weights(rig.joint_indices, rig.joint_weights, len(rig.joints))


def anim_layer(
    rig: RigLayer,
    displacements: np.ndarray,
    head_pose: np.ndarray | None,
    *,
    fps: float,
    sentence: str,
    text: str,
    audio_path: str | None,
    audio_duration_s: float = 0.0,
    baked_points: np.ndarray | None = None,
    metadata: Mapping[str, Any] | None = None,
    blend_weights: np.ndarray | None = None,
) -> AnimLayer:
    """The animation layer's content for one sentence.

    Parameters
    ----------
    rig : RigLayer
        The character's rig layer (joints, joint rest positions, stored weights).
    displacements : (F, K, 3) ndarray
        Joint k at frame f sits at ``rig.joint_positions[k] + displacements[f, k]``.
    head_pose : (F, 4, 4) ndarray or None
        Rigid head motion, put on the character's root prim.
    audio_path : str or None
        The WAV clip relative to the layer (e.g. ``"./S0001.wav"``); it starts at frame 0. None:
        no ``UsdMedia.SpatialAudio`` prim (a motion-only sentence has no audio).
    audio_duration_s : float
        Clip length; the SpatialAudio prim ends at ``audio_duration_s * fps``.
    baked_points : (F, V, 3) ndarray, optional
        Also write these deformed points, time-sampled, on a plain mesh (for consumers without
        UsdSkel: deform with :func:`stored_weights` so they agree with the skinned mesh).
    blend_weights : (F, S) ndarray, optional
        Per-frame weights of the rig's blendshapes (``rig.blend_shapes``), written as the
        SkelAnimation's time-sampled ``blendShapeWeights``.

    Raises
    ------
    ValueError
        On inconsistent shapes or a non-positive ``fps``.
    """
    d = check_displacements(displacements, len(rig.joints))
    n = d.shape[0]
    if head_pose is not None and np.shape(head_pose) != (n, 4, 4):
        raise ValueError(f"`head_pose` must have shape ({n}, 4, 4), got {np.shape(head_pose)}")
    if not fps > 0:
        raise ValueError(f"`fps` must be > 0, got {fps}")
    translations = (np.asarray(rig.joint_positions, dtype=np.float64)[None] + d).astype(np.float32)
    bw = None
    if blend_weights is not None:
        bw = np.asarray(blend_weights, dtype=np.float32)
        if not rig.blend_shapes:
            raise ValueError("`blend_weights` given, but the rig layer has no blendshapes")
        if bw.shape != (n, len(rig.blend_shapes)) or not np.isfinite(bw).all():
            raise ValueError(f"`blend_weights` must be finite with shape ({n}, {len(rig.blend_shapes)}), "
                             f"got {bw.shape}")
    return AnimLayer(
        character=rig.character,
        fps=float(fps),
        joints=rig.joints,
        joint_translations=translations,
        head_pose=None if head_pose is None else np.asarray(head_pose, dtype=np.float64),
        audio_path=audio_path,
        audio_end=float(audio_duration_s) * float(fps),
        sentence=str(sentence),
        text=str(text),
        up_axis=rig.up_axis,
        meters_per_unit=rig.meters_per_unit,
        metadata=dict(metadata or {}),
        baked_points=baked_points,
        faces=rig.faces if baked_points is not None else None,
        blend_shapes=rig.blend_shapes if bw is not None else (),
        blend_weights=bw,
    )


def check_displacements(displacements: np.ndarray, k: int) -> np.ndarray:
    """``displacements`` as float64, or ValueError unless it has shape ``(F, k, 3)``, F >= 1."""
    d = np.asarray(displacements, dtype=np.float64)
    if d.ndim != 3 or d.shape[1:] != (k, 3) or d.shape[0] < 1:
        raise ValueError(f"`displacements` must have shape (F, {k}, 3), got {d.shape}")
    return d


def sentence_stage(anim: AnimLayer, *, anim_file: str, rig_file: str) -> SentenceStage:
    """The stage that composes ``anim_file`` (stronger) over ``rig_file``, both relative."""
    return SentenceStage(
        character=anim.character,
        fps=anim.fps,
        n_frames=int(anim.joint_translations.shape[0]),
        sublayers=(anim_file, rig_file),
        up_axis=anim.up_axis,
        meters_per_unit=anim.meters_per_unit,
        metadata={"sentence": anim.sentence, "text": anim.text, **anim.metadata},
    )


def index_stage(
    sentences: Sequence[Mapping[str, Any]],
    *,
    character: str,
    arc: str = "payload",
    up_axis: str = "Y",
    meters_per_unit: float = 0.01,
) -> IndexStage:
    """The index stage's content: one prim whose variant set ``sentence`` holds one variant per
    sentence, sorted by sentence id, the first selected.

    A DCC opening the index composes one sentence (the selected variant's payload), not the
    whole corpus stacked at the origin; switching the variant (usdview's Metadata tab, a
    session-layer ``variants = {string sentence = "S0042"}``) plays another.

    Parameters
    ----------
    sentences : sequence of mappings
        One per sentence, with ``sentence``, ``text``, ``fps``, ``n_frames`` and ``stage`` (the
        sentence stage's file name in the sentences folder); ``take`` if known.
    character : str
    arc : {"payload", "reference"}
        What each variant holds; a payload also lets a DCC open the index unloaded.

    Raises
    ------
    ValueError
        If there are no sentences, a sentence is listed twice, or the frame rates differ (a
        stage has a single timeCodesPerSecond).
    """
    if arc not in ARCS:
        raise ValueError(f"`arc` must be one of {sorted(ARCS)}, got {arc!r}")
    if not sentences:
        raise ValueError("`sentences` must hold at least one sentence, got none")
    rows = sorted(sentences, key=lambda s: str(s["sentence"]))
    ids = [str(s["sentence"]) for s in rows]
    names = [prim_name(i) for i in ids]
    if len(set(names)) != len(names):
        raise ValueError(f"`sentences` lists a sentence twice: {sorted(ids)}")
    rates = {float(s["fps"]) for s in rows}
    if len(rates) != 1:
        raise ValueError(f"`sentences` must share one fps, got {sorted(rates)}")
    entries = tuple(
        IndexEntry(
            name=name,
            asset=f"{SENTENCES_DIR}/{s['stage']}",
            text=str(s.get("text", "")),
            data={"sentence": str(s["sentence"]), "take": str(s.get("take") or ""), "frames": int(s["n_frames"])},
        )
        for name, s in zip(names, rows, strict=True)
    )
    return IndexStage(
        root=prim_name(f"{character}_corpus"),
        fps=rates.pop(),
        end_time=float(max(int(s["n_frames"]) for s in rows) - 1),
        entries=entries,
        arc=arc,
        prim=prim_name(character),
        default=entries[0].name,
        up_axis=up_axis,
        meters_per_unit=float(meters_per_unit),
        metadata={"character": character, "sentences": len(entries), "variant_set": INDEX_VARIANT_SET},
    )


# ---------------------------------------------------------------------------------- writers

def write_rig_layer(path: str | Path, rig: RigLayer) -> Path:
    """Write the rig layer to ``path`` (format from the extension: .usdc or .usda)."""
    v = _check_points(rig.points, "rig.points")
    k = len(rig.joints)
    faces = np.asarray(rig.faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"`rig.faces` must have shape (T, 3), got {faces.shape}")
    pos = np.asarray(rig.joint_positions, dtype=np.float64)
    if pos.shape != (k, 3):
        raise ValueError(f"`rig.joint_positions` must have shape ({k}, 3), got {pos.shape}")
    idx, wts = np.asarray(rig.joint_indices), np.asarray(rig.joint_weights)
    if idx.ndim != 2 or idx.shape[0] != v or wts.shape != idx.shape:
        raise ValueError(
            f"`rig.joint_indices` and `rig.joint_weights` must both have shape ({v}, E), "
            f"got {idx.shape} and {wts.shape}"
        )

    def author(stage: Usd.Stage) -> None:
        layer = stage.GetRootLayer()
        _layer_metadata(layer, rig.character, rig.up_axis, rig.meters_per_unit, rig.metadata)
        root = UsdSkel.Root.Define(stage, f"/{rig.character}")
        Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.component)

        skel = UsdSkel.Skeleton.Define(stage, f"/{rig.character}/{SKEL}")
        skel.CreateJointsAttr(Vt.TokenArray(list(rig.joints)))
        if rig.joint_labels:   # the labels exactly; joints must be valid path names
            skel.CreateJointNamesAttr(Vt.TokenArray(list(rig.joint_labels)))
        xforms = Vt.Matrix4dArray([_translate(p) for p in pos])
        skel.CreateBindTransformsAttr(xforms)
        skel.CreateRestTransformsAttr(xforms)

        mesh = UsdGeom.Mesh.Define(stage, f"/{rig.character}/{MESH}")
        points = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(rig.points, dtype=np.float32))
        mesh.CreatePointsAttr(points)
        mesh.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(points))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(
            Vt.IntArray.FromNumpy(np.ascontiguousarray(faces, dtype=np.int32).ravel())
        )
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
            Vt.Vec3fArray([Gf.Vec3f(*map(float, rig.display_color))])
        )
        binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
        e = idx.shape[1]
        binding.CreateJointIndicesPrimvar(False, e).Set(
            Vt.IntArray.FromNumpy(np.ascontiguousarray(idx, dtype=np.int32).ravel())
        )
        binding.CreateJointWeightsPrimvar(False, e).Set(
            Vt.FloatArray.FromNumpy(np.ascontiguousarray(wts, dtype=np.float32).ravel())
        )
        binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))
        if rig.blend_shapes:
            _author_blend_shapes(stage, mesh, binding, rig.blend_shapes, np.asarray(rig.blend_offsets))

    return _write_layer(path, author)


def _author_blend_shapes(stage: Usd.Stage, mesh: UsdGeom.Mesh, binding: UsdSkel.BindingAPI,
                         names: Sequence[str], offsets: np.ndarray) -> None:
    """``UsdSkel.BlendShape`` children of the mesh, each with the points it moves (sparse
    ``pointIndices`` unless it moves every point), bound in the mesh's ``skel:blendShapes``."""
    paths = []
    for name, off in zip(names, offsets, strict=True):
        shape = UsdSkel.BlendShape.Define(stage, mesh.GetPath().AppendChild(name))
        moved = np.flatnonzero(np.any(off != 0.0, axis=1)).astype(np.int32)
        if moved.size == len(off):
            shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(off, dtype=np.float32)))
        else:
            shape.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(off[moved], dtype=np.float32)))
            shape.CreatePointIndicesAttr(Vt.IntArray.FromNumpy(moved))
        paths.append(shape.GetPath())
    binding.CreateBlendShapesAttr(Vt.TokenArray(list(names)))
    binding.CreateBlendShapeTargetsRel().SetTargets(paths)


def write_anim_layer(path: str | Path, anim: AnimLayer) -> Path:
    """Write one sentence's animation layer (overs on the rig's prims plus new prims)."""
    k = len(anim.joints)
    tr = np.asarray(anim.joint_translations)
    if tr.ndim != 3 or tr.shape[1:] != (k, 3) or tr.shape[0] < 1:
        raise ValueError(f"`anim.joint_translations` must have shape (F, {k}, 3), got {tr.shape}")
    n = tr.shape[0]
    if anim.head_pose is not None and np.shape(anim.head_pose) != (n, 4, 4):
        raise ValueError(
            f"`anim.head_pose` must have shape ({n}, 4, 4), got {np.shape(anim.head_pose)}"
        )
    if anim.fps <= 0:
        raise ValueError(f"`anim.fps` must be > 0, got {anim.fps}")
    if anim.blend_weights is not None and np.shape(anim.blend_weights) != (n, len(anim.blend_shapes)):
        raise ValueError(f"`anim.blend_weights` must have shape ({n}, {len(anim.blend_shapes)}), "
                         f"got {np.shape(anim.blend_weights)}")
    baked = None
    if anim.baked_points is not None:
        baked = np.asarray(anim.baked_points, dtype=np.float32)
        if baked.ndim != 3 or baked.shape[0] != n or baked.shape[2] != 3:
            raise ValueError(
                f"`anim.baked_points` must have shape ({n}, V, 3), got {baked.shape}"
            )
        if anim.faces is None:
            raise ValueError("`anim.faces` (T, 3) is required with `anim.baked_points`")
    root_path = f"/{anim.character}"
    data = {"sentence": anim.sentence, "text": anim.text, **anim.metadata}

    def author(stage: Usd.Stage) -> None:
        layer = stage.GetRootLayer()
        _layer_metadata(layer, anim.character, anim.up_axis, anim.meters_per_unit, data)
        _layer_timing(layer, anim.fps, n - 1)
        # Defining the children below makes the root a typeless ``def`` in this layer; the rig
        # layer's ``def SkelRoot`` gives it its type once composed. Kept so, the layer opened
        # alone still shows (and the validators still check) its animation and audio prims.
        root = stage.OverridePrim(root_path)
        if anim.head_pose is not None:
            op = UsdGeom.Xformable(root).AddTransformOp()
            for f, m in enumerate(np.asarray(anim.head_pose, dtype=np.float64)):
                op.Set(Gf.Matrix4d(m.T.tolist()), float(f))

        skel = stage.OverridePrim(f"{root_path}/{SKEL}")
        UsdSkel.BindingAPI.Apply(skel).CreateAnimationSourceRel().SetTargets(
            [Sdf.Path(f"{root_path}/{ANIM}")]
        )

        sa = UsdSkel.Animation.Define(stage, f"{root_path}/{ANIM}")
        sa.GetPrim().SetCustomData({"sentence": anim.sentence, "text": anim.text})
        sa.CreateJointsAttr(Vt.TokenArray(list(anim.joints)))
        sa.CreateRotationsAttr(Vt.QuatfArray([Gf.Quatf(1.0)] * k))
        sa.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1.0, 1.0, 1.0)] * k))
        attr = sa.CreateTranslationsAttr()
        tr32 = np.ascontiguousarray(tr, dtype=np.float32)
        for f in range(n):
            attr.Set(Vt.Vec3fArray.FromNumpy(tr32[f]), float(f))
        if anim.blend_weights is not None:
            sa.CreateBlendShapesAttr(Vt.TokenArray(list(anim.blend_shapes)))
            bw_attr = sa.CreateBlendShapeWeightsAttr()
            bw = np.ascontiguousarray(anim.blend_weights, dtype=np.float32)
            for f in range(n):
                bw_attr.Set(Vt.FloatArray.FromNumpy(bw[f]), float(f))

        if anim.audio_path is not None:
            audio = UsdMedia.SpatialAudio.Define(stage, f"{root_path}/{AUDIO}")
            audio.CreateFilePathAttr(Sdf.AssetPath(anim.audio_path))
            audio.CreateAuralModeAttr(UsdMedia.Tokens.nonSpatial)
            audio.CreatePlaybackModeAttr(UsdMedia.Tokens.onceFromStartToEnd)
            audio.CreateStartTimeAttr(Sdf.TimeCode(0.0))
            audio.CreateEndTimeAttr(Sdf.TimeCode(float(anim.audio_end)))
            audio.CreateMediaOffsetAttr(0.0)

        if baked is not None:
            faces = np.ascontiguousarray(anim.faces, dtype=np.int32)
            mesh = UsdGeom.Mesh.Define(stage, f"{root_path}/{BAKED}")
            mesh.CreateFaceVertexCountsAttr(
                Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32))
            )
            mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.ravel()))
            mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            pts, ext = mesh.CreatePointsAttr(), mesh.CreateExtentAttr()
            for f in range(n):
                p = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(baked[f]))
                pts.Set(p, float(f))
                ext.Set(UsdGeom.PointBased.ComputeExtent(p), float(f))

    return _write_layer(path, author)


def write_sentence_stage(path: str | Path, spec: SentenceStage) -> Path:
    """Write the small stage that sublayers the animation layer over the rig layer."""
    if spec.n_frames < 1:
        raise ValueError(f"`spec.n_frames` must be >= 1, got {spec.n_frames}")

    # Sdf only: a stage on this layer would compose (open) the sublayers, which are not beside
    # it until the tree is published, and would read the whole rig for nothing
    def author(layer: Sdf.Layer) -> None:
        _layer_metadata(layer, spec.character, spec.up_axis, spec.meters_per_unit, spec.metadata)
        _layer_timing(layer, spec.fps, spec.n_frames - 1)
        layer.subLayerPaths = list(spec.sublayers)

    return _write_layer(path, author, compose=False)


def write_index_stage(path: str | Path, spec: IndexStage) -> Path:
    """Write the corpus index: ``/<root>/<prim>``, whose variant set ``sentence`` holds one
    variant per entry, each a payload (or reference) of the sentence stage with the sentence's
    text as the prim's documentation and customData."""
    if spec.arc not in ARCS:
        raise ValueError(f"`spec.arc` must be one of {sorted(ARCS)}, got {spec.arc!r}")
    if not spec.entries:
        raise ValueError("`spec.entries` must hold at least one sentence, got none")
    default = spec.default or spec.entries[0].name
    if default not in {e.name for e in spec.entries}:
        raise ValueError(f"`spec.default` {default!r} is not one of the entries")

    def author(stage: Usd.Stage) -> None:
        layer = stage.GetRootLayer()
        _layer_metadata(layer, spec.root, spec.up_axis, spec.meters_per_unit, spec.metadata)
        _layer_timing(layer, spec.fps, spec.end_time)
        root = UsdGeom.Xform.Define(stage, f"/{spec.root}")
        Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.assembly)
        prim = stage.DefinePrim(f"/{spec.root}/{spec.prim}")
        variants = prim.GetVariantSets().AddVariantSet(INDEX_VARIANT_SET)
        for entry in spec.entries:
            variants.AddVariant(entry.name)
            variants.SetVariantSelection(entry.name)
            with variants.GetVariantEditContext():
                if spec.arc == "payload":
                    prim.GetPayloads().AddPayload(entry.asset)
                else:
                    prim.GetReferences().AddReference(entry.asset)
                prim.SetDocumentation(entry.text)
                prim.SetCustomData({"text": entry.text, **entry.data})
        variants.SetVariantSelection(default)

    return _write_layer(path, author)


# ---------------------------------------------------------------------------------- readers

def read_rig_layer(path: str | Path) -> RigLayer:
    """Read back a layer written by :func:`write_rig_layer` (the inverse, up to dtypes)."""
    layer = Sdf.Layer.FindOrOpen(str(path))
    if layer is None:
        raise OSError(f"USD could not open {path}")
    stage = Usd.Stage.Open(layer, Usd.Stage.LoadNone)
    character = layer.defaultPrim
    skel = UsdSkel.Skeleton.Get(stage, f"/{character}/{SKEL}")
    mesh = UsdGeom.Mesh.Get(stage, f"/{character}/{MESH}")
    if not skel or not mesh:
        raise ValueError(f"{path} is not a rig layer: no /{character}/{SKEL} or {MESH}")
    joints = tuple(str(j) for j in skel.GetJointsAttr().Get())
    bind = np.array(skel.GetBindTransformsAttr().Get(), dtype=np.float64).reshape(-1, 4, 4)
    binding = UsdSkel.BindingAPI(mesh.GetPrim())
    idx_pv, wts_pv = binding.GetJointIndicesPrimvar(), binding.GetJointWeightsPrimvar()
    e = idx_pv.GetElementSize()
    color = mesh.GetDisplayColorPrimvar().Get()
    shapes, offsets = _read_blend_shapes(stage, binding, len(mesh.GetPointsAttr().Get()))
    return RigLayer(
        character=character,
        points=np.array(mesh.GetPointsAttr().Get(), dtype=np.float32),
        faces=np.array(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int32).reshape(-1, 3),
        joints=joints,
        joint_positions=bind[:, 3, :3].copy(),
        joint_indices=np.array(idx_pv.Get(), dtype=np.int32).reshape(-1, e),
        joint_weights=np.array(wts_pv.Get(), dtype=np.float32).reshape(-1, e),
        display_color=(float(color[0][0]), float(color[0][1]), float(color[0][2]))
        if color
        else (0.8, 0.7, 0.6),
        up_axis=str(UsdGeom.GetStageUpAxis(stage)),
        meters_per_unit=float(UsdGeom.GetStageMetersPerUnit(stage)),
        metadata=dict(layer.customLayerData),
        joint_labels=tuple(str(j) for j in (skel.GetJointNamesAttr().Get() or ())),
        blend_shapes=shapes,
        blend_offsets=offsets,
    )


def _read_blend_shapes(stage: Usd.Stage, binding: UsdSkel.BindingAPI, v: int
                       ) -> tuple[tuple[str, ...], np.ndarray | None]:
    """The mesh's blendshape tokens and dense ``(S, V, 3)`` offsets (None without any)."""
    names = tuple(str(t) for t in (binding.GetBlendShapesAttr().Get() or ()))
    if not names:
        return (), None
    targets = binding.GetBlendShapeTargetsRel().GetTargets()
    offsets = np.zeros((len(names), v, 3), np.float32)
    for i, target in enumerate(targets):
        shape = UsdSkel.BlendShape(stage.GetPrimAtPath(target))
        off = np.array(shape.GetOffsetsAttr().Get(), dtype=np.float32).reshape(-1, 3)
        idx = shape.GetPointIndicesAttr().Get()
        offsets[i][np.array(idx, dtype=np.int64) if idx else slice(None)] = off
    return names, offsets


def validate(path: str | Path) -> list[dict[str, str]]:
    """Run every registered ``UsdValidation`` validator on the stage at ``path``.

    Returns findings (``type``, ``name``, ``message``), errors and warnings alike; an empty
    list means the stage passes. Composition errors are reported by the validators too.
    """
    stage = Usd.Stage.Open(str(path))
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    return [
        {
            "type": str(e.GetType()).rsplit(".", 1)[-1],
            "name": str(e.GetName()),
            "message": e.GetMessage(),
        }
        for e in errors
        if not e.HasNoError()
    ]


def skinned_points(path: str | Path, mesh_path: str, *, times: Sequence[float]) -> np.ndarray:
    """Points of ``mesh_path`` deformed by UsdSkel at each time: ``(len(times), V, 3)`` float32.

    Uses ``UsdSkel.Cache`` and the mesh's skinning query; a mesh with blendshapes gets them first
    (UsdSkel's order: blendshapes on the rest points, then skinning), from the animation's
    ``blendShapeWeights`` through UsdSkel's ``BlendShapeQuery``. Points come out in the mesh's local
    space (the mesh and the skeleton share a parent with an identity transform in our layout).
    """
    stage = Usd.Stage.Open(str(path))
    mesh = stage.GetPrimAtPath(mesh_path)
    if not mesh:
        raise ValueError(f"`mesh_path` {mesh_path!r} is not a prim of {path}")
    root = UsdSkel.Root.Find(mesh)
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    out = []
    for binding in cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate):
        skel_query = cache.GetSkelQuery(binding.GetSkeleton())
        for query in binding.GetSkinningTargets():
            if query.GetPrim().GetPath() != mesh.GetPath():
                continue
            points_attr = UsdGeom.Mesh(mesh).GetPointsAttr()
            blend = _BlendShapes(query, skel_query) if query.HasBlendShapes() else None
            for t in times:
                xforms = skel_query.ComputeSkinningTransforms(t)
                points = points_attr.Get(t)
                if blend is not None:
                    points = blend.apply(points, t)
                if not query.ComputeSkinnedPoints(xforms, points, t):
                    raise RuntimeError(f"UsdSkel could not skin {mesh_path} at time {t}")
                out.append(np.array(points, dtype=np.float32))
            return np.stack(out)
    raise ValueError(f"{mesh_path} in {path} is not skinned by any skeleton")


class _BlendShapes:
    """UsdSkel's own blendshape evaluation of one skinned mesh: the animation's weights remapped
    to the mesh's shapes (``GetBlendShapeMapper``), split into sub-shapes and applied by
    ``UsdSkel.BlendShapeQuery.ComputeDeformedPoints``."""

    def __init__(self, query: UsdSkel.SkinningQuery, skel_query: UsdSkel.SkeletonQuery) -> None:
        self.query, self.anim = query, skel_query.GetAnimQuery()
        self.shapes = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(query.GetPrim()))
        self.point_indices = self.shapes.ComputeBlendShapePointIndices()
        self.offsets = self.shapes.ComputeSubShapePointOffsets()

    def apply(self, points: Vt.Vec3fArray, t: float) -> Vt.Vec3fArray:
        weights = self.anim.ComputeBlendShapeWeights(t) if self.anim else Vt.FloatArray()
        if not len(weights):
            return points
        mesh_weights = self.query.GetBlendShapeMapper().Remap(weights)
        sub, shape_idx, sub_idx = self.shapes.ComputeSubShapeWeights(mesh_weights)
        points = Vt.Vec3fArray(points)
        if not self.shapes.ComputeDeformedPoints(sub, shape_idx, sub_idx, self.point_indices, self.offsets,
                                                 points):
            raise RuntimeError(f"UsdSkel could not apply the blendshapes of {self.query.GetPrim().GetPath()}")
        return points


def mesh_points(path: str | Path, mesh_path: str, *, times: Sequence[float]) -> np.ndarray:
    """The authored points of ``mesh_path`` at each time, ``(len(times), V, 3)`` float32."""
    stage = Usd.Stage.Open(str(path))
    attr = UsdGeom.Mesh(stage.GetPrimAtPath(mesh_path)).GetPointsAttr()
    return np.stack([np.array(attr.Get(t), dtype=np.float32) for t in times])


# --------------------------------------------------------------------------------- helpers

def _check_points(points: np.ndarray, name: str) -> int:
    shape = np.shape(points)
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(f"`{name}` must have shape (V, 3), got {shape}")
    return int(shape[0])


def _translate(p: np.ndarray) -> Gf.Matrix4d:
    m = Gf.Matrix4d(1.0)
    m.SetTranslateOnly(Gf.Vec3d(*map(float, p)))
    return m


def _layer_metadata(
    layer: Sdf.Layer,
    default_prim: str,
    up_axis: str,
    meters_per_unit: float,
    metadata: Mapping[str, Any],
) -> None:
    if up_axis not in _UP_AXES:
        raise ValueError(f"`up_axis` must be one of {sorted(_UP_AXES)}, got {up_axis!r}")
    if not meters_per_unit > 0:
        raise ValueError(f"`meters_per_unit` must be > 0, got {meters_per_unit}")
    layer.pseudoRoot.SetInfo(UsdGeom.Tokens.upAxis, up_axis)
    layer.pseudoRoot.SetInfo(UsdGeom.Tokens.metersPerUnit, float(meters_per_unit))
    layer.defaultPrim = default_prim
    if metadata:
        layer.customLayerData = {str(k): v for k, v in metadata.items()}


def _layer_timing(layer: Sdf.Layer, fps: float, end_time: float) -> None:
    layer.timeCodesPerSecond = float(fps)
    layer.framesPerSecond = float(fps)
    layer.startTimeCode = 0.0
    layer.endTimeCode = float(end_time)


def _write_layer(path: str | Path, author: Any, *, compose: bool = True) -> Path:
    """Author a new layer, save it beside ``path``, rename it into place.

    ``author`` gets a stage on the layer (payloads unloaded), or with ``compose=False`` the bare
    ``Sdf.Layer``. The temporary name keeps the extension: USD picks the file format from it.
    """
    path = Path(path)
    fmt = path.suffix.lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"`path` must end in one of {sorted(FORMATS)}, got {path.name!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex}.part{path.suffix}")
    try:
        layer = Sdf.Layer.CreateNew(str(tmp))
        if layer is None:
            raise OSError(f"USD could not create {tmp}")
        stage = Usd.Stage.Open(layer, Usd.Stage.LoadNone) if compose else None
        author(stage if compose else layer)
        with Tf.DiagnosticTrap() as trap:
            saved = layer.Save()
            # SpatialAudio's timecode-valued start / end need crate 0.9; USD upgrades the file
            # and says so once per file. Expected, so not worth a line in every worker's log.
            trap.EraseMatching(lambda d: "Upgrading crate file" in d.commentary)
        if not saved:
            raise OSError(f"USD could not save {tmp}")
        del stage, layer
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
