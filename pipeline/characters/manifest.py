"""Character manifests: reading and checking one, and writing one for any mesh.

A character manifest (``manifests/characters/<name>.yaml``, schema
``schemas/character.schema.json``) names a mesh, feature points on it (3D coordinates snapped
to the surface, or vertex ids), the actor marker that drives each feature point, deformation
regions (vertex ids, rules, or ``automatic``), a render camera and the units.

- :func:`read_character_manifest` validates a manifest and returns it with its paths resolved;
- :func:`load_character` also loads the mesh, places the feature points and resolves the regions
  (:mod:`pipeline.characters.regions`): the frozen :class:`~pipeline.characters.model.Character`;
- :func:`check_character` collects findings (``ok``, ``errors``, ``warnings``, ``summary``);
- :func:`init_character` writes a manifest for any mesh by fitting the actor's neutral face
  (:mod:`pipeline.characters.placement`): Table 1's, or a corpus's own (:func:`corpus_template`).

Meshes are read by :mod:`pipeline.formats.mesh`. Shapes: ``vertices (V, 3)`` float64,
``faces (T, 3)`` int64, ``feature_points (K, 3)`` float64.
"""

from __future__ import annotations

import os
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from pipeline.characters import placement, regions
from pipeline.characters.model import REGION_NAMES, Character, off_surface, surface_tolerance
from pipeline.errors import InputError, ManifestError
from pipeline.formats import mesh as mesh_io
from pipeline.mocap import markerset
from pipeline.names import name_problem

if TYPE_CHECKING:
    from pipeline.engine.manifests import Corpus

__all__ = [
    "InitReport",
    "NeutralTemplate",
    "check_character",
    "corpus_template",
    "format_check",
    "init_character",
    "load_character",
    "place_character",
    "read_character_manifest",
]


# --------------------------------------------------------------------------------------------
# Reading


def read_character_manifest(path: str | Path) -> dict[str, Any]:
    """Read and validate a character manifest; return it as a dict with paths made absolute.

    The dict is the manifest plus ``manifest`` (absolute path of the file) and ``mesh``
    (absolute path of the mesh). Checks beyond the schema: the mesh file exists and has a known
    suffix, every ``markers`` value names a feature point (the keys are the marker set's labels,
    checked against a corpus by ``validate``), every ``roles`` value is a Table 1 label, and every
    feature point named by a region rule exists.

    Raises
    ------
    ManifestError
        Naming the file, the key path and what was expected.
    """
    from pipeline.engine.manifests import load_yaml, validate

    path = Path(path).resolve()
    doc = load_yaml(path)
    validate(doc, "character.schema.json", path)
    mesh = _mesh_path(doc, path)
    _check_markers(doc, path)
    _check_region_rules(doc, path)
    out = dict(doc)
    out["manifest"] = str(path)
    out["mesh"] = str(mesh)
    return out


def _mesh_path(doc: dict[str, Any], path: Path) -> Path:
    mesh = Path(doc["mesh"])
    mesh = (mesh if mesh.is_absolute() else path.parent / mesh).resolve()
    if mesh.suffix.lower() not in mesh_io.MESH_SUFFIXES:
        raise ManifestError(path, "mesh", f"unsupported mesh format {mesh.suffix!r}; expected one of "
                                          f"{', '.join(sorted(mesh_io.MESH_SUFFIXES))}")
    if not mesh.is_file():
        raise ManifestError(path, "mesh", f"mesh file not found: {mesh}")
    return mesh


def _check_markers(doc: dict[str, Any], path: Path) -> None:
    features = doc["feature_points"]
    for label, feature in doc["markers"].items():
        if feature not in features:
            raise ManifestError(path, f"markers.{label}",
                                f"feature point {feature!r} is not defined under feature_points")
    for label, role in doc.get("roles", {}).items():
        if label not in doc["markers"]:
            raise ManifestError(path, f"roles.{label}", f"{label!r} is not a key of markers")
        if role not in markerset.LABELS:
            raise ManifestError(path, f"roles.{label}", f"unknown role {role!r}; a role is a label of Table 1 "
                                                        "(pipeline/mocap/markerset.py, e.g. LIP_UP_MID, CHIN)")


