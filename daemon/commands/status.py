"""``focusd status``: what a running daemon is doing."""

from __future__ import annotations

import argparse
import json

from focusd.daemon.commands.trigger import add_socket_argument, resolve_socket

HELP = "show the state of a running focusd (camera, current job, queue, recent jobs)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_socket_argument(parser)
    parser.add_argument("--json", action="store_true", help="print the full reply as JSON")


def run(args: argparse.Namespace) -> int:
    from focusd.daemon.control import request

    reply = request(resolve_socket(args.socket), {"cmd": "status"})
    if args.json:
        print(json.dumps(reply, indent=1, sort_keys=True))
        return 0 if reply.get("ok") else 1
    print(f"focusd pid {reply.get('pid')}: {reply.get('status_text')}")
    print(f"  outputs: {reply.get('outputs')}  queue: {reply.get('queued')}/"
          f"{reply.get('queue_size')}  worker pid: {reply.get('worker_pid')}")
    if (web := reply.get("http")) and web.get("url"):  # the link carries the token when needed
        url = _reachable(web["url"])
        print(f"  web: {url}" + (f"?token={web['token']}" if web.get("token") else ""))
    counts = reply.get("counts", {})
    print("  jobs: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    for job in reply.get("recent", []):
        print(f"  {job['job']}  {job.get('status', job.get('state'))}  {job.get('path', '')}"
              + (f"  ({job['error']})" if job.get("error") else ""))
    return 0 if reply.get("ok") else 1


def _reachable(url: str) -> str:
    """A link a browser can open: a wildcard bind address (0.0.0.0, ::) becomes this machine's
    name."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    if parts.hostname in ("0.0.0.0", "::"):
        port = f":{parts.port}" if parts.port else ""
        return f"{parts.scheme}://{socket.gethostname()}{port}{parts.path}"
    return url
