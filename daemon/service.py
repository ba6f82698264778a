"""The running daemon: triggers -> sweep -> processing worker -> job folder.

Threads and processes:

* main thread: blocks SIGTERM/SIGINT/SIGUSR1/SIGHUP and takes them with ``sigtimedwait`` (no
  async handlers racing the other threads); SIGUSR1 is a trigger, SIGTERM/SIGINT shut down.
* capture thread: owns the camera. Waits for a trigger, sweeps straight into a shared-memory
  segment (reused across jobs, never copied) and queues it for processing. It alone sends ``WATCHDOG=1``: while idle,
  each wait; while sweeping, each frame; after a camera failure, only once a probe frame
  arrives again (a hung camera stops the pings and systemd restarts us).
* processing thread: hands stacks to the :class:`~focusd.daemon.worker.ProcessingWorker` child
  process, then finishes the job folder (``job.json`` with status, timings, errors) and applies
  retention.
* control thread(s) and the button thread: turn requests and presses into triggers.

Only one sweep ever runs on the camera; a trigger while one runs is queued (``triggers.
queue_size``, default 1) or refused with ``busy``.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import queue
import select
import signal
import threading
import time
import types
from collections import deque
from typing import Any

from focusd.daemon.backend import Busy
from focusd.daemon.config import Config, ConfigError, check_output_dir, socket_mode
from focusd.daemon.notify import Notifier
from focusd.daemon.outputs import JobStore, OutputError
from focusd.daemon.worker import (
    ProcessingSpec,
    ProcessingWorker,
    SegmentPool,
    SharedStack,
)
from focusd.pipeline.errors import FocusdError

log = logging.getLogger("focusd")

SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1, signal.SIGHUP)
FINISHED_OK = ("ok",)


def _private_copy(stack):
    """The stack with its own frames (for holders that outlive the job's shared segment)."""
    import copy

    own = copy.copy(stack)
    own.frames = stack.frames.copy()
    own.info = list(stack.info)
    own.extra = dict(stack.extra)
    return own


class Job:
    """One capture: from trigger to finished folder."""

    def __init__(self, job_id: str, trigger: str):
        self.id = job_id
        self.trigger = trigger
        self.created = time.time()
        self.state = "queued"  # queued, sweeping, processing, done
        self.stage = "queued"
        self.status: str | None = None  # ok, failed, partial, cancelled (when done)
        self.errors: list[dict[str, str]] = []
        self.timings: dict[str, float] = {}
        self.path: str | None = None
        self.done = threading.Event()
        self.shared: SharedStack | None = None
        self.spec: ProcessingSpec | None = None
        self.stack_summary: dict[str, Any] = {}
        self.sweep_info: dict[str, Any] = {}
        self.marks: dict[str, float] = {"triggered": time.monotonic()}
        self.frames_done = 0
        self.frames_total = 0
        self.result: dict[str, Any] = {}

    def error(self, stage: str, exc: BaseException | str) -> None:
        if isinstance(exc, BaseException):
            self.errors.append({"stage": stage, "type": type(exc).__name__, "message": str(exc)})
        else:
            self.errors.append({"stage": stage, "type": "error", "message": exc})

    def summary(self) -> dict[str, Any]:
        out = {"job": self.id, "state": self.state, "stage": self.stage, "trigger": self.trigger}
        if self.status is not None:
            out["status"] = self.status
        if self.path:
            out["path"] = self.path
        if self.errors:
            out["error"] = self.errors[-1]["message"]
        if self.state == "sweeping":
            out["frames"] = f"{self.frames_done}/{self.frames_total}"
        return out


class Service:
    """The daemon. ``run()`` blocks until SIGTERM/SIGINT (or :meth:`shutdown`), returns 0."""

    def __init__(self, config: Config, *, notifier: Notifier | None = None):
        self.config = config
        self.notifier = notifier or Notifier()
        self.spec = ProcessingSpec.from_config(config)
        self.store: JobStore | None = None
        self.camera = None
        self.focus = None
        self.plan = None
        self.worker = ProcessingWorker()
        self.control = None
        self.http = None  # the web interface (focusd.daemon.web.server), when [http] listen is set
        self.on_stack = None  # callable(job_id, stack) after each sweep (the web editor's RAM copy)
        self.button = None
        self._triggers: queue.Queue[Job] = queue.Queue(maxsize=max(1, config.triggers.queue_size))
        # Stacks in RAM (sweeping, awaiting or in processing) are bounded by these slots; the
        # processing queue itself holds only jobs that own a slot (or no stack at all).
        self._stack_slots = threading.Semaphore(config.service.max_pending_stacks)
        self._processing: queue.Queue[Job | None] = queue.Queue()
        self._stacks_in_ram = 0
        self._segments = SegmentPool(keep=config.service.max_pending_stacks)
        self._lock = threading.RLock()
        self._current: Job | None = None
        self._jobs: dict[str, Job] = {}  # in flight (queued, sweeping, processing)
        self._recent: deque[Job] = deque(maxlen=32)
        self._cancel = threading.Event()
        self._stopping = threading.Event()
        self._camera_ok = False
        self._camera_error: str | None = None
        self._counts = {"ok": 0, "failed": 0, "partial": 0, "recorded": 0, "cancelled": 0,
                        "refused": 0}
        self._threads: list[threading.Thread] = []
        self._fatal: BaseException | None = None
        self.started_at = time.time()
        self.ping_interval_s = self.notifier.ping_interval_s(default=1.0)

    # -- start -------------------------------------------------------------------------
    def start(self) -> None:
        cfg = self.config
        check_output_dir(cfg)
        from focusd.daemon.outputs import FolderLock

        # before anything is touched: the clean-up below would delete another daemon's work
        self._folder_lock = FolderLock(cfg.outputs.directory)
        from focusd.daemon.control import check_socket_path

        check_socket_path(cfg.triggers.socket)  # refused now, before a worker or camera starts
        self.store = JobStore(cfg.outputs.directory)
        stale = self.store.clean_stale()
        if stale:
            log.info("outputs: removed %d unfinished folder(s) left by a previous run", len(stale))
        self._open_camera()
        self._plan()
        check_output_dir(cfg, needed_bytes=self.plan.nbytes() or 0)
        self.worker.start()
        from focusd.daemon.control import ControlServer

        self.control = ControlServer(cfg.triggers.socket, self.handle_request,
                                     mode=socket_mode(cfg),
                                     max_request_bytes=cfg.triggers.max_request_bytes)
        self.control.start()
        if cfg.http.listen:
            from focusd.daemon.backend import ServiceBackend
            from focusd.daemon.web.server import HttpServer

            backend = ServiceBackend(self)
            self.on_stack = backend.stacks.put if cfg.http.keep_last_stack else None
            self.http = HttpServer(backend, cfg)
            url = self.http.start()
            log.info("http: web interface on %s%s", url,
                     " (token required: `focusd status` shows the link)"
                     if self.http.token_required else "")
        if cfg.triggers.button != "none":
            from focusd.daemon.button import ButtonWatcher, open_source

            t = cfg.triggers
            source = open_source(t.button, pin=t.button_pin, chip=t.button_chip,
                                 active_low=t.button_active_low, fifo=t.button_fifo)
            self.button = ButtonWatcher(source, t.debounce_ms / 1000.0,
                                        lambda: self._trigger_quietly("button"))
            self.button.start()
        for target, name in ((self._capture_loop, "capture"), (self._processing_loop, "processing")):
            thread = threading.Thread(target=self._guard, args=(target,), name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        log.info("ready: camera %s, %d-slice sweep %.3g..%.3g dpt, outputs %s, socket %s",
                 self.camera.name, self.plan.slices, self.plan.far_dpt, self.plan.near_dpt,
                 cfg.outputs.directory, cfg.triggers.socket)
        self.notifier.ready(self._status_text())

    def check(self) -> None:
        """What ``run`` checks before it serves, for ``focusd run --check``: the output folder,
        the camera options (the driver constructed with them, no device opened), the sweep plan
        and the memory and disk it needs. Nothing is locked, bound or written. ConfigError (or
        the output folder's error) names the first problem."""
        check_output_dir(self.config)
        self._open_camera(open_devices=False)
        from focusd.drivers.errors import DriverError

        try:
            self._plan()
        except DriverError as exc:  # a range only the device knows (an uncalibrated V4L2 lens)
            raise ConfigError(f"{self.config.source}: [sweep]: --check cannot plan the sweep "
                              f"without opening the camera ({exc})") from exc
        check_output_dir(self.config, needed_bytes=self.plan.nbytes() or 0)

    def _open_camera(self, *, open_devices: bool = True) -> None:
        from focusd.drivers import camera_class, open_focus

        cam = self.config.camera
        try:
            if cam.focus_driver and open_devices:
                self.focus = self._open_focus(open_focus)
            options = dict(cam.options)
            if "size" in options and isinstance(options["size"], list):
                options["size"] = tuple(options["size"])
            if self.focus is not None and cam.driver == "sim":
                options["lens_follows"] = self.focus  # the simulated lens shows the motor's focus
            camera = camera_class(cam.driver)(**options)
            self.camera = camera.open() if open_devices else camera
        except TypeError as exc:
            raise ConfigError(f"{self.config.source}: camera.options: {exc}; see the driver's "
                              "documented options") from exc
        except ValueError as exc:
            if isinstance(exc, FocusdError) and not isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"{self.config.source}: camera: {exc}") from exc
        self._camera_ok = True

    def _open_focus(self, open_focus):
        options = dict(self.config.camera.focus_options)
        port = str(options.get("port", ""))
        if self.config.camera.focus_driver == "serial" and port.startswith("simfw://") \
                and "calibration" not in options:
            # A simulated firmware (what `focusd capture --focus-port simfw://NAME` uses).
            import argparse

            from focusd.daemon.commands.capture import open_focus_from_args

            return open_focus_from_args(argparse.Namespace(
                focus_port=port, focus_protocol=options.get("protocol", "grbl"),
                focus_calibration=None))
        return open_focus(self.config.camera.focus_driver, **options)

    def _plan(self) -> None:
        from focusd.daemon.sweep import plan_sweep

        s = self.config.sweep
        info = self.camera.camera_info()
        optics = None
        if all(info.get(k) for k in ("focal_length_mm", "f_number", "pixel_pitch_mm")):
            optics = types.SimpleNamespace(**{k: info[k] for k in
                                              ("focal_length_mm", "f_number", "pixel_pitch_mm")})
        try:
            self.plan = plan_sweep(
                self.focus.focus_range if self.focus else self.camera.focus_range,
                near_dpt=s.near_dpt, far_dpt=s.far_dpt, slices=s.slices,
                max_blur_px=s.max_blur_px, optics=optics, presweep=s.presweep,
                frame_shape=self.camera.frame_shape, frame_dtype=self.camera.frame_dtype)
        except ValueError as exc:  # FocusRangeError, SweepPlanError
            rng = self.camera.focus_range
            raise ConfigError(f"{self.config.source}: [sweep]: {exc} (the lens reaches "
                              f"{rng.far_dpt:g}..{rng.near_dpt:g} dpt)") from exc

    # -- main loop -----------------------------------------------------------------------
    def run(self) -> int:
        # Python-level handlers: the C handler may run in any thread (numpy's and OpenCV's pools
        # included), the Python one always runs in this thread, which only queues the signal.
        signals: deque[int] = deque()
        wake_r, wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        previous = {sig: signal.signal(sig, lambda signo, _frame: signals.append(signo))
                    for sig in SIGNALS}
        old_wakeup = signal.set_wakeup_fd(wake_w, warn_on_full_buffer=False)
        try:
            try:
                self.start()
            except BaseException:
                self._teardown()
                raise
            try:
                self._main_loop(signals, wake_r)
            finally:
                self.shutdown()
        finally:
            signal.set_wakeup_fd(old_wakeup)
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            os.close(wake_r)
            os.close(wake_w)
        return 0

    def _main_loop(self, signals: deque[int], wake_fd: int) -> None:
        while not self._stopping.is_set():
            select.select([wake_fd], [], [], 0.25)
            try:
                os.read(wake_fd, 512)
            except BlockingIOError:
                pass
            if self._fatal is not None:
                raise self._fatal
            while signals:
                signo = signals.popleft()
                if signo == signal.SIGUSR1:
                    if self.config.triggers.sigusr1:
                        self._trigger_quietly("signal")
                elif signo == signal.SIGHUP:
                    log.info("SIGHUP ignored: restart the service to reload the configuration")
                else:
                    log.info("%s: shutting down", signal.Signals(signo).name)
                    return

    def _guard(self, target) -> None:
        try:
            target()
        except BaseException as exc:  # a bug in a loop: stop the daemon, let systemd restart it
            log.exception("%s thread failed", threading.current_thread().name)
            self._fatal = exc

    # -- triggers ------------------------------------------------------------------------
    def trigger(self, source: str) -> Job:
        """Queue a capture; raises Busy when the queue is full or the daemon is stopping."""
        if self._stopping.is_set():
            raise Busy("focusd is shutting down")
        with self._lock:  # the only producer: a full check here cannot race another put
            busy = self._triggers.full() or (
                self.config.triggers.queue_size == 0 and self._current is not None)
            if busy:
                self._counts["refused"] += 1
                if self.config.triggers.queue_size == 0:
                    raise Busy("a capture is running (triggers.queue_size = 0)")
                raise Busy(f"a capture is running and {self._triggers.maxsize} more are queued; "
                           "try again when it finishes")
            job = Job(self.store.next_job_id(), source)
            self._triggers.put_nowait(job)
            self._jobs[job.id] = job
        log.info("job %s: queued (trigger: %s)", job.id, source)
        return job

    def _trigger_quietly(self, source: str) -> None:
        try:
            self.trigger(source)
        except Busy as exc:
            log.info("trigger (%s) refused: %s", source, exc)

    # -- capture ------------------------------------------------------------------------
    def _ping(self) -> None:
        if self._camera_ok:
            self.notifier.watchdog()

    def _capture_loop(self) -> None:
        next_probe = 0.0
        while not self._stopping.is_set():
            if not self._camera_ok and time.monotonic() >= next_probe:
                self._probe_camera()
                next_probe = time.monotonic() + self.config.camera.recover_interval_s
            self._ping()
            try:
                job = self._triggers.get(timeout=self.ping_interval_s)
            except queue.Empty:
                continue
            if self._stopping.is_set():
                self._finish_unstarted(job, "daemon shutting down")
                break
            if not self._camera_ok:
                job.error("sweep", f"camera unavailable: {self._camera_error}")
                job.status = "failed"
                self._queue_processing(job)
                continue
            job.state = job.stage = "waiting for memory"
            while not self._stack_slots.acquire(timeout=self.ping_interval_s):
                self._ping()  # back-pressure from processing, not a fault
            with self._lock:
                self._stacks_in_ram += 1
            if self._stopping.is_set():
                self._release_slot()
                self._finish_unstarted(job, "daemon shutting down")
                break
            self._sweep(job)
            if job.shared is None:
                self._release_slot()
        while True:  # shutting down: queued jobs never start
            try:
                self._finish_unstarted(self._triggers.get_nowait(), "daemon shutting down")
            except queue.Empty:
                break
        self._processing.put(None)

    def _finish_unstarted(self, job: Job, why: str) -> None:
        job.state, job.stage, job.status = "done", "cancelled", "cancelled"
        job.error("queue", why)
        self._finish(job)

    def _sweep(self, job: Job) -> None:
        from focusd.daemon.sweep import SweepOptions, run_sweep
        from focusd.drivers.errors import SweepAborted

        with self._lock:
            self._current = job
            self._cancel.clear()
            if self._stopping.is_set():  # shutdown began meanwhile: abort at the first frame
                self._cancel.set()
        job.state = job.stage = "sweeping"
        job.frames_total = self.plan.slices
        self._status()
        log.info("job %s: sweep started (%d slices)", job.id, self.plan.slices)
        t0 = time.monotonic()
        job.marks["sweep_start"] = t0

        def on_frame(index, _frame):
            job.frames_done = index + 1
            self._ping()

        stack = None
        shared = None
        try:
            if not self.camera.is_open:
                self.camera.open()
            shared = self._shared_segment(job)
            if shared is None:
                self._queue_processing(job)
                return
            # Straight into the shared segment the worker reads: the stack is never copied.
            stack = run_sweep(
                self.camera, self.plan, focus=self.focus, cancel=self._cancel, on_frame=on_frame,
                out=shared.frames,
                options=SweepOptions(timeout_s=self.config.camera.frame_timeout_s))
        except SweepAborted as exc:
            stack = exc.stack
            if self._cancel.is_set():
                job.status = "partial" if stack is not None else "cancelled"
                job.error("sweep", str(exc))
                log.info("job %s: %s", job.id, exc)
            else:
                job.status = "failed"
                cause = exc.__cause__ or exc
                job.error("sweep", cause)
                self._camera_failed(cause)
                log.error("job %s: sweep failed: %s", job.id, cause)
        except Exception as exc:  # noqa: BLE001 - any driver failure fails this job only
            job.status = "failed"
            job.error("sweep", exc)
            self._camera_failed(exc)
            log.error("job %s: sweep failed: %s", job.id, exc)
        finally:
            with self._lock:
                self._current = None
        job.timings["sweep_s"] = round(time.monotonic() - t0, 4)
        if stack is None and shared is not None:
            shared.release()
        if stack is not None:
            job.sweep_info = dict(stack.extra.get("sweep", {}))
            job.stack_summary = {"slices": len(stack), "shape": list(stack.shape),
                                 "dtype": stack.frames.dtype.name, "partial": stack.partial,
                                 "lens_positions_dpt": [f.lens_position_dpt for f in stack.info]}
            t1 = time.monotonic()
            if self.on_stack is not None and not stack.partial:
                try:  # the web editor keeps the last stack; never fail the capture for it
                    # Its own copy: the segment goes back to the pool for the next capture.
                    self.on_stack(job.id, _private_copy(stack))
                except Exception:  # noqa: BLE001
                    log.exception("job %s: on_stack hook failed", job.id)
            shared.publish(stack)  # metadata only: the frames are already in the segment
            job.shared = shared
            job.timings["share_s"] = round(time.monotonic() - t1, 4)
            # Partial stacks are recorded, not composited (replay them later if wanted).
            job.spec = self.spec if not stack.partial else \
                dataclasses.replace(self.spec, composite=False)
            del stack
            if job.status is None:
                log.info("job %s: sweep done in %.2f s", job.id, job.timings["sweep_s"])
        self._queue_processing(job)

    def _shared_segment(self, job: Job) -> SharedStack | None:
        """A shared-memory segment for one sweep of the plan (None: this job failed)."""
        import numpy as np

        shape = (self.plan.slices, *self.camera.frame_shape)
        try:
            return SharedStack.empty(shape, np.dtype(self.camera.frame_dtype),
                                     pool=self._segments)
        except OSError as exc:  # /dev/shm full or too small: this job fails, not the daemon
            job.status = "failed"
            job.error("share", f"cannot allocate the stack in shared memory "
                      f"({exc.strerror or exc}); check free space in /dev/shm")
            log.error("job %s: %s", job.id, job.errors[-1]["message"])
            return None

    def _queue_processing(self, job: Job) -> None:
        job.state = "processing"
        job.stage = "waiting for the worker" if job.shared is not None else "recording"
        self._status()
        self._processing.put(job)

    def _release_slot(self) -> None:
        with self._lock:
            self._stacks_in_ram -= 1
        self._stack_slots.release()

    def _camera_failed(self, exc: BaseException) -> None:
        self._camera_ok = False
        self._camera_error = str(exc)
        self._status()

    def _probe_camera(self) -> None:
        """Reopen the camera and wait for one frame; pings resume only when it arrives."""
        try:
            self.camera.close()
        except Exception:  # noqa: BLE001 - already broken
            pass
        try:
            self.camera.open()
            self.camera.capture_frame(timeout_s=self.config.camera.frame_timeout_s)
        except Exception as exc:  # noqa: BLE001
            self._camera_error = str(exc)
            log.warning("camera: still unavailable: %s", exc)
            return
        self._camera_ok = True
        self._camera_error = None
        log.info("camera: recovered")
        self._status()

    # -- processing ---------------------------------------------------------------------
    def _processing_loop(self) -> None:
        while True:
            job = self._processing.get()
            if job is None:
                return
            self._process(job)

    def _process(self, job: Job) -> None:
        building = None
        try:
            building = self.store.begin(job.id)
            if job.shared is not None and self._stopping.is_set() and job.spec.composite:
                # Shutting down: the worker's deadline is for the job it already has; a stack
                # still waiting is recorded for `focusd replay` instead of being lost.
                job.spec = dataclasses.replace(job.spec, composite=False, save_stack=True)
                job.status = "recorded"
                job.error("processing", "skipped: the daemon was shutting down; the stack is "
                          "saved in stack/ (process it with focusd replay)")
            if job.shared is not None:
                job.stage = "processing"
                self._status()
                t0 = time.monotonic()
                job.marks["process_start"] = t0
                try:
                    result = self.worker.run(job.shared, building, job.spec, job.id,
                                             self.config.processing.timeout_s)
                    job.timings.update({f"{k}_s" if not k.endswith("_s") else k: v
                                        for k, v in result.get("timings_s", {}).items()})
                    job.result = result
                    if job.status is None:
                        job.status = "ok"
                except FocusdError as exc:
                    job.status = "failed"
                    # name files by where they will be, not by the hidden build folder
                    message = str(exc).replace(str(building), str(self.store.job_path(job.id)))
                    job.errors.append({"stage": "processing", "type": type(exc).__name__,
                                       "message": message})
                    log.error("job %s: processing failed: %s", job.id, message)
                    self._keep_stack(job, building)
                finally:
                    job.timings["process_s"] = round(time.monotonic() - t0, 4)
                    job.shared.release()
                    job.shared = None
                    self._release_slot()
            if job.status is None:
                job.status = "failed"
            job.timings["total_s"] = round(time.monotonic() - job.marks["triggered"], 4)
            if "sweep_start" in job.marks:
                job.timings["capture_to_result_s"] = round(
                    time.monotonic() - job.marks["sweep_start"], 4)
            path = self.store.commit(building, job.id, self._job_doc(job))
            job.path = str(path)
            # One line per job with every stage's time, for the journal (no progress bars here).
            log.info("job %s: %s; %s", job.id, job.status,
                     ", ".join(f"{k.removesuffix('_s')} {v:.2f} s"
                               for k, v in job.timings.items() if isinstance(v, int | float)))
        except OutputError as exc:
            job.status = "failed"
            job.error("outputs", exc)
            log.error("job %s: %s", job.id, exc)
        finally:
            if job.shared is not None:
                job.shared.release()
                job.shared = None
                self._release_slot()
        self._retention(job)
        job.state = "done"
        job.stage = job.status or "failed"
        self._finish(job)

    def _keep_stack(self, job: Job, building) -> None:
        """After the worker failed: a stack that was to be saved (or a partial one) and is not
        complete in the job folder is written from the daemon's copy of the frames, which are
        still in shared memory (the worker saves before it aligns them in place)."""
        from pathlib import Path

        from focusd.daemon.worker import STACK_DIR, attach_stack
        from focusd.pipeline.stack import STACK_JSON, write_stack

        partial = bool(job.shared.descriptor and job.shared.descriptor.get("partial"))
        target = Path(building) / STACK_DIR
        if not (job.spec.save_stack or partial) or (target / STACK_JSON).is_file():
            return
        for leftover in Path(building).glob(f".{STACK_DIR}.*"):  # the worker's half-written copy
            _remove_tree(leftover)
        try:
            stack, shm = attach_stack(job.shared.descriptor)
            try:
                write_stack(stack, target)
            finally:
                del stack
                shm.close()
        except (FocusdError, OSError) as exc:
            job.error("outputs", f"the stack could not be saved either: {exc}")
            log.error("job %s: the stack could not be saved either: %s", job.id, exc)
            return
        job.result = {**(job.result or {}), "files": [f"{STACK_DIR}/"]}
        job.errors.append({"stage": "outputs", "type": "StackKept",
                           "message": "the worker failed; the daemon saved the captured stack in "
                                      "stack/ (process it with focusd replay)"})
        log.info("job %s: the captured stack was saved by the daemon", job.id)

    def _job_doc(self, job: Job) -> dict[str, Any]:
        from focusd.daemon import __version__

        result = job.result
        return {
            "job": job.id,
            "status": job.status,
            "trigger": job.trigger,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(job.created)),
            "timings_s": job.timings,
            "errors": job.errors,
            "files": result.get("files", []),
            "stack": job.stack_summary,
            "sweep": job.sweep_info,
            "pipeline": {"settings": result.get("settings"),
                         "reference_index": result.get("reference_index"),
                         "timings_s": result.get("pipeline_timings_s")},
            "processing": dataclasses.asdict(job.spec) if job.spec else None,
            "camera": self.camera.camera_info() if self.camera is not None else None,
            "focusd_version": __version__,
        }

    def _retention(self, job: Job) -> None:
        r = self.config.retention
        if not (r.max_jobs or r.max_gb):
            return
        try:
            removed = self.store.enforce_retention(max_jobs=r.max_jobs,
                                                   max_bytes=int(r.max_gb * 1e9),
                                                   protect={job.id})
        except OSError as exc:
            log.warning("retention failed: %s", exc)
            return
        for name in removed:
            log.info("job %s: removed by retention", name)

    def _finish(self, job: Job) -> None:
        with self._lock:
            self._jobs.pop(job.id, None)
            self._recent.append(job)
            self._counts[job.status or "failed"] = self._counts.get(job.status or "failed", 0) + 1
        level = logging.INFO if job.status in ("ok", "partial", "recorded", "cancelled") \
            else logging.ERROR
        log.log(level, "job %s: %s%s", job.id, job.status,
                f" -> {job.path}" if job.path else "")
        job.done.set()
        self._status()

    # -- status --------------------------------------------------------------------------
    def _status_text(self) -> str:
        if self._stopping.is_set():
            return "stopping"
        with self._lock:
            active = [j for j in self._jobs.values() if j.state != "queued"]
            queued = sum(1 for j in self._jobs.values() if j.state == "queued")
        camera = "camera ok" if self._camera_ok else f"camera FAILED ({self._camera_error})"
        if active:
            parts = [f"job {j.id}: {j.stage}" for j in active]
            return "; ".join(parts) + (f"; {queued} queued" if queued else "") + f"; {camera}"
        done = sum(self._counts[k] for k in ("ok", "failed", "partial"))
        return f"idle; {done} jobs done; {camera}"

    def _status(self) -> None:
        self.notifier.status(self._status_text())

    def status(self) -> dict[str, Any]:
        with self._lock:
            jobs = [j.summary() for j in self._jobs.values()]
            recent = [j.summary() for j in list(self._recent)[-5:]]
            current = self._current.summary() if self._current else None
        return {
            "ok": True,
            "state": "stopping" if self._stopping.is_set() else ("sweeping" if current else "idle"),
            "status_text": self._status_text(),
            "camera": {"ok": self._camera_ok, "error": self._camera_error,
                       "name": getattr(self.camera, "name", None)},
            "current": current,
            "jobs": jobs,
            "queued": self._triggers.qsize(),
            "stacks_in_ram": self._stacks_in_ram,
            "max_stacks_in_ram": self.config.service.max_pending_stacks,
            "queue_size": self._triggers.maxsize,
            "recent": recent,
            "counts": dict(self._counts),
            "worker_pid": self.worker.pid,
            "worker_starts": self.worker.starts,
            "pid": os.getpid(),
            "uptime_s": round(time.time() - self.started_at, 1),
            "outputs": self.config.outputs.directory,
            "sweep": {"slices": self.plan.slices, "near_dpt": self.plan.near_dpt,
                      "far_dpt": self.plan.far_dpt} if self.plan else None,
            "http": self.http.info() if self.http is not None else None,
        }

    # -- control requests ----------------------------------------------------------------
    def handle_request(self, request: dict[str, Any]):
        cmd = request["cmd"]
        if cmd == "status":
            return {**self.status(), "final": True}
        if cmd == "capture":
            return self._capture_request(bool(request.get("wait", False)))
        if cmd == "cancel":
            with self._lock:
                current = self._current
                if current is not None:
                    self._cancel.set()
            return {"ok": True, "final": True, "cancelled": current.id if current else None}
        if cmd == "list":
            with self._lock:
                active = [j.summary() for j in self._jobs.values()]
            return {"ok": True, "final": True, "jobs": self.store.list_jobs(), "active": active}
        if cmd == "get":
            job_id = request.get("job")
            if not isinstance(job_id, str):
                return {"ok": False, "final": True, "error": 'get needs "job": "<job id>"'}
            with self._lock:
                live = self._jobs.get(job_id)
            if live is not None:
                return {"ok": True, "final": True, **live.summary()}
            try:
                doc = self.store.read_job(job_id)
            except OutputError as exc:
                return {"ok": False, "final": True, "error": str(exc)}
            return {"ok": True, "final": True, "job": job_id, "state": "done",
                    "status": doc.get("status"), "path": str(self.store.job_path(job_id)),
                    "doc": doc}
        return {"ok": False, "final": True, "error": f"unknown cmd {cmd!r}"}

    def _capture_request(self, wait: bool):
        try:
            job = self.trigger("socket")
        except Busy as exc:
            return {"ok": False, "final": True, "status": "busy", "error": str(exc)}
        accepted = {"ok": True, "final": not wait, **job.summary()}
        if not wait:
            return accepted

        def replies():
            yield accepted
            job.done.wait()
            yield {"ok": job.status == "ok", "final": True, **job.summary()}

        return replies()

    # -- stop ------------------------------------------------------------------------
    def shutdown(self) -> None:
        if self._stopping.is_set() and not self._threads:
            return
        with self._lock:
            self._stopping.set()
            self._cancel.set()
        self.notifier.stopping("stopping")
        log.info("stopping: no new triggers; aborting any running sweep")
        if self.control is not None:
            self.control.stop()
        if self.http is not None:
            self.http.stop()
        if self.button is not None:
            self.button.stop()
        deadline = time.monotonic() + self.config.service.shutdown_deadline_s
        self.worker.deadline = deadline
        for thread in self._threads:
            thread.join(timeout=max(0.1, deadline - time.monotonic()) + 10)
        self._threads.clear()
        self._teardown()
        log.info("stopped")

    def _teardown(self) -> None:
        self.worker.stop()
        self._segments.close()
        for device in (self.camera, self.focus):
            if device is not None:
                try:
                    device.close()
                except Exception:  # noqa: BLE001
                    pass
        if self.control is not None:
            self.control.stop()
        if self.http is not None:
            self.http.stop()
        lock = getattr(self, "_folder_lock", None)
        if lock is not None:
            lock.release()
        self.notifier.close()


def _remove_tree(path) -> None:
    import shutil

    if os.path.isdir(path) and not os.path.islink(path):
        shutil.rmtree(path, ignore_errors=True)
    else:
        try:
            os.unlink(path)
        except OSError:
            pass
