"""Options and helpers shared by the sub-commands that run episodes."""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def set_torch_threads() -> int:
    """One torch intra-op thread unless ``$DERBENCH_THREADS`` says otherwise.

    The per-second tensors are small: extra threads only add spinning, and on a loaded 2-core
    machine they slowed episodes ~7x (docs/performance.md).
    """
    import torch

    raw = os.environ.get("DERBENCH_THREADS", "1")
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(f"DERBENCH_THREADS must be a positive integer, got {raw!r}") from None
    if n < 1:
        raise ValueError(f"DERBENCH_THREADS must be a positive integer, got {raw!r}")
    torch.set_num_threads(n)
    return n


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
    if path.is_dir():  # a run directory written by `derbench train`
        path = path / "policy.pt"
        if not path.is_file():
            raise FileNotFoundError(f"policy folder {spec!r} holds no policy.pt")
    if not path.exists():
        raise FileNotFoundError(f"policy {spec!r} does not exist")
    from derbench.algos import load_policy

    policy, _meta = load_policy(path, expect_obs_dim=9, expect_task=task, expect_feeder=feeder)
    return policy
