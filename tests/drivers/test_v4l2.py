"""V4L2 driver against the emulated UVC webcam (uvcvideo + linuxpy behaviour, simulated clock).

The emulator (focusd.drivers.sim.v4l2_emu) is handed to the real linuxpy device layer as its
``api``, so LinuxpyV4L2Device and V4L2Camera run unchanged. The last tests check the parts of
linuxpy's own classes that the layer relies on, without a device.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from focusd.daemon.sweep import SweepOptions, plan_sweep, run_sweep
from focusd.drivers import open_camera
from focusd.drivers.base import FocusRange
from focusd.drivers.errors import DriverError, DriverTimeout, FocusRangeError, SweepAborted
from focusd.drivers.sim.v4l2_emu import UVCEmulator, default_lens_dpt
from focusd.drivers.v4l2 import (
    CID_AUTO_WHITE_BALANCE,
    CID_EXPOSURE_ABSOLUTE,
    CID_EXPOSURE_AUTO,
    CID_FOCUS_ABSOLUTE,
    CID_FOCUS_AUTO,
    CID_WHITE_BALANCE_TEMPERATURE,
    LinuxpyV4L2Device,
    V4L2Camera,
)

W, H = 40, 24


def emulator(**kw) -> UVCEmulator:
    kw.setdefault("sizes", [(W, H)])
    return UVCEmulator(**kw)


def camera(emu: UVCEmulator, **kw) -> V4L2Camera:
    kw.setdefault("size", (W, H))
    return V4L2Camera(device_layer=LinuxpyV4L2Device(0, api=emu), **kw)


def calibration(maximum: float = 250.0) -> dict:
    units = np.linspace(0, maximum, 11)
    return {"units": units.tolist(), "dpt": [default_lens_dpt(u, maximum) for u in units]}


def fresh_after(emu: UVCEmulator, frame, t_ns: int) -> bool:
    """The frame's exposure began after ``t_ns`` (emulator truth)."""
    return emu.frame(frame.extra["sequence"])["exposure_start_ns"] >= t_ns


# ------------------------------------------------------------------- existing intent
def test_calibrated_sweep_lands_on_the_planned_dioptres():
    emu = emulator()
    with camera(emu, calibration=calibration()).open() as cam:
        assert cam.focus_range == FocusRange(10.0, 0.0)
        plan = plan_sweep(cam.focus_range, near_dpt=8.0, far_dpt=1.0, slices=5)
        stack = run_sweep(cam, plan)
    step_dpt = 10.0 * 1.5 / 250 * 2.5  # the lens curve's steepest slope times half a 5-unit step
    for info, planned in zip(stack.info, plan.positions_dpt, strict=True):
        truth = emu.frame(info.extra["sequence"])
        # The motor really stood at the units the camera held while the frame was exposed...
        assert truth["focus_units"] == info.extra["focus_absolute"]
        # ...the frame records where those units put the lens, not the request...
        assert info.lens_position_dpt == info.extra["focus_absolute_dpt"]
        # ...which they realise to within half a step.
        assert abs(info.lens_position_dpt - planned) <= info.extra["position_tolerance_dpt"]
        assert info.extra["position_tolerance_dpt"] <= step_dpt + 1e-9
        # (the table interpolates the curve linearly between its 11 points: error < 0.05 dpt)
        assert info.extra["focus_absolute_dpt"] == pytest.approx(truth["lens_dpt"], abs=0.05)
    assert not emu.streaming


def test_settling_drops_frames_while_the_motor_moves():
    waited = {}
    for speed in (150.0, 4000.0):
        # The lens starts at 150 units (4.4 dpt): the move to 9 dpt shows in the picture all the
        # way (pixels cannot see a lens creeping where everything is equally blurred).
        emu = emulator(focus=(0, 250, 5, 150), focus_speed_units_per_s=speed)
        cam = camera(emu, calibration=calibration()).open()
        cam.set_lens_position(9.0)
        frames = [cam.capture_frame()]
        while not frames[-1].extra["settled"]:
            frames.append(cam.capture_frame())
        waited[speed] = len(frames)
        assert abs(frames[-1].lens_position_dpt - 9.0) <= frames[-1].extra["position_tolerance_dpt"]
        assert all(f.lens_position_dpt is None for f in frames[:-1])
        # Settled only once the motor had stopped at the held value.
        last = emu.frame(frames[-1].extra["sequence"])
        assert last["focus_units"] == emu.control_value(CID_FOCUS_ABSOLUTE) == \
            frames[-1].extra["focus_absolute"]
        cam.close()
    # 150 -> 235 units at 5 units per frame: 17 frames of motion the fast motor does not need.
    assert waited[150.0] >= waited[4000.0] + 14


