"""``derbench evaluate``: run episodes with a policy (or none) and write per-episode metrics.

    derbench evaluate --feeder ieee37 --task imbalance --policy none --episodes 8 --out results.json
    derbench evaluate --policy runs/adam_ars_imb --task imbalance --deploy local
    derbench evaluate --policy runs/adam_ars_imb --task imbalance --suite generalisation

runs the episodes as one batch on the fixed evaluation set (or the set --scenarios names),
prints the summary table and writes, with --out, every episode's metrics and the summary
as JSON.
"""

from __future__ import annotations

from derbench.cli.common import (
    EPISODES_MAX,
    add_device_argument,
    add_env_arguments,
    episodes_arg,
    load_policy_arg,
)
from derbench.files import check_writable


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="evaluate a policy (or no defence) on a batch of episodes",
                       description=__doc__)
    add_env_arguments(p)
    p.add_argument("--episodes", type=episodes_arg, default=8,
                   help=f"episodes, run as one batch (1..{EPISODES_MAX}, default 8)")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="write the results as JSON here (default: printed only)")
    p.add_argument("--regulator", default=None, choices=("control", "fixed"),
                   help="the feeder's regulator: time-mode tap control or fixed taps (default: the "
                        "feeder's, 'control' on IEEE 37)")
    p.add_argument("--deploy", default="central", choices=("central", "local"),
                   help="'central' (default): one agent for the feeder; 'local': the same policy run "
                        "on every inverter with the measurements of its nearest three-phase node "
                        "(the project's docs/model.md, 'Deployed agents')")
    p.add_argument("--suite", default=None, metavar="NAME",
                   help="run the named evaluation suite instead ('generalisation': off-grid shares, "
                        "held-out windows, load / PV scaling, re-arming attacks, other start times, "
                        "the other feeders; the project's docs/leaderboard.md), against no defence on the same "
                        "episodes; it sets its own scenarios and episodes")
    add_device_argument(p, what="the env and the policy")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.attack is not None and not 0.0 <= args.attack <= 0.5:
        raise ValueError(f"--attack must be in [0, 0.5], got {args.attack}")
    from derbench.devices import check_device
    from derbench.evaluation import evaluate, format_table

    device = check_device(args.device)
    if args.suite is not None:
        if device.type != "cpu":
            raise ValueError("--suite runs on the CPU (its members build envs of several feeders); drop --device")
        from derbench.cli.suite import run_suite_command

        return run_suite_command(args)
    if args.out:
        check_writable(args.out)  # fail before the work, not after it
    policy = load_policy_arg(args.policy, feeder=args.feeder, task=args.task)
    result = evaluate(
        policy, feeder=args.feeder, task=args.task, attack_share=args.attack,
        episodes=args.episodes, seed=args.seed, scenarios=args.scenarios, backend=args.backend,
        **({} if args.regulator is None else {"regulator": args.regulator}),
        **({} if args.deploy == "central" else {"deploy": args.deploy}),
        device=device,
    )
    result.config["policy"] = args.policy
    print(format_table([(args.policy if len(args.policy) < 24 else "policy", result.summary)]))
    print(f"{args.episodes} episodes in {result.summary['wall_s']:.1f} s; "
          f"converged: {result.summary['converged']}")
    if args.out:
        print(f"wrote {result.save(args.out)}")
    return 0
