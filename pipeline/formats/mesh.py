"""Triangle meshes: the one module that talks to trimesh's (and, for USD meshes, pxr's) layout.

Shapes: ``vertices (V, 3)`` float64, ``faces (T, 3)`` int64, query ``points (K, 3)``.

- :func:`load_mesh` reads OBJ, PLY (faces or triangle strips), GLB/glTF, STL, OFF (trimesh) and
  USD/USDA/USDC (pxr) files; :func:`load_mesh_parts` gives every part of a multi-part file and
  which of them is the face; :mod:`pipeline.formats.mesh_material` reads the material;
  :mod:`pipeline.formats.mesh_targets` reads blendshape targets through the same parts, transforms
  and welds (``MeshPart.targets``), so that their offsets follow these vertex ids;
- :func:`write_ply` writes a binary PLY (the shipped characters' meshes), :func:`write_obj` an OBJ
  in vertex order (exported blendshape targets);
- :func:`closest_points` and :func:`ray_hits` are the surface queries character placement needs
  (trimesh's closest-point search and ray-triangle intersector), returned as plain arrays so the
  domain code in :mod:`pipeline.characters` stays numpy/scipy only.

Vertex ids (what a character manifest stores) are the order :func:`load_mesh` gives, fixed per
format so that they never depend on materials:

- OBJ: the file's ``v`` lines; PLY and OFF: the vertex element; USD: each mesh's ``points``.
  A UV seam never adds a vertex: the material keeps per-corner UVs instead.
- glTF/GLB and STL store a vertex per seam (per corner in STL); their exactly coincident
  positions are welded within a part, in order of first appearance, so that the surface is one
  connected piece (a mouth modelled as coincident but unconnected vertices is closed by this;
  model it open).

A multi-part file (glTF nodes, USD meshes; OBJ, PLY, STL and OFF are one part) gives the face
part only: the part named by ``part`` (a glTF node or mesh name, a USD prim path or name; the
character manifest's ``mesh_part``), else the part with the largest bounding box (it contains
the eyes and teeth; ties: the most faces), together with every part that shares a vertex
position with it (a face split by material into skin and lips is one face). The other parts
(eyes, teeth) are left out of the character: they carry no feature point and no deformation; a
renderer that wants them draws them from :func:`load_mesh_parts` rigidly with the head.

Bad files are refused naming the file and the cause: only regular files of at most
:data:`~pipeline.formats.files.MAX_MESH_BYTES` (1 GiB) are read, and so are the files a mesh
names (an OBJ's MTL and textures, a glTF's buffers and images: a FIFO or ``/dev/zero`` there is
skipped or refused, never read); text formats (OBJ, OFF, ASCII STL) are decoded here (UTF-8,
else Latin-1: their syntax is ASCII) and refused when they hold binary data, rather than left to
trimesh's encoding guess; a parser's failure is reported with its type and a short message.
"""

from __future__ import annotations

import io
import json
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import InputError
from pipeline.formats.files import MAX_MESH_BYTES, input_file, open_regular, read_limited

__all__ = [
    "MESH_SUFFIXES",
    "MeshPart",
    "MeshParts",
    "closest_points",
    "load_mesh",
    "load_mesh_parts",
    "ray_hits",
    "strips_to_triangles",
    "write_obj",
    "write_ply",
]

MESH_SUFFIXES = frozenset({".obj", ".ply", ".glb", ".gltf", ".stl", ".off", ".usd", ".usda", ".usdc"})
_USD_SUFFIXES = frozenset({".usd", ".usda", ".usdc"})
_GLTF_SUFFIXES = frozenset({".glb", ".gltf"})