def test_raw_units_without_calibration_record_no_dioptres():
    emu = emulator()
    cam = camera(emu).open()
    assert cam.capabilities.position_units == "raw"
    stack = run_sweep(cam, plan_sweep(cam.focus_range, near_dpt=200, far_dpt=40, slices=3))
    assert stack.lens_positions_dpt() is None
    assert [i.extra["focus_absolute"] for i in stack.info] == [40.0, 120.0, 200.0]
    assert "raw focus_absolute" in stack.camera.extra["focus_units"]


def test_calibration_file_and_errors(tmp_path):
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(calibration()))
    cam = camera(emulator(), calibration=str(path)).open()
    assert cam.focus_range.near_dpt == pytest.approx(10.0)
    with pytest.raises(DriverError, match="autofocus off"):
        camera(emulator(refuses=[CID_FOCUS_AUTO])).open()
    with pytest.raises(DriverError, match="not the requested 64x48"):
        camera(emulator(), size=(64, 48)).open()
    with pytest.raises(DriverError, match="no focus_absolute control"):
        camera(emulator(focus=None)).open()
    with pytest.raises(DriverError, match="cannot open"):
        emu = emulator()
        emu.unplugged = True
        camera(emu).open()
    with pytest.raises(ValueError, match="pixel_format"):
        V4L2Camera(pixel_format="RGB3")


