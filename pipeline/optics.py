"""Thin-lens optics in the units focusd uses everywhere.

Object-side focus and depth are in **dioptres** (1/m, 0 = infinity, libcamera's LensPosition);
sensor-side lengths (focal length ``f``, aperture radius ``A = f/(2N)``, sensor distance ``S``,
pixel pitch) are in **mm**; blur radii are signed and in mm or pixels as named.

Working in dioptres keeps every formula finite at infinity focus: the thin-lens law
``1/S = 1/f - P/1000`` gives ``S = f / (1 - f P / 1000)`` and the paper's Eq. 1
``C = A (1 - S/S_hat)`` becomes ``C = A * S(P) * (P_hat - P) / 1000`` with no difference of two
nearly equal sensor distances (which loses digits when ``S`` is close to ``f``).

References: Jacobs, Baek & Levoy, "Focal Stack Compositing for Depth of Field Control",
Eqs. 1-3 and section 5.1.
"""

from __future__ import annotations

import math

import numpy as np

from focusd.pipeline.errors import StackError

__all__ = [
    "aperture_radius_mm",
    "blur_radius_px",
    "dpt_from_distance_m",
    "dpt_from_sensor_distance",
    "flip_factor_from_f_numbers",
    "flip_sensor_distance",
    "fractional_rank",
    "position_at_rank",
    "preliminary_sensor_distance",
    "requested_defocus_mm",
    "sensor_distance_mm",
    "signed_defocus_mm",
    "sorted_lens_positions",
]


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise StackError(f"{name} must be a positive finite number, got {value!r}")
    return value


def _as_float(x, dtype=None) -> np.ndarray:
    """Keep float32 inputs float32 (for maps), promote everything else to float64."""
    arr = np.asarray(x)
    if dtype is not None:
        return arr.astype(dtype, copy=False)
    if arr.dtype == np.float32:
        return arr
    return arr.astype(np.float64, copy=False)


def aperture_radius_mm(focal_length_mm: float, f_number: float) -> float:
    """Aperture radius ``A = f / (2 N)`` in mm. ``f_number = inf`` gives 0 (a pinhole)."""
    f = _positive("focal_length_mm", focal_length_mm)
    n = float(f_number)
    if math.isinf(n) and n > 0:
        return 0.0
    return f / (2.0 * _positive("f_number", n))


def dpt_from_distance_m(distance_m):
    """Dioptres from an object distance in metres (``inf`` -> 0). Scalars or arrays."""
    d = _as_float(distance_m)
    if np.any(d <= 0):
        raise StackError("distance_m must be > 0 (use inf, or 0 dioptres, for infinity)")
    with np.errstate(divide="ignore"):
        out = 1.0 / d
    return out if out.ndim else float(out)


def sensor_distance_mm(lens_position_dpt, focal_length_mm: float):
    """Lens-to-sensor distance ``S`` (mm) that focuses at ``lens_position_dpt`` (dpt).

    ``S = f / (1 - f P / 1000)``: exactly ``f`` at infinity focus (P = 0), finite for P < 0
    ("beyond infinity", which reduced-DoF maps may ask for). Raises StackError when the
    object would sit inside the focal length (``f P / 1000 >= 1``), where no real image forms.
    Float32 arrays stay float32; everything else is float64.
    """
    f = _positive("focal_length_mm", focal_length_mm)
    p = _as_float(lens_position_dpt)
    denom = 1.0 - p * (f / 1000.0)
    if np.any(denom <= 0):
        worst = float(np.max(p))
        raise StackError(
            f"lens position {worst:g} dpt is at or inside the focal length ({f:g} mm): "
            f"focus must be below {1000.0 / f:g} dpt"
        )
    out = f / denom
    return out if np.ndim(out) else float(out)


def dpt_from_sensor_distance(sensor_distance, focal_length_mm: float):
    """Inverse of :func:`sensor_distance_mm`: ``P = 1000 (1/f - 1/S)`` in dpt.

    Written as ``1000 (S - f) / (f S)`` so that ``S`` close to ``f`` keeps its digits.
    """
    f = _positive("focal_length_mm", focal_length_mm)
    s = _as_float(sensor_distance)
    if np.any(s <= 0):
        raise StackError("sensor_distance must be > 0 mm")
    out = 1000.0 * (s - f) / (f * s)
    return out if np.ndim(out) else float(out)


