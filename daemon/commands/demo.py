"""``focusd demo``: the whole pipeline on the simulated camera, with figures against ground truth.

1. simulate a focal sweep of a scene (``focusd simulate``: DIR/sim/stack + DIR/sim/truth),
2. read it back as any stack is read, align it and extract depth once (``PreparedStack``),
3. composite all-in-focus with and without halo correction and a reduced depth of field,
4. write the images (PNG to look at, TIFF/EXR to use), a depth map, a contact sheet of the
   slices and a side-by-side figure, and print quality figures against the simulator's truth.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from focusd.daemon.cli import UsageError
from focusd.daemon.commands import simulate as cmd_simulate
from focusd.daemon.output_images import (
    depth_picture,
    preview_srgb8,
    stack_metadata,
    value_scale,
    write_composite,
    write_depth,
    write_picture,
)
from focusd.pipeline import quality
from focusd.pipeline.errors import FocusdError
from focusd.pipeline.io import linear_to_srgb, read_image, to_jsonable
from focusd.pipeline.process import PreparedStack
from focusd.pipeline.stack import FocalStack, read_stack

HELP = "simulate a focal sweep, composite it (all-in-focus, reduced DoF) and report quality vs truth"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", type=Path, default=Path("demo-out"), metavar="DIR",
                        help="output folder (default ./demo-out)")
    parser.add_argument("--scene", default="occluder", help="simulated scene (default occluder; see "
                        "`focusd simulate --help`)")
    parser.add_argument("--slices", type=int, default=24, metavar="N", help="focus positions (default 24)")
    parser.add_argument("--size", default="720x480", metavar="WxH", help="image size (default 720x480)")
    parser.add_argument("--seed", type=int, default=0, help="texture and noise seed (default 0)")
    parser.add_argument("--figure", type=Path, metavar="PNG",
                        help="also write the side-by-side figure (slice | all-in-focus | depth) here")
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier demo in DIR")


def _simulate(args: argparse.Namespace, sim_dir: Path) -> None:
    parser = argparse.ArgumentParser(prog="focusd simulate")
    cmd_simulate.add_arguments(parser)
    argv = [args.scene, "-o", str(sim_dir), "--slices", str(args.slices), "--size", args.size,
            "--seed", str(args.seed)]
    if args.overwrite:
        argv.append("--overwrite")
    cmd_simulate.run(parser.parse_args(argv))


def contact_sheet(stack: FocalStack, *, columns: int = 6, thumb_width: int = 200) -> np.ndarray:
    """All slices as labelled thumbnails, ``(row, col, 3)`` uint8 sRGB."""
    z, h, w, _ = stack.shape
    tw = min(thumb_width, w)
    th = max(1, round(h * tw / w))
    rows = -(-z // columns)
    sheet = np.full((rows * (th + 18), min(z, columns) * tw, 3), 255, np.uint8)
    scale = value_scale(stack.frames.dtype)
    positions = stack.lens_positions_dpt()
    for i in range(z):
        thumb = preview_srgb8(stack.frames[i], stack.color, scale)[..., :3]
        thumb = cv2.resize(np.ascontiguousarray(thumb), (tw, th), interpolation=cv2.INTER_AREA)
        r, c = divmod(i, columns)
        y, x = r * (th + 18), c * tw
        sheet[y:y + th, x:x + tw] = thumb
        label = f"{i}: {positions[i]:.2f} dpt" if positions is not None else str(i)
        cv2.putText(sheet, label, (x + 4, y + th + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return sheet


def _labelled(images: list[tuple[str, np.ndarray]]) -> np.ndarray:
    h = images[0][1].shape[0]
    tiles = []
    for title, img in images:
        tile = np.full((h + 26, img.shape[1], 3), 255, np.uint8)
        tile[26:] = img[..., :3]
        cv2.putText(tile, title, (6, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(tile)
        tiles.append(np.full((h + 26, 6, 3), 255, np.uint8))
    return np.concatenate(tiles[:-1], axis=1)


def run(args: argparse.Namespace) -> int:
    out = args.output
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise FocusdError(f"{out}: already holds files (pass --overwrite to replace the demo)")
    if args.slices < 2:
        raise UsageError("--slices must be >= 2 for a demo")
    out.mkdir(parents=True, exist_ok=True)
    sim_dir = out / "sim"
    t0 = time.monotonic()
    _simulate(args, sim_dir)
    timings = {"simulate": time.monotonic() - t0}
    stack = read_stack(sim_dir / "stack")
    truth_linear, _ = read_image(sim_dir / "truth" / "allinfocus.exr")
    true_depth = read_image(sim_dir / "truth" / "depth_dpt.exr")[0][..., 0]
    focus_dpt = float(np.percentile(true_depth, 95))  # the nearest object
    ref, results = _composites(stack, focus_dpt, timings)
    written, depth_png = _write_results(args, out, stack, ref, results)
    _report(args, stack, ref, results, truth_linear, true_depth, focus_dpt, timings)
    if args.figure is not None:
        _write_figure(args.figure, stack, results, true_depth, depth_png)
        written.append(args.figure)
    print("  wrote " + ", ".join(str(p) for p in written[:3])
          + f" and {len(written) - 3} more in {out}/")
    return 0


def _composites(stack, focus_dpt: float, timings: dict) -> tuple[int, dict]:
    """The demo's three composites of one prepared stack (timed into ``timings``)."""
    t0 = time.monotonic()
    prepared = PreparedStack(stack)
    timings["align+depth"] = time.monotonic() - t0
    results = {}
    for name, kwargs in (
        ("allfocus", {"mode": "allfocus"}),
        ("allfocus_nohalo", {"mode": "allfocus", "halo_correction": False}),
        ("reduced", {"mode": "reduced", "focus_dpt": focus_dpt, "k": 1.0}),
    ):
        t0 = time.monotonic()
        results[name] = prepared.composite(**kwargs)
        timings[name] = time.monotonic() - t0
    return prepared.reference_index, results


