"""What a composite is asked for: a depth of field and how halos are corrected.

:class:`DepthOfField` is the request (paper sections 3-5): all in focus (``C* = 0``); a
reduced depth of field, a virtual camera focused at a distance or on a slice with a virtual
f-number (Eq. 2) or the flip factor ``k`` (section 5.1); or a freeform defocus map.
:class:`HaloOptions` says how the halo-free map is made (Eq. 4, Algorithm 1). Both are plain
values: checking them against a stack (its optics, its slices) happens when compositing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from focusd.pipeline.errors import StackError
from focusd.pipeline.halo import HALO_FACTOR

__all__ = [
    "ALL_IN_FOCUS",
    "F_NUMBER_VIRTUAL_RANGE",
    "K_RANGE",
    "MODES",
    "DepthOfField",
    "HaloOptions",
    "check_reduced_request",
]

MODES = ("allfocus", "reduced", "freeform")
#: Virtual f-numbers a reduced depth of field accepts (``inf``, all in focus, too): the widest
#: is far beyond any lens (f/0.05), the narrowest beyond any pinhole (f/10000).
F_NUMBER_VIRTUAL_RANGE = (0.05, 10000.0)
#: Flip factors (section 5.1) accepted: k > 0 reduces the depth of field (N* = N / (1 + k)
#: in the paper's small-blur limit), 0 is the lens's own, -1 < k < 0 extends it part of the
#: way; k = -1 is all-in-focus (ask for that mode) and below it the map would overshoot.
K_RANGE = (-1.0, 100.0)


def check_reduced_request(*, f_number_virtual: float | None = None,
                          k: float | None = None) -> None:
    """Raise StackError naming the parameter when ``f_number_virtual`` or ``k`` lies outside
    :data:`F_NUMBER_VIRTUAL_RANGE` / :data:`K_RANGE` (k: ``-1 < k <= 100``). One check for
    the pipeline, the command line, the configuration and the web API."""
    if f_number_virtual is not None:
        n = float(f_number_virtual)
        lo, hi = F_NUMBER_VIRTUAL_RANGE
        if not (n == math.inf or lo <= n <= hi):
            raise StackError(f"f_number_virtual must be in {lo:g}..{hi:g} (or inf for all in "
                             f"focus), got {f_number_virtual!r}", parameter="f_number_virtual")
    if k is not None:
        value = float(k)
        lo, hi = K_RANGE
        if not (math.isfinite(value) and lo < value <= hi):
            raise StackError(f"k (flip factor) must be in ({lo:g}, {hi:g}]: above 0 reduces the "
                             f"depth of field (1 is the paper's flip), -1 would be all in focus; "
                             f"got {k!r}", parameter="k")


@dataclass(frozen=True, eq=False)
class DepthOfField:
    """A depth-of-field request.

    Build one with :meth:`all_in_focus`, :meth:`reduced` or :meth:`freeform` (or give
    ``mode`` and its fields).

    Attributes
    ----------
    mode : "allfocus" | "reduced" | "freeform"
    focus_dpt, focus_index : float, optional
        Reduced mode's focus, one of the two: a distance in dioptres (needs lens positions),
        or the (fractional) number of the slice in which the focused object is sharpest, in
        the stack's own order (0 = first frame; any stack, also a plain folder of images).
    f_number_virtual, k : float, optional
        Reduced mode's aperture, one of the two: the virtual camera's f-number (Eq. 2; needs
        the stack's optics) or the flip factor (section 5.1; ``k > 0`` reduces the depth of
        field, 1 is the paper's flip).
    defocus_px, defocus_mm : (H, W) float array, optional
        Freeform mode's map, one of the two: the requested blur radius ``C*`` in pixels or in
        mm on the sensor, signed as Eq. 1 (positive: focused beyond the object), in the
        frames' geometry and resolution.
    """

    mode: str = "allfocus"
    focus_dpt: float | None = None
    focus_index: float | None = None
    f_number_virtual: float | None = None
    k: float | None = None
    defocus_mm: Any = None
    defocus_px: Any = None

    def __post_init__(self):
        if self.mode not in MODES:
            raise StackError(f"mode must be one of {', '.join(MODES)}; got {self.mode!r}",
                             parameter="mode")

    @classmethod
    def all_in_focus(cls) -> DepthOfField:
        """Every pixel focused at its own depth (``C* = 0``)."""
        return cls()

    @classmethod
    def reduced(cls, *, focus_dpt: float | None = None, focus_index: float | None = None,
                f_number_virtual: float | None = None, k: float | None = None) -> DepthOfField:
        """A virtual camera focused at ``focus_dpt`` (or on slice ``focus_index``), with a
        virtual f-number (Eq. 2) or the flip factor ``k``."""
        return cls("reduced", focus_dpt=focus_dpt, focus_index=focus_index,
                   f_number_virtual=f_number_virtual, k=k)

    @classmethod
    def freeform(cls, *, defocus_px=None, defocus_mm=None) -> DepthOfField:
        """A given defocus map, in pixels of blur radius or mm on the sensor."""
        return cls("freeform", defocus_mm=defocus_mm, defocus_px=defocus_px)


#: The default request.
ALL_IN_FOCUS = DepthOfField()


@dataclass(frozen=True)
class HaloOptions:
    """How a composite's map is made halo-free (Eq. 4, Algorithm 1).

    Attributes
    ----------
    enabled : bool, optional
        Whether halo correction runs; None: the preset decides (off for "preview").
    order : "foreground" | "background"
        At a depth edge the nearer object keeps its requested focus ("foreground": for
        all-in-focus, Algorithm 1 with decreasing S; for flipped reduced depth-of-field maps
        the envelope runs the other way), or the farther one.
    factor : float
        Widens the assumed halo (:data:`focusd.pipeline.halo.HALO_FACTOR`: 1, the theory;
        the paper used 2). See :func:`focusd.pipeline.halo.lipschitz_envelope`.
    metric : "chessboard" | "octagonal" | "euclidean", optional
        Pixel metric of Eq. 4; None: the preset's.
    min_confidence : float
        Only pixels whose depth confidence reaches this value constrain their neighbours;
        the others are set to the weakest level before the envelope (their focus is free to
        move). Default 0: Algorithm 1 on the depth map as given, best or near best on every
        test stack (`focusd bench`); higher values help textureless walls but can push
        textureless parts of a near object to far focus.
    """

    enabled: bool | None = None
    order: str = "foreground"
    factor: float = HALO_FACTOR
    metric: str | None = None
    min_confidence: float = 0.0

    @classmethod
    def of(cls, halo: HaloOptions | bool | None) -> HaloOptions:
        """``halo`` as HaloOptions: as given, or a bool / None for ``enabled``."""
        return halo if isinstance(halo, HaloOptions) else cls(enabled=halo)
