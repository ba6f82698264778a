"""An emulated UVC focus webcam, as the kernel's uvcvideo driver and linuxpy present it.

:class:`UVCEmulator` provides the part of linuxpy's API that
:class:`focusd.drivers.v4l2.LinuxpyV4L2Device` uses (pass it as ``api=``), so the driver code runs
unchanged on it. Everything runs on a simulated CLOCK_MONOTONIC: time moves only while the host waits
for a frame, makes a control transfer, or calls :meth:`UVCEmulator.advance` (the host busy
elsewhere), never with ``time.sleep``. What happened is recorded in :attr:`UVCEmulator.control_log`
and :attr:`UVCEmulator.frame_log`.

Behaviour taken from upstream code (linuxpy: tiagocoutinho/linuxpy ``linuxpy/video/device.py`` at
af1e010, the same in release 0.25.0; Linux: ``drivers/media/usb/uvc``):

* ``Device(path).open()`` fills ``.controls``, a dict keyed by V4L2 control id whose missing keys are
  looked up by config name (``Controls.__missing__``), else KeyError. Numeric controls clip writes
  to [minimum, maximum] before the ioctl (``BaseNumericControl._mangle_write``, ``clipping=True``
  by default). Menu controls are dicts of the values the driver's VIDIOC_QUERYMENU accepts
  (``MenuControl``, ``iter_read_menu(..., ignore_einval=True)``).
* uvcvideo rounds integer writes to the step from the minimum and clamps them to the range;
  booleans clamp to 0/1; a menu value the device does not offer is EINVAL, one outside the menu
  ERANGE (``uvc_ctrl.c: uvc_ctrl_clamp``).
* Writing exposure_time_absolute, white_balance_temperature or focus_absolute while its master
  (auto_exposure not Manual, white_balance_automatic or focus_automatic_continuous on) is not manual
  is EACCES (``uvc_ctrl.c: uvc_ctrl_is_accessible``, master_id/master_manual in
  ``uvc_ctrl_mappings``).
* Those three are AUTO_UPDATE controls (``uvc_ctrl.c: uvc_ctrls[]``): uvcvideo forgets its cached
  value after a write (``uvc_ctrl_commit_entity`` resets ``loaded``), so a read asks the device:
  while an auto algorithm runs, reads show its current value.
* The auto_exposure menu offers only the modes the device supports (``exposure_auto_mapping`` and the
  GET_RES bitmap; here 1 Manual and 3 Aperture Priority, as UVC webcams usually do).
* ``VideoCapture(device, size=N)``: ``set_format`` picks the supported frame size closest to the
  request (``uvc_v4l2.c: uvc_v4l2_try_format``) and the default format when the requested one is not
  offered; ``open()`` queues all N buffers and starts streaming (``MemoryMap.prepare_buffers``,
  ``VideoCapture.open``).
* ``capture.buffer.frame_reader.read(timeout)`` selects on the device and returns None on timeout
  (``FrameReader.read``), else dequeues the oldest filled buffer, copies its bytes and queues it
  again at once (``MemorySource.raw_grab``, ``BufferQueue.__exit__``). While no buffer is queued the
  device's frames are dropped, but the sequence number still counts them (``uvc_video.c:
  uvc_video_decode_start``: "so that discontinuous sequence numbers always indicate lost frames").
* Buffers are flagged ``V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC | V4L2_BUF_FLAG_TSTAMP_SRC_SOE``
  (``uvc_queue.c: uvc_queue_init``) but by default stamped with the host's CLOCK_MONOTONIC when the
  frame's first packet arrives (``uvc_video.c: uvc_video_decode_start``, "TODO: Handle PTS and
  SCR"): ``uvc_video_clock_update`` replaces that with the device's start-of-exposure time only with
  the ``hwtimestamps`` module parameter, off by default (``uvc_driver.c``). Here the first packet
  leaves when the first row's exposure ends (``hw_timestamps=False``), or the stamp is the exposure
  start (``hw_timestamps=True``). ``Frame.timestamp`` is ``secs + usecs * 1e-6`` (microseconds),
  ``Frame.frame_nb`` the sequence, ``Frame.flags`` the flags.

The device itself is a model (its parameters are the constructor's; the defaults are a plausible
webcam, not a measured one): frames every ``1 / frame_rate_fps`` s, exposure starting at the frame
start; a focus motor moving at ``focus_speed_units_per_s`` towards the value it holds; continuous AF
that hunts around a point while on; AE and AWB that converge geometrically and keep hunting a little
while on; pixels rendered at the motor position mid-exposure, scaled by exposure and white balance,
with Gaussian noise. ``focus_hold_limits`` makes a device that holds less than it advertises (its
GET_CUR shows it, as focus_absolute is auto-update); ``focus_reports_motion`` one whose GET_CUR
reports the motor on its way.
"""

