"""``focusd batch``: many stacks on Dask distributed, one folder each, a results table, resumable.

The in-process runs use one small LocalCluster of two worker processes (``--scheduler``); the
subprocess ones (Ctrl-C, the dashboard line) start the command's own local cluster.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _machine import missing

from focusd.daemon import cli
from focusd.daemon.commands.batch import COLUMNS, output_name, size_local_cluster
from focusd.pipeline.io import read_image_header, write_image

REPO = Path(__file__).resolve().parents[2]


def _need_dask() -> None:
    try:
        import distributed  # noqa: F401
    except ImportError:
        missing("focusd batch needs dask[distributed] (pip install -e '.[test]')")


@pytest.fixture(scope="module")
def scheduler():
    """A LocalCluster of two single-thread worker processes for the in-process runs."""
    _need_dask()
    import logging

    from distributed import LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                           scheduler_port=0, dashboard_address=None, silence_logs=logging.ERROR)
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


def _simulated(folder: Path, *, slices: int = 5, width: int = 64, height: int = 48,
               seed: int = 1) -> Path:
    from focusd.drivers.sim import render, scene
    from focusd.pipeline.stack import write_stack

    optics = dataclasses.replace(scene.SimOptics.preset("dslr", width=width, height=height),
                                 f_number=1.4)
    sim = render.simulate_stack(scene.make_scene("layers"), optics,
                                list(np.linspace(0.2, 2.0, slices)), seed=seed, samples=8)
    write_stack(sim.to_focal_stack(), folder)
    return folder


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A recorded stack, a larger one (for the Ctrl-C test) and a plain folder of images."""
    root = tmp_path_factory.mktemp("batch-sources")
    small = _simulated(root / "small" / "stack")
    # (each of the Ctrl-C test's six takes about 0.7 s: the interrupt lands while several
    # are left, also on a machine so busy that the test notices the first row late)
    large = _simulated(root / "large" / "stack", slices=16, width=480, height=360, seed=2)
    plain = root / "plain"
    plain.mkdir()
    from focusd.pipeline.stack import read_stack

    for i, frame in enumerate(read_stack(small).frames):
        write_image(plain / f"slice_{i:02d}.png", frame)
    return {"small": small, "large": large, "plain": plain}


def _copy(stack: Path, dest: Path) -> Path:
    shutil.copytree(stack, dest)
    return dest


