"""Alignment of focal-stack slices: focus breathing and small camera shifts.

As a lens refocuses its magnification changes (the image scales with the sensor distance S,
so slice ``i`` is scaled by ``S_i / S_j`` against slice ``j``), and a hand-held or rail-mounted
camera also shifts a little between frames. :func:`align_stack` warps every slice into the
geometry of a reference slice, by default the middle one of the sweep (:func:`reference_slice`):
no slice is resampled by more than half the sweep's breathing, and the slices focused near
the middle of the sweep, whose depth of field reaches either way, are used as captured.
Nearer slices than the reference see a little less than its view (they are magnified more):
:func:`coverage_rank` tells, per pixel, the nearest slice that still sees it.

How the transforms are found:

* from a :class:`ScaleCalibration` (the paper's approach: per-lens-position scale factors
  measured once on a textured scene) - no registration at all; or
* by registration: inverse-compositional Lucas-Kanade (Baker & Matthews) on a downscaled
  pyramid of normalised luminance, between NEIGHBOURING slices in focus order (they look
  alike even though their blur differs), composed along the chain to the reference. When the
  optics are known, the thin-lens breathing predicts each pair's scale and seeds the fit.

``model="auto"`` fits the models none < translation < scale+translation < similarity < affine
on up to six pairs spread over the sweep and keeps the simplest one that no more complex
model beats by a clear margin of residual per added parameter; then only that model is
fitted on the remaining pairs. Transforms are 2x3 matrices mapping reference pixel coordinates to slice pixel
coordinates (pixel centres at integer coordinates), so ``cv2.warpAffine(slice, M,
flags=WARP_INVERSE_MAP)`` brings a slice into the reference geometry.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from focusd.pipeline.errors import StackError
from focusd.pipeline.io import loads_json

__all__ = [
    "MODELS",
    "AlignmentResult",
    "ScaleCalibration",
    "align_stack",
    "apply_alignment",
    "fit_scale_calibration",
    "load_calibration",
    "coverage_rank",
    "predicted_scales",
    "reference_slice",
    "save_calibration",
    "warp_slice",
]

#: Motion models in order of complexity (``"auto"`` chooses among these).
MODELS = ("none", "translation", "scale+translation", "similarity", "affine")

_CALIBRATION_FORMAT = "focusd-scale-calibration"

# Gaussian pre-blur (pixels, at every pyramid level). Interpolating a warped image smooths
# it unevenly across the frame, which biases the scale; removing the content near Nyquist
# first keeps that bias small (measured on band-limited test images: bias 1e-4 at sigma 1,
# 2.5e-5 at 2.5; warping both images half-way instead did not help).
_PRE_BLUR_SIGMA = 2.5

# Parameter order of the full affine increment: d = Q (x - c) / L + t, with
# q = (Q11, Q12, Q21, Q22, t1, t2). Each model is a subspace (columns) of it.
_BASES = {
    "translation": np.array([[0, 0, 0, 0, 1, 0], [0, 0, 0, 0, 0, 1]], float).T,
    "scale": np.array([[1, 0, 0, 1, 0, 0]], float).T,
    "scale+translation": np.array(
        [[1, 0, 0, 1, 0, 0], [0, 0, 0, 0, 1, 0], [0, 0, 0, 0, 0, 1]], float).T,
    "similarity": np.array(
        [[1, 0, 0, 1, 0, 0], [0, -1, 1, 0, 0, 0], [0, 0, 0, 0, 1, 0], [0, 0, 0, 0, 0, 1]],
        float).T,
    "affine": np.eye(6),
}

_BASIS_ROWS = {m: np.flatnonzero(np.any(b != 0, axis=1)).tolist() for m, b in _BASES.items()}


@dataclass(frozen=True)
class AlignmentResult:
    """What :func:`align_stack` did.

    Attributes
    ----------
    model:
        Motion model used: one of :data:`MODELS`, or ``"scale"`` when a calibration was applied.
    transforms:
        ``(Z, 2, 3)`` float64, in the stack's order: reference pixel coords -> slice pixel coords.
    reference_index:
        Index (stack order) of the slice whose geometry the output has.
    scales:
        ``(Z,)`` relative magnification of each slice against the reference (sqrt of the
        transform's determinant; < 1 for slices focused farther than the reference).
    residuals:
        ``(Z,)`` RMS intensity residual (in units of the image's standard deviation) of each
        slice against its predecessor in the chain after alignment; 0 for the chain start
        and NaN when nothing was registered (calibration).
    residual_before, residual_after:
        RMS over the chain of the pair residuals with no motion (or the optics prediction)
        and with the chosen model.
    candidates:
        Model name -> chain RMS residual for every model tried.
    scale_source:
        ``"registration"``, ``"optics+registration"``, ``"calibration"`` or ``"none"``.
    chain:
        ``(Z,)`` slice indices in the order they were chained (focus order).
    """

    model: str
    transforms: np.ndarray
    reference_index: int
    scales: np.ndarray
    residuals: np.ndarray
    residual_before: float
    residual_after: float
    candidates: dict
    scale_source: str
    chain: np.ndarray
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ScaleCalibration:
    """Relative magnification of a camera-lens pair against lens position.

    ``positions_dpt`` ascending (dioptres) and ``magnification`` relative to the nearest
    calibrated position (1.0 there). Between calibrated positions the reciprocal
    magnification is interpolated linearly in dioptres (exact for a thin lens, where
    1/S = 1/f - P/1000); outside, it follows the least-squares line through all of them.
    """

    positions_dpt: np.ndarray
    magnification: np.ndarray
    residual: float = float("nan")
    image_size: tuple[int, int] | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        pos = np.asarray(self.positions_dpt, dtype=np.float64).reshape(-1)
        mag = np.asarray(self.magnification, dtype=np.float64).reshape(-1)
        if pos.size < 2 or pos.shape != mag.shape:
            raise StackError("a ScaleCalibration needs >= 2 lens positions and one "
                             "magnification per position")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(mag)) and np.all(mag > 0)):
            raise StackError("ScaleCalibration positions and magnifications must be finite "
                             "(and magnifications positive)")
        order = np.argsort(pos)
        pos, mag = pos[order], mag[order]
        if np.any(np.diff(pos) <= 0):
            raise StackError("ScaleCalibration has duplicate lens positions")
        object.__setattr__(self, "positions_dpt", pos)
        object.__setattr__(self, "magnification", mag)

    def magnification_at(self, lens_positions_dpt) -> np.ndarray:
        """Relative magnification at the given lens positions (dioptres), float64."""
        p = np.asarray(lens_positions_dpt, dtype=np.float64)
        inv = 1.0 / self.magnification
        inside = np.interp(p, self.positions_dpt, inv)
        slope, intercept = np.polyfit(self.positions_dpt, inv, 1)
        outside = (p < self.positions_dpt[0]) | (p > self.positions_dpt[-1])
        inv_at = np.where(outside, slope * p + intercept, inside)
        return 1.0 / inv_at


def _frames_of(stack) -> np.ndarray:
    frames = np.asarray(getattr(stack, "frames", stack))
    if frames.ndim not in (3, 4):
        raise StackError(f"stack must be (Z, H, W) or (Z, H, W, C), got shape {frames.shape}")
    if frames.shape[0] < 1:
        raise StackError("stack has no slices")
    if frames.dtype not in (np.uint8, np.uint16, np.float32):
        raise StackError(f"stack dtype {frames.dtype} unsupported: use uint8, uint16 or float32")
    if frames.ndim == 4 and frames.shape[3] > 4:
        raise StackError(f"stack has {frames.shape[3]} channels; at most 4 can be warped")
    return frames


def _positions(lens_positions_dpt, z: int) -> np.ndarray | None:
    if lens_positions_dpt is None:
        return None
    pos = np.asarray(lens_positions_dpt, dtype=np.float64).reshape(-1)
    if pos.shape[0] != z:
        raise StackError(f"lens_positions_dpt has {pos.shape[0]} values for {z} slices: give "
                         "one lens position (dioptres) per slice")
    if not np.all(np.isfinite(pos)):
        raise StackError("lens_positions_dpt has non-finite values: every slice needs a "
                         "finite lens position in dioptres")
    return pos


def reference_slice(lens_positions_dpt=None, *, z: int | None = None, scales=None) -> int:
    """Stack index of the default reference slice: the middle of the sweep.

    With lens positions, index ``Z // 2`` of a monotonic sweep (either direction), else the
    slice at the middle rank of the sorted positions. Without them, the slice of median
    magnification among ``scales`` (e.g. registered determinants), or ``Z // 2`` of the
    capture order when the scales are all equal or not given. The middle keeps every warp
    within half the sweep's breathing: resampling softens a slice by an amount that depends
    on its sub-pixel phase, so the fewer and smaller the warps, the sharper the slices used
    near the middle of the sweep (in the small-blur regime many of them are in focus).
    """
    if lens_positions_dpt is not None:
        pos = np.asarray(lens_positions_dpt, dtype=np.float64).reshape(-1)
        n = pos.size
        if n == 0:
            raise StackError("reference_slice needs at least one slice")
        steps = np.diff(pos)
        if n < 3 or np.all(steps > 0) or np.all(steps < 0):
            return n // 2
        return int(np.argsort(pos, kind="stable")[n // 2])
    if scales is not None:
        sc = np.asarray(scales, dtype=np.float64).reshape(-1)
        if sc.size == 0:
            raise StackError("reference_slice needs at least one slice")
        if np.ptp(sc) < 1e-9:
            return sc.size // 2
        return int(np.argsort(sc, kind="stable")[sc.size // 2])
    if z is None or z < 1:
        raise StackError("reference_slice needs lens positions, scales or the slice count z")
    return int(z) // 2


def coverage_rank(transforms, shape: tuple[int, int], ranks) -> tuple[np.ndarray, np.ndarray]:
    """For every reference pixel, the lowest and the highest rank among the slices that see it.

    ``transforms`` (Z, 2, 3) map reference pixels to slice pixels (``AlignmentResult``),
    ``shape`` is the reference (H, W), ``ranks`` (Z,) one number per slice (the sorted focus
    rank). A slice sees a pixel when the pixel maps inside its frame (up to half a pixel beyond
    the outer pixel centres). Slices magnified more than the reference (focused nearer) miss a
    thin border of its view, where a warp only replicates their edge, so a composite must take
    those border pixels from a slice that saw them. Breathing nests the views, so the slices
    that see a pixel are a run of ranks. Returns two (H, W) float32 maps; a pixel no slice sees
    (only a wild registration makes one) gets the whole range.
    """
    t = np.asarray(transforms, dtype=np.float64)
    r = np.asarray(ranks, dtype=np.float64).reshape(-1)
    h, w = int(shape[0]), int(shape[1])
    if t.ndim != 3 or t.shape[1:] != (2, 3) or t.shape[0] != r.size:
        raise StackError(f"transforms must be (Z, 2, 3) with one rank per slice; got "
                         f"{t.shape} and {r.size} ranks")
    ys = np.arange(h, dtype=np.float64)
    spans = []
    for j in range(r.size):
        (a, b, c), (d, e, f) = t[j]
        # per row, the x interval where both slice coordinates fall inside the frame
        lo, hi = np.full(h, -np.inf), np.full(h, np.inf)
        for p, q, k, limit in ((a, b, c, w), (d, e, f, h)):
            base = q * ys + k  # slice coordinate at x = 0, per row
            if abs(p) < 1e-12:
                inside = (base >= -0.5) & (base <= limit - 0.5)
                lo = np.where(inside, lo, np.inf)
                continue
            x0, x1 = (-0.5 - base) / p, (limit - 0.5 - base) / p
            lo = np.maximum(lo, np.minimum(x0, x1))
            hi = np.minimum(hi, np.maximum(x0, x1))
        first = np.clip(np.ceil(lo - 1e-9), 0, w).astype(np.int64)
        last = np.clip(np.floor(hi + 1e-9) + 1, 0, w).astype(np.int64)
        spans.append((first, np.maximum(last, first)))
    maps = []
    for descending in (True, False):  # paint so that the extreme rank is painted last
        out = np.full((h, w), np.nan, np.float32)
        for j in np.argsort(r, kind="stable")[:: -1 if descending else 1]:
            first, last = spans[j]
            rows = np.flatnonzero(last > first)
            if rows.size == 0:
                continue
            if np.all(first[rows] == first[rows[0]]) and np.all(last[rows] == last[rows[0]]) \
                    and rows[-1] - rows[0] + 1 == rows.size:
                # the same columns on a run of rows (breathing, shifts): a rectangle
                out[rows[0] : rows[-1] + 1, first[rows[0]] : last[rows[0]]] = np.float32(r[j])
                continue
            for y in rows:
                out[y, first[y] : last[y]] = np.float32(r[j])
        maps.append(out)
    lowest, highest = maps
    unseen = np.isnan(lowest)
    if unseen.any():
        lowest[unseen], highest[unseen] = np.float32(r.min()), np.float32(r.max())
    return lowest, highest


def predicted_scales(lens_positions_dpt, focal_length_mm: float, reference_index: int
                     ) -> np.ndarray:
    """Thin-lens focus breathing: magnification of each slice against the reference.

    ``S = 1 / (1/f - P/1000)`` (mm) for lens position ``P`` (dpt) and focal length ``f``
    (mm); the image of a fixed scene scales with ``S``, so slice ``i`` is ``S_i / S_ref``.
    """
    if not (focal_length_mm and math.isfinite(focal_length_mm) and focal_length_mm > 0):
        raise StackError(f"focal_length_mm={focal_length_mm!r} must be a positive number (mm)")
    pos = np.asarray(lens_positions_dpt, dtype=np.float64)
    inv = 1.0 / focal_length_mm - pos / 1000.0
    if np.any(inv <= 0):
        raise StackError(f"lens positions up to {pos.max():g} dpt are closer than the focal "
                         f"length {focal_length_mm:g} mm allows: check focal_length_mm")
    s = 1.0 / inv
    return s / s[reference_index]


def _centre_scale(scale: float, w: int, h: int) -> np.ndarray:
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    return np.array([[scale, 0.0, cx - scale * cx], [0.0, scale, cy - scale * cy], [0, 0, 1]])


def _increment_matrix(q: np.ndarray, cx: float, cy: float, length: float) -> np.ndarray:
    """Pixel-coordinate 3x3 matrix of x -> x + Q (x - c) / L + t (t in pixels)."""
    # (in Python floats: a fit builds one per iteration, and small numpy arrays would cost
    # many times the arithmetic)
    q0, q1, q2, q3, t0, t1 = (float(v) for v in q)
    a00, a01, a10, a11 = 1.0 + q0 / length, q1 / length, q2 / length, 1.0 + q3 / length
    return np.array([[a00, a01, cx - (a00 * cx + a01 * cy) + t0],
                     [a10, a11, cy - (a10 * cx + a11 * cy) + t1], [0.0, 0.0, 1.0]])


def _affine_inverse(m: np.ndarray) -> np.ndarray:
    """The inverse of a 3x3 affine matrix (last row 0, 0, 1), in closed form;
    ``np.linalg.LinAlgError`` for a singular one (as ``np.linalg.inv``)."""
    (a, b, tx), (c, d, ty) = m[:2].tolist()
    det = a * d - b * c
    if det == 0.0 or not math.isfinite(det):
        raise np.linalg.LinAlgError(f"affine matrix with determinant {det} has no inverse")
    ia, ib, ic, id_ = d / det, -b / det, -c / det, a / det
    return np.array([[ia, ib, -(ia * tx + ib * ty)], [ic, id_, -(ic * tx + id_ * ty)],
                     [0.0, 0.0, 1.0]])


def _luminance_small(frame: np.ndarray, max_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Downscaled luminance (float32) and the 3x3 map full-res pixel -> small pixel."""
    if frame.ndim == 3 and frame.shape[2] >= 3:
        gray = cv2.cvtColor(np.ascontiguousarray(frame[..., :3]), cv2.COLOR_RGB2GRAY)
    elif frame.ndim == 3:
        gray = np.ascontiguousarray(frame[..., 0])
    else:
        gray = frame
    h, w = gray.shape
    k = min(1.0, max_size / max(h, w))
    if k < 1.0:
        w0, h0 = max(8, round(w * k)), max(8, round(h * k))
        gray = cv2.resize(gray, (w0, h0), interpolation=cv2.INTER_AREA)
        kx, ky = w0 / w, h0 / h
        to_small = np.array([[kx, 0, 0.5 * kx - 0.5], [0, ky, 0.5 * ky - 0.5], [0, 0, 1.0]])
    else:
        to_small = np.eye(3)
    return gray.astype(np.float32), to_small


class _Pyramid:
    """Normalised, lightly smoothed luminance pyramid of one slice (level 0 finest)."""

    def __init__(self, gray: np.ndarray, levels: int, margin: float):
        self.levels = []
        img = gray
        for lev in range(levels):
            if lev:
                img = cv2.pyrDown(img)
            self.levels.append(img)
        # Zero mean, unit deviation over the central region: insensitive to exposure changes.
        self.rois = []
        for i, img in enumerate(self.levels):
            h, w = img.shape
            my, mx = max(2, int(margin * h)), max(2, int(margin * w))
            roi = (slice(my, h - my), slice(mx, w - mx))
            mean, std = (float(v[0, 0]) for v in cv2.meanStdDev(img[roi]))
            norm = np.subtract(img, mean, dtype=np.float32)
            norm /= std if std > 1e-12 else 1.0  # (in place: one image-sized array a level)
            self.levels[i] = cv2.GaussianBlur(norm, (0, 0), _PRE_BLUR_SIGMA)
            self.rois.append(roi)


class _Template:
    """One pyramid level of the template; its steepest-descent images and Hessian are
    computed when a fit first needs them (a residual alone does not), the six-parameter ones
    only for a model beyond translation (the coarse levels fit translations alone)."""

    def __init__(self, image: np.ndarray, roi):
        h, w = image.shape
        self.shape = (h, w)
        self.roi = roi
        self.cx, self.cy = (w - 1) / 2.0, (h - 1) / 2.0
        self.length = max(w, h) / 2.0
        self.image = image
        self.values = image[roi]
        self._gradients = self._jac_t = self._hessian = None

    def system(self, model: str) -> tuple[list, list[np.ndarray], np.ndarray]:
        """(the indices of the parameters ``model`` moves, their steepest-descent rows
        ((N,) float32 each), ``model``'s Gauss-Newton Hessian ((k, k) float64))."""
        rows = _BASIS_ROWS[model]
        if model == "translation" and self._jac_t is None:
            g = self.gradients
            return rows, [g[0], g[1]], _gram(g)
        basis = _BASES[model]
        jac_t = self.jac_t
        return rows, [jac_t[i] for i in rows], basis.T @ self._hessian @ basis

    @property
    def gradients(self) -> np.ndarray:
        """(2, N) float32: the x and y gradients over the template's region, flattened."""
        if self._gradients is None:
            roi = self.roi
            gx = cv2.Sobel(self.image, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)[roi]
            gy = cv2.Sobel(self.image, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)[roi]
            self._gradients = np.stack([gx.reshape(-1), gy.reshape(-1)])
        return self._gradients

    @property
    def jac_t(self) -> np.ndarray:
        if self._jac_t is None:
            self._steepest_descent()
        return self._jac_t

    @property
    def hessian(self) -> np.ndarray:
        if self._hessian is None:
            self._steepest_descent()
        return self._hessian

    def _steepest_descent(self) -> None:
        roi = self.roi
        h, w = self.shape
        gx, gy = (g.reshape(self.values.shape) for g in self.gradients)
        ux = ((np.arange(w, dtype=np.float32)[roi[1]] - self.cx) / self.length)[None, :]
        uy = ((np.arange(h, dtype=np.float32)[roi[0]] - self.cy) / self.length)[:, None]
        # Rows match q = (Q11, Q12, Q21, Q22, t1, t2) with d = Q u + t, u = (x - c) / L:
        # every parameter moves the image corners by about the same number of pixels.
        jac_t = np.empty((6,) + gx.shape, np.float32)
        np.multiply(gx, ux, out=jac_t[0])
        np.multiply(gx, uy, out=jac_t[1])
        np.multiply(gy, ux, out=jac_t[2])
        np.multiply(gy, uy, out=jac_t[3])
        jac_t[4] = gx
        jac_t[5] = gy
        jac_t = jac_t.reshape(6, -1)
        self._jac_t = jac_t
        self._hessian = _gram(jac_t)


def _gram(rows: np.ndarray) -> np.ndarray:
    """(k, k) float64 ``rows @ rows.T`` of (k, N) float32 rows, one dot per pair of rows:
    BLAS takes a (k, N) by (N, k) product, transposed, more than twice as long as its
    k (k + 1) / 2 vector dots (6 x 38 000: 0.21 against 0.09 ms)."""
    k = rows.shape[0]
    gram = np.empty((k, k))
    for i in range(k):
        for j in range(i, k):
            gram[i, j] = gram[j, i] = np.dot(rows[i], rows[j])
    return gram


def _residual(template: _Template, image: np.ndarray, matrix: np.ndarray) -> float:
    h, w = template.shape
    warped = cv2.warpAffine(image, matrix[:2], (w, h),
                            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_REPLICATE)
    err = warped[template.roi] - template.values
    return float(np.sqrt(np.mean(err * err)))


def _lucas_kanade(template: _Template, image: np.ndarray, matrix: np.ndarray, model: str,
                  *, iterations: int, tolerance_px: float) -> np.ndarray:
    """Inverse-compositional Gauss-Newton: refine ``matrix`` (template -> image pixels)."""
    basis = _BASES[model]
    rows, jac_rows, hess = template.system(model)
    # one eigendecomposition of the symmetric Hessian gives both its condition and inverse
    try:
        eig, vec = np.linalg.eigh(hess)
    except np.linalg.LinAlgError:
        return matrix
    if not (np.all(np.isfinite(eig)) and eig[0] > 0 and eig[-1] <= 1e12 * eig[0]):
        return matrix  # textureless template: nothing to register against
    hess_inv = (vec / eig) @ vec.T
    h, w = template.shape
    cx, cy, length = template.cx, template.cy, template.length
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float).T
    for _ in range(iterations):
        warped = cv2.warpAffine(image, matrix[:2], (w, h),
                                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                borderMode=cv2.BORDER_REPLICATE)
        err = (warped[template.roi] - template.values).ravel()
        # One BLAS dot per parameter the model moves, not one (6, N) @ (N,) product: a
        # multi-threaded gemv is many times slower on a busy 2-core machine.
        grad = np.zeros(6)
        for i, row in zip(rows, jac_rows, strict=True):
            grad[i] = np.dot(row, err)
        dq = hess_inv @ (basis.T @ grad)
        step = basis @ dq
        inc = _increment_matrix(step, cx, cy, length)
        try:
            matrix = matrix @ _affine_inverse(inc)
        except np.linalg.LinAlgError:
            return matrix  # a step that folds the image: the estimate before it stands
        # Largest displacement of the increment over the image corners, in pixels.
        moved = float(np.abs((inc @ corners - corners)[:2]).max())
        if moved < tolerance_px:
            break
    return matrix


def _level_matrix(matrix: np.ndarray, level: int) -> np.ndarray:
    """Convert a level-0 pixel matrix to pyramid ``level`` (pyrDown: x_coarse = x_fine/2)."""
    # diag(s, s, 1) @ matrix @ diag(1/s, 1/s, 1): the translation scales by s, the last row
    # by 1/s; s is a power of two, so this is exact (as the matrix products were)
    s = 0.5**level
    out = np.array(matrix, dtype=np.float64)
    out[:2, 2] *= s
    out[2, :2] /= s
    return out


def _register_pair(img_pyr: _Pyramid, templates: list[_Template],
                   init: np.ndarray, models: list[str]) -> dict[str, tuple[np.ndarray, float]]:
    """Fit each model in ``models`` (in order, each seeded by the previous); level-0 matrices."""
    out = {"none": (init, _residual(templates[0], img_pyr.levels[0], init))}
    current = init
    for n, model in enumerate(models):
        if model == "none":
            continue
        # The first model descends the whole pyramid; the next ones start close already.
        top = len(templates) - 1 if n <= 1 else 0
        matrix = current
        for lev in range(top, -1, -1):
            m_lev = _level_matrix(matrix, lev)
            m_lev = _lucas_kanade(templates[lev], img_pyr.levels[lev], m_lev, model,
                                  iterations=30 if lev else 20,
                                  tolerance_px=1e-2 if lev else 3e-3)
            matrix = _level_matrix(m_lev, -lev)
        res = _residual(templates[0], img_pyr.levels[0], matrix)
        out[model] = (matrix, res)
        current = matrix
    return out


_INTERPOLATIONS = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC,
                   "lanczos": cv2.INTER_LANCZOS4}


