"""The three folders install as one namespace, and the CLI behaves as documented."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

import focusd.daemon
import focusd.drivers
import focusd.pipeline
from focusd.daemon.cli import COMMANDS, main

REPO = Path(__file__).resolve().parents[1]
SHARED_STACKS = REPO.parent / "shared" / "data" / "stacks"


def test_namespace_names():
    assert focusd.pipeline.__name__ == "focusd.pipeline"
    assert focusd.daemon.__name__ == "focusd.daemon"
    assert focusd.drivers.__name__ == "focusd.drivers"


def test_pipeline_imports_neither_daemon_nor_drivers():
    code = (
        "import sys, pkgutil, importlib, focusd.pipeline as p\n"
        "for m in pkgutil.iter_modules(p.__path__): importlib.import_module('focusd.pipeline.' + m.name)\n"
        "bad = [m for m in sys.modules if m.startswith(('focusd.daemon', 'focusd.drivers'))]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_help_on_every_subcommand(capsys):
    for name in COMMANDS:
        __import__(COMMANDS[name])  # every verb ships: a broken import fails here
        with pytest.raises(SystemExit) as exc:
            main([name, "--help"])
        assert exc.value.code == 0
        assert "usage: focusd " + name in capsys.readouterr().out


def test_exit_codes(tmp_path):
    def run(*args):
        return subprocess.run(
            [sys.executable, "-m", "focusd.daemon.cli", *args], capture_output=True, text=True
        )

    ok = run("--version")
    assert ok.returncode == 0 and ok.stdout.startswith("focusd ")
    usage = run("info")  # missing STACK
    assert usage.returncode == 2 and "usage:" in usage.stderr
    unknown = run("no-such-verb")
    assert unknown.returncode == 2
    missing = run("info", str(tmp_path / "nope"))
    assert missing.returncode == 1
    assert missing.stderr.count("\n") == 1 and "Traceback" not in missing.stderr
    assert "no such stack" in missing.stderr


@pytest.mark.skipif(not SHARED_STACKS.is_dir(), reason="shared real stacks not present")
def test_info_reads_every_shared_stack(capsys):
    for folder in sorted(p for p in SHARED_STACKS.iterdir() if p.is_dir()):
        assert main(["info", str(folder)]) == 0
        out = capsys.readouterr().out
        assert "frames" in out and "missing     " in out
