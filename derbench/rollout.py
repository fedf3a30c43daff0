"""Batched episodes: reset rows to scenario seeds, roll out, sum the rewards, keep the seconds.

Training, evaluation, the viewer and the leaderboard all run episodes here, on a natively
batched TorchRL env. A row's scenario is picked by the ``"scenario_seed"`` entry of the reset
TensorDict (see the env contract); the episode of a row ends at its first ``done``
(:class:`EpisodeBatch`, the one mask every return, step count and failure second comes from).
Rewards after that step are ignored.

Rows are never reset mid-rollout (:func:`step_episodes`): TorchRL's ``env.rollout`` resets a
done row to a new scenario, which would replace the scenario a failed row reports and spend
simulation on an episode nobody counts.

:func:`rollout` also keeps the per-second trace: the ``("next", "seconds")`` entries of an
env built with ``record_seconds=True``, without their padding.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from derbench.errors import DerbenchError

__all__ = [
    "INFO_MAXIMA", "TRACE_KEYS", "EpisodeBatch", "Rollout", "evaluate_policy", "rollout", "run_episodes",
    "step_episodes", "zero_policy",
]

#: Diagnostics reported as ``eval/<name>_max`` when the env writes them (max over rows and steps).
INFO_MAXIMA = {"vo_max": ("next", "info", "vo_worst"), "vi_max": ("next", "info", "vi_worst")}
#: The per-second quantities :func:`rollout` keeps by default.
TRACE_KEYS = (
    "sim_time", "active", "v", "vo_worst", "vi_worst", "worst_bus", "v_worst_bus", "offsets",
    "p_def", "q_def", "p_att", "q_att", "attack_active",
)


def zero_policy(td: TensorDictBase) -> TensorDictBase:
    """No defence: the defending inverters keep their default curves."""
    obs = td.get("observation")
    return td.set("action", torch.zeros(*obs.shape[:-1], 3, dtype=obs.dtype, device=obs.device))


class EpisodeBatch:
    """One batch of finished episodes: the rollout plus its per-row returns and alive mask."""

    def __init__(self, rollout: TensorDictBase) -> None:
        self.rollout = rollout  # shape [B, T]
        done = rollout["next", "done"].reshape(*rollout.shape[:2], -1).any(-1)
        done_at_start = rollout["done"].reshape(*rollout.shape[:2], -1).any(-1)[:, :1]
        seen = done.long().cumsum(-1) - done.long()
        # [B, T]: steps up to and including the row's first done (none if done straight after reset)
        self.alive: Tensor = (seen == 0) & ~done_at_start
        # [B]: each row's last step, its first done (the rollout's last step if never done)
        self.last: Tensor = (seen == 0).sum(-1) - 1
        reward = rollout["next", "reward"].reshape(*rollout.shape[:2], -1).sum(-1)
        # A row done straight after reset still earns its first step's reward: the env charges
        # a failed reset there, so such an episode is not a free 0.
        self.returns: Tensor = (reward * (seen == 0)).sum(-1)  # [B]
        self.steps: Tensor = self.alive.sum(-1)  # [B]

    @property
    def frames(self) -> int:
        """Number of (row, step) transitions that belong to an episode."""
        return int(self.steps.sum())

    def observations(self, key: str = "observation") -> Tensor:
        """The observations the policy acted on, alive steps only: ``[frames, obs_dim]``."""
        obs = self.rollout[key]
        return obs[self.alive]

    def at_end(self, key: str | tuple[str, ...]) -> Tensor:
        """``key`` at each row's last step (:attr:`last`): ``[B, ...]``."""
        return self.rollout[key][torch.arange(len(self.last), device=self.last.device), self.last]

    def info_max(self, key: tuple[str, ...]) -> float | None:
        """Max of a per-row diagnostic over alive steps, or ``None`` when the env lacks it."""
        if key not in self.rollout.keys(include_nested=True):
            return None
        value = self.rollout[key].reshape(*self.rollout.shape[:2], -1).amax(-1)
        return float(value[self.alive].max())


def step_episodes(
    env: EnvBase,
    policy,
    tensordict: TensorDictBase,
    *,
    max_steps: int,
    break_when_all_done: bool = True,
    on_step: Callable[[TensorDictBase], None] | None = None,
    keep: Callable[[TensorDictBase], TensorDictBase] | None = None,
) -> TensorDictBase:
    """Step ``env`` from ``tensordict`` (a reset's output) with ``policy`` for up to
    ``max_steps`` steps, like ``env.rollout`` but never resetting a row: a done row keeps its
    scenario and is stepped on (the env simulates nothing for it). Stops early once every
    row is done when ``break_when_all_done``. ``on_step`` sees each step's TensorDict as it
    comes (live streaming); ``keep`` picks what of it is held (default: all). Returns the
    stacked steps, ``[*B, T]``."""
    steps, td = [], tensordict
    for _ in range(max_steps):
        td = env.step(td.update(policy(td)))
        steps.append(td if keep is None else keep(td))
        if on_step is not None:
            on_step(td)
        if break_when_all_done and bool(td["next", "done"].all()):
            break
        td = step_mdp(td, keep_other=True, exclude_action=True)
    return torch.stack(steps, dim=len(env.batch_size))


