"""What the torch power-flow backend reads from OpenDSS, once per feeder and tap setting.

The torch backend (``derbench.grid.torch_backend``) keeps the network linear and fixed and
treats every load (and every inverter's PV dummy load) as a voltage-dependent current drawn
through a *branch*: one phase of a wye load (phase node to its neutral node, usually ground)
or one leg of a delta load (node ``i`` to node ``i + 1``, wrapping). This module builds, from
the compiled OpenDSS circuit:

* :func:`read_loads` — the load table: one row per load branch with its model parameters
  (model number, base voltage, vminpu / vmaxpu / vlowpu, CVR exponents, W per kW) and its
  two node indices;
* :meth:`NetworkExtractor.network` — for one regulator tap setting, the network admittance
  matrix ``Y`` *without* the loads' own admittances (all loads disabled, so OpenDSS leaves
  their Yprims out) in ``feeder.node_names`` order, and the no-load voltages
  ``V0 = Y^-1 I_source`` (the Vsource stays in ``Y`` as its Norton equivalent);
* :func:`reduce_network` — the branch-space reduction the iteration runs on: with ``D`` the
  branch-node incidence (``+1`` at the from node, ``-1`` at the to node, ground dropped),
  ``X = Y^-1 D^T`` (one sparse LU, one solve per branch), the branch impedance matrix
  ``Zb = D X``, the no-load branch voltages ``U0 = D V0``, and ``X^T`` to rebuild every node
  voltage from the branch currents: ``V = V0 - X J``;
* the same reduction without the dense ``X`` and ``Zb`` for large feeders (``dense=False``):
  the factors of ``Y`` are kept and the torch backend solves ``Y x = D^T J`` with them at every
  iteration instead; optionally with fixed reference admittances of the load branches folded
  into ``Y`` (``Y + D^T diag(y_ref) D``, as OpenDSS folds its loads' nominal admittances into its
  system matrix), so that the iteration only carries each load's deviation from them;
* :func:`tap_update` — a regulator tap setting other than the default as an exact low-rank
  (Woodbury) correction of the default network: a tap move changes ``Y`` only on the
  regulators' terminal nodes ``N`` (``Y' = Y + S dY S^T``, ``S`` selecting ``N``), so
  ``Y'^-1 = Z - (Z S) K (S^T Z)`` with the small ``K = dY (I + S^T Z S dY)^-1``; ``Y'`` is
  re-extracted from OpenDSS at that setting, the new ``V0`` follows from the same identity and
  is checked to solve ``Y' V0 = I_source``.

See ``docs/powerflow.md`` for the equations and the OpenDSS source they reproduce.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from derbench.grid.dsscontext import owned_context
from derbench.grid.feeder import PV_PREFIX, Feeder, FeederError, compile_circuit, set_tap

SUPPORTED_MODELS = (1, 2, 4, 5)  # constant PQ, constant Z, CVR (exponential), constant |I|


@dataclass(frozen=True)
class LoadTable:
    """One row per load branch (a wye phase or a delta leg) of every load and PV dummy load.

    ``owner`` indexes the backend's power vectors ``[loads..., inverters...]`` (the feeder's
    load order, then the manifest's inverter order); ``w_per_kw`` turns that element's kW (or
    kvar) into the branch's watts (vars): ``1000 * LoadMult / phases`` (OpenDSS's WNominal).
    """

    owner: np.ndarray  # int64 [E]
    w_per_kw: np.ndarray  # float [E]
    branch: np.ndarray  # int64 [E]: index into the unique branches
    from_node: np.ndarray  # int64 [Nb]: node index of each unique branch
    to_node: np.ndarray  # int64 [Nb]: node index, -1 for ground
    model: np.ndarray  # int64 [E]: OpenDSS load model
    v_base: np.ndarray  # float [E]: volts (line-neutral for wye, line-line for delta/1-phase kV)
    vminpu: np.ndarray
    vmaxpu: np.ndarray
    vlowpu: np.ndarray
    cvr_watts: np.ndarray
    cvr_vars: np.ndarray
    names: tuple[str, ...]  # "load.phase" label of each row

    @property
    def n_elements(self) -> int:
        return len(self.owner)

    @property
    def n_branches(self) -> int:
        return len(self.from_node)

    def incidence(self, n_nodes: int) -> sp.csr_matrix:
        """``D``: ``[Nb, n_nodes]``, +1 at each branch's from node, -1 at its to node."""
        rows = np.concatenate([np.arange(self.n_branches), np.arange(self.n_branches)])
        cols = np.concatenate([self.from_node, self.to_node])
        vals = np.concatenate([np.ones(self.n_branches), -np.ones(self.n_branches)])
        keep = cols >= 0
        return sp.csr_matrix(
            (vals[keep], (rows[keep], cols[keep])), shape=(self.n_branches, n_nodes), dtype=np.complex128
        )


