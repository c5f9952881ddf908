"""Blendshape targets from users' files (pipeline/formats/mesh_targets.py): known offsets written into
glTF/GLB (by hand and by pygltflib), USD (pxr, checked against UsdSkel's own blend-shape query) and
folders of OBJ/PLY targets made from a real mesh; every refusal names the file and the cause."""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.formats.mesh import load_mesh, write_ply
from pipeline.formats.mesh_targets import read_mesh_targets, read_target_file, read_target_folder

MESHES = Path(__file__).parents[2] / "shared" / "data" / "meshes"
FACE = MESHES / "mediapipe_canonical_face_model.obj"


# --------------------------------------------------------------------------------------------
# glTF written by hand: JSON + one binary buffer


class _Gltf:
    """A glTF document under construction: arrays become accessors in one binary buffer."""

    def __init__(self) -> None:
        self.blob = bytearray()
        self.doc: dict = {"asset": {"version": "2.0"}, "accessors": [], "bufferViews": [], "buffers": [],
                          "meshes": [], "nodes": [], "scenes": [{"nodes": []}], "scene": 0}

    def view(self, data: np.ndarray) -> int:
        self.blob += b"\0" * (-len(self.blob) % 4)
        self.doc["bufferViews"].append({"buffer": 0, "byteOffset": len(self.blob), "byteLength": data.nbytes})
        self.blob += data.tobytes()
        return len(self.doc["bufferViews"]) - 1

    def accessor(self, data: np.ndarray, component: int, kind: str, **extra) -> int:
        entry = {"bufferView": self.view(data), "componentType": component, "count": len(data), "type": kind, **extra}
        if kind == "VEC3" and component == 5126:
            entry.update(min=data.min(axis=0).tolist(), max=data.max(axis=0).tolist())
        self.doc["accessors"].append(entry)
        return len(self.doc["accessors"]) - 1

    def sparse(self, count: int, rows: np.ndarray, values: np.ndarray) -> int:
        """A VEC3 float accessor of ``count`` zeros but ``values`` at ``rows`` (no bufferView)."""
        self.doc["accessors"].append({
            "componentType": 5126, "count": count, "type": "VEC3",
            "sparse": {"count": len(rows),
                       "indices": {"bufferView": self.view(rows.astype("<u2")), "componentType": 5123},
                       "values": {"bufferView": self.view(values.astype("<f4"))}}})
        return len(self.doc["accessors"]) - 1

    def mesh(self, name: str, positions: np.ndarray, faces: np.ndarray, targets: list[int],
             names: list[str] | None = None, **node) -> None:
        primitive = {"attributes": {"POSITION": self.accessor(positions.astype("<f4"), 5126, "VEC3")},
                     "indices": self.accessor(faces.astype("<u4").reshape(-1), 5125, "SCALAR"),
                     "targets": [{"POSITION": t} for t in targets]}
        entry: dict = {"name": name, "primitives": [primitive]}
        if names is not None:
            entry["extras"] = {"targetNames": names}
        self.doc["meshes"].append(entry)
        self.doc["nodes"].append({"name": name, "mesh": len(self.doc["meshes"]) - 1, **node})
        self.doc["scenes"][0]["nodes"].append(len(self.doc["nodes"]) - 1)

    def glb(self, path: Path) -> Path:
        self.doc["buffers"] = [{"byteLength": len(self.blob)}]
        text = json.dumps(self.doc).encode()
        text += b" " * (-len(text) % 4)
        blob = bytes(self.blob) + b"\0" * (-len(self.blob) % 4)
        body = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(blob), 0x004E4942) + blob
        path.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)
        return path


# A strip of four quads, its vertex 6 a copy of vertex 1 (a seam, as glTF stores one: load_mesh welds it).
STRIP = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0], [1, 1, 0], [2, 1, 0], [1, 0, 0], [0.5, -1, 0.2]],
                 dtype=np.float64)
STRIP_FACES = np.array([[0, 1, 4], [0, 4, 3], [6, 2, 5], [6, 5, 4], [0, 7, 6]])
JAW = np.array([[0, 0, 0], [0, -1, 0.5], [0, 0, 0], [0, 0.25, 0], [0, 0, 0.125], [0, 0, 0], [0, -1, 0.5],
                [0, -2, 1]], dtype=np.float64)
