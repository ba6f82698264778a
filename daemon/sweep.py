"""The sweep engine: plan the lens positions of a focal stack, then capture it into RAM.

``plan_sweep`` is pure (focus range, optics and limits in, a :class:`SweepPlan` out); ``run_sweep``
executes a plan on any :class:`~focusd.drivers.base.Camera` (optionally paired with a
:class:`~focusd.drivers.base.FocusActuator`) into one preallocated ``(Z, H, W, C)`` array (its own, or
the caller's ``out=``, e.g. the daemon's shared-memory segment) and returns a
:class:`~focusd.pipeline.stack.FocalStack`. Positions are in dioptres and visited far -> near, always
approaching from the same side (no backlash, and the lens travels once across its range).

Typical use (what ``focusd capture`` and the daemon do)::

    with open_camera("sim", scene="layers") as cam:
        plan = plan_sweep(cam.focus_range, slices=16, frame_shape=cam.frame_shape)
        stack = run_sweep(cam, plan, options=SweepOptions(timeout_s=2.0), cancel=stop_event)
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from focusd.drivers.base import Camera, FocusActuator, FocusRange, Frame
from focusd.drivers.errors import DriverError, DriverTimeout, SweepAborted
from focusd.pipeline.errors import FocusdError
from focusd.pipeline.stack import CameraInfo, FocalStack, FrameInfo, available_memory_bytes

__all__ = [
    "SweepPlan",
    "SweepPlanError",
    "LensNotSettledError",
    "max_spacing_dpt",
    "depth_range_from_sharpness",
    "occupied_depth_range",
    "plan_positions",
    "plan_sweep",
    "refine_plan",
    "run_sweep",
    "sharpness_map",
    "merge_autofocus_ramp",
    "run_autofocus_ramp",
]

DEFAULT_SLICES = 16
DEFAULT_PRESWEEP_SLICES = 8
# A frame counts as settled when its in-effect lens position is this close to the target (dpt).
SETTLE_TOLERANCE_DPT = 1e-3
# Plans beyond this many slices are almost certainly a unit mistake (e.g. mm for dpt).
MAX_SLICES = 1024


class SweepPlanError(FocusdError, ValueError):
    """A sweep cannot be planned as asked (the message names the parameter and the fix)."""


class LensNotSettledError(DriverError):
    """The lens never reported the requested position within the frame budget (stuck or slow lens)."""


class _Optics(Protocol):
    focal_length_mm: float
    f_number: float
    pixel_pitch_mm: float


@dataclass(frozen=True)
class SweepPlan:
    """Where to focus, in capture order (ascending dioptres: far -> near).

    ``presweep_positions_dpt`` (possibly empty) is a coarse pass to run first; ``run_sweep`` then replaces
    the fine positions by ones covering only the depth range the scene occupies (:func:`refine_plan`),
    keeping ``spacing_dpt`` (when the plan came from ``max_blur_px``) or the slice count.
    """

    positions_dpt: tuple[float, ...]
    near_dpt: float
    far_dpt: float
    spacing_dpt: float
    max_blur_px: float | None = None
    presweep_positions_dpt: tuple[float, ...] = ()
    frame_shape: tuple[int, ...] | None = None
    frame_dtype: str | None = None
    lens_range: tuple[float, float] = field(default=(0.0, 0.0))

    @property
    def slices(self) -> int:
        return len(self.positions_dpt)

    def nbytes(self, frame_shape: Sequence[int] | None = None, dtype: Any = None) -> int | None:
        """RAM the stack needs (bytes), or None when the frame shape is unknown."""
        shape = frame_shape if frame_shape is not None else self.frame_shape
        if shape is None:
            return None
        itemsize = np.dtype(dtype if dtype is not None else (self.frame_dtype or np.uint8)).itemsize
        return int(self.slices * math.prod(shape) * itemsize)

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["slices"] = self.slices
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in out.items()}


def plan_positions(focus_range: FocusRange, positions_dpt: Sequence[float], *,
                   frame_shape: Sequence[int] | None = None, frame_dtype: Any = np.uint8) -> SweepPlan:
    """A plan visiting exactly ``positions_dpt`` (sorted far -> near), each checked against the range."""
    positions = sorted(focus_range.check(p, device="sweep plan") for p in positions_dpt)
    if not positions:
        raise SweepPlanError("positions_dpt is empty; give at least one lens position")
    if len(positions) > MAX_SLICES:
        raise SweepPlanError(f"{len(positions)} positions is more than {MAX_SLICES}")
    gaps = np.diff(positions)
    return SweepPlan(
        positions_dpt=tuple(float(p) for p in positions), near_dpt=positions[-1], far_dpt=positions[0],
        spacing_dpt=float(gaps.max()) if gaps.size else 0.0,
        frame_shape=None if frame_shape is None else tuple(int(v) for v in frame_shape),
        frame_dtype=np.dtype(frame_dtype).name, lens_range=(focus_range.near_dpt, focus_range.far_dpt),
    )


def max_spacing_dpt(max_blur_px: float, optics: _Optics, near_dpt: float) -> float:
    """The largest slice spacing (dpt) that keeps every point within ``max_blur_px`` of its nearest slice.

    A point halfway between two slices ``dP`` apart is defocused by ``dP / 2`` in each; its blur radius is
    ``A * S * (dP / 2) / 1000 / pitch`` pixels (paper Eq. 1 in dioptres, A = f / 2N). ``S`` grows with the
    focus dioptres, so it is taken at ``near_dpt`` (the worst case).
    """
    f, n, pitch = float(optics.focal_length_mm), float(optics.f_number), float(optics.pixel_pitch_mm)
    if min(f, n, pitch) <= 0:
        raise SweepPlanError(
            f"optics need positive focal_length_mm, f_number, pixel_pitch_mm, got {f}, {n}, {pitch}"
        )
    denom = 1.0 - f * near_dpt / 1000.0
    if denom <= 0:
        raise SweepPlanError(f"near_dpt={near_dpt} lies inside the focal length ({f} mm)")
    sensor_mm = f / denom
    aperture_mm = f / (2.0 * n)
    return 2.0 * float(max_blur_px) * pitch * 1000.0 / (aperture_mm * sensor_mm)


def _evenly(far: float, near: float, slices: int) -> tuple[float, ...]:
    if slices == 1:
        return (near,)
    return tuple(float(p) for p in np.linspace(far, near, slices))


def plan_sweep(
    focus_range: FocusRange,
    *,
    near_dpt: float | None = None,
    far_dpt: float | None = None,
    slices: int | None = None,
    max_blur_px: float | None = None,
    optics: _Optics | None = None,
    presweep: bool = False,
    presweep_slices: int = DEFAULT_PRESWEEP_SLICES,
    frame_shape: Sequence[int] | None = None,
    frame_dtype: Any = np.uint8,
    memory_limit_bytes: int | None = None,
) -> SweepPlan:
    """Plan a sweep evenly spaced in dioptres between ``far_dpt`` and ``near_dpt``.

    Parameters
    ----------
    focus_range : FocusRange
        The lens's reachable range (``camera.focus_range``); near/far default to its ends.
    near_dpt, far_dpt : float, optional
        Nearest and farthest focus of the sweep, dioptres (0 = infinity), inside ``focus_range``.
    slices : int, optional
        Number of slices (default 16 unless ``max_blur_px`` is given).
    max_blur_px : float, optional
        Instead of ``slices``: the largest blur radius (pixels) any point in range may have in its
        sharpest slice; needs ``optics`` (focal_length_mm, f_number, pixel_pitch_mm).
    presweep : bool
        Plan a coarse pre-sweep of ``presweep_slices`` positions whose result narrows the fine sweep to
        the depth range the scene occupies (done by :func:`run_sweep`).
    frame_shape, frame_dtype : optional
        ``(H, W, C)`` and dtype of the frames, to refuse plans that do not fit in RAM
        (``memory_limit_bytes``, default 80% of MemAvailable).

    Raises
    ------
    FocusRangeError
        near/far outside the lens range.
    SweepPlanError
        zero or too many slices, both ``slices`` and ``max_blur_px``, missing optics, not enough RAM.
    """
    device = "sweep plan"
    near = focus_range.near_dpt if near_dpt is None else focus_range.check(near_dpt, device=device)
    far = focus_range.far_dpt if far_dpt is None else focus_range.check(far_dpt, device=device)
    if near < far:
        raise SweepPlanError(
            f"near_dpt ({near:g}) must be >= far_dpt ({far:g}): near focus has MORE dioptres "
            "(1000 / distance_mm); swap them"
        )
    if slices is not None and max_blur_px is not None:
        raise SweepPlanError("give either slices or max_blur_px, not both")
    if max_blur_px is not None:
        if optics is None:
            raise SweepPlanError(
                "max_blur_px needs optics (focal_length_mm, f_number, pixel_pitch_mm); give optics= "
                "or a slice count"
            )
        if not (max_blur_px > 0 and math.isfinite(max_blur_px)):
            raise SweepPlanError(f"max_blur_px must be a positive number of pixels, got {max_blur_px}")
        spacing = max_spacing_dpt(max_blur_px, optics, near)
        count = 1 if near - far <= 0 else int(math.ceil((near - far) / spacing - 1e-9)) + 1
    else:
        count = DEFAULT_SLICES if slices is None else int(slices)
        if count < 1:
            raise SweepPlanError(f"slices must be at least 1, got {slices}")
        spacing = (near - far) / (count - 1) if count > 1 else 0.0
    if count > MAX_SLICES:
        raise SweepPlanError(
            f"the plan needs {count} slices (more than {MAX_SLICES}); raise max_blur_px or narrow "
            "near_dpt/far_dpt"
        )
    if count > 1 and near - far <= 0:
        raise SweepPlanError(f"{count} slices need near_dpt > far_dpt, both are {near:g}")
    if presweep and presweep_slices < 2:
        raise SweepPlanError(f"presweep_slices must be at least 2, got {presweep_slices}")

    plan = SweepPlan(
        positions_dpt=_evenly(far, near, count),
        near_dpt=near,
        far_dpt=far,
        spacing_dpt=float(spacing),
        max_blur_px=None if max_blur_px is None else float(max_blur_px),
        presweep_positions_dpt=_evenly(far, near, presweep_slices) if presweep else (),
        frame_shape=None if frame_shape is None else tuple(int(v) for v in frame_shape),
        frame_dtype=np.dtype(frame_dtype).name,
        lens_range=(focus_range.near_dpt, focus_range.far_dpt),
    )
    needed = plan.nbytes()
    if needed is not None:
        limit = memory_limit_bytes
        if limit is None:
            available = available_memory_bytes()
            limit = None if available is None else int(available * 0.8)
        if limit is not None and needed > limit:
            raise SweepPlanError(
                f"{count} slices of {'x'.join(map(str, plan.frame_shape))} {plan.frame_dtype} need "
                f"{needed / 2**30:.2f} GiB of RAM but only {limit / 2**30:.2f} GiB is allowed; use fewer "
                "slices (or a larger max_blur_px) or a smaller frame size"
            )
    return plan


def sharpness_map(frame: np.ndarray, *, block: int = 8) -> np.ndarray:
    """Per-block local contrast energy (h, w) float32 of one frame (green channel, Laplacian^2)."""
    import cv2

    g = frame[..., 1] if frame.ndim == 3 and frame.shape[2] >= 3 else frame.reshape(frame.shape[:2])
    g = g.astype(np.float32)
    lap = cv2.Laplacian(g, cv2.CV_32F, ksize=3)
    energy = cv2.blur(lap * lap, (block, block))
    return energy[block // 2 :: block, block // 2 :: block]


def occupied_depth_range(
    frames: np.ndarray,
    positions_dpt: Sequence[float],
    *,
    block: int = 8,
    texture_quantile: float = 0.5,
    coverage_quantile: float = 0.02,
    min_response: float = 0.25,
) -> tuple[float, float]:
    """The (far_dpt, near_dpt) the scene occupies, from a coarse sweep.

    Each image block votes for the slice where it is sharpest (Laplacian energy); only blocks whose best
    sharpness is in the top ``1 - texture_quantile`` and whose sharpness varies by more than
    ``min_response`` (relative) across the sweep vote (flat blocks and blocks in focus everywhere have no
    usable depth); with no votes the whole swept range is returned. The range spans the
    ``coverage_quantile`` .. ``1 - coverage_quantile`` quantiles of the votes, widened by one coarse step on
    each side (a surface between two coarse slices is sharpest in either).

    frames : (Z, H, W, C) ndarray or sequence of (H, W, C) frames, any dtype;
    positions_dpt : (Z,) dioptres.
    """
    positions = np.asarray(positions_dpt, dtype=np.float64)
    if len(frames) != positions.size or positions.size < 2:
        raise SweepPlanError("occupied_depth_range needs >= 2 frames with one position each")
    return depth_range_from_sharpness(
        np.stack([sharpness_map(f, block=block) for f in frames]), positions,
        texture_quantile=texture_quantile, coverage_quantile=coverage_quantile,
        min_response=min_response,
    )


def depth_range_from_sharpness(
    maps: np.ndarray,
    positions_dpt: Sequence[float],
    *,
    texture_quantile: float = 0.5,
    coverage_quantile: float = 0.02,
    min_response: float = 0.25,
) -> tuple[float, float]:
    """:func:`occupied_depth_range` from per-slice :func:`sharpness_map` s ``(Z, h, w)``."""
    positions = np.asarray(positions_dpt, dtype=np.float64)
    order = np.argsort(positions)
    positions = positions[order]
    maps = np.asarray(maps)[order]
    best = maps.argmax(axis=0)
    peak = maps.max(axis=0)
    textured = peak >= np.quantile(peak, texture_quantile)
    # A block votes only if focus visibly changes its sharpness; where the whole sweep is within the
    # depth of field (or the block is noise), argmax is arbitrary.
    textured &= peak > (1.0 + min_response) * maps.min(axis=0)
    if not np.any(textured):
        return float(positions[0]), float(positions[-1])
    votes = positions[best[textured]]
    lo = float(np.quantile(votes, coverage_quantile, method="lower"))
    hi = float(np.quantile(votes, 1.0 - coverage_quantile, method="higher"))
    i_lo = max(int(np.searchsorted(positions, lo)) - 1, 0)
    i_hi = min(int(np.searchsorted(positions, hi)) + 1, positions.size - 1)
    return float(positions[i_lo]), float(positions[i_hi])


def refine_plan(plan: SweepPlan, far_dpt: float, near_dpt: float) -> SweepPlan:
    """The fine plan restricted to ``far_dpt .. near_dpt`` (the occupied range), same spacing rule."""
    far = max(plan.far_dpt, min(far_dpt, near_dpt))
    near = min(plan.near_dpt, max(far_dpt, near_dpt))
    if plan.max_blur_px is not None and plan.spacing_dpt > 0:
        count = 1 if near - far <= 0 else int(math.ceil((near - far) / plan.spacing_dpt - 1e-9)) + 1
        spacing = plan.spacing_dpt
    else:
        count = plan.slices if near > far else 1
        spacing = (near - far) / (count - 1) if count > 1 else 0.0
    return SweepPlan(
        positions_dpt=_evenly(far, near, count),
        near_dpt=near,
        far_dpt=far,
        spacing_dpt=float(spacing),
        max_blur_px=plan.max_blur_px,
        presweep_positions_dpt=(),
        frame_shape=plan.frame_shape,
        frame_dtype=plan.frame_dtype,
        lens_range=plan.lens_range,
    )


def _frame_info(frame: Frame) -> FrameInfo:
    return FrameInfo(
        lens_position_dpt=frame.lens_position_dpt,
        f_number=frame.f_number,
        exposure_us=frame.exposure_us,
        analogue_gain=frame.analogue_gain,
        timestamp_ns=frame.timestamp_ns,
        lens_position_requested_dpt=frame.lens_position_requested_dpt,
        lens_position_reported_dpt=frame.lens_position_reported_dpt,
        sensor_timestamp_ns=frame.sensor_timestamp_ns,
        colour_gains=None if frame.colour_gains is None else tuple(frame.colour_gains),
        motor_steps=frame.motor_steps,
        extra={k: v for k, v in frame.extra.items() if isinstance(v, (int, float, str, bool))}
        | ({} if frame.sequence is None else {"sequence": frame.sequence}),
    )


class _Cancelled(Exception):
    pass


class _Runner:
    """One sweep's state: the preallocated stack and the frame loop."""

    def __init__(self, camera, focus, timeout_s, cancel, max_settle_frames, settle_frames,
                 frame_retries=0):
        self.camera: Camera = camera
        self.frame_retries = int(frame_retries)
        self.frames_dropped = 0
        self.focus: FocusActuator | None = focus
        self.timeout_s = timeout_s
        self.cancel = cancel
        self.settle_frames = settle_frames
        caps = camera.capabilities
        if max_settle_frames is None:
            travel = camera.focus_range.span_dpt
            slew = caps.lens_slew_dpt_per_frame
            # Unknown speed: leave room for drivers that detect settling themselves (V4L2).
            moving = int(math.ceil(travel / slew)) if slew else 64
            max_settle_frames = moving + caps.lens_lag_frames + caps.control_latency_frames + 8
        self.max_settle_frames = int(max_settle_frames)
        self.frames_seen = 0
        self.ramp_skipped = 0  # planned ramp positions the lens passed between two captures

    def check_cancel(self) -> None:
        if self.cancel is not None and self.cancel.is_set():
            raise _Cancelled()

    def grab(self) -> Frame:
        for attempt in range(self.frame_retries + 1):
            self.check_cancel()
            try:
                frame = self.camera.capture_frame(timeout_s=self.timeout_s)
            except DriverTimeout:
                # One lost frame is not a dead camera: retry, and give up after frame_retries.
                if attempt == self.frame_retries:
                    raise
                self.frames_dropped += 1
                continue
            self.frames_seen += 1
            return frame
        raise AssertionError("unreachable")

    def ramp(self, positions: Sequence[float]):
        """Yield one frame per planned position while the lens moves continuously (see run_sweep)."""
        yield self.frame_at(positions[0])
        targets = list(positions[1:])
        requests = list(targets)
        budget = len(positions) + self.max_settle_frames
        i = 0
        while i < len(targets):
            target = targets[i]
            while True:
                if requests:
                    self.camera.set_lens_position(requests.pop(0))
                frame = self.grab()
                budget -= 1
                p = frame.lens_position_dpt
                if p is not None and p >= target - SETTLE_TOLERANCE_DPT:
                    # Frames lost between captures (a consumer slower than the sensor) let the
                    # lens pass later targets: this frame stands for the furthest one it reached.
                    while i + 1 < len(targets) and p >= targets[i + 1] - SETTLE_TOLERANCE_DPT:
                        i += 1
                        self.ramp_skipped += 1
                    frame.lens_position_requested_dpt = targets[i]
                    i += 1
                    yield frame
                    break
                if budget <= 0:
                    raise LensNotSettledError(
                        f"{self.camera.name}: ramp did not reach {target:g} dpt (last in effect: {p}); "
                        "check the lens or use mode='settle'"
                    )

    def frame_at(self, position: float) -> Frame:
        """Move to ``position`` and return the first frame exposed entirely there."""
        if self.focus is not None:
            reached = self.focus.move_to(position, timeout_s=max(self.timeout_s, 1.0))
            # Frames already queued were exposed during the move: drop them.
            for _ in range(self.settle_frames):
                self.grab()
            frame = self.grab()
            frame.lens_position_requested_dpt = position
            frame.lens_position_dpt = reached
            frame.lens_position_reported_dpt = self.focus.position_dpt
            frame.motor_steps = self.focus.motor_steps
            return frame
        self.camera.set_lens_position(position)
        if not self.camera.capabilities.reports_lens_position:
            for _ in range(self.settle_frames):
                self.grab()
            frame = self.grab()
            frame.lens_position_dpt = position
            return frame
        raw = self.camera.capabilities.position_units != "dpt"
        last = None
        for _ in range(self.max_settle_frames):
            frame = self.grab()
            if raw:
                # Uncalibrated device units: the driver says when it settled; no dioptres to record.
                if frame.extra.get("settled"):
                    frame.lens_position_dpt = None
                    frame.extra["lens_position_raw"] = position
                    return frame
                continue
            last = frame.lens_position_dpt
            # A lens that moves in steps (V4L2 focus units) lands within half a step.
            tolerance = max(SETTLE_TOLERANCE_DPT, frame.extra.get("position_tolerance_dpt", 0.0))
            if (last is not None and abs(last - position) <= tolerance + 1e-12
                    and frame.extra.get("settled", True)):
                frame.lens_position_requested_dpt = position
                return frame
        raise LensNotSettledError(
            f"{self.camera.name}: lens did not reach {position:g} dpt within {self.max_settle_frames} "
            f"frames (last in effect: {last}); check the lens cable/driver or whether the lens is stuck"
        )


