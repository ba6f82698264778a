"""ReplayCamera: a recorded focal stack played back as if a camera captured it.

The "lens" has the stack's positions: a requested position shows the recorded slice nearest to it, with
that slice's metadata (exposure, gain, timestamps re-based on a simulated frame clock), through the same
Frame path as live cameras. A sweep planned at the recorded positions reproduces the stack.

Faults for testing the daemon: ``drop_frames`` (delivery indices that time out once, as a frame lost on
the bus) and ``stuck_after_frames`` (the shown slice freezes while the reports follow the requests).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from focusd.drivers.base import Camera, Capabilities, FocusRange, Frame
from focusd.drivers.errors import DriverError, DriverTimeout


class ReplayCamera(Camera):
    """Play back ``stack`` (a FocalStack, or a path read with ``focusd.pipeline.stack.read_stack``).

    Parameters
    ----------
    stack : FocalStack or path
    lens_positions_dpt : sequence, optional
        Positions for a stack that does not record them (passed to read_stack).
    frame_rate_fps : float
        Simulated frame clock for timestamps.
    drop_frames : iterable of int
        Delivery indices (0-based count of capture_frame calls) that raise DriverTimeout once.
    stuck_after_frames : int, optional
        From this delivery on the shown slice no longer changes.
    """

    driver_name = "replay"

    def __init__(self, stack: Any, *, lens_positions_dpt=None, frame_rate_fps: float = 30.0,
                 drop_frames=(), stuck_after_frames: int | None = None, **read_options):
        super().__init__()
        self._source = stack
        self._read_options = dict(read_options)
        if lens_positions_dpt is not None:
            self._read_options["lens_positions_dpt"] = lens_positions_dpt
        self._period_ns = int(round(1e9 / frame_rate_fps))
        self._drop = set(int(i) for i in drop_frames)
        self._stuck_after = stuck_after_frames
        self._stack = None

    @property
    def name(self) -> str:
        src = self._source if isinstance(self._source, (str, os.PathLike)) else "in-memory stack"
        return f"replay camera ({src})"

    def _open(self) -> None:
        stack = self._source
        if isinstance(stack, (str, os.PathLike)):
            from focusd.pipeline.stack import read_stack

            stack = read_stack(stack, **self._read_options)
        positions = stack.lens_positions_dpt()
        if positions is None:
            raise DriverError(
                f"{self.name}: the stack does not record lens positions; pass lens_positions_dpt "
                "(--lens-positions-dpt) to replay it"
            )
        self._stack = stack
        self._positions = positions
        self._shown = int(np.argmin(positions))
        self._requested: float | None = None
        self._delivered = 0
        self._attempts = 0
        #: (delivery index, slice index shown) per delivered frame.
        self.history: list[tuple[int, int]] = []

    def _close(self) -> None:
        pass

    def _loaded(self):
        if self._stack is None:
            self._check_open()
        return self._stack

    @property
    def focus_range(self) -> FocusRange:
        self._loaded()
        return FocusRange(float(self._positions.max()), float(self._positions.min()))

    @property
    def capabilities(self) -> Capabilities:
        return Capabilities(pixels=True, reports_lens_position=True, lens_lag_frames=0,
                            lens_slew_dpt_per_frame=None, frame_rate_fps=1e9 / self._period_ns)

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return tuple(self._loaded().frames.shape[1:])

    @property
    def frame_dtype(self) -> np.dtype:
        return self._loaded().frames.dtype

    @property
    def color(self) -> str:
        return self._loaded().color

    def camera_info(self) -> dict[str, Any]:
        cam = self._loaded().camera
        extra = dict(cam.extra)
        extra.update({"driver": "replay", "replayed_from": str(self._loaded().source)})
        return {"model": cam.model, "focal_length_mm": cam.focal_length_mm, "f_number": cam.f_number,
                "pixel_pitch_mm": cam.pixel_pitch_mm, "width": cam.width, "height": cam.height,
                "extra": extra}

    def recorded_positions_dpt(self) -> list[float]:
        """The stack's lens positions, in its frame order."""
        self._loaded()
        return [float(p) for p in self._positions]

    def _request_lens_position(self, position_dpt: float) -> None:
        self._requested = position_dpt
        if self._stuck_after is None or self._delivered < self._stuck_after:
            self._shown = int(np.argmin(np.abs(self._positions - position_dpt)))

    def _next_frame(self, timeout_s: float) -> Frame:
        attempt = self._attempts
        self._attempts += 1
        if attempt in self._drop:
            raise DriverTimeout(f"{self.name}: frame {attempt} dropped (injected fault)")
        k = self._delivered
        self._delivered += 1
        i = self._shown
        info = self._stack.info[i]
        self.history.append((k, i))
        reported = self._requested if self._requested is not None else float(self._positions[i])
        stuck = self._stuck_after is not None and k >= self._stuck_after
        return Frame(
            pixels=self._stack.frames[i].copy(),
            # A stuck replay lens still *reports* the request (open-loop), like a jammed VCM.
            lens_position_dpt=reported if stuck else float(self._positions[i]),
            lens_position_requested_dpt=self._requested,
            lens_position_reported_dpt=reported,
            timestamp_ns=k * self._period_ns,
            sensor_timestamp_ns=k * self._period_ns,
            exposure_us=info.exposure_us,
            analogue_gain=info.analogue_gain,
            f_number=info.f_number if info.f_number is not None else self._stack.camera.f_number,
            colour_gains=info.colour_gains,
            motor_steps=info.motor_steps,
            extra={"replayed_slice": i},
        )