SMILE_ROWS = np.array([1, 5, 6])
SMILE_VALUES = np.array([[0.5, 0, 0], [-0.25, 0.5, 0], [0.5, 0, 0]])
ROTATE = [0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)]   # 45 degrees about z (x, y, z, w)


def _strip_glb(path: Path, jaw: np.ndarray = JAW, names: list[str] | None = None, **node) -> Path:
    gltf = _Gltf()
    targets = [gltf.accessor(jaw.astype("<f4"), 5126, "VEC3"), gltf.sparse(len(STRIP), SMILE_ROWS, SMILE_VALUES)]
    gltf.mesh("face", STRIP, STRIP_FACES, targets, ["jawOpen", "smile"] if names is None else names, **node)
    return gltf.glb(path)


def _smile() -> np.ndarray:
    smile = np.zeros_like(STRIP)
    smile[SMILE_ROWS] = SMILE_VALUES
    return smile


def _morphed(tmp_path: Path, offsets: np.ndarray, **node) -> np.ndarray:
    """load_mesh's vertices of the strip with ``offsets`` added to its positions (the oracle: the
    pipeline's own reader, weld and node transform on the deformed file)."""
    gltf = _Gltf()
    gltf.mesh("face", STRIP + offsets, STRIP_FACES, [], **node)
    return load_mesh(gltf.glb(tmp_path / "morphed.glb"))[0]


def test_glb_morph_targets_dense_and_sparse_follow_load_mesh_welded_vertex_ids(tmp_path):
    node = {"rotation": ROTATE, "scale": [2.0, 2.0, 2.0], "translation": [10.0, -3.0, 1.0]}
    path = _strip_glb(tmp_path / "face.glb", **node)
    rest, _ = load_mesh(path)
    assert len(rest) == 7  # the seam copy welded
    targets = read_mesh_targets(path)
    assert list(targets) == ["jawOpen", "smile"]
    for name, raw in (("jawOpen", JAW), ("smile", _smile())):
        assert targets[name].shape == (7, 3) and targets[name].dtype == np.float64
        np.testing.assert_allclose(rest + targets[name], _morphed(tmp_path, raw, **node), atol=1e-5)
    # known answer: raw vertex 1 is welded vertex 1; the 45-degree turn and scale 2 move (0, -1, 0.5)
    # to (sqrt(2), -sqrt(2), 1)
    np.testing.assert_allclose(targets["jawOpen"][1], [np.sqrt(2), -np.sqrt(2), 1.0], atol=1e-6)
    np.testing.assert_allclose(targets["smile"][0], 0.0)


def test_glb_without_target_names_and_with_normalized_short_components(tmp_path):
    gltf = _Gltf()
    quantised = np.round(JAW / 2 * 32767).astype("<i2")   # |offsets| <= 1 after halving
    targets = [gltf.accessor(quantised, 5122, "VEC3", normalized=True),
               gltf.accessor(np.round(JAW * 4).astype("<i1"), 5120, "VEC3")]   # integers as they are
    gltf.mesh("face", STRIP, STRIP_FACES, targets)
    targets_read = read_mesh_targets(gltf.glb(tmp_path / "q.glb"))
    assert list(targets_read) == ["target_0", "target_1"]
    keep = [0, 1, 2, 3, 4, 5, 7]   # raw vertices in welded order
    np.testing.assert_allclose(targets_read["target_0"], quantised[keep] / 32767.0)
    np.testing.assert_array_equal(targets_read["target_1"], np.round(JAW * 4)[keep])


def test_a_face_split_into_touching_parts_gets_each_parts_targets_and_not_the_eyes(tmp_path):
    gltf = _Gltf()
    skin = STRIP[:6]
    lips = np.array([[0, 0, 0], [1, 0, 0], [0.5, -1, 0.3]])   # shares two positions with the skin
    eye = np.array([[5, 5, 5], [5.5, 5, 5], [5, 5.5, 5]])
    lip_offsets = np.array([[0, 0, 0], [0, 0, 0], [0, -0.5, 0]])
    gltf.mesh("skin", skin, np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]]), [])
    gltf.mesh("lips", lips, np.array([[0, 2, 1]]), [gltf.accessor(lip_offsets.astype("<f4"), 5126, "VEC3")],
              ["lipsPucker"])
    gltf.mesh("eye", eye * 0.1, np.array([[0, 1, 2]]), [gltf.accessor(np.ones((3, 3), "<f4"), 5126, "VEC3")],
              ["eyeBlink"])
    path = gltf.glb(tmp_path / "head.glb")
    rest, _ = load_mesh(path)
    targets = read_mesh_targets(path)
    assert list(targets) == ["lipsPucker"]
    moved = np.flatnonzero(np.abs(targets["lipsPucker"]).max(axis=1) > 0)
    assert moved.tolist() == [int(np.flatnonzero(np.isclose(rest, [0.5, -1, 0.3]).all(axis=1))[0])]
    np.testing.assert_allclose(targets["lipsPucker"][moved[0]], [0, -0.5, 0], atol=1e-7)


