"""Fault injection: the attacks of issue 15 against a fresh daemon, as a table.

Usage::

    python benchmarks/fault_injection.py          # prints attempt | expected | observed | ok

Starts ``focusd run`` (simulated camera, web interface on loopback) in a temporary folder and
tries, as a hostile or careless user would: a second daemon on the same output folder, a
``--socket`` naming a user's file, a worker killed while its job holds the stack, an output
naming an input, the web API without the token, a flood of half-open HTTP connections and a
trickling control client, deeply nested JSON, an oversized header, bad configuration values,
a user outside the socket's group (needs root, to switch to ``nobody``), a frame that is a FIFO,
a DELETE. Exits 1 if any row fails. Each row is also a test in ``tests/daemon``.
"""

from __future__ import annotations

import http.client
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PY = sys.executable
SIM = 'camera.options={scene="layers", size=[96, 64], timing={realtime=false}}'
ROWS: list[tuple[str, str, str, bool]] = []


def row(attempt: str, expected: str, observed: str, ok: bool) -> None:
    ROWS.append((attempt, expected, observed, bool(ok)))


def focusd(*args: str, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "focusd.daemon.cli", *args], capture_output=True, text=True,
                          timeout=timeout, **kw)


def last_line(done: subprocess.CompletedProcess) -> str:
    lines = done.stderr.strip().splitlines()
    return lines[-1] if lines else ""


