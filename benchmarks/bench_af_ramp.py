"""Keeping the autofocus ramp: how good is the free focal stack an AF cycle leaves behind?

On the simulated Camera Module 3 (its libcamera-style contrast AF: a coarse pass, then a fine pass
around the peak), compare

* a planned sweep of N slices evenly spaced in dioptres over the lens range, and
* the AF scan's own frames (near-duplicates dropped), with and without the short planned sweep
  that fills gaps wider than the spacing the optics require,

by slice count, how evenly they cover the scene's depth range, frames spent, and the all-in-focus
PSNR against the simulator's pinhole truth (in each stack's reference geometry).

``--libcamera`` runs the same comparison through the picamera2 driver on the emulated libcamera
(``focusd.drivers.sim.libcamera_emu``: picamera2's request flow and a port of rpi's ``af.cpp`` with
the imx708 tuning) for both of its autofocus behaviours: a phase-detect jump (PDAF data on the
subject) and the contrast scan it falls back to without phase data. Frames are counted on the
sensor (dropped ones included) and timed at the sensor mode's frame rate.

Run::

    .venv/bin/python benchmarks/bench_af_ramp.py                 # macro scene, 960x540
    .venv/bin/python benchmarks/bench_af_ramp.py --scene layers --size 480x270
    .venv/bin/python benchmarks/bench_af_ramp.py --libcamera --scene layers --size 480x270
"""

from __future__ import annotations

import argparse

import numpy as np

from focusd.daemon.sweep import SweepOptions, plan_sweep, run_autofocus_ramp, run_sweep
from focusd.drivers.sim.camera import SimCamera
from focusd.drivers.sim.render import render_pinhole
from focusd.drivers.sim.scene import SimOptics, make_scene
from focusd.pipeline import quality
from focusd.pipeline.io import linear_to_srgb
from focusd.pipeline.process import composite_stack


def coverage(positions: np.ndarray, lo: float, hi: float) -> tuple[int, float]:
    """Slices inside the scene's depth range and the widest gap (dpt) there, ends included."""
    inside = np.sort(positions[(positions >= lo) & (positions <= hi)])
    edges = np.concatenate([[lo], inside, [hi]])
    return int(inside.size), float(np.max(np.diff(edges)))


def evaluate(name: str, stack, scene, optics) -> dict:
    positions = stack.lens_positions_dpt()
    result = composite_stack(stack)
    # The composite is in its reference slice's geometry (focus breathing): so is the truth.
    reference = float(positions[result.reference_index])
    truth = np.clip(linear_to_srgb(render_pinhole(scene, optics, reference)[0]), 0, 1)
    image = np.clip(result.image[..., :3] / 255.0, 0, 1)
    lo, hi = scene.depth_range_dpt()
    inside, gap = coverage(positions, lo, hi)
    return {"name": name, "slices": len(stack), "inside": inside, "gap": gap,
            "psnr": quality.psnr(image, truth), "frames": stack.extra.get("sweep", {}).get("frames_read")}


