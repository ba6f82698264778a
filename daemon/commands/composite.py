"""``focusd composite STACK -o OUT``: a halo-free all-in-focus or reduced depth-of-field image.

STACK is a recorded stack or a plain folder of images (optics flags fill in what it lacks).
OUT's extension picks the format: ``.exr`` float32 linear, ``.tif`` 16-bit sRGB, ``.png`` and
``.jpg`` 8-bit sRGB. The optics, lens positions, alignment model, halo settings, reference slice
and pipeline version go into the file's metadata. Nothing that exists is overwritten without
``--overwrite``; every output path is checked before any processing starts.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from focusd.daemon.cli import UsageError
from focusd.daemon.commands.progress import Progress
from focusd.daemon.commands.stack_args import add_stack_arguments, load_stack_from_args
from focusd.pipeline.errors import FocusdError
from focusd.pipeline.halo import HALO_FACTOR
from focusd.pipeline.io import to_jsonable

HELP = (
    "composite a focal stack: halo-free all-in-focus or reduced depth of field, optional depth map"
)

_IMAGE_FORMATS = {
    ".exr": "exr",
    ".tif": "tiff",
    ".tiff": "tiff",
    ".png": "png",
    ".jpg": "jpeg",
    ".jpeg": "jpeg",
}
_DEPTH_FORMATS = (".exr", ".tif", ".tiff")
_ALIGN_MODES = (
    "auto",
    "none",
    "optics",
    "translation",
    "scale+translation",
    "similarity",
    "affine",
    "calibration",
)

DEBUG_FILES = (
    "focus_measure.png",
    "depth.png",
    "confidence.png",
    "sensor_preliminary.png",
    "sensor_final.png",
    "halo_correction.png",
    "defocus_requested.png",
    "defocus_achieved.png",
)
#: Extra --debug-dir files in freeform mode: the markup map D and the requested C* (pixels).
FREEFORM_DEBUG_FILES = ("markup.png", "defocus_freeform.exr")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The verb's flags. Long because it is one declaration per flag, in the order ``--help``
    shows them; split up, the help would be read from several places."""
    add_stack_arguments(parser)
    parser.add_argument(
        "-o", "--output", required=True, metavar="OUT", help="output image (.exr, .tif, .png, .jpg)"
    )
    parser.add_argument(
        "--depth-out",
        metavar="DEPTH",
        help="also write the depth map, float32 dioptres (.exr or .tif)",
    )
    parser.add_argument(
        "--mode",
        choices=("allfocus", "reduced", "freeform"),
        default="allfocus",
        help="depth of field to make (default allfocus); freeform takes --defocus-map or --markup",
    )
    focus = parser.add_mutually_exclusive_group()
    focus.add_argument(
        "--focus-dpt",
        type=float,
        metavar="D",
        help="reduced mode: focus distance in dioptres (1/m)",
    )
    focus.add_argument(
        "--focus-m",
        type=float,
        metavar="Z",
        help="reduced mode: focus distance in metres (inf allowed)",
    )
    focus.add_argument(
        "--focus-slice",
        type=float,
        metavar="I",
        help="reduced mode: focus where slice I is sharp (0 = first frame; fractions between "
        "neighbours); needs no lens positions, so it refocuses a plain folder (with --k)",
    )
    focus.add_argument(
        "--focus-at",
        metavar="X,Y",
        help="reduced mode: focus on the object at output pixel (X, Y), at the depth the stack "
        "measures there; needs no lens positions",
    )
    aperture = parser.add_mutually_exclusive_group()
    aperture.add_argument(
        "--f-number",
        type=float,
        metavar="N",
        help="reduced mode: f-number of the virtual camera (Eq. 2)",
    )
    aperture.add_argument(
        "--k",
        type=float,
        metavar="K",
        help="reduced mode: depth-flip factor instead (k=1 is about two stops wider)",
    )
    freeform_input = parser.add_mutually_exclusive_group()
    freeform_input.add_argument(
        "--defocus-map",
        metavar="FILE",
        help="freeform mode: requested blur radius C* in pixels, signed (Eq. 1), float32 .exr/.tif "
        "in the output's geometry",
    )
    freeform_input.add_argument(
        "--markup",
        metavar="FILE",
        help='freeform mode: a JSON file holding a list of strokes [{"kind": "pilot"|"focus"|'
        '"defocus", "points": [[x, y], ...], "radius_px": r, "strength": 0..1}] in output pixels',
    )
    parser.add_argument(
        "--beyond",
        choices=("clamp", "synthetic"),
        default="clamp",
        help="where the request needs more blur than any slice holds: clamp to the most "
        "defocused slice (default) or add depth-aware synthetic disc blur (section 6)",
    )
    parser.add_argument(
        "--halo",
        choices=("on", "off"),
        help="halo correction (default: on, off for --preset preview)",
    )
    parser.add_argument(
        "--halo-order",
        choices=("foreground", "background"),
        default="foreground",
        help="which side of a depth edge stays sharp",
    )
    parser.add_argument(
        "--halo-factor",
        type=float,
        default=HALO_FACTOR,
        metavar="X",
        help=f"assumed halo width relative to thin-lens theory (default {HALO_FACTOR:g}; the "
        "paper used 2 for its real lenses)",
    )
    parser.add_argument(
        "--halo-min-confidence",
        type=float,
        default=None,
        metavar="C",
        help="only depth pixels at least this confident (0..1) constrain their neighbours "
        "(default 0, all; 0.1 for freeform)",
    )
    parser.add_argument(
        "--align",
        nargs="+",
        default=["auto"],
        metavar="MODE",
        help="alignment: auto, none (frames as they are), optics (thin-lens breathing only), a model "
        "(translation, scale+translation, similarity, affine) or 'calibration FILE'",
    )
    parser.add_argument(
        "--preset",
        choices=("preview", "balanced", "best"),
        default="balanced",
        help="speed/quality trade-off",
    )
    parser.add_argument(
        "--nearest",
        action="store_true",
        help="take each pixel from one slice (no blending between slices)",
    )
    parser.add_argument(
        "--sweep",
        choices=("near-to-far", "far-to-near"),
        help="for a stack without lens positions (a plain folder): the first frame is focused "
        "nearest (near-to-far) or farthest (default: read from focus breathing when that is "
        "clear, else near-to-far)",
    )
    parser.add_argument(
        "--debug-dir", metavar="DIR", help="write every stage's intermediate as PNG here"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress display (it shows only on a terminal anyway)")


def _parse_align(values: list[str]) -> tuple[str, str | None]:
    mode = values[0]
    if mode not in _ALIGN_MODES:
        raise UsageError(f"--align {mode!r}: choose one of {', '.join(_ALIGN_MODES)}")
    if mode == "calibration":
        if len(values) != 2:
            raise UsageError("--align calibration needs exactly one FILE (a scale calibration)")
        if not Path(values[1]).is_file():
            raise UsageError(f"--align calibration {values[1]}: no such file")
        return mode, values[1]
    if len(values) != 1:
        raise UsageError(f"--align {mode} takes no further argument (got {' '.join(values[1:])})")
    return mode, None


def _check_outputs(args) -> tuple[Path, str, Path | None, Path | None]:
    out = Path(args.output)
    fmt = _IMAGE_FORMATS.get(out.suffix.lower())
    if fmt is None:
        raise UsageError(
            f"-o {out}: unknown image format; use one of {', '.join(sorted(_IMAGE_FORMATS))}"
        )
    depth = Path(args.depth_out) if args.depth_out else None
    if depth is not None and depth.suffix.lower() not in _DEPTH_FORMATS:
        raise UsageError(f"--depth-out {depth}: depth is float32; use .exr or .tif")
    debug = Path(args.debug_dir) if args.debug_dir else None
    if debug is not None and debug.exists() and not debug.is_dir():
        raise UsageError(f"--debug-dir {debug}: exists and is not a folder; name a folder (it is "
                         "created if missing)")
    debug_files = DEBUG_FILES + (FREEFORM_DEBUG_FILES if args.mode == "freeform" else ())
    targets = (
        [out] + ([depth] if depth else []) + ([debug / n for n in debug_files] if debug else [])
    )
    if len({t.resolve() for t in targets}) != len(targets):
        raise UsageError("the output, --depth-out and --debug-dir files must be different paths")
    if not args.overwrite:
        for t in targets:
            if t.exists():
                raise FocusdError(f"{t} exists; pass --overwrite to replace it")
    for t in targets:
        if not t.parent.is_dir() and t.parent != debug:
            raise FocusdError(f"{t.parent}: no such directory for {t.name}")
    return out, fmt, depth, debug


def _refuse_inputs_as_outputs(args, stack, targets) -> None:
    """An output may not replace one of the files the stack was read from (``--overwrite``
    would destroy a slice or stack.json)."""
    inputs = set()
    for given in args.stack:
        path = Path(given)
        if path.is_dir():
            inputs.add((path / "stack.json").resolve())
            inputs.update((path / f.file).resolve() for f in stack.info if f.file)
        else:
            inputs.add(path.resolve())
    for target in targets:
        if target is not None and target.resolve() in inputs:
            raise UsageError(f"{target} is one of the stack's own input files; write the output "
                             "elsewhere (--overwrite never replaces an input)")


REDUCED_ONLY = (
    "--focus-dpt/--focus-m/--focus-slice/--focus-at/--f-number/--k apply to --mode reduced only"
)


def _request(args) -> dict:
    """The composite request from the flags; a reduced mode's ``--focus-at`` stays a pixel
    (``focus_at``) until the stack's depth is known."""
    freeform_input = args.defocus_map or args.markup
    if args.mode != "freeform" and freeform_input:
        raise UsageError("--defocus-map/--markup apply to --mode freeform only")
    reduced_flags = (args.focus_dpt, args.focus_m, args.focus_slice, args.focus_at, args.f_number,
                     args.k)
    if args.mode == "freeform":
        if any(v is not None for v in reduced_flags):
            raise UsageError(REDUCED_ONLY)
        if not freeform_input:
            raise UsageError("--mode freeform needs --defocus-map FILE or --markup STROKES.json")
        flag = "--defocus-map" if args.defocus_map else "--markup"
        if not Path(freeform_input).is_file():
            raise UsageError(f"{flag} {freeform_input}: no such file")
        return {"mode": "freeform"}
    if args.mode == "allfocus":
        if any(v is not None for v in reduced_flags):
            raise UsageError(REDUCED_ONLY)
        return {"mode": "allfocus"}
    if args.focus_m is not None:
        if not args.focus_m > 0:
            raise UsageError(f"--focus-m must be > 0 metres (or inf), got {args.focus_m}")
        focus = {"focus_dpt": 0.0 if math.isinf(args.focus_m) else 1.0 / args.focus_m}
    elif args.focus_dpt is not None:
        focus = {"focus_dpt": args.focus_dpt}
    elif args.focus_slice is not None:
        focus = {"focus_index": args.focus_slice}  # its range is checked against the stack
    elif args.focus_at is not None:
        focus = {"focus_at": _pixel(args.focus_at)}
    else:
        raise UsageError(
            "--mode reduced needs a focus: --focus-dpt D, --focus-m Z, --focus-slice I or "
            "--focus-at X,Y"
        )
    if args.f_number is None and args.k is None:
        raise UsageError(
            "--mode reduced needs --f-number N (virtual camera) or --k K (flip factor)"
        )
    from focusd.pipeline.process import check_reduced_request

    try:
        check_reduced_request(f_number_virtual=args.f_number, k=args.k)
    except FocusdError as exc:
        raise UsageError(str(exc).replace("f_number_virtual", "--f-number")
                         .replace("k (flip factor)", "--k (flip factor)")) from None
    return {"mode": "reduced", **focus, "f_number_virtual": args.f_number, "k": args.k}


def _pixel(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(
            f"--focus-at must be X,Y in output pixels, e.g. 320,200; got {text!r}"
        ) from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise UsageError(f"--focus-at must be finite pixel coordinates, got {text!r}")
    return x, y


def _gray8(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    v = np.nan_to_num(np.asarray(values, dtype=np.float64))
    lo = float(v.min()) if lo is None else lo
    hi = float(v.max()) if hi is None else hi
    norm = np.clip((v - lo) / (hi - lo), 0, 1) if hi > lo else np.zeros_like(v)
    return (norm * 255 + 0.5).astype(np.uint8)


def _write_debug(
    debug: Path, result, positions, nearest_is_high: bool, overwrite: bool, meta: dict
) -> None:
    from focusd.daemon.output_images import depth_picture, write_picture
    from focusd.pipeline.defocus import defocus_to_rgb

    debug.mkdir(parents=True, exist_ok=True)
    d = result.depth
    if result.units == "dpt" and positions is not None:
        near, far = float(np.max(positions)), float(np.min(positions))
    else:
        near, far = float(len(d.order) - 1), 0.0
    measure = np.log1p(np.maximum(d.peak_measure, 0) / max(float(d.noise_floor), 1e-9))
    lo = float(min(result.preliminary_map.min(), result.final_map.min()))
    hi = float(max(result.preliminary_map.max(), result.final_map.max()))
    top = float(
        max(np.abs(result.requested_defocus).max(), np.abs(result.achieved_defocus).max(), 1e-9)
    )
    change = np.abs(result.final_map - result.preliminary_map)
    images = {
        "focus_measure.png": _gray8(measure),
        # red = near: with slice 0 nearest (no lens positions), flip the index scale
        "depth.png": depth_picture(result.depth_map, near, far)
        if nearest_is_high
        else depth_picture(-result.depth_map, -far, -near),
        "confidence.png": _gray8(result.confidence, 0.0, 1.0),
        "sensor_preliminary.png": _gray8(result.preliminary_map, lo, hi),
        "sensor_final.png": _gray8(result.final_map, lo, hi),
        "halo_correction.png": _gray8(change, 0.0, float(change.max()) or 1.0),
        "defocus_requested.png": defocus_to_rgb(
            np.nan_to_num(result.requested_defocus), max_abs=top
        ),
        "defocus_achieved.png": defocus_to_rgb(np.nan_to_num(result.achieved_defocus), max_abs=top),
    }
    for name, img in images.items():
        write_picture(debug / name, img, kind=f"debug:{name[:-4]}", metadata=meta,
                      overwrite=overwrite)


def run(args: argparse.Namespace) -> int:
    out, _, depth_out, debug = _check_outputs(args)
    request = _request(args)
    align = _parse_align(args.align)
    if not (math.isfinite(args.halo_factor) and args.halo_factor > 0):
        raise UsageError(f"--halo-factor must be > 0, got {args.halo_factor}")
    if args.halo_min_confidence is not None and not 0.0 <= args.halo_min_confidence <= 1.0:
        raise UsageError(f"--halo-min-confidence must be in 0..1, got {args.halo_min_confidence}")
    progress = Progress("focusd composite", quiet=args.quiet)
    try:
        stack = load_stack_from_args(args, progress=lambda done, total: progress("load", done,
                                                                                 total))
    finally:
        progress.close()
    _refuse_inputs_as_outputs(args, stack, [out, depth_out] + (
        [debug / n for n in DEBUG_FILES + FREEFORM_DEBUG_FILES] if debug else []))
    if len(stack) < 2:
        raise FocusdError(
            f"{stack.source or 'stack'}: {len(stack)} slice; compositing needs at least 2"
        )
    try:
        stack, prepared, result, request, edit = _composite(args, stack, request, align, progress)
    finally:
        progress.close()

    from focusd.daemon.output_images import stack_metadata, value_scale

    meta = stack_metadata(
        stack,
        kind=request["mode"],
        settings=to_jsonable(result.settings),
        timings_s={k: round(float(v), 4) for k, v in result.timings.items()},
    )
    if request["mode"] == "freeform":
        meta["freeform"] = _freeform_meta(args, edit)
    if request["mode"] != "allfocus":
        meta["beyond"] = _beyond(args, result, prepared)
    # Nothing reads the frames from here on: let them go before the outputs are encoded (they
    # are most of the memory, and the encoders allocate image-sized buffers of their own).
    encoding = {"color": stack.color, "scale": value_scale(stack.frames.dtype)}
    slices = len(stack)
    release = getattr(prepared, "release_frames", None)
    if release is not None:
        release()
    del stack
    progress.stage("write", 1 + (depth_out is not None) + (debug is not None))
    try:
        _write_outputs(args, out, encoding, meta, result, prepared, request, edit, depth_out,
                       debug, progress)
    finally:
        progress.close()
    total = sum(result.timings.values())
    print(
        f"{out}: {request['mode']}, {result.image.shape[1]}x{result.image.shape[0]} from "
        f"{slices} slices, halo {'on' if result.settings['halo'] else 'off'}, reference "
        f"slice {result.reference_index}, {total:.2f} s"
    )
    for note in result.settings.get("notes", []) + meta.get("beyond", {}).get("notes", []):
        print(f"note: {note}")
    return 0


def _composite(args, stack, request: dict, align: tuple, progress):
    """Prepare ``stack`` and composite the request; returns (stack, prepared, result, request,
    edit): the stack actually composited (a focus-aperture block's widest aperture), the
    request as resolved (freeform markup, ``--focus-at``) and the freeform edit or None."""
    from focusd.pipeline import blocks
    from focusd.pipeline.process import PreparedStack

    align, calibration = align
    notes = []
    edit = None
    if blocks.is_block(stack) and request["mode"] == "allfocus":
        # focus-aperture block: two-pass aperture + focus halo correction (section 3.5)
        block = blocks.composite_block(stack, align=align, calibration=calibration,
                                       preset=args.preset, factor=args.halo_factor,
                                       progress=progress.fraction)
        return stack, block.prepared, block.result, request, edit
    if blocks.is_block(stack):
        stack = blocks.widest_focal_stack(stack)
        notes.append(f"focus-aperture block: --mode {request['mode']} uses the widest aperture "
                     "only")
    prepared = PreparedStack(
        stack, align=align, calibration=calibration, preset=args.preset,
        progress=progress.fraction,
        copy=False,  # the loaded frames are not reused: align them in place
        sweep=args.sweep,
        # a slice is warped when the composite reads it (all-in-focus reads about 3 in 4)
        warp="selected",
    )
    if request["mode"] == "freeform":
        request, edit = _freeform_request(args, prepared)
    focus_note = None
    if "focus_at" in request:
        x, y = request.pop("focus_at")
        request["focus_index"] = prepared.index_at(x, y)
        focus_note = f"--focus-at {x:g},{y:g}: sharpest in slice {request['focus_index']:.2f}"
    if args.halo_min_confidence is not None:
        request = {**request, "halo_min_confidence": args.halo_min_confidence}
    result = prepared.composite(
        **request,
        halo_correction=None if args.halo is None else args.halo == "on",
        halo_order=args.halo_order,
        halo_factor=args.halo_factor,
        interpolation="nearest" if args.nearest else "auto",
    )
    if focus_note and result.settings["focus_dpt"] is not None:
        focus_note += f" ({result.settings['focus_dpt']:.3f} dpt)"
    notes += [focus_note] if focus_note else []
    if notes:
        result.settings["notes"] = [*result.settings.get("notes", []), *notes]
    return stack, prepared, result, request, edit


def _write_outputs(args, out, encoding: dict, meta, result, prepared, request, edit, depth_out,
                   debug, progress) -> None:
    """Every output file of one composite, each written atomically; ``encoding`` is the
    frames' ``color`` and value ``scale`` (:func:`write_composite`'s)."""
    from concurrent.futures import ThreadPoolExecutor

    from focusd.daemon.output_images import write_composite, write_depth

    # The composite and the depth map encode at once (OpenImageIO's writers release the GIL).
    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="write") as pool:
        depth_job = None
        if depth_out is not None:
            units = result.depth_units
            depth_job = pool.submit(write_depth, depth_out, result.depth_map, units=units,
                                    metadata=meta, overwrite=args.overwrite)
        write_composite(out, result.image, **encoding, metadata=meta, overwrite=args.overwrite)
        progress.advance()
        if depth_job is not None:
            depth_job.result()
            progress.advance()
    if debug is not None:
        _write_debug(
            debug,
            result,
            prepared.lens_positions_dpt,
            prepared.nearest_is_high,
            args.overwrite,
            meta,
        )
        if request["mode"] == "freeform":
            _write_freeform_debug(debug, result, edit, args.overwrite, meta)
        progress.advance()


def _beyond(args, result, prepared) -> dict:
    """--beyond: report the pixels the stack cannot blur enough; with 'synthetic', blur them
    (replaces result.image) and record what was done."""
    from focusd.pipeline import synthetic

    if args.beyond == "clamp":
        return {
            "mode": "clamp",
            "pixels_beyond_stack": synthetic.beyond_stack_pixels(result, prepared),
        }
    blurred = synthetic.extend_blur(result, prepared)
    result.image = blurred.image
    return {
        "mode": "synthetic",
        "pixels_beyond_stack": blurred.pixels_blurred,
        **blurred.metadata(),
    }


def _freeform_request(args, prepared) -> tuple[dict, object]:
    """The freeform defocus map in pixels from --defocus-map or --markup strokes (with or
    without the stack's optics: see focusd.pipeline.freeform)."""
    from focusd.pipeline import freeform

    shape = prepared.shape[1:3]
    request = {"mode": "freeform", "halo_min_confidence": freeform.HALO_MIN_CONFIDENCE}
    if args.defocus_map:
        c_px = freeform.read_defocus_map(args.defocus_map, shape=shape)
        return {**request, "defocus_px": c_px}, None
    strokes = freeform.load_strokes(args.markup, shape=shape)
    edit = freeform.freeform_defocus(prepared, strokes)
    return {**request, "defocus_px": edit.defocus_px}, edit


def _freeform_meta(args, edit) -> dict:
    if edit is None:
        return {"defocus_map": str(args.defocus_map)}
    return {
        "markup": str(args.markup),
        "pilot_range_dpt": None if edit.pilot_range_dpt is None else list(edit.pilot_range_dpt),
        "timings_s": {k: round(float(v), 4) for k, v in edit.timings.items()},
    }


def _write_freeform_debug(debug: Path, result, edit, overwrite: bool, meta: dict) -> None:
    from focusd.daemon.output_images import write_picture
    from focusd.pipeline.freeform import markup_to_rgb

    markup = edit.markup if edit is not None else np.zeros(result.requested_defocus.shape)
    write_picture(debug / "markup.png", markup_to_rgb(markup), kind="debug:markup",
                  metadata=meta, overwrite=overwrite)
    c_px = np.ascontiguousarray(np.nan_to_num(result.requested_defocus), dtype=np.float32)
    write_picture(debug / "defocus_freeform.exr", c_px[..., None], kind="debug:defocus_freeform",
                  metadata={**meta, "units": "pixels"}, overwrite=overwrite)


