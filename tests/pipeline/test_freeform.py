import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.pipeline import freeform, halo, optics, process
from focusd.pipeline.errors import MissingOpticsError, StackError

W, H, Z = 192, 128, 8
F_NUMBER = 1.4
# the "layers" scene: cup 0.6 m, cat 1.0 m, rocket card 1.6 m, background 3.5 m
OBJECTS = {"cup": 1000 / 600, "cat": 1.0, "rocket": 1000 / 1600, "background": 1000 / 3500}


@pytest.fixture(scope="module")
def sim():
    import focusd.drivers.sim.render as render
    import focusd.drivers.sim.scene as scene
    opt = scene.SimOptics(28.0, F_NUMBER, 22.3 / W, W, H, 0.0, 2.5)
    ss = render.simulate_stack(scene.make_scene("layers"), opt, np.linspace(0, 2.5, Z), seed=1)
    prepared = process.PreparedStack(ss.to_focal_stack())
    masks = {n: np.abs(ss.depth_dpt - v) < 0.05 for n, v in OBJECTS.items()}
    return ss, prepared, masks


def _inner(mask, r=4):
    k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
    return cv2.erode(mask.astype(np.uint8), k).astype(bool)


def _stroke(kind, mask, *, radius=3.0, strength=1.0):
    # a short scribble near the middle of the object
    ys, xs = np.nonzero(_inner(mask, 6))
    cy, cx = np.median(ys), np.median(xs)
    near = np.argsort((ys - cy) ** 2 + (xs - cx) ** 2)[:40:8]
    points = [[float(xs[j]), float(ys[j])] for j in near]
    return {"kind": kind, "points": points, "radius_px": radius, "strength": strength}


def _sharpness(image, mask):
    # mean |Laplacian| after a light blur (so sensor noise does not count as detail)
    g = cv2.cvtColor(np.clip(image, 0, 255).astype(np.float32), cv2.COLOR_RGB2GRAY)
    g = cv2.GaussianBlur(g, (0, 0), 0.8)
    return float(np.mean(np.abs(cv2.Laplacian(g, cv2.CV_32F))[_inner(mask)]))


def _halo_check(sim_optics, final_map):
    a = optics.aperture_radius_mm(sim_optics.focal_length_mm, sim_optics.f_number)
    return halo.halo_violations(
        final_map, aperture_radius_mm=a, pixel_pitch_mm=sim_optics.pixel_pitch_mm
    )


def _blur_the_cat(prepared, masks):
    """Pilot strokes on the cup and the cat, then a defocus stroke on the cat: (the pilot's
    range, the edit, the composite) after checking that only the cat lost its detail."""
    pilot_strokes = [_stroke("pilot", masks["cup"]), _stroke("pilot", masks["cat"])]
    pilot_edit = freeform.freeform_defocus(prepared, pilot_strokes)
    pilot = prepared.composite(mode="freeform", defocus_px=pilot_edit.defocus_px)
    edit = freeform.freeform_defocus(prepared, [*pilot_strokes, _stroke("defocus", masks["cat"])])
    result = prepared.composite(mode="freeform", defocus_px=edit.defocus_px)
    before = {n: _sharpness(pilot.image, m) for n, m in masks.items()}
    after = {n: _sharpness(result.image, m) for n, m in masks.items()}
    assert after["cat"] < 0.6 * before["cat"], (before, after)
    for other in ("cup", "rocket", "background"):
        assert after[other] == pytest.approx(before[other], rel=0.1), (other, before, after)
    return pilot_edit.pilot_range_dpt, edit, result


