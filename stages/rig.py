"""Rig stage: a character's skinning weights to its feature points (one item per character).

Loads the character manifest (:func:`pipeline.characters.manifest.load_character`), refuses
feature points off the surface, builds the rig (:func:`pipeline.characters.skinning.build_rig`:
surface-distance blend, lip seam, static skull) and saves it as a
:class:`pipeline.artifacts.Rig` (``rig.npz``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pipeline.characters.manifest import load_character
from pipeline.characters.model import Character, off_surface, surface_tolerance
from pipeline.characters.skinning import RigParams, build_rig
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError

__all__ = ["Params", "run_item"]

Params = RigParams


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Character partition: load the character, write ``rig.npz``.

    Raises
    ------
    InputError
        The manifest does not load, a feature point is off the surface, or the mesh cannot be
        rigged (face indices out of range, two feature points on one vertex): names the file.
    """
    params: RigParams = ctx.params
    path = Path(ctx.inputs["manifest"])
    try:
        character = load_character(path)
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(path, f"cannot load character: {exc}") from exc
    _refuse_off_surface(character, path)
    try:
        rig = build_rig(character, params)
    except ValueError as exc:
        # the parameters were checked at plan time: what is left is the character's mesh or points
        raise InputError(character.mesh_path or path, f"cannot rig the character {character.name!r}: {exc}") from exc
    rig.save(ctx.out_dir)
    nnz = (rig.weights > 0).sum(axis=1)
    return {
        "vertices": int(rig.rest_vertices.shape[0]),
        "feature_points": int(rig.feature_points.shape[0]),
        "max_influences": int(nnz.max()),
        "rigid_vertices": int((rig.static_weight >= 1.0).sum()),
    }


def _refuse_off_surface(character: Character, path: Path) -> None:
    """Feature points given as coordinates must lie on the mesh (as ``character check`` demands)."""
    off = [f"{name!r} ({d:.4g} {character.units})" for name, d in off_surface(character)]
    if off:
        tol = surface_tolerance(character)
        raise InputError(path, f"feature point(s) off the mesh surface (tolerance {tol:.3g} {character.units}): "
                               + ", ".join(off[:5]) + (f" and {len(off) - 5} more" if len(off) > 5 else ""))