def _write_results(args, out, stack, ref: int, results: dict) -> tuple[list, np.ndarray]:
    """Composites (PNG and TIFF), the depth map and its picture, the contact sheet."""
    positions = stack.lens_positions_dpt()
    scale = value_scale(stack.frames.dtype)
    meta_common = stack_metadata(stack, scene=args.scene, reference_slice=ref)
    written = []
    for name, result in results.items():
        meta = {**meta_common, "kind": "reduced" if name == "reduced" else "allfocus",
                "settings": to_jsonable(result.settings)}
        for ext in (".png", ".tif"):
            path = out / f"{name}{ext}"
            write_composite(path, result.image, color=stack.color, scale=scale, metadata=meta,
                            overwrite=True)
            written.append(path)
    depth = results["allfocus"].depth_dpt
    write_depth(out / "depth.exr", depth, units="dpt", metadata=meta_common, overwrite=True)
    lo, hi = float(positions.min()), float(positions.max())
    depth_png = depth_picture(depth, hi, lo)
    write_picture(out / "depth.png", depth_png, kind="depth-colour",
                  metadata={**meta_common, "units": "dpt", "near": hi, "far": lo,
                            "colormap": "turbo, red = near"}, overwrite=True)
    write_picture(out / "contact_sheet.png", contact_sheet(stack), kind="figure",
                  metadata=meta_common, overwrite=True)
    written += [out / "depth.exr", out / "depth.png", out / "contact_sheet.png"]
    return written, depth_png


