"""The per-pixel selection among candidate slices (composite.composite_sharpest)."""
import cv2
import numpy as np
import pytest

from focusd.pipeline.composite import composite_sharpest
from focusd.pipeline.errors import StackError

SIZE = 48
CENTRE = (SIZE // 2, SIZE // 2)


def _surface(seed: int = 0) -> np.ndarray:
    """(H, W, 3) uint8: a grey surface with fine detail (values 80..120)."""
    rng = np.random.default_rng(seed)
    detail = cv2.GaussianBlur(rng.normal(0, 1, (SIZE, SIZE)).astype(np.float32), (0, 0), 0.7)
    grey = np.clip(100 + 20 * detail / detail.std(), 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


def _disc(radius: float) -> np.ndarray:
    y, x = np.indices((SIZE, SIZE))
    return np.hypot(y - CENTRE[0], x - CENTRE[1]) <= radius


def _glow_stack(core_radius: float = 0.0):
    """Three slices of one surface: slice 0 in focus (with a clipped core of
    ``core_radius`` px, if any), slices 1 and 2 defocused views in which a point light's
    clipped glow covers 5 and 9 px around the centre."""
    frames = np.stack([_surface()] * 3)
    for k, radius in ((1, 5.0), (2, 9.0)):
        frames[k][_disc(radius)] = 255
    if core_radius:
        frames[0][_disc(core_radius)] = 255
    return frames


def _select(frames, spans, linear=False):
    z = frames.shape[0]
    positions = np.arange(z, dtype=np.float64)
    target = np.zeros((SIZE, SIZE))  # slice 0's focus
    lower = np.full((SIZE, SIZE), -0.5, np.float32)
    upper = np.full((SIZE, SIZE), z - 0.5, np.float32)  # every slice a candidate
    return composite_sharpest(frames, positions, target, lower=lower, upper=upper,
                              linear=linear, out_dtype="input", spans=spans)


def _as(kind: str, frames: np.ndarray) -> np.ndarray:
    """The uint8 RGB stack as 16-bit grey or as linear float32 RGB (clipped at 1.0)."""
    if kind == "uint16 grey":
        return frames[..., 0].astype(np.uint16) * 257
    if kind == "float32 linear":
        return (frames.astype(np.float32) / 255.0) ** 2.2
    return frames


@pytest.mark.parametrize("kind", ["uint8 rgb", "uint16 grey", "float32 linear"])
def test_a_highlights_glow_in_a_defocused_candidate_weighs_nothing(kind):
    frames = _as(kind, _glow_stack())
    linear = kind == "float32 linear"
    glow = _disc(9.0)
    scale = {"uint8 rgb": 1.0, "uint16 grey": 257.0, "float32 linear": 1 / 255.0}[kind]
    # without the rule the glow's clipped rim out-contrasts the surface's detail
    old = _select(frames, None, linear)
    assert np.abs(old[glow].astype(np.float64) - frames[0][glow]).mean() > 50 * scale
    # where the candidates span a depth range, the slice at the pixel's own focus is not
    # clipped, so a clipped candidate is a highlight's glow: the surface comes back exactly
    new = _select(frames, np.ones((SIZE, SIZE), bool), linear)
    # (float32 weights normalise to one within rounding)
    np.testing.assert_allclose(new[glow], frames[0][glow], rtol=1e-6)
    # where every candidate is in focus (spans False) nothing changes
    kept = _select(frames, ~glow, linear)
    np.testing.assert_array_equal(kept, old)


def test_a_highlight_clipped_at_its_own_focus_keeps_its_clipped_candidates():
    frames = _glow_stack(core_radius=2.0)
    out = _select(frames, np.ones((SIZE, SIZE), bool))
    core, ring = _disc(2.0), _disc(9.0) & ~_disc(3.5)
    # the highlight's own pixels stay white (every candidate is clipped there) ...
    assert (out[core] == 255).all()
    # ... and its glow's ring beyond the core's reach is the surface again
    np.testing.assert_array_equal(out[ring], frames[0][ring])


def test_spans_must_be_a_bool_map_of_the_frames_shape():
    frames = _glow_stack()
    with pytest.raises(StackError, match="spans"):
        _select(frames, np.ones((SIZE, SIZE + 1), bool))
    with pytest.raises(StackError, match="spans"):
        _select(frames, np.ones((SIZE, SIZE), np.float32))


def test_a_pixel_whose_candidates_are_all_clipped_keeps_them():
    # ``slices`` leaves out the slice at the target's focus: inside the glow every remaining
    # candidate is clipped, and the pixel keeps them (white), not a division by no weight
    frames = _glow_stack()
    positions = np.arange(3, dtype=np.float64)
    out = composite_sharpest(frames, positions, np.zeros((SIZE, SIZE)),
                             lower=np.full((SIZE, SIZE), -0.5, np.float32),
                             upper=np.full((SIZE, SIZE), 2.5, np.float32),
                             spans=np.ones((SIZE, SIZE), bool),
                             slices=np.array([False, True, True]))
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out[_disc(5.0)], 255, atol=0.01)


def test_the_glow_rule_is_the_same_when_the_measures_are_measured_again(monkeypatch):
    # a stack too large for the first pass's cache measures every slice again in the second
    # pass: the clipped candidates it drops are the same
    from focusd.pipeline import composite as compositing

    frames = _glow_stack(core_radius=2.0)
    spans = np.ones((SIZE, SIZE), bool)
    cached = _select(frames, spans)
    monkeypatch.setattr(compositing, "SELECTION_CACHE_BYTES", 0)
    np.testing.assert_array_equal(_select(frames, spans), cached)


def _lum(frame, transform=None):
    from focusd.pipeline.composite import selection_luminance

    return selection_luminance(frame, transform, linear=False)


def test_the_sharpness_is_measured_on_the_bilinear_luminance_not_on_the_warped_values():
    # slice 1's warped values ring (a checker of +-25 levels over a 12 px square, as a cubic
    # warp leaves beside a sharp edge); its bilinear luminance, softer than slice 0, does not
    sharp = _surface()
    soft = cv2.GaussianBlur(sharp, (0, 0), 1.5)
    rung = soft.astype(np.int16)
    y, x = np.indices((SIZE, SIZE))
    square = (abs(y - CENTRE[0]) < 6) & (abs(x - CENTRE[1]) < 6)
    rung[square] += np.where((y + x) % 2 == 0, 25, -25)[square][:, None]
    frames = np.stack([sharp, np.clip(rung, 0, 255).astype(np.uint8)])
    inner = cv2.erode(square.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    # measured on the warped values, the ringing out-contrasts the in-focus slice
    rang = _select_with(frames).astype(np.float32)
    assert np.abs(rang - frames[1])[inner].mean() < 1.0
    # measured on the luminance (unwarped transforms: nothing to level), slice 0 wins and
    # the composite keeps each slice's own values
    identity = np.stack([np.eye(2, 3)] * 2)
    clean = _select_with(frames, luminance=[_lum(sharp), _lum(soft)], transforms=identity)
    assert np.abs(clean.astype(np.float32) - frames[0])[inner].mean() < 1.0


def test_levelled_measures_average_a_flat_noisy_surface_however_each_slice_was_warped():
    """Four noisy views of one flat surface, three warped by a fraction of a pixel: the warp
    smooths their noise, which alone made the unwarped slice, the noisiest, the sharpest
    everywhere; levelled, they weigh alike and their noise averages."""
    from focusd.pipeline.align import warp_slice

    rng = np.random.default_rng(4)
    flat = np.full((SIZE, SIZE), 120.0)
    frames, luminance, transforms = [], [], []
    for k, (dx, dy) in enumerate([(0.0, 0.0), (0.5, 0.5), (0.3, 0.6), (0.6, 0.2)]):
        noisy = np.clip(np.rint(flat + rng.normal(0, 2.0, flat.shape)), 0, 255).astype(np.uint8)
        own = np.repeat(noisy[..., None], 3, axis=2)
        m = np.array([[1.0, 0, dx], [0, 1.0, dy]])
        frames.append(warp_slice(own, m) if k else own)
        luminance.append(_lum(own, m if k else None))
        transforms.append(m)
    frames = np.stack(frames)
    inner = np.s_[4:-4, 4:-4]

    def noise(image):
        return float(np.std(image[inner][..., 0].astype(np.float32) - 120.0))

    plain = noise(_select_with(frames, out_dtype="float32"))
    levelled = noise(_select_with(frames, out_dtype="float32", luminance=luminance,
                                  transforms=np.stack(transforms)))
    unwarped = noise(frames[0])
    assert levelled < 0.8 * unwarped
    assert levelled < plain - 0.1


def test_luminance_and_transforms_are_checked():
    frames = np.stack([_surface(), _surface(1)])
    lum = [_lum(f) for f in frames]
    identity = np.stack([np.eye(2, 3)] * 2)
    with pytest.raises(StackError, match="go together"):
        _select_with(frames, luminance=lum)
    with pytest.raises(StackError, match="transforms must be"):
        _select_with(frames, luminance=lum, transforms=identity[:1])
    with pytest.raises(StackError, match="2 slices"):
        _select_with(frames, luminance=lum[:1], transforms=identity)
    with pytest.raises(StackError, match=r"luminance\[1\]"):
        _select_with(frames, luminance=[lum[0], None], transforms=identity)
    with pytest.raises(StackError, match=r"luminance\[0\]"):
        _select_with(frames, luminance=[lum[0].astype(np.float32), lum[1]], transforms=identity)


def _select_with(frames, out_dtype="input", **kwargs):
    z = frames.shape[0]
    target = np.zeros((SIZE, SIZE))
    lower = np.full((SIZE, SIZE), -0.5, np.float32)
    upper = np.full((SIZE, SIZE), z - 0.5, np.float32)  # every slice a candidate
    return composite_sharpest(frames, np.arange(z, dtype=np.float64), target, lower=lower,
                              upper=upper, out_dtype=out_dtype, **kwargs)


def _step_stack():
    """Two slices a sparse sweep's step apart: slice 0 at the surface's focus, with a point
    light's clipped core of 2 px, and slice 1 a step beyond, where the core has grown to
    4 px and an unclipped lit rim (230, sharp-edged) surrounds it out to 7 px. Slice 1 also
    holds the sharper view of a patch in a corner, away from the light (there slice 0 is
    soft: the patch is slice 1's focus)."""
    surface = _surface()
    frames = np.stack([surface, surface])
    frames[0][_disc(2.0)] = 255
    frames[1][_disc(7.0)] = 230
    frames[1][_disc(4.0)] = 255
    patch = (slice(2, 14), slice(2, 14))
    frames[0][patch] = cv2.GaussianBlur(surface, (0, 0), 2.0)[patch]
    return frames, patch


def _select_a_step_beyond(frames, *, rule: bool, linear: bool = False):
    positions = np.arange(2, dtype=np.float64)
    shape = (SIZE, SIZE)
    reached = np.full(shape, -0.5, np.float32), np.full(shape, 0.5, np.float32)  # slice 0
    lower, upper = reached[0], np.full(shape, 1.5, np.float32)  # widened by a step
    return composite_sharpest(frames, positions, np.zeros(shape), lower=lower, upper=upper,
                              out_dtype="input", spans=np.ones(shape, bool), linear=linear,
                              reached=reached if rule else None,
                              glow_radius_px=1.5 if rule else None)


def test_an_unclipped_glow_a_step_beyond_the_depth_range_weighs_nothing(monkeypatch):
    from focusd.pipeline import composite as compositing

    frames, patch = _step_stack()
    rim = _disc(7.0) & ~_disc(4.0)
    # without the rule the rim's sharp edges out-contrast the surface's detail
    old = _select_a_step_beyond(frames, rule=False)
    assert np.abs(old[rim].astype(np.float64) - frames[0][rim]).mean() > 50
    new = _select_a_step_beyond(frames, rule=True)
    np.testing.assert_array_equal(new[rim], frames[0][rim])
    # the light's own core stays white, and the patch whose focus is the step beyond keeps
    # its sharper view there (the rule reads only the glow of clipped light)
    assert (new[_disc(2.0)] == 255).all()
    inner = new[patch][3:-3, 3:-3].astype(np.float64)
    np.testing.assert_array_equal(inner, old[patch][3:-3, 3:-3])
    to_sharp, to_soft = (np.abs(inner - frames[k][patch][3:-3, 3:-3]).mean() for k in (1, 0))
    assert to_sharp < to_soft / 2
    # measured again in the second pass (no cache), the rule drops the same candidates
    monkeypatch.setattr(compositing, "SELECTION_CACHE_BYTES", 0)
    np.testing.assert_array_equal(_select_a_step_beyond(frames, rule=True), new)


@pytest.mark.parametrize("kind", ["uint16 grey", "float32 linear"])
def test_the_step_rule_reads_grey_and_linear_stacks_alike(kind):
    frames, _ = _step_stack()
    frames = _as(kind, frames)
    linear = kind == "float32 linear"
    rim = _disc(7.0) & ~_disc(4.0)
    old = _select_a_step_beyond(frames, rule=False, linear=linear)
    new = _select_a_step_beyond(frames, rule=True, linear=linear)
    assert not np.allclose(old[rim], frames[0][rim], rtol=0.05)
    np.testing.assert_allclose(new[rim], frames[0][rim], rtol=1e-6)


def test_the_step_rule_needs_a_glow_radius_and_maps_of_the_frames_shape():
    frames, _ = _step_stack()
    shape = (SIZE, SIZE)
    common = dict(lower=np.full(shape, -0.5, np.float32), upper=np.full(shape, 1.5, np.float32))
    with pytest.raises(StackError, match="glow_radius_px"):
        composite_sharpest(frames, np.arange(2.0), np.zeros(shape), **common,
                           reached=(common["lower"], common["upper"]))
    with pytest.raises(StackError, match="reached"):
        composite_sharpest(frames, np.arange(2.0), np.zeros(shape), **common,
                           reached=(np.zeros((4, 4)), np.zeros((4, 4))), glow_radius_px=1.0)


def test_a_lone_unsupported_depth_is_told_from_a_surface():
    # compositor._lone_unsupported: an unsupported pixel whose depth no neighbour shares to
    # within a slice widens nobody's candidates; a supported one, or two together, do
    from types import SimpleNamespace

    from focusd.pipeline.compositor import _lone_unsupported

    rank = np.full((9, 9), 4.0, np.float32)
    rank[2, 2] = 12.0  # alone
    rank[6, 5:7] = 12.0  # two together
    rank[2, 6] = 12.0  # alone, but supported
    rank[4, 4] = 4.9  # within a slice of its neighbours
    supported = np.zeros((9, 9), bool)
    supported[2, 6] = True
    lone = _lone_unsupported(SimpleNamespace(sorted_index=rank, supported=supported))
    expected = np.zeros((9, 9), bool)
    expected[2, 2] = True
    np.testing.assert_array_equal(lone, expected)
    assert _lone_unsupported(SimpleNamespace(sorted_index=rank, supported=None)) is None
    assert _lone_unsupported(SimpleNamespace(sorted_index=np.full((4, 4), 3.0, np.float32),
                                             supported=np.zeros((4, 4), bool))) is None


def _halo_stack():
    """Two slices of a textured surface focused at position 0: slice 1 (position 1, the
    halo-free focus) shows it blurred; slice 0 (its own depth) shows it sharp, and on the
    left half a nearer surface's defocused light over it (a halo: +60 codes of red)."""
    sharp = _surface(3)
    soft = cv2.GaussianBlur(sharp, (0, 0), 1.5)
    halo = sharp.astype(np.int16)
    halo[:, : SIZE // 2, 0] += 60
    return np.stack([np.clip(halo, 0, 255).astype(np.uint8), soft]), sharp, soft


def _select_beyond_halo_free(frames, *, rule: bool):
    shape = (SIZE, SIZE)
    target = np.ones(shape)  # the halo-free map: slice 1
    lower, upper = np.full(shape, -0.25, np.float32), np.full(shape, 1.25, np.float32)
    halo_free = (np.full(shape, 0.75, np.float32), upper) if rule else None
    return composite_sharpest(frames, np.arange(2.0), target, lower=lower, upper=upper,
                              out_dtype="input", halo_free=halo_free)


def test_a_candidate_beyond_the_halo_free_map_is_taken_only_where_its_halo_costs_less():
    """Slice 0 lies beyond the halo-free range: it is kept where it adds detail and no halo
    (the right half: its sharp view), and weighs nothing where its halo's squared bias is
    above the detail it adds (the left half: the blurred, halo-free view)."""
    frames, sharp, soft = _halo_stack()
    inner = np.s_[4:-4]
    left, right = np.s_[inner, 4:SIZE // 2 - 4], np.s_[inner, SIZE // 2 + 4:-4]
    # without the rule the sharper slice wins everywhere, halo and all
    old = _select_beyond_halo_free(frames, rule=False)
    np.testing.assert_array_equal(old[left], frames[0][left])
    new = _select_beyond_halo_free(frames, rule=True)
    np.testing.assert_array_equal(new[left], soft[left])
    np.testing.assert_array_equal(new[right], sharp[right])


def test_the_halo_rule_keeps_every_candidate_inside_the_halo_free_range():
    frames, _, _ = _halo_stack()
    shape = (SIZE, SIZE)
    common = dict(lower=np.full(shape, -0.25, np.float32), upper=np.full(shape, 1.25, np.float32))
    plain = composite_sharpest(frames, np.arange(2.0), np.ones(shape), **common)
    wide = composite_sharpest(frames, np.arange(2.0), np.ones(shape), **common,
                              halo_free=(common["lower"], common["upper"]))
    np.testing.assert_array_equal(plain, wide)
    with pytest.raises(StackError, match="halo_free"):
        composite_sharpest(frames, np.arange(2.0), np.ones(shape), **common,
                           halo_free=(np.zeros((4, 4)), np.zeros((4, 4))))


def test_patch_statistics_are_the_box_means_and_high_pass_energy():
    from focusd.pipeline.composite import _patch_statistics

    rng = np.random.default_rng(1)
    frame = (rng.random((20, 30, 3)) * 255).astype(np.uint8)
    ys, xs = np.array([0, 7, 19]), np.array([0, 12, 29])
    mean, detail = _patch_statistics(frame, ys, xs)
    values = frame.astype(np.float64) / 255.0
    grey_mean, grey_detail = _patch_statistics(frame[..., 1], ys, xs)
    for k, (y, x) in enumerate(zip(ys, xs, strict=True)):
        # (within 3 px of the edge: the nearest whole window)
        y0, x0 = min(max(y - 3, 0), 20 - 7), min(max(x - 3, 0), 30 - 7)
        patch = values[y0:y0 + 7, x0:x0 + 7]
        box3 = np.array([[patch[r - 1:r + 2, c - 1:c + 2].mean(axis=(0, 1)) for c in range(1, 6)]
                         for r in range(1, 6)])
        high = patch[1:6, 1:6] - box3
        np.testing.assert_allclose(mean[k], patch[1:6, 1:6].mean(axis=(0, 1)), atol=1e-6)
        np.testing.assert_allclose(detail[k], (high ** 2).mean(), rtol=1e-4)
        np.testing.assert_allclose(grey_mean[k, 0], mean[k, 1], atol=1e-6)
        np.testing.assert_allclose(grey_detail[k], (high[..., 1] ** 2).mean(), rtol=1e-4)
    tiny_mean, _ = _patch_statistics(frame[:4, :5], np.array([1]), np.array([2]))
    assert tiny_mean.shape == (1, 3) and np.isfinite(tiny_mean).all()
