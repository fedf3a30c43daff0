"""First-order filters discretised with the bilinear (Tustin) transform, T = 1 s.

Low-pass H(s) = w / (s + w):
    y_k = [T w (x_k + x_{k-1}) - (T w - 2) y_{k-1}] / (2 + T w)
High-pass H(s) = s / (s + h):
    y_k = [x_k - x_{k-1} - (h T / 2 - 1) y_{k-1}] / (1 + h T / 2)
(model-facts.md, "Inverter" and "Observers"; PyCIGAR's discretisation). All arguments are
tensors that broadcast; ``w`` and ``h`` in rad/s.
"""

from __future__ import annotations

import torch


def lowpass(x: torch.Tensor, x_prev: torch.Tensor, y_prev: torch.Tensor, w, dt: float = 1.0):
    tw = dt * w
    return (tw * (x + x_prev) - (tw - 2.0) * y_prev) / (2.0 + tw)


def highpass(x: torch.Tensor, x_prev: torch.Tensor, y_prev: torch.Tensor, h, dt: float = 1.0):
    half = h * dt / 2.0
    return (x - x_prev - (half - 1.0) * y_prev) / (1.0 + half)
