"""A character's blendshape targets: Chuang and Bregler's basis from the actor, retargeted.

Shapes: ``displacements (F, K, 3)`` the K driving markers' head-frame displacements from the
take's neutral (mm); ``basis (S, K, 3)`` the S shapes in the space the weights are solved in;
``offsets (S, V, 3)`` the targets on the character's mesh (character units, from the rest mesh).

Two kinds of target set (:class:`TargetSet` ``space``):

- ``"actor"``, **generated** (course notes ``003_*``, "Chuang and Bregler [4]"): the basis is the
  actor's own performance frames with the smallest and largest projection on the leading
  principal components of the driving markers' motion
  (:func:`pipeline.characters.blendshapes.choose_basis`), over every take of the corpus or a
  declared range-of-motion take (:func:`actor_basis`); each target is that frame retargeted onto
  the character through the existing rig: the multiquadric RBF map fitted on the frame's own take
  neutral, then feature-point skinning (:func:`retarget_basis`). A sentence's weights are solved
  from its head-stabilised driving markers against the actor basis (mm), and drive the targets.
  A user's sculpt may replace any target's offsets (the weights do not change: they are the
  actor's).
- ``"character"``, **from the character's files** (glTF morph targets, USD BlendShapes, a folder of
  OBJ targets): no actor frame belongs to a target, so the weights are solved in character space,
  from the sentence's retargeted feature-point displacements against the targets' offsets at the
  feature points' vertices (:func:`character_basis`).

Shape ids are ``pcNN_min`` / ``pcNN_max`` (generated) or the file's target names; a character
manifest's ``blendshapes.names`` exports a shape under another name, e.g. one of ARKit's 52
(:data:`ARKIT_NAMES`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.characters.blendshapes import choose_basis
from pipeline.characters.retargeting import RetargetParams, retarget_clip
from pipeline.characters.skinning import deform
from pipeline.params import param

__all__ = ["ARKIT_NAMES", "MAX_BASIS_CONDITION", "TARGET_SUFFIXES", "BlendshapeParams", "TargetSet", "actor_basis",
           "basis_problem", "blendshape_files", "character_basis", "driving_displacements", "export_names",
           "replace_targets", "retarget_basis", "solvable", "vertex_error"]

# ARKit's ARFaceAnchor.BlendShapeLocation names, in Apple's documentation order.
ARKIT_NAMES = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
    "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight", "jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose",
    "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight",
    "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft",
    "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft", "noseSneerRight", "tongueOut",
)

TARGET_SUFFIXES = (".obj", ".ply")   # a folder of targets: these files, one shape each
MAX_BASIS_CONDITION = 1e6            # above it, the shapes are too alike at the feature points to tell apart


@dataclass(frozen=True)
class BlendshapeParams(RetargetParams):
    """Parameters of the ``blendshapes`` stage: the basis size and source, and the RBF settings
    the generated targets are retargeted with (the ``retarget`` stage's, set both alike)."""

    shapes: int = param(24, help="generated basis size: the min and max frames of the leading ceil(shapes/2) "
                                 "principal components", min=1)
    basis_take: str | None = param(None, help="a range-of-motion take the basis is chosen from; null: every take "
                                              "of the corpus")


@dataclass(frozen=True)
class TargetSet:
    """A character's blendshapes: the solve basis and the mesh targets, shape by shape.

    Attributes
    ----------
    basis : (S, K, 3) ndarray
        ``"actor"``: the driving markers' displacements of each basis frame (mm, head frame);
        ``"character"``: the targets' offsets at the feature points' vertices (character units).
    offsets : (S, V, 3) ndarray
        Each target's offsets from the rest mesh.
    ids : tuple of str
        Shape ids (``pc01_max``, or the file's target names).
    sources : tuple of str
        Where each target came from (``T001 frame 412``, a sculpt's file, the mesh file).
    space : str
        ``"actor"`` or ``"character"``.
    """

    basis: np.ndarray
    offsets: np.ndarray
    ids: tuple[str, ...]
    sources: tuple[str, ...]
    space: str


@dataclass(frozen=True)
class ActorBasis:
    """The generated basis before retargeting: per shape its displacements, its take's neutral
    driving markers (the RBF map's source), its id and where it came from."""

    displacements: np.ndarray    # (S, K, 3) mm
    neutrals: np.ndarray         # (S, K, 3) mm
    ids: tuple[str, ...]
    sources: tuple[str, ...]


def blendshape_files(doc: Mapping[str, Any], manifest: Path) -> list[Path]:
    """The files a character manifest's ``blendshapes`` section names (resolved, sorted): the
    targets folder's OBJ/PLY files and every ``replace`` sculpt; none without the section or
    for ``targets: generated | mesh``."""
    section = doc.get("blendshapes") or {}
    files: set[Path] = set()
    targets = section.get("targets")
    if isinstance(targets, str) and targets not in ("generated", "mesh"):
        folder = (manifest.parent / targets).resolve()
        if folder.is_dir():
            files.update(p for p in folder.iterdir() if p.suffix.lower() in TARGET_SUFFIXES)
    for value in (section.get("replace") or {}).values():
        if isinstance(value, str):
            files.add((manifest.parent / value).resolve())
    return sorted(files)


def driving_displacements(face: np.ndarray, neutral_face: np.ndarray, labels: Sequence[str],
                          markers: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """``(F, K, 3)`` the driving markers' displacements from the neutral (NaN kept), and the
    neutral's driving markers ``(K, 3)``.

    Raises
    ------
    ValueError
        A driving marker is not in ``labels``, or the neutral lacks one.
    """
    index = {label: i for i, label in enumerate(labels)}
    missing = [m for m in markers if m not in index]
    if missing:
        raise ValueError(f"the take lacks the driving markers {missing[:5]}")
    cols = [index[m] for m in markers]
    neutral = np.asarray(neutral_face, dtype=np.float64)[cols]
    if not np.isfinite(neutral).all():
        raise ValueError("the take's neutral frame lacks driving markers")
    return np.asarray(face, dtype=np.float64)[:, cols] - neutral[None], neutral


def actor_basis(performances: Sequence[tuple[str, np.ndarray, np.ndarray]], shapes: int) -> ActorBasis:
    """Chuang and Bregler's basis over several takes.

    Parameters
    ----------
    performances : sequence of (take id, displacements (F, K, 3), neutral (K, 3))
        Each take's driving-marker displacements (:func:`driving_displacements`) and neutral.
    shapes : int
        Basis size (see :func:`pipeline.characters.blendshapes.choose_basis`).

    Raises
    ------
    ValueError
        No take, disagreeing marker counts, or fewer complete frames than shapes.
    """
    if not performances:
        raise ValueError("no take to choose the blendshape basis from")
    k = {np.shape(d)[1] for _, d, _ in performances}
    if len(k) != 1:
        raise ValueError(f"the takes have different driving-marker counts: {sorted(k)}")
    x = np.concatenate([np.asarray(d, dtype=np.float64) for _, d, _ in performances])
    owner = np.concatenate([np.full(len(d), i) for i, (_, d, _) in enumerate(performances)])
    first = np.cumsum([0] + [len(d) for _, d, _ in performances])
    complete = int(np.isfinite(x).all(axis=(1, 2)).sum())
    if complete < shapes:
        raise ValueError(f"{shapes} shapes asked, but the takes have only {complete} frames with every driving "
                         "marker")
    choice = choose_basis(x, shapes)
    ids, sources = [], []
    for n, frame in enumerate(choice.frames):
        take = int(owner[frame])
        end = "max" if n % 2 or (n == shapes - 1 and shapes % 2) else "min"   # an odd k's last PC: its max only
        ids.append(f"pc{n // 2 + 1:02d}_{end}")
        sources.append(f"take {performances[take][0]} frame {int(frame - first[take])}")
    neutrals = np.stack([np.asarray(performances[int(owner[f])][2], dtype=np.float64) for f in choice.frames])
    return ActorBasis(x[choice.frames], neutrals, tuple(ids), tuple(sources))


def retarget_basis(basis: ActorBasis, rest_vertices: np.ndarray, feature_points: np.ndarray,
                   weights: np.ndarray, feature_markers: Sequence[str],
                   params: RetargetParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Each basis frame on the character: ``(offsets (S, V, 3) float32, feature displacements (S, K, 3))``.

    Every frame goes through :func:`pipeline.characters.retargeting.retarget_clip` with the RBF
    map fitted on its own take's neutral (as the ``retarget`` stage maps that take's sentences),
    then :func:`pipeline.characters.skinning.deform` with the rig's weights (the static skull's
    share stays at rest). Frames of one take share one fit.
    """
    params = params or RetargetParams()
    s = basis.displacements.shape[0]
    feature = np.empty((s, len(feature_markers), 3))
    groups: dict[bytes, list[int]] = {}
    for i in range(s):
        groups.setdefault(basis.neutrals[i].tobytes(), []).append(i)
    for rows in groups.values():
        neutral = basis.neutrals[rows[0]]
        res = retarget_clip(neutral[None] + basis.displacements[rows], neutral, list(feature_markers),
                            feature_points, feature_markers, kernel=params.kernel, epsilon=params.epsilon,
                            polynomial=params.polynomial, max_condition=params.max_condition)
        feature[rows] = res.displacements
    rest = np.asarray(rest_vertices, dtype=np.float32)
    offsets = deform(rest, weights, feature) - rest[None]
    return offsets, feature


def character_basis(offsets: np.ndarray, feature_vertex: np.ndarray) -> np.ndarray:
    """``(S, K, 3)`` the targets' offsets at the feature points' vertices: the basis a sentence's
    retargeted feature-point displacements are solved against (space ``"character"``). A target
    that moves none of the feature points (an eye-look or tongue shape: the markers cannot see
    it) has an all-zero row: :func:`solvable` leaves it out of the solve, at weight 0."""
    return np.asarray(offsets, dtype=np.float64)[:, np.asarray(feature_vertex)]


def solvable(basis: np.ndarray) -> np.ndarray:
    """``(S,)`` bool: the shapes that move at least one of the basis's points."""
    b = np.asarray(basis)
    return (np.abs(b.reshape(b.shape[0], -1)) > 0).any(axis=1)


def basis_problem(basis: np.ndarray, ids: Sequence[str]) -> str | None:
    """Why the solvable shapes of ``basis`` cannot be given trustworthy weights, or None: none is
    solvable, or they are (nearly) linearly dependent at the basis's points, the condition number
    over :data:`MAX_BASIS_CONDITION` (then the most alike pair is named: two targets that move the
    feature points alike share any weight between them arbitrarily)."""
    b = np.asarray(basis, dtype=np.float64)
    active = np.flatnonzero(solvable(b))
    if active.size == 0:
        return "no shape moves any feature point: the markers cannot tell any weight"
    flat = b[active].reshape(active.size, -1)
    sv = np.linalg.svd(flat, compute_uv=False)
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0 and active.size <= flat.shape[1] else np.inf
    if condition <= MAX_BASIS_CONDITION:
        return None
    unit = flat / np.linalg.norm(flat, axis=1, keepdims=True)
    cos = np.abs(unit @ unit.T) - 2 * np.eye(active.size)
    i, j = np.unravel_index(int(np.argmax(cos)), cos.shape)
    return (f"{active.size} shapes at {flat.shape[1] // 3} points are (nearly) dependent (condition number "
            f"{condition:.3g} > {MAX_BASIS_CONDITION:.0e}); the most alike at the feature points: "
            f"{ids[active[i]]} and {ids[active[j]]} (|cos| {cos[i, j]:.6f}): remove one, or give fewer shapes")


def export_names(ids: Sequence[str], names: Mapping[str, str]) -> tuple[str, ...]:
    """Each shape's exported name: ``names[id]`` where the manifest maps it, else the id.

    Raises
    ------
    ValueError
        ``names`` maps an id there is no shape of, or two shapes end up with one name.
    """
    unknown = sorted(set(names) - set(ids))
    if unknown:
        raise ValueError(f"blendshapes.names maps {unknown[:5]}, which are not shapes of this character "
                         f"(shapes: {', '.join(list(ids)[:8])}{' ...' if len(ids) > 8 else ''})")
    out = tuple(names.get(i, i) for i in ids)
    dup = sorted({n for n in out if out.count(n) > 1})
    if dup:
        raise ValueError(f"two shapes are exported as {dup[0]!r}")
    return out


def vertex_error(weights: np.ndarray, offsets: np.ndarray, skinned: np.ndarray) -> np.ndarray:
    """``(F,)`` mean vertex distance between the blendshape result ``W offsets`` and the skinning
    result's offsets ``skinned (F, V, 3)`` (character units)."""
    blended = np.einsum("fs,svc->fvc", weights, np.asarray(offsets, dtype=np.float64))
    return np.linalg.norm(blended - skinned, axis=2).mean(axis=1)


def replace_targets(targets: TargetSet, sculpts: Mapping[str, tuple[np.ndarray, str]],
                    feature_vertex: np.ndarray | None = None) -> TargetSet:
    """``targets`` with some shapes' offsets replaced by sculpts: ``{id: (offsets (V, 3), source)}``.

    An ``"actor"`` set keeps its basis (the weights are the actor's; the sculpt only changes
    what they drive); a ``"character"`` set's basis is the targets at the feature points
    (``feature_vertex`` required), so it is taken again from the sculpted offsets.

    Raises
    ------
    ValueError
        A sculpt names no shape, or has another vertex count.
    """
    unknown = sorted(set(sculpts) - set(targets.ids))
    if unknown:
        raise ValueError(f"blendshapes.replace names {unknown[:5]}, which are not shapes of this character")
    offsets = np.array(targets.offsets, copy=True)
    sources = list(targets.sources)
    for shape, (sculpt, source) in sculpts.items():
        i = targets.ids.index(shape)
        if np.shape(sculpt) != offsets.shape[1:]:
            raise ValueError(f"the sculpt for {shape} has shape {np.shape(sculpt)}, the mesh {offsets.shape[1:]}")
        offsets[i] = sculpt
        sources[i] = source
    basis = targets.basis
    if targets.space == "character" and sculpts:
        if feature_vertex is None:
            raise ValueError("a character-space target set needs `feature_vertex` to take its basis again")
        basis = character_basis(offsets, feature_vertex)
    return dataclasses.replace(targets, basis=basis, offsets=offsets, sources=tuple(sources))
