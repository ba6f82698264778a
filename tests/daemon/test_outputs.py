"""Job folders appear complete or not at all; retention removes the oldest, never a protected one."""

from __future__ import annotations

import errno
import json
import os

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from focusd.daemon import outputs
from focusd.daemon.outputs import JOB_ID_RE, JobStore, OutputError


def _job(store: JobStore, payload: bytes = b"x" * 1000, status: str = "ok") -> str:
    job_id = store.next_job_id()
    building = store.begin(job_id)
    assert building.name.startswith(".") and not (store.root / job_id).exists()
    (building / "image.bin").write_bytes(payload)
    store.commit(building, job_id, {"status": status})
    return job_id


def test_ids_are_time_and_sequence_and_continue(tmp_path):
    clock = iter([1_781_000_000.0 + i for i in range(10)]).__next__
    store = JobStore(tmp_path, clock=clock)
    first = _job(store)
    assert JOB_ID_RE.match(first) and first.endswith("-0001")
    second = _job(store)
    assert second.endswith("-0002")
    again = JobStore(tmp_path, clock=clock)  # a restarted daemon continues the sequence
    assert again.next_job_id().endswith("-0003")
    listed = again.list_jobs()
    assert [j["job"] for j in listed] == [first, second]
    assert json.loads((tmp_path / first / "job.json").read_text()) == {"job": first, "status": "ok"}
    assert again.read_job(second)["status"] == "ok"
    with pytest.raises(OutputError, match="no such job"):
        again.read_job("20990101-000000-9999")
    with pytest.raises(OutputError, match="not a job id"):
        again.read_job("../etc")


def test_failed_commit_leaves_nothing_and_earlier_jobs_intact(tmp_path, monkeypatch):
    store = JobStore(tmp_path)
    earlier = _job(store)
    job_id = store.next_job_id()
    building = store.begin(job_id)
    (building / "allfocus.jpg").write_bytes(b"complete")

    def full_disk(path, data, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(outputs, "write_bytes_atomic", full_disk)
    with pytest.raises(OutputError, match="No space left on device.*check free space"):
        store.commit(building, job_id, {"status": "ok"})
    assert not building.exists() and not (tmp_path / job_id).exists()
    assert sorted(os.listdir(tmp_path)) == [earlier]
    assert (tmp_path / earlier / "image.bin").read_bytes() == b"x" * 1000


def test_clean_stale_removes_only_hidden_leftovers(tmp_path):
    store = JobStore(tmp_path)
    kept = _job(store)
    store.begin(store.next_job_id())  # a crash mid-build
    (tmp_path / ".deleting-20200101-000000-0001").mkdir()
    (tmp_path / "notes").mkdir()
    removed = JobStore(tmp_path).clean_stale()
    assert len(removed) == 2
    assert sorted(os.listdir(tmp_path)) == sorted([kept, "notes"])


def test_retention_by_count_and_bytes(tmp_path):
    store = JobStore(tmp_path)
    ids = [_job(store, payload=b"y" * 10_000) for _ in range(6)]
    building = store.begin(store.next_job_id())  # being written: never counted or removed
    (building / "big").write_bytes(b"z" * 100_000)
    assert store.enforce_retention(max_jobs=4) == ids[:2]
    assert [j["job"] for j in store.list_jobs()] == ids[2:]
    # ~10 kB each plus job.json: a 25 kB budget keeps two (the protected one and the newest)
    removed = store.enforce_retention(max_bytes=25_000, protect={ids[2]})
    assert removed == [ids[3], ids[4]]
    assert [j["job"] for j in store.list_jobs()] == [ids[2], ids[5]]
    assert building.exists()
    assert store.enforce_retention(max_jobs=0, max_bytes=0) == []


@settings(max_examples=25, deadline=None)
@given(sizes=st.lists(st.integers(0, 5000), min_size=0, max_size=8),
       max_jobs=st.integers(0, 9), max_bytes=st.sampled_from([0, 3000, 8000, 20000]),
       protect_index=st.integers(-1, 7))
def test_retention_invariants(tmp_path_factory, sizes, max_jobs, max_bytes, protect_index):
    store = JobStore(tmp_path_factory.mktemp("r"))
    ids = [_job(store, payload=b"p" * n) for n in sizes]
    protect = {ids[protect_index]} if ids and protect_index >= 0 and protect_index < len(ids) \
        else set()
    size = {i: store.job_bytes(i) for i in ids}
    removed = store.enforce_retention(max_jobs=max_jobs, max_bytes=max_bytes, protect=protect)
    kept = [j["job"] for j in store.list_jobs()]
    assert not (protect & set(removed))
    # minimal: keeping the last job removed would break a limit
    if removed:
        with_it = kept + [removed[-1]]
        assert (max_jobs and len(with_it) > max_jobs) or (
            max_bytes and sum(size[k] for k in with_it) > max_bytes), "removed more than needed"
    assert sorted(kept + removed) == sorted(ids)
    # what goes is always the oldest of the unprotected
    unprotected = [i for i in ids if i not in protect]
    assert removed == unprotected[: len(removed)]
    over_count = max_jobs and len(kept) > max_jobs
    over_bytes = max_bytes and sum(store.job_bytes(k) for k in kept) > max_bytes
    if over_count or over_bytes:
        assert set(kept) <= protect, "limits may only be exceeded by protected jobs"
