"""Preparation: a stack validated, aligned and measured once, ready for any number of
composites (:class:`PreparedStack`).

Stages, each cached on the PreparedStack: the stack and its optics checked and the working
memory estimated (:func:`frames_and_optics`, :func:`check_working_memory`); alignment
transforms estimated (:func:`focusd.pipeline.align.align_stack`) and slices warped lazily
(:meth:`PreparedStack.warp_slices`); depth from focus (:func:`focusd.pipeline.depth.depth_from_focus`)
at the preset's resolution; which way the sweep runs, for a stack without lens positions
(from focus breathing, or ``sweep``); and the unit system every composite of the stack works
in (:mod:`focusd.pipeline.units`), chosen once. Compositing is
:func:`focusd.pipeline.compositor.composite_prepared` (:meth:`PreparedStack.composite`).
"""

from __future__ import annotations

import math
import threading
import time
import weakref
from concurrent.futures import Future
from typing import Any

import numpy as np

from focusd.pipeline import composite as compositing
from focusd.pipeline import halo, optics
from focusd.pipeline.compositor import (
    SELECTION_BLUR_PX,
    CompositeResult,
    composite_prepared,
    requested_defocus,
)
from focusd.pipeline.errors import StackError
from focusd.pipeline.maps import UpsampledDepth, resize_map
from focusd.pipeline.request import DepthOfField, HaloOptions
from focusd.pipeline.threads import OPENCV_SPLIT_LOCK, overlap_pays
from focusd.pipeline.units import (
    FocusOrder,
    IndexUnits,
    PhysicalUnits,
    optics_blur_step_px,
    require_optics,
)

__all__ = [
    "PRESETS",
    "SWEEPS",
    "WARP_INTERPOLATIONS",
    "WARP_MODES",
    "PreparedStack",
    "check_working_memory",
    "depth_scale_for",
    "frames_and_optics",
    "selection_regime",
    "warp_interpolation_for",
    "working_memory_bytes",
]

#: Processing presets. ``depth_scale``: resolution factor for depth from focus;
#: ``depth_max_mp``: when set, depth runs at a lower resolution still so that its maps have at
#: most this many megapixels (see :func:`depth_scale_for`): on large frames the per-pixel
#: noise swamps the focus measure at full resolution and area-downscaling averages it away,
#: while the window (tens of pixels) limits the depth's resolution anyway; the cost falls with
#: the square of the scale (figures in docs/presets.md).
#: ``halo``: whether halo correction runs by default; ``halo_metric``: pixel metric of Eq. 4.
#: ``best`` keeps the octagonal one, which is within the Euclidean bound: the exact Euclidean
#: envelope runs one distance transform per level of a grid it first rounds the map up to (a
#: quarter of one pixel's allowed change), which moves every target nearer by up to a quarter
#: pixel of blur and measured lower (docs/presets.md).
#: ``edge_snap``: ``depth_from_focus``'s colour-guided edge snapping radius (None: its default,
#: 0: off). Off for ``preview``, whose composites skip halo correction: snapping moves the
#: background beside an occluder to its true (far) depth, and a far slice there shows the
#: occluder's blurred rim - the halo that only the correction removes.
#: ``warp_interpolation``: how slices are warped into the reference geometry. Cubic keeps detail
#: that bilinear smooths by an amount varying with the sub-pixel phase, but costs several
#: times as much, most of the alignment stage on large frames.
#: ``warp_linear_above_mp``: frames of at least this many megapixels are warped bilinearly
#: instead (None: never). ``preview`` does so from 4 MP, where the cubic warp is about half its
#: time; below, the saving is small and the loss is not (docs/presets.md).
#: ``selection_beyond_cache``: whether the all-in-focus selects per pixel also on stacks whose
#: blur grows by half a pixel a step or more and whose measures exceed the selection's cache
#: (``compositor.selection_fits``): there it takes about twice the time of blending. Only
#: ``best`` does.
PRESETS: dict[str, dict[str, Any]] = {
    "preview": {
        "depth_scale": 0.5, "depth_max_mp": 0.3, "halo": False, "halo_metric": "chessboard",
        "align_size": 256, "edge_snap": 0, "warp_interpolation": "cubic",
        "warp_linear_above_mp": 4.0, "selection_beyond_cache": False,
    },
    "balanced": {
        "depth_scale": 1.0, "depth_max_mp": 0.7, "halo": True, "halo_metric": "octagonal",
        "align_size": 512, "edge_snap": None, "warp_interpolation": "cubic",
        "warp_linear_above_mp": None, "selection_beyond_cache": False,
    },
    "best": {
        "depth_scale": 1.0, "depth_max_mp": 1.0, "halo": True, "halo_metric": "octagonal",
        "align_size": 1024, "edge_snap": None, "warp_interpolation": "cubic",
        "warp_linear_above_mp": None, "selection_beyond_cache": True,
    },
}
#: Directions of a sweep without lens positions (``PreparedStack(sweep=...)``).
SWEEPS = ("near-to-far", "far-to-near")
#: Without ``sweep``: the registered scales must spread this much (max / min - 1) and follow
#: the slice order this steadily (|correlation|) to tell the sweep's direction.
BREATHING_MIN = 0.002
BREATHING_TREND = 0.8
#: PreparedStack ``warp``: every slice up front, or only the slices composites select
WARP_MODES = ("all", "selected")
#: Preset ``warp_interpolation`` values (:func:`focusd.pipeline.align.warp_slice`).
WARP_INTERPOLATIONS = ("linear", "cubic", "lanczos")
#: Registration needs at least this many pixels on the short side (its pyramid and margins).
MIN_REGISTRATION_SIZE = 16