def warp_slice(frame: np.ndarray, transform: np.ndarray, *, out: np.ndarray | None = None,
               interpolation: str = "cubic") -> np.ndarray:
    """Warp one slice (``(H, W[, C])``, any supported dtype) into the reference geometry.

    ``transform`` is 2x3 (reference pixel -> slice pixel); border replicated, in the frame's
    own dtype (integer results saturate). ``interpolation`` is ``"linear"``, ``"cubic"`` or
    ``"lanczos"``: bilinear smooths by an amount that varies across the frame with the
    sub-pixel phase, which shows in any later sharpness measure (depth from focus on
    bilinear-warped slices was 2-3x worse on the simulator); cubic nearly removes that.
    """
    if interpolation not in _INTERPOLATIONS:
        raise StackError(f"interpolation={interpolation!r} unknown: use one of "
                         f"{tuple(_INTERPOLATIONS)}")
    h, w = frame.shape[:2]
    m = np.asarray(transform, dtype=np.float64)[:2]
    return cv2.warpAffine(frame, m, (w, h), dst=out,
                          flags=_INTERPOLATIONS[interpolation] | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)


_DOF = {"none": 0, "translation": 2, "scale+translation": 3, "similarity": 4, "affine": 6}


def _choose(candidates: dict[str, float], margin: float) -> str:
    chosen = "none"
    for model in MODELS[1:]:
        if model not in candidates:
            continue
        # A more complex model must beat the chosen one by a clear relative margin for each
        # parameter it adds (so small gains cannot add up to an affine), and the chosen one
        # must have something left to explain (identical slices have ~0).
        needed = margin * (_DOF[model] - _DOF[chosen])
        if candidates[chosen] > 1e-4 and candidates[model] < candidates[chosen] * (1 - needed):
            chosen = model
    return chosen


