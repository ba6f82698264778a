"""PreparedStack(warp="selected"): only the slices a composite selects are warped (issue 7)."""

import numpy as np
import pytest

from focusd.pipeline import align, compositor, depth, process
from focusd.pipeline.errors import StackError

W, H, Z = 240, 160, 16


@pytest.fixture(scope="module")
def sim():
    import focusd.drivers.sim.render as render
    import focusd.drivers.sim.scene as scene
    opt = scene.SimOptics.preset("dslr", width=W, height=H)
    # a few depth layers: most of the sweep's slices hold no in-focus content
    return render.simulate_stack(scene.make_scene("layers"), opt, np.linspace(0, 2.5, Z), seed=3)


def _optics(ss):
    return {
        "focal_length_mm": ss.optics.focal_length_mm,
        "f_number": ss.optics.f_number,
        "pixel_pitch_mm": ss.optics.pixel_pitch_mm,
    }


def _prepared(ss, frames=None, **kwargs):
    frames = ss.frames if frames is None else frames
    return process.PreparedStack(frames, ss.lens_positions_dpt(), **_optics(ss), **kwargs)


def _psnr(a, b):
    return float(10 * np.log10(1 / np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2)))


def test_allfocus_warps_only_the_selected_slices_and_matches_warping_all(sim):
    ss = sim
    lazy = _prepared(ss, warp="selected")
    assert not lazy.slices_warped.any()  # nothing warped before a composite asks
    # depth is measured on the raw slices, each in its own geometry
    direct = depth.depth_from_focus(
        ss.frames, ss.lens_positions_dpt(), transforms=lazy.alignment.transforms
    )
    np.testing.assert_array_equal(lazy.depth.depth_dpt, direct.depth_dpt)

    # the bracketing gather reads the slices that hold in-focus content, and not every one
    image = lazy.composite(mode="allfocus", interpolation="interpolate").image
    warped = lazy.slices_warped.copy()
    assert warped[lazy.depth.slices_used].all()
    assert 0 < warped.sum() < Z - 2, warped

    # against warping every slice first (the same depth, every slice in the reference geometry)
    eager = _prepared(ss, warp="selected")
    every = eager.frames
    assert eager.slices_warped.all()
    np.testing.assert_array_equal(
        every, align.apply_alignment(ss.frames, eager.alignment.transforms)
    )
    reference = eager.composite(mode="allfocus", interpolation="interpolate").image
    rel = np.abs(image - reference).max() / np.abs(reference).max()
    assert rel <= 1e-3, rel
    # the sharpest-in-focus selection (this sweep's blur grows 0.3 px a slice) warps exactly
    # the slices within half a pixel of blur of some pixel's focus, and matches warping all
    fresh = _prepared(ss, warp="selected")
    chosen = fresh.composite(mode="allfocus")
    assert chosen.settings["interpolation"] == "sharpest"
    h, w = ss.frames.shape[1:3]
    reads = compositor.selection(fresh, lambda a, b: chosen.final_map[a:b])
    np.testing.assert_array_equal(fresh.slices_warped, reads["slices"])
    again = eager.composite(mode="allfocus").image
    assert np.abs(chosen.image - again).max() / np.abs(again).max() <= 1e-3

    # the same as the default (every slice warped up front) against the simulator's truth,
    # and the selection well above the bracketing gather at this blur per slice
    from focusd.pipeline.io import to_srgb8

    truth = to_srgb8(ss.allinfocus) / 255.0
    default = _prepared(ss).composite(mode="allfocus").image
    assert abs(_psnr(chosen.image / 255, truth) - _psnr(default / 255, truth)) < 0.05
    assert _psnr(chosen.image / 255, truth) > _psnr(image / 255, truth) + 1.0


