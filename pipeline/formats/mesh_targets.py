"""Blendshape targets from users' files: glTF morph targets, USD BlendShapes, OBJ/PLY folders.

Shapes: ``rest_vertices (V, 3)`` float64; a target is ``(V, 3)`` float64 offsets from the rest
vertices, in the vertex order :func:`pipeline.formats.mesh.load_mesh` gives for the same file
(its docstring fixes the vertex ids of every format).

- :func:`read_mesh_targets`: the targets a mesh file carries.

  - glTF/GLB: each primitive's ``targets[].POSITION`` accessors, read here from the file's JSON
    and buffers (trimesh 5 reads no morph targets): dense, sparse and accessor-less (zero)
    accessors; float, and (``KHR_mesh_quantization``) byte and short components, normalized or
    not, as the glTF 2.0 spec converts them. Names: the primitive's ``extras.targetNames``, else
    the mesh's ``extras.targetNames`` (Blender's and three.js's convention), else
    ``target_<i>``. Each trimesh geometry is traced back to its primitive by a vertex-id
    attribute added to the JSON that trimesh loads (so the parts, node transforms and the choice
    of the face part are :func:`~pipeline.formats.mesh.load_mesh`'s own), and the offsets go
    through the same weld and part merge as the vertices (mesh.py's ``MeshPart.targets``). Where
    the weld merges vertices whose offsets differ by more than :data:`WELD_TOLERANCE` of the
    face's size, the file is refused naming the target and the place: the target would tear the
    seam, and one vertex cannot move two ways. A part of the face without a target of that name
    (a skin primitive beside a lips primitive that has it) contributes zero offsets; target names
    come in the face part's order, then those only the parts touching it have.
  - USD: the ``UsdSkel.BlendShape`` prims a ``UsdGeom.Mesh`` binds (``skel:blendShapes`` names,
    ``skel:blendShapeTargets`` prims, in that order), ``offsets`` dense (one per point) or sparse
    with ``pointIndices`` (checked by ``UsdSkel.BlendShape.ValidatePointIndices``), in the mesh's
    space turned into world space with its points. **Inbetween shapes are refused**: a target
    read without them would deform the face otherwise than the user's rig at partial weights,
    and the pipeline's blendshapes are linear. ``normalOffsets`` are not read (normals are
    recomputed from the deformed points).
  - OBJ, PLY, STL, OFF carry no targets: ``{}``.

- :func:`read_target_folder`: a folder of OBJ and PLY targets (one file per shape, its name the
  file's stem, checked by :func:`pipeline.names.name_problem`), sorted by name.
- :func:`read_target_file`: one sculpted target (a user's replacement for one shape).

Both take the targets' vertex order as their file's (OBJ ``v`` lines, the PLY vertex element: the
order a modeller keeps when the topology is unchanged) and refuse a file with another vertex
count, or, when the rest faces are given, other faces. Every target name is checked by the rule of
:mod:`pipeline.names` (it becomes a USD blendShape name, a table column, a file name): a glTF
exported from Blender as ``Key 1`` is refused, not renamed. Every error is an
:class:`~pipeline.errors.InputError` naming the file and the cause; only regular files are read.
"""

from __future__ import annotations

import base64
import json
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import unquote

import numpy as np

from pipeline.errors import InputError, shorten
from pipeline.formats import mesh
from pipeline.formats.files import MAX_MESH_BYTES, input_file
from pipeline.names import name_problem

__all__ = ["TARGET_SUFFIXES", "WELD_TOLERANCE", "read_mesh_targets", "read_target_file", "read_target_folder"]

TARGET_SUFFIXES = frozenset({".obj", ".ply"})   # formats whose vertex order is the file's own (no weld)
WELD_TOLERANCE = 1e-6   # welded vertices' offsets may differ by this fraction of the face's bounding-box diagonal

_TARGET_FORMATS = frozenset({".glb", ".gltf", ".usd", ".usda", ".usdc"})
_VERTEX_ID = "_PIPELINE_VERTEX_ID"   # the attribute added for trimesh ("_" attributes are its custom ones)
_GLB_MAGIC, _GLB_JSON, _GLB_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942
_COMPONENTS = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