def _property(ctx, element: str, name: str) -> float:
    ctx.Text.Command(f"? {element}.{name}")
    return float(ctx.Text.Result())


def read_loads(ctx, feeder: Feeder) -> LoadTable:
    """The load table of the compiled circuit in ``ctx`` (see :class:`LoadTable`)."""
    node_index = {n: i for i, n in enumerate(feeder.node_names)}
    order = list(feeder.load_names) + [PV_PREFIX + inv.load for inv in feeder.manifest.inverters]
    load_mult = ctx.Solution.LoadMult()
    rows: dict[str, list] = {k: [] for k in (
        "owner", "w_per_kw", "pair", "model", "v_base", "vminpu", "vmaxpu", "vlowpu",
        "cvr_watts", "cvr_vars", "names",
    )}
    for owner, name in enumerate(order):
        ctx.Loads.Name(name)
        if ctx.Loads.Name().lower() != name:
            raise FeederError(f"feeder {feeder.name}: load {name!r} not found in the circuit")
        model = ctx.Loads.Model()
        if model not in SUPPORTED_MODELS:
            raise NotImplementedError(
                f"load {name}: OpenDSS load model {model} is not implemented by the torch backend "
                f"(supported: {SUPPORTED_MODELS})"
            )
        phases, delta = ctx.Loads.Phases(), ctx.Loads.IsDelta()
        bus = ctx.CktElement.BusNames()[0].split(".")[0].lower()
        conductors = list(ctx.CktElement.NodeOrder())
        nodes = [node_index[f"{bus}.{k}"] if k else -1 for k in conductors]
        if delta and phases == 2:
            raise NotImplementedError(f"load {name}: 2-phase (open) delta loads are not implemented")
        if not delta and nodes[-1] >= 0 and ctx.Loads.Rneut() >= 0:
            raise NotImplementedError(f"load {name}: a neutral impedance to a non-ground node")
        if delta:  # OpenDSS TLoadObj.CalcVTerminalPhase: leg i from conductor i to i + 1, wrapping
            pairs = [(nodes[i], nodes[(i + 1) % len(nodes)]) for i in range(phases)]
        else:  # wye: phase conductor i to the last (neutral) conductor
            pairs = [(nodes[i], nodes[-1]) for i in range(phases)]
        kv = ctx.Loads.kV()
        v_base = kv * 1000.0 if (delta or phases == 1) else kv * 1000.0 / np.sqrt(3.0)
        # SetNominalLoad: snapshot solutions scale by LoadMult unless the load is fixed/exempt.
        factor = load_mult if ctx.Loads.Status() == 0 else 1.0
        enabled = ctx.CktElement.Enabled()
        element = f"load.{name}"
        vlow = _property(ctx, element, "vlowpu")
        for k, pair in enumerate(pairs):
            rows["owner"].append(owner)
            rows["w_per_kw"].append(1000.0 * factor / phases if enabled else 0.0)
            rows["pair"].append(pair)
            rows["model"].append(model)
            rows["v_base"].append(v_base)
            rows["vminpu"].append(ctx.Loads.Vminpu())
            rows["vmaxpu"].append(ctx.Loads.Vmaxpu())
            rows["vlowpu"].append(vlow)
            rows["cvr_watts"].append(ctx.Loads.CVRwatts())
            rows["cvr_vars"].append(ctx.Loads.CVRvars())
            rows["names"].append(f"{name}.{k + 1}")
    unique: dict[tuple[int, int], int] = {}
    branch = [unique.setdefault(p, len(unique)) for p in rows["pair"]]
    pairs = np.asarray(list(unique), dtype=np.int64).reshape(-1, 2)
    if np.any(pairs[:, 0] < 0) or np.any(pairs[:, 0] == pairs[:, 1]):
        raise FeederError(f"feeder {feeder.name}: a load branch has no phase node")
    f = lambda key, dt=np.float64: np.asarray(rows[key], dtype=dt)  # noqa: E731
    return LoadTable(
        owner=f("owner", np.int64), w_per_kw=f("w_per_kw"), branch=np.asarray(branch, dtype=np.int64),
        from_node=pairs[:, 0].copy(), to_node=pairs[:, 1].copy(), model=f("model", np.int64),
        v_base=f("v_base"), vminpu=f("vminpu"), vmaxpu=f("vmaxpu"), vlowpu=f("vlowpu"),
        cvr_watts=f("cvr_watts"), cvr_vars=f("cvr_vars"), names=tuple(rows["names"]),
    )


