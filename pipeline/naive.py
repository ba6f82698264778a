"""The floor every composite must clear: a naive per-pixel focus argmax.

This is the reference floor of the project's quality claims, defined outside focusd
(``naive_argmax.py`` among the shared tools) and reproduced here bit for bit so that the bench
and the tests can run it in-process: slices aligned to the middle slice by the thin-lens
chief-ray magnification (bilinear), then each pixel takes the slice with the largest box sum of
the squared 3x3 Laplacian of its sRGB luminance. No smoothing, blending or halo handling.
"""

from __future__ import annotations

import cv2
import numpy as np

from focusd.pipeline.errors import StackError

__all__ = ["naive_argmax", "to_uint16"]


def naive_argmax(
    frames: np.ndarray,
    positions_dpt,
    *,
    focal_length_mm: float,
    window: int = 5,
) -> np.ndarray:
    """Per-pixel argmax of a box-summed squared Laplacian, after the optics' magnification.

    Parameters
    ----------
    frames : ndarray ``(Z, row, col, 3)`` or ``(Z, row, col)``, uint8, uint16 or float32
        sRGB-encoded slices in capture order, RGB channel order (float32: sRGB values in
        [0, 1]). Only the slices taken at the camera's own f-number belong here.
    positions_dpt : sequence of float, length Z
        Lens focus of each slice, dioptres.
    focal_length_mm : float
        Lens focal length, millimetres.
    window : int, optional
        Side of the square box summing the squared Laplacian, pixels (odd, >= 1).

    Returns
    -------
    ndarray ``(row, col[, 3])`` float32
        The composite, sRGB values (not clipped), in the geometry of slice ``Z // 2``.

    Notes
    -----
    Slice ``j`` is resampled so that reference pixel ``x`` reads slice pixel
    ``c + s_j (x - c)``, with ``s_j = S_j / S_ref`` the ratio of sensor distances and ``c`` the
    frame centre; ties keep the earlier slice. Colour frames are handled in OpenCV's BGR order
    internally, so that luminance is summed exactly as the shared tool sums it.
    """
    frames = np.asarray(frames)
    if frames.ndim == 4 and frames.shape[-1] == 1:
        frames = frames[..., 0]
    if frames.ndim not in (3, 4) or (frames.ndim == 4 and frames.shape[-1] != 3):
        raise StackError(
            f"frames must have shape (Z, row, col) or (Z, row, col, 3), got {frames.shape}"
        )
    if frames.dtype not in (np.uint8, np.uint16, np.float32):
        raise StackError(f"frames must be uint8, uint16 or float32, got {frames.dtype}")
    positions = np.asarray(positions_dpt, dtype=np.float64).reshape(-1)
    if positions.size != frames.shape[0] or frames.shape[0] < 1:
        raise StackError(
            f"positions_dpt has {positions.size} entries for {frames.shape[0]} frames"
        )
    if not np.isfinite(positions).all():
        raise StackError("positions_dpt must be finite")
    if not (np.isfinite(focal_length_mm) and focal_length_mm > 0):
        raise StackError(f"focal_length_mm must be > 0, got {focal_length_mm}")
    if int(window) != window or window < 1 or window % 2 == 0:
        raise StackError(f"window must be an odd integer >= 1, got {window}")
    # the tool's own expression of the thin-lens sensor distance, so that scales agree to the bit
    sensor = [1.0 / (1.0 / float(focal_length_mm) - float(p) / 1000.0) for p in positions]
    ref = len(sensor) // 2
    h, w = frames.shape[1:3]
    c = np.array([w / 2 - 0.5, h / 2 - 0.5])
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(frames.dtype, 1.0)
    best = best_energy = None
    for frame, s_mm in zip(frames, sensor, strict=True):
        im = frame[..., ::-1] if frame.ndim == 3 else frame
        im = im.astype(np.float32) / scale
        s = s_mm / sensor[ref]
        m = np.array([[s, 0, c[0] * (1 - s)], [0, s, c[1] * (1 - s)]])
        im = cv2.warpAffine(im, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_REPLICATE)
        grey = cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) if im.ndim == 3 else im
        energy = cv2.boxFilter(cv2.Laplacian(grey, cv2.CV_32F, ksize=3) ** 2, -1, (window, window))
        if best is None:
            best_energy, best = energy, im.copy()
        else:
            sharper = energy > best_energy
            best_energy = np.where(sharper, energy, best_energy)
            best[sharper] = im[sharper]
    return np.ascontiguousarray(best[..., ::-1] if best.ndim == 3 else best)


def to_uint16(image: np.ndarray) -> np.ndarray:
    """``image`` (sRGB values, float) as the 16-bit PNG the shared tool writes: clipped to
    [0, 1], times 65535, rounded."""
    return np.round(np.clip(image, 0, 1) * 65535).astype(np.uint16)
