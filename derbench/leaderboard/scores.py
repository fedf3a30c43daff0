"""What the leaderboard measures of a policy: the fixed evaluation set and the suites beside it.

Every evaluation takes the feeder, task, backend and env fields (regulator, attack share) from
the run's config, so a policy and the no-defence baseline of that config see the same episodes.
"""

from __future__ import annotations

from derbench.algos.config import TrainConfig
from derbench.evaluation import evaluate

__all__ = [
    "EVAL_SEED",
    "GEN_EPISODES",
    "GEN_SEED",
    "METRIC_KEYS",
    "SUITES",
    "no_defense",
    "scores",
    "suite_summaries",
]

EVAL_SEED = 1000
"""``evaluate(seed=...)`` of the final evaluations: scenario seeds 8000..8007, never drawn in
training (random 'train' scenarios) nor by the trainer's curve evaluation (seeds 0..7)."""
GEN_SEED = 2000
"""``evaluate(seed=...)`` of the generalisation suite: 16 fresh training-like scenarios (random
window, load, PV, regulator) at the shares 25 / 35 / 45 % that the evaluation set does not
hold; scenario seeds 32000..32015, never drawn in training."""
GEN_EPISODES = 16
METRIC_KEYS = (
    "vo_attack_max", "vo_attack_mean", "vo_steady_max", "vo_steady_mean",
    "vi_attack_max", "vi_attack_mean", "vi_steady_max", "vi_steady_mean",
)
SUITES = ("share30", "generalisation")
"""Evaluations beside the fixed set: 'share30' (its 8 scenarios, every share 30 %, the
paper's figures) and 'generalisation' (see :data:`GEN_SEED`)."""


def scores(policy, cfg: TrainConfig, *, eval_seed: int = EVAL_SEED) -> dict:
    """``policy`` (None: no defence) on the 8 evaluation episodes of ``eval_seed``: its summary,
    with the :data:`SUITES` summaries under ``"suites"``."""
    out = _summary(evaluate(
        policy, feeder=cfg.feeder, task=cfg.task, episodes=8, seed=eval_seed,
        backend=cfg.backend, **cfg.env_overrides(),
    ))
    out["suites"] = suite_summaries(policy, cfg, eval_seed=eval_seed)
    return out


def no_defense(cfg: TrainConfig, *, eval_seed: int = EVAL_SEED) -> dict:
    """The no-defence baseline of ``cfg``'s runs: :func:`scores` of no policy."""
    return scores(None, cfg, eval_seed=eval_seed)


def suite_summaries(policy, cfg: TrainConfig, *, eval_seed: int) -> dict:
    """``policy`` (None: no defence) on every suite of :data:`SUITES`; each suite sets its own
    attack shares, so of the config's env fields only the regulator applies."""
    common = dict(feeder=cfg.feeder, task=cfg.task, backend=cfg.backend)
    if "regulator" in cfg.env:
        common["regulator"] = cfg.env["regulator"]
    return {
        "share30": _summary(evaluate(policy, episodes=8, seed=eval_seed, attack_share=0.3, **common)),
        "generalisation": _summary(evaluate(
            policy, episodes=GEN_EPISODES, seed=GEN_SEED, scenarios="generalisation", **common
        )),
    }


def _summary(result) -> dict:
    keep = ("reward", "reward_std", *METRIC_KEYS, *(f"{k}_std" for k in METRIC_KEYS))
    # a metric no episode has a value for (every row failed) stays None (strict JSON null)
    out = {k: None if result.summary[k] is None else float(result.summary[k]) for k in keep}
    out["converged"] = bool(result.summary["converged"])
    out["episodes"] = int(result.summary["episodes"])
    return out
