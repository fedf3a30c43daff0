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

from dataclasses import dataclass

import torch
from tensordict import TensorDict

from derbench.der import fused
from derbench.der.attacks import KINDS, OSCILLATION, AttackState
from derbench.der.inverter import ATTACK, DEFEND, InverterBank
from derbench.der.observers import DeviceOscillationObserver, OscillationObserver, imbalance
from derbench.envs.config import EnvConfig
from derbench.envs.scenario import Scenario
from derbench.grid.backend import PowerFlowBackend
from derbench.grid.feeder import Feeder
from derbench.grid.profiles import derive_profiles
from derbench.grid.regulator import TapControl
from derbench.rowwise import SparseRows

SUN_KW, P_MAX_FLOOR = 1e-6, 1e-9  # _p_ratio: a defending part with sun; the p_max clamp
INIT_ITERATIONS = 8  # damped power flows to find the static operating point before the warm-up
Q_NORM, Q_FLOOR_KW = 1.5e-3, 10.0  # PyCIGAR's q_avail_nom observation: 1.5e-3 sqrt(|S^2 - max(10, P)^2|)


def _hash_delay(seed: torch.Tensor, decision: torch.Tensor, n_inv: int, high: int) -> torch.Tensor:
    """Integer delays in 0..high per (row, inverter), a pure function of (seed, decision, inverter)."""
    inv = torch.arange(n_inv, device=seed.device)
    x = (seed.view(-1, 1) * 1_000_003 + decision.view(-1, 1) * 7_919 + inv) & 0xFFFFFFFF
    for _ in range(3):  # integer avalanche (32-bit multiply-xorshift)
        x = ((x ^ (x >> 16)) * 0x45D9F3B) & 0xFFFFFFFF
    x = x ^ (x >> 16)
    return x.remainder(high + 1)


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
    per_second: TensorDict | None = None  # [n, step_s] when asked for (see ``run``)
    local: LocalStats | None = None  # deploy="local": what each inverter's node measured


@dataclass
class LocalStats:
    """Per nearest three-phase node (``[n, M]``) and per inverter (``[n, N]``), deploy="local"."""

    vo_mean: torch.Tensor  # [n, M] mean over the step's seconds of the node's VO (its worst phase's)
    vi_end: torch.Tensor  # [n, M] the node's VI, last second
    v_end: torch.Tensor  # [n, M, 3] its phase voltages, last second
    q_avail_nom: torch.Tensor  # [n, N] each inverter's q_avail_nom observation feature


