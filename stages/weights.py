"""Weights stage: one sentence's blend weights on one character.

Planned when the corpus chooses the ``blendshapes`` deformer. Reads the character's
:class:`pipeline.artifacts.Blendshapes` (``blendshapes``), the sentence clip (``align``), the
:class:`pipeline.artifacts.Retargeted` (``retarget``) and the rig. The targets the weights are
solved for (:func:`pipeline.characters.blendshapes.solve_weights`):

- a generated set (space ``"actor"``): the clip's head-stabilised driving markers' displacements
  from the take's neutral (mm; a missing marker is held at the neutral, as retarget holds it);
- a set from the character's files (space ``"character"``): the retargeted feature-point
  displacements (character units; errors reported in the actor's mm through the retarget's
  actor-to-character scale).

Writes ``weights.npz`` (:class:`pipeline.artifacts.BlendWeights`: the weights, the per-frame
marker reconstruction error and the mean vertex distance to the RBF + skinning result, both in
mm) and ``weights.csv`` (a ``frame`` and a ``time_s`` column, then one column per shape, by its
exported name).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import Blendshapes, BlendWeights, Retargeted, Rig, SentenceClip
from pipeline.characters.blendshape_rig import driving_displacements, solvable, vertex_error
from pipeline.characters.blendshapes import METHODS, solve_weights
from pipeline.characters.skinning import deform
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError
from pipeline.formats.table import write_weights_csv
from pipeline.params import StageParams, param

__all__ = ["Params", "WeightsParams", "run_item"]


@dataclass(frozen=True)
class WeightsParams(StageParams):
    """Parameters of the ``weights`` stage (see :func:`pipeline.characters.blendshapes.solve_weights`)."""

    method: str = param("nnls", help="lstsq | nnls | convex | euclidean | pca (benchmarks/bench_blendshapes.py "
                                     "compares them)", choices=METHODS)
    smoothness: float = param(0.0, help="penalty on the weight change between frames (mm^2 per unit weight^2); "
                                        "0: none", min=0.0)
    correction_iterations: int = param(20, help="convex: Choe and Ko's geometric-correction rounds (0: the QP "
                                                "alone)", min=0)


Params = WeightsParams


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Sentence x character: write ``weights.npz`` and ``weights.csv``."""
    params: WeightsParams = ctx.params
    sentence = ctx.partition["sentence"]
    shapes = Blendshapes.load(ctx.inputs["blendshapes"])
    clip_path = Path(ctx.inputs["clip"]) / f"{sentence}.npz"
    clip = SentenceClip.load(clip_path)
    ret = Retargeted.load(ctx.inputs["retarget"])
    rig = Rig.load(ctx.inputs["rig"])
    scale = float(ret.scale_actor_to_character)    # character units per actor mm
    if shapes.space == "actor":
        try:
            targets, _ = driving_displacements(clip.face, clip.neutral_face, clip.labels, shapes.feature_markers)
        except ValueError as exc:
            raise InputError(clip_path, f"cannot solve blend weights: {exc}", take=clip.take) from exc
        targets = np.nan_to_num(targets, nan=0.0)
        per_mm = 1.0
    else:
        targets, per_mm = ret.displacements, scale
    active = solvable(shapes.basis)    # a shape no feature point sees keeps weight 0
    try:
        solved = solve_weights(targets, shapes.basis[active], method=params.method, smoothness=params.smoothness,
                               correction_iterations=params.correction_iterations)
    except ValueError as exc:
        raise InputError(clip_path, f"cannot solve blend weights: {exc}", take=clip.take) from exc
    weights = np.zeros((solved.weights.shape[0], len(shapes.names)))
    weights[:, active] = solved.weights
    # the error on the basis the weights are applied to (for convex: the uncorrected one)
    fitted = np.einsum("fs,skc->fkc", weights, shapes.basis)
    marker_error = np.linalg.norm(fitted - targets, axis=2).mean(axis=1) / per_mm
    rest = rig.rest_vertices.astype(np.float32)
    skinned = deform(rest, rig.weights, ret.displacements) - rest[None]
    vert_error = vertex_error(weights, shapes.offsets, skinned) / scale
    out = Path(ctx.out_dir)
    BlendWeights(
        weights=weights, marker_error_mm=marker_error, vertex_error_mm=vert_error, names=shapes.names,
        method=params.method, sentence=sentence, take=clip.take, character=shapes.character, fps=clip.fps,
        converged=solved.converged,
    ).save(out)
    write_weights_csv(out / "weights.csv", weights, shapes.names, fps=float(clip.fps))
    return {
        "frames": int(weights.shape[0]),
        "shapes": len(shapes.names),
        "method": params.method,
        "marker_error_mm": float(marker_error.mean()),
        "marker_error_p95_mm": float(np.percentile(marker_error, 95)),
        "vertex_error_mm": float(vert_error.mean()),
        "vertex_error_max_mm": float(vert_error.max()),
        "weight_min": float(weights.min()),
        "weight_max": float(weights.max()),
        "converged": bool(solved.converged),
    }
