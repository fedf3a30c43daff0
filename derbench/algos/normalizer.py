"""Running state normalisation for ARS-V2 (Mania et al. 2018, "MeanStdFilter").

The normaliser keeps two things:

* an accumulator of every state seen since the start of training: count, mean and the sum of
  squared deviations ``m2`` (Welford), in float64. Batches are folded in with the parallel
  merge of Chan et al., so the statistics of many rollouts merged together equal those of the
  concatenated data;
* the statistics that are *applied*, ``loc`` and ``inv_std``. They only change when
  :meth:`RunningNorm.sync` is called: the trainer updates the accumulator from the training
  rollouts of iteration ``j`` and syncs afterwards, so iteration ``j + 1`` uses them (the
  reference code's one-iteration lag).

Before any sync the normaliser is the identity (``mu_0 = 0, Sigma_0 = I`` in the paper's
Algorithm 2). The applied std is at least ``std_min`` (PyCIGAR's ARS code floors the state
variance at 1e-2, i.e. std >= 0.1, ``notebooks/ARS_nn_randomization.py``): a feature that barely
varies in training, such as VO on the imbalance task, is then not multiplied enormously. With
``std_min=0`` a feature whose std is below ``std_floor`` is mapped to 0, as the ARS reference
code does by setting its std to infinity.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["RunningNorm", "row_statistics"]


@torch.no_grad()
def row_statistics(x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-row ``(count [R], mean [R, d], m2 [R, d])`` (float64) of the states ``x[r][mask[r]]``
    (``x`` ``[R, T, d]`` or ``[R, T, N, d]``, N agents per step, ``mask`` ``[R, T]``).

    Each row is reduced on its own, so its statistics do not depend on the rows beside it:
    merged in row order (:meth:`RunningNorm.merge_rows`) they are the same bits whichever
    workers the rows were rolled out on.
    """
    rows, dim = x.shape[0], x.shape[-1]
    f64 = dict(dtype=torch.float64, device=x.device)
    count = torch.zeros(rows, **f64)
    mean = torch.zeros(rows, dim, **f64)
    m2 = torch.zeros(rows, dim, **f64)
    for r in range(rows):
        states = x[r][mask[r]].reshape(-1, dim).to(torch.float64)
        if states.shape[0]:
            count[r] = states.shape[0]
            mean[r] = states.mean(0)
            m2[r] = ((states - mean[r]) ** 2).sum(0)
    return count, mean, m2


class RunningNorm(nn.Module):
    """``x -> diag(Sigma)^-1/2 (x - mu)`` with running (Welford) statistics.

    Args:
        dim: size of the last axis of the states.
        std_floor: features whose std is below this value are zeroed after normalisation
            (only reached when ``std_min`` is below it).
        std_min: the applied std is ``max(std, std_min)``.

    Examples:
        >>> norm = RunningNorm(2)
        >>> norm.update(torch.tensor([[0.0, 1.0], [2.0, 1.0]]))
        >>> norm.sync()
        >>> norm(torch.tensor([[2.0, 1.0]]))
        tensor([[0.7071, 0.0000]])
    """

    count: Tensor
    mean: Tensor
    m2: Tensor
    loc: Tensor
    inv_std: Tensor

    def __init__(self, dim: int, *, std_floor: float = 1e-7, std_min: float = 0.0) -> None:
        super().__init__()
        if dim <= 0:
            raise ValueError(f"RunningNorm needs a positive dimension, got {dim}")
        self.dim = int(dim)
        self.std_floor = float(std_floor)
        self.std_min = float(std_min)
        if not (self.std_min >= 0 and self.std_floor >= 0):
            raise ValueError(f"std_floor and std_min must be >= 0, got {std_floor}, {std_min}")
        # Accumulated statistics of every state seen so far (float64, Welford).
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("m2", torch.zeros(dim, dtype=torch.float64))
        # Statistics applied in forward(); identity until the first sync().
        self.register_buffer("loc", torch.zeros(dim))
        self.register_buffer("inv_std", torch.ones(dim))

    # ---------------------------------------------------------------- accumulation
    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        """Fold a batch of states ``x`` (shape ``[..., dim]``) into the accumulator."""
        if x.shape[-1] != self.dim:
            raise ValueError(
                f"expected states with last dimension {self.dim}, got {tuple(x.shape)}"
            )
        x = x.reshape(-1, self.dim).to(torch.float64)
        n = x.shape[0]
        if n == 0:
            return
        mean = x.mean(0)
        m2 = ((x - mean) ** 2).sum(0)
        self.merge(float(n), mean, m2)

    @torch.no_grad()
    def merge(self, count: Tensor | float, mean: Tensor, m2: Tensor) -> None:
        """Merge the statistics ``(count, mean, m2)`` of another set of states (Chan et al.)."""
        dev = self.count.device  # (statistics from another device merge here)
        count = torch.as_tensor(count, dtype=torch.float64, device=dev)
        mean = mean.to(dev, torch.float64)
        m2 = m2.to(dev, torch.float64)
        if count <= 0:
            return
        total = self.count + count
        delta = mean - self.mean
        self.mean.add_(delta * (count / total))
        self.m2.add_(m2 + delta**2 * (self.count * count / total))
        self.count.copy_(total)

    @torch.no_grad()
    def merge_rows(self, count: Tensor, mean: Tensor, m2: Tensor) -> None:
        """Merge per-row statistics (:func:`row_statistics`) one row after another, in order."""
        for r in range(count.shape[0]):
            self.merge(count[r], mean[r], m2[r])

    def merge_from(self, other: RunningNorm) -> None:
        """Merge another normaliser's accumulated statistics into this one."""
        self.merge(other.count, other.mean, other.m2)

    @property
    def var(self) -> Tensor:
        """Unbiased variance of the accumulated states (ones before two states were seen)."""
        if self.count < 2:
            return torch.ones_like(self.m2)
        return self.m2 / (self.count - 1)

    @property
    def std(self) -> Tensor:
        """Standard deviation of the accumulated states."""
        return self.var.sqrt()

    # ------------------------------------------------------------------ application
    @torch.no_grad()
    def sync(self) -> None:
        """Apply the accumulated statistics from now on (identity while fewer than 2 states)."""
        if self.count < 2:
            return
        std = self.std.clamp_min(self.std_min)
        inv = torch.where(std < self.std_floor, torch.zeros_like(std), 1.0 / std)
        self.loc.copy_(self.mean.to(self.loc.dtype))
        self.inv_std.copy_(inv.to(self.inv_std.dtype))

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.loc) * self.inv_std

    def extra_repr(self) -> str:
        return (f"dim={self.dim}, count={int(self.count.item())}, std_floor={self.std_floor:g}, "
                f"std_min={self.std_min:g}")