def _register_chain(frames, chain, pair_init, *, models, max_size, pairs=None,
                    grays=None, kept=None, keep=False, levels=4, roi_margin=0.04):
    """Register neighbours along ``chain``: pair ``k`` is (chain[k-1] -> chain[k]).

    Returns ``{model: {k: (full-res 3x3 matrix, residual)}}`` for the pairs asked for (all
    by default). ``grays`` caches the downscaled luminance per slice between calls; ``kept``
    the pyramids and templates of chain positions, which a call with ``keep`` adds to (a
    few pairs' worth: another call over neighbouring pairs reuses them) and others read.
    """
    grays = {} if grays is None else grays
    kept = {} if kept is None else kept
    wanted = list(range(1, len(chain))) if pairs is None else sorted(pairs)

    def small(k):
        if k not in grays:
            grays[k] = _luminance_small(frames[chain[k]], max_size)
        return grays[k]

    gray0, to_small = small(wanted[0] - 1) if wanted else small(0)
    small_h, small_w = gray0.shape
    n_levels = max(1, min(levels, int(math.log2(max(1, min(small_h, small_w) / 40))) + 1))
    from_small = np.linalg.inv(to_small)
    per_model: dict = {m: {} for m in models}
    pyramids: dict = {}

    def pyramid(j):
        if j in kept:
            return kept[j][0]
        if j not in pyramids:
            pyramids[j] = _Pyramid(small(j)[0], n_levels, roi_margin)
            if keep:
                kept[j] = (pyramids[j], None)
        return pyramids[j]

    def templates(j):
        # a slice's templates (and their Hessians, once computed) serve every pair it leads
        pyr = pyramid(j)
        if j in kept and kept[j][1] is not None:
            return kept[j][1]
        made = [_Template(pyr.levels[lev], pyr.rois[lev]) for lev in range(n_levels)]
        if j in kept:
            kept[j] = (pyr, made)
        return made

    for k in wanted:
        pyr = pyramid(k)
        init_small = to_small @ pair_init[k] @ from_small
        fits = _register_pair(pyr, templates(k - 1), init_small, models)
        for m in models:
            mat, res = fits[m]
            per_model[m][k] = (from_small @ mat @ to_small, res)
        pyramids.pop(k - 1, None)  # keep O(1) pyramids alive (besides the kept ones)
    return per_model


