"""Scale-out on Ray: one Adam-ARS epoch in-process, on Ray with K=1 and K=2, and a model to K=64.

    python benchmarks/scale_out.py                      # IEEE 123 and IEEE 8500 (~10 min, 2 cores)
    python benchmarks/scale_out.py --feeders ieee123 --reps 2

Per feeder (paper Adam-ARS oscillation config with a small budget: ``--directions`` N, short
episodes), measured side by side in one run, each setting after one warm-up epoch:

* **epoch time** in-process (:class:`~derbench.algos.population.PopulationCollector`, the
  ``2N`` rows in one batched env) and on a private loopback Ray cluster with ``K = 1`` and
  ``K = 2`` workers (:class:`~derbench.cluster.population.RayPopulationCollector`);
* **Ray's overhead at K=1**: Ray epoch / in-process epoch - 1 (target <= 10 % on IEEE 123);
* **bytes per epoch**: the pickled calls sent and results received (``bytes_sent`` /
  ``bytes_received``): seeds, scalars and the policy's parameters out; per-row returns, steps,
  masks and the normaliser's partial statistics back;
* **a measured model** for ``K`` up to 64 workers over a population of ``--model-members``
  members: a worker's time for ``m`` members is the line ``a + b m`` through the workers' own
  measured times (``worker_s``: ``2N`` members at K=1, ``N`` at K=2), and the per-epoch
  communication ``c(K) = wall - max(worker_s)`` is the line through K=1 and K=2. The model is
  ``T(K) = a + b ceil(M / K) + c(K)``: workers on machines of their own, as on a cluster (on
  these 2 cores, K=2 already shares the CPUs with the learner).

The numbers are for docs/performance.md; nothing here asserts a speed.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import torch

from derbench.algos.config import apply_overrides, paper_config
from derbench.algos.population import PopulationCollector
from derbench.algos.run import ars_policy, feeder_env_factory
from derbench.cluster import RaySettings, connect
from derbench.cluster.population import RayPopulationCollector

# episode seconds (attack from a third of it) and warm-up per feeder: small budgets
BUDGETS = {"ieee37": (300, 20), "ieee123": (300, 20), "ieee8500": (30, 10)}


def config(feeder: str, directions: int, backend: str):
    episode_s, warmup_s = BUDGETS[feeder]
    cfg = paper_config("adam-ars", "oscillation", feeder=feeder, backend=backend)
    return apply_overrides(cfg, {
        "directions": directions, "top_directions": max(1, directions // 2), "eval_every": 0,
        "env.episode_s": episode_s, "env.attack_start_s": episode_s // 3,
        "env.warmup_s": warmup_s, "epochs": 10_000,
    })


def timed_epochs(collector, reps: int) -> tuple[list[float], list[list[float]], int, int]:
    """Wall seconds of ``reps`` epochs after one warm-up, the workers' own seconds (Ray), and
    the bytes of the last epoch."""
    collector.next_batch()  # warm-up: first-call costs (OpenDSS compile, torch dispatch caches)
    walls, workers = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        collector.next_batch()
        walls.append(time.perf_counter() - t0)
        workers.append(list(getattr(collector, "worker_s", [])))
    return walls, workers, getattr(collector, "bytes_sent", 0), getattr(collector, "bytes_received", 0)


def line(x0: float, y0: float, x1: float, y1: float) -> tuple[float, float]:
    b = (y1 - y0) / (x1 - x0)
    return y0 - b * x0, b


def bench_feeder(feeder: str, args) -> dict:
    cfg = config(feeder, args.directions, args.backend)
    factory = feeder_env_factory(cfg)
    common = dict(directions=cfg.directions, noise=cfg.noise, max_steps=cfg.episode_steps,
                  seed=cfg.seed, iterations=10_000)
    members = 2 * cfg.directions
    out = {"feeder": feeder, "members": members, "episode_s": BUDGETS[feeder][0],
           "steps": cfg.episode_steps}

    env = factory((members,), seed=cfg.seed)
    policy = ars_policy(cfg, env)
    with torch.no_grad():  # a non-zero policy, so the inverters act
        for p in policy.net.parameters():
            p.copy_(torch.linspace(-0.2, 0.2, p.numel()).reshape(p.shape))
    local = PopulationCollector(env=env, policy=policy, **common)
    out["local"], _, _, _ = timed_epochs(local, args.reps)
    env.close()

    for k in (1, 2):
        remote = RayPopulationCollector(env_factory=factory, workers=k, policy=policy, **common)
        try:
            walls, workers, sent, received = timed_epochs(remote, args.reps)
        finally:
            remote.shutdown()
        out[f"ray{k}"] = walls
        out[f"ray{k}_worker"] = [max(w) for w in workers]
        out[f"ray{k}_comm"] = [wall - max(w) for wall, w in zip(walls, workers)]
        out[f"ray{k}_bytes"] = (sent, received)
    return out


def model(res: dict, members: int, ks: list[int]) -> list[tuple[int, float]]:
    med = statistics.median
    n = res["members"]
    a, b = line(n, med(res["ray1_worker"]), n / 2, med(res["ray2_worker"]))
    c0, c1 = line(1, med(res["ray1_comm"]), 2, med(res["ray2_comm"]))
    return [(k, a + b * math.ceil(members / k) + max(0.0, c0 + c1 * k)) for k in ks if k <= members]


def report(results: list[dict], args) -> None:
    med = statistics.median
    print(f"\nAdam-ARS oscillation epoch (N = {args.directions}, 2N members, one episode each), "
          f"backend {args.backend}, median of {args.reps}; load {_load()}\n")
    print("| feeder | episode | in-process | Ray K=1 | Ray K=2 | overhead K=1 | K=2 speed-up "
          "| comm K=1 / K=2 | bytes sent / received per epoch (K=1, K=2) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        loc, r1, r2 = med(r["local"]), med(r["ray1"]), med(r["ray2"])
        print(f"| {r['feeder']} | {r['episode_s']} s, {r['steps']} steps | {loc:.2f} s | {r1:.2f} s "
              f"| {r2:.2f} s | {100 * (r1 / loc - 1):+.1f} % | {loc / r2:.2f}x "
              f"| {med(r['ray1_comm']) * 1e3:.0f} / {med(r['ray2_comm']) * 1e3:.0f} ms "
              f"| {_kb(r['ray1_bytes'])}, {_kb(r['ray2_bytes'])} |")
    ks = [1, 2, 4, 8, 16, 32, 64]
    print(f"\nModelled epoch time for {args.model_members} members (T(K) = a + b ceil(M/K) + c(K), "
          "workers on their own CPUs):\n")
    print("| feeder | " + " | ".join(f"K={k}" for k in ks) + " |")
    print("|---|" + "---|" * len(ks))
    for r in results:
        times = dict(model(r, args.model_members, ks))
        print(f"| {r['feeder']} | " + " | ".join(
            f"{times[k]:.2f} s ({times[1] / times[k]:.1f}x)" if k in times else "-" for k in ks) + " |")


def _kb(pair: tuple[int, int]) -> str:
    return f"{pair[0] / 1e3:.1f} / {pair[1] / 1e3:.1f} kB"


def _load() -> str:
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--feeders", nargs="+", default=["ieee123", "ieee8500"], choices=sorted(BUDGETS))
    parser.add_argument("--directions", type=int, default=2, help="N: 2N members per epoch")
    parser.add_argument("--reps", type=int, default=3, help="timed epochs per setting")
    parser.add_argument("--backend", default="opendss", choices=["opendss", "torch"])
    parser.add_argument("--model-members", type=int, default=64,
                        help="population M of the modelled epoch (the paper's 32 directions: 64)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = []
    with connect(RaySettings(workers=2)):
        for feeder in args.feeders:
            t0 = time.perf_counter()
            results.append(bench_feeder(feeder, args))
            print(f"{feeder}: {time.perf_counter() - t0:.0f} s", flush=True)
    report(results, args)


if __name__ == "__main__":
    main()
