"""UVC webcams with a focus motor (V4L2 ``focus_absolute``), through linuxpy.

What a real UVC webcam needs, and what the driver does about it:

* **Autos off.** At open, and again at every :meth:`~focusd.drivers.base.Camera.lock_exposure` (each
  sweep), auto exposure and auto white balance run until they settle (exposure_time_absolute,
  white_balance_temperature and the mean brightness steady over 4 frames, at most
  ``ae_settle_frames``); then ``auto_exposure`` goes to Manual (menu value 1),
  ``white_balance_automatic`` off, and the converged values are written back as the manual ones.
  Continuous autofocus is switched off at open. The locked values are in
  ``camera_info()["extra"]["locked"]``; at close the three autos are put back as they were found.
* **Focus units from the device.** focus_absolute's minimum, maximum and step are read at open (no
  guessed 0..255). Without a calibration (units -> dioptres) positions are raw units: the focus
  range is the device's, every frame records ``lens_position_dpt=None`` and the units the camera
  holds in ``extra["focus_absolute"]``. Requests are snapped to the device's step grid (as uvcvideo's
  ``uvc_ctrl_clamp`` would), written, and read back; a camera holding a value more than a step away
  from the request raises :class:`~focusd.drivers.errors.FocusRangeError` naming both.
* **No stale frames.** The kernel keeps ``buffer_count`` buffers filling while the host is busy, so
  the frames dequeued just after a control change were exposed before it. uvcvideo stamps each buffer
  with CLOCK_MONOTONIC (``V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC``): by default the time the frame's first
  packet arrived, which is after its first rows were exposed, or with the ``hwtimestamps`` module
  parameter the device's start of exposure. After a change a frame counts only when its stamp is at
  least one exposure time later than the change: its exposure began after the change either way.
  Without a monotonic stamp the driver drops ``buffer_count + 1`` frames instead. Settling is then judged from the pixels of fresh frames: two consecutive frames differ by
  less than the static noise (measured after each lock), ``stable_frames`` times in a row, within
  ``max_settle_frames``.
* **Time.** Reads honour ``timeout_s`` (select on the device; :class:`DriverTimeout` on expiry).
  Frames record the buffer timestamp (ns, CLOCK_MONOTONIC) as ``timestamp_ns`` and
  ``sensor_timestamp_ns`` and the buffer sequence number in ``extra["sequence"]`` (uvcvideo counts
  frames it had no free buffer for too, so a gap means lost frames).

The device layer is injectable (``device_layer=``): :class:`LinuxpyV4L2Device` wraps linuxpy's
``Device``/``VideoCapture`` (or anything with their API: tests pass
:class:`focusd.drivers.sim.v4l2_emu.UVCEmulator`). OpenCV's V4L2 backend is not used for capture:
it exposes no control ranges, steps or menus, no sequence numbers, no clock type with its buffer
timestamp (``CAP_PROP_POS_MSEC``), no per-read timeout, and ignores clamped controls
(``cap_v4l.cpp``: ``icvControl``, ``getProperty``, ``tryIoctl``); OpenCV only converts the pixels.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from focusd.drivers.base import Camera, Capabilities, FocusRange, Frame, TableCalibration
from focusd.drivers.errors import DriverError, DriverTimeout, FocusRangeError

# V4L2 control ids (include/uapi/linux/v4l2-controls.h; linuxpy.video.device.ControlID has them).
# Names as `v4l2-ctl -L` prints them today; older kernels named the same ids focus_auto,
# exposure_auto, exposure_absolute and white_balance_temperature_auto.
CID_FOCUS_ABSOLUTE = 0x009A090A
CID_FOCUS_AUTO = 0x009A090C
CID_EXPOSURE_AUTO = 0x009A0901
CID_EXPOSURE_ABSOLUTE = 0x009A0902  # 100 us units
CID_AUTO_WHITE_BALANCE = 0x0098090C
CID_WHITE_BALANCE_TEMPERATURE = 0x0098091A  # kelvin
CONTROL_NAMES = {
    CID_FOCUS_ABSOLUTE: "focus_absolute",
    CID_FOCUS_AUTO: "focus_automatic_continuous",
    CID_EXPOSURE_AUTO: "auto_exposure",
    CID_EXPOSURE_ABSOLUTE: "exposure_time_absolute",
    CID_AUTO_WHITE_BALANCE: "white_balance_automatic",
    CID_WHITE_BALANCE_TEMPERATURE: "white_balance_temperature",
}
# enum v4l2_exposure_auto_type. UVC cameras usually offer Manual and Aperture Priority only
# (uvcvideo lists the modes the device's GET_RES bitmap allows).
EXPOSURE_AUTO, EXPOSURE_MANUAL, EXPOSURE_SHUTTER_PRIORITY, EXPOSURE_APERTURE_PRIORITY = 0, 1, 2, 3
# struct v4l2_buffer flags (include/uapi/linux/videodev2.h).
BUF_FLAG_TIMESTAMP_MASK = 0xE000
BUF_FLAG_TIMESTAMP_MONOTONIC = 0x2000

PIXEL_FORMATS = ("YUYV", "MJPG")
EXPOSURE_UNIT_NS = 100_000  # exposure_time_absolute counts 100 us
UVC_MAX_VIDEO_BUFFERS = 32  # drivers/media/usb/uvc/uvcvideo.h
# Per-frame deadline while locking exposure (a long manual exposure from a previous user included).
LOCK_FRAME_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class ControlRange:
    """One control as the device advertises it (VIDIOC_QUERY_EXT_CTRL): integer limits and step in
    the control's own units; ``menu`` maps the offered values to names for menu controls."""

    name: str
    minimum: int
    maximum: int
    step: int
    default: int
    menu: dict[int, str] | None = None


