import numpy as np
import pytest

from focusd.pipeline import defocus, optics
from focusd.pipeline.errors import StackError

F, N = 28.0, 4.5
DEPTH = np.linspace(0.0, 2.5, 24).reshape(4, 6)


def test_allfocus_is_zero_and_prelim_is_s_hat():
    c = defocus.allfocus_defocus(DEPTH)
    assert c.shape == DEPTH.shape and np.all(c == 0)
    s0 = defocus.preliminary_sensor_map(DEPTH, c, focal_length_mm=F, f_number=N)
    np.testing.assert_array_equal(s0, optics.sensor_distance_mm(DEPTH, F))


def test_reduced_defocus_zero_on_focus_plane_and_signed():
    c = defocus.reduced_defocus(DEPTH, focus_dpt=1.0, f_number_virtual=1.0, focal_length_mm=F)
    s_star = optics.sensor_distance_mm(1.0, F)
    a_star = F / 2.0
    np.testing.assert_allclose(c, a_star * s_star * (DEPTH - 1.0) / 1000, rtol=1e-12)
    assert np.all(c[DEPTH > 1.0] > 0) and np.all(c[DEPTH < 1.0] < 0)


def test_eq3_then_eq1_reproduces_requested_defocus():
    c_star = defocus.reduced_defocus(DEPTH, focus_dpt=1.3, f_number_virtual=2.0, focal_length_mm=F)
    s0 = defocus.preliminary_sensor_map(DEPTH, c_star, focal_length_mm=F, f_number=N)
    achieved = defocus.achieved_defocus_mm(DEPTH, s0, focal_length_mm=F, f_number=N)
    np.testing.assert_allclose(achieved, c_star, rtol=1e-10, atol=1e-15)
    # and the flip form with k = N/N* - 1 is the same map
    flip = defocus.flip_sensor_map(DEPTH, focus_dpt=1.3, k=N / 2.0 - 1, focal_length_mm=F)
    np.testing.assert_allclose(flip, s0, rtol=1e-12)


def test_flip_about_focus_mirrors_depth():
    s = optics.sensor_distance_mm(1.0, F)
    flip = defocus.flip_sensor_map(DEPTH, focus_dpt=1.0, k=1.0, focal_length_mm=F)
    s_hat = optics.sensor_distance_mm(DEPTH, F)
    np.testing.assert_allclose(flip - s, s - s_hat, rtol=1e-12, atol=1e-12)
    idx = defocus.flip_index_map(np.array([[0.0, 2.0, 5.0]]), focus_index=2.0, k=1.0)
    np.testing.assert_array_equal(idx, [[4.0, 2.0, -1.0]])


def test_colours_white_sharp_orange_blurry():
    c = np.array([[0.0, 0.5, 1.0, -1.0]])
    rgb = defocus.defocus_to_rgb(c)
    assert rgb.dtype == np.uint8 and rgb.shape == (1, 4, 3)
    assert rgb[0, 0].tolist() == [255, 255, 255]
    assert rgb[0, 2].tolist() == [255, 128, 0]
    assert rgb[0, 3].tolist() == rgb[0, 2].tolist()  # saturation follows |C|
    assert 128 < rgb[0, 1, 1] < 255 and 0 < rgb[0, 1, 2] < 255
    assert np.all(defocus.defocus_to_rgb(np.zeros((2, 2))) == 255)


def test_bad_maps_are_rejected():
    with pytest.raises(StackError, match="depth_dpt"):
        defocus.allfocus_defocus(np.zeros(5))
    with pytest.raises(StackError, match="finite"):
        defocus.allfocus_defocus(np.full((2, 2), np.nan))
    with pytest.raises(StackError, match="does not match"):
        defocus.preliminary_sensor_map(DEPTH, np.zeros((2, 2)), focal_length_mm=F, f_number=N)
