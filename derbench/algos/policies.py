"""Deterministic policies (linear or MLP), and the batched population used by ARS.

A policy is ``normaliser -> network -> squash``:

* :class:`~derbench.algos.normalizer.RunningNorm` (identity for ARS-V1 and PPO);
* a :class:`torchrl.modules.MLP` (``num_cells=[]`` and no bias gives the paper's linear policy
  ``a = M x``), zero-initialised for ARS;
* :class:`ActionSquash`: ``tanh`` maps into ``[low, high]`` (``tanh * high`` for symmetric
  bounds, the same map as :class:`torchrl.modules.TanhNormal`), ``clip`` clamps.

Everything needed to rebuild a policy is held in a small, JSON-like *architecture* dict
(:func:`policy_arch`), so a saved policy is a state dict plus that dict and loads with
``torch.load(..., weights_only=True)``.

:class:`PopulationPolicy` evaluates ``P`` parameter vectors at once: the environment batch of
``P * S`` rows is laid out member-major (row ``r`` belongs to member ``r // S``) and every
linear layer is one batched matmul (:func:`torch.baddbmm`), with no loop over members.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn
from torchrl.modules import MLP

from derbench.algos.normalizer import RunningNorm

__all__ = [
    "ACTIVATIONS",
    "ActionSquash",
    "DeterministicPolicy",
    "PopulationPolicy",
    "make_net",
    "make_policy",
    "policy_arch",
    "to_module",
]

#: activation name -> module class (elementwise, so the population can apply it row-wise).
ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}
_ELEMENTWISE = tuple(ACTIVATIONS.values()) + (nn.Identity,)


def make_net(
    kind: str,
    obs_dim: int,
    action_dim: int,
    *,
    hidden: Sequence[int] = (16, 16),
    activation: str = "tanh",
    bias: bool | None = None,
    zero_init: bool = True,
) -> MLP:
    """Build the policy network: ``kind="linear"`` (``a = M x``) or ``kind="mlp"``.

    ``bias=None`` picks the paper's choice: no bias for the linear policy, biases for the MLP.
    ``zero_init`` sets every weight and bias to 0 (ARS, Algorithm 2); otherwise PyTorch's
    default initialisation is kept (PPO).
    """
    if kind not in ("linear", "mlp"):
        raise ValueError(f"unknown policy kind {kind!r}: expected 'linear' or 'mlp'")
    if activation not in ACTIVATIONS:
        raise ValueError(
            f"unknown activation {activation!r}: expected one of {sorted(ACTIVATIONS)}"
        )
    if kind == "linear":
        cells: list[int] = []
        bias = False if bias is None else bias
    else:
        cells = [int(h) for h in hidden]
        if not cells or any(h <= 0 for h in cells):
            raise ValueError(f"an MLP policy needs positive hidden sizes, got {tuple(hidden)}")
        bias = True if bias is None else bias
    net = MLP(
        in_features=obs_dim,
        out_features=action_dim,
        num_cells=cells,
        activation_class=ACTIVATIONS[activation],
        bias_last_layer=bias,
        layer_kwargs={"bias": bias},
    )
    if zero_init:
        with torch.no_grad():
            for p in net.parameters():
                p.zero_()
    return net


class ActionSquash(nn.Module):
    """Map network outputs into the action bounds: ``"tanh"`` or ``"clip"``."""

    low: Tensor
    high: Tensor

    def __init__(self, low: Tensor, high: Tensor, mode: str = "tanh") -> None:
        super().__init__()
        if mode not in ("tanh", "clip"):
            raise ValueError(f"unknown squash {mode!r}: expected 'tanh' or 'clip'")
        low = torch.as_tensor(low, dtype=torch.float32, device="cpu").flatten()  # (.to() moves them)
        high = torch.as_tensor(high, dtype=torch.float32, device="cpu").flatten()
        if low.shape != high.shape or bool((high <= low).any()):
            raise ValueError(f"invalid action bounds low={low.tolist()} high={high.tolist()}")
        self.mode = mode
        self.register_buffer("low", low)
        self.register_buffer("high", high)

    def forward(self, y: Tensor) -> Tensor:
        if self.mode == "clip":
            return torch.maximum(torch.minimum(y, self.high), self.low)
        half = (self.high - self.low) / 2
        return (self.high + self.low) / 2 + half * torch.tanh(y)


class DeterministicPolicy(nn.Module):
    """``observation -> action``: normaliser, network, squash (see the module docstring)."""

    def __init__(
        self,
        normalizer: RunningNorm,
        net: nn.Module,
        squash: ActionSquash,
        arch: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.arch = arch  # the policy_arch() dict it was built from (needed to save it)
        self.normalizer = normalizer
        self.net = net
        self.squash = squash

    def forward(self, observation: Tensor) -> Tensor:
        return self.squash(self.net(self.normalizer(observation)))

    @property
    def num_params(self) -> int:
        """Number of trainable parameters (the length of ARS's theta)."""
        return sum(p.numel() for p in self.net.parameters())


def policy_arch(
    *,
    kind: str,
    obs_dim: int,
    action_low: Sequence[float] | Tensor,
    action_high: Sequence[float] | Tensor,
    hidden: Sequence[int] = (16, 16),
    activation: str = "tanh",
    bias: bool | None = None,
    squash: str = "tanh",
    std_floor: float = 1e-7,
    std_min: float = 0.0,
) -> dict[str, Any]:
    """The plain-data description of a policy, stored next to its weights."""
    low = [float(v) for v in torch.as_tensor(action_low, device="cpu").flatten().tolist()]
    high = [float(v) for v in torch.as_tensor(action_high, device="cpu").flatten().tolist()]
    return {
        "kind": kind,
        "obs_dim": int(obs_dim),
        "action_dim": len(low),
        "hidden": [int(h) for h in hidden] if kind == "mlp" else [],
        "activation": activation,
        "bias": bias,
        "squash": squash,
        "action_low": low,
        "action_high": high,
        "std_floor": float(std_floor),
        "std_min": float(std_min),
    }


def make_policy(
    arch: dict[str, Any], *, zero_init: bool = True, device: torch.device | str = "cpu"
) -> DeterministicPolicy:
    """Build a :class:`DeterministicPolicy` from :func:`policy_arch`'s dict, then move it to
    ``device`` (initialised on the CPU: a seed gives the same weights on every device)."""
    with torch.device("cpu"):
        policy = _make_policy(arch, zero_init)
    return policy.to(device)


def _make_policy(arch: dict[str, Any], zero_init: bool) -> DeterministicPolicy:
    net = make_net(
        arch["kind"],
        arch["obs_dim"],
        arch["action_dim"],
        hidden=arch["hidden"],
        activation=arch["activation"],
        bias=arch["bias"],
        zero_init=zero_init,
    )
    # Policies saved before std_min existed applied no minimum.
    norm = RunningNorm(arch["obs_dim"], std_floor=arch["std_floor"], std_min=arch.get("std_min", 0.0))
    squash = ActionSquash(
        torch.tensor(arch["action_low"], device="cpu"), torch.tensor(arch["action_high"], device="cpu"), arch["squash"]
    )
    return DeterministicPolicy(norm, net, squash, arch=dict(arch))


def to_module(
    policy: nn.Module, in_key: str = "observation", out_key: str = "action"
) -> TensorDictModule:
    """Wrap an ``observation -> action`` module as a :class:`~tensordict.nn.TensorDictModule`."""
    return TensorDictModule(policy, in_keys=[in_key], out_keys=[out_key])


class PopulationPolicy(nn.Module):
    """Apply ``P`` parameter vectors of ``policy.net`` to ``P`` groups of batch rows at once.

    The normaliser and the squash of ``policy`` are shared by every member. Call
    :meth:`set_population` with a ``[P, n_params]`` matrix (row order: ``parameters()`` order,
    as :func:`torch.nn.utils.parameters_to_vector`) before ``forward``. An observation batch of
    ``P * S`` rows is split member-major: rows ``p*S .. p*S + S - 1`` use member ``p``; a row
    may hold several agents (``[P * S, N, obs_dim]``, deploy="local"), all of its member.
    """

    def __init__(self, policy: DeterministicPolicy) -> None:
        super().__init__()
        self.policy = policy
        self._layers: list[tuple[str, Any]] = []
        for module in list(policy.net.children()) or [policy.net]:
            if isinstance(module, nn.Linear):
                self._layers.append(
                    ("linear", (module.out_features, module.in_features, module.bias is not None))
                )
            elif isinstance(module, _ELEMENTWISE):
                self._layers.append(("act", module))
            else:
                raise TypeError(
                    f"PopulationPolicy supports Linear and elementwise layers, got {module}"
                )
        self.num_params = policy.num_params
        self.theta: Tensor | None = None

    def set_population(self, theta: Tensor) -> None:
        """Set the ``[P, n_params]`` parameter matrix used by the next forward calls."""
        if theta.ndim != 2 or theta.shape[1] != self.num_params:
            raise ValueError(
                f"expected a [P, {self.num_params}] parameter matrix, got {tuple(theta.shape)}"
            )
        self.theta = theta

    def forward(self, observation: Tensor) -> Tensor:
        if self.theta is None:
            raise RuntimeError("PopulationPolicy.set_population() was not called")
        pop = self.theta.shape[0]
        if observation.ndim < 2 or observation.shape[0] % pop:
            raise ValueError(
                f"observation batch {tuple(observation.shape)} is not [P*S, (N,) obs_dim] with P={pop}"
            )
        x = self.policy.normalizer(observation).reshape(pop, -1, observation.shape[-1])
        theta = self.theta.to(x.dtype)
        offset = 0
        for kind, spec in self._layers:
            if kind == "act":
                x = spec(x)
                continue
            out_f, in_f, has_bias = spec
            weight = theta[:, offset : offset + out_f * in_f].reshape(pop, out_f, in_f)
            offset += out_f * in_f
            if has_bias:
                bias = theta[:, offset : offset + out_f].unsqueeze(1)
                offset += out_f
                x = torch.baddbmm(bias, x, weight.transpose(1, 2))
            else:
                x = torch.bmm(x, weight.transpose(1, 2))
        return self.policy.squash(x.reshape(*observation.shape[:-1], -1))