@dataclass(frozen=True)
class MeshPart:
    """One part of a mesh file, in the file's (welded, see the module) vertex order.

    ``names`` are the names that select it (glTF node and mesh; USD prim path and prim name; the
    file stem for single-part formats). ``uv (V, 2)``, ``corner_uv (T, 3, 2)``, ``colors (V, 4)``
    float 0..1, ``base_color (4,)`` and ``texture (H, W, C) uint8`` are the material attributes
    the file gives (None when it has none; only filled when read with materials).
    """

    names: tuple[str, ...]
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    corner_uv: np.ndarray | None = None
    colors: np.ndarray | None = None
    base_color: np.ndarray | None = None
    texture: np.ndarray | None = None
    attributes: dict[str, Any] = field(default_factory=dict)
    targets: dict[str, np.ndarray] = field(default_factory=dict)
    """Blendshape targets: name -> ``(V, 3)`` offsets, moved and welded with the vertices (only
    filled when read by :mod:`pipeline.formats.mesh_targets`). A weld keeps the first vertex's
    offset and records, per target, the largest difference between the offsets it merged as
    ``attributes["target_spread"]``: ``{name: (difference, position)}``."""

    @property
    def name(self) -> str:
        return self.names[0]


@dataclass(frozen=True)
class MeshParts:
    """A file's parts: ``face`` (what :func:`load_mesh` returns) and the ``others``."""

    face: MeshPart
    others: tuple[MeshPart, ...]
    chosen_by: str  # "only part", "declared", "largest"


