"""The ``focusd`` command line: one subcommand per verb.

Each verb lives in its own module exposing ``HELP`` (one line), ``add_arguments(parser)``
and ``run(args) -> int``. Exit codes: 0 ok, 1 failure, 2 usage or configuration error.
Expected failures print one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from focusd.pipeline.errors import FocusdError, worded

# Verb -> module. Order is the order shown by --help.
COMMANDS: dict[str, str] = {
    "simulate": "focusd.daemon.commands.simulate",
    "info": "focusd.daemon.commands.info",
    "composite": "focusd.daemon.commands.composite",
    "capture": "focusd.daemon.commands.capture",
    "run": "focusd.daemon.commands.run",
    "trigger": "focusd.daemon.commands.trigger",
    "status": "focusd.daemon.commands.status",
    "replay": "focusd.daemon.commands.replay",
    "batch": "focusd.daemon.commands.batch",
    "bench": "focusd.daemon.commands.bench",
    "demo": "focusd.daemon.commands.demo",
}


#: The flag that sets each pipeline parameter: a pipeline error names its parameters
#: (``FocusdError.parameters``), and the command line shows them as these flags.
PARAMETER_FLAGS: dict[str, str] = {
    "focal_length_mm": "--focal-length-mm",
    "f_number": "--f-number-stack",
    "pixel_pitch_mm": "--pixel-pitch-mm",
    "lens_positions_dpt": "--lens-positions-dpt",
    "glob": "--glob",
    "overwrite": "--overwrite",
    "focus_dpt": "--focus-dpt or --focus-m",
    "focus_index": "--focus-slice",
    "f_number_virtual": "--f-number",
    "k": "--k",
    "defocus_px": "--defocus-map",
    "defocus_mm": "--defocus-map",
    "mode": "--mode",
    "preset": "--preset",
    "align": "--align",
    "calibration": "--align calibration FILE",
    "sweep": "--sweep",
    "halo_order": "--halo-order",
    "halo_factor": "--halo-factor",
    "halo_min_confidence": "--halo-min-confidence",
    "max_blur_px": "--max-blur-px",
}


class UsageError(FocusdError, ValueError):
    """The command line itself is wrong (exit code 2)."""


def available_commands() -> dict[str, str]:
    """The verbs whose modules are installed."""
    return {name: mod for name, mod in COMMANDS.items() if importlib.util.find_spec(mod)}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every verb, or with ``only`` of that verb alone (importing one verb's
    module instead of all of them: a command starts 0.3 s sooner)."""
    from focusd.daemon import __version__

    parser = argparse.ArgumentParser(
        prog="focusd",
        description="Focal-stack camera: capture sweeps, composite depth of field without halos.",
    )
    parser.add_argument("--version", action="version", version=f"focusd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, modname in available_commands().items():
        if only is not None and name != only:
            continue
        module = importlib.import_module(modname)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _exit_code_for(exc: BaseException) -> int:
    # Configuration and usage mistakes are the user's to fix: exit 2, like argparse. (The
    # configuration module is imported here, not at the top: most verbs never load it.)
    from focusd.daemon.config import ConfigError

    if isinstance(exc, UsageError | ConfigError):
        return 2
    return 1


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else list(argv)
    verb = words[0] if words and words[0] in COMMANDS else None
    parser = build_parser(verb)
    args = parser.parse_args(words)
    try:
        return int(args._run(args) or 0)
    except FocusdError as exc:
        print(f"focusd {args.command}: error: {worded(exc, PARAMETER_FLAGS)}", file=sys.stderr)
        return _exit_code_for(exc)
    except KeyboardInterrupt:
        print(f"focusd {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1


if __name__ == "__main__":  # pragma: no cover
    # `python -m focusd.daemon.cli` runs this file as __main__; the verbs import
    # focusd.daemon.cli, a second copy, whose UsageError is another class: run that copy's main
    # so that usage errors keep their exit code 2
    from focusd.daemon.cli import main as _main

    sys.exit(_main())
