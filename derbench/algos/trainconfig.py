"""What a training config is: :class:`TrainConfig` (the fields every algorithm shares, its
env overrides ``env``) and one subclass per algorithm, every field documented where it is
declared and checked when the config is made (types, the ``RANGES`` intervals, the env
fields by ``EnvConfig.from_overrides``). :mod:`derbench.algos.config` names, reads and writes
them."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

from derbench.envs.config import EnvConfig
from derbench.envs.engine import from_fuse, resolve
from derbench.envs.scenario import TASKS
from derbench.errors import DerbenchError
from derbench.grid.manifest import feeder_name
from derbench.limits import (
    DIRECTIONS_MAX,
    EPOCHS_MAX,
    HIDDEN_MAX,
    MINIBATCH_MAX,
    ROWS_MAX,
    SCENARIOS_PER_DIRECTION_MAX,
    UPDATE_EPOCHS_MAX,
)
from derbench.typed import check_ranges, coerce_value, did_you_mean

__all__ = [
    "ENV_FIELDS", "SEED_MAX", "AdamARSConfig", "ARSConfig", "PPOConfig", "TrainConfig",
    "unknown_env_field",
]

_NOT_ENV_FIELDS = {
    "extra": "backend options have no TOML form",
    "scenarios": "the run picks them: random draws to train on, the evaluation set to evaluate on",
}
ENV_FIELDS = tuple(f.name for f in dataclasses.fields(EnvConfig) if f.name not in _NOT_ENV_FIELDS)
"""The EnvConfig fields a training config may set."""
SEED_MAX = 2**32 - 1
"""Largest seed: numpy's and torch's generators take it, and ``seed * episodes`` stays far
from int64's limit."""


@dataclass(frozen=True)
class TrainConfig:
    """Fields shared by every algorithm."""

    algo: ClassVar[str] = ""
    #: interval of every numeric field (tuples: of each element); see derbench.typed.interval
    RANGES: ClassVar[dict[str, str]] = {
        "epochs": f"(0, {EPOCHS_MAX}]",
        "seed": f"[0, {SEED_MAX}]",
        "eval_every": f"[0, {EPOCHS_MAX}]",
        "eval_episodes": f"(0, {ROWS_MAX}]",
        "checkpoint_every": f"[0, {EPOCHS_MAX}]",
    }

    task: str = "oscillation"
    """attack to defend against: 'oscillation' (VO) or 'imbalance' (VI)"""
    feeder: str = "ieee37"
    """feeder name passed to derbench.make_env"""
    epochs: int = 100
    """training epochs (ARS: one iteration of 2N rollouts; PPO: one collector batch)"""
    seed: int = 0
    """seeds the algorithm's generators, the torch RNG and the training env"""
    backend: Literal["auto", "opendss", "torch", "compiled"] = "auto"
    """simulation engine of the training and evaluation envs (derbench.envs.engine): 'auto'
    (the fastest present, resolved when the run starts and stored so), 'compiled', 'torch' or
    'opendss' (the reference)"""
    env: dict[str, Any] = field(default_factory=dict, hash=False)
    """EnvConfig overrides of the training and evaluation envs, e.g. ``{"attack_share": 0.3,
    "regulator": "fixed"}`` (a fixed compromised share; fixed regulator taps); fields left
    out keep EnvConfig's defaults"""
    eval_every: int = 5
    """evaluate the deterministic policy every this many epochs (and after the last one); 0: never"""
    eval_episodes: int = 8
    """episodes per evaluation (the fixed evaluation scenarios 0..eval_episodes-1)"""
    checkpoint_every: int = 1
    """write checkpoint.pt and policy.pt every this many epochs (and after the last one)"""

    def __post_init__(self) -> None:
        if isinstance(self.env, dict) and "fuse" in self.env:  # written before the engines had names
            env = dict(self.env)
            try:
                object.__setattr__(self, "backend", from_fuse(self.backend, env.pop("fuse")))
            except ValueError as err:
                raise DerbenchError(f"env.fuse: {err}") from None
            object.__setattr__(self, "env", env)
        _check_types(self)
        object.__setattr__(self, "feeder", feeder_name(self.feeder))  # any case: "IEEE37" -> "ieee37"
        object.__setattr__(self, "env", _checked_env(self.env))
        if self.task not in TASKS:
            raise DerbenchError(f"unknown task {self.task!r}: expected one of {TASKS}")
        check_ranges(self, self.RANGES)

    @property
    def episode_steps(self) -> int:
        """Env steps per episode, the rollout horizon: the run's ``EnvConfig.n_steps``."""
        return EnvConfig.from_overrides(**self.env).n_steps

    def resolved(self, device="cpu") -> TrainConfig:
        """This config with its engine resolved (``"auto"``: the fastest present on ``device``)."""
        try:
            engine = resolve(self.backend, device)
        except ValueError as err:
            raise DerbenchError(str(err)) from None
        return self if engine == self.backend else dataclasses.replace(self, backend=engine)

    def env_overrides(self) -> dict[str, Any]:
        """The EnvConfig fields this config sets (keyword arguments of ``make_env``)."""
        return dict(self.env)