@dataclass(frozen=True)
class SweepOptions:
    """How a sweep reads frames (:func:`run_sweep`).

    timeout_s : float
        Per-frame deadline handed to the driver (DriverTimeout beyond it).
    mode : "settle" | "ramp"
        ``settle``: wait at every position until a frame is exposed there. ``ramp``: settle at
        the first position, then request the next position every frame and keep each frame as
        soon as its lag-corrected position reaches the next planned one, recording where the
        lens actually was (one frame per slice when the spacing is within the lens slew: ~4x
        fewer frames on a Camera Module 3). Needs a camera that reports its lens position per
        frame; not with a focus actuator.
    lock_exposure : bool
        Freeze exposure/gain/white balance first (``camera.lock_exposure()``).
    settle_frames : int
        Frames dropped after a move when the position cannot be read back per frame.
    max_settle_frames : int, optional
        Frame budget to reach each position (default from the lens slew, lag and latency).
    frame_retries : int
        Consecutive frame timeouts tolerated (a dropped frame) before the sweep aborts; the
        count of dropped frames goes into ``extra["sweep"]["frames_dropped"]``.
    release_on_abort : bool
        Close the camera (and actuator) when the sweep fails or is cancelled.
    """

    timeout_s: float = 5.0
    mode: str = "settle"
    lock_exposure: bool = True
    settle_frames: int = 1
    max_settle_frames: int | None = None
    frame_retries: int = 1
    release_on_abort: bool = True


