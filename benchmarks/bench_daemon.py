"""Daemon benchmark: capture-to-result latency of 32-slice simulated sweeps, idle CPU and memory.

Starts ``focusd run`` with the simulated camera (frame clock at the Camera Module 3 mode's rate,
lens slew 1.5 dpt/frame, 4 lens samples per rendered frame), triggers sweeps and reads each job's
``job.json``. Prints one table row per size. The renderer is far slower than a camera, so the
sweep's wall time (``sweep_wall_s``) is the renderer's; what a camera would take is the span of
the frames' timestamps on the simulated frame clock (``sweep_frame_clock_s``).
``capture_to_result_s`` = the sweep on the camera's frame clock (frame timestamps) + the measured
hand-over to the worker, processing and job-folder writing. ``capture_to_result_wall_s`` is the
daemon's own wall-clock figure (sweep start -> job folder); it is what a camera would give when
the simulator kept up with its frame clock (``paced``: sweep_wall_s within 15% of
frames_read / fps). The simulator's pacing restarts after idle gaps, and with ``--no-noise
--warmup 2`` it serves every frame from its cache (960x640; larger frames and the default
noisy renderer are slower than the frame clock: ``paced`` False). RSS "after" includes the
simulator's render cache (a benchmark artefact, not the daemon's); ``daemon_peak_rss_mb`` is
the daemon's high-water mark (VmHWM), render cache included.

    .venv/bin/python benchmarks/bench_daemon.py [--sizes 960x640,2304x1296] [--runs 1]
    .venv/bin/python benchmarks/bench_daemon.py --sizes 960x640 --no-noise --warmup 2  # paced
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# Camera Module 3 (IMX708) mode frame rates.
FPS = {(960, 640): 56.0, (2304, 1296): 56.0, (4608, 2592): 14.0, (1536, 864): 120.0}


def proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_rss_mb(pid: int, field: str = "VmRSS") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def children(pid: int) -> list[int]:
    try:
        return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def ask(sock: Path, req: dict) -> dict:
    from focusd.daemon.control import request

    return request(sock, req, timeout_s=None)


def idle_figures(pid: int, seconds: float) -> tuple[float, float, float]:
    pids = [pid, *children(pid)]
    before = sum(proc_cpu_s(p) for p in pids)
    time.sleep(seconds)
    cpu = (sum(proc_cpu_s(p) for p in pids) - before) / seconds * 100
    return cpu, proc_rss_mb(pid), sum(proc_rss_mb(p) for p in pids[1:])


def bench(width: int, height: int, runs: int, slices: int, tmp: Path, warmup: int = 0,
          noise: bool = True) -> dict:
    fps = FPS.get((width, height), 30.0)
    out, sock = tmp / f"out-{width}", tmp / f"c-{width}.sock"
    args = [sys.executable, "-m", "focusd.daemon.cli", "run", "--output", str(out), "--socket",
            str(sock), "--set",
            f'camera.options={{scene="layers", size=[{width}, {height}], '
            f'timing={{realtime=true, frame_rate_fps={fps}}}, '
            f'sensor={{samples=4, noise={str(noise).lower()}}}}}',
            "--set", f"sweep.slices={slices}", "--set", "camera.frame_timeout_s=120",
            "--set", "service.log_level=\"warning\""]
    env = dict(os.environ)
    env.pop("NOTIFY_SOCKET", None)
    proc = subprocess.Popen(args, env=env, stderr=open(tmp / f"log-{width}", "wb"))  # noqa: SIM115
    try:
        for _ in range(600):
            if sock.exists():
                break
            time.sleep(0.1)
        time.sleep(1.0)
        idle_cpu, rss, worker_rss = idle_figures(proc.pid, 10.0)
        for _ in range(warmup):  # e.g. the worker's first-job costs
            ask(sock, {"cmd": "capture", "wait": True})
        rows = []
        for _ in range(runs):
            t0 = time.monotonic()
            reply = list_final(sock)
            wall = time.monotonic() - t0
            doc = json.loads((Path(reply["path"]) / "job.json").read_text())
            assert doc["status"] == "ok", doc["errors"]
            rows.append((wall, doc["timings_s"], doc["sweep"]))
        idle_cpu_after, rss_after, worker_rss_after = idle_figures(proc.pid, 5.0)
        peak_rss = proc_rss_mb(proc.pid, "VmHWM")
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(120)
    best = min(rows, key=lambda r: r[0])
    t, sweep = best[1], best[2]
    # The sweep time on the camera's frame clock is the span of the frame timestamps; the wall
    # time matches it only when the renderer keeps up with the frame rate.
    clock_sweep_s = sweep["capture_span_ns"] / 1e9 + 1.0 / fps
    # Every frame read (the lens's way back to the far end included) costs a frame period.
    paced = t["sweep_s"] <= 1.15 * sweep["frames_read"] / fps
    mpix_slices = width * height * slices / 1e6
    return {
        "size": f"{width}x{height}", "fps": fps, "slices": slices, "noise": noise,
        "frames_read": sweep["frames_read"], "sweep_frame_clock_s": round(clock_sweep_s, 3),
        "sweep_wall_s": t["sweep_s"], "share_s": t["share_s"], "process_s": t["process_s"],
        "capture_to_result_s": round(clock_sweep_s + t["capture_to_result_s"] - t["sweep_s"], 3),
        "capture_to_result_wall_s": t["capture_to_result_s"], "paced": paced,
        "trigger_to_folder_wall_s": round(best[0], 3), "daemon_peak_rss_mb": round(peak_rss, 1),
        "stack_mb": round(width * height * 3 * slices / 2**20, 1),
        "mpix_slices_per_s": round(mpix_slices / t["process_s"], 2),
        "idle_cpu_pct": round(idle_cpu, 2), "daemon_rss_mb": round(rss, 1),
        "worker_rss_mb": round(worker_rss, 1), "rss_after_mb": round(rss_after, 1),
        "worker_rss_after_mb": round(worker_rss_after, 1),
        "idle_cpu_after_pct": round(idle_cpu_after, 2),
    }


def list_final(sock: Path) -> dict:
    return ask(sock, {"cmd": "capture", "wait": True})


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="960x640,2304x1296")
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--slices", type=int, default=32)
    parser.add_argument("--warmup", type=int, default=0, help="untimed sweeps first")
    parser.add_argument("--no-noise", action="store_true",
                        help="no sensor noise: the simulator serves revisited lens positions from "
                             "its frame cache, so after --warmup 2 (the first sweep starts from "
                             "the far end, the later ones from the near end) it keeps up with "
                             "the frame clock and capture_to_result_wall_s is camera-like")
    args = parser.parse_args()
    results = []
    with tempfile.TemporaryDirectory(prefix="focusd-bench-") as tmp:
        for size in args.sizes.split(","):
            w, h = (int(v) for v in size.split("x"))
            results.append(bench(w, h, args.runs, args.slices, Path(tmp), args.warmup,
                                 noise=not args.no_noise))
            print(json.dumps(results[-1]), file=sys.stderr, flush=True)
    cols = ["size", "fps", "slices", "noise", "frames_read", "sweep_frame_clock_s", "sweep_wall_s",
            "share_s", "process_s", "capture_to_result_s", "capture_to_result_wall_s", "paced",
            "mpix_slices_per_s", "idle_cpu_pct", "daemon_rss_mb", "worker_rss_mb", "rss_after_mb",
            "worker_rss_after_mb", "stack_mb", "daemon_peak_rss_mb"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in results:
        print("| " + " | ".join(str(r[c]) for c in cols) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
