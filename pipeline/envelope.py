"""The halo-free map of a composite (Eq. 4, Algorithm 1), at map resolution.

:func:`halo_free_map` takes a preliminary map (sensor distances or slice ranks, whichever
unit system the stack composites in: :mod:`focusd.pipeline.units`) to its halo-free
envelope: with only the pixels whose depth rests on their own detail as halo sources
(:func:`trusted_envelope`), with the slope scaled for the upsampling that follows
(:func:`map_slope`), and kept within the focus range of the slices that see each pixel
(:func:`within_view`). The envelopes themselves are :mod:`focusd.pipeline.halo`'s.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from focusd.pipeline import halo

__all__ = [
    "halo_free_map",
    "lattice_envelope",
    "log_envelope",
    "map_slope",
    "trusted_envelope",
    "trusted_pixels",
    "within_view",
]


def trusted_pixels(map_depth, min_confidence: float) -> np.ndarray | None:
    """Pixels whose depth may constrain their neighbours (map resolution, (h, w) bool); None
    when all may. A pixel constrains its neighbours when its depth rests on detail of its own
    (``DepthResult.supported``), is its own measurement, not the fill's
    (``DepthResult.measured``), and, with ``min_confidence``, is that confident."""
    supported = getattr(map_depth, "supported", None)
    trusted = None if supported is None else supported.copy()
    measured = getattr(map_depth, "measured", None)
    if measured is not None:
        trusted = measured.copy() if trusted is None else trusted & measured
    if min_confidence > 0:
        confident = map_depth.confidence >= min_confidence
        trusted = confident if trusted is None else trusted & confident
    if trusted is None or trusted.all() or not trusted.any():
        return None
    return trusted


def trusted_envelope(u0, trusted, order: str, envelope, floor_out: dict | None = None):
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


def log_envelope(
    prelim: np.ndarray, slope: float, order: str, metric: str, trusted: np.ndarray | None,
    floor_out: dict | None = None,
) -> np.ndarray:
    """Halo-free sensor map ``exp(envelope(ln S0))`` for the chessboard and octagonal
    metrics (:func:`halo.envelope_raises`, the lattice envelope): ``ln S0`` in float64, and
    ``exp`` only on the pixels the envelope moved (the others keep S0 exactly). With
    ``trusted``, only trusted pixels are sources (:func:`trusted_envelope`). Peak memory: the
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
    f = trusted_envelope(u, trusted, order, lambda v, o: lattice_envelope(v, slope, o, metric),
                         floor_out)
    moved = f != u
    final[moved] = np.exp(f[moved])
    if floor_out is not None:
        floor_out["floor"] = np.exp(floor_out["floor"])
    return final


def lattice_envelope(u0: np.ndarray, slope: float, order: str, metric: str) -> np.ndarray:
    """The ``slope``-Lipschitz envelope of ``u0`` (float64) in ``metric``: the lattice
    envelope for chessboard and octagonal (untouched pixels keep their exact value), level
    distance transforms for Euclidean."""
    if metric in ("chessboard", "octagonal"):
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


def map_slope(slope: float, metric: str, shape: tuple[int, int],
              map_shape: tuple[int, int]) -> float:
    """The envelope's slope per map pixel for ``slope`` per frame pixel.

    At the frames' resolution (``map_shape == shape``) it is ``slope``. At a lower map
    resolution the final map is upsampled by :func:`halo.lipschitz_upsample`, whose steepest
    gradient is at most 1.0824 times the map's largest axis step (per frame pixel): the
    octagonal envelope keeps exactly that margin, so it runs at ``slope`` times the
    upsampling factor; the chessboard and Euclidean ones allow full axis steps, so theirs is
    divided by 1.0824. Less 1e-3 for float32 rounding of the upsampled map."""
    if tuple(map_shape) == tuple(shape):
        return slope
    (h, w), (hm, wm) = shape, map_shape
    factor = min(w / wm, h / hm)
    margin = 1.0 if metric == "octagonal" else 1.0 / halo.OCTAGONAL_EXCESS
    return slope * factor * margin * (1.0 - 1e-3)


def within_view(final, slope: float, metric: str, coverage, shape: tuple[int, int],
                map_shape: tuple[int, int], units) -> np.ndarray:
    """The halo-free ``final`` map (map resolution, in ``units``) kept within the focus range
    of the slices that see each pixel, and still halo-free: the limits are replaced by their
    largest (smallest) ``slope``-Lipschitz map below (above), so that the clamp, a minimum
    (maximum) of Lipschitz maps, keeps the bound; the gather's own clamp to the slices that
    see a pixel then binds nowhere. ``coverage``: (lowest, highest) sorted rank of the slices
    that see each frame pixel ((H, W) uint16), or None when every slice sees every pixel."""
    if coverage is None:
        return final
    h, w = shape
    hm, wm = map_shape
    k = (int(math.ceil(h / hm)) | 1, int(math.ceil(w / wm)) | 1)
    kernel = np.ones(k, np.uint8)
    lo, hi = coverage
    if (hm, wm) != (h, w):
        # the most restrictive limit within each map cell
        lo = cv2.resize(cv2.dilate(lo, kernel), (wm, hm), interpolation=cv2.INTER_NEAREST)
        hi = cv2.resize(cv2.erode(hi, kernel), (wm, hm), interpolation=cv2.INTER_NEAREST)
    ps = units.to_envelope(np.sort(units.slice_focus))
    u = units.to_envelope(final)
    # (a limit every slice reaches binds nowhere: no envelope needed)
    upper = lattice_envelope(ps[hi], slope, "background", metric) if hi.min() < len(ps) - 1 \
        else np.full(u.shape, ps[-1])
    lower = lattice_envelope(ps[lo], slope, "foreground", metric) if lo.max() > 0 \
        else np.full(u.shape, ps[0])
    clamped = np.clip(u, lower, upper)
    return units.from_envelope(clamped, u, final)


def halo_free_map(prelim, units, *, order: str, factor: float, metric: str, trusted,
                  coverage, shape: tuple[int, int], map_shape: tuple[int, int],
                  shrink: float = 1.0):
    """``(final, slope, floor)``: the halo-free map of the preliminary map ``prelim`` ((h, w)
    float64 in ``units``), at map resolution.

    ``order`` is the envelope's ("foreground" raises the map; the unit system may turn it for
    its direction), ``factor`` widens the halo, ``metric`` is Eq. 4's, ``trusted``
    (:func:`trusted_pixels`) the halo sources, ``coverage`` as for :func:`within_view`, and
    ``shrink`` scales the slope down (for an upsampling that needs a smaller one). ``slope``
    is the bound per frame pixel (None when the unit system cannot tell it: the map is then
    returned as it is, with a note), ``floor`` the focus limit the trusted pixels impose."""
    slope, order = units.halo_slope(factor, order)
    if slope is None:
        return prelim, None, None
    c = map_slope(slope, metric, shape, map_shape) * shrink
    final, floor = units.envelope(prelim, c, order, metric, trusted)
    return within_view(final, c, metric, coverage, shape, map_shape, units), slope, floor
