"""Fixtures for the browser tests: headless Chromium (Debian's, driven by Playwright) and a real
``focusd run --http`` daemon with the simulated camera, started as a subprocess.

Skipped with a reason when Playwright or /usr/bin/chromium is missing, a failure under CI
(``make test`` installs both as root: ``apt-get install chromium`` and the test extras; never
``playwright install``).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _machine import missing

CHROMIUM = os.environ.get("FOCUSD_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "browser"


# Module scope, not session: Playwright's sync API keeps an asyncio loop running on the main
# thread while it is open, and any later test calling asyncio.run() there would fail
# ("cannot be called from a running event loop"); pytest closes it when the next test is
# from another module.
@pytest.fixture(scope="module")
def browser():
    try:
        from playwright import sync_api
    except ImportError:
        missing("browser tests need Playwright (pip install playwright)")
    if not (Path(CHROMIUM).is_file() and os.access(CHROMIUM, os.X_OK)):
        missing(f"browser tests need Chromium at {CHROMIUM} (apt-get install chromium)")
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            yield browser
        finally:
            browser.close()


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


class WebDaemon:
    """``focusd run --http 127.0.0.1:0`` with the simulated camera; ``url`` once it serves."""

    def __init__(self, tmp: Path, *overrides: str, timeout_s: float = 60.0):
        self.log_path = tmp / "daemon.log"
        args = [sys.executable, "-m", "focusd.daemon.cli", "run", "--output", str(tmp / "out"),
                "--socket", str(tmp / "c.sock"), "--http", "127.0.0.1:0"]
        for o in overrides:
            args += ["--set", o]
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, cwd=tmp,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.url = self._wait_url(timeout_s)

    @property
    def token(self) -> str:
        """The access token (required on loopback too), from the default token file."""
        return (self.log_path.parent / "out" / "http-token").read_text().strip()

    @property
    def link(self) -> str:
        """The link `focusd status` prints: it logs the browser in (a cookie) and redirects."""
        return f"{self.url}?token={self.token}"

    def _wait_url(self, timeout_s: float) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            text = self.log_path.read_text(errors="replace")
            m = re.search(r"http: web interface on (http://\S+/)", text)
            if m and "ready:" in text:
                return m.group(1)
            if self.proc.poll() is not None:
                raise AssertionError(f"focusd run exited ({self.proc.returncode}):\n{text}")
            time.sleep(0.1)
        raise AssertionError(f"focusd run did not serve within {timeout_s} s:\n"
                             f"{self.log_path.read_text(errors='replace')}")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()
        return self.proc.returncode


@pytest.fixture(scope="module")
def web_daemon(tmp_path_factory, artifacts):
    tmp = tmp_path_factory.mktemp("web")
    daemon = WebDaemon(
        tmp, 'camera.options={scene="layers", size=[320, 213], optics="dslr", timing={realtime=false}}',
        "sweep.slices=6", "sweep.near_dpt=2.5", "sweep.far_dpt=0.0")
    try:
        yield daemon
    finally:
        code = daemon.stop()
        shutil.copy(daemon.log_path, artifacts / "daemon.log")
        assert code == 0, daemon.log_path.read_text(errors="replace")


@pytest.fixture
def start_web_daemon(tmp_path_factory, artifacts):
    """A factory: ``start_web_daemon(*overrides) -> WebDaemon``; stopped (exit 0 checked) after."""
    started: list[WebDaemon] = []

    def start(*overrides: str) -> WebDaemon:
        daemon = WebDaemon(tmp_path_factory.mktemp("web"), *overrides)
        started.append(daemon)
        return daemon

    yield start
    for i, daemon in enumerate(started):
        code = daemon.stop()
        shutil.copy(daemon.log_path, artifacts / f"daemon-extra-{i}.log")
        assert code == 0, daemon.log_path.read_text(errors="replace")
