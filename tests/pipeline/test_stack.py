"""The recorded-stack format: round trips, validation errors, atomic writes."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from focusd.pipeline import stack as stack_mod
from focusd.pipeline.errors import MissingOpticsError, StackError
from focusd.pipeline.io import read_image, write_image
from focusd.pipeline.stack import CameraInfo, FocalStack, FrameInfo, read_stack, write_stack


def make_stack(dtype=np.uint8, z=3, h=6, w=8, c=3, seed=0, positions=(2.0, 1.0, 0.0)):
    rng = np.random.default_rng(seed)
    if np.dtype(dtype).kind == "f":
        frames = rng.uniform(0, 4.0, (z, h, w, c)).astype(np.float32)  # above 1: HDR
    else:
        frames = rng.integers(0, np.iinfo(dtype).max, (z, h, w, c), endpoint=True).astype(dtype)
    info = [
        FrameInfo(
            lens_position_dpt=positions[i],
            f_number=4.5,
            exposure_us=10000,
            analogue_gain=1.5,
            timestamp_ns=1000 * i,
            lens_position_requested_dpt=positions[i] + 0.01,
            lens_position_reported_dpt=positions[i] - 0.01,
            sensor_timestamp_ns=5000 + i,
            colour_gains=(1.9, 1.4),
            motor_steps=100 * i,
            extra={"vendor_field": {"x": i}},
        )
        for i in range(z)
    ]
    camera = CameraInfo(
        model="sim", focal_length_mm=28.0, f_number=4.5, pixel_pitch_mm=0.023, extra={"serial": "X1"}
    )
    return FocalStack(frames, info, camera, extra={"scene": "unit-test"})


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_round_trip_preserves_pixels_and_every_field(tmp_path, dtype):
    original = make_stack(dtype)
    write_stack(original, tmp_path / "s")
    back = read_stack(tmp_path / "s")
    assert back.frames.dtype == np.dtype(dtype)
    np.testing.assert_array_equal(back.frames, original.frames)
    assert back.color == ("linear" if np.dtype(dtype).kind == "f" else "srgb")
    assert back.camera.to_json() == {**original.camera.to_json(), "width": 8, "height": 6}
    for a, b in zip(original.info, back.info, strict=True):
        ja, jb = a.to_json(), b.to_json()
        ja.pop("file"), jb.pop("file")
        assert ja == jb
    assert back.extra == {"scene": "unit-test"}
    np.testing.assert_allclose(back.lens_positions_dpt(), [2.0, 1.0, 0.0])
    assert back.nearest_focus_index() == 0


def test_unknown_fields_survive_a_rewrite(tmp_path):
    write_stack(make_stack(), tmp_path / "a")
    doc = json.loads((tmp_path / "a" / "stack.json").read_text())
    doc["future_top"] = [1, 2]
    doc["camera"]["future_cam"] = "yes"
    doc["frames"][1]["future_frame"] = 7.5
    (tmp_path / "a" / "stack.json").write_text(json.dumps(doc))
    write_stack(read_stack(tmp_path / "a"), tmp_path / "b")
    doc2 = json.loads((tmp_path / "b" / "stack.json").read_text())
    assert doc2["future_top"] == [1, 2]
    assert doc2["camera"]["future_cam"] == "yes"
    assert doc2["frames"][1]["future_frame"] == 7.5


def test_partial_flag_round_trips(tmp_path):
    s = make_stack()
    s.partial = True
    write_stack(s, tmp_path / "p")
    assert json.loads((tmp_path / "p" / "stack.json").read_text())["partial"] is True
    assert read_stack(tmp_path / "p").partial


def test_plain_folder_name_order_and_flags(tmp_path):
    rng = np.random.default_rng(1)
    for i in (10, 2, 1):  # natural order: 1, 2, 10
        write_image(tmp_path / f"img_{i}.png", np.full((4, 5, 3), i, np.uint8))
    write_image(tmp_path / "reference_allinfocus.png", rng.integers(0, 255, (4, 5, 3), dtype=np.uint8))
    s = read_stack(tmp_path)
    assert [f.file for f in s.info] == ["img_1.png", "img_2.png", "img_10.png"]
    assert s.frames[:, 0, 0, 0].tolist() == [1, 2, 10]
    assert s.lens_positions_dpt() is None
    assert any("reference_allinfocus.png" in n for n in s.notes)
    with pytest.raises(MissingOpticsError, match="supply lens_positions_dpt") as missing:
        s.require("lens_positions_dpt")
    assert missing.value.parameter == "lens_positions_dpt"
    s2 = read_stack(tmp_path, lens_positions_dpt=[0.5, 0.25, 0], focal_length_mm=5.0, f_number=2.8)
    np.testing.assert_allclose(s2.lens_positions_dpt(), [0.5, 0.25, 0.0])
    assert s2.require("focal_length_mm", "f_number")["f_number"] == 2.8
    with pytest.raises(MissingOpticsError, match="pixel_pitch_mm") as missing:
        s2.require("pixel_pitch_mm")
    assert missing.value.parameters == ("pixel_pitch_mm",) and "--" not in str(missing.value)
    files = [tmp_path / "img_10.png", tmp_path / "img_1.png"]
    assert read_stack(files).frames[:, 0, 0, 0].tolist() == [10, 1]
    assert read_stack(tmp_path, glob="img_1*.png").frames.shape[0] == 2


def _write_raw(folder: Path, doc: dict, frames: dict[str, np.ndarray]):
    folder.mkdir()
    for name, px in frames.items():
        write_image(folder / name, px)
    (folder / "stack.json").write_text(json.dumps(doc))


def _doc(files, positions, version=1):
    return {
        "version": version,
        "camera": {"model": "x"},
        "color": "srgb",
        "frames": [{"file": f, "lens_position_dpt": p} for f, p in zip(files, positions, strict=True)],
    }


px = np.zeros((4, 5, 3), np.uint8)


@pytest.mark.parametrize(
    "doc, frames, message",
    [
        (_doc(["a.png", "b.png"], [1, 2]), {"a.png": px}, r"frame 1 \(b\.png\) is missing"),
        (_doc(["a.png", "b.png"], [1, 2]), {"a.png": px, "b.png": np.zeros((4, 6, 3), np.uint8)}, r"frame 1 \(b\.png\) is 6x4 but frame 0 is 5x4"),
        (_doc(["a.png", "b.png"], [1, 2]), {"a.png": px, "b.png": np.zeros((4, 5, 1), np.uint8)}, r"has 1 channels but frame 0 has 3"),
        (_doc(["a.png", "b.png"], [1, 1]), {"a.png": px, "b.png": px}, r"b\.png repeats the lens position 1\.0 dpt"),
        (_doc(["a.png", "b.png"], [1, "NaN"]), {"a.png": px, "b.png": px}, r"b\.png: lens_position_dpt must be (finite|a number)"),
        (_doc(["a.png", "b.png"], [1, -0.5]), {"a.png": px, "b.png": px}, r"dioptres must be >= 0"),
        (_doc(["a.png", "b.png"], [1, None]), {"a.png": px, "b.png": px}, r"1 of 2 frames have no lens_position_dpt"),
        (_doc(["a.png"], [1], version=7), {"a.png": px}, r"unknown stack format version 7"),
        (_doc(["../a.png"], [1]), {"a.png": px}, r"must be a file name inside the stack folder"),
        (_doc(["a.png", "b.png"], [1, 2]), {"a.png": px, "b.png": np.zeros((4, 5, 3), np.uint16)}, r"is uint16 but frame 0 is uint8"),
    ],
)
def test_validation_errors_name_the_frame(tmp_path, doc, frames, message):
    _write_raw(tmp_path / "s", doc, frames)
    with pytest.raises(StackError, match=message):
        read_stack(tmp_path / "s")


def test_unreadable_frame_and_bad_json(tmp_path):
    _write_raw(tmp_path / "s", _doc(["a.png", "b.png"], [1, 2]), {"a.png": px})
    (tmp_path / "s" / "b.png").write_bytes(b"not a png at all")
    with pytest.raises(StackError, match=r"frame 1 \(b\.png\) is unreadable"):
        read_stack(tmp_path / "s")
    (tmp_path / "s" / "stack.json").write_text("{broken")
    with pytest.raises(StackError, match="not valid JSON"):
        read_stack(tmp_path / "s")


def test_nan_in_float_frame_is_an_error(tmp_path):
    # write_image refuses NaN, so forge the EXR through OpenImageIO directly.
    import OpenImageIO as oiio

    s = make_stack(np.float32)
    write_stack(s, tmp_path / "s")
    bad = s.frames[1].copy()
    bad[2, 3, 0] = np.nan
    out = oiio.ImageOutput.create(str(tmp_path / "s" / "frame_001.exr"))
    out.open(str(tmp_path / "s" / "frame_001.exr"), oiio.ImageSpec(8, 6, 3, oiio.FLOAT))
    out.write_image(bad)
    out.close()
    with pytest.raises(StackError, match=r"frame 1 \(frame_001\.exr\) contains NaN"):
        read_stack(tmp_path / "s")


def test_memory_limit_is_checked_before_reading(tmp_path):
    write_stack(make_stack(), tmp_path / "s")
    with pytest.raises(StackError, match="needs 0.00 GiB in RAM but the memory limit"):
        read_stack(tmp_path / "s", memory_limit_bytes=10)


def test_lens_position_count_must_match(tmp_path):
    write_stack(make_stack(), tmp_path / "s")
    with pytest.raises(StackError, match="2 lens positions given .* for 3 frames") as wrong:
        read_stack(tmp_path / "s", lens_positions_dpt=[1, 2])
    assert wrong.value.parameter == "lens_positions_dpt"


def test_focus_aperture_block_allows_repeated_positions_at_other_f_numbers():
    frames = np.zeros((2, 2, 2, 1), np.uint8)
    info = [FrameInfo(lens_position_dpt=1.0, f_number=4.5), FrameInfo(lens_position_dpt=1.0, f_number=8)]
    stack = FocalStack(frames, info)
    assert len(stack) == 2
    np.testing.assert_array_equal(stack.lens_positions_dpt(), [1.0, 1.0])
    assert [f.f_number for f in stack.info] == [4.5, 8]
    # the same position twice at one f-number is still refused
    with pytest.raises(StackError, match="position"):
        FocalStack(frames, [FrameInfo(lens_position_dpt=1.0, f_number=4.5)] * 2)


def test_crash_mid_write_leaves_no_stack(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = stack_mod.write_image

    def failing(path, pixels, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, pixels, **kw)

    monkeypatch.setattr(stack_mod, "write_image", failing)
    with pytest.raises(OSError, match="No space"):
        write_stack(make_stack(), tmp_path / "s")
    assert not (tmp_path / "s").exists()
    assert list(tmp_path.iterdir()) == []  # the temporary sibling is cleaned up


def test_killed_writer_leaves_no_stack_and_old_stack_intact(tmp_path):
    write_stack(make_stack(seed=1), tmp_path / "s")
    before = read_stack(tmp_path / "s").frames.copy()
    code = f"""