@dataclass(frozen=True)
class V4L2Buffer:
    """One dequeued frame: ``pixels`` (H, W, 3) uint8 RGB owned by the caller; ``timestamp_ns`` the
    buffer's stamp; ``monotonic`` True when that stamp is CLOCK_MONOTONIC (comparable with the
    layer's ``now_ns()``); ``sequence`` the driver's frame counter."""

    pixels: np.ndarray
    timestamp_ns: int
    sequence: int
    monotonic: bool


class V4L2DeviceLayer(Protocol):
    """What the driver needs from a V4L2 capture device."""

    buffer_count: int

    def open(self, size: tuple[int, int], pixel_format: str,
             buffer_count: int) -> tuple[int, int, str]:
        """Open, set the format, queue ``buffer_count`` buffers and start streaming; return the
        format the device chose (width, height, fourcc)."""

    def info(self) -> dict[str, str]: ...
    def control(self, cid: int) -> ControlRange | None: ...
    def get(self, cid: int) -> int: ...
    def set(self, cid: int, value: int) -> None: ...

    def read(self, timeout_s: float) -> V4L2Buffer | None:
        """The oldest filled buffer, or None when none arrives within ``timeout_s``."""

    def now_ns(self) -> int:
        """CLOCK_MONOTONIC now (ns): the clock of monotonic buffer stamps."""

    def close(self) -> None: ...


def _linuxpy_api():
    try:
        from linuxpy.video import device as lp
    except ImportError as exc:
        raise DriverError(
            "v4l2 camera: linuxpy is not installed; `pip install linuxpy` (Linux only), or "
            "reinstall focusd on Linux"
        ) from exc
    from types import SimpleNamespace

    return SimpleNamespace(Device=lp.Device, VideoCapture=lp.VideoCapture,
                           monotonic_ns=time.monotonic_ns)


def _fourcc(value: Any) -> str:
    if isinstance(value, str):
        return value
    v = int(value)
    return "".join(chr((v >> (8 * i)) & 0xFF) for i in range(4))


