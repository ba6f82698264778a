"""The control socket: JSON lines, bounded requests, errors close the connection, server survives."""

from __future__ import annotations

import json
import os
import socket
import stat
import threading

import pytest

from focusd.daemon.control import ControlError, ControlServer, request, request_stream


def _handler(req):
    if req["cmd"] == "status":
        return {"ok": True, "final": True, "state": "idle"}
    if req["cmd"] == "capture":
        def stream():
            yield {"ok": True, "final": False, "job": "j1", "state": "queued"}
            yield {"ok": True, "final": True, "job": "j1", "status": "ok", "path": "/x/j1"}
        return stream() if req.get("wait") else {"ok": True, "final": True, "job": "j1"}
    if req["cmd"] == "get":
        raise RuntimeError("boom")
    return {"ok": True, "final": True}


@pytest.fixture
def server(tmp_path):
    srv = ControlServer(tmp_path / "c.sock", _handler, max_request_bytes=256, idle_timeout_s=2)
    srv.start()
    yield srv
    srv.stop()


def _raw(path, payload: bytes) -> list[dict]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(3)
        s.connect(str(path))
        s.sendall(payload)
        s.shutdown(socket.SHUT_WR)
        data = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break  # the server closed the connection
            data += chunk
    return [json.loads(line) for line in data.splitlines()]


def test_requests_and_replies(server):
    assert stat.S_IMODE(os.stat(server.path).st_mode) == 0o660
    assert request(server.path, {"cmd": "status"}) == {"ok": True, "final": True, "state": "idle"}
    replies = list(request_stream(server.path, {"cmd": "capture", "wait": True}))
    assert [r["final"] for r in replies] == [False, True]
    assert replies[-1]["path"] == "/x/j1"
    # several requests on one connection, the last without its newline
    got = _raw(server.path, b'{"cmd": "status"}\n{"cmd": "list"}')
    assert [r["ok"] for r in got] == [True, True]


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"not json\n", "not a JSON object"),
        (b"[1, 2]\n", "must be a JSON object"),
        (b'{"cmd": "format-disk"}\n', "unknown cmd 'format-disk'"),
        (b'{"cmd": "status", "pad": "' + b"a" * 400 + b'"}\n', "longer than 256 bytes"),
        (b"a" * 5000, "longer than 256 bytes"),  # no newline at all: refused while reading
        (b"\xff\xfe\n", "not a JSON object"),
    ],
)
def test_bad_requests_are_refused_and_closed(server, payload, message):
    replies = _raw(server.path, payload + b'{"cmd": "status"}\n')
    assert len(replies) == 1, "the connection must close after the error"
    assert replies[0]["ok"] is False and message in replies[0]["error"]
    assert request(server.path, {"cmd": "status"})["ok"]  # unaffected


def test_handler_failure_is_an_error_reply(server):
    reply = request(server.path, {"cmd": "get", "job": "x"})
    assert reply["ok"] is False and "internal error: boom" in reply["error"]
    assert request(server.path, {"cmd": "status"})["ok"]


def test_many_clients_at_once(server):
    results = []

    def client():
        results.append(request(server.path, {"cmd": "status"})["ok"])

    threads = [threading.Thread(target=client) for _ in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results.count(True) == 12


def test_live_socket_is_not_stolen_and_stale_one_is_replaced(server, tmp_path):
    with pytest.raises(ControlError, match="another focusd is already listening"):
        ControlServer(server.path, _handler).start()
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()  # file left behind, no listener
    srv = ControlServer(stale, _handler, mode=0o600)
    srv.start()
    try:
        assert request(stale, {"cmd": "status"})["ok"]
        assert stat.S_IMODE(os.stat(stale).st_mode) == 0o600
    finally:
        srv.stop()
    assert not stale.exists()


def test_client_error_when_no_daemon(tmp_path):
    with pytest.raises(ControlError, match="no focusd is listening"):
        request(tmp_path / "none.sock", {"cmd": "status"})


def test_a_trickling_client_is_cut_off_at_the_request_deadline(tmp_path):
    """Issue 15 item 6: a byte every fraction of the timeout used to keep a connection (and its
    slot) for ever; the whole request must arrive within ``idle_timeout_s``, and the other
    clients are served meanwhile."""
    import threading
    import time

    srv = ControlServer(tmp_path / "c.sock", _handler, idle_timeout_s=0.6, max_connections=2)
    srv.start()
    try:
        results = []

        def trickle():
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.connect(str(srv.path))
                s.settimeout(5)
                t0 = time.monotonic()
                try:
                    for byte in b'{"cmd": "status"':  # never the newline
                        s.sendall(bytes([byte]))
                        time.sleep(0.1)
                except OSError:
                    pass  # the server closed on us: that is the point
                data = b""
                try:
                    while chunk := s.recv(4096):
                        data += chunk
                except OSError:
                    pass
                results.append((time.monotonic() - t0, data))

        threads = [threading.Thread(target=trickle) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(10)
        assert len(results) == 2
        for elapsed, data in results:
            assert elapsed < 2.5, elapsed  # cut at the deadline, not after 16 bytes x 0.1 s each
            assert b"not complete within" in data, data
        # the slots are free again: each is released as its server thread closes the
        # connection, which may come a moment after the client has read the refusal
        deadline = time.monotonic() + 5.0
        reply = request(srv.path, {"cmd": "status"})
        while not reply["ok"] and time.monotonic() < deadline:
            assert "too many connections" in reply["error"], reply
            time.sleep(0.05)
            reply = request(srv.path, {"cmd": "status"})
        assert reply["ok"], reply
    finally:
        srv.stop()
