"""Reading frames fast: bands of scanlines straight into the stack, frames in parallel, and
the same pixels and errors as a whole-image read (issue 17)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from focusd.pipeline import io
from focusd.pipeline import stack as stack_mod
from focusd.pipeline.errors import ImageIOError, StackError
from focusd.pipeline.stack import read_stack


def _whole(path) -> np.ndarray:
    """The file read with one read_image call (what read_image did before reading bands)."""
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    spec = inp.spec()
    dtype = io._read_dtype(spec)
    typedesc = {np.uint8: oiio.UINT8, np.uint16: oiio.UINT16}.get(dtype.type, oiio.FLOAT)
    pixels = np.asarray(inp.read_image(0, 0, 0, spec.nchannels, typedesc), dtype)
    inp.close()
    return pixels[:, :, None] if pixels.ndim == 2 else pixels


def _random(shape, dtype, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if np.dtype(dtype).kind == "f":
        return rng.uniform(0, 2, shape).astype(dtype)
    return rng.integers(0, np.iinfo(dtype).max, shape, endpoint=True).astype(dtype)


@pytest.mark.parametrize(("ext", "dtype", "channels"), [
    (".png", np.uint8, 3), (".png", np.uint16, 3), (".png", np.uint8, 1), (".jpg", np.uint8, 3),
    (".tif", np.uint16, 3), (".tif", np.uint8, 4), (".tif", np.float32, 1),
    (".exr", np.float32, 3),
])
def test_banded_read_equals_a_whole_read(tmp_path, monkeypatch, ext, dtype, channels):
    # bands of 7 rows: many bands, the last one short
    monkeypatch.setattr(io, "READ_CHUNK_BYTES", 7 * 53 * channels * np.dtype(dtype).itemsize)
    path = io.write_image(tmp_path / f"a{ext}", _random((45, 53, channels), dtype))
    pixels, _ = io.read_image(path)
    into = np.full(pixels.shape, 7, pixels.dtype)
    same, _ = io.read_image(path, out=into)
    assert same is into
    np.testing.assert_array_equal(pixels, _whole(path))
    np.testing.assert_array_equal(into, pixels)


def test_tiled_and_offset_images_read_like_before(tmp_path):
    import OpenImageIO as oiio

    tiled = tmp_path / "tiled.tif"
    spec = oiio.ImageSpec(40, 30, 3, oiio.UINT16)
    spec.tile_width = spec.tile_height = 16
    out = oiio.ImageOutput.create(str(tiled))
    assert out.open(str(tiled), spec)
    assert out.write_image(_random((30, 40, 3), np.uint16))
    out.close()
    offset = tmp_path / "offset.exr"  # a data window that does not start at (0, 0)
    spec = oiio.ImageSpec(40, 30, 1, oiio.FLOAT)
    spec.x, spec.y = 5, 7
    out = oiio.ImageOutput.create(str(offset))
    assert out.open(str(offset), spec)
    assert out.write_image(_random((30, 40), np.float32))
    out.close()
    for path in (tiled, offset):
        pixels, _ = io.read_image(path)
        np.testing.assert_array_equal(pixels, _whole(path))
        into = np.zeros_like(pixels)
        io.read_image(path, out=into)
        np.testing.assert_array_equal(into, pixels)


def test_read_into_the_wrong_array_is_an_error(tmp_path):
    path = io.write_image(tmp_path / "a.png", _random((6, 8, 3), np.uint8))
    with pytest.raises(ImageIOError, match=r"a\.png: is \(6, 8, 3\) uint8, expected"):
        io.read_image(path, out=np.zeros((6, 8, 3), np.uint16))
    with pytest.raises(ImageIOError, match="expected"):
        io.read_image(path, out=np.zeros((8, 6, 3), np.uint8))


def _folder(tmp_path, z=9, ext=".png", dtype=np.uint16):
    folder = tmp_path / "s"
    folder.mkdir()
    frames = np.stack([_random((33, 41, 3), dtype, seed=i) for i in range(z)])
    for i, frame in enumerate(frames):
        io.write_image(folder / f"slice_{i:03d}{ext}", frame)
    return folder, frames


@pytest.mark.parametrize("threads", [1, 3])
def test_parallel_read_keeps_the_frame_order(tmp_path, monkeypatch, threads):
    monkeypatch.setattr(stack_mod, "_READ_THREADS", threads)
    monkeypatch.setattr(stack_mod.os, "cpu_count", lambda: 4)
    monkeypatch.setattr(io, "READ_CHUNK_BYTES", 1000)
    folder, frames = _folder(tmp_path)
    seen = []
    stack = read_stack(folder, progress=lambda done, total: seen.append((done, total)))
    np.testing.assert_array_equal(stack.frames, frames)
    assert [f.file for f in stack.info] == [f"slice_{i:03d}.png" for i in range(len(frames))]
    assert seen == [(k, len(frames)) for k in range(1, len(frames) + 1)]


@pytest.mark.parametrize("ext", [".png", ".tif"])
def test_a_truncated_frame_names_its_file(tmp_path, monkeypatch, ext):
    monkeypatch.setattr(stack_mod.os, "cpu_count", lambda: 4)
    folder, _ = _folder(tmp_path, ext=ext)
    bad = folder / f"slice_004{ext}"
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) * 2 // 3])  # the header is fine, the pixels are cut off
    with pytest.raises(StackError, match=rf"frame 4 \(slice_004\{ext}\) is unreadable"):
        read_stack(folder)


def test_the_first_bad_frame_in_order_is_reported(tmp_path, monkeypatch):
    monkeypatch.setattr(stack_mod.os, "cpu_count", lambda: 4)
    folder, _ = _folder(tmp_path)
    doc = {"version": 1, "camera": {}, "frames": [
        {"file": f"slice_{i:03d}.png", "lens_position_dpt": float(i)} for i in range(9)]}
    (folder / "stack.json").write_text(json.dumps(doc))
    for i in (6, 2):
        (folder / f"slice_{i:03d}.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    with pytest.raises(StackError, match=r"frame 2 \(slice_002\.png\) is unreadable"):
        read_stack(folder)


# ---- writing a band of rows at a time ---------------------------------------------------


@pytest.mark.parametrize(("ext", "dtype"), [(".tif", np.uint16), (".png", np.uint8),
                                            (".jpg", np.uint8), (".exr", np.float32)])
def test_row_bands_write_the_same_file_as_an_array(tmp_path, ext, dtype):
    pixels = _random((45, 53, 3), dtype, seed=4)
    calls = []

    def band(y0, y1):
        calls.append((y0, y1))
        return pixels[y0:y1]

    io.write_image(tmp_path / f"whole{ext}", pixels, metadata={"kind": "test"})
    io.write_image(tmp_path / f"bands{ext}", io.RowBands(pixels.shape, np.dtype(dtype), band, 8),
                   metadata={"kind": "test"})
    whole, meta_whole = io.read_image(tmp_path / f"whole{ext}")
    bands, meta_bands = io.read_image(tmp_path / f"bands{ext}")
    np.testing.assert_array_equal(bands, whole)
    assert meta_bands == meta_whole
    assert calls == [(y, min(45, y + 8)) for y in range(0, 45, 8)]


def test_a_failing_band_leaves_no_file(tmp_path):
    pixels = _random((40, 30, 3), np.float32)

    def band(y0, y1):
        rows = pixels[y0:y1].copy()
        if y0 >= 20:
            rows[0, 0, 0] = np.nan
        return rows

    target = tmp_path / "a.exr"
    with pytest.raises(ImageIOError, match="NaN"):
        io.write_image(target, io.RowBands(pixels.shape, np.dtype(np.float32), band, 10))

    def broken(y0, y1):
        if y0 >= 20:
            raise RuntimeError("the encoder's input failed")
        return pixels[y0:y1]

    with pytest.raises(RuntimeError, match="input failed"):
        io.write_image(target, io.RowBands(pixels.shape, np.dtype(np.float32), broken, 10))
    with pytest.raises(ImageIOError, match=r"band 0:10 is \(10, 30, 1\)"):
        io.write_image(target, io.RowBands(pixels.shape, np.dtype(np.float32),
                                           lambda y0, y1: pixels[y0:y1, :, :1], 10))
    assert list(tmp_path.iterdir()) == []  # nothing under the name, no temporary left
    with pytest.raises(ImageIOError, match="stores uint8 or uint16"):
        io.write_image(tmp_path / "a.png", io.RowBands(pixels.shape, np.dtype(np.float32),
                                                       band, 10))


def test_composite_and_depth_writers_match_the_whole_image_encoding(tmp_path):
    from focusd.daemon.output_images import encode_for, write_composite, write_depth

    image = _random((37, 29, 3), np.float32) * np.float32(140)  # frames' scale 255, some above
    depth = _random((37, 29), np.float32)
    depth[3, 4] = np.nan
    for ext, fmt in ((".tif", "tiff"), (".png", "png"), (".exr", "exr"), (".jpg", "jpeg")):
        for scale in (255.0, 65535.0):  # 8-bit frames; 16-bit ones (a 16-bit PNG)
            path = write_composite(tmp_path / f"c{scale:.0f}{ext}", image * (scale / 255),
                                   color="srgb", scale=scale, metadata={})
            written, _ = io.read_image(path)
            encoded = encode_for(fmt, image * (scale / 255), "srgb", scale)
            assert written.dtype == encoded.dtype
            if fmt != "jpeg":  # (lossy)
                np.testing.assert_array_equal(written, encoded)
    write_depth(tmp_path / "d.exr", depth, units="dpt", metadata={})
    written, meta = io.read_image(tmp_path / "d.exr")
    np.testing.assert_array_equal(written[..., 0], np.nan_to_num(depth, nan=0.0))
    assert meta["kind"] == "depth" and meta["units"] == "dpt"
