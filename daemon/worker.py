"""Processing: one function turns a focal stack into a job's output files, run in a separate process.

* :func:`process_stack` is THE processing step (the daemon, ``focusd replay`` and tests all use it):
  it runs the pipeline of :func:`focusd.pipeline.process.composite_stack` (its cached form
  :class:`~focusd.pipeline.process.PreparedStack`: align and depth once for every requested depth
  of field) and writes the all-in-focus image, the
  depth map and the reduced depth-of-field presets, each with its metadata, into a job folder.
* :class:`ProcessingWorker` runs it in a child process so a long composite never stalls the next
  capture or the watchdog. The stack travels through :mod:`multiprocessing.shared_memory` (the
  daemon sweeps straight into the segment, nothing goes through pickling); a crash or a hang of the child fails that job
  only, and the next job gets a fresh child.
"""

from __future__ import annotations

import dataclasses
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import time
import traceback
from dataclasses import dataclass
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any

import numpy as np

from focusd.pipeline.errors import FocusdError
from focusd.pipeline.io import to_jsonable
from focusd.pipeline.stack import CameraInfo, FocalStack, FrameInfo

log = logging.getLogger("focusd.worker")

STACK_DIR = "stack"


class ProcessingFailed(FocusdError, RuntimeError):
    """Processing raised an error (the message carries the original type and text)."""


class WorkerCrashed(FocusdError, RuntimeError):
    """The processing process died (killed, out of memory, segfault) during a job."""


class WorkerTimeout(FocusdError, TimeoutError):
    """Processing exceeded its deadline; the process was killed."""


@dataclass(frozen=True)
class ProcessingSpec:
    """What to compute and write for one stack: plain, picklable data (not the config object).

    ``reduced`` holds dicts with ``name`` and ``focus_dpt`` (or ``focus_index``, a slice number,
    for stacks without lens positions) + ``f_number`` or ``k``; ``halo``
    None follows the preset (off for "preview"). Optics
    overrides fill in what a stack does not carry. ``composite=False`` only records the stack
    (used for partial stacks on shutdown).
    """

    preset: str = "balanced"
    halo: bool | None = None  # None: the preset decides
    reduced: tuple[dict, ...] = ()
    allfocus_formats: tuple[str, ...] = ("jpeg", "tiff")
    reduced_formats: tuple[str, ...] = ("jpeg",)
    depth: bool = True
    save_stack: bool = False
    jpeg_quality: int = 92
    focal_length_mm: float | None = None
    f_number: float | None = None
    pixel_pitch_mm: float | None = None
    composite: bool = True

    @classmethod
    def from_config(cls, config) -> ProcessingSpec:
        p, o = config.processing, config.outputs
        return cls(
            preset=p.preset,
            halo=p.halo,
            reduced=tuple(dataclasses.asdict(r) for r in p.reduced),
            allfocus_formats=tuple(o.allfocus_formats),
            reduced_formats=tuple(o.reduced_formats),
            depth=o.depth,
            save_stack=o.save_stack,
            jpeg_quality=o.jpeg_quality,
            focal_length_mm=p.focal_length_mm,
            f_number=p.f_number,
            pixel_pitch_mm=p.pixel_pitch_mm,
        )


_EXTENSIONS = {"jpeg": ".jpg", "tiff": ".tif", "exr": ".exr", "png": ".png"}


# -- the processing step ----------------------------------------------------------------------

def _optics_of(stack: FocalStack, spec: ProcessingSpec) -> FocalStack:
    if any(v is not None for v in (spec.focal_length_mm, spec.f_number, spec.pixel_pitch_mm)):
        cam = stack.camera
        return stack.with_optics(
            focal_length_mm=cam.focal_length_mm or spec.focal_length_mm,
            f_number=cam.f_number or spec.f_number,
            pixel_pitch_mm=cam.pixel_pitch_mm or spec.pixel_pitch_mm,
        )
    return stack


def _version() -> str:
    from focusd.daemon import __version__

    return __version__


