import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.pipeline import optics
from focusd.pipeline.errors import StackError

F = 4.74  # a phone lens, mm
N = 1.8


def test_sensor_distance_thin_lens_known_values():
    # 50 mm lens focused at 1 m: 1/S = 1/50 - 1/1000 -> S = 1000*50/950
    assert optics.sensor_distance_mm(1.0, 50.0) == pytest.approx(50000 / 950, rel=1e-14)
    assert optics.sensor_distance_mm(0.0, 50.0) == 50.0  # infinity focus: S = f exactly
    assert optics.dpt_from_sensor_distance(50.0, 50.0) == 0.0
    assert optics.dpt_from_distance_m(0.5) == 2.0
    assert optics.dpt_from_distance_m(math.inf) == 0.0


def test_round_trip_keeps_digits_near_f():
    p = np.array([0.0, 1e-9, 1e-6, 0.01, 3.0, 10.0, -0.5])
    s = optics.sensor_distance_mm(p, F)
    back = optics.dpt_from_sensor_distance(s, F)
    np.testing.assert_allclose(back, p, rtol=1e-9, atol=1e-12)


def test_inside_focal_length_is_an_error():
    with pytest.raises(StackError, match="focal length"):
        optics.sensor_distance_mm(1000.0 / F, F)


def test_signed_defocus_matches_eq1_and_sign_convention():
    f, n = 50.0, 2.0
    a = f / (2 * n)
    s = optics.sensor_distance_mm(1.0, f)
    s_hat = optics.sensor_distance_mm(2.0, f)
    eq1 = a * (1 - s / s_hat)
    c = optics.signed_defocus_mm(2.0, 1.0, focal_length_mm=f, f_number=n)
    assert c == pytest.approx(eq1, rel=1e-12)
    assert c > 0  # focused behind (farther than) the object -> positive
    assert optics.signed_defocus_mm(0.0, 0.0, focal_length_mm=f, f_number=n) == 0.0
    assert optics.signed_defocus_mm(1.0, 1.0, focal_length_mm=f, f_number=math.inf) == 0.0


def test_blur_px_golden():
    # A = 4.74/3.6 mm, S(0) = f; object at 2 dpt: C = A f 2/1000 mm; pitch 1.4 um
    c = optics.blur_radius_px(2.0, 0.0, focal_length_mm=F, f_number=N, pixel_pitch_mm=0.0014)
    assert c == pytest.approx(F / (2 * N) * F * 2 / 1000 / 0.0014, rel=1e-12)


def test_requested_defocus_extremes():
    obj = np.linspace(0, 5, 11)
    z = optics.requested_defocus_mm(
        obj, focus_dpt=1.0, focal_length_mm=F, f_number_virtual=math.inf
    )
    assert np.all(z == 0)
    wide = optics.requested_defocus_mm(obj, focus_dpt=1.0, focal_length_mm=F, f_number_virtual=0.05)
    assert np.all(np.isfinite(wide))
    with pytest.raises(StackError, match="f_number_virtual"):
        optics.requested_defocus_mm(obj, focus_dpt=1.0, focal_length_mm=F, f_number_virtual=0)


def test_eq3_inverts_eq1():
    obj = np.linspace(0, 8, 17)
    focus = 3.0
    c = optics.signed_defocus_mm(obj, focus, focal_length_mm=F, f_number=N)
    s0 = optics.preliminary_sensor_distance(obj, c, focal_length_mm=F, f_number=N)
    np.testing.assert_allclose(s0, optics.sensor_distance_mm(focus, F), rtol=1e-12)
    # all-in-focus: S0 = S_hat
    s0 = optics.preliminary_sensor_distance(obj, 0.0, focal_length_mm=F, f_number=N)
    np.testing.assert_allclose(s0, optics.sensor_distance_mm(obj, F), rtol=0)


