"""Freeform depth of field from user strokes (paper section 5.3).

Two phases, as in the paper's interface, so that a user interface only has to draw:

1. **Pilot.** The user strokes objects that must be sharp (``kind="pilot"`` strokes, or a
   mask). The range of their depths defines the pilot composite: slices focused outside the
   range are dropped and the rest make an all-in-focus image (Canon's A-DEP). In defocus terms
   every pixel is focused at its own depth clamped to the range, so the pilot's defocus map is
   ``C0* = A (1 - S_clip / S_hat)`` with ``S_clip = clip(S_hat, S(far), S(near))``.
2. **Area edits.** Focus strokes (sharpen) and defocus strokes (blur), each with a strength in
   0..1, make a sparse markup map ``D`` (``D < 0`` sharpen, ``D > 0`` blur, 0 unspecified).
   ``D`` is spread by a confidence-weighted edge-aware filter guided by the pilot image's
   colour and the depth map (normalised convolution with OpenCV's domain-transform filter,
   ``ximgproc.dtFilter``: ``D = F(w D) / F(w)``, marked pixels weighing ``marked_weight``,
   unmarked ones ``unmarked_weight``), then median filtered. Finally ``C*`` is pulled from
   ``C0*`` toward 0 (``D < 0``: ``C* = (1 + D) C0*``) or away from it (``D > 0``:
   ``C* = C0* + D (C_max - C0*)`` where ``C_max`` is the largest blur the stack holds for that
   pixel on the side of ``C0*``, or ``max_blur_px`` when given).

Strokes come as JSON-like dicts in the output's pixel coordinates (the reference slice's
geometry)::

    [{"kind": "focus" | "defocus" | "pilot", "points": [[x, y], ...], "radius_px": r,
      "strength": s}, ...]

Units: defocus maps in pixels of blur radius (signed, paper Eq. 1: positive is focused beyond
the object), for ``PreparedStack.composite(defocus_px=...)`` (``FreeformEdit.defocus_px``).
With the stack's full optics (focal length, f-number, pixel pitch, lens positions) depths are
dioptres and blur follows the thin lens; without them (a plain folder of images) depths are
slice ranks (sorted focus order) and the blur of each slice step is measured from the stack
(``PreparedStack.measure_blur_per_step``), so the same strokes work on any stack.

Typical interactive use (alignment and depth are cached in the PreparedStack)::

    prepared = PreparedStack(stack)
    edit = freeform_defocus(prepared, strokes)          # ~tens of ms at 1 Mpx
    result = prepared.composite(mode="freeform", defocus_px=edit.defocus_px)
    # later edits on the same pilot: skip phase 1 and the guide composite
    edit = freeform_defocus(prepared, more_strokes, pilot_range_dpt=edit.pilot_range_dpt,
                            pilot_image=edit.pilot_image)
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from focusd.pipeline.errors import StackError
from focusd.pipeline.io import loads_json

__all__ = [
    "HALO_MIN_CONFIDENCE",
    "MAX_POINTS",
    "MAX_POINTS_PER_STROKE",
    "MAX_STROKES",
    "STROKE_KINDS",
    "apply_markup",
    "composite_freeform",
    "freeform_defocus",
    "FreeformEdit",
    "load_strokes",
    "markup_to_rgb",
    "parse_strokes",
    "pilot_defocus_px",
    "pilot_range",
    "rasterize_strokes",
    "read_defocus_map",
    "spread_markup",
    "spread_on",
    "stack_extremes_px",
    "Stroke",
    "StrokeError",
]

STROKE_KINDS = ("focus", "defocus", "pilot")
#: Bounds on a stroke file (a web client must not make the server rasterise forever).
MAX_STROKES = 256
MAX_POINTS_PER_STROKE = 4096
MAX_POINTS = 65536
_KEYS = {"kind", "points", "radius_px", "strength"}
#: ``halo_min_confidence`` for freeform composites. The pipeline's default (0.5) hands pixels
#: of lower depth confidence the focus of their surroundings, which on a textured but
#: low-confidence object (small images) silently drops the blur the user asked for; 0.1 keeps
#: the request there and still frees truly textureless pixels.
HALO_MIN_CONFIDENCE = 0.1


class StrokeError(StackError):
    """A stroke list is malformed (names the stroke and the field)."""


@dataclass(frozen=True)
class Stroke:
    """One user stroke: ``points`` (n, 2) float64 ``(x, y)`` pixels in the output geometry,
    a brush ``radius_px`` and a ``strength`` in 0..1 (ignored for pilot strokes)."""

    kind: str
    points: np.ndarray
    radius_px: float
    strength: float = 1.0

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "points": [[float(x), float(y)] for x, y in self.points],
            "radius_px": float(self.radius_px),
            "strength": float(self.strength),
        }


def _number(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise StrokeError(f"{what} must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise StrokeError(f"{what} must be finite, got {value!r}")
    return v


def parse_strokes(data, *, shape: tuple[int, int], source: str = "strokes") -> list[Stroke]:
    """Validate a JSON-like stroke list against an output of ``shape`` (H, W).

    Raises :class:`StrokeError` naming the stroke index and field: unknown kind or key,
    points outside the image (``0 <= x <= W-1``, ``0 <= y <= H-1``), strength outside 0..1,
    radius not in (0, max(H, W)], more than :data:`MAX_STROKES` strokes,
    :data:`MAX_POINTS_PER_STROKE` points in one stroke or :data:`MAX_POINTS` in all.
    """
    h, w = int(shape[0]), int(shape[1])
    if isinstance(data, dict) and set(data) == {"strokes"}:
        data = data["strokes"]
    if not isinstance(data, (list, tuple)):
        raise StrokeError(f"{source}: expected a list of strokes, got {type(data).__name__}")
    if len(data) > MAX_STROKES:
        raise StrokeError(f"{source}: {len(data)} strokes; at most {MAX_STROKES} are accepted")
    strokes, total = [], 0
    for i, item in enumerate(data):
        where = f"{source}: stroke {i}"
        if not isinstance(item, dict):
            raise StrokeError(f"{where}: expected an object with kind, points, radius_px, strength")
        unknown = set(item) - _KEYS
        if unknown:
            raise StrokeError(
                f"{where}: unknown field(s) {', '.join(sorted(unknown))}; allowed: "
                f"{', '.join(sorted(_KEYS))}"
            )
        kind = item.get("kind")
        if kind not in STROKE_KINDS:
            raise StrokeError(
                f"{where}: kind {kind!r} is unknown; use one of {', '.join(STROKE_KINDS)}"
            )
        points = item.get("points")
        if not isinstance(points, (list, tuple)) or not points:
            raise StrokeError(f"{where}: points must be a non-empty list of [x, y]")
        if len(points) > MAX_POINTS_PER_STROKE:
            raise StrokeError(
                f"{where}: {len(points)} points; at most {MAX_POINTS_PER_STROKE} per stroke "
                f"(simplify the path)"
            )
        total += len(points)
        if total > MAX_POINTS:
            raise StrokeError(f"{source}: more than {MAX_POINTS} points in all strokes")
        xy = np.empty((len(points), 2), np.float64)
        for j, p in enumerate(points):
            if not isinstance(p, (list, tuple)) or len(p) != 2:
                raise StrokeError(f"{where}: point {j} must be [x, y], got {p!r}")
            x, y = _number(p[0], f"{where}: point {j} x"), _number(p[1], f"{where}: point {j} y")
            if not (0 <= x <= w - 1 and 0 <= y <= h - 1):
                raise StrokeError(
                    f"{where}: point {j} ({x:g}, {y:g}) is outside the {w}x{h} image "
                    f"(0 <= x <= {w - 1}, 0 <= y <= {h - 1})"
                )
            xy[j] = x, y
        if "radius_px" not in item:
            raise StrokeError(f"{where}: radius_px is missing (brush radius in pixels)")
        radius = _number(item["radius_px"], f"{where}: radius_px")
        if not 0 < radius <= max(h, w):
            raise StrokeError(f"{where}: radius_px must be in (0, {max(h, w)}], got {radius:g}")
        strength = _number(item.get("strength", 1.0), f"{where}: strength")
        if not 0 <= strength <= 1:
            raise StrokeError(f"{where}: strength must be in 0..1, got {strength:g}")
        strokes.append(Stroke(kind, xy, radius, strength))
    return strokes


def load_strokes(path: str | os.PathLike, *, shape: tuple[int, int]) -> list[Stroke]:
    """Read and validate a stroke JSON file (see :func:`parse_strokes`)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise StrokeError(f"{p}: cannot read the stroke file ({exc.strerror or exc})") from exc
    try:
        data = loads_json(text)
    except json.JSONDecodeError as exc:
        raise StrokeError(f"{p}: not valid JSON ({exc.msg} at line {exc.lineno})") from exc
    except ValueError as exc:
        raise StrokeError(f"{p}: not valid JSON ({exc})") from exc
    return parse_strokes(data, shape=shape, source=str(p))


