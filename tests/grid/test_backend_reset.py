"""``PowerFlowBackend.reset``: a row's solves after a reset do not depend on what it (or any
other row) solved before. Real OpenDSS and the real torch backend."""

import pytest
import torch

from derbench.grid.feeder import load_feeder
from derbench.grid.opendss import OpenDSSBackend
from derbench.grid.torch_backend import TorchBackend


def _inputs(feeder, n, seed):
    g = torch.Generator().manual_seed(seed)
    kw = torch.as_tensor(feeder.load_kw) * (0.5 + torch.rand(n, 1, generator=g, dtype=torch.float64))
    inv = -torch.as_tensor(feeder.load_kw)[torch.as_tensor(feeder.inverter_load_index)] * torch.rand(
        n, 1, generator=g, dtype=torch.float64)
    return kw, 0.5 * kw, inv, 0.1 * inv


def _sequence(backend, seeds):
    return torch.stack([backend.solve(*_inputs(backend.feeder, backend.n, s))[0] for s in seeds])


@pytest.mark.parametrize("kind", ["opendss", "torch"])
def test_after_reset_a_row_solves_as_if_fresh(kind):
    feeder = load_feeder("ieee37")
    make = (lambda n: OpenDSSBackend(feeder, n, tolerance=1e-4)) if kind == "opendss" else (
        lambda n: TorchBackend(feeder, n, tolerance=1e-4))
    fresh = _sequence(make(3), [1, 2, 3])
    used = make(3)
    used.set_taps(torch.arange(3), torch.ones(3, len(feeder.regulators), dtype=torch.long))
    _sequence(used, [7, 8])  # other operating points, other taps
    used.set_taps(torch.arange(3), torch.tensor([[r.tap for r in feeder.regulators]] * 3))
    used.reset(torch.arange(3))
    assert torch.equal(_sequence(used, [1, 2, 3]), fresh)
    # Without the reset the warm start shows at the loose tolerance.
    assert not torch.equal(_sequence(used, [1, 2, 3]), fresh)


def test_opendss_rows_do_not_depend_on_the_batch_size():
    """One context per row: a lone row after a reset gives the same bits as row 2 of three."""
    feeder = load_feeder("ieee37")
    batch, lone = OpenDSSBackend(feeder, 3, tolerance=1e-4), OpenDSSBackend(feeder, 1, tolerance=1e-4)
    _sequence(lone, [9])
    lone.reset(torch.arange(1))
    ref = _sequence(batch, [1, 2])[:, 2]
    seq = [_inputs(feeder, 3, s) for s in (1, 2)]
    got = torch.stack([lone.solve(*(x[2:] for x in inp))[0][0] for inp in seq])
    assert torch.equal(got, ref)


def test_torch_rows_keep_their_first_accepted_iterate():
    """A row accepted early is not re-accepted while slower rows iterate on, so its result
    does not depend on its batch partners (same batch size, any position)."""
    feeder = load_feeder("ieee37")
    tb = TorchBackend(feeder, 4, tolerance=1e-8)
    kw, kvar, inv, invq = _inputs(feeder, 4, 5)
    easy = lambda x, r: x[r:r + 1].expand(4, -1).clone()  # noqa: E731
    alone = tb.solve(*(easy(x, 0) for x in (kw, kvar, inv, invq)))[0][0]
    tb.reset(torch.arange(4))
    heavy = [x.clone() for x in (kw, kvar, inv, invq)]
    for x in heavy[:2]:
        x[1:] *= 3.0  # partners that need many more iterations
    for x, y in zip(heavy, (kw, kvar, inv, invq), strict=True):
        x[0] = y[0]
    mixed = tb.solve(*heavy)[0]
    assert torch.equal(mixed[0], alone)
