"""Simulator optics presets, materials and named scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.drivers.sim import textures as tx
from focusd.drivers.sim.render import render_pinhole
from focusd.drivers.sim.scene import SCENES, Scene, SimOptics, Surface, make_scene

REQUIRED_SCENES = ("occluder", "tilted", "layers", "textureless", "highlights")


@pytest.fixture(scope="module")
def scenes():
    return {name: make_scene(name) for name in SCENES}


# ------------------------------------------------------------------------------- optics


def test_dslr_preset_keeps_the_sensor_width():
    opt = SimOptics.preset("dslr", width=960, height=640)
    assert (opt.focal_length_mm, opt.f_number) == (28.0, 4.5)
    assert opt.pixel_pitch_mm == pytest.approx(22.3 / 960)
    assert opt.pixel_pitch_mm * opt.width == pytest.approx(22.3)
    assert (opt.lens_min_dpt, opt.lens_max_dpt) == (0.0, 2.5)
    small = SimOptics.preset("dslr", width=160, height=120)
    assert small.pixel_pitch_mm * 160 == pytest.approx(22.3)


def test_picam3_preset():
    opt = SimOptics.preset("picam3", width=4608, height=2592)
    assert (opt.focal_length_mm, opt.f_number) == (4.74, 1.8)
    assert opt.pixel_pitch_mm == pytest.approx(0.0014, rel=0.001)
    assert (opt.lens_min_dpt, opt.lens_max_dpt) == (0.0, 10.0)


def test_thin_lens_relations():
    opt = SimOptics.preset("dslr", width=960, height=640)
    assert opt.sensor_distance_mm(0.0) == pytest.approx(28.0)
    # 1/S + 1/z = 1/f at z = 400 mm.
    s = opt.sensor_distance_mm(2.5)
    assert 1 / s + 1 / 400.0 == pytest.approx(1 / 28.0)
    assert opt.aperture_radius_mm() == pytest.approx(28 / 9)
    assert opt.aperture_radius_mm(2.0) == pytest.approx(7.0)
    # Eq. 1: C = A (1 - S / S_hat); an object at 1 m seen with focus at infinity.
    s_hat = opt.sensor_distance_mm(1.0)
    expected = (28 / 9) * (1 - 28.0 / s_hat) / opt.pixel_pitch_mm
    assert float(opt.blur_radius_px(1.0, 0.0)) == pytest.approx(expected, rel=1e-9)
    assert float(opt.blur_radius_px(0.0, 1.0)) < 0 < float(opt.blur_radius_px(1.0, 0.0))
    with pytest.raises(ValueError, match="focal length"):
        opt.sensor_distance_mm(40.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"f_number": 0.0}, "f_number"),
        ({"pixel_pitch_mm": -1.0}, "pixel_pitch_mm"),
        ({"width": 4}, "width"),
        ({"lens_max_dpt": 100.0}, "lens range"),
    ],
)
def test_bad_optics_name_the_parameter(kwargs, match):
    base = {"focal_length_mm": 28.0, "f_number": 4.5, "pixel_pitch_mm": 0.02, "width": 64, "height": 48}
    with pytest.raises(ValueError, match=match):
        SimOptics(**{**base, **kwargs})
    with pytest.raises(ValueError, match="preset"):
        SimOptics.preset("hasselblad")


# ------------------------------------------------------------------------------- materials


@settings(max_examples=50, deadline=None)
@given(st.floats(0.0, 1.0))
def test_srgb_round_trip(value):
    back = tx.srgb_to_linear(tx.linear_to_srgb(np.array([value], np.float32)))
    assert back[0] == pytest.approx(value, abs=1e-5)


def test_srgb_known_values():
    assert float(tx.srgb_to_linear(np.float32(0.5))) == pytest.approx(0.2140, abs=1e-4)
    assert float(tx.linear_to_srgb(np.float32(0.18))) == pytest.approx(0.4614, abs=1e-4)


def test_photo_is_linear_and_detailed():
    srgb_mean = 0.0
    try:
        import skimage.data

        srgb_mean = skimage.data.astronaut().mean() / 255
    except ImportError:
        pytest.skip("scikit-image not installed")
    face = tx.photo("astronaut", detail=0.0, upsample=1)
    assert face.shape == (512, 512, 3) and face.dtype == np.float32
    assert 0 <= face.min() and face.max() <= 1
    assert face.mean() < srgb_mean  # linear light is darker than its sRGB code values
    grainy = tx.photo("astronaut", detail=0.1, upsample=2)
    assert grainy.shape == (1024, 1024, 3)
    with pytest.raises(ValueError, match="choose one of"):
        tx.photo("mona-lisa")


def test_masks_and_procedurals():
    for mask, lo, hi in ((tx.ellipse_mask((60, 90)), 0.7, 0.85), (tx.rounded_rect_mask((60, 90)), 0.95, 1.0), (tx.silhouette_mask(), 0.2, 0.5)):
        assert mask.dtype == np.float32 and 0 <= mask.min() and mask.max() <= 1
        assert lo < mask.mean() < hi
    ellipse = tx.ellipse_mask((200, 300))
    assert ellipse.mean() == pytest.approx(math.pi / 4, abs=0.01)
    assert tx.noise((64, 64), seed=1).std() > 0.02
    np.testing.assert_array_equal(tx.noise((32, 32), seed=4), tx.noise((32, 32), seed=4))
    assert np.ptp(tx.flat((4, 5), (0.1, 0.2, 0.3)), axis=(0, 1)).max() == 0
    board = tx.checker((64, 64), squares=4)
    assert set(np.unique(board)) == {np.float32(0.05), np.float32(0.8)}


def test_emissive_discs_paint_the_requested_lights():
    tex, alpha = tx.emissive_discs((200, 100), (100.0, 50.0), [(0.0, 0.0), (30.0, -10.0)], radius_mm=2.0, radiance=[10.0, 40.0])
    area_mm2 = alpha.sum() * 0.5 * 0.5
    assert area_mm2 == pytest.approx(2 * math.pi * 4.0, rel=0.03)
    assert tex.max() == pytest.approx(40.0)
    assert tex[50, 100, 0] == pytest.approx(10.0)  # the centre disc


def test_surface_validation_names_the_problem():
    tex, alpha = tx.flat((4, 4)), tx.full_mask((4, 4))
    with pytest.raises(ValueError, match="alpha shape"):
        Surface("s", tex, tx.full_mask((3, 4)), 1000.0)
    with pytest.raises(ValueError, match="depth"):
        Surface("s", tex, alpha, 100.0, (0.0, 0.0), (1000.0, 1000.0), (1.0, 0.0))  # crosses z = 0
    with pytest.raises(ValueError, match="border"):
        Surface("s", tex, alpha, 1000.0, border="wrap")
    with pytest.raises(ValueError, match="0..1"):
        Surface("s", tex, alpha * 2, 1000.0)
    with pytest.raises(ValueError, match="no surfaces"):
        Scene("empty", ())


def test_prefiltered_levels_keep_mean_and_shrink():
    surface = Surface("noise", tx.noise((128, 128), seed=2), tx.ellipse_mask((128, 128)), 1000.0, (0.0, 0.0), (200.0, 200.0))
    levels = surface.levels
    assert len(levels) > 6
    total = surface.texture[..., 0] * surface.alpha
    for lev in levels:
        # Premultiplied colour and alpha integrate to the same totals at every level.
        area = 1.0 / lev.scale**2
        assert lev.image[..., 0].sum() * area == pytest.approx(total.sum(), rel=0.02)
        assert lev.image[..., 3].sum() * area == pytest.approx(surface.alpha.sum(), rel=0.02)
    assert [lev.sigma for lev in levels] == sorted(lev.sigma for lev in levels)
    assert levels[-1].image.shape[0] < 128


# ------------------------------------------------------------------------------- named scenes


def test_registry_lists_the_required_scenes():
    for name in REQUIRED_SCENES:
        assert name in SCENES and SCENES[name]
    with pytest.raises(ValueError, match="occluder"):
        make_scene("nonsense")


@pytest.mark.parametrize("name", REQUIRED_SCENES)
@pytest.mark.parametrize("lens_dpt", [0.0, 2.5])
def test_scenes_fill_the_dslr_view(scenes, name, lens_dpt):
    opt = SimOptics.preset("dslr", width=96, height=64)
    image, depth = render_pinhole(scenes[name], opt, lens_dpt)
    assert np.isfinite(image).all()
    assert (depth > 0).all(), "some chief rays miss every surface"
    far, near = scenes[name].depth_range_dpt()
    assert far - 1e-6 <= depth.min() and depth.max() <= near + 1e-6


def test_scene_depths_match_their_descriptions(scenes):
    opt = SimOptics.preset("dslr", width=96, height=64)
    expect_mm = {"occluder": [2000, 450], "layers": [3500, 1600, 1000, 600], "textureless": [2500, 1200, 800]}
    for name, distances in expect_mm.items():
        _, depth = render_pinhole(scenes[name], opt, 2.5)
        values = np.unique(np.round(depth, 4))
        np.testing.assert_allclose(values, np.sort(1000.0 / np.array(distances)), atol=1e-4)
    _, ramp = render_pinhole(scenes["tilted"], opt, 2.5)
    assert ramp[:, 2].mean() > 1.8 and ramp[:, -3].mean() < 0.75  # 0.5 m at the left, 1.5 m right
    assert (np.diff(ramp[32]) < 0).all()


def test_highlights_are_emissive(scenes):
    radiance = max(s.texture.max() for s in scenes["highlights"].surfaces)
    assert radiance >= 5.0
    opt = SimOptics.preset("dslr", width=192, height=128)
    image, _ = render_pinhole(scenes["highlights"], opt, 1.0)
    assert image.max() > 2.0  # would clip at capture


def test_textureless_wall_is_flat(scenes):
    wall = next(s for s in scenes["textureless"].surfaces if s.name == "wall")
    assert np.ptp(wall.texture, axis=(0, 1)).max() == 0
    textured = [s for s in scenes["textureless"].surfaces if s.name != "wall"]
    assert all(s.texture.std() > 0.01 for s in textured)


def test_seed_changes_grain_not_geometry():
    a, b = make_scene("layers", seed=0), make_scene("layers", seed=1)
    assert [s.z0_mm for s in a.surfaces] == [s.z0_mm for s in b.surfaces]
    assert not np.array_equal(a.surfaces[0].texture, b.surfaces[0].texture)
    np.testing.assert_array_equal(make_scene("layers", seed=1).surfaces[0].texture, b.surfaces[0].texture)
