"""Scenarios: what is randomised per rollout, drawn reproducibly from one integer seed.

A scenario fixes the attack (type, compromised share), the profile window, load and PV
scaling, the regulator (with tap control: the phase its control senses, PyCIGAR's three
regulator circuits; with fixed taps: their positions) and a seed for the randomness inside
the episode (the defending inverters' 0..4 s delays). Training draws all of these at random (model-facts.md: shares
10..50 %, 10 profile start points); evaluation is a fixed set of 8 scenarios, shares
{10, 20, 30, 40} % x 2 profile windows, nominal load and PV, default taps (controlled
regulator: sensing phase a, PyCIGAR's evaluation circuit).

Profile windows (``EnvConfig.windows``): PyCIGAR's (``pycigar/utils/attack_generator.py``)
train on starts ``linspace(100, 11000, 10)`` and evaluate at 100 and 11000 s, i.e. on two of
the training windows; 'spread' spreads the training starts over the whole profile. The
'heldout' set keeps the evaluation shares at two windows halfway between training starts,
which no training draw uses; 'generalisation' draws training-like scenarios at shares the
evaluation set does not hold (25, 35, 45 %).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from derbench.envs.config import EnvConfig

TASKS = ("oscillation", "imbalance")
PYCIGAR_FIRST_START, PYCIGAR_LAST_START = 100, 11000  # profile seconds, warm-up included


@dataclass(frozen=True)
class Scenario:
    attack: str  # "none", "oscillation" or "imbalance"
    share: float  # compromised share p of each inverter's capacity
    profile_start: int  # first profile second (warm-up included)
    load_scale: float
    pv_scale: float
    taps: tuple[int, ...]  # regulator positions at reset, steps from neutral
    seed: int  # randomness inside the episode
    regulator_phase: int = 0  # controlled regulator: which of its phases the control senses

    def __post_init__(self):
        # (torch: imported here, not with the module, which the CLI's parser reads)
        from derbench.der.attacks import KINDS

        if self.attack not in KINDS:
            raise ValueError(f"unknown attack {self.attack!r}; choose from {KINDS}")
        if not 0.0 <= self.share <= 0.5:
            raise ValueError(f"attack share must be in [0, 0.5], got {self.share}")


class ScenarioSampler:
    """Maps a scenario seed to a :class:`Scenario` for one feeder, task and config."""

    def __init__(
        self, *, task: str, config: EnvConfig, profile_length: int, default_taps: tuple[int, ...],
        regulator_phases: int = 0,
    ):
        if task not in TASKS + ("none",):
            raise ValueError(f"unknown task {task!r}; choose from {TASKS}")
        self.task, self.config = task, config
        self.default_taps = tuple(default_taps)
        self.regulator_phases = int(regulator_phases)  # 0: fixed taps; else the control's phases
        span = config.warmup_s + config.episode_s
        if span > profile_length:
            raise ValueError(
                f"warm-up + episode ({span} s) is longer than the profile ({profile_length} s)"
            )
        last = profile_length - span
        # PyCIGAR's windows need a profile reaching 11000 s + the episode; a shorter one spreads.
        pycigar = config.windows == "pycigar" and last >= PYCIGAR_LAST_START
        first, final = (PYCIGAR_FIRST_START, PYCIGAR_LAST_START) if pycigar else (0, last)
        self.train_starts = np.linspace(first, final, config.n_train_windows).round().astype(int)
        # Held-out windows halfway between training windows: never trained on.
        mid = (self.train_starts[:-1] + self.train_starts[1:]) // 2
        self.heldout_starts = (
            (int(mid[len(mid) // 4]), int(mid[(3 * len(mid)) // 4])) if len(mid) >= 2 else (last // 2,) * 2
        )
        self.eval_starts = (first, final) if pycigar else self.heldout_starts

    def evaluation_set(self, *, heldout: bool = False) -> list[Scenario]:
        """The 8 fixed scenarios: shares x 2 windows (PyCIGAR's, or the held-out ones), at the
        load and PV scaling ``eval_load_scale`` / ``eval_pv_scale`` (nominal: 1)."""
        shares = self.config.eval_shares
        starts = self.heldout_starts if heldout else self.eval_starts
        load, pv = float(self.config.eval_load_scale), float(self.config.eval_pv_scale)
        return [
            Scenario(self.task, self._share(p), int(start), load, pv, self.default_taps, seed=k)
            for k, (start, p) in enumerate((s, p) for s in starts for p in shares)
        ]

    def _share(self, p: float) -> float:
        return float(self.config.attack_share) if self.config.attack_share is not None else float(p)

    def __call__(self, seed: int) -> Scenario:
        cfg = self.config
        if cfg.scenarios in ("eval", "heldout"):
            evals = self.evaluation_set(heldout=cfg.scenarios == "heldout")
            base = evals[seed % len(evals)]
            return Scenario(**{**base.__dict__, "seed": int(seed)})
        rng = np.random.default_rng(int(seed))
        shares = cfg.generalisation_shares if cfg.scenarios == "generalisation" else cfg.train_shares
        share = self._share(rng.choice(shares))
        start = int(rng.choice(self.train_starts))
        load_scale = float(rng.uniform(*cfg.load_scale))
        pv_scale = float(rng.uniform(*cfg.pv_scale))
        taps = list(self.default_taps)
        phase = 0
        if self.regulator_phases:  # PyCIGAR draws one of its three regulator circuits
            phase = int(rng.integers(self.regulator_phases))
        elif taps and cfg.tap_range > 0:
            k = int(rng.integers(len(taps)))  # the regulator phase that moves
            taps[k] += int(rng.integers(-cfg.tap_range, cfg.tap_range + 1))
        return Scenario(self.task, share, start, load_scale, pv_scale, tuple(taps), int(seed), phase)
