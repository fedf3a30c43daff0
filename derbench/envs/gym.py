"""Gymnasium adapter: one unbatched :class:`FeederEnv` behind the ``gymnasium.Env`` API.

Registered ids are ``derbench/<FEEDER>-<Task>-v0`` for every feeder manifest and task, e.g.
``gymnasium.make("derbench/IEEE37-Imbalance-v0")``; keyword arguments of ``gymnasium.make``
become :class:`EnvConfig` overrides, except ``render_mode`` and ``normalize_actions``.

* Actions: by default (``normalize_actions=True``) the box is ``[-1, 1]^3``, scaled by
  ``action_max`` (0.1 pu) to the per-phase breakpoint offsets, because Gymnasium clients
  (Stable-Baselines3, CleanRL, ...) assume a unit box and unit-scale Gaussian noise; on the
  physical ``[-0.1, 0.1]`` box such a policy mostly saturates. ``normalize_actions=False``
  gives the physical box of the TorchRL :class:`FeederEnv`. Observations and ``info`` stay
  physical either way (the offsets in the observation are in pu). An action outside the box
  is clipped to it, with one warning per env.
* Episodes: the registration sets ``max_episode_steps = EnvConfig().n_steps`` (24); the env
  also truncates itself at ``episode_s``. If you lengthen episodes (``episode_s``,
  ``step_s``), pass ``max_episode_steps`` to ``gymnasium.make`` too, or the TimeLimit
  wrapper cuts them at 24 decisions.
* Observations: a ``float32`` box with finite bounds (:func:`observation_bounds`), derived
  from voltages in ``[0, V_MAX_PU]`` (2 pu; a converged power flow on these feeders stays within
  0.8-1.2 pu): VO in ``[0, vo_gain vo_c (2 V_MAX_PU)^2]``, VI / 0.1 in ``[0, 20]`` (VI <= 2 for
  non-negative phase voltages), q_avail_nom in ``[0, 2 Q_NORM max(10 kW, Sbar)]`` (Sbar the largest
  rating a scenario can give an inverter), the offsets within ``+-action_max`` and the bus
  voltages ``20 (v - 1)`` in ``[-20, 20]``.
* Rendering: ``render_mode="rgb_array"`` draws the episode so far (worst-bus phase voltages,
  VO or VI, the offsets, the DER reactive power) as a ``uint8 [800, 640, 3]`` array
  (matplotlib, imported when ``render()`` is first called).
* Vectorised: the env never resets itself; Gymnasium's vector envs reset it on the step after
  its episode ends (``metadata["autoreset_mode"]``: ``AutoresetMode.NEXT_STEP``, their default).

The ids are registered by ``import derbench`` (:mod:`derbench.envs.registration`, which imports
neither torch nor this module); ``gymnasium.make("derbench:derbench/IEEE37-Imbalance-v0")``
imports derbench itself.
"""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from tensordict import TensorDict

from derbench.envs.config import EnvConfig
from derbench.envs.feeder_env import ACT_DIM, OBS_DIM, FeederEnv
from derbench.envs.readout import Q_FLOOR_KW, Q_NORM
from derbench.envs.registration import gym_id, register_all  # noqa: F401  (their old home)
from derbench.envs.scenario import TASKS

__all__ = ["V_MAX_PU", "FeederGymEnv", "gym_id", "observation_bounds", "register_all", "render_trace",
           "to_offsets"]

V_MAX_PU = 2.0
"""The voltage magnitude (pu) the observation bounds assume no bus exceeds (generous: a
converged power flow on these feeders stays within 0.8-1.2 pu)."""


def to_offsets(action, action_max: float = EnvConfig.action_max) -> np.ndarray:
    """A Gymnasium action in ``[-1, 1]^3`` (the default ``normalize_actions=True`` box) as the
    per-phase breakpoint offsets in pu, ``float32 [3]``: clipped to the box, times ``action_max``
    (the env's ``cfg.action_max``, 0.1 pu by default). E.g. a Stable-Baselines3 policy's
    ``model.predict(obs)[0]`` -> the offsets the defending inverters apply."""
    act = np.asarray(action, dtype=np.float32)
    if act.size != ACT_DIM:
        raise ValueError(f"action must hold {ACT_DIM} offsets (phases a, b, c), got shape {act.shape}")
    return np.clip(act.reshape(ACT_DIM), -1.0, 1.0) * np.float32(action_max)


