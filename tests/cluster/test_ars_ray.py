"""ARS on Ray, on a private loopback cluster: the same run bit for bit for every worker count,
and a worker killed mid-epoch replaced without changing the epoch (real IEEE 37 physics)."""

from __future__ import annotations

import os
import runpy
import signal
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

pytest.importorskip("ray")

from cluster._runs import results, same, tiny  # noqa: E402  (tests/ is on sys.path)

RECIPES = Path(__file__).resolve().parents[2] / "recipes"
from derbench.algos.population import PopulationCollector  # noqa: E402
from derbench.algos.run import ars_policy, feeder_env_factory, train  # noqa: E402
from derbench.cluster import RaySettings  # noqa: E402
from derbench.cluster.population import RayPopulationCollector, member_shares  # noqa: E402
from derbench.errors import DerbenchError  # noqa: E402


def test_member_shares_cover_the_population_in_order():
    assert member_shares(5, 2) == [range(0, 3), range(3, 5)]
    assert member_shares(4, 4) == [range(i, i + 1) for i in range(4)]
    with pytest.raises(DerbenchError, match="1 <= --workers <= 4"):
        member_shares(4, 5)


@pytest.mark.parametrize("task", ["oscillation"])
def test_every_worker_count_gives_the_single_process_run(ray_local, tmp_path, task):
    # The oscillation attack is a limit cycle: any difference in a row's last bit would grow
    # into another trajectory, so equal files mean equal bits all the way.
    cfg = tiny(task)
    train(cfg, out_dir=tmp_path / "local", progress=False)
    local = results(tmp_path / "local")
    assert len(local[0]) == 2 and "eval/reward" in local[0][-1]
    for k in (1, 3):  # 3: shares of 2, 1, 1 members, one +/- pair split across workers
        train(cfg, out_dir=tmp_path / f"k{k}", progress=False,
              ray=RaySettings(workers=k, worker_cpus=0.5))
        assert same(results(tmp_path / f"k{k}"), local), f"K={k} differs from the local run"
    # the written-out recipe, with its --ray / --workers, too
    argv = ["adam_ars.py", "--task", task, "--epochs", "2", "--eval-every", "2",
            "--eval-episodes", "2", "--out", str(tmp_path / "recipe"), "--ray", "local",
            "--workers", "2", "--worker-cpus", "0.5"]
    for field in ("directions=2", "top_directions=1", "env.episode_s=300", "env.attack_start_s=100"):
        argv += ["--set", field]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", argv)
        mp.setattr(sys, "path", list(sys.path))  # the recipe puts recipes/ on it
        with pytest.raises(SystemExit) as exit_:
            runpy.run_path(str(RECIPES / "adam_ars.py"), run_name="__main__")
    assert exit_.value.code == 0
    assert same(results(tmp_path / "recipe"), local), "the recipe on Ray differs from the local run"


@pytest.mark.slow  # ~40 s alone: two 2-epoch runs of 300 s episodes
def test_adaptive_noise_on_ray_gives_the_single_process_run(ray_local, tmp_path):
    """noise_adapt = "snes": the workers get each iteration's adapted nu (the collector's
    ``noise``), so K = 2 is the local run bit for bit, nu's column included."""
    cfg = tiny("oscillation", noise_adapt="snes", noise_lr=5.0)
    train(cfg, out_dir=tmp_path / "local", progress=False)
    local = results(tmp_path / "local")
    assert len({row["train/noise"] for row in local[0]}) == 2  # epoch 2 ran at an adapted nu
    train(cfg, out_dir=tmp_path / "k2", progress=False, ray=RaySettings(workers=2, worker_cpus=0.5))
    assert same(results(tmp_path / "k2"), local)


@pytest.mark.slow  # ~22 s; worker-count independence stays in the default run
def test_a_worker_killed_mid_epoch_is_replaced_and_the_epoch_is_unchanged(ray_local):
    import ray

    cfg = tiny("imbalance", directions=2)
    factory = feeder_env_factory(cfg)
    kwargs = dict(directions=2, noise=cfg.noise, max_steps=cfg.episode_steps, seed=3, iterations=1)
    local_env = factory((4,), seed=cfg.seed)
    policy = ars_policy(cfg, local_env)
    with torch.no_grad():  # a non-zero theta, so the directions matter
        for p in policy.net.parameters():
            p.copy_(torch.linspace(-0.5, 0.5, p.numel()).reshape(p.shape))
    want = PopulationCollector(env=local_env, policy=policy, **kwargs).next_batch()

    remote = RayPopulationCollector(env_factory=factory, workers=2, worker_cpus=0.5,
                                    policy=policy, **kwargs)
    try:
        victim = remote.pids[1]
        killer = threading.Timer(1.0, os.kill, (victim, signal.SIGKILL))  # while it rolls out
        killer.start()
        t0 = time.perf_counter()
        got = remote.next_batch()
        killer.join()
        assert time.perf_counter() - t0 > 1.0  # the kill landed inside the epoch
        replacement = ray.get(remote.workers[1].ready.remote())
        assert replacement != victim  # Ray restarted the actor, in a new process
        for key in ("r_plus", "r_minus", "returns", "deltas", ("states", "mean"),
                    ("states", "m2"), ("collector", "mask")):
            assert torch.equal(got[key], want[key]), key
    finally:
        remote.shutdown()


def test_too_many_workers_fail_before_any_work(tmp_path):
    with pytest.raises(DerbenchError, match=r"2N = 4 members.*--workers <= 4"):
        train(tiny(), out_dir=tmp_path / "run", progress=False, ray=RaySettings(workers=5))
    assert not (tmp_path / "run").exists()