def test_defocus_stroke_blurs_its_object_only_and_stays_halo_free(sim):
    ss, prepared, masks = sim
    # measured: cat 13.0 -> 5.6 (57 % drop); cup, rocket and background within 1 %
    (far, near), edit, result = _blur_the_cat(prepared, masks)
    # the pilot range spans the two stroked objects' depths
    assert far == pytest.approx(OBJECTS["cat"], abs=0.1)
    assert near == pytest.approx(OBJECTS["cup"], abs=0.1)
    # the spread markup fills the cat and stops at its depth edges (measured median 0.97 inside,
    # 95th percentile < 0.006 on the other objects from 2 px off their edges)
    cat_d = edit.markup[_inner(masks["cat"])]
    assert np.median(cat_d) > 0.8 and np.mean(cat_d) > 0.6
    for other in ("cup", "rocket", "background"):
        assert np.percentile(edit.markup[_inner(masks[other], 2)], 95) < 0.05, other
    # requested blur on the cat is now several pixels; the achieved blur follows it
    assert np.median(np.abs(edit.defocus_px[_inner(masks["cat"])])) > 2.5
    assert np.median(np.abs(result.achieved_defocus[_inner(masks["cat"])])) > 1.2
    check = _halo_check(ss.optics, result.final_map)
    assert check.ok, check


def test_focus_stroke_sharpens_a_blurry_object(sim):
    ss, prepared, masks = sim
    strokes = [_stroke("pilot", masks["cup"])]
    pilot_edit = freeform.freeform_defocus(prepared, strokes)
    pilot = prepared.composite(mode="freeform", defocus_mm=pilot_edit.defocus_mm)
    c0_cat = np.median(np.abs(pilot_edit.pilot_defocus_px[_inner(masks["cat"])]))
    assert c0_cat > 1.0  # focused on the cup, the cat is blurred in the pilot

    c_star, markup, pilot_range = freeform.freeform_defocus(
        prepared, [*strokes, _stroke("focus", masks["cat"])]
    )
    assert pilot_range == pilot_edit.pilot_range_dpt
    assert np.median(markup[_inner(masks["cat"])]) < -0.8
    assert np.median(np.abs(c_star[_inner(masks["cat"])])) < 0.25 * c0_cat
    result = prepared.composite(mode="freeform", defocus_mm=c_star * ss.optics.pixel_pitch_mm)
    allfocus = prepared.composite(mode="allfocus")
    # measured: cat 6.3 in the pilot -> 12.9 (all-in-focus 10.6); background unchanged
    assert _sharpness(result.image, masks["cat"]) > 1.5 * _sharpness(pilot.image, masks["cat"])
    assert _sharpness(result.image, masks["cat"]) > 0.9 * _sharpness(allfocus.image, masks["cat"])
    bg = masks["background"]
    assert _sharpness(result.image, bg) == pytest.approx(_sharpness(pilot.image, bg), rel=0.1)
    assert _halo_check(ss.optics, result.final_map).ok


def test_no_strokes_is_allfocus_and_pilot_mask_works(sim):
    ss, prepared, masks = sim
    edit = freeform.freeform_defocus(prepared, [])
    assert edit.pilot_range_dpt is None and not edit.defocus_px.any()
    # a brush on the rocket, half a focus window inside the frame: at the frame's edge the
    # less magnified (farther) slices' windows reach past the view, onto what lies beyond it
    rocket = _inner(masks["rocket"])
    edge = prepared.depth.window // 2
    rocket[:edge], rocket[-edge:], rocket[:, :edge], rocket[:, -edge:] = False, False, False, False
    by_mask = freeform.freeform_defocus(prepared, pilot_mask=rocket)
    lo, hi = by_mask.pilot_range_dpt
    assert lo <= OBJECTS["rocket"] + 0.1 and hi >= OBJECTS["rocket"] - 0.1 and hi - lo < 0.3
    # composite_freeform does both steps and records the pilot range
    result, e2 = freeform.composite_freeform(
        prepared, [_stroke("defocus", masks["cup"])], halo_correction=False
    )
    assert result.settings["mode"] == "freeform"
    assert result.settings["freeform"]["strokes"] == 1
    assert (
        np.median(e2.markup[_inner(masks["cup"])]) > 0.5
    )  # measured 0.79 (the cup has strong colour edges)


def test_max_blur_px_sets_the_blur_at_full_strength(sim):
    _, prepared, masks = sim
    edit = freeform.freeform_defocus(prepared, [_stroke("defocus", masks["cat"])], max_blur_px=12.0)
    cat = _inner(masks["cat"])
    assert np.median(edit.markup[cat]) > 0.8
    # all-in-focus pilot (C0* = 0): the requested blur is D times max_blur_px
    np.testing.assert_allclose(np.abs(edit.defocus_px[cat]), 12.0 * edit.markup[cat], rtol=1e-5)
    with pytest.raises(StackError, match="max_blur_px"):
        freeform.freeform_defocus(prepared, [], max_blur_px=-1)


