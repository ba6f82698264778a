"""systemd notification (sd_notify) without extra dependencies.

A datagram to ``$NOTIFY_SOCKET`` (a path, or an abstract-namespace address written ``@name``);
outside systemd (no ``$NOTIFY_SOCKET``) every call is a no-op. The watchdog interval comes from
``$WATCHDOG_USEC`` (honoured only when ``$WATCHDOG_PID`` is unset or ours); the daemon pings at
half of it, from its capture loop, so a hung camera stops the pings.
"""

from __future__ import annotations

import os
import socket
import threading


class Notifier:
    """Sends ``KEY=value`` lines to the service manager.

    Parameters
    ----------
    environ : mapping, optional
        Where to read ``NOTIFY_SOCKET``/``WATCHDOG_USEC``/``WATCHDOG_PID`` (default ``os.environ``).
    """

    def __init__(self, environ=None):
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET", "")
        if address.startswith("@"):
            address = "\0" + address[1:]
        self.address = address or None
        self.watchdog_interval_s: float | None = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_interval_s = int(usec) / 1e6
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._last_status: str | None = None

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, *lines: str) -> bool:
        """Send one datagram of ``KEY=value`` lines; returns False when not under systemd or the
        send failed (notification is best effort and never stops the daemon)."""
        if self.address is None:
            return False
        payload = "\n".join(lines).encode("utf-8", "replace")
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(payload, self.address)
                return True
            except OSError:
                return False

    def ready(self, status: str | None = None) -> bool:
        lines = ["READY=1", f"MAINPID={os.getpid()}"]
        if status:
            lines.append(f"STATUS={status}")
            self._last_status = status
        return self.send(*lines)

    def status(self, text: str) -> bool:
        if text == self._last_status:
            return True
        self._last_status = text
        return self.send(f"STATUS={text}")

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        lines = ["STOPPING=1"]
        if status:
            lines.append(f"STATUS={status}")
        return self.send(*lines)

    def ping_interval_s(self, default: float = 1.0) -> float:
        """How often the capture loop should ping: half the watchdog interval."""
        if self.watchdog_interval_s is None:
            return default
        return max(0.01, self.watchdog_interval_s / 2)

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None