def _pair_inits(positions, chain, focal_length_mm, w: int, h: int) -> list[np.ndarray]:
    """Starting transform of each chain pair: thin-lens breathing when optics are known."""
    z = len(chain)
    if positions is None or focal_length_mm is None:
        return [np.eye(3)] * z
    pred = predicted_scales(positions, float(focal_length_mm), int(chain[0]))
    return [np.eye(3)] + [_centre_scale(pred[chain[k]] / pred[chain[k - 1]], w, h)
                          for k in range(1, z)]


def _compose(chain, pair_mats, z: int) -> np.ndarray:
    """Slice-chain[0] coords -> slice coords for every slice (stack order), 3x3 each."""
    mats = np.zeros((z, 3, 3))
    mats[chain[0]] = np.eye(3)
    for k in range(1, len(chain)):
        mats[chain[k]] = pair_mats[k - 1] @ mats[chain[k - 1]]
    return mats


def align_stack(
    stack,
    lens_positions_dpt=None,
    *,
    focal_length_mm: float | None = None,
    pixel_pitch_mm: float | None = None,
    model: str = "auto",
    reference: int | None = None,
    calibration: ScaleCalibration | None = None,
    max_size: int = 512,
    out: np.ndarray | None = None,
    margin: float = 0.015,
    interpolation: str = "cubic",
    apply: bool = True,
) -> tuple[np.ndarray, AlignmentResult]:
    """Warp every slice into the reference slice's geometry.

    Parameters
    ----------
    stack : (Z, H, W) or (Z, H, W, C) array (uint8, uint16 or float32), or a ``FocalStack``
        (whose lens positions and camera optics are used when not given explicitly).
    lens_positions_dpt : (Z,) float, optional
        Lens position of each slice (dioptres). Orders the registration chain and picks the
        default reference (:func:`reference_slice`). Without it, slices are chained in stack
        order.
    focal_length_mm : float, optional
        With lens positions, predicts each slice's breathing scale (thin lens) to seed the
        registration (and is the whole answer for ``model="none"``).
    pixel_pitch_mm : float, optional
        Accepted so callers can pass the full optics; the transforms are in pixels and do not
        depend on it, it is only checked to be positive.
    model : {"auto", "none", "translation", "scale+translation", "similarity", "affine"}
    reference : int, optional
        Stack index of the reference slice. Default: the middle of the sweep
        (:func:`reference_slice`); without lens positions, the slice of median registered
        magnification.
    calibration : ScaleCalibration, optional
        Apply calibrated per-position scales (needs ``lens_positions_dpt``); no registration.
    max_size : int
        Longest side in pixels of the luminance used for registration.
    out : array like ``stack``, optional
        Destination; pass the stack itself to align in place (memory stays ~1x the stack).
    margin : float
        Relative residual reduction, per added parameter, a more complex model needs to be
        chosen in ``"auto"`` (translation over none: 2 x margin; affine over translation:
        4 x margin).
    interpolation : {"cubic", "linear", "lanczos"}
        Resampling of the output slices (see :func:`warp_slice`). For depth from focus the
        most accurate path is not to warp at all: pass the unaligned frames and
        ``result.transforms`` to ``depth_from_focus(..., transforms=...)``.
    apply : bool
        False: only estimate; ``aligned`` is the input frames, untouched (check the result,
        then warp with :func:`apply_alignment`, e.g. in place).

    Returns
    -------
    (aligned, AlignmentResult): ``aligned`` has the stack's shape and dtype.
    """
    frames = _frames_of(stack)
    z = frames.shape[0]
    if lens_positions_dpt is None and hasattr(stack, "lens_positions_dpt"):
        lens_positions_dpt = stack.lens_positions_dpt()
    camera = getattr(stack, "camera", None)  # a FocalStack carries its optics
    if focal_length_mm is None and camera is not None:
        focal_length_mm = getattr(camera, "focal_length_mm", None)
    if pixel_pitch_mm is None and camera is not None:
        pixel_pitch_mm = getattr(camera, "pixel_pitch_mm", None)
    positions = _positions(lens_positions_dpt, z)
    _check_align_options(frames, model, pixel_pitch_mm, max_size, reference, interpolation, out)

    chain = np.argsort(positions, kind="stable") if positions is not None else np.arange(z)
    if positions is not None and reference is None:
        reference = reference_slice(positions)
    if calibration is not None:
        est = _calibrated(frames, positions, calibration, reference)
    elif z == 1:
        est = _Estimate(np.eye(3)[None].copy(), "none", "none", 0.0, 0.0, np.zeros(z), 0)
    else:
        est = _registered(frames, positions, chain, focal_length_mm, model=model,
                          max_size=max_size, margin=margin, reference=reference)

    transforms = est.mats[:, :2, :].copy()
    scales = np.sqrt(np.abs(np.linalg.det(est.mats[:, :2, :2])))
    aligned = _apply(frames, transforms, out, interpolation) if apply else frames
    return aligned, AlignmentResult(
        model=est.model, transforms=transforms, reference_index=int(est.reference),
        scales=scales, residuals=est.residuals, residual_before=float(est.before),
        residual_after=float(est.after), candidates=est.candidates, scale_source=est.source,
        chain=np.asarray(chain), extra=est.extra)