def load_mesh(path: str | Path, *, part: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh's face part, in the vertex order the module docstring fixes.

    Parameters
    ----------
    path : str or Path
        OBJ, PLY (``face`` or ``tristrips`` elements), GLB/glTF, STL, OFF (trimesh) or
        USD/USDA/USDC (pxr; every ``UsdGeom.Mesh`` in world space, polygons fan-triangulated).
    part : str, optional
        The face part's name in a multi-part file (default: chosen, see the module docstring).

    Returns
    -------
    vertices : (V, 3) float64 ndarray
    faces : (T, 3) int64 ndarray

    Raises
    ------
    InputError
        The file is missing, cannot be parsed, holds no triangles or no part named ``part``.
    """
    face = load_mesh_parts(path, part=part).face
    return face.vertices, face.faces


def load_mesh_parts(path: str | Path, *, part: str | None = None, materials: bool = False) -> MeshParts:
    """Every part of a mesh file, the face part chosen (see the module docstring).

    Parameters
    ----------
    path : str or Path
        As :func:`load_mesh`.
    part : str, optional
        The face part's name (default: the largest part).
    materials : bool
        Also read UVs, colours, the base colour and the base-colour texture.

    Raises
    ------
    InputError
        As :func:`load_mesh`; ``part`` names no part (the message lists the names).
    """
    path = Path(path)
    return _choose_face(path, _read_parts(path, materials), part)


@dataclass(frozen=True)
class _TargetReaders:
    """How :mod:`pipeline.formats.mesh_targets` reads blendshape targets with the parts.

    ``gltf(data)`` gives the glTF file's bytes to load instead (marked so that each trimesh
    geometry can be traced to its primitive's vertices) and a function of a trimesh geometry
    giving its targets (name -> ``(V, 3)`` offsets in the geometry's vertex order, mesh space);
    ``usd(prim)`` gives a ``UsdGeom.Mesh`` prim's targets in its points' order, mesh space.
    """

    gltf: Callable[[bytes], tuple[bytes, Callable[[Any], dict[str, np.ndarray]]]]
    usd: Callable[[Any], dict[str, np.ndarray]]


def _read_parts(path: Path, materials: bool, targets: _TargetReaders | None = None) -> list[MeshPart]:
    """Every part of a mesh file, checked (the face not yet chosen)."""
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(path, f"unsupported mesh format {suffix!r}; expected one of {sorted(MESH_SUFFIXES)}")
    input_file(path, what="mesh file", limit=MAX_MESH_BYTES)
    try:
        if suffix in _USD_SUFFIXES:
            parts = _load_usd(path, materials, None if targets is None else targets.usd)
        elif suffix == ".obj":
            parts = [_load_obj(path, materials)]
        elif suffix == ".ply":
            parts = [_load_ply(path, materials)]
        elif suffix in _GLTF_SUFFIXES:
            parts = _load_gltf(path, materials, None if targets is None else targets.gltf)
        else:
            parts = [_load_trimesh(path, weld=suffix == ".stl")]
    except InputError:
        raise
    except Exception as exc:  # any parser failure is a bad input file
        raise InputError(path, f"cannot read mesh: {_parser_error(exc)}") from exc
    return [_checked(path, p) for p in parts]


def _parser_error(exc: BaseException, *, limit: int = 300, what: str | None = "not a valid mesh file") -> str:
    """A parser's failure in one short line: pxr's ``Error in '...' at line N in file F : 'text'``
    reports give their texts only; the exception's type is kept when it says more than the text."""
    text = str(exc).strip()
    quoted = re.findall(r" : '(.*?)'\s*(?:$|\n)", text + "\n")
    if quoted:
        text = "; ".join(dict.fromkeys(quoted))
    text = " ".join(text.split())
    if len(text) > limit:
        text = text[:limit - 3] + "..."
    if not text or isinstance(exc, (KeyError, IndexError, ValueError, TypeError, AttributeError, EOFError,
                                    OSError)):
        text = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return text if what is None else f"{what} ({text})"


def _read_bytes(path: Path) -> bytes:
    with open_regular(path, limit=MAX_MESH_BYTES) as fh:
        return b"".join(read_limited(fh, path, limit=MAX_MESH_BYTES))


def _mesh_text(path: Path, data: bytes, kind: str) -> str:
    """A text mesh file's content: UTF-8, else Latin-1 (the syntax is ASCII, only names can
    differ); binary data is refused instead of left to trimesh's encoding guess."""
    nul = data.find(b"\0")
    if nul >= 0:
        raise InputError(path, f"not a text {kind} file: it holds binary data (a NUL byte at offset {nul})")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _resolver(path: Path) -> Any:
    """trimesh's resolver for the files a mesh names (MTL, textures, glTF buffers), reading only
    regular files under the mesh limit: a FIFO or device there raises an OSError, never blocks."""
    import trimesh

    class _RegularFiles(trimesh.resolvers.FilePathResolver):
        def get(self, name: str) -> bytes:
            for candidate in (name.strip(), name.strip().lstrip("/"), os.path.split(name)[-1]):
                try:
                    target = self.absolute(candidate)
                except ValueError:
                    continue
                if target.exists():
                    return _read_bytes(target)
            self.absolute(name)
            raise FileNotFoundError(name)

    return _RegularFiles(str(path))


def _checked(path: Path, part: MeshPart) -> MeshPart:
    vertices = np.asarray(part.vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(part.faces, dtype=np.int64).reshape(-1, 3)
    where = f"part {part.name!r}: " if part.attributes.get("multi_part") else ""
    if len(faces) == 0 or len(vertices) < 3:
        raise InputError(path, f"{where}mesh has no triangles")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(path, f"{where}mesh faces index vertices that do not exist")
    if not np.isfinite(vertices).all():
        raise InputError(path, f"{where}mesh has non-finite vertex coordinates")
    targets = {name: np.asarray(d, dtype=np.float64).reshape(len(vertices), 3) for name, d in part.targets.items()}
    for name, offsets in targets.items():
        if not np.isfinite(offsets).all():
            raise InputError(path, f"{where}blendshape target {name!r} has non-finite offsets")
    return replace(part, vertices=vertices, faces=faces, targets=targets)


# --------------------------------------------------------------------------------------------
# Choosing the face part


def _choose_face(path: Path, parts: list[MeshPart], declared: str | None) -> MeshParts:
    if declared is not None:
        hits = [i for i, p in enumerate(parts) if declared in p.names]
        if not hits:
            names = sorted({n for p in parts for n in p.names})
            raise InputError(path, f"no mesh part named {declared!r}; the file's parts are {names}")
        seed, chosen_by = hits[0], "declared"
    elif len(parts) == 1:
        return MeshParts(face=parts[0], others=(), chosen_by="only part")
    else:
        extent = [float(np.linalg.norm(np.ptp(p.vertices, axis=0))) for p in parts]
        seed = max(range(len(parts)), key=lambda i: (round(extent[i], 9), len(parts[i].faces), -i))
        chosen_by = "largest"
    group = _touching(parts, seed)
    face = parts[seed] if len(group) == 1 else _merge([parts[seed]] + [parts[i] for i in group if i != seed])
    others = tuple(p for i, p in enumerate(parts) if i not in set(group))
    return MeshParts(face=face, others=others, chosen_by=chosen_by)


def _touching(parts: list[MeshPart], seed: int) -> list[int]:
    """``seed`` and every part linked to it through shared vertex positions (file order)."""
    keys = [{row.tobytes() for row in p.vertices} for p in parts]
    group, frontier = {seed}, [seed]
    while frontier:
        i = frontier.pop()
        for j in range(len(parts)):
            if j not in group and not keys[i].isdisjoint(keys[j]):
                group.add(j)
                frontier.append(j)
    return sorted(group)


def _merge(parts: list[MeshPart]) -> MeshPart:
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    vertices = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets, strict=False)])
    corner_uv = _concat_optional([_corner_uv(p) for p in parts], [(len(p.faces), 3, 2) for p in parts])
    colors = _concat_optional([p.colors for p in parts], [(len(p.vertices), 4) for p in parts], fill=1.0)
    first = max(parts, key=lambda p: len(p.faces))  # the material of the most faces
    names = list(dict.fromkeys(n for p in parts for n in p.targets))  # a part without a target: zero offsets
    targets = {n: np.concatenate([p.targets.get(n, np.zeros((len(p.vertices), 3))) for p in parts]) for n in names}
    merged = MeshPart(
        names=tuple(n for p in parts for n in p.names), vertices=vertices, faces=faces,
        corner_uv=corner_uv, colors=colors, base_color=first.base_color, texture=first.texture,
        attributes={"multi_part": True, **({"target_spread": _worst([p.attributes.get("target_spread", {})
                                                                      for p in parts])} if names else {})},
        targets=targets,
    )
    return _weld(merged)


