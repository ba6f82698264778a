"""Synthetic blur where no slice has enough (paper section 6).

A reduced depth-of-field request can ask for more blur than any slice holds: a subject at the
near or far end of the sweep (the background can blur no more than it does in the slice
focused nearest), or a flip factor ``k >> 1``. The composite then clamps to the farthest-
defocused slice. :func:`extend_blur` blurs that result further, in linear light, with a disc
(the thin-lens kernel), by the residual radius ``sqrt(C*^2 - C_clamp^2)`` (disc blurs add in
variance: a disc of radius r has second moment r^2 / 2).

Depth-aware, so colours do not bleed across depth edges: the image is cut into depth layers
(bins of the depth map), and each layer is blurred with its own radius and its own alpha
(premultiplied colour and coverage blurred alike) and composited over the farther ones
(painter's order, far to near: the same result as front-to-back "under"). A near layer's blur
spreads over what lies behind it, as real defocus does; a far layer's blur never picks up the
colour of what occludes it.

Caveat (the paper's Figure 14): a saturated pixel's true brightness is unknown, so a synthetic
blur of it underestimates the brightness that photographic blur would spread; such pixels are
counted and reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from focusd.pipeline.errors import StackError

__all__ = [
    "SyntheticBlur",
    "beyond_stack_pixels",
    "clamped_defocus_px",
    "disc_kernel",
    "extend_blur",
    "layered_disc_blur",
    "residual_blur_px",
]


@dataclass
class SyntheticBlur:
    """What :func:`extend_blur` / :func:`layered_disc_blur` did.

    Attributes
    ----------
    image : (H, W, C) float32 in the input's value scale and encoding.
    residual_px : (H, W) float32 extra blur radius asked for per pixel (0 = none).
    pixels_blurred : pixels whose residual reached ``min_px``.
    saturated_blurred : of those, pixels saturated in the input (any channel).
    layers : depth layers composited; ``layer_radii_px`` the radius each one got.
    notes : human-readable remarks for metadata (the Figure 14 caveat when it applies).
    """

    image: np.ndarray
    residual_px: np.ndarray
    pixels_blurred: int
    saturated_blurred: int
    layers: int
    layer_radii_px: list[float] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def metadata(self) -> dict:
        return {
            "synthetic_blur": True,
            "pixels_blurred": int(self.pixels_blurred),
            "saturated_pixels_blurred": int(self.saturated_blurred),
            "layers": int(self.layers),
            "layer_radii_px": [round(float(r), 3) for r in self.layer_radii_px],
            "notes": list(self.notes),
        }


def disc_kernel(radius_px: float) -> np.ndarray:
    """Anti-aliased uniform disc of ``radius_px`` (>= 0), float32, sums to 1."""
    r = float(radius_px)
    if not (math.isfinite(r) and r >= 0):
        raise StackError(f"radius_px must be a finite number >= 0, got {radius_px!r}")
    n = int(math.ceil(r + 0.5))
    # pixel coverage of the disc, 8 x 8 samples per pixel
    sub = (np.arange(8, dtype=np.float32) + 0.5) / 8 - 0.5
    t = (np.arange(-n, n + 1, dtype=np.float32)[:, None] + sub[None, :]).reshape(-1)
    inside = (t[:, None] ** 2 + t[None, :] ** 2 <= max(r, 1e-3) ** 2).astype(np.float32)
    k = inside.reshape(2 * n + 1, 8, 2 * n + 1, 8).mean(axis=(1, 3))
    if k.sum() == 0:  # radius below a sub-sample: the identity
        k[n, n] = 1.0
    return (k / k.sum()).astype(np.float32)


def residual_blur_px(requested_px, available_px, *, min_px: float = 0.5) -> np.ndarray:
    """Extra disc radius (H, W) float32 that brings a blur of ``available_px`` up to
    ``requested_px`` (both signed pixels): ``sqrt(C*^2 - C^2)`` where ``|C*|`` exceeds
    ``|C|`` and the residual reaches ``min_px``, else 0."""
    c_star = np.asarray(requested_px, np.float64)
    c = np.asarray(available_px, np.float64)
    if c_star.shape != c.shape or c_star.ndim != 2:
        raise StackError(f"requested {c_star.shape} and available {c.shape} must be (H, W) alike")
    res = np.sqrt(np.maximum(np.nan_to_num(c_star) ** 2 - np.nan_to_num(c) ** 2, 0.0))
    return np.where(res >= float(min_px), res, 0.0).astype(np.float32)


def clamped_defocus_px(result, prepared) -> np.ndarray:
    """The blur (H, W, px, signed) each pixel gets when the preliminary focus map is clamped to
    the stack's range (no halo correction): what the stack can give at most. ``result`` is a
    CompositeResult of the PreparedStack ``prepared`` (whose unit system its maps are in)."""
    units = prepared.focus_units
    focus = units.slice_focus
    t = np.clip(result.preliminary_map, float(focus.min()), float(focus.max()))
    return units.defocus_px(t, units.object_focus())


def beyond_stack_pixels(result, prepared, *, min_px: float = 0.5) -> int:
    """How many pixels ask for at least ``min_px`` more blur radius than the stack holds
    (0 when the request's blur is unknown in pixels)."""
    requested = np.asarray(result.requested_defocus, np.float64)
    if not np.all(np.isfinite(requested)):
        return 0
    residual = residual_blur_px(requested, clamped_defocus_px(result, prepared), min_px=min_px)
    return int(np.count_nonzero(residual))


def _layer_edges(depth: np.ndarray, layers: int) -> np.ndarray:
    lo, hi = float(np.min(depth)), float(np.max(depth))
    if hi - lo < 1e-9:
        return np.array([lo - 1.0, hi + 1.0])
    return np.linspace(lo, hi + 1e-6 * (hi - lo), layers + 1)


def layered_disc_blur(
    image,
    depth,
    radius_px,
    *,
    nearest_is_high: bool = True,
    color: str = "srgb",
    scale: float = 255.0,
    layers: int = 24,
    min_px: float = 0.5,
    saturation: float = 0.98,
) -> SyntheticBlur:
    """Blur ``image`` by ``radius_px`` per pixel, layer by layer in depth.

    Parameters
    ----------
    image : (H, W, C) float (or uint) in the value scale ``scale`` (255 for 8-bit frames),
        encoded as ``color`` ("srgb" or "linear"); blurred in linear light.
    depth : (H, W) float depth, larger = nearer when ``nearest_is_high`` (dioptres).
    radius_px : (H, W) float extra disc radius per pixel (0 = leave sharp).
    layers : number of depth bins; each gets the median radius of its pixels that need one.
    min_px : radii below this are not applied.
    saturation : fraction of ``scale`` at which a pixel counts as saturated.
    """
    img = np.asarray(image, np.float32)
    if img.ndim == 2:
        img = img[..., None]
    d = np.nan_to_num(np.asarray(depth, np.float64))
    r = np.nan_to_num(np.asarray(radius_px, np.float32))
    if img.ndim != 3 or d.shape != img.shape[:2] or r.shape != img.shape[:2]:
        raise StackError(
            f"image {img.shape}, depth {d.shape} and radius {r.shape} must share (H, W)"
        )
    if color not in ("srgb", "linear"):
        raise StackError(f"color must be 'srgb' or 'linear', got {color!r}")
    if not (isinstance(layers, int) and layers >= 1):
        raise StackError(f"layers must be an integer >= 1, got {layers!r}")
    from focusd.pipeline.io import linear_to_srgb, srgb_to_linear

    need = r >= float(min_px)
    saturated = np.any(img >= np.float32(saturation * scale), axis=2)
    n_need, n_sat = int(np.count_nonzero(need)), int(np.count_nonzero(need & saturated))
    if n_need == 0:
        return SyntheticBlur(img.copy(), np.zeros_like(r), 0, 0, 0)
    unit = img / np.float32(scale)
    lin = srgb_to_linear(np.clip(unit, 0.0, 1.0)) if color == "srgb" else unit

    edges = _layer_edges(d, layers)
    index = np.clip(np.searchsorted(edges, d, side="right") - 1, 0, len(edges) - 2)
    order = range(len(edges) - 1) if nearest_is_high else range(len(edges) - 2, -1, -1)
    out = lin.copy()  # what shows where every layer is transparent (hidden background)
    radii, used = [], 0
    for i in order:  # far to near
        mask = index == i
        if not mask.any():
            continue
        used += 1
        sel = mask & need
        rad = (
            float(np.median(r[sel])) if np.count_nonzero(sel) * 4 >= np.count_nonzero(mask) else 0.0
        )
        radii.append(rad)
        if rad < min_px:
            out[mask] = lin[mask]
        else:
            _blur_layer_over(out, lin, mask, rad)
    result = linear_to_srgb(out) if color == "srgb" else out
    notes = []
    if n_sat:
        notes.append(
            f"{n_sat} saturated pixels were blurred synthetically: their true brightness is "
            f"unknown, so highlights come out dimmer than real defocus would make them"
        )
    return SyntheticBlur(
        (result * np.float32(scale)).astype(np.float32),
        np.where(need, r, 0.0).astype(np.float32),
        n_need,
        n_sat,
        used,
        radii,
        notes,
    )


def _blur_layer_over(out, lin, mask, radius_px: float) -> None:
    """Composite the layer ``mask`` of the linear image ``lin``, blurred by a disc of
    ``radius_px`` (colour premultiplied by coverage, both blurred alike), over ``out`` (in
    place)."""
    m = mask.astype(np.float32)
    k = disc_kernel(radius_px)
    # only the layer's bounding box grown by the kernel changes (same result, faster)
    n = k.shape[0] // 2
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    y0, y1 = max(rows[0] - n, 0), min(rows[-1] + n + 1, mask.shape[0])
    x0, x1 = max(cols[0] - n, 0), min(cols[-1] + n + 1, mask.shape[1])
    mr = m[y0:y1, x0:x1]
    alpha = cv2.filter2D(mr, -1, k, borderType=cv2.BORDER_REFLECT)
    colour = cv2.filter2D(
        lin[y0:y1, x0:x1] * mr[..., None], -1, k, borderType=cv2.BORDER_REFLECT
    )
    if colour.ndim == 2:
        colour = colour[..., None]
    out[y0:y1, x0:x1] = colour + (1.0 - alpha)[..., None] * out[y0:y1, x0:x1]


def extend_blur(result, prepared, *, min_px: float = 0.5, layers: int = 24) -> SyntheticBlur:
    """Add synthetic blur to a :class:`~focusd.pipeline.process.CompositeResult` where its
    request ``C*`` exceeds what the stack holds.

    The residual per pixel is ``sqrt(C*^2 - C_clamp^2)`` with ``C_clamp`` from
    :func:`clamped_defocus_px`; the composite's own pixels there already come from the
    farthest-defocused slice, so blurring them is blurring that slice further.
    """
    requested = np.asarray(result.requested_defocus, np.float64)
    if not np.all(np.isfinite(requested)):
        raise StackError(
            "the requested defocus is not known in pixels (no optics and no measurable blur "
            "growth); synthetic blur needs it"
        )
    residual = residual_blur_px(requested, clamped_defocus_px(result, prepared), min_px=min_px)
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(
        prepared.dtype, 1.0
    )
    return layered_disc_blur(
        result.image,
        result.depth_map,
        residual,
        nearest_is_high=prepared.nearest_is_high,
        color=prepared.color,
        scale=scale,
        layers=layers,
        min_px=min_px,
    )
