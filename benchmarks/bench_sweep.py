"""Sweep engine on the simulated camera: capture time at Camera Module 3 modes, lag correction, AF ramp.

Run:  .venv/bin/python benchmarks/bench_sweep.py [--quick]

Table 1 - 32 slices over 0..10 dpt at the Camera Module 3's modes (4608x2592 ~14 fps, 2304x1296 ~56 fps,
1536x864 ~120 fps). "sweep s" is SIMULATED capture time (frame clock x frames read: control delay 2 frames,
lens lag 1 frame, slew limit), i.e. what the real camera would take with the same control loop. Two lens
speed models: 1.5 dpt/frame at every frame rate, and a VCM with a fixed physical speed of 45 dpt/s
(1.5 dpt/frame at 30 fps). "engine s" / "MP-slices/s" / "peak MiB" are this machine's wall time, throughput
and peak traced memory for the engine itself (full-size frames copied into the preallocated stack; the
pixels are a constant test card so rendering cost is excluded).

"pos err" is the largest |recorded - true| lens position (dpt) of a kept slice. "ramp" keeps frames while
the lens moves continuously (recorded at its lag-corrected, true position).

Table 2 - position error |recorded - true glass position| per kept slice, with and without lag correction.

Table 3 - keeping the autofocus ramp (thin-lens renderer, "layers" scene): slices from the scan, slices
filled, coverage of the scene's depth range.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np

from focusd.daemon.sweep import SweepOptions, plan_sweep, run_autofocus_ramp, run_sweep
from focusd.drivers.sim.camera import SimCamera, SimTiming

MODES = [("4608x2592", 14.0), ("2304x1296", 56.0), ("1536x864", 120.0)]
LAYERS_DPT = (1000 / 3500, 1000 / 1600, 1.0, 1000 / 600)


def constant_card(width: int, height: int):
    card = np.zeros((height, width, 3), np.uint8)
    card[::8] = 255  # some structure; content is irrelevant to timing
    return lambda p: card


def sweep_row(size: str, fps: float, slew: float, label: str, slices: int,
              mode: str = "settle") -> str:
    w, h = (int(v) for v in size.split("x"))
    cam = SimCamera(render=constant_card(w, h), size=(w, h), timing=SimTiming(frame_rate_fps=fps, lens_slew_dpt_per_frame=slew, control_delay_frames=2, lens_lag_frames=1)).open()
    plan = plan_sweep(cam.focus_range, slices=slices, frame_shape=cam.frame_shape)
    tracemalloc.start()
    t0 = time.perf_counter()
    stack = run_sweep(cam, plan, options=SweepOptions(mode=mode))
    wall = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    frames = stack.extra["sweep"]["frames_read"]
    # Start of the first frame to end of the last: frames read x frame period.
    sim_s = frames * cam.frame_period_ns / 1e9
    mp_slices = slices * w * h / 1e6
    truth = np.array([cam.history[i.extra["frame_index"]].glass_dpt for i in stack.info])
    err = float(np.abs(stack.lens_positions_dpt() - truth).max())
    return (f"| {size:>9} | {fps:5.0f} | {label:<13} | {mode:<6} | {frames:6d} | {frames / slices:5.2f} | "
            f"{sim_s:7.2f} | {wall:8.3f} | {mp_slices / wall:11.0f} | {peak / 2**20:8.0f} | {err:7.3f} |")


def lag_rows(slices: int) -> list[str]:
    rows = []
    for correction in (True, False):
        for lag in (1, 2):
            cam = SimCamera(render=constant_card(64, 36), size=(64, 36), timing=SimTiming(lens_slew_dpt_per_frame=1.5, control_delay_frames=2, lens_lag_frames=lag, lag_correction=correction)).open()
            stack = run_sweep(cam, plan_sweep(cam.focus_range, slices=slices))
            truth = np.array([cam.history[i.extra["frame_index"]].glass_dpt for i in stack.info])
            err = np.abs(stack.lens_positions_dpt() - truth)
            rows.append(f"| {'on' if correction else 'off':>10} | {lag:9d} | {err.mean():10.3f} | "
                        f"{err.max():9.3f} | {stack.extra['sweep']['frames_read']:6d} |")
    return rows


def af_rows(size: tuple[int, int], spacings: list[float]) -> list[str]:
    rows = []
    lo, hi = min(LAYERS_DPT), max(LAYERS_DPT)
    for spacing in spacings:
        cam = SimCamera("layers", size=size, timing=SimTiming(lens_slew_dpt_per_frame=1.5)).open()
        t0 = time.perf_counter()
        stack = run_autofocus_ramp(cam, spacing_dpt=spacing, near_dpt=4.0, far_dpt=0.0)
        wall = time.perf_counter() - t0
        af = stack.extra["sweep"]["autofocus"]
        p = stack.lens_positions_dpt()
        inside = p[(p >= lo - spacing) & (p <= hi + spacing)]
        gaps = np.diff(inside)
        rows.append(
            f"| {spacing:7.2f} | {af['scan_frames']:10d} | {af['kept_from_scan']:9d} | "
            f"{af['filled']:6d} | {len(p):6d} | {len(inside):12d} | {gaps.max():11.3f} | "
            f"{gaps.std():10.3f} | {wall:6.1f} |"
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smallest mode only, fewer rows")
    args = parser.parse_args()
    slices = 32
    modes = MODES[-1:] if args.quick else MODES
    print(f"## 1. {slices}-slice sweep over 0..10 dpt (control delay 2 frames, lens lag 1 frame)\n")
    print("|      mode |   fps | lens model    | sweep  | frames | fr/sl | sweep s | engine s | MP-slices/s | peak MiB | pos err |")
    print("|-----------|-------|---------------|--------|--------|-------|---------|----------|-------------|----------|---------|")
    for size, fps in modes:
        for sweep_mode in ("settle", "ramp"):
            print(sweep_row(size, fps, 1.5, "1.5 dpt/frame", slices, sweep_mode))
            print(sweep_row(size, fps, 45.0 / fps, f"45 dpt/s={45 / fps:.2f}", slices, sweep_mode))
    print("\n## 2. Recorded lens position error vs. the glass position during the exposure\n")
    print("| correction | lag (fr.) | mean dpt   | max dpt   | frames |")
    print("|------------|-----------|------------|-----------|--------|")
    print("\n".join(lag_rows(slices)))
    print("\n## 3. Keeping the autofocus ramp (layers scene, depths 0.29..1.67 dpt; range 0..4 dpt)\n")
    print("| spacing | scan frames | from scan | filled | slices | in scene+-sp | max gap dpt | gap std dpt | wall s |")
    print("|---------|-------------|-----------|--------|--------|--------------|-------------|-------------|--------|")
    size = (160, 90) if args.quick else (320, 180)
    print("\n".join(af_rows(size, [0.5] if args.quick else [0.5, 0.25])))


if __name__ == "__main__":
    main()
