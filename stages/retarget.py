"""Retarget stage: a sentence's head-frame markers -> the character's feature-point displacements.

Shapes: ``face (F, M, 3)`` head-frame markers (mm), ``neutral_face (M, 3)``, ``feature_points
(K, 3)`` character units, ``displacements (F, K, 3)``, ``weights (V, K)``, deformed
``vertices (F, V, 3)`` float32.

Per (take neutral, character) the RBF map (:mod:`pipeline.characters.rbf`) is fitted from the neutral positions
of the markers that drive the feature points (``feature_markers``) onto the feature points; every
frame's driving markers go through the map in one evaluation; ``d_if = mapped - feature_points``.
The mesh follows by ``v_f = v_0 + sum_i W_i d_if`` (lab paper ``000_*`` eq. 4): :func:`deform`.

Head motion is carried over as a rigid transform relative to the neutral pose, conjugated into
character space by the similarity ``S(p) = s Q p + b`` that best places the driving neutral
markers on the feature points: ``s`` = RMS spread of the feature points about their centroid /
RMS spread of the driving markers about theirs (actor size -> character size), ``Q`` the Kabsch
rotation between the two centred sets, ``b`` matching centroids. Then ``head_pose_char = S H_n^-1
H_f S^-1``: rotation ``Q R Q^T`` about the point of the character that corresponds to the actor's
head-frame origin, translation scaled by ``s``. The clean stage places the head frame at the
take's neutral frame (``head_pose[neutral_frame] = I``), so ``H_n`` defaults to the identity.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.characters.rbf import KERNELS, IllConditionedWarning, RBFMap, apply_rbf, fit_rbf
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError, StageError
from pipeline.formats.artifacts import load_npz, save_npz

__all__ = ["Retargeted", "actor_to_character_similarity", "deform", "retarget_clip", "run_item"]

# Bytes of one block's product in deform: small enough to stay in L2 while it is interleaved
# into the (F, V, 3) output (16 frames of a 10,000-vertex mesh).
_DEFORM_BLOCK_BYTES = 2 << 20


@dataclass(frozen=True)
class Retargeted:
    displacements: np.ndarray        # (F, K, 3) character units
    mapped: np.ndarray               # (F, K, 3) feature_points + displacements
    actor_displacements: np.ndarray  # (F, K, 3) mm, driving markers minus their neutral
    head_pose: np.ndarray            # (F, 4, 4) character units, relative to the neutral
    rbf: RBFMap
    scale: float                     # actor mm -> character units (RMS spread ratio)
    filled: int                      # driving-marker samples that were NaN, held at neutral


def actor_to_character_similarity(
    source: np.ndarray, target: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, Q (3, 3), b (3,))`` with ``target ~ s Q source + b`` (see the module docstring)."""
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
        Head-frame markers (mm), NaN where missing (held at the neutral, counted in ``filled``).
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
    """
    face = np.asarray(face, dtype=np.float64)
    neutral_face = np.asarray(neutral_face, dtype=np.float64)
    feature_points = np.asarray(feature_points, dtype=np.float64)
    if face.ndim != 3 or face.shape[2] != 3:
        raise ValueError(f"`face` must have shape (F, M, 3), got {face.shape}")
    n_frames, n_markers = face.shape[:2]
    if neutral_face.shape != (n_markers, 3):
        raise ValueError(
            f"`neutral_face` must have shape ({n_markers}, 3), got {neutral_face.shape}"
        )
    if len(labels) != n_markers:
        raise ValueError(f"`labels` must have {n_markers} entries, got {len(labels)}")
    n_feat = len(feature_markers)
    if feature_points.shape != (n_feat, 3):
        raise ValueError(
            f"`feature_points` must have shape ({n_feat}, 3), got {feature_points.shape}"
        )
    index = {label: i for i, label in enumerate(labels)}
    missing = [m for m in feature_markers if m not in index]
    if missing:
        raise ValueError(f"`labels` lacks the driving markers {missing}")
    if len(set(feature_markers)) != n_feat:
        raise ValueError("`feature_markers` must be distinct: one marker drives one feature point")
    drive = np.array([index[m] for m in feature_markers])

    source = neutral_face[drive]
    if not np.all(np.isfinite(source)):
        raise ValueError("`neutral_face` has NaN at driving markers")
    rbf = fit_rbf(
        source, feature_points, kernel=kernel, epsilon=epsilon, polynomial=polynomial,
        max_condition=max_condition,
    )
    moved = face[:, drive]                                   # (F, K, 3)
    nan = ~np.isfinite(moved)
    filled = int(nan.any(axis=2).sum())
    if filled:
        moved = np.where(nan, source[None], moved)
    mapped = apply_rbf(rbf, moved)
    displacements = mapped - feature_points
    mapped = feature_points + displacements

    s, q, b = actor_to_character_similarity(source, feature_points)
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
    head = sim @ rel @ sim_inv

    return Retargeted(
        displacements=displacements,
        mapped=mapped,
        actor_displacements=moved - source,
        head_pose=head,
        rbf=rbf,
        scale=s,
        filled=filled,
    )


def deform(
    rest_vertices: np.ndarray,
    weights: np.ndarray,
    displacements: np.ndarray,
    *,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Linear blend skinning by translation: ``v_f = v_0 + sum_i W_i d_if`` for every frame.

    One BLAS product ``[W | v0] (V, K+3) @ [d ; I] (K+3, 3 Fb)`` per block of Fb frames (Fb ~ 16
    for V = 10,000), interleaved into the output; no Python loop per frame. Dense weights on
    purpose: for K ~ 33 one BLAS product beats scipy's sparse top-k product several times over
    (benchmarks/bench_retarget.py).

    Parameters
    ----------
    rest_vertices : (V, 3) array_like
    weights : (V, K) array_like
    displacements : (F, K, 3) array_like
    out : (F, V, 3) float32 ndarray, optional
        Preallocated C-contiguous result.

    Returns
    -------
    (F, V, 3) float32 ndarray
    """
    rest = np.asarray(rest_vertices, dtype=np.float32)
    w = np.asarray(weights, dtype=np.float32)
    d = np.asarray(displacements, dtype=np.float32)
    if rest.ndim != 2 or rest.shape[1] != 3:
        raise ValueError(f"`rest_vertices` must have shape (V, 3), got {rest.shape}")
    n_vert = rest.shape[0]
    if w.ndim != 2 or w.shape[0] != n_vert:
        raise ValueError(f"`weights` must have shape ({n_vert}, K), got {w.shape}")
    n_feat = w.shape[1]
    if d.ndim != 3 or d.shape[1:] != (n_feat, 3):
        raise ValueError(f"`displacements` must have shape (F, {n_feat}, 3), got {d.shape}")
    n_frames = d.shape[0]
    if out is None:
        out = np.empty((n_frames, n_vert, 3), np.float32)
    elif (out.shape != (n_frames, n_vert, 3) or out.dtype != np.float32
          or not out.flags.c_contiguous):
        raise ValueError(
            f"`out` must be a C-contiguous float32 array of shape {(n_frames, n_vert, 3)}"
        )
    # Rest positions folded into the product: [W | v0] (V, K+3) times [d_f ; I3] per frame.
    w_aug = np.ascontiguousarray(np.hstack([w, rest]))                     # (V, K + 3)
    d_aug = np.empty((n_feat + 3, n_frames, 3), np.float32)                # columns (f, c)
    d_aug[:n_feat] = d.transpose(1, 0, 2)
    d_aug[n_feat:] = np.eye(3, dtype=np.float32)[:, None, :]
    d_aug = d_aug.reshape(n_feat + 3, n_frames * 3)
    # A block's product is (V, Fb, 3); it is interleaved into (Fb, V, 3) as a 2-D transpose of
    # 12-byte (x, y, z) items while it is still in cache.
    out_xyz = out.view(np.dtype((np.void, 12)))[..., 0]                     # (F, V)
    block = max(1, _DEFORM_BLOCK_BYTES // max(1, 12 * n_vert))
    for f0 in range(0, n_frames, block):
        f1 = min(n_frames, f0 + block)
        prod = w_aug @ d_aug[:, 3 * f0:3 * f1]                             # (V, 3 (f1 - f0))
        prod_xyz = prod.reshape(n_vert, f1 - f0, 3).view(np.dtype((np.void, 12)))[..., 0]
        np.copyto(out_xyz[f0:f1], prod_xyz.T)
    return out


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Sentence x character: read the sentence clip and the rig, write retarget.npz."""
    if ctx.sentence is None:
        raise StageError("retarget", ctx.item, "no sentence in the item context")
    sentence = ctx.sentence["id"]
    params = ctx.params
    kernel = str(params.get("kernel", "multiquadric"))
    if kernel not in KERNELS:
        raise StageError("retarget", ctx.item, f"parameter kernel must be one of {sorted(KERNELS)}")
    epsilon = params.get("epsilon")
    epsilon = None if epsilon is None else float(epsilon)

    clip_path = Path(ctx.inputs["clip"]) / f"{sentence}.npz"
    rig_path = Path(ctx.inputs["rig"]) / "rig.npz"
    try:
        clip, clip_meta = load_npz(clip_path)
    except (OSError, ValueError) as exc:
        raise InputError(clip_path, f"cannot read sentence clip: {exc}") from exc
    try:
        rig, rig_meta = load_npz(rig_path)
    except (OSError, ValueError) as exc:
        raise InputError(rig_path, f"cannot read rig: {exc}") from exc

    with warnings.catch_warnings():
        # Recorded in the metadata and the summary, not raised into the engine.
        warnings.simplefilter("ignore", IllConditionedWarning)
        try:
            res = retarget_clip(
                clip["face"], clip["neutral_face"], clip_meta["labels"],
                rig["feature_points"], rig_meta["feature_markers"],
                head_pose=clip.get("head_pose"),
                kernel=kernel, epsilon=epsilon, polynomial=bool(params.get("polynomial", True)),
                max_condition=float(params.get("max_condition", 1e12)),
            )
        except (KeyError, ValueError) as exc:
            raise InputError(clip_path, f"cannot retarget: {exc}",
                             take=(ctx.take or {}).get("id")) from exc

    character = rig_meta.get("character", (ctx.character or {}).get("name"))
    meta = {
        "fps": clip_meta.get("fps"),
        "feature_names": rig_meta.get("feature_names"),
        "feature_markers": rig_meta.get("feature_markers"),
        "sentence": sentence,
        "take": clip_meta.get("take", (ctx.take or {}).get("id")),
        "character": character,
        "rbf": res.rbf.settings(),
        "scale_actor_to_character": res.scale,
        "filled_samples": res.filled,
    }
    save_npz(
        ctx.out_dir / "retarget.npz", meta,
        displacements=res.displacements, mapped=res.mapped, head_pose=res.head_pose,
        actor_displacements=res.actor_displacements,
    )
    mag = np.linalg.norm(res.displacements, axis=2)
    return {
        "frames": int(res.displacements.shape[0]),
        "condition_number": float(res.rbf.condition_number),
        "ill_conditioned": bool(res.rbf.ill_conditioned),
        "max_displacement": float(mag.max()) if mag.size else 0.0,
        "mean_displacement": float(mag.mean()) if mag.size else 0.0,
        "scale_actor_to_character": float(res.scale),
        "filled_samples": res.filled,
    }
