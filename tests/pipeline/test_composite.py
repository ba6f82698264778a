import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.pipeline import composite, halo, io, optics
from focusd.pipeline.errors import StackError


def _ramp_stack(z=5, h=4, w=6, c=3, dtype=np.uint8):
    # slice i is the constant 10 * (i + 1): a composite's value says which slices it mixed
    frames = np.empty((z, h, w, c), dtype)
    for i in range(z):
        frames[i] = 10 * (i + 1)
    return frames


def test_interpolates_between_bracketing_slices():
    frames = _ramp_stack()
    positions = [0.0, 1.0, 2.0, 3.0, 4.0]
    target = np.full((4, 6), 1.25)
    out = composite.composite(frames, positions, target)
    assert out.dtype == np.float32 and out.shape == (4, 6, 3)
    np.testing.assert_allclose(out, 20 + 0.25 * 10)
    # clamped to the stack's range at both ends
    np.testing.assert_allclose(composite.composite(frames, positions, target * 0 - 3), 10)
    np.testing.assert_allclose(composite.composite(frames, positions, target * 0 + 9), 50)


def test_object_between_brackets_takes_the_nearer_slice_alone():
    frames = _ramp_stack()
    positions = [0.0, 1.0, 2.0, 3.0, 4.0]
    target = np.full((1, 3), 1.5)
    obj = np.array([[1.2, 1.8, 3.5]])  # inside, inside, outside the bracket [1, 2]
    out = composite.composite(frames[:, :1, :3], positions, target, object_position=obj)
    np.testing.assert_allclose(out[0, :, 0], [20, 30, 25])


def test_nearest_mode_and_unsorted_positions():
    frames = _ramp_stack()
    positions = [4.0, 0.0, 3.0, 1.0, 2.0]  # slice values 10..50 at these positions
    target = np.array([[0.4, 0.6, 3.9, 2.5]])
    out = composite.composite(frames[:, :1, :4], positions, target, mode="nearest")
    np.testing.assert_allclose(out[0, :, 0], [20, 40, 10, 30])
    out = composite.composite(frames[:, :1, :4], positions, target)
    np.testing.assert_allclose(out[0, :, 0], [28, 32, 12, 40], rtol=1e-6)


def test_one_slice_and_dtypes():
    frames = _ramp_stack(z=1, dtype=np.uint16) * 1000
    out = composite.composite(frames, [1.0], np.zeros((4, 6)), out_dtype="input")
    assert out.dtype == np.uint16 and np.all(out == 10000)
    gray = _ramp_stack(c=1)[..., 0]
    out = composite.composite(gray, [0, 1, 2, 3, 4], np.full((4, 6), 0.5), out_dtype="input")
    assert out.shape == (4, 6) and out.dtype == np.uint8 and np.all(out == 15)
    with pytest.raises(StackError, match="same lens position"):
        composite.composite(_ramp_stack(z=2), [1.0, 1.0], np.zeros((4, 6)))
    with pytest.raises(StackError, match="one position per slice"):
        composite.composite(_ramp_stack(z=2), [1.0], np.zeros((4, 6)))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), z=st.integers(2, 6))
def test_gather_matches_a_naive_per_pixel_loop(seed, z):
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, size=(z, 5, 7, 3), dtype=np.uint8)
    positions = rng.permutation(np.linspace(0.0, 3.0, z))
    target = rng.uniform(-0.5, 3.5, size=(5, 7))
    obj = rng.uniform(0, 3, size=(5, 7))
    out = composite.composite(frames, positions, target, object_position=obj)
    ps = np.sort(positions)
    for y in range(5):
        for x in range(7):
            t = np.clip(target[y, x], ps[0], ps[-1])
            j = min(int(np.searchsorted(ps, t, side="right")) - 1, z - 2)
            w = (t - ps[j]) / (ps[j + 1] - ps[j])
            if ps[j] <= obj[y, x] <= ps[j + 1] and 0 < w < 1:
                w = 1.0 if ps[j + 1] - obj[y, x] < obj[y, x] - ps[j] else 0.0
            lo = frames[np.flatnonzero(positions == ps[j])[0], y, x].astype(np.float64)
            hi = frames[np.flatnonzero(positions == ps[j + 1])[0], y, x].astype(np.float64)
            np.testing.assert_allclose(out[y, x], lo * (1 - w) + hi * w, rtol=1e-5, atol=1e-3)