def rasterize_strokes(
    strokes, shape: tuple[int, int], *, kinds=("focus", "defocus")
) -> tuple[np.ndarray, np.ndarray]:
    """Paint strokes of ``kinds`` in order (later strokes overwrite earlier ones).

    Returns ``values`` (H, W) float32 (``-strength`` for focus, ``+strength`` for defocus,
    1 for pilot strokes) and ``marked`` (H, W) bool.
    """
    h, w = int(shape[0]), int(shape[1])
    values = np.zeros((h, w), np.float32)
    marked = np.zeros((h, w), np.uint8)
    shift = 4  # sub-pixel coordinates for OpenCV drawing
    for s in strokes:
        if s.kind not in kinds:
            continue
        v = {"focus": -s.strength, "defocus": s.strength, "pilot": 1.0}[s.kind]
        one = np.zeros((h, w), np.uint8)
        pts = np.rint(s.points * (1 << shift)).astype(np.int32)
        r = max(int(round(s.radius_px * (1 << shift))), 1)
        for x, y in pts:
            cv2.circle(one, (int(x), int(y)), r, 1, thickness=-1, shift=shift)
        if len(pts) > 1:
            thick = max(int(round(2 * s.radius_px)), 1)
            cv2.polylines(one, [pts.reshape(-1, 1, 2)], False, 1, thickness=thick, shift=shift)
        sel = one.astype(bool)
        values[sel] = v
        marked[sel] = 1
    return values, marked.astype(bool)


