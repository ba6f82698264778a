"""Stacks per minute: ``focusd batch`` on a local Dask cluster of 1 and of 2 workers against
``focusd replay --workers 2``, on the same set of stacks, each command run as a user runs it
(a fresh output folder, under ``/usr/bin/time -v``), one at a time.

The set: the shared real stacks (``../shared/data/stacks/*/``, plain folders of JPEG/PNG
slices, 6-32 slices, 0.2-1.3 MP; absent in a clean clone) and ``--simulated N`` stacks of the
simulator's scenes at 640x426x12 (written once into ``--workdir``). ``--repeat N`` runs each
command N times in turn and keeps its fastest run.

    .venv/bin/python benchmarks/bench_batch.py                  # about 2 minutes
    .venv/bin/python benchmarks/bench_batch.py --simulated 12 --no-shared

Prints one table: command, stacks, wall s, stacks per minute, CPU %, the seconds per stack
the workers spent (the results table's ``total_s``, summed), and the fixed cost (wall time
less that work spread over the workers). ``focusd batch`` needs ``pip install -e '.[batch]'``.
"""

from __future__ import annotations

import argparse
import csv
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "data" / "stacks"
FOCUSD = [sys.executable, "-m", "focusd.daemon.cli"]


def simulated_stacks(n: int, workdir: Path) -> list[Path]:
    """``n`` recorded stacks of the bench scenes at 640x426x12 (written once)."""
    from focusd.daemon import bench
    from focusd.pipeline.stack import write_stack

    names = list(bench.SCENARIOS)
    out = []
    for i in range(n):
        folder = workdir / f"sim-{i:02d}-{names[i % len(names)]}" / "stack"
        if not (folder / "stack.json").exists():
            shutil.rmtree(folder.parent, ignore_errors=True)
            ss = bench.simulate(bench.SCENARIOS[names[i % len(names)]], 640, 426, 12,
                                cache=workdir / "render-cache")
            write_stack(ss.to_focal_stack(), folder)
        out.append(folder)
    return out


def timed(argv: list[str], cwd: Path) -> dict[str, float]:
    """Wall seconds and CPU % of one command under ``/usr/bin/time -v``."""
    proc = subprocess.run(["/usr/bin/time", "-v", *argv], cwd=cwd, capture_output=True,
                          text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    wall = re.search(r"Elapsed \(wall clock\) time.*: (?:(\d+):)?(\d+):([\d.]+)", proc.stderr)
    cpu = re.search(r"Percent of CPU this job got: (\d+)%", proc.stderr)
    h, m, s = (float(v) if v else 0.0 for v in wall.groups())
    return {"wall_s": 3600 * h + 60 * m + s, "cpu_pct": float(cpu.group(1))}


def work_seconds(out: Path) -> float:
    """The stacks' own processing seconds: batch's ``results.csv`` ``total_s``, or the replay
    job folders' ``job.json`` timings."""
    table = out / "results.csv"
    if table.exists():
        with open(table, newline="") as fh:
            return sum(float(r["total_s"] or 0) for r in csv.DictReader(fh))
    import json

    return sum(float((json.loads(job.read_text()).get("timings_s") or {}).get("total_s") or 0)
               for job in out.glob("*/job.json"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--simulated", type=int, default=6, metavar="N")
    ap.add_argument("--no-shared", action="store_true", help="simulated stacks only")
    ap.add_argument("--repeat", type=int, default=1, metavar="N")
    ap.add_argument("--workdir", type=Path, default=ROOT / "benchmarks" / "out" / "batch")
    args = ap.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    stacks = simulated_stacks(args.simulated, args.workdir)
    if not args.no_shared and SHARED.is_dir():
        stacks += sorted(p for p in SHARED.iterdir() if p.is_dir())
    if not stacks:
        raise SystemExit("no stacks: give --simulated N, or run beside ../shared/")
    commands = {
        "batch --workers 1": ["batch", "--workers", "1", "--dashboard", "none"],
        "batch --workers 2": ["batch", "--workers", "2", "--dashboard", "none"],
        "replay --workers 2": ["replay", "--workers", "2"],
    }
    best: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory(prefix="focusd-bench-batch-") as tmp:
        for r in range(args.repeat):
            for name, argv in commands.items():
                out = Path(tmp) / f"{name.split()[0]}-{r}-{name.split()[-1]}"
                result = timed([*FOCUSD, *argv, *map(str, stacks), "-o", str(out), "-q"],
                               Path(tmp))
                result["work_s"] = work_seconds(out)
                shutil.rmtree(out)
                print(f"  {name:20} {result['wall_s']:6.1f} s", flush=True)
                if name not in best or result["wall_s"] < best[name]["wall_s"]:
                    best[name] = result
    cores = os.cpu_count() or 1
    print(f"\n{len(stacks)} stacks ({args.simulated} simulated 640x426x12, "
          f"{len(stacks) - args.simulated} shared real stacks); {cores} cores; fastest of "
          f"{args.repeat}")
    print(f"{'command':20} {'wall s':>7} {'stacks/min':>11} {'CPU %':>6} {'work s':>7} "
          f"{'fixed s':>8}")
    for name, r in best.items():
        workers = int(name.split()[-1])
        fixed = r["wall_s"] - r["work_s"] / workers
        print(f"{name:20} {r['wall_s']:7.1f} {60 * len(stacks) / r['wall_s']:11.1f} "
              f"{r['cpu_pct']:6.0f} {r['work_s']:7.1f} {fixed:8.1f}")


if __name__ == "__main__":
    main()
