"""Halo-free sensor distance maps (paper section 3.4, Eq. 4 and Algorithm 1).

Units, which the paper's Algorithm 1 gets wrong by omission: Eq. 4 bounds the gradient of
the sensor distance map ON THE SENSOR, ``|grad S| <= S / A`` per mm, while Algorithm 1 dilates
in PIXELS, so one pixel step is worth ``pixel_pitch`` mm and the clamp is
``s +/- (s / A) * r * pixel_pitch``. Dividing Eq. 4 by S gives its exact integrated form

    |grad ln S| <= 1 / A   per mm on the sensor,   i.e.   ln S is Lipschitz with
    constant  c = pixel_pitch / (factor * A)  per pixel,

where ``factor`` (:data:`HALO_FACTOR` by default: 1, the theory; the paper's real lenses
needed 2, "halos twice as wide as the theory says") divides the allowed slope. In dioptres (dS/dP = S^2/1000) the bound reads
``|grad P| <= 1000 * pitch / (factor * A * S)`` dpt per pixel: the inverse of the rate at which
the blur radius in pixels grows per dioptre. With unknown optics the same bound in slice-index
units is ``1 / (factor * blur_per_step_px)``, and the blur growth per slice step can be measured
from the stack itself (:func:`estimate_blur_per_step`).

With that reading, foreground-favoured Algorithm 1 (levels in decreasing S, nearest first)
computes exactly the smallest c-Lipschitz map above the preliminary one, for the chessboard
metric of its 3x3 dilations: a grayscale dilation by a cone. Later (farther) levels' clamps
never bind, because every pixel a nearer level raised already satisfies their bounds by the
triangle inequality. :func:`lipschitz_envelope` computes it directly, either by iterated 3x3
max-plus dilation (exact for any values, chessboard metric) or with one distance transform
per level present (chessboard, or true Euclidean). The pipeline uses a third form, the same
cone dilation on a uint16 lattice of the values as 2 log2(width) four-tap dilations (axis
taps, then diagonal taps, d = 1, 2, 4, ... pixels apart): "lattice", 6x faster than "dilate"
at 960x640, within 1/277 of a step plus 0.5 % of the span of the exact map, and checked to
keep the bound. Background-favoured order is the mirror image: the largest c-Lipschitz map
below.

:func:`halo_violations` is an independent brute-force checker of Eq. 4 over pixel pairs with
Euclidean distances, for tests and debugging.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from focusd.pipeline.errors import StackError

__all__ = [
    "BlurPerStep",
    "HALO_FACTOR",
    "HaloViolations",
    "envelope_raises",
    "estimate_blur_per_step",
    "halo_free_dpt",
    "halo_free_index",
    "halo_free_reference",
    "halo_free_sensor_map",
    "halo_slope_limit",
    "halo_violations",
    "index_slope_limit",
    "lipschitz_envelope",
    "lipschitz_upsample",
    "lipschitz_violations",
]

#: Halo width relative to the thin-lens theory. A background pixel focused far sees, at a near
#: object's plane, a cone as wide as that object's blur radius there: exactly the transition
#: Eq. 4 allows, so 1 removes every halo of a lens that follows the thin-lens model - the
#: model focusd's alignment, blur and defocus maps use throughout, and without optics the
#: bound comes from the blur growth measured on the stack. The paper doubled it for its real
#: lenses; a wider factor blurs more of the background beside every near edge (measured on
#: both the independent renderer's and the simulator's thin-lens stacks: 2 lowers the edge
#: band below no correction at all, 1 keeps it at or above). Pass 2 for a lens whose halos
#: are wider than its thin-lens blur.
HALO_FACTOR = 1.0

_ORDERS = ("foreground", "background")
_METRICS = ("chessboard", "euclidean", "octagonal")
_KERNEL3 = np.ones((3, 3), np.uint8)
_KERNEL_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)
_KERNEL_DIAG = np.array([[1, 0, 1], [0, 1, 0], [1, 0, 1]], np.uint8)
#: method="auto" iterates 3x3 dilations when the widest transition needs at most this many
#: rounds, else it uses the two-pass scan.
AUTO_DILATE_ROUNDS = 24
#: The (1, sqrt 2) chamfer distance exceeds the Euclidean one by at most 1/cos(22.5 deg).
OCTAGONAL_EXCESS = 1.0 / math.cos(math.pi / 8)


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise StackError(f"{name} must be one of {', '.join(choices)}; got {value!r}")
    return value


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise StackError(f"{name} must be a positive finite number, got {value!r}")
    return value


def _map2d(name: str, values) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim != 2 or arr.size == 0:
        raise StackError(f"{name} must be a non-empty 2-D (row, col) map, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise StackError(f"{name} must be finite everywhere")
    return arr


def halo_slope_limit(
    *, aperture_radius_mm: float, pixel_pitch_mm: float, factor: float = HALO_FACTOR
) -> float:
    """Largest allowed change of ``ln S`` per pixel: ``pixel_pitch / (factor * A)``."""
    a = _positive("aperture_radius_mm", aperture_radius_mm)
    pitch = _positive("pixel_pitch_mm", pixel_pitch_mm)
    return pitch / (_positive("factor", factor) * a)


def index_slope_limit(*, blur_per_step_px: float, factor: float = HALO_FACTOR) -> float:
    """Largest allowed change of the fractional slice index per pixel when the blur radius
    grows by ``blur_per_step_px`` pixels per slice step: ``1 / (factor * blur_per_step_px)``."""
    return 1.0 / (_positive("factor", factor) * _positive("blur_per_step_px", blur_per_step_px))


# --------------------------------------------------------------------------------------------
# The fast exact envelope


def _upper_envelope_dilate(u: np.ndarray, c: float, metric: str = "chessboard") -> np.ndarray:
    # Iterated max-plus dilation with the 3x3 structuring function (0 centre, -c around):
    # after k rounds each pixel holds max over q within chessboard distance k of u(q) - c d.
    # "octagonal": axis steps cost c, diagonal steps c*sqrt(2) (the (1, sqrt 2) chamfer
    # metric). Stops when nothing changes, which is after (widest transition) rounds.
    out = u.copy()
    limit = int(math.ceil((float(out.max()) - float(out.min())) / c)) + 1
    limit = min(limit, 2 * (out.shape[0] + out.shape[1]))
    tmp = np.empty_like(out)
    diag = np.empty_like(out) if metric == "octagonal" else None
    c_diag = out.dtype.type(c * math.sqrt(2.0))
    previous = np.empty_like(out)
    for i in range(limit):
        check = i % 4 == 3  # convergence test every 4 rounds (one extra pass each)
        if check:
            np.copyto(previous, out)
        if diag is None:
            cv2.dilate(out, _KERNEL3, dst=tmp)
            tmp -= c
        else:
            cv2.dilate(out, _KERNEL_CROSS, dst=tmp)
            tmp -= c
            cv2.dilate(out, _KERNEL_DIAG, dst=diag)
            diag -= c_diag
            np.maximum(tmp, diag, out=tmp)
        np.maximum(out, tmp, out=out)
        if check and np.array_equal(out, previous):
            break
    return out


def _upper_envelope_scan(u: np.ndarray, c: float, metric: str = "chessboard") -> np.ndarray:
    # Two raster passes of the 3x3 chamfer mask (Rosenfeld-Pfaltz / Borgefors) in max-plus
    # form: forward (rows top-down, reading the row above and the left neighbour), then
    # backward (bottom-up, the row below and the right neighbour). Exact for the mask's
    # metric and any values: every minimal path can be reordered into forward-mask moves
    # followed by backward-mask moves. Cost O(pixels), independent of the transition width;
    # rows are vectorised, the in-row recurrence u(x) = max(t(x), u(x-1) - c) is a running
    # maximum of t(x) + c x. Row arithmetic is float64 whatever the map's dtype.
    h, w = u.shape
    c_diag = c * (math.sqrt(2.0) if metric == "octagonal" else 1.0)
    ramp = c * np.arange(w, dtype=np.float64)
    ramp_rev = ramp[::-1].copy()
    out = u.astype(np.float64)  # a copy
    t = np.empty(w, np.float64)
    tmp = np.empty(w, np.float64)
    keep = np.empty(w, bool)
    # adding and removing the ramp rounds by an ulp or two: untouched pixels keep their
    # exact input value when the result is within this of it
    tolerance = 8 * np.spacing(float(np.abs(out).max()) + float(ramp[-1]) + 1.0)
    for backward in (False, True):
        rows = range(h - 1, -1, -1) if backward else range(h)
        prev = None
        for y in rows:
            row = out[y]
            np.copyto(t, row)
            if prev is not None:
                np.subtract(prev, c, out=tmp)
                np.maximum(t, tmp, out=t)
                if w > 1:
                    np.subtract(prev, c_diag, out=tmp)
                    np.maximum(t[1:], tmp[:-1], out=t[1:])
                    np.maximum(t[:-1], tmp[1:], out=t[:-1])
            if backward:  # right to left: running maximum of t(x) - c (W - 1 - x), reversed
                rev = t[::-1]
                rev += ramp
                np.maximum.accumulate(rev, out=rev)
                t -= ramp_rev
            else:
                t += ramp
                np.maximum.accumulate(t, out=t)
                t -= ramp
            if backward:
                src = u[y]
                np.subtract(t, src, out=tmp)
                np.less_equal(tmp, tolerance, out=keep)
                np.copyto(t, src, where=keep)
            np.copyto(row, t)
            prev = row
    return out.astype(u.dtype, copy=False)


def _upper_envelope_levels(u: np.ndarray, c: float, metric: str, max_levels: int) -> np.ndarray:
    levels = np.unique(u)
    if levels.size > max_levels:
        raise StackError(
            f"the map has {levels.size} distinct levels (max_levels={max_levels}); quantise it "
            "first or use method='dilate'"
        )
    dist_type = cv2.DIST_C if metric == "chessboard" else cv2.DIST_L2
    mask_size = 3 if metric == "chessboard" else cv2.DIST_MASK_PRECISE
    out = u.copy()
    low = float(levels[0])
    h, w = u.shape
    # The lowest level can raise nothing; each higher level reaches (s - low) / c pixels.
    for s in levels[1:][::-1]:
        s = float(s)
        at_level = u == s
        reach = int(math.ceil((s - low) / c)) + 1
        rows = np.flatnonzero(at_level.any(axis=1))
        cols = np.flatnonzero(at_level.any(axis=0))
        y0, y1 = max(rows[0] - reach, 0), min(rows[-1] + reach + 1, h)
        x0, x1 = max(cols[0] - reach, 0), min(cols[-1] + reach + 1, w)
        src = np.where(at_level[y0:y1, x0:x1], 0, 1).astype(np.uint8)
        dist = cv2.distanceTransform(src, dist_type, mask_size).astype(np.float64)
        if metric == "euclidean":
            # squared pixel distances are integers: snap float32's rounding away
            dist = np.sqrt(np.rint(dist * dist))
        candidate = s - c * dist
        view = out[y0:y1, x0:x1]
        np.maximum(view, candidate.astype(out.dtype, copy=False), out=view)
    return out


#: Integer step costs of the "lattice" envelope: 256 quanta per axis step, 362 per diagonal
#: step (octagonal; 256 for chessboard). Quanta are ``slope' / hypot(256, 362 - 256)``, the
#: largest such chamfer distance per unit of Euclidean length, so the lattice bound implies
#: the Euclidean one.
LATTICE_AXIS_COST = 256
LATTICE_DIAGONAL_COST = 362
#: uint16 headroom: wider transitions (in quanta) fall back to the exact "scan".
_LATTICE_MAX_LEVEL = 65000
#: Rounding margin (in quanta) when the values are put on the lattice.
_LATTICE_MARGIN = 0.05
_lattice_kernels: dict[tuple[int, bool], np.ndarray] = {}


def _taps_kernel(d: int, diagonal: bool) -> np.ndarray:
    # a flat structuring element of four taps d pixels from the centre: on the axes, or on
    # the diagonals
    kernel = _lattice_kernels.get((d, diagonal))
    if kernel is None:
        kernel = np.zeros((2 * d + 1, 2 * d + 1), np.uint8)
        if diagonal:
            kernel[0, 0] = kernel[0, -1] = kernel[-1, 0] = kernel[-1, -1] = 1
        else:
            kernel[0, d] = kernel[-1, d] = kernel[d, 0] = kernel[d, -1] = 1
        _lattice_kernels[(d, diagonal)] = kernel
    return kernel


def _lattice_norm(metric: str) -> tuple[int, int, float]:
    a = LATTICE_AXIS_COST
    b = LATTICE_DIAGONAL_COST if metric == "octagonal" else a
    return a, b, math.hypot(a, b - a)


def _upper_envelope_lattice(u: np.ndarray, c: float, metric: str, sign: float = 1.0):
    # The smallest Lipschitz map above u, on a uint16 lattice of the values, where OpenCV's
    # morphology runs 5-10x faster than in float. A chamfer-optimal path (axis cost a,
    # diagonal cost b) is steps along one diagonal plus steps along one axis, and a run of
    # n steps splits into the binary digits of n: so the cone dilation is exactly the
    # composition of max(u, taps - a d) over four axis taps at d = 1, 2, 4, ... and of
    # max(u, taps - b d) over four diagonal taps likewise (every tap costs its chamfer
    # length, so nothing is cheaper than the chamfer distance). 2 log2(R) passes instead of
    # R rounds of 3x3 dilation.
    # Pixels the lattice does not raise keep their exact value; mixing them with raised
    # (lattice) values can exceed the lattice bound by one quantum plus the margin, so the
    # lattice slope leaves that much room below ``c``. ``sign`` -1 works on -u (the
    # background order's mirror image) without a negated copy. Returns (flat indices of the
    # raised pixels, their float64 values of sign * u), or None when the transitions are too
    # wide for uint16.
    a, b, norm = _lattice_norm(metric)
    room = 1.25 * (1.0 + 2.0 * _LATTICE_MARGIN)
    c_lattice = c / (1.0 + room / norm)
    quantum = c_lattice / norm
    low, high = float(u.min()), float(u.max())
    if (high - low) / quantum > _LATTICE_MAX_LEVEL:
        return None
    base = low if sign > 0 else -high  # the smallest of sign * u
    # level = round((sign u - base) / quantum + margin + 1/2): at least the value's own
    # level plus the margin, at most one quantum (plus the margin) above it; one OpenCV pass
    # (4x faster than numpy's three). float32 arithmetic keeps the margin when the values
    # are small against their spread, as the pipeline passes them; else float64.
    if u.dtype != np.float64 and (
        u.dtype != np.float32 or max(abs(low), abs(high)) / quantum >= 1e5
    ):
        u = u.astype(np.float64)
    level = cv2.addWeighted(
        u, sign / quantum, u, 0.0, _LATTICE_MARGIN + 0.5 - base / quantum, dtype=cv2.CV_16U
    )
    top = int(level.max())
    out_level = level.copy()
    shifted = np.empty_like(level)
    for diagonal, cost in ((False, a), (True, b)):
        d = 1
        while cost * d <= top:
            cv2.dilate(out_level, _taps_kernel(d, diagonal), dst=shifted)
            cv2.subtract(shifted, cost * d, dst=shifted)
            cv2.max(out_level, shifted, dst=out_level)
            d *= 2
    raised = np.flatnonzero(out_level != level)
    return raised, out_level.flat[raised].astype(np.float64) * quantum + base


def _lattice_raises(u: np.ndarray, c: float, order: str, metric: str):
    sign = 1.0 if order == "foreground" else -1.0
    found = _upper_envelope_lattice(u, c, metric, sign)
    if found is None:  # transitions too wide for the lattice: the exact scan
        work = u if sign > 0 else -u
        exact = _upper_envelope_scan(work, c / OCTAGONAL_EXCESS if metric == "octagonal" else c,
                                     metric)
        raised = np.flatnonzero(exact != work)
        found = raised, exact.flat[raised].astype(np.float64)
    raised, values = found
    return raised, values if sign > 0 else -values


def envelope_raises(
    values, slope: float, *, order: str = "foreground", metric: str = "octagonal"
) -> tuple[np.ndarray, np.ndarray]:
    """The pixels :func:`lipschitz_envelope` with ``method="lattice"`` changes, and their new
    values, without its full-size copy: for callers that convert the map anyway (the
    pipeline's ``exp`` of ``ln S`` on the changed pixels only).

    Parameters
    ----------
    values : (H, W) float array
        Preliminary map; float64 keeps every digit of the values (``ln S`` itself).
    slope, order : see :func:`lipschitz_envelope`
    metric : "chessboard" | "octagonal"

    Returns
    -------
    (K,) int64 flat indices into ``values`` and (K,) float64 new values: the envelope is
    ``values`` with ``values.flat[indices] = new``.
    """
    u = _map2d("values", values)
    c = _positive("slope", slope)
    _check_choice("order", order, _ORDERS)
    _check_choice("metric", metric, ("chessboard", "octagonal"))
    return _lattice_raises(u, c, order, metric)


def lipschitz_envelope(
    values,
    slope: float,
    *,
    order: str = "foreground",
    metric: str = "chessboard",
    method: str = "auto",
    max_levels: int = 4096,
) -> np.ndarray:
    """The halo-free map in a quantity with a constant slope bound.

    Parameters
    ----------
    values : (H, W) float array
        Preliminary map (``ln S``, a fractional slice index, ...). Float32 stays float32.
    slope : float
        Largest allowed change per pixel (see :func:`halo_slope_limit`).
    order : "foreground" | "background"
        Foreground-favoured: the smallest ``slope``-Lipschitz map >= ``values`` (Algorithm 1
        with decreasing S). Background-favoured: the largest one <= ``values``.
    metric : "chessboard" | "euclidean" | "octagonal"
        Pixel distance. Chessboard is Algorithm 1's 3x3 dilation metric; since it never
        exceeds the Euclidean distance, a chessboard-Lipschitz map also satisfies the
        Euclidean bound (with up to sqrt(2) wider diagonal transitions, square "cones").
        Octagonal: the (1, sqrt 2) chamfer metric with the slope divided by
        :data:`OCTAGONAL_EXCESS` (1.082), so it also satisfies the Euclidean bound, with
        transitions at most 8 % wider than Euclidean ones (round-looking cones).
    method : "auto" | "scan" | "dilate" | "levels" | "lattice"
        "scan": two raster passes of the 3x3 chamfer mask (chessboard, octagonal), exact for
        any values, O(pixels) whatever the transition width. "dilate": iterated 3x3 max-plus
        dilation (same metrics and result; O(pixels x transition width), simple, the
        reference for "scan"). "levels": one cv2.distanceTransform per distinct value
        (chessboard, euclidean; exact, for quantised maps). "auto": levels for euclidean,
        else "dilate" for transitions up to :data:`AUTO_DILATE_ROUNDS` pixels wide, "scan"
        beyond. "lattice" (chessboard, octagonal; the pipeline's choice, 5x faster than
        "dilate" at 960x640): the same envelope on a uint16 grid of the values
        (``slope / 277`` apart) with O(pixels x log(transition width)) cost. Not bit-exact:
        raised pixels come out at most one grid step plus ``0.5 % x span`` from the exact
        envelope, but the result still bounds ``values``, keeps every pixel it does not
        raise exactly, and satisfies ``slope`` for every pixel pair (and the octagonal
        metric's bound, as the upsampling needs). Falls back to "scan" for transitions
        wider than ~230 pixels.

    Returns
    -------
    (H, W) array, dtype of ``values`` (float64 for non-float input).
    """
    u = _map2d("values", values)
    c = _positive("slope", slope)
    _check_choice("order", order, _ORDERS)
    _check_choice("metric", metric, _METRICS)
    _check_choice("method", method, ("auto", "dilate", "scan", "levels", "lattice"))
    if method == "auto":
        if metric == "euclidean":
            method = "levels"
        else:
            # same result either way; iterated 3x3 dilation is faster for narrow transitions
            # (measured: 13 vs 32 ms CPU at 960x640 with 11 rounds, 4.8 vs 0.54 s at
            # 4608x3072 with 51 rounds)
            span = float(u.max()) - float(u.min())
            method = "dilate" if span <= AUTO_DILATE_ROUNDS * c else "scan"
    if method in ("dilate", "scan", "lattice") and metric == "euclidean":
        raise StackError(f"method={method!r} computes chessboard/octagonal metrics; use 'levels'")
    if method == "levels" and metric == "octagonal":
        raise StackError("the octagonal metric is computed by method='scan' or 'dilate'")
    if method == "lattice":
        raised, new = _lattice_raises(u, c, order, metric)
        out = u.copy()
        out.flat[raised] = new
        return out
    sign = 1.0 if order == "foreground" else -1.0
    work = u if sign > 0 else -u
    if method in ("dilate", "scan"):
        if metric == "octagonal":
            c = c / OCTAGONAL_EXCESS
        if method == "scan":
            out = _upper_envelope_scan(work, c, metric)
        else:
            out = _upper_envelope_dilate(work, c, metric)
    else:
        out = _upper_envelope_levels(work, c, metric, max_levels)
    return out if sign > 0 else -out


def _cell_coordinates(n_out: int, n_in: int) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's INTER_LINEAR sample positions: for each output index, the input cell (0 ..
    n_in - 2) and the fraction (0..1) inside it, clamped at the borders."""
    x = (np.arange(n_out, dtype=np.float64) + 0.5) * (n_in / n_out) - 0.5
    np.clip(x, 0.0, n_in - 1.0, out=x)
    cell = np.minimum(np.floor(x).astype(np.int64), max(n_in - 2, 0))
    return cell, x - cell


def lipschitz_upsample(values, shape: tuple[int, int], slope: float) -> tuple[np.ndarray, float]:
    """Upsample a map so that the result changes by at most ``slope`` per output pixel
    (Euclidean), given a map whose neighbours differ by at most ``slope`` per output pixel
    under the octagonal metric (:func:`lipschitz_envelope` with ``metric="octagonal"`` and the
    slope per input pixel scaled by the upsampling factor).

    Bilinear interpolation does not keep a Lipschitz bound: in a cell whose value rises by
    the full allowed step along both axes from one corner (a concave corner of a foreground,
    where two cones meet), its gradient is sqrt(2) times the bound. Such cells are
    interpolated instead on four triangles around the cell centre, with the centre value
    chosen among the two diagonals' midpoints and the corners' mean for the smallest
    steepest gradient. For octagonal-Lipschitz corner values the steepest triangle is at most
    1/cos(22.5 deg) = 1.0824 times the octagonal step, exactly the margin the octagonal
    metric keeps (checked over all corner configurations), so every cell ends within the
    bound; all other cells are bilinear (OpenCV's INTER_LINEAR, the same on shared edges, so
    the interpolant is continuous and its slope bound holds between any two pixels).

    Parameters
    ----------
    values : (h, w) float array, the map (interpolated in float32).
    shape : (H, W) output size, each at least the input's.
    slope : float, the bound per output pixel.

    Returns
    -------
    (H, W) float32 map and the worst ratio of a cell's steepest gradient to ``slope``
    (<= 1 means the bound holds everywhere; the caller shrinks the envelope's slope by this
    ratio and tries again when it does not, which only anisotropic scaling can cause).
    """
    plan = LipschitzUpsampling(values, shape, slope)
    return plan.apply(), plan.worst_ratio


class LipschitzUpsampling:
    """:func:`lipschitz_upsample` in two steps: the constructor finds the cells bilinear
    interpolation would make too steep and their four-triangle values (work at the map's
    resolution and on those cells' pixels only); :meth:`apply` is the bilinear upsampling
    with those pixels replaced. ``worst_ratio``: see :func:`lipschitz_upsample`."""

    def __init__(self, values, shape: tuple[int, int], slope: float):
        low = _map2d("values", values)
        c = _positive("slope", slope)
        (h, w), (big_h, big_w) = low.shape, (int(shape[0]), int(shape[1]))
        if big_h < h or big_w < w:
            raise StackError(f"shape {shape} is smaller than the map's {low.shape}")
        self.small = np.ascontiguousarray(low, dtype=np.float32)
        self.shape = (big_h, big_w)
        self.pixels: tuple[np.ndarray, np.ndarray] | None = None
        self.fixed: np.ndarray | None = None
        self.worst_ratio = 0.0
        if h < 2 or w < 2:
            return
        fx, fy = big_w / w, big_h / h  # output pixels per input pixel
        v = self.small
        # a bilinear patch's gradient is (a blend of its two x steps, a blend of its two y
        # steps): steepest at a corner, where it is (one x step, one y step). Steps in
        # float32: the values are small (relative to their minimum), so their differences
        # keep ~1e-6 of the bound's precision
        dx = np.diff(v, axis=1)
        dy = np.diff(v, axis=0)
        np.square(dx, out=dx)
        np.square(dy, out=dy)
        steep2 = np.maximum(dx[:-1], dx[1:])
        steep2 *= np.float32(1 / fx**2)
        steep_y = np.maximum(dy[:, :-1], dy[:, 1:])
        steep_y *= np.float32(1 / fy**2)
        steep2 += steep_y
        del dx, dy, steep_y
        risky = steep2 > np.float32(c * c * (1 - 1e-6))
        ci, cj = np.nonzero(risky)
        if ci.size == 0:
            self.worst_ratio = math.sqrt(float(steep2.max())) / c
            return
        f64 = np.float64
        a, b = v[ci, cj].astype(f64), v[ci, cj + 1].astype(f64)  # b: +x
        cc, d = v[ci + 1, cj].astype(f64), v[ci + 1, cj + 1].astype(f64)  # cc: +y
        best_m, best = None, None
        for m in ((a + d) / 2, (b + cc) / 2, (a + b + cc + d) / 4):
            t = _four_triangle_steepest(a, b, cc, d, m, fx, fy)
            if best is None:
                best_m, best = m, t
            else:
                better = t < best
                best_m = np.where(better, m, best_m)
                best = np.where(better, t, best)
        steep2[risky] = 0.0
        # the bilinear cells' float32 steps are below c * (1 - 1e-6); the triangles in float64
        self.worst_ratio = max(math.sqrt(float(steep2.max())), float(best.max())) / c
        # the output pixels inside each risky cell (a small rectangle per cell)
        row_cell, row_frac = _cell_coordinates(big_h, h)
        col_cell, col_frac = _cell_coordinates(big_w, w)
        r0 = np.searchsorted(row_cell, ci, side="left")
        r1 = np.searchsorted(row_cell, ci, side="right")
        c0 = np.searchsorted(col_cell, cj, side="left")
        c1 = np.searchsorted(col_cell, cj, side="right")
        ys_all, xs_all, vals = [], [], []
        for ny in np.unique(r1 - r0):
            for nx in np.unique(c1 - c0):
                k = np.flatnonzero((r1 - r0 == ny) & (c1 - c0 == nx))
                if k.size == 0 or ny == 0 or nx == 0:
                    continue
                ys = r0[k][:, None, None] + np.arange(ny)[None, :, None]
                xs = c0[k][:, None, None] + np.arange(nx)[None, None, :]
                ys, xs = np.broadcast_arrays(ys, xs)
                val = _four_triangle_value(
                    a[k][:, None, None], b[k][:, None, None], cc[k][:, None, None],
                    d[k][:, None, None], best_m[k][:, None, None],
                    col_frac[xs], row_frac[ys],
                )
                ys_all.append(ys.ravel())
                xs_all.append(xs.ravel())
                vals.append(val.ravel())
        if ys_all:
            self.pixels = (np.concatenate(ys_all), np.concatenate(xs_all))
            self.fixed = np.concatenate(vals).astype(np.float32)

    def apply(self) -> np.ndarray:
        """The (H, W) float32 upsampled map."""
        up = cv2.resize(self.small, self.shape[::-1], interpolation=cv2.INTER_LINEAR)
        if self.pixels is not None:
            up[self.pixels] = self.fixed
        return up


def _four_triangle_steepest(a, b, c, d, m, fx, fy):
    """Steepest gradient (per output pixel) of the four triangles (a, b, M), (b, d, M),
    (d, c, M), (c, a, M) of a cell with corners a (0,0), b (1,0), c (0,1), d (1,1) and centre
    value m at (1/2, 1/2)."""
    t = np.hypot((b - a) / fx, (2 * (m - a) - (b - a)) / fy)  # bottom
    t = np.maximum(t, np.hypot((d - b - 2 * (m - b)) / fx, (d - b) / fy))  # right
    t = np.maximum(t, np.hypot((d - c) / fx, (d - c - 2 * (m - c)) / fy))  # top
    return np.maximum(t, np.hypot((2 * (m - a) - (c - a)) / fx, (c - a) / fy))  # left


def _four_triangle_value(a, b, c, d, m, u, v):
    """The four-triangle interpolant at (u, v) in [0, 1]^2 (see _four_triangle_steepest)."""
    below_main = v <= u  # under the diagonal a-d
    below_anti = u + v <= 1  # under the diagonal b-c
    bottom = a + u * (b - a) + v * (2 * (m - a) - (b - a))
    right = b + (u - 1) * (d - b - 2 * (m - b)) + v * (d - b)
    top = c + u * (d - c) + (v - 1) * (d - c - 2 * (m - c))
    left = a + v * (c - a) + u * (2 * (m - a) - (c - a))
    return np.where(
        below_main, np.where(below_anti, bottom, right), np.where(below_anti, left, top)
    )


def halo_free_sensor_map(
    sensor_map_mm,
    *,
    aperture_radius_mm: float,
    pixel_pitch_mm: float,
    factor: float = HALO_FACTOR,
    order: str = "foreground",
    metric: str = "chessboard",
    method: str = "auto",
) -> np.ndarray:
    """Final sensor distance map ``S~`` (mm) from the preliminary one, satisfying Eq. 4 with
    the halo width multiplied by ``factor``. Pixels the correction does not touch keep their
    exact input value. Input and output: (H, W) float, mm; dtype preserved (float32/64)."""
    s0 = _map2d("sensor_map_mm", sensor_map_mm)
    if np.any(s0 <= 0):
        raise StackError("sensor_map_mm must be > 0 mm everywhere")
    c = halo_slope_limit(
        aperture_radius_mm=aperture_radius_mm, pixel_pitch_mm=pixel_pitch_mm, factor=factor
    )
    u0 = np.log(s0)
    u = lipschitz_envelope(u0, c, order=order, metric=metric, method=method)
    return np.where(u != u0, np.exp(u), s0).astype(s0.dtype, copy=False)


def halo_free_dpt(
    dpt_map,
    *,
    focal_length_mm: float,
    f_number: float,
    pixel_pitch_mm: float,
    factor: float = HALO_FACTOR,
    order: str = "foreground",
    metric: str = "chessboard",
    method: str = "auto",
) -> np.ndarray:
    """:func:`halo_free_sensor_map` for a map of focus positions in dioptres (H, W), e.g. a
    depth map for all-in-focus. The output is in dpt, dtype preserved. Foreground-favoured
    order raises the map (nearer focus) near the near side of depth edges."""
    from focusd.pipeline import optics

    p0 = _map2d("dpt_map", dpt_map)
    a = optics.aperture_radius_mm(focal_length_mm, f_number)
    s0 = np.asarray(optics.sensor_distance_mm(p0.astype(np.float64), focal_length_mm))
    s = halo_free_sensor_map(
        s0,
        aperture_radius_mm=a,
        pixel_pitch_mm=pixel_pitch_mm,
        factor=factor,
        order=order,
        metric=metric,
        method=method,
    )
    p = np.asarray(optics.dpt_from_sensor_distance(s, focal_length_mm))
    return np.where(s != s0, p, p0).astype(p0.dtype, copy=False)


def halo_free_index(
    index_map,
    *,
    blur_per_step_px: float,
    factor: float = HALO_FACTOR,
    order: str = "foreground",
    metric: str = "chessboard",
    method: str = "auto",
    nearest_is_high: bool = True,
) -> np.ndarray:
    """Halo correction in slice-index units, for stacks without optics.

    ``index_map`` (H, W) holds fractional slice indices into a stack whose blur radius grows
    by ``blur_per_step_px`` pixels per slice step. ``nearest_is_high`` says higher indices are
    focused nearer (so "foreground" raises the map); set False for stacks ordered far-to-near
    the other way round.
    """
    c = index_slope_limit(blur_per_step_px=blur_per_step_px, factor=factor)
    _check_choice("order", order, _ORDERS)
    if not nearest_is_high:
        order = "background" if order == "foreground" else "foreground"
    return lipschitz_envelope(index_map, c, order=order, metric=metric, method=method)


# --------------------------------------------------------------------------------------------
# Algorithm 1 as written (slow; the reference the fast forms are tested against)


def halo_free_reference(
    sensor_map_mm,
    *,
    aperture_radius_mm: float,
    pixel_pitch_mm: float,
    factor: float = HALO_FACTOR,
    order: str = "foreground",
    clamp: str = "log",
) -> np.ndarray:
    """Algorithm 1 literally: for each sensor distance s (decreasing for "foreground",
    increasing for "background"), dilate the set ``S~ == s`` one pixel at a time with a 3x3
    element up to the image diagonal and clamp each newly reached pixel at radius r.

    ``clamp="log"`` clamps ``ln S~`` to ``ln s +/- c r`` (the exact integral of Eq. 4, the form
    :func:`halo_free_sensor_map` computes); ``clamp="linear"`` is the paper's first-order
    ``s +/- (s / A) r pitch / factor``. O(levels x diagonal x pixels): small images only.
    """
    s0 = _map2d("sensor_map_mm", sensor_map_mm).astype(np.float64)
    if np.any(s0 <= 0):
        raise StackError("sensor_map_mm must be > 0 mm everywhere")
    _check_choice("order", order, _ORDERS)
    _check_choice("clamp", clamp, ("log", "linear"))
    c = halo_slope_limit(
        aperture_radius_mm=aperture_radius_mm, pixel_pitch_mm=pixel_pitch_mm, factor=factor
    )
    work = np.log(s0) if clamp == "log" else s0.copy()
    levels = np.unique(work)
    if order == "foreground":
        levels = levels[::-1]
    h, w = work.shape
    diagonal = int(math.ceil(math.hypot(h, w)))
    for s in levels:
        reached = work == s
        if not reached.any():
            continue
        for r in range(1, diagonal + 1):
            grown = cv2.dilate(reached.view(np.uint8), _KERNEL3).astype(bool)
            ring = grown & ~reached
            if not ring.any():
                break
            if clamp == "log":
                lo, hi = s - c * r, s + c * r
            else:
                lo, hi = s - s * c * r, s + s * c * r
            work[ring] = np.clip(work[ring], lo, hi)
            reached = grown
    out = np.exp(work) if clamp == "log" else work
    return np.where(out != s0, out, s0)


# --------------------------------------------------------------------------------------------
# Independent checker


@dataclass(frozen=True)
class HaloViolations:
    """Worst violation of the slope bound over pixel pairs (Euclidean pixel distances).

    ``worst_ratio``: max over pairs of ``|delta value| / (slope * distance)``; <= 1 means
    halo-free. ``n_violating_pairs``: pairs above the bound beyond the tolerance.
    ``worst_pair``: ((row, col), (row, col)) of the worst pair. ``radius_px``: the largest
    pair distance examined (pairs farther apart cannot violate the bound).
    ``worst_log_slope_per_mm`` / ``allowed_log_slope_per_mm``: for sensor maps, the worst
    ``|delta S| / (S |delta p|)`` on the sensor and Eq. 4's ``1 / (factor A)``, in 1/mm.
    """

    worst_ratio: float
    n_violating_pairs: int
    worst_pair: tuple[tuple[int, int], tuple[int, int]] | None
    radius_px: int
    worst_log_slope_per_mm: float | None = None
    allowed_log_slope_per_mm: float | None = None

    @property
    def ok(self) -> bool:
        return self.n_violating_pairs == 0


def lipschitz_violations(
    values, slope: float, *, max_radius_px: int | None = None, rtol: float = 1e-9
) -> HaloViolations:
    """Brute force over all pixel offsets within the relevant radius: every pair (p, q) with
    ``0 < |p - q| <= R`` (Euclidean), ``R = ceil(range / slope)`` capped by ``max_radius_px``.
    A pair violates when ``|u(p) - u(q)| > slope |p - q| (1 + rtol)``."""
    u = _map2d("values", values).astype(np.float64)
    c = _positive("slope", slope)
    h, w = u.shape
    span = float(u.max() - u.min())
    radius = int(math.ceil(span / c)) if span > 0 else 0
    radius = min(radius, int(math.ceil(math.hypot(h, w))))
    if max_radius_px is not None:
        radius = min(radius, int(max_radius_px))
    worst, count, pair = 0.0, 0, None
    for dy in range(0, radius + 1):
        for dx in range(-radius, radius + 1):
            if (dy == 0 and dx <= 0) or dy * dy + dx * dx > radius * radius:
                continue
            if dy >= h or abs(dx) >= w:
                continue
            dist = math.hypot(dy, dx)
            a = u[dy:, max(dx, 0) : w + min(dx, 0)]
            b = u[: h - dy, max(-dx, 0) : w - max(dx, 0)]
            diff = np.abs(a - b)
            allowed = c * dist
            count += int(np.count_nonzero(diff > allowed * (1 + rtol)))
            i = int(np.argmax(diff))
            ratio = float(diff.flat[i]) / allowed
            if ratio > worst:
                worst = ratio
                y, x = divmod(i, diff.shape[1])
                pair = ((y + dy, x + max(dx, 0)), (y, x + max(-dx, 0)))
    return HaloViolations(worst, count, pair, radius)


def halo_violations(
    sensor_map_mm,
    *,
    aperture_radius_mm: float,
    pixel_pitch_mm: float,
    factor: float = HALO_FACTOR,
    max_radius_px: int | None = None,
    rtol: float = 1e-9,
) -> HaloViolations:
    """Check a sensor distance map (H, W, mm) against Eq. 4 with halo widths times
    ``factor``: for every pixel pair, ``|ln S(p) - ln S(q)| <= |p - q| pitch / (factor A)``."""
    s = _map2d("sensor_map_mm", sensor_map_mm).astype(np.float64)
    if np.any(s <= 0):
        raise StackError("sensor_map_mm must be > 0 mm everywhere")
    c = halo_slope_limit(
        aperture_radius_mm=aperture_radius_mm, pixel_pitch_mm=pixel_pitch_mm, factor=factor
    )
    v = lipschitz_violations(np.log(s), c, max_radius_px=max_radius_px, rtol=rtol)
    allowed = 1.0 / (float(factor) * float(aperture_radius_mm))
    return HaloViolations(
        v.worst_ratio,
        v.n_violating_pairs,
        v.worst_pair,
        v.radius_px,
        worst_log_slope_per_mm=v.worst_ratio * allowed,
        allowed_log_slope_per_mm=allowed,
    )


# --------------------------------------------------------------------------------------------
# The bound from the stack itself (plain folders of images without optics)


@dataclass(frozen=True)
class BlurPerStep:
    """Measured growth of the blur radius per slice step.

    ``px_per_step``: median over tiles (the estimate). ``spread``: interquartile range over
    tiles (px/step). ``n_tiles``: tiles used. ``per_tile``: each tile's estimate.
    """

    px_per_step: float
    spread: float
    n_tiles: int
    per_tile: np.ndarray


def _disc_kernel(radius: float) -> np.ndarray:
    # Pillbox with anti-aliased rim (4x4 supersampling per pixel), unit sum.
    if radius < 0.25:
        return np.ones((1, 1), np.float32)
    half = int(math.ceil(radius))
    sub = (np.arange(4) + 0.5) / 4 - 0.5
    grid = np.arange(-half, half + 1)
    yy = (grid[:, None, None, None] + sub[None, None, :, None]) ** 2
    xx = (grid[None, :, None, None] + sub[None, None, None, :]) ** 2
    k = ((yy + xx) <= radius * radius).mean(axis=(2, 3)).astype(np.float32)
    return k / k.sum()


def estimate_blur_per_step(
    stack_gray,
    index_map,
    *,
    tile: int = 32,
    max_offset: int = 2,
    max_radius_px: float = 12.0,
    n_tiles: int = 48,
    max_index_spread: float = 0.75,
    order=None,
    before_reading=None,
    guide=None,
) -> BlurPerStep:
    """Estimate how many pixels the blur radius grows per slice step, from the stack itself.

    For well-textured tiles whose sharpest slice ``k`` (median of ``index_map`` in the tile)
    is nearly constant, the sharp slice is blurred with discs of increasing radius and
    compared with its neighbours ``k +/- m``; the best radius ``rho_m`` gives
    ``b^2 = sum(rho_m^2) / sum(m^2)`` over the offsets present on both sides (for which the
    object's sub-slice offset cancels). The inverse of ``b`` (times the halo factor) is the
    halo slope bound in index units (:func:`index_slope_limit`).

    Parameters
    ----------
    stack_gray : (Z, H, W) array, any real dtype
        Aligned luminance stack (a (Z, H, W, C) stack is reduced to its channel mean per tile).
    index_map : (H, W) float
        Fractional index of the sharpest slice (engineer B's ``DepthResult.index``).
    tile, max_offset, max_radius_px, n_tiles, max_index_spread
        Tile size (px), largest slice offset m used, largest disc radius tried (px), number of
        best-textured tiles used, largest inter-quartile range of the index inside a tile.
    order : (Z,) int, optional
        Stack index of each rank when ``index_map`` counts slices in sorted focus order
        (e.g. ``DepthResult.order`` with ``DepthResult.sorted_index``); default identity.
    before_reading : callable, optional
        Called with the stack indices (sorted list of int) of the slices about to be read,
        before any of them is: a stack whose slices are aligned on demand
        (``PreparedStack(warp="selected")``) aligns only those. Slices it is not called for
        are never read.
    guide : (h, w) float array, optional
        The luminance of each pixel's sharpest slice (``DepthResult.guide``), at the
        resolution of ``index_map`` or a lower one. The tiles are then ranked by its
        detail (mean squared 3x3 Laplacian over each tile) instead of by reading every
        flat tile's sharpest slice: only the slices of the ``n_tiles`` tiles used are read
        (at 12 MP a plain folder's estimate then aligns about half the slices, not all).

    Raises StackError when the stack has too few slices or no usable tile.
    """
    st = np.asarray(stack_gray)
    if st.ndim not in (3, 4):
        raise StackError(f"stack_gray must be (Z, H, W) or (Z, H, W, C), got shape {st.shape}")
    z, h, w = st.shape[:3]
    if z < 3:
        raise StackError("estimate_blur_per_step needs at least 3 slices")
    rank_to_slice = np.arange(z) if order is None else np.asarray(order, dtype=np.int64)
    if rank_to_slice.shape != (z,):
        raise StackError(f"order must have one entry per slice ({z}), got {rank_to_slice.shape}")
    idx = _map2d("index_map", index_map)
    if idx.shape != (h, w):
        raise StackError(f"index_map shape {idx.shape} does not match the stack's {(h, w)}")
    if guide is not None:
        guide = np.asarray(guide, np.float32)
        if guide.ndim != 2 or guide.shape[0] > h or guide.shape[1] > w:
            raise StackError(f"guide must be a 2-D map no larger than the index map {(h, w)}, "
                             f"got shape {guide.shape}")
    pad = int(math.ceil(max_radius_px)) + 1
    tile = int(max(8, min(tile, min(h, w) // 4)))
    flat = _flat_tiles(idx, tile, max_index_spread, z)
    read = _reader(before_reading, rank_to_slice)
    candidates = _tile_details(st, flat, tile, guide, rank_to_slice, read)
    if not candidates:
        raise StackError("no flat, textured tile to measure the blur growth on; give the optics")
    candidates.sort(reverse=True)
    read({k + d for _, _, _, k in candidates[:n_tiles]
          for d in range(-max_offset, max_offset + 1) if 0 <= k + d < z})
    radii = np.arange(0.0, max_radius_px + 1e-9, 0.25)
    kernels = [_disc_kernel(r) for r in radii]
    per_tile = []
    for _, y, x, k in candidates[:n_tiles]:
        # padded region, clipped to the image (the blur reflects at the image border)
        y0, x0 = max(y - pad, 0), max(x - pad, 0)
        y1, x1 = min(y + tile + pad, h), min(x + tile + pad, w)
        region = _gray(st[rank_to_slice[k], y0:y1, x0:x1])
        inner = (slice(y - y0, y - y0 + tile), slice(x - x0, x - x0 + tile))
        # (radii, tile, tile): every disc blur of the sharp tile, compared at once below
        blurred = np.stack([
            cv2.filter2D(region, -1, kern, borderType=cv2.BORDER_REFLECT)[inner] for kern in kernels
        ])
        blurred_means = np.maximum(blurred.mean(axis=(1, 2), dtype=np.float64), 1e-12)
        num, den = 0.0, 0.0
        for m in range(1, max_offset + 1):
            if k - m < 0 or k + m > z - 1:
                break
            for kk in (k - m, k + m):
                target = _gray(st[rank_to_slice[kk], y : y + tile, x : x + tile])
                gains = (float(target.mean()) / blurred_means).astype(np.float32)
                errs = ((blurred * gains[:, None, None] - target) ** 2).mean(
                    axis=(1, 2), dtype=np.float64)
                j = int(np.argmin(errs))
                rho = radii[j]
                if 0 < j < len(radii) - 1:  # parabolic refinement
                    e0, e1, e2 = errs[j - 1], errs[j], errs[j + 1]
                    curv = e0 - 2 * e1 + e2
                    if curv > 0:
                        rho += 0.25 * 0.5 * (e0 - e2) / curv
                num += rho * rho
                den += m * m
        if den > 0:
            per_tile.append(math.sqrt(num / den))
    if not per_tile:
        raise StackError("no tile with neighbours on both sides to measure the blur growth on")
    arr = np.asarray(per_tile)
    q1, med, q3 = np.percentile(arr, [25, 50, 75])
    return BlurPerStep(float(med), float(q3 - q1), int(arr.size), arr)


def _flat_tiles(idx: np.ndarray, tile: int, max_index_spread: float, z: int) -> list:
    """``(y, x, k)`` of the tiles whose sharpest slice index is nearly constant (inter-quartile
    range at most ``max_index_spread``), ``k`` its median rounded, with a slice on either
    side; in row-major order."""
    h, w = idx.shape
    # Quartiles of every tile at once (one percentile call per tile cost ~1 s at 12 MP).
    ny, nx = (h - tile) // tile + 1, (w - tile) // tile + 1
    tiles = idx[: ny * tile, : nx * tile].reshape(ny, tile, nx, tile).transpose(0, 2, 1, 3)
    quartiles = np.percentile(tiles.reshape(ny, nx, tile * tile), [25, 50, 75], axis=-1)
    flat = []
    for ty in range(ny):
        for tx in range(nx):
            q1, med, q3 = quartiles[:, ty, tx]
            k = int(round(med))
            if q3 - q1 <= max_index_spread and 1 <= k <= z - 2:
                flat.append((ty * tile, tx * tile, k))
    return flat


def _tile_details(st, flat: list, tile: int, guide, rank_to_slice, read) -> list:
    """``(detail, y, x, k)`` of each flat tile: the mean squared 3x3 Laplacian of its sharp
    slice ``k``, or with ``guide`` of the guide over it (no slice read)."""
    if guide is not None and flat:
        detail = _guide_detail(flat, guide, tile, st.shape[1:3])
        return [(float(e), y, x, k) for e, (y, x, k) in zip(detail, flat, strict=True)]
    read({k for _, _, k in flat})
    out = []
    for y, x, k in flat:
        sharp = _gray(st[rank_to_slice[k], y : y + tile, x : x + tile])
        lap = cv2.Laplacian(sharp, cv2.CV_32F)
        out.append((float(np.mean(lap * lap)), y, x, k))
    return out


def _guide_detail(flat: list, guide, tile: int, shape: tuple[int, int]) -> np.ndarray:
    """The mean squared 3x3 Laplacian of ``guide`` over each tile ``(y, x, k)`` of ``flat``
    (``tile`` px square in an image of ``shape``), the guide at that resolution or a lower one:
    its footprint there, at least one pixel."""
    g = np.asarray(guide, np.float32)
    gh, gw = g.shape
    h, w = shape
    lap = cv2.Laplacian(g, cv2.CV_32F)
    sums = cv2.integral(lap * lap, sdepth=cv2.CV_64F)
    corners = np.asarray([(y, x) for y, x, _ in flat], np.float64)
    y0 = np.minimum(np.floor(corners[:, 0] * gh / h).astype(np.int64), gh - 1)
    x0 = np.minimum(np.floor(corners[:, 1] * gw / w).astype(np.int64), gw - 1)
    y1 = np.clip(np.ceil((corners[:, 0] + tile) * gh / h).astype(np.int64), y0 + 1, gh)
    x1 = np.clip(np.ceil((corners[:, 1] + tile) * gw / w).astype(np.int64), x0 + 1, gw)
    total = sums[y1, x1] - sums[y0, x1] - sums[y1, x0] + sums[y0, x0]
    return total / ((y1 - y0) * (x1 - x0))


def _reader(before_reading, rank_to_slice):
    """``read(ranks)``: tells ``before_reading`` the stack indices of ``ranks`` (once each)."""
    told: set[int] = set()

    def read(ranks) -> None:
        if before_reading is None:
            return
        new = sorted({int(rank_to_slice[r]) for r in ranks} - told)
        if new:
            before_reading(new)
            told.update(new)

    return read


def _gray(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float32)
    return a.mean(axis=2) if a.ndim == 3 else a