def signed_defocus_mm(object_dpt, focus_dpt, *, focal_length_mm: float, f_number: float):
    """Signed blur radius on the sensor, paper Eq. 1, in mm.

    ``C = A (1 - S/S_hat) = A * S(focus) * (object - focus) / 1000``. Positive when the
    camera focuses behind the object (the object is nearer than the focus, more dioptres).

    Parameters
    ----------
    object_dpt : float or array
        The object's own in-focus lens position (its depth) in dpt.
    focus_dpt : float or array
        Where the camera is focused, dpt. Broadcasts against ``object_dpt``.
    focal_length_mm, f_number : float
        The lens. ``f_number = inf`` gives C = 0.
    """
    a = aperture_radius_mm(focal_length_mm, f_number)
    s = sensor_distance_mm(focus_dpt, focal_length_mm)
    out = a * np.asarray(s) * (_as_float(object_dpt) - _as_float(focus_dpt)) / 1000.0
    return out if np.ndim(out) else float(out)


def blur_radius_px(
    object_dpt, focus_dpt, *, focal_length_mm: float, f_number: float, pixel_pitch_mm: float
):
    """Signed blur radius in pixels of an object at ``object_dpt`` seen by a slice focused at
    ``focus_dpt``: ``C_px = A * S(focus) * (object - focus) / 1000 / pitch``."""
    pitch = _positive("pixel_pitch_mm", pixel_pitch_mm)
    c = signed_defocus_mm(object_dpt, focus_dpt, focal_length_mm=focal_length_mm, f_number=f_number)
    out = np.asarray(c) / pitch
    return out if np.ndim(out) else float(out)


def requested_defocus_mm(
    object_dpt, *, focus_dpt: float, focal_length_mm: float, f_number_virtual: float
):
    """Eq. 2: the defocus map ``C*`` of a virtual camera focused at ``focus_dpt`` with
    f-number ``f_number_virtual`` (mm, signed). ``inf`` gives an all-in-focus map of zeros."""
    n_star = float(f_number_virtual)
    if not (n_star > 0):
        raise StackError(f"f_number_virtual must be > 0 (inf for all-in-focus), got {n_star!r}")
    obj = _as_float(object_dpt)
    if math.isinf(n_star):
        return np.zeros_like(obj) if obj.ndim else 0.0
    return signed_defocus_mm(obj, focus_dpt, focal_length_mm=focal_length_mm, f_number=n_star)


def preliminary_sensor_distance(
    object_dpt, requested_defocus, *, focal_length_mm: float, f_number: float
):
    """Eq. 3: the sensor distance whose blur, with the STACK's aperture, equals ``C*``.

    ``S0 = S_hat (1 - C*/A) = S_hat (1 - 2 N C* / f)`` in mm, with ``S_hat`` the object's own
    in-focus sensor distance. Values of ``C*`` beyond the stack's reach give sensor distances
    outside the stack; compositing clamps them to the nearest slice. ``S0 <= 0`` (a blur
    request larger than the aperture itself) raises StackError.
    """
    a = aperture_radius_mm(focal_length_mm, f_number)
    if a == 0:
        raise StackError("f_number must be finite: a pinhole stack has no defocus to choose from")
    s_hat = np.asarray(sensor_distance_mm(object_dpt, focal_length_mm))
    out = s_hat * (1.0 - _as_float(requested_defocus) / a)
    if np.any(out <= 0):
        raise StackError(
            "requested defocus exceeds the stack's aperture radius: no sensor distance can "
            "produce it; use a larger f_number_virtual (or a smaller k)"
        )
    return out if np.ndim(out) else float(out)


def flip_factor_from_f_numbers(f_number: float, f_number_virtual: float) -> float:
    """The section 5.1 flip factor ``k`` that makes the flip form equal Eq. 2 + Eq. 3 exactly:
    ``k = N / N* - 1`` (k = 1 is N* = N/2, two stops wider)."""
    n = _positive("f_number", f_number)
    n_star = float(f_number_virtual)
    if not (n_star > 0):
        raise StackError(f"f_number_virtual must be > 0, got {n_star!r}")
    return n / n_star - 1.0


