"""Defocus maps ``C*`` and preliminary sensor distance maps (paper sections 3.1-3.2, 5.1-5.2).

Depth maps are in dioptres (the object's own in-focus lens position), defocus maps in mm on
the sensor (signed, paper Eq. 1 convention), sensor maps in mm. Each function works on
(H, W) maps and returns float64 (float32 inputs give float32 where noted).
"""

from __future__ import annotations

import math

import numpy as np

from focusd.pipeline import optics
from focusd.pipeline.errors import StackError

__all__ = [
    "achieved_defocus_mm",
    "allfocus_defocus",
    "defocus_to_rgb",
    "flip_index_map",
    "flip_sensor_map",
    "preliminary_sensor_map",
    "reduced_defocus",
]


def _depth(name: str, depth) -> np.ndarray:
    d = np.asarray(depth)
    if d.ndim != 2 or d.size == 0:
        raise StackError(f"{name} must be a non-empty (H, W) map, got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise StackError(f"{name} must be finite everywhere")
    return d.astype(np.float64, copy=False)


def allfocus_defocus(depth_dpt) -> np.ndarray:
    """``C* = 0`` everywhere (section 5.2, N* = infinity): (H, W) float64 zeros, mm."""
    return np.zeros_like(_depth("depth_dpt", depth_dpt))


def reduced_defocus(
    depth_dpt, *, focus_dpt: float, f_number_virtual: float, focal_length_mm: float
) -> np.ndarray:
    """Eq. 2: ``C*`` of a virtual camera focused at ``focus_dpt`` with f-number
    ``f_number_virtual`` (which may be smaller than any real lens). (H, W) float64, mm."""
    d = _depth("depth_dpt", depth_dpt)
    return np.asarray(
        optics.requested_defocus_mm(
            d,
            focus_dpt=float(focus_dpt),
            focal_length_mm=focal_length_mm,
            f_number_virtual=f_number_virtual,
        ),
        dtype=np.float64,
    )


def preliminary_sensor_map(
    depth_dpt, requested_defocus_mm, *, focal_length_mm: float, f_number: float
) -> np.ndarray:
    """Eq. 3: ``S0 = S_hat (1 - 2 N C* / f)``, the per-pixel sensor distance (mm) whose blur with
    the stack's own aperture equals ``C*``. ``requested_defocus_mm`` broadcasts (0 for
    all-in-focus, where ``S0 = S_hat``)."""
    d = _depth("depth_dpt", depth_dpt)
    c = np.asarray(requested_defocus_mm, dtype=np.float64)
    if c.ndim == 2 and c.shape != d.shape:
        raise StackError(f"requested_defocus_mm shape {c.shape} does not match depth {d.shape}")
    return np.asarray(
        optics.preliminary_sensor_distance(
            d, c, focal_length_mm=focal_length_mm, f_number=f_number
        ),
        dtype=np.float64,
    ) * np.ones_like(d)


def flip_sensor_map(depth_dpt, *, focus_dpt: float, k: float, focal_length_mm: float) -> np.ndarray:
    """Section 5.1: ``S0 = S + k (S - S_hat)``, depth flipped about the focus plane (mm).
    ``k = N / N* - 1`` reproduces Eq. 2 + Eq. 3 exactly (k = 1: two stops wider)."""
    d = _depth("depth_dpt", depth_dpt)
    return np.asarray(
        optics.flip_sensor_distance(
            d, focus_dpt=float(focus_dpt), k=k, focal_length_mm=focal_length_mm
        ),
        dtype=np.float64,
    )


def flip_index_map(index_map, *, focus_index: float, k: float) -> np.ndarray:
    """The flip form in fractional slice-index units, for stacks without optics:
    ``t = i_focus + k (i_focus - i_object)`` (exact when dioptres are evenly spaced and S
    varies little over the sweep, which holds for any lens focused beyond a few focal
    lengths)."""
    i = _depth("index_map", index_map)
    if not math.isfinite(float(k)):
        raise StackError(f"k must be finite, got {k!r}")
    return float(focus_index) + float(k) * (float(focus_index) - i)


def achieved_defocus_mm(
    depth_dpt, sensor_map_mm, *, focal_length_mm: float, f_number: float
) -> np.ndarray:
    """Eq. 1 at the chosen sensor distances: the blur (mm, signed) a composite built from
    ``sensor_map_mm`` gives each pixel with the stack's aperture, ``A (1 - S~/S_hat)``."""
    d = _depth("depth_dpt", depth_dpt)
    s = np.asarray(sensor_map_mm, dtype=np.float64)
    a = optics.aperture_radius_mm(focal_length_mm, f_number)
    s_hat = np.asarray(optics.sensor_distance_mm(d, focal_length_mm))
    return a * (1.0 - s / s_hat)


_ORANGE = np.array([255.0, 128.0, 0.0])


def defocus_to_rgb(defocus, *, max_abs: float | None = None) -> np.ndarray:
    """Colour a defocus map like the paper's figures: white = sharp, orange = blurry, with
    saturation proportional to ``|C|`` (saturated at ``max_abs``, default the map's max).

    Returns (H, W, 3) uint8 RGB. Works in any unit (mm, pixels, slice steps)."""
    c = np.abs(np.asarray(defocus, dtype=np.float64))
    if c.ndim != 2:
        raise StackError(f"defocus must be an (H, W) map, got shape {c.shape}")
    top = float(max_abs) if max_abs is not None else float(c.max(initial=0.0))
    sat = np.clip(c / top, 0.0, 1.0) if top > 0 else np.zeros_like(c)
    rgb = 255.0 * (1.0 - sat[..., None]) + _ORANGE * sat[..., None]
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