# ---- against the simulator's ground truth --------------------------------------------------

W, H, Z = 192, 128, 10


@pytest.fixture(scope="module")
def sim():
    import focusd.drivers.sim.render as render
    import focusd.drivers.sim.scene as scene
    # a wide aperture so that halos are several pixels wide at this small size
    opt = scene.SimOptics(28.0, 1.4, 22.3 / W, W, H, 0.0, 2.5)
    ss = render.simulate_stack(scene.make_scene("occluder"), opt, np.linspace(0, 2.5, Z), seed=3)
    s = np.asarray(optics.sensor_distance_mm(ss.lens_positions_dpt(), opt.focal_length_mm))
    ref = ss.reference_index
    aligned = np.empty_like(ss.frames)
    c = np.array([(W - 1) / 2, (H - 1) / 2])
    for i in range(Z):  # thin-lens breathing: slice i is scaled by S_i / S_ref
        m = s[i] / s[ref]
        mat = np.array([[m, 0, (1 - m) * c[0]], [0, m, (1 - m) * c[1]]])
        aligned[i] = cv2.warpAffine(
            ss.frames[i],
            mat,
            (W, H),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
    return ss, aligned, s


def _psnr(a, b, mask=None):
    d2 = (np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2
    if mask is not None:
        d2 = d2[mask]
    return float(10 * np.log10(1 / np.mean(d2)))


def _bands(ss):
    depth = ss.depth_dpt
    near = depth > 0.5 * (depth.max() + depth.min())
    edge = (
        cv2.morphologyEx(near.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    )
    o = ss.optics
    blur = abs(o.blur_radius_px(depth.max(), depth.min()))
    dist = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)
    band = dist <= 2 * blur
    return near, band, int(np.ceil(2 * blur))


def _bleeding(img, truth, near, band, radius):
    """Mean fraction of the local foreground colour mixed into far pixels in the band."""
    k = (2 * radius + 1, 2 * radius + 1)
    m = near.astype(np.float32)
    fg = cv2.boxFilter(truth * m[..., None], -1, k, normalize=False)
    cnt = cv2.boxFilter(m, -1, k, normalize=False)[..., None]
    fg = fg / np.maximum(cnt, 1e-6)
    d = fg - truth
    norm2 = np.sum(d * d, axis=2)
    use = band & ~near & (cnt[..., 0] > 0) & (norm2 > 0.02)
    alpha = np.sum((img - truth) * d, axis=2)[use] / norm2[use]
    return float(np.mean(alpha))


def test_allfocus_with_true_depth_beats_every_slice_and_halo_free_stops_bleeding(sim):
    ss, aligned, s_slices = sim
    o = ss.optics
    truth = io.linear_to_srgb(np.clip(ss.allinfocus, 0, 1))
    s_hat = np.asarray(
        optics.sensor_distance_mm(ss.depth_dpt.astype(np.float64), o.focal_length_mm)
    )
    a = optics.aperture_radius_mm(o.focal_length_mm, o.f_number)
    prelim = composite.composite(aligned, s_slices, s_hat, object_position=s_hat) / 255
    s_free = halo.halo_free_sensor_map(s_hat, aperture_radius_mm=a, pixel_pitch_mm=o.pixel_pitch_mm)
    free = composite.composite(aligned, s_slices, s_free, object_position=s_hat) / 255
    assert halo.halo_violations(s_free, aperture_radius_mm=a, pixel_pitch_mm=o.pixel_pitch_mm).ok

    near, band, radius = _bands(ss)
    best_slice = max(_psnr(f / 255, truth) for f in aligned)
    p_prelim, p_free = _psnr(prelim, truth), _psnr(free, truth)
    assert p_prelim > best_slice + 3, (p_prelim, best_slice)
    assert p_free > best_slice + 3, (p_free, best_slice)
    # halos live in the band around depth edges: halo-free wins there
    b_prelim, b_free = _psnr(prelim, truth, band), _psnr(free, truth, band)
    assert b_free > b_prelim + 1.0, (b_free, b_prelim)
    bleed_prelim = _bleeding(prelim, truth, near, band, radius)
    bleed_free = _bleeding(free, truth, near, band, radius)
    assert bleed_prelim > 0.05
    # measured 0.16 -> 0.10 (what remains: the blurred background itself and edge aliasing)
    assert bleed_free < 0.7 * bleed_prelim, (bleed_free, bleed_prelim)


@pytest.mark.parametrize("mode", ["interpolate", "nearest"])
@pytest.mark.parametrize("out_dtype", ["float32", "input"])
def test_blockwise_gather_equals_the_planned_one(mode, out_dtype):
    # composite_target brackets a block of rows at a time (no image-sized plan); it must give
    # the same image as bracket + composite_from_plan, and target_slices exactly the slices read
    rng = np.random.default_rng(3)
    z, h, w = 7, 1100, 1000  # blocks of rows over several worker threads
    frames = rng.integers(0, 65535, (z, h, w, 3), dtype=np.uint16)
    positions = rng.permutation(np.linspace(0.0, 3.0, z))
    target = rng.uniform(-0.5, 1.2, (h, w))  # beyond the range at both ends; slices 5, 6 unused
    obj = composite.object_rank(positions, rng.uniform(0.0, 3.0, (h, w)))
    plan = composite.bracket(positions, target, object_rank_map=obj, mode=mode)
    expected = composite.composite_from_plan(frames, plan, out_dtype=out_dtype)
    got = composite.composite_target(
        frames, positions, lambda y0, y1: target[y0:y1], object_rank_map=obj, mode=mode,
        out_dtype=out_dtype,
    )
    np.testing.assert_array_equal(got, expected)
    used = composite.target_slices(positions, target, (h, w), object_rank_map=obj, mode=mode)
    read = np.zeros(z, bool)
    read[np.unique(plan.lower)] = True
    read[np.unique(plan.upper[plan.weight > 0])] = True
    np.testing.assert_array_equal(used, read)
    assert not used.all()


def test_blockwise_gather_passes_a_failing_target_on():
    # the target's rows are read block by block while earlier blocks are gathered in worker
    # threads: an error part-way through reaches the caller (and nothing hangs)
    frames = np.zeros((3, 900, 400, 3), np.uint8)

    def rows(y0, y1):
        if y0 > 500:
            raise StackError(f"the requested focus ran out at row {y0}")
        return np.zeros((y1 - y0, 400))

    with pytest.raises(StackError, match="ran out"):
        composite.composite_target(frames, [0.0, 1.0, 2.0], rows)
    bad = np.zeros((900, 400))
    bad[700, 3] = np.nan
    with pytest.raises(StackError, match="finite"):
        composite.composite_target(frames, [0.0, 1.0, 2.0], bad)
    # so does target_slices, which brackets the blocks on the same workers
    with pytest.raises(StackError, match="ran out"):
        composite.target_slices([0.0, 1.0, 2.0], rows, (900, 400))
    with pytest.raises(StackError, match="finite"):
        composite.target_slices([0.0, 1.0, 2.0], bad, (900, 400))


@pytest.mark.parametrize("transform", [
    [[1.0, 0.0, 0.5], [0.0, 1.0, 0.5]],      # half a pixel both ways: the least left
    [[1.0, 0.0, 0.25], [0.0, 1.0, 0.0]],
    [[1.012, 0.0, -3.3], [0.0, 1.012, 2.6]],  # breathing: the phase sweeps the frame
    [[0.999, -0.035, 1.2], [0.035, 0.999, -0.7]],  # a rotation (phases not separable)
])
def test_bilinear_noise_gain_is_the_share_of_white_noise_a_warp_leaves(transform):
    from focusd.pipeline.composite import bilinear_noise_gain
    from focusd.pipeline.depth import _LAPLACIAN_3X3

    m = np.array(transform)
    rng = np.random.default_rng(0)
    n, h, w = 400, 96, 128  # noise fields, averaged per pixel
    gain = bilinear_noise_gain(m, (h, w))
    energy, warped_energy = np.zeros((h, w)), np.zeros((h, w))
    for _ in range(n):
        noise = rng.normal(0, 1, (h + 16, w + 16)).astype(np.float32)
        shifted = m.copy()
        shifted[:, 2] += 8  # (the noise is padded by 8 px: the same phases)
        warped = cv2.warpAffine(noise, shifted, (w, h),
                                flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        lap = cv2.filter2D(warped, cv2.CV_32F, _LAPLACIAN_3X3)
        warped_energy += lap.astype(np.float64) ** 2
        energy += cv2.filter2D(noise, cv2.CV_32F, _LAPLACIAN_3X3)[8:-8, 8:-8].astype(np.float64) ** 2
    measured = warped_energy[2:-2, 2:-2] / energy.mean()
    # per pixel within the sampling error of 400 fields (and OpenCV's 1/32 px phase steps)
    error = np.abs(measured - gain[2:-2, 2:-2])
    assert error.mean() < 0.03 and error.max() < 0.25
    assert 0.09 <= gain.min() and gain.max() <= 1.0 + 1e-6


def test_selection_luminance_is_the_bilinear_warp_of_the_encoded_luminance():
    from focusd.pipeline.composite import SELECTION_LUMINANCE_SCALE, selection_luminance
    from focusd.pipeline.depth import encoded_luminance

    rng = np.random.default_rng(1)
    frame = rng.integers(0, 255, (40, 56, 3)).astype(np.uint8)
    own = selection_luminance(frame, None, linear=False)
    assert own.dtype == np.uint16
    np.testing.assert_allclose(own / SELECTION_LUMINANCE_SCALE,
                               encoded_luminance(frame, linear=False), atol=0.6 / 65535)
    m = np.array([[1.01, 0.0, 0.4], [0.0, 1.01, -0.3]])
    warped = cv2.warpAffine(frame, m, (56, 40), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                            borderMode=cv2.BORDER_REPLICATE)
    np.testing.assert_allclose(selection_luminance(frame, m, linear=False) / 65535.0,
                               encoded_luminance(warped, linear=False), atol=0.6 / 65535)


@pytest.mark.parametrize("band", [(0, 40), (17, 29), (50, 64), (3, 4)])
def test_candidate_measures_over_the_candidate_rows_equal_the_whole_frames(band):
    """A slice is measured only over the rows it is a candidate in (and the measure's reach
    beyond them): there its measure is the whole frame's, bit for bit, and -inf elsewhere."""
    from focusd.pipeline.depth import encoded_luminance, focus_measure

    rng = np.random.default_rng(5)
    z, h, w = 3, 64, 48
    frames = rng.integers(0, 256, (z, h, w, 3), dtype=np.uint8)
    p = np.array([0.0, 1.0, 2.0])
    lo = np.full((h, w), 5.0, np.float32)  # no slice is a candidate ...
    hi = np.full((h, w), 5.0, np.float32)
    lo[band[0]:band[1], 7:30] = 0.5  # ... but slices 1 and 2 in a block of rows
    nearest = np.zeros((h, w), np.intp)  # (slice 0, the nearest everywhere: all rows)
    for j, e, candidate, _ in composite._candidate_measures(
            frames, p, [0, 1, 2], lo, hi, nearest, linear=False, white=1.0,
            window=composite.SELECTION_WINDOW):
        whole = focus_measure(encoded_luminance(frames[j], linear=False), measure="lape",
                              window=composite.SELECTION_WINDOW)
        np.testing.assert_array_equal(e[candidate], whole[candidate])
        assert np.all(e[~candidate] == -np.inf)
        assert candidate.sum() == (h * w if j == 0 else (band[1] - band[0]) * 23)
