"""Starting rows on scenarios: the static operating point, then the warm-up
(:class:`EpisodeStart`, a part of :class:`~derbench.envs.simulator.FeederSimulator`)."""

from __future__ import annotations

import torch

from derbench.der.attacks import KINDS
from derbench.der.observers import imbalance
from derbench.envs.readout import _where
from derbench.envs.scenario import Scenario

INIT_ITERATIONS = 8  # damped power flows to find the static operating point before the warm-up


class EpisodeStart:
    """:meth:`reset`: a row's episode is a pure function of its scenario."""

    def reset(self, rows: torch.Tensor, scenarios: list[Scenario]) -> None:
        """Start ``rows`` on ``scenarios``: static operating point, then the warm-up."""
        cfg, dev = self.cfg, self.device
        rows = rows.to(dev)
        for r, sc in zip(rows.tolist(), scenarios, strict=True):
            self.scenarios[r] = sc
        col = lambda attr, dtype: torch.tensor([getattr(s, attr) for s in scenarios], dtype=dtype, device=dev)  # noqa: E731
        self.start[rows] = col("profile_start", torch.long)
        self.seed[rows] = col("seed", torch.long)
        self.share[rows] = col("share", torch.float64)
        self.load_base[rows] = self.load_kw_nom * (cfg.load_level * col("load_scale", torch.float64)).view(-1, 1)
        self.pv_base[rows] = self.pv_peak * (cfg.pv_level * col("pv_scale", torch.float64)).view(-1, 1)
        self.s_rated[rows] = cfg.sbar_ratio * self.pv_base[rows]
        if len(self.feeder.regulators):
            taps = torch.tensor([s.taps for s in scenarios], dtype=torch.long, device="cpu")
            self.backend.set_taps(rows.cpu(), taps)
            if self.tap_control is not None:
                self.tap_control.reset(rows, taps[:, 0])
                phase = torch.tensor([s.regulator_phase for s in scenarios], device=dev)
                self.sense_node[rows] = self._sense_nodes[phase]
        # The solver starts from the feeder's base case, not from the row's last solve, so the
        # episode is a pure function of its scenario (whichever row or process runs it).
        self.backend.reset(rows.cpu())
        self.t[rows] = -cfg.warmup_s
        self.decision[rows] = 0
        self.failed[rows] = False
        self.offsets[rows] = 0.0
        eta = self.eta_default.expand(len(rows), 2, -1, -1).clone()
        self.eta_pending[rows] = self.eta_default
        self.switch_at[rows] = 0
        # Output filter constants (+ noise when randomised), the same for both parts until an
        # oscillation attack rewrites the attacker parts' response time.
        w_def = torch.full((len(rows), self.n_inv), cfg.w_out, dtype=torch.float64, device="cpu")  # CPU draws: the same bits on every device
        if cfg.w_out_std > 0:
            gens = [torch.Generator().manual_seed(s.seed) for s in scenarios]
            noise = torch.stack([torch.randn(self.n_inv, generator=g, dtype=torch.float64, device="cpu") for g in gens])
            w_def = (w_def + cfg.w_out_std * noise).clamp_min(0.01)
        w_out = torch.stack([w_def, w_def], dim=1).to(dev)

        # Static operating point: from unity power factor, a damped fixed point of "power flow
        # -> curves" (undamped, the loop gain of the default curves exceeds 1 on a loaded
        # feeder). Rows where it does not settle (IEEE 8500: the many secondary-side inverters'
        # aggregate gain makes it diverge) start at unity power factor and let the warm-up's
        # filtered dynamics find the operating point.
        mask = torch.zeros(self.n, dtype=torch.bool, device=dev)
        mask[rows] = True
        _, _, p_avail = self._inputs(self.t)
        ones = torch.ones(len(rows), self.n_inv, dtype=torch.float64, device=dev)
        def bank_reset(sel, v):  # sel: a bool mask over ``rows``
            self.bank.reset(rows[sel], attacked_share=self.share[rows[sel]], eta=eta[sel], v=v[sel],
                            p_avail=p_avail[rows[sel]], s_rated=self.s_rated[rows[sel]], w_out=w_out[sel])

        every = torch.ones(len(rows), dtype=torch.bool, device=dev)
        bank_reset(every, ones)
        self.bank.set_unity_power_factor(rows, p_avail[rows])
        vmag, ok, _, _ = self._solve(self.t, rows.cpu())
        v_start = v_inv = self.inverter_average(vmag)[rows]
        for _ in range(INIT_ITERATIONS):
            bank_reset(every, v_inv)
            vmag, ok, _, _ = self._solve(self.t, rows.cpu())
            v_new = 0.5 * v_inv + 0.5 * self.inverter_average(vmag)[rows]
            step, v_inv = (v_new - v_inv).abs().amax(dim=-1), v_new
        bank_reset(every, v_inv)
        unsettled = ~ok[rows] | (step > 1e-3)
        if unsettled.any():
            bank_reset(unsettled, v_start)
            moved = rows[unsettled]
            self.bank.set_unity_power_factor(moved, p_avail[moved])
            # only these rows are solved again: a settled row's solution must not depend on
            # whether another row of its batch settled (the OpenDSS backend warm-starts)
            again = torch.zeros(self.n, dtype=torch.bool, device=dev)
            again[moved] = True
            vmag2, ok2, _, _ = self._solve(self.t, moved.cpu())
            vmag, ok = _where(again, vmag2, vmag), torch.where(again, ok2, ok)
            v_inv = torch.where(unsettled.view(-1, 1), v_start, v_inv)
        self.failed[rows] = ~ok[rows]
        v_mon = vmag[:, : self.n_monitored]
        v_all = self.inverter_average(vmag)
        self.vo_obs.reset(rows, (v_all if self.per_device_vo else v_mon)[rows])
        if self.local_vo is not None:
            self.local_vo.reset(rows, self._node_voltage(v_mon)[rows])
        kind = torch.tensor([KINDS.index(s.attack) for s in scenarios], device=dev)
        end = cfg.attack_end_s if cfg.attack_end_s is not None else cfg.episode_s + 1
        self.attack.reset(rows, kind, cfg.attack_start_s, end, v_inv)
        vi_bus = imbalance(v_mon[:, self.imb_index])
        self._snapshot(mask, v_mon, v_all, self.vo_obs.value, vi_bus, *vi_bus.max(dim=-1), p_avail,
                       None if self.local_vo is None else self._node_vo(self.local_vo.value))
        if cfg.warmup_s:
            self.run(mask, cfg.warmup_s, record=False)
            # The VO observer starts at rest with the controlled episode, so the warm-up's
            # settling transient is not counted as oscillation.
            v_rest = self.snap["v_inv"] if self.per_device_vo else self.snap["v_mon"]
            self.vo_obs.reset(rows, v_rest[rows])
            self.snap["vo"][rows] = 0.0
            self.snap["vo_worst"][rows] = 0.0
            if self.local_vo is not None:
                self.local_vo.reset(rows, self._node_voltage(self.snap["v_mon"])[rows])
                self.snap["vo_local"][rows] = 0.0

