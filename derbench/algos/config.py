"""Training configs by name, from files and overrides, and a run's identity.

* :class:`ARSConfig` (``algo = "ars"``) and :class:`AdamARSConfig` (``algo = "adam-ars"``) and
  :class:`PPOConfig` (``algo = "ppo"``) share :class:`TrainConfig`'s fields (the dataclasses
  live in :mod:`derbench.algos.trainconfig`; import them from here); SAC's lives in its module,
  :mod:`derbench.algos.sac`. :func:`config_class` finds each by name in the registry
  (:mod:`derbench.algos.registry`); ``ALGOS`` is the registry's names.
* :func:`paper_config` reads the paper's values for an algorithm and a task (Tables 1 and 2 of
  the appendix) from ``derbench/configs/<task>.toml``, the only copy; :func:`preset_config`
  adds a named configuration's (``derbench/configs/derbench.toml``).
* ``TrainConfig.env`` holds the run's :class:`~derbench.envs.config.EnvConfig` overrides
  (``env.<field>=value``, an ``[env]`` table), checked by ``EnvConfig.from_overrides``; the
  rollout horizon ``episode_steps`` is derived from them.
* :func:`apply_overrides` takes ``field=value`` strings (the CLI's ``--set``), :func:`from_dict`
  takes TOML tables; both type-check every value and reject unknown fields with a suggestion.
* :func:`to_toml` / :func:`load_toml` write and read a config file.
* Every value is checked when a config is made; errors are :class:`DerbenchError` naming the
  field.
* :func:`run_identity` names a run (algorithm, task, feeder, seed, config digest) for its
  checkpoints and policy files.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import typing
from pathlib import Path
from typing import Any

from derbench.algos import registry
from derbench.algos.trainconfig import (
    ENV_FIELDS,
    SEED_MAX,
    AdamARSConfig,
    ARSConfig,
    PPOConfig,
    TrainConfig,
    unknown_env_field,
)
from derbench.envs.config import EnvConfig
from derbench.envs.scenario import TASKS
from derbench.errors import DerbenchError
from derbench.tomlfile import dumps, read_toml
from derbench.typed import coerce_value, did_you_mean, parse_string

__all__ = [  # and ALGOS, the registry's names when read (module __getattr__)
    "TASKS",
    "CONFIG_DIR",
    "ENV_FIELDS",
    "PRESETS",
    "SEED_MAX",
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


def __getattr__(name: str):
    if name == "ALGOS":  # read when asked: an algorithm registered later is among them
        return registry.names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def config_class(algo: str) -> type[TrainConfig]:
    """The config dataclass of ``algo`` (a name in :mod:`derbench.algos.registry`)."""
    return registry.get(algo).config_class()


def paper_config(algo: str, task: str, **overrides: Any) -> TrainConfig:
    """The paper's hyperparameters for ``algo`` on ``task`` (the ``[<algo>]`` table of
    ``CONFIG_DIR/<task>.toml``), with keyword overrides."""
    cls = config_class(algo)
    if task not in TASKS:
        raise DerbenchError(f"unknown task {task!r}: expected one of {TASKS}")
    path = CONFIG_DIR / f"{task}.toml"
    table = read_toml(path).get(algo)
    if table is None and not registry.get(algo).tables:
        table = {}  # an algorithm without task tables: its class's defaults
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
    """``{"algo": ..., field: value, "env": {...}}`` with tuples as lists (JSON/TOML friendly).

    Fields named in the class's ``OMIT_AT_DEFAULT`` are left out while at their default (they
    came after runs were cached: those keep their ``config.toml``, ``policy.pt`` and digest)."""
    out: dict[str, Any] = {"algo": cfg.algo}
    omit = getattr(cfg, "OMIT_AT_DEFAULT", frozenset())
    for f in dataclasses.fields(cfg):
        if f.name in omit and getattr(cfg, f.name) == f.default:
            continue  # a newer field at its default: older configs keep their bytes and digest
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
        if name == "fuse":  # from before the engines had names: TrainConfig maps it, in one line
            return key, parse_string(key, raw, bool)
        if name not in ENV_FIELDS:
            raise DerbenchError(unknown_env_field(name))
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
    """Read a config file: a flat file written by :func:`to_toml` (or by derbench before the
    ``[env]`` table), or one ``[section]`` of it."""
    path = Path(path)
    data = read_toml(path)
    if section is not None:
        if section not in data or not isinstance(data[section], dict):
            raise DerbenchError(f"{path}: no [{section}] table (tables: {sorted(data)})")
        data = data[section]
    if algo is not None:
        data.setdefault("algo", algo)
    steps = _upgrade(data)
    cfg = from_dict(None, data)
    if steps is not None and steps != cfg.episode_steps:
        raise DerbenchError(
            f"{path}: episode_steps = {steps!r} is no longer a field; the horizon is the env's "
            f"({cfg.episode_steps} steps here): set env.episode_s instead"
        )
    return cfg


def _upgrade(data: dict[str, Any]) -> Any:
    """Move a file's fields from before the ``[env]`` table into it (``attack_share`` and
    ``regulator`` were top-level fields; so they keep their runs' digests and resume) and
    return its ``episode_steps`` (None when it has none), which must match the env's."""
    if not isinstance(data.get("env", {}), dict):
        return None  # from_dict names the bad table
    for key in ("attack_share", "regulator"):
        if key in data:
            data.setdefault("env", {})[key] = data.pop(key)
    return data.pop("episode_steps", None)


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


def _unknown_field(cls: type, key: str) -> str:
    if key == "episode_steps":
        return ("episode_steps is derived from the env: ceil(env.episode_s / env.step_s); "
                "set env.episode_s (e.g. env.episode_s=90 for 3 steps)")
    if key == "env":
        return "env is a table of env fields: set each as env.<field>=value (e.g. env.s_u=0.5)"
    if key in ENV_FIELDS:
        return f"{key!r} is an env field: set it as env.{key} (an [env] table in a TOML file)"
    names = [f.name for f in dataclasses.fields(cls)]
    return f"unknown config field {key!r} for {cls.algo}{did_you_mean(key, names)} (fields: {', '.join(names)})"
