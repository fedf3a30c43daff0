"""Atomic checkpoints and policy files, readable with ``torch.load(..., weights_only=True)``.

* :func:`atomic_save` writes to a temporary file in the same folder, fsyncs it, then
  ``os.replace``-s it over the target (and fsyncs the folder): a crash leaves either the old
  file or the new one, never a partial file.
* :func:`load_file` reads with ``weights_only=True`` and turns a corrupt or truncated file into
  a ``ValueError``.
* A *policy file* (``policy.pt``) is plain data: ``{"format", "version", "metadata", "arch",
  "state_dict"}``. :func:`load_policy` rebuilds the deterministic policy (normaliser inside)
  and checks it against what the caller expects.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModule

from derbench.algos.policies import DeterministicPolicy, make_policy, to_module
from derbench.files import atomic_write

__all__ = [
    "POLICY_FORMAT",
    "atomic_save",
    "load_file",
    "load_policy",
    "policy_payload",
    "save_policy",
]

POLICY_FORMAT = "derbench.policy"
POLICY_VERSION = 1
_ARCH_KEYS = (
    "kind",
    "obs_dim",
    "action_dim",
    "hidden",
    "activation",
    "bias",
    "squash",
    "action_low",
    "action_high",
    "std_floor",
)


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically (temp file + fsync + ``os.replace``)."""
    return atomic_write(path, lambda f: torch.save(obj, f), binary=True)


def load_file(path: str | os.PathLike) -> Any:
    """``torch.load(path, weights_only=True)``; a corrupt/truncated/unsafe file raises ValueError."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (
        RuntimeError,
        EOFError,
        zipfile.BadZipFile,
        pickle.UnpicklingError,
        OSError,
        ValueError,
    ) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{path} is corrupt, truncated or not a derbench file ({first})") from None


# ------------------------------------------------------------------------ policy files
def policy_payload(policy: DeterministicPolicy, metadata: dict[str, Any]) -> dict[str, Any]:
    """The plain-data content of a policy file (``policy`` built by :func:`make_policy`)."""
    arch = policy.arch
    if arch is None:
        raise ValueError("the policy has no architecture description (build it with make_policy)")
    return {
        "format": POLICY_FORMAT,
        "version": POLICY_VERSION,
        "arch": dict(arch),
        "metadata": dict(metadata),
        "state_dict": {k: v.detach().clone() for k, v in policy.state_dict().items()},
    }


def save_policy(
    path: str | os.PathLike, policy: DeterministicPolicy, metadata: dict[str, Any]
) -> Path:
    """Write a policy file atomically."""
    return atomic_save(policy_payload(policy, metadata), path)


def load_policy(
    path: str | os.PathLike,
    *,
    expect_obs_dim: int | None = None,
    expect_task: str | None = None,
    expect_feeder: str | None = None,
) -> tuple[TensorDictModule, dict[str, Any]]:
    """Load a policy file as a deterministic ``observation -> action`` TensorDictModule.

    Returns ``(module, metadata)``; ``metadata`` holds ``algo, task, feeder, obs_dim,
    action_dim, config``. Raises ValueError for a corrupt file, a file that is not a policy,
    or a policy trained for another observation size, task or feeder.
    """
    data = load_file(path)
    if not isinstance(data, dict) or data.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path} is not a derbench policy file")
    if data.get("version") != POLICY_VERSION:
        raise ValueError(f"{path}: unsupported policy file version {data.get('version')!r}")
    arch, meta, state = data.get("arch"), data.get("metadata"), data.get("state_dict")
    if not isinstance(arch, dict) or not isinstance(meta, dict) or not isinstance(state, dict):
        raise ValueError(f"{path}: malformed policy file (arch/metadata/state_dict missing)")
    missing = [k for k in _ARCH_KEYS if k not in arch]
    if missing:
        raise ValueError(f"{path}: malformed policy file (arch lacks {missing})")
    checks = (
        ("obs_dim", expect_obs_dim, arch["obs_dim"]),
        ("task", expect_task, meta.get("task")),
        ("feeder", expect_feeder, meta.get("feeder")),
    )
    for name, expected, actual in checks:
        if expected is not None and expected != actual:
            raise ValueError(
                f"{path}: policy was trained for {name}={actual!r}, expected {expected!r}"
            )
    try:
        policy = make_policy(arch)
        policy.load_state_dict(state, strict=True)
    except (RuntimeError, ValueError, TypeError, KeyError) as err:
        first = str(err).strip().splitlines()[0]
        raise ValueError(
            f"{path}: policy weights do not match its architecture ({first})"
        ) from None
    policy.eval()
    meta = {**meta, "obs_dim": arch["obs_dim"], "action_dim": arch["action_dim"]}
    return to_module(policy), meta
