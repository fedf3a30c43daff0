"""The compiled engine's run loop: stretches of :meth:`FeederSimulator.run
<derbench.envs.simulator.FeederSimulator.run>`'s seconds in one C call.

Why: on the per-call path one simulated second is ~15 C calls through ``ctypes`` and ~300
torch calls of wrapper checks and glue (``benchmarks/python_work.py``). ``run_seconds``
(``derbench/native/src/run_loop.c``) loops over the seconds in C, calling the per-call path's
kernels (compiled into its library from their sources) in the per-call order, so its results
are the per-call path's bit for bit (tests/envs/test_run_loop.py). Python's work is one call per
stretch (one decision) plus one per event second.

A tap move to a setting the backend has met before is made in C as the per-call path makes it
(:meth:`TorchBackend.set_taps <derbench.grid.torch_backend.TorchBackend.set_taps>` from the
settings' tables of :meth:`RunLoop._slot_tables`, the moved rows solved again at the same
second, sampled once more). It returns at a second Python must handle, rolled back: a tap move
to a new setting (Python builds its network), a row whose power flow fails, an attack launch or
stop, or a second where not every row is active (from there the run stays on the per-call
path); :meth:`FeederSimulator._second` runs it and the loop is called again. The state lives in the same tensors as on the per-call path (rebound to
the stretch's outputs, fresh tensors), so the two paths alternate within an episode.

Scope: the compiled engine with tap control on the whole dense solve (IEEE 37), float64,
central observers, no re-arming attacks; :meth:`RunLoop.get` returns None elsewhere.

The typed boundary: every tensor of the argument block is checked (dtype, shape,
contiguity, CPU) when it enters the block; a call compares the tensors it would pass with
those of the last call by identity and checks only the new ones (the state it returned last
time it trusts).
"""

from __future__ import annotations

import ctypes

import torch

from derbench import native
from derbench.der.inverter import DEFEND  # noqa: F401 (the C loop switches part 0: DEFEND)
from derbench.grid.regulator import TAP_STEPS

__all__ = ["RunAccumulators", "RunLoop", "END", "NONE_ACTIVE", "MASK"]

END, NONE_ACTIVE, MASK, FAIL, TAP, ATTACK, INDEX = range(7)  # run_loop.c's events
_F64, _I64, _B, _C128 = torch.float64, torch.int64, torch.bool, torch.complex128
V_RANGE_A = (0.95, 1.05)  # derbench.envs.readout.V_RANGE_A (a test holds them equal)

# the set fields (run_loop.c's S_*), and the pointer block before the sets (its P_*)
_SET = ("win", "rej", "x", "psi", "s", "lp", "v_in", "v_hat", "u_p", "u_q", "p", "q", "u", "v",
        "vmag", "v_inv", "vo", "vi_bus", "vo_worst", "vi_worst", "worst_bus", "pav")
_STATE = _SET[:13]  # what a second reads (the rest it only writes)
_POINTERS = (
    "start", "t", "load_base", "load_shape", "q_ratio", "pv_base", "pv_shape", "s_rated", "share", "eta", "fa",
    "fb", "bank_coef", "kernel", "obs_coef", "tables", "lo", "hi", "u0", "v0", "sel", "zbt", "xt", "owner2",
    "scale2", "mtab", "t_low", "t_min", "t_max", "real", "ints", "ch_index", "ch_weight", "av_index", "av_weight",
    "sense", "tap", "pending", "armed", "due", "kind", "launched", "a_start", "a_end", "v_hist", "imb",
    "switch_at", "eta_pending", "vo_max", "vi_max", "vo_sum", "ratio_sum", "cost", "remaining", "done_s",
    "failed", "ratio_coef", "pw", "conv", "j", "backup", "tapsave", "vsensed", "tmp", "moved", "ones", "slot_of",
    "slot_u0", "slot_v0", "gather")