def test_a_mesh_of_two_primitives_shares_the_mesh_target_names_and_welds_between_them(tmp_path):
    gltf = _Gltf()
    skin, lips = STRIP[:6], np.array([[0, 0, 0], [1, 0, 0], [0.5, -1, 0.3]])
    skin_jaw, lips_jaw = JAW[:6], np.array([[0, 0, 0], [0, -1, 0.5], [0, -3, 0]])   # agree on (1, 0, 0)

    def primitive(positions, faces, jaw):
        return {"attributes": {"POSITION": gltf.accessor(positions.astype("<f4"), 5126, "VEC3")},
                "indices": gltf.accessor(faces.astype("<u4").reshape(-1), 5125, "SCALAR"),
                "targets": [{"POSITION": gltf.accessor(jaw.astype("<f4"), 5126, "VEC3")}]}

    gltf.doc["meshes"].append({"name": "head", "extras": {"targetNames": ["jawOpen"]}, "primitives": [
        primitive(skin, np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]]), skin_jaw),
        primitive(lips, np.array([[0, 2, 1]]), lips_jaw)]})
    gltf.doc["nodes"].append({"name": "head", "mesh": 0})
    gltf.doc["scenes"][0]["nodes"].append(0)
    path = gltf.glb(tmp_path / "head.glb")
    rest, _ = load_mesh(path)
    assert len(rest) == 7
    targets = read_mesh_targets(path)
    for position, offset in zip(np.concatenate([skin, lips]), np.concatenate([skin_jaw, lips_jaw]), strict=True):
        row = np.flatnonzero(np.isclose(rest, position).all(axis=1))
        np.testing.assert_allclose(targets["jawOpen"][row[0]], offset, atol=1e-7)


def test_welded_copies_with_different_offsets_are_refused_naming_the_target(tmp_path):
    torn = JAW.copy()
    torn[6] = [0, 1, 0.5]   # the seam copy of vertex 1 moves the other way
    path = _strip_glb(tmp_path / "torn.glb", jaw=torn)
    with pytest.raises(InputError, match=r"torn\.glb: blendshape target 'jawOpen' moves apart vertices"):
        read_mesh_targets(path)


def test_bad_and_repeated_glb_target_names_are_refused(tmp_path):
    with pytest.raises(InputError, match=r"k\.glb: mesh 'face' primitive 0: blendshape target 0 has a bad name: "
                                         r"'Key 1' is not a name"):
        read_mesh_targets(_strip_glb(tmp_path / "k.glb", names=["Key 1", "smile"]))
    with pytest.raises(InputError, match=r"names repeat: \['smile'\]"):
        read_mesh_targets(_strip_glb(tmp_path / "r.glb", names=["smile", "smile"]))
    with pytest.raises(InputError, match=r"1 targetNames for 2 morph targets"):
        read_mesh_targets(_strip_glb(tmp_path / "n.glb", names=["smile"]))


def test_a_glb_whose_sparse_target_overruns_its_buffer_is_refused(tmp_path):
    path = _strip_glb(tmp_path / "short.glb")
    data = bytearray(path.read_bytes())
    size = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + size])
    doc["accessors"][doc["meshes"][0]["primitives"][0]["targets"][1]["POSITION"]]["sparse"]["count"] = 1000
    rewritten = _Gltf()
    rewritten.doc, rewritten.blob = doc, bytearray(data[20 + size + 8:])
    with pytest.raises(InputError, match=r"short\.glb: .*too short"):
        read_mesh_targets(rewritten.glb(path))


