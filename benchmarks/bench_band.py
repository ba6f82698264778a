"""Where the depth-edge band's error lies: by side of the edge and distance from it.

The band PSNR (pixels within twice the local blur radius of a depth edge) is one number over
two kinds of pixel: the near surface's rim, which the slice focused on it shows exactly and
the farther slices show with the background seen through its defocused border, and the far
surface beside it, where a farther focus spreads the near surface's blur over it (a halo) and
a nearer one blurs it. This splits the band by the true depth into the near and the far side
and into rings of distance from the nearest depth jump, and prints, per part: its pixels, its
share of focusd's squared error in the band, and the PSNR of

* ``focusd``: the all-in-focus composite with the given preset (default ``balanced``);
* ``halo off``: the same with halo correction off;
* ``naive``: the floor (:func:`focusd.pipeline.naive.naive_argmax`);
* ``true slice``: each pixel from the slice focused nearest its true depth (what depth
  from focus aims at, without halo correction);
* ``best slice``: each pixel from whichever slice is closest to the truth there (an
  optimistic bound: it also picks by the noise);
* with ``--true-depth``, ``true depth``: focusd's composite with depth from focus's maps
  replaced by the true depth (confident and supported everywhere), which tells the depth's
  share of the error from the compositing's.

The slices of the last two are focusd's, warped into the reference geometry. Run::

    .venv/bin/python benchmarks/bench_band.py --recorded ../shared/data/independent/phone-small
    .venv/bin/python benchmarks/bench_band.py --scenes macro,occluder --size 960x640x4 --true-depth

A recorded scene is a folder in the independent scenes' layout whose truth holds the true
depth of its reference slice (``truth/depth_dpt.npy``); a bench scene is rendered by the
project's simulator (cached in ``--cache``). Side: nearer than the middle of the true depth
range within 15 px. Distance: to the nearest pixel whose 3x3 neighbourhood spans more than
half a slice spacing of true depth.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from focusd.daemon import bench
from focusd.pipeline import depth as depthing
from focusd.pipeline.naive import naive_argmax
from focusd.pipeline.optics import fractional_rank
from focusd.pipeline.process import PreparedStack

RINGS = ((0, 2), (2, 4), (4, 7), (7, 12), (12, None))
METHODS = ("focusd", "halo off", "naive", "true slice", "best slice")


def recorded(folder: Path):
    """(scene, true depth in dioptres (H, W) in the reference slice's geometry, that slice)."""
    scene = bench.load_recorded_scene(folder)
    meta = json.loads((folder / "truth" / "truth.json").read_text())
    path = folder / "truth" / "depth_dpt.npy"
    if not path.is_file():
        raise SystemExit(f"{folder}: no truth/depth_dpt.npy (the true depth) to split the band by")
    return scene, np.load(path).astype(np.float32), int(meta["reference"]["slice_index"])


def simulated(name: str, size: str, cache: Path):
    """(bench scene ``name`` at ``size`` "WxHxZ", its true depth in dioptres, its reference
    slice): the simulator's render, cached in ``cache``."""
    w, h, z = (int(v) for v in size.split("x"))
    scene = bench.simulated_scene(name, w, h, z, cache=cache)
    depth = bench.simulate(bench.SCENARIOS[name], w, h, z, cache=cache).depth_dpt
    return scene, np.asarray(depth, np.float32), next(iter(scene.truths))


@contextmanager
def true_depth(depth_dpt: np.ndarray):
    """Within it, depth from focus returns the true depth ``depth_dpt`` ((H, W) dioptres,
    resized to its map) as its depth, raw depth and sorted index, confident and supported
    everywhere (an oracle: only this benchmark replaces it)."""
    measured = depthing.depth_from_focus

    def oracle(*args, **kwargs):
        d = measured(*args, **kwargs)
        truth = np.asarray(depth_dpt, np.float32)
        if truth.shape != d.depth.shape:
            truth = cv2.resize(truth, d.depth.shape[::-1], interpolation=cv2.INTER_NEAREST)
        xs = np.sort(np.asarray(d.positions, np.float64))
        truth = np.clip(truth, xs[0], xs[-1])
        ones = np.ones(truth.shape, bool)
        return replace(d, depth=truth, raw_depth=truth, confidence=np.ones_like(truth),
                       sorted_index=fractional_rank(truth, xs).astype(np.float32),
                       supported=ones, measured=ones)

    depthing.depth_from_focus = oracle
    try:
        yield
    finally:
        depthing.depth_from_focus = measured


def unit(image, dtype) -> np.ndarray:
    """``image`` as float32 in [0, 1] units of frames of ``dtype`` (integers scaled by their
    maximum; float frames are already in [0, 1])."""
    image = np.asarray(image, np.float32)
    if np.issubdtype(dtype, np.integer):
        image = image / np.float32(np.iinfo(dtype).max)
    return image


def squared_errors(scene, depth, reference: int, preset: str, with_true_depth: bool = False):
    """({method: (H, W) squared error per pixel}, the band minus the scorer's border, the
    smallest slice spacing in dioptres)."""
    st, c = scene.stack, scene.stack.camera
    truth, band = scene.truths[reference]
    args = dict(focal_length_mm=c.focal_length_mm, f_number=c.f_number,
                pixel_pitch_mm=c.pixel_pitch_mm, preset=preset)
    prepared = PreparedStack(st.frames, st.lens_positions_dpt(), **args)
    if prepared.reference_index != reference:
        raise SystemExit(f"{scene.name}: focusd composites in slice {prepared.reference_index}'s "
                         f"geometry, the true depth is in slice {reference}'s")
    dtype = st.frames.dtype
    images = {
        "focusd": unit(prepared.composite(mode="allfocus").image, dtype),
        "halo off": unit(prepared.composite(mode="allfocus", halo_correction=False).image, dtype),
        # (sRGB in [0, 1] whatever the frames' dtype)
        "naive": naive_argmax(st.frames, st.lens_positions_dpt(),
                              focal_length_mm=c.focal_length_mm),
    }
    if with_true_depth:
        with true_depth(depth):
            oracle = PreparedStack(st.frames, st.lens_positions_dpt(), **args)
        images["true depth"] = unit(oracle.composite(mode="allfocus").image, dtype)
    errors = {k: ((np.clip(v, 0, 1) - truth) ** 2).mean(axis=2) for k, v in images.items()}
    frames = prepared.frames
    per_slice = np.stack([((unit(f, dtype) - truth) ** 2).mean(axis=2) for f in frames])
    positions = np.asarray(prepared.lens_positions_dpt, np.float64)
    nearest = np.abs(depth[None] - positions[:, None, None]).argmin(axis=0)
    errors["true slice"] = np.take_along_axis(per_slice, nearest[None], 0)[0]
    errors["best slice"] = per_slice.min(axis=0)
    h, w = truth.shape[:2]
    crop = np.zeros((h, w), bool)
    bh, bw = round(0.04 * h), round(0.04 * w)
    crop[bh:h - bh, bw:w - bw] = True
    return errors, band & crop, float(np.min(np.abs(np.diff(np.sort(positions)))))


def psnr(e2: np.ndarray) -> float:
    return 10 * math.log10(1 / max(float(e2.mean()), 1e-12)) if e2.size else float("nan")


def report(name: str, errors: dict, band: np.ndarray, depth: np.ndarray, spacing: float) -> None:
    k = np.ones((31, 31), np.uint8)
    near_side = depth > 0.5 * (cv2.dilate(depth, k) + cv2.erode(depth, k))
    gradient = cv2.morphologyEx(depth, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))
    jump = gradient > 0.5 * spacing
    dist = cv2.distanceTransform((~jump).astype(np.uint8), cv2.DIST_L2, 5)
    methods = [m for m in METHODS if m in errors] + [m for m in errors if m not in METHODS]
    total = float(errors["focusd"][band].sum())
    print(f"\n{name}: band {int(band.sum())} px; PSNR dB "
          + ", ".join(f"{m} {psnr(errors[m][band]):.2f}" for m in methods))
    print(f"{'part':<14} {'px':>6} {'SE share':>8} " + " ".join(f"{m:>10}" for m in methods))
    for side, mask in (("near", near_side), ("far", ~near_side)):
        for lo, hi in (((0, None),) + RINGS):
            part = band & mask & (dist >= lo) & (dist < (hi if hi is not None else np.inf))
            if not part.any():
                continue
            ring = "all" if (lo, hi) == (0, None) else f"{lo}-{hi or ''}px"
            label = f"{side} {ring}"
            share = float(errors["focusd"][part].sum()) / max(total, 1e-12)
            print(f"{label:<14} {int(part.sum()):>6} {share:>8.2f} "
                  + " ".join(f"{psnr(errors[m][part]):>10.2f}" for m in methods))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recorded", nargs="*", default=[], help="scene folders with truth")
    ap.add_argument("--scenes", default="", help="bench scenes, comma-separated")
    ap.add_argument("--size", default="320x213x32", help="bench scenes' WxHxSLICES")
    ap.add_argument("--preset", default="balanced")
    ap.add_argument("--true-depth", action="store_true",
                    help="also composite with the true depth in place of the measured one")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "focusd-bench-cache"))
    args = ap.parse_args()
    runs = [(Path(f).name, lambda f=f: recorded(Path(f))) for f in args.recorded]
    runs += [(f"{n} {args.size}", lambda n=n: simulated(n, args.size, Path(args.cache)))
             for n in filter(None, args.scenes.split(","))]
    if not runs:
        ap.error("give --recorded folders or --scenes")
    for name, load in runs:
        try:
            scene, depth, reference = load()
        except bench.BenchError as exc:
            raise SystemExit(f"bench_band: {exc}") from None
        errors, band, spacing = squared_errors(scene, depth, reference, args.preset,
                                               args.true_depth)
        report(name, errors, band, depth, spacing)


if __name__ == "__main__":
    main()