def run_sweep(
    camera: Camera,
    plan: SweepPlan,
    *,
    focus: FocusActuator | None = None,
    options: SweepOptions = SweepOptions(),
    cancel: Any = None,
    on_frame: Callable[[int, Frame], None] | None = None,
    out: np.ndarray | None = None,
) -> FocalStack:
    """Capture ``plan`` into an in-RAM :class:`FocalStack` (frames ``(Z, H, W, C)`` in the camera dtype).

    For each planned position the lens is moved (the camera's own lens, or ``focus`` when paired with a
    focus actuator), frames are read until one is exposed entirely at that position (the driver's
    lag-corrected ``lens_position_dpt`` within 1e-3 dpt; with an actuator: after ``settle_frames`` frames
    following the finished move), and that frame is copied into the preallocated stack.

    Parameters
    ----------
    focus : FocusActuator, optional
        A focus motor or rail that moves the focus instead of the camera's own lens.
    options : SweepOptions
        Frame deadline, settle or ramp mode, exposure lock, settling budgets, retries.
    cancel : threading.Event-like, optional
        Checked before every frame; when set the sweep stops.
    on_frame : callable(index, Frame), optional
        Called after slice ``index`` has been stored.
    out : ndarray, optional
        Where to store the frames instead of a fresh array (e.g. a shared-memory segment, so the
        stack is never copied): C-contiguous, writeable, shape ``(plan.slices, *camera.frame_shape)``,
        dtype ``camera.frame_dtype``. The stack's ``frames`` is then ``out[:n]`` (a view; ``n`` <
        ``plan.slices`` after a pre-sweep narrowed the plan or for a partial stack).

    Raises
    ------
    SweepPlanError
        A bad ``mode`` or ``out`` (checked before the camera is touched).
    SweepAborted
        On cancel or any device error; ``.stack`` holds the slices captured so far (``partial=True``),
        or None if none was; ``__cause__`` is the original error.
    """
    mode, release_on_abort = options.mode, options.release_on_abort
    if mode not in ("settle", "ramp"):
        raise SweepPlanError(f"mode must be 'settle' or 'ramp', got {mode!r}")
    if mode == "ramp" and (focus is not None or not camera.capabilities.reports_lens_position
                           or camera.capabilities.position_units != "dpt"):
        raise SweepPlanError(
            f"{camera.name}: ramp mode needs the camera's own lens reporting dioptres per frame; "
            "use mode='settle'"
        )
    if out is not None:
        _check_out(out, (plan.slices, *camera.frame_shape), np.dtype(camera.frame_dtype), camera.name)
    runner = _Runner(camera, focus, float(options.timeout_s), cancel, options.max_settle_frames,
                     int(options.settle_frames), options.frame_retries)
    started = time.monotonic()
    state: dict[str, Any] = {"frames": None, "info": [], "plan": plan, "locked": {}}
    try:
        if options.lock_exposure:
            state["locked"] = camera.lock_exposure()
        if plan.presweep_positions_dpt:
            # Keep only each coarse frame's small sharpness map, not its pixels.
            maps, coarse_positions = [], []
            for p in plan.presweep_positions_dpt:
                frame = runner.frame_at(p)
                maps.append(sharpness_map(frame.pixels))
                coarse_positions.append(frame.lens_position_dpt)
            far, near = depth_range_from_sharpness(np.stack(maps), coarse_positions)
            plan = refine_plan(plan, far, near)
            state["plan"] = plan
            state["presweep"] = {"far_dpt": far, "near_dpt": near}
        if out is None:
            frames = np.empty((plan.slices, *camera.frame_shape), dtype=camera.frame_dtype)
        else:
            # A pre-sweep only narrows the range, so the refined plan never has more slices.
            if plan.slices > out.shape[0]:
                raise SweepPlanError(f"the refined plan has {plan.slices} slices but out= holds "
                                     f"{out.shape[0]}")
            frames = out[: plan.slices]
        state["frames"] = frames
        slices = (runner.ramp(plan.positions_dpt) if mode == "ramp"
                  else (runner.frame_at(p) for p in plan.positions_dpt))
        for i, frame in enumerate(slices):
            if frame.pixels.shape != frames.shape[1:]:
                raise DriverError(
                    f"{camera.name}: frame {i} has shape {frame.pixels.shape}, expected "
                    f"{frames.shape[1:]} (did the camera mode change mid-sweep?)"
                )
            frames[i] = frame.pixels
            state["info"].append(_frame_info(frame))
            if on_frame is not None:
                on_frame(i, frame)
    except (Exception, _Cancelled) as exc:
        if release_on_abort:
            _release(camera, focus)
        n = len(state["info"])
        partial = None
        if n:
            partial = _make_stack(camera, state, runner, started, partial=True, count=n)
        total = state["plan"].slices
        if isinstance(exc, _Cancelled):
            raise SweepAborted(f"sweep cancelled after {n} of {total} slices", stack=partial) from None
        raise SweepAborted(
            f"sweep aborted after {n} of {total} slices: {exc}", stack=partial
        ) from exc
    if focus is not None:
        focus.release()  # the sweep is over: let the motor's coils go
    stack = _make_stack(camera, state, runner, started, partial=False, count=len(state["info"]))
    if runner.ramp_skipped:
        stack.extra["sweep"]["ramp_positions_passed"] = runner.ramp_skipped
    return stack


