"""UVC webcams with a focus motor (V4L2 ``focus_absolute``) through OpenCV's V4L2 backend.

Focus units are device-specific (0..255, 0..1023...) and the position cannot be read back (the control
echoes what was set, not where the motor is). So:

* a :class:`~focusd.drivers.base.TableCalibration` (units -> dioptres, measured on targets at known
  distances) maps dioptres to units; without one the driver works in raw units, every frame records
  ``lens_position_dpt=None`` with the units in ``extra["focus_absolute"]``, and the camera info says so;
* settling is judged from the pixels: after a move, frames are dropped until two consecutive frames
  differ by less than the static noise (measured at open), within ``max_settle_frames``.

The device layer (:class:`OpenCVV4L2Device`) is small and injectable; tests give a fake one that models
a UVC motor (speed, device units, a non-linear lens curve, autofocus that must be switched off).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from focusd.drivers.base import Camera, Capabilities, FocusRange, Frame, TableCalibration
from focusd.drivers.errors import DriverError, DriverTimeout


class V4L2DeviceLayer(Protocol):
    """The few calls the driver needs from a V4L2 capture device."""

    def open(self) -> None: ...
    def set(self, prop: str, value: float) -> bool: ...
    def get(self, prop: str) -> float: ...
    def read(self) -> tuple[bool, np.ndarray | None]: ...
    def release(self) -> None: ...


class OpenCVV4L2Device:
    """cv2.VideoCapture with the V4L2 backend. Properties by name: "autofocus", "focus", "width",
    "height", "fps", "exposure", "auto_exposure", "buffersize"."""

    def __init__(self, device: int | str = 0):
        self.device = device
        self._cap = None

    def _prop(self, name: str) -> int:
        import cv2

        return {
            "autofocus": cv2.CAP_PROP_AUTOFOCUS,
            "focus": cv2.CAP_PROP_FOCUS,
            "width": cv2.CAP_PROP_FRAME_WIDTH,
            "height": cv2.CAP_PROP_FRAME_HEIGHT,
            "fps": cv2.CAP_PROP_FPS,
            "exposure": cv2.CAP_PROP_EXPOSURE,
            "auto_exposure": cv2.CAP_PROP_AUTO_EXPOSURE,
            "buffersize": cv2.CAP_PROP_BUFFERSIZE,
        }[name]

    def open(self) -> None:
        import cv2

        self._cap = cv2.VideoCapture(self.device, cv2.CAP_V4L2)
        if not self._cap.isOpened():
            raise DriverError(
                f"v4l2 camera {self.device}: cannot open; check `v4l2-ctl --list-devices` and that "
                "you are in the video group"
            )

    def set(self, prop: str, value: float) -> bool:
        return bool(self._cap.set(self._prop(prop), value))

    def get(self, prop: str) -> float:
        return float(self._cap.get(self._prop(prop)))

    def read(self):
        ok, frame = self._cap.read()
        # OpenCV delivers B, G, R: turn into R, G, B owned by the frame.
        return ok, (None if frame is None else np.ascontiguousarray(frame[..., ::-1]))

    def release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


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
    """A UVC webcam with ``focus_absolute``.

    Parameters
    ----------
    device : int or str
        /dev/videoN index or path.
    size : (width, height)
    calibration : TableCalibration, mapping or JSON path, optional
        focus_absolute units -> dioptres; without it, positions are raw units (see module docstring).
    focus_units_range : (min, max)
        The device's focus_absolute range (``v4l2-ctl -L``), used without a calibration.
    max_settle_frames : int
        Frames allowed for the motor to settle after a move.
    device_layer : V4L2DeviceLayer, optional
        Injected device (tests); default :class:`OpenCVV4L2Device`.
    """

    driver_name = "v4l2"

    def __init__(self, device: int | str = 0, *, size: tuple[int, int] = (640, 480),
                 calibration: Any = None, focus_units_range: tuple[float, float] = (0, 255),
                 max_settle_frames: int = 60, stable_frames: int = 3, f_number: float | None = None,
                 focal_length_mm: float | None = None, pixel_pitch_mm: float | None = None,
                 device_layer: V4L2DeviceLayer | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns):
        super().__init__()
        self._clock_ns = clock_ns
        self.device = device
        self._size = (int(size[0]), int(size[1]))
        self._calibration = load_calibration(calibration)
        self._units_range = (float(focus_units_range[0]), float(focus_units_range[1]))
        self._max_settle = int(max_settle_frames)
        self._stable_frames = int(stable_frames)
        self._optics = (focal_length_mm, f_number, pixel_pitch_mm)
        self._dev = device_layer
        self._target_units: float | None = None
        self._requested: float | None = None
        self._settled = True
        self._stable_count = 0
        self._previous: np.ndarray | None = None
        self._since_move = 0
        self._frame_index = 0
        self._noise_dn = 0.0

    @property
    def name(self) -> str:
        return f"v4l2 camera {self.device}"

    @property
    def raw_units(self) -> bool:
        return self._calibration is None

    def _open(self) -> None:
        if self._dev is None:
            self._dev = OpenCVV4L2Device(self.device)
        self._dev.open()
        self._dev.set("width", self._size[0])
        self._dev.set("height", self._size[1])
        self._dev.set("buffersize", 1)  # old buffered frames would show the lens before the move
        if not self._dev.set("autofocus", 0):
            self._dev.release()
            raise DriverError(
                f"{self.name}: could not switch autofocus off; this camera may have no focus motor "
                "(check `v4l2-ctl -d {self.device} -L` for focus_absolute)"
            )
        # Static noise floor: two frames without moving.
        a, b = self._read(5.0), self._read(5.0)
        if a.shape != self.frame_shape:
            self._dev.release()
            raise DriverError(
                f"{self.name}: delivers {a.shape[1]}x{a.shape[0]} frames, not the requested "
                f"{self._size[0]}x{self._size[1]}; pick a size the camera supports (v4l2-ctl --list-formats-ext)"
            )
        self._noise_dn = float(np.mean(np.abs(a.astype(np.float32) - b)))
        self._previous = b

    def _close(self) -> None:
        if self._dev is not None:
            self._dev.release()

    @property
    def focus_range(self) -> FocusRange:
        if self._calibration is not None:
            return self._calibration.focus_range
        lo, hi = self._units_range
        return FocusRange(hi, lo)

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
        extra: dict[str, Any] = {"driver": "v4l2", "device": str(self.device)}
        if self.raw_units:
            extra["focus_units"] = (
                "raw focus_absolute units (no calibration): lens_position_dpt unknown, see each "
                "frame's focus_absolute"
            )
        else:
            extra["focus_calibration"] = {"units": self._calibration.units.tolist(),
                                          "dpt": self._calibration.dpt.tolist()}
        return {"model": f"V4L2 {self.device}", "focal_length_mm": f, "f_number": n,
                "pixel_pitch_mm": pitch, "width": self._size[0], "height": self._size[1],
                "extra": extra}

    def _read(self, timeout_s: float) -> np.ndarray:
        ok, pixels = self._dev.read()
        if not ok or pixels is None:
            raise DriverTimeout(f"{self.name}: no frame (read failed); check the USB connection")
        return pixels

    def _request_lens_position(self, position: float) -> None:
        units = position if self.raw_units else self._calibration.to_units(position)
        units = float(round(units))  # focus_absolute is an integer control
        if not self._dev.set("focus", units):
            raise DriverError(f"{self.name}: the camera refused focus_absolute={units:g}")
        self._requested = position
        self._target_units = units
        self._settled = False
        self._stable_count = 0
        self._since_move = 0

    def _next_frame(self, timeout_s: float) -> Frame:
        pixels = self._read(timeout_s)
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
                self._settled = True
            elif self._since_move >= self._max_settle:
                raise DriverError(
                    f"{self.name}: picture still changing {self._max_settle} frames after moving to "
                    f"focus_absolute={self._target_units:g}; is the scene moving or auto exposure on?"
                )
        self._previous = pixels
        units = self._target_units
        position = None
        if self._settled and units is not None and not self.raw_units:
            position = self._requested
        extra: dict[str, Any] = {"settled": self._settled, "frame_index": self._frame_index}
        if units is not None:
            extra["focus_absolute"] = units
        return Frame(pixels=pixels, lens_position_dpt=position,
                     lens_position_requested_dpt=None if self.raw_units else self._requested,
                     lens_position_reported_dpt=None, timestamp_ns=int(self._clock_ns()), extra=extra)