# ---- phase 1: the pilot ------------------------------------------------------------------


def pilot_range(
    depth,
    mask,
    *,
    confidence=None,
    supported=None,
    keep_fraction: float = 0.25,
    clip_to=None,
    percentiles=(10.0, 90.0),
) -> tuple[float, float]:
    """Depth range ``(low, high)`` of the pixels under ``mask`` (H, W bool), in the units of
    ``depth`` (H, W) (dioptres, or slice ranks for a stack without optics).

    Robust percentiles of the depth inside the mask (a brush always catches a little of the
    neighbouring objects), over the masked pixels whose depth rests on detail of their own
    when ``supported`` (H, W bool, ``DepthResult.supported``) marks any (a textureless patch,
    or a rim whose focus window a textured neighbour won, has another surface's depth), and
    of those the ``keep_fraction`` most confident when a depth ``confidence`` map (H, W) is
    given; clipped to the stack's depth range when ``clip_to`` (its values, e.g. the lens
    positions) is given. Raises StackError for an empty mask.
    """
    d = np.asarray(depth, np.float64)
    m = np.asarray(mask, bool)
    if m.shape != d.shape:
        raise StackError(f"pilot mask shape {m.shape} does not match the depth map {d.shape}")
    if not m.any():
        raise StackError("the pilot mask/strokes cover no pixel")
    if supported is not None:
        own = np.asarray(supported, bool)
        if own.shape != d.shape:
            raise StackError(f"supported shape {own.shape} does not match the depth map {d.shape}")
        if (m & own).any():
            m = m & own
    vals = d[m]
    if confidence is not None:
        conf = np.asarray(confidence, np.float64)
        if conf.shape != d.shape:
            raise StackError(
                f"confidence shape {conf.shape} does not match the depth map {d.shape}"
            )
        if not 0 < keep_fraction <= 1:
            raise StackError(f"keep_fraction must be in (0, 1], got {keep_fraction}")
        c = conf[m]
        vals = vals[c >= np.percentile(c, 100.0 * (1.0 - keep_fraction))]
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        raise StackError("the pilot strokes cover no pixel with a finite depth")
    lo, hi = (float(v) for v in np.percentile(vals, percentiles))
    if clip_to is not None:
        ps = np.asarray(clip_to, np.float64)
        lo, hi = float(np.clip(lo, ps.min(), ps.max())), float(np.clip(hi, ps.min(), ps.max()))
    return lo, hi


