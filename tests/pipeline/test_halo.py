import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.pipeline import halo, optics
from focusd.pipeline.errors import StackError

F = 4.74
N = 1.8
A = F / (2 * N)
PITCH = 0.0014 * 4  # a 4x binned phone sensor


def _blocky_sensor_map(seed: int, shape=(20, 22), n_levels=4, block=5) -> np.ndarray:
    """Random piecewise-constant sensor map (mm) with a few depth levels and real edges."""
    rng = np.random.default_rng(seed)
    levels_dpt = np.sort(rng.choice(np.linspace(0.0, 9.0, 10), size=n_levels, replace=False))
    small = rng.integers(0, n_levels, size=(shape[0] // block + 1, shape[1] // block + 1))
    # irregular block sizes: nearest-neighbour upsample then jitter with a random shift
    big = cv2.resize(
        small.astype(np.uint8), None, fx=block, fy=block, interpolation=cv2.INTER_NEAREST
    )
    oy, ox = rng.integers(0, block, size=2)
    lab = big[oy : oy + shape[0], ox : ox + shape[1]]
    return np.asarray(optics.sensor_distance_mm(levels_dpt[lab], F))


def _brute_upper_envelope(u: np.ndarray, c: float, metric: str) -> np.ndarray:
    h, w = u.shape
    yy, xx = np.mgrid[0:h, 0:w]
    out = np.empty_like(u)
    for y in range(h):
        for x in range(w):
            if metric == "euclidean":
                d = np.hypot(yy - y, xx - x)
            elif metric == "octagonal":
                ay, ax = np.abs(yy - y), np.abs(xx - x)
                d = np.maximum(ay, ax) + (np.sqrt(2) - 1) * np.minimum(ay, ax)
            else:
                d = np.maximum(np.abs(yy - y), np.abs(xx - x))
            out[y, x] = np.max(u - c * d)
    return out


KW = dict(aperture_radius_mm=A, pixel_pitch_mm=PITCH, factor=2.0)
SLOPE = halo.halo_slope_limit(**KW)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), order=st.sampled_from(["foreground", "background"]))
def test_fast_equals_algorithm1_reference(seed, order):
    s0 = _blocky_sensor_map(seed)
    ref = halo.halo_free_reference(s0, order=order, **KW)
    dilate = halo.halo_free_sensor_map(s0, order=order, method="dilate", **KW)
    levels = halo.halo_free_sensor_map(s0, order=order, method="levels", **KW)
    scan = halo.halo_free_sensor_map(s0, order=order, method="scan", **KW)
    np.testing.assert_allclose(dilate, ref, rtol=1e-12, atol=0)
    np.testing.assert_allclose(scan, ref, rtol=1e-12, atol=0)
    np.testing.assert_allclose(levels, ref, rtol=1e-14, atol=0)
    assert np.any(ref != s0)  # the maps do have edges to correct


def test_euclidean_levels_equal_brute_force_envelope():
    s0 = _blocky_sensor_map(7, shape=(18, 18))
    u0 = np.log(s0)
    fast = halo.lipschitz_envelope(u0, SLOPE, metric="euclidean")
    brute = _brute_upper_envelope(u0, SLOPE, "euclidean")
    np.testing.assert_allclose(fast, brute, rtol=0, atol=1e-6 * SLOPE)
    cheb = halo.lipschitz_envelope(u0, SLOPE, metric="chessboard")
    np.testing.assert_allclose(cheb, _brute_upper_envelope(u0, SLOPE, "chessboard"), atol=1e-12)
    assert np.all(cheb >= fast - 1e-9)  # chessboard is the more conservative
    brute = _brute_upper_envelope(u0, SLOPE / halo.OCTAGONAL_EXCESS, "octagonal")
    for method in ("scan", "dilate"):
        octo = halo.lipschitz_envelope(u0, SLOPE, metric="octagonal", method=method)
        np.testing.assert_allclose(octo, brute, rtol=0, atol=1e-12)
    assert np.all(octo >= fast - 1e-9)  # conservative w.r.t. the Euclidean bound too


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    order=st.sampled_from(["foreground", "background"]),
    metric=st.sampled_from(["chessboard", "euclidean", "octagonal"]),
)
def test_properties_checked_by_independent_checker(seed, order, metric):
    s0 = _blocky_sensor_map(seed)
    before = halo.halo_violations(s0, **KW)
    assert before.worst_ratio > 1 and not before.ok
    s = halo.halo_free_sensor_map(s0, order=order, metric=metric, **KW)
    after = halo.halo_violations(s, rtol=1e-6, **KW)
    assert after.ok, after
    assert after.worst_ratio <= 1 + 1e-6
    if order == "foreground":
        assert np.all(s >= s0)
    else:
        assert np.all(s <= s0)
    # idempotent
    again = halo.halo_free_sensor_map(s, order=order, metric=metric, **KW)
    np.testing.assert_allclose(again, s, rtol=1e-13)
    # unchanged exactly where nothing within reach pulls the pixel: compare with brute force
    u0 = np.log(s0)
    sign = 1 if order == "foreground" else -1
    eff = SLOPE / halo.OCTAGONAL_EXCESS if metric == "octagonal" else SLOPE
    pulled = _brute_upper_envelope(sign * u0, eff, metric) > sign * u0 + 1e-9
    np.testing.assert_array_equal(s[~pulled], s0[~pulled])
    assert np.all(s[pulled] != s0[pulled])


