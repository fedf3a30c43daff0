"""Typed training configs: one dataclass per algorithm, every field documented where it is declared.

* :class:`ARSConfig` (``algo = "ars"``) and :class:`AdamARSConfig` (``algo = "adam-ars"``) and
  :class:`PPOConfig` (``algo = "ppo"``) share :class:`TrainConfig`'s fields.
* :func:`paper_config` reads the paper's values for an algorithm and a task (Tables 1 and 2 of
  the appendix) from ``derbench/configs/<task>.toml``, the only copy; :func:`preset_config`
  adds a named configuration's (``derbench/configs/derbench.toml``).
* ``TrainConfig.env`` holds the run's :class:`~derbench.envs.config.EnvConfig` overrides
  (``env.<field>=value``, an ``[env]`` table), checked by ``EnvConfig.from_overrides``; the
  rollout horizon ``episode_steps`` is derived from them.
* :func:`apply_overrides` takes ``field=value`` strings (the CLI's ``--set``), :func:`from_dict`
  takes TOML tables; both type-check every value and reject unknown fields with a suggestion.
* :func:`to_toml` / :func:`load_toml` write and read a config file.
* Every numeric field is checked (finite, inside the interval of the class's ``RANGES``
  table) by :func:`derbench.typed.check_ranges`; errors are :class:`DerbenchError` naming the
  field.
* :func:`run_identity` names a run (algorithm, task, feeder, seed, config digest) for its
  checkpoints and policy files.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

from derbench.envs.config import EnvConfig
from derbench.envs.scenario import TASKS
from derbench.errors import DerbenchError
from derbench.tomlfile import dumps, read_toml
from derbench.typed import check_ranges, coerce_value, parse_string

__all__ = [
    "ALGOS",
    "TASKS",
    "CONFIG_DIR",
    "ENV_FIELDS",
    "ARSConfig",
    "AdamARSConfig",
    "PPOConfig",
    "TrainConfig",
    "apply_overrides",
    "config_class",
    "from_dict",
    "load_toml",
    "paper_config",
    "preset_config",
    "preset_overrides",
    "read_toml",
    "run_identity",
    "to_dict",
    "to_toml",
]

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
"""The package's config files: ``<task>.toml`` (the paper's values, one ``[<algo>]`` table
each) and ``<preset>.toml`` (a named configuration's fields, ``[<task>.<algo>]`` tables)."""
ENV_FIELDS = tuple(f.name for f in dataclasses.fields(EnvConfig) if f.name != "extra")
"""The EnvConfig fields a training config may set (``extra``, backend options, has no TOML form)."""
SEED_MAX = 2**32 - 1
"""Largest seed: numpy's and torch's generators take it, and ``seed * episodes`` stays far
from int64's limit."""


@dataclass(frozen=True)
class TrainConfig:
    """Fields shared by every algorithm."""

    algo: ClassVar[str] = ""
    #: interval of every numeric field (tuples: of each element); see derbench.typed.interval
    RANGES: ClassVar[dict[str, str]] = {
        "epochs": "(0, inf)",
        "seed": f"[0, {SEED_MAX}]",
        "eval_every": "[0, inf)",
        "eval_episodes": "(0, inf)",
        "checkpoint_every": "[0, inf)",
    }

    task: str = "oscillation"
    """attack to defend against: 'oscillation' (VO) or 'imbalance' (VI)"""
    feeder: str = "ieee37"
    """feeder name passed to derbench.make_env"""
    epochs: int = 100
    """training epochs (ARS: one iteration of 2N rollouts; PPO: one collector batch)"""
    seed: int = 0
    """seeds the algorithm's generators, the torch RNG and the training env"""
    backend: Literal["opendss", "torch"] = "opendss"
    """power-flow backend of the training and evaluation envs"""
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
        _check_types(self)
        object.__setattr__(self, "env", _checked_env(self.env))
        if self.task not in TASKS:
            raise DerbenchError(f"unknown task {self.task!r}: expected one of {TASKS}")
        check_ranges(self, self.RANGES)

    @property
    def episode_steps(self) -> int:
        """Env steps per episode, the rollout horizon: the run's ``EnvConfig.n_steps``."""
        return EnvConfig.from_overrides(**self.env).n_steps

    def env_overrides(self) -> dict[str, Any]:
        """The EnvConfig fields this config sets (keyword arguments of ``make_env``)."""
        return dict(self.env)


@dataclass(frozen=True)
class ARSConfig(TrainConfig):
    """Augmented Random Search (Mania et al. 2018): plain ascent on the ARS gradient estimate."""

    algo: ClassVar[str] = "ars"
    RANGES: ClassVar[dict[str, str]] = {
        **TrainConfig.RANGES,
        "hidden": "(0, inf)",
        "step_size": "(0, inf)",
        "noise": "(0, inf)",
        "directions": "(0, inf)",
        "top_directions": "(0, inf)",
        "scenarios_per_direction": "(0, inf)",
        "std_floor": "[0, inf)",
        "std_min": "[0, inf)",
        "reward_shift": "(-inf, inf)",
    }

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

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.top_directions is not None and not 1 <= self.top_directions <= self.directions:
            raise DerbenchError(
                f"top_directions must be in 1..directions={self.directions}, got {self.top_directions}"
            )
        if self.policy == "mlp" and (not self.hidden or any(h <= 0 for h in self.hidden)):
            raise DerbenchError(f"hidden must be a list of positive sizes, got {self.hidden}")

    @property
    def optimizer(self) -> str:
        return "sgd"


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

    @property
    def optimizer(self) -> str:
        return "adam"


@dataclass(frozen=True)
class PPOConfig(TrainConfig):
    """PPO (clipped objective) with TorchRL's Collector, GAE and ClipPPOLoss."""

    algo: ClassVar[str] = "ppo"
    RANGES: ClassVar[dict[str, str]] = {
        **TrainConfig.RANGES,
        "hidden": "(0, inf)",
        "lr": "(0, inf)",
        "gamma": "[0, 1]",
        "lmbda": "[0, 1]",
        "clip_epsilon": "(0, inf)",
        "episodes_per_epoch": "(0, inf)",
        "update_epochs": "(0, inf)",
        "minibatch_size": "(0, inf)",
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


_CLASSES: dict[str, type[TrainConfig]] = {
    "adam-ars": AdamARSConfig,
    "ars": ARSConfig,
    "ppo": PPOConfig,
}
ALGOS = tuple(_CLASSES)


def config_class(algo: str) -> type[TrainConfig]:
    """The config dataclass of ``algo`` ('adam-ars', 'ars' or 'ppo')."""
    try:
        return _CLASSES[algo]
    except KeyError:
        raise DerbenchError(f"unknown algorithm {algo!r}: expected one of {sorted(ALGOS)}") from None


def paper_config(algo: str, task: str, **overrides: Any) -> TrainConfig:
    """The paper's hyperparameters for ``algo`` on ``task`` (the ``[<algo>]`` table of
    ``CONFIG_DIR/<task>.toml``), with keyword overrides."""
    cls = config_class(algo)
    if task not in TASKS:
        raise DerbenchError(f"unknown task {task!r}: expected one of {TASKS}")
    path = CONFIG_DIR / f"{task}.toml"
    table = read_toml(path).get(algo)
    if not isinstance(table, dict):
        raise DerbenchError(f"{path} has no [{algo}] table")
    return from_dict(cls, {**table, "task": task, **overrides})


PRESETS = ("paper", "derbench")
"""Named configurations: the paper's hyperparameters, and derbench's (the paper's plus the
fields of ``derbench/configs/derbench.toml`` for the targets the paper's setting misses)."""


def preset_overrides(preset: str, algo: str, task: str) -> dict[str, Any]:
    """The fields the named configuration ``preset`` sets on top of the paper's."""
    if preset not in PRESETS:
        raise DerbenchError(f"unknown configuration {preset!r}: expected one of {PRESETS}")
    if preset == "paper":
        return {}
    return dict(read_toml(CONFIG_DIR / f"{preset}.toml").get(task, {}).get(algo, {}))


def preset_config(preset: str, algo: str, task: str, **overrides: Any) -> TrainConfig:
    """:func:`paper_config` with the named configuration's fields, then ``overrides``."""
    return paper_config(algo, task, **{**preset_overrides(preset, algo, task), **overrides})


# ------------------------------------------------------------------------- conversion
def to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """``{"algo": ..., field: value, "env": {...}}`` with tuples as lists (JSON/TOML friendly)."""
    out: dict[str, Any] = {"algo": cfg.algo}
    for f in dataclasses.fields(cfg):
        out[f.name] = _plain(getattr(cfg, f.name))
    return out


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return list(value) if isinstance(value, tuple) else value


def from_dict(cls: type[TrainConfig] | None, data: dict[str, Any]) -> TrainConfig:
    """Build a config from plain data, checking names and types.

    ``cls=None`` picks the class from ``data["algo"]``. An ``"algo"`` entry must match ``cls``.
    """
    data = dict(data)
    algo = data.pop("algo", None)
    if cls is None:
        if algo is None:
            raise DerbenchError("the config does not say which algorithm it is for (no 'algo' field)")
        cls = config_class(str(algo))
    elif algo is not None and algo != cls.algo:
        raise DerbenchError(f"config is for algorithm {algo!r}, expected {cls.algo!r}")
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            raise DerbenchError(_unknown_field(cls, key))
    hints = typing.get_type_hints(cls)
    kwargs = {key: coerce_value(key, value, hints[key]) for key, value in data.items()}
    return cls(**kwargs)


def apply_overrides(cfg: TrainConfig, overrides: list[str] | dict[str, Any]) -> TrainConfig:
    """A copy of ``cfg`` with ``["field=value", "env.field=value", ...]`` (strings, parsed by
    type) or a dict (``{"seed": 3, "env.s_u": 0.5}``; an ``"env"`` dict) applied. Env fields
    are added to the config's own."""
    if isinstance(overrides, dict):
        items = dict(overrides)
    else:
        items = dict(_parse_override(type(cfg), text) for text in overrides)
    base = to_dict(cfg)
    if isinstance(items.get("env"), dict):
        base["env"].update(items.pop("env"))
    for key in [k for k in items if isinstance(k, str) and k.startswith("env.")]:
        base["env"][key.removeprefix("env.")] = items.pop(key)
    base.update(items)
    return from_dict(type(cfg), base)


def _parse_override(cls: type[TrainConfig], text: str) -> tuple[str, Any]:
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key:
        raise DerbenchError(f"override {text!r} is not of the form field=value")
    if key.startswith("env."):
        name = key.removeprefix("env.")
        if name not in ENV_FIELDS:
            raise DerbenchError(_unknown_env_field(name))
        return key, parse_string(key, raw, typing.get_type_hints(EnvConfig)[name])
    if key not in {f.name for f in dataclasses.fields(cls)} or key == "env":
        raise DerbenchError(_unknown_field(cls, key))
    return key, parse_string(key, raw, typing.get_type_hints(cls)[key])


def to_toml(cfg: TrainConfig) -> str:
    """The config as a TOML document, its env overrides an ``[env]`` table (``None`` fields are
    left out: they are the defaults)."""
    return dumps(to_dict(cfg), header=f"derbench training config ({cfg.algo})")


def load_toml(
    path: str | Path, *, section: str | None = None, algo: str | None = None
) -> TrainConfig:
    """Read a config file: a flat file written by :func:`to_toml`, or one ``[section]`` of it."""
    path = Path(path)
    data = read_toml(path)
    if section is not None:
        if section not in data or not isinstance(data[section], dict):
            raise DerbenchError(f"{path}: no [{section}] table (tables: {sorted(data)})")
        data = data[section]
    if algo is not None:
        data.setdefault("algo", algo)
    return from_dict(None, data)


def run_identity(cfg: TrainConfig) -> dict[str, Any]:
    """What names a run: algorithm, task, feeder, seed and a digest of the whole config.

    ``epochs`` is left out of the digest: a resumed run may raise it.
    """
    fields = {k: v for k, v in to_dict(cfg).items() if k != "epochs"}
    # attack_share, regulator and episode_steps were top-level fields before the env table:
    # hashed there, a config that sets no other env field keeps its digest (its cached runs)
    env = fields.pop("env")
    fields.update(attack_share=env.pop("attack_share", None), regulator=env.pop("regulator", None),
                  episode_steps=cfg.episode_steps)
    if env:
        fields["env"] = env
    text = json.dumps(fields, sort_keys=True, separators=(",", ":"))
    return {
        "algo": cfg.algo,
        "task": cfg.task,
        "feeder": cfg.feeder,
        "seed": cfg.seed,
        "config_sha256": hashlib.sha256(text.encode()).hexdigest(),
    }


# ---------------------------------------------------------------------- type checking
def _unknown_field(cls: type, key: str) -> str:
    if key == "episode_steps":
        return ("episode_steps is derived from the env: ceil(env.episode_s / env.step_s); "
                "set env.episode_s (e.g. env.episode_s=90 for 3 steps)")
    if key == "env":
        return "env is a table of env fields: set each as env.<field>=value (e.g. env.s_u=0.5)"
    if key in ENV_FIELDS:
        return f"{key!r} is an env field: set it as env.{key} (an [env] table in a TOML file)"
    names = [f.name for f in dataclasses.fields(cls)]
    close = difflib.get_close_matches(str(key), names, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"unknown config field {key!r} for {cls.algo}{hint} (fields: {', '.join(names)})"


def _unknown_env_field(key: str) -> str:
    close = difflib.get_close_matches(str(key), ENV_FIELDS, n=1)
    hint = f"; did you mean 'env.{close[0]}'?" if close else ""
    return f"unknown env field {key!r}{hint} (fields: {', '.join(ENV_FIELDS)})"


def _checked_env(env: dict[str, Any]) -> dict[str, Any]:
    """``env`` with EnvConfig's checked values, sorted by name: a bad env field fails when the
    config is made, not when the run builds its env. A None that is EnvConfig's default sets
    nothing and is dropped; another None has no TOML form."""
    for key in env:
        if key not in ENV_FIELDS:
            raise DerbenchError(_unknown_env_field(key))
    try:
        checked = EnvConfig.from_overrides(**env)
    except ValueError as err:
        raise DerbenchError(f"env: {err}") from None
    default = EnvConfig()
    for key in env:
        if env[key] is None and getattr(default, key) is not None:
            raise DerbenchError(f"env.{key} = None cannot be written to a run's config.toml")
    return {key: getattr(checked, key) for key in sorted(env) if env[key] is not None}


def _check_types(cfg: TrainConfig) -> None:
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        coerced = coerce_value(f.name, value, hints[f.name])
        if coerced is not value:
            object.__setattr__(cfg, f.name, coerced)
