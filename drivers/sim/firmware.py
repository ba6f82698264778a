"""Simulated focus-motor firmware (grbl 1.1, Sangaboard) and a pyserial URL handler for it.

The firmware objects are line-oriented state machines with a motion model on an injectable clock, so a
test can drive a "stalled motor" or a 30 s homing cycle without sleeping. They are reached through
pyserial exactly like a real port::

    fw = GrblFirmware(clock=clock.now)
    url = register(fw)                      # "simfw://grbl-1"
    port = serial.serial_for_url(url, timeout=0.05)

(``register`` installs the handler: ``serial.protocol_handler_packages`` gets this package and the
``simfw`` scheme resolves to :class:`Serial` below.) :func:`serve_pty` runs the same firmware behind a
pseudo-terminal pair in a thread, for a test of the real-port path.

Faults (attributes, settable at any time): ``garbage_every`` (inject a junk line before every N-th reply),
``stall`` (moves never finish), ``alarm_on_move`` (grbl: a hard-limit ALARM:1 during the next move),
``disconnect_after`` (the port drops after N more received lines; reopening "resets the Arduino").
"""

from __future__ import annotations

import itertools
import os
import re
import sys
import threading
import time
from collections.abc import Callable

import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

SCHEME = "simfw"
_HANDLER_PACKAGE = "focusd.drivers.sim"
_REGISTRY: dict[str, Firmware] = {}
_COUNTER = itertools.count(1)
_GARBAGE = b"\xfe\x00~#@!\r\n"


class Firmware:
    """Shared machinery: output queue with release times, line assembly, faults, reset."""

    kind = "firmware"

    def __init__(self, *, clock: Callable[[], float] = time.monotonic, boot_s: float = 0.5,
                 noise_lines: int = 1):
        self.clock = clock
        self.boot_s = boot_s
        self.noise_lines = noise_lines
        self.garbage_every: int | None = None
        self.stall = False
        self.disconnect_after: int | None = None
        self.connected = False
        self.resets = 0
        #: Every line received, in order (what the driver sent).
        self.received: list[str] = []
        #: Every real-time byte received (grbl's ``?``, Ctrl-X...), in order.
        self.realtime_received: list[bytes] = []
        self._booted_at = 0.0
        self._out: list[tuple[float, bytes]] = []
        self._inbuf = b""
        self._replies = 0
        self.lock = threading.Lock()

    # -- transport side
    def connect(self) -> None:
        """Port opened: the Arduino resets, prints boot noise and then its banner after ``boot_s``."""
        with self.lock:
            self.connected = True
            self.resets += 1
            self._out.clear()
            self._inbuf = b""
            self.reset_state()
            t = self.clock()
            self._booted_at = t + self.boot_s  # a booting controller reads nothing
            for _ in range(self.noise_lines):
                self._out.append((t, b"\x00\xf0\x8c"))  # bootloader noise, no newline
            self._out.append((t + self.boot_s, self.banner()))

    def disconnect(self) -> None:
        with self.lock:
            self.connected = False

    def write(self, data: bytes) -> None:
        with self.lock:
            if not self.connected:
                raise SerialException(f"{self.kind}: device disconnected")
            if self.clock() < self._booted_at:
                return  # still in the bootloader: the bytes are lost
            self._inbuf += data
            while True:
                realtime = self.realtime_bytes()
                hits = [i for i in (self._inbuf.find(c) for c in realtime) if i >= 0]
                nl = self._inbuf.find(b"\n")
                if hits and (nl < 0 or min(hits) < nl):
                    i = min(hits)
                    char = self._inbuf[i : i + 1]
                    self._inbuf = self._inbuf[:i] + self._inbuf[i + 1 :]
                    self.realtime_received.append(char)
                    self.handle_realtime(char)
                    continue
                if nl < 0:
                    break
                line, self._inbuf = self._inbuf[:nl], self._inbuf[nl + 1 :]
                text = line.decode("ascii", "replace").strip()
                if not text:
                    continue
                self.received.append(text)
                if self.disconnect_after is not None:
                    self.disconnect_after -= 1
                    if self.disconnect_after < 0:
                        self.disconnect_after = None
                        self.connected = False
                        raise SerialException(f"{self.kind}: device disconnected (cable pulled)")
                self.handle_line(text)

    def read_available(self, size: int) -> bytes:
        with self.lock:
            if not self.connected:
                raise SerialException(f"{self.kind}: device disconnected")
            now = self.clock()
            out = bytearray()
            while self._out and self._out[0][0] <= now and len(out) < size:
                t, chunk = self._out[0]
                take = chunk[: size - len(out)]
                out += take
                rest = chunk[len(take) :]
                if rest:
                    self._out[0] = (t, rest)
                else:
                    self._out.pop(0)
            return bytes(out)

    def waiting(self) -> int:
        with self.lock:
            now = self.clock()
            return sum(len(c) for t, c in self._out if t <= now)

    # -- firmware side helpers
    def reply(self, text: str, *, at: float | None = None) -> None:
        """Queue a reply line (called with the lock held), possibly preceded by garbage."""
        self._replies += 1
        t = self.clock() if at is None else at
        if self.garbage_every and self._replies % self.garbage_every == 0:
            self._out.append((t, _GARBAGE))
        self._out.append((t, text.encode("ascii") + b"\r\n"))
        self._out.sort(key=lambda e: e[0])

    def realtime_bytes(self) -> tuple[bytes, ...]:
        return ()

    def handle_realtime(self, char: bytes) -> None:  # pragma: no cover - grbl overrides
        pass

    def reset_state(self) -> None:
        raise NotImplementedError

    def banner(self) -> bytes:
        raise NotImplementedError

    def handle_line(self, text: str) -> None:
        raise NotImplementedError


