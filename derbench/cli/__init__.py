"""The ``derbench`` command line: one module per sub-command, registered here."""

from __future__ import annotations

import argparse
import importlib
import sys

from derbench.cli.common import OneLineParser, error_line, exit_on_sigterm, set_torch_threads
from derbench.errors import DerbenchError

# Each module defines ``register(subparsers)`` adding its parser with ``set_defaults(func=...)``.
COMMANDS = ("evaluate", "train", "leaderboard", "score", "view", "plot", "demo", "info", "verify")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="derbench",
        description="Defend a distribution feeder against hijacked smart inverters.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"derbench.cli.{name}")
        except ModuleNotFoundError as err:  # a command whose module is not written yet
            if err.name == f"derbench.cli.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    exit_on_sigterm()  # a terminated run still releases its folder
    try:
        set_torch_threads()
        return int(args.func(args) or 0)
    except (DerbenchError, ValueError, OSError, KeyError) as err:
        # Bad input, a bad file or a busy folder: one clear line, no traceback.
        print(f"derbench {args.command}: error: {error_line(err)}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
