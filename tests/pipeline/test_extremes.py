"""Numerical stability of the whole pipeline at the extremes of optics, stack shape and content.

Every case runs ``composite_stack`` / ``PreparedStack`` end to end on tiny synthetic stacks and
checks: finite output of the right shape and dtype, values inside the range of the input frames
(compositing only blends slices, so it cannot leave their range), depth inside the swept range,
and a clear StackError (naming the parameter or frame) where the input is truly unusable.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.pipeline import composite, defocus, depth, halo, optics, process
from focusd.pipeline.errors import StackError

H, W = 24, 32


def textured(h: int = H, w: int = W, *, seed: int = 0) -> np.ndarray:
    """(h, w, 3) float32 texture in 0..1 with detail at every scale."""
    rng = np.random.default_rng(seed)
    img = rng.random((h, w, 3), dtype=np.float32)
    if min(h, w) >= 4:
        img = 0.5 * img + 0.5 * cv2.GaussianBlur(img, (0, 0), 1.5)
    return img


def layered_stack(positions, *, h: int = H, w: int = W, blur_per_dpt: float = 1.2, seed: int = 0):
    """A two-layer focal stack: left half at the nearest position, right half at the farthest.

    Returns float32 (Z, h, w, 3) frames in 0..1 and the true depth map (dpt)."""
    positions = np.asarray(positions, np.float64)
    near, far = float(positions.max()), float(positions.min())
    truth = np.where(np.arange(w)[None, :] < w // 2, near, far) * np.ones((h, 1))
    tex = textured(h, w, seed=seed)
    frames = np.empty((positions.size, h, w, 3), np.float32)
    for i, p in enumerate(positions):
        for layer_dpt in (near, far):
            sigma = blur_per_dpt * abs(layer_dpt - p)
            img = cv2.GaussianBlur(tex, (0, 0), sigma) if sigma > 0.05 and min(h, w) > 1 else tex
            mask = truth == layer_dpt
            frames[i][mask] = img[mask]
    return frames, truth.astype(np.float32)


def to_dtype(frames01: np.ndarray, dtype) -> np.ndarray:
    if dtype == np.uint8:
        return np.rint(np.clip(frames01, 0, 1) * 255).astype(np.uint8)
    if dtype == np.uint16:
        return np.rint(np.clip(frames01, 0, 1) * 65535).astype(np.uint16)
    return frames01.astype(np.float32)


DSLR = {"focal_length_mm": 28.0, "f_number": 4.5, "pixel_pitch_mm": 0.023}
POSITIONS = np.linspace(0.0, 2.5, 6)


def check_result(result, frames, positions=None):
    """The invariants every composite must satisfy."""
    z, h, w, c = frames.shape if frames.ndim == 4 else (*frames.shape, 1)
    img = result.image
    assert img.shape == (h, w, c)
    assert img.dtype == np.float32
    assert np.all(np.isfinite(img))
    lo, hi = float(frames.min()), float(frames.max())
    tol = 1e-3 * max(1.0, hi - lo)
    if result.alignment is not None and frames.dtype != np.float32:
        # cubic resampling of integer frames overshoots a little (saturating at the dtype's
        # limits); float frames are clipped to their range after alignment
        tol = 0.1 * (hi - lo)
    assert img.min() >= lo - tol and img.max() <= hi + tol
    for name in ("depth_map", "confidence", "final_map", "preliminary_map"):
        m = getattr(result, name)
        assert m.shape == (h, w), name
        assert np.all(np.isfinite(m)), name
    assert np.all((result.confidence >= 0) & (result.confidence <= 1))
    assert (result.depth_dpt is None) == (result.depth_units == "slice_index")
    if positions is not None and result.units == "dpt":
        p = np.asarray(positions, np.float64)
        assert result.depth_dpt.min() >= p.min() - 1e-4
        assert result.depth_dpt.max() <= p.max() + 1e-4


# ---- optics extremes -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dslr_prepared():
    frames, _ = layered_stack(POSITIONS)
    return process.PreparedStack(frames, POSITIONS, align="none", **DSLR), frames


@pytest.mark.parametrize("focus_dpt", [0.0, float(POSITIONS.max())])
@pytest.mark.parametrize("request_kind", ["k=10", "k=0.1", "N*=N/10", "N*=inf", "N*=1000N"])
def test_reduced_focus_at_the_sweep_ends(dslr_prepared, focus_dpt, request_kind):
    prepared, frames = dslr_prepared
    kw = {
        "k=10": {"k": 10.0},
        "k=0.1": {"k": 0.1},
        "N*=N/10": {"f_number_virtual": DSLR["f_number"] / 10},
        "N*=inf": {"f_number_virtual": math.inf},
        "N*=1000N": {"f_number_virtual": DSLR["f_number"] * 1000},
    }[request_kind]
    r = prepared.composite(mode="reduced", focus_dpt=focus_dpt, **kw)
    check_result(r, frames, POSITIONS)
    assert np.all(np.isfinite(r.requested_defocus))


def test_virtual_pinhole_equals_all_in_focus(dslr_prepared):
    # (the pinhole is the interpolated all-in-focus; the default all-in-focus selects the
    # sharpest candidate per pixel instead)
    prepared, _ = dslr_prepared
    sharp = prepared.composite(mode="allfocus", interpolation="interpolate")
    pinhole = prepared.composite(mode="reduced", focus_dpt=1.0, f_number_virtual=math.inf)
    np.testing.assert_allclose(pinhole.image, sharp.image, atol=1e-5)
    np.testing.assert_array_equal(pinhole.requested_defocus, 0.0)


def test_wider_virtual_aperture_blurs_the_out_of_focus_layer(dslr_prepared):
    # focus on the near (left) layer, N* far below the stack's: the far (right) half loses
    # detail against the all-in-focus composite; the near half keeps it
    prepared, _ = dslr_prepared
    sharp = prepared.composite(mode="allfocus").image
    shallow = prepared.composite(
        mode="reduced", focus_dpt=float(POSITIONS.max()), f_number_virtual=DSLR["f_number"] / 10
    ).image

    def detail(img):
        return float(np.mean(np.abs(cv2.Laplacian(img, cv2.CV_32F))))

    left, right = slice(2, W // 2 - 3), slice(W // 2 + 3, W - 2)
    assert detail(shallow[:, right]) < 0.7 * detail(sharp[:, right])
    assert detail(shallow[:, left]) > 0.8 * detail(sharp[:, left])


@settings(max_examples=25, deadline=None)
@given(
    f_number=st.floats(0.7, 64.0),
    focal_length_mm=st.floats(2.0, 600.0),
    pixel_pitch_um=st.floats(0.8, 10.0),
    k=st.floats(-0.9, 10.0),
)
def test_optics_range(f_number, focal_length_mm, pixel_pitch_um, k):
    # the sweep stays within the lens's reach: below 1000 / f dioptres
    near = min(2.5, 0.5 * 1000.0 / focal_length_mm)
    positions = np.linspace(0.0, near, 5)
    frames, _ = layered_stack(positions, h=12, w=16)
    prepared = process.PreparedStack(
        frames,
        positions,
        focal_length_mm=focal_length_mm,
        f_number=f_number,
        pixel_pitch_mm=pixel_pitch_um / 1000.0,
        align="none",
    )
    check_result(prepared.composite(mode="allfocus"), frames, positions)
    check_result(prepared.composite(mode="reduced", focus_dpt=near / 2, k=k), frames, positions)
    r = prepared.composite(mode="reduced", focus_dpt=near / 3, f_number_virtual=f_number * 2)
    check_result(r, frames, positions)
    # a virtual aperture ten times wider: beyond the stack's reach for long lenses (Eq. 3
    # gives S0 <= 0 there), which must still composite, from the farthest slice
    r = prepared.composite(mode="reduced", focus_dpt=near, f_number_virtual=f_number / 10)
    check_result(r, frames, positions)
    assert np.all(r.final_map >= prepared.slice_sensor_mm.min())


def test_blur_beyond_reach_uses_the_farthest_slice():
    # 67 mm, k = 10 about 1.25 dpt: the flip form asks for S0 < 0 for the near layer
    positions = np.linspace(0.0, 2.5, 5)
    frames, truth = layered_stack(positions)
    optics67 = {"focal_length_mm": 67.0, "f_number": 1.0, "pixel_pitch_mm": 0.001}
    r = process.composite_stack(
        frames, positions, process.DepthOfField.reduced(focus_dpt=1.25, k=10.0), align="none",
        halo=False, **optics67,
    )
    check_result(r, frames, positions)
    assert any("beyond the stack's reach" in n for n in r.settings["notes"])
    # the near layer, away from its rim (where the depth window, as wide as these optics'
    # blur allows, mixes the layers)
    near = cv2.erode((truth == positions.max()).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    assert near.sum() > 100
    np.testing.assert_allclose(r.image[near], frames[0][near], atol=1e-6)


def test_focus_beyond_the_focal_length_is_a_clear_error(dslr_prepared):
    prepared, _ = dslr_prepared
    with pytest.raises(StackError, match="focal length"):
        prepared.composite(mode="reduced", focus_dpt=1000.0 / DSLR["focal_length_mm"], k=1.0)


# ---- stack shape extremes --------------------------------------------------------------------


@pytest.mark.parametrize("z", [1, 2, 3])
@pytest.mark.parametrize("align", ["none", "auto"])
def test_few_slices(z, align):
    positions = np.linspace(0.5, 2.0, z)
    frames, _ = layered_stack(positions)
    frames8 = to_dtype(frames, np.uint8)
    r = process.composite_stack(frames8, positions, align=align, **DSLR)
    check_result(r, frames8, positions)
    r = process.composite_stack(
        frames8, positions, process.DepthOfField.reduced(focus_dpt=1.0, k=1.0), align=align,
        **DSLR
    )
    check_result(r, frames8, positions)


def test_one_slice_returns_that_slice():
    frames, _ = layered_stack([1.0])
    r = process.composite_stack(frames, [1.0], **DSLR)
    np.testing.assert_allclose(r.image, frames[0], atol=1e-6)


def test_256_slices():
    positions = np.linspace(0.0, 2.5, 256)
    frames, truth = layered_stack(positions, h=8, w=12, blur_per_dpt=3.0)
    frames8 = to_dtype(frames, np.uint8)
    r = process.composite_stack(frames8, positions, align="none", **DSLR)
    check_result(r, frames8, positions)
    # the two layers are told apart: near half nearer than the far half
    assert np.median(r.depth_dpt[:, :4]) > np.median(r.depth_dpt[:, -4:]) + 1.0


def test_identical_slices():
    tex = to_dtype(textured(), np.uint8)
    frames = np.repeat(tex[None], 5, axis=0)
    r = process.composite_stack(frames, POSITIONS[:5], **DSLR)
    check_result(r, frames, POSITIONS[:5])
    np.testing.assert_allclose(r.image, tex.astype(np.float32), atol=0.5)
    assert float(r.confidence.max()) == 0.0


@pytest.mark.parametrize(
    "positions",
    [
        np.linspace(0.0, 2.5, 6)[::-1],  # near to far
        np.array([0.0, 0.1, 0.15, 1.0, 2.2, 2.5]),  # unevenly spaced
        np.array([1.0, 0.0, 2.5, 0.5, 2.0, 1.5]),  # shuffled
    ],
    ids=["descending", "uneven", "shuffled"],
)
def test_lens_position_orders(positions):
    frames, truth = layered_stack(positions)
    ascending = np.argsort(positions)
    r = process.composite_stack(to_dtype(frames, np.uint16), positions, align="none", **DSLR)
    ref = process.composite_stack(
        to_dtype(frames[ascending], np.uint16), positions[ascending], align="none", **DSLR
    )
    check_result(r, to_dtype(frames, np.uint16), positions)
    # the order of the slices does not change the result
    np.testing.assert_allclose(r.image, ref.image, atol=1.0)
    np.testing.assert_allclose(r.depth_dpt, ref.depth_dpt, atol=1e-4)
    # and the depth is right where there is texture: near on the left, far on the right
    assert abs(float(np.median(r.depth_dpt[:, 3:10])) - positions.max()) < 0.3
    assert abs(float(np.median(r.depth_dpt[:, -10:-3])) - positions.min()) < 0.3


@pytest.mark.parametrize("align", ["none", "auto"])
def test_duplicated_lens_positions_are_a_clear_error(align):
    positions = np.array([0.0, 1.0, 1.0, 2.0])
    frames, _ = layered_stack([0.0, 1.0, 1.5, 2.0])
    with pytest.raises(StackError, match="lens position"):
        process.composite_stack(frames, positions, align=align, **DSLR)


def test_position_count_mismatch_is_a_clear_error():
    frames, _ = layered_stack(POSITIONS)
    with pytest.raises(StackError, match="lens_positions_dpt"):
        process.composite_stack(frames, POSITIONS[:-1], **DSLR)


# ---- content extremes ------------------------------------------------------------------------


def content(kind: str, dtype) -> np.ndarray:
    z = 5
    top = {np.uint8: 255.0, np.uint16: 65535.0, np.float32: 4.0}[dtype]
    if kind == "black":
        f = np.zeros((z, H, W, 3))
    elif kind == "white":
        f = np.full((z, H, W, 3), top)
    elif kind == "constant":
        f = np.ones((z, H, W, 3)) * np.array([0.2, 0.5, 0.7]) * top
    elif kind == "noise":
        f = np.random.default_rng(1).random((z, H, W, 3)) * top
    elif kind == "point":
        f = np.zeros((z, H, W, 3))
        f[:, H // 2, W // 3] = top  # one bright pixel, sharp only in slice 2
        for i in range(z):
            if i != 2:
                f[i] = cv2.GaussianBlur(f[i], (0, 0), 1.0 + abs(i - 2))
    elif kind == "full-range":
        f = np.zeros((z, H, W, 3))
        f[:, :, ::2] = top  # stripes of the extremes
    else:
        raise AssertionError(kind)
    if dtype == np.float32:
        return f.astype(np.float32)
    return np.clip(np.rint(f), 0, top).astype(dtype)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32], ids=["u8", "u16", "f32"])
@pytest.mark.parametrize("kind", ["black", "white", "constant", "noise", "point", "full-range"])
def test_content(kind, dtype):
    frames = content(kind, dtype)
    positions = POSITIONS[:5]
    prepared = process.PreparedStack(frames, positions, **DSLR)
    r = prepared.composite(mode="allfocus")
    check_result(r, frames, positions)
    check_result(prepared.composite(mode="reduced", focus_dpt=1.0, k=2.0), frames, positions)
    # registration on featureless content must not diverge (it falls back to the optics)
    assert np.all((prepared.alignment.scales > 0.9) & (prepared.alignment.scales < 1.1))
    r_in = prepared.composite(mode="allfocus", out_dtype="input")
    assert r_in.image.dtype == frames.dtype
    if kind in ("black", "white", "constant"):
        # flat input: every slice is the same, so is the output
        np.testing.assert_allclose(r.image, frames[0].astype(np.float32), rtol=1e-6, atol=1e-6)
    if kind == "point":
        # the point keeps its sharpest (slice 2) light, not a blurred copy: all of it without
        # resampling, most of it in a 3x3 neighbourhood after alignment's sub-pixel warps.
        # (With halo correction on, the false near depth of the point's own blur ring in
        # the defocused slices may pull it towards a blurred slice: a depth-from-focus limit.)
        y, x = H // 2, W // 3
        sharp = process.composite_stack(frames, positions, align="none", halo=False, **DSLR)
        assert float(sharp.image[y, x].max()) >= 0.99 * float(frames[2].max())
        aligned = prepared.composite(mode="allfocus", halo_correction=False).image
        flux = float(aligned[y - 1 : y + 2, x - 1 : x + 2, 0].sum())
        assert flux >= 0.8 * float(frames[2, y, x, 0])


@pytest.mark.parametrize("shape", [(1, 1), (3, 3), (1, 4000), (4000, 1), (2, 5)])
def test_tiny_and_thin_images(shape):
    h, w = shape
    positions = POSITIONS[:4]
    frames = to_dtype(np.random.default_rng(2).random((4, h, w, 3), dtype=np.float32), np.uint8)
    for align in ("none", "auto"):
        r = process.composite_stack(frames, positions, align=align, **DSLR)
        check_result(r, frames, positions)
    r = process.composite_stack(frames, positions, process.DepthOfField.reduced(
        focus_dpt=1.0, k=1.0), **DSLR)
    check_result(r, frames, positions)
    # without optics (slice-index units) too
    check_result(process.composite_stack(frames, positions), frames)


def test_grey_frames_without_channel_axis():
    frames, _ = layered_stack(POSITIONS)
    grey = to_dtype(frames[..., 0], np.uint8)
    r = process.composite_stack(grey, POSITIONS, **DSLR)
    assert r.image.shape == (H, W, 1)
    assert np.all(np.isfinite(r.image))


def test_float_frames_above_one_keep_their_scale():
    frames, _ = layered_stack(POSITIONS)
    hdr = frames * np.float32(20.0)  # linear EXR values well above 1
    r = process.composite_stack(hdr, POSITIONS, align="none", **DSLR)
    # twice the light (both above one): the same composite, twice as bright
    ref = process.composite_stack(hdr * np.float32(2.0), POSITIONS, align="none", **DSLR)
    check_result(r, hdr, POSITIONS)
    np.testing.assert_allclose(ref.image, 2.0 * r.image, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(r.depth_dpt, ref.depth_dpt, atol=0.05)


# ---- unusable input --------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("align", ["none", "auto"])
def test_non_finite_float_frames_name_the_frame(bad, align):
    frames, _ = layered_stack(POSITIONS)
    frames[3, 5, 7, 1] = bad
    with pytest.raises(StackError, match=r"frame 3\b"):
        process.composite_stack(frames, POSITIONS, align=align, **DSLR)


def test_unsupported_dtype_is_a_clear_error():
    frames, _ = layered_stack(POSITIONS)
    with pytest.raises(StackError, match="dtype"):
        process.composite_stack(frames.astype(np.float64), POSITIONS, **DSLR)


def test_stack_too_large_for_memory_fails_before_work():
    # a zero-stride view: looks like 256 x 20000 x 20000 x 3 (307 GB) but costs nothing
    huge = np.broadcast_to(np.zeros((1, 1, 1, 3), np.uint8), (256, 20000, 20000, 3))
    with pytest.raises(StackError, match="GiB"):
        process.PreparedStack(huge, np.linspace(0, 2.5, 256), **DSLR)
    with pytest.raises(StackError, match="memory_limit_bytes"):
        process.PreparedStack(
            np.zeros((4, 64, 64, 3), np.uint8),
            POSITIONS[:4],
            memory_limit_bytes=100_000,
            **DSLR,
        )


# ---- float32 against float64 -----------------------------------------------------------------


def test_optics_float32_matches_float64():
    p64 = np.linspace(0.0, 10.0, 101)
    p32 = p64.astype(np.float32)
    for f in (2.0, 28.0, 600.0):
        reach = p64[p64 < 0.9 * 1000.0 / f]
        s64 = optics.sensor_distance_mm(reach, f)
        s32 = optics.sensor_distance_mm(reach.astype(np.float32), f)
        assert s32.dtype == np.float32
        np.testing.assert_allclose(s32, s64, rtol=2e-6)
        back = optics.dpt_from_sensor_distance(s32.astype(np.float64), f)
        # dioptres from float32 sensor distances: absolute error ~ 1000 * eps32 / f
        np.testing.assert_allclose(back, reach, atol=1000.0 * 2e-7 / f * 4)
    c64 = defocus.reduced_defocus(
        p64[:25].reshape(5, 5), focus_dpt=1.0, f_number_virtual=2.0, focal_length_mm=28.0
    )
    c32 = defocus.reduced_defocus(
        p32[:25].reshape(5, 5), focus_dpt=1.0, f_number_virtual=2.0, focal_length_mm=28.0
    )
    np.testing.assert_allclose(c32, c64, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("metric", ["chessboard", "octagonal"])
def test_halo_envelope_float32_matches_float64(metric):
    rng = np.random.default_rng(3)
    u64 = np.log(28.0 + rng.random((20, 30)) * 2.0)
    u64[5:12, 8:14] += 0.05
    e64 = halo.lipschitz_envelope(u64, 1e-3, metric=metric, method="dilate")
    e32 = halo.lipschitz_envelope(u64.astype(np.float32), 1e-3, metric=metric, method="dilate")
    assert e32.dtype == np.float32
    # float32 ulp at ln(30) ~ 3.4 is 2.4e-7; the envelope adds at most a few slope steps
    np.testing.assert_allclose(e32, e64, atol=2e-6)


def test_bracket_float32_target_matches_float64():
    positions = np.asarray(optics.sensor_distance_mm(POSITIONS, 28.0))
    rng = np.random.default_rng(4)
    target = positions.min() + rng.random((H, W)) * np.ptp(positions)
    p64 = composite.bracket(positions, target)
    p32 = composite.bracket(positions, target.astype(np.float32))
    np.testing.assert_array_equal(p32.lower, p64.lower)
    np.testing.assert_allclose(p32.weight, p64.weight, atol=2e-3)


def _linear_decode(u16: np.ndarray) -> np.ndarray:
    """The float32 linear-light frames a 16-bit sRGB stack encodes (float stacks are linear)."""
    from focusd.pipeline.io import srgb_to_linear

    return srgb_to_linear(u16.astype(np.float64) / 65535.0)


def test_depth_same_for_16_bit_and_float_frames(monkeypatch):
    # the same light gives the same depth however it is stored, but for the noise levelling,
    # which only sRGB-encoded stacks get (their noise is even in encoded values; a linear
    # stack's is the sensor's): compared without it
    frames, _ = layered_stack(POSITIONS)
    plan = depth._plan(to_dtype(frames, np.uint16), POSITIONS, depth.MeasureOptions(),
                       depth.FillOptions(), None, 1.0, None, None)
    assert depth._noise_levelling(plan) is not None
    linear_plan = depth._plan(_linear_decode(to_dtype(frames, np.uint16)), POSITIONS,
                              depth.MeasureOptions(), depth.FillOptions(), None, 1.0, None, None)
    assert depth._noise_levelling(linear_plan) is None
    monkeypatch.setattr(depth, "_noise_levelling", lambda plan, ends=None: None)
    d16 = depth.depth_from_focus(to_dtype(frames, np.uint16), POSITIONS)
    # the same light as float32 (linear, as float stacks are)
    d32 = depth.depth_from_focus(_linear_decode(to_dtype(frames, np.uint16)), POSITIONS)
    np.testing.assert_allclose(d32.depth_dpt, d16.depth_dpt, atol=1e-4)
    np.testing.assert_allclose(d32.confidence, d16.confidence, atol=1e-4)


def test_whole_pipeline_float32_matches_float64_reference():
    # the same stack as uint16 and as float32 (the widest pipeline input), through every stage
    frames, _ = layered_stack(POSITIONS)
    from focusd.pipeline.io import linear_to_srgb

    u16 = to_dtype(frames, np.uint16)
    f32 = _linear_decode(u16)  # the same light, linear float32
    a = process.composite_stack(u16, POSITIONS, align="none", **DSLR)
    b = process.composite_stack(f32, POSITIONS, align="none", **DSLR)
    np.testing.assert_allclose(b.final_map, a.final_map, rtol=1e-6)
    # the same slices at every pixel: a blend of encoded values is not the encoding of the
    # blended light, but both lie within the range of those slices' values there
    lo, hi = u16.min(axis=0).astype(np.float64), u16.max(axis=0).astype(np.float64)
    encoded = linear_to_srgb(b.image).astype(np.float64) * 65535
    assert np.all((encoded >= lo - 1.0) & (encoded <= hi + 1.0))
    assert np.all((a.image >= lo - 0.5) & (a.image <= hi + 0.5))
    # where both took one slice alone, they agree to rounding
    single = (np.abs(a.image - u16[0]) < 0.5).all(axis=-1) | (np.abs(a.image - u16[-1]) < 0.5).all(axis=-1)
    assert single.mean() > 0.2
    np.testing.assert_allclose(encoded[single], a.image[single], atol=1.5)


def test_freeform_blur_beyond_the_aperture_composites(dslr_prepared):
    # C* larger than the stack's aperture radius (Eq. 3 gives S0 <= 0): most blur it has
    prepared, frames = dslr_prepared
    a = DSLR["focal_length_mm"] / (2 * DSLR["f_number"])
    huge = np.full((H, W), 3.0 * a)
    r = prepared.composite(mode="freeform", defocus_mm=huge, halo_correction=False)
    check_result(r, frames, POSITIONS)
    np.testing.assert_allclose(r.final_map, prepared.slice_sensor_mm.min())


def test_reading_a_stack_too_large_for_the_limit_names_it(tmp_path):
    from focusd.pipeline import io
    from focusd.pipeline.stack import read_stack

    for i in range(3):
        io.write_image(tmp_path / f"slice_{i:03d}.png", np.zeros((16, 16, 3), np.uint8))
    with pytest.raises(StackError, match="memory limit"):
        read_stack(tmp_path, memory_limit_bytes=1000)
    assert read_stack(tmp_path, memory_limit_bytes=10_000).frames.shape == (3, 16, 16, 3)
