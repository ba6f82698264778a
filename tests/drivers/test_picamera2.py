"""The picamera2 driver against the emulated libcamera (picamera2's request flow, control latency,
VCM lag, rpi AF). The emulator follows upstream (see focusd.drivers.sim.libcamera_emu); each test
named after an issue-16 item fails on the driver before that item was fixed."""

from __future__ import annotations

import numpy as np
import pytest

from focusd.daemon.sweep import SweepOptions, plan_sweep, run_autofocus_ramp, run_sweep
from focusd.drivers import open_camera
from focusd.drivers.errors import DriverError, DriverTimeout, FocusRangeError
from focusd.drivers.picamera2 import Picamera2Camera
from focusd.drivers.sim.camera import banded_depth_render
from focusd.drivers.sim.libcamera_emu import (
    AE_STATE_CONVERGED,
    AE_STATE_IDLE,
    AF_MODE_AUTO,
    AF_MODE_MANUAL,
    AF_STATE_FOCUSED,
    AF_STATE_IDLE,
    AF_STATE_SCANNING,
    AF_TRIGGER_CANCEL,
    AF_TRIGGER_START,
    EmulatedPicamera2,
    sensor_mode_min_frame_us,
)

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
    cam, emu = driver({"lens_lag_frames": 1}, lens_lag_frames=None)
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
    assert emu.buffers_with_camera == emu.config["buffer_count"]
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
    # The ends are covered: by a scan frame within a quarter spacing, or filled exactly.
    assert positions[0] <= 0.25 and positions[-1] == pytest.approx(10.0)
    af = stack.extra["sweep"]["autofocus"]
    assert af["kept_from_scan"] >= 8 and af["filled"] >= 1


def test_ramp_sweep_on_the_emulated_camera_module_3():
    cam, emu = driver({"lens_lag_frames": 1}, lens_lag_frames=None)
    plan = plan_sweep(cam.focus_range, near_dpt=10.0, far_dpt=0.0, slices=21)
    stack = run_sweep(cam, plan, options=SweepOptions(mode="ramp"))
    truth = {e["metadata"]["SensorTimestamp"]: e["glass_dpt"] for e in emu.frame_log}
    assert [truth[i.timestamp_ns] for i in stack.info] == pytest.approx(stack.lens_positions_dpt())
    assert stack.lens_positions_dpt() == pytest.approx(plan.positions_dpt)  # 0.5 dpt <= 1.5 slew
    # The lag measurement left the lens at 15 dpt: the control's latency (the requests queued
    # ahead of it), 10 frames back to 0, the lag, then ~1 frame per slice.
    latency = cam.capabilities.control_latency_frames
    assert stack.extra["sweep"]["frames_read"] <= latency + 10 + 1 + 21 + 2


# ----------------------------------------------------------------- issue 16: upstream behaviour
def _truth_by_sequence(emu):
    return {e["sequence"]: e["glass_dpt"] for e in emu.frame_log}


def test_a_consumer_slower_than_the_sensor_loses_frames_and_positions_stay_right():
    """picamera2 keeps only the newest completed request: with the application taking 1.6 frame
    periods per capture, frames are dropped, and lag correction by counting captures would pair
    pixels with the position of a frame that was never seen."""
    frame_s = sensor_mode_min_frame_us(SIZE) * 1e-6
    cam, emu = driver({"lens_lag_frames": 1, "app_seconds_per_capture": 1.6 * frame_s},
                      lens_lag_frames=1)
    plan = plan_sweep(cam.focus_range, near_dpt=10.0, far_dpt=0.0, slices=21)
    stack = run_sweep(cam, plan, options=SweepOptions(mode="ramp"))
    assert emu.frames_dropped > 10
    truth = _truth_by_sequence(emu)
    sequences = [i.extra["sequence"] for i in stack.info]
    assert [truth[s] for s in sequences] == pytest.approx(stack.lens_positions_dpt())
    delivered = [e for e in emu.frame_log if e["delivered"]]
    assert len(delivered) < 0.75 * len(emu.frame_log)


