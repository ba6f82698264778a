"""focusd.daemon: the process: command line, configuration, service, workers."""

from __future__ import annotations

import sys
from pathlib import Path


def _installed_version() -> str:
    """The installed distribution's version, from its ``focusd-<version>.dist-info`` folder on
    ``sys.path`` (what ``importlib.metadata.version`` finds, without importing
    ``importlib.metadata``: 36-49 ms of every command's start-up, measured with
    ``python -X importtime``), else from
    ``importlib.metadata``."""
    for entry in sys.path:
        try:
            found = sorted(Path(entry or ".").glob("focusd-*.dist-info"))
        except OSError:
            continue
        for info in found:
            try:
                lines = (info / "METADATA").read_text(encoding="utf-8").splitlines()
            except OSError:
                continue
            for line in lines:
                if line.startswith("Version:"):
                    return line.split(":", 1)[1].strip()
                if not line.strip():
                    break  # the headers end at the first blank line
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("focusd")
    except PackageNotFoundError:  # pragma: no cover - running from an uninstalled tree
        return "0.0.0+unknown"


__version__ = _installed_version()