class FeederSimulator:
    """``n`` scenarios of one feeder; see the module docstring."""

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
        fuse = self.compiled = bool(compiled)  # the compiled engine's device dynamics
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
        self.pv_peak = self.load_kw_nom[inv_load]  # peak PV = 100 % of the load's nominal kW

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
        self._fused = fused.kernels(torch.float64, device) if fuse else None
        self._ratio_coef = torch.tensor([SUN_KW, P_MAX_FLOOR], dtype=torch.float64)
        self.bank = InverterBank(n, n_inv, w_meas=config.w_meas, w_out=config.w_out, device=device, fuse=fuse)
        vo_args = dict(h=config.vo_h, c=config.vo_c, l=config.vo_l, gain=config.vo_gain, device=device,
                       fuse=fuse)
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
            osc_offsets=config.osc_offsets, imb_shift=config.imb_shift, rearm=config.rearm, fuse=fuse,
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
            rc, n, base_v=feeder.regulator_base_v, device=device, fuse=fuse)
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
            all_ok = bool(ok.all())
            v_nodes = v_nodes.to(self.device)
            parts = torch.view_as_real(v_nodes).transpose(1, 2).reshape(2 * self.n, -1)
            re_im = self.channels(parts).view(self.n, 2, -1)  # real and imaginary parts
            vmag = torch.hypot(re_im[:, 0], re_im[:, 1])
            self._v_sensed = v_nodes.gather(1, self.sense_node.view(-1, 1)).abs().squeeze(1) if sensed else None
        else:  # the torch backend's power rows in one call; the same views and gathered entries
            # as above, with torch's own hypot and abs (their bits)
            power, p_avail = self._fused.power(
                self.start, None if self.cfg.freeze_profile else t, self.cfg.warmup_s, self.profile_length,
                self.load_base, self.load_shape, self.load_q_ratio, self.pv_base, self.pv_shape, self.bank.p, self.bank.q)
            v_nodes, ok, all_ok = self.backend.solve_power(power, rows)
            vmag = torch.hypot(*self._fused.channels(v_nodes, self.channels).unbind(1))
            self._v_sensed = self._fused.pick(v_nodes, self.sense_node).abs() if sensed else None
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
        vo_max = torch.zeros(self.n, dtype=torch.float64, device=self.device)
        vi_max, vo_sum, ratio_sum = torch.zeros_like(vo_max), torch.zeros_like(vo_max), torch.zeros_like(vo_max)
        converged = torch.ones(self.n, dtype=torch.bool, device=self.device)
        done_s = torch.zeros_like(remaining)
        local_sum = None if self.local_vo is None else vo_max.new_zeros(self.n, len(self.local_nodes))
        kept: list[TensorDict] = []
        for _ in range(int(remaining.max())):
            if self._fused is None:
                active = (done_s < remaining) & ~self.failed
                all_on = bool(active.all())
                if not all_on and not bool(active.any()):
                    break
            else:  # the mask and its count in one call
                active, on = self._fused.tick(done_s, remaining, self.failed)
                all_on = on == self.n
                if on == 0:
                    break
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
                local_sum = _where(every, local_sum + vo_local, local_sum)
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
                vo_max = _where(every, torch.maximum(vo_max, vo_worst), vo_max)
                vi_max = _where(every, torch.maximum(vi_max, vi_worst), vi_max)
                vo_sum = _where(every, vo_sum + vo.mean(dim=-1), vo_sum)
                ratio_sum = _where(every, ratio_sum + self._p_ratio(p_avail), ratio_sum)
            else:  # in place: the four are this loop's own tensors, read only after it
                self._fused.accumulate(vo, vo_worst, vi_worst, p_avail, self.bank.share, self.bank.u_p,
                                       self._ratio_coef, vo_max, vi_max, vo_sum, ratio_sum, every)
            if keep_seconds:
                kept.append(self.second(solved, active).clone())  # state may change in place later
            if self._fused is None:
                step = active.long()
                self.t += step
                done_s += step
            else:
                self._fused.advance(active, self.t, done_s)
        per_s = done_s.clamp_min(1).to(torch.float64)
        stats = self._stats(vo_max, vi_max, converged, done_s, vo_sum / per_s, ratio_sum / per_s,
                            None if local_sum is None else local_sum / per_s.view(-1, 1))
        if keep_seconds:
            if len(kept) < seconds:  # the episode's last step, or rows already done
                none = torch.zeros(self.n, dtype=torch.bool, device=self.device)
                kept += [torch.zeros_like(self.second(none, none))] * (seconds - len(kept))
            stats.per_second = torch.stack(kept, dim=1)
        return stats

    def _p_ratio(self, p_avail: torch.Tensor) -> torch.Tensor:
        """Mean over sunny defending inverters of |p_set| / p_max (1 when none has sun)."""
        p_max = p_avail * self.bank.share[:, DEFEND]
        sun = p_max > SUN_KW
        ratio = (self.bank.u_p[:, DEFEND].abs() / p_max.clamp_min(P_MAX_FLOOR)) * sun
        n_sun = sun.sum(-1)
        return torch.where(n_sun > 0, ratio.sum(-1) / n_sun.clamp_min(1), 1.0)

    # ---------------------------------------------------------------------------------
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

    def _stats(self, vo_max, vi_max, converged, seconds, vo_mean=None, p_ratio=None, local_vo=None) -> StepStats:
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