#: Depth edges for the markup spread, in each unit system's depth unit: 0.1 dpt with optics;
#: without them this many slice steps (the 0.1 dpt is 1.2 steps of the simulated 32-slice
#: sweep).
RANK_DEPTH_SIGMA = 1.0
_SPREAD_SIGMA = {"dpt": 0.1, "slice_index": RANK_DEPTH_SIGMA}
_WITHOUT_OPTICS = "freeform depth of field without optics"


def pilot_defocus_px(prepared, pilot_range: tuple[float, float] | None) -> np.ndarray:
    """The pilot composite's defocus map ``C0*`` (H, W) float64, pixels of blur radius: every
    pixel focused at its own depth clamped to ``pilot_range`` (in the depth map's units, see
    :class:`FreeformEdit`; None: all-in-focus, zeros)."""
    h, w = prepared.shape[1:3]
    if pilot_range is None:
        return np.zeros((h, w))
    lo, hi = sorted(float(v) for v in pilot_range)
    units = prepared.focus_units
    units.check_blur(_WITHOUT_OPTICS)
    obj = np.asarray(units.object_focus(), np.float64)
    clipped = np.clip(obj, units.focus_of_depth(lo), units.focus_of_depth(hi))
    return units.defocus_px(clipped, obj)


# ---- phase 2: area edits ---------------------------------------------------------------


def spread_markup(
    values,
    marked,
    guide,
    depth=None,
    *,
    sigma_space_px: float | None = None,
    sigma_color: float = 0.5,
    depth_sigma: float = 0.1,
    marked_weight: float = 1.0,
    unmarked_weight: float = 1e-3,
    median_px: int = 5,
    guide_smooth_px: float = 10.0,
) -> np.ndarray:
    """Spread a sparse markup map over the objects it touches.

    Parameters
    ----------
    values : (H, W) float, the rasterised markup (0 where unmarked).
    marked : (H, W) bool.
    guide : (H, W, C) image whose colour edges stop the spread (any value scale: it is
        normalised by its maximum); ``depth`` (H, W) adds depth edges.
    sigma_space_px : spatial reach of the filter (default a quarter of the image diagonal).
    sigma_color : colour edge scale on the normalised guide (0..1).
    depth_sigma : depth edge scale in ``depth``'s unit (0.1: dioptres).
    marked_weight, unmarked_weight : confidence of marked and unmarked pixels (unmarked pixels
        vote for "unspecified", 0, so a stroke fades where its object ends).
    median_px : 3 or 5 (OpenCV's float median), or 1 for none.

    Returns
    -------
    (H, W) float32 markup ``D`` in [-1, 1].
    """
    v = np.asarray(values, np.float32)
    m = np.asarray(marked, bool)
    if v.ndim != 2 or m.shape != v.shape:
        raise StackError(f"values {v.shape} and marked {m.shape} must be the same (H, W) shape")
    if not (marked_weight > 0 and unmarked_weight >= 0):
        raise StackError("marked_weight must be > 0 and unmarked_weight >= 0")
    if median_px not in (1, 3, 5):
        raise StackError(f"median_px must be 1, 3 or 5, got {median_px}")
    if not m.any():
        return np.zeros_like(v)
    g = np.asarray(guide, np.float32)
    if g.ndim == 2:
        g = g[..., None]
    if g.shape[:2] != v.shape:
        raise StackError(f"guide shape {g.shape[:2]} does not match the markup {v.shape}")
    g = g[..., :3] / max(float(g.max()), 1e-6)
    channels = [g[..., i] for i in range(g.shape[2])]
    if depth is not None:
        d = np.nan_to_num(np.asarray(depth, np.float32))
        if d.shape != v.shape:
            raise StackError(f"depth shape {d.shape} does not match the markup {v.shape}")
        # one guide, one sigma: scale depth so depth_sigma counts like sigma_color
        channels.append(d * np.float32(sigma_color / depth_sigma))
    joint = np.ascontiguousarray(np.stack(channels[:4], axis=2))
    if guide_smooth_px > 0:
        # flatten texture (and depth noise) first, so only object edges stop the spread
        joint = cv2.ximgproc.dtFilter(joint, joint, float(guide_smooth_px), 2.0 * sigma_color)
    h, w = v.shape
    sigma_space = float(sigma_space_px) if sigma_space_px else 0.25 * math.hypot(h, w)
    weight = np.where(m, np.float32(marked_weight), np.float32(unmarked_weight))
    mode = cv2.ximgproc.DTF_RF  # recursive: long reach inside regions, stops hard at edges
    num = cv2.ximgproc.dtFilter(
        joint, np.ascontiguousarray(v * weight), sigma_space, sigma_color, mode=mode
    )
    den = cv2.ximgproc.dtFilter(
        joint, np.ascontiguousarray(weight), sigma_space, sigma_color, mode=mode
    )
    out = num / np.maximum(den, np.float32(1e-6))
    if median_px > 1:
        out = cv2.medianBlur(np.ascontiguousarray(out, np.float32), median_px)
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def spread_on(prepared, values, marked, guide, **options) -> np.ndarray:
    """:func:`spread_markup` with a PreparedStack's depth in its own units (dioptres, or slice
    ranks without optics) and the matching depth edge scale; ``options`` as there."""
    units = prepared.focus_units
    return spread_markup(values, marked, guide, units.depth_map(),
                         **{"depth_sigma": _SPREAD_SIGMA[units.name], **options})