@pytest.fixture(scope="module")
def bare(sim):
    # the same frames as a plain folder gives them: no optics, no lens positions
    ss, _, _ = sim
    return process.PreparedStack(ss.frames)


def test_freeform_without_optics_works_in_measured_slice_steps(sim, bare):
    ss, prepared, masks = sim
    assert bare.units == "slice_index" and bare.nearest_is_high  # read from focus breathing
    # a zero request is the interpolated all-in-focus composite, bit for bit (the default
    # all-in-focus selects the sharpest candidate per pixel instead)
    zero = bare.composite(mode="freeform", defocus_px=np.zeros((H, W)))
    np.testing.assert_array_equal(
        zero.image, bare.composite(mode="allfocus", interpolation="interpolate").image)
    # the same strokes as with optics: the pilot range is in slice ranks, the defocus stroke
    # blurs the cat only (measured: cat 7.0 -> 2.2, cup, rocket and background within 5 %;
    # pilot range 2.84..4.74 slices, truth 2.80..4.67; with and without optics 44.5 dB apart)
    (lo, hi), edit, result = _blur_the_cat(bare, masks)
    rank = lambda dpt: (Z - 1) * dpt / 2.5  # noqa: E731  (the sweep is 0..2.5 dpt)
    assert lo == pytest.approx(rank(OBJECTS["cat"]), abs=0.5)
    assert hi == pytest.approx(rank(OBJECTS["cup"]), abs=0.5)
    assert edit.defocus_mm is None  # no pixel pitch
    # a defocus map in pixels asks for the same blur with or without optics (the blur per
    # slice step is measured instead of computed): the two composites agree closely
    physical = prepared.composite(mode="freeform", defocus_px=edit.defocus_px)
    diff = np.abs(result.image.astype(np.float64) - physical.image)
    assert 10 * np.log10(255**2 / np.mean(diff**2)) > 35
    # Eq. 1's sign: the requested and achieved maps agree in sign where the blur is large
    big = np.abs(result.requested_defocus) > 2
    assert np.mean(np.sign(result.achieved_defocus[big]) ==
                   np.sign(result.requested_defocus[big])) > 0.95


def test_freeform_without_optics_errors_name_the_fix(sim, bare):
    ss, _, _ = sim
    with pytest.raises(StackError, match="one defocus map"):
        bare.composite(mode="freeform")
    with pytest.raises(StackError, match="one defocus map"):
        bare.composite(mode="freeform", defocus_px=np.zeros((H, W)), defocus_mm=np.zeros((H, W)))
    with pytest.raises(MissingOpticsError, match="defocus_px"):
        bare.composite(mode="freeform", defocus_mm=np.zeros((H, W)))
    with pytest.raises(StackError, match="finite"):
        bare.composite(mode="freeform", defocus_px=np.zeros((H, W + 1)))
    two = process.PreparedStack(ss.frames[:2], align="none")
    with pytest.raises(MissingOpticsError, match="blur growth per slice"):
        freeform.freeform_defocus(two, [])
    # identical flat slices show no blur growth at all: the same error, naming the optics
    flat = process.PreparedStack(np.full((4, H, W, 3), 128, np.uint8), align="none")
    with pytest.raises(MissingOpticsError, match="too little in blur.*focal_length_mm") as exc:
        freeform.freeform_defocus(flat, [])
    assert "focal_length_mm" in exc.value.parameters
    assert np.all(flat.composite(mode="reduced", focus_index=1.5, k=1.0).image == 128)


# ---- strokes: parsing, bounds, rasterisation ----------------------------------------------


def _one(**overrides):
    s = {"kind": "focus", "points": [[1, 2], [5, 6]], "radius_px": 2, "strength": 0.5}
    s.update(overrides)
    return s