def _declare(lib: ctypes.CDLL) -> None:
    p = ctypes.c_void_p
    lib.run_seconds.argtypes, lib.run_seconds.restype = [p, p, p, p], None


_LIBRARY = native.Library("run_loop", "the compiled engine's run loop", _declare)


class RunAccumulators:
    """One :meth:`FeederSimulator.run` call's own tensors: the rows' seconds to go and done,
    convergence, the step's maxima and sums, the seconds kept."""

    __slots__ = ("remaining", "done_s", "converged", "vo_max", "vi_max", "vo_sum", "ratio_sum", "local_sum",
                 "cost", "kept")

    def __init__(self, sim, remaining: torch.Tensor):
        z = torch.zeros(sim.n, dtype=_F64, device=sim.device)
        self.remaining, self.done_s = remaining, torch.zeros_like(remaining)
        self.converged = torch.ones(sim.n, dtype=_B, device=sim.device)
        self.vo_max, self.vi_max, self.vo_sum, self.ratio_sum = z, torch.zeros_like(z), torch.zeros_like(z), \
            torch.zeros_like(z)
        self.local_sum = None if sim.local_vo is None else z.new_zeros(sim.n, len(sim.local_nodes))
        self.cost = torch.zeros_like(z)  # node-seconds outside ANSI C84.1 range A
        self.kept: list = []


def _check(what: str, t: torch.Tensor, shape: tuple, dtype: torch.dtype) -> int:
    if t.dtype != dtype or not t.is_cpu or tuple(t.shape) != tuple(shape) or not t.is_contiguous():
        raise ValueError(f"run loop: {what} must be a contiguous {dtype} CPU tensor of shape {tuple(shape)}, got "
                         f"{t.dtype} {tuple(t.shape)} on {t.device}{'' if t.is_contiguous() else ' (not contiguous)'}")
    return t.data_ptr()


