"""Episodes are pure functions of their scenario: no history, no dependence on the row.

Every reset starts the power flow from the feeder's base case (``PowerFlowBackend.reset``),
so the same scenario gives bitwise-identical observations and rewards fresh or after other
episodes, in any row, in a fresh env (another worker), in a batch of any size and after a
resumed training.
Real OpenDSS and the real torch backend throughout.
"""

import copy

import pytest
import torch
from tensordict import TensorDict

from derbench import make_env

SHORT = dict(episode_s=150, attack_start_s=60, warmup_s=20)  # training scenarios: random taps too
LOOSE = dict(SHORT, tolerance=1e-4)  # a loose tolerance makes any warm-start history visible
STEPS = 5


def _episode(env, seeds):
    """Reset to ``seeds`` and take STEPS steps, the same actions in every row."""
    g = torch.Generator().manual_seed(1)
    td = env.reset(TensorDict({"scenario_seed": torch.tensor(seeds)}, batch_size=env.batch_size))
    obs, rew, info = [td["observation"].clone()], [], []
    for _ in range(STEPS):
        a = (torch.rand(3, generator=g) * 0.2 - 0.1).expand(*env.batch_size, 3).clone()
        td = env.step(td.set("action", a))["next"]
        obs.append(td["observation"].clone())
        rew.append(td["reward"].clone())
        info.append(td["info"].clone())
    # (the float64 voltages behind the float32 outputs, so no difference rounds away)
    return torch.stack(obs, 1), torch.stack(rew, 1), torch.stack(info, 1), env.sim.snap["v_mon"].clone()


def _same(a, b):
    assert torch.equal(a[0], b[0]), (a[0] - b[0]).abs().max()  # observations
    assert torch.equal(a[1], b[1]), (a[1] - b[1]).abs().max()  # rewards
    for key in ("vo_worst", "vi_worst", "v_worst_bus", "q_def", "converged"):
        assert torch.equal(a[2][key], b[2][key]), key
    assert torch.equal(a[3], b[3]), (a[3] - b[3]).abs().max()


def _row(out, r):
    return tuple(x[r] for x in out)


@pytest.mark.parametrize("backend", ["opendss", "torch"])
def test_same_scenario_same_bits_after_other_episodes_and_in_any_row(backend):
    env = make_env(feeder="ieee37", task="imbalance", batch_size=(4,), seed=0, backend=backend, **SHORT)
    fresh = _episode(env, [11, 12, 13, 14])
    _episode(env, [21, 22, 23, 24])  # other scenarios (other taps, loads, attacks) in between
    _episode(env, [31, 32, 33, 34])
    again = _episode(env, [11, 41, 42, 43])  # (a) the same row, after other episodes
    _same(_row(fresh, 0), _row(again, 0))
    other_row = _episode(env, [51, 52, 53, 11])  # (b) the same batch, another row
    _same(_row(fresh, 0), _row(other_row, 3))
    # Another env with the same batch size (another worker), first episode, yet another row.
    worker = make_env(feeder="ieee37", task="imbalance", batch_size=(4,), seed=9, backend=backend, **SHORT)
    _same(_row(fresh, 0), _row(_episode(worker, [61, 11, 62, 63]), 1))


@pytest.mark.parametrize("backend", ["opendss", "torch"])
@pytest.mark.parametrize("task", ["imbalance", "oscillation"])
def test_a_rows_bits_do_not_depend_on_its_batch_size(backend, task):
    """(c) The same four scenarios as one batch of 4 and as batches of 1 and 3 (rows split across
    workers): bitwise the same episodes, the oscillation's limit cycle included. The simulator's
    products are row-wise (derbench.rowwise); at the default model (tap control) the torch
    backend's are too."""

    def run(seeds):
        env = make_env(feeder="ieee37", task=task, batch_size=(len(seeds),), seed=0, backend=backend, **SHORT)
        return _episode(env, seeds)

    together = run([11, 12, 13, 14])
    one, three = run([11]), run([12, 13, 14])
    _same(_row(together, 0), _row(one, 0))
    for r in range(3):
        _same(_row(together, r + 1), _row(three, r))