import os, numpy as np
from focusd.pipeline import stack as m
real = m.write_image
n = [0]
def dying(path, pixels, **kw):
    n[0] += 1
    if n[0] == 2:
        os._exit(9)  # like SIGKILL: no cleanup runs
    return real(path, pixels, **kw)
m.write_image = dying
import importlib.util, sys
spec = importlib.util.spec_from_file_location("t", {str(Path(__file__))!r})
t = importlib.util.module_from_spec(spec); spec.loader.exec_module(t)
m.write_stack(t.make_stack(seed=2), {str(tmp_path / 's')!r}, overwrite=True)
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 9, result.stderr
    np.testing.assert_array_equal(read_stack(tmp_path / "s").frames, before)
    # a new, never-completed stack does not appear either
    result = subprocess.run(
        [sys.executable, "-c", code.replace(str(tmp_path / "s"), str(tmp_path / "new"))],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 9
    assert not (tmp_path / "new").exists()


def test_overwrite_protection(tmp_path):
    write_stack(make_stack(), tmp_path / "s")
    with pytest.raises(StackError, match="already exists"):
        write_stack(make_stack(), tmp_path / "s")
    write_stack(make_stack(seed=5), tmp_path / "s", overwrite=True)
    np.testing.assert_array_equal(read_stack(tmp_path / "s").frames, make_stack(seed=5).frames)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]


