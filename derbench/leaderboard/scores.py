"""What the leaderboard measures of a policy: the fixed evaluation set and the suites beside it.

Every evaluation takes the feeder, task and env fields (regulator, attack share) from the run's
config, so a policy and the no-defence baseline of that config see the same episodes; all of
them run on the reference engine (``opendss``), whatever engine trained the policy, so rows stay
comparable.
"""

from __future__ import annotations

from derbench.algos.config import TrainConfig
from derbench.envs.engine import REFERENCE

__all__ = [
    "EVAL_SEED",
    "GEN_EPISODES",
    "GEN_SEED",
    "FLAT_SUITES",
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
"""``evaluate(seed=...)`` of the 'fresh' suite (called 'generalisation' before issue 13): 16
fresh training-like scenarios (random window, load, PV, regulator) at the shares 25 / 35 / 45 %
that the evaluation set does not hold; scenario seeds 32000..32015, never drawn in training."""
GEN_EPISODES = 16
METRIC_KEYS = (
    "vo_attack_max", "vo_attack_mean", "vo_steady_max", "vo_steady_mean",
    "vi_attack_max", "vi_attack_mean", "vi_steady_max", "vi_steady_mean",
)
SUITES = ("share30", "fresh", "generalisation")
"""Evaluations beside the fixed set: 'share30' (its 8 scenarios, every share 30 %, the
paper's figures), 'fresh' (see :data:`GEN_SEED`) and the named suite 'generalisation'
(:mod:`derbench.suites`, at ``seed=eval_seed``; stored as ``{"members": {member: summary}}``)."""
FLAT_SUITES = ("share30", "fresh")
"""The suites stored as one summary (the others: one summary per member)."""


def scores(policy, cfg: TrainConfig, *, eval_seed: int = EVAL_SEED, backend: str = REFERENCE) -> dict:
    """``policy`` (None: no defence) on the 8 evaluation episodes of ``eval_seed``: its summary,
    with the :data:`SUITES` summaries under ``"suites"``; simulated on the engine ``backend``."""
    from derbench.evaluation import evaluate  # (torch: not when the CLI's parser reads EVAL_SEED)

    out = _summary(evaluate(
        policy, feeder=cfg.feeder, task=cfg.task, episodes=8, seed=eval_seed,
        backend=backend, **cfg.env_overrides(),
    ))
    out["suites"] = suite_summaries(policy, cfg, eval_seed=eval_seed, backend=backend)
    return out


def no_defense(cfg: TrainConfig, *, eval_seed: int = EVAL_SEED, backend: str = REFERENCE) -> dict:
    """The no-defence baseline of ``cfg``'s runs: :func:`scores` of no policy."""
    return scores(None, cfg, eval_seed=eval_seed, backend=backend)


def suite_summaries(policy, cfg: TrainConfig, *, eval_seed: int, backend: str = REFERENCE) -> dict:
    """``policy`` (None: no defence) on every suite of :data:`SUITES`; 'share30' and 'fresh'
    set their own attack shares, so of the config's env fields only the regulator and the
    deployment apply;
    'generalisation' keeps the config's env fields but those its members set."""
    from derbench.evaluation import evaluate
    from derbench.suites import run_suite

    common = dict(feeder=cfg.feeder, task=cfg.task, backend=backend)
    for key in ("regulator", "deploy"):  # a deployed policy is evaluated deployed everywhere
        if key in cfg.env:
            common[key] = cfg.env[key]
    return {
        "share30": _summary(evaluate(policy, episodes=8, seed=eval_seed, attack_share=0.3, **common)),
        "fresh": _summary(evaluate(
            policy, episodes=GEN_EPISODES, seed=GEN_SEED, scenarios="generalisation", **common
        )),
        "generalisation": {"members": {
            name: _trim(member["summary"]) for name, member in run_suite(
                policy, "generalisation", feeder=cfg.feeder, task=cfg.task, seed=eval_seed,
                backend=backend, env=cfg.env_overrides(),
            )["members"].items()
        }},
    }


def _summary(result) -> dict:
    return _trim(result.summary)


def _trim(summary: dict) -> dict:
    keep = ("reward", "reward_std", *METRIC_KEYS, *(f"{k}_std" for k in METRIC_KEYS))
    # a metric no episode has a value for (every row failed) stays None (strict JSON null)
    out = {k: None if summary[k] is None else float(summary[k]) for k in keep}
    out["converged"] = bool(summary["converged"])
    out["episodes"] = int(summary["episodes"])
    return out
