"""Test-suite settings shared by every package's tests."""

import torch

# Small per-second tensors: one intra-op thread is faster and keeps the 2-core CI machine
# from oversubscribing (see derbench/cli/__init__.py).
torch.set_num_threads(1)
