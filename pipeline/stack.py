"""The focal stack: one ``(Z, row, col, ch)`` array plus per-frame metadata, and its file format.

A recorded stack is a directory with frame files and ``stack.json``::

    {"version": 1,
     "camera": {"model": "...", "focal_length_mm": 28.0, "f_number": 4.5,
                "pixel_pitch_mm": 0.023, "width": 960, "height": 640},
     "color": "srgb",
     "frames": [{"file": "frame_000.png", "lens_position_dpt": 2.5, "f_number": 4.5,
                 "exposure_us": 10000, "analogue_gain": 1.0, "timestamp_ns": 0}, ...]}

* ``lens_position_dpt`` is the focus distance in dioptres (1000 / distance_mm, libcamera's
  ``LensPosition``); 0 is infinity; ``null`` means unknown. Frames are in capture order.
* ``color`` is ``srgb`` (8/16-bit files) or ``linear`` (float EXR).
* Optional per-frame fields: ``lens_position_requested_dpt``, ``lens_position_reported_dpt``,
  ``sensor_timestamp_ns``, ``colour_gains``, ``motor_steps``. Unknown fields, per frame, in
  ``camera`` and at the top level, are preserved on rewrite.
* A stack whose sweep stopped early carries ``"partial": true``.

A plain folder of images (or a list of files) with no ``stack.json`` is also a stack: the frames
are the largest group of files sharing one numbered name pattern (``slice_000.jpg``,
``slice_001.jpg``...), in name order, with unknown focus positions unless given.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from focusd.pipeline.errors import ImageIOError, MissingOpticsError, StackError
from focusd.pipeline.io import (
    IMAGE_EXTENSIONS,
    fsync_path,
    loads_json,
    read_image,
    read_image_header,
    write_bytes_atomic,
    write_image,
)

FORMAT_VERSION = 1
STACK_JSON = "stack.json"
COLORS = ("srgb", "linear")
FRAME_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32))

def _finite_or_none(value: Any, what: str, *, positive: bool = False) -> float | None:
    if value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise StackError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise StackError(f"{what} must be finite, got {value!r}")
    if positive and number <= 0:
        raise StackError(f"{what} must be > 0, got {number}")
    return number


@dataclass(frozen=True)
class CameraInfo:
    """Optics of the camera that took a stack. Unknown values are None.

    Lengths in millimetres; ``f_number`` is the stack's nominal f-number (frames may differ);
    ``width``/``height`` in pixels.
    """

    model: str | None = None
    focal_length_mm: float | None = None
    f_number: float | None = None
    pixel_pitch_mm: float | None = None
    width: int | None = None
    height: int | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        for name in ("focal_length_mm", "f_number", "pixel_pitch_mm"):
            object.__setattr__(
                self, name, _finite_or_none(getattr(self, name), f"camera.{name}", positive=True)
            )

    _KEYS = ("model", "focal_length_mm", "f_number", "pixel_pitch_mm", "width", "height")

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> CameraInfo:
        if not isinstance(data, Mapping):
            raise StackError(f"stack.json: 'camera' must be an object, got {type(data).__name__}")
        known = {k: data.get(k) for k in cls._KEYS}
        extra = {k: v for k, v in data.items() if k not in cls._KEYS}
        return cls(**known, extra=extra)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {k: getattr(self, k) for k in self._KEYS}
        out.update(self.extra)
        return out

    def missing(self) -> list[str]:
        """Names of the optical quantities that are unknown."""
        return [k for k in ("focal_length_mm", "f_number", "pixel_pitch_mm") if getattr(self, k) is None]


@dataclass
class FrameInfo:
    """Metadata of one frame. Positions in dioptres, times in nanoseconds, exposure in µs."""

    lens_position_dpt: float | None = None
    f_number: float | None = None
    exposure_us: float | None = None
    analogue_gain: float | None = None
    timestamp_ns: int | None = None
    file: str | None = None
    lens_position_requested_dpt: float | None = None
    lens_position_reported_dpt: float | None = None
    sensor_timestamp_ns: int | None = None
    colour_gains: tuple[float, float] | None = None
    motor_steps: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    _REQUIRED = ("file", "lens_position_dpt", "f_number", "exposure_us", "analogue_gain", "timestamp_ns")
    _OPTIONAL = (
        "lens_position_requested_dpt",
        "lens_position_reported_dpt",
        "sensor_timestamp_ns",
        "colour_gains",
        "motor_steps",
    )

    @classmethod
    def from_json(cls, data: Mapping[str, Any], index: int) -> FrameInfo:
        if not isinstance(data, Mapping):
            raise StackError(f"stack.json: frames[{index}] must be an object")
        keys = cls._REQUIRED + cls._OPTIONAL
        known = {k: data.get(k) for k in keys}
        if known["colour_gains"] is not None:
            known["colour_gains"] = tuple(float(g) for g in known["colour_gains"])
        extra = {k: v for k, v in data.items() if k not in keys}
        return cls(**known, extra=extra)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {k: getattr(self, k) for k in self._REQUIRED}
        for k in self._OPTIONAL:
            value = getattr(self, k)
            if value is not None:
                out[k] = list(value) if isinstance(value, tuple) else value
        out.update(self.extra)
        return out


class FocalStack:
    """A focal stack in memory.

    Parameters
    ----------
    frames : ndarray ``(Z, row, col, ch)`` (or ``(Z, row, col)``), uint8, uint16 or float32
        The slices in capture order, in their own dtype. Not copied.
    info : sequence of FrameInfo, length Z
    camera : CameraInfo
    color : {"srgb", "linear"}
        ``srgb`` for 8/16-bit encoded frames, ``linear`` for float frames.
    partial : bool
        True when the sweep that produced the stack stopped early.
    extra : dict
        Unknown top-level fields of ``stack.json``, preserved on rewrite.
    source : str, optional
        Where the stack was read from (for messages).
    notes : list of str
        Things a reader should know (ignored files, estimated values).
    """

    def __init__(
        self,
        frames: np.ndarray,
        info: Sequence[FrameInfo],
        camera: CameraInfo | None = None,
        *,
        color: str | None = None,
        partial: bool = False,
        extra: Mapping[str, Any] | None = None,
        source: str | None = None,
        notes: Iterable[str] = (),
    ):
        frames = np.asarray(frames)
        if frames.ndim == 3:
            frames = frames[..., None]
        if frames.ndim != 4:
            raise StackError(f"frames must have shape (Z, row, col[, ch]), got {frames.shape}")
        if frames.dtype not in FRAME_DTYPES:
            raise StackError(f"frames must be uint8, uint16 or float32, got {frames.dtype}")
        z, h, w, c = frames.shape
        if min(z, h, w, c) < 1:
            raise StackError(f"frames must not be empty, got shape {frames.shape}")
        info = list(info)
        if len(info) != z:
            raise StackError(f"{len(info)} FrameInfo entries for {z} frames")
        if color is None:
            color = "linear" if frames.dtype.kind == "f" else "srgb"
        if color not in COLORS:
            raise StackError(f"color must be one of {COLORS}, got {color!r}")
        if color == "srgb" and frames.dtype.kind == "f":
            raise StackError("float frames must be linear (color='linear'); sRGB frames are 8/16-bit")
        self.frames = frames
        self.info = info
        self.camera = camera or CameraInfo()
        if self.camera.width is None or self.camera.height is None:
            self.camera = dataclasses.replace(self.camera, width=w, height=h)
        elif (self.camera.width, self.camera.height) != (w, h):
            raise StackError(
                f"camera says {self.camera.width}x{self.camera.height} but frames are {w}x{h}"
            )
        self.color = color
        self.partial = bool(partial)
        self.extra = dict(extra or {})
        self.source = source
        self.notes = list(notes)
        _validate_positions(self.info, source or "stack")

    # -- shape -------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int, int]:
        return self.frames.shape  # type: ignore[return-value]

    def __len__(self) -> int:
        return self.frames.shape[0]

    def __repr__(self) -> str:
        z, h, w, c = self.frames.shape
        return f"<FocalStack {z}x{w}x{h}x{c} {self.frames.dtype} {self.color}{' partial' if self.partial else ''}>"

    @property
    def nbytes(self) -> int:
        return int(self.frames.nbytes)

    # -- optics ------------------------------------------------------------------------
    def lens_positions_dpt(self) -> np.ndarray | None:
        """Lens positions ``(Z,)`` float64 in dioptres, or None if any is unknown."""
        values = [f.lens_position_dpt for f in self.info]
        if any(v is None for v in values):
            return None
        return np.array(values, dtype=np.float64)

    def f_numbers(self) -> np.ndarray | None:
        """Per-frame f-numbers ``(Z,)``, falling back to the camera's; None if unknown."""
        values = [f.f_number if f.f_number is not None else self.camera.f_number for f in self.info]
        if any(v is None for v in values):
            return None
        return np.array(values, dtype=np.float64)

    def require(self, *names: str) -> dict[str, Any]:
        """The named optical quantities, or a :class:`MissingOpticsError` naming the missing
        ones (its ``parameters``).

        Names: ``focal_length_mm``, ``f_number``, ``pixel_pitch_mm``, ``lens_positions_dpt``.
        """
        found: dict[str, Any] = {}
        missing = []
        for name in names:
            if name == "lens_positions_dpt":
                value = self.lens_positions_dpt()
            elif name == "f_number":
                value = self.camera.f_number
                if value is None and (fn := self.f_numbers()) is not None:
                    value = float(np.max(fn))
            elif name in ("focal_length_mm", "pixel_pitch_mm"):
                value = getattr(self.camera, name)
            else:
                raise ValueError(f"unknown optical quantity {name!r}")
            if value is None:
                missing.append(name)
            found[name] = value
        if missing:
            raise MissingOpticsError(
                f"{self.source or 'stack'}: needs optics it does not carry; supply "
                f"{', '.join(missing)}",
                parameter=missing,
            )
        return found

    def with_optics(
        self,
        *,
        focal_length_mm: float | None = None,
        f_number: float | None = None,
        pixel_pitch_mm: float | None = None,
        lens_positions_dpt: Sequence[float] | None = None,
    ) -> FocalStack:
        """A stack sharing these frames with the given optics filled in or replaced."""
        cam = self.camera
        changes = {
            k: v
            for k, v in (
                ("focal_length_mm", focal_length_mm),
                ("f_number", f_number),
                ("pixel_pitch_mm", pixel_pitch_mm),
            )
            if v is not None
        }
        if changes:
            cam = dataclasses.replace(cam, **changes)
        info = [dataclasses.replace(f) for f in self.info]
        if lens_positions_dpt is not None:
            positions = list(lens_positions_dpt)
            if len(positions) != len(info):
                raise StackError(
                    f"{len(positions)} lens positions given (lens_positions_dpt) for "
                    f"{len(info)} frames; give exactly one per frame, in frame order",
                    parameter="lens_positions_dpt",
                )
            for frame, p in zip(info, positions, strict=True):
                frame.lens_position_dpt = p
        if f_number is not None:
            for frame in info:
                if frame.f_number is None:
                    frame.f_number = f_number
        return FocalStack(
            self.frames,
            info,
            cam,
            color=self.color,
            partial=self.partial,
            extra=self.extra,
            source=self.source,
            notes=self.notes,
        )

    def nearest_focus_index(self) -> int | None:
        """Index of the slice focused nearest (largest dioptres): the default reference geometry."""
        positions = self.lens_positions_dpt()
        return None if positions is None else int(np.argmax(positions))

    # -- json --------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "version": FORMAT_VERSION,
            "camera": self.camera.to_json(),
            "color": self.color,
            "frames": [f.to_json() for f in self.info],
        }
        if self.partial:
            out["partial"] = True
        for k, v in self.extra.items():
            out.setdefault(k, v)
        return out


