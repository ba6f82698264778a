"""SimCamera: a simulated camera that behaves like the real ones, on the thin-lens renderer.

What it models (all on a simulated frame clock, so nothing sleeps unless ``timing.realtime``):

* a lens with a published range (dioptres) that moves at most ``lens_slew_dpt_per_frame`` per frame;
* controls that take effect ``control_delay_frames`` frames after the request (libcamera's pipeline depth);
* an open-loop lens like the Camera Module 3's VCM: the metadata reports the position *commanded* for this
  frame, while the glass (and so the pixels) trails it by ``lens_lag_frames`` frames. The driver corrects
  :attr:`Frame.lens_position_dpt` by that lag (``lag_correction=True``) from its own history of reports;
* per-frame metadata (timestamps, exposure, gain, f-number, colour gains);
* a record of everything that happened (:attr:`SimCamera.requests`, :attr:`SimCamera.history`) so tests
  assert on it without sleeping;
* faults: ``stop_after_frames`` (frames stop arriving -> DriverTimeout) and ``stuck_after_frames`` (the glass
  stops moving while the reports carry on, as a jammed VCM does);
* libcamera's contrast-AF scan (a coarse pass from far to near, a fine pass around the peak), so
  ``--from-autofocus`` can keep the scan's frames.

The lens can instead follow a focus actuator (``lens_follows=``): each frame then shows the actuator's
reported position and records its ``motor_steps``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from focusd.drivers.base import (
    Camera,
    Capabilities,
    FocusActuator,
    FocusRange,
    Frame,
    option_group,
)
from focusd.drivers.errors import DriverError, DriverTimeout

#: Largest frame side the simulated camera renders (pixels).
MAX_SIDE_PX = 16384
#: Most lens samples per pixel it accepts.
MAX_SAMPLES = 4096

# A render function: lens position (dpt, the glass position during the exposure) -> sensor image
# (H, W, C) uint8/uint16. The default one is built from the sim renderer (scene + optics).
RenderFn = Callable[[float], np.ndarray]

# Camera Module 3 (Sony IMX708) facts used as defaults: f = 4.74 mm, f/1.8, 6.45 mm wide sensor.
PICAM3_FOCAL_LENGTH_MM = 4.74
PICAM3_F_NUMBER = 1.8
PICAM3_SENSOR_WIDTH_MM = 6.45

# Raspberry Pi's AF tuning (rpi/af.cpp defaults): coarse 1.0 dpt, fine 0.25 dpt, stop a pass when the
# contrast falls below 0.75 x its peak.
AF_STEP_COARSE_DPT = 1.0
AF_STEP_FINE_DPT = 0.25
AF_CONTRAST_RATIO = 0.75


@dataclass(frozen=True)
class SimFrameRecord:
    """What the simulation knows about one delivered frame (the truth tests compare against)."""

    index: int
    timestamp_ns: int
    glass_dpt: float  # position of the glass during the exposure: what the pixels show
    commanded_dpt: float  # position commanded this frame (= what the metadata reports)
    target_dpt: float  # the control value in effect this frame


def contrast_figure_of_merit(pixels: np.ndarray) -> float:
    """Sum of squared horizontal+vertical differences of the green (or only) channel, per pixel."""
    g = pixels[..., 1] if pixels.ndim == 3 and pixels.shape[2] >= 3 else pixels.reshape(pixels.shape[:2])
    g = g.astype(np.float32)
    dx = np.diff(g, axis=1)
    dy = np.diff(g, axis=0)
    return float(np.mean(dx * dx) + np.mean(dy * dy))


@dataclass(frozen=True)
class SimTiming:
    """The simulated camera's clock and lens dynamics.

    frame_rate_fps : float
        Frame clock.
    lens_slew_dpt_per_frame : float or None
        Lens speed limit (None: reaches the target in one frame).
    control_delay_frames : int
        Frames between a request and the frame whose control list carries it.
    lens_lag_frames : int
        Frames the glass trails the commanded (reported) position.
    lag_correction : bool
        Whether :attr:`Frame.lens_position_dpt` is corrected for ``lens_lag_frames`` (True, as a
        driver that measured its lag does) or is simply the reported value (False, the naive
        driver).
    realtime : bool
        Sleep to keep the frame clock in real time (for demos); tests leave it False. After an
        idle gap (no frame read for more than a frame period) the pacing restarts from the next
        read, as a streaming sensor's next frame is due within a period.
    start_time_ns : int
        Timestamp of the first frame.
    """

    frame_rate_fps: float = 30.0
    lens_slew_dpt_per_frame: float | None = 1.5
    control_delay_frames: int = 1
    lens_lag_frames: int = 1
    lag_correction: bool = True
    realtime: bool = False
    start_time_ns: int = 0


@dataclass(frozen=True)
class SimSensor:
    """The simulated sensor: exposure settings, encoding, rendering quality and noise.

    exposure_us, analogue_gain, colour_gains : what each frame's metadata reports.
    bit_depth : 8 or 16.
    samples : int, optional
        Lens samples per pixel of the renderer (default: the renderer's own choice).
    noise : bool
        Poisson-Gaussian sensor noise.
    seed : int
        Noise and texture seed.
    """

    exposure_us: float = 10000.0
    analogue_gain: float = 1.0
    colour_gains: tuple[float, float] = (1.9, 1.6)
    bit_depth: int = 8
    samples: int | None = None
    noise: bool = True
    seed: int = 0


@dataclass(frozen=True)
class SimFaults:
    """Fault injection: ``stop_after_frames`` (frames stop arriving -> DriverTimeout) and
    ``stuck_after_frames`` (the glass stops moving while the reports carry on)."""

    stop_after_frames: int | None = None
    stuck_after_frames: int | None = None


@dataclass(frozen=True)
class SimAutofocus:
    """The contrast-AF scan's tuning (Raspberry Pi's rpi/af.cpp defaults)."""

    step_coarse_dpt: float = AF_STEP_COARSE_DPT
    step_fine_dpt: float = AF_STEP_FINE_DPT
    contrast_ratio: float = AF_CONTRAST_RATIO


class SimCamera(Camera):
    """A simulated camera (see the module docstring for the model).

    Parameters
    ----------
    scene : str or Scene object
        A scene name from :data:`focusd.drivers.sim.scene.SCENES`, or a scene object. Ignored when
        ``render`` is given.
    size : (width, height)
        Frame size in pixels.
    optics : "picam3" | "dslr" | SimOptics
        Simulated camera optics (the sim renderer's presets).
    render : callable, optional
        ``render(lens_position_dpt) -> (H, W, C) uint8/uint16`` replacing the renderer (for control-logic
        tests and custom pictures). ``camera_info`` then comes from ``focal_length_mm``/``f_number``/
        ``pixel_pitch_mm``.
    focus_range : FocusRange or (near_dpt, far_dpt), optional
        Lens range; default the optics preset's.
    timing : SimTiming or dict
        Frame clock, lens slew, control delay, lens lag and its correction, real-time pacing.
    sensor : SimSensor or dict
        Exposure metadata, bit depth, lens samples, noise, seed.
    faults : SimFaults or dict
        Fault injection (see the module docstring).
    autofocus : SimAutofocus or dict
        The contrast-AF scan's steps and stopping ratio.
    initial_position_dpt : float, optional
        Where the lens starts (default the far end).
    lens_follows : FocusActuator or callable, optional
        Take the lens position from an actuator (its ``position_dpt`` and ``motor_steps``) or a callable.
    clock_ns, sleep : callables, optional
        Injected real-time clock and sleep (used only with ``timing.realtime``).
    """

    driver_name = "sim"

    def __init__(
        self,
        scene: Any = "layers",
        *,
        size: tuple[int, int] = (320, 240),
        optics: Any = "picam3",
        render: RenderFn | None = None,
        focus_range: FocusRange | tuple[float, float] | None = None,
        f_number: float | None = None,
        focal_length_mm: float | None = None,
        pixel_pitch_mm: float | None = None,
        timing: SimTiming | dict[str, Any] = SimTiming(),
        sensor: SimSensor | dict[str, Any] = SimSensor(),
        faults: SimFaults | dict[str, Any] = SimFaults(),
        autofocus: SimAutofocus | dict[str, Any] = SimAutofocus(),
        initial_position_dpt: float | None = None,
        lens_follows: FocusActuator | Callable[[], float] | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
    ):
        super().__init__()
        timing = option_group(SimTiming, timing, "timing", "sim camera")
        sensor = option_group(SimSensor, sensor, "sensor", "sim camera")
        faults = option_group(SimFaults, faults, "faults", "sim camera")
        autofocus = option_group(SimAutofocus, autofocus, "autofocus", "sim camera")
        frame_rate_fps, lens_slew_dpt_per_frame = timing.frame_rate_fps, timing.lens_slew_dpt_per_frame
        control_delay_frames, lens_lag_frames = timing.control_delay_frames, timing.lens_lag_frames
        bit_depth, samples = sensor.bit_depth, sensor.samples
        width, height = (int(v) for v in size)
        if width < 2 or height < 2:
            raise ValueError(f"sim camera: size must be at least 2x2 pixels, got {size!r}")
        if frame_rate_fps <= 0:
            raise ValueError(f"sim camera: frame_rate_fps must be > 0, got {frame_rate_fps}")
        if control_delay_frames < 0 or lens_lag_frames < 0:
            raise ValueError("sim camera: control_delay_frames and lens_lag_frames must be >= 0")
        if lens_slew_dpt_per_frame is not None and lens_slew_dpt_per_frame <= 0:
            raise ValueError("sim camera: lens_slew_dpt_per_frame must be > 0 or None (instant)")
        if bit_depth not in (8, 16):
            raise ValueError(f"sim camera: bit_depth must be 8 or 16, got {bit_depth}")
        if width > MAX_SIDE_PX or height > MAX_SIDE_PX:
            raise ValueError(f"sim camera: size {width}x{height} is larger than {MAX_SIDE_PX} "
                             "pixels a side")
        from focusd.drivers.sim.render import MIN_SAMPLES

        if samples is not None and not (isinstance(samples, int) and not isinstance(samples, bool)
                                        and MIN_SAMPLES <= samples <= MAX_SAMPLES):
            raise ValueError(f"sim camera: samples must be an integer in {MIN_SAMPLES}.."
                             f"{MAX_SAMPLES} (lens samples per pixel) or left out, got {samples!r}")
        if isinstance(scene, str):
            from focusd.drivers.sim.scene import SCENES

            if scene not in SCENES:
                raise ValueError(f"sim camera: unknown scene {scene!r}; choose from "
                                 f"{', '.join(SCENES)}")
        self._width, self._height = width, height
        self._bit_depth = bit_depth
        self._frame_period_ns = int(round(1e9 / frame_rate_fps))
        self._frame_rate = float(frame_rate_fps)
        self._slew = lens_slew_dpt_per_frame
        self._control_delay = int(control_delay_frames)
        self._lens_lag = int(lens_lag_frames)
        self._lag_correction = bool(timing.lag_correction)
        self._exposure_us = float(sensor.exposure_us)
        self._gain = float(sensor.analogue_gain)
        self._colour_gains = tuple(float(g) for g in sensor.colour_gains)
        self._realtime = timing.realtime
        self._stop_after = faults.stop_after_frames
        self._stuck_after = faults.stuck_after_frames
        self._follows = lens_follows
        self._start_time_ns = int(timing.start_time_ns)
        self._clock_ns = clock_ns
        self._sleep = sleep
        self._af = (float(autofocus.step_coarse_dpt), float(autofocus.step_fine_dpt),
                    float(autofocus.contrast_ratio))
        self._scene_arg, self._optics_arg = scene, optics
        self._samples, self._noise, self._seed = samples, sensor.noise, int(sensor.seed)

        self._optics = None
        self._render_fn = render
        if render is None:
            self._optics = _make_optics(optics, width=width, height=height, f_number=f_number)
            preset_range = _default_focus_range(self._optics)
            self._focal_length_mm = float(self._optics.focal_length_mm)
            self._f_number = float(self._optics.f_number)
            self._pixel_pitch_mm = float(self._optics.pixel_pitch_mm)
        else:
            preset_range = (10.0, 0.0)
            self._focal_length_mm = float(focal_length_mm or PICAM3_FOCAL_LENGTH_MM)
            self._f_number = float(f_number or PICAM3_F_NUMBER)
            self._pixel_pitch_mm = float(pixel_pitch_mm or PICAM3_SENSOR_WIDTH_MM / width)
        if isinstance(lens_follows, FocusActuator):
            self._range = lens_follows.focus_range
        elif focus_range is None:
            self._range = FocusRange(*preset_range)
        elif isinstance(focus_range, FocusRange):
            self._range = focus_range
        else:
            self._range = FocusRange(*focus_range)
        start = self._range.far_dpt if initial_position_dpt is None else initial_position_dpt
        self._initial_position = self._range.check(start, device=self.name)

        #: (frame index the request was made before, requested dpt) for every request.
        self.requests: list[tuple[int, float]] = []
        #: One :class:`SimFrameRecord` per delivered frame.
        self.history: list[SimFrameRecord] = []
        #: Times ``realtime`` pacing restarted its clock after frames went unread (idle gaps).
        self.realtime_reanchors = 0
        self._reset_state()

    # ----------------------------------------------------------------- device
    def _reset_state(self) -> None:
        self._next_index = 0
        self._pending: list[tuple[int, float]] = []  # (frame index it takes effect, target)
        self._target = self._initial_position
        self._commanded: list[float] = []
        self._render_cache: dict[float, np.ndarray] = {}
        self._last_requested: float | None = None
        self._realtime_origin_ns = None

    def _open(self) -> None:
        if self._render_fn is None:
            self._render_fn = _make_renderer(
                self._scene_arg,
                self._optics,
                bit_depth=self._bit_depth,
                samples=self._samples,
                noise=self._noise,
                seed=self._seed,
            )
        self._reset_state()

    def _close(self) -> None:
        self._pending.clear()
        self._render_cache.clear()

    @property
    def name(self) -> str:
        return f"sim camera ({self._width}x{self._height})"

    @property
    def focus_range(self) -> FocusRange:
        return self._range

    @property
    def capabilities(self) -> Capabilities:
        return Capabilities(
            pixels=True,
            reports_lens_position=True,
            lens_lag_frames=self._lens_lag if self._lag_correction else 0,
            lens_slew_dpt_per_frame=self._slew,
            frame_rate_fps=self._frame_rate,
            autofocus=self._follows is None,
        )

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (self._height, self._width, 3)

    @property
    def frame_dtype(self) -> np.dtype:
        return np.dtype(np.uint8 if self._bit_depth == 8 else np.uint16)

    @property
    def frame_period_ns(self) -> int:
        return self._frame_period_ns

    @property
    def frames_delivered(self) -> int:
        return self._next_index

    def camera_info(self) -> dict[str, Any]:
        return {
            "model": "focusd SimCamera",
            "focal_length_mm": self._focal_length_mm,
            "f_number": self._f_number,
            "pixel_pitch_mm": self._pixel_pitch_mm,
            "width": self._width,
            "height": self._height,
            "extra": {
                "driver": "sim",
                "scene": self._scene_arg if isinstance(self._scene_arg, str) else None,
                "lens_slew_dpt_per_frame": self._slew,
                "control_delay_frames": self._control_delay,
                "lens_lag_frames": self._lens_lag,
                "frame_rate_fps": self._frame_rate,
            },
        }

    def _lock_exposure(self) -> dict[str, Any]:
        # The simulated exposure never drifts: it is frozen from the start.
        return {
            "exposure_us": self._exposure_us,
            "analogue_gain": self._gain,
            "colour_gains": self._colour_gains,
            "frame_duration_us": self._frame_period_ns / 1000.0,
        }

    # ------------------------------------------------------------------ focus
    def _request_lens_position(self, position_dpt: float) -> None:
        if self._follows is not None:
            raise DriverError(
                f"{self.name}: the lens follows a focus actuator; move the actuator, not the camera lens"
            )
        self.requests.append((self._next_index, position_dpt))
        self._pending.append((self._next_index + self._control_delay, position_dpt))
        self._last_requested = position_dpt

    def _commanded_at(self, index: int) -> float:
        return self._commanded[index] if index >= 0 else self._initial_position

    # ----------------------------------------------------------------- frames
    def _next_frame(self, timeout_s: float) -> Frame:
        k = self._next_index
        if self._stop_after is not None and k >= self._stop_after:
            if self._realtime:
                self._sleep(timeout_s)
            raise DriverTimeout(
                f"{self.name}: no frame within {timeout_s:g} s (frame {k}); check the camera cable and "
                "that nothing else holds the camera"
            )
        motor_steps = None
        if self._follows is not None:
            if isinstance(self._follows, FocusActuator):
                follow = self._follows.position_dpt
                motor_steps = self._follows.motor_steps
            else:
                follow = self._follows()
            commanded = self._initial_position if follow is None else float(follow)
            self._target = commanded
            glass = commanded
        else:
            still_pending = []
            for when, target in self._pending:
                if when <= k:
                    self._target = target
                else:
                    still_pending.append((when, target))
            self._pending = still_pending
            previous = self._commanded_at(k - 1)
            step = self._target - previous
            if self._slew is not None:
                step = float(np.clip(step, -self._slew, self._slew))
            commanded = previous + step
        self._commanded.append(commanded)
        if self._follows is None:
            glass_index = k - self._lens_lag
            if self._stuck_after is not None:
                glass_index = min(glass_index, self._stuck_after - 1 - self._lens_lag)
            glass = self._commanded_at(glass_index)

        timestamp = self._start_time_ns + k * self._frame_period_ns
        if self._realtime:
            self._wait_real_time(k)
        pixels = self._render(glass)
        self._next_index = k + 1
        self.history.append(SimFrameRecord(k, timestamp, glass, commanded, self._target))

        reported = commanded
        if self._follows is not None:
            in_effect = glass
        elif self._lag_correction:
            in_effect = self._commanded_at(k - self._lens_lag)
        else:
            in_effect = reported
        return Frame(
            pixels=pixels,
            lens_position_dpt=in_effect,
            lens_position_requested_dpt=self._last_requested
            if self._follows is None
            else float(glass),
            lens_position_reported_dpt=reported,
            timestamp_ns=timestamp,
            sensor_timestamp_ns=timestamp,
            exposure_us=self._exposure_us,
            analogue_gain=self._gain,
            f_number=self._f_number,
            colour_gains=self._colour_gains,
            motor_steps=motor_steps,
            extra={"frame_index": k, "frame_duration_us": self._frame_period_ns / 1000.0},
        )

    def _wait_real_time(self, k: int) -> None:
        now = self._clock_ns()
        due = None if self._realtime_origin_ns is None else \
            self._realtime_origin_ns + k * self._frame_period_ns
        if due is None or now - due > self._frame_period_ns:
            # First frame, or nobody read frames for more than a period (idle between sweeps, or
            # a consumer slower than the sensor): a streaming sensor has a fresh frame ready now,
            # and the following ones come a period apart. Without re-anchoring the clock the
            # frames owed for the idle gap would arrive as an unpaced burst.
            self._realtime_origin_ns = now - k * self._frame_period_ns
            self.realtime_reanchors += due is not None
            return
        if due > now:
            self._sleep((due - now) / 1e9)

    def _render(self, glass_dpt: float) -> np.ndarray:
        # Settling repeats positions: render each glass position once, unless the render function
        # draws fresh sensor noise per frame (the default renderer), which it caches itself.
        key = round(float(glass_dpt), 6)
        if getattr(self._render_fn, "fresh_noise", False):
            image = np.asarray(self._render_fn(key))
            if image.shape != self.frame_shape:
                raise DriverError(
                    f"{self.name}: render function returned shape {image.shape}, expected "
                    f"{self.frame_shape}"
                )
            return image
        image = self._render_cache.get(key)
        if image is None:
            if len(self._render_cache) > 256:
                self._render_cache.clear()
            image = np.asarray(self._render_fn(key))
            if image.shape != self.frame_shape:
                raise DriverError(
                    f"{self.name}: render function returned shape {image.shape}, expected "
                    f"{self.frame_shape}"
                )
            self._render_cache[key] = image
        return image.copy()

    # -------------------------------------------------------------- autofocus
    def _settled_frame(self, target: float, timeout_s: float, frames: list[Frame]) -> Frame:
        """Request ``target`` and collect frames until the glass is there; return the settled one."""
        self._request_lens_position(target)
        limit = self._control_delay + self._lens_lag + 2
        if self._slew is not None:
            limit += int(np.ceil(self._range.span_dpt / self._slew))
        for _ in range(limit):
            frame = self._next_frame(timeout_s)
            frames.append(frame)
            if abs(frame.lens_position_dpt - target) < 1e-9 and abs(
                self._commanded_at(self._next_index - 1 - self._lens_lag) - target
            ) < 1e-9:
                return frame
        raise DriverError(f"{self.name}: lens did not settle at {target:g} dpt during the AF scan")

    def _autofocus_scan(self, timeout_s: float) -> list[Frame]:
        """libcamera-style contrast AF (AfMode auto + AfTrigger start): coarse then fine pass."""
        step_coarse, step_fine, ratio = self._af
        far, near = self._range.far_dpt, self._range.near_dpt
        frames: list[Frame] = []

        def scan(positions: list[float], phase: str) -> list[tuple[float, float]]:
            scores: list[tuple[float, float]] = []
            best = -1.0
            for p in positions:
                frame = self._settled_frame(p, timeout_s, frames)
                fom = contrast_figure_of_merit(frame.pixels)
                frame.extra.update({"af_state": "scanning", "af_phase": phase, "focus_fom": fom})
                scores.append((p, fom))
                best = max(best, fom)
                # Past the peak and clearly falling: stop the pass, as rpi's AF does.
                if len(scores) >= 3 and fom < ratio * best and scores[-2][1] < best:
                    break
            return scores

        coarse_positions = list(np.arange(far, near + 1e-9, step_coarse))
        if coarse_positions[-1] < near - 1e-9:
            coarse_positions.append(near)
        coarse = scan([float(p) for p in coarse_positions], "coarse")
        peak = max(coarse, key=lambda pf: pf[1])[0]
        lo, hi = max(far, peak - step_coarse), min(near, peak + step_coarse)
        fine_positions = [float(p) for p in np.arange(lo, hi + 1e-9, step_fine)]
        fine = scan(fine_positions, "fine")
        best_p = _parabolic_peak(fine)
        final = self._settled_frame(self._range.clamp(best_p), timeout_s, frames)
        final.extra.update(
            {"af_state": "focused", "af_phase": "final",
             "focus_fom": contrast_figure_of_merit(final.pixels)}
        )
        for frame in frames:
            frame.extra.setdefault("af_state", "scanning")
        return frames


def _parabolic_peak(scores: list[tuple[float, float]]) -> float:
    """Position of the contrast peak, refined by a parabola through the best sample and its neighbours."""
    i = max(range(len(scores)), key=lambda j: scores[j][1])
    if 0 < i < len(scores) - 1:
        (p0, f0), (p1, f1), (_p2, f2) = scores[i - 1], scores[i], scores[i + 1]
        denom = f0 - 2 * f1 + f2
        if denom < 0:
            return p1 + 0.5 * (p1 - p0) * (f0 - f2) / denom
    return scores[i][0]


# ------------------------------------------------------------------ the sim renderer behind the camera
# (focusd.drivers.sim.scene / render, the sim engineer's thin-lens renderer; imported on first use.)

def _make_optics(optics: Any, *, width: int, height: int, f_number: float | None):
    from focusd.drivers.sim import scene as sim_scene

    if isinstance(optics, str):
        optics = sim_scene.SimOptics.preset(optics, width=width, height=height)
    elif (optics.width, optics.height) != (width, height):
        raise ValueError(
            f"sim camera: optics are {optics.width}x{optics.height} but size is {width}x{height}"
        )
    if f_number is not None:
        optics = dataclasses.replace(optics, f_number=float(f_number))
    return optics


def _default_focus_range(optics: Any) -> tuple[float, float]:
    """(near_dpt, far_dpt) of the optics' lens (SimOptics.lens_max_dpt / lens_min_dpt)."""
    return float(optics.lens_max_dpt), float(optics.lens_min_dpt)


def _make_renderer(scene: Any, optics: Any, *, bit_depth: int, samples: int | None, noise: bool,
                   seed: int) -> RenderFn:
    """A render function ``lens_position_dpt -> sensor image`` on the sim renderer: thin-lens
    irradiance, then the capture model (noise, clipping, sRGB) with a per-call seeded generator."""
    from focusd.drivers.sim import render as sim_render
    from focusd.drivers.sim import scene as sim_scene

    if isinstance(scene, str):
        scene = sim_scene.make_scene(scene, seed=seed)
    rng = np.random.default_rng(seed)
    cache: dict[float, np.ndarray] = {}

    def render(lens_position_dpt: float) -> np.ndarray:
        # The optics are deterministic, the sensor is not: cache the irradiance per lens position
        # (settling revisits positions) and draw fresh noise for every frame.
        irradiance = cache.get(lens_position_dpt)
        if irradiance is None:
            if len(cache) > 64:
                cache.clear()
            irradiance = sim_render.render_irradiance(scene, optics, lens_position_dpt, samples=samples)
            cache[lens_position_dpt] = irradiance
        return sim_render.capture(irradiance, f_number=optics.f_number, base_f_number=optics.f_number,
                                  bit_depth=bit_depth, rng=rng, noise=noise)

    render.fresh_noise = noise  # tells SimCamera not to cache whole frames
    return render


def banded_depth_render(
    depths_dpt: tuple[float, ...] | list[float],
    size: tuple[int, int] = (64, 48),
    *,
    blur_px_per_dpt: float = 2.0,
    seed: int = 0,
    bit_depth: int = 8,
) -> RenderFn:
    """A fast stand-in render function: vertical bands of random texture, band ``i`` sharp at
    ``depths_dpt[i]`` and Gaussian-blurred by ``blur_px_per_dpt * |P - depth|`` pixels elsewhere.

    Not thin-lens physics (no magnification change, no occlusion): for control-logic tests, daemon
    tests and demos that need many frames quickly with a known "true depth" per column band.
    Returns ``render(lens_position_dpt) -> (H, W, 3)`` uint8/uint16.
    """
    import cv2

    width, height = size
    rng = np.random.default_rng(seed)
    texture = rng.random((height, width, 3), dtype=np.float32)
    # Smooth a little so the texture has structure at several scales, like a photograph.
    texture = 0.5 * texture + 0.5 * cv2.GaussianBlur(texture, (0, 0), 1.5)
    bands = np.minimum((np.arange(width) * len(depths_dpt)) // width, len(depths_dpt) - 1)
    scale = 255.0 if bit_depth == 8 else 65535.0
    dtype = np.uint8 if bit_depth == 8 else np.uint16

    def render(lens_position_dpt: float) -> np.ndarray:
        out = np.empty_like(texture)
        for i, depth in enumerate(depths_dpt):
            sigma = blur_px_per_dpt * abs(float(lens_position_dpt) - float(depth))
            img = cv2.GaussianBlur(texture, (0, 0), sigma) if sigma > 0.05 else texture
            cols = bands == i
            out[:, cols] = img[:, cols]
        return np.clip(out * scale + 0.5, 0, scale).astype(dtype)

    return render
