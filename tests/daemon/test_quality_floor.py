"""The quality floor (issue 14): on the three independent scenes and on every bench scene, the
default all-in-focus composite clears the naive per-pixel argmax by 0.5 dB overall and is not
below it in the depth-edge band, and halo correction costs at most 0.2 dB in the band.

Not timed. The bench scenes render at the independent scenes' size (320x213x32) in about two
seconds each; the independent scenes live outside the repository (``../shared``) and are
skipped, with a message, where they are absent.
"""

import math
from pathlib import Path

import pytest

from focusd.daemon import bench

INDEPENDENT = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "independent"
OVERALL_MARGIN_DB = 0.5
HALO_COST_DB = 0.2


def _figures(scene):
    rows = {r["method"]: r for r in bench.score_scene(scene, peers=False)}
    return rows["floor: naive argmax"], rows["focusd"], rows["focusd, halo off"]


def _check(floor, on, off):
    assert on["psnr_db"] >= floor["psnr_db"] + OVERALL_MARGIN_DB, (on, floor)
    if math.isnan(floor["psnr_band_db"]):  # a scene without depth edges (the tilted plane)
        return
    assert on["psnr_band_db"] >= floor["psnr_band_db"], (on, floor)
    assert on["psnr_band_db"] >= off["psnr_band_db"] - HALO_COST_DB, (on, off)


@pytest.mark.parametrize("name", list(bench.SCENARIOS))
def test_bench_scene_clears_the_floor(name, tmp_path):
    _check(*_figures(bench.simulated_scene(name, 320, 213, 32, cache=tmp_path)))


@pytest.mark.parametrize("name", list(bench.SCENARIOS))
def test_bench_scene_clears_the_floor_on_a_sparse_sweep(name, tmp_path):
    """Four slices over the scene's range, the blur growing by 0.85-1.9 px a step: the
    all-in-focus choice is the per-pixel selection, among candidates that reach one slice step
    around each pixel's depth. Blending the bracketing slices there fell below the floor in
    the band on 6 of the 7 scenes with depth edges (by 1.4-7.3 dB); reaching the median
    step's blur instead of a step left macro 0.29 dB short in the band."""
    _check(*_figures(bench.simulated_scene(name, 320, 213, 4, cache=tmp_path)))


@pytest.mark.parametrize("name", ["dslr-small", "phone-small", "highlights-small"])
def test_independent_scene_clears_the_floor(name):
    folder = INDEPENDENT / name
    if not folder.is_dir():
        pytest.skip(f"independent scenes not found under {INDEPENDENT}")
    _check(*_figures(bench.load_recorded_scene(folder)))


@pytest.mark.slow
def test_halo_correction_costs_little_on_a_dark_stack_at_960(tmp_path):
    """Lowlight (layers at 8 % exposure) at 960x640x32, the size at which edge snapping runs:
    there halo correction cost 0.30 dB in the band while near-looking background pixels beside
    near edges, and pixels whose depth the fill carried, were halo sources (measured 0.13 dB
    since they are not: ``DepthResult.supported``, ``DepthResult.measured``). About 40 s, most
    of it the render."""
    _check(*_figures(bench.simulated_scene("lowlight", 960, 640, 32, cache=tmp_path)))