def test_a_gltf_with_an_external_buffer_reads_the_same(tmp_path):
    glb = _strip_glb(tmp_path / "face.glb")
    data = glb.read_bytes()
    size = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + size])
    (tmp_path / "face.bin").write_bytes(data[20 + size + 8:])
    doc["buffers"][0]["uri"] = "face.bin"
    (tmp_path / "face.gltf").write_text(json.dumps(doc))
    a, b = read_mesh_targets(glb), read_mesh_targets(tmp_path / "face.gltf")
    assert list(a) == list(b)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])
    os.remove(tmp_path / "face.bin")
    os.mkfifo(tmp_path / "face.bin")   # a FIFO where the buffer was: refused, never read
    with pytest.raises(InputError, match=r"face\.gltf"):
        read_mesh_targets(tmp_path / "face.gltf")


def test_a_glb_written_by_pygltflib(tmp_path):
    """An independent writer: pygltflib lays out the GLB container and JSON itself."""
    pygltflib = pytest.importorskip("pygltflib", reason="pygltflib (a test dependency) is not installed")
    positions = STRIP.astype("<f4")
    indices = STRIP_FACES.astype("<u4").reshape(-1)
    jaw = JAW.astype("<f4")
    blob = positions.tobytes() + indices.tobytes() + jaw.tobytes()
    sizes = [positions.nbytes, indices.nbytes, jaw.nbytes]
    offsets = np.cumsum([0, *sizes])
    gltf = pygltflib.GLTF2(
        scene=0, scenes=[pygltflib.Scene(nodes=[0])], nodes=[pygltflib.Node(mesh=0, name="head")],
        meshes=[pygltflib.Mesh(name="head", extras={"targetNames": ["jawOpen"]}, primitives=[pygltflib.Primitive(
            attributes=pygltflib.Attributes(POSITION=0), indices=1, targets=[{"POSITION": 2}])])],
        accessors=[
            pygltflib.Accessor(bufferView=0, componentType=pygltflib.FLOAT, count=len(positions), type="VEC3",
                               min=positions.min(axis=0).tolist(), max=positions.max(axis=0).tolist()),
            pygltflib.Accessor(bufferView=1, componentType=pygltflib.UNSIGNED_INT, count=len(indices), type="SCALAR"),
            pygltflib.Accessor(bufferView=2, componentType=pygltflib.FLOAT, count=len(jaw), type="VEC3")],
        bufferViews=[pygltflib.BufferView(buffer=0, byteOffset=int(o), byteLength=s)
                     for o, s in zip(offsets, sizes, strict=False)],
        buffers=[pygltflib.Buffer(byteLength=len(blob))])
    gltf.set_binary_blob(blob)
    path = tmp_path / "pyg.glb"
    gltf.save_binary(str(path))
    targets = read_mesh_targets(path)
    assert list(targets) == ["jawOpen"]
    np.testing.assert_allclose(targets["jawOpen"], JAW[[0, 1, 2, 3, 4, 5, 7]], atol=1e-7)
    # and pygltflib reads back what we read (its own parse of the same file)
    back = pygltflib.GLTF2().load_binary(str(path))
    assert back.meshes[0].extras["targetNames"] == list(targets)


def test_formats_without_targets_give_none(tmp_path):
    assert read_mesh_targets(FACE) == {}
    rest, faces = load_mesh(FACE)
    assert read_mesh_targets(write_ply(tmp_path / "face.ply", rest, faces)) == {}
    gltf = _Gltf()
    gltf.mesh("face", rest, faces, [])
    assert read_mesh_targets(gltf.glb(tmp_path / "face.glb")) == {}   # a glTF and a USD mesh without shapes
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(tmp_path / "face.usda"))
    mesh = UsdGeom.Mesh.Define(stage, "/Face")
    mesh.CreatePointsAttr(rest.tolist())
    mesh.CreateFaceVertexCountsAttr([3] * len(faces))
    mesh.CreateFaceVertexIndicesAttr(faces.reshape(-1).tolist())
    stage.Save()
    assert read_mesh_targets(tmp_path / "face.usda") == {}
    with pytest.raises(InputError, match="mesh file not found"):
        read_mesh_targets(tmp_path / "missing.obj")


# --------------------------------------------------------------------------------------------
# USD


