"""``focusd run`` as a real process: sd_notify, control socket, button, job folders, faults.

Every test starts the daemon with the simulated camera at 160x120 and a NOTIFY_SOCKET we bind
ourselves, and talks to it only from outside (socket, signals, fifo, /proc).
"""

from __future__ import annotations

import json
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from focusd.daemon.control import request
from focusd.pipeline.io import read_image
from focusd.pipeline.stack import read_stack

SIM = 'camera.options={scene="layers", size=[160, 120], timing={realtime=false}}'


class Daemon:
    """A ``focusd run`` subprocess plus the sd_notify messages it sends."""

    def __init__(self, tmp_path: Path, *overrides: str, watchdog_usec: int | None = 400_000):
        self.dir = tmp_path
        self.out = tmp_path / "out"
        self.sock = tmp_path / "c.sock"
        self.fifo = tmp_path / "button.fifo"
        self.notify_path = tmp_path / "notify.sock"
        self.messages: list[tuple[float, str]] = []
        self._notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._notify.bind(str(self.notify_path))
        self._notify.settimeout(0.2)
        self._stop = threading.Event()
        self._reader = threading.Thread(target=self._read_notify, daemon=True)
        self._reader.start()
        env = dict(os.environ, NOTIFY_SOCKET=str(self.notify_path), PYTHONUNBUFFERED="1")
        env.pop("WATCHDOG_PID", None)
        if watchdog_usec:
            env["WATCHDOG_USEC"] = str(watchdog_usec)
        args = [sys.executable, "-m", "focusd.daemon.cli", "run", "--output", str(self.out),
                "--socket", str(self.sock), "--set", SIM, "--set", "sweep.slices=6"]
        for o in overrides:
            args += ["--set", o]
        self.log_path = tmp_path / "daemon.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     cwd=tmp_path)
        self.wait_message("READY=1", timeout=60)

    def _read_notify(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._notify.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            now = time.monotonic()
            for line in data.decode().split("\n"):
                self.messages.append((now, line))

    def lines(self, prefix: str) -> list[tuple[float, str]]:
        return [(t, m) for t, m in list(self.messages) if m.startswith(prefix)]

    def wait_message(self, prefix: str, *, timeout: float = 20, after: float = 0.0) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, m in self.lines(prefix):
                if t >= after:
                    return m
            if self.proc.poll() is not None:
                raise AssertionError(f"daemon exited ({self.proc.returncode}):\n{self.log()}")
            time.sleep(0.02)
        raise AssertionError(f"no {prefix!r} within {timeout} s; got {self.messages[-10:]}\n"
                             f"{self.log()}")

    def wait_count(self, prefix: str, count: int, *, timeout: float = 20,
                   after: float = 0.0) -> list[float]:
        """The arrival times of the first ``count`` messages with ``prefix`` after ``after``,
        waiting for them (an event, not a fixed sleep)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            times = [t for t, _ in self.lines(prefix) if t >= after]
            if len(times) >= count:
                return times[:count]
            if self.proc.poll() is not None:
                raise AssertionError(f"daemon exited ({self.proc.returncode}):\n{self.log()}")
            time.sleep(0.02)
        raise AssertionError(f"fewer than {count} {prefix!r} within {timeout} s\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def ask(self, **req):
        return request(self.sock, req, timeout_s=30)

    def wait_job(self, job_id: str, timeout: float = 60) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            reply = self.ask(cmd="get", job=job_id)
            if reply.get("state") == "done":
                return reply
            time.sleep(0.05)
        raise AssertionError(f"job {job_id} not done within {timeout} s:\n{self.log()}")

    def wait_idle(self, timeout: float = 60) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            status = self.ask(cmd="status")
            if not status["jobs"]:
                return status
            time.sleep(0.05)
        raise AssertionError(f"daemon not idle within {timeout} s")

    def rss_kb(self) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise AssertionError("no VmRSS")

    def stop(self, sig=signal.SIGTERM, timeout: float = 60) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self._stop.set()
            self._reader.join(2)
            self._notify.close()
            self._log.close()
        return rc


def _hidden_leftovers(out: Path) -> list[str]:
    """Hidden files a job left (the folder's lock file is the daemon's, not a job's)."""
    return [p.name for p in out.rglob(".*") if p != out / ".focusd.lock"]


def _check_image_outputs(folder: Path, job_id: str) -> dict:
    doc = json.loads((folder / "job.json").read_text())
    assert doc["status"] == "ok", doc
    for name in ("allfocus.jpg", "allfocus.tif", "depth.exr", "depth.png"):
        assert name in doc["files"]
        pixels, meta = read_image(folder / name)
        assert pixels.shape[:2] == (120, 160)
        assert meta["job"] == job_id and meta["software"].startswith("focusd ")
        assert len(meta["lens_positions_dpt"]) == 6
        assert meta["camera"]["focal_length_mm"] > 0
        assert meta["settings"]["preset"] == "balanced"
    assert read_image(folder / "allfocus.jpg")[0].dtype == np.uint8
    assert read_image(folder / "allfocus.tif")[0].dtype == np.uint16
    depth, meta = read_image(folder / "depth.exr")
    assert depth.dtype == np.float32 and meta["units"] == "dpt"
    positions = meta["lens_positions_dpt"]
    assert min(positions) - 0.5 <= float(np.median(depth)) <= max(positions) + 0.5
    assert {"sweep_s", "process_s", "capture_to_result_s"} <= set(doc["timings_s"])
    return doc


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("d")
    d = Daemon(tmp, "triggers.button=\"fifo\"", f"triggers.button_fifo=\"{tmp / 'button.fifo'}\"",
               "triggers.debounce_ms=20", 'processing.reduced=[{name="near", focus_dpt=6.0, '
               'f_number=1.0}, {name="far", focus_dpt=1.0, f_number=1.0}]')
    yield d
    assert d.stop() == 0, d.log()


def test_ready_watchdog_and_a_socket_capture(daemon):
    ready = daemon.wait_message("READY=1")
    assert ready == "READY=1"
    start = time.monotonic()
    pings = daemon.wait_count("WATCHDOG=1", 4, after=start)
    # WATCHDOG_USEC=400000 asks for a ping every 0.2 s: the gaps stay below the watchdog
    assert max(np.diff(pings)) < 0.4, np.diff(pings)
    assert daemon.lines("STATUS=idle")

    cli = subprocess.run([sys.executable, "-m", "focusd.daemon.cli", "trigger", "--socket",
                          str(daemon.sock), "--wait"], capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr + daemon.log()
    folder = Path(cli.stdout.strip())
    assert folder.parent == daemon.out and folder.is_dir()
    doc = _check_image_outputs(folder, folder.name)
    for name in ("reduced-near.jpg", "reduced-far.jpg"):
        pixels, meta = read_image(folder / name)
        assert meta["kind"] == "reduced" and meta["preset"]["focus_dpt"] in (6.0, 1.0)
    assert doc["trigger"] == "socket" and doc["stack"]["slices"] == 6
    statuses = [m for _, m in daemon.lines("STATUS=")]
    assert any("sweeping" in s for s in statuses) and any("processing" in s for s in statuses)
    assert not _hidden_leftovers(daemon.out)
    # Issue 17: one log line per job with every stage's time
    line = next(ln for ln in daemon.log().splitlines() if f"job {folder.name}: ok; " in ln)
    assert re.search(r"sweep [\d.]+ s, .*process [\d.]+ s", line), line

    status = subprocess.run([sys.executable, "-m", "focusd.daemon.cli", "status", "--socket",
                             str(daemon.sock)], capture_output=True, text=True, timeout=60)
    assert status.returncode == 0 and folder.name in status.stdout
    listed = daemon.ask(cmd="list")
    assert folder.name in [j["job"] for j in listed["jobs"]]


def test_button_press_through_fifo(daemon):
    before = set(os.listdir(daemon.out))
    fd = os.open(daemon.fifo, os.O_WRONLY)
    try:
        pressed = time.monotonic()
        os.write(fd, b"1\n0\n1\n")  # a bouncing contact, then held until the daemon has
        daemon.wait_message("STATUS=job", after=pressed, timeout=60)  # taken the press (a job)
        os.write(fd, b"0\n")
    finally:
        os.close(fd)
    end = time.monotonic() + 60
    new = set()
    while time.monotonic() < end and not new:
        time.sleep(0.1)
        new = {n for n in set(os.listdir(daemon.out)) - before if not n.startswith(".")}
    daemon.wait_idle()
    new = {n for n in set(os.listdir(daemon.out)) - before if not n.startswith(".")}
    assert len(new) == 1, "one press, one job"
    doc = json.loads((daemon.out / new.pop() / "job.json").read_text())
    assert doc["trigger"] == "button" and doc["status"] == "ok"


def test_sigusr1_triggers_a_capture(daemon):
    daemon.wait_idle()
    before = daemon.ask(cmd="status")["counts"]["ok"]
    daemon.proc.send_signal(signal.SIGUSR1)
    end = time.monotonic() + 60
    while time.monotonic() < end and daemon.ask(cmd="status")["counts"]["ok"] == before:
        time.sleep(0.05)
    recent = daemon.ask(cmd="status")["recent"][-1]
    assert recent["trigger"] == "signal" and recent["status"] == "ok"


def test_malformed_and_oversized_requests(daemon):
    for payload in (b"{not json\n", b'{"cmd": "rm -rf"}\n', b"x" * 10_000):
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(5)
            s.connect(str(daemon.sock))
            s.sendall(payload)
            s.shutdown(socket.SHUT_WR)
            data = b""
            while chunk := s.recv(4096):
                data += chunk
        replies = [json.loads(line) for line in data.splitlines()]
        assert len(replies) == 1 and replies[0]["ok"] is False, replies
    assert daemon.ask(cmd="status")["ok"]
    assert daemon.proc.poll() is None


def test_burst_of_100_triggers_is_bounded(daemon):
    daemon.wait_idle()
    # Steady state first: the first capture fills the renderer's cache and the shared-memory
    # pool, which are one-off costs, not growth under load (this test may run first).
    assert daemon.wait_job(daemon.ask(cmd="capture")["job"])["status"] == "ok"
    daemon.wait_idle()
    rss_before = daemon.rss_kb()
    replies = []
    for i in range(100):
        replies.append(daemon.ask(cmd="capture"))
        if i % 10 == 0:
            status = daemon.ask(cmd="status")
            assert status["queued"] <= 1, "queue_size = 1"
            # stacks in RAM (sweeping or processing) <= service.max_pending_stacks = 2; besides
            # them one job waits for a free slot and one is queued
            assert status["stacks_in_ram"] <= 2, status
            # + one writing its job.json, one waiting for a slot, one queued
            assert len(status["jobs"]) <= 5, status["jobs"]
    accepted = [r["job"] for r in replies if r["ok"]]
    busy = [r for r in replies if not r["ok"]]
    assert all(r["status"] == "busy" and "queued" in r["error"] for r in busy)
    assert 1 <= len(accepted) <= 50 and len(busy) == 100 - len(accepted)
    # refused triggers consume no job number
    seqs = sorted(int(j.rsplit("-", 1)[1]) for j in accepted)
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    for job_id in accepted:
        assert daemon.wait_job(job_id)["status"] == "ok"
    assert daemon.rss_kb() - rss_before < 150_000, "memory must stay bounded"
    assert daemon.ask(cmd="status")["counts"]["refused"] >= len(busy)


def test_worker_killed_mid_job_fails_that_job_only(daemon):
    daemon.wait_idle()
    pid_before = daemon.ask(cmd="status")["worker_pid"]
    # the worker is stopped before the capture, so the job waits in its processing stage for
    # as long as the test needs (no race with a fast composite)
    os.kill(pid_before, signal.SIGSTOP)
    try:
        job_id = daemon.ask(cmd="capture")["job"]
        end = time.monotonic() + 60
        while daemon.ask(cmd="get", job=job_id).get("stage") != "processing":
            assert time.monotonic() < end, "never saw the job in its processing stage"
            time.sleep(0.02)
    finally:
        os.kill(pid_before, signal.SIGKILL)
    done = daemon.wait_job(job_id)
    assert done["status"] == "failed"
    assert "worker died during the job (killed by signal 9)" in json.dumps(done["doc"]["errors"])
    next_job = daemon.ask(cmd="capture")["job"]
    assert daemon.wait_job(next_job)["status"] == "ok"
    pid_after = daemon.ask(cmd="status")["worker_pid"]
    assert pid_after and pid_after != pid_before


def test_file_size_limit_during_output(daemon):
    """A write layer that fails (RLIMIT_FSIZE on the worker: EFBIG, as ENOSPC would): the job
    fails with the error recorded, no half-written file exists, earlier jobs are intact."""
    daemon.wait_idle()
    earlier = daemon.ask(cmd="capture")["job"]
    assert daemon.wait_job(earlier)["status"] == "ok"
    earlier_files = {p.name: p.stat().st_size for p in (daemon.out / earlier).iterdir()}
    worker = daemon.ask(cmd="status")["worker_pid"]
    resource.prlimit(worker, resource.RLIMIT_FSIZE, (20_000, resource.RLIM_INFINITY))
    try:
        job_id = daemon.ask(cmd="capture")["job"]
        done = daemon.wait_job(job_id)
    finally:
        resource.prlimit(worker, resource.RLIMIT_FSIZE,
                         (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
    assert done["status"] == "failed"
    errors = json.dumps(done["doc"]["errors"])
    assert f"{job_id}/allfocus.tif" in errors and "rit" in errors, errors  # "write", "Write"
    folder = daemon.out / job_id
    for path in folder.rglob("*"):
        assert not path.name.startswith("."), f"half-written {path}"
        if path.suffix in (".jpg", ".tif", ".exr", ".png"):
            read_image(path)  # every file that exists is complete
    assert not _hidden_leftovers(daemon.out)
    assert {p.name: p.stat().st_size for p in (daemon.out / earlier).iterdir()} == earlier_files
    _check_image_outputs(daemon.out / earlier, earlier)
    after = daemon.ask(cmd="capture")["job"]
    assert daemon.wait_job(after)["status"] == "ok"


def _wait_frames(d: Daemon, job_id: str, at_least: int) -> None:
    end = time.monotonic() + 60
    while time.monotonic() < end:
        frames = d.ask(cmd="get", job=job_id).get("frames", "0/")
        if int(frames.split("/")[0] or 0) >= at_least:
            return
        time.sleep(0.05)
    raise AssertionError(f"job {job_id}: sweep never reached {at_least} frames\n{d.log()}")


def test_cancel_then_sigterm_mid_sweep_keep_partial_stacks(tmp_path):
    d = Daemon(tmp_path, 'camera.options={scene="layers", size=[160, 120], '
               'timing={realtime=true, frame_rate_fps=8.0}}', "sweep.slices=12",
               "triggers.queue_size=0")
    try:
        cancelled = d.ask(cmd="capture")["job"]
        _wait_frames(d, cancelled, 2)
        refused = d.ask(cmd="capture")  # queue_size = 0: refused while a sweep runs
        assert not refused["ok"] and refused["status"] == "busy" and "queue_size" in refused["error"]
        assert d.ask(cmd="cancel")["cancelled"] == cancelled
        assert d.wait_job(cancelled)["status"] == "partial"
        job_id = d.ask(cmd="capture")["job"]
        _wait_frames(d, job_id, 2)
    finally:
        rc = d.stop()
    assert rc == 0, d.log()
    assert d.lines("STOPPING=1")
    for job in (cancelled, job_id):
        doc = json.loads((d.out / job / "job.json").read_text())
        assert doc["status"] == "partial"
        stack = read_stack(d.out / job / "stack")
        assert stack.partial and 2 <= len(stack) < 12
        assert len(stack) == doc["stack"]["slices"]
    assert not _hidden_leftovers(d.out)
    assert not d.sock.exists()


def test_sweep_outside_the_lens_range_exits_2(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "focusd.daemon.cli", "run", "--output", str(tmp_path / "o"),
         "--socket", str(tmp_path / "c.sock"), "--set", SIM, "--set", "sweep.near_dpt=50"],
        capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "[sweep]" in result.stderr and "0..10 dpt" in result.stderr


def _frames_per_sweep(slices: int) -> int:
    """Frames the simulated camera delivers for one sweep (independent of what it renders)."""
    from focusd.daemon.sweep import plan_sweep, run_sweep
    from focusd.drivers.sim.camera import SimCamera

    cam = SimCamera(render=lambda p: np.zeros((120, 160, 3), np.uint8), size=(160, 120)).open()
    plan = plan_sweep(cam.focus_range, slices=slices, frame_shape=cam.frame_shape)
    stack = run_sweep(cam, plan)
    return stack.extra["sweep"]["frames_read"]


def test_camera_stops_delivering_frames_then_returns(tmp_path):
    per_sweep = _frames_per_sweep(6)
    # frames: sweep 1 fits, sweep 2 runs out; reopening resets the simulated camera, whose probe
    # frame plus sweep 3 fit again.
    stop_after = per_sweep + per_sweep // 2
    assert per_sweep + 1 <= stop_after < 2 * per_sweep
    d = Daemon(tmp_path, 'camera.options={scene="layers", size=[160, 120], '
               f'timing={{realtime=true, frame_rate_fps=60.0}}, '
               f'faults={{stop_after_frames={stop_after}}}}}',
               "camera.frame_timeout_s=1.5", "camera.recover_interval_s=0.2",
               "retention.max_jobs=2")
    try:
        first = d.ask(cmd="capture")["job"]
        assert d.wait_job(first)["status"] == "ok", d.log()
        outage_start = time.monotonic()
        cli = subprocess.run([sys.executable, "-m", "focusd.daemon.cli", "trigger", "--socket",
                              str(d.sock), "--wait"], capture_output=True, text=True, timeout=120)
        assert cli.returncode == 1 and "failed" in cli.stderr, cli.stderr
        second = d.ask(cmd="status")["recent"][-1]["job"]
        failed = d.wait_job(second)
        assert failed["status"] == "failed"
        errors = json.dumps(failed["doc"]["errors"])
        assert "no frame within 1.5 s" in errors and "check the camera" in errors
        pings = [t for t, _ in d.lines("WATCHDOG=1") if t >= outage_start]
        gaps = np.diff(pings)
        assert gaps.max() >= 1.2, "pings must stop while the camera hangs"
        third = d.ask(cmd="capture")["job"]
        assert d.wait_job(third)["status"] == "ok", d.log()
        resumed = time.monotonic()
        d.wait_message("WATCHDOG=1", after=resumed)
        assert "camera: recovered" in d.log()
        # retention (max_jobs = 2) removed the oldest job once the third was written
        assert sorted(p.name for p in d.out.iterdir() if p.is_dir()) == [second, third]
        assert f"job {first}: removed by retention" in d.log()
    finally:
        assert d.stop() == 0


def test_serial_focus_motor_paired_with_the_camera(tmp_path):
    """camera.focus_driver = "serial" on a simulated Sangaboard motor: the lens
    follows the motor and every slice records its motor steps."""
    d = Daemon(tmp_path, 'camera.focus_driver="serial"',
               'camera.focus_options={port="simfw://daemon-rail", protocol="sangaboard"}',
               "outputs.save_stack=true", watchdog_usec=None)
    try:
        job_id = d.ask(cmd="capture")["job"]
        assert d.wait_job(job_id)["status"] == "ok", d.log()
    finally:
        assert d.stop() == 0
    stack = read_stack(d.out / job_id / "stack")
    steps = [f.motor_steps for f in stack.info]
    assert all(s is not None for s in steps) and steps == sorted(steps) and steps[0] < steps[-1]
    np.testing.assert_allclose(stack.lens_positions_dpt(), np.linspace(0, 10, 6), atol=0.05)


def test_sigterm_records_stacks_still_waiting_for_the_worker(tmp_path):
    """The worker finishes the job it has; a stack still waiting is recorded, not lost.
    A long composite is simulated by stopping the worker process (SIGSTOP) mid-job."""
    d = Daemon(tmp_path, "service.max_pending_stacks=2")
    worker = None
    try:
        worker = d.ask(cmd="status")["worker_pid"]
        os.kill(worker, signal.SIGSTOP)  # before the capture: the first job cannot finish early
        first = d.ask(cmd="capture")["job"]
        end = time.monotonic() + 60
        while d.ask(cmd="get", job=first).get("stage") != "processing":
            assert time.monotonic() < end, d.log()
            time.sleep(0.02)
        second = d.ask(cmd="capture")["job"]
        while d.ask(cmd="get", job=second).get("stage") != "waiting for the worker":
            assert time.monotonic() < end, d.log()
            time.sleep(0.02)
        d.proc.send_signal(signal.SIGTERM)
        d.wait_message("STOPPING=1")
        os.kill(worker, signal.SIGCONT)  # the long composite goes on and finishes
    finally:
        if worker is not None:
            try:
                os.kill(worker, signal.SIGCONT)
            except ProcessLookupError:
                pass
        rc = d.stop()
    assert rc == 0, d.log()
    assert json.loads((d.out / first / "job.json").read_text())["status"] == "ok"
    doc = json.loads((d.out / second / "job.json").read_text())
    assert doc["status"] == "recorded" and "focusd replay" in doc["errors"][-1]["message"]
    stack = read_stack(d.out / second / "stack")
    assert len(stack) == 6 and not stack.partial


def test_a_second_daemon_on_the_same_output_folder_changes_nothing(tmp_path):
    """Issue 15 item 1: the second instance is refused by the folder's lock before its start-up
    clean-up can delete the first one's job in progress (here: a hidden building folder)."""
    first = Daemon(tmp_path)
    try:
        building = first.out / ".20261220-000000-0099.abc.tmp"
        building.mkdir()
        (building / "frame_000.png").write_bytes(b"in progress")
        second = subprocess.run(
            [sys.executable, "-m", "focusd.daemon.cli", "run", "--output", str(first.out),
             "--socket", str(tmp_path / "other.sock"), "--set", SIM],
            capture_output=True, text=True, timeout=60)
        assert second.returncode == 1, second.stdout + second.stderr
        err = second.stderr.strip().splitlines()
        assert len(err) == 1 and "another focusd (pid" in err[0] and str(first.proc.pid) in err[0]
        assert "outputs.directory" in err[0] and "Traceback" not in second.stderr
        assert (building / "frame_000.png").read_bytes() == b"in progress"
        assert not (tmp_path / "other.sock").exists()
        assert first.ask(cmd="status")["ok"]  # the first one still answers
    finally:
        assert first.stop() == 0, first.log()


@pytest.mark.parametrize("kind", ["file", "directory", "symlink"])
def test_the_socket_path_is_never_a_file_of_the_users(tmp_path, kind):
    """Issue 15 item 2: only a stale socket is removed; anything else at --socket is refused."""
    path = tmp_path / "notes.txt"
    if kind == "file":
        path.write_text("my notes")
    elif kind == "directory":
        path.mkdir()
    else:
        (tmp_path / "target").write_text("keep")
        path.symlink_to(tmp_path / "target")
    done = subprocess.run(
        [sys.executable, "-m", "focusd.daemon.cli", "run", "--output", str(tmp_path / "out"),
         "--socket", str(path), "--set", SIM], capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and "Traceback" not in done.stderr, done.stderr
    err = done.stderr.strip().splitlines()
    assert "removes only a stale socket" in err[-1] and "INFO worker" not in done.stderr, err
    if kind == "file":
        assert path.read_text() == "my notes"
    elif kind == "directory":
        assert path.is_dir()
    else:
        assert path.is_symlink() and (tmp_path / "target").read_text() == "keep"


def test_a_stale_socket_is_replaced(tmp_path):
    stale = tmp_path / "c.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()  # the path stays, nobody listens: a daemon that died
    d = Daemon(tmp_path)
    try:
        assert d.ask(cmd="status")["ok"]
    finally:
        assert d.stop() == 0, d.log()


def test_a_worker_killed_while_saving_keeps_the_captured_stack(tmp_path):
    """Issue 15 item 3: the frames are still in the daemon's shared memory; when the worker dies
    before the stack is complete, the daemon writes it, and no half-written copy stays."""
    d = Daemon(tmp_path, "outputs.save_stack=true")
    try:
        worker = d.ask(cmd="status")["worker_pid"]
        os.kill(worker, signal.SIGSTOP)  # it will hold the job and not finish it
        try:
            job_id = d.ask(cmd="capture")["job"]
            end = time.monotonic() + 60
            while d.ask(cmd="get", job=job_id).get("stage") != "processing":
                assert time.monotonic() < end, d.log()
                time.sleep(0.02)
            (building,) = [p for p in d.out.iterdir() if p.name.startswith(f".{job_id}.")]
            half = building / ".stack.abc123.tmp"  # what a worker killed mid-save leaves
            half.mkdir()
            (half / "frame_000.png").write_bytes(b"half")
        finally:
            os.kill(worker, signal.SIGKILL)
        done = d.wait_job(job_id)
        assert done["status"] == "failed"
        folder = d.out / job_id
        stack = read_stack(folder / "stack")
        assert len(stack) == 6 and not stack.partial
        assert not [p for p in folder.iterdir() if p.name.startswith(".")]
        doc = json.loads((folder / "job.json").read_text())
        assert "stack/" in doc["files"]
        assert any(e["type"] == "StackKept" for e in doc["errors"]), doc["errors"]
        assert "worker died" in json.dumps(doc["errors"])
    finally:
        assert d.stop() == 0, d.log()


def test_half_written_stacks_in_finished_jobs_are_cleaned_at_start(tmp_path):
    out = tmp_path / "out"
    job = out / "20261220-000000-0001"
    (job / ".stack.x1.tmp").mkdir(parents=True)
    (job / "job.json").write_text("{}")
    d = Daemon(tmp_path)
    try:
        assert not (job / ".stack.x1.tmp").exists() and (job / "job.json").exists()
    finally:
        assert d.stop() == 0, d.log()
