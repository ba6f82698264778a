"""Serial focus motors and macro rails: grbl 1.1 G-code controllers and Sangaboard/OpenFlexure boards.

The port is opened with ``serial.serial_for_url(port)``, so a real port (``/dev/ttyUSB0``), ``loop://``
or the simulated firmware (``simfw://NAME``, :mod:`focusd.drivers.sim.firmware`) run the same code.

* grbl: wait for the ``Grbl 1.1`` banner (Arduinos reset when the port opens), ``$H`` homing (or ``$X``
  unlock) out of the start-up Alarm, absolute moves ``G90 G1 Z.. F..`` answered by ``ok``/``error:N``,
  then ``?`` status polling until ``Idle`` at the target; ``ALARM:N`` or an ``Alarm`` state is an error.
* Sangaboard: banner ``Sangaboard Firmware ...`` (or ``version``), relative moves ``mrz N`` answered by
  ``done`` when finished, ``p?`` for the position (steps).

Native units are mm (grbl Z) or steps (Sangaboard). A :class:`~focusd.drivers.base.TableCalibration`
(units -> dpt) or :class:`~focusd.drivers.base.RailGeometry` (mm -> dpt through the optics) maps them
to dioptres. Every move approaches its target from the same side (``backlash`` overshoot first), waits
``settle_s`` after arriving, times out with :class:`DriverTimeout`, and survives one dropped port by
reconnecting (re-homing grbl, whose position a reset loses) and retrying.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from focusd.drivers.base import (
    FocusActuator,
    FocusRange,
    RailGeometry,
    TableCalibration,
    option_group,
)
from focusd.drivers.errors import DriverError, DriverTimeout

GRBL_ERRORS = {
    1: "G-code words consist of a letter and a value",
    2: "numeric value format is not valid",
    9: "G-code locked out during alarm or jog state (home with $H or unlock with $X)",
    15: "travel exceeds machine limits",
    20: "unsupported or invalid G-code command",
}
GRBL_ALARMS = {
    1: "hard limit triggered (a limit switch: check the rail is free and the switches)",
    2: "soft limit: the target is outside the machine travel",
    3: "reset while in motion (position lost: re-home)",
    8: "homing fail: pull-off did not clear the limit switch",
    9: "homing fail: could not find the limit switch",
}
_NOT_PRINTABLE = re.compile(r"[^\x20-\x7e]")
# <State[:sub]|field:value|...>; grbl 0.9's comma-separated form is not supported
_STATUS = re.compile(r"<(\w+)(?::\d+)?\|(.*)>")


class SerialLink:
    """Line I/O on a pyserial port with deadlines on an injectable clock; drops garbage lines."""

    def __init__(self, url: str, *, baudrate: int, name: str, clock: Callable[[], float],
                 sleep: Callable[[float], None], poll_s: float):
        self.url, self.baudrate, self.name = url, baudrate, name
        self.clock, self.sleep, self.poll_s = clock, sleep, poll_s
        self.port = None
        self._rx = b""
        self.garbage_lines = 0

    def open(self) -> None:
        import serial

        try:
            self.port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0.02,
                                              write_timeout=2.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriverError(
                f"{self.name}: cannot open {self.url}: {exc}; check the cable, the port name and "
                "that you may use it (dialout group)"
            ) from exc
        self._rx = b""

    def close(self) -> None:
        if self.port is not None:
            try:
                self.port.close()
            except Exception:  # noqa: BLE001 - closing a dead port
                pass
            self.port = None

    def reopen(self) -> None:
        self.close()
        self.open()

    def write(self, data: bytes) -> None:
        self.port.write(data)

    def send(self, line: str) -> None:
        self.write(line.encode("ascii") + b"\n")

    def read_line(self, deadline: float, what: str) -> str:
        """The next printable line before ``deadline`` (clock seconds), else DriverTimeout."""
        while True:
            nl = self._rx.find(b"\n")
            if nl >= 0:
                raw, self._rx = self._rx[:nl], self._rx[nl + 1 :]
                line = raw.strip(b"\r\x00 \t")
                if not line:
                    continue
                text = line.decode("ascii", "replace")
                if _NOT_PRINTABLE.search(text):
                    # Boot noise often shares a line with the banner: keep the printable tail.
                    self.garbage_lines += 1
                    tail = _NOT_PRINTABLE.split(text)[-1].strip()
                    if len(tail) < 2:
                        continue
                    text = tail
                return text
            chunk = self.port.read(max(1, self.port.in_waiting))
            if chunk:
                self._rx += chunk
                continue
            if self.clock() >= deadline:
                raise DriverTimeout(
                    f"{self.name}: no reply from {self.url} while waiting for {what}; check the "
                    "baud rate, the cable and that the controller is powered"
                )
            self.sleep(self.poll_s)


class GrblProtocol:
    """grbl 1.1 (gnea/grbl), checked against its sources:

    * banner ``\\r\\nGrbl 1.1h ['$' for help]\\r\\n`` on power-up and after every reset
      (``report.c: report_init_message``); a controller that was powered before the port opened
      (no reset on open: many USB bridges, 32-bit boards) prints nothing, so a soft reset
      (Ctrl-X, 0x18) is sent to make it print the banner again;
    * positions are whole steps (``$102`` steps/mm, 250 by default, ``defaults.h``) reported to
      ``N_DECIMAL_COORDVALUE_MM`` = 3 decimals (``config.h``): arrival is "within half a step";
    * after homing the machine position is ``-$27`` (pull-off) and the workspace is negative
      space: ``limits.c: limits_go_home`` sets ``-homing_pulloff * steps_per_mm`` and
      ``limits_soft_check`` treats any target outside ``[-$132, 0]`` as a soft limit. Native
      units here are **machine** Z mm (moves use ``G53``, so a work offset changes nothing);
      calibrate in those coordinates;
    * a soft or hard limit is a critical event: ``ALARM:2``/``ALARM:1``, ``[MSG:Reset to
      continue]``, and every line is ignored until a reset (``protocol.c:
      protocol_exec_rt_system``); then the banner, ``[MSG:'$H'|'$X' to unlock]``, and ``$X`` or
      ``$H``, which is what :meth:`recover` does;
    * ``$H`` runs ``HOMING_CYCLE_0`` (Z) and then ``HOMING_CYCLE_1`` (X, Y) (``config.h``): on a
      Z-only rail the X/Y cycle finds no switch and fails with ``ALARM:9`` (then resets itself:
      banner again);
    * status reports are ``<State|MPos:x,y,z|...>`` or ``|WPos:`` (``$10``), with ``Hold:N`` and
      ``Door:N`` sub-states and a ``WCO:`` offset in some reports (``report.c:
      report_realtime_status``).
    """

    units = "mm"
    BANNER_WAIT_S = 2.5  # an Arduino's bootloader delay before the banner, with margin

    def __init__(self, *, feed_mm_min: float, home: bool):
        self.feed = feed_mm_min
        self.home = home
        self.steps_per_mm = 250.0  # grbl's default until $$ says otherwise
        self._wco = (0.0, 0.0, 0.0)

    @property
    def tolerance_mm(self) -> float:
        """Half a step, plus the rounding of the 3-decimal report."""
        return 0.5 / self.steps_per_mm + 0.0005

    def startup(self, link: SerialLink, timeout_s: float, homing_timeout_s: float) -> float:
        self._await_banner(link, timeout_s)
        self._read_settings(link, timeout_s)
        state, z = self.status(link, timeout_s)
        if state == "Alarm":
            self._unlock(link, timeout_s, homing_timeout_s)
            state, z = self.status(link, timeout_s)
        return z

    def _await_banner(self, link: SerialLink, timeout_s: float) -> None:
        try:
            deadline = link.clock() + min(timeout_s, self.BANNER_WAIT_S)
            while not link.read_line(deadline, "the grbl banner").startswith("Grbl "):
                pass
            return
        except DriverTimeout:
            pass
        # Powered before we opened the port: no reset, no banner. A soft reset prints it.
        link.write(b"\x18")
        deadline = link.clock() + timeout_s
        while not link.read_line(deadline, "the grbl banner after a soft reset (Ctrl-X)"
                                 ).startswith("Grbl "):
            pass

    def _read_settings(self, link: SerialLink, timeout_s: float) -> None:
        link.send("$$")
        deadline = link.clock() + timeout_s
        while True:
            reply = link.read_line(deadline, "grbl's settings ($$)")
            if reply == "ok":
                return
            if reply.startswith("error:"):
                return  # $$ is refused in some states; keep the defaults
            m = re.fullmatch(r"\$(\d+)=(-?[\d.]+)", reply)
            if m and m.group(1) == "102" and float(m.group(2)) > 0:
                self.steps_per_mm = float(m.group(2))

    def _unlock(self, link: SerialLink, timeout_s: float, homing_timeout_s: float) -> None:
        if not self.home:
            self.command(link, "$X", timeout_s)
            return
        try:
            self.command(link, "$H", homing_timeout_s)
        except DriverError as exc:
            if "ALARM:9" in str(exc):
                raise DriverError(
                    f"{link.name}: grbl homing failed (ALARM:9): $H homes Z and then X/Y, and a "
                    "Z-only rail has no X/Y switches; build grbl with HOMING_CYCLE_0 = Z only "
                    "(config.h) or use motion.home = false (unlock with $X, no homing)") from None
            raise

    def recover(self, link: SerialLink, timeout_s: float, homing_timeout_s: float) -> None:
        """Out of an alarm lockout ("Reset to continue"): soft reset, the banner, then $X or
        $H (a hard limit loses the position: home again)."""
        link.write(b"\x18")
        deadline = link.clock() + timeout_s
        while not link.read_line(deadline, "the grbl banner after a reset").startswith("Grbl "):
            pass
        self._unlock(link, timeout_s, homing_timeout_s)

    def command(self, link: SerialLink, line: str, timeout_s: float) -> None:
        link.send(line)
        deadline = link.clock() + timeout_s
        while True:
            reply = link.read_line(deadline, f"'ok' to {line!r}")
            if reply == "ok":
                return
            if reply.startswith("error:"):
                code = _int(reply[6:])
                raise DriverError(
                    f"{link.name}: grbl rejected {line!r}: {reply} "
                    f"({GRBL_ERRORS.get(code, 'see the grbl 1.1 error codes')})"
                )
            if reply.startswith("ALARM:"):
                raise DriverError(f"{link.name}: grbl {reply}: {_alarm_text(reply)}")
            # [MSG:...], status reports and stray lines are not the answer.

    def status(self, link: SerialLink, timeout_s: float) -> tuple[str, float]:
        """(state, machine Z mm) from a ``?`` report."""
        link.write(b"?")
        deadline = link.clock() + timeout_s
        while True:
            reply = link.read_line(deadline, "a grbl status report")
            parsed = self.parse_status(reply)
            if parsed is not None:
                return parsed
            if reply.startswith("ALARM:"):
                raise DriverError(f"{link.name}: grbl {reply}: {_alarm_text(reply)}")

    def parse_status(self, reply: str) -> tuple[str, float] | None:
        m = _STATUS.fullmatch(reply)
        if not m:
            return None
        fields = dict(f.split(":", 1) for f in m.group(2).split("|") if ":" in f)
        if "WCO" in fields:
            self._wco = tuple(float(v) for v in fields["WCO"].split(","))
        if "MPos" in fields:
            z = float(fields["MPos"].split(",")[2])
        elif "WPos" in fields:  # machine = work + offset
            z = float(fields["WPos"].split(",")[2]) + self._wco[2]
        else:
            return None
        return m.group(1), z

    def move(self, link: SerialLink, target: float, timeout_s: float, reply_timeout_s: float,
             homing_timeout_s: float = 60.0) -> float:
        # a long travel at the feed rate takes longer than a sweep step's timeout: allow it
        _, start_z = self.status(link, reply_timeout_s)
        timeout_s = max(timeout_s, 1.5 * abs(target - start_z) / (self.feed / 60.0) + 1.0)
        # G53: machine coordinates, whatever work offset the user set
        try:
            self.command(link, f"G53 G1 Z{target:.4f} F{self.feed:g}", reply_timeout_s)
        except DriverError as exc:
            if "ALARM:" not in str(exc):
                raise
            self.recover(link, reply_timeout_s, homing_timeout_s)  # out of the lockout
            raise DriverError(f"{exc}; recovered (reset and {'$H' if self.home else '$X'})"
                              ) from None
        deadline = link.clock() + timeout_s
        z, state = math.nan, "?"
        while link.clock() < deadline:
            try:
                state, z = self.status(link, reply_timeout_s)
            except DriverError as exc:  # an ALARM line during the move
                self.recover(link, reply_timeout_s, homing_timeout_s)
                raise DriverError(f"{exc}; recovered (reset and {'$H' if self.home else '$X'})"
                                  ) from None
            if state == "Alarm":
                self.recover(link, reply_timeout_s, homing_timeout_s)
                raise DriverError(
                    f"{link.name}: grbl went into Alarm during the move to Z{target:g} (at "
                    f"Z{z:g}); reset and {'re-homed' if self.home else 'unlocked'}: check the "
                    "limit switches and the travel ($132, negative machine space after homing)"
                )
            if state == "Idle" and abs(z - target) <= self.tolerance_mm:
                return z
            link.sleep(link.poll_s)
        raise DriverTimeout(
            f"{link.name}: move to Z{target:g} mm not finished within {timeout_s:g} s (state {state}, "
            f"Z{z:g}); the motor may be stalled or the feed rate too low"
        )


class SangaboardProtocol:
    """Sangaboard / OpenFlexure motor boards, checked against the firmware sources:
    openflexure_nano_motor_controller ``sangaboard.ino`` (v0.5; the v0.3/0.4 sketch) and
    sangaboard-firmware v1 (``src/main.cpp``, ``src/modules/stage/stage.cpp``). Banners
    ``Sangaboard Firmware v...`` or ``OpenFlexure Motor Board v0.x``; ``mrz N`` moves N steps and
    ends with ``done`` (v0.5) or ``stopped`` (v1, blocking moves); a v1 board set to non-blocking
    moves answers ``done.`` at the start, so the driver then polls ``moving?`` until ``false``;
    ``p?`` prints ``x y z``; ``release`` de-energises the coils (``motors released``; v1:
    ``done``); an unknown command gets ``Type 'help' for a list of commands.`` (``Invalid
    command`` on a v1 build without its help module)."""

    units = "steps"
    BANNERS = ("Sangaboard", "OpenFlexure Motor Board")
    MOVE_ENDS = ("done", "stopped")
    REFUSALS = ("error", "type 'help'", "invalid command", "bad command")

    def startup(self, link: SerialLink, timeout_s: float, homing_timeout_s: float) -> float:
        deadline = link.clock() + timeout_s
        try:
            while not link.read_line(deadline, "the Sangaboard banner").startswith(self.BANNERS):
                pass
        except DriverTimeout:
            # Boards on a USB-serial bridge that does not reset stay silent: ask instead.
            link.send("version")
            deadline = link.clock() + timeout_s
            while not link.read_line(deadline, "a reply to 'version'").startswith(self.BANNERS):
                pass
        return self.position(link, timeout_s)

    def position(self, link: SerialLink, timeout_s: float) -> float:
        link.send("p?")
        deadline = link.clock() + timeout_s
        while True:
            reply = link.read_line(deadline, "a reply to 'p?'")
            parts = reply.split()
            if len(parts) == 3 and all(_is_int(p) for p in parts):
                return float(int(parts[2]))

    def move(self, link: SerialLink, target: float, timeout_s: float, reply_timeout_s: float,
             homing_timeout_s: float = 60.0) -> float:
        current = self.position(link, reply_timeout_s)
        delta = int(round(target - current))
        if delta:
            link.send(f"mrz {delta}")
            deadline = link.clock() + timeout_s
            while True:
                try:
                    reply = link.read_line(deadline, f"the end of 'mrz {delta}'")
                except DriverTimeout as exc:
                    raise DriverTimeout(
                        f"{link.name}: move of {delta} steps not done within {timeout_s:g} s; the "
                        "motor may be stalled or unpowered"
                    ) from exc
                if reply.lower() == "done.":
                    # v1 in non-blocking mode: "done." means the move started.
                    self._wait_until_still(link, deadline, delta, timeout_s)
                    break
                if reply.lower() in self.MOVE_ENDS:
                    break
                if reply.lower().startswith(self.REFUSALS):
                    raise DriverError(f"{link.name}: Sangaboard rejected 'mrz {delta}': {reply}")
        return self.position(link, reply_timeout_s)

    def _wait_until_still(self, link: SerialLink, deadline: float, delta: int,
                          timeout_s: float) -> None:
        while True:
            link.send("moving?")
            reply = link.read_line(deadline, "a reply to 'moving?'").lower()
            while reply not in ("true", "false") and not reply.startswith(self.REFUSALS):
                reply = link.read_line(deadline, "a reply to 'moving?'").lower()  # stray line
            if reply != "true":
                return  # still, or a board without the query (its moves block)
            if link.clock() >= deadline:
                raise DriverTimeout(
                    f"{link.name}: move of {delta} steps not done within {timeout_s:g} s; "
                    "the motor may be stalled or unpowered")
            link.sleep(link.poll_s)

    def release(self, link: SerialLink, timeout_s: float) -> None:
        """De-energise the coils (they heat the rail and draw current while holding)."""
        link.send("release")
        deadline = link.clock() + timeout_s
        while True:
            reply = link.read_line(deadline, "a reply to 'release'")
            if reply.lower().startswith(("motors released", "done")):
                return
            if reply.lower().startswith(self.REFUSALS):
                return  # a board without the command: nothing to release


def _int(text: str) -> int | None:
    try:
        return int(text)
    except ValueError:
        return None


def _is_int(text: str) -> bool:
    return _int(text.lstrip("-+")) is not None


def _alarm_text(reply: str) -> str:
    return GRBL_ALARMS.get(_int(reply[6:]), "see the grbl 1.1 alarm codes")


@dataclass(frozen=True)
class SerialMotion:
    """How a serial focus motor moves.

    backlash : float
        Overshoot (native units) so that every move ends approaching in the ``+`` direction.
    settle_s : float
        Wait after each move (vibration of a rail), seconds.
    feed_mm_min : float
        grbl feed rate, mm/min.
    home : bool
        grbl: home with ``$H`` out of the start-up Alarm (else unlock with ``$X``).
    """

    backlash: float = 0.0
    settle_s: float = 0.1
    feed_mm_min: float = 200.0
    home: bool = True

    def __post_init__(self):
        if self.backlash < 0 or self.settle_s < 0:
            raise ValueError("serial focus: motion.backlash and motion.settle_s must be >= 0")
        if self.feed_mm_min <= 0:
            raise ValueError("serial focus: motion.feed_mm_min must be > 0")


@dataclass(frozen=True)
class SerialTiming:
    """The serial link's speed and deadlines.

    baudrate : int
    startup_timeout_s : float
        For the banner after opening (and after a reset).
    reply_timeout_s : float
        For an ``ok`` or a status report.
    homing_timeout_s : float
        For ``$H``.
    poll_s : float
        Wait between reads of a quiet port.
    """

    baudrate: int = 115200
    startup_timeout_s: float = 5.0
    reply_timeout_s: float = 2.0
    homing_timeout_s: float = 60.0
    poll_s: float = 0.02


class SerialFocus(FocusActuator):
    """A focus motor or macro rail on a serial port (``open_focus("serial", port=..., protocol=...)``).

    Parameters
    ----------
    port : str
        Anything ``serial.serial_for_url`` opens: ``/dev/ttyUSB0``, ``loop://``, ``simfw://NAME``.
    protocol : "grbl" | "sangaboard"
    calibration : TableCalibration or dict, optional
        Native units (grbl mm / Sangaboard steps) -> dioptres.
    rail : RailGeometry or dict, optional
        Instead of ``calibration``: the optics of a rail (mm; Sangaboard steps via ``steps_per_mm``).
    steps_per_mm : float, optional
        Sangaboard: steps per mm for ``rail``; grbl: to report ``motor_steps``.
    motion : SerialMotion or dict
        Backlash, settling, feed rate, homing.
    timing : SerialTiming or dict
        Baud rate, deadlines, polling.
    clock, sleep : callables
        Time source (seconds) and sleep, injectable so tests run on simulated time.
    """

    driver_name = "serial"

    def __init__(
        self,
        port: str,
        *,
        protocol: str = "grbl",
        calibration: TableCalibration | dict[str, Any] | None = None,
        rail: RailGeometry | dict[str, Any] | None = None,
        steps_per_mm: float | None = None,
        motion: SerialMotion | dict[str, Any] = SerialMotion(),
        timing: SerialTiming | dict[str, Any] = SerialTiming(),
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ):
        super().__init__()
        if protocol not in ("grbl", "sangaboard"):
            raise ValueError(f"serial focus: protocol must be 'grbl' or 'sangaboard', got {protocol!r}")
        if (calibration is None) == (rail is None):
            raise ValueError(
                "serial focus: give exactly one of calibration= (a units->dioptres table) or rail= "
                "(rail geometry), so motor positions can be turned into dioptres"
            )
        if isinstance(calibration, dict):
            calibration = TableCalibration.from_mapping(calibration, name=f"serial focus {port}")
        if isinstance(rail, dict):
            rail = RailGeometry(**rail)
        if protocol == "sangaboard" and rail is not None and not steps_per_mm:
            raise ValueError("serial focus: a Sangaboard with rail geometry needs steps_per_mm")
        motion = option_group(SerialMotion, motion, "motion", "serial focus")
        timing = option_group(SerialTiming, timing, "timing", "serial focus")
        self.port = port
        self.protocol_name = protocol
        self._calibration = calibration
        self._rail = rail
        self._steps_per_mm = steps_per_mm
        self._backlash = float(motion.backlash)
        self._settle_s = float(motion.settle_s)
        self._timeouts = (timing.startup_timeout_s, timing.reply_timeout_s, timing.homing_timeout_s)
        self._clock, self._sleep = clock, sleep
        self._link = SerialLink(port, baudrate=timing.baudrate, name=self.name, clock=clock,
                                sleep=sleep, poll_s=timing.poll_s)
        self._protocol = (GrblProtocol(feed_mm_min=motion.feed_mm_min, home=motion.home)
                          if protocol == "grbl" else SangaboardProtocol())
        self._native: float | None = None
        #: Moves made (native target, native reached), backlash overshoots included.
        self.moves: list[tuple[float, float]] = []
        self.reconnects = 0

    @property
    def name(self) -> str:
        return f"{getattr(self, 'protocol_name', 'serial')} focus on {getattr(self, 'port', '?')}"

    # -- mapping
    def _to_dpt(self, native: float) -> float:
        if self._calibration is not None:
            return self._calibration.to_dpt(native)
        mm = native / self._steps_per_mm if self._protocol.units == "steps" else native
        return self._rail.to_dpt(mm)

    def _to_native(self, dpt: float) -> float:
        if self._calibration is not None:
            return self._calibration.to_units(dpt)
        mm = self._rail.to_mm(dpt)
        return mm * self._steps_per_mm if self._protocol.units == "steps" else mm

    def _native_min(self) -> float:
        if self._calibration is not None:
            return float(self._calibration.units[0])
        lo = self._rail.travel_mm[0]
        return lo * self._steps_per_mm if self._protocol.units == "steps" else lo

    @property
    def focus_range(self) -> FocusRange:
        return (self._calibration or self._rail).focus_range

    @property
    def position_dpt(self) -> float | None:
        return None if self._native is None else self._to_dpt(self._native)

    @property
    def position_native(self) -> float | None:
        """Position in native units (grbl mm, Sangaboard steps)."""
        return self._native

    @property
    def motor_steps(self) -> int | None:
        if self._native is None:
            return None
        if self._protocol.units == "steps":
            return int(round(self._native))
        return None if self._steps_per_mm is None else int(round(self._native * self._steps_per_mm))

    # -- device
    def _open(self) -> None:
        self._link.open()
        try:
            self._startup()
        except BaseException:
            self._link.close()
            raise

    def _startup(self) -> None:
        startup, _, homing = self._timeouts
        self._native = self._protocol.startup(self._link, startup, homing)

    def _close(self) -> None:
        self._link.close()

    def release(self) -> None:
        """Between sweeps: a Sangaboard de-energises its coils (grbl idles its steppers on its
        own, after ``$1`` ms). Best effort: a failure here is logged by nobody and harms none."""
        if self._link.port is None or not hasattr(self._protocol, "release"):
            return
        import serial

        try:
            self._protocol.release(self._link, self._timeouts[1])
        except (DriverError, serial.SerialException, OSError):
            pass

    def _with_reconnect(self, operation: Callable[[], float]) -> float:
        import serial

        try:
            return operation()
        except (serial.SerialException, OSError) as exc:
            if isinstance(exc, DriverError):
                raise
            self.reconnects += 1
            try:
                self._link.reopen()
                self._startup()
                return operation()
            except (serial.SerialException, OSError) as again:
                if isinstance(again, DriverError):
                    raise
                raise DriverError(
                    f"{self.name}: port dropped and did not come back after one reconnect ({again}); "
                    "check the USB cable and the controller's power"
                ) from again

    def _move_native(self, target: float, timeout_s: float) -> float:
        _, reply, homing = self._timeouts
        reached = self._protocol.move(self._link, target, timeout_s, reply, homing)
        self.moves.append((target, reached))
        self._native = reached
        return reached

    def _move_to(self, position_dpt: float, timeout_s: float) -> float:
        target = self._to_native(position_dpt)

        def operation() -> float:
            current = self._native
            if self._backlash and current is not None and target < current:
                # Approach from below: overshoot past the target, then come back up.
                below = max(target - self._backlash, self._native_min())
                if below < target:
                    self._move_native(below, timeout_s)
            return self._move_native(target, timeout_s)

        self._with_reconnect(operation)
        if self._settle_s:
            self._sleep(self._settle_s)
        return self.position_dpt
