"""The control socket: a Unix domain socket speaking JSON lines.

Each request is one JSON object on one line, at most ``max_request_bytes`` long::

    {"cmd": "capture"}                  -> {"ok": true, "job": "20261213-051500-0003", ...}
    {"cmd": "capture", "wait": true}    -> an acceptance line, later the finished job's line
    {"cmd": "status"} | {"cmd": "cancel"} | {"cmd": "list"} | {"cmd": "get", "job": "<id>"}

Every reply is one JSON object on one line with ``"ok"``; replies that end a request carry
``"final": true``. A malformed, oversized or unknown request gets ``{"ok": false, "error": ...}``
and the connection is closed; the daemon is unaffected. The socket file gets mode 0660 by default
(owner and group; add users to the service's group to let them trigger).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import stat
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from focusd.pipeline.errors import FocusdError
from focusd.pipeline.io import loads_json

log = logging.getLogger("focusd.control")

COMMANDS = ("capture", "status", "cancel", "list", "get")


class ControlError(FocusdError, OSError):
    """The control socket could not be served or reached."""


def check_socket_path(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds a stale socket to remove before binding; ControlError when it
    holds anything else (a file, a directory, a link: never the user's to lose) or a live
    daemon's socket. False when nothing is there."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return False
    if not stat.S_ISSOCK(st.st_mode):
        kind = "a directory" if stat.S_ISDIR(st.st_mode) else \
            "a symbolic link" if stat.S_ISLNK(st.st_mode) else "a file, not a socket"
        raise ControlError(f"{path} is {kind}; focusd removes only a stale socket of its own: "
                           "choose another triggers.socket (--socket)")
    if _is_live(path):
        raise ControlError(f"{path}: another focusd is already listening here; stop it or choose "
                           "another triggers.socket")
    return True


class RequestError(FocusdError, ValueError):
    """A control request is malformed; the reply carries the message and the connection closes."""


Handler = Callable[[dict[str, Any]], "Mapping[str, Any] | Iterable[Mapping[str, Any]]"]


def _encode(reply: Mapping[str, Any]) -> bytes:
    return (json.dumps(reply, sort_keys=True, default=str) + "\n").encode()


def parse_request(line: bytes) -> dict[str, Any]:
    """Decode and check one request line; raises RequestError naming the problem."""
    try:
        request = loads_json(line.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        why = str(exc) if "nested deeper" in str(exc) else exc.__class__.__name__
        raise RequestError(f"not a JSON object ({why}); send one JSON object per line, e.g. "
                           '{"cmd": "status"}') from None
    if not isinstance(request, dict):
        raise RequestError('a request must be a JSON object, e.g. {"cmd": "status"}')
    cmd = request.get("cmd")
    if cmd not in COMMANDS:
        raise RequestError(f"unknown cmd {cmd!r}; valid: {', '.join(COMMANDS)}")
    return request


class ControlServer:
    """Serves ``handler(request) -> reply`` (or an iterable of replies) on a Unix socket.

    Parameters
    ----------
    path : path-like
        Socket file. A stale file (no one listening) is replaced; a live one is an error.
    handler : callable
        Called in the connection's thread with the parsed request; returns one reply mapping or
        an iterable of them (for ``capture --wait``). Exceptions become error replies.
    mode : int
        Permissions of the socket file.
    max_request_bytes : int
        Longest accepted request line; longer ones are refused and the connection closed.
    max_connections : int
        Concurrent connections served; more are refused at once.
    idle_timeout_s : float
        A connection that sends nothing for this long is closed.
    """

    def __init__(self, path: str | os.PathLike, handler: Handler, *, mode: int = 0o660,
                 max_request_bytes: int = 4096, max_connections: int = 16,
                 idle_timeout_s: float = 10.0):
        self.path = Path(path)
        self.handler = handler
        self.mode = mode
        self.max_request_bytes = max_request_bytes
        self.max_connections = max_connections
        self.idle_timeout_s = idle_timeout_s
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._slots = threading.BoundedSemaphore(max_connections)
        self._closing = threading.Event()
        self.refused = 0  # requests refused (malformed, oversized, too many connections)

    def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if check_socket_path(self.path):
            self.path.unlink()  # a stale socket left by a daemon that died
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            sock.bind(str(self.path))
            os.chmod(self.path, self.mode)
            sock.listen(16)
        except OSError as exc:
            sock.close()
            raise ControlError(f"{self.path}: cannot serve the control socket "
                               f"({exc.strerror or exc})") from exc
        sock.settimeout(0.2)
        self._sock = sock
        self._thread = threading.Thread(target=self._accept_loop, name="control-accept", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop accepting; running connections finish their current reply on their own."""
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass

    def _accept_loop(self) -> None:
        assert self._sock is not None
        while not self._closing.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._closing.is_set():
                    return
                continue
            if not self._slots.acquire(blocking=False):
                self.refused += 1
                _send_quietly(conn, {"ok": False, "final": True,
                                     "error": "too many connections; retry later"})
                conn.close()
                continue
            threading.Thread(target=self._serve, args=(conn,), name="control-conn",
                             daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        try:
            buffer = b""
            # the whole next request must arrive within idle_timeout_s (not each byte: a client
            # trickling a byte at a time would otherwise hold a slot for ever)
            deadline = time.monotonic() + self.idle_timeout_s
            while not self._closing.is_set():
                newline = buffer.find(b"\n")
                if newline < 0:
                    if len(buffer) > self.max_request_bytes:
                        self._refuse(conn, f"request longer than {self.max_request_bytes} bytes")
                        return
                    left = deadline - time.monotonic()
                    if left <= 0:
                        if buffer.strip():
                            self._refuse(conn, f"request not complete within "
                                               f"{self.idle_timeout_s:g} s")
                        return
                    conn.settimeout(left)
                    try:
                        chunk = conn.recv(4096)
                    except TimeoutError:
                        continue  # the deadline decides
                    except OSError:
                        return
                    if not chunk:
                        if buffer.strip():  # a last request without its newline
                            buffer += b"\n"
                            continue
                        return
                    buffer += chunk
                    continue
                line, buffer = buffer[:newline], buffer[newline + 1:]
                if len(line) > self.max_request_bytes:
                    self._refuse(conn, f"request longer than {self.max_request_bytes} bytes")
                    return
                if not line.strip():
                    continue
                try:
                    request = parse_request(line)
                except RequestError as exc:
                    self._refuse(conn, str(exc))
                    return
                if not self._answer(conn, request):
                    return
                deadline = time.monotonic() + self.idle_timeout_s
        finally:
            conn.close()
            self._slots.release()

    def _answer(self, conn: socket.socket, request: dict[str, Any]) -> bool:
        try:
            replies = self.handler(request)
            if isinstance(replies, Mapping):
                replies = [replies]
            for reply in replies:
                conn.sendall(_encode(reply))
        except FocusdError as exc:
            _send_quietly(conn, {"ok": False, "final": True, "error": str(exc)})
            return False
        except OSError:
            return False  # the client went away
        except Exception as exc:  # a handler bug must not take the daemon down
            log.exception("control: handler failed on %s", request.get("cmd"))
            _send_quietly(conn, {"ok": False, "final": True, "error": f"internal error: {exc}"})
            return False
        return True

    def _refuse(self, conn: socket.socket, message: str) -> None:
        self.refused += 1
        log.warning("control: refused a request: %s", message)
        _send_quietly(conn, {"ok": False, "final": True, "error": message})
        _drain(conn)


def _drain(conn: socket.socket, *, limit_bytes: int = 1 << 20, limit_s: float = 0.5) -> None:
    """Close our side, then discard (boundedly) what the client still sends: closing with unread
    data would reset the connection and the client could lose the error reply."""
    try:
        conn.shutdown(socket.SHUT_WR)
        conn.settimeout(limit_s)
        seen = 0
        while seen < limit_bytes:
            chunk = conn.recv(65536)
            if not chunk:
                return
            seen += len(chunk)
    except OSError:
        pass


def _send_quietly(conn: socket.socket, reply: Mapping[str, Any]) -> None:
    try:
        conn.sendall(_encode(reply))
    except OSError:
        pass


def _is_live(path: Path) -> bool:
    probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    probe.settimeout(0.5)
    try:
        probe.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        probe.close()


# -- client -----------------------------------------------------------------------------

def request_stream(path: str | os.PathLike, message: Mapping[str, Any], *,
                   timeout_s: float | None = 10.0) -> Iterator[dict[str, Any]]:
    """Send one request and yield its replies until the one marked final.

    ``timeout_s`` bounds each wait for a reply line (None waits for ever, for ``--wait``).
    Raises ControlError when the daemon is not reachable.
    """
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
    sock.settimeout(timeout_s)
    try:
        try:
            sock.connect(str(path))
        except PermissionError:
            raise ControlError(f"{path}: permission denied: the control socket is open to the "
                               "service's user and group only; run as a member of that group "
                               "(e.g. sudo usermod -aG focusd $USER, then log in again)") from None
        except OSError as exc:
            raise ControlError(f"{path}: no focusd is listening ({exc.strerror or exc}); start "
                               "`focusd run` or pass --socket PATH") from None
        sock.sendall(_encode(message))
        buffer = b""
        while True:
            newline = buffer.find(b"\n")
            if newline >= 0:
                line, buffer = buffer[:newline], buffer[newline + 1:]
                reply = loads_json(line)
                yield reply
                if reply.get("final", True):
                    return
                continue
            try:
                chunk = sock.recv(65536)
            except TimeoutError:
                raise ControlError(f"{path}: focusd did not answer within {timeout_s} s") from None
            if not chunk:
                raise ControlError(f"{path}: focusd closed the connection without a final reply")
            buffer += chunk
    finally:
        sock.close()


def request(path: str | os.PathLike, message: Mapping[str, Any], *,
            timeout_s: float | None = 10.0) -> dict[str, Any]:
    """Send one request and return its final reply."""
    last: dict[str, Any] = {}
    for reply in request_stream(path, message, timeout_s=timeout_s):
        last = reply
    return last
