"""First-order filters discretised with the bilinear (Tustin) transform, T = 1 s.

Low-pass H(s) = w / (s + w):
    y_k = [T w (x_k + x_{k-1}) - (T w - 2) y_{k-1}] / (2 + T w)
        = a (x_k + x_{k-1}) + b y_{k-1},   a = T w / (2 + T w),  b = (2 - T w) / (2 + T w)
High-pass H(s) = s / (s + h):
    y_k = [x_k - x_{k-1} - (h T / 2 - 1) y_{k-1}] / (1 + h T / 2)
(model-facts.md, "Inverter" and "Observers"; PyCIGAR's discretisation). ``w`` and ``h`` in
rad/s, scalars or tensors that broadcast against the signals. The classes hold the
coefficients so the hot loop pays three tensor operations per filter.
"""

from __future__ import annotations

import torch


def lowpass(x: torch.Tensor, x_prev: torch.Tensor, y_prev: torch.Tensor, w, dt: float = 1.0):
    tw = dt * w
    return (tw * (x + x_prev) - (tw - 2.0) * y_prev) / (2.0 + tw)


def highpass(x: torch.Tensor, x_prev: torch.Tensor, y_prev: torch.Tensor, h, dt: float = 1.0):
    half = h * dt / 2.0
    return (x - x_prev - (half - 1.0) * y_prev) / (1.0 + half)


class LowPass:
    """``lowpass`` with precomputed coefficients."""

    def __init__(self, w, dt: float = 1.0):
        tw = dt * w
        self.a = tw / (2.0 + tw)
        self.b = (2.0 - tw) / (2.0 + tw)

    def __call__(self, x: torch.Tensor, x_prev: torch.Tensor, y_prev: torch.Tensor) -> torch.Tensor:
        return (x + x_prev).mul_(self.a).add_(y_prev * self.b)


class HighPass:
    """``highpass`` with precomputed coefficients."""

    def __init__(self, h: float, dt: float = 1.0):
        half = h * dt / 2.0
        self.a = 1.0 / (1.0 + half)
        self.b = (1.0 - half) / (1.0 + half)

    def __call__(self, x: torch.Tensor, x_prev: torch.Tensor, y_prev: torch.Tensor) -> torch.Tensor:
        return (x - x_prev).mul_(self.a).add_(y_prev, alpha=self.b)
