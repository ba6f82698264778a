import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from focusd.pipeline import composite as compositing
from focusd.pipeline import envelope, halo, io, optics, process
from focusd.pipeline.errors import MissingOpticsError, StackError

W, H, Z = 192, 128, 10
F_NUMBER = 1.4


@pytest.fixture(scope="module")
def sim():
    import focusd.drivers.sim.render as render
    import focusd.drivers.sim.scene as scene
    opt = scene.SimOptics(28.0, F_NUMBER, 22.3 / W, W, H, 0.0, 2.5)
    sc = scene.make_scene("occluder")
    ss = render.simulate_stack(sc, opt, np.linspace(0, 2.5, Z), seed=5)
    return render, sc, ss


@pytest.fixture(scope="module")
def prepared(sim):
    _, _, ss = sim
    return process.PreparedStack(ss.to_focal_stack())


@pytest.fixture(scope="module")
def plain(sim):
    # the same frames as a plain folder of images gives them: no lens positions, no optics
    _, _, ss = sim
    return process.PreparedStack(ss.frames)


def _psnr(a, b):
    return float(10 * np.log10(1 / np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2)))


def _to_reference(img, s_from, s_ref):
    # thin-lens breathing: an image taken at sensor distance s_from, in the reference geometry
    m = s_from / s_ref
    c = ((W - 1) / 2, (H - 1) / 2)
    mat = np.array([[m, 0, (1 - m) * c[0]], [0, m, (1 - m) * c[1]]])
    return cv2.warpAffine(
        img,
        mat,
        (W, H),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )


def test_allfocus_beats_every_slice_and_is_halo_free(sim, prepared):
    _, _, ss = sim
    truth = io.linear_to_srgb(np.clip(ss.allinfocus, 0, 1))
    assert prepared.reference_index == ss.reference_index
    assert prepared.units == "dpt"
    best_slice = max(_psnr(f / 255, truth) for f in prepared.frames)
    for halo_on in (False, True):
        r = prepared.composite(mode="allfocus", halo_correction=halo_on)
        assert r.image.shape == (H, W, 3) and r.image.dtype == np.float32
        p = _psnr(r.image / 255, truth)
        # measured (depends on the depth estimate): best slice 28.1, no-halo 34.2, halo 32.4 dB
        # (depth from focus already avoids most halos here; the correction then trades some
        # edge sharpness for safety at this very wide f/1.4)
        assert p > best_slice + (2.0 if not halo_on else 0.5), (halo_on, p, best_slice)
        assert r.depth is prepared.depth  # cached, not recomputed
    a = optics.aperture_radius_mm(28.0, F_NUMBER)
    check = halo.halo_violations(r.final_map, aperture_radius_mm=a, pixel_pitch_mm=22.3 / W)
    assert check.ok, check
    assert np.any(r.final_map != r.preliminary_map)
    json.dumps(r.settings)  # metadata-ready
    assert r.settings["halo"] is True and r.settings["units"] == "dpt"
    assert set(r.timings) >= {"align", "depth", "defocus", "halo", "composite"}


def _wide_truth(sim, focus_dpt, f_number):
    # the renderer at a wider aperture, in the reference slice's geometry
    render, sc, ss = sim
    wide = render.simulate_stack(sc, ss.optics, [focus_dpt], f_numbers=[f_number], noise=False)
    s = lambda p: optics.sensor_distance_mm(p, 28.0)  # noqa: E731
    reference = float(ss.lens_positions_dpt()[ss.reference_index])
    return _to_reference(wide.frames[0], s(focus_dpt), s(reference)).astype(np.float32) / 255


