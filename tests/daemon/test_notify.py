"""sd_notify: datagrams reach a socket we bind, at a path or in the abstract namespace."""

from __future__ import annotations

import os
import socket
import uuid

import pytest

from focusd.daemon.notify import Notifier


def _receiver(address: str):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(2)
    return sock


@pytest.mark.parametrize("abstract", [False, True])
def test_messages_arrive(tmp_path, abstract):
    if abstract:
        name = f"focusd-test-{uuid.uuid4().hex}"
        sock, env_value = _receiver("\0" + name), "@" + name
    else:
        path = str(tmp_path / "notify.sock")
        sock, env_value = _receiver(path), path
    with sock:
        n = Notifier({"NOTIFY_SOCKET": env_value})
        assert n.enabled
        assert n.ready("idle")
        assert sock.recv(4096).decode().split("\n") == ["READY=1", f"MAINPID={os.getpid()}",
                                                       "STATUS=idle"]
        assert n.watchdog()
        assert sock.recv(4096) == b"WATCHDOG=1"
        assert n.status("job x: sweeping")
        assert sock.recv(4096) == b"STATUS=job x: sweeping"
        assert n.status("job x: sweeping")  # unchanged status is not resent
        assert n.stopping()
        assert sock.recv(4096) == b"STOPPING=1"
        n.close()


def test_noop_outside_systemd():
    n = Notifier({})
    assert not n.enabled
    assert not n.ready() and not n.watchdog() and not n.stopping()
    assert n.ping_interval_s(default=1.5) == 1.5


def test_watchdog_interval_honours_pid():
    assert Notifier({"WATCHDOG_USEC": "3000000"}).ping_interval_s() == 1.5
    mine = Notifier({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())})
    assert mine.watchdog_interval_s == 3.0
    other = Notifier({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"})
    assert other.watchdog_interval_s is None


def test_send_failure_is_not_fatal(tmp_path):
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens")})
    assert n.send("READY=1") is False