def _worst(spreads: list[dict[str, tuple[float, tuple[float, ...]]]]) -> dict[str, tuple[float, tuple[float, ...]]]:
    """Per target, the largest of the recorded weld differences."""
    worst: dict[str, tuple[float, tuple[float, ...]]] = {}
    for spread in spreads:
        for name, entry in spread.items():
            if name not in worst or entry[0] > worst[name][0]:
                worst[name] = entry
    return worst


def _corner_uv(part: MeshPart) -> np.ndarray | None:
    if part.corner_uv is not None or part.uv is None:
        return part.corner_uv
    return np.asarray(part.uv)[part.faces]


def _concat_optional(arrays: list[np.ndarray | None], shapes: list[tuple[int, ...]], fill: float = 0.0
                     ) -> np.ndarray | None:
    if all(a is None for a in arrays):
        return None
    return np.concatenate([np.full(s, fill) if a is None else a for a, s in zip(arrays, shapes, strict=True)])


def _weld(part: MeshPart) -> MeshPart:
    """Exactly coincident positions become one vertex, in order of first appearance; per-vertex
    UVs become per-corner UVs first, so a seam keeps both sides' UVs."""
    vertices = np.asarray(part.vertices, dtype=np.float64)
    faces = np.asarray(part.faces, dtype=np.int64)
    corner_uv = _corner_uv(part)
    _, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    keep = first[order]
    remap = rank[inverse.reshape(-1)]
    spreads = [part.attributes.get("target_spread", {})]
    targets = {}
    for name, offsets in part.targets.items():
        offsets = np.asarray(offsets, dtype=np.float64)
        targets[name] = offsets[keep]
        difference = np.abs(offsets - targets[name][remap]).max(axis=1)
        worst = int(np.argmax(difference)) if len(difference) else 0
        if len(difference) and difference[worst] > 0:
            spreads.append({name: (float(difference[worst]), tuple(float(x) for x in vertices[worst]))})
    attributes = part.attributes
    if part.targets:
        attributes = {**part.attributes, "target_spread": _worst(spreads)}
    return replace(
        part, vertices=vertices[keep], faces=remap[faces], uv=None, corner_uv=corner_uv,
        colors=None if part.colors is None else np.asarray(part.colors)[keep], targets=targets,
        attributes=attributes,
    )


