"""The high-level pipeline: stack in, halo-free composite out.

One entry point for ``focusd composite`` and the daemon::

    result = composite_stack(frames, lens_positions_dpt, focal_length_mm=..., f_number=...,
                             pixel_pitch_mm=...)                      # all in focus
    shallow = composite_stack(frames, lens_positions_dpt, DepthOfField.reduced(
        focus_dpt=1.2, f_number_virtual=1.0), focal_length_mm=..., ...)

and a cached form for re-compositing one stack with new depth-of-field requests quickly
(alignment and depth are computed once)::

    prepared = PreparedStack(frames, lens_positions_dpt, focal_length_mm=..., ...)
    sharp = prepared.composite(mode="allfocus")
    shallow = prepared.composite(mode="reduced", focus_dpt=1.2, f_number_virtual=1.0)

The parts, each its own module (this one gathers their public names):

* preparation, :mod:`focusd.pipeline.prepare`: :class:`PreparedStack` checks the stack and
  its optics, estimates the working memory, aligns (:func:`focusd.pipeline.align.align_stack`;
  slices warped lazily), measures depth (:func:`focusd.pipeline.depth.depth_from_focus`) and
  tells the sweep's direction, once;
* the request, :mod:`focusd.pipeline.request`: :class:`DepthOfField` (all in focus, reduced
  by f-number or ``k`` with a focus, freeform by a defocus map) and :class:`HaloOptions`;
* the unit system, :mod:`focusd.pipeline.units`, chosen once per stack: physical optics
  (sensor distances in mm, dioptres, the halo bound from the aperture) with focal length,
  f-number, pixel pitch and lens positions; fractional slice ranks otherwise (the halo bound
  from the blur growth per slice measured on the stack,
  :func:`focusd.pipeline.halo.estimate_blur_per_step`; all-in-focus, the flip form ``k`` and
  freeform maps work, Eq. 2 with ``f_number_virtual`` needs the optics);
* compositing, :mod:`focusd.pipeline.compositor`: requested defocus ``C*`` and preliminary
  map (Eqs. 2-3 or the flip form) -> halo-free map (Eq. 4, :mod:`focusd.pipeline.envelope`)
  -> the gather (section 3.3, :mod:`focusd.pipeline.composite`).

Resolution. Depth runs at most at ``depth_max_mp`` megapixels (the preset's cap), and so do
every map derived from it - ``C*``, the preliminary and the halo-free sensor maps - because they
hold no more detail than the depth. The halo envelope is computed there with its slope scaled
by the upsampling factor, and only the final map is upsampled to the frames' size, by
:class:`focusd.pipeline.halo.LipschitzUpsampling` so that Eq. 4 still holds pixel by pixel, a
block of rows at a time as the gather reads it (:mod:`focusd.pipeline.maps`). Full-size depth,
confidence and sensor maps are made only when read (``PreparedStack.depth``,
``CompositeResult`` maps). Measured figures: docs/presets.md.
"""

from __future__ import annotations

from focusd.pipeline.compositor import (
    INTERPOLATIONS,
    PIPELINE_VERSION,
    SELECTION_BLUR_PX,
    CompositeResult,
    composite_prepared,
)
from focusd.pipeline.prepare import (
    PRESETS,
    SWEEPS,
    WARP_INTERPOLATIONS,
    WARP_MODES,
    PreparedStack,
    check_working_memory,
    depth_scale_for,
    warp_interpolation_for,
    working_memory_bytes,
)
from focusd.pipeline.request import (
    ALL_IN_FOCUS,
    F_NUMBER_VIRTUAL_RANGE,
    K_RANGE,
    MODES,
    DepthOfField,
    HaloOptions,
    check_reduced_request,
)

__all__ = [
    "F_NUMBER_VIRTUAL_RANGE",
    "INTERPOLATIONS",
    "K_RANGE",
    "MODES",
    "PIPELINE_VERSION",
    "PRESETS",
    "SELECTION_BLUR_PX",
    "SWEEPS",
    "WARP_INTERPOLATIONS",
    "WARP_MODES",
    "CompositeResult",
    "DepthOfField",
    "HaloOptions",
    "PreparedStack",
    "check_reduced_request",
    "check_working_memory",
    "composite_prepared",
    "composite_stack",
    "depth_scale_for",
    "warp_interpolation_for",
    "working_memory_bytes",
]


def composite_stack(
    stack,
    lens_positions_dpt=None,
    dof: DepthOfField = ALL_IN_FOCUS,
    *,
    halo: HaloOptions | bool | None = None,
    interpolation: str = "auto",
    out_dtype: str = "float32",
    **options,
) -> CompositeResult:
    """Align, measure depth and composite in one call.

    ``PreparedStack(stack, lens_positions_dpt, **options)`` (``options``: its keyword
    arguments - the optics, ``align``, ``preset``, ``copy``...), then
    :func:`~focusd.pipeline.compositor.composite_prepared` with ``dof`` (default all in
    focus), ``halo`` (HaloOptions, or a bool / None for its ``enabled``: None follows the
    preset), ``interpolation`` and ``out_dtype``.
    """
    prepared = PreparedStack(stack, lens_positions_dpt, **options)
    return composite_prepared(prepared, dof, halo=halo, interpolation=interpolation,
                              out_dtype=out_dtype)
