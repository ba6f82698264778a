"""The memory a composite holds: frames let go of before the outputs are written, maps in the
smallest dtype that keeps their values, full-size maps made once and dropped (issue 17)."""

import gc
import weakref

import numpy as np
import pytest

from focusd.pipeline import process
from focusd.pipeline.errors import StackError
from focusd.pipeline.maps import UpsampledDepth

W, H, Z = 240, 160, 12


@pytest.fixture(scope="module")
def sim():
    import focusd.drivers.sim.render as render
    import focusd.drivers.sim.scene as scene
    opt = scene.SimOptics.preset("dslr", width=W, height=H)
    return render.simulate_stack(scene.make_scene("layers"), opt, np.linspace(0, 2.5, Z), seed=3)


def _prepared(frames, positions=None, **kwargs):
    # depth at half resolution, so that the full-size maps are upsampled (UpsampledDepth)
    return process.PreparedStack(frames, positions, preset="balanced",
                                 preset_overrides={"depth_scale": 0.5}, **kwargs)


def test_released_frames_are_freed_and_the_results_stay_readable(sim):
    frames = sim.frames.copy()
    prepared = _prepared(frames, sim.lens_positions_dpt(), copy=False)
    result = prepared.composite()
    expected = prepared.composite().image
    shape, dtype = prepared.shape, prepared.dtype
    gone = weakref.ref(frames)
    del frames
    prepared.release_frames()
    gc.collect()
    assert gone() is None  # nothing else held the stack
    assert prepared.shape == shape and prepared.dtype == dtype
    np.testing.assert_array_equal(result.image, expected)
    for name in ("depth_map", "confidence", "final_map", "preliminary_map", "achieved_defocus"):
        assert getattr(result, name).shape == shape[1:3]
    with pytest.raises(StackError, match="released"):
        prepared.composite()
    with pytest.raises(StackError, match="released"):
        _ = prepared.frames


def test_coverage_maps_are_bytes_and_clamp_alike(sim):
    prepared = _prepared(sim.frames, sim.lens_positions_dpt())
    lo, hi = prepared.coverage()
    assert lo.dtype == hi.dtype == np.uint8
    assert 0 <= lo.min() and hi.max() <= Z - 1 and np.all(lo <= hi)
    assert hi.min() < Z - 1  # the nearer slices miss a border of the reference's view


def test_blur_estimate_leaves_no_full_size_sorted_index_behind(sim):
    prepared = _prepared(sim.frames)  # no lens positions: the blur per step is measured
    assert isinstance(prepared.depth, UpsampledDepth)
    once = prepared.depth.uncached("sorted_index")
    prepared.measure_blur_per_step()
    assert "sorted_index" not in prepared.depth._maps
    np.testing.assert_array_equal(once, prepared.depth.sorted_index)  # the same map, kept now
    assert prepared.depth.uncached("sorted_index") is prepared.depth.sorted_index


def test_freed_memory_goes_back_where_the_c_library_can(monkeypatch):
    import platform

    from focusd.pipeline import memory

    returned = memory.return_freed_memory()
    assert isinstance(returned, bool)
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert returned
    monkeypatch.setattr(memory, "_malloc_trim", lambda: None)  # no glibc: nothing to do
    assert memory.return_freed_memory() is False
