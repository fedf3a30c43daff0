"""``derbench board``: the protocol leaderboard (derbench.protocol.board, docs/leaderboard.md).

    derbench board --out runs/board --seeds 10                  # train, score, tabulate
    derbench score --task ieee37-imbalance-v1 --policy my.zip --out runs/board/cards/my-agent_ieee37-imbalance-v1.json
    derbench board --out runs/board --render-only               # your card beside derbench's rows
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    # torch-free: --help stays light
    from derbench.leaderboard.budgets import BUDGETS, DEFAULT_BUDGET

    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="the board's folder")
    p.add_argument("--task", action="append", default=None, metavar="ID",
                   help="a protocol task id (repeatable; default: both IEEE 37 tasks)")
    p.add_argument("--algo", action="append", default=None,
                   help="an algorithm of the registry (repeatable; default: all)")
    p.add_argument("--seeds", type=int, default=10, help="runs per algorithm: seeds 0..N-1 (default 10)")
    p.add_argument("--budget", default=DEFAULT_BUDGET, choices=tuple(BUDGETS),
                   help=f"the leaderboard budget the runs train for (default {DEFAULT_BUDGET}; tiny: IEEE 8500's)")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--train-only", action="store_true", help="train the runs, score nothing")
    what.add_argument("--render-only", action="store_true",
                      help="only tabulate the cards already in DIR/cards (yours included)")
    what.add_argument("--references-only", action="store_true",
                      help="only no defence and the reference rows")
    p.add_argument("--no-references", action="store_true", help="skip the reference rows")


def register(sub) -> None:
    p = sub.add_parser(
        "board", help="train, score and tabulate the protocol leaderboard (IQM [95 %% CI] per task)",
        description="Train every algorithm's runs (seeds 0..N-1) on the default engine, score each "
                    "algorithm's runs, no defence and the reference rows on each task's test split on "
                    "the reference engine, and write leaderboard.md / .csv / .html and the figures. "
                    "Finished runs and cards are reused; any scorecard in DIR/cards is a row.")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from derbench.protocol.board import run as run_board

    return run_board(args, log=lambda m: print(m, file=sys.stderr, flush=True))