def test_reduced_composite_warps_a_slice_allfocus_left_alone(sim):
    ss = sim
    lazy = _prepared(ss, warp="selected")
    lazy.composite(mode="allfocus")
    unused = np.flatnonzero(~lazy.slices_warped)
    assert unused.size, "the scene should leave some slice unselected by all-in-focus"
    target = int(unused[len(unused) // 2])
    request = {
        "mode": "reduced",
        "focus_dpt": float(ss.lens_positions_dpt()[target]),
        "f_number_virtual": 1.0,
    }
    shallow = lazy.composite(**request).image
    assert lazy.slices_warped[target]  # selected by the shallow plan, so warped now

    eager = _prepared(ss, warp="selected")
    assert eager.warp_slices(range(Z)) == Z  # every slice warped up front
    np.testing.assert_array_equal(shallow, eager.composite(**request).image)
    # the default pipeline (also an all-warped stack) agrees closely; only its depth differs
    default = _prepared(ss).composite(**request).image
    assert np.mean(np.abs(shallow - default)) / np.mean(default) < 0.02


def test_copy_false_warps_the_callers_frames_in_place_slice_by_slice(sim):
    ss = sim
    frames = ss.frames.copy()
    lazy = _prepared(ss, frames, warp="selected", copy=False)
    image = lazy.composite(mode="allfocus").image
    aligned = align.apply_alignment(ss.frames, lazy.alignment.transforms)
    warped = lazy.slices_warped
    # the caller's array: selected slices aligned in place, the others untouched
    np.testing.assert_array_equal(frames[warped], aligned[warped])
    np.testing.assert_array_equal(frames[~warped], ss.frames[~warped])
    assert not np.array_equal(frames[warped], ss.frames[warped])  # breathing moved them
    np.testing.assert_array_equal(image, _prepared(ss, warp="selected").composite().image)
    # reading .frames finishes the job, in the same memory
    assert np.shares_memory(lazy.frames, frames)
    np.testing.assert_array_equal(frames, aligned)


def test_float32_slices_warped_on_demand_stay_in_the_stack_range(sim):
    ss = sim
    linear = (ss.frames.astype(np.float32) / 255.0) ** 2.2
    lazy = _prepared(ss, linear, warp="selected")
    lazy.composite(mode="allfocus")
    assert 0 < lazy.slices_warped.sum() < Z
    # slices warped for the composite and the rest warped now: all clipped to the range
    np.testing.assert_array_equal(
        lazy.frames,
        np.clip(align.apply_alignment(linear, lazy.alignment.transforms),
                linear.min(), linear.max()),
    )


def test_default_warps_everything_up_front_and_bad_warp_is_named(sim):
    ss = sim
    default = _prepared(ss)
    assert default.warp == "all" and default.slices_warped.all()
    assert default.shape == ss.frames.shape
    unaligned = _prepared(ss, align="none", warp="selected")
    assert unaligned.slices_warped.all() and unaligned.frames is ss.frames
    with pytest.raises(StackError, match="warp"):
        _prepared(ss, warp="some")


def test_blur_estimate_without_optics_warps_only_the_slices_it_reads(sim):
    # a stack without optics measures its blur growth per slice on the aligned slices; with
    # warp="selected" only the slices the estimate reads are aligned for it, and it finds
    # exactly what it finds when every slice was aligned first
    ss = sim
    lazy = process.PreparedStack(ss.frames, warp="selected")
    eager = process.PreparedStack(ss.frames)
    assert eager.slices_warped.all() and not lazy.slices_warped.any()
    a, b = lazy.measure_blur_per_step(), eager.measure_blur_per_step()
    assert a.px_per_step == b.px_per_step and a.n_tiles == b.n_tiles
    read = lazy.slices_warped
    assert 3 <= read.sum() < Z, read
    np.testing.assert_array_equal(lazy.frames_for(read)[read], eager.frames[read])


def test_slices_warped_in_the_selections_regime_keep_their_bilinear_luminance(sim):
    from focusd.pipeline.composite import selection_luminance

    ss = sim
    # f/4.5 over 2.5 dpt in 16 slices: the blur grows by 0.16 px per step, the per-pixel
    # selection's regime, which measures sharpness on each slice's bilinear luminance
    prepared = _prepared(ss, warp="selected")
    assert prepared.focus_units.blur_step_px() < compositor.SELECTION_BLUR_PX
    prepared.composite(mode="allfocus")
    kept = prepared.selection_luminance
    warped = np.flatnonzero(prepared.slices_warped)
    assert 0 < warped.size < Z
    for j in range(Z):
        if j not in warped:
            assert kept[j] is None
            continue
        transform = prepared.alignment.transforms[j]
        np.testing.assert_array_equal(
            kept[j], selection_luminance(ss.frames[j], transform, linear=False))
    # the same frames at f/0.56: 1.3 px per step, interpolated between slices: none kept
    optics = {**_optics(ss), "f_number": ss.optics.f_number / 8}
    wide = process.PreparedStack(ss.frames, ss.lens_positions_dpt(), **optics, warp="selected")
    wide.composite(mode="allfocus")
    assert wide.slices_warped.any() and all(v is None for v in wide.selection_luminance)
    prepared.release_frames()
    assert all(v is None for v in prepared.selection_luminance)


def test_past_the_small_blur_regime_the_selection_runs_where_its_measures_fit(sim, monkeypatch):
    """A sweep whose blur grows by more than half a pixel a step (the same frames said to be
    taken at a sixth of the f-number) is still composited by the per-pixel selection, its
    candidates reaching a slice step; a stack whose measures exceed the selection's cache is
    blended, with a note naming the preset that selects, and ``best`` selects all the same."""
    from focusd.pipeline import composite as compositing

    ss = sim
    optics = {**_optics(ss), "f_number": ss.optics.f_number / 6}
    p = process.PreparedStack(ss.frames, ss.lens_positions_dpt(), **optics)
    step = p.focus_units.blur_step_px()
    assert step > compositor.SELECTION_BLUR_PX
    chosen = p.composite(mode="allfocus")
    assert chosen.settings["interpolation"] == "sharpest"
    # half a pixel of blur is less than a step here: the candidates reach a step instead,
    # so every pixel has the slices either side of its depth (two at the least)
    reads = compositor.selection(p, lambda a, b: chosen.final_map[a:b])
    ps = np.asarray(p.focus_units.slice_focus, np.float32)
    count = sum((reads["lower"] <= v) & (v <= reads["upper"]) for v in ps)
    assert count.min() >= 2, count.min()
    monkeypatch.setattr(compositing, "SELECTION_CACHE_BYTES", Z * H * W * 4 - 1)
    assert not compositor.selection_fits(ss.frames.shape)
    blended = p.composite(mode="allfocus")
    assert blended.settings["interpolation"] == "interpolate"
    assert sum("preset 'best' selects" in n for n in blended.settings["notes"]) == 1
    assert p.composite(mode="allfocus").settings["notes"] == blended.settings["notes"]
    best = process.PreparedStack(ss.frames, ss.lens_positions_dpt(), **optics, preset="best")
    assert best.composite(mode="allfocus").settings["interpolation"] == "sharpest"
