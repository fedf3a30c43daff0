"""Power-flow test workloads shared by the fused-kernel tests (test_fused, test_fused_solve,
test_sparse_solve): random injections and per-row regulator taps, each a pure function of its seed."""

from __future__ import annotations

import numpy as np
import torch


def points(feeder, n: int, seed: int, lo: float = 0.05, hi: float = 3.0):
    """``n`` random injections, loads scaled ``lo..hi`` (each load +-10 %; up to 3x makes the
    iteration cross load-model edges and damp), PV at 0..100 % of its peak, reactive power
    anywhere within the 1.1 x peak rating."""
    rng = np.random.default_rng(seed)
    n_loads, n_inv = len(feeder.load_names), feeder.n_inverters
    scale = rng.uniform(lo, hi, (n, 1)) * rng.uniform(0.9, 1.1, (n, n_loads))
    peak = feeder.load_kw[feeder.inverter_load_index]
    p = peak * rng.uniform(0.0, 1.0, (n, 1)) * rng.uniform(0.7, 1.0, (n, n_inv))
    q = np.sqrt((1.1 * peak) ** 2 - p**2) * rng.uniform(-1.0, 1.0, (n, n_inv))
    t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    return t(feeder.load_kw * scale), t(feeder.load_kvar * scale), t(-p), t(q)


def tap_settings(feeder, n: int, seed: int):
    """Per-row regulator taps drawn from three settings (the default among them)."""
    default = torch.tensor([r.tap for r in feeder.regulators])
    gen = torch.Generator().manual_seed(seed)
    choices = torch.stack([default, default + 2, default - 3])
    return choices[torch.randint(0, 3, (n,), generator=gen)]


def control_taps(feeder, n: int, seed: int):
    """Per-row taps of IEEE 37's ganged regulator under tap control: five settings (the
    default among them), the same tap on every phase of a row."""
    default = torch.tensor([r.tap for r in feeder.regulators])
    gen = torch.Generator().manual_seed(seed)
    offsets = torch.tensor([0, 3, -4, 7, -9])[torch.randint(0, 5, (n,), generator=gen)]
    return default + offsets[:, None]
