"""Benchmark of the simulator's thin-lens renderer: time per frame, throughput, memory, quality.

Run:  .venv/bin/python benchmarks/bench_sim_render.py [--quick]

Prints one table row per (scene, size, focus, samples): seconds per frame (best of
``--repeat``), megapixel-slices per second, peak traced memory of the render, and two quality
figures: PSNR (dB, sRGB) against a K=512 reference render of the same frame (at sizes up to
240x160 only; larger references take minutes), and, for the ``point`` rows, the relative error of
the measured blur radius against thin-lens C = A S |P_hat - P| / pitch.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
import tracemalloc

import numpy as np

from focusd.drivers.sim import textures as tx
from focusd.drivers.sim.render import auto_samples, render_irradiance, render_pinhole
from focusd.drivers.sim.scene import Scene, SimOptics, Surface, make_scene


def point_scene() -> Scene:
    size = (2.4, 2.4)
    tex, alpha = tx.emissive_discs((64, 64), size, [(0.0, 0.0)], radius_mm=0.3, radiance=20.0)
    light = Surface("light", tex, alpha, 500.0, (20.0, -10.0), size)
    black = Surface("black", tx.flat((16, 16), (0, 0, 0)), tx.full_mask((16, 16)), 5000.0, (0, 0), (5000.0, 5000.0), border="mirror")
    return Scene("point", (light, black))


def second_moment(image: np.ndarray) -> float:
    lum = image.sum(axis=2).astype(np.float64)
    rows, cols = np.indices(lum.shape)
    total = lum.sum()
    cy, cx = (lum * rows).sum() / total, (lum * cols).sum() / total
    return float((lum * ((rows - cy) ** 2 + (cols - cx) ** 2)).sum() / total)


def timed(fn, repeat: int, *fn_args, **fn_kwargs):
    best, result, peak = math.inf, None, 0
    for _ in range(repeat):
        tracemalloc.start()
        t0 = time.perf_counter()
        result = fn(*fn_args, **fn_kwargs)
        best = min(best, time.perf_counter() - t0)
        peak = max(peak, tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    return best, result, peak


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes only")
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    sizes = [(160, 120), (240, 160)] + ([] if args.quick else [(960, 640)])
    cases = [("occluder", 0.0), ("occluder", 2.5), ("tilted", 0.0), ("layers", 2.5), ("highlights", 2.5), ("point", 0.0)]
    scenes = {name: (point_scene() if name == "point" else make_scene(name)) for name, _ in cases}
    for scene in scenes.values():
        for surface in scene.surfaces:
            _ = surface.levels  # build the prefiltered pyramids outside the timings
    print(f"{'scene':<11} {'size':>8} {'dpt':>4} {'K':>4} {'s/frame':>8} {'Mpx*sl/s':>9} {'peak MB':>8} {'PSNR dB':>8} {'radius err':>10}")
    for width, height in sizes:
        optics = SimOptics.preset("dslr", width=width, height=height)
        for name, focus in cases:
            scene = scenes[name]
            opt = dataclasses.replace(optics, f_number=1.4) if name == "point" else optics
            for samples in ([None, 32] if width == 160 else [None]):
                k = samples or auto_samples(scene, opt, focus)
                seconds, image, peak = timed(render_irradiance, args.repeat, scene, opt, focus, samples=k)
                psnr = ""
                if width * height <= 240 * 160:
                    ref = render_irradiance(scene, opt, focus, samples=512)
                    err = np.mean((tx.linear_to_srgb(ref) - tx.linear_to_srgb(image)) ** 2)
                    psnr = f"{10 * math.log10(1 / err):.1f}" if err > 0 else "inf"
                radius = ""
                if name == "point":
                    expected = abs(float(opt.blur_radius_px(2.0, focus)))
                    sharp, _ = render_pinhole(scene, opt, focus)
                    measured = math.sqrt(2 * (second_moment(image) - second_moment(sharp)))
                    radius = f"{(measured / expected - 1) * 100:+.1f}% of {expected:.1f}px"
                mpx = width * height / 1e6 / seconds
                print(f"{name:<11} {width:>4}x{height:<3} {focus:>4.1f} {k:>4} {seconds:>8.3f} {mpx:>9.2f} {peak / 2**20:>8.1f} {psnr:>8} {radius:>10}")


if __name__ == "__main__":
    main()
