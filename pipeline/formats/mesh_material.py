"""A mesh's material, aligned with :func:`pipeline.formats.mesh.load_mesh`'s vertex ids.

Shapes: ``uv (V, 2)`` and ``corner_uv (T, 3, 2)`` float64 (OpenGL/OBJ convention: ``v = 0`` is
the image's bottom row; trimesh turns glTF's top-left UVs into it), ``vertex_colors (V, 4)``
float64 0..1 (linear as the file stores them), ``base_color (4,)`` float64 RGBA 0..1,
``texture (H, W, 3|4) uint8`` (as the image file stores it: row 0 at the top, sRGB-encoded).

What each format gives (only what the file has; :attr:`MeshMaterial.given` says which):

- glTF/GLB: ``TEXCOORD_0``, ``COLOR_0``, the PBR ``baseColorFactor`` and ``baseColorTexture``;
- OBJ + MTL: ``vt``, per-vertex colours (``v x y z r g b``), ``Kd`` and ``map_Kd`` of the material
  that covers the most faces (the MTL and image are looked up beside the OBJ);
- PLY: per-vertex ``u v`` / ``s t`` / ``texture_u texture_v``, per-face ``texcoord`` lists,
  ``red green blue [alpha]`` and a ``comment TextureFile`` image;
- USD: ``primvars:st`` (vertex or faceVarying) and ``primvars:displayColor`` (constant: the base
  colour; vertex: vertex colours); USD shading networks are not read.

Per-face colours are not read; a part with several materials gives the one that covers the most
faces.

UV seams never change vertex ids. A vertex on a seam has one UV per side: ``corner_uv`` keeps
every corner's UV exactly; ``uv`` gives each vertex its first corner's UV (exact off the seams,
``seam_vertices`` lists where it is not). A renderer that needs one UV per vertex calls
:func:`split_uv_seams`, which appends a copy of each seam vertex per extra UV after the ``V``
file vertices (ids ``0..V-1`` unchanged) with ``source`` mapping every render vertex back to its
file vertex, so a deformed ``(V, 3)`` mesh renders as ``deformed[source]``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.formats.mesh import MeshPart, load_mesh_parts

__all__ = ["GREY", "MeshMaterial", "SeamSplit", "load_mesh_material", "material_of", "split_uv_seams"]

GREY = np.array([0.7, 0.7, 0.7, 1.0])
"""The base colour of a mesh whose file gives none."""

_UV_TOLERANCE = 1e-7


@dataclass(frozen=True)
class MeshMaterial:
    """The face part's material, per vertex id of :func:`~pipeline.formats.mesh.load_mesh`.

    Attributes
    ----------
    uv : (V, 2) float64 ndarray or None
        Each vertex's UV (its first corner's on a seam).
    corner_uv : (T, 3, 2) float64 ndarray or None
        Every face corner's UV, exact.
    vertex_colors : (V, 4) float64 ndarray or None
        RGBA 0..1.
    base_color : (4,) float64 ndarray
        RGBA 0..1; :data:`GREY` when the file gives none.
    texture : (H, W, 3|4) uint8 ndarray or None
        The base-colour texture image, row 0 at the top.
    seam_vertices : (S,) int64 ndarray
        Vertices whose corners have different UVs.
    given : frozenset of str
        Which of ``uv``, ``vertex_colors``, ``base_color``, ``texture`` the file gives.
    """

    uv: np.ndarray | None
    corner_uv: np.ndarray | None
    vertex_colors: np.ndarray | None
    base_color: np.ndarray
    texture: np.ndarray | None
    seam_vertices: np.ndarray
    given: frozenset[str]


@dataclass(frozen=True)
class SeamSplit:
    """A render copy of a mesh with one UV per vertex (see :func:`split_uv_seams`)."""

    vertices: np.ndarray  # (V', 3)
    faces: np.ndarray  # (T, 3)
    uv: np.ndarray  # (V', 2)
    vertex_colors: np.ndarray | None  # (V', 4)
    source: np.ndarray  # (V',) file vertex id of each render vertex


def load_mesh_material(path: str | Path, *, part: str | None = None) -> MeshMaterial:
    """The material of a mesh file's face part (the part :func:`~pipeline.formats.mesh.load_mesh`
    gives with the same ``part``).

    Raises
    ------
    InputError
        As :func:`~pipeline.formats.mesh.load_mesh`.
    """
    return material_of(load_mesh_parts(path, part=part, materials=True).face)


def material_of(part: MeshPart) -> MeshMaterial:
    """The :class:`MeshMaterial` of a part read with ``materials=True``."""
    faces = part.faces
    n = len(part.vertices)
    corner_uv = part.corner_uv
    if corner_uv is None and part.uv is not None:
        corner_uv = np.asarray(part.uv, dtype=np.float64)[faces]
    uv, seams = None, np.zeros(0, dtype=np.int64)
    if corner_uv is not None:
        corner_uv = np.asarray(corner_uv, dtype=np.float64).reshape(len(faces), 3, 2)
        uv, seams = _vertex_uv(faces, corner_uv, n)
    given = {
        name for name, value in (("uv", uv), ("vertex_colors", part.colors), ("base_color", part.base_color),
                                 ("texture", part.texture)) if value is not None
    }
    return MeshMaterial(
        uv=uv, corner_uv=corner_uv, vertex_colors=part.colors,
        base_color=GREY.copy() if part.base_color is None else np.asarray(part.base_color, dtype=np.float64),
        texture=part.texture, seam_vertices=seams, given=frozenset(given),
    )


def _vertex_uv(faces: np.ndarray, corner_uv: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    flat_v = faces.reshape(-1)
    flat_uv = corner_uv.reshape(-1, 2)
    order = np.argsort(flat_v, kind="stable")  # corners of each vertex in face order
    v_sorted = flat_v[order]
    starts = np.flatnonzero(np.r_[True, v_sorted[1:] != v_sorted[:-1]])
    uv = np.zeros((n, 2))
    uv[v_sorted[starts]] = flat_uv[order[starts]]
    off = np.abs(flat_uv - uv[flat_v]).max(axis=1) > _UV_TOLERANCE
    return uv, np.unique(flat_v[off])


def split_uv_seams(vertices: np.ndarray, faces: np.ndarray, material: MeshMaterial) -> SeamSplit:
    """A render copy with one UV per vertex: seam vertices duplicated after the file's ``V``.

    Parameters
    ----------
    vertices : (V, 3) ndarray
        The mesh (or a deformed copy of it).
    faces : (T, 3) int ndarray
    material : MeshMaterial
        With UVs.

    Returns
    -------
    SeamSplit
        ``vertices[:V]`` are the input's, the copies follow; ``source (V',)`` maps back.

    Raises
    ------
    ValueError
        The material has no UVs, or does not fit the mesh.
    """
    if material.corner_uv is None or material.uv is None:
        raise ValueError("`material` has no UVs to split along")
    n = len(vertices)
    if material.uv.shape != (n, 2) or material.corner_uv.shape != (len(faces), 3, 2):
        raise ValueError(f"`material` has UVs for {len(material.uv)} vertices and {len(material.corner_uv)} faces, "
                         f"the mesh has {n} and {len(faces)}")
    flat_v = faces.reshape(-1)
    flat_uv = material.corner_uv.reshape(-1, 2)
    extra = np.abs(flat_uv - material.uv[flat_v]).max(axis=1) > _UV_TOLERANCE
    key = np.column_stack([flat_v[extra], np.ascontiguousarray(flat_uv[extra]).view(np.int64)])
    new_faces = flat_v.copy()
    source = np.arange(n)
    uv = material.uv
    if len(key):
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        order = np.argsort(first)
        rank = np.empty(len(order), dtype=np.int64)
        rank[order] = np.arange(len(order))
        new_faces[extra] = n + rank[inverse.reshape(-1)]
        copies = flat_v[extra][first[order]]
        source = np.concatenate([source, copies])
        uv = np.concatenate([uv, flat_uv[extra][first[order]]])
    colors = None if material.vertex_colors is None else material.vertex_colors[source]
    return SeamSplit(vertices=np.asarray(vertices)[source], faces=new_faces.reshape(-1, 3), uv=uv,
                     vertex_colors=colors, source=source)


# --------------------------------------------------------------------------------------------
# Per-format attribute readers (called by pipeline.formats.mesh with a part's geometry)


def _rgba(colors: Any, n: int | None = None) -> np.ndarray | None:
    """Colours as (N, 4) float 0..1 from uint8/uint16/float arrays of 3 or 4 channels."""
    if colors is None:
        return None
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[1] not in (3, 4) or (n is not None and len(c) != n):
        return None
    if c.dtype.kind in "ui":
        c = c / float(np.iinfo(c.dtype).max)
    c = np.asarray(c, dtype=np.float64)
    if c.shape[1] == 3:
        c = np.column_stack([c, np.ones(len(c))])
    return np.clip(c, 0.0, 1.0)


def _image(image: Any) -> np.ndarray | None:
    """A PIL image trimesh loaded, as (H, W, 3|4) uint8 (row 0 at the top)."""
    if image is None:
        return None
    if image.mode not in ("RGB", "RGBA"):
        has_alpha = image.mode in ("LA", "PA") or "transparency" in image.info
        image = image.convert("RGBA" if has_alpha else "RGB")
    return np.asarray(image, dtype=np.uint8).copy()


def _material_colour_and_texture(material: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
    if material is None:
        return None, None
    if hasattr(material, "baseColorFactor") or hasattr(material, "baseColorTexture"):  # glTF PBR
        factor = getattr(material, "baseColorFactor", None)
        base = None if factor is None else _rgba(np.asarray(factor).reshape(1, -1))
        return (None if base is None else base[0]), _image(getattr(material, "baseColorTexture", None))
    diffuse = getattr(material, "diffuse", None)  # OBJ/MTL SimpleMaterial
    base = None if diffuse is None else _rgba(np.asarray(diffuse).reshape(1, -1))
    return (None if base is None else base[0]), _image(getattr(material, "image", None))


def trimesh_attributes(part: MeshPart, geometry: Any) -> MeshPart:
    """UVs, colours, base colour and texture of a trimesh geometry in ``part``'s vertex order."""
    visual = geometry.visual
    n = len(part.vertices)
    uv = colors = base = texture = None
    if visual is not None and visual.kind == "texture":
        if visual.uv is not None and len(visual.uv) == n:
            uv = np.asarray(visual.uv, dtype=np.float64)
        colors = _rgba(getattr(visual, "vertex_attributes", {}).get("color"), n)
        base, texture = _material_colour_and_texture(visual.material)
    elif visual is not None and visual.kind == "vertex":
        colors = _rgba(visual.vertex_colors, n)
    return replace(part, uv=uv, colors=colors, base_color=base, texture=texture)


