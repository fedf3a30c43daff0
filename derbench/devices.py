"""Which torch device a run uses: the name checked once, and an env's device for the pieces
that follow it (the policy, the learner's state)."""

from __future__ import annotations

from typing import Any

import torch

from derbench.errors import DerbenchError

__all__ = ["check_device", "env_device"]


def check_device(device: torch.device | str, ray: Any = None) -> torch.device:
    """``device`` as a ``torch.device``, refused with a clear error when it is not ``cpu`` /
    ``cuda[:i]``, when this machine has no such device, or when the rollouts run on Ray
    workers (``ray`` not None: they simulate on their own CPUs)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise DerbenchError(f"unknown device {device!r} ({err})") from None
    if dev.type not in ("cpu", "cuda"):
        raise DerbenchError(f"device {device!r}: derbench runs on 'cpu' or 'cuda'")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise DerbenchError(f"device {device!r}: this machine has no CUDA device (torch {torch.__version__})")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise DerbenchError(f"device {device!r}: only {torch.cuda.device_count()} CUDA device(s) here")
    if ray is not None and dev.type != "cpu":
        raise DerbenchError(f"--device {device} with --ray: the Ray workers simulate on their CPUs; use one of them")
    return dev


def env_device(env) -> torch.device:
    """Where ``env``'s tensors live (the CPU for an env that names no device)."""
    return torch.device(env.device) if env.device is not None else torch.device("cpu")
