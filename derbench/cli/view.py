"""``derbench view``: stream evaluation episodes to the rerun viewer or an .rrd file.

    derbench view --task imbalance --attack 0.3 --policy runs/adam_ars_imb --compare none \\
        --save episode.rrd

runs the policy and every ``--compare`` policy on the same scenario (one batched env) and
streams each to its own entity root, one sample per simulated second on ``sim_time``.
Destinations: ``--save FILE`` (default ``episode.rrd`` when nothing else is chosen),
``--spawn`` (start a viewer) or ``--connect ADDR`` (a running viewer); ``--save`` can be
combined with the other two. A viewer that cannot be reached falls back to the file.
"""

from __future__ import annotations

from pathlib import Path

from derbench.cli.common import add_env_arguments, load_policy_arg


def register(sub) -> None:
    p = sub.add_parser("view", help="stream episodes (policy vs others on one scenario) to rerun",
                       description=__doc__)
    add_env_arguments(p)
    p.add_argument("--compare", action="append", default=[], metavar="POLICY",
                   help="another policy ('none' or a file / run dir) on the same scenario; repeatable")
    p.add_argument("--label", action="append", default=[], metavar="NAME",
                   help="entity-root label per episode, in order (--policy first, then --compare; "
                        "default: from the policies)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--spawn", action="store_true", help="start a rerun viewer and stream to it")
    where.add_argument("--connect", metavar="ADDR", default=None,
                       help="stream to a running viewer (host:port or rerun+http://host:port/proxy; "
                            "default: none)")
    p.add_argument("--save", metavar="FILE", default=None,
                   help="write the recording to FILE (.rrd); default episode.rrd without --spawn/--connect")
    p.add_argument("--no-map", action="store_true", help="leave the feeder map out (time series only)")
    p.add_argument("--episode-s", type=int, default=None, metavar="S",
                   help="controlled seconds per episode (default: the benchmark's 700)")
    p.set_defaults(func=run)


def policy_label(spec: str) -> str:
    if spec == "none":
        return "no defence"
    path = Path(spec)
    return (path.parent.name if path.name == "policy.pt" else path.stem if path.is_file() else path.name) or spec


def run(args) -> int:
    from derbench.evaluation import format_table
    from derbench.files import check_writable
    from derbench.viz.view import view_episodes

    if args.attack is not None and not 0.0 <= args.attack <= 0.5:
        raise ValueError(f"--attack must be in [0, 0.5], got {args.attack}")
    specs = [args.policy, *args.compare]
    if args.label and len(args.label) != len(specs):
        raise ValueError(f"--label given {len(args.label)} times for {len(specs)} episodes")
    if args.save:
        check_writable(args.save)  # fail before the work, not after it
    policies = [load_policy_arg(s, feeder=args.feeder, task=args.task) for s in specs]
    labels = args.label or [policy_label(s) for s in specs]
    overrides = {"episode_s": args.episode_s} if args.episode_s else {}
    res = view_episodes(
        list(zip(labels, policies, specs, strict=True)), feeder=args.feeder, task=args.task,
        attack_share=args.attack, seed=args.seed, scenarios=args.scenarios, backend=args.backend,
        save=args.save, spawn=args.spawn, connect=args.connect, with_map=not args.no_map, **overrides,
    )
    print(format_table([(tr.label, tr.metrics) for tr in res.traces]))
    tr = res.traces[0]
    sc = tr.scenario
    attack = ("no attack" if sc.get("attack") == "none" else
              f"{sc.get('attack')} attack on {100 * sc.get('share', 0):.0f} % of every inverter")
    print(f"scenario: {attack}, seed {sc.get('seed')}; {len(res.traces)} episode(s) of {tr.episode_s} s in "
          f"{tr.metrics.get('wall_s', float('nan')):.1f} s (logging {tr.metrics.get('log_s', float('nan')):.2f} s)")
    if res.live:
        print(f"streamed to the viewer at {res.live}")
    if res.file:  # the notes (printed as warnings) say why when it is a fallback
        print(f"wrote {res.file}" + (" (fallback: see the warning above)" if res.notes else ""))
    return 0
