"""The whole process from files: ``focusd composite`` on a stack on disk, as a user runs it.

``focusd bench --large`` times the pipeline on a stack already in RAM; this times the command a
user types, reading the files and writing the composite and the depth map, under
``/usr/bin/time -v`` (wall time, CPU %, peak RSS), one run at a time:

* a 16-bit TIFF stack with ``stack.json`` (the daemon's recorded format), and
* an 8-bit JPEG (quality 95) plain folder,

at 4608x2592x32 (a Camera Module 3 full-resolution sweep) and 2304x1296x32 (its fast mode), each
an upscaled simulated scene (``focusd.daemon.bench.upscaled``: smoother than a real capture, so
the figures are about time and memory, not quality). focusweave (its own command on the same
folder; it aligns by itself) and enfuse (contrast weight only, hard mask, on the unaligned
files: a speed reference) run on the same files when installed.

Run::

    .venv/bin/python benchmarks/bench_files.py                       # both sizes, ~10 min
    .venv/bin/python benchmarks/bench_files.py --sizes 2304x1296 --no-peers

Prints one table: input, tool, wall s, CPU %, peak RSS, RSS / raw stack, MP-slices/s
(``--repeat N``: the tools run N times in turn and each keeps its fastest run; every wall time
goes into ``bench_files.json``). The stacks are written once into ``--workdir`` (default
``benchmarks/out/files``) and reused.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
# The venv's own commands (focusweave) first, then the system's (enfuse).
BIN_PATH = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])


def make_stacks(width: int, height: int, slices: int, workdir: Path, scene: str) -> dict[str, Path]:
    """Write (once) the TIFF stack and the JPEG folder for one size; returns their folders."""
    from focusd.daemon import bench
    from focusd.pipeline.io import write_bytes_atomic, write_image
    from focusd.pipeline.stack import STACK_JSON, FocalStack

    base = workdir / f"{scene}-{width}x{height}x{slices}"
    tiff, jpeg = base / "tiff16", base / "jpeg"
    if (tiff / STACK_JSON).exists() and len(list(jpeg.glob("*.jpg"))) == slices:
        return {"tiff16": tiff, "jpeg": jpeg}
    ss = bench.simulate(bench.SCENARIOS[scene], 768, 432, slices, cache=workdir / "render-cache")
    stack = bench.upscaled(ss, width, height).to_focal_stack()
    frames16 = stack.frames.astype(np.uint16) * 257 if stack.frames.dtype == np.uint8 \
        else stack.frames
    shutil.rmtree(base, ignore_errors=True)
    tiff.mkdir(parents=True)
    jpeg.mkdir(parents=True)
    doc = FocalStack.to_json(stack)
    doc["frames"] = []
    for i, (frame, info) in enumerate(zip(frames16, stack.info, strict=True)):
        name = f"frame_{i:03d}.tif"
        write_image(tiff / name, frame)
        doc["frames"].append({**info.to_json(), "file": name})
        write_image(jpeg / f"slice_{i:03d}.jpg", (frame // 257).astype(np.uint8), quality=95)
    write_bytes_atomic(tiff / STACK_JSON, (json.dumps(doc, indent=1) + "\n").encode())
    return {"tiff16": tiff, "jpeg": jpeg}


def timed(cmd: list[str], cwd: Path) -> dict[str, float]:
    """Run ``cmd`` under /usr/bin/time -v; wall s, CPU %, peak RSS bytes."""
    proc = subprocess.run(["/usr/bin/time", "-v", *cmd], cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:2])} failed ({proc.returncode}): "
                           f"{proc.stderr.strip().splitlines()[-12:]}")
    err = proc.stderr
    wall = re.search(r"Elapsed \(wall clock\) time.*: (?:(\d+):)?(\d+):([\d.]+)", err)
    h, m, s = (float(g) if g else 0.0 for g in wall.groups())
    cpu = float(re.search(r"Percent of CPU this job got: (\d+)%", err).group(1))
    rss = float(re.search(r"Maximum resident set size \(kbytes\): (\d+)", err).group(1)) * 1024
    return {"wall_s": 3600 * h + 60 * m + s, "cpu_pct": cpu, "rss": rss, "stdout": proc.stdout}


def raw_bytes(folder: Path) -> int:
    from focusd.pipeline.io import read_image_header

    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".tif", ".tiff", ".jpg"))
    h, w, c, d, _ = read_image_header(files[0])
    return len(files) * h * w * c * d.itemsize


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=["4608x2592", "2304x1296"])
    parser.add_argument("--slices", type=int, default=32)
    parser.add_argument("--scene", default="layers")
    parser.add_argument("--workdir", type=Path, default=ROOT / "benchmarks" / "out" / "files")
    parser.add_argument("--no-peers", action="store_true", help="focusd only")
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--repeat", type=int, default=1, metavar="N",
                        help="run each tool N times in turn and keep its fastest run (the "
                        "machine is shared and noisy)")
    args = parser.parse_args()
    focusd = [sys.executable, "-m", "focusd.daemon.cli"]
    rows = []
    for size in args.sizes:
        width, height = (int(v) for v in size.split("x"))
        stacks = make_stacks(width, height, args.slices, args.workdir, args.scene)
        for kind, folder in stacks.items():
            raw = raw_bytes(folder)
            mps = width * height * args.slices / 1e6
            with tempfile.TemporaryDirectory(prefix="bench-files-") as tmp:
                out = Path(tmp)
                runs = [("focusd", [*focusd, "composite", str(folder), "-o", str(out / "aif.tif"),
                                    "--depth-out", str(out / "depth.exr"), "--preset",
                                    args.preset, "--quiet"])]
                if not args.no_peers and shutil.which("focusweave", path=BIN_PATH):
                    runs.append(("focusweave", [shutil.which("focusweave", path=BIN_PATH), str(folder),
                                                "--output",
                                                str(out / "fw.tif")]))
                if not args.no_peers and shutil.which("enfuse"):
                    files = sorted(str(p) for p in folder.iterdir()
                                   if p.suffix.lower() in (".tif", ".jpg"))
                    runs.append(("enfuse (unaligned)", [
                        "enfuse", "--exposure-weight=0", "--saturation-weight=0",
                        "--contrast-weight=1", "--hard-mask", "--gray-projector=luminance",
                        "-o", str(out / "enfuse.tif"), *files]))
                fastest: dict[str, dict] = {}
                walls: dict[str, list[float]] = {}
                for _ in range(max(1, args.repeat)):
                    for tool, cmd in runs:  # the tools in turn, so that noise hits them alike
                        for f in out.iterdir():  # each run writes into an empty folder
                            shutil.rmtree(f) if f.is_dir() else f.unlink()
                        r = timed(cmd, ROOT)
                        walls.setdefault(tool, []).append(r["wall_s"])
                        if tool not in fastest or r["wall_s"] < fastest[tool]["wall_s"]:
                            fastest[tool] = r
                for tool, _ in runs:
                    r = {**fastest[tool], "walls_s": walls[tool]}
                    processing = re.search(r", ([\d.]+) s$", r["stdout"].strip().splitlines()[0]) \
                        if tool == "focusd" else None
                    rows.append({"input": f"{kind} {width}x{height}x{args.slices}", "tool": tool,
                                 **r, "raw": raw, "mps_per_s": mps / r["wall_s"],
                                 "processing_s": float(processing.group(1)) if processing
                                 else None})
                    print(f"  {rows[-1]['input']:<24} {tool:<20} {r['wall_s']:7.1f} s", flush=True)
    print(f"\n{'input':<26}{'tool':<20}{'wall s':>8}{'CPU %':>7}{'proc s':>8}{'peak RSS GB':>12}"
          f"{'RSS/raw':>8}{'MPs/s':>8}")
    for r in rows:
        proc = "-" if r["processing_s"] is None else f"{r['processing_s']:.1f}"
        print(f"{r['input']:<26}{r['tool']:<20}{r['wall_s']:8.1f}{r['cpu_pct']:7.0f}{proc:>8}"
              f"{r['rss'] / 1e9:12.2f}{r['rss'] / r['raw']:8.2f}{r['mps_per_s']:8.1f}")
    print(f"\n{os.cpu_count()} cores; raw = slices x width x height x channels x bytes per sample"
          + (f"; fastest of {args.repeat} runs each" if args.repeat > 1 else ""))
    (args.workdir / "bench_files.json").write_text(json.dumps(
        [{k: v for k, v in r.items() if k != "stdout"} for r in rows], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
