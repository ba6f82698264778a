"""Our debouncer: bouncing contacts give one press; glitches shorter than the window give none."""

from __future__ import annotations

import os
import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.daemon.button import ButtonWatcher, Debouncer, FifoSource


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_bouncy_press_and_release_count_once():
    clock = Clock()
    d = Debouncer(0.030, clock=clock)
    # contact bounce: 1 0 1 0 1 within 5 ms, then held
    for i, level in enumerate([1, 0, 1, 0, 1]):
        clock.t = 100.0 + i * 0.001
        assert not d.edge(bool(level))
    clock.t = 100.020
    assert not d.poll()  # not held for 30 ms yet
    clock.t = 100.0341
    assert d.poll() and d.pressed and d.presses == 1
    clock.t = 100.5
    d.edge(False)
    d.edge(True, at=100.501)
    d.edge(False, at=100.502)
    assert not d.poll(100.6) and not d.pressed
    assert d.presses == 1


def test_glitch_shorter_than_window_is_ignored():
    d = Debouncer(0.050, clock=Clock())
    d.edge(True, at=1.0)
    d.edge(False, at=1.02)
    assert not d.poll(2.0)
    assert d.presses == 0 and not d.pressed


def test_zero_window_passes_edges_through():
    d = Debouncer(0.0, clock=Clock())
    assert d.edge(True, at=1.0)
    assert not d.edge(False, at=1.1)
    assert d.edge(True, at=1.2)
    assert d.presses == 2


@settings(max_examples=200, deadline=None)
@given(
    presses=st.lists(
        st.tuples(
            st.lists(st.floats(0.0001, 0.004), min_size=0, max_size=6),  # bounce gaps
            st.floats(0.02, 0.5),  # held time after bouncing stops
            st.floats(0.02, 0.5),  # released time
        ),
        min_size=0,
        max_size=8,
    )
)
def test_each_real_press_counts_exactly_once(presses):
    """A press = bouncing edges (each gap < 5 ms) then a hold >= 20 ms; window 15 ms."""
    d = Debouncer(0.015, clock=Clock())
    t = 0.0
    fired = 0
    for bounces, held, released in presses:
        level = True
        fired += d.edge(True, at=t)
        for gap in bounces:
            t += gap
            level = not level
            fired += d.edge(level, at=t)
        if not level:
            t += 0.001
            fired += d.edge(True, at=t)
        t += held
        fired += d.poll(t)
        fired += d.edge(False, at=t)
        t += released
        fired += d.poll(t)
    assert fired == len(presses) == d.presses


def test_fifo_watcher_end_to_end(tmp_path):
    path = tmp_path / "button.fifo"
    source = FifoSource(path)
    pressed = threading.Event()
    count = []

    def on_press():
        count.append(1)
        pressed.set()

    watcher = ButtonWatcher(source, 0.02, on_press)
    watcher.start()
    try:
        fd = os.open(path, os.O_WRONLY)
        os.write(fd, b"1\n0\n1\n")  # bounce in one burst, then held
        assert pressed.wait(3)
        os.write(fd, b"0\n")
        os.close(fd)
    finally:
        watcher.stop()
    assert count == [1]


def test_gpiozero_source_on_mock_pins():
    gpiozero = pytest.importorskip("gpiozero")
    from gpiozero.pins.mock import MockFactory

    from focusd.daemon.button import GpiozeroSource

    previous = gpiozero.Device.pin_factory
    gpiozero.Device.pin_factory = MockFactory()
    try:
        source = GpiozeroSource(17, active_low=True)
        pin = gpiozero.Device.pin_factory.pin(17)
        pressed = threading.Event()
        watcher = ButtonWatcher(source, 0.03, pressed.set)
        watcher.start()
        try:
            for _ in range(3):  # bounce: mock pins deliver every edge, our debouncer sorts it out
                pin.drive_low()
                pin.drive_high()
            pin.drive_low()  # pressed (active low) and held
            assert pressed.wait(3)
            pin.drive_high()
        finally:
            watcher.stop()
        assert watcher.debouncer.presses == 1
    finally:
        gpiozero.Device.pin_factory = previous