def _validate_positions(info: Sequence[FrameInfo], where: str) -> None:
    known = 0
    seen: dict[tuple[float, float | None], int] = {}
    for i, frame in enumerate(info):
        name = frame.file or f"frame {i}"
        p = frame.lens_position_dpt
        frame.lens_position_dpt = _finite_or_none(p, f"{where}: {name}: lens_position_dpt")
        frame.f_number = _finite_or_none(frame.f_number, f"{where}: {name}: f_number", positive=True)
        if frame.lens_position_dpt is None:
            continue
        known += 1
        if frame.lens_position_dpt < 0:
            raise StackError(
                f"{where}: {name}: lens_position_dpt is {frame.lens_position_dpt}; dioptres must be "
                ">= 0 (0 is infinity, 1000/distance_mm otherwise)"
            )
        key = (round(frame.lens_position_dpt, 9), frame.f_number)
        if key in seen:
            raise StackError(
                f"{where}: {name} repeats the lens position {frame.lens_position_dpt} dpt of frame "
                f"{seen[key]} at the same f-number; drop the duplicate or fix its lens_position_dpt"
            )
        seen[key] = i
    if 0 < known < len(info):
        raise StackError(
            f"{where}: {len(info) - known} of {len(info)} frames have no lens_position_dpt; give "
            "every frame a position or none"
        )