class _Axis:
    """One axis moving at constant speed from ``start`` to ``target`` from time ``t0``."""

    def __init__(self, position: float = 0.0):
        self.start = self.target = position
        self.t0 = 0.0
        self.speed = 1.0  # units per second
        self.frozen_at: float | None = None

    def move(self, target: float, speed: float, now: float) -> float:
        """Start a move; returns the time it will finish."""
        self.start = self.position(now)
        self.target, self.speed, self.t0 = target, speed, now
        return now + abs(target - self.start) / speed

    def position(self, now: float) -> float:
        if self.frozen_at is not None:
            now = min(now, self.frozen_at)
        travelled = (now - self.t0) * self.speed
        d = self.target - self.start
        if abs(d) <= travelled:
            return self.target
        return self.start + travelled * (1 if d > 0 else -1)

    def moving(self, now: float) -> bool:
        return self.position(now) != self.target


class GrblFirmware(Firmware):
    """grbl 1.1h (Z axis), as its sources (gnea/grbl) behave:

    * positions are whole steps (``steps_per_mm``, ``$102``; 250 in ``defaults.h``) and reported
      to 3 decimals (``config.h: N_DECIMAL_COORDVALUE_MM``);
    * with homing enabled (``$22``, ``HOMING_INIT_LOCK``) it starts in Alarm; ``$H`` runs the
      homing cycles of ``homing_cycles`` (``config.h``: Z, then X and Y; each axis without a
      switch fails with ``ALARM:9`` and a reset, ``limits.c: limits_go_home``) and leaves Z at
      ``-pulloff_mm`` (``$27``): the workspace is negative space, ``[-max_travel_mm, 0]``
      (``$132``), checked when soft limits are on (``$20``, ``limits.c: limits_soft_check``);
    * a soft (``ALARM:2``) or hard (``ALARM:1``) limit is a critical event: ``[MSG:Reset to
      continue]`` and every line is ignored until Ctrl-X (``protocol.c``); after the reset the
      banner, ``[MSG:'$H'|'$X' to unlock]``, Alarm state (kept across a soft reset, ``main.c``);
    * ``reset_on_open=False``: the controller was powered before the port opened (a USB bridge
      that does not reset it): opening prints nothing, Ctrl-X prints the banner;
    * status: ``<State|MPos:x,y,z|FS:f,s>`` (``status_wpos``: ``WPos`` plus a ``WCO`` field,
      ``$10=0``); ``hold`` reports ``Hold:0`` (``report.c: report_realtime_status``).
    """

    kind = "grbl"

    def __init__(self, *, max_travel_mm: float = 50.0, homing: bool = True, homing_s: float = 3.0,
                 steps_per_mm: float = 250.0, pulloff_mm: float = 1.0,
                 homing_cycles: tuple[str, ...] = ("Z",), soft_limits: bool | None = None,
                 reset_on_open: bool = True, status_wpos: bool = False, **kw):
        self.max_travel_mm = float(max_travel_mm)
        self.homing = homing
        self.homing_s = homing_s
        self.steps_per_mm = float(steps_per_mm)
        self.pulloff_mm = float(pulloff_mm)
        self.homing_cycles = tuple(homing_cycles)
        self.soft_limits = homing if soft_limits is None else soft_limits
        self.reset_on_open = reset_on_open
        self.status_wpos = status_wpos
        self.work_offset_mm = 0.0
        self.alarm_on_move = False
        self.hold = False
        self.critical = False
        super().__init__(**kw)
        if not reset_on_open:  # powered long ago: the banner went nowhere
            self.reset_state()

    def connect(self) -> None:
        if self.reset_on_open:
            super().connect()
            return
        with self.lock:
            self.connected = True
            self._inbuf = b""

    def reset_state(self) -> None:
        """Power-up: position 0, Alarm until homed when homing is enabled."""
        self.state = "Alarm" if self.homing else "Idle"
        self.critical = False
        self.axis = _Axis(0.0)
        self.feed = 100.0
        self.busy_until = 0.0

    def banner(self) -> bytes:
        text = "\r\nGrbl 1.1h ['$' for help]\r\n"
        if self.state == "Alarm":
            text += "[MSG:'$H'|'$X' to unlock]\r\n"
        return text.encode()

    def realtime_bytes(self) -> tuple[bytes, ...]:
        return (b"?", b"!", b"~", b"\x18")

    def _z(self, now: float) -> float:
        steps = round(self.axis.position(now) * self.steps_per_mm)  # whole steps
        return steps / self.steps_per_mm

    def status_state(self, now: float) -> str:
        if self.state == "Alarm":
            return "Alarm"
        if now < self.busy_until:
            return "Home"
        if self.hold:
            return "Hold:0"
        if self.stall and self.axis.frozen_at is not None:
            return "Run"
        return "Run" if self.axis.moving(now) else "Idle"

    def handle_realtime(self, char: bytes) -> None:
        now = self.clock()
        if char == b"?":
            z = self._z(now)
            if self.status_wpos:
                pos = f"WPos:0.000,0.000,{z - self.work_offset_mm:.3f}"
                pos += f"|FS:{self.feed:.0f},0|WCO:0.000,0.000,{self.work_offset_mm:.3f}"
            else:
                pos = f"MPos:0.000,0.000,{z:.3f}|FS:{self.feed:.0f},0"
            self.reply(f"<{self.status_state(now)}|{pos}>")
        elif char == b"\x18":  # soft reset: motion stops where it is, the state is kept
            z = self.axis.position(now)
            self.axis = _Axis(z)
            self.busy_until = 0.0
            self.critical = False
            self._out = [(t, c) for t, c in self._out if t <= now]
            self._out.append((now, self.banner()))

    def _critical(self, alarm: int, at: float) -> None:
        self.state = "Alarm"
        self.critical = True
        self.reply(f"ALARM:{alarm}", at=at)
        self.reply("[MSG:Reset to continue]", at=at)

    def handle_line(self, text: str) -> None:
        now = self.clock()
        if self.critical:
            return  # blocked until Ctrl-X: nothing but reset and status reports
        cmd = text.upper().replace(" ", "")
        if cmd == "$$":
            for key, value in ((10, 0 if self.status_wpos else 1), (20, int(self.soft_limits)),
                               (22, int(self.homing)), (27, self.pulloff_mm),
                               (102, self.steps_per_mm), (132, self.max_travel_mm)):
                self.reply(f"${key}={value:.3f}" if isinstance(value, float) else f"${key}={value}")
            self.reply("ok")
            return
        if cmd == "$X":
            self.state = "Idle"
            self.reply("[MSG:Caution: Unlocked]")
            self.reply("ok")
            return
        if cmd == "$H":
            if not self.homing:
                self.reply("error:5")  # homing not enabled in settings
                return
            start = max(now, self.busy_until)
            done = start + self.homing_s * ("Z" in self.homing_cycles)
            self.axis = _Axis(-self.pulloff_mm)
            if any(axis in self.homing_cycles for axis in "XY"):
                # the X/Y cycle finds no switch on a Z-only rail: ALARM:9, then grbl resets
                self.busy_until = done
                self.state = "Alarm"
                self.reply("ALARM:9", at=done)
                self._out.append((done, self.banner()))
                self._out.sort(key=lambda e: e[0])
                return
            self.state = "Idle"
            self.busy_until = done
            self.reply("ok", at=done)  # grbl answers $H when the cycle completes
            return
        if cmd.startswith("$"):
            self.reply("ok")
            return
        if self.state == "Alarm":
            self.reply("error:9")  # G-code locked out during alarm or jog state
            return
        m = re.fullmatch(r"(?:G53)?(?:G90)?(?:G53)?(?:G[01])?Z(-?[\d.]+)(?:F([\d.]+))?", cmd)
        if not m:
            if re.fullmatch(r"G9[01]|G21|G4P[\d.]+", cmd):
                self.reply("ok")
            else:
                self.reply("error:20")  # unsupported or invalid g-code command
            return
        z = float(m.group(1))
        if "G53" not in cmd:
            z += self.work_offset_mm
        if m.group(2):
            self.feed = float(m.group(2))
        if self.soft_limits and not -self.max_travel_mm <= z <= 0.0:
            self._critical(2, now)  # soft limit: no "ok", a reset is needed
            return
        target = round(z * self.steps_per_mm) / self.steps_per_mm  # whole steps
        finish = self.axis.move(target, self.feed / 60.0, max(now, self.busy_until))
        self.reply("ok")
        if self.stall:
            self.axis.frozen_at = now + 0.5 * (finish - now)
        if self.alarm_on_move:
            self.alarm_on_move = False
            at = now + 0.5 * (finish - now)
            self.axis.frozen_at = at
            self._critical(1, at)  # hard limit triggered


