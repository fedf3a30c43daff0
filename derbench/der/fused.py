"""The simulator's per-second work outside the power flow as C loops (the compiled engine).

Why: after the power flow, one simulated second of :class:`derbench.envs.simulator.
FeederSimulator` is ~100 small eager ops on ``[n, N]`` tensors (IEEE 37: 16 rows x 30
inverters): the per-device VO observer (window shift, step test, the ``[15] x [15, 15]``
template product, high-pass / square / low-pass), the inverters' filters and curves, VI, the
worst values and the step's accumulators. Each op costs 2-8 us of dispatch and a temporary
and does almost no arithmetic, so together they are a third of an Adam-ARS epoch on the fused
power flow; ``torch.compile`` was slower than eager here. So they are written once in C
(``derbench/native/src/fused_second.c``, built when the package is installed:
:mod:`derbench.native`) and called through ``ctypes``:

* :meth:`FusedSecond.device_observer`: :meth:`DeviceOscillationObserver.step
  <derbench.der.observers.DeviceOscillationObserver.step>` with its step mask;
* :meth:`FusedSecond.observer`: :meth:`OscillationObserver.step
  <derbench.der.observers.OscillationObserver.step>`;
* :meth:`FusedSecond.bank`: :meth:`InverterBank.step <derbench.der.inverter.InverterBank.step>`
  (measurement filter, Volt-VAR / Volt-Watt curves, output filters);
* :meth:`FusedSecond.stats`: VI of every three-phase bus, the worst VI and its bus, the worst VO;
* :meth:`FusedSecond.accumulate`: the run loop's step maxima and sums (mean VO, ``_p_ratio``);
* :meth:`FusedSecond.channels` and :meth:`FusedSecond.rows`: the channel products of the node
  voltages and the inverter averages (:class:`~derbench.rowwise.SparseRows`);
* :meth:`FusedSecond.inputs`: the second's loads and available PV (``FeederSimulator._inputs``),
  and :meth:`FusedSecond.power`: the same as the torch backend's power rows, with the
  inverters' totals;
* :meth:`FusedSecond.magnitudes`: the channel magnitudes of the node voltages with C's
  ``hypot``, and :meth:`FusedSecond.pick_abs`: the regulator's sensed voltage of each row;
* :meth:`FusedSecond.pick`: the regulator's sensed node of each row (a complex gather);
* :meth:`FusedSecond.tick` and :meth:`FusedSecond.advance`: the run loop's active mask and clock.

Each takes an optional active-row mask (a masked row keeps its state) and computes every row
on its own, in one fixed order, so a row's result does not depend on the batch it is in. The
loops evaluate the eager ops' expressions in C's own order and rounding (plain sums in index
order, C's ``sqrt``): they agree with the torch engine to a tolerance, not bit for bit
(tests/der/test_fused_second.py), and with OpenDSS within the engines' contract
(tests/envs/test_engines.py).

Outputs are fresh tensors (the eager code rebinds its state each second and others keep
references), or, where the eager code aliases its input (an observer's or the bank's last
voltage), that input; the run loop's accumulators and clock, its own tensors, are updated in
place. CPU only, float64, contiguous tensors. The wrappers check every input's dtype, shape and
layout (the loops trust them); a tensor that persists across calls (coefficients, tables), or
that is the state a call returned, they check only once (``FusedSecond._fixed``,
``_returned``): ~1 us per check, ~40 tensors per second.
"""

from __future__ import annotations

import ctypes
import operator

import torch

from derbench import native

__all__ = ["FusedSecond", "available", "kernels"]



def _declare(lib: ctypes.CDLL) -> None:
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    for name, args in (
        ("device_vo", [i64, i64] + [p] * 15),
        ("channel_vo", [i64, i64] + [p] * 12),
        ("bank", [i64, i64] + [p] * 21),
        ("stats", [i64, i64, p, i64, p, i64, p, p, p, p, p]),
        ("accumulate", [i64, i64, i64] + [p] * 13),
        ("sparse_rows", [i64, p, i64, i64, i64, i64, p, p, p, i64]),
        ("inputs", [i64, i64, i64, i64, p, p, i64] + [p] * 8),
        ("power", [i64, i64, i64, i64, p, p, i64] + [p] * 9),
        ("advance", [i64, p, p, p]),
    ):
        fn = getattr(lib, name)
        fn.argtypes, fn.restype = args, None
    lib.tick.argtypes, lib.tick.restype = [i64, p, p, p, p], i64
    lib.pick.argtypes, lib.pick.restype = [i64, i64, p, p, p], i64
    lib.pick_abs.argtypes, lib.pick_abs.restype = [i64, i64, p, p, p], i64
    lib.magnitudes.argtypes, lib.magnitudes.restype = [i64, i64, p, i64, i64, p, p, p], None