def test_already_halo_free_map_is_untouched():
    # A gentle ramp whose slope is half the bound: no pixel may change, bit for bit.
    h, w = 16, 40
    u = np.log(F) + 0.5 * SLOPE * np.arange(w)[None, :] + np.zeros((h, 1))
    s0 = np.exp(u)
    assert halo.halo_violations(s0, **KW).ok
    for order in ("foreground", "background"):
        np.testing.assert_array_equal(halo.halo_free_sensor_map(s0, order=order, **KW), s0)


@pytest.mark.parametrize("pitch", [0.0014, 0.0056])
def test_step_edge_transition_width_uses_pixel_pitch(pitch):
    # Near half (2 dpt) on the left, far half (0.2 dpt) on the right.
    p_near, p_far = 2.0, 0.2
    s1, s2 = optics.sensor_distance_mm(p_near, F), optics.sensor_distance_mm(p_far, F)
    w = 400
    dpt = np.where(np.arange(w) < w // 2, p_near, p_far)[None, :].repeat(3, axis=0)
    s0 = np.asarray(optics.sensor_distance_mm(dpt, F))
    s = halo.halo_free_sensor_map(s0, aperture_radius_mm=A, pixel_pitch_mm=pitch, factor=2.0)
    changed = np.count_nonzero(s[1] != s0[1])
    analytic = (math.log(s1) - math.log(s2)) * A * 2.0 / pitch
    assert analytic > 3  # a transition several pixels wide, so the test can tell
    assert abs(changed - analytic) <= 1.0, (changed, analytic)
    # the transition is on the far side, rising from the far level up to the near edge
    assert np.all(s[1, : w // 2] == s0[1, : w // 2])


def test_dpt_and_index_forms_agree_with_sensor_form():
    s0 = _blocky_sensor_map(3)
    p0 = np.asarray(optics.dpt_from_sensor_distance(s0, F))
    p = halo.halo_free_dpt(p0, focal_length_mm=F, f_number=N, pixel_pitch_mm=PITCH, factor=2.0)
    s = halo.halo_free_sensor_map(s0, **KW)
    np.testing.assert_allclose(optics.sensor_distance_mm(p, F), s, rtol=1e-12)
    assert np.all(p >= p0 - 1e-12)  # foreground-favoured pushes focus nearer
    idx = np.array([[0.0, 0.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0]])
    out = halo.halo_free_index(idx, blur_per_step_px=1.0, factor=2.0)
    np.testing.assert_allclose(out[0], [4.0, 4.5, 5, 5, 5, 5, 5, 5, 5, 5])
    out = halo.halo_free_index(idx, blur_per_step_px=1.0, factor=2.0, order="background")
    np.testing.assert_allclose(out[0, :4], [0.0, 0.0, 0.5, 1.0])


def test_checker_finds_a_planted_violation():
    u = np.zeros((9, 9))
    u[4, 6] = 3 * SLOPE  # a spike three times steeper than allowed
    v = halo.lipschitz_violations(u, SLOPE)
    assert v.worst_ratio == pytest.approx(3.0)
    assert (4, 6) in v.worst_pair
    assert v.n_violating_pairs > 0


def test_bad_inputs_name_the_parameter():
    with pytest.raises(StackError, match="pixel_pitch_mm"):
        halo.halo_slope_limit(aperture_radius_mm=1.0, pixel_pitch_mm=0.0)
    with pytest.raises(StackError, match="order"):
        halo.lipschitz_envelope(np.zeros((3, 3)), 0.1, order="nearest")
    with pytest.raises(StackError, match="sensor_map_mm"):
        halo.halo_free_sensor_map(np.zeros((3, 3)), **KW)
    with pytest.raises(StackError, match="2-D"):
        halo.lipschitz_envelope(np.zeros(3), 0.1)


def _disc_blur(img, radius):
    if radius < 0.25:
        return img.copy()
    r = int(math.ceil(radius))
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    k = (yy**2 + xx**2 <= radius**2).astype(np.float32)
    return cv2.filter2D(img, -1, k / k.sum(), borderType=cv2.BORDER_REFLECT)


def test_estimate_blur_per_step_recovers_known_growth():
    rng = np.random.default_rng(1)
    h, w, z, b = 128, 160, 7, 1.5
    texture = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 0.7)
    obj_index = np.where(np.arange(w)[None, :] < w // 2, 2, 4).repeat(h, axis=0)
    stack = np.empty((z, h, w), np.float32)
    for k in range(z):
        left = _disc_blur(texture, b * abs(k - 2))
        right = _disc_blur(texture, b * abs(k - 4))
        stack[k] = np.where(obj_index == 2, left, right)
    est = halo.estimate_blur_per_step((stack * 255).astype(np.uint8), obj_index.astype(np.float32))
    assert est.n_tiles >= 4
    assert est.px_per_step == pytest.approx(b, rel=0.15), est
    # the same stack in another capture order, described by `order` (rank -> stack index)
    perm = np.array([3, 0, 6, 1, 5, 2, 4])
    shuffled = np.empty_like(stack)
    shuffled[perm] = stack  # rank k lives at stack index perm[k]
    again = halo.estimate_blur_per_step(
        (shuffled * 255).astype(np.uint8), obj_index.astype(np.float32), order=perm
    )
    assert again.px_per_step == pytest.approx(est.px_per_step, rel=1e-9)


def test_estimate_ranked_by_the_guide_reads_only_the_slices_it_uses():
    # three flat regions: strong texture sharp in slice 3 and 10, weak texture in slice 7; with
    # the sharpest-slice luminance as guide the tiles are ranked without reading a slice, and
    # only the strong tiles (and their neighbours +/- 2) are read
    rng = np.random.default_rng(2)
    h, w, z, b = 96, 288, 14, 1.25
    texture = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 0.7)
    k_of = np.select([np.arange(w) < 96, np.arange(w) < 192], [3, 7], 10)[None, :].repeat(h, 0)
    gain = np.where(k_of == 7, 0.1, 1.0).astype(np.float32)
    stack = np.empty((z, h, w), np.float32)
    for k in range(z):
        for obj in (3, 7, 10):
            blurred = _disc_blur(texture, b * abs(k - obj)) * gain + 0.5 * (1 - gain)
            stack[k][k_of == obj] = blurred[k_of == obj]
    frames = (stack * 255).astype(np.uint8)
    sharp = np.choose(np.searchsorted([3, 7, 10], k_of), [stack[3], stack[7], stack[10]])
    read_all, read_ranked = [], []
    plain = halo.estimate_blur_per_step(frames, k_of.astype(np.float32), n_tiles=8,
                                        before_reading=read_all.extend)
    ranked = halo.estimate_blur_per_step(frames, k_of.astype(np.float32), n_tiles=8,
                                         before_reading=read_ranked.extend, guide=sharp)
    assert plain.px_per_step == pytest.approx(b, rel=0.15)
    assert ranked.px_per_step == pytest.approx(b, rel=0.15)
    assert 7 in read_all and sorted(read_ranked) == [1, 2, 3, 4, 5, 8, 9, 10, 11, 12]
    # a guide at half the resolution ranks the same tiles
    half = cv2.resize(sharp, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    again = halo.estimate_blur_per_step(frames, k_of.astype(np.float32), n_tiles=8, guide=half)
    assert again.px_per_step == pytest.approx(ranked.px_per_step, rel=1e-9)
    with pytest.raises(StackError, match="guide"):
        halo.estimate_blur_per_step(frames, k_of.astype(np.float32), guide=np.zeros((h + 1, w)))


def test_paper_linear_clamp_agrees_with_the_exact_log_form_to_first_order():
    s0 = _blocky_sensor_map(11, shape=(16, 16))
    log = halo.halo_free_reference(s0, clamp="log", **KW)
    lin = halo.halo_free_reference(s0, clamp="linear", **KW)
    # s (1 - c r) vs s exp(-c r): equal to first order in c r (here c r <= ln(S1/S2) ~ 0.015)
    np.testing.assert_allclose(lin, log, rtol=2e-4)
    assert np.any(lin != log)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    factor=st.sampled_from([2, 3, 4]),
    order=st.sampled_from(["foreground", "background"]),
)
def test_octagonal_envelope_upsampled_keeps_the_bound(seed, factor, order):
    # the map-resolution halo path: envelope at slope * factor per map pixel, then
    # lipschitz_upsample to the frames' resolution; the checker must find no pair above slope
    rng = np.random.default_rng(seed)
    slope = 0.05
    low = np.where(rng.random((12, 10)) < 0.3, rng.uniform(0, 1, (12, 10)), 0.0)
    for method in ("dilate", "lattice"):
        env = halo.lipschitz_envelope(
            low, slope * factor * (1 - 1e-3), order=order, metric="octagonal", method=method
        )
        up, ratio = halo.lipschitz_upsample(env, (12 * factor, 10 * factor), slope)
        assert ratio <= 1.0, method
        check = halo.lipschitz_violations(up, slope, rtol=1e-6)
        assert check.ok, (method, check)


def _chamfer_violations(u: np.ndarray, c: float) -> int:
    """Pixel pairs whose difference exceeds c times the (1, sqrt 2) chamfer distance."""
    h, w = u.shape
    radius = int(math.ceil(float(u.max() - u.min()) / c)) + 1
    count = 0
    for dy in range(0, min(radius, h - 1) + 1):
        for dx in range(-min(radius, w - 1), min(radius, w - 1) + 1):
            if dy == 0 and dx <= 0:
                continue
            d = max(dy, abs(dx)) + (math.sqrt(2) - 1) * min(dy, abs(dx))
            a = u[dy:, max(dx, 0) : w + min(dx, 0)]
            b = u[: h - dy, max(-dx, 0) : w - max(dx, 0)]
            count += int(np.count_nonzero(np.abs(a - b) > c * d * (1 + 1e-9)))
    return count


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    order=st.sampled_from(["foreground", "background"]),
    metric=st.sampled_from(["chessboard", "octagonal"]),
    dtype=st.sampled_from([np.float32, np.float64]),
    noise=st.sampled_from([0.0, 0.3]),
)
def test_lattice_envelope_bounds_keeps_and_is_close_to_the_exact_one(
    seed, order, metric, dtype, noise
):
    # blocky levels (real edges) plus optional sub-step noise: the lattice envelope must
    # bound the map, leave every pixel it does not raise bit for bit, satisfy the slope for
    # every pair (the independent checker) and, for the octagonal metric, the chamfer bound
    # the upsampling relies on; and be within ~0.5 % of the span of the exact envelope
    rng = np.random.default_rng(seed)
    slope = 0.01
    small = rng.uniform(0, 0.3, (5, 6))
    u0 = cv2.resize(small, (29, 23), interpolation=cv2.INTER_NEAREST)
    u0 = (u0 + noise * slope * rng.random(u0.shape)).astype(dtype)
    lat = halo.lipschitz_envelope(u0, slope, order=order, metric=metric, method="lattice")
    exact = halo.lipschitz_envelope(u0, slope, order=order, metric=metric, method="scan")
    assert lat.dtype == u0.dtype
    sign = 1 if order == "foreground" else -1
    assert np.all(sign * (lat - u0) >= 0)
    raised = lat != u0
    assert raised.any()
    check = halo.lipschitz_violations(lat, slope, rtol=1e-6)
    assert check.ok, check
    if metric == "octagonal":
        assert _chamfer_violations(lat.astype(np.float64), slope / halo.OCTAGONAL_EXCESS) == 0
    span = float(u0.max() - u0.min())
    # the lattice runs ~0.5 % below the slope (wider transitions, so further from u0) and
    # rounds raised pixels up by at most ~1/277 of a pixel's step
    assert np.all(sign * (lat.astype(np.float64) - exact) >= -1e-6 * slope)
    assert np.all(sign * (lat.astype(np.float64) - exact) <= 0.006 * span + slope / 200)
    # the same pixels and values without the full-size copy
    raised, new = halo.envelope_raises(u0, slope, order=order, metric=metric)
    np.testing.assert_array_equal(raised, np.flatnonzero(raised_mask := lat != u0))
    np.testing.assert_array_equal(new.astype(u0.dtype), lat[raised_mask])
    # background order is the exact mirror image of foreground order on -u0
    other = "background" if order == "foreground" else "foreground"
    mirror_raised, mirror_new = halo.envelope_raises(-u0, slope, order=other, metric=metric)
    np.testing.assert_array_equal(mirror_raised, raised)
    np.testing.assert_array_equal(-mirror_new, new)


def test_lattice_envelope_falls_back_to_the_exact_scan_for_wide_transitions():
    # a jump 300 pixel steps high does not fit uint16 at 277 levels per step
    u0 = np.zeros((4, 400))
    u0[:, :10] = 300 * 0.01
    lat = halo.lipschitz_envelope(u0, 0.01, metric="octagonal", method="lattice")
    np.testing.assert_array_equal(
        lat, halo.lipschitz_envelope(u0, 0.01, metric="octagonal", method="scan")
    )
    raised, new = halo.envelope_raises(u0, 0.01, metric="octagonal")
    np.testing.assert_array_equal(new, lat.flat[raised])
    assert raised.size == np.count_nonzero(lat != u0)
    with pytest.raises(StackError, match="metric"):
        halo.envelope_raises(u0, 0.01, metric="euclidean")
    with pytest.raises(StackError, match="method='lattice'"):
        halo.lipschitz_envelope(u0, 0.01, metric="euclidean", method="lattice")
