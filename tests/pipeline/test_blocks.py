import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from focusd.pipeline import blocks, halo, io, optics, quality
from focusd.pipeline.errors import StackError

W, H, P = 160, 112, 8
F_NUMBERS = (1.4, 2.8, 5.6)


@pytest.fixture(scope="module")
def block():
    import focusd.drivers.sim.render as render
    import focusd.drivers.sim.scene as scene
    opt = scene.SimOptics(28.0, F_NUMBERS[0], 22.3 / W, W, H, 0.0, 2.5)
    sc = scene.make_scene("occluder")
    lens, fnum = render.focus_aperture_grid(np.linspace(0, 2.5, P), F_NUMBERS)
    noisy = render.simulate_stack(sc, opt, lens, f_numbers=fnum, seed=7)
    clean = render.simulate_stack(sc, opt, lens, f_numbers=fnum, seed=7, noise=False)
    # the paper's doubled halo width (its real lenses'), where narrowing the aperture beside
    # occluders has the most blur to win back
    result = blocks.composite_block(noisy.to_focal_stack(), compare=True, factor=2.0)
    return noisy, clean, result


def _band(ss):
    opt = ss.optics
    a = optics.aperture_radius_mm(opt.focal_length_mm, F_NUMBERS[0])
    per_dpt = a * opt.sensor_distance_mm(1.0) / 1000 / opt.pixel_pitch_mm
    return quality.edge_band(ss.depth_dpt, blur_px_per_dpt=per_dpt)


def test_block_is_sharper_near_depth_edges_halo_free_at_the_cost_of_noise(block):
    noisy, clean, b = block
    truth = io.linear_to_srgb(np.clip(noisy.allinfocus, 0, 1))
    band, near, radius = _band(noisy)
    img, fs = b.result.image / 255, b.focal_stack.image / 255
    # measured: edge band 35.5 dB (block) vs 34.1 dB (f/1.4 stack alone; 29.7 while the
    # simulator's aperture was off centre and shifted the wide aperture's defocus)
    assert quality.psnr(img, truth, band) > quality.psnr(fs, truth, band) + 1.0
    assert quality.psnr(img, truth) > quality.psnr(fs, truth)
    assert quality.bleeding(img, truth, near, band, radius) < quality.bleeding(
        fs, truth, near, band, radius
    )
    # halo-free by the independent per-pixel-aperture checker
    pitch = noisy.optics.pixel_pitch_mm
    check = blocks.block_halo_violations(b.result.final_map, b.aperture_mm, pixel_pitch_mm=pitch)
    assert check.ok, check
    # the price: noise near the edges, measured against the same maps on noise-free frames
    # (measured: block 0.0106 vs stack 0.0053 in the band, 0.0062 vs 0.0053 elsewhere)
    n_block = (b.recompose(noisy.frames) - b.recompose(clean.frames)) / 255
    n_stack = (
        b.recompose(noisy.frames, focal_stack=True) - b.recompose(clean.frames, focal_stack=True)
    ) / 255
    np.testing.assert_array_equal(b.recompose(noisy.frames), b.result.image)
    assert n_block[band].std() > 1.4 * n_stack[band].std()
    assert n_block[~band].std() < 1.5 * n_stack[~band].std()


def test_apertures_narrow_only_beside_occluders_and_tone_is_kept(block):
    noisy, clean, b = block
    f_mm = noisy.optics.focal_length_mm
    a_wide, a_narrow = (optics.aperture_radius_mm(f_mm, n) for n in (F_NUMBERS[0], F_NUMBERS[-1]))
    assert b.aperture_mm.max() == pytest.approx(a_wide) and b.aperture_mm.min() >= a_narrow - 1e-12
    band, near, _ = _band(noisy)
    narrowed = b.aperture_mm < a_wide
    # narrowed pixels lie on the far side of depth edges (the background beside the horse)
    assert np.mean(narrowed[band & ~near]) > 0.5
    assert np.mean(narrowed[~band]) < 0.15
    assert b.result.settings["focus_aperture_block"] is True
    assert b.result.settings["block_f_numbers"] == list(F_NUMBERS)
    np.testing.assert_allclose(b.gains, [1.0, 4.0, 16.0])
    # exposure compensation: the same tone where the narrow apertures are used (noise-free)
    clean_block = b.recompose(clean.frames)
    clean_stack = b.recompose(clean.frames, focal_stack=True)
    lin = [io.srgb_to_linear(np.clip(x / 255, 0, 1)) for x in (clean_block, clean_stack)]
    deep = b.aperture_mm <= a_narrow * 1.01
    assert deep.sum() > 50
    ratio = lin[0][deep].mean() / lin[1][deep].mean()
    assert ratio == pytest.approx(1.0, abs=0.03)


