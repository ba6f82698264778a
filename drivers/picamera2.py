"""Raspberry Pi cameras through picamera2/libcamera (Camera Module 3, Arducam motorised-focus lenses).

* Manual focus: ``AfMode`` manual and ``LensPosition`` (dioptres, libcamera's own unit) inside
  ``camera_controls["LensPosition"]``.
* For a sweep, exposure, gain, white balance and frame duration are frozen from converged auto values
  (:meth:`lock_exposure`), so slices differ only in focus.
* Every frame: ``capture_request()``, pixels copied out with ``request.make_array("main")``, metadata
  read, and the request released at once, so the buffer queue never runs dry. A ``capture_request``
  that times out leaves its job queued in picamera2 (``dispatch_functions``); the driver calls
  ``cancel_all_and_flush()`` so a late completion is not handed to nobody and its buffer lost.
* picamera2 keeps only the newest completed request, so a consumer slower than the sensor loses
  frames. Each frame is therefore identified by its sensor sequence number (libcamera
  ``FrameMetadata.sequence`` of its buffer), not by counting captures.
* The Camera Module 3's VCM moves at most 1.5 dpt per frame (``max_slew`` of the imx708 tuning) and
  the reported ``LensPosition`` is the commanded value, which runs ahead of the pixels. The lag
  (frames) is measured at open from the pixels (:func:`~focusd.drivers.base.measure_lens_lag`)
  unless given, and each frame records the position reported by sensor frame ``sequence - lag``.
* ``create_video_configuration`` fixes video at 30 fps (``FrameDurationLimits`` 33333 us) unless told
  otherwise: the driver passes the sensor mode's own limits so a sweep runs at the mode's rate.
* ``--from-autofocus``: :meth:`autofocus_scan` triggers one AF cycle (``AfMode`` auto, ``AfRange``
  full, ``AfSpeed`` normal, ``AfTrigger`` start) and returns every frame of the cycle with its
  position. On the Camera Module 3 that is a phase-detect jump to focus (a few frames near it), or,
  without phase data, rpi's contrast scan.

picamera2 is imported only when this backend is opened. Tests inject
:class:`focusd.drivers.sim.libcamera_emu.EmulatedPicamera2` through ``picamera2_factory``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from focusd.drivers.base import Camera, Capabilities, FocusRange, Frame, measure_lens_lag
from focusd.drivers.errors import DriverError, DriverTimeout

# libcamera enum values (src/libcamera/control_ids_core.yaml).
AF_MODE_MANUAL, AF_MODE_AUTO = 0, 1
AF_TRIGGER_START = 0
AF_RANGE_FULL, AF_SPEED_NORMAL = 2, 0
AF_STATE_IDLE, AF_STATE_SCANNING, AF_STATE_FOCUSED, AF_STATE_FAILED = 0, 1, 2, 3
AE_STATE_CONVERGED = 2

# Camera Module 3 (IMX708) lens: f = 4.74 mm, f/1.8.
CM3_FOCAL_LENGTH_MM = 4.74
CM3_F_NUMBER = 1.8


def _import_picamera2():
    try:
        from picamera2 import Picamera2
    except ImportError as exc:
        raise DriverError(
            "picamera2 camera: the picamera2 module is not installed. On Raspberry Pi OS install "
            "python3-picamera2 with apt and make the venv with --system-site-packages (it needs the "
            "system's libcamera bindings), then `pip install -e '.[pi]'`"
        ) from exc
    return Picamera2


class Picamera2Camera(Camera):
    """A libcamera camera through picamera2.

    Parameters
    ----------
    camera_num : int
    size : (width, height)
        Main stream size (e.g. 4608x2592 at ~14 fps, 2304x1296 at ~56 fps, 1536x864 at ~120 fps on CM3).
    lens_lag_frames : int, optional
        Frames the pixels trail the reported LensPosition; measured at open when None.
    focal_length_mm, f_number : float
        Lens facts for the stack (defaults: Camera Module 3).
    buffer_count : int
    frame_duration_us : int, optional
        Fixed frame duration for the sweep (default: the converged one).
    picamera2_factory : callable(camera_num) -> Picamera2-like, optional
        Injected device layer (the emulator in tests).
    """

    driver_name = "picamera2"

    def __init__(
        self,
        camera_num: int = 0,
        *,
        size: tuple[int, int] = (2304, 1296),
        lens_lag_frames: int | None = None,
        focal_length_mm: float = CM3_FOCAL_LENGTH_MM,
        f_number: float = CM3_F_NUMBER,
        buffer_count: int = 4,
        frame_duration_us: int | None = None,
        ae_settle_frames: int = 30,
        af_max_frames: int = 200,
        picamera2_factory: Callable[[int], Any] | None = None,
    ):
        super().__init__()
        self.camera_num = int(camera_num)
        self._size = (int(size[0]), int(size[1]))
        self._lag_arg = lens_lag_frames
        self._lag = 0 if lens_lag_frames is None else int(lens_lag_frames)
        self._focal_length_mm = float(focal_length_mm)
        self._f_number = float(f_number)
        self._buffer_count = int(buffer_count)
        self._frame_duration_us = frame_duration_us
        self._ae_settle_frames = ae_settle_frames
        self._af_max_frames = af_max_frames
        self._factory = picamera2_factory
        self._cam = None
        self._reported: dict[int, float] = {}  # sensor sequence -> reported LensPosition
        self._requested: float | None = None
        self._locked: dict[str, Any] = {}

    @property
    def name(self) -> str:
        return f"picamera2 camera {self.camera_num}"

    # ----------------------------------------------------------------------- device
    def _open(self) -> None:
        factory = self._factory or _import_picamera2()
        try:
            cam = factory(self.camera_num)
        except (RuntimeError, IndexError, OSError) as exc:
            raise DriverError(
                f"{self.name}: cannot open ({exc}); check the ribbon cable, `rpicam-hello --list-cameras`"
                " and that no other process holds the camera"
            ) from exc
        self._cam = cam
        if "LensPosition" not in cam.camera_controls:
            cam.close()
            raise DriverError(
                f"{self.name}: this camera has no LensPosition control (fixed-focus module?); use a "
                "Camera Module 3 / motorised lens, or pair a focus motor (--focus-port)"
            )
        # Without its own limits a video configuration is capped at 30 fps.
        lo, hi, _ = cam.camera_controls.get("FrameDurationLimits", (None, None, None))
        limits = {} if lo is None else {"FrameDurationLimits": (int(lo), int(hi))}
        if self._frame_duration_us is not None:
            limits = {"FrameDurationLimits": (int(self._frame_duration_us),) * 2}
        config = cam.create_video_configuration(
            main={"size": self._size, "format": "RGB888"}, buffer_count=self._buffer_count,
            controls=limits,
        )
        cam.configure(config)
        if self._frame_duration_us is not None and lo is not None:
            # libcamera clamps a frame duration outside the mode's limits without a word.
            lo, hi, _ = cam.camera_controls["FrameDurationLimits"]
            if not lo <= self._frame_duration_us <= hi:
                cam.close()
                raise DriverError(
                    f"{self.name}: frame_duration_us={self._frame_duration_us} is outside what the "
                    f"{self._size[0]}x{self._size[1]} sensor mode allows ({lo}..{hi} us); choose a "
                    "duration in that range or leave it unset"
                )
        cam.start()
        self._reported.clear()
        cam.set_controls({"AfMode": AF_MODE_MANUAL})
        if self._lag_arg is None:
            self._is_open = True  # measure_lens_lag drives the public API
            try:
                self._lag = measure_lens_lag(self)
            finally:
                self._is_open = False

    def _close(self) -> None:
        if self._cam is not None:
            cam, self._cam = self._cam, None
            try:
                cam.stop()
            finally:
                cam.close()

    @property
    def focus_range(self) -> FocusRange:
        lo, hi, _ = self._cam.camera_controls["LensPosition"] if self._cam else (0.0, 15.0, None)
        return FocusRange(float(hi), float(lo))

    @property
    def capabilities(self) -> Capabilities:
        return Capabilities(
            pixels=True,
            reports_lens_position=True,
            lens_lag_frames=self._lag,
            lens_slew_dpt_per_frame=1.5,
            frame_rate_fps=None,
            autofocus=True,
            # A control rides on the next recycled request, behind the ones already queued.
            control_latency_frames=self._buffer_count + 1,
        )

    @property
    def lens_lag_frames(self) -> int:
        return self._lag

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (self._size[1], self._size[0], 3)

    @property
    def frame_dtype(self) -> np.dtype:
        return np.dtype(np.uint8)

    def camera_info(self) -> dict[str, Any]:
        props = self._cam.camera_properties if self._cam else {}
        pitch = None
        if "UnitCellSize" in props and "PixelArraySize" in props:
            # Output pixels cover the full array width (binned/scaled modes keep the field of view).
            pitch = props["UnitCellSize"][0] * 1e-6 * props["PixelArraySize"][0] / self._size[0]
        return {
            "model": props.get("Model"),
            "focal_length_mm": self._focal_length_mm,
            "f_number": self._f_number,
            "pixel_pitch_mm": pitch,
            "width": self._size[0],
            "height": self._size[1],
            "extra": {"driver": "picamera2", "camera_num": self.camera_num,
                      "lens_lag_frames": self._lag},
        }

    # ------------------------------------------------------------------------ frames
    def _capture(self, timeout_s: float) -> tuple[np.ndarray, dict[str, Any], int]:
        try:
            request = self._cam.capture_request(wait=timeout_s)
        except TimeoutError as exc:
            # The timed-out job stays queued; a late frame would be handed to it and never released.
            self._cam.cancel_all_and_flush()
            raise DriverTimeout(
                f"{self.name}: no frame within {timeout_s:g} s; check the camera cable and that the "
                "frame duration is shorter than the timeout"
            ) from exc
        try:
            array = request.make_array("main")
            metadata = request.get_metadata()
            sequence = int(next(iter(request.request.buffers.values())).metadata.sequence)
        finally:
            request.release()  # give the buffer back before any processing
        # "RGB888" is B, G, R in memory; the copy makes the frame own its pixels.
        return np.ascontiguousarray(array[..., 2::-1]), metadata, sequence

    def _in_effect(self, sequence: int) -> float | None:
        """The position reported by sensor frame ``sequence - lag``: what the glass did during
        ``sequence``. When that frame was dropped, its report is known only if the frames either
        side of it (that we saw) report the same position."""
        wanted = sequence - self._lag
        if wanted in self._reported:
            return self._reported[wanted]
        before = [s for s in self._reported if s < wanted]
        after = [s for s in self._reported if wanted < s <= sequence]
        if before and after:
            a, b = self._reported[max(before)], self._reported[min(after)]
            if abs(a - b) <= 1e-6:
                return a
        return None

    def _to_frame(self, pixels: np.ndarray, md: dict[str, Any], sequence: int) -> Frame:
        reported = md.get("LensPosition")
        if reported is not None:
            self._reported[sequence] = float(reported)
            for old in [s for s in self._reported if s < sequence - 64]:
                del self._reported[old]
        in_effect = self._in_effect(sequence)
        timestamp = int(md.get("SensorTimestamp", 0))
        gains = md.get("ColourGains")
        return Frame(
            pixels=pixels,
            lens_position_dpt=in_effect,
            lens_position_requested_dpt=self._requested,
            lens_position_reported_dpt=None if reported is None else float(reported),
            timestamp_ns=timestamp,
            sensor_timestamp_ns=timestamp,
            exposure_us=md.get("ExposureTime"),
            analogue_gain=md.get("AnalogueGain"),
            f_number=self._f_number,
            colour_gains=None if gains is None else (float(gains[0]), float(gains[1])),
            sequence=sequence,
            extra={k: md[k] for k in ("AfState", "FocusFoM", "FrameDuration", "AeState") if k in md},
        )

    def _next_frame(self, timeout_s: float) -> Frame:
        return self._to_frame(*self._capture(timeout_s))

    def _request_lens_position(self, position_dpt: float) -> None:
        self._requested = position_dpt
        self._cam.set_controls({"AfMode": AF_MODE_MANUAL, "LensPosition": float(position_dpt)})

    def _lock_exposure(self) -> dict[str, Any]:
        """Let AE/AWB converge (AeState converged, or exposure stable within 1% for 3 frames), then
        freeze. (libcamera 0.5 removed AeLocked; AeState is Idle once exposure and gain are manual.)"""
        # Through _next_frame, so the lens-position history used for lag correction stays complete.
        history: list[Frame] = []
        for _ in range(self._ae_settle_frames):
            frame = self._next_frame(5.0)
            history.append(frame)
            if frame.extra.get("AeState") == AE_STATE_CONVERGED:
                break
            if len(history) >= 3:
                e = [h.exposure_us for h in history[-3:]]
                if max(e) - min(e) <= 0.01 * max(e):
                    break
        last = history[-1]
        frame_duration = int(self._frame_duration_us or last.extra.get("FrameDuration", 33333))
        locked = {
            "AeEnable": False,
            "AwbEnable": False,
            "ExposureTime": int(last.exposure_us),
            "AnalogueGain": float(last.analogue_gain),
            "ColourGains": tuple(float(g) for g in (last.colour_gains or (1.0, 1.0))),
            "FrameDurationLimits": (frame_duration, frame_duration),
        }
        # Converged values can sit a rounding error outside the advertised limits: clamp into them.
        for key in ("ExposureTime", "AnalogueGain"):
            lo, hi, _ = self._cam.camera_controls.get(key, (None, None, None))
            if lo is not None:
                locked[key] = type(locked[key])(min(max(locked[key], lo), hi))
        self._cam.set_controls(locked)
        self._locked = locked
        # The lock rides on a request behind those already queued: wait until frames carry it, so
        # the next frame a caller keeps (an AF scan's first, say) is exposed with it.
        for _ in range(self.capabilities.control_latency_frames + 4):
            md_exposure = self._next_frame(5.0).exposure_us
            if md_exposure is not None and abs(md_exposure - locked["ExposureTime"]) <= 1:
                break
        return {"exposure_us": locked["ExposureTime"], "analogue_gain": locked["AnalogueGain"],
                "colour_gains": locked["ColourGains"], "frame_duration_us": frame_duration}

    def _autofocus_scan(self, timeout_s: float) -> list[Frame]:
        # Range and speed explicit: the tuning's defaults (normal range 0-12 dpt) would not cover
        # the lens range a sweep uses.
        controls = {"AfMode": AF_MODE_AUTO, "AfTrigger": AF_TRIGGER_START}
        for name, value in (("AfRange", AF_RANGE_FULL), ("AfSpeed", AF_SPEED_NORMAL)):
            if name in self._cam.camera_controls:
                controls[name] = value
        self._cam.set_controls(controls)
        frames: list[Frame] = []
        scanning_seen = False
        for _ in range(self._af_max_frames):
            frame = self._next_frame(timeout_s)
            frames.append(frame)
            state = frame.extra.get("AfState")
            scanning_seen |= state == AF_STATE_SCANNING
            if scanning_seen and state in (AF_STATE_FOCUSED, AF_STATE_FAILED):
                break
        else:
            raise DriverTimeout(f"{self.name}: AF scan did not finish within {self._af_max_frames} frames")
        self._cam.set_controls({"AfMode": AF_MODE_MANUAL})
        for frame in frames:
            frame.extra["af_state"] = {AF_STATE_FOCUSED: "focused", AF_STATE_FAILED: "failed"}.get(
                frame.extra.get("AfState"), "scanning")
        # Frames before the first lag-corrected position cannot be placed.
        return [f for f in frames if f.lens_position_dpt is not None]
