import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.pipeline import io, process, quality, synthetic
from focusd.pipeline.errors import StackError

W, H, Z = 160, 112, 8
F_NUMBER = 2.8
SUBJECT_DPT = 1000 / 450  # the occluder scene's horse, near the near end of the sweep


@pytest.fixture(scope="module")
def sim():
    import focusd.drivers.sim.render as render
    import focusd.drivers.sim.scene as scene
    opt = scene.SimOptics(28.0, F_NUMBER, 22.3 / W, W, H, 0.0, 2.5)
    sc = scene.make_scene("occluder")
    ss = render.simulate_stack(sc, opt, np.linspace(0, 2.5, Z), seed=4)
    return render, sc, ss, process.PreparedStack(ss.to_focal_stack())


def _truth_srgb(render, sc, ss, focus_dpt, f_number):
    # the virtual wide-aperture camera, warped into the reference slice's geometry
    opt = ss.optics
    truth = render.render_irradiance(sc, opt, focus_dpt, f_number=f_number)
    ref = ss.lens_positions_dpt()[ss.reference_index]
    m = opt.sensor_distance_mm(focus_dpt) / opt.sensor_distance_mm(ref)
    c = ((W - 1) / 2, (H - 1) / 2)
    mat = np.array([[m, 0, (1 - m) * c[0]], [0, m, (1 - m) * c[1]]])
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    truth = cv2.warpAffine(truth, mat, (W, H), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    return io.linear_to_srgb(np.clip(truth, 0, 1))


@pytest.mark.parametrize(("f_virtual", "gain_db"), [(1.4, 4.0), (0.7, 4.0)])
def test_synthetic_blur_beats_clamping_beyond_the_stack(sim, f_virtual, gain_db):
    render, sc, ss, prepared = sim
    truth = _truth_srgb(render, sc, ss, SUBJECT_DPT, f_virtual)
    r = prepared.composite(mode="reduced", focus_dpt=SUBJECT_DPT, f_number_virtual=f_virtual)
    extra = synthetic.extend_blur(r, prepared)
    background = ss.depth_dpt < 1.0
    clamp_db = quality.psnr(r.image / 255, truth, background)
    synth_db = quality.psnr(extra.image / 255, truth, background)
    # measured (background PSNR): f/1.4 28.9 -> 35.3 dB, f/0.7 21.7 -> 28.8 dB
    assert synth_db > clamp_db + gain_db, (clamp_db, synth_db)
    # the subject in focus is left alone (it needs no more blur than the stack has)
    subject = cv2.erode((~background).astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert np.abs(extra.image[subject] - r.image[subject]).mean() < 2.0
    # most background pixels needed more blur than the slice focused nearest holds
    assert extra.pixels_blurred > 0.7 * np.count_nonzero(background)
    assert extra.pixels_blurred == synthetic.beyond_stack_pixels(r, prepared)
    assert max(extra.layer_radii_px) > (8 if f_virtual < 1 else 3)


def test_request_within_the_stack_needs_no_synthetic_blur(sim):
    _, _, _, prepared = sim
    # the stack's own f-number, focused mid-sweep: every blur exists in some slice
    r = prepared.composite(mode="reduced", focus_dpt=1.2, f_number_virtual=F_NUMBER)
    extra = synthetic.extend_blur(r, prepared)
    assert extra.pixels_blurred == 0 and extra.layers == 0
    np.testing.assert_array_equal(extra.image, r.image)


def test_layers_do_not_bleed_across_a_depth_edge():
    # a red near square over a green-and-blue striped far background, background blurred 5 px
    h, w = 64, 96
    img = np.zeros((h, w, 3), np.float32)
    img[:, :, 1] = 200.0
    img[:, ::8, 2] = 250.0
    depth = np.full((h, w), 0.5)
    near = np.zeros((h, w), bool)
    near[16:48, 30:60] = True
    img[near] = (230.0, 10.0, 10.0)
    depth[near] = 2.0
    radius = np.where(near, 0.0, 5.0)
    out = synthetic.layered_disc_blur(img, depth, radius, layers=4).image
    far = ~cv2.dilate(near.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    # no red spreads onto the background, the square stays exactly as it was
    assert out[far][:, 0].max() < 1.0
    np.testing.assert_allclose(out[near], img[near], atol=0.01)
    # far from the square the layer blur is a plain linear-light disc blur
    lin = io.srgb_to_linear(img / 255)
    k = synthetic.disc_kernel(5.0)
    ref = io.linear_to_srgb(cv2.filter2D(lin, -1, k, borderType=cv2.BORDER_REFLECT)) * 255
    away = np.zeros((h, w), bool)
    away[:, :20] = True
    np.testing.assert_allclose(out[away], ref[away], atol=0.05)
    # stripes got blurred: their contrast dropped
    assert np.ptp(out[5, 2:18, 2]) < 0.5 * np.ptp(img[5, 2:18, 2])


def test_saturated_pixels_are_reported():
    img = np.full((32, 32, 3), 100.0, np.float32)
    img[10:13, 10:13] = 255.0  # a clipped highlight
    out = synthetic.layered_disc_blur(img, np.zeros((32, 32)), np.full((32, 32), 3.0))
    assert out.pixels_blurred == 32 * 32 and out.saturated_blurred == 9
    assert "saturated" in out.notes[0] and out.metadata()["saturated_pixels_blurred"] == 9
    with pytest.raises(StackError, match="share"):
        synthetic.layered_disc_blur(img, np.zeros((8, 8)), np.zeros((32, 32)))


@settings(max_examples=25, deadline=None)
@given(r=st.floats(0.0, 12.0))
def test_disc_kernel_is_normalised_with_the_disc_second_moment(r):
    k = synthetic.disc_kernel(r)
    assert k.sum() == pytest.approx(1.0, abs=1e-5)
    n = k.shape[0] // 2
    y, x = np.mgrid[-n : n + 1, -n : n + 1]
    second = float((k * (x**2 + y**2)).sum())
    # uniform disc: E[r^2] = R^2 / 2, so the radius from the second moment is R (pixel
    # coverage discretisation: within 0.15 px from 2 px up; measured +0.12 px at 2 px)
    if r >= 2:
        assert np.sqrt(2 * second) == pytest.approx(r, abs=0.15)
    assert k.shape[0] <= 2 * r + 4


@settings(max_examples=50, deadline=None)
@given(req=st.floats(-30, 30), have=st.floats(-30, 30))
def test_residual_adds_in_variance(req, have):
    res = float(synthetic.residual_blur_px(np.array([[req]]), np.array([[have]]), min_px=0.5)[0, 0])
    if abs(req) <= abs(have):
        assert res == 0
    else:
        expected = np.sqrt(req * req - have * have)
        assert res == (pytest.approx(expected, rel=1e-5) if expected >= 0.5 else 0)