@dataclass
class _Estimate:
    """One way of estimating the alignment's outcome, before it becomes an AlignmentResult."""

    mats: np.ndarray  # (Z, 3, 3) reference coordinates -> slice coordinates
    model: str
    source: str
    before: float
    after: float
    residuals: np.ndarray
    reference: int
    candidates: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)


def _check_align_options(frames, model, pixel_pitch_mm, max_size, reference, interpolation,
                         out) -> None:
    """StackError for an :func:`align_stack` argument it cannot use."""
    z = frames.shape[0]
    if model != "auto" and model not in MODELS:
        raise StackError(f"model={model!r} unknown: choose 'auto' or one of {MODELS}")
    if pixel_pitch_mm is not None and not (math.isfinite(pixel_pitch_mm) and pixel_pitch_mm > 0):
        raise StackError(f"pixel_pitch_mm={pixel_pitch_mm!r} must be a positive number (mm)")
    if not isinstance(max_size, int | np.integer) or max_size < 32:
        raise StackError(f"max_size={max_size!r} must be an integer >= 32 (pixels)")
    if reference is not None and not (0 <= int(reference) < z):
        raise StackError(f"reference={reference!r} is not a slice index (0..{z - 1})")
    if interpolation not in _INTERPOLATIONS:
        raise StackError(f"interpolation={interpolation!r} unknown: use one of "
                         f"{tuple(_INTERPOLATIONS)}")
    if out is not None and (out.shape != frames.shape or out.dtype != frames.dtype):
        raise StackError(f"out has shape {out.shape} {out.dtype}; it must match the stack "
                         f"{frames.shape} {frames.dtype}")