class NetworkExtractor:
    """An OpenDSS context of ``feeder`` with every load disabled, to read ``Y`` and ``V0``.

    It also keeps the base-case solution (loads enabled, the manifest's taps), which the
    backend uses as its initial voltages, as the OpenDSS backend does.
    """

    def __init__(self, feeder: Feeder):
        self.feeder = feeder
        self.ctx, self.close = owned_context(self)  # freed with this object, or at close()
        ctx = self.ctx
        compile_circuit(ctx, feeder.manifest)
        nodes = [n.lower() for n in ctx.Circuit.AllNodeNames()]
        if nodes != feeder.node_names:
            raise FeederError(f"feeder {feeder.name}: OpenDSS node order differs from the feeder's")
        self.loads = read_loads(ctx, feeder)
        self.v_base_case = _complex(ctx.Circuit.AllBusVolts())
        self.default_taps = tuple(r.tap for r in feeder.regulators)
        self.regulator_nodes = _terminal_nodes(ctx, [r.transformer for r in feeder.regulators])
        ctx.Text.Command("batchedit load..* enabled=false")
        solution = ctx.to_dss_python().ActiveCircuit.Solution
        solution.Tolerance = 1e-12
        solution.MaxIterations = 50

    def network(self, taps: tuple[int, ...] | None = None) -> tuple[sp.csc_matrix, np.ndarray]:
        """``(Y, V0)`` in ``feeder.node_names`` order for the regulator positions ``taps``."""
        ctx, feeder = self.ctx, self.feeder
        taps = self.default_taps if taps is None else tuple(int(t) for t in taps)
        if len(taps) != len(feeder.regulators):
            raise ValueError(f"expected {len(feeder.regulators)} tap positions, got {len(taps)}")
        for reg, steps in zip(feeder.regulators, taps, strict=True):
            set_tap(ctx, reg.transformer, reg.winding, steps)
        ctx.Solution.Solve()  # linear with the loads out: exact after one iteration
        if not ctx.Solution.Converged():
            raise FeederError(f"feeder {feeder.name}: the no-load network does not solve")
        ynodes = [n.lower() for n in ctx.Circuit.YNodeOrder()]
        index = {n: i for i, n in enumerate(ynodes)}
        lost = [n for n in feeder.node_names if n not in index]
        if lost:  # a bus reached only through loads has no network node of its own
            raise FeederError(f"feeder {feeder.name}: nodes only loads connect: {lost[:5]}")
        perm = np.asarray([index[n] for n in feeder.node_names])
        data, indices, indptr = ctx.YMatrix.getYsparse(False)
        y = sp.csc_matrix((data, indices, indptr), shape=(len(ynodes), len(ynodes)))
        y = y[perm][:, perm].tocsc()
        v0 = _complex(ctx.Circuit.YNodeVArray())[perm]
        return y, v0


