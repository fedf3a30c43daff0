"""The engines (derbench.envs.engine): names, resolution, and the tolerance contract.

Contract (docs/performance.md, "Engines"): at solver tolerance 1e-9 and with the same tap
events, every engine's monitored node voltages agree with OpenDSS's within 1e-6 pu over every
node and second of an imbalance episode, undefended and under a state-feedback policy; on the
oscillation task's limit cycle they agree by statistics over a batch (test marked slow).
Within one engine, results are bitwise the same whatever the batch size.
"""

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


def _episodes(engine: str, policy, n: int, task="imbalance", **overrides):
    env = make_env(feeder="ieee37", task=task, batch_size=(n,), seed=0, backend=engine,
                   record_seconds=True, tolerance=1e-9, scenarios="eval", **{**SHORT, **overrides})
    td = env.reset(TensorDict({"scenario_seed": torch.arange(n)}, batch_size=[n]))
    seconds = []
    for _ in range(env.cfg.n_steps):
        act = torch.zeros(n, 3) if policy is None else policy(td["observation"])
        td = env.step(td.set("action", act))["next"]
        seconds.append(td["seconds"])
    return env, torch.cat(seconds, dim=1)


def _feedback(obs: torch.Tensor) -> torch.Tensor:
    """A state-feedback policy: offsets that follow the worst bus' phase voltages (a gain of
    -0.5 saturating at the 0.1 pu box instead: 1.1e-3 pu, docs/performance.md "Engines")."""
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