# ---------------------------------------------------------------------------------------
# Reading


def available_memory_bytes() -> int | None:
    """MemAvailable from /proc/meminfo, or None where unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _check_memory(nbytes: int, limit: int | None, where: str) -> None:
    if limit is None:
        avail = available_memory_bytes()
        if avail is None:
            return
        limit = int(avail * 0.8)
        what = "80% of available memory"
    else:
        what = "the memory limit"
    if nbytes > limit:
        raise StackError(
            f"{where}: the stack needs {nbytes / 2**30:.2f} GiB in RAM but {what} is "
            f"{limit / 2**30:.2f} GiB; use fewer or smaller frames"
        )


_DIGITS = re.compile(r"\d+")


def _natural_key(name: str) -> list[Any]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _frames_in_folder(folder: Path, pattern: str | None) -> tuple[list[Path], list[str]]:
    if pattern:
        files = sorted((p for p in folder.glob(pattern) if p.is_file()), key=lambda p: _natural_key(p.name))
        if not files:
            raise StackError(f"{folder}: no files match {pattern!r}")
        return files, []
    images = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS]
    images = [p for p in images if not p.name.startswith(".")]
    if not images:
        raise StackError(
            f"{folder}: no stack.json and no images ({', '.join(IMAGE_EXTENSIONS)}); "
            "point at a recorded stack or a folder of slices"
        )
    groups: dict[str, list[Path]] = {}
    for p in images:
        groups.setdefault(_DIGITS.sub("#", p.stem) + p.suffix.lower(), []).append(p)
    ranked = sorted(groups.items(), key=lambda kv: -len(kv[1]))
    if len(ranked) > 1 and len(ranked[0][1]) == len(ranked[1][1]):
        names = ", ".join(repr(k.replace("#", "N")) for k, _ in ranked[:3])
        raise StackError(
            f"{folder}: cannot tell which images are the slices (equal groups {names}); "
            "give glob (a pattern of their names) or list the files",
            parameter="glob",
        )
    chosen = sorted(ranked[0][1], key=lambda p: _natural_key(p.name))
    ignored = sorted(p.name for _, g in ranked[1:] for p in g)
    notes = [f"ignored {len(ignored)} image(s) not matching the slice pattern: {', '.join(ignored)}"] if ignored else []
    return chosen, notes


def _check_frame_files(files: Sequence[Path], folder: Path) -> None:
    """A recorded stack's frames are its own files: none may lead out of the folder (a symbolic
    link elsewhere) and no two may be one file (one slice twice, with two lens positions)."""
    root = folder.resolve()
    seen: dict[Path, str] = {}
    for f in files:
        real = f.resolve()
        if real.parent != root:
            raise StackError(f"{folder / STACK_JSON}: frame {f.name} is a link to {real}, outside the "
                             "stack folder; copy the image into the folder")
        if real in seen:
            raise StackError(f"{folder / STACK_JSON}: frames {seen[real]} and {f.name} are one file; "
                             "each slice needs its own image")
        seen[real] = f.name


def _not_a_file(path: Path) -> str:
    """What ``path`` is instead of a regular file, in words."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return "is missing" if not os.path.islink(path) else "is a broken symbolic link"
    except OSError as exc:
        return f"cannot be read ({exc.strerror or exc})"
    for test, what in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return f"is {what}, not an image file"
    return "is not a regular file"


