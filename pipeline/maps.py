"""Maps at two resolutions: where depth was measured ("map resolution") and the frames'.

Depth, and every map derived from it (the requested defocus, the preliminary and the halo-free
sensor maps), live at the resolution depth from focus ran at: they hold no more detail than
the depth. The frames' resolution is reached only when a map is read:

* :class:`UpsampledDepth`: a DepthResult seen at the frames' resolution, each map upsampled
  (bilinear) on first access;
* :class:`FullSizeMap`: a map-resolution sensor (or slice-index) map at the frames'
  resolution, a block of rows at a time as the gather reads it, upsampled so that a halo
  bound (a slope bound, :class:`focusd.pipeline.halo.LipschitzUpsampling`) still holds;
* :func:`resize_map`, :func:`sensor_map_mm`: the two conversions everything else uses.
"""

from __future__ import annotations

import math
import threading

import cv2
import numpy as np

from focusd.pipeline import halo, optics

__all__ = ["FullSizeMap", "UpsampledDepth", "resize_map", "sensor_map_mm"]


def sensor_map_mm(depth_dpt: np.ndarray, focal_length_mm: float) -> np.ndarray:
    """Thin-lens sensor distance (float64 mm) of every pixel's depth (``depth_dpt``, (H, W),
    dioptres), a megapixel block at a time (whole-image float64 temporaries would triple the
    map's memory at the peak)."""
    h, w = depth_dpt.shape
    out = np.empty((h, w), np.float64)
    rows = max(1, (1 << 20) // max(w, 1))
    for y in range(0, h, rows):
        out[y : y + rows] = optics.sensor_distance_mm(
            depth_dpt[y : y + rows].astype(np.float64), focal_length_mm
        )
    return out


def resize_map(m: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of an (h, w) map to ``shape`` (H, W): float32 (float64 stays
    float64)."""
    dtype = np.float64 if m.dtype == np.float64 else np.float32
    if m.shape == tuple(shape):
        return np.asarray(m, dtype)
    return cv2.resize(
        np.ascontiguousarray(m, dtype=dtype),
        (shape[1], shape[0]),
        interpolation=cv2.INTER_LINEAR,
    )


# The halo-free map is computed at depth resolution and upsampled with a bound-keeping
# interpolation: a little below the full-resolution envelope in quality, far cheaper in time
# and memory on large frames (benchmarks/bench_composite.py --large; docs/presets.md).
class FullSizeMap:
    """A map-resolution map (sensor distances in mm, or slice indices) at the frames'
    resolution: ``rows(y0, y1)`` gives float64 rows (what the gather asks for, a block at a
    time) and ``full()`` the whole (H, W) float64 map, both from one upsampling of ``ln S``
    (float32, relative to the map's minimum) for sensor distances (``log=True``) - the halo
    bound is a slope bound on ``ln S`` - or of the slice index. With ``slope`` (per frame
    pixel, in those units) the upsampling keeps that bound (:func:`halo.lipschitz_upsample`;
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
                self._up = resize_map(self._small(), self.shape)
            else:
                self.prepare()
                self._up = self._plan.apply()
        return self._up

    def rows(self, y0: int, y1: int) -> np.ndarray:
        """Rows ``y0:y1`` of the (H, W) map, float64."""
        if self.m.shape == self.shape:
            return self.m[y0:y1]
        r = self._upsampled()[y0:y1].astype(np.float64)
        if self.log:
            r += self._base
            np.exp(r, out=r)
        return r

    def full(self) -> np.ndarray:
        """The whole (H, W) float64 map."""
        if self.m.shape == self.shape:
            return self.m
        return full_rows(self.rows, self.shape)


def full_rows(rows, shape: tuple[int, int]) -> np.ndarray:
    """The (H, W) float64 map that ``rows(y0, y1)`` gives a megapixel block of rows at a
    time."""
    h, w = shape
    out = np.empty((h, w), np.float64)
    step = max(1, (1 << 20) // max(w, 1))
    for y in range(0, h, step):
        out[y : y + step] = rows(y, min(y + step, h))
    return out


class UpsampledDepth:
    """A DepthResult measured at a lower resolution, seen at the frames' resolution: the same
    attributes, each (H, W) map upsampled (bilinear, float32) on first access and kept, so
    maps nobody reads are never allocated at full size. ``low`` is the measured result."""

    _MAPS = ("depth", "confidence", "index", "sorted_index", "peak_measure", "raw_depth",
             "guide", "supported", "measured")

    def __init__(self, low, shape: tuple[int, int], scale: float):
        self.low = low
        self.shape = tuple(shape)
        self.extra = {**low.extra, "scale": scale}
        self._maps: dict[str, np.ndarray] = {}
        self._lock = threading.RLock()  # "index" may resolve "sorted_index" inside

    @property
    def depth_dpt(self) -> np.ndarray | None:
        """``depth`` in dioptres, or None in slice-index units (see ``DepthResult``)."""
        return self.depth if self.low.units == "dpt" else None

    def uncached(self, name: str) -> np.ndarray:
        """The (H, W) map ``name`` as attribute access gives it, without keeping it: for a
        caller that needs it once (a full-size map is 48 MB at 12 MP)."""
        with self._lock:
            if name in self._maps or name not in ("depth", "sorted_index", "confidence",
                                                  "peak_measure", "raw_depth", "guide"):
                return getattr(self, name)
            return resize_map(getattr(self.low, name), self.shape)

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
                elif name in ("supported", "measured"):
                    low = getattr(self.low, name, None)
                    self._maps[name] = None if low is None else cv2.resize(
                        low.view(np.uint8), self.shape[::-1], interpolation=cv2.INTER_NEAREST
                    ).astype(bool)
                else:
                    self._maps[name] = resize_map(getattr(self.low, name), self.shape)
            return self._maps[name]
