"""Where a focusd command's memory goes: its resident set size over time, with the stage.

Runs one ``focusd`` command in this process (the same code as the ``focusd`` script) while a
thread samples the resident set size (``/proc/self/statm``) and the main thread's innermost
focusd functions every 10 ms, then prints a line whenever the stage or the RSS (by 20 MB)
changes, and the peak with its stage. Linux only. The sampler costs the run some time: use
``/usr/bin/time`` on the plain command for timings.

    .venv/bin/python benchmarks/rss_timeline.py composite STACK -o aif.tif --depth-out depth.exr --quiet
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


def _stage(frame) -> str:
    names = []
    while frame is not None:
        if "focusd" in frame.f_code.co_filename:
            names.append(frame.f_code.co_name)
        frame = frame.f_back
    return " < ".join(names[:4])


def main(argv: list[str]) -> int:
    from focusd.daemon.cli import main as focusd_main

    main_thread = threading.get_ident()
    samples: list[tuple[float, int, str]] = []
    start = time.perf_counter()
    running = True

    def sample() -> None:
        while running:
            frame = sys._current_frames().get(main_thread)
            samples.append((time.perf_counter() - start, _rss(), _stage(frame)))
            time.sleep(0.01)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        code = focusd_main(argv)
    finally:
        running = False
        sampler.join()
    last = None
    for t, rss, stage in samples:
        key = (stage, round(rss / 20e6))
        if key != last:
            print(f"{t:7.2f} s {rss / 1e6:7.0f} MB  {stage}")
            last = key
    if samples:
        t, rss, stage = max(samples, key=lambda s: s[1])
        print(f"peak {rss / 1e6:.0f} MB at {t:.2f} s: {stage}")
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
