"""The processing worker: shared-memory transfer, crashes and deadlines, output encodings."""

from __future__ import annotations

import dataclasses
import os
import signal
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.daemon.worker import (
    ProcessingSpec,
    ProcessingWorker,
    SharedStack,
    WorkerCrashed,
    WorkerTimeout,
    attach_stack,
    encode_for,
)
from focusd.pipeline.io import linear_to_srgb
from focusd.pipeline.stack import CameraInfo, FocalStack, FrameInfo, read_stack

RECORD_ONLY = ProcessingSpec(composite=False, save_stack=True)


def _stack(z=4, h=24, w=32, dtype=np.uint16, seed=0) -> FocalStack:
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, np.iinfo(dtype).max, size=(z, h, w, 3), dtype=dtype)
    info = [FrameInfo(lens_position_dpt=float(i), f_number=2.0, exposure_us=1000.0,
                      analogue_gain=1.0, timestamp_ns=i) for i in range(z)]
    return FocalStack(frames, info, CameraInfo(model="test", focal_length_mm=4.74, f_number=2.0,
                                               pixel_pitch_mm=0.0014))


def test_shared_stack_round_trip_without_copy():
    stack = _stack()
    shared = SharedStack(stack)
    try:
        view, shm = attach_stack(shared.descriptor)
        np.testing.assert_array_equal(view.frames, stack.frames)
        assert view.frames.base is not None and not view.frames.flags.owndata
        assert [f.lens_position_dpt for f in view.info] == [0.0, 1.0, 2.0, 3.0]
        assert view.camera.focal_length_mm == 4.74
        del view
        shm.close()
    finally:
        shared.release()


@pytest.fixture(scope="module")
def worker():
    w = ProcessingWorker()
    w.start()
    yield w
    w.stop()


def test_worker_process_records_the_shared_stack(worker, tmp_path):
    stack = _stack(dtype=np.uint8, seed=3)
    shared = SharedStack(stack)
    try:
        result = worker.run(shared, tmp_path, RECORD_ONLY, "job-a", timeout_s=60)
    finally:
        shared.release()
    assert result["files"] == ["stack/"]
    back = read_stack(tmp_path / "stack")
    np.testing.assert_array_equal(back.frames, stack.frames)
    assert worker.pid != os.getpid()


def test_killed_worker_fails_the_job_and_is_replaced(worker, tmp_path):
    first_pid = worker.pid
    big = _stack(z=3, h=8, w=8)
    shared = SharedStack(big)
    # kill the child while it holds the job: stop it first so the job cannot finish
    os.kill(first_pid, signal.SIGSTOP)
    killer = threading.Timer(0.3, os.kill, args=(first_pid, signal.SIGKILL))
    killer.start()
    try:
        with pytest.raises(WorkerCrashed, match="killed by signal 9"):
            worker.run(shared, tmp_path / "a", RECORD_ONLY, "job-b", timeout_s=60)
        (tmp_path / "b").mkdir()
        assert worker.run(shared, tmp_path / "b", RECORD_ONLY, "job-c", timeout_s=60)["files"]
    finally:
        killer.cancel()
        shared.release()
    assert worker.pid not in (None, first_pid)


def test_deadline_kills_a_hung_worker(worker, tmp_path):
    pid = worker.pid
    shared = SharedStack(_stack(z=2, h=8, w=8))
    os.kill(pid, signal.SIGSTOP)  # a hung composite
    try:
        with pytest.raises(WorkerTimeout, match="longer than 0.5 s"):
            worker.run(shared, tmp_path, RECORD_ONLY, "job-d", timeout_s=0.5)
    finally:
        shared.release()
    assert worker.pid is None or worker.pid != pid


def test_processing_errors_come_back_as_messages(worker, tmp_path):
    from focusd.daemon.worker import ProcessingFailed

    shared = SharedStack(_stack(z=2, h=8, w=8))
    try:
        with pytest.raises(ProcessingFailed, match="StackError.*already exists"):
            (tmp_path / "stack").mkdir()
            worker.run(shared, tmp_path, RECORD_ONLY, "job-e", timeout_s=60)
        # a one-slice stack cannot be composited: a clear error, not a crash
        one = SharedStack(_stack(z=1, h=8, w=8))
        try:
            (tmp_path / "x").mkdir()
            with pytest.raises(ProcessingFailed, match="at least 2 slices"):
                worker.run(one, tmp_path / "x", dataclasses.replace(RECORD_ONLY, save_stack=False,
                                                                  composite=True), "f", 60)
        finally:
            one.release()
    finally:
        shared.release()


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 65535))
def test_encodings_preserve_values(code):
    u16 = np.full((1, 1, 3), code, np.uint16)
    assert encode_for("tiff", u16, "srgb", 65535.0)[0, 0, 0] == code
    assert abs(int(encode_for("jpeg", u16, "srgb", 65535.0)[0, 0, 0]) - code / 257) <= 0.5
    as_float = u16.astype(np.float32)  # a float composite in the frames' scale
    assert encode_for("tiff", as_float, "srgb", 65535.0)[0, 0, 0] == code
    exr = encode_for("exr", as_float, "srgb", 65535.0)
    back = linear_to_srgb(exr)[0, 0, 0] * 65535.0
    assert abs(back - code) <= 1.0
    linear = np.full((1, 1, 3), code / 65535.0, np.float32)
    np.testing.assert_allclose(encode_for("exr", linear, "linear", 1.0), linear)


def test_segment_pool_reuses_segments():
    from multiprocessing import shared_memory

    from focusd.daemon.worker import SegmentPool

    pool = SegmentPool(keep=1)
    stack = _stack(z=3, h=8, w=8, dtype=np.uint8)
    first = SharedStack(stack, pool=pool)
    name = first.descriptor["shm"]
    first.release()
    first.release()  # idempotent
    smaller = SharedStack(_stack(z=2, h=8, w=8, dtype=np.uint8), pool=pool)
    assert smaller.descriptor["shm"] == name and pool.created == 1  # reused, a partial fits
    view, shm = attach_stack(smaller.descriptor)
    assert view.frames.shape == (2, 8, 8, 3)
    del view
    shm.close()
    bigger = SharedStack(_stack(z=6, h=8, w=8, dtype=np.uint8), pool=pool)
    assert pool.created == 2
    smaller.release()
    bigger.release()  # only one is kept: this one is unlinked
    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=bigger.descriptor["shm"])
    pool.close()
    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=name)
