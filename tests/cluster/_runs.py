"""A tiny paper Adam-ARS run and how to compare two runs' files bit for bit."""

import csv

import torch

from derbench.algos.config import apply_overrides, paper_config


def tiny(task: str = "oscillation", **fields):
    """Paper Adam-ARS, 2 directions (4 members), 2 epochs, evaluated at the end; 300 s
    episodes with the attack from 100 s (the limit cycle runs for most of each episode)."""
    cfg = paper_config("adam-ars", task)
    return apply_overrides(cfg, {"epochs": 2, "directions": 2, "top_directions": 1,
                                 "eval_every": 2, "eval_episodes": 2, "env.episode_s": 300,
                                 "env.attack_start_s": 100, **fields})


def results(folder):
    """metrics.csv without its wall-time column, and policy.pt's tensors."""
    with open(folder / "metrics.csv") as f:
        rows = [{k: v for k, v in row.items() if k != "time/epoch_s"} for row in csv.DictReader(f)]
    saved = torch.load(folder / "policy.pt", weights_only=False)
    return rows, saved["state_dict"]


def same(a, b) -> bool:
    return a[0] == b[0] and a[1].keys() == b[1].keys() and all(
        torch.equal(a[1][k], b[1][k]) for k in a[1]
    )
