"""An emulated Picamera2 (libcamera, Camera Module 3 behaviour) for testing the picamera2 driver.

It implements the part of the Picamera2 API focusd uses with the request semantics of the upstream
code (raspberrypi/picamera2 ``picamera2/picamera2.py`` and ``request.py``; raspberrypi/libcamera
``src/ipa/rpi/common/ipa_base.cpp`` and ``src/ipa/rpi/controller/rpi/af.cpp`` with the
``imx708.json`` tuning), on a simulated clock:

* **Request flow** (picamera2 ``Picamera2.start``, ``process_requests``, ``dispatch_functions``,
  ``capture_request_``, ``CompletedRequest.release``): ``start`` queues every buffer; the sensor
  completes one queued request per frame period (a frame without a queued request is lost);
  picamera2 keeps at most one completed request (``_max_queue_len`` = 1 with ``queue=True`` and
  more than one buffer) and recycles the rest, so **a consumer slower than the sensor loses frames**.
  ``capture_request`` returns the kept request at once, or queues a job that the next completion
  serves; a ``wait`` timeout raises ``TimeoutError`` and **leaves the job queued**: a late
  completion is then handed to nobody and its buffer is never recycled, unless the application
  calls ``cancel_all_and_flush()``. Each ``capture_request`` first advances the clock by
  ``app_seconds_per_capture`` (the application's own work between captures).
* **Control latency** (``CompletedRequest.release``): ``set_controls`` is attached to the next
  request that is recycled, which completes after the requests already queued, so the latency in
  frames grows with ``buffer_count``.
* **Clamping, not rejection**: numeric controls outside their ``camera_controls`` range are clamped
  (``Af::setLensPosition`` clamps to the lens map; AGC and ``IpaBase::applyFrameDurations`` clamp
  exposure, gain and frame duration to the mode); an unknown control name raises RuntimeError
  ("not advertised by libcamera", picamera2 ``Controls.__setattr__``).
* **Lens**: ``LensPosition`` ControlInfo is (map start, map end, normal-range default) and the lens
  starts at the default (1.0 dpt on IMX708, ``IpaBase::start`` on first start); it moves at most
  ``max_slew`` per ``Af::updateLensPosition`` call; the reported ``LensPosition`` is that commanded
  value and the glass (hence the pixels) trails it by ``lens_lag_frames``.
* **Autofocus**: a port of ``Af::prepare/doAF/doPDAF/doScan/findPeak/startAF/startProgrammedScan``
  (triggered-auto mode). A textured subject gives phase-detect (PDAF) data and the lens jumps to
  focus within ``pdaf_frames``; without PDAF confidence (``pdaf_confidence=0``: low texture) the
  contrast scan runs over the AfRange in coarse then fine steps, dwelling ``step_frames`` frames per
  step and stopping once the contrast falls below ``contrast_ratio`` of its peak. ``AfState`` is
  Idle in manual mode and after a cancel.
* **Exposure**: AE/AWB converge while enabled (``AeState`` Searching -> Converged; Idle when both
  exposure and gain are manual: ``IpaBase::reportMetadata``); ``AeLocked`` does not exist (removed
  in libcamera 0.5). ``create_video_configuration`` adds ``FrameDurationLimits`` (33333, 33333)
  unless the caller passes its own (picamera2 ``create_video_configuration``); the frame duration is
  the exposure clamped into the limits and never shorter than the sensor mode allows.

Every sensor frame is logged in :attr:`EmulatedPicamera2.frame_log` (sequence, glass and commanded
position, metadata, whether the application received it), so tests assert the truth without sleeping.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from focusd.drivers.sim.camera import contrast_figure_of_merit

# libcamera enum values (src/libcamera/control_ids_core.yaml).
AF_MODE_MANUAL, AF_MODE_AUTO, AF_MODE_CONTINUOUS = 0, 1, 2
AF_TRIGGER_START, AF_TRIGGER_CANCEL = 0, 1
AF_STATE_IDLE, AF_STATE_SCANNING, AF_STATE_FOCUSED, AF_STATE_FAILED = 0, 1, 2, 3
AF_RANGE_NORMAL, AF_RANGE_MACRO, AF_RANGE_FULL = 0, 1, 2
AF_SPEED_NORMAL, AF_SPEED_FAST = 0, 1
AE_STATE_IDLE, AE_STATE_SEARCHING, AE_STATE_CONVERGED = 0, 1, 2

IMX708_PIXEL_ARRAY = (4608, 2592)
IMX708_UNIT_CELL_NM = (1400, 1400)
# The IMX708's sensor modes (output size, shortest frame duration in us): 120.13, 56.03 and 14.35 fps.
IMX708_MODES = (((1536, 864), 8324), ((2304, 1296), 17848), ((4608, 2592), 69686))

# "rpi.af" of src/ipa/rpi/pisp/data/imx708.json (the vc4 file has the same values).
IMX708_AF_TUNING: dict[str, Any] = {
    "ranges": {"normal": {"min": 0.0, "max": 12.0, "default": 1.0},
               "macro": {"min": 3.0, "max": 15.0, "default": 4.0}},
    "speeds": {
        "normal": {"step_coarse": 1.0, "step_fine": 0.25, "contrast_ratio": 0.75,
                   "pdaf_gain": -0.016, "pdaf_squelch": 0.125, "max_slew": 1.5,
                   "pdaf_frames": 20, "dropout_frames": 6, "step_frames": 5},
        "fast": {"step_coarse": 1.25, "step_fine": 0.0, "contrast_ratio": 0.75,
                 "pdaf_gain": -0.02, "pdaf_squelch": 0.125, "max_slew": 2.0,
                 "pdaf_frames": 16, "dropout_frames": 4, "step_frames": 4},
    },
    "conf_epsilon": 8,
    "conf_thresh": 16,
    "skip_frames": 5,
    "map": (0.0, 15.0),  # the lens map's domain in dioptres (445 -> 925 in VCM codes)
}


def sensor_mode_min_frame_us(size: tuple[int, int]) -> int:
    """The shortest frame duration of the smallest IMX708 mode that covers ``size`` (W, H)."""
    for (w, h), frame_us in IMX708_MODES:
        if size[0] <= w and size[1] <= h:
            return frame_us
    return IMX708_MODES[-1][1]


# ------------------------------------------------------------------------------- requests
@dataclass
class _FrameMetadata:
    """libcamera ``FrameMetadata``: the buffer's sensor sequence number and timestamp (ns)."""

    sequence: int
    timestamp: int


