"""Focus-aperture blocks: all-in-focus with a per-pixel aperture (paper section 3.5).

A block holds frames at several f-numbers for each focus position (``FrameInfo.f_number``
per frame), captured with the exposure held constant, so small apertures are darker and,
after exposure compensation, noisier. Halo correction on a focal stack trades sharpness near
depth edges for freedom from halos (the focus moves away from the background near an
occluder); stopping the aperture down there satisfies the same bound (Eq. 4,
``|grad ln S| <= 1 / (factor A)``) without moving the focus.

Two passes (the paper's modified Algorithm 1):

1. **Aperture.** With the all-in-focus map ``u0 = ln S_hat``, each pixel gets the largest
   aperture ``A`` at which it already satisfies the bound against every other pixel
   (``u0(q) - u0(p) <= c(A) |p - q|``, ``c(A) = pitch / (factor A)``), found on a ladder of
   apertures between the widest and the narrowest available (log-spaced, ``levels_per_stop``
   per stop); where even the narrowest is not enough it is used anyway.
2. **Focus.** The foreground-favoured envelope with the per-pixel slope ``c(A(p))``: the
   smallest map ``u >= u0`` with ``u(p) >= u(n) - c(p) |p - n|`` for neighbours (octagonal
   chamfer distances, slope scaled by ``1 / OCTAGONAL_EXCESS`` so the Euclidean bound holds).

Compositing interpolates in focus (the bracketing slices, section 3.3, the same plan for every
aperture since they share focus positions) and in aperture (linear in ``A`` between the two
available apertures around ``A(p)``), in linear light after exposure compensation
(``(N / N_widest)^2`` times the exposure and gain ratio), so tone stays consistent.
Blending two apertures approximates the intermediate one; the halo checker
:func:`block_halo_violations` checks the maps against the per-pixel bound.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from focusd.pipeline import composite as compositing
from focusd.pipeline import optics
from focusd.pipeline.errors import MissingOpticsError, StackError
from focusd.pipeline.halo import HALO_FACTOR, OCTAGONAL_EXCESS, HaloViolations

__all__ = [
    "BlockComposite",
    "BlockLayout",
    "aperture_map",
    "block_halo_violations",
    "block_layout",
    "compose_block",
    "composite_block",
    "is_block",
    "variable_envelope",
    "widest_focal_stack",
]

_CROSS = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], np.uint8)
_DIAG = np.array([[1, 0, 1], [0, 0, 0], [1, 0, 1]], np.uint8)


@dataclass(frozen=True)
class BlockLayout:
    """Frame indices of a focus-aperture block.

    ``f_numbers`` (M,) ascending (widest first), ``lens_positions_dpt`` (P,) in the order of
    the widest aperture's frames, ``index`` (M, P) int: the frame at aperture m, position p.
    """

    f_numbers: np.ndarray
    lens_positions_dpt: np.ndarray
    index: np.ndarray


def block_layout(lens_positions_dpt, f_numbers, *, decimals: int = 6) -> BlockLayout | None:
    """The block layout of per-frame lens positions and f-numbers, or None when all frames
    share one f-number (a plain focal stack). Raises StackError when some f-number lacks a
    lens position the others have (an incomplete block)."""
    p = np.asarray(lens_positions_dpt, np.float64).reshape(-1)
    n = np.asarray(f_numbers, np.float64).reshape(-1)
    if p.size != n.size:
        raise StackError(f"{p.size} lens positions for {n.size} f-numbers: give one per frame")
    fnums = np.unique(np.round(n, decimals))
    if fnums.size < 2:
        return None
    wide = np.round(n, decimals) == fnums[0]
    positions = p[wide]
    index = np.empty((fnums.size, positions.size), np.int64)
    for m, fn in enumerate(fnums):
        frames = np.flatnonzero(np.round(n, decimals) == fn)
        for j, pos in enumerate(positions):
            hit = frames[np.abs(p[frames] - pos) < 10.0**-decimals]
            if hit.size != 1:
                raise StackError(
                    f"focus-aperture block incomplete: f/{fn:g} has {hit.size} frames at lens "
                    f"position {pos:g} dpt (need exactly one at every position of f/{fnums[0]:g})"
                )
            index[m, j] = hit[0]
    return BlockLayout(fnums, positions, index)


def is_block(stack) -> bool:
    """True for a FocalStack whose frames carry two or more f-numbers (see :func:`block_layout`)."""
    fn = stack.f_numbers() if hasattr(stack, "f_numbers") else None
    pos = stack.lens_positions_dpt() if hasattr(stack, "lens_positions_dpt") else None
    return fn is not None and pos is not None and np.unique(np.round(fn, 6)).size > 1


def widest_focal_stack(stack):
    """The block's widest-aperture frames as a plain FocalStack (for modes other than
    all-in-focus, which use the focal stack alone)."""
    from focusd.pipeline.stack import FocalStack

    layout = block_layout(stack.lens_positions_dpt(), stack.f_numbers())
    if layout is None:
        return stack
    wide = layout.index[0]
    return FocalStack(
        stack.frames[wide], [stack.info[i] for i in wide], stack.camera, color=stack.color
    )


def _neighbour_max(u: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    return cv2.dilate(u, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)


def variable_envelope(u0, slope, *, max_iterations: int | None = None) -> np.ndarray:
    """Smallest map ``u >= u0`` with ``u(p) >= u(n) - slope(p) d(p, n)`` for the 8 neighbours
    (``d`` = 1 or sqrt 2; the slope is divided by OCTAGONAL_EXCESS so the result also meets
    the Euclidean bound). ``slope`` scalar or (H, W); float64 out.

    With a varying slope this bounds chains of neighbours, which implies Eq. 4 for every
    pixel pair when the slope map comes from :func:`aperture_map` (only pixels left at the
    narrowest aperture, the largest slope, need raising); not for an arbitrary slope map."""
    u = np.asarray(u0, np.float64)
    if u.ndim != 2:
        raise StackError(f"u0 must be an (H, W) map, got shape {u.shape}")
    c = np.broadcast_to(np.asarray(slope, np.float64), u.shape) / OCTAGONAL_EXCESS
    if not np.all(c > 0):
        raise StackError("slope must be > 0 everywhere")
    # float32 relative to the minimum: keeps the digits, cv2.dilate is fast on it
    base = float(u.min())
    v = (u - base).astype(np.float32)
    c1 = c.astype(np.float32) * np.float32(1 - 1e-5)  # shave so rounding cannot break the bound
    c2 = c1 * np.float32(math.sqrt(2.0))
    limit = max_iterations or int(math.hypot(*u.shape)) + 1
    for _ in range(limit):
        cand = np.maximum(_neighbour_max(v, _CROSS) - c1, _neighbour_max(v, _DIAG) - c2)
        new = np.maximum(v, cand)
        if np.array_equal(new, v):
            break
        v = new
    return np.where(v > (u - base).astype(np.float32), v.astype(np.float64) + base, u)


def aperture_map(
    u0,
    apertures_mm,
    *,
    pixel_pitch_mm: float,
    factor: float = HALO_FACTOR,
    levels_per_stop: int = 4,
    tolerance: float = 1e-7,
) -> np.ndarray:
    """Pass 1: the largest aperture radius (H, W, mm) at which each pixel of ``u0 = ln S``
    already meets the halo bound, from a log-spaced ladder between ``max(apertures_mm)`` and
    ``min(apertures_mm)`` (the narrowest where nothing is enough)."""
    u = np.asarray(u0, np.float64)
    a = np.asarray(apertures_mm, np.float64).reshape(-1)
    if a.size < 1 or not np.all(a > 0):
        raise StackError(f"apertures_mm must be positive radii, got {a}")
    a_max, a_min = float(a.max()), float(a.min())
    stops = 2.0 * math.log2(a_max / a_min) if a_max > a_min else 0.0
    n = max(int(math.ceil(stops * levels_per_stop)), 1) + 1
    ladder = a_max * (a_min / a_max) ** np.linspace(0.0, 1.0, n)  # widest first
    out = np.full(u.shape, a_min)
    undecided = np.ones(u.shape, bool)
    for radius in ladder:
        c = pixel_pitch_mm / (factor * radius)
        ok = (variable_envelope(u, c) - u <= tolerance) & undecided
        out[ok] = radius
        undecided &= ~ok
        if not undecided.any():
            break
    return out


def block_halo_violations(
    sensor_map_mm, aperture_mm, *, pixel_pitch_mm: float, factor: float = HALO_FACTOR, max_radius_px=None
) -> HaloViolations:
    """Independent brute-force check of a block's maps: for every pixel pair within reach,
    ``ln S(q) - ln S(p) <= |p - q| pitch / (factor A(p))`` (Euclidean distance): the pixel
    focused farther (p) must not see the nearer one's light through its own aperture.
    With a constant aperture this is exactly :func:`focusd.pipeline.halo.halo_violations`."""
    u = np.log(np.asarray(sensor_map_mm, np.float64))
    c = pixel_pitch_mm / (factor * np.asarray(aperture_mm, np.float64))
    if u.shape != c.shape or u.ndim != 2:
        raise StackError("sensor_map_mm and aperture_mm must be (H, W) maps of one shape")
    h, w = u.shape
    span = float(u.max() - u.min())
    radius = int(math.ceil(span / float(c.min()))) if span > 0 else 0
    radius = min(radius, int(math.ceil(math.hypot(h, w))))
    if max_radius_px is not None:
        radius = min(radius, int(max_radius_px))
    worst, count, pair = 0.0, 0, None
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            dist = math.hypot(dy, dx)
            if dist == 0 or dist > radius or abs(dy) >= h or abs(dx) >= w:
                continue
            # p at [y, x], q at [y + dy, x + dx]
            py, qy = slice(max(-dy, 0), h - max(dy, 0)), slice(max(dy, 0), h + min(dy, 0))
            px, qx = slice(max(-dx, 0), w - max(dx, 0)), slice(max(dx, 0), w + min(dx, 0))
            rise = u[qy, qx] - u[py, px]
            ratio = rise / (c[py, px] * dist)
            count += int(np.count_nonzero(ratio > 1 + 1e-9))
            i = int(np.argmax(ratio))
            if ratio.flat[i] > worst:
                worst = float(ratio.flat[i])
                y, x = divmod(i, ratio.shape[1])
                y0, x0 = y + max(-dy, 0), x + max(-dx, 0)
                pair = ((y0, x0), (y0 + dy, x0 + dx))
    return HaloViolations(worst, count, pair, radius)


@dataclass
class BlockComposite:
    """A block's all-in-focus composite.

    Attributes
    ----------
    result : CompositeResult with the block's image and maps (``final_map`` = S~ in mm).
    aperture_mm : (H, W) float64 per-pixel aperture radius A~ (pass 1).
    f_number_map : (H, W) float64 the equivalent f-number ``f / (2 A~)``.
    layout : BlockLayout.
    focal_stack : CompositeResult of the widest aperture alone (the focal-stack-only,
        halo-corrected all-in-focus, interpolated between bracketing slices as the block's
        gather is, for comparison), when ``compare=True``. (The default all-in-focus of
        that stack selects the sharpest slice per pixel instead; on the test's occluder
        block it is 0.3 dB below the block in the edge band and 0.2 dB above it overall.)
    prepared : the PreparedStack of the widest aperture's frames (alignment, depth).
    """

    result: Any
    aperture_mm: np.ndarray
    f_number_map: np.ndarray
    layout: BlockLayout
    gains: np.ndarray
    focal_stack: Any = None
    prepared: Any = field(default=None, repr=False)
    apertures_mm: np.ndarray | None = None
    frames_by_aperture: list = field(default_factory=list, repr=False)

    def aligned(self, frames) -> list[np.ndarray]:
        """Another capture of the same block layout (Z, H, W, C), split by aperture and warped
        with this block's alignment (e.g. a noise-free render, to measure noise)."""
        return _split_aligned(frames, self.layout, self.prepared.alignment)

    def recompose(self, frames, *, focal_stack: bool = False) -> np.ndarray:
        """Composite ``frames`` (same layout) with this block's maps; with ``focal_stack``,
        the widest aperture alone with the focal-stack composite's map (needs compare=True)."""
        split = self.aligned(frames)
        p = self.prepared
        scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(split[0].dtype, 1.0)
        if focal_stack:
            if self.focal_stack is None:
                raise StackError("recompose(focal_stack=True) needs composite_block(compare=True)")
            plan = compositing.bracket(
                p.slice_sensor_mm, self.focal_stack.final_map, object_position=p.object_sensor_mm
            )
            return compositing.composite_from_plan(split[0], plan)
        return compose_block(
            split,
            p.slice_sensor_mm,
            self.result.final_map,
            self.aperture_mm,
            self.apertures_mm,
            self.gains,
            object_position=p.object_sensor_mm,
            color=p.color,
            scale=scale,
        )


