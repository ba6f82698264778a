"""The sweep engine: planning rules, lag-corrected capture, presweep, aborts, the AF ramp merge."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.daemon.sweep import (
    LensNotSettledError,
    SweepOptions,
    SweepPlanError,
    max_spacing_dpt,
    merge_autofocus_ramp,
    occupied_depth_range,
    plan_sweep,
    run_sweep,
)
from focusd.drivers.base import FocusRange, Frame
from focusd.drivers.errors import DriverTimeout, FocusRangeError, SweepAborted
from focusd.drivers.sim.camera import SimCamera, SimFaults, SimTiming, banded_depth_render
from focusd.drivers.sim.scene import SimOptics

RANGE = FocusRange(10.0, 0.0)


def flat_render(p: float) -> np.ndarray:
    return np.full((8, 8, 3), int(round(p * 20)), np.uint8)


def sim(**kw) -> SimCamera:
    kw.setdefault("render", flat_render)
    kw.setdefault("size", (8, 8))
    return SimCamera(**kw).open()


# ------------------------------------------------------------------------------ planning
def test_plan_is_evenly_spaced_far_to_near_inside_the_range():
    plan = plan_sweep(RANGE, near_dpt=4.0, far_dpt=0.5, slices=8)
    assert plan.positions_dpt == pytest.approx(np.linspace(0.5, 4.0, 8))
    assert plan.spacing_dpt == pytest.approx(0.5)
    assert plan_sweep(RANGE, near_dpt=2.0, slices=1).positions_dpt == (2.0,)
    assert plan_sweep(RANGE).slices == 16


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"near_dpt": 12.0}, FocusRangeError, "outside the focus range"),
        ({"far_dpt": -1.0}, FocusRangeError, "outside the focus range"),
        ({"near_dpt": 1.0, "far_dpt": 2.0}, SweepPlanError, "swap them"),
        ({"slices": 0}, SweepPlanError, "at least 1"),
        ({"slices": 4, "max_blur_px": 1.0}, SweepPlanError, "not both"),
        ({"max_blur_px": 1.0}, SweepPlanError, "needs optics"),
        ({"near_dpt": 2.0, "far_dpt": 2.0, "slices": 3}, SweepPlanError, "near_dpt > far_dpt"),
    ],
)
def test_plan_rejects_bad_requests_naming_the_parameter(kwargs, error, message):
    with pytest.raises(error, match=message):
        plan_sweep(RANGE, **kwargs)


def test_plan_refuses_more_frames_than_ram_allows():
    with pytest.raises(SweepPlanError, match=r"GiB of RAM.*fewer"):
        plan_sweep(RANGE, slices=32, frame_shape=(2592, 4608, 3), memory_limit_bytes=1 << 30)
    plan = plan_sweep(RANGE, slices=32, frame_shape=(864, 1536, 3), memory_limit_bytes=1 << 30)
    assert plan.nbytes() == 32 * 864 * 1536 * 3


@settings(max_examples=30, deadline=None)
@given(
    max_blur=st.floats(0.5, 8.0),
    f_number=st.floats(1.8, 8.0),
    near=st.floats(1.0, 10.0),
)
def test_blur_spacing_is_tight_no_point_exceeds_the_radius(max_blur, f_number, near):
    optics = SimOptics(4.74, f_number, 6.45 / 640, 640, 480, 0.0, 10.0)
    plan = plan_sweep(RANGE, near_dpt=near, far_dpt=0.0, max_blur_px=max_blur, optics=optics)
    positions = np.array(plan.positions_dpt)
    # Worst point: halfway between neighbours, blurred from the nearer-focus slice (larger S).
    mids = (positions[:-1] + positions[1:]) / 2
    worst = max(abs(optics.blur_radius_px(m, p)) for m, p in zip(mids, positions[1:], strict=True))
    assert worst <= max_blur * (1 + 1e-9)
    # One slice fewer would break the bound at the near end: the plan is not wasteful.
    if plan.slices > 2:
        coarser = np.linspace(0.0, near, plan.slices - 1)
        m = (coarser[-2] + coarser[-1]) / 2
        assert abs(optics.blur_radius_px(m, coarser[-1])) > max_blur


def test_max_spacing_matches_eq1_by_hand():
    optics = SimOptics(28.0, 4.5, 22.3 / 960, 960, 640, 0.0, 2.5)
    a = 28.0 / 9.0
    s = 1.0 / (1 / 28.0 - 2.0 / 1000)
    assert max_spacing_dpt(1.5, optics, 2.0) == pytest.approx(2 * 1.5 * (22.3 / 960) * 1000 / (a * s))


# ----------------------------------------------------------------------------- execution
def test_sweep_records_the_position_the_pixels_were_exposed_at():
    cam = sim(timing=SimTiming(lens_slew_dpt_per_frame=1.5, control_delay_frames=1, lens_lag_frames=1))
    plan = plan_sweep(cam.focus_range, near_dpt=6.0, far_dpt=1.0, slices=6)
    stack = run_sweep(cam, plan)
    assert not stack.partial and stack.frames.shape == (6, 8, 8, 3)
    assert stack.lens_positions_dpt() == pytest.approx(plan.positions_dpt)
    for i, info in enumerate(stack.info):
        truth = cam.history[info.extra["frame_index"]].glass_dpt
        assert truth == pytest.approx(info.lens_position_dpt)
        assert stack.frames[i, 0, 0, 0] == round(truth * 20)
        assert info.lens_position_requested_dpt == pytest.approx(plan.positions_dpt[i])
    assert stack.camera.focal_length_mm == pytest.approx(4.74)
    assert stack.extra["sweep"]["frames_read"] == cam.frames_delivered


def test_without_lag_correction_the_sweep_keeps_frames_exposed_before_arrival():
    cam = sim(timing=SimTiming(lens_slew_dpt_per_frame=1.5, lens_lag_frames=1, lag_correction=False))
    plan = plan_sweep(cam.focus_range, near_dpt=6.0, far_dpt=1.0, slices=6)
    stack = run_sweep(cam, plan)
    truth = np.array([cam.history[i.extra["frame_index"]].glass_dpt for i in stack.info])
    error = np.abs(stack.lens_positions_dpt() - truth)
    assert error.max() == pytest.approx(1.0)  # one full 1.0 dpt step behind


def test_timeout_mid_sweep_keeps_partial_stack_and_releases_camera():
    cam = sim(faults=SimFaults(stop_after_frames=7))
    plan = plan_sweep(cam.focus_range, near_dpt=4.0, far_dpt=0.0, slices=5)
    with pytest.raises(SweepAborted) as info:
        run_sweep(cam, plan, options=SweepOptions(timeout_s=0.1))
    partial = info.value.stack
    assert isinstance(info.value.__cause__, DriverTimeout)
    # Slice 0 at frame 0, slice 1 at frame 3, slice 2 at frame 6 (1 frame control delay + 1 lag).
    assert partial.partial and len(partial) == 3
    assert partial.lens_positions_dpt() == pytest.approx([0.0, 1.0, 2.0])
    assert "3 of 5" in str(info.value)
    assert not cam.is_open


def test_cancel_event_stops_before_the_next_frame():
    cam = sim()
    stop = threading.Event()
    seen = []

    def on_frame(i, frame):
        seen.append((i, frame.lens_position_dpt))
        if i == 2:
            stop.set()

    plan = plan_sweep(cam.focus_range, slices=8)
    with pytest.raises(SweepAborted, match="cancelled after 3 of 8") as info:
        run_sweep(cam, plan, cancel=stop, on_frame=on_frame)
    assert len(info.value.stack) == 3 and [i for i, _ in seen] == [0, 1, 2]
    assert not cam.is_open


def test_lens_that_never_arrives_aborts_with_a_clear_error():
    cam = sim(timing=SimTiming(lens_slew_dpt_per_frame=0.01))
    plan = plan_sweep(cam.focus_range, near_dpt=5.0, far_dpt=0.0, slices=2)
    with pytest.raises(SweepAborted) as info:
        run_sweep(cam, plan, options=SweepOptions(max_settle_frames=20))
    assert isinstance(info.value.__cause__, LensNotSettledError)
    assert "did not reach 5 dpt within 20 frames" in str(info.value)
    assert len(info.value.stack) == 1


def test_presweep_places_fine_slices_only_where_the_scene_is():
    depths = [1.6, 2.4, 3.0]
    cam = sim(render=banded_depth_render(depths, (96, 48), blur_px_per_dpt=2.0), size=(96, 48), timing=SimTiming(lens_slew_dpt_per_frame=None))
    plan = plan_sweep(cam.focus_range, slices=8, presweep=True, presweep_slices=11)
    stack = run_sweep(cam, plan)
    positions = stack.lens_positions_dpt()
    assert len(positions) == 8
    # Coarse slices are 1 dpt apart: the refined range brackets the scene within one step.
    assert 0.0 <= positions[0] <= min(depths) and max(depths) <= positions[-1] <= 4.0
    assert positions[-1] - positions[0] <= 4.0
    assert stack.extra["sweep"]["presweep"]["near_dpt"] == positions[-1]


def test_occupied_depth_range_from_a_coarse_stack():
    render = banded_depth_render([5.0, 6.0], (64, 32), blur_px_per_dpt=2.5)
    positions = np.arange(0.0, 10.5, 1.0)
    frames = np.stack([render(p) for p in positions])
    far, near = occupied_depth_range(frames, positions)
    assert (far, near) == (4.0, 7.0)


# ---------------------------------------------------------------------------- AF ramp
def _frame(p: float) -> Frame:
    return Frame(pixels=np.zeros((2, 2, 3), np.uint8), lens_position_dpt=p)


def test_merge_autofocus_ramp_drops_duplicates_and_fills_gaps():
    scan = [_frame(p) for p in (0.0, 1.0, 2.0, 3.0, 4.0, 2.5, 2.75, 3.0, 3.25, 3.5, 3.1)]
    kept, fills = merge_autofocus_ramp(scan, spacing_dpt=0.5, far_dpt=0.0, near_dpt=6.0)
    kept_positions = [f.lens_position_dpt for f in kept]
    # 3.1 is within 0.125 of the first 3.0; 3.25 of neither kept neighbour.
    assert kept_positions == [0.0, 1.0, 2.0, 2.5, 2.75, 3.0, 3.25, 3.5, 4.0]
    assert fills == pytest.approx([0.5, 1.5, 4.5, 5.0, 5.5, 6.0])
    everything = np.sort(np.array(kept_positions + fills))
    assert np.max(np.diff(everything)) <= 0.5 + 1e-12


@pytest.mark.parametrize(("slew", "max_plan_error"), [(1.5, 0.0), (0.2, 0.2)])
def test_ramp_keeps_one_frame_per_slice_at_the_true_positions(slew, max_plan_error):
    cam = sim(timing=SimTiming(lens_slew_dpt_per_frame=slew, control_delay_frames=2, lens_lag_frames=1))
    plan = plan_sweep(cam.focus_range, slices=32)
    stack = run_sweep(cam, plan, options=SweepOptions(mode="ramp"))
    truth = np.array([cam.history[i.extra["frame_index"]].glass_dpt for i in stack.info])
    positions = stack.lens_positions_dpt()
    assert positions == pytest.approx(truth)  # what the pixels show, always
    assert np.all(np.diff(positions) > 0)
    assert np.abs(positions - np.array(plan.positions_dpt)).max() <= max_plan_error + 1e-9
    if slew >= plan.spacing_dpt:
        # 1 frame per slice plus the control delay and the lag, instead of ~4 per slice settling.
        assert stack.extra["sweep"]["frames_read"] == 32 + 2 + 1
        settle = run_sweep(sim(timing=SimTiming(lens_slew_dpt_per_frame=slew, control_delay_frames=2)), plan)
        assert settle.extra["sweep"]["frames_read"] > 3 * 32


def test_ramp_needs_a_reporting_camera_lens():
    cam = sim()
    with pytest.raises(SweepPlanError, match="ramp"):
        run_sweep(cam, plan_sweep(cam.focus_range, slices=3), focus=object(),
                  options=SweepOptions(mode="ramp"))
    with pytest.raises(SweepPlanError, match="settle' or 'ramp"):
        run_sweep(cam, plan_sweep(cam.focus_range, slices=3), options=SweepOptions(mode="fast"))


# ------------------------------------------------------------------------------ out=
def test_sweep_into_a_preallocated_array_stores_there_without_a_copy():
    cam = sim(timing=SimTiming(lens_slew_dpt_per_frame=1.5, control_delay_frames=1, lens_lag_frames=1))
    plan = plan_sweep(cam.focus_range, near_dpt=6.0, far_dpt=1.0, slices=6)
    out = np.zeros((6, 8, 8, 3), np.uint8)
    stack = run_sweep(cam, plan, out=out)
    assert stack.frames.base is out or np.shares_memory(stack.frames, out)
    assert stack.frames.__array_interface__["data"][0] == out.__array_interface__["data"][0]
    # the same pixels a fresh array gets
    reference = run_sweep(sim(timing=SimTiming(lens_slew_dpt_per_frame=1.5, control_delay_frames=1, lens_lag_frames=1)), plan)
    np.testing.assert_array_equal(out, reference.frames)
    assert [round(truth * 20) for truth in stack.lens_positions_dpt()] == list(out[:, 0, 0, 0])


def test_partial_sweep_into_out_is_its_first_slices():
    cam = sim(faults=SimFaults(stop_after_frames=7))
    plan = plan_sweep(cam.focus_range, near_dpt=4.0, far_dpt=0.0, slices=5)
    out = np.full((5, 8, 8, 3), 255, np.uint8)
    with pytest.raises(SweepAborted) as info:
        run_sweep(cam, plan, out=out, options=SweepOptions(timeout_s=0.1))
    partial = info.value.stack
    assert len(partial) == 3 and np.shares_memory(partial.frames, out)
    assert list(out[:3, 0, 0, 0]) == [0, 20, 40] and (out[3:] == 255).all()  # rest untouched


def test_presweep_narrowed_plan_fills_the_first_slices_of_out():
    depths = [1.6, 2.4, 3.0]
    cam = sim(render=banded_depth_render(depths, (96, 48), blur_px_per_dpt=2.0), size=(96, 48), timing=SimTiming(lens_slew_dpt_per_frame=None))
    plan = plan_sweep(cam.focus_range, max_blur_px=2.0,
                      optics=SimOptics.preset("picam3", width=4608, height=2592),
                      presweep=True, presweep_slices=11)
    out = np.zeros((plan.slices, 48, 96, 3), np.uint8)
    stack = run_sweep(cam, plan, out=out)
    assert len(stack) < plan.slices  # the scene occupies part of the range
    assert stack.frames.__array_interface__["data"][0] == out.__array_interface__["data"][0]


@pytest.mark.parametrize(
    ("out", "message"),
    [
        (np.zeros((5, 8, 8, 3), np.uint8), r"out has shape \(5, 8, 8, 3\) uint8, the plan needs "
                                           r"\(4, 8, 8, 3\) uint8"),
        (np.zeros((4, 8, 8, 3), np.uint16), "uint16"),
        (np.zeros((4, 8, 8), np.uint8), "plan needs"),
        (np.zeros((4, 8, 16, 3), np.uint8)[:, :, ::2], "C-contiguous"),
        ([[0]], "numpy array"),
    ],
)
def test_out_is_checked_before_the_camera_moves(out, message):
    cam = sim()
    plan = plan_sweep(cam.focus_range, slices=4)
    with pytest.raises(SweepPlanError, match=message):
        run_sweep(cam, plan, out=out)
    assert cam.requests == [] and cam.frames_delivered == 0
