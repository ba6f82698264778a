"""``focusd bench``: speed against accuracy on simulated scenes with ground truth.

Writes ``bench.csv`` (one row per scenario and configuration, see
:data:`focusd.daemon.bench.CSV_FIELDS`), ``summary.csv`` (means per configuration, Pareto
flag) and ``pareto.png`` (quality against time, the front marked) to ``-o DIR``, and prints the
summary table.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

from focusd.daemon import bench
from focusd.daemon.cli import UsageError

HELP = "measure speed against quality on simulated scenes; CSV and a Pareto plot"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenes",
        help=f"comma-separated scenarios (default: all; --quick: {','.join(bench.QUICK_SCENARIOS)}); "
        f"known: {', '.join(bench.SCENARIOS)}",
    )
    parser.add_argument(
        "--sizes",
        help="comma-separated WxHxZ stack sizes (default 320x208x16; --quick 256x176x12)",
    )
    parser.add_argument("-o", "--output", default="bench-out", help="output folder (default bench-out)")
    parser.add_argument("--quick", action="store_true",
                        help="small grid: about 20 s with the renders cached, a minute without")
    parser.add_argument(
        "--configs", choices=("full", "quick", "tiny"), help="configuration grid (default full; quick with --quick)"
    )
    parser.add_argument(
        "--repeats", type=int, help="runs per configuration, fastest kept (default 3; --quick 2)"
    )
    parser.add_argument("--no-peers", action="store_true", help="skip enfuse")
    parser.add_argument("--no-halo-check", action="store_true", help="skip the brute-force halo checker")
    parser.add_argument(
        "--large",
        action="store_true",
        help="only time the presets on a 4608x2592x32 stack (layers, rendered at 768x432 and "
        "upscaled; takes minutes and ~8 GB RAM); writes large.csv",
    )
    parser.add_argument(
        "--recorded",
        nargs="+",
        metavar="SCENE_DIR",
        help="only score recorded scenes with truth (folders holding stack/ and truth/truth.json, "
        "like ../shared/data/independent/*): the naive floor, focusd halo on and off, focusweave; "
        "writes recorded.csv",
    )
    parser.add_argument(
        "--floor",
        action="store_true",
        help="only score the floor table (as --recorded) on the simulated scenarios (--scenes) at "
        "--sizes (default 320x213x32), after any --recorded scenes; writes recorded.csv",
    )
    parser.add_argument(
        "--cache",
        default=str(Path(tempfile.gettempdir()) / "focusd-bench-stacks"),
        help="folder caching simulated stacks between runs",
    )
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress display (it shows only on a terminal anyway)")


def _sizes(text: str) -> list[tuple[int, int, int]]:
    out = []
    for item in text.split(","):
        try:
            w, h, z = (int(v) for v in item.lower().split("x"))
        except ValueError:
            raise UsageError(f"--sizes: {item!r} is not WxHxZ (e.g. 320x208x16)") from None
        out.append((w, h, z))
    return out


def run(args: argparse.Namespace) -> int:
    scenes = (
        [s.strip() for s in args.scenes.split(",") if s.strip()]
        if args.scenes
        else list(bench.QUICK_SCENARIOS if args.quick else bench.SCENARIOS)
    )
    unknown = [s for s in scenes if s not in bench.SCENARIOS]
    if unknown:
        raise UsageError(f"--scenes: unknown {unknown}; choose from {', '.join(bench.SCENARIOS)}")
    if args.repeats is not None and args.repeats < 1:
        raise UsageError(f"--repeats must be >= 1, got {args.repeats}")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    from focusd.daemon.commands.progress import Progress

    # scene k of n (configurations k of n with --large), the result lines printed above it
    with Progress("focusd bench", quiet=args.quiet) as progress:
        if args.recorded or args.floor:
            _run_scenes(args, scenes, out, progress)
        elif args.large:
            _run_large(args, scenes, out, progress)
        else:
            _run_grid(args, scenes, out, progress)
    return 0


def _done(names: str, started: float, what: str = "") -> None:
    print(f"\nwrote {names} ({what}{time.perf_counter() - started:.0f} s)")


def _run_scenes(args, scenes: list[str], out: Path, progress) -> None:
    """--recorded / --floor: the floor, focusd and its peers per scene."""
    started = time.perf_counter()
    rows = []
    sizes = (_sizes(args.sizes) if args.sizes else [(320, 213, 32)]) if args.floor else []
    progress.stage("scenes", len(args.recorded or []) + len(sizes) * len(scenes))
    for folder in args.recorded or []:
        try:
            rows += bench.run_recorded(Path(folder), progress=progress.write)
        except bench.BenchError as exc:
            raise UsageError(f"--recorded: {exc}") from None
        progress.advance()
    for w, h, z in sizes:
        for name in scenes:
            scene = bench.simulated_scene(name, w, h, z, cache=Path(args.cache))
            scene.name = f"{name} {w}x{h}x{z}"
            rows += bench.score_scene(scene, progress=progress.write)
            progress.advance()
    progress.close()
    bench.write_csv(rows, out / "recorded.csv", fields=bench.SCENE_FIELDS)
    print(f"\n{'scene':<24} {'method':<24} {'PSNR':>6} {'band':>6} {'rest':>6} {'time s':>7}")
    for r in rows:
        print(f"{r['scene']:<24} {r['method']:<24} {r['psnr_db']:6.2f} {r['psnr_band_db']:6.2f} "
              f"{r['psnr_rest_db']:6.2f} {r['t_total_s']:7.2f}")
    _done(str(out / "recorded.csv"), started)


def _run_large(args, scenes: list[str], out: Path, progress) -> None:
    """--large: the presets on a 12 MP, 32-slice stack."""
    started = time.perf_counter()
    progress.stage("presets", len(bench.process.PRESETS))
    rows = bench.run_large(scenes[0] if args.scenes else "layers", cache=Path(args.cache),
                           progress=progress.write, done=progress.advance)
    progress.close()
    bench.write_csv(rows, out / "large.csv")
    print(f"\n{'preset':<10} {'align':>6} {'depth':>6} {'halo':>6} {'comp':>6} {'total':>7} "
          f"{'cpu':>7} {'MPs/s':>6} {'peakMB':>7} {'PSNR':>6} {'edge':>6} {'SSIM':>6}")
    for r in rows:
        print(f"{r['config']:<10} {r['t_align_s']:6.1f} {r['t_depth_s']:6.1f} {r['t_halo_s']:6.1f} "
              f"{r['t_composite_s'] + r['t_defocus_s']:6.1f} {r['t_total_s']:7.1f} "
              f"{r['t_cpu_s']:7.1f} {r['mps_per_s']:6.1f} {r['peak_mb']:7.0f} "
              f"{r['psnr_db']:6.2f} {r['psnr_edge_db']:6.2f} {r['ssim']:6.3f}")
    _done(str(out / "large.csv"), started)


SUMMARY_FIELDS = ["size", "config", "knobs", "t_total_s", "mps_per_s", "peak_mb", "psnr_db",
                  "psnr_edge_db", "ssim", "ssim_edge", "depth_rmse_slices", "halo_violations",
                  "slices_in_focus", "slices", "pareto"]


def _run_grid(args, scenes: list[str], out: Path, progress) -> None:
    """The speed/quality grid: every configuration on every scene, means per size."""
    started = time.perf_counter()
    sizes = _sizes(args.sizes) if args.sizes else [(256, 176, 12) if args.quick else (320, 208, 16)]
    configs = bench.configurations(args.configs or ("quick" if args.quick else "full"))
    rows = []
    progress.stage("scenes", len(sizes) * len(scenes))
    for w, h, z in sizes:
        for name in scenes:
            rows += bench.run_bench(
                [name], width=w, height=h, slices=z, configs=configs,
                cache=Path(args.cache) if args.cache else None, peers=not args.no_peers,
                check_halo=not args.no_halo_check,
                repeats=args.repeats or (2 if args.quick else 3), progress=progress.write,
            )
            progress.advance()
    progress.close()
    bench.write_csv(rows, out / "bench.csv")
    summaries = [((w, h, z), bench.summarise([r for r in rows if r["stack"] == f"{w}x{h}x{z}"]))
                 for w, h, z in sizes]
    with (out / "summary.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=SUMMARY_FIELDS, extrasaction="ignore")
        writer.writeheader()
        for (w, h, z), summary in summaries:
            for s in summary:
                writer.writerow({"size": f"{w}x{h}x{z}", **{k: bench._fmt(v) for k, v in s.items()}})
    (w, h, z), summary = summaries[-1]
    bench.plot_pareto(
        summary, out / "pareto.png",
        title=f"focusd all-in-focus: mean over {len(scenes)} simulated scenes, {w}x{h}x{z}",
    )
    for (w, h, z), summary in summaries:
        _print_summary(f"{w}x{h}x{z}", scenes, summary)
    size_text = ", ".join(f"{w}x{h}x{z}" for w, h, z in sizes)
    _done(f"{out / 'bench.csv'}, {out / 'summary.csv'}, {out / 'pareto.png'}", started,
          f"{size_text}; ")


def _print_summary(size: str, scenes: list[str], summary) -> None:
    print(f"\n{size}, mean over {len(scenes)} scenario(s): {', '.join(scenes)}")
    print(
        f"{'configuration':<38} {'time s':>7} {'MPs/s':>6} {'peakMB':>7} {'PSNR':>6} {'edge':>6} "
        f"{'SSIM':>6} {'depthE':>6} {'viol':>5} {'used':>5}  front"
    )
    for s in sorted(summary, key=lambda s: s["t_total_s"]):
        print(
            f"{s['config']:<38} {s['t_total_s']:7.3f} {s['mps_per_s']:6.1f} {s['peak_mb']:7.1f} "
            f"{s['psnr_db']:6.2f} {s['psnr_edge_db']:6.2f} {s['ssim']:6.3f} "
            f"{s['depth_rmse_slices']:6.2f} {s['halo_violations']!s:>5} "
            f"{s['slices_in_focus']:4.1f}/{s['slices']:.0f}  {'*' if s['pareto'] else ''}"
        )