def _split_aligned(frames, layout: BlockLayout, alignment) -> list[np.ndarray]:
    from focusd.pipeline.align import warp_slice

    f = np.asarray(frames)
    transforms = None if alignment is None else alignment.transforms
    out = []
    for m in range(layout.index.shape[0]):
        sub = f[layout.index[m]]  # fancy index: a copy, warped in place
        if transforms is not None:
            for j in range(sub.shape[0]):
                sub[j] = warp_slice(sub[j], transforms[j]).reshape(sub.shape[1:])
        out.append(sub)
    return out


def _exposure_gains(info, layout: BlockLayout, f_numbers: np.ndarray) -> np.ndarray:
    # linear-light factor bringing each aperture to the widest one's exposure
    gains = np.empty(layout.index.shape[0])
    for m in range(layout.index.shape[0]):
        i0, iw = int(layout.index[m, 0]), int(layout.index[0, 0])
        g = (f_numbers[i0] / f_numbers[iw]) ** 2
        if info is not None:
            e, ew = info[i0].exposure_us, info[iw].exposure_us
            a, aw = info[i0].analogue_gain, info[iw].analogue_gain
            if e and ew:
                g *= ew / e
            if a and aw:
                g *= aw / a
        gains[m] = g
    return gains


def compose_block(
    frames_by_aperture,
    sensor_positions_mm,
    sensor_map_mm,
    aperture_mm,
    apertures_mm,
    gains,
    *,
    object_position=None,
    object_rank_map=None,
    color: str = "srgb",
    scale: float = 255.0,
) -> np.ndarray:
    """Composite given maps: focus by bracketing slices, aperture linear in A between the two
    available apertures around ``aperture_mm``, in linear light with ``gains`` (M,).

    ``frames_by_aperture``: M aligned (P, H, W, C) stacks, widest aperture first, slices in
    the order of ``sensor_positions_mm`` (P,). Returns (H, W, C) float32 in ``scale``."""
    from focusd.pipeline.io import linear_to_srgb, srgb_to_linear

    a_avail = np.asarray(apertures_mm, np.float64)  # descending (widest first)
    if object_rank_map is None and object_position is not None:
        object_rank_map = compositing.object_rank(sensor_positions_mm, object_position)
    plan = compositing.bracket(sensor_positions_mm, sensor_map_mm, object_rank_map=object_rank_map)
    a = np.clip(np.asarray(aperture_mm, np.float64), a_avail.min(), a_avail.max())
    # position of A~ on the available apertures (descending): m + t between m and m + 1
    ranks = np.interp(-a, -a_avail, np.arange(a_avail.size, dtype=np.float64))
    out = None
    for m, frames in enumerate(frames_by_aperture):
        weight = np.clip(1.0 - np.abs(ranks - m), 0.0, 1.0).astype(np.float32)
        if not weight.any():
            continue
        img = compositing.composite_from_plan(frames, plan) / np.float32(scale)
        lin = srgb_to_linear(np.clip(img, 0, 1)) if color == "srgb" else img
        lin *= np.float32(gains[m])
        term = lin * (weight[..., None] if lin.ndim == 3 else weight)
        out = term if out is None else out + term
    if color == "srgb":
        out = linear_to_srgb(np.clip(out, 0.0, 1.0))
    return (out * np.float32(scale)).astype(np.float32)


