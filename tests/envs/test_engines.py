"""The engines (derbench.envs.engine): names, resolution, and the tolerance contract.

Contract (docs/performance.md, "Engines"): at solver tolerance 1e-9 and with the same tap
events, every engine's monitored node voltages agree with OpenDSS's within 1e-6 pu over every
node and second of an imbalance episode, undefended and under a state-feedback policy; on the
oscillation task's limit cycle they agree by statistics over a batch (test marked slow).
Within one engine, results are bitwise the same whatever the batch size. Where a policy parks
a load on the kink of OpenDSS's load model the power flow has two solutions, and engines may
take different ones (the last test).
"""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from derbench import make_env
from derbench.algos import paper_config
from derbench.envs.engine import CHOICES, ENGINES, compiled_available, resolve
from derbench.evaluation import evaluate

COMPILED = compiled_available()[0]
SHORT = dict(episode_s=240, attack_start_s=60, warmup_s=20)
V_TOL = 1e-6  # pu, max over monitored nodes and seconds


def _episodes(engine: str, policy, n: int, task="imbalance", decisions: int | None = None,
              solves: dict | None = None, **overrides):
    """``n`` evaluation episodes (the first ``decisions`` of them) and their recorded seconds;
    ``solves``: filled with every power-flow solve, :func:`_keep_solves`."""
    env = make_env(feeder="ieee37", task=task, batch_size=(n,), seed=0, backend=engine,
                   record_seconds=True, tolerance=1e-9, scenarios="eval", **{**SHORT, **overrides})
    if solves is not None:
        _keep_solves(env, solves)
    td = env.reset(TensorDict({"scenario_seed": torch.arange(n)}, batch_size=[n]))
    seconds = []
    for _ in range(decisions or env.cfg.n_steps):
        act = torch.zeros(n, 3) if policy is None else policy(td["observation"])
        td = env.step(td.set("action", act))["next"]
        seconds.append(td["seconds"])
    return env, torch.cat(seconds, dim=1)


def _feedback(obs: torch.Tensor) -> torch.Tensor:
    """A state-feedback policy: offsets that follow the worst bus' phase voltages (a gain of
    -0.5 saturating at the 0.1 pu box instead parts the engines by 1.1e-3 pu where the power
    flow has two solutions: the last test here)."""
    return (-0.25 * obs[..., 6:9].to(torch.float32)).clamp(-0.05, 0.05)


def test_names_resolve_to_a_concrete_engine():
    assert resolve("auto") == ("compiled" if COMPILED else "torch")
    assert resolve(None) == resolve("auto")
    assert resolve("OpenDSS") == "opendss"
    with pytest.raises(ValueError, match="unknown engine 'fast'"):
        resolve("fast")
    with pytest.raises(ValueError, match="runs on the CPU"):
        resolve("compiled", "meta")
    assert set(ENGINES) < set(CHOICES)


def test_runs_store_the_resolved_engine():
    cfg = paper_config("adam-ars", "imbalance")
    assert cfg.backend == "auto" and cfg.resolved().backend == resolve("auto")
    res = evaluate(None, feeder="ieee37", task="imbalance", episodes=1, **SHORT)
    assert res.config["backend"] == resolve("auto")


def test_old_fuse_settings_map_to_an_engine(capsys, monkeypatch):
    from derbench.envs import engine

    monkeypatch.setattr(engine, "_said", set())  # (said once per process: maybe by an earlier test)
    cfg = paper_config("adam-ars", "imbalance", backend="torch", env={"fuse": True})
    assert cfg.backend == "compiled" and "fuse" not in cfg.env
    assert "is the engine 'compiled'" in capsys.readouterr().err
    assert paper_config("ars", "imbalance", backend="torch", env={"fuse": False}).backend == "torch"
    from derbench.algos.config import apply_overrides

    assert apply_overrides(paper_config("ars", "imbalance", backend="torch"), ["env.fuse=true"]).backend == "compiled"


@pytest.mark.parametrize("engine", [e for e in ("torch", "compiled") if e != "compiled" or COMPILED])
@pytest.mark.parametrize("policy", [None, _feedback], ids=["undefended", "feedback"])
def test_imbalance_voltages_agree_with_opendss(engine, policy):
    _, ref = _episodes("opendss", policy, 3)
    _, got = _episodes(engine, policy, 3)
    assert torch.equal(got["reg_tap"], ref["reg_tap"])  # the same tap events
    assert bool(ref["solved"].any())
    err = (got["v"] - ref["v"]).abs().max().item()
    print(f"\n{engine} vs opendss, imbalance, max |dV| {err:.2e} pu")
    assert err <= V_TOL


@pytest.mark.skipif(not COMPILED, reason="the compiled engine is not built here")
def test_one_engine_is_bitwise_the_same_whatever_the_batch():
    _, four = _episodes("compiled", _feedback, 4, task="oscillation")
    _, two = _episodes("compiled", _feedback, 2, task="oscillation")
    for key in ("v", "vo", "inv_q"):
        assert torch.equal(four[key][:2], two[key]), key