def libcamera_rows(scene_name: str, width: int, height: int, slices: int, spacings) -> list[dict]:
    """Planned sweeps and AF ramps through Picamera2Camera on the emulated libcamera."""
    from focusd.drivers.picamera2 import Picamera2Camera
    from focusd.drivers.sim.libcamera_emu import EmulatedPicamera2

    scene = make_scene(scene_name)
    optics = SimOptics.preset("picam3", width=width, height=height)
    lo, hi = scene.depth_range_dpt()
    subject = 0.5 * (lo + hi)  # the AF window's subject: the middle of the scene's depth
    rows = []

    def run(name, pdaf_confidence, capture):
        made = []

        def factory(num):
            made.append(EmulatedPicamera2(num, scene=scene_name, pdaf_subject_dpt=subject,
                                          pdaf_confidence=pdaf_confidence))
            return made[-1]

        with Picamera2Camera(size=(width, height), lens_lag_frames=1,
                             picamera2_factory=factory) as cam:
            emu = made[0]
            start = len(emu.frame_log)
            stack = capture(cam)
            log = emu.frame_log[start:]
        row = evaluate(name, stack, scene, optics)
        row["frames"] = len(log)
        row["sensor_s"] = sum(e["metadata"]["FrameDuration"] for e in log) * 1e-6
        af = stack.extra.get("sweep", {}).get("autofocus")
        if af:
            row["name"] += f" ({af['scan_frames']} AF frames: {af['kept_from_scan']} kept, " \
                           f"{af['filled']} fill)"
        rows.append(row)

    for behaviour, confidence in (("PDAF", 200.0), ("CDAF", 0.0)):
        for mode in ("settle", "ramp"):
            def planned(cam, mode=mode):
                plan = plan_sweep(cam.focus_range, near_dpt=10.0, far_dpt=0.0, slices=slices,
                                  frame_shape=cam.frame_shape)
                return run_sweep(cam, plan, options=SweepOptions(mode=mode))
            run(f"{behaviour}: planned {slices}, {mode}", confidence, planned)
        for spacing in spacings:
            run(f"{behaviour}: AF ramp, fill > {spacing:g}", confidence,
                lambda cam, spacing=spacing: run_autofocus_ramp(cam, spacing_dpt=spacing,
                                                                near_dpt=10.0, far_dpt=0.0))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="macro", help="simulated scene (default macro: 12-30 cm)")
    parser.add_argument("--size", default="960x540")
    parser.add_argument("--slices", type=int, default=32, help="planned sweep slices (default 32)")
    parser.add_argument("--spacing-dpt", type=float, nargs="+", default=[0.5, 0.25],
                        help="gap-fill spacings to try (default 0.5 0.25)")
    parser.add_argument("--libcamera", action="store_true",
                        help="through the picamera2 driver on the emulated libcamera (PDAF, CDAF)")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    if args.libcamera:
        rows = libcamera_rows(args.scene, width, height, min(args.slices, 21), args.spacing_dpt)
        lo, hi = make_scene(args.scene).depth_range_dpt()
        print(f"scene {args.scene} ({lo:.2f}..{hi:.2f} dpt), emulated Camera Module 3 {width}x{height}"
              ", lens swept 0..10 dpt; frames = sensor frames from the first request to the last "
              "slice (lock included)")
        print(f"{'stack':<58}{'slices':>7}{'max gap':>8}{'frames':>8}{'sensor s':>9}{'AIF dB':>8}")
        for r in rows:
            print(f"{r['name']:<58}{r['slices']:>7}{r['gap']:>8.3f}{r['frames']:>8}"
                  f"{r['sensor_s']:>9.3f}{r['psnr']:>8.2f}")
        return
    scene = make_scene(args.scene)
    optics = SimOptics.preset("picam3", width=width, height=height)

    def camera():
        return SimCamera(args.scene, size=(width, height), optics="picam3")

    rows = []
    with camera() as cam:
        plan = plan_sweep(cam.focus_range, slices=args.slices, frame_shape=cam.frame_shape)
        rows.append(evaluate(f"planned {args.slices}", run_sweep(cam, plan), scene, optics))
    for spacing in args.spacing_dpt:
        with camera() as cam:
            ramp = run_autofocus_ramp(cam, spacing_dpt=spacing)
        row = evaluate(f"AF ramp, fill > {spacing:g} dpt", ramp, scene, optics)
        af = ramp.extra.get("sweep", {}).get("autofocus", {})
        row["name"] += f" ({af.get('kept_from_scan', '?')} scan + {af.get('filled', '?')} fill)"
        rows.append(row)

    lo, hi = scene.depth_range_dpt()
    print(f"scene {args.scene} ({lo:.2f}..{hi:.2f} dpt), picam3 {width}x{height}, lens 0..10 dpt")
    print(f"{'stack':<44}{'slices':>7}{'in scene':>9}{'max gap dpt':>12}{'frames':>8}{'AIF PSNR dB':>13}")
    for r in rows:
        frames = "-" if r["frames"] is None else str(r["frames"])
        print(f"{r['name']:<44}{r['slices']:>7}{r['inside']:>9}{r['gap']:>12.3f}{frames:>8}{r['psnr']:>13.2f}")


if __name__ == "__main__":
    main()