def test_a_timed_out_capture_does_not_leave_a_job_that_swallows_a_buffer():
    """A capture_request that times out stays queued in picamera2; without cancel_all_and_flush
    the next completion is handed to it and its buffer is never recycled."""
    cam, emu = driver({"stall": (30, 2.0)}, lens_lag_frames=1, buffer_count=3)
    with pytest.raises(DriverTimeout):
        for _ in range(40):
            cam.capture_frame(timeout_s=0.5)
    for _ in range(20):  # the camera is back
        cam.capture_frame(timeout_s=5.0)
    assert emu.flushes == 1 and emu.requests_leaked == 0
    assert emu.buffers_with_camera == 3


def test_exposure_lock_waits_for_ae_state_converged_not_ae_locked():
    """libcamera 0.5 removed AeLocked: convergence is AeState == Converged; once locked AeState
    is Idle."""
    cam, emu = driver({"ae_start_exposure_us": 1000.0, "ae_target_exposure_us": 7000.0},
                      lens_lag_frames=1)
    seen_before = len(emu.frame_log)
    locked = cam.lock_exposure()
    log = emu.frame_log[seen_before:]
    assert all("AeLocked" not in e["metadata"] for e in log)
    first_converged = next(e for e in log if e["metadata"]["AeState"] == AE_STATE_CONVERGED)
    assert locked["exposure_us"] == first_converged["metadata"]["ExposureTime"]
    lock_asked_at = next(seq for seq, c in emu.control_log if c.get("AeEnable") is False)
    assert lock_asked_at == first_converged["sequence"] + 1  # locked on the first Converged frame
    frames = [cam.capture_frame() for _ in range(cam.capabilities.control_latency_frames + 2)]
    assert frames[-1].extra["AeState"] == AE_STATE_IDLE


def test_the_sweep_runs_at_the_sensor_modes_rate_not_picamera2s_30_fps():
    """create_video_configuration adds FrameDurationLimits 33333 us unless given: the driver
    passes the mode's own limits, then locks the converged duration."""
    cam, emu = driver({"ae_target_exposure_us": 5000.0}, lens_lag_frames=1)
    assert emu.config["controls"]["FrameDurationLimits"] != (33333, 33333)
    plan = plan_sweep(cam.focus_range, near_dpt=4.0, far_dpt=1.0, slices=4)
    run_sweep(cam, plan)
    mode_min = sensor_mode_min_frame_us(SIZE)
    durations = {e["metadata"]["FrameDuration"] for e in emu.frame_log[-4:]}
    assert durations == {mode_min}  # 120 fps on the 1536x864 mode, not 30


def test_a_frame_duration_the_mode_cannot_do_is_refused_not_silently_clamped():
    with pytest.raises(DriverError, match=r"frame_duration_us=5000 .*\(8324\.\."):
        driver(lens_lag_frames=1, frame_duration_us=5000)


def test_libcamera_clamps_controls_and_the_lens_starts_at_the_tuning_default():
    """ControlInfo ranges are not enforced by rejection: Af::setLensPosition clamps to the lens
    map, and IpaBase::start puts the lens at the normal range's default (1.0 dpt)."""
    emu = EmulatedPicamera2(render=textured())
    emu.configure(emu.create_video_configuration({"size": SIZE}))
    assert emu.camera_controls["LensPosition"] == (0.0, 15.0, 1.0)
    emu.start()
    first = emu.capture_request(wait=1.0)
    assert first.get_metadata()["LensPosition"] == 1.0
    first.release()
    emu.set_controls({"LensPosition": 40.0})
    for _ in range(30):
        request = emu.capture_request(wait=1.0)
        md = request.get_metadata()
        request.release()
    assert md["LensPosition"] == 15.0
    with pytest.raises(RuntimeError, match="not advertised"):
        emu.set_controls({"AeLocked": True})


@pytest.mark.parametrize("buffers", [2, 8])
def test_control_latency_grows_with_the_buffers_and_the_sweep_allows_for_it(buffers):
    cam, emu = driver({"lens_lag_frames": 1}, lens_lag_frames=1, buffer_count=buffers)
    cam.set_lens_position(0.0)
    asked_at = emu.control_log[-1][0]
    for _ in range(30):
        cam.capture_frame()
    first_report = next(e["sequence"] for e in emu.frame_log
                        if e["sequence"] >= asked_at and e["commanded_dpt"] < 1.0)
    assert first_report - asked_at >= buffers - 1
    assert first_report - asked_at <= cam.capabilities.control_latency_frames
    plan = plan_sweep(cam.focus_range, near_dpt=15.0, far_dpt=0.0, slices=4)
    stack = run_sweep(cam, plan)
    truth = _truth_by_sequence(emu)
    assert [truth[i.extra["sequence"]] for i in stack.info] == pytest.approx(plan.positions_dpt)


