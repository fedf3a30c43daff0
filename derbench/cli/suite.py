"""``derbench evaluate --suite NAME``: a policy and no defence on a named suite (derbench.suites)."""

from __future__ import annotations

from derbench.cli.common import load_policy_arg
from derbench.envs.engine import resolve
from derbench.errors import DerbenchError
from derbench.files import check_writable, write_json_atomic
from derbench.suites import SUITE_NAMES, compare, format_suite, run_suite, summaries


def run_suite_command(args) -> int:
    if args.suite not in SUITE_NAMES:
        raise DerbenchError(f"unknown suite {args.suite!r}; known suites: {', '.join(SUITE_NAMES)}")
    if args.task == "none":
        raise DerbenchError(f"--suite {args.suite} needs an attack task (--task oscillation or imbalance)")
    clash = [opt for opt, given in (("--attack", args.attack is not None),
                                    ("--scenarios", args.scenarios != "eval"),
                                    ("--episodes", args.episodes != 8)) if given]
    if clash:
        raise DerbenchError(f"--suite sets its own scenarios and episodes: drop {', '.join(clash)}")
    if args.out:
        check_writable(args.out)  # fail before the work, not after it
    policy = load_policy_arg(args.policy, feeder=args.feeder, task=args.task)
    env = {} if args.regulator is None else {"regulator": args.regulator}
    if getattr(args, "deploy", "central") != "central":  # every member runs the deployed mode
        env["deploy"] = args.deploy
    args.backend = resolve(args.backend)  # (printed and stored by its concrete name)
    common = dict(feeder=args.feeder, task=args.task, seed=args.seed, backend=args.backend, env=env)
    ran = run_suite(policy, args.suite, **common)
    base = run_suite(None, args.suite, **common) if policy is not None else ran
    label = args.policy if len(args.policy) < 24 else "policy"
    print(format_suite(ran, base, label))
    wall = ran["wall_s"] + (base["wall_s"] if base is not ran else 0.0)
    print(f"{args.suite} suite on {args.feeder} ({args.backend}): {wall:.1f} s")
    if args.out:
        scored = compare(summaries(ran), summaries(base), args.task)
        data = {"suite": args.suite, "policy": args.policy, "feeder": args.feeder, "task": args.task,
                "seed": args.seed, "backend": args.backend, "env": env, "metric": scored["metric"],
                "score_pct": scored["score_pct"], "wall_s": wall, "members": {
                    name: {**scored["members"][name], "description": mem["description"],
                           "episodes": mem["episodes"], "policy_summary": mem["summary"],
                           "none_summary": base["members"][name]["summary"]}
                    for name, mem in ran["members"].items()}}
        print(f"wrote {write_json_atomic(args.out, data)}")
    return 0