def obj_attributes(path: Path, part: MeshPart, *, text: str, resolver: Any) -> MeshPart:
    """Parse an OBJ's ``text`` again with its MTL and map it onto ``part`` (the file's ``v`` order)
    face by face; ``resolver`` reads the MTL and textures (regular files only, see
    :mod:`pipeline.formats.mesh`)."""
    import io

    import trimesh

    # maintain_order=False: vertices split at UV seams keep every corner's UV (True would keep
    # one UV per vertex, the median); the face order is the same either way
    kwargs = trimesh.exchange.obj.load_obj(io.StringIO(text), resolver=resolver, skip_materials=False,
                                           maintain_order=False, group_material=False)
    corner_uv, colors = [], np.full((len(part.vertices), 4), np.nan)
    faces_of: dict[int, int] = {}
    found: dict[int, Any] = {}
    done = 0
    for geometry in kwargs["geometry"].values():
        v = np.asarray(geometry["vertices"], dtype=np.float64)
        f = np.asarray(geometry["faces"], dtype=np.int64)
        original = part.faces[done:done + len(f)]
        if original.shape != f.shape or not np.allclose(v[f], part.vertices[original]):
            raise ValueError("OBJ faces read with materials do not match the geometry")
        done += len(f)
        visual = geometry.get("visual")
        uv = getattr(visual, "uv", None)
        corner_uv.append(np.full((len(f), 3, 2), np.nan) if uv is None else np.asarray(uv)[f])
        vc = _rgba(geometry.get("vertex_colors"), len(v))
        if vc is not None:
            colors[original.reshape(-1)] = vc[f.reshape(-1)]
        material = getattr(visual, "material", None)
        if material is not None:
            faces_of[id(material)] = faces_of.get(id(material), 0) + len(f)
            found[id(material)] = material
    cuv = np.concatenate(corner_uv) if corner_uv else None
    if cuv is not None and np.isnan(cuv).all():
        cuv = None
    elif cuv is not None:
        cuv = np.nan_to_num(cuv)
    has_colors = not np.isnan(colors).all()
    base = texture = None
    if faces_of:  # the material of the most faces
        base, texture = _material_colour_and_texture(found[max(faces_of, key=faces_of.__getitem__)])
    if not _obj_has_mtl(path, text):
        base = texture = None  # trimesh's default material, not the file's
    return replace(part, corner_uv=cuv, colors=np.nan_to_num(colors, nan=1.0) if has_colors else None,
                   base_color=base, texture=texture)


