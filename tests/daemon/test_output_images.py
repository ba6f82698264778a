"""One writer, one metadata schema (issue 18 item 2): every command that writes a composite or a
depth map writes the same keys with the same spellings."""

from __future__ import annotations

import numpy as np
import pytest

from focusd.daemon import output_images
from focusd.daemon.cli import main
from focusd.daemon.worker import ProcessingSpec, process_stack
from focusd.pipeline import io
from focusd.pipeline.stack import write_stack

W, H, Z = 96, 64, 5
COMMON = {"software", "kind", "source", "camera", "lens_positions_dpt", "slices", "partial",
          "settings"}


@pytest.fixture(scope="module")
def stack():
    import focusd.drivers.sim.render as render
    import focusd.drivers.sim.scene as scene

    opt = scene.SimOptics(28.0, 1.4, 22.3 / W, W, H, 0.0, 2.5)
    return render.simulate_stack(scene.make_scene("occluder"), opt, np.linspace(0, 2.5, Z),
                                 seed=1).to_focal_stack()


@pytest.fixture(scope="module")
def recorded(stack, tmp_path_factory):
    return write_stack(stack, tmp_path_factory.mktemp("rec") / "stack")


def test_the_daemon_and_the_command_line_write_one_schema(stack, recorded, tmp_path):
    job = tmp_path / "job"
    job.mkdir()
    process_stack(stack, job,
                  ProcessingSpec(allfocus_formats=("png",), save_stack=False), job_id="j1")
    assert main(["composite", str(recorded), "-o", str(tmp_path / "aif.png"),
                 "--depth-out", str(tmp_path / "depth.exr"), "--quiet"]) == 0
    daemon_aif, daemon_depth = io.read_image(job / "allfocus.png")[1], io.read_image(job / "depth.exr")[1]
    cli_aif, cli_depth = io.read_image(tmp_path / "aif.png")[1], io.read_image(tmp_path / "depth.exr")[1]
    for meta in (daemon_aif, cli_aif):
        assert COMMON <= set(meta) and meta["kind"] == "allfocus" and meta["encoding"] == "srgb"
        assert meta["software"].startswith("focusd ") and meta["slices"] == Z
    for meta in (daemon_depth, cli_depth):
        assert meta["kind"] == "depth" and meta["units"] == "dpt"
        assert meta["software"].startswith("focusd ")
    assert daemon_aif["job"] == "j1"
    assert "focusd_version" not in daemon_aif
    picture = io.read_image(job / "depth.png")[1]
    assert picture["kind"] == "depth-colour" and picture["near"] > picture["far"]


def test_capture_composite_uses_the_schema(tmp_path):
    out = tmp_path / "cap"
    assert main(["capture", "-o", str(out), "--size", "64x48", "--slices", "3",
                 "--composite"]) == 0
    meta = io.read_image(next(out.glob("*.png")))[1]
    assert COMMON <= set(meta) and meta["encoding"] == "srgb"


@pytest.mark.parametrize(("ext", "scale", "dtype", "encoding"),
                         [(".png", 255.0, np.uint8, "srgb"),
                          (".png", 65535.0, np.uint16, "srgb"),
                          (".png", 1.0, np.uint16, "srgb"),
                          (".jpg", 65535.0, np.uint8, "srgb"),
                          (".tif", 255.0, np.uint16, "srgb"),
                          (".exr", 65535.0, np.float32, "linear")])
def test_write_composite_encodes_for_the_extension(tmp_path, ext, scale, dtype, encoding):
    # a PNG keeps the source's precision: 8-bit frames give 8 bits, 16-bit or float frames 16
    image = np.full((8, 12, 3), 0.5 * scale, np.float32)
    path = output_images.write_composite(tmp_path / f"c{ext}", image, color="srgb",
                                         scale=scale, metadata={"kind": "allfocus"})
    pixels, meta = io.read_image(path)
    assert pixels.dtype == dtype and meta["encoding"] == encoding
    if encoding == "linear":  # sRGB 0.5 is linear 0.214
        assert pixels[0, 0, 0] == pytest.approx(0.214, abs=1e-3)
    else:
        top = np.iinfo(dtype).max
        assert abs(int(pixels[0, 0, 0]) - round(0.5 * top)) <= 1


def test_a_16_bit_stack_composites_to_a_16_bit_png(tmp_path):
    frames = (np.random.default_rng(1).random((3, 16, 20, 3)) * 65535).astype(np.uint16)
    out = output_images.write_composite(tmp_path / "aif.png", frames[0], color="srgb",
                                        scale=output_images.value_scale(frames.dtype),
                                        metadata={"kind": "allfocus"})
    pixels = io.read_image(out)[0]
    np.testing.assert_array_equal(pixels[..., :3], frames[0])


def test_depth_units_and_pictures():
    with pytest.raises(ValueError, match="units must be 'dpt' or 'slice_index'"):
        output_images.write_depth("x.exr", np.zeros((2, 2)), units="dioptres", metadata={})
    depth = np.array([[0.0, 1.0, np.nan]])
    turbo = output_images.depth_picture(depth, near=1.0, far=0.0)
    grey = output_images.depth_picture(depth, near=1.0, far=0.0, style="grey")
    assert turbo.shape == (1, 3, 3) and turbo.dtype == np.uint8
    assert turbo[0, 1, 0] > turbo[0, 1, 2]  # near is red
    assert grey[0, 1].tolist() == [0, 0, 0] and grey[0, 0].tolist() == [255, 255, 255]
    assert grey[0, 2].tolist() == [255, 255, 255]  # unknown depth shows as far