from __future__ import annotations

import bisect
import errno
import math
from collections import UserDict, namedtuple
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np

from focusd.drivers.v4l2 import (
    BUF_FLAG_TIMESTAMP_MONOTONIC,
    CID_AUTO_WHITE_BALANCE,
    CID_EXPOSURE_ABSOLUTE,
    CID_EXPOSURE_AUTO,
    CID_FOCUS_ABSOLUTE,
    CID_FOCUS_AUTO,
    CID_WHITE_BALANCE_TEMPERATURE,
    EXPOSURE_MANUAL,
)

BUF_FLAG_TSTAMP_SRC_SOE = 0x10000  # videodev2.h
# linuxpy's namedtuple of the same name and fields.
Format = namedtuple("Format", "width height pixel_format size bytes_per_line")

# (V4L2 name as uvcvideo reports it via v4l2_ctrl_get_name, kind)
_CONTROLS = {
    CID_FOCUS_ABSOLUTE: ("Focus, Absolute", "int"),
    CID_FOCUS_AUTO: ("Focus, Automatic Continuous", "bool"),
    CID_EXPOSURE_AUTO: ("Auto Exposure", "menu"),
    CID_EXPOSURE_ABSOLUTE: ("Exposure Time, Absolute", "int"),
    CID_AUTO_WHITE_BALANCE: ("White Balance, Automatic", "bool"),
    CID_WHITE_BALANCE_TEMPERATURE: ("White Balance Temperature", "int"),
}
# slave -> (master, the master's manual value)  (uvc_ctrl_mappings master_id / master_manual)
_MASTERS = {
    CID_EXPOSURE_ABSOLUTE: (CID_EXPOSURE_AUTO, EXPOSURE_MANUAL),
    CID_WHITE_BALANCE_TEMPERATURE: (CID_AUTO_WHITE_BALANCE, 0),
    CID_FOCUS_ABSOLUTE: (CID_FOCUS_AUTO, 0),
}
_MENU_NAMES = {0: "Auto Mode", 1: "Manual Mode", 2: "Shutter Priority Mode",
               3: "Aperture Priority Mode"}


def _fourcc_int(code: str) -> int:
    return sum(ord(c) << (8 * i) for i, c in enumerate(code))


def _config_name(name: str) -> str:
    # linuxpy BaseControl.config_name
    res = name.lower()
    for r in ("(", ")"):
        res = res.replace(r, "")
    for r in (", ", " "):
        res = res.replace(r, "_")
    return res


def default_lens_dpt(units: float, maximum: float = 250.0) -> float:
    """The model's lens curve: focus_absolute 0..max -> 0..10 dpt, non-linear as VCM curves are."""
    return 10.0 * (max(units, 0.0) / maximum) ** 1.5


class EmulatedControl:
    """A linuxpy control (``id``, ``name``, ``config_name``, ``minimum``, ``maximum``, ``step``,
    ``default``, ``flags``, ``clipping``, ``value``) on the emulated device."""

    def __init__(self, owner: UVCEmulator, cid: int, minimum: int, maximum: int, step: int,
                 default: int):
        self._owner = owner
        self.id = cid
        self.name, self.kind = _CONTROLS[cid]
        self.config_name = _config_name(self.name)
        self.minimum, self.maximum, self.step, self.default = minimum, maximum, step, default
        self.flags = 0
        self.clipping = True

    @property
    def value(self):
        v = self._owner._get_control(self.id)
        return bool(v) if self.kind == "bool" else v

    @value.setter
    def value(self, value) -> None:
        v = int(value)
        if self.kind == "int" and self.clipping:
            v = min(max(v, self.minimum), self.maximum)  # BaseNumericControl._mangle_write
        self._owner._set_control(self.id, v)