def test_never_settling_scene_aborts_the_sweep():
    emu = emulator(render=lambda dpt, size: np.full((size[1], size[0], 3), 100, np.uint8))
    cam = camera(emu, calibration=calibration(), max_settle_frames=10).open()
    frame_ns = emu.frame_ns
    # Mains flicker beating with the frame rate, from now on: the picture never settles.
    emu.scene_light = lambda t: 1.0 + 0.06 * ((t // frame_ns) % 2)
    with pytest.raises(SweepAborted, match="still changing 10 frames"):
        run_sweep(cam, plan_sweep(cam.focus_range, near_dpt=9.0, far_dpt=1.0, slices=2),
                  options=SweepOptions(lock_exposure=False))


def test_registry_opens_v4l2_with_an_injected_layer():
    emu = emulator()
    with open_camera("v4l2", size=(W, H), device_layer=LinuxpyV4L2Device(0, api=emu)) as cam:
        assert cam.capture_frame().pixels.shape == (H, W, 3)


def test_mjpeg_frames_decode():
    emu = emulator()
    with camera(emu, pixel_format="MJPG").open() as cam:
        frame = cam.capture_frame()
    assert frame.pixels.shape == (H, W, 3) and frame.pixels.dtype == np.uint8
    assert float(frame.pixels.std()) > 5.0  # the scene's texture, not a blank decode


# ------------------------------------------------------------------- issue 16 items
def test_auto_exposure_and_white_balance_are_locked_and_stay_locked_across_the_sweep():
    emu = emulator()
    cam = camera(emu).open()
    # Autofocus off, AE to Manual (menu 1), AWB off; then the converged values written back.
    assert emu.control_value(CID_FOCUS_AUTO) == 0
    assert emu.writes(CID_EXPOSURE_AUTO)[-1] == 1
    assert emu.writes(CID_AUTO_WHITE_BALANCE)[-1] == 0
    locked = cam.camera_info()["extra"]["locked"]
    assert locked["converged"]
    assert locked["exposure_time_absolute"] == emu.writes(CID_EXPOSURE_ABSOLUTE)[-1]
    assert abs(locked["exposure_time_absolute"] - emu.ae_target) <= 0.02 * emu.ae_target
    assert abs(locked["white_balance_temperature_k"] - emu.awb_target) <= 0.01 * emu.awb_target
    assert locked["exposure_time_absolute"] == pytest.approx(emu.writes(CID_EXPOSURE_ABSOLUTE)[-1])
    stack = run_sweep(cam, plan_sweep(cam.focus_range, slices=5))
    used = [emu.frame(i.extra["sequence"]) for i in stack.info]
    # The device really exposed every slice alike (AE/AWB hunt while on: they would differ).
    assert len({u["exposure"] for u in used}) == 1
    assert len({u["white_balance_k"] for u in used}) == 1
    assert {i.exposure_us for i in stack.info} == {stack.extra["sweep"]["locked"]["exposure_us"]}
    assert emu.writes(CID_WHITE_BALANCE_TEMPERATURE)[-1] == used[0]["white_balance_k"]
    cam.close()
    # The autos are put back as they were found (aperture priority, AWB on, continuous AF on).
    assert [emu.control_value(c) for c in (CID_EXPOSURE_AUTO, CID_AUTO_WHITE_BALANCE,
                                           CID_FOCUS_AUTO)] == [3, 1, 1]
    # ...and so are manual settings someone made before (`v4l2-ctl -c auto_exposure=1,...`).
    other = emulator()
    other.preset(CID_EXPOSURE_AUTO, 1)
    other.preset(CID_EXPOSURE_ABSOLUTE, 400)
    camera(other).open().close()
    assert (other.control_value(CID_EXPOSURE_AUTO), other.control_value(CID_EXPOSURE_ABSOLUTE)) \
        == (1, 400)


@pytest.mark.parametrize("hw_timestamps", [False, True], ids=["first-packet", "device-clock"])
def test_frames_queued_before_a_move_are_not_used_for_settling_or_positions(hw_timestamps):
    emu = emulator(focus_speed_units_per_s=1000.0, hw_timestamps=hw_timestamps)
    cam = camera(emu, buffer_count=4).open()
    emu.advance(1.0)  # the host is busy elsewhere: all four buffers fill at the old focus
    cam.set_lens_position(200.0)
    moved_at = emu.control_log[-1]["t_ns"]
    frames = [cam.capture_frame()]
    while not frames[-1].extra["settled"]:
        frames.append(cam.capture_frame())
    # Not one frame exposed before the move reaches the caller, nor counts towards settling.
    assert all(fresh_after(emu, f, moved_at) for f in frames)
    assert frames[-1].extra["stale_dropped"] >= 4
    assert emu.frame(frames[-1].extra["sequence"])["focus_units"] == 200.0
    # A whole sweep whose host pauses after each slice (storage, a busy CPU) keeps the same truth.
    stack = run_sweep(cam, plan_sweep(cam.focus_range, near_dpt=250, far_dpt=0, slices=4),
                      on_frame=lambda i, f: emu.advance(0.5))
    for info in stack.info:
        assert emu.frame(info.extra["sequence"])["focus_units"] == info.extra["focus_absolute"]


def test_without_monotonic_stamps_the_queue_is_drained_by_count():
    emu = emulator(timestamp_flags=0)  # e.g. linuxpy's read() I/O: host wall-clock stamps
    cam = camera(emu, buffer_count=3).open()
    emu.advance(1.0)
    cam.set_lens_position(150.0)
    moved_at = emu.control_log[-1]["t_ns"]
    frames = [cam.capture_frame()]
    while not frames[-1].extra["settled"]:
        frames.append(cam.capture_frame())
    assert all(fresh_after(emu, f, moved_at) for f in frames)
    assert frames[-1].extra["timestamp_source"] == "host"
    assert frames[-1].sensor_timestamp_ns is None
    assert "host" in cam.camera_info()["extra"]["timestamps"]


def test_focus_range_and_step_are_read_from_the_device():
    emu = emulator(focus=(0, 250, 5, 0))
    cam = camera(emu).open()
    assert cam.focus_range == FocusRange(250.0, 0.0)  # not a guessed 0..255
    assert cam.camera_info()["extra"]["focus_absolute_range"] == {
        "minimum": 0, "maximum": 250, "step": 5, "default": 0}
    stack = run_sweep(cam, plan_sweep(cam.focus_range, slices=4))  # 0, 83.3, 166.7, 250
    held = [i.extra["focus_absolute"] for i in stack.info]
    assert held == [0.0, 85.0, 165.0, 250.0]  # on the device's step grid
    assert held == [emu.frame(i.extra["sequence"])["focus_units"] for i in stack.info]
    cam.close()
    wide = camera(emulator(focus=(0, 1023, 1, 0))).open()
    assert wide.focus_range == FocusRange(1023.0, 0.0)
    with pytest.raises(DriverError, match="read from the camera when it opens"):
        _ = V4L2Camera().focus_range


def test_clamping_by_the_camera_is_detected():
    # A device that holds less than it advertises: its read-back shows it (auto-update control).
    emu = emulator(focus_hold_limits=(0, 200))
    cam = camera(emu).open()
    cam.set_lens_position(250.0)
    with pytest.raises(FocusRangeError, match=r"asked focus_absolute=250 .*holds 200"):
        for _ in range(60):
            cam.capture_frame()
    # A calibration reaching beyond the device's range is refused at open, naming both.
    with pytest.raises(FocusRangeError, match=r"spans focus_absolute 0\.\.300 .* range is 0\.\.250"):
        camera(emulator(), calibration=calibration(300.0)).open()
    # A camera that reports its motor on the way is not mistaken for one that clamps.
    moving = emulator(focus_reports_motion=True, focus_speed_units_per_s=200.0)
    stack = run_sweep(camera(moving).open(), plan_sweep(FocusRange(250, 0), slices=3))
    assert [i.extra["focus_absolute"] for i in stack.info] == [0.0, 125.0, 250.0]


def test_reads_honour_the_timeout():
    emu = emulator()
    cam = camera(emu).open()
    emu.stalled = True  # the device stops sending (a USB hiccup, a camera that hangs)
    before = emu.monotonic_ns()
    with pytest.raises(DriverTimeout, match=r"no frame within 0\.5 s"):
        cam.capture_frame(timeout_s=0.5)
    assert 0.5e9 <= emu.monotonic_ns() - before < 0.6e9
    emu.stalled = False
    assert cam.capture_frame(timeout_s=0.5).pixels.shape == (H, W, 3)


def test_frames_record_buffer_timestamps_and_sequence_numbers():
    emu = emulator()
    cam = camera(emu, buffer_count=4).open()
    frames = [cam.capture_frame() for _ in range(3)]
    for f in frames:
        truth = emu.frame(f.extra["sequence"])
        # The buffer's stamp (uvcvideo: the first packet's arrival), not the host's time of reading.
        assert f.timestamp_ns == f.sensor_timestamp_ns == truth["timestamp_ns"]
        assert truth["exposure_start_ns"] < f.timestamp_ns < truth["dequeued_ns"]
        assert f.extra["timestamp_source"] == "buffer"
    seqs = [f.extra["sequence"] for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + 3))
    # One frame period apart, to the stamp's microsecond.
    assert all(abs(d - emu.frame_ns) < 1000 for d in np.diff([f.timestamp_ns for f in frames]))
    emu.advance(1.0)  # 30 frame periods, 4 buffers: the rest are lost, and the numbers say so
    later = [cam.capture_frame() for _ in range(5)]
    gaps = np.diff([f.extra["sequence"] for f in later])
    assert gaps[:3].tolist() == [1, 1, 1] and gaps[3] > 20  # the 4 queued, then a fresh one
    assert later[-1].extra["frames_lost"] == gaps[3] - 1
    assert "CLOCK_MONOTONIC" in cam.camera_info()["extra"]["timestamps"]


# ------------------------------------------------------------- linuxpy's real API
def test_the_layer_uses_linuxpys_real_api():
    lp = pytest.importorskip("linuxpy.video.device")
    import logging
    from types import SimpleNamespace

    from focusd.drivers import v4l2
    from focusd.drivers.sim import v4l2_emu

    # Control ids and buffer flags are the kernel's.
    assert lp.ControlID.FOCUS_ABSOLUTE == v4l2.CID_FOCUS_ABSOLUTE
    assert lp.ControlID.FOCUS_AUTO == v4l2.CID_FOCUS_AUTO
    assert lp.ControlID.EXPOSURE_AUTO == v4l2.CID_EXPOSURE_AUTO
    assert lp.ControlID.EXPOSURE_ABSOLUTE == v4l2.CID_EXPOSURE_ABSOLUTE
    assert lp.ControlID.AUTO_WHITE_BALANCE == v4l2.CID_AUTO_WHITE_BALANCE
    assert lp.ControlID.WHITE_BALANCE_TEMPERATURE == v4l2.CID_WHITE_BALANCE_TEMPERATURE
    assert lp.BufferFlag.TIMESTAMP_MONOTONIC == v4l2.BUF_FLAG_TIMESTAMP_MONOTONIC
    assert lp.BufferFlag.TIMESTAMP_MASK == v4l2.BUF_FLAG_TIMESTAMP_MASK
    assert lp.BufferFlag.TSTAMP_SRC_SOE == v4l2_emu.BUF_FLAG_TSTAMP_SRC_SOE
    assert lp.raw.ExposureAutoType.MANUAL == v4l2.EXPOSURE_MANUAL
    assert lp.raw.ExposureAutoType.APERTURE_PRIORITY == v4l2.EXPOSURE_APERTURE_PRIORITY
    # Device: constructed closed from a path, opened by open(); VideoCapture's calls.
    dev = lp.Device("/dev/video-focusd-test-none")
    assert dev.closed and dev.controls is None and callable(dev.open) and callable(dev.close)
    for name in ("set_format", "get_format", "open", "close"):
        assert callable(getattr(lp.VideoCapture, name))
    assert lp.Format._fields == v4l2_emu.Format._fields

    # Controls: keyed by id, found by config name; numeric writes clip silently (hence read-back).
    def info(cid, name, ctype, lo, hi, step):
        return lp.raw.v4l2_query_ext_ctrl(id=cid, name=name, type=ctype, minimum=lo, maximum=hi,
                                          step=step, default_value=lo)

    stub = SimpleNamespace(info=SimpleNamespace(controls=[
        lp.raw.v4l2_query_ext_ctrl(id=lp.ControlClass.CAMERA | 1, name=b"Camera Controls",
                                   type=lp.ControlType.CTRL_CLASS),
        info(v4l2.CID_FOCUS_ABSOLUTE, b"Focus, Absolute", lp.ControlType.INTEGER, 0, 250, 5),
        info(v4l2.CID_FOCUS_AUTO, b"Focus, Automatic Continuous", lp.ControlType.BOOLEAN, 0, 1, 1),
    ]))
    controls = lp.Controls(stub)
    focus = controls[v4l2.CID_FOCUS_ABSOLUTE]
    assert (focus.minimum, focus.maximum, focus.step) == (0, 250, 5)
    assert focus.config_name == "focus_absolute" == controls.focus_absolute.config_name
    assert controls["focus_automatic_continuous"].id == v4l2.CID_FOCUS_AUTO
    with pytest.raises(KeyError):
        controls[v4l2.CID_EXPOSURE_AUTO]
    assert focus.clipping and focus._mangle_write(300) == 250
    # The emulator names its controls as linuxpy does.
    emulated = UVCEmulator().Device("/dev/video0")
    emulated.open()
    assert emulated.controls[v4l2.CID_FOCUS_ABSOLUTE].config_name == focus.config_name
    assert emulated.controls["focus_automatic_continuous"].id == v4l2.CID_FOCUS_AUTO

    # Frames: timestamp from the buffer's timeval (s), frame_nb = sequence, flags.
    buff = lp.raw.v4l2_buffer()
    buff.timestamp.secs, buff.timestamp.usecs = 5000, 123456
    buff.sequence = 41
    buff.flags = lp.BufferFlag.TIMESTAMP_MONOTONIC | lp.BufferFlag.TSTAMP_SRC_SOE
    frame = lp.Frame(b"\0" * 8, buff, lp.Format(2, 2, lp.PixelFormat.YUYV, 8, 4))
    assert frame.timestamp == pytest.approx(5000.123456) and frame.frame_nb == 41
    assert int(frame.flags) & v4l2.BUF_FLAG_TIMESTAMP_MASK == v4l2.BUF_FLAG_TIMESTAMP_MONOTONIC
    assert (frame.width, frame.height) == (2, 2)
    assert v4l2._fourcc(frame.format.pixel_format) == "YUYV"
    assert v4l2._fourcc(lp.PixelFormat.MJPEG) == "MJPG"

    # The memory-mapped buffer has a frame_reader whose read(timeout) gives None on timeout.
    fake_dev = SimpleNamespace(log=logging.getLogger("test"), is_blocking=False,
                               io=SimpleNamespace(select=SimpleNamespace(
                                   select=lambda r, w, x, timeout: ([], [], []))))
    mm = lp.MemoryMap(SimpleNamespace(device=fake_dev))
    assert mm.frame_reader.read(timeout=0.01) is None
