"""Per-row damping of the torch backend's fixed-point power flow.

A row whose step grows twice in a row (the map is not contracting there) or whose loads keep
changing region (hopping across a load-model edge) is damped, ``U <- U + beta (G(U) - U)``:
``beta`` is halved, down to 1/8, and doubled back after ``UNDAMP_AFTER`` calm steps in a row
since the row's last halving.
Rows that were never damped take the undamped iterate bit for bit.

Hops are counted per row (the dense solver: from the ``HOP_AFTER``-th iterate at which any of
the row's loads changed region) or, with ``per_branch``, per load branch (the sparse solver:
from the ``HOP_AFTER``-th change of one branch). On IEEE 8500 thousands of loads each
cross an edge once or a few times in a solve, which the per-row count took for hopping: it
damped 60-90 % of the iterations and raised them from ~15 to 16-58 per solve.
"""

from __future__ import annotations

import torch

__all__ = ["DAMP_AFTER", "HOP_AFTER", "UNDAMP_AFTER", "Damping"]

DAMP_AFTER = 2  # growing steps in a row that halve a row's damping factor (down to 1/8)
HOP_AFTER = 6  # region changes in one solve from which each further one halves it too
UNDAMP_AFTER = 16  # steps in a row without growth that undo one halving


class Damping:
    """Per-row damping factors of the fixed-point iteration (allocated when first needed)."""

    def __init__(self, b: int, dtype, device, *, per_branch: bool = False):
        self.b, self.dtype, self.device, self.per_branch = b, dtype, device, per_branch
        self.beta = self.calm = self.n_grow = self.n_refresh = None

    def mix(self, u, step, new):
        """``u + beta step``; exactly ``new`` where ``beta`` is 1, as if no row were damped."""
        damped = torch.addcmul(u, step, self.beta.to(u.dtype))
        return torch.where(self.beta < 1.0, damped, new)

    def _halve(self, rows) -> None:
        if self.beta is None:
            self.beta = torch.ones(self.b, 1, dtype=self.dtype, device=self.device)
            self.calm = torch.zeros(self.b, dtype=torch.long, device=self.device)
        self.beta = torch.where(rows.unsqueeze(1), (self.beta * 0.5).clamp_min(0.125), self.beta)
        # A halved row counts its calm steps afresh: from its own halving, not from the first
        # halving of any row in the batch (which would tie a row's damping to its batch).
        self.calm = torch.where(rows, 0, self.calm)

    def update(self, grow, refreshed, branches=None) -> None:
        """``grow``: rows whose step grew (None: none); ``refreshed``: rows whose loads changed
        region at this iterate (None: none); ``branches``: which branches of each row did
        (``[b, Nb]``, used with ``per_branch``)."""
        if grow is not None:
            self.n_grow = grow.long() if self.n_grow is None else torch.where(grow, self.n_grow + 1, 0)
            hit = self.n_grow >= DAMP_AFTER
            if bool(hit.any()):
                self._halve(hit)
                self.n_grow = torch.where(hit, 0, self.n_grow)
        else:
            self.n_grow = None
        if refreshed is not None and self.per_branch:  # one load that keeps changing region
            r = branches.to(torch.uint8)
            self.n_refresh = r if self.n_refresh is None else self.n_refresh + r
            hop = ((self.n_refresh >= HOP_AFTER) & branches).any(-1)
            if bool(hop.any()):
                self._halve(hop)
        elif refreshed is not None:  # loads that keep changing region hop across an edge
            r = refreshed.long()
            self.n_refresh = r if self.n_refresh is None else self.n_refresh + r
            hop = refreshed & (self.n_refresh >= HOP_AFTER)
            if bool(hop.any()):
                self._halve(hop)
        if self.beta is not None:
            quiet = ~grow if grow is not None else torch.ones(self.b, dtype=torch.bool, device=self.device)
            self.calm = torch.where(quiet, self.calm + 1, 0)
            back = self.calm >= UNDAMP_AFTER
            self.beta = torch.where(back.unsqueeze(1), (self.beta * 2.0).clamp_max(1.0), self.beta)
            self.calm = torch.where(back, 0, self.calm)

    def keep(self, keep) -> None:
        self.b = int(keep.sum())
        for name in ("beta", "calm", "n_grow", "n_refresh"):
            x = getattr(self, name)
            if x is not None:
                setattr(self, name, x[keep])
