"""``focusd capture -o DIR``: one focus sweep from a camera, written as a recorded stack in DIR/stack/."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from focusd.daemon.cli import UsageError
from focusd.daemon.sweep import (
    SweepOptions,
    plan_positions,
    plan_sweep,
    run_autofocus_ramp,
    run_sweep,
)
from focusd.drivers import CAMERAS, open_camera, open_focus
from focusd.drivers.errors import SweepAborted
from focusd.pipeline.errors import FocusdError, StackError
from focusd.pipeline.io import loads_json
from focusd.pipeline.stack import write_stack

HELP = "capture one focus sweep (sim, picamera2, v4l2 or replay camera; optional serial focus motor)"

STACK_SUBDIR = "stack"
COMPOSITE_NAME = "allinfocus.png"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", required=True, metavar="DIR",
                        help="output folder; the stack goes to DIR/stack/")
    parser.add_argument("--config", metavar="FILE",
                        help="focusd.toml: camera, focus actuator and sweep from its [camera] and "
                             "[sweep] sections (sweep flags given here override it)")
    parser.add_argument("--driver", default=None, choices=sorted(CAMERAS),
                        help="camera backend (default: sim)")
    parser.add_argument("--scene", default="layers", help="sim: scene name (default: layers)")
    parser.add_argument("--size", default="320x240", metavar="WxH",
                        help="sim/v4l2/picamera2: frame size (default 320x240)")
    parser.add_argument("--camera-preset", default="picam3", choices=("picam3", "dslr"),
                        help="sim: optics preset (default picam3)")
    parser.add_argument("--seed", type=int, default=0, help="sim: noise and texture seed")
    parser.add_argument("--replay-stack", metavar="STACK", help="replay: recorded stack to play back")
    parser.add_argument("--device", metavar="DEV",
                        help="v4l2: device index or path; picamera2: camera number")
    parser.add_argument("--v4l2-calibration", metavar="FILE",
                        help="v4l2: JSON table mapping focus_absolute units to dioptres")
    parser.add_argument("--focus-port", metavar="URL",
                        help="serial focus motor/rail: a port (/dev/ttyUSB0) or simfw://NAME (simulated controller)")
    parser.add_argument("--focus-protocol", choices=("grbl", "sangaboard"), default="grbl",
                        help="serial focus protocol (default grbl)")
    parser.add_argument("--focus-calibration", metavar="FILE",
                        help='serial focus: JSON {"units": [...], "dpt": [...]} (grbl mm or Sangaboard '
                             'steps -> dioptres) or {"rail": {"travel_mm": [0, 50], '
                             '"focus_distance_mm": 200}, "steps_per_mm": 100}; simfw:// ports default '
                             "to 2 mm (grbl) or 1000 steps (Sangaboard) per dioptre over 0..10 dpt")
    parser.add_argument("--slices", type=int, help="number of slices (default 16)")
    parser.add_argument("--max-blur-px", type=float,
                        help="instead of --slices: largest blur radius between slices, pixels")
    parser.add_argument("--near-dpt", type=float, help="nearest focus, dioptres (default: lens limit)")
    parser.add_argument("--far-dpt", type=float, help="farthest focus, dioptres, 0 = infinity")
    parser.add_argument("--mode", choices=("settle", "ramp"), default="settle",
                        help="settle at every slice (default) or ramp the lens continuously, keeping "
                             "each frame at its lag-corrected position (faster; camera lens only)")
    parser.add_argument("--presweep", action="store_true",
                        help="coarse pre-sweep first; fine slices only where the scene is")
    parser.add_argument("--from-autofocus", action="store_true",
                        help="keep the frames of an autofocus scan, fill gaps with a short sweep")
    parser.add_argument("--timeout-s", type=float, default=None,
                        help="per-frame timeout (default 5 s, or the config's frame_timeout_s)")
    parser.add_argument("--composite", action="store_true",
                        help="also write the default all-in-focus composite to DIR/allinfocus.png")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing DIR/stack")


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise UsageError(f"--size must look like 320x240 (WIDTHxHEIGHT), got {text!r}") from None
    if w < 8 or h < 8:
        raise UsageError(f"--size must be at least 8x8, got {text!r}")
    return w, h


def camera_options(args: argparse.Namespace, focus: Any = None) -> dict[str, Any]:
    """Constructor options of the chosen camera backend from the command line."""
    size = parse_size(args.size)
    if args.driver == "sim":
        from focusd.drivers.sim.scene import SCENES

        if args.scene not in SCENES:
            raise UsageError(f"--scene {args.scene!r} is unknown; valid: {', '.join(SCENES)}")
        opts: dict[str, Any] = {"scene": args.scene, "size": size, "optics": args.camera_preset,
                                "sensor": {"seed": args.seed}}
        if focus is not None:
            opts["lens_follows"] = focus
        return opts
    if args.driver == "replay":
        if not args.replay_stack:
            raise UsageError("--driver replay needs --replay-stack STACK")
        return {"stack": args.replay_stack}
    if args.driver == "v4l2":
        opts = {"size": size}
        if args.device is not None:
            opts["device"] = int(args.device) if args.device.isdigit() else args.device
        if args.v4l2_calibration:
            opts["calibration"] = args.v4l2_calibration
        return opts
    if args.driver == "picamera2":
        opts = {"size": size}
        if args.device is not None:
            opts["camera_num"] = int(args.device)
        return opts
    raise UsageError(f"--driver {args.driver!r} is unknown; valid: {', '.join(sorted(CAMERAS))}")


def run(args: argparse.Namespace) -> int:
    out = Path(args.output)
    stack_dir = out / STACK_SUBDIR
    if stack_dir.exists() and not args.overwrite:
        raise StackError(f"{stack_dir}: already exists (pass --overwrite to replace it)")
    if args.slices is not None and args.max_blur_px is not None:
        raise UsageError("give either --slices or --max-blur-px, not both")
    if args.from_autofocus and (args.presweep or args.focus_port):
        raise UsageError("--from-autofocus uses the camera's own AF lens; drop --presweep/--focus-port")

    if args.config:
        return _run_with_config(args, out, stack_dir)
    args.driver = args.driver or "sim"
    args.timeout_s = 5.0 if args.timeout_s is None else args.timeout_s
    focus = open_focus_from_args(args) if args.focus_port else None
    stack = _open_and_capture(args.driver, lambda: camera_options(args, focus), focus, args)
    return _write_outputs(stack, args, out, stack_dir)


def _open_and_capture(driver: str, options, focus, args: argparse.Namespace):
    """Open the camera (``options()`` builds its keyword arguments), sweep, and close the camera
    and the focus actuator whatever happens."""
    try:
        camera = open_camera(driver, **options())
        try:
            return _capture(camera, focus, args)
        finally:
            camera.close()
    finally:
        if focus is not None:
            focus.close()


CAMERA_FLAGS = ("driver", "replay_stack", "device", "v4l2_calibration", "focus_port",
                "focus_calibration")


def _run_with_config(args: argparse.Namespace, out: Path, stack_dir: Path) -> int:
    """Camera, focus actuator and sweep defaults from a focusd.toml (the daemon's configuration)."""
    from focusd.daemon.config import load_config

    given = [f"--{name.replace('_', '-')}" for name in CAMERA_FLAGS if getattr(args, name)]
    if given:
        raise UsageError(f"--config sets the camera; drop {', '.join(given)} (or drop --config)")
    config = load_config(args.config)
    cam, sweep = config.camera, config.sweep
    if args.slices is None and args.max_blur_px is None:  # spacing rule from the config
        if sweep.max_blur_px is not None:
            args.max_blur_px = sweep.max_blur_px
        else:
            args.slices = sweep.slices
    for name in ("near_dpt", "far_dpt"):
        if getattr(args, name) is None:
            setattr(args, name, getattr(sweep, name))
    args.presweep = args.presweep or sweep.presweep
    args.timeout_s = cam.frame_timeout_s if args.timeout_s is None else args.timeout_s
    args.driver = cam.driver
    options = dict(cam.options)
    if isinstance(options.get("size"), list):
        options["size"] = tuple(options["size"])
    focus = open_focus(cam.focus_driver, **cam.focus_options) if cam.focus_driver else None
    if focus is not None and cam.driver == "sim":
        options["lens_follows"] = focus
    stack = _open_and_capture(cam.driver, lambda: options, focus, args)
    return _write_outputs(stack, args, out, stack_dir)


def _write_outputs(stack, args: argparse.Namespace, out: Path, stack_dir: Path) -> int:
    composite_path = out / COMPOSITE_NAME
    if args.composite and composite_path.exists() and not args.overwrite:
        raise StackError(f"{composite_path}: already exists (pass --overwrite to replace it)")
    write_stack(stack, stack_dir, overwrite=args.overwrite)
    positions = stack.lens_positions_dpt()
    span = "" if positions is None else f", {positions.min():.3g}..{positions.max():.3g} dpt"
    print(f"wrote {len(stack)} slices{span} to {stack_dir}")
    if args.composite:
        write_composite(stack, composite_path, overwrite=args.overwrite)
        print(f"wrote the all-in-focus composite to {composite_path}")
    return 0


def write_composite(stack, path: Path, *, overwrite: bool) -> None:
    """The default all-in-focus composite of ``stack`` (focusd.pipeline.process) as an 8-bit PNG."""
    from focusd.daemon import output_images
    from focusd.pipeline.io import to_jsonable
    from focusd.pipeline.process import composite_stack

    if len(stack) < 2:
        raise StackError(f"--composite needs at least 2 slices, the sweep gave {len(stack)}")
    result = composite_stack(stack)
    meta = output_images.stack_metadata(stack, kind="allfocus",
                                        settings=to_jsonable(result.settings))
    meta["source"] = str(path.parent / STACK_SUBDIR)
    output_images.write_composite(path, result.image, color=stack.color,
                                  scale=output_images.value_scale(stack.frames.dtype),
                                  metadata=meta, overwrite=overwrite)


# A simulated rail for simfw:// ports: units per dioptre over the sim lens range 0..10 dpt.
SIM_FOCUS_CALIBRATION = {
    # machine Z after homing: negative space, the switch at 0 and a 1 mm pull-off (grbl)
    "grbl": {"units": [-21.0, -1.0], "dpt": [0.0, 10.0]},
    "sangaboard": {"units": [0, 10000], "dpt": [0.0, 10.0]},
}


def open_focus_from_args(args: argparse.Namespace):
    """Open the serial focus actuator named by --focus-port/--focus-protocol/--focus-calibration.

    A ``simfw://NAME`` port that no test registered gets a fresh simulated firmware of that protocol
    (fast boot and homing), so ``focusd capture --focus-port simfw://rail`` works from a shell.
    """
    protocol = args.focus_protocol
    options: dict[str, Any] = {"port": args.focus_port, "protocol": protocol}
    if args.focus_calibration:
        try:
            doc = loads_json(Path(args.focus_calibration).read_text())
        except (OSError, ValueError) as exc:
            raise UsageError(f"--focus-calibration {args.focus_calibration}: {exc}") from None
        if "rail" in doc:
            options["rail"] = doc["rail"]
            if "steps_per_mm" in doc:
                options["steps_per_mm"] = doc["steps_per_mm"]
        else:
            options["calibration"] = doc
    elif args.focus_port.startswith("simfw://"):
        options["calibration"] = SIM_FOCUS_CALIBRATION[protocol]
    else:
        raise UsageError("--focus-port needs --focus-calibration FILE (motor units -> dioptres)")
    if args.focus_port.startswith("simfw://"):
        from focusd.drivers.sim import firmware

        name = args.focus_port.split("://", 1)[1]
        if not firmware.is_registered(name):
            fw = (firmware.GrblFirmware(boot_s=0.05, homing_s=0.05) if protocol == "grbl"
                  else firmware.SangaboardFirmware(boot_s=0.05, steps_per_s=100000.0))
            firmware.register(fw, name)
        options["motion"] = {"settle_s": 0.0, **({"feed_mm_min": 60000.0}
                                                  if protocol == "grbl" else {})}
    try:
        return open_focus("serial", **options)
    except ValueError as exc:
        if isinstance(exc, FocusdError):
            raise
        raise UsageError(f"--focus-calibration: {exc}") from None


def _capture(camera, focus, args):
    focus_range = focus.focus_range if focus is not None else camera.focus_range
    optics = None
    if args.max_blur_px is not None:
        optics = _optics_of(camera)
    if (args.driver == "replay" and focus is None and args.slices is None and args.max_blur_px is None
            and not args.presweep and not args.from_autofocus):
        # Replaying: by default visit exactly the recorded positions (within --near/--far-dpt).
        lo = focus_range.far_dpt if args.far_dpt is None else args.far_dpt
        hi = focus_range.near_dpt if args.near_dpt is None else args.near_dpt
        recorded = [p for p in camera.recorded_positions_dpt() if lo - 1e-9 <= p <= hi + 1e-9]
        plan = plan_positions(focus_range, recorded, frame_shape=camera.frame_shape,
                              frame_dtype=camera.frame_dtype)
        return run_sweep(camera, plan, options=SweepOptions(timeout_s=args.timeout_s))
    plan = plan_sweep(
        focus_range,
        near_dpt=args.near_dpt,
        far_dpt=args.far_dpt,
        slices=args.slices,
        max_blur_px=args.max_blur_px,
        optics=optics,
        presweep=args.presweep,
        frame_shape=camera.frame_shape,
        frame_dtype=camera.frame_dtype,
    )
    try:
        if args.from_autofocus:
            return run_autofocus_ramp(camera, spacing_dpt=plan.spacing_dpt or focus_range.span_dpt,
                                      near_dpt=plan.near_dpt, far_dpt=plan.far_dpt,
                                      timeout_s=args.timeout_s)
        return run_sweep(camera, plan, focus=focus,
                         options=SweepOptions(timeout_s=args.timeout_s, mode=args.mode))
    except SweepAborted as exc:
        if exc.stack is not None:
            partial_dir = Path(args.output) / STACK_SUBDIR
            write_stack(exc.stack, partial_dir, overwrite=args.overwrite)
            print(f"partial stack ({len(exc.stack)} slices) saved to {partial_dir}", file=sys.stderr)
        raise


class _Optics:
    def __init__(self, info: dict[str, Any]):
        self.focal_length_mm = info.get("focal_length_mm")
        self.f_number = info.get("f_number")
        self.pixel_pitch_mm = info.get("pixel_pitch_mm")


def _optics_of(camera) -> _Optics:
    optics = _Optics(camera.camera_info())
    if None in (optics.focal_length_mm, optics.f_number, optics.pixel_pitch_mm):
        raise UsageError(
            f"{camera.name} does not know its optics (focal length, f-number, pixel pitch); "
            "use --slices instead of --max-blur-px"
        )
    return optics
