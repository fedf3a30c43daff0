"""``derbench evaluate``: run episodes with a policy (or none) and write per-episode metrics."""

from __future__ import annotations

import argparse
from pathlib import Path

from derbench.evaluation import evaluate, format_table


def add_env_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by the commands that run episodes."""
    p.add_argument("--feeder", default="ieee37", help="feeder name (default: ieee37)")
    p.add_argument("--task", default="imbalance", choices=("oscillation", "imbalance", "none"))
    p.add_argument("--attack", type=float, default=None, metavar="P",
                   help="compromised share in [0, 0.5] (default: the evaluation set's 10-40 %%)")
    p.add_argument("--policy", default="none",
                   help="'none' (default curves) or a trained policy file / run directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--backend", default="opendss", choices=("opendss", "torch"))
    p.add_argument("--scenarios", default="eval", choices=("eval", "train"),
                   help="fixed evaluation set (default) or random training-like scenarios")


def load_policy_arg(spec: str, *, feeder: str, task: str):
    """``'none'`` -> None, else the deterministic policy saved at ``spec`` (file or run dir)."""
    if spec == "none":
        return None
    path = Path(spec)
    if path.is_dir():
        path = path / "policy.pt"  # a run directory written by `derbench train`
    if not path.exists():
        raise FileNotFoundError(f"policy {spec!r} does not exist")
    from derbench.algos import load_policy

    policy, _meta = load_policy(path, expect_obs_dim=9, expect_task=task, expect_feeder=feeder)
    return policy


def register(sub) -> None:
    p = sub.add_parser("evaluate", help="evaluate a policy (or no defence) on a batch of episodes")
    add_env_arguments(p)
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.attack is not None and not 0.0 <= args.attack <= 0.5:
        raise ValueError(f"--attack must be in [0, 0.5], got {args.attack}")
    if args.out:
        _check_writable(Path(args.out))
    policy = load_policy_arg(args.policy, feeder=args.feeder, task=args.task)
    result = evaluate(
        policy, feeder=args.feeder, task=args.task, attack_share=args.attack,
        episodes=args.episodes, seed=args.seed, scenarios=args.scenarios, backend=args.backend,
    )
    result.config["policy"] = args.policy
    print(format_table([(args.policy if len(args.policy) < 24 else "policy", result.summary)]))
    print(f"{args.episodes} episodes in {result.summary['wall_s']:.1f} s; "
          f"converged: {result.summary['converged']}")
    if args.out:
        print(f"wrote {result.save(args.out)}")
    return 0


def _check_writable(path: Path) -> None:
    """Fail before the work, not after it, when ``path`` cannot be written."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        probe = path.parent / f".{path.name}.probe"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise PermissionError(f"cannot write {path}: {err}") from err
