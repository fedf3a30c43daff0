"""The power-flow backend interface: what the environment asks of a feeder solver.

A backend solves ``n`` independent copies of one feeder (one per scenario of a batch). Each
simulated second the environment hands it every load's demand and every inverter's P/Q, and
gets back complex node voltages plus a converged flag per scenario. Backends differ in how
they solve (OpenDSS contexts, batched tensors), never in what they return, so the
environment does not know which one runs.

Units and signs: kW / kvar in the load convention (positive = consumed, so PV output is
negative); node voltages in volts, complex, in ``feeder.node_names`` order.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch

from derbench.grid.feeder import Feeder


class PowerFlowBackend(ABC):
    """Solves ``n`` scenarios of ``feeder``; see the module docstring for the contract."""

    name: str = "abstract"

    def __init__(self, feeder: Feeder, n: int):
        if n < 1:
            raise ValueError(f"a backend needs at least one scenario, got n={n}")
        self.feeder = feeder
        self.n = n

    @abstractmethod
    def set_taps(self, rows: torch.Tensor, taps: torch.Tensor) -> None:
        """Fix regulator positions (steps, ``[len(rows), n_regulators]``) for ``rows``."""

    @abstractmethod
    def reset(self, rows: torch.Tensor) -> None:
        """Return ``rows`` to the solver state the backend was built with (the feeder's base
        case), so that what they solve next depends only on their inputs, never on what they
        solved before: an episode started after ``reset`` is a pure function of its scenario,
        whichever row or process runs it."""

    @abstractmethod
    def solve(
        self,
        load_kw: torch.Tensor,
        load_kvar: torch.Tensor,
        inv_kw: torch.Tensor,
        inv_kvar: torch.Tensor,
        rows: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Solve the scenarios ``rows`` (all when None).

        Args:
            load_kw, load_kvar: ``[n, n_loads]`` demand at nominal voltage of every load
                (its own voltage model — constant P, Z or I — then applies).
            inv_kw, inv_kvar: ``[n, n_inverters]`` constant-power injection of every inverter.
            rows: long tensor of scenario indices to solve; the others keep their voltages.

        Returns:
            ``(v_nodes, converged)``: complex128 ``[n, n_nodes]`` volts and bool ``[n]``. A row
            that did not converge keeps its last converged voltages and reports False.
        """

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release solver resources."""