def _calibrated(frames, positions, calibration, reference) -> _Estimate:
    """The calibrated per-position scales about the frame centre; no registration."""
    z, h, w = frames.shape[:3]
    if positions is None:
        raise StackError("calibration needs lens_positions_dpt to look the scales up")
    ref = int(reference)
    mags = calibration.magnification_at(positions)
    mats = np.stack([_centre_scale(mags[i] / mags[ref], w, h) for i in range(z)])
    nan = float("nan")
    return _Estimate(mats, "scale", "calibration", nan, nan, np.full(z, np.nan), reference)


def _model_fits(frames, chain, pair_init, *, model: str, max_size: int, margin: float,
                candidates: dict) -> tuple[dict, str]:
    """(fits of every chain pair by model, the model chosen). With ``model="auto"`` the model
    is chosen on a few pairs spread over the sweep (their RMS residual per model tried goes
    to ``candidates``), then only that one (and "none") is fitted everywhere else."""
    z = len(chain)
    grays: dict = {}
    all_pairs = list(range(1, z))
    if model != "auto":
        fits = _register_chain(frames, chain, pair_init,
                               models=list(dict.fromkeys(["none", model])),
                               max_size=max_size, grays=grays)
        return fits, model
    probe = sorted({int(round(k)) for k in np.linspace(1, z - 1, min(z - 1, 6))})
    # the probe pairs' pyramids and templates are kept for the pairs beside them (at most
    # twelve slices' worth: with up to a dozen slices, every pyramid is built once)
    kept: dict = {}
    # The models are nested, so the most general one's residual bounds the others' from
    # below: when neither translation nor affine beats "none" by the least margin a model
    # needs, no model can, and the two between them need not be fitted.
    bounds = ["none", "translation", "affine"]
    fits = _register_chain(frames, chain, pair_init, models=bounds,
                           max_size=max_size, pairs=probe, grays=grays, kept=kept, keep=True)
    tried = {m: _chain_rms(fits[m], probe) for m in bounds}
    least = margin * _DOF["translation"]  # (the fewest parameters a model adds)
    if tried["none"] > 1e-4 and min(tried.values()) < tried["none"] * (1 - least):
        fits = _register_chain(frames, chain, pair_init, models=list(MODELS),
                               max_size=max_size, pairs=probe, grays=grays, kept=kept)
        tried = {m: _chain_rms(fits[m], probe) for m in MODELS}
    candidates.update(tried)
    chosen = _choose(candidates, margin)
    rest = [k for k in all_pairs if k not in probe]
    if rest:
        more = _register_chain(frames, chain, pair_init,
                               models=list(dict.fromkeys(["none", chosen])),
                               max_size=max_size, pairs=rest, grays=grays, kept=kept)
        for m in more:
            fits[m].update(more[m])
    return fits, chosen