def frames_and_optics(stack, lens_positions_dpt, focal_length_mm, f_number, pixel_pitch_mm):
    """``(frames, lens_positions_dpt, focal_length_mm, f_number, pixel_pitch_mm, color)`` of a
    FocalStack (its optics fill in what the caller did not give) or an array, checked: frames
    (Z, H, W, C) uint8/uint16/float32 (finite), one lens position per slice (dioptres,
    distinct), positive optics."""
    color = None
    if hasattr(stack, "frames") and hasattr(stack, "camera"):
        cam = stack.camera
        if lens_positions_dpt is None:
            lens_positions_dpt = stack.lens_positions_dpt()
        focal_length_mm = focal_length_mm if focal_length_mm is not None else cam.focal_length_mm
        pixel_pitch_mm = pixel_pitch_mm if pixel_pitch_mm is not None else cam.pixel_pitch_mm
        if f_number is None:
            f_number = cam.f_number
            if f_number is None and (fn := stack.f_numbers()) is not None:
                f_number = float(np.max(fn))
        color = stack.color
        frames = stack.frames
    else:
        frames = np.asarray(stack)
    if frames.ndim == 3:
        frames = frames[..., None]
    if frames.ndim != 4 or frames.shape[0] < 1:
        raise StackError(f"frames must be (Z, H, W[, C]) with Z >= 1, got shape {frames.shape}")
    if frames.dtype not in (np.uint8, np.uint16, np.float32):
        raise StackError(f"frames dtype {frames.dtype} unsupported: use uint8, uint16 or float32")
    if frames.dtype == np.float32:
        for i in range(frames.shape[0]):
            # one slice at a time: no stack-sized boolean temporary
            if not np.isfinite(frames[i]).all():
                raise StackError(
                    f"frame {i} contains NaN or infinity; re-export it or drop it from the stack"
                )
    if lens_positions_dpt is not None:
        lens_positions_dpt = np.asarray(lens_positions_dpt, dtype=np.float64).reshape(-1)
        if lens_positions_dpt.size != frames.shape[0]:
            raise StackError(
                f"lens_positions_dpt has {lens_positions_dpt.size} values for "
                f"{frames.shape[0]} slices: give one per slice",
                parameter="lens_positions_dpt",
            )
        optics.sorted_lens_positions(lens_positions_dpt)
    for name, value in (
        ("focal_length_mm", focal_length_mm),
        ("f_number", f_number),
        ("pixel_pitch_mm", pixel_pitch_mm),
    ):
        if value is not None and not (math.isfinite(float(value)) and float(value) > 0):
            raise StackError(f"{name} must be a positive number, got {value!r}", parameter=name)
    if color is None:
        color = "linear" if frames.dtype == np.float32 else "srgb"
    return frames, lens_positions_dpt, focal_length_mm, f_number, pixel_pitch_mm, color


#: Bytes per output pixel the pipeline allocates besides the stack (depth scan and
#: regularisation ~20 float32 maps, ~8 float64 sensor/defocus/halo maps, the bracketing plan),
#: plus 16 bytes per channel (two float32 gathers and the float32 image), rounded up.
WORKING_BYTES_PER_PIXEL = 256
WORKING_BYTES_PER_CHANNEL = 16


def working_memory_bytes(
    shape, dtype, *, aligned_copy: bool = True, depth_scale: float = 1.0,
    selection_luminance: bool = False,
) -> int:
    """Memory the pipeline allocates for a stack of ``shape`` (Z, H, W[, C]) and ``dtype``,
    beyond the stack itself: the aligned copy (when ``aligned_copy``), the downscaled copy for
    depth (``depth_scale < 1``), each slice's bilinear luminance (uint16, when
    ``selection_luminance``: :func:`selection_regime`) and the per-pixel maps. An estimate
    that errs high."""
    z, h, w = (int(v) for v in shape[:3])
    c = int(shape[3]) if len(shape) > 3 else 1
    stack_bytes = z * h * w * c * np.dtype(dtype).itemsize
    total = h * w * (WORKING_BYTES_PER_PIXEL + WORKING_BYTES_PER_CHANNEL * c)
    if selection_luminance:
        total += z * h * w * 2
    if aligned_copy and z > 1:
        total += stack_bytes
    if depth_scale < 1.0:
        total += int(stack_bytes * depth_scale * depth_scale)
    return int(total)


def selection_regime(lens_positions_dpt, focal_length_mm, f_number, pixel_pitch_mm) -> bool:
    """Whether a stack's optics put it in the small-blur regime of the per-pixel selection
    (its blur grows by less than ``compositor.SELECTION_BLUR_PX`` per slice step), known
    before any warp: then each slice keeps its bilinear luminance as it is warped
    (:attr:`PreparedStack.selection_luminance`), which the selection measures. There
    neighbouring slices are nearly as sharp, and the cubic warp's ringing beside an edge could
    pass for the sharpest detail; where a step blurs by more, the slices' own sharpness
    differs by more than that ringing and the cubic warp softens less by its sub-pixel phase,
    so the selection measures the cubic-warped slices (on the bench scenes at 4 slices,
    0.02-1.4 dB better in the band than the bilinear luminance on 6 of the 7 with depth
    edges). Without the optics the
    regime is measured on warped slices (:meth:`PreparedStack.measure_blur_per_step`), too
    late for them: those stacks' selection measures the cubic-warped slices."""
    f, n, pitch, positions = focal_length_mm, f_number, pixel_pitch_mm, lens_positions_dpt
    if positions is None or f is None or n is None or pitch is None:
        return False
    step = optics_blur_step_px(optics.sensor_distance_mm(positions, f),
                               optics.aperture_radius_mm(f, n), pitch)
    return step is not None and step < SELECTION_BLUR_PX


def check_working_memory(
    shape,
    dtype,
    *,
    memory_limit_bytes: int | None = None,
    aligned_copy: bool = True,
    depth_scale: float = 1.0,
    selection_luminance: bool = False,
) -> int:
    """Raise StackError before any work when :func:`working_memory_bytes` exceeds
    ``memory_limit_bytes`` (default: 80 % of the memory the system has available now).
    Returns the estimate in bytes."""
    from focusd.pipeline.stack import available_memory_bytes

    need = working_memory_bytes(shape, dtype, aligned_copy=aligned_copy, depth_scale=depth_scale,
                                selection_luminance=selection_luminance)
    if memory_limit_bytes is None:
        avail = available_memory_bytes()
        if avail is None:
            return need
        limit, what = int(avail * 0.8), "80% of the available memory"
    else:
        limit, what = int(memory_limit_bytes), "the memory limit (memory_limit_bytes)"
    if need > limit:
        dims = "x".join(str(int(v)) for v in shape)
        raise StackError(
            f"processing a {dims} {np.dtype(dtype).name} stack needs about {need / 2**30:.2f} GiB "
            f"of working memory but {what} is {limit / 2**30:.2f} GiB; use fewer slices, "
            "smaller frames, or align='none' (saves one stack-sized copy)"
        )
    return need


