"""``focusd replay``: the daemon's processing path on recorded stacks, several in parallel."""

from __future__ import annotations

import argparse
import sys

from focusd.daemon.commands.stack_args import add_stack_arguments, parse_lens_positions

HELP = "process recorded stacks (or folders of images) into job folders, as live captures are"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_stack_arguments(parser, many=True)
    parser.add_argument("--config", metavar="FILE",
                        help="TOML configuration ([processing] and [outputs] apply)")
    parser.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                        dest="overrides", help="override one configuration key (repeatable)")
    parser.add_argument("-o", "--output", metavar="DIR",
                        help="where the job folders go (default: outputs.directory)")
    parser.add_argument("--workers", type=int, default=1, metavar="N",
                        help="stacks processed at once, each in its own process (default 1)")
    parser.add_argument("-q", "--quiet", action="store_true",
                        help="no progress display (it shows only on a terminal anyway)")


def run(args: argparse.Namespace) -> int:
    from focusd.daemon.cli import UsageError
    from focusd.daemon.commands.progress import Progress
    from focusd.daemon.config import check_output_dir, load_config
    from focusd.daemon.outputs import JobStore
    from focusd.daemon.worker import ProcessingSpec

    if args.workers < 1:
        raise UsageError(f"--workers must be at least 1, got {args.workers}")
    if args.lens_positions_dpt and len(args.stack) > 1:
        raise UsageError("--lens-positions-dpt describes one stack; replay one stack at a time "
                         "with it")
    config = load_config(args.config, args.overrides, output_dir=args.output)
    out_root = check_output_dir(config)
    spec = ProcessingSpec.from_config(config)
    read_options = {"focal_length_mm": args.focal_length_mm, "f_number": args.f_number_stack,
                    "pixel_pitch_mm": args.pixel_pitch_mm,
                    "lens_positions_dpt": parse_lens_positions(args.lens_positions_dpt),
                    "glob": args.glob}
    store = JobStore(out_root)
    jobs = [(source, store.next_job_id()) for source in args.stack]

    def report(summary) -> None:
        line = f"{summary['job']}  {summary['status']:6s}  {summary['path'] or '-'}  " \
               f"({summary['source']}, {summary['timings_s'].get('total_s', 0):.2f} s)"
        if summary["errors"]:
            line += f": {summary['errors'][-1]['message']}"
        progress.write(line)
        progress.advance()

    summaries = []
    progress = Progress("focusd replay", quiet=args.quiet)
    progress.stage("stacks", len(jobs))
    try:
        _replay(args, jobs, out_root, spec, read_options, summaries, report)
    finally:
        progress.close()
    failed = sum(s["status"] != "ok" for s in summaries)
    if failed:
        print(f"focusd replay: {failed} of {len(jobs)} stacks failed", file=sys.stderr)
    return 1 if failed else 0


def _replay(args, jobs, out_root, spec, read_options, summaries, report) -> None:
    from focusd.daemon.worker import replay_one

    if args.workers == 1 or len(jobs) == 1:
        for source, job_id in jobs:
            summaries.append(replay_one(source, str(out_root), job_id, spec, read_options))
            report(summaries[-1])
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(args.workers, len(jobs)),
                                 mp_context=context) as pool:
            futures = [pool.submit(replay_one, source, str(out_root), job_id, spec, read_options)
                       for source, job_id in jobs]
            for future in as_completed(futures):
                try:
                    summaries.append(future.result())
                except Exception as exc:  # noqa: BLE001 - a crashed pool process
                    print(f"replay: a worker process failed: {exc}", file=sys.stderr)
                    summaries.append({"status": "failed"})
                    continue
                report(summaries[-1])
