"""The on-device capture button: level sources and our own debouncer.

Debouncing is a small state machine with an injectable clock (gpiozero's mock pins do not
debounce, and its ``bounce_time`` drops edges instead of waiting for the level to settle): a new
level counts only after it has held for ``debounce_s`` with no further edge; a press is the
released -> pressed transition of that settled level.

Level sources (imported only when configured):

* ``gpiozero``: ``DigitalInputDevice`` callbacks (Raspberry Pi OS's default pin factory).
* ``gpiod``: libgpiod v2 edge events (Raspberry Pi 5, where the RP1 chip is ``/dev/gpiochip0``
  on current kernels, ``/dev/gpiochip4`` on older ones).
* ``fifo``: a named pipe fed ``1``/``0`` lines (pressed/released), for tests and for wiring
  any other input to the daemon.
"""

from __future__ import annotations

import logging
import os
import queue
import select
import threading
import time
from collections.abc import Callable
from pathlib import Path

from focusd.pipeline.errors import FocusdError

log = logging.getLogger("focusd.button")


class ButtonError(FocusdError, RuntimeError):
    """The button backend could not be opened (library missing, pin busy)."""


class Debouncer:
    """Turns raw level changes into debounced presses.

    Parameters
    ----------
    debounce_s : float
        How long a new level must hold before it counts.
    clock : callable
        Monotonic seconds (injectable for tests).
    initial_pressed : bool
        The settled level at start.
    """

    def __init__(self, debounce_s: float, *, clock: Callable[[], float] = time.monotonic,
                 initial_pressed: bool = False):
        if debounce_s < 0:
            raise ValueError(f"debounce_s must be >= 0, got {debounce_s}")
        self.debounce_s = float(debounce_s)
        self.clock = clock
        self.pressed = bool(initial_pressed)  # the settled level
        self._candidate: bool | None = None
        self._since = 0.0
        self.presses = 0

    def edge(self, pressed: bool, at: float | None = None) -> bool:
        """Record the raw level ``pressed`` seen at time ``at`` (default now).

        Returns True if this call completed a press (a pending level settled first)."""
        now = self.clock() if at is None else at
        fired = self.poll(now)
        pressed = bool(pressed)
        if pressed == self.pressed:
            self._candidate = None  # bounced back before settling
        elif self._candidate != pressed:
            self._candidate, self._since = pressed, now
        if self.debounce_s == 0:
            fired = self.poll(now) or fired
        return fired

    def poll(self, at: float | None = None) -> bool:
        """Let time pass; returns True when a pending press has now settled."""
        if self._candidate is None:
            return False
        now = self.clock() if at is None else at
        if now - self._since < self.debounce_s:
            return False
        self.pressed, self._candidate = self._candidate, None
        if self.pressed:
            self.presses += 1
            return True
        return False

    def next_deadline(self) -> float | None:
        """When a pending level will settle (clock time), or None."""
        return None if self._candidate is None else self._since + self.debounce_s