@settings(max_examples=60, deadline=None)
@given(
    focus=st.floats(0.0, 9.0),
    n_star=st.floats(0.05, 50.0),
    obj=st.lists(st.floats(0.0, 10.0), min_size=1, max_size=8),
)
def test_flip_form_equals_eq2_plus_eq3(focus, n_star, obj):
    obj = np.array(obj)
    c_star = optics.requested_defocus_mm(
        obj, focus_dpt=focus, focal_length_mm=F, f_number_virtual=n_star
    )
    k = optics.flip_factor_from_f_numbers(N, n_star)
    try:
        s_eq3 = optics.preliminary_sensor_distance(obj, c_star, focal_length_mm=F, f_number=N)
    except StackError:
        with pytest.raises(StackError):
            optics.flip_sensor_distance(obj, focus_dpt=focus, k=k, focal_length_mm=F)
        return
    s_flip = optics.flip_sensor_distance(obj, focus_dpt=focus, k=k, focal_length_mm=F)
    np.testing.assert_allclose(s_flip, s_eq3, rtol=1e-10)


def test_k_one_is_two_stops():
    assert optics.flip_factor_from_f_numbers(2.8, 1.4) == pytest.approx(1.0)
    assert optics.flip_factor_from_f_numbers(2.8, math.inf) == pytest.approx(-1.0)  # S0 = S_hat


def test_float32_agrees_with_float64():
    p64 = np.linspace(0, 10, 1001)
    p32 = p64.astype(np.float32)
    s32 = optics.sensor_distance_mm(p32, F)
    assert s32.dtype == np.float32
    np.testing.assert_allclose(s32, optics.sensor_distance_mm(p64, F), rtol=1e-6)
    c32 = optics.blur_radius_px(
        p32, np.float32(2.0), focal_length_mm=F, f_number=N, pixel_pitch_mm=0.0014
    )
    c64 = optics.blur_radius_px(p64, 2.0, focal_length_mm=F, f_number=N, pixel_pitch_mm=0.0014)
    np.testing.assert_allclose(c32, c64, rtol=1e-5, atol=1e-4)


def test_sorted_positions_one_slice_and_duplicates():
    ps, order = optics.sorted_lens_positions([2.5])
    assert ps.tolist() == [2.5] and order.tolist() == [0]
    ps, order = optics.sorted_lens_positions([3.0, 1.0, 2.0])
    assert ps.tolist() == [1.0, 2.0, 3.0] and order.tolist() == [1, 2, 0]
    with pytest.raises(StackError, match="slices 0 and 2 have the same lens position"):
        optics.sorted_lens_positions([1.0, 2.0, 1.0])
    with pytest.raises(StackError):
        optics.sorted_lens_positions([])


@settings(max_examples=60, deadline=None)
@given(first=st.floats(-3.0, 3.0), step=st.floats(0.01, 2.0), z=st.integers(1, 40),
       uneven=st.booleans(), seed=st.integers(0, 2**16))
def test_fractional_rank_and_its_inverse_are_np_interp(first, step, z, uneven, seed):
    rng = np.random.default_rng(seed)
    positions = first + step * np.arange(z, dtype=np.float64)
    if uneven and z > 2:  # one step a tenth longer: the general path
        positions[z // 2:] += 0.1 * step
    ranks = np.arange(z, dtype=np.float64)
    values = rng.uniform(positions[0] - 2 * step, positions[-1] + 2 * step, (7, 9))
    values[0, 0] = positions[-1]  # the ends exactly
    values[0, 1] = positions[0]
    for left, right in ((None, None), (-1.0, float(z))):
        expected = np.interp(values, positions, ranks, left=left, right=right)
        got = optics.fractional_rank(values, positions, left=left, right=right)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    r = rng.uniform(-2.0, z + 1.0, (5, 6))
    np.testing.assert_allclose(optics.position_at_rank(r, positions),
                               np.interp(r, ranks, positions), rtol=0, atol=1e-9 * (1 + step))
    nan = np.array([np.nan])  # (NaN for two slices or more; a lone slice's rank, 0)
    np.testing.assert_array_equal(optics.fractional_rank(nan, positions),
                                  np.interp(nan, positions, ranks))