@pytest.mark.parametrize(
    ("stroke", "message"),
    [
        (_one(kind="blurry"), "kind 'blurry' is unknown"),
        (_one(points=[[1, 2], [50, 6]]), r"point 1 \(50, 6\) is outside the 20x10 image"),
        (_one(points=[[-1, 2]]), "outside"),
        (_one(points=[]), "non-empty"),
        (_one(points=[[1, "a"]]), "point 0 y must be a number"),
        (_one(strength=1.5), "strength must be in 0..1"),
        (_one(radius_px=0), "radius_px must be in"),
        (_one(colour="red"), "unknown field"),
        ({"kind": "focus", "points": [[1, 1]]}, "radius_px is missing"),
    ],
)
def test_bad_strokes_are_named(stroke, message):
    with pytest.raises(freeform.StrokeError, match=message):
        freeform.parse_strokes([stroke], shape=(10, 20))


def test_stroke_counts_are_bounded(tmp_path):
    with pytest.raises(freeform.StrokeError, match=f"at most {freeform.MAX_STROKES}"):
        freeform.parse_strokes([_one()] * (freeform.MAX_STROKES + 1), shape=(10, 20))
    many = [[1, 1]] * (freeform.MAX_POINTS_PER_STROKE + 1)
    with pytest.raises(freeform.StrokeError, match="per stroke"):
        freeform.parse_strokes([_one(points=many)], shape=(10, 20))
    bad = tmp_path / "strokes.json"
    bad.write_text("[{]")
    with pytest.raises(freeform.StrokeError, match="strokes.json: not valid JSON"):
        freeform.load_strokes(bad, shape=(10, 20))
    good = tmp_path / "good.json"
    good.write_text(json.dumps({"strokes": [_one()]}))
    (s,) = freeform.load_strokes(good, shape=(10, 20))
    assert s.kind == "focus" and s.strength == 0.5 and s.points.shape == (2, 2)
    assert freeform.parse_strokes([s.to_json()], shape=(10, 20))[0].radius_px == 2


def test_rasterize_paints_discs_and_lines_in_order():
    dot = {"kind": "defocus", "points": [[30, 20]], "radius_px": 5, "strength": 0.8}
    line = {"kind": "focus", "points": [[0, 20], [59, 20]], "radius_px": 2, "strength": 0.3}
    strokes = freeform.parse_strokes([dot, line], shape=(40, 60))
    values, marked = freeform.rasterize_strokes(strokes, (40, 60))
    area_dot = np.count_nonzero(freeform.rasterize_strokes(strokes[:1], (40, 60))[1])
    assert area_dot == pytest.approx(np.pi * 25, rel=0.15)
    assert values[20, 30] == pytest.approx(-0.3)  # the later focus stroke wins where they cross
    assert values[16, 30] == pytest.approx(0.8)
    assert marked[20, 0] and marked[20, 59] and not marked[0, 0]
    assert np.count_nonzero(marked[:, 5]) in (4, 5, 6)  # line thickness 2 r


def test_markup_colours_match_figure_13():
    rgb = freeform.markup_to_rgb(np.array([[0.0, 1.0, -1.0, 0.5]]))
    assert tuple(rgb[0, 0]) == (255, 255, 255)
    r, g, b = rgb[0, 1]
    assert r == 255 and b == 0 and 100 < g < 160  # orange = blur
    r, g, b = rgb[0, 2]
    assert b == 255 and r < 80  # blue = sharpen
    assert rgb[0, 3, 2] == 128  # half strength, half saturated


@settings(max_examples=60, deadline=None)
@given(
    c0=st.floats(-20, 20),
    d=st.floats(-1, 1),
    far=st.floats(0, 30),
    near=st.floats(-30, 0),
)
def test_apply_markup_moves_toward_or_away_from_zero(c0, d, far, near):
    c0 = float(np.clip(c0, near, far))  # the pilot always lies within what the stack holds
    c = float(freeform.apply_markup(np.array(c0), np.array(d), c_far_end=far, c_near_end=near))
    if d < 0:
        assert abs(c) <= abs(c0) + 1e-12 and c * c0 >= 0
    else:
        assert abs(c) >= abs(c0) - 1e-12 and near - 1e-9 <= c <= far + 1e-9
    if d == 0:
        assert c == c0
    if d == -1:
        assert c == 0