def _check_out(out: Any, shape: tuple[int, ...], dtype: np.dtype, name: str) -> None:
    if not isinstance(out, np.ndarray):
        raise SweepPlanError(f"out must be a numpy array, got {type(out).__name__}")
    if tuple(out.shape) != tuple(shape) or out.dtype != dtype:
        raise SweepPlanError(
            f"{name}: out has shape {tuple(out.shape)} {out.dtype}, the plan needs "
            f"{tuple(shape)} {dtype.name} (plan.slices x camera.frame_shape, camera.frame_dtype); "
            "allocate it from the plan and the camera"
        )
    if not (out.flags.c_contiguous and out.flags.writeable):
        raise SweepPlanError(f"{name}: out must be C-contiguous and writeable (a partial stack is "
                             "its first slices)")


def _release(camera, focus) -> None:
    for device in (camera, focus):
        if device is None:
            continue
        try:
            device.close()
        except Exception:  # noqa: BLE001 - already failing; the original error matters
            pass


def _make_stack(camera, state, runner, started, *, partial: bool, count: int) -> FocalStack:
    info: list[FrameInfo] = state["info"][:count]
    frames = state["frames"][:count]
    plan: SweepPlan = state["plan"]
    cam = camera.camera_info()
    timestamps = [f.timestamp_ns for f in info if f.timestamp_ns is not None]
    sweep = {
        "plan": plan.to_json(),
        "frames_read": runner.frames_seen,
        "frames_dropped": runner.frames_dropped,
        "slices_kept": count,
        "wall_time_s": round(time.monotonic() - started, 6),
        "locked": {k: (list(v) if isinstance(v, tuple) else v) for k, v in state["locked"].items()},
        "driver": camera.driver_name,
    }
    if len(timestamps) >= 2:
        sweep["capture_span_ns"] = int(timestamps[-1] - timestamps[0])
    if "presweep" in state:
        sweep["presweep"] = state["presweep"]
    camera_info = CameraInfo(
        model=cam.get("model"),
        focal_length_mm=cam.get("focal_length_mm"),
        f_number=cam.get("f_number"),
        pixel_pitch_mm=cam.get("pixel_pitch_mm"),
        width=cam.get("width"),
        height=cam.get("height"),
        extra=dict(cam.get("extra") or {}),
    )
    return FocalStack(frames, info, camera_info, color=camera.color, partial=partial,
                      extra={"sweep": sweep})