def _checked_layout(stack) -> BlockLayout:
    """The block's layout, or an error naming what it lacks."""
    positions, fnums = stack.lens_positions_dpt(), stack.f_numbers()
    cam = stack.camera
    missing = [
        name
        for name, v in (
            ("lens_positions_dpt", positions),
            ("per-frame f-numbers", fnums),
            ("focal_length_mm", cam.focal_length_mm),
            ("pixel_pitch_mm", cam.pixel_pitch_mm),
        )
        if v is None
    ]
    if missing:
        raise MissingOpticsError(f"a focus-aperture block needs {', '.join(missing)}",
                                 parameter=[m for m in missing if " " not in m])
    layout = block_layout(positions, fnums)
    if layout is None:
        raise StackError("not a focus-aperture block: every frame has the same f-number")
    return layout


def _prepared_widest(stack, layout: BlockLayout, **options):
    """(PreparedStack of the widest aperture's frames, every aperture's aligned frames)."""
    from focusd.pipeline.process import PreparedStack
    from focusd.pipeline.stack import FocalStack

    wide = layout.index[0]
    sub = FocalStack(
        stack.frames[wide],
        [stack.info[i] for i in wide],
        stack.camera,
        color=stack.color,
    )
    prepared = PreparedStack(sub, f_number=float(layout.f_numbers[0]), **options)
    # the other apertures share the widest one's focus positions, hence its transforms
    narrower = BlockLayout(layout.f_numbers[1:], layout.lens_positions_dpt, layout.index[1:])
    frames_by_aperture = [
        prepared.frames,
        *_split_aligned(stack.frames, narrower, prepared.alignment),
    ]
    return prepared, frames_by_aperture