def apply_markup(c0, markup, *, c_far_end, c_near_end, max_blur=None) -> np.ndarray:
    """``C*`` from the pilot's ``C0*`` and markup ``D`` (all (H, W), one length unit).

    ``D < 0`` pulls toward 0 (``D = -1``: sharp); ``D > 0`` pushes away from 0 toward the
    stack's extreme blur for that pixel on ``C0*``'s side (``c_far_end`` >= 0: focused at the
    farthest slice; ``c_near_end`` <= 0: at the nearest), the larger side where ``C0* = 0``.
    ``max_blur`` (same unit, > 0) replaces the stack's extreme as the blur at ``D = 1`` (it may
    exceed what the stack holds; see :mod:`focusd.pipeline.synthetic`)."""
    c0 = np.asarray(c0, np.float64)
    d = np.asarray(markup, np.float64)
    far, near = np.asarray(c_far_end, np.float64), np.asarray(c_near_end, np.float64)
    tiny = 1e-12
    side_far = np.where(np.abs(c0) > tiny, c0 > 0, far >= -near)
    if max_blur is None:
        target = np.where(side_far, far, near)
    else:
        target = np.where(side_far, float(max_blur), -float(max_blur))
        # never ask for less blur than the pilot already has
        target = np.where(np.abs(target) > np.abs(c0), target, c0)
    sharpen = (1.0 + np.minimum(d, 0.0)) * c0
    blur = c0 + np.maximum(d, 0.0) * (target - c0)
    return np.where(d < 0, sharpen, blur)


@dataclass
class FreeformEdit:
    """What :func:`freeform_defocus` made.

    Attributes
    ----------
    defocus_px : (H, W) float64 requested ``C*``, pixels of blur radius (signed, Eq. 1), for
        ``PreparedStack.composite(mode="freeform", defocus_px=...)``.
    markup : (H, W) float32 filtered markup ``D`` in [-1, 1].
    pilot_range_dpt : (low, high) of the pilot's sharp range in the depth map's units
        (dioptres; fractional slice ranks in sorted focus order without optics), or None (all
        in focus).
    pilot_defocus_px : (H, W) float64 ``C0*`` of the pilot, pixels.
    defocus_mm : (H, W) float64 ``C*`` in mm on the sensor, or None when the pixel pitch is
        unknown.
    markup_raw : (H, W) float32 the rasterised strokes before spreading.
    pilot_image : (H, W, C) float32 the guide image used (the pilot composite, unless given).
    timings : seconds per step.
    """

    defocus_px: np.ndarray
    markup: np.ndarray
    pilot_range_dpt: tuple[float, float] | None
    pilot_defocus_px: np.ndarray
    defocus_mm: np.ndarray | None
    markup_raw: np.ndarray
    pilot_image: np.ndarray | None = field(default=None, repr=False)
    timings: dict[str, float] = field(default_factory=dict)

    def __iter__(self):
        # ``c_star, markup, pilot_range = freeform_defocus(...)``
        return iter((self.defocus_px, self.markup, self.pilot_range_dpt))