def _obj_has_mtl(path: Path, text: str) -> bool:
    for line in text.splitlines():
        if line.startswith("mtllib"):
            return (path.parent / line[6:].strip()).is_file()   # a regular file (or a link to one)
    return False


def ply_attributes(part: MeshPart, elements: dict[str, Any], kwargs: dict[str, Any]) -> MeshPart:
    """Per-vertex UVs and colours, per-face ``texcoord`` and the ``TextureFile`` of a PLY."""
    n = len(part.vertices)
    vertex = elements["vertex"]["data"]
    names = set(vertex.dtype.names or ())
    uv = corner_uv = None
    for u, v in (("texture_u", "texture_v"), ("u", "v"), ("s", "t")):
        if {u, v} <= names:
            uv = np.column_stack([vertex[u], vertex[v]]).astype(np.float64)
            break
    face = elements.get("face", {}).get("data")
    if face is not None and getattr(face, "dtype", None) is not None and face.dtype.names \
            and "texcoord" in face.dtype.names:
        tc = face["texcoord"]
        tc = tc[tc.dtype.names[-1]] if tc.dtype.names else tc
        tc = np.asarray(tc, dtype=np.float64)
        if tc.shape == (len(part.faces), 6):
            corner_uv = tc.reshape(-1, 3, 2)
    channels = [c for c in ("red", "green", "blue", "alpha") if c in names]
    colors = _rgba(np.column_stack([vertex[c] for c in channels]), n) if len(channels) >= 3 else None
    visual = kwargs.get("visual")
    texture = _image(getattr(getattr(visual, "material", None), "image", None)) if visual is not None else None
    return replace(part, uv=uv, corner_uv=corner_uv, colors=colors, texture=texture)