@pytest.mark.slow
@pytest.mark.parametrize("engine", [e for e in ("torch", "compiled") if e != "compiled" or COMPILED])
def test_oscillation_engines_agree_by_statistics(engine):
    """The limit cycle: 32 episodes; mean reward and attack-window mean VO of the engine and of
    OpenDSS differ by less than the 95 % interval of their paired difference, or 1 %."""
    common = dict(feeder="ieee37", task="oscillation", episodes=32, seed=3, tolerance=1e-9)
    ref = evaluate(None, backend="opendss", **common)
    got = evaluate(None, backend=engine, **common)
    for key in ("reward", "vo_attack_mean"):
        a = torch.tensor([e[key] for e in got.episodes], dtype=torch.float64)
        b = torch.tensor([e[key] for e in ref.episodes], dtype=torch.float64)
        d = a - b
        half = 1.96 * d.std() / len(d) ** 0.5
        gap = abs(d.mean().item())
        print(f"\n{engine} vs opendss, {key}: {a.mean():.4f} vs {b.mean():.4f}, gap {gap:.2e}, 95 % half-width {half:.2e}")
        assert gap <= max(half.item(), 0.01 * abs(b.mean().item())), key


def test_the_env_emits_a_safety_cost_beside_the_reward():
    """``cost``: the step's monitored node-seconds outside ANSI C84.1 range A (0.95-1.05 pu),
    counted from the per-second voltages."""
    env, seconds = _episodes("compiled" if COMPILED else "torch", lambda o: torch.full((o.shape[0], 3), 0.1), 2)
    v, solved = seconds["v"], seconds["solved"]
    want = (((v < 0.95) | (v > 1.05)).sum(-1) * solved).sum(-1).to(torch.float32)
    td = env.reset(TensorDict({"scenario_seed": torch.arange(2)}, batch_size=[2]))
    got = torch.zeros(2)
    for _ in range(env.cfg.n_steps):
        td = env.step(td.set("action", torch.full((2, 3), 0.1)))["next"]
        got += td["cost"].squeeze(-1)
    assert float(want.sum()) > 0 and torch.equal(got, want)


def _saturating(obs: torch.Tensor) -> torch.Tensor:
    """Offsets following the worst bus' phase voltages with gain -0.5, saturating at the box."""
    return (-0.5 * obs[..., 6:9].to(torch.float32)).clamp(-0.1, 0.1)


def _keep_solves(env, solves: dict) -> None:
    """Keep every power-flow solve of ``env`` in ``solves``: ``{(row, second): (kW, kvar, node
    voltages)}``, the powers in feeder order (loads, then inverters), the last solve of a
    second (after a tap move) kept."""
    n, be = env.sim.n, env.sim.backend
    nl, nu = len(env.sim.feeder.load_names), env.sim.feeder.n_inverters
    if env.backend_name == "opendss":
        for r, ctx in enumerate(be._contexts):
            def kept(kw, kvar, _r=r, _solve=ctx.solve):
                out = _solve(kw, kvar)
                solves[(_r, int(env.sim.t[_r]))] = (kw.copy(), kvar.copy(), out[0].copy())
                return out
            ctx.solve = kept
        return

    def kept_power(power, rows=None, _solve=be.solve_power):
        out = _solve(power, rows)
        for i, r in enumerate(range(n) if rows is None else rows.tolist()):
            p = power[i if rows is not None else r].double()
            kw, kvar = torch.cat([p[:nl], p[nl:nl + nu]]), torch.cat([p[nl + nu:2 * nl + nu], p[2 * nl + nu:]])
            solves[(r, int(env.sim.t[r]))] = (kw.numpy().copy(), kvar.numpy().copy(), out[0][r].numpy().copy())
        return out
    be.solve_power = kept_power


def _opendss_from(feeder, taps, parts, start: torch.Tensor) -> torch.Tensor:
    """OpenDSS's solve of ``parts`` (loads' kW, kvar, inverters' kW, kvar) at ``taps``, its
    iteration started at the node voltages ``start`` (written into its solution vector)."""
    from derbench.grid.opendss import OpenDSSBackend

    be = OpenDSSBackend(feeder, 1, tolerance=1e-9)
    be.set_taps(torch.arange(1), taps)
    ctx = be._contexts[0]
    y_order = [name.lower() for name in ctx.circuit.YNodeOrder]
    nodev = np.zeros(len(y_order) + 1, dtype=np.complex128)  # (index 0: ground)
    nodev[1:] = start.numpy()[[feeder.node_names.index(name) for name in y_order]]
    ctx._node_voltages()[:] = nodev.tobytes()
    v = be.solve(*parts)[0][0]
    be.close()
    return v


