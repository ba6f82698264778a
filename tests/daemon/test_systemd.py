"""The systemd unit: systemd-analyze verify accepts it without a single warning."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from _machine import missing

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "systemd" / "focusd.service"
INSTALLED_SCRIPT = "/opt/focusd/venv/bin/focusd"


def _unit_for_this_machine(tmp_path: Path) -> Path:
    # verify checks that ExecStart exists: point it at this venv's console script.
    script = Path(sys.executable).with_name("focusd")
    if not script.exists():
        pytest.skip("the focusd console script is not installed in this venv")
    text = UNIT.read_text()
    assert INSTALLED_SCRIPT in text
    unit = tmp_path / "focusd.service"
    unit.write_text(text.replace(INSTALLED_SCRIPT, str(script)))
    return unit


def _settings() -> dict[str, list[str]]:
    parser = configparser.ConfigParser(strict=False, interpolation=None,
                                       dict_type=_MultiDict, empty_lines_in_values=False)
    parser.optionxform = str
    parser.read_string(UNIT.read_text())
    return {k: v.split("\n") for k, v in parser["Service"].items()}


class _MultiDict(dict):
    def __setitem__(self, key, value):
        if key in self and isinstance(value, list) and isinstance(self[key], list):
            self[key].extend(value)
        else:
            super().__setitem__(key, value)


def test_unit_has_what_the_daemon_needs():
    s = _settings()
    assert s["Type"] == ["notify"] and s["Restart"] == ["on-failure"]
    assert int(s["WatchdogSec"][0]) > 0 and s["KillMode"] == ["mixed"]
    assert set(s["SupplementaryGroups"][0].split()) == {"video", "gpio", "dialout"}
    assert s["StateDirectory"] == ["focusd"] and s["RuntimeDirectory"] == ["focusd"]
    assert s["DevicePolicy"] == ["closed"] and "PrivateDevices" not in s
    allowed = {line.split()[0] for line in s["DeviceAllow"]}
    assert {"char-video4linux", "char-media", "char-dma_heap", "char-gpiochip",
            "char-ttyUSB", "char-ttyACM"} <= allowed
    assert s["ExecStart"][0].startswith(INSTALLED_SCRIPT + " run")
    # the stop timeout must leave room for the worker's shutdown deadline (30 s by default)
    assert int(s["TimeoutStopSec"][0]) > 30


def test_systemd_analyze_verify(tmp_path):
    tool = shutil.which("systemd-analyze")
    if tool is None:
        missing("systemd-analyze is not installed (apt-get install systemd)")
    unit = _unit_for_this_machine(tmp_path)
    result = subprocess.run([tool, "verify", str(unit)], capture_output=True, text=True,
                            timeout=60)
    about_unit = [line for line in (result.stdout + result.stderr).splitlines()
                  if "focusd.service" in line]
    assert result.returncode == 0 and not about_unit, result.stdout + result.stderr


def test_systemd_analyze_security_exposure(tmp_path):
    tool = shutil.which("systemd-analyze")
    if tool is None:
        missing("systemd-analyze is not installed (apt-get install systemd)")
    unit = _unit_for_this_machine(tmp_path)
    result = subprocess.run([tool, "security", "--offline=yes", str(unit)],
                            capture_output=True, text=True, timeout=60)
    if "--offline" in result.stderr and result.returncode != 0:
        pytest.skip("this systemd-analyze has no offline security analysis")
    line = [x for x in result.stdout.splitlines() if "Overall exposure level" in x]
    assert line, result.stdout + result.stderr
    exposure = float(line[0].split(":")[1].split()[0])
    assert exposure <= 3.0, line[0]  # "OK" on systemd's 0 (best) .. 10 scale