def depth_scale_for(settings: dict, height: int, width: int) -> float:
    """The resolution factor depth from focus runs at for a ``height`` x ``width`` stack under
    preset ``settings``: ``depth_scale``, lowered so that the depth map has at most
    ``depth_max_mp`` megapixels (when set), rounded to the nearest 1/n (so 4608x2592 at
    ``depth_max_mp=0.7`` runs at 1/4), and 1 when the result would be under 32 pixels."""
    scale = float(settings.get("depth_scale", 1.0))
    max_mp = settings.get("depth_max_mp")
    if max_mp is not None:
        scale = min(scale, math.sqrt(float(max_mp) * 1e6 / (height * width)))
    if scale >= 1.0 or min(height, width) * scale < 32:
        return 1.0
    # a whole downscaling factor: OpenCV's area resize is 3x faster at 1/n than at, say, 0.24
    return 1.0 / max(1, round(1.0 / scale))


def warp_interpolation_for(settings: dict, height: int, width: int) -> str:
    """How slices of a ``height`` x ``width`` stack are warped under preset ``settings``:
    ``warp_interpolation``, or "linear" from ``warp_linear_above_mp`` megapixels on."""
    above = settings.get("warp_linear_above_mp")
    if above is not None and height * width >= float(above) * 1e6:
        return "linear"
    return str(settings.get("warp_interpolation", "cubic"))


def _checked_settings(preset: str, preset_overrides: dict | None, sweep: str | None,
                      warp: str) -> dict[str, Any]:
    """The preset's settings with ``preset_overrides`` applied, after checking them and the
    other options of :class:`PreparedStack` that need no stack."""
    if sweep not in (None, *SWEEPS):
        raise StackError(
            f"sweep must be one of {', '.join(SWEEPS)} (or None to guess); got {sweep!r}",
            parameter="sweep",
        )
    if warp not in WARP_MODES:
        raise StackError(f"warp must be one of {', '.join(WARP_MODES)}; got {warp!r}",
                         parameter="warp")
    if preset not in PRESETS:
        raise StackError(f"preset must be one of {', '.join(PRESETS)}; got {preset!r}",
                         parameter="preset")
    unknown = set(preset_overrides or {}) - set(PRESETS[preset])
    if unknown:
        raise StackError(
            f"preset_overrides has unknown keys {sorted(unknown)}; use {sorted(PRESETS[preset])}",
            parameter="preset_overrides",
        )
    settings = {**PRESETS[preset], **(preset_overrides or {})}
    if settings["warp_interpolation"] not in WARP_INTERPOLATIONS:
        raise StackError(
            f"warp_interpolation must be one of {', '.join(WARP_INTERPOLATIONS)}; got "
            f"{settings['warp_interpolation']!r}"
        )
    above = settings["warp_linear_above_mp"]
    if above is not None and not (isinstance(above, int | float) and math.isfinite(above)
                                  and above > 0):
        raise StackError(
            f"warp_linear_above_mp must be a number of megapixels > 0, or None; got {above!r}"
        )
    return settings


