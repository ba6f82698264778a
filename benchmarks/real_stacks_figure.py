"""Composite real focal stacks (plain folders, no optics) and write README figures.

For each stack: one slice, the halo-free all-in-focus composite, a reduced depth of field
(flip factor k = 1, focused by ``--focus-at`` at the marked point: no lens positions needed) and
the depth map (the sharpest slice per pixel, in slice-index units), side by side, plus a table
of timings and the alignment model chosen.

Run from the repository root::

    .venv/bin/python benchmarks/real_stacks_figure.py                  # -> docs/img/real_*.jpg
    .venv/bin/python benchmarks/real_stacks_figure.py --stacks room-ricci-6 bug-multifocus-13

The stacks are read from ``../shared/data/stacks`` (not part of this repository).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from focusd.daemon.output_images import depth_picture, encode_for, value_scale
from focusd.pipeline.io import write_image
from focusd.pipeline.process import PreparedStack
from focusd.pipeline.stack import read_stack

REPO = Path(__file__).resolve().parents[1]
STACKS = REPO.parent / "shared" / "data" / "stacks"
# MIT-licensed stacks only: their composites may live in this repository with attribution.
DEFAULT = ("pcb-aimonen-7", "mineral-zstackr-28", "lytro-illum-2067-lf-12")
#: Where the reduced depth of field is focused, as fractions of the width and height.
FOCUS_AT = {"pcb-aimonen-7": (0.2, 0.55), "mineral-zstackr-28": (0.5, 0.5),
            "lytro-illum-2067-lf-12": (0.5, 0.5)}


def _label(img: np.ndarray, text: str) -> np.ndarray:
    tile = np.full((img.shape[0] + 28, img.shape[1], 3), 255, np.uint8)
    tile[28:] = img[..., :3]
    cv2.putText(tile, text, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return tile


def figure(name: str, out_dir: Path, width: int) -> dict:
    stack = read_stack(STACKS / name)
    t0 = time.perf_counter()
    prepared = PreparedStack(stack)
    result = prepared.composite(mode="allfocus")
    seconds = time.perf_counter() - t0
    h, w = stack.frames.shape[1:3]
    fx, fy = FOCUS_AT.get(name, (0.5, 0.5))
    at = (round(fx * (w - 1)), round(fy * (h - 1)))
    focus_index = prepared.index_at(*at)
    reduced = prepared.composite(mode="reduced", focus_index=focus_index, k=1.0)
    scale = value_scale(stack.frames.dtype)
    depth = result.depth_map
    # Slice-index units: without lens positions nothing says which end is near (magnification
    # does not either: internal-focus lenses breathe both ways), so show the index as it is.
    depth_rgb = depth_picture(depth, float(len(stack) - 1), 0.0)
    ref = result.reference_index
    tiles = [
        (f"slice {ref} of {len(stack)}", encode_for("png", stack.frames[ref], stack.color, scale)),
        ("focusd halo-free all-in-focus", encode_for("png", result.image, stack.color, scale)),
        (f"reduced DoF, k = 1, focus at + (slice {focus_index:.1f})",
         encode_for("png", reduced.image, stack.color, scale)),
        (f"sharpest slice (blue 0 .. red {len(stack) - 1})", depth_rgb),
    ]
    tw = width // len(tiles)
    th = round(h * tw / w)
    shrunk = [np.ascontiguousarray(cv2.resize(np.ascontiguousarray(img[..., :3]), (tw, th),
                                              interpolation=cv2.INTER_AREA)) for _, img in tiles]
    mark = (round(at[0] * tw / w), round(at[1] * th / h))
    cv2.drawMarker(shrunk[2], mark, (255, 0, 0), cv2.MARKER_CROSS, 16, 2, cv2.LINE_AA)
    row = np.concatenate([_label(img, t) for (t, _), img in zip(tiles, shrunk, strict=True)],
                         axis=1)
    path = out_dir / f"real_{name}.jpg"
    write_image(path, row, overwrite=True, quality=90)
    model = result.alignment.model if result.alignment is not None else "none"
    return {"stack": name, "size": f"{w}x{h}x{len(stack)}", "seconds": seconds, "alignment": model,
            "blur_per_step_px": result.settings.get("blur_per_step_px"), "file": path}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stacks", nargs="+", default=list(DEFAULT))
    parser.add_argument("-o", "--out", type=Path, default=REPO / "docs" / "img")
    parser.add_argument("--width", type=int, default=1600, help="figure width in pixels")
    args = parser.parse_args()
    if not STACKS.is_dir():
        raise SystemExit(f"no shared stacks at {STACKS}")
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"{'stack':<26}{'size':>16}{'seconds':>9}  {'alignment':<18}{'blur/step px':>12}")
    for name in args.stacks:
        r = figure(name, args.out, args.width)
        bps = r["blur_per_step_px"]
        print(f"{r['stack']:<26}{r['size']:>16}{r['seconds']:>9.2f}  {r['alignment']:<18}"
              f"{(f'{bps:.2f}' if bps else '-'):>12}")


if __name__ == "__main__":
    main()
