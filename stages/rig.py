"""Rig stage: a character's skinning weights to its feature points (one item per character).

Loads the character manifest (:func:`pipeline.characters.manifest.load_character`), refuses
feature points off the surface, builds the rig (:func:`pipeline.characters.skinning.build_rig`:
surface-distance blend, lip seam, static skull, negligible weights pruned and the influences per
vertex capped as ``prune_below`` / ``max_influences`` say) and saves it as a
:class:`pipeline.artifacts.Rig` (``rig.npz``), with the character's placement sheet
(``sheet.png``, :mod:`pipeline.rendering.placement_sheet`; published as
``<character>/placement.png`` for the dashboard's character section). Without a GL context the
sheet is an image that says why it was not rendered: the rig itself needs no GL.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.characters.manifest import load_character
from pipeline.characters.model import Character, off_surface, surface_tolerance
from pipeline.characters.skinning import RigParams, build_rig
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError
from pipeline.formats.image import TextPainter, write_png
from pipeline.rendering.placement_sheet import BACKGROUND, LABEL_COLOUR, RenderUnavailable, placement_sheet

__all__ = ["SHEET", "Params", "run_item"]

SHEET = "sheet.png"

Params = RigParams


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Character partition: load the character, write ``rig.npz`` and ``sheet.png``.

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
    sheet = _write_sheet(character, Path(ctx.out_dir) / SHEET)
    # influences as a DCC counts them: the feature points and the static skull
    nnz = (rig.weights > 0).sum(axis=1) + (rig.static_weight > 0)
    return {
        "vertices": int(rig.rest_vertices.shape[0]),
        "feature_points": int(rig.feature_points.shape[0]),
        "max_influences": int(nnz.max()),
        "rigid_vertices": int((rig.static_weight >= 1.0).sum()),
        "sheet": sheet,
    }


def _write_sheet(character: Character, path: Path) -> str:
    """The placement sheet at ``path``; without GL an image saying so. Returns what was written."""
    painter = TextPainter()
    try:
        image, status = placement_sheet(character, painter).image, "rendered"
    except RenderUnavailable as exc:
        blank = np.empty((48, 1280, 3), np.uint8)
        blank[:] = BACKGROUND
        text = str(exc)
        image = painter.draw(blank, [(8, 6, text[:200], LABEL_COLOUR), (8, 24, text[200:400], LABEL_COLOUR)])
        status = f"not rendered: {exc}"
    write_png(path, image)
    return status


def _refuse_off_surface(character: Character, path: Path) -> None:
    """Feature points given as coordinates must lie on the mesh (as ``character check`` demands)."""
    off = [f"{name!r} ({d:.4g} {character.units})" for name, d in off_surface(character)]
    if off:
        tol = surface_tolerance(character)
        raise InputError(path, f"feature point(s) off the mesh surface (tolerance {tol:.3g} {character.units}): "
                               + ", ".join(off[:5]) + (f" and {len(off) - 5} more" if len(off) > 5 else ""))