def process_stack(stack: FocalStack, out_dir: str | os.PathLike, spec: ProcessingSpec, *,
                  job_id: str | None = None) -> dict[str, Any]:
    """Compute and write a job's outputs for ``stack`` into ``out_dir`` (an existing folder).

    Files: ``allfocus.<ext>`` per ``spec.allfocus_formats``, ``depth.exr`` (float32 dioptres) and
    ``depth.png`` (colourised), ``reduced-<name>.<ext>`` per preset and format, ``stack/`` (the
    recorded stack) when ``spec.save_stack`` or the stack is partial. Every image carries
    metadata: job, focusd version, optics, lens positions, pipeline settings.

    The frames of ``stack`` are aligned in place (they are not reused after this call).

    Returns a JSON-friendly dict: ``files`` (names), ``timings_s`` (per stage), ``settings``
    (the pipeline's), ``reference_index``. Errors propagate (the caller records them).
    """
    from focusd.daemon.output_images import (
        stack_metadata,
        value_scale,
        write_composite,
        write_depth,
        write_depth_picture,
    )
    from focusd.pipeline.stack import write_stack

    out = Path(out_dir)
    timings: dict[str, float] = {}
    files: list[str] = []
    result: dict[str, Any] = {"files": files, "timings_s": timings}
    stack = _optics_of(stack, spec)
    base_meta = stack_metadata(stack, job=job_id)

    if spec.save_stack or stack.partial:
        t0 = time.perf_counter()
        write_stack(stack, out / STACK_DIR)
        timings["save_stack"] = round(time.perf_counter() - t0, 4)
        files.append(f"{STACK_DIR}/")
    if not spec.composite:
        return result
    if len(stack) < 2:
        raise ProcessingFailed(f"a stack of {len(stack)} slice cannot be composited; "
                               "capture at least 2 slices")

    from focusd.pipeline.process import PreparedStack

    scale = value_scale(stack.frames.dtype)
    t0 = time.perf_counter()
    # Align and measure depth once; every requested depth of field reuses them. The frames
    # are aligned in place (copy=False: one stack in memory, not two): they were recorded
    # above if asked, the web editor keeps its own copy, and the shared segment is this
    # job's alone, so nothing reads the unaligned frames after this.
    prepared = PreparedStack(stack, preset=spec.preset, copy=False)
    timings["prepare"] = round(time.perf_counter() - t0, 4)
    t0 = time.perf_counter()
    allfocus = prepared.composite(mode="allfocus", halo_correction=spec.halo)
    timings["composite_allfocus"] = round(time.perf_counter() - t0, 4)
    settings = to_jsonable(allfocus.settings)
    result["settings"] = settings
    result["reference_index"] = int(allfocus.reference_index)
    result["pipeline_timings_s"] = to_jsonable(allfocus.timings)
    result["units"] = allfocus.units

    t0 = time.perf_counter()
    meta = {**base_meta, "kind": "allfocus", "settings": settings}
    for fmt in spec.allfocus_formats:
        name = f"allfocus{_EXTENSIONS[fmt]}"
        write_composite(out / name, allfocus.image, color=stack.color, scale=scale,
                        metadata=meta, quality=spec.jpeg_quality)
        files.append(name)
    if spec.depth:
        depth = np.ascontiguousarray(np.nan_to_num(allfocus.depth_map, nan=0.0), dtype=np.float32)
        units = allfocus.depth_units
        depth_meta = {**base_meta, "settings": settings}
        write_depth(out / "depth.exr", depth, units=units, metadata=depth_meta)
        files.append("depth.exr")
        # Colours span the depths present, not the whole sweep (recorded in the metadata).
        write_depth_picture(out / "depth.png", depth, units=units, metadata=depth_meta)
        files.append("depth.png")
    timings["write_allfocus"] = round(time.perf_counter() - t0, 4)

    for preset in spec.reduced:
        t0 = time.perf_counter()
        reduced = prepared.composite(mode="reduced", focus_dpt=preset.get("focus_dpt"),
                                     focus_index=preset.get("focus_index"),
                                     f_number_virtual=preset.get("f_number"), k=preset.get("k"),
                                     halo_correction=spec.halo)
        meta = {**base_meta, "kind": "reduced", "preset": dict(preset),
                "settings": to_jsonable(reduced.settings)}
        for fmt in spec.reduced_formats:
            name = f"reduced-{preset['name']}{_EXTENSIONS[fmt]}"
            write_composite(out / name, reduced.image, color=stack.color, scale=scale,
                            metadata=meta, quality=spec.jpeg_quality)
            files.append(name)
        timings[f"reduced_{preset['name']}"] = round(time.perf_counter() - t0, 4)
    return result


# -- shared memory transfer -------------------------------------------------------------------

