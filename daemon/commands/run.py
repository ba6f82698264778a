"""``focusd run``: the capture daemon (triggers -> sweep -> composite -> job folders)."""

from __future__ import annotations

import argparse
import json
import logging
import sys

HELP = "run the capture daemon (simulated camera unless --config says otherwise)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE",
                        help="TOML configuration (default: the embedded one, a simulated camera; "
                        "see systemd/focusd.toml.example)")
    parser.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                        dest="overrides", help="override one key, e.g. --set sweep.slices=24 "
                        "(repeatable; the value is read as TOML, bare words as strings)")
    parser.add_argument("--socket", metavar="PATH", help="control socket (triggers.socket)")
    parser.add_argument("--output", metavar="DIR", help="job folders go here (outputs.directory)")
    parser.add_argument("--http", metavar="HOST:PORT",
                        help="serve the web interface (http.listen); 127.0.0.1:8080 for this "
                        "machine only, port 0 picks a free one; other addresses need the token")
    parser.add_argument("--check", action="store_true",
                        help="validate the configuration, print it and exit")


def setup_logging(level: str) -> None:
    # One line per event on stderr; journald adds its own timestamps, a terminal wants them.
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(
        "%(asctime)s focusd[%(process)d] %(levelname)s %(message)s", "%H:%M:%S"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(getattr(logging, level.upper()))


def run(args: argparse.Namespace) -> int:
    from focusd.daemon.config import as_dict, load_config

    overrides = list(args.overrides)
    if getattr(args, "http", None):
        overrides.append(f"http.listen={json.dumps(args.http)}")
    config = load_config(args.config, overrides, output_dir=args.output,
                         socket_path=args.socket)
    if args.check:
        from focusd.daemon.service import Service

        Service(config).check()  # the same checks run makes, before it serves
        print(json.dumps(as_dict(config), indent=1, default=str))
        return 0
    setup_logging(config.service.log_level)
    from focusd.daemon.service import Service

    return Service(config).run()