class Daemon:
    def __init__(self, root: Path, *sets: str):
        self.root, self.out, self.sock = root, root / "out", root / "c.sock"
        self.log = root / "daemon.log"
        args = [PY, "-m", "focusd.daemon.cli", "run", "--output", str(self.out), "--socket",
                str(self.sock), "--http", "127.0.0.1:0", "--set", SIM, "--set", "sweep.slices=6"]
        for s in sets:
            args += ["--set", s]
        self._fh = open(self.log, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(args, stdout=self._fh, stderr=subprocess.STDOUT)
        end = time.monotonic() + 60
        while time.monotonic() < end:
            text = self.log.read_text(errors="replace")
            m = re.search(r"web interface on http://([\d.]+):(\d+)/", text)
            if m and "ready:" in text:
                self.host, self.port = m.group(1), int(m.group(2))
                self.token = (self.out / "http-token").read_text().strip()
                return
            time.sleep(0.1)
        raise SystemExit(f"the daemon did not start:\n{self.log.read_text()}")

    def ask(self, **req) -> dict:
        from focusd.daemon.control import request

        return request(self.sock, req, timeout_s=30)

    def http(self, method: str, path: str, body: bytes | None = None, *, token: bool = True,
             headers: dict | None = None) -> tuple[int, str]:
        conn = http.client.HTTPConnection(self.host, self.port, timeout=10)
        h = {"Content-Type": "application/json", **(headers or {})}
        if token:
            h["Authorization"] = f"Bearer {self.token}"
        conn.request(method, path, body=body, headers=h)
        resp = conn.getresponse()
        return resp.status, resp.read().decode(errors="replace")

    def wait_job(self, job: str) -> dict:
        end = time.monotonic() + 60
        while time.monotonic() < end:
            reply = self.ask(cmd="get", job=job)
            if reply.get("state") == "done":
                return reply
            time.sleep(0.05)
        raise SystemExit(f"job {job} did not finish")

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        code = self.proc.wait(60)
        self._fh.close()
        return code


def attacks(tmp: Path, d: Daemon) -> None:
    # 1 a second daemon on the same output folder
    building = d.out / ".20261220-000000-0099.x.tmp"
    building.mkdir()
    second = focusd("run", "--output", str(d.out), "--socket", str(tmp / "b.sock"), "--set", SIM)
    row("second daemon, same output folder", "exit 1, one line, first job's folder kept",
        f"exit {second.returncode}: {last_line(second)[:70]}",
        second.returncode == 1 and "another focusd" in second.stderr and building.is_dir())
    shutil.rmtree(building)
    # 2 --socket naming a user's file, a directory
    notes = tmp / "notes.txt"
    notes.write_text("mine")
    done = focusd("run", "--output", str(tmp / "o2"), "--socket", str(notes), "--set", SIM)
    row("--socket ./notes.txt", "refused, the file kept", f"exit {done.returncode}, "
        f"file {'kept' if notes.read_text() == 'mine' else 'LOST'}",
        done.returncode != 0 and notes.read_text() == "mine" and "Traceback" not in done.stderr)
    (tmp / "adir").mkdir()
    done = focusd("run", "--output", str(tmp / "o3"), "--socket", str(tmp / "adir"), "--set", SIM)
    row("--socket a directory", "one line, no traceback", last_line(done)[:70],
        done.returncode != 0 and "Traceback" not in done.stderr)
    # 3 a worker killed while the job holds the stack (save_stack is on for this daemon)
    worker = d.ask(cmd="status")["worker_pid"]
    os.kill(worker, signal.SIGSTOP)
    job = d.ask(cmd="capture")["job"]
    end = time.monotonic() + 60
    while d.ask(cmd="get", job=job).get("stage") != "processing" and time.monotonic() < end:
        time.sleep(0.02)
    os.kill(worker, signal.SIGKILL)
    d.wait_job(job)
    kept = (d.out / job / "stack" / "stack.json").is_file()
    leftovers = [p.name for p in (d.out / job).iterdir() if p.name.startswith(".")]
    row("worker killed holding the stack", "job failed, stack/ kept, no temporaries",
        f"stack {'kept' if kept else 'LOST'}, {len(leftovers)} temporaries",
        kept and not leftovers)
    # 4 an output naming an input
    stack_dir = d.out / job / "stack"
    frame = sorted(stack_dir.glob("frame_*"))[0]
    before = frame.read_bytes()
    done = focusd("composite", str(stack_dir), "-o", str(frame), "--overwrite")
    row("composite -o STACK/frame --overwrite", "exit 2, the slice kept",
        f"exit {done.returncode}, slice {'kept' if frame.read_bytes() == before else 'LOST'}: "
        f"{last_line(done)[-40:]}",
        done.returncode == 2 and frame.read_bytes() == before)
    # 5 the web API without the token, on loopback
    status, _ = d.http("POST", "/api/capture", b"{}", token=False)
    row("loopback POST /api/capture, no token", "401", str(status), status == 401)
    # 6 a flood of half-open HTTP connections; a trickling control client
    held = []
    for _ in range(300):
        s = socket.create_connection((d.host, d.port), timeout=5)
        s.sendall(b"GET /api/status HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
        held.append(s)
    answers = d.ask(cmd="status")["ok"]
    status, _ = d.http("GET", "/api/status")
    for s in held:
        s.close()
    row("300 half-open HTTP connections", "control socket answers; API 503 or 200",
        f"control ok={answers}, API {status}", answers and status in (200, 503))
    time.sleep(6)  # header timeouts close the held ones
    status, _ = d.http("GET", "/api/status")
    row("after the header timeout", "API 200", str(status), status == 200)
    t0 = time.monotonic()
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.connect(str(d.sock))
        s.settimeout(30)
        reply = b""
        try:
            for b in b'{"cmd": "status"':
                s.sendall(bytes([b]))
                time.sleep(0.8)
            reply = s.recv(4096)
        except OSError:
            pass
    elapsed = time.monotonic() - t0
    row("control client, a byte every 0.8 s", "cut at the 10 s request deadline",
        f"after {elapsed:.1f} s", elapsed < 13.5)
    # 7 deeply nested JSON
    nested = "[" * 3000 + "]" * 3000
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.connect(str(d.sock))
        s.settimeout(10)
        s.sendall(nested.encode()[:4000] + b"\n")
        reply = s.makefile("rb").readline()
    row("nested JSON on the control socket", "a JSON error reply", reply[:60].decode(errors="replace"),
        reply.startswith(b"{") and b'"ok": false' in reply)
    status, body = d.http("POST", f"/api/jobs/{job}/render", nested.encode())
    row("nested JSON HTTP body", "400", f"{status}", status == 400 and "nested" in body)
    bad = tmp / "nested"
    shutil.copytree(stack_dir, bad)
    (bad / "stack.json").write_text(nested)
    done = focusd("info", str(bad))
    row("nested stack.json (focusd info)", "exit 1, one line", f"exit {done.returncode}: "
        f"{last_line(done)[:50]}", done.returncode == 1 and done.stderr.count("\n") == 1)
    # 8 tracebacks
    (tmp / "dbg").write_text("x")
    done = focusd("composite", str(stack_dir), "-o", str(tmp / "a.png"), "--debug-dir",
                  str(tmp / "dbg"))
    row("--debug-dir naming a file", "exit 2, nothing written",
        f"exit {done.returncode}: {last_line(done)[-40:]}",
        done.returncode == 2 and not (tmp / "a.png").exists())
    s = socket.create_connection((d.host, d.port), timeout=5)
    s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nX: " + b"a" * 9000 + b"\r\n\r\n")
    first = s.recv(64)
    s.close()
    time.sleep(0.3)
    traced = "Traceback" in d.log.read_text(errors="replace")
    row("HTTP header over 8190 bytes", "400, no traceback in the log",
        f"{first[:16].decode(errors='replace')}, traceback {'yes' if traced else 'no'}",
        first.startswith(b"HTTP/1.0 400") and not traced)
    # 9 validation
    for what, setting in (("samples=2", "camera.options={sensor={samples=2}}"),
                          ("size=[0,0]", "camera.options={size=[0, 0]}"),
                          ("options={bogus=1}", "camera.options={bogus=1}"),
                          ('socket_mode="0777"', 'triggers.socket_mode="0777"')):
        done = focusd("run", "--check", "--output", str(tmp / "o9"), "--set", setting)
        row(f"run --check {what}", "exit 2, one line", f"exit {done.returncode}",
            done.returncode == 2 and done.stderr.count("\n") == 1)
    for field in ('"k": -1', '"k": 1e300', '"f_number": 1e-300'):
        status, _ = d.http("POST", f"/api/jobs/{job}/render",
                           ('{"quality": "preview", "focus_dpt": 1.0, ' + field + "}").encode())
        row(f"render {field}", "400", str(status), status == 400)
    # 10 words
    if os.geteuid() == 0:
        said = _as_nobody(lambda: _status_error(d.sock))
        row("status as a user outside the group", "permission denied, named", said[:60],
            "permission denied" in said)
    else:
        row("status as a user outside the group", "(needs root to switch user)", "skipped", True)
    fifo_stack = tmp / "fifo"
    shutil.copytree(stack_dir, fifo_stack)
    victim = sorted(fifo_stack.glob("frame_*"))[1]
    victim.unlink()
    os.mkfifo(victim)
    done = focusd("info", str(fifo_stack))
    row("a frame that is a FIFO", "says FIFO", last_line(done)[-60:], "FIFO" in done.stderr)
    status, body = d.http("DELETE", f"/api/jobs/{job}", headers={"Content-Type": ""})
    row("DELETE a job", "not 415 about POST bodies", str(status),
        status != 415 and "POST bodies" not in body)


def _status_error(sock: Path) -> str:
    from focusd.daemon.control import ControlError, request

    try:
        request(sock, {"cmd": "status"}, timeout_s=10)
    except ControlError as exc:
        return str(exc)
    return "answered"


def _as_nobody(fn) -> str:
    """``fn()``'s result, run in a forked child as the user nobody (the interpreter is already
    loaded: nobody needs no access to it)."""
    import pwd

    nobody = pwd.getpwnam("nobody")
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(nobody.pw_gid)
            os.setuid(nobody.pw_uid)
            os.write(w, fn().encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        out = fh.read().decode(errors="replace")
    os.waitpid(pid, 0)
    return out


def main() -> int:
    tmp = Path(tempfile.mkdtemp(prefix="focusd-faults-"))
    os.chmod(tmp, 0o755)  # the user-switch row needs to reach the socket's folder
    d = Daemon(tmp, "outputs.save_stack=true")
    try:
        attacks(tmp, d)
    finally:
        code = d.stop()
        row("daemon stops cleanly after all of it", "exit 0", f"exit {code}", code == 0)
    width = max(len(a) for a, *_ in ROWS)
    print(f"{'attempt':<{width}}  {'expected':<44}  {'observed':<40}  ok")
    for attempt, expected, observed, ok in ROWS:
        print(f"{attempt:<{width}}  {expected:<44}  {observed:<40}  {'yes' if ok else 'NO'}")
    failed = [a for a, *_, ok in ROWS if not ok]
    print(f"\n{len(ROWS) - len(failed)}/{len(ROWS)} rows pass" + (f"; failed: {failed}" if failed
                                                                   else ""))
    shutil.rmtree(tmp, ignore_errors=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
