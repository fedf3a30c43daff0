"""Any agent in: a policy SPEC -> a callable on the env's TensorDicts.

SPEC is one of

* ``none``: no defence (the default curves);
* a derbench policy: a run folder (its ``policy.pt``) or a ``policy.pt`` file, loaded as
  ``derbench evaluate --policy`` loads it (:func:`derbench.algos.load_policy`, digest-checked;
  trained for the task's attack, any feeder);
* a saved TorchRL ``TensorDictModule`` (``torch.save(module, "agent.pt")``) reading
  ``"observation"`` and writing ``"action"``. Loading one runs its pickled code: score only
  files you trust;
* a Stable-Baselines3 model zip (``model.save("agent.zip")``), its algorithm read from the
  file (or forced: ``sb3:SAC:agent.zip``); a ``vecnormalize.pkl`` beside it is applied to the
  observations (``VecNormalize`` statistics, not updated); an action box of ``[-1, 1]``
  (the Gymnasium env's ``normalize_actions=True``, its default) is scaled by ``action_max``
  to the per-phase offsets in pu, a box of ``[-action_max, action_max]`` taken as it is;
* ``module:function`` (or ``path/to/file.py:function``), a callable on arrays
  (``numpy [B, 9] -> [B, 3]``, the default), on TensorDicts (a ``TensorDictModuleBase``, or a
  function whose first parameter is annotated ``TensorDict`` / ``TensorDictBase``; it returns
  the TensorDict with ``"action"`` or the action tensor) or a ``torch.nn.Module`` on tensors.

Every agent's output is checked: an action that is not ``[B, 3]`` (one offset per phase
a, b, c) is one clear line, a non-finite one too; actions outside ``[-action_max,
action_max]`` are clipped, with one warning.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import json
import pickle
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from derbench.envs.feeder_env import ACT_DIM, OBS_DIM
from derbench.errors import DerbenchError, quoted

__all__ = ["Agent", "as_agent", "load_agent"]

SB3_ALGOS = ("PPO", "A2C", "SAC", "TD3", "DDPG", "DQN")


class Agent:
    """A TensorDict policy around one agent: ``agent(td)`` sets ``td["action"]`` ``[B, 3]``.

    ``kind``: ``"tensordict"`` (``fn(td)``), ``"arrays"`` (``fn(numpy obs) -> numpy``),
    ``"tensor"`` (``fn(tensor obs) -> tensor``); ``scale`` multiplies the agent's actions
    (a unit box to pu)."""

    def __init__(self, fn, kind: str, *, name: str, action_max: float = 0.1, scale: float = 1.0,
                 description: dict | None = None) -> None:
        if kind not in ("tensordict", "arrays", "tensor"):
            raise ValueError(f"unknown agent kind {kind!r}")
        self.fn, self.kind, self.name = fn, kind, name
        self.action_max, self.scale = float(action_max), float(scale)
        self.description = {"spec": name, "kind": kind, **(description or {})}
        self._warned = False

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get("observation")
        if self.kind == "tensordict":
            out = self.fn(td.clone(False))
            action = out.get("action") if isinstance(out, TensorDictBase) else out
        elif self.kind == "tensor":
            action = self.fn(obs)
        else:
            action = self.fn(obs.detach().cpu().numpy())
        action = self._check(action, tuple(obs.shape[:-1]))
        return td.set("action", action.to(device=obs.device))

    def probe(self) -> None:
        """Call the agent once on a zero observation ``[2, 9]``: an action of the wrong shape
        is refused before any episode is simulated."""
        from tensordict import TensorDict

        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            warned = self._warned
            self(TensorDict({"observation": torch.zeros(2, OBS_DIM)}, batch_size=[2]))
            self._warned = warned

    def _check(self, action: Any, batch: tuple[int, ...]) -> torch.Tensor:
        try:
            a = torch.as_tensor(np.asarray(action) if not isinstance(action, torch.Tensor) else action)
        except Exception:  # noqa: BLE001 (whatever the agent returned)
            raise DerbenchError(f"policy {self.name} returned {type(action).__name__}, not an action array") from None
        want = (*batch, ACT_DIM)
        if tuple(a.shape) != want:
            if a.numel() == int(np.prod(want)) and a.shape[-1:] == (ACT_DIM,):
                a = a.reshape(want)  # e.g. [3] for one row
            else:
                raise DerbenchError(
                    f"policy {self.name} returned actions of shape {list(a.shape)}, expected "
                    f"{list(want)} (one breakpoint offset per phase a, b, c for each of the batch's rows)")
        a = a.detach().to(torch.float32) * self.scale
        if not torch.isfinite(a).all():
            raise DerbenchError(f"policy {self.name} returned NaN or inf actions")
        m = self.action_max
        if bool((a.abs() > m * (1 + 1e-6)).any()) and not self._warned:
            warnings.warn(f"policy {self.name}: actions outside [-{m:g}, {m:g}] pu are clipped to the box",
                          stacklevel=3)
            self._warned = True
        return a.clamp(-m, m)


def as_agent(obj, *, task: str, action_max: float = 0.1) -> Agent | None:
    """An :class:`Agent` of a SPEC string (:func:`load_agent`), an Agent, or a Python callable
    (kinds as for ``module:function``); None (or ``"none"``) is no defence."""
    if obj is None or isinstance(obj, Agent) or hasattr(obj, "for_entries"):
        return obj  # for_entries: an actor bound per env group (the reference rows)
    if isinstance(obj, str | Path):
        return load_agent(str(obj), task=task, action_max=action_max)
    if not callable(obj):
        raise DerbenchError(f"policy {obj!r} is neither a spec nor a callable")
    name = getattr(obj, "__qualname__", None) or type(obj).__name__
    if isinstance(obj, TensorDictModuleBase):
        kind = "tensordict"
    elif isinstance(obj, torch.nn.Module):
        kind = "tensor"
    else:
        kind = _callable_kind(obj)
    return Agent(obj, kind, name=name, action_max=action_max, description={"format": "python object"})


def load_agent(spec: str, *, task: str, action_max: float = 0.1) -> Agent | None:
    """The :class:`Agent` of ``spec`` (see the module docstring); None for ``none``."""
    spec = str(spec).strip()
    if not spec or "\0" in spec:
        raise DerbenchError(f"policy {spec!r} is not a policy spec")
    if spec == "none":
        return None
    common = dict(name=spec, action_max=action_max)
    if spec.startswith("sb3:"):
        _, algo, path = spec.split(":", 2) if spec.count(":") >= 2 else (None, None, spec[4:])
        return _sb3(Path(path), algo, **common)
    path = Path(spec)
    if path.is_dir():
        if (path / "policy.pt").is_file():
            return _derbench_policy(path / "policy.pt", task, **common)
        raise DerbenchError(f"policy folder {spec!r} holds no policy.pt")
    if path.is_file():
        if path.suffix == ".zip" and not _is_torch_zip(path):
            return _sb3(path, None, **common)
        return _torch_file(path, task, **common)
    if ":" in spec:
        return _callable(spec, **common)
    raise DerbenchError(f"policy {spec!r} is not 'none', a file, a run folder or module:function")


def _is_torch_zip(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as z:
            return any(n.endswith("data.pkl") for n in z.namelist())
    except zipfile.BadZipFile:
        return False


def _derbench_policy(path: Path, task: str, **common) -> Agent:
    from derbench.algos import load_policy

    module, meta = load_policy(path, expect_obs_dim=OBS_DIM, expect_task=task)
    if meta.get("action_dim") != ACT_DIM:
        raise DerbenchError(f"{path}: the policy sets {meta.get('action_dim')} offsets, the task needs {ACT_DIM}")
    desc = {"format": "derbench.policy", **{k: meta.get(k) for k in ("algo", "feeder", "seed", "epoch")}}
    return Agent(module, "tensordict", description=desc, **common)


def _torch_file(path: Path, task: str, **common) -> Agent:
    from derbench.algos.checkpoint import POLICY_FORMAT, load_file

    try:
        data = load_file(path)  # weights only: a derbench policy file loads here
    except DerbenchError:
        data = None
    if isinstance(data, dict) and data.get("format") == POLICY_FORMAT:
        return _derbench_policy(path, task, **common)
    try:  # a pickled module (runs its code: trusted files only)
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001
        raise DerbenchError(f"{path} is neither a derbench policy nor a saved TorchRL module "
                            f"({type(err).__name__}: {quoted(err)})") from None
    if isinstance(obj, TensorDictModuleBase):
        obj.eval()
        return Agent(obj, "tensordict", description={"format": "torchrl.TensorDictModule"}, **common)
    if isinstance(obj, torch.nn.Module):
        obj.eval()
        return Agent(obj, "tensor", description={"format": "torch.nn.Module"}, **common)
    raise DerbenchError(f"{path} holds a {type(obj).__name__}, not a policy (a derbench policy file, "
                        "a TensorDictModule or an nn.Module)")


def _callable(spec: str, **common) -> Agent:
    target, _, attr = spec.rpartition(":")
    try:
        if target.endswith(".py"):
            file = Path(target)
            if not file.is_file():
                raise DerbenchError(f"policy {spec!r}: no such file {target}")
            mod_spec = importlib.util.spec_from_file_location(file.stem, file)
            module = importlib.util.module_from_spec(mod_spec)
            mod_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(target)
    except ImportError as err:
        raise DerbenchError(f"policy {spec!r}: cannot import {target} ({err})") from None
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise DerbenchError(f"policy {spec!r}: {target} has no {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise DerbenchError(f"policy {spec!r} is a {type(obj).__name__}, not a callable")
    if isinstance(obj, TensorDictModuleBase):
        return Agent(obj, "tensordict", description={"format": "callable"}, **common)
    if isinstance(obj, torch.nn.Module):
        return Agent(obj, "tensor", description={"format": "callable"}, **common)
    return Agent(obj, _callable_kind(obj), description={"format": "callable"}, **common)


def _callable_kind(fn) -> str:
    try:
        params = list(inspect.signature(fn).parameters.values())
    except (TypeError, ValueError):
        return "arrays"
    if params:
        ann = params[0].annotation
        text = ann if isinstance(ann, str) else getattr(ann, "__name__", "")
        if "TensorDict" in str(text):
            return "tensordict"
    return "arrays"


# ---------------------------------------------------------------------- Stable-Baselines3
def _sb3_algo(path: Path) -> str:
    """The SB3 algorithm class a model zip was saved from (read from its policy class)."""
    try:
        with zipfile.ZipFile(path) as z:
            data = json.loads(z.read("data"))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as err:
        raise DerbenchError(f"{path} is not a Stable-Baselines3 model zip ({err})") from None
    module = str(data.get("policy_class", {}).get("__module__", ""))
    for algo in ("sac", "td3", "ddpg", "dqn"):
        if f".{algo}." in module:
            return algo.upper()
    return "PPO"  # ActorCriticPolicy: PPO and A2C share it (and their prediction)


def _sb3(path: Path, algo: str | None, **common) -> Agent:
    try:
        import stable_baselines3 as sb3
    except ModuleNotFoundError:
        raise DerbenchError("an SB3 model needs stable-baselines3: pip install 'stable-baselines3>=2.3'") from None
    if not path.is_file():
        raise DerbenchError(f"policy {str(path)!r} does not exist")
    algo = (algo or _sb3_algo(path)).upper()
    if algo not in SB3_ALGOS:
        raise DerbenchError(f"unknown SB3 algorithm {algo!r}; choose from {', '.join(SB3_ALGOS)}")
    model = getattr(sb3, algo).load(path, device="cpu")
    space = model.action_space
    if getattr(space, "shape", None) != (ACT_DIM,):
        raise DerbenchError(f"{path}: the model's action space is {space}, the task needs {ACT_DIM} offsets")
    if model.observation_space.shape != (OBS_DIM,):
        raise DerbenchError(f"{path}: the model observes {model.observation_space.shape}, the task gives ({OBS_DIM},)")
    high = float(np.max(space.high))
    a = common["action_max"]
    scale = a if abs(high - 1.0) < 1e-6 else 1.0  # a unit box: the Gymnasium env's normalised actions
    if scale == 1.0 and abs(high - a) > 1e-6:
        raise DerbenchError(f"{path}: action box up to {high:g} is neither [-1, 1] nor [-{a:g}, {a:g}]")
    norm = None
    stats = path.with_name("vecnormalize.pkl")
    if stats.is_file():
        with stats.open("rb") as f:  # VecNormalize.load without a venv (trusted files only)
            norm = pickle.load(f)
        norm.training = False

    def act(obs: np.ndarray) -> np.ndarray:
        x = obs.astype(np.float32)
        if norm is not None:
            x = norm.normalize_obs(x)
        action, _ = model.predict(x, deterministic=True)
        return np.asarray(action, dtype=np.float32)

    desc = {"format": "stable-baselines3", "algo": algo, "vecnormalize": norm is not None,
            "action_scale": scale}
    return Agent(act, "arrays", scale=scale, description=desc, **common)
