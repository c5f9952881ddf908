"""USD stage: one sentence on one character as an animation layer and a small stage that plays it.

Loads the character's rig layer (``usd_rig``), the :class:`pipeline.artifacts.Retargeted`
(``retarget``) and the sentence's WAV clip (``align``); writes ``anim.usdc`` (joint translations,
head motion, audio, metadata: :func:`pipeline.formats.usd.anim_layer`), ``stage.usda`` (sublayers
the animation over the rig), ``audio.wav`` and ``sentence.json`` (a
:class:`pipeline.artifacts.UsdSentence`: what the index needs).

Published layout (relative paths inside the layers are valid there)::

    <character>/usd/rig.usdc
    <character>/usd/sentences/<S>.anim.usdc   joint translations, head xform, audio, metadata
    <character>/usd/sentences/<S>.usda        sublayers ./<S>.anim.usdc over ../rig.usdc
    <character>/usd/sentences/<S>.wav         (not for a motion-only sentence)
    <character>/usd/sentences/<S>.blendshapes.usda, <S>.blendshapes.anim.usdc
                                              with output.deformers [skinning, blendshapes]: the
                                              blend weights' animation (<S>.usda the skinning's)

With ``deformers`` (the corpus's ``output.deformers``) ``[blendshapes]`` alone, ``<S>.usda`` plays
the blend weights: the joints stay at rest and the SkelAnimation's ``blendShapeWeights`` (from the
``weights`` item) move the rig's BlendShape targets; with both, each deformer has its own layer
and stage over the same rig layer (UsdSkel would add the two motions if one layer had both).

A motion-only sentence (its clip's ``audio_rate`` is 0: the take has no usable audio) gets no
``UsdMedia.SpatialAudio`` prim and no ``audio.wav``; its layer metadata says ``motion_only``, and
its ``sentence.json`` has ``audio_duration_s`` 0 and ``motion_only`` true.
"""

from __future__ import annotations

import dataclasses
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import BlendWeights, Retargeted, SentenceClip, UsdSentence
from pipeline.characters.skinning import STATIC_JOINT, deform
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError, StageError
from pipeline.formats import usd as usd_io
from pipeline.formats.wav import read_wav
from pipeline.params import StageParams, param

__all__ = ["Params", "UsdParams", "run_item"]


@dataclass(frozen=True)
class UsdParams(StageParams):
    """Parameters of the ``usd`` stage."""

    format: str = param("usdc", help="usdc | usda (the animation layer; the sentence stage is always .usda)",
                        choices=usd_io.FORMATS)
    bake_points: bool = param(False, help="also write time-sampled mesh points for consumers without UsdSkel")
    deformers: tuple[str, ...] = param(("skinning",), help="skinning | blendshapes | both (the corpus's "
                                                          "output.deformers)", corpus="deformers")

    def check(self) -> None:
        usd_io.check_deformers(self.deformers)