def test_constructor_checks():
    with pytest.raises(StackError, match="uint8, uint16 or float32"):
        FocalStack(np.zeros((1, 2, 2, 1), np.int32), [FrameInfo()])
    with pytest.raises(StackError, match="2 FrameInfo entries for 1 frames"):
        FocalStack(np.zeros((1, 2, 2, 1), np.uint8), [FrameInfo(), FrameInfo()])
    with pytest.raises(StackError, match="float frames must be linear"):
        FocalStack(np.zeros((1, 2, 2, 1), np.float32), [FrameInfo()], color="srgb")


def test_io_metadata_round_trip_in_every_format(tmp_path):
    meta = {"units": "dioptres", "lens_positions_dpt": [0.0, 1.5], "version": "0.1"}
    for ext, dtype in ((".png", np.uint16), (".tif", np.uint16), (".jpg", np.uint8), (".exr", np.float32)):
        arr = np.ones((3, 4, 3), dtype)
        write_image(tmp_path / f"x{ext}", arr, metadata=meta)
        back, m = read_image(tmp_path / f"x{ext}")
        assert back.dtype == np.dtype(dtype) and back.shape == (3, 4, 3)
        assert m["units"] == "dioptres" and m["lens_positions_dpt"] == [0.0, 1.5]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left


def test_written_files_get_umask_permissions_not_private_temp_ones(tmp_path):
    old = os.umask(0o022)
    try:
        write_image(tmp_path / "a.png", np.zeros((2, 2, 3), np.uint8))
        write_stack(make_stack(), tmp_path / "s")
    finally:
        os.umask(old)
    assert (tmp_path / "a.png").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "s" / "stack.json").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "s" / "frame_000.png").stat().st_mode & 0o777 == 0o644


def test_tiff_outputs_are_lzw_compressed_and_lossless(tmp_path):
    """Issue 17: LZW rather than OpenImageIO's default deflate (4x faster to write a 12 MP
    16-bit composite), still lossless."""
    import OpenImageIO as oiio

    from focusd.pipeline.io import read_image, write_image

    pixels = np.random.default_rng(3).integers(0, 65535, (64, 96, 3), dtype=np.uint16)
    path = write_image(tmp_path / "out.tif", pixels)
    inp = oiio.ImageInput.open(str(path))
    assert inp.spec().getattribute("compression") == "lzw"
    inp.close()
    assert np.array_equal(read_image(path)[0], pixels)