# --------------------------------------------------------------------------------------------
# Readers: each returns parts in the file's vertex order


def strips_to_triangles(strips: np.ndarray) -> np.ndarray:
    """Triangles of a PLY ``tristrips`` list: strips separated by ``-1``, winding alternating.

    Each strip ``v0 v1 v2 v3 ...`` gives ``(v0, v1, v2)``, ``(v2, v1, v3)``, ``(v2, v3, v4)``, ...
    (OpenGL's rule, trimesh's :func:`trimesh.util.triangle_strips_to_faces`); the alternation
    restarts after each ``-1``; degenerate triangles (a repeated index, used to turn a strip) are
    dropped.

    Parameters
    ----------
    strips : (N,) int array_like

    Returns
    -------
    (T, 3) int64 ndarray

    Examples
    --------
    >>> strips_to_triangles([0, 1, 2, 3, -1, 4, 5, 6]).tolist()
    [[0, 1, 2], [3, 2, 1], [4, 5, 6]]
    """
    import trimesh

    flat = np.asarray(strips, dtype=np.int64).reshape(-1)
    cuts = np.flatnonzero(flat < 0)
    pieces = [s for s in np.split(flat, cuts) if len(s)]
    pieces = [s[1:] if s[0] < 0 else s for s in pieces]
    pieces = [s for s in pieces if len(s) >= 3]
    if not pieces:
        return np.zeros((0, 3), dtype=np.int64)
    tri = np.asarray(trimesh.util.triangle_strips_to_faces(pieces), dtype=np.int64).reshape(-1, 3)
    good = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    return tri[good]


