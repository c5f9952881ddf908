"""USD rig stage: a character's UsdSkel rig layer, one joint per feature point.

Loads the :class:`pipeline.artifacts.Rig`, makes every joint explicit (the rigid skull becomes
the static joint :data:`pipeline.characters.skinning.STATIC_JOINT`, since UsdSkel does not
renormalise: :func:`pipeline.characters.skinning.with_static_joint`) and writes ``rig.usdc`` (or
``rig.usda``) with :func:`pipeline.formats.usd.rig_layer` and
:func:`~pipeline.formats.usd.write_rig_layer`, every nonzero weight of the rig: pruning and the cap
on influences per vertex are the ``rig`` stage's (``RigParams.prune_below`` / ``max_influences``),
so UsdSkel, the renders and ``deform`` use the same weights. The summary reports how far the
stored weights are from the rig's (float32 rounding). When the corpus chooses the blendshapes
deformer, the character's targets (``blendshapes``, a :class:`pipeline.artifacts.Blendshapes`)
become ``UsdSkel.BlendShape`` prims under the mesh, by their exported names.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import Blendshapes, Rig
from pipeline.characters.skinning import with_static_joint
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError
from pipeline.formats import usd as usd_io
from pipeline.params import StageParams, param

__all__ = ["Params", "UsdRigParams", "run_item"]


@dataclass(frozen=True)
class UsdRigParams(StageParams):
    """Parameters of the ``usd_rig`` stage."""

    format: str = param("usdc", help="usdc | usda", choices=usd_io.FORMATS)
    display_color: tuple[float, float, float] = param((0.8, 0.7, 0.6), help="the mesh's display colour (RGB); "
                                                      "a character overrides it under parameters.usd_rig")
    deformers: tuple[str, ...] = param(("skinning",), help="skinning | blendshapes | both (the corpus's "
                                                          "output.deformers)", corpus="deformers")

    def check(self) -> None:
        usd_io.check_deformers(self.deformers)


Params = UsdRigParams


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Write ``rig.usdc`` (or ``rig.usda`` with ``format: usda``) for one character."""
    params: UsdRigParams = ctx.params
    rig_path = Path(ctx.inputs["rig"]) / Rig.FILE
    rig = Rig.load(rig_path)
    shapes = None
    if "blendshapes" in params.deformers:
        if ctx.inputs.get("blendshapes") is None:
            raise InputError(rig_path, "the corpus chooses the blendshapes deformer, but the character's blendshapes "
                                       "item did not succeed (see blendshapes/<character>)")
        shapes = Blendshapes.load(ctx.inputs["blendshapes"])
    weights, joint_positions, joint_names = with_static_joint(rig)
    character = rig.character or ctx.partition["character"]
    try:
        layer = usd_io.rig_layer(
            rig.rest_vertices, rig.faces, joint_positions, weights, character=character,
            joint_names=joint_names, up_axis=str(rig.up_axis).upper(), meters_per_unit=float(rig.meters_per_unit),
            display_color=params.display_color,
            metadata={"character": character, "units": rig.units},
            joint_labels=[*rig.feature_markers, *joint_names[len(rig.feature_markers):]],
            blend_shapes=shapes.names if shapes is not None else (),
            blend_offsets=shapes.offsets if shapes is not None else None,
        )
    except ValueError as exc:
        raise InputError(rig_path, str(exc)) from exc
    out = usd_io.write_rig_layer(Path(ctx.out_dir) / f"rig.{params.format}", layer)
    weight_error = float(np.abs(usd_io.stored_weights(layer) - weights).sum(axis=1).max())
    return {
        "file": out.name,
        "vertices": int(layer.points.shape[0]),
        "joints": len(layer.joints),
        "influences_per_vertex": int(layer.joint_indices.shape[1]),
        "max_weight_error": weight_error,
        "validation_findings": len(usd_io.validate(out)),
        "blend_shapes": len(layer.blend_shapes),
    }
