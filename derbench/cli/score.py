"""``derbench score``: any agent on a protocol task's fixed split, written as a scorecard
(derbench.protocol, docs/protocol.md)."""

from __future__ import annotations

import sys

from derbench.cli.common import add_device_argument, episodes_arg, reps_arg, seed_arg


def register(sub) -> None:
    p = sub.add_parser(
        "score", help="score an agent on a protocol task's held-out split (the project's docs/protocol.md)",
        description="Run an agent (a derbench run folder or policy.pt, a saved TensorDictModule, an "
                    "SB3 model zip or a module:function callable) on a protocol task's fixed split on "
                    "the reference engine, and write its scorecard: the primary score with its "
                    "interval, the KPIs, and what it was computed from (the project's docs/protocol.md).")
    p.add_argument("--task", default=None, metavar="ID",
                   help="protocol task id, e.g. ieee37-imbalance-v1 (derbench.protocol.TASKS)")
    p.add_argument("--policy", action="append", default=None, metavar="SPEC",
                   help="the agent: a run folder or policy.pt, a saved TensorDictModule (.pt), an SB3 "
                        "model (.zip; sb3:ALGO:FILE forces the algorithm), module:function, or 'none'; "
                        "repeat it for several runs (seeds) of one agent")
    p.add_argument("--out", default=None, metavar="FILE", help="write the scorecard (JSON) here")
    p.add_argument("--split", default="test", help="test (default) or validation")
    p.add_argument("--backend", default="opendss",
                   help="power-flow engine (default: opendss, the reference every score is comparable on)")
    p.add_argument("--episodes", type=episodes_arg, default=None, metavar="N",
                   help="only the split's first N episodes (a smoke run; the scorecard says so)")
    p.add_argument("--seed", type=seed_arg, default=0, help="seed of the bootstrap CIs (default 0)")
    p.add_argument("--reps", type=reps_arg, default=2000, help="bootstrap replications (default 2000)")
    p.add_argument("--check", default=None, metavar="CARD",
                   help="verify a scorecard instead (schema version and its sha256) and print its score")
    add_device_argument(p, what="the env and the agent")
    p.set_defaults(func=run)


def run(args) -> int:
    from derbench.errors import DerbenchError

    if args.check is not None:
        from derbench.protocol import load_scorecard

        card = load_scorecard(args.check)
        s = card["score"]
        ci = "" if s["ci"] is None else f", 95 % CI [{s['ci'][0]:.3f}, {s['ci'][1]:.3f}]"
        print(f"{args.check}: {card['task']['id']} {card['split']['name']}, {len(s['runs'])} run(s): "
              f"IQM {s['iqm']:.3f}{ci} (schema {card['schema_version']}, sha256 ok)")
        return 0
    missing = [o for o, v in (("--task", args.task), ("--policy", args.policy), ("--out", args.out)) if not v]
    if missing:
        raise DerbenchError(f"{', '.join(missing)} {'is' if len(missing) == 1 else 'are'} required (or --check CARD)")
    from derbench.devices import check_device
    from derbench.protocol import score

    card = score(args.task, args.policy, split=args.split, backend=args.backend, episodes=args.episodes,
                 out=args.out, device=check_device(args.device), bootstrap_seed=args.seed, reps=args.reps,
                 log=lambda m: print(m, file=sys.stderr))
    s = card["score"]
    runs = ", ".join(f"{v:.3f}" for v in s["runs"])
    ci = "" if s["ci"] is None else f", 95 % CI [{s['ci'][0]:.3f}, {s['ci'][1]:.3f}]"
    print(f"{card['task']['id']} {card['split']['name']} ({card['split']['episodes']} episodes, "
          f"{card['engine']}): score {runs}; IQM {s['iqm']:.3f}{ci}")
    if not card["protocol_score"]:
        print("(not a protocol score: a prefix of the split, or another engine)")
    print(f"wrote {args.out}")
    return 0
