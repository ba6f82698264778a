"""The picamera2 driver against the emulated libcamera (request queue, control delay, VCM lag, AF)."""

from __future__ import annotations

import numpy as np
import pytest

from focusd.daemon.sweep import plan_sweep, run_autofocus_ramp, run_sweep
from focusd.drivers import open_camera
from focusd.drivers.errors import DriverError, DriverTimeout, FocusRangeError
from focusd.drivers.picamera2 import Picamera2Camera
from focusd.drivers.sim.camera import banded_depth_render
from focusd.drivers.sim.libcamera_emu import AF_MODE_AUTO, EmulatedPicamera2

SIZE = (48, 32)


def textured(depths=(4.0,)):
    band = banded_depth_render(list(depths), SIZE, blur_px_per_dpt=1.0)
    return lambda p, size: band(p)


def driver(emu_kw=None, **kw):
    emu_kw = dict(emu_kw or {})
    emu_kw.setdefault("render", textured())
    made = []

    def factory(num):
        made.append(EmulatedPicamera2(num, **emu_kw))
        return made[-1]

    cam = Picamera2Camera(size=SIZE, picamera2_factory=factory, **kw).open()
    return cam, made[0]


@pytest.mark.parametrize("lag", [1, 2])
def test_open_measures_the_lens_lag_from_pixels(lag):
    cam, emu = driver({"lens_lag_frames": lag})
    assert cam.lens_lag_frames == lag
    assert cam.focus_range.near_dpt == 15.0 and cam.focus_range.far_dpt == 0.0
    assert emu.started and emu.config["main"]["format"] == "RGB888"
    cam.close()
    assert emu.closed


def test_sweep_records_positions_in_effect_and_freezes_exposure():
    cam, emu = driver({"lens_lag_frames": 1, "control_delay_frames": 2}, lens_lag_frames=None)
    plan = plan_sweep(cam.focus_range, near_dpt=8.0, far_dpt=1.0, slices=8)
    stack = run_sweep(cam, plan)
    truth = {entry["metadata"]["SensorTimestamp"]: entry["glass_dpt"] for entry in emu.frame_log}
    for info in stack.info:
        assert truth[info.timestamp_ns] == pytest.approx(info.lens_position_dpt)
    assert stack.lens_positions_dpt() == pytest.approx(plan.positions_dpt)
    # Exposure, gain and white balance frozen: every slice identical, AE and AWB off.
    assert len({i.exposure_us for i in stack.info}) == 1
    assert len({i.colour_gains for i in stack.info}) == 1
    locks = [c for _, c in emu.control_log if "AeEnable" in c]
    assert locks and locks[0]["AeEnable"] is False and locks[0]["AwbEnable"] is False
    fd = locks[0]["FrameDurationLimits"]
    assert fd[0] == fd[1]
    # Every request went back to the pool.
    assert len(emu._free) == emu.config["buffer_count"]
    assert stack.camera.model == "imx708"
    assert stack.camera.pixel_pitch_mm == pytest.approx(1.4e-3 * 4608 / SIZE[0])


def test_naive_lag_zero_would_record_the_wrong_positions():
    cam, emu = driver({"lens_lag_frames": 1}, lens_lag_frames=0)
    plan = plan_sweep(cam.focus_range, near_dpt=8.0, far_dpt=1.0, slices=8)
    stack = run_sweep(cam, plan)
    truth = {e["metadata"]["SensorTimestamp"]: e["glass_dpt"] for e in emu.frame_log}
    errors = [abs(truth[i.timestamp_ns] - i.lens_position_dpt) for i in stack.info]
    assert max(errors) == pytest.approx(1.0)


def test_pixels_are_rgb_and_owned_by_the_frame():
    colour = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
    colour[...] = (200, 100, 50)
    cam, emu = driver({"render": lambda p, size: colour}, lens_lag_frames=1, buffer_count=2)
    frames = [cam.capture_frame() for _ in range(20)]  # more frames than buffers: all released
    assert tuple(frames[0].pixels[0, 0]) == (200, 100, 50)
    assert frames[0].pixels.flags.owndata or frames[0].pixels.base is not emu._buffers[0]
    assert not np.shares_memory(frames[0].pixels, emu._buffers[0])


def test_range_and_timeout_errors():
    cam, emu = driver({"stop_after_frames": 3}, lens_lag_frames=1)
    with pytest.raises(FocusRangeError, match="picamera2 camera 0"):
        cam.set_lens_position(16.0)
    for _ in range(3):
        cam.capture_frame()
    with pytest.raises(DriverTimeout, match="no frame within 0.5 s"):
        cam.capture_frame(timeout_s=0.5)


def test_missing_picamera2_names_the_extra_and_system_site_packages():
    with pytest.raises(DriverError, match=r"system-site-packages.*\[pi\]"):
        open_camera("picamera2")


def test_autofocus_scan_and_ramp_cover_the_range():
    cam, emu = driver({"render": textured((6.3,))}, lens_lag_frames=1)
    scan = cam.autofocus_scan()
    assert any(c.get("AfMode") == AF_MODE_AUTO for _, c in emu.control_log)
    assert scan[-1].extra["af_state"] == "focused"
    assert abs(scan[-1].lens_position_dpt - 6.3) < 0.2
    stack = run_autofocus_ramp(cam, spacing_dpt=1.0, near_dpt=10.0, far_dpt=0.0)
    positions = stack.lens_positions_dpt()
    assert np.all(np.diff(positions) > 0) and np.diff(positions).max() <= 1.0 + 1e-9
    assert positions[0] == pytest.approx(0.0) and positions[-1] == pytest.approx(10.0)
    af = stack.extra["sweep"]["autofocus"]
    assert af["kept_from_scan"] >= 8 and af["filled"] >= 1


def test_ramp_sweep_on_the_emulated_camera_module_3():
    cam, emu = driver({"lens_lag_frames": 1, "control_delay_frames": 2}, lens_lag_frames=None)
    plan = plan_sweep(cam.focus_range, near_dpt=10.0, far_dpt=0.0, slices=21)
    stack = run_sweep(cam, plan, mode="ramp")
    truth = {e["metadata"]["SensorTimestamp"]: e["glass_dpt"] for e in emu.frame_log}
    assert [truth[i.timestamp_ns] for i in stack.info] == pytest.approx(stack.lens_positions_dpt())
    assert stack.lens_positions_dpt() == pytest.approx(plan.positions_dpt)  # 0.5 dpt <= 1.5 slew
    # The lag measurement left the lens at 15 dpt: 10 frames back to 0, then ~1 frame per slice.
    assert stack.extra["sweep"]["frames_read"] <= 10 + 2 + 1 + 1 + 21 + 1
