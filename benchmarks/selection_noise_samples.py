"""How many independent samples a box of squared Laplacians of white noise is worth.

``composite.selection_temperature`` models the spread of the selection's measure (the box sum of
the squared 3x3 Laplacian, ``depth._LAPLACIAN_3X3``) on noise as that of ``n`` independent
samples (variance ``2 mean**2 / n``) and takes ``n = window**2 / 4``. This script prints what
white noise gives: exactly, from the kernel's autocorrelation, and in a Monte Carlo, also after a
bilinear warp at a few sub-pixel phases (the selection measures bilinearly warped luminance).

Run::

    .venv/bin/python benchmarks/selection_noise_samples.py
"""

from __future__ import annotations

import cv2
import numpy as np

from focusd.pipeline.depth import _LAPLACIAN_3X3


def autocorrelation(kernel: np.ndarray) -> np.ndarray:
    """(2k-1, 2k-1) autocorrelation of a (k, k) kernel: the covariance of the filtered white
    noise (unit variance) at each offset."""
    k = kernel.shape[0]
    out = np.zeros((2 * k - 1, 2 * k - 1))
    for dy in range(-(k - 1), k):
        for dx in range(-(k - 1), k):
            a = kernel[max(0, -dy):k - max(0, dy), max(0, -dx):k - max(0, dx)]
            b = kernel[max(0, dy):k - max(0, -dy), max(0, dx):k - max(0, -dx)]
            out[dy + k - 1, dx + k - 1] = float((a * b).sum())
    return out


def exact_samples(kernel: np.ndarray, window: int) -> float:
    """``2 mean**2 / variance`` of a ``window`` box sum of the squared filtered white noise
    (Gaussian noise: the covariance of two squares is twice the square of the covariance)."""
    c = autocorrelation(kernel)
    r = c.shape[0] // 2
    total = 0.0
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            pairs = max(0, window - abs(dy)) * max(0, window - abs(dx))
            total += pairs * c[dy + r, dx + r] ** 2
    return float((window * window) ** 2 * c[r, r] ** 2 / total)


def monte_carlo_samples(kernel: np.ndarray, window: int, pre=None, size: int = 1500) -> float:
    noise = np.random.default_rng(0).standard_normal((size, size)).astype(np.float32)
    if pre is not None:
        noise = cv2.filter2D(noise, -1, pre)
    lap = cv2.filter2D(noise, -1, kernel.astype(np.float32))
    energy = cv2.boxFilter(lap * lap, -1, (window, window))[16:-16, 16:-16]
    return float(2 * energy.mean() ** 2 / energy.var())


def main() -> None:
    kernel = _LAPLACIAN_3X3.astype(np.float64)
    c = autocorrelation(kernel)
    print(f"3x3 Laplacian: neighbouring values correlate by {c[2, 1] / c[2, 2]:+.3f}, "
          f"diagonal ones by {c[1, 1] / c[2, 2]:+.3f}")
    print(f"{'window':>6} {'window**2/4':>12} {'exact':>8} {'Monte Carlo':>12}")
    for window in (3, 5, 9):
        print(f"{window:6d} {window * window / 4:12.2f} {exact_samples(kernel, window):8.2f} "
              f"{monte_carlo_samples(kernel, window):12.2f}")
    print("after a bilinear warp (5 px window, Monte Carlo):")
    for name, (a, b) in (("whole pixel", (0.0, 0.0)), ("half a pixel in x", (0.0, 0.5)),
                         ("a quarter in both", (0.25, 0.25)), ("half in both", (0.5, 0.5))):
        pre = np.outer([1 - a, a], [1 - b, b]).astype(np.float32)
        print(f"  {name:18s} {monte_carlo_samples(kernel, 5, pre):6.2f}")


if __name__ == "__main__":
    main()
