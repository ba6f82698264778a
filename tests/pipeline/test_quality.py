"""The shared quality measures recover known answers."""

import numpy as np

from focusd.pipeline import quality


def test_textured_mask_marks_texture_and_the_window_around_an_edge():
    h, w = 40, 60
    flat = np.full((h, w, 3), 0.4, np.float32)
    assert not quality.textured_mask(flat).any()
    rng = np.random.default_rng(0)
    noise = np.clip(0.4 + 0.1 * rng.standard_normal((h, w, 3)), 0, 1).astype(np.float32)
    assert quality.textured_mask(noise)[5:-5, 5:-5].all()
    # a flat step: only the pixels whose 9x9 window holds the edge count as textured
    step = flat.copy()
    step[:, 30:] = 0.8
    mask = quality.textured_mask(step)
    cols = np.flatnonzero(mask.any(axis=0))
    assert cols.min() == 26 and cols.max() == 33, cols
    grey = quality.textured_mask(step[..., 0])
    np.testing.assert_array_equal(grey, mask)


def test_depth_errors_in_slice_spacings():
    truth = np.zeros((10, 10))
    est = truth.copy()
    est[0, :5] = 0.3  # 3 spacings off on 5 of 100 pixels
    e = quality.depth_errors(est, truth, 0.1)
    assert np.isclose(e["rmse_slices"], np.sqrt(5 * 9 / 100))
    assert np.isclose(e["off_by_more_than_one"], 0.05)
    mask = np.zeros((10, 10), bool)
    mask[5:] = True
    assert quality.depth_errors(est, truth, 0.1, mask)["off_by_more_than_one"] == 0.0