def _af_cycle(emu, cam):
    start = len(emu.frame_log)
    scan = cam.autofocus_scan()
    return scan, emu.frame_log[start:]


def test_triggered_af_on_a_camera_module_3_is_a_phase_detect_jump():
    """With PDAF data (a textured subject) rpi's AF servos the lens onto focus within
    pdaf_frames (20) and never scans: the cycle gives a few frames, all on the way to focus."""
    cam, emu = driver({"render": textured((6.3,)), "pdaf_subject_dpt": 6.3}, lens_lag_frames=1)
    scan, log = _af_cycle(emu, cam)
    assert scan[-1].extra["af_state"] == "focused"
    assert abs(scan[-1].lens_position_dpt - 6.3) < 0.05
    assert len(log) <= 20 + cam.capabilities.control_latency_frames + 4
    positions = {round(e["commanded_dpt"], 1) for e in log}
    assert min(positions) >= 1.0 - 1e-9  # never went below its start: no scan from the far end


def test_without_phase_data_af_falls_back_to_a_contrast_scan_that_stops_past_the_peak():
    """pdaf confidence 0 (low texture): after dropout_frames the coarse scan starts at the range's
    far end, dwells step_frames per 1 dpt step, stops once the contrast falls below 0.75 of its
    peak (not at the range end), then fine steps of 0.25 dpt."""
    cam, emu = driver({"render": textured((6.3,)), "pdaf_subject_dpt": 6.3,
                       "pdaf_confidence": 0.0}, lens_lag_frames=1)
    scan, log = _af_cycle(emu, cam)
    commanded = [e["commanded_dpt"] for e in log]
    assert scan[-1].extra["af_state"] == "focused"
    assert abs(scan[-1].lens_position_dpt - 6.3) < 0.3
    steps = [p for k, p in enumerate(commanded) if k == 0 or p != commanded[k - 1]]
    coarse = [p for p in steps if abs(p - round(p)) < 1e-9]
    assert coarse[:8] == [1.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    assert max(commanded) < 9.0  # stopped past the peak, far short of the range end (15)
    dwell = [commanded.count(p) for p in (2.0, 3.0, 4.0)]
    assert all(d >= 5 for d in dwell)
    assert len(log) > 2 * 20  # much longer than a PDAF jump


def test_af_state_is_idle_after_a_cancel_and_in_manual_mode():
    cam, emu = driver({"render": textured((6.3,))}, lens_lag_frames=1)
    emu.set_controls({"AfMode": AF_MODE_AUTO, "AfTrigger": AF_TRIGGER_START})
    states = [cam.capture_frame().extra["AfState"] for _ in range(12)]
    assert AF_STATE_SCANNING in states
    emu.set_controls({"AfTrigger": AF_TRIGGER_CANCEL})
    states = [cam.capture_frame().extra["AfState"] for _ in range(8)]
    assert states[-1] == AF_STATE_IDLE
    emu.set_controls({"AfMode": AF_MODE_MANUAL})
    states = [cam.capture_frame().extra["AfState"] for _ in range(8)]
    assert states[-1] == AF_STATE_IDLE and AF_STATE_FOCUSED not in states[-3:]


def test_the_ramp_locks_exposure_and_sets_af_range_and_speed_before_the_scan():
    cam, emu = driver({"render": textured((6.3,)), "pdaf_subject_dpt": 6.3}, lens_lag_frames=1)
    stack = run_autofocus_ramp(cam, spacing_dpt=1.0, near_dpt=10.0, far_dpt=0.0)
    controls = [c for _, c in emu.control_log]
    lock = next(i for i, c in enumerate(controls) if c.get("AeEnable") is False)
    trigger = next(i for i, c in enumerate(controls) if c.get("AfTrigger") == AF_TRIGGER_START)
    assert lock < trigger
    assert controls[trigger]["AfRange"] == 2 and controls[trigger]["AfSpeed"] == 0
    assert len({i.exposure_us for i in stack.info}) == 1
    assert stack.extra["sweep"]["locked"]["exposure_us"] == stack.info[0].exposure_us