class SegmentPool:
    """Shared-memory segments kept for reuse: a fresh segment costs a page fault per 4 KiB on
    the first copy (about 0.5 s for a 32-slice 2304x1296 stack), a reused one only the memcpy.

    Holds at most ``keep`` idle segments; :meth:`close` unlinks them.
    """

    def __init__(self, keep: int = 2):
        self.keep = keep
        self._idle: list[shared_memory.SharedMemory] = []
        self._lock = threading.Lock()
        self.created = 0

    def take(self, nbytes: int) -> shared_memory.SharedMemory:
        with self._lock:
            fitting = [s for s in self._idle if s.size >= nbytes]
            if fitting:
                shm = min(fitting, key=lambda s: s.size)
                self._idle.remove(shm)
                return shm
        self.created += 1
        return new_segment(nbytes)

    def give(self, shm: shared_memory.SharedMemory) -> None:
        with self._lock:
            if len(self._idle) < self.keep:
                self._idle.append(shm)
                return
        _unlink(shm)

    def close(self) -> None:
        with self._lock:
            idle, self._idle = self._idle, []
        for shm in idle:
            _unlink(shm)


def new_segment(nbytes: int) -> shared_memory.SharedMemory:
    """A fresh shared-memory segment with its pages reserved now: on a full /dev/shm this raises
    OSError (ENOSPC) here, instead of SIGBUS-killing the daemon when a frame is stored."""
    shm = shared_memory.SharedMemory(create=True, size=max(1, nbytes))
    fd = getattr(shm, "_fd", -1)
    if fd >= 0 and hasattr(os, "posix_fallocate"):
        try:
            os.posix_fallocate(fd, 0, shm.size)
        except OSError:
            _unlink(shm)
            raise
    return shm


def _unlink(shm: shared_memory.SharedMemory) -> None:
    try:
        try:
            shm.close()
        except BufferError:
            # A view of the segment is still alive (e.g. in a reference cycle through a
            # traceback): collect it; failing that, the mapping goes when the last view does.
            import gc

            gc.collect()
            try:
                shm.close()
            except BufferError:
                log.warning("shared memory %s: a view is still alive; unlinked, not unmapped",
                            shm.name)
    finally:
        try:
            shm.unlink()
        except FileNotFoundError:
            pass


class SharedStack:
    """A stack's frames in a shared-memory segment, plus its metadata.

    Two ways in:

    * ``SharedStack(stack, pool=...)`` copies an existing stack's frames into a segment;
    * ``SharedStack.empty(shape, dtype, pool=...)`` takes a segment first and exposes
      :attr:`frames`, a writeable ``(Z, H, W, C)`` view of it to capture into
      (``run_sweep(..., out=shared.frames)``); :meth:`publish` then records the stack's metadata,
      without copying when the stack's frames are the first slices of that view (a partial or
      pre-sweep-narrowed stack is).

    The daemon owns the segment: it creates it (or takes one from ``pool``), hands
    :attr:`descriptor` (small, picklable) to the worker, and gives it back or unlinks it when
    the job is over (:meth:`release`).
    """

    def __init__(self, stack: FocalStack | None = None, *,
                 pool: SegmentPool | None = None) -> None:
        self.pool = pool
        self.shm: shared_memory.SharedMemory | None = None
        self.frames: np.ndarray | None = None
        self.descriptor: dict[str, Any] | None = None
        self.nbytes = 0
        self.copied = False
        if stack is not None:
            self._take(stack.frames.shape, stack.frames.dtype)
            self.publish(stack)

    @classmethod
    def empty(cls, shape: tuple[int, ...], dtype: Any, *,
              pool: SegmentPool | None = None) -> SharedStack:
        """A segment for a ``shape`` stack of ``dtype``, its view in :attr:`frames` (not zeroed:
        a reused segment holds the previous job's pixels)."""
        shared = cls(pool=pool)
        shared._take(tuple(int(v) for v in shape), np.dtype(dtype))
        return shared

    def _take(self, shape: tuple[int, ...], dtype: np.dtype) -> None:
        nbytes = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
        self.shm = self.pool.take(nbytes) if self.pool is not None else new_segment(nbytes)
        self.frames = np.ndarray(shape, dtype=dtype, buffer=self.shm.buf)

    def holds(self, frames: np.ndarray) -> bool:
        """Whether ``frames`` are the first slices of this segment (what the worker will see)."""
        return (self.frames is not None and frames.dtype == self.frames.dtype
                and frames.flags.c_contiguous and frames.shape[1:] == self.frames.shape[1:]
                and frames.shape[0] <= self.frames.shape[0]
                and frames.__array_interface__["data"][0]
                == self.frames.__array_interface__["data"][0])

    def publish(self, stack: FocalStack) -> None:
        """Record ``stack`` for the worker: its metadata, and its frames unless already here
        (copied in only when the stack was captured elsewhere)."""
        frames = stack.frames
        if not self.holds(frames):
            if self.shm is None or frames.nbytes > self.shm.size:
                raise ValueError(f"a {frames.shape} {frames.dtype} stack does not fit the "
                                 f"{0 if self.shm is None else self.shm.size}-byte segment")
            view = np.ndarray(frames.shape, dtype=frames.dtype, buffer=self.shm.buf)
            view[...] = frames
            del view
            self.copied = True
        self.descriptor = {
            "shm": self.shm.name,
            "shape": list(frames.shape),
            "dtype": frames.dtype.str,
            "info": [f.to_json() for f in stack.info],
            "camera": stack.camera.to_json(),
            "color": stack.color,
            "partial": stack.partial,
            "extra": stack.extra,
            "source": stack.source,
        }
        self.nbytes = frames.nbytes
        # Our own view goes now: no exported buffer may outlive the segment's close().
        self.frames = None

    def release(self) -> None:
        self.frames = None
        if self.shm is None:
            return
        shm, self.shm = self.shm, None
        if self.pool is not None:
            self.pool.give(shm)
        else:
            _unlink(shm)


