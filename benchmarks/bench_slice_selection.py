"""Benchmark: PreparedStack(warp="selected") against warp="all" (issue 7).

``warp="all"`` warps every slice into the reference geometry before depth is measured;
``warp="selected"`` estimates the transforms, measures depth on the raw slices (each in its own
geometry) and warps a slice only when a composite's plan selects it.

Scene: the simulator's "layers" (a few depth layers, dslr optics, sweep 0..2.5 dpt). Per
configuration, best of ``--repeat`` runs: prepare + all-in-focus composite, then one reduced
composite (f/1 focused on a slice no layer sits at, so it warps more slices); columns: seconds,
megapixel-slices per second (prepare + all-in-focus), slices warped after each composite,
peak memory (tracemalloc, numpy allocations; untouched pages of the lazily filled stack count
here though the kernel never maps them) and PSNR of the all-in-focus composite against the
renderer's pinhole truth.

Run::

    .venv/bin/python benchmarks/bench_slice_selection.py                  # 960x640, 32 slices
    .venv/bin/python benchmarks/bench_slice_selection.py --size 480x320 --slices 16
    .venv/bin/python benchmarks/bench_slice_selection.py --upscale 4 --repeat 1   # 3840x2560

``--upscale N`` enlarges the rendered stack (and its truth) N times with cubic interpolation:
the large-frame case (depth then runs at reduced resolution, warping stays full-size) without
rendering it.

Simulated stacks are cached in ``--cache`` (default: a folder in the system temp directory).
"""

from __future__ import annotations

import argparse
import pickle
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

from focusd.drivers.sim.render import RENDER_VERSION, simulate_stack
from focusd.drivers.sim.scene import SimOptics, make_scene
from focusd.pipeline.io import to_srgb8
from focusd.pipeline.process import PreparedStack


def _stack(width: int, height: int, slices: int, cache: Path):
    path = cache / f"r{RENDER_VERSION}_layers_{width}x{height}x{slices}.pkl"
    if path.exists():
        return pickle.loads(path.read_bytes())
    optics = SimOptics.preset("dslr", width=width, height=height)
    ss = simulate_stack(make_scene("layers"), optics, np.linspace(0, 2.5, slices))
    cache.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(ss))
    return ss


def _psnr(a, b) -> float:
    return float(10 * np.log10(1 / np.mean((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2)))


def _run(ss, warp: str, upscale: int = 1):
    optics = ss.optics
    kwargs = {
        "focal_length_mm": optics.focal_length_mm,
        "f_number": optics.f_number,
        "pixel_pitch_mm": optics.pixel_pitch_mm / upscale,
        "warp": warp,
    }
    t0 = time.perf_counter()
    prepared = PreparedStack(ss.frames, ss.lens_positions_dpt(), **kwargs)
    sharp = prepared.composite(mode="allfocus")
    t_allfocus = time.perf_counter() - t0
    after_allfocus = int(prepared.slices_warped.sum())
    used = prepared.depth.slices_used
    positions = ss.lens_positions_dpt()
    # a focus no layer sits at: the middle unused slice
    unused = np.flatnonzero(~used)
    focus = float(positions[unused[len(unused) // 2]] if unused.size else positions.mean())
    t1 = time.perf_counter()
    prepared.composite(mode="reduced", focus_dpt=focus, f_number_virtual=1.0)
    t_reduced = time.perf_counter() - t1
    return {
        "t_allfocus": t_allfocus,
        "t_reduced": t_reduced,
        "align": sharp.timings["align"],
        "warp": sharp.timings.get("warp", 0.0),
        "after_allfocus": after_allfocus,
        "after_reduced": int(prepared.slices_warped.sum()),
        "used": int(used.sum()),
        "image": sharp.image,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="960x640", help="WIDTHxHEIGHT (default 960x640)")
    parser.add_argument("--slices", type=int, default=32)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--upscale", type=int, default=1, help="enlarge the stack N times")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "focusd-bench")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    ss = _stack(width, height, args.slices, args.cache)
    truth = to_srgb8(ss.allinfocus) / 255.0
    if args.upscale > 1:
        width, height = width * args.upscale, height * args.upscale
        big = np.empty((ss.frames.shape[0], height, width, 3), ss.frames.dtype)
        for i, frame in enumerate(ss.frames):
            big[i] = cv2.resize(frame, (width, height), interpolation=cv2.INTER_CUBIC)
        ss.frames = big
        truth = cv2.resize(truth, (width, height), interpolation=cv2.INTER_CUBIC)
    mpx_slices = width * height * args.slices / 1e6
    z = args.slices
    print(f"layers {width}x{height}x{z}, best of {args.repeat} (configurations interleaved)")
    print(f"{'warp':>9} {'prep+AIF s':>10} {'align s':>7} {'warp s':>6} {'MPx-sl/s':>8} "
          f"{'reduced s':>9} {'warped AIF':>10} {'+reduced':>8} {'used':>4} {'peak MB':>7} "
          f"{'AIF dB':>6}")
    best: dict[str, dict] = {}
    for _ in range(args.repeat):
        for warp in ("all", "selected"):
            r = _run(ss, warp, args.upscale)
            if warp not in best or r["t_allfocus"] < best[warp]["t_allfocus"]:
                best[warp] = r
    for warp in ("all", "selected"):
        tracemalloc.start()
        _run(ss, warp, args.upscale)
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        r = best[warp]
        print(f"{warp:>9} {r['t_allfocus']:10.3f} {r['align']:7.3f} {r['warp']:6.3f} "
              f"{mpx_slices / r['t_allfocus']:8.1f} {r['t_reduced']:9.3f} "
              f"{r['after_allfocus']:>7d}/{z:<2d} {r['after_reduced']:>5d}/{z:<2d} "
              f"{r['used']:4d} {peak:7.0f} {_psnr(r['image'] / 255, truth):6.2f}")


if __name__ == "__main__":
    main()
