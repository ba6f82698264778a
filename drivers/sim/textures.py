"""Materials for simulated scenes: photographic, procedural and flat textures, alpha masks, highlights.

Every texture is an ``(H, W, 3)`` float32 array of **linear** RGB radiance (1.0 = a white
diffuse surface under the simulator's light; emissive highlights go well above 1 and clip at
capture). Every mask is an ``(H, W)`` float32 array in 0..1 (1 = opaque).

Photographs come from scikit-image's bundled sample images (they ship inside the wheel; no
download). When scikit-image is not installed, :func:`photo` falls back to a seeded procedural
texture so the simulator still works, only with less natural content.
"""

from __future__ import annotations

import numpy as np

from focusd.pipeline.io import linear_to_srgb, srgb_to_linear  # noqa: F401 - re-exported

# Bundled (never downloaded) scikit-image samples usable as colour textures. Grey ones are tinted.
PHOTOS: dict[str, str] = {
    "astronaut": "portrait of astronaut Eileen Collins, 512x512 colour",
    "coffee": "cup of coffee on a table, 600x400 colour",
    "chelsea": "Chelsea the cat, 451x300 colour",
    "rocket": "a rocket on its launch pad, 640x427 colour",
    "hubble": "Hubble deep field, 1000x872 colour (dark with bright points)",
    "brick": "brick wall, 512x512 grey",
    "grass": "grass, 512x512 grey",
    "gravel": "gravel, 512x512 grey",
    "camera": "cameraman, 512x512 grey",
}

_SKIMAGE_NAMES = {"hubble": "hubble_deep_field"}


def _load_skimage(name: str) -> np.ndarray | None:
    try:
        import skimage.data
    except ImportError:
        return None
    loader = getattr(skimage.data, _SKIMAGE_NAMES.get(name, name))
    return np.asarray(loader())


def photo(name: str, *, tint=(1.0, 1.0, 1.0), detail: float = 0.1, upsample: int = 2, seed: int = 0) -> np.ndarray:
    """A bundled photograph as a linear-RGB texture.

    Parameters
    ----------
    name : str
        One of :data:`PHOTOS`.
    tint : 3 floats
        Linear RGB multiplier (grey photos get colour this way).
    detail : float
        Contrast of a fine multiplicative grain added at the upsampled resolution, so the
        surface still has texture when seen closer than the photo's own resolution (focus
        measures need detail at every scale). 0 disables it.
    upsample : int
        Integer bicubic upsampling factor applied before the grain.
    seed : int
        Seed of the grain (and of the procedural fallback).

    Returns
    -------
    (H * upsample, W * upsample, 3) float32 linear RGB in 0..1 (times ``tint``).
    """
    if name not in PHOTOS:
        raise ValueError(f"photo name={name!r} is unknown; choose one of {sorted(PHOTOS)}")
    if upsample < 1:
        raise ValueError(f"upsample must be >= 1, got {upsample}")
    import cv2

    image = _load_skimage(name)
    if image is None:
        # No scikit-image: a seeded multi-scale noise stands in for the photograph.
        rng_seed = seed + sum(map(ord, name))
        return noise((512 * upsample, 512 * upsample), seed=rng_seed, tint=tint)
    srgb = image.astype(np.float32) / 255.0
    if srgb.ndim == 2:
        srgb = np.repeat(srgb[:, :, None], 3, axis=2)
    srgb = srgb[:, :, :3]
    if upsample > 1:
        h, w = srgb.shape[:2]
        srgb = cv2.resize(srgb, (w * upsample, h * upsample), interpolation=cv2.INTER_CUBIC)
    linear = srgb_to_linear(np.clip(srgb, 0.0, 1.0))
    if detail > 0:
        grain = np.random.default_rng(seed).normal(1.0, detail, size=linear.shape[:2])
        linear = linear * np.clip(grain, 0.0, 2.0).astype(np.float32)[:, :, None]
    return np.ascontiguousarray(linear * np.asarray(tint, dtype=np.float32))