def _check_region_rules(doc: dict[str, Any], path: Path) -> None:
    features = doc["feature_points"]
    for region, rule in doc.get("regions", {}).items():
        if not isinstance(rule, dict):
            continue
        for key in ("of", "closer_than"):
            names = rule.get(key, [])
            if names == "all":
                continue
            for i, name in enumerate(names):
                if name not in features:
                    raise ManifestError(path, f"regions.{region}.{key}[{i}]",
                                        f"feature point {name!r} is not defined under feature_points")


# --------------------------------------------------------------------------------------------
# Loading


def load_character(path: str | Path) -> Character:
    """Validate a character manifest, load its mesh and resolve feature points and regions.

    Coordinate feature points are snapped to the closest surface point (``snap_distance`` keeps
    how far they were); ``feature_vertex`` is the nearest vertex of the triangle they land on.
    Feature points are ordered as the driving markers are in :data:`pipeline.mocap.markerset.LABELS`;
    feature points that no marker drives are left out.

    Raises
    ------
    ManifestError
        The manifest does not validate, or names a vertex the mesh does not have.
    InputError
        The mesh file cannot be read.
    """
    doc = read_character_manifest(path)
    file = doc["manifest"]
    vertices, faces = mesh_io.load_mesh(doc["mesh"], part=doc.get("mesh_part"))
    label_of = {feature: label for label, feature in doc["markers"].items()}
    role_of = character_roles(doc)
    driven = _driven_features(doc, file)
    points, vertex, snap = _place_features(vertices, faces, doc["feature_points"], driven, file)
    resolved = regions.build_regions(
        vertices, faces, {f: int(vertex[i]) for i, f in enumerate(driven)},
        rules=doc.get("regions", {}), feature_labels={f: role_of[label_of[f]] for f in driven},
    )
    for name, ids in resolved.items():
        if len(ids) and (ids.min() < 0 or ids.max() >= len(vertices)):
            raise ManifestError(file, f"regions.{name}", f"vertex ids must be in 0..{len(vertices) - 1}, "
                                                         f"got {int(ids.max())}")
    return Character(
        name=doc["name"],
        vertices=vertices,
        faces=faces,
        feature_names=tuple(driven),
        feature_points=points,
        feature_vertex=vertex,
        feature_markers=tuple(label_of[f] for f in driven),
        regions=resolved,
        camera=dict(doc.get("camera") or {}),
        units=doc["units"],
        meters_per_unit=float(doc["meters_per_unit"]),
        up_axis=doc["up_axis"],
        manifest=file,
        mesh_path=doc["mesh"],
        mesh_part=doc.get("mesh_part"),
        facing=doc.get("facing", "+Z"),
        snap_distance=snap,
        feature_roles=tuple(role_of[label_of[f]] for f in driven),
    )


def character_roles(doc: dict[str, Any]) -> dict[str, str]:
    """Driving label -> Table 1 role (``"?label"`` when none): the manifest's ``roles``, else each
    Table 1 label its own role (see :func:`pipeline.mocap.markerset.role_names`)."""
    labels = list(doc["markers"])
    given = {x: x for x in labels if x in markerset.LABELS} if "roles" not in doc else dict(doc["roles"])
    return dict(zip(labels, markerset.role_names(labels, given), strict=True))


def _driven_features(doc: dict[str, Any], file: str) -> list[str]:
    """The feature points some marker drives, each once: Table 1's labels in its order, then any
    other marker set's labels in the manifest's order."""
    table1 = [label for label in markerset.LABELS if label in doc["markers"]]
    order = table1 + [label for label in doc["markers"] if label not in set(table1)]
    driven = [doc["markers"][label] for label in order]
    if len(set(driven)) != len(driven):
        twice = sorted({f for f in driven if driven.count(f) > 1})
        raise ManifestError(file, "markers", f"feature point(s) {twice} driven by more than one marker")
    return driven


