"""Evaluate a defence policy (or none) on a batch of episodes, with per-second traces.

All episodes of an evaluation run as one batched environment. Each row's scenario comes
from its scenario seed: ``seed * episodes + k`` for episode ``k``; with ``scenarios="eval"``
that is evaluation scenario ``(seed * episodes + k) % 8`` (shares 10/20/30/40 % x 2 profile
windows), the seed itself only drawing the inverters' switching delays.

Metrics per episode, from the per-second worst VO / VI of the feeder:
``{vo,vi}_{pre,attack,steady}_{max,mean}`` before the attack (controlled seconds [0, start)),
inside the attack window ([start, end)) and in its steady state ([start + 40 s, end): the
launch falls between two decisions, so the first seconds show a transient no defence can
act on; pycigar-audit.md, "Attack timing"), the total reward, whether every power flow
converged, and the scenario.

A row whose power flow fails keeps its scenario (rows are never reset mid-rollout): its
metrics cover its valid seconds, ``failed`` is true and ``failed_at_s`` is the controlled
second of the failure (negative: during the reset's warm-up; ``-warmup_s``: at its static
operating point; such an episode costs ``failure_penalty`` like any failure).
``{pre,attack,steady}_s`` count each window's valid seconds; a window without one has
``null`` metrics (files are strict JSON: never NaN) and summaries average over the episodes
that have a value.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict

from derbench.envs.feeder_env import FeederEnv, make_env
from derbench.errors import DerbenchError
from derbench.files import write_json_atomic
from derbench.rollout import Rollout, rollout

METRICS = (
    "vo_pre_max", "vo_pre_mean", "vo_attack_max", "vo_attack_mean", "vo_steady_max", "vo_steady_mean",
    "vi_pre_max", "vi_pre_mean", "vi_attack_max", "vi_attack_mean", "vi_steady_max", "vi_steady_mean",
    "reward",
)
STEADY_AFTER_S = 40  # the steady-state window starts this long after the launch


def episode_metrics(ro: Rollout, cfg) -> list[dict]:
    """The per-episode metrics of a rollout (see the module docstring)."""
    t = ro.trace["sim_time"]
    active = ro.trace["active"]
    start = cfg.attack_start_s
    end = cfg.attack_end_s if cfg.attack_end_s is not None else math.inf
    pre = active & (t < start)
    attack = active & (t >= start) & (t < end)
    steady = attack & (t >= start + STEADY_AFTER_S)
    batch = ro.batch  # each row's episode: up to and including its first done
    reward = batch.returns
    converged = batch.at_end(("next", "info", "converged"))
    # A row's clock stops at the second whose power flow failed: the time of its last step.
    failed_at = batch.at_end(("next", "info", "sim_time"))
    out = []
    for i, sc in enumerate(ro.scenarios):
        row = {"episode": i, **asdict(sc)}
        for name, series in (("vo", ro.trace["vo_worst"][i]), ("vi", ro.trace["vi_worst"][i])):
            for window, m in (("pre", pre[i]), ("attack", attack[i]), ("steady", steady[i])):
                vals = series[m]
                row[f"{window}_s"] = int(m.sum())
                row[f"{name}_{window}_max"] = float(vals.max()) if vals.numel() else None
                row[f"{name}_{window}_mean"] = float(vals.mean()) if vals.numel() else None
        row["reward"] = float(reward[i])
        row["converged"] = bool(converged[i])
        row["failed"] = not row["converged"]
        row["failed_at_s"] = int(failed_at[i]) if row["failed"] else None
        row["wall_s"] = ro.wall_s / len(ro.scenarios)  # the batch ran together
        out.append(row)
    return out


@dataclass
class EvalResult:
    config: dict
    episodes: list[dict]
    summary: dict = field(default_factory=dict)
    rollout: Rollout | None = field(default=None, repr=False)

    def to_json(self) -> dict:
        return {"config": self.config, "episodes": self.episodes, "summary": self.summary}

    def save(self, path: str | os.PathLike) -> Path:
        """Write the results as strict JSON (no NaN; a missing value is ``null``) atomically
        (a crash never leaves half a file)."""
        return write_json_atomic(path, self.to_json())


def summarise(episodes: list[dict]) -> dict:
    summary = {}
    for key in METRICS:  # over the episodes that have the value (see the module docstring)
        vals = torch.tensor([e[key] for e in episodes if e[key] is not None], dtype=torch.float64, device="cpu")
        summary[key] = float(vals.mean()) if len(vals) else None
        summary[f"{key}_std"] = float(vals.std(unbiased=False)) if len(vals) > 1 else 0.0
    summary["converged"] = all(e["converged"] for e in episodes)
    summary["failed"] = sum(e["failed"] for e in episodes)
    summary["episodes"] = len(episodes)
    return summary


def evaluate(
    policy: Callable[[TensorDict], TensorDict] | None = None,
    *,
    feeder: str = "ieee37",
    task: str = "imbalance",
    attack_share: float | None = None,
    episodes: int = 8,
    seed: int = 0,
    scenarios: str = "eval",
    backend: str = "auto",
    env: FeederEnv | None = None,
    on_step: Callable[[TensorDict], None] | None = None,
    device: torch.device | str = "cpu",
    **overrides,
) -> EvalResult:
    """Evaluate ``policy`` (None: no defence) on ``episodes`` episodes run as one batch
    (``env``: one built with ``record_seconds=True``; ``on_step``: see
    :func:`derbench.rollout.step_episodes`), the env's tensors and the policy on ``device``
    (that of ``env`` when it is given)."""
    if episodes < 1:
        raise DerbenchError(f"episodes must be >= 1, got {episodes}")
    if not 0 <= seed or (seed + 1) * episodes > 2**63 - 1:  # scenario seeds are int64
        raise DerbenchError(f"seed must be >= 0 and seed * episodes fit in int64, got seed {seed}")
    if env is None:
        env = make_env(
            feeder=feeder, task=task, batch_size=(episodes,), seed=seed, backend=backend,
            scenarios=scenarios, attack_share=attack_share, record_seconds=True, device=device,
            **overrides,
        )
    if isinstance(policy, torch.nn.Module) and env.device is not None:
        policy = policy.to(env.device)
    seeds = torch.arange(episodes, dtype=torch.int64, device="cpu") + seed * episodes
    ro = rollout(env, policy, seeds, on_step=on_step)
    eps = episode_metrics(ro, env.cfg)
    config = dict(
        feeder=env.feeder.name, task=env.task, attack_share=attack_share, episodes=episodes,
        seed=seed, scenarios=env.cfg.scenarios, backend=env.backend_name,
        attack_start_s=env.cfg.attack_start_s, attack_end_s=env.cfg.attack_end_s,
        episode_s=env.cfg.episode_s, step_s=env.cfg.step_s, regulator=env.feeder.manifest.regulator,
        deploy=env.cfg.deploy,
    )
    summary = summarise(eps)
    summary["wall_s"] = ro.wall_s
    return EvalResult(config=config, episodes=eps, summary=summary, rollout=ro)


def format_table(rows: list[tuple[str, dict]]) -> str:
    """A plain-text table of summaries, one line per (label, summary)."""
    cols = [
        ("reward", "reward", "{:9.2f}"), ("VO pre max", "vo_pre_max", "{:10.4f}"),
        ("VO att max", "vo_attack_max", "{:10.4f}"), ("VO att mean", "vo_attack_mean", "{:11.4f}"),
        ("VO ss max", "vo_steady_max", "{:10.4f}"),
        ("VI pre max", "vi_pre_max", "{:10.4f}"), ("VI att max", "vi_attack_max", "{:10.4f}"),
        ("VI att mean", "vi_attack_mean", "{:11.4f}"), ("VI ss max", "vi_steady_max", "{:10.4f}"),
    ]
    width = max([len(label) for label, _ in rows] + [6])
    head = f"{'policy':<{width}} " + " ".join(f"{c[0]:>{len(c[2].format(0.0))}}" for c in cols)
    lines = [head, "-" * len(head)]
    for label, s in rows:
        lines.append(f"{label:<{width}} " + " ".join(
            c[2].format(s[c[1]]) if s[c[1]] is not None else f"{'n/a':>{len(c[2].format(0.0))}}" for c in cols
        ))
    return "\n".join(lines)
