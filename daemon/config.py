"""The daemon's configuration: TOML in, frozen dataclasses out, validated once at start.

``load_config(path=None, overrides=())`` reads a TOML file (or the embedded default: the
simulated camera, outputs under ``./focusd-out``), applies ``section.key=value`` overrides,
rejects unknown keys with the nearest valid name, checks types and ranges and returns a
:class:`Config`. Every problem is a :class:`ConfigError` naming the file, the key, the problem
and the fix; the command line turns it into exit code 2.

Relative paths are taken relative to the working directory. Under systemd the defaults come
from ``$STATE_DIRECTORY`` (outputs) and ``$RUNTIME_DIRECTORY`` (control socket).

Only the daemon sees this object: drivers get keyword arguments, the pipeline gets
parameters, never the config.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from focusd.pipeline.errors import FocusdError


class ConfigError(FocusdError, ValueError):
    """The configuration is unusable (exit code 2). The message names file, key and fix."""


def _opt(default, *, help: str, min=None, max=None, choices=None, min_exclusive=False):  # noqa: A002
    meta = {"help": help, "min": min, "max": max, "choices": choices, "min_exclusive": min_exclusive}
    if isinstance(default, (dict, list)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


CAMERA_DRIVERS = ("sim", "picamera2", "v4l2", "replay")
FOCUS_DRIVERS = ("", "serial")
ALLFOCUS_FORMATS = ("jpeg", "tiff", "exr", "png")
REDUCED_FORMATS = ("jpeg", "tiff", "exr", "png")
BUTTON_BACKENDS = ("none", "gpiozero", "gpiod", "fifo")
PRESETS = ("preview", "balanced", "best")


@dataclass(frozen=True)
class CameraConfig:
    driver: str = _opt("sim", help="camera backend", choices=CAMERA_DRIVERS)
    options: dict = _opt(
        {}, help="keyword arguments for the driver (e.g. scene, width, height for sim)"
    )
    focus_driver: str = _opt("", help="separate focus actuator ('' = the camera's own lens)",
                             choices=FOCUS_DRIVERS)
    focus_options: dict = _opt({}, help="keyword arguments for the focus actuator (port, protocol)")
    frame_timeout_s: float = _opt(5.0, help="per-frame deadline during a sweep", min=0.05)
    recover_interval_s: float = _opt(
        2.0, help="seconds between camera probes after a failure", min=0.05
    )


@dataclass(frozen=True)
class SweepConfig:
    slices: int | None = _opt(16, help="number of slices (or leave out and give max_blur_px)",
                              min=2, max=1024)
    near_dpt: float | None = _opt(None, help="nearest focus in dioptres (default: lens limit)",
                                  min=0.0)
    far_dpt: float | None = _opt(None, help="farthest focus in dioptres (default: lens limit)",
                                 min=0.0)
    max_blur_px: float | None = _opt(None, help="slice spacing from the optics: max blur radius "
                                     "between neighbouring slices", min=0.0, min_exclusive=True)
    presweep: bool = _opt(False, help="coarse pre-sweep to find the scene's depth range")


@dataclass(frozen=True)
class ReducedPreset:
    name: str = _opt("", help="output name (letters, digits, - and _)")
    focus_dpt: float | None = _opt(None, help="virtual focus distance in dioptres", min=0.0)
    f_number: float | None = _opt(None, help="virtual f-number", min=0.0, min_exclusive=True)
    k: float | None = _opt(None, help="flip factor of section 5.1 (instead of f_number)")


@dataclass(frozen=True)
class ProcessingConfig:
    preset: str = _opt("balanced", help="pipeline preset", choices=PRESETS)
    halo: bool | None = _opt(None, help="halo-free correction (paper section 4); unset: the "
                             "preset decides (off for preview)")
    reduced: tuple[ReducedPreset, ...] = _opt((), help="reduced depth-of-field outputs")
    timeout_s: float = _opt(600.0, help="deadline for processing one stack", min=1.0)
    focal_length_mm: float | None = _opt(None, help="optics override when the camera does not "
                                         "report it", min=0.0, min_exclusive=True)
    f_number: float | None = _opt(None, help="optics override", min=0.0, min_exclusive=True)
    pixel_pitch_mm: float | None = _opt(None, help="optics override", min=0.0, min_exclusive=True)


@dataclass(frozen=True)
class OutputsConfig:
    directory: str = _opt("", help="where job folders go ('' = $STATE_DIRECTORY or ./focusd-out)")
    allfocus_formats: tuple[str, ...] = _opt(("jpeg", "tiff"), help="all-in-focus image files",
                                             choices=ALLFOCUS_FORMATS)
    reduced_formats: tuple[str, ...] = _opt(("jpeg",), help="reduced-DoF image files",
                                            choices=REDUCED_FORMATS)
    depth: bool = _opt(True, help="depth map: float EXR in dioptres + colourised PNG")
    save_stack: bool = _opt(False, help="keep the recorded stack in the job folder (for replay)")
    jpeg_quality: int = _opt(92, help="JPEG quality", min=1, max=100)


@dataclass(frozen=True)
class RetentionConfig:
    max_jobs: int = _opt(500, help="keep at most this many job folders (0 = no limit)", min=0)
    max_gb: float = _opt(20.0, help="keep at most this many gigabytes of jobs (0 = no limit)",
                         min=0.0)


@dataclass(frozen=True)
class TriggersConfig:
    socket: str = _opt("", help="control socket path ('' = $RUNTIME_DIRECTORY/control.sock or "
                       "<outputs>/control.sock)")
    socket_mode: str = _opt("0660", help="octal permissions of the control socket")
    queue_size: int = _opt(1, help="captures queued while one runs (0 = refuse when busy)",
                           min=0, max=64)
    max_request_bytes: int = _opt(4096, help="largest accepted control request", min=64,
                                  max=1 << 20)
    sigusr1: bool = _opt(True, help="SIGUSR1 triggers a capture")
    button: str = _opt("none", help="capture button backend", choices=BUTTON_BACKENDS)
    button_pin: int = _opt(17, help="BCM GPIO line of the button", min=0, max=63)
    button_chip: str = _opt("/dev/gpiochip0", help="gpiod chip (gpiochip4 on older Pi 5 kernels)")
    button_active_low: bool = _opt(True, help="button pulls the line to ground when pressed")
    debounce_ms: float = _opt(30.0, help="the level must hold this long to count", min=0.0,
                              max=5000.0)
    button_fifo: str = _opt("", help="fifo backend: path of a named pipe fed '0'/'1' levels")


@dataclass(frozen=True)
class ServiceConfig:
    log_level: str = _opt("info", help="stderr log level",
                          choices=("debug", "info", "warning", "error"))
    shutdown_deadline_s: float = _opt(30.0, help="on SIGTERM, how long the worker may finish",
                                      min=0.0)
    max_pending_stacks: int = _opt(2, help="stacks held in RAM at once (sweeping, awaiting and "
                                   "in processing); a capture waits for a free one", min=1, max=16)


@dataclass(frozen=True)
class HttpConfig:
    listen: str = _opt("", help="web interface address HOST:PORT ('' = off; 127.0.0.1:8080 for "
                       "this machine only); any other address requires the token")
    token_file: str = _opt("", help="token file, created with mode 0600 at first start ('' = "
                           "<outputs>/http-token)")
    require_token: bool = _opt(True, help="true: every request needs the token, loopback too "
                               "(any local user can reach a loopback port); false: no token on "
                               "loopback, for a machine with one user (ignored off loopback)")
    max_body_bytes: int = _opt(262144, help="largest accepted request body", min=1024,
                               max=16 << 20)
    max_connections: int = _opt(64, help="open HTTP connections at once; more are answered 503 "
                                "and closed", min=1, max=4096)
    header_timeout_s: float = _opt(5.0, help="time a connection has to send a request's headers "
                                   "(the first one, and each one after a reply) before it is "
                                   "closed", min=0.5, max=300.0)
    max_strokes: int = _opt(64, help="strokes per render request", min=1, max=256)
    max_points: int = _opt(8192, help="stroke points per render request", min=1, max=65536)
    max_sessions: int = _opt(2, help="jobs kept prepared in RAM for editing", min=1, max=16)
    render_threads: int = _opt(2, help="threads compositing edits", min=1, max=16)
    max_pending_renders: int = _opt(8, help="renders queued or running; more get 503", min=1,
                                    max=256)
    max_event_clients: int = _opt(16, help="concurrent progress streams (/api/events)", min=1,
                                  max=1024)
    preview_max_px: int = _opt(480, help="longest side of preview renders", min=64, max=8192)
    keep_last_stack: bool = _opt(True, help="keep the last capture's stack in RAM so it is "
                                 "editable without outputs.save_stack")


@dataclass(frozen=True)
class Config:
    camera: CameraConfig = field(default_factory=CameraConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    processing: ProcessingConfig = field(default_factory=ProcessingConfig)
    outputs: OutputsConfig = field(default_factory=OutputsConfig)
    retention: RetentionConfig = field(default_factory=RetentionConfig)
    triggers: TriggersConfig = field(default_factory=TriggersConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)
    http: HttpConfig = field(default_factory=HttpConfig)
    source: str = "<default>"

    @property
    def output_dir(self) -> Path:
        return Path(self.outputs.directory)

    @property
    def socket_path(self) -> Path:
        return Path(self.triggers.socket)


SECTIONS: dict[str, type] = {
    "camera": CameraConfig,
    "sweep": SweepConfig,
    "processing": ProcessingConfig,
    "outputs": OutputsConfig,
    "retention": RetentionConfig,
    "triggers": TriggersConfig,
    "service": ServiceConfig,
    "http": HttpConfig,
}

# The simulated camera's defaults when the user says nothing: a quick, visible first run
# (about 12 s from trigger to job folder on a 2-core machine; the renderer sets the pace).
DEFAULT_SIM_OPTIONS = {"scene": "layers", "size": [640, 432], "sensor": {"samples": 4},
                       "timing": {"realtime": True}}


def _suggest(name: str, valid: Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(valid), n=1, cutoff=0.5)
    if close:
        return f"did you mean {close[0]!r}?"
    return f"valid keys: {', '.join(sorted(valid))}"


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


class _Checker:
    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, problem: str, fix: str) -> typing.NoReturn:
        raise ConfigError(f"{self.source}: {where}: {problem}; {fix}")

    def build(self, cls, raw: Any, where: str):
        if not isinstance(raw, Mapping):
            self.fail(where, f"expected a table, got {type(raw).__name__}",
                      f"write it as [{where}] with key = value lines")
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for key in raw:
            if key not in fields:
                self.fail(f"{where}.{key}", "unknown key", _suggest(key, fields))
        values = {}
        for name, f in fields.items():
            if name in raw:
                values[name] = self.value(hints[name], raw[name], f"{where}.{name}", f.metadata)
        return cls(**values)

    def value(self, tp, raw: Any, where: str, meta: Mapping[str, Any]):
        origin = typing.get_origin(tp)
        args = typing.get_args(tp)
        if origin in (typing.Union, types.UnionType):
            inner = [a for a in args if a is not type(None)]
            return self.value(inner[0], raw, where, meta)
        if origin is tuple:
            item_tp = args[0]
            if isinstance(raw, str) and item_tp is str:
                raw = [raw]
            if not isinstance(raw, list):
                self.fail(where, f"expected a list, got {raw!r}", 'write it as ["a", "b"]')
            if dataclasses.is_dataclass(item_tp):
                return tuple(self.build(item_tp, r, f"{where}[{i}]") for i, r in enumerate(raw))
            return tuple(self.value(item_tp, r, f"{where}[{i}]", meta) for i, r in enumerate(raw))
        if tp is dict:
            if not isinstance(raw, Mapping):
                self.fail(where, f"expected a table, got {raw!r}",
                          "write it as { key = value, ... }")
            return dict(raw)
        if tp is bool:
            if not isinstance(raw, bool):
                self.fail(where, f"expected true or false, got {raw!r}", "write true or false")
            return raw
        if tp is int:
            if isinstance(raw, bool) or not isinstance(raw, int):
                self.fail(where, f"expected an integer, got {raw!r}", "write a whole number")
            self.check_range(raw, where, meta)
            return raw
        if tp is float:
            if isinstance(raw, bool) or not isinstance(raw, (int, float)):
                self.fail(where, f"expected a number, got {raw!r}", "write a number like 2.5")
            if not math.isfinite(raw):
                self.fail(where, f"{raw!r} is not finite", "write a finite number")
            self.check_range(float(raw), where, meta)
            return float(raw)
        if tp is str:
            if not isinstance(raw, str):
                self.fail(where, f"expected a string, got {raw!r}", 'quote it: "..."')
            choices = meta.get("choices")
            if choices and raw not in choices:
                shown = ", ".join(repr(c) for c in choices)
                hint = difflib.get_close_matches(raw, choices, n=1, cutoff=0.4)
                fix = f"did you mean {hint[0]!r}? (valid: {shown})" if hint else f"use one of {shown}"
                self.fail(where, f"{raw!r} is not a valid choice", fix)
            return raw
        raise AssertionError(f"config type {_type_name(tp)} not handled")  # pragma: no cover

    def check_range(self, value, where: str, meta: Mapping[str, Any]) -> None:
        lo, hi = meta.get("min"), meta.get("max")
        if lo is not None and (value < lo or (meta.get("min_exclusive") and value == lo)):
            op = ">" if meta.get("min_exclusive") else ">="
            self.fail(where, f"{value!r} is out of range", f"it must be {op} {lo}")
        if hi is not None and value > hi:
            self.fail(where, f"{value!r} is out of range", f"it must be <= {hi}")


def parse_override(text: str) -> tuple[str, str, Any]:
    """``section.key=value`` -> (section, key, value); the value is read as TOML, else a string."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(
            f"--set {text!r}: expected section.key=value; e.g. --set sweep.slices=24"
        )
    path, value_text = text.split("=", 1)
    section, key = path.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {value_text}")["v"]
    except tomllib.TOMLDecodeError:
        value = value_text  # bare words are strings: --set camera.driver=sim
    return section, key.strip(), value


