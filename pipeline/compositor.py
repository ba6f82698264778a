"""Compositing a prepared stack: a depth-of-field request in, a :class:`CompositeResult` out.

:func:`composite_prepared` runs the request's stages on a
:class:`~focusd.pipeline.prepare.PreparedStack` (alignment and depth done once there):

1. the requested defocus ``C*`` and the preliminary map (Eqs. 2-3, the flip form of section
   5.1, or a freeform map), in the stack's unit system (:mod:`focusd.pipeline.units`);
2. the halo-free map (Eq. 4, :func:`focusd.pipeline.envelope.halo_free_map`), upsampled to
   the frames by a bound-keeping interpolation (:class:`focusd.pipeline.maps.FullSizeMap`);
3. the gather (section 3.3, :mod:`focusd.pipeline.composite`), warping only the slices it
   reads.

All maps up to the last upsampling live at the resolution depth was measured at.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from focusd.pipeline import composite as compositing
from focusd.pipeline import envelope
from focusd.pipeline.errors import MissingOpticsError, StackError
from focusd.pipeline.maps import FullSizeMap, full_rows, resize_map
from focusd.pipeline.memory import TRIM_MIN_BYTES, return_freed_memory
from focusd.pipeline.request import ALL_IN_FOCUS, DepthOfField, HaloOptions

__all__ = [
    "INTERPOLATIONS",
    "PIPELINE_VERSION",
    "SELECTION_BLUR_PX",
    "CompositeResult",
    "composite_prepared",
    "requested_defocus",
]

PIPELINE_VERSION = "focusd-pipeline/1"
#: ``interpolation`` values of :func:`composite_prepared`.
INTERPOLATIONS = ("auto", "interpolate", "nearest", "sharpest")
#: Blur radius (pixels) within which slices count as equally in focus for the "sharpest"
#: all-in-focus selection: a blur disc of half a pixel's radius stays inside the pixel. The
#: candidates also reach one slice step beyond each pixel's depth range (a sparse sweep's
#: neighbours: :func:`_a_step_beyond`).
SELECTION_BLUR_PX = 0.5
#: Blur (pixels) by which the halo-free map must have raised a supported pixel's focus above its
#: own depth before the slices at that depth become its candidates too (:func:`selection`):
#: below it the light the map keeps off spreads over less than a pixel.
HALO_TRADE_BLUR_PX = 1.0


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
    depth_map : (H, W) float32 each pixel's depth in ``depth_units``: "dpt" (dioptres) when
        the stack has lens positions, else "slice_index" (fractional slice index in sorted
        focus order, ``depth.sorted_index``). ``depth_dpt`` is the map in dioptres only
        (None without lens positions).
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

    depth_map = _Lazy()
    confidence = _Lazy()
    preliminary_map = _Lazy()
    final_map = _Lazy()
    requested_defocus = _Lazy()
    achieved_defocus = _Lazy()

    def __init__(
        self,
        *,
        image: np.ndarray,
        depth_map,
        depth_units: str,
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
        blur_per_step: Any = None,
        depth: Any = None,
    ):
        """Map arguments are arrays or zero-argument callables that return them."""
        self.image = image
        self._depth_map = depth_map
        self.depth_units = depth_units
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

    @property
    def depth_dpt(self) -> np.ndarray | None:
        """``depth_map`` in dioptres, or None when it is in slice-index units."""
        return self.depth_map if self.depth_units == "dpt" else None

    def __repr__(self) -> str:
        h, w = self.image.shape[:2]
        return f"CompositeResult({w}x{h}, units={self.units!r}, mode={self.settings.get('mode')!r})"


# ---- the request -----------------------------------------------------------------------


def _interpolation_for(prepared, mode: str, interpolation: str) -> str:
    """``interpolation`` checked against ``mode``, "auto" resolved: "sharpest" for
    all-in-focus wherever the blur per slice step is known (from the optics, or measured)
    and either grows by less than :data:`SELECTION_BLUR_PX` a step, or the stack's measures
    fit the selection's cache (:func:`selection_fits`), or the preset says
    ``selection_beyond_cache`` (``best``); else "interpolate" (and a note says so).

    Blending the two slices that bracket a pixel's depth gives at best the sharper one's
    detail, and less where the depth is off; choosing per pixel among the slices around it
    by their measured sharpness keeps that detail. On sparse sweeps (the bench scenes at 4
    slices, the independent ones thinned to 8 or 4; the blur growing by 0.6-1.9 px a step)
    blending fell below the naive per-pixel argmax in the edge band on 6 of the 7 bench
    scenes with depth edges (by 1.4-7.3 dB) and on 5 of the 6 thinned scenes; the selection,
    its candidates reaching a step (:func:`_a_step_beyond`), on 1 of those 13."""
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
    if interpolation != "auto":
        return interpolation
    if mode != "allfocus":
        return "interpolate"
    step = prepared.focus_units.blur_step_px()
    if step is None:
        return "interpolate"
    if (step < SELECTION_BLUR_PX or selection_fits(prepared.shape)
            or prepared.preset_settings.get("selection_beyond_cache")):
        return "sharpest"
    note = (f"all-in-focus blended between bracketing slices: the per-pixel selection "
            f"(sharper on a sweep whose blur grows by {step:.2g} px a step) would measure "
            f"{prepared.shape[0]} slices of {prepared.shape[1] * prepared.shape[2] / 1e6:.3g} "
            "MP, past its cache, in about twice the time; preset 'best' selects")
    if note not in prepared.notes:
        prepared.notes.append(note)
    return "interpolate"


def selection_fits(shape) -> bool:
    """Whether a stack of ``shape`` (Z, H, W[, C]) keeps the per-pixel selection's measures of
    all its slices in :data:`~focusd.pipeline.composite.SELECTION_CACHE_BYTES` (float32
    each). Past that the selection measures every slice twice: at 4608x2592x32 it took
    7.9 s against the blend's 0.5, and the whole command twice its time; a 960x640x32 stack
    needs 79 MB."""
    z, h, w = (int(v) for v in shape[:3])
    return z * h * w * 4 <= compositing.SELECTION_CACHE_BYTES


def resolve_focus(prepared, dof: DepthOfField) -> tuple[float | None, float]:
    """A reduced request's focus as (dioptres, or None without lens positions; fractional
    rank in sorted focus order)."""
    # Eq. 2 needs all of the optics: say so before anything about the focus
    prepared.focus_units.check_aperture(dof.f_number_virtual)
    focus_dpt, focus_index = dof.focus_dpt, dof.focus_index
    if focus_dpt is not None and focus_index is not None:
        raise StackError("give the focus as focus_dpt or as focus_index, not both",
                         parameter=("focus_dpt", "focus_index"))
    order = prepared.focus_order
    z = len(order.rank)
    positions = prepared.lens_positions_dpt
    sorted_dpt = None if positions is None else positions[order.order]
    if focus_index is not None:
        rank = order.rank_of(focus_index)
        if sorted_dpt is None:
            return None, rank
        return float(np.interp(rank, np.arange(z), sorted_dpt)), rank
    if focus_dpt is None:
        raise StackError(
            "reduced mode needs a focus: a distance (focus_dpt) or a slice (focus_index)",
            parameter=("focus_dpt", "focus_index"),
        )
    focus = float(focus_dpt)
    if not np.isfinite(focus):
        raise StackError(f"focus_dpt must be finite, got {focus_dpt!r}", parameter="focus_dpt")
    if sorted_dpt is None:
        raise MissingOpticsError(
            "a focus distance (focus_dpt) needs the stack's lens positions; supply "
            "lens_positions_dpt, or give the focus as a slice (focus_index)",
            parameter=("focus_dpt", "lens_positions_dpt", "focus_index"),
        )
    return focus, float(np.interp(focus, sorted_dpt, np.arange(z)))


def _defocus_map(prepared, values, name: str) -> np.ndarray:
    """A requested defocus (H, W) at the frames' resolution, as a map-resolution float64 map
    (area-averaged when depth ran at a lower resolution)."""
    shape = prepared.shape[1:3]
    c = np.asarray(values, dtype=np.float64)
    if c.shape != shape or not np.all(np.isfinite(c)):
        raise StackError(f"{name} must be a finite {shape} map, got shape {c.shape}",
                         parameter=name)
    if prepared.upsampled:
        c = cv2.resize(c, prepared.map_shape[::-1], interpolation=cv2.INTER_AREA)
    return c


def _freeform_map(prepared, dof: DepthOfField, unit: str) -> np.ndarray:
    """The freeform request at map resolution, float64, in ``unit`` ("mm" or "px")."""
    if (dof.defocus_mm is None) == (dof.defocus_px is None):
        raise StackError(
            "freeform mode needs one defocus map: defocus_px (H, W, pixels of blur radius, "
            "signed as Eq. 1) or defocus_mm (H, W, mm on the sensor)",
            parameter=("defocus_px", "defocus_mm"),
        )
    pitch = prepared.pixel_pitch_mm
    if dof.defocus_px is not None:
        c = _defocus_map(prepared, dof.defocus_px, "defocus_px")
        return c * pitch if unit == "mm" else c
    c = _defocus_map(prepared, dof.defocus_mm, "defocus_mm")
    if unit == "mm":
        return c
    if pitch is None:
        raise MissingOpticsError(
            "defocus_mm needs the pixel pitch (pixel_pitch_mm); or give the map in pixels "
            "(defocus_px)",
            parameter=("pixel_pitch_mm", "defocus_mm", "defocus_px"),
        )
    return c / pitch


def preliminary_map(prepared, dof: DepthOfField, focus_dpt, focus_rank):
    """(preliminary map, requested ``C*`` in px), both (h, w) float64 at map resolution, in
    the stack's unit system; ``focus_dpt``/``focus_rank`` from :func:`resolve_focus`."""
    units = prepared.focus_units
    if dof.mode == "allfocus":
        return units.all_in_focus()
    if dof.mode == "freeform":
        return units.freeform(_freeform_map(prepared, dof, units.freeform_unit))
    return units.reduced(focus_dpt, focus_rank, dof.f_number_virtual, dof.k)


