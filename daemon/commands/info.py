"""``focusd info STACK``: what a stack holds and which optics it lacks."""

from __future__ import annotations

import argparse
import json
import math

from focusd.daemon.cli import PARAMETER_FLAGS
from focusd.daemon.commands.stack_args import add_stack_arguments, load_stack_from_args
from focusd.pipeline.stack import describe_stack

HELP = "print a summary of a focal stack: frames, size, dtype, lens range, optics present or missing"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_stack_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def _fmt_m(value: float) -> str:
    return "infinity" if math.isinf(value) else f"{value:.3g} m"


def run(args: argparse.Namespace) -> int:
    stack = load_stack_from_args(args)
    s = describe_stack(stack)
    if args.json:
        print(json.dumps(s, indent=1, default=str))
        return 0
    lines = [
        f"stack       {s['source']}{'  (PARTIAL: the sweep stopped early)' if s['partial'] else ''}",
        f"frames      {s['frames']}",
        f"size        {s['width']}x{s['height']}, {s['channels']} channel(s), {s['dtype']}, {s['color']}"
        f" ({s['megabytes']} MB in RAM)",
    ]
    if "lens_range_dpt" in s:
        lo, hi = s["lens_range_dpt"]
        near, far = s["focus_range_m"]
        lines.append(f"lens range  {lo:.4g} .. {hi:.4g} dpt (focus {_fmt_m(near)} .. {_fmt_m(far)}), {s['order']}")
        if "spacing_dpt" in s:
            sp = s["spacing_dpt"]
            kind = "even" if sp["even"] else "uneven"
            lines.append(f"spacing     {sp['mean']:.4g} dpt mean ({kind}: {sp['min']:.4g} .. {sp['max']:.4g})")
    else:
        lines.append("lens range  unknown (no lens positions)")
    if "f_numbers" in s:
        lines.append("f-numbers   " + ", ".join(f"f/{v:g}" for v in s["f_numbers"]))
    optics = []
    for key, unit in (("focal_length_mm", "mm focal length"), ("pixel_pitch_mm", "mm pixel pitch")):
        if s[key] is not None:
            optics.append(f"{s[key]:g} {unit}")
    if s["camera_model"]:
        optics.insert(0, str(s["camera_model"]))
    lines.append("optics      " + (", ".join(optics) if optics else "none recorded"))
    if s["optics_missing"]:
        flags = ", ".join(PARAMETER_FLAGS[m] for m in s["optics_missing"])
        lines.append(f"missing     {', '.join(s['optics_missing'])} (supply with {flags})")
    for note in s["notes"]:
        lines.append(f"note        {note}")
    print("\n".join(lines))
    return 0
