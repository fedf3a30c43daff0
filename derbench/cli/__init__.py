"""The ``derbench`` command line: one module per sub-command, registered here."""

from __future__ import annotations

import argparse
import importlib
import sys

from derbench import interrupts
from derbench.cli.common import OneLineParser, error_line, interrupted_line, set_torch_threads
from derbench.errors import DerbenchError

# Each module defines ``register(subparsers)`` adding its parser with ``set_defaults(func=...)``.
COMMANDS = ("evaluate", "train", "leaderboard", "score", "board", "view", "plot", "demo", "info", "verify")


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
    argv = sys.argv[1:] if argv is None else list(argv)
    previous = interrupts.install()  # Ctrl-C / SIGTERM: the current write ends, then one line
    args = None
    try:
        args = build_parser().parse_args(argv)
        set_torch_threads()
        return int(args.func(args) or 0)
    except (DerbenchError, ValueError, OSError, KeyError) as err:
        # Bad input, a bad file or a busy folder: one clear line, no traceback.
        print(f"derbench {getattr(args, 'command', '')}: error: {error_line(err)}", file=sys.stderr)
        return 2
    except interrupts.Interrupted as err:  # the run folder's lock is released by now
        if args is not None:  # (else stopped while the parser was being built)
            print(interrupted_line(args, argv, err), file=sys.stderr)
        return err.exit_code
    finally:
        interrupts.restore(previous)  # (main called in-process, e.g. by a test)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
