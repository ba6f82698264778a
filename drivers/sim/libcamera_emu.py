"""An emulated Picamera2 (libcamera, Camera Module 3 behaviour) for testing the picamera2 driver.

It implements the part of the Picamera2 API focusd uses, with libcamera's request semantics rather than
canned values:

* ``camera_properties`` (Model, PixelArraySize, UnitCellSize in nm) and ``camera_controls``
  (name -> (min, max, default)); ``create_video_configuration`` / ``create_still_configuration``,
  ``configure``, ``start``, ``stop``, ``close``;
* ``set_controls`` queues a control list that takes effect ``control_delay_frames`` frames later;
* a buffer pool of ``buffer_count``: ``capture_request(wait=timeout_s)`` hands out the next completed
  request holding a buffer until ``request.release()``; with every buffer held, no frame completes
  (the stall real code sees when it forgets to release);
* ``request.make_array("main")`` copies the pixels out ("RGB888" is B, G, R in memory, as in
  picamera2), ``request.get_metadata()`` gives LensPosition, ExposureTime, AnalogueGain, ColourGains,
  SensorTimestamp, FrameDuration, AfState, AfPauseState, FocusFoM, AeLocked;
* a VCM lens moving at most ``lens_slew_dpt_per_frame`` per frame whose reported ``LensPosition`` is the
  commanded value, running ``lens_lag_frames`` ahead of the glass (and so of the pixels);
* AE/AWB that converge over a few frames while enabled and freeze when disabled with manual values;
* ``AfMode`` auto + ``AfTrigger`` start: a contrast scan (coarse 1 dpt, fine 0.25 dpt, as rpi's AF)
  reported through AfState Scanning -> Focused.

Everything runs on a simulated frame clock; ``stop_after_frames`` makes frames stop arriving.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from focusd.drivers.sim.camera import (
    AF_CONTRAST_RATIO,
    AF_STEP_COARSE_DPT,
    AF_STEP_FINE_DPT,
    _parabolic_peak,
    contrast_figure_of_merit,
)

# libcamera enum values (controls.AfModeEnum, AfTriggerEnum, AfStateEnum).
AF_MODE_MANUAL, AF_MODE_AUTO, AF_MODE_CONTINUOUS = 0, 1, 2
AF_TRIGGER_START, AF_TRIGGER_CANCEL = 0, 1
AF_STATE_IDLE, AF_STATE_SCANNING, AF_STATE_FOCUSED, AF_STATE_FAILED = 0, 1, 2, 3

IMX708_PIXEL_ARRAY = (4608, 2592)
IMX708_UNIT_CELL_NM = (1400, 1400)


class EmulatedRequest:
    """A completed request: one buffer and its metadata until :meth:`release`."""

    def __init__(self, owner: EmulatedPicamera2, buffer_index: int, metadata: dict[str, Any]):
        self._owner = owner
        self._buffer_index = buffer_index
        self._metadata = metadata
        self.released = False

    def make_array(self, name: str = "main") -> np.ndarray:
        if self.released:
            raise RuntimeError("request already released: its buffer belongs to the camera again")
        if name != "main":
            raise KeyError(f"stream {name!r} not configured (only 'main')")
        return self._owner._buffers[self._buffer_index].copy()

    def get_metadata(self) -> dict[str, Any]:
        return dict(self._metadata)

    def release(self) -> None:
        if not self.released:
            self.released = True
            self._owner._free.append(self._buffer_index)


class EmulatedPicamera2:
    """Drop-in for ``picamera2.Picamera2`` in tests (see the module docstring).

    ``render(lens_position_dpt, size) -> (H, W, 3) uint8 RGB`` draws a frame for a glass position; by
    default the thin-lens simulator renders ``scene`` with the Camera Module 3 optics.
    """

    def __init__(
        self,
        camera_num: int = 0,
        *,
        render: Callable[[float, tuple[int, int]], np.ndarray] | None = None,
        scene: str = "layers",
        lens_range: tuple[float, float] = (0.0, 15.0),
        frame_rate_fps: float = 30.0,
        lens_slew_dpt_per_frame: float = 1.5,
        control_delay_frames: int = 2,
        lens_lag_frames: int = 1,
        buffer_count_max: int = 8,
        stop_after_frames: int | None = None,
        ae_start_exposure_us: float = 4000.0,
        ae_target_exposure_us: float = 20000.0,
    ):
        self.camera_num = camera_num
        self._render_arg, self._scene = render, scene
        self.camera_properties = {
            "Model": "imx708",
            "PixelArraySize": IMX708_PIXEL_ARRAY,
            "UnitCellSize": IMX708_UNIT_CELL_NM,
        }
        lo, hi = lens_range
        self.camera_controls = {
            "LensPosition": (float(lo), float(hi), 1.0),
            "AfMode": (0, 2, 0),
            "AfTrigger": (0, 1, 0),
            "AeEnable": (False, True, True),
            "AwbEnable": (False, True, True),
            "ExposureTime": (26, 220417486, 20000),
            "AnalogueGain": (1.12, 16.0, 1.0),
            "ColourGains": (0.0, 32.0, None),
            "FrameDurationLimits": (8333, 220546739, 33333),
        }
        self._frame_us = 1e6 / frame_rate_fps
        self._slew = lens_slew_dpt_per_frame
        self._delay = control_delay_frames
        self._lag = lens_lag_frames
        self._buffer_count_max = buffer_count_max
        self._stop_after = stop_after_frames
        self._ae_start, self._ae_target = ae_start_exposure_us, ae_target_exposure_us
        self.started = False
        self.closed = False
        self.config: dict[str, Any] | None = None
        #: Every set_controls call: (frame index it was made before, controls).
        self.control_log: list[tuple[int, dict[str, Any]]] = []
        #: Per delivered frame: dict(index, glass_dpt, commanded_dpt, metadata).
        self.frame_log: list[dict[str, Any]] = []
        self._reset()

    # ------------------------------------------------------------------ configuration
    def _reset(self) -> None:
        self._index = 0
        self._pending: list[tuple[int, dict[str, Any]]] = []
        lo = self.camera_controls["LensPosition"][0]
        self._commanded: list[float] = []
        self._initial = lo
        self._target = lo
        self._controls: dict[str, Any] = {"AfMode": AF_MODE_MANUAL, "AeEnable": True,
                                          "AwbEnable": True}
        self._exposure = self._ae_start
        self._gain = 4.0
        self._colour_gains = (1.2, 2.4)
        self._af: _AfScan | None = None
        self._af_state = AF_STATE_IDLE
        self._cache: dict[float, np.ndarray] = {}

    def _configuration(self, main: dict[str, Any] | None, buffer_count: int, controls) -> dict:
        main = dict(main or {})
        main.setdefault("size", (640, 480))
        main.setdefault("format", "RGB888")
        if main["format"] not in ("RGB888", "BGR888"):
            raise ValueError(f"emulator supports RGB888/BGR888, not {main['format']}")
        return {"main": main, "buffer_count": int(buffer_count), "controls": dict(controls or {})}

    def create_video_configuration(self, main=None, *, buffer_count: int = 6, controls=None, **_):
        return self._configuration(main, buffer_count, controls)

    def create_still_configuration(self, main=None, *, buffer_count: int = 1, controls=None, **_):
        return self._configuration(main, buffer_count, controls)

    def configure(self, config: dict[str, Any]) -> None:
        if self.started:
            raise RuntimeError("Camera must be stopped before configuring")
        if not 1 <= config["buffer_count"] <= self._buffer_count_max:
            raise ValueError(f"buffer_count must be 1..{self._buffer_count_max}")
        self.config = config
        w, h = config["main"]["size"]
        self._buffers = [np.zeros((h, w, 3), np.uint8) for _ in range(config["buffer_count"])]
        self._free = list(range(config["buffer_count"]))
        if config["controls"]:
            self._pending.append((0, dict(config["controls"])))
        if self._render_arg is None:
            self._render = _default_render(self._scene, (w, h))
        else:
            render = self._render_arg
            self._render = lambda p: render(p, (w, h))

    def start(self) -> None:
        if self.config is None:
            raise RuntimeError("Camera has not been configured")
        self.started = True

    def stop(self) -> None:
        self.started = False

    def close(self) -> None:
        self.started = False
        self.closed = True

    def set_controls(self, controls: dict[str, Any]) -> None:
        for name, value in controls.items():
            if name not in self.camera_controls:
                raise RuntimeError(f"Control {name} is not advertised by libcamera")
            lo, hi, _ = self.camera_controls[name]
            if isinstance(value, int | float) and not isinstance(value, bool) and lo is not None:
                if not lo <= value <= hi:
                    raise ValueError(f"{name}={value} outside {lo}..{hi}")
        self.control_log.append((self._index, dict(controls)))
        self._pending.append((self._index + self._delay, dict(controls)))

    # ----------------------------------------------------------------------- frames
    def capture_request(self, wait: float | None = None, flush=None) -> EmulatedRequest:
        if not self.started:
            raise RuntimeError("Camera is not running")
        if (self._stop_after is not None and self._index >= self._stop_after) or not self._free:
            raise TimeoutError(f"no request completed within {wait} s")
        k = self._index
        self._apply_controls(k)
        previous = self._commanded[-1] if self._commanded else self._initial
        if self._af is not None:
            self._target = self._af.lens_target
        step = float(np.clip(self._target - previous, -self._slew, self._slew))
        commanded = previous + step
        self._commanded.append(commanded)
        glass_i = k - self._lag
        glass = self._commanded[glass_i] if glass_i >= 0 else self._initial
        rgb = self._render_cached(glass)
        fom = contrast_figure_of_merit(rgb)
        if self._af is not None:
            # The AF algorithm sees this frame's statistics with the lens where the report says.
            self._af.observe(commanded, glass, fom)
            self._af_state = AF_STATE_SCANNING
            if self._af.done:
                self._target = self._af.lens_target
                if abs(glass - self._target) < 1e-9:  # Focused once the lens sits at the peak
                    self._af_state = AF_STATE_FOCUSED
                    self._af = None
        self._converge_ae()
        buffer_index = self._free.pop(0)
        fmt = self.config["main"]["format"]
        self._buffers[buffer_index][...] = rgb[..., ::-1] if fmt == "RGB888" else rgb
        metadata = {
            "LensPosition": float(commanded),
            "ExposureTime": int(round(self._exposure)),
            "AnalogueGain": float(self._gain),
            "DigitalGain": 1.0,
            "ColourGains": tuple(self._colour_gains),
            "SensorTimestamp": int(round(k * self._frame_us * 1000)) + 1_000_000_000,
            "FrameDuration": int(round(self._frame_us)),
            "AfState": self._af_state,
            "AfPauseState": 0,
            "FocusFoM": int(fom),
            "AeLocked": abs(self._exposure - self._ae_target) < 0.01 * self._ae_target
            or not self._controls.get("AeEnable", True),
            "Lux": 400.0,
        }
        self.frame_log.append({"index": k, "glass_dpt": glass, "commanded_dpt": commanded,
                               "metadata": metadata})
        self._index = k + 1
        return EmulatedRequest(self, buffer_index, metadata)

    def _apply_controls(self, k: int) -> None:
        due = [c for when, c in self._pending if when <= k]
        self._pending = [(when, c) for when, c in self._pending if when > k]
        for controls in due:
            self._controls.update(controls)
            if "LensPosition" in controls and self._controls.get("AfMode") == AF_MODE_MANUAL:
                self._target = float(controls["LensPosition"])
            if controls.get("AfTrigger") == AF_TRIGGER_START and self._controls.get("AfMode") == AF_MODE_AUTO:
                lo, hi, _ = self.camera_controls["LensPosition"]
                self._af = _AfScan(lo, hi)
                self._af_state = AF_STATE_SCANNING
            if controls.get("AfTrigger") == AF_TRIGGER_CANCEL:
                self._af = None
                self._af_state = AF_STATE_IDLE
            if not self._controls.get("AeEnable", True):
                self._exposure = float(self._controls.get("ExposureTime", self._exposure))
                self._gain = float(self._controls.get("AnalogueGain", self._gain))
            if not self._controls.get("AwbEnable", True) and "ColourGains" in self._controls:
                self._colour_gains = tuple(self._controls["ColourGains"])

    def _converge_ae(self) -> None:
        if self._controls.get("AeEnable", True):
            self._exposure += 0.5 * (self._ae_target - self._exposure)
            self._gain += 0.5 * (1.5 - self._gain)
        if self._controls.get("AwbEnable", True):
            self._colour_gains = tuple(g + 0.5 * (t - g)
                                       for g, t in zip(self._colour_gains, (1.9, 1.6), strict=True))

    def _render_cached(self, glass: float) -> np.ndarray:
        key = round(float(glass), 6)
        img = self._cache.get(key)
        if img is None:
            if len(self._cache) > 128:
                self._cache.clear()
            img = np.asarray(self._render(key), dtype=np.uint8)
            self._cache[key] = img
        return img


class _AfScan:
    """rpi-style contrast AF: coarse steps far -> near until the contrast drops below a ratio of its
    peak, then fine steps around the peak, then the best position. One measurement per settled lens."""

    def __init__(self, lo: float, hi: float, *, coarse: float = AF_STEP_COARSE_DPT,
                 fine: float = AF_STEP_FINE_DPT, ratio: float = AF_CONTRAST_RATIO):
        self.lo, self.hi, self.fine, self.ratio = lo, hi, fine, ratio
        self.queue = [float(p) for p in np.arange(lo, hi + 1e-9, coarse)]
        self.coarse_step = coarse
        self.phase = "coarse"
        self.scores: list[tuple[float, float]] = []
        self.lens_target = self.queue[0]
        self.done = False

    def observe(self, reported: float, glass: float, fom: float) -> None:
        if self.done or abs(glass - self.lens_target) > 1e-9 or abs(reported - self.lens_target) > 1e-9:
            return  # lens not settled at the step yet: statistics are of a moving lens
        self.scores.append((self.lens_target, fom))
        self.queue.pop(0)
        best = max(f for _, f in self.scores)
        falling = len(self.scores) >= 3 and fom < self.ratio * best and self.scores[-2][1] < best
        if self.queue and not falling:
            self.lens_target = self.queue[0]
            return
        peak = max(self.scores, key=lambda s: s[1])[0]
        if self.phase == "coarse":
            self.phase = "fine"
            a, b = max(self.lo, peak - self.coarse_step), min(self.hi, peak + self.coarse_step)
            self.queue = [float(p) for p in np.arange(a, b + 1e-9, self.fine)]
            self.scores = []
            self.lens_target = self.queue[0]
            return
        self.lens_target = float(np.clip(_parabolic_peak(self.scores), self.lo, self.hi))
        self.done = True


def _default_render(scene: str, size: tuple[int, int]):
    from focusd.drivers.sim.camera import _make_optics, _make_renderer

    optics = _make_optics("picam3", width=size[0], height=size[1], f_number=None)
    optics = type(optics)(optics.focal_length_mm, optics.f_number, optics.pixel_pitch_mm,
                          optics.width, optics.height, 0.0, 15.0, optics.model)
    return _make_renderer(scene, optics, bit_depth=8, samples=None, noise=True, seed=0)