class EmulatedMenuControl(EmulatedControl, UserDict):
    """linuxpy's MenuControl: also a dict of offered value -> name."""

    def __init__(self, owner, cid, offered: Sequence[int], default: int):
        EmulatedControl.__init__(self, owner, cid, min(offered), max(offered), 1, default)
        UserDict.__init__(self, {i: _MENU_NAMES[i] for i in sorted(offered)})


class EmulatedControls(dict):
    """linuxpy's Controls: keyed by id, missing keys looked up by config name."""

    def __missing__(self, key):
        for v in self.values():
            if v.config_name == key:
                return v
        raise KeyError(key)

    def __getattr__(self, key):
        try:
            return self[key]
        except KeyError:
            raise AttributeError(key) from None


class EmulatedInfo:
    card = "Emulated UVC Focus Camera"
    driver = "uvcvideo"
    bus_info = "usb-emulator-1"


class EmulatedDevice:
    """linuxpy's ``Device``: ``open()``, ``close()``, ``closed``, ``controls``, ``info``."""

    def __init__(self, owner: UVCEmulator, path: str):
        self._owner = owner
        self.filename = path
        self.controls = None
        self.info = None
        self.closed = True

    def open(self) -> None:
        if self._owner.unplugged:
            raise FileNotFoundError(errno.ENOENT, "No such file or directory", self.filename)
        self.closed = False
        self.info = EmulatedInfo()
        self.controls = self._owner._controls

    def close(self) -> None:
        self.closed = True
        self._owner._stop_stream()


class EmulatedFrame:
    """linuxpy's ``Frame``: ``data``, ``format``, ``width``, ``height``, ``pixel_format``,
    ``timestamp`` (s), ``frame_nb``, ``flags``, ``index``."""

    def __init__(self, data: bytes, fmt: Format, timestamp_ns: int, sequence: int, flags: int,
                 index: int):
        self.data, self.format, self.frame_nb, self.flags, self.index = data, fmt, sequence, flags, index
        usecs = timestamp_ns // 1000  # struct timeval: microseconds
        self.timestamp = usecs // 1_000_000 + (usecs % 1_000_000) * 1e-6
        self.width, self.height, self.pixel_format = fmt.width, fmt.height, fmt.pixel_format

    @property
    def nbytes(self) -> int:
        return len(self.data)


class EmulatedFrameReader:
    """linuxpy's ``FrameReader``: ``read(timeout)`` -> frame or None."""

    def __init__(self, owner: UVCEmulator):
        self._owner = owner

    def read(self, timeout: float | None = None):
        return self._owner._read(timeout)


class EmulatedMemoryMap:
    def __init__(self, owner: UVCEmulator):
        self.frame_reader = EmulatedFrameReader(owner)


class EmulatedCapture:
    """linuxpy's ``VideoCapture(device, size=N)``: ``set_format``, ``get_format``, ``open``,
    ``close``, ``buffer`` (with ``frame_reader``) once open."""

    def __init__(self, owner: UVCEmulator, device: EmulatedDevice, size: int = 2):
        self._owner = owner
        self.device = device
        self.size = int(size)
        self.buffer = None

    def set_format(self, width: int, height: int, pixel_format: str = "MJPG") -> None:
        self._owner._set_format(width, height, pixel_format)

    def get_format(self) -> Format:
        return self._owner._format

    def open(self) -> None:
        self._owner._start_stream(self.size)
        self.buffer = EmulatedMemoryMap(self._owner)

    def close(self) -> None:
        self._owner._stop_stream()
        self.buffer = None


