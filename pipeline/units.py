"""The unit system a prepared stack composites in, chosen once per stack.

Every map of a composite is a *focus coordinate* per pixel: where along the sweep that pixel
is focused. Two systems:

* :class:`PhysicalUnits` (the stack's full optics: focal length, f-number, pixel pitch and
  lens positions): focus coordinates are thin-lens sensor distances ``S`` in mm, depths are
  dioptres, blur follows Eq. 1 (``C = A (1 - S / S_hat)``), and the halo bound (Eq. 4) is a
  slope bound on ``ln S`` from the aperture.
* :class:`IndexUnits` (anything less, e.g. a plain folder of images): focus coordinates and
  depths are fractional slice ranks in sorted focus order, and blur grows by the amount per
  slice step measured on the stack (:func:`focusd.pipeline.halo.estimate_blur_per_step`).

Both have one interface, so the compositing code never asks which one it has; freeform
editing (:mod:`focusd.pipeline.freeform`) and synthetic blur (:mod:`focusd.pipeline.synthetic`)
use it too. :class:`FocusOrder` is how the slices sort by focus, for both.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from focusd.pipeline import defocus, envelope, halo, optics
from focusd.pipeline.errors import MissingOpticsError, StackError
from focusd.pipeline.maps import sensor_map_mm
from focusd.pipeline.request import check_reduced_request

__all__ = ["OPTICS", "FocusOrder", "IndexUnits", "PhysicalUnits", "optics_blur_step_px",
           "require_optics"]

#: The stack's optics, as the pipeline's parameters name them.
OPTICS = ("focal_length_mm", "f_number", "pixel_pitch_mm", "lens_positions_dpt")


def require_optics(what: str, optics: Mapping[str, Any], names, *,
                   mentions: tuple[str, ...] = ()) -> None:
    """MissingOpticsError unless the optics ``names`` (keys of ``optics``, the stack's values
    or None) are known; ``what`` needs them (``mentions``: parameters ``what`` names, for the
    error's ``parameters``)."""
    missing = [n for n in names if optics[n] is None]
    if missing:
        raise MissingOpticsError(
            f"{what} needs optics the stack does not carry; supply {', '.join(missing)}",
            parameter=(*missing, *mentions),
        )


def optics_blur_step_px(slice_sensor_mm, aperture_mm: float, pixel_pitch_mm: float
                        ) -> float | None:
    """Median change of the blur radius (pixels) from one slice to the next, from the optics:
    ``A |S_j+1 - S_j| / S / pitch`` for the slices' sensor distances ``S`` (mm, any order),
    aperture radius ``A`` (mm) and pixel pitch (mm); None for one slice."""
    s = np.sort(np.asarray(slice_sensor_mm, np.float64).reshape(-1))
    if s.size < 2:
        return None
    steps = aperture_mm * np.diff(s) / (0.5 * (s[1:] + s[:-1])) / pixel_pitch_mm
    return float(np.median(steps))


@dataclass(frozen=True, eq=False)
class FocusOrder:
    """How a stack's slices sort by focus.

    Attributes
    ----------
    order : (Z,) int
        Stack indices in sorted focus order (ascending lens position; the stack's own order
        without lens positions).
    rank : (Z,) float64
        Each slice's place in that order (``rank[order] = 0..Z-1``).
    nearest_is_high : bool
        Whether the highest rank is focused nearest (always, with lens positions).
    """

    order: np.ndarray
    rank: np.ndarray
    nearest_is_high: bool

    @classmethod
    def of(cls, lens_positions_dpt, z: int, nearest_is_high: bool = True) -> FocusOrder:
        """The order of ``lens_positions_dpt`` (Z,), or of the stack as it is (None)."""
        if lens_positions_dpt is not None:
            order = np.argsort(lens_positions_dpt, kind="stable")
        else:
            order = np.arange(z)
        rank = np.empty(z, np.float64)
        rank[order] = np.arange(z, dtype=np.float64)
        return cls(order, rank, bool(nearest_is_high))

    @property
    def farther_step(self) -> float:
        """The sign of a step towards farther focus in sorted slice rank."""
        return -1.0 if self.nearest_is_high else 1.0

    def rank_of(self, focus_index) -> float:
        """A slice number of the stack's own order (fractional between neighbours of a
        monotonic sweep) as a fractional rank in sorted focus order."""
        z = len(self.rank)
        try:
            i = float(focus_index)
        except (TypeError, ValueError):
            raise StackError(f"focus_index must be a number, got {focus_index!r}",
                             parameter="focus_index") from None
        if not (math.isfinite(i) and 0.0 <= i <= z - 1):
            raise StackError(
                f"focus_index must be a slice number in 0..{z - 1} (the stack's own order, "
                f"0 = first frame), got {focus_index!r}",
                parameter="focus_index",
            )
        steps = np.diff(self.rank)
        monotonic = bool(np.all(steps > 0) or np.all(steps < 0))
        if not monotonic and i != round(i):
            raise StackError(
                f"focus_index {i:g}: this stack's slices are not in focus order, so only whole "
                "slice numbers name a focus",
                parameter="focus_index",
            )
        return float(np.interp(i, np.arange(z), self.rank)) if monotonic else float(
            self.rank[int(round(i))])

    def stack_index(self, rank: float) -> float:
        """The inverse of :meth:`rank_of`: a sorted rank as a slice number."""
        steps = np.diff(self.order)
        if np.all(steps > 0):  # the stack is in focus order (or has one slice)
            return float(rank)
        if np.all(steps < 0):
            return float(len(self.order) - 1 - rank)
        return float(self.order[int(round(rank))])


class PhysicalUnits:
    """Focus coordinates in mm of sensor distance, depths in dioptres (full optics).

    Parameters
    ----------
    focal_length_mm, f_number, pixel_pitch_mm : float
    lens_positions_dpt : (Z,) float64, stack order
    depth : DepthResult (or UpsampledDepth) at the frames' resolution
    map_depth : DepthResult at map resolution (what depth from focus measured)
    notes : list of str the stack's notes, appended to when a request is clamped

    Attributes
    ----------
    name : "dpt"
    log : True: maps are upsampled (and bounded) as ``ln S``
    slice_focus : (Z,) float64 sensor distance of each slice (mm, stack order)
    map_object : (h, w) float64 each pixel's own focus ``S_hat`` at map resolution (Eq. 3's
        input)
    freeform_unit : "mm": the unit :meth:`freeform` takes
    """

    name = "dpt"
    log = True
    freeform_unit = "mm"

    def __init__(self, *, focal_length_mm: float, f_number: float, pixel_pitch_mm: float,
                 lens_positions_dpt: np.ndarray, depth, map_depth, notes: list[str]):
        self.focal_length_mm, self.f_number = focal_length_mm, f_number
        self.pixel_pitch_mm = pixel_pitch_mm
        self.lens_positions_dpt = lens_positions_dpt
        self.aperture_mm = optics.aperture_radius_mm(focal_length_mm, f_number)
        self.depth, self.map_depth, self.notes = depth, map_depth, notes
        self.slice_focus = np.asarray(
            optics.sensor_distance_mm(lens_positions_dpt, focal_length_mm), np.float64)
        self.map_object = sensor_map_mm(map_depth.depth_dpt, focal_length_mm)
        self._object_full = None
        self._depth64 = None  # float64 map-resolution depth for Eqs. 2-3

    # -- maps ------------------------------------------------------------------------------
    def object_focus(self) -> np.ndarray:
        """(H, W) float64 ``S_hat`` of every pixel at the frames' resolution (computed on
        first use when depth ran at a lower one)."""
        if self.map_depth is self.depth:
            return self.map_object
        if self._object_full is None:
            self._object_full = sensor_map_mm(self.depth.depth_dpt, self.focal_length_mm)
        return self._object_full

    def depth_map(self) -> np.ndarray:
        """(H, W) float32 depth in this system's depth unit (dioptres)."""
        return self.depth.depth_dpt

    @property
    def depth_range(self) -> tuple[float, float]:
        """(farthest, nearest) depth of the sweep, dioptres."""
        ps = np.asarray(self.lens_positions_dpt, np.float64)
        return float(ps.min()), float(ps.max())

    def focus_of_depth(self, depth):
        """The focus coordinate (sensor distance, mm) that focuses at ``depth`` (dpt)."""
        return optics.sensor_distance_mm(depth, self.focal_length_mm)

    @property
    def far_focus(self) -> float:
        """Focus coordinate of the slice focused farthest."""
        return float(self.slice_focus.min())

    @property
    def near_focus(self) -> float:
        """Focus coordinate of the slice focused nearest."""
        return float(self.slice_focus.max())

    @property
    def nearer_sign(self) -> float:
        """+1: focus coordinates grow towards near focus."""
        return 1.0

    # -- blur ------------------------------------------------------------------------------
    def defocus_px(self, focus, object_focus) -> np.ndarray:
        """Eq. 1's signed blur radius in pixels of objects at ``object_focus`` (S_hat) seen
        focused at ``focus`` (S~): ``A (1 - S~ / S_hat) / pitch`` (positive: focused
        beyond the object)."""
        return self.aperture_mm * (1.0 - focus / object_focus) / self.pixel_pitch_mm

    def blur_step_px(self) -> float | None:
        """Median change of the blur radius (pixels) from one slice to the next, from the
        optics: ``A |S_j+1 - S_j| / S / pitch``; None for one slice."""
        return optics_blur_step_px(self.slice_focus, self.aperture_mm, self.pixel_pitch_mm)

    def check_blur(self, what: str) -> None:
        """Blur is known from the optics: nothing to check."""

    def check_aperture(self, f_number_virtual) -> None:
        """A virtual f-number (Eq. 2) works with the optics: nothing to check."""

    def achieved_px(self, effective) -> np.ndarray:
        """(H, W) blur radius (pixels, signed) a composite focused at ``effective`` (sensor
        distances of the blended slices, mm) gives each pixel."""
        c = defocus.achieved_defocus_mm(
            self.depth.depth_dpt,
            effective,
            focal_length_mm=self.focal_length_mm,
            f_number=self.f_number,
        )
        return c / self.pixel_pitch_mm

    # -- requests (Eqs. 1-3, section 5.1), at map resolution ------------------------------
    def all_in_focus(self) -> tuple[np.ndarray, np.ndarray]:
        """(preliminary map ``S0 = S_hat``, requested ``C* = 0`` px)."""
        # a read-only view, not a copy (an image-sized float64 map saved); np.zeros maps
        # untouched zero pages, so C* = 0 costs no memory until written
        prelim = self.map_object.view()
        prelim.flags.writeable = False
        return prelim, np.zeros(self.map_object.shape)

    def freeform(self, c_star_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(preliminary map, requested px) for a defocus map ``C*`` in mm on the sensor:
        Eq. 3, ``S0 = S_hat (1 - C*/A)``, without raising where C* is beyond reach."""
        a = self.aperture_mm
        s0 = self.map_object * (1.0 - c_star_mm / a)
        return self.reachable(s0), c_star_mm / self.pixel_pitch_mm

    def reduced(self, focus_dpt: float, focus_rank: float, f_number_virtual, k):
        """(preliminary map, requested px) of a virtual camera focused at ``focus_dpt``:
        Eq. 2 then Eq. 3 with ``f_number_virtual``, or the flip form with ``k``."""
        f, s_hat = self.focal_length_mm, self.map_object
        focus = float(focus_dpt)
        if (f_number_virtual is None) == (k is None):
            raise StackError("reduced mode needs exactly one of f_number_virtual or k",
                             parameter=("f_number_virtual", "k"))
        check_reduced_request(f_number_virtual=f_number_virtual, k=k)
        a = self.aperture_mm
        if f_number_virtual is not None:
            if self._depth64 is None:
                self._depth64 = self.map_depth.depth_dpt.astype(np.float64)
            n_star = float(f_number_virtual)
            # Eq. 2, C* = A* S* (P_hat - P*) / 1000, then Eq. 3, S0 = S_hat (1 - C*/A), in
            # place (these maps are image-sized float64; fewer temporaries is most of the cost)
            c_star = self._depth64 - focus
            a_star = 0.0 if math.isinf(n_star) else f / (2.0 * n_star)
            c_star *= a_star * optics.sensor_distance_mm(focus, f) / 1000.0
            s0 = c_star * (-1.0 / a)
            s0 += 1.0
            s0 *= s_hat
        else:
            k = float(k)
            s_focus = optics.sensor_distance_mm(focus, f)
            s0 = s_focus + k * (s_focus - s_hat)  # section 5.1 flip form
            c_star = a * (1.0 - s0 / s_hat)
        return self.reachable(s0), c_star / self.pixel_pitch_mm

    def reachable(self, s0: np.ndarray) -> np.ndarray:
        """Sensor distances below the farthest slice's are composited from that slice anyway;
        clamp them there, so a blur request beyond the stack's reach (large k, N* far below
        N, which Eq. 3 and the flip form turn into S0 <= 0) still gives the most blur the
        stack has instead of an error. The halo envelope of the clamped map is the same (or
        closer to the request), since the clamp is a constant and so Lipschitz."""
        floor = float(self.slice_focus.min())
        below = s0 < floor
        if below.any():
            note = "requested blur beyond the stack's reach: those pixels use the farthest slice"
            if np.any(s0 <= 0) and note not in self.notes:
                self.notes.append(note)
            s0 = np.maximum(s0, floor)
        return s0

    def is_flipped(self, f_number_virtual, k) -> bool:
        """Whether a reduced request's map decreases with the object's nearness."""
        if k is not None:
            return float(k) > 0
        return float(f_number_virtual) < self.f_number

    # -- halo correction -------------------------------------------------------------------
    def halo_slope(self, factor: float, order: str) -> tuple[float, str]:
        """(slope per frame pixel of the halo bound on ``ln S`` (Eq. 4), envelope order)."""
        slope = halo.halo_slope_limit(
            aperture_radius_mm=self.aperture_mm, pixel_pitch_mm=self.pixel_pitch_mm,
            factor=factor,
        )
        return slope, order

    def envelope(self, prelim, slope: float, order: str, metric: str, trusted):
        """(halo-free map, focus floor) of ``prelim`` in sensor distances: the envelope of
        ``ln S0`` (see :func:`focusd.pipeline.envelope.log_envelope`)."""
        floor: dict = {}
        if metric in ("chessboard", "octagonal"):
            final = envelope.log_envelope(prelim, slope, order, metric, trusted, floor)
        else:
            u0 = np.log(prelim)
            u = envelope.trusted_envelope(
                u0, trusted, order, lambda v, o: envelope.lattice_envelope(v, slope, o, metric),
                floor)
            final = np.where(u != u0, np.exp(u), prelim)
            floor["floor"] = np.exp(floor["floor"])
        return final, floor["floor"]

    def to_envelope(self, m) -> np.ndarray:
        """A map in the units the halo bound is a slope bound in: ``ln S``."""
        return np.log(np.asarray(m, np.float64))

    def from_envelope(self, u, u0, m) -> np.ndarray:
        """Back from :meth:`to_envelope`: ``exp(u)`` where ``u`` moved from ``u0 =
        to_envelope(m)``, ``m`` itself elsewhere (exactly)."""
        return np.where(u != u0, np.exp(u), m)

    def selection_bounds(self, lowest, nearest, blur_px: float):
        """(lower, upper) focus coordinates within ``blur_px`` of blur beyond ``lowest`` and
        ``nearest``: the blur of an object focused at S~ seen in slice j is
        ``A |S_j - S~| / S~`` (Eq. 1)."""
        reach = blur_px * self.pixel_pitch_mm / self.aperture_mm
        return lowest * (1.0 - reach), nearest * (1.0 + reach)


class IndexUnits:
    """Focus coordinates and depths in fractional slice ranks (sorted focus order), blur from
    the blur growth per slice measured on the stack: any stack, no optics needed.

    Parameters
    ----------
    focus_order : FocusOrder
    depth : DepthResult (or UpsampledDepth) at the frames' resolution
    map_depth : DepthResult at map resolution
    blur_per_step : callable() -> float
        The measured blur growth (px per slice step); raises StackError when it cannot be
        measured (called only when a blur is needed, and at most once by the stack).
    optics : mapping of :data:`OPTICS` names to the stack's values (None where unknown)
    notes : list of str the stack's notes, appended to when halo correction is skipped

    Attributes
    ----------
    name : "slice_index"
    log : False
    slice_focus : (Z,) float64 each slice's rank (stack order)
    map_object : (h, w) float32 each pixel's own rank at map resolution (``sorted_index``)
    freeform_unit : "px": the unit :meth:`freeform` takes
    """

    name = "slice_index"
    log = False
    freeform_unit = "px"

    def __init__(self, *, focus_order: FocusOrder, depth, map_depth,
                 blur_per_step: Callable[[], float], optics: Mapping[str, Any],
                 notes: list[str]):
        self.focus_order, self.depth, self.map_depth = focus_order, depth, map_depth
        self._measure, self.optics, self.notes = blur_per_step, dict(optics), notes
        self.slice_focus = focus_order.rank
        self.map_object = map_depth.sorted_index
        self._obj64 = None

    def _object64(self) -> np.ndarray:
        if self._obj64 is None:
            self._obj64 = self.map_depth.sorted_index.astype(np.float64)
        return self._obj64

    # -- maps ------------------------------------------------------------------------------
    def object_focus(self) -> np.ndarray:
        """(H, W) each pixel's own rank at the frames' resolution."""
        return self.depth.sorted_index

    def depth_map(self) -> np.ndarray:
        """(H, W) float32 depth in this system's depth unit (sorted slice rank)."""
        return self.depth.sorted_index

    @property
    def depth_range(self) -> tuple[float, float]:
        """(lowest, highest) rank."""
        return 0.0, float(len(self.slice_focus) - 1)

    def focus_of_depth(self, depth):
        """Focus coordinates are depths here."""
        return depth

    @property
    def far_focus(self) -> float:
        """Focus coordinate (rank) of the slice focused farthest."""
        return 0.0 if self.focus_order.nearest_is_high else len(self.slice_focus) - 1.0

    @property
    def near_focus(self) -> float:
        """Focus coordinate (rank) of the slice focused nearest."""
        return len(self.slice_focus) - 1.0 if self.focus_order.nearest_is_high else 0.0

    @property
    def nearer_sign(self) -> float:
        """+1 when ranks grow towards near focus, else -1."""
        return 1.0 if self.focus_order.nearest_is_high else -1.0

    # -- blur ------------------------------------------------------------------------------
    def blur_or_nan(self) -> float:
        """The measured blur growth per slice step (px), NaN when not measurable."""
        if len(self.slice_focus) < 3:
            return float("nan")
        try:
            return self._measure()
        except StackError:
            return float("nan")

    def defocus_px(self, focus, object_focus) -> np.ndarray:
        """Eq. 1's signed blur radius in pixels (positive: focused beyond the object) of
        objects at rank ``object_focus`` seen focused at rank ``focus``, from the measured
        blur growth per slice (NaN when it is not measurable)."""
        steps = np.asarray(focus, np.float64) - np.asarray(object_focus, np.float64)
        return (self.focus_order.farther_step * self.blur_or_nan()) * steps

    def blur_step_px(self) -> float | None:
        """The measured blur growth per slice step (px); None for one slice or when it is
        not measurable."""
        if len(self.slice_focus) < 2:
            return None
        b = self.blur_or_nan()
        return b if math.isfinite(b) and b > 0 else None

    def check_blur(self, what: str) -> float:
        """The measured blur growth (px per slice step) ``what`` needs, or a
        MissingOpticsError saying why it is not known."""
        z = len(self.slice_focus)
        if z < 3:
            raise MissingOpticsError(
                f"{what} needs the blur growth per slice, which {z} slices cannot "
                f"show (3 or more); or supply the optics: {', '.join(OPTICS)}",
                parameter=OPTICS,
            )
        b = self._measure()
        if not (math.isfinite(b) and b > 0):
            raise MissingOpticsError(
                f"{what} needs the blur growth per slice, and these slices differ too little in "
                f"blur to measure it ({b:.2g} px per step); supply the optics: "
                f"{', '.join(OPTICS)}",
                parameter=OPTICS,
            )
        return b

    def check_aperture(self, f_number_virtual) -> None:
        """A virtual f-number (Eq. 2) needs the optics: MissingOpticsError when one is
        asked for."""
        if f_number_virtual is not None:
            require_optics("mode='reduced' with f_number_virtual", self.optics, OPTICS,
                           mentions=("f_number_virtual",))

    def achieved_px(self, effective) -> np.ndarray:
        """(H, W) blur radius (pixels, signed) a composite focused at ``effective`` (ranks)
        gives each pixel."""
        return self.defocus_px(effective, self.depth.sorted_index)

    # -- requests, at map resolution -------------------------------------------------------
    def all_in_focus(self) -> tuple[np.ndarray, np.ndarray]:
        """(preliminary map = each pixel's own rank, requested ``C* = 0`` px)."""
        obj = self._object64()
        return obj.copy(), np.zeros_like(obj)

    def freeform(self, c_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(preliminary map, requested px) for a defocus map in pixels: Eq. 1 in slice steps,
        a positive C* is a focus beyond the object by C* / (blur per step) slices."""
        b = self.check_blur("freeform depth of field without optics")
        return self._object64() + self.focus_order.farther_step * (c_px / b), c_px

    def reduced(self, focus_dpt, focus_rank: float, f_number_virtual, k):
        """(preliminary map, requested px) of the flip form focused at rank ``focus_rank``
        (``f_number_virtual`` needs the optics)."""
        if k is None:
            raise StackError("reduced mode needs f_number_virtual or k",
                             parameter=("f_number_virtual", "k"))
        obj = self._object64()
        t = defocus.flip_index_map(obj, focus_index=focus_rank, k=k)
        return t, self.defocus_px(t, obj)

    def is_flipped(self, f_number_virtual, k) -> bool:
        """Whether a reduced request's map decreases with the object's nearness."""
        if k is not None:
            return float(k) > 0
        return False

    # -- halo correction -------------------------------------------------------------------
    def halo_slope(self, factor: float, order: str) -> tuple[float | None, str]:
        """(slope per frame pixel of the halo bound on the rank, envelope order), from the
        measured blur growth; (None, order) with a note when it cannot be measured."""
        if len(self.slice_focus) < 3:
            self.notes.append("halo correction skipped: too few slices to measure blur growth")
            return None, order
        try:
            b = self._measure()
        except StackError as exc:
            self.notes.append(f"halo correction skipped: {exc}")
            return None, order
        slope = halo.index_slope_limit(blur_per_step_px=max(b, 1e-3), factor=factor)
        if not self.focus_order.nearest_is_high:
            order = "background" if order == "foreground" else "foreground"
        return slope, order

    def envelope(self, prelim, slope: float, order: str, metric: str, trusted):
        """(halo-free map, focus floor) of ``prelim`` in ranks."""
        floor: dict = {}
        final = envelope.trusted_envelope(
            prelim, trusted, order, lambda v, o: envelope.lattice_envelope(v, slope, o, metric),
            floor)
        return final, floor["floor"]

    def to_envelope(self, m) -> np.ndarray:
        """Ranks are bounded as they are."""
        return np.asarray(m, np.float64)

    def from_envelope(self, u, u0, m) -> np.ndarray:
        """The envelope's ranks as they are."""
        return u

    def selection_bounds(self, lowest, nearest, blur_px: float):
        """(lower, upper) ranks within ``blur_px`` of blur beyond ``lowest`` and ``nearest``,
        at the measured blur growth per slice."""
        reach = blur_px / self.blur_step_px()
        return lowest - reach, nearest + reach