def flip_sensor_distance(object_dpt, *, focus_dpt: float, k: float, focal_length_mm: float):
    """Section 5.1: ``S0 = S + k (S - S_hat)``, the depth-flipped sensor map about the focus
    sensor distance ``S = S(focus_dpt)``, in mm. Raises StackError if ``S0 <= 0``."""
    k = float(k)
    if not math.isfinite(k):
        raise StackError(f"k must be finite, got {k!r}")
    s = sensor_distance_mm(focus_dpt, focal_length_mm)
    s_hat = np.asarray(sensor_distance_mm(object_dpt, focal_length_mm))
    out = s + k * (s - s_hat)
    if np.any(out <= 0):
        raise StackError(
            f"k={k:g} flips some depths to a negative sensor distance; use a smaller k"
        )
    return out if np.ndim(out) else float(out)


def sorted_lens_positions(lens_positions_dpt) -> tuple[np.ndarray, np.ndarray]:
    """Check a stack's lens positions and return ``(positions_ascending, order)``.

    ``order`` maps ascending rank to slice index (``positions[order]`` is ascending).
    One slice is fine; two slices at the same position are a StackError, since focus
    interpolation between them is undefined.
    """
    p = np.asarray(lens_positions_dpt, dtype=np.float64)
    if p.ndim != 1 or p.size == 0:
        raise StackError("lens_positions_dpt must be a non-empty 1-D sequence (one per slice)",
                         parameter="lens_positions_dpt")
    if not np.all(np.isfinite(p)):
        raise StackError("lens_positions_dpt must be finite", parameter="lens_positions_dpt")
    order = np.argsort(p, kind="stable")
    ps = p[order]
    dup = np.nonzero(np.diff(ps) == 0)[0]
    if dup.size:
        i, j = order[dup[0]], order[dup[0] + 1]
        raise StackError(
            f"slices {i} and {j} have the same lens position {ps[dup[0]]:g} dpt; "
            "drop one or give the true positions in lens_positions_dpt",
            parameter="lens_positions_dpt",
        )
    return ps, order


def fractional_rank(values, positions_ascending, *, left: float | None = None,
                    right: float | None = None) -> np.ndarray:
    """Fractional rank (float64, ``values``' shape) of each value among ascending slice
    positions: linear between neighbours, as ``np.interp(values, positions_ascending,
    arange(Z), left, right)``; outside the range ``left`` / ``right`` (default: the end ranks).

    An evenly spaced sweep (every step within 1e-9 of the mean step), the usual one, is one
    scaled subtraction: a fifth of np.interp's time on a depth map, whose search per value
    is the cost. The two agree to rounding (a float32 ulp in 0.4 % of a depth map's pixels).
    """
    ps = np.asarray(positions_ascending, dtype=np.float64).reshape(-1)
    x = np.asarray(values, dtype=np.float64)
    step = _even_step(ps)
    if step is None:
        return np.interp(x, ps, np.arange(ps.size, dtype=np.float64), left=left, right=right)
    out = (x - ps[0]) * (1.0 / step)
    np.clip(out, 0.0, ps.size - 1.0, out=out)
    if left is not None:
        out[x < ps[0]] = left
    if right is not None:
        out[x > ps[-1]] = right
    return out


def position_at_rank(ranks, positions_ascending) -> np.ndarray:
    """The inverse of :func:`fractional_rank`: the position (float64, ``ranks``' shape) at each
    fractional rank, linear between slices and clamped to the sweep, as ``np.interp(ranks,
    arange(Z), positions_ascending)`` (one scaled addition for an evenly spaced sweep)."""
    ps = np.asarray(positions_ascending, dtype=np.float64).reshape(-1)
    r = np.asarray(ranks, dtype=np.float64)
    step = _even_step(ps)
    if step is None:
        return np.interp(r, np.arange(ps.size, dtype=np.float64), ps)
    out = np.clip(r, 0.0, ps.size - 1.0)
    out *= step
    out += ps[0]
    return out


def _even_step(ps: np.ndarray) -> float | None:
    """The step of ascending positions ``ps`` when every step is within 1e-9 of it (and there
    are two or more), else None."""
    if ps.size < 2:
        return None
    step = (ps[-1] - ps[0]) / (ps.size - 1)
    if step > 0 and np.all(np.abs(np.diff(ps) - step) <= 1e-9 * step):
        return float(step)
    return None