def _place_features(
    vertices: np.ndarray, faces: np.ndarray, features: dict[str, Any], driven: list[str], file: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``points (K, 3)``, ``vertex (K,)`` and ``snap (K,)`` distance of the driven feature points:
    vertex ids as they are, coordinates snapped to the closest surface point."""
    points = np.zeros((len(driven), 3))
    vertex = np.zeros(len(driven), dtype=np.int64)
    snap = np.zeros(len(driven))
    coord = [i for i, f in enumerate(driven) if isinstance(features[f], list)]
    for i, f in enumerate(driven):
        value = features[f]
        if isinstance(value, int):
            if not 0 <= value < len(vertices):
                raise ManifestError(file, f"feature_points.{f}",
                                    f"vertex id {value} out of range; the mesh has {len(vertices)} vertices")
            vertex[i] = value
            points[i] = vertices[value]
    if coord:
        raw = np.array([features[driven[i]] for i in coord], dtype=np.float64)
        closest, distance, triangle = mesh_io.closest_points(vertices, faces, raw)
        points[coord], snap[coord] = closest, distance
        vertex[coord] = placement.nearest_corner(vertices, faces, closest, triangle)
    return points, vertex, snap


# --------------------------------------------------------------------------------------------
# Checking


def check_character(path: str | Path) -> dict[str, Any]:
    """Check a character manifest and its mesh; findings, never an exception.

    Errors: the manifest or mesh does not load; the mesh cannot be a head (flat, too few
    triangles: :func:`pipeline.characters.placement.mesh_problems`); the feature points do not sit
    as a face does for the manifest's ``facing`` and ``up_axis``
    (:func:`pipeline.characters.placement.placement_problems`: on several parts of the mesh, the
    mouth not on the front or not below the eyes, left and right swapped; feature points are
    vertex ids, so an edited ``facing:`` is checked against where they are, and the error says
    to re-run ``init`` with the right one); a coordinate feature point lies farther than 0.5% of
    the bounding-box diagonal from the surface; a lip feature point's vertex is in neither lip
    region; the lip regions share vertices; two feature points share a vertex; the face is
    crowded onto a bill or snout, or its chin or jaw on the neck or body
    (:func:`pipeline.characters.placement.fit_problems` of
    :func:`~pipeline.characters.placement.fit_measures`, in ``summary["fit"]``).
    Warnings: the face stretched from a muzzle's end to its forehead (``fit_problems``); fewer
    than 5000 vertices; fewer than the 13 mouth markers mapped; an empty region although its
    feature points are mapped; no mouth slit; the facing estimated from the mesh
    alone for the manifest's up (:func:`pipeline.characters.placement.estimate_facing`) is
    confident and another; the up estimated with the facing
    (:func:`pipeline.characters.placement.estimate_orientation`) is confident and another.

    Returns
    -------
    dict
        ``ok`` (bool), ``errors`` and ``warnings`` (lists of str), ``summary`` (dict).
    """
    summary: dict[str, Any] = {"manifest": str(path)}
    try:
        character = load_character(path)
    except (ManifestError, InputError) as exc:
        return {"ok": False, "errors": [str(exc)], "warnings": [], "summary": summary}
    errors = _check_errors(character)
    warnings, missing, slit = _check_warnings(character)
    v, found = character.vertices, character.regions
    up = "+" + character.up_axis
    fit = placement.fit_measures(v, character.faces, character.feature_vertex, character.roles,
                                 facing=character.facing, up=up)
    fit_errors, fit_warnings = placement.fit_problems(fit)
    errors += fit_errors
    warnings += fit_warnings
    oriented = placement.estimate_orientation(v, character.faces)
    estimate = oriented.facings[up]
    if estimate.confident and estimate.facing != character.facing:
        warnings.append(f"the mesh looks along {estimate.facing} (confidence {estimate.confidence:.2f}), the "
                        f"manifest says facing {character.facing}")
    if oriented.confident and oriented.up != up:
        warnings.append(f"the mesh's up looks like {oriented.up} (facing {oriented.facing}, confidence "
                        f"{oriented.confidence:.2f}), the manifest says up {up}")
    left = np.cross(placement.up_vector(up), placement.up_vector(character.facing))
    face_width = float(np.ptp(character.feature_points @ left)) if len(character.feature_points) else 0.0
    summary.update({
        "facing": character.facing,
        "up": up,
        "facing_estimate": {"facing": estimate.facing, "confidence": estimate.confidence,
                            "candidates": [list(c) for c in estimate.ranking]},
        "orientation_estimate": {"facing": oriented.facing, "up": oriented.up, "confidence": oriented.confidence,
                                 "candidates": [list(c) for c in oriented.ranking[:4]]},
        "face_width": round(face_width, 6),
        "face_width_mm": round(face_width * character.meters_per_unit * 1000.0, 2),
        "fit": fit,
        "name": character.name,
        "mesh": character.mesh_path,
        "vertices": len(v),
        "faces": len(character.faces),
        "feature_points": len(character.feature_names),
        "mouth_markers": 13 - len(missing),
        "regions": {k: len(x) for k, x in found.items()},
        "extent": [round(float(x), 4) for x in np.ptp(v, axis=0)],
        "units": character.units,
        "meters_per_unit": character.meters_per_unit,
        "max_snap_distance": float(character.snap_distance.max()) if len(character.snap_distance) else 0.0,
        "surface_tolerance": surface_tolerance(character),
        "mouth_slit": slit,
    })
    return {"ok": not errors, "errors": errors, "warnings": warnings, "summary": summary}


def _lips(character: Character) -> tuple[np.ndarray, np.ndarray]:
    none = np.zeros(0, np.int64)
    return character.regions.get("upper_lip", none), character.regions.get("lower_lip", none)


def _check_errors(character: Character) -> list[str]:
    """A mesh that cannot be a head, feature points not laid out as a face for the manifest's
    facing and up, off-surface feature points, lip points outside the lips, shared vertices."""
    errors = placement.mesh_problems(character.vertices, character.faces)
    if not errors:
        errors = placement.placement_problems(character.vertices, character.faces, character.feature_names,
                                              character.feature_vertex, character.roles,
                                              facing=character.facing, up="+" + character.up_axis)
    tol = surface_tolerance(character)
    errors += [f"feature point {name!r} is {d:.4g} {character.units} off the surface (tolerance {tol:.3g})"
               for name, d in off_surface(character)]
    up, lo = _lips(character)
    lips = set(up.tolist()) | set(lo.tolist())
    for name, label, role, vid in zip(character.feature_names, character.feature_markers, character.roles,
                                      character.feature_vertex, strict=True):
        if role in markerset.LIPS and int(vid) not in lips:
            shown = label if label == role else f"{label}, role {role}"
            errors.append(f"lip feature point {name!r} ({shown}) vertex {int(vid)} is in neither "
                          "upper_lip nor lower_lip")
    shared = np.intersect1d(up, lo)
    if len(shared):
        errors.append(f"upper_lip and lower_lip share {len(shared)} vertices (e.g. {int(shared[0])})")
    seen: dict[int, str] = {}
    for name, vid in zip(character.feature_names, character.feature_vertex, strict=True):
        if int(vid) in seen:
            errors.append(f"feature points {seen[int(vid)]!r} and {name!r} share vertex {int(vid)}")
        seen[int(vid)] = name
    return errors


def _check_warnings(character: Character) -> tuple[list[str], list[str], bool]:
    """``(warnings, missing mouth markers, has a mouth slit)``."""
    warnings: list[str] = []
    if len(character.vertices) < 5000:
        warnings.append(f"mesh has {len(character.vertices)} vertices; at least 5000 deform smoothly")
    missing = [m for m in markerset.MOUTH13 if m not in character.roles]
    if missing:
        warnings.append(f"{13 - len(missing)} of the 13 mouth markers mapped; missing {missing}")
    groups = {"brows": regions.BROWS, "eyelids": regions.LIDS, "jaw": regions.JAW}
    for region, labels in groups.items():
        if any(x in character.roles for x in labels) and len(character.regions.get(region, [])) == 0:
            warnings.append(f"region {region!r} is empty although its feature points are mapped")
    slit = regions.has_slit(character.faces, *_lips(character))
    if not slit:
        warnings.append("no mouth slit: upper and lower lip regions are joined by edges, "
                        "so the lips cannot part cleanly")
    return warnings, missing, slit


def format_check(d: dict[str, Any]) -> str:
    """Human-readable form of a :func:`check_character` result."""
    s = d.get("summary", {})
    lines = [f"character {s.get('name', '?')}: {'OK' if d['ok'] else 'FAILED'}  ({s.get('manifest', '')})"]
    if "vertices" in s:
        lines.append(f"  mesh {s['mesh']}: {s['vertices']} vertices, {s['faces']} triangles, "
                     f"extent {s['extent']} {s['units']}")
        lines.append(f"  {s['feature_points']} feature points ({s['mouth_markers']}/13 mouth markers), "
                     f"mouth slit: {'yes' if s['mouth_slit'] else 'no'}")
        lines.append("  regions: " + ", ".join(f"{k} {n}" for k, n in s["regions"].items()))
        est, both = s["facing_estimate"], s["orientation_estimate"]
        lines.append(f"  placement: facing {s['facing']} (the mesh alone: {est['facing']}, confidence "
                     f"{est['confidence']:.2f}), up {s['up']} (the mesh alone: facing {both['facing']} up "
                     f"{both['up']}, confidence {both['confidence']:.2f}), units {s['units']} "
                     f"({s['meters_per_unit']} m per unit), face width {s['face_width']:.4g} {s['units']} = "
                     f"{s['face_width_mm']:.0f} mm")
        fit = {k: "-" if x is None else f"{x:.2f}" for k, x in s["fit"].items()}
        lines.append(f"  fit: eye band {fit['eye_band']} of the head's width (at least {placement.EYE_BAND_MIN}), "
                     f"chin drop {fit['chin_drop']} (at most {placement.CHIN_DROP_MAX}), elongation "
                     f"{fit['elongation']} (at most {placement.ELONGATION_MAX})")
    lines += [f"  error: {e}" for e in d["errors"]]
    lines += [f"  warning: {w}" for w in d["warnings"]]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Bring your own mesh


@dataclass(frozen=True)
class NeutralTemplate:
    """A marker set's own neutral face, ready to fit to a mesh (:func:`corpus_template`)."""

    points: dict[str, tuple[float, float, float]]   # driving label -> mm in Table 1's template frame
    roles: dict[str, str]                           # label -> Table 1 role (declared, else guessed)
    source: str                                     # the C3D file and frame it was read from
    guessed: tuple[str, ...] = ()                   # the labels whose role was guessed
    problems: tuple[str, ...] = ()                  # check_roles' findings on the roles


def corpus_template(corpus: str | Path | Corpus) -> NeutralTemplate:
    """A corpus's neutral face template: its declared neutral frame, in Table 1's frame, with roles.

    Reads the corpus manifest (a path, or one loaded by :func:`pipeline.engine.manifests.load_corpus`;
    ``markerset``: labels, head, drive, roles, neutral) and the neutral
    take's C3D (``markerset.neutral`` ``{take, frame}`` or ``{file, frame}``; default the first
    take at its ``neutral_frame``, else the frame nearest the median face), and makes the template
    with :func:`pipeline.mocap.face_layout.face_template`: the face in the canonical frame, the
    declared roles completed by guesses (the take's head-stabilised motion as evidence) and
    checked, turned onto Table 1's template by its roles.

    Raises
    ------
    ManifestError
        The corpus manifest is invalid, or its ``markerset.neutral.take`` is not a take.
    InputError
        The C3D cannot be read or lacks the marker set's labels; a driving marker is missing in
        the neutral frame; the face is not laid out as a face; no nose tip can be found.
    """
    from pipeline.engine.manifests import load_corpus
    from pipeline.formats.c3d import read_c3d_isolated
    from pipeline.mocap import face_layout
    from pipeline.mocap.matching import match_markers

    if isinstance(corpus, str | Path):
        corpus = load_corpus(Path(corpus), check_files=False, check_characters=False)  # init makes them
    ms = corpus.markerset
    neutral = ms["neutral"] or {}
    first = next(iter(corpus.takes.values()))
    if "file" in neutral:
        c3d, frame = (corpus.file.parent / neutral["file"]).resolve(), neutral.get("frame")
    else:
        take_id = neutral.get("take", first["id"])
        if take_id not in corpus.takes:
            raise ManifestError(corpus.file, "markerset.neutral.take", f"no take {take_id!r} in takes")
        take = corpus.takes[take_id]
        c3d, frame = Path(take["c3d"]), neutral.get("frame", take["neutral_frame"])
    data = read_c3d_isolated(c3d)
    label_map = (corpus.stage_parameters.get("ingest") or {}).get("label_map") or {}
    match = match_markers(data.original_labels, ms["labels"], label_map=label_map, allow_extra_markers=True,
                          optional=ms["ignore"], source=c3d)
    try:
        markers = np.where((match.order >= 0)[None, :, None], data.markers[:, match.order], np.nan)
        face = face_layout.face_template(markers, ms["labels"], ms["head"], drive=ms["drive"], frame=frame,
                                         declared=ms["roles"])
    except ValueError as exc:
        raise InputError(c3d, f"no neutral face template: {exc} (markerset.neutral, markerset.roles)") from exc
    return NeutralTemplate(
        points={x: (float(p[0]), float(p[1]), float(p[2])) for x, p in zip(face.labels, face.points, strict=True)},
        roles=face.roles,
        source=f"{c3d.name} frame {face.frame}",
        guessed=face.guessed,
        problems=face.problems,
    )


@dataclass(frozen=True)
class InitReport:
    """What :func:`place_character` wrote and how it placed the face."""

    manifest: Path              # the manifest written
    facing: str                 # the axis the face looks along (given or estimated)
    facing_guessed: bool        # True: estimated (:func:`pipeline.characters.placement.estimate_facing`)
    confidence: float           # the estimate's confidence (1.0 when facing and up are given)
    candidates: tuple[tuple[str, str, float], ...]  # the estimate's (facing, up, score) ranking (empty when given)
    up: str                     # the up axis
    units: str                  # guessed from the fitted scale
    meters_per_unit: float
    scale: float                # mesh units per mm of the actor's face
    head_width: float           # the fitted head width, mesh units
    up_guessed: bool = False    # True: estimated (:func:`pipeline.characters.placement.estimate_orientation`)
    fit: dict[str, float | None] = field(default_factory=dict)  # :func:`pipeline.characters.placement.fit_measures`

    def as_dict(self) -> dict[str, Any]:
        """The report as JSON-ready values."""
        return {"manifest": str(self.manifest), "facing": self.facing, "facing_guessed": self.facing_guessed,
                "up": self.up, "up_guessed": self.up_guessed, "confidence": self.confidence,
                "candidates": [list(c) for c in self.candidates], "units": self.units,
                "meters_per_unit": self.meters_per_unit, "scale_units_per_mm": self.scale,
                "head_width": self.head_width, "fit": dict(self.fit)}


def init_character(mesh_path: str | Path, out_yaml: str | Path, **options: Any) -> Path:
    """Write a character manifest for any mesh: :func:`place_character` (same options: ``name``,
    ``facing``, ``up``, ``template``), returning the manifest's path."""
    return place_character(mesh_path, out_yaml, **options).manifest


def place_character(
    mesh_path: str | Path,
    out_yaml: str | Path,
    *,
    name: str | None = None,
    facing: str | None = None,
    up: str | None = "+Y",
    template: NeutralTemplate | None = None,
    draft: bool = False,
) -> InitReport:
    """Write a character manifest for any mesh, placing its face feature points automatically.

    The mesh must be able to be a head (:func:`pipeline.characters.placement.mesh_problems`: not
    flat, enough triangles). When ``up`` is None, the facing (unless given) and the up axis are
    estimated together (:func:`pipeline.characters.placement.estimate_orientation`): below
    :data:`~pipeline.characters.placement.ORIENTATION_CONFIDENCE` nothing is written and the
    error names the two best ``(facing, up)`` pairs and their flags; an up that is neither +Y nor
    +Z (a mesh turned on its side or upside down) is refused with what to do. When ``up`` is
    given and ``facing`` is None, the facing is estimated
    (:func:`pipeline.characters.placement.estimate_facing`); below
    :data:`~pipeline.characters.placement.FACING_CONFIDENCE` nothing is written and the error
    names the two best candidates to give as ``facing``.

    A neutral face template is fitted to the mesh
    (:func:`pipeline.characters.placement.fit_template`: turned to ``facing``, guessed when
    ``None``, and ``up``; scaled to the head's width; its nose tip on the mesh's) and each marker
    is projected onto the surface along its outward direction. Feature points are written as
    vertex ids, each marker on its own vertex; regions are ``automatic``; the units are guessed
    from the fitted scale. The template is the actor's 33 Table 1 face markers, or a corpus's
    own (:func:`corpus_template`): then ``markers`` is keyed by the corpus's driving labels
    exactly, their feature points named by :func:`~pipeline.characters.placement.feature_point_names`,
    and ``roles`` gives the labels that have one. A fit that crowds the face onto a bill or snout,
    or puts the chin or jaw on the neck or body, is refused
    (:func:`pipeline.characters.placement.fit_problems`): nothing is written, unless ``draft``
    (then the manifest is written with the fit's errors in its header, a start for placing the
    points by hand: :func:`check_character` reports the errors until they are fixed).

    Parameters
    ----------
    mesh_path : str or Path
        A mesh :func:`pipeline.formats.mesh.load_mesh` reads.
    out_yaml : str or Path
        The manifest to write (its folder is created).
    name : str, optional
        Character name (default: the manifest file's stem, which names the character in a corpus:
        :func:`pipeline.engine.manifests.check_character_name`; the mesh file's stem, made a
        name, when that stem is not one).
    facing : str, optional
        One of :data:`pipeline.characters.model.FACINGS`; None: estimated.
    up : str or None
        One of :data:`~pipeline.characters.placement.UP_AXES` (default ``+Y``); None: estimated
        with the facing (``character init`` without ``--up``).
    template : NeutralTemplate, optional
        A marker set's neutral face (default: Table 1's).
    draft : bool
        Write the manifest even when the fit is wrong (marked DRAFT in its header).

    Returns
    -------
    InitReport

    Raises
    ------
    ValueError
        Bad ``facing`` or ``up``; a template without a nose tip or too few roles to size it.
    InputError
        The mesh cannot be read or cannot be a head; the facing or up is not given and not clear,
        or the estimated up is not a manifest's; the template fit is wrong (``fit_problems``).
    """
    if up is not None:
        placement.check_axes(facing, up)
    elif facing is not None and facing not in placement.FACINGS:
        raise ValueError(f"`facing` must be one of {sorted(placement.FACINGS)} or None, got {facing!r}")
    mesh_path = Path(mesh_path).resolve()
    out_yaml = Path(out_yaml).resolve()
    parts = mesh_io.load_mesh_parts(mesh_path)
    vertices, faces = parts.face.vertices, parts.face.faces
    problems = placement.mesh_problems(vertices, faces)
    if problems:
        raise InputError(mesh_path, "; ".join(problems))
    given, up_given = facing, up
    confidence: float = 1.0
    candidates: tuple[tuple[str, str, float], ...] = ()
    if up is None:
        oriented = placement.estimate_orientation(vertices, faces, facing=facing)
        _refuse_orientation(mesh_path, oriented, facing)
        facing, up = oriented.facing, oriented.up
        confidence, candidates = oriented.confidence, oriented.ranking
    elif facing is None:
        estimate = placement.estimate_facing(vertices, faces, up)
        if not estimate.confident:
            best, second = estimate.facing, estimate.runner_up
            raise InputError(mesh_path, f"cannot tell which way the face looks (up {up}): best {best}, confidence "
                                        f"{estimate.confidence:.2f} < {placement.FACING_CONFIDENCE}, then {second}; "
                                        f"give --facing {best} or --facing {second} (or --up {_other_up(up)} if "
                                        f"the mesh's up is {_other_up(up)})")
        facing = estimate.facing
        confidence, candidates = estimate.confidence, tuple((k, up, x) for k, x in estimate.ranking)
    if template is None:
        fit = placement.fit_template(vertices, faces, facing=facing, up=up)
    else:
        fit = placement.fit_template(vertices, faces, facing=facing, up=up, template=template.points,
                                     roles=template.roles)
    origins = fit.points + fit.reach * fit.directions
    locations, ray = mesh_io.ray_hits(vertices, faces, origins, -fit.directions)
    closest, _, _ = mesh_io.closest_points(vertices, faces, fit.points)
    snapped = placement.choose_hits(fit, locations, ray, closest)
    units, meters_per_unit = placement.guess_units(fit.scale)
    try:
        mesh_ref = os.path.relpath(mesh_path, out_yaml.parent)
    except ValueError:  # another drive on Windows
        mesh_ref = str(mesh_path)
    names = placement.feature_point_names(fit.labels)
    feature_points = placement.assign_vertices(vertices, snapped, names)
    roles = markerset.role_names(fit.labels, dict(template.roles) if template is not None
                                 else {x: x for x in fit.labels if x in markerset.LABELS})
    measures = placement.fit_measures(vertices, faces, np.array([feature_points[n] for n in names]), roles,
                                      facing=fit.facing, up=up)
    fit_errors, _ = placement.fit_problems(measures)
    if fit_errors and not draft:
        raise InputError(mesh_path, f"the template fit is wrong (facing {fit.facing}, up {up}): "
                                    + "; ".join(fit_errors) + " (--draft writes it anyway, to correct by hand)")
    made = "Table 1's neutral face" if template is None else f"the neutral face of {template.source}"
    doc: dict[str, Any] = {
        "name": name or (out_yaml.stem if name_problem(out_yaml.stem) is None else _slug(mesh_path.stem)),
        "description": f"Bring-your-own mesh {mesh_path.name}, feature points by init_character from {made}.",
        "source": str(mesh_path.name),
        "mesh": mesh_ref,
        **({"mesh_part": parts.face.name} if parts.others or parts.chosen_by != "only part" else {}),
        "units": units,
        "meters_per_unit": meters_per_unit,
        "up_axis": up[1],
        "facing": fit.facing,
        "feature_points": feature_points,
        "markers": dict(zip(fit.labels, names, strict=True)),
    }
    if template is not None:
        doc["roles"] = dict(template.roles)
    doc["regions"] = dict.fromkeys(REGION_NAMES, "automatic")
    # No camera: the render frames the head from the feature points (pipeline.rendering.camera).
    out_yaml.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_yaml.with_name(out_yaml.name + ".tmp")
    header = [f"# Written by pipeline.characters.manifest.init_character from {mesh_path.name}."]
    if candidates:
        f2, u2, _ = candidates[1]
        if up_given is None and given is None:
            what = f"Facing {fit.facing} and up {up} estimated (confidence {confidence:.2f}; then facing {f2} up {u2})"
        elif up_given is None:
            what = f"Facing {fit.facing} given; up {up} estimated (confidence {confidence:.2f}; then {u2})"
        else:
            what = f"Facing {fit.facing} estimated (confidence {confidence:.2f}; then {f2}); up {up} given"
        header.append(f"# {what}. If wrong: character init --facing AXIS --up AXIS.")
    if fit_errors:
        header += ["# " + line for line in textwrap.wrap(
            "DRAFT: the template fit is wrong (" + "; ".join(fit_errors) + "). Move the feature points by hand "
            "(character check --sheet shows them); check fails until the fit is right.", 98)]
    if template is not None:
        header.append(f"# The neutral face: {template.source}.")
        if template.guessed:
            guessed = "Guessed roles (check them): " + ", ".join(f"{x} {template.roles[x]}" for x in template.guessed)
            header += ["# " + line for line in textwrap.wrap(guessed, 98)]
        header += [f"# Role check: {p}" for p in template.problems]
    tmp.write_text("\n".join(header) + "\n" + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=100))
    tmp.replace(out_yaml)
    return InitReport(manifest=out_yaml, facing=fit.facing, facing_guessed=given is None, confidence=confidence,
                      candidates=candidates, up=up, units=units, meters_per_unit=meters_per_unit,
                      scale=float(fit.scale), head_width=float(fit.width), up_guessed=up_given is None,
                      fit=measures)


