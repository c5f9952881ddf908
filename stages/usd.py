"""One sentence on one character as USD: an animation layer and a small stage that plays it.

Shapes: ``displacements (F, K, 3)`` feature-point displacements (character units, output fps),
``head_pose (F, 4, 4)`` rigid head motion (column-vector convention), ``vertices (F, V, 3)``
float32 deformed points (only with ``bake_points``). Prim paths are in :mod:`pipeline.formats.usd`.

Published layout (relative paths inside the layers are valid there)::

    <character>/usd/rig.usdc
    <character>/usd/sentences/<S>.anim.usdc   joint translations, head xform, audio, metadata
    <character>/usd/sentences/<S>.usda        sublayers ./<S>.anim.usdc over ../rig.usdc
    <character>/usd/sentences/<S>.wav
"""

from __future__ import annotations

import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf

from pipeline.errors import InputError
from pipeline.formats import usd as usd_io
from pipeline.formats.artifacts import load_npz, save_json
from stages.retarget import deform
from stages.usd_rig import STATIC_JOINT

__all__ = ["anim_layer", "deform_stored", "run_item", "sentence_stage"]

RIG_DIR = ".."           # the rig layer, seen from the sentences folder


def deform_stored(rig: usd_io.RigLayer, displacements: np.ndarray) -> np.ndarray:
    """``v_f = v_0 + W d_f`` with the weights the rig layer stores: ``(F, V, 3)`` float32.

    Parameters
    ----------
    rig : RigLayer
    displacements : (F, K, 3) ndarray
    """
    d = _check_displacements(displacements, len(rig.joints))
    w = usd_io.dense_weights(rig.joint_indices, rig.joint_weights, len(rig.joints))
    return deform(rig.points, w, d)


def anim_layer(
    rig: usd_io.RigLayer,
    displacements: np.ndarray,
    head_pose: np.ndarray | None,
    *,
    fps: float,
    sentence: str,
    text: str,
    audio_path: str | None,
    audio_duration_s: float = 0.0,
    bake_points: bool = False,
    metadata: Mapping[str, Any] | None = None,
) -> usd_io.AnimLayer:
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
        The WAV clip relative to the layer (e.g. ``"./S0001.wav"``); it starts at frame 0.
    audio_duration_s : float
        Clip length; the SpatialAudio prim ends at ``audio_duration_s * fps``.
    bake_points : bool
        Also write the deformed points, time-sampled, on a plain mesh.
    """
    d = _check_displacements(displacements, len(rig.joints))
    n = d.shape[0]
    if head_pose is not None and np.shape(head_pose) != (n, 4, 4):
        raise ValueError(f"`head_pose` must have shape ({n}, 4, 4), got {np.shape(head_pose)}")
    if not fps > 0:
        raise ValueError(f"`fps` must be > 0, got {fps}")
    translations = (np.asarray(rig.joint_positions, dtype=np.float64)[None] + d).astype(np.float32)
    return usd_io.AnimLayer(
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
        baked_points=deform_stored(rig, d) if bake_points else None,
        faces=rig.faces if bake_points else None,
    )


def sentence_stage(
    anim: usd_io.AnimLayer, *, anim_file: str, rig_file: str
) -> usd_io.SentenceStage:
    """The stage that composes ``anim_file`` (stronger) over ``rig_file``, both relative."""
    return usd_io.SentenceStage(
        character=anim.character,
        fps=anim.fps,
        n_frames=int(anim.joint_translations.shape[0]),
        sublayers=(anim_file, rig_file),
        up_axis=anim.up_axis,
        meters_per_unit=anim.meters_per_unit,
        metadata={"sentence": anim.sentence, "text": anim.text, **anim.metadata},
    )


def run_item(ctx: Any) -> dict:
    """Write ``anim.usdc``, ``stage.usda``, ``audio.wav`` and ``sentence.json`` for one sentence.

    Inputs: ``usd_rig`` (the rig layer's artifact folder), ``retarget`` (``retarget.npz``) and
    ``clip`` (the align folder holding ``<sentence>.wav``).
    """
    fmt = str(ctx.params.get("format", "usdc"))
    if fmt not in usd_io.FORMATS:
        raise ValueError(f"parameter `format` must be one of {sorted(usd_io.FORMATS)}, got {fmt!r}")
    sentence = (ctx.sentence or {}).get("id") or ctx.partition.get("sentence")
    text = (ctx.sentence or {}).get("text", "")
    take = (ctx.take or {}).get("id")

    rig_dir = Path(ctx.inputs["usd_rig"])
    rig_files = [p for f in sorted(usd_io.FORMATS) if (p := rig_dir / f"rig.{f}").exists()]
    if not rig_files:
        raise InputError(rig_dir / "rig.usdc", "no rig layer (rig.usdc or rig.usda)", take=take)
    try:
        rig = usd_io.read_rig_layer(rig_files[0])
    except (OSError, ValueError) as exc:
        raise InputError(rig_files[0], f"cannot read the rig layer: {exc}", take=take) from exc

    retarget_path = Path(ctx.inputs["retarget"]) / "retarget.npz"
    try:
        arrays, meta = load_npz(retarget_path)
        displacements = arrays["displacements"]
        if len(rig.joints) == displacements.shape[1] + 1 and rig.joints[-1] == STATIC_JOINT:
            # The rig layer carries the static skull joint: it stays at rest.
            displacements = np.concatenate([displacements, np.zeros_like(displacements[:, :1])], axis=1)
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(retarget_path, f"cannot read: {exc}", take=take) from exc
    fps = float(meta.get("fps", ctx.params.get("fps", 25.0)))

    wav = Path(ctx.inputs["clip"]) / f"{sentence}.wav"
    try:
        info = sf.info(str(wav))
    except (OSError, RuntimeError) as exc:
        raise InputError(wav, f"cannot read the sentence's audio clip: {exc}", take=take) from exc

    out = Path(ctx.out_dir)
    try:
        anim = anim_layer(
            rig, displacements, arrays.get("head_pose"), fps=fps, sentence=sentence, text=text,
            audio_path=f"./{sentence}.wav", audio_duration_s=float(info.duration),
            bake_points=bool(ctx.params.get("bake_points", False)),
            metadata={"take": take or "", "character": meta.get("character", rig.character)},
        )
    except ValueError as exc:
        raise InputError(retarget_path, str(exc), take=take) from exc
    anim_out = usd_io.write_anim_layer(out / f"anim.{fmt}", anim)
    stage = sentence_stage(
        anim, anim_file=f"./{sentence}.anim.{fmt}", rig_file=f"{RIG_DIR}/{rig_files[0].name}"
    )
    usd_io.write_sentence_stage(out / "stage.usda", stage)
    shutil.copyfile(wav, out / "audio.wav")
    summary = {
        "sentence": sentence,
        "text": text,
        "take": take,
        "character": rig.character,
        "fps": fps,
        "n_frames": int(displacements.shape[0]),
        "anim": anim_out.name,
        "stage": f"{sentence}.usda",
        "audio_duration_s": float(info.duration),
        "baked": anim.baked_points is not None,
        "up_axis": rig.up_axis,
        "meters_per_unit": rig.meters_per_unit,
    }
    save_json(out / "sentence.json", summary)
    return summary


def _check_displacements(displacements: np.ndarray, k: int) -> np.ndarray:
    d = np.asarray(displacements, dtype=np.float64)
    if d.ndim != 3 or d.shape[1:] != (k, 3) or d.shape[0] < 1:
        raise ValueError(f"`displacements` must have shape (F, {k}, 3), got {d.shape}")
    return d
