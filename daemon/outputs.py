"""Job folders: named by time and sequence, built hidden, renamed into place complete; retention.

Layout under the output root::

    20261213-051500-0003/        a finished job (status in job.json: ok, failed, partial...)
        job.json
        allfocus.jpg, allfocus.tif, depth.exr, depth.png, reduced-<name>.jpg, stack/...
    .20261213-051501-0004.tmp/   a job being written (never counted, never deleted by retention)

A job folder is written under its hidden temporary name, every file fsynced, ``job.json`` last,
then renamed in one step, so readers see the complete folder or nothing. Retention deletes the
oldest finished jobs first (renamed to a hidden name before removal, so deletion is atomic too).
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from focusd.pipeline.errors import FocusdError
from focusd.pipeline.io import fsync_path, loads_json, write_bytes_atomic

log = logging.getLogger("focusd.outputs")

JOB_JSON = "job.json"
JOB_ID_RE = re.compile(r"^(\d{8})-(\d{6})-(\d{4,})$")
_TEMP_SUFFIX = ".tmp"
_DELETING_PREFIX = ".deleting-"


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# Read once at import (single-threaded then): os.umask() can only be read by setting it.
_UMASK = _read_umask()


class OutputError(FocusdError, OSError):
    """A job folder could not be written (disk full, permissions)."""


def fsync_tree(path: Path) -> None:
    """fsync every file and folder below ``path`` (files first, then their folders)."""
    for dirpath, _dirnames, filenames in os.walk(path, topdown=False):
        for name in filenames:
            fsync_path(Path(dirpath) / name)
        fsync_path(Path(dirpath))


def folder_bytes(path: Path) -> int:
    total = 0
    for dirpath, _dirnames, filenames in os.walk(path):
        for name in filenames:
            try:
                total += (Path(dirpath) / name).lstat().st_size
            except OSError:
                pass
    return total


LOCK_FILE = ".focusd.lock"


class FolderLock:
    """An exclusive advisory lock (``flock``) on an output folder's ``.focusd.lock``, held for
    the life of a daemon: a second daemon on the same folder is refused before it touches
    anything (its start-up clean-up would delete the first one's jobs in progress). The file
    holds the holder's pid, for the message."""

    def __init__(self, root: str | os.PathLike):
        import fcntl

        self.path = Path(root) / LOCK_FILE
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise OutputError(f"{self.path}: cannot open the folder's lock file "
                              f"({exc.strerror or exc}); check permissions") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise OutputError(f"{Path(root)}: another focusd (pid {holder}) is using this output "
                              "folder; stop it or choose another outputs.directory") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock
            self._fd = None


class JobStore:
    """The output root: allocates job ids, builds job folders atomically, lists and prunes them.

    Thread-safe. ``clock`` returns seconds since the epoch (injectable for tests); ids use UTC.
    """

    def __init__(self, root: str | os.PathLike, *, clock=time.time):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._clock = clock
        self._lock = threading.Lock()
        self._sizes: dict[str, int] = {}
        self._seq = max((self._seq_of(name) for name in self._job_names()), default=0)

    # -- ids ----------------------------------------------------------------------------
    @staticmethod
    def _seq_of(name: str) -> int:
        m = JOB_ID_RE.match(name)
        return int(m.group(3)) if m else 0

    def _job_names(self) -> list[str]:
        try:
            names = [e.name for e in os.scandir(self.root) if e.is_dir() and JOB_ID_RE.match(e.name)]
        except FileNotFoundError:
            return []
        return sorted(names, key=lambda n: (self._seq_of(n), n))

    def next_job_id(self) -> str:
        """A new id ``YYYYMMDD-HHMMSS-NNNN`` (UTC time, sequence continuing the folder's)."""
        with self._lock:
            self._seq += 1
            stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(self._clock()))
            return f"{stamp}-{self._seq:04d}"

    # -- building -----------------------------------------------------------------------
    def begin(self, job_id: str) -> Path:
        """Create the hidden folder a job is built in."""
        if not JOB_ID_RE.match(job_id):
            raise ValueError(f"not a job id: {job_id!r}")
        try:
            return Path(tempfile.mkdtemp(prefix=f".{job_id}.", suffix=_TEMP_SUFFIX, dir=self.root))
        except OSError as exc:
            raise OutputError(f"{self.root}: cannot create a job folder ({exc.strerror or exc})") from exc

    def commit(self, building: Path, job_id: str, doc: dict[str, Any]) -> Path:
        """Write ``job.json`` into the building folder, fsync everything, rename it to ``job_id``.

        On failure (e.g. ENOSPC) the building folder is removed and OutputError raised: the job
        then leaves no folder at all, and earlier jobs are untouched.
        """
        target = self.root / job_id
        try:
            doc = dict(doc)
            doc.setdefault("job", job_id)
            data = (json.dumps(doc, indent=1, sort_keys=True, default=_json_default) + "\n").encode()
            write_bytes_atomic(building / JOB_JSON, data)
            os.chmod(building, 0o777 & ~_UMASK)  # mkdtemp made it private
            fsync_tree(building)
            os.rename(building, target)
            fsync_path(self.root)
        except OSError as exc:
            shutil.rmtree(building, ignore_errors=True)
            raise OutputError(
                f"job {job_id}: cannot finish its folder in {self.root} ({exc.strerror or exc}); "
                "check free space and permissions"
            ) from exc
        with self._lock:
            self._sizes.pop(job_id, None)
        return target

    def abandon(self, building: Path) -> None:
        shutil.rmtree(building, ignore_errors=True)

    def clean_stale(self) -> list[str]:
        """Remove hidden folders left by a crash (building or deleting). Call before any job runs."""
        removed = []
        for entry in os.scandir(self.root):
            if entry.is_dir() and entry.name.startswith(".") and (
                entry.name.endswith(_TEMP_SUFFIX) or entry.name.startswith(_DELETING_PREFIX)
            ):
                shutil.rmtree(entry.path, ignore_errors=True)
                removed.append(entry.name)
        # a stack's half-written copy inside a finished job (a worker killed while saving,
        # before the daemon kept stacks itself): the job's own record says what it holds
        for name in self._job_names():
            for entry in os.scandir(self.root / name):
                if entry.is_dir() and entry.name.startswith(".stack.") and (
                    entry.name.endswith(_TEMP_SUFFIX) or entry.name.endswith(".old")
                ):
                    shutil.rmtree(entry.path, ignore_errors=True)
                    removed.append(f"{name}/{entry.name}")
        return removed

    # -- reading ------------------------------------------------------------------------
    def job_path(self, job_id: str) -> Path:
        if not JOB_ID_RE.match(job_id):
            raise OutputError(f"not a job id: {job_id!r} (expected YYYYMMDD-HHMMSS-NNNN)")
        return self.root / job_id

    def read_job(self, job_id: str) -> dict[str, Any]:
        path = self.job_path(job_id) / JOB_JSON
        try:
            return loads_json(path.read_text())
        except FileNotFoundError:
            raise OutputError(f"job {job_id}: no such job in {self.root}") from None
        except (OSError, ValueError) as exc:
            raise OutputError(f"job {job_id}: unreadable job.json ({exc})") from None

    def list_jobs(self) -> list[dict[str, Any]]:
        """Finished jobs, oldest first: id, status, path."""
        out = []
        for name in self._job_names():
            try:
                doc = loads_json((self.root / name / JOB_JSON).read_text())
                status = doc.get("status", "unknown")
            except (OSError, ValueError):
                status = "unreadable"
            out.append({"job": name, "status": status, "path": str(self.root / name)})
        return out

    # -- retention ----------------------------------------------------------------------
    def job_bytes(self, job_id: str) -> int:
        with self._lock:
            size = self._sizes.get(job_id)
        if size is None:
            size = folder_bytes(self.root / job_id)
            with self._lock:
                self._sizes[job_id] = size  # finished folders never change
        return size

    def enforce_retention(self, *, max_jobs: int = 0, max_bytes: int = 0,
                          protect: set[str] | frozenset[str] = frozenset()) -> list[str]:
        """Delete the oldest finished jobs until at most ``max_jobs`` remain and they take at
        most ``max_bytes`` (0 = no limit). Jobs in ``protect`` and folders being built are kept.
        Returns the ids removed."""
        names = self._job_names()
        removable = [n for n in names if n not in protect]
        total = sum(self.job_bytes(n) for n in names) if max_bytes else 0
        count = len(names)
        removed = []
        for name in removable:  # oldest first
            over_count = max_jobs and count > max_jobs
            over_bytes = max_bytes and total > max_bytes
            if not (over_count or over_bytes):
                break
            size = self.job_bytes(name) if max_bytes else 0
            doomed = self.root / f"{_DELETING_PREFIX}{name}"
            try:
                os.rename(self.root / name, doomed)
            except OSError as exc:
                log.warning("retention: cannot remove job %s: %s", name, exc)
                continue
            shutil.rmtree(doomed, ignore_errors=True)
            with self._lock:
                self._sizes.pop(name, None)
            count -= 1
            total -= size
            removed.append(name)
        return removed


def _json_default(value: Any) -> Any:
    try:
        import numpy as np

        if isinstance(value, np.generic):
            return value.item()
        if isinstance(value, np.ndarray):
            return value.tolist()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (set, frozenset, tuple)):
        return list(value)
    return repr(value)
