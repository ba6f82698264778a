"""``focusd batch STACKS... -o OUTDIR``: thousands of recorded stacks on a Dask cluster.

Each stack goes through the daemon's processing step (:func:`focusd.daemon.worker.process_stack`)
on a Dask distributed worker, into a folder of its own under OUTDIR, and one results table
(``results.csv``, and ``results.parquet`` when pyarrow is importable) says how every stack went.

Inputs
    ``STACK`` arguments and ``--manifest`` rows name stacks the way ``focusd replay`` takes them:
    a recorded stack folder (with ``stack.json``, or that file itself) or a plain folder of
    images. A folder that is neither is searched (recursively, hidden folders and OUTDIR left
    out) for stack folders: those with ``stack.json``, or, when there is none, folders of
    images that are not job folders (a folder with ``job.json`` is a job; its ``stack/`` is
    found as a stack). So ``focusd batch recordings/ -o out`` takes every stack below
    ``recordings``, a daemon's output folder gives the stacks its jobs kept, and the output of
    ``focusd simulate`` gives its ``stack/``, not its ``truth/``. An argument with ``*``, ``?`` or ``[`` is a
    glob that focusd expands (quote it: ``'runs/*/stack'``; ``**`` spans folders), in sorted
    order. A missing stack, or a glob matching nothing, fails alone (a ``failed`` row).

    ``--manifest FILE.csv|FILE.json`` lists stacks with settings per row: a CSV with a header
    row, or a JSON list of objects (or ``{"stacks": [...]}``). Columns: ``stack`` (required;
    relative paths are relative to the manifest's folder; globs and folders as above),
    ``name`` (the output folder's name), and the settings, named as the command's flags with
    ``_``: ``mode``, ``preset``, ``halo``, ``focus_dpt``, ``focus_m``, ``focus_slice``,
    ``f_number``, ``k`` and the stack's optics ``focal_length_mm``, ``f_number_stack``,
    ``pixel_pitch_mm``, ``lens_positions_dpt``, ``glob``. An empty cell (or a missing key)
    takes the command line's value; a row's focus (or aperture) replaces the command line's.
    The whole manifest is checked before anything runs; a mistake is a usage error (exit 2)
    naming the line (CSV) or entry (JSON) and the column.

Settings
    ``--mode allfocus`` (default) writes what the daemon writes for a capture: all-in-focus
    images and the depth map (plus ``[processing] reduced`` outputs of ``--config``).
    ``--mode reduced`` adds a reduced depth of field, ``reduced-dof.<ext>``, focused at
    ``--focus-dpt``/``--focus-m``/``--focus-slice`` with ``--f-number`` or ``--k`` (as
    ``focusd composite``). ``--preset`` and ``--halo`` override ``[processing]``;
    ``[outputs]`` formats, depth and JPEG quality apply.

Outputs
    OUTDIR/NAME/ per stack, NAME stable from the stack's real path: its folder name (with its
    parent's for a folder called ``stack``) and 8 hex digits of the path's SHA-1, e.g.
    ``run-017-stack-3fa2c1d0`` (two stacks called ``stack`` never meet; a rerun finds its
    folder from any working directory; a moved stack is a new one). The folder is built
    hidden (``.NAME.*.tmp``) and renamed into place by the daemon's atomic writer
    (:meth:`focusd.daemon.outputs.JobStore.commit`: every file fsynced, ``job.json`` last), so
    it appears complete or not at all. Its ``job.json`` is the completion marker: status, the
    settings and a fingerprint of the input (names, sizes and modification times of the
    stack's files), and the stack's results row. A failed stack leaves no folder.

    ``results.csv`` (and ``results.parquet``) is rewritten atomically (temporary file, fsync,
    rename) as stacks finish, at most once a second, and at the end, so an interrupted batch
    leaves a valid table. One row per stack, in input order after the rows of earlier runs'
    other stacks (the table covers every stack batched into OUTDIR; a stack an interrupted run
    did not redo keeps its earlier row, as its earlier folder stays): ``stack`` (absolute
    path), ``output`` (the folder name; it exists when status is ok or skipped), ``status``
    (``ok``, ``failed``, ``skipped``), ``error`` (one line), the settings used (``mode``,
    ``preset``, ``halo``, ``focus_dpt``, ``focus_slice``, ``f_number``, ``k``), ``slices``,
    ``width``, ``height``, ``estimated_mb`` (the pipeline's working-memory estimate),
    ``peak_rss_mb``, seconds per stage (``read_s``, ``prepare_s`` = ``align_s`` + ``depth_s``
    + ..., ``halo_s``, ``allfocus_s``, ``write_s``, ``reduced_s``, ``commit_s``, ``total_s``),
    ``worker`` and ``finished`` (UTC).

    ``peak_rss_mb`` is measured in the worker: the peak resident memory of the worker process
    while it processed that stack (Linux: the process's high-water mark ``VmHWM`` reset
    through ``/proc/self/clear_refs`` before the stack). Resident memory is what the worker's
    memory limit and the kernel's OOM killer see, and it counts OpenCV's and OpenImageIO's
    buffers, which ``tracemalloc`` does not (it also slows allocation). Where the mark cannot
    be reset it is ``ru_maxrss``, the process's peak so far: an upper bound. A worker with
    several threads runs stacks side by side in one process; its figure covers them all.

Resume
    A rerun of the same command skips every stack whose folder is complete (``job.json``
    with status ok) with the same settings and an unchanged input; its earlier row is kept,
    status ``skipped``. Temporary leftovers of an interrupted run (``.NAME.*.tmp``) are removed
    first and their stacks recomputed, as are folders without their ``job.json``, stacks whose
    settings or files changed (the old folder is replaced only once the new one is complete)
    and failed stacks. ``--force`` recomputes everything. One batch at a time per OUTDIR (a
    lock, shared with the daemon, refuses a second).

Failures and Ctrl-C
    A missing, corrupt or unprocessable stack, or a worker that dies on it (Dask gives up after
    its ``allowed-failures``), gives a ``failed`` row with a one-line error; the others go on.
    Exit code 0 when nothing failed, 1 when a stack failed, 2 for usage errors, 130 after
    Ctrl-C. Ctrl-C cancels the stacks not yet done; with the local cluster its workers (which
    ignore the terminal's Ctrl-C, so that only the command decides) are stopped at once and
    the temporary folders of the stacks they were writing removed, so only complete outputs
    remain; the table holds every stack finished until then, and one line says what is left
    (rerun the command to finish). With ``--scheduler`` a cluster's running stacks cannot be
    stopped from here: the command waits for them (a second Ctrl-C leaves them to finish or
    discard their folders on their own).

Cluster
    By default a ``LocalCluster`` of worker processes, one thread each (the pipeline uses
    OpenCV's threads inside a stack), as many as the machine has cores, no more than stacks to
    do, with a memory limit per worker of 1.5 x the largest stack's estimated need (the
    stack, the pipeline's working memory from
    :func:`focusd.pipeline.process.working_memory_bytes`, the worker's own ~0.3 GiB), at
    least 1 GiB, and no more workers than fit the machine's available memory (one, when a
    single worker cannot hold the largest stack: that stack then fails with the pipeline's
    memory error, not a killed worker). ``--workers N`` and ``--memory-limit`` override.
    The dashboard link is printed at start (served on 127.0.0.1:8787, or a free port, by
    default; ``--dashboard HOST:PORT|none``). ``--scheduler tcp://HOST:8786`` uses an
    existing cluster instead: a worker needs only ``pip install focusd`` (the functions sent
    are this module's), and must see the stacks and OUTDIR at the same paths (a shared file
    system): workers write the outputs, the command writes the table.

Dask is imported only by this command, and is an optional extra: ``pip install 'focusd[batch]'``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import glob as globbing
import hashlib
import io
import json
import math
import os
import re
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from focusd.pipeline.errors import FocusdError

HELP = "process many recorded stacks on a Dask cluster (local or --scheduler) into OUTDIR, resumably"

RESULTS_CSV = "results.csv"
RESULTS_PARQUET = "results.parquet"
#: The reduced output ``--mode reduced`` adds: ``reduced-dof.<ext>``.
DOF_NAME = "dof"
#: Memory of a worker process besides its stack (Python, NumPy, OpenCV, OpenImageIO, Dask).
WORKER_BASE_BYTES = 320 * 2**20
#: The least memory limit a local worker gets.
MIN_WORKER_BYTES = 2**30
#: Headroom over the largest stack's estimated need.
MEMORY_HEADROOM = 1.5
#: Seconds between two rewrites of the results table while stacks finish.
TABLE_INTERVAL_S = 1.0

STAGE_COLUMNS = ("read_s", "prepare_s", "align_s", "depth_s", "halo_s", "allfocus_s", "write_s",
                 "reduced_s", "commit_s", "total_s")
SETTING_COLUMNS = ("mode", "preset", "halo", "focus_dpt", "focus_slice", "f_number", "k")
COLUMNS = ("stack", "output", "status", "error", *SETTING_COLUMNS, "slices", "width", "height",
           "estimated_mb", "peak_rss_mb", *STAGE_COLUMNS, "worker", "finished")
_FLOAT_COLUMNS = {"focus_dpt", "focus_slice", "f_number", "k", "estimated_mb", "peak_rss_mb",
                  *STAGE_COLUMNS}
_INT_COLUMNS = {"slices", "width", "height"}

#: Manifest columns: the settings (as the flags, with ``_``), the stack and its folder's name.
MANIFEST_COLUMNS = ("stack", "name", "mode", "preset", "halo", "focus_dpt", "focus_m",
                    "focus_slice", "f_number", "k", "focal_length_mm", "f_number_stack",
                    "pixel_pitch_mm", "lens_positions_dpt", "glob")
_FOCUS = ("focus_dpt", "focus_m", "focus_slice")
_APERTURE = ("f_number", "k")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
_GLOB_CHARS = re.compile(r"[*?\[]")


class BatchError(FocusdError, RuntimeError):
    """The batch cannot run (no Dask, no scheduler, workers without focusd)."""


def _usage_error(message: str) -> Exception:
    from focusd.daemon.cli import UsageError

    return UsageError(message)


# -- the command line -------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("stack", metavar="STACK", nargs="*",
                        help="a recorded stack folder, a plain folder of images, a folder of "
                        "stacks (searched), or a quoted glob ('runs/*/stack')")
    parser.add_argument("-o", "--output", required=True, metavar="OUTDIR",
                        help="where each stack's folder and results.csv go")
    parser.add_argument("--manifest", metavar="FILE",
                        help="CSV or JSON list of stacks with settings per row (columns: "
                        + ", ".join(MANIFEST_COLUMNS) + ")")
    parser.add_argument("--config", metavar="FILE",
                        help="TOML configuration ([processing] and [outputs] apply)")
    parser.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                        dest="overrides", help="override one configuration key (repeatable)")
    settings = parser.add_argument_group("settings (defaults for every stack; a manifest row "
                                         "overrides them)")
    settings.add_argument("--mode", choices=("allfocus", "reduced"), default=None,
                          help="allfocus (default): all-in-focus and depth; reduced: also "
                          "reduced-dof, a shallower depth of field")
    settings.add_argument("--preset", choices=("preview", "balanced", "best"), default=None,
                          help="pipeline preset (default: processing.preset, balanced)")
    settings.add_argument("--halo", choices=("on", "off"), default=None,
                          help="halo correction (default: the preset's, off for preview)")
    focus = settings.add_mutually_exclusive_group()
    focus.add_argument("--focus-dpt", type=float, metavar="D",
                       help="reduced mode: focus distance in dioptres (1/m)")
    focus.add_argument("--focus-m", type=float, metavar="Z",
                       help="reduced mode: focus distance in metres (inf allowed)")
    focus.add_argument("--focus-slice", type=float, metavar="I",
                       help="reduced mode: focus where slice I is sharp (0 = first frame); "
                       "needs no lens positions (use with --k)")
    aperture = settings.add_mutually_exclusive_group()
    aperture.add_argument("--f-number", type=float, metavar="N",
                          help="reduced mode: f-number of the virtual camera")
    aperture.add_argument("--k", type=float, metavar="K",
                          help="reduced mode: depth-flip factor instead (k=1 is about two "
                          "stops wider)")
    optics = parser.add_argument_group("optics (for stacks that do not record them)")
    optics.add_argument("--focal-length-mm", type=float, metavar="F",
                        help="lens focal length in mm")
    optics.add_argument("--f-number-stack", type=float, metavar="N",
                        help="f-number the stacks were taken at")
    optics.add_argument("--pixel-pitch-mm", type=float, metavar="P", help="pixel pitch in mm")
    optics.add_argument("--glob", metavar="PATTERN",
                        help="which files of a plain folder are the slices (e.g. 'IMG_*.jpg')")
    cluster = parser.add_argument_group("cluster")
    cluster.add_argument("--scheduler", metavar="ADDRESS",
                         help="use an existing Dask cluster (tcp://HOST:8786) instead of a "
                         "local one")
    cluster.add_argument("--workers", type=int, metavar="N",
                         help="local worker processes (default: the cores, as memory allows)")
    cluster.add_argument("--memory-limit", metavar="SIZE",
                         help="memory limit of each local worker, e.g. 4GiB (default: 1.5 x the "
                         "largest stack's estimated need, at least 1 GiB)")
    cluster.add_argument("--dashboard", metavar="HOST:PORT",
                         help="where the local cluster serves its dashboard (default "
                         "127.0.0.1:8787, another port if taken; 'none': no dashboard)")
    parser.add_argument("--force", action="store_true",
                        help="recompute stacks whose outputs are complete")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress display (it shows only on a terminal anyway)")


def run(args: argparse.Namespace) -> int:
    from focusd.daemon.config import check_output_dir, load_config
    from focusd.daemon.outputs import FolderLock

    _check_arguments(args)
    out_root = Path(args.output).expanduser().absolute()
    config = load_config(args.config, args.overrides, output_dir=out_root)
    defaults = _defaults_from_args(args)
    plan = build_plan(args.stack, args.manifest, defaults, config, out_root)
    if not plan:
        raise _usage_error("no stacks given: name STACK folders or globs, or --manifest FILE")
    try:
        import distributed  # noqa: F401 - checked before anything is written
    except ImportError as exc:
        raise BatchError(f"focusd batch needs Dask distributed ({exc}); install it with "
                         "pip install 'focusd[batch]'") from None
    check_output_dir(config)
    lock = FolderLock(out_root)
    try:
        return _run_batch(args, plan, out_root)
    finally:
        lock.release()


def _check_arguments(args: argparse.Namespace) -> None:
    if args.workers is not None and args.workers < 1:
        raise _usage_error(f"--workers must be at least 1, got {args.workers}")
    if args.scheduler:
        for flag, value in (("--workers", args.workers), ("--memory-limit", args.memory_limit),
                            ("--dashboard", args.dashboard)):
            if value is not None:
                raise _usage_error(f"{flag} applies to the local cluster; an existing "
                                   "cluster (--scheduler) has its own workers and dashboard")
    if args.memory_limit is not None:
        _parse_bytes(args.memory_limit, "--memory-limit")


def _parse_bytes(text: str, flag: str) -> int:
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kmgt]i?)?b?\s*", str(text), re.IGNORECASE)
    if not match:
        raise _usage_error(f"{flag} {text!r}: expected a size such as 4GiB, 1500MB or 2000000000")
    number, unit = float(match.group(1)), (match.group(2) or "").lower()
    factor = {"": 1, "k": 1e3, "m": 1e6, "g": 1e9, "t": 1e12,
              "ki": 2**10, "mi": 2**20, "gi": 2**30, "ti": 2**40}[unit]
    value = int(number * factor)
    if value < 256 * 2**20:
        raise _usage_error(f"{flag} {text!r}: a worker needs at least 256 MiB")
    return value


# -- settings ---------------------------------------------------------------------------------

def _defaults_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The command line's settings, as a manifest row's would be (None: not given)."""
    return {"mode": args.mode, "preset": args.preset, "halo": args.halo,
            "focus_dpt": args.focus_dpt, "focus_m": args.focus_m, "focus_slice": args.focus_slice,
            "f_number": args.f_number, "k": args.k, "focal_length_mm": args.focal_length_mm,
            "f_number_stack": args.f_number_stack, "pixel_pitch_mm": args.pixel_pitch_mm,
            "lens_positions_dpt": None, "glob": args.glob}