def test_aperture_map_on_a_step_recovers_the_bound():
    # a near plane (right) against a far one (left): ln S jumps by du at column 40
    h, w, pitch, factor = 8, 80, 0.01, 2.0
    du = 0.02
    u0 = np.zeros((h, w))
    u0[:, 40:] = du
    radii = np.array([4.0, 2.0, 1.0])
    a = blocks.aperture_map(u0, radii, pixel_pitch_mm=pitch, factor=factor, levels_per_stop=4)
    ladder_step = 2 ** (-1 / 8)  # four levels per stop, a stop = radius / sqrt(2)
    for col in range(40):
        d = 40 - col  # pixels to the nearest near-plane pixel
        bound = pitch * d / (factor * du * halo.OCTAGONAL_EXCESS)
        expected = min(max(bound, 1.0), 4.0)
        got = a[3, col]
        assert got <= expected * (1 + 1e-9) or got == 1.0, (col, got, expected)
        if bound >= 1.0:
            assert got >= expected * ladder_step * (1 - 1e-9), (col, got, expected)
    np.testing.assert_array_equal(a[:, 40:], 4.0)  # the near side keeps the full aperture
    s = np.exp(blocks.variable_envelope(u0, pitch / (factor * a)))
    assert blocks.block_halo_violations(s, a, pixel_pitch_mm=pitch, factor=factor).ok
    # the focal stack alone (constant widest aperture) moves focus over ~1/c pixels
    assert not blocks.block_halo_violations(
        np.exp(u0), np.full_like(a, 4.0), pixel_pitch_mm=pitch, factor=factor
    ).ok


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    span=st.floats(0.001, 0.1),
)
@example(seed=1, span=0.007601455483573873)
def test_two_passes_give_a_halo_free_upper_bound(seed, span):
    rng = np.random.default_rng(seed)
    u0 = rng.uniform(0, span, (12, 14))
    pitch, factor = 0.01, 2.0
    # pass 1 then pass 2. (The pair bound needs pass 1's structure: only pixels left at the
    # narrowest aperture get raised; an arbitrary aperture map would not be halo-free.)
    a = blocks.aperture_map(u0, [4.0, 2.0, 1.0], pixel_pitch_mm=pitch, factor=factor)
    ladder = 4.0 * 2.0 ** (-np.arange(17) / 8)
    assert np.all(np.min(np.abs(a[..., None] - ladder), axis=-1) < 1e-9)
    u = blocks.variable_envelope(u0, pitch / (factor * a))
    # only the narrowest are moved; the envelope runs in float32, so a pixel that pass 1 found
    # within its 1e-7 tolerance of the bound may move by rounding (seen: 4e-8 in ln S)
    np.testing.assert_allclose(u[a > 1.0], u0[a > 1.0], rtol=0, atol=1e-6)
    assert np.all(u >= u0)
    assert blocks.block_halo_violations(np.exp(u), a, pixel_pitch_mm=pitch, factor=factor).ok
    # with one aperture everywhere it satisfies the plain Eq. 4 checker
    u1 = blocks.variable_envelope(u0, pitch / (factor * 2.0))
    v = halo.halo_violations(np.exp(u1), aperture_radius_mm=2.0, pixel_pitch_mm=pitch)
    assert v.ok, v


def test_block_layout_and_detection(block):
    noisy, _, _ = block
    stack = noisy.to_focal_stack()
    assert blocks.is_block(stack)
    layout = blocks.block_layout(stack.lens_positions_dpt(), stack.f_numbers())
    assert layout.index.shape == (3, P) and list(layout.f_numbers) == list(F_NUMBERS)
    assert np.all(stack.f_numbers()[layout.index[2]] == 5.6)
    wide = blocks.widest_focal_stack(stack)
    assert len(wide) == P and not blocks.is_block(wide)
    assert blocks.block_layout([0, 1, 2], [2.8, 2.8, 2.8]) is None
    with pytest.raises(StackError, match="incomplete: f/4 has 0 frames at lens position 1"):
        blocks.block_layout([0, 1, 0], [2.8, 2.8, 4.0])
    with pytest.raises(StackError, match="not a focus-aperture block"):
        blocks.composite_block(wide)
    assert math.isfinite(b_time := sum(block[2].result.timings.values())) and b_time > 0
