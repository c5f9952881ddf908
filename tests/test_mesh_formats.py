"""Meshes users have: PLY triangle strips, textured GLB, OBJ + MTL, USD primvars, multi-part GLB.

Every file is built here from a known mesh (trimesh writes the GLBs, the PLY/OBJ/MTL text is
written by hand so that strips and UV seams are exactly what the test says), then read back.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from pipeline.characters.manifest import check_character, init_character, load_character
from pipeline.errors import InputError
from pipeline.formats.image import write_png
from pipeline.formats.mesh import load_mesh, load_mesh_parts, strips_to_triangles
from pipeline.formats.mesh_material import GREY, load_mesh_material, split_uv_seams

ROOT = Path(__file__).resolve().parents[1]
HUMAN = ROOT / "manifests" / "characters" / "meshes" / "human.ply"
MESHES = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes"


def _grid(rows: int = 6, cols: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """A half cylinder of ``rows x cols`` vertices (id ``r * cols + c``) and its triangles, two
    per quad, wound outwards: ``(a0, b0, a1)``, ``(a1, b0, b1)`` with ``a`` row r, ``b`` row r+1."""
    t = np.linspace(0.0, np.pi, cols)
    z = np.linspace(2.0, 0.0, rows)
    vertices = np.array([[np.cos(a), np.sin(a), h] for h in z for a in t])
    faces = []
    for r in range(rows - 1):
        for c in range(cols - 1):
            a0, a1, b0, b1 = r * cols + c, r * cols + c + 1, (r + 1) * cols + c, (r + 1) * cols + c + 1
            faces += [[a0, b0, a1], [a1, b0, b1]]
    return vertices, np.array(faces)


def _row_strips(rows: int, cols: int) -> list[list[int]]:
    """One strip per row of quads (a0 b0 a1 b1 a2 b2 ...), the first row cut in two strips of
    different lengths (columns 0..3 and 3..)."""
    strips = [[v for c in range(cols) for v in (r * cols + c, (r + 1) * cols + c)] for r in range(rows - 1)]
    return [strips[0][:8], strips[0][6:], *strips[1:]]


def _canonical(faces: np.ndarray) -> set[tuple[int, ...]]:
    """Triangles up to a cyclic rotation (the winding is kept)."""
    out = set()
    for f in np.asarray(faces).tolist():
        k = f.index(min(f))
        out.add(tuple(f[k:] + f[:k]))
    return out


def _write_strip_ply(path: Path, vertices: np.ndarray, strips: list[list[int]], *, ascii: bool,
                     one_list: bool = True) -> Path:
    lists = [[i for s in strips for i in (*s, -1)][:-1]] if one_list else strips
    header = ["ply", "format ascii 1.0" if ascii else "format binary_little_endian 1.0",
              f"element vertex {len(vertices)}", "property float x", "property float y", "property float z",
              f"element tristrips {len(lists)}", "property list int int vertex_indices", "end_header"]
    if ascii:
        body = [" ".join(f"{x:.7g}" for x in v) for v in vertices]
        body += [" ".join(str(i) for i in [len(s), *s]) for s in lists]
        path.write_text("\n".join(header + body) + "\n")
    else:
        data = np.asarray(vertices, dtype="<f4").tobytes()
        data += b"".join(np.asarray([len(s), *s], dtype="<i4").tobytes() for s in lists)
        path.write_bytes(("\n".join(header) + "\n").encode() + data)
    return path


# --------------------------------------------------------------------------------------------
# PLY triangle strips


def test_strips_alternate_their_winding_restart_at_minus_one_and_drop_degenerates():
    assert strips_to_triangles([0, 1, 2, 3, -1, 4, 5, 6]).tolist() == [[0, 1, 2], [3, 2, 1], [4, 5, 6]]
    # a repeated index: its two degenerate triangles are dropped and still count for the
    # parity, so (2, 3, 4) is the strip's fourth triangle, odd, and turned
    tri = strips_to_triangles([0, 1, 2, 2, 3, 4])
    assert _canonical(tri) == _canonical(np.array([[0, 1, 2], [3, 2, 4]]))
    assert strips_to_triangles([-1, 0, 1, -1, 2]).shape == (0, 3)


@pytest.mark.parametrize("ascii", [False, True], ids=["binary", "ascii"])
@pytest.mark.parametrize("one_list", [True, False], ids=["restarts", "one-strip-per-entry"])
def test_a_tristrip_ply_reads_as_its_triangles_with_their_normals(tmp_path, ascii, one_list):
    vertices, faces = _grid()
    path = _write_strip_ply(tmp_path / "strips.ply", vertices, _row_strips(6, 9), ascii=ascii, one_list=one_list)
    v, f = load_mesh(path)
    np.testing.assert_allclose(v, vertices, atol=1e-6)
    assert _canonical(f) == _canonical(faces)
    ours = trimesh.Trimesh(v, f, process=False).face_normals
    known = trimesh.Trimesh(vertices, faces, process=False).face_normals
    order = {t: i for i, t in enumerate(sorted(_canonical(faces)))}
    ia = [order[t] for t in [min(_canonical([x])) for x in f]]
    ib = [order[t] for t in [min(_canonical([x])) for x in faces]]
    np.testing.assert_allclose(ours[np.argsort(ia)], known[np.argsort(ib)], atol=1e-5)
    # the half cylinder's normals point away from its axis
    centres = v[f].mean(axis=1)
    assert (np.einsum("ij,ij->i", ours[:, :2], centres[:, :2]) > 0).all()


def test_a_truncated_tristrip_ply_names_the_file(tmp_path):
    vertices, _ = _grid()
    path = _write_strip_ply(tmp_path / "cut.ply", vertices, _row_strips(6, 9), ascii=False, one_list=False)
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(InputError, match=r"cut\.ply: cannot read mesh"):
        load_mesh(path)


def test_a_ply_without_faces_or_strips_names_the_file(tmp_path):
    path = tmp_path / "points.ply"
    path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                    "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(InputError, match=r"points\.ply.*no triangles"):
        load_mesh(path)


# --------------------------------------------------------------------------------------------
# GLB with a material and a texture


def _checker(n: int = 8) -> np.ndarray:
    img = np.zeros((n, n, 3), dtype=np.uint8)
    img[...] = (20, 40, 220)
    img[(np.add.outer(np.arange(n), np.arange(n)) % 2) == 0] = (240, 200, 10)
    img[0, 0] = (255, 0, 0)  # row 0 is the top of the image
    return img


def _pbr(texture: np.ndarray | None, factor=(255, 128, 64, 255)) -> trimesh.visual.material.PBRMaterial:
    from PIL import Image

    return trimesh.visual.material.PBRMaterial(
        name="skin", baseColorFactor=list(factor),
        baseColorTexture=None if texture is None else Image.fromarray(texture))


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_a_textured_glb_keeps_uvs_texture_and_base_colour_in_the_files_vertex_order(tmp_path, suffix):
    sphere = trimesh.creation.uv_sphere(radius=1.0, count=[10, 12])
    uv = np.column_stack([np.arctan2(sphere.vertices[:, 1], sphere.vertices[:, 0]) / (2 * np.pi) + 0.5,
                          sphere.vertices[:, 2] * 0.5 + 0.5])
    sphere.visual = trimesh.visual.TextureVisuals(uv=uv, material=_pbr(_checker()))
    path = tmp_path / f"ball{suffix}"
    if suffix == ".glb":
        sphere.export(path)
    else:  # JSON beside its buffers and texture image
        for name, data in trimesh.exchange.gltf.export_gltf(trimesh.Scene(sphere)).items():
            (tmp_path / ("ball.gltf" if name == "model.gltf" else name)).write_bytes(data)

    v, f = load_mesh(path)
    np.testing.assert_allclose(v, sphere.vertices, atol=1e-6)  # no duplicate positions: order kept
    assert (f == sphere.faces).all()
    m = load_mesh_material(path)
    assert m.given == {"uv", "base_color", "texture"}
    np.testing.assert_allclose(m.uv, uv, atol=1e-6)  # glTF's top-left UVs turned back by trimesh
    np.testing.assert_allclose(m.base_color, np.array([255, 128, 64, 255]) / 255)
    assert m.texture is not None and m.texture.dtype == np.uint8
    assert (m.texture == _checker()).all()
    assert m.vertex_colors is None


def test_glb_seams_are_welded_and_every_corner_keeps_its_uv(tmp_path):
    box = trimesh.creation.box()  # 8 corners
    soup = trimesh.Trimesh(box.vertices[box.faces.reshape(-1)], np.arange(36).reshape(-1, 3), process=False)
    corner_uv = np.tile([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], (12, 1)) * 0.5 + np.repeat(
        np.arange(12) % 2, 3)[:, None] * 0.5  # per-face UVs: the seams are everywhere
    soup.visual = trimesh.visual.TextureVisuals(uv=corner_uv, material=_pbr(_checker()))
    path = tmp_path / "box.glb"
    soup.export(path)

    v, f = load_mesh(path)
    assert v.shape == (8, 3)  # 36 stored vertices, 8 positions
    np.testing.assert_allclose(v[f], box.vertices[box.faces], atol=1e-6)
    m = load_mesh_material(path)
    np.testing.assert_allclose(m.corner_uv.reshape(-1, 2), corner_uv, atol=1e-6)
    assert len(m.seam_vertices) == 8
    split = split_uv_seams(v, f, m)
    np.testing.assert_array_equal(split.source[:8], np.arange(8))  # file ids unchanged
    np.testing.assert_allclose(split.vertices[split.faces], v[f])
    np.testing.assert_allclose(split.uv[split.faces].reshape(-1, 2), corner_uv, atol=1e-6)
    assert (split.source[split.faces] == f).all()
    # a deformed mesh renders through source
    moved = v + 1.0
    np.testing.assert_allclose(moved[split.source], split.vertices + 1.0)


def test_vertex_colours_of_a_glb_and_a_ply(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=1)
    colours = np.zeros((len(mesh.vertices), 4), dtype=np.uint8)
    colours[:, 0] = np.arange(len(mesh.vertices)) * 5
    colours[:, 3] = 255
    mesh.visual.vertex_colors = colours
    mesh.export(tmp_path / "c.glb")
    mesh.export(tmp_path / "c.ply")
    for name in ("c.glb", "c.ply"):
        m = load_mesh_material(tmp_path / name)
        assert "vertex_colors" in m.given, name
        np.testing.assert_allclose(m.vertex_colors, colours / 255, atol=1 / 255, err_msg=name)
        np.testing.assert_array_equal(m.base_color, GREY)


def test_a_mesh_without_material_is_grey(tmp_path):
    m = load_mesh_material(HUMAN)
    assert m.given == frozenset() and m.uv is None and m.texture is None
    np.testing.assert_array_equal(m.base_color, GREY)
    with pytest.raises(ValueError, match="no UVs"):
        split_uv_seams(*load_mesh(HUMAN), m)


# --------------------------------------------------------------------------------------------
# OBJ + MTL


def _write_obj_with_mtl(folder: Path, *, mtl: bool = True) -> Path:
    """Two triangles over 4 positions with a UV seam along their shared edge, Kd and map_Kd."""
    write_png(folder / "checker.png", _checker())
    if mtl:
        (folder / "quad.mtl").write_text("newmtl skin\nKd 0.2 0.4 0.6\nmap_Kd checker.png\n")
    (folder / "quad.obj").write_text(
        "mtllib quad.mtl\n"
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0 0.5 0.25 1.0\n"
        "vt 0 0\nvt 0.5 0\nvt 0.5 1\nvt 0.6 0\nvt 1 1\nvt 0.6 1\n"
        "usemtl skin\n"
        "f 1/1 2/2 3/3\n"
        "f 1/4 3/5 4/6\n"
    )
    return folder / "quad.obj"


def test_an_obj_with_mtl_keeps_the_v_order_corner_uvs_kd_and_map_kd(tmp_path):
    path = _write_obj_with_mtl(tmp_path)
    v, f = load_mesh(path)
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 2], [0, 2, 3]]  # vt never adds a vertex
    m = load_mesh_material(path)
    np.testing.assert_allclose(m.corner_uv, [[[0, 0], [0.5, 0], [0.5, 1]], [[0.6, 0], [1, 1], [0.6, 1]]])
    assert m.seam_vertices.tolist() == [0, 2]
    np.testing.assert_allclose(m.uv[[1, 3]], [[0.5, 0], [0.6, 1]])
    np.testing.assert_allclose(m.base_color[:3], [0.2, 0.4, 0.6], atol=1 / 255)
    assert m.texture is not None and (m.texture == _checker()).all()
    assert split_uv_seams(v, f, m).vertices.shape == (6, 3)


def test_an_obj_whose_mtl_is_missing_keeps_its_uvs_and_is_grey(tmp_path):
    m = load_mesh_material(_write_obj_with_mtl(tmp_path, mtl=False))
    assert m.given == {"uv"}
    np.testing.assert_array_equal(m.base_color, GREY)


def test_an_obj_with_several_materials_keeps_the_v_order_and_takes_the_material_of_most_faces(tmp_path):
    (tmp_path / "two.mtl").write_text("newmtl a\nKd 1 0 0\nnewmtl b\nKd 0 1 0\n")
    (tmp_path / "two.obj").write_text(
        "mtllib two.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
        "usemtl b\nf 1/1 3/3 4/4\nusemtl a\nf 1/1 2/2 3/3\nf 2/2 5/1 3/3\n")
    v, f = load_mesh(tmp_path / "two.obj")
    np.testing.assert_array_equal(v, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]])
    assert _canonical(f) == _canonical(np.array([[0, 2, 3], [0, 1, 2], [1, 4, 2]]))
    m = load_mesh_material(tmp_path / "two.obj")
    np.testing.assert_allclose(m.base_color, [1, 0, 0, 1])
    uv_of = {0: (0, 0), 1: (1, 0), 2: (1, 1), 3: (0, 1)}
    for face, corners in zip(f.tolist(), m.corner_uv.tolist(), strict=True):
        expected = [(0, 0) if (vid == 4) else uv_of[vid] for vid in face]
        assert [tuple(c) for c in corners] == expected


@pytest.mark.skipif(not (MESHES / "spot.obj").is_file(), reason=f"shared meshes not found at {MESHES}")
def test_the_real_spot_obj_keeps_its_2930_vertices_and_its_3225_uvs():
    vt, corners = [], []
    for line in (MESHES / "spot.obj").read_text().splitlines():
        if line.startswith("vt "):
            vt.append([float(x) for x in line.split()[1:3]])
        elif line.startswith("f "):
            corners.append([int(c.split("/")[1]) - 1 for c in line.split()[1:]])
    v, f = load_mesh(MESHES / "spot.obj")
    m = load_mesh_material(MESHES / "spot.obj")
    assert len(v) == 2930
    np.testing.assert_allclose(m.corner_uv, np.asarray(vt)[np.asarray(corners)])
    assert split_uv_seams(v, f, m).vertices.shape == (3225, 3)


# --------------------------------------------------------------------------------------------
# USD primvars


def test_usd_display_colour_and_face_varying_uvs(tmp_path):
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(str(tmp_path / "quad.usda"))
    mesh = UsdGeom.Mesh.Define(stage, "/quad")
    mesh.GetPointsAttr().Set(Vt.Vec3fArray([Gf.Vec3f(0, 0, 0), Gf.Vec3f(1, 0, 0), Gf.Vec3f(1, 1, 0),
                                            Gf.Vec3f(0, 1, 0)]))
    mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray([4]))
    mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray([0, 1, 2, 3]))
    mesh.GetDisplayColorAttr().Set(Vt.Vec3fArray([Gf.Vec3f(0.25, 0.5, 0.75)]))
    api = UsdGeom.PrimvarsAPI(mesh.GetPrim())
    st = api.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    st.Set(Vt.Vec2fArray([(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]))
    stage.Save()

    v, f = load_mesh(tmp_path / "quad.usda")
    assert f.tolist() == [[0, 1, 2], [0, 2, 3]]
    m = load_mesh_material(tmp_path / "quad.usda")
    np.testing.assert_allclose(m.base_color, [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(m.corner_uv, [[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]])
    np.testing.assert_allclose(m.uv, v[:, :2])


# --------------------------------------------------------------------------------------------
# Multi-part GLB: the face part chosen or declared, the others left out of the character


def _eye(centre, radius=0.6) -> trimesh.Trimesh:
    eye = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    eye.apply_translation(centre)
    return eye


def _head_with_eyes(path: Path, *, lips: bool = False) -> tuple[np.ndarray, np.ndarray]:
    head_v, head_f = load_mesh(HUMAN)
    head = trimesh.Trimesh(head_v, head_f, process=False)
    scene = trimesh.Scene()
    scene.add_geometry(head, node_name="Head", geom_name="head_mesh")
    top = head_v[:, 1].max()
    scene.add_geometry(_eye([2.0, top * 0.6, 4.0]), node_name="EyeL", geom_name="eye_l")
    scene.add_geometry(_eye([-2.0, top * 0.6, 4.0]), node_name="EyeR", geom_name="eye_r")
    if lips:  # a part that shares positions with the head: a triangle on three head vertices
        scene.add_geometry(trimesh.Trimesh(head_v[head_f[:2].reshape(-1)], np.arange(6).reshape(2, 3),
                                           process=False), node_name="Lips", geom_name="lips")
    scene.export(path)
    return head_v, head_f


def test_the_largest_part_of_a_multi_part_glb_is_the_face(tmp_path):
    head_v, head_f = _head_with_eyes(tmp_path / "head.glb")
    parts = load_mesh_parts(tmp_path / "head.glb")
    assert parts.chosen_by == "largest" and parts.face.names == ("Head", "head_mesh")
    assert sorted(p.name for p in parts.others) == ["EyeL", "EyeR"]
    v, f = load_mesh(tmp_path / "head.glb")
    np.testing.assert_allclose(v, head_v, atol=1e-5)  # float32 in the file
    assert (f == head_f).all()
    eye = load_mesh(tmp_path / "head.glb", part="eye_l")[0]  # by mesh name
    np.testing.assert_allclose(eye, load_mesh(tmp_path / "head.glb", part="EyeL")[0])
    assert len(eye) == 162
    with pytest.raises(InputError, match=r"head\.glb: no mesh part named 'Nose'.*EyeL"):
        load_mesh(tmp_path / "head.glb", part="Nose")


def test_a_part_touching_the_face_joins_it(tmp_path):
    head_v, _ = _head_with_eyes(tmp_path / "head.glb", lips=True)
    parts = load_mesh_parts(tmp_path / "head.glb")
    assert "Lips" in parts.face.names and sorted(p.name for p in parts.others) == ["EyeL", "EyeR"]
    v, f = parts.face.vertices, parts.face.faces
    assert len(v) == len(head_v)  # the lips' vertices are the head's own, welded
    assert len(f) == len(load_mesh(HUMAN)[1]) + 2


def test_init_on_a_multi_part_glb_records_the_face_part_and_the_character_is_the_head(tmp_path):
    head_v, _ = _head_with_eyes(tmp_path / "head.glb")
    out = init_character(tmp_path / "head.glb", tmp_path / "head.yaml", facing="+Z")
    assert yaml.safe_load(out.read_text())["mesh_part"] == "Head"
    character = load_character(out)
    assert character.mesh_part == "Head" and len(character.vertices) == len(head_v)
    assert check_character(out)["ok"]
    # declaring an eye makes the eye the face: the stored vertex ids no longer exist
    doc = yaml.safe_load(out.read_text())
    doc["mesh_part"] = "EyeL"
    (tmp_path / "eye.yaml").write_text(yaml.safe_dump(doc))
    assert not check_character(tmp_path / "eye.yaml")["ok"]


def test_a_broken_glb_names_the_file(tmp_path):
    (tmp_path / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    with pytest.raises(InputError, match=r"broken\.glb: cannot read mesh"):
        load_mesh(tmp_path / "broken.glb")


# --------------------------------------------------------------------------------------------
# The shared real meshes in other formats keep the OBJ's vertex ids


@pytest.mark.skipif(not MESHES.is_dir(), reason=f"shared meshes not found at {MESHES}")
@pytest.mark.parametrize("mesh", ["demosthenes-low-res.obj", "goathead.obj", "mediapipe_canonical_face_model.obj",
                                  "penguin.obj", "spot.obj"])
def test_a_shared_mesh_as_glb_and_as_tristrip_ply_has_the_objs_vertex_ids(tmp_path, mesh):
    v0, f0 = load_mesh(MESHES / mesh)
    uv0 = load_mesh_material(MESHES / mesh).corner_uv
    # trimesh reads the OBJ with its UVs split at the seams and writes that into the GLB
    trimesh.load(str(MESHES / mesh), process=False).export(tmp_path / "m.glb")
    _write_strip_ply(tmp_path / "m.ply", v0, [list(t) for t in f0], ascii=False)
    for name in ("m.glb", "m.ply"):
        v, f = load_mesh(tmp_path / name)
        np.testing.assert_allclose(v, v0, atol=1e-5, err_msg=name)
        np.testing.assert_array_equal(f, f0, err_msg=name)
    if uv0 is not None:
        np.testing.assert_allclose(load_mesh_material(tmp_path / "m.glb").corner_uv, uv0, atol=1e-6)