class SangaboardFirmware(Firmware):
    """Sangaboard / OpenFlexure motor boards as their firmware behaves.

    * ``version="v0.5"`` (openflexure_nano_motor_controller ``sangaboard.ino``): ``mrz N`` blocks
      the command loop until the move ends, then ``done`` (``mr x y z``: ``done.``); ``p?``
      prints "x y z"; ``release`` prints ``motors released``; an unknown command gets ``Type
      'help' for a list of commands.``. ``version="v0.4"``: the same with the banner
      ``OpenFlexure Motor Board v0.4``.
    * ``version="v1"`` (sangaboard-firmware ``src/main.cpp`` and ``modules/stage/stage.cpp``,
      banner ``Sangaboard Firmware v1.0-beta``): commands match by prefix and are served during a
      move (the move runs in ``stage_loop``); a blocking move ends with ``stopped``
      (``notify_on_stop``); with ``blocking_moves false`` (kept in EEPROM, so a board may
      arrive that way: ``non_blocking=True``) ``mrz`` answers ``done.`` at once and the motor is
      still moving: ``moving`` says ``true``/``false``; ``release`` prints ``done``; an unknown
      command gets ``Type 'help' for a list of commands.``, or ``Invalid command`` when built
      without the help module (``help_module=False``).
    """

    kind = "sangaboard"
    BANNERS = {"v0.5": "Sangaboard Firmware v0.5", "v1": "Sangaboard Firmware v1.0-beta",
               "v0.4": "OpenFlexure Motor Board v0.4"}

    def __init__(self, *, steps_per_s: float = 1000.0, version: str = "v0.5",
                 non_blocking: bool = False, help_module: bool = True, **kw):
        if version not in self.BANNERS:
            raise ValueError(f"version must be one of {', '.join(self.BANNERS)}, got {version!r}")
        if non_blocking and version != "v1":
            raise ValueError("non-blocking moves exist only in the v1 firmware")
        self.steps_per_s = steps_per_s
        self.version = version
        self.non_blocking = non_blocking
        self.help_module = help_module
        self.released = 0
        self.energised = False
        super().__init__(**kw)

    def reset_state(self) -> None:
        self.axis = _Axis(0.0)
        self.busy_until = 0.0

    def banner(self) -> bytes:
        return (self.BANNERS[self.version] + "\r\n").encode()

    def _unknown(self) -> str:
        return ("Invalid command" if self.version == "v1" and not self.help_module
                else "Type 'help' for a list of commands.")

    def handle_line(self, text: str) -> None:
        now = self.clock()
        # v0.5 runs a move inside the command: later commands wait for it in the serial buffer.
        at = now if self.version == "v1" else max(now, self.busy_until)
        parts = text.split()
        cmd = parts[0].lower()
        if self.version == "v1":  # handle_command: the first registered command it starts with
            for name in ("version", "mrz", "mr", "release", "p", "zero", "moving", "blocking_moves"):
                if cmd.startswith(name):
                    cmd = {"p": "p?"}.get(name, name)
                    break
        if cmd == "version":
            self.reply(self.BANNERS[self.version], at=at)
        elif cmd in ("p?", "position?"):
            self.reply(f"0 0 {int(round(self.axis.position(at)))}", at=at)
        elif cmd == "zero":
            self.axis = _Axis(0.0)
            self.reply("position reset to 0 0 0", at=at)
        elif cmd == "release":
            self.released += 1
            self.energised = False
            self.reply("done" if self.version == "v1" else "motors released", at=at)
        elif cmd == "moving" and self.version == "v1":
            self.reply("true" if self.axis.moving(now) else "false")
        elif cmd == "blocking_moves" and self.version == "v1" and len(parts) == 2:
            self.non_blocking = not parts[1].startswith("t")
            self.reply("done.")
        elif cmd in ("mrz", "mr") and len(parts) in (2, 4):
            try:
                delta = int(parts[-1])
            except ValueError:
                self.reply(self._unknown(), at=at)
                return
            start_at = max(now, self.busy_until) if self.version != "v1" else now
            target = self.axis.position(start_at) + delta
            finish = self.axis.move(target, self.steps_per_s, start_at)
            self.busy_until = finish
            self.energised = True
            if self.version == "v1" and self.non_blocking:
                self.reply("done.")  # stage.cpp start_move: said at the start, not the end
                if self.stall:
                    self.axis.frozen_at = now + 0.5 * (finish - now)
                return
            if self.stall:
                self.axis.frozen_at = now + 0.5 * (finish - now)
                return  # never finishes
            ending = "stopped" if self.version == "v1" else ("done" if cmd == "mrz" else "done.")
            self.reply(ending, at=finish)
        else:
            self.reply(self._unknown(), at=at)


