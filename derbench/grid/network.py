"""A tap setting's branch-space network model on a device, as the torch power flow uses it
(:class:`Network`; the equations: :mod:`derbench.grid.torch_backend`, docs/powerflow.md)."""

from __future__ import annotations

import numpy as np
import torch

from derbench.grid.sparse_solve import BatchLU


class Network:
    """The default tap setting's branch-space model on the backend's device.

    Dense: ``-Zb^T`` and ``X^T`` as matrices. Sparse: the factors of ``Y`` (with the reference
    branch admittances folded in) and the sparse ``D``; every product ``Zb J`` and ``X J`` is
    then one pair of triangular solves for all rows (SciPy's SuperLU, on the CPU; with
    ``batch_solve``, the same factors solved by :class:`derbench.grid.sparse_solve.BatchLU`,
    row-major: the rows of every unknown side by side)."""

    def __init__(self, reduced, loads, *, device, cdtype, batch_solve: bool = False):
        c = lambda x: torch.as_tensor(x, dtype=torch.complex128, device=device).to(cdtype).contiguous()  # noqa: E731
        self.reduced = reduced
        self.v0_64 = torch.as_tensor(reduced.v0, dtype=torch.complex128, device=device)
        self.u0 = c(reduced.u0)
        self.sparse = reduced.lu is not None
        # The tap corrections stay in complex128: K holds the regulators' large admittances and
        # P K Q J is a small difference of large terms that complex64 would blur.
        c128 = lambda x: torch.as_tensor(x, dtype=torch.complex128, device=device).contiguous()  # noqa: E731
        self.p_t, self.zs_t = c128(reduced.p.T), c128(reduced.zs.T)
        if not self.sparse:
            self.neg_zbt = c(-reduced.zb.T)  # U = U0 + J @ neg_zbt (row vectors)
            self.xt = c(reduced.xt)  # V = V0 - J @ xt
            self.q_t = c128(reduced.q.T)
            self.y_ref = None
            return
        self.d = loads.incidence(len(reduced.v0))  # csr [Nb, n]
        self.nodes = reduced.nodes
        self.y_ref = None if reduced.y_ref is None else c(reduced.y_ref)
        self.batch_lu = BatchLU(reduced.lu) if batch_solve else None

    def solve(self, j: torch.Tensor) -> np.ndarray:
        """``X J`` (sparse): ``[b, Nb]`` branch currents -> node voltage drops ``[n, b]``
        (complex128; SuperLU: column per row, ``.T`` is row-major; ``batch_lu``: row-major,
        ``.T`` is column per row)."""
        rhs = self.d.T @ j.detach().to(torch.complex128).numpy().T
        return self.reduced.lu.solve(rhs) if self.batch_lu is None else self.batch_lu.solve(rhs)

    def branch_drops(self, x: np.ndarray, dtype) -> torch.Tensor:
        """``D x``: node values ``[n, b]`` -> branch values ``[b, Nb]``."""
        return torch.from_numpy(self.d @ x).T.to(dtype)

    def at_nodes(self, x: np.ndarray) -> torch.Tensor:
        """``x`` at the regulators' terminal nodes, ``[b, m]`` (``Q J`` when ``x = X J``)."""
        return torch.from_numpy(x[self.nodes]).T