def noise(shape: tuple[int, int], *, seed: int = 0, tint=(1.0, 1.0, 1.0), mean: float = 0.25, contrast: float = 0.8) -> np.ndarray:
    """Seeded multi-scale (1/f-like) colour noise: texture at every scale.

    Returns ``shape + (3,)`` float32 linear RGB, values about ``mean * (1 +- contrast)``, >= 0.
    """
    import cv2

    h, w = shape
    rng = np.random.default_rng(seed)
    total = np.zeros((h, w, 3), np.float32)
    weight = 0.0
    cell = 2
    while cell <= max(h, w) // 2:
        small = rng.normal(0.0, 1.0, size=(max(h // cell, 2), max(w // cell, 2), 3)).astype(np.float32)
        total += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        weight += 1.0
        cell *= 2
    total /= max(np.sqrt(weight), 1.0)
    out = mean * (1.0 + contrast * np.tanh(total))
    return np.ascontiguousarray(out * np.asarray(tint, dtype=np.float32), dtype=np.float32)


def checker(shape: tuple[int, int], *, squares: int = 8, low: float = 0.05, high: float = 0.8) -> np.ndarray:
    """A grey checkerboard with ``squares`` squares across the width. ``shape + (3,)`` float32."""
    h, w = shape
    size = max(w // squares, 1)
    rows, cols = np.indices((h, w))
    board = ((rows // size + cols // size) % 2).astype(np.float32)
    grey = low + (high - low) * board
    return np.repeat(grey[:, :, None], 3, axis=2)


def flat(shape: tuple[int, int], colour=(0.3, 0.3, 0.3)) -> np.ndarray:
    """A textureless material of one linear colour. ``shape + (3,)`` float32."""
    return np.broadcast_to(np.asarray(colour, np.float32), (*shape, 3)).copy()


def full_mask(shape: tuple[int, int]) -> np.ndarray:
    """An everywhere-opaque mask."""
    return np.ones(shape, np.float32)


def ellipse_mask(shape: tuple[int, int]) -> np.ndarray:
    """The ellipse inscribed in the texture rectangle, anti-aliased. ``(H, W)`` float32."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    nx = (xx + 0.5) / w * 2 - 1
    ny = (yy + 0.5) / h * 2 - 1
    rho = np.sqrt(nx**2 + ny**2)
    # Signed distance to the rim in texels (exact on the axes, close enough elsewhere).
    scale = np.sqrt((nx * w / 2) ** 2 + (ny * h / 2) ** 2) / np.maximum(rho, 1e-6)
    return np.clip(0.5 - (rho - 1.0) * scale, 0.0, 1.0).astype(np.float32)


def rounded_rect_mask(shape: tuple[int, int], *, radius_fraction: float = 0.15) -> np.ndarray:
    """A rectangle with rounded corners filling the texture. ``(H, W)`` float32, anti-aliased."""
    h, w = shape
    r = radius_fraction * min(h, w)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32) + 0.5
    dx = np.maximum(np.maximum(r - xx, xx - (w - r)), 0.0)
    dy = np.maximum(np.maximum(r - yy, yy - (h - r)), 0.0)
    dist = np.sqrt(dx**2 + dy**2) - r  # signed distance to the rounded outline, texels
    edge = np.minimum(np.minimum(xx, w - xx), np.minimum(yy, h - yy))
    dist = np.where((dx > 0) & (dy > 0), dist, -edge)
    return np.clip(0.5 - dist, 0.0, 1.0).astype(np.float32)


def silhouette_mask(name: str = "horse", *, upsample: int = 2) -> np.ndarray:
    """An irregular opaque shape: scikit-image's bundled horse silhouette (an ellipse without it).

    ``(H, W)`` float32 in 0..1, 1 on the shape.
    """
    import cv2

    if name != "horse":
        raise ValueError(f"silhouette name={name!r} is unknown; the only one is 'horse'")
    image = _load_skimage("horse")
    if image is None:
        return ellipse_mask((328 * upsample, 400 * upsample))
    mask = (~image.astype(bool)).astype(np.float32)  # the file is white background, black horse
    h, w = mask.shape
    mask = cv2.resize(mask, (w * upsample, h * upsample), interpolation=cv2.INTER_LINEAR)
    return np.clip(mask, 0.0, 1.0)


def emissive_discs(
    size_px: tuple[int, int],
    size_mm: tuple[float, float],
    centres_mm,
    *,
    radius_mm: float,
    radiance,
    colour=(1.0, 1.0, 1.0),
    supersample: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Small emissive discs (point lights) painted on a transparent sheet.

    Parameters
    ----------
    size_px : (width, height)
        Texture size in texels.
    size_mm : (width, height)
        Physical size of the sheet in mm.
    centres_mm : (n, 2) array-like
        Disc centres in mm, relative to the sheet's centre (x right, y down).
    radius_mm : float
        Disc radius in mm.
    radiance : float or (n,) array-like
        Linear radiance of each disc (values well above 1 saturate at capture).
    colour : 3 floats
        Linear RGB colour multiplier.

    Returns
    -------
    texture : (H, W, 3) float32 linear radiance;  alpha : (H, W) float32 coverage.
    """
    w, h = size_px
    sx, sy = size_mm[0] / w, size_mm[1] / h
    centres = np.asarray(centres_mm, np.float64).reshape(-1, 2)
    radiances = np.broadcast_to(np.asarray(radiance, np.float64), (len(centres),))
    alpha = np.zeros((h, w), np.float32)
    value = np.zeros((h, w), np.float32)
    s = supersample
    reach = int(np.ceil(radius_mm / min(sx, sy))) + 2
    for (cx, cy), rad in zip(centres, radiances, strict=True):
        col = (cx + size_mm[0] / 2) / sx - 0.5
        row = (cy + size_mm[1] / 2) / sy - 0.5
        c0, c1 = max(int(col) - reach, 0), min(int(col) + reach + 1, w)
        r0, r1 = max(int(row) - reach, 0), min(int(row) + reach + 1, h)
        if c0 >= c1 or r0 >= r1:
            continue
        yy, xx = np.mgrid[r0 * s : r1 * s, c0 * s : c1 * s].astype(np.float64)
        xx = (xx + 0.5) / s - 0.5
        yy = (yy + 0.5) / s - 0.5
        inside = ((xx - col) * sx) ** 2 + ((yy - row) * sy) ** 2 <= radius_mm**2
        cover = inside.reshape(r1 - r0, s, c1 - c0, s).mean(axis=(1, 3)).astype(np.float32)
        alpha[r0:r1, c0:c1] = np.maximum(alpha[r0:r1, c0:c1], cover)
        value[r0:r1, c0:c1] = np.where(cover > 0, rad, value[r0:r1, c0:c1])
    texture = value[:, :, None] * np.asarray(colour, np.float32)
    return texture.astype(np.float32), alpha
