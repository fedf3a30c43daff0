"""Scenarios: what is randomised per rollout, drawn reproducibly from one integer seed.

A scenario fixes the attack (type, compromised share), the profile window, load and PV
scaling, the regulator taps and a seed for the randomness inside the episode (the defending
inverters' 0..4 s delays). Training draws all of these at random (model-facts.md: shares
10..50 %, 10 profile start points); evaluation is a fixed set of 8 scenarios, shares
{10, 20, 30, 40} % x 2 profile windows that lie between the training start points, nominal
load and PV, default taps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from derbench.der.attacks import KINDS
from derbench.envs.config import EnvConfig

TASKS = ("oscillation", "imbalance")


@dataclass(frozen=True)
class Scenario:
    attack: str  # "none", "oscillation" or "imbalance"
    share: float  # compromised share p of each inverter's capacity
    profile_start: int  # first profile second (warm-up included)
    load_scale: float
    pv_scale: float
    taps: tuple[int, ...]  # regulator positions, steps from neutral
    seed: int  # randomness inside the episode

    def __post_init__(self):
        if self.attack not in KINDS:
            raise ValueError(f"unknown attack {self.attack!r}; choose from {KINDS}")
        if not 0.0 <= self.share <= 0.5:
            raise ValueError(f"attack share must be in [0, 0.5], got {self.share}")


class ScenarioSampler:
    """Maps a scenario seed to a :class:`Scenario` for one feeder, task and config."""

    def __init__(
        self, *, task: str, config: EnvConfig, profile_length: int, default_taps: tuple[int, ...]
    ):
        if task not in TASKS + ("none",):
            raise ValueError(f"unknown task {task!r}; choose from {TASKS}")
        self.task, self.config = task, config
        self.default_taps = tuple(default_taps)
        span = config.warmup_s + config.episode_s
        if span > profile_length:
            raise ValueError(
                f"warm-up + episode ({span} s) is longer than the profile ({profile_length} s)"
            )
        last = profile_length - span
        self.train_starts = np.linspace(0, last, config.n_train_windows).round().astype(int)
        # Evaluation windows halfway between training windows: never trained on.
        mid = (self.train_starts[:-1] + self.train_starts[1:]) // 2
        self.eval_starts = (mid[len(mid) // 4], mid[(3 * len(mid)) // 4]) if len(mid) >= 2 else (last // 2,) * 2

    def evaluation_set(self) -> list[Scenario]:
        shares = self.config.eval_shares
        return [
            Scenario(self.task, self._share(p), int(start), 1.0, 1.0, self.default_taps, seed=k)
            for k, (start, p) in enumerate((s, p) for s in self.eval_starts for p in shares)
        ]

    def _share(self, p: float) -> float:
        return float(self.config.attack_share) if self.config.attack_share is not None else float(p)

    def __call__(self, seed: int) -> Scenario:
        cfg = self.config
        if cfg.scenarios == "eval":
            evals = self.evaluation_set()
            base = evals[seed % len(evals)]
            return Scenario(**{**base.__dict__, "seed": int(seed)})
        rng = np.random.default_rng(int(seed))
        share = self._share(rng.choice(cfg.train_shares))
        start = int(rng.choice(self.train_starts))
        load_scale = float(rng.uniform(*cfg.load_scale))
        pv_scale = float(rng.uniform(*cfg.pv_scale))
        taps = list(self.default_taps)
        if taps and cfg.tap_range > 0:
            k = int(rng.integers(len(taps)))  # the regulator phase that moves
            taps[k] += int(rng.integers(-cfg.tap_range, cfg.tap_range + 1))
        return Scenario(self.task, share, start, load_scale, pv_scale, tuple(taps), int(seed))