def requested_defocus(prepared, dof: DepthOfField) -> np.ndarray:
    """The defocus ``C*`` that compositing ``dof`` requests, without compositing: (H, W)
    float64, pixels of blur radius, signed as Eq. 1; NaN without optics when the blur growth
    per slice is not measurable. All-in-focus and reduced requests only."""
    if dof.mode not in ("allfocus", "reduced"):
        raise StackError(f"mode must be 'allfocus' or 'reduced', got {dof.mode!r}",
                         parameter="mode")
    focus_dpt, focus_rank = dof.focus_dpt, None
    if dof.mode == "reduced":
        focus_dpt, focus_rank = resolve_focus(prepared, dof)
    _, requested = preliminary_map(prepared, dof, focus_dpt, focus_rank)
    return resize_map(np.asarray(requested, np.float64), prepared.shape[1:3])


# ---- halo correction -------------------------------------------------------------------


@dataclass
class _HaloMap:
    """The map the gather reads, and how it was made."""

    final: np.ndarray  # (h, w) float64, map resolution
    target: FullSizeMap  # ``final`` at the frames' resolution
    slope: float | None  # the bound per frame pixel, None without halo correction
    floor: np.ndarray | None  # the focus limit the trusted pixels impose (map resolution)
    map_order: str  # the envelope's order on this map


