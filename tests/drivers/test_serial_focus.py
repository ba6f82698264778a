"""Serial focus (grbl, Sangaboard) against the simulated firmware, on simulated time.

The firmware and the driver share one fake clock whose ``sleep`` advances time, so stalls, homing and
timeouts take no real time. One test per protocol also runs over a real pseudo-terminal pair.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from focusd.daemon.sweep import plan_sweep, run_sweep
from focusd.drivers import open_focus
from focusd.drivers.base import RailGeometry, TableCalibration
from focusd.drivers.errors import DriverError, DriverTimeout, FocusRangeError, SweepAborted
from focusd.drivers.serial_focus import SerialFocus
from focusd.drivers.sim.camera import SimCamera
from focusd.drivers.sim.firmware import GrblFirmware, SangaboardFirmware, register, serve_pty

# grbl: 20 mm of a motorised focus <-> 0..5 dpt, in machine Z after homing (negative space:
# the switch at 0, a 1 mm pull-off); Sangaboard: 0..5000 steps <-> 0..5 dpt.
GRBL_CAL = {"units": [-21.0, -1.0], "dpt": [0.0, 5.0]}
SANGA_CAL = {"units": [0, 5000], "dpt": [0.0, 5.0]}


class FakeClock:
    def __init__(self):
        self.t = 1000.0
        self.slept = 0.0

    def now(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s
        self.slept += s


@pytest.fixture
def clock():
    return FakeClock()


def grbl(clock, **fw_kw):
    fw = GrblFirmware(clock=clock.now, **fw_kw)
    return fw, register(fw)


def sanga(clock, **fw_kw):
    fw = SangaboardFirmware(clock=clock.now, **fw_kw)
    return fw, register(fw)


def focus(url, clock, protocol="grbl", **kw):
    kw.setdefault("calibration", GRBL_CAL if protocol == "grbl" else SANGA_CAL)
    return open_focus("serial", port=url, protocol=protocol, clock=clock.now, sleep=clock.sleep, **kw)


# ------------------------------------------------------------------------------ grbl
def test_grbl_waits_for_banner_homes_and_moves_to_dioptres(clock):
    fw, url = grbl(clock, boot_s=1.5, homing_s=4.0)
    with focus(url, clock, motion={"backlash": 0.5, "settle_s": 0.2}) as rail:
        assert fw.received[:2] == ["$$", "$H"]  # settings, then out of the start-up Alarm
        assert b"\x18" not in fw.realtime_received  # the banner came: no reset needed
        assert clock.t - 1000.0 >= 1.5 + 4.0  # waited for the banner and the homing cycle
        assert rail.position_native == pytest.approx(-1.0)  # homed: -pull-off, machine Z
        assert rail.move_to(2.5) == pytest.approx(2.5)
        assert fw.axis.position(clock.now()) == pytest.approx(-11.0)
        assert "G53 G1 Z-11.0000 F200" in fw.received
        # Moving down approaches from below: overshoot by the backlash, then up.
        rail.move_to(1.25)
        assert rail.moves[-2:] == [(pytest.approx(-16.5), pytest.approx(-16.5)),
                                   (pytest.approx(-16.0), pytest.approx(-16.0))]
        assert rail.position_dpt == pytest.approx(1.25)
        assert rail.focus_range.near_dpt == 5.0
        with pytest.raises(FocusRangeError, match="grbl focus on simfw"):
            rail.move_to(6.0)


def test_grbl_unlocks_without_homing_and_reports_motor_steps(clock):
    fw, url = grbl(clock)
    with focus(url, clock, motion={"home": False}, steps_per_mm=80) as rail:
        assert "$X" in fw.received and "$H" not in fw.received
        rail.move_to(1.0)
        assert rail.motor_steps == -17.0 * 80


def test_grbl_positions_are_whole_steps_and_arrive_within_half_a_step(clock):
    """grbl moves in steps of 1/$102 mm and reports 3 decimals: a target between two steps is
    reached to within half a step, which is arrival (an exact check waited for ever)."""
    fw, url = grbl(clock, steps_per_mm=100.0)
    cal = {"units": [-21.0, -1.0], "dpt": [0.0, 5.0]}
    with focus(url, clock, calibration=cal) as rail:
        assert rail._protocol.steps_per_mm == 100.0  # read from $$
        reached = rail.move_to(2.5011)  # -10.9956 mm: between the steps -11.00 and -10.99
        native = rail.position_native
        assert native in (pytest.approx(-11.0), pytest.approx(-10.99))
        assert abs(native - (-21.0 + 2.5011 * 4)) <= 0.5 / 100 + 0.0005
        assert reached == pytest.approx(2.5011, abs=0.0015)


def test_grbl_already_powered_controller_is_reset_for_its_banner(clock):
    """A controller powered before the port opened (no reset on open) prints nothing; a soft
    reset (Ctrl-X) makes grbl print its banner (report.c: report_init_message)."""
    fw, url = grbl(clock, reset_on_open=False)
    with focus(url, clock) as rail:
        assert fw.realtime_received[0] == b"\x18"
        assert rail.move_to(1.0) == pytest.approx(1.0)


def test_grbl_status_with_work_coordinates_and_hold_states(clock):
    fw, url = grbl(clock, status_wpos=True)
    fw.work_offset_mm = -5.0
    with focus(url, clock) as rail:
        assert rail.move_to(2.5) == pytest.approx(2.5)  # WPos + WCO = machine Z
        proto = rail._protocol
        assert proto.parse_status("<Hold:0|MPos:0.000,0.000,-3.000|FS:0,0>") == ("Hold", -3.0)
        assert proto.parse_status("<Door:1|WPos:0.000,0.000,1.000|FS:0,0|WCO:0.000,0.000,-5.000>"
                                  ) == ("Door", -4.0)
        assert proto.parse_status("<Idle|MPos:0.000,0.000,-2.500|FS:0,0|Pn:Z>") == ("Idle", -2.5)
        assert proto.parse_status("ok") is None


def test_grbl_survives_garbage_lines(clock):
    fw, url = grbl(clock)
    fw.garbage_every = 2
    with focus(url, clock) as rail:
        for p in (0.5, 3.0, 4.5):
            assert rail.move_to(p) == pytest.approx(p)
        assert rail._link.garbage_lines > 3


def test_grbl_stalled_motor_times_out_with_a_clear_error(clock):
    fw, url = grbl(clock)
    with focus(url, clock) as rail:
        fw.stall = True
        start = clock.t
        with pytest.raises(DriverTimeout, match=r"not finished within 3 s.*stalled"):
            rail.move_to(4.0, timeout_s=3.0)
        assert clock.t - start == pytest.approx(3.0, abs=0.1)  # simulated seconds, not real ones


def test_grbl_hard_limit_locks_it_out_until_a_reset_and_the_driver_recovers(clock):
    """ALARM:1 is a critical event: "[MSG:Reset to continue]" and every line ignored until
    Ctrl-X (protocol.c); the driver resets, re-homes and the next move works."""
    fw, url = grbl(clock)
    with focus(url, clock) as rail:
        fw.alarm_on_move = True
        with pytest.raises(DriverError, match=r"ALARM:1|Alarm.*re-homed"):
            rail.move_to(4.0)
        assert b"\x18" in fw.realtime_received and fw.received.count("$H") == 2
        assert not fw.critical and fw.state == "Idle"
        assert rail.move_to(2.0) == pytest.approx(2.0)


def test_grbl_locked_out_ignores_lines():
    fw = GrblFirmware(clock=lambda: 0.0, boot_s=0.0, noise_lines=0)
    fw.connect()
    fw.read_available(4096)  # the banner
    fw.write(b"$X\n")
    fw.write(b"G53 G1 Z5 F100\n")  # positive machine Z: a soft limit
    fw.write(b"$X\n")
    out = fw.read_available(4096).decode()
    assert "ALARM:2" in out and "[MSG:Reset to continue]" in out
    assert out.count("ok") == 1  # the first $X only: the lockout ignores the second
    fw.write(b"\x18")
    out = fw.read_available(4096).decode()
    assert "Grbl 1.1h" in out and "'$H'|'$X' to unlock" in out


def test_grbl_soft_limit_is_recovered_and_named(clock):
    fw, url = grbl(clock, max_travel_mm=10.0)
    with focus(url, clock) as rail:
        with pytest.raises(DriverError, match="ALARM:2.*soft limit.*recovered"):
            rail.move_to(0.5)  # -19 mm, beyond the 10 mm travel
        assert rail.move_to(4.5) == pytest.approx(4.5)  # -3 mm: fine, after the recovery


def test_grbl_homing_on_a_z_only_rail_with_stock_cycles_is_explained(clock):
    """Stock grbl homes Z and then X/Y (config.h HOMING_CYCLE_0/1): a rail without X/Y
    switches fails with ALARM:9, and the error says what to do."""
    fw, url = grbl(clock, homing_cycles=("Z", "X", "Y"))
    with pytest.raises(DriverError, match=r"ALARM:9.*Z-only rail.*motion.home = false"):
        focus(url, clock)


def test_grbl_reconnects_once_after_a_dropped_port_and_rehomes(clock):
    fw, url = grbl(clock)
    with focus(url, clock) as rail:
        rail.move_to(1.0)
        fw.disconnect_after = 0  # the next line kills the port
        assert rail.move_to(2.0) == pytest.approx(2.0)
        assert rail.reconnects == 1 and fw.resets == 2
        assert fw.received.count("$H") == 2  # a reset loses grbl's position: home again


def test_grbl_missing_banner_times_out(clock):
    fw, url = grbl(clock, boot_s=100.0)  # still in its bootloader: even Ctrl-X goes nowhere
    with pytest.raises(DriverTimeout, match="grbl banner"):
        focus(url, clock)


# ------------------------------------------------------------------------ sangaboard
def test_sangaboard_moves_in_steps_and_waits_for_done(clock):
    fw, url = sanga(clock, steps_per_s=500.0)
    with focus(url, clock, "sangaboard", motion={"settle_s": 0.0}) as stage:
        # The banner shares its line with bootloader noise and is still recognised.
        assert "version" not in fw.received
        t0 = clock.t
        assert stage.move_to(4.0) == pytest.approx(4.0)
        assert stage.motor_steps == 4000
        assert "mrz 4000" in fw.received
        assert clock.t - t0 >= 8.0  # 4000 steps at 500 steps/s on the firmware clock
        stage.move_to(1.0)
        assert "mrz -3000" in fw.received


def test_sangaboard_garbage_stall_and_disconnect(clock):
    fw, url = sanga(clock)
    fw.garbage_every = 3
    with focus(url, clock, "sangaboard", motion={"backlash": 100}) as stage:
        stage.move_to(3.0)
        stage.move_to(2.0)  # down: overshoot to 1900 steps, then up to 2000
        assert [t for t, _ in stage.moves[-2:]] == [1900, 2000]
        fw.disconnect_after = 1
        assert stage.move_to(2.5) == pytest.approx(2.5)
        assert stage.reconnects == 1
        fw.stall = True
        with pytest.raises(DriverTimeout, match="not done within 2 s"):
            stage.move_to(4.0, timeout_s=2.0)


@pytest.mark.parametrize(("version", "help_module", "refusal"),
                         [("v0.5", True, "Type 'help'"), ("v1", True, "Type 'help'"),
                          ("v1", False, "Invalid command"), ("v0.4", True, "Type 'help'")])
def test_sangaboard_firmware_versions(clock, version, help_module, refusal):
    """v0.5 ends a blocking move with "done", v1 with "stopped"; the v0.4 board's banner is
    "OpenFlexure Motor Board"; an unknown command is refused in each one's words (v1 without its
    help module: "Invalid command")."""
    fw, url = sanga(clock, version=version, help_module=help_module)
    with focus(url, clock, "sangaboard", motion={"settle_s": 0.0}) as stage:
        assert stage.move_to(2.0) == pytest.approx(2.0)
        assert "mrz 2000" in fw.received
        fw.read_available(4096)
        fw.write(b"bogus\n")
        assert fw.read_available(4096).decode().startswith(refusal)


def test_a_v1_sangaboard_in_non_blocking_mode_is_waited_for(clock):
    """stage.cpp start_move prints "done." at the start of a non-blocking move: taking it for the
    end would read the position mid-move. The driver polls "moving?" until "false"."""
    fw, url = sanga(clock, version="v1", non_blocking=True, steps_per_s=1000.0)
    with focus(url, clock, "sangaboard", motion={"settle_s": 0.0}) as stage:
        assert stage.move_to(3.0) == pytest.approx(3.0)
        assert stage.motor_steps == 3000
        assert fw.received.count("moving?") >= 2  # asked while it moved, then once still


def test_sangaboard_refusal_is_an_error(clock):
    fw, url = sanga(clock, version="v1")
    with focus(url, clock, "sangaboard", motion={"settle_s": 0.0}) as stage:
        original = fw.handle_line

        def refuse_moves(text):
            if text.startswith("mrz"):
                fw.reply("Invalid command")
            else:
                original(text)

        fw.handle_line = refuse_moves
        with pytest.raises(DriverError, match="rejected 'mrz 3000': Invalid command"):
            stage.move_to(3.0)


def test_sangaboard_coils_are_released_after_a_sweep(clock):
    fw, url = sanga(clock)
    with focus(url, clock, "sangaboard") as stage:
        cam = SimCamera(render=lambda p: np.zeros((8, 8, 3), np.uint8), size=(8, 8),
                        lens_follows=stage).open()
        run_sweep(cam, plan_sweep(cam.focus_range, slices=3, near_dpt=5.0, far_dpt=0.0),
                  focus=stage)
        assert fw.released == 1 and not fw.energised and fw.received[-1] == "release"


def test_rail_geometry_maps_mm_through_the_optics(clock):
    fw, url = sanga(clock)
    rail = RailGeometry(mode="rail", travel_mm=(0.0, 50.0), focus_distance_mm=200.0)
    assert rail.focus_range.near_dpt == pytest.approx(5.0)
    assert rail.focus_range.far_dpt == pytest.approx(4.0)
    with focus(url, clock, "sangaboard", calibration=None, rail=rail, steps_per_mm=100) as stage:
        stage.move_to(4.5)
        # 1000/4.5 - 200 = 22.22 mm = 2222 steps
        assert stage.motor_steps == 2222
    sensor = RailGeometry(mode="sensor", travel_mm=(0.0, 0.3), focal_length_mm=4.74)
    assert sensor.to_dpt(sensor.to_mm(7.0)) == pytest.approx(7.0)


def test_table_calibration_rejects_non_monotonic_tables():
    with pytest.raises(ValueError, match="monotonic"):
        TableCalibration([0, 1, 2], [0, 2, 1])
    cal = TableCalibration([0, 100, 300], [10.0, 5.0, 0.0])
    assert cal.to_units(2.5) == pytest.approx(200.0)
    assert cal.to_dpt(50) == pytest.approx(7.5)


def test_constructor_needs_a_mapping():
    with pytest.raises(ValueError, match="calibration= .* or rail="):
        SerialFocus("loop://")


# ------------------------------------------------------------- sweep with a paired motor
def test_sweep_with_sim_camera_following_the_motor_records_steps(clock):
    fw, url = sanga(clock)
    with focus(url, clock, "sangaboard") as stage:
        cam = SimCamera(render=lambda p: np.full((8, 8, 3), int(p * 40), np.uint8), size=(8, 8),
                        lens_follows=stage).open()
        plan = plan_sweep(cam.focus_range, slices=6, near_dpt=5.0, far_dpt=0.0)
        stack = run_sweep(cam, plan, focus=stage)
        assert stack.lens_positions_dpt() == pytest.approx(np.linspace(0, 5, 6))
        assert [f.motor_steps for f in stack.info] == [0, 1000, 2000, 3000, 4000, 5000]
        assert [int(stack.frames[i, 0, 0, 0]) for i in range(6)] == [0, 40, 80, 120, 160, 200]


def test_disconnect_for_good_mid_sweep_aborts_with_partial_stack(clock):
    fw, url = grbl(clock)
    with focus(url, clock, motion={"feed_mm_min": 2000.0}) as rail:
        cam = SimCamera(render=lambda p: np.full((8, 8, 3), 1, np.uint8), size=(8, 8),
                        lens_follows=rail).open()
        plan = plan_sweep(cam.focus_range, slices=5)
        fw.disconnect_after = 2  # drop after two moves...
        original_connect = fw.connect

        def dead_connect():  # ...and never come back
            original_connect()
            fw.connected = False

        fw.connect = dead_connect
        with pytest.raises(SweepAborted) as info:
            run_sweep(cam, plan, focus=rail)
        assert "did not come back" in str(info.value) or "disconnected" in str(info.value)
        assert info.value.stack is not None and info.value.stack.partial
        assert 0 < len(info.value.stack) < 5


# ---------------------------------------------------------------------- pseudo-terminal
@pytest.mark.parametrize("protocol", ["grbl", "sangaboard"])
def test_real_port_path_over_a_pty(protocol):
    fw = (GrblFirmware(boot_s=0.05, homing_s=0.05) if protocol == "grbl"
          else SangaboardFirmware(boot_s=0.05, steps_per_s=1e6))
    path, stop = serve_pty(fw, already_on=True)  # the banner went out before we opened
    try:
        cal = GRBL_CAL if protocol == "grbl" else SANGA_CAL
        start = time.monotonic()
        # The controller was on before the port opened: grbl is reset (Ctrl-X) for its banner,
        # the Sangaboard asked for its version.
        with SerialFocus(path, protocol=protocol, calibration=cal,
                         motion={"settle_s": 0.0, "feed_mm_min": 60000.0},
                         timing={"startup_timeout_s": 0.3}).open() as dev:
            assert dev.move_to(2.0) == pytest.approx(2.0)
        assert time.monotonic() - start < 5.0
    finally:
        stop()


def test_focus_registry_lists_valid_names():
    from focusd.drivers import UnknownDriverError, focus_class

    assert focus_class("serial") is SerialFocus
    with pytest.raises(UnknownDriverError, match="valid names: serial"):
        focus_class("stepper")


def test_motion_and_timing_options_are_checked_by_name():
    with pytest.raises(ValueError, match=r"motion: .*unexpected keyword argument 'speed'"):
        SerialFocus("loop://", calibration=GRBL_CAL, motion={"speed": 3})
    with pytest.raises(ValueError, match="motion.backlash and motion.settle_s must be >= 0"):
        SerialFocus("loop://", calibration=GRBL_CAL, motion={"backlash": -1})
    with pytest.raises(ValueError, match="timing must be a table"):
        SerialFocus("loop://", calibration=GRBL_CAL, timing=5)