@dataclass(frozen=True)
class ARSConfig(TrainConfig):
    """Augmented Random Search (Mania et al. 2018): plain ascent on the ARS gradient estimate."""

    algo: ClassVar[str] = "ars"
    RANGES: ClassVar[dict[str, str]] = {
        **TrainConfig.RANGES,
        "hidden": f"(0, {HIDDEN_MAX}]",
        "step_size": "(0, inf)",
        "noise": "(0, inf)",
        "directions": f"(0, {DIRECTIONS_MAX}]",
        "top_directions": f"(0, {DIRECTIONS_MAX}]",
        "scenarios_per_direction": f"(0, {SCENARIOS_PER_DIRECTION_MAX}]",
        "std_floor": "[0, inf)",
        "std_min": "[0, inf)",
        "reward_shift": "(-inf, inf)",
        "noise_lr": "(0, inf)",
        "noise_min": "(0, inf)",
        "noise_max": "(0, inf)",
    }
    #: fields left out of to_dict (config.toml, policy.pt, the run's digest) at their default, so
    #: configs from before them keep their bytes and digests
    OMIT_AT_DEFAULT: ClassVar[frozenset[str]] = frozenset(
        {"noise_adapt", "noise_lr", "noise_min", "noise_max"}
    )

    policy: Literal["linear", "mlp"] = "linear"
    """policy network: 'linear' (a = M x, no bias) or 'mlp' (zero-initialised)"""
    hidden: tuple[int, ...] = (16, 16)
    """hidden layer sizes of the MLP policy"""
    activation: Literal["tanh", "relu", "elu"] = "tanh"
    """activation of the MLP policy's hidden layers"""
    squash: Literal["tanh", "clip"] = "clip"
    """map the network output into the action bounds: 'clip' or 'tanh' (tanh * high)"""
    step_size: float = 3e-3
    """alpha: the step size (ARS) or Adam's learning rate (Adam-ARS)"""
    noise: float = 1e-2
    """nu: standard deviation of the parameter perturbations"""
    directions: int = 8
    """N: directions per iteration; the training env has 2 N S rows"""
    top_directions: int | None = None
    """b: best directions used in the update (1..N); None uses all N"""
    scenarios_per_direction: int = 1
    """S: scenarios each +/- pair is evaluated on (its reward is their mean)"""
    shared_scenarios: bool = False
    """all directions of an iteration see the same S scenarios (not only the +/- pair)"""
    normalize_states: bool = True
    """ARS-V2 running mean/std state normalisation (False: V1, no normalisation)"""
    std_floor: float = 1e-7
    """state features whose std is below this are zeroed by the normaliser (when std_min is below it)"""
    std_min: float = 0.1
    """the normaliser divides by max(std, std_min); PyCIGAR's ARS code: 0.1 (variance >= 1e-2); 0: off"""
    reward_shift: float = 0.0
    """subtracted from every training step's reward (the reference code's --shift)"""
    noise_adapt: Literal["none", "snes"] = "none"
    """adapt nu after every iteration: 'none' (fixed nu) or 'snes' (separable NES's scale update,
    nu *= exp(noise_lr / 2 * G) from the rank utilities of the 2N rewards; derbench.algos.noise)"""
    noise_lr: float | None = None
    """learning rate of the 'snes' nu update; None: SNES's (3 + ln d) / (5 sqrt d), d = policy parameters"""
    noise_min: float | None = None
    """lower bound of the adapted nu ('snes' only); None: noise / 10"""
    noise_max: float | None = None
    """upper bound of the adapted nu ('snes' only); None: noise * 10"""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_noise_adapt()
        if self.top_directions is not None and not 1 <= self.top_directions <= self.directions:
            raise DerbenchError(
                f"top_directions must be in 1..directions={self.directions}, got {self.top_directions}"
            )
        if self.policy == "mlp" and (not self.hidden or any(h <= 0 for h in self.hidden)):
            raise DerbenchError(f"hidden must be a list of positive sizes, got {self.hidden}")

    def _check_noise_adapt(self) -> None:
        if self.noise_adapt == "none":
            given = [k for k in ("noise_lr", "noise_min", "noise_max") if getattr(self, k) is not None]
            if given:
                raise DerbenchError(f"{', '.join(given)} only apply with noise_adapt = 'snes' "
                                    "(noise_adapt is 'none': nu stays fixed)")
            return
        lo, hi = self.noise_bounds
        if not lo <= self.noise <= hi:
            raise DerbenchError(f"noise_min <= noise <= noise_max is needed, got {lo} <= "
                                f"{self.noise} <= {hi}")

    @property
    def noise_bounds(self) -> tuple[float, float]:
        """``(noise_min, noise_max)`` of the adapted nu, the defaults filled in."""
        lo = self.noise / 10 if self.noise_min is None else self.noise_min
        hi = self.noise * 10 if self.noise_max is None else self.noise_max
        return lo, hi