def _rows(out: Path) -> list[dict[str, str]]:
    with open(out / "results.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _by_stack(rows) -> dict[str, dict[str, str]]:
    return {r["stack"]: r for r in rows}


def _folders(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.is_dir())


def _batch(capsys, *argv) -> tuple[int, str]:
    code = cli.main(["batch", *map(str, argv)])
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def test_outputs_and_results_table(scheduler, source, tmp_path, capsys):
    """One folder per stack (two stacks called ``stack`` get two folders), every file the
    daemon writes, job.json as marker; results.csv and results.parquet with one row each."""
    a = _copy(source["small"], tmp_path / "in" / "rail-a" / "stack")
    b = _copy(source["small"], tmp_path / "in" / "rail-b" / "stack")
    plain = _copy(source["plain"], tmp_path / "in" / "plain-001")
    out = tmp_path / "out"
    code, text = _batch(capsys, a, b, plain, "-o", out, "--scheduler", scheduler)
    assert code == 0, text
    names = [output_name(p) for p in (a, b, plain)]
    assert names[0].startswith("rail-a-stack-") and names[1].startswith("rail-b-stack-")
    assert _folders(out) == sorted(names)  # nothing hidden, nothing else
    for name in names:
        doc = json.loads((out / name / "job.json").read_text())
        assert doc["status"] == "ok" and doc["trigger"] == "batch" and doc["job"] == name
        assert {"allfocus.jpg", "allfocus.tif", "depth.exr", "depth.png"} <= set(doc["files"])
        assert all((out / name / f).is_file() for f in doc["files"])
    rows = _rows(out)
    assert list(rows[0]) == list(COLUMNS)
    assert [r["stack"] for r in rows] == [str(a), str(b), str(plain)]
    for row, name in zip(rows, names, strict=True):
        assert row["status"] == "ok" and row["error"] == "" and row["output"] == name
        assert (row["mode"], row["preset"], row["halo"]) == ("allfocus", "balanced", "on")
        assert (row["slices"], row["width"], row["height"]) == ("5", "64", "48")
        assert float(row["total_s"]) >= float(row["read_s"]) > 0
        assert float(row["prepare_s"]) > 0 and float(row["allfocus_s"]) > 0
        assert 50 < float(row["peak_rss_mb"]) < 4000  # a worker process's resident memory
        assert row["worker"].startswith("tcp://127.0.0.1:") and row["finished"].endswith("Z")
    try:
        import pyarrow.parquet as pq
    except ImportError:
        missing("the Parquet table needs pyarrow (pip install -e '.[test]')")
    table = pq.read_table(out / "results.parquet").to_pylist()
    assert [r["output"] for r in table] == names
    assert isinstance(table[0]["peak_rss_mb"], float) and table[0]["slices"] == 5
    assert "3 ok, 0 failed, 0 skipped" in text


def test_rerun_skips_complete_recomputes_partial_and_changed(scheduler, source, tmp_path,
                                                             capsys):
    stacks = [_copy(source["small"], tmp_path / f"s{i}" / "stack") for i in range(3)]
    out = tmp_path / "out"
    assert _batch(capsys, *stacks, "-o", out, "--scheduler", scheduler)[0] == 0
    first = _by_stack(_rows(out))
    names = [output_name(p) for p in stacks]
    # stack 1: its folder lost its marker; stack 2: an interrupted run's temporary folder
    (out / names[1] / "job.json").unlink()
    shutil.rmtree(out / names[2])
    leftover = out / f".{names[2]}.k2j4.tmp"
    leftover.mkdir()
    (leftover / "allfocus.jpg").write_bytes(b"half")
    code, text = _batch(capsys, *stacks, "-o", out, "--scheduler", scheduler)
    assert code == 0, text
    rows = _by_stack(_rows(out))
    assert [rows[str(p)]["status"] for p in stacks] == ["skipped", "ok", "ok"]
    # the skipped stack keeps its earlier row (timings, peak memory, worker)
    kept = {k: v for k, v in rows[str(stacks[0])].items() if k != "status"}
    assert kept == {k: v for k, v in first[str(stacks[0])].items() if k != "status"}
    assert not leftover.exists() and _folders(out) == sorted(names)
    assert "1 temporary folder" in text and "1 incomplete" in text
    assert all(json.loads((out / n / "job.json").read_text())["status"] == "ok" for n in names)
    # other settings: everything again, and the folders say so
    code, text = _batch(capsys, *stacks, "-o", out, "--scheduler", scheduler, "--preset",
                        "preview")
    assert code == 0, text
    rows = _rows(out)
    assert [r["status"] for r in rows] == ["ok"] * 3 and {r["preset"] for r in rows} == {"preview"}
    assert "3 settings changed" in text
    for name in names:
        assert json.loads((out / name / "job.json").read_text())["processing"]["preset"] == \
            "preview"
    # the same settings once more: nothing to do, no cluster needed
    code, text = _batch(capsys, *stacks, "-o", out, "--scheduler", "tcp://127.0.0.1:9",
                        "--preset", "preview")
    assert code == 0, text
    assert [r["status"] for r in _rows(out)] == ["skipped"] * 3


def test_a_changed_stack_is_recomputed(scheduler, source, tmp_path, capsys):
    stack = _copy(source["small"], tmp_path / "s" / "stack")
    out = tmp_path / "out"
    assert _batch(capsys, stack, "-o", out, "--scheduler", scheduler)[0] == 0
    frame = sorted(stack.glob("frame_*.png"))[0]
    os.utime(frame, ns=(frame.stat().st_atime_ns, frame.stat().st_mtime_ns + 10**9))
    code, text = _batch(capsys, stack, "-o", out, "--scheduler", scheduler)
    assert code == 0 and "1 stack changed" in text
    assert _rows(out)[0]["status"] == "ok"


def test_corrupt_or_missing_stack_fails_alone(scheduler, source, tmp_path, capsys):
    good = _copy(source["small"], tmp_path / "good" / "stack")
    corrupt = _copy(source["small"], tmp_path / "corrupt" / "stack")
    sorted(corrupt.glob("frame_*.png"))[2].write_bytes(b"not a png at all")
    broken_json = _copy(source["small"], tmp_path / "broken" / "stack")
    (broken_json / "stack.json").write_text("{ nope")
    gone = tmp_path / "gone" / "stack"
    out = tmp_path / "out"
    code, text = _batch(capsys, corrupt, good, gone, broken_json, str(tmp_path / "none-*"),
                        "-o", out, "--scheduler", scheduler)
    assert code == 1, text
    rows = _by_stack(_rows(out))
    assert rows[str(good)]["status"] == "ok"
    for path, words in ((corrupt, "frame 2 (frame_002.png) is unreadable"),
                        (gone, "no such stack"), (broken_json, "not valid JSON"),
                        (str(tmp_path / "none-*"), "matches nothing")):
        row = rows[str(path)]
        assert row["status"] == "failed" and words in row["error"], row
        assert "\n" not in row["error"] and "Traceback" not in row["error"]
    assert _folders(out) == [output_name(good)]  # a failed stack leaves no folder
    assert "1 ok, 4 failed" in text
    # a rerun retries the failed ones and skips the good one
    (corrupt / "frame_002.png").unlink()
    shutil.copy(source["small"] / "frame_002.png", corrupt / "frame_002.png")
    code, text = _batch(capsys, corrupt, good, "-o", out, "--scheduler", scheduler)
    assert code == 0, text
    rows = _by_stack(_rows(out))
    assert (rows[str(corrupt)]["status"], rows[str(good)]["status"]) == ("ok", "skipped")


def test_manifest_settings_per_row(scheduler, source, tmp_path, capsys):
    """Per-row mode, preset, focus and aperture reach the outputs' metadata; relative paths
    are the manifest's; a name column names the folder; empty cells take the flags."""
    data = tmp_path / "data"
    for name in ("a", "b", "c"):
        _copy(source["small"], data / name / "stack")
    _copy(source["plain"], data / "plain")
    manifest = data / "manifest.csv"
    manifest.write_text(
        "stack,mode,preset,focus_dpt,focus_m,focus_slice,f_number,k,name\n"
        "a/stack,reduced,preview,1.0,,,2.8,,\n"
        "b/stack,,best,,,,,,b-best\n"
        "c/stack,reduced,,,2,,,1,\n"
        "plain,reduced,,,,1.5,,0.5,\n")
    out = tmp_path / "out"
    code, text = _batch(capsys, "--manifest", manifest, "-o", out, "--scheduler", scheduler,
                        "--halo", "off")
    assert code == 0, text
    rows = _by_stack(_rows(out))
    a, b, c, plain = (rows[str(data / p)] for p in ("a/stack", "b/stack", "c/stack", "plain"))
    assert (a["mode"], a["preset"], float(a["focus_dpt"]), float(a["f_number"])) == \
        ("reduced", "preview", 1.0, 2.8)
    assert (b["mode"], b["preset"], b["output"]) == ("allfocus", "best", "b-best")
    assert (c["preset"], float(c["focus_dpt"]), float(c["k"])) == ("balanced", 0.5, 1.0)
    assert (float(plain["focus_slice"]), float(plain["k"])) == (1.5, 0.5)
    assert {r["halo"] for r in rows.values()} == {"off"}
    meta = read_image_header(out / a["output"] / "reduced-dof.jpg")[4]
    assert meta["kind"] == "reduced" and meta["settings"]["preset"] == "preview"
    assert meta["settings"]["focus_dpt"] == 1.0 and meta["settings"]["f_number_virtual"] == 2.8
    assert meta["settings"]["halo"] is False
    assert read_image_header(out / "b-best" / "allfocus.jpg")[4]["settings"]["preset"] == "best"
    assert not (out / "b-best" / "reduced-dof.jpg").exists()
    assert read_image_header(out / c["output"] / "reduced-dof.jpg")[4]["settings"]["k"] == 1.0
    assert read_image_header(out / plain["output"] / "reduced-dof.jpg")[4]["settings"][
        "focus_index"] == 1.5
    # the same stacks from a JSON manifest with the same settings: all complete already
    doc = {"stacks": [{"stack": "a/stack", "mode": "reduced", "preset": "preview",
                       "focus_dpt": 1.0, "f_number": 2.8, "halo": False}]}
    (data / "manifest.json").write_text(json.dumps(doc))
    code, text = _batch(capsys, "--manifest", data / "manifest.json", "-o", out,
                        "--scheduler", scheduler)
    assert code == 0, text
    assert _by_stack(_rows(out))[str(data / "a/stack")]["status"] == "skipped"


@pytest.mark.parametrize(("text", "words"), [
    ("stack,mode,f_number\nx,reduced,abc\n", "m.csv line 2, column f_number: 'abc' is not a number"),
    ("stack,mode,fnumber\nx,reduced,2\n", "m.csv line 2, column 'fnumber': unknown column; did "
     "you mean 'f_number'?"),
    ("stack,mode\nx,allfocus\ny,reduced\n", "m.csv line 3: mode reduced needs a focus"),
    ("stack,preset\nx,fast\n", "m.csv line 2, column preset: 'fast' is not one of preview"),
    ("stack,mode,focus_dpt,k\nx,reduced,1,200\n", "m.csv line 2, column k: k (flip factor) "
     "must be in"),
    ("stack,mode,focus_dpt,focus_m,k\nx,reduced,1,2,1\n", "m.csv line 2: column focus_dpt and "
     "column focus_m are alternatives"),
    ("stack,mode,k\nx,allfocus,1\n", "m.csv line 2: column k applies to mode reduced only"),
    ("stack,halo\nx,maybe\n", "m.csv line 2, column halo: 'maybe' is not on or off"),
    ("stack,mode\n,allfocus\n", "m.csv line 2, column stack: empty"),
    ("stack,name\nx,a\ny,a\n", "m.csv line 3: the same output folder as "),
    ("stack,name\nx,../up\n", "m.csv line 2, column name: '../up' is not a usable folder name"),
    ("stack\n", "m.csv: lists no stacks"),
])
def test_bad_manifest_names_row_and_column(tmp_path, capsys, text, words):
    (tmp_path / "x").mkdir()
    (tmp_path / "y").mkdir()
    (tmp_path / "m.csv").write_text(text)
    code, output = _batch(capsys, "--manifest", tmp_path / "m.csv", "-o", tmp_path / "out")
    assert code == 2 and words in output, output
    assert not (tmp_path / "out").exists()  # checked before anything is written


def test_bad_json_manifest(tmp_path, capsys):
    (tmp_path / "m.json").write_text(json.dumps({"stacks": [{"stack": "x"}, {"stack": "y",
                                                                          "f_number": "wide"}]}))
    code, output = _batch(capsys, "--manifest", tmp_path / "m.json", "-o", tmp_path / "out")
    assert code == 2 and "m.json: stacks[1], column f_number: 'wide' is not a number" in output
    (tmp_path / "m.json").write_text("[[[")
    code, output = _batch(capsys, "--manifest", tmp_path / "m.json", "-o", tmp_path / "out")
    assert code == 2 and "not valid JSON" in output


@pytest.mark.parametrize(("argv", "words"), [
    (["--workers", "0"], "--workers must be at least 1"),
    (["--scheduler", "tcp://127.0.0.1:9", "--workers", "2"], "--workers applies to the local"),
    (["--scheduler", "tcp://127.0.0.1:9", "--dashboard", ":0"], "--dashboard applies to the local"),
    (["--memory-limit", "lots"], "--memory-limit 'lots': expected a size"),
    (["--f-number", "2"], "apply to --mode reduced only"),
    (["--mode", "reduced", "--focus-dpt", "1"], "mode reduced needs --f-number"),
])
def test_usage_errors(tmp_path, capsys, argv, words):
    code, output = _batch(capsys, tmp_path, "-o", tmp_path / "out", *argv)
    assert code == 2 and words in output, output


def test_no_stacks_is_a_usage_error(tmp_path, capsys):
    code, output = _batch(capsys, "-o", tmp_path / "out")
    assert code == 2 and "no stacks given" in output


def test_folders_are_searched_and_globs_expanded(scheduler, source, tmp_path, capsys):
    """A folder of stacks is searched (recorded stacks; a simulate-like truth/ beside one is
    not taken), a quoted glob is expanded by focusd, a stack named twice runs once."""
    rail = tmp_path / "rail"
    for name in ("run-01", "run-02"):
        _copy(source["small"], rail / name / "stack")
        _copy(source["plain"], rail / name / "truth")
    _copy(source["small"], tmp_path / "more" / "run-03" / "stack")
    out = tmp_path / "out"
    code, text = _batch(capsys, rail, str(tmp_path / "more" / "*" / "stack"),
                        rail / "run-01" / "stack" / "stack.json", "-o", out,
                        "--scheduler", scheduler)
    assert code == 0, text
    assert [r["stack"] for r in _rows(out)] == [
        str(rail / "run-01" / "stack"), str(rail / "run-02" / "stack"),
        str(tmp_path / "more" / "run-03" / "stack")]


def test_output_names_are_stable_and_distinct(tmp_path, monkeypatch):
    (tmp_path / "a" / "stack").mkdir(parents=True)
    (tmp_path / "b" / "stack").mkdir(parents=True)
    first = output_name(tmp_path / "a" / "stack")
    monkeypatch.chdir(tmp_path)
    assert output_name(Path("a/stack")) == first == output_name(tmp_path / "a" / ".." / "a" / "stack")
    assert first.startswith("a-stack-") and output_name(tmp_path / "b" / "stack") != first


def test_local_cluster_sizing():
    gib = 2**30
    # small stacks: a worker per core, the 1 GiB floor
    assert size_local_cluster(10 * 2**20, 100, 8, 64 * gib)[:2] == (8, gib)
    # no more workers than stacks
    assert size_local_cluster(0, 3, 8, 64 * gib)[0] == 3
    # 1.5 x (stack + the worker's own memory); fewer workers when they do not all fit
    count, limit, notes = size_local_cluster(4 * gib, 100, 8, 20 * gib)
    assert limit == int(1.5 * (4 * gib + 320 * 2**20)) and count == 20 * gib // limit == 3
    assert "3 of 8 workers fit" in notes[0]
    # not even one fits: one worker all the same (the stack then fails with the pipeline's
    # memory error)
    count, limit, notes = size_local_cluster(40 * gib, 100, 8, 20 * gib)
    assert count == 1 and "one worker" in notes[0]
    # the flags override
    assert size_local_cluster(4 * gib, 100, 8, 20 * gib, workers=6, memory_limit=2 * gib)[:2] \
        == (6, 2 * gib)


def test_dask_is_imported_by_the_batch_command_only():
    code = ("import sys; from focusd.daemon import cli; cli.build_parser(); "
            "import focusd.daemon.commands.batch; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def _wait_for_row(path: Path, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"batch ended early: {proc.communicate()}")
        try:
            with open(path, newline="") as fh:
                if any(r["status"] == "ok" for r in csv.DictReader(fh)):
                    return
        except FileNotFoundError:
            pass
        time.sleep(0.05)
    raise AssertionError("no stack finished in time")


@pytest.mark.slow
def test_ctrl_c_leaves_only_complete_outputs(scheduler, source, tmp_path, capsys):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) once the first stack is in
    the table: exit 130, no temporary folder, every folder complete and in the table, the
    dashboard link was printed; a rerun finishes the rest."""
    stacks = [_copy(source["small"], tmp_path / "in" / "s00" / "stack")]
    stacks += [_copy(source["large"], tmp_path / "in" / f"s{i:02d}" / "stack") for i in range(1, 7)]
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # The command starts with Ctrl-C at Python's default, as from a terminal: a process inherits
    # an ignored SIGINT (pytest run as a background job of a non-interactive shell, as `cmd &`
    # in a script), and Python then keeps ignoring it, so the batch finished with 0.
    command = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
               "from focusd.daemon.cli import main; sys.exit(main())")
    proc = subprocess.Popen(
        [sys.executable, "-c", command, "batch", *map(str, stacks), "-o", str(out),
         "--workers", "1", "--dashboard", "127.0.0.1:0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        start_new_session=True, cwd=tmp_path)
    try:
        _wait_for_row(out / "results.csv", proc)
        os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, (stdout, stderr)
    assert "focusd batch: dashboard http://127.0.0.1:" in stdout + stderr
    assert "focusd batch: interrupted:" in stderr and "not done" in stderr
    assert "Traceback" not in stderr
    leftovers = [p.name for p in out.iterdir() if p.name.startswith(".") and p.name !=
                 ".focusd.lock"]
    assert leftovers == []
    rows = _by_stack(_rows(out))
    assert 1 <= len(rows) < len(stacks)
    for name in _folders(out):
        assert json.loads((out / name / "job.json").read_text())["status"] == "ok"
    assert sorted(r["output"] for r in rows.values() if r["status"] == "ok") == _folders(out)
    done = set(rows)
    code, text = _batch(capsys, *stacks, "-o", out, "--scheduler", scheduler)
    assert code == 0, text
    rows = _by_stack(_rows(out))
    assert {s: r["status"] for s, r in rows.items()} == {
        str(p): "skipped" if str(p) in done else "ok" for p in stacks}


def test_a_local_worker_is_quiet_once_it_is_closing():
    """A local worker's log records pass while it runs and are dropped once it closes (its
    heartbeat failing then is the stop the command asked for, not an error to print)."""
    _need_dask()
    import logging

    from distributed.core import Status

    from focusd.daemon.commands.batch import _quiet_once_closing

    worker = type("Worker", (), {"status": Status.running})()
    quiet = _quiet_once_closing(worker)
    record = logging.LogRecord("distributed.worker", logging.ERROR, __file__, 1,
                               "Failed to communicate with scheduler during heartbeat.", (),
                               None)
    handler = logging.Handler()
    handler.addFilter(quiet)
    assert handler.filter(record)
    for status in (Status.closing, Status.closing_gracefully, Status.closed):
        worker.status = status
        assert not handler.filter(record)


def test_results_table_keeps_other_and_unfinished_rows(tmp_path):
    """The table covers every stack batched into OUTDIR: rows of stacks this run does not
    name stay, and so does the earlier row of a stack this run has not finished yet."""
    from focusd.daemon.commands.batch import ResultsTable

    def row(stack, status):
        return {c: None for c in COLUMNS} | {"stack": stack, "output": f"{stack}-0", "status": status}

    first = ResultsTable(tmp_path, ["a-0", "b-0"])
    first.set("a-0", row("a", "ok"))
    first.set("b-0", row("b", "failed"))
    first.write(force=True)
    second = ResultsTable(tmp_path, ["b-0", "c-0"])
    second.set("c-0", row("c", "ok"))
    second.write(force=True)
    assert [(r["stack"], r["status"]) for r in _rows(tmp_path)] == [
        ("a", "ok"), ("b", "failed"), ("c", "ok")]
    assert second.counts() == {"ok": 1, "failed": 0, "skipped": 0}
    assert not list(tmp_path.glob(".results*"))  # written through temporary files, renamed


def _worker_processes(pid: int) -> list:
    """The Dask worker processes of the batch command ``pid`` (its spawned children, less
    multiprocessing's resource tracker)."""
    import psutil

    found = []
    for child in psutil.Process(pid).children(recursive=True):
        try:
            line = " ".join(child.cmdline())
        except (psutil.NoSuchProcess, psutil.ZombieProcess):
            continue
        if "spawn_main" in line and "resource_tracker" not in line:
            found.append(child)
    return found


@pytest.mark.slow
def test_a_worker_killed_mid_stack_costs_the_batch_nothing(source, tmp_path):
    """SIGKILL to the only worker while it processes a stack: the nanny starts a new worker,
    the scheduler gives it the stack again, and the batch ends with every stack complete,
    no half-written folder, and the table naming both workers."""
    _need_dask()
    stacks = [_copy(source["large"], tmp_path / "in" / f"s{i:02d}" / "stack") for i in range(4)]
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "focusd.daemon.cli", "batch", *map(str, stacks), "-o", str(out),
         "--workers", "1", "--dashboard", "none"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True, cwd=tmp_path)
    try:
        _wait_for_row(out / "results.csv", proc)
        # the next stack is under way now (each takes about 0.7 s)
        workers = _worker_processes(proc.pid)
        assert len(workers) == 1, workers
        workers[0].kill()
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, (stdout, stderr)
    assert "Traceback" not in stderr
    rows = _by_stack(_rows(out))
    assert {s: r["status"] for s, r in rows.items()} == {str(p): "ok" for p in stacks}
    assert len({r["worker"] for r in rows.values()}) == 2  # the killed one and its successor
    assert [p.name for p in out.iterdir() if p.name.startswith(".")
            and p.name != ".focusd.lock"] == []
    for name in _folders(out):
        assert json.loads((out / name / "job.json").read_text())["status"] == "ok"


