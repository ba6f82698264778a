"""Compositing a focal stack from a per-pixel focus map (paper section 3.3).

Each pixel takes the two slices that bracket its requested focus position and blends them
linearly, except where the object's own in-focus position lies between those two slices: a
blend would then only add blur, so the slice nearer to the object is taken alone.

Focus positions may be given in any unit that is monotonic along the sweep (sensor distance
in mm, which makes the blend linear in S as the paper does; dioptres; or fractional slice
index for stacks without optics), as long as ``positions``, ``target`` and ``object_position``
use the same one. The stack is gathered pixel by pixel (two (H, W, C) gathers per output),
never converted to float as a whole.
"""

from __future__ import annotations

import functools
import math
import os
import threading
from collections import deque
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from focusd.pipeline.errors import StackError
from focusd.pipeline.optics import fractional_rank, sorted_lens_positions
from focusd.pipeline.threads import overlap_pays

__all__ = [
    "BracketPlan",
    "SELECTION_WINDOW",
    "bilinear_noise_gain",
    "bracket",
    "composite",
    "composite_from_plan",
    "composite_sharpest",
    "composite_target",
    "object_rank",
    "selection_luminance",
    "selection_temperature",
    "sharpest_candidates",
    "target_slices",
]

_MODES = ("interpolate", "nearest")


class BracketPlan:
    """Per-pixel slice choice: ``lower``/``upper`` (H, W) int32 slice indices in the stack's
    own order and ``weight`` (H, W) float32 in [0, 1] for the upper one."""

    __slots__ = ("lower", "upper", "weight")

    def __init__(self, lower: np.ndarray, upper: np.ndarray, weight: np.ndarray):
        self.lower, self.upper, self.weight = lower, upper, weight

    def effective_index(self, positions) -> np.ndarray:
        """Fractional focus position actually used per pixel, in the units of ``positions``."""
        p = np.asarray(positions, dtype=np.float64)
        return (p[self.lower] * (1 - self.weight) + p[self.upper] * self.weight).astype(np.float32)


def object_rank(positions, object_position) -> np.ndarray:
    """Fractional rank (0..Z-1, float32) of each pixel's in-focus position among the sorted
    slice positions; -1 / Z outside the stack's range. Constant for a stack, so callers that
    composite repeatedly compute it once and pass it to :func:`bracket`."""
    ps, _ = sorted_lens_positions(positions)
    o = np.asarray(object_position, dtype=np.float64)
    return fractional_rank(o, ps, left=-1.0, right=float(ps.size)).astype(np.float32)