def merge_autofocus_ramp(
    scan: Sequence[Frame],
    *,
    spacing_dpt: float,
    far_dpt: float,
    near_dpt: float,
    duplicate_tolerance_dpt: float | None = None,
) -> tuple[list[Frame], list[float]]:
    """Keep an AF scan's frames as slices and find the gaps a short sweep must fill.

    The scan's frames (each with its lag-corrected position) are sorted by position; frames within
    ``duplicate_tolerance_dpt`` (default a quarter of ``spacing_dpt``) of an already kept one are dropped
    (the first one is kept). Within ``far_dpt .. near_dpt`` every gap wider than
    ``spacing_dpt`` (including the ends) gets evenly spaced fill positions.

    Returns (kept frames sorted by ascending position, fill positions ascending).
    """
    if spacing_dpt <= 0:
        raise SweepPlanError(f"spacing_dpt must be > 0, got {spacing_dpt}")
    tol = spacing_dpt / 4 if duplicate_tolerance_dpt is None else float(duplicate_tolerance_dpt)
    kept: list[Frame] = []
    for frame in scan:
        p = frame.lens_position_dpt
        if p is None or not (far_dpt - tol <= p <= near_dpt + tol):
            continue
        # First come, first kept: replacing would let a chain of close frames drift the anchor.
        if all(abs(other.lens_position_dpt - p) > tol for other in kept):
            kept.append(frame)
    kept.sort(key=lambda f: f.lens_position_dpt)
    positions = [f.lens_position_dpt for f in kept]
    fills: list[float] = []
    # Ends of the range that no kept frame covers are slice positions themselves.
    if not positions or positions[0] - far_dpt > tol:
        fills.append(float(far_dpt))
    if (not positions or near_dpt - positions[-1] > tol) and near_dpt - far_dpt > tol:
        fills.append(float(near_dpt))
    anchors = sorted(positions + fills)
    for a, b in zip(anchors[:-1], anchors[1:], strict=True):
        gap = b - a
        if gap > spacing_dpt + 1e-9:
            n_inner = int(math.ceil(gap / spacing_dpt - 1e-9)) - 1
            fills.extend(float(a + gap * (k + 1) / (n_inner + 1)) for k in range(n_inner))
    return kept, sorted(fills)