def observation_bounds(cfg: EnvConfig, s_rated_max_kva: float) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)``, ``float32 [9]``, of the central observation (see the module docstring);
    ``s_rated_max_kva``: the largest inverter rating a scenario of ``cfg`` can draw."""
    vo_max = cfg.vo_gain * cfg.vo_c * (2.0 * V_MAX_PU) ** 2  # |HP(d)| <= 2 |d|, |d| <= V_MAX_PU
    q_max = 2.0 * Q_NORM * max(Q_FLOOR_KW, s_rated_max_kva)  # sqrt(|S^2 - max(10, P)^2|), P <= S
    v_span = 20.0 * (V_MAX_PU - 1.0)
    a = cfg.action_max
    low = np.array([0.0, 0.0, 0.0, -a, -a, -a, -20.0, -20.0, -20.0], dtype=np.float32)
    high = np.array([vo_max, 20.0, q_max, a, a, a, v_span, v_span, v_span], dtype=np.float32)
    return low, high


_TRACE_KEYS = ("sim_time", "v_worst_bus", "vo_worst", "vi_worst", "q_def", "q_att")


class FeederGymEnv(gymnasium.Env):
    """``reset(seed=)`` / ``step(action)`` over a single-scenario :class:`FeederEnv`.

    Args:
        feeder, task: as for :class:`FeederEnv`.
        render_mode: ``None`` or ``"rgb_array"``.
        normalize_actions: actions in ``[-1, 1]`` scaled to ``[-action_max, action_max]``
            (default), or physical offsets in pu (False).
        overrides: :class:`EnvConfig` fields.
    """

    # render_fps: frames are decisions; 4 fps plays a 24-decision episode in 6 s. The env does
    # not reset itself: a vector env resets it on the next step (Gymnasium's default mode).
    metadata = {"render_modes": ["rgb_array"], "render_fps": 4, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        feeder: str = "ieee37",
        task: str = "oscillation",
        *,
        render_mode: str | None = None,
        normalize_actions: bool = True,
        **overrides,
    ):
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"unsupported render_mode {render_mode!r}; choose None or one of "
                f"{self.metadata['render_modes']}"
            )
        if not isinstance(normalize_actions, bool):
            raise ValueError(f"normalize_actions must be True or False, got {normalize_actions!r}")
        if overrides.get("deploy", "central") != "central":
            raise ValueError("the Gymnasium env is the central agent; the deployed mode (one agent per "
                             "inverter) is derbench.make_env(..., deploy='local')")
        self._env = FeederEnv(feeder=feeder, task=task, batch_size=(), **overrides)
        self.render_mode, self.normalize_actions = render_mode, normalize_actions
        cfg = self._env.cfg
        bound = 1.0 if normalize_actions else cfg.action_max
        self.action_space = spaces.Box(-bound, bound, shape=(ACT_DIM,), dtype=np.float32)
        self.observation_space = spaces.Box(*observation_bounds(cfg, self._s_rated_max()),
                                            shape=(OBS_DIM,), dtype=np.float32)
        self._trace: list[dict[str, np.ndarray]] = []  # per decision, kept only for render()
        self._clip_warned = False

    def _s_rated_max(self) -> float:
        """The largest inverter rating (kVA) a scenario can draw: Sbar = sbar_ratio x peak PV x
        pv_level x the largest PV scale (training range or evaluation setting)."""
        cfg = self._env.cfg
        scale = max(max(cfg.pv_scale), cfg.eval_pv_scale)
        return float(self._env.sim.pv_peak.max()) * cfg.sbar_ratio * cfg.pv_level * scale

    @staticmethod
    def _info(td: TensorDict) -> dict:
        info = {k: v.numpy().copy() for k, v in td.get("info").items()}
        info["cost"] = float(td.get("cost").reshape(-1)[0])  # node-seconds outside 0.95-1.05 pu
        return info

    def _record(self, obs: np.ndarray, info: dict, *, first: bool) -> None:
        if self.render_mode is None:
            return
        if first:
            self._trace = []
        row = {k: np.asarray(info[k], dtype=np.float64) for k in _TRACE_KEYS}
        row["offsets"] = obs[3:6].astype(np.float64)  # the offsets in force, pu
        self._trace.append(row)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        inp = None
        if options and "scenario_seed" in options:
            inp = TensorDict({"scenario_seed": torch.tensor(int(options["scenario_seed"]))}, batch_size=[])
        td = self._env.reset(inp)
        obs, info = td.get("observation").numpy().copy(), self._info(td)
        self._record(obs, info, first=True)
        return obs, info

    def _physical(self, action) -> torch.Tensor:
        if self.normalize_actions:
            act = np.asarray(action, dtype=np.float32)
            if not self._clip_warned and act.size == ACT_DIM and bool((np.abs(act) > 1.0 + 1e-6).any()):
                self._clip_warned = True  # once per env (FeederEnv warns for the physical box)
                warnings.warn("FeederGymEnv: actions outside the action space [-1, 1]^3 are clipped "
                              "to it", stacklevel=3)
            return torch.as_tensor(to_offsets(act, self._env.cfg.action_max))
        act = np.asarray(action, dtype=np.float32)
        if act.size != ACT_DIM:
            raise ValueError(f"action must hold {ACT_DIM} offsets (phases a, b, c), got shape {act.shape}")
        return torch.as_tensor(act.reshape(ACT_DIM))  # physical: FeederEnv clips to +-action_max

    def step(self, action):
        td = self._env.step(TensorDict({"action": self._physical(action)}, batch_size=[]))["next"]
        obs, info = td.get("observation").numpy().copy(), self._info(td)
        self._record(obs, info, first=False)
        reward = float(td.get("reward").item())
        return obs, reward, bool(td.get("terminated").item()), bool(td.get("truncated").item()), info

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; make the env with render_mode='rgb_array'"
            )
            return None
        return render_trace(self._trace, self._env.task, self._env.cfg)


def render_trace(trace: list[dict[str, np.ndarray]], task: str, cfg: EnvConfig) -> np.ndarray:
    """The episode figure of ``trace`` (one dict per decision) as ``uint8 [H, W, 3]``.

    Draws on a private Agg canvas: pyplot and the user's backend are left alone.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from derbench.viz.plots import ATTACK_COLOR, DPI, EPISODE_COLUMN_IN, PHASE_COLORS

    fig = Figure(figsize=EPISODE_COLUMN_IN, dpi=DPI)
    canvas = FigureCanvasAgg(fig)
    axes = fig.subplots(4, 1, sharex=True)
    col = {k: np.array([r[k] for r in trace]) for k in (*_TRACE_KEYS, "offsets")} if trace else {}
    t = col.get("sim_time", np.zeros(0))
    end = cfg.attack_end_s if cfg.attack_end_s is not None else cfg.episode_s
    if task in TASKS:
        for ax in axes:
            ax.axvspan(cfg.attack_start_s, end, color=ATTACK_COLOR, alpha=0.08, lw=0)
    if trace:
        for k, ph in enumerate("ABC"):
            c = PHASE_COLORS[k]
            axes[0].plot(t, col["v_worst_bus"][:, k], color=c, lw=1.0, label=f"phase {ph}")
            axes[2].plot(t, col["offsets"][:, k], color=c, lw=1.0, drawstyle="steps-post")
            axes[3].plot(t, (col["q_def"][:, k] + col["q_att"][:, k]) / 1000.0, color=c, lw=1.0)
            axes[3].plot(t, col["q_att"][:, k] / 1000.0, color=c, lw=0.8, ls="--")
        stress = col["vo_worst"] if task == "oscillation" else 100.0 * col["vi_worst"]
        axes[1].plot(t, stress, color=ATTACK_COLOR, lw=1.0)
        axes[0].legend(fontsize=7, loc="lower left")
    titles = (
        "Worst-imbalance bus voltages (pu)",
        "Largest VO" if task == "oscillation" else "Largest VI (%)",
        "Agent offsets (pu)",
        "DER reactive power, Mvar (dashed: attacking parts)",
    )
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
    axes[2].set_ylim(-1.1 * cfg.action_max, 1.1 * cfg.action_max)
    axes[-1].set_xlim(0, cfg.episode_s)  # fixed axes: frames of one episode line up in a video
    axes[-1].set_xlabel("time (s)", fontsize=9)
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
