"""focusd.pipeline: pure functions, arrays in and arrays out.

Conventions, stated once for the whole package:

* A focal stack is an array of shape ``(Z, row, col[, ch])`` in the frames' own dtype
  (``uint8``, ``uint16`` or ``float32``); ``Z`` indexes slices in capture order.
* Lens positions and depths are in **dioptres** (1/m): ``1000 / distance_mm``; 0 is infinity.
  This is exactly libcamera's ``LensPosition``.
* Lengths on the sensor (focal length, pixel pitch, aperture radius, sensor distance) are in
  millimetres; blur radii and image distances are in **pixels** unless a name says ``_mm``.
* Nothing here reads configuration, clocks or drivers; tuning parameters are keyword-only.
"""