class PreparedStack:
    """A stack aligned and measured once, ready for any number of composites.

    Parameters
    ----------
    stack : (Z, H, W[, C]) uint8/uint16/float32 array or a FocalStack
    lens_positions_dpt : (Z,) float, optional (taken from a FocalStack when omitted)
    focal_length_mm, f_number, pixel_pitch_mm : float, optional
        The stack's optics (``f_number`` is the stack's, not the virtual camera's).
    align : "auto" | "none" | "optics" | an alignment model name | "calibration"
        "none" uses the frames as they are; "optics" applies the thin-lens breathing scale
        predicted from the focal length and lens positions (no registration, fast);
        "calibration" needs ``calibration`` (a ``ScaleCalibration`` or a path to one).
    preset : "preview" | "balanced" | "best" (see :data:`PRESETS`)
    depth_options : dict, optional
        Extra keyword arguments for ``depth_from_focus``: fields of its ``MeasureOptions``
        and ``FillOptions`` by name (e.g. ``{"window": 15}``; ``edge_snap`` replaces the
        preset's).
    progress : callable(stage: str, fraction: float), optional
        Called as stages start and finish (for a progress display).
    memory_limit_bytes : int, optional
        Working-memory budget checked before any work (default: 80 % of available memory);
        see :func:`check_working_memory`.
    preset_overrides : dict, optional
        Replace some of the preset's settings (keys of :data:`PRESETS` entries), e.g.
        ``{"depth_scale": 0.5}``; used by ``focusd bench`` to measure each knob.
    copy : bool
        True (default): the caller's frames are left as they are and alignment writes a
        new stack-sized array. False: alignment warps the caller's array in place (its
        frames become the aligned ones; peak memory ~1x the stack instead of 2x) - for
        callers that do not reuse the frames (the CLI, the daemon). Read-only or
        non-contiguous input is copied anyway.
    sweep : "near-to-far" | "far-to-near", optional
        For a stack without lens positions (a plain folder of images): which way the frames
        run, i.e. whether the first frame is focused nearest ("near-to-far") or farthest.
        Halo correction's foreground side and the depth map's direction follow it. Default:
        read from focus breathing when the registered magnification changes clearly and
        steadily along the sweep (it grows towards near focus), else near-to-far (see
        ``_guess_sweep``); ``notes`` says which. With lens positions it is not needed (they
        say which way is near) and is ignored, with a note.
    warp : "all" | "selected"
        Either way depth is measured on the raw slices, each in its own geometry
        (``depth_from_focus(..., transforms=...)``). "all" (default): then every slice is
        warped into the reference geometry. "selected": a slice is warped (once, cached) only
        when a composite's plan selects it or :attr:`frames` is read, so slices without
        in-focus content are never warped for all-in-focus.

    Attributes
    ----------
    preset_settings : the preset's settings (``preset_overrides`` applied)
    alignment : AlignmentResult, or None when not aligned; ``reference_index`` the slice whose
        geometry the outputs are in
    map_depth : DepthResult at map resolution (what depth from focus measured); ``depth`` the
        same at the frames' resolution (upsampled on first access); ``map_shape`` its (h, w)
    focus_order : FocusOrder (``order``, ``rank``, ``nearest_is_high`` are its fields)
    focus_units : the unit system of every composite, PhysicalUnits with the full optics
        (``physical``, ``units == "dpt"``), else IndexUnits (``units == "slice_index"``);
        :mod:`focusd.pipeline.freeform` and :mod:`focusd.pipeline.synthetic` use it too
    timings, notes : seconds per stage; remarks for the metadata
    """

    def __init__(
        self,
        stack,
        lens_positions_dpt=None,
        *,
        focal_length_mm: float | None = None,
        f_number: float | None = None,
        pixel_pitch_mm: float | None = None,
        align: str = "auto",
        calibration=None,
        preset: str = "balanced",
        depth_options: dict | None = None,
        progress=None,
        memory_limit_bytes: int | None = None,
        preset_overrides: dict | None = None,
        copy: bool = True,
        sweep: str | None = None,
        warp: str = "all",
    ):
        settings = _checked_settings(preset, preset_overrides, sweep, warp)
        frames, positions, f_mm, n, pitch, color = frames_and_optics(
            stack, lens_positions_dpt, focal_length_mm, f_number, pixel_pitch_mm
        )
        # (the optics decide it once: each warp asks)
        in_selection_regime = selection_regime(positions, f_mm, n, pitch)
        check_working_memory(
            frames.shape,
            frames.dtype,
            memory_limit_bytes=memory_limit_bytes,
            aligned_copy=align != "none" and copy,
            depth_scale=float(settings["depth_scale"]),
            selection_luminance=align != "none" and in_selection_regime,
        )
        self.preset = preset
        self._in_selection_regime = in_selection_regime
        #: the preset's settings, ``preset_overrides`` applied (keys of :data:`PRESETS`)
        self.preset_settings = settings
        #: how the slices are warped into the reference geometry (see PRESETS)
        self.warp_interpolation = warp_interpolation_for(settings, *frames.shape[1:3])
        self.color = color
        self.lens_positions_dpt = positions
        self.focal_length_mm = None if f_mm is None else float(f_mm)
        self.f_number = None if n is None else float(n)
        self.pixel_pitch_mm = None if pitch is None else float(pitch)
        self.timings: dict[str, float] = {}
        self.notes: list[str] = []
        self._progress = progress or (lambda stage, fraction: None)

        self.report("align", 0.0)
        t0 = time.perf_counter()
        self._estimate_alignment(frames, align, calibration, copy)
        self.warp = warp
        self.timings["align"] = time.perf_counter() - t0
        notes = self._focus_order(sweep)
        # the coverage maps need only the transforms and the focus order: they are made on
        # another thread while depth from focus (which leaves a core partly idle) runs
        # (on small frames it is made at once: on a thread it would not be ready when depth
        # asks, and depth would make its own)
        pixels = frames.shape[1] * frames.shape[2]
        self._coverage_job = _background(self._coverage_now, inline=not overlap_pays(pixels)) \
            if self.alignment is not None else None
        self.report("depth", 0.2)
        self._measure_depth(depth_options or {})
        self.report("depth", 0.7)
        self.notes.extend(notes)
        self._choose_units()

    def _guess_sweep(self) -> tuple[bool, str]:
        """(nearest_is_high, why) for a stack without lens positions. Magnification grows as
        the focus comes nearer (the lens moves away from the sensor), so a clear, steady trend
        of the registered scales along the sweep tells its direction. Without one (no
        alignment, light-field refocus, internal-focus lenses) near-to-far is assumed: the
        order of in-camera focus bracketing, and of every documented stack in the shared
        data (checked: 5 of 5; breathing alone got room-ricci-6 wrong, its scales peak mid
        sweep with a 0.13 % spread)."""
        scales = None if self.alignment is None else np.asarray(self.alignment.scales, float)
        if scales is not None and scales.size >= 2 and np.all(np.isfinite(scales)):
            spread = float(scales.max() / scales.min() - 1.0)
            if scales.size == 2:
                trend = float(np.sign(scales[1] - scales[0]))
            elif spread > 0:
                trend = float(np.corrcoef(np.arange(scales.size), scales)[0, 1])
            else:
                trend = 0.0
            if spread >= BREATHING_MIN and abs(trend) >= BREATHING_TREND:
                grows = trend > 0
                return grows, (
                    f"guessed from focus breathing: magnification {'grows' if grows else 'falls'}"
                    f" {100 * spread:.1f} % along the sweep"
                )
        return False, "assumed near-to-far: no clear focus breathing to tell"

    @property
    def object_sensor_mm(self) -> np.ndarray:
        """(H, W) float64 thin-lens sensor distance (mm) of every pixel's depth (S_hat), at the
        frames' resolution (computed on first access when depth ran at a lower one)."""
        if not self.physical:
            raise AttributeError("object_sensor_mm needs the stack's optics")
        return self.focus_units.object_focus()

    @property
    def optics(self) -> dict[str, Any]:
        """The stack's optics by parameter name (:data:`focusd.pipeline.units.OPTICS`; None
        where unknown)."""
        return {
            "focal_length_mm": self.focal_length_mm,
            "f_number": self.f_number,
            "pixel_pitch_mm": self.pixel_pitch_mm,
            "lens_positions_dpt": self.lens_positions_dpt,
        }

    @property
    def upsampled(self) -> bool:
        """Whether the maps are at a lower resolution than the frames."""
        return self.map_shape != self.shape[1:3]

    # ---- stages -----------------------------------------------------------------------
    def report(self, stage: str, fraction: float) -> None:
        """Tell the ``progress`` callback that ``stage`` is ``fraction`` (0..1) done."""
        self._progress(stage, fraction)

    def _estimate_alignment(self, frames, align: str, calibration, copy: bool) -> None:
        """Alignment transforms and the reference slice (slices are warped later, see
        :meth:`warp_slices`): sets ``alignment``, ``reference_index`` and ``align``."""
        z = frames.shape[0]
        self.alignment = None
        if min(frames.shape[1:3]) < MIN_REGISTRATION_SIZE and align != "none" and z > 1:
            # breathing is sub-pixel on so few pixels, and registration needs more
            self.notes.append(
                f"alignment skipped: {frames.shape[2]}x{frames.shape[1]} frames are too small"
            )
            align = "none"
        # Alignment estimates the transforms here; with warp="selected" a slice is warped
        # only when a composite selects it (or ``frames`` is read) and depth is measured on
        # the raw frames in each slice's own geometry, so slices without in-focus content
        # are never warped for an all-in-focus composite (benchmarks/bench_slice_selection.py
        # measures what that saves; docs/presets.md).
        self._raw = frames
        self._stack = frames
        self._shape, self._dtype = tuple(frames.shape), frames.dtype
        self._pending: np.ndarray | None = None  # (Z,) bool: slices not warped yet
        # per slice: compositing.selection_luminance, made as it is warped (see warp_slices)
        self._selection_luminance: list = [None] * z
        self._warp_lock = threading.Lock()
        if align == "none" or z == 1:
            from focusd.pipeline.align import reference_slice

            ref = reference_slice(self.lens_positions_dpt, z=z)
        else:
            in_place = not copy and frames.flags.writeable and frames.flags.c_contiguous
            self.alignment = self._align(frames, align, calibration)
            self._stack = frames if in_place else np.empty_like(frames)
            self._pending = np.ones(z, bool)
            ref = int(self.alignment.reference_index)
        self.reference_index = ref
        self.align = align

    def _measure_depth(self, options: dict) -> None:
        """Depth from focus (sets ``map_depth``, ``map_shape`` and ``depth``), then, with
        ``warp="all"``, every slice warped."""
        t0 = time.perf_counter()
        z, h, w = self._raw.shape[:3]
        warping = None
        if self.warp == "all" and self._pending is not None and self._stack is not self._raw:
            # depth reads the raw slices and the warps write a copy: the warps run beside it
            # (OpenCV releases the GIL; depth alone keeps about one of two cores busy), at any
            # frame size: one hand-off for the whole stage, where overlap_pays weighs one a
            # slice (256x176x12, balanced, PreparedStack + all-in-focus 0.92x of the time
            # with the warps on the calling thread: docs/presets.md)
            warping = _background(lambda: _timed(self.warp_slices, np.arange(z)))
        # Depth and every map derived from it (preliminary and halo-free sensor maps) live at
        # the resolution depth was measured at ("map resolution"): the maps hold no more
        # detail than the depth, and the halo envelope costs 1/scale^2 less there. Only the
        # final map is upsampled, a block of rows at a time as the gather needs it.
        try:
            self.map_depth = self._depth(options)
        finally:
            # (the warps' error, if any, is raised here, after depth stopped or failed)
            warp_seconds = None if warping is None else warping.result()
        self.timings["depth"] = time.perf_counter() - t0
        if warp_seconds is not None:
            self.timings["warp_beside_depth"] = warp_seconds
        elif self.warp == "all" and self._pending is not None:
            # in place: after depth, which measures each slice in its own geometry
            t_warp = time.perf_counter()
            self.warp_slices(np.arange(z))
            self.timings["align"] += time.perf_counter() - t_warp
        t0 = time.perf_counter()
        self.map_shape = tuple(self.map_depth.depth.shape)
        if self.map_shape == (h, w):
            self.depth = self.map_depth
        else:
            self.depth = UpsampledDepth(
                self.map_depth, (h, w), depth_scale_for(self.preset_settings, h, w)
            )
        self.timings["depth"] += time.perf_counter() - t0

    def _focus_order(self, sweep: str | None) -> list[str]:
        """The sorted focus order (which way is near, for a stack without lens positions):
        sets ``focus_order``, ``order``, ``rank``, ``nearest_is_high`` and ``sweep``; returns
        the notes to add (after depth's own)."""
        z = self._raw.shape[0]
        positions = self.lens_positions_dpt
        notes = []
        if positions is not None:
            nearest_is_high = True
            if sweep is not None:
                notes.append(f"sweep={sweep!r} ignored: the lens positions say which way is near")
        else:
            if sweep is not None:
                nearest_is_high, how = sweep == "far-to-near", f"sweep={sweep!r}"
            else:
                nearest_is_high, how = self._guess_sweep()
                how += "; set sweep if it is wrong"
            nearest = z - 1 if nearest_is_high else 0
            notes.append(f"no lens positions: slice {nearest} taken as the nearest ({how})")
        self.sweep = sweep
        self.focus_order = FocusOrder.of(positions, z, nearest_is_high)
        self.order, self.rank = self.focus_order.order, self.focus_order.rank
        self.nearest_is_high = self.focus_order.nearest_is_high
        return notes

    def _choose_units(self) -> None:
        """The unit system every composite works in: physical with the full optics, slice
        index otherwise."""
        positions = self.lens_positions_dpt
        self.physical = all(v is not None for v in self.optics.values())
        self.units = "dpt" if self.physical else "slice_index"
        self.blur_per_step: halo.BlurPerStep | None = None
        self._object_rank = None  # cached fractional slice rank of every pixel's depth
        if self.physical:
            self.focus_units = PhysicalUnits(
                focal_length_mm=self.focal_length_mm, f_number=self.f_number,
                pixel_pitch_mm=self.pixel_pitch_mm, lens_positions_dpt=positions,
                depth=self.depth, map_depth=self.map_depth, notes=self.notes,
            )
            self.slice_sensor_mm = self.focus_units.slice_focus
            # S_hat at map resolution (Eq. 3's input); object_sensor_mm is the full-size view
            self.map_object_sensor_mm = self.focus_units.map_object
        else:
            me = weakref.ref(self)  # no reference cycle: the stack is freed when dropped
            self.focus_units = IndexUnits(
                focus_order=self.focus_order, depth=self.depth, map_depth=self.map_depth,
                blur_per_step=lambda: me().measure_blur_per_step().px_per_step,
                optics=self.optics, notes=self.notes,
            )

    def _align(self, frames, align, calibration):
        """Estimate the alignment (no warping: see :meth:`warp_slices`)."""
        from focusd.pipeline import align as aligning

        kwargs: dict[str, Any] = {
            "focal_length_mm": self.focal_length_mm,
            "pixel_pitch_mm": self.pixel_pitch_mm,
            "max_size": int(self.preset_settings["align_size"]),
            # estimate first, warp once the fit is known to be plausible (so an in-place
            # warp never has to be undone)
            "apply": False,
        }
        if align == "optics":
            # thin-lens breathing predicted from the optics, no registration (fast)
            self._require("align='optics'", "focal_length_mm", "lens_positions_dpt")
            _, result = aligning.align_stack(
                frames, self.lens_positions_dpt, model="none", **kwargs
            )
        else:
            if align == "calibration":
                if calibration is None:
                    raise StackError("align='calibration' needs a calibration file (calibration)",
                                     parameter="calibration")
                if not isinstance(calibration, aligning.ScaleCalibration):
                    calibration = aligning.load_calibration(calibration)
                kwargs["calibration"] = calibration
                model = "auto"
            else:
                model = align
            h, w = frames.shape[1:3]
            _, result = aligning.align_stack(
                frames, self.lens_positions_dpt, model=model, **kwargs
            )
            if model != "none" and not _plausible(result, w, h):
                # registration diverged (a nearly featureless stack): fall back to the optics
                self.notes.append(
                    f"alignment: registration gave an implausible {result.model} fit "
                    f"(scales {np.min(result.scales):.3g}..{np.max(result.scales):.3g}); "
                    "used optics breathing only"
                )
                kwargs.pop("calibration", None)
                _, result = aligning.align_stack(
                    frames, self.lens_positions_dpt, model="none", **kwargs
                )
        # cubic resampling overshoots; linear light must stay in the frames' own range
        self._clip = (float(frames.min()), float(frames.max())) if frames.dtype == np.float32 \
            else None
        return result

    @property
    def frames(self) -> np.ndarray:
        """(Z, H, W, C) stack in the reference geometry: every slice not warped yet is
        warped now (composites warp only the slices they select)."""
        self.warp_slices(np.arange(self._shape[0]))
        return self._stack

    @property
    def shape(self) -> tuple[int, ...]:
        """(Z, H, W, C) of the stack (without warping anything)."""
        return self._shape

    @property
    def dtype(self) -> np.dtype:
        """dtype of the frames (without warping anything)."""
        return self._dtype

    def release_frames(self) -> None:
        """Let go of the frames, raw and aligned, so that their memory (most of a composite's)
        can be freed while a caller that composites no more writes its outputs (the CLI). The
        maps and the results already made stay readable; anything that needs the frames
        afterwards (:attr:`frames`, another composite) raises StackError."""
        self._raw = self._stack = None
        self._selection_luminance = [None] * self._shape[0]

    def frames_for(self, slices=None) -> np.ndarray:
        """(Z, H, W, C) the stack with the slices ``slices`` ((Z,) bool, or None for none) in
        the reference geometry, warped now where they were not: what a gather reading only
        those slices needs. The other slices may still be in their own geometry
        (:attr:`frames` warps them all)."""
        if slices is not None:
            self.warp_slices(np.flatnonzero(slices))
        self._check_frames()
        return self._stack

    def _check_frames(self) -> None:
        if self._stack is None:
            raise StackError("this PreparedStack's frames were released (release_frames); "
                             "prepare the stack again to composite it")

    @property
    def selection_luminance(self) -> list:
        """(Z,) list: each warped slice's luminance warped bilinearly
        (:func:`focusd.pipeline.composite.selection_luminance`), which the per-pixel selection
        measures sharpness on; None for a slice not warped (yet). Made only for stacks whose
        optics put them in that selection's regime (the blur grows by less than
        ``compositor.SELECTION_BLUR_PX`` per slice step): 2 bytes per pixel and slice, and
        0.25 ms a slice at 256x176 against the cubic warp's 0.42 ms."""
        return list(self._selection_luminance)

    @property
    def slices_warped(self) -> np.ndarray:
        """(Z,) bool: slices already in the reference geometry (all when not aligned)."""
        z = self._shape[0]
        return np.ones(z, bool) if self._pending is None else ~self._pending

    def warp_slices(self, indices) -> int:
        """Warp slices ``indices`` (stack order) into the reference geometry unless done
        already (cached; in place when ``copy=False``). Returns how many were warped now."""
        from focusd.pipeline import align as aligning

        self._check_frames()
        if self._pending is None:
            return 0
        with self._warp_lock:
            todo = [int(i) for i in np.unique(np.asarray(indices, np.int64)) if self._pending[i]]
            in_place = self._stack is self._raw
            interpolation = self.warp_interpolation
            identity = np.array([[1.0, 0, 0], [0, 1.0, 0]])
            buffer = None
            selection = self._selection_regime()
            for i in todo:
                # (one slice at a time: the fill's smoother waits at most one warp)
                with OPENCV_SPLIT_LOCK:
                    transform = self.alignment.transforms[i]
                    if selection:  # (from the slice's own pixels, before a warp in place)
                        self._selection_luminance[i] = compositing.selection_luminance(
                            self._raw[i], transform, linear=self.color == "linear",
                            white=self._selection_white())
                    if np.allclose(transform, identity, atol=1e-9):
                        if not in_place:
                            self._stack[i] = self._raw[i]
                    elif in_place:
                        if buffer is None:
                            buffer = np.empty_like(self._raw[0])
                        aligning.warp_slice(self._raw[i], transform, out=buffer,
                                            interpolation=interpolation)
                        self._stack[i] = buffer
                    else:
                        dst = self._stack[i]
                        warped = aligning.warp_slice(self._raw[i], transform, out=dst,
                                                     interpolation=interpolation)
                        if not np.shares_memory(warped, dst):  # OpenCV could not write in place
                            dst[...] = warped
                    if self._clip is not None:
                        np.clip(self._stack[i], *self._clip, out=self._stack[i])
                    self._pending[i] = False
        return len(todo)

    def _depth(self, options: dict):
        from focusd.pipeline import depth as depthing

        if self.preset_settings.get("edge_snap") is not None:
            options = {"edge_snap": self.preset_settings["edge_snap"], **options}

        z, h, w = self._raw.shape[:3]
        scale = depth_scale_for(self.preset_settings, h, w)
        frames = self._raw
        if self.alignment is not None:
            # Each slice's focus measure is computed in its own geometry and then warped (the
            # measure is smooth and warps safely). Measuring on warped slices instead reads the
            # warp: resampling softens a slice by an amount that depends on its sub-pixel
            # phase, most where the phase is half a pixel and not at all on the reference,
            # and on flat, noisy surfaces that alone decides the peak (the least-resampled
            # slice wins).
            options = {"transforms": self.alignment.transforms, **options}
        blur = self._max_blur_px()
        if blur is not None:
            options = {"max_blur_px": blur, **options}
        options = {"color": self.color, **options}
        if scale >= 1.0:
            job = self._coverage_job
            full_size = float(options.get("scale", 1.0)) >= 1.0  # (depth_options may set it)
            if self.alignment is not None and full_size and (job is None or job.done()):
                # at the frames' resolution depth's coverage maps are these (made at once
                # on small frames; on large ones depth makes its own, later than it needs
                # to wait for them)
                options = {"coverage": self._coverage_full(), **options}
            return depthing.depth_from_focus(frames, self.lens_positions_dpt, **options)
        # each slice is downscaled as it is read (no downscaled copy of the stack)
        d = depthing.depth_from_focus(frames, self.lens_positions_dpt, scale=scale, **options)
        self.notes.append(f"depth measured at {scale:.3g}x resolution")
        if d.extra.get("highlight_fraction"):
            # downscaled, a point light is a pixel or two, and its clipped area no longer
            # shows its focus (independent highlights-small: 34.15 dB at full resolution,
            # 29.95 at half, below the naive argmax's 30.89)
            finer = {name: depth_scale_for(settings, h, w) for name, settings in PRESETS.items()}
            finest = max(finer.values())
            remedy = ""
            if finest > scale:  # the first (cheapest) preset that measures it finest
                name = next(n for n, f in finer.items() if f == finest)
                remedy = f" (preset {name!r} measures depth at {finest:.3g}x)"
            self.notes.append(
                f"clipped highlights reach {100 * d.extra['highlight_fraction']:.1f} % of the "
                f"frame: depth at {scale:.3g}x resolution may take them from defocused "
                f"slices{remedy}")
        return d

    def _selection_regime(self) -> bool:
        """:func:`selection_regime` of this stack's optics (decided once, when prepared)."""
        return self._in_selection_regime

    def _selection_white(self) -> float:
        """The white a linear float stack's selection luminance is encoded relative to
        (:func:`focusd.pipeline.depth.linear_white` of the whole stack; 1.0 otherwise)."""
        if self.color != "linear" or self._dtype != np.float32:
            return 1.0
        if not hasattr(self, "_white"):
            from focusd.pipeline.depth import linear_white

            self._white = linear_white(self._raw)
        return self._white

    def _max_blur_px(self) -> float | None:
        """The largest blur radius (pixels) the sweep produces, from the optics: an object at
        the far end seen in the nearest slice, ``A (S_near / S_far - 1) / pitch``; None
        without the optics."""
        f, n, pitch = self.focal_length_mm, self.f_number, self.pixel_pitch_mm
        positions = self.lens_positions_dpt
        if positions is None or f is None or n is None or pitch is None or len(positions) < 2:
            return None
        s = np.asarray(optics.sensor_distance_mm(positions, f), np.float64)
        return float(optics.aperture_radius_mm(f, n) * (s.max() / s.min() - 1.0) / pitch)

    def measure_blur_per_step(self) -> halo.BlurPerStep:
        """Blur growth per slice step measured on the stack (cached)."""
        if self.blur_per_step is None:
            t0 = time.perf_counter()
            # the estimator walks slices in sorted focus order (no copy of the stack)
            # the full-size sorted index is made for the estimate and dropped after it (the
            # composite reads it at map resolution), unless something else kept it already
            upsampled = isinstance(self.depth, UpsampledDepth)
            sorted_index = self.depth.uncached("sorted_index") if upsampled \
                else self.depth.sorted_index
            # only the slices the estimate reads are aligned for it (warp="selected"), and it
            # ranks its tiles by the depth's guide (at the map's resolution), reading none
            self.blur_per_step = halo.estimate_blur_per_step(
                self.frames_for(None), sorted_index, order=self.order,
                before_reading=self.warp_slices,
                guide=self.depth.low.guide if upsampled else self.depth.guide,
            )
            self.timings["blur_estimate"] = time.perf_counter() - t0
        return self.blur_per_step


    def _require(self, what: str, *names: str, mentions: tuple[str, ...] = ()) -> None:
        """MissingOpticsError unless the optics ``names`` are known (see
        :func:`focusd.pipeline.units.require_optics`)."""
        require_optics(what, self.optics, names, mentions=mentions)

    def coverage(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(lowest, highest) sorted rank of the slices that see each pixel, (H, W) uint8 (uint16
        above 256 slices), or None when every slice sees every pixel (cached)."""
        if not hasattr(self, "_coverage_maps"):
            job, self._coverage_job = self._coverage_job, None
            self._coverage_maps = job.result() if job is not None else self._coverage_now()
        return self._coverage_maps

    def _coverage_full(self) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`coverage`, with the whole range at every pixel where it is None."""
        maps = self.coverage()
        if maps is not None:
            return maps
        z, h, w = self._raw.shape[:3]
        dtype = np.uint8 if z <= 256 else np.uint16
        return np.zeros((h, w), dtype), np.full((h, w), z - 1, dtype)

    def _coverage_now(self) -> tuple[np.ndarray, np.ndarray] | None:
        if self.alignment is None:
            return None
        from focusd.pipeline import align as aligning

        lo, hi = aligning.coverage_rank(self.alignment.transforms, self.shape[1:3], self.rank)
        z = len(self.rank)
        if float(lo.max()) > 0 or float(hi.min()) < z - 1:
            # ranks index the sorted positions; a byte each is a quarter of the float32 maps
            # (two 12 MB maps at 12 MP, not 48 MB ones)
            dtype = np.uint8 if z <= 256 else np.uint16
            return lo.astype(dtype), hi.astype(dtype)
        return None

    def object_rank_map(self) -> np.ndarray:
        """(H, W) float32 fractional slice rank of every pixel's depth (section 3.3's rule),
        computed at map resolution and upsampled; cached for later composites."""
        if self._object_rank is None:
            units = self.focus_units
            rank = compositing.object_rank(units.slice_focus, units.map_object)
            self._object_rank = resize_map(rank, self.shape[1:3])
        return self._object_rank

    # ---- compositing --------------------------------------------------------------------
    def composite(
        self,
        *,
        mode: str = "allfocus",
        focus_dpt: float | None = None,
        focus_index: float | None = None,
        f_number_virtual: float | None = None,
        k: float | None = None,
        defocus_mm=None,
        defocus_px=None,
        halo_correction: bool | None = None,
        halo_order: str = "foreground",
        halo_factor: float = halo.HALO_FACTOR,
        halo_metric: str | None = None,
        halo_min_confidence: float = 0.0,
        interpolation: str = "auto",
        out_dtype: str = "float32",
    ) -> CompositeResult:
        """Composite with a depth-of-field request:
        :func:`~focusd.pipeline.compositor.composite_prepared` with
        ``DepthOfField(mode, focus_dpt, focus_index, f_number_virtual, k, defocus_mm,
        defocus_px)`` and ``HaloOptions(halo_correction, halo_order, halo_factor,
        halo_metric, halo_min_confidence)``.

        Parameters
        ----------
        mode : "allfocus" | "reduced" | "freeform"
            all-in-focus (``C* = 0``); a virtual camera focused at ``focus_dpt`` with
            ``f_number_virtual`` (Eq. 2) or the flip factor ``k`` (section 5.1); or a given
            defocus map ``defocus_px`` (H, W, pixels of blur radius) or ``defocus_mm`` (H, W,
            mm on the sensor), signed as Eq. 1 (positive: focused beyond the object). Without
            optics ``defocus_px`` becomes slice steps through the measured blur growth per
            slice (:meth:`measure_blur_per_step`), so a plain folder takes freeform maps too.
        focus_dpt, focus_index : float, optional
            Reduced mode's focus, one of the two: a distance in dioptres (needs lens
            positions), or the (fractional) number of the slice in which the focused object is
            sharpest, in the stack's own order (0 = first frame): any stack, also a plain folder
            of images, with ``k`` (``f_number_virtual`` needs the optics). :meth:`index_at`
            gives the slice of a pixel.
        halo_correction : bool, optional
            Default from the preset (off for "preview").
        halo_order, halo_factor, halo_metric, halo_min_confidence
            See :class:`~focusd.pipeline.request.HaloOptions` (``order``, ``factor``,
            ``metric``, ``min_confidence``).
        interpolation : "auto" | "interpolate" | "nearest" | "sharpest"
            See :func:`~focusd.pipeline.compositor.composite_prepared`.
        out_dtype : "float32" | "input"
        """
        dof = DepthOfField(mode, focus_dpt=focus_dpt, focus_index=focus_index,
                           f_number_virtual=f_number_virtual, k=k, defocus_mm=defocus_mm,
                           defocus_px=defocus_px)
        halo_options = HaloOptions(enabled=halo_correction, order=halo_order,
                                   factor=halo_factor, metric=halo_metric,
                                   min_confidence=halo_min_confidence)
        return composite_prepared(self, dof, halo=halo_options, interpolation=interpolation,
                                  out_dtype=out_dtype)

    def requested_defocus(
        self,
        *,
        mode: str = "reduced",
        focus_dpt: float | None = None,
        focus_index: float | None = None,
        f_number_virtual: float | None = None,
        k: float | None = None,
    ) -> np.ndarray:
        """The defocus ``C*`` that :meth:`composite` with these arguments requests, without
        compositing: (H, W) float64, pixels of blur radius, signed as Eq. 1 (positive: focused
        beyond the object); NaN without optics when the blur growth per slice is not
        measurable. For editors that adjust a reduced depth of field (freeform markup)."""
        if mode not in ("allfocus", "reduced"):
            raise StackError(f"mode must be 'allfocus' or 'reduced', got {mode!r}",
                             parameter="mode")
        dof = DepthOfField(mode, focus_dpt=focus_dpt, focus_index=focus_index,
                           f_number_virtual=f_number_virtual, k=k)
        return requested_defocus(self, dof)

    # ---- queries ------------------------------------------------------------------------
    def index_at(self, x: float, y: float, *, radius_px: int = 3) -> float:
        """The slice in which pixel (x, y) is sharpest, as ``focus_index`` takes it: the
        median of the confident depths in the ``(2 radius_px + 1)^2`` window around the pixel
        (a tap is never pixel-exact), as a fractional slice number of the stack's own order.
        (x, y) are pixels of the output (the reference slice's geometry, full resolution)."""
        return self.focus_order.stack_index(
            self._median_at(self.depth.sorted_index, x, y, radius_px))

    def depth_at(self, x: float, y: float, *, radius_px: int = 3) -> float:
        """Depth under pixel (x, y) like :meth:`index_at`, in :attr:`units`: dioptres, or the
        fractional rank in sorted focus order without optics."""
        return self._median_at(self.focus_units.depth_map(), x, y, radius_px)

    def _median_at(self, values, x: float, y: float, radius_px: int) -> float:
        h, w = self.shape[1:3]
        x, y = float(x), float(y)
        if not (0 <= x <= w - 1 and 0 <= y <= h - 1):
            raise StackError(
                f"point ({x:g}, {y:g}) is outside the {w}x{h} image (0 <= x <= {w - 1}, "
                f"0 <= y <= {h - 1})"
            )
        r = int(radius_px)
        if r < 0:
            raise StackError(f"radius_px must be >= 0, got {radius_px!r}", parameter="radius_px")
        cx, cy = int(round(x)), int(round(y))
        rows = slice(max(0, cy - r), cy + r + 1)
        cols = slice(max(0, cx - r), cx + r + 1)
        window = np.asarray(values[rows, cols], np.float64)
        confident = np.isfinite(window) & (self.depth.confidence[rows, cols] >= 0.5)
        if not confident.any():
            confident = np.isfinite(window)
        if not confident.any():
            raise StackError(f"no depth is known around ({x:g}, {y:g}); pick a textured area")
        return float(np.median(window[confident]))


def _timed(fn, *args) -> float:
    """Seconds ``fn(*args)`` took."""
    t0 = time.perf_counter()
    fn(*args)
    return time.perf_counter() - t0


def _background(work, *, inline: bool = False) -> Future:
    """``work()`` started on a thread of its own (a daemon thread: an abandoned result does
    not keep the process alive), or with ``inline`` done at once; its Future."""
    future: Future = Future()
    if inline:
        try:
            future.set_result(work())
        except BaseException as exc:  # re-raised where the result is read, as on a thread
            future.set_exception(exc)
        return future

    def run():
        if future.set_running_or_notify_cancel():
            try:
                future.set_result(work())
            except BaseException as exc:  # re-raised where the result is read
                future.set_exception(exc)

    threading.Thread(target=run, name="prepare-background", daemon=True).start()
    return future


def _plausible(result, w: int, h: int) -> bool:
    """Whether an alignment is physically possible: finite transforms, breathing scales
    within a factor 1.5, shifts under a quarter of the frame."""
    t = np.asarray(result.transforms, np.float64)
    scales = np.asarray(result.scales, np.float64)
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(scales))):
        return False
    if np.any(scales < 1 / 1.5) or np.any(scales > 1.5):
        return False
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0, 1.0])
    moved = t @ centre - centre[:2]
    return bool(np.all(np.abs(moved) <= 0.25 * max(w, h)))
