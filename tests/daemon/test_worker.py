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

from focusd.daemon.output_images import encode_for
from focusd.daemon.worker import (
    ProcessingSpec,
    ProcessingWorker,
    SharedStack,
    WorkerCrashed,
    WorkerTimeout,
    attach_stack,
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
    worker.start()  # a live child whatever the tests before did to the shared worker
    first_pid = worker.pid
    assert first_pid is not None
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


# -- the daemon sweeps straight into shared memory --------------------------------------------

@pytest.fixture
def service(tmp_path, monkeypatch):
    """A Service with its camera and plan but no threads: ``_sweep`` is driven directly, and
    every stack ``run_sweep`` returns (or leaves in SweepAborted) is kept for inspection."""
    from focusd.daemon import sweep as sweep_module
    from focusd.daemon.config import load_config
    from focusd.daemon.service import Service
    from focusd.drivers.errors import SweepAborted

    config = load_config(None, ['camera.options={scene="layers", size=[64, 48], timing={realtime=false}}',
                                "sweep.slices=5", "service.max_pending_stacks=1"],
                         output_dir=tmp_path / "out")
    svc = Service(config)
    svc._open_camera()
    svc._plan()
    svc.swept = []
    real = sweep_module.run_sweep

    def recording(*args, **kwargs):
        try:
            svc.swept.append(real(*args, **kwargs))
        except SweepAborted as exc:
            svc.swept.append(exc.stack)
            raise
        return svc.swept[-1]

    monkeypatch.setattr(sweep_module, "run_sweep", recording)
    yield svc
    svc._teardown()


def _segment_view(shared: SharedStack) -> np.ndarray:
    return np.ndarray((shared.shm.size,), dtype=np.uint8, buffer=shared.shm.buf)


def test_service_sweeps_into_the_shared_segment_without_a_copy(service):
    from focusd.daemon.service import Job

    kept = []
    service.on_stack = lambda job_id, stack: kept.append(stack)
    job = Job("j1", "test")
    service._sweep(job)
    assert job.status is None, job.errors
    (stack,) = service.swept
    segment = _segment_view(job.shared)
    assert np.shares_memory(stack.frames, segment)  # the FocalStack IS the segment
    assert not job.shared.copied and job.shared.descriptor["shape"] == [5, 48, 64, 3]
    # the worker's view shows the captured frames
    view, shm = attach_stack(job.shared.descriptor)
    np.testing.assert_array_equal(view.frames, stack.frames)
    assert [f.lens_position_dpt for f in view.info] == [f.lens_position_dpt for f in stack.info]
    del view
    shm.close()
    # the web editor's stack outlives the segment: it must be its own copy
    (editor_stack,) = kept
    assert not np.shares_memory(editor_stack.frames, segment)
    np.testing.assert_array_equal(editor_stack.frames, stack.frames)
    name = job.shared.descriptor["shm"]
    del segment, stack, editor_stack
    service.swept.clear()
    job.shared.release()

    # the next job reuses the segment (no new one, no copy)
    job2 = Job("j2", "test")
    service._sweep(job2)
    assert job2.shared.descriptor["shm"] == name and service._segments.created == 1
    assert np.shares_memory(service.swept[-1].frames, _segment_view(job2.shared))
    assert not job2.shared.copied
    service.swept.clear()
    job2.shared.release()


def test_cancelled_sweep_hands_over_its_partial_stack_in_place(service):
    from focusd.daemon.service import Job

    service.on_stack = lambda *_: pytest.fail("partial stacks are not editable")
    job = Job("j1", "test")
    real_ping = service._ping
    pings = []

    def ping():  # on_frame pings once per stored slice: cancel after the second
        pings.append(1)
        if len(pings) == 2:
            service._cancel.set()
        real_ping()

    service._ping = ping
    service._sweep(job)
    assert job.status == "partial", job.errors
    (stack,) = service.swept
    assert stack.partial and len(stack) == 2
    assert np.shares_memory(stack.frames, _segment_view(job.shared)) and not job.shared.copied
    assert job.shared.descriptor["shape"][0] == 2 and job.shared.descriptor["partial"]
    view, shm = attach_stack(job.shared.descriptor)
    np.testing.assert_array_equal(view.frames, stack.frames)
    del view
    shm.close()
    service.swept.clear()
    job.shared.release()


def test_no_shared_memory_fails_the_job_before_the_lens_moves(service, monkeypatch):
    from focusd.daemon.service import Job

    def full(nbytes):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(service._segments, "take", full)
    job = Job("j1", "test")
    service._sweep(job)
    assert job.status == "failed" and job.errors[-1]["stage"] == "share"
    assert "/dev/shm" in job.errors[-1]["message"]
    assert service.swept == [] and service.camera.requests == []
    assert job.shared is None and job.state == "processing"


def test_shared_stack_publish_copies_a_stack_captured_elsewhere():
    stack = _stack(z=3, h=8, w=8, dtype=np.uint8)
    shared = SharedStack.empty((3, 8, 8, 3), np.uint8)
    try:
        assert shared.holds(shared.frames[:2]) and not shared.holds(stack.frames)
        shared.publish(stack)
        assert shared.copied and shared.frames is None
        view, shm = attach_stack(shared.descriptor)
        np.testing.assert_array_equal(view.frames, stack.frames)
        del view
        shm.close()
    finally:
        shared.release()
    too_big = SharedStack.empty((1, 8, 8, 3), np.uint8)
    try:
        with pytest.raises(ValueError, match="does not fit"):
            too_big.publish(stack)
    finally:
        too_big.release()


def test_a_full_dev_shm_is_an_oserror_at_allocation_not_a_sigbus_later(monkeypatch):
    """tmpfs grows segments lazily: without reserving the pages a full /dev/shm kills the
    process (SIGBUS) at the first store; reserved up front it is an OSError the job reports."""
    from multiprocessing import shared_memory

    from focusd.daemon.worker import SegmentPool

    created = []
    real = shared_memory.SharedMemory

    def recording(*args, **kwargs):
        created.append(real(*args, **kwargs))
        return created[-1]

    def no_space(fd, offset, length):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(shared_memory, "SharedMemory", recording)
    monkeypatch.setattr(os, "posix_fallocate", no_space)
    pool = SegmentPool()
    with pytest.raises(OSError, match="No space"):
        SharedStack.empty((2, 8, 8, 3), np.uint8, pool=pool)
    (segment,) = created
    monkeypatch.undo()
    with pytest.raises(FileNotFoundError):  # not left behind in /dev/shm
        shared_memory.SharedMemory(name=segment.name)