@dataclass
class _FrameBuffer:
    metadata: _FrameMetadata


class _LibcameraRequest:
    """The libcamera ``Request`` inside a CompletedRequest: ``buffers`` (stream -> FrameBuffer)."""

    def __init__(self, sequence: int, timestamp_ns: int):
        self.buffers = {"main": _FrameBuffer(_FrameMetadata(sequence, timestamp_ns))}


class EmulatedRequest:
    """A picamera2 ``CompletedRequest``: one buffer and its metadata until :meth:`release`."""

    def __init__(self, owner: EmulatedPicamera2, buffer_index: int, metadata: dict[str, Any],
                 sequence: int):
        self._owner = owner
        self._buffer_index = buffer_index
        self._metadata = metadata
        self.sequence = sequence
        self.request = _LibcameraRequest(sequence, metadata["SensorTimestamp"])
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
            self._owner._recycle(self._buffer_index)


class _Job:
    """picamera2's ``Job`` for one ``capture_request``: served by the next completed request."""

    def __init__(self):
        self.result: EmulatedRequest | None = None
        self.abandoned = False  # its caller timed out and left


# ------------------------------------------------------------------------------- camera
class EmulatedPicamera2:
    """Drop-in for ``picamera2.Picamera2`` in tests (see the module docstring).

    ``render(lens_position_dpt, size) -> (H, W, 3) uint8 RGB`` draws a frame for a glass position;
    by default the thin-lens simulator renders ``scene`` with the Camera Module 3 optics.
    ``pdaf_subject_dpt``: where the AF window's subject is in focus (the PDAF phase is measured
    against it); ``pdaf_confidence``: PDAF confidence on that subject in focus (0: no usable phase,
    as on low texture, so triggered AF falls back to the contrast scan).
    """

    def __init__(
        self,
        camera_num: int = 0,
        *,
        render: Callable[[float, tuple[int, int]], np.ndarray] | None = None,
        scene: str = "layers",
        tuning: dict[str, Any] | None = None,
        lens_lag_frames: int = 1,
        buffer_count_max: int = 8,
        app_seconds_per_capture: float = 0.0,
        stop_after_frames: int | None = None,
        stall: tuple[int, float] | None = None,
        pdaf_subject_dpt: float | None = None,
        pdaf_confidence: float = 200.0,
        ae_start_exposure_us: float = 4000.0,
        ae_target_exposure_us: float = 6000.0,
    ):
        self.camera_num = camera_num
        self._render_arg, self._scene = render, scene
        self.tuning = tuning or IMX708_AF_TUNING
        self.camera_properties = {
            "Model": "imx708",
            "PixelArraySize": IMX708_PIXEL_ARRAY,
            "UnitCellSize": IMX708_UNIT_CELL_NM,
        }
        map_lo, map_hi = self.tuning["map"]
        self.camera_controls: dict[str, tuple[Any, Any, Any]] = {
            "LensPosition": (float(map_lo), float(map_hi),
                             float(self.tuning["ranges"]["normal"]["default"])),
            "AfMode": (0, 2, 0),
            "AfTrigger": (0, 1, 0),
            "AfRange": (0, 2, 0),
            "AfSpeed": (0, 1, 0),
            "AeEnable": (False, True, None),
            "AwbEnable": (False, True, None),
            "ExposureTime": (26, 220417486, 20000),
            "AnalogueGain": (1.12, 16.0, 1.0),
            "ColourGains": (0.0, 32.0, None),
            "FrameDurationLimits": (8324, 220546739, 33333),
            "NoiseReductionMode": (0, 4, 0),
        }
        self._lag = int(lens_lag_frames)
        self._buffer_count_max = buffer_count_max
        self.app_seconds_per_capture = float(app_seconds_per_capture)
        self._stop_after = stop_after_frames
        self._stall = stall  # (at sensor frame, for seconds): the sensor sends nothing meanwhile
        self.pdaf_subject_dpt = pdaf_subject_dpt
        self.pdaf_confidence = float(pdaf_confidence)
        self._ae_start, self._ae_target = ae_start_exposure_us, ae_target_exposure_us
        self.started = False
        self.closed = False
        self.config: dict[str, Any] | None = None
        #: Every set_controls call: (sensor sequence at the time, controls as given).
        self.control_log: list[tuple[int, dict[str, Any]]] = []
        #: Per sensor frame: dict(sequence, glass_dpt, commanded_dpt, metadata, delivered).
        self.frame_log: list[dict[str, Any]] = []
        #: Frames completed but recycled by picamera2 before the application asked (consumer slow).
        self.frames_dropped = 0
        #: Requests handed to a job whose caller had timed out: their buffers never come back.
        self.requests_leaked = 0
        #: cancel_all_and_flush() calls.
        self.flushes = 0
        self._cache: dict[float, np.ndarray] = {}
        self._af = _RpiAf(self.tuning)
        self._reset_clock()

    # ------------------------------------------------------------------ configuration
    def _reset_clock(self) -> None:
        self._seq = 0
        self._now_us = 0.0
        self._next_frame_us = 0.0
        self._captures = 0
        self._queue: deque[tuple[int, dict[str, Any]]] = deque()
        self._completed: list[EmulatedRequest] = []
        self._jobs: list[_Job] = []
        self._pending: dict[str, Any] = {}
        self._lens_history: list[float] = []
        self._controls: dict[str, Any] = {"AeEnable": True, "AwbEnable": True}
        self._exposure = self._ae_start
        self._gain = 4.0
        self._colour_gains = (1.2, 2.4)
        self._prev_contrast = 0.0

    def _configuration(self, main, buffer_count, controls, queue, defaults) -> dict:
        main = dict(main or {})
        main.setdefault("size", (640, 480))
        main.setdefault("format", "RGB888")
        if main["format"] not in ("RGB888", "BGR888"):
            raise ValueError(f"emulator supports RGB888/BGR888, not {main['format']}")
        return {"main": main, "buffer_count": int(buffer_count), "queue": bool(queue),
                "controls": defaults | dict(controls or {})}

    def create_video_configuration(self, main=None, *, buffer_count: int = 6, controls=None,
                                   queue: bool = True, **_):
        # picamera2 fixes video at 30 fps unless the caller passes its own limits.
        return self._configuration(main, buffer_count, controls, queue,
                                   {"NoiseReductionMode": 1, "FrameDurationLimits": (33333, 33333)})

    def create_still_configuration(self, main=None, *, buffer_count: int = 1, controls=None,
                                   queue: bool = True, **_):
        return self._configuration(main, buffer_count, controls, queue,
                                   {"NoiseReductionMode": 2, "FrameDurationLimits": (100, 10**9)})

    def configure(self, config: dict[str, Any]) -> None:
        if self.started:
            raise RuntimeError("Camera must be stopped before configuring")
        if not 1 <= config["buffer_count"] <= self._buffer_count_max:
            raise ValueError(f"buffer_count must be 1..{self._buffer_count_max}")
        self.config = config
        w, h = config["main"]["size"]
        self._mode_min_frame_us = sensor_mode_min_frame_us((w, h))
        lo, hi, dflt = self.camera_controls["FrameDurationLimits"]
        self.camera_controls["FrameDurationLimits"] = (self._mode_min_frame_us, hi, dflt)
        self._buffers = [np.zeros((h, w, 3), np.uint8) for _ in range(config["buffer_count"])]
        self._max_queue_len = 1 if config["queue"] and config["buffer_count"] > 1 else 0
        self._pending = dict(config["controls"])
        if self._render_arg is None:
            self._render = _default_render(self._scene, (w, h))
        else:
            render = self._render_arg
            self._render = lambda p: render(p, (w, h))

    def start(self) -> None:
        if self.config is None:
            raise RuntimeError("Camera has not been configured")
        if self.started:
            return
        self._apply(self._pending)  # picamera2 passes the pending controls to camera.start()
        self._pending = {}
        if not self._af.initted:  # IpaBase::start: the lens goes to its default on first start
            self._af.set_lens_position(self.camera_controls["LensPosition"][2], force=True)
        self._queue = deque((i, {}) for i in range(len(self._buffers)))
        self.started = True

    def stop(self) -> None:
        self.started = False
        self._queue.clear()
        self._completed.clear()

    def close(self) -> None:
        self.stop()
        self.closed = True

    def set_controls(self, controls: dict[str, Any]) -> None:
        for name in controls:
            if name not in self.camera_controls:
                raise RuntimeError(f"Control {name} is not advertised by libcamera")
        self.control_log.append((self._seq, dict(controls)))
        self._pending.update(controls)

    @property
    def buffers_with_camera(self) -> int:
        """Buffers queued to libcamera or held by picamera2 (not by the application, not leaked)."""
        return len(self._queue) + len(self._completed)

    def cancel_all_and_flush(self) -> None:
        self.flushes += 1
        self._jobs = []

    # ----------------------------------------------------------------------- frames
    def capture_request(self, wait: float | None = None) -> EmulatedRequest:
        if not self.started:
            raise RuntimeError("Camera is not running")
        if self._captures:
            self._now_us += self.app_seconds_per_capture * 1e6
        self._captures += 1
        self._run_sensor_until(self._now_us)
        if self._completed and not self._jobs:
            return self._deliver(self._completed.pop(0))
        job = _Job()
        self._jobs.append(job)
        # wait=None blocks for ever on a real camera; here, 10 s of silence means a broken test.
        deadline = self._now_us + (10.0 if wait is None else float(wait)) * 1e6
        while job.result is None:
            if self._next_frame_us > deadline:
                self._now_us = deadline
                job.abandoned = True
                raise TimeoutError(f"no request completed within {wait} s")
            self._now_us = self._next_frame_us
            self._sensor_frame()
        return self._deliver(job.result)

    def _deliver(self, request: EmulatedRequest) -> EmulatedRequest:
        self.frame_log[request.sequence]["delivered"] = True
        return request

    def _recycle(self, buffer_index: int) -> None:
        if self.started:  # the pending controls ride on this request (CompletedRequest.release)
            self._queue.append((buffer_index, self._pending))
            self._pending = {}

    def _run_sensor_until(self, t_us: float) -> None:
        while self._next_frame_us <= t_us:
            self._sensor_frame()

    def _sensor_frame(self) -> None:
        k = self._seq
        if self._stop_after is not None and k >= self._stop_after:
            self._next_frame_us = float("inf")  # the cable is out: nothing ever arrives
            return
        if self._stall is not None and k == self._stall[0]:
            self._next_frame_us += self._stall[1] * 1e6
            self._stall = None
            return
        request = self._queue.popleft() if self._queue else None
        if request is not None:
            self._apply(request[1])  # IpaBase::prepareIsp applies the request's controls
        commanded = self._af.prepare(self._prev_contrast, *self._pdaf_phase(k))
        self._lens_history.append(commanded)
        glass = self._lens_history[max(k - self._lag, 0)]
        rgb = self._render_cached(glass)
        self._prev_contrast = contrast_figure_of_merit(rgb)  # Af::process: stats of this frame
        self._converge_ae()
        frame_us = self._frame_duration_us()
        metadata = {
            "LensPosition": float(commanded),
            "ExposureTime": int(round(self._exposure)),
            "AnalogueGain": float(self._gain),
            "DigitalGain": 1.0,
            "ColourGains": tuple(self._colour_gains),
            "SensorTimestamp": int(round(self._next_frame_us * 1000)) + 1_000_000_000,
            "FrameDuration": int(round(frame_us)),
            "AfState": self._af.report_state(),
            "AfPauseState": 0,
            "FocusFoM": int(self._prev_contrast),
            "AeState": self._ae_state(),
            "Lux": 400.0,
        }
        self.frame_log.append({"sequence": k, "glass_dpt": glass, "commanded_dpt": commanded,
                               "metadata": metadata, "delivered": False})
        self._seq = k + 1
        self._next_frame_us += frame_us
        if request is None:
            return  # no buffer queued: libcamera has nowhere to put this frame
        buffer_index = request[0]
        fmt = self.config["main"]["format"]
        self._buffers[buffer_index][...] = rgb[..., ::-1] if fmt == "RGB888" else rgb
        self._process_requests(EmulatedRequest(self, buffer_index, metadata, k))

    def _process_requests(self, request: EmulatedRequest) -> None:
        """picamera2 ``process_requests``: serve the waiting job, keep at most one completed request."""
        self._completed.append(request)
        while self._jobs and self._completed:
            job = self._jobs.pop(0)
            job.result = self._completed.pop(0)
            if job.abandoned:
                self.requests_leaked += 1  # nobody will ever release it
        while len(self._completed) > self._max_queue_len:
            self.frames_dropped += 1
            self._completed.pop(0).release()

    def _pdaf_phase(self, k: int) -> tuple[float, float]:
        """PDAF (phase, confidence) of frame ``k``, as ``Af::getPhase`` would average them."""
        if self.pdaf_subject_dpt is None or not self._lens_history:
            return 0.0, 0.0
        glass = self._lens_history[min(max(k - self._lag, 0), len(self._lens_history) - 1)]
        defocus = self.pdaf_subject_dpt - glass
        gain = self.tuning["speeds"][self._af.speed_name]["pdaf_gain"]
        # Phase (sensor units) that pdaf_gain turns into the lens step; confidence falls off with
        # defocus as the phase-detect pixels' images blur.
        return defocus / gain, self.pdaf_confidence / (1.0 + (defocus / 4.0) ** 2)

    def _apply(self, controls: dict[str, Any]) -> None:
        controls = {name: self._clamped(name, value) for name, value in controls.items()}
        self._controls.update(controls)
        # IpaBase::applyControls order: mode before trigger and lens position.
        if "AfMode" in controls:
            self._af.set_mode(int(controls["AfMode"]))
        if "AfRange" in controls:
            self._af.set_range(int(controls["AfRange"]))
        if "AfSpeed" in controls:
            self._af.set_speed(int(controls["AfSpeed"]))
        if "AfTrigger" in controls:
            if controls["AfTrigger"] == AF_TRIGGER_START:
                self._af.trigger_scan()
            else:
                self._af.cancel_scan()
        if "LensPosition" in controls:
            self._af.set_lens_position(float(controls["LensPosition"]))
        if not self._exposure_auto():
            self._exposure = float(self._controls.get("ExposureTime", self._exposure))
        if not self._gain_auto():
            self._gain = float(self._controls.get("AnalogueGain", self._gain))
        if not self._controls.get("AwbEnable", True) and "ColourGains" in self._controls:
            self._colour_gains = tuple(self._controls["ColourGains"])

    def _clamped(self, name: str, value: Any) -> Any:
        lo, hi, _ = self.camera_controls[name]
        if isinstance(value, bool) or lo is None:
            return value
        if isinstance(value, int | float):
            return type(value)(min(max(value, lo), hi))
        if name == "FrameDurationLimits":
            return tuple(int(min(max(v, lo), hi)) for v in value)
        return value

    def _exposure_auto(self) -> bool:
        return self._controls.get("AeEnable", True) and not self._controls.get("ExposureTime")

    def _gain_auto(self) -> bool:
        return self._controls.get("AeEnable", True) and not self._controls.get("AnalogueGain")

    def _ae_state(self) -> int:
        if not self._exposure_auto() and not self._gain_auto():
            return AE_STATE_IDLE
        converged = abs(self._exposure - self._ae_target) < 0.01 * self._ae_target
        return AE_STATE_CONVERGED if converged else AE_STATE_SEARCHING

    def _frame_duration_us(self) -> float:
        lo, hi = self._controls.get("FrameDurationLimits", (33333, 33333))
        return float(max(min(max(self._exposure, lo), hi), self._mode_min_frame_us))

    def _converge_ae(self) -> None:
        if self._exposure_auto():
            self._exposure += 0.5 * (self._ae_target - self._exposure)
        if self._gain_auto():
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


