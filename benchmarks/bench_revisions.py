"""The pipeline's time at two revisions, under one harness: is ``balanced`` still within its budget?

``focusd bench --quick`` times the presets, but a figure from an older checkout was taken by that
checkout's own harness (0.1.0's traced its timed runs, so its times are not comparable). This
script times ``PreparedStack(...)`` + one all-in-focus composite of the same stacks, the same way,
for the working tree and for another revision's ``pipeline/`` (``git archive REV``, imported from a
temporary folder), alternating between the two in each round so that both see the same load.

Run::

    .venv/bin/python benchmarks/bench_revisions.py 9a7a87d          # 0.1.0 against the tree
    .venv/bin/python benchmarks/bench_revisions.py 9a7a87d --presets balanced,preview --rounds 5

The stacks are ``focusd bench --quick``'s four scenes at 256x176x12 (rendered by the working
tree's simulator and handed to both as arrays with their optics). Prints, per preset, the
median over rounds of each side's mean-over-scenes fastest-of-``--repeats`` time, and the ratio.
"""

from __future__ import annotations

import argparse
import os
import pickle
import statistics
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# Run in a child process with PYTHONPATH choosing which focusd.pipeline is imported.
TIMER = r"""
import pickle, sys, time
from focusd.pipeline.process import PreparedStack
stacks = pickle.load(open(sys.argv[1], "rb"))
repeats = int(sys.argv[2])
for preset in sys.argv[3].split(","):
    times = []
    for s in stacks.values():
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            p = PreparedStack(s["frames"], s["positions"], focal_length_mm=s["f"],
                              f_number=s["n"], pixel_pitch_mm=s["pitch"], preset=preset)
            p.composite(mode="allfocus")
            best = min(best, time.perf_counter() - t)
        times.append(best)
    print(preset, sum(times) / len(times))
"""


def export_revision(rev: str, dest: Path) -> Path:
    """``dest`` holding ``focusd/{pipeline,daemon,drivers}`` of ``rev`` (an import root)."""
    package = dest / "focusd"
    package.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "pipeline", "daemon",
                              "drivers"], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(archive)) as tar:
        tar.extractall(package, filter="data")
    return dest


def quick_stacks(path: Path, cache: Path) -> None:
    from focusd.daemon import bench

    stacks = {}
    for name in bench.QUICK_SCENARIOS:
        st = bench.simulate(bench.SCENARIOS[name], 256, 176, 12, cache=cache).to_focal_stack()
        c = st.camera
        stacks[name] = {"frames": st.frames, "positions": st.lens_positions_dpt(),
                        "f": c.focal_length_mm, "n": c.f_number, "pitch": c.pixel_pitch_mm}
    path.write_bytes(pickle.dumps(stacks))


def timed(import_root: str | None, stacks: Path, repeats: int, presets: str) -> dict[str, float]:
    env = dict(os.environ)
    if import_root is not None:
        env["PYTHONPATH"] = os.pathsep.join([import_root, env.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, "-c", TIMER, str(stacks), str(repeats), presets],
                         check=True, capture_output=True, text=True, env=env).stdout
    return {line.split()[0]: float(line.split()[1]) for line in out.splitlines() if line.strip()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("revision", help="the other revision (a commit, tag or branch)")
    ap.add_argument("--presets", default="balanced")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=7, help="runs per scene, fastest kept")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "focusd-bench-cache"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="focusd-revisions-") as tmp:
        other = str(export_revision(args.revision, Path(tmp) / "other"))
        stacks = Path(tmp) / "stacks.pkl"
        quick_stacks(stacks, Path(args.cache))
        rows: dict[str, dict[str, list[float]]] = {}
        for r in range(args.rounds):
            # alternate which side goes first, so neither always meets the same load
            sides = [("other", other), ("tree", None)]
            for side, root in sides if r % 2 == 0 else sides[::-1]:
                for preset, t in timed(root, stacks, args.repeats, args.presets).items():
                    rows.setdefault(preset, {}).setdefault(side, []).append(t)
    print(f"PreparedStack + all-in-focus, 4 scenes at 256x176x12 (mean of each scene's fastest of "
          f"{args.repeats}), median of {args.rounds} alternating rounds")
    print(f"{'preset':10} {args.revision[:12]:>12} {'tree':>10} {'tree / other':>13}")
    for preset, sides in rows.items():
        a, b = statistics.median(sides["other"]), statistics.median(sides["tree"])
        print(f"{preset:10} {1000 * a:9.1f} ms {1000 * b:7.1f} ms {b / a:12.2f}x")


if __name__ == "__main__":
    main()
