"""The pipeline's time at two revisions, under one harness: is ``balanced`` still within its budget?

``focusd bench --quick`` times the presets, but a figure from an older checkout was taken by that
checkout's own harness (0.1.0's traced its timed runs, so its times are not comparable). This
script times ``PreparedStack(...)`` + one all-in-focus composite of the same stacks, the same way,
for the working tree and for another revision's ``pipeline/`` (``git archive REV``, imported from a
temporary folder).

Each side runs in a worker process of its own that stays up for the whole measurement, and the
two take turns run by run (scene by scene, in alternating order), so that a burst of load on a
shared machine (its steal time) falls on both alike; each side's time for a scene is its fastest
of ``--repeats`` runs. Process CPU time (all threads; steal time is not charged to it) is
printed beside the wall time: on a busy machine it is the steadier ratio of the two. Timing the sides in whole batches, one process after the other, gave
ratios from 1.16x to 1.68x for the same two revisions within a day here.

Run::

    .venv/bin/python benchmarks/bench_revisions.py 9a7a87d          # 0.1.0 against the tree
    .venv/bin/python benchmarks/bench_revisions.py 9a7a87d --presets balanced,preview --repeats 40

The stacks are ``focusd bench --quick``'s four scenes at 256x176x12 (``--size WxHxZ`` for
others), rendered by the working tree's simulator and handed to both as arrays with their
optics. Prints, per preset, each side's mean over the scenes of its fastest run (and of its
least CPU time), and the ratios.
"""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# A worker: PYTHONPATH chooses which focusd.pipeline it imports. Each line it reads names a
# preset and a scene; it times one PreparedStack + all-in-focus composite and prints its wall
# and process CPU seconds.
WORKER = r"""
import pickle, sys, time
from focusd.pipeline.process import PreparedStack
stacks = pickle.load(open(sys.argv[1], "rb"))
for line in sys.stdin:
    preset, name = line.split()
    s = stacks[name]
    t, c = time.perf_counter(), time.process_time()
    p = PreparedStack(s["frames"], s["positions"], focal_length_mm=s["f"], f_number=s["n"],
                      pixel_pitch_mm=s["pitch"], preset=preset)
    p.composite(mode="allfocus")
    print(time.perf_counter() - t, time.process_time() - c, flush=True)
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


def quick_stacks(path: Path, cache: Path, size: tuple[int, int, int]) -> None:
    from focusd.daemon import bench

    stacks = {}
    for name in bench.QUICK_SCENARIOS:
        st = bench.simulate(bench.SCENARIOS[name], *size, cache=cache).to_focal_stack()
        c = st.camera
        stacks[name] = {"frames": st.frames, "positions": st.lens_positions_dpt(),
                        "f": c.focal_length_mm, "n": c.f_number, "pitch": c.pixel_pitch_mm}
    path.write_bytes(pickle.dumps(stacks))


class Worker:
    """One side's worker process (``import_root`` None: the working tree)."""

    def __init__(self, import_root: str | None, stacks: Path):
        env = dict(os.environ)
        if import_root is not None:
            env["PYTHONPATH"] = os.pathsep.join([import_root, env.get("PYTHONPATH", "")])
        self.process = subprocess.Popen([sys.executable, "-c", WORKER, str(stacks)], env=env,
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def time(self, preset: str, scene: str) -> tuple[float, float]:
        """(wall, process CPU) seconds of one run."""
        self.process.stdin.write(f"{preset} {scene}\n")
        self.process.stdin.flush()
        answer = self.process.stdout.readline()
        if not answer:
            raise RuntimeError(f"the worker stopped (exit {self.process.wait()}) on {preset} "
                               f"{scene}")
        wall, cpu = answer.split()
        return float(wall), float(cpu)

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait()


def fastest(workers: dict, presets: list[str], scenes: list[str], repeats: int) -> dict:
    """``{preset: {side: {scene: (fastest wall, least CPU) seconds}}}``, the sides taking
    turns run by run."""
    best: dict = {p: {side: dict.fromkeys(scenes, (float("inf"),) * 2) for side in workers}
                  for p in presets}
    sides = list(workers)
    for r in range(repeats):
        for i, scene in enumerate(scenes):
            for preset in presets:
                # alternate which side goes first, so neither always meets the same load
                for side in sides if (r + i) % 2 == 0 else sides[::-1]:
                    t = workers[side].time(preset, scene)
                    kept = best[preset][side][scene]
                    best[preset][side][scene] = (min(kept[0], t[0]), min(kept[1], t[1]))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("revision", help="the other revision (a commit, tag or branch)")
    ap.add_argument("--presets", default="balanced")
    ap.add_argument("--repeats", type=int, default=25, help="runs per scene and side, fastest kept")
    ap.add_argument("--size", default="256x176x12",
                    help="WxHxZ of the stacks (default: focusd bench --quick's)")
    ap.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "focusd-bench-cache"))
    args = ap.parse_args()
    presets = args.presets.split(",")
    try:
        size = tuple(int(v) for v in args.size.lower().split("x"))
        if len(size) != 3 or min(size) < 1:
            raise ValueError
    except ValueError:
        ap.error(f"--size {args.size!r}: give width x height x slices, e.g. 480x320x16")
    with tempfile.TemporaryDirectory(prefix="focusd-revisions-") as tmp:
        other = str(export_revision(args.revision, Path(tmp) / "other"))
        stacks = Path(tmp) / "stacks.pkl"
        quick_stacks(stacks, Path(args.cache), size)
        scenes = list(pickle.loads(stacks.read_bytes()))
        workers = {"other": Worker(other, stacks), "tree": Worker(None, stacks)}
        try:
            best = fastest(workers, presets, scenes, args.repeats)
        finally:
            for worker in workers.values():
                worker.close()
    print(f"PreparedStack + all-in-focus, {len(scenes)} scenes at {args.size} (mean of each "
          f"scene's fastest of {args.repeats}, the two sides taking turns run by run)")
    print(f"{'preset':10} {'':5} {args.revision[:12]:>12} {'tree':>10} {'tree / other':>13}")
    for preset in presets:
        for i, kind in enumerate(("wall", "CPU")):
            a, b = (sum(t[i] for t in best[preset][side].values()) / len(scenes)
                    for side in ("other", "tree"))
            print(f"{preset:10} {kind:5} {1000 * a:9.1f} ms {1000 * b:7.1f} ms {b / a:12.2f}x")


if __name__ == "__main__":
    main()