def _block_settings(stack, layout: BlockLayout, prepared, gains, a_map, apertures, *,
                    factor: float, preset: str, align: str, shape) -> dict:
    """The JSON-able settings of a block composite (for metadata)."""
    cam = stack.camera
    f_mm = float(cam.focal_length_mm)
    f_map = f_mm / (2.0 * a_map)
    h, w = shape
    from focusd.pipeline.process import PIPELINE_VERSION

    return {
        "pipeline_version": PIPELINE_VERSION,
        "mode": "allfocus",
        "focus_aperture_block": True,
        "block_f_numbers": [float(n) for n in layout.f_numbers],
        "block_exposure_gains": [round(float(g), 6) for g in gains],
        "block_algorithm": "two-pass (aperture, then focus) halo correction, section 3.5",
        "block_f_number_used": [float(f_map.min()), float(f_map.max())],
        "block_narrowed_pixels": int(np.count_nonzero(a_map < apertures.max())),
        "halo": True,
        "halo_factor": factor,
        "halo_metric": "octagonal",
        "preset": preset,
        "units": "dpt",
        "focal_length_mm": f_mm,
        "f_number": float(layout.f_numbers[0]),
        "pixel_pitch_mm": float(cam.pixel_pitch_mm),
        "lens_positions_dpt": [float(p) for p in layout.lens_positions_dpt],
        "reference_index": int(layout.index[0][prepared.reference_index]),
        "alignment_model": None if prepared.alignment is None else prepared.alignment.model,
        "align": align,
        "color": prepared.color,
        "size": [int(w), int(h)],
        "slices": int(stack.frames.shape[0]),
        "notes": list(prepared.notes),
    }


