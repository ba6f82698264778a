"""The high-level pipeline: stack in, halo-free composite out.

One entry point for ``focusd composite`` and the daemon::

    result = composite_stack(frames, lens_positions_dpt, focal_length_mm=..., f_number=...,
                             pixel_pitch_mm=..., mode="allfocus")

and a cached form for re-compositing one stack with new depth-of-field requests quickly
(alignment and depth are computed once)::

    prepared = PreparedStack(frames, lens_positions_dpt, focal_length_mm=..., ...)
    sharp = prepared.composite(mode="allfocus")
    shallow = prepared.composite(mode="reduced", focus_dpt=1.2, f_number_virtual=1.0)

Stages: align (engineer B's :func:`focusd.pipeline.align.align_stack`) -> depth from focus
(:func:`focusd.pipeline.depth.depth_from_focus`) -> requested defocus ``C*`` and preliminary
sensor map (Eqs. 2-3 or the flip form) -> halo-free sensor map (Eq. 4,
:mod:`focusd.pipeline.halo`) -> compositing (section 3.3).

Units. With full optics (focal length, f-number, pixel pitch, lens positions) maps are sensor
distances in mm and the halo bound is physical. Without them the pipeline works in
fractional slice-index units (slices sorted by focus): the halo bound comes from the blur
growth per slice measured on the stack (:func:`focusd.pipeline.halo.estimate_blur_per_step`);
all-in-focus and the flip form (``k``) work, Eq. 2 with ``f_number_virtual`` needs the optics.

Resolution. Depth runs at most at ``depth_max_mp`` megapixels (the preset's cap), and so do
every map derived from it - ``C*``, the preliminary and the halo-free sensor maps - because they
hold no more detail than the depth. The halo envelope is computed there with its slope scaled
by the upsampling factor, and only the final map is upsampled to the frames' size, by
:class:`focusd.pipeline.halo.LipschitzUpsampling` so that Eq. 4 still holds pixel by pixel, a
block of rows at a time as the gather reads it. Measured (1920x1280x32, maps at 1/2; current
depth): 0.1-0.2 dB below the full-resolution envelope of the upsampled map; at 4608x2592x32
(maps at 1/4) halo correction 1.0 -> 0.07-0.09 s and the pipeline's peak memory 1.85x -> 1.42x
the raw stack (``benchmarks/bench_composite.py --large``). Full-size depth, confidence and
sensor maps are made only when read (``PreparedStack.depth``, ``CompositeResult`` maps).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import cv2
import numpy as np

from focusd.pipeline import composite as compositing
from focusd.pipeline import defocus, halo, optics
from focusd.pipeline.errors import MissingOpticsError, StackError

__all__ = [
    "PIPELINE_VERSION",
    "PRESETS",
    "CompositeResult",
    "PreparedStack",
    "check_working_memory",
    "composite_stack",
    "working_memory_bytes",
]

PIPELINE_VERSION = "focusd-pipeline/1"

#: Processing presets. ``depth_scale``: resolution factor for depth from focus;
#: ``depth_max_mp``: when set, depth runs at a lower resolution still so that its maps have at
#: most this many megapixels (see :func:`depth_scale_for`). Measured on the simulator
#: (all-in-focus PSNR overall / edge band, 1920x1280x32 occluder): full-resolution depth
#: 37.7 / 33.6 dB, at 0.64x 42.5 / 35.8, at 0.51x 42.6 / 36.0, at 0.33x 42.3 / 35.5 - the
#: per-pixel noise swamps the focus measure at full resolution and area-downscaling averages
#: it away, while the window (tens of pixels) limits the depth's resolution anyway; at
#: 960x640 half resolution is within +-0.4 dB. Cost falls with the square of the scale.
#: ``halo``: whether halo correction runs by default; ``halo_metric``: pixel metric of Eq. 4.
#: ``edge_snap``: ``depth_from_focus``'s colour-guided edge snapping radius (None: its default,
#: 0: off). Off for ``preview``, whose composites skip halo correction: snapping moves the
#: background beside an occluder to its true (far) depth, and a far slice there shows the
#: occluder's blurred rim - the halo that only the correction removes (measured without halo
#: correction, 960x640x32: occluder 40.30 -> 39.36 dB, layers 39.98 -> 38.96 dB with snapping).
#: ``warp_interpolation``: how slices are warped into the reference geometry. Cubic keeps detail
#: that bilinear smooths by an amount varying with the sub-pixel phase, but costs 0.11 s per
#: 12 MP slice against 0.01-0.03 s, most of the alignment stage there.
#: ``warp_linear_above_mp``: frames of at least this many megapixels are warped bilinearly
#: instead (None: never). ``preview`` does so from 4 MP, where the cubic warp of 32 slices is
#: about half its time: at 12 MP 8.0 -> 3.9 s; below, the bilinear warp would save 10 % of the
#: time for 1.1 dB (640x416x16, 8 scenes; see docs/presets.md).
PRESETS: dict[str, dict[str, Any]] = {
    "preview": {
        "depth_scale": 0.5, "depth_max_mp": 0.3, "halo": False, "halo_metric": "chessboard",
        "align_size": 256, "edge_snap": 0, "warp_interpolation": "cubic",
        "warp_linear_above_mp": 4.0,
    },
    "balanced": {
        "depth_scale": 1.0, "depth_max_mp": 0.7, "halo": True, "halo_metric": "octagonal",
        "align_size": 512, "edge_snap": None, "warp_interpolation": "cubic",
        "warp_linear_above_mp": None,
    },
    "best": {
        "depth_scale": 1.0, "depth_max_mp": 1.0, "halo": True, "halo_metric": "euclidean",
        "align_size": 1024, "edge_snap": None, "warp_interpolation": "cubic",
        "warp_linear_above_mp": None,
    },
}
MODES = ("allfocus", "reduced", "freeform")
#: Directions of a sweep without lens positions (``PreparedStack(sweep=...)``).
SWEEPS = ("near-to-far", "far-to-near")
#: Without ``sweep``: the registered scales must spread this much (max / min - 1) and follow
#: the slice order this steadily (|correlation|) to tell the sweep's direction.
BREATHING_MIN = 0.002
BREATHING_TREND = 0.8
#: PreparedStack ``warp``: every slice up front, or only the slices composites select
WARP_MODES = ("all", "selected")
#: ``PreparedStack.composite(interpolation=...)`` values.
INTERPOLATIONS = ("auto", "interpolate", "nearest", "sharpest")
#: Blur radius (pixels) within which slices count as equally in focus for the "sharpest"
#: all-in-focus selection: a blur disc of half a pixel's radius stays inside the pixel.
SELECTION_BLUR_PX = 0.5
#: Preset ``warp_interpolation`` values (:func:`focusd.pipeline.align.warp_slice`).
WARP_INTERPOLATIONS = ("linear", "cubic", "lanczos")
#: The stack's optics, as the pipeline's parameters name them.
OPTICS = ("focal_length_mm", "f_number", "pixel_pitch_mm", "lens_positions_dpt")


class _Lazy:
    """A CompositeResult map given as an array or computed on first access (then kept)."""

    def __set_name__(self, owner, name):
        self.name = "_" + name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        value = getattr(obj, self.name)
        if callable(value):
            value = value()
            setattr(obj, self.name, value)
        return value


class CompositeResult:
    """Everything one composite produced.

    The maps may be computed on first access (when depth ran at a lower resolution, they are
    upsampled only when read, so compositing itself never holds them at full size).

    Attributes
    ----------
    image : (H, W, C) float32 in the frames' value scale (0..255 for uint8 frames, 0..65535
        for uint16, linear 0..1 for float32), in the geometry of slice ``reference_index``.
    depth_dpt : (H, W) float32 depth in dioptres (fractional sorted slice index when
        ``units == "slice_index"``).
    confidence : (H, W) float32 in [0, 1].
    preliminary_map, final_map : (H, W) float64 sensor distances in mm
        (``units == "dpt"``) or fractional sorted slice indices; ``final_map`` is halo-free
        when halo correction ran, else equal to ``preliminary_map``. ``final_map`` is the
        map the image was composited from.
    requested_defocus : (H, W) float64 ``C*`` in pixels of blur radius (signed).
    achieved_defocus : (H, W) float64 blur radius (pixels, signed) the final map gives.
    alignment : the AlignmentResult, or None when alignment was skipped.
    timings : seconds per stage ("align", "depth", "blur_estimate", "defocus", "halo",
        "composite").
    settings : JSON-able dict of everything that determined the result (for metadata).
    reference_index : stack index of the slice whose geometry the outputs are in.
    units : "dpt" (physical optics) or "slice_index".
    blur_per_step : halo.BlurPerStep when measured on the stack, else None.
    depth : the stack's DepthResult (full-resolution maps).
    """

    depth_dpt = _Lazy()
    confidence = _Lazy()
    preliminary_map = _Lazy()
    final_map = _Lazy()
    requested_defocus = _Lazy()
    achieved_defocus = _Lazy()

    def __init__(
        self,
        *,
        image: np.ndarray,
        depth_dpt,
        confidence,
        preliminary_map,
        final_map,
        requested_defocus,
        achieved_defocus,
        alignment: Any,
        timings: dict[str, float],
        settings: dict[str, Any],
        reference_index: int,
        units: str,
        blur_per_step: halo.BlurPerStep | None = None,
        depth: Any = None,
    ):
        """Map arguments are arrays or zero-argument callables that return them."""
        self.image = image
        self._depth_dpt = depth_dpt
        self._confidence = confidence
        self._preliminary_map = preliminary_map
        self._final_map = final_map
        self._requested_defocus = requested_defocus
        self._achieved_defocus = achieved_defocus
        self.alignment = alignment
        self.timings = timings
        self.settings = settings
        self.reference_index = reference_index
        self.units = units
        self.blur_per_step = blur_per_step
        self.depth = depth

    def __repr__(self) -> str:
        h, w = self.image.shape[:2]
        return f"CompositeResult({w}x{h}, units={self.units!r}, mode={self.settings.get('mode')!r})"


def _frames_and_optics(stack, lens_positions_dpt, focal_length_mm, f_number, pixel_pitch_mm):
    """Accept a FocalStack (its optics fill in what the caller did not give) or an array."""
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
    shape, dtype, *, aligned_copy: bool = True, depth_scale: float = 1.0
) -> int:
    """Memory the pipeline allocates for a stack of ``shape`` (Z, H, W[, C]) and ``dtype``,
    beyond the stack itself: the aligned copy (when ``aligned_copy``), the downscaled copy for
    depth (``depth_scale < 1``) and the per-pixel maps. An estimate that errs high."""
    z, h, w = (int(v) for v in shape[:3])
    c = int(shape[3]) if len(shape) > 3 else 1
    stack_bytes = z * h * w * c * np.dtype(dtype).itemsize
    total = h * w * (WORKING_BYTES_PER_PIXEL + WORKING_BYTES_PER_CHANNEL * c)
    if aligned_copy and z > 1:
        total += stack_bytes
    if depth_scale < 1.0:
        total += int(stack_bytes * depth_scale * depth_scale)
    return int(total)


def check_working_memory(
    shape,
    dtype,
    *,
    memory_limit_bytes: int | None = None,
    aligned_copy: bool = True,
    depth_scale: float = 1.0,
) -> int:
    """Raise StackError before any work when :func:`working_memory_bytes` exceeds
    ``memory_limit_bytes`` (default: 80 % of the memory the system has available now).
    Returns the estimate in bytes."""
    from focusd.pipeline.stack import available_memory_bytes

    need = working_memory_bytes(shape, dtype, aligned_copy=aligned_copy, depth_scale=depth_scale)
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


#: Virtual f-numbers a reduced depth of field accepts (``inf``, all in focus, too): the widest
#: is far beyond any lens (f/0.05), the narrowest beyond any pinhole (f/10000).
F_NUMBER_VIRTUAL_RANGE = (0.05, 10000.0)
#: Flip factors (section 5.1) accepted: k > 0 reduces the depth of field (N* = N / (1 + k)
#: in the paper's small-blur limit), 0 is the lens's own, -1 < k < 0 extends it part of the
#: way; k = -1 is all-in-focus (ask for that mode) and below it the map would overshoot.
K_RANGE = (-1.0, 100.0)


def check_reduced_request(*, f_number_virtual: float | None = None,
                          k: float | None = None) -> None:
    """Raise StackError naming the parameter when ``f_number_virtual`` or ``k`` lies outside
    :data:`F_NUMBER_VIRTUAL_RANGE` / :data:`K_RANGE` (k: ``-1 < k <= 100``). One check for
    the pipeline, the command line, the configuration and the web API."""
    if f_number_virtual is not None:
        n = float(f_number_virtual)
        lo, hi = F_NUMBER_VIRTUAL_RANGE
        if not (n == math.inf or lo <= n <= hi):
            raise StackError(f"f_number_virtual must be in {lo:g}..{hi:g} (or inf for all in "
                             f"focus), got {f_number_virtual!r}", parameter="f_number_virtual")
    if k is not None:
        value = float(k)
        lo, hi = K_RANGE
        if not (math.isfinite(value) and lo < value <= hi):
            raise StackError(f"k (flip factor) must be in ({lo:g}, {hi:g}]: above 0 reduces the "
                             f"depth of field (1 is the paper's flip), -1 would be all in focus; "
                             f"got {k!r}", parameter="k")


def warp_interpolation_for(settings: dict, height: int, width: int) -> str:
    """How slices of a ``height`` x ``width`` stack are warped under preset ``settings``:
    ``warp_interpolation``, or "linear" from ``warp_linear_above_mp`` megapixels on."""
    above = settings.get("warp_linear_above_mp")
    if above is not None and height * width >= float(above) * 1e6:
        return "linear"
    return str(settings.get("warp_interpolation", "cubic"))


def _sensor_map_mm(depth_dpt: np.ndarray, focal_length_mm: float) -> np.ndarray:
    """Thin-lens sensor distance (float64 mm) of every pixel's depth, a megapixel block at a
    time (whole-image float64 temporaries would triple the map's memory at the peak)."""
    h, w = depth_dpt.shape
    out = np.empty((h, w), np.float64)
    rows = max(1, (1 << 20) // max(w, 1))
    for y in range(0, h, rows):
        out[y : y + rows] = optics.sensor_distance_mm(
            depth_dpt[y : y + rows].astype(np.float64), focal_length_mm
        )
    return out


def _resize_map(m: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of a map to ``shape`` (float32; float64 stays float64)."""
    dtype = np.float64 if m.dtype == np.float64 else np.float32
    if m.shape == tuple(shape):
        return np.asarray(m, dtype)
    return cv2.resize(
        np.ascontiguousarray(m, dtype=dtype),
        (shape[1], shape[0]),
        interpolation=cv2.INTER_LINEAR,
    )


class _FullSize:
    """A map-resolution map (sensor distances in mm, or slice indices) at the frames'
    resolution: ``rows(y0, y1)`` gives float64 rows (what the gather asks for, a block at a
    time) and ``full()`` the whole (H, W) float64 map, both from one upsampling of ``ln S``
    (float32, relative to the map's minimum) for sensor distances - the halo bound is a
    slope bound on ``ln S`` - or of the slice index. With ``slope`` (per frame pixel, in
    those units) the upsampling keeps that bound (:func:`halo.lipschitz_upsample`;
    ``worst_ratio`` > 1 says it could not), else it is bilinear. At the frames' resolution
    both are the map itself."""

    def __init__(
        self, m: np.ndarray, shape: tuple[int, int], *, log: bool, slope: float | None = None
    ):
        self.m, self.shape, self.log, self.slope = m, tuple(shape), log, slope
        self._up: np.ndarray | None = None
        self._plan: halo.LipschitzUpsampling | None = None
        self._base = 0.0
        self.worst_ratio = 0.0

    def _small(self) -> np.ndarray:
        if self.log:
            self._base = math.log(float(self.m.min()))
            return (np.log(self.m) - self._base).astype(np.float32)
        return self.m.astype(np.float32)

    def prepare(self) -> float:
        """Plan a bound-keeping upsampling now (map-resolution work and the few cells
        bilinear interpolation would make too steep); returns ``worst_ratio``. The
        upsampling itself happens on the first ``rows``/``full`` call."""
        if self.m.shape != self.shape and self.slope is not None and self._plan is None:
            self._plan = halo.LipschitzUpsampling(self._small(), self.shape, self.slope)
            self.worst_ratio = self._plan.worst_ratio
        return self.worst_ratio

    def _upsampled(self) -> np.ndarray:
        if self._up is None:
            if self.slope is None:
                self._up = _resize_map(self._small(), self.shape)
            else:
                self.prepare()
                self._up = self._plan.apply()
        return self._up

    def rows(self, y0: int, y1: int) -> np.ndarray:
        if self.m.shape == self.shape:
            return self.m[y0:y1]
        r = self._upsampled()[y0:y1].astype(np.float64)
        if self.log:
            r += self._base
            np.exp(r, out=r)
        return r

    def full(self) -> np.ndarray:
        if self.m.shape == self.shape:
            return self.m
        h, w = self.shape
        out = np.empty((h, w), np.float64)
        step = max(1, (1 << 20) // max(w, 1))
        for y in range(0, h, step):
            out[y : y + step] = self.rows(y, min(y + step, h))
        return out


class UpsampledDepth:
    """A DepthResult measured at a lower resolution, seen at the frames' resolution: the same
    attributes, each (H, W) map upsampled (bilinear, float32) on first access and kept, so
    maps nobody reads are never allocated at full size. ``low`` is the measured result."""

    _MAPS = ("depth_dpt", "confidence", "index", "sorted_index", "peak_measure", "raw_depth",
             "guide", "supported")

    def __init__(self, low, shape: tuple[int, int], scale: float):
        self.low = low
        self.shape = tuple(shape)
        self.extra = {**low.extra, "scale": scale}
        self._maps: dict[str, np.ndarray] = {}
        self._lock = threading.RLock()  # "index" may resolve "sorted_index" inside

    def __getattr__(self, name):
        if name.startswith("__") or name in ("low", "shape", "_maps", "_lock"):
            raise AttributeError(name)  # not set yet (copy, pickle): never recurse
        if name not in UpsampledDepth._MAPS:
            return getattr(self.low, name)
        with self._lock:
            if name not in self._maps:
                if name == "index" and self.low.index is self.low.sorted_index:
                    # an ascending sweep's index is its sorted index: one map, not two
                    self._maps[name] = self.sorted_index
                elif name == "supported":
                    low = self.low.supported
                    self._maps[name] = None if low is None else cv2.resize(
                        low.view(np.uint8), self.shape[::-1], interpolation=cv2.INTER_NEAREST
                    ).astype(bool)
                else:
                    self._maps[name] = _resize_map(getattr(self.low, name), self.shape)
            return self._maps[name]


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
        Extra keyword arguments for ``depth_from_focus``.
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
        "all" (default): every slice is warped into the reference geometry up front and
        depth is measured on the warped stack. "selected": the transforms are estimated,
        depth is measured on the raw slices in each slice's own geometry
        (``depth_from_focus(..., transforms=...)``), and a slice is warped (once, cached)
        only when a composite's plan selects it or :attr:`frames` is read - slices without
        in-focus content are never warped for all-in-focus (simulated "layers" scene, 32
        slices: 24 warped - the regularised depth between the layers selects most slices in
        between, a few pixels each; prepare + all-in-focus 1.05 -> 1.03 s at 960x640, 8.9 ->
        8.0 s at 3840x2560, ``benchmarks/bench_slice_selection.py``). Its depth differs from
        "all"'s (measured on unwarped slices: 84 -> 90 % of the replay golden's pixels within
        0.15 dpt), so it is opt-in until the goldens are regenerated for it.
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
        frames, positions, f_mm, n, pitch, color = _frames_and_optics(
            stack, lens_positions_dpt, focal_length_mm, f_number, pixel_pitch_mm
        )
        check_working_memory(
            frames.shape,
            frames.dtype,
            memory_limit_bytes=memory_limit_bytes,
            aligned_copy=align != "none" and copy,
            depth_scale=float(settings["depth_scale"]),
        )
        self.preset = preset
        self._preset = settings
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
        z = frames.shape[0]

        self._report("align", 0.0)
        t0 = time.perf_counter()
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
        # are never warped for an all-in-focus composite.
        self._raw = frames
        self._stack = frames
        self._pending: np.ndarray | None = None  # (Z,) bool: slices not warped yet
        self._warp_lock = threading.Lock()
        if align == "none" or z == 1:
            from focusd.pipeline.align import reference_slice

            ref = reference_slice(positions, z=z)
        else:
            in_place = not copy and frames.flags.writeable and frames.flags.c_contiguous
            self.alignment = self._align(frames, align, calibration)
            self._stack = frames if in_place else np.empty_like(frames)
            self._pending = np.ones(z, bool)
            ref = int(self.alignment.reference_index)
        self.warp = warp
        self.reference_index = ref
        self.align = align
        self.timings["align"] = time.perf_counter() - t0

        self._report("depth", 0.2)
        t0 = time.perf_counter()
        # Depth and every map derived from it (preliminary and halo-free sensor maps) live at
        # the resolution depth was measured at ("map resolution"): the maps hold no more
        # detail than the depth, and the halo envelope costs 1/scale^2 less there. Only the
        # final map is upsampled, a block of rows at a time as the gather needs it.
        self.map_depth = self._depth(depth_options or {})
        self.timings["depth"] = time.perf_counter() - t0
        if warp == "all" and self._pending is not None:
            # after depth, which measures each slice in its own geometry (so an in-place warp
            # must wait for it)
            t_warp = time.perf_counter()
            self.warp_slices(np.arange(z))
            self.timings["align"] += time.perf_counter() - t_warp
        t0 = time.perf_counter()
        self.map_shape = tuple(self.map_depth.depth_dpt.shape)
        h, w = frames.shape[1:3]
        if self.map_shape == (h, w):
            self.depth = self.map_depth
        else:
            self.depth = UpsampledDepth(
                self.map_depth, (h, w), depth_scale_for(self._preset, h, w)
            )
        self.timings["depth"] += time.perf_counter() - t0
        self._report("depth", 0.7)

        # Sorted focus order; in slice-index units, which way is "near"?
        if positions is not None:
            self.order = np.argsort(positions, kind="stable")
            self.nearest_is_high = True
            if sweep is not None:
                self.notes.append(f"sweep={sweep!r} ignored: the lens positions say which way is near")
        else:
            self.order = np.arange(z)
            if sweep is not None:
                self.nearest_is_high, how = sweep == "far-to-near", f"sweep={sweep!r}"
            else:
                self.nearest_is_high, how = self._guess_sweep()
                how += "; set sweep if it is wrong"
            nearest = z - 1 if self.nearest_is_high else 0
            self.notes.append(f"no lens positions: slice {nearest} taken as the nearest ({how})")
        self.sweep = sweep
        self.rank = np.empty(z, np.float64)
        self.rank[self.order] = np.arange(z, dtype=np.float64)
        self.physical = all(
            v is not None
            for v in (positions, self.focal_length_mm, self.f_number, self.pixel_pitch_mm)
        )
        self.units = "dpt" if self.physical else "slice_index"
        self.blur_per_step: halo.BlurPerStep | None = None
        self._object_rank = None  # cached fractional slice rank of every pixel's depth
        self._depth64 = None  # cached float64 map-resolution depth for Eqs. 2-3
        self._object_sensor_full = None
        if self.physical:
            f = self.focal_length_mm
            self.slice_sensor_mm = np.asarray(optics.sensor_distance_mm(positions, f), np.float64)
            # S_hat at map resolution (Eq. 3's input); object_sensor_mm is the full-size view
            self.map_object_sensor_mm = _sensor_map_mm(self.map_depth.depth_dpt, f)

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
        if self.map_shape == self.shape[1:3]:
            return self.map_object_sensor_mm
        if self._object_sensor_full is None:
            self._object_sensor_full = _sensor_map_mm(self.depth.depth_dpt, self.focal_length_mm)
        return self._object_sensor_full

    @property
    def upsampled(self) -> bool:
        """Whether the maps are at a lower resolution than the frames."""
        return self.map_shape != self.shape[1:3]

    # ---- stages -----------------------------------------------------------------------
    def _report(self, stage: str, fraction: float) -> None:
        self._progress(stage, fraction)

    def _align(self, frames, align, calibration):
        """Estimate the alignment (no warping: see :meth:`warp_slices`)."""
        from focusd.pipeline import align as aligning

        kwargs: dict[str, Any] = {
            "focal_length_mm": self.focal_length_mm,
            "pixel_pitch_mm": self.pixel_pitch_mm,
            "max_size": int(self._preset["align_size"]),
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
        self.warp_slices(np.arange(self._stack.shape[0]))
        return self._stack

    @property
    def shape(self) -> tuple[int, ...]:
        """(Z, H, W, C) of the stack (without warping anything)."""
        return self._stack.shape

    @property
    def dtype(self) -> np.dtype:
        """dtype of the frames (without warping anything)."""
        return self._stack.dtype

    @property
    def slices_warped(self) -> np.ndarray:
        """(Z,) bool: slices already in the reference geometry (all when not aligned)."""
        z = self._stack.shape[0]
        return np.ones(z, bool) if self._pending is None else ~self._pending

    def warp_slices(self, indices) -> int:
        """Warp slices ``indices`` (stack order) into the reference geometry unless done
        already (cached; in place when ``copy=False``). Returns how many were warped now."""
        from focusd.pipeline import align as aligning

        if self._pending is None:
            return 0
        with self._warp_lock:
            todo = [int(i) for i in np.unique(np.asarray(indices, np.int64)) if self._pending[i]]
            in_place = self._stack is self._raw
            interpolation = self.warp_interpolation
            identity = np.array([[1.0, 0, 0], [0, 1.0, 0]])
            buffer = None
            for i in todo:
                transform = self.alignment.transforms[i]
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

        if self._preset.get("edge_snap") is not None:
            options = {"edge_snap": self._preset["edge_snap"], **options}

        z, h, w = self._raw.shape[:3]
        scale = depth_scale_for(self._preset, h, w)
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
            return depthing.depth_from_focus(frames, self.lens_positions_dpt, **options)
        # each slice is downscaled as it is read (no downscaled copy of the stack)
        d = depthing.depth_from_focus(frames, self.lens_positions_dpt, scale=scale, **options)
        self.notes.append(f"depth measured at {scale:.3g}x resolution")
        return d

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
            self.blur_per_step = halo.estimate_blur_per_step(
                self.frames, self.depth.sorted_index, order=self.order
            )
            self.timings["blur_estimate"] = time.perf_counter() - t0
        return self.blur_per_step

    def _require(self, what: str, *names: str, mentions: tuple[str, ...] = ()) -> None:
        """MissingOpticsError unless the optics ``names`` are known; ``what`` needs them
        (``mentions``: parameters ``what`` names, for the error's ``parameters``)."""
        values = {
            "focal_length_mm": self.focal_length_mm,
            "f_number": self.f_number,
            "pixel_pitch_mm": self.pixel_pitch_mm,
            "lens_positions_dpt": self.lens_positions_dpt,
        }
        missing = [n for n in names if values[n] is None]
        if missing:
            raise MissingOpticsError(
                f"{what} needs optics the stack does not carry; supply {', '.join(missing)}",
                parameter=(*missing, *mentions),
            )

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
        """Composite with a depth-of-field request.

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
        halo_order, halo_factor, halo_metric
            ``halo_order="foreground"``: at a depth edge the nearer object keeps its requested
            focus (for all-in-focus, Algorithm 1 with decreasing S; for flipped reduced-DoF
            maps the envelope runs the other way). ``halo_factor`` widens the assumed halo
            (:data:`focusd.pipeline.halo.HALO_FACTOR`: 1, the theory; the paper used 2). See
            :func:`focusd.pipeline.halo.lipschitz_envelope`.
        halo_min_confidence : float
            Only pixels whose depth confidence reaches this value constrain their
            neighbours; the others are set to the weakest level before the envelope (their
            focus is free to move). Default 0: Algorithm 1 on the depth map as given, which
            measured best or near best on every test stack (simulated scenes: -0.2..+0.8 dB
            against no correction; HCI antinous: +2.9 dB). 0.3 gains another 0.8 dB on
            HCI's textureless wall but costs up to 0.7 dB where textureless parts of a near
            object get pushed to far focus.
        interpolation : "auto" | "interpolate" | "nearest" | "sharpest"
            Blend bracketing slices (section 3.3), take the nearest slice only, or take per
            pixel the sharpest slice (after warping) among those focused within
            :data:`SELECTION_BLUR_PX` of its target (:func:`composite.composite_sharpest`;
            all-in-focus only). "auto": "sharpest" for all-in-focus where the blur grows by
            less than :data:`SELECTION_BLUR_PX` per slice step (several slices are then in
            focus at every depth, and the resampling of each decides which is sharpest),
            else "interpolate".
        out_dtype : "float32" | "input"
        """
        if mode not in MODES:
            raise StackError(f"mode must be one of {', '.join(MODES)}; got {mode!r}",
                             parameter="mode")
        if interpolation not in INTERPOLATIONS:
            raise StackError(
                f"interpolation must be one of {', '.join(INTERPOLATIONS)}; got {interpolation!r}",
                parameter="interpolation",
            )
        if interpolation == "sharpest" and mode != "allfocus":
            raise StackError(
                "interpolation='sharpest' makes all-in-focus images only; use 'interpolate' "
                f"for mode={mode!r}",
                parameter="interpolation",
            )
        requested_interpolation = interpolation
        interpolation = self._interpolation_for(mode, interpolation)
        do_halo = self._preset["halo"] if halo_correction is None else bool(halo_correction)
        metric = halo_metric or self._preset["halo_metric"]
        timings = dict(self.timings)
        h, w = self._stack.shape[1:3]

        focus_rank = None
        if mode == "reduced":
            focus_dpt, focus_rank = self._resolve_focus(focus_dpt, focus_index, f_number_virtual)

        # Eqs. 2-3 and the halo envelope run at map resolution (see __init__)
        t0 = time.perf_counter()
        if self.physical:
            prelim, requested_px = self._preliminary_physical(
                mode, focus_dpt, f_number_virtual, k, (defocus_mm, defocus_px)
            )
        else:
            prelim, requested_px = self._preliminary_index(
                mode, focus_rank, f_number_virtual, k, (defocus_mm, defocus_px)
            )
        timings["defocus"] = time.perf_counter() - t0

        self._report("halo", 0.75)
        t0 = time.perf_counter()
        final = prelim
        slope = None
        if halo_order not in ("foreground", "background"):
            raise StackError(f"halo_order must be 'foreground' or 'background', got "
                             f"{halo_order!r}", parameter="halo_order")
        # "foreground" means the nearer object keeps its requested focus at a depth edge. In
        # all-in-focus maps the sensor distance grows with nearness, so that is Algorithm 1's
        # decreasing-S order (raise the map); a flipped map (reduced depth of field, k > 0)
        # runs the other way, so the same intent lowers it.
        flipped = self._is_flipped(mode, f_number_virtual, k, prelim)
        map_order = halo_order
        if flipped:
            map_order = "background" if halo_order == "foreground" else "foreground"
        target = _FullSize(final, (h, w), log=self.physical)
        halo_floor = None  # the focus limit the trusted pixels impose (map resolution)
        if do_halo and len(self.rank) > 1:
            final, slope, halo_floor = self._halo(
                prelim, map_order, halo_factor, metric, halo_min_confidence
            )
            target = _FullSize(final, (h, w), log=self.physical, slope=slope)
            for _ in range(3):
                # the upsampled map must keep the bound; the map-resolution slope guarantees
                # it for isotropic scaling, anisotropic scaling may need a smaller one
                ratio = target.prepare() if slope is not None else 0.0
                if ratio <= 1.0:
                    break
                final, _, halo_floor = self._halo(
                    prelim, map_order, halo_factor, metric, halo_min_confidence,
                    shrink=0.999 / ratio,
                )
                target = _FullSize(final, (h, w), log=self.physical, slope=slope)
            else:
                raise StackError(
                    f"halo correction could not keep its bound at full size (ratio {ratio:.4f}); "
                    "report this stack, or use halo_correction=False"
                )
        timings["halo"] = time.perf_counter() - t0

        self._report("composite", 0.85)
        t0 = time.perf_counter()
        positions = self.slice_sensor_mm if self.physical else self.rank
        target_rows = self._seen_rows(target.rows, positions)
        object_rank = self._full_object_rank(positions)
        t_warp = time.perf_counter()
        selection = None
        if interpolation == "sharpest":
            selection = self._selection(positions, target_rows, (h, w), halo_floor)
            if self._pending is not None and self._pending.any():
                self.warp_slices(np.flatnonzero(selection["slices"]))
        elif self._pending is not None and self._pending.any():
            # warp only the slices this composite reads (the gather touches no other slice)
            needed = compositing.target_slices(
                positions, target_rows, (h, w), object_rank_map=object_rank, mode=interpolation
            )
            self.warp_slices(np.flatnonzero(needed))
        timings["warp"] = time.perf_counter() - t_warp
        if selection is not None:
            image = compositing.composite_sharpest(
                self._stack,
                positions,
                selection["target"],
                lower=selection["lower"],
                upper=selection["upper"],
                linear=self.color == "linear",
                out_dtype=out_dtype,
                slices=selection["slices"],
            )
        else:
            image = compositing.composite_target(
                self._stack,
                positions,
                target_rows,
                object_rank_map=object_rank,
                mode=interpolation,
                out_dtype=out_dtype,
            )
        timings["composite"] = time.perf_counter() - t0 - timings["warp"]
        self._report("done", 1.0)

        def final_full():
            # the map the gather read: the halo-free map, clamped to the slices that see
            # each pixel
            out = np.empty((h, w), np.float64)
            step = max(1, (1 << 20) // max(w, 1))
            for y in range(0, h, step):
                out[y : y + step] = target_rows(y, min(y + step, h))
            return out

        def achieved():
            # the selection's blur differs from the target's by at most SELECTION_BLUR_PX;
            # the map reports the target's (the bracketing the selection starts from)
            plan = compositing.bracket(
                positions, final_full(), object_rank_map=object_rank,
                mode="interpolate" if interpolation == "sharpest" else interpolation,
            )
            return self._achieved_px(plan.effective_index(positions))

        settings = {
            "pipeline_version": PIPELINE_VERSION,
            "mode": mode,
            "focus_dpt": focus_dpt,
            "focus_index": None if focus_rank is None else self._stack_index(focus_rank),
            "f_number_virtual": f_number_virtual,
            "k": k,
            "halo": do_halo,
            "halo_order": halo_order,
            "halo_map_order": map_order,
            "halo_factor": halo_factor,
            "halo_metric": metric,
            "halo_min_confidence": halo_min_confidence,
            "halo_slope_per_px": slope,
            "map_size": [int(self.map_shape[1]), int(self.map_shape[0])],
            "interpolation": interpolation,
            "interpolation_requested": requested_interpolation,
            "blur_per_step_px_optics": self._blur_step_px(),
            "selection_blur_px": SELECTION_BLUR_PX if interpolation == "sharpest" else None,
            "preset": self.preset,
            "warp_interpolation": None if self.alignment is None else self.warp_interpolation,
            "units": self.units,
            "focal_length_mm": self.focal_length_mm,
            "f_number": self.f_number,
            "pixel_pitch_mm": self.pixel_pitch_mm,
            "lens_positions_dpt": None
            if self.lens_positions_dpt is None
            else [float(p) for p in self.lens_positions_dpt],
            "reference_index": self.reference_index,
            "alignment_model": None if self.alignment is None else self.alignment.model,
            "align": self.align,
            "blur_per_step_px": None
            if self.blur_per_step is None
            else self.blur_per_step.px_per_step,
            "color": self.color,
            "size": [int(w), int(h)],
            "slices": int(len(self.rank)),
            "notes": list(self.notes),
        }
        preliminary = _FullSize(prelim, (h, w), log=self.physical)
        return CompositeResult(
            image=image,
            depth_dpt=lambda: self.depth.depth_dpt,
            confidence=lambda: self.depth.confidence,
            preliminary_map=preliminary.full,
            final_map=final_full,
            requested_defocus=lambda: _resize_map(np.asarray(requested_px, np.float64), (h, w)),
            achieved_defocus=achieved,
            alignment=self.alignment,
            timings=timings,
            settings=settings,
            reference_index=self.reference_index,
            units=self.units,
            blur_per_step=self.blur_per_step,
            depth=self.depth,
        )

    def _coverage(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(lowest, highest) sorted rank of the slices that see each pixel, (H, W) uint16, or
        None when every slice sees every pixel (cached)."""
        if not hasattr(self, "_coverage_maps"):
            maps = None
            if self.alignment is not None:
                from focusd.pipeline import align as aligning

                lo, hi = aligning.coverage_rank(
                    self.alignment.transforms, self.shape[1:3], self.rank
                )
                z = len(self.rank)
                if float(lo.max()) > 0 or float(hi.min()) < z - 1:
                    maps = (lo.astype(np.uint16), hi.astype(np.uint16))
            self._coverage_maps = maps
        return self._coverage_maps

    def _seen_rows(self, rows, positions):
        """``rows`` (the target, a block of rows at a time) clamped per pixel to the focus
        range of the slices that see the pixel: a slice magnified more than the reference
        misses a thin border of its view, where its warp only replicates its edge."""
        coverage = self._coverage()
        if coverage is None:
            return rows
        lo, hi = coverage
        sorted_positions = np.sort(np.asarray(positions, np.float64))

        def clamped(y0, y1):
            t = np.asarray(rows(y0, y1), np.float64)
            return np.clip(t, sorted_positions[lo[y0:y1]], sorted_positions[hi[y0:y1]])

        return clamped

    def _blur_step_px(self) -> float | None:
        """How much the blur radius (pixels) changes from one slice to the next: the median
        over neighbouring slices, from the optics (``A |S_j+1 - S_j| / S / pitch``), else
        measured on the stack; None when neither is known."""
        if len(self.rank) < 2:
            return None
        if self.physical:
            s = np.sort(self.slice_sensor_mm)
            a = optics.aperture_radius_mm(self.focal_length_mm, self.f_number)
            steps = a * np.diff(s) / (0.5 * (s[1:] + s[:-1])) / self.pixel_pitch_mm
            return float(np.median(steps))
        b = self._blur_or_nan()
        return b if math.isfinite(b) and b > 0 else None

    def _interpolation_for(self, mode: str, interpolation: str) -> str:
        if interpolation != "auto":
            return interpolation
        if mode != "allfocus":
            return "interpolate"
        step = self._blur_step_px()
        return "sharpest" if step is not None and step < SELECTION_BLUR_PX else "interpolate"

    def _selection(self, positions, rows, shape, halo_floor=None) -> dict:
        """The inputs of :func:`composite.composite_sharpest`: the full target map and the
        per-pixel range of focus its candidates may come from, in the composite's position
        units, and the slices that range reads.

        A pixel whose depth rests on its own detail (``DepthResult.supported``) takes its
        candidates within :data:`SELECTION_BLUR_PX` of blur of its target. Elsewhere the depth
        only says the pixel lies within the depth range around it (within the depth window's
        half-width: the window held both surfaces, or a textured neighbour won it, as at a
        near object's rim beside strong texture or a background pixel beside a sharp near
        edge), so the candidates span that range: from its nearest depth down to its farthest,
        but never farther than the halo-free map the trusted pixels impose (no focus beyond
        it lets a near object's light in), half a pixel of blur beyond either end. The
        candidates' measured sharpness, on a far finer window, decides among them."""
        h, w = shape
        target = np.empty((h, w), np.float64)
        step = max(1, (1 << 20) // max(w, 1))
        for y in range(0, h, step):
            target[y : y + step] = rows(y, min(y + step, h))
        radius = max(1, int(self.map_depth.window) // 2)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        # work in u = sign * position, so that nearer focus is larger u
        sign = 1.0 if (self.physical or self.nearest_is_high) else -1.0
        if self.physical:
            obj = self.map_object_sensor_mm.astype(np.float32)
        else:
            obj = self.map_depth.sorted_index.astype(np.float32)
        obj = obj * np.float32(sign)
        near = np.maximum(_resize_map(cv2.dilate(obj, kernel), (h, w)), sign * target)
        far = _resize_map(cv2.erode(obj, kernel), (h, w))
        own = np.asarray(sign * target, np.float32)
        if halo_floor is not None:
            floor = _resize_map(np.asarray(halo_floor, np.float32) * np.float32(sign), (h, w))
            far = np.maximum(far, floor)
        supported = getattr(self.depth, "supported", None)
        lowest = np.minimum(own, far) if supported is None else np.where(
            supported, own, np.minimum(own, far))
        if self.physical:
            # blur of an object focused at S~ seen in slice j: A |S_j - S~| / S~ (Eq. 1)
            a = optics.aperture_radius_mm(self.focal_length_mm, self.f_number)
            reach = SELECTION_BLUR_PX * self.pixel_pitch_mm / a
            lower, upper = lowest * (1.0 - reach), near * (1.0 + reach)
        else:
            reach = SELECTION_BLUR_PX / self._blur_step_px()
            lower, upper = lowest - reach, near + reach
        if sign < 0:
            lower, upper = -upper, -lower
        lower, upper = lower.astype(np.float32), upper.astype(np.float32)
        # the slices that see each pixel (the coverage clamp of the target)
        seen = self._coverage()
        if seen is not None:
            ps = np.sort(np.asarray(positions, np.float64)).astype(np.float32)
            np.minimum(upper, ps[seen[1]], out=upper)
            np.maximum(lower, ps[seen[0]], out=lower)
        slices = compositing.sharpest_candidates(positions, target, lower, upper)
        return {"target": target, "lower": lower, "upper": upper, "slices": slices}

    def _full_object_rank(self, positions) -> np.ndarray:
        """(H, W) float32 fractional slice rank of every pixel's depth (section 3.3's rule),
        computed at map resolution and upsampled; cached for later composites."""
        if self._object_rank is None:
            obj = self.map_object_sensor_mm if self.physical else self.map_depth.sorted_index
            rank = compositing.object_rank(positions, obj)
            self._object_rank = _resize_map(rank, self.shape[1:3])
        return self._object_rank

    def _preliminary_physical(self, mode, focus_dpt, f_number_virtual, k, defocus_maps):
        f, n, pitch = self.focal_length_mm, self.f_number, self.pixel_pitch_mm
        s_hat = self.map_object_sensor_mm
        if mode == "allfocus":
            # S0 = S_hat: a read-only view, not a copy (an image-sized float64 map saved);
            # np.zeros maps untouched zero pages, so C* = 0 costs no memory until written
            prelim = s_hat.view()
            prelim.flags.writeable = False
            return prelim, np.zeros(s_hat.shape)
        if self._depth64 is None:
            self._depth64 = self.map_depth.depth_dpt.astype(np.float64)
        depth = self._depth64
        a = optics.aperture_radius_mm(f, n)
        if mode == "freeform":
            c_star = self._freeform_map(*defocus_maps, unit="mm")
            # Eq. 3, S0 = S_hat (1 - C*/A), without raising where C* is beyond reach
            return self._reachable(s_hat * (1.0 - c_star / a)), c_star / pitch
        focus = float(focus_dpt)  # resolved by _resolve_focus
        if (f_number_virtual is None) == (k is None):
            raise StackError("reduced mode needs exactly one of f_number_virtual or k",
                             parameter=("f_number_virtual", "k"))
        check_reduced_request(f_number_virtual=f_number_virtual, k=k)
        if f_number_virtual is not None:
            n_star = float(f_number_virtual)
            # Eq. 2, C* = A* S* (P_hat - P*) / 1000, then Eq. 3, S0 = S_hat (1 - C*/A), in
            # place (these maps are image-sized float64; fewer temporaries is most of the cost)
            c_star = depth - focus
            a_star = 0.0 if math.isinf(n_star) else f / (2.0 * n_star)
            c_star *= a_star * optics.sensor_distance_mm(focus, f) / 1000.0
            s0 = c_star * (-1.0 / a)
            s0 += 1.0
            s0 *= s_hat
        else:
            k = float(k)
            s_focus = optics.sensor_distance_mm(focus, f)
            s0 = s_focus + k * (s_focus - s_hat)  # section 5.1 flip form
            c_star = a * (1.0 - s0 / s_hat)
        return self._reachable(s0), c_star / pitch

    def _reachable(self, s0: np.ndarray) -> np.ndarray:
        """Sensor distances below the farthest slice's are composited from that slice anyway;
        clamp them there, so a blur request beyond the stack's reach (large k, N* far below
        N, which Eq. 3 and the flip form turn into S0 <= 0) still gives the most blur the
        stack has instead of an error. The halo envelope of the clamped map is the same (or
        closer to the request), since the clamp is a constant and so Lipschitz."""
        floor = float(self.slice_sensor_mm.min())
        below = s0 < floor
        if below.any():
            note = "requested blur beyond the stack's reach: those pixels use the farthest slice"
            if np.any(s0 <= 0) and note not in self.notes:
                self.notes.append(note)
            s0 = np.maximum(s0, floor)
        return s0

    def _preliminary_index(self, mode, focus_rank, f_number_virtual, k, defocus_maps):
        obj = self.map_depth.sorted_index.astype(np.float64)
        if mode == "allfocus":
            return obj.copy(), np.zeros_like(obj)
        farther = self._farther_step()
        if mode == "freeform":
            c_px = self._freeform_map(*defocus_maps, unit="px")
            b = self._blur_for("freeform depth of field without optics")
            # Eq. 1 in slice steps: a positive C* is a focus beyond the object, C* / b slices
            return obj + farther * (c_px / b), c_px
        if k is None:
            raise StackError("reduced mode needs f_number_virtual or k",
                             parameter=("f_number_virtual", "k"))
        t = defocus.flip_index_map(obj, focus_index=focus_rank, k=k)
        return t, self._index_defocus_px(t, obj)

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
        focus_rank = None
        if mode == "reduced":
            focus_dpt, focus_rank = self._resolve_focus(focus_dpt, focus_index, f_number_virtual)
        if self.physical:
            _, requested = self._preliminary_physical(
                mode, focus_dpt, f_number_virtual, k, (None, None))
        else:
            _, requested = self._preliminary_index(
                mode, focus_rank, f_number_virtual, k, (None, None))
        return _resize_map(np.asarray(requested, np.float64), self.shape[1:3])

    def _farther_step(self) -> float:
        """The sign of a step towards farther focus in sorted slice rank."""
        return -1.0 if self.nearest_is_high else 1.0

    def _index_defocus_px(self, target_rank, object_rank) -> np.ndarray:
        """Eq. 1's signed blur radius in pixels (positive: focused beyond the object) of a
        composite focused at ``target_rank``, from the measured blur growth per slice (NaN
        when it is not measurable)."""
        steps = np.asarray(target_rank, np.float64) - np.asarray(object_rank, np.float64)
        return (self._farther_step() * self._blur_or_nan()) * steps

    def _blur_for(self, what: str) -> float:
        """The measured blur growth (px per slice step) ``what`` needs, or a clear error."""
        if len(self.rank) < 3:
            raise MissingOpticsError(
                f"{what} needs the blur growth per slice, which {len(self.rank)} slices cannot "
                f"show (3 or more); or supply the optics: {', '.join(OPTICS)}",
                parameter=OPTICS,
            )
        b = self.measure_blur_per_step().px_per_step
        if not (math.isfinite(b) and b > 0):
            raise MissingOpticsError(
                f"{what} needs the blur growth per slice, and these slices differ too little in "
                f"blur to measure it ({b:.2g} px per step); supply the optics: "
                f"{', '.join(OPTICS)}",
                parameter=OPTICS,
            )
        return b

    def _freeform_map(self, defocus_mm, defocus_px, *, unit: str) -> np.ndarray:
        """The freeform request at map resolution, float64, in ``unit`` ("mm" or "px")."""
        if (defocus_mm is None) == (defocus_px is None):
            raise StackError(
                "freeform mode needs one defocus map: defocus_px (H, W, pixels of blur radius, "
                "signed as Eq. 1) or defocus_mm (H, W, mm on the sensor)",
                parameter=("defocus_px", "defocus_mm"),
            )
        pitch = self.pixel_pitch_mm
        if defocus_px is not None:
            c = self._check_defocus_map(defocus_px, "defocus_px")
            return c * pitch if unit == "mm" else c
        c = self._check_defocus_map(defocus_mm, "defocus_mm")
        if unit == "mm":
            return c
        if pitch is None:
            raise MissingOpticsError(
                "defocus_mm needs the pixel pitch (pixel_pitch_mm); or give the map in pixels "
                "(defocus_px)",
                parameter=("pixel_pitch_mm", "defocus_mm", "defocus_px"),
            )
        return c / pitch

    def _resolve_focus(
        self, focus_dpt, focus_index, f_number_virtual
    ) -> tuple[float | None, float]:
        """Reduced mode's focus as (dioptres, or None without lens positions; fractional
        rank in sorted focus order)."""
        if f_number_virtual is not None and not self.physical:
            # Eq. 2 needs all of the optics: say so before anything about the focus
            self._require("mode='reduced' with f_number_virtual", *OPTICS,
                          mentions=("f_number_virtual",))
        if focus_dpt is not None and focus_index is not None:
            raise StackError("give the focus as focus_dpt or as focus_index, not both",
                             parameter=("focus_dpt", "focus_index"))
        z = len(self.rank)
        sorted_dpt = None if self.lens_positions_dpt is None else self.lens_positions_dpt[self.order]
        if focus_index is not None:
            rank = self._focus_rank(focus_index)
            if sorted_dpt is None:
                return None, rank
            return float(np.interp(rank, np.arange(z), sorted_dpt)), rank
        if focus_dpt is None:
            raise StackError(
                "reduced mode needs a focus: a distance (focus_dpt) or a slice (focus_index)",
                parameter=("focus_dpt", "focus_index"),
            )
        focus = float(focus_dpt)
        if not math.isfinite(focus):
            raise StackError(f"focus_dpt must be finite, got {focus_dpt!r}", parameter="focus_dpt")
        if sorted_dpt is None:
            raise MissingOpticsError(
                "a focus distance (focus_dpt) needs the stack's lens positions; supply "
                "lens_positions_dpt, or give the focus as a slice (focus_index)",
                parameter=("focus_dpt", "lens_positions_dpt", "focus_index"),
            )
        return focus, float(np.interp(focus, sorted_dpt, np.arange(z)))

    def _focus_rank(self, focus_index) -> float:
        """A slice number of the stack's own order (fractional between neighbours of a
        monotonic sweep) as a fractional rank in sorted focus order."""
        z = len(self.rank)
        try:
            i = float(focus_index)
        except (TypeError, ValueError):
            raise StackError(f"focus_index must be a number, got {focus_index!r}",
                             parameter="focus_index") from None
        if not (math.isfinite(i) and 0.0 <= i <= z - 1):
            raise StackError(
                f"focus_index must be a slice number in 0..{z - 1} (the stack's own order, "
                f"0 = first frame), got {focus_index!r}",
                parameter="focus_index",
            )
        steps = np.diff(self.rank)
        monotonic = bool(np.all(steps > 0) or np.all(steps < 0))
        if not monotonic and i != round(i):
            raise StackError(
                f"focus_index {i:g}: this stack's slices are not in focus order, so only whole "
                "slice numbers name a focus",
                parameter="focus_index",
            )
        return float(np.interp(i, np.arange(z), self.rank)) if monotonic else float(
            self.rank[int(round(i))])

    def _stack_index(self, rank: float) -> float:
        """The inverse of :meth:`_focus_rank`: a sorted rank as a slice number."""
        steps = np.diff(self.order)
        if np.all(steps > 0):  # the stack is in focus order (or has one slice)
            return float(rank)
        if np.all(steps < 0):
            return float(len(self.order) - 1 - rank)
        return float(self.order[int(round(rank))])

    def index_at(self, x: float, y: float, *, radius_px: int = 3) -> float:
        """The slice in which pixel (x, y) is sharpest, as ``focus_index`` takes it: the
        median of the confident depths in the ``(2 radius_px + 1)^2`` window around the pixel
        (a tap is never pixel-exact), as a fractional slice number of the stack's own order.
        (x, y) are pixels of the output (the reference slice's geometry, full resolution)."""
        return self._stack_index(self._median_at(self.depth.sorted_index, x, y, radius_px))

    def depth_at(self, x: float, y: float, *, radius_px: int = 3) -> float:
        """Depth under pixel (x, y) like :meth:`index_at`, in :attr:`units`: dioptres, or the
        fractional rank in sorted focus order without optics."""
        values = self.depth.depth_dpt if self.physical else self.depth.sorted_index
        return self._median_at(values, x, y, radius_px)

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

    def _check_defocus_map(self, values, name: str) -> np.ndarray:
        """The requested defocus (H, W) at the frames' resolution, as a map-resolution
        float64 map (area-averaged when depth ran at a lower resolution)."""
        shape = self.shape[1:3]
        c = np.asarray(values, dtype=np.float64)
        if c.shape != shape or not np.all(np.isfinite(c)):
            raise StackError(f"{name} must be a finite {shape} map, got shape {c.shape}",
                             parameter=name)
        if self.upsampled:
            c = cv2.resize(c, self.map_shape[::-1], interpolation=cv2.INTER_AREA)
        return c

    def _is_flipped(self, mode, f_number_virtual, k, prelim) -> bool:
        """Whether the requested map decreases with the object's nearness."""
        if mode == "allfocus":
            return False
        if mode == "reduced":
            if k is not None:
                return float(k) > 0
            return self.f_number is not None and float(f_number_virtual) < self.f_number
        # freeform: the sign of the map's correlation with the object's own focus
        obj = self.map_object_sensor_mm if self.physical else self.map_depth.sorted_index
        a = np.asarray(prelim, np.float64).ravel() - float(np.mean(prelim))
        b = np.asarray(obj, np.float64).ravel() - float(np.mean(obj))
        return float(a @ b) < 0

    def _trusted(self, min_confidence: float) -> np.ndarray | None:
        """Pixels whose depth may constrain their neighbours (map resolution); None when all
        may. A pixel constrains its neighbours when its depth rests on detail of its own
        (``DepthResult.supported``) and, with ``min_confidence``, is that confident."""
        supported = getattr(self.map_depth, "supported", None)
        trusted = None if supported is None else supported.copy()
        if min_confidence > 0:
            confident = self.map_depth.confidence >= min_confidence
            trusted = confident if trusted is None else trusted & confident
        if trusted is None or trusted.all() or not trusted.any():
            return None
        return trusted

    def _gated_envelope(self, u0, order: str, min_confidence: float, envelope,
                        floor_out: dict | None = None) -> np.ndarray:
        """The halo-free map with only trusted pixels as sources; ``envelope(values, order)``
        computes one envelope. See :func:`_trusted_envelope`."""
        return _trusted_envelope(u0, self._trusted(min_confidence), order, envelope, floor_out)

    def _halo(self, prelim, order, factor, metric, min_confidence, shrink: float = 1.0):
        if self.physical:
            a = optics.aperture_radius_mm(self.focal_length_mm, self.f_number)
            slope = halo.halo_slope_limit(
                aperture_radius_mm=a, pixel_pitch_mm=self.pixel_pitch_mm, factor=factor
            )
            c = self._map_slope(slope, metric) * shrink
            floor: dict = {}
            if metric in ("chessboard", "octagonal"):
                final = _log_envelope(prelim, c, order, metric, self._trusted(min_confidence),
                                      floor)
            else:
                u0 = np.log(prelim)
                u = self._gated_envelope(u0, order, min_confidence,
                                         lambda v, o: _envelope(v, c, o, metric), floor)
                final = np.where(u != u0, np.exp(u), prelim)
                floor["floor"] = np.exp(floor["floor"])
            return self._within_view(final, c, metric), slope, floor["floor"]
        if len(self.rank) < 3:
            self.notes.append("halo correction skipped: too few slices to measure blur growth")
            return prelim, None, None
        try:
            b = self.measure_blur_per_step().px_per_step
        except StackError as exc:
            self.notes.append(f"halo correction skipped: {exc}")
            return prelim, None, None
        slope = halo.index_slope_limit(blur_per_step_px=max(b, 1e-3), factor=factor)
        if not self.nearest_is_high:
            order = "background" if order == "foreground" else "foreground"
        c = self._map_slope(slope, metric) * shrink
        floor: dict = {}
        final = self._gated_envelope(prelim, order, min_confidence,
                                     lambda v, o: _envelope(v, c, o, metric), floor)
        return self._within_view(final, c, metric), slope, floor["floor"]

    def _within_view(self, final, slope: float, metric: str) -> np.ndarray:
        """The halo-free ``final`` map (map resolution, the composite's units) kept within the
        focus range of the slices that see each pixel, and still halo-free: the limits are
        replaced by their largest (smallest) ``slope``-Lipschitz map below (above), so that
        the clamp, a minimum (maximum) of Lipschitz maps, keeps the bound; the gather's own
        clamp to the slices that see a pixel then binds nowhere."""
        coverage = self._coverage()
        if coverage is None:
            return final
        h, w = self.shape[1:3]
        hm, wm = self.map_shape
        k = (int(math.ceil(h / hm)) | 1, int(math.ceil(w / wm)) | 1)
        kernel = np.ones(k, np.uint8)
        lo, hi = coverage
        if (hm, wm) != (h, w):
            # the most restrictive limit within each map cell
            lo = cv2.resize(cv2.dilate(lo, kernel), (wm, hm), interpolation=cv2.INTER_NEAREST)
            hi = cv2.resize(cv2.erode(hi, kernel), (wm, hm), interpolation=cv2.INTER_NEAREST)
        if self.physical:
            ps = np.log(np.sort(self.slice_sensor_mm))
            u = np.log(np.asarray(final, np.float64))
        else:
            ps = np.arange(len(self.rank), dtype=np.float64)
            u = np.asarray(final, np.float64)
        # (a limit every slice reaches binds nowhere: no envelope needed)
        upper = _envelope(ps[hi], slope, "background", metric) if hi.min() < len(ps) - 1 \
            else np.full(u.shape, ps[-1])
        lower = _envelope(ps[lo], slope, "foreground", metric) if lo.max() > 0 \
            else np.full(u.shape, ps[0])
        clamped = np.clip(u, lower, upper)
        if self.physical:
            return np.where(clamped != u, np.exp(clamped), final)
        return clamped

    def _map_slope(self, slope: float, metric: str) -> float:
        """The envelope's slope per map pixel for ``slope`` per frame pixel.

        At the frames' resolution it is ``slope``. At a lower map resolution the final map is
        upsampled by :func:`halo.lipschitz_upsample`, whose steepest gradient is at most
        1.0824 times the map's largest axis step (per frame pixel): the octagonal envelope
        keeps exactly that margin, so it runs at ``slope`` times the upsampling factor; the
        chessboard and Euclidean ones allow full axis steps, so theirs is divided by 1.0824.
        Less 1e-3 for float32 rounding of the upsampled map."""
        if not self.upsampled:
            return slope
        (h, w), (hm, wm) = self.shape[1:3], self.map_shape
        factor = min(w / wm, h / hm)
        margin = 1.0 if metric == "octagonal" else 1.0 / halo.OCTAGONAL_EXCESS
        return slope * factor * margin * (1.0 - 1e-3)

    def _achieved_px(self, effective):
        if self.physical:
            c = defocus.achieved_defocus_mm(
                self.depth.depth_dpt,
                effective,
                focal_length_mm=self.focal_length_mm,
                f_number=self.f_number,
            )
            return c / self.pixel_pitch_mm
        return self._index_defocus_px(effective, self.depth.sorted_index)

    def _blur_or_nan(self) -> float:
        # blur growth per slice for reporting defocus in pixels; NaN when not measurable
        if len(self.rank) < 3:
            return float("nan")
        try:
            return self.measure_blur_per_step().px_per_step
        except StackError:
            return float("nan")


#: Registration needs at least this many pixels on the short side (its pyramid and margins).
MIN_REGISTRATION_SIZE = 16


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


def _trusted_envelope(u0, trusted, order: str, envelope, floor_out: dict | None = None):
    """Algorithm 1 with only ``trusted`` pixels as halo sources.

    ``F = max(E_fg(sources), E_bg(u0))`` for the foreground order (min and mirrored for the
    background order), where the sources are ``u0`` on trusted pixels and the weakest value
    elsewhere: the first term raises the map around trusted near pixels as Algorithm 1 does,
    the second is the largest halo-free map below ``u0``, so an untrusted pixel keeps as much
    of its own focus as the bound allows from below, but raises nobody. Both are Lipschitz
    with the slope, so ``F`` is (halo-free); trusted pixels keep at least their value; with
    every pixel trusted ``F`` is the plain envelope. ``envelope(values, order)`` computes one
    envelope; ``trusted`` None means all. ``floor_out["floor"]`` receives the first term: the
    focus no pixel may go beyond (farther, for the foreground order) without a halo."""
    if trusted is None:
        out = envelope(u0, order)
        if floor_out is not None:
            floor_out["floor"] = out
        return out
    other = "background" if order == "foreground" else "foreground"
    weakest = u0.min() if order == "foreground" else u0.max()
    raised = envelope(np.where(trusted, u0, weakest), order)
    if floor_out is not None:
        floor_out["floor"] = raised
    kept = envelope(u0, other)
    return np.maximum(raised, kept) if order == "foreground" else np.minimum(raised, kept)


def _log_envelope(
    prelim: np.ndarray, slope: float, order: str, metric: str, trusted: np.ndarray | None,
    floor_out: dict | None = None,
) -> np.ndarray:
    """Halo-free sensor map ``exp(envelope(ln S0))`` for the chessboard and octagonal
    metrics (:func:`halo.envelope_raises`, the lattice envelope): ``ln S0`` in float64, and
    ``exp`` only on the pixels the envelope moved (the others keep S0 exactly). With
    ``trusted``, only trusted pixels are sources (:func:`_trusted_envelope`). Peak memory: the
    float64 log map, three uint16 maps and the result (twice the maps with ``trusted``)."""
    # OpenCV's log: twice as fast as numpy's, and within a few ulp of it, far inside the
    # lattice's rounding margin (0.05 of a quantum, 1/277 of one pixel step's change)
    u = cv2.log(np.ascontiguousarray(prelim, dtype=np.float64))
    final = np.array(prelim, dtype=np.float64, copy=True)
    if trusted is None:
        raised, new = halo.envelope_raises(u, slope * (1 - 1e-5), order=order, metric=metric)
        del u
        final.flat[raised] = np.exp(new)
        if floor_out is not None:
            floor_out["floor"] = final
        return final
    f = _trusted_envelope(u, trusted, order, lambda v, o: _envelope(v, slope, o, metric),
                          floor_out)
    moved = f != u
    final[moved] = np.exp(f[moved])
    if floor_out is not None:
        floor_out["floor"] = np.exp(floor_out["floor"])
    return final


def _envelope(u0: np.ndarray, slope: float, order: str, metric: str) -> np.ndarray:
    if metric in ("chessboard", "octagonal"):
        # the lattice envelope (untouched pixels keep their exact value)
        raised, new = halo.envelope_raises(u0, slope * (1 - 1e-5), order=order, metric=metric)
        out = np.array(u0, dtype=np.float64, copy=True)
        out.flat[raised] = new
        return out
    # Euclidean: one distance transform per level, so quantise to a grid of a quarter of
    # one pixel's allowed change, rounding outward (up for foreground) so the result still
    # bounds the preliminary map.
    step = slope / 4.0
    q = np.ceil(u0 / step) if order == "foreground" else np.floor(u0 / step)
    levels = np.unique(q).size
    if levels > 4096:
        return halo.lipschitz_envelope(u0, slope, order=order, metric="chessboard", method="auto")
    return halo.lipschitz_envelope(
        q * step, slope, order=order, metric="euclidean", method="levels"
    )


def composite_stack(
    stack,
    lens_positions_dpt=None,
    *,
    focal_length_mm: float | None = None,
    f_number: float | None = None,
    pixel_pitch_mm: float | None = None,
    mode: str = "allfocus",
    focus_dpt: float | None = None,
    focus_index: float | None = None,
    f_number_virtual: float | None = None,
    k: float | None = None,
    defocus_mm=None,
    defocus_px=None,
    halo: bool | None = None,
    halo_order: str = "foreground",
    halo_factor: float = halo.HALO_FACTOR,
    halo_metric: str | None = None,
    halo_min_confidence: float = 0.0,
    align: str = "auto",
    calibration=None,
    preset: str = "balanced",
    interpolation: str = "auto",
    out_dtype: str = "float32",
    depth_options: dict | None = None,
    progress=None,
    memory_limit_bytes: int | None = None,
    copy: bool = True,
    warp: str = "all",
) -> CompositeResult:
    """Align, measure depth and composite in one call; see :class:`PreparedStack` and
    :meth:`PreparedStack.composite` for the parameters. ``halo=None`` follows the preset."""
    prepared = PreparedStack(
        stack,
        lens_positions_dpt,
        focal_length_mm=focal_length_mm,
        f_number=f_number,
        pixel_pitch_mm=pixel_pitch_mm,
        align=align,
        calibration=calibration,
        preset=preset,
        depth_options=depth_options,
        progress=progress,
        memory_limit_bytes=memory_limit_bytes,
        copy=copy,
        warp=warp,
    )
    return prepared.composite(
        mode=mode,
        focus_dpt=focus_dpt,
        focus_index=focus_index,
        f_number_virtual=f_number_virtual,
        k=k,
        defocus_mm=defocus_mm,
        defocus_px=defocus_px,
        halo_correction=halo,
        halo_order=halo_order,
        halo_factor=halo_factor,
        halo_metric=halo_metric,
        halo_min_confidence=halo_min_confidence,
        interpolation=interpolation,
        out_dtype=out_dtype,
    )
