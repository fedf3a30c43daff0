"""Per-load 1 s load and PV profiles, derived reproducibly from one measured profile.

Source: ``feeders/profiles/load_solar_data.csv`` (PyCIGAR tutorial data, 4 h at 1 s: three
load columns and three PV columns). Each load ``j`` of a feeder gets

* a base column ``c = j mod 3`` (load column ``c`` for its demand, PV column ``c`` for its sun),
* a time shift ``s_j ~ U{0..600}`` s, taken on the mirrored extension of the column
  ``[x, reverse(x)]`` so the shifted series stays continuous,
* a scale ``k_j ~ U(0.9, 1.1)`` on the load shape,
* noise: a first-order low-pass (time constant 30 s) of white noise, 1 % (load) / 0.5 % (PV)
  of the column's level,

all drawn from ``numpy.random.default_rng(crc32(feeder name))``. Load shapes are then
normalised to mean ``k_j`` (so a load averages ``k_j`` x its nominal kW) and PV shapes to a
maximum of 1 over the whole profile (so the peak PV of an inverter is 100 % of its load's
nominal kW, as in the paper's set-up).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from derbench.grid.manifest import feeders_dir

SOURCE = "profiles/load_solar_data.csv"
MAX_SHIFT_S = 600
NOISE_TAU_S = 30.0


@lru_cache(maxsize=1)
def source_profile() -> tuple[np.ndarray, np.ndarray]:
    """The measured (load kW [T, 3], PV kW [T, 3]) columns."""
    path = feeders_dir() / SOURCE
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    if data.ndim != 2 or data.shape[1] != 6:
        raise ValueError(f"{path}: expected 6 columns (3 load, 3 PV), got shape {data.shape}")
    return data[:, :3], data[:, 3:]


def _lowpass_noise(rng: np.random.Generator, n: int, length: int, std: float) -> np.ndarray:
    a = np.exp(-1.0 / NOISE_TAU_S)
    white = rng.standard_normal((length, n)) * std * np.sqrt(1 - a * a)
    out = np.empty_like(white)
    acc = rng.standard_normal(n) * std
    for t in range(length):  # loop over time (vectorised over loads); runs once per feeder
        acc = a * acc + white[t]
        out[t] = acc
    return out.T


@dataclass(frozen=True)
class Profiles:
    """Shapes in per unit of each load's nominal kW: ``load[j, t]`` and ``pv[j, t]``."""

    load: np.ndarray  # [L, T], mean k_j
    pv: np.ndarray  # [L, T], max 1

    @property
    def length(self) -> int:
        return self.load.shape[1]


def derive_profiles(name: str, n_loads: int) -> Profiles:
    """Derive the profiles of feeder ``name`` with ``n_loads`` loads (see module docstring)."""
    load_src, pv_src = source_profile()
    length = load_src.shape[0]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    cols = np.arange(n_loads) % 3
    shifts = rng.integers(0, MAX_SHIFT_S + 1, size=n_loads)
    scales = rng.uniform(0.9, 1.1, size=n_loads)
    load_noise = _lowpass_noise(rng, n_loads, length, 0.01)
    pv_noise = _lowpass_noise(rng, n_loads, length, 0.005)

    def shifted(src: np.ndarray) -> np.ndarray:
        ext = np.concatenate([src, src[::-1]], axis=0)  # mirrored: continuous at the seam
        idx = shifts[:, None] + np.arange(length)[None, :]
        return ext[idx, cols[:, None]] / src.mean(axis=0)[cols][:, None]

    load = shifted(load_src) * (1.0 + load_noise)
    load = load / load.mean(axis=1, keepdims=True) * scales[:, None]
    pv = np.clip(shifted(pv_src) * (1.0 + pv_noise), 0.0, None)
    pv = pv / pv.max(axis=1, keepdims=True)
    return Profiles(load=load.astype(np.float32), pv=pv.astype(np.float32))