# --------------------------------------------------------------------------- pyserial glue
class Serial(SerialBase):
    """pyserial port for ``simfw://NAME``: reads return what the firmware has released by now
    (never blocking: the firmware clock, not the wall clock, decides when replies exist)."""

    def open(self):
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.is_open:
            raise SerialException("Port is already open.")
        name = self.from_url(self._port)
        if name not in _REGISTRY:
            raise SerialException(f"{self._port}: no simulated firmware registered as {name!r}")
        self.firmware = _REGISTRY[name]
        self.firmware.connect()
        self.is_open = True

    def from_url(self, url: str) -> str:
        if not url.startswith(f"{SCHEME}://"):
            raise SerialException(f"expected a {SCHEME}:// URL, got {url!r}")
        return url.split("://", 1)[1].split("?", 1)[0]

    def close(self):
        if self.is_open:
            self.is_open = False
            self.firmware.disconnect()

    def _reconfigure_port(self):
        pass

    @property
    def in_waiting(self):
        if not self.is_open:
            raise PortNotOpenError()
        return self.firmware.waiting()

    def read(self, size=1):
        if not self.is_open:
            raise PortNotOpenError()
        return self.firmware.read_available(size)

    def write(self, data):
        if not self.is_open:
            raise PortNotOpenError()
        self.firmware.write(bytes(data))
        return len(data)

    def reset_input_buffer(self):
        if not self.is_open:
            raise PortNotOpenError()
        with self.firmware.lock:
            now = self.firmware.clock()
            self.firmware._out = [(t, c) for t, c in self.firmware._out if t > now]

    def reset_output_buffer(self):
        pass

    def flush(self):
        pass


