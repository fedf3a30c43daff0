import pytest
import torch

from derbench.algos.normalizer import RunningNorm


def _data(n=257, d=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, d, generator=g, dtype=torch.float64) * torch.arange(1, d + 1) + 3.0


class TestRunningNorm:
    def test_chunked_updates_equal_concatenated_statistics(self):
        x = _data()
        norm = RunningNorm(5)
        for chunk in torch.split(x, [1, 2, 100, 54, 100]):
            norm.update(chunk)
        assert norm.count.item() == x.shape[0]
        torch.testing.assert_close(norm.mean, x.mean(0))
        torch.testing.assert_close(norm.var, x.var(0, correction=1))

    def test_merge_of_two_normalisers_equals_statistics_of_the_union(self):
        a, b = _data(40, seed=1), _data(13, seed=2) * 0.1 - 7
        na, nb = RunningNorm(5), RunningNorm(5)
        na.update(a)
        nb.update(b)
        na.merge_from(nb)
        both = torch.cat([a, b])
        torch.testing.assert_close(na.mean, both.mean(0))
        torch.testing.assert_close(na.std, both.std(0))

    def test_applied_statistics_lag_until_sync(self):
        x = _data().float()
        norm = RunningNorm(5)
        norm.update(x)
        torch.testing.assert_close(norm(x), x)  # identity before the first sync
        norm.sync()
        expected = (x - x.mean(0)) / x.std(0)
        torch.testing.assert_close(norm(x), expected, rtol=1e-4, atol=1e-4)
        norm.update(x * 100)  # accumulated but not applied yet
        torch.testing.assert_close(norm(x), expected, rtol=1e-4, atol=1e-4)

    def test_constant_feature_is_zeroed_by_std_floor(self):
        x = _data(50, 3)
        x[:, 1] = 4.2
        norm = RunningNorm(3, std_floor=1e-7)
        norm.update(x)
        norm.sync()
        out = norm(x.float())
        assert torch.all(out[:, 1] == 0)
        assert torch.all(torch.isfinite(out))

    def test_single_state_keeps_identity(self):
        norm = RunningNorm(2)
        norm.update(torch.tensor([[5.0, 6.0]]))
        norm.sync()
        torch.testing.assert_close(norm(torch.tensor([[1.0, 1.0]])), torch.tensor([[1.0, 1.0]]))

    def test_bad_shapes(self):
        with pytest.raises(ValueError, match="positive dimension"):
            RunningNorm(0)
        with pytest.raises(ValueError, match="last dimension 3"):
            RunningNorm(3).update(torch.zeros(4, 2))

    def test_state_dict_round_trip(self):
        norm = RunningNorm(5)
        norm.update(_data())
        norm.sync()
        other = RunningNorm(5)
        other.load_state_dict(norm.state_dict())
        x = _data(7).float()
        torch.testing.assert_close(other(x), norm(x))
        assert other.count == norm.count


def test_std_min_floors_the_applied_std_as_pycigars_ars():
    # PyCIGAR's ARS floors the state variance at 1e-2: a feature that barely varies (std 1e-4)
    # is divided by 0.1, not by 1e-4; features that vary more keep their own std.
    x = torch.stack([1.0 + 1e-4 * torch.randn(500, dtype=torch.float64), 3.0 * torch.randn(500, dtype=torch.float64)], -1)
    norm = RunningNorm(2, std_min=0.1)
    norm.update(x)
    norm.sync()
    std = x.std(0)
    assert torch.allclose(norm.inv_std.double(), torch.stack([torch.tensor(10.0, dtype=torch.float64), 1 / std[1]]).float().double(), rtol=1e-5)
    legacy = RunningNorm(2)  # std_min 0: divided by its own tiny std
    legacy.update(x)
    legacy.sync()
    assert float(legacy.inv_std[0]) > 1000.0
    with pytest.raises(ValueError, match="std_min"):
        RunningNorm(2, std_min=-1.0)
