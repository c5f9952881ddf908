"""Retargeting: a sentence clip's driving markers mapped onto a character's feature points.

Shapes: ``face (F, M, 3)`` head-frame markers (mm), ``neutral_face (M, 3)``, ``feature_points (K, 3)``
(character units), ``displacements / mapped / actor_displacements (F, K, 3)``, ``head_pose (F, 4, 4)``.

For each frame the K driving markers (``feature_markers``, one per feature point) are mapped by
the multiquadric RBF fitted from the take's neutral driving markers to the character's feature
points (:mod:`pipeline.characters.rbf`, lab paper ``000_*`` eq. 1-3), all frames in one product.
``displacements = mapped - feature_points`` drive the mesh through the rig's weights
(:func:`pipeline.characters.skinning.deform`).

Head motion: the actor's head pose ``H_f`` (actor = H_f @ face, mm) is carried into character
space by the similarity ``S = (s Q, b)`` that best maps the neutral driving markers on the
feature points: ``s`` = RMS spread of the feature points about their centroid / RMS spread of
the driving markers about theirs (actor size -> character size), ``Q`` the Kabsch rotation
between the two centred sets, ``b`` matching centroids. Then ``head_pose_char = S H_n^-1 H_f
S^-1``: rotation ``Q R Q^T`` about the point of the character that corresponds to the actor's
head-frame origin, translation scaled by ``s``. The clean stage places the head frame at the
take's neutral frame (``head_pose[neutral_frame] = I``), so ``H_n`` defaults to the identity.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.artifacts import Retargeted, Rig, SentenceClip
from pipeline.characters.rbf import KERNELS, apply_rbf, fit_rbf
from pipeline.params import StageParams, param

__all__ = ["RetargetParams", "actor_to_character_similarity", "retarget_clip", "retarget_sentence"]


@dataclass(frozen=True)
class RetargetParams(StageParams):
    """Parameters of the ``retarget`` stage (see :func:`pipeline.characters.rbf.fit_rbf`)."""

    kernel: str = param("multiquadric", help="multiquadric (lab paper eq. 2) | multiquadric_c (clustering paper "
                                             "eq. 2-3)", choices=KERNELS)
    epsilon: float | None = param(None, help="null: 1 / mean nearest-neighbour distance of the driving neutral "
                                             "markers (1 / c for multiquadric_c)", above=0.0)
    polynomial: bool = param(True, help="add the linear term: reproduces affine maps (and the identity) exactly")
    max_condition: float = param(1.0e12, help="condition number above which the map is flagged ill_conditioned",
                                 above=0.0)


def actor_to_character_similarity(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, Q (3, 3), b (3,))`` with ``target ~ s Q source + b`` (see the module docstring).

    Parameters
    ----------
    source : (K, 3) array_like
        The actor's neutral driving markers (mm).
    target : (K, 3) array_like
        The character's feature points.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    ms, mt = source.mean(axis=0), target.mean(axis=0)
    cs, ct = source - ms, target - mt
    spread_s = np.sqrt((cs**2).sum(axis=1).mean())
    spread_t = np.sqrt((ct**2).sum(axis=1).mean())
    if spread_s <= 0.0:
        raise ValueError("`source` points all coincide: no scale")
    s = float(spread_t / spread_s)
    u, _, vt = np.linalg.svd(ct.T @ cs)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    q = u @ np.diag([1.0, 1.0, d]) @ vt
    b = mt - s * q @ ms
    return s, q, b


def retarget_sentence(clip: SentenceClip, rig: Rig, params: RetargetParams | None = None) -> Retargeted:
    """One sentence on one character: :func:`retarget_clip` with the clip's and rig's arrays and
    metadata (fps, sentence, take, character, feature names) carried into the artifact.

    Raises
    ------
    ValueError
        The clip and the rig do not fit together (see :func:`retarget_clip`).
    """
    params = params or RetargetParams()
    res = retarget_clip(
        clip.face, clip.neutral_face, clip.labels, rig.feature_points, rig.feature_markers,
        head_pose=clip.head_pose, kernel=params.kernel, epsilon=params.epsilon,
        polynomial=params.polynomial, max_condition=params.max_condition,
    )
    return dataclasses.replace(
        res, fps=clip.fps, sentence=clip.sentence, take=clip.take, character=rig.character,
        feature_names=rig.feature_names, feature_markers=rig.feature_markers,
    )


def retarget_clip(
    face: np.ndarray,
    neutral_face: np.ndarray,
    labels: Sequence[str],
    feature_points: np.ndarray,
    feature_markers: Sequence[str],
    *,
    head_pose: np.ndarray | None = None,
    neutral_pose: np.ndarray | None = None,
    kernel: str = "multiquadric",
    epsilon: float | None = None,
    polynomial: bool = True,
    max_condition: float = 1e12,
) -> Retargeted:
    """Map a clip's driving markers onto the character's feature points, all frames at once.

    Parameters
    ----------
    face : (F, M, 3) array_like
        Head-frame markers (mm), NaN where missing (held at the neutral, counted in
        ``filled_samples``).
    neutral_face : (M, 3) array_like
        The take's neutral frame (head frame, mm).
    labels : sequence of M str
    feature_points : (K, 3) array_like
        Character feature points at rest.
    feature_markers : sequence of K str
        Marker label driving each feature point (distinct).
    head_pose : (F, 4, 4) array_like, optional
        Actor head pose per frame (actor = head_pose @ face). None: identity.
    neutral_pose : (4, 4) array_like, optional
        Head pose the result is relative to; default identity (clean's head frame is the
        neutral frame's pose).
    kernel, epsilon, polynomial, max_condition
        See :func:`pipeline.characters.rbf.fit_rbf`.

    Returns
    -------
    Retargeted
        The arrays, the RBF settings and condition number (``rbf``), the actor-to-character
        scale and the count of held samples; the sentence's metadata left at its defaults
        (:func:`retarget_sentence` fills it).

    Raises
    ------
    ValueError
        Bad shapes, a driving marker missing from ``labels``, a marker driving two feature
        points, NaN in the neutral's driving markers (and :func:`~pipeline.characters.rbf.fit_rbf`'s).
    """
    face = np.asarray(face, dtype=np.float64)
    neutral_face = np.asarray(neutral_face, dtype=np.float64)
    feature_points = np.asarray(feature_points, dtype=np.float64)
    drive = _driving_indices(face, neutral_face, labels, feature_points, feature_markers)
    source = neutral_face[drive]
    if not np.all(np.isfinite(source)):
        raise ValueError("`neutral_face` has NaN at driving markers")
    rbf = fit_rbf(source, feature_points, kernel=kernel, epsilon=epsilon, polynomial=polynomial,
                  max_condition=max_condition)
    moved = face[:, drive]                                   # (F, K, 3)
    nan = ~np.isfinite(moved)
    filled = int(nan.any(axis=2).sum())
    if filled:
        moved = np.where(nan, source[None], moved)
    mapped = apply_rbf(rbf, moved)
    displacements = mapped - feature_points
    mapped = feature_points + displacements
    similarity = actor_to_character_similarity(source, feature_points)
    return Retargeted(
        displacements=displacements,
        mapped=mapped,
        head_pose=_character_head_pose(similarity, head_pose, neutral_pose, face.shape[0]),
        actor_displacements=moved - source,
        rbf=rbf.settings(),
        scale_actor_to_character=similarity[0],
        filled_samples=filled,
    )


def _driving_indices(
    face: np.ndarray,
    neutral_face: np.ndarray,
    labels: Sequence[str],
    feature_points: np.ndarray,
    feature_markers: Sequence[str],
) -> np.ndarray:
    """``(K,)`` index into the M markers of each feature point's driving marker; checks shapes."""
    if face.ndim != 3 or face.shape[2] != 3:
        raise ValueError(f"`face` must have shape (F, M, 3), got {face.shape}")
    n_markers = face.shape[1]
    if neutral_face.shape != (n_markers, 3):
        raise ValueError(f"`neutral_face` must have shape ({n_markers}, 3), got {neutral_face.shape}")
    if len(labels) != n_markers:
        raise ValueError(f"`labels` must have {n_markers} entries, got {len(labels)}")
    n_feat = len(feature_markers)
    if feature_points.shape != (n_feat, 3):
        raise ValueError(f"`feature_points` must have shape ({n_feat}, 3), got {feature_points.shape}")
    index = {label: i for i, label in enumerate(labels)}
    missing = [m for m in feature_markers if m not in index]
    if missing:
        raise ValueError(f"`labels` lacks the driving markers {missing}")
    if len(set(feature_markers)) != n_feat:
        raise ValueError("`feature_markers` must be distinct: one marker drives one feature point")
    return np.array([index[m] for m in feature_markers])


