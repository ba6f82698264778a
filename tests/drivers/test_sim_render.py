"""The thin-lens renderer recovers the optics it claims: defocus radius, magnification, energy,
partial occlusion; and the sensor model has Poisson-Gaussian statistics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.drivers.sim import textures as tx
from focusd.drivers.sim.render import (
    auto_samples,
    capture,
    focus_aperture_grid,
    lens_samples,
    render_irradiance,
    render_pinhole,
    simulate_scene,
    simulate_stack,
    sweep_positions,
)
from focusd.drivers.sim.scene import Scene, SimOptics, Surface, make_scene


def optics(width=240, height=160, f_number=4.5) -> SimOptics:
    return SimOptics(28.0, f_number, 22.3 / width, width, height, 0.0, 2.5)


def wall(texture, z_mm, width_mm=3000.0, name="wall") -> Surface:
    h, w = texture.shape[:2]
    return Surface(name, texture, tx.full_mask((h, w)), z_mm, (0.0, 0.0), (width_mm, width_mm * h / w), border="mirror")


def black_wall(z_mm=5000.0) -> Surface:
    return wall(tx.flat((16, 16), (0.0, 0.0, 0.0)), z_mm, name="black")


def point_light(x_mm, y_mm, z_mm, *, radius_mm=0.3, radiance=20.0, name="light") -> Surface:
    size = (8 * radius_mm, 8 * radius_mm)
    tex, alpha = tx.emissive_discs((64, 64), size, [(0.0, 0.0)], radius_mm=radius_mm, radiance=radiance)
    return Surface(name, tex, alpha, z_mm, (x_mm, y_mm), size)


def psnr(a, b, peak):
    return 10 * math.log10(peak**2 / float(np.mean((a - b) ** 2)))


def centroid_and_second_moment(image):
    lum = image.sum(axis=2).astype(np.float64)
    rows, cols = np.indices(lum.shape)
    total = lum.sum()
    cy, cx = (lum * rows).sum() / total, (lum * cols).sum() / total
    r2 = (lum * ((rows - cy) ** 2 + (cols - cx) ** 2)).sum() / total
    return (cx, cy), r2


# ------------------------------------------------------------------------------- focus


def test_in_focus_plane_matches_pinhole_and_defocus_does_not():
    opt = optics()
    scene = Scene("t", (wall(tx.photo("astronaut", upsample=1), 1000.0, width_mm=1200.0),))
    pinhole, depth = render_pinhole(scene, opt, 1.0)
    focused = render_irradiance(scene, opt, 1.0, samples=32)
    defocused = render_irradiance(scene, opt, 2.5, samples=32)
    inner = (slice(8, -8), slice(8, -8))
    peak = float(pinhole.max())
    assert psnr(focused[inner], pinhole[inner], peak) > 45
    assert psnr(defocused[inner], pinhole[inner], peak) < 30
    np.testing.assert_allclose(depth, 1.0, rtol=1e-5)


@pytest.mark.parametrize(
    ("z_mm", "focus_dpt", "f_number"),
    [(500.0, 0.0, 1.4), (1000.0, 2.5, 1.4), (400.0, 1.0, 2.0), (2000.0, 2.5, 1.4)],
)
def test_point_light_blur_radius_matches_thin_lens(z_mm, focus_dpt, f_number):
    opt = optics(480, 320, f_number=f_number)
    scene = Scene("point", (point_light(40.0 * z_mm / 1000, -20.0 * z_mm / 1000, z_mm), black_wall()))
    expected = abs(float(opt.blur_radius_px(1000.0 / z_mm, focus_dpt)))
    assert 6 < expected < 30, expected  # measurable, inside the image
    blurred = render_irradiance(scene, opt, focus_dpt)
    sharp, _ = render_pinhole(scene, opt, focus_dpt)
    (bx, by), r2_blurred = centroid_and_second_moment(blurred)
    (sx, sy), r2_sharp = centroid_and_second_moment(sharp)
    # Second moments add under convolution; a uniform disc of radius R has E[r^2] = R^2 / 2.
    radius = math.sqrt(2.0 * (r2_blurred - r2_sharp))
    assert radius == pytest.approx(expected, rel=0.05)
    # The blur disc stays centred on the chief ray.
    assert math.hypot(bx - sx, by - sy) < 0.05 * expected
    # And it is a disc, not a Gaussian: flat inside, nothing beyond the rim.
    lum = blurred.sum(axis=2)
    rows, cols = np.indices(lum.shape)
    r = np.hypot(rows - by, cols - bx)
    inside = lum[r < 0.6 * expected]
    assert inside.std() / inside.mean() < 0.1
    assert lum[r > expected + 3].sum() < 0.01 * lum.sum()


def test_blur_radius_is_right_with_few_samples():
    # The prefilter plus the shrunken spiral keep the kernel's second moment exact for any K.
    opt = optics(480, 320, f_number=1.4)
    scene = Scene("point", (point_light(0.0, 0.0, 500.0), black_wall()))
    expected = abs(float(opt.blur_radius_px(2.0, 0.0)))
    sharp, _ = render_pinhole(scene, opt, 0.0)
    _, r2_sharp = centroid_and_second_moment(sharp)
    for k in (8, 24):
        _, r2 = centroid_and_second_moment(render_irradiance(scene, opt, 0.0, samples=k))
        assert math.sqrt(2.0 * (r2 - r2_sharp)) == pytest.approx(expected, rel=0.05), k


def test_lens_samples_fill_the_disc():
    pts = lens_samples(64, 2.0)
    assert pts.shape == (64, 2)
    assert np.hypot(*pts.T).max() <= 2.0
    # centred (a decentred kernel would move defocused content), with the uniform disc's
    # second moment shrunk for the prefilter, at any count
    for k in (8, 16, 64, 128):
        p = lens_samples(k, 2.0)
        assert np.abs(p.mean(axis=0)).max() < 1e-12, k
        shrink2 = 1.0 - math.pi * 4 * 0.5**2 / k
        assert np.mean(np.sum(p**2, 1)) == pytest.approx(4.0 / 2 * shrink2, rel=1.5 / k), k
    with pytest.raises(ValueError, match="samples"):
        lens_samples(2, 1.0)


def test_auto_samples_grow_with_blur():
    scene = make_scene("occluder")
    small = auto_samples(scene, optics(f_number=16), 1.2)
    large = auto_samples(scene, optics(f_number=1.4), 0.0)
    assert 8 <= small < large <= 128


# ------------------------------------------------------------------------------- geometry


def test_magnification_ratio_matches_sensor_distances():
    opt = optics(320, 214)
    scene = Scene(
        "two lights",
        (point_light(-250.0, 50.0, 1000.0, radius_mm=1.0, name="a"), point_light(250.0, -80.0, 1000.0, radius_mm=1.0, name="b"), black_wall()),
    )
    separations = {}
    for p in (0.0, 2.5):
        img, _ = render_pinhole(scene, opt, p)
        half = img.shape[1] // 2
        (ax, ay), _ = centroid_and_second_moment(img[:, :half])
        (bx, by), _ = centroid_and_second_moment(img[:, half:])
        separations[p] = math.hypot(bx + half - ax, by - ay)
    s0, s1 = opt.sensor_distance_mm(0.0), opt.sensor_distance_mm(2.5)
    assert separations[2.5] / separations[0.0] == pytest.approx(s1 / s0, rel=0.005)
    # Absolute scale: 530 mm apart at 1 m, imaged at S / z, in pixels.
    assert separations[0.0] == pytest.approx(math.hypot(500, 130) * s0 / 1000 / opt.pixel_pitch_mm, rel=0.005)


def test_image_is_upright():
    # A light up and to the left of the axis appears up and to the left in the image.
    opt = optics()
    scene = Scene("ul", (point_light(-300.0, -150.0, 1000.0, radius_mm=2.0), black_wall()))
    img, _ = render_pinhole(scene, opt, 1.0)
    (cx, cy), _ = centroid_and_second_moment(img)
    assert cx < opt.width / 2 - 20 and cy < opt.height / 2 - 20


def test_tilted_plane_depth_truth_is_the_plane():
    opt = optics()
    gravel = tx.photo("gravel", upsample=1)
    ramp = Surface("ramp", gravel, tx.full_mask(gravel.shape[:2]), 750.0, (225.0, 0.0), (1050.0, 1000.0), (1.256, 0.0))
    scene = Scene("ramp", (ramp, black_wall()))
    _, depth = render_pinhole(scene, opt, 2.0)
    s = opt.sensor_distance_mm(2.0)
    cols = np.arange(opt.width) + 0.5 - opt.width / 2
    # z = z0 + g X with X = q z / S  =>  z = z0 / (1 - g q / S).
    z = 750.0 / (1.0 - 1.256 * cols * opt.pixel_pitch_mm / s)
    np.testing.assert_allclose(depth[opt.height // 2], 1000.0 / z, rtol=1e-4)


# ------------------------------------------------------------------------------- energy


@settings(max_examples=15, deadline=None)
@given(
    radiance=st.floats(0.01, 5.0),
    f_number=st.floats(1.2, 22.0),
    focus=st.floats(0.0, 2.5),
    samples=st.integers(4, 40),
)
def test_uniform_scene_renders_its_radiance(radiance, f_number, focus, samples):
    opt = optics(48, 32)
    scene = Scene(
        "uniform",
        (
            Surface("near", tx.flat((8, 8), (radiance,) * 3), tx.ellipse_mask((8, 8)), 600.0, (0.0, 0.0), (150.0, 150.0)),
            wall(tx.flat((8, 8), (radiance,) * 3), 2000.0),
        ),
    )
    img = render_irradiance(scene, opt, focus, f_number=f_number, samples=samples)
    np.testing.assert_allclose(img, radiance, rtol=2e-4)


def test_mean_brightness_is_preserved_under_defocus():
    opt = optics(320, 214, f_number=1.4)
    fine = np.random.default_rng(3).random((512, 768, 3), dtype=np.float32)  # ~1 texel per pixel
    scene = Scene("noise wall", (wall(fine, 2000.0, width_mm=3000.0),))
    sharp, _ = render_pinhole(scene, opt, 2.5)
    blurred = render_irradiance(scene, opt, 2.5)
    assert float(opt.blur_radius_px(0.5, 2.5)) < -8  # strongly defocused
    assert blurred.std() < 0.5 * sharp.std()
    np.testing.assert_allclose(blurred.mean(axis=(0, 1)), sharp.mean(axis=(0, 1)), rtol=0.01)


# ------------------------------------------------------------------------------- occlusion


def occluder_scene(background_texture, occluder_radiance=0.1):
    # An opaque card filling the left half of the view at 0.45 m, over a wall at 2 m. Its mask has
    # 1 mm texels: the texture's resolution is the sharpness of its edge.
    shape = (600, 400)
    card = Surface("card", tx.flat(shape, (occluder_radiance,) * 3), tx.full_mask(shape), 450.0, (-200.0, 0.0), (400.0, 600.0))
    return Scene("edge", (card, wall(background_texture, 2000.0, width_mm=3000.0)))


def test_defocused_occluder_edge_shows_partial_occlusion():
    opt = optics(360, 240, f_number=1.2)
    bright = occluder_scene(tx.flat((8, 8), (1.0,) * 3), occluder_radiance=0.0)
    textured = occluder_scene(tx.noise((512, 768), seed=1), occluder_radiance=0.1)
    radius = abs(float(opt.blur_radius_px(1000 / 450, 0.5)))
    assert radius > 8
    # Focused on the background: the card's edge blurs over it.
    visible = render_irradiance(bright, opt, 0.5, samples=64)[..., 0]  # aperture fraction seeing the wall
    image = render_irradiance(textured, opt, 0.5, samples=64)
    _, depth = render_pinhole(textured, opt, 0.5)
    wall_sharp, _ = render_pinhole(Scene("wall", textured.surfaces[-1:]), opt, 0.5)
    edge_col = opt.width / 2  # the card's edge is on the optical axis
    row = opt.height // 2
    profile = visible[row]
    cols = np.arange(opt.width) + 0.5
    # The transition spans the occluder's blur disc, centred on the geometric edge.
    assert profile[cols < edge_col - radius - 2].max() < 1e-3
    assert profile[cols > edge_col + radius + 2].min() > 1 - 1e-3
    assert np.all(np.diff(profile) >= -1e-4)
    assert abs(np.interp(0.5, profile, cols) - edge_col) < 1.0
    # Inside the blurred edge, the sharp background is seen through the card's blur:
    # image = visible * wall + (1 - visible) * card radiance.
    zone = (visible > 0.2) & (visible < 0.9)
    assert zone.sum() > 100
    predicted = visible[..., None] * wall_sharp + (1 - visible[..., None]) * 0.1
    np.testing.assert_allclose(image[zone], predicted[zone], rtol=0.03, atol=0.003)
    # Depth truth is the front surface where the card is, the wall elsewhere.
    assert np.all(depth[:, cols < edge_col - 1] == pytest.approx(1000 / 450))
    assert np.all(depth[:, cols > edge_col + 1] == pytest.approx(0.5))


def test_no_gaps_or_double_counting_at_depth_edges():
    # Same radiance in front and behind: any gap or overlap at the edge would show.
    opt = optics(240, 160, f_number=1.4)
    scene = occluder_scene(tx.flat((8, 8), (0.3,) * 3), occluder_radiance=0.3)
    for focus in (0.5, 2.2, 1.2):
        np.testing.assert_allclose(render_irradiance(scene, opt, focus), 0.3, rtol=1e-3)


def test_named_scene_renders_without_holes():
    opt = optics(96, 64)
    scene = make_scene("occluder")
    img = render_irradiance(scene, opt, 1.0, samples=16)
    assert img.shape == (64, 96, 3) and img.dtype == np.float32
    assert np.isfinite(img).all() and img.min() >= 0
    # The same view with every material made uniform: no pixel misses the scene.
    flat = Scene("flat", tuple(
        dataclasses.replace(s, texture=np.full((*s.alpha.shape[:2], 3), 0.5, np.float32)) for s in scene.surfaces
    ))
    np.testing.assert_allclose(render_irradiance(flat, opt, 1.0, samples=16), 0.5, rtol=1e-3)


# ------------------------------------------------------------------------------- capture


def decode(frame, bits):
    return tx.srgb_to_linear(frame.astype(np.float64) / ((1 << bits) - 1))


@pytest.mark.parametrize("mean", [0.05, 0.3, 0.7])
def test_capture_noise_is_poisson_gaussian(mean):
    full_well, read_noise = 5000.0, 8.0
    irr = np.full((200, 200, 3), mean, np.float32)
    frame = capture(irr, f_number=2.0, base_f_number=2.0, full_well=full_well, read_noise=read_noise,
                    bit_depth=16, rng=np.random.default_rng(1))
    assert frame.dtype == np.uint16
    lin = decode(frame, 16)
    assert lin.mean() == pytest.approx(mean, rel=0.005)
    expected_var = mean / full_well + (read_noise / full_well) ** 2
    assert lin.var() == pytest.approx(expected_var, rel=0.05)


def test_capture_8bit_clipping_and_aperture():
    irr = np.full((32, 32, 3), 0.2, np.float32)
    irr[:4, :4] = 30.0  # an emissive highlight
    wide = capture(irr, f_number=2.0, base_f_number=2.0, noise=False)
    narrow = capture(irr, f_number=4.0, base_f_number=2.0, noise=False)
    assert wide.dtype == np.uint8
    assert (wide[:4, :4] == 255).all()
    ratio = decode(narrow, 8)[8:, 8:].mean() / decode(wide, 8)[8:, 8:].mean()
    assert ratio == pytest.approx((2.0 / 4.0) ** 2, rel=0.02)
    deep = capture(irr, f_number=4.0, base_f_number=2.0, bit_depth=16, noise=False)
    assert decode(deep, 16)[8:, 8:].mean() == pytest.approx(0.05, rel=1e-3)


def test_capture_is_deterministic_with_a_seed():
    irr = np.random.default_rng(0).random((40, 50, 3), dtype=np.float32)
    a = capture(irr, f_number=4, base_f_number=4, rng=np.random.default_rng(7))
    b = capture(irr, f_number=4, base_f_number=4, rng=np.random.default_rng(7))
    c = capture(irr, f_number=4, base_f_number=4, rng=np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert (a != c).any()
    with pytest.raises(ValueError, match="rng"):
        capture(irr, f_number=4, base_f_number=4)
    with pytest.raises(ValueError, match="bit_depth"):
        capture(irr, f_number=4, base_f_number=4, bit_depth=12, noise=False)


# ------------------------------------------------------------------------------- stacks


def test_simulate_stack_frames_truth_and_reference():
    opt = optics(64, 48)
    scene = make_scene("layers")
    positions = [0.5, 2.0, 1.0]
    sim = simulate_stack(scene, opt, positions, seed=3, samples=8)
    assert sim.frames.shape == (3, 48, 64, 3) and sim.frames.dtype == np.uint8
    assert sim.reference_index == 2  # the middle lens position, 1.0 dpt
    assert [f["lens_position_dpt"] for f in sim.info] == positions
    assert all(f["f_number"] == 4.5 for f in sim.info)
    assert [f["timestamp_ns"] for f in sim.info] == sorted(f["timestamp_ns"] for f in sim.info)
    assert sim.depth_dpt.shape == (48, 64) and sim.allinfocus.shape == (48, 64, 3)
    # Truth is in the reference geometry (the middle of the sweep, as the pipeline's).
    _, ref_depth = render_pinhole(scene, opt, 1.0)
    np.testing.assert_array_equal(sim.depth_dpt, ref_depth)
    truth_depths = 1000.0 / np.array([600.0, 1000.0, 1600.0, 3500.0])
    assert np.abs(sim.depth_dpt[..., None] - truth_depths).min(axis=-1).max() < 1e-5
    again = simulate_stack(scene, opt, positions, seed=3, samples=8)
    np.testing.assert_array_equal(sim.frames, again.frames)
    stack = sim.to_focal_stack()
    assert stack.nearest_focus_index() == 1
    assert stack.camera.focal_length_mm == 28.0


def test_focus_aperture_blocks_are_darker_at_smaller_apertures():
    opt = optics(48, 32)
    lens, fnums = focus_aperture_grid([1.0, 2.0], [2.0, 4.0])
    assert lens == [1.0, 1.0, 2.0, 2.0] and fnums == [2.0, 4.0, 2.0, 4.0]
    scene = Scene("flat", (wall(tx.flat((8, 8), (0.4,) * 3), 1000.0),))
    sim = simulate_stack(scene, opt, lens, f_numbers=fnums, bit_depth=16, noise=False)
    means = [decode(f, 16).mean() for f in sim.frames]
    assert means[1] / means[0] == pytest.approx(0.25, rel=1e-3)
    assert means[0] == pytest.approx(0.4, rel=1e-3)
    with pytest.raises(ValueError, match="one per"):
        simulate_stack(scene, opt, [1.0, 2.0], f_numbers=[2.0])


def test_sweep_positions_and_one_call_simulation():
    opt = SimOptics.preset("dslr", width=64, height=48)
    assert sweep_positions(opt, 5) == pytest.approx([0.0, 0.625, 1.25, 1.875, 2.5])
    assert sweep_positions(opt, 3, near_dpt=2.0, far_dpt=1.0) == pytest.approx([1.0, 1.5, 2.0])
    assert sweep_positions(opt, 1) == [2.5]
    with pytest.raises(ValueError, match="far <= near"):
        sweep_positions(opt, 3, near_dpt=1.0, far_dpt=2.0)
    sim = simulate_scene("occluder", width=48, height=32, slices=3, f_number=2.0, samples=8, bit_depth=16)
    assert sim.frames.shape == (3, 32, 48, 3) and sim.frames.dtype == np.uint16
    assert sim.reference_index == 1 and sim.optics.f_number == 2.0
    assert sim.depth_dpt.max() == pytest.approx(1000 / 450)


@settings(max_examples=12, deadline=None)
@given(focus=st.floats(0.0, 2.5), f_number=st.floats(1.4, 16.0), samples=st.integers(4, 48))
def test_point_light_flux_follows_magnification(focus, f_number, samples):
    # A small light of radiance L and radius r at depth z covers pi r^2 (S / z)^2 / pitch^2
    # pixels in focus; defocus spreads that light but keeps its total.
    opt = optics(96, 64, f_number=f_number)
    radius_mm, radiance, z = 10.0, 10.0, 1000.0  # 1.2 pixels in radius
    scene = Scene("flux", (point_light(150.0, 60.0, z, radius_mm=radius_mm, radiance=radiance), black_wall()))
    s = opt.sensor_distance_mm(focus)
    expected = radiance * math.pi * radius_mm**2 * (s / z) ** 2 / opt.pixel_pitch_mm**2
    flux = float(render_irradiance(scene, opt, focus, samples=samples)[..., 0].sum())
    # Point sampling a 1-pixel light costs up to ~1.5 % depending on its sub-pixel phase.
    assert flux == pytest.approx(expected, rel=0.02)
