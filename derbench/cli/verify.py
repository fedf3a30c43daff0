"""``derbench verify DIR``: check a run folder, a leaderboard folder or a scorecard
(:mod:`derbench.verify`); one summary line when it is good, one line per bad file when not."""

from __future__ import annotations

import sys


def register(sub) -> None:
    p = sub.add_parser(
        "verify", help="check that a run folder, leaderboard folder or scorecard is what was written",
        description="Check a run folder (its manifest.json's sha256 digests, checkpoint, policy, config, "
                    "metrics and record), a leaderboard folder (its tables and every runs/* cell) or a "
                    "scorecard (its sha256). Exit 0 with one line when it is good; 1 with one line per "
                    "bad file otherwise.")
    p.add_argument("target", metavar="DIR", help="a run folder, a leaderboard folder or a scorecard file")
    p.add_argument("--rescore", action="store_true",
                   help="also score every cell's policy again and compare with its record.json (slow: "
                        "the leaderboard's evaluation of each cell)")
    p.set_defaults(func=run)


def run(args) -> int:
    from derbench.verify import verify

    report = verify(args.target, rescore=args.rescore)
    for note in report.notes:
        print(f"note: {note}")
    if report.bad:
        for path, problem in report.bad.items():
            print(f"{path}: {problem}", file=sys.stderr)
        return 1
    print(f"{args.target}: {report.kind} ok ({report.files} file(s) verified)")
    return 0