def _terminal_nodes(ctx, transformers: list[str]) -> np.ndarray:
    """Indices (``AllNodeNames`` order) of the non-ground terminal nodes of ``transformers``."""
    index = {n.lower(): i for i, n in enumerate(ctx.Circuit.AllNodeNames())}
    nodes = set()
    for name in transformers:
        ctx.Transformers.Name(name)
        buses = [b.split(".")[0].lower() for b in ctx.CktElement.BusNames()]
        order = list(ctx.CktElement.NodeOrder())
        per = len(order) // len(buses)
        for t, bus in enumerate(buses):
            nodes.update(index[f"{bus}.{k}"] for k in order[t * per : (t + 1) * per] if k)
    return np.asarray(sorted(nodes), dtype=np.int64)


@dataclass(frozen=True)
class ReducedNetwork:
    """The branch-space model of the default tap setting (numpy, complex128).

    ``Z = Y^-1``, ``X = Z D^T``; ``N`` are the regulators' terminal nodes (``m`` of them).
    """

    y: sp.csc_matrix  # [n, n] network admittance (the reference of the tap updates' dY)
    i_src: np.ndarray  # [n] the source's Norton injection, Y V0
    u0: np.ndarray  # [Nb] no-load branch voltages D V0
    zb: np.ndarray | None  # [Nb, Nb] branch impedance matrix D Z D^T (None: not dense)
    xt: np.ndarray | None  # [Nb, n] X^T: node voltage drop per unit branch current
    v0: np.ndarray  # [n] no-load node voltages Z I_src
    nodes: np.ndarray  # [m] N
    p: np.ndarray  # [Nb, m] D Z S
    q: np.ndarray | None  # [m, Nb] S^T Z D^T = X[N]
    zs: np.ndarray  # [n, m] Z S
    szs: np.ndarray  # [m, m] S^T Z S
    lu: spla.SuperLU | None = None  # the factors of Y (kept when not dense)
    y_ref: np.ndarray | None = None  # [Nb] reference branch admittances folded into y (or None)


@dataclass(frozen=True)
class TapUpdate:
    """A tap setting as a correction of a :class:`ReducedNetwork` (see :func:`tap_update`)."""

    k: np.ndarray  # [m, m]: Zb' = Zb - P K Q and X' = X - (Z S) K Q
    u0: np.ndarray  # [Nb] no-load branch voltages at this setting
    v0: np.ndarray  # [n] no-load node voltages at this setting


def _d_rows(loads: LoadTable, a: np.ndarray) -> np.ndarray:
    """``D a`` for an array whose first axis is the nodes."""
    out = a[loads.from_node].copy()
    grounded = loads.to_node < 0
    out[~grounded] -= a[loads.to_node[~grounded]]
    return out


def with_branches(y: sp.csc_matrix, loads: LoadTable, y_ref: np.ndarray | None) -> sp.csc_matrix:
    """``Y + D^T diag(y_ref) D``: the branch admittances ``y_ref`` (``[Nb]``) inside the network."""
    if y_ref is None:
        return y
    d = loads.incidence(y.shape[0])
    return (y + d.T @ sp.diags(y_ref) @ d).tocsc()


def reference_admittances(loads: LoadTable, kw: np.ndarray, kvar: np.ndarray) -> np.ndarray:
    """``[Nb]`` siemens: what every load branch draws at its base voltage for the element
    powers ``kw``, ``kvar`` (``[loads..., inverters...]``), ``conj(S) / V_base^2`` summed over the
    elements on the branch (every OpenDSS load model draws its nominal power there)."""
    s = loads.w_per_kw * (kw[loads.owner] - 1j * kvar[loads.owner])
    y_ref = np.zeros(loads.n_branches, dtype=np.complex128)
    np.add.at(y_ref, loads.branch, s / loads.v_base**2)
    return y_ref