def _report(args, stack, ref, results, truth_linear, true_depth, focus_dpt, timings) -> None:
    """Quality against the simulator's truth: PSNR overall / edge band / off band, bleeding,
    depth errors."""
    positions, cam = stack.lens_positions_dpt(), stack.camera
    scale = value_scale(stack.frames.dtype)
    truth = np.clip(linear_to_srgb(truth_linear[..., :3]), 0, 1)
    blur_px_per_dpt = (cam.focal_length_mm / (2 * cam.f_number)) * (
        1.0 / (1.0 / cam.focal_length_mm - positions[ref] / 1000.0)) / 1000.0 / cam.pixel_pitch_mm
    band, near, radius = quality.edge_band(true_depth, blur_px_per_dpt=blur_px_per_dpt)
    spacing = float(np.mean(np.diff(np.sort(positions))))
    slice_psnr = [quality.psnr(quality.to_unit(stack.frames[i][..., :3]), truth)
                  for i in range(len(stack))]
    best = int(np.argmax(slice_psnr))
    candidates = [(f"best single slice ({best})", quality.to_unit(stack.frames[best][..., :3]))]
    candidates += [(n, np.clip(r.image[..., :3] / scale, 0, 1)) for n, r in results.items()
                   if n != "reduced"]
    rows = [(title, quality.psnr(img, truth), quality.psnr(img, truth, band),
             quality.psnr(img, truth, ~band), quality.bleeding(img, truth, near, band, radius))
            for title, img in candidates]
    depth = results["allfocus"].depth_dpt
    derr = quality.depth_errors(depth, true_depth, spacing)
    textured = quality.textured_mask(truth_linear)
    derr_textured = quality.depth_errors(depth, true_depth, spacing, textured)
    print()
    print(f"focusd demo: scene {args.scene!r}, {len(stack)} slices {cam.width}x{cam.height}, "
          f"f={cam.focal_length_mm:g} mm f/{cam.f_number:g}, reference slice {ref}")
    print(f"  simulate {timings['simulate']:.1f} s | align+depth {timings['align+depth']:.2f} s | "
          "composite " + ", ".join(f"{k} {v:.2f} s" for k, v in timings.items()
                                   if k in results))
    print(f"  {'all-in-focus vs truth':<32}{'PSNR dB':>9}{'edge band':>11}{'off band':>10}"
          f"{'bleeding':>10}")
    for title, p_all, p_band, p_off, bleed in rows:
        print(f"  {title:<32}{p_all:>9.2f}{p_band:>11.2f}{p_off:>10.2f}{bleed:>10.3f}")
    print(f"  edge band: {int(band.sum())} px ({100 * band.mean():.1f}%), radius up to {radius} px")
    print(f"  depth (slice spacing {spacing:.3f} dpt): textured pixels "
          f"({100 * textured.mean():.0f}%) RMSE {derr_textured['rmse_slices']:.3f} spacings, "
          f"{100 * derr_textured['off_by_more_than_one']:.2f}% off by > 1 slice; all pixels "
          f"RMSE {derr['rmse_slices']:.3f}, {100 * derr['off_by_more_than_one']:.2f}%")
    print(f"  reduced depth of field: focus {focus_dpt:.2f} dpt ({1 / focus_dpt:.2f} m), flip "
          "factor k=1")


def _write_figure(path, stack, results, true_depth, depth_png) -> None:
    """The README figure: the slice focused farthest, the halo-free all-in-focus, the reduced
    depth of field and the depth picture, side by side."""
    positions = stack.lens_positions_dpt()
    scale = value_scale(stack.frames.dtype)
    # The slice focused on the farthest surface: sharp background, blurred foreground.
    far_slice = int(np.argmin(np.abs(positions - float(np.percentile(true_depth, 5)))))
    figure = _labelled([
        (f"slice {far_slice} (focused at {1 / max(positions[far_slice], 1e-9):.1f} m)",
         preview_srgb8(stack.frames[far_slice], stack.color, scale)),
        ("halo-free all-in-focus",
         preview_srgb8(results["allfocus"].image, stack.color, scale)),
        ("reduced depth of field",
         preview_srgb8(results["reduced"].image, stack.color, scale)),
        ("depth (near = warm)", depth_png),
    ])
    path.parent.mkdir(parents=True, exist_ok=True)
    write_picture(path, figure, kind="figure", overwrite=True)
