"""When per-slice work is worth handing to another thread.

The pipeline overlaps its per-slice work on worker threads (OpenCV and numpy release the GIL):
depth from focus measures the next slices while the scan updates its running peak, and the
all-in-focus selection measures a slice ahead. Each hand-off (a queue, a wake-up, the GIL taken
back) costs about the same whatever the frame size, while the work it overlaps grows with the
pixels, so on small frames the hand-offs cost more than the overlap gives (docs/presets.md has
the measured crossover). The warps beside depth, one hand-off for the whole stage, run on a
thread of their own at every size.
"""

from __future__ import annotations

import threading

#: Frames (pixels each, at their full size) from which the per-slice work runs on worker
#: threads; smaller ones are done on the calling thread.
OVERLAP_MIN_PIXELS = 250_000


def overlap_pays(pixels: int) -> bool:
    """Whether per-slice work on frames of ``pixels`` pixels is worth a worker thread."""
    return int(pixels) >= OVERLAP_MIN_PIXELS


#: Held by OpenCV work that runs beside the calling thread's (the warps beside depth, one
#: slice at a time) and by the one OpenCV call whose result depends on how many of OpenCV's
#: threads are free when it runs: the fast global smoother (depth's fill) splits its passes
#: among them and its output changes in the last bits with the split (31 of 100 calls on one
#: input differed with a cubic warp running on another thread). Held around each, it keeps a
#: prepared stack's depth the same from run to run; OpenCV work that a caller runs on threads
#: of its own at the same time (a second stack prepared beside the first) can still move
#: those last bits.
OPENCV_SPLIT_LOCK = threading.Lock()