@pytest.mark.slow
def test_shared_real_stacks_come_out_as_replay_makes_them(scheduler, tmp_path, capsys):
    """Three of the shared real stacks (plain folders of JPEG/PNG slices from other projects)
    on the cluster: every one ok, and each all-in-focus image the same pixels as
    ``focusd replay`` makes of it (one processing path)."""
    from focusd.pipeline.io import read_image

    shared = REPO / ".." / "shared" / "data" / "stacks"
    names = ["pcb-aimonen-7", "room-ricci-6", "keyboard-openfocus-32"]
    stacks = [shared / n for n in names]
    if not all(p.is_dir() for p in stacks):
        pytest.skip(f"shared stacks not found under {shared}")
    out = tmp_path / "batch"
    code, text = _batch(capsys, *stacks, "-o", out, "--scheduler", scheduler)
    assert code == 0, text
    rows = _by_stack(_rows(out))
    assert {s: r["status"] for s, r in rows.items()} == {str(p): "ok" for p in stacks}
    replayed = tmp_path / "replay"
    assert cli.main(["replay", *map(str, stacks), "-o", str(replayed), "-q"]) == 0
    capsys.readouterr()
    by_source = {}
    for job in replayed.iterdir():
        if job.is_dir() and (job / "job.json").is_file():
            by_source[Path(json.loads((job / "job.json").read_text())["source"]).name] = job
    for stack in stacks:
        mine, _ = read_image(out / rows[str(stack)]["output"] / "allfocus.tif")
        theirs, _ = read_image(by_source[stack.name] / "allfocus.tif")
        np.testing.assert_array_equal(mine, theirs)