def _assert_two_solutions(feeder, solves, other, ref, row: int, s: int) -> None:
    """At second index ``s`` of ``row``, OpenDSS's solution A and the other engine's B are
    two solutions of one power flow: at least 1e-4 apart, each a fixed point of the other
    solver (the torch engine started at A stays at A, OpenDSS started at B stays at B, both
    within 1e-7), and the loads whose model region differs between them on either side of a
    region edge (OpenDSS's ``vminpu`` kink), within 0.5 % of it."""
    from derbench.grid.torch_backend import TorchBackend

    t = int(ref["sim_time"][row, s])
    kw, kvar, v_a = (torch.as_tensor(x) for x in solves[(row, t)])
    v_b = torch.as_tensor(other[(row, t)][2])
    nl, nu = len(feeder.load_names), feeder.n_inverters
    kw, kvar = kw.view(1, -1), kvar.view(1, -1)
    parts = (kw[:, :nl], kvar[:, :nl], kw[:, nl:nl + nu], kvar[:, nl:nl + nu])
    taps = ref["reg_tap"][row, s].view(1, -1).long()
    rel = lambda x, y: float(((x.abs() - y.abs()).abs() / y.abs()).max())  # noqa: E731
    assert rel(v_b, v_a) > 1e-4

    def torch_from(start):
        tb = TorchBackend(feeder, 1, tolerance=1e-12, max_iterations=500, solver="dense")
        tb.set_taps(torch.arange(1), taps)
        tb.warm_start(start.view(1, -1))
        v, ok = tb.solve(*parts)
        assert bool(ok.all())
        return v[0], tb

    stay_a, tb_a = torch_from(v_a)
    assert rel(stay_a, v_a) < 1e-7
    assert rel(_opendss_from(feeder, taps, parts, v_b), v_b) < 1e-7
    _, tb_b = torch_from(v_b)
    kink = (tb_a._lo[0] != tb_b._lo[0]).nonzero().flatten()
    assert len(kink) > 0
    edge = torch.minimum(tb_a._hi[0, kink], tb_b._hi[0, kink])
    ua, ub = tb_a._u[0, kink].abs(), tb_b._u[0, kink].abs()
    assert bool(((ua <= edge) & (ub > edge)).all() | ((ub <= edge) & (ua > edge)).all())
    assert float(((ua - edge).abs() / edge).max()) < 5e-3 and float(((ub - edge).abs() / edge).max()) < 5e-3


def _assert_agree_until_two_solutions(feeder, solves, other, ref, got) -> int:
    """Every row agrees within V_TOL up to the first second it parts; where it parts, the
    power flow has two solutions. Returns how many rows parted."""
    gap = (got["v"] - ref["v"]).abs().amax(-1)  # [rows, seconds]
    parted = 0
    for row in range(gap.shape[0]):
        over = (gap[row] > V_TOL).nonzero().flatten()
        if len(over):
            _assert_two_solutions(feeder, solves, other, ref, row, int(over[0]))
            parted += 1
    return parted


def test_where_the_engines_part_the_power_flow_has_two_solutions():
    """The contract's exception (docs/performance.md, "Engines"). Under a strong saturating
    policy, IEEE 37's first evaluation episode drives two loads to OpenDSS's ``vminpu`` kink
    (constant power above, a line to ``vlowpu`` below: the load current peaks there), where the
    power flow has two solutions 1e-3 pu apart. OpenDSS, iterating from its last second,
    reaches one, the torch engine the other, and the episodes part there."""
    solves, other = {}, {}
    dss_env, ref = _episodes("opendss", _saturating, 1, decisions=2, solves=solves)  # (0-60 s)
    _, got = _episodes("torch", _saturating, 1, decisions=2, solves=other)
    assert float((got["v"] - ref["v"]).abs().max()) > 1e-4, "the episode no longer reaches the kink"
    assert _assert_agree_until_two_solutions(dss_env.sim.feeder, solves, other, ref, got) == 1


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """An Adam-ARS imbalance policy after 3 short epochs on the default engine, as an
    ``observation -> action`` callable."""
    from derbench.algos import train
    from derbench.algos.checkpoint import load_policy

    out = tmp_path_factory.mktemp("trained")
    cfg = paper_config("adam-ars", "imbalance", epochs=3, directions=4, top_directions=2, eval_every=0, env=SHORT)
    train(cfg, out_dir=out, progress=False)
    module, _ = load_policy(out / "policy.pt", expect_task="imbalance", expect_feeder="ieee37")

    def act(obs: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return module(TensorDict({"observation": obs}, batch_size=obs.shape[:1]))["action"]
    return act


@pytest.mark.slow
@pytest.mark.parametrize("engine", [e for e in ("torch", "compiled") if e != "compiled" or COMPILED])
def test_imbalance_voltages_under_a_trained_policy(engine, trained):
    """A trained policy's episodes: within V_TOL of OpenDSS up to any second where the power
    flow has two solutions (asserted as such), with the same tap events until then."""
    solves, other = {}, {}
    dss_env, ref = _episodes("opendss", trained, 3, solves=solves)
    _, got = _episodes(engine, trained, 3, solves=other)
    assert float(ref["offsets"].abs().max()) > 1e-3  # (the policy acts)
    parted = _assert_agree_until_two_solutions(dss_env.sim.feeder, solves, other, ref, got)
    err = float((got["v"] - ref["v"]).abs().max())
    print(f"\n{engine} vs opendss, trained Adam-ARS policy: max |dV| {err:.2e} pu, {parted} of 3 episodes "
          "parted where the power flow has two solutions")
