"""``focusd trigger``: ask a running daemon for a capture."""

from __future__ import annotations

import argparse
import json
import sys

HELP = "trigger a capture on a running focusd (through its control socket)"


def add_socket_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--socket", metavar="PATH",
                        help="control socket (default: $FOCUSD_SOCKET, $RUNTIME_DIRECTORY/"
                        "control.sock, /run/focusd/control.sock or ./focusd-out/control.sock)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_socket_argument(parser)
    parser.add_argument("--wait", action="store_true",
                        help="wait for the job; print its folder; exit 1 if it failed")
    parser.add_argument("--json", action="store_true", help="print the daemon's replies as JSON")


def resolve_socket(path: str | None) -> str:
    import os
    from pathlib import Path

    if path:
        return path
    if os.environ.get("FOCUSD_SOCKET"):
        return os.environ["FOCUSD_SOCKET"]
    candidates = []
    if os.environ.get("RUNTIME_DIRECTORY"):
        candidates.append(Path(os.environ["RUNTIME_DIRECTORY"].split(":")[0]) / "control.sock")
    candidates += [Path("/run/focusd/control.sock"), Path("focusd-out/control.sock")]
    for candidate in candidates:
        if candidate.exists():
            return str(candidate)
    return str(candidates[-1])


def run(args: argparse.Namespace) -> int:
    from focusd.daemon.control import request_stream

    socket_path = resolve_socket(args.socket)
    final: dict = {}
    for reply in request_stream(socket_path, {"cmd": "capture", "wait": args.wait},
                                timeout_s=None if args.wait else 10.0):
        final = reply
        if args.json:
            print(json.dumps(reply, sort_keys=True), flush=True)
        elif not reply.get("final") and reply.get("ok"):
            print(f"job {reply['job']} queued; waiting", file=sys.stderr, flush=True)
    if not final.get("ok"):
        if not args.json:
            what = final.get("status", "failed")
            print(f"focusd trigger: {what}: {final.get('error', 'job failed')}"
                  + (f" ({final['path']})" if final.get("path") else ""), file=sys.stderr)
        return 1
    if not args.json:
        print(final.get("path") if args.wait else final.get("job"))
    return 0