def _load_ply(path: Path, materials: bool) -> MeshPart:
    import trimesh

    resolver = _resolver(path)
    with open_regular(path, limit=MAX_MESH_BYTES) as fh:
        try:
            # fix_texture=False: per-face UVs must not split vertices (they are corner UVs here)
            kwargs = trimesh.exchange.ply.load_ply(fh, resolver=resolver, fix_texture=False,
                                                   skip_materials=not materials)
        except ValueError:
            fh.seek(0)
            if b"element tristrips" not in fh.read(4096):
                raise
            # trimesh's binary reader takes each list of an element to be as long as its first:
            # strips of different lengths are read entry by entry here
            kwargs = _binary_ply_elements(path)
    elements = kwargs["metadata"]["_ply_raw"]
    vertices = kwargs.get("vertices")
    if vertices is None:
        raise InputError(path, "PLY file has no vertex element")
    faces = kwargs.get("faces")
    if (faces is None or len(faces) == 0) and "tristrips" in elements:
        faces = strips_to_triangles(_ply_list(path, elements["tristrips"]))
    if faces is None:
        raise InputError(path, "mesh has no triangles (no face or tristrips element)")
    part = MeshPart(names=(path.stem,), vertices=vertices, faces=faces)
    if not materials:
        return part
    from pipeline.formats import mesh_material

    return mesh_material.ply_attributes(part, elements, kwargs)


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _binary_ply_elements(path: Path) -> dict[str, Any]:
    """A binary PLY's elements (scalar elements as structured arrays, list properties as one
    array per entry), in the layout trimesh's ``load_ply`` gives (``metadata._ply_raw``)."""
    blob = path.read_bytes()
    end = blob.find(b"end_header")
    if end < 0:
        raise InputError(path, "PLY header has no end_header")
    lines = blob[:end].decode("ascii", "replace").splitlines()
    offset = end + len(b"end_header") + (2 if blob[end + 10:end + 12] == b"\r\n" else 1)
    endian = ">" if any(line.startswith("format binary_big_endian") for line in lines) else "<"
    header: list[tuple[str, int, list[tuple[str, str | None, str]]]] = []
    for line in lines:
        words = line.split()
        if words[:1] == ["element"]:
            header.append((words[1], int(words[2]), []))
        elif words[:2] == ["property", "list"]:
            header[-1][2].append((words[4], endian + _PLY_TYPES[words[2]], endian + _PLY_TYPES[words[3]]))
        elif words[:1] == ["property"]:
            header[-1][2].append((words[2], None, endian + _PLY_TYPES[words[1]]))
    elements: dict[str, Any] = {}
    for name, count, props in header:
        if all(c is None for _, c, _ in props):
            dtype = np.dtype([(n, t) for n, _, t in props])
            data: Any = np.frombuffer(blob, dtype=dtype, count=count, offset=offset)
            offset += count * dtype.itemsize
        else:
            data = {n: [] for n, _, _ in props}
            for _ in range(count):
                for n, c, t in props:
                    size = 1
                    if c is not None:
                        size = int(np.frombuffer(blob, dtype=c, count=1, offset=offset)[0])
                        offset += np.dtype(c).itemsize
                    data[n].append(np.frombuffer(blob, dtype=t, count=size, offset=offset))
                    offset += size * np.dtype(t).itemsize
        elements[name] = {"length": count, "data": data}
    vertex = elements.get("vertex", {}).get("data")
    vertices = None if vertex is None else np.column_stack([vertex[k] for k in "xyz"])
    return {"vertices": vertices, "metadata": {"_ply_raw": elements}}


def _ply_list(path: Path, element: dict[str, Any]) -> np.ndarray:
    """The ``vertex_indices`` lists of a PLY ``tristrips`` element, joined with ``-1`` restarts."""
    unreadable = InputError(path, "PLY tristrips cannot be read: a binary file's strips must be one list "
                                  "with -1 restarts, or all of one length")
    data = element.get("data")
    if data is None:
        raise unreadable
    if isinstance(data, dict):  # ASCII with lists of different lengths: one array per entry
        values = data.get("vertex_indices", next(iter(data.values())))
        strips = [np.asarray(v, dtype=np.int64).reshape(-1) for v in values]
    else:
        if data.dtype.names:
            data = data["vertex_indices" if "vertex_indices" in data.dtype.names else data.dtype.names[0]]
        if data.dtype.names:  # binary list: (count, values), every count read as the first one
            counts, data = data[data.dtype.names[0]], data[data.dtype.names[-1]]
            if np.any(counts != data.shape[-1]):
                raise unreadable
        strips = list(np.asarray(data, dtype=np.int64).reshape(len(data), -1))
    joined = [x for s in strips for x in (s, np.array([-1]))]
    return np.concatenate(joined) if joined else np.zeros(0, dtype=np.int64)


def _load_trimesh(path: Path, *, weld: bool) -> MeshPart:
    import trimesh

    data = _read_bytes(path)
    kind = path.suffix.lower()[1:]
    binary_stl = kind == "stl" and len(data) >= 84 and len(data) == 84 + 50 * int.from_bytes(data[80:84], "little")
    if not binary_stl:   # OFF, ASCII STL
        data = _mesh_text(path, data, kind.upper()).encode("utf-8")
    loaded = trimesh.load(io.BytesIO(data), file_type=kind, process=False, force="mesh", resolver=_resolver(path))
    part = MeshPart(names=(path.stem,), vertices=np.asarray(loaded.vertices),  # type: ignore[attr-defined]
                    faces=np.asarray(loaded.faces))  # type: ignore[attr-defined]
    return _weld(part) if weld else part


