"""The torch engine's Z-bus fixed-point iteration (:class:`FixedPoint`, a part of
:class:`~derbench.grid.torch_backend.TorchBackend`): the loop, its acceptance and compaction,
the voltage drops and the load tables' refresh. The equations: :mod:`derbench.grid.torch_backend`."""

from __future__ import annotations

import torch

from derbench.grid.damping import Damping


class FixedPoint:
    """The iteration of :class:`~derbench.grid.torch_backend.TorchBackend`, on its state."""

    def _iterate(self, u, w, tables, lo, hi, u0, k_t, zbt=None):
        """Z-bus fixed point from the branch voltages ``u`` (``[b, Nb]``) for slot weights
        ``w``, starting with the coefficient ``tables`` valid for ``|u|`` in ``(lo, hi]``;
        ``u0``: no-load branch voltages (``[Nb]``, or ``[b, Nb]`` with per-row taps), ``k_t``:
        the per-row tap corrections (``[b, m, m]``) or None, ``zbt``: per-row ``-Zb^T``
        (``[b, Nb, Nb]``, tap control) or None for the shared network. (The compiled engine
        solves under tap control in one C call instead: :mod:`derbench.grid.fused_solve`.)

        Every iterate is checked against its rows' validity intervals; where a load changed
        region, that row's tables are re-read at the new iterate before the next step, so each
        step is taken with the exact load models of its starting point. A row whose step grows
        twice in a row (the map is not contracting there, e.g. heavily loaded feeders whose
        loads have turned into impedances below ``vminpu``) or whose loads keep changing
        region is damped, ``U <- U + beta (G(U) - U)``: ``beta`` is halved, down to 1/8, and
        doubled back after ``UNDAMP_AFTER`` shrinking steps in a row (:mod:`derbench.grid.damping`).

        Returns ``(converged, U, J, changed)`` per row: the accepted iterate and the branch
        currents it was computed from (both valid where converged); ``tables``, ``lo``, ``hi``
        are updated in place where a load changed region (``changed``: whether any did).
        """
        net, tol2 = self._net, self.tolerance**2
        kern = self._fused
        b = u.shape[0]
        # Per-row iteration state, compacted together when rows leave.
        st = {"u": u, "w": w, "tables": tables, "lo": lo, "hi": hi, "abc": self.models.coefficients(tables, w),
              "lo2": lo * lo.abs(), "hi2": hi * hi}  # (lo |lo| keeps lo's sign: -1 stays below 0)
        if u0.dim() == 2:
            st["u0"] = u0
        if k_t is not None:
            st["k_t"] = k_t
        if zbt is not None:
            st["zbt"] = zbt
        idx = None  # the rows still iterating once some have left (None: all of them)
        acc = out = None  # accepted (converged, U, J): of the iterating rows / of the batch
        prev = torch.full((b,), torch.inf, dtype=self.dtype, device=self.device)
        damp = Damping(b, self.dtype, self.device, per_branch=net.sparse)
        vm2 = (u * u.conj()).real
        stale = (vm2 <= st["lo2"]) | (vm2 > st["hi2"])
        changed = bool(stale.any())
        if changed:  # (a row that failed last time keeps tables of another iterate)
            self._refresh(st, stale, vm2)
        it = 0
        while it < self.max_iterations:
            it += 1
            u, abc = st["u"], st["abc"]
            if kern is not None:
                j = kern.current(u, vm2, abc)
            else:
                inv = torch.rsqrt(vm2).unsqueeze(1)  # [b, 1, Nb]
                y = torch.addcmul(abc[:, 0], torch.addcmul(abc[:, 1], abc[:, 2], inv), inv)
                j = torch.complex(y[:, 0], y[:, 1]) * u
            if net.sparse:  # U0 - D Z D^T J by one solve; Q J = (Z D^T J)[N]
                if net.y_ref is not None:
                    j = j - net.y_ref * u  # (the reference part is inside the factorised Y)
                x = net.solve(j)
                new = st.get("u0", net.u0) - net.branch_drops(x, u.dtype)
            elif zbt is None:
                new = torch.addmm(st.get("u0", net.u0), j, net.neg_zbt)
            else:
                new = st["u0"] + torch.bmm(j.unsqueeze(1), st["zbt"]).squeeze(1)
            if k_t is not None:  # + P K Q J, row-wise
                qj = net.at_nodes(x) if net.sparse else self._qj(j)
                new = new + self._tap_term(qj, st["k_t"], net.p_t).to(new.dtype)
            if kern is not None:
                err2, done, grow, nxt, vm2, stale_at, (any_done, any_grow, any_stale) = kern.check(
                    new, u, vm2, prev, st["lo2"], st["hi2"], tol2, damp.beta)
            else:
                step = new - u
                err2 = ((step * step.conj()).real / vm2).amax(dim=-1)
                done, grow = err2 <= tol2, err2 > prev
                nxt = new if damp.beta is None else damp.mix(u, step, new)
                vm2 = (nxt * nxt.conj()).real
                stale_at = (vm2 <= st["lo2"]) | (vm2 > st["hi2"])  # [b, Nb]
                # the rows finished if this iteration accepts: counted in the same host read
                fin = done | ~torch.isfinite(err2) if acc is None else acc[0] | done | ~torch.isfinite(err2)
                any_done, any_grow, any_stale, n_fin_read = torch.stack(
                    [done.any(), grow.any(), stale_at.any(), fin.sum()]).tolist()
            prev = err2
            st["u"] = nxt
            stale = None
            if any_stale:  # new regions: new tables at the new iterate; not a growth sign
                self._refresh(st, stale_at, vm2)
                stale = stale_at.any(-1)
                prev = torch.where(stale, torch.inf, prev)
                changed = True
                if any_grow:
                    grow = grow & ~stale
            damp.update(grow if any_grow else None, stale, stale_at if any_stale else None)
            if not any_done:
                if it % 8 == 0 and not bool(torch.isfinite(err2).any()):
                    break  # every row diverged
                continue
            # Accepted rows keep their first accepted iterate: a row that goes on iterating
            # while others finish must not depend on how long they take.
            if acc is None:
                acc = [done, new, j]
            else:
                first = (done & ~acc[0])[:, None]
                acc = [acc[0] | done, torch.where(first, new, acc[1]), torch.where(first, j, acc[2])]
            if kern is None:  # the eager branch counted these rows already, in its flag read
                finished, n_fin = fin, int(n_fin_read)
            else:
                finished = acc[0] | ~torch.isfinite(err2)
                n_fin = int(finished.sum())
            n_rows = finished.numel()
            if n_fin == n_rows:
                break
            if n_rows < 64 or n_fin < n_rows // 2:
                continue  # keep iterating everyone until half of a large batch can leave
            # Compaction: finished rows leave the batch.
            if out is None:
                out = [torch.zeros(b, dtype=torch.bool, device=self.device), torch.zeros_like(new), torch.zeros_like(j)]
                idx = torch.arange(b, device=self.device)
            self._scatter(out, idx, acc, finished)
            if changed and st["tables"] is not tables:
                tables[idx], lo[idx], hi[idx] = st["tables"], st["lo"], st["hi"]
            keep = ~finished
            idx, prev, vm2 = idx[keep], prev[keep], vm2[keep]
            acc = [x[keep] for x in acc]
            damp.keep(keep)
            st = {k: v[keep] for k, v in st.items()}
        self.iterations = it
        if acc is None:  # nobody converged
            acc = [torch.zeros(len(st["u"]), dtype=torch.bool, device=self.device), st["u"], j]
        if out is None:
            return acc[0], acc[1], acc[2], changed
        self._scatter(out, idx, acc, acc[0])
        if changed and st["tables"] is not tables:
            tables[idx], lo[idx], hi[idx] = st["tables"], st["lo"], st["hi"]
        return out[0], out[1], out[2], changed

    def _drop(self, j, k_t, xt) -> torch.Tensor:
        """The node-voltage drops ``X J`` (``[b, n]``) of the branch currents ``j`` (the
        arguments as :meth:`_iterate`'s, ``xt`` the per-row ``X^T`` or None)."""
        net = self._net
        if net.sparse:
            x = net.solve(j)
            drop = torch.from_numpy(x).T.contiguous()  # (a copy only after BatchLU's row-major solve)
            if k_t is not None:
                drop = drop - self._tap_term(net.at_nodes(x), k_t, net.zs_t)
            return drop
        drop = j @ net.xt if xt is None else torch.bmm(j.unsqueeze(1), xt).squeeze(1)
        if k_t is not None:
            drop = drop - self._tap_term(self._qj(j), k_t, net.zs_t).to(drop.dtype)
        return drop

    @staticmethod
    def _scatter(out, idx, acc, rows) -> None:
        """Write the accepted values of the local ``rows`` into the batch-wide ``out``."""
        hit = idx[rows]
        out[0][hit] = acc[0][rows]
        out[1][hit], out[2][hit] = acc[1][rows], acc[2][rows]

    def _qj(self, j):
        """``Q J`` per row (dense), in complex128 (see :class:`~derbench.grid.network.Network`)."""
        return j.to(torch.complex128) @ self._net.q_t

    @staticmethod
    def _tap_term(qj, k_t, right):
        """``((Q J)^T K^T) right`` per row, in complex128 (see :class:`~derbench.grid.network.Network`)."""
        return torch.bmm(qj.unsqueeze(1), k_t).squeeze(1) @ right

    def _refresh(self, st, stale, vm2) -> None:
        """Re-read the tables (and coefficients) of the ``stale`` (scenario, branch) entries at
        the magnitudes ``vm2``."""
        r, br = stale.nonzero().unbind(1)
        t_new, lo_new, hi_new = self.models.branch_tables(vm2[r, br].sqrt(), br)
        st["tables"][r, :, :, :, br] = t_new
        st["lo"][r, br], st["hi"][r, br] = lo_new, hi_new
        st["lo2"][r, br], st["hi2"][r, br] = lo_new * lo_new.abs(), hi_new * hi_new
        st["abc"][r, :, :, br] = self.models.coefficients(t_new, st["w"][r, :, :, br])