@dataclass(frozen=True)
class AdamARSConfig(ARSConfig):
    """Adam-ARS (the paper's Algorithm 2): the ARS gradient estimate fed to torch.optim.Adam."""

    algo: ClassVar[str] = "adam-ars"
    RANGES: ClassVar[dict[str, str]] = {
        **ARSConfig.RANGES,
        "adam_beta1": "[0, 1)",
        "adam_beta2": "[0, 1)",
        "adam_eps": "(0, inf)",
    }

    adam_beta1: float = 0.9
    """Adam's first-moment decay (beta_0 in the paper's tables)"""
    adam_beta2: float = 0.999
    """Adam's second-moment decay (beta_1 in the paper's tables)"""
    adam_eps: float = 1e-8
    """Adam's epsilon (lambda_ADAM)"""


@dataclass(frozen=True)
class PPOConfig(TrainConfig):
    """PPO (clipped objective) with TorchRL's Collector, GAE and ClipPPOLoss."""

    algo: ClassVar[str] = "ppo"
    RANGES: ClassVar[dict[str, str]] = {
        **TrainConfig.RANGES,
        "hidden": f"(0, {HIDDEN_MAX}]",
        "lr": "(0, inf)",
        "gamma": "[0, 1]",
        "lmbda": "[0, 1]",
        "clip_epsilon": "(0, inf)",
        "episodes_per_epoch": f"(0, {ROWS_MAX}]",
        "update_epochs": f"(0, {UPDATE_EPOCHS_MAX}]",
        "minibatch_size": f"(0, {MINIBATCH_MAX}]",
        "entropy_coeff": "[0, inf)",
        "critic_coeff": "[0, inf)",
        "max_grad_norm": "[0, inf)",
        "init_log_std": "[-20, 2]",
    }

    hidden: tuple[int, ...] = (16, 16)
    """hidden layer sizes of the actor and the critic"""
    activation: Literal["tanh", "relu", "elu"] = "tanh"
    """activation of the hidden layers"""
    lr: float = 1e-3
    """Adam learning rate of actor and critic"""
    gamma: float = 0.5
    """discount factor"""
    lmbda: float = 0.95
    """GAE lambda"""
    clip_epsilon: float = 0.1
    """PPO clip range"""
    episodes_per_epoch: int = 8
    """episodes collected per epoch (the env batch size; one episode per row)"""
    update_epochs: int = 10
    """passes over each epoch's data"""
    minibatch_size: int = 48
    """transitions per gradient step"""
    entropy_coeff: float = 1e-3
    """weight of the entropy bonus"""
    critic_coeff: float = 1.0
    """weight of the value loss"""
    max_grad_norm: float = 1.0
    """gradient-norm clip (0 disables)"""
    init_log_std: float = 0.0
    """initial log std of the (pre-tanh) Gaussian"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.hidden or any(h <= 0 for h in self.hidden):
            raise DerbenchError(f"hidden must be a list of positive sizes, got {self.hidden}")
        if self.env.get("deploy") == "local":
            raise DerbenchError(
                "env.deploy = 'local' trains with ARS / Adam-ARS (one shared linear or MLP policy per "
                "inverter); PPO's critic and log-probabilities would need a multi-agent form"
            )


# ---------------------------------------------------------------------- checks
def unknown_env_field(key: str) -> str:
    if key in _NOT_ENV_FIELDS:
        return f"env.{key} cannot be set in a training config: {_NOT_ENV_FIELDS[key]}"
    return f"unknown env field {key!r}{did_you_mean(key, ENV_FIELDS, prefix='env.')} (fields: {', '.join(ENV_FIELDS)})"


def _checked_env(env: dict[str, Any]) -> dict[str, Any]:
    """``env`` with EnvConfig's checked values, sorted by name: a bad env field fails when the
    config is made, not when the run builds its env. A None that is EnvConfig's default sets
    nothing and is dropped; another None has no TOML form."""
    for key in env:
        if key not in ENV_FIELDS:
            raise DerbenchError(unknown_env_field(key))
    try:
        checked = EnvConfig.from_overrides(**env)
    except ValueError as err:
        raise DerbenchError(f"env: {err}") from None
    default = EnvConfig()
    for key in env:
        if env[key] is None and getattr(default, key) is not None:
            raise DerbenchError(f"env.{key} = None cannot be written to a run's config.toml (TOML has no null)")
    return {key: getattr(checked, key) for key in sorted(env) if env[key] is not None}


def _check_types(cfg: TrainConfig) -> None:
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        coerced = coerce_value(f.name, value, hints[f.name])
        if coerced is not value:
            object.__setattr__(cfg, f.name, coerced)
