"""Where a focusd command's memory and CPU go: its resident set size and CPU use over time,
with the stage.

Runs one ``focusd`` command in this process (the same code as the ``focusd`` script) while a
thread samples the resident set size (``/proc/self/statm``), the process's CPU time (all
threads) and the main thread's innermost focusd functions every 10 ms, then prints a line
whenever the stage or the RSS (by 20 MB) changes, with the CPU use since the line before
(100 % is one core busy), the peak with its stage, and the CPU use per stage. Linux only.
The sampler costs the run some time: use ``/usr/bin/time`` on the plain command for timings.

    .venv/bin/python benchmarks/rss_timeline.py composite STACK -o aif.tif --depth-out depth.exr --quiet

``STAGE_DEPTH`` (default 5) sets how many of the outermost focusd calls name a stage in the
summary.
"""

from __future__ import annotations

import os
import sys
import threading
import time

PAGE = os.sysconf("SC_PAGE_SIZE")


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE


def _stage(frame) -> tuple[str, ...]:
    """The focusd functions on the stack, innermost first."""
    names = []
    while frame is not None:
        if "focusd" in frame.f_code.co_filename:
            names.append(frame.f_code.co_name)
        frame = frame.f_back
    return tuple(names)


def main(argv: list[str]) -> int:
    from focusd.daemon.cli import main as focusd_main

    depth = int(os.environ.get("STAGE_DEPTH", "5"))

    main_thread = threading.get_ident()
    samples: list[tuple[float, int, tuple[str, ...], float]] = []
    start = time.perf_counter()
    running = True

    def sample() -> None:
        while running:
            frame = sys._current_frames().get(main_thread)
            samples.append((time.perf_counter() - start, _rss(), _stage(frame),
                            time.process_time()))
            time.sleep(0.01)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        code = focusd_main(argv)
    finally:
        running = False
        sampler.join()
    last, since = None, (0.0, 0.0)
    per_stage: dict[str, list[float]] = {}
    for (t, rss, stage, cpu), (t_next, _, _, cpu_next) in zip(samples, samples[1:] + samples[-1:],
                                                            strict=True):
        # a stage is the call path from the command down (its outermost `depth` functions)
        top = " > ".join(reversed(stage[-depth:])) if stage else "(start-up, imports)"
        wall_cpu = per_stage.setdefault(top, [0.0, 0.0])
        wall_cpu[0] += t_next - t
        wall_cpu[1] += cpu_next - cpu
        inner = " < ".join(stage[:4])
        key = (inner, round(rss / 20e6))
        if key != last:
            busy = (cpu - since[1]) / max(t - since[0], 1e-9) * 100
            print(f"{t:7.2f} s {rss / 1e6:7.0f} MB {busy:5.0f} %  {inner}")
            last, since = key, (t, cpu)
    if samples:
        t, rss, stage, _ = max(samples, key=lambda s: s[1])
        print(f"peak {rss / 1e6:.0f} MB at {t:.2f} s: {' < '.join(stage[:4])}")
        print(f"per stage (the outermost {depth} focusd calls): wall s, CPU %")
        for top, (wall, cpu) in sorted(per_stage.items(), key=lambda kv: -kv[1][0]):
            if wall >= 0.05:
                print(f"  {wall:6.2f} s {cpu / max(wall, 1e-9) * 100:5.0f} %  {top}")
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