class LinuxpyV4L2Device:
    """The device layer through linuxpy (``linuxpy.video.device``, checked against linuxpy 0.25).

    Uses ``Device(path).open()`` and its ``controls`` (a dict keyed by control id: ``minimum``,
    ``maximum``, ``step``, ``default``, ``value``; menu controls are dicts of offered values),
    ``VideoCapture(device, size=buffer_count)`` with ``set_format``/``get_format``/``open``/``close``,
    and ``capture.buffer.frame_reader.read(timeout)`` (select, then DQBUF, copy, QBUF at once), whose
    frames carry ``data``, ``width``, ``height``, ``timestamp`` (s), ``frame_nb`` and ``flags``.
    ``api`` replaces linuxpy (an object with ``Device``, ``VideoCapture`` and ``monotonic_ns``).
    """

    def __init__(self, device: int | str = 0, *, api: Any = None):
        number = isinstance(device, int) or str(device).isdigit()
        self.path = f"/dev/video{int(device)}" if number else str(device)
        self._api = api
        self._dev = None
        self._capture = None
        self._reader = None
        self._format: tuple[int, int, str] | None = None
        self.buffer_count = 0
        #: MJPEG frames that did not decode (USB errors), skipped.
        self.corrupt_frames = 0

    @property
    def name(self) -> str:
        return f"v4l2 camera {self.path}"

    def open(self, size, pixel_format, buffer_count):
        if self._api is None:
            self._api = _linuxpy_api()
        api = self._api
        try:
            self._dev = api.Device(self.path)
            self._dev.open()
        except OSError as exc:
            self._dev = None
            raise DriverError(
                f"{self.name}: cannot open ({exc.strerror or exc}); check `v4l2-ctl --list-devices` "
                "and that you are in the video group"
            ) from exc
        try:
            self._capture = api.VideoCapture(self._dev, size=int(buffer_count))
            self._capture.set_format(int(size[0]), int(size[1]), pixel_format)
            fmt = self._capture.get_format()
            self._capture.open()
            self._reader = self._capture.buffer.frame_reader
        except OSError as exc:
            self.close()
            raise DriverError(
                f"{self.name}: cannot start streaming {size[0]}x{size[1]} {pixel_format} ({exc}); is "
                "another program using the camera (`fuser {self.path}`)?"
            ) from exc
        self.buffer_count = int(buffer_count)
        self._format = (int(fmt.width), int(fmt.height), _fourcc(fmt.pixel_format))
        return self._format

    def info(self) -> dict[str, str]:
        info = getattr(self._dev, "info", None)
        return {k: str(getattr(info, k, "")) for k in ("card", "driver", "bus_info")}

    def _ctrl(self, cid: int):
        try:
            return self._dev.controls[cid]
        except KeyError:
            return None
        except (OSError, RuntimeWarning) as exc:  # linuxpy enumerates all controls on first use
            raise DriverError(f"{self.name}: cannot list its controls ({exc})") from exc

    def control(self, cid):
        ctrl = self._ctrl(cid)
        if ctrl is None:
            return None
        menu = getattr(ctrl, "data", None)
        return ControlRange(name=CONTROL_NAMES.get(cid, getattr(ctrl, "config_name", hex(cid))),
                            minimum=int(ctrl.minimum), maximum=int(ctrl.maximum),
                            step=int(ctrl.step), default=int(ctrl.default),
                            menu=dict(menu) if isinstance(menu, dict) else None)

    def get(self, cid):
        ctrl = self._ctrl(cid)
        try:
            return int(ctrl.value)
        except OSError as exc:
            raise DriverError(f"{self.name}: cannot read {CONTROL_NAMES.get(cid, cid)} ({exc})") from exc

    def set(self, cid, value):
        ctrl = self._ctrl(cid)
        name = CONTROL_NAMES.get(cid, hex(cid))
        if ctrl is None:
            raise DriverError(f"{self.name}: has no {name} control (`v4l2-ctl -d {self.path} -L`)")
        try:
            ctrl.value = int(value)
        except (OSError, AttributeError, ValueError) as exc:
            raise DriverError(f"{self.name}: the camera refused {name}={int(value)} ({exc})") from exc

    def read(self, timeout_s):
        deadline = self.now_ns() + int(max(timeout_s, 0.0) * 1e9)
        while True:
            remaining = (deadline - self.now_ns()) / 1e9
            if remaining <= 0:
                return None
            try:
                frame = self._reader.read(timeout=remaining)
            except BlockingIOError:
                continue  # select said readable but the buffer went to nobody: wait again
            except OSError as exc:
                raise DriverError(
                    f"{self.name}: reading a frame failed ({exc}); was the camera unplugged? "
                    "(`dmesg | grep uvcvideo`)"
                ) from exc
            if frame is None:
                return None
            pixels = self._decode(frame)
            if pixels is None:
                self.corrupt_frames += 1
                continue
            flags = int(frame.flags)
            return V4L2Buffer(
                pixels=pixels,
                # linuxpy gives secs + usecs * 1e-6: the stamp has microsecond resolution.
                timestamp_ns=int(round(float(frame.timestamp) * 1e6)) * 1000,
                sequence=int(frame.frame_nb),
                monotonic=(flags & BUF_FLAG_TIMESTAMP_MASK) == BUF_FLAG_TIMESTAMP_MONOTONIC,
            )

    def _decode(self, frame) -> np.ndarray | None:
        import cv2

        w, h, fourcc = self._format
        raw = np.frombuffer(bytes(frame.data), dtype=np.uint8)
        if fourcc == "YUYV":
            if raw.size < w * h * 2:
                return None
            return cv2.cvtColor(raw[: w * h * 2].reshape(h, w, 2), cv2.COLOR_YUV2RGB_YUYV)
        bgr = cv2.imdecode(raw, cv2.IMREAD_COLOR)
        if bgr is None or bgr.shape[:2] != (h, w):
            return None
        return np.ascontiguousarray(bgr[..., ::-1])

    def now_ns(self):
        return int(self._api.monotonic_ns()) if self._api is not None else time.monotonic_ns()

    def close(self):
        capture, dev = self._capture, self._dev
        self._capture = self._dev = self._reader = None
        try:
            if capture is not None:
                capture.close()
        finally:
            if dev is not None:
                dev.close()


