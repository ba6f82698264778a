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