def _default_output_dir() -> str:
    state = os.environ.get("STATE_DIRECTORY", "")
    if state:
        return state.split(":")[0]
    return "focusd-out"


def _default_socket(output_dir: str) -> str:
    runtime = os.environ.get("RUNTIME_DIRECTORY", "")
    if runtime:
        return str(Path(runtime.split(":")[0]) / "control.sock")
    return str(Path(output_dir) / "control.sock")


def load_config(
    path: str | os.PathLike | None = None,
    overrides: Iterable[str] = (),
    *,
    output_dir: str | os.PathLike | None = None,
    socket_path: str | os.PathLike | None = None,
) -> Config:
    """Read, override and validate the configuration.

    Parameters
    ----------
    path : path-like, optional
        A TOML file; None uses the embedded default (simulated camera).
    overrides : iterable of str
        ``section.key=value`` strings (``--set``), applied after the file.
    output_dir, socket_path : path-like, optional
        Shorthands for ``outputs.directory`` and ``triggers.socket`` (``--output``, ``--socket``).

    Raises
    ------
    ConfigError
        Unreadable file, TOML syntax error, unknown key, wrong type, out-of-range value.
    """
    source = str(path) if path is not None else "--set" if overrides else "<default config>"
    raw: dict[str, Any] = {}
    if path is not None:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{source}: not a UTF-8 text file ({exc.reason} at byte "
                              f"{exc.start}); save it as UTF-8 TOML") from exc
        except OSError as exc:
            raise ConfigError(
                f"{source}: cannot read config ({exc.strerror or exc}); check the path "
                "or copy systemd/focusd.toml.example"
            ) from exc
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{source}: TOML syntax error: {exc}; fix the line shown") from exc
    for text in overrides:
        section, key, value = parse_override(text)
        if section not in SECTIONS:
            raise ConfigError(f"--set {text!r}: unknown section {section!r}; "
                              f"{_suggest(section, SECTIONS)}")
        raw.setdefault(section, {})
        if not isinstance(raw[section], dict):
            raise ConfigError(f"{source}: {section}: expected a table")
        raw[section][key] = value
    if output_dir is not None:
        raw.setdefault("outputs", {})["directory"] = str(output_dir)
    if socket_path is not None:
        raw.setdefault("triggers", {})["socket"] = str(socket_path)

    checker = _Checker(source)
    for key in raw:
        if key not in SECTIONS:
            checker.fail(key, "unknown section", _suggest(key, SECTIONS))
    sections = {name: checker.build(cls, raw.get(name, {}), name) for name, cls in SECTIONS.items()}
    config = Config(**sections, source=source)
    return _finish(config, checker, raw)