def test_reduced_dof_matches_the_wide_aperture_renderer(sim, prepared):
    _, _, ss = sim
    focus, n_star = 1.25, F_NUMBER / 2  # k = 1: two stops wider than the stack
    truth = _wide_truth(sim, focus, n_star)
    r = prepared.composite(mode="reduced", focus_dpt=focus, f_number_virtual=n_star)
    k = prepared.composite(mode="reduced", focus_dpt=focus, k=1.0)
    np.testing.assert_allclose(k.preliminary_map, r.preliminary_map, rtol=1e-12)
    sharp = prepared.composite(mode="allfocus")
    same_focus_slice = prepared.frames[int(np.argmin(np.abs(ss.lens_positions_dpt() - focus)))]
    p_reduced = _psnr(r.image / 255, truth)
    assert p_reduced > _psnr(sharp.image / 255, truth) + 1.0
    assert p_reduced > _psnr(same_focus_slice / 255, truth) + 0.5
    # foreground-favoured: in the flipped map the near objects have the small sensor
    # distances, so the envelope lowers the map (it raises all-in-focus maps) wherever the
    # depth rests on the pixel's own detail; the other pixels constrain nobody and keep as
    # much of their request as the bound allows, from either side
    assert r.settings["halo_map_order"] == "background"
    trusted = envelope.trusted_pixels(prepared.map_depth, 0.0)
    assert 0.3 < trusted.mean() < 1.0
    assert np.all(r.final_map[trusted] <= r.preliminary_map[trusted])
    assert np.any(r.final_map < r.preliminary_map)
    # (all-in-focus: away from the border the nearer slices do not see, where the map is
    # kept below their reach, and the halo-free ramp to it)
    lo, hi = prepared.coverage()
    seen_by_all = cv2.erode((hi == Z - 1).astype(np.uint8), np.ones((25, 25), np.uint8)) > 0
    inner = trusted & seen_by_all
    assert inner.mean() > 0.3
    assert np.all(sharp.final_map[inner] >= sharp.preliminary_map[inner])
    # C* is zero on the focus plane and grows with distance from it
    assert np.all(np.sign(r.requested_defocus) == np.sign(r.depth_dpt - focus))


def test_without_optics_works_in_slice_index_units(sim):
    _, _, ss = sim
    truth = io.linear_to_srgb(np.clip(ss.allinfocus, 0, 1))
    r = process.composite_stack(ss.frames, preset="balanced")
    assert r.units == "slice_index"
    assert r.settings["lens_positions_dpt"] is None
    # the depth map says what it holds: slice indices here, no dioptres
    assert r.depth_units == "slice_index" and r.depth_dpt is None
    np.testing.assert_array_equal(r.depth_map, r.depth.sorted_index)
    assert r.blur_per_step is not None
    o = ss.optics
    s_mid = optics.sensor_distance_mm(1.25, o.focal_length_mm)
    true_b = o.aperture_radius_mm() * s_mid * (2.5 / (Z - 1)) / 1000 / o.pixel_pitch_mm
    assert r.blur_per_step.px_per_step == pytest.approx(true_b, rel=0.35), (r.blur_per_step, true_b)
    plain = process.PreparedStack(ss.frames, preset="balanced")
    best_slice = max(_psnr(f / 255, truth) for f in plain.frames)
    assert _psnr(r.image / 255, truth) > best_slice + 2.0, (_psnr(r.image / 255, truth), best_slice)
    with pytest.raises(MissingOpticsError, match="supply focal_length_mm") as missing:
        process.PreparedStack(ss.frames).composite(
            mode="reduced", focus_dpt=1.0, f_number_virtual=1.0
        )
    # the error names the pipeline's parameters, never a command-line flag
    assert missing.value.parameter == "focal_length_mm" and "--" not in str(missing.value)


def test_reduced_dof_of_a_plain_folder_is_focused_by_slice_number(sim, prepared, plain):
    _, _, ss = sim
    assert plain.units == "slice_index" and plain.nearest_is_high  # read from focus breathing
    focus = 1.25
    focus_index = (Z - 1) * focus / 2.5  # 4.5: the sweep runs evenly over 0..2.5 dpt
    truth = _wide_truth(sim, focus, F_NUMBER / 2)  # k = 1 is two stops wider
    r = plain.composite(mode="reduced", focus_index=focus_index, k=1.0)
    physical = prepared.composite(mode="reduced", focus_dpt=focus, k=1.0)
    # the two paths agree to about 41.5 dB: the physical one's focus window covers its
    # optics' largest blur, which a plain folder cannot know
    sharp = plain.composite(mode="allfocus")
    assert _psnr(r.image / 255, truth) > _psnr(sharp.image / 255, truth) + 6
    assert _psnr(r.image / 255, physical.image / 255) > 40
    assert r.settings["focus_index"] == focus_index and r.settings["focus_dpt"] is None
    # with lens positions a slice number names the same focus as its distance
    by_index = prepared.composite(mode="reduced", focus_index=focus_index, k=1.0)
    np.testing.assert_array_equal(by_index.image, physical.image)
    assert by_index.settings["focus_dpt"] == pytest.approx(focus)
    assert physical.settings["focus_index"] == pytest.approx(focus_index)
    with pytest.raises(MissingOpticsError, match="focus_index") as by_distance:
        plain.composite(mode="reduced", focus_dpt=focus, k=1.0)
    assert by_distance.value.parameter == "focus_dpt"
    assert "lens_positions_dpt" in by_distance.value.parameters
    with pytest.raises(MissingOpticsError, match="focal_length_mm"):
        plain.composite(mode="reduced", focus_index=focus_index, f_number_virtual=1.0)
    with pytest.raises(StackError, match="not both"):
        prepared.composite(mode="reduced", focus_dpt=focus, focus_index=focus_index, k=1.0)
    for bad in (-0.5, Z - 0.5, float("nan"), "near"):
        with pytest.raises(StackError, match=f"0..{Z - 1}|a number"):
            plain.composite(mode="reduced", focus_index=bad, k=1.0)


