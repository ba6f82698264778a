"""Benchmark depth from focus and alignment on simulated stacks with known truth.

Usage::

    python benchmarks/bench_depth_align.py                # 960x640x32, all scenes
    python benchmarks/bench_depth_align.py --width 480 --height 320 --slices 16 --quick
    python benchmarks/bench_depth_align.py --out bench-out  # also writes depth-map PNGs
    python benchmarks/bench_depth_align.py --quick --skip-align --edges  # errors by edge distance

Simulated stacks (``focusd.drivers.sim``, the paper's Canon 7D + 28 mm f/4.5 preset, lens
positions evenly over 0..2.5 dpt) are rendered once and cached in ``--cache`` (default: the
system temp folder), as they take minutes at full size.

Depth error is in slice spacings against the simulator's true depth, on **textured** pixels
(local luminance variance of the true all-in-focus image above a threshold), reported

* ``int``: textured pixels farther than ``window/2 + the largest defocus radius`` from a
  depth discontinuity (> 2 slice spacings). Inside that band depth from focus is ambiguous
  by physics: a defocused occluder's blur spreads over the background and lets the
  background's sharp texture show through its own rim.
* ``all``: every textured pixel.

Measured (default configuration ``sml auto fgs box``, 960x640x32, ``--quick --skip-align``;
RMSE in slice spacings / % of textured pixels off by more than one slice; issue 3's target is
0.25 / 2 %)::

    scene        int              all
    tilted       0.220 / 0.17 %   0.220 / 0.17 %
    layers       0.181 / 0.06 %   0.976 / 1.86 %
    occluder     0.105 / 0.00 %   1.907 / 1.46 %
    textureless  0.138 / 0.06 %   1.067 / 6.42 %

The ``all`` RMSE target is out of reach of any depth map that misplaces the depth edges by a
single pixel: the true depth with every edge moved by one pixel (rows ``truth+1px``, the near
side grown by 3x3; ``truth+1px4`` by the 4 neighbours) scores, same order, 0.016 / 0.00 %,
0.904 / 0.75 %, 1.846 / 0.75 %, 0.970 / 1.77 % (``truth+1px4``: 0.016, 0.850, 1.627, 0.901 RMSE).
A depth edge is a jump of many slices, so a one-pixel ring along each edge alone gives an RMSE
of 1-2 slices. The estimate above is within 8 % of that ring on layers and occluder. The
``int`` mask leaves out the band where focus cannot place an edge to the pixel; that is where
the 0.25 target is meaningful. It is wide (``window/2`` + the largest blur radius: it keeps 72,
81 and 66 % of the textured pixels of layers, occluder, textureless); ``--edges`` also prints
both figures for the textured pixels farther than 0, 2, 4, 6, 8 px from a depth jump. Beyond
6 px (91, 92 and 83 % of them) every scene met both targets when this was first measured (RMSE
0.245 / 0.160 / 0.176, off 0.14 / 0.06 / 0.21 %), on an earlier render of the scenes. Measured
again on the current renders (``--quick --skip-align --edges``, after the exposure-normalised
fill guide), beyond 6 px: layers 0.157 / 0.13 %, occluder 0.293 / 0.07 %, textureless 0.370 /
0.42 %, and the tilted plane (no depth edges) 0.432 / 1.10 %: only layers met the RMSE target.
Since pixels without detail of their own in any slice take the fill's depth (the flat wall's
measured peaks were its neighbours'): layers 0.157 / 0.13 %, occluder 0.294 / 0.08 %,
textureless 0.154 / 0.34 %, tilted 0.416 / 1.09 % (layers 0.159 / 0.13 % since a blooming
highlight's focus comes from its clipped-area valley). Occluder's RMSE comes from 200 pixels off
by more than 3 slices (88 % of its squared error), in a few blobs of background 7-10 px from
the occluder: the largest (87 px) dark and weakly textured, where the fill left a depth between
the two surfaces, the next two (39 and 26 px) with the occluder's depth.
On the tilted plane half the squared error is on the 1.3 % of textured pixels at the frame's
left border whose focus lies in slices that do not see them (breathing magnifies the nearer
slices by up to 3.6 %: their measure there is their edge's, replicated), where the fill
extrapolates the interior's depth; most of the rest is at near focus (slices 18-24), where the
simulator's band-limited texture, magnified by breathing, measures lower (the measure is not
corrected for scale: see ``depth._sorted_measures``) and the confidence is low.
Since the second fill pass fits a plane through each pixel's voters where they lie on one
(``depth._planar_fill``, 2026-12-22) tilted is 0.241 / 0.74 %: the mean of one-sided voters,
thinning out towards the near end, had been biased by the ramp's slope.
Since the border pixels take their surroundings' depth (d0c1600) tilted is 0.260 / 0.81 %,
with a bias of -0.096 slices (0.242 RMSE without it). On the textured pixels 24+ px from the
frame's border (RMSE 0.220, bias -0.089) the bias grows toward near focus: -0.015 at slices
8-12, -0.22 at 20-24. Scaling each slice's measure by its magnification squared (SML of a band-limited texture magnified s times reads
1/s**2 of it) takes that interior to +0.025 bias and 0.190 RMSE, so the cause is breathing on
the renderer's textures, which have no detail finer than their texels. The independent
scenes' textures behave like natural ones (detail at every scale, a measure that does not
change with magnification) and lose by it: phone-small 37.64 / 32.31 -> 37.12 / 32.43 dB,
highlights-small 34.21 / 29.05 -> 33.90 / 28.59 (overall / band). Not kept: the correction
depends on the texture's spectrum, which the stack does not give the measure.

With the colour-guided edge snapping (``depth_from_focus(edge_snap=...)``; before it, same
order: int 0.221 / 0.18 %, 0.184 / 0.09 %, 0.106 / 0.01 %, 0.140 / 0.08 %; all 0.221 /
0.18 %, 1.357 / 2.64 %, 2.457 / 1.97 %, 1.452 / 8.04 %). Before issue 3's fine-window
overrides and depth-steered second fill: int 0.43 / 3.3 %, 0.64 / 1.9 %, 0.26 / 1.9 %,
0.60 / 1.8 %; all 0.43 / 3.3 %, 1.52 / 4.5 %, 2.51 / 4.6 %, 1.63 / 10.2 %. What is left of
``all`` sits within 6 px of the depth edges (``--edges``): background pixels 0-3 px from an
occluder still come out near in 22, 30 and 58 % of them on occluder, layers, textureless (45,
49 and 84 % before the snapping: the occluder's sharp edge is inside any window there, and
its blur covers them at their own focus), and the occluder's own rim 0-6 px in comes out far
(11-32 %, unchanged: its box window and the sharpest slice's colour both see the background
through the defocused rim, so colour cannot tell it from the background).

A second read of the band pixels was measured and not kept: each far-side band pixel's colour
in the slice of the near side's depth, scored under each side's in-focus colour Gaussians,
moving it near (to the mean of the local max and the near side's mean depth) when the near
side wins by 3 nats. It fixes part of the rim (occluder rim 0-3 px off 31.8 -> 22.6 %, all
1.907 / 1.46 -> 1.570 / 1.26; layers 25.2 -> 17.6 %, all 0.976 / 1.86 -> 0.850 / 1.61;
textureless all 1.067 / 6.42 -> 1.050 / 6.24; interior unchanged, the background beside the
edges within 0.3 points; depth +11 % time) but the composite prefers the rim far
(``bench_composite``: focusd halo occluder 42.50 -> 42.40 dB, edge 36.88 -> 36.72, layers
40.57 -> 40.55, reduced f/2.25 42.87 -> 42.74 and 43.08 -> 42.96; its "true depth halo" row
is below focusd's too). At a 10-nat margin (the near side's mean depth; rim still 27-28 %
off) the reduced f/2.25 occluder still lost 0.02-0.03 dB. Scoring the far-focus colour, or
moving near-side band pixels far by the same test, separated worse (the background beside an
occluder at far focus holds the occluder's blur) and cost layers' interior RMSE (0.18 ->
0.24).

Timing is wall-clock on this machine (2 cores; ``--repeat N`` keeps the best of N runs, as
the machine is shared); MP-slices/s = width x height x Z / 1e6 / s;
peak memory is the Python/numpy peak allocation during the call (tracemalloc; OpenCV's own
buffers are not counted).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

from focusd.drivers.sim.render import RENDER_VERSION
from focusd.pipeline import quality
from focusd.pipeline.align import (
    MODELS,
    align_stack,
    fit_scale_calibration,
    predicted_scales,
)
from focusd.pipeline.depth import FOCUS_MEASURES, default_window, depth_from_focus

SCENES = ("tilted", "layers", "occluder", "textureless")


def simulated(name: str, width: int, height: int, slices: int, cache: Path, seed: int = 0):
    from focusd.drivers.sim.render import simulate_stack
    from focusd.drivers.sim.scene import SimOptics, make_scene

    optics = SimOptics.preset("dslr", width=width, height=height)
    positions = np.linspace(optics.lens_min_dpt, optics.lens_max_dpt, slices)
    path = cache / f"focusd-sim-r{RENDER_VERSION}-{name}-{width}x{height}x{slices}-s{seed}.npz"
    if not path.exists():
        t = time.perf_counter()
        sim = simulate_stack(make_scene(name, seed=seed), optics, positions, seed=seed)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, frames=sim.frames, depth=sim.depth_dpt, allinfocus=sim.allinfocus)
        os.replace(tmp, path)
        print(f"# rendered {name} {width}x{height}x{slices} in {time.perf_counter() - t:.0f} s")
    data = np.load(path)
    return data["frames"], data["depth"], data["allinfocus"], positions, optics


def evaluation_masks(depth, allinfocus, spacing, blur_px, window):
    textured = quality.textured_mask(allinfocus)
    jump = cv2.morphologyEx(depth, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 2 * spacing
    band = 2 * int(np.ceil(window / 2 + blur_px)) + 1
    near = cv2.dilate(jump.astype(np.uint8), np.ones((band, band), np.uint8)) > 0
    return textured & ~near, textured


REPEAT = 1


CPU_SECONDS: list[float] = []


def timed(fn, *args, **kwargs):
    """(result, best wall time of REPEAT runs in s, peak traced MiB of the first run).

    The CPU time (all threads) of the best run goes to ``CPU_SECONDS[-1]``: on a shared
    machine it is steadier than wall time."""
    tracemalloc.start()
    t, c = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    best, cpu = time.perf_counter() - t, time.process_time() - c
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    for _ in range(REPEAT - 1):  # a shared machine: the fastest run is the least disturbed
        t, c = time.perf_counter(), time.process_time()
        fn(*args, **kwargs)
        if time.perf_counter() - t < best:
            best, cpu = time.perf_counter() - t, time.process_time() - c
    CPU_SECONDS.append(cpu)
    return out, best, peak / 2**20


class DepthStandIn:
    """A depth map in the shape of a DepthResult, for :func:`depth_errors`."""

    def __init__(self, depth_dpt):
        self.depth_dpt = depth_dpt


def depth_errors(result, depth, spacing, interior, textured):
    err = (result.depth_dpt - depth) / spacing
    rows = []
    for mask in (interior, textured):
        e = err[mask]
        rows += [float(np.sqrt(np.mean(e**2))), 100.0 * float(np.mean(np.abs(e) > 1.0))]
    return rows


#: Rings (px from the nearest depth-jump pixel) of the ``--edges`` breakdown.
RINGS = ((0, 3), (3, 6), (6, 10), (10, 20), (20, 10**6))
#: ``--edges``: RMSE and % off on textured pixels farther than these px from a depth jump.
BEYOND_PX = (0, 2, 4, 6, 8)


def edge_breakdown(result, depth, spacing, textured) -> list[str]:
    """Textured pixels off by > 1 slice, by side of the depth edge and distance from it.

    "fg" pixels are nearer than the middle of the depth range within 15 px (the occluding
    side), "bg" the others; the distance is to the nearest pixel of a > 2-slice jump."""
    err = (result.depth_dpt - depth) / spacing
    jump = cv2.morphologyEx(depth, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 2 * spacing
    dist = cv2.distanceTransform((~jump).astype(np.uint8), cv2.DIST_L2, 5)
    k = np.ones((31, 31), np.uint8)
    fg = depth > 0.5 * (cv2.dilate(depth, k) + cv2.erode(depth, k))
    n = max(1, int(textured.sum()))
    rows = []
    for side, mask in (("fg", fg), ("bg", ~fg)):
        cells = []
        for lo, hi in RINGS:
            m = textured & mask & (dist >= lo) & (dist < hi)
            if m.any():
                e = err[m]
                cells.append(f"{lo}-{hi if hi < 10**6 else ''}px {100 * np.mean(np.abs(e) > 1):4.1f}%"
                             f" ({100 * np.mean(np.abs(e) > 1) * m.sum() / n:.2f} of all;"
                             f" near {100 * np.mean(e > 1):.0f} far {100 * np.mean(e < -1):.0f})")
        if jump.any():
            rows.append(f"{side}: " + " | ".join(cells))
    if jump.any():
        # both targets on the textured pixels beyond a distance from any depth jump
        cells = []
        for beyond in BEYOND_PX:
            m = textured & (dist > beyond)
            e = err[m]
            cells.append(f">{beyond}px ({100 * m.sum() / n:.0f} % of textured) RMSE "
                         f"{np.sqrt(np.mean(e ** 2)):.3f} off {100 * np.mean(np.abs(e) > 1):.2f} %")
        rows.append("beyond: " + " | ".join(cells))
    return rows


def save_error_png(path: Path, result, depth, spacing, textured):
    """Signed error map: red too near, blue too far (full at 4 slices), green textured, white
    depth jumps."""
    from focusd.pipeline.io import write_image

    e = np.clip((result.depth_dpt - depth) / spacing / 4, -1, 1)
    rgb = np.stack([np.clip(e, 0, 1), 0.25 * textured, np.clip(-e, 0, 1)], axis=-1)
    jump = cv2.morphologyEx(depth, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 2 * spacing
    rgb[jump] = 1.0
    write_image(path, (rgb * 255 + 0.5).astype(np.uint8), overwrite=True)


def save_png(path: Path, depth, result, lo, hi):
    from focusd.pipeline.io import write_image

    def norm(x):
        return np.clip((x - lo) / (hi - lo), 0, 1)

    top = np.hstack([norm(depth), norm(result.raw_depth), norm(result.depth_dpt)])
    err = np.clip(np.abs(result.depth_dpt - depth) / (hi - lo) * 8, 0, 1)
    bottom = np.hstack([result.confidence, result.guide, err])
    img = (np.vstack([top, bottom]) * 255 + 0.5).astype(np.uint8)
    write_image(path, np.repeat(img[..., None], 3, axis=2), overwrite=True)


def bench_depth(stacks, args):
    print("\n## Depth from focus (aligned by the optics' breathing, measured per slice geometry)")
    print("scene        measure     win reg      agg    time_s  MPsl/s  cpu_s  peakMiB"
          "  rmse_int  off1_int%  rmse_all  off1_all%")
    measures = ("sml", "tenengrad") if args.quick else FOCUS_MEASURES
    windows = (None,) if args.quick else (5, 9, 15, 25, None)
    regs = ("none", "fgs") if args.quick else ("none", "fgs", "guided")
    summary: dict = {}
    for name, (frames, depth, aif, positions, optics, transforms) in stacks.items():
        z, h, w = frames.shape[:3]
        spacing = float(positions[1] - positions[0])
        blur = float(np.max(np.abs(optics.blur_radius_px(depth, positions[0]))))
        blur = max(blur, float(np.max(np.abs(optics.blur_radius_px(depth, positions[-1])))))
        configs = [(m, win, reg, "box") for m in measures for win in windows for reg in regs]
        configs.append(("sml", None, "bilateral", "box"))
        configs.append(("sml", None, "fgs", "guided"))
        for measure, window, reg, agg in configs:
            shown = "auto" if window is None else str(window)
            interior, textured = evaluation_masks(depth, aif, spacing, blur,
                                                  window or default_window(h, w))
            result, dt, peak = timed(depth_from_focus, frames, positions, measure=measure,
                                     window=window, regularize=reg, aggregate=agg,
                                     transforms=transforms)
            errs = depth_errors(result, depth, spacing, interior, textured)
            rate = w * h * z / 1e6 / dt
            summary.setdefault((measure, shown, reg, agg), []).append(errs + [rate])
            print(f"{name:12s} {measure:10s} {shown:>4s} {reg:8s} {agg:6s} {dt:6.2f} "
                  f"{rate:7.1f} {CPU_SECONDS[-1]:6.2f} {peak:8.0f}  {errs[0]:8.3f}  "
                  f"{errs[1]:9.2f}  {errs[2]:8.3f}  {errs[3]:9.2f}")
            if (measure, window, reg, agg) == ("sml", None, "fgs", "box"):
                if args.out:
                    save_png(Path(args.out) / f"depth-{name}.png", depth, result,
                             float(positions.min()), float(positions.max()))
                    save_error_png(Path(args.out) / f"error-{name}.png", result, depth,
                                   spacing, textured)
                if args.edges:
                    for row in edge_breakdown(result, depth, spacing, textured):
                        print(f"#   {name} off by > 1 slice near depth edges, {row}")
        # What the targets ask at depth edges: the true depth itself, with every depth edge
        # moved by one pixel (the near side grown by a 3x3 or a 4-neighbour dilation).
        interior, textured = evaluation_masks(depth, aif, spacing, blur, default_window(h, w))
        for label, kernel in (("truth+1px", np.ones((3, 3), np.uint8)),
                              ("truth+1px4", np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]],
                                                      np.uint8))):
            moved = DepthStandIn(cv2.dilate(depth.astype(np.float32), kernel))
            errs = depth_errors(moved, depth, spacing, interior, textured)
            print(f"{name:12s} {label:10s} {'-':>4s} {'-':8s} {'-':6s} {'-':>6s} {'-':>7s} "
                  f"{'-':>6s} {'-':>8s}  {errs[0]:8.3f}  {errs[1]:9.2f}  {errs[2]:8.3f}  "
                  f"{errs[3]:9.2f}")
        # The same on frames warped to the reference first (what interpolation does to it).
        interior, textured = evaluation_masks(depth, aif, spacing, blur, default_window(h, w))
        for interp in ("linear", "cubic"):
            aligned, _ = align_stack(frames, positions, focal_length_mm=optics.focal_length_mm,
                                     model="none", interpolation=interp)
            result, dt, peak = timed(depth_from_focus, aligned, positions)
            errs = depth_errors(result, depth, spacing, interior, textured)
            label = f"sml@{interp}"
            print(f"{name:12s} {label:10s} {'auto':>4s} {'fgs':8s} {'box':6s} {dt:6.2f} "
                  f"{w * h * z / 1e6 / dt:7.1f} {CPU_SECONDS[-1]:6.2f} {peak:8.0f}  "
                  f"{errs[0]:8.3f}  {errs[1]:9.2f}  {errs[2]:8.3f}  {errs[3]:9.2f}")
            del aligned
    print("\n## Depth summary over scenes (mean): rmse_int off1_int% rmse_all off1_all% MPsl/s")
    for key, rows in sorted(summary.items(), key=lambda kv: np.mean([r[0] for r in kv[1]])):
        m = np.mean(np.array(rows), axis=0)
        print(f"{key[0]:10s} w{key[1]:<4s} {key[2]:9s} {key[3]:6s} {m[0]:7.3f} {m[1]:7.2f} "
              f"{m[2]:7.3f} {m[3]:7.2f} {m[4]:7.1f}")


def bench_align(stacks, args):
    print("\n## Alignment (truth: thin-lens breathing about the image centre, no shift)")
    print("scene        how                      model               time_s  MPsl/s  cpu_s  "
          "residual  scale_err  shift_px")
    for name, (frames, _depth, _aif, positions, optics, _tr) in stacks.items():
        z, h, w = frames.shape[:3]
        ref = int(np.argmax(positions))
        truth = predicted_scales(positions, optics.focal_length_mm, ref)
        centre = np.array([(w - 1) / 2, (h - 1) / 2, 1.0])
        cal = fit_scale_calibration(frames, positions)
        runs = [("auto", {}), ("auto+optics", {"focal_length_mm": optics.focal_length_mm}),
                ("calibration", {"calibration": cal})]
        if not args.quick:
            runs += [(m, {"model": m}) for m in MODELS[1:]]
        for how, kwargs in runs:
            (_, result), dt, _ = timed(align_stack, frames, positions, **kwargs)
            scale_err = float(np.max(np.abs(result.scales / truth - 1)))
            shift = float(np.max(np.abs(result.transforms @ centre - centre[:2])))
            res = result.residual_after
            print(f"{name:12s} {how:24s} {result.model:18s} {dt:6.2f} "
                  f"{w * h * z / 1e6 / dt:7.1f} {CPU_SECONDS[-1]:6.2f}  {res:8.4f}  "
                  f"{scale_err:9.2e}  {shift:8.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=960)
    parser.add_argument("--height", type=int, default=640)
    parser.add_argument("--slices", type=int, default=32)
    parser.add_argument("--scenes", nargs="+", default=list(SCENES))
    parser.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "focusd-bench"))
    parser.add_argument("--out", help="folder for depth-map PNGs (truth|raw|regularised over "
                                      "confidence|guide|error)")
    parser.add_argument("--quick", action="store_true", help="fewer configurations")
    parser.add_argument("--edges", action="store_true",
                        help="default configuration: textured pixels off by > 1 slice by side "
                             "of the depth edge and distance from it")
    parser.add_argument("--skip-align", action="store_true")
    parser.add_argument("--repeat", type=int, default=1, help="time the best of N runs")
    args = parser.parse_args()
    global REPEAT
    REPEAT = max(1, args.repeat)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
    stacks = {}
    for name in args.scenes:
        frames, depth, aif, positions, optics = simulated(name, args.width, args.height,
                                                          args.slices, cache)
        _, prediction = align_stack(frames, positions, focal_length_mm=optics.focal_length_mm,
                                    model="none")
        stacks[name] = (frames, depth, aif, positions, optics, prediction.transforms)
    print(f"# {args.width}x{args.height}x{args.slices}, dslr preset (28 mm f/4.5), "
          f"{cv2.getNumThreads()} OpenCV threads")
    bench_depth(stacks, args)
    if not args.skip_align:
        bench_align(stacks, args)


if __name__ == "__main__":
    main()
