"""``focusd capture``: a sweep on the simulated camera (real thin-lens renderer) written as a stack."""

from __future__ import annotations

import json

import numpy as np
import pytest

from focusd.daemon.cli import main
from focusd.pipeline.stack import read_stack

# The layers scene: cut-outs at 0.6, 1.0, 1.6 m over a background at 3.5 m.
LAYERS_DPT = (1000 / 600, 1.0, 1000 / 1600, 1000 / 3500)


def test_capture_writes_a_readable_stack_at_the_planned_positions(tmp_path):
    out = tmp_path / "cap"
    rc = main(["capture", "-o", str(out), "--size", "64x48", "--slices", "5",
               "--near-dpt", "2", "--far-dpt", "0.2"])
    assert rc == 0
    stack = read_stack(out / "stack")
    assert stack.frames.shape == (5, 48, 64, 3) and stack.frames.dtype == np.uint8
    assert stack.lens_positions_dpt() == pytest.approx(np.linspace(0.2, 2.0, 5))
    assert stack.camera.focal_length_mm == pytest.approx(4.74)
    assert stack.camera.pixel_pitch_mm == pytest.approx(6.45 / 64)
    assert not stack.partial
    # Slices differ in focus: the pictures are not all the same frame.
    assert np.abs(stack.frames[0].astype(int) - stack.frames[-1]).mean() > 1.0
    doc = json.loads((out / "stack" / "stack.json").read_text())
    assert doc["sweep"]["plan"]["slices"] == 5
    # Refuses to overwrite without --overwrite (exit 1), then replaces with it.
    assert main(["capture", "-o", str(out), "--size", "64x48", "--slices", "3"]) == 1
    assert main(["capture", "-o", str(out), "--size", "64x48", "--slices", "3", "--overwrite"]) == 0
    assert len(read_stack(out / "stack")) == 3


def test_bad_arguments_exit_2_with_the_valid_names(tmp_path, capsys):
    assert main(["capture", "-o", str(tmp_path / "a"), "--scene", "nope"]) == 2
    assert "valid: occluder" in capsys.readouterr().err
    assert main(["capture", "-o", str(tmp_path / "b"), "--size", "big"]) == 2
    assert main(["capture", "-o", str(tmp_path / "c"), "--driver", "replay"]) == 2
    assert not (tmp_path / "a").exists()


