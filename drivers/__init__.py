"""focusd.drivers: cameras and focus actuators behind two small interfaces.

``open_camera(name, **opts)`` / ``open_focus(name, **opts)`` look the backend up by name, import its module
only then (so picamera2 or linuxpy for V4L2 load only when chosen), construct and open it::

    from focusd.drivers import open_camera, open_focus
    with open_camera("sim", scene="layers", size=(320, 240)) as cam, \\
         open_focus("serial", port="loop://", protocol="grbl") as rail:
        ...

Both return an opened device that is also a context manager (see :mod:`focusd.drivers.base`).
"""

from __future__ import annotations

import importlib

from focusd.drivers.errors import DriverError

# name -> "module:Class". Modules are imported lazily: heavy or platform-only dependencies stay unloaded.
CAMERAS: dict[str, str] = {
    "sim": "focusd.drivers.sim.camera:SimCamera",
    "picamera2": "focusd.drivers.picamera2:Picamera2Camera",
    "v4l2": "focusd.drivers.v4l2:V4L2Camera",
    "replay": "focusd.drivers.replay:ReplayCamera",
}
FOCUS_ACTUATORS: dict[str, str] = {
    "serial": "focusd.drivers.serial_focus:SerialFocus",
}


class UnknownDriverError(DriverError, ValueError):
    """No backend of that name."""


def _resolve(kind: str, table: dict[str, str], name: str):
    if name not in table:
        raise UnknownDriverError(
            f"unknown {kind} driver {name!r}; valid names: {', '.join(sorted(table))}"
        )
    module_name, class_name = table[name].split(":")
    module = importlib.import_module(module_name)
    return getattr(module, class_name)


def camera_class(name: str):
    """The Camera class registered as ``name`` (imports its module)."""
    return _resolve("camera", CAMERAS, name)


def focus_class(name: str):
    """The FocusActuator class registered as ``name`` (imports its module)."""
    return _resolve("focus", FOCUS_ACTUATORS, name)


def open_camera(name: str, **options):
    """Construct the camera backend ``name`` with ``options`` and open it."""
    return camera_class(name)(**options).open()


def open_focus(name: str, **options):
    """Construct the focus actuator backend ``name`` with ``options`` and open it."""
    return focus_class(name)(**options).open()


__all__ = [
    "CAMERAS",
    "FOCUS_ACTUATORS",
    "UnknownDriverError",
    "camera_class",
    "focus_class",
    "open_camera",
    "open_focus",
]