def _usd_face(path: Path, *, inbetween: bool = False) -> Path:
    from pxr import Gf, Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.CreateNew(str(path))
    root = UsdGeom.Xform.Define(stage, "/Head")
    root.AddTransformOp().Set(Gf.Matrix4d().SetScale(2.0) * Gf.Matrix4d().SetTranslate(Gf.Vec3d(1, 2, 3)))
    mesh = UsdGeom.Mesh.Define(stage, "/Head/Face")
    mesh.CreatePointsAttr([Gf.Vec3f(*p) for p in STRIP[:6]])
    mesh.CreateFaceVertexCountsAttr([4, 4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 4, 3, 1, 2, 5, 4])
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    jaw = UsdSkel.BlendShape.Define(stage, "/Head/Face/jaw")
    jaw.CreateOffsetsAttr([Gf.Vec3f(*p) for p in JAW[:6]])
    smile = UsdSkel.BlendShape.Define(stage, "/Head/Face/smile")
    smile.CreateOffsetsAttr([Gf.Vec3f(0.5, 0, 0), Gf.Vec3f(-0.25, 0.5, 0)])
    smile.CreatePointIndicesAttr([1, 5])
    if inbetween:
        smile.CreateInbetween("half").SetOffsets([Gf.Vec3f(0.25, 0, 0), Gf.Vec3f(0, 0.25, 0)])
    binding.CreateBlendShapesAttr(["jawOpen", "smile"])
    binding.CreateBlendShapeTargetsRel().SetTargets([jaw.GetPath(), smile.GetPath()])
    stage.Save()
    return path


def _usdskel_deformed(path: Path, weights: list[float]) -> np.ndarray:
    """UsdSkel's own blend-shape evaluation of the face, in world space (the oracle)."""
    from pxr import Usd, UsdGeom, UsdSkel, Vt

    stage = Usd.Stage.Open(str(path))
    prim = stage.GetPrimAtPath("/Head/Face")
    query = UsdSkel.BlendShapeQuery(UsdSkel.BindingAPI(prim))
    sub_weights, shapes, sub_shapes = query.ComputeSubShapeWeights(Vt.FloatArray(weights))
    points = UsdGeom.Mesh(prim).GetPointsAttr().Get()
    assert query.ComputeDeformedPoints(sub_weights, shapes, sub_shapes, query.ComputeBlendShapePointIndices(),
                                       query.ComputeSubShapePointOffsets(), points)
    xf = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    return np.asarray(points, dtype=np.float64) @ xf[:3, :3] + xf[3, :3]


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_usd_blendshapes_dense_and_sparse_agree_with_usdskel(tmp_path, suffix):
    path = _usd_face(tmp_path / f"face{suffix}")
    rest, _ = load_mesh(path)
    targets = read_mesh_targets(path)
    assert list(targets) == ["jawOpen", "smile"]
    for i, name in enumerate(targets):
        weights = [0.0, 0.0]
        weights[i] = 1.0
        np.testing.assert_allclose(rest + targets[name], _usdskel_deformed(path, weights), atol=1e-6)
    np.testing.assert_allclose(targets["jawOpen"], 2 * JAW[:6], atol=1e-7)   # scale 2, translation ignored
    np.testing.assert_allclose(targets["smile"][[0, 2, 3, 4]], 0.0)


def test_usd_inbetweens_are_refused(tmp_path):
    path = _usd_face(tmp_path / "face.usda", inbetween=True)
    with pytest.raises(InputError, match=r"face\.usda: mesh /Head/Face: blendshape 'smile' .* has inbetween shapes "
                                         r"\['inbetweens:half'\]"):
        read_mesh_targets(path)


def test_usd_sparse_indices_out_of_range_are_refused(tmp_path):
    from pxr import Usd, UsdSkel

    path = _usd_face(tmp_path / "face.usda")
    stage = Usd.Stage.Open(str(path))
    UsdSkel.BlendShape(stage.GetPrimAtPath("/Head/Face/smile")).GetPointIndicesAttr().Set([1, 99])
    stage.Save()
    with pytest.raises(InputError, match=r"face\.usda: mesh /Head/Face: blendshape 'smile'"):
        read_mesh_targets(path)


# --------------------------------------------------------------------------------------------
# Folders of OBJ / PLY targets, made from the MediaPipe canonical face


def _write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in vertices.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces.tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path


