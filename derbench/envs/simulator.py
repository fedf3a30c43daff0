"""The feeder simulator: power flow + inverters + observers + attacks, second by second.

It steps ``n`` independent scenarios together. Each row has its own scenario and its own
clock (``t``: controlled seconds, negative during warm-up), so rows can be reset one at a
time; a row that has finished its step (or failed to converge) is masked out of the power
flow and keeps its state. One simulated second:

1. defending inverters whose delayed new setting is due switch their breakpoints;
2. loads and available PV are read from the scenario's profile window;
3. the backend solves the power flow with the inverters' present P/Q; a regulator under
   time-mode tap control samples its sensed voltage, and rows whose tap it moves are solved
   again at the same second (OpenDSS's control iteration, ``derbench.grid.regulator``);
4. monitored and sensed voltages -> VO per inverter (PyCIGAR) or per channel, VI per
   three-phase bus, inverter terminal voltages;
5. the attack records the second and may (re)write the attacker breakpoints;
6. the inverters' filters and curves produce the P/Q for the next second.

The common case — every row active — skips all masking (``active=None`` below), which
keeps the per-second tensor work small next to the power flow.
"""

from __future__ import annotations

import torch

from derbench.der import fused
from derbench.der.attacks import OSCILLATION, AttackState
from derbench.der.inverter import ATTACK, DEFEND, InverterBank
from derbench.der.observers import DeviceOscillationObserver, OscillationObserver, imbalance
from derbench.envs import run_loop
from derbench.envs.config import EnvConfig
from derbench.envs.readout import V_RANGE_A, LocalStats, Readout, StepStats, _where  # noqa: F401 (re-exported)
from derbench.envs.run_loop import RunAccumulators
from derbench.envs.scenario import Scenario
from derbench.envs.start import EpisodeStart
from derbench.grid.backend import PowerFlowBackend
from derbench.grid.feeder import Feeder
from derbench.grid.profiles import derive_profiles
from derbench.grid.regulator import TapControl
from derbench.rowwise import SparseRows

SUN_KW, P_MAX_FLOOR = 1e-6, 1e-9  # _p_ratio: a defending part with sun; the p_max clamp


def _hash_delay(seed: torch.Tensor, decision: torch.Tensor, n_inv: int, high: int) -> torch.Tensor:
    """Integer delays in 0..high per (row, inverter), a pure function of (seed, decision, inverter)."""
    inv = torch.arange(n_inv, device=seed.device)
    x = (seed.view(-1, 1) * 1_000_003 + decision.view(-1, 1) * 7_919 + inv) & 0xFFFFFFFF
    for _ in range(3):  # integer avalanche (32-bit multiply-xorshift)
        x = ((x ^ (x >> 16)) * 0x45D9F3B) & 0xFFFFFFFF
    x = x ^ (x >> 16)
    return x.remainder(high + 1)