class LevelSource:
    """Yields raw ``(pressed, time)`` levels; ``wait(timeout)`` returns those seen meanwhile."""

    def wait(self, timeout_s: float) -> list[tuple[bool, float | None]]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class FifoSource(LevelSource):
    """Levels written to a named pipe as lines: ``1`` pressed, ``0`` released."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.exists():
            os.mkfifo(self.path, 0o660)
        # O_RDWR keeps the pipe open when writers come and go (no EOF storms).
        self._fd = os.open(self.path, os.O_RDWR | os.O_NONBLOCK)
        self._buffer = b""

    def wait(self, timeout_s: float) -> list[tuple[bool, float | None]]:
        ready, _, _ = select.select([self._fd], [], [], max(0.0, timeout_s))
        if not ready:
            return []
        now = time.monotonic()
        try:
            self._buffer += os.read(self._fd, 4096)
        except BlockingIOError:
            return []
        *lines, self._buffer = self._buffer.split(b"\n")
        levels = []
        for line in lines:
            text = line.strip()
            if text in (b"1", b"0"):
                levels.append((text == b"1", now))
        return levels

    def close(self) -> None:
        os.close(self._fd)


class GpiozeroSource(LevelSource):
    def __init__(self, pin: int, *, active_low: bool = True):
        try:
            from gpiozero import DigitalInputDevice
        except ImportError as exc:
            raise ButtonError("triggers.button = 'gpiozero' needs gpiozero: pip install "
                              "'focusd[gpio]' (or use button = 'gpiod' on a Pi 5)") from exc
        self._events: queue.SimpleQueue = queue.SimpleQueue()
        try:
            # bounce_time=None: our debouncer sees every edge.
            self._device = DigitalInputDevice(pin, pull_up=active_low, bounce_time=None)
        except Exception as exc:
            raise ButtonError(f"gpiozero: cannot use GPIO{pin} ({exc}); check triggers.button_pin "
                              "and that no other program holds it") from exc
        self._device.when_activated = lambda: self._events.put((True, time.monotonic()))
        self._device.when_deactivated = lambda: self._events.put((False, time.monotonic()))

    def wait(self, timeout_s: float) -> list[tuple[bool, float | None]]:
        out = []
        try:
            out.append(self._events.get(timeout=max(0.0, timeout_s)))
            while True:
                out.append(self._events.get_nowait())
        except queue.Empty:
            return out

    def close(self) -> None:
        self._device.close()


class GpiodSource(LevelSource):
    """libgpiod v2 (python3-libgpiod >= 2): edge events with kernel timestamps."""

    def __init__(self, chip: str, pin: int, *, active_low: bool = True):
        try:
            import gpiod
            from gpiod.line import Bias, Direction, Edge
        except ImportError as exc:
            raise ButtonError("triggers.button = 'gpiod' needs libgpiod v2's Python binding: "
                              "pip install gpiod (in the service's venv)") from exc
        if not hasattr(gpiod, "request_lines"):
            raise ButtonError("triggers.button = 'gpiod' needs the libgpiod v2 Python binding "
                              "(gpiod >= 2, e.g. pip install gpiod); this one is v1 (Debian's "
                              "python3-libgpiod), or use button = 'gpiozero'")
        self._gpiod = gpiod
        self._pin = pin
        settings = gpiod.LineSettings(direction=Direction.INPUT, edge_detection=Edge.BOTH,
                                      bias=Bias.PULL_UP if active_low else Bias.PULL_DOWN,
                                      active_low=active_low)
        try:
            self._request = gpiod.request_lines(chip, consumer="focusd", config={pin: settings})
        except OSError as exc:
            raise ButtonError(f"gpiod: cannot request line {pin} on {chip} ({exc}); check "
                              "triggers.button_chip/button_pin and the gpio group") from exc

    def wait(self, timeout_s: float) -> list[tuple[bool, float | None]]:
        if not self._request.wait_edge_events(max(0.0, timeout_s)):
            return []
        rising = self._gpiod.EdgeEvent.Type.RISING_EDGE
        # Kernel timestamps are CLOCK_MONOTONIC, the same clock as time.monotonic().
        return [(e.event_type == rising, e.timestamp_ns / 1e9)
                for e in self._request.read_edge_events()]

    def close(self) -> None:
        self._request.release()


def open_source(backend: str, *, pin: int = 17, chip: str = "/dev/gpiochip0",
                active_low: bool = True, fifo: str = "") -> LevelSource:
    if backend == "gpiozero":
        return GpiozeroSource(pin, active_low=active_low)
    if backend == "gpiod":
        return GpiodSource(chip, pin, active_low=active_low)
    if backend == "fifo":
        return FifoSource(fifo)
    raise ButtonError(f"unknown button backend {backend!r}; use gpiozero, gpiod or fifo")


class ButtonWatcher:
    """A thread feeding a level source through a :class:`Debouncer`; calls ``on_press()``."""

    def __init__(self, source: LevelSource, debounce_s: float, on_press: Callable[[], None], *,
                 clock: Callable[[], float] = time.monotonic):
        self.source = source
        self.debouncer = Debouncer(debounce_s, clock=clock)
        self.on_press = on_press
        self._clock = clock
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="button", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            deadline = self.debouncer.next_deadline()
            timeout = 0.2 if deadline is None else min(0.2, max(0.0, deadline - self._clock()))
            try:
                levels = self.source.wait(timeout)
            except OSError as exc:
                log.error("button: level source failed: %s", exc)
                return
            fired = False
            for pressed, at in levels:
                fired = self.debouncer.edge(pressed, at) or fired
            fired = self.debouncer.poll() or fired
            if fired:
                try:
                    self.on_press()
                except Exception:
                    log.exception("button: press handler failed")

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.source.close()