def _load_obj(path: Path, materials: bool) -> MeshPart:
    # Without materials and with maintain_order, trimesh gives every chunk (one per ``usemtl`` or
    # object) the file's ``v`` list, or a prefix of it, and faces that index it: the file's vertex
    # ids. (With materials it splits vertices at UV seams; the material read is mapped back onto
    # these faces one by one.) Its UV bookkeeping warns on vertices a chunk does not use.
    import warnings

    import trimesh

    text = _mesh_text(path, _read_bytes(path), "OBJ")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        kwargs = trimesh.exchange.obj.load_obj(io.StringIO(text), skip_materials=True, maintain_order=True,
                                               group_material=False)
    chunks = [(np.asarray(g["vertices"], dtype=np.float64), np.asarray(g["faces"], dtype=np.int64))
              for g in kwargs["geometry"].values()]
    if not chunks:
        raise InputError(path, "OBJ file holds no geometry")
    vertices = max((v for v, _ in chunks), key=len)
    for v, f in chunks:
        if not np.array_equal(v, vertices[: len(v)]) or (len(f) and f.max() >= len(v)):
            raise InputError(path, "OBJ chunks do not share the file's vertex list (cannot keep its vertex ids)")
    part = MeshPart(names=(path.stem,), vertices=vertices, faces=np.concatenate([f for _, f in chunks]))
    if not materials:
        return part
    from pipeline.formats import mesh_material

    return mesh_material.obj_attributes(path, part, text=text, resolver=_resolver(path))


def _load_gltf(path: Path, materials: bool,
               targets: Callable[[bytes], tuple[bytes, Callable[[Any], dict[str, np.ndarray]]]] | None = None
               ) -> list[MeshPart]:
    import trimesh

    data = _read_bytes(path)
    if path.suffix.lower() == ".gltf":
        try:
            json.loads(data)
        except ValueError as exc:   # UnicodeDecodeError too
            raise InputError(path, f"not a glTF file: it is not JSON ({_parser_error(exc, what=None)})") from exc
    geometry_targets = None
    if targets is not None:
        data, geometry_targets = targets(data)
    scene = trimesh.load(io.BytesIO(data), file_type=path.suffix.lower()[1:], process=False,
                         skip_materials=not materials, resolver=_resolver(path))
    if isinstance(scene, trimesh.Trimesh):
        scene = trimesh.Scene(scene)
    if not isinstance(scene, trimesh.Scene):
        raise InputError(path, "glTF file holds no triangle mesh")
    parts = []
    for node in sorted(scene.graph.nodes_geometry):
        transform, geometry_name = scene.graph[node]
        geometry = scene.geometry[geometry_name]
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue
        xf = np.asarray(transform, dtype=np.float64)
        vertices = np.asarray(geometry.vertices, dtype=np.float64) @ xf[:3, :3].T + xf[:3, 3]
        part = MeshPart(names=tuple(dict.fromkeys((str(node), str(geometry_name)))), vertices=vertices,
                        faces=np.asarray(geometry.faces, dtype=np.int64))
        if geometry_targets is not None:   # offsets are directions: the linear part only
            part = replace(part, targets={n: np.asarray(d, dtype=np.float64) @ xf[:3, :3].T
                                          for n, d in geometry_targets(geometry).items()})
        if materials:
            from pipeline.formats import mesh_material

            part = mesh_material.trimesh_attributes(part, geometry)
        parts.append(_weld(part))
    if not parts:
        raise InputError(path, "glTF file holds no triangle mesh")
    if len(parts) > 1:
        parts = [replace(p, attributes={**p.attributes, "multi_part": True}) for p in parts]
    return parts


