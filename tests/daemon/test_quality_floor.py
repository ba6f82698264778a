"""The quality floor (issue 14): on the three independent scenes and on every bench scene, the
default all-in-focus composite clears the naive per-pixel argmax by 0.5 dB overall and is not
below it in the depth-edge band, and halo correction costs at most 0.2 dB in the band.
Also macro at 480x320x16, a middle size where it had fallen below the floor.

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


def test_macro_clears_the_floor_at_480x320():
    """A middle size: macro was 36.31 against the floor's 37.34 dB in the band (and 1.8 dB
    below it at 640x416), its dark visor beside the spoon taking the background's depth from
    the fill, while a clipped reflection's glare took the confidence of every pixel within
    the sweep's largest blur of it, also of those whose peak lies in a slice the reflection's
    glow does not reach (``depth._glow_in_peak_slice``)."""
    _check(*_figures(bench.simulated_scene("macro", 480, 320, 16)))


@pytest.mark.parametrize("name", ["dslr-small", "phone-small", "highlights-small"])
def test_independent_scene_clears_the_floor(name):
    _check(*_figures(_independent(name)[0]))


def _independent(name: str, *, thinned: bool = False):
    """(the independent scene ``name``, the original index of each of its slices); thinned,
    every 8th of its 32 slices (every 4th of highlights-small's 16) through the middle one,
    whose truth is there. Skips where the scenes are absent."""
    folder = INDEPENDENT / name
    if not folder.is_dir():
        pytest.skip(f"independent scenes not found under {INDEPENDENT}")
    scene = bench.load_recorded_scene(folder)
    z = scene.stack.frames.shape[0]
    if not thinned:
        return scene, list(range(z))
    from focusd.pipeline.stack import FocalStack

    stack = scene.stack
    keep = [k for k in range(z) if (k - z // 2) % max(1, z // 4) == 0]
    assert len(keep) == 4
    thinned_stack = FocalStack(stack.frames[keep], [stack.info[k] for k in keep], stack.camera,
                               color=stack.color)
    return bench.RecordedScene(f"{name} x4", thinned_stack, scene.truths), keep


@pytest.mark.parametrize("name", ["dslr-small", "phone-small", "highlights-small"])
def test_independent_scene_clears_the_floor_thinned_to_four_slices(name):
    """The same scenes thinned to 4 slices (:func:`_independent`): a sparse sweep of scenes
    focusd was not tuned to. There a bright feature's defocused light in a dark pixel's
    window (a star's ring, the helmet rim's ramp) had won the depth in the slices it is
    blurred in (``depth._DefocusedPeaks``: highlights-small 31.72 -> 33.05 dB, phone-small
    34.20 -> 34.91; the floor 30.20 and 32.69)."""
    _check(*_figures(_independent(name, thinned=True)[0]))


@pytest.mark.slow
def test_halo_correction_costs_little_on_a_dark_stack_at_960(tmp_path):
    """Lowlight (layers at 8 % exposure) at 960x640x32, the size at which edge snapping runs:
    there halo correction cost 0.30 dB in the band while near-looking background pixels beside
    near edges, and pixels whose depth the fill carried, were halo sources (measured 0.13 dB
    since they are not: ``DepthResult.supported``, ``DepthResult.measured``). About 40 s, most
    of it the render."""
    _check(*_figures(bench.simulated_scene("lowlight", 960, 640, 32, cache=tmp_path)))


def _flat_far_from_edges(truth, edges, *, share=0.2, distance_px=10):
    """(H, W) bool: the flattest ``share`` of the truth (7x7 luminance variance), farther than
    ``distance_px`` from a true depth edge, without the scorer's 4 % border."""
    import cv2
    import numpy as np

    grey = truth.mean(axis=2).astype(np.float32)
    variance = cv2.boxFilter(grey * grey, -1, (7, 7)) - cv2.boxFilter(grey, -1, (7, 7)) ** 2
    flat = variance < np.percentile(variance, 100 * share)
    away = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 5) > distance_px
    h, w = flat.shape
    inside = np.zeros_like(flat)
    inside[round(0.04 * h):h - round(0.04 * h), round(0.04 * w):w - round(0.04 * w)] = True
    return flat & away & inside


@pytest.mark.parametrize("thinned", [False, True], ids=["all slices", "4 slices"])
@pytest.mark.parametrize("name", ["dslr-small", "phone-small", "highlights-small"])
def test_flat_regions_are_no_worse_than_the_best_single_slice(name, thinned):
    """Issue 14, item 4: where no slice is measurably sharper, the composite is no worse than
    the best single slice there. On phone-small it was 0.72 dB worse (47.16 against 47.88 dB)
    while one unsupported pixel's false near depth (a dark pixel beside the helmet's white
    rim, alone among neighbours the fill had given the surface's depth) widened its
    neighbours' candidates to the nearest slice, whose defocused glow of the rim won them.
    Thinned to 4 slices it was 3.1 dB worse (43.32 against 46.46 over the flat 20 %), until
    depth stopped taking such pixels' peaks from the slices the rim is blurred in
    (``depth._DefocusedPeaks``: 50.21 against 47.14 here)."""
    import numpy as np

    from focusd.pipeline import io
    from focusd.pipeline.process import PreparedStack

    scene, original = _independent(name, thinned=thinned)
    stack, camera = scene.stack, scene.stack.camera
    prepared = PreparedStack(stack.frames, stack.lens_positions_dpt(),
                             focal_length_mm=camera.focal_length_mm, f_number=camera.f_number,
                             pixel_pitch_mm=camera.pixel_pitch_mm)
    truth, _ = scene.truths[original[prepared.reference_index]]
    edges, _ = io.read_image(INDEPENDENT / name / "truth" / "edges.png")
    edges = np.asarray(edges)
    mask = _flat_far_from_edges(truth, (edges[..., 0] if edges.ndim == 3 else edges) > 0)
    assert mask.sum() > 1000
    top = float(np.iinfo(stack.frames.dtype).max)

    def psnr(image):
        e2 = ((np.asarray(image, np.float64) / top - truth) ** 2).mean(axis=2)
        return 10 * math.log10(1 / float(e2[mask].mean()))

    composite = psnr(prepared.composite(mode="allfocus").image)
    best_slice = max(psnr(frame) for frame in prepared.frames)
    assert composite >= best_slice, (composite, best_slice)
