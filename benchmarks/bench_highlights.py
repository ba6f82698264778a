"""The clipped-highlight step of depth from focus on a starfield: time and memory against the
number of point lights.

A night sky or a city at night clips hundreds to thousands of point lights. Depth from focus
finds the ones that bloom (their clipped area grows with defocus), fits each one's focus to its
clipped area over the sweep and cuts out its core (``focusd.pipeline.depth._highlight_reach``).
This times that step alone on synthetic clipped records: N discs at random places and foci,
radius ``1 + 0.35 |rank - focus|`` px in each of 16 slices, at depth resolution (2304x1296 is a
12 MP stack's, at 0.5x).

Run::

    .venv/bin/python benchmarks/bench_highlights.py                  # 100, 400, 1500 lights
    .venv/bin/python benchmarks/bench_highlights.py --spots 3000 --size 1152x648

Prints one row per count (and one with ``--specks``: the first count of lights on a near-white
wall whose noise clips at random): seconds (fastest of ``--repeat``), traced peak memory of the
step, how many lights bloom (have a core) and the share of the frame the step confounds.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import cv2
import numpy as np

from focusd.pipeline.depth import _highlight_reach


def starfield(n: int, width: int, height: int, slices: int, seed: int = 0,
              specks: float = 0.0) -> dict:
    """The scan's record of clipped pixels ("mask": their union, "slices": each sorted rank's
    bit-packed pixels) for ``n`` blooming point lights, and with ``specks`` that fraction of
    the pixels of a near-white wall (the middle of the frame) clipped at random in each slice
    (noise about the clipping level: thousands of one-pixel components that never bloom)."""
    rng = np.random.default_rng(seed)
    ys, xs = rng.integers(20, height - 20, n), rng.integers(20, width - 20, n)
    foci = rng.uniform(0, slices - 1, n)
    wall = np.zeros((height, width), bool)
    wall[height // 6 : 5 * height // 6, width // 6 : 5 * width // 6] = True
    union = np.zeros((height, width), bool)
    packed = []
    for rank in range(slices):
        mask = np.zeros((height, width), np.uint8)
        for y, x, f in zip(ys, xs, foci, strict=True):
            cv2.circle(mask, (int(x), int(y)), int(round(1 + 0.35 * abs(rank - f))), 1, -1)
        seen = mask > 0
        if specks:
            seen |= wall & (rng.random((height, width)) < specks)
        union |= seen
        packed.append((rank, np.packbits(seen.reshape(-1))))
    return {"mask": union, "slices": packed}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spots", type=int, nargs="+", default=[100, 400, 1500])
    parser.add_argument("--size", default="2304x1296", help="depth resolution WxH")
    parser.add_argument("--slices", type=int, default=16)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--specks", type=float, nargs="+", default=[0.0, 0.01],
                        help="fractions of a near-white wall clipped at random per slice")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.lower().split("x"))
    print(f"# {width}x{height} at depth resolution, {args.slices} slices, window 25 px, "
          f"largest blur 4 px")
    print(f"{'lights':>7} {'specks':>7} {'seconds':>8} {'peak MB':>8} {'cores':>6} "
          f"{'reach %':>8}")
    runs = [(n, 0.0) for n in args.spots] + [(args.spots[0], f) for f in args.specks if f]
    for n, specks in runs:
        clipped = starfield(n, width, height, args.slices, specks=specks)
        peak_rank = np.full((height, width), args.slices // 2, np.uint16)
        # (as depth calls it: each pixel's reach judged in the slice of its peak)
        options = {"slices": args.slices, "x_sorted": np.linspace(0.0, 2.0, args.slices),
                   "focus_rank": peak_rank}
        best = float("inf")
        for _ in range(max(1, args.repeat)):
            t0 = time.perf_counter()
            found = _highlight_reach(clipped, peak_rank, 25, 4.0, **options)
            best = min(best, time.perf_counter() - t0)
        tracemalloc.start()
        _highlight_reach(clipped, peak_rank, 25, 4.0, **options)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        zone, cores = found if found is not None else (np.zeros(1, bool), [])
        print(f"{n:7d} {specks:7.3f} {best:8.2f} {peak / 1e6:8.0f} {len(cores):6d} "
              f"{100 * zone.mean():8.1f}")


if __name__ == "__main__":
    main()
