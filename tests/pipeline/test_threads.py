"""Work on other threads leaves the results as they are on one."""

from __future__ import annotations

import os
import threading
import time

import cv2
import numpy as np
import pytest

from focusd.pipeline.threads import OPENCV_SPLIT_LOCK


@pytest.mark.skipif((os.cpu_count() or 1) < 2 or cv2.getNumThreads() < 2,
                    reason="OpenCV's passes split only among two or more threads")
def test_the_fill_is_the_same_while_slices_are_warped_beside_it():
    """The warps beside depth (``PreparedStack``) run OpenCV on another thread; the fill's
    fast global smoother splits its passes among OpenCV's free threads, and its last bits
    change with that split, so the two take ``OPENCV_SPLIT_LOCK`` and a stack's depth is the
    same from run to run. Without the lock in ``_regularize`` 18 of these 40 fills differed
    in their last bits, and without it around the planar fill's moments 19 of its 20."""
    from focusd.pipeline.depth import _regularize

    rng = np.random.default_rng(7)
    h, w = 213, 320
    guide = rng.random((h, w)).astype(np.float32)
    depth_guide = (rng.random((h, w)) * 255).astype(np.uint8)
    raw = rng.random((h, w)).astype(np.float32) * 4.0
    confidence = rng.random((h, w)).astype(np.float32)
    options = {"smoothness": 400.0, "sigma_color": 0.05, "min_weight_confidence": 0.2,
               "depth_guide": depth_guide}
    planar = (None, 0.1)  # (the second pass's planar fill: its smoother passes too)
    alone = _regularize(raw, confidence, guide, "fgs", **options)
    alone_planar = _regularize(raw, confidence, guide, "fgs", **options, planar=planar)

    frame = (rng.random((640, 960, 3)) * 255).astype(np.uint8)
    transform = np.array([[1.001, 0.0, 0.3], [0.0, 1.001, 0.2]])
    stop = threading.Event()

    def warps():  # as PreparedStack.warp_slices does, one slice under the lock at a time
        while not stop.is_set():
            with OPENCV_SPLIT_LOCK:
                cv2.warpAffine(frame, transform, (960, 640),
                               flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP)
            time.sleep(0.0002)  # (its per-slice Python: the lock is not held throughout)

    worker = threading.Thread(target=warps, daemon=True)
    worker.start()
    try:
        differ = sum(not np.array_equal(_regularize(raw, confidence, guide, "fgs", **options),
                                        alone) for _ in range(40))
        differ += sum(not np.array_equal(
            _regularize(raw, confidence, guide, "fgs", **options, planar=planar), alone_planar)
            for _ in range(20))
    finally:
        stop.set()
        worker.join()
    assert differ == 0