def composite_block(
    stack,
    *,
    align: str = "auto",
    calibration=None,
    preset: str = "balanced",
    factor: float = HALO_FACTOR,
    levels_per_stop: int = 4,
    compare: bool = False,
    depth_options: dict | None = None,
    progress=None,
) -> BlockComposite:
    """All-in-focus from a focus-aperture block (a FocalStack with per-frame f-numbers).

    Depth and alignment come from the widest aperture's focal stack (shallowest depth of
    field: the sharpest depth cue); its transforms are applied to the other apertures'
    frames at the same focus. Needs focal length, pixel pitch, lens positions and f-numbers.
    """
    from focusd.pipeline.process import CompositeResult

    t0 = time.perf_counter()
    layout = _checked_layout(stack)
    f_mm, pitch = float(stack.camera.focal_length_mm), float(stack.camera.pixel_pitch_mm)
    prepared, frames_by_aperture = _prepared_widest(
        stack, layout, align=align, calibration=calibration, preset=preset,
        depth_options=depth_options, progress=progress)
    t_align = time.perf_counter() - t0

    t1 = time.perf_counter()
    apertures = np.array([optics.aperture_radius_mm(f_mm, n) for n in layout.f_numbers])
    u0 = np.log(prepared.object_sensor_mm)
    a_map = aperture_map(
        u0, apertures, pixel_pitch_mm=pitch, factor=factor, levels_per_stop=levels_per_stop
    )
    u = variable_envelope(u0, pitch / (factor * a_map))
    s_final = np.where(u != u0, np.exp(u), prepared.object_sensor_mm)
    t_halo = time.perf_counter() - t1

    t2 = time.perf_counter()
    gains = _exposure_gains(stack.info, layout, stack.f_numbers())
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(stack.frames.dtype, 1.0)
    rank = compositing.object_rank(prepared.slice_sensor_mm, prepared.object_sensor_mm)
    image = compose_block(
        frames_by_aperture,
        prepared.slice_sensor_mm,
        s_final,
        a_map,
        apertures,
        gains,
        object_rank_map=rank,
        color=prepared.color,
        scale=scale,
    )
    t_comp = time.perf_counter() - t2
    # (by the bracketing interpolation the block's own gather uses, as recompose redoes it)
    focal = (prepared.composite(mode="allfocus", halo_correction=True,
                                interpolation="interpolate") if compare else None)

    h, w = image.shape[:2]
    settings = _block_settings(stack, layout, prepared, gains, a_map, apertures, factor=factor,
                               preset=preset, align=align, shape=(h, w))
    timings = dict(prepared.timings)
    timings.update({"align_apertures": t_align, "halo": t_halo, "composite": t_comp})
    # the blur each pixel ends up with, Eq. 1 with its own aperture (pixels, signed)
    a_ach = a_map * (1.0 - s_final / prepared.object_sensor_mm) / pitch
    result = CompositeResult(
        image=image,
        depth_map=prepared.depth.depth,
        depth_units=prepared.depth.units,
        confidence=prepared.depth.confidence,
        preliminary_map=prepared.object_sensor_mm.copy(),
        final_map=s_final,
        requested_defocus=np.zeros((h, w)),
        alignment=prepared.alignment,
        timings=timings,
        settings=settings,
        reference_index=int(layout.index[0][prepared.reference_index]),
        units="dpt",
        depth=prepared.depth,
        achieved_defocus=a_ach,
    )
    f_map = f_mm / (2.0 * a_map)
    return BlockComposite(
        result, a_map, f_map, layout, gains, focal, prepared, apertures, frames_by_aperture
    )
