"""Command-line arguments shared by every verb that takes a STACK."""

from __future__ import annotations

import argparse

from focusd.pipeline.errors import StackError
from focusd.pipeline.stack import FocalStack, read_stack


def add_stack_arguments(parser: argparse.ArgumentParser, *, many: bool = False) -> None:
    """STACK (a recorded stack, a folder of images, or image files) and the optics flags."""
    parser.add_argument(
        "stack",
        metavar="STACK",
        nargs="+",
        help="a recorded stack folder (with stack.json), a plain folder of images, or image files"
        + (" (several stacks: one folder each)" if many else " in slice order"),
    )
    optics = parser.add_argument_group("optics (for stacks that do not record them)")
    optics.add_argument("--focal-length-mm", type=float, metavar="F", help="lens focal length in mm")
    optics.add_argument(
        "--f-number-stack", type=float, metavar="N", help="f-number the stack was taken at"
    )
    optics.add_argument("--pixel-pitch-mm", type=float, metavar="P", help="pixel pitch in mm")
    optics.add_argument(
        "--lens-positions-dpt",
        metavar="D1,D2,...",
        help="focus position of each frame in dioptres (1/m), in frame order; 0 = infinity",
    )
    optics.add_argument(
        "--glob", metavar="PATTERN", help="which files of a plain folder are the slices (e.g. 'IMG_*.jpg')"
    )


def parse_lens_positions(text: str | None) -> list[float] | None:
    """``--lens-positions-dpt D1,D2,...`` as a list of dioptres (None when not given)."""
    if text is None:
        return None
    try:
        return [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise StackError(
            f"--lens-positions-dpt must be comma-separated numbers, got {text!r}"
        ) from None


def load_stack_from_args(args: argparse.Namespace, paths: list[str] | None = None, *,
                         progress=None) -> FocalStack:
    """The stack the arguments name; ``progress(done, total)`` as frames are decoded."""
    paths = paths if paths is not None else args.stack
    source = paths[0] if len(paths) == 1 else paths
    return read_stack(
        source,
        focal_length_mm=args.focal_length_mm,
        f_number=args.f_number_stack,
        pixel_pitch_mm=args.pixel_pitch_mm,
        lens_positions_dpt=parse_lens_positions(args.lens_positions_dpt),
        glob=args.glob,
        progress=progress,
    )
