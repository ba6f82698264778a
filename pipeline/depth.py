"""Depth from focus: where along the focal sweep each pixel is sharpest.

The method is the contrast-detection step of Jacobs, Baek & Levoy (section 4), made
sub-slice and robust:

1. A focus measure per slice (:func:`focus_measure`) on luminance, computed slice by slice
   (in each slice's own geometry when alignment ``transforms`` are given, then warped) and
   smoothed [1, 2, 1] along the sweep, keeping only O(pixels) running state: for every pixel
   the best measure so far, the measures of the slices just before and just after it, the
   running sum and minimum, and the luminance of the sharpest slice (a free all-in-focus
   guide). The stack is never copied to floating point. Optionally each slice is
   area-downscaled as it is read (``scale``), and a second, fine window is summed from the
   same pointwise measure to undo the box window's fattening of sharp near edges. The
   peak is taken on measures levelled for noise (:class:`_NoiseLevelling`): in linear light
   the noise a measure reads grows with the brightness of its window, which the defocused
   glow of a bright neighbour changes from slice to slice.
2. Sub-slice interpolation: a Gaussian (parabola in log-measure) through the peak and its two
   neighbours, fitted in dioptres, so unevenly spaced sweeps are handled exactly.
3. A confidence per pixel from the peak's contrast against the rest of the sweep and its
   strength against the stack's noise floor; none where the peak is no evidence (e.g. a
   weak peak of a pixel some slices, magnified by breathing, do not see: its curve lacks
   their samples, so it does not weigh in the fill at all). On sparse sweeps a peak in a
   slice that is its neighbour blurred (a relative-blur test of each neighbouring pair of
   slices, streamed with step 1: :class:`_DefocusedPeaks`) moves to the sharp end of that
   run of slices, with the confidence its measure there gives it: a bright feature's
   defocused light in a dark pixel's window wins the measure in the slices it is blurred in.
4. Edge-aware regularisation: low-confidence (textureless) pixels take their depth from
   confident neighbours with an edge-aware filter guided by the all-in-focus luminance,
   normalised by the filtered confidence (``filter(depth * conf) / filter(conf)``); with the
   fine window, a second pass steered by the first one's depth too, so that the fill does
   not cross depth edges; then the fine window's depth wherever it is confident and differs
   from the result by more than two slices towards a surface found nearby (the box window's
   fattening of sharp near edges, and near rims seen through).
5. Colour-guided edge snapping (:func:`_edge_snap`): in the band around depth jumps each
   pixel is put on the side of the edge (near or far) whose nearby pixels look like it in
   the colours of the slice focused at the nearest depth around it (where an occluding edge
   is sharp and nothing spills over it: :func:`_near_focus_colours`; elsewhere the sharpest
   slice's colour, kept while streaming), where two colour votes agree and that side is
   within a few pixels: background pixels beside a sharp near edge, whose every focus
   window holds the edge, come out near otherwise. Near-side pixels of the band that still
   look like the far side (contested) or whose colour is within the stack's noise of it
   (indistinct, :func:`_indistinct`) are not ``supported``: no halo spreads from them.

The defaults (``measure="sml"``, a window growing with the image, ``regularize="auto"`` -> fast
global smoother) were chosen by measurement against the simulator's true depth (SML, Laplacian
energy, SML energy, Tenengrad and grey-level variance; box/guided aggregation; none, FGS,
guided and joint-bilateral fills); see ``benchmarks/bench_depth_align.py``.
"""

from __future__ import annotations

import math
import os
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields, replace
from itertools import islice

import cv2
import numpy as np

from focusd.pipeline.errors import StackError
from focusd.pipeline.optics import fractional_rank, position_at_rank
from focusd.pipeline.threads import OPENCV_SPLIT_LOCK, overlap_pays

__all__ = [
    "DepthResult",
    "FOCUS_MEASURES",
    "FillOptions",
    "MeasureOptions",
    "REGULARIZERS",
    "clipped_mask",
    "default_window",
    "encoded_luminance",
    "linear_white",
    "depth_from_focus",
    "focus_measure",
    "linear_luminance",
    "luminance",
    "sharpest_slice_composite",
]

#: Focus measures :func:`focus_measure` knows, each a local sum over ``window``.
#: ``sml``: sum-modified-Laplacian |d2/dx2| + |d2/dy2| (Nayar & Nakagawa);
#: ``sml2``: its energy form (d2/dx2)^2 + (d2/dy2)^2;
#: ``lape``: energy of the 3x3 Laplacian; ``tenengrad``: Sobel gradient energy;
#: ``gvar``: local grey-level variance.
FOCUS_MEASURES = ("sml", "sml2", "lape", "tenengrad", "gvar")

#: Regularisers for :func:`depth_from_focus`; ``"auto"`` picks the measured best (``"fgs"``).
REGULARIZERS = ("auto", "none", "fgs", "guided", "bilateral")

_MAX_FOR_DTYPE = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0,
                  np.dtype(np.float32): 1.0}

_SECOND_DIFF_X = np.array([[1.0, -2.0, 1.0]], dtype=np.float32)
_SECOND_DIFF_Y = _SECOND_DIFF_X.T.copy()
_LAPLACIAN_3X3 = np.array([[1, 4, 1], [4, -20, 4], [1, 4, 1]], dtype=np.float32) / 6.0


@dataclass(frozen=True)
class DepthResult:
    """What :func:`depth_from_focus` found. Every map is ``(H, W)`` float32.

    Attributes
    ----------
    depth:
        Regularised depth in ``units``: dioptres (1000 / distance_mm; larger is nearer), or
        the fractional slice index (as ``sorted_index``) when the stack came without lens
        positions. ``depth_dpt`` is the same map in dioptres only (None without lens
        positions).
    confidence:
        Per-pixel confidence of the *measured* depth in [0, 1]; 0 means no usable focus peak
        (textureless, single slice, identical slices; a peak outside the slice's view, within
        a clipped highlight's reach, on a pixel clipped in every slice, or on one whose own
        neighbourhood shows no detail in any slice) and the depth there was filled in.
    index:
        Fractional slice index of the focus peak, in the stack's own slice numbering. For a
        monotonic sweep (either direction) the fraction interpolates between the two slices
        the peak falls between; for a non-monotonic order it is rounded to the nearest slice.
    sorted_index:
        Fractional index of the peak in the slices sorted by ascending dioptres.
    peak_measure:
        Focus measure at the peak slice (luminance in [0, 1] units, summed over the window).
    raw_depth:
        Sub-slice depth before regularisation (in ``units``, as ``depth``).
    guide:
        sRGB-encoded luminance in [0, 1] of each pixel's sharpest slice (of its linear light,
        whichever way the frames are stored): a cheap all-in-focus image.
    slices_used:
        ``(Z,)`` bool in the stack's order: slices that are the confident focus peak of at
        least ``min_used_fraction`` of the pixels.
    order:
        ``(Z,)`` int: stack indices sorted by ascending dioptres (``positions[order]``).
    positions:
        ``(Z,)`` float64 lens positions used, in the stack's order (slice indices when unknown).
    units:
        ``"dpt"`` or ``"slice_index"``.
    measure, window, regularize:
        The settings used (``regularize`` is resolved, never ``"auto"``).
    noise_floor:
        Estimated focus-measure level of a textureless pixel (same units as ``peak_measure``).
    supported:
        ``(H, W)`` bool: pixels whose own ``SUPPORT_WINDOW`` neighbourhood shows detail above
        noise (``SUPPORT_RATIO`` times the floor at its brightness) in the slice of their
        focus peak, at least ``SUPPORT_SHARE`` of what it shows at its sharpest, not on the
        near side of a depth edge with the far side's colour in the slice focused there
        (contested, colour stacks: see ``_edge_snap``) or a colour within the noise of the
        far side beside it (indistinct: see ``_indistinct``), and no pixel clipped in any slice
        within that neighbourhood's reach (its half-width and the derivative stencil's pixel
        beyond: a clipped value is only a lower bound of its light, so the contrast beside it
        says nothing of the pixel's own focus; a blooming highlight's core, at its own focus
        (the vertex of its clipped area's valley over the sweep), is the exception).
        Elsewhere the depth was won by detail farther off (a flat surface beside a strong
        edge peaks where the edge's defocus reaches it) or filled in: it is no evidence of a
        surface there, and halo correction does not let such pixels constrain their
        neighbours.
    measured:
        ``(H, W)`` bool: pixels whose depth is their own measurement, not the fill's. False
        where the fill (step 4) outweighed the measured peak in the blend (confidence below
        half of ``keep_confident``) and left the depth more than ``_FINE_MARGIN_SLICES``
        sorted slices from that peak: such a pixel's depth is its neighbours', however sharp
        its own detail is at its peak, so halo correction does not let it constrain its
        neighbours either.
    """

    depth: np.ndarray
    confidence: np.ndarray
    index: np.ndarray
    sorted_index: np.ndarray
    peak_measure: np.ndarray
    raw_depth: np.ndarray
    guide: np.ndarray
    slices_used: np.ndarray
    order: np.ndarray
    positions: np.ndarray
    units: str
    measure: str
    window: int
    regularize: str
    noise_floor: float
    extra: dict = field(default_factory=dict)
    supported: np.ndarray | None = None
    measured: np.ndarray | None = None

    @property
    def depth_dpt(self) -> np.ndarray | None:
        """``depth`` in dioptres, or None when it is in slice-index units (no lens
        positions)."""
        return self.depth if self.units == "dpt" else None


def default_window(height: int, width: int, max_blur_px: float | None = None) -> int:
    """The focus-measure window :func:`depth_from_focus` uses by default, in pixels (odd).

    About 1/38 of the longer side, at least 9; with ``max_blur_px`` (the largest blur radius
    the sweep produces, in pixels of this image), at least ``2 ceil(max_blur_px) + 1`` up to
    half the shorter side. A
    defocused edge is a ramp with kinks at the blur radius R on either side, and a contrast
    measure responds to the kinks: a flat pixel at distance d < R from a strong edge would
    otherwise peak in the slice where R = d, the most defocused one, not where its surface
    is in focus. A window reaching R holds the edge itself, whose in-focus measure exceeds
    its kinks' (they fall as 1/R), so the in-focus slice wins.
    """
    window = max(9, int(round(max(height, width) / 38.0)) | 1)
    if max_blur_px is not None and math.isfinite(max_blur_px) and max_blur_px > 0:
        # never beyond half the shorter side: a window that size no longer measures a place
        # (a sweep that blurs that much cannot give depth from contrast anyway)
        cap = max(window, (min(height, width) // 2) | 1)
        window = max(window, min(2 * int(math.ceil(max_blur_px)) + 1, cap))
    return window


def luminance(frame: np.ndarray) -> np.ndarray:
    """Luminance of one frame as float32 in [0, 1] (BT.601 weights on the first 3 channels).

    ``frame`` is ``(H, W)`` or ``(H, W, C)`` with C in 1..4, dtype uint8, uint16 or float32.
    """
    frame = np.asarray(frame)
    scale = _MAX_FOR_DTYPE.get(frame.dtype)
    if scale is None:
        raise StackError(f"frame dtype {frame.dtype} unsupported: use uint8, uint16 or float32")
    if frame.ndim == 3:
        if frame.shape[2] >= 3:
            gray = cv2.cvtColor(np.ascontiguousarray(frame[..., :3]), cv2.COLOR_RGB2GRAY)
        else:
            gray = frame[..., 0]
    elif frame.ndim == 2:
        gray = frame
    else:
        raise StackError(f"frame must be (H, W) or (H, W, C), got shape {frame.shape}")
    out = gray.astype(np.float32)
    if scale != 1.0:
        out *= np.float32(1.0 / scale)
    return out


def clipped_mask(frame: np.ndarray) -> np.ndarray | None:
    """(H, W) bool: pixels with a channel at the top of the integer range (within 0.5 %, as
    sensors and encoders leave clipped highlights), or None when there are none. Float frames
    are linear light; they clip (within the same 0.5 % of the encoded scale) when their
    maximum is 1.0, and an HDR frame, whose values exceed 1.0, is not clipped. A clipped value says only "at least this bright", so its contrast is a lower
    bound of the true one; where a highlight holds much more light than that, its defocused
    images out-contrast it (see ``_highlight_reach``)."""
    frame = np.asarray(frame)
    if frame.dtype == np.float32:
        top = float(frame.max(initial=0.0))
        if top != 1.0:
            return None
        # the same margin as for integer frames, on the encoded scale
        from focusd.pipeline.io import srgb_to_linear

        level = float(srgb_to_linear(np.float32(0.995)))
    else:
        level = _MAX_FOR_DTYPE.get(frame.dtype)
        if level is None:
            return None
        level = math.floor(level * 0.995)
    channels = frame if frame.ndim == 2 else frame[..., : min(3, frame.shape[2])]
    h, w = channels.shape[:2]
    samples = np.ascontiguousarray(channels).reshape(h, -1)
    if float(samples.max()) < level:
        return None  # the common case, at the cost of one reduction
    # a highlight's few rows are all the mask needs to look at
    rows = np.flatnonzero(samples.max(axis=1) >= level)
    mask = np.zeros((h, w), bool)
    # (a run of rows is a view; scattered rows are gathered)
    span = slice(int(rows[0]), int(rows[-1]) + 1) if rows[-1] - rows[0] + 1 == rows.size \
        else rows
    if channels.ndim == 3:
        # compare first, on the interleaved samples, then OR the channels' bytes: half the
        # memory traffic of splitting and maximising 16-bit planes
        c = channels.shape[2]
        hit = cv2.compare(np.ascontiguousarray(samples[span]), level, cv2.CMP_GE)
        planes = cv2.split(hit.reshape(-1, w, c))
        seen = planes[0]
        for plane in planes[1:]:
            seen = cv2.max(seen, plane)
        mask[span] = seen > 0
    else:
        mask[span] = samples[span] >= level
    return mask


_SRGB_DECODE: dict = {}


def _decode_table(dtype) -> np.ndarray:
    """sRGB decoding lookup table for every code of an integer dtype, float32 linear 0..1."""
    table = _SRGB_DECODE.get(np.dtype(dtype))
    if table is None:
        from focusd.pipeline.io import srgb_to_linear

        top = _MAX_FOR_DTYPE[np.dtype(dtype)]
        table = srgb_to_linear(np.arange(int(top) + 1, dtype=np.float64) / top).astype(np.float32)
        _SRGB_DECODE[np.dtype(dtype)] = table
    return table


def linear_luminance(frame: np.ndarray) -> np.ndarray:
    """Luminance in linear light, float32 0..1, of an sRGB-encoded frame (uint8 or uint16;
    float32 frames are taken as sRGB-encoded 0..1 here, use :func:`luminance` for linear
    ones): each channel decoded, then BT.601-weighted.

    Defocus is a linear blur of linear light, so there it can only lower a local contrast
    energy summed over the blur's reach. Encoding compresses bright values and stretches dark
    ones: the dim disc a defocused bright point spreads over a dark surface gains contrast
    from it, and can out-measure the small in-focus point.
    """
    frame = np.asarray(frame)
    if frame.dtype == np.uint8:
        # OpenCV's table lookup keeps the table's float32 depth (4x numpy's gather)
        decoded = cv2.LUT(np.ascontiguousarray(frame), _decode_table(np.uint8).reshape(1, 256))
    elif frame.dtype == np.uint16:
        decoded = np.take(_decode_table(np.uint16), frame)
    elif frame.dtype == np.float32:
        from focusd.pipeline.io import srgb_to_linear

        decoded = srgb_to_linear(frame)
    else:
        raise StackError(f"frame dtype {frame.dtype} unsupported: use uint8, uint16 or float32")
    return luminance(decoded)


_ENCODE_STEPS = 1 << 16
_SRGB_ENCODE: list = []


def encoded_luminance(frame: np.ndarray, *, linear: bool, white: float = 1.0,
                      codes: bool = False) -> np.ndarray:
    """sRGB-encoded luminance of a frame's linear light, float32 0..1: the same for an sRGB
    frame (``linear=False``, uint8/uint16) and for its linear decode (``linear=True``,
    float32), so a measure on it does not depend on how a stack was stored. Linear frames
    are encoded relative to ``white`` (:func:`linear_white`). Encoding is a 16-bit lookup of
    the linear luminance (1/65535 steps, below any frame's precision). With ``codes`` the
    result is uint16, the encoded value times 65535 rounded (the same lookup, in one pass)."""
    if linear:
        light = luminance(frame)
        return _encode(light / np.float32(white) if white != 1.0 else light, codes=codes)
    return _encode(linear_luminance(frame), codes=codes)


def linear_white(frames) -> float:
    """The white of a linear float stack for its encoded guides: 1.0, or the stack's
    maximum when that exceeds it (scene-referred HDR keeps its scale: twice the light gives
    the same guides)."""
    return max(1.0, float(np.max(frames)))


def _guide_of(light: np.ndarray, white: float) -> np.ndarray:
    """The guide image: the sharpest slice's linear luminance, sRGB-encoded (relative to a
    linear stack's ``white``), the same however the frames are stored."""
    return _encode(light / np.float32(white) if white != 1.0 else light)


def _encode(light: np.ndarray, *, codes: bool = False) -> np.ndarray:
    """sRGB encoding of linear values 0..1 (float32), by a 16-bit lookup; with ``codes``
    the encoded values times 65535, rounded, as uint16."""
    if not _SRGB_ENCODE:
        from focusd.pipeline.io import linear_to_srgb

        table = linear_to_srgb(np.arange(_ENCODE_STEPS) / (_ENCODE_STEPS - 1.0))
        code_table = np.rint(np.clip(table, 0.0, 1.0) * np.float32(_ENCODE_STEPS - 1))
        _SRGB_ENCODE.extend([table, code_table.astype(np.uint16)])
    lookup = _SRGB_ENCODE[1 if codes else 0]
    values = np.asarray(light, np.float32)
    top = _ENCODE_STEPS - 1
    if values.size < 8:  # (OpenCV would read an array of one or four values as a scalar)
        return lookup[np.clip(np.rint(values * top), 0, top).astype(np.int32)]
    # one OpenCV pass: scaled, rounded half to even (as np.rint) and saturated to 0..65535,
    # as one row so that any shape and number of channels is taken alike
    index = cv2.multiply(np.ascontiguousarray(values).reshape(1, -1), (float(top),),
                         dtype=cv2.CV_16U)
    return np.take(lookup, index.reshape(values.shape))  # (a third faster than lookup[index])


def focus_measure(gray: np.ndarray, *, measure: str = "sml", window: int = 9) -> np.ndarray:
    """Local focus measure of a luminance image: large where the image is sharp.

    Parameters
    ----------
    gray : (H, W) array
        Luminance, any real dtype; float32 in [0, 1] (see :func:`luminance`) makes values
        comparable across bit depths.
    measure : str
        One of :data:`FOCUS_MEASURES`.
    window : int
        Odd side length in pixels of the box over which the pointwise measure is averaged.

    Returns
    -------
    (H, W) float32, non-negative, in (intensity units)^1 for ``sml`` and ^2 otherwise.
    """
    gray = np.asarray(gray)
    if gray.ndim != 2:
        raise StackError(f"gray must be a 2-D luminance image, got shape {gray.shape}")
    if measure not in FOCUS_MEASURES:
        raise StackError(f"measure={measure!r} unknown: choose one of {FOCUS_MEASURES}")
    if not isinstance(window, int | np.integer) or window < 1 or window % 2 == 0:
        raise StackError(f"window={window!r} must be a positive odd integer (pixels)")
    if gray.dtype != np.float32:
        gray = gray.astype(np.float32)
    border = cv2.BORDER_REFLECT_101
    if measure in ("sml", "sml2"):
        dxx = cv2.filter2D(gray, cv2.CV_32F, _SECOND_DIFF_X, borderType=border)
        dyy = cv2.filter2D(gray, cv2.CV_32F, _SECOND_DIFF_Y, borderType=border)
        if measure == "sml":
            np.abs(dxx, out=dxx)
            np.abs(dyy, out=dyy)
        else:
            np.multiply(dxx, dxx, out=dxx)
            np.multiply(dyy, dyy, out=dyy)
        pointwise = cv2.add(dxx, dyy)
    elif measure == "lape":
        lap = cv2.filter2D(gray, cv2.CV_32F, _LAPLACIAN_3X3, borderType=border)
        pointwise = cv2.multiply(lap, lap)
    elif measure == "tenengrad":
        gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3, borderType=border)
        gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3, borderType=border)
        pointwise = cv2.add(cv2.multiply(gx, gx), cv2.multiply(gy, gy))
    else:  # gvar: E[I^2] - E[I]^2 over the window
        mean = cv2.boxFilter(gray, cv2.CV_32F, (window, window), borderType=border)
        mean_sq = cv2.boxFilter(cv2.multiply(gray, gray), cv2.CV_32F, (window, window),
                                borderType=border)
        var = cv2.subtract(mean_sq, cv2.multiply(mean, mean))
        return np.maximum(var, 0.0, out=var)
    # at the frame's edge the 3x3 stencil reaches past it: padding mirrors (or repeats) the
    # image there, which kinks any gradient into a second difference the scene does not have
    pointwise[[0, -1], :] = 0.0
    pointwise[:, [0, -1]] = 0.0
    if window == 1:
        return pointwise
    return cv2.boxFilter(pointwise, cv2.CV_32F, (window, window), borderType=border)


