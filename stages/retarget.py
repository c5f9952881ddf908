"""Retarget stage: one sentence's head-frame markers -> the character's feature-point displacements.

Loads the :class:`pipeline.artifacts.SentenceClip` (``align``) and the :class:`pipeline.artifacts.Rig`
(``rig``), maps the clip with :func:`pipeline.characters.retargeting.retarget_sentence` (the RBF
map fitted per take neutral and character, head motion carried into character space) and saves
the :class:`pipeline.artifacts.Retargeted` (``retarget.npz``). An ill-conditioned RBF system is
recorded in the artifact and the summary, not raised.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import Rig, SentenceClip
from pipeline.characters.rbf import IllConditionedWarning
from pipeline.characters.retargeting import RetargetParams, retarget_sentence
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError

__all__ = ["Params", "run_item"]

Params = RetargetParams


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Sentence x character: read the sentence clip and the rig, write ``retarget.npz``."""
    params: RetargetParams = ctx.params
    sentence = ctx.partition["sentence"]
    clip_path = Path(ctx.inputs["clip"]) / f"{sentence}.npz"
    clip = SentenceClip.load(clip_path)
    rig = Rig.load(ctx.inputs["rig"])
    with warnings.catch_warnings():
        # Recorded in the metadata and the summary, not raised into the engine.
        warnings.simplefilter("ignore", IllConditionedWarning)
        try:
            res = retarget_sentence(clip, rig, params)
        except ValueError as exc:
            raise InputError(clip_path, f"cannot retarget: {exc}", take=clip.take) from exc
    res = dataclasses.replace(res, sentence=sentence, character=rig.character or ctx.partition["character"])
    res.save(ctx.out_dir)
    mag = np.linalg.norm(res.displacements, axis=2)
    return {
        "frames": int(res.displacements.shape[0]),
        "condition_number": float(res.rbf["condition_number"]),
        "ill_conditioned": bool(res.rbf["ill_conditioned"]),
        "max_displacement": float(mag.max()) if mag.size else 0.0,
        "mean_displacement": float(mag.mean()) if mag.size else 0.0,
        "scale_actor_to_character": float(res.scale_actor_to_character),
        "filled_samples": res.filled_samples,
    }
