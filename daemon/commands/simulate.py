"""``focusd simulate SCENE -o DIR``: render a focal sweep of a simulated scene, with ground truth.

Writes the recorded stack to ``DIR/stack/`` (frames + ``stack.json``, readable by every other
command) and the ground truth to ``DIR/truth/``, outside the stack:

* ``depth_dpt.exr``: float32 true depth in dioptres (first opaque surface along each chief ray),
* ``allinfocus.exr``: float32 linear all-in-focus (pinhole) image, and ``allinfocus.png``
  (8-bit sRGB, to look at),
* ``truth.json``: scene, reference slice (the middle of the sweep, as the pipeline's; truth is in its geometry),
  optics, lens positions and seed.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from focusd.daemon.cli import UsageError
from focusd.daemon.output_images import write_picture
from focusd.drivers.sim.render import simulate_stack, sweep_positions
from focusd.drivers.sim.scene import SCENES, SimOptics, make_scene
from focusd.pipeline.errors import FocusdError
from focusd.pipeline.io import to_srgb8, write_bytes_atomic
from focusd.pipeline.stack import write_stack

HELP = "render a simulated focal sweep (thin-lens physics) with its true depth and all-in-focus image"

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "scenes:\n" + "\n".join(f"  {name:<12} {desc}" for name, desc in SCENES.items())
    parser.add_argument("scene", metavar="SCENE", help="scene name (listed below)")
    parser.add_argument("-o", "--output", required=True, type=Path, metavar="DIR",
                        help="output folder; gets DIR/stack/ and DIR/truth/")
    parser.add_argument("--slices", type=int, default=12, metavar="N",
                        help="number of focus positions, evenly spaced in dioptres (default 12)")
    parser.add_argument("--size", default="960x640", metavar="WxH", help="image size in pixels (default 960x640)")
    parser.add_argument("--camera", choices=SimOptics.PRESETS, default="dslr",
                        help="optics preset: dslr (28 mm f/4.5, APS-C) or picam3 (4.74 mm f/1.8) (default dslr)")
    parser.add_argument("--f-number", type=float, metavar="N", help="aperture f-number (default: the preset's)")
    parser.add_argument("--near-dpt", type=float, metavar="D",
                        help="nearest focus in dioptres, 1000/mm (default: the preset's closest focus)")
    parser.add_argument("--far-dpt", type=float, metavar="D",
                        help="farthest focus in dioptres, 0 = infinity (default: the preset's, 0)")
    parser.add_argument("--seed", type=int, default=0, help="seed of texture grain and sensor noise (default 0)")
    parser.add_argument("--bit-depth", type=int, choices=(8, 16), default=8, help="frame bit depth (default 8)")
    parser.add_argument("--samples", type=int, metavar="K",
                        help="lens samples per frame (default: chosen from the largest blur, 8..128)")
    parser.add_argument("--no-noise", action="store_true", help="noiseless sensor (quantisation only)")
    parser.add_argument("--overwrite", action="store_true", help="replace DIR/stack and DIR/truth if they exist")


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size must look like 960x640 (WIDTHxHEIGHT), got {text!r}") from None
    if w < 8 or h < 8 or w > 16384 or h > 16384:
        raise UsageError(f"--size {w}x{h}: width and height must be 8..16384 pixels")
    return w, h


def _optics_from_args(args: argparse.Namespace) -> SimOptics:
    width, height = _parse_size(args.size)
    optics = SimOptics.preset(args.camera, width=width, height=height)
    if args.f_number is not None:
        if not (math.isfinite(args.f_number) and args.f_number > 0):
            raise UsageError(f"--f-number must be > 0, got {args.f_number}")
        optics = SimOptics(optics.focal_length_mm, float(args.f_number), optics.pixel_pitch_mm, width, height,
                           optics.lens_min_dpt, optics.lens_max_dpt, optics.model)
    return optics


def run(args: argparse.Namespace) -> int:
    if args.scene not in SCENES:
        raise UsageError(f"unknown scene {args.scene!r}; choose one of: {', '.join(SCENES)}")
    optics = _optics_from_args(args)
    if args.slices < 1:
        raise UsageError(f"--slices must be >= 1, got {args.slices}")
    try:
        positions = sweep_positions(optics, args.slices, near_dpt=args.near_dpt, far_dpt=args.far_dpt)
    except ValueError as exc:
        raise UsageError(f"--near-dpt / --far-dpt: {exc} (the {args.camera} lens range is "
                         f"{optics.lens_min_dpt:g}..{optics.lens_max_dpt:g} dpt)") from None
    if args.samples is not None and args.samples < 4:
        raise UsageError(f"--samples must be >= 4, got {args.samples}")
    stack_dir, truth_dir = args.output / "stack", args.output / "truth"
    for target in (stack_dir, truth_dir):
        if target.exists() and not args.overwrite:
            raise FocusdError(f"{target}: already exists (pass --overwrite to replace it)")

    scene = make_scene(args.scene, seed=args.seed)
    started = time.monotonic()

    def progress(i: int, p: float, k: int, seconds: float) -> None:
        print(f"focusd simulate: slice {i + 1}/{len(positions)} at {p:.4g} dpt, {k} lens samples, "
              f"{seconds:.2f} s", file=sys.stderr)

    try:
        sim = simulate_stack(scene, optics, positions, bit_depth=args.bit_depth, seed=args.seed,
                             samples=args.samples, noise=not args.no_noise, progress=progress)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    ref = sim.reference_index
    allinfocus, depth = sim.allinfocus, sim.depth_dpt
    samples_used = sim.samples
    write_stack(sim.to_focal_stack(), stack_dir, overwrite=args.overwrite)

    truth_dir.mkdir(parents=True, exist_ok=True)
    meta = {"scene": args.scene, "reference_index": ref, "reference_lens_position_dpt": positions[ref]}
    write_picture(truth_dir / "depth_dpt.exr", depth.astype(np.float32), kind="truth-depth",
                  metadata={**meta, "units": "dpt"}, overwrite=args.overwrite)
    write_picture(truth_dir / "allinfocus.exr", allinfocus.astype(np.float32),
                  kind="truth-allinfocus", metadata={**meta, "encoding": "linear"},
                  overwrite=args.overwrite)
    write_picture(truth_dir / "allinfocus.png", to_srgb8(allinfocus), kind="truth-allinfocus",
                  metadata={**meta, "encoding": "srgb"}, overwrite=args.overwrite)
    truth = {
        "version": 1,
        "scene": args.scene,
        "description": SCENES[args.scene],
        "seed": args.seed,
        "reference_index": ref,
        "reference_lens_position_dpt": positions[ref],
        "lens_positions_dpt": positions,
        "optics": optics.to_json(),
        "camera_preset": args.camera,
        "bit_depth": args.bit_depth,
        "noise": not args.no_noise,
        "samples": samples_used,
        "depth_range_dpt": [float(depth.min()), float(depth.max())],
        "files": {
            "depth_dpt.exr": "true depth, dioptres (1000/mm), float32, reference geometry",
            "allinfocus.exr": "all-in-focus pinhole image, linear float32, reference geometry",
            "allinfocus.png": "the same, 8-bit sRGB",
        },
    }
    write_bytes_atomic(truth_dir / "truth.json", (json.dumps(truth, indent=1) + "\n").encode(), overwrite=True)
    print(
        f"focusd simulate: {args.scene}: {len(positions)} slices {optics.width}x{optics.height} "
        f"({positions[0]:.4g}..{positions[-1]:.4g} dpt, f/{optics.f_number:g}) -> {stack_dir}; "
        f"truth (reference slice {ref} at {positions[ref]:.4g} dpt) -> {truth_dir} "
        f"[{time.monotonic() - started:.1f} s]"
    )
    return 0
