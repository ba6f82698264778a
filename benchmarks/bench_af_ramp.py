"""Keeping the autofocus ramp: how good is the free focal stack an AF cycle leaves behind?

On the simulated Camera Module 3 (its libcamera-style contrast AF: a coarse pass, then a fine pass
around the peak), compare

* a planned sweep of N slices evenly spaced in dioptres over the lens range, and
* the AF scan's own frames (near-duplicates dropped), with and without the short planned sweep
  that fills gaps wider than the spacing the optics require,

by slice count, how evenly they cover the scene's depth range, frames spent, and the all-in-focus
PSNR against the simulator's pinhole truth (in each stack's reference geometry).

Run::

    .venv/bin/python benchmarks/bench_af_ramp.py                 # macro scene, 960x540
    .venv/bin/python benchmarks/bench_af_ramp.py --scene layers --size 480x270
"""

from __future__ import annotations

import argparse

import numpy as np

from focusd.daemon.sweep import plan_sweep, run_autofocus_ramp, run_sweep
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
    truth = np.clip(linear_to_srgb(render_pinhole(scene, optics, float(positions.max()))[0]), 0, 1)
    image = np.clip(result.image[..., :3] / 255.0, 0, 1)
    lo, hi = scene.depth_range_dpt()
    inside, gap = coverage(positions, lo, hi)
    return {"name": name, "slices": len(stack), "inside": inside, "gap": gap,
            "psnr": quality.psnr(image, truth), "frames": stack.extra.get("sweep", {}).get("frames_read")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="macro", help="simulated scene (default macro: 12-30 cm)")
    parser.add_argument("--size", default="960x540")
    parser.add_argument("--slices", type=int, default=32, help="planned sweep slices (default 32)")
    parser.add_argument("--spacing-dpt", type=float, nargs="+", default=[0.5, 0.25],
                        help="gap-fill spacings to try (default 0.5 0.25)")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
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
