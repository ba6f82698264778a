"""The two driver interfaces: :class:`Camera` (pixels + focus) and :class:`FocusActuator` (focus only).

gpiozero-style split: these classes are the *devices* (the behaviour focusd relies on: range checks,
open/closed state, context management, one error vocabulary); each backend module supplies the
hardware-specific hooks (``_open``, ``_close``, ``_request_lens_position``, ``_next_frame``...) and, below
them, an injectable device layer (a Picamera2 object, an OpenCV capture, a serial port URL), so the same
driver code runs against real hardware and against the simulations in :mod:`focusd.drivers.sim`.

Units: lens positions in dioptres (1/m, 0 = infinity, libcamera's ``LensPosition``), times in ns / us.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from focusd.drivers.errors import DriverError, FocusRangeError

# Positions closer than this (dpt) are the same position: below any lens's repeatability.
POSITION_TOLERANCE_DPT = 1e-6


@dataclass(frozen=True)
class FocusRange:
    """The lens positions a device can reach, in dioptres.

    ``near_dpt`` is the closest focus (largest dioptres), ``far_dpt`` the farthest (smallest; 0 means
    infinity). Always ``near_dpt >= far_dpt >= 0``.
    """

    near_dpt: float
    far_dpt: float

    def __post_init__(self):
        near, far = float(self.near_dpt), float(self.far_dpt)
        if not (math.isfinite(near) and math.isfinite(far)) or far < 0 or near < far:
            raise ValueError(
                f"FocusRange needs finite near_dpt >= far_dpt >= 0 (dioptres), got near_dpt={near}, "
                f"far_dpt={far}"
            )
        object.__setattr__(self, "near_dpt", near)
        object.__setattr__(self, "far_dpt", far)

    @property
    def span_dpt(self) -> float:
        return self.near_dpt - self.far_dpt

    def contains(self, position_dpt: float, *, tolerance_dpt: float = POSITION_TOLERANCE_DPT) -> bool:
        return self.far_dpt - tolerance_dpt <= position_dpt <= self.near_dpt + tolerance_dpt

    def clamp(self, position_dpt: float) -> float:
        return min(max(float(position_dpt), self.far_dpt), self.near_dpt)

    def check(self, position_dpt: float, *, device: str) -> float:
        """Return ``position_dpt`` as a float, or raise :class:`FocusRangeError` naming ``device``."""
        p = float(position_dpt)
        if not math.isfinite(p) or not self.contains(p):
            raise FocusRangeError(
                f"{device}: lens position {p} dpt is outside the focus range "
                f"{self.far_dpt:g}..{self.near_dpt:g} dpt (0 = infinity; "
                f"nearest focus {_distance_text(self.near_dpt)}); pick a position inside it"
            )
        return self.clamp(p)


def _distance_text(dpt: float) -> str:
    return "infinity" if dpt <= 0 else f"{1000.0 / dpt:.0f} mm"


@dataclass(frozen=True)
class Capabilities:
    """What a device can do, so the sweep engine can plan without knowing the backend.

    * ``pixels``: False for a focus actuator.
    * ``reports_lens_position``: the device reports where the lens is (per frame for cameras).
    * ``lens_lag_frames``: how many frames the pixels trail the reported position (> 0: the report runs
      ahead of the pixels, as on the Camera Module 3); the driver already corrects
      :attr:`Frame.lens_position_dpt` by it.
    * ``lens_slew_dpt_per_frame``: how far the lens moves per frame at most (None: unknown/instant).
    * ``frame_rate_fps``: nominal frame rate (None for an actuator).
    * ``autofocus``: has a contrast-AF scan (:meth:`Camera.autofocus_scan`).
    * ``position_units``: "dpt", or "raw" when the lens position is in device units without calibration.
    * ``control_latency_frames``: frames between a lens request and the first frame that reports it
      (libcamera: the requests already queued ahead of the one carrying the control).
    """

    pixels: bool = True
    reports_lens_position: bool = True
    lens_lag_frames: int = 0
    lens_slew_dpt_per_frame: float | None = None
    frame_rate_fps: float | None = None
    autofocus: bool = False
    position_units: str = "dpt"
    control_latency_frames: int = 0


@dataclass
class Frame:
    """One captured frame. ``pixels`` is owned by the frame (copied out of device buffers).

    ``lens_position_dpt`` is the position in effect during the exposure (lag-corrected by the driver);
    ``lens_position_requested_dpt`` what was asked for; ``lens_position_reported_dpt`` what the device
    said in this frame's metadata (None when it does not report).
    """

    pixels: np.ndarray
    lens_position_dpt: float | None
    lens_position_requested_dpt: float | None = None
    lens_position_reported_dpt: float | None = None
    timestamp_ns: int = 0
    sensor_timestamp_ns: int | None = None
    exposure_us: float | None = None
    analogue_gain: float | None = None
    f_number: float | None = None
    colour_gains: tuple[float, float] | None = None
    motor_steps: int | None = None
    #: The sensor's frame sequence number (counts every sensor frame, delivered or dropped).
    sequence: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def option_group(cls, value: Any, name: str, device: str):
    """An option group of a driver: an instance of the dataclass ``cls``, or a mapping of its
    fields (a TOML table). A wrong field is a ValueError naming ``device``, the group and its
    fields."""
    if isinstance(value, cls):
        return value
    if isinstance(value, dict):
        try:
            return cls(**value)
        except TypeError as exc:
            fields = ", ".join(f.name for f in dataclasses.fields(cls))
            raise ValueError(f"{device}: {name}: {exc}; its fields are {fields}") from None
    raise ValueError(f"{device}: {name} must be a table of {cls.__name__} fields")


class _Device(ABC):
    """Open/closed state, context manager and the focus range check shared by both interfaces."""

    #: The registry name ("sim", "picamera2", "serial"...), used in messages.
    driver_name: str = "device"

    def __init__(self):
        self._is_open = False

    @property
    def name(self) -> str:
        """Human-readable device name for error messages (backend + port/number)."""
        return self.driver_name

    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self):
        """Open the device (idempotent) and return self."""
        if not self._is_open:
            self._open()
            self._is_open = True
        return self

    def close(self) -> None:
        """Release the device (idempotent; safe after a failure)."""
        if self._is_open:
            self._is_open = False
            self._close()

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _check_open(self) -> None:
        if not self._is_open:
            raise DriverError(f"{self.name}: device is not open; call open() or use it in a with block")

    @property
    @abstractmethod
    def focus_range(self) -> FocusRange:
        """The reachable lens positions (dioptres)."""

    @property
    @abstractmethod
    def capabilities(self) -> Capabilities: ...

    @abstractmethod
    def _open(self) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...


class Camera(_Device):
    """A camera with a focusable lens.

    Use::

        with open_camera("sim", scene="layers") as cam:
            cam.set_lens_position(2.0)
            frame = cam.capture_frame(timeout_s=1.0)

    ``set_lens_position`` only *requests* a position: it takes effect as the device allows (control
    latency, lens slew); every :class:`Frame` records the position actually in effect. A camera paired
    with a :class:`FocusActuator` (``focus=...`` in the sweep engine) may have a fixed lens.
    """

    driver_name = "camera"

    @property
    @abstractmethod
    def frame_shape(self) -> tuple[int, int, int]:
        """(H, W, C) of the frames :meth:`capture_frame` returns."""

    @property
    @abstractmethod
    def frame_dtype(self) -> np.dtype: ...

    @property
    def color(self) -> str:
        """Encoding of the pixels: "srgb" (display-referred, what ISPs deliver) or "linear"."""
        return "srgb"

    @abstractmethod
    def camera_info(self) -> dict[str, Any]:
        """Optics and sensor facts for the stack: model, focal_length_mm, f_number, pixel_pitch_mm,
        width, height (None where unknown) and ``extra``. Keys match ``focusd.pipeline.stack.CameraInfo``."""

    def set_lens_position(self, position_dpt: float) -> None:
        """Request a lens position (dioptres); raises FocusRangeError outside :attr:`focus_range`."""
        self._check_open()
        self._request_lens_position(self.focus_range.check(position_dpt, device=self.name))

    def capture_frame(self, *, timeout_s: float = 5.0) -> Frame:
        """The next frame; raises DriverTimeout when none arrives within ``timeout_s``."""
        self._check_open()
        return self._next_frame(timeout_s)

    def lock_exposure(self) -> dict[str, Any]:
        """Freeze exposure, gain, white balance and frame duration at their current (converged)
        values for a sweep, so slices differ only in focus. Returns the frozen values."""
        self._check_open()
        return self._lock_exposure()

    def autofocus_scan(self, *, timeout_s: float = 10.0) -> list[Frame]:
        """Run one contrast-AF cycle and return every frame of the scan (with reported positions)."""
        self._check_open()
        if not self.capabilities.autofocus:
            raise DriverError(f"{self.name}: this camera has no autofocus scan; plan a sweep instead")
        return self._autofocus_scan(timeout_s)

    def _lock_exposure(self) -> dict[str, Any]:
        return {}

    def _autofocus_scan(self, timeout_s: float) -> list[Frame]:  # pragma: no cover - capability gate
        raise NotImplementedError

    @abstractmethod
    def _request_lens_position(self, position_dpt: float) -> None: ...

    @abstractmethod
    def _next_frame(self, timeout_s: float) -> Frame: ...


class FocusActuator(_Device):
    """A focus motor or macro rail: the focus half of a camera, paired with any camera.

    :meth:`move_to` blocks until the move has finished (and settled) and returns the position reached;
    :attr:`position_dpt` / :attr:`motor_steps` say where the actuator is now.
    """

    driver_name = "focus"

    def move_to(self, position_dpt: float, *, timeout_s: float = 30.0) -> float:
        """Move to ``position_dpt`` (dioptres), wait until done, return the position reached."""
        self._check_open()
        return self._move_to(self.focus_range.check(position_dpt, device=self.name), timeout_s)

    @property
    @abstractmethod
    def position_dpt(self) -> float | None:
        """Current focus position in dioptres (None before the first move/homing)."""

    @property
    def motor_steps(self) -> int | None:
        """Current motor position in steps, when the actuator counts steps."""
        return None

    @property
    def capabilities(self) -> Capabilities:
        return Capabilities(pixels=False, reports_lens_position=True)

    def release(self) -> None:
        """Idle the actuator between sweeps (de-energise a stepper's coils, where the device
        lets go of them on request); the next move takes it up again. Default: nothing."""

    @abstractmethod
    def _move_to(self, position_dpt: float, timeout_s: float) -> float: ...


class TableCalibration:
    """Device focus units <-> dioptres by linear interpolation in a monotonic table.

    For lenses whose position is in device units (V4L2 ``focus_absolute``, motor steps): measure a few
    (units, dpt) pairs, e.g. by focusing on targets at known distances, and interpolate between them.
    Positions outside the table raise FocusRangeError: extrapolating a lens curve is a guess.
    """

    def __init__(self, units, dpt, *, name: str = "calibration"):
        u = np.asarray(units, dtype=np.float64)
        p = np.asarray(dpt, dtype=np.float64)
        if u.ndim != 1 or u.shape != p.shape or u.size < 2:
            raise ValueError(f"{name}: needs >= 2 (units, dpt) pairs of equal length")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(p))) or np.any(p < 0):
            raise ValueError(f"{name}: units and dioptres must be finite, dioptres >= 0")
        order = np.argsort(u)
        u, p = u[order], p[order]
        dp = np.diff(p)
        if np.any(np.diff(u) <= 0) or not (np.all(dp > 0) or np.all(dp < 0)):
            raise ValueError(
                f"{name}: the table must be strictly monotonic (one dioptre value per unit value)"
            )
        self.name = name
        self.units = u
        self.dpt = p
        self._rising = bool(dp[0] > 0)

    @classmethod
    def from_mapping(cls, data: dict[str, Any], *, name: str = "calibration") -> TableCalibration:
        """From ``{"units": [...], "dpt": [...]}`` (or ``{"points": [[units, dpt], ...]}``)."""
        if "points" in data:
            pts = np.asarray(data["points"], dtype=np.float64)
            return cls(pts[:, 0], pts[:, 1], name=name)
        return cls(data["units"], data["dpt"], name=name)

    @property
    def focus_range(self) -> FocusRange:
        return FocusRange(float(self.dpt.max()), float(self.dpt.min()))

    def to_dpt(self, units: float) -> float:
        return float(np.interp(units, self.units, self.dpt))

    def to_units(self, dpt: float) -> float:
        self.focus_range.check(dpt, device=self.name)
        if self._rising:
            return float(np.interp(dpt, self.dpt, self.units))
        return float(np.interp(dpt, self.dpt[::-1], self.units[::-1]))


class RailGeometry:
    """A focus rail (or motorised focus) as a travel in mm <-> plane of focus in dioptres.

    ``mode="rail"``: the rail carries the whole camera, focused at a fixed ``focus_distance_mm`` in front
    of the lens. At rail position ``z`` mm (positive = towards the subject) the plane of focus lies
    ``focus_distance_mm + z`` from where the lens is at z = 0, so P = 1000 / (focus_distance_mm + z),
    in dioptres measured from the rail-zero position (the magnification also changes: alignment must
    handle scale, as it does for focus breathing).

    ``mode="sensor"``: the motor moves the lens against the sensor (z = extension beyond infinity focus,
    mm); thin lens: S = f + z, P = 1000 (1/f - 1/S).
    """

    def __init__(self, *, travel_mm: tuple[float, float], mode: str = "rail",
                 focus_distance_mm: float | None = None, focal_length_mm: float | None = None):
        lo, hi = (float(v) for v in travel_mm)
        if not lo < hi:
            raise ValueError(f"travel_mm must be (min, max) with min < max, got {travel_mm}")
        if mode == "rail":
            if not focus_distance_mm or focus_distance_mm <= 0:
                raise ValueError("rail geometry needs focus_distance_mm > 0 (lens to plane of focus)")
            if focus_distance_mm + lo <= 0:
                raise ValueError("rail travel would put the plane of focus behind the lens")
        elif mode == "sensor":
            if not focal_length_mm or focal_length_mm <= 0 or lo < 0:
                raise ValueError("sensor geometry needs focal_length_mm > 0 and travel_mm >= 0")
        else:
            raise ValueError(f"mode must be 'rail' or 'sensor', got {mode!r}")
        self.mode = mode
        self.travel_mm = (lo, hi)
        self.focus_distance_mm = focus_distance_mm
        self.focal_length_mm = focal_length_mm

    def to_dpt(self, z_mm: float) -> float:
        if self.mode == "rail":
            return 1000.0 / (self.focus_distance_mm + z_mm)
        f = self.focal_length_mm
        return 1000.0 * z_mm / (f * (f + z_mm))

    def to_mm(self, dpt: float) -> float:
        self.focus_range.check(dpt, device="rail geometry")
        if self.mode == "rail":
            return 1000.0 / dpt - self.focus_distance_mm
        f = self.focal_length_mm
        # P = 1000 (1/f - 1/S), S = f + z  ->  z = f^2 P / (1000 - f P)
        return f * f * dpt / (1000.0 - f * dpt)

    @property
    def focus_range(self) -> FocusRange:
        a, b = self.to_dpt(self.travel_mm[0]), self.to_dpt(self.travel_mm[1])
        return FocusRange(max(a, b), min(a, b))


def measure_lens_lag(camera: Camera, *, frames: int | None = None, timeout_s: float = 5.0,
                     threshold_dn: float = 0.5) -> int:
    """Frames by which the pixels trail the lens position the camera reports, measured from pixels.

    Settles the lens at the far end, requests the near end, and compares the first frame whose
    *reported* position moved with the first frame whose *pixels* changed (mean absolute difference
    to the previous frame above ``threshold_dn`` and above the settled frames' own noise). Needs a
    textured scene whose sharpness differs between the ends of the range. Leaves the lens at the near
    end. Raises DriverError when neither change is seen.
    """
    rng = camera.focus_range
    caps = camera.capabilities
    if frames is None:
        slew = caps.lens_slew_dpt_per_frame
        frames = (int(math.ceil(rng.span_dpt / slew)) if slew else 1) + 12
    camera.set_lens_position(rng.far_dpt)
    settled = [camera.capture_frame(timeout_s=timeout_s) for _ in range(frames)]
    noise = float(np.mean(np.abs(settled[-1].pixels.astype(np.float32) - settled[-2].pixels)))
    camera.set_lens_position(rng.near_dpt)
    previous = settled[-1]
    first_report = first_pixels = None
    for k in range(frames):
        frame = camera.capture_frame(timeout_s=timeout_s)
        # Counted in sensor frames where the driver knows them: a slow consumer loses frames.
        seq = frame.sequence if frame.sequence is not None else k
        if first_report is None and frame.lens_position_reported_dpt is not None and abs(
            frame.lens_position_reported_dpt - (previous.lens_position_reported_dpt or 0.0)
        ) > POSITION_TOLERANCE_DPT:
            first_report = seq
        diff = float(np.mean(np.abs(frame.pixels.astype(np.float32) - previous.pixels)))
        if first_pixels is None and diff > max(threshold_dn, 3.0 * noise):
            first_pixels = seq
        previous = frame
    if first_report is None or first_pixels is None:
        raise DriverError(
            f"{camera.name}: could not measure the lens lag (report changed: {first_report is not None}, "
            f"pixels changed: {first_pixels is not None}); point the camera at a textured scene"
        )
    return max(first_pixels - first_report, 0)