def _known_offsets(rest: np.ndarray) -> dict[str, np.ndarray]:
    low = rest[:, 1] < np.median(rest[:, 1])
    jaw = np.where(low[:, None], [0.0, -0.75, 0.25], 0.0)
    rng = np.random.default_rng(18)
    return {"jawOpen": jaw, "browUp": rng.normal(scale=0.1, size=rest.shape)}


def test_a_folder_of_obj_and_ply_targets_from_a_real_face(tmp_path):
    rest, faces = load_mesh(FACE)
    assert len(rest) == 468
    known = _known_offsets(rest)
    _write_obj(tmp_path / "jawOpen.obj", rest + known["jawOpen"], faces)
    write_ply(tmp_path / "browUp.ply", rest + known["browUp"], faces)
    (tmp_path / "jawOpen.mtl").write_text("newmtl skin\n")   # an OBJ's companions are ignored
    (tmp_path / "README.txt").write_text("targets\n")
    targets = read_target_folder(tmp_path, rest, faces=faces)
    assert list(targets) == ["browUp", "jawOpen"]   # sorted by name
    np.testing.assert_allclose(targets["jawOpen"], known["jawOpen"], atol=1e-12)
    np.testing.assert_allclose(targets["browUp"], known["browUp"], atol=1e-5)   # binary PLY: float32
    np.testing.assert_allclose(read_target_file(tmp_path / "jawOpen.obj", rest), known["jawOpen"], atol=1e-12)


FOLDER_REFUSALS = {   # folder contents (file name -> what to write) -> the message
    "fewer": ({"jawOpen.obj": "fewer"}, r"fewer/jawOpen\.obj: blendshape target has 467 vertices, the mesh has 468"),
    "bad": ({"jaw open.obj": "obj"}, r"jaw open\.obj: blendshape target name .*'jaw open' is not a name"),
    "twice": ({"jawOpen.obj": "obj", "jawOpen.ply": "ply"}, r"jawOpen\.ply: a second target named 'jawOpen'"),
    "welded": ({"jawOpen.obj": "obj", "smile.stl": "stl"}, r"smile\.stl: a blendshape target must be OBJ or PLY"),
    "fifo": ({"jawOpen.obj": "fifo"}, r"fifo/jawOpen\.obj: is a FIFO"),
    "empty": ({"README.txt": "text"}, r"empty: holds no blendshape target"),
}


@pytest.mark.parametrize("case", sorted(FOLDER_REFUSALS))
def test_target_folder_refusals_name_the_file(tmp_path, case):
    rest, faces = load_mesh(FACE)
    files, message = FOLDER_REFUSALS[case]
    folder = tmp_path / case
    folder.mkdir()
    for name, kind in files.items():
        if kind == "fewer":
            _write_obj(folder / name, rest[:-1], faces[np.all(faces < 467, axis=1)])
        elif kind == "obj":
            _write_obj(folder / name, rest, faces)
        elif kind == "ply":
            write_ply(folder / name, rest, faces)
        elif kind == "fifo":
            os.mkfifo(folder / name)
        else:
            (folder / name).write_text("solid x\nendsolid x\n")
    with pytest.raises(InputError, match=message):
        read_target_folder(folder, rest)


def test_a_target_folder_that_is_missing_or_a_file_is_refused(tmp_path):
    rest, _ = load_mesh(FACE)
    with pytest.raises(InputError, match=r"nowhere: blendshape target folder not found"):
        read_target_folder(tmp_path / "nowhere", rest)
    (tmp_path / "a.obj").write_text("v 0 0 0\n")
    with pytest.raises(InputError, match=r"a\.obj: is not a folder"):
        read_target_folder(tmp_path / "a.obj", rest)


def test_a_sculpt_with_the_vertex_order_changed_is_refused_when_faces_are_given(tmp_path):
    rest, faces = load_mesh(FACE)
    order = np.random.default_rng(0).permutation(len(rest))
    inverse = np.argsort(order)
    path = _write_obj(tmp_path / "jawOpen.obj", rest[order], inverse[faces])   # the same surface, renumbered
    read_target_file(path, rest)   # the count alone cannot tell
    with pytest.raises(InputError, match=r"jawOpen\.obj: blendshape target has the mesh's 468 vertices but other "
                                         r"faces .* its vertex order is not the mesh's"):
        read_target_file(path, rest, faces=faces)
    with pytest.raises(InputError, match=r"t\.glb: a blendshape target must be OBJ or PLY"):
        read_target_file(tmp_path / "t.glb", rest)
