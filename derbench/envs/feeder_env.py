"""``FeederEnv``: the defence of a feeder as a natively batched TorchRL environment.

One env step is one agent decision: the agent sets a breakpoint offset per phase for the
defending inverters, then ``step_s`` (30) simulated seconds pass. The batch holds independent
scenarios stepped together; ``batch_size=()`` is a single scenario.

Observation (paper, "Observation"; PyCIGAR's normalisation, model-facts.md):
    [vo, vi / 0.1, q_avail_nom, a_a, a_b, a_c, 20 (v_a - 1), 20 (v_b - 1), 20 (v_c - 1)]
with vi the feeder's worst VI at the step's end, q_avail_nom the mean over defending
inverters of 1.5e-3 sqrt(|S^2 - max(10, P)^2|), a the offsets in force, v the phase voltages
of the worst-imbalance bus, and vo the max over the last ``vo_frames`` steps of y, the VO
averaged over devices and the step's seconds (PyCIGAR's CentralFramestackObservationWrapper;
with ``vo_observer="channel"``: the feeder's worst VO over the step).
Reward, PyCIGAR's CentralGlobalRewardWrapper (``reward_terms="pycigar"``), a device mean:
    r = -(s_u vi + s_y y + s_a sum_j w_j 5 |a_j - a'_j| + s_0 sum_j w_j sqrt(5) |a_j|
          + s_p (1 - |mean p_set / p_max|)^2)
with w_j the share of inverters on phase j (an offset moves all 5 breakpoints: L1 size 5|da|,
L2 distance sqrt(5)|a|). ``reward_terms="indicator"``, the paper's eq. (rt) literally:
    r = -(s_u vi + s_y vo + s_a sum_phi 1[a_phi != a'_phi] + s_0 sum_phi |a_phi|
          + s_p mean_j (1 - p_j / p_j_max)^2)
Deployed mode (``deploy="local"``): every inverter k runs the policy on its own observation,
the same 9 features measured at its nearest three-phase node m(k) (``Feeder.inverter_node``):
    [vo_m, vi_m / 0.1, q_avail_nom_k, a_k, 20 (v_m - 1)]
with vo_m the max over the last ``vo_frames`` steps of the step mean of node m's VO (per
second, the worst of its three phases, one observer of the kind ``vo_observer`` on each
phase voltage), vi_m and v_m at the
step's end, q_avail_nom_k the inverter's own and a_k its own offsets in force. The
observation is ``[*B, N, 9]``, the action ``[*B, N, 3]`` (inverter k applies the offset of its
phase), the reward the feeder's, with the action terms a device mean of each inverter's own
(the central terms when every inverter acts alike).
Cost (``"cost"``, ``[*B, 1]``, beside the reward, for constrained RL): the step's monitored
node-seconds outside ANSI C84.1 range A (0.95-1.05 pu), a count, never weighed into the reward.
A step whose power flow fails ends the episode (truncated, ``info/converged`` False) and
costs ``failure_penalty``; a reset whose power flow fails is done straight away and its
first step costs the penalty. Diagnostics that are not part of the observation sit under
``"info"``.

With ``record_seconds=True`` every output also holds ``"seconds"``, the step's simulated
seconds ``[*B, step_s]`` (:meth:`FeederSimulator.second`, float64 as simulated): columns
past the seconds a step simulated (the episode's last step, a finished row, a reset) have
``solved`` False and zeros. Off (the default), nothing per second is kept.
"""

from __future__ import annotations

import math
import warnings

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from derbench.envs.config import EnvConfig
from derbench.envs.engine import ENGINES, from_fuse, resolve
from derbench.envs.scenario import TASKS, ScenarioSampler
from derbench.envs.simulator import FeederSimulator, StepStats
from derbench.grid.feeder import load_feeder

OBS_DIM = 9
ACT_DIM = 3
BACKENDS = ENGINES