def _reset(env: EnvBase, scenario_seeds: Tensor | None) -> TensorDictBase:
    if len(env.batch_size) != 1:
        raise DerbenchError(f"episodes need an env with batch size [B], got {tuple(env.batch_size)}")
    if scenario_seeds is None:
        return env.reset()
    seeds = torch.as_tensor(scenario_seeds, dtype=torch.int64, device="cpu").reshape(env.batch_size)
    return env.reset(TensorDict({"scenario_seed": seeds}, batch_size=env.batch_size))


@torch.no_grad()
def run_episodes(
    env: EnvBase,
    policy: TensorDictModuleBase,
    *,
    max_steps: int,
    scenario_seeds: Tensor | None = None,
    break_when_all_done: bool = True,
) -> EpisodeBatch:
    """Reset every row of ``env`` (to ``scenario_seeds`` when given) and roll one episode.

    ``env`` must have a one-dimensional batch size ``[B]``; ``scenario_seeds`` is int64 ``[B]``.
    The rollout stops at ``max_steps`` or, with ``break_when_all_done``, when every row is
    done; a row that is done earlier (e.g. a failed power flow) keeps being stepped, never
    reset, and its later steps are masked out. Without the early stop every batch has
    ``max_steps`` steps, so rows split over several batches line up again.
    """
    td = _reset(env, scenario_seeds)
    return EpisodeBatch(step_episodes(env, policy, td, max_steps=max_steps,
                                      break_when_all_done=break_when_all_done))


@torch.no_grad()
def evaluate_policy(
    env: EnvBase,
    policy: TensorDictModuleBase,
    *,
    max_steps: int,
    scenario_seeds: Tensor | None = None,
) -> dict[str, float]:
    """Deterministic evaluation: one episode per row of ``env``.

    Returns ``eval/reward`` (mean episode return over rows) and, when the env writes them,
    ``eval/vo_max`` / ``eval/vi_max`` (worst VO / VI over rows and steps).
    """
    if scenario_seeds is None:
        scenario_seeds = torch.arange(env.batch_size.numel(), dtype=torch.int64, device="cpu")
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        batch = run_episodes(env, policy, max_steps=max_steps, scenario_seeds=scenario_seeds)
    out = {"eval/reward": float(batch.returns.mean())}
    for name, key in INFO_MAXIMA.items():
        value = batch.info_max(key)
        if value is not None:
            out[f"eval/{name}"] = value
    return out


@dataclass
class Rollout:
    """One batched episode: per-step TensorDict ``[n, steps]`` and per-second trace ``[n, T]``."""

    steps: TensorDict
    trace: TensorDict
    scenarios: list
    wall_s: float

    @property
    def batch(self) -> EpisodeBatch:
        return EpisodeBatch(self.steps)


def seconds_trace(steps: TensorDictBase, keys: tuple[str, ...] = TRACE_KEYS) -> TensorDictBase:
    """The per-second trace of a rollout ``[n, steps]``: its ``("next", "seconds")`` blocks
    end to end, ``[n, T]``, without the padding (seconds that no row simulated)."""
    seconds = steps["next", "seconds"]
    seconds = seconds.reshape(seconds.shape[0], -1)
    return seconds[:, seconds["solved"].any(0)].select(*keys)


def _seconds_only(keys: tuple[str, ...]) -> Callable[[TensorDictBase], TensorDictBase]:
    """A step without the per-second entries the trace does not keep: on IEEE 8500 every
    second's node voltages of a whole episode are ~100 MiB a row."""
    kept = {*keys, "solved"}

    def keep(td: TensorDictBase) -> TensorDictBase:
        drop = [k for k in td.get(("next", "seconds")).keys() if k not in kept]
        here = [("seconds", k) for k in drop if ("seconds", k) in td.keys(include_nested=True)]
        return td.exclude(*(("next", "seconds", k) for k in drop), *here)

    return keep


def rollout(
    env,
    policy: Callable[[TensorDictBase], TensorDictBase] | None,
    scenario_seeds: Tensor,
    *,
    trace_keys: tuple[str, ...] = TRACE_KEYS,
    on_step: Callable[[TensorDictBase], None] | None = None,
) -> Rollout:
    """Run one full episode per row of ``env`` (a ``FeederEnv`` built with
    ``record_seconds=True``) from ``scenario_seeds`` (int64 ``[n]``); keep the per-second
    quantities ``trace_keys`` (only those are held while it runs). ``policy`` None: no
    defence. ``on_step``: see :func:`step_episodes`."""
    if not getattr(env, "record_seconds", False):
        raise DerbenchError("rollout needs an env that records its seconds: make_env(..., record_seconds=True)")
    t0 = time.perf_counter()
    td = _reset(env, scenario_seeds)
    with torch.no_grad():
        steps = step_episodes(env, policy or zero_policy, td, max_steps=env.cfg.n_steps, on_step=on_step,
                              keep=_seconds_only(trace_keys))
    wall = time.perf_counter() - t0
    return Rollout(steps=steps, trace=seconds_trace(steps, trace_keys), scenarios=list(env.sim.scenarios),
                   wall_s=wall)
