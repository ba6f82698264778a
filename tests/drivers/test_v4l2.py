"""V4L2 driver control logic against a fake UVC device layer that models a real focus motor."""

from __future__ import annotations

import json

import numpy as np
import pytest

from focusd.daemon.sweep import plan_sweep, run_sweep
from focusd.drivers import open_camera
from focusd.drivers.base import FocusRange
from focusd.drivers.errors import DriverError, SweepAborted
from focusd.drivers.sim.camera import banded_depth_render
from focusd.drivers.v4l2 import V4L2Camera

W, H = 40, 24


def lens_curve_dpt(units: float) -> float:
    """The fake lens: focus_absolute 0..255 -> 0..10 dpt, non-linear (as VCM curves are)."""
    return 10.0 * (units / 255.0) ** 1.5


class FakeUVC:
    """A UVC webcam: focus_absolute only works with autofocus off, the motor moves
    ``units_per_frame`` per frame, get() echoes the set value, frames are RGB."""

    def __init__(self, units_per_frame=20.0, size=(W, H), allow_manual=True):
        self.units_per_frame = units_per_frame
        self.props = {"autofocus": 1.0, "focus": 0.0, "width": 640, "height": 480}
        self.motor = 0.0
        self.allow_manual = allow_manual
        self.size = size
        self.render = banded_depth_render([2.0, 5.0], size, blur_px_per_dpt=1.5)
        self.log: list[tuple[str, float]] = []
        self.frames_read = 0
        self.true_dpt: list[float] = []

    def open(self):
        pass

    def set(self, prop, value):
        if prop == "autofocus" and not self.allow_manual and value == 0:
            return False
        self.log.append((prop, value))
        if prop == "focus" and self.props["autofocus"]:
            return True  # accepted but ignored while autofocus is on, like real UVC cameras
        self.props[prop] = float(value)
        return True

    def get(self, prop):
        return self.props[prop]

    def read(self):
        if not self.props["autofocus"]:
            target = self.props["focus"]
            step = np.clip(target - self.motor, -self.units_per_frame, self.units_per_frame)
            self.motor += step
        self.frames_read += 1
        dpt = lens_curve_dpt(self.motor)
        self.true_dpt.append(dpt)
        return True, self.render(dpt)

    def release(self):
        self.log.append(("release", 0))


def calibration():
    units = np.linspace(0, 255, 9)
    return {"units": units.tolist(), "dpt": [lens_curve_dpt(u) for u in units]}


def test_calibrated_sweep_lands_on_the_planned_dioptres():
    dev = FakeUVC()
    with V4L2Camera(size=(W, H), calibration=calibration(), device_layer=dev).open() as cam:
        assert ("autofocus", 0) in dev.log
        assert cam.focus_range == FocusRange(10.0, 0.0)
        plan = plan_sweep(cam.focus_range, near_dpt=8.0, far_dpt=1.0, slices=5)
        stack = run_sweep(cam, plan)
    assert stack.lens_positions_dpt() == pytest.approx(plan.positions_dpt)
    # The motor really got there: the truth when each kept frame was read (table error < 0.15 dpt).
    for info in stack.info:
        truth = dev.true_dpt[info.extra["frame_index"] - 1]
        assert abs(truth - info.lens_position_dpt) < 0.15
    assert ("release", 0) in dev.log


def test_settling_drops_frames_while_the_motor_moves():
    slow, fast = FakeUVC(units_per_frame=5.0), FakeUVC(units_per_frame=255.0)
    for dev in (slow, fast):
        cam = V4L2Camera(size=(W, H), calibration=calibration(), device_layer=dev).open()
        cam.set_lens_position(9.0)
        frames = [cam.capture_frame()]
        while not frames[-1].extra["settled"]:
            frames.append(cam.capture_frame())
        dev.waited = len(frames)
        assert frames[-1].lens_position_dpt == 9.0
        assert all(f.lens_position_dpt is None for f in frames[:-1])
        # Settled only after the motor stopped (within one frame of stability detection).
        assert dev.motor == dev.props["focus"] == pytest.approx(calibration_units(9.0), abs=2)
    assert slow.waited > fast.waited + 20


def calibration_units(dpt):
    return 255.0 * (dpt / 10.0) ** (1 / 1.5)


def test_raw_units_without_calibration_record_no_dioptres(tmp_path):
    dev = FakeUVC()
    cam = V4L2Camera(size=(W, H), focus_units_range=(0, 255), device_layer=dev).open()
    assert cam.capabilities.position_units == "raw"
    plan = plan_sweep(cam.focus_range, near_dpt=200, far_dpt=40, slices=3)
    stack = run_sweep(cam, plan)
    assert stack.lens_positions_dpt() is None
    assert [i.extra["focus_absolute"] for i in stack.info] == [40.0, 120.0, 200.0]
    assert "raw focus_absolute" in stack.camera.extra["focus_units"]


def test_calibration_file_and_errors(tmp_path):
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(calibration()))
    cam = V4L2Camera(size=(W, H), calibration=str(path), device_layer=FakeUVC()).open()
    assert cam.focus_range.near_dpt == pytest.approx(10.0)
    with pytest.raises(DriverError, match="autofocus off"):
        V4L2Camera(size=(W, H), device_layer=FakeUVC(allow_manual=False)).open()
    with pytest.raises(DriverError, match="not the requested 64x48"):
        V4L2Camera(size=(64, 48), device_layer=FakeUVC()).open()


def test_never_settling_scene_aborts_the_sweep():
    class Flicker(FakeUVC):  # mains flicker / auto exposure hunting: the picture never settles
        def read(self):
            ok, frame = super().read()
            flicker = 6 * (self.frames_read % 2) if self.frames_read > 2 else 0  # starts after open
            return ok, np.clip(frame.astype(int) + flicker, 0, 255).astype(np.uint8)

    dev = Flicker()
    dev.render = lambda p: np.full((H, W, 3), 100, np.uint8)
    cam = V4L2Camera(size=(W, H), calibration=calibration(), device_layer=dev,
                     max_settle_frames=10).open()
    with pytest.raises(SweepAborted, match="still changing 10 frames"):
        run_sweep(cam, plan_sweep(cam.focus_range, near_dpt=9.0, far_dpt=1.0, slices=2))


def test_registry_opens_v4l2_with_an_injected_layer():
    with open_camera("v4l2", size=(W, H), device_layer=FakeUVC()) as cam:
        assert cam.capture_frame().pixels.shape == (H, W, 3)
