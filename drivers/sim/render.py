"""Thin-lens rendering of a :class:`~focusd.drivers.sim.scene.Scene`, and the sensor model.

Geometry (all mm, lens-centred, ``z`` forward, ``X`` right, ``Y`` down in the upright image).
The sensor sits at distance ``S = 1/(1/f - P)`` behind the lens, ``P`` = focus in 1/mm. Image
pixel ``(col, row)`` sees sensor position ``-q`` with ``q = ((col + 0.5 - W/2), (row + 0.5 - H/2))
* pitch`` (the optical image is inverted; presenting ``q`` upright is what a camera does). The
ray from that pixel through lens point ``u`` (``|u| <= A = f/(2N)``) is

    X(z) = u + z d,   d = q/S - u P,

which passes through the pixel's conjugate point on the plane of focus and stays finite at
infinity focus. It meets the plane ``z = z0 + g.X`` at ``z = (z0 + g.u) / (1 - g.d)``. For a
fixed ``u`` this is a homography from pixels to the plane, so every (lens sample, surface)
pair is a warp of the surface's premultiplied RGBA texture restricted to the surface's box in
the image: for a fronto-parallel plane an affine map that ``u`` only shifts (one
``cv2.warpAffine`` per sample), for a tilted plane one ``cv2.warpPerspective`` per prefilter
level on the band of pixels that uses it. Surfaces are composited front to back (``over``), and
the K lens samples are averaged. This gives defocus blur, partial occlusion at depth edges
(the halos of naive compositing appear in real photos for the same reason) and focus breathing.

Sampling and its error (documented choice):

* Lens samples follow a Vogel (golden-angle) spiral, ``u_i = c A sqrt((i + 1/2)/K) (cos, sin)
  (i * 137.5 deg)``, which has exactly the uniform disc's second moment at ``c = 1``.
* To avoid "K discrete copies" of sharp detail at large blur, each surface's texture is
  sampled from a Gaussian-prefiltered level whose width on the surface is half the lens-sample
  spacing, ``sigma = 0.5 h |1 - z P|`` with ``h = A sqrt(pi/K)`` (the area per sample), plus the
  pixel footprint ``0.5 pitch z / S`` (anti-aliasing, like a camera's optical low-pass filter;
  MTF50 at 0.37 cycles/pixel). Levels are half an octave apart; neighbours are
  blended per pixel with weights that make the blended variance exactly ``sigma^2`` (tilted
  planes vary in depth, so their level varies across the image).
* The prefilter widens the blur kernel; the spiral is shrunk by ``c = sqrt(1 - pi/K)`` so that
  the kernel's second moment still equals a uniform disc of radius ``|C|`` exactly
  (``E[r^2] = C^2/2``). The remaining error is the shape: the disc's rim is softened by a
  Gaussian of ``0.5 h`` = ``0.89 |C| / sqrt(K)`` pixels (e.g. 8 % of the radius at K = 128).
  Measured (point light, radius from the second moment): +0.03..0.1 % at K = 128, +0.4 % at
  K = 16, +0.03 px absolute for radii of 0.5-1.3 px. With few samples the bokeh of a bright
  light turns polygonal/star-like (smooth, not K copies); at K = 128 it is a round disc.
* ``samples=None`` picks ``K = pi (R_max / 1.5 px)^2`` (1.5-pixel spacing at the largest blur
  radius in the scene), clipped to 8..128. Against a K = 512 render this gives 40-60 dB PSNR
  (sRGB) on the named scenes, ~40 dB on ``highlights`` at f/1.4 (see
  ``benchmarks/bench_sim_render.py``).

Limits: each pixel point-samples the (bilinearly interpolated) prefiltered texture once per
lens sample instead of integrating over its area, so the total light of a light source about
a pixel across varies by up to ~1.5 % with its sub-pixel position (extended textures average
this out). No vignetting, cos^4 falloff, lens aberrations or diffraction; a texture's resolution is
the sharpness of its alpha edge; surfaces are composited in a fixed front-to-back order, so
they must not interpenetrate where they overlap in the view.

Irradiance is normalised so a uniform scene of radiance L renders as L at any aperture;
:func:`capture` applies the aperture's light loss, shot and read noise, clipping and sRGB.

API: :func:`render_irradiance`, :func:`render_pinhole` (all-in-focus + true depth),
:func:`capture` (sensor), :func:`simulate_stack` / :func:`simulate_scene` (a sweep with
ground truth, :class:`SimulatedStack`), :func:`sweep_positions`, :func:`focus_aperture_grid`,
:func:`auto_samples`, :func:`lens_samples`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from focusd.drivers.sim.scene import LEVEL0_SIGMA, Scene, SimOptics, Surface, TextureLevel
from focusd.drivers.sim.textures import linear_to_srgb

PIXEL_FOOTPRINT = 0.5  # Gaussian sigma of the pixel anti-aliasing filter (pixels); see module doc
LENS_PREFILTER = 0.5  # prefilter sigma as a fraction of the lens-sample spacing
AUTO_SPACING_PX = 1.5
AUTO_MIN_SAMPLES = 8
AUTO_MAX_SAMPLES = 128
MIN_SAMPLES = 4
GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
#: Changes whenever the same scene and optics render differently (caches key on it).
RENDER_VERSION = 2


def lens_samples(count: int, radius_mm: float) -> np.ndarray:
    """Vogel-spiral lens points ``(count, 2)`` mm, shrunk by ``sqrt(1 - pi/count)`` (see module doc)."""
    if count < MIN_SAMPLES:
        raise ValueError(f"samples must be >= {MIN_SAMPLES}, got {count}")
    i = np.arange(count, dtype=np.float64)
    shrink = math.sqrt(1.0 - math.pi * 4 * LENS_PREFILTER**2 / count)
    r = radius_mm * shrink * np.sqrt((i + 0.5) / count)
    theta = i * GOLDEN_ANGLE
    points = np.stack([r * np.cos(theta), r * np.sin(theta)], axis=1)
    # A finite spiral is off centre (by 0.4 % of the radius at K = 128, 2.7 % at K = 16): its
    # blur kernel would shift defocused content by that fraction of the blur radius, a motion
    # no real on-axis aperture makes and that registration then "corrects". Centre it, and
    # restore the second moment the centring removed.
    centred = points - points.mean(axis=0)
    return centred * math.sqrt(np.mean(np.sum(points**2, 1)) / np.mean(np.sum(centred**2, 1)))


def auto_samples(scene: Scene, optics: SimOptics, lens_position_dpt: float, f_number: float | None = None) -> int:
    """The sample count ``samples=None`` uses: 1.5-pixel lens-sample spacing at the largest blur."""
    far, near = scene.depth_range_dpt()
    radius = float(np.max(np.abs(optics.blur_radius_px([far, near], lens_position_dpt, f_number))))
    k = math.ceil(math.pi * (radius / AUTO_SPACING_PX) ** 2)
    return int(min(max(k, AUTO_MIN_SAMPLES), AUTO_MAX_SAMPLES))


def _check_position(optics: SimOptics, lens_position_dpt) -> float:
    try:
        p = float(lens_position_dpt)
    except (TypeError, ValueError):
        raise ValueError(f"lens_position_dpt must be a number, got {lens_position_dpt!r}") from None
    if not math.isfinite(p) or p < 0:
        raise ValueError(f"lens_position_dpt must be finite and >= 0 (0 = infinity), got {p}")
    optics.sensor_distance_mm(p)  # raises for positions closer than the focal length
    return p


@dataclass
class _View:
    """Per-frame constants: image size, pixel-to-direction map d = D @ (col, row, 1) + (-u P)."""

    width: int
    height: int
    pitch: float
    s_mm: float
    p_inv_mm: float
    d_base: np.ndarray = field(init=False)

    def __post_init__(self):
        k = self.pitch / self.s_mm
        self.d_base = np.array(
            [[k, 0.0, (0.5 - self.width / 2) * k], [0.0, k, (0.5 - self.height / 2) * k]]
        )


def _view(optics: SimOptics, p_dpt: float) -> _View:
    return _View(optics.width, optics.height, optics.pixel_pitch_mm, optics.sensor_distance_mm(p_dpt), p_dpt / 1000.0)


def _homography(surface: Surface, view: _View, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Pixel (col, row, 1) -> homogeneous base texel coordinates, the depth row and z0 + g.u.

    ``z(pixel) = (z0 + g.u) / (w_row @ (col, row, 1))``.
    """
    g = np.asarray(surface.slope, np.float64)
    a_d = view.d_base.copy()
    a_d[:, 2] -= u * view.p_inv_mm
    w_row = np.array([0.0, 0.0, 1.0]) - g @ a_d
    zg = surface.z0_mm + float(g @ u)
    numer = np.outer(u, w_row) + zg * a_d  # (X w, Y w)
    h_plane = np.vstack([numer, w_row])
    tx_mm, ty_mm = surface.texel_mm
    left, top = surface.top_left_mm
    to_texel = np.array([[1 / tx_mm, 0, -left / tx_mm - 0.5], [0, 1 / ty_mm, -top / ty_mm - 0.5], [0, 0, 1]])
    return to_texel @ h_plane, w_row, zg