Params = UsdParams


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Write ``anim.usdc``, ``stage.usda``, ``audio.wav`` and ``sentence.json`` for one sentence.

    Inputs: ``usd_rig`` (the rig layer's artifact folder), ``retarget`` (``retarget.npz``) and
    ``clip`` (the align folder holding ``<sentence>.npz`` and ``<sentence>.wav``; no WAV and no
    ``audio.wav`` for a motion-only sentence).
    """
    params: UsdParams = ctx.params
    sentence = ctx.partition["sentence"]
    if ctx.sentence is None:
        raise StageError("usd", ctx.item, "no sentence in the item context")
    text = str(ctx.sentence["text"])  # the one manifest field this stage reads
    rig_file, rig = _rig_layer(Path(ctx.inputs["usd_rig"]))
    ret = Retargeted.load(ctx.inputs["retarget"])
    take = ret.take
    displacements = _joint_displacements(ret, rig)
    wav = _audio_clip(Path(ctx.inputs["clip"]), sentence)
    duration = 0.0
    if wav is not None:
        try:
            duration = read_wav(wav).duration_s
        except InputError as exc:
            raise InputError(wav, f"cannot read the sentence's audio clip: {exc.reason}", take=take) from exc
    metadata: dict[str, Any] = {"take": take or "", "character": ret.character or rig.character}
    if wav is None:
        metadata["motion_only"] = True

    out = Path(ctx.out_dir)
    fps = float(ret.fps)
    blend = _blend_weights(ctx, params, rig, displacements.shape[0], take)
    layers = []   # (deformer, file stem in the artifact, published stem): the first is <S>.usda
    if "skinning" in params.deformers:
        layers.append(("skinning", "", ""))
    if blend is not None:
        layers.append(("blendshapes", "blendshapes." if layers else "", "blendshapes." if layers else ""))
    anim = None
    for deformer, stem, published in layers:
        skinning = deformer == "skinning"
        moved = displacements if skinning else np.zeros_like(displacements)
        try:
            baked = None
            if params.bake_points:
                baked = deform(rig.points, usd_io.stored_weights(rig), moved)
                if blend is not None and not skinning and rig.blend_offsets is not None:
                    baked = baked + np.einsum("fs,svc->fvc", blend, rig.blend_offsets).astype(np.float32)
            layer = usd_io.anim_layer(
                rig, moved, ret.head_pose, fps=fps, sentence=sentence, text=text,
                audio_path=None if wav is None else f"./{sentence}.wav", audio_duration_s=duration,
                baked_points=baked, metadata={**metadata, "deformer": deformer},
                blend_weights=None if skinning else blend,
            )
        except ValueError as exc:
            raise InputError(Path(ctx.inputs["retarget"]) / Retargeted.FILE, str(exc), take=take) from exc
        written = usd_io.write_anim_layer(out / f"{stem}anim.{params.format}", layer)
        stage = usd_io.sentence_stage(layer, anim_file=f"./{sentence}.{published}anim.{params.format}",
                                      rig_file=f"{usd_io.RIG_DIR}/{rig_file.name}")
        usd_io.write_sentence_stage(out / f"{stem}stage.usda", stage)
        if anim is None:
            anim, anim_out = layer, written
    assert anim is not None   # deformers is never empty (UsdParams.check)
    if wav is not None:
        shutil.copyfile(wav, out / "audio.wav")
    record = UsdSentence(
        sentence=sentence, text=text, take=take, character=rig.character, fps=fps,
        n_frames=int(displacements.shape[0]), anim=anim_out.name, stage=f"{sentence}.usda",
        audio_duration_s=duration, baked=anim.baked_points is not None, up_axis=rig.up_axis,
        meters_per_unit=rig.meters_per_unit, motion_only=wav is None,
    )
    record.save(out)
    return dataclasses.asdict(record)


def _blend_weights(ctx: ItemContext, params: UsdParams, rig: usd_io.RigLayer, n_frames: int,
                   take: str | None) -> np.ndarray | None:
    """``(F, S)`` the sentence's blend weights (``weights``) when the corpus chooses blendshapes."""
    if "blendshapes" not in params.deformers:
        return None
    folder = ctx.inputs.get("weights")
    if folder is None:
        raise InputError(Path(ctx.inputs["retarget"]), "the corpus chooses the blendshapes deformer, but this "
                                                      "sentence's weights item did not succeed", take=take)
    solved = BlendWeights.load(folder)
    if len(solved.names) != len(rig.blend_shapes):
        raise InputError(Path(folder) / BlendWeights.FILE, f"{len(solved.names)} weights per frame, but the rig "
                                                           f"layer has {len(rig.blend_shapes)} blendshapes",
                         take=take)
    if solved.weights.shape[0] != n_frames:
        raise InputError(Path(folder) / BlendWeights.FILE, f"{solved.weights.shape[0]} frames of weights, the "
                                                           f"retarget has {n_frames}", take=take)
    return solved.weights


def _audio_clip(clip_dir: Path, sentence: str) -> Path | None:
    """The sentence's WAV clip in the align folder, or None for a motion-only sentence (its clip's
    ``audio_rate`` is 0: no WAV was cut)."""
    if SentenceClip.load(clip_dir / f"{sentence}.npz").audio_rate == 0:
        return None
    return clip_dir / f"{sentence}.wav"


def _rig_layer(folder: Path) -> tuple[Path, usd_io.RigLayer]:
    """The rig layer in the ``usd_rig`` artifact folder (``rig.usda`` or ``rig.usdc``) and its content."""
    files = [p for f in sorted(usd_io.FORMATS) if (p := folder / f"rig.{f}").exists()]
    if not files:
        raise InputError(folder / "rig.usdc", "no rig layer (rig.usdc or rig.usda)")
    try:
        return files[0], usd_io.read_rig_layer(files[0])
    except (OSError, ValueError) as exc:
        raise InputError(files[0], f"cannot read the rig layer: {exc}") from exc


def _joint_displacements(ret: Retargeted, rig: usd_io.RigLayer) -> np.ndarray:
    """``(F, J, 3)``: the feature points' displacements, plus the static joint's (zero, it stays
    at rest) when the rig layer carries it (:data:`~pipeline.characters.skinning.STATIC_JOINT`, last)."""
    d = ret.displacements
    if len(rig.joints) == d.shape[1] + 1 and rig.joints[-1] == STATIC_JOINT:
        d = np.concatenate([d, np.zeros_like(d[:, :1])], axis=1)
    return d
