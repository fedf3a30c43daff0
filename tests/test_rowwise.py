"""derbench.rowwise: row-by-row products against the dense ones, and what they keep in memory."""

import torch

from derbench.rowwise import SparseRows, small_matmul


def test_sparse_rows_is_the_product_and_keeps_only_its_tables():
    """``SparseRows(m)(x)`` is ``x @ m`` (to rounding) for columns of different nonzero counts,
    an empty column and a one-nonzero-per-column matrix; its index and weight tables own only
    their ``[k, width]`` entries (a view of the construction's ``[n, k]`` sort kept it alive:
    555 MiB on IEEE 8500's channel matrix)."""
    g = torch.Generator().manual_seed(0)
    n, k = 300, 40
    m = torch.randn(n, k, dtype=torch.float64, generator=g) * (torch.rand(n, k, generator=g) < 0.02)
    m[:, 3] = 0.0
    x = torch.randn(7, n, dtype=torch.float64, generator=g)
    rows = SparseRows(m)
    assert torch.allclose(rows(x), x @ m, rtol=1e-12, atol=1e-12)
    assert torch.equal(rows(x)[:, 3], torch.zeros(7, dtype=torch.float64))
    one = torch.zeros(n, k, dtype=torch.float64)
    one[torch.randint(0, n, (k,), generator=g), torch.arange(k)] = 2.0
    for r in (rows, SparseRows(one)):
        width = r.index.shape[1]
        for table in (r.index, r.weight):
            assert table.shape == (k, width) and table.is_contiguous()
            assert table.untyped_storage().nbytes() == k * width * table.element_size()
    assert SparseRows(one).index.shape == (k, 1)
    assert torch.equal(SparseRows(one)(x), x @ one)


def test_small_matmul_is_the_product():
    g = torch.Generator().manual_seed(1)
    x, m = torch.randn(3, 5, 15, dtype=torch.float64, generator=g), torch.randn(15, 15, dtype=torch.float64, generator=g)
    assert torch.allclose(small_matmul(x, m), x @ m, rtol=1e-12, atol=1e-12)