class UVCEmulator:
    """The emulated camera; also the ``api`` (``Device``, ``VideoCapture``, ``monotonic_ns``) to give
    :class:`~focusd.drivers.v4l2.LinuxpyV4L2Device`. See the module docstring.

    Parameters (device model; units are the controls' own)
    ----------
    sizes : frame sizes offered, (width, height) pixels
    pixel_formats : fourccs offered ("YUYV", "MJPG"); the first is the default
    frame_rate_fps : frames per second
    focus : (minimum, maximum, step, default) of focus_absolute, or None for no focus motor
    focus_speed_units_per_s : motor speed
    lens_dpt : focus_absolute units -> dioptres in front of the lens (default :func:`default_lens_dpt`)
    render : (dpt, (width, height)) -> (H, W, 3) uint8 RGB at nominal exposure (default: bands of
        texture sharp at 1.5, 4.5 and 8.5 dpt)
    exposure : (minimum, maximum, step, default) of exposure_time_absolute (100 us)
    ae_target : exposure AE converges to (100 us); brightness scales with exposure / ae_target
    white_balance : (minimum, maximum, step, default) of white_balance_temperature (K)
    awb_target_k : temperature AWB converges to
    auto_exposure_menu : auto_exposure values offered
    noise_dn : Gaussian noise (DN, sd) per pixel
    control_latency_s : simulated time of one control transfer (read or write)
    focus_hold_limits : (lo, hi) the device really holds, when narrower than advertised
    focus_reports_motion : GET_CUR of focus_absolute reports the motor, not the target
    refuses : control ids whose writes the device refuses (EINVAL)
    hw_timestamps : stamps from the device clock (uvcvideo ``hwtimestamps=1``: start of exposure)
        instead of the host's time of the first packet
    timestamp_flags : v4l2_buffer flags of every buffer (uvcvideo: MONOTONIC | TSTAMP_SRC_SOE; 0 as
        linuxpy's read() I/O gives, ``ReadSource.raw_grab``: then the stamp is host CLOCK_REALTIME)
    scene_light : optional (t_ns) -> brightness factor of the scene (flicker, lights switched)
    """

    def __init__(self, *, sizes: Sequence[tuple[int, int]] = ((640, 480),),
                 pixel_formats: Sequence[str] = ("YUYV", "MJPG"), frame_rate_fps: float = 30.0,
                 focus: tuple[int, int, int, int] | None = (0, 250, 5, 0),
                 focus_speed_units_per_s: float = 1500.0,
                 lens_dpt: Callable[[float], float] | None = None,
                 render: Callable[[float, tuple[int, int]], np.ndarray] | None = None,
                 exposure: tuple[int, int, int, int] = (3, 2047, 1, 250), ae_target: float = 156.0,
                 white_balance: tuple[int, int, int, int] = (2000, 6500, 1, 4000),
                 awb_target_k: float = 4600.0, auto_exposure_menu: Sequence[int] = (1, 3),
                 noise_dn: float = 1.0, control_latency_s: float = 0.001,
                 focus_hold_limits: tuple[float, float] | None = None,
                 focus_reports_motion: bool = False, refuses: Sequence[int] = (),
                 hw_timestamps: bool = False,
                 timestamp_flags: int = BUF_FLAG_TIMESTAMP_MONOTONIC | BUF_FLAG_TSTAMP_SRC_SOE,
                 scene_light: Callable[[int], float] | None = None, seed: int = 0):
        self.sizes = [tuple(int(v) for v in s) for s in sizes]
        self.pixel_formats = list(pixel_formats)
        self.frame_ns = int(round(1e9 / frame_rate_fps))
        self.focus_speed = float(focus_speed_units_per_s)
        fmax = focus[1] if focus else 250
        self.lens_dpt = lens_dpt or (lambda u: default_lens_dpt(u, fmax))
        self._render_fn = render or _banded_render
        self.ae_target, self.awb_target = float(ae_target), float(awb_target_k)
        self.noise_dn = float(noise_dn)
        self.latency_ns = int(round(control_latency_s * 1e9))
        self.focus_hold_limits = focus_hold_limits
        self.focus_reports_motion = bool(focus_reports_motion)
        self.refuses = set(refuses)
        self.hw_timestamps = bool(hw_timestamps)
        self.timestamp_flags = int(timestamp_flags)
        self.scene_light = scene_light
        self._rng_seed = int(seed)
        #: True: opening the device fails (ENOENT); frames stop once streaming.
        self.unplugged = False
        #: Frames stop arriving (a stalled device); reads time out.
        self.stalled = False
        # Some uptime, as a real CLOCK_MONOTONIC has.
        self._now = 5_000_000_000_000
        self._controls = EmulatedControls()
        self._values: dict[int, int] = {}
        # Per control, the values it held from each time on: frames see what held when they began.
        self._history: dict[int, list[tuple[int, int]]] = {}
        specs = []
        if focus is not None:
            specs += [(CID_FOCUS_ABSOLUTE, focus), (CID_FOCUS_AUTO, (0, 1, 1, 1))]
        specs += [(CID_EXPOSURE_ABSOLUTE, exposure), (CID_AUTO_WHITE_BALANCE, (0, 1, 1, 1)),
                  (CID_WHITE_BALANCE_TEMPERATURE, white_balance)]
        for cid, (lo, hi, step, default) in specs:
            self._controls[cid] = EmulatedControl(self, cid, lo, hi, step, default)
            self._hold(cid, default)
        offered = sorted(auto_exposure_menu)
        ae_default = 3 if 3 in offered else offered[0]
        self._controls[CID_EXPOSURE_AUTO] = EmulatedMenuControl(self, CID_EXPOSURE_AUTO, offered,
                                                                ae_default)
        self._hold(CID_EXPOSURE_AUTO, ae_default)
        # Device state.
        self._ae_exposure = float(self._values[CID_EXPOSURE_ABSOLUTE])
        self._awb_k = float(self._values[CID_WHITE_BALANCE_TEMPERATURE])
        self._af_center = (focus[0] + focus[1]) / 3 if focus else 0.0
        start = float(focus[3]) if focus else 0.0
        # Motor trajectory: (from time t0, starting at, heading for), newest last.
        self._motor: list[tuple[int, float, float]] = [(0, start, start)]
        self._format = Format(*self.sizes[0], _fourcc_int(self.pixel_formats[0]), 0, 0)
        self._fourcc = self.pixel_formats[0]
        self._streaming = False
        self._render_cache: dict[tuple[float, tuple[int, int]], np.ndarray] = {}
        #: Every control write: dict(t_ns, control, asked, held, error).
        self.control_log: list[dict[str, Any]] = []
        #: Every frame the device sent: dict(sequence, timestamp_ns (its buffer stamp),
        #: exposure_start_ns, exposure, white_balance_k, focus_units (motor mid-exposure), lens_dpt,
        #: delivered (a buffer took it), dequeued_ns).
        self.frame_log: list[dict[str, Any]] = []

    # -------------------------------------------------------------- linuxpy-like API
    def Device(self, name_or_file, **_) -> EmulatedDevice:  # noqa: N802 - linuxpy's name
        return EmulatedDevice(self, str(name_or_file))

    def VideoCapture(self, device, size: int = 2, **_) -> EmulatedCapture:  # noqa: N802
        return EmulatedCapture(self, device, size)

    def monotonic_ns(self) -> int:
        return self._now

    @property
    def streaming(self) -> bool:
        """Between VideoCapture.open() and close()."""
        return self._streaming

    # ------------------------------------------------------------------- test hooks
    def advance(self, seconds: float) -> None:
        """The host does something else for ``seconds``: the device keeps streaming."""
        self._now += int(round(seconds * 1e9))
        self._produce()

    def preset(self, cid: int, value: int) -> None:
        """Set a control as another program (``v4l2-ctl -c``) would have, before focusd opens."""
        self._controls[cid].value = value

    def frame(self, sequence: int) -> dict[str, Any]:
        """The log entry of frame ``sequence``."""
        return self.frame_log[sequence - self._first_sequence]

    def writes(self, cid: int) -> list[int]:
        """Values held after each write of control ``cid``."""
        name = self._controls[cid].config_name
        return [e["held"] for e in self.control_log if e["control"] == name and e["error"] is None]

    def control_value(self, cid: int) -> int:
        return self._values[cid]

    def motor_units(self, t_ns: int | None = None) -> float:
        """Where the focus motor is at ``t_ns`` (default now)."""
        t = self._now if t_ns is None else t_ns
        i = bisect.bisect_right([seg[0] for seg in self._motor], t) - 1
        t0, start, target = self._motor[max(i, 0)]
        dist = target - start
        travelled = self.focus_speed * max(t - t0, 0) / 1e9
        if abs(dist) <= travelled:
            return target
        return start + math.copysign(travelled, dist)

    # --------------------------------------------------------------------- controls
    def _hold(self, cid: int, value: int) -> None:
        self._values[cid] = value
        self._history.setdefault(cid, []).append((self._now, value))

    def _value_at(self, cid: int, t_ns: int) -> int:
        hist = self._history[cid]
        i = bisect.bisect_right([h[0] for h in hist], t_ns) - 1
        return hist[max(i, 0)][1]

    def _manual(self, cid: int, t_ns: int | None = None) -> bool:
        """Whether ``cid``'s master is in its manual setting (now, or at ``t_ns``)."""
        master = _MASTERS.get(cid)
        if master is None or master[0] not in self._values:
            return True
        value = self._values[master[0]] if t_ns is None else self._value_at(master[0], t_ns)
        return value == master[1]

    def _get_control(self, cid: int) -> int:
        self._now += self.latency_ns
        self._produce()
        if cid == CID_EXPOSURE_ABSOLUTE and not self._manual(cid):
            return int(round(self._ae_exposure))
        if cid == CID_WHITE_BALANCE_TEMPERATURE and not self._manual(cid):
            return int(round(self._awb_k))
        if cid == CID_FOCUS_ABSOLUTE and (self.focus_reports_motion or not self._manual(cid)):
            return int(round(self.motor_units()))
        return self._values[cid]

    def _set_control(self, cid: int, value: int) -> None:
        ctrl = self._controls[cid]
        self._now += self.latency_ns
        self._produce()
        entry = {"t_ns": self._now, "control": ctrl.config_name, "asked": value, "held": None,
                 "error": None}
        self.control_log.append(entry)
        try:
            held = self._uvc_clamp(ctrl, value)
            if not self._manual(cid):
                raise OSError(errno.EACCES, "Permission denied")
            if cid in self.refuses:
                raise OSError(errno.EINVAL, "Invalid argument")
        except OSError as exc:
            entry["error"] = errno.errorcode.get(exc.errno, str(exc.errno))
            raise
        if cid == CID_FOCUS_ABSOLUTE and self.focus_hold_limits is not None:
            lo, hi = self.focus_hold_limits
            held = int(min(max(held, lo), hi))
        entry["held"] = held
        self._hold(cid, held)
        if cid == CID_FOCUS_ABSOLUTE:
            self._move_motor(held, self._now)
        elif cid == CID_EXPOSURE_ABSOLUTE:
            self._ae_exposure = float(held)
        elif cid == CID_WHITE_BALANCE_TEMPERATURE:
            self._awb_k = float(held)
        elif cid == CID_EXPOSURE_AUTO and held == EXPOSURE_MANUAL:
            # Switching to manual keeps the exposure the AE had reached.
            self._hold(CID_EXPOSURE_ABSOLUTE, int(round(self._ae_exposure)))
        elif cid == CID_AUTO_WHITE_BALANCE and held == 0:
            self._hold(CID_WHITE_BALANCE_TEMPERATURE, int(round(self._awb_k)))
        elif cid == CID_FOCUS_AUTO and held == 0:
            here = int(round(self.motor_units()))
            self._hold(CID_FOCUS_ABSOLUTE, here)
            self._move_motor(here, self._now)

    @staticmethod
    def _uvc_clamp(ctrl: EmulatedControl, value: int) -> int:
        """uvc_ctrl.c: uvc_ctrl_clamp."""
        if ctrl.kind == "bool":
            return min(max(value, 0), 1)
        if ctrl.kind == "menu":
            if not ctrl.minimum <= value <= ctrl.maximum:
                raise OSError(errno.ERANGE, "Numerical result out of range")
            if value not in ctrl:
                raise OSError(errno.EINVAL, "Invalid argument")
            return value
        step = ctrl.step or 1
        v = ctrl.minimum + ((value - ctrl.minimum) + step // 2) // step * step  # DIV_ROUND_CLOSEST
        return min(max(v, ctrl.minimum), ctrl.maximum)

    def _move_motor(self, target: float, t_ns: int) -> None:
        t = max(t_ns, self._motor[-1][0])
        self._motor.append((t, self.motor_units(t), float(target)))
        del self._motor[:-64]  # frames never look further back than a few moves

    # ---------------------------------------------------------------------- streaming
    def _set_format(self, width: int, height: int, pixel_format: str) -> None:
        if self._streaming:
            raise OSError(errno.EBUSY, "Device or resource busy")

        def distance(size):  # uvc_v4l2_try_format
            w, h = size
            d = min(w, width) * min(h, height)
            return w * h + width * height - 2 * d

        w, h = min(self.sizes, key=distance)
        fourcc = pixel_format if pixel_format in self.pixel_formats else self.pixel_formats[0]
        self._fourcc = fourcc
        size = w * h * 2 if fourcc == "YUYV" else w * h * 3
        self._format = Format(w, h, _fourcc_int(fourcc), size, w * 2 if fourcc == "YUYV" else 0)

    def _start_stream(self, buffers: int) -> None:
        if self._streaming:
            raise OSError(errno.EBUSY, "Device or resource busy")
        self._streaming = True
        self._buffers = int(buffers)
        self._free = self._buffers  # queued, waiting to be filled
        self._done: list[tuple[int, bytes]] = []  # filled, waiting for DQBUF
        self._stream_t0 = self._now
        self._next_slot = 0  # frame periods since STREAMON
        self._sequence = 0  # frames the device sent
        self._first_sequence = 0
        self.frame_log = []

    def _stop_stream(self) -> None:
        self._streaming = False

    def _frame_start(self, slot: int) -> int:
        return self._stream_t0 + slot * self.frame_ns

    def _produce(self) -> None:
        """Complete every frame whose readout ended by now (a frame ends when the next begins)."""
        if not self._streaming:
            return
        while self._frame_start(self._next_slot + 1) <= self._now:
            slot = self._next_slot
            self._next_slot += 1
            if self.stalled or self.unplugged:
                continue  # the device sends nothing: no frame, no sequence number
            self._complete_frame(self._sequence, self._frame_start(slot))
            self._sequence += 1

    def _complete_frame(self, k: int, start: int) -> None:
        self._auto_step(k, start)
        if self._manual(CID_EXPOSURE_ABSOLUTE, start):
            exposure = float(self._value_at(CID_EXPOSURE_ABSOLUTE, start))
        else:
            exposure = self._ae_exposure
        if self._manual(CID_WHITE_BALANCE_TEMPERATURE, start):
            wb = float(self._value_at(CID_WHITE_BALANCE_TEMPERATURE, start))
        else:
            wb = self._awb_k
        exposure_ns = min(exposure * 100_000, self.frame_ns)
        units = self.motor_units(start + int(exposure_ns / 2))
        # The buffer's stamp (a struct timeval: whole microseconds): the first packet goes out when
        # the first row's exposure ends, unless the device's own clock is used.
        stamp = start if self.hw_timestamps else start + int(exposure_ns)
        entry = {"sequence": k, "timestamp_ns": stamp // 1000 * 1000, "exposure_start_ns": start,
                 "exposure": exposure, "white_balance_k": wb,
                 "focus_units": units, "lens_dpt": self.lens_dpt(units), "delivered": False,
                 "dequeued_ns": None}
        self.frame_log.append(entry)
        if self._free == 0:
            return  # no buffer queued: uvcvideo drops the frame (the sequence still counts it)
        self._free -= 1
        entry["delivered"] = True
        light = 1.0 if self.scene_light is None else float(self.scene_light(start))
        self._done.append((k, self._encode(self._pixels(k, units, exposure * light, wb))))

    def _auto_step(self, k: int, start: int) -> None:
        """One frame of the auto algorithms that are on: converge, and keep hunting a little."""
        hunt = -1.0 if k % 2 else 1.0
        if not self._manual(CID_EXPOSURE_ABSOLUTE, start):
            self._ae_exposure += 0.35 * (self.ae_target - self._ae_exposure)
            self._ae_exposure *= 1.0 + 0.004 * hunt
        if not self._manual(CID_WHITE_BALANCE_TEMPERATURE, start):
            self._awb_k += 0.35 * (self.awb_target - self._awb_k) + 8.0 * hunt
        if (CID_FOCUS_ABSOLUTE in self._values and not self._manual(CID_FOCUS_ABSOLUTE, start)
                and not self._manual(CID_FOCUS_ABSOLUTE)):
            # Continuous AF hunting around a point every few frames (while it is still on: this
            # frame may be completed after AF was switched off).
            if k % 4 == 0:
                self._move_motor(self._af_center + (12.0 if (k // 4) % 2 else -12.0), start)

    def _pixels(self, k: int, units: float, exposure: float, wb_k: float) -> np.ndarray:
        w, h = self._format.width, self._format.height
        key = (round(self.lens_dpt(units), 4), (w, h))
        base = self._render_cache.get(key)
        if base is None:
            if len(self._render_cache) > 256:
                self._render_cache.clear()
            base = np.asarray(self._render_fn(key[0], (w, h)), dtype=np.float32)
            self._render_cache[key] = base
        img = base * (exposure / self.ae_target)
        r = (wb_k / self.awb_target) ** 0.5
        img = img * np.array([r, 1.0, 1.0 / r], dtype=np.float32)
        if self.noise_dn > 0:
            rng = np.random.default_rng((self._rng_seed, k))
            img = img + rng.normal(0.0, self.noise_dn, img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def _encode(self, rgb: np.ndarray) -> bytes:
        if self._fourcc == "YUYV":
            return cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_YUYV).tobytes()
        ok, jpeg = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        return jpeg.tobytes()

    def _read(self, timeout: float | None):
        if not self._streaming:
            raise OSError(errno.EINVAL, "Invalid argument")  # DQBUF before STREAMON
        self._produce()
        if not self._done:
            if self.stalled or self.unplugged:
                if timeout is None:
                    raise RuntimeError("emulator: a read without timeout on a device that sends "
                                       "no frames would block for ever")
                self._now += int(round(timeout * 1e9))
                return None
            t_next = self._frame_start(self._next_slot + 1)
            if timeout is not None and t_next - self._now > timeout * 1e9:
                self._now += int(round(timeout * 1e9))
                self._produce()
                return None
            self._now = t_next
            self._produce()
        k, data = self._done.pop(0)
        self._free += 1  # linuxpy queues the buffer again as soon as its bytes are copied
        entry = self.frame(k)
        entry["dequeued_ns"] = self._now
        stamp = entry["timestamp_ns"]
        if not self.timestamp_flags & BUF_FLAG_TIMESTAMP_MONOTONIC:
            stamp = self._now + 1_700_000_000 * 10**9  # the host's wall clock at the read
        return EmulatedFrame(data, self._format, stamp, k, self.timestamp_flags, k % self._buffers)


_BANDED: dict[tuple[int, int], Callable[[float], np.ndarray]] = {}


def _banded_render(dpt: float, size: tuple[int, int]) -> np.ndarray:
    """Three texture bands sharp at 1.5, 4.5 and 8.5 dpt, so some part of the picture changes
    wherever the lens is (focusd.drivers.sim.camera.banded_depth_render)."""
    from focusd.drivers.sim.camera import banded_depth_render

    fn = _BANDED.get(size)
    if fn is None:
        fn = _BANDED[size] = banded_depth_render([1.5, 4.5, 8.5], size, blur_px_per_dpt=1.5)
    return fn(dpt)
