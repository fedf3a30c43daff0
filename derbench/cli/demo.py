"""``derbench demo``: the README's main job on the embedded default (IEEE 37).

1. trains Adam-ARS (the paper's config for the task, a small number of epochs);
2. evaluates it and no defence on the fixed 8-scenario evaluation set, prints the comparison;
3. records one attacked episode of both on the same scenario to ``OUT/episode.rrd`` (rerun)
   and draws it to ``OUT/episode.png``.

Everything lands in ``OUT`` (default ``demo/``): ``run/`` (the training run), ``results.json``,
``episode.rrd``, ``episode.png``.
"""

from __future__ import annotations

import time
from pathlib import Path

from derbench.algos.config import TASKS
from derbench.cli.common import epochs_arg, feeder_arg, seed_arg
from derbench.files import check_writable, write_json_atomic

DEFAULT_EPOCHS = {"oscillation": 30, "imbalance": 15}


def register(sub) -> None:
    p = sub.add_parser("demo", help="train Adam-ARS briefly on IEEE 37 and compare it with no defence",
                       description=__doc__)
    p.add_argument("--task", default="oscillation", choices=TASKS, help="the attack to defend against")
    p.add_argument("--feeder", type=feeder_arg, default="ieee37", help="feeder name, any case")
    p.add_argument("--epochs", type=epochs_arg, default=None,
                   help=f"training epochs (default {DEFAULT_EPOCHS['oscillation']} for oscillation, "
                        f"{DEFAULT_EPOCHS['imbalance']} for imbalance)")
    p.add_argument("--seed", type=seed_arg, default=0, help="training seed")
    p.add_argument("--eval-seed", type=seed_arg, default=1000, help="evaluation seed (not used in training)")
    p.add_argument("--attack", type=float, default=0.3, help="attacked share of the recorded episode")
    p.add_argument("--out", type=Path, default=Path("demo"), help="output folder")
    p.add_argument("--force", action="store_true",
                   help="retrain OUT/run when it holds results of another kind; take over a stale lock")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from derbench.algos import load_policy, paper_config, train
    from derbench.algos.config import apply_overrides
    from derbench.algos.resume import run_status
    from derbench.evaluation import evaluate, format_table
    from derbench.viz import plot_episode, view_episodes

    out: Path = args.out
    for name in ("results.json", "episode.rrd", "episode.png"):
        check_writable(out / name)
    epochs = args.epochs or DEFAULT_EPOCHS[args.task]
    t0 = time.perf_counter()

    cfg = apply_overrides(
        paper_config("adam-ars", args.task),
        {"feeder": args.feeder, "epochs": epochs, "seed": args.seed, "eval_every": epochs},
    ).resolved()  # the fastest engine present, by name
    print(f"[1/3] training Adam-ARS on {args.feeder} / {args.task} for {epochs} epochs "
          f"({cfg.directions} directions, {2 * cfg.directions} episodes per epoch, {cfg.backend} engine)")
    run_dir = out / "run"
    # this run's checkpoint continues; another run is refused, or retrained over with --force
    resume = run_status(run_dir, cfg, force=args.force).kind != "new"
    train(cfg, out_dir=run_dir, resume=resume, force=args.force, progress=not args.no_progress)
    policy, _ = load_policy(run_dir / "policy.pt", expect_obs_dim=9, expect_task=args.task,
                            expect_feeder=args.feeder)
    t_train = time.perf_counter() - t0

    print("[2/3] evaluating on the 8-scenario evaluation set (shares 10-40 %, 2 profile windows)")
    common = dict(feeder=args.feeder, task=args.task, episodes=8, seed=args.eval_seed, backend=cfg.backend)
    none = evaluate(None, **common)
    trained = evaluate(policy, **common)
    print(format_table([("no defence", none.summary), ("Adam-ARS", trained.summary)]))
    key = "vo_attack_mean" if args.task == "oscillation" else "vi_attack_max"
    cut = 1.0 - trained.summary[key] / none.summary[key]
    print(f"{key}: {none.summary[key]:.4f} (no defence) -> {trained.summary[key]:.4f} (Adam-ARS), "
          f"{100 * cut:.0f} % lower" if cut > 0 else f"{key}: Adam-ARS did not lower it ({100 * cut:.0f} %)")

    write_json_atomic(out / "results.json", {  # before the figures: nothing computed is lost
        "task": args.task, "feeder": args.feeder, "epochs": epochs, "train_seed": args.seed,
        "eval_seed": args.eval_seed, "train_wall_s": t_train, "engine": cfg.backend,
        "no_defence": none.summary, "adam_ars": trained.summary,
    })
    print(f"[3/3] recording one {args.task} episode at a {args.attack:.0%} attack, both policies")
    res = view_episodes([("no defence", None), ("Adam-ARS", policy)], feeder=args.feeder, task=args.task,
                        attack_share=args.attack, seed=args.eval_seed, save=out / "episode.rrd",
                        backend=cfg.backend)
    png = plot_episode(res.traces, out / "episode.png",
                       title=f"{args.feeder.upper()}, {args.task} attack at {args.attack:.0%}")
    print(f"\nwrote {out / 'results.json'}, {png} and {res.file}")
    print(f"open the recording with:  rerun {res.file}")
    print(f"total {time.perf_counter() - t0:.0f} s (training {t_train:.0f} s)")
    return 0