def make_backend(name: str, feeder, n: int, config: EnvConfig, device):
    """The power flow of the concrete engine ``name`` (:mod:`derbench.envs.engine`) for ``n``
    scenarios."""
    if name == "opendss":
        from derbench.grid.opendss import OpenDSSBackend

        return OpenDSSBackend(
            feeder, n, tolerance=config.tolerance, max_iterations=config.max_iterations
        )
    if name in ("torch", "compiled"):
        try:
            from derbench.grid.torch_backend import TorchBackend
        except ModuleNotFoundError as err:
            raise ValueError("the torch power-flow backend is not available in this build") from err
        return TorchBackend(
            feeder, n, device=device, tolerance=config.tolerance,
            max_iterations=config.max_iterations, **{"compiled": name == "compiled", **config.extra},
        )
    raise ValueError(f"unknown engine {name!r}; choose from {ENGINES}")


class FeederEnv(EnvBase):
    """Defend a feeder against hijacked inverter curves (see the module docstring).

    Args:
        feeder: feeder name (``"ieee13"``, ``"ieee37"``, ``"ieee123"``, ``"ieee8500"``).
        task: ``"oscillation"``, ``"imbalance"`` or ``"none"`` (no attack).
        batch_size: number of scenarios stepped together, ``()`` for one.
        seed: seed of the scenario draws.
        config: an :class:`EnvConfig`; keyword ``overrides`` update it.
        backend: the simulation engine (:mod:`derbench.envs.engine`): ``"auto"`` (default: the
            fastest present, ``"compiled"`` on the CPU, else ``"torch"``), ``"compiled"``,
            ``"torch"`` or ``"opendss"`` (the reference); ``backend_name`` is the resolved one.
        device: device of the tensors (the OpenDSS power flow itself runs on the CPU).
        record_seconds: add the per-second ``"seconds"`` entry (see the module docstring).

    Reset accepts ``TensorDict({"scenario_seed": int64 [*B]})`` to choose each row's
    scenario; ``"_reset"`` (bool ``[*B, 1]``) resets only some rows. An action outside
    ``action_spec`` (``+-action_max`` pu) is clipped to it, with one warning per env.

    Examples:
        >>> env = FeederEnv(feeder="ieee37", task="imbalance", batch_size=(2,), seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "reward"].shape
        torch.Size([2, 3, 1])
    """

    def __init__(
        self,
        *,
        feeder: str = "ieee37",
        task: str = "oscillation",
        batch_size: tuple | torch.Size | None = None,
        seed: int | None = None,
        config: EnvConfig | None = None,
        backend: str = "auto",
        device: torch.device | str = "cpu",
        record_seconds: bool = False,
        **overrides,
    ):
        if "fuse" in overrides:  # configs from before the engines had names
            backend = from_fuse(backend, overrides.pop("fuse"))
        batch_size = torch.Size(batch_size or ())
        # A scenario whose first power flow fails is reported done (truncated, not converged)
        # straight after reset, so that outcome must be allowed.
        super().__init__(device=device, batch_size=batch_size, allow_done_after_reset=True)
        if task not in TASKS + ("none",):
            raise ValueError(f"unknown task {task!r}; choose from {TASKS + ('none',)}")
        self.cfg = EnvConfig.from_overrides(config, **overrides)
        engine = resolve(backend, self.device)
        self.task, self.backend_name, self.record_seconds = task, engine, bool(record_seconds)
        self.feeder = load_feeder(feeder, self.cfg.regulator)
        self.n = math.prod(batch_size) if len(batch_size) else 1
        backend_obj = make_backend(engine, self.feeder, self.n, self.cfg, self.device)
        self.sim = FeederSimulator(self.feeder, backend_obj, self.cfg, device=self.device,
                                   compiled=engine == "compiled")
        self.sampler = ScenarioSampler(
            task=task, config=self.cfg, profile_length=self.sim.profile_length,
            default_taps=tuple(r.tap for r in self.feeder.regulators),
            regulator_phases=len(rc.phases) if (rc := self.feeder.regulator_control) else 0,
        )
        self.local = self.cfg.deploy == "local"
        self._agents = (self.sim.n_inv,) if self.local else ()  # the policy copies per scenario
        self._prev_action = torch.zeros(self.n, *self._agents, ACT_DIM, device=self.device)
        self._vo_frames = torch.zeros(self.n, self.cfg.vo_frames, dtype=torch.float64, device=self.device)
        if self.local:  # the VO frames of each inverter's node
            m = len(self.sim.local_nodes)
            self._local_frames = torch.zeros(self.n, m, self.cfg.vo_frames, dtype=torch.float64, device=self.device)
        self._reset_failed = torch.zeros(self.n, dtype=torch.bool, device=self.device)  # charged next step
        self._clip_warned = False  # (one warning per env, see _step)
        self._make_specs()
        self._set_seed(seed)

    # -- specs ---------------------------------------------------------------------------
    def _make_specs(self) -> None:
        B, dev = self.batch_size, self.device
        f32 = dict(dtype=torch.float32, device=dev)
        flag = lambda: Categorical(2, shape=B, dtype=torch.bool, device=dev)  # noqa: E731
        info = Composite(
            vo_worst=Unbounded(shape=B, **f32),
            vi_worst=Unbounded(shape=B, **f32),
            vo_mean=Unbounded(shape=B, **f32),
            v_worst_bus=Unbounded(shape=(*B, 3), **f32),
            p_def=Unbounded(shape=(*B, 3), **f32),
            q_def=Unbounded(shape=(*B, 3), **f32),
            p_att=Unbounded(shape=(*B, 3), **f32),
            q_att=Unbounded(shape=(*B, 3), **f32),
            curtailment=Unbounded(shape=B, **f32),
            attack_active=flag(),
            converged=flag(),
            sim_time=Unbounded(shape=B, dtype=torch.int64, device=dev),
            shape=B,
        )
        A = self._agents
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*B, *A, OBS_DIM), **f32), info=info,
            cost=Unbounded(shape=(*B, 1), **f32), shape=B,
        )
        if self.record_seconds:
            self.observation_spec["seconds"] = self._seconds_spec()
        a = self.cfg.action_max
        self.action_spec = Bounded(low=-a, high=a, shape=(*B, *A, ACT_DIM), **f32)
        self.reward_spec = Unbounded(shape=(*B, 1), **f32)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=(*B, 1), dtype=torch.bool, device=dev),
            shape=B,
        )

    def _seconds_spec(self) -> Composite:
        """The spec of :meth:`FeederSimulator.second`'s entries, one per second of a step."""
        sim, dev = self.sim, self.device
        S = (*self.batch_size, self.cfg.step_s)
        n_vo = sim.n_inv if sim.per_device_vo else sim.n_monitored
        f64 = lambda *tail: Unbounded(shape=(*S, *tail), dtype=torch.float64, device=dev)  # noqa: E731
        i64 = lambda: Unbounded(shape=S, dtype=torch.int64, device=dev)  # noqa: E731
        flag = lambda: Categorical(2, shape=S, dtype=torch.bool, device=dev)  # noqa: E731
        parts = (2, sim.n_inv)  # defending, attacking part of each inverter
        return Composite(
            sim_time=i64(), solved=flag(), active=flag(), v=f64(sim.n_monitored), vo=f64(n_vo), vo_mean=f64(),
            vi_bus=f64(len(sim.imb_index)), vo_worst=f64(), vi_worst=f64(), worst_bus=i64(), v_worst_bus=f64(3),
            offsets=f64(3), p_def=f64(3), q_def=f64(3), p_att=f64(3), q_att=f64(3), inv_p=f64(*parts),
            inv_q=f64(*parts), inv_p_set=f64(*parts), p_avail=f64(sim.n_inv), att_kva=f64(sim.n_inv),
            attack_active=flag(), **({} if sim.tap_control is None else {"reg_tap": i64()}),
            shape=S,
        )

    # -- TorchRL template methods ------------------------------------------------------
    def _set_seed(self, seed: int | None) -> int | None:
        self.rng = torch.Generator()
        self.rng.manual_seed(int(seed) if seed is not None else torch.seed() % 2**63)
        return seed

    def _flat(self, x: torch.Tensor, *tail: int) -> torch.Tensor:
        return x.reshape(self.n, *tail)

    def _reset(self, tensordict: TensorDict | None = None, **kwargs) -> TensorDict:
        mask = torch.ones(self.n, dtype=torch.bool, device=self.device)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = self._flat(tensordict.get("_reset"), -1).any(-1).to(self.device)
        rows = mask.nonzero().flatten()
        if rows.numel() == 0:  # no row to reset: the present observation, no draw
            return self._output(self.sim.observe(), reward=None)
        if tensordict is not None and "scenario_seed" in tensordict.keys():
            seeds = self._flat(tensordict.get("scenario_seed").to(torch.int64))[rows.cpu()]
        else:
            seeds = torch.randint(0, 2**31 - 1, (self.n,), generator=self.rng, device="cpu")[rows.cpu()]
        scenarios = [self.sampler(int(s)) for s in seeds.tolist()]
        self.sim.reset(rows, scenarios)
        self._prev_action[rows] = 0.0
        # A row whose reset power flow failed is done already; its next step charges the failure.
        self._reset_failed[rows] = self.sim.failed[rows]
        stats = self.sim.observe()
        self._vo_frames[rows] = self._vo_signal(stats)[rows].view(-1, 1)
        if self.local:
            self._local_frames[rows] = stats.local.vo_mean[rows].unsqueeze(-1)
        return self._output(stats, reward=None)

    def _vo_signal(self, stats: StepStats) -> torch.Tensor:
        """The VO the reward and observation use (see the module docstring)."""
        return stats.vo_mean if self.sim.per_device_vo else stats.vo_max

    def _step(self, tensordict: TensorDict) -> TensorDict:
        action = self._flat(tensordict.get("action"), *self._agents, ACT_DIM).to(self.device)
        if not torch.isfinite(action).all():
            raise ValueError("action contains NaN or inf; offsets must be finite numbers")
        a = self.cfg.action_max
        if not self._clip_warned and bool((action.abs() > a * (1 + 1e-6)).any()):
            self._clip_warned = True  # once per env: a policy's every step would flood the log
            warnings.warn(f"FeederEnv: actions outside [-{a:g}, {a:g}] pu are clipped to the "
                          "action box", stacklevel=2)
        action = action.clamp(-a, a)  # out-of-bound actions are clipped to the spec
        running = (self.sim.t < self.cfg.episode_s) & ~self.sim.failed  # rows whose episode goes on
        self.sim.apply_action(action, running)
        stats = self.sim.run(running, self.cfg.step_s, keep_seconds=self.record_seconds)
        c = self.cfg
        vo = self._vo_signal(stats)
        frames = torch.cat([self._vo_frames[:, 1:], vo.view(-1, 1)], dim=-1)
        self._vo_frames = torch.where(running.view(-1, 1), frames, self._vo_frames)
        if self.local:
            frames = torch.cat([self._local_frames[..., 1:], stats.local.vo_mean.unsqueeze(-1)], dim=-1)
            self._local_frames = torch.where(running.view(-1, 1, 1), frames, self._local_frames)
        delta = action - self._prev_action
        if c.reward_terms == "pycigar":  # device means over the 5 breakpoints each offset moves
            if self.local:  # each inverter's own phase offset; three-phase ones apply none
                own = self.sim.single_phase_onehot.to(action.dtype)  # [N, 3]
                change = 5.0 * (delta.abs() * own).sum(-1).mean(-1)
                distance = math.sqrt(5.0) * (action.abs() * own).sum(-1).mean(-1)
            else:
                w = self.sim.phase_weight.to(action.dtype)
                change = 5.0 * (delta.abs() * w).sum(-1)
                distance = math.sqrt(5.0) * (action.abs() * w).sum(-1)
            curtail = (1.0 - stats.p_ratio.abs()) ** 2
        else:
            change = (delta != 0).float().sum(-1)
            distance = action.abs().sum(-1)
            if self.local:
                change, distance = change.mean(-1), distance.mean(-1)
            curtail = stats.curtail
        reward = -(
            c.s_u * stats.vi_end + c.s_y * vo + c.s_a * change + c.s_0 * distance + c.s_p * curtail
        ) - c.failure_penalty * (~stats.converged).double()
        reward = torch.where(running, reward, 0.0)  # a finished episode earns nothing more
        reward = reward - c.failure_penalty * self._reset_failed.double()  # (not a free 0)
        self._reset_failed = torch.zeros_like(self._reset_failed)
        keep = running.view(-1, *([1] * (action.dim() - 1)))
        self._prev_action = torch.where(keep, action.float(), self._prev_action)
        return self._output(stats, reward=reward)

    # -- assembling the output ---------------------------------------------------------------
    def _output(self, stats: StepStats, *, reward: torch.Tensor | None) -> TensorDict:
        B, cfg = self.batch_size, self.cfg
        f = lambda x, *tail: x.to(torch.float32).reshape(*B, *tail) if (len(B) or tail) else x.to(torch.float32).reshape(())  # noqa: E731
        obs = self._local_observation(stats) if self.local else torch.cat(
            [
                self._vo_frames.amax(dim=-1, keepdim=True),
                stats.vi_end.view(-1, 1) / 0.1,
                stats.q_avail_nom.view(-1, 1),
                self._prev_action.to(torch.float64),
                (stats.v_bus - 1.0) * 20.0,
            ],
            dim=-1,
        )
        failed = self.sim.failed
        truncated = (self.sim.t >= cfg.episode_s) | failed
        out = {
            "observation": f(obs, *self._agents, OBS_DIM),
            "cost": f(stats.cost, 1),  # the constrained-RL channel beside the reward
            "info": {
                "vo_worst": f(stats.vo_max),
                "vi_worst": f(stats.vi_max),
                "vo_mean": f(stats.vo_mean),
                "v_worst_bus": f(stats.v_bus, 3),
                "p_def": f(stats.p_def, 3),
                "q_def": f(stats.q_def, 3),
                "p_att": f(stats.p_att, 3),
                "q_att": f(stats.q_att, 3),
                "curtailment": f(stats.curtail),
                "attack_active": stats.attack_active.reshape(B).clone(),
                "converged": (~failed).reshape(B).clone(),
                "sim_time": self.sim.t.reshape(B).clone(),
            },
            "done": truncated.reshape(*B, 1),
            "terminated": torch.zeros(*B, 1, dtype=torch.bool, device=self.device),
            "truncated": truncated.reshape(*B, 1),
        }
        if reward is not None:
            out["reward"] = f(reward, 1)
        if self.record_seconds:  # a reset simulated no controlled second: all padding
            per_second = stats.per_second
            out["seconds"] = (self.observation_spec["seconds"].zero() if per_second is None
                              else per_second.reshape(*B, cfg.step_s))
        return TensorDict(out, batch_size=B, device=self.device)


    def _local_observation(self, stats: StepStats) -> torch.Tensor:
        """``[n, N, 9]``: each inverter's observation at its node (see the module docstring)."""
        node, loc = self.sim.inverter_node_index, stats.local
        return torch.cat(
            [
                self._local_frames.amax(dim=-1)[:, node].unsqueeze(-1),
                loc.vi_end[:, node].unsqueeze(-1) / 0.1,
                loc.q_avail_nom.unsqueeze(-1),
                self._prev_action.to(torch.float64),
                (loc.v_end[:, node] - 1.0) * 20.0,
            ],
            dim=-1,
        )


def make_env(
    feeder: str = "ieee37",
    task: str = "oscillation",
    batch_size: tuple | torch.Size | int | None = None,
    seed: int | None = None,
    **overrides,
) -> FeederEnv:
    """Build a :class:`FeederEnv`; ``overrides`` set :class:`EnvConfig` fields or
    ``backend`` (the engine, default ``"auto"``) / ``device`` / ``record_seconds``."""
    if isinstance(batch_size, int):
        batch_size = (batch_size,)
    return FeederEnv(feeder=feeder, task=task, batch_size=batch_size, seed=seed, **overrides)
