"""The rig layer of one character: a UsdSkel skeleton with one joint per feature point.

Shapes: ``rest_vertices (V, 3)``, ``faces (T, 3)``, ``feature_points (K, 3)``, ``weights (V, K)``
(rows sum to one), stored as ``joint_indices / joint_weights (V, E)``. The layer layout is in
:mod:`pipeline.formats.usd`.

By default every nonzero weight is stored (``E`` = the largest number of nonzero weights of a
vertex), so UsdSkel deforms exactly like the pipeline's ``v_f = v_0 + W d_f``. With
``max_influences`` set lower, the rows are truncated and renormalised; the summary reports how
far the stored weights are from the pipeline's, and consumers that must agree with the layer
should deform with :func:`stored_weights`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError
from pipeline.formats import usd as usd_io
from pipeline.formats.artifacts import load_npz

__all__ = ["STATIC_JOINT", "rig_layer", "run_item", "stored_weights"]

STATIC_JOINT = "static_skull"   # the joint of the rig's rigid region: never moves


def rig_layer(
    rest_vertices: np.ndarray,
    faces: np.ndarray,
    feature_points: np.ndarray,
    weights: np.ndarray,
    *,
    character: str,
    feature_names: Sequence[str],
    up_axis: str = "Y",
    meters_per_unit: float = 0.01,
    max_influences: int | None = None,
    display_color: Sequence[float] = (0.8, 0.7, 0.6),
    metadata: Mapping[str, Any] | None = None,
) -> usd_io.RigLayer:
    """The rig layer's content from the rig artifact's arrays.

    Parameters
    ----------
    rest_vertices : (V, 3) ndarray
    faces : (T, 3) int ndarray
    feature_points : (K, 3) ndarray
        Joint positions at bind and rest time.
    weights : (V, K) ndarray
        Deformation weights, rows summing to one.
    character : str
        Root prim name (made a valid identifier).
    feature_names : sequence of str, length K
        Joint names (made valid and unique).
    max_influences : int, optional
        Keep this many weights per vertex (``None``: all nonzero ones, lossless).

    Raises
    ------
    ValueError
        On inconsistent shapes.
    """
    rest_vertices = np.asarray(rest_vertices, dtype=np.float64)
    feature_points = np.asarray(feature_points, dtype=np.float64)
    weights = np.asarray(weights)
    faces = np.asarray(faces)
    if rest_vertices.ndim != 2 or rest_vertices.shape[1] != 3:
        raise ValueError(f"`rest_vertices` must have shape (V, 3), got {rest_vertices.shape}")
    v = rest_vertices.shape[0]
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"`faces` must have shape (T, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= v):
        raise ValueError(f"`faces` must index the {v} vertices, got range "
                         f"[{faces.min()}, {faces.max()}]")
    if feature_points.ndim != 2 or feature_points.shape[1] != 3:
        raise ValueError(f"`feature_points` must have shape (K, 3), got {feature_points.shape}")
    k = feature_points.shape[0]
    if weights.shape != (v, k):
        raise ValueError(f"`weights` must have shape ({v}, {k}), got {weights.shape}")
    if len(feature_names) != k:
        raise ValueError(f"`feature_names` must have length {k}, got {len(feature_names)}")
    if len(display_color) != 3:
        raise ValueError(f"`display_color` must have 3 components, got {len(display_color)}")
    indices, values = usd_io.sparse_weights(weights, max_influences=max_influences)
    return usd_io.RigLayer(
        character=usd_io.prim_name(character),
        points=rest_vertices.astype(np.float32),
        faces=faces.astype(np.int32),
        joints=usd_io.joint_tokens(feature_names),
        joint_positions=feature_points,
        joint_indices=indices,
        joint_weights=values,
        display_color=(float(display_color[0]), float(display_color[1]), float(display_color[2])),
        up_axis=up_axis,
        meters_per_unit=float(meters_per_unit),
        metadata=dict(metadata or {}),
    )


def stored_weights(rig: usd_io.RigLayer) -> np.ndarray:
    """The dense ``(V, K)`` float32 weights the rig layer actually stores."""
    return usd_io.dense_weights(rig.joint_indices, rig.joint_weights, len(rig.joints))


def run_item(ctx: Any) -> dict:
    """Write ``rig.usdc`` (or ``rig.usda`` with ``format: usda``) for one character."""
    fmt = str(ctx.params.get("format", "usdc"))
    if fmt not in usd_io.FORMATS:
        raise ValueError(f"parameter `format` must be one of {sorted(usd_io.FORMATS)}, got {fmt!r}")
    rig_path = Path(ctx.inputs["rig"]) / "rig.npz"
    try:
        arrays, meta = load_npz(rig_path)
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(rig_path, f"cannot read: {exc}") from exc
    missing = {"rest_vertices", "faces", "feature_points", "weights"} - set(arrays)
    if missing:
        raise InputError(rig_path, f"missing arrays {sorted(missing)}")
    weights, feature_points = arrays["weights"], arrays["feature_points"]
    feature_names = list(meta.get("feature_names") or [f"fp{i:02d}" for i in range(len(feature_points))])
    static = arrays.get("static_weight")
    if static is not None and float(np.max(static, initial=0.0)) > 0.0:
        # The rig's rigid skull is an implicit static joint (rows of ``weights`` sum to 1 minus
        # ``static_weight``). UsdSkel does not renormalise, so it becomes a real joint that never
        # moves: the animation layer keeps it at rest.
        weights = np.concatenate([weights, static[:, None].astype(weights.dtype)], axis=1)
        feature_points = np.concatenate([feature_points, arrays["rest_vertices"].mean(axis=0)[None]])
        feature_names.append(STATIC_JOINT)
    character = meta.get("character") or ctx.partition.get("character")
    color = (ctx.character or {}).get("display_color") or ctx.params.get(
        "display_color", (0.8, 0.7, 0.6)
    )
    max_inf = ctx.params.get("max_influences")
    try:
        rig = rig_layer(
            arrays["rest_vertices"], arrays["faces"], feature_points,
            weights, character=character,
            feature_names=feature_names,
            up_axis=str(meta.get("up_axis", "Y")).upper(),
            meters_per_unit=float(meta.get("meters_per_unit", 0.01)),
            max_influences=None if max_inf is None else int(max_inf),
            display_color=color,
            metadata={"character": character, "units": meta.get("units", "")},
        )
    except ValueError as exc:
        raise InputError(rig_path, str(exc)) from exc
    out = usd_io.write_rig_layer(Path(ctx.out_dir) / f"rig.{fmt}", rig)
    weight_error = float(np.abs(stored_weights(rig) - weights).sum(axis=1).max())
    findings = usd_io.validate(out)
    return {
        "file": out.name,
        "vertices": int(rig.points.shape[0]),
        "joints": len(rig.joints),
        "influences_per_vertex": int(rig.joint_indices.shape[1]),
        "max_weight_error": weight_error,
        "validation_findings": len(findings),
    }