def attach_stack(descriptor: dict[str, Any]) -> tuple[FocalStack, shared_memory.SharedMemory]:
    """The worker's view of a shared stack (no copy). Close the returned segment when done."""
    shm = shared_memory.SharedMemory(name=descriptor["shm"])
    frames = np.ndarray(tuple(descriptor["shape"]), dtype=np.dtype(descriptor["dtype"]),
                        buffer=shm.buf)
    info = [FrameInfo.from_json(f, i) for i, f in enumerate(descriptor["info"])]
    stack = FocalStack(frames, info, CameraInfo.from_json(descriptor["camera"]),
                       color=descriptor["color"], partial=descriptor["partial"],
                       extra=descriptor["extra"], source=descriptor["source"])
    return stack, shm


# -- the worker process -----------------------------------------------------------------------

def _worker_main(conn) -> None:
    # Ctrl-C reaches the whole process group: the daemon decides, the worker ignores it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    # A file-size limit must fail the write (EFBIG, like a full disk), not kill the process.
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    conn.send(("ready", os.getpid()))
    try:  # load the pipeline now, while idle, not on the first capture's clock
        import focusd.pipeline.process  # noqa: F401
    except ImportError:
        pass  # reported with the first job that needs it
    while True:
        try:
            message = conn.recv()
        except EOFError:
            return
        if message is None:
            return
        descriptor, out_dir, spec, job_id = message
        shm = None
        try:
            stack, shm = attach_stack(descriptor)
            result = process_stack(stack, out_dir, spec, job_id=job_id)
            del stack
            conn.send(("ok", result))
        except BaseException as exc:  # noqa: BLE001 - report everything to the daemon
            conn.send(("error", {"type": type(exc).__name__, "message": str(exc),
                                 "traceback": traceback.format_exc(limit=8)}))
        finally:
            if shm is not None:
                try:
                    shm.close()
                except BufferError:
                    pass  # a view still alive; the segment goes when the daemon unlinks it


