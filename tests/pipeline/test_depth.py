"""Depth from focus recovers the known depth of synthetic thin-lens stacks."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.pipeline.depth import (
    FOCUS_MEASURES,
    Z_SMOOTH_MAX_STEP_PX,
    FillOptions,
    MeasureOptions,
    depth_from_focus,
    focus_measure,
    luminance,
    sharpest_slice_composite,
    smooths_along_sweep,
)
from focusd.pipeline.errors import StackError

INDEPENDENT = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "independent"
PX_PER_DPT = 4.0  # blur radius per dioptre of defocus: f=4.74 mm, f/2, 1.4 um pixels


def disc_kernel(radius: float) -> np.ndarray:
    """Normalised, anti-aliased disc (pillbox) of ``radius`` pixels: thin-lens defocus."""
    if radius < 0.25:
        return np.ones((1, 1), np.float32)
    n = int(np.ceil(radius)) + 1
    ss = 8
    g = (np.arange(-n * ss, (n + 1) * ss) + 0.5) / ss - 0.5
    xx, yy = np.meshgrid(g, g)
    inside = (xx**2 + yy**2 <= radius**2).astype(np.float32)
    k = inside.reshape(2 * n + 1, ss, 2 * n + 1, ss).mean(axis=(1, 3))
    return (k / k.sum()).astype(np.float32)


def texture(h: int, w: int, seed: int) -> np.ndarray:
    """Multi-scale random colour texture in [0, 1], (h, w, 3) float32."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for s in (1, 2, 4, 8):
        n = rng.standard_normal((h // s + 2, w // s + 2, 3)).astype(np.float32)
        up = cv2.resize(n, (w + 2 * s, h + 2 * s), interpolation=cv2.INTER_CUBIC)
        img += up[s:s + h, s:s + w] * s**0.3
    img = (img - img.mean()) / img.std()
    return np.clip(0.5 + 0.15 * img, 0, 1).astype(np.float32)


def render(tex: np.ndarray, depth: np.ndarray, positions, *, levels: int = 40) -> np.ndarray:
    """Thin-lens focal stack: each depth layer blurred by its disc for every lens position."""
    q = np.linspace(depth.min(), depth.max(), levels)
    label = np.abs(depth[..., None] - q).argmin(-1)
    out = np.zeros((len(positions),) + tex.shape, np.float32)
    for z, p in enumerate(positions):
        for li, d in enumerate(q):
            m = label == li
            if m.any():
                blurred = cv2.filter2D(tex, -1, disc_kernel(PX_PER_DPT * abs(d - p)),
                                       borderType=cv2.BORDER_REFLECT)
                out[z][m] = blurred[m]
    return out


def to_uint8(stack: np.ndarray, noise: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noisy = stack + rng.normal(0, noise, stack.shape).astype(np.float32)
    return np.clip(noisy * 255 + 0.5, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def scene():
    """A wavy slanted surface 0.6..4.6 dpt with a textureless disc, swept 0..5.4 dpt."""
    h, w = 96, 128
    tex = texture(h, w, seed=3)
    yy, xx = np.mgrid[0:h, 0:w]
    depth = (0.6 + 3.6 * xx / w + 0.4 * np.sin(yy / 12.0)).astype(np.float32)
    flat = (xx - 90) ** 2 + (yy - 40) ** 2 < 16**2
    tex[flat] = 0.55
    positions = np.linspace(0.0, 5.4, 10)
    stack = render(tex, depth, positions)
    gray = cv2.cvtColor(tex, cv2.COLOR_RGB2GRAY)
    var = cv2.boxFilter(gray * gray, -1, (9, 9)) - cv2.boxFilter(gray, -1, (9, 9)) ** 2
    textured = (var > 1e-4) & ~cv2.dilate(flat.astype(np.uint8), np.ones((5, 5))).astype(bool)
    return {"stack": stack, "tex": tex, "depth": depth, "positions": positions, "flat": flat,
            "textured": textured, "spacing": positions[1] - positions[0]}


def errors_in_slices(result, scene):
    return (result.depth_dpt - scene["depth"]) / scene["spacing"]


def test_recovers_true_depth_on_textured_pixels(scene):
    stack8 = to_uint8(scene["stack"], noise=0.01)
    result = depth_from_focus(stack8, scene["positions"])
    err = errors_in_slices(result, scene)[scene["textured"]]
    rmse = float(np.sqrt(np.mean(err**2)))
    off = float(np.mean(np.abs(err) > 1.0))
    assert rmse <= 0.25, rmse
    assert off < 0.02, off
    assert result.units == "dpt"
    assert result.depth_dpt.dtype == np.float32 and result.depth_dpt.shape == (96, 128)
    assert 0.0 <= result.confidence.min() and result.confidence.max() <= 1.0
    core = cv2.erode(scene["flat"].astype(np.uint8), np.ones((15, 15))).astype(bool)
    assert result.confidence[scene["textured"]].mean() > 3 * result.confidence[core].mean()


def test_textureless_region_is_filled_from_neighbours(scene):
    stack8 = to_uint8(scene["stack"], noise=0.01)
    raw = depth_from_focus(stack8, scene["positions"], regularize="none")
    filled = depth_from_focus(stack8, scene["positions"], regularize="auto")
    flat = scene["flat"]
    raw_err = np.sqrt(np.mean(errors_in_slices(raw, scene)[flat] ** 2))
    fill_err = np.sqrt(np.mean(errors_in_slices(filled, scene)[flat] ** 2))
    assert fill_err < 1.0, fill_err
    assert fill_err < 0.5 * raw_err, (fill_err, raw_err)


@pytest.mark.parametrize("measure", FOCUS_MEASURES)
def test_every_measure_finds_the_depth(scene, measure):
    stack8 = to_uint8(scene["stack"], noise=0.005)
    result = depth_from_focus(stack8, scene["positions"], measure=measure, regularize="none")
    err = errors_in_slices(result, scene)[scene["textured"]]
    assert np.sqrt(np.mean(err**2)) < 0.5
    assert result.measure == measure


def test_any_order_and_uneven_spacing(scene):
    rng = np.random.default_rng(7)
    # Uneven sweep: re-render at jittered positions, then shuffle the slices.
    positions = np.sort(np.linspace(0.0, 5.4, 10) + rng.uniform(-0.15, 0.15, 10))
    tex_stack = render(scene["tex"], scene["depth"], positions)
    perm = rng.permutation(10)
    stack8 = to_uint8(tex_stack, noise=0.005)
    ordered = depth_from_focus(stack8, positions)
    shuffled = depth_from_focus(stack8[perm], positions[perm])
    np.testing.assert_allclose(shuffled.depth_dpt, ordered.depth_dpt, atol=1e-5)
    err = (ordered.depth_dpt - scene["depth"])[scene["textured"]] / np.diff(positions).mean()
    assert np.sqrt(np.mean(err**2)) <= 0.25
    # Shuffled stack: index is rounded to a real slice whose position is near the depth.
    assert np.all(shuffled.index == np.rint(shuffled.index))
    np.testing.assert_array_equal(shuffled.order, np.argsort(positions[perm]))


def test_descending_sweep_index_counts_in_stack_order(scene):
    stack8 = to_uint8(scene["stack"], noise=0.005)
    forward = depth_from_focus(stack8, scene["positions"])
    backward = depth_from_focus(stack8[::-1], scene["positions"][::-1])
    np.testing.assert_allclose(backward.depth_dpt, forward.depth_dpt, atol=1e-5)
    np.testing.assert_allclose(backward.index, 9.0 - forward.index, atol=1e-4)
    # index and depth agree through the lens positions.
    np.testing.assert_allclose(np.interp(forward.index, np.arange(10), scene["positions"]),
                               forward.depth_dpt, atol=1e-4)


def test_without_positions_depth_is_in_slice_units(scene):
    stack8 = to_uint8(scene["stack"], noise=0.005)
    result = depth_from_focus(stack8)
    assert result.units == "slice_index" and result.depth_dpt is None  # no dioptres known
    np.testing.assert_allclose(result.depth, result.index, atol=1e-5)
    np.testing.assert_array_equal(result.depth, result.sorted_index)
    true_index = scene["depth"] / scene["spacing"]
    err = (result.depth - true_index)[scene["textured"]]
    assert np.sqrt(np.mean(err**2)) <= 0.25


def test_dtypes_agree(scene):
    f32 = np.clip(scene["stack"], 0, 1).astype(np.float32)
    u8 = to_uint8(scene["stack"], noise=0.0)
    u16 = np.clip(scene["stack"] * 65535 + 0.5, 0, 65535).astype(np.uint16)
    results = [depth_from_focus(s, scene["positions"]) for s in (u8, u16, f32)]
    tex = scene["textured"]
    for r in results[1:]:
        assert np.sqrt(np.mean(((r.depth_dpt - results[0].depth_dpt)[tex] / 0.6) ** 2)) < 0.1
    gray = depth_from_focus(u8[..., 1], scene["positions"])  # (Z, H, W) single channel
    assert gray.depth_dpt.shape == (96, 128)


def test_slices_used_are_the_ones_with_in_focus_content(scene):
    result = depth_from_focus(to_uint8(scene["stack"], noise=0.005), scene["positions"])
    # The surface spans 0.2..5.0 dpt: slices at 0.0 and 5.4 dpt hold nothing in focus... mostly.
    assert result.slices_used[1:8].all()
    assert not result.slices_used[9]


def test_single_slice_gives_constant_depth_and_zero_confidence(scene):
    one = to_uint8(scene["stack"][3:4], noise=0.0)
    result = depth_from_focus(one, [1.8])
    assert np.all(result.confidence == 0)
    assert np.all(result.depth_dpt == np.float32(1.8))
    assert np.all(result.index == 0)


def test_identical_slices_give_zero_confidence_and_finite_depth(scene):
    same = np.repeat(to_uint8(scene["stack"][4:5], noise=0.0), 6, axis=0)
    result = depth_from_focus(same, np.linspace(0, 3, 6))
    assert np.all(result.confidence == 0)
    assert np.all(np.isfinite(result.depth_dpt))
    assert np.all((result.depth_dpt >= 0) & (result.depth_dpt <= 3))


@pytest.mark.parametrize("positions, word", [
    ([0.0, 1.0, 1.0, 2.0], "duplicate"),
    ([0.0, np.nan, 1.0, 2.0], "non-finite"),
    ([0.0, np.inf, 1.0, 2.0], "non-finite"),
    ([0.0, 1.0, 2.0], "4 slices"),
])
def test_bad_positions_are_named(positions, word):
    stack = np.zeros((4, 8, 8), np.uint8)
    with pytest.raises(StackError, match=word):
        depth_from_focus(stack, positions)


def test_bad_parameters_are_named():
    stack = np.zeros((3, 8, 8), np.uint8)
    with pytest.raises(StackError, match="measure"):
        depth_from_focus(stack, measure="bogus")
    with pytest.raises(StackError, match="window"):
        depth_from_focus(stack, window=4)
    with pytest.raises(StackError, match="regularize"):
        depth_from_focus(stack, regularize="bogus")
    with pytest.raises(StackError, match="dtype"):
        depth_from_focus(stack.astype(np.int32))
    with pytest.raises(StackError, match="shape"):
        depth_from_focus(np.zeros((8, 8), np.uint8))
    with pytest.raises(TypeError, match="windw"):
        depth_from_focus(stack, windw=5)


def test_options_group_the_tuning_parameters(scene):
    # the option dataclasses and the same fields given by name make one result
    stack8 = to_uint8(scene["stack"], noise=0.005)
    grouped = depth_from_focus(stack8, scene["positions"],
                               measure_options=MeasureOptions(measure="sml2", window=11),
                               fill_options=FillOptions(regularize="guided", edge_snap=0))
    flat = depth_from_focus(stack8, scene["positions"], measure="sml2", window=11,
                            regularize="guided", edge_snap=0)
    # a name given besides its group replaces that field only
    mixed = depth_from_focus(stack8, scene["positions"],
                             measure_options=MeasureOptions(measure="sml2", window=9),
                             window=11, regularize="guided", edge_snap=0)
    for r in (flat, mixed):
        np.testing.assert_array_equal(r.depth, grouped.depth)
        assert (r.window, r.measure, r.regularize) == (11, "sml2", "guided")


def test_sharpest_slice_composite_takes_the_indexed_slice():
    stack = np.stack([np.full((4, 5, 3), v, np.uint16) for v in (10, 20, 30)])
    index = np.array([[0, 1, 2, 1.4, 1.6]] * 4, np.float32)
    out = sharpest_slice_composite(stack, index)
    assert out.dtype == np.uint16 and out.shape == (4, 5, 3)
    np.testing.assert_array_equal(out[0, :, 0], [10, 20, 30, 20, 30])


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), radius=st.floats(1.0, 4.0),
       measure=st.sampled_from(FOCUS_MEASURES))
def test_blur_lowers_every_focus_measure(seed, radius, measure):
    gray = cv2.cvtColor(texture(40, 40, seed), cv2.COLOR_RGB2GRAY)
    blurred = cv2.filter2D(gray, -1, disc_kernel(radius), borderType=cv2.BORDER_REFLECT)
    sharp_fm = focus_measure(gray, measure=measure, window=9)
    blur_fm = focus_measure(blurred, measure=measure, window=9)
    assert sharp_fm.min() >= 0 and blur_fm.min() >= 0
    assert blur_fm[8:-8, 8:-8].mean() < 0.8 * sharp_fm[8:-8, 8:-8].mean()


def test_luminance_scales_dtypes_to_unit_range():
    rgb8 = np.full((2, 2, 3), 255, np.uint8)
    rgb16 = np.full((2, 2, 3), 65535, np.uint16)
    np.testing.assert_allclose(luminance(rgb8), 1.0, atol=1e-6)
    np.testing.assert_allclose(luminance(rgb16), 1.0, atol=1e-6)
    np.testing.assert_allclose(luminance(np.full((2, 2), 0.25, np.float32)), 0.25)


@pytest.mark.parametrize("shape", [(), (1,), (4,), (4, 1), (1, 4), (37, 53), (9, 11, 3),
                                   (5, 7, 9)])
def test_srgb_encoding_lookup_matches_the_formula_for_any_shape(shape):
    from focusd.pipeline.depth import _encode
    from focusd.pipeline.io import linear_to_srgb

    light = np.random.default_rng(7).uniform(-0.1, 1.2, shape).astype(np.float32)
    encoded = _encode(light)
    assert np.shape(encoded) == shape
    # a 16-bit table of the formula: within the slope at black (12.92) times half a step
    np.testing.assert_allclose(encoded, linear_to_srgb(np.clip(light, 0.0, 1.0)),
                               atol=12.92 * 0.5 / 65535 + 1e-6)


# --- On the simulator's thin-lens scenes (true depth in the nearest-focus geometry) ---------


def _simulated(name: str, width: int, height: int, slices: int, exposure_scale: float = 1.0):
    import focusd.drivers.sim.render as sim_render
    import focusd.drivers.sim.scene as sim_scene
    optics = sim_scene.SimOptics.preset("dslr", width=width, height=height)
    positions = np.linspace(optics.lens_min_dpt, optics.lens_max_dpt, slices)
    sim = sim_render.simulate_stack(sim_scene.make_scene(name), optics, positions, seed=0,
                                    exposure_scale=exposure_scale)
    return sim, optics, positions


def _evaluation_masks(sim, optics, positions, window):
    """Textured pixels, and those away from depth jumps by window/2 + the largest blur."""
    spacing = positions[1] - positions[0]
    gray = cv2.cvtColor(np.clip(sim.allinfocus, 0, 1).astype(np.float32), cv2.COLOR_RGB2GRAY)
    gray = gray ** (1 / 2.2)
    var = cv2.boxFilter(gray * gray, -1, (9, 9)) - cv2.boxFilter(gray, -1, (9, 9)) ** 2
    textured = var > 2e-4
    blur = max(np.abs(optics.blur_radius_px(sim.depth_dpt, p)).max() for p in positions[[0, -1]])
    jump = cv2.morphologyEx(sim.depth_dpt, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    band = 2 * int(np.ceil(window / 2 + blur)) + 1
    near = cv2.dilate((jump > 2 * spacing).astype(np.uint8), np.ones((band, band), np.uint8))
    return textured, textured & (near == 0)


def test_simulated_tilted_plane_meets_the_depth_targets():
    from focusd.pipeline.align import align_stack

    sim, optics, positions = _simulated("tilted", 360, 240, 12)
    spacing = positions[1] - positions[0]
    # Breathing from the optics; the measure is taken in each slice's own geometry.
    _, alignment = align_stack(sim.frames, positions, focal_length_mm=optics.focal_length_mm,
                               model="none")
    result = depth_from_focus(sim.frames, positions, transforms=alignment.transforms)
    textured, _ = _evaluation_masks(sim, optics, positions, 9)
    err = ((result.depth_dpt - sim.depth_dpt) / spacing)[textured]
    assert textured.mean() > 0.9
    assert np.sqrt(np.mean(err**2)) <= 0.25
    assert np.mean(np.abs(err) > 1) < 0.02


def _largest_blur_px(optics, positions) -> float:
    """The sweep's largest blur radius in pixels, as a prepared stack gives depth it."""
    from focusd.pipeline import optics as thin_lens

    s = thin_lens.sensor_distance_mm(positions, optics.focal_length_mm)
    radius = thin_lens.aperture_radius_mm(optics.focal_length_mm, optics.f_number)
    return float(radius * (s.max() / s.min() - 1.0) / optics.pixel_pitch_mm)


def test_a_sparse_sweeps_focus_curves_are_not_smoothed_along_it():
    """Four slices over the dslr's range at 320 x 213: each step blurs by 1.1 px, beyond
    the 3x3 Laplacian's reach, so neighbouring slices measure different blurs and smoothing
    the focus curves [1, 2, 1] / 4 along the sweep flattens every peak into its neighbours
    (occluder: RMSE 0.58 slice spacings away from the depth edges smoothed, 0.17 as
    measured; median confidence 0.19 against 0.27)."""
    from focusd.pipeline.align import align_stack

    sim, optics, positions = _simulated("occluder", 320, 213, 4)
    spacing = positions[1] - positions[0]
    _, alignment = align_stack(sim.frames, positions, focal_length_mm=optics.focal_length_mm,
                               model="none")
    blur = _largest_blur_px(optics, positions)
    assert blur / 3 > Z_SMOOTH_MAX_STEP_PX
    textured, inner = _evaluation_masks(sim, optics, positions, 9)
    results = {}
    for z_smooth in (None, True):
        r = depth_from_focus(sim.frames, positions, transforms=alignment.transforms,
                             max_blur_px=blur, z_smooth=z_smooth)
        err = (r.depth_dpt - sim.depth_dpt) / spacing
        results[z_smooth] = (math.sqrt(float(np.mean(err[inner] ** 2))),
                             float(np.median(r.confidence[textured])))
    assert inner.mean() > 0.5
    assert results[None][0] <= 0.25 < results[True][0]
    assert results[None][1] > results[True][1]


def test_a_dense_sweeps_focus_curves_are_smoothed_along_it(scene):
    """Where a step blurs by less than a pixel the default smooths, as ``z_smooth=True``."""
    frames, positions = to_uint8(scene["stack"], noise=0.005), scene["positions"]
    blur = 0.5 * (len(positions) - 1)  # half a pixel a step
    default = depth_from_focus(frames, positions, max_blur_px=blur)
    smoothed = depth_from_focus(frames, positions, max_blur_px=blur, z_smooth=True)
    unsmoothed = depth_from_focus(frames, positions, max_blur_px=blur, z_smooth=False)
    np.testing.assert_array_equal(default.depth_dpt, smoothed.depth_dpt)
    assert not np.array_equal(default.confidence, unsmoothed.confidence)


@pytest.mark.parametrize(("slices", "largest_blur_px", "smooths"), [
    (32, 9.7, True),     # 0.31 px a step
    (8, 9.7, False),     # 1.39 px a step
    (4, 2.0, True),      # 0.67 px a step
    (4, 3.0, False),     # exactly one pixel a step
    (4, None, True),     # no optics: the step's blur is not known
    (2, 1.0, False),     # fewer than three slices have no curve to smooth
])
def test_smoothing_along_the_sweep_follows_the_blur_of_a_step(slices, largest_blur_px,
                                                              smooths):
    positions = np.linspace(0.0, 2.5, slices)[::-1]  # (any order)
    assert smooths_along_sweep(positions, largest_blur_px) is smooths


def test_z_smooth_must_be_a_bool_or_none(scene):
    with pytest.raises(StackError, match="z_smooth"):
        depth_from_focus(scene["stack"], scene["positions"], z_smooth="yes")


def test_an_underexposed_stack_gets_the_depth_of_a_well_exposed_one(monkeypatch):
    """The fill stops at the scene's edges, not at the exposure's: the same stack at 8 %
    of its light (linear frames scaled, no other change) keeps its depth map. Without the
    guide's exposure normalisation 0.37 % of the pixels move by more than a slice here."""
    from focusd.pipeline import depth as depth_module
    from focusd.pipeline.io import srgb_to_linear

    sim, _, positions = _simulated("layers", 320, 213, 16)
    spacing = positions[1] - positions[0]
    linear = srgb_to_linear(sim.frames.astype(np.float32) / np.float32(255.0))

    def moved(scale):
        bright = depth_from_focus(linear, positions, color="linear")
        dark = depth_from_focus(linear * np.float32(scale), positions, color="linear")
        return float(np.mean(np.abs(dark.depth_dpt - bright.depth_dpt) > spacing))

    assert moved(0.3) < 0.001
    assert moved(0.08) < 0.001
    # the check can fail: with the guide as it is, the dark stack's fill crosses edges
    monkeypatch.setattr(depth_module, "_exposure_normalised", lambda guide: guide)
    assert moved(0.08) > 0.002


def test_simulated_layers_away_from_depth_edges():
    from focusd.pipeline.align import align_stack

    sim, optics, positions = _simulated("layers", 360, 240, 12)
    spacing = positions[1] - positions[0]
    aligned, alignment = align_stack(sim.frames, positions,
                                     focal_length_mm=optics.focal_length_mm, model="none")
    bilinear, _ = align_stack(sim.frames, positions, focal_length_mm=optics.focal_length_mm,
                              model="none", interpolation="linear")
    per_slice = depth_from_focus(sim.frames, positions, transforms=alignment.transforms)
    on_cubic = depth_from_focus(aligned, positions)
    on_bilinear = depth_from_focus(bilinear, positions)
    textured, interior = _evaluation_masks(sim, optics, positions, 9)
    err = ((per_slice.depth_dpt - sim.depth_dpt) / spacing)[interior]
    cubic_err = ((on_cubic.depth_dpt - sim.depth_dpt) / spacing)[interior]
    bilinear_err = ((on_bilinear.depth_dpt - sim.depth_dpt) / spacing)[interior]
    # Measured: RMSE 0.37 slices, ~5 % off by > 1 slice at this small size; the
    # targets (0.25, 2 %) are met from 480x320x16 up (see the benchmark).
    rmse = np.sqrt(np.mean(err**2))
    assert rmse < 0.6
    assert np.mean(np.abs(err) > 1) < 0.08
    # Bilinear-warped frames are clearly worse (the warp smooths unevenly); cubic is close.
    assert np.sqrt(np.mean(bilinear_err**2)) > 1.3 * rmse
    assert np.sqrt(np.mean(cubic_err**2)) < 1.3 * rmse
    # The nearest cut-out (0.6 m = 1.67 dpt) is found at its depth.
    nearest = (sim.depth_dpt > 1.5) & interior
    assert nearest.sum() > 1000
    assert abs(np.median(per_slice.depth_dpt[nearest]) - 1000 / 600) < 0.5 * spacing


def test_transforms_measure_in_slice_geometry(scene):
    """Depth of an unaligned, breathing stack with transforms equals the true depth."""
    from focusd.pipeline.align import predicted_scales

    positions = scene["positions"]
    scales = predicted_scales(positions, 4.74, int(np.argmax(positions)))
    h, w = scene["depth"].shape
    c = np.array([(w - 1) / 2, (h - 1) / 2])
    transforms = np.array([[[s, 0, c[0] * (1 - s)], [0, s, c[1] * (1 - s)]] for s in scales])
    breathing = np.stack([
        cv2.warpAffine(sl, np.linalg.inv(np.vstack([t, [0, 0, 1]]))[:2], (w, h),
                       flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                       borderMode=cv2.BORDER_REFLECT)
        for sl, t in zip(scene["stack"], transforms, strict=True)])
    result = depth_from_focus(to_uint8(breathing, noise=0.005), positions,
                              transforms=transforms)
    inner = scene["textured"].copy()
    inner[:8], inner[-8:], inner[:, :8], inner[:, -8:] = False, False, False, False
    err = errors_in_slices(result, scene)[inner]
    assert np.sqrt(np.mean(err**2)) <= 0.25
    with pytest.raises(StackError, match="transforms"):
        depth_from_focus(breathing, positions, transforms=transforms[:3])

    # the caller's coverage maps (a prepared stack has them) give the same result
    from focusd.pipeline.align import coverage_rank

    ranks = np.argsort(np.argsort(positions, kind="stable"), kind="stable")
    lo, hi = coverage_rank(transforms, (h, w), ranks)
    given = depth_from_focus(to_uint8(breathing, noise=0.005), positions,
                             transforms=transforms,
                             coverage=(lo.astype(np.uint8), hi.astype(np.uint8)))
    np.testing.assert_array_equal(given.depth, result.depth)
    np.testing.assert_array_equal(given.confidence, result.confidence)
    # and they are what depth goes by: maps in which only the farthest slice sees the left
    # half leave no peak there any confidence (it could only be in a slice that saw it)
    blind = hi.astype(np.uint8)
    blind[:, : w // 2] = 0
    told = depth_from_focus(to_uint8(breathing, noise=0.005), positions,
                            transforms=transforms, coverage=(lo.astype(np.uint8), blind))
    assert np.mean(result.confidence[:, : w // 2] > 0) > 0.5
    assert np.mean(told.confidence[:, : w // 2] > 0) < 0.2
    with pytest.raises(StackError, match="coverage") as bad:
        depth_from_focus(breathing, positions, transforms=transforms, coverage=(lo[1:], hi))
    assert bad.value.parameter == "coverage"
    with pytest.raises(StackError, match="transforms"):
        depth_from_focus(breathing, positions, coverage=(lo, hi))


def test_half_resolution_depth_streams_slices_and_finds_the_same_depth():
    from focusd.pipeline.align import align_stack

    sim, optics, positions = _simulated("tilted", 360, 240, 12)
    spacing = positions[1] - positions[0]
    _, alignment = align_stack(sim.frames, positions, focal_length_mm=optics.focal_length_mm,
                               model="none")
    full = depth_from_focus(sim.frames, positions, transforms=alignment.transforms)
    half = depth_from_focus(sim.frames, positions, transforms=alignment.transforms, scale=0.5)
    assert half.depth_dpt.shape == (120, 180) and half.window == 9
    textured, _ = _evaluation_masks(sim, optics, positions, 9)
    truth = cv2.resize(sim.depth_dpt, (180, 120), interpolation=cv2.INTER_AREA)
    mask = cv2.resize(textured.astype(np.uint8), (180, 120), interpolation=cv2.INTER_NEAREST) > 0
    err = ((half.depth_dpt - truth) / spacing)[mask]
    full_err = ((full.depth_dpt - sim.depth_dpt) / spacing)[textured]
    # measured: RMSE 0.42 slices (2.8 % off by > 1) at 180x120, where the minimum window
    # (9 px) covers twice the scene it does at full size (RMSE 0.18, 0.1 %); from ~4 MP up
    # the window scales with the image and the two agree closely (benchmark)
    assert np.sqrt(np.mean(full_err**2)) <= 0.25
    assert np.sqrt(np.mean(err**2)) <= 0.5
    assert np.mean(np.abs(err) > 1) < 0.04
    with pytest.raises(StackError, match="scale"):
        depth_from_focus(sim.frames, positions, scale=0.0)


def _two_halves(weak: str):
    """A depth edge down the middle (near 2 dpt on the left, far 0 dpt on the right) with the
    ``weak`` ("near" or "far") half's texture at 30 % contrast, swept 0..2 dpt in 9 slices:
    (stack, positions, depth, the 12 px bands beside the edge on its near and far sides)."""
    h, w = 96, 160
    positions = np.linspace(0, 2.0, 9)
    depth = (np.where(np.arange(w)[None, :] < w // 2, 2.0, 0.0) * np.ones((h, 1))).astype(
        np.float32)
    tex = texture(h, w, seed=3)
    half = slice(None, w // 2) if weak == "near" else slice(w // 2, None)
    tex[:, half] = 0.5 + 0.3 * (tex[:, half] - 0.5)
    stack = to_uint8(render(tex, depth, positions), 0.002)
    near_band = (np.arange(w) < w // 2) & (np.arange(w) >= w // 2 - 12)
    far_band = (np.arange(w) >= w // 2) & (np.arange(w) < w // 2 + 12)
    return stack, positions, depth, near_band, far_band


def _wrong_by_band(stack, positions, depth, bands, fine):
    """Fractions of pixels off by > 1 slice in each band and in the rest, and the result."""
    d = depth_from_focus(stack, positions, window=25, fine_window=fine, edge_snap=0)
    off = np.abs(d.depth_dpt - depth) / (positions[1] - positions[0]) > 1
    rest = ~np.logical_or.reduce(bands)
    return (*(off[:, band].mean() for band in bands), off[:, rest].mean()), d


def test_fine_window_undoes_the_fattening_of_a_sharp_near_edge():
    # near half strongly textured, far half weakly: a 25 px box lends the near edge's
    # contrast to the far pixels beside it, whose depth then comes out near
    stack, positions, depth, near_band, far_band = _two_halves(weak="far")
    wrong = {fine: _wrong_by_band(stack, positions, depth, (far_band, near_band), fine)[0]
             for fine in (0, 5)}
    # measured: far band 62 % wrong with the box alone, 14 % with the fine window; the near
    # side and the rest stay right
    assert wrong[0][0] > 0.4
    assert wrong[5][0] < 0.25
    assert wrong[5][1] <= wrong[0][1] + 0.01 and wrong[5][2] <= wrong[0][2] + 0.01
    # off when the main window is not at least 3x the fine one (small images)
    assert "fine_window" not in depth_from_focus(stack, positions, window=13).extra
    with pytest.raises(StackError, match="fine_window"):
        depth_from_focus(stack, positions, fine_window=4)


def test_fine_window_finds_the_rim_of_a_weakly_textured_near_object():
    # the mirror of the fattening case: near half weakly textured, far half strongly. The
    # 25 px box straddling the edge sees the far half's sharp texture at far focus, so the
    # near rim comes out far; the fine window sees the rim's own texture, peaking nearer
    stack, positions, depth, near_band, far_band = _two_halves(weak="near")
    wrong, results = {}, {}
    for fine in (0, 5):
        wrong[fine], results[fine] = _wrong_by_band(
            stack, positions, depth, (near_band, far_band), fine)
    # measured: near band 62 % wrong with the box alone, 40 % with the fine window (which
    # only moved pixels farther before, 62 %; the 3 px next to the edge stay out of reach,
    # as the fine window's own fattening there cannot be told apart); the far side and the
    # rest stay right
    assert wrong[0][0] > 0.5
    assert wrong[5][0] < 0.45
    assert wrong[5][1] <= wrong[0][1] + 0.01 and wrong[5][2] <= wrong[0][2] + 0.01
    d = results[5]
    assert d.extra["fine_nearer_fraction"] > 0 and d.extra["fine_farther_fraction"] == 0


@pytest.fixture(scope="module")
def occluder_640():
    """The simulator's occluder at 640x400x16 (large enough for the default window, 17 px,
    to use the fine one, 5 px) and its depth from focus in each slice's own geometry."""
    from focusd.pipeline.align import align_stack

    sim, optics, positions = _simulated("occluder", 640, 400, 16)
    _, alignment = align_stack(sim.frames, positions, focal_length_mm=optics.focal_length_mm,
                               model="none")
    return sim, optics, positions, alignment.transforms


def test_simulated_occluder_interior_untouched_and_edges_not_crossed(occluder_640):
    """The fine window's own scatter (about half a slice) must not move interior pixels, and
    the regulariser must not carry the background's depth into the occluder."""
    sim, optics, positions, transforms = occluder_640
    spacing = positions[1] - positions[0]
    result = depth_from_focus(sim.frames, positions, transforms=transforms)
    assert result.extra["fine_window"] == 5
    textured, interior = _evaluation_masks(sim, optics, positions, result.window)
    off = np.abs((result.depth_dpt - sim.depth_dpt) / spacing) > 1
    err = (result.depth_dpt - sim.depth_dpt) / spacing
    # measured: interior RMSE 0.055 slices, 0.01 % off by > 1 (0.089 and 0.12 % when any
    # confident fine peak more than a slice farther won)
    assert np.sqrt(np.mean(err[interior] ** 2)) < 0.075
    assert np.mean(off[interior]) < 0.0006
    # measured: 2.5 % of textured pixels and 8.9 % of all pixels off by > 1 slice (2.8 and
    # 9.3 % without edge snapping; a single fill pass steered by luminance alone fills the
    # occluder's weakly textured rim and body from the background seen through the rim)
    assert np.mean(off[textured]) < 0.027
    assert np.mean(off) < 0.095


def _edge_geometry(depth, spacing):
    """(distance in px to the nearest pixel of a > 2-slice depth jump, the near side of the
    jump: nearer than the mid-depth of a 31 px square) of a true depth map."""
    jump = cv2.morphologyEx(depth, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 2 * spacing
    dist = cv2.distanceTransform((~jump).astype(np.uint8), cv2.DIST_L2, 5)
    k = np.ones((31, 31), np.uint8)
    return dist, depth > 0.5 * (cv2.dilate(depth, k) + cv2.erode(depth, k))


def test_edge_snapping_puts_the_background_beside_an_occluder_back(occluder_640):
    """The background 0-3 px from the occluder has the occluder's sharp edge in every focus
    window and comes out near; the colour-guided edge snapping gives it the depth of the
    background pixels that look like it."""
    sim, optics, positions, transforms = occluder_640
    spacing = positions[1] - positions[0]
    depth = sim.depth_dpt
    dist, near_side = _edge_geometry(depth, spacing)
    textured, interior = _evaluation_masks(sim, optics, positions, 17)
    beside = textured & ~near_side & (dist < 3)
    off, interior_off = {}, {}
    for snap in (0, None):
        result = depth_from_focus(sim.frames, positions, transforms=transforms, edge_snap=snap)
        wrong = np.abs((result.depth_dpt - depth) / spacing) > 1
        off[snap], interior_off[snap] = wrong[beside].mean(), wrong[interior].mean()
    # measured: 15 % of them off by > 1 slice (all too near) without, 7.5 % with
    assert off[0] > 0.12
    assert off[None] < 0.6 * off[0]
    assert interior_off[None] <= interior_off[0] + 1e-4
    assert result.extra["edge_snap"] == 8 and 0 < result.extra["edge_band_fraction"] < 0.3


def test_edge_snapping_reads_a_near_objects_rim_in_the_slice_focused_on_it(occluder_640,
                                                                            monkeypatch):
    """In a slice focused on the background the occluder's rim is defocused and shows the
    background through it; in the slice focused on the occluder it is sharp and its own colour.
    Snapping by those colours gives more of the rim its own depth."""
    from focusd.pipeline import depth as depthing

    sim, optics, positions, transforms = occluder_640
    spacing = positions[1] - positions[0]
    depth = sim.depth_dpt
    dist, near_side = _edge_geometry(depth, spacing)
    textured, interior = _evaluation_masks(sim, optics, positions, 17)
    rim, beside = textured & near_side & (dist < 3), textured & ~near_side & (dist < 3)
    wrong = {}
    for colours in ("near focus", "sharpest slice"):
        if colours == "sharpest slice":
            monkeypatch.setattr(depthing, "_near_focus_colours",
                                lambda plan, joint, bands, extra: joint)
        result = depth_from_focus(sim.frames, positions, transforms=transforms)
        off = np.abs((result.depth_dpt - depth) / spacing) > 1
        wrong[colours] = (off[rim].mean(), off[beside].mean(), off[interior].mean())
    # measured: the rim 0-3 px off by > 1 slice 57.8 % -> 49.8 %, the background beside it
    # 7.6 % -> 8.0 %, the interior unchanged (0.00 %)
    assert wrong["near focus"][0] < wrong["sharpest slice"][0] - 0.05
    assert wrong["near focus"][1] < wrong["sharpest slice"][1] + 0.01
    assert wrong["near focus"][2] <= wrong["sharpest slice"][2] + 1e-4


def test_contested_edge_pixels_are_no_halo_sources(occluder_640, monkeypatch):
    """Near-side pixels of a depth edge whose colour (in the slice focused on the near side)
    looks like the far side's are not ``supported``: among them, depths wrongly near are
    twice as common as among the supported pixels by the edges."""
    from focusd.pipeline import depth as depthing

    sim, optics, positions, transforms = occluder_640
    spacing = positions[1] - positions[0]
    depth = sim.depth_dpt
    by_edges = _edge_geometry(depth, spacing)[0] < 4
    result = depth_from_focus(sim.frames, positions, transforms=transforms)
    snap = depthing._edge_snap
    monkeypatch.setattr(depthing, "_edge_snap",
                        lambda *a, **k: (lambda out: (out[0], out[1], np.zeros_like(out[1])))(
                            snap(*a, **k)))
    uncontested = depth_from_focus(sim.frames, positions, transforms=transforms)
    too_near = ((result.depth_dpt - depth) / spacing > 1) & by_edges
    assert np.array_equal(result.depth_dpt, uncontested.depth_dpt)  # the depth is the same
    dropped = uncontested.supported & ~result.supported
    assert not (result.supported & ~uncontested.supported).any()
    # measured: 534 dropped by the edges, 9.9 % of them too near, against 4.0 % of the
    # supported pixels by the edges; 464 -> 411 wrongly near halo sources there
    kept = uncontested.supported & by_edges
    assert (dropped & by_edges).sum() > 300
    assert too_near[dropped & by_edges].mean() > 1.6 * too_near[kept].mean()
    assert result.extra["edge_contested_fraction"] > 0


@pytest.mark.parametrize("sigma", [1.0, 3.0, 6.0])
def test_colour_noise_is_measured_from_three_slices_whatever_their_focus_changes(sigma):
    """Three consecutive slices of one picture, fine texture over 60 % of it and a smooth
    field elsewhere, with independent noise of ``sigma`` levels per channel, rounded to 8
    bits, the texture's focus changing from slice to slice (blurred by 0.6, 0.9 and 1.4 px):
    the estimate is the noise, not the picture's change."""
    from focusd.pipeline.depth import _colour_noise

    rng = np.random.default_rng(11)
    h, w = 240, 320
    field = cv2.GaussianBlur(rng.uniform(60, 190, (h, w, 3)).astype(np.float32), (0, 0), 8)
    texture = rng.uniform(-40, 40, (h, w, 3)).astype(np.float32)
    texture[:, int(0.6 * w):] = 0.0

    def shot(blur):
        image = field + cv2.GaussianBlur(texture, (0, 0), blur)
        noisy = image + rng.normal(0.0, sigma, image.shape).astype(np.float32)
        return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)

    slices = shot(0.6), shot(0.9), shot(1.4)
    measured = _colour_noise(*slices)
    assert measured.shape == (3,)
    # (8-bit rounding adds a twelfth of a level squared)
    expected = math.sqrt(sigma**2 + 1.0 / 12.0)
    assert np.all(np.abs(measured / expected - 1.0) < 0.1), measured
    # the check can fail: the plain difference of two of the slices, clipped the same way,
    # counts the focus change as noise
    diff = np.abs(slices[0].astype(np.float32) - slices[1]).reshape(-1, 3)
    kept = diff <= 3.0 * np.maximum(1.4826 * np.median(diff, axis=0), 1.0)
    plain = (diff * kept).sum(axis=0) / kept.sum(axis=0) * math.sqrt(math.pi / 4.0)
    assert np.all(plain > 1.05 * expected), plain  # measured: 2.4, 1.4, 1.1 times for 1, 3, 6


@pytest.fixture(scope="module")
def lowlight_640():
    """The simulator's layers at 8 % exposure (the bench's lowlight), 640x400x16, with its
    alignment by the optics' breathing."""
    from focusd.pipeline.align import align_stack

    sim, optics, positions = _simulated("layers", 640, 400, 16, exposure_scale=0.08)
    _, alignment = align_stack(sim.frames, positions, focal_length_mm=optics.focal_length_mm,
                               model="none")
    return sim, positions, alignment


def test_near_pixels_indistinct_from_the_background_are_no_halo_sources(lowlight_640,
                                                                       monkeypatch):
    """In a dark stack (layers at 8 % exposure) the fill spreads a near edge's depth a few
    pixels over the smooth background beside it, and edge snapping's neighbours are near by
    the same error. Near-side band pixels whose colour, in the slice focused on the near side,
    is within the noise of the far side beside them are not ``supported``: most of them are
    wrongly near."""
    from focusd.pipeline import depth as depthing

    sim, positions, alignment = lowlight_640
    spacing = positions[1] - positions[0]
    by_edges = _edge_geometry(sim.depth_dpt, spacing)[0] < 4
    result = depth_from_focus(sim.frames, positions, transforms=alignment.transforms)
    noise = result.extra["colour_noise"]
    # the simulator's noise at this exposure: 1.6-1.7 levels of sRGB (two renders of one
    # slice that differ by noise only); measured 1.67, 1.82, 1.75
    assert all(1.4 < v < 2.1 for v in noise), noise
    monkeypatch.setattr(depthing, "_indistinct", lambda s, *a: np.zeros(s.shape, bool))
    ungated = depth_from_focus(sim.frames, positions, transforms=alignment.transforms)
    assert np.array_equal(result.depth_dpt, ungated.depth_dpt)  # the depth is the same
    assert not (result.supported & ~ungated.supported).any()
    dropped = ungated.supported & ~result.supported & by_edges
    too_near = (result.depth_dpt - sim.depth_dpt) / spacing > 1
    kept = result.supported & by_edges
    # measured: 79 dropped by the edges, 85 % of them too near, against 16 % of the
    # supported pixels by the edges; 951 -> 884 wrongly near halo sources there
    assert dropped.sum() > 50
    assert too_near[dropped].mean() > 3 * too_near[kept].mean()
    assert 0 < result.extra["edge_indistinct_fraction"] < 0.1


def test_pixels_whose_depth_the_fill_carried_are_no_halo_sources(lowlight_640):
    """A pixel can show detail of its own at its measured peak (``supported``) and still end
    with another depth: where its confidence is low the fill outweighs the measurement and
    carries a neighbour's depth over it. Such pixels are not ``measured``, and halo correction
    does not trust them; in the dark stack nearly all of them are wrong."""
    from focusd.pipeline import envelope

    sim, positions, alignment = lowlight_640
    spacing = positions[1] - positions[0]
    result = depth_from_focus(sim.frames, positions, transforms=alignment.transforms)
    error = (result.depth_dpt - sim.depth_dpt) / spacing
    carried = result.supported & ~result.measured
    kept = result.supported & result.measured
    # measured: 146 such pixels, 92 % of them off by more than a slice (57 % too near),
    # against 3.7 % of the other supported pixels (267, 96 % and 3.4 % before the second
    # fill pass took the plane through each pixel's voters: the fill then moved fewer)
    assert carried.sum() > 100
    assert np.mean(np.abs(error[carried]) > 1) > 0.8
    assert np.mean(np.abs(error[kept]) > 1) < 0.1
    assert 0 < result.extra["carried_fraction"] < 0.5
    trusted = envelope.trusted_pixels(result, 0.0)
    assert not (trusted & carried).any() and (trusted == kept).all()
    # where the fill did not move a pixel's depth, or its measurement outweighs the fill, it is
    # measured: its depth is its raw peak's, within two slices
    raw_index = np.interp(result.raw_depth, np.sort(positions), np.arange(positions.size))
    assert np.all(np.abs(result.sorted_index - raw_index)[~result.measured] > 2)


@pytest.mark.parametrize("scale", [1, 2])
@pytest.mark.parametrize("magnification", [1.03, 1.1])
def test_a_slice_box_is_read_as_the_scan_sees_the_whole_slice(scale, magnification):
    # edge snapping reads a box of a slice (cropped, downscaled, warped); it must match the
    # scan's colour of the whole slice (downscaled, warped) there, at the frame's border too,
    # where a box of the reference may map wholly outside a magnified slice (which sees its
    # own edge there, replicated: an empty crop made OpenCV raise)
    from types import SimpleNamespace

    from focusd.pipeline.depth import _colour_of, _slice_colour_box, _to_reference

    rng = np.random.default_rng(5)
    h, w = 60, 90
    frame = cv2.GaussianBlur(rng.integers(0, 256, (h * scale, w * scale, 3), dtype=np.uint8),
                             (0, 0), 1.0)
    # a nearer slice's breathing about the frame's centre, plus a small shift
    cx, cy = (w - 1) / 2, (h - 1) / 2
    transform = np.array([[magnification, 0.0, cx - magnification * cx - 0.3],
                          [0.0, magnification, cy - magnification * cy + 0.2]])
    plan = SimpleNamespace(h=h, w=w, frames=[frame], transforms=[transform], white=1.0,
                           size=None if scale == 1 else (w, h))
    small = frame if scale == 1 else cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)
    whole = _to_reference(_colour_of(small), transform)
    for y0, y1, x0, x1 in ((10, 30, 20, 50), (0, 15, 70, 90), (45, 60, 0, 25),
                           (0, 2, 88, 90), (58, 60, 0, 2), (58, 60, 88, 90)):
        box = _slice_colour_box(plan, 0, (y0, y1, x0, x1)).astype(int)
        assert box.shape == (y1 - y0, x1 - x0, 3)
        assert np.abs(box - whole[y0:y1, x0:x1]).max() <= 1


def test_edge_snapping_beside_a_sharp_near_edge_with_and_without_positions():
    # the fattening case (near half strongly textured, far half weakly, same palette): the
    # far pixels beside the edge come out near; the snapping moves them back by colour,
    # with lens positions or without (slice units), on colour and on grey stacks
    h, w = 96, 160
    positions = np.linspace(0, 2.0, 9)
    depth = (np.where(np.arange(w)[None, :] < w // 2, 2.0, 0.0) * np.ones((h, 1))).astype(
        np.float32)
    tex = texture(h, w, seed=3)
    tex[:, w // 2:] = 0.5 + 0.3 * (tex[:, w // 2:] - 0.5)
    colour = to_uint8(render(tex, depth, positions), 0.002)
    grey = np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in colour])
    truth = np.interp(depth, positions, np.arange(9))
    far_band = (np.arange(w) >= w // 2) & (np.arange(w) < w // 2 + 12)
    near_band = (np.arange(w) < w // 2) & (np.arange(w) >= w // 2 - 12)
    rest = ~(far_band | near_band)
    for stack in (colour, grey):
        for pos in (positions, None):
            wrong = {}
            for snap in (0, None):
                d = depth_from_focus(stack, pos, window=25, edge_snap=snap)
                off = np.abs(d.sorted_index - truth) > 1
                wrong[snap] = (off[:, far_band].mean(), off[:, near_band].mean(),
                               off[:, rest].mean())
            assert d.extra["edge_snap"] == 12 and 0 < d.extra["edge_band_fraction"] < 0.3
            assert d.units == ("dpt" if pos is not None else "slice_index")
            if pos is not None:
                # measured: far band 14 % wrong -> 0 %; the colours of the weak far texture
                # are a subset of the near one's, so 4 % (colour) and 8 % (grey) of the near
                # band go far: the price, and the reason for the two votes and the reach
                assert wrong[0][0] > 0.1 and wrong[None][0] < 0.02
                assert wrong[None][1] < (0.06 if stack is colour else 0.1)
            else:
                # no fine window without positions: far band 62 % -> 51 %, near band intact
                assert wrong[None][0] < wrong[0][0] - 0.07
                assert wrong[None][1] <= wrong[0][1] + 0.005
            assert wrong[None][2] <= wrong[0][2] + 0.001
    with pytest.raises(StackError, match="edge_snap"):
        depth_from_focus(colour, positions, edge_snap=-1)


class _SerialExecutor:
    """Stands in for the prefetching thread pool: runs each task when submitted."""

    def __init__(self, *args, **kwargs):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def submit(self, fn, *args):
        from concurrent.futures import Future

        future = Future()
        future.set_result(fn(*args))
        return future


def test_prefetching_thread_gives_the_serial_result_and_passes_errors_on(scene, monkeypatch):
    import focusd.pipeline.depth as depth_module

    stack8 = to_uint8(scene["stack"], noise=0.01)
    shuffled = np.random.default_rng(1).permutation(len(stack8))  # unsorted sweep order
    threaded = depth_from_focus(stack8[shuffled], scene["positions"][shuffled])
    with monkeypatch.context() as m:
        m.setattr(depth_module, "ThreadPoolExecutor", _SerialExecutor)
        serial = depth_from_focus(stack8[shuffled], scene["positions"][shuffled])
    for name in ("depth", "confidence", "raw_depth", "peak_measure", "guide"):
        np.testing.assert_array_equal(getattr(threaded, name), getattr(serial, name), name)

    # an error in one slice's measure reaches the caller from the worker thread, and
    # nothing hangs
    calls = []

    def failing_luminance(frame):
        calls.append(1)
        if len(calls) == 4:
            raise StackError("slice 4 could not be read")
        return luminance(frame)

    with monkeypatch.context() as m:
        m.setattr(depth_module, "luminance", failing_luminance)
        with pytest.raises(StackError, match="slice 4"):
            depth_from_focus(stack8, scene["positions"])
    assert len(calls) >= 4


def test_no_pixel_beside_a_clipped_one_counts_as_supported(scene):
    # bright spots that just clip in focus (1.05 x the clipping level, 3 x 3 px) on the
    # textured surface: their rim is the strongest detail near them in every slice, but a
    # clipped value is only a lower bound of its light, so that contrast is no evidence of
    # the focus of the pixels beside it
    tex = scene["tex"].copy()
    spots = [(20, 30), (60, 70), (75, 110)]
    for r, c in spots:
        tex[r - 1:r + 2, c - 1:c + 2] = 1.05
    stack = to_uint8(np.minimum(render(tex, scene["depth"], scene["positions"]), 1.0), 0.01)
    result = depth_from_focus(stack, scene["positions"])
    clipped = (stack.max(axis=-1) >= 254).any(axis=0)
    assert clipped.any()
    beside = cv2.dilate(clipped.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert not result.supported[beside].any()
    away = scene["textured"] & ~(cv2.dilate(clipped.astype(np.uint8), np.ones((9, 9))) > 0)
    assert result.supported[away].mean() > 0.5


def _clipped_record(masks):
    """The scan's record of clipped pixels (``_sorted_measures(clipped_union=...)``) for
    ``masks``, one (H, W) bool per sorted rank."""
    union = np.logical_or.reduce(masks)
    return {"mask": union, "slices": [(rank, np.packbits(m.reshape(-1)))
                                      for rank, m in enumerate(masks) if m.any()]}


def test_a_point_clipped_in_every_slice_confounds_its_reach():
    # three clipped components over a 16-slice sweep whose largest blur is 2 px (blur disc
    # 12.6 px): a 2 x 2 point clipped in every slice at a steady 3-4 px (its growth hidden, as
    # beside an occluder), the same point missing from the last three slices (it stops
    # clipping somewhere: a highlight that only touches the clipping level), and an 8 x 8
    # block clipped everywhere (a bright surface, larger than the blur disc)
    from focusd.pipeline.depth import _highlight_reach

    slices, shape = 16, (48, 64)
    masks = [np.zeros(shape, bool) for _ in range(slices)]
    for rank, m in enumerate(masks):
        m[10:12, 10:12] = True
        if rank % 2:
            m[11, 11] = False
        if rank < slices - 3:
            m[10:12, 40:42] = True
        m[32:40, 28:36] = True
    peak_rank = np.full(shape, 8, np.uint16)
    found = _highlight_reach(_clipped_record(masks), peak_rank, 9, 2.0, slices=slices)
    assert found is not None
    zone, cores = found
    assert cores == []  # no slice shows the point's focus
    reach = 9 // 2 + 2
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    within = np.hypot(yy - 10.5, xx - 10.5) <= reach
    assert zone[within].all()
    assert not zone[np.hypot(yy - 10.5, xx - 10.5) > reach + 2].any()
    # without the point clipped everywhere, nothing is confounded
    for m in masks:
        m[10:12, 10:12] = False
    assert _highlight_reach(_clipped_record(masks), peak_rank, 9, 2.0, slices=slices) is None


@pytest.mark.skipif(not (INDEPENDENT / "highlights-small").is_dir(),
                    reason="needs the shared independent scenes")
def test_a_point_light_at_an_occluders_edge_takes_its_planes_depth():
    # the independent render's point light on the far plane (0.33 dpt) at the edge of a card
    # (1.43 dpt): clipped in all 16 slices at 2-6 px (part of its glow behind the card),
    # it measured 1.9 dpt, and the composite showed it as a bright smear over the card's rim
    from focusd.pipeline.process import PreparedStack
    from focusd.pipeline.stack import read_stack

    root = INDEPENDENT / "highlights-small"
    truth = np.load(root / "truth" / "depth_dpt.npy")
    spacing = json.loads((root / "truth" / "truth.json").read_text())["slice_spacing_dpt"]
    result = PreparedStack(read_stack(root / "stack")).depth  # aligned as focusd composite does
    point = (slice(127, 131), slice(68, 71))
    assert np.all(truth[point] < 0.4)
    assert np.abs(result.depth_dpt[point] - truth[point]).max() <= 1.5 * spacing
    assert not result.supported[point].any()


def test_pixels_without_detail_in_any_slice_take_their_depth_from_the_fill():
    # a flat plane (1 dpt) whose left half is dark texture, with a black patch in it and a
    # bright blob at the patch's edge: the black pixels show nothing of their own in any
    # slice (their neighbourhood varies less than a dark textured pixel's does at its most
    # defocused), and their focus curves are the blob's defocused glow spreading into their
    # windows, which peaks away from the plane's focus
    h, w = 96, 128
    tex = texture(h, w, seed=3)
    tex[:, : w // 2] *= 0.25
    yy, xx = np.mgrid[0:h, 0:w]
    black = (np.abs(yy - 48) < 8) & (np.abs(xx - 32) < 12)
    tex[black] = 0.0
    blob = (yy - 48) ** 2 + (xx - 41) ** 2 <= 4
    tex[blob] = 0.9
    positions = np.linspace(0.0, 3.0, 12)
    depth = np.full((h, w), 1.0, np.float32)
    result = depth_from_focus(to_uint8(render(tex, depth, positions), 0.004), positions)
    patch = black & ~(cv2.dilate(blob.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0)
    off = np.abs(result.depth_dpt - depth) / (positions[1] - positions[0])
    # (before the rule: mean 0.25 slices, 11 % off by more than one, at most 1.57)
    assert off[patch].mean() < 0.2
    assert np.mean(off[patch] > 1.0) < 0.02
    assert np.mean(result.confidence[patch] == 0) > 0.3
    assert np.mean(result.confidence[~black] == 0) < 0.02
    assert result.extra["featureless_fraction"] <= black.mean()


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("shape", [(37, 53), (37, 53, 1), (37, 53, 3), (37, 53, 4)])
def test_clipped_mask_is_any_colour_channel_at_the_top(dtype, shape):
    from focusd.pipeline.depth import clipped_mask

    top = np.iinfo(dtype).max
    rng = np.random.default_rng(7)
    frame = (rng.random(shape) * top * 1.01).clip(0, top).astype(dtype)
    level = np.floor(top * 0.995)
    colour = frame if frame.ndim == 2 else frame[..., :3]
    expected = colour >= level if colour.ndim == 2 else (colour >= level).any(axis=-1)
    np.testing.assert_array_equal(clipped_mask(frame), expected)
    assert clipped_mask(np.zeros(shape, dtype)) is None


def _spot_areas(focus, slices, seed, *, radius=0.8, blur_per_rank=0.15):
    """Clipped pixel counts by sorted rank of a spot of ``radius`` px focused at rank ``focus``
    (thin lens: blur radius linear in the rank's distance), give or take a pixel of noise."""
    rng = np.random.default_rng(seed)
    ranks = np.arange(slices)
    area = np.pi * (radius + blur_per_rank * np.abs(ranks - focus)) ** 2
    return np.maximum(np.rint(area + rng.integers(-1, 2, slices)), 1.0)


def test_a_blooming_highlights_focus_is_the_vertex_of_its_clipped_areas():
    # counts of 2-9 px, noisy by a pixel: the slices within noise of the smallest count
    # stretch over a third of the sweep, and from a focus near an end they reach inward
    from focusd.pipeline.depth import _clipped_area_foci

    def _clipped_area_focus(areas):
        return int(_clipped_area_foci(areas[:, None])[0])

    slices = 16
    errors = []
    for focus in (0.0, 0.7, 2.5, 7.3, 12.0, 15.0):
        for seed in range(20):
            errors.append(abs(_clipped_area_focus(_spot_areas(focus, slices, seed)) - focus))
    errors = np.array(errors)
    # (the middle of the slices within noise of the smallest count: mean 0.7, up to 2)
    assert errors.mean() < 0.5 and errors.max() <= 1.5, (errors.mean(), errors.max())
    # a flat count says nothing: the middle of the slices where it clips
    flat = np.zeros(slices)
    flat[2:13] = 4
    assert _clipped_area_focus(flat) == 7
    # slices where the spot does not clip (behind an occluder, or dimmed) are left out
    areas = _spot_areas(0.7, slices, 0)
    areas[11:] = 0
    assert _clipped_area_focus(areas) <= 2
    # many highlights at once (more than one chunk of them) give each its own answer
    columns = [_spot_areas(f, slices, 3) for f in (0.0, 7.3, 15.0)] + [flat]
    together = _clipped_area_foci(np.tile(np.stack(columns, axis=1), (1, 70)))
    np.testing.assert_array_equal(together, [_clipped_area_focus(c) for c in columns] * 70)


def test_a_highlight_clipped_in_two_slices_is_in_focus_where_its_area_is_smaller():
    # two counts fit any valley, so there is no vertex to fit; its vertex lies on the smaller
    # count's side. (The middle of the two, the later one, was taken: every point light of
    # highlights-small thinned to 2 slices got its focus in the slice it is blurred most in.)
    from focusd.pipeline.depth import _clipped_area_foci

    def focus(*counts):
        return int(_clipped_area_foci(np.array(counts, np.float64)[:, None])[0])

    assert focus(7, 14) == 0
    assert focus(14, 7) == 1
    # within the bloom test's noise of each other: no side, the middle of the two as before
    assert focus(7, 8) == 1
    # a slice where it does not clip is left out; one clipping slice is its own focus
    assert focus(0, 7, 14) == 1
    assert focus(0, 14, 7) == 2
    assert focus(0, 5, 0) == 1


def test_bloom_cores_are_each_lights_clipped_pixels_at_its_focus():
    # blooming point lights (clipped radius 1 + 0.5 |rank - focus| px) at known foci: each core
    # is that light's clipped pixels in the slice of its focus, dilated by a pixel, and no
    # other light's (the cores are cut from each light's own box)
    from focusd.pipeline.depth import _highlight_reach

    slices, shape = 16, (64, 96)
    lights = [((16, 20), 3.0), ((20, 70), 12.0), ((48, 45), 7.0)]
    masks = []
    for rank in range(slices):
        m = np.zeros(shape, np.uint8)
        for (y, x), focus in lights:
            cv2.circle(m, (x, y), int(round(1 + 0.5 * abs(rank - focus))), 1, -1)
        masks.append(m > 0)
    # each light sits on a surface at its own focus (the ring around it measures that)
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    nearest = np.argmin([np.hypot(yy - y, xx - x) for (y, x), _ in lights], axis=0)
    peak_rank = np.array([round(f) for _, f in lights], np.uint16)[nearest]
    zone, cores = _highlight_reach(_clipped_record(masks), peak_rank, 9, 4.0, slices=slices)
    assert len(cores) == len(lights)
    for ((y, x), focus), (pixels, rank) in zip(sorted(lights), sorted(cores, key=lambda c: (
            c[0][0].min(), c[0][1].min())), strict=True):
        assert abs(rank - focus) <= 1
        own = np.zeros(shape, np.uint8)
        cv2.circle(own, (x, y), int(round(1 + 0.5 * abs(rank - focus))), 1, -1)
        expected = cv2.dilate(own & masks[rank].astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        got = np.zeros(shape, bool)
        got[pixels] = True
        np.testing.assert_array_equal(got, expected)
        assert zone[pixels].all()


def test_a_blooms_reach_is_judged_in_the_slice_of_each_pixels_peak():
    # one light blooming about its focus (sorted rank 3 of 16, clipped radius 1 + 0.5 |rank -
    # 3| px), a sweep whose largest blur is 4 px and a 9 px window: a pixel 8 px from it lies
    # within the whole reach (the window's half-width and the largest blur beyond the union
    # of its clipped pixels), but the light's glow reaches its window only in the slices
    # focused well away from the light's focus
    from focusd.pipeline.depth import _highlight_reach

    slices, shape, centre, focus = 16, (64, 64), (32, 32), 3
    masks = []
    for rank in range(slices):
        m = np.zeros(shape, np.uint8)
        cv2.circle(m, centre[::-1], int(round(1 + 0.5 * abs(rank - focus))), 1, -1)
        masks.append(m > 0)
    x_sorted = np.linspace(0.0, 1.5, slices)
    pixel = (centre[0], centre[1] + 8)
    whole, cores = _highlight_reach(_clipped_record(masks), np.full(shape, focus, np.uint16),
                                    9, 4.0, slices=slices)
    assert [rank for _, rank in cores] == [focus]
    assert whole[pixel]
    for peak, reached in ((focus, False), (focus + 1, False), (slices - 1, True)):
        # glow 4 px x |x_peak - x_focus| / 1.5 dpt beyond the core (radius 1, dilated by a
        # pixel: the pixel is 6 px beyond it), plus the window's half-width and a pixel: 5 px
        # at the light's own focus, 5.27 a slice away, 8.2 at the sweep's end
        zone, _ = _highlight_reach(_clipped_record(masks), np.full(shape, focus, np.uint16), 9,
                                   4.0, slices=slices, x_sorted=x_sorted,
                                   focus_rank=np.full(shape, peak, np.uint16))
        assert zone[pixel] == reached, peak
        assert not (zone & ~whole).any()  # never beyond the whole reach
        assert zone[centre]  # the light itself, always


def test_a_blooms_focus_is_not_where_its_glow_has_faded():
    # counts 11, 24, 23, 5 over four slices, seen to grow from the farthest: past its largest
    # count the glow dims below the clipping level, and the valley's vertex (the fewest, 5 px
    # in the nearest slice, where it is blurred most) is no focus; the smallest count before
    # the largest one is. A valley whose vertex lies before its largest count is kept.
    from focusd.pipeline.depth import _clipped_area_foci, _unfaded_foci

    hill = np.array([11, 24, 23, 5], np.float64)[:, None]
    assert _clipped_area_foci(hill)[0] == 3
    assert _unfaded_foci(hill, [0], [0])[0] == 0
    valley = np.array([20, 10, 5, 10, 20], np.float64)[:, None]
    assert _unfaded_foci(valley, [0], [2])[0] == _clipped_area_foci(valley)[0] == 2
    # two blooms at once, each by its own counts
    both = np.concatenate([hill, np.array([[3], [24], [23], [26]], np.float64)], axis=1)
    np.testing.assert_array_equal(_unfaded_foci(both, [0, 1], [0, 0]), [0, 0])


def test_a_blooms_reach_includes_the_derivative_stencils_pixel_beyond_its_glow():
    # a light that hardly grows (clipped radius 1 at its focus, rank 0, and 2 elsewhere), a
    # largest blur of 4 px and a 9 px window: in the nearest slice its glow reaches 4 px past
    # its core (radius 2 once dilated), and the measure reads it from the window's half-width
    # and the 3x3 stencil's pixel beyond: 11 px from its centre. The zone was cut a pixel short
    # there (at the union of its clipped pixels dilated by the half-width and the blur alone).
    from focusd.pipeline.depth import _highlight_reach

    slices, shape, centre = 16, (64, 64), (32, 32)
    masks = []
    for rank in range(slices):
        m = np.zeros(shape, np.uint8)
        cv2.circle(m, centre[::-1], 1 if rank == 0 else 2, 1, -1)
        masks.append(m > 0)
    zone, cores = _highlight_reach(_clipped_record(masks), np.zeros(shape, np.uint16), 9, 4.0,
                                   slices=slices, x_sorted=np.linspace(0.0, 1.5, slices),
                                   focus_rank=np.full(shape, slices - 1, np.uint16))
    assert [rank for _, rank in cores] == [0]
    assert zone[centre[0], centre[1] + 11]
    assert not zone[centre[0], centre[1] + 12]


def test_a_point_is_told_from_a_surface_by_the_largest_blur_a_light_can_show_in_the_sweep():
    # a light of 13 clipped pixels in both slices of a 2-slice sweep, the sweep's largest blur
    # 1.25 px: larger than that blur's disc (4.9 px), so where the sweep reaches infinity it is
    # a bright surface clipping where it is sharp, and confounds nothing. Where the sweep stops
    # at 1 dpt a light beyond it shows up to 1.25 x 2 / 1 = 2.5 px of blur, a disc of 19.6 px:
    # it may be a point light clipped in every slice (highlights-small thinned to 2 slices, its
    # lights at 0.33 dpt), which confounds its whole reach
    from focusd.pipeline.depth import _highlight_reach

    shape, centre = (48, 48), (24, 24)
    m = np.zeros(shape, np.uint8)
    cv2.circle(m, centre[::-1], 2, 1, -1)
    assert (m > 0).sum() == 13
    masks = [m > 0, m > 0]
    options = {"slices": 2, "focus_rank": np.ones(shape, np.uint16)}
    short = _highlight_reach(_clipped_record(masks), np.zeros(shape, np.uint16), 5, 1.25,
                             x_sorted=np.array([1.0, 2.0]), **options)
    assert short is not None
    zone, cores = short
    assert cores == [] and zone[centre] and zone[centre[0], centre[1] + 6]
    assert _highlight_reach(_clipped_record(masks), np.zeros(shape, np.uint16), 5, 1.25,
                            x_sorted=np.array([0.0, 1.0]), **options) is None


def test_a_bloom_in_focus_at_the_far_end_of_a_sweep_short_of_infinity_glows_as_from_infinity():
    # a light blooming from the farthest slice (sorted rank 0; clipped radius 1 + 0.5 rank px)
    # of a sweep whose largest blur is 4 px over its 1.5 dpt: focused on that slice it would
    # show 4 px of blur in the nearest one, but its clipped area is smallest there wherever
    # beyond it the light lies, and from infinity it shows 4 px x 2.5 / 1.5 = 6.7 px. A pixel
    # 12 px from it (10 px beyond the core: its radius 1, dilated by a pixel), peaking in the
    # nearest slice, is reached (6.7 + the window's half-width and a pixel = 11.7) where the
    # sweep stops at 1 dpt, and not where it reaches infinity (4 + 5 = 9)
    from focusd.pipeline.depth import _highlight_reach

    slices, shape, centre = 16, (64, 64), (32, 32)
    masks = []
    for rank in range(slices):
        m = np.zeros(shape, np.uint8)
        cv2.circle(m, centre[::-1], int(round(1 + 0.5 * rank)), 1, -1)
        masks.append(m > 0)
    pixel = (centre[0], centre[1] + 12)
    for x_sorted, reached in ((np.linspace(1.0, 2.5, slices), True),
                              (np.linspace(0.0, 1.5, slices), False)):
        zone, cores = _highlight_reach(_clipped_record(masks), np.zeros(shape, np.uint16), 9,
                                       4.0, slices=slices, x_sorted=x_sorted,
                                       focus_rank=np.full(shape, slices - 1, np.uint16))
        assert [rank for _, rank in cores] == [0]
        assert zone[pixel] == reached, x_sorted[0]
        # peaking in the light's own slice it is reached neither way (from infinity the glow
        # there is 4 px x 1.0 / 1.5 = 2.7 px, plus 5)
        zone, _ = _highlight_reach(_clipped_record(masks), np.zeros(shape, np.uint16), 9, 4.0,
                                   slices=slices, x_sorted=x_sorted,
                                   focus_rank=np.zeros(shape, np.uint16))
        assert not zone[pixel]


def test_a_bright_neighbours_glow_does_not_decide_a_dark_pixels_focus(monkeypatch):
    # A dark, weakly textured surface with a bright stripe on it, in focus at slice 7 of 10;
    # noise even in encoded values (an sRGB camera's). In the slices focused far from it the
    # stripe's defocused glow brightens the dark pixels beside it, and in linear light their
    # noise with it: without the noise levelling that noise, not their detail, has the peak,
    # at the sweep's end. Levelled, the pixels beside the stripe are measured as well as
    # those far from it (weak detail in noise: neither is exact).
    from focusd.pipeline import depth as depthing

    h, w, k = 64, 160, 7
    positions = np.linspace(0.0, 5.4, 10)
    tex = 0.06 + 0.15 * (texture(h, w, seed=4) - 0.5)
    stripe = (np.arange(w) >= 70) & (np.arange(w) < 90)
    tex[:, stripe] = 0.95
    depth = np.full((h, w), positions[k], np.float32)
    stack8 = to_uint8(render(np.clip(tex, 0, 1), depth, positions), 0.02)
    beside = np.zeros(w, bool)
    beside[54:68] = beside[92:106] = True
    far = np.arange(w) < 40

    def peaks():
        index = np.interp(depth_from_focus(stack8, positions).raw_depth, positions,
                          np.arange(positions.size))
        return index[:, beside], index[:, far]

    at_beside, at_far = peaks()
    assert np.mean(at_beside < 0.5) < 0.1  # hardly any peak at the sweep's end
    assert abs(np.median(at_beside) - k) <= abs(np.median(at_far) - k) + 0.5
    monkeypatch.setattr(depthing, "_noise_levelling", lambda plan, ends=None: None)
    plain_beside, _ = peaks()
    assert np.mean(plain_beside < 0.5) > 0.5  # the glow's noise wins without the levelling


def test_a_weak_peak_of_a_pixel_some_slices_do_not_see_weighs_nothing_in_the_fill():
    """A region the colour guide encloses keeps its own weak peaks through the fill (the
    floor weight outvotes what leaks across its outline); at pixels whose curve some slices
    did not sample, a weak peak is no estimate, and they take their surroundings' depth."""
    from focusd.pipeline.depth import _regularize, _truncated_curves

    h, w = 64, 96
    guide = np.full((h, w), 0.6, np.float32)
    guide[20:44, 0:24] = 0.1  # a dark patch at the left border, its outline a strong edge
    patch = guide < 0.3
    raw = np.where(patch, np.float32(0.5), np.float32(2.0)).astype(np.float32)
    confidence = np.where(patch, np.float32(0.06), np.float32(0.9)).astype(np.float32)
    options = {"smoothness": 400.0, "sigma_color": 0.02, "min_weight_confidence": 0.2}

    kept = _regularize(raw, confidence, guide, "fgs", **options)
    assert np.median(kept[patch]) < 1.0  # the floor keeps the patch's own peaks

    # the slices of ranks 10-15 do not see the 30 px border: lo 0, hi 9 there
    lo = np.zeros((h, w), np.float32)
    hi = np.full((h, w), 15.0, np.float32)
    hi[:, :30] = 9.0
    truncated = _truncated_curves((lo, hi), 16, confidence, 0.2)
    assert np.array_equal(truncated, patch)  # unseen by some slices, and a weak peak
    filled = _regularize(raw, confidence, guide, "fgs", **options, unweighted=truncated)
    np.testing.assert_allclose(filled[patch], 2.0, atol=0.05)
    np.testing.assert_allclose(filled[~patch], kept[~patch], atol=0.02)
    # a pixel every slice sees, or one with a clear peak, keeps its weight
    assert _truncated_curves((lo, np.full((h, w), 15.0, np.float32)), 16, confidence,
                             0.2) is None
    assert _truncated_curves((lo, hi), 16, np.full((h, w), 0.5, np.float32), 0.2) is None


def _spot_on_texture(h: int = 96, w: int = 96, seed: int = 5) -> np.ndarray:
    """(h, w) float32 linear light: a faint texture on a dark surface, a bright spot (3 px
    radius, 0.95) in the middle."""
    rng = np.random.default_rng(seed)
    light = 0.05 + 0.006 * cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32),
                                            (0, 0), 0.8)
    yy, xx = np.mgrid[:h, :w]
    light[np.hypot(yy - h // 2, xx - w // 2) <= 3.0] = 0.95
    return light.astype(np.float32)


def test_a_slice_that_is_its_neighbour_blurred_hands_its_peaks_to_the_neighbour():
    """The relative-blur test of :class:`depth._DefocusedPeaks` recovers which of two slices
    is the other defocused: a peak in the blurred one moves to the sharp one (with the
    sharp one's measure), along a run of ever more blurred slices to its start; a peak in
    the sharp one stands, and noise alone decides nothing."""
    from focusd.pipeline.depth import _DefocusedPeaks

    rng = np.random.default_rng(1)
    sharp = _spot_on_texture()
    sharp[:, :24] = 0.05  # a flat strip: noise only

    def blurred(radius):
        return cv2.filter2D(sharp, -1, disc_kernel(radius), borderType=cv2.BORDER_REFLECT)

    def noisy(light):
        return (light + rng.normal(0, 0.001, light.shape)).astype(np.float32)

    views = {"sharp": noisy(sharp), "blurred": noisy(blurred(4.0))}
    # a run of three on a detailed texture, each step adding a 2 px disc (in quadrature; the
    # spot's faint texture is gone after the first blur, and two flat views tell nothing)
    detail = texture(96, 96, seed=2).mean(axis=2).astype(np.float32)
    for name, radius in (("detail", 0.0), ("detail blurred", 2.0),
                         ("detail more blurred", 2.0 * math.sqrt(2.0))):
        views[name] = noisy(cv2.filter2D(detail, -1, disc_kernel(radius),
                                         borderType=cv2.BORDER_REFLECT))
    everywhere = np.full(sharp.shape, 255, np.uint8)
    nowhere = np.zeros(sharp.shape, np.uint8)
    structure = np.zeros(sharp.shape, bool)
    structure[:, 32:] = True

    def run(names, peaks, sigma_px=2.0):
        """The test after slices ``names`` in sorted order, ``peaks[k]`` whether slice k
        took every pixel's peak; each slice's measure is its rank + 10."""
        test = _DefocusedPeaks(*sharp.shape, sigma_px=sigma_px, window=9)
        for k, (name, peak) in enumerate(zip(names, peaks, strict=True)):
            test.update(views[name], np.full(sharp.shape, 10.0 + k, np.float32),
                        everywhere if peak else nowhere)
        return test.moved > 0, test.target, test.target_measure

    # the peak went to the blurred slice: it moves back to the sharp one, with its measure
    moved, target, measure = run(["sharp", "blurred"], [True, True])
    assert np.mean(moved[structure] & (target[structure] == 0)) > 0.9
    assert np.all(measure[moved] == 10.0)
    # the peak stayed on the blurred slice, the sharp one comes next: it moves ahead
    moved, target, measure = run(["blurred", "sharp"], [True, False])
    assert np.mean(moved[structure] & (target[structure] == 1)) > 0.9
    assert np.all(measure[moved] == 11.0)
    # along a run of ever more blurred slices, to its start (either way round)
    run_of_three = ["detail", "detail blurred", "detail more blurred"]
    moved, target, _ = run(run_of_three, [True, True, True], sigma_px=1.0)
    assert np.mean(moved & (target == 0)) > 0.9
    moved, target, _ = run(run_of_three[::-1], [True, False, False], sigma_px=1.0)
    assert np.mean(moved & (target == 2)) > 0.9
    # peaks on the sharp slice stand, either way round
    assert np.mean(run(["blurred", "sharp"], [True, True])[0]) < 0.02
    assert np.mean(run(["sharp", "blurred"], [True, False])[0]) < 0.02
    # in the flat strip the two differ by noise only
    assert np.mean(run(["sharp", "blurred"], [True, True])[0][:, 4:20]) < 0.05
    # two views of the same picture, differing by noise: no peak moves
    views["again"] = noisy(sharp)
    assert np.mean(run(["sharp", "again"], [True, True])[0]) < 0.02


def test_a_bright_spots_defocused_ring_does_not_take_the_depth(monkeypatch):
    """A faint texture in focus at the sweep's far end, a bright spot on it, four slices a
    large blur step apart: in the nearer slices the spot's defocused disc reaches into the
    windows of dark pixels around it, whose own detail is faint, and its rim wins their
    measure there. Those peaks are in slices that are the far slice blurred: the depth test
    hands them back (the truth is the far slice everywhere)."""
    from focusd.pipeline import depth as depthing

    light = _spot_on_texture(128, 128, seed=3)
    rng = np.random.default_rng(4)
    frames = []
    for k in range(4):
        kernel = disc_kernel(2.5 * k)
        frame = cv2.filter2D(light, -1, kernel, borderType=cv2.BORDER_REFLECT)
        frames.append(np.clip(frame + rng.normal(0, 0.002, frame.shape), 0, 1))
    frames = np.stack(frames).astype(np.float32)
    positions = [0.5, 1.0, 1.5, 2.0]
    r = np.hypot(*(np.mgrid[:128, :128] - 64))
    ring = (r > 8) & (r < 16)

    def false_peaks():
        d = depth_from_focus(frames, positions, max_blur_px=7.5, color="linear")
        return int(np.count_nonzero(ring & (d.raw_depth >= 1.25))), d

    with_test, d = false_peaks()
    assert d.extra["defocused_peak_fraction"] > 0
    monkeypatch.setattr(depthing, "_defocused_peaks", lambda plan: None)
    without, plain = false_peaks()
    assert "defocused_peak_fraction" not in plain.extra
    assert without > 100 and with_test < 0.5 * without, (with_test, without)
    # a sweep whose steps blur by less than half a pixel is not tested
    monkeypatch.undo()
    dense = depth_from_focus(frames, positions, max_blur_px=1.2, color="linear")
    assert "defocused_peak_fraction" not in dense.extra


def test_the_relative_blur_test_counts_past_255_slices():
    """A macro rail may sweep hundreds of slices: the test's ranks are the scan's (uint16)."""
    from focusd.pipeline.depth import _DefocusedPeaks

    rng = np.random.default_rng(0)
    test = _DefocusedPeaks(16, 16, sigma_px=1.0, window=3)
    everywhere = np.full((16, 16), 255, np.uint8)
    for k in range(300):
        test.update(rng.random((16, 16)).astype(np.float32), np.full((16, 16), k, np.float32),
                    everywhere)
    stands = test.moved == 0
    assert stands.any()
    assert np.all(test.target[stands] == 299) and np.all(test.target_measure[stands] == 299)


def _ramp_voters(h: int = 64, w: int = 160, seed: int = 3):
    """A plane receding left to right (depth 3.0 -> 1.0 dpt), its confident voters thinning
    out towards the left (every 8th pixel at the left, every pixel at the right), the
    rest weak: (raw, confidence, true depth, flat guide)."""
    rng = np.random.default_rng(seed)
    truth = np.broadcast_to(np.linspace(3.0, 1.0, w, dtype=np.float32)[None], (h, w)).copy()
    density = np.linspace(0.125, 1.0, w)[None]
    confident = rng.random((h, w)) < density
    raw = np.where(confident, truth, np.float32(2.0)).astype(np.float32)
    confidence = np.where(confident, np.float32(0.9), np.float32(0.05)).astype(np.float32)
    return raw, confidence, truth, np.full((h, w), 0.5, np.float32)


FILL = {"smoothness": 2000.0, "sigma_color": 0.02, "min_weight_confidence": 0.2}


def test_the_planar_fill_recovers_a_ramp_that_the_mean_of_one_sided_voters_biases():
    """The fill's mean of the voters around a weak pixel errs by the ramp's slope times the
    voters' offset, which grows where they thin out; the plane through them does not."""
    from focusd.pipeline.depth import _regularize

    raw, confidence, truth, guide = _ramp_voters()
    weak = confidence < 0.2
    mean = _regularize(raw, confidence, guide, "fgs", **FILL)
    plane = _regularize(raw, confidence, guide, "fgs", **FILL, planar=(None, 0.1))
    mean_err = np.sqrt(np.mean((mean - truth)[weak] ** 2))
    plane_err = np.sqrt(np.mean((plane - truth)[weak] ** 2))
    assert plane_err < 0.5 * mean_err, (plane_err, mean_err)
    assert plane_err < 0.05  # dpt, on a ramp of 2 dpt over 160 px
    # its confident voters are its own measurements either way
    np.testing.assert_allclose(plane[~weak], truth[~weak], atol=0.02)


def test_the_planar_fill_keeps_the_mean_at_a_step_and_where_a_pixel_has_no_evidence():
    """Voters that hold two surfaces do not lie within a slice of one plane: a plane through
    that step would carry each side towards the other, so the mean is kept. Pixels marked
    ``flat`` (no evidence of their own) keep the mean too."""
    from focusd.pipeline.depth import _regularize

    h, w = 64, 96
    guide = np.full((h, w), 0.5, np.float32)
    truth = np.where(np.arange(w)[None] < w // 2, np.float32(3.0), np.float32(1.0))
    truth = np.broadcast_to(truth, (h, w)).astype(np.float32)
    rng = np.random.default_rng(1)
    confident = rng.random((h, w)) < 0.3
    raw = np.where(confident, truth, np.float32(2.0)).astype(np.float32)
    confidence = np.where(confident, np.float32(0.9), np.float32(0.05)).astype(np.float32)
    mean = _regularize(raw, confidence, guide, "fgs", **FILL)
    plane = _regularize(raw, confidence, guide, "fgs", **FILL, planar=(None, 0.1))
    band = np.zeros((h, w), bool)
    band[:, w // 2 - 12: w // 2 + 12] = True  # voters of both surfaces within reach
    np.testing.assert_allclose(plane[band], mean[band], atol=1e-5)

    raw, confidence, truth, guide = _ramp_voters()
    flat = np.zeros(raw.shape, bool)
    flat[:, :20] = True
    mean = _regularize(raw, confidence, guide, "fgs", **FILL)
    plane = _regularize(raw, confidence, guide, "fgs", **FILL, planar=(flat, 0.1))
    np.testing.assert_array_equal(plane[flat], mean[flat])
    assert np.abs(plane - mean)[~flat].max() > 0.05  # elsewhere the plane moved them


@settings(max_examples=25, deadline=None)
@given(st.floats(0.2, 20.0), st.integers(0, 2**16))
def test_the_planar_fill_of_a_constant_depth_is_that_depth(depth, seed):
    """No voter arrangement makes a slope out of one depth (the moments' float32 holds)."""
    from focusd.pipeline.depth import _regularize

    rng = np.random.default_rng(seed)
    h, w = 40, 56
    confidence = np.where(rng.random((h, w)) < 0.2, np.float32(0.9),
                          np.float32(0.01)).astype(np.float32)
    raw = np.full((h, w), np.float32(depth), np.float32)
    guide = rng.random((h, w)).astype(np.float32)
    plane = _regularize(raw, confidence, guide, "fgs", **FILL, planar=(None, 0.05))
    np.testing.assert_allclose(plane, depth, rtol=1e-4)