def read_mesh_targets(path: str | Path, *, part: str | None = None) -> dict[str, np.ndarray]:
    """The blendshape targets a mesh file carries, as offsets in :func:`load_mesh`'s vertex order.

    Parameters
    ----------
    path : str or Path
        Any mesh :func:`~pipeline.formats.mesh.load_mesh` reads; only glTF/GLB and USD carry
        targets (see the module docstring).
    part : str, optional
        The face part, as for :func:`~pipeline.formats.mesh.load_mesh` (the manifest's ``mesh_part``).

    Returns
    -------
    dict of str to (V, 3) float64 ndarray
        Target name -> offsets from ``load_mesh(path, part=part)``'s vertices, in the file's order.

    Raises
    ------
    InputError
        As :func:`load_mesh`; a target's data cannot be read, has a bad or repeated name, tears a
        welded seam, or (USD) has inbetween shapes.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _TARGET_FORMATS:
        if suffix not in mesh.MESH_SUFFIXES:
            raise InputError(path, f"unsupported mesh format {suffix!r}; expected one of {sorted(mesh.MESH_SUFFIXES)}")
        input_file(path, what="mesh file", limit=MAX_MESH_BYTES)
        return {}
    readers = mesh._TargetReaders(gltf=lambda data: _GltfTargets(path, data).marked(), usd=_usd_reader(path))
    face = mesh._choose_face(path, mesh._read_parts(path, False, readers), part).face
    size = float(np.linalg.norm(np.ptp(face.vertices, axis=0)))
    for name, (difference, where) in face.attributes.get("target_spread", {}).items():
        if difference > WELD_TOLERANCE * size:
            raise InputError(path, f"blendshape target {name!r} moves apart vertices that the mesh reader welds "
                                   f"into one: at {tuple(round(x, 6) for x in where)} by {difference:.3g} (more "
                                   f"than {WELD_TOLERANCE:g} of the face's size); give every copy of a seam vertex "
                                   "the same offset (or model the seam open)")
    return dict(face.targets)


def read_target_folder(folder: str | Path, rest_vertices: np.ndarray, *, faces: np.ndarray | None = None
                       ) -> dict[str, np.ndarray]:
    """A folder of OBJ and PLY targets with the mesh's topology, one file per shape.

    Parameters
    ----------
    folder : str or Path
        Holds ``<name>.obj`` or ``<name>.ply`` files (other files, such as an OBJ's MTL and
        textures, and hidden files are ignored; other mesh formats are refused: they weld).
    rest_vertices : (V, 3) array_like
        The character mesh's vertices.
    faces : (T, 3) int array_like, optional
        The character mesh's faces: when given, each target must have exactly these (a file with
        the right vertex count but another vertex order is then refused too).

    Returns
    -------
    dict of str to (V, 3) float64 ndarray
        Name (the file's stem) -> target vertices minus ``rest_vertices``, sorted by name.

    Raises
    ------
    InputError
        The folder is missing or not a folder, holds no target, two files of one name, a name
        the rule of :mod:`pipeline.names` refuses, or a file :func:`read_target_file` refuses.
    """
    folder = Path(folder)
    if not folder.exists():
        raise InputError(folder, "blendshape target folder not found")
    if not folder.is_dir():
        raise InputError(folder, "is not a folder: blendshape targets are given as a folder of OBJ or PLY files")
    files: dict[str, Path] = {}
    for entry in sorted(folder.iterdir()):
        suffix = entry.suffix.lower()
        if entry.name.startswith(".") or suffix not in mesh.MESH_SUFFIXES:
            continue
        if suffix not in TARGET_SUFFIXES:
            raise InputError(entry, f"a blendshape target must be OBJ or PLY (their vertex order is the file's), "
                                    f"not {suffix}")
        problem = name_problem(entry.stem)
        if problem is not None:
            raise InputError(entry, f"blendshape target name (the file's stem): {problem}")
        if entry.stem in files:
            raise InputError(entry, f"a second target named {entry.stem!r} (beside {files[entry.stem].name})")
        files[entry.stem] = entry
    if not files:
        raise InputError(folder, "holds no blendshape target (no .obj or .ply file)")
    return {name: read_target_file(files[name], rest_vertices, faces=faces) for name in sorted(files)}


def read_target_file(path: str | Path, rest_vertices: np.ndarray, *, faces: np.ndarray | None = None) -> np.ndarray:
    """One sculpted target (an OBJ or PLY with the mesh's topology) as offsets from the rest.

    Parameters
    ----------
    path : str or Path
        The target mesh; its vertex order is the file's (OBJ ``v`` lines, PLY vertex element).
    rest_vertices : (V, 3) array_like
    faces : (T, 3) int array_like, optional
        As :func:`read_target_folder`.

    Returns
    -------
    (V, 3) float64 ndarray
        The target's vertices minus ``rest_vertices``.

    Raises
    ------
    InputError
        Not a regular OBJ or PLY file, unreadable, another vertex count, or other faces.
    ValueError
        ``rest_vertices`` or ``faces`` is not of its shape.
    """
    rest = np.asarray(rest_vertices, dtype=np.float64)
    if rest.ndim != 2 or rest.shape[1] != 3:
        raise ValueError(f"Expected `rest_vertices` of shape (V, 3), got {rest.shape}")
    path = Path(path)
    if path.suffix.lower() not in TARGET_SUFFIXES:
        raise InputError(path, f"a blendshape target must be OBJ or PLY (their vertex order is the file's), "
                               f"not {path.suffix or 'a file without a suffix'}")
    vertices, target_faces = mesh.load_mesh(path)
    if len(vertices) != len(rest):
        raise InputError(path, f"blendshape target has {len(vertices)} vertices, the mesh has {len(rest)}: a "
                               "target must keep the mesh's topology (same vertices, same order)")
    if faces is not None:
        expected = np.asarray(faces, dtype=np.int64)
        if expected.ndim != 2 or expected.shape[1] != 3:
            raise ValueError(f"Expected `faces` of shape (T, 3), got {expected.shape}")
        if not np.array_equal(target_faces, expected):
            raise InputError(path, f"blendshape target has the mesh's {len(rest)} vertices but other faces "
                                   f"({len(target_faces)} triangles, the mesh {len(expected)}, first difference at "
                                   f"triangle {_first_difference(target_faces, expected)}): its vertex order is "
                                   "not the mesh's (export it with the vertex order kept)")
    return vertices - rest


def _first_difference(a: np.ndarray, b: np.ndarray) -> int:
    n = min(len(a), len(b))
    rows = np.flatnonzero(np.any(a[:n] != b[:n], axis=1))
    return int(rows[0]) if len(rows) else n


def _checked_names(path: Path, names: list[Any], where: str) -> list[str]:
    for i, name in enumerate(names):
        problem = name_problem(name)
        if problem is not None:
            raise InputError(path, f"{where}: blendshape target {i} has a bad name: {problem} (rename it in the file)")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise InputError(path, f"{where}: blendshape target names repeat: {repeated}")
    return [str(n) for n in names]


# --------------------------------------------------------------------------------------------
# glTF


class _GltfTargets:
    """A glTF file's morph targets, per primitive, and its JSON marked for trimesh."""

    def __init__(self, path: Path, data: bytes):
        self.path = path
        self.chunks: list[tuple[int, bytes]] = []
        if path.suffix.lower() == ".glb":
            self.chunks = _glb_chunks(path, data)
            self.doc = json.loads(self.chunks[0][1])
        else:
            self.doc = json.loads(data)
        if not isinstance(self.doc, dict):
            raise InputError(path, "not a glTF file: its JSON is not an object")
        self.buffers: dict[int, bytes] = {}
        self.starts: list[tuple[int, int, int, int]] = []   # (first id, count, mesh, primitive)
        self.cache: dict[tuple[int, int], dict[str, np.ndarray]] = {}

    def marked(self) -> tuple[bytes, Callable[[Any], dict[str, np.ndarray]]]:
        """The file with a vertex-id attribute on every primitive, and the geometry -> targets map."""
        try:
            return self._marked(), self._geometry_targets
        except (KeyError, IndexError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(self.path, f"cannot read the glTF morph targets: {mesh._parser_error(exc, what=None)}"
                             ) from exc

    def _marked(self) -> bytes:
        doc = self.doc
        accessors, views = doc.setdefault("accessors", []), doc.setdefault("bufferViews", [])
        total = 0
        for m, gltf_mesh in enumerate(doc.get("meshes", [])):
            for k, primitive in enumerate(gltf_mesh.get("primitives", [])):
                position = primitive.get("attributes", {}).get("POSITION")
                if position is None or primitive.get("mode", 4) not in (4, 5):   # triangles, strips
                    continue
                count = int(accessors[position]["count"])
                primitive["attributes"][_VERTEX_ID] = len(accessors)
                accessors.append({"bufferView": len(views), "byteOffset": 4 * total, "componentType": 5125,
                                  "count": count, "type": "SCALAR"})   # bufferView: the one appended below
                self.starts.append((total, count, m, k))
                total += count
        blob = np.arange(total, dtype="<u4").tobytes()
        doc.setdefault("buffers", []).append(
            {"byteLength": len(blob), "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()})
        views.append({"buffer": len(doc["buffers"]) - 1, "byteOffset": 0, "byteLength": len(blob)})
        text = json.dumps(doc).encode("utf-8")
        if not self.chunks:
            return text
        text += b" " * (-len(text) % 4)
        chunks = [(_GLB_JSON, text), *self.chunks[1:]]
        body = b"".join(struct.pack("<II", len(c), kind) + c for kind, c in chunks)
        return struct.pack("<III", _GLB_MAGIC, 2, 12 + len(body)) + body

    def _geometry_targets(self, geometry: Any) -> dict[str, np.ndarray]:
        ids = getattr(geometry, "vertex_attributes", {}).get(_VERTEX_ID)
        if ids is None or len(ids) == 0:
            return {}
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        first = [s[0] for s in self.starts]
        i = int(np.searchsorted(first, ids[0], side="right")) - 1
        start, count, m, k = self.starts[i]
        local = ids - start
        if local.min() < 0 or local.max() >= count:
            raise InputError(self.path, "cannot trace trimesh's glTF geometry to one primitive (mixed vertex ids)")
        if (m, k) not in self.cache:
            self.cache[m, k] = self._primitive_targets(m, k, count)
        return {name: offsets[local] for name, offsets in self.cache[m, k].items()}

    def _primitive_targets(self, m: int, k: int, count: int) -> dict[str, np.ndarray]:
        gltf_mesh = self.doc["meshes"][m]
        primitive = gltf_mesh["primitives"][k]
        where = f"mesh {gltf_mesh.get('name', m)!r} primitive {k}"
        targets = primitive.get("targets") or []
        if not targets:
            return {}
        names = _target_names(primitive) or _target_names(gltf_mesh) or [f"target_{i}" for i in range(len(targets))]
        if len(names) != len(targets):
            raise InputError(self.path, f"{where}: {len(names)} targetNames for {len(targets)} morph targets")
        names = _checked_names(self.path, names, where)
        result = {}
        for name, target in zip(names, targets, strict=True):
            if "POSITION" not in target:
                result[name] = np.zeros((count, 3))
                continue
            offsets = self._accessor(int(target["POSITION"]), f"{where} target {name!r}")
            if len(offsets) != count:
                raise InputError(self.path, f"{where} target {name!r}: {len(offsets)} offsets for {count} vertices")
            result[name] = offsets
        return result

    def _accessor(self, index: int, where: str) -> np.ndarray:
        """A VEC3 accessor as ``(count, 3)`` float64, sparse substitution and normalisation applied."""
        accessor = self.doc["accessors"][index]
        count, kind = int(accessor["count"]), accessor.get("type")
        dtype = _COMPONENTS.get(accessor.get("componentType"))   # type: ignore[arg-type]
        if kind != "VEC3" or dtype is None:
            raise InputError(self.path, f"{where}: POSITION accessor {index} is {kind} of component type "
                                        f"{accessor.get('componentType')}, not VEC3 of a glTF component type")
        normalized = bool(accessor.get("normalized", False))
        if normalized and dtype in ("<u4", "<f4"):
            raise InputError(self.path, f"{where}: accessor {index} is normalized but its components are "
                                        f"{'unsigned int' if dtype == '<u4' else 'float'} (the glTF spec forbids it)")
        values = np.zeros((count, 3))
        if "bufferView" in accessor:
            values = self._elements(accessor["bufferView"], accessor.get("byteOffset", 0), count, dtype, 3, where)
            values = _normalised(values, dtype) if normalized else values.astype(np.float64)
        sparse = accessor.get("sparse")
        if sparse:
            n = int(sparse["count"])
            idx = sparse["indices"]
            index_type = _COMPONENTS.get(idx.get("componentType"))
            if index_type not in ("<u1", "<u2", "<u4"):
                raise InputError(self.path, f"{where}: sparse indices of component type {idx.get('componentType')}")
            rows = self._elements(idx["bufferView"], idx.get("byteOffset", 0), n, index_type, 1, where)
            rows = rows.reshape(-1).astype(np.int64)
            sub = sparse["values"]
            new = self._elements(sub["bufferView"], sub.get("byteOffset", 0), n, dtype, 3, where)
            new = _normalised(new, dtype) if normalized else new.astype(np.float64)
            if n and (rows.min() < 0 or rows.max() >= count or np.any(np.diff(rows) <= 0)):
                raise InputError(self.path, f"{where}: sparse indices of accessor {index} are not strictly "
                                            f"increasing below its count {count}")
            values = values.copy()
            values[rows] = new
        return values

    def _elements(self, view_index: int, offset: int, count: int, dtype: str, width: int, where: str) -> np.ndarray:
        view = self.doc["bufferViews"][view_index]
        data = self._buffer(int(view["buffer"]))
        item = np.dtype(dtype).itemsize * width
        stride = int(view.get("byteStride") or item)
        start, length = int(view.get("byteOffset", 0)) + int(offset), int(view["byteLength"])
        end = int(view.get("byteOffset", 0)) + length
        need = start + (count - 1) * stride + item if count else start
        if stride < item or end > len(data) or need > end:
            raise InputError(self.path, f"{where}: buffer view {view_index} is too short for {count} elements of "
                                        f"{item} bytes (stride {stride}) from byte {start}")
        if count == 0:
            return np.zeros((0, width), dtype=dtype)
        raw = np.ndarray((count, width), dtype=np.dtype(dtype), buffer=data, offset=start,
                         strides=(stride, np.dtype(dtype).itemsize))
        return np.array(raw)

    def _buffer(self, index: int) -> bytes:
        if index not in self.buffers:
            spec = self.doc["buffers"][index]
            uri = spec.get("uri")
            if uri is None:
                bins = [c for kind, c in self.chunks[1:] if kind == _GLB_BIN]
                if index != 0 or not bins:
                    raise InputError(self.path, f"glTF buffer {index} has no uri and no GLB binary chunk")
                data = bins[0]
            elif uri.startswith("data:"):
                if ";base64," not in uri:
                    raise InputError(self.path, f"glTF buffer {index}: a data URI that is not base64")
                data = base64.b64decode(uri.split(";base64,", 1)[1])
            else:
                try:
                    data = mesh._resolver(self.path).get(unquote(uri))
                except OSError as exc:
                    raise InputError(self.path, f"glTF buffer {index} ({shorten(uri)}) cannot be read: "
                                                f"{getattr(exc, 'strerror', None) or exc}") from exc
            if len(data) < int(spec.get("byteLength", 0)):
                raise InputError(self.path, f"glTF buffer {index} holds {len(data)} bytes, fewer than its byteLength "
                                            f"{spec.get('byteLength')}")
            self.buffers[index] = data
        return self.buffers[index]


def _target_names(entry: dict) -> list[Any] | None:
    extras = entry.get("extras")
    names = extras.get("targetNames") if isinstance(extras, dict) else None
    return list(names) if isinstance(names, list) else None


def _normalised(values: np.ndarray, dtype: str) -> np.ndarray:
    """glTF 2.0's normalised integers as floats: ``c / (2^b - 1)``, signed ``max(c / (2^(b-1) - 1), -1)``."""
    info = np.iinfo(np.dtype(dtype))
    out = values.astype(np.float64) / float(info.max)
    return np.maximum(out, -1.0) if info.min < 0 else out


def _glb_chunks(path: Path, data: bytes) -> list[tuple[int, bytes]]:
    if len(data) < 20:
        raise InputError(path, "not a GLB file: shorter than its header")
    magic, version, _length = struct.unpack_from("<III", data)
    if magic != _GLB_MAGIC or version != 2:
        raise InputError(path, f"not a glTF 2 GLB file (magic {magic:#x}, version {version})")
    chunks, at = [], 12
    while at + 8 <= len(data):
        size, kind = struct.unpack_from("<II", data, at)
        if at + 8 + size > len(data):
            raise InputError(path, f"GLB chunk at byte {at} runs past the end of the file")
        chunks.append((kind, data[at + 8:at + 8 + size]))
        at += 8 + size
    if not chunks or chunks[0][0] != _GLB_JSON:
        raise InputError(path, "GLB file has no JSON chunk first")
    return chunks


# --------------------------------------------------------------------------------------------
# USD


def _usd_reader(path: Path) -> Callable[[Any], dict[str, np.ndarray]]:
    def read(prim: Any) -> dict[str, np.ndarray]:
        from pxr import UsdGeom, UsdSkel

        binding = UsdSkel.BindingAPI(prim)
        names = list(binding.GetBlendShapesAttr().Get() or [])
        targets = list(binding.GetBlendShapeTargetsRel().GetTargets() or [])
        where = f"mesh {prim.GetPath()}"
        if not names and not targets:
            return {}
        if len(names) != len(targets):
            raise InputError(path, f"{where}: skel:blendShapes names {len(names)} shapes, skel:blendShapeTargets "
                                   f"{len(targets)}")
        names = _checked_names(path, names, where)
        n_points = len(UsdGeom.Mesh(prim).GetPointsAttr().Get() or [])
        result = {}
        for name, target in zip(names, targets, strict=True):
            shape_prim = prim.GetStage().GetPrimAtPath(target)
            if not shape_prim or not shape_prim.IsA(UsdSkel.BlendShape):
                raise InputError(path, f"{where}: blendshape {name!r} targets {target}, which is not a BlendShape")
            shape = UsdSkel.BlendShape(shape_prim)
            inbetweens = [i.GetAttr().GetName() for i in shape.GetInbetweens()]
            if inbetweens:
                raise InputError(path, f"{where}: blendshape {name!r} ({target}) has inbetween shapes {inbetweens}; "
                                       "the pipeline's blendshapes are linear: bake or remove the inbetweens")
            offsets = np.asarray(shape.GetOffsetsAttr().Get() or [], dtype=np.float64).reshape(-1, 3)
            indices = shape.GetPointIndicesAttr().Get()
            if indices is None:
                if len(offsets) != n_points:
                    raise InputError(path, f"{where}: blendshape {name!r} ({target}) has {len(offsets)} offsets "
                                           f"and no pointIndices for {n_points} points")
                result[name] = offsets
                continue
            indices = np.asarray(indices, dtype=np.int64)
            valid, reason = UsdSkel.BlendShape.ValidatePointIndices(indices.tolist(), n_points)
            if not valid or len(indices) != len(offsets) or len(np.unique(indices)) != len(indices):
                why = reason or (f"{len(indices)} pointIndices for {len(offsets)} offsets"
                                 if len(indices) != len(offsets) else "repeated pointIndices")
                raise InputError(path, f"{where}: blendshape {name!r} ({target}): {why}")
            dense = np.zeros((n_points, 3))
            dense[indices] = offsets
            result[name] = dense
        return result

    return read