def reduce_network(
    y: sp.csc_matrix, v0: np.ndarray, loads: LoadTable, nodes=(), *, dense: bool = True,
    y_ref: np.ndarray | None = None,
) -> ReducedNetwork:
    """Factorise ``Y`` once and reduce it to the load branches and the regulator nodes.

    ``v0`` (OpenDSS's no-load solution) only fixes the source injection ``I_src = Y v0``;
    the no-load voltages are then re-solved with the same factors as everything else.
    ``dense=False`` keeps the factors instead of ``X`` and ``Zb`` (no ``[Nb, n]`` solve);
    ``y_ref`` (``[Nb]``, siemens) are branch admittances folded into ``Y`` before factorising
    (:func:`with_branches`): ``V0``, ``U0`` and every product then belong to that network."""
    n, nb = y.shape[0], loads.n_branches
    nodes = np.asarray(nodes, dtype=np.int64)
    d = loads.incidence(n)
    y = y.tocsc()
    i_src = y @ v0
    i_src[np.abs(i_src) < 1e-9 * np.abs(i_src).max()] = 0.0  # (rounding at non-source nodes)
    y = with_branches(y, loads, y_ref)
    s = sp.csr_matrix((np.ones(len(nodes)), (nodes, np.arange(len(nodes)))), shape=(n, len(nodes)))
    rhs = sp.hstack(([d.T] if dense else []) + [s, sp.csc_matrix(i_src[:, None])]).tocsc()
    # Y's pattern is symmetric. Kept factors prefer the diagonal (SuperLU's symmetric mode):
    # less fill (IEEE 8500: 58 800 entries in L + U instead of 63 100) and ~20 % faster solves.
    opts = {} if dense else {"diag_pivot_thresh": 0.1, "options": {"SymmetricMode": True}}
    lu = spla.splu(y, permc_spec="MMD_AT_PLUS_A", **opts)
    sol_t = np.empty((rhs.shape[1], n), dtype=np.complex128)  # (Z [D^T S I_src])^T
    for k in range(0, rhs.shape[1], 16):  # SuperLU is fastest on small Fortran blocks
        block = np.asfortranarray(rhs[:, k : k + 16].toarray(), dtype=np.complex128)
        sol_t[k : k + 16] = lu.solve(block).T
    k = nb if dense else 0
    xt, zs_t, v0 = (sol_t[:nb] if dense else None), sol_t[k:-1], sol_t[-1].copy()
    return ReducedNetwork(
        y=y, i_src=i_src, u0=_d_rows(loads, v0), zb=_d_rows(loads, xt.T) if dense else None, xt=xt, v0=v0,
        nodes=nodes, p=_d_rows(loads, zs_t.T), q=np.ascontiguousarray(xt[:, nodes].T) if dense else None,
        zs=zs_t.T, szs=zs_t[:, nodes].T.copy(), lu=None if dense else lu, y_ref=y_ref,
    )


def tap_update(base: ReducedNetwork, y: sp.csc_matrix, loads: LoadTable) -> TapUpdate:
    """The tap setting whose network admittance OpenDSS gave as ``y``, as a correction of
    ``base``: ``dY = y - base.y`` must live on the regulator nodes; ``K`` and the new
    ``V0' = V0 - (Z S) K V0[N]`` follow from the Woodbury identity. (``base``'s reference
    branch admittances, if any, are added to ``y`` first.)"""
    y = with_branches(y.tocsc(), loads, base.y_ref)
    dy = (y - base.y).tocoo()
    inside = np.isin(dy.row, base.nodes) & np.isin(dy.col, base.nodes)
    if np.any(np.abs(dy.data[~inside]) > 1e-12 * np.abs(base.y.data).max()):
        raise FeederError("a tap move changed Y outside the regulators' terminal nodes")
    pos = np.searchsorted(base.nodes, np.arange(y.shape[0]))
    m = len(base.nodes)
    dys = np.zeros((m, m), dtype=np.complex128)
    np.add.at(dys, (pos[dy.row[inside]], pos[dy.col[inside]]), dy.data[inside])
    k = dys @ np.linalg.inv(np.eye(m) + base.szs @ dys)
    v0 = base.v0 - base.zs @ (k @ base.v0[base.nodes])
    # Check: the corrected no-load voltages solve the network at this setting.
    residual = y @ v0 - base.i_src
    if np.abs(residual).max() > 1e-6 * np.abs(base.i_src).max():
        raise FeederError("the low-rank tap update does not solve the network at that setting")
    return TapUpdate(k=k, u0=_d_rows(loads, v0), v0=v0)


def _complex(flat) -> np.ndarray:
    a = np.asarray(flat, dtype=np.float64)
    return a[0::2] + 1j * a[1::2]
