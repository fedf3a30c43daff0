"""PPO's collection on Ray through TorchRL's RayCollector (derbench.cluster.ppo).

One module-scoped scenario does the Ray work once (workers start in tens of seconds on 2
cores): K=2 workers over E=5 rows (an unequal 3 + 2 split) of the stand-in LQR env, two
collected epochs with a real PPO optimiser step in between, two epochs of training through
EpochTrainer (the wiring of run._ppo_trainer), then fresh workers replaying epoch 1.
"""

import functools
import sys

import pytest
import torch
from tensordict import TensorDict

ray = pytest.importorskip("ray")

from algos._standin import make_lqr_env, steps  # noqa: E402  (tests/ is on sys.path)

from derbench.algos import builders, run  # noqa: E402
from derbench.algos.config import config_class  # noqa: E402
from derbench.algos.ppo import PPO  # noqa: E402
from derbench.cluster.ppo import (  # noqa: E402
    RayEpisodeCollector,
    ray_ppo_collector,
    split_rows,
    worker_seeds,
)

# The stand-in env lives in tests/, which Ray's workers cannot import: ship it by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[make_lqr_env.__module__])

ROWS, WORKERS, T, SEED = 5, 2, 6, 7
factory = functools.partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=T, action_bound=0.1)


def _ppo() -> PPO:
    torch.manual_seed(0)
    return PPO(env=factory((ROWS,), seed=SEED), episode_steps=T, update_epochs=2,
               minibatch_size=10)


def _loc(ppo: PPO, obs: torch.Tensor, params: TensorDict | None = None) -> torch.Tensor:
    """The learner actor's Gaussian loc on ``obs`` (with ``params`` when given)."""
    td = TensorDict({"observation": obs}, batch_size=obs.shape[:-1])
    with torch.no_grad():
        if params is None:
            return ppo.actor(td)["loc"]
        with params.to_module(ppo.actor):
            return ppo.actor(td)["loc"]


@pytest.fixture(scope="module")
def scenario(ray_local):
    ppo = _ppo()
    local_keys = set(next(iter(ppo.collector)).keys(include_nested=True, leaves_only=True))
    collector = ray_ppo_collector(ppo, factory, workers=WORKERS, seed=SEED, episode_steps=T,
                                  iterations=2)
    epochs = iter(collector)
    out = {"local_keys": local_keys, "collector": collector}
    out["params0"] = TensorDict.from_module(ppo.actor).data.clone()
    out["batch0"] = next(epochs)
    # one real PPO optimiser step on epoch 0's data
    batch = ppo.advantage_op(out["batch0"].clone()).reshape(-1)
    loss = ppo.loss(batch[:10])
    sum(v for k, v in loss.items() if k.startswith("loss_")).backward()
    ppo.optimizer.step()
    ppo.optimizer.zero_grad()
    out["params1"] = TensorDict.from_module(ppo.actor).data.clone()
    out["batch1"] = next(epochs)
    out["loc_new"] = _loc(ppo, out["batch1"]["observation"])
    out["loc_old"] = _loc(ppo, out["batch1"]["observation"], out["params0"])
    out["loc0"] = _loc(ppo, out["batch0"]["observation"], out["params0"])

    # two more epochs through EpochTrainer, wired as builders._ppo_trainer does it (this PPO and its
    # Ray collector; the config only sets the epochs); train() shuts the workers down at the end
    ppo.collector = collector
    cfg = config_class("ppo")(episodes_per_epoch=ROWS, env=steps(T), epochs=4, eval_every=0,
                              seed=SEED)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(builders, "ppo_parts", lambda cfg, env: ppo)  # (make_trainer's builders)
        trainer = run.make_trainer(cfg, lambda batch_size, *, seed, scenarios=None: ppo.env)
    before = [p.detach().clone() for p in ppo.loss.parameters()]
    out["metrics"] = trainer.train()
    out["trained"] = any(not torch.equal(a, b) for a, b in zip(before, ppo.loss.parameters()))
    out["trainer_epoch"] = trainer.epoch

    # a resumed run: new workers, the checkpoint's counter and weights -> the same epoch 1
    TensorDict.from_module(ppo.actor).data.update_(out["params1"])
    collector.load_state_dict({"iteration": 1})
    collector.iterations = 2
    out["batch1_replayed"] = next(iter(collector))
    collector.shutdown()
    return out