def test_out_of_range_focus_is_a_one_line_error(tmp_path, capsys):
    assert main(["capture", "-o", str(tmp_path / "x"), "--size", "32x24", "--near-dpt", "14"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "outside the focus range 0..10 dpt" in err[0]


def test_presweep_narrows_the_fine_slices_to_the_scene_depths(tmp_path):
    out = tmp_path / "pre"
    assert main(["capture", "-o", str(out), "--size", "320x180", "--slices", "6", "--presweep"]) == 0
    positions = read_stack(out / "stack").lens_positions_dpt()
    assert len(positions) == 6
    # Full range is 0..10 dpt; the scene occupies 0.29..1.67 dpt; coarse slices are 10/7 dpt apart.
    assert positions.min() <= min(LAYERS_DPT) and positions.max() >= max(LAYERS_DPT)
    assert positions.max() <= max(LAYERS_DPT) + 2 * 10 / 7


def test_from_autofocus_keeps_scan_frames_and_fills_gaps(tmp_path):
    out = tmp_path / "af"
    rc = main(["capture", "-o", str(out), "--size", "64x48", "--from-autofocus", "--slices", "13",
               "--near-dpt", "3", "--far-dpt", "0"])
    assert rc == 0
    doc = json.loads((out / "stack" / "stack.json").read_text())
    af = doc["sweep"]["autofocus"]
    sources = [f["source"] for f in doc["frames"]]
    assert af["kept_from_scan"] == sources.count("autofocus") > 3
    assert af["filled"] == sources.count("fill")
    positions = np.array([f["lens_position_dpt"] for f in doc["frames"]])
    assert np.all(np.diff(positions) > 0)
    spacing = doc["sweep"]["plan"]["spacing_dpt"]
    assert np.max(np.diff(positions)) <= spacing + 1e-9
    assert positions[0] == pytest.approx(0.0) and positions[-1] == pytest.approx(3.0)


@pytest.mark.parametrize("protocol", ["grbl", "sangaboard"])
def test_focus_port_pairs_a_serial_motor_with_the_sim_camera(tmp_path, protocol):
    out = tmp_path / protocol
    rc = main(["capture", "-o", str(out), "--size", "32x24", "--slices", "4", "--near-dpt", "3",
               "--focus-port", f"simfw://capture-test-{protocol}", "--focus-protocol", protocol])
    assert rc == 0
    doc = json.loads((out / "stack" / "stack.json").read_text())
    positions = [f["lens_position_dpt"] for f in doc["frames"]]
    assert positions == pytest.approx([0.0, 1.0, 2.0, 3.0])
    if protocol == "sangaboard":  # 1000 steps per dioptre on the simulated board
        assert [f["motor_steps"] for f in doc["frames"]] == [0, 1000, 2000, 3000]


def test_capture_with_a_grbl_rail_on_a_pty_that_was_on_before_the_port_opened(tmp_path):
    """Issue 16: `focusd capture --driver sim --focus-port PTY --focus-protocol grbl
    --focus-calibration CAL --slices 6 -o DIR` against a grbl controller (the emulator behind a
    pseudo-terminal) whose banner went out before the port was opened: the driver soft-resets
    it for the banner, homes, and sweeps in machine coordinates."""
    from focusd.drivers.sim.firmware import GrblFirmware, serve_pty

    fw = GrblFirmware(boot_s=0.05, homing_s=0.05)
    path, stop = serve_pty(fw, already_on=True)
    cal = tmp_path / "rail.json"
    cal.write_text(json.dumps({"units": [-21.0, -1.0], "dpt": [0.0, 10.0]}))
    try:
        rc = main(["capture", "--driver", "sim", "--focus-port", path, "--focus-protocol", "grbl",
                   "--focus-calibration", str(cal), "--slices", "6", "--size", "32x24",
                   "--near-dpt", "2", "-o", str(tmp_path / "out")])
    finally:
        stop()
    assert rc == 0
    assert fw.realtime_received[0] == b"\x18" and "$H" in fw.received
    doc = json.loads((tmp_path / "out" / "stack" / "stack.json").read_text())
    assert [f["lens_position_dpt"] for f in doc["frames"]] == pytest.approx(
        [0.0, 0.4, 0.8, 1.2, 1.6, 2.0], abs=1e-3)
    assert any(line.startswith("G53 G1 Z-21.0000") for line in fw.received)


def test_real_focus_port_without_calibration_is_a_usage_error(tmp_path, capsys):
    assert main(["capture", "-o", str(tmp_path / "x"), "--focus-port", "/dev/ttyUSB9"]) == 2
    assert "--focus-calibration" in capsys.readouterr().err


def test_composite_is_written_beside_the_stack(tmp_path):
    from focusd.pipeline.io import read_image

    out = tmp_path / "comp"
    rc = main(["capture", "-o", str(out), "--size", "64x48", "--slices", "4", "--near-dpt", "2",
               "--far-dpt", "0.2", "--composite"])
    assert rc == 0
    image, meta = read_image(out / "allinfocus.png")
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8
    stack = read_stack(out / "stack")
    # The composite is the pipeline's all-in-focus image of the stack written beside it (not a
    # slice, not a mean): recomputed from that stack it agrees to the rounding.
    from focusd.pipeline.process import PreparedStack

    again = PreparedStack(stack).composite(out_dtype="input").image
    assert np.abs(image.astype(int) - again.astype(int)).max() <= 1
    assert not any(np.array_equal(image, f) for f in stack.frames)
    assert main(["capture", "-o", str(out), "--size", "64x48", "--slices", "4", "--composite"]) == 1


def test_config_file_supplies_camera_and_sweep_flags_override(tmp_path, capsys):
    cfg = tmp_path / "focusd.toml"
    cfg.write_text(
        '[camera]\ndriver = "sim"\noptions = { scene = "tilted", size = [32, 24] }\n'
        "[sweep]\nslices = 3\nnear_dpt = 2.0\nfar_dpt = 0.5\n"
    )
    out = tmp_path / "cfg"
    assert main(["capture", "-o", str(out), "--config", str(cfg)]) == 0
    stack = read_stack(out / "stack")
    assert stack.frames.shape[1:3] == (24, 32)
    assert stack.lens_positions_dpt() == pytest.approx([0.5, 1.25, 2.0])
    assert stack.camera.extra["scene"] == "tilted"
    assert main(["capture", "-o", str(out), "--config", str(cfg), "--slices", "4",
                 "--overwrite"]) == 0
    assert len(read_stack(out / "stack")) == 4
    assert main(["capture", "-o", str(tmp_path / "x"), "--config", str(cfg), "--driver", "sim"]) == 2
    assert "--config sets the camera" in capsys.readouterr().err