def usd_attributes(part: MeshPart, mesh: Any, corners: np.ndarray, counts: np.ndarray) -> MeshPart:
    """``primvars:st`` and ``primvars:displayColor`` of a ``UsdGeom.Mesh`` (``corners (T, 3)``
    index its face-vertex list)."""
    from pxr import UsdGeom

    api = UsdGeom.PrimvarsAPI(mesh.GetPrim())
    n, n_corners = len(part.vertices), int(counts.sum())
    uv = corner_uv = colors = base = None
    st = api.GetPrimvar("st")
    if st and st.HasValue():
        values = np.asarray(st.ComputeFlattened(), dtype=np.float64).reshape(-1, 2)
        interp = st.GetInterpolation()
        if interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(values) == n:
            uv = values
        elif interp == UsdGeom.Tokens.faceVarying and len(values) == n_corners:
            corner_uv = values[corners]
    dc = api.GetPrimvar("displayColor")
    if dc and dc.HasValue():
        values = np.asarray(dc.ComputeFlattened(), dtype=np.float64).reshape(-1, 3)
        interp = dc.GetInterpolation()
        if interp == UsdGeom.Tokens.constant and len(values) >= 1:
            base = np.r_[np.clip(values[0], 0, 1), 1.0]
        elif interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(values) == n:
            colors = _rgba(values)
    return replace(part, uv=uv, corner_uv=corner_uv, colors=colors, base_color=base)