class TestSplit:
    def test_rows_split_contiguously_as_equal_as_possible(self):
        assert split_rows(5, 2) == [3, 2]
        assert split_rows(7, 3) == [3, 2, 2]
        assert split_rows(4, 4) == [1, 1, 1, 1]
        assert split_rows(4, 1) == [4]

    @pytest.mark.parametrize("workers", [0, 6])
    def test_workers_between_one_and_the_rows(self, workers):
        with pytest.raises(ValueError, match="workers must be between 1 and the 5 env rows"):
            RayEpisodeCollector(factory, None, rows=5, workers=workers, seed=0, episode_steps=T)

    def test_seeds_differ_per_worker_and_epoch(self):
        seeds = {worker_seeds(0, k, i) for k in range(3) for i in range(50)}
        assert len(seeds) == 150 and worker_seeds(0, 1, 2) == worker_seeds(0, 1, 2)
        assert all(a != b for a, b in seeds)

    def test_needs_an_initialised_ray(self, monkeypatch):
        monkeypatch.setattr(ray, "is_initialized", lambda: False)
        with pytest.raises(RuntimeError, match=r"needs a running Ray runtime: call ray.init"):
            RayEpisodeCollector(factory, None, rows=5, workers=2, seed=0, episode_steps=T)

    def test_episode_steps_must_match_ppo(self, ray_local):
        with pytest.raises(ValueError, match="episode_steps 4 does not match PPO's 30 frames"):
            ray_ppo_collector(_ppo(), factory, workers=2, seed=0, episode_steps=4, iterations=1)

    def test_too_few_cpus_is_an_error_not_a_hang(self, ray_local):
        collector = ray_ppo_collector(_ppo(), factory, workers=2, seed=0, episode_steps=T,
                                      iterations=1, worker_cpus=2.0)
        with pytest.raises(RuntimeError, match="need 4 CPUs; the Ray cluster has 2"):
            next(iter(collector))


@pytest.mark.slow  # ~50 s with its workers; the split of rows over workers: TestSplit
class TestRayEpisodeCollector:
    def test_an_epoch_is_E_whole_episodes_in_the_in_process_layout(self, scenario):
        batch = scenario["batch0"]
        assert batch.batch_size == torch.Size([ROWS, T])
        assert set(batch.keys(include_nested=True, leaves_only=True)) == scenario["local_keys"]
        done = batch["next", "done"].squeeze(-1)
        expected = torch.zeros(ROWS, T, dtype=torch.bool)
        expected[:, -1] = True
        assert torch.equal(done, expected) and not batch["done"].any()
        # one trajectory per row, numbered by row as the in-process collector does
        assert torch.equal(batch["collector", "traj_ids"], torch.arange(ROWS)[:, None].expand(ROWS, T))
        # every row its own scenario (worker 0 holds rows 0-2, worker 1 rows 3-4)
        first = batch["observation"][:, 0]
        assert torch.cdist(first, first).add(torch.eye(ROWS)).min() > 1e-3
        counter = scenario["collector"]
        assert counter.frames_per_batch == ROWS * T and counter.splits == [3, 2]

    def test_the_workers_act_with_the_learners_current_weights(self, scenario):
        torch.testing.assert_close(scenario["batch0"]["loc"], scenario["loc0"])
        # after the optimiser step: the new weights, not the old ones
        torch.testing.assert_close(scenario["batch1"]["loc"], scenario["loc_new"])
        assert (scenario["loc_new"] - scenario["loc_old"]).abs().max() > 1e-4

    def test_short_training_through_the_epoch_trainer(self, scenario):
        metrics = scenario["metrics"]
        assert scenario["trainer_epoch"] == 4 and scenario["trained"]
        assert {"train/reward", "loss/objective", "loss/critic", "loss/entropy",
                "time/epoch_s", "time/env_steps"} <= set(metrics)
        assert all(torch.isfinite(torch.tensor(v)) for v in metrics.values())
        assert metrics["time/env_steps"] == 2 * ROWS * T

    def test_fresh_workers_replay_an_epoch_exactly(self, scenario):
        replayed, original = scenario["batch1_replayed"], scenario["batch1"]
        assert replayed.batch_size == original.batch_size
        for key in original.keys(include_nested=True, leaves_only=True):
            assert torch.equal(replayed[key], original[key]), key


@pytest.mark.slow  # ~35 s quiet; the collector: TestRayEpisodeCollector
def test_derbench_train_collects_ppo_on_ray_workers(ray_local, tmp_path):
    """`train(..., ray=...)` on the real IEEE 37 feeder: the trainer's collector is the Ray one."""
    import csv

    from derbench.algos.config import apply_overrides, paper_config
    from derbench.cluster import RaySettings
    from derbench.errors import DerbenchError

    cfg = apply_overrides(paper_config("ppo", "oscillation"), {
        "epochs": 2, "episodes_per_epoch": 3, "eval_every": 2, "eval_episodes": 2,
        "env.episode_s": 120, "minibatch_size": 6})  # fmt: skip
    with pytest.raises(DerbenchError, match="PPO splits its 3 episodes per epoch"):
        run.train(cfg, out_dir=tmp_path / "refused", progress=False, ray=RaySettings(workers=4))
    assert not (tmp_path / "refused").exists()
    trainer = run.make_trainer(cfg, run.feeder_env_factory(cfg), RaySettings(workers=2))
    assert isinstance(trainer.collector, RayEpisodeCollector) and trainer.collector.splits == [2, 1]
    trainer.collector.shutdown()
    run.train(cfg, out_dir=tmp_path / "run", progress=False,
              ray=RaySettings(workers=2, worker_cpus=0.5))
    with open(tmp_path / "run" / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["epoch"] for r in rows] == ["1", "2"] and float(rows[-1]["time/env_steps"]) == 2 * 3 * 4
    assert all(torch.isfinite(torch.tensor(float(r["train/reward"]))) for r in rows)
    assert "eval/reward" in rows[-1] and (tmp_path / "run" / "policy.pt").is_file()