def _check_positions(lens_positions_dpt, z: int) -> tuple[np.ndarray, str]:
    if lens_positions_dpt is None:
        return np.arange(z, dtype=np.float64), "slice_index"
    positions = np.asarray(lens_positions_dpt, dtype=np.float64).reshape(-1)
    if positions.shape[0] != z:
        raise StackError(
            f"lens_positions_dpt has {positions.shape[0]} values for a stack of {z} slices: "
            "give one lens position (dioptres) per slice")
    if not np.all(np.isfinite(positions)):
        bad = np.flatnonzero(~np.isfinite(positions)).tolist()
        raise StackError(f"lens_positions_dpt has non-finite values at slices {bad}: "
                         "every slice needs a finite lens position in dioptres")
    if z > 1:
        ordered = np.sort(positions)
        dup = np.flatnonzero(np.diff(ordered) <= 1e-9 * max(1.0, float(np.abs(ordered).max())))
        if dup.size:
            raise StackError(
                f"lens_positions_dpt has duplicate positions ({ordered[dup].tolist()} dpt): "
                "drop the repeated slices or fix their lens positions")
    return positions, "dpt"


def _frames_of(stack) -> np.ndarray:
    frames = getattr(stack, "frames", stack)
    frames = np.asarray(frames)
    if frames.ndim not in (3, 4):
        raise StackError(f"stack must be (Z, H, W) or (Z, H, W, C), got shape {frames.shape}")
    if frames.shape[0] < 1:
        raise StackError("stack has no slices")
    if frames.dtype not in _MAX_FOR_DTYPE:
        raise StackError(f"stack dtype {frames.dtype} unsupported: use uint8, uint16 or float32")
    return frames


class _PeakState:
    """O(pixels) running state of one focus measure along the sweep: the best measure and
    its sorted index, the measures of the slices just before and after the peak, the sum and
    the minimum."""

    def __init__(self, h: int, w: int):
        self.best = np.full((h, w), -np.inf, dtype=np.float32)
        self.best_prev = np.zeros((h, w), dtype=np.float32)
        self.best_next = np.zeros((h, w), dtype=np.float32)
        self.best_idx = np.zeros((h, w), dtype=np.uint16)
        self.total = np.zeros((h, w), dtype=np.float32)
        self.lowest = np.full((h, w), np.inf, dtype=np.float32)
        self._index_k = np.empty((h, w), dtype=np.uint16)
        self._prev = None
        self._peak_was_prev = None

    def update(self, k: int, fm: np.ndarray) -> np.ndarray:
        """Take slice ``k``'s measure; returns the mask of pixels whose peak it became."""
        # OpenCV's masked copies are ~20x faster than np.copyto(where=) on scattered masks.
        if self._peak_was_prev is not None:
            cv2.copyTo(fm, self._peak_was_prev, self.best_next)
        better = cv2.compare(fm, self.best, cv2.CMP_GT)
        cv2.copyTo(self._prev if self._prev is not None else fm, better, self.best_prev)
        cv2.copyTo(fm, better, self.best)
        self._index_k.fill(k)
        cv2.copyTo(self._index_k, better, self.best_idx)
        cv2.add(self.total, fm, dst=self.total)
        cv2.min(self.lowest, fm, dst=self.lowest)
        self._prev = fm
        self._peak_was_prev = better
        return better

    def result(self) -> dict:
        return {"best": self.best, "best_prev": self.best_prev, "best_next": self.best_next,
                "best_idx": self.best_idx, "total": self.total, "lowest": self.lowest}


@dataclass(frozen=True)
class _NoiseLevelling:
    """The noise part of a focus measure, by the brightness of the slice it was taken in, to
    be levelled before slices are compared at a pixel.

    The measures are taken in linear light, but an sRGB-encoded stack's noise is about even in
    its encoded values (a camera's processed output): one encoded step is
    ``slope(b) = 1 / encode'(b)`` of linear light at level ``b``, so a window's noise adds
    ``scale * mean(slope(b) ** power)`` over its pixels to the measure (``power`` 1 for SML,
    which grows with contrast, 2 for the energy measures). A linear (float) stack is not
    levelled: its noise is the sensor's, which this model does not describe (shot noise
    grows as the square root of the light, and with the exposure).

    The brightness of a pixel's window changes along the sweep: a bright neighbour's
    defocused glow spreads over a dark pixel in the slices focused away from it.
    On weak detail (noise, a smooth surface) that extra noise out-measures the pixel's own
    focus, and the peak goes to the slice where the pixel is brightest. Levelled,
    ``measure - (noise - noise of the sweep's first slice)`` (never below 0), every slice is
    compared at the same noise; where the brightness does not change the measure is as it
    was, and where detail stands clear of the noise the levelling (at most the noise) does
    not move the peak."""

    scale: float
    power: float
    window: int

    def noise(self, light: np.ndarray) -> np.ndarray:
        """(H, W) float32: the noise part of the measure of a slice whose linear luminance
        (float32, 0..1) is ``light``."""
        table = _noise_slopes(self.power)
        top = _ENCODE_STEPS - 1
        values = np.ascontiguousarray(light, np.float32)
        if values.size < 8:  # (OpenCV would read an array of one or four values as a scalar)
            index = np.clip(np.rint(values * top), 0, top).astype(np.int32)
        else:  # rounded and saturated to 0..65535 in one pass
            index = cv2.multiply(values.reshape(1, -1), (float(top),),
                                 dtype=cv2.CV_16U).reshape(values.shape)
        slopes = np.take(table, index)
        return cv2.boxFilter(slopes, cv2.CV_32F, (self.window, self.window), dst=slopes,
                             normalize=True, borderType=cv2.BORDER_REFLECT_101) \
            * np.float32(self.scale)

    @staticmethod
    def levelled(fm: np.ndarray, noise: np.ndarray, first_noise: np.ndarray) -> np.ndarray:
        """``fm - (noise - first_noise)``, never below 0 (a new array)."""
        out = cv2.subtract(fm, cv2.subtract(noise, first_noise))
        return cv2.max(out, 0.0, dst=out)


_NOISE_SLOPES: dict = {}


def _noise_slopes(power: float) -> np.ndarray:
    """``slope(b) ** power`` of :class:`_NoiseLevelling` at every linear level ``b`` in
    1/65535 steps (float32): the linear light of one encoded sRGB step, ``1 / encode'(b)``
    (``1 / 12.92`` on the linear segment)."""
    table = _NOISE_SLOPES.get(power)
    if table is None:
        b = np.arange(_ENCODE_STEPS, dtype=np.float64) / (_ENCODE_STEPS - 1)
        slope = np.where(b <= 0.0031308, 1.0 / 12.92,
                         2.4 / 1.055 * np.power(np.maximum(b, 0.0031308), 1.0 - 1.0 / 2.4))
        table = _NOISE_SLOPES[power] = (slope ** power).astype(np.float32)
    return table


def _levels_noise(plan: _Plan) -> bool:
    """Whether the scan levels its main measure for noise (:func:`_noise_levelling`)."""
    return plan.color == "srgb" and plan.z >= 3 and plan.measure.aggregate == "box"


