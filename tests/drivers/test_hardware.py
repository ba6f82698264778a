"""Real devices (deselected by default; run with ``pytest -m hardware``).

* picamera2: a Camera Module 3 on camera 0.
* v4l2: a UVC webcam with focus_absolute on /dev/video0 (or FOCUSD_V4L2_DEVICE).
* serial: a grbl or Sangaboard controller on FOCUSD_SERIAL_PORT (protocol FOCUSD_SERIAL_PROTOCOL,
  default grbl), with a units -> dpt table in FOCUSD_SERIAL_CALIBRATION (JSON file).
Point the camera at a textured scene.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from focusd.daemon.sweep import plan_sweep, run_sweep
from focusd.drivers import open_camera, open_focus

pytestmark = pytest.mark.hardware


def _distinct_slices(stack) -> bool:
    # Different focus must give different pictures: the lens really moved.
    a, b = stack.frames[0].astype(np.float32), stack.frames[-1].astype(np.float32)
    return float(np.mean(np.abs(a - b))) > 1.0


def test_picamera2_camera_module_3_sweep():
    pytest.importorskip("picamera2")
    with open_camera("picamera2", size=(1536, 864)) as cam:
        assert 0 < cam.lens_lag_frames <= 4
        plan = plan_sweep(cam.focus_range, near_dpt=8.0, far_dpt=0.0, slices=8,
                          frame_shape=cam.frame_shape)
        stack = run_sweep(cam, plan, timeout_s=2.0)
    assert stack.lens_positions_dpt() == pytest.approx(plan.positions_dpt, abs=0.01)
    assert len({i.exposure_us for i in stack.info}) == 1
    assert _distinct_slices(stack)


def test_v4l2_webcam_sweep_in_raw_units():
    device = os.environ.get("FOCUSD_V4L2_DEVICE", "/dev/video0")
    if not Path(device).exists():
        pytest.skip(f"no {device}")
    with open_camera("v4l2", device=device, size=(640, 480)) as cam:
        stack = run_sweep(cam, plan_sweep(cam.focus_range, slices=4), timeout_s=2.0)
    assert [i.extra["focus_absolute"] for i in stack.info] == sorted(
        i.extra["focus_absolute"] for i in stack.info)
    assert _distinct_slices(stack)


def test_serial_focus_moves_and_reports():
    port = os.environ.get("FOCUSD_SERIAL_PORT")
    cal = os.environ.get("FOCUSD_SERIAL_CALIBRATION")
    if not port or not cal:
        pytest.skip("set FOCUSD_SERIAL_PORT and FOCUSD_SERIAL_CALIBRATION")
    protocol = os.environ.get("FOCUSD_SERIAL_PROTOCOL", "grbl")
    with open_focus("serial", port=port, protocol=protocol,
                    calibration=json.loads(Path(cal).read_text())) as motor:
        rng = motor.focus_range
        for p in (rng.far_dpt, (rng.far_dpt + rng.near_dpt) / 2, rng.far_dpt):
            assert motor.move_to(p) == pytest.approx(p, abs=0.02)
