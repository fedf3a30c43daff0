"""Test-suite settings shared by every package's tests."""

import pytest
import torch

# Small per-second tensors: one intra-op thread is faster and keeps the 2-core CI machine
# from oversubscribing (see derbench/cli/__init__.py).
torch.set_num_threads(1)


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist's ``--dist loadgroup`` (the slow set in .ci/run): a file's tests run in
    one worker, so its module fixtures (trained runs) are built once, and every test of
    tests/cluster shares one worker, so no two private Ray clusters start at once."""
    for item in items:
        path = item.path.as_posix()
        group = "ray" if "/tests/cluster/" in path else path.rsplit("/tests/", 1)[-1]
        item.add_marker(pytest.mark.xdist_group(group))
