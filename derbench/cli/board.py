"""``derbench board``: the protocol leaderboard (derbench.protocol.board, docs/leaderboard.md).

    derbench board --out runs/board --seeds 10                  # train, score, tabulate
    derbench score --task ieee37-imbalance-v1 --policy my.zip --out runs/board/cards/my-agent_ieee37-imbalance-v1.json
    derbench board --out runs/board --render-only               # your card beside derbench's rows
"""

from __future__ import annotations

import sys


def register(sub) -> None:
    from derbench.protocol.board import add_arguments

    p = sub.add_parser(
        "board", help="train, score and tabulate the protocol leaderboard (IQM [95 % CI] per task)",
        description="Train every algorithm's runs (seeds 0..N-1) on the default engine, score each "
                    "algorithm's runs, no defence and the reference rows on each task's test split on "
                    "the reference engine, and write leaderboard.md / .csv / .html and the figures. "
                    "Finished runs and cards are reused; any scorecard in DIR/cards is a row.")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from derbench.protocol.board import run as run_board

    return run_board(args, log=lambda m: print(m, file=sys.stderr, flush=True))