def _character_head_pose(
    similarity: tuple[float, np.ndarray, np.ndarray],
    head_pose: np.ndarray | None,
    neutral_pose: np.ndarray | None,
    n_frames: int,
) -> np.ndarray:
    """``(F, 4, 4)`` ``S H_n^-1 H_f S^-1``: the actor's head motion in character space, with
    ``similarity = (s, Q, b)`` from :func:`actor_to_character_similarity`."""
    s, q, b = similarity
    if head_pose is None:
        pose = np.broadcast_to(np.eye(4), (n_frames, 4, 4))
    else:
        pose = np.asarray(head_pose, dtype=np.float64)
        if pose.shape != (n_frames, 4, 4):
            raise ValueError(f"`head_pose` must have shape ({n_frames}, 4, 4), got {pose.shape}")
    ref = np.eye(4) if neutral_pose is None else np.asarray(neutral_pose, dtype=np.float64)
    if ref.shape != (4, 4):
        raise ValueError(f"`neutral_pose` must have shape (4, 4), got {ref.shape}")
    rel = np.linalg.solve(ref, pose)                         # H_n^-1 H_f, (F, 4, 4)
    sim = np.eye(4)
    sim[:3, :3] = s * q
    sim[:3, 3] = b
    sim_inv = np.eye(4)
    sim_inv[:3, :3] = q.T / s
    sim_inv[:3, 3] = -(q.T @ b) / s
    return sim @ rel @ sim_inv