# ------------------------------------------------------------------------------- rpi AF
_IDLE, _TRIGGER, _PDAF, _COARSE1, _COARSE2, _FINE, _SETTLE = range(7)  # Af::ScanState


class _RpiAf:
    """Triggered-auto and manual parts of libcamera's ``src/ipa/rpi/controller/rpi/af.cpp``,
    ported line for line (continuous AF and pause are not modelled). Units: dioptres."""

    def __init__(self, tuning: dict[str, Any]):
        self.tuning = tuning
        self.range_name, self.speed_name = "normal", "normal"
        self.mode = AF_MODE_MANUAL
        self.scan_state = _IDLE
        self.initted = False
        self.ftarget = self.fsmooth = -1.0
        self.skip_count = self.step_count = self.drop_count = 0
        self.scan_step = 0.0
        self.scan_data: list[tuple[float, float]] = []  # (focus, contrast)
        self.scan_max_contrast, self.scan_min_contrast, self.scan_max_index = 0.0, 1e9, 0
        self.prev_contrast = 0.0
        self.state = AF_STATE_IDLE

    # tuning lookups
    def _speed(self, key: str) -> float:
        return self.tuning["speeds"][self.speed_name][key]

    def _range(self) -> tuple[float, float]:
        ranges = self.tuning["ranges"]
        if self.range_name == "full":
            return (min(r["min"] for r in ranges.values()), max(r["max"] for r in ranges.values()))
        r = ranges[self.range_name]
        return r["min"], r["max"]

    # controls (Af::setMode, setRange, setSpeed, triggerScan, cancelScan, setLensPosition)
    def set_mode(self, mode: int) -> None:
        if mode != self.mode:
            self.mode = mode
            if mode != AF_MODE_AUTO or self.scan_state < _COARSE1:
                self._go_idle()

    def set_range(self, r: int) -> None:
        self.range_name = ("normal", "macro", "full")[r]

    def set_speed(self, s: int) -> None:
        self.speed_name = ("normal", "fast")[s]

    def trigger_scan(self) -> None:
        if self.mode == AF_MODE_AUTO and self.scan_state == _IDLE:
            self.scan_state = _TRIGGER

    def cancel_scan(self) -> None:
        if self.mode == AF_MODE_AUTO:
            self._go_idle()

    def set_lens_position(self, dpt: float, *, force: bool = False) -> None:
        if self.mode == AF_MODE_MANUAL or force:
            lo, hi = self.tuning["map"]
            self.ftarget = min(max(dpt, lo), hi)
            self._update_lens_position()

    def _go_idle(self) -> None:
        self.scan_state = _IDLE
        self.state = AF_STATE_IDLE
        self.scan_data = []

    # per frame (Af::prepare then Af::process)
    def prepare(self, contrast: float, phase: float, conf: float) -> float:
        """One frame: run the AF core on the previous frame's contrast and this frame's phase;
        returns the commanded lens position (fsmooth, dpt)."""
        self.prev_contrast = contrast  # Af::process stored it; doAF is called with it
        if self.scan_state == _TRIGGER:
            self._start_af()
        if self.initted:
            self._do_af(contrast, phase, conf)
            self._update_lens_position()
        return self.fsmooth

    def report_state(self) -> int:
        if self.mode == AF_MODE_AUTO and self.scan_state != _IDLE:
            return AF_STATE_SCANNING
        if self.mode == AF_MODE_MANUAL:
            return AF_STATE_IDLE
        return self.state

    def _update_lens_position(self) -> None:
        lo, hi = self._range()
        if self.scan_state >= _PDAF:
            self.ftarget = min(max(self.ftarget, lo), hi)
        if self.initted:
            slew = self._speed("max_slew")
            self.fsmooth = min(max(self.ftarget, self.fsmooth - slew), self.fsmooth + slew)
        else:
            self.fsmooth = self.ftarget
            self.initted = True
            self.skip_count = self.tuning["skip_frames"]

    def _start_af(self) -> None:
        if self._speed("pdaf_gain") != 0.0 and self._speed("dropout_frames") > 0 \
                and self._speed("pdaf_frames") > 0:
            if not self.initted:
                self.ftarget = self.tuning["ranges"][self.range_name]["default"]
                self._update_lens_position()
            self.step_count = self._speed("pdaf_frames")
            self.scan_state = _PDAF
            self.scan_data = []
            self.drop_count = 0
            self.state = AF_STATE_SCANNING
        else:
            self._start_programmed_scan()
            self._update_lens_position()

    def _start_programmed_scan(self) -> None:
        lo, _ = self._range()
        self.ftarget = lo  # triggered-auto mode always scans up from the far end
        self.scan_step = self._speed("step_coarse")
        self.scan_state = _COARSE2
        self.scan_max_contrast, self.scan_min_contrast, self.scan_max_index = 0.0, 1e9, 0
        self.scan_data = []
        self.step_count = self._speed("step_frames")
        self.state = AF_STATE_SCANNING

    def _do_af(self, contrast: float, phase: float, conf: float) -> None:
        if self.skip_count > 0:
            self.skip_count -= 1
            return
        if self.mode == AF_MODE_MANUAL:
            return
        if self.scan_state == _PDAF:
            if conf >= self.tuning["conf_epsilon"]:
                self._do_pdaf(phase, conf)
                if self.step_count > 0:
                    self.step_count -= 1
                else:
                    self.scan_state = _IDLE
                self.drop_count = 0
                return
            self.drop_count += 1
            if self.drop_count < self._speed("dropout_frames"):
                return
            self._start_programmed_scan()
            return
        if self.scan_state >= _COARSE1 and self.fsmooth == self.ftarget:
            if self.step_count > 0:
                self.step_count -= 1
            elif self.scan_state == _SETTLE:
                ratio = self._speed("contrast_ratio")
                if (self.prev_contrast >= ratio * self.scan_max_contrast
                        and self.scan_min_contrast <= ratio * self.scan_max_contrast):
                    self.state = AF_STATE_FOCUSED
                else:
                    self.state = AF_STATE_FAILED
                self.scan_state = _IDLE
                self.scan_data = []
            else:
                self._do_scan(contrast)

    def _do_pdaf(self, phase: float, conf: float) -> None:
        phase *= self._speed("pdaf_gain")
        step_frames = self._speed("step_frames")
        if self.step_count >= step_frames:
            if abs(phase) < self._speed("pdaf_squelch"):
                self.step_count = step_frames
        else:
            phase *= self.step_count / step_frames
        slew = self._speed("max_slew")
        lo, hi = self._range()
        if phase < -slew:
            phase = -slew
            self.state = AF_STATE_FAILED if self.ftarget <= lo else AF_STATE_SCANNING
        elif phase > slew:
            phase = slew
            self.state = AF_STATE_FAILED if self.ftarget >= hi else AF_STATE_SCANNING
        else:
            self.state = AF_STATE_FOCUSED
        self.ftarget = self.fsmooth + phase

    def _find_peak(self, i: int) -> float:
        data = self.scan_data
        f = data[i][0]
        if len(data) >= 3:
            if i == 0:
                i += 1
            elif i + 1 >= len(data):
                i -= 1
            abx = data[i - 1][0] - data[i][0]
            aby = data[i - 1][1] - data[i][1]
            cbx = data[i + 1][0] - data[i][0]
            cby = data[i + 1][1] - data[i][1]
            denom = 2.0 * (aby * cbx - cby * abx)
            if abs(denom) >= 1.0 / 64.0 and denom * abx > 0.0:
                f = (aby * cbx * cbx - cby * abx * abx) / denom
                f = min(max(f, min(abx, cbx)), max(abx, cbx)) + data[i][0]
        return f

    def _do_scan(self, contrast: float) -> None:
        if not self.scan_data or contrast > self.scan_max_contrast:
            self.scan_max_contrast = contrast
            self.scan_max_index = len(self.scan_data)
        self.scan_min_contrast = min(self.scan_min_contrast, contrast)
        self.scan_data.append((self.ftarget, contrast))
        lo, hi = self._range()
        ratio, fine = self._speed("contrast_ratio"), self._speed("step_fine")
        if ((self.scan_step >= 0.0 and self.ftarget >= hi)
                or (self.scan_step <= 0.0 and self.ftarget <= lo)
                or (self.scan_state == _FINE and len(self.scan_data) >= 3)
                or contrast < ratio * self.scan_max_contrast):
            pk = self._find_peak(self.scan_max_index)
            if self.scan_state == _COARSE1 and self.scan_data[0][1] >= ratio * self.scan_max_contrast:
                self.scan_step = -self.scan_step
                self.scan_state = _COARSE2
            elif self.scan_state == _FINE or fine <= 0.0:
                self.ftarget = pk
                self.scan_state = _SETTLE
            elif self.scan_step >= 0.0:
                self.ftarget = min(pk + fine, hi)
                self.scan_step = -fine
                self.scan_state = _FINE
            else:
                self.ftarget = max(pk - fine, lo)
                self.scan_step = fine
                self.scan_state = _FINE
            self.scan_data = []
        else:
            self.ftarget += self.scan_step
        self.step_count = 0 if self.ftarget == self.fsmooth else self._speed("step_frames")


def _default_render(scene: str, size: tuple[int, int]):
    from focusd.drivers.sim.camera import _make_optics, _make_renderer

    optics = _make_optics("picam3", width=size[0], height=size[1], f_number=None)
    optics = type(optics)(optics.focal_length_mm, optics.f_number, optics.pixel_pitch_mm,
                          optics.width, optics.height, 0.0, 15.0, optics.model)
    return _make_renderer(scene, optics, bit_depth=8, samples=None, noise=True, seed=0)
