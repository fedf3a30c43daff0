"""The torch power-flow backend against real OpenDSS solves of the same injections.

Reference: derbench's OpenDSS backend solved with a tight tolerance (1e-10), so that the
comparison measures the torch solver and not OpenDSS's stopping rule. Run with ``-s`` to see
the measured errors per feeder.

One modelling fact shapes the voltage test: OpenDSS's CVR load model (model 4, IEEE 37) is
discontinuous at vminpu / vmaxpu (inside the band ``P = P0 v``, just outside it the load is the
impedance drawing ``P0`` at the edge), so an operating point where such a load sits at an edge
can have *two* power-flow solutions. Where the solvers land on different ones the test checks
that both are solutions of the torch backend's equations (warm-started from OpenDSS's
solution, it stays there) and that the two differ exactly by a CVR load's side of the edge.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from derbench import make_env
from derbench.grid.feeder import PV_PREFIX, load_feeder
from derbench.grid.loadmodels import region_tables
from derbench.grid.opendss import OpenDSSBackend
from derbench.grid.torch_backend import TorchBackend

FEEDERS = ("ieee13", "ieee37", "ieee123")
SOLVERS = ("dense", "sparse")
TIGHT = dict(tolerance=1e-10, max_iterations=500)
V_TOL, ANGLE_TOL = 1e-6, 1e-5  # pu, rad


# -- helpers ------------------------------------------------------------------------------
def node_base(feeder) -> torch.Tensor:
    """Line-to-neutral base voltage (volts) of every node."""
    return torch.tensor([feeder.bus_kv_ln[n.split(".")[0]] * 1000.0 for n in feeder.node_names])


def operating_points(feeder, n: int, seed: int):
    """``n`` random injections. Half are anywhere: loads scaled 0.2..1.5 (each load +-10 %), PV
    at 0..100 % of its peak (the load's nominal kW), reactive power anywhere within the
    1.1 x peak rating. A quarter push the voltages up (light load, full PV exporting vars) and a
    quarter down (heavy load, little PV absorbing vars), across vmaxpu / vminpu."""
    rng = np.random.default_rng(seed)
    L, N = len(feeder.load_names), feeder.n_inverters
    t = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    kind = np.arange(n) % 4  # 0, 1: anywhere; 2: high voltage; 3: low voltage
    scale = np.select([kind == 2, kind == 3], [rng.uniform(0.05, 0.3, n), rng.uniform(1.1, 1.6, n)],
                      rng.uniform(0.2, 1.5, n))[:, None]
    pv = np.select([kind == 2, kind == 3], [rng.uniform(0.8, 1.0, n), rng.uniform(0.0, 0.3, n)],
                   rng.uniform(0.0, 1.0, n))[:, None]
    q_side = np.select([kind == 2, kind == 3], [-1.0, 1.0], 0.0)[:, None]
    kw = t(feeder.load_kw * scale * rng.uniform(0.9, 1.1, (n, L)))
    kvar = t(feeder.load_kvar * scale * rng.uniform(0.9, 1.1, (n, L)))
    peak = feeder.load_kw[feeder.inverter_load_index]
    p = peak * pv * rng.uniform(0.7, 1.0, (n, N))
    q_max = np.sqrt((1.1 * peak) ** 2 - p**2)
    q = q_max * np.where(q_side == 0, rng.uniform(-1.0, 1.0, (n, N)), q_side * rng.uniform(0.5, 1.0, (n, N)))
    return kw, kvar, t(-p), t(q)


def opendss_solve(feeder, inputs, taps=None):
    """The OpenDSS backend, one tight context, the points one after another."""
    n = inputs[0].shape[0]
    ob = OpenDSSBackend(feeder, 1, **TIGHT)
    v, ok = [], []
    for r in range(n):
        if taps is not None:
            ob.set_taps(torch.tensor([0]), taps[r : r + 1])
        vr, cr = ob.solve(*(x[r : r + 1] for x in inputs))
        v.append(vr[0])
        ok.append(bool(cr[0]))
    return torch.stack(v), torch.tensor(ok), ob


def feeder_for(name: str, solver: str):
    """The feeder as the tests use it; IEEE 37's tap-controlled regulator at fixed taps for the
    sparse solver (which does not support tap control)."""
    return load_feeder(name, regulator="fixed" if solver == "sparse" else None)


def voltage_errors(feeder, v, v_ref):
    """Per row: max |V| error (pu of the node base) and max angle error (rad)."""
    dv = ((v.abs() - v_ref.abs()) / node_base(feeder)).abs().amax(-1)
    da = torch.angle(v / v_ref).abs().amax(-1)
    return dv, da


def regions_of(tb: TorchBackend, v_nodes: torch.Tensor) -> np.ndarray:
    """Region (0 low, 1 between, 2 band, 3 high) of every load element at ``v_nodes``."""
    loads = tb.loads
    d = loads.incidence(v_nodes.shape[1])
    vm = np.abs(v_nodes.numpy() @ d.T.toarray())[:, loads.branch]  # [n, E]
    tab = region_tables(loads)
    return (vm > tab["t_low"]).astype(int) + (vm > tab["t_min"]) + (vm > tab["t_max"])


def check_against_opendss(feeder, tb, inputs, vt, ct, vo, co, label):
    """Assert torch matches OpenDSS row by row (see the module docstring for two-root rows);
    returns the printed summary."""
    assert bool(co.all()), f"{label}: OpenDSS did not converge on {int((~co).sum())} points"
    assert bool(ct.all()), f"{label}: torch did not converge on {int((~ct).sum())} points"
    dv, da = voltage_errors(feeder, vt, vo)
    bad = ((dv > V_TOL) | (da > ANGLE_TOL)).nonzero().flatten()
    two_roots = 0
    if len(bad):
        # Both solutions must solve the torch equations: warm-started at OpenDSS's answer the
        # torch iteration stays there ...
        again = TorchBackend(feeder, len(bad), **TIGHT)
        again.warm_start(vo[bad])
        va, ca = again.solve(*(x[bad] for x in inputs))
        assert bool(ca.all())
        dv2, da2 = voltage_errors(feeder, va, vo[bad])
        assert float(dv2.max()) <= V_TOL and float(da2.max()) <= ANGLE_TOL
        # ... and they differ by a CVR load on the other side of its band edge.
        rt, ro = regions_of(tb, vt[bad]), regions_of(tb, vo[bad])
        cvr = tb.loads.model == 4
        straddle = ((rt != ro) & cvr).any(axis=1)
        assert straddle.all(), f"{label}: rows {bad[~torch.as_tensor(straddle)].tolist()} differ"
        assert len(bad) <= 0.05 * len(dv), f"{label}: {len(bad)} two-solution points"
        two_roots = len(bad)
    good = torch.ones_like(dv, dtype=torch.bool)
    good[bad] = False
    return {
        "max_dv_pu": float(dv[good].max()),
        "max_angle_rad": float(da[good].max()),
        "two_root_points": two_roots,
    }


# -- load models ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", FEEDERS)
def test_load_currents_match_opendss_element_currents(name):
    """At OpenDSS's solutions, every load's terminal currents from the torch load models
    equal OpenDSS's own (CktElement.Currents), in every voltage region the points reach."""
    f = load_feeder(name)
    inputs = operating_points(f, 40, seed=11)
    tb = TorchBackend(f, 1, **TIGHT)
    loads, models = tb.loads, tb.models
    ob = OpenDSSBackend(f, 1, **TIGHT)
    ctx = ob._contexts[0].ctx
    names = list(f.load_names) + [PV_PREFIX + inv.load for inv in f.manifest.inverters]
    node_index = {n: i for i, n in enumerate(f.node_names)}
    d = loads.incidence(len(f.node_names))
    k_of, b_of = np.nonzero(models.slot >= 0)
    slot_of = np.empty(loads.n_elements, dtype=np.int64)
    slot_of[models.slot[k_of, b_of]] = np.arange(len(k_of))
    worst, seen = 0.0, set()
    for r in range(inputs[0].shape[0]):
        v, ok = ob.solve(*(x[r : r + 1] for x in inputs))
        assert bool(ok[0])
        u = torch.as_tensor(d @ v[0].numpy())[None]
        w = models.weights(torch.cat([inputs[0][r : r + 1], inputs[2][r : r + 1],
                                      inputs[1][r : r + 1], inputs[3][r : r + 1]], -1))
        j = models.element_currents(u, w).reshape(-1)[slot_of].numpy()  # per element
        seen.update(zip(loads.model.tolist(), regions_of(tb, v)[0].tolist(), strict=True))
        for owner, load in enumerate(names):
            ctx.Circuit.SetActiveElement(f"load.{load}")
            bus = ctx.CktElement.BusNames()[0].split(".")[0].lower()
            ref = np.asarray(ctx.CktElement.Currents())  # into the element, per conductor
            mine = np.zeros(len(ref), dtype=complex)
            for c, node in enumerate(ctx.CktElement.NodeOrder()):
                if node == 0:
                    mine[c] = ref[c]  # a grounded neutral: not a node of the network
                    continue
                nd = node_index[f"{bus}.{node}"]
                for e in np.nonzero(loads.owner == owner)[0]:
                    br = loads.branch[e]
                    mine[c] += j[e] * (int(loads.from_node[br] == nd) - int(loads.to_node[br] == nd))
            scale = max(np.abs(ref).max(), 1e-3)
            worst = max(worst, float(np.abs(mine - ref).max() / scale))
    print(f"\n{name}: load currents vs OpenDSS, max relative error {worst:.2e}; "
          f"(model, region) pairs exercised: {sorted(seen)}")
    assert worst < 1e-9
    assert {1, 2, 3} <= {reg for _, reg in seen}  # below vminpu, in the band, above vmaxpu


# -- node voltages -------------------------------------------------------------------------
@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("name", FEEDERS)
def test_node_voltages_match_opendss_on_200_operating_points(name, solver):
    f = feeder_for(name, solver)
    inputs = operating_points(f, 200, seed=1)
    tb = TorchBackend(f, 200, solver=solver, **TIGHT)
    vt, ct = tb.solve(*inputs)
    vo, co, _ = opendss_solve(f, inputs)
    summary = check_against_opendss(f, tb, inputs, vt, ct, vo, co, name)
    regions = regions_of(tb, vo)
    near = int((np.abs(regions[:, None] - 2) > 0).any(axis=(1, 2)).sum())
    vm = vo.abs() / node_base(f)
    print(f"\n{name} ({solver}): 200 points, |V| {float(vm.min()):.3f}..{float(vm.max()):.3f} pu, "
          f"{near} with loads outside [vminpu, vmaxpu]; max |dV| {summary['max_dv_pu']:.2e} pu, "
          f"max d(angle) {summary['max_angle_rad']:.2e} rad; two-solution points "
          f"{summary['two_root_points']}")
    assert summary["max_dv_pu"] <= V_TOL and summary["max_angle_rad"] <= ANGLE_TOL
    assert near >= 20  # the limits are exercised


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("name", FEEDERS)
def test_regulator_tap_moves_match_opendss(name, solver):
    """Scenarios with their own tap positions (the low-rank update) in one batch."""
    f = feeder_for(name, solver)
    n = 24
    inputs = operating_points(f, n, seed=5)
    default = torch.tensor([r.tap for r in f.regulators])
    gen = torch.Generator().manual_seed(3)
    taps = default + torch.randint(-3, 4, (n, len(default)), generator=gen) * (
        torch.rand(n, len(default), generator=gen) < 0.6
    )
    taps[0] = default
    tb = TorchBackend(f, n, solver=solver, **TIGHT)
    tb.set_taps(torch.arange(n), taps)
    vt, ct = tb.solve(*inputs)
    vo, co, _ = opendss_solve(f, inputs, taps=taps)
    summary = check_against_opendss(f, tb, inputs, vt, ct, vo, co, f"{name} taps")
    print(f"\n{name}: {n} tap settings, max |dV| {summary['max_dv_pu']:.2e} pu")
    assert summary["max_dv_pu"] <= V_TOL and summary["max_angle_rad"] <= ANGLE_TOL
    # Back to the default taps: the rows solve as a fresh default backend does.
    tb.set_taps(torch.arange(n), default.expand(n, -1))
    v_back, _ = tb.solve(*inputs)
    v_ref, _ = TorchBackend(f, n, solver=solver, **TIGHT).solve(*inputs)
    assert float(voltage_errors(f, v_back, v_ref)[0].max()) <= V_TOL


# -- convergence semantics -----------------------------------------------------------------
@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("name", FEEDERS)
def test_bad_states_are_flagged_per_row(name, solver):
    """Rows that cannot be solved (loads x100, x1000; PV injecting 30 x its rating) report
    non-converged and keep their last voltages; the other rows are unaffected. OpenDSS gives
    the same verdicts. (Loads x10 is not used: under OpenDSS's load models every load is an
    impedance below 0.5 pu, so a solution exists, and the damped torch iteration finds it on
    some feeders and points where OpenDSS's own iteration gives up.)"""
    f = feeder_for(name, solver)
    kw, kvar, pkw, pkvar = operating_points(f, 5, seed=7)
    kw[1], kvar[1] = kw[1] * 100, kvar[1] * 100
    kw[3], kvar[3] = kw[3] * 1000, kvar[3] * 1000
    peak = torch.as_tensor(f.load_kw[f.inverter_load_index])
    pkw[4], pkvar[4] = -30 * peak, 0.0
    kw[4], kvar[4] = 0.2 * kw[4], 0.2 * kvar[4]
    inputs = (kw, kvar, pkw, pkvar)
    tb = TorchBackend(f, 5, tolerance=1e-9, max_iterations=100, solver=solver)
    v_before = tb.solve(*(x.clone() for x in operating_points(f, 5, seed=8)))[0]
    v, ok = tb.solve(*inputs)
    expect = torch.tensor([True, False, True, False, False])
    assert ok.tolist() == expect.tolist()
    assert torch.equal(v[~expect], v_before[~expect])  # failed rows keep their last voltages
    good = expect.nonzero().flatten()
    alone = TorchBackend(f, len(good), tolerance=1e-9, max_iterations=100, solver=solver)
    alone.warm_start(v_before[good])
    v_alone, ok_alone = alone.solve(*(x[good] for x in inputs))
    assert bool(ok_alone.all())
    assert float(voltage_errors(f, v[good], v_alone)[0].max()) <= 1e-8
    _, ok_dss = OpenDSSBackend(f, 5, tolerance=1e-9, max_iterations=100).solve(*inputs)
    assert ok_dss.tolist() == expect.tolist()
    # Non-finite inputs are a bad state too.
    nan_kw = kw.clone()
    nan_kw[2, 0] = math.nan
    v2, ok2 = tb.solve(nan_kw, kvar, pkw, pkvar)
    assert not bool(ok2[2]) and torch.equal(v2[2], v[2])


def test_rows_not_asked_for_keep_their_voltages():
    f = load_feeder("ieee37")
    inputs = operating_points(f, 6, seed=9)
    tb = TorchBackend(f, 6, **TIGHT)
    v0, _ = tb.solve(*inputs)
    bumped = tuple(x * 1.05 for x in inputs)
    rows = torch.tensor([1, 4])
    v1, ok = tb.solve(*bumped, rows=rows)
    assert bool(ok.all())
    keep = torch.tensor([0, 2, 3, 5])
    assert torch.equal(v1[keep], v0[keep])
    fresh = TorchBackend(f, 6, **TIGHT)
    fresh.warm_start(v0)  # the same starting point (IEEE 37 has two-solution points)
    ref, _ = fresh.solve(*bumped)
    assert float(voltage_errors(f, v1[rows], ref[rows])[0].max()) <= 1e-8


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("name", ["ieee37", "ieee123"])
def test_float32_accuracy(name, solver):
    """complex64 iteration on the float64 no-load voltages: ~1e-7 pu at tolerance 1e-6."""
    f = feeder_for(name, solver)
    inputs = operating_points(f, 100, seed=4)
    ref, _ = TorchBackend(f, 100, solver=solver, **TIGHT).solve(*inputs)
    v32, ok = TorchBackend(f, 100, tolerance=1e-6, dtype="float32", solver=solver).solve(*inputs)
    v64, _ = TorchBackend(f, 100, tolerance=1e-6, solver=solver).solve(*inputs)
    e32, a32 = voltage_errors(f, v32, ref)
    e64, _ = voltage_errors(f, v64, ref)
    # Ignore two-solution points (see the module docstring): compare where float64 agrees.
    same = e64 <= V_TOL
    print(f"\n{name}: tolerance 1e-6, max |dV| float32 {float(e32[same].max()):.2e} pu, "
          f"float64 {float(e64[same].max()):.2e} pu; float32 angle {float(a32[same].max()):.2e} rad")
    assert bool(ok.all()) and v32.dtype == torch.complex128
    assert float(e32[same].max()) <= V_TOL and float(a32[same].max()) <= ANGLE_TOL
    # With moved taps too (the low-rank tap terms are kept in complex128).
    taps = torch.tensor([r.tap for r in f.regulators]).expand(100, -1).clone()
    taps[::2, 0] += 2
    t32 = TorchBackend(f, 100, tolerance=1e-6, dtype="float32", solver=solver)
    t64 = TorchBackend(f, 100, solver=solver, **TIGHT)
    for tb in (t32, t64):
        tb.warm_start(ref)
        tb.set_taps(torch.arange(100), taps)
    (v32, ok32), (v64, _) = t32.solve(*inputs), t64.solve(*inputs)
    assert bool(ok32.all()) and t32.iterations < 30
    assert float(voltage_errors(f, v32, v64)[0][same].max()) <= V_TOL
    with pytest.raises(ValueError, match="float32"):
        TorchBackend(f, 1, tolerance=1e-8, dtype=torch.float32)


# -- whole episodes through the environment ------------------------------------------------
def run_episode(backend: str, task: str, seeds: torch.Tensor, feeder: str = "ieee37", **kw):
    env = make_env(feeder=feeder, task=task, batch_size=(len(seeds),), seed=0, backend=backend,
                   attack_share=0.3, scenarios="eval", record_seconds=True, **kw)
    vo, vi = [], []
    td = env.reset(TensorDict({"scenario_seed": seeds}, batch_size=[len(seeds)]))
    obs0 = td["observation"].clone()
    while not td["done"].all():
        td = env.step(td.set("action", torch.zeros(len(seeds), 3)))["next"]
        solved = td["seconds", "solved"].any(0)  # the seconds the step simulated
        vo += td["seconds", "vo_worst"][:, solved].unbind(1)
        vi += td["seconds", "vi_worst"][:, solved].unbind(1)
    assert bool(td["info", "converged"].all())
    return torch.stack(vo), torch.stack(vi), obs0, env


def relative_trajectory_error(a: torch.Tensor, ref: torch.Tensor) -> float:
    """Max over time of |a - ref| / |ref|, where ``ref`` is at least 1e-3 of its peak (below
    that the absolute error, relative to the peak, is what is bounded)."""
    peak = ref.abs().amax(0, keepdim=True).clamp_min(1e-12)
    big = ref.abs() >= 1e-3 * peak
    rel = torch.where(big, (a - ref).abs() / ref.abs().clamp_min(1e-300), (a - ref).abs() / peak)
    return float(rel.max())


@pytest.mark.parametrize("task", ["oscillation", "imbalance"])
def test_attacked_episode_matches_opendss(task):
    """An attacked, undefended IEEE 37 episode (two evaluation scenarios). The imbalance
    episode is smooth: its worst-VO and worst-VI trajectories agree within 1e-4 relative. The
    oscillation attack is a limit cycle: under PyCIGAR's node-to-ground sensing (issue 8) 1e-9
    solver differences grow into other trajectories ~150 s after the launch, so that episode
    agrees point by point up to 100 s after the launch and in its attack-window statistics."""
    seeds = torch.tensor([0, 5])
    vo_t, vi_t, obs_t, env_t = run_episode("torch", task, seeds, tolerance=1e-9)
    vo_d, vi_d, obs_d, env_d = run_episode("opendss", task, seeds, tolerance=1e-9)
    cut = vo_t.shape[0] if task == "imbalance" else env_d.cfg.attack_start_s + 100
    e_vo = relative_trajectory_error(vo_t[:cut], vo_d[:cut])
    e_vi = relative_trajectory_error(vi_t[:cut], vi_d[:cut])
    print(f"\nieee37 {task}: {vo_t.shape[0]} s, peak VO {float(vo_d.max()):.4f}, peak VI "
          f"{float(vi_d.max()):.4f}; max relative error over {cut} s VO {e_vo:.2e}, VI {e_vi:.2e}")
    assert e_vo <= 1e-4 and e_vi <= 1e-4
    assert float(vo_d.max()) > 0 and float(vi_d.max()) > 0
    attack = slice(env_d.cfg.attack_start_s, None)
    for x, ref in ((vo_t, vo_d), (vi_t, vi_d)):
        assert float(x[attack].mean()) == pytest.approx(float(ref[attack].mean()), rel=0.02)
    # Same env either way: specs and the first observation.
    assert env_t.observation_spec == env_d.observation_spec
    assert env_t.action_spec == env_d.action_spec and env_t.reward_spec == env_d.reward_spec
    torch.testing.assert_close(obs_t, obs_d, rtol=1e-4, atol=1e-5)


# -- devices and the large feeder ----------------------------------------------------------
@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    f = load_feeder("ieee123")
    inputs = operating_points(f, 64, seed=2)
    v_cpu, _ = TorchBackend(f, 64, **TIGHT).solve(*inputs)
    v_gpu, ok = TorchBackend(f, 64, device="cuda", **TIGHT).solve(*(x.cuda() for x in inputs))
    assert v_gpu.device.type == "cuda" and bool(ok.all())
    assert float(voltage_errors(f, v_gpu.cpu(), v_cpu)[0].max()) <= 1e-8


@pytest.mark.slow
@pytest.mark.parametrize("solver", SOLVERS)
def test_ieee8500_node_voltages_match_opendss(solver):
    f = load_feeder("ieee8500")
    n = 16
    kw, kvar, pkw, pkvar = operating_points(f, n, seed=1)
    # Every 8500 load has an inverter of its own size: full PV everywhere drives the
    # secondaries to 1.8 pu (where OpenDSS stops converging); keep PV to a third of that.
    inputs = (kw, kvar, pkw / 3, pkvar / 3)
    tb = TorchBackend(f, n, solver=solver, **TIGHT)
    assert TorchBackend(f, 1).solver == "sparse"  # "auto" on a feeder this size
    vt, ct = tb.solve(*inputs)
    vo, co, _ = opendss_solve(f, inputs)
    summary = check_against_opendss(f, tb, inputs, vt, ct, vo, co, "ieee8500")
    print(f"\nieee8500 ({solver}): {n} points, max |dV| {summary['max_dv_pu']:.2e} pu, "
          f"max d(angle) {summary['max_angle_rad']:.2e} rad")
    assert summary["max_dv_pu"] <= V_TOL and summary["max_angle_rad"] <= ANGLE_TOL


def test_solver_choice_and_bad_input():
    """"auto" keeps the dense products on small feeders and under tap control; the sparse
    solver refuses what it cannot do, before any work."""
    f123 = load_feeder("ieee123")
    assert TorchBackend(f123, 1).solver == "dense"  # 95 load branches
    assert TorchBackend(f123, 1, solver="sparse").solver == "sparse"
    with pytest.raises(ValueError, match="solver must be one of"):
        TorchBackend(f123, 1, solver="klu")
    with pytest.raises(ValueError, match="runs on the CPU"):
        TorchBackend(f123, 1, solver="sparse", device="cuda")
    controlled = load_feeder("ieee37", regulator="control")
    assert TorchBackend(controlled, 1).solver == "dense"
    with pytest.raises(ValueError, match="tap control"):
        TorchBackend(controlled, 1, solver="sparse")


@pytest.mark.slow
def test_ieee8500_attacked_episode_matches_opendss():
    """The sparse solver through the whole env: a short undefended IEEE 8500 imbalance episode
    (smooth, so point by point) on both backends, two evaluation scenarios."""
    seeds = torch.tensor([0, 3])
    kw = dict(feeder="ieee8500", tolerance=1e-9, warmup_s=10, episode_s=40, attack_start_s=15)
    vo_t, vi_t, _, env_t = run_episode("torch", "imbalance", seeds, **kw)
    vo_d, vi_d, _, _ = run_episode("opendss", "imbalance", seeds, **kw)
    assert env_t.sim.backend.solver == "sparse"
    e_vo, e_vi = relative_trajectory_error(vo_t, vo_d), relative_trajectory_error(vi_t, vi_d)
    print(f"\nieee8500 imbalance: {vo_t.shape[0]} s, peak VI {float(vi_d.max()):.4f}; max relative "
          f"error VO {e_vo:.2e}, VI {e_vi:.2e}")
    assert e_vo <= 1e-4 and e_vi <= 1e-4 and float(vi_d.max()) > 0