@pytest.mark.parametrize("backend", ["opendss", "torch"])
def test_a_settled_rows_start_does_not_depend_on_an_unsettled_row_beside_it(backend):
    """(d) A scenario whose static operating point does not settle is started again at unity
    power factor; only its own row is solved again. (Solving every row again gave the others
    an extra warm-started OpenDSS solve: 3.9e-9 pu at their first second, found when a Ray
    split of ARS rows diverged from the local run at its fourth epoch.) Scenario 1657658793
    settles; 100819983 (drawn beside it) does not."""

    def first_seconds(seeds):
        env = make_env(feeder="ieee37", task="oscillation", batch_size=(len(seeds),), seed=0,
                       backend=backend, record_seconds=True, episode_s=60, attack_start_s=30)
        td = env.reset(TensorDict({"scenario_seed": torch.tensor(seeds)}, batch_size=[len(seeds)]))
        td = env.step(td.set("action", torch.zeros(len(seeds), 3)))["next"]
        return td["seconds", "v"], td["observation"]

    together, obs_t = first_seconds([1657658793, 100819983])
    alone, obs_a = first_seconds([1657658793])
    assert torch.equal(together[0], alone[0]) and torch.equal(obs_t[0], obs_a[0])


def test_partial_reset_starts_from_the_base_case():
    """A row reset alone (as a collector's auto-reset does) matches a fresh start."""
    env = make_env(feeder="ieee37", task="imbalance", batch_size=(2,), seed=0, **LOOSE)
    ref = make_env(feeder="ieee37", task="imbalance", batch_size=(2,), seed=0, **LOOSE)
    ref.reset(TensorDict({"scenario_seed": torch.tensor([5, 6])}, batch_size=[2]))
    _episode(env, [7, 8])
    env.reset(TensorDict({"scenario_seed": torch.tensor([5, 8]), "_reset": torch.tensor([[True], [False]])},
                         batch_size=[2]))
    assert torch.equal(env.sim.snap["v_mon"][0], ref.sim.snap["v_mon"][0])


def _short_env_factory(batch_size, *, seed, scenarios=None):
    kw = {} if scenarios is None else {"scenarios": scenarios}
    return make_env(feeder="ieee37", task="imbalance", batch_size=batch_size, seed=seed, **LOOSE, **kw)


def test_resumed_ars_training_equals_the_uninterrupted_run():
    """(d) 2 Adam-ARS epochs in one go == 1 epoch, then its state loaded into a new algorithm
    on a new env (fresh OpenDSS contexts, as after a restart): reward, policy, normaliser,
    optimiser and generator state bitwise."""
    from derbench.algos.config import paper_config
    from derbench.algos.run import make_trainer

    cfg = paper_config("adam-ars", "imbalance", directions=2, top_directions=1,
                       env={"episode_s": 60})  # 2 steps
    full = make_trainer(cfg, _short_env_factory)
    full.step()
    second = full.step()
    part = make_trainer(cfg, _short_env_factory)
    part.step()
    resumed = make_trainer(cfg, _short_env_factory)
    resumed.load_state_dict(copy.deepcopy(part.state_dict()))
    assert resumed.step()["train/reward"] == second["train/reward"]
    _equal_state(full.state_dict(), resumed.state_dict())
    assert resumed.policy.normalizer.count.item() > 0


def _equal_state(a, b, path="algorithm"):
    """Every tensor and number of two nested checkpoint states is bitwise equal."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _equal_state(a[k], b[k], f"{path}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _equal_state(x, y, f"{path}/{i}")
    elif torch.is_tensor(a):
        assert torch.equal(a, b), path
    else:
        assert a == b, path