def bracket(
    positions,
    target,
    *,
    object_position=None,
    object_rank_map=None,
    mode: str = "interpolate",
) -> BracketPlan:
    """Choose slices and weights for each pixel.

    Parameters
    ----------
    positions : (Z,) float
        Focus position of each slice (any order, distinct).
    target : (H, W) float
        Requested focus position per pixel; clamped to the stack's range.
    object_position : (H, W) float, optional
        Each pixel's own in-focus position (its depth, same units). Enables the
        "sharper than both" rule of section 3.3.
    object_rank_map : (H, W) float32, optional
        :func:`object_rank` of ``object_position``, precomputed (takes precedence).
    mode : "interpolate" | "nearest"
        Blend the bracketing pair, or quantise to the nearest slice.
    """
    if mode not in _MODES:
        raise StackError(f"mode must be one of {', '.join(_MODES)}; got {mode!r}")
    ps, order = sorted_lens_positions(positions)
    t = np.asarray(target, dtype=np.float64)
    if t.ndim != 2:
        raise StackError(f"target must be an (H, W) map, got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise StackError("target must be finite everywhere")
    z = ps.size
    if z == 1:
        zeros = np.zeros(t.shape, np.int32)
        return BracketPlan(zeros, zeros, np.zeros(t.shape, np.float32))
    use_object = mode != "nearest" and (object_position is not None or object_rank_map is not None)
    if use_object:
        if object_rank_map is None:
            if np.shape(object_position) != t.shape:
                raise StackError(
                    f"object_position shape {np.shape(object_position)} does not match target {t.shape}"
                )
            object_rank_map = object_rank(positions, object_position)
        elif np.shape(object_rank_map) != t.shape:
            raise StackError(f"object_rank_map shape does not match target {t.shape}")
        o_all = np.asarray(object_rank_map, np.float32).ravel()
    order32 = order.astype(np.int32)
    t_all = t.ravel()
    n = t_all.size
    lower = np.empty(n, np.int32)
    upper = np.empty(n, np.int32)
    weight = np.empty(n, np.float32)
    block = 1 << 20  # pixels per block: temporaries stay in cache
    for a in range(0, n, block):
        b = min(a + block, n)
        lower[a:b], upper[a:b], weight[a:b] = _bracket_block(
            ps, order32, t_all[a:b], o_all[a:b] if use_object else None, mode
        )
    shape = t.shape
    return BracketPlan(lower.reshape(shape), upper.reshape(shape), weight.reshape(shape))


def _bracket_block(ps, order32, t, o, mode):
    """Bracket one block: ``t`` (n,) float64 targets, ``o`` (n,) float32 object ranks or None.
    Returns (lower, upper) int32 stack indices and the upper slice's float32 weight."""
    z = ps.size
    if z == 1:
        zeros = np.zeros(t.shape, np.int32)
        return zeros, zeros, np.zeros(t.shape, np.float32)
    # fractional rank of the target among the sorted positions (linear between slices)
    frac = fractional_rank(t, ps).astype(np.float32)
    j = frac.astype(np.int32)
    np.minimum(j, z - 2, out=j)
    w = frac
    w -= j
    if mode == "nearest":
        w = (w >= 0.5).astype(np.float32)
    elif o is not None:
        # the object's own rank inside [j, j+1] means it is focused between the two
        # slices (interpolation is monotonic, so comparing ranks is comparing positions)
        o_in = o - j
        inside = (o_in >= 0) & (o_in <= 1) & (w > 0) & (w < 1)
        w[inside] = o_in[inside] > 0.5
    return order32[j], order32[j + 1], w


def _row_block(width: int) -> int:
    """Rows per block of about a megapixel (temporaries stay small and warm in cache)."""
    return max(1, (1 << 20) // max(width, 1))


def _target_rows(target, shape):
    if callable(target):
        return target
    t = np.asarray(target)
    if t.shape != shape:
        raise StackError(f"target shape {t.shape} does not match the frames' {shape}")
    return lambda y0, y1: t[y0:y1]


def composite_target(
    frames,
    positions,
    target,
    *,
    object_rank_map=None,
    mode: str = "interpolate",
    out_dtype="float32",
) -> np.ndarray:
    """Bracket and gather a block of rows at a time: the same image as
    ``composite_from_plan(frames, bracket(positions, target, ...))`` without the image-sized
    plan (two int32 and one float32 map) or a float64 copy of the target.

    Parameters
    ----------
    frames : (Z, H, W[, C]) uint8/uint16/float32
    positions : (Z,) float, focus position of each slice (any order, distinct).
    target : (H, W) float map, or a callable ``target(y0, y1) -> (y1 - y0, W)`` float rows
        (lets a caller produce the requested focus block by block, e.g. by upsampling).
    object_rank_map : (H, W) float32 :func:`object_rank` map, optional (section 3.3's rule).
    mode, out_dtype : as for :func:`bracket` and :func:`composite_from_plan`.
    """
    if mode not in _MODES:
        raise StackError(f"mode must be one of {', '.join(_MODES)}; got {mode!r}")
    f, ps, order = _frames_and_positions(frames, positions, out_dtype)
    z, h, w = f.shape[:3]
    rows_of = _target_rows(target, (h, w))
    use_object = mode != "nearest" and object_rank_map is not None
    if use_object and np.shape(object_rank_map) != (h, w):
        raise StackError(f"object_rank_map shape does not match the frames' {(h, w)}")
    order32 = order.astype(np.int32)
    hw = h * w
    flat = f.reshape(z * hw, -1)  # a view: (Z*H*W, C)
    keep_input = out_dtype == "input" and f.dtype != np.float32
    out = np.empty((hw, flat.shape[1]), f.dtype if keep_input else np.float32)

    def bracket_and_gather(y0, t, o):
        lower, upper, weight = _bracket_block(ps, order32, t, o, mode)
        _gather(flat, hw, y0 * w, lower, upper, weight, out, keep_input, f.dtype)

    # Blocks of rows go to GATHER_THREADS workers (numpy's gathers and arithmetic release the
    # GIL; each block writes its own rows of ``out``); the target rows are read here, in
    # order, so a callable target needs no locking. At most 2 blocks per worker are in
    # flight: the temporaries stay O(block).
    rows = max(1, _GATHER_BLOCK_PX // max(w, 1))
    with ThreadPoolExecutor(max_workers=GATHER_THREADS) as pool:
        pending: deque = deque()
        for y0 in range(0, h, rows):
            y1 = min(y0 + rows, h)
            t = _finite_rows(rows_of(y0, y1), y1 - y0, w)
            o = object_rank_map[y0:y1].ravel() if use_object else None
            pending.append(pool.submit(bracket_and_gather, y0, t, o))
            while len(pending) > 2 * GATHER_THREADS:
                pending.popleft().result()
        while pending:
            pending.popleft().result()
    return out.reshape((h, w) if f.ndim == 3 else (h, w, flat.shape[1]))


#: Worker threads of :func:`composite_target` (the Raspberry Pi 4 and 5 have four cores).
GATHER_THREADS = max(1, min(4, os.cpu_count() or 1))
#: Pixels per block of :func:`composite_target`: small enough that a 960x640 frame splits
#: over the workers.
_GATHER_BLOCK_PX = 1 << 17


def target_slices(positions, target, shape, *, object_rank_map=None, mode="interpolate"):
    """(Z,) bool in the stack's order: the slices :func:`composite_target` would read for
    ``target`` (an upper slice only where its weight is positive)."""
    ps, order = sorted_lens_positions(positions)
    h, w = shape
    rows_of = _target_rows(target, (h, w))
    use_object = mode != "nearest" and object_rank_map is not None
    order32 = order.astype(np.int32)

    def read(t, o):
        lower, upper, weight = _bracket_block(ps, order32, t, o, mode)
        return (np.bincount(lower, minlength=ps.size) > 0) | (
            np.bincount(upper[weight > 0], minlength=ps.size) > 0)

    def blocks(rows: int):
        for y0 in range(0, h, rows):
            y1 = min(y0 + rows, h)
            t = _finite_rows(rows_of(y0, y1), y1 - y0, w)
            yield t, object_rank_map[y0:y1].ravel() if use_object else None

    needed = np.zeros(ps.size, bool)
    if not overlap_pays(h * w):
        for t, o in blocks(_row_block(w)):
            needed |= read(t, o)
        return needed
    # as composite_target does: the target rows are read here, in order, and bracketed by
    # the workers, at most 2 blocks per worker in flight
    with ThreadPoolExecutor(max_workers=GATHER_THREADS) as pool:
        pending: deque = deque()
        for t, o in blocks(max(1, _GATHER_BLOCK_PX // max(w, 1))):
            pending.append(pool.submit(read, t, o))
            while len(pending) > 2 * GATHER_THREADS:
                needed |= pending.popleft().result()
        while pending:
            needed |= pending.popleft().result()
    return needed


def _finite_rows(rows, n_rows: int, width: int) -> np.ndarray:
    t = np.asarray(rows, dtype=np.float64).ravel()
    if t.size != n_rows * width:
        raise StackError(f"target rows have {t.size} values, expected {n_rows * width}")
    if not np.all(np.isfinite(t)):
        raise StackError("target must be finite everywhere")
    return t


def _check_frames(frames, out_dtype) -> np.ndarray:
    f = np.asarray(frames)
    if f.ndim not in (3, 4):
        raise StackError(f"frames must be (Z, H, W) or (Z, H, W, C), got shape {f.shape}")
    if out_dtype not in ("float32", "input"):
        raise StackError(f"out_dtype must be 'float32' or 'input', got {out_dtype!r}")
    return f


def _gather(flat, hw, a, lower_idx, upper_idx, wt, out, keep_input, dtype) -> None:
    """Blend pixels ``a .. a + n`` of the output from their two slices into ``out``."""
    b = a + lower_idx.size
    pixel = np.arange(a, b, dtype=np.int64)
    lower = np.take(flat, lower_idx.astype(np.int64) * hw + pixel, axis=0)
    lower = lower.astype(np.float32)
    if np.any(wt > 0):
        upper = np.take(flat, upper_idx.astype(np.int64) * hw + pixel, axis=0)
        upper = upper.astype(np.float32)
        upper -= lower
        upper *= wt[:, None]
        lower += upper
    if keep_input:
        info = np.iinfo(dtype)
        np.rint(lower, out=lower)
        np.clip(lower, info.min, info.max, out=lower)
    out[a:b] = lower


def composite_from_plan(frames, plan: BracketPlan, *, out_dtype="float32") -> np.ndarray:
    """Gather and blend. ``frames`` (Z, H, W, C) or (Z, H, W) uint8/uint16/float32.

    Returns (H, W, C) (or (H, W)) float32 in the frames' value scale (0..255 for uint8), or
    the frames' dtype (rounded and clipped) with ``out_dtype="input"``.
    """
    f = _check_frames(frames, out_dtype)
    if plan.lower.shape != f.shape[1:3]:
        raise StackError(f"plan shape {plan.lower.shape} does not match frames {f.shape[1:3]}")
    h, w = plan.lower.shape
    hw = h * w
    flat = f.reshape(f.shape[0] * hw, -1)  # a view: (Z*H*W, C)
    keep_input = out_dtype == "input" and f.dtype != np.float32
    out = np.empty((hw, flat.shape[1]), f.dtype if keep_input else np.float32)
    lower_all, upper_all = plan.lower.ravel(), plan.upper.ravel()
    weight_all = plan.weight.ravel()
    # nothing stack-sized is ever allocated
    block = _row_block(w) * w
    for a in range(0, hw, block):
        b = min(a + block, hw)
        _gather(
            flat, hw, a, lower_all[a:b], upper_all[a:b], weight_all[a:b], out, keep_input, f.dtype
        )
    return out.reshape((h, w) if f.ndim == 3 else (h, w, flat.shape[1]))


def composite(
    frames,
    positions,
    target,
    *,
    object_position=None,
    mode: str = "interpolate",
    out_dtype="float32",
) -> np.ndarray:
    """Composite ``frames`` (Z, H, W[, C]) at per-pixel focus ``target`` (H, W); see
    :func:`bracket` and :func:`composite_from_plan`."""
    f = np.asarray(frames)
    if f.ndim not in (3, 4) or f.shape[0] != np.asarray(positions).size:
        raise StackError(
            f"frames shape {f.shape} needs one position per slice, got {np.asarray(positions).size}"
        )
    plan = bracket(positions, target, object_position=object_position, mode=mode)
    return composite_from_plan(f, plan, out_dtype=out_dtype)


#: Window (px) of the Laplacian energy :func:`composite_sharpest` weighs candidates by: the
#: phase pattern of a warp changes over hundreds of pixels, so a small window is enough, and
#: 5 x 5 steadies the measure against noise.
SELECTION_WINDOW = 5
#: Memory (bytes) :func:`composite_sharpest` may keep its first pass's measures (and the warps'
#: noise gains, when levelled) in, so that the next pass need not make them again (above it,
#: it does).
SELECTION_CACHE_BYTES = 256 << 20
#: Percentile over the image of each pixel's smallest candidate measure: the measure's noise
#: floor, the level of a pixel where nothing in the window has detail.
SELECTION_FLOOR_PERCENTILE = 20.0
#: Scale of :func:`selection_luminance`'s uint16 values (encoded luminance 1.0): the codes of
#: ``encoded_luminance(..., codes=True)``.
SELECTION_LUMINANCE_SCALE = 65535.0


def selection_luminance(frame: np.ndarray, transform, *, linear: bool,
                        white: float = 1.0) -> np.ndarray:
    """(H, W) uint16: a slice's sRGB-encoded luminance (:func:`focusd.pipeline.depth.
    encoded_luminance` of ``frame``, ``(H, W[, C])`` in its own geometry; 1.0 is
    :data:`SELECTION_LUMINANCE_SCALE`) warped bilinearly into the reference geometry by
    ``transform`` (2x3, reference pixel -> slice pixel; None: not resampled), what
    :func:`composite_sharpest` measures a slice's sharpness on (its ``luminance``).

    Bilinear, because its samples bound it: a cubic warp overshoots them beside a sharp
    edge by up to a tenth of the step, and on a stack whose slices are all in focus the
    selection then took that ringing, the interpolator's, for the sharpest detail (the
    composite keeps the cubic warp's values). What a bilinear warp softens it softens by the
    sub-pixel phase, as the cubic does, only more; its noise gain is known
    (:func:`composite_sharpest`'s ``transforms``)."""
    from focusd.pipeline.depth import encoded_luminance

    if transform is not None:
        h, w = frame.shape[:2]
        frame = cv2.warpAffine(frame, np.asarray(transform, np.float64)[:2], (w, h),
                               flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE).reshape(frame.shape)
    return encoded_luminance(frame, linear=linear, white=white, codes=True)


def _bilinear_gain_polynomial() -> np.ndarray:
    """(3, 3) ``c``: ``sum c[i, j] a**i b**j`` is the white-noise energy the selection's
    3x3 Laplacian reads after a bilinear warp at sub-pixel phase ``a`` (rows), ``b``
    (columns), relative to an unwarped slice's. The warped pixel is bilinear in (a, b), so
    the energy is biquadratic: three phases per axis fix it exactly."""
    from focusd.pipeline.depth import _LAPLACIAN_3X3

    lap = _LAPLACIAN_3X3.astype(np.float64)
    knots = np.array([0.0, 0.5, 1.0])
    energy = np.empty((3, 3))
    for i, a in enumerate(knots):
        for j, b in enumerate(knots):
            kernel = np.outer([1.0 - a, a], [1.0 - b, b])
            # (the Laplacian is symmetric: correlation and convolution give one energy)
            full = np.zeros((4, 4))
            for dy in range(3):
                for dx in range(3):
                    full[dy:dy + 2, dx:dx + 2] += lap[dy, dx] * kernel
            energy[i, j] = float((full ** 2).sum())
    powers = np.vander(knots, 3, increasing=True)  # rows [1, t, t^2]
    inverse = np.linalg.inv(powers)
    return inverse @ energy @ inverse.T / float((lap ** 2).sum())


_BILINEAR_GAIN = _bilinear_gain_polynomial()


def bilinear_noise_gain(transform, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 of ``shape``: the share of a slice's white-noise energy, under the 3x3
    Laplacian, that a bilinear warp by ``transform`` (2x3, reference pixel -> slice pixel)
    leaves at each reference pixel: 1 where the sample point is whole, least (0.09) at half
    a pixel in both axes, where the warp averages four pixels."""
    m = np.asarray(transform, np.float64)[:2]
    h, w = shape
    c = _BILINEAR_GAIN
    xs, ys = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
    if m[0, 1] == 0.0 and m[1, 0] == 0.0:  # no rotation or shear: the phases are separable
        b = m[0, 0] * xs + m[0, 2]
        a = m[1, 1] * ys + m[1, 2]
        b, a = b - np.floor(b), a - np.floor(a)
        rows = np.stack([np.ones_like(a), a, a * a], axis=1)  # (H, 3)
        cols = np.stack([np.ones_like(b), b, b * b], axis=0)  # (3, W)
        # (the (H, W) product in float32: half the time of float64's and its conversion)
        return (rows @ c).astype(np.float32) @ cols.astype(np.float32)

    def phase(per_x: float, per_y: float, offset: float) -> np.ndarray:
        # the fractional parts of the column and the row terms first (in float64), their
        # sum in float32: its fraction is then as exact as float32 holds a phase
        cols = per_x * xs
        cols -= np.floor(cols)
        rows = per_y * ys + offset
        rows -= np.floor(rows)
        p = np.add.outer(rows.astype(np.float32), cols.astype(np.float32))
        p -= np.floor(p)
        return p

    b, a = phase(m[0, 0], m[0, 1], m[0, 2]), phase(m[1, 0], m[1, 1], m[1, 2])
    c32 = c.astype(np.float32)
    # Horner in a of the row polynomials in b, in place
    gain = np.full((h, w), c32[2, 2], np.float32)
    gain *= b
    gain += c32[2, 1]
    gain *= b
    gain += c32[2, 0]
    term = np.empty_like(gain)
    for i in (1, 0):
        gain *= a
        np.multiply(b, c32[i, 2], out=term)
        term += c32[i, 1]
        term *= b
        term += c32[i, 0]
        gain += term
    return gain


def sharpest_candidates(positions, target, lower, upper):
    """(Z,) bool: the slices :func:`composite_sharpest` may read: those within
    ``[lower, upper]`` somewhere, and the slice nearest to ``target`` anywhere."""
    ps, order = sorted_lens_positions(positions)
    lo, hi = float(np.min(lower)), float(np.max(upper))
    needed = np.zeros(ps.size, bool)
    needed[order[(ps >= lo) & (ps <= hi)]] = True
    nearest = np.rint(fractional_rank(target, ps)).astype(np.int64)
    needed[order[np.flatnonzero(np.bincount(nearest.reshape(-1), minlength=ps.size))]] = True
    return needed


def selection_temperature(best, floor, window: int = SELECTION_WINDOW) -> np.ndarray:
    """How much a candidate's measure may fall short of the best before its weight drops by
    1/e: the standard deviation of the difference of two windowed Laplacian energies that
    differ by noise only.

    A box of ``window**2`` squared Laplacians of noise has mean ``floor`` (the noise floor)
    and variance ``2 floor**2 / n``; on detail of energy ``E`` the noise adds the cross term
    ``4 floor E / n``. The difference of two is ``sqrt(2)`` times wider. ``n`` is taken as
    ``window**2 / 4``, a wider spread than white noise gives: under this 3x3 Laplacian its
    neighbouring values correlate by only -0.31, and a 5x5 box has the spread of 19.1
    independent samples, not 6.25. With that value the independent scenes lost 0.1-0.25 dB
    (docs/presets.md, "What the remaining misses are made of"), and so did most of the
    simulator's, whose noise is white: where the candidates near a pixel's focus show the
    same detail, averaging them is worth more than that width allows (equal weights are the
    best estimate from equally sharp views). ``best`` (H, W) is each pixel's largest
    candidate measure; returns (H, W) float32."""
    n = max(1.0, window * window / 4.0)
    # (a noiseless flat stack's floor is 0: 1e-18, whose square float32 still holds, keeps
    # the spread above 0, and equal measures then weigh equally instead of 0 / 0)
    f = np.float32(max(float(floor), 1e-18))
    var = (2.0 / n) * f * f + (4.0 / n) * f * np.maximum(best, 0.0)
    return np.sqrt(2.0 * var).astype(np.float32)


def composite_sharpest(
    frames,
    positions,
    target,
    *,
    lower,
    upper,
    linear: bool = False,
    window: int = SELECTION_WINDOW,
    out_dtype: str = "float32",
    slices=None,
    spans=None,
    luminance=None,
    transforms=None,
    reached=None,
    glow_radius_px=None,
    halo_free=None,
) -> np.ndarray:
    """Each pixel from the slices focused within ``[lower, upper]`` (the focus the optics
    allow it), weighted by how sharp each is there after warping, relative to the noise of
    that judgement.

    Where the blur changes by a fraction of a pixel from one slice to the next, every slice
    within a few steps of a pixel's focus is as sharp as the optics make it there. What still
    tells them apart is how much the warp into the reference geometry softened each (an
    interpolated pixel is a weighted mean of its neighbours: least where the sub-pixel phase
    is whole, on the reference slice not at all, most at half a pixel) and their noise, which
    is independent from slice to slice. So each candidate ``j`` gets the weight
    ``exp((E_j - E_max) / tau)``: ``E`` is the 5x5 Laplacian energy of its warped luminance
    (bilinear and levelled for noise, given ``luminance``), ``tau`` the spread that noise
    alone gives two such measures
    (:func:`selection_temperature`). A clearly sharper slice is taken alone (its detail is
    kept); slices whose sharpness differs by no more than noise are averaged (their noise
    falls with their number), as a blend of two resampled slices or an argmax of noisy
    measures cannot.

    Parameters
    ----------
    frames : (Z, H, W[, C]) uint8/uint16/float32, in the reference geometry (warped).
    positions : (Z,) float, focus position of each slice (any order, distinct), in the units
        of ``target``.
    target : (H, W) float, the requested focus per pixel (e.g. the halo-free map); the slice
        nearest to it is always a candidate.
    lower, upper : (H, W) float
        A slice is a candidate for a pixel where ``lower <= position <= upper``.
    linear : bool
        The frames hold linear light (float32; encoded relative to their white,
        :func:`focusd.pipeline.depth.linear_white`); else they are sRGB-encoded (8/16-bit).
    window : int
        Odd side (px) of the box summing the squared 3x3 Laplacian of the sRGB-encoded
        luminance (:func:`focusd.pipeline.depth.encoded_luminance`, whichever way the frames
        are stored): every candidate is in focus, so no defocused highlight can out-contrast
        an in-focus one here, and encoded values weigh the window's pixels more evenly than
        linear light, whose brightest pixels and their shot noise dominate it.
    out_dtype : "float32" | "input"
    slices : (Z,) bool, optional
        The slices to consider (default :func:`sharpest_candidates`); frames of the others
        are never read (they need not be warped).
    spans : (H, W) bool, optional
        Pixels whose ``[lower, upper]`` spans a depth range beyond their own focus (their
        depth does not rest on their own detail), so that some candidates are defocused
        views of them. There a candidate clipped at the pixel, where the slice nearest the
        target is not, weighs nothing: the pixel's light at its focus is below white, so the
        clipped light is a highlight's glow that the candidate's defocus spreads over it
        (point lights hold many times white, and their glow out-contrasts the pixel's
        detail). Default: no pixel. Where every candidate is in focus, clipping among them
        is a highlight's own light, or noise at the clipping level, and is kept.
    luminance, transforms : optional, together
        ``luminance``: a (Z,) sequence holding, for every slice the selection reads, that
        slice's :func:`selection_luminance` ((H, W) uint16: its luminance warped bilinearly
        from its own geometry; None for the others), and ``transforms`` (Z, 2, 3) the warps
        (reference pixel -> slice pixel). The sharpness is then measured on that luminance,
        which no ringing reaches, and levelled for noise: each measure less the noise
        floor times the share of its noise the warp left (:func:`bilinear_noise_gain`), the
        floor being measured in an unwarped slice's terms. Without the levelling a warp's
        smoothing of noise alone ranks candidates, and on a flat, noisy surface the
        least-resampled slice, the noisiest, wins where averaging all of them would do
        best. Default: measured on ``frames`` as they are (warped by whatever warped them).
    reached : pair of (H, W) float maps, optional
        The ``[lower, upper]`` each pixel's depth range gives before a sparse sweep's slice
        step was added to it (position units). A candidate outside it is a defocused view
        of the pixel, and weighs nothing where a clipped highlight's glow is what makes it
        brighter than the slice nearest the target (:class:`_Beyond`). Default: no rule.
    glow_radius_px : float, with ``reached``
        The largest blur growth of one slice step (px): how far that glow reaches.
    halo_free : pair of (H, W) float maps, optional
        The ``[lower, upper]`` each pixel's candidates had before ``lower`` reached down to its
        own depth, farther than the halo-free map lets it focus (position units). A candidate
        outside it lets a nearer surface's defocused light over the pixel, and is taken only
        where that halo costs less than the detail it adds (:class:`_HaloTrade`). Default: no
        rule.

    Returns
    -------
    (H, W[, C]) like :func:`composite_target`.
    """
    from focusd.pipeline.depth import linear_white

    f, ps, order = _frames_and_positions(frames, positions, out_dtype)
    h, w = f.shape[1:3]
    t, lo, hi = _selection_maps(target, lower, upper, (h, w))
    if not isinstance(window, int | np.integer) or window < 1 or window % 2 == 0:
        raise StackError(f"window={window!r} must be a positive odd integer (pixels)")
    use = sharpest_candidates(positions, t, lo, hi) if slices is None \
        else np.asarray(slices, bool)
    nearest = order[np.rint(fractional_rank(t, ps)).astype(np.int64)].astype(np.int32)
    del t
    p = np.asarray(positions, dtype=np.float64).reshape(-1)
    todo = [int(j) for j in np.flatnonzero(use)]
    white = linear_white(f[todo]) if linear and f.dtype == np.float32 else 1.0

    spans = None if spans is None else _spans_map(spans, (h, w))
    beyond = None if reached is None else _Beyond(
        reached, glow_radius_px, f, nearest, linear=linear, white=white)
    trade = None if halo_free is None else _HaloTrade(halo_free, f, p, todo, nearest, lo, hi)
    measures = _SelectionMeasures(
        f, p, todo, lo, hi, nearest, linear=linear, white=white, window=int(window),
        clipped=spans is not None, luminance=luminance, transforms=transforms, beyond=beyond,
        cache=len(todo) * h * w * (8 if transforms is not None else 4) <= SELECTION_CACHE_BYTES,
        trade=trade)

    # pass 1: each pixel's best and least candidate measure (the temperature needs both),
    # and the same over its unclipped candidates (see ``spans``)
    best = np.full((h, w), -np.inf, np.float32)
    least = np.full((h, w), np.inf, np.float32)
    glow = _Glow(nearest) if spans is not None else None
    high = np.float32(np.inf)
    for j, e, candidate, clipped in measures.first():
        candidate_e = np.where(candidate, e, high)
        if glow is not None:
            glow.add(j, e, candidate_e, clipped, best, least)
        cv2.max(best, e, dst=best)
        cv2.min(least, candidate_e, dst=least)
    dropped = None if glow is None else glow.dropped(spans, best, least)
    if measures.noise_floor is None:
        floor = float(np.percentile(least, SELECTION_FLOOR_PERCENTILE))
        tau = selection_temperature(best, floor, int(window))
    else:  # (levelled measures: the noise floor they had added back for the spread)
        floor = measures.noise_floor
        tau = selection_temperature(best + np.float32(floor), floor, int(window))
    del least
    # pass 2: the weighted sum
    acc = _weighted_sum(f, measures.again(), best, tau, dropped)
    if out_dtype == "input" and f.dtype != np.float32:
        info = np.iinfo(f.dtype)
        np.rint(acc, out=acc)
        np.clip(acc, info.min, info.max, out=acc)
        acc = acc.astype(f.dtype)
    return acc.reshape((h, w) if f.ndim == 3 else (h, w, acc.shape[2]))


def _frames_and_positions(frames, positions, out_dtype: str):
    """(frames (Z, H, W[, C]) checked, sorted positions, their order), one position per
    slice."""
    f = _check_frames(frames, out_dtype)
    z = f.shape[0]
    ps, order = sorted_lens_positions(positions)
    if ps.size != z:
        raise StackError(f"frames have {z} slices but {ps.size} positions were given")
    return f, ps, order


def _selection_maps(target, lower, upper, shape: tuple[int, int]):
    """(target float64, lower float32, upper float32), each a finite ``shape`` map."""
    maps = []
    for name, m in (("target", target), ("lower", lower), ("upper", upper)):
        m = np.asarray(m, dtype=np.float64 if name == "target" else np.float32)
        if m.shape != tuple(shape):
            raise StackError(f"{name} shape {m.shape} does not match the frames' {tuple(shape)}")
        if not np.all(np.isfinite(m)):
            raise StackError(f"{name} must be finite everywhere")
        maps.append(m)
    return tuple(maps)


def _spans_map(spans, shape: tuple[int, int]) -> np.ndarray:
    """``spans`` as an (H, W) bool map of ``shape``."""
    m = np.asarray(spans)
    if m.shape != tuple(shape) or m.dtype != bool:
        raise StackError(f"spans must be a bool map of shape {tuple(shape)}, "
                         f"not {m.dtype} {m.shape}")
    return m


class _Glow:
    """Pass-1 state of :func:`composite_sharpest`'s glow rule (see its ``spans``): whether
    the slice nearest each pixel's target is clipped there, and the best and least measures
    over the candidates not clipped at the pixel (made when the first clipped slice comes:
    until then they equal the overall ones). Clipped pixels are few, so a clipped slice
    costs the overall update and a restore at its clipped pixels (flat indices)."""

    def __init__(self, nearest: np.ndarray):
        self.nearest = nearest.reshape(-1)
        self.nearest_clipped = self.best = self.least = None

    def add(self, j, e, candidate_e, clipped, best, least) -> None:
        """Take slice ``j``: its measure ``e``, the same with +inf where it is no candidate
        (``candidate_e``), the flat indices of its clipped pixels (or None); ``best`` and
        ``least`` are the overall maps before it."""
        if self.best is None:
            if clipped is None:
                return
            self.best, self.least = best.copy(), least.copy()
            self.nearest_clipped = np.zeros(best.size, bool)
        if clipped is not None:
            self.nearest_clipped[clipped[self.nearest[clipped] == j]] = True
            kept = self.best.reshape(-1)[clipped], self.least.reshape(-1)[clipped]
        cv2.max(self.best, e, dst=self.best)
        cv2.min(self.least, candidate_e, dst=self.least)
        if clipped is not None:
            self.best.reshape(-1)[clipped], self.least.reshape(-1)[clipped] = kept

    def dropped(self, spans, best, least) -> np.ndarray | None:
        """(H * W,) bool where clipped candidates weigh nothing, or None; ``best`` and
        ``least`` are made the unclipped candidates' there."""
        if self.best is None:
            return None
        # the nearest slice is a candidate (unless ``slices`` left it out): unclipped, it
        # keeps the best finite; a pixel with no unclipped candidate keeps them all
        drop = spans.reshape(-1) & ~self.nearest_clipped & np.isfinite(self.best.reshape(-1))
        np.copyto(best.reshape(-1), self.best.reshape(-1), where=drop)
        np.copyto(least.reshape(-1), self.least.reshape(-1), where=drop)
        return drop


class _SelectionMeasures:
    """The candidate measures of :func:`composite_sharpest`, made for its pass 1
    (:meth:`first`) and again for pass 2 (:meth:`again`: kept from pass 1 when ``cache``,
    else measured anew). With ``luminance`` and ``transforms`` they are levelled: pass 1 is
    preceded by a pass that finds the noise floor (``noise_floor``, in an unwarped slice's
    terms: the :data:`SELECTION_FLOOR_PERCENTILE` of each pixel's least measure over its
    :func:`bilinear_noise_gain`, among all the slices read: the most defocused shows the
    least detail), and each measure loses that floor times its gain."""

    def __init__(self, f, p, todo, lo, hi, nearest, *, linear, white, window, clipped,
                 luminance, transforms, cache: bool, beyond=None, trade=None):
        z, h, w = f.shape[:3]
        self.luminance = _checked_luminance(luminance, transforms, todo, (z, h, w))
        self.transforms = None if transforms is None else np.asarray(transforms, np.float64)
        self.shape = (h, w)
        self.cache = cache
        self.kept: list | None = None
        self.gains: dict[int, np.ndarray] = {}
        self.noise_floor: float | None = None

        def measured(masked: bool = True):
            return _candidate_measures(f, p, todo, lo, hi, nearest, linear=linear, white=white,
                                       window=window, clipped=clipped, luminance=self.luminance,
                                       masked=masked, beyond=beyond, trade=trade)

        self.measured = measured

    def _gain(self, j: int, *, again: bool) -> np.ndarray:
        """Slice ``j``'s noise gain; made for pass 0 and, with the cache, kept for pass 1
        (``again``), which lets go of it."""
        gain = self.gains.pop(j, None) if again else None
        if gain is None:
            gain = bilinear_noise_gain(self.transforms[j], self.shape)
            if self.cache and not again:
                self.gains[j] = gain
        return gain

    def _levelled(self, items):
        floor = np.float32(self.noise_floor)
        for j, e, candidate, clipped in items:
            e -= floor * self._gain(j, again=True)  # (-inf, no candidate, stays -inf)
            yield j, e, candidate, clipped

    def first(self):
        if self.transforms is None:
            items = self.measured()
        else:
            least = np.full(self.shape, np.inf, np.float32)
            kept = [] if self.cache else None
            for item in self.measured(masked=False):
                j, e, candidate, clipped = item
                cv2.min(least, e / self._gain(j, again=False), dst=least)
                if kept is not None:
                    e[~candidate] = -np.inf
                    kept.append(item)
            self.noise_floor = float(np.percentile(least, SELECTION_FLOOR_PERCENTILE))
            items = self._levelled(kept if kept is not None else self.measured())
        self.kept = [] if self.cache else None
        for j, e, candidate, clipped in items:
            if self.kept is not None:
                self.kept.append((j, e, None, clipped))
            yield j, e, candidate, clipped

    def again(self):
        if self.kept is not None:
            return self.kept
        items = self.measured()
        return items if self.noise_floor is None else self._levelled(items)


def _checked_luminance(luminance, transforms, todo, shape) -> list | None:
    """``luminance`` (:func:`composite_sharpest`) as a list, checked with ``transforms``."""
    if luminance is None and transforms is None:
        return None
    z, h, w = shape
    if luminance is None or transforms is None:
        raise StackError("luminance and transforms go together (each slice's bilinear "
                         "luminance and the warp it was made by); give both or neither")
    m = np.asarray(transforms, np.float64)
    if m.shape != (z, 2, 3) or not np.all(np.isfinite(m)):
        raise StackError(f"transforms must be a finite ({z}, 2, 3) array, got {m.shape}")
    entries = list(luminance)
    if len(entries) != z:
        raise StackError(f"luminance has {len(entries)} entries for {z} slices")
    for j in todo:
        lum = entries[j]
        if lum is None or np.shape(lum) != (h, w) or np.asarray(lum).dtype != np.uint16:
            raise StackError(f"luminance[{j}] must be slice {j}'s selection_luminance, a "
                             f"({h}, {w}) uint16 map: the selection reads that slice")
    return entries


def _candidate_measures(f, p, todo, lo, hi, nearest, *, linear: bool, white: float,
                        window: int, clipped: bool = False, luminance=None,
                        masked: bool = True, beyond=None, trade=None):
    """``(j, measure, candidate, clipped)`` for each slice ``j`` of ``todo`` in turn: its
    sharpness (5x5 Laplacian energy of the encoded luminance) where it is a candidate
    (focused within ``[lo, hi]``, or the slice nearest the target), -inf elsewhere (weight
    exp(-inf) = 0), and with ``clipped`` the flat indices of its clipped pixels
    (:func:`~focusd.pipeline.depth.clipped_mask`; None where it has none, or without
    ``clipped``). The measures are computed a slice ahead in a worker (OpenCV releases the
    GIL) when the frames are large enough for that to pay
    (:func:`~focusd.pipeline.threads.overlap_pays`). With ``luminance`` (checked
    :func:`selection_luminance` maps) the sharpness is measured on those; without ``masked``
    the measure is left whole (the candidates still said)."""
    from focusd.pipeline.depth import clipped_mask, encoded_luminance, focus_measure

    low = np.float32(-np.inf)
    h = f.shape[1]
    # rows beyond the measure's reach (the 3x3 stencil, whose crop edge is zeroed, and the
    # box) from the rows a slice is a candidate in do not change its measure there
    margin = window // 2 + 2

    def measured(j):
        pj = np.float32(p[j])
        candidate = (lo <= pj) & (pj <= hi)
        candidate |= nearest == j
        if trade is not None:
            trade.apply(j, candidate)
        y0, y1 = 0, h
        if masked:  # measured only over the rows where the slice is a candidate
            rows = np.flatnonzero(candidate.any(axis=1))
            y0, y1 = (int(rows[0]), int(rows[-1]) + 1) if rows.size else (0, 0)
        a, b = max(0, y0 - margin), min(h, y1 + margin)
        if luminance is None:
            lum = encoded_luminance(f[j][a:b], linear=linear, white=white)
        else:
            lum = luminance[j][a:b].astype(np.float32)
            lum *= np.float32(1.0 / SELECTION_LUMINANCE_SCALE)
        if (a, b) == (0, h):
            e = focus_measure(lum, measure="lape", window=window)
        else:
            e = np.full(candidate.shape, low, np.float32)
            if y1 > y0:
                e[y0:y1] = focus_measure(lum, measure="lape", window=window)[y0 - a:y1 - a]
        seen = clipped_mask(f[j]) if clipped or beyond is not None else None
        if beyond is not None and seen is not None and y1 > y0:
            candidate = beyond.without_glow(j, pj, candidate, seen, f[j], (y0, y1))
        if masked:
            e[~candidate] = low
        if not clipped:
            seen = None
        if seen is None:
            return j, e, candidate, None
        # (int32 halves what a stack clipped over much of the frame keeps beside its measures)
        index = np.int32 if seen.size < 2**31 else np.int64
        return j, e, candidate, np.flatnonzero(seen).astype(index)

    if not overlap_pays(f.shape[1] * f.shape[2]):
        for j in todo:
            yield measured(j)
        return
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="sharpest") as pool:
        pending = deque(pool.submit(measured, j) for j in todo[:2])
        for k in range(len(todo)):
            item = pending.popleft().result()
            if k + 2 < len(todo):
                pending.append(pool.submit(measured, todo[k + 2]))
            yield item


class _Beyond:
    """:func:`composite_sharpest`'s rule for the candidates a slice step beyond a pixel's
    depth range (its ``reached``): such a candidate is a defocused view of the pixel, and
    where a clipped highlight lies within reach of the pixel in it, light beyond white (a
    point light holds many times white) spreads over the pixel as a glow whose rim
    out-contrasts the pixel's detail, clipped or not. So it weighs nothing where it is
    within twice a step's blur (the widest a defocus disc's lit rim reaches beyond its
    clipped core; a square's reach) of its own clipped pixels and brighter than the slice
    nearest the pixel's target by more than three times the noise. A highlight's own
    light (clipped in the nearest slice too, hence as bright as white there, which nothing
    exceeds) is kept, and so is a darker candidate (the sharper view, where the depth was
    a step off)."""

    def __init__(self, reached, glow_radius_px, f, nearest, *, linear: bool, white: float):
        from focusd.pipeline.depth import encoded_luminance

        h, w = nearest.shape
        if glow_radius_px is None or not math.isfinite(glow_radius_px) or glow_radius_px <= 0:
            raise StackError(f"glow_radius_px must be a positive number of pixels with "
                             f"reached, got {glow_radius_px!r}", parameter="glow_radius_px")
        self.lower, self.upper = (_float_map(m, "reached", (h, w)) for m in reached)
        self.nearest = nearest
        # (beyond the frame's size every pixel is within reach: no larger radius is needed)
        self.radius = min(int(math.ceil(2.0 * float(glow_radius_px))) + 1, h + w)
        self.kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * self.radius + 1,) * 2)
        self.encoded = functools.partial(encoded_luminance, linear=linear, white=white)
        # (measured when a glow is first suspected: a stack without clipped light never
        # pays for it; the measures may run on a worker thread)
        self.frames, self._margin, self._lock = f, None, threading.Lock()

    @property
    def margin(self) -> np.float32:
        """Three times the noise deviation of the encoded luminance (one sensor's: measured
        once, on the slice nearest the most pixels)."""
        with self._lock:
            if self._margin is None:
                counts = np.bincount(self.nearest.reshape(-1), minlength=self.frames.shape[0])
                lum = self.encoded(self.frames[int(np.argmax(counts))])
                self._margin = np.float32(3.0 * _noise_sigma(lum))
            return self._margin

    def without_glow(self, j, pj, candidate, clipped, frame, span) -> np.ndarray:
        """``candidate`` ((H, W) bool, slice ``j`` at focus ``pj``) less the pixels of rows
        ``span`` where the rule drops it; ``clipped`` is the slice's clipped mask."""
        y0, y1 = span
        rows = slice(y0, y1)
        added = candidate[rows] & ((pj < self.lower[rows]) | (pj > self.upper[rows]))
        added &= self.nearest[rows] != j
        if not added.any():
            return candidate
        # within the radius of a clipped pixel (a square's reach: a separable dilation; rows
        # y0..y1 read only the radius's rows around them)
        r = self.radius
        a, b = max(0, y0 - r), min(clipped.shape[0], y1 + r)
        lit = cv2.dilate(clipped[a:b].view(np.uint8), self.kernel)[y0 - a:y1 - a].view(bool)
        py, px = np.nonzero(added & lit)
        if not py.size:
            return candidate
        py += y0
        # the luminance of the few pixels in reach, here and in the slice nearest each's
        # target (clipped there, it is white's, which nothing exceeds)
        own = self.encoded(frame[py, px][None])[0]
        near = self.nearest[py, px]
        reference = np.empty(own.shape, np.float32)
        for k in np.unique(near):
            mine = near == k
            reference[mine] = self.encoded(self.frames[k][py[mine], px[mine]][None])[0]
        drop = own > reference + self.margin
        if not drop.any():
            return candidate
        candidate = candidate.copy()
        candidate[py[drop], px[drop]] = False
        return candidate


class _HaloTrade:
    """:func:`composite_sharpest`'s rule for the candidates focused farther than the halo-free
    map lets a pixel focus (outside its ``halo_free`` range, down to its own depth): in such a
    slice the pixel's own detail is sharper, and a nearer surface within blur reach spreads its
    defocused light over it (a halo). Against the slice nearest the pixel's target (halo-free),
    the candidate moves the pixel's local mean colour (5x5) by that light, the halo's bias, and
    adds the detail the halo-free slice's defocus took (the energy of a 3x3 high-pass, 5x5
    mean): a halo-free composite errs by the detail it lacks, the candidate by its bias. So the
    candidate weighs nothing where its squared bias is not below the detail it adds (per
    channel, on sRGB values in [0, 1], or the frames' own linear ones): there it would raise
    the expected squared error.

    The statistics are taken at the tested pixels only (7 x 7 windows), from each candidate
    slice and each pixel's nearest slice: 0.2-1 % of the frame on the scenes measured, near
    the depth edges whose halos the map removed."""

    def __init__(self, halo_free, f, p, todo, nearest: np.ndarray, lo, hi):
        h, w = nearest.shape
        lower, upper = (_float_map(m, "halo_free", (h, w)) for m in halo_free)
        # only where the candidates reach beyond the halo-free range (a few pixels)
        beyond = np.flatnonzero((lo < lower) | (hi > upper))
        flat_nearest = nearest.reshape(-1)[beyond]
        lo_b, hi_b = lo.reshape(-1)[beyond], hi.reshape(-1)[beyond]
        lower_b, upper_b = lower.reshape(-1)[beyond], upper.reshape(-1)[beyond]
        outside = {}
        for j in todo:
            pj = np.float32(p[j])
            out = (lo_b <= pj) & (pj <= hi_b) & ((pj < lower_b) | (pj > upper_b))
            out &= flat_nearest != j
            if out.any():
                outside[j] = beyond[out]
        self.drops: dict[int, np.ndarray] = {}
        if not outside:
            return
        tested = np.unique(np.concatenate(list(outside.values())))
        ys, xs = np.divmod(tested, w)
        ref_mean = ref_detail = None
        near_of = nearest.reshape(-1)[tested]
        for k in np.unique(near_of):
            mine = near_of == k
            mean, detail = _patch_statistics(f[int(k)], ys[mine], xs[mine])
            if ref_mean is None:
                ref_mean = np.empty((tested.size, mean.shape[1]), np.float32)
                ref_detail = np.empty(tested.size, np.float32)
            ref_mean[mine], ref_detail[mine] = mean, detail
        for j, pixels in outside.items():
            at = np.searchsorted(tested, pixels)
            mean, detail = _patch_statistics(f[j], ys[at], xs[at])
            bias = mean - ref_mean[at]
            squared_bias = np.mean(bias * bias, axis=1)
            drop = squared_bias >= np.maximum(detail - ref_detail[at], 0.0)
            if drop.any():
                self.drops[j] = pixels[drop]

    def apply(self, j: int, candidate: np.ndarray) -> None:
        """Clear (in place) slice ``j``'s candidacy where the rule drops it."""
        dropped = self.drops.get(j)
        if dropped is not None:
            candidate.reshape(-1)[dropped] = False


def _patch_statistics(frame: np.ndarray, ys: np.ndarray, xs: np.ndarray):
    """((n, C) mean colour over the 5x5 box around each pixel (``ys``, ``xs``), (n,) mean over
    that box and the channels of the squared 3x3 high-pass (value less its 3x3 mean)) of
    ``frame`` ((H, W[, C]), integers scaled to [0, 1]), from the 7 x 7 window centred on each
    pixel (within 3 px of the frame's edge, the nearest window inside it)."""
    from numpy.lib.stride_tricks import sliding_window_view

    if frame.shape[0] < 7 or frame.shape[1] < 7:
        pad = [(0, max(0, 7 - frame.shape[0])), (0, max(0, 7 - frame.shape[1]))]
        frame = np.pad(frame, pad + [(0, 0)] * (frame.ndim - 2), mode="edge")
    h, w = frame.shape[:2]
    windows = sliding_window_view(frame, (7, 7), axis=(0, 1))  # (h-6, w-6[, C], 7, 7), a view
    patch = windows[np.clip(ys - 3, 0, h - 7), np.clip(xs - 3, 0, w - 7)].astype(np.float32)
    if patch.ndim == 3:
        patch = patch[:, None]
    if np.issubdtype(frame.dtype, np.integer):
        patch *= np.float32(1.0 / np.iinfo(frame.dtype).max)
    n, channels = patch.shape[:2]
    inner = np.ascontiguousarray(patch[:, :, 1:6, 1:6])
    mean = inner.reshape(n, channels, 25).mean(axis=2)
    # 3x3 box sums at the inner 5 x 5, separably (rows, then columns)
    rows3 = patch[:, :, 0:5] + patch[:, :, 1:6] + patch[:, :, 2:7]
    box3 = rows3[..., 0:5] + rows3[..., 1:6] + rows3[..., 2:7]
    high = inner - box3 * np.float32(1.0 / 9.0)
    high *= high
    return mean, high.reshape(n, -1).mean(axis=1).astype(np.float32)


def _noise_sigma(lum: np.ndarray) -> float:
    """A robust noise deviation of an encoded luminance map: the median absolute 4-neighbour
    Laplacian (white noise's gain sqrt(20)) scaled to a deviation. Texture raises it, which
    only makes the glow rule more cautious."""
    lap = cv2.Laplacian(lum, cv2.CV_32F, ksize=1)
    step = max(1, lap.size // 200_000)
    return 1.4826 * float(np.median(np.abs(lap.reshape(-1)[::step]))) / math.sqrt(20.0)


def _float_map(m, name: str, shape) -> np.ndarray:
    """``m`` as a float32 map of ``shape``, or a StackError naming ``name``."""
    a = np.asarray(m, np.float32)
    if a.shape != tuple(shape):
        raise StackError(f"{name} maps must have shape {tuple(shape)}, not {a.shape}",
                         parameter=name)
    return a


#: The smallest exponent :func:`_weighted_sum` takes (exp(-87) is float32's smallest normal
#: number, 1.2e-38, give or take); weights up to exp of it are zero: beside a weight of one,
#: the best candidate's, they change no float32 sum.
_EXP_FLOOR = -87.0
_WEIGHT_FLOOR = float(np.exp(np.float32(_EXP_FLOOR)) * np.float32(1.0001))


def _weighted_sum(f, measures, best, tau, dropped=None) -> np.ndarray:
    """(H, W, C) float32: the slices' mean weighted by ``exp((E_j - E_max) / tau)``, but
    nothing where a slice is clipped within ``dropped`` ((H * W,) bool)."""
    z, h, w = f.shape[:3]
    channels = f.shape[3] if f.ndim == 4 else 1
    total = np.zeros((h, w), np.float32)
    acc = np.zeros((h, w, channels), np.float32)
    tiny = h * w < 8  # (OpenCV reads an array of one or four values as a scalar)
    for j, e, _, clipped in measures:
        if dropped is not None and clipped is not None:
            e.reshape(-1)[clipped[dropped[clipped]]] = -np.inf  # (e is not used again)
        # (e - best) <= 0 on candidates, -inf on the others (they weigh nothing). Below
        # _EXP_FLOOR a weight would be subnormal or zero, which OpenCV's exp computes some
        # thirty times slower than a normal one: such weights are made exactly zero instead.
        if tiny:
            weight = np.exp(np.maximum((e - best) / tau, np.float32(_EXP_FLOOR)))
            weight[weight <= _WEIGHT_FLOOR] = 0.0
        else:
            ratio = cv2.max(cv2.divide(cv2.subtract(e, best), tau), _EXP_FLOOR)
            weight = cv2.threshold(cv2.exp(ratio), _WEIGHT_FLOOR, 0.0, cv2.THRESH_TOZERO)[1]
        rows = np.flatnonzero(weight.any(axis=1))
        if not rows.size:
            continue
        # only the rows the slice weighs in (a row block of a C-order array is contiguous,
        # so OpenCV accumulates into it): a slice is a candidate around its own depths
        y0, y1 = int(rows[0]), int(rows[-1]) + 1
        weight, out = weight[y0:y1], acc[y0:y1]
        total[y0:y1] += weight
        frame = f[j][y0:y1].reshape(y1 - y0, w, channels)
        if tiny:
            out += frame.astype(np.float32) * weight[..., None]
        elif channels == 1:  # (the (H, W) view of acc is contiguous: OpenCV writes into it)
            cv2.accumulateProduct(frame.reshape(y1 - y0, w).astype(np.float32), weight,
                                  out.reshape(y1 - y0, w))
        else:
            cv2.accumulateProduct(frame.astype(np.float32), cv2.merge([weight] * channels), out)
    acc /= total[..., None]
    return acc
