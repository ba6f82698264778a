"""Quality measures against ground truth: PSNR, depth-edge bands, colour bleeding, depth error.

Used by the demo, the benchmarks and the tests, so that every reported figure is computed one way.
Images are float arrays in 0..1 (sRGB-encoded unless a name says linear), shape ``(row, col[, ch])``.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["psnr", "ssim", "edge_band", "bleeding", "depth_errors", "textured_mask", "to_unit"]


def to_unit(image: np.ndarray) -> np.ndarray:
    """Scale uint8/uint16 (or float already in 0..1) to float32 0..1."""
    arr = np.asarray(image)
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255.0
    if arr.dtype == np.uint16:
        return arr.astype(np.float32) / 65535.0
    return arr.astype(np.float32)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Peak signal-to-noise ratio in dB of two images in 0..1 (clipped), optionally in a mask.

    ``mask`` is ``(row, col)`` bool; an empty mask gives NaN.
    """
    d2 = (np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2
    if mask is not None:
        if not mask.any():
            return float("nan")
        d2 = d2[mask]
    return float(10 * np.log10(1.0 / max(float(np.mean(d2)), 1e-12)))


def edge_band(
    depth_dpt: np.ndarray, *, blur_px_per_dpt: float, jump_dpt: float = 0.2
) -> tuple[np.ndarray, np.ndarray, int]:
    """Pixels within twice the local blur radius of a depth discontinuity.

    Parameters
    ----------
    depth_dpt : (row, col) true depth in dioptres.
    blur_px_per_dpt : float
        Blur radius in pixels per dioptre of defocus, ``A * S / 1000 / pitch`` for the camera.
    jump_dpt : float
        Smallest depth step (dioptres) counted as a discontinuity.

    Returns
    -------
    band : (row, col) bool, the edge band.
    near_side : (row, col) bool, pixels on the near (foreground) side of a nearby edge.
    radius : int, the largest band radius in pixels.
    """
    kernel = np.ones((3, 3), np.uint8)
    d = depth_dpt.astype(np.float32)
    hi, lo = cv2.dilate(d, kernel), cv2.erode(d, kernel)
    edge = (hi - lo) > jump_dpt
    if not edge.any():
        empty = np.zeros(d.shape, bool)
        return empty, empty, 0
    jump = np.where(edge, hi - lo, 0).astype(np.float32)
    dist, labels = cv2.distanceTransformWithLabels(
        (~edge).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    ys, xs = np.nonzero(edge)
    lut = np.zeros(int(labels.max()) + 1, np.float32)
    lut[labels[ys, xs]] = 2.0 * blur_px_per_dpt * jump[ys, xs]
    band = dist <= np.maximum(lut[labels], 1.0)
    radius = int(np.ceil(2.0 * blur_px_per_dpt * float(jump.max())))
    size = 2 * max(radius, 1) + 1
    near = d >= cv2.dilate(d, np.ones((size, size), np.uint8)) - jump_dpt
    return band, near, radius


def bleeding(
    image: np.ndarray, truth: np.ndarray, near_side: np.ndarray, band: np.ndarray, radius: int
) -> float:
    """Mean fraction of the local foreground colour found in background pixels of the band.

    0 means no colour bleeding; a halo (foreground haze over the background) makes it positive.
    ``image`` and ``truth`` are ``(row, col, 3)`` in 0..1.
    """
    k = (2 * max(radius, 1) + 1,) * 2
    m = near_side.astype(np.float32)
    fg = cv2.boxFilter(truth * m[..., None], -1, k, normalize=False)
    count = cv2.boxFilter(m, -1, k, normalize=False)[..., None]
    fg = fg / np.maximum(count, 1e-6)
    diff = fg - truth
    norm2 = np.sum(diff * diff, axis=2)
    use = band & ~near_side & (count[..., 0] > 0) & (norm2 > 0.02)
    if not use.any():
        return float("nan")
    return float(np.mean(np.sum((image - truth) * diff, axis=2)[use] / norm2[use]))


#: Variance of the gamma-encoded luminance over 9x9 px above which a pixel is "textured".
TEXTURE_VARIANCE = 2e-4


def textured_mask(allinfocus_linear: np.ndarray, *, window: int = 9) -> np.ndarray:
    """Pixels with texture to focus on: local variance (``window`` px box) of the
    gamma-encoded luminance of the true all-in-focus image (linear RGB or grey, 0..1) above
    :data:`TEXTURE_VARIANCE`. (row, col) bool. It counts a flat pixel within ``window / 2``
    of an edge as textured (the edge is in its window)."""
    img = np.clip(np.asarray(allinfocus_linear, np.float32), 0, 1)
    gray = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    gray = gray ** (1 / 2.2)
    mean = cv2.boxFilter(gray, -1, (window, window))
    var = cv2.boxFilter(gray * gray, -1, (window, window)) - mean**2
    return var > TEXTURE_VARIANCE


def depth_errors(
    depth_dpt: np.ndarray, true_dpt: np.ndarray, spacing_dpt: float, mask: np.ndarray | None = None
) -> dict[str, float]:
    """Depth error in slice spacings: RMSE and the fraction of pixels off by more than one slice."""
    err = (np.asarray(depth_dpt, np.float64) - true_dpt) / spacing_dpt
    if mask is not None:
        err = err[mask]
    return {
        "rmse_slices": float(np.sqrt(np.mean(err**2))),
        "off_by_more_than_one": float(np.mean(np.abs(err) > 1.0)),
    }


def ssim(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SSIM map (Wang et al. 2004: Gaussian window sigma 1.5, K1 0.01, K2 0.03) of the
    luminance of two (H, W, 3) images in 0..1; (H, W) float32."""
    def lum(x):
        x = np.ascontiguousarray(np.clip(x, 0, 1), dtype=np.float32)
        return cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) if x.ndim == 3 and x.shape[2] == 3 else x

    x, y = lum(a), lum(b)
    c1, c2 = 0.01**2, 0.03**2

    def blur(v):
        return cv2.GaussianBlur(v, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    num = (2 * mx * my + c1) * (2 * sxy + c2)
    den = (mx * mx + my * my + c1) * (sxx + syy + c2)
    return (num / den).astype(np.float32)
