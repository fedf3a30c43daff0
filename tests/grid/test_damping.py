"""The damping rule's hop counts: per row (dense solver) and per load branch (sparse solver)."""

from __future__ import annotations

import torch

from derbench.grid.damping import HOP_AFTER, UNDAMP_AFTER, Damping


def changes(b: int, nb: int, hits: list[tuple[int, int]]) -> torch.Tensor:
    out = torch.zeros(b, nb, dtype=torch.bool)
    for r, k in hits:
        out[r, k] = True
    return out


def run(per_branch: bool, steps: list[torch.Tensor]) -> Damping:
    damp = Damping(steps[0].shape[0], torch.float64, "cpu", per_branch=per_branch)
    for branches in steps:
        damp.update(None, branches.any(-1), branches)
    return damp


def test_many_loads_changing_once_damp_only_per_row():
    # Row 0: a different load changes region at each of 8 iterates (IEEE 8500's case).
    steps = [changes(2, 8, [(0, k)]) for k in range(8)]
    per_row, per_branch = run(False, steps), run(True, steps)
    assert per_row.beta is not None and float(per_row.beta[0]) < 1.0 and float(per_row.beta[1]) == 1.0
    assert per_branch.beta is None  # never damped


def test_one_load_hopping_is_damped_per_branch():
    # Row 1: the same load flips at every iterate; it is damped from its HOP_AFTER-th change.
    steps = [changes(2, 8, [(1, 3)]) for _ in range(HOP_AFTER)]
    damp = run(True, steps[:-1])
    assert damp.beta is None
    damp.update(None, steps[-1].any(-1), steps[-1])
    assert float(damp.beta[1]) == 0.5 and float(damp.beta[0]) == 1.0


def test_a_rows_damping_does_not_depend_on_its_batch():
    """Row 1 hops (a load changes region at each of its first HOP_AFTER iterates, no growth)
    and is halved at the last; row 0 grows twice at once and is halved first. Row 1's damping
    factor follows the same course alone and beside row 0: its calm steps count from its own
    halving (they once counted from row 0's, and row 1 was undamped 4 iterates early)."""
    def trace(rows: list[int]) -> list[float]:
        damp, out = Damping(len(rows), torch.float64, "cpu"), []
        for it in range(40):
            grow = torch.tensor([r == 0 and it < 2 for r in rows])
            hop = torch.tensor([r == 1 and it < HOP_AFTER for r in rows])
            damp.update(grow if grow.any() else None, hop if hop.any() else None)
            out.append(1.0 if damp.beta is None else float(damp.beta[rows.index(1)]))
        return out

    alone = trace([1])
    assert alone == trace([0, 1])
    assert alone.count(0.5) == UNDAMP_AFTER - 1 and alone[-1] == 1.0  # (its halving step counts as calm)
