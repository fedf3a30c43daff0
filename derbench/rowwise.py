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
        dev = m.device
        nz = (m != 0).T  # [k, n]
        cols, rows = nz.nonzero(as_tuple=True)  # (by column, then by increasing row)
        counts = nz.sum(1)
        width = max(int(counts.max()), 1) if self.k else 1
        # column j: its nonzero rows in increasing order, padded with row 0 at weight 0 (a
        # scatter of the nonzeros: IEEE 8500's [n, k] column sort took minutes)
        pos = torch.arange(len(cols), device=dev) - (torch.cumsum(counts, 0) - counts)[cols]
        self.index = torch.zeros(self.k, width, dtype=torch.long, device=dev)
        self.index[cols, pos] = rows
        self.weight = torch.zeros(self.k, width, dtype=m.dtype, device=dev)
        self.weight[cols, pos] = m[rows, cols]
        self.fused_check: tuple | None = None  # derbench.der.fused's check of these tables, once made

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return (x[..., self.index] * self.weight).sum(-1)


def small_matmul(x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """``x @ m`` for ``x`` ``[..., n]`` and a small ``m`` ``[n, k]``, each row on its own."""
    return (x.unsqueeze(-1) * m).sum(-2)