def load_calibration(source: Any) -> TableCalibration | None:
    """A TableCalibration from a TableCalibration, a mapping or a JSON file path (None -> None)."""
    if source is None or isinstance(source, TableCalibration):
        return source
    if isinstance(source, (str, os.PathLike)):
        try:
            data = json.loads(Path(source).read_text())
        except (OSError, ValueError) as exc:
            raise DriverError(f"v4l2 calibration {source}: cannot read it ({exc})") from exc
        return TableCalibration.from_mapping(data, name=f"v4l2 calibration {source}")
    return TableCalibration.from_mapping(source, name="v4l2 calibration")


class V4L2Camera(Camera):
    """A UVC webcam with ``focus_absolute`` (see the module docstring for what it does and why).

    Parameters
    ----------
    device : int or str
        /dev/videoN index or path.
    size : (width, height)
        Frame size in pixels; the camera must offer it (``v4l2-ctl --list-formats-ext``).
    pixel_format : "YUYV" or "MJPG"
        What the camera sends: YUYV is uncompressed (slow at large sizes on USB 2), MJPG is fast
        but JPEG-compressed.
    calibration : TableCalibration, mapping or JSON path, optional
        focus_absolute units -> dioptres; without it positions are raw units.
    buffer_count : int
        Kernel buffers queued for capture (2..32).
    max_settle_frames : int
        Fresh frames allowed for the motor to settle after a move.
    stable_frames : int
        Consecutive still frames that count as settled.
    ae_settle_frames : int
        Frames allowed for auto exposure / white balance to converge before they are locked.
    f_number, focal_length_mm, pixel_pitch_mm : float, optional
        Lens facts for the stack (UVC cameras do not report them).
    device_layer : V4L2DeviceLayer, optional
        Injected device layer; default :class:`LinuxpyV4L2Device` on ``device``.
    """

    driver_name = "v4l2"

    def __init__(self, device: int | str = 0, *, size: tuple[int, int] = (640, 480),
                 pixel_format: str = "YUYV", calibration: Any = None, buffer_count: int = 4,
                 max_settle_frames: int = 60, stable_frames: int = 3, ae_settle_frames: int = 90,
                 f_number: float | None = None, focal_length_mm: float | None = None,
                 pixel_pitch_mm: float | None = None, device_layer: V4L2DeviceLayer | None = None):
        super().__init__()
        self.device = device
        self._size = (int(size[0]), int(size[1]))
        if self._size[0] <= 0 or self._size[1] <= 0:
            raise ValueError(f"v4l2 camera {device}: size must be positive (width, height), got {size}")
        if pixel_format not in PIXEL_FORMATS:
            raise ValueError(f"v4l2 camera {device}: pixel_format must be one of "
                             f"{', '.join(PIXEL_FORMATS)}, got {pixel_format!r}")
        if not 2 <= int(buffer_count) <= UVC_MAX_VIDEO_BUFFERS:
            raise ValueError(f"v4l2 camera {device}: buffer_count must be 2..{UVC_MAX_VIDEO_BUFFERS} "
                             f"(uvcvideo's limit), got {buffer_count}")
        for label, value in (("max_settle_frames", max_settle_frames),
                             ("stable_frames", stable_frames), ("ae_settle_frames", ae_settle_frames)):
            if int(value) < 1:
                raise ValueError(f"v4l2 camera {device}: {label} must be >= 1, got {value}")
        self._pixel_format = pixel_format
        self._calibration = load_calibration(calibration)
        self._buffer_count = int(buffer_count)
        self._max_settle = int(max_settle_frames)
        self._stable_frames = int(stable_frames)
        self._ae_settle_frames = int(ae_settle_frames)
        self._optics = (focal_length_mm, f_number, pixel_pitch_mm)
        self._dev: V4L2DeviceLayer | None = device_layer
        self._injected = device_layer is not None
        self._focus: ControlRange | None = None
        self._found: dict[int, int] = {}
        self._locked: dict[str, Any] = {}
        self._device_info: dict[str, str] = {}
        self._exposure_ns = 0
        self._fence_ns = 0
        self._fence_passed = True
        self._dropped_since_fence = 0
        self._stale_dropped = 0
        self._last_sequence: int | None = None
        self._frames_lost = 0
        self._asked_units: float | None = None
        self._held_units: float | None = None
        self._verify_pending = False
        self._requested: float | None = None
        self._settled = True
        self._stable_count = 0
        self._previous: np.ndarray | None = None
        self._reference: np.ndarray | None = None
        self._since_move = 0
        self._frame_index = 0
        self._noise_dn = 0.0
        self._monotonic = True

    @property
    def name(self) -> str:
        return f"v4l2 camera {self.device}"

    @property
    def raw_units(self) -> bool:
        return self._calibration is None

    # -------------------------------------------------------------------- open / close
    def _open(self) -> None:
        if not self._injected:
            self._dev = LinuxpyV4L2Device(self.device)
        self._found = {}
        self._last_sequence, self._frames_lost, self._stale_dropped = None, 0, 0
        w, h, fourcc = self._dev.open(self._size, self._pixel_format, self._buffer_count)
        try:
            self._setup(w, h, fourcc)
        except BaseException:
            self._restore_and_close()
            raise

    def _setup(self, w: int, h: int, fourcc: str) -> None:
        if (w, h) != self._size:
            raise DriverError(
                f"{self.name}: delivers {w}x{h} frames, not the requested {self._size[0]}x"
                f"{self._size[1]}; pick a size the camera supports (v4l2-ctl --list-formats-ext)"
            )
        if fourcc != self._pixel_format:
            raise DriverError(
                f"{self.name}: sends {fourcc}, not the requested {self._pixel_format}; pick a format "
                "the camera offers at this size (v4l2-ctl --list-formats-ext)"
            )
        dev = self._dev
        self._device_info = dev.info()
        focus = dev.control(CID_FOCUS_ABSOLUTE)
        if focus is None:
            raise DriverError(
                f"{self.name}: has no focus_absolute control, so no focus motor this driver can "
                f"drive (check `v4l2-ctl -d {self.device} -L`); use a camera with one"
            )
        if focus.maximum <= focus.minimum or (self.raw_units and focus.minimum < 0):
            raise DriverError(
                f"{self.name}: focus_absolute range {focus.minimum}..{focus.maximum} is unusable in "
                "raw units; give a calibration table"
            )
        self._focus = focus
        if self._calibration is not None:
            lo, hi = float(self._calibration.units.min()), float(self._calibration.units.max())
            if lo < focus.minimum or hi > focus.maximum:
                raise FocusRangeError(
                    f"{self.name}: the calibration spans focus_absolute {lo:g}..{hi:g} but this "
                    f"camera's range is {focus.minimum}..{focus.maximum} (step {focus.step}); the "
                    "table was measured on another camera or mistyped: measure it on this one"
                )
        for auto, _, value in _RESTORE:
            for cid in (auto, value):
                if dev.control(cid) is not None:
                    self._found[cid] = dev.get(cid)
        if CID_FOCUS_AUTO in self._found:
            try:
                dev.set(CID_FOCUS_AUTO, 0)
                off = dev.get(CID_FOCUS_AUTO) == 0
            except DriverError as exc:
                raise DriverError(
                    f"{self.name}: could not switch autofocus off ({exc}); check "
                    f"`v4l2-ctl -d {self.device} -c focus_automatic_continuous=0`"
                ) from exc
            if not off:
                raise DriverError(
                    f"{self.name}: could not switch autofocus off (focus_automatic_continuous stays "
                    "on); this camera may not allow manual focus"
                )
        self._held_units = float(dev.get(CID_FOCUS_ABSOLUTE))
        self._lock()

    def _close(self) -> None:
        if self._dev is not None:
            self._restore_and_close()

    def _restore_and_close(self) -> None:
        """Leave the camera as found: its autos, and the manual values where an auto was off (a
        video call after focusd wants its autofocus back)."""
        found = self._found
        try:
            for auto, manual, value in _RESTORE:
                for cid in (auto, value):
                    if cid not in found or (cid == value and found.get(auto, manual) != manual):
                        continue
                    try:
                        self._dev.set(cid, found[cid])
                    except DriverError:
                        pass  # best effort: closing must not fail on it
        finally:
            self._dev.close()

    # ------------------------------------------------------------------------ exposure
    def _lock_exposure(self) -> dict[str, Any]:
        return self._lock()

    def _lock(self) -> dict[str, Any]:
        """Run AE/AWB until they settle, write the converged values as manual ones, then measure the
        static noise under them. Returns (and records) the locked values."""
        dev = self._dev
        ae = dev.control(CID_EXPOSURE_AUTO)
        exposure = dev.control(CID_EXPOSURE_ABSOLUTE)
        awb = dev.control(CID_AUTO_WHITE_BALANCE)
        temperature = dev.control(CID_WHITE_BALANCE_TEMPERATURE)
        menu = (ae.menu or {}) if ae is not None else {}
        auto_mode = next((m for m in (EXPOSURE_APERTURE_PRIORITY, EXPOSURE_AUTO) if m in menu), None)
        if auto_mode is not None:
            dev.set(CID_EXPOSURE_AUTO, auto_mode)
        if awb is not None:
            dev.set(CID_AUTO_WHITE_BALANCE, 1)
        self._exposure_ns = (dev.get(CID_EXPOSURE_ABSOLUTE) * EXPOSURE_UNIT_NS
                             if exposure is not None else 0)
        self._fence()
        readings: list[tuple[float | None, float | None, float]] = []
        converged = False
        for _ in range(self._ae_settle_frames):
            buf = self._read_fresh(LOCK_FRAME_TIMEOUT_S)
            e = float(dev.get(CID_EXPOSURE_ABSOLUTE)) if exposure is not None else None
            t = float(dev.get(CID_WHITE_BALANCE_TEMPERATURE)) if temperature is not None else None
            readings.append((e, t, float(buf.pixels[::4, ::4].mean())))
            if len(readings) >= 4 and _steady(readings[-4:]):
                converged = True
                break
        e_last, t_last, mean_before = readings[-1]
        locked: dict[str, Any] = {"converged": converged, "frames": len(readings),
                                  "mean_dn_before": round(mean_before, 2)}
        if ae is not None and EXPOSURE_MANUAL in menu:
            dev.set(CID_EXPOSURE_AUTO, EXPOSURE_MANUAL)
            if exposure is not None:
                dev.set(CID_EXPOSURE_ABSOLUTE, _clamp_to(e_last, exposure))
                held = dev.get(CID_EXPOSURE_ABSOLUTE)
                locked["exposure_time_absolute"] = held
                locked["exposure_us"] = held * EXPOSURE_UNIT_NS / 1000
                self._exposure_ns = held * EXPOSURE_UNIT_NS
        else:
            locked["exposure"] = ("no auto_exposure control" if ae is None else
                                  f"auto_exposure offers no Manual mode (menu {sorted(menu)})")
        if awb is not None:
            dev.set(CID_AUTO_WHITE_BALANCE, 0)
            if temperature is not None:
                dev.set(CID_WHITE_BALANCE_TEMPERATURE, _clamp_to(t_last, temperature))
                locked["white_balance_temperature_k"] = dev.get(CID_WHITE_BALANCE_TEMPERATURE)
        self._fence()
        # Static noise floor under the locked settings: two fresh frames without moving.
        a = self._read_fresh(LOCK_FRAME_TIMEOUT_S).pixels
        b = self._read_fresh(LOCK_FRAME_TIMEOUT_S).pixels
        self._noise_dn = float(np.mean(np.abs(a.astype(np.float32) - b)))
        self._previous = b
        # A camera that does not report its AE's exposure gets a wrong manual value: it shows here.
        locked["mean_dn_after"] = round(float(b[::4, ::4].mean()), 2)
        locked["noise_dn"] = round(self._noise_dn, 3)
        self._locked = locked
        return dict(locked)

    # ------------------------------------------------------------------ fresh frames
    def _fence(self) -> None:
        """A control changed now: frames exposed (even partly) before now are stale."""
        self._fence_ns = self._dev.now_ns() + self._exposure_ns
        self._fence_passed = False
        self._dropped_since_fence = 0

    def _read_fresh(self, timeout_s: float) -> V4L2Buffer:
        dev = self._dev
        deadline = dev.now_ns() + int(timeout_s * 1e9)
        # Frames that can predate a change: the buffer_count queued ones and the one being exposed
        # during it; with start-of-exposure stamps (hwtimestamps) the fence is one exposure late,
        # so one more may fall short of it.
        most_stale = dev.buffer_count + 2
        while True:
            remaining = (deadline - dev.now_ns()) / 1e9
            buf = dev.read(remaining) if remaining > 0 else None
            if buf is None:
                raise DriverTimeout(
                    f"{self.name}: no frame within {timeout_s:g} s; check the USB connection "
                    "(`dmesg | grep uvcvideo`) and that the exposure time is shorter than the timeout"
                )
            self._monotonic = buf.monotonic
            if self._last_sequence is not None and buf.sequence > self._last_sequence + 1:
                self._frames_lost += buf.sequence - self._last_sequence - 1
            self._last_sequence = buf.sequence
            if self._fence_passed:
                return buf
            if buf.monotonic and buf.timestamp_ns >= self._fence_ns:
                self._fence_passed = True
                return buf
            self._dropped_since_fence += 1
            self._stale_dropped += 1
            # Without monotonic stamps drop what the queue can hold (plus the frame in exposure); with
            # stamps that never pass (a device clock gone wrong) stop once no frame can be stale.
            if self._dropped_since_fence >= (most_stale if buf.monotonic else dev.buffer_count + 1):
                self._fence_passed = True

    # ----------------------------------------------------------------------- focus
    @property
    def focus_range(self) -> FocusRange:
        if self._calibration is not None:
            return self._calibration.focus_range
        if self._focus is None:
            raise DriverError(
                f"{self.name}: without a calibration the focus range is focus_absolute's, read "
                "from the camera when it opens; open the camera first (or give a calibration)"
            )
        return FocusRange(float(self._focus.maximum), float(self._focus.minimum))

    def _snap(self, units: float) -> float:
        """The reachable value nearest ``units``: uvcvideo's rounding (uvc_ctrl_clamp)."""
        f = self._focus
        step = max(int(f.step), 1)
        value = f.minimum + math.floor((units - f.minimum) / step + 0.5) * step
        return float(min(max(value, f.minimum), f.maximum))

    def _request_lens_position(self, position: float) -> None:
        units = position if self.raw_units else self._calibration.to_units(position)
        asked = self._snap(units)
        self._dev.set(CID_FOCUS_ABSOLUTE, int(asked))
        self._fence()
        # focus_absolute is an auto-update control: uvcvideo asks the device again on this read.
        held = float(self._dev.get(CID_FOCUS_ABSOLUTE))
        self._asked_units, self._held_units = asked, held
        # A mismatch may be the motor reporting its way there: decide once it has settled.
        self._verify_pending = abs(held - asked) >= max(self._focus.step, 1)
        self._requested = position
        self._settled = False
        self._stable_count = 0
        self._since_move = 0

    def _focus_held_steady(self) -> bool:
        """Read focus_absolute again once the picture is still: True when it holds the request;
        False while the value still changes (a camera reporting its motor on the way); a steady
        value elsewhere is a clamp (FocusRangeError)."""
        held = float(self._dev.get(CID_FOCUS_ABSOLUTE))
        previous, self._held_units = self._held_units, held
        f = self._focus
        if abs(held - self._asked_units) < max(f.step, 1):
            self._verify_pending = False
            return True
        if held != previous:
            return False
        what = (f"{self._requested:g} units" if self.raw_units else
                f"{self._requested:g} dpt by {self._calibration.name}")
        raise FocusRangeError(
            f"{self.name}: asked focus_absolute={self._asked_units:g} ({what}), the camera holds "
            f"{held:g}: it clamped the request (advertised range {f.minimum}..{f.maximum}, step "
            f"{f.step}); keep the sweep inside what the lens reaches (near_dpt/far_dpt) or "
            "remeasure the calibration on this camera"
        )

    # ------------------------------------------------------------------------ frames
    @property
    def capabilities(self) -> Capabilities:
        return Capabilities(pixels=True, reports_lens_position=True, lens_lag_frames=0,
                            lens_slew_dpt_per_frame=None, frame_rate_fps=None,
                            position_units="raw" if self.raw_units else "dpt")

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (self._size[1], self._size[0], 3)

    @property
    def frame_dtype(self) -> np.dtype:
        return np.dtype(np.uint8)

    def camera_info(self) -> dict[str, Any]:
        f, n, pitch = self._optics
        extra: dict[str, Any] = {"driver": "v4l2", "device": str(self.device),
                                 "pixel_format": self._pixel_format,
                                 "buffer_count": self._buffer_count}
        if self._device_info:
            extra["card"] = self._device_info.get("card", "")
        if self._focus is not None:
            extra["focus_absolute_range"] = {"minimum": self._focus.minimum,
                                             "maximum": self._focus.maximum,
                                             "step": self._focus.step,
                                             "default": self._focus.default}
        if self._locked:
            extra["locked"] = dict(self._locked)
        extra["timestamps"] = ("buffer (CLOCK_MONOTONIC)" if self._monotonic else
                               "host (time of dequeue): the camera's buffers carry no monotonic stamp")
        if self.raw_units:
            extra["focus_units"] = (
                "raw focus_absolute units (no calibration): lens_position_dpt unknown, see each "
                "frame's focus_absolute"
            )
        else:
            extra["focus_calibration"] = {"units": self._calibration.units.tolist(),
                                          "dpt": self._calibration.dpt.tolist()}
        return {"model": self._device_info.get("card") or f"V4L2 {self.device}",
                "focal_length_mm": f, "f_number": n, "pixel_pitch_mm": pitch,
                "width": self._size[0], "height": self._size[1], "extra": extra}

    def _next_frame(self, timeout_s: float) -> Frame:
        buf = self._read_fresh(timeout_s)
        pixels = buf.pixels
        self._frame_index += 1
        if not self._settled:
            self._since_move += 1
            # Still moving while the picture changes by more than its own noise. Compare against the
            # first frame of the quiet run, not just the previous one: a slow motor drifts a little
            # per frame but a lot over several.
            if self._stable_count == 0:
                self._reference = self._previous
            diff = float(np.mean(np.abs(pixels.astype(np.float32) - self._reference)))
            if diff <= 1.5 * self._noise_dn + 0.25:
                self._stable_count += 1
            else:
                self._stable_count = 0
            if self._stable_count >= self._stable_frames:
                if self._verify_pending and not self._focus_held_steady():
                    self._stable_count = 0  # the camera reports its motor still on the way
                else:
                    self._settled = True
            if not self._settled and self._since_move >= self._max_settle:
                raise DriverError(
                    f"{self.name}: picture still changing {self._max_settle} frames after moving to "
                    f"focus_absolute={self._asked_units:g}; is the scene moving, or is something "
                    "else changing the camera's controls?"
                )
        self._previous = pixels
        position = None
        tolerance = None
        if self._settled and self._requested is not None and not self.raw_units:
            # Where the lens is: the held units through the calibration (within half a focus
            # step of the request: the sweep accepts that much).
            held = self._held_units if self._held_units is not None else self._asked_units
            position = float(self._calibration.to_dpt(held))
            step = max(float(self._focus.step), 1.0)
            nxt = min(held + step, float(self._focus.maximum))
            prv = max(held - step, float(self._focus.minimum))
            tolerance = 0.5 * max(abs(self._calibration.to_dpt(nxt) - position),
                                  abs(position - self._calibration.to_dpt(prv)))
        host_ns = self._dev.now_ns()
        extra: dict[str, Any] = {"settled": self._settled, "frame_index": self._frame_index,
                                 "sequence": buf.sequence, "frames_lost": self._frames_lost,
                                 "stale_dropped": self._stale_dropped,
                                 "timestamp_source": "buffer" if buf.monotonic else "host"}
        if tolerance is not None:
            extra["position_tolerance_dpt"] = tolerance
        if self._held_units is not None:
            extra["focus_absolute"] = self._held_units
            if not self.raw_units:
                extra["focus_absolute_dpt"] = self._calibration.to_dpt(self._held_units)
        exposure_us = self._locked.get("exposure_us")
        return Frame(pixels=pixels, lens_position_dpt=position,
                     lens_position_requested_dpt=None if self.raw_units else self._requested,
                     lens_position_reported_dpt=None,
                     timestamp_ns=buf.timestamp_ns if buf.monotonic else host_ns,
                     sensor_timestamp_ns=buf.timestamp_ns if buf.monotonic else None,
                     exposure_us=None if exposure_us is None else float(exposure_us), extra=extra)


