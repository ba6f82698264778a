"""The fault-injection table (benchmarks/fault_injection.py) passes every row against a fresh
daemon: the attacks of issue 15 end to end, with real processes."""

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "fault_injection.py"


@pytest.mark.slow
def test_every_attack_is_held():
    pytest.importorskip("aiohttp", reason="the web interface needs aiohttp")
    done = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True,
                          timeout=400)
    assert done.returncode == 0, done.stdout + done.stderr
    assert " rows pass" in done.stdout and "failed" not in done.stdout.splitlines()[-1]
