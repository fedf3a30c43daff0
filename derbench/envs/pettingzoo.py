"""PettingZoo adapter: the deployed setting (``deploy="local"``) as a ``pettingzoo.ParallelEnv``.

One agent per inverter, named ``inv_<load>`` (the OpenDSS load the inverter sits at, e.g.
``inv_s701a``), in the feeder manifest's order. Each agent sees the 9 local features that
``FeederEnv(deploy="local")`` gives it (its nearest three-phase node's VO, VI and voltages,
its own available reactive power and offsets in force; :mod:`derbench.envs.feeder_env`) and
sets its own per-phase breakpoint offsets (a single-phase inverter applies its phase's).

* Actions: ``[-1, 1]^3`` scaled by ``action_max`` to pu (``normalize_actions=True``, the
  default, as the Gymnasium env) or the physical box; outside the box they are clipped, with
  one warning per env.
* Rewards: cooperative, every agent gets the feeder's reward. ``infos[agent]`` holds the
  feeder's ``cost`` (node-seconds outside 0.95-1.05 pu) and ``converged``.
* Episodes end for every agent at once (truncated at ``episode_s``, or when a power flow
  fails); ``agents`` is then empty until the next ``reset``.
* ``state()`` is the stacked local observations ``[N, 9]``.

Needs the ``marl`` extra (``pip install 'derbench[marl]'``). Example::

    from derbench.envs.pettingzoo import parallel_env
    env = parallel_env(feeder="ieee13", task="oscillation")
    obs, infos = env.reset(seed=0)
    obs, rew, term, trunc, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
"""

from __future__ import annotations

import functools
import warnings

import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict

try:
    from pettingzoo import ParallelEnv
except ModuleNotFoundError as err:  # an optional extra: say which
    raise ModuleNotFoundError(
        "derbench.envs.pettingzoo needs PettingZoo: pip install 'derbench[marl]'"
    ) from err

from derbench.envs.feeder_env import ACT_DIM, OBS_DIM, FeederEnv
from derbench.envs.gym import observation_bounds, to_offsets

__all__ = ["DeployedParallelEnv", "parallel_env"]


