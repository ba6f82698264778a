"""focusd.daemon: the process: command line, configuration, service, workers."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("focusd")
except PackageNotFoundError:  # pragma: no cover - running from an uninstalled tree
    __version__ = "0.0.0+unknown"