def _chain_rms(fits: dict, pairs) -> float:
    """RMS of one model's residuals (``{pair: (matrix, residual)}``) over ``pairs``."""
    res = np.array([fits[k][1] for k in pairs])
    return float(np.sqrt(np.mean(res**2)))


def _registered(frames, positions, chain, focal_length_mm, *, model: str, max_size: int,
                margin: float, reference) -> _Estimate:
    """Registration of neighbouring slices along ``chain`` (seeded by the thin-lens breathing
    when the optics allow), composed into one transform per slice about ``reference`` (the
    slice of median magnification when None)."""
    z, h, w = frames.shape[:3]
    candidates: dict[str, float] = {}
    use_optics = positions is not None and focal_length_mm is not None
    pair_init = _pair_inits(positions if use_optics else None, chain, focal_length_mm, w, h)
    fits, chosen = _model_fits(frames, chain, pair_init, model=model, max_size=max_size,
                               margin=margin, candidates=candidates)
    all_pairs = list(range(1, z))
    chain_res = {m: np.array([fits[m][k][1] for k in all_pairs]) for m in ("none", chosen)}
    for m, res in chain_res.items():
        candidates.setdefault(m, float(np.sqrt(np.mean(res**2))))
    pair_mats = [fits[chosen][k][0] for k in all_pairs]
    mats = _compose(chain, pair_mats, z)
    residuals = np.zeros(z)
    residuals[chain[1:]] = chain_res[chosen]
    before = float(np.sqrt(np.mean(chain_res["none"] ** 2)))
    after = float(np.sqrt(np.mean(chain_res[chosen] ** 2)))
    if chosen == "none":
        source = "optics" if use_optics else "none"
    else:
        source = "optics+registration" if use_optics else "registration"
    if reference is None:
        reference = reference_slice(scales=np.linalg.det(mats[:, :2, :2]))
    mats = mats @ np.linalg.inv(mats[int(reference)])
    extra = {"pairs": [(int(chain[k - 1]), int(chain[k])) for k in range(1, z)]}
    return _Estimate(mats, chosen, source, before, after, residuals, reference, candidates,
                     extra)