_LIBRARY = native.Library("fused_second", "the compiled engine's simulator second", _declare)
available = _LIBRARY.available
_F64 = torch.float64


def _ptr(what: str, t: torch.Tensor, shape: tuple, dtype: torch.dtype = _F64) -> int:
    """The data pointer of ``t`` after checking it is a contiguous CPU ``dtype`` tensor of ``shape``."""
    if t.dtype != dtype or not t.is_cpu or t.shape != shape or not t.is_contiguous():
        raise ValueError(
            f"fused second: {what} must be a contiguous {dtype} CPU tensor of shape {shape}, "
            f"got {t.dtype} {tuple(t.shape)} on {t.device}{'' if t.is_contiguous() else ' (not contiguous)'}"
        )
    return t.data_ptr()


def _mask(active: torch.Tensor | None, n: int) -> int | None:
    return None if active is None else _ptr("active", active, (n,), torch.bool)


def _coef(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=_F64)


class FusedSecond:
    """The compiled loops of one simulated second (see the module docstring); stateless, the
    callers hold the state tensors and rebind them to the returned ones."""

    def __init__(self):
        lib = _LIBRARY.get()
        self._device_vo, self._channel_vo, self._bank = lib.device_vo, lib.channel_vo, lib.bank
        self._stats, self._accumulate, self._sparse_rows = lib.stats, lib.accumulate, lib.sparse_rows
        self._inputs, self._power, self._tick, self._advance = lib.inputs, lib.power, lib.tick, lib.advance
        self._pick, self._pick_abs, self._magnitudes = lib.pick, lib.pick_abs, lib.magnitudes
        self._seen: dict[str, tuple] = {}  # _fixed: site -> (sizes, tensors, data pointers) last checked
        self._last: dict[str, tuple] = {}  # _returned: site -> (state tensors returned, their pointers)

    def _fixed(self, site: str, key: tuple, tensors: tuple, specs) -> tuple:
        """The data pointers of the tensors that persist across a wrapper's calls
        (coefficients, kernels, tables, state updated in place), checked as :func:`_ptr` only
        when ``site`` gets other tensors or sizes ``key`` than last time (``specs()``: each
        one's ``(what, shape[, dtype])``). Why: ~1 us per check and tensor, ~20 per second.
        Not seen: an in-place swap of a tensor's storage or shape (``set_``, ``resize_``)."""
        hit = self._seen.get(site)
        if hit is not None and hit[0] == key and all(map(operator.is_, hit[1], tensors)):
            return hit[2]
        ptrs = tuple(_ptr(spec[0], t, *spec[1:]) for t, spec in zip(tensors, specs(), strict=True))
        self._seen[site] = (key, tensors, ptrs)  # (strong references: `is` cannot match a reused id)
        return ptrs

    def _returned(self, site: str, state: tuple) -> tuple | None:
        """The data pointers of ``state`` when it is exactly what ``site`` returned last (the
        common case: the caller rebinds its state to the outputs; checked then), else None."""
        last = self._last.get(site)
        if last is not None and all(map(operator.is_, last[0], state)):
            return last[1]
        return None

    @staticmethod
    def observer_coefficients(hp_a: float, hp_b: float, c: float, lp_a: float, lp_b: float, gain: float,
                              step_range: float = 0.0, step_corr: float = 0.0) -> torch.Tensor:
        """The constants of an observer's chain (and step test) as the kernels take them."""
        return _coef(hp_a, hp_b, c, lp_a, lp_b, gain, step_range, step_corr)

    def device_observer(self, window, rejected, psi, s, lp, v, kernel, coef, active=None):
        """One second of :class:`~derbench.der.observers.DeviceOscillationObserver`: returns
        ``(window, rejected, psi, s, lp, vo)``, new tensors."""
        n, u = psi.shape
        ps = (n, u)
        # psi, s, lp, vo: contiguous views of one allocation (~3 us less than four)
        outs = (torch.empty_like(window), torch.empty_like(rejected), *psi.new_empty((4, n, u)).unbind(0))
        k_ptr, c_ptr = self._fixed("device_observer", (), (kernel, coef), lambda: (("kernel", (15, 15)), ("coef", (8,))))
        state = (window, rejected, psi, s, lp)
        ptrs = self._returned("device_observer", state)
        if ptrs is None:
            ptrs = (_ptr("window", window, (n, u, 15)), _ptr("rejected", rejected, ps, torch.bool),
                    _ptr("psi", psi, ps), _ptr("s", s, ps), _ptr("lp", lp, ps))
        out_ptrs = tuple(t.data_ptr() for t in outs)
        self._device_vo(n, u, *ptrs, _ptr("v", v, ps), k_ptr, _mask(active, n), c_ptr, *out_ptrs)
        self._last["device_observer"] = (outs[:5], out_ptrs[:5])
        return outs

    def observer(self, x, psi, s, lp, v, coef, active=None):
        """One second of :class:`~derbench.der.observers.OscillationObserver`: returns
        ``(x, psi, s, lp, vo)``; ``x`` is ``v`` itself when every row is active (as eager)."""
        n, u = psi.shape
        ps = (n, u)
        x_o = v if active is None else torch.empty_like(x)
        outs = (torch.empty_like(psi), torch.empty_like(psi), torch.empty_like(psi), torch.empty_like(psi))
        self._channel_vo(
            n, u, _ptr("x", x, ps), _ptr("psi", psi, ps), _ptr("s", s, ps), _ptr("lp", lp, ps),
            _ptr("v", v, ps), _mask(active, n), *self._fixed("observer", (), (coef,), lambda: (("coef", (8,)),)),
            None if active is None else x_o.data_ptr(), *(t.data_ptr() for t in outs),
        )
        return (x_o, *outs)

    def bank(self, v, p_avail, s_rated, share, eta, out_a, out_b, coef, v_in, v_hat, u_p, u_q, p, q,
             active=None):
        """One second of :class:`~derbench.der.inverter.InverterBank`: returns ``(v_in, v_hat,
        u_p, u_q, p, q)``; ``v_in`` is ``v`` itself when every row is active (as eager)."""
        n, u = v_hat.shape
        s1, s2 = (n, u), (n, 2, u)
        v_in_o = v if active is None else torch.empty_like(v_in)
        # u_p, u_q, p, q: contiguous views of one allocation (~4 us less than four)
        outs = (torch.empty_like(v_hat), *u_p.new_empty((4, n, 2, u)).unbind(0))
        ptrs = self._returned("bank", (v_in, v_hat, u_p, u_q, p, q))
        if ptrs is None:
            ptrs = (_ptr("v_in", v_in, s1), _ptr("v_hat", v_hat, s1), _ptr("u_p", u_p, s2), _ptr("u_q", u_q, s2),
                    _ptr("p", p, s2), _ptr("q", q, s2))
        v_ptr = _ptr("v", v, s1)
        out_ptrs = (v_ptr if active is None else v_in_o.data_ptr(), *(t.data_ptr() for t in outs))
        args = (
            n, u, v_ptr, _ptr("p_avail", p_avail, s1),
            *self._fixed("bank", s1, (s_rated, share, eta, out_a, out_b, coef), lambda: (
                ("s_rated", s1), ("share", (n, 2, 1)), ("eta", (n, 2, u, 5)), ("output filter a", s2),
                ("output filter b", s2), ("coef", (3,)))),
            *ptrs, _mask(active, n), None if active is None else out_ptrs[0], *out_ptrs[1:],
        )
        self._bank(*args)
        self._last["bank"] = ((v_in_o, *outs), out_ptrs)
        return (v_in_o, *outs)

    def stats(self, vmag, n_monitored: int, imb_index, vo):
        """``imbalance(vmag[:, :n_monitored][:, imb_index])``, its ``max(-1)`` (values, first
        index) and ``vo.amax(-1)``: returns ``(vi_bus, vi_worst, worst_bus, vo_worst)``."""
        n, nvo = vo.shape
        nb = imb_index.shape[0]
        if vmag.dim() != 2 or vmag.shape[0] != n or vmag.shape[1] < n_monitored or vmag.stride(1) != 1:
            raise ValueError(f"fused second: vmag must be [{n}, >= {n_monitored}] with unit column stride")
        if vmag.dtype != _F64 or not vmag.is_cpu:
            raise ValueError(f"fused second: vmag must be a float64 CPU tensor, got {vmag.dtype} on {vmag.device}")
        if nvo < 1:
            raise ValueError("fused second: vo needs at least one observer")
        vi_bus, vi_worst = vo.new_empty(n, nb), vo.new_empty(n)
        worst_bus, vo_worst = torch.empty(n, dtype=torch.long), vo.new_empty(n)
        self._stats(n, nvo, _ptr("vo", vo, (n, nvo)), vmag.stride(0), vmag.data_ptr(), nb,
                    *self._fixed("stats", (nb,), (imb_index,), lambda: (("imb_index", (nb, 3), torch.long),)), vi_bus.data_ptr(), vi_worst.data_ptr(),
                    worst_bus.data_ptr(), vo_worst.data_ptr())
        return vi_bus, vi_worst, worst_bus, vo_worst

    def channels(self, v_nodes: torch.Tensor, m) -> torch.Tensor:
        """``m`` (a :class:`~derbench.rowwise.SparseRows` of a real matrix) applied to the real
        and the imaginary parts of the complex node voltages ``[n, N]``: ``[n, 2, k]``, as the
        simulator's ``m(view_as_real(v).transpose(1, 2).reshape(2 n, N)).view(n, 2, k)``."""
        n, nn = v_nodes.shape
        if v_nodes.dtype != torch.complex128 or not v_nodes.is_cpu or not v_nodes.is_contiguous():
            raise ValueError(f"fused second: node voltages must be contiguous complex128 on the CPU, "
                             f"got {v_nodes.dtype} on {v_nodes.device}")
        out = torch.empty(n, 2, m.k, dtype=_F64)
        base = torch.view_as_real(v_nodes)
        for part in (0, 1):  # (the imaginary parts start one double later)
            self._call_rows(base.data_ptr() + 8 * part, n, 2 * nn, 2, nn, m, out.data_ptr() + 8 * part * m.k, 2 * m.k)
        return out

    def magnitudes(self, v_nodes: torch.Tensor, m) -> torch.Tensor:
        """``hypot`` of :meth:`channels`' two parts, ``[n, k]``, with C's ``hypot`` (torch's
        rounds an element by where its vectorised loop puts it; the run loop computes these)."""
        n, nn = v_nodes.shape
        if v_nodes.dtype != torch.complex128 or not v_nodes.is_cpu or not v_nodes.is_contiguous():
            raise ValueError(f"fused second: node voltages must be contiguous complex128 on the CPU, "
                             f"got {v_nodes.dtype} on {v_nodes.device}")
        out = torch.empty(n, m.k, dtype=_F64)
        hit = self.rows_tables(m, nn)
        self._magnitudes(n, nn, v_nodes.data_ptr(), m.k, m.index.shape[1], hit[3], hit[4], out.data_ptr())
        return out

    def pick_abs(self, v: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """``|v.gather(1, index.view(-1, 1))|`` with C's ``hypot``, a new ``[n]`` float64 tensor."""
        n, m = v.shape
        if v.dtype != torch.complex128 or not v.is_cpu or not v.is_contiguous():
            raise ValueError(f"fused second: v must be contiguous complex128 on the CPU, got {v.dtype} on {v.device}")
        out = torch.empty(n, dtype=_F64)
        if self._pick_abs(n, m, v.data_ptr(), _ptr("index", index, (n,), torch.long), out.data_ptr()) < 0:
            raise IndexError(f"fused second: an index outside [0, {m})")
        return out

    def pick(self, v: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """``v.gather(1, index.view(-1, 1)).squeeze(1)``: each row's entry ``index[r]`` of the
        complex128 ``v`` (``[n, m]``), a new ``[n]`` tensor."""
        n, m = v.shape
        if v.dtype != torch.complex128 or not v.is_cpu or not v.is_contiguous():
            raise ValueError(f"fused second: v must be contiguous complex128 on the CPU, got {v.dtype} on {v.device}")
        out = torch.empty(n, dtype=torch.complex128)
        if self._pick(n, m, v.data_ptr(), _ptr("index", index, (n,), torch.long), out.data_ptr()) < 0:
            raise IndexError(f"fused second: an index outside [0, {m})")
        return out

    def rows(self, x: torch.Tensor, m) -> torch.Tensor:
        """``m(x)`` for a :class:`~derbench.rowwise.SparseRows` ``m`` and ``x`` ``[n, >= m.n]``
        (float64, unit column stride), as :meth:`SparseRows.__call__`."""
        n = x.shape[0]
        if x.dtype != _F64 or not x.is_cpu or x.dim() != 2 or x.shape[1] < m.n or x.stride(1) != 1:
            raise ValueError(f"fused second: x must be float64 [n, >= {m.n}] with unit column stride")
        out = torch.empty(n, m.k, dtype=_F64)
        self._call_rows(x.data_ptr(), n, x.stride(0), 1, x.shape[1], m, out.data_ptr(), m.k)
        return out

    @staticmethod
    def rows_tables(m, cols: int) -> tuple:
        """``(index, weight, cols, index pointer, weight pointer)`` of a SparseRows ``m`` applied to
        ``cols`` columns, checked once per matrix and ``cols``."""
        index, weight = m.index, m.weight
        width = index.shape[1]
        hit = m.fused_check  # (kept on the matrix: a cache here would keep dead simulators' tables)
        if hit is None or hit[0] is not index or hit[1] is not weight or hit[2] != cols:
            if width > 64 or index.dtype != torch.long or int(index.max()) >= cols:
                raise ValueError(f"fused second: a SparseRows of width {width} (at most 64) indexing {cols} columns")
            hit = (index, weight, cols, _ptr("index", index, (m.k, width), torch.long),
                   _ptr("weight", weight, (m.k, width)))
            m.fused_check = hit
        return hit

    def _call_rows(self, x_ptr, n, rs, es, cols, m, out_ptr, ors) -> None:
        hit = self.rows_tables(m, cols)
        self._sparse_rows(n, x_ptr, rs, es, m.k, m.index.shape[1], hit[3], hit[4], out_ptr, ors)

    def accumulate(self, vo, vo_worst, vi_worst, p_avail, share, u_p, coef, vo_max, vi_max, vo_sum, ratio_sum,
                   active=None) -> None:
        """The run loop's accumulators **in place** (they are the loop's own tensors): ``vo_max``
        and ``vi_max`` (maxima), ``vo_sum`` (+ ``vo.mean(-1)``), ``ratio_sum`` (+ the
        simulator's ``_p_ratio``; ``coef`` its sun threshold and clamp)."""
        n, nvo = vo.shape
        u = p_avail.shape[-1]
        r = (n,)
        tmp = vo.new_empty(u)
        share_ptr, coef_ptr, *acc = self._fixed(
            "accumulate", (n,), (share, coef, vo_max, vi_max, vo_sum, ratio_sum), lambda: (
                ("share", (n, 2, 1)), ("coef", (2,)), ("vo_max", r), ("vi_max", r), ("vo_sum", r), ("ratio_sum", r)))
        self._accumulate(
            n, nvo, u, _ptr("vo", vo, (n, nvo)), _ptr("vo_worst", vo_worst, r), _ptr("vi_worst", vi_worst, r),
            _ptr("p_avail", p_avail, (n, u)), share_ptr, _ptr("u_p", u_p, (n, 2, u)), _mask(active, n), coef_ptr, *acc, tmp.data_ptr(),
        )

    def inputs(self, start, t, warm: int, length: int, load_base, load_shape, q_ratio, pv_base, pv_shape):
        """:meth:`FeederSimulator._inputs <derbench.envs.simulator.FeederSimulator._inputs>`: with
        ``idx = clamp(start + warm + t, 0, length - 1)`` (``t`` None: ``clamp(start, ...)``, the
        frozen profile), returns ``load_kw = load_base * load_shape[idx]``, ``load_kw * q_ratio``
        and ``pv_base * pv_shape[idx]``, new tensors."""
        # (empty_like: the cheapest allocation; a non-contiguous base fails its check)
        kw, kvar, pav = torch.empty_like(load_base), torch.empty_like(load_base), torch.empty_like(pv_base)
        self._inputs(*self._profile_args("inputs", start, t, warm, length, load_base, load_shape, q_ratio, pv_base,
                                         pv_shape), kw.data_ptr(), kvar.data_ptr(), pav.data_ptr())
        return kw, kvar, pav

    def _profile_args(self, site, start, t, warm, length, load_base, load_shape, q_ratio, pv_base, pv_shape):
        """The leading arguments of the C ``inputs`` and ``power``: sizes, then the checked
        pointers (the profiles and bases checked once per site, ``t`` each call)."""
        n, nl, nu = start.shape[0], q_ratio.shape[0], pv_shape.shape[-1]
        r = (n,)
        fixed = self._fixed(site, (n, nl, nu, length), (start, load_base, load_shape, q_ratio, pv_base, pv_shape),
                            lambda: (("start", r, torch.long), ("load_base", (n, nl)), ("load_shape", (length, nl)),
                                     ("q_ratio", (nl,)), ("pv_base", (n, nu)), ("pv_shape", (length, nu))))
        return (n, nl, nu, length, fixed[0], None if t is None else _ptr("t", t, r, torch.long), warm, *fixed[1:])

    def power(self, start, t, warm: int, length: int, load_base, load_shape, q_ratio, pv_base, pv_shape, p, q):
        """:meth:`inputs` as :meth:`TorchBackend.solve_power
        <derbench.grid.torch_backend.TorchBackend.solve_power>` takes them, with the inverters'
        ``p.sum(1)`` and ``q.sum(1)`` (their parts, ``[n, 2, N]``): returns ``(power, p_avail)``,
        ``power = cat([load_kw, p.sum(1), load_kvar, q.sum(1)], -1)``, new tensors."""
        n, nl, nu = start.shape[0], q_ratio.shape[0], pv_shape.shape[-1]
        pw, pav = load_base.new_empty(n, 2 * (nl + nu)), torch.empty_like(pv_base)
        parts, p, q = (n, 2, nu), p.contiguous(), q.contiguous()  # (bound: alive through the call)
        self._power(*self._profile_args("power", start, t, warm, length, load_base, load_shape, q_ratio, pv_base,
                                        pv_shape), _ptr("p", p, parts), _ptr("q", q, parts), pw.data_ptr(), pav.data_ptr())
        return pw, pav

    def tick(self, done_s, remaining, failed) -> tuple[torch.Tensor, int]:
        """The run loop's ``active = (done_s < remaining) & ~failed`` (a new tensor) and its count."""
        r = (done_s.shape[0],)
        active = torch.empty_like(failed)  # (checked below)
        on = self._tick(r[0], _ptr("done_s", done_s, r, torch.long), _ptr("remaining", remaining, r, torch.long),
                        _ptr("failed", failed, r, torch.bool), active.data_ptr())
        return active, on

    def advance(self, active, t, done_s) -> None:
        """The run loop's ``t += active`` and ``done_s += active``, in place."""
        r = (active.shape[0],)
        self._advance(r[0], _ptr("active", active, r, torch.bool), _ptr("t", t, r, torch.long),
                      _ptr("done_s", done_s, r, torch.long))


_KERNELS: FusedSecond | None = None


def kernels(dtype: torch.dtype = _F64, device: torch.device | str = "cpu") -> FusedSecond:
    """The process's :class:`FusedSecond` (its library built at the first call), for state
    tensors of ``dtype`` on ``device``: float64 on the CPU only."""
    if dtype != _F64 or torch.device(device).type != "cpu":
        raise ValueError(f"fused second: float64 CPU tensors only, got {dtype} on {device}")
    global _KERNELS
    if _KERNELS is None:
        _KERNELS = FusedSecond()
    return _KERNELS
