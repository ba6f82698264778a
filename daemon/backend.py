"""What the web interface needs from the capture service, in a module both import.

:mod:`focusd.daemon.service` raises :class:`Busy` and builds a :class:`ServiceBackend` for the
web server; :mod:`focusd.daemon.web.server` serves any object with the :class:`Backend`
methods (the tests give it lookalikes). Neither module imports the other.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any, Protocol

from focusd.daemon.outputs import OutputError
from focusd.daemon.web.editor import EditError
from focusd.pipeline.errors import FocusdError


class Busy(FocusdError, RuntimeError):
    """A trigger arrived while the capture queue was full."""


class NotEditable(EditError):
    """The job has no stack to edit (not the last capture, no stack/ in its folder)."""


class Backend(Protocol):
    """The daemon as the HTTP API sees it."""

    config: Any

    def status(self) -> dict[str, Any]: ...
    def capture(self) -> dict[str, Any]: ...
    def cancel(self) -> dict[str, Any]: ...
    def list_jobs(self) -> dict[str, Any]: ...
    def job(self, job_id: str) -> dict[str, Any]: ...
    def job_dir(self, job_id: str) -> Path: ...
    def editable(self, job_id: str) -> bool: ...
    def load_stack(self, job_id: str): ...


class RecentStacks:
    """The last captures' stacks, kept in RAM so they are editable at once (thread-safe)."""

    def __init__(self, max_stacks: int = 1):
        self.max_stacks = max_stacks
        self._lock = threading.Lock()
        self._stacks: OrderedDict[str, Any] = OrderedDict()

    def put(self, job_id: str, stack) -> None:
        if self.max_stacks <= 0:
            return
        with self._lock:
            self._stacks[job_id] = stack
            while len(self._stacks) > self.max_stacks:
                self._stacks.popitem(last=False)

    def get(self, job_id: str):
        with self._lock:
            return self._stacks.get(job_id)

    def __contains__(self, job_id: str) -> bool:
        with self._lock:
            return job_id in self._stacks


class ServiceBackend:
    """Adapter from the HTTP API to a :class:`~focusd.daemon.service.Service`."""

    def __init__(self, service):
        self.service = service
        self.config = service.config
        self.stacks = RecentStacks(1 if self.config.http.keep_last_stack else 0)

    def status(self) -> dict[str, Any]:
        doc = self.service.status()
        http = dict(doc.get("http") or {})
        http.pop("token", None)  # never over HTTP
        return {**doc, "http": http}

    def capture(self) -> dict[str, Any]:
        return self.service.trigger("web").summary()

    def cancel(self) -> dict[str, Any]:
        return self.service.handle_request({"cmd": "cancel"})

    def list_jobs(self) -> dict[str, Any]:
        reply = self.service.handle_request({"cmd": "list"})
        jobs = []
        for job in reply.get("jobs", []):
            jobs.append({"job": job["job"], "status": job["status"],
                         "editable": self.editable(job["job"])})
        active = [{**a, "editable": self.editable(a["job"])} for a in reply.get("active", [])]
        return {"jobs": jobs, "active": active}

    def job(self, job_id: str) -> dict[str, Any]:
        reply = self.service.handle_request({"cmd": "get", "job": job_id})
        if not reply.get("ok"):
            raise OutputError(reply.get("error", f"job {job_id}: unknown"))
        reply = {k: v for k, v in reply.items() if k not in ("final", "path")}
        reply["editable"] = self.editable(job_id)
        return reply

    def job_dir(self, job_id: str) -> Path:
        return self.service.store.job_path(job_id)

    def editable(self, job_id: str) -> bool:
        return job_id in self.stacks or (self.job_dir(job_id) / "stack" / "stack.json").is_file()

    def load_stack(self, job_id: str):
        stack = self.stacks.get(job_id)
        if stack is None:
            folder = self.job_dir(job_id) / "stack"
            if not (folder / "stack.json").is_file():
                raise NotEditable(
                    f"job {job_id} cannot be edited: its stack is not in RAM (only the last "
                    "capture is) and its folder has no stack/; set outputs.save_stack = true "
                    "to keep stacks")
            from focusd.pipeline.stack import read_stack

            stack = read_stack(folder)
        p, cam = self.config.processing, stack.camera
        missing = {k: getattr(p, k) for k in ("focal_length_mm", "f_number", "pixel_pitch_mm")
                   if getattr(cam, k) is None and getattr(p, k) is not None}
        return stack.with_optics(**missing) if missing else stack