def _noise_levelling(plan: _Plan, ends: dict | None = None) -> _NoiseLevelling | None:
    """The levelling of the main measure (box windows, 3 slices or more), its scale read off
    the first and last slices of the sweep: their lesser measure, where one of them is
    focused far from the pixel, is mostly noise, and the median over pixels of its ratio to
    ``mean(slope ** power)`` is the noise per unit. ``ends`` holds those two slices'
    :func:`_slice_measures` (stack index -> measures, in the sweep's order; measured here
    when None), which the scan then warps and smooths along the sweep as it does every
    slice's. None for linear stacks, with guided aggregation, or without a usable
    estimate."""
    m = plan.measure
    if not _levels_noise(plan):
        return None
    if ends is None:
        ends = {int(src): _slice_measures(plan.frames[src], m.measure, m.window, size=plan.size)
                for src in plan.order[[0, -1]]}
    power = 1.0 if m.measure == "sml" else 2.0
    unit = _NoiseLevelling(1.0, power, int(m.window))
    (fm0, n0), (fm1, n1) = [(fms[0], unit.noise(light)) for _, light, _, fms in ends.values()]
    first_lower = fm0 <= fm1
    lowest = np.where(first_lower, fm0, fm1)
    unit_noise = np.where(first_lower, n0, n1)
    step = max(1, lowest.size // 50_000)
    ratio = (lowest.reshape(-1)[::step] / np.maximum(unit_noise.reshape(-1)[::step], 1e-12))
    scale = float(np.median(ratio))
    if not (math.isfinite(scale) and scale > 0.0):
        return None
    return _NoiseLevelling(scale, power, int(m.window))


def _scan(measures, h: int, w: int, levelling: _NoiseLevelling | None = None,
          defocus: _DefocusedPeaks | None = None) -> dict:
    """Stream the focus measures (items ``(k, fm, gray, fm_fine or None, colour or None,
    support measure)``), keeping O(pixels) state per measure (:class:`_PeakState`), the
    luminance of the sharpest slice, when colour is given its colour (a colour all-in-focus
    guide), and the support measure at the peak slice and its least value over the sweep.
    With ``levelling`` the main measure is levelled for noise (:class:`_NoiseLevelling`)
    before it is compared; with ``defocus`` the peaks in a defocused view of a neighbouring
    slice are found (``"defocused"``: :class:`_DefocusedPeaks`)."""
    main = _PeakState(h, w)
    first_noise = None
    fine = None
    guide = np.zeros((h, w), dtype=np.float32)
    support = np.zeros((h, w), dtype=np.float32)
    support_lowest = np.full((h, w), np.inf, dtype=np.float32)
    support_best = np.zeros((h, w), dtype=np.float32)
    colour_guide = None
    for k, fm, gray, fm_fine, colour, fm_support in measures:
        if levelling is not None:
            noise = levelling.noise(gray)
            first_noise = noise if first_noise is None else first_noise
            fm = levelling.levelled(fm, noise, first_noise)
        better = main.update(k, fm)
        if defocus is not None:
            defocus.update(gray, fm, better)
        cv2.copyTo(gray, better, guide)
        cv2.copyTo(fm_support, better, support)
        cv2.min(support_lowest, fm_support, dst=support_lowest)
        cv2.max(support_best, fm_support, dst=support_best)
        if colour is not None:
            if colour_guide is None:
                colour_guide = np.zeros((h, w, 3), dtype=colour.dtype)
            cv2.copyTo(colour, better, colour_guide)
        if fm_fine is not None:
            if fine is None:
                fine = _PeakState(h, w)
            fine.update(k, fm_fine)
    out = {**main.result(), "guide": guide, "colour_guide": colour_guide,
           "support": support, "support_lowest": support_lowest, "support_best": support_best}
    if fine is not None:
        out["fine"] = fine.result()
    if defocus is not None:
        out["defocused"] = (defocus.moved > 0, defocus.target, defocus.target_measure)
    return out


#: A slice whose step to its neighbour blurs by less than this (px) is the same picture as
#: the neighbour within resampling and noise: :class:`_DefocusedPeaks` tells nothing there.
_DEFOCUS_MIN_STEP_PX = 0.5
#: :class:`_DefocusedPeaks`: one slice is a defocused view of its neighbour where it is
#: explained as the neighbour blurred at least this many times better than the converse.
_DEFOCUS_RATIO = 2.0


class _DefocusedPeaks:
    """The pixels whose focus peak lies in a defocused view of a neighbouring slice (sorted
    order), streamed with the scan: such a peak is no evidence of focus there, and the
    sharper view is where it moves (``moved``, ``target``: a sorted rank, and
    ``target_measure``: the main measure there).

    Defocus is a linear blur of linear light. Where slice ``b`` is slice ``a`` blurred
    further (``L_b = H L_a``, a blur ``H`` between the two), a blur ``G`` of ``a`` explains
    ``b`` better than the same blur of ``b`` explains ``a``: at every frequency
    ``|H - G| <= |1 - G H|`` for transfer functions between 0 and 1, so the window sums
    ``box(|L_b - G L_a|^2) <= box(|L_a - G L_b|^2)``. A window measure can still peak in
    ``b``: a bright feature's defocused light spreads into a dark pixel's window in ``b``
    (a star's ring, a bright rim's ramp) where ``a`` shows the feature compact and outside
    it; its contrast wins the measure, and the pixel's depth goes to a slice it is blurred
    in. Such a peak (``b`` explained :data:`_DEFOCUS_RATIO` times better as ``a`` blurred
    than the converse) moves to ``a``, and on along the run of slices each of which is the
    one before it blurred (the run's sharp end is the view the others blur), with the
    confidence the measure there gives it (:func:`_peak_depth`): little where the spread
    light alone made the peak, nearly as much where the surface lies between two slices and
    the measure favoured the wrong one (a texture magnified by breathing measures higher).
    (No confidence at all instead: the simulator's macro scene at 4 slices lost 1 dB in the
    band, its astronaut's peaks being a step off, not false. One step only: a peak two
    steps off kept a blurred view, a line of false depth beside phone-small's helmet rim at
    4 slices.) Where the two slices differ by noise only, or hold different things
    (occlusion, a surface in focus in each), neither explains the other and the peak
    stands. ``G`` is a Gaussian of half the largest blur one slice step adds in the sweep
    (a pillbox of radius r has the deviation r / 2)."""

    def __init__(self, h: int, w: int, *, sigma_px: float, window: int):
        self.sigma = float(sigma_px)
        self.box = (int(window), int(window))
        # per pixel: whether its peak moves (0 / 255), the sorted rank it moves to and the
        # main measure there; and the start of the run of slices, ending at the current one,
        # each of which is the one before it blurred (its rank and measure)
        # (ranks as uint16, as the scan's peak index: a macro rail may take hundreds)
        self.moved = np.zeros((h, w), np.uint8)
        self.target = np.zeros((h, w), np.uint16)
        self.target_measure = np.zeros((h, w), np.float32)
        self._run_start = np.zeros((h, w), np.uint16)
        self._run_measure = np.zeros((h, w), np.float32)
        self._rank = np.zeros((h, w), np.uint16)  # (this slice's rank, for masked copies)
        self._all = np.full((h, w), 255, np.uint8)
        self._none = np.zeros((h, w), np.uint8)
        self._k = -1
        self._previous = None  # (light, light blurred)

    def update(self, light: np.ndarray, measure: np.ndarray, better: np.ndarray) -> None:
        """Take the next slice in sorted order: its linear luminance in the reference
        geometry, its main measure as the scan compares it, and the pixels whose peak it
        became (OpenCV's 0 / 255 mask, :meth:`_PeakState.update`)."""
        self._k += 1
        self._rank.fill(self._k)
        blurred = cv2.GaussianBlur(light, (0, 0), self.sigma, borderType=cv2.BORDER_REFLECT_101)
        if self._previous is None:
            back = self._none
        else:
            before, before_blurred = self._previous
            # this slice as the previous one blurred, and the converse
            this_as_blur = self._residual(light, before_blurred)
            before_as_blur = self._residual(before, blurred)
            ratio = float(_DEFOCUS_RATIO)
            back = cv2.compare(cv2.multiply(this_as_blur, ratio), before_as_blur, cv2.CMP_LT)
            ahead = cv2.compare(cv2.multiply(before_as_blur, ratio), this_as_blur, cv2.CMP_LT)
            # a peak (or where it moved) on the previous slice, which is this one blurred,
            # moves on to this one; a peak moved back from there is in a valley, and stays
            stays = cv2.bitwise_and(ahead, cv2.bitwise_not(better))
            stays = cv2.bitwise_and(stays, cv2.compare(self.target, self._k - 1, cv2.CMP_EQ))
            self._moves(stays, self._rank, measure)
        # a peak that became this slice's, which is the one before it blurred, moves back to
        # the start of that run; one that did not stands (so far)
        became_back = cv2.bitwise_and(better, back)
        stands = cv2.bitwise_and(better, cv2.bitwise_not(back))
        self._moves(became_back, self._run_start, self._run_measure)
        cv2.copyTo(self._rank, stands, self.target)
        cv2.copyTo(measure, stands, self.target_measure)
        cv2.copyTo(self._none, stands, self.moved)
        # the run restarts here unless this slice is the one before it blurred
        restart = cv2.bitwise_not(back)
        cv2.copyTo(self._rank, restart, self._run_start)
        cv2.copyTo(measure, restart, self._run_measure)
        self._previous = (light, blurred)

    def _moves(self, mask, rank, measure) -> None:
        cv2.copyTo(rank, mask, self.target)
        cv2.copyTo(measure, mask, self.target_measure)
        cv2.copyTo(self._all, mask, self.moved)

    def _residual(self, image: np.ndarray, model: np.ndarray) -> np.ndarray:
        diff = cv2.subtract(image, model)
        cv2.multiply(diff, diff, dst=diff)
        return cv2.boxFilter(diff, cv2.CV_32F, self.box, borderType=cv2.BORDER_REFLECT_101)


def _defocused_peaks(plan: _Plan) -> _DefocusedPeaks | None:
    """The scan's :class:`_DefocusedPeaks` for a sweep whose slice step blurs by
    :data:`_DEFOCUS_MIN_STEP_PX` or more (the mean step of ``max_blur_px``, the sweep's
    blur range); None without the optics or below that."""
    m, z = plan.max_blur_px, plan.z
    # (maps of under 8 pixels hold no window to test, and OpenCV would read an array of one
    # or four values as a scalar)
    if m is None or z < 2 or m / (z - 1) < _DEFOCUS_MIN_STEP_PX or plan.h * plan.w < 8:
        return None
    step = m / (z - 1)
    # the largest blur one step adds (radius, px): the step nearest the lens seen by an
    # object at the far end, whose blur grows from m - step to m (Gaussian widths add in
    # quadrature)
    added = math.sqrt(max(m * m - (m - step) ** 2, 0.0))
    # (a blur reaching past an eighth of the frame no longer models a defocus within it: at
    # the optics' extremes, f/1 on 1 um pixels, it would be thousands of pixels wide)
    sigma = min(max(0.5, added / 2.0), max(0.5, min(plan.h, plan.w) / 8.0))
    return _DefocusedPeaks(plan.h, plan.w, sigma_px=sigma, window=int(plan.measure.window))


#: Share of the picture (its flattest part) over which :func:`_colour_noise` measures.
_NOISE_FLAT_SHARE = 0.3


def _colour_noise(before: np.ndarray, middle: np.ndarray, after: np.ndarray) -> np.ndarray:
    """Per-channel noise (standard deviation, in the colours' own levels, float64 (C,)) of
    one slice, from the colours (uint8 (H, W, C)) of three consecutive slices of the sweep,
    unwarped (a warp's interpolation averages the noise down by an amount that varies with
    its sub-pixel phase).

    ``middle - (before + after) / 2`` holds the three slices' noise (1.5 times one slice's
    variance) and what focus changes in them beyond a steady trend; that change is where the
    picture has structure, so only its flattest ``_NOISE_FLAT_SHARE`` counts (by the
    gradient of the lightly smoothed middle slice, widest over 5x5), and what remains of it
    is clipped at three robust deviations (at least one level: 8-bit values are whole
    levels). The clipped mean absolute value of a normal variable is its deviation times
    sqrt(2 / pi). The sparser the sweep, the more focus changes from slice to slice, and the
    higher the estimate: it errs towards calling a colour difference noise."""
    sub = (slice(None, None, 2), slice(None, None, 2))
    a, b, c = (np.asarray(x[sub], np.float32) for x in (before, middle, after))
    d = b - 0.5 * (a + c)
    smooth = cv2.GaussianBlur(b, (0, 0), 1.5)
    grey = smooth if smooth.ndim == 2 else smooth.mean(axis=2, dtype=np.float32)
    slope = cv2.magnitude(cv2.Sobel(grey, cv2.CV_32F, 1, 0), cv2.Sobel(grey, cv2.CV_32F, 0, 1))
    slope = cv2.dilate(slope, np.ones((5, 5), np.uint8))
    flat = slope <= np.percentile(slope, 100.0 * _NOISE_FLAT_SHARE)
    x = np.abs(d[flat]).reshape(-1, 1 if d.ndim == 2 else d.shape[2])
    kept = x <= 3.0 * np.maximum(1.4826 * np.median(x, axis=0), 1.0)
    mean_abs = (x * kept).sum(axis=0, dtype=np.float64) / np.maximum(kept.sum(axis=0), 1)
    return mean_abs * math.sqrt(math.pi / 2.0) / math.sqrt(1.5)


def _stack_colour_noise(plan) -> np.ndarray | None:
    """:func:`_colour_noise` of the three slices in the middle of the sweep (sorted), as the
    scan sees their colours (:func:`_colour_of`, at the measures' resolution) but unwarped,
    over the central half of the frame in each direction (a quarter of the work of the whole
    frame); None for a grey stack or fewer than three slices."""
    if plan.z < 3:
        return None
    first = max(0, plan.z // 2 - 1)
    box = (plan.h // 4, plan.h - plan.h // 4, plan.w // 4, plan.w - plan.w // 4)
    colours = [_own_colour_box(plan, int(src), box) for src in plan.order[first : first + 3]]
    return None if colours[0] is None else _colour_noise(*colours)


def _colour_of(frame: np.ndarray, white: float = 1.0):
    """The first three channels of a frame as sRGB-encoded uint8 (uint16 scaled, linear
    float32 encoded relative to ``white``), or None for grey frames."""
    if frame.ndim != 3 or frame.shape[2] < 3:
        return None
    rgb = np.ascontiguousarray(frame[..., :3])
    if rgb.dtype == np.uint16:
        return cv2.convertScaleAbs(rgb, alpha=1.0 / 257.0)
    if rgb.dtype == np.float32:
        return cv2.convertScaleAbs(_encode(rgb / np.float32(white) if white != 1.0 else rgb),
                                   alpha=255.0)
    return rgb


def _joint8(image: np.ndarray) -> np.ndarray:
    """A guide image as uint8: encoded [0, 1] luminance, or uint8 colour as it is."""
    if image.dtype == np.uint8:
        return image
    return cv2.convertScaleAbs(image, alpha=255.0)


#: Slices whose focus measures are computed ahead of the one being scanned, and the threads
#: computing them when the slices are downscaled first (a 12 MP slice's clipped mask and
#: downscale take one core for ~0.1 s).
_PREFETCH = 2
_DOWNSCALED_THREADS = 2


def _slice_measures(frame, measure, window, *, guided=False, size=None, fine_window=None,
                    colour=False, linear=False, white=1.0):
    """One slice's part of :func:`_sorted_measures`, in its own geometry: (its clipped mask
    (:func:`clipped_mask`, or None), its linear luminance (float32), its colour
    (:func:`_colour_of`, with ``colour``) and its focus measures (the main window's, 3 px
    with ``guided`` (its pointwise measure is aggregated later), the fine window's or None,
    the support window's)), downscaled first to ``size``."""
    border = cv2.BORDER_REFLECT_101
    clipped = clipped_mask(frame)
    if size is not None:
        frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
        if clipped is not None:
            # a downscaled pixel that holds any clipped pixel is clipped
            clipped = cv2.resize(clipped.view(np.uint8), size,
                                 interpolation=cv2.INTER_AREA) > 0
    light = luminance(frame) if linear else linear_luminance(frame)
    rgb = _colour_of(frame, white) if colour else None
    windows = (3 if guided else window, fine_window, SUPPORT_WINDOW)
    if measure != "gvar":
        # one pointwise measure, up to three box sums: the window, the fine window, and
        # the support window (the pixel's own neighbourhood)
        pointwise = focus_measure(light, measure=measure, window=1)
        fms = [cv2.boxFilter(pointwise, cv2.CV_32F, (win, win), borderType=border)
               if win else None for win in windows]
    else:
        fms = [focus_measure(light, measure=measure, window=win) if win else None
               for win in windows]
    # (the luminance is the guide's light: encoded once, from the sharpest slice's, _guide_of)
    return clipped, light, rgb, fms


def _sorted_measures(frames, order, measure, window, transforms, z_smooth, guided=None,
                     size=None, fine_window=None, colour=False, clipped_union=None,
                     linear=False, white=1.0, ready=None):
    """Yield (k, focus measure, luminance, fine measure or None, colour or None) for slices
    in sorted order, in the reference geometry; with ``z_smooth`` the measures are smoothed
    [1, 2, 1] / 4 along the sweep (one slice of delay, three maps of state each) to steady the
    broad focus curves of dense sweeps. With ``size`` (width, height) each slice is first
    area-downscaled to it (one slice at a time: no downscaled copy of the stack). With
    ``fine_window`` the same pointwise measure is also summed over that smaller window. With
    ``colour`` the slice's RGB (uint8, or float32 for float stacks; None for grey stacks)
    comes along too. The measures are taken on linear-light luminance
    (:func:`linear_luminance`; ``linear`` says the frames are linear already), and that is
    the yielded luminance (the guide, once encoded: :func:`_guide_of`). ``clipped_union`` (a dict) collects under "mask" the union over slices
    of the clipped pixels (:func:`clipped_mask`), in the reference geometry at the measures'
    resolution, and under "slices" (sorted rank, bit-packed clipped pixels) of each slice that
    has any (both are updated in the slices' order). ``ready`` (a dict, emptied as it is
    read) holds slices already measured in their own geometry, by :func:`_slice_measures`
    with these same options."""

    def one(src):
        own = ready.pop(int(src), None) if ready else None
        clipped, gray, rgb, fms = own if own is not None else _slice_measures(
            frames[src], measure, window, guided=guided is not None, size=size,
            fine_window=fine_window, colour=colour, linear=linear, white=white)
        if transforms is not None:
            # The measure is warped as it is: a slice magnified s times shows a band-limited
            # texture's derivatives 1/s times smaller, but a natural scene's statistics are
            # much the same at every scale (power ~ 1/f**2), and measured that way (the
            # independent scenes; the simulator, whose textures are band-limited, favours the
            # s**order correction) is better on balance. A nearer slice misses a thin border
            # of the reference's view: there its measure is its edge's, replicated (a peak in
            # such a slice is no measurement: see _unseen_peaks).
            fms = [None if fm is None else _to_reference(fm, transforms[src]) for fm in fms]
            gray = _to_reference(gray, transforms[src])
            if rgb is not None:
                rgb = _to_reference(rgb, transforms[src])
        seen = None
        if clipped is not None and clipped_union is not None:
            seen = clipped.view(np.uint8)
            if transforms is not None:
                seen = _to_reference(seen, transforms[src])
            seen = seen > 0
        return src, fms, gray, rgb, seen

    def in_order(src, fms, gray, rgb, seen):
        # the steps that keep state run here, one slice at a time in sorted order
        if seen is not None:
            union = clipped_union.get("mask")
            clipped_union["mask"] = seen if union is None else union | seen
            # each slice's own clipped pixels, packed (8 per byte), with its sorted rank, for
            # the bloom test
            rank = int(np.flatnonzero(order == src)[0])
            clipped_union.setdefault("slices", []).append((rank, np.packbits(seen.reshape(-1))))
        if guided is not None:  # (one filter object: not shared between threads)
            fms[0] = np.maximum(guided.filter(fms[0]), 0.0)
        return fms, gray, rgb

    def raw():
        # The next slices' measures are computed by worker threads (on frames large enough
        # for that to pay) while this one updates the running peak state: OpenCV and numpy
        # release the GIL, so the cores overlap (the maps are the same). At most _PREFETCH
        # slices are in flight, so the extra state stays O(pixels); results come in order.
        # At full resolution one worker balances two cores; downscaled, each slice's
        # full-size work (clipped mask, downscale) is the bottleneck and takes more workers.
        if not overlap_pays(frames.shape[1] * frames.shape[2]):
            yield from (in_order(*one(src)) for src in order)
            return
        workers = 1 if size is None else max(1, min(_DOWNSCALED_THREADS, os.cpu_count() or 1))
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="focus-measure") as pool:
            sources = iter(order)
            pending = deque(pool.submit(one, src) for src in islice(sources, _PREFETCH))
            while pending:
                result = pending.popleft().result()
                following = next(sources, None)
                if following is not None:
                    pending.append(pool.submit(one, following))
                yield in_order(*result)

    if not z_smooth:
        for k, (fms, gray, rgb) in enumerate(raw()):
            yield (k, fms[0], gray, fms[1], rgb, fms[2])
        return
    prev = cur = cur_gray = cur_rgb = None
    k = 0

    def smooth(left, c, nxt):
        if c is None:
            return None
        # (left + 2 cur + next) / 4 in two OpenCV passes (multithreaded, one temporary)
        sm = cv2.addWeighted(left, 0.25, nxt, 0.25, 0.0)
        cv2.scaleAdd(c, 0.5, sm, dst=sm)
        return sm

    for fms, gray, rgb in raw():
        if cur is not None:
            lefts = prev if prev is not None else cur
            smoothed = [smooth(*t) for t in zip(lefts, cur, fms, strict=True)]
            yield (k, smoothed[0], cur_gray, smoothed[1], cur_rgb, smoothed[2])
            k += 1
        prev, cur, cur_gray, cur_rgb = cur, fms, gray, rgb
    last = [None if c is None else cv2.addWeighted(p, 0.25, c, 0.75, 0.0)
            for p, c in zip(prev, cur, strict=True)]
    yield (k, last[0], cur_gray, last[1], cur_rgb, last[2])


def _to_reference(image: np.ndarray, transform: np.ndarray,
                  unseen: float | None = None) -> np.ndarray:
    """Warp a slice-geometry map into the reference geometry (bilinear); pixels outside the
    slice's frame replicate its edge, or take the value ``unseen``."""
    h, w = image.shape[:2]
    if unseen is None:
        return cv2.warpAffine(image, transform, (w, h),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)
    return cv2.warpAffine(image, transform, (w, h),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=float(unseen))


def _fit_peak(x0, x1, x2, y0, y1, y2):
    """Vertex abscissa of the parabola through three points (x ascending, y1 the max)."""
    d10 = x1 - x0
    d12 = x1 - x2
    num = d10 * d10 * (y1 - y2) - d12 * d12 * (y1 - y0)
    den = d10 * (y1 - y2) - d12 * (y1 - y0)
    with np.errstate(divide="ignore", invalid="ignore"):
        vertex = x1 - 0.5 * num / den
    vertex = np.where(np.abs(den) > 1e-12, vertex, x1)
    return np.clip(vertex, x0, x2)


def _peak_depth(scan: dict, x_sorted: np.ndarray, interpolate: str, measure: str,
                window: int = 1, guide=None, defocused=None):
    """Sub-slice peak position (in the units of ``x_sorted``) and confidence from one
    :class:`_PeakState` result: (raw depth, confidence, noise floor). With ``guide`` (the
    peak slice's luminance) the noise floor is the one at the brightness the peak was
    measured in: the mean of ``guide`` over the ``window``. ``defocused`` ((moved (H, W) bool,
    target (H, W) sorted ranks, the main measure there); :class:`_DefocusedPeaks`) moves a
    peak in a defocused view of other slices to the sharp one, with the confidence that
    slice's measure gives it (where only the defocused view's spread light made the peak,
    little)."""
    z = x_sorted.size
    best, best_prev, best_next = scan["best"], scan["best_prev"], scan["best_next"]
    best_idx = scan["best_idx"].astype(np.intp)
    total, lowest = scan["total"], scan["lowest"]

    # Sub-slice peak in dioptres.
    x1 = x_sorted[best_idx].astype(np.float32)
    if z >= 3 and interpolate != "none":
        inner = (best_idx > 0) & (best_idx < z - 1)
        x0 = x_sorted[np.maximum(best_idx - 1, 0)].astype(np.float32)
        x2 = x_sorted[np.minimum(best_idx + 1, z - 1)].astype(np.float32)
        if interpolate == "gaussian":
            eps = np.float32(max(float(best.max()), 1e-30) * 1e-7)
            y0, y1, y2 = (np.log(v + eps) for v in (best_prev, best, best_next))
        else:
            y0, y1, y2 = best_prev, best, best_next
        raw = np.where(inner, _fit_peak(x0, x1, x2, y0, y1, y2), x1).astype(np.float32)
    else:
        raw = x1
    if defocused is not None and np.any(defocused[0]):
        moved, target, target_measure = defocused
        raw = np.where(moved, x_sorted[np.minimum(target, z - 1)].astype(np.float32), raw)
        best = np.where(moved, target_measure, best)

    # Confidence: contrast of the peak against the sweep's mean, times its strength against
    # the noise floor (the level of the measure where nothing is sharp in any slice).
    mean = total / np.float32(z)
    noise_floor = float(np.percentile(lowest, 50)) if z > 1 else float(np.median(best))
    floor = np.float32(noise_floor)
    if z > 1 and guide is not None:
        # a dark pixel beside a bright one measures, in a defocused slice, the shot noise of
        # the light the defocus spread over it: its peak is judged by the noise at the
        # brightness its window had in the peak slice, not by its own in-focus darkness
        seen = cv2.boxFilter(guide, cv2.CV_32F, (window, window), borderType=cv2.BORDER_REFLECT)
        floor = _noise_floor_map(lowest, seen)
    # Energy measures grow with the square of contrast, SML linearly: compare in energy units
    # so the confidence scale does not depend on the measure.
    power = 2.0 if measure == "sml" else 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(best > 0, mean / best, 1.0)
        contrast = 1.0 - ratio**power
        # float32 sums of equal measures differ from the peak by rounding only
        contrast[contrast < 1e-4] = 0.0
        strength = 1.0 / (1.0 + 4.0 * (floor / best) ** power)
    confidence = np.clip(contrast * strength, 0.0, 1.0).astype(np.float32)
    confidence = np.nan_to_num(confidence, nan=0.0)
    if z == 1:
        confidence[...] = 0.0
    return raw, confidence, noise_floor


def _coverage(transforms, order, shape):
    """(lo, hi) sorted ranks of the slices that see each pixel (:func:`coverage_rank`), or
    None without transforms."""
    if transforms is None:
        return None
    from focusd.pipeline.align import coverage_rank

    ranks = np.empty(len(order), np.float64)
    ranks[order] = np.arange(len(order))
    return coverage_rank(transforms, shape, ranks)


def _check_coverage(coverage, plan: _Plan) -> None:
    """StackError unless ``coverage`` is None or a (lowest, highest) pair of rank maps of the
    result's shape, given with the transforms they come from."""
    if coverage is None:
        return
    if plan.transforms is None:
        raise StackError("coverage is made from the slices' transforms: pass transforms too, "
                         "or leave coverage out", parameter="coverage")
    shapes = [np.shape(c) for c in coverage] if isinstance(coverage, tuple | list) else None
    if shapes is None or len(shapes) != 2 or any(sh != (plan.h, plan.w) for sh in shapes):
        raise StackError(f"coverage must be a (lowest, highest) pair of ({plan.h}, {plan.w}) "
                         f"rank maps (the result's resolution), got "
                         f"{shapes if shapes is not None else type(coverage).__name__}",
                         parameter="coverage")


def _unseen_peaks(best_idx, coverage):
    """Pixels whose focus peak lies in a slice that did not see them, or None.

    A slice magnified more than the reference (focused nearer) misses a thin border of its
    view; its measure there is its own edge's, replicated, so a peak in it is no
    measurement of that pixel: the fill takes the depth from the measured interior."""
    if coverage is None:
        return None
    lo, hi = coverage
    peak = best_idx.astype(np.float32)
    unseen = (peak < lo) | (peak > hi)
    return unseen if unseen.any() else None


def _truncated_curves(coverage, z: int, confidence, min_weight_confidence: float):
    """Pixels that some slices do not see and whose peak is too weak to weigh in the fill,
    or None.

    Their focus curve lacks the unseen slices' samples, and their focus may lie among
    those. A clear peak among the seen slices still shows where the pixel is sharpest; a
    weak one is where noise crests on a curve that may be rising toward the slices that
    do not see the pixel, so it is no estimate of the pixel's depth at all, not even the
    faint one a weak peak in a complete curve is (:func:`_regularize`'s ``unweighted``)."""
    if coverage is None:
        return None
    lo, hi = coverage
    truncated = ((lo > 0) | (hi < z - 1)) & (confidence < np.float32(min_weight_confidence))
    return truncated if truncated.any() else None


def _highlight_reach(clipped: dict, peak_rank, window: int, max_blur_px: float | None, *,
                     slices: int, x_sorted=None, focus_rank=None):
    """Pixels whose focus measure a clipped highlight confounds, and each highlight's core
    (the pixels it clips where sharpest, dilated by a pixel, as (rows, cols) indices) with
    the sorted rank of that slice, its own focus; or None.

    A spot of radius r whose radiance is X times the clipping level stays clipped, under a
    blur of radius R, while ``X (r / (r + R))**2 >= 1``: its clipped area is smallest where
    it is in focus and grows as it is defocused (to several times that area, when X is large).
    Such a highlight records less than its light where it is sharp, while its defocused
    images, spread over the blur disc, may not clip, and their rims then out-contrast the
    clipped in-focus spot: every slice's measure within the largest blur radius of it (plus
    the window's half-width, over which the measure sums) is not comparable with the others'.

    A feature that only touches the clipping level (X near 1) is largest in focus and shrinks
    when defocused, and confounds nothing; and a slice focused farther is brighter (image
    irradiance ~ 1/S**2, several percent over a sweep), so a near-white surface may clip more
    towards far focus without any excess light. So a connected component of the union of the
    slices' clipped pixels is a highlight when, at a focus f the surface around it allows
    (where it clips), its area is smallest (on the farther side too) and its mean area over
    the slices focused nearer than f (where breathing dims it) is at least ``_BLOOM_GROWTH``
    times (for a point no larger than the sweep's blur disc: its largest area there, as the
    mean would drown a faint one in the slices where it no longer clips), and more than
    ``_BLOOM_NOISE_PX`` pixels above, its area at f; and, for a component
    larger than the sweep's blur disc, at no such focus does that mean stay at or below the
    area there (a bright surface clipping where it is sharp; a point's few clipped pixels are
    too few for their trend to tell its focus from a neighbouring surface's).
    The sweep's blur disc is that of the largest blur a light shows in the sweep wherever it
    lies, from infinity when the sweep stops short of it (:func:`_beyond_far_end`; a starfield
    beyond a 2-slice sweep clips 7-13 px per light, several times the disc of the sweep's own
    blur). The foci are the peak (``peak_rank``, sorted slice ranks) in a ring just beyond the
    component's reach, where the surface it sits on is measured unconfounded: the ring's
    median, or its quartiles where it holds two surfaces.

    A point no larger than the blur disc that clips in every one of the ``slices`` confounds
    its reach too, though its clipped area may not grow: to stay clipped where the sweep
    defocuses it most it holds many times the clipping level (``X >= ((r + R) / r)**2``), so
    its unclipped glow outshines the surface around it wherever it is defocused, and where
    it is sharp its contrast is capped. Its growth can hide: beside a near occluder part of
    the glow falls behind it in the slices focused near, and a point of a few pixels may grow
    by no more than noise could (an independent render's point light at a card's edge:
    clipped area 2-6 px in all 16 slices, depth 1.9 dpt against its plane's 0.33). No slice
    shows its focus, so it has no core.

    A bloom confounds a pixel's measure only in the slices where its glow reaches the
    pixel's window: with ``x_sorted`` (the sorted lens positions) and ``focus_rank`` (each
    pixel's peak, sorted rank) a pixel is in a bloom's reach only where, in the slice of its
    peak, the bloom's blur (``max_blur_px`` times that slice's distance from the bloom's own
    focus over the sweep's range; a bloom in focus in the farthest slice, from infinity when
    the sweep stops short of it) plus the window's half-width and the derivative stencil's
    pixel reaches it from the bloom's core. A peak in a slice the glow does not reach is the
    pixel's own detail, however near the light: a dark surface's edge beside a reflection
    that is compact at the surface's focus (where the whole reach took it, the edge went to
    the fill, whose guide is blurred there). A point clipped in every slice has no core and
    keeps its whole reach.

    ``clipped`` holds the union ("mask") and each clipped slice's
    (rank, bit-packed pixels) ("slices"); without ``max_blur_px`` the reach and the disc are
    the window's half-width."""
    union = clipped.get("mask")
    if union is None or not union.any():
        return None
    # the largest blur a light shows in the sweep, wherever it lies: from infinity, when the
    # sweep stops short of it (as a bloom in focus in the farthest slice: _glow_in_peak_slice)
    largest = float(max_blur_px) * _beyond_far_end(x_sorted) if max_blur_px else None
    radius = window // 2 + (int(math.ceil(largest)) if largest else 0)
    n, labels, boxes, _ = cv2.connectedComponentsWithStats(union.view(np.uint8), connectivity=8)
    z = int(peak_rank.max()) + 1 if peak_rank.size else 1
    z = max(z, slices, 1 + max(rank for rank, _ in clipped["slices"]))
    areas = np.zeros((z, n), np.float64)
    for rank, bits in clipped["slices"]:
        areas[rank] = np.bincount(labels.reshape(-1)[np.unpackbits(bits)[: labels.size] > 0],
                                  minlength=n)
    # each pixel's nearest component, and the ring beyond the reach where focus is measured
    _, nearest = cv2.distanceTransformWithLabels(
        (~union).view(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_CCOMP)
    comp_of_label = np.zeros(int(nearest.max()) + 1, np.int64)
    ys, xs = np.nonzero(union)
    comp_of_label[nearest[ys, xs]] = labels[ys, xs]
    owner = comp_of_label[nearest]
    inner = cv2.dilate(union.view(np.uint8), _disc(radius)) > 0
    ring = (cv2.dilate(union.view(np.uint8), _disc(radius + max(2, window // 2))) > 0) & ~inner
    # beside a depth edge the ring holds two surfaces, and the component is on one of them
    foci: dict[int, list[int]] = {}
    # the quartiles of each owner's ring ranks from one sort by (owner, rank), interpolated
    # as np.percentile does (a starfield has thousands of owners)
    ring_owner, ring_rank = owner[ring], peak_rank[ring].astype(np.float64)
    by_owner = np.lexsort((ring_rank, ring_owner))
    ring_owner, ring_rank = ring_owner[by_owner], ring_rank[by_owner]
    owners, starts, counts = np.unique(ring_owner, return_index=True, return_counts=True)
    quartiles = []
    for q in (0.25, 0.5, 0.75):
        at = q * (counts - 1)
        lo = np.floor(at).astype(np.int64)
        hi = np.minimum(lo + 1, counts - 1)
        low = ring_rank[starts + lo]
        quartiles.append(low + (at - lo) * (ring_rank[starts + hi] - low))
    for c, q25, q50, q75 in zip(owners, *quartiles, strict=True):
        foci[int(c)] = sorted({int(q25), int(q50), int(q75)})
    blur = largest if largest else float(window // 2)
    disc_area = math.pi * max(blur, 1.0) ** 2
    blooms, steady, passed = [], [], []
    # a bloom grows by more than noise (so its largest count exceeds its smallest by that),
    # a steady point clips in every slice: the rest (a noisy near-white surface clips in
    # thousands of specks) need no look
    smallest_count = np.where(areas > 0, areas, np.inf).min(axis=0)
    may_bloom = areas.max(axis=0) - smallest_count > _BLOOM_NOISE_PX
    may_be_steady = areas[:slices].min(axis=0) > 0
    for c in np.flatnonzero(may_bloom | may_be_steady):
        if c == 0:
            continue  # (the background)
        c = int(c)
        a = areas[:, c]
        candidates = [f for f in foci.get(c, []) if a[f] > 0 and f + 1 < z]
        # the mean over the nearer slices steadies small pixel counts
        nearer = {f: float(a[f + 1 :].mean()) for f in candidates}
        if a.max() > disc_area and any(nearer[f] <= a[f] for f in candidates):
            # larger than the blur disc, and no growth away from a focus it may have: a
            # bright surface clipping where it is sharp (a point's clipped area is a few
            # pixels, too few for its trend to tell which of two foci beside an edge is its)
            continue
        # a point light may float before the surface around it: its own focus, where its
        # clipped area is smallest, is a candidate too when that is inside the sweep and the
        # area grows on the farther side as well (a feature that only touches the clipping
        # level shrinks with defocus: its smallest area is at an end of the sweep)
        own = _smallest_area_rank(a)
        if 0 < own < z - 1 and own not in candidates and a[:own].max() - a[own] > _BLOOM_NOISE_PX:
            candidates.append(own)
        for f in candidates:
            farther = a[: f + 1]
            smallest = a[f] <= farther[farther > 0].min() + _BLOOM_NOISE_PX
            # a point's growth shows in its largest count (the mean would drown it in the
            # slices where a faint one no longer clips); an extended one's in its mean
            grown = float(a[f + 1 :].max()) if a.max() <= disc_area else float(a[f + 1 :].mean())
            if smallest and grown >= _BLOOM_GROWTH * a[f] and grown - a[f] > _BLOOM_NOISE_PX:
                blooms.append(c)
                passed.append(f)
                break
        else:
            if a[:slices].min() > 0 and a.max() <= disc_area:
                steady.append(c)  # a point clipped in every slice: no focus, all glow
    if not blooms and not steady:
        return None
    # each bloom's own focus: the vertex of its clipped area's valley over the sweep (short of
    # where its glow fades: _unfaded_foci); its core there, the pixels it clips in that slice
    foci_fit = _unfaded_foci(areas, blooms, passed) if blooms else []
    cores = _bloom_cores(blooms, foci_fit, labels, boxes, dict(clipped["slices"]))
    return _glare_zone(labels, radius, blooms, steady, cores, window, max_blur_px, x_sorted,
                       focus_rank), cores


def _unfaded_foci(areas: np.ndarray, blooms: list, grew_from: list) -> np.ndarray:
    """(N,) int: each bloom's focus (sorted rank), the vertex :func:`_clipped_area_foci` fits
    to its clipped areas (``areas[:, blooms[i]]``), unless that lies beyond the largest count
    on the nearer side of ``grew_from[i]``, the focus from which the bloom test saw it grow.

    A bloom's clipped area grows away from its focus only while its glow stays above the
    clipping level; farther out the glow dims and the count falls, down to a few pixels or
    none, which the valley does not model. A light beyond a sparse sweep's far end, or a
    moderately bright one, can then clip least in the slice where its glow has faded (counts
    11, 24, 23, 5 over four slices), and its core there would put its depth in that slice,
    where it is blurred most, for the halo-free map to spread. Such a vertex is replaced by
    the smallest count before the largest one (:func:`_smallest_area_rank`)."""
    foci = np.array(_clipped_area_foci(areas[:, blooms]), np.int64)
    for i, (c, f) in enumerate(zip(blooms, grew_from, strict=True)):
        a = areas[:, c]
        largest = f + 1 + int(np.argmax(a[f + 1 :]))
        if foci[i] > largest:
            foci[i] = _smallest_area_rank(a[: largest + 1])
    return foci


def _glare_zone(labels, radius: int, blooms, steady, cores, window: int, max_blur_px,
                x_sorted, focus_rank) -> np.ndarray:
    """(H, W) bool: the pixels the ``blooms`` and ``steady`` components of ``labels``
    confound (:func:`_highlight_reach`): each one's whole reach (``radius``: the window's
    half-width and the largest blur a light shows in the sweep), a bloom's only
    where its glow reaches a pixel in the slice of its peak when ``x_sorted`` and
    ``focus_rank`` are given."""
    x_sorted = None if x_sorted is None else np.asarray(x_sorted, np.float64)
    by_peak = (blooms and max_blur_px and focus_rank is not None and x_sorted is not None
               and x_sorted.size > 1 and x_sorted[-1] > x_sorted[0])

    def reach_of(components, reach: int):
        lut = np.zeros(int(labels.max()) + 1, np.uint8)
        lut[components] = 1
        return cv2.dilate(lut[labels], _disc(reach)) > 0

    if not by_peak:
        return reach_of(blooms + steady, radius)
    # (``radius`` holds the largest blur a light shows in the sweep, from infinity when the
    # sweep stops short of it, and the window's half-width; a bloom's glow reaches the
    # derivative stencil's pixel beyond, as _glow_in_peak_slice reckons it)
    bloom_reach = radius + 1
    zone = reach_of(blooms, bloom_reach) & _glow_in_peak_slice(
        cores, labels.shape, bloom_reach, window, float(max_blur_px), x_sorted, focus_rank)
    if steady:
        zone |= reach_of(steady, radius)
    return zone


def _farthest_light_dpt(x_sorted) -> float:
    """The farthest focus (dpt) a light seen in a sweep (sorted dioptres) can have: infinity
    (0 dpt), or the sweep's far end where that lies beyond it."""
    return min(float(np.min(x_sorted)), 0.0)


def _beyond_far_end(x_sorted) -> float:
    """How much larger than ``max_blur_px`` (the largest blur between the sweep's own ends) the
    blur of the farthest light (:func:`_farthest_light_dpt`) is in the sweep's nearest slice:
    ``x_max / (x_max - x_min)`` for a sweep that stops short of infinity, else (or unknown) 1."""
    if x_sorted is None or len(x_sorted) < 2:
        return 1.0
    lo, hi = float(np.min(x_sorted)), float(np.max(x_sorted))
    if not hi > lo:
        return 1.0
    return (hi - _farthest_light_dpt(x_sorted)) / (hi - lo)


def _glow_in_peak_slice(cores, shape, radius: int, window: int, max_blur_px: float,
                        x_sorted: np.ndarray, focus_rank) -> np.ndarray:
    """(H, W) bool of ``shape``: the pixels within ``radius`` + 1 px of a bloom's core
    (``cores`` as :func:`_bloom_cores` gives them) that its glow reaches in the slice of
    their own peak (``focus_rank``, sorted ranks; :func:`_highlight_reach`). A bloom in focus
    in the farthest slice (rank 0) is reckoned at infinity (0 dpt) when the sweep stops short
    of it: its clipped area is smallest there, but its focus may lie beyond, and a light
    there shows a larger blur in every slice than one focused on that slice."""
    height, width = shape
    reached = np.zeros((height, width), bool)
    span = float(x_sorted[-1] - x_sorted[0])
    top = x_sorted.size - 1
    for (rows, cols), rank in cores:
        if rows.size == 0:
            continue
        y0, y1 = max(0, int(rows.min()) - radius - 1), min(height, int(rows.max()) + radius + 2)
        x0, x1 = max(0, int(cols.min()) - radius - 1), min(width, int(cols.max()) + radius + 2)
        outside = np.ones((y1 - y0, x1 - x0), np.uint8)
        outside[rows - y0, cols - x0] = 0
        distance = cv2.distanceTransform(outside, cv2.DIST_L2, 5)
        peak = np.clip(np.asarray(focus_rank[y0:y1, x0:x1], np.int64), 0, top)
        focus = _farthest_light_dpt(x_sorted) if int(rank) == 0 else x_sorted[min(int(rank), top)]
        glow = np.float32(max_blur_px / span) * np.abs(x_sorted[peak] - focus).astype(np.float32)
        reached[y0:y1, x0:x1] |= distance <= glow + np.float32(window // 2 + 1)
    return reached


def _bloom_cores(blooms, foci, labels, boxes, packed) -> list:
    """Each bloom's core: ``((rows, cols), rank)``, the pixels component ``c`` of ``labels``
    clips in the slice of sorted rank ``foci[i]`` (bit-packed in ``packed``), dilated by a
    pixel; in the order of ``blooms``. A starfield has thousands of blooms: each is cut from
    its own box (``boxes``, connected-component stats), one slice's clipped pixels unpacked
    at a time."""
    height, width = labels.shape
    found: dict = {}
    unpacked_rank, bits = None, None
    for i in sorted(range(len(blooms)), key=lambda k: int(foci[k])):
        c, rank = blooms[i], int(foci[i])
        if rank != unpacked_rank:
            bits = np.unpackbits(packed[rank])[: labels.size].reshape(labels.shape) > 0
            unpacked_rank = rank
        x, y, w, h = (int(v) for v in boxes[c, :4])
        y0, y1, x0, x1 = max(0, y - 1), min(height, y + h + 1), max(0, x - 1), min(width, x + w + 1)
        core = bits[y0:y1, x0:x1] & (labels[y0:y1, x0:x1] == c)
        rows, cols = np.nonzero(cv2.dilate(core.view(np.uint8), _KERNEL3))
        found[i] = ((rows + y0, cols + x0), rank)
    return [found[i] for i in range(len(blooms))]


_KERNEL3 = np.ones((3, 3), np.uint8)


def _smallest_area_rank(areas: np.ndarray) -> int:
    """The sorted rank where a clipped component is smallest: the middle of the slices within
    noise (``_BLOOM_NOISE_PX``) of its smallest non-zero area."""
    clipped_at = np.flatnonzero(areas > 0)
    low = clipped_at[areas[clipped_at] <= areas[clipped_at].min() + _BLOOM_NOISE_PX]
    return int(low[len(low) // 2])


#: Step (sorted slice ranks) of the foci :func:`_clipped_area_foci` tries.
_AREA_FOCUS_STEP = 0.25
#: Highlights :func:`_clipped_area_foci` fits together (its maps are foci x highlights).
_AREA_FIT_CHUNK = 256
#: The subsets of the valley's coefficients (1, |x - d|, (x - d)**2) it fits.
_AREA_FIT_SUBSETS = tuple(np.array(c) for c in ((0,), (1,), (2,), (0, 1), (0, 2), (1, 2),
                                                 (0, 1, 2)))


def _clipped_area_foci(areas: np.ndarray) -> np.ndarray:
    """The sorted rank where each blooming highlight is in focus, from its clipped area in
    each slice (``areas``, (Z, N) pixel counts by sorted rank, one column per highlight):
    the vertex of the valley fitted to the counts of the slices where it clips; (N,) int.

    A spot of radius r under a blur of radius ``R = k |x - d|`` (thin lens: linear in
    dioptres, x the slice's focus, d the spot's) clips over about ``pi (r + R)**2``
    pixels, ``c0 + c1 |x - d| + c2 (x - d)**2`` with every coefficient >= 0: a convex
    valley with its vertex at the spot's focus. Counts of a few pixels are noisy by a pixel
    or two, and a spot whose focus lies near an end of the sweep shows one arm of the
    valley only, over which the slices within noise of the smallest count can stretch
    half-way into the sweep; a fit over every count is not pulled that way. The fit is
    least squares with non-negative coefficients for each focus on a grid of
    ``_AREA_FOCUS_STEP`` ranks over the clipped slices; the best focus (the middle of
    those that fit equally well, as on a flat curve) is rounded to a slice that clips.
    Slices where the spot does not clip (dimmed below the clipping level, or behind an
    occluder) are left out. All highlights are fitted at once (a night scene has
    thousands), the small systems solved in closed form."""
    areas = np.asarray(areas, np.float64)
    z, n = areas.shape
    if n > _AREA_FIT_CHUNK:  # (a few MB of normal equations at a time)
        return np.concatenate([_clipped_area_foci(areas[:, i:i + _AREA_FIT_CHUNK])
                               for i in range(0, n, _AREA_FIT_CHUNK)])
    clipped = areas > 0
    ranks = np.arange(z)
    first = np.argmax(clipped, axis=0)
    last = z - 1 - np.argmax(clipped[::-1], axis=0)
    foci = np.arange(0.0, z - 1 + 1e-9, _AREA_FOCUS_STEP)
    u = np.abs(ranks[None, :] - foci[:, None])  # (foci, slices)
    powers = [np.ones_like(u), u, u * u, u * u * u, (u * u) ** 2]
    weight = clipped.astype(np.float64)
    # the normal equations of the basis (1, u, u**2) over each highlight's clipped slices:
    # gram[i, j] = sum u**(i + j), rhs[i] = sum u**i y, each (foci, highlights)
    moments = [p @ weight for p in powers]
    rhs_all = [p @ (weight * areas) for p in powers[:3]]
    yy = (weight * areas * areas).sum(axis=0)[None, :]
    sse = np.full((foci.size, n), np.inf)
    # non-negative least squares over 3 coefficients: the best feasible least-squares fit
    # over each subset of them (the optimum is one of these)
    for idx in _AREA_FIT_SUBSETS:
        # (a vanishing ridge keeps the one degenerate system, u = 0 at a lone slice, solvable)
        gram = [[moments[i + j] + (1e-9 if i == j else 0.0) for j in idx] for i in idx]
        rhs = [rhs_all[i] for i in idx]
        coef = _solve_small(gram, rhs)
        # the least-squares residual: |A c - y|**2 = y.y - c.rhs where gram c = rhs
        err = yy - sum(c * r for c, r in zip(coef, rhs, strict=True))
        feasible = np.logical_and.reduce([c >= -1e-12 for c in coef])
        sse = np.where(feasible & (err < sse), err, sse)
    sse[(foci[:, None] < first[None, :]) | (foci[:, None] > last[None, :])] = np.inf
    out = np.empty(n, np.int64)
    for c in range(n):
        at = np.flatnonzero(clipped[:, c])
        if at.size < 3:
            # two counts fit any valley: its vertex is on the smaller one's side
            out[c] = _smallest_area_rank(areas[:, c])
            continue
        tied = np.flatnonzero(sse[:, c] <= sse[:, c].min() * (1 + 1e-9) + 1e-9)
        out[c] = at[np.abs(at - foci[tied[len(tied) // 2]]).argmin()]
    return out


def _solve_small(gram, rhs):
    """Solve the 1x1, 2x2 or 3x3 systems ``gram c = rhs`` elementwise (``gram`` a nested
    list of equal-shape arrays, ``rhs`` a list): Cramer's rule; the coefficients as a list."""
    k = len(rhs)
    if k == 1:
        return [rhs[0] / gram[0][0]]
    if k == 2:
        (a, b), (_, d) = gram
        det = a * d - b * b
        return [(rhs[0] * d - rhs[1] * b) / det, (rhs[1] * a - rhs[0] * b) / det]
    (a, b, c), (_, e, f), (_, _, i) = gram  # symmetric
    co = [e * i - f * f, c * f - b * i, b * f - c * e,
          a * i - c * c, b * c - a * f, a * e - b * b]  # the adjugate's distinct entries
    det = a * co[0] + b * co[1] + c * co[2]
    adj = [[co[0], co[1], co[2]], [co[1], co[3], co[4]], [co[2], co[4], co[5]]]
    return [sum(adj[r][m] * rhs[m] for m in range(3)) / det for r in range(3)]


def _always_clipped(clipped: dict, z: int, shape: tuple[int, int]) -> np.ndarray | None:
    """``(row, col)`` bool: pixels clipped in all ``z`` slices (in the reference geometry),
    or None when some slice clips nowhere."""
    slices = clipped.get("slices", [])
    if len(slices) < z or z < 2:
        return None
    n = shape[0] * shape[1]
    packed = np.bitwise_and.reduce(np.stack([bits for _, bits in slices]), axis=0)
    always = np.unpackbits(packed)[:n].reshape(shape) > 0
    return always if always.any() else None


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


#: Growth of a clipped area under defocus (its mean over the slices focused nearer than its
#: focus, over its area at its focus) that marks a highlight holding more light than the
#: sensor records (see :func:`_highlight_reach`).
_BLOOM_GROWTH = 1.5
#: Growth (pixels) of a clipped area that noise alone can make (see :func:`_highlight_reach`).
_BLOOM_NOISE_PX = 2


#: Window (px) of the support measure: a pixel's own neighbourhood, in which its depth must
#: show detail above noise for it to count as a surface (see ``DepthResult.supported``). The
#: smallest window with a centre: a wider one holds, for a background pixel within its
#: half-width of a sharp near edge, that edge's contrast, and calls the pixel a near surface.
SUPPORT_WINDOW = 3
#: The support measure at the peak slice must reach this multiple of its noise floor: three
#: standard deviations above the mean of a sum of ``SUPPORT_WINDOW**2`` squared-derivative
#: noise samples (each about chi-square with one degree: deviation sqrt(2) times the mean).
SUPPORT_RATIO = 1.0 + 3.0 * math.sqrt(2.0) / SUPPORT_WINDOW

#: Share of its own sharpest support measure (over the sweep) a pixel's must keep at its
#: focus peak: defocus that halves the contrast of the pixel's own neighbourhood is more than
#: the depth of field of the slice the depth picked.
SUPPORT_SHARE = 0.5

#: Brightness classes over which :func:`_noise_floor_map` takes its medians.
_FLOOR_BINS = 16


def _noise_floor_map(lowest: np.ndarray, brightness: np.ndarray) -> np.ndarray:
    """The focus measure's noise floor at each pixel's brightness, measured from the stack.

    In linear light shot noise grows with the signal, so a dark and a bright textureless
    pixel have different measure floors. ``lowest`` is each pixel's smallest measure over the
    sweep (where nothing is sharp), ``brightness`` its luminance; the floor is the median of
    ``lowest`` over pixels of similar brightness (``_FLOOR_BINS`` classes of equal count),
    interpolated between the classes' median brightnesses, never below a hundredth of the
    overall median (a black region's floor is not zero)."""
    b = brightness.reshape(-1)
    low = lowest.reshape(-1)
    step = max(1, b.size // 20_000)  # a sample is enough for 16 medians
    bs, ls = b[::step], low[::step]
    bins = min(_FLOOR_BINS, max(1, bs.size // 64))
    # equal classes, by brightness in 16-bit steps (encoded 0..1): a stable radix sort, ten
    # times faster than a comparison sort of the floats, and ties kept in pixel order
    keys = np.clip(bs * np.float32(65535.0) + np.float32(0.5), 0, 65535).astype(np.uint16)
    order = np.argsort(keys, kind="stable")[: bs.size - bs.size % bins].reshape(bins, -1)
    centres = np.median(bs[order], axis=1)
    floors = np.median(ls[order], axis=1)
    overall = float(np.median(ls))
    floors = np.maximum(floors, 0.01 * overall)
    if centres.size < 2 or np.ptp(centres) <= 0:
        return np.full(lowest.shape, np.float32(max(overall, 0.0)), np.float32)
    # classes can share a brightness (large flat areas): keep the first of equal centres
    centres, first = np.unique(centres, return_index=True)
    floors = floors[first]
    # brightness is encoded 0..1: a 256-entry table, looked up by OpenCV
    table = np.interp(np.linspace(0.0, 1.0, 256), centres, floors).astype(np.float32)
    return cv2.LUT(cv2.convertScaleAbs(brightness, alpha=255.0), table.reshape(1, 256))


#: How much farther or nearer (sorted slices) the fine window's peak must be than the
#: regularised depth before it replaces it: the fine window's own scatter is about half a
#: slice (1.5-slice differences are mostly its noise), fattening errors are several slices.
_FINE_MARGIN_SLICES = 2.0
#: How far (slices) the fine depth may go beyond the farthest regularised depth within reach
#: (2 x window + 1 px) for a farther override (it is then clamped to that farthest depth), and
#: beyond the nearest one for a nearer override: the surface it reveals must exist nearby.
_FINE_FAR_REACH_SLICES = 3.0
_FINE_NEAR_REACH_SLICES = 1.0
#: How far (slices) the fine depth may lie above the farthest fine depth (median-filtered)
#: within the fine window's fattening radius, for a nearer override.
_FINE_FLAT_SLICES = 2.0


def _fine_overrides(depth, fine_raw, fine_confident, x_sorted, window: int, fine_window: int):
    """Where and to what the fine window's depth replaces the regularised ``depth``:
    (farther mask, nearer mask, replacement depth in the units of ``x_sorted``).

    *Farther*: the box window fattens a sharp near object over the background beside it
    (its edge contrast wins their window). The fine window sees the pixel's own texture, so
    where its confident peak is more than ``_FINE_MARGIN_SLICES`` farther it is taken, but
    only towards a surface that exists within reach in the regularised map (``2 window + 1``
    px): never farther than the farthest depth there, to which it is clamped (rejected when
    more than ``_FINE_FAR_REACH_SLICES`` beyond it). Alone, the fine window's scatter moved a
    few percent of interior pixels by 1-2 slices.

    *Nearer*: at the rim of a near object the box window (and the regulariser, whose guide is
    the sharpest slice: there the background seen through the defocused rim) puts the rim
    at the background's depth, and the fine window, which sees the rim's own texture, peaks
    nearer. The fine window, in turn, fattens the near object over the background beside it
    by half its width plus the pointwise measure's one pixel; those pixels have the
    background's fine depth within that radius, which the flatness test (fine depth minus
    the farthest median-filtered fine depth within ``fine_window // 2 + 1`` px, below
    ``_FINE_FLAT_SLICES``) rejects. A wrongly near pixel costs more than a wrongly far one
    (halo correction spreads near depths outwards), hence the stricter tests."""
    # in sorted-slice units (uneven sweeps too); ascending dioptres: larger is nearer
    s_main = fractional_rank(depth, x_sorted).astype(np.float32)
    s_fine = fractional_rank(fine_raw, x_sorted).astype(np.float32)
    reach = np.ones((2 * window + 1, 2 * window + 1), np.uint8)
    margin = np.float32(_FINE_MARGIN_SLICES)
    farthest_main = cv2.erode(s_main, reach)
    farther = (s_fine < s_main - margin) & (
        s_fine >= farthest_main - np.float32(_FINE_FAR_REACH_SLICES))
    farther &= fine_confident
    nearer = (s_fine > s_main + margin) & (
        s_fine <= cv2.dilate(s_main, reach) + np.float32(_FINE_NEAR_REACH_SLICES))
    nearer &= fine_confident
    if nearer.any():
        radius = max(1, fine_window // 2) + 1
        median = cv2.medianBlur(s_fine, 5 if fine_window >= 5 else 3)
        farthest = cv2.erode(median, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
        nearer &= (s_fine - farthest) < np.float32(_FINE_FLAT_SLICES)
    value = fine_raw
    if farther.any():
        clamped = position_at_rank(np.maximum(s_fine, farthest_main), x_sorted)
        value = np.where(farther, clamped, fine_raw).astype(np.float32)
    return farther, nearer, value


#: Depth range (sorted slices, local max - min within the snapping radius) above which a
#: pixel is in the edge band that :func:`_edge_snap` re-decides.
_SNAP_JUMP_SLICES = 2.0
#: Smallest focus-measure window (px) with which :func:`depth_from_focus` snaps edges.
_SNAP_MIN_WINDOW = 13
#: Guided-filter regularisation of :func:`_edge_snap`'s first side vote, in (colour / 255)^2.
_SNAP_EPS = 1e-3
#: Variance floor (colour in [0, 1], per channel) of the second vote's per-side Gaussians.
_SNAP_VAR_FLOOR = (4.0 / 255.0) ** 2


def _snap_band(s: np.ndarray, radius: int):
    """(nearest, farthest, band) of ``s`` (sorted-slice depth) over ``2 radius + 1`` px: the
    snapping band is where the two differ by more than ``_SNAP_JUMP_SLICES``."""
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    near, far = cv2.dilate(s, k), cv2.erode(s, k)
    band = cv2.compare(cv2.subtract(near, far), _SNAP_JUMP_SLICES, cv2.CMP_GT) > 0
    return near, far, band


def _edge_snap(s, joint, radius: int, reach: int, *, bands=None):
    """Colour-guided edge snapping in the band around depth jumps: ``(new s, band mask,
    contested mask)``, contested being the near-side band pixels the first vote gives to the
    far side (moved or not).

    ``s`` is the depth in sorted-slice units, ``joint`` the uint8 colour (or luminance) the
    sides are told apart by (:func:`_near_focus_colours`); ``bands`` is :func:`_snap_band`
    of ``s`` and ``radius`` when already made. The band is where the depth's local max - min over
    ``2 radius + 1`` px exceeds ``_SNAP_JUMP_SLICES``; there every pixel is on the near or
    the far side of the local mid-depth. Two colour votes over ``radius`` decide which side
    it looks like: a guided filter of the side indicator steered by ``joint`` (two-label
    cost filtering), and the likelihood of its colour under each side's local Gaussian
    (mean and variance per channel, box sums over the side's pixels, times the side's
    share). A pixel moves only when both votes go to the other side and that side has a
    pixel within ``reach`` px; it takes the mean depth of that side's pixels within
    ``radius``. The others keep their depth. So background pixels beside a sharp near edge,
    whose every focus window holds the edge and which come out near, go back to the
    background they look like.

    Measured (960x640x32, ``bench_depth_align --quick --skip-align``; textured pixels off by
    > 1 slice, all mask, occluder / layers / textureless): 1.97 / 2.64 / 8.04 % without,
    1.46 / 1.86 / 6.42 % with (radius 12, reach 3), +0.1 s. Alone, the guided-filter vote
    did as well on the simulator (1.44 / 1.86 / 6.37 %) but moved up to 10 px of a near
    object's rim to the far side where the far surface's colours are a subset of the near
    one's (weak texture behind strong, same palette: 39 % of the near 12 px wrong); the
    Gaussian vote alone moved interior pixels (layers interior RMSE 0.18 -> 0.28). Both
    votes and the reach: 4 % there. OpenCV's weighted median of the depth guided by the same
    colour (radius 8: 1.31 / 1.66 / 5.91 %) cost 0.23-0.32 s at 960x640 even on band tiles
    only, over the ~30 % time budget; the luminance guide instead of colour kept about half
    of the weighted median's gain."""
    near, far, band = _snap_band(s, radius) if bands is None else bands
    if not band.any():
        return s, band, band
    mid = cv2.addWeighted(near, 0.5, far, 0.5, 0.0)
    side = (s > mid).astype(np.float32)  # 1 on the near side
    box = (2 * radius + 1, 2 * radius + 1)
    # vote 1 (all pixels): guided filter of the side indicator
    vote = cv2.ximgproc.createGuidedFilter(joint, radius, _SNAP_EPS * 255.0 * 255.0)
    near_gf = vote.filter(side) > 0.5
    kr = np.ones((2 * reach + 1, 2 * reach + 1), np.uint8)
    on_near = side > 0
    to_near = band & near_gf & ~on_near & (cv2.dilate(s, kr) > mid)
    to_far = band & ~near_gf & on_near & (cv2.erode(s, kr) <= mid)
    contested = band & on_near & ~near_gf
    cand = np.flatnonzero(to_near | to_far)
    if cand.size == 0:
        return s, band, contested
    # vote 2 (the candidates only): the colour's likelihood under each side's local
    # per-channel Gaussian, colour in 0..255
    c = joint.astype(np.float32)
    if c.ndim == 2:
        c = c[..., None]
    nch = c.shape[2]
    side3 = side[..., None] if nch > 1 else side
    cs = c * side3 if nch > 1 else c[..., 0] * side
    c2 = cv2.multiply(c, c)
    cs2 = cv2.multiply(cs, c if nch > 1 else c[..., 0])

    def at(x):
        return cv2.boxFilter(x, -1, box).reshape(-1, nch)[cand]

    sum_near, sq_near, sum_all, sq_all = (at(x) for x in (cs, cs2, c, c2))
    frac = cv2.boxFilter(side, -1, box).reshape(-1)[cand]  # near side's share
    col = c.reshape(-1, nch)[cand]
    floor = np.float32(_SNAP_VAR_FLOOR * 255.0 * 255.0)
    scores = []
    for share, m1, m2 in ((frac, sum_near, sq_near),
                          (1.0 - frac, sum_all - sum_near, sq_all - sq_near)):
        n = np.maximum(share, np.float32(1e-6))[:, None]
        mean = m1 / n
        var = np.maximum(m2 / n - mean * mean, 0.0) + floor
        scores.append(np.log(n[:, 0])
                      - 0.5 * np.sum((col - mean) ** 2 / var + np.log(var), axis=1))
    agree = (scores[0] > scores[1]) == to_near.reshape(-1)[cand]
    cand, frac = cand[agree], frac[agree]
    goes_near = to_near.reshape(-1)[cand]
    near_depth = cv2.boxFilter(s * side, -1, box).reshape(-1)[cand]
    all_depth = cv2.boxFilter(s, -1, box).reshape(-1)[cand]
    with np.errstate(divide="ignore", invalid="ignore"):
        value = np.where(goes_near, near_depth / frac, (all_depth - near_depth) / (1.0 - frac))
    out = s.copy()
    out.reshape(-1)[cand] = value
    return out, band, contested


#: Guide levels (of 255) per sorted slice of the depth channel in the fast global smoother's
#: second pass (at most 255 / (Z - 1)); the colour scale is ``sigma_color * 255`` (5 levels
#: by default), so a depth step of a slice or more stops the fill as a luminance edge would.
_DEPTH_GUIDE_LEVELS_PER_SLICE = 8.0


#: The darkest white point (of the encoded [0, 1] guide) :func:`_exposure_normalised` scales
#: up from: below it a stack is noise more than picture, and a larger gain would only raise it.
_GUIDE_WHITE_FLOOR = 0.05


def _exposure_normalised(guide: np.ndarray) -> np.ndarray:
    """``guide`` (H, W[, C]), encoded luminance or colour (float32 in [0, 1] or uint8), scaled
    so that its white point (99.5th percentile) is white; the same dtype.

    The fill and the edge snapping tell surfaces apart by guide differences of a fixed
    fraction of white (``sigma_color``, ``_SNAP_EPS``). A scene's edges are ratios of
    reflectance and do not change with exposure, but an underexposed stack holds them in a
    fraction of the range (at 8 % exposure about a third of it, encoded), so with the guide
    as it is the fill would cross edges it stops at in a well exposed stack of the same
    scene. Normalised, the edges it stops at are the scene's. A well exposed guide is all
    but unchanged (its white point is near white); it is never scaled down."""
    white_level = 255.0 if guide.dtype == np.uint8 else 1.0
    step = 4 if guide.shape[0] >= 8 and guide.shape[1] >= 8 else 1
    white = float(np.percentile(guide[::step, ::step], 99.5)) if guide.size else white_level
    if not white < white_level:
        return guide
    gain = white_level / max(white, _GUIDE_WHITE_FLOOR * white_level)
    if guide.dtype == np.uint8:
        return cv2.convertScaleAbs(guide, alpha=gain)
    return guide * np.float32(gain)


#: The slope prior of :func:`_planar_fill` (pixels): the slope of voters spread over fewer
#: pixels than this is shrunk towards flat. A numerical guard only: 1, 3 and 10 px gave the
#: same depth on the bench's tilted plane (RMSE 0.241, 0.241 and 0.242 slices).
_PLANAR_RIDGE_PX = 1.0


def _planar_fill(fgs, raw, weights, num, den, *, flat, resolution: float) -> np.ndarray:
    """(H, W) float32: the fast global smoother's fill with a plane fitted to each pixel's
    voters instead of their mean (first order, not zeroth), where that plane is one.

    The smoother's output at a pixel is a weighted mean of the raw depths around it
    (``num / den``: its filter applied to ``raw * weights`` and to ``weights``). On a tilted
    surface the voters lie on a ramp, and where they are one-sided (the confident pixels thin
    out towards one side: the near end of a receding plane, whose magnified texture measures
    weakly) their mean is biased by the ramp's slope times their offset. The same filter
    applied to the weighted moments of the pixel coordinates and the depth (x, y, x², xy,
    y², d x, d y, d²) gives each pixel the weighted least-squares plane through its voters,
    evaluated at the pixel. The mean is kept where:

    * the voters do not lie within ``resolution`` (depth units: a slice spacing) of their
      plane (their residual deviation): they hold a step between two surfaces, not a slope,
      and a plane through a step would carry a near object's rim pixels towards the far
      side;
    * ``flat`` ((H, W) bool or None): pixels with no evidence of their own (not seen by some
      slices, within a highlight's glow, clipped in every slice), whose plane would be
      extrapolated beyond the voters around them, its slope's noise growing with the
      distance.

    Moments are taken about the frame's centre in coordinates scaled to [-1, 1] and about the
    median raw depth, so float32 holds them; ``raw`` is (H, W) float32 in depth units,
    ``num`` and ``den`` the filter's outputs for ``raw * weights`` and ``weights``. The
    filter's passes take ``OPENCV_SPLIT_LOCK``, as :func:`_regularize`'s do."""
    h, w = raw.shape
    scale = np.float32(2.0 / max(h, w, 1))
    x = (np.arange(w, dtype=np.float32) - np.float32(w / 2.0)) * scale
    y = (np.arange(h, dtype=np.float32) - np.float32(h / 2.0)) * scale
    xg = np.broadcast_to(x[None, :], (h, w))
    yg = np.broadcast_to(y[:, None], (h, w))
    finite = raw[np.isfinite(raw)]
    origin = np.float32(np.median(finite)) if finite.size else np.float32(0.0)
    wd = weights * (raw - origin)
    wx, wy = weights * xg, weights * yg
    with OPENCV_SPLIT_LOCK:  # (the smoother's passes only: the rest is numpy)
        first = fgs.filter(cv2.merge([wx, wy, wx * xg, wx * yg]))
        second = fgs.filter(cv2.merge([wy * yg, wd * xg, wd * yg, wd * (raw - origin)]))
    del wd, wx, wy
    # (the mean exactly as the zeroth-order fill divides it: where no plane is taken the
    # result is that fill's to the bit)
    valid = den > np.float32(1e-6 * 1e-4)
    mean = np.array(raw, dtype=np.float32)
    np.divide(num, den, out=mean, where=valid)
    inv = np.zeros(den.shape, np.float32)
    np.divide(np.float32(1.0), den, out=inv, where=valid)
    md = mean - origin
    mx, my = first[..., 0] * inv, first[..., 1] * inv
    vxx = first[..., 2] * inv - mx * mx
    vxy = first[..., 3] * inv - mx * my
    vyy = second[..., 0] * inv - my * my
    cxd = second[..., 1] * inv - mx * md
    cyd = second[..., 2] * inv - my * md
    vdd = second[..., 3] * inv - md * md
    del first, second
    ridge = np.float32((_PLANAR_RIDGE_PX * float(scale)) ** 2)
    a11, a22 = vxx + ridge, vyy + ridge
    det = a11 * a22 - vxy * vxy
    det = np.where(det > 0, det, np.float32(np.inf))
    bx = (a22 * cxd - vxy * cyd) / det
    by = (a11 * cyd - vxy * cxd) / det
    residual = vdd - (bx * cxd + by * cyd)
    plane = valid & (residual <= np.float32(resolution) ** 2)
    if flat is not None:
        plane &= ~flat
    correction = bx * (xg - mx) + by * (yg - my)
    plane &= np.isfinite(correction)
    return np.where(plane, mean + correction, mean).astype(np.float32)


def _regularize(raw, confidence, guide, method: str, *, smoothness: float,
                sigma_color: float, min_weight_confidence: float,
                depth_guide=None, unweighted=None, planar=None) -> np.ndarray:
    """Fill low-confidence pixels from confident neighbours, respecting guide edges.

    With ``depth_guide`` (``(H, W)`` uint8, ``"fgs"`` only) the smoother is steered by the
    luminance and that depth channel together, so it does not cross depth edges either.
    Pixels of ``unweighted`` (``(H, W)`` bool, optional) weigh nothing: their value comes
    from their surroundings alone (where nothing reaches one, it keeps ``raw``). With
    ``planar`` (``"fgs"`` only: ``(flat, resolution)``, see :func:`_planar_fill`) each pixel
    takes the plane through its voters rather than their mean."""
    if method == "none":
        return raw
    # Weak peaks in textureless areas are mostly noise; they must not outvote the confident
    # border around them. The floor keeps the normalisation finite everywhere; it also lets
    # a region the guide encloses keep its own weak peaks, which is right only where those
    # are estimates at all (not at ``unweighted`` pixels).
    weights = np.where(confidence >= min_weight_confidence, confidence, 0.0).astype(np.float32)
    weights = np.maximum(weights, np.float32(1e-4))
    if unweighted is not None:
        weights[unweighted] = 0.0
    weighted = (raw * weights).astype(np.float32)
    guide8 = np.clip(guide * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if method == "fgs" and depth_guide is not None:
        guide8 = cv2.merge([guide8, depth_guide, depth_guide])
    if method == "fgs":
        with OPENCV_SPLIT_LOCK:  # (its result depends on the OpenCV threads free)
            fgs = cv2.ximgproc.createFastGlobalSmootherFilter(
                guide8, float(smoothness), float(sigma_color * 255.0))
            num = fgs.filter(weighted)
            den = fgs.filter(weights)
        if planar is not None:
            flat, resolution = planar
            return _planar_fill(fgs, np.asarray(raw, np.float32), weights, num, den,
                                flat=flat, resolution=resolution)
    elif method == "guided":
        h, w = raw.shape
        radius = max(4, round(0.02 * max(h, w)))
        gf = cv2.ximgproc.createGuidedFilter(guide8, radius, float((sigma_color * 255.0) ** 2))
        num = gf.filter(weighted)
        den = gf.filter(weights)
    elif method == "bilateral":
        h, w = raw.shape
        diameter = max(5, round(0.03 * max(h, w)) | 1)
        g32 = guide.astype(np.float32)
        num = cv2.ximgproc.jointBilateralFilter(g32, weighted, diameter, float(sigma_color),
                                                diameter / 2.0)
        den = cv2.ximgproc.jointBilateralFilter(g32, weights, diameter, float(sigma_color),
                                                diameter / 2.0)
    else:
        raise StackError(f"regularize={method!r} unknown: choose one of {REGULARIZERS}")
    # (every weight is at least the floor but the unweighted ones': a vanishing or negative
    # sum is met far inside an unweighted region, or where the guided filter undershoots;
    # there the pixel keeps its raw value)
    filled = np.array(raw, dtype=np.float32)
    np.divide(num, den, out=filled, where=den > np.float32(1e-6 * 1e-4))
    return filled


@dataclass(frozen=True)
class MeasureOptions:
    """How :func:`depth_from_focus` measures focus and finds each pixel's peak (steps 1-3 of
    the module text).

    Attributes
    ----------
    measure : str
        Focus measure, one of :data:`FOCUS_MEASURES` (see :func:`focus_measure`).
    window : int, optional
        Odd window side in pixels for the focus measure. Default: about 1/38 of the longer
        image side, at least 9 (9 at 240 px, 13 at 480, 25 at 960): dense sweeps change the
        blur by a fraction of a pixel per slice, and a window that grows with the image keeps
        the measure's statistics steady (benchmark: at 960x640x32 window 25 has a third of
        the error of window 9); and at least ``2 ceil(max_blur_px) + 1`` when that is given.
    fine_window : int, optional
        Odd window of a second, fine focus measure summed from the same pointwise measure in
        the same pass (default ``max(5, window // 5)``, made odd; 0 turns it off). A large
        window "fattens" a sharp near object: its edge contrast wins the window of the
        background pixels beside it, whose depth then comes out too near by many slices
        (measured: half of the far side of the depth-edge band on the simulated layers
        scene). Where the fine measure's own peak is confident (``FillOptions.
        fine_confidence``) and more than two slices FARTHER than the regularised depth,
        towards a surface that exists within ``2 window + 1`` px in the regularised map, its
        depth is taken instead (the fine window sees the pixel's own texture); likewise
        NEARER, at the rim of a near object whose box window sees the background through it,
        where the fine depth is flat over the fine window's own fattening radius (see
        :func:`_fine_overrides`). With the fine window, the fast global smoother also runs a
        second pass steered by depth as well as luminance, so the fill stops at depth edges.
        Needs lens positions (which way is far) and a main ``window`` at least 3x wider (the
        fine window can itself thin a near object by half its width where it straddles the
        edge); only with ``aggregate="box"``.
    aggregate : {"box", "guided"}
        How the pointwise measure is summed over the window: a box, or (two passes) a
        guided filter steered by the first pass's all-in-focus luminance.
    guide_eps : float
        Guided-filter regularisation (luminance units squared) for ``aggregate="guided"``.
    z_smooth : bool or None
        Smooth each pixel's focus curve [1, 2, 1] / 4 along the sweep before finding its
        peak (needs Z >= 3). None (default): unless ``max_blur_px`` shows that one slice
        step blurs by :data:`Z_SMOOTH_MAX_STEP_PX` or more (:func:`smooths_along_sweep`);
        True: always; False: never.
    interpolate : {"gaussian", "parabolic", "none"}
        Sub-slice peak fit through the peak slice and its two neighbours, in dioptres.
    """

    measure: str = "sml"
    window: int | None = None
    fine_window: int | None = None
    aggregate: str = "box"
    guide_eps: float = 1e-3
    z_smooth: bool | None = None
    interpolate: str = "gaussian"


@dataclass(frozen=True)
class FillOptions:
    """How :func:`depth_from_focus` fills in and refines the depth where the measure is weak
    (steps 4-5 of the module text).

    Attributes
    ----------
    regularize : str
        One of :data:`REGULARIZERS`: edge-aware filling of low-confidence pixels. ``"auto"``
        uses the measured best (``"fgs"``, fast global smoother).
    smoothness : float
        Regulariser strength (the fast global smoother's lambda).
    sigma_color : float
        Guide-edge scale of the regulariser, in luminance units ([0, 1]).
    keep_confident : float
        Confidence above which the measured depth is kept unchanged; below it the result
        blends towards the filled-in depth (linearly in confidence).
    min_weight_confidence : float
        Pixels below this confidence do not vote in the regulariser (they only receive);
        where some slices do not see such a pixel, its peak carries no confidence at all.
    fine_confidence : float
        Confidence the fine measure's peak needs to override the regularised depth.
    edge_snap : int, optional
        Radius in pixels of the colour-guided edge snapping, the last step (see
        :func:`_edge_snap`): in the band around depth jumps each pixel goes to the side of
        the edge (near or far) that the neighbours of its colour are on; the colour is the
        sharpest slice's (kept while streaming, O(pixels); its luminance for grey stacks).
        Default ``max(2, window // 2)`` (12 at 960 px); 0 turns it off. Needs Z >= 3 and a
        ``window`` of at least 13 px (smaller images: the band would be much of the object).
    """

    regularize: str = "auto"
    smoothness: float = 300.0
    sigma_color: float = 0.02
    keep_confident: float = 0.25
    min_weight_confidence: float = 0.2
    fine_confidence: float = 0.2
    edge_snap: int | None = None


_MEASURE_FIELDS = frozenset(f.name for f in fields(MeasureOptions))
_FILL_FIELDS = frozenset(f.name for f in fields(FillOptions))


def _grouped_options(measure_options, fill_options, flat: dict):
    """(MeasureOptions, FillOptions): the given ones (defaults when None) with the ``flat``
    keyword arguments of :func:`depth_from_focus` set on the one each names."""
    m = measure_options or MeasureOptions()
    f = fill_options or FillOptions()
    unknown = set(flat) - _MEASURE_FIELDS - _FILL_FIELDS
    if unknown:
        raise TypeError(f"depth_from_focus() got unexpected keyword argument(s) "
                        f"{', '.join(sorted(unknown))}")
    m = replace(m, **{k: v for k, v in flat.items() if k in _MEASURE_FIELDS})
    f = replace(f, **{k: v for k, v in flat.items() if k in _FILL_FIELDS})
    return m, f


@dataclass
class _Plan:
    """Everything :func:`depth_from_focus` resolved before reading a slice."""

    frames: np.ndarray
    h: int  # the maps' size (after ``scale``)
    w: int
    size: tuple[int, int] | None  # (w, h) each slice is downscaled to, or None
    measure: MeasureOptions  # window, fine_window and the rest resolved
    fill: FillOptions  # regularize and edge_snap resolved
    color: str
    white: float
    positions: np.ndarray
    units: str
    order: np.ndarray
    x_sorted: np.ndarray
    transforms: np.ndarray | None
    max_blur_px: float | None
    smooth_z: bool
    use_fine: bool
    use_snap: bool

    @property
    def z(self) -> int:
        return int(self.frames.shape[0])


def _scaled_size(frames, scale, max_blur_px):
    """((h, w) of the maps, (w, h) to downscale to or None, max_blur_px in those pixels)."""
    h, w = frames.shape[1], frames.shape[2]
    scale = float(scale)
    if not (0.0 < scale <= 1.0):
        raise StackError(f"scale={scale!r} must be in (0, 1] (depth resolution factor)")
    size = None
    if scale < 1.0:
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        sx, sy = size[0] / w, size[1] / h
        h, w = size[1], size[0]
    if max_blur_px is not None:
        max_blur_px = float(max_blur_px)
        if not (math.isfinite(max_blur_px) and max_blur_px >= 0):
            raise StackError(f"max_blur_px={max_blur_px!r} must be a finite number of pixels >= 0")
        if size is not None:
            max_blur_px *= min(sx, sy)
    return (h, w), size, max_blur_px


def _scaled_transforms(transforms, z: int, frames, size):
    """``transforms`` checked, and mapped between the downscaled pixel grids with ``size``."""
    if transforms is None:
        return None
    transforms = np.asarray(transforms, dtype=np.float64)
    if transforms.shape != (z, 2, 3) or not np.all(np.isfinite(transforms)):
        raise StackError(f"transforms must be a finite (Z, 2, 3) array for Z={z} slices "
                         f"(AlignmentResult.transforms), got shape {transforms.shape}")
    if size is not None:
        h, w = frames.shape[1], frames.shape[2]
        sx, sy = size[0] / w, size[1] / h
        # the same maps between downscaled pixel grids (pixel centres at (i + 0.5) / s)
        d = np.diag([sx, sy, 1.0])
        d[:2, 2] = 0.5 * np.array([sx, sy]) - 0.5
        full = np.concatenate([transforms, np.tile([[[0.0, 0.0, 1.0]]], (z, 1, 1))], 1)
        transforms = (d @ full @ np.linalg.inv(d))[:, :2, :]
    return transforms


def _plan(stack, lens_positions_dpt, m: MeasureOptions, f: FillOptions, transforms, scale,
          max_blur_px, color) -> _Plan:
    """Check every argument of :func:`depth_from_focus` and resolve its defaults."""
    frames = _frames_of(stack)
    z = frames.shape[0]
    (h, w), size, max_blur_px = _scaled_size(frames, scale, max_blur_px)
    window = default_window(h, w, max_blur_px) if m.window is None else m.window
    if not isinstance(window, int | np.integer) or window < 1 or window % 2 == 0:
        raise StackError(f"window={window!r} must be a positive odd integer (pixels)")
    if m.interpolate not in ("gaussian", "parabolic", "none"):
        raise StackError(f"interpolate={m.interpolate!r} unknown: use 'gaussian', 'parabolic' "
                         "or 'none'")
    if m.aggregate not in ("box", "guided"):
        raise StackError(f"aggregate={m.aggregate!r} unknown: use 'box' or 'guided'")
    if f.regularize not in REGULARIZERS:
        raise StackError(f"regularize={f.regularize!r} unknown: choose one of {REGULARIZERS}")
    if lens_positions_dpt is None and hasattr(stack, "lens_positions_dpt"):
        lens_positions_dpt = stack.lens_positions_dpt()
    if color is None:
        color = getattr(stack, "color", None) or (
            "linear" if frames.dtype == np.float32 else "srgb")
    if color not in ("srgb", "linear"):
        raise StackError(f"color={color!r} unknown: use 'srgb' or 'linear'")
    white = linear_white(frames) if color == "linear" and frames.dtype == np.float32 else 1.0
    positions, units = _check_positions(lens_positions_dpt, z)
    order = np.argsort(positions, kind="stable")
    transforms = _scaled_transforms(transforms, z, frames, size)
    fine_window = max(5, (window // 5) | 1) if m.fine_window is None else m.fine_window
    if not isinstance(fine_window, int | np.integer) or fine_window < 0 or (
            fine_window and fine_window % 2 == 0):
        raise StackError(f"fine_window={fine_window!r} must be 0 (off) or a positive odd "
                         "integer (pixels)")
    edge_snap = max(2, window // 2) if f.edge_snap is None else f.edge_snap
    if not isinstance(edge_snap, int | np.integer) or edge_snap < 0:
        raise StackError(f"edge_snap={edge_snap!r} must be 0 (off) or a positive integer (px)")
    return _Plan(
        frames, h, w, size,
        replace(m, window=window, fine_window=fine_window),
        replace(f, regularize="fgs" if f.regularize == "auto" else f.regularize,
                edge_snap=edge_snap),
        color, white, positions, units, order, positions[order], transforms, max_blur_px,
        smooth_z=_smooths_z(m.z_smooth, positions, max_blur_px),
        # the fine window may thin a near object by half its width where it straddles the
        # edge; that is a net gain only against a main window at least three times wider
        use_fine=bool(fine_window and 3 * fine_window <= window and units == "dpt" and z >= 3
                      and m.aggregate == "box"),
        # on small images (window below 13 px, under ~480 px) the band is much of the object
        use_snap=bool(edge_snap and z >= 3 and window >= _SNAP_MIN_WINDOW),
    )


#: The blur growth of one slice step (pixels of blur radius) from which the focus curves are
#: not smoothed along the sweep: the reach of the 3x3 Laplacian the measures are made of.
Z_SMOOTH_MAX_STEP_PX = 1.0


def smooths_along_sweep(positions_dpt, max_blur_px: float | None) -> bool:
    """Whether :func:`depth_from_focus` smooths each focus curve [1, 2, 1] / 4 along a sweep
    at ``positions_dpt`` ((Z,) dioptres, any order) whose largest blur radius is
    ``max_blur_px`` (pixels of the depth maps; None: not known).

    The smoothing assumes that neighbouring slices measure nearly the same blur, so that
    averaging them steadies a broad focus curve against noise. That holds while one step
    blurs by less than the measure's own stencil reaches (:data:`Z_SMOOTH_MAX_STEP_PX`, the
    3x3 Laplacian's one pixel). Where the median step blurs by that much or more (a sparse
    sweep: 4 or 8 slices at 960 x 640 on the bench's optics), a slice's neighbours show
    detail its stencil no longer sees, the focus curve is about a slice wide, and the
    smoothing flattens each peak into slices a blur step away: it lowers the peak's
    contrast against the sweep, hence the confidence the fill gives the measured depth.
    The step's blur is ``max_blur_px`` times the median step over the sweep's span, in
    dioptres (a thin lens blurs in proportion to the dioptres of defocus)."""
    ps = np.sort(np.asarray(positions_dpt, np.float64).reshape(-1))
    if ps.size < 3:
        return False
    if max_blur_px is None or not math.isfinite(max_blur_px) or max_blur_px <= 0:
        return True
    span = float(ps[-1] - ps[0])
    if not span > 0:
        return True
    step_blur_px = float(max_blur_px) * float(np.median(np.diff(ps))) / span
    return step_blur_px < Z_SMOOTH_MAX_STEP_PX


def _smooths_z(z_smooth, positions, max_blur_px) -> bool:
    """``MeasureOptions.z_smooth`` resolved for a sweep (see there)."""
    if z_smooth is None:
        return smooths_along_sweep(positions, max_blur_px)
    if not isinstance(z_smooth, bool | np.bool_):
        raise StackError(f"z_smooth={z_smooth!r} must be True, False or None (by the sweep's "
                         "blur per step)")
    return bool(z_smooth) and np.asarray(positions).size >= 3


def _scan_stack(plan: _Plan, clipped_union: dict) -> dict:
    """The streamed scan of the focus measures (:func:`_scan`), with ``guide`` encoded; a
    second, guided pass with ``aggregate="guided"``."""
    m = plan.measure
    linear = plan.color == "linear"
    own = {"size": plan.size, "fine_window": m.fine_window if plan.use_fine else None,
           "colour": plan.use_snap, "linear": linear, "white": plan.white}
    # the first and last slices, measured first for the noise levelling, and once only
    ends = {int(src): _slice_measures(plan.frames[src], m.measure, m.window, **own)
            for src in plan.order[[0, -1]]} if _levels_noise(plan) else {}
    levelling = _noise_levelling(plan, ends)
    scan = _scan(_sorted_measures(plan.frames, plan.order, m.measure, m.window, plan.transforms,
                                  plan.smooth_z, clipped_union=clipped_union, ready=ends, **own),
                 plan.h, plan.w, levelling=levelling, defocus=_defocused_peaks(plan))
    scan["guide"] = _guide_of(scan["guide"], plan.white)
    if m.aggregate == "guided" and plan.z > 1:
        # Second pass: aggregate the pointwise measure with a guided filter steered by the
        # first pass's all-in-focus luminance, so a sharp foreground edge does not lend its
        # contrast to the background pixels inside the window (the "fattening" of box
        # windows at depth edges).
        radius = max(1, m.window // 2)
        gf = cv2.ximgproc.createGuidedFilter(scan["guide"], radius, float(m.guide_eps))
        scan = _scan(_sorted_measures(plan.frames, plan.order, m.measure, m.window,
                                      plan.transforms, plan.smooth_z, guided=gf, size=plan.size,
                                      colour=plan.use_snap, linear=linear, white=plan.white),
                     plan.h, plan.w, defocus=_defocused_peaks(plan))
        scan["guide"] = _guide_of(scan["guide"], plan.white)
    return scan


@dataclass
class _Unreliable:
    """Pixels whose measured peak is no evidence of their own focus."""

    glare: np.ndarray | None  # reached by a clipped highlight's bloom
    glare_cores: list  # ((rows, cols), rank): highlights, at their own focus
    always_clipped: np.ndarray | None  # clipped in every slice
    clipped: np.ndarray | None = None  # clipped in some slice (the union)
    truncated: np.ndarray | None = None  # unseen by some slices, and a weak peak
    contested: np.ndarray | None = None  # near side of an edge, by colour the far side's
    indistinct: np.ndarray | None = None  # near side of an edge, in colour within noise of far


def _measured_depth(plan: _Plan, scan: dict, clipped_union: dict, extra: dict,
                    coverage=None):
    """(raw sub-slice depth, its confidence, noise floor, _Unreliable): the peak of every
    pixel's focus curve, with no confidence where the peak is no evidence (a peak outside the
    slice's view, a weak peak of a curve some slices did not sample, a highlight's bloom, a
    pixel clipped in every slice). ``coverage``: the caller's :func:`_coverage` maps, or None
    to make them."""
    m = plan.measure
    raw, confidence, noise_floor = _peak_depth(scan, plan.x_sorted, m.interpolate, m.measure,
                                               window=m.window, guide=scan["guide"],
                                               defocused=scan.get("defocused"))
    if scan.get("defocused") is not None:
        extra["defocused_peak_fraction"] = float(np.mean(scan["defocused"][0]))
    if coverage is None:
        coverage = _coverage(plan.transforms, plan.order, (plan.h, plan.w))
    unseen = _unseen_peaks(scan["best_idx"], coverage)
    defocused = scan.get("defocused")
    moved = defocused is not None and bool(defocused[0].any())
    # each pixel's peak slice: where a peak moved, the slice it moved to
    focus_rank = np.where(defocused[0], defocused[1], scan["best_idx"]) if moved \
        else scan["best_idx"]
    if moved:
        # a peak that moved counts only where the slice it moved to sees the pixel too
        moved_unseen = _unseen_peaks(focus_rank, coverage)
        if moved_unseen is not None:
            unseen = moved_unseen if unseen is None else unseen | moved_unseen
    if unseen is not None:
        confidence[unseen] = 0.0
        extra["unseen_peak_fraction"] = float(unseen.mean())
    glare, glare_cores = None, []
    # (the glow's reach is judged in the slice each pixel's depth comes from)
    found = _highlight_reach(clipped_union, scan["best_idx"], m.window, plan.max_blur_px,
                             slices=plan.z, x_sorted=plan.x_sorted, focus_rank=focus_rank)
    if found is not None:
        glare, glare_cores = found
        confidence[glare] = 0.0
        extra["highlight_fraction"] = float(glare.mean())
    # a pixel clipped in every slice reads the same in all of them: it holds no focus
    # information of its own (its measure is its neighbours' rim), so its depth comes from
    # the fill and it is no surface a halo may spread from
    always_clipped = _always_clipped(clipped_union, plan.z, (plan.h, plan.w))
    if always_clipped is not None:
        confidence[always_clipped] = 0.0
        extra["always_clipped_fraction"] = float(always_clipped.mean())
    if plan.z > 1:
        # a pixel whose own neighbourhood, in every slice, varies less than defocus leaves a
        # typical pixel of its brightness (the support measure's noise floor) shows no detail
        # of its own anywhere (crushed shadows, a flat render): its focus curve is its
        # window's other pixels', down to the defocused glow of a bright neighbour spreading
        # over it (a black surface beside a highlight), so its depth comes from the fill
        scan["support_floor"] = _support_floor(scan)
        featureless = scan["support_best"] < scan["support_floor"]
        confidence[featureless] = 0.0
        extra["featureless_fraction"] = float(featureless.mean())
    truncated = _truncated_curves(coverage, plan.z, confidence,
                                  plan.fill.min_weight_confidence)
    if truncated is not None:
        confidence[truncated] = 0.0
        extra["truncated_fraction"] = float(truncated.mean())
    return raw, confidence, noise_floor, _Unreliable(glare, glare_cores, always_clipped,
                                                     clipped_union.get("mask"), truncated)


def _support_floor(scan: dict) -> np.ndarray:
    """(H, W) float32: the support measure's noise floor at each pixel's brightness (that of
    its ``SUPPORT_WINDOW`` neighbourhood in the sharpest slice, :func:`_noise_floor_map`)."""
    seen = cv2.boxFilter(scan["guide"], cv2.CV_32F, (SUPPORT_WINDOW, SUPPORT_WINDOW),
                         borderType=cv2.BORDER_REFLECT)
    return _noise_floor_map(scan["support_lowest"], seen)


def _filled(plan: _Plan, raw, confidence, guide, unreliable: _Unreliable) -> np.ndarray:
    """The regularised (filled-in) depth of every pixel (step 4)."""
    f, z = plan.fill, plan.z
    glare = unreliable.glare
    fill_guide = guide
    if glare is not None:
        # the guide shows each highlight as an island of strong edges, which would keep
        # its own (meaningless) depth through the edge-aware fill: smooth it there
        sigma = max(1.0, plan.measure.window / 2.0)
        fill_guide = np.where(glare, cv2.GaussianBlur(guide, (0, 0), sigma), guide)
    fill_guide = _exposure_normalised(fill_guide)  # (once for both passes below)
    options = {"smoothness": f.smoothness, "sigma_color": f.sigma_color,
               "min_weight_confidence": f.min_weight_confidence,
               "unweighted": unreliable.truncated}
    filled = _regularize(raw, confidence, fill_guide, f.regularize, **options)
    if f.regularize == "fgs" and plan.use_fine:
        # Second pass, steered by depth too: at the rim of a near object the guide (the
        # sharpest slice) shows the background seen through the defocused rim, so the
        # first pass fills the rim's weak-confidence pixels with the background's depth.
        # The depth channel (confident raw depth, the first fill elsewhere) has its step
        # at the object's edge, and the fill stops there. It helps only where the window
        # is large enough for the fine one (bench_depth_align), so it runs only with the
        # fine window.
        levels = min(_DEPTH_GUIDE_LEVELS_PER_SLICE, 255.0 / (z - 1))
        steer = np.where(confidence >= f.min_weight_confidence, raw, filled)
        steer8 = np.clip(fractional_rank(steer, plan.x_sorted) * levels + 0.5, 0,
                         255).astype(np.uint8)
        # (and a plane through each pixel's voters, not their mean, but at the pixels whose
        # peak is no evidence: _planar_fill)
        masks = [m for m in (unreliable.truncated, glare, unreliable.always_clipped)
                 if m is not None]
        flat = np.logical_or.reduce(masks) if masks else None
        spacing = float(np.median(np.diff(plan.x_sorted)))
        filled = _regularize(raw, confidence, fill_guide, f.regularize, **options,
                             depth_guide=steer8, planar=(flat, spacing))
    return filled


def _take_fine(plan: _Plan, scan: dict, depth, confidence, unreliable: _Unreliable,
               extra: dict) -> None:
    """The fine window's depth where it overrides the regularised one (in place)."""
    m = plan.measure
    fine_raw, fine_conf, _ = _peak_depth(scan["fine"], plan.x_sorted, m.interpolate, m.measure)
    if unreliable.glare is not None:
        fine_conf[unreliable.glare] = 0.0
    if unreliable.always_clipped is not None:
        fine_conf[unreliable.always_clipped] = 0.0
    farther, nearer, value = _fine_overrides(
        depth, fine_raw, fine_conf >= plan.fill.fine_confidence, plan.x_sorted, m.window,
        m.fine_window)
    take = farther | nearer
    depth[take] = value[take]
    np.maximum(confidence, np.where(take, fine_conf, 0), out=confidence)
    extra["fine_window"] = int(m.fine_window)
    extra["fine_fraction"] = float(take.mean())
    extra["fine_farther_fraction"] = float(farther.mean())
    extra["fine_nearer_fraction"] = float(nearer.mean())


def _indistinct(s, colours, bands, noise, radius: int) -> np.ndarray:
    """(H, W) bool: the near-side pixels of the snapping band whose colour is within the noise
    of the far side beside them, so nothing in the picture shows that they are the near
    surface.

    ``s`` is the sorted-slice depth (after snapping), ``colours`` the uint8 (H, W, C) colours
    of the slice focused at the nearest depth around each band pixel
    (:func:`_near_focus_colours`), ``bands`` :func:`_snap_band` of the depth before snapping,
    ``noise`` the colours' per-channel noise deviation (:func:`_colour_noise`). The far side
    is the band's pixels at or beyond the local mid-depth within ``radius`` px (at least
    three: a mean of fewer is noise itself). A pixel is indistinct when its squared
    difference from their mean colour, in the variances noise gives that difference (the
    pixel's and the mean's) summed over the channels, is below three standard deviations
    above that sum's mean for noise alone (chi-square, one degree per channel: as for
    ``SUPPORT_RATIO``).

    Such a pixel beside a depth edge got its near depth from the edge's contrast in its
    focus windows, not from its own detail: in a dark or smooth far region the fill spreads
    the near depth a few pixels over it, and edge snapping's votes, which compare it with
    its neighbours' colours, find neighbours that are near by the same error. As a halo
    source it would widen the near object's halo-free zone over background that shows no
    halo: its light does not differ from the background's above the noise."""
    near, far, band = bands
    mid = cv2.addWeighted(near, 0.5, far, 0.5, 0.0)
    far_side = ((s <= mid) & band).astype(np.float32)
    out = np.zeros(s.shape, bool)
    cand = np.flatnonzero(band & (s > mid))
    if cand.size == 0:
        return out
    c = colours.astype(np.float32)
    nch = 1 if c.ndim == 2 else c.shape[2]
    box = (2 * radius + 1, 2 * radius + 1)
    count = cv2.boxFilter(far_side, -1, box, normalize=False).reshape(-1)[cand]
    weighted = c * (far_side[..., None] if nch > 1 else far_side)
    sums = cv2.boxFilter(weighted, -1, box, normalize=False).reshape(-1, nch)[cand]
    count = np.maximum(count, 1.0)
    diff = c.reshape(-1, nch)[cand] - sums / count[:, None]
    # the noise of the difference: the pixel's and the mean's (at least the variance of
    # 8-bit rounding, a twelfth of a level squared)
    variance = np.maximum(np.asarray(noise, np.float32) ** 2, np.float32(1.0 / 12.0))
    z2 = (diff * diff / variance).sum(axis=1) / (1.0 + 1.0 / count)
    threshold = nch + 3.0 * math.sqrt(2.0 * nch)
    out.reshape(-1)[cand] = (count >= 3) & (z2 < threshold)
    return out


def _snapped(plan: _Plan, scan: dict, depth, guide, extra: dict):
    """(``depth`` after the colour-guided edge snapping (step 5, :func:`_edge_snap`), its
    colours in the band taken from the slice focused at the nearest depth around each pixel
    (:func:`_near_focus_colours`); the contested pixels and the indistinct ones
    (:func:`_indistinct`), (H, W) bool each, or None for a grey stack)."""
    edge_snap = int(plan.fill.edge_snap)
    joint = scan["colour_guide"]
    joint = _joint8(guide if joint is None else joint)
    s = fractional_rank(depth, plan.x_sorted).astype(np.float32)
    bands = _snap_band(s, edge_snap)
    if scan["colour_guide"] is not None:
        joint = _near_focus_colours(plan, joint, bands, extra)
    colours = joint
    joint = _exposure_normalised(joint)
    snapped, band, contested = _edge_snap(s, joint, edge_snap, max(1, edge_snap // 4),
                                          bands=bands)
    extra["edge_snap"] = edge_snap
    extra["edge_band_fraction"] = float(band.mean())
    indistinct = None
    if scan["colour_guide"] is None:
        contested = None  # a grey stack's vote read the sharpest slice, not the near focus
    else:
        extra["edge_contested_fraction"] = float(contested.mean())
        noise = _stack_colour_noise(plan) if band.any() else None
        if noise is not None:
            # the far side within the fine window's width: past the pixels that window may
            # have fattened (its half-width and one: see _fine_overrides)
            radius = int(plan.measure.fine_window) or SUPPORT_WINDOW + 2
            indistinct = _indistinct(snapped, colours, bands, noise, radius)
            extra["edge_indistinct_fraction"] = float(indistinct.mean())
            extra["colour_noise"] = [round(float(v), 3) for v in noise]
    depth = position_at_rank(snapped, plan.x_sorted).astype(np.float32)
    return depth, contested, indistinct


def _near_focus_colours(plan: _Plan, joint: np.ndarray, bands, extra: dict) -> np.ndarray:
    """The colours edge snapping places a depth edge by: ``joint`` (uint8 RGB, each pixel's
    sharpest slice) with every pixel of the snapping band taken instead from the slice focused
    at the nearest depth around it (``bands``: :func:`_snap_band` of the sorted-slice
    depth).

    An occluding edge is where that slice shows it. There the near surface is in focus and
    nothing spills over it: its rim is sharp and the far surface beside it is blurred only by
    its own defocus. In a slice focused on the far surface the near one is defocused: its blur
    spreads over the far surface, and the far surface shows through its rim (thin-lens
    occlusion), so the sharpest-slice colours of a near object's rim (whose depth the window
    may already give to the far surface) look like the far side's. Each slice is read only
    over the box of the band pixels it serves."""
    near, _, band = bands
    if not band.any():
        return joint
    rank = np.clip(np.rint(near), 0, plan.z - 1).astype(np.int32)
    out = joint.copy()
    ranks = np.unique(rank[band])
    for r in ranks:
        served = band & (rank == r)
        ys, xs = np.flatnonzero(served.any(axis=1)), np.flatnonzero(served.any(axis=0))
        y0, y1, x0, x1 = int(ys[0]), int(ys[-1]) + 1, int(xs[0]), int(xs[-1]) + 1
        rgb = _slice_colour_box(plan, int(plan.order[r]), (y0, y1, x0, x1))
        if rgb is None:  # a grey stack: the sharpest slice's luminance stays the guide
            return joint
        served = served[y0:y1, x0:x1]
        out[y0:y1, x0:x1][served] = rgb[served]
    extra["edge_snap_slices_read"] = int(ranks.size)
    return out


def _own_colour_box(plan: _Plan, src: int, box) -> np.ndarray | None:
    """Slice ``src``'s colour as the scan sees it (:func:`_colour_of` at the measures'
    resolution), in the slice's own geometry, over ``box`` = (y0, y1, x0, x1) of the grid at
    the measures' resolution; None for grey frames. Only the part of the frame the box covers
    is read: with an integer downscale its area averages are the whole frame's."""
    y0, y1, x0, x1 = box
    frame = plan.frames[src]
    if plan.size is None:
        crop = frame[y0:y1, x0:x1]
    else:
        n = frame.shape[0] // plan.h
        if n * plan.h == frame.shape[0] and n * plan.w == frame.shape[1]:
            crop = cv2.resize(frame[y0 * n : y1 * n, x0 * n : x1 * n], (x1 - x0, y1 - y0),
                              interpolation=cv2.INTER_AREA)
        else:
            crop = cv2.resize(frame, plan.size, interpolation=cv2.INTER_AREA)[y0:y1, x0:x1]
    return _colour_of(np.ascontiguousarray(crop), plan.white)


def _slice_colour_box(plan: _Plan, src: int, box) -> np.ndarray | None:
    """Slice ``src``'s colour as the scan sees it (:func:`_colour_of` at the measures'
    resolution, in the reference geometry) over ``box`` = (y0, y1, x0, x1) of the reference
    grid; None for grey frames. Only the part of the frame the box maps to is read: with an
    integer downscale its area averages are the whole frame's."""
    h, w = plan.h, plan.w
    y0, y1, x0, x1 = box
    m = None if plan.transforms is None else np.asarray(plan.transforms[src], np.float64)[:2]
    if m is None:
        sy0, sy1, sx0, sx1 = y0, y1, x0, x1
    else:
        # the slice pixels the box's corners map to, with the bilinear kernel's margin
        cx = np.array([x0, x1 - 1, x0, x1 - 1], np.float64)
        cy = np.array([y0, y0, y1 - 1, y1 - 1], np.float64)
        sx, sy = m[0, 0] * cx + m[0, 1] * cy + m[0, 2], m[1, 0] * cx + m[1, 1] * cy + m[1, 2]
        # (a box at the border of the reference may map wholly outside a magnified slice,
        # which sees its own edge there, replicated: the crop then keeps that edge)
        sy0 = min(max(0, int(np.floor(sy.min())) - 2), h - 1)
        sx0 = min(max(0, int(np.floor(sx.min())) - 2), w - 1)
        sy1 = max(min(h, int(np.ceil(sy.max())) + 3), sy0 + 1)
        sx1 = max(min(w, int(np.ceil(sx.max())) + 3), sx0 + 1)
    rgb = _own_colour_box(plan, src, (sy0, sy1, sx0, sx1))
    if rgb is None or m is None:
        return None if rgb is None else rgb[y0 - sy0 : y1 - sy0, x0 - sx0 : x1 - sx0]
    # reference pixel (x0 + i, y0 + j) samples the crop at m (x0 + i, y0 + j) - (sx0, sy0)
    shifted = m.copy()
    shifted[:, 2] += m[:, 0] * x0 + m[:, 1] * y0 - np.array([sx0, sy0], np.float64)
    return cv2.warpAffine(rgb, shifted, (x1 - x0, y1 - y0),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


def _final_depth(plan: _Plan, scan: dict, raw, confidence, unreliable: _Unreliable,
                 extra: dict) -> np.ndarray:
    """The depth of every pixel (steps 4-5): the measured depth where confident, blended
    into the fill elsewhere, refined by the fine window and edge snapping; highlights at
    their own focus."""
    guide, x_sorted = scan["guide"], plan.x_sorted
    if plan.z == 1 or not np.any(confidence > 0):
        depth = raw.copy()
        if not np.any(confidence > 0):
            # Nothing measurable: a constant depth (the middle of the sweep) is the honest answer.
            depth[...] = np.float32(np.median(x_sorted))
    else:
        filled = _filled(plan, raw, confidence, guide, unreliable)
        keep = np.clip(confidence / max(plan.fill.keep_confident, 1e-6), 0.0, 1.0)
        depth = (keep * raw + (1.0 - keep) * filled).astype(np.float32)
        lo, hi = float(x_sorted[0]), float(x_sorted[-1])
        np.clip(depth, lo, hi, out=depth)
        if plan.use_fine:
            _take_fine(plan, scan, depth, confidence, unreliable, extra)
        if plan.use_snap:
            depth, unreliable.contested, unreliable.indistinct = _snapped(plan, scan, depth,
                                                                          guide, extra)
    for core, rank in unreliable.glare_cores:
        # a highlight is sharpest where its clipped area is smallest: its own focus (a point
        # light can float in front of what surrounds it)
        depth[core] = np.float32(x_sorted[rank])
        confidence[core] = 1.0
    return depth


def _indices(plan: _Plan, depth) -> tuple[np.ndarray, np.ndarray]:
    """(index in the stack's own numbering, sorted index), fractional, float32."""
    z = plan.z
    sorted_index = fractional_rank(depth, plan.x_sorted).astype(np.float32) if z > 1 else \
        np.zeros((plan.h, plan.w), np.float32)
    steps = np.diff(plan.positions)
    if z == 1 or np.all(steps > 0):
        index = sorted_index
    elif np.all(steps < 0):
        index = (np.float32(z - 1) - sorted_index).astype(np.float32)
    else:
        index = plan.order[np.rint(sorted_index).astype(np.int64)].astype(np.float32)
    return index, sorted_index


def _supported(plan: _Plan, scan: dict, unreliable: _Unreliable, extra: dict) -> np.ndarray:
    """(H, W) bool: pixels whose own neighbourhood shows detail in the slice of their peak
    (see ``DepthResult.supported``)."""
    supported = np.zeros((plan.h, plan.w), bool)
    if plan.z > 1:
        supported = scan["support"] >= np.float32(SUPPORT_RATIO) * scan["support_floor"]
        # ... and its own neighbourhood is near its sharpest there: a pixel whose own detail
        # is much sharper in another slice had its peak from a neighbour's (fattening)
        supported &= scan["support"] >= np.float32(SUPPORT_SHARE) * scan["support_best"]
        if unreliable.contested is not None:
            # a near-side pixel of a depth edge whose colour, in the slice focused on the
            # near side, edge snapping's first vote gives to the far side: which surface it
            # shows is contested, so it is no evidence of the near one
            supported &= ~unreliable.contested
        if unreliable.indistinct is not None:
            # ... or nothing in its colour shows it is the near surface (_indistinct)
            supported &= ~unreliable.indistinct
        if unreliable.glare is not None:
            supported &= ~unreliable.glare
        if unreliable.always_clipped is not None:
            supported &= ~unreliable.always_clipped
        if unreliable.clipped is not None:
            # the support window of a pixel beside a clipped one measures that highlight's
            # rim, whose contrast clipping caps in focus: no evidence of the pixel's focus (its
            # reach: the window's half-width and the derivative stencil's pixel beyond it)
            reach = SUPPORT_WINDOW + 2
            square = np.ones((reach, reach), np.uint8)
            supported &= cv2.dilate(unreliable.clipped.view(np.uint8), square) == 0
        for core, _ in unreliable.glare_cores:
            supported[core] = True
        extra["supported_fraction"] = float(supported.mean())
    return supported


def _measured(plan: _Plan, raw, confidence, sorted_index, extra: dict) -> np.ndarray:
    """(H, W) bool: pixels whose final depth is their own measurement (see
    ``DepthResult.measured``). ``raw`` is the measured peak, ``confidence`` as the final
    depth left it (the fine window's and the highlights' raised), ``sorted_index`` the final
    depth in sorted-slice units."""
    if plan.z < 3:
        return np.ones((plan.h, plan.w), bool)
    raw_index = fractional_rank(raw, plan.x_sorted).astype(np.float32)
    carried = np.abs(sorted_index - raw_index) > np.float32(_FINE_MARGIN_SLICES)
    carried &= confidence < np.float32(0.5 * plan.fill.keep_confident)
    extra["carried_fraction"] = float(carried.mean())
    return ~carried


def depth_from_focus(
    stack,
    lens_positions_dpt=None,
    *,
    measure_options: MeasureOptions | None = None,
    fill_options: FillOptions | None = None,
    transforms=None,
    scale: float = 1.0,
    max_blur_px: float | None = None,
    color: str | None = None,
    min_used_fraction: float = 0.002,
    coverage=None,
    **options,
) -> DepthResult:
    """Depth of every pixel from the slice where it is sharpest.

    Parameters
    ----------
    stack : (Z, H, W) or (Z, H, W, C) array, uint8, uint16 or float32, or a ``FocalStack``
        Slices in any order: aligned (see :func:`focusd.pipeline.align.align_stack`), or
        unaligned together with ``transforms`` (more accurate).
    lens_positions_dpt : (Z,) array of float, optional
        Focus position of each slice in dioptres, any order and spacing, finite and distinct.
        Without it, depth is returned in slice-index units (``result.units == "slice_index"``).
    measure_options : MeasureOptions, optional
        The focus measure, its windows and the peak fit (defaults: :class:`MeasureOptions`).
    fill_options : FillOptions, optional
        The edge-aware fill, the fine window's overrides and edge snapping (defaults:
        :class:`FillOptions`).
    transforms : (Z, 2, 3) array, optional
        When given, ``stack`` is NOT aligned and ``transforms[i]`` maps reference pixel
        coordinates to slice ``i``'s (``AlignmentResult.transforms``). Each slice's focus
        measure is computed in its own geometry and then warped to the reference. This is
        more accurate than measuring on warped frames: interpolating an image smooths it by
        an amount that varies across the frame (and between slices with different scales),
        which modulates any sharpness measure; the measure itself is smooth and warps safely.
    scale : float
        Resolution factor in (0, 1]: each slice is area-downscaled by it as it is read (the
        stack is never copied), and every map of the result is
        ``(round(H * scale), round(W * scale))``. The default ``window`` follows the
        downscaled size, so the window covers the same part of the scene. Large frames
        lose little (the window is tens of pixels wide anyway) and the cost falls ~1/scale^2.
    max_blur_px : float, optional
        The largest blur radius the sweep produces, in pixels of ``stack`` (for a thin lens,
        ``A (S_near / S_far - 1) / pitch``): the default ``window`` is at least
        ``2 ceil(max_blur_px) + 1`` so that a defocused edge cannot fake a focus peak on a flat
        surface beside it (see :func:`default_window`).
    color : {"srgb", "linear"}, optional
        How the frames encode light (a ``FocalStack``'s ``color``; default: "srgb" for integer
        frames, "linear" for float32). The focus measure is taken in linear light
        (:func:`linear_luminance`), where defocus is a linear blur; the regulariser's guide is
        the frames' own luminance.
    min_used_fraction : float
        A slice is in ``slices_used`` when it is the confident peak of at least this fraction
        of the pixels.
    coverage : ((H', W'), (H', W')) pair of arrays, optional
        With ``transforms``, the lowest and highest sorted focus rank of the slices that see
        each pixel at the result's resolution (:func:`focusd.pipeline.align.coverage_rank` of
        the transforms, any real or integer dtype), when the caller has them already; made
        from ``transforms`` otherwise.
    **options
        Fields of :class:`MeasureOptions` or :class:`FillOptions` by name, set on the one
        each belongs to (``window=15`` is ``measure_options=MeasureOptions(window=15)``).

    Returns
    -------
    DepthResult
    """
    m, f = _grouped_options(measure_options, fill_options, options)
    plan = _plan(stack, lens_positions_dpt, m, f, transforms, scale, max_blur_px, color)
    z = plan.z
    _check_coverage(coverage, plan)
    clipped_union: dict = {}
    scan = _scan_stack(plan, clipped_union)
    extra: dict = {}
    raw, confidence, noise_floor, unreliable = _measured_depth(plan, scan, clipped_union, extra,
                                                               coverage)
    depth = _final_depth(plan, scan, raw, confidence, unreliable, extra)
    index, sorted_index = _indices(plan, depth)
    supported = _supported(plan, scan, unreliable, extra)
    measured = _measured(plan, raw, confidence, sorted_index, extra)

    best_idx = scan["best_idx"].astype(np.intp)
    confident_peak = confidence > 0.1
    counts = np.bincount(best_idx[confident_peak], minlength=z)
    used_sorted = counts >= max(1, min_used_fraction * plan.h * plan.w)
    slices_used = np.zeros(z, dtype=bool)
    slices_used[plan.order] = used_sorted
    best = scan["best"]
    return DepthResult(
        depth=depth.astype(np.float32),
        confidence=confidence,
        index=np.ascontiguousarray(index, dtype=np.float32),
        sorted_index=sorted_index,
        peak_measure=np.where(np.isfinite(best), best, 0.0).astype(np.float32),
        raw_depth=raw.astype(np.float32),
        guide=scan["guide"],
        slices_used=slices_used,
        order=plan.order,
        positions=plan.positions,
        units=plan.units,
        measure=m.measure,
        window=int(plan.measure.window),
        regularize=plan.fill.regularize if z > 1 else "none",
        noise_floor=noise_floor,
        extra=extra,
        supported=supported,
        measured=measured,
    )


def sharpest_slice_composite(stack, index: np.ndarray) -> np.ndarray:
    """Each pixel from the slice nearest to ``index``: a quick all-in-focus preview.

    ``stack`` is ``(Z, H, W[, C])`` in any dtype; ``index`` is ``(H, W)`` fractional slice
    indices in the stack's own numbering (``DepthResult.index``). Returns ``(H, W[, C])`` in
    the stack's dtype. It has halos at depth edges; use the compositing module for final
    output.
    """
    frames = _frames_of(stack)
    index = np.asarray(index)
    if index.shape != frames.shape[1:3]:
        raise StackError(f"index has shape {index.shape}, expected {frames.shape[1:3]}")
    nearest = np.clip(np.rint(index), 0, frames.shape[0] - 1).astype(np.intp)
    if frames.ndim == 4:
        gathered = np.take_along_axis(frames, nearest[None, :, :, None], axis=0)
    else:
        gathered = np.take_along_axis(frames, nearest[None], axis=0)
    return gathered[0]