class ProcessingWorker:
    """One long-lived child process running :func:`process_stack` for the daemon.

    ``run(shared, out_dir, spec, job_id, timeout_s)`` blocks the calling thread (the daemon's
    processing thread) until the result arrives, the child dies (:class:`WorkerCrashed`) or the
    deadline passes (:class:`WorkerTimeout`, child killed). A dead child is replaced on the next
    call.
    """

    def __init__(self, *, start_method: str = "spawn", start_timeout_s: float = 60.0):
        self._ctx = multiprocessing.get_context(start_method)
        self._start_timeout_s = start_timeout_s
        self._proc = None
        self._conn = None
        self.deadline: float | None = None  # monotonic; set by shutdown to cut jobs short
        self.starts = 0

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None and self._proc.is_alive() else None

    def start(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            return
        self._discard()
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_worker_main, args=(child,), name="focusd-worker",
                                 daemon=True)
        proc.start()
        child.close()
        ready = multiprocessing.connection.wait([parent, proc.sentinel],
                                                timeout=self._start_timeout_s)
        if parent not in ready:
            proc.kill()
            proc.join(5)
            raise WorkerCrashed(f"processing worker did not start (exit code {proc.exitcode})")
        kind, _pid = parent.recv()
        self._proc, self._conn = proc, parent
        self.starts += 1
        log.info("worker: processing process %d started", proc.pid)

    def _discard(self) -> None:
        if self._conn is not None:
            self._conn.close()
        if self._proc is not None:
            self._proc.join(0.1)
        self._proc, self._conn = None, None

    def run(self, shared: SharedStack, out_dir: Path, spec: ProcessingSpec, job_id: str,
            timeout_s: float) -> dict[str, Any]:
        self.start()
        assert self._proc is not None and self._conn is not None
        proc, conn = self._proc, self._conn
        try:
            conn.send((shared.descriptor, str(out_dir), spec, job_id))
        except OSError as exc:
            self._kill()
            raise WorkerCrashed(f"processing worker unreachable ({exc})") from exc
        give_up = time.monotonic() + timeout_s
        while True:
            limit = give_up if self.deadline is None else min(give_up, self.deadline)
            remaining = limit - time.monotonic()
            if remaining <= 0:
                self._kill()
                if self.deadline is not None and self.deadline < give_up:
                    raise WorkerTimeout("processing stopped: shutdown deadline reached")
                raise WorkerTimeout(f"processing took longer than {timeout_s:g} s "
                                    "(processing.timeout_s); worker killed")
            ready = multiprocessing.connection.wait([conn, proc.sentinel],
                                                    timeout=min(remaining, 0.5))
            if conn in ready:
                try:
                    kind, payload = conn.recv()
                except (EOFError, OSError):
                    ready = [proc.sentinel]
                else:
                    if kind == "ok":
                        return payload
                    raise ProcessingFailed(f"{payload['type']}: {payload['message']}",
                                           ) from _RemoteError(payload["traceback"])
            if proc.sentinel in ready:
                proc.join(1)
                code = proc.exitcode
                self._discard()
                how = f"killed by signal {-code}" if code is not None and code < 0 else \
                    f"exit code {code}"
                raise WorkerCrashed(f"processing worker died during the job ({how})")

    def _kill(self) -> None:
        if self._proc is not None:
            self._proc.kill()
            self._proc.join(5)
        self._discard()

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._proc is None:
            return
        try:
            self._conn.send(None)
        except OSError:
            pass
        self._proc.join(timeout_s)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)
        self._discard()


class _RemoteError(Exception):
    """The worker's traceback, chained to ProcessingFailed for the log."""


# -- replay: the same processing path on recorded stacks --------------------------------------

def replay_one(source: str, out_root: str, job_id: str, spec: ProcessingSpec,
               read_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Read one stack (recorded, or a plain folder of images) and process it into a job folder
    exactly as a live capture would be. Runs in the caller's process (a pool worker for
    ``focusd replay --workers N``). Returns the job summary; failures are recorded, not raised.
    """
    from focusd.daemon.outputs import JobStore, OutputError
    from focusd.pipeline.stack import describe_stack, read_stack

    store = JobStore(out_root)
    building = store.begin(job_id)
    started = time.time()
    doc: dict[str, Any] = {"job": job_id, "trigger": "replay", "source": str(source),
                           "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
                           "processing": dataclasses.asdict(spec), "errors": [],
                           "focusd_version": _version()}
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    try:
        stack = read_stack(source, **(read_options or {}))
        timings["read_s"] = round(time.perf_counter() - t0, 4)
        doc["stack"] = to_jsonable(describe_stack(stack))
        doc["camera"] = stack.camera.to_json()
        t1 = time.perf_counter()
        result = process_stack(stack, building, spec, job_id=job_id)
        timings["process_s"] = round(time.perf_counter() - t1, 4)
        timings.update({f"{k}_s": v for k, v in result["timings_s"].items()})
        doc.update(files=result["files"], pipeline={
            "settings": result.get("settings"), "reference_index": result.get("reference_index"),
            "timings_s": result.get("pipeline_timings_s")})
        doc["status"] = "ok"
    except Exception as exc:  # noqa: BLE001 - one bad stack must not stop the others
        doc["status"] = "failed"
        message = str(exc).replace(str(building), str(store.job_path(job_id)))
        doc["errors"].append({"stage": "replay", "type": type(exc).__name__, "message": message})
    timings["total_s"] = round(time.perf_counter() - t0, 4)
    doc["timings_s"] = timings
    summary = {"job": job_id, "source": str(source), "status": doc["status"],
               "errors": doc["errors"], "timings_s": timings, "path": None}
    try:
        summary["path"] = str(store.commit(building, job_id, doc))
    except OutputError as exc:
        summary["status"] = "failed"
        summary["errors"] = [*doc["errors"], {"stage": "outputs", "type": type(exc).__name__,
                                              "message": str(exc)}]
    return summary
