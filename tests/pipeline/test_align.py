"""Alignment recovers known shifts and thin-lens focus breathing; calibration round trips."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.pipeline.align import (
    ScaleCalibration,
    align_stack,
    coverage_rank,
    fit_scale_calibration,
    load_calibration,
    predicted_scales,
    reference_slice,
    save_calibration,
)
from focusd.pipeline.errors import StackError

H, W = 180, 240
PAD = 40
SUPERSAMPLE = 4
FOCAL_MM = 4.74

STACKS = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "stacks"


def disc_kernel(radius: float) -> np.ndarray:
    if radius < 0.25:
        return np.ones((1, 1), np.float32)
    n = int(np.ceil(radius)) + 1
    g = (np.arange(-n * 8, (n + 1) * 8) + 0.5) / 8 - 0.5
    xx, yy = np.meshgrid(g, g)
    k = (xx**2 + yy**2 <= radius**2).astype(np.float32).reshape(2 * n + 1, 8, 2 * n + 1, 8)
    k = k.mean(axis=(1, 3))
    return (k / k.sum()).astype(np.float32)


@pytest.fixture(scope="module")
def scene() -> np.ndarray:
    """A smooth random colour texture at SUPERSAMPLE x the slice resolution, with a margin."""
    rng = np.random.default_rng(0)
    hs, ws = (H + 2 * PAD) * SUPERSAMPLE, (W + 2 * PAD) * SUPERSAMPLE
    img = np.zeros((hs // 2, ws // 2, 3), np.float32)
    for s in (1, 2, 4, 8):
        n = rng.standard_normal((hs // (2 * s) + 2, ws // (2 * s) + 2, 3)).astype(np.float32)
        img += cv2.resize(n, (ws // 2 + 2 * s, hs // 2 + 2 * s),
                          interpolation=cv2.INTER_CUBIC)[s:s + hs // 2, s:s + ws // 2] * s**0.3
    img = np.clip(0.5 + 0.15 * (img - img.mean()) / img.std(), 0, 1)
    return cv2.resize(img, (ws, hs), interpolation=cv2.INTER_CUBIC)


def view(scene, *, scale=1.0, shift=(0.0, 0.0), angle=0.0, blur=0.0) -> np.ndarray:
    """Slice whose pixel x shows reference pixel (x - c - shift) / scale + c (rotated).

    Rendered at SUPERSAMPLE x and area-averaged like a sensor, defocused by a disc on a
    canvas larger than the frame (the scene goes on beyond the frame's edges), then cropped.
    """
    m = 24  # canvas margin, > the largest blur radius
    wc, hc = W + 2 * m, H + 2 * m
    c = np.array([(W - 1) / 2, (H - 1) / 2]) + m
    ca, sa = np.cos(angle), np.sin(angle)
    a = scale * np.array([[ca, -sa], [sa, ca]])  # reference -> slice, about c
    ref_to_slice = np.eye(3)
    ref_to_slice[:2, :2] = a
    ref_to_slice[:2, 2] = c + np.asarray(shift) - a @ c
    k = SUPERSAMPLE
    lo_from_hi = np.array([[1 / k, 0, 0.5 / k - 0.5], [0, 1 / k, 0.5 / k - 0.5], [0, 0, 1]])
    ref_to_scene = np.array([[1, 0, PAD - m], [0, 1, PAD - m], [0, 0, 1.0]])
    mat = np.linalg.inv(lo_from_hi) @ ref_to_scene @ np.linalg.inv(ref_to_slice) @ lo_from_hi
    hi = cv2.warpAffine(scene, mat[:2], (wc * k, hc * k),
                        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                        borderMode=cv2.BORDER_REFLECT)
    img = cv2.resize(hi, (wc, hc), interpolation=cv2.INTER_AREA)
    if blur:
        img = cv2.filter2D(img, -1, disc_kernel(blur), borderType=cv2.BORDER_REFLECT)
    return np.ascontiguousarray(img[m:m + H, m:m + W])


def as_dtype(stack: np.ndarray, dtype) -> np.ndarray:
    stack = np.clip(stack, 0, 1)
    if dtype == np.float32:
        return stack.astype(np.float32)
    top = np.iinfo(dtype).max
    return (stack * top + 0.5).astype(dtype)


def breathing_stack(scene, positions, *, blur_per_slice=0.8, focused=3):
    scales = predicted_scales(positions, FOCAL_MM, reference_slice(positions))
    return np.stack([view(scene, scale=s, blur=blur_per_slice * abs(i - focused))
                     for i, s in enumerate(scales)]), scales


def test_recovers_known_subpixel_shifts(scene):
    rng = np.random.default_rng(1)
    shifts = np.cumsum(rng.uniform(-1.5, 1.5, (8, 2)), axis=0)
    positions = np.linspace(0.0, 7.0, 8)
    shifts -= shifts[4]  # slice 4, the middle of the sweep, is the reference
    stack = as_dtype(np.stack([view(scene, shift=shifts[i], blur=0.7 * abs(i - 4))
                               for i in range(8)]), np.uint8)
    aligned, result = align_stack(stack, positions)
    assert result.model == "translation"
    assert result.reference_index == 4
    err = np.abs(result.transforms[:, :, 2] - shifts).max()
    assert err < 0.1, err
    np.testing.assert_allclose(result.transforms[:, :, :2], np.tile(np.eye(2), (8, 1, 1)))
    assert result.residual_after < 0.5 * result.residual_before
    # Aligned slices agree with the reference far better than the raw ones.
    inner = (slice(20, -20), slice(20, -20))  # slices 3 and 5 have equal blur
    before = np.abs(stack[3].astype(float) - stack[5])[inner].mean()
    after = np.abs(aligned[3].astype(float) - aligned[5])[inner].mean()
    assert after < 0.5 * before, (after, before)


def test_recovers_thin_lens_breathing_scale(scene):
    positions = np.linspace(0.0, 7.0, 8)
    stack, scales = breathing_stack(scene, positions)
    _, result = align_stack(as_dtype(stack, np.uint16), positions)
    assert result.model == "scale+translation"
    rel = np.abs(result.scales / scales - 1).max()
    assert rel < 5e-4, rel
    assert result.scale_source == "registration"
    # The breathing is about the image centre: no net shift there.
    centre = np.array([(W - 1) / 2, (H - 1) / 2, 1.0])
    moved = result.transforms @ centre - centre[:2]
    assert np.abs(moved).max() < 0.1


def test_blurred_neighbours_do_not_bias_the_scale(scene):
    positions = np.array([0.0, 0.9, 2.1, 3.0, 3.8, 5.2, 6.0, 7.0])  # uneven sweep
    # Defocus from 0 to 6 px radius, neighbours differing by 1.5 px.
    stack, scales = breathing_stack(scene, positions, blur_per_slice=1.5, focused=3)
    _, result = align_stack(as_dtype(stack, np.float32), positions,
                            model="scale+translation")
    rel = np.abs(result.scales / scales - 1).max()
    assert rel < 5e-4, rel


def test_optics_prediction_alone_when_it_explains_the_data(scene):
    positions = np.linspace(0.0, 7.0, 8)[::-1].copy()  # far-to-near order is fine too
    stack, scales = breathing_stack(scene, positions, blur_per_slice=0.5)
    _, result = align_stack(as_dtype(stack, np.uint8), positions, focal_length_mm=FOCAL_MM,
                            pixel_pitch_mm=0.0014)
    assert result.model == "none" and result.scale_source == "optics"
    assert result.reference_index == 4
    np.testing.assert_allclose(result.scales, scales, rtol=1e-9)
    # the most general model explains no more than the optics, so the two models between
    # translation and affine, which could explain no more either, were not fitted
    assert set(result.candidates) == {"none", "translation", "affine"}


def test_pure_translation_does_not_pick_a_richer_model(scene):
    shifts = [(0.0, 0.0), (0.6, -0.3), (1.1, -0.4), (1.4, 0.2), (2.3, 0.5)]
    stack = as_dtype(np.stack([view(scene, shift=s) for s in shifts]), np.uint8)
    _, result = align_stack(stack)  # no positions: chained in stack order
    assert result.model == "translation"
    assert result.candidates["affine"] > result.candidates["translation"] * 0.97
    assert set(result.candidates) == {"none", "translation", "scale+translation",
                                      "similarity", "affine"}


def test_rotation_picks_similarity(scene):
    stack = as_dtype(np.stack([view(scene, angle=a, shift=(0.3 * i, 0))
                               for i, a in enumerate(np.radians([0, 0.4, 0.8, 1.2]))]),
                     np.uint8)
    _, result = align_stack(stack, reference=0)
    assert result.model == "similarity"
    angles = np.arctan2(result.transforms[:, 1, 0], result.transforms[:, 0, 0])
    np.testing.assert_allclose(np.degrees(angles), [0, 0.4, 0.8, 1.2], atol=0.02)


def test_identical_slices_choose_none_and_pass_through(scene):
    one = as_dtype(view(scene), np.uint8)
    stack = np.repeat(one[None], 4, axis=0)
    aligned, result = align_stack(stack, [0.0, 1.0, 2.0, 3.0])
    assert result.model == "none"
    np.testing.assert_array_equal(aligned, stack)
    np.testing.assert_allclose(result.scales, 1.0)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32])
def test_dtype_preserved_and_in_place_matches(scene, dtype):
    positions = np.linspace(0.0, 7.0, 5)
    stack, _ = breathing_stack(scene, positions, blur_per_slice=0.5, focused=2)
    stack = as_dtype(stack, dtype)
    aligned, result = align_stack(stack, positions)
    assert aligned.dtype == dtype and aligned.shape == stack.shape
    in_place = stack.copy()
    again, _ = align_stack(in_place, positions, out=in_place)
    assert again is in_place
    np.testing.assert_array_equal(in_place, aligned)
    gray, _ = align_stack(stack[..., 0], positions)  # (Z, H, W) works too
    assert gray.shape == stack.shape[:3]
    linear, _ = align_stack(stack, positions, interpolation="linear")
    assert linear.dtype == dtype
    inner = (slice(10, -10), slice(10, -10))
    np.testing.assert_allclose(linear[0][inner].astype(float), aligned[0][inner].astype(float),
                               atol=0.08 * (1 if dtype == np.float32 else np.iinfo(dtype).max))


def test_calibration_round_trip_and_application(scene, tmp_path):
    positions = np.linspace(0.0, 7.0, 8)
    stack, _ = breathing_stack(scene, positions, blur_per_slice=0.6)
    cal = fit_scale_calibration(as_dtype(stack, np.uint8), positions)
    truth = predicted_scales(positions, FOCAL_MM, 7)  # calibrations are relative to the nearest
    np.testing.assert_allclose(cal.magnification, truth, rtol=5e-4)
    path = save_calibration(cal, tmp_path / "scale.json")
    loaded = load_calibration(path)
    np.testing.assert_array_equal(loaded.positions_dpt, cal.positions_dpt)
    np.testing.assert_array_equal(loaded.magnification, cal.magnification)
    assert loaded.image_size == (W, H)
    # A later stack at other positions, in reverse order: scales come from the calibration.
    later = np.array([6.5, 4.25, 2.0, 0.5])
    later_stack, later_scales = breathing_stack(scene, later, blur_per_slice=0.5)
    _, result = align_stack(as_dtype(later_stack, np.uint8), later, calibration=loaded)
    assert result.model == "scale" and result.scale_source == "calibration"
    assert result.reference_index == 2
    np.testing.assert_allclose(result.scales, later_scales, rtol=5e-4)


@settings(max_examples=30, deadline=None)
@given(focal=st.floats(3.0, 60.0), near=st.floats(1.0, 30.0),
       probe=st.lists(st.floats(-5.0, 40.0), min_size=1, max_size=5))
def test_calibration_interpolation_is_exact_for_a_thin_lens(focal, near, probe):
    near = min(near, 0.9 * 1000.0 / focal)
    positions = np.linspace(0.0, near, 6)
    probe = np.clip(np.asarray(probe), -5.0, 0.95 * 1000.0 / focal)
    cal = ScaleCalibration(positions, predicted_scales(positions, focal, 5))
    s = 1.0 / (1.0 / focal - probe / 1000.0)
    s_ref = 1.0 / (1.0 / focal - near / 1000.0)
    np.testing.assert_allclose(cal.magnification_at(probe), s / s_ref, rtol=1e-9)


def test_bad_inputs_are_named(scene, tmp_path):
    stack = np.zeros((3, 32, 32), np.uint8)
    with pytest.raises(StackError, match="model"):
        align_stack(stack, model="homography")
    with pytest.raises(StackError, match="reference"):
        align_stack(stack, reference=3)
    with pytest.raises(StackError, match="out"):
        align_stack(stack, out=np.zeros((3, 32, 32), np.uint16))
    with pytest.raises(StackError, match="lens_positions_dpt"):
        align_stack(stack, [0.0, 1.0])
    with pytest.raises(StackError, match="lens_positions_dpt"):
        align_stack(stack, calibration=ScaleCalibration([0.0, 1.0], [0.99, 1.0]))
    with pytest.raises(StackError, match="focal_length_mm"):
        align_stack(stack, [0.0, 1.0, 2.0], focal_length_mm=-4.0)
    with pytest.raises(StackError, match="dtype"):
        align_stack(stack.astype(np.int16))
    with pytest.raises(StackError, match="interpolation"):
        align_stack(stack, interpolation="nearest")
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "something else"}')
    with pytest.raises(StackError, match="not a focusd scale calibration"):
        load_calibration(bad)


def _real_stack(name: str, max_side: int = 640) -> np.ndarray:
    from focusd.pipeline.io import read_image

    folder = STACKS / name
    if not folder.is_dir():
        pytest.skip(f"shared stack {name} not present")
    frames = []
    for f in sorted(folder.glob("slice_*")):
        img = read_image(f)[0]
        k = max_side / max(img.shape[:2])
        frames.append(cv2.resize(img, None, fx=k, fy=k, interpolation=cv2.INTER_AREA))
    return np.stack(frames)


@pytest.mark.parametrize("name", ["room-ricci-6", "mineral-zstackr-28"])
def test_real_stacks_align_and_residual_drops(name):
    stack = _real_stack(name)
    aligned, result = align_stack(stack)
    assert result.model != "none"
    assert result.residual_after < 0.7 * result.residual_before
    assert aligned.shape == stack.shape and aligned.dtype == stack.dtype
    if name == "mineral-zstackr-28":
        assert result.scales.min() < 0.995  # it breathes


def test_focal_stack_supplies_positions_and_optics(scene):
    from focusd.pipeline.stack import CameraInfo, FocalStack, FrameInfo

    positions = np.linspace(0.0, 7.0, 5)
    stack, scales = breathing_stack(scene, positions, blur_per_slice=0.5, focused=2)
    frames = as_dtype(stack, np.uint8)
    camera = CameraInfo(model="test", focal_length_mm=FOCAL_MM, f_number=2.0,
                        pixel_pitch_mm=0.0014, width=W, height=H)
    info = [FrameInfo(lens_position_dpt=float(p)) for p in positions]
    focal = FocalStack(frames, info, camera)
    aligned, result = align_stack(focal)
    assert result.scale_source.startswith("optics")
    assert result.reference_index == 2
    np.testing.assert_allclose(result.scales, scales, rtol=1e-6)
    assert aligned.shape == frames.shape


def test_reference_is_the_middle_of_the_sweep():
    assert reference_slice(np.linspace(0.0, 7.0, 8)) == 4
    assert reference_slice(np.linspace(7.0, 0.0, 8)) == 4  # either direction
    assert reference_slice(np.linspace(0.0, 2.5, 5)) == 2
    assert reference_slice([1.0]) == 0
    # not in focus order: the slice at the middle rank of the positions
    assert reference_slice([3.0, 0.0, 2.0, 1.0, 4.0]) == 2
    # without positions: the median magnification, or the middle of the capture order
    assert reference_slice(scales=[1.0, 1.02, 0.98, 1.01, 0.99]) == 0
    assert reference_slice(scales=np.ones(5)) == 2
    assert reference_slice(z=7) == 3
    with pytest.raises(StackError, match="reference_slice"):
        reference_slice(z=0)


def test_coverage_rank_knows_which_slices_see_the_border():
    # a 6 % breathing sweep about the image centre, referenced to its middle slice
    w, h = 200, 120
    positions = np.linspace(0.0, 10.0, 11)
    ref = reference_slice(positions)
    scales = predicted_scales(positions, 5.2, ref)
    transforms = np.stack([[[s, 0, (w - 1) / 2 * (1 - s)], [0, s, (h - 1) / 2 * (1 - s)]]
                           for s in scales])
    ranks = np.argsort(np.argsort(positions)).astype(float)
    lo, hi = coverage_rank(transforms, (h, w), ranks)
    # the centre is seen by every slice, the corners only up to the reference
    assert lo[h // 2, w // 2] == 0 and hi[h // 2, w // 2] == 10
    assert hi[0, 0] == ref and hi[-1, -1] == ref and lo.max() == 0
    # a pixel is seen by a slice exactly when it maps inside that slice's frame
    for j in range(11):
        x = np.arange(w)
        u = scales[j] * x + (w - 1) / 2 * (1 - scales[j])
        inside = (u >= -0.5) & (u <= w - 0.5)
        seen = hi[h // 2] >= ranks[j]
        np.testing.assert_array_equal(seen, inside)


def test_the_closed_form_affine_inverse_is_the_inverse_and_refuses_a_singular_matrix():
    from focusd.pipeline.align import _affine_inverse

    rng = np.random.default_rng(3)
    for _ in range(20):
        m = np.vstack([rng.normal(0, 1, (2, 3)), [0, 0, 1]])
        np.testing.assert_allclose(_affine_inverse(m) @ m, np.eye(3), atol=1e-9)
    with pytest.raises(np.linalg.LinAlgError):
        _affine_inverse(np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 5.0], [0, 0, 1]]))
    with pytest.raises(np.linalg.LinAlgError):
        _affine_inverse(np.array([[np.nan, 0, 0], [0, 1.0, 0], [0, 0, 1]]))