def _is_flipped(prepared, dof: DepthOfField, prelim) -> bool:
    """Whether the requested map decreases with the object's nearness."""
    if dof.mode == "allfocus":
        return False
    if dof.mode == "reduced":
        return prepared.focus_units.is_flipped(dof.f_number_virtual, dof.k)
    # freeform: the sign of the map's correlation with the object's own focus
    obj = prepared.focus_units.map_object
    a = np.asarray(prelim, np.float64).ravel() - float(np.mean(prelim))
    b = np.asarray(obj, np.float64).ravel() - float(np.mean(obj))
    return float(a @ b) < 0


def _halo_step(prepared, dof: DepthOfField, prelim, halo: HaloOptions, enabled: bool,
               metric: str) -> _HaloMap:
    """The halo-free map of ``prelim`` (or ``prelim`` itself when ``enabled`` is false), and
    its upsampling to the frames, planned so that the bound holds at full size."""
    if halo.order not in ("foreground", "background"):
        raise StackError(f"halo_order must be 'foreground' or 'background', got "
                         f"{halo.order!r}", parameter="halo_order")
    # "foreground" means the nearer object keeps its requested focus at a depth edge. In
    # all-in-focus maps the sensor distance grows with nearness, so that is Algorithm 1's
    # decreasing-S order (raise the map); a flipped map (reduced depth of field, k > 0)
    # runs the other way, so the same intent lowers it.
    map_order = halo.order
    if _is_flipped(prepared, dof, prelim):
        map_order = "background" if halo.order == "foreground" else "foreground"
    units, shape = prepared.focus_units, prepared.shape[1:3]
    if not (enabled and len(prepared.rank) > 1):
        return _HaloMap(prelim, FullSizeMap(prelim, shape, log=units.log), None, None, map_order)
    options = {"order": map_order, "factor": halo.factor, "metric": metric,
               "trusted": envelope.trusted_pixels(prepared.map_depth, halo.min_confidence),
               "coverage": prepared.coverage(), "shape": shape,
               "map_shape": prepared.map_shape}
    final, slope, floor = envelope.halo_free_map(prelim, units, **options)
    target = FullSizeMap(final, shape, log=units.log, slope=slope)
    for _ in range(3):
        # the upsampled map must keep the bound; the map-resolution slope guarantees it for
        # isotropic scaling, anisotropic scaling may need a smaller one
        ratio = target.prepare() if slope is not None else 0.0
        if ratio <= 1.0:
            break
        final, _, floor = envelope.halo_free_map(prelim, units, shrink=0.999 / ratio, **options)
        target = FullSizeMap(final, shape, log=units.log, slope=slope)
    else:
        raise StackError(
            f"halo correction could not keep its bound at full size (ratio {ratio:.4f}); "
            "report this stack, or use halo_correction=False"
        )
    return _HaloMap(final, target, slope, floor, map_order)


