"""The compiled engine's run loop (derbench.envs.run_loop): whole episodes bitwise the per-call
path's (observations, rewards, every step output, the final state), with tap moves, attack
launches and a failing power flow inside the compared window; a row alone is the row in a batch."""

import pytest
import torch
from tensordict import TensorDict

from derbench import make_env
from derbench.envs import readout, run_loop
from derbench.envs.run_loop import RunLoop

pytestmark = pytest.mark.skipif(not run_loop._LIBRARY.available(), reason="the compiled engine is not built here")


def _state(env) -> list[torch.Tensor]:
    sim = env.sim
    b, bank, obs, ctl, at = sim.backend, sim.bank, sim.vo_obs, sim.tap_control, sim.attack
    out = [sim.t, sim.failed, sim.eta_pending, sim.switch_at, bank.eta, bank.v_in, bank.v_hat, bank.u_p, bank.u_q,
           bank.p, bank.q, bank.w_out, obs.psi, obs.s, obs.lp, b._u, b._v, b._tables, b._lo, b._hi, b._sel,
           ctl.tap, ctl.pending, ctl.armed, ctl.due, at.launched, at.v_hist, *sim.snap.values()]
    out += [obs.window, obs.rejected] if sim.per_device_vo else [obs.x]
    return out + [torch.tensor([sim._switch_seconds, b.iterations])]


def _episode(in_c: bool, task: str, seeds: list[int], steps: int = 12, overload_at: int | None = None,
             events: list | None = None, episodes: int = 1, **kw):
    env = make_env("ieee37", batch_size=len(seeds), seed=0, backend="compiled", scenarios="train", tolerance=1e-9,
                   task=task, **kw)
    env.sim._loop_in_c = in_c
    seen = []
    for _ in range(episodes):  # (a second episode meets the tap settings of the first again)
        td = env.reset(TensorDict({"scenario_seed": torch.tensor(seeds)}, batch_size=[len(seeds)]))
        taps0 = env.sim.tap_control.tap.clone()
        for k in range(steps):
            if k == overload_at:
                env.sim.load_base[1::2] *= 40.0
            action = torch.linspace(-0.02, 0.03, 3).expand(len(seeds), 3) * (k % 3 - 1)
            td = env.step(td.set("action", action))["next"]
            seen.append([x.clone() for x in td.values(include_nested=True, leaves_only=True)])
    if events is not None:
        assert not torch.equal(env.sim.tap_control.tap, taps0)  # (taps moved inside the window)
        assert bool(env.sim.attack.launched.any())
    return seen, [x.clone() for x in _state(env)]


def _recording(monkeypatch) -> list:
    events, run = [], RunLoop.run

    def spy(self, a, seconds):
        tap = self.sim.tap_control.tap.clone()
        done, event = run(self, a, seconds)
        events.append((done, event, not torch.equal(tap, self.sim.tap_control.tap)))  # (a tap moved in C)
        return done, event

    monkeypatch.setattr(RunLoop, "run", spy)
    return events


def _assert_equal(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        if isinstance(x, list):
            _assert_equal(x, y)
        else:
            assert x.shape == y.shape and x.dtype == y.dtype
            assert torch.equal(x, y) or torch.equal(x.isnan(), y.isnan()) and torch.equal(x.nan_to_num(), y.nan_to_num())


@pytest.mark.parametrize(("task", "seeds"), [("oscillation", [0, 1, 2, 3, 4]), ("imbalance", [0]),
                                             ("oscillation", [3]), ("imbalance", [0, 1, 2, 3, 4])])
def test_episodes_are_the_per_call_paths_bit_for_bit(monkeypatch, task, seeds):
    events = _recording(monkeypatch)
    episodes = 2 if len(seeds) == 1 else 1
    c = _episode(True, task, seeds, events=events, episodes=episodes)
    assert sum(d for d, _, _ in events) > 100  # (the loop ran)
    kinds = {e for _, e, _ in events}
    # taps moved in C (a setting met before) and in Python (a new one), an attack launched
    assert any(m for _, _, m in events) and run_loop.TAP in kinds and run_loop.ATTACK in kinds
    per_call = _episode(False, task, seeds, episodes=episodes)
    _assert_equal(c, per_call)


def test_a_row_whose_power_flow_fails(monkeypatch):
    events = _recording(monkeypatch)
    c = _episode(True, "oscillation", [0, 1, 2, 3, 4], steps=6, overload_at=2)
    assert run_loop.FAIL in {e for _, e, _ in events}
    assert c[1][1].tolist() == [False, True, False, True, False]  # (sim.failed)
    _assert_equal(c, _episode(False, "oscillation", [0, 1, 2, 3, 4], steps=6, overload_at=2))


def test_channel_observers(monkeypatch):
    kw, events = dict(vo_observer="channel"), _recording(monkeypatch)
    _assert_equal(_episode(True, "oscillation", [0, 1], steps=8, **kw), _episode(False, "oscillation", [0, 1], steps=8, **kw))
    assert sum(d for d, _, _ in events) > 100


def test_a_row_alone_is_the_row_in_a_batch():
    batch, _ = _episode(True, "oscillation", [0, 1, 2, 3, 4], steps=8)
    alone, _ = _episode(True, "oscillation", [3], steps=8)
    for row, one in zip(batch, alone, strict=True):
        for x, y in zip(row, one, strict=True):
            assert torch.equal(x[3:4], y)


def test_the_range_is_the_readouts():
    assert run_loop.V_RANGE_A == readout.V_RANGE_A