def stack_extremes_px(prepared) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float64 blur radii in pixels (Eq. 1 signs) of every pixel focused at the
    farthest slice (>= 0) and at the nearest (<= 0): the most blur the stack holds."""
    units = prepared.focus_units
    units.check_blur(_WITHOUT_OPTICS)
    obj = np.asarray(units.object_focus(), np.float64)
    return units.defocus_px(units.far_focus, obj), units.defocus_px(units.near_focus, obj)


def freeform_defocus(
    prepared,
    strokes=(),
    *,
    pilot_mask=None,
    pilot_range_dpt: tuple[float, float] | None = None,
    pilot_image=None,
    max_blur_px: float | None = None,
    spread_options: dict | None = None,
) -> FreeformEdit:
    """Turn strokes into a freeform defocus map on a :class:`~focusd.pipeline.process.PreparedStack`.

    Parameters
    ----------
    prepared : PreparedStack, with optics (depths in dioptres) or without (slice ranks and
        the measured blur per slice step; needs 3 or more slices).
    strokes : list of :class:`Stroke` (or JSON-like dicts, validated with :func:`parse_strokes`).
    pilot_mask : (H, W) bool, optional
        Pixels whose depths must be sharp (instead of, or besides, pilot strokes).
    pilot_range_dpt : (low, high), optional
        The pilot range itself, in the depth map's units (skips phase 1's measurement; e.g.
        from an earlier call). Without pilot strokes, mask or range the pilot is all-in-focus.
    pilot_image : (H, W, C), optional
        The pilot composite the user looks at (guide for the spread). Default: composited
        here without halo correction (fast).
    max_blur_px : float, optional
        Blur radius at defocus strength 1 (default: the most the stack holds per pixel).
    spread_options : dict, optional
        Keyword arguments for :func:`spread_markup`.
    """
    units = prepared.focus_units
    units.check_blur(_WITHOUT_OPTICS)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    h, w = prepared.shape[1:3]
    strokes = list(strokes)
    if strokes and not all(isinstance(s, Stroke) for s in strokes):
        strokes = parse_strokes(
            [s.to_json() if isinstance(s, Stroke) else s for s in strokes], shape=(h, w)
        )
    for s in strokes:
        if (s.points[:, 0] > w - 1).any() or (s.points[:, 1] > h - 1).any():
            raise StrokeError(f"a {s.kind} stroke has points outside the {w}x{h} output")
    if max_blur_px is not None and not (math.isfinite(max_blur_px) and max_blur_px > 0):
        raise StackError(f"max_blur_px must be > 0 pixels, got {max_blur_px!r}")
    depth = units.depth_map()

    # phase 1: the pilot range, the union of each pilot stroke's (and the mask's) depth range
    pilot_masks = [
        rasterize_strokes([s], (h, w), kinds=("pilot",))[1] for s in strokes if s.kind == "pilot"
    ]
    if pilot_mask is not None:
        pm = np.asarray(pilot_mask, bool)
        if pm.shape != (h, w):
            raise StackError(f"pilot_mask shape {pm.shape} does not match the output {(h, w)}")
        pilot_masks.append(pm)
    if pilot_range_dpt is None and pilot_masks:
        ranges = [
            pilot_range(
                depth, m, confidence=prepared.depth.confidence,
                supported=prepared.depth.supported, clip_to=units.depth_range,
            )
            for m in pilot_masks
        ]
        pilot_range_dpt = (min(r[0] for r in ranges), max(r[1] for r in ranges))
    if pilot_range_dpt is not None:
        lo, hi = sorted(float(v) for v in pilot_range_dpt)
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise StackError(f"pilot_range_dpt must be finite, got {pilot_range_dpt!r}")
        pilot_range_dpt = (lo, hi)
    c0_px = pilot_defocus_px(prepared, pilot_range_dpt)
    timings["pilot"] = time.perf_counter() - t0

    # phase 2: markup, spread, C*
    t1 = time.perf_counter()
    raw, marked = rasterize_strokes(strokes, (h, w))
    if marked.any():
        if pilot_image is None:
            pilot_image = prepared.composite(
                mode="freeform", defocus_px=c0_px, halo_correction=False
            ).image
        markup = spread_on(prepared, raw, marked, pilot_image, **(spread_options or {}))
    else:
        markup = np.zeros((h, w), np.float32)
    timings["spread"] = time.perf_counter() - t1
    far_end, near_end = stack_extremes_px(prepared)
    c_px = apply_markup(c0_px, markup, c_far_end=far_end, c_near_end=near_end,
                        max_blur=max_blur_px)
    timings["total"] = time.perf_counter() - t0
    pitch = prepared.pixel_pitch_mm
    return FreeformEdit(
        defocus_px=c_px,
        markup=markup,
        pilot_range_dpt=pilot_range_dpt,
        pilot_defocus_px=c0_px,
        defocus_mm=None if pitch is None else c_px * pitch,
        markup_raw=raw,
        pilot_image=pilot_image,
        timings=timings,
    )


def composite_freeform(prepared, strokes=(), **kwargs):
    """:func:`freeform_defocus` then the halo-free composite; returns (CompositeResult,
    FreeformEdit). ``kwargs`` split: those of :func:`freeform_defocus` go there, the rest
    to ``PreparedStack.composite``. The result's settings record the strokes' summary."""
    own = {"pilot_mask", "pilot_range_dpt", "pilot_image", "max_blur_px", "spread_options"}
    kwargs.setdefault("halo_min_confidence", HALO_MIN_CONFIDENCE)
    edit = freeform_defocus(prepared, strokes, **{k: v for k, v in kwargs.items() if k in own})
    result = prepared.composite(
        mode="freeform",
        defocus_px=edit.defocus_px,
        **{k: v for k, v in kwargs.items() if k not in own},
    )
    result.settings["freeform"] = {
        "pilot_range_dpt": None if edit.pilot_range_dpt is None else list(edit.pilot_range_dpt),
        "strokes": len(list(strokes)),
        "max_blur_px": kwargs.get("max_blur_px"),
    }
    return result, edit


def read_defocus_map(path: str | os.PathLike, *, shape: tuple[int, int]) -> np.ndarray:
    """Read a user defocus map ``C*`` (float32 .exr/.tif, pixels of blur radius, signed as in
    Eq. 1, first channel) in the output geometry ``shape`` (H, W). Returns float64 (H, W)."""
    from focusd.pipeline.io import read_image

    img, _ = read_image(path)
    if img.dtype != np.float32:
        raise StackError(
            f"{path}: defocus map is {img.dtype}; write it as float32 (.exr or float .tif) "
            f"in pixels of blur radius"
        )
    if img.shape[:2] != tuple(shape):
        raise StackError(
            f"{path}: defocus map is {img.shape[1]}x{img.shape[0]}, the output is "
            f"{shape[1]}x{shape[0]} (the nearest-focused slice's geometry)"
        )
    c = img[..., 0].astype(np.float64)
    if not np.all(np.isfinite(c)):
        raise StackError(f"{path}: defocus map has NaN or infinite values")
    return c


_BLUE = np.array([40.0, 110.0, 255.0])
_ORANGE = np.array([255.0, 128.0, 0.0])


def markup_to_rgb(markup, *, max_abs: float = 1.0) -> np.ndarray:
    """Colour a markup map like the paper's Figure 13(c): orange = blur, blue = sharpen,
    white = unspecified, saturation proportional to ``|D|``. (H, W, 3) uint8 RGB."""
    d = np.asarray(markup, np.float64)
    if d.ndim != 2:
        raise StackError(f"markup must be an (H, W) map, got shape {d.shape}")
    sat = np.clip(np.abs(d) / max(float(max_abs), 1e-12), 0.0, 1.0)[..., None]
    hue = np.where((d < 0)[..., None], _BLUE, _ORANGE)
    rgb = 255.0 * (1.0 - sat) + hue * sat
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