_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")


def _finish(config: Config, checker: _Checker, raw: Mapping[str, Any]) -> Config:
    """Cross-field checks and derived defaults."""
    camera = config.camera
    if camera.driver == "sim" and "options" not in raw.get("camera", {}):
        camera = dataclasses.replace(camera, options=dict(DEFAULT_SIM_OPTIONS))
    if camera.focus_driver and not camera.focus_options:
        checker.fail("camera.focus_options", f"focus_driver = {camera.focus_driver!r} needs options",
                     'give e.g. focus_options = { port = "/dev/ttyUSB0", protocol = "grbl" }')

    sweep = config.sweep
    if "max_blur_px" in raw.get("sweep", {}) and "slices" not in raw.get("sweep", {}):
        sweep = dataclasses.replace(sweep, slices=None)
    if sweep.near_dpt is not None and sweep.far_dpt is not None and sweep.near_dpt <= sweep.far_dpt:
        checker.fail("sweep.near_dpt", f"{sweep.near_dpt} dpt is not nearer than far_dpt = "
                     f"{sweep.far_dpt} dpt", "near_dpt must be larger (dioptres grow towards "
                     "the camera; 0 = infinity)")
    if sweep.slices is None and sweep.max_blur_px is None:
        checker.fail("sweep.slices", "neither slices nor max_blur_px is set", "give one of them")

    names = set()
    for i, preset in enumerate(config.processing.reduced):
        where = f"processing.reduced[{i}]"
        if not _NAME_RE.match(preset.name):
            checker.fail(f"{where}.name", f"{preset.name!r} is not a usable file name",
                         "use letters, digits, - and _ (e.g. name = \"portrait\")")
        if preset.name in names:
            checker.fail(f"{where}.name", f"duplicate name {preset.name!r}", "give each a new name")
        names.add(preset.name)
        from focusd.pipeline.errors import StackError
        from focusd.pipeline.process import check_reduced_request

        try:
            check_reduced_request(f_number_virtual=preset.f_number, k=preset.k)
        except StackError as exc:
            checker.fail(where, str(exc).replace("f_number_virtual", "f_number"),
                         "e.g. f_number = 1.4, or k = 1")
        if (preset.f_number is None) == (preset.k is None):
            checker.fail(where, "give exactly one of f_number (virtual aperture) or k (flip factor)",
                         "e.g. f_number = 1.4 for a shallower depth of field")
        if preset.focus_dpt is None:
            checker.fail(f"{where}.focus_dpt", "a reduced depth of field needs a focus distance",
                         "add focus_dpt (dioptres = 1000 / distance in mm)")

    outputs = config.outputs
    if not outputs.directory:
        outputs = dataclasses.replace(outputs, directory=_default_output_dir())
    triggers = config.triggers
    if not triggers.socket:
        triggers = dataclasses.replace(triggers, socket=_default_socket(outputs.directory))
    try:
        mode = int(triggers.socket_mode, 8)
    except ValueError:
        mode = -1
    if not 0 <= mode <= 0o777:
        checker.fail("triggers.socket_mode", f"{triggers.socket_mode!r} is not an octal mode",
                     'write it as a string like "0660"')
    elif mode & 0o007:
        checker.fail("triggers.socket_mode", f"{triggers.socket_mode!r} lets every user on the "
                     "machine capture, cancel and read jobs", '"0660" (the service\'s group) or '
                     '"0600" (its user only)')
    if len(os.fsencode(triggers.socket)) > 107:
        checker.fail("triggers.socket", "path longer than the 107 bytes a Unix socket allows",
                     "choose a shorter path")
    if triggers.button == "fifo" and not triggers.button_fifo:
        checker.fail("triggers.button_fifo", "button = \"fifo\" needs a path",
                     "set button_fifo to a named pipe path")
    http = config.http
    if http.listen:
        try:
            parse_listen(http.listen)
        except ValueError as exc:
            checker.fail("http.listen", str(exc), 'write HOST:PORT, e.g. "127.0.0.1:8080"')
    if not http.token_file:
        http = dataclasses.replace(http, token_file=str(Path(outputs.directory) / "http-token"))
    return dataclasses.replace(config, camera=camera, sweep=sweep, outputs=outputs,
                               triggers=triggers, http=http)


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) -> (host, port); port 0 picks a free one."""
    host, sep, port = text.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"{text!r} is not HOST:PORT")
    return host, int(port)


def socket_mode(config: Config) -> int:
    return int(config.triggers.socket_mode, 8)


def check_output_dir(config: Config, *, needed_bytes: int = 0) -> Path:
    """Create the output folder if needed and check it is writable with room for one stack.

    Raises ConfigError naming ``outputs.directory`` otherwise.
    """
    directory = Path(config.outputs.directory)
    where = f"{config.source}: outputs.directory = {str(directory)!r}"
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = directory / f".focusd-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"{where}: not writable ({exc.strerror or exc}); choose another folder "
                          "or fix its owner/permissions") from exc
    if needed_bytes:
        stat = os.statvfs(directory)
        free = stat.f_bavail * stat.f_frsize
        if free < needed_bytes:
            raise ConfigError(
                f"{where}: only {free / 1e6:.0f} MB free, one stack needs about "
                f"{needed_bytes / 1e6:.0f} MB; free some space, lower retention.max_gb or "
                "choose another folder"
            )
    return directory


def as_dict(config: Config) -> dict[str, Any]:
    """The configuration as plain data (for job.json and ``focusd status``)."""
    return dataclasses.asdict(config)