def _read_frames(files: Sequence[Path], where: str, memory_limit_bytes: int | None,
                 progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, dict]:
    headers = []
    for i, path in enumerate(files):
        if not path.is_file():
            kind = _not_a_file(path)
            raise StackError(f"{where}: frame {i} ({path.name}) {kind}; restore the image file or "
                             "remove it from stack.json")
        try:
            headers.append(read_image_header(path))
        except ImageIOError as exc:
            raise StackError(f"{where}: frame {i} ({path.name}) is unreadable: {exc}") from None
    h0, w0, c0, d0, meta0 = headers[0]
    for i, (h, w, c, d, _) in enumerate(headers):
        if (h, w) != (h0, w0):
            raise StackError(
                f"{where}: frame {i} ({files[i].name}) is {w}x{h} but frame 0 is {w0}x{h0}; "
                "all slices must have one size (crop or resize them alike)"
            )
        if c != c0:
            raise StackError(
                f"{where}: frame {i} ({files[i].name}) has {c} channels but frame 0 has {c0}; "
                "convert all slices to the same colour layout"
            )
        if d != d0:
            raise StackError(
                f"{where}: frame {i} ({files[i].name}) is {d} but frame 0 is {d0}; "
                "all slices must have one bit depth"
            )
    nbytes = len(files) * h0 * w0 * c0 * d0.itemsize
    _check_memory(nbytes, memory_limit_bytes, where)
    frames = np.empty((len(files), h0, w0, c0), dtype=d0)

    def decode(i: int) -> None:
        path = files[i]
        try:
            read_image(path, out=frames[i])
        except ImageIOError as exc:
            raise StackError(f"{where}: frame {i} ({path.name}) is unreadable: {exc}") from None
        if d0.kind == "f" and not np.all(np.isfinite(frames[i])):
            raise StackError(
                f"{where}: frame {i} ({path.name}) contains NaN or infinity; re-export it or drop it"
            )

    # OpenImageIO's decoders release the GIL: frames decode in parallel, each into its own
    # slice of the stack (no copy); the first error in frame order is the one reported
    workers = max(1, min(len(files), os.cpu_count() or 1, _READ_THREADS))
    report = progress or (lambda done, total: None)
    if workers == 1:
        for i in range(len(files)):
            decode(i)
            report(i + 1, len(files))
    else:
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="read-frame") as pool:
            for done, job in enumerate([pool.submit(decode, i) for i in range(len(files))], 1):
                job.result()
                report(done, len(files))
    return frames, meta0