def run_autofocus_ramp(
    camera: Camera,
    *,
    spacing_dpt: float,
    near_dpt: float | None = None,
    far_dpt: float | None = None,
    timeout_s: float = 5.0,
    cancel: Any = None,
    on_frame: Callable[[int, Frame], None] | None = None,
    release_on_abort: bool = True,
) -> FocalStack:
    """Keep the frames of one AF cycle as slices and fill the gaps with a short planned sweep.

    Triggers ``camera.autofocus_scan()`` (AfMode auto + AfTrigger start on libcamera), keeps every scan
    frame with its lag-corrected position, drops near-duplicates (:func:`merge_autofocus_ramp`), sweeps the
    gap positions wider than ``spacing_dpt`` inside ``far_dpt .. near_dpt`` (default the lens range), and
    returns one stack sorted far -> near. Exposure is locked before the scan. ``extra["sweep"]
    ["autofocus"]`` says how many slices came from the scan and how many were filled.
    """
    rng = camera.focus_range
    near = rng.near_dpt if near_dpt is None else rng.check(near_dpt, device="autofocus ramp")
    far = rng.far_dpt if far_dpt is None else rng.check(far_dpt, device="autofocus ramp")
    try:
        # Exposure frozen first: the scan's frames become slices, and AE converging during the
        # scan would make them differ in brightness as well as focus.
        locked = camera.lock_exposure()
        scan = camera.autofocus_scan(timeout_s=timeout_s)
    except Exception as exc:
        if release_on_abort:
            _release(camera, None)
        raise SweepAborted(f"autofocus scan failed: {exc}", stack=None) from exc
    kept, fills = merge_autofocus_ramp(scan, spacing_dpt=spacing_dpt, far_dpt=far, near_dpt=near)
    kept_positions = {f.lens_position_dpt for f in kept}
    fills = [p for p in fills if all(abs(p - q) > SETTLE_TOLERANCE_DPT for q in kept_positions)]
    filled: list[FrameInfo] = []
    fill_frames = None
    if fills:
        plan = SweepPlan(
            positions_dpt=tuple(fills), near_dpt=near, far_dpt=far, spacing_dpt=float(spacing_dpt),
            frame_shape=tuple(camera.frame_shape), frame_dtype=np.dtype(camera.frame_dtype).name,
            lens_range=(rng.near_dpt, rng.far_dpt),
        )
        fill_stack = run_sweep(camera, plan, cancel=cancel, on_frame=on_frame,
                               options=SweepOptions(timeout_s=timeout_s, lock_exposure=False,
                                                    release_on_abort=release_on_abort))
        filled, fill_frames = fill_stack.info, fill_stack.frames
    entries = [(f.lens_position_dpt, "scan", i) for i, f in enumerate(kept)]
    entries += [(info.lens_position_dpt, "fill", i) for i, info in enumerate(filled)]
    entries.sort()
    frames = np.empty((len(entries), *camera.frame_shape), dtype=camera.frame_dtype)
    info: list[FrameInfo] = []
    for z, (_, source, i) in enumerate(entries):
        if source == "scan":
            frames[z] = kept[i].pixels
            fi = _frame_info(kept[i])
        else:
            frames[z] = fill_frames[i]
            fi = filled[i]
        fi.extra = {**fi.extra, "source": "autofocus" if source == "scan" else "fill"}
        info.append(fi)
    positions = np.array([e[0] for e in entries])
    gaps = np.diff(positions) if len(positions) > 1 else np.zeros(0)
    plan = SweepPlan(
        positions_dpt=tuple(float(p) for p in positions), near_dpt=near, far_dpt=far,
        spacing_dpt=float(spacing_dpt), frame_shape=tuple(camera.frame_shape),
        frame_dtype=np.dtype(camera.frame_dtype).name, lens_range=(rng.near_dpt, rng.far_dpt),
    )
    state = {"frames": frames, "info": info, "plan": plan, "locked": locked}
    runner = _Runner(camera, None, timeout_s, None, 1, 0)
    runner.frames_seen = len(scan) + (0 if fill_frames is None
                                      else fill_stack.extra["sweep"]["frames_read"])
    stack = _make_stack(camera, state, runner, time.monotonic(), partial=False, count=len(info))
    stack.extra["sweep"]["autofocus"] = {
        "scan_frames": len(scan),
        "kept_from_scan": len(kept),
        "filled": len(filled),
        "max_gap_dpt": float(gaps.max()) if gaps.size else 0.0,
        "gap_std_dpt": float(gaps.std()) if gaps.size else 0.0,
    }
    return stack
