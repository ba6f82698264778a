"""When per-slice work is worth handing to another thread.

The pipeline overlaps its per-slice work on worker threads (OpenCV and numpy release the GIL):
depth from focus measures the next slices while the scan updates its running peak, the
all-in-focus selection measures a slice ahead, and the slices are warped beside depth. Each
hand-off (a queue, a wake-up, the GIL taken back) costs about the same whatever the frame size,
while the work it overlaps grows with the pixels, so on small frames the hand-offs cost more
than the overlap gives (docs/presets.md has the measured crossover).
"""

from __future__ import annotations

#: Frames (pixels each, at their full size) from which the per-slice work runs on worker
#: threads; smaller ones are done on the calling thread.
OVERLAP_MIN_PIXELS = 250_000


def overlap_pays(pixels: int) -> bool:
    """Whether per-slice work on frames of ``pixels`` pixels is worth a worker thread."""
    return int(pixels) >= OVERLAP_MIN_PIXELS