#: Threads decoding a stack's frames at once.
_READ_THREADS = 4


def read_stack(
    source: str | os.PathLike | Sequence[str | os.PathLike],
    *,
    focal_length_mm: float | None = None,
    f_number: float | None = None,
    pixel_pitch_mm: float | None = None,
    lens_positions_dpt: Sequence[float] | None = None,
    glob: str | None = None,
    memory_limit_bytes: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> FocalStack:
    """Read a recorded stack, a plain folder of images or a list of image files.

    Parameters
    ----------
    source : path or sequence of paths
        A directory with ``stack.json``, a directory of images, or image files in slice order.
    focal_length_mm, f_number, pixel_pitch_mm : float, optional
        Optics to fill in (or override).
    lens_positions_dpt : sequence of float, optional
        One focus position per frame in dioptres, in frame order.
    glob : str, optional
        For a plain folder: a pattern selecting the slices (default: the largest group of files
        sharing one numbered name pattern).
    memory_limit_bytes : int, optional
        Refuse stacks larger than this (default: 80% of available memory).
    progress : callable(done: int, total: int), optional
        Called as frames finish decoding (for a progress display).

    Returns
    -------
    FocalStack with frames ``(Z, row, col, ch)`` in the files' dtype.

    Raises
    ------
    StackError
        Missing or unreadable frames, mismatched sizes or channels, duplicate or non-finite lens
        positions, an unknown format version, NaN in float frames, or too little memory.
    """
    src = _stack_source(source, glob)
    where, camera = src.where, src.camera
    frames, meta0 = _read_frames(src.files, where, memory_limit_bytes, progress)
    color = src.color
    if color is None:
        color = "linear" if frames.dtype.kind == "f" else "srgb"
    if color == "linear" and frames.dtype.kind != "f":
        raise StackError(f"{where}: color 'linear' needs float (EXR) frames, got {frames.dtype}")
    if color == "srgb" and frames.dtype.kind == "f":
        raise StackError(f"{where}: float frames must be declared color 'linear'")
    exif = meta0.get("exif") if isinstance(meta0, dict) else None
    if exif and not (camera.focal_length_mm or camera.f_number):
        camera = dataclasses.replace(camera, extra={**camera.extra, "exif_hint": exif})
        hints = ", ".join(f"{k}={v}" for k, v in exif.items())
        src.notes.append(f"EXIF of the first frame says {hints} (not used unless given as "
                         "focal_length_mm, f_number)")
    if camera.width is not None and (camera.width, camera.height) != (frames.shape[2], frames.shape[1]):
        raise StackError(
            f"{where}: stack.json says {camera.width}x{camera.height} but the frames are "
            f"{frames.shape[2]}x{frames.shape[1]}"
        )
    stack = FocalStack(
        frames, src.info, camera, color=color, partial=src.partial, extra=src.extra,
        source=where, notes=src.notes,
    )
    positions = None if lens_positions_dpt is None else [float(v) for v in lens_positions_dpt]
    if any(v is not None for v in (focal_length_mm, f_number, pixel_pitch_mm, positions)):
        stack = stack.with_optics(
            focal_length_mm=focal_length_mm,
            f_number=f_number,
            pixel_pitch_mm=pixel_pitch_mm,
            lens_positions_dpt=positions,
        )
    return stack


@dataclass
class _Source:
    """What a stack's files and stack.json say, before any frame is decoded."""

    files: list[Path]
    info: list[FrameInfo]
    camera: CameraInfo
    where: str  # for messages
    color: str | None = None  # None: from the frames' dtype
    partial: bool = False
    extra: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def _stack_source(source, glob: str | None) -> _Source:
    """The files of ``source`` (see :func:`read_stack`) and what is known about them."""
    if not isinstance(source, (str, os.PathLike)):
        files = [Path(p) for p in source]
        if not files:
            raise StackError("an empty list of files is not a stack")
        return _Source(files, [FrameInfo(file=p.name) for p in files], CameraInfo(),
                       f"{files[0].parent}/ ({len(files)} files)")
    path = Path(source)
    where = str(path)
    if not path.exists():
        raise StackError(f"{path}: no such stack (folder or stack.json) ")
    if path.is_file() and path.name == STACK_JSON:
        path = path.parent
    if path.is_dir() and (os.path.lexists(path / STACK_JSON)) and not (path / STACK_JSON).is_file():
        # a stack.json that is not a file would otherwise be skipped, and the folder read as
        # plain images without their lens positions
        raise StackError(f"{path / STACK_JSON} {_not_a_file(path / STACK_JSON)}; it must be "
                         "the stack's JSON file (or remove it to read the folder as images)")
    if path.is_dir() and (path / STACK_JSON).is_file():
        return _recorded_source(path, where)
    if path.is_dir():
        files, notes = _frames_in_folder(path, glob)
        return _Source(files, [FrameInfo(file=p.name) for p in files], CameraInfo(), where,
                       notes=notes)
    if path.is_file():
        return _Source([path], [FrameInfo(file=path.name)], CameraInfo(), where)
    raise StackError(f"{path}: not a folder or image file")


def _recorded_source(path: Path, where: str) -> _Source:
    """A recorded stack's folder: its stack.json checked, its frame files listed."""
    doc = _load_stack_json(path / STACK_JSON)
    camera = CameraInfo.from_json(doc.get("camera") or {})
    color = doc.get("color", "srgb")
    if color not in COLORS:
        raise StackError(f"{path / STACK_JSON}: color must be one of {COLORS}, got {color!r}")
    frames_doc = doc.get("frames")
    if not isinstance(frames_doc, list) or not frames_doc:
        raise StackError(f"{path / STACK_JSON}: 'frames' must be a non-empty list")
    info = [FrameInfo.from_json(f, i) for i, f in enumerate(frames_doc)]
    for i, f in enumerate(info):
        if not isinstance(f.file, str) or not f.file or Path(f.file).name != f.file:
            raise StackError(
                f"{path / STACK_JSON}: frames[{i}].file must be a file name inside the stack "
                f"folder, got {f.file!r}"
            )
    files = [path / f.file for f in info]  # type: ignore[operator]
    _check_frame_files(files, path)
    extra = {k: v for k, v in doc.items() if k not in ("version", "camera", "color", "frames", "partial")}
    return _Source(files, info, camera, where, color=color,
                   partial=bool(doc.get("partial", False)), extra=extra)


def _load_stack_json(path: Path) -> dict[str, Any]:
    try:
        doc = loads_json(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise StackError(f"{path}: unreadable ({exc})") from None
    except ValueError as exc:
        raise StackError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise StackError(f"{path}: must hold a JSON object")
    version = doc.get("version")
    if version != FORMAT_VERSION:
        raise StackError(
            f"{path}: unknown stack format version {version!r}; this focusd reads version "
            f"{FORMAT_VERSION} (upgrade focusd, or fix 'version')"
        )
    return doc


# ---------------------------------------------------------------------------------------
# Writing


def frame_file_name(index: int, count: int, dtype: np.dtype) -> str:
    digits = max(3, len(str(count - 1)))
    ext = ".exr" if np.dtype(dtype).kind == "f" else ".png"
    return f"frame_{index:0{digits}d}{ext}"


def write_stack(stack: FocalStack, directory: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write a recorded stack atomically.

    Frames go to ``frame_NNN.png`` (8/16-bit sRGB) or ``frame_NNN.exr`` (float linear) in a hidden
    temporary sibling of ``directory``, with ``stack.json`` last; everything is fsynced and the
    folder renamed into place, so a crash leaves either the old state or the complete new stack.

    Returns the stack directory.
    """
    target = Path(directory)
    if target.exists() and not overwrite:
        raise StackError(f"{target}: already exists (set overwrite to replace it)",
                         parameter="overwrite")
    parent = target.parent if str(target.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=parent))
    try:
        info = []
        z = len(stack)
        for i, frame_info in enumerate(stack.info):
            name = frame_file_name(i, z, stack.frames.dtype)
            pixels = stack.frames[i]
            write_image(tmp / name, pixels)
            info.append(dataclasses.replace(frame_info, file=name))
        doc = FocalStack.to_json(stack)
        doc["frames"] = [f.to_json() for f in info]
        write_bytes_atomic(tmp / STACK_JSON, (json.dumps(doc, indent=1) + "\n").encode())
        fsync_path(tmp)
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".old", dir=parent))
            old.rmdir()
            os.replace(target, old)
            os.replace(tmp, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, target)
        fsync_path(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


# ---------------------------------------------------------------------------------------
# Summary


def describe_stack(stack: FocalStack) -> dict[str, Any]:
    """A JSON-friendly summary: frames, size, dtype, lens range and spacing, f-numbers, optics."""
    z, h, w, c = stack.shape
    positions = stack.lens_positions_dpt()
    summary: dict[str, Any] = {
        "source": stack.source,
        "frames": z,
        "width": w,
        "height": h,
        "channels": c,
        "dtype": str(stack.frames.dtype),
        "color": stack.color,
        "megabytes": round(stack.nbytes / 1e6, 2),
        "partial": stack.partial,
        "camera_model": stack.camera.model,
        "focal_length_mm": stack.camera.focal_length_mm,
        "f_number": stack.camera.f_number,
        "pixel_pitch_mm": stack.camera.pixel_pitch_mm,
        "optics_missing": stack.camera.missing() + ([] if positions is not None else ["lens_positions_dpt"]),
    }
    if positions is not None:
        ordered = np.sort(np.unique(positions))
        steps = np.diff(ordered)
        summary["lens_range_dpt"] = [float(ordered[0]), float(ordered[-1])]
        summary["focus_range_m"] = [
            (1.0 / float(ordered[-1])) if ordered[-1] > 0 else math.inf,
            (1.0 / float(ordered[0])) if ordered[0] > 0 else math.inf,
        ]
        if steps.size:
            summary["spacing_dpt"] = {
                "min": float(steps.min()),
                "max": float(steps.max()),
                "mean": float(steps.mean()),
                "even": bool(np.allclose(steps, steps.mean(), rtol=0.02, atol=1e-9)),
            }
        order = np.diff(positions)
        summary["order"] = (
            "near-to-far" if np.all(order < 0) else "far-to-near" if np.all(order > 0) else "mixed"
        )
    f_numbers = stack.f_numbers()
    if f_numbers is not None:
        summary["f_numbers"] = sorted({float(v) for v in f_numbers})
    summary["notes"] = list(stack.notes)
    return summary
