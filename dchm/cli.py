"""The ``dchm`` command line: a thin dispatcher.

Each sub-command lives in its own module exposing ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. Modules are named by dotted path so that the core library does not
import the service or training packages unless that command is asked for; each module keeps
its heavy imports (torch, fastapi) inside ``run``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

COMMANDS: dict[str, str] = {
    "simulate": "dchm.commands.simulate",
    "evaluate": "dchm.commands.evaluate",
    "background": "dchm.commands.background",
    "config": "dchm.commands.config",
    "calibration": "dchm.commands.calibration",
    "serve": "service.commands.serve",
    "replay": "service.commands.replay",
    "demo": "service.commands.demo",
    "run": "service.commands.run",
    "train": "training.commands.train",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dchm", description="Label-free multi-camera pedestrian detection (DCHM)."
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"dchm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, modname in COMMANDS.items():
        try:
            mod = importlib.import_module(modname)
        except ImportError as exc:  # an optional extra is not installed
            p = sub.add_parser(name, help=f"(unavailable: {exc})")
            p.set_defaults(_unavailable=f"dchm {name}: unavailable ({exc}); install the "
                                        "matching extra, e.g. pip install -e '.[service,training]'")
            continue
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if getattr(args, "_unavailable", None):
        print(args._unavailable, file=sys.stderr)
        return 2
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("dchm: interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, OSError) as exc:
        # Library errors carry a message that says what is wrong: one line, exit 2.
        print(f"dchm {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