def _load_usd(path: Path, materials: bool, targets: Callable[[Any], dict[str, np.ndarray]] | None = None
              ) -> list[MeshPart]:
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    if stage is None:
        raise InputError(path, "cannot open USD stage")
    parts = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(prim)
        points = np.asarray(mesh.GetPointsAttr().Get() or [], dtype=np.float64).reshape(-1, 3)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get() or [], dtype=np.int64)
        indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get() or [], dtype=np.int64)
        if len(points) == 0 or len(counts) == 0:
            continue
        xf = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
        points = points @ xf[:3, :3] + xf[3, :3]  # USD matrices act on row vectors
        corners = _fan_corners(counts)  # (T, 3) positions in faceVertexIndices
        part = MeshPart(names=(str(prim.GetPath()), prim.GetName()), vertices=points, faces=indices[corners])
        if targets is not None:   # offsets are directions: the linear part only
            part = replace(part, targets={n: np.asarray(d, dtype=np.float64) @ xf[:3, :3]
                                          for n, d in targets(prim).items()})
        if materials:
            from pipeline.formats import mesh_material

            part = mesh_material.usd_attributes(part, mesh, corners, counts)
        parts.append(part)
    if not parts:
        raise InputError(path, "USD file holds no UsdGeom.Mesh with faces")
    if len(parts) > 1:
        parts = [replace(p, attributes={**p.attributes, "multi_part": True}) for p in parts]
    return parts


def _fan_corners(counts: np.ndarray) -> np.ndarray:
    """``(T, 3)`` positions into a polygon list's flat index array: each n-gon fanned from its
    first corner."""
    counts = np.asarray(counts, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    per = np.clip(counts - 2, 0, None)  # triangles of each polygon
    first = np.repeat(starts, per)
    k = 1 + np.arange(int(per.sum())) - np.repeat(np.cumsum(per) - per, per)
    return np.column_stack([first, first + k, first + k + 1]).astype(np.int64).reshape(-1, 3)


def write_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write a binary PLY (vertices and faces only) atomically; returns the path.

    Parameters
    ----------
    vertices : (V, 3) array_like
    faces : (T, 3) array_like of int
    """
    import trimesh

    path = Path(path)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", include_attributes=False)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return path


def write_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write a Wavefront OBJ (vertices in order, then faces) atomically; returns the path.

    The vertex order is kept (no merging, no reordering), so the file read back by
    :func:`load_mesh` has the same vertex ids: a blendshape target exported this way, sculpted
    and read again lines up with the mesh.
    """
    path = Path(path)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64) + 1
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v] + [f"f {a} {b} {c}" for a, b, c in f]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path


def closest_points(
    vertices: np.ndarray, faces: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The surface point closest to each query point.

    Parameters
    ----------
    vertices : (V, 3) ndarray
    faces : (T, 3) int ndarray
    points : (K, 3) ndarray

    Returns
    -------
    closest : (K, 3) float64 ndarray
    distance : (K,) float64 ndarray
    triangle : (K,) int64 ndarray
        Index into ``faces`` of the triangle each closest point lies on.
    """
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    closest, distance, triangle = trimesh.proximity.closest_point(mesh, points)
    return np.asarray(closest), np.asarray(distance), np.asarray(triangle, dtype=np.int64)


def ray_hits(
    vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Every intersection of the rays ``origins (K, 3) + t directions (K, 3)`` with the surface.

    Returns
    -------
    locations : (H, 3) float64 ndarray
        The hit points, in no particular order.
    ray : (H,) int64 ndarray
        The ray each hit belongs to.
    """
    import trimesh
    import trimesh.ray.ray_triangle

    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    intersector = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    locations, ray, _ = intersector.intersects_location(origins, directions, multiple_hits=True)
    return np.asarray(locations, dtype=np.float64).reshape(-1, 3), np.asarray(ray, dtype=np.int64)