def test_the_memory_estimate_counts_the_selection_luminance_in_its_regime(source, tmp_path):
    """A stack whose optics put it in the per-pixel selection's regime keeps each warped
    slice's bilinear luminance (2 bytes per pixel and slice): its estimate says so."""
    from focusd.daemon.commands.batch import estimate_bytes
    from focusd.pipeline.prepare import selection_regime

    settings = {"mode": "allfocus", "preset": "balanced", "read": {"glob": None}}
    small = _copy(source["small"], tmp_path / "small" / "stack")  # 64 px over a DSLR sensor
    fine = _copy(source["small"], tmp_path / "fine" / "stack")
    doc = json.loads((fine / "stack.json").read_text())
    doc["camera"]["pixel_pitch_mm"] = 0.0005  # the same optics on fine pixels: many px/step
    (fine / "stack.json").write_text(json.dumps(doc))
    cam = doc["camera"]
    positions = [f["lens_position_dpt"] for f in doc["frames"]]
    f, n = cam["focal_length_mm"], cam["f_number"]
    coarse = json.loads((small / "stack.json").read_text())["camera"]["pixel_pitch_mm"]
    assert selection_regime(positions, f, n, coarse)
    assert not selection_regime(positions, f, n, 0.0005)
    z, h, w = len(positions), cam["height"], cam["width"]
    assert estimate_bytes(small, settings) - estimate_bytes(fine, settings) == z * h * w * 2