def test_index_at_reads_the_slice_a_pixel_is_sharpest_in(sim, prepared, plain):
    _, _, ss = sim
    true_index = (Z - 1) * ss.depth_dpt / 2.5
    # a pixel has a sharpest slice only where it shows detail: ask where the truth has most
    gray = cv2.cvtColor(np.clip(ss.allinfocus, 0, 1).astype(np.float32), cv2.COLOR_RGB2GRAY)
    detail = cv2.boxFilter(gray * gray, -1, (7, 7)) - cv2.boxFilter(gray, -1, (7, 7)) ** 2
    for depth_range in ((2.0, 3.0), (0.0, 1.0)):  # inside the cut-out, on the wall
        inside = (ss.depth_dpt > depth_range[0]) & (ss.depth_dpt < depth_range[1])
        core = cv2.erode(inside.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
        y, x = np.unravel_index(int(np.argmax(np.where(core, detail, -1.0))), core.shape)
        for p in (prepared, plain):
            # measured: 8.6 / 8.9 in the cut-out (truth 8.0), 1.9 on the wall (truth 1.8)
            assert p.index_at(x, y) == pytest.approx(true_index[y, x], abs=1.25)
        # the same median as depth_at, in slices instead of dioptres
        assert prepared.depth_at(x, y) == pytest.approx(prepared.index_at(x, y) * 2.5 / (Z - 1))
    with pytest.raises(StackError, match="outside"):
        plain.index_at(W, 0)


def test_a_focus_slice_of_a_stack_out_of_focus_order_is_a_whole_slice(sim):
    _, _, ss = sim
    order = np.array([3, 0, 7, 1, 9, 4, 2, 8, 5, 6])
    positions = ss.lens_positions_dpt()[order]
    o = ss.optics
    shuffled = process.PreparedStack(
        ss.frames[order], positions, focal_length_mm=o.focal_length_mm, f_number=o.f_number,
        pixel_pitch_mm=o.pixel_pitch_mm, align="none",
    )
    r = shuffled.composite(mode="reduced", focus_index=2, k=1.0)
    assert r.settings["focus_dpt"] == pytest.approx(positions[2])
    assert r.settings["focus_index"] == 2
    with pytest.raises(StackError, match="whole slice"):
        shuffled.composite(mode="reduced", focus_index=2.5, k=1.0)


def test_preview_preset_and_bad_requests(sim, prepared):
    _, _, ss = sim
    r = process.composite_stack(ss.to_focal_stack(), preset="preview", out_dtype="input")
    assert r.settings["halo"] is False and r.image.dtype == np.uint8
    assert r.depth_dpt.shape == (H, W)
    with pytest.raises(StackError, match="focus"):
        prepared.composite(mode="reduced", f_number_virtual=1.0)
    with pytest.raises(StackError, match="exactly one"):
        prepared.composite(mode="reduced", focus_dpt=1.0)
    with pytest.raises(StackError, match="mode"):
        prepared.composite(mode="tilt")
    with pytest.raises(StackError, match="preset"):
        process.PreparedStack(ss.frames, preset="fast")
    with pytest.raises(StackError, match="lens_positions_dpt"):
        process.PreparedStack(ss.frames, [1.0, 2.0])


def test_best_preset_is_halo_free_in_the_euclidean_metric(sim):
    # best's octagonal envelope keeps the Euclidean bound (the brute-force checker's), and so
    # does the exact Euclidean one, which stays available as an option
    _, _, ss = sim
    r = process.composite_stack(ss.to_focal_stack(), preset="best")
    assert r.settings["halo_metric"] == "octagonal"
    a = optics.aperture_radius_mm(28.0, F_NUMBER)
    check = halo.halo_violations(r.final_map, aperture_radius_mm=a, pixel_pitch_mm=22.3 / W)
    assert check.ok, check
    from focusd.pipeline.request import HaloOptions

    r = process.composite_stack(ss.to_focal_stack(), preset="best",
                                halo=HaloOptions(metric="euclidean"))
    assert r.settings["halo_metric"] == "euclidean"
    check = halo.halo_violations(r.final_map, aperture_radius_mm=a, pixel_pitch_mm=22.3 / W)
    assert check.ok, check
    a = optics.aperture_radius_mm(28.0, F_NUMBER)
    check = halo.halo_violations(r.final_map, aperture_radius_mm=a, pixel_pitch_mm=22.3 / W)
    assert check.ok, check


def test_optics_alignment_is_the_thin_lens_breathing(sim):
    _, _, ss = sim
    truth = io.linear_to_srgb(np.clip(ss.allinfocus, 0, 1))
    r = process.composite_stack(ss.to_focal_stack(), align="optics", halo=False)
    assert r.settings["align"] == "optics" and r.reference_index == ss.reference_index
    best_slice = max(_psnr(f / 255, truth) for f in ss.frames)
    assert _psnr(r.image / 255, truth) > best_slice + 2.0
    with pytest.raises(MissingOpticsError, match="focal_length_mm") as missing:
        process.PreparedStack(ss.frames, ss.lens_positions_dpt(), align="optics")
    assert missing.value.parameters == ("focal_length_mm",)


HCI = (
    Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "stacks" / "hci-antinous-lf-16"
)


@pytest.mark.skipif(not HCI.is_dir(), reason="shared data stack hci-antinous-lf-16 not present")
def test_halo_correction_removes_the_halo_on_a_stack_with_true_all_in_focus():
    # A light-field focal stack with its pinhole centre view: a bright bust against a dark,
    # textureless wall, the classic halo case. No optics: slice-index units.
    from focusd.pipeline.stack import read_stack

    stack = read_stack(HCI, glob="slice_*.png")
    gt, _ = io.read_image(HCI / "allinfocus_gt_center_view.png")
    gt = gt[..., :3].astype(np.float64) / 255
    prepared = process.PreparedStack(stack)
    on = prepared.composite(halo_correction=True)
    off = prepared.composite(halo_correction=False)
    assert on.units == "slice_index"
    # known answer: 0.3733 px/view disparity per slice, views up to 4 steps off centre (a
    # square aperture of half-width 1.49 px per slice = a disc of 1.72 px by second moment)
    assert on.blur_per_step.px_per_step == pytest.approx(4 * 0.37333 * (4 / 3) ** 0.5, rel=0.15)
    p_on, p_off = _psnr(on.image / 255, gt), _psnr(off.image / 255, gt)
    # measured: 43.9 dB with halo correction (44.7 with halo_min_confidence=0.3), 41.0 without
    assert p_on > p_off + 2.0, (p_on, p_off)
    assert p_on > 42.0


def test_copy_false_aligns_the_callers_frames_in_place_with_the_same_result(sim, prepared):
    _, _, ss = sim
    st = ss.to_focal_stack()
    frames = st.frames.copy()
    before = frames.copy()
    in_place = process.PreparedStack(
        frames, st.lens_positions_dpt(), focal_length_mm=st.camera.focal_length_mm,
        f_number=st.camera.f_number, pixel_pitch_mm=st.camera.pixel_pitch_mm, copy=False,
    )
    # the stack's own memory holds the aligned slices: no second stack-sized array
    assert np.shares_memory(in_place.frames, frames)
    np.testing.assert_array_equal(in_place.frames, prepared.frames)
    assert not np.array_equal(frames, before)  # breathing moved the far slices
    a = in_place.composite(mode="allfocus").image
    np.testing.assert_array_equal(a, prepared.composite(mode="allfocus").image)
    # the default leaves the caller's frames alone
    process.PreparedStack(st.frames, copy=True)
    np.testing.assert_array_equal(st.frames, ss.to_focal_stack().frames)


def test_warps_beside_depth_pass_their_error_on(sim, monkeypatch):
    # with copy=True the slices are warped on a thread of their own while depth runs; an
    # error there reaches the caller, after depth finished
    from focusd.pipeline import align

    _, _, ss = sim
    st = ss.to_focal_stack()

    def broken(*args, **kwargs):
        raise MemoryError("no room for the warp")

    monkeypatch.setattr(align, "warp_slice", broken)
    with pytest.raises(MemoryError, match="no room for the warp"):
        process.PreparedStack(st)


def test_preview_warps_large_frames_bilinear_and_records_it(sim):
    # preview trades the cubic warp (0.11 s per 12 MP slice) for bilinear (0.01-0.03 s) from
    # 4 MP on, where the warp is about half of its time
    from focusd.pipeline import align

    preview, balanced = process.PRESETS["preview"], process.PRESETS["balanced"]
    assert process.warp_interpolation_for(preview, 2592, 4608) == "linear"  # 12 MP
    assert process.warp_interpolation_for(preview, 1296, 2304) == "cubic"  # 3 MP
    assert process.warp_interpolation_for(balanced, 2592, 4608) == "cubic"
    _, _, ss = sim
    assert process.PreparedStack(ss.to_focal_stack(), preset="preview").composite(
        mode="allfocus").settings["warp_interpolation"] == "cubic"
    p = process.PreparedStack(ss.to_focal_stack(), preset="preview",
                              preset_overrides={"warp_linear_above_mp": 0.01})
    assert p.composite(mode="allfocus").settings["warp_interpolation"] == "linear"
    moved = [i for i, t in enumerate(p.alignment.transforms)
             if not np.allclose(t, np.eye(3)[:2], atol=1e-6)]
    assert moved
    i = moved[0]
    expected = align.warp_slice(ss.frames[i], p.alignment.transforms[i], interpolation="linear")
    np.testing.assert_array_equal(p.frames[i], expected)
    with pytest.raises(StackError, match="warp_interpolation"):
        process.PreparedStack(ss.frames, preset_overrides={"warp_interpolation": "nearest"})
    with pytest.raises(StackError, match="warp_linear_above_mp"):
        process.PreparedStack(ss.frames, preset_overrides={"warp_linear_above_mp": -1})


def test_depth_scale_for_caps_the_depth_megapixels_at_a_whole_factor():
    balanced, preview = process.PRESETS["balanced"], process.PRESETS["preview"]
    assert process.depth_scale_for(balanced, 640, 960) == 1.0  # 0.61 MP: full resolution
    assert process.depth_scale_for(balanced, 1280, 1920) == 0.5
    assert process.depth_scale_for(balanced, 2592, 4608) == 0.25  # 12 MP -> 0.75 MP
    assert process.depth_scale_for(preview, 640, 960) == 0.5
    assert process.depth_scale_for({"depth_scale": 0.5}, 40, 60) == 1.0  # under 32 px
    assert process.depth_scale_for({"depth_scale": 1.0, "depth_max_mp": None}, 4000, 6000) == 1.0


def test_reduced_resolution_depth_is_upsampled_to_the_frames(sim):
    _, _, ss = sim
    p = process.PreparedStack(ss.to_focal_stack(), preset_overrides={"depth_scale": 0.5})
    assert p.depth.extra["scale"] == 0.5
    assert p.depth.depth_dpt.shape == (H, W) and p.depth.index is p.depth.sorted_index
    truth = io.linear_to_srgb(np.clip(ss.allinfocus, 0, 1))
    # measured 36.3 dB (full-resolution depth: 37.5) at this tiny 192x128 size
    assert _psnr(p.composite(mode="allfocus", halo_correction=False).image / 255, truth) > 35.0


def test_depth_options_may_set_the_depth_resolution_themselves(sim):
    # the prepared stack hands depth its full-resolution coverage maps only when depth runs
    # at full resolution: a scale in depth_options is the caller's to set
    _, _, ss = sim
    p = process.PreparedStack(ss.to_focal_stack(), depth_options={"scale": 0.5})
    assert p.map_shape == (H // 2, W // 2)
    assert p.composite(mode="allfocus").image.shape[:2] == (H, W)


def test_maps_at_depth_resolution_are_halo_free_at_the_frames_resolution(sim, prepared):
    # depth (and so the preliminary and halo-free maps) at half resolution; the final map is
    # upsampled for the gather and must still satisfy Eq. 4 pixel by pixel at full size
    _, _, ss = sim
    half = process.PreparedStack(ss.to_focal_stack(), preset_overrides={"depth_scale": 0.5})
    assert half.upsampled and half.map_shape == (H // 2, W // 2)
    a = optics.aperture_radius_mm(28.0, F_NUMBER)
    truth = io.linear_to_srgb(np.clip(ss.allinfocus, 0, 1))
    # (all-in-focus interpolated: the gather below rebuilds that; the default selection
    # chooses among candidates around the same map)
    for kwargs in ({"mode": "allfocus", "interpolation": "interpolate"},
                   {"mode": "reduced", "focus_dpt": 1.0, "k": 1.0}):
        r = half.composite(halo_correction=True, **kwargs)
        assert r.final_map.shape == (H, W) and r.final_map.dtype == np.float64
        check = halo.halo_violations(r.final_map, aperture_radius_mm=a, pixel_pitch_mm=22.3 / W)
        assert check.ok, (kwargs, check)
        assert np.any(r.final_map != r.preliminary_map)
        if kwargs["mode"] == "allfocus":
            # foreground-favoured: the map is only raised, up to the difference of the two
            # interpolations inside one map cell (the final map's cells at concave corners
            # are split into triangles, the preliminary map's are bilinear)
            c = halo.halo_slope_limit(aperture_radius_mm=a, pixel_pitch_mm=22.3 / W)
            assert np.all(np.log(r.final_map) >= np.log(r.preliminary_map) - 2 * c * 2)
            full = prepared.composite(mode="allfocus", halo_correction=True,
                                      interpolation="interpolate")
            # measured 36.9 dB with half-resolution maps vs 36.2 dB at full resolution
            assert _psnr(r.image / 255, truth) > _psnr(full.image / 255, truth) - 1.0
        # the image is the gather of exactly the map the result reports
        plan = compositing.bracket(
            half.slice_sensor_mm, r.final_map, object_rank_map=half.object_rank_map()
        )
        rebuilt = compositing.composite_from_plan(half.frames, plan)
        np.testing.assert_array_equal(rebuilt, r.image)


def test_lipschitz_upsampling_keeps_the_bound_where_bilinear_breaks_it():
    # A concave corner: two cones meet with the full allowed step along both axes of a map
    # cell, where a bilinear patch's gradient is sqrt(2) times the bound.
    slope, factor = 0.01, 4
    y, x = np.mgrid[0:16, 0:16].astype(np.float64)
    low = np.maximum(slope * factor * (x - 8), slope * factor * (y - 8)).clip(0)
    shape = (16 * factor, 16 * factor)
    bilinear = cv2.resize(low.astype(np.float32), shape[::-1], interpolation=cv2.INTER_LINEAR)
    assert not halo.lipschitz_violations(bilinear, slope, max_radius_px=6).ok
    up, ratio = halo.lipschitz_upsample(low, shape, slope)
    assert ratio <= 1.0 + 1e-6
    check = halo.lipschitz_violations(up, slope * (1 + 1e-5), max_radius_px=6)
    assert check.ok, check
    # away from the corner the result is the bilinear one
    np.testing.assert_allclose(up[:24, :24], bilinear[:24, :24], atol=1e-7)


def test_maps_at_depth_resolution_keep_the_bound_in_every_mode(sim):
    _, _, ss = sim
    fs = ss.to_focal_stack()
    half = {"depth_scale": 0.5}
    a = optics.aperture_radius_mm(28.0, F_NUMBER)
    p = process.PreparedStack(fs, preset_overrides=half)
    step = np.where(np.arange(W)[None, :] < W // 2, 0.0, 0.3) * np.ones((H, 1))
    for kwargs in (
        {"mode": "reduced", "focus_dpt": 1.0, "f_number_virtual": 0.7},
        {"mode": "freeform", "defocus_mm": step},
    ):
        r = p.composite(halo_correction=True, **kwargs)
        check = halo.halo_violations(r.final_map, aperture_radius_mm=a, pixel_pitch_mm=22.3 / W)
        assert check.ok, (kwargs["mode"], check)
        assert r.requested_defocus.shape == r.achieved_defocus.shape == (H, W)
    # without optics: slice-index units, the bound measured from the stack
    bare = process.PreparedStack(fs.frames, preset_overrides=half)
    r = bare.composite(mode="allfocus", halo_correction=True)
    assert bare.upsampled and r.units == "slice_index"
    slope = r.settings["halo_slope_per_px"]
    assert halo.lipschitz_violations(r.final_map, slope, rtol=1e-6).ok


def test_sweep_direction_of_a_stack_without_lens_positions(sim):
    # the simulated sweep runs 0 -> 2.5 dpt: far to near. Told so, halo correction keeps the
    # near occluder sharp at its edges; told the opposite, it favours the background there
    _, _, ss = sim
    truth = io.linear_to_srgb(np.clip(ss.allinfocus, 0, 1))
    right = process.PreparedStack(ss.frames, sweep="far-to-near")
    wrong = process.PreparedStack(ss.frames, sweep="near-to-far")
    assert right.nearest_is_high and not wrong.nearest_is_high
    assert any("slice 9 taken as the nearest (sweep='far-to-near')" in n for n in right.notes)
    assert any("slice 0 taken as the nearest (sweep='near-to-far')" in n for n in wrong.notes)
    # unspecified: the registered magnification grows along this sweep (7.5 %), so the last
    # slice is the nearest; without alignment there is no breathing to go by, and
    # near-to-far is assumed
    guessed = process.PreparedStack(ss.frames)
    assert guessed.nearest_is_high
    assert any("magnification grows" in n for n in guessed.notes), guessed.notes
    unaligned = process.PreparedStack(ss.frames, align="none")
    assert not unaligned.nearest_is_high
    assert any("assumed near-to-far" in n for n in unaligned.notes)
    r_right = right.composite(halo_correction=True)
    r_wrong = wrong.composite(halo_correction=True)
    assert r_right.settings["notes"] != r_wrong.settings["notes"]
    p_right, p_wrong = _psnr(r_right.image / 255, truth), _psnr(r_wrong.image / 255, truth)
    assert p_right > p_wrong + 0.3, (p_right, p_wrong)
    # measured: 36.2 vs 35.3 dB
    with_positions = process.PreparedStack(ss.to_focal_stack(), sweep="near-to-far")
    assert with_positions.nearest_is_high
    assert any("ignored" in n for n in with_positions.notes)
    with pytest.raises(StackError, match="sweep must be one of near-to-far, far-to-near"):
        process.PreparedStack(ss.frames, sweep="up")


def test_lens_positions_without_the_other_optics_give_depth_in_dioptres(sim):
    # the composite works in slice-index units (no pixel pitch, no f-number), but the depth
    # is known in dioptres and says so
    _, _, ss = sim
    p = process.PreparedStack(ss.frames, ss.lens_positions_dpt(), focal_length_mm=28.0)
    r = p.composite()
    assert r.units == "slice_index" and r.depth_units == "dpt"
    np.testing.assert_array_equal(r.depth_dpt, p.depth.depth)
    assert float(r.depth_dpt.max()) <= 2.5 + 1e-4 and float(r.depth_dpt.min()) >= -1e-4


def test_downscaled_depth_says_when_clipped_highlights_need_full_resolution(sim):
    # preview's half-resolution depth shrinks a point light to a pixel or two, whose clipped
    # area no longer shows its focus: the stack's notes say so and name the way out, and a
    # stack without clipped highlights gets no such note
    import focusd.drivers.sim.render as render
    from focusd.drivers.sim.scene import SimOptics, make_scene

    opt = SimOptics.preset("dslr", width=240, height=160)
    lights = render.simulate_stack(make_scene("highlights", seed=0), opt,
                                   np.linspace(0, 2.5, 12), seed=0).to_focal_stack()
    notes = process.PreparedStack(lights, preset="preview").notes
    warned = [n for n in notes if n.startswith("clipped highlights reach")]
    assert len(warned) == 1 and "depth at 0.5x resolution" in warned[0]
    assert "preset 'balanced' measures depth at 1x" in warned[0]
    assert not any("clipped highlights" in n for n in process.PreparedStack(lights).notes)
    _, _, ss = sim
    plain = process.PreparedStack(ss.to_focal_stack(), preset="preview").notes
    assert "depth measured at 0.5x resolution" in plain
    assert not any("clipped highlights" in n for n in plain)
