"""ReplayCamera: a recorded stack played back through the live capture path, with faults."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from focusd.daemon.cli import main
from focusd.daemon.sweep import SweepOptions, plan_positions, plan_sweep, run_sweep
from focusd.drivers import open_camera
from focusd.drivers.errors import DriverError, SweepAborted
from focusd.pipeline.stack import CameraInfo, FocalStack, FrameInfo, read_stack, write_stack

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "stacks"


def recorded(z=5):
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 255, (z, 12, 16, 3), dtype=np.uint8)
    positions = np.linspace(0.5, 2.5, z)
    info = [FrameInfo(lens_position_dpt=float(p), f_number=2.8, exposure_us=1000.0 + i)
            for i, p in enumerate(positions)]
    cam = CameraInfo(model="recorded", focal_length_mm=8.0, f_number=2.8, pixel_pitch_mm=0.01)
    return FocalStack(frames, info, cam)


def test_sweep_at_recorded_positions_reproduces_the_stack(tmp_path):
    original = recorded()
    write_stack(original, tmp_path / "rec")
    with open_camera("replay", stack=tmp_path / "rec") as cam:
        assert cam.focus_range.near_dpt == 2.5 and cam.focus_range.far_dpt == 0.5
        plan = plan_positions(cam.focus_range, cam.recorded_positions_dpt(),
                              frame_shape=cam.frame_shape)
        stack = run_sweep(cam, plan)
    np.testing.assert_array_equal(stack.frames, original.frames)
    assert stack.lens_positions_dpt() == pytest.approx(original.lens_positions_dpt())
    assert [i.exposure_us for i in stack.info] == [i.exposure_us for i in original.info]
    assert stack.camera.focal_length_mm == 8.0


def test_dropped_frame_is_retried_and_counted():
    cam = open_camera("replay", stack=recorded(), drop_frames={2})
    plan = plan_positions(cam.focus_range, cam.recorded_positions_dpt())
    stack = run_sweep(cam, plan)
    assert len(stack) == 5 and stack.extra["sweep"]["frames_dropped"] == 1
    cam2 = open_camera("replay", stack=recorded(), drop_frames={2, 3})
    with pytest.raises(SweepAborted, match="dropped") as info:
        run_sweep(cam2, plan_positions(cam2.focus_range, cam2.recorded_positions_dpt()))
    assert len(info.value.stack) == 2


def test_stuck_lens_shows_one_slice_while_reporting_requests():
    original = recorded()
    cam = open_camera("replay", stack=original, stuck_after_frames=2)
    stack = run_sweep(cam, plan_positions(cam.focus_range, cam.recorded_positions_dpt()))
    # The reports claim every position, but the pixels froze at the second slice.
    assert stack.lens_positions_dpt() == pytest.approx(original.lens_positions_dpt())
    assert [i for _, i in cam.history] == [0, 1, 1, 1, 1]
    np.testing.assert_array_equal(stack.frames[4], original.frames[1])


def test_plan_between_recorded_positions_fails_clearly():
    cam = open_camera("replay", stack=recorded())
    plan = plan_sweep(cam.focus_range, slices=4)  # 0.5, 1.17, 1.83, 2.5: not recorded
    with pytest.raises(SweepAborted, match="did not reach 1.16"):
        run_sweep(cam, plan, options=SweepOptions(max_settle_frames=3))


def test_cli_replay_round_trip(tmp_path):
    write_stack(recorded(), tmp_path / "rec")
    assert main(["capture", "-o", str(tmp_path / "out"), "--driver", "replay",
                 "--replay-stack", str(tmp_path / "rec"), "--near-dpt", "2.0"]) == 0
    stack = read_stack(tmp_path / "out" / "stack")
    assert stack.lens_positions_dpt() == pytest.approx([0.5, 1.0, 1.5, 2.0])


def test_stack_without_positions_needs_them():
    folder = SHARED / "pcb-aimonen-7"
    if not folder.is_dir():
        pytest.skip(f"shared data not found at {folder}")
    with pytest.raises(DriverError, match="lens_positions_dpt"):
        open_camera("replay", stack=folder)
    positions = [round(0.5 + 0.1 * i, 3) for i in range(7)]
    with open_camera("replay", stack=folder, lens_positions_dpt=positions) as cam:
        assert cam.recorded_positions_dpt() == pytest.approx(positions)
