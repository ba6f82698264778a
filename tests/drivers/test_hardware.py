"""Real devices (deselected by default; run with ``pytest -m hardware``).

* picamera2: a Camera Module 3 on camera 0.
* v4l2: a UVC webcam with focus_absolute on /dev/video0 (or FOCUSD_V4L2_DEVICE; frame size
  FOCUSD_V4L2_SIZE, default 640x480; FOCUSD_V4L2_FORMAT YUYV or MJPG); needs linuxpy. It prints
  what it found (control ranges, locked exposure, per-slice positions and timestamps).
* serial: a grbl or Sangaboard controller on FOCUSD_SERIAL_PORT (protocol FOCUSD_SERIAL_PROTOCOL,
  default grbl), with a units -> dpt table in FOCUSD_SERIAL_CALIBRATION (JSON file).
Point the camera at a textured scene.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

from focusd.daemon.sweep import SweepOptions, plan_sweep, run_sweep
from focusd.drivers import open_camera, open_focus

pytestmark = pytest.mark.hardware


def _distinct_slices(stack) -> bool:
    # Different focus must give different pictures: the lens really moved.
    a, b = stack.frames[0].astype(np.float32), stack.frames[-1].astype(np.float32)
    return float(np.mean(np.abs(a - b))) > 1.0


def test_picamera2_camera_module_3_sweep(capsys):
    """A Camera Module 3: the lag measured from pixels, the sweep at the mode's own frame rate
    (not picamera2's 30 fps video default), positions keyed by the sensor's sequence numbers,
    exposure frozen, and one autofocus cycle with what it kept."""
    pytest.importorskip("picamera2")
    from focusd.daemon.sweep import run_autofocus_ramp

    with open_camera("picamera2", size=(1536, 864)) as cam:
        lag = cam.lens_lag_frames
        plan = plan_sweep(cam.focus_range, near_dpt=8.0, far_dpt=0.0, slices=8,
                          frame_shape=cam.frame_shape)
        stack = run_sweep(cam, plan, options=SweepOptions(mode="ramp", timeout_s=2.0))
        ramp = run_autofocus_ramp(cam, spacing_dpt=1.0, near_dpt=8.0, far_dpt=0.0)
    locked = stack.extra["sweep"]["locked"]
    sequences = [i.extra["sequence"] for i in stack.info]
    durations = {i.extra.get("FrameDuration") for i in stack.info}
    af = ramp.extra["sweep"]["autofocus"]
    with capsys.disabled():
        print(f"\n{stack.camera.model}: lens lag {lag} frame(s), range "
              f"{cam.focus_range.far_dpt:g}..{cam.focus_range.near_dpt:g} dpt")
        print(f"locked: {locked}")
        print(f"sweep: {stack.extra['sweep']['frames_read']} frames read for {len(stack)} slices, "
              f"frame durations {sorted(d for d in durations if d)} us")
        for i, info in enumerate(stack.info):
            print(f"slice {i}: sequence {info.extra['sequence']}, in effect "
                  f"{info.lens_position_dpt:.3f} dpt (reported {info.lens_position_reported_dpt}), "
                  f"exposure {info.exposure_us} us, AeState {info.extra.get('AeState')}")
        print(f"AF cycle: {af['scan_frames']} frames, {af['kept_from_scan']} kept as slices, "
              f"{af['filled']} filled; max gap {af['max_gap_dpt']:.2f} dpt")
    assert 0 < lag <= 4
    assert sequences == sorted(sequences) and len(set(sequences)) == len(sequences)
    assert all(d is None or d < 33333 for d in durations), "capped at 30 fps"
    assert len({i.exposure_us for i in stack.info}) == 1
    assert all(abs(p - q) <= 0.26 for p, q in zip(stack.lens_positions_dpt(), plan.positions_dpt,
                                                     strict=False))
    assert _distinct_slices(stack)


def _sharpness(rgb) -> float:
    import cv2

    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float32)
    return float(np.mean(np.abs(cv2.Laplacian(grey, cv2.CV_32F))))


def test_v4l2_webcam_sweep_in_raw_units(capsys):
    pytest.importorskip("linuxpy")
    device = os.environ.get("FOCUSD_V4L2_DEVICE", "/dev/video0")
    if not Path(device).exists():
        pytest.skip(f"no {device}")
    size = tuple(int(v) for v in os.environ.get("FOCUSD_V4L2_SIZE", "640x480").split("x"))
    pixel_format = os.environ.get("FOCUSD_V4L2_FORMAT", "YUYV")
    with open_camera("v4l2", device=device, size=size, pixel_format=pixel_format) as cam:
        found = cam.camera_info()["extra"]
        plan = plan_sweep(cam.focus_range, slices=5)
        began = time.monotonic_ns()
        stack = run_sweep(cam, plan, options=SweepOptions(timeout_s=2.0))
        ended = time.monotonic_ns()
    rng, locked = found["focus_absolute_range"], stack.extra["sweep"]["locked"]
    sharp = [_sharpness(f) for f in stack.frames]
    with capsys.disabled():
        print(f"\n{found.get('card')} on {device}: {size[0]}x{size[1]} {pixel_format}, "
              f"{found['buffer_count']} buffers; timestamps: {found['timestamps']}")
        print(f"focus_absolute: {rng['minimum']}..{rng['maximum']} step {rng['step']} "
              f"(default {rng['default']})")
        print(f"locked at open: {found.get('locked')}")
        print(f"locked for the sweep: {locked}")
        for i, (asked, info) in enumerate(zip(plan.positions_dpt, stack.info, strict=True)):
            print(f"slice {i}: asked {asked:.1f}, camera holds {info.extra['focus_absolute']:g}; "
                  f"buffer {info.extra['sequence']} stamped {(info.timestamp_ns - began) / 1e6:.1f} ms "
                  f"into the sweep ({info.extra['timestamp_source']}); stale frames dropped so far "
                  f"{info.extra['stale_dropped']}, lost {info.extra['frames_lost']}; "
                  f"sharpness {sharp[i]:.2f}")
    held = [i.extra["focus_absolute"] for i in stack.info]
    assert held == sorted(held) and len(set(held)) == len(held), "the camera held the same focus twice"
    for asked, h in zip(plan.positions_dpt, held, strict=True):
        assert abs(h - asked) <= max(rng["step"], 1) / 2 + 1e-9
    stamps = [i.timestamp_ns for i in stack.info]
    assert stamps == sorted(stamps)
    if stack.info[0].extra["timestamp_source"] == "buffer":
        # Buffer stamps in CLOCK_MONOTONIC, each after the sweep began (no frame from before it).
        assert all(began <= t <= ended for t in stamps)
    if "exposure_us" in locked:
        assert len({i.exposure_us for i in stack.info}) == 1
    # The lens really moved: the picture's sharpness changes across the sweep and the ends differ
    # by more than the picture's own noise.
    assert max(sharp) > 1.1 * min(sharp), "sharpness did not change: did the lens move?"
    noise = locked.get("noise_dn", 1.0)
    ends = float(np.mean(np.abs(stack.frames[0].astype(np.float32) - stack.frames[-1])))
    assert ends > max(3 * noise, 1.0)
    assert _distinct_slices(stack)


def test_serial_focus_moves_and_reports(capsys):
    """A grbl rail or a Sangaboard: moves to both ends and the middle and back, each reported
    position within 0.02 dpt, the coils released at the end (Sangaboard)."""
    port = os.environ.get("FOCUSD_SERIAL_PORT")
    cal = os.environ.get("FOCUSD_SERIAL_CALIBRATION")
    if not port or not cal:
        pytest.skip("set FOCUSD_SERIAL_PORT and FOCUSD_SERIAL_CALIBRATION")
    protocol = os.environ.get("FOCUSD_SERIAL_PROTOCOL", "grbl")
    with open_focus("serial", port=port, protocol=protocol,
                    calibration=json.loads(Path(cal).read_text())) as motor:
        rng = motor.focus_range
        moves = []
        for p in (rng.far_dpt, (rng.far_dpt + rng.near_dpt) / 2, rng.near_dpt, rng.far_dpt):
            t0 = time.monotonic()
            reached = motor.move_to(p)
            moves.append((p, reached, motor.position_native, motor.motor_steps,
                          time.monotonic() - t0))
        motor.release()
    with capsys.disabled():
        print(f"\n{protocol} on {port}: range {rng.far_dpt:g}..{rng.near_dpt:g} dpt")
        for asked, reached, native, steps, seconds in moves:
            print(f"asked {asked:.3f} dpt: reached {reached:.4f} dpt, native {native}, steps "
                  f"{steps}, {seconds:.2f} s")
    for asked, reached, *_ in moves:
        assert reached == pytest.approx(asked, abs=0.02)
