"""Blendshapes stage: a character's blendshape targets (one item per character).

Planned when the corpus chooses the ``blendshapes`` deformer (``output.deformers``). Reads the
character manifest's ``blendshapes:`` section (``targets``, ``replace``, ``names``), the rig
(:class:`pipeline.artifacts.Rig`) and, for generated targets, every take's
:class:`pipeline.artifacts.CleanTake` (or only ``basis_take``'s). The targets are
(:mod:`pipeline.characters.blendshape_rig`):

- ``targets: generated`` (the default for a mesh without targets): Chuang and Bregler's basis
  from the actor's performance, each frame retargeted through the RBF map and the rig's skinning;
- ``targets: mesh`` (the default for a mesh with targets): the mesh file's glTF morph targets or
  USD BlendShapes (:func:`pipeline.formats.mesh_targets.read_mesh_targets`);
- ``targets: <folder>``: one OBJ/PLY per shape with the mesh's topology, named by its stem;

then ``replace`` swaps in sculpted targets and ``names`` renames shapes on export (ARKit's 52).
Writes ``blendshapes.npz`` (:class:`pipeline.artifacts.Blendshapes`), ``blendshapes.json`` (what
each shape is and where it came from) and ``targets/<name>.obj`` (each target as a whole mesh in
the rig's vertex order: open it, sculpt it, name it under ``replace``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.artifacts import Blendshapes, CleanTake, Rig
from pipeline.characters.blendshape_rig import (
    BlendshapeParams,
    TargetSet,
    actor_basis,
    basis_problem,
    character_basis,
    driving_displacements,
    export_names,
    replace_targets,
    retarget_basis,
    solvable,
)
from pipeline.characters.manifest import read_character_manifest
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError
from pipeline.formats.artifacts import save_json
from pipeline.formats.mesh import write_obj
from pipeline.formats.mesh_targets import read_mesh_targets, read_target_file, read_target_folder

__all__ = ["Params", "run_item"]

Params = BlendshapeParams


def run_item(ctx: ItemContext) -> dict[str, Any]:
    """Character partition: write ``blendshapes.npz``, ``blendshapes.json`` and ``targets/``."""
    params: BlendshapeParams = ctx.params
    manifest = Path(ctx.inputs["manifest"])
    doc = read_character_manifest(manifest)
    section = dict(doc.get("blendshapes") or {})
    rig = Rig.load(ctx.inputs["rig"])
    targets = _targets(ctx, params, doc, section, rig, manifest)
    sculpts = {}
    for shape, file in (section.get("replace") or {}).items():
        path = (manifest.parent / file).resolve()
        sculpts[shape] = (read_target_file(path, rig.rest_vertices, faces=rig.faces), f"sculpt {path.name}")
    try:
        targets = replace_targets(targets, sculpts, rig.feature_vertex)
        names = export_names(targets.ids, section.get("names") or {})
    except ValueError as exc:
        raise InputError(manifest, str(exc)) from exc
    problem = basis_problem(targets.basis, targets.ids)
    if problem is not None:
        raise InputError(manifest, f"the blendshape targets cannot be solved for: {problem}")
    unseen = [i for i, ok in zip(targets.ids, solvable(targets.basis), strict=True) if not ok]
    art = Blendshapes(
        basis=targets.basis, offsets=targets.offsets.astype(np.float32), ids=targets.ids, names=names,
        sources=targets.sources, space=targets.space, feature_markers=rig.feature_markers,
        character=rig.character, units=rig.units,
    )
    out = Path(ctx.out_dir)
    art.save(out)
    (out / "targets").mkdir(exist_ok=True)
    for name, offset in zip(names, art.offsets, strict=True):
        write_obj(out / "targets" / f"{name}.obj", rig.rest_vertices + offset, rig.faces)
    moved = np.linalg.norm(art.offsets, axis=2).max(axis=1)
    shapes = [{"id": i, "name": n, "source": s, "max_offset": float(m), "solved": i not in unseen}
              for i, n, s, m in zip(targets.ids, names, targets.sources, moved, strict=True)]
    save_json(out / "blendshapes.json", {"character": rig.character, "space": targets.space,
                                         "units": rig.units, "shapes": shapes})
    # shapes no feature point sees (eye-look, tongue) keep weight 0: said, not hidden
    return {"shapes": len(names), "space": targets.space, "replaced": sorted(sculpts), "unsolved": unseen,
            "max_offset": float(moved.max()) if moved.size else 0.0}


def _targets(ctx: ItemContext, params: BlendshapeParams, doc: dict[str, Any], section: dict[str, Any], rig: Rig,
             manifest: Path) -> TargetSet:
    """The target set the section asks for (before ``replace``)."""
    kind = section.get("targets")
    mesh = Path(doc["mesh"])
    found: dict[str, np.ndarray] = {}
    source = f"mesh {mesh.name}"
    if kind in (None, "mesh"):
        found = read_mesh_targets(mesh, part=doc.get("mesh_part"))
        if kind == "mesh" and not found:
            raise InputError(mesh, "the character manifest says blendshapes.targets: mesh, but the mesh file has "
                                   "no blendshape targets (glTF morph targets or USD BlendShapes)")
    elif kind != "generated":
        folder = (manifest.parent / kind).resolve()
        found = read_target_folder(folder, rig.rest_vertices, faces=rig.faces)
        if not found:
            raise InputError(folder, "blendshapes.targets names a folder with no OBJ or PLY target")
        source = f"folder {folder.name}"
    if found:
        offsets = np.stack([found[n] for n in found])
        basis = character_basis(offsets, rig.feature_vertex)
        return TargetSet(basis, offsets, tuple(found), tuple(f"{source}: {n}" for n in found), "character")
    return _generated(ctx, params, rig)


def _generated(ctx: ItemContext, params: BlendshapeParams, rig: Rig) -> TargetSet:
    """Chuang and Bregler's basis from the clean takes, retargeted onto the rig."""
    # each clean artifact is build/artifacts/clean/<take>/<key>/: the take is the folder above
    folders = {Path(p).parent.name: Path(p) for p in ctx.inputs["clean"]}
    if params.basis_take is not None:
        folders = {t: p for t, p in folders.items() if t == params.basis_take}
        if not folders:
            raise InputError(Path(ctx.inputs["manifest"]),
                             f"blendshapes.basis_take {params.basis_take!r} is not a take of this corpus run")
    performances = []
    for take_id, folder in sorted(folders.items()):
        take = CleanTake.load(folder / CleanTake.FILE)
        try:
            disp, neutral = driving_displacements(take.face, take.face[take.neutral_frame], take.labels,
                                                  rig.feature_markers)
        except ValueError as exc:
            raise InputError(folder / CleanTake.FILE, f"cannot build the blendshape basis: {exc}",
                             take=take_id) from exc
        performances.append((take_id, disp, neutral))
    try:
        basis = actor_basis(performances, params.shapes)
        offsets, _ = retarget_basis(basis, rig.rest_vertices, rig.feature_points, rig.weights, rig.feature_markers,
                                    params)
    except ValueError as exc:
        raise InputError(Path(ctx.inputs["manifest"]), f"cannot generate the blendshape targets: {exc}") from exc
    return TargetSet(basis.displacements, offsets, basis.ids, basis.sources, "actor")