def _install_handler() -> None:
    # pyserial imports "<package>.protocol_<scheme>"; point that name at this module.
    sys.modules.setdefault(f"{_HANDLER_PACKAGE}.protocol_{SCHEME}", sys.modules[__name__])
    if _HANDLER_PACKAGE not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(_HANDLER_PACKAGE)


def register(firmware: Firmware, name: str | None = None) -> str:
    """Make ``firmware`` reachable as ``simfw://NAME``; returns the URL."""
    _install_handler()
    name = name or f"{firmware.kind}-{next(_COUNTER)}"
    _REGISTRY[name] = firmware
    return f"{SCHEME}://{name}"


def is_registered(url_or_name: str) -> bool:
    return url_or_name.split("://", 1)[-1] in _REGISTRY


def unregister(url_or_name: str) -> None:
    _REGISTRY.pop(url_or_name.split("://", 1)[-1], None)


def serve_pty(firmware: Firmware, *, already_on: bool = False) -> tuple[str, Callable[[], None]]:
    """Run ``firmware`` behind a pseudo-terminal pair in a thread; returns (slave path, stop).

    The driver opens the slave path like a real serial port. The firmware thread copies bytes both
    ways; replies are written when the firmware clock releases them. ``already_on``: the
    controller booted (and printed its banner) before anyone opened the port, so the banner is
    gone by the time the driver reads.
    """
    import termios
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    attrs = termios.tcgetattr(slave)
    attrs[3] &= ~termios.ECHO
    termios.tcsetattr(slave, termios.TCSANOW, attrs)
    path = os.ttyname(slave)
    stop = threading.Event()
    firmware.connect()
    if already_on:
        while firmware.clock() < firmware._booted_at:  # let it finish booting, unheard
            time.sleep(0.005)
        while firmware.waiting():
            firmware.read_available(4096)  # printed to nobody

    def pump():
        import select

        while not stop.is_set():
            ready, _, _ = select.select([master], [], [], 0.005)
            if ready:
                try:
                    data = os.read(master, 1024)
                except OSError:
                    break
                try:
                    firmware.write(data)
                except SerialException:
                    break
            try:
                out = firmware.read_available(4096)
            except SerialException:
                break
            if out:
                os.write(master, out)

    thread = threading.Thread(target=pump, name=f"sim-{firmware.kind}-pty", daemon=True)
    thread.start()

    def shutdown():
        stop.set()
        thread.join(timeout=2)
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError:
                pass

    return path, shutdown