# ---- the gather ------------------------------------------------------------------------


def _seen_rows(prepared, rows):
    """``rows`` (the target, a block of rows at a time) clamped per pixel to the focus
    range of the slices that see the pixel: a slice magnified more than the reference
    misses a thin border of its view, where its warp only replicates its edge."""
    coverage = prepared.coverage()
    if coverage is None:
        return rows
    lo, hi = coverage
    sorted_positions = np.sort(np.asarray(prepared.focus_units.slice_focus, np.float64))

    def clamped(y0, y1):
        t = np.asarray(rows(y0, y1), np.float64)
        return np.clip(t, sorted_positions[lo[y0:y1]], sorted_positions[hi[y0:y1]])

    return clamped


def selection(prepared, rows, halo_floor=None) -> dict:
    """The inputs of :func:`composite.composite_sharpest`: the full target map and the
    per-pixel range of focus its candidates may come from, in the composite's position
    units, and the slices that range reads.

    A pixel whose depth rests on its own detail (``DepthResult.supported``) takes its
    candidates from within :data:`SELECTION_BLUR_PX` of blur beyond its target up to the
    nearest depth within the depth window's half-width, and a slice step beyond that range
    (:func:`_a_step_beyond`; below half a pixel a step it widens nothing). (Its target
    alone, the same half pixel either side, cost 0.37 / 0.83 dB overall / in the band on
    the independent dslr-small and 0.16 / 0.26 on phone-small, and raised highlights-small
    by 0.40 / 0.85: a background pixel beside a near edge has detail of its own, and a
    sharper candidate nearer than its depth.) Elsewhere the depth only says the pixel lies
    within the depth range around it (within the depth window's
    half-width: the window held both surfaces, or a textured neighbour won it, as at a
    near object's rim beside strong texture or a background pixel beside a sharp near
    edge), so the candidates span that range: from its nearest depth down to its farthest,
    but never farther than the halo-free map the trusted pixels impose (no focus beyond
    it lets a near object's light in), the same reach beyond either end (``spans``:
    there a highlight's glow in a defocused candidate weighs nothing). The candidates'
    measured sharpness, on a far finer window, decides among them.

    Where the slice steps blur by less than half a pixel, a supported pixel whose focus the
    halo-free map raised by :data:`HALO_TRADE_BLUR_PX` or more above its own depth also takes
    candidates down to that depth (``halo_free`` holds the range before): they show its detail
    sharper with the nearer surface's light spread over it, and each is taken only where that
    halo costs less than the detail it adds (:func:`composite.composite_sharpest`'s rule). On
    the independent phone-small that halo-free map had cost 0.6 dB within 2 px of the far side
    of its edges against no halo correction: the background's blur at a nearer focus cost more
    than the spread light. (Where the steps blur by more, the candidates already reach a step
    beyond each pixel's range, and reaching down to its own depth lost on 960x640x8 and
    320x213x4 scenes: 0.1-0.3 dB.)"""
    units, shape = prepared.focus_units, prepared.shape[1:3]
    target = full_rows(rows, shape)
    radius = max(1, int(prepared.map_depth.window) // 2)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    # work in u = sign * position, so that nearer focus is larger u
    sign = units.nearer_sign
    obj = units.map_object.astype(np.float32) * np.float32(sign)
    # a pixel's depth range comes from its neighbours' depths, but not from a lone one's
    lone = _lone_unsupported(prepared.map_depth)
    square = np.ones((3, 3), np.uint8)
    nearest_of = obj if lone is None else np.where(lone, cv2.erode(obj, square), obj)
    farthest_of = obj if lone is None else np.where(lone, cv2.dilate(obj, square), obj)
    near = np.maximum(resize_map(cv2.dilate(nearest_of, kernel), shape), sign * target)
    far = resize_map(cv2.erode(farthest_of, kernel), shape)
    own = np.asarray(sign * target, np.float32)
    if halo_floor is not None:
        floor = resize_map(np.asarray(halo_floor, np.float32) * np.float32(sign), shape)
        far = np.maximum(far, floor)
    supported = getattr(prepared.depth, "supported", None)
    lowest = np.minimum(own, far) if supported is None else np.where(
        supported, own, np.minimum(own, far))
    lower, upper = units.selection_bounds(lowest, near, SELECTION_BLUR_PX)
    dense = _steps_within_reach(units)
    halo_free = None
    if dense and supported is not None:
        # where the halo-free map raised a supported pixel's focus by a pixel of blur or more,
        # the slices at its own depth show its detail sharper, with a nearer surface's light
        # spread over it: they become candidates too, each taken only where that halo costs
        # less than the detail it adds (composite_sharpest's ``halo_free`` rule)
        mine = resize_map(obj, shape)
        raised = np.asarray(supported, bool) & (
            mine < units.selection_bounds(own, near, HALO_TRADE_BLUR_PX)[0])
        if raised.any():
            halo_free = (lower, upper)
            reach_down = units.selection_bounds(np.minimum(mine, own), near, SELECTION_BLUR_PX)[0]
            lower = np.where(raised, reach_down, lower)
    if sign < 0:
        lower, upper = -upper, -lower
        if halo_free is not None:
            halo_free = (-halo_free[1], -halo_free[0])
    widened = reached = None
    if not dense:
        reached = lower.astype(np.float32), upper.astype(np.float32)
        lower, upper = _a_step_beyond(units.slice_focus, sign * lowest, sign * near, lower,
                                      upper)
        # (where the step widened them, a defocused highlight's clipped glow in the
        # neighbour weighs nothing, as where the candidates span a depth range: ``spans``)
        widened = (lower < reached[0]) | (upper > reached[1])
    lower, upper = lower.astype(np.float32), upper.astype(np.float32)
    # the slices that see each pixel (the coverage clamp of the target)
    seen = prepared.coverage()
    positions = units.slice_focus
    if seen is not None:
        ps = np.sort(np.asarray(positions, np.float64)).astype(np.float32)
        np.minimum(upper, ps[seen[1]], out=upper)
        np.maximum(lower, ps[seen[0]], out=lower)
    slices = compositing.sharpest_candidates(positions, target, lower, upper)
    # the pixels whose candidates span the depth range around them
    spans = np.ones(shape, bool) if supported is None else ~np.asarray(supported, bool)
    if widened is not None:
        spans |= widened
    if halo_free is not None:
        halo_free = tuple(np.asarray(m, np.float32) for m in halo_free)
    return {"target": target, "lower": lower, "upper": upper, "slices": slices,
            "spans": spans, "reached": reached, "halo_free": halo_free,
            "glow_radius_px": None if reached is None else _largest_step_blur_px(units)}


def _lone_unsupported(depth) -> np.ndarray | None:
    """(h, w) bool at map resolution, or None: pixels whose depth rests on no detail of
    their own (not ``DepthResult.supported``) and that no 8-neighbour shares to within a
    slice (sorted-slice ranks). Such a depth is no evidence of a surface: a dark pixel beside
    a bright rim can peak where the rim's defocused glow reaches its window, alone among
    neighbours the fill gave the surface's depth, and through the depth window's dilation
    it would widen every neighbour's candidates to that focus."""
    supported = getattr(depth, "supported", None)
    if supported is None:
        return None
    rank = np.asarray(depth.sorted_index, np.float32)
    h, w = rank.shape
    padded = np.pad(rank, 1, mode="edge")
    shared = np.zeros((h, w), bool)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if (dy, dx) != (1, 1):
                shared |= np.abs(padded[dy:dy + h, dx:dx + w] - rank) <= np.float32(1.0)
    lone = ~shared & ~np.asarray(supported, bool)
    return lone if lone.any() else None


def _steps_within_reach(units) -> bool:
    """Whether half a pixel of blur already reaches a slice step everywhere, so that
    :func:`_a_step_beyond` would widen nothing: every step blurs by less than
    :data:`SELECTION_BLUR_PX` (each measured from the farther slice of its pair, which
    bounds it from either side; slice-index units have one measured step), with a margin
    for rounding."""
    largest = _largest_step_blur_px(units)
    return largest is None or largest < SELECTION_BLUR_PX * (1.0 - 1e-3)


def _largest_step_blur_px(units) -> float | None:
    """The largest blur growth of one slice step (px), each measured from the farther slice
    of its pair; None when it is not known."""
    step = units.blur_step_px()
    if step is None:
        return None
    aperture = getattr(units, "aperture_mm", None)
    if aperture is None:  # (slice-index units: one measured blur growth for every step)
        return float(step)
    s = np.sort(np.asarray(units.slice_focus, np.float64))
    return float(np.max(aperture * np.diff(s) / s[:-1] / units.pixel_pitch_mm))


def _a_step_beyond(slice_focus, end_a, end_b, lower, upper):
    """``(lower, upper)`` (position units) widened to reach one slice step, in the sweep's own
    spacing, beyond each pixel's depth range (between ``end_a`` and ``end_b``). Depth is
    measured on the sweep's slices, so where one step blurs by more than half a pixel
    (a sparse sweep) the pixel's focus is known to a step, and the slices either side of
    its depth must both be candidates: the measured sharpness chooses between them.
    (Reaching the median step's blur instead fell short where the steps grow, at the near
    end of a sweep in sensor distance: macro at 4 slices lost the neighbour at 22 % of its
    band pixels. Where the steps blur by less than half a pixel this widens nothing.)"""
    from focusd.pipeline.optics import fractional_rank, position_at_rank

    ps = np.sort(np.asarray(slice_focus, np.float64))
    lower, upper = np.array(lower), np.array(upper)  # (copies, in their own dtypes)
    if ps.size < 2:
        return lower, upper
    step = 1.0 + 1e-6  # (a millionth of a step more: rounding must not leave the neighbour out)
    for y0 in range(0, lower.shape[0], 256):  # (row blocks: the ranks are float64 maps)
        rows = slice(y0, y0 + 256)
        a, b = end_a[rows], end_b[rows]
        below = position_at_rank(fractional_rank(np.minimum(a, b), ps) - step, ps)
        above = position_at_rank(fractional_rank(np.maximum(a, b), ps) + step, ps)
        np.minimum(lower[rows], below.astype(np.float32), out=lower[rows])
        np.maximum(upper[rows], above.astype(np.float32), out=upper[rows])
    return lower, upper


def _selection_luminance(prepared, slices) -> dict:
    """``composite_sharpest``'s ``luminance`` and ``transforms`` when every slice of
    ``slices`` ((Z,) bool) has its bilinear luminance (:attr:`PreparedStack.
    selection_luminance`); else none (the cubic-warped slices are measured, all of them: a
    rule for some candidates only would hand the others their ringing's edge)."""
    luminance = prepared.selection_luminance
    if prepared.alignment is None or any(luminance[j] is None for j in np.flatnonzero(slices)):
        return {}
    return {"luminance": luminance, "transforms": prepared.alignment.transforms}


def _gather(prepared, interpolation: str, halo_map: _HaloMap, out_dtype: str,
            timings: dict[str, float]):
    """(image, the target's rows as read) of the gather, warping only the slices it reads;
    adds the "warp" and "composite" timings."""
    t0 = time.perf_counter()
    positions = prepared.focus_units.slice_focus
    h, w = prepared.shape[1:3]
    target_rows = _seen_rows(prepared, halo_map.target.rows)
    object_rank = prepared.object_rank_map()
    t_warp = time.perf_counter()
    chosen = needed = None
    if interpolation == "sharpest":
        chosen = selection(prepared, target_rows, halo_map.floor)
        needed = chosen["slices"]
    elif not prepared.slices_warped.all():
        # warp only the slices this composite reads (the gather touches no other slice)
        needed = compositing.target_slices(
            positions, target_rows, (h, w), object_rank_map=object_rank, mode=interpolation
        )
    frames = prepared.frames_for(needed)
    timings["warp"] = time.perf_counter() - t_warp
    # what the warps and the maps before them freed goes back to the system before the
    # image-sized output is allocated (the gather is a composite's peak of memory)
    if frames.nbytes >= TRIM_MIN_BYTES:
        return_freed_memory()
    if chosen is not None:
        image = compositing.composite_sharpest(
            frames,
            positions,
            chosen["target"],
            lower=chosen["lower"],
            upper=chosen["upper"],
            linear=prepared.color == "linear",
            out_dtype=out_dtype,
            slices=chosen["slices"],
            spans=chosen["spans"],
            reached=chosen["reached"],
            glow_radius_px=chosen["glow_radius_px"],
            halo_free=chosen["halo_free"],
            **_selection_luminance(prepared, chosen["slices"]),
        )
    else:
        image = compositing.composite_target(
            frames,
            positions,
            target_rows,
            object_rank_map=object_rank,
            mode=interpolation,
            out_dtype=out_dtype,
        )
    timings["composite"] = time.perf_counter() - t0 - timings["warp"]
    return image, target_rows


# ---- the result ------------------------------------------------------------------------


def _settings(prepared, dof: DepthOfField, focus_dpt, focus_rank, halo: HaloOptions,
              enabled: bool, metric: str, halo_map: _HaloMap, interpolation: str,
              requested_interpolation: str) -> dict[str, Any]:
    """The JSON-able settings of one composite (for metadata)."""
    h, w = prepared.shape[1:3]
    alignment = prepared.alignment
    positions = prepared.lens_positions_dpt
    blur = prepared.blur_per_step
    return {
        "pipeline_version": PIPELINE_VERSION,
        "mode": dof.mode,
        "focus_dpt": focus_dpt,
        "focus_index": None if focus_rank is None else prepared.focus_order.stack_index(
            focus_rank),
        "f_number_virtual": dof.f_number_virtual,
        "k": dof.k,
        "halo": enabled,
        "halo_order": halo.order,
        "halo_map_order": halo_map.map_order,
        "halo_factor": halo.factor,
        "halo_metric": metric,
        "halo_min_confidence": halo.min_confidence,
        "halo_slope_per_px": halo_map.slope,
        "map_size": [int(prepared.map_shape[1]), int(prepared.map_shape[0])],
        "interpolation": interpolation,
        "interpolation_requested": requested_interpolation,
        "blur_per_step_px_optics": prepared.focus_units.blur_step_px(),
        "selection_blur_px": SELECTION_BLUR_PX if interpolation == "sharpest" else None,
        "preset": prepared.preset,
        "warp_interpolation": None if alignment is None else prepared.warp_interpolation,
        "units": prepared.units,
        "focal_length_mm": prepared.focal_length_mm,
        "f_number": prepared.f_number,
        "pixel_pitch_mm": prepared.pixel_pitch_mm,
        "lens_positions_dpt": None if positions is None else [float(p) for p in positions],
        "reference_index": prepared.reference_index,
        "alignment_model": None if alignment is None else alignment.model,
        "align": prepared.align,
        "blur_per_step_px": None if blur is None else blur.px_per_step,
        "color": prepared.color,
        "size": [int(w), int(h)],
        "slices": int(len(prepared.rank)),
        "notes": list(prepared.notes),
    }


def _result(prepared, image, prelim, requested_px, target_rows, interpolation: str,
            timings: dict[str, float], settings: dict[str, Any]) -> CompositeResult:
    """The CompositeResult, its full-size maps computed when read."""
    shape = prepared.shape[1:3]
    units = prepared.focus_units
    positions = units.slice_focus

    def final_full():
        # the map the gather read: the halo-free map, clamped to the slices that see each pixel
        return full_rows(target_rows, shape)

    def achieved():
        # the selection's blur differs from the target's by at most its reach;
        # the map reports the target's (the bracketing the selection starts from)
        plan = compositing.bracket(
            positions, final_full(), object_rank_map=prepared.object_rank_map(),
            mode="interpolate" if interpolation == "sharpest" else interpolation,
        )
        return units.achieved_px(plan.effective_index(positions))

    depth = prepared.depth
    return CompositeResult(
        image=image,
        depth_map=lambda: depth.depth,
        depth_units=depth.units,
        confidence=lambda: depth.confidence,
        preliminary_map=FullSizeMap(prelim, shape, log=units.log).full,
        final_map=final_full,
        requested_defocus=lambda: resize_map(np.asarray(requested_px, np.float64), shape),
        achieved_defocus=achieved,
        alignment=prepared.alignment,
        timings=timings,
        settings=settings,
        reference_index=prepared.reference_index,
        units=prepared.units,
        blur_per_step=prepared.blur_per_step,
        depth=depth,
    )


def composite_prepared(
    prepared,
    dof: DepthOfField = ALL_IN_FOCUS,
    *,
    halo: HaloOptions | bool | None = None,
    interpolation: str = "auto",
    out_dtype: str = "float32",
) -> CompositeResult:
    """Composite a prepared stack with a depth-of-field request.

    Parameters
    ----------
    prepared : PreparedStack
    dof : DepthOfField
        All-in-focus (default), reduced or freeform; see :class:`DepthOfField`. Without
        optics a freeform ``defocus_px`` becomes slice steps through the measured blur growth
        per slice, so a plain folder takes freeform maps too.
    halo : HaloOptions, bool or None
        How the map is made halo-free; a bool or None is ``HaloOptions(enabled=halo)``
        (None: the preset decides).
    interpolation : "auto" | "interpolate" | "nearest" | "sharpest"
        Blend bracketing slices (section 3.3), take the nearest slice only, or take per
        pixel the sharpest slice (after warping) among those focused within
        :data:`SELECTION_BLUR_PX` of blur or a slice step of its target
        (:func:`composite.composite_sharpest`; all-in-focus only). "auto": "sharpest" for
        all-in-focus wherever the blur per slice step is known, within the limits
        :func:`_interpolation_for` states, else "interpolate".
    out_dtype : "float32" | "input"

    Returns
    -------
    CompositeResult
    """
    halo = HaloOptions.of(halo)
    chosen = _interpolation_for(prepared, dof.mode, interpolation)
    enabled = prepared.preset_settings["halo"] if halo.enabled is None else bool(halo.enabled)
    metric = halo.metric or prepared.preset_settings["halo_metric"]
    timings = dict(prepared.timings)
    focus_dpt, focus_rank = dof.focus_dpt, None
    if dof.mode == "reduced":
        focus_dpt, focus_rank = resolve_focus(prepared, dof)

    # Eqs. 2-3 and the halo envelope run at map resolution
    t0 = time.perf_counter()
    prelim, requested_px = preliminary_map(prepared, dof, focus_dpt, focus_rank)
    timings["defocus"] = time.perf_counter() - t0

    prepared.report("halo", 0.75)
    t0 = time.perf_counter()
    halo_map = _halo_step(prepared, dof, prelim, halo, enabled, metric)
    timings["halo"] = time.perf_counter() - t0

    prepared.report("composite", 0.85)
    image, target_rows = _gather(prepared, chosen, halo_map, out_dtype, timings)
    prepared.report("done", 1.0)
    settings = _settings(prepared, dof, focus_dpt, focus_rank, halo, enabled, metric, halo_map,
                         chosen, interpolation)
    return _result(prepared, image, prelim, requested_px, target_rows, chosen, timings,
                   settings)
