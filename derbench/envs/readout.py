"""What the simulator reports: the latest second's snapshot, a step's statistics and the
per-second record (:class:`Readout`, a part of :class:`~derbench.envs.simulator.FeederSimulator`)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict

from derbench.der.inverter import ATTACK, DEFEND

V_RANGE_A = (0.95, 1.05)  # ANSI C84.1 range A, service voltage (pu): the safety cost's band
Q_NORM, Q_FLOOR_KW = 1.5e-3, 10.0  # PyCIGAR's q_avail_nom observation: 1.5e-3 sqrt(|S^2 - max(10, P)^2|)


def _where(mask: torch.Tensor | None, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """``new`` on the rows of ``mask`` (all rows when None), ``old`` elsewhere."""
    if mask is None:
        return new
    return torch.where(mask.view(-1, *([1] * (new.dim() - 1))), new, old)


@dataclass
class StepStats:
    """What one agent step produced, per row (tensors of shape [n] or [n, 3])."""

    vo_max: torch.Tensor  # max over the step's seconds of the worst VO
    vo_mean: torch.Tensor  # mean over the step's seconds of the mean VO over observers (PyCIGAR's y)
    vi_max: torch.Tensor  # max over the step's seconds of the worst VI
    vo_end: torch.Tensor
    vi_end: torch.Tensor
    v_bus: torch.Tensor  # [n, 3] phase voltages of the worst-VI bus, last second
    p_def: torch.Tensor  # [n, 3] kW injected per phase by defending parts (generation > 0)
    q_def: torch.Tensor
    p_att: torch.Tensor
    q_att: torch.Tensor
    curtail: torch.Tensor  # mean over defending inverters of (1 - p/p_max)^2, last second
    p_ratio: torch.Tensor  # mean over the step's seconds and sunny defending inverters of p_set/p_max
    q_avail_nom: torch.Tensor  # observation feature (normalised)
    attack_active: torch.Tensor
    converged: torch.Tensor
    seconds: torch.Tensor  # seconds simulated in this step
    cost: torch.Tensor | None = None  # monitored node-seconds outside V_RANGE_A in this step
    per_second: TensorDict | None = None  # [n, step_s] when asked for (see ``run``)
    local: LocalStats | None = None  # deploy="local": what each inverter's node measured


@dataclass
class LocalStats:
    """Per nearest three-phase node (``[n, M]``) and per inverter (``[n, N]``), deploy="local"."""

    vo_mean: torch.Tensor  # [n, M] mean over the step's seconds of the node's VO (its worst phase's)
    vi_end: torch.Tensor  # [n, M] the node's VI, last second
    v_end: torch.Tensor  # [n, M, 3] its phase voltages, last second
    q_avail_nom: torch.Tensor  # [n, N] each inverter's q_avail_nom observation feature


class Readout:
    """The simulator's reports, read off its state (``snap``, ``bank``, ``attack``, ...)."""

    def _snapshot(self, mask, v_mon, v_inv, vo, vi_bus, vi_worst, worst_bus, p_avail, vo_local=None,
                  vo_worst=None) -> None:
        """Keep the latest second's quantities of the rows in ``mask`` (None: all rows);
        ``vo_worst``: ``vo.amax(-1)`` when already computed."""
        vo_worst = vo.amax(dim=-1) if vo_worst is None else vo_worst
        new = dict(v_mon=v_mon, v_inv=v_inv, vo=vo, vi_bus=vi_bus, vo_worst=vo_worst, vi_worst=vi_worst,
                   worst_bus=worst_bus, p_avail=p_avail)
        if vo_local is not None:
            new["vo_local"] = vo_local
        if not self.snap or mask is None:
            self.snap = new
        else:
            self.snap = {k: _where(mask, v, self.snap[k]) for k, v in new.items()}

    def _node_voltage(self, v_mon: torch.Tensor) -> torch.Tensor:
        """[n, 3 M] the phase voltages of the nearest three-phase nodes (the VO inputs)."""
        return v_mon[:, self.local_channels.flatten()]

    def _node_vo(self, vo_phases: torch.Tensor) -> torch.Tensor:
        """[n, M] each node's VO from its phases' observers ``[n, 3 M]``: the worst phase's."""
        return vo_phases.view(self.n, -1, 3).amax(-1)

    def worst_bus_voltages(self) -> torch.Tensor:
        """[n, 3] phase voltages of each row's worst-imbalance bus at its latest second."""
        bus = self.imb_index[self.snap["worst_bus"]]  # [n, 3] channel indices
        return self.snap["v_mon"].gather(1, bus)

    def _phase_totals(self, x: torch.Tensor) -> torch.Tensor:
        """Per-phase totals of a per-inverter quantity, injection positive."""
        return -self.phase_split(x)

    def _stats(self, vo_max, vi_max, converged, seconds, vo_mean=None, p_ratio=None, local_vo=None,
               cost=None) -> StepStats:
        snap, bank = self.snap, self.bank
        share_def = bank.share[:, DEFEND]  # [n, 1]
        p_max = snap["p_avail"] * share_def
        sun = p_max > 1e-6
        ratio = torch.where(sun, -bank.p[:, DEFEND] / p_max.clamp_min(1e-9), 1.0)
        curtail = ((1.0 - ratio) ** 2 * sun).sum(-1) / sun.sum(-1).clamp_min(1)
        s_def = self.s_rated * share_def
        q_inv = (s_def**2 - p_max.clamp_min(Q_FLOOR_KW) ** 2).abs().sqrt()
        q_nom = q_inv.mean(-1) * Q_NORM
        local = None
        if self.local_vo is not None:
            local = LocalStats(
                vo_mean=snap["vo_local"] if local_vo is None else local_vo,
                vi_end=snap["vi_bus"][:, self.local_bus_index],
                v_end=snap["v_mon"][:, self.local_channels], q_avail_nom=q_inv * Q_NORM,
            )
        return StepStats(
            vo_max=vo_max, vi_max=vi_max, vo_end=snap["vo_worst"], vi_end=snap["vi_worst"],
            vo_mean=snap["vo"].mean(-1) if vo_mean is None else vo_mean,
            p_ratio=self._p_ratio(snap["p_avail"]) if p_ratio is None else p_ratio,
            v_bus=self.worst_bus_voltages(),
            p_def=self._phase_totals(bank.p[:, DEFEND]), q_def=self._phase_totals(bank.q[:, DEFEND]),
            p_att=self._phase_totals(bank.p[:, ATTACK]), q_att=self._phase_totals(bank.q[:, ATTACK]),
            curtail=curtail, q_avail_nom=q_nom, attack_active=self.attack.active(self.t - 1),
            converged=converged, seconds=seconds, local=local,
            cost=torch.zeros(self.n, dtype=torch.float64, device=self.device) if cost is None else cost,
        )

    def observe(self) -> StepStats:
        """The present state as step statistics of an empty step (used after a reset)."""
        zero = torch.zeros(self.n, dtype=torch.long, device=self.device)
        return self._stats(self.snap["vo_worst"], self.snap["vi_worst"], ~self.failed, zero)

    def second(self, solved: torch.Tensor, active: torch.Tensor) -> TensorDict:
        """The present second's quantities, ``[n]``: ``solved`` rows had their power flow run,
        ``active`` ones also converged (only those count; the others keep earlier values)."""
        snap, bank = self.snap, self.bank
        return TensorDict(
            {
                "sim_time": self.t.clone(),
                "solved": solved,
                "active": active,
                "v": snap["v_mon"],
                "vo": snap["vo"],  # per VO observer (bus: ``vo_bus``)
                "vo_mean": snap["vo"].mean(-1),
                "vi_bus": snap["vi_bus"],
                "vo_worst": snap["vo_worst"],
                "vi_worst": snap["vi_worst"],
                "worst_bus": snap["worst_bus"],
                "v_worst_bus": self.worst_bus_voltages(),
                "offsets": self.offsets.clone(),
                "p_def": self._phase_totals(bank.p[:, DEFEND]),
                "q_def": self._phase_totals(bank.q[:, DEFEND]),
                "p_att": self._phase_totals(bank.p[:, ATTACK]),
                "q_att": self._phase_totals(bank.q[:, ATTACK]),
                "inv_p": -bank.p,
                "inv_q": -bank.q,
                "inv_p_set": -bank.u_p,  # the curves' active-power setpoints, before H_o
                "p_avail": snap["p_avail"],
                "att_kva": self.share.view(-1, 1) * self.s_rated,  # rated kVA of the attacker parts
                "attack_active": self.attack.active(self.t),
                **({} if self.tap_control is None else {"reg_tap": self.tap_control.tap.clone()}),
            },
            batch_size=[self.n],
        )