class RunLoop:
    """The run loop of one simulator (:meth:`get`); :meth:`run` is one stretch."""

    @staticmethod
    def get(sim) -> RunLoop | None:
        """The simulator's run loop (made at the first call), or None where it does not apply."""
        loop = sim.__dict__.get("_run_loop", False)
        if loop is False:
            loop = sim._run_loop = RunLoop(sim) if RunLoop.applies(sim) else None
        return loop

    @staticmethod
    def applies(sim) -> bool:
        b, ctl = sim.backend, sim.tap_control
        return (sim._fused is not None and ctl is not None and getattr(b, "_fused_solve", None) is not None
                and getattr(b, "_row_taps", None) is None and b.dtype == _F64 and sim.local_vo is None
                and sim.attack._lib is not None and ctl._lib is not None and ctl.spec.max_tap_change != 0
                and _LIBRARY.available())

    def __init__(self, sim):
        self.sim, self.lib = sim, _LIBRARY.get()
        b, fs, ctl, n, u = sim.backend, sim.backend._fused_solve, sim.tap_control, sim.n, sim.n_inv
        self.device = sim.per_device_vo
        self.nvo = u if self.device else sim.n_monitored
        nb, ns, nc = b.n_branches, fs.slots, b._row_net["v0_64"].shape[1]
        self.nb, self.ns, self.nc = nb, ns, nc
        k, nmon = sim.channels.k, sim.n_monitored
        spec, cfg = ctl.spec, sim.cfg
        sizes = [n, u, int(self.device), self.nvo, sim.load_q_ratio.shape[0], sim.profile_length, cfg.warmup_s,
                 int(bool(cfg.freeze_profile)), k, sim.channels.index.shape[1], nmon,
                 sim.inverter_average.index.shape[1], sim.imb_index.shape[0], nb, ns, 0, nc, 2 * fs.n_power,
                 b.max_iterations, sim.attack.window_s, int(round(spec.delay_s)), TAP_STEPS,
                 int(round(spec.tap_delay_s)), 0, 0]
        self.sizes = (ctypes.c_int64 * len(sizes))(*sizes)
        d = [b.tolerance ** 2, spec.vreg, spec.band / 2.0, spec.ptratio, ctl.base_v, *V_RANGE_A]
        self.doubles = (ctypes.c_double * len(d))(*d)
        self.out = (ctypes.c_int64 * 4)()
        self.ptrs = (ctypes.c_void_p * (len(_POINTERS) + 3 * len(_SET)))()
        self._seen: list = [None] * len(self.ptrs)  # the tensor in each slot, checked
        shapes = self._set_shapes()
        self._set_specs = shapes
        # the scratch: the second buffer set and the loop's own arrays (made once)
        self.scratch = {f: torch.empty(s, dtype=dt) for f, (s, dt) in shapes.items()}
        self.own = {"pw": torch.empty(n, 2 * fs.n_power, dtype=_F64), "conv": torch.empty(n, dtype=_B),
                    "j": torch.empty(n, nb, dtype=_C128), "backup": torch.empty(n * ns * 6 * nb + 2 * n * nb, dtype=_F64),
                    "tapsave": torch.empty(4 * n, dtype=_I64), "vsensed": torch.empty(n, dtype=_F64),
                    "tmp": torch.empty(u, dtype=_F64), "moved": torch.empty(n, dtype=_B), "ones": torch.empty(n, dtype=_B),
                    "gather": torch.empty(n * (4 + 2 * fs.n_power + 6 * ns * nb + 12 * nb + 6 * nc), dtype=_F64)}
        self._slots = (None, None, None, None)  # (the backend's settings, slot_of, slot_u0, slot_v0) last made
        self._trusted: dict = {}  # set field -> the output tensor the last stretch returned

    def _set_shapes(self) -> dict:
        sim, n, u = self.sim, self.sim.n, self.sim.n_inv
        dev = self.device
        return {"win": ((n, u, 15) if dev else (0,), _F64), "rej": ((n, u) if dev else (0,), _B),
                "x": ((0,) if dev else (n, sim.n_monitored), _F64), "psi": ((n, self.nvo), _F64),
                "s": ((n, self.nvo), _F64), "lp": ((n, self.nvo), _F64), "v_in": ((n, u), _F64),
                "v_hat": ((n, u), _F64), "u_p": ((n, 2, u), _F64), "u_q": ((n, 2, u), _F64), "p": ((n, 2, u), _F64),
                "q": ((n, 2, u), _F64), "u": ((n, self.nb), _C128), "v": ((n, self.nc), _C128),
                "vmag": ((n, sim.channels.k), _F64), "v_inv": ((n, u), _F64), "vo": ((n, self.nvo), _F64),
                "vi_bus": ((n, sim.imb_index.shape[0]), _F64), "vo_worst": ((n,), _F64), "vi_worst": ((n,), _F64),
                "worst_bus": ((n,), _I64), "pav": ((n, u), _F64)}

    def _tensors(self, a: RunAccumulators) -> list:
        """The block's tensors (and None for a null pointer), in the C order: the fixed and the
        shared state, then the Python state set (the rest of the sets come from :meth:`run`)."""
        sim, b, bank, ctl, at = self.sim, self.sim.backend, self.sim.bank, self.sim.tap_control, self.sim.attack
        fs, obs, f = b._fused_solve, sim.vo_obs, bank.out_filter
        o = self.own
        m = fs._models
        return [sim.start, sim.t, sim.load_base, sim.load_shape, sim.load_q_ratio, sim.pv_base, sim.pv_shape,
                sim.s_rated, bank.share, bank.eta, f.a, f.b, bank._coef, obs.kernel if self.device else None, obs._coef,
                b._tables, b._lo, b._hi, b._row_net["u0"], b._row_net["v0_64"], b._sel, b._zbt_table, b._xt_table,
                m[0], m[1], m[2], m[3], m[4], m[5], fs._real, fs._ints, sim.channels.index, sim.channels.weight,
                sim.inverter_average.index, sim.inverter_average.weight, sim.sense_node, ctl.tap, ctl.pending,
                ctl.armed, ctl.due, at.kind, at.launched, at.start, at.end, at.v_hist, sim.imb_index, sim.switch_at,
                sim.eta_pending, a.vo_max, a.vi_max, a.vo_sum, a.ratio_sum, a.cost, a.remaining, a.done_s, sim.failed,
                sim._ratio_coef, o["pw"], o["conv"], o["j"], o["backup"], o["tapsave"], o["vsensed"], o["tmp"],
                o["moved"], o["ones"], *self._slot_tables(), o["gather"],
                obs.window if self.device else None, obs.rejected if self.device else None,
                None if self.device else obs.x, obs.psi, obs.s, obs.lp, bank.v_in, bank.v_hat, bank.u_p, bank.u_q,
                bank.p, bank.q, b._u]

    def _specs(self) -> list:
        """Each pointer slot's ``(shape, dtype)`` (None: checked by its owner)."""
        sim, b, n, u = self.sim, self.sim.backend, self.sim.n, self.sim.n_inv
        nb, ns, nc = self.nb, self.ns, self.nc
        r, ru, ru2 = (n,), (n, u), (n, 2, u)
        lp, nl = sim.profile_length, sim.load_q_ratio.shape[0]
        kc, ka = sim.channels.index.shape, sim.inverter_average.index.shape
        n_set = b._zbt_table.shape[0]
        specs = [(r, _I64), (r, _I64), ((n, nl), _F64), ((lp, nl), _F64), ((nl,), _F64), (ru, _F64), ((lp, u), _F64),
                 (ru, _F64), ((n, 2, 1), _F64), ((n, 2, u, 5), _F64), (ru2, _F64), (ru2, _F64), ((3,), _F64),
                 ((15, 15), _F64), ((8,), _F64), ((n, ns, 3, 2, nb), _F64), ((n, nb), _F64), ((n, nb), _F64),
                 ((n, nb), _C128), ((n, nc), _C128), (r, _I64), ((n_set, nb, 2, nb), _F64), ((n_set, nb, 2, nc), _F64),
                 None, None, None, None, None, None, None, None,  # (the load models' and scratch: FusedSolve's)
                 (kc, _I64), (kc, _F64), (ka, _I64), (ka, _F64), (r, _I64), (r, _I64), (r, _I64), (r, _B), (r, _I64),
                 (r, _I64), (r, _B), (r, _I64), (r, _I64), ((n, sim.attack.window_s, u), _F64),
                 ((sim.imb_index.shape[0], 3), _I64), (ru, _I64), ((n, u, 5), _F64),
                 (r, _F64), (r, _F64), (r, _F64), (r, _F64), (r, _F64), (r, _I64), (r, _I64), (r, _B), ((2,), _F64)]
        specs += [None] * 9  # (the loop's own arrays)
        n_slots = self._slots[2].shape[0]
        specs += [((2 * TAP_STEPS + 1,), _I64), ((n_slots, nb), _C128), ((n_slots, nc), _C128), None]
        return specs + [self._set_specs[f] for f in _STATE]

    def _slot_tables(self) -> tuple:
        """Each tap position's slot in the backend's tables (-1: a setting not met yet, made by
        Python at its first move) and the settings' ``U0`` and ``V0``, remade when a setting joins."""
        b = self.sim.backend
        if self._slots[0] != len(b._slots):
            slot_of = torch.full((2 * TAP_STEPS + 1,), -1, dtype=_I64)
            by_slot = sorted((slot, setting) for setting, slot in b._slots.items())
            for slot, setting in by_slot:
                if len(setting) == 1 and -TAP_STEPS <= setting[0] <= TAP_STEPS:  # (one ganged regulator)
                    slot_of[setting[0] + TAP_STEPS] = slot
            u0 = torch.stack([b._nets[s].u0 for _, s in by_slot]).to(_C128).contiguous()
            v0 = torch.stack([b._nets[s].v0_64 for _, s in by_slot]).to(_C128).contiguous()
            self._slots = (len(b._slots), slot_of, u0, v0)
        return self._slots[1:]

    def _bind(self, tensors: list) -> None:
        """Point the block at ``tensors``, checking those that are not the ones of the last call."""
        specs = None
        for i, t in enumerate(tensors):
            if t is self._seen[i]:
                continue
            if t is None:
                self.ptrs[i] = None
            else:
                j = i - len(_POINTERS)
                if j >= 0 and self._trusted.get(_STATE[j]) is t:  # (the state the last stretch returned)
                    ptr = t.data_ptr()
                else:
                    specs = specs or self._specs()
                    ptr = t.data_ptr() if specs[i] is None else _check(_POINTERS[i] if j < 0 else _STATE[j], t,
                                                                       *specs[i])
                self.ptrs[i] = ptr
            self._seen[i] = t

    def _grow_solve_scratch(self) -> None:
        fs, n, nb, ns, nc = self.sim.backend._fused_solve, self.sim.n, self.nb, self.ns, self.nc
        size = n * (15 * nb + 2 * ns * nb + 2 * nc + 3) + 3 * nb + 2 * max(nb, nc)
        if fs._real.numel() < size:
            fs._real = torch.empty(size, dtype=fs.dtype)
        if fs._ints.numel() < 4 + 6 * n + (nb + 7) // 8:
            fs._ints = torch.empty(4 + 6 * n + (nb + 7) // 8, dtype=torch.int64)

    def run(self, a: RunAccumulators, seconds: int) -> tuple[int, int]:
        """Up to ``seconds`` seconds of ``a``'s run in one C call: returns ``(seconds done, event)``."""
        sim, b = self.sim, self.sim.backend
        self._grow_solve_scratch()
        self._bind(self._tensors(a))
        outs = {f: torch.empty(s, dtype=dt) for f, (s, dt) in self._set_specs.items()}
        base = len(_POINTERS) + len(_SET)
        for j, f in enumerate(_SET):  # (fresh outputs: others may hold the last ones)
            self.ptrs[base + j] = outs[f].data_ptr()
            self.ptrs[base + len(_SET) + j] = self.scratch[f].data_ptr()
        self._seen[len(_POINTERS) + len(_STATE):] = [None] * (len(self.ptrs) - len(_POINTERS) - len(_STATE))
        self.sizes[15] = b._zbt_table.shape[0]
        self.sizes[23], self.sizes[24] = sim._switch_seconds, seconds
        self.lib.run_seconds(self.ptrs, self.sizes, self.doubles, self.out)
        done, event, switch, iterations = self.out
        sim._switch_seconds = switch
        if done:
            self._rebind(outs, iterations)
        return done, event

    def _rebind(self, o: dict, iterations: int) -> None:
        """The simulator's state and its latest second: the stretch's outputs."""
        sim, b, bank, obs = self.sim, self.sim.backend, self.sim.bank, self.sim.vo_obs
        if self.device:
            obs.window, obs.rejected = o["win"], o["rej"]
        else:
            obs.x = o["x"]
        obs.psi, obs.s, obs.lp = o["psi"], o["s"], o["lp"]
        bank.v_in, bank.v_hat, bank.u_p, bank.u_q, bank.p, bank.q = (o[f] for f in _STATE[6:12])
        b._u, b._v, b.iterations = o["u"], o["v"], iterations
        self._trusted = {f: o[f] for f in _STATE}
        sim.snap = dict(v_mon=o["vmag"][:, : sim.n_monitored], v_inv=o["v_inv"], vo=o["vo"], vi_bus=o["vi_bus"],
                        vo_worst=o["vo_worst"], vi_worst=o["vi_worst"], worst_bus=o["worst_bus"], p_avail=o["pav"])
