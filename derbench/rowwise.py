"""Products whose every row is computed alone, so a row's bits never depend on its batch.

A BLAS matmul ``[B, n] @ [n, k]`` may pick another kernel or blocking for another ``B``, and so
may torch's sparse CSR product; a row's result then changes in its last bits with the batch it
runs in (4e-16 pu, grown to 1e-9 by OpenDSS's iteration and to whole trajectories by the
oscillation attack's limit cycle; docs/powerflow.md section 7). Splitting a batch's rows across
workers (the Ray scale-out) needs an episode's numbers to be the same in a batch of 1 or 1000.

:class:`SparseRows` computes ``x @ m`` for a sparse ``m`` (the simulator's channel, inverter and
phase matrices: a few nonzeros per column) as a gather of each column's nonzeros and a sum over
them, a reduction whose order depends only on the matrix. :func:`small_matmul` does the same
for a small dense ``m`` (the VO step kernel).
"""

from __future__ import annotations

import torch

__all__ = ["SparseRows", "small_matmul"]


class SparseRows:
    """``x @ m`` row by row for a sparse ``[n, k]`` matrix ``m`` (given dense)."""

    def __init__(self, m: torch.Tensor) -> None:
        self.n, self.k = m.shape
        nz = m != 0
        width = max(int(nz.sum(0).max()), 1)
        # column j: its nonzero rows (padded with row 0 at weight 0), in increasing row order
        order = torch.sort((~nz).to(torch.int8), dim=0, stable=True).indices[:width]  # [width, k]
        # (a copy: a view, even a contiguous one such as [k, 1], keeps the whole [n, k] sort alive,
        # 555 MiB on IEEE 8500)
        self.index = order.T.clone(memory_format=torch.contiguous_format)  # [k, width]
        self.weight = m.gather(0, order).T.contiguous() * nz.gather(0, order).T  # [k, width]
        self.fused_check: tuple | None = None  # derbench.der.fused's check of these tables, once made

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return (x[..., self.index] * self.weight).sum(-1)


def small_matmul(x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """``x @ m`` for ``x`` ``[..., n]`` and a small ``m`` ``[n, k]``, each row on its own."""
    return (x.unsqueeze(-1) * m).sum(-2)