# (auto control, its manual setting, the value it drives): restored in this order at close.
_RESTORE = ((CID_EXPOSURE_AUTO, EXPOSURE_MANUAL, CID_EXPOSURE_ABSOLUTE),
            (CID_AUTO_WHITE_BALANCE, 0, CID_WHITE_BALANCE_TEMPERATURE),
            (CID_FOCUS_AUTO, 0, CID_FOCUS_ABSOLUTE))


def _steady(readings: list[tuple[float | None, float | None, float]]) -> bool:
    """AE/AWB settled: exposure within 2 %, temperature within 1 %, mean brightness within 1.5 %
    (or 1.5 DN) over the readings. A UVC AE keeps hunting a little, so exact equality never comes."""

    def within(values, rel, floor=0.0):
        values = [v for v in values if v is not None]
        return not values or max(values) - min(values) <= max(rel * max(values), floor)

    e, t, m = zip(*readings, strict=True)
    return within(e, 0.02) and within(t, 0.01) and within(m, 0.015, 1.5)


def _clamp_to(value: float, ctrl: ControlRange) -> int:
    step = max(int(ctrl.step), 1)
    v = ctrl.minimum + math.floor((value - ctrl.minimum) / step + 0.5) * step
    return int(min(max(v, ctrl.minimum), ctrl.maximum))