class FeederSimulator(EpisodeStart, Readout):
    """``n`` scenarios of one feeder; see the module docstring (starting rows:
    :class:`~derbench.envs.start.EpisodeStart`; reports: :class:`~derbench.envs.readout.Readout`)."""

    _loop_in_c = True  # the compiled engine's run loop where it applies (False: the per-call path)

    def __init__(
        self,
        feeder: Feeder,
        backend: PowerFlowBackend,
        config: EnvConfig,
        *,
        device: torch.device | str = "cpu",
        compiled: bool = False,
    ):
        self.feeder, self.backend, self.cfg = feeder, backend, config
        compiled = self.compiled = bool(compiled)  # the compiled engine's device dynamics
        self.n = n = backend.n
        self.device = device = torch.device(device)
        f64 = dict(dtype=torch.float64, device=device)
        n_inv = self.n_inv = feeder.n_inverters

        # Profiles, time-major ([T, L] / [T, N]) so one second's values are one row.
        prof = derive_profiles(feeder.name, len(feeder.load_names))
        self.profile_length = prof.length
        inv_load = torch.as_tensor(feeder.inverter_load_index, device=device)
        self.load_shape = torch.as_tensor(prof.load.T.copy(), **f64)
        self.pv_shape = torch.as_tensor(prof.pv.T.copy(), **f64)[:, inv_load].contiguous()
        self.load_kw_nom = torch.as_tensor(feeder.load_kw, **f64)
        # each load keeps its nominal power factor (IEEE 37: kvar/kW 0.47-0.5, pf ~0.9)
        self.load_q_ratio = torch.as_tensor(feeder.load_kvar, **f64) / self.load_kw_nom.clamp_min(1e-9)
        # peak PV = the manifest's pv_size (1 but on IEEE 8500, docs/model.md) x the load's nominal kW
        self.pv_peak = self.load_kw_nom[inv_load] * feeder.manifest.pv_size

        self.phase = torch.as_tensor(feeder.inverter_phase, device=device)
        onehot = torch.zeros(n_inv, 4, **f64)
        onehot[torch.arange(n_inv, device=device), self.phase] = 1.0
        # [N, 3], three-phase split evenly; products row by row (batch-size free, derbench.rowwise)
        self.phase_split = SparseRows(onehot[:, :3] + onehot[:, 3:] / 3.0)
        self.single_phase = (self.phase < 3).to(torch.float64)
        # Which voltages are watched (VO / VI) and which each inverter senses.
        self.layout = layout = feeder.layout(
            config.monitor or feeder.manifest.voltage, config.sensing or feeder.manifest.sensing
        )
        # The channel matrix is real (+-1/base), so |M V| needs two real products, not a complex one.
        if abs(layout.channel_matrix.imag).max() > 0:
            raise ValueError("channel matrix must be real")
        self.channels = SparseRows(torch.as_tensor(layout.channel_matrix.real.T.copy(), **f64))
        self.inverter_average = SparseRows(torch.as_tensor(layout.inverter_average.T, **f64))
        self.n_monitored = layout.n_monitored
        self.imb_index = torch.as_tensor(layout.imbalance_index, device=device)
        # PyCIGAR's reward averages over devices: the share of inverters on each phase.
        counts = torch.bincount(self.phase, minlength=4)[:3].to(torch.float64)
        self.phase_weight = (counts / n_inv).to(device)
        self.eta_default = torch.tensor(config.eta_default, **f64).expand(n_inv, 5)
        self.single_phase_onehot = onehot[:, :3] * self.single_phase.view(-1, 1)  # [N, 3]

        # the compiled engine: the per-second work outside the power flow as C calls (derbench.der.fused)
        self._fused = fused.kernels(torch.float64, device) if compiled else None
        self._ratio_coef = torch.tensor([SUN_KW, P_MAX_FLOOR], dtype=torch.float64)
        self.bank = InverterBank(n, n_inv, w_meas=config.w_meas, w_out=config.w_out, device=device, compiled=compiled)
        vo_args = dict(h=config.vo_h, c=config.vo_c, l=config.vo_l, gain=config.vo_gain, device=device,
                       compiled=compiled)
        self.per_device_vo = config.vo_observer == "device"
        if self.per_device_vo:
            self.vo_obs = DeviceOscillationObserver(n, n_inv, **vo_args)
            self.vo_bus = list(feeder.inverter_bus)  # the bus of each VO observer
        else:
            self.vo_obs = OscillationObserver(n, layout.n_monitored, **vo_args)
            self.vo_bus = [c.bus for c in layout.channels]
        self.local_vo = None
        if config.deploy == "local":  # VO observers on the nearest three-phase nodes (docs/model.md)
            buses = list(layout.imbalance_buses)
            self.local_nodes = sorted(set(feeder.inverter_node), key=buses.index)
            at = torch.as_tensor([buses.index(b) for b in self.local_nodes], device=device)
            self.local_bus_index = at  # [M] into the three-phase buses
            self.local_channels = self.imb_index[at]  # [M, 3] monitored channels of each node
            self.inverter_node_index = torch.as_tensor(
                [self.local_nodes.index(b) for b in feeder.inverter_node], device=device)  # [N]
            observer = DeviceOscillationObserver if self.per_device_vo else OscillationObserver
            self.local_vo = observer(n, 3 * len(self.local_nodes), **vo_args)  # one per phase
        self.attack = AttackState(
            n, self.phase, self.eta_default,
            osc_offsets=config.osc_offsets, imb_shift=config.imb_shift, rearm=config.rearm, compiled=compiled,
        )
        li = lambda v=0: torch.full((n,), v, dtype=torch.long, device=device)  # noqa: E731
        self.t, self.start, self.seed, self.decision = li(), li(), li(), li()
        self.share = torch.zeros(n, **f64)
        self.load_base = self.load_kw_nom.expand(n, -1).clone()  # nominal kW x scenario scale
        self.pv_base = self.pv_peak.expand(n, -1).clone()  # peak PV x scenario scale
        self.s_rated = config.sbar_ratio * self.pv_base  # Sbar = 1.1 x peak PV
        self.offsets = torch.zeros(n, 3, **f64)  # the agent's present target offsets
        self.eta_pending = self.eta_default.expand(n, -1, -1).clone()
        self.switch_at = torch.zeros(n, n_inv, dtype=torch.long, device=device)
        self._switch_seconds = 0  # seconds left in which a delayed setting may still be due
        self.failed = torch.zeros(n, dtype=torch.bool, device=device)
        rc = feeder.regulator_control
        self.tap_control = None if rc is None else TapControl(
            rc, n, base_v=feeder.regulator_base_v, device=device, compiled=compiled)
        if rc is not None:  # the node each row's control senses (its scenario's phase)
            self._sense_nodes = torch.as_tensor(feeder.regulator_sense_nodes, device=device)
            self.sense_node = self._sense_nodes[0].expand(n).clone()
        self.scenarios: list[Scenario | None] = [None] * n
        self.snap: dict = {}  # latest per-second quantities, [n, ...] each

    # ---------------------------------------------------------------------------------
    def _inputs(self, t: torch.Tensor):
        """Loads and available PV at controlled second ``t`` ([n])."""
        if self._fused is not None:  # one call, the same products
            return self._fused.inputs(self.start, None if self.cfg.freeze_profile else t, self.cfg.warmup_s,
                                      self.profile_length, self.load_base, self.load_shape, self.load_q_ratio,
                                      self.pv_base, self.pv_shape)
        offset = 0 if self.cfg.freeze_profile else self.cfg.warmup_s + t
        idx = (self.start + offset).clamp_(0, self.profile_length - 1)
        load_kw = self.load_base * self.load_shape[idx]
        return load_kw, load_kw * self.load_q_ratio, self.pv_base * self.pv_shape[idx]

    def _solve(self, t: torch.Tensor, rows: torch.Tensor | None):
        """Power flow at second ``t``: channel magnitudes [n, C_all] (pu), converged, P_avail
        and whether every row converged; with tap control, also the controlled regulator's
        sensed voltage (volts, [n])."""
        sensed = self.tap_control is not None
        if self._fused is None:
            load_kw, load_kvar, p_avail = self._inputs(t)
            v_nodes, ok = self.backend.solve(load_kw, load_kvar, self.bank.total_p, self.bank.total_q, rows)
            all_ok = getattr(self.backend, "all_converged", None)  # the torch engine has read it: no 2nd sync
            all_ok = bool(ok.all()) if all_ok is None else all_ok
            v_nodes = v_nodes.to(self.device)
            parts = torch.view_as_real(v_nodes).transpose(1, 2).reshape(2 * self.n, -1)
            re_im = self.channels(parts).view(self.n, 2, -1)  # real and imaginary parts
            vmag = torch.hypot(re_im[:, 0], re_im[:, 1])
            self._v_sensed = v_nodes.gather(1, self.sense_node.view(-1, 1)).abs().squeeze(1) if sensed else None
        else:  # the torch backend's power rows in one call; the same views and gathered entries
            # as above, their magnitudes with C's hypot (as the run loop's, derbench.envs.run_loop)
            power, p_avail = self._fused.power(
                self.start, None if self.cfg.freeze_profile else t, self.cfg.warmup_s, self.profile_length,
                self.load_base, self.load_shape, self.load_q_ratio, self.pv_base, self.pv_shape, self.bank.p, self.bank.q)
            v_nodes, ok, all_ok = self.backend.solve_power(power, rows)
            vmag = self._fused.magnitudes(v_nodes, self.channels)
            self._v_sensed = self._fused.pick_abs(v_nodes, self.sense_node) if sensed else None
        return vmag, ok.to(self.device), p_avail, all_ok

    def _regulate(self, active: torch.Tensor, vmag: torch.Tensor, ok: torch.Tensor, all_ok: bool):
        """Tap control after this second's solve of the ``active`` rows: sample, run the due
        actions, solve the rows whose tap moved again at the same second and sample them once
        more (OpenDSS's control iteration). Returns the channel magnitudes, converged flags and
        whether every row converged."""
        ctl = self.tap_control
        ctl.sample(self.t, self._v_sensed, active, ok)
        moved, any_moved = ctl.act_any(self.t, active, ok)
        if not any_moved:
            return vmag, ok, all_ok
        rows = moved.nonzero().flatten()
        self.backend.set_taps(rows.cpu(), ctl.tap[rows].view(-1, 1).cpu())
        vmag2, ok2, _, all_ok2 = self._solve(self.t, rows.cpu())
        ctl.sample(self.t, self._v_sensed, moved, ok2)
        # (a row that did not converge at first was not sampled, so it did not move)
        return _where(moved, vmag2, vmag), torch.where(moved, ok2, ok), all_ok and all_ok2

    def apply_action(self, offsets: torch.Tensor, rows_mask: torch.Tensor) -> None:
        """New offsets for the defending parts, each inverter after its own delay: per phase
        (``[n, 3]``), or per inverter (``[n, N, 3]``, deploy="local": each applies its own
        phase's). Three-phase inverters keep their default curves."""
        offsets = offsets.to(self.device, torch.float64)
        if offsets.dim() == 3:
            idx = self.phase.clamp(max=2).view(1, -1, 1).expand(offsets.shape[0], -1, 1)
            own = offsets.gather(2, idx).squeeze(-1) * self.single_phase  # [n, N]
            # the per-phase record: the mean offset of each phase's single-phase inverters
            per_phase = (own.unsqueeze(-1) * self.single_phase_onehot).sum(1)
            per_phase = per_phase / self.single_phase_onehot.sum(0).clamp_min(1.0)
            self.offsets = torch.where(rows_mask.view(-1, 1), per_phase, self.offsets)
            shift = own.unsqueeze(-1)
        else:
            self.offsets = torch.where(rows_mask.view(-1, 1), offsets, self.offsets)
            shift = (offsets[:, self.phase.clamp(max=2)] * self.single_phase).unsqueeze(-1)
        new_eta = self.eta_default + shift  # [n, N, 5]
        delay = _hash_delay(self.seed, self.decision, self.n_inv, self.cfg.delay_max_s)
        m = rows_mask.view(-1, 1)
        self.eta_pending = torch.where(m.unsqueeze(-1), new_eta, self.eta_pending)
        self.switch_at = torch.where(m, self.t.view(-1, 1) + delay, self.switch_at)
        self.decision = torch.where(rows_mask, self.decision + 1, self.decision)
        self._switch_seconds = self.cfg.delay_max_s + 1

    # ---------------------------------------------------------------------------------
    def run(self, rows_mask: torch.Tensor, seconds: int, *, record: bool = True,
            keep_seconds: bool = False) -> StepStats:
        """Simulate up to ``seconds`` for the rows in ``rows_mask``.

        ``record=False`` is the warm-up: rows run up to controlled second 0. Otherwise each
        row stops at the end of its episode. ``keep_seconds`` returns every simulated second
        in ``StepStats.per_second`` (:meth:`second`), zero-padded to ``seconds`` columns.
        """
        limit = (self.cfg.episode_s - self.t) if record else -self.t
        remaining = torch.where(rows_mask & ~self.failed, limit.clamp(0, seconds), 0)
        a = RunAccumulators(self, remaining)
        # the compiled engine on the training configuration: stretches of seconds in one C call
        # (derbench.envs.run_loop), the seconds it returns at on the per-call path below
        loop = None if keep_seconds or not self._loop_in_c else run_loop.RunLoop.get(self)
        steps, i = int(remaining.max()), 0
        while i < steps:
            if loop is not None:
                done, event = loop.run(a, steps - i)
                i += done
                if event == run_loop.NONE_ACTIVE or i >= steps:
                    break
                if event == run_loop.MASK:  # (rows done or failed: masked seconds from here)
                    loop = None
            if not self._second(a, keep_seconds):
                break
            i += 1
        per_s = a.done_s.clamp_min(1).to(torch.float64)
        stats = self._stats(a.vo_max, a.vi_max, a.converged, a.done_s, a.vo_sum / per_s, a.ratio_sum / per_s,
                            None if a.local_sum is None else a.local_sum / per_s.view(-1, 1), cost=a.cost)
        if keep_seconds:
            kept = a.kept
            if len(kept) < seconds:  # the episode's last step, or rows already done
                none = torch.zeros(self.n, dtype=torch.bool, device=self.device)
                kept += [torch.zeros_like(self.second(none, none))] * (seconds - len(kept))
            stats.per_second = torch.stack(kept, dim=1)
        return stats

    def _second(self, a: RunAccumulators, keep_seconds: bool) -> bool:
        """One second of :meth:`run` on the per-call path (False: no row is active)."""
        remaining, done_s, converged = a.remaining, a.done_s, a.converged
        vo_max, vi_max, vo_sum, ratio_sum = a.vo_max, a.vi_max, a.vo_sum, a.ratio_sum
        if self._fused is None:
            active = (done_s < remaining) & ~self.failed
            all_on = bool(active.all())
            if not all_on and not bool(active.any()):
                return False
        else:  # the mask and its count in one call
            active, on = self._fused.tick(done_s, remaining, self.failed)
            all_on = on == self.n
            if on == 0:
                return False
        if self._switch_seconds > 0:  # a delayed defending setting may be due
            due = active.view(-1, 1) & (self.t.view(-1, 1) >= self.switch_at)
            self.bank.eta[:, DEFEND] = torch.where(due.unsqueeze(-1), self.eta_pending, self.bank.eta[:, DEFEND])
            self._switch_seconds -= 1
        vmag, ok, p_avail, all_ok = self._solve(self.t, None if all_on else active.nonzero().flatten().cpu())
        solved = active
        if self.tap_control is not None:
            vmag, ok, all_ok = self._regulate(active, vmag, ok, all_ok)
        if not all_ok:
            newly_failed = active & ~ok
            converged &= ~newly_failed
            self.failed |= newly_failed
            active = active & ok
            all_on = False
        every = None if all_on else active  # None: no masking needed
        v_mon = vmag[:, : self.n_monitored]
        v_inv = self.inverter_average(vmag) if self._fused is None else self._fused.rows(vmag, self.inverter_average)
        vo = self.vo_obs.step(v_inv if self.per_device_vo else v_mon, every)
        vo_local = None
        if self.local_vo is not None:  # a node's VO: its worst phase's
            vo_local = self._node_vo(self.local_vo.step(self._node_voltage(v_mon), every))
            a.local_sum = _where(every, a.local_sum + vo_local, a.local_sum)
        if self._fused is None:
            vi_bus = imbalance(v_mon[:, self.imb_index])
            vo_worst = vo.amax(dim=-1)
            vi_worst, worst_bus = vi_bus.max(dim=-1)
        else:
            vi_bus, vi_worst, worst_bus, vo_worst = self._fused.stats(vmag, self.n_monitored, self.imb_index, vo)
        changed, eta_att = self.attack.step(self.t, v_inv, vo_worst, vi_worst, active)
        if eta_att is not None:
            self.bank.eta[changed, ATTACK] = eta_att
            if self.cfg.osc_w_out is not None:  # the oscillation attacker's response time
                osc = changed[self.attack.kind[changed] == OSCILLATION]
                on = self.attack.launched[osc]
                self.bank.set_output_filter(osc[on], ATTACK, self.cfg.osc_w_out)
                self.bank.set_output_filter(osc[~on], ATTACK, None)
        self.bank.step(v_inv, p_avail, self.s_rated, every)
        self._snapshot(every, v_mon, v_inv, vo, vi_bus, vi_worst, worst_bus, p_avail, vo_local,
                       None if self._fused is None else vo_worst)
        if self._fused is None:
            a.vo_max = _where(every, torch.maximum(vo_max, vo_worst), vo_max)
            a.vi_max = _where(every, torch.maximum(vi_max, vi_worst), vi_max)
            a.vo_sum = _where(every, vo_sum + vo.mean(dim=-1), vo_sum)
            a.ratio_sum = _where(every, ratio_sum + self._p_ratio(p_avail), ratio_sum)
        else:  # in place: the four are this loop's own tensors, read only after it
            self._fused.accumulate(vo, vo_worst, vi_worst, p_avail, self.bank.share, self.bank.u_p,
                                   self._ratio_coef, vo_max, vi_max, vo_sum, ratio_sum, every)
        outside = ((v_mon < V_RANGE_A[0]) | (v_mon > V_RANGE_A[1])).sum(-1)
        a.cost = _where(every, a.cost + outside, a.cost)
        if keep_seconds:
            a.kept.append(self.second(solved, active).clone())  # state may change in place later
        if self._fused is None:
            step = active.long()
            self.t += step
            done_s += step
        else:
            self._fused.advance(active, self.t, done_s)
        return True

    def _p_ratio(self, p_avail: torch.Tensor) -> torch.Tensor:
        """Mean over sunny defending inverters of |p_set| / p_max (1 when none has sun)."""
        p_max = p_avail * self.bank.share[:, DEFEND]
        sun = p_max > SUN_KW
        ratio = (self.bank.u_p[:, DEFEND].abs() / p_max.clamp_min(P_MAX_FLOOR)) * sun
        n_sun = sun.sum(-1)
        return torch.where(n_sun > 0, ratio.sum(-1) / n_sun.clamp_min(1), 1.0)

