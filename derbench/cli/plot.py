"""``derbench plot``: static PNG figures (matplotlib, headless).

    derbench plot episode --task imbalance --attack 0.3 --policy none --compare runs/x --out ep.png
    derbench plot episode --rrd episode.rrd --out ep.png      # from a saved `derbench view`
    derbench plot training runs/adam_ars_s* runs/ars_s* --out training.png

``episode``: the paper's 4-panel figure, one column per episode (same scenario).
``training``: reward curves, mean +- std over the seeds of each algorithm (runs are grouped
by the ``algo`` of their ``config.toml``, or by folder name without a ``_s<seed>`` suffix).
"""

from __future__ import annotations

from derbench.cli.common import add_env_arguments


def register(sub) -> None:
    p = sub.add_parser("plot", help="write PNG figures of an episode or of training runs",
                       description=__doc__)
    kinds = p.add_subparsers(dest="figure", required=True, metavar="FIGURE")

    e = kinds.add_parser("episode", help="the paper's 4-panel episode figure (policies side by side)",
                         description="The paper's 4-panel figure of episodes on one scenario, one "
                                     "column per policy (--policy, then every --compare), or of "
                                     "the episodes of a recording (--rrd).")
    add_env_arguments(e)
    e.add_argument("--compare", action="append", default=[], metavar="POLICY",
                   help="another policy on the same scenario (a column each); repeatable")
    e.add_argument("--label", action="append", default=[], metavar="NAME",
                   help="column titles, in order (default: from the policies)")
    e.add_argument("--rrd", default=None, metavar="FILE",
                   help="plot the episodes saved by 'derbench view' instead of running them")
    e.add_argument("--episode-s", type=int, default=None, metavar="S",
                   help="controlled seconds per episode (default: the benchmark's 700)")
    e.add_argument("--out", default="episode.png", help="PNG to write (default episode.png)")
    e.add_argument("--title", default=None, help="figure title (default: none)")
    e.set_defaults(func=run_episode)

    t = kinds.add_parser("training", help="reward curves, mean +- std over seeds",
                         description="Reward curves, mean +- std over the seeds of each algorithm "
                                     "(runs grouped by --group-by).")
    t.add_argument("runs", nargs="+", metavar="DIR", help="run folders (metrics.csv) or metrics CSV files")
    t.add_argument("--metric", action="append", default=None, metavar="NAME",
                   help="metric to plot, one panel each (default: train/reward and eval/reward)")
    t.add_argument("--group-by", default="algo", choices=("algo", "name", "dir"),
                   help="which runs are seeds of one curve (default: the config's algo)")
    t.add_argument("--out", default="training.png", help="PNG to write (default training.png)")
    t.add_argument("--title", default=None, help="figure title (default: none)")
    t.set_defaults(func=run_training)


def run_episode(args) -> int:
    from derbench.viz.plots import check_png, plot_episode

    check_png(args.out)  # before any simulation
    if args.rrd:
        from derbench.viz.readback import load_traces

        traces = load_traces(args.rrd)
        if not traces:
            raise ValueError(f"{args.rrd} holds no derbench episode")
        for tr, lab in zip(traces, args.label, strict=False):
            tr.label = lab
    else:
        from derbench.cli.common import load_policy_arg
        from derbench.cli.view import policy_label
        from derbench.viz.episode import EpisodeSpec, record_episodes

        if args.attack is not None and not 0.0 <= args.attack <= 0.5:
            raise ValueError(f"--attack must be in [0, 0.5], got {args.attack}")
        specs = [args.policy, *args.compare]
        if args.label and len(args.label) != len(specs):
            raise ValueError(f"--label given {len(args.label)} times for {len(specs)} episodes")
        policies = [load_policy_arg(s, feeder=args.feeder, task=args.task) for s in specs]
        labels = args.label or [policy_label(s) for s in specs]
        overrides = {"episode_s": args.episode_s} if args.episode_s else {}
        traces = record_episodes(
            None, [EpisodeSpec(lab, pol, s) for lab, pol, s in zip(labels, policies, specs, strict=True)],
            feeder=args.feeder, task=args.task, attack_share=args.attack, seed=args.seed,
            scenarios=args.scenarios, backend=args.backend, with_map=False, **overrides,
        )
    print(f"wrote {plot_episode(traces, args.out, title=args.title)}")
    return 0


def run_training(args) -> int:
    from derbench.viz.plots import plot_training

    out = plot_training(args.runs, args.out, metrics=args.metric, group_by=args.group_by, title=args.title)
    print(f"wrote {out}")
    return 0