def _finite(value: Any, where: str, column: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise _usage_error(f"{where}, column {column}: {value!r} is not a number") from None
    if math.isnan(number):
        raise _usage_error(f"{where}, column {column}: NaN is not a value")
    return number


def _cell(raw: dict[str, Any], column: str, where: str) -> Any:
    """One manifest value, typed, or None when empty."""
    value = raw.get(column)
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    if isinstance(value, str):
        value = value.strip()
    if column in ("stack", "name", "glob", "mode", "preset"):
        if not isinstance(value, str):
            raise _usage_error(f"{where}, column {column}: expected text, got {value!r}")
        return value
    if column == "halo":
        if isinstance(value, bool):
            return "on" if value else "off"
        text = str(value).lower()
        if text in ("on", "true", "yes", "1"):
            return "on"
        if text in ("off", "false", "no", "0"):
            return "off"
        raise _usage_error(f"{where}, column halo: {value!r} is not on or off")
    if column == "lens_positions_dpt":
        items = value if isinstance(value, list) else str(value).replace(" ", "").split(",")
        return [_finite(v, where, column) for v in items if v != ""]
    if isinstance(value, bool):
        raise _usage_error(f"{where}, column {column}: expected a number, got {value!r}")
    return _finite(value, where, column)


def resolve_settings(row: dict[str, Any], defaults: dict[str, Any], config, where: str,
                     columns: dict[str, str] | None = None) -> dict[str, Any]:
    """One stack's settings: the row's values over the command line's over the configuration,
    checked. ``where`` names the row and ``columns`` how a setting is named there (a column or
    a flag) for the messages. Returns plain data (JSON): mode, preset, halo, focus_dpt,
    focus_slice, f_number, k and ``read`` (the optics for :func:`read_stack`)."""
    from focusd.pipeline.errors import StackError
    from focusd.pipeline.process import PRESETS, check_reduced_request

    names = columns or {c: f"column {c}" for c in MANIFEST_COLUMNS}

    def pick(group: tuple[str, ...]) -> dict[str, Any]:
        own = {c: row[c] for c in group if row.get(c) is not None}
        if len(own) > 1:
            given = " and ".join(names[c] for c in own)
            raise _usage_error(f"{where}: {given} are alternatives; give one")
        return own or {c: defaults[c] for c in group if defaults.get(c) is not None}

    mode = row.get("mode") or defaults.get("mode") or "allfocus"
    if mode not in ("allfocus", "reduced"):
        raise _usage_error(f"{where}, {names['mode']}: {mode!r} is not allfocus or reduced "
                           "(freeform needs a map per stack: use focusd composite)")
    preset = row.get("preset") or defaults.get("preset") or config.processing.preset
    if preset not in PRESETS:
        raise _usage_error(f"{where}, {names['preset']}: {preset!r} is not one of "
                           f"{', '.join(PRESETS)}")
    halo = row.get("halo") or defaults.get("halo")
    out: dict[str, Any] = {
        "mode": mode, "preset": preset,
        "halo": config.processing.halo if halo is None else halo == "on",
        "focus_dpt": None, "focus_slice": None, "f_number": None, "k": None,
    }
    own = [c for c in (*_FOCUS, *_APERTURE) if row.get(c) is not None]
    if mode == "allfocus":
        if own:
            raise _usage_error(f"{where}: {names[own[0]]} applies to mode reduced only")
    else:
        focus, aperture = pick(_FOCUS), pick(_APERTURE)
        if not focus:
            raise _usage_error(f"{where}: mode reduced needs a focus ({names['focus_dpt']}, "
                               f"{names['focus_m']} or {names['focus_slice']})")
        if not aperture:
            raise _usage_error(f"{where}: mode reduced needs {names['f_number']} (the virtual "
                               f"camera's) or {names['k']} (flip factor)")
        (fkey, fvalue), = focus.items()
        if fkey == "focus_m":
            if not fvalue > 0:
                raise _usage_error(f"{where}, {names['focus_m']}: must be > 0 metres (or inf), "
                                   f"got {fvalue:g}")
            out["focus_dpt"] = 0.0 if math.isinf(fvalue) else 1.0 / fvalue
        elif not (math.isfinite(fvalue) and fvalue >= 0):
            raise _usage_error(f"{where}, {names[fkey]}: must be a finite number >= 0, got "
                               f"{fvalue:g}")
        else:
            out["focus_dpt" if fkey == "focus_dpt" else "focus_slice"] = fvalue
        (akey, avalue), = aperture.items()
        try:
            check_reduced_request(**({"f_number_virtual": avalue} if akey == "f_number"
                                     else {"k": avalue}))
        except StackError as exc:
            raise _usage_error(f"{where}, {names[akey]}: "
                               f"{str(exc).replace('f_number_virtual', 'f_number')}") from None
        out[akey] = avalue
    read: dict[str, Any] = {}
    for column, key in (("focal_length_mm", "focal_length_mm"), ("f_number_stack", "f_number"),
                        ("pixel_pitch_mm", "pixel_pitch_mm")):
        value = row.get(column) if row.get(column) is not None else defaults.get(column)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise _usage_error(f"{where}, {names[column]}: must be a number > 0, got {value:g}")
        read[key] = value
    read["lens_positions_dpt"] = row.get("lens_positions_dpt")
    read["glob"] = row.get("glob") or defaults.get("glob")
    out["read"] = read
    return out


_FLAG_NAMES = {c: "--" + c.replace("_", "-") for c in MANIFEST_COLUMNS}
_CMDLINE = "the command line"


def processing_spec(settings: dict[str, Any], config):
    """The :class:`ProcessingSpec` of one stack's settings under ``config``."""
    import dataclasses

    from focusd.daemon.worker import ProcessingSpec

    spec = ProcessingSpec.from_config(config)
    reduced = spec.reduced
    if settings["mode"] == "reduced":
        request = {"name": DOF_NAME, "focus_dpt": settings["focus_dpt"],
                   "f_number": settings["f_number"], "k": settings["k"]}
        if settings["focus_slice"] is not None:
            request["focus_index"] = settings["focus_slice"]
        reduced = (*reduced, request)
    return dataclasses.replace(spec, preset=settings["preset"], halo=settings["halo"],
                               reduced=reduced)


# -- inputs -----------------------------------------------------------------------------------

def _natural(name: str) -> list[Any]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def is_stack_folder(path: Path) -> bool:
    """A recorded stack (``stack.json``) or a folder of images that is not a job folder."""
    from focusd.pipeline.io import IMAGE_EXTENSIONS
    from focusd.pipeline.stack import STACK_JSON

    if os.path.lexists(path / STACK_JSON):
        return True
    if (path / "job.json").exists():
        return False
    try:
        with os.scandir(path) as entries:
            return any(not e.name.startswith(".") and e.is_file()
                       and os.path.splitext(e.name)[1].lower() in IMAGE_EXTENSIONS
                       for e in entries)
    except OSError:
        return False


def find_stacks(path: Path, skip: Path) -> list[Path]:
    """The stacks ``path`` names: itself (a stack folder, ``stack.json``, a file, or a folder
    holding no stack at all, which then fails as a stack does), or the stack folders below it:
    the recorded ones (``stack.json``) when there are any, else the folders of images."""
    from focusd.pipeline.stack import STACK_JSON

    if path.is_file() and path.name == STACK_JSON:
        return [path.parent]
    if not path.is_dir() or is_stack_folder(path):
        return [path]
    recorded: list[Path] = []
    plain: list[Path] = []
    seen: set[Path] = set()
    skip_real = skip.resolve()

    def walk(folder: Path) -> None:
        real = folder.resolve()
        if real in seen or real == skip_real:
            return
        seen.add(real)
        try:
            with os.scandir(folder) as entries:
                subs = sorted((e.name for e in entries if e.is_dir() and not e.name.startswith(".")),
                              key=_natural)
        except OSError:
            return
        for name in subs:
            sub = folder / name
            if sub.resolve() == skip_real:
                continue
            if is_stack_folder(sub):
                (recorded if os.path.lexists(sub / STACK_JSON) else plain).append(sub)
            else:
                walk(sub)

    walk(path)
    # recorded stacks first: beside one, a folder of images is its ground truth or a preview
    # (focusd simulate's truth/), not a stack; a tree of plain folders gives those
    return recorded or plain or [path]


def output_name(path: Path) -> str:
    """The stack's folder name under OUTDIR: stable from its real path (see the module text)."""
    real = path.resolve()
    label = real.name
    if label.lower() in ("stack", "stack.json") and real.parent.name:
        label = f"{real.parent.name}-{label}"
    label = re.sub(r"[^A-Za-z0-9._-]+", "_", label).lstrip("._-")[:60] or "stack"
    digest = hashlib.sha1(os.fsencode(str(real))).hexdigest()[:8]
    return f"{label}-{digest}"


def input_fingerprint(path: Path) -> str:
    """Names, sizes and modification times of the stack's files: a rerun recomputes a stack
    whose files changed."""
    h = hashlib.sha1()
    try:
        if path.is_dir():
            with os.scandir(path) as it:
                entries = sorted((e for e in it if not e.name.startswith(".") and e.is_file()),
                                 key=lambda e: e.name)
            for e in entries:
                st = e.stat()
                h.update(f"{e.name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode(errors="replace"))
        else:
            st = path.stat()
            h.update(f"{path.name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode(errors="replace"))
    except OSError as exc:
        h.update(f"unreadable: {exc}".encode(errors="replace"))
    return h.hexdigest()[:16]


def _expand(text: str, base: Path, out_root: Path) -> tuple[list[Path], str | None]:
    """The stacks an argument or a manifest cell names, or an error when it names none."""
    path = Path(os.path.expanduser(text))
    if not path.is_absolute():
        path = base / path
    if _GLOB_CHARS.search(text) and not os.path.lexists(path):
        pattern = os.path.expanduser(text)
        if not os.path.isabs(pattern):  # the base folder's own name is no pattern
            pattern = os.path.join(globbing.escape(str(base)), pattern)
        matches = sorted(globbing.glob(pattern, recursive=True), key=_natural)
        if not matches:
            return [], f"{text}: matches nothing"
        stacks: list[Path] = []
        for match in matches:
            stacks.extend(find_stacks(Path(match), out_root))
        return stacks, None
    if not os.path.lexists(path):
        return [path], f"{path}: no such stack (folder or stack.json)"
    return find_stacks(path, out_root), None


def load_manifest(path: str) -> list[tuple[str, dict[str, Any]]]:
    """The manifest's rows, typed: ``[(where, row)]``; UsageError naming the row and column."""
    from focusd.pipeline.io import loads_json

    where_file = str(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise _usage_error(f"--manifest {where_file}: cannot read it ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise _usage_error(f"--manifest {where_file}: not UTF-8 text ({exc.reason} at byte "
                           f"{exc.start})") from None
    raw_rows: list[tuple[str, dict[str, Any]]] = []
    if path.lower().endswith(".json"):
        try:
            doc = loads_json(text)
        except ValueError as exc:
            raise _usage_error(f"{where_file}: not valid JSON ({exc})") from None
        if isinstance(doc, dict) and isinstance(doc.get("stacks"), list):
            items, label = doc["stacks"], "stacks"
        elif isinstance(doc, list):
            items, label = doc, ""
        else:
            raise _usage_error(f"{where_file}: expected a list of objects, or "
                               '{"stacks": [...]}')
        for i, item in enumerate(items):
            where = f"{where_file}: {label}[{i}]" if label else f"{where_file}: entry [{i}]"
            if not isinstance(item, dict):
                raise _usage_error(f"{where}: expected an object with a \"stack\" key, got "
                                   f"{type(item).__name__}")
            raw_rows.append((where, item))
    elif path.lower().endswith(".csv"):
        reader = csv.DictReader(io.StringIO(text, newline=""))
        header = reader.fieldnames or []
        if not header:
            raise _usage_error(f"{where_file}: empty; the first line names the columns "
                               "(stack, mode, preset, ...)")
        try:
            for row in reader:
                where = f"{where_file} line {reader.line_num}"
                if None in row:
                    raise _usage_error(f"{where}: more cells than the {len(header)} columns "
                                       "of the header")
                if all(v is None or not str(v).strip() for v in row.values()):
                    continue
                raw_rows.append((where, row))
        except csv.Error as exc:
            raise _usage_error(f"{where_file} line {reader.line_num}: {exc}") from None
    else:
        raise _usage_error(f"--manifest {where_file}: name a .csv or .json file")
    rows = []
    for where, raw in raw_rows:
        clean: dict[str, Any] = {}
        for key in raw:
            column = str(key).strip().lower().replace("-", "_")
            if column not in MANIFEST_COLUMNS:
                from focusd.daemon.config import _suggest

                raise _usage_error(f"{where}, column {key!r}: unknown column; "
                                   f"{_suggest(column, MANIFEST_COLUMNS)}")
            clean[column] = raw[key]
        row = {c: _cell(clean, c, where) for c in MANIFEST_COLUMNS}
        if row["stack"] is None:
            raise _usage_error(f"{where}, column stack: empty; every row names a stack")
        rows.append((where, row))
    if not rows:
        raise _usage_error(f"{where_file}: lists no stacks")
    return rows


def build_plan(stacks: list[str], manifest: str | None, defaults: dict[str, Any], config,
               out_root: Path) -> list[dict[str, Any]]:
    """Every stack to account for, in input order: ``stack`` (absolute path), ``name``,
    ``settings``, ``spec``, ``where`` (the argument or manifest row) and ``error`` (set when
    the input named no stack). Raises UsageError for a bad manifest or clashing outputs."""
    import dataclasses

    sources: list[tuple[str, dict[str, Any], Path, dict[str, str]]] = []
    flags = dict(_FLAG_NAMES, stack="STACK", f_number_stack="--f-number-stack")
    for i, text in enumerate(stacks, 1):
        sources.append((f"STACK argument {i} ({text})", {"stack": text}, Path.cwd(), flags))
    if manifest:
        base = Path(manifest).expanduser().absolute().parent
        columns = {c: f"column {c}" for c in MANIFEST_COLUMNS}
        for where, row in load_manifest(manifest):
            sources.append((where, row, base, columns))
    if any(v is not None for k, v in defaults.items() if k in (*_FOCUS, *_APERTURE)) \
            and defaults.get("mode") != "reduced" and not manifest:
        raise _usage_error("--focus-dpt/--focus-m/--focus-slice/--f-number/--k apply to "
                           "--mode reduced only")
    plan: list[dict[str, Any]] = []
    by_name: dict[str, dict[str, Any]] = {}
    for where, row, base, names in sources:
        # a STACK argument's settings are the flags': their mistakes are the command line's
        try:
            settings = resolve_settings(row, defaults, config,
                                        _CMDLINE if names is flags else where, names)
        except ValueError as exc:
            text = str(exc)
            if text.startswith(_CMDLINE):
                raise _usage_error(text[len(_CMDLINE) + 2:]) from None
            raise
        spec = processing_spec(settings, config)
        if settings["mode"] == "reduced" and sum(p["name"] == DOF_NAME for p in spec.reduced) > 1:
            raise _usage_error(f"[processing] reduced already has an output named {DOF_NAME!r}, "
                               "which --mode reduced writes; rename it")
        found, error = _expand(row["stack"], base, out_root)
        if not found:
            plan.append({"stack": row["stack"], "name": "", "where": where, "settings": settings,
                         "spec": spec, "error": error})
            continue
        if row.get("name") is not None and len(found) > 1:
            raise _usage_error(f"{where}, column name: the row names {len(found)} stacks; a "
                               "name fits one stack only")
        for path in found:
            name = row.get("name") or output_name(path)
            if not _NAME_RE.match(name) or name in (RESULTS_CSV, RESULTS_PARQUET):
                raise _usage_error(f"{where}, column name: {name!r} is not a usable folder name "
                                   "(letters, digits, '.', '-', '_'; not results.*)")
            entry = {"stack": str(path), "name": name, "where": where, "settings": settings,
                     "spec": spec, "error": error}
            other = by_name.get(name)
            if other is not None:
                if Path(other["stack"]).resolve() == path.resolve() and \
                        other["settings"] == settings:
                    continue  # the same stack named twice: once is enough
                if Path(other["stack"]).resolve() == path.resolve():
                    raise _usage_error(
                        f"{where}: the same stack as {other['where']} ({name}) with other "
                        "settings; give one of them its own name (manifest column name)")
                raise _usage_error(f"{where}: the same output folder as {other['where']} "
                                   f"({name}) for another stack; give each its own name")
            by_name[name] = entry
            plan.append(entry)
    for entry in plan:
        entry["spec_json"] = json.loads(json.dumps(dataclasses.asdict(entry["spec"])))
    return plan


# -- memory -----------------------------------------------------------------------------------

def estimate_bytes(path: Path, settings: dict[str, Any]) -> int | None:
    """Memory processing the stack at ``path`` needs (its frames plus the pipeline's working
    memory, :func:`focusd.pipeline.process.working_memory_bytes`, with the slices' selection
    luminance when the stack's optics put it in that regime), from the stack's
    ``stack.json`` and first frame's header; None when they cannot be read (the stack then
    fails in its worker with the reason)."""
    import numpy as np

    from focusd.pipeline.io import loads_json, read_image_header
    from focusd.pipeline.prepare import selection_regime
    from focusd.pipeline.process import PRESETS, working_memory_bytes
    from focusd.pipeline.stack import STACK_JSON, _frames_in_folder

    in_regime = False
    try:
        if path.is_dir() and (path / STACK_JSON).is_file():
            doc = loads_json((path / STACK_JSON).read_text())
            frames = doc["frames"]
            count, first = len(frames), path / frames[0]["file"]
            camera = doc.get("camera") or {}
            positions = [f.get("lens_position_dpt") for f in frames]
            in_regime = None not in positions and selection_regime(
                positions, camera.get("focal_length_mm"), camera.get("f_number"),
                camera.get("pixel_pitch_mm"))
        elif path.is_dir():
            files, _notes = _frames_in_folder(path, settings["read"].get("glob"))
            count, first = len(files), files[0]
        else:
            return None
        h, w, c, dtype, _meta = read_image_header(first)
    except Exception:  # noqa: BLE001 - any unreadable stack: its worker reports why
        return None
    shape = (count, h, w, c)
    stack_bytes = count * h * w * c * np.dtype(dtype).itemsize
    depth_scale = float(PRESETS[settings["preset"]]["depth_scale"])
    return int(stack_bytes + working_memory_bytes(shape, dtype, aligned_copy=False,
                                                  depth_scale=depth_scale,
                                                  selection_luminance=in_regime))


def size_local_cluster(largest_bytes: int, todo: int, cores: int, available_bytes: int | None,
                       *, workers: int | None = None,
                       memory_limit: int | None = None) -> tuple[int, int, list[str]]:
    """Workers and memory limit per worker of the local cluster, and notes for the user.

    Each worker may use ``max(1.5 x (largest stack's need + worker's own), 1 GiB)``; as many
    workers as cores and stacks to do, no more than fit ``available_bytes``; at least one.
    ``workers``/``memory_limit`` (the flags) override."""
    notes: list[str] = []
    limit = memory_limit or max(int(MEMORY_HEADROOM * (largest_bytes + WORKER_BASE_BYTES)),
                                MIN_WORKER_BYTES)
    if workers is not None:
        count = workers
        if available_bytes is not None and count * limit > available_bytes:
            notes.append(f"{count} workers x {limit / 2**30:.1f} GiB exceed the "
                         f"{available_bytes / 2**30:.1f} GiB available; workers may be killed "
                         "for memory")
        return count, limit, notes
    count = max(1, min(cores, todo))
    if available_bytes is not None:
        fit = int(available_bytes // limit)
        if fit < 1:
            notes.append(f"the largest stack needs about {largest_bytes / 2**30:.1f} GiB but "
                         f"{available_bytes / 2**30:.1f} GiB are available: one worker; stacks "
                         "too large for it fail with the pipeline's memory error")
            count = 1
        elif fit < count:
            notes.append(f"{fit} of {count} workers fit the {available_bytes / 2**30:.1f} GiB "
                         f"available at {limit / 2**30:.1f} GiB each")
            count = fit
    return count, limit, notes


def _size(nbytes: int) -> str:
    return f"{nbytes / 2**30:.1f} GiB" if nbytes >= 2**30 else f"{nbytes / 2**20:.0f} MiB"


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


# -- in the worker ----------------------------------------------------------------------------

def _reset_peak_rss() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")  # reset the high-water mark (VmHWM) to the current resident size
        return True
    except OSError:
        return False


def _peak_rss_bytes(reset: bool) -> int | None:
    if reset:
        try:
            with open("/proc/self/status") as fh:
                for line in fh:
                    if line.startswith("VmHWM:"):
                        return int(line.split()[1]) * 1024
        except (OSError, ValueError, IndexError):
            pass
    try:
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak if sys.platform == "darwin" else peak * 1024
    except (ImportError, OSError):
        return None


def _worker_label() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        import socket

        return f"{socket.gethostname()}:{os.getpid()}"


_STORES: dict[str, Any] = {}


def _store(root: str):
    from focusd.daemon.outputs import JobStore

    store = _STORES.get(root)
    if store is None:
        store = _STORES[root] = JobStore(root)
    return store


def _mb(nbytes: int | None) -> float | None:
    return None if nbytes is None else round(nbytes / 2**20, 1)


def _stage_times(result: dict[str, Any], read_s: float) -> dict[str, float | None]:
    stages = result.get("timings_s", {})
    pipeline = result.get("pipeline_timings_s") or {}

    def total(*keys: str) -> float | None:
        found = [float(pipeline[k]) for k in keys if isinstance(pipeline.get(k), int | float)]
        return round(sum(found), 4) if found else None

    reduced = [v for k, v in stages.items() if k.startswith("reduced_")]
    write = [stages[k] for k in ("write_allfocus", "save_stack") if k in stages]
    return {"read_s": round(read_s, 4), "prepare_s": stages.get("prepare"),
            "align_s": total("align", "warp"), "depth_s": total("depth", "blur_estimate"),
            "halo_s": total("halo"), "allfocus_s": stages.get("composite_allfocus"),
            "write_s": round(sum(write), 4) if write else None,
            "reduced_s": round(sum(reduced), 4) if reduced else None}


def _one_line(exc: BaseException, building: Path | None = None, target: Path | None = None) -> str:
    text = str(exc) if isinstance(exc, FocusdError) else f"{type(exc).__name__}: {exc}"
    if building is not None and target is not None:
        text = text.replace(str(building), str(target))
    return " ".join(text.split()) or type(exc).__name__


def batch_one(task: dict[str, Any]) -> dict[str, Any]:
    """Process one stack into ``OUTDIR/NAME`` (runs on a Dask worker; module-level, so a worker
    needs only focusd). Returns the stack's results row; failures are in the row, not raised.
    """
    import dataclasses

    from focusd.daemon.outputs import OutputError
    from focusd.daemon.worker import _version, process_stack
    from focusd.pipeline.io import to_jsonable
    from focusd.pipeline.stack import describe_stack, read_stack

    started = time.perf_counter()
    reset = _reset_peak_rss()
    root, name = Path(task["out_root"]), task["name"]
    target = root / name
    settings = task["settings"]
    row: dict[str, Any] = {c: None for c in COLUMNS}
    row.update(stack=task["stack"], output=name, status="failed",
               estimated_mb=_mb(task.get("estimate")), worker=_worker_label(),
               **{c: settings.get(c) for c in SETTING_COLUMNS})
    row["halo"] = _halo_text(settings["halo"])
    building: Path | None = None
    stack = None
    try:
        store = _store(str(root))
        building = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".tmp", dir=root))
        t0 = time.perf_counter()
        stack = read_stack(task["stack"], **settings["read"])
        read_s = time.perf_counter() - t0
        z, h, w, _c = stack.shape
        row.update(slices=z, width=w, height=h)
        description = to_jsonable(describe_stack(stack))
        camera = stack.camera.to_json()
        result = process_stack(stack, building, task["spec"], job_id=name)
        stack = None
        row.update(_stage_times(result, read_s))
        effective = result.get("settings") or {}
        if isinstance(effective.get("halo"), bool):
            row["halo"] = _halo_text(effective["halo"])
        row["peak_rss_mb"] = _mb(_peak_rss_bytes(reset))
        row["status"] = "ok"
        row["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        row["total_s"] = round(time.perf_counter() - started, 4)
        doc = {"job": name, "trigger": "batch", "source": task["stack"], "status": "ok",
               "created": row["finished"], "processing": dataclasses.asdict(task["spec"]),
               "errors": [], "focusd_version": _version(), "stack": description,
               "camera": camera, "files": result["files"],
               "pipeline": {"settings": result.get("settings"),
                            "reference_index": result.get("reference_index"),
                            "timings_s": result.get("pipeline_timings_s")},
               "timings_s": {k: row[k] for k in STAGE_COLUMNS if row[k] is not None},
               "batch": {"settings": task["key"], "input": task["input"], "row": dict(row)}}
        t1 = time.perf_counter()
        _commit(store, building, name, doc)
        building = None
        row["commit_s"] = round(time.perf_counter() - t1, 4)
    except Exception as exc:  # noqa: BLE001 - one bad stack must not stop the others
        row["status"] = "failed"
        row["error"] = _one_line(exc, building, target)
        if isinstance(exc, OutputError):
            row["error"] = _one_line(exc)
    finally:
        stack = None
        if building is not None:
            shutil.rmtree(building, ignore_errors=True)
    if row["status"] == "failed":
        row["peak_rss_mb"] = _mb(_peak_rss_bytes(reset))
        row["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    row["total_s"] = round(time.perf_counter() - started, 4)
    return row


def _commit(store, building: Path, name: str, doc: dict[str, Any]) -> None:
    """The daemon's atomic commit under ``name``; an older folder of that name is moved aside
    first and removed once the new one is in place (put back if the commit fails)."""
    target = store.root / name
    old = store.root / f".deleting-{name}"
    if os.path.lexists(target):
        shutil.rmtree(old, ignore_errors=True)
        os.rename(target, old)
    try:
        store.commit(building, name, doc)
    except BaseException:
        if os.path.lexists(old) and not os.path.lexists(target):
            os.rename(old, target)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _halo_text(value: Any) -> str | None:
    return None if value is None else "on" if value else "off"


def _worker_info() -> dict[str, str]:
    """What a worker runs (checked before the batch: a worker without focusd fails it)."""
    import platform

    from focusd.daemon import __version__

    return {"focusd": __version__, "python": platform.python_version()}


def _executing_keys(dask_worker) -> list[str]:
    """Keys a worker is running now (``client.run``)."""
    return [str(ts.key) for ts in getattr(dask_worker.state, "executing", ())]


def _local_worker_plugin():
    """A Dask worker plugin for the local cluster, whose workers the command starts and stops
    itself. Its workers ignore the terminal's Ctrl-C (SIGINT reaches the whole process group;
    the command stops them), and say nothing once they are closing: a broken scheduler
    connection is then the stop the command asked for, yet a heartbeat in flight logged it as
    an error with a traceback. Made on first use, as this module's ``LocalWorker`` (a worker
    unpickles it by that name, and a restarted worker gets it too), so that importing the
    module does not import Dask."""
    import logging

    from distributed.diagnostics.plugin import WorkerPlugin

    class LocalWorker(WorkerPlugin):
        name = "focusd-batch-local-worker"

        def setup(self, worker) -> None:
            import threading

            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, signal.SIG_IGN)
            quiet = _quiet_once_closing(worker)
            for handler in logging.getLogger("distributed").handlers:
                handler.addFilter(quiet)

    LocalWorker.__module__ = __name__
    LocalWorker.__qualname__ = "LocalWorker"
    return LocalWorker


def _quiet_once_closing(worker):
    """A logging filter that passes a worker's records until the worker starts closing."""
    from distributed.core import Status

    closing = {Status.closing, Status.closing_gracefully, Status.closed}
    return lambda record: worker.status not in closing


def __getattr__(name: str) -> Any:
    if name == "LocalWorker":
        cls = globals().get(name)
        if cls is None:
            cls = globals()[name] = _local_worker_plugin()
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# -- the results table ------------------------------------------------------------------------

class ResultsTable:
    """``results.csv`` (and ``results.parquet``): earlier runs' rows of other stacks, then this
    run's in input order; rewritten atomically, at most every :data:`TABLE_INTERVAL_S`."""

    def __init__(self, root: Path, order: list[str]):
        self.root = root
        self.order = order
        self.rows: dict[str, dict[str, Any]] = {}
        self.previous = read_results(root / RESULTS_CSV)
        self._written = -math.inf
        self._dirty = False
        try:
            import pyarrow  # noqa: F401
            import pyarrow.parquet  # noqa: F401

            self.parquet = True
        except ImportError:
            self.parquet = False

    def earlier(self, key: str) -> dict[str, Any] | None:
        return self.previous.get(key)

    def set(self, key: str, row: dict[str, Any]) -> None:
        self.rows[key] = row
        self._dirty = True

    def counts(self) -> dict[str, int]:
        counts = {"ok": 0, "failed": 0, "skipped": 0}
        for row in self.rows.values():
            counts[row["status"]] = counts.get(row["status"], 0) + 1
        return counts

    def all_rows(self) -> list[dict[str, Any]]:
        # a stack of this run not done yet (interrupted) keeps its earlier row, if any: its
        # earlier folder stays until a new one replaces it
        mine = set(self.order)
        rows = [row for key, row in self.previous.items() if key not in mine]
        rows.extend(self.rows.get(key) or self.previous[key] for key in self.order
                    if key in self.rows or key in self.previous)
        return rows

    def write(self, *, force: bool = False) -> None:
        if not self._dirty and not force:
            return
        if not force and time.monotonic() - self._written < TABLE_INTERVAL_S:
            return
        from focusd.pipeline.io import write_bytes_atomic

        rows = self.all_rows()
        buffer = io.StringIO(newline="")
        writer = csv.DictWriter(buffer, fieldnames=COLUMNS, extrasaction="ignore",
                                lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({c: "" if row.get(c) is None else row[c] for c in COLUMNS})
        write_bytes_atomic(self.root / RESULTS_CSV, buffer.getvalue().encode())
        if self.parquet:
            write_bytes_atomic(self.root / RESULTS_PARQUET, _parquet_bytes(rows))
        self._written = time.monotonic()
        self._dirty = False


def _typed(column: str, value: Any) -> Any:
    if value is None or value == "":
        return None
    try:
        if column in _FLOAT_COLUMNS:
            return float(value)
        if column in _INT_COLUMNS:
            return int(float(value))
    except (TypeError, ValueError):
        return None
    return str(value)


def read_results(path: Path) -> dict[str, dict[str, Any]]:
    """An earlier ``results.csv``'s rows by key (output folder, or stack for an input that
    named none), typed; {} when absent or unreadable (it is rewritten)."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return {}
    rows: dict[str, dict[str, Any]] = {}
    try:
        for raw in csv.DictReader(io.StringIO(text, newline="")):
            row = {c: _typed(c, raw.get(c)) for c in COLUMNS}
            if row["stack"] is None or row["status"] not in ("ok", "failed", "skipped"):
                continue
            rows[row["output"] or f"stack:{row['stack']}"] = row
    except csv.Error:
        return {}
    return rows


def _parquet_bytes(rows: list[dict[str, Any]]) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    fields = [pa.field(c, pa.float64() if c in _FLOAT_COLUMNS else
                       pa.int64() if c in _INT_COLUMNS else pa.string()) for c in COLUMNS]
    schema = pa.schema(fields)
    table = pa.Table.from_pylist([{c: _typed(c, row.get(c)) for c in COLUMNS} for row in rows],
                                 schema=schema)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return sink.getvalue().to_pybytes()


# -- the batch --------------------------------------------------------------------------------

def _key(entry: dict[str, Any]) -> str:
    return entry["name"] or f"stack:{entry['stack']}"


def _resume_state(entry: dict[str, Any], root: Path, force: bool) -> str:
    """Why the stack is processed ("new", "partial", "failed", "settings", "input", "force"),
    or "complete" (skipped)."""
    from focusd.pipeline.io import loads_json

    folder = root / entry["name"]
    if not folder.is_dir():
        return "new"
    try:
        doc = loads_json((folder / "job.json").read_text())
    except (OSError, ValueError):
        return "partial"
    if not isinstance(doc, dict):
        return "partial"
    batch = doc.get("batch")
    if doc.get("status") != "ok" or not isinstance(batch, dict):
        return "failed"
    if batch.get("settings") != entry["key"]:
        return "settings"
    if batch.get("input") != entry["input"]:
        return "input"
    if force:
        return "force"
    entry["done_row"] = batch.get("row")
    return "complete"


def _remove_leftovers(root: Path) -> list[str]:
    """Temporary folders (``.NAME.*.tmp``, ``.deleting-NAME``) and table files left by an
    interrupted run."""
    from focusd.daemon.outputs import JobStore

    removed = JobStore(root).clean_stale()
    for pattern in (f".{RESULTS_CSV}.*.tmp", f".{RESULTS_PARQUET}.*.tmp"):
        for stray in root.glob(pattern):
            with contextlib.suppress(OSError):
                stray.unlink()
    return removed


def _skipped_row(entry: dict[str, Any], table: ResultsTable) -> dict[str, Any]:
    earlier = table.earlier(entry["name"])
    source = earlier if earlier and earlier.get("status") in ("ok", "skipped") else \
        entry.get("done_row") or {}
    row = {c: source.get(c) for c in COLUMNS}
    row.update(stack=entry["stack"], output=entry["name"], status="skipped", error=None)
    return row


def _failed_row(entry: dict[str, Any], error: str) -> dict[str, Any]:
    row: dict[str, Any] = {c: None for c in COLUMNS}
    settings = entry["settings"]
    row.update(stack=entry["stack"], output=entry["name"] or None, status="failed",
               error=error, **{c: settings.get(c) for c in SETTING_COLUMNS},
               finished=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    row["halo"] = _halo_text(settings["halo"])
    return row


def _report_line(row: dict[str, Any]) -> str:
    secs = row.get("total_s")
    peak = row.get("peak_rss_mb")
    extra = ", ".join(x for x in (f"{secs:.2f} s" if secs is not None else "",
                                  f"{peak:.0f} MB" if peak is not None else "") if x)
    line = f"{row['status']:7s} {row.get('output') or '-'}  ({row['stack']}"
    line += f", {extra})" if extra else ")"
    if row.get("error"):
        line += f": {row['error']}"
    return line


def _run_batch(args: argparse.Namespace, plan: list[dict[str, Any]], root: Path) -> int:
    from focusd.daemon.commands.progress import Progress

    started = time.perf_counter()
    removed = _remove_leftovers(root)
    table = ResultsTable(root, [_key(e) for e in plan])
    todo: list[dict[str, Any]] = []
    reasons: dict[str, int] = {}
    for entry in plan:
        if entry["error"]:
            table.set(_key(entry), _failed_row(entry, entry["error"]))
            continue
        entry["key"] = {"settings": entry["settings"], "spec": entry["spec_json"]}
        entry["key"] = json.loads(json.dumps(entry["key"]))
        entry["input"] = input_fingerprint(Path(entry["stack"]))
        state = _resume_state(entry, root, args.force)
        reasons[state] = reasons.get(state, 0) + 1
        if state == "complete":
            table.set(_key(entry), _skipped_row(entry, table))
        else:
            todo.append(entry)
    progress = Progress("focusd batch", quiet=args.quiet)
    say = progress.write
    counts = table.counts()
    parts = [f"{len(plan)} stack{'s' if len(plan) != 1 else ''}", f"{len(todo)} to process"]
    if counts["skipped"]:
        parts.append(f"{counts['skipped']} complete (skipped; --force recomputes)")
    if counts["failed"]:
        parts.append(f"{counts['failed']} not found")
    again = {k: v for k, v in reasons.items() if k in ("partial", "failed", "settings", "input")}
    if again:
        words = {"partial": "incomplete", "failed": "failed before", "settings": "settings changed",
                 "input": "stack changed"}
        parts.append("recomputed: " + ", ".join(f"{v} {words[k]}" for k, v in again.items()))
    if removed:
        parts.append(f"{len(removed)} temporary folder{'s' if len(removed) != 1 else ''} of an "
                     "interrupted run removed")
    say("focusd batch: " + "; ".join(parts))
    interrupted = False
    try:
        if todo:
            interrupted = _process(args, todo, root, table, progress)
    finally:
        progress.close()
        table.write(force=True)
    counts = table.counts()
    seconds = time.perf_counter() - started
    summary = (f"{counts['ok']} ok, {counts['failed']} failed, {counts['skipped']} skipped in "
               f"{seconds:.1f} s; results in {root / RESULTS_CSV}"
               + (f" (and {RESULTS_PARQUET})" if table.parquet else ""))
    if interrupted:
        left = len(plan) - sum(counts.values())
        print(f"focusd batch: interrupted: {summary}; {left} stack{'s' if left != 1 else ''} "
              "not done (run the same command again to finish)", file=sys.stderr, flush=True)
        return 130
    print(f"focusd batch: {summary}", flush=True)
    return 1 if counts["failed"] else 0


@contextlib.contextmanager
def _sigint_ignored():
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread (a test calling run in a thread)
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _dashboard_address(args) -> str | None:
    text = "127.0.0.1:8787" if args.dashboard is None else str(args.dashboard).strip()
    return None if text.lower() in ("none", "off", "") else text


def _start_local(args, largest: int, todo: int, say):
    import logging
    import warnings

    import dask.config
    from distributed import Client, LocalCluster

    from focusd.pipeline.stack import available_memory_bytes

    memory_limit = _parse_bytes(args.memory_limit, "--memory-limit") if args.memory_limit else None
    count, limit, notes = size_local_cluster(largest, todo, _cores(), available_memory_bytes(),
                                             workers=args.workers, memory_limit=memory_limit)
    for note in notes:
        say(f"focusd batch: {note}")
    # Dask's workers start with MALLOC_TRIM_THRESHOLD_ set, which also fixes glibc's mmap
    # threshold at 128 KiB: every large temporary of the pipeline is then a fresh mmap, page
    # faults and all (a 12-slice 640x426 stack: 2.2 s instead of 1.5 s, 5x the system time)
    trim = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}
    with warnings.catch_warnings(), _sigint_ignored(), dask.config.set(trim):
        # the port-in-use warning: the link printed below is the one served
        warnings.simplefilter("ignore")
        cluster = LocalCluster(n_workers=count, threads_per_worker=1, processes=True,
                               memory_limit=limit, host="127.0.0.1", scheduler_port=0,
                               dashboard_address=_dashboard_address(args),
                               silence_logs=logging.ERROR)
        try:
            client = Client(cluster)
            client.register_plugin(__getattr__("LocalWorker")())
        except BaseException:
            cluster.close()
            raise
    described = (f"local cluster: {count} worker{'s' if count != 1 else ''} x 1 thread, "
                 f"{_size(limit)} each (largest stack needs about {_size(largest)})")
    return client, cluster, described


def _connect(args, largest: int, say):
    import logging

    from distributed import Client

    logging.getLogger("distributed").setLevel(logging.ERROR)
    try:
        client = Client(args.scheduler, timeout=10)
    except (OSError, TimeoutError, ValueError) as exc:
        raise BatchError(f"--scheduler {args.scheduler}: cannot connect ({_one_line(exc)}); "
                         "is a scheduler running there (dask scheduler)?") from None
    try:
        try:
            infos = client.run(_worker_info, on_error="return")
        except Exception as exc:  # noqa: BLE001 - reported below
            infos = {"?": exc}
        broken = {w: v for w, v in infos.items() if isinstance(v, BaseException)}
        if broken:
            worker, exc = next(iter(broken.items()))
            raise BatchError(f"--scheduler {args.scheduler}: worker {worker} cannot run focusd "
                             f"({_one_line(exc)}); install it there (pip install "
                             "'focusd[batch]')")
        from focusd.daemon import __version__

        others = sorted({v["focusd"] for v in infos.values()} - {__version__})
        if others:
            say(f"focusd batch: warning: workers run focusd {', '.join(others)}, this is "
                f"{__version__}")
        if not infos:
            say("focusd batch: the scheduler has no workers yet; stacks wait until one joins")
        workers = client.scheduler_info().get("workers", {}).values()
        threads = sum(w.get("nthreads", 0) for w in workers)
        limits = [w.get("memory_limit") or 0 for w in workers]
        if limits and min(limits) and largest * MEMORY_HEADROOM > min(limits):
            say(f"focusd batch: warning: the largest stack needs about {_size(largest)}; the "
                f"smallest worker's memory limit is {_size(min(limits))}")
    except BaseException:
        client.close()
        raise
    return client, None, f"cluster {args.scheduler}: {len(infos)} workers, {threads} threads"


def _process(args, todo: list[dict[str, Any]], root: Path, table: ResultsTable, progress) -> bool:
    """Run ``todo`` on the cluster; True when interrupted (Ctrl-C)."""
    import uuid

    from distributed import as_completed

    say = progress.write
    for entry in todo:
        entry["estimate"] = estimate_bytes(Path(entry["stack"]), entry["settings"])
    largest = max((e["estimate"] for e in todo if e["estimate"] is not None), default=0)
    client = cluster = None
    futures: dict = {}
    done: set = set()
    try:
        if args.scheduler:
            client, cluster, described = _connect(args, largest, say)
        else:
            client, cluster, described = _start_local(args, largest, len(todo), say)
        say(f"focusd batch: {described}")
        wanted = cluster is None or _dashboard_address(args) is not None
        say(f"focusd batch: dashboard {_dashboard(client, cluster, wanted)}")
        try:
            run_id = uuid.uuid4().hex[:8]
            for i, entry in enumerate(todo):
                task = {"stack": entry["stack"], "name": entry["name"], "out_root": str(root),
                        "settings": entry["settings"], "spec": entry["spec"],
                        "key": entry["key"], "input": entry["input"],
                        "estimate": entry["estimate"]}
                # one task prefix ("focusd-batch") for the dashboard's progress, whatever the name
                future = client.submit(batch_one, task, key=(f"focusd-batch-{run_id}", i),
                                       pure=False)
                futures[future] = entry
            progress.stage("stacks", len(futures))
            for future in as_completed(list(futures)):
                _record(future, futures[future], table, progress)
                done.add(future)
        except KeyboardInterrupt:
            _cancel(client, cluster, futures, done, table, progress)
            return True
        return False
    finally:
        with _sigint_ignored():
            if client is not None:
                with contextlib.suppress(Exception):
                    client.close()
            if cluster is not None:
                with contextlib.suppress(Exception):
                    cluster.close()
                # the workers are gone: what they left half-written goes too
                _remove_leftovers(root)


def _dashboard(client, cluster, wanted: bool) -> str:
    """The dashboard's link, as the scheduler serves it."""
    if not wanted:
        return "off (--dashboard none)"
    try:
        link = client.dashboard_link
    except Exception:  # noqa: BLE001 - a scheduler without one
        return "not served by the scheduler"
    if cluster is not None:
        import importlib.util

        if importlib.util.find_spec("bokeh") is None:
            link += " (its pages need bokeh: pip install 'focusd[batch]')"
    return link


def _record(future, entry: dict[str, Any], table: ResultsTable, progress) -> None:
    try:
        row = future.result()
    except Exception as exc:  # noqa: BLE001 - the worker died on it, or it was lost
        if type(exc).__name__ == "KilledWorker":
            error = ("the worker processing it died (killed for memory, or crashed) on every "
                     "try; see the dashboard or the workers' logs")
        else:
            error = _one_line(exc)
        row = _failed_row(entry, error)
    table.set(_key(entry), row)
    table.write()
    progress.write(_report_line(row))
    progress.advance()


def _cancel(client, cluster, futures: dict, done: set, table: ResultsTable, progress) -> None:
    """Ctrl-C: cancel what has not finished; the local cluster's workers stop now, a remote
    cluster's running stacks are waited for (a second Ctrl-C leaves them)."""
    from distributed import as_completed

    pending = [f for f in futures if f not in done and not f.done()]
    for future in [f for f in futures if f not in done and f.done()]:
        _record(future, futures[future], table, progress)
    if cluster is not None:
        with _sigint_ignored():
            progress.write(f"focusd batch: interrupted; stopping the workers ({len(pending)} "
                           "stacks unfinished)")
            client.cancel(pending, force=True)
            _stop_workers(cluster)
        _record_finished(pending, futures, table, progress)
        return
    try:
        running_keys = {k for keys in client.run(_executing_keys).values() for k in keys}
    except Exception:  # noqa: BLE001
        running_keys = {str(k) for keys in client.processing().values() for k in keys}
    running = [f for f in pending if str(f.key) in running_keys]
    client.cancel([f for f in pending if f not in running], force=True)
    if not running:
        return
    progress.write(f"focusd batch: interrupted; waiting for the {len(running)} stacks running "
                   "on the cluster (Ctrl-C again to leave them)")
    try:
        for future in as_completed(running):
            _record(future, futures[future], table, progress)
    except KeyboardInterrupt:
        client.cancel(running, force=True)
        _record_finished(running, futures, table, progress)
        progress.write(f"focusd batch: left {len(running)} stacks running: each finishes its "
                       "folder or removes its temporary one; the next run records them")


def _record_finished(cancelled: list, futures: dict, table: ResultsTable, progress) -> None:
    """Cancelled stacks whose folder a worker completed all the same (between the last result
    and the stop): they are done, and the table says so."""
    for future in cancelled:
        entry = futures[future]
        if _key(entry) in table.rows or _resume_state(entry, table.root, False) != "complete":
            continue
        row = {c: (entry.get("done_row") or {}).get(c) for c in COLUMNS}
        row.update(stack=entry["stack"], output=entry["name"], status="ok", error=None)
        table.set(_key(entry), row)
        progress.write(_report_line(row))


def _stop_workers(cluster) -> None:
    """Close the local cluster's workers within about a second (a worker busy in a stack is
    killed; its temporary folder is removed after)."""
    import asyncio

    async def close_all() -> None:
        await asyncio.gather(*(w.close(timeout=1) for w in list(cluster.workers.values())),
                             return_exceptions=True)

    with contextlib.suppress(Exception):
        cluster.sync(close_all)
