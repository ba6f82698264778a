"""``focusd simulate`` writes a readable stack and its ground truth, and refuses bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from focusd.daemon.cli import main
from focusd.drivers.sim.render import render_pinhole
from focusd.drivers.sim.scene import SimOptics, make_scene
from focusd.pipeline.io import read_image
from focusd.pipeline.stack import read_stack

SMALL = ["--size", "64x48", "--samples", "8"]


def test_simulate_writes_stack_and_truth(tmp_path, capsys):
    out = tmp_path / "sim"
    rc = main(["simulate", "layers", "-o", str(out), "--slices", "3", "--seed", "5", "--f-number", "2.8", *SMALL])
    assert rc == 0
    assert "3 slices" in capsys.readouterr().out
    stack = read_stack(out / "stack")
    assert stack.frames.shape == (3, 48, 64, 3) and stack.frames.dtype == np.uint8
    np.testing.assert_allclose(stack.lens_positions_dpt(), [0.0, 1.25, 2.5])
    assert stack.camera.focal_length_mm == 28.0 and stack.camera.f_number == 2.8
    assert stack.camera.pixel_pitch_mm == pytest.approx(22.3 / 64)
    assert stack.nearest_focus_index() == 2
    assert not any("truth" in p.name or p.suffix == ".exr" for p in (out / "stack").iterdir())

    truth = json.loads((out / "truth" / "truth.json").read_text())
    assert truth["scene"] == "layers" and truth["seed"] == 5
    assert truth["reference_index"] == 1 and truth["reference_lens_position_dpt"] == 1.25
    assert truth["optics"]["f_number"] == 2.8
    depth, _ = read_image(out / "truth" / "depth_dpt.exr")
    allinfocus, _ = read_image(out / "truth" / "allinfocus.exr")
    preview, _ = read_image(out / "truth" / "allinfocus.png")
    assert depth.dtype == np.float32 and allinfocus.dtype == np.float32 and preview.dtype == np.uint8
    optics = SimOptics.preset("dslr", width=64, height=48)
    expected_image, expected_depth = render_pinhole(make_scene("layers", seed=5), optics, 1.25)
    np.testing.assert_allclose(depth[..., 0], expected_depth, rtol=1e-6)
    np.testing.assert_allclose(allinfocus, expected_image, rtol=1e-5, atol=1e-6)
    assert preview.shape == (48, 64, 3)


def test_simulate_refuses_to_overwrite_unless_asked(tmp_path, capsys):
    out = tmp_path / "sim"
    args = ["simulate", "occluder", "-o", str(out), "--slices", "2", "--bit-depth", "16", *SMALL]
    assert main(args) == 0
    first = read_stack(out / "stack").frames.copy()
    assert first.dtype == np.uint16
    capsys.readouterr()
    assert main(args) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert main([*args, "--overwrite", "--seed", "1"]) == 0
    second = read_stack(out / "stack").frames
    assert second.shape == first.shape and (second != first).any()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["nonsense"], "occluder, tilted, layers"),
        (["layers", "--size", "64"], "--size"),
        (["layers", "--near-dpt", "0.5", "--far-dpt", "1.0"], "--near-dpt"),
        (["layers", "--slices", "0"], "--slices"),
        (["layers", "--samples", "2"], "--samples"),
        (["layers", "--f-number", "-1"], "--f-number"),
    ],
)
def test_bad_arguments_exit_2_with_a_clear_message(tmp_path, capsys, extra, message):
    scene, *rest = extra
    assert main(["simulate", scene, "-o", str(tmp_path / "x"), *rest]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_picam3_preset_and_custom_range(tmp_path):
    out = tmp_path / "pi"
    assert main(["simulate", "tilted", "-o", str(out), "--camera", "picam3", "--slices", "3",
                 "--near-dpt", "8", "--far-dpt", "2", "--no-noise", *SMALL]) == 0
    stack = read_stack(out / "stack")
    assert stack.camera.focal_length_mm == 4.74 and stack.camera.f_number == 1.8
    np.testing.assert_allclose(stack.lens_positions_dpt(), [2.0, 5.0, 8.0])
    truth = json.loads((out / "truth" / "truth.json").read_text())
    assert truth["camera_preset"] == "picam3" and truth["noise"] is False