def apply_alignment(frames, transforms, *, out: np.ndarray | None = None,
                    interpolation: str = "cubic") -> np.ndarray:
    """Warp ``frames`` (Z, H, W[, C]) by ``transforms`` (Z, 2, 3, ``AlignmentResult.transforms``)
    into ``out`` (default: a new array; ``out=frames`` warps in place with one slice of
    extra memory). Returns ``out``."""
    frames = _frames_of(frames)
    transforms = np.asarray(transforms, dtype=np.float64)
    if transforms.shape != (frames.shape[0], 2, 3) or not np.all(np.isfinite(transforms)):
        raise StackError(f"transforms must be a finite ({frames.shape[0]}, 2, 3) array, got "
                         f"shape {transforms.shape}")
    if out is not None and (out.shape != frames.shape or out.dtype != frames.dtype):
        raise StackError(f"out has shape {out.shape} {out.dtype}; it must match the stack "
                         f"{frames.shape} {frames.dtype}")
    if interpolation not in _INTERPOLATIONS:
        raise StackError(f"interpolation={interpolation!r} unknown: use one of "
                         f"{tuple(_INTERPOLATIONS)}")
    return _apply(frames, transforms, out, interpolation)


def _apply(frames: np.ndarray, transforms: np.ndarray, out: np.ndarray | None,
           interpolation: str) -> np.ndarray:
    identity = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    in_place = out is not None and np.shares_memory(out, frames)
    if out is None:
        out = np.empty_like(frames)
    buffer = np.empty_like(frames[0]) if in_place else None
    for i in range(frames.shape[0]):
        if np.allclose(transforms[i], identity, atol=1e-9):
            if not in_place:
                out[i] = frames[i]
            continue
        if in_place:
            warp_slice(frames[i], transforms[i], out=buffer, interpolation=interpolation)
            out[i] = buffer
        else:
            dst = out[i]
            warped = warp_slice(frames[i], transforms[i], out=dst, interpolation=interpolation)
            if not np.shares_memory(warped, dst):  # OpenCV could not write in place
                dst[...] = warped
    return out


def fit_scale_calibration(stack, lens_positions_dpt, *, max_size: int = 512,
                          focal_length_mm: float | None = None) -> ScaleCalibration:
    """Measure per-lens-position magnification once, from a textured focal stack.

    Registers neighbouring slices with the scale+translation model (translation absorbs
    any drift and is discarded), composes the scales, and normalises them to 1.0 at the
    nearest position. ``focal_length_mm``, when known, seeds the fit with the thin-lens
    prediction.
    """
    frames = _frames_of(stack)
    if lens_positions_dpt is None:
        raise StackError("fit_scale_calibration needs lens_positions_dpt (one per slice)")
    positions = _positions(lens_positions_dpt, frames.shape[0])
    if frames.shape[0] < 2 or len(np.unique(positions)) != positions.size:
        raise StackError("fit_scale_calibration needs >= 2 slices at distinct lens positions")
    z, h, w = frames.shape[:3]
    chain = np.argsort(positions, kind="stable")
    pair_init = _pair_inits(positions if focal_length_mm is not None else None, chain,
                            focal_length_mm, w, h)
    fits = _register_chain(frames, chain, pair_init, models=["none", "scale+translation"],
                           max_size=max_size)
    pairs = [fits["scale+translation"][k] for k in range(1, z)]
    mats = _compose(chain, [m for m, _ in pairs], z)
    scales = np.sqrt(np.abs(np.linalg.det(mats[:, :2, :2])))
    residual = float(np.sqrt(np.mean(np.array([r for _, r in pairs]) ** 2)))
    return ScaleCalibration(
        positions_dpt=positions[chain], magnification=scales[chain] / scales[chain[-1]],
        residual=residual, image_size=(w, h), extra={"model": "scale+translation"})


def save_calibration(calibration: ScaleCalibration, path: str | os.PathLike) -> Path:
    """Write a calibration as JSON (atomically: temp file, fsync, rename). Returns the path."""
    path = Path(path)
    doc = {
        "format": _CALIBRATION_FORMAT,
        "version": 1,
        "positions_dpt": [float(p) for p in calibration.positions_dpt],
        "magnification": [float(m) for m in calibration.magnification],
        "residual": None if not math.isfinite(calibration.residual) else calibration.residual,
        "image_size": list(calibration.image_size) if calibration.image_size else None,
        "extra": calibration.extra,
    }
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(doc, fh, indent=1)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def load_calibration(path: str | os.PathLike) -> ScaleCalibration:
    """Read a calibration written by :func:`save_calibration`."""
    path = Path(path)
    try:
        doc = loads_json(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise StackError(f"cannot read scale calibration {path}: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != _CALIBRATION_FORMAT:
        raise StackError(f"{path} is not a focusd scale calibration (format "
                         f"{_CALIBRATION_FORMAT!r} expected)")
    try:
        return ScaleCalibration(
            positions_dpt=np.asarray(doc["positions_dpt"], float),
            magnification=np.asarray(doc["magnification"], float),
            residual=float("nan") if doc.get("residual") is None else float(doc["residual"]),
            image_size=tuple(doc["image_size"]) if doc.get("image_size") else None,
            extra=dict(doc.get("extra") or {}))
    except KeyError as exc:
        raise StackError(f"scale calibration {path} lacks the field {exc}") from exc
