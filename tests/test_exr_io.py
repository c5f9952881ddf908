"""EXR round trips: pixel types, every compression, header attributes, and an independent reader."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.formats import exr as exr_io

LOSSLESS = ("NONE", "RLE", "ZIPS", "ZIP", "PIZ", "ZSTD", "HTJ2K32")


def _channels(h: int = 24, w: int = 40) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    z = rng.uniform(1.0, 9.0, (h, w)).astype(np.float32)
    z[:4] = np.inf
    return {
        "R": rng.uniform(0, 1, (h, w)).astype(np.float16),
        "N.X": rng.uniform(-1, 1, (h, w)).astype(np.float16),
        "Z": z,
        "id": rng.integers(0, 2**24, (h, w)).astype(np.uint32),
    }


def _attributes() -> dict:
    return {
        "sentence": "S0042",
        "frame": 17,
        "fps": 25.0,
        "view": np.arange(16, dtype=np.float32).reshape(4, 4),
        "viewd": np.arange(16, dtype=np.float64).reshape(4, 4) / 3,
    }


@pytest.mark.parametrize("compression", LOSSLESS)
def test_lossless_round_trip(tmp_path, compression):
    channels = _channels()
    path = exr_io.write_exr(tmp_path / "a.exr", channels, attributes=_attributes(),
                            compression=compression)
    back, header = exr_io.read_exr(path)
    assert set(back) == set(channels)
    for name, a in channels.items():
        assert back[name].dtype == a.dtype
        np.testing.assert_array_equal(back[name], a)
    assert header["compression"] == compression
    assert header["sentence"] == "S0042" and header["frame"] == 17 and header["fps"] == 25.0
    assert header["view"].dtype == np.float32
    np.testing.assert_array_equal(header["view"], _attributes()["view"])
    np.testing.assert_array_equal(header["viewd"], _attributes()["viewd"])
    assert [p.name for p in tmp_path.iterdir()] == ["a.exr"]       # no temporary left


@pytest.mark.parametrize("compression", ["PXR24", "DWAA", "DWAB"])
def test_lossy_compressions_read_back_close(tmp_path, compression):
    channels = _channels()
    exr_io.write_exr(tmp_path / "a.exr", channels, compression=compression)
    back, header = exr_io.read_exr(tmp_path / "a.exr")
    assert header["compression"] == compression
    np.testing.assert_array_equal(back["id"], channels["id"])          # integers never lossy
    finite = np.isfinite(channels["Z"])
    np.testing.assert_array_equal(np.isfinite(back["Z"]), finite)
    np.testing.assert_allclose(back["Z"][finite], channels["Z"][finite], rtol=1e-4)
    np.testing.assert_allclose(back["N.X"].astype(np.float32), channels["N.X"].astype(np.float32),
                               atol=0.1)


def test_header_only_read(tmp_path):
    exr_io.write_exr(tmp_path / "a.exr", _channels(), attributes=_attributes(), compression="PIZ")
    header = exr_io.read_exr_header(tmp_path / "a.exr")
    assert header["compression"] == "PIZ" and header["sentence"] == "S0042"
    assert [c.name for c in header["channels"]] == ["N.X", "R", "Z", "id"]


def test_openimageio_reads_the_same_pixels_and_attributes(tmp_path):
    oiio = pytest.importorskip("OpenImageIO")
    channels = _channels()
    exr_io.write_exr(tmp_path / "a.exr", channels, attributes=_attributes())
    inp = oiio.ImageInput.open(str(tmp_path / "a.exr"))
    assert inp is not None, oiio.geterror()
    try:
        spec = inp.spec()
        names = list(spec.channelnames)
        assert sorted(names) == sorted(channels)
        formats = {n: str(f) for n, f in zip(names, spec.channelformats, strict=True)}
        assert formats == {"N.X": "half", "R": "half", "Z": "float", "id": "uint"}
        assert spec.getattribute("sentence") == "S0042"
        assert spec.getattribute("frame") == 17
        np.testing.assert_array_equal(np.reshape(spec.getattribute("view"), (4, 4)),
                                      _attributes()["view"])
        for i, name in enumerate(names):
            pixels = inp.read_image(0, 0, i, i + 1, formats[name])
            np.testing.assert_array_equal(np.squeeze(pixels, -1), channels[name])
    finally:
        inp.close()


@pytest.mark.parametrize(
    ("channels", "kwargs", "match"),
    [
        ({}, {}, "at least one"),
        ({"R": np.zeros((2, 2, 1), np.float16)}, {}, r"\(H, W\)"),
        ({"R": np.zeros((2, 2), np.float64)}, {}, "float16, float32 or uint32"),
        ({"R": np.zeros((2, 2), np.float16), "G": np.zeros((2, 3), np.float16)}, {}, "shape"),
        ({"R": np.zeros((2, 2), np.float16)}, {"compression": "B44"}, "compression"),
        ({"R": np.zeros((2, 2), np.float16)}, {"attributes": {"compression": "x"}}, "OpenEXR"),
        ({"R": np.zeros((2, 2), np.float16)}, {"attributes": {"ok": True}}, "booleans"),
        ({"R": np.zeros((2, 2), np.float16)}, {"attributes": {"m": np.eye(3)}}, "4, 4"),
    ],
)
def test_bad_arguments_are_named(tmp_path, channels, kwargs, match):
    with pytest.raises(ValueError, match=match):
        exr_io.write_exr(tmp_path / "a.exr", channels, **kwargs)
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("threads", [0, 3])
def test_background_writer_on_the_thread_pool_is_exact_for_both_readers(tmp_path, threads):
    """Frames written by ExrWriter with OpenEXR's pool (several chunks: 64 rows of ZIP's 16)
    read back bit for bit by OpenEXR and, if installed, OpenImageIO, in the order given."""
    oiio = pytest.importorskip("OpenImageIO") if threads else None
    frames = [_channels(64, 48) for _ in range(3)]
    for i, ch in enumerate(frames):
        ch["R"] = (ch["R"] + np.float16(i)).astype(np.float16)
    exr_io.set_threads(threads)
    try:
        with exr_io.ExrWriter(pending=1) as writer:
            for i, ch in enumerate(frames):
                writer.write(tmp_path / f"f{i}.exr", ch, compression="ZIP")
    finally:
        exr_io.set_threads(0)
    assert [p.name for p in writer.paths] == ["f0.exr", "f1.exr", "f2.exr"]
    for path, ch in zip(writer.paths, frames, strict=True):
        back, _ = exr_io.read_exr(path)
        for name, a in ch.items():
            np.testing.assert_array_equal(back[name], a)
        if oiio is not None:
            buf = oiio.ImageBuf(str(path))
            names = list(buf.spec().channelnames)
            as_float, as_uint = buf.get_pixels(oiio.FLOAT), buf.get_pixels(oiio.UINT)
            for name, a in ch.items():
                got = (as_uint if a.dtype == np.uint32 else as_float)[..., names.index(name)]
                np.testing.assert_array_equal(got, a)


def test_background_writer_raises_the_first_error_and_keeps_the_good_files(tmp_path):
    good = _channels()
    with pytest.raises(ValueError, match="float16, float32 or uint32"):
        with exr_io.ExrWriter() as writer:
            writer.write(tmp_path / "a.exr", good)
            writer.write(tmp_path / "b.exr", {"R": np.zeros((2, 2), np.float64)})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr"]
    with pytest.raises(ValueError, match=">= 0"):
        exr_io.set_threads(-1)


def test_multi_part_file_has_a_compression_per_part_and_its_data_part_exact(tmp_path):
    """A lossy beauty part beside a lossless data part: OpenEXR reads the parts merged, the data
    channels bit for bit; OpenImageIO sees one named subimage per part with the same pixels."""
    channels = _channels(48, 40)
    channels["G"] = channels["R"][::-1].copy()
    parts = {"beauty": ("DWAA", ["R", "G"]), "data": ("RLE", ["N.X", "Z", "id"])}
    exr_io.write_exr(tmp_path / "a.exr", channels, attributes=_attributes(), parts=parts)
    back, header = exr_io.read_exr(tmp_path / "a.exr")
    assert set(back) == set(channels)
    assert header["parts"] == {"beauty": "DWAA", "data": "RLE"} and header["sentence"] == "S0042"
    for name in parts["data"][1]:
        assert back[name].dtype == channels[name].dtype
        assert back[name].tobytes() == channels[name].tobytes(), name
    np.testing.assert_allclose(back["R"].astype(np.float32), channels["R"].astype(np.float32), atol=0.05)
    oiio = pytest.importorskip("OpenImageIO")
    inp = oiio.ImageInput.open(str(tmp_path / "a.exr"))
    assert inp is not None, oiio.geterror()
    try:
        seen = {}
        for index in range(2):
            assert inp.seek_subimage(index, 0)
            spec = inp.spec()
            seen[spec.getattribute("oiio:subimagename")] = (spec.getattribute("compression"),
                                                            sorted(spec.channelnames))
            if index == 1:
                names = list(spec.channelnames)
                z = inp.read_image(index, 0, names.index("Z"), names.index("Z") + 1, "float")
                np.testing.assert_array_equal(np.squeeze(z, -1), channels["Z"])
        assert seen == {"beauty": ("dwaa", ["G", "R"]), "data": ("rle", ["N.X", "Z", "id"])}
    finally:
        inp.close()


@pytest.mark.parametrize(
    ("parts", "match"),
    [
        ({"a": ("RLE", ["R", "N.X", "Z"])}, "every channel once"),                       # id in no part
        ({"a": ("RLE", ["R", "N.X", "Z", "id"]), "b": ("ZIP", ["id"])}, "every channel once"),
        ({"a": ("B44", ["R", "N.X", "Z", "id"])}, "compression"),
    ],
)
def test_bad_parts_are_named(tmp_path, parts, match):
    with pytest.raises(ValueError, match=match):
        exr_io.write_exr(tmp_path / "a.exr", _channels(), parts=parts)
    assert not list(tmp_path.iterdir())