def _other_up(up: str) -> str:
    return "+Z" if up == "+Y" else "+Y"


def _pair_flags(facing: str, up: str) -> str:
    """The flags that give ``(facing, up)``, or what to do when ``up`` is no manifest's up."""
    if up in placement.UP_AXES:
        return f"--facing {facing} --up {up}"
    return f"facing {facing} with up {up} (turn the mesh so that its up is +Y or +Z)"


def _refuse_orientation(mesh: Path, oriented: placement.OrientationEstimate, facing: str | None) -> None:
    """Raise InputError when the orientation is not clear, or clear and no manifest's up."""
    best, second = (oriented.facing, oriented.up), oriented.runner_up
    if not oriented.confident:
        what = "which way is up" if facing else "which way the face looks and which way is up"
        raise InputError(mesh, f"cannot tell {what}: best facing {best[0]} up {best[1]}, confidence "
                               f"{oriented.confidence:.2f} < {placement.ORIENTATION_CONFIDENCE}, then facing "
                               f"{second[0]} up {second[1]}; give {_pair_flags(*best)} or {_pair_flags(*second)}")
    if oriented.up not in placement.UP_AXES:
        raise InputError(mesh, f"the mesh's up is {oriented.up} (facing {oriented.facing}, confidence "
                               f"{oriented.confidence:.2f}), but a character's up axis is +Y or +Z (USD's up axes): "
                               f"turn the mesh so that its up is +Y or +Z and run init again, or give --up +Y or "
                               f"--up +Z if the estimate is wrong")


def _slug(text: str) -> str:
    out = "".join(ch if ch.isalnum() else "_" for ch in text.lower()).strip("_")
    if not out or not out[0].isalpha():
        out = "c_" + out
    return out
