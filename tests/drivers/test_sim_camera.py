"""SimCamera: lens slew, control delay, lens lag, frame clock, faults and the AF scan.

Every assertion is on what the camera RECORDED (requests, per-frame truth), never on real time.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.drivers import UnknownDriverError, camera_class, open_camera
from focusd.drivers.base import Capabilities, FocusActuator, FocusRange
from focusd.drivers.errors import DriverError, DriverTimeout, FocusRangeError
from focusd.drivers.sim.camera import SimCamera, SimFaults, SimTiming, banded_depth_render


def flat_render(p: float) -> np.ndarray:
    # Pixel value encodes the glass position, so a frame's pixels say where the lens really was.
    return np.full((8, 8, 3), int(round(p * 20)), np.uint8)


def make(**kw) -> SimCamera:
    kw.setdefault("render", flat_render)
    kw.setdefault("size", (8, 8))
    return SimCamera(**kw).open()


def test_registry_opens_sim_and_lists_valid_names_for_unknown():
    with open_camera("sim", render=flat_render, size=(8, 8)) as cam:
        assert cam.is_open
        assert cam.focus_range == FocusRange(10.0, 0.0)
    assert not cam.is_open
    with pytest.raises(UnknownDriverError) as info:
        camera_class("webcam")
    for name in ("sim", "picamera2", "v4l2", "replay"):
        assert name in str(info.value)


def test_lens_slews_at_limited_speed_after_control_delay_and_pixels_trail_reports():
    cam = make(timing=SimTiming(lens_slew_dpt_per_frame=1.5, control_delay_frames=2, lens_lag_frames=1))
    cam.set_lens_position(5.0)
    frames = [cam.capture_frame() for _ in range(9)]
    commanded = [h.commanded_dpt for h in cam.history]
    glass = [h.glass_dpt for h in cam.history]
    # Request before frame 0 takes effect at frame 2; then 1.5 dpt per frame up to 5.
    assert commanded == pytest.approx([0, 0, 1.5, 3.0, 4.5, 5.0, 5.0, 5.0, 5.0])
    assert glass == pytest.approx([0, 0, 0, 1.5, 3.0, 4.5, 5.0, 5.0, 5.0])
    assert [f.lens_position_reported_dpt for f in frames] == pytest.approx(commanded)
    # Lag-corrected position is what the pixels show.
    assert [f.lens_position_dpt for f in frames] == pytest.approx(glass)
    assert [f.pixels[0, 0, 0] for f in frames] == [round(g * 20) for g in glass]
    assert cam.requests == [(0, 5.0)]


def test_naive_driver_without_lag_correction_records_the_report():
    cam = make(timing=SimTiming(lens_lag_frames=1, lag_correction=False))
    cam.set_lens_position(3.0)
    frames = [cam.capture_frame() for _ in range(5)]
    errors = [abs(f.lens_position_dpt - h.glass_dpt) for f, h in zip(frames, cam.history, strict=True)]
    assert max(errors) == pytest.approx(1.5)
    assert cam.capabilities.lens_lag_frames == 0


@settings(max_examples=40, deadline=None)
@given(
    slew=st.sampled_from([None, 0.3, 1.5, 4.0]),
    delay=st.integers(0, 3),
    lag=st.integers(0, 3),
    script=st.lists(st.tuples(st.integers(0, 3), st.floats(0.0, 10.0)), min_size=1, max_size=6),
)
def test_invariants_corrected_position_is_truth_and_speed_is_bounded(slew, delay, lag, script):
    cam = make(timing=SimTiming(lens_slew_dpt_per_frame=slew, control_delay_frames=delay, lens_lag_frames=lag))
    for frames_before, target in script:
        for _ in range(frames_before):
            frame = cam.capture_frame()
            assert frame.lens_position_dpt == pytest.approx(cam.history[-1].glass_dpt)
        cam.set_lens_position(target)
    for _ in range(12):
        frame = cam.capture_frame()
        assert frame.lens_position_dpt == pytest.approx(cam.history[-1].glass_dpt)
    commanded = np.array([0.0] + [h.commanded_dpt for h in cam.history])
    if slew is not None:
        assert np.max(np.abs(np.diff(commanded))) <= slew + 1e-12
    assert np.all((commanded >= 0) & (commanded <= 10))
    stamps = np.array([h.timestamp_ns for h in cam.history])
    assert np.all(np.diff(stamps) == cam.frame_period_ns)


def test_out_of_range_request_names_device_and_range():
    cam = make(focus_range=(4.0, 0.5))
    with pytest.raises(FocusRangeError, match=r"sim camera.*0\.5\.\.4 dpt"):
        cam.set_lens_position(4.5)
    with pytest.raises(FocusRangeError):
        cam.set_lens_position(float("nan"))
    assert cam.requests == []


def test_closed_camera_refuses_and_close_is_idempotent():
    cam = SimCamera(render=flat_render, size=(8, 8))
    with pytest.raises(DriverError, match="not open"):
        cam.capture_frame()
    cam.open()
    cam.close()
    cam.close()


def test_stop_delivering_frames_raises_timeout_without_sleeping():
    slept = []
    cam = make(sleep=slept.append, faults=SimFaults(stop_after_frames=3))
    for _ in range(3):
        cam.capture_frame()
    with pytest.raises(DriverTimeout, match=r"no frame within 0\.25 s"):
        cam.capture_frame(timeout_s=0.25)
    assert isinstance(DriverTimeout("x"), TimeoutError)
    assert slept == []


def test_stuck_lens_freezes_glass_while_reports_carry_on():
    cam = make(faults=SimFaults(stuck_after_frames=2), timing=SimTiming(lens_slew_dpt_per_frame=1.0))
    cam.set_lens_position(6.0)
    frames = [cam.capture_frame() for _ in range(10)]
    glass = [h.glass_dpt for h in cam.history]
    assert glass[2:] == [glass[1]] * 8
    assert frames[-1].lens_position_reported_dpt == 6.0
    assert {f.pixels[0, 0, 0] for f in frames[2:]} == {round(glass[1] * 20)}


def test_realtime_paces_on_the_injected_clock():
    now = [1_000_000_000]
    slept = []

    def sleep(s):
        slept.append(s)
        now[0] += int(s * 1e9)

    cam = make(clock_ns=lambda: now[0], sleep=sleep, timing=SimTiming(realtime=True, frame_rate_fps=50.0))
    for _ in range(4):
        cam.capture_frame()
    assert slept == pytest.approx([0.02, 0.02, 0.02])


def test_realtime_pacing_restarts_after_an_idle_gap():
    """Frames not read during an idle gap are not owed: the next sweep is paced, not a burst."""
    now = [1_000_000_000]
    slept = []

    def sleep(s):
        slept.append(s)
        now[0] += int(s * 1e9)

    cam = make(clock_ns=lambda: now[0], sleep=sleep, timing=SimTiming(realtime=True, frame_rate_fps=50.0))
    for _ in range(3):
        cam.capture_frame()
    assert slept == pytest.approx([0.02, 0.02]) and cam.realtime_reanchors == 0
    now[0] += 10_000_000_000  # 10 s idle: 500 frame periods
    slept.clear()
    start = now[0]
    for _ in range(5):
        cam.capture_frame()
        now[0] += 5_000_000  # the consumer spends 5 ms on each frame
    # the first frame at once, then one every 20 ms (15 ms sleep + 5 ms work), as before the gap
    assert slept == pytest.approx([0.015] * 4)
    assert cam.realtime_reanchors == 1
    assert (now[0] - start) / 1e9 == pytest.approx(4 * 0.02 + 0.005)
    # a gap shorter than a frame period keeps the clock: the next frame waits for its tick
    slept.clear()
    now[0] += 10_000_000
    cam.capture_frame()
    assert slept == pytest.approx([0.005]) and cam.realtime_reanchors == 1


def test_realtime_consumer_slower_than_the_sensor_is_never_paced():
    now = [0]
    slept = []
    cam = make(clock_ns=lambda: now[0], sleep=lambda s: slept.append(s), timing=SimTiming(realtime=True, frame_rate_fps=50.0))
    for _ in range(6):
        cam.capture_frame()
        now[0] += 50_000_000  # 50 ms per frame, the sensor gives one every 20 ms
    assert slept == []


def test_lens_follows_an_actuator_and_records_motor_steps():
    class Rail(FocusActuator):
        driver_name = "test rail"

        def __init__(self):
            super().__init__()
            self._p, self._steps = 0.0, 0

        @property
        def focus_range(self):
            return FocusRange(3.0, 0.0)

        @property
        def position_dpt(self):
            return self._p

        @property
        def motor_steps(self):
            return self._steps

        def _open(self):
            pass

        def _close(self):
            pass

        def _move_to(self, p, timeout_s):
            self._p, self._steps = p, int(round(p * 400))
            return p

    rail = Rail().open()
    cam = make(lens_follows=rail)
    assert cam.focus_range == FocusRange(3.0, 0.0)
    rail.move_to(2.5)
    frame = cam.capture_frame()
    assert frame.lens_position_dpt == 2.5 and frame.motor_steps == 1000
    assert frame.pixels[0, 0, 0] == 50
    with pytest.raises(DriverError, match="follows a focus actuator"):
        cam.set_lens_position(1.0)
    assert not cam.capabilities.autofocus
    assert isinstance(rail.capabilities, Capabilities) and not rail.capabilities.pixels


def test_autofocus_scan_coarse_then_fine_finds_the_subject():
    subject_dpt = 3.3
    render = banded_depth_render([subject_dpt], (48, 32), blur_px_per_dpt=1.5)
    cam = make(render=render, size=(48, 32))
    frames = cam.autofocus_scan()
    phases = [f.extra.get("af_phase") for f in frames]
    coarse = [f.lens_position_dpt for f in frames if f.extra.get("af_phase") == "coarse"]
    fine = [f.lens_position_dpt for f in frames if f.extra.get("af_phase") == "fine"]
    assert coarse[:5] == pytest.approx([0.0, 1.0, 2.0, 3.0, 4.0])
    assert len(coarse) < 11  # stopped once contrast fell well below its peak
    assert np.allclose(np.diff(fine), 0.25)
    assert min(fine) < subject_dpt < max(fine)
    assert phases.index("fine") > phases.index("coarse")
    final = frames[-1]
    assert final.extra["af_state"] == "focused"
    assert abs(final.lens_position_dpt - subject_dpt) < 0.125
    assert abs(cam.history[-1].glass_dpt - subject_dpt) < 0.125
    # Every frame of the scan carries its lag-corrected position.
    assert [f.lens_position_dpt for f in frames] == pytest.approx(
        [h.glass_dpt for h in cam.history]
    )


@pytest.mark.parametrize("lag", [1, 2])
def test_lens_lag_is_measured_from_the_pixels_of_the_thin_lens_sim(lag):
    from focusd.drivers.base import measure_lens_lag

    cam = SimCamera("layers", size=(320, 180), timing=SimTiming(lens_lag_frames=lag, lag_correction=False)).open()
    assert measure_lens_lag(cam) == lag
    # Fresh sensor noise in every frame, as on a real sensor (same lens position, different pixels).
    a, b = cam.capture_frame().pixels, cam.capture_frame().pixels
    assert 0.3 < np.abs(a.astype(int) - b).mean() < 5


def test_option_groups_take_tables_and_name_a_wrong_field():
    """Issue 18 item 5: the simulated camera's options come in groups (a TOML table each)."""
    cam = SimCamera(render=flat_render, size=(8, 8), timing={"lens_lag_frames": 2},
                    sensor={"seed": 3}, faults=SimFaults(stop_after_frames=5))
    assert cam.capabilities.lens_lag_frames == 2
    with pytest.raises(ValueError, match=r"timing: .*'fps'.*its fields are frame_rate_fps"):
        SimCamera(render=flat_render, size=(8, 8), timing={"fps": 60})
    with pytest.raises(ValueError, match="sensor must be a table of SimSensor fields"):
        SimCamera(render=flat_render, size=(8, 8), sensor=4)