class DeployedParallelEnv(ParallelEnv):
    """The deployed mode of one unbatched :class:`FeederEnv` (see the module docstring).

    Args:
        feeder, task: as for :class:`FeederEnv`.
        normalize_actions: actions in ``[-1, 1]`` scaled to ``+-action_max`` (default), or pu.
        overrides: :class:`~derbench.envs.config.EnvConfig` fields, ``backend``, ``seed``.
    """

    metadata = {"name": "derbench_deployed_v0", "render_modes": []}
    render_mode = None

    def __init__(self, feeder: str = "ieee37", task: str = "oscillation", *,
                 normalize_actions: bool = True, **overrides):
        if overrides.pop("deploy", "local") != "local":
            raise ValueError("the PettingZoo env is the deployed mode (deploy='local'); the central "
                             "agent is the Gymnasium env")
        if not isinstance(normalize_actions, bool):
            raise ValueError(f"normalize_actions must be True or False, got {normalize_actions!r}")
        self._env = FeederEnv(feeder=feeder, task=task, batch_size=(), deploy="local", **overrides)
        cfg = self._env.cfg
        self.normalize_actions = normalize_actions
        self.possible_agents = [f"inv_{inv.load}" for inv in self._env.feeder.manifest.inverters]
        self.agents: list[str] = []
        scale = max(max(cfg.pv_scale), cfg.eval_pv_scale)  # the largest rating a scenario draws
        s_max = float(self._env.sim.pv_peak.max()) * cfg.sbar_ratio * cfg.pv_level * scale
        self._obs_space = spaces.Box(*observation_bounds(cfg, s_max), shape=(OBS_DIM,), dtype=np.float32)
        bound = 1.0 if normalize_actions else cfg.action_max
        self._act_space = spaces.Box(-bound, bound, shape=(ACT_DIM,), dtype=np.float32)
        self._obs = np.zeros((len(self.possible_agents), OBS_DIM), dtype=np.float32)
        self._clip_warned = False

    # one space object per agent, the same each call (PettingZoo seeds them)
    @functools.cache  # noqa: B019 (a handful of agents per env)
    def observation_space(self, agent: str) -> spaces.Box:
        self._index(agent)
        return spaces.Box(self._obs_space.low, self._obs_space.high, dtype=np.float32)

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Box:
        self._index(agent)
        return spaces.Box(self._act_space.low, self._act_space.high, dtype=np.float32)

    def _index(self, agent: str) -> int:
        try:
            return self.possible_agents.index(agent)
        except ValueError:
            raise KeyError(f"unknown agent {agent!r}; agents are inv_<load>, e.g. "
                           f"{self.possible_agents[0]!r}") from None

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._env.set_seed(seed)
        inp = None
        if options and "scenario_seed" in options:
            inp = TensorDict({"scenario_seed": torch.tensor(int(options["scenario_seed"]))}, batch_size=[])
        td = self._env.reset(inp)
        self.agents = list(self.possible_agents)
        if bool(td.get("done").item()):  # a failed first power flow: the episode is over
            self.agents = []
        return self._split(td), self._infos(td, self.possible_agents)

    def step(self, actions: dict):
        if not self.agents:
            raise RuntimeError("the episode is over: call reset()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for {len(missing)} live agents, e.g. {missing[0]!r}")
        act = torch.stack([self._physical(actions[a]) for a in self.possible_agents])  # [N, 3]
        td = self._env.step(TensorDict({"action": act}, batch_size=[]))["next"]
        live = self.agents
        reward = float(td.get("reward").item())
        terminated = bool(td.get("terminated").item())
        truncated = bool(td.get("truncated").item())
        obs, infos = self._split(td, live), self._infos(td, live)
        self.agents = [] if terminated or truncated else list(live)
        return (obs, dict.fromkeys(live, reward), dict.fromkeys(live, terminated),
                dict.fromkeys(live, truncated), infos)

    def _physical(self, action) -> torch.Tensor:
        act = np.asarray(action, dtype=np.float32)
        if act.size != ACT_DIM:
            raise ValueError(f"an agent's action holds {ACT_DIM} offsets (phases a, b, c), got shape {act.shape}")
        if not np.isfinite(act).all():
            raise ValueError("action contains NaN or inf; offsets must be finite numbers")
        if not self.normalize_actions:
            return torch.as_tensor(act.reshape(ACT_DIM))  # FeederEnv clips and warns
        if not self._clip_warned and bool((np.abs(act) > 1.0 + 1e-6).any()):
            self._clip_warned = True  # once per env
            warnings.warn("DeployedParallelEnv: actions outside the action space [-1, 1]^3 are "
                          "clipped to it", stacklevel=3)
        return torch.as_tensor(to_offsets(act, self._env.cfg.action_max))

    def _split(self, td: TensorDict, agents: list[str] | None = None) -> dict[str, np.ndarray]:
        self._obs = td.get("observation").numpy().copy()  # [N, 9]
        names = self.possible_agents if agents is None else agents
        return {a: self._obs[self._index(a)] for a in names}

    @staticmethod
    def _infos(td: TensorDict, agents: list[str]) -> dict[str, dict]:
        shared = {"cost": float(td.get("cost").reshape(-1)[0]),
                  "converged": bool(td.get(("info", "converged")).item())}
        return {a: dict(shared) for a in agents}

    def state(self) -> np.ndarray:
        return self._obs.copy()

    def close(self) -> None:
        self._env.close()


def parallel_env(feeder: str = "ieee37", task: str = "oscillation", **kwargs) -> DeployedParallelEnv:
    """PettingZoo's constructor convention: ``parallel_env(feeder=..., task=..., **overrides)``."""
    return DeployedParallelEnv(feeder=feeder, task=task, **kwargs)