def _roi(surface: Surface, m_base: np.ndarray, view: _View, levels_used) -> tuple[int, int, int, int]:
    """Bounding box (c0, r0, c1, r1) of the surface's (padded) texture in the image."""
    full = (0, 0, view.width, view.height)
    if surface.border == "mirror":
        return full
    try:
        inv = np.linalg.inv(m_base)
    except np.linalg.LinAlgError:
        return full
    corners = []
    for lev in levels_used:
        h, w = lev.image.shape[:2]
        for cx, cy in ((-0.5, -0.5), (w - 0.5, -0.5), (-0.5, h - 0.5), (w - 0.5, h - 0.5)):
            corners.append([(cx - lev.offset) / lev.scale, (cy - lev.offset) / lev.scale, 1.0])
    pts = inv @ np.array(corners).T
    if np.any(pts[2] <= 1e-12):
        return full
    xs, ys = pts[0] / pts[2], pts[1] / pts[2]
    c0 = max(int(math.floor(xs.min())) - 1, 0)
    r0 = max(int(math.floor(ys.min())) - 1, 0)
    c1 = min(int(math.ceil(xs.max())) + 2, view.width)
    r1 = min(int(math.ceil(ys.max())) + 2, view.height)
    return c0, r0, c1, r1


def _exact_level(surface: Surface, view: _View, spacing_mm: float) -> TextureLevel:
    """A fronto-parallel surface's prefilter is the same for every lens sample of a frame, so it
    is made once per frame with the exact Gaussian width: the nearest coarser-or-equal pyramid
    level plus a small residual blur."""
    z = surface.z0_mm
    texel = math.sqrt(surface.texel_mm[0] * surface.texel_mm[1])
    pix = PIXEL_FOOTPRINT * view.pitch * z / view.s_mm
    lens = LENS_PREFILTER * spacing_mm * abs(1.0 - z * view.p_inv_mm)
    sigma = max(math.hypot(pix, lens) / texel, LEVEL0_SIGMA)
    base = surface.levels[0]
    for lev in surface.levels:
        if lev.sigma <= sigma:
            base = lev
    extra = math.sqrt(max(sigma**2 - base.sigma**2, 0.0)) * base.scale  # in the level's texels
    if extra < 0.05:
        return base
    image, offset = base.image, base.offset
    if surface.border == "mirror":
        border = cv2.BORDER_REFLECT_101
    else:
        border = cv2.BORDER_CONSTANT
        pad = int(math.ceil(3.0 * extra)) + 1
        image = cv2.copyMakeBorder(image, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
        offset += pad
    return TextureLevel(cv2.GaussianBlur(image, (0, 0), extra, borderType=border), base.scale, offset, sigma)


@dataclass
class _FrontoPlan:
    """A fronto-parallel surface for one frame. Its pixel -> texel map is affine, and the lens
    point u only shifts it (by ``u (1 - z0 P)`` on the plane), so each sample is one warpAffine
    of the frame's exact prefiltered level, on a box that holds the surface for every sample."""

    level: TextureLevel
    m0: np.ndarray  # (2, 3): box pixel -> level texel, for u = 0
    shift_per_mm: tuple[float, float]  # level texels per mm of lens position, x and y
    roi: tuple[int, int, int, int]
    border: int
    depth_mm: float

    def render(self, u: np.ndarray, transmit: np.ndarray):
        c0, r0, c1, r1 = self.roi
        if transmit[r0:r1, c0:c1].max() < 1e-5:
            return None  # hidden behind opaque surfaces for this lens sample
        m = self.m0.copy()
        m[0, 2] += self.shift_per_mm[0] * u[0]
        m[1, 2] += self.shift_per_mm[1] * u[1]
        rgba = cv2.warpAffine(
            self.level.image, m, (c1 - c0, r1 - r0),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=self.border, borderValue=0,
        )
        return rgba, self.depth_mm, self.roi


def _fronto_plan(surface: Surface, view: _View, spacing_mm: float, lens_reach_mm: float) -> _FrontoPlan | None:
    level = _exact_level(surface, view, spacing_mm)
    m_base, _, _ = _homography(surface, view, np.zeros(2))
    c0, r0, c1, r1 = _roi(surface, m_base, view, [level])
    if surface.border != "mirror":
        # Widen the box by the largest lens-sample shift, in pixels.
        reach = lens_reach_mm * abs(1.0 - surface.z0_mm * view.p_inv_mm) * view.s_mm / (surface.z0_mm * view.pitch)
        margin = int(math.ceil(reach)) + 1
        c0, r0 = max(c0 - margin, 0), max(r0 - margin, 0)
        c1, r1 = min(c1 + margin, view.width), min(r1 + margin, view.height)
    if c1 <= c0 or r1 <= r0:
        return None
    to_level = np.array([[level.scale, 0, level.offset], [0, level.scale, level.offset], [0, 0, 1.0]])
    box = np.array([[1.0, 0, c0], [0, 1.0, r0], [0, 0, 1.0]])
    m0 = (to_level @ m_base @ box)[:2]
    k = 1.0 - surface.z0_mm * view.p_inv_mm
    tx_mm, ty_mm = surface.texel_mm
    border = cv2.BORDER_REFLECT_101 if surface.border == "mirror" else cv2.BORDER_CONSTANT
    return _FrontoPlan(level, m0, (k * level.scale / tx_mm, k * level.scale / ty_mm), (c0, r0, c1, r1), border, surface.z0_mm)


class _TiltedPlan:
    """A tilted surface for one frame. ``1/z`` is affine in the pixel (``z = zg / denom``); the
    prefilter level varies smoothly with depth, so the per-pixel level weights are computed once
    per frame along the chief rays (u = 0) and reused for every lens sample (the ray through u
    meets the plane within a blur radius of the chief ray's point, where the level is nearly
    the same). Each level is warped only on the band of pixels where its weight is non-zero."""

    STEP = 8  # coarse grid (pixels) used to find each level's band

    def __init__(self, surface: Surface, view: _View, spacing_mm: float, lens_reach_mm: float):
        self.surface, self.view = surface, view
        m_base, w_row, zg = _homography(surface, view, np.zeros(2))
        levels = surface.levels
        texel = math.sqrt(surface.texel_mm[0] * surface.texel_mm[1])
        top = len(levels) - 1

        def level_index(z):
            # Prefilter width on the surface (mm): pixel footprint (with foreshortening) + lens spacing.
            pix = PIXEL_FOOTPRINT * view.pitch * z / view.s_mm * np.sqrt(z / zg)
            lens = LENS_PREFILTER * spacing_mm * np.abs(1.0 - z * view.p_inv_mm)
            sigma = np.sqrt(pix**2 + lens**2) / texel
            lf = np.clip(2.0 * np.log2(np.maximum(sigma, LEVEL0_SIGMA) / LEVEL0_SIGMA), 0.0, top)
            # Blend neighbouring levels (variances v and 2v) so the blended variance is sigma^2:
            # the weight of the upper level is 2**frac - 1, not frac.
            base = np.floor(lf)
            return base + (np.exp2(lf - base) - 1.0)

        lo_z, hi_z = surface.depth_range_mm()
        zs = np.linspace(lo_z, hi_z, 9)
        lf_range = level_index(zs)
        lo, hi = int(math.floor(lf_range.min())), int(math.ceil(lf_range.max()))
        c0, r0, c1, r1 = _roi(surface, m_base, view, levels[lo : hi + 1])
        reach = lens_reach_mm * view.s_mm / view.pitch * float(np.abs(1.0 / zs - view.p_inv_mm).max())
        margin = int(math.ceil(reach)) + 1
        c0, r0 = max(c0 - margin, 0), max(r0 - margin, 0)
        c1, r1 = min(c1 + margin, view.width), min(r1 + margin, view.height)
        self.roi = (c0, r0, c1, r1)
        self.bands: list[tuple[TextureLevel, int, int, int, int, np.ndarray]] = []
        self.behind = None
        self.depth_mm = None
        if c1 <= c0 or r1 <= r0:
            return
        h, w = r1 - r0, c1 - c0
        cols = np.arange(c0, c1, dtype=np.float32)
        rows = np.arange(r0, r1, dtype=np.float32)
        denom = (np.float32(w_row[0]) * cols)[None, :] + (np.float32(w_row[1]) * rows + np.float32(w_row[2]))[:, None]
        corners = [w_row[0] * c + w_row[1] * r + w_row[2] for c in (c0, c1 - 1) for r in (r0, r1 - 1)]
        dmin, dmax = min(corners), max(corners)
        if dmin <= 1e-12:
            # Where the ray runs parallel to or away from the plane it never hits it.
            self.behind = denom <= 1e-12
        table_d = np.linspace(max(dmin, 1e-9), max(dmax, 2e-9), 257)
        lf = np.interp(denom, table_d, level_index(zg / table_d)).astype(np.float32)
        step = self.STEP
        coarse = lf[::step, ::step]
        for index in range(lo, hi + 1):
            near = np.abs(coarse - index) < 1.0 + 0.1
            if not near.any():
                continue
            rr = np.flatnonzero(near.any(axis=1))
            cc = np.flatnonzero(near.any(axis=0))
            rb, re = max(rr[0] * step - step, 0), min(rr[-1] * step + 2 * step, h)
            cb, ce = max(cc[0] * step - step, 0), min(cc[-1] * step + 2 * step, w)
            weight = np.clip(1.0 - np.abs(lf[rb:re, cb:ce] - index), 0.0, 1.0)[:, :, None]
            self.bands.append((levels[index], rb, re, cb, ce, np.ascontiguousarray(weight)))
        depth = zg / np.where(denom > 1e-12, denom, np.float32(np.nan))
        self.depth_mm = np.where(np.isfinite(depth), depth, np.inf).astype(np.float32)

    def render(self, u: np.ndarray, transmit: np.ndarray):
        """``(rgba (h, w, 4), depth_mm (h, w) along the chief rays, roi)``, or None if hidden."""
        c0, r0, c1, r1 = self.roi
        if not self.bands or transmit[r0:r1, c0:c1].max() < 1e-5:
            return None
        m_base = _homography(self.surface, self.view, u)[0]
        out = np.zeros((r1 - r0, c1 - c0, 4), np.float32)
        for lev, rb, re, cb, ce, weight in self.bands:
            to_level = np.array([[lev.scale, 0, lev.offset], [0, lev.scale, lev.offset], [0, 0, 1.0]])
            shift = np.array([[1.0, 0, c0 + cb], [0, 1.0, r0 + rb], [0, 0, 1.0]])
            img = cv2.warpPerspective(
                lev.image, to_level @ m_base @ shift, (ce - cb, re - rb),
                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0,
            )
            out[rb:re, cb:ce] += img * weight
        if self.behind is not None:
            out[self.behind] = 0.0
        return out, self.depth_mm, self.roi


def _composite(scene: Scene, view: _View, samples: np.ndarray, spacing_mm: float, *, want_depth: bool = False):
    height, width = view.height, view.width
    total = np.zeros((height, width, 3), np.float32)
    depth_mm = np.full((height, width), np.inf, np.float32) if want_depth else None
    reach = float(np.hypot(samples[:, 0], samples[:, 1]).max()) if len(samples) else 0.0
    plans = [
        _TiltedPlan(s, view, spacing_mm, reach) if s.tilted else _fronto_plan(s, view, spacing_mm, reach)
        for s in scene.surfaces
    ]
    for u in samples:
        transmit = np.ones((height, width), np.float32)
        for surface, plan in zip(scene.surfaces, plans, strict=True):
            got = None if plan is None else plan.render(u, transmit)
            if got is None:
                continue
            rgba, depth, (c0, r0, c1, r1) = got
            t = transmit[r0:r1, c0:c1]
            total[r0:r1, c0:c1] += t[:, :, None] * rgba[:, :, :3]
            if surface is scene.surfaces[-1] and not want_depth:
                break  # nothing behind the last surface: no need to attenuate
            if want_depth:
                # First surface along the chief ray that is at least half opaque.
                d = depth_mm[r0:r1, c0:c1]
                hit = (rgba[:, :, 3] >= 0.5) & np.isinf(d)
                d[hit] = depth[hit] if np.ndim(depth) else depth
            t *= 1.0 - rgba[:, :, 3]
    total /= len(samples)
    return total, depth_mm


def render_irradiance(
    scene: Scene,
    optics: SimOptics,
    lens_position_dpt: float,
    *,
    f_number: float | None = None,
    samples: int | None = None,
) -> np.ndarray:
    """Linear sensor irradiance of a thin-lens camera focused at ``lens_position_dpt``.

    Parameters
    ----------
    scene : Scene
    optics : SimOptics
        Image size, pitch, focal length; ``optics.f_number`` unless ``f_number`` is given.
    lens_position_dpt : float
        Focus in dioptres (1000 / focus distance in mm; 0 = infinity).
    f_number : float, optional
        Overrides ``optics.f_number``.
    samples : int, optional
        Lens samples K (>= 4). Default: :func:`auto_samples`.

    Returns
    -------
    (H, W, 3) float32 linear irradiance, normalised so a uniform radiance L gives L.
    """
    p = _check_position(optics, lens_position_dpt)
    n = float(f_number if f_number is not None else optics.f_number)
    if not (math.isfinite(n) and n > 0):
        raise ValueError(f"f_number must be a finite number > 0, got {f_number!r}")
    k = int(samples) if samples is not None else auto_samples(scene, optics, p, n)
    radius = optics.aperture_radius_mm(n)
    points = lens_samples(k, radius)
    spacing = radius * math.sqrt(math.pi / k)
    image, _ = _composite(scene, _view(optics, p), points, spacing)
    return image


def render_pinhole(scene: Scene, optics: SimOptics, lens_position_dpt: float) -> tuple[np.ndarray, np.ndarray]:
    """All-in-focus (pinhole) image and true depth, in the geometry of a sensor focused at
    ``lens_position_dpt`` (that slice's magnification).

    Returns
    -------
    image : (H, W, 3) float32 linear radiance (with the same pixel anti-aliasing as the lens
        render, so it equals an in-focus render of a fronto-parallel plane)
    depth_dpt : (H, W) float32, dioptres of the first surface along each chief ray that is at
        least half opaque (0 where the ray hits nothing, i.e. infinity)
    """
    p = _check_position(optics, lens_position_dpt)
    image, depth_mm = _composite(scene, _view(optics, p), np.zeros((1, 2)), 0.0, want_depth=True)
    depth_dpt = np.where(np.isfinite(depth_mm), 1000.0 / depth_mm, 0.0).astype(np.float32)
    return image, depth_dpt


# ---------------------------------------------------------------------------------------
# Sensor


def capture(
    irradiance: np.ndarray,
    *,
    f_number: float,
    base_f_number: float,
    exposure_scale: float = 1.0,
    full_well: float = 10000.0,
    read_noise: float = 3.0,
    bit_depth: int = 8,
    rng: np.random.Generator | None = None,
    noise: bool = True,
) -> np.ndarray:
    """Expose, add Poisson-Gaussian noise, clip and sRGB-encode an irradiance image.

    The exposure is fixed across a sweep, so a frame at ``f_number`` collects
    ``(base_f_number / f_number)^2`` of the light of one at ``base_f_number``. At
    ``exposure_scale = 1`` and ``f_number == base_f_number``, irradiance 1.0 fills the full well.

    Parameters
    ----------
    irradiance : (H, W, 3) float array, linear
    f_number, base_f_number : float
    exposure_scale : float
        Multiplies the collected light.
    full_well : float
        Electrons at saturation (sets the shot noise: variance = mean / full_well in linear units).
    read_noise : float
        Gaussian read noise, electrons RMS.
    bit_depth : 8 or 16
    rng : numpy Generator
        Required when ``noise`` is True (determinism comes from its seed).
    noise : bool
        False gives the noiseless, quantised image.

    Returns
    -------
    (H, W, 3) uint8 or uint16 sRGB.
    """
    irr = np.asarray(irradiance)
    if irr.ndim != 3 or irr.shape[2] != 3:
        raise ValueError(f"irradiance must be (H, W, 3), got {irr.shape}")
    if bit_depth not in (8, 16):
        raise ValueError(f"bit_depth must be 8 or 16, got {bit_depth}")
    for name, value in (("f_number", f_number), ("base_f_number", base_f_number), ("exposure_scale", exposure_scale), ("full_well", full_well)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    if read_noise < 0:
        raise ValueError(f"read_noise must be >= 0, got {read_noise}")
    gain = exposure_scale * (base_f_number / f_number) ** 2
    electrons = np.maximum(irr.astype(np.float32), 0.0) * np.float32(gain * full_well)
    if noise:
        if rng is None:
            raise ValueError("capture(noise=True) needs rng=np.random.default_rng(seed)")
        # Clip the mean before Poisson: highlights far above full scale only need to saturate.
        electrons = rng.poisson(np.minimum(electrons, 4.0 * full_well)).astype(np.float32)
        electrons += rng.normal(0.0, read_noise, size=electrons.shape).astype(np.float32)
    linear = electrons / np.float32(full_well)
    code_max = (1 << bit_depth) - 1
    encoded = linear_to_srgb(np.clip(linear, 0.0, 1.0)) * code_max + 0.5  # the sensor clips
    return encoded.astype(np.uint8 if bit_depth == 8 else np.uint16)


# ---------------------------------------------------------------------------------------
# Stacks


@dataclass
class SimulatedStack:
    """A simulated sweep and its ground truth.

    Attributes
    ----------
    frames : (Z, H, W, 3) uint8 or uint16 sRGB, in capture order
    info : list of dict per frame: lens_position_dpt, f_number, exposure_us, analogue_gain,
        timestamp_ns
    depth_dpt : (H, W) float32 true depth (dioptres) in the reference geometry
    allinfocus : (H, W, 3) float32 linear all-in-focus image in the reference geometry
    reference_index : int, the pipeline's default reference frame, the middle of the sweep
        (:func:`focusd.pipeline.align.reference_slice`)
    optics, scene_name, seed, samples : what produced it
    """

    frames: np.ndarray
    info: list[dict]
    depth_dpt: np.ndarray
    allinfocus: np.ndarray
    reference_index: int
    optics: SimOptics
    scene_name: str
    seed: int
    samples: list[int]

    def lens_positions_dpt(self) -> np.ndarray:
        return np.array([f["lens_position_dpt"] for f in self.info], np.float64)

    def to_focal_stack(self):
        """The frames as a :class:`focusd.pipeline.stack.FocalStack` (with the simulator's optics)."""
        from focusd.pipeline.stack import CameraInfo, FocalStack, FrameInfo

        camera = CameraInfo(
            model=self.optics.model,
            focal_length_mm=self.optics.focal_length_mm,
            f_number=self.optics.f_number,
            pixel_pitch_mm=self.optics.pixel_pitch_mm,
            width=self.optics.width,
            height=self.optics.height,
            extra={"simulated": True, "scene": self.scene_name, "seed": self.seed},
        )
        info = [FrameInfo(**{k: f[k] for k in ("lens_position_dpt", "f_number", "exposure_us", "analogue_gain", "timestamp_ns")}) for f in self.info]
        return FocalStack(self.frames, info, camera, color="srgb")


FRAME_INTERVAL_NS = 33_333_333  # 30 frames/s
NOMINAL_EXPOSURE_US = 10_000.0


def focus_aperture_grid(lens_positions_dpt: Sequence[float], f_numbers: Sequence[float]) -> tuple[list[float], list[float]]:
    """Per-frame (lens position, f-number) lists for a focus-aperture sweep: every f-number at
    every lens position, the f-numbers varying fastest."""
    lens = [float(p) for p in lens_positions_dpt for _ in f_numbers]
    fnum = [float(n) for _ in lens_positions_dpt for n in f_numbers]
    return lens, fnum


def simulate_stack(
    scene: Scene,
    optics: SimOptics,
    lens_positions_dpt: Sequence[float],
    *,
    f_numbers: Sequence[float] | None = None,
    bit_depth: int = 8,
    seed: int = 0,
    samples: int | None = None,
    noise: bool = True,
    exposure_scale: float = 1.0,
    progress: Callable[[int, float, int, float], None] | None = None,
) -> SimulatedStack:
    """Render and capture a focal sweep with constant exposure, plus its ground truth.

    Parameters
    ----------
    scene, optics : what to image and with which camera
    lens_positions_dpt : sequence of float, one per frame, dioptres
    f_numbers : sequence of float, optional
        One per frame (see :func:`focus_aperture_grid` for focus-aperture blocks). Default: all
        ``optics.f_number``. The exposure is fixed for the widest aperture in the sweep.
    bit_depth : 8 or 16
    seed : int
        Seeds the sensor noise (each frame gets its own child stream).
    samples : int, optional
        Lens samples per frame; default :func:`auto_samples` per frame.
    noise : bool
    exposure_scale : float
        Light multiplier (1.0: radiance 1 at the widest aperture reaches full scale).
    progress : callable, optional
        Called after each frame as ``progress(index, lens_position_dpt, samples, seconds)``.

    Returns
    -------
    SimulatedStack; truth (``depth_dpt``, ``allinfocus``) is in the geometry of the frame
    ``reference_index``, the one the pipeline composites into by default (the middle of the
    sweep).
    """
    positions = [_check_position(optics, p) for p in lens_positions_dpt]
    if not positions:
        raise ValueError("lens_positions_dpt must contain at least one position")
    if f_numbers is None:
        fnums = [float(optics.f_number)] * len(positions)
    else:
        fnums = [float(n) for n in f_numbers]
        if len(fnums) != len(positions):
            raise ValueError(
                f"f_numbers has {len(fnums)} entries for {len(positions)} lens positions; give one per "
                f"frame (focus_aperture_grid builds focus-aperture blocks)"
            )
        if not all(math.isfinite(n) and n > 0 for n in fnums):
            raise ValueError(f"f_numbers must all be finite and > 0, got {fnums}")
    base = min(fnums)
    streams = np.random.SeedSequence(seed).spawn(len(positions))
    frames = np.empty((len(positions), optics.height, optics.width, 3), np.uint8 if bit_depth == 8 else np.uint16)
    info, used = [], []
    for i, (p, n) in enumerate(zip(positions, fnums, strict=True)):
        started = time.monotonic()
        k = int(samples) if samples is not None else auto_samples(scene, optics, p, n)
        irr = render_irradiance(scene, optics, p, f_number=n, samples=k)
        frames[i] = capture(
            irr, f_number=n, base_f_number=base, exposure_scale=exposure_scale, bit_depth=bit_depth,
            rng=np.random.default_rng(streams[i]), noise=noise,
        )
        info.append(
            {
                "lens_position_dpt": p,
                "f_number": n,
                "exposure_us": NOMINAL_EXPOSURE_US * exposure_scale,
                "analogue_gain": 1.0,
                "timestamp_ns": i * FRAME_INTERVAL_NS,
            }
        )
        used.append(k)
        if progress is not None:
            progress(i, p, k, time.monotonic() - started)
    from focusd.pipeline.align import reference_slice

    ref = reference_slice(positions)
    allinfocus, depth = render_pinhole(scene, optics, positions[ref])
    return SimulatedStack(frames, info, depth, allinfocus, ref, optics, scene.name, int(seed), used)


def sweep_positions(optics: SimOptics, slices: int, *, near_dpt: float | None = None, far_dpt: float | None = None) -> list[float]:
    """``slices`` lens positions evenly spaced in dioptres from ``far_dpt`` to ``near_dpt``
    (defaults: the optics' lens range), in sweep order far to near."""
    near = optics.lens_max_dpt if near_dpt is None else float(near_dpt)
    far = optics.lens_min_dpt if far_dpt is None else float(far_dpt)
    limit = 1000.0 / optics.focal_length_mm
    if not (math.isfinite(near) and math.isfinite(far) and 0 <= far <= near < limit):
        raise ValueError(f"near_dpt={near}, far_dpt={far}: need 0 <= far <= near < {limit:.1f} dpt")
    if int(slices) < 1:
        raise ValueError(f"slices must be >= 1, got {slices}")
    if int(slices) == 1:
        return [near]
    return [float(v) for v in np.linspace(far, near, int(slices))]


def simulate_scene(
    name: str,
    *,
    width: int = 160,
    height: int = 120,
    slices: int = 8,
    camera: str = "dslr",
    f_number: float | None = None,
    near_dpt: float | None = None,
    far_dpt: float | None = None,
    seed: int = 0,
    **kwargs,
) -> SimulatedStack:
    """One-call sweep of a named scene (see :data:`~focusd.drivers.sim.scene.SCENES`) with a
    preset camera; ``kwargs`` go to :func:`simulate_stack` (bit_depth, samples, noise...).

    Example: ``simulate_scene("occluder", width=240, height=160, slices=10, f_number=2.0)``.
    """
    from focusd.drivers.sim.scene import make_scene

    optics = SimOptics.preset(camera, width=width, height=height)
    if f_number is not None:
        optics = dataclasses.replace(optics, f_number=float(f_number))
    positions = sweep_positions(optics, slices, near_dpt=near_dpt, far_dpt=far_dpt)
    return simulate_stack(make_scene(name, seed=seed), optics, positions, seed=seed, **kwargs)


def with_size(optics: SimOptics, width: int, height: int) -> SimOptics:
    """The same camera at another image size: pixel pitch scaled to keep the sensor width."""
    return dataclasses.replace(optics, width=width, height=height, pixel_pitch_mm=optics.pixel_pitch_mm * optics.width / width)
