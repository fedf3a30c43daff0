"""Scale-out on Ray: one Adam-ARS epoch in-process, on Ray with K=1 and K=2, and a model to K=64.

    python benchmarks/scale_out.py                      # IEEE 123 and IEEE 8500 (~10 min, 2 cores)
    python benchmarks/scale_out.py --feeders ieee123 --reps 2

Per feeder (paper Adam-ARS oscillation config with a small budget: ``--directions`` N, short
episodes), measured side by side in one run: round-robin (``--reps`` rounds, each setting one epoch
per round, all on the same iteration), after one warm-up epoch each:

* **epoch time** in-process (:class:`~derbench.algos.population.PopulationCollector`, the
  ``2N`` rows in one batched env) and on a private loopback Ray cluster with ``K = 1`` and
  ``K = 2`` workers (:class:`~derbench.cluster.population.RayPopulationCollector`);
* **Ray's overhead at K=1**: Ray epoch / in-process epoch - 1 (target <= 10 % on IEEE 123);
* **bytes per epoch**: the pickled calls sent and results received (``bytes_sent`` /
  ``bytes_received``): seeds, scalars and the policy's parameters out; per-row returns, steps,
  masks and the normaliser's partial statistics back;
* **a measured model** for ``K`` up to 64 workers over a population of ``--model-members`` (64)
  members: a worker's time for ``m`` members is the least-squares line ``a + b m`` through
  in-process epochs of ``m = 2, 4, 8, .., 2N`` members (one batched env of ``m`` rows: what a
  worker runs), and the per-epoch communication ``c(K) = wall - max(worker_s)`` (the workers'
  own times subtracted) grows by what the second worker added, ``c(K) = c(1) + (K - 1)
  max(0, c(2) - c(1))``. The model is
  ``T(K) = a + b ceil(M / K) + c(K)``: each worker on a CPU of its own, as on a cluster (on
  these 2 cores, K=2 workers take both cores, beside Ray's own processes).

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

# small budgets per feeder: directions N, episode seconds (attack from a third of it), warm-up
BUDGETS = {"ieee37": (8, 300, 20), "ieee123": (8, 300, 20), "ieee8500": (4, 60, 10)}


def config(feeder: str, directions: int, backend: str):
    _, episode_s, warmup_s = BUDGETS[feeder]
    cfg = paper_config("adam-ars", "oscillation", feeder=feeder, backend=backend)
    return apply_overrides(cfg, {
        "directions": directions, "top_directions": max(1, directions // 2), "eval_every": 0,
        "env.episode_s": episode_s, "env.attack_start_s": episode_s // 3,
        "env.warmup_s": warmup_s, "epochs": 10_000,
    })


def round_robin(collectors: dict, reps: int) -> dict[str, dict]:
    """``reps`` rounds, each collector one epoch per round (the same iteration, so the same
    scenarios and work for all), after one warm-up epoch each: wall seconds, the workers' own
    seconds (Ray) and the bytes of the last epoch, per collector."""
    for collector in collectors.values():
        collector.next_batch()  # warm-up: first-call costs (OpenDSS, torch dispatch caches)
    out = {name: {"wall": [], "worker": [], "bytes": (0, 0)} for name in collectors}
    for _ in range(reps):
        for name, collector in collectors.items():
            t0 = time.perf_counter()
            collector.next_batch()
            out[name]["wall"].append(time.perf_counter() - t0)
            out[name]["worker"].append(max(getattr(collector, "worker_s", None) or [0.0]))
            out[name]["bytes"] = (getattr(collector, "bytes_sent", 0), getattr(collector, "bytes_received", 0))
    return out


def fit(xs: list[float], ys: list[float]) -> tuple[float, float]:
    """Least-squares line ``y = a + b x``."""
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    b = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    return my - b * mx, b


def bench_feeder(feeder: str, args) -> dict:
    directions = args.directions or BUDGETS[feeder][0]
    cfg = config(feeder, directions, args.backend)
    factory = feeder_env_factory(cfg)
    out = {"feeder": feeder, "members": 2 * cfg.directions, "episode_s": BUDGETS[feeder][1],
           "steps": cfg.episode_steps, "share": {}}

    def common(n: int) -> dict:
        return dict(directions=n, noise=cfg.noise, max_steps=cfg.episode_steps, seed=cfg.seed,
                    iterations=10_000)

    def local(n: int):
        env = factory((2 * n,), seed=cfg.seed)
        policy = ars_policy(cfg, env)
        with torch.no_grad():  # a non-zero policy, so the inverters act
            for p in policy.net.parameters():
                p.copy_(torch.linspace(-0.2, 0.2, p.numel()).reshape(p.shape))
        return env, PopulationCollector(env=env, policy=policy, **common(n))

    # in-process and Ray K = 1, 2 over the same population, round-robin
    env, collectors = local(cfg.directions)
    policy = collectors.policy
    collectors = {"local": collectors}
    for k in (1, 2):
        collectors[f"ray{k}"] = RayPopulationCollector(
            env_factory=factory, workers=k, policy=policy, **common(cfg.directions))
    try:
        times = round_robin(collectors, args.reps)
    finally:
        for name in ("ray1", "ray2"):
            collectors[name].shutdown()
        env.close()
    out["local"] = times["local"]["wall"]
    for k in (1, 2):
        t = times[f"ray{k}"]
        out[f"ray{k}"], out[f"ray{k}_worker"], out[f"ray{k}_bytes"] = t["wall"], t["worker"], t["bytes"]
        out[f"ray{k}_comm"] = [w - x for w, x in zip(t["wall"], t["worker"])]

    # a worker's time for m members: in-process epochs of smaller populations, for the model
    out["share"][out["members"]] = statistics.median(out["local"])
    for n in (1, 2, 4):
        if n < cfg.directions:
            env, collector = local(n)
            out["share"][2 * n] = statistics.median(round_robin({"m": collector}, args.reps)["m"]["wall"])
            env.close()
    return out


def model(res: dict, members: int, ks: list[int]) -> list[tuple[int, float]]:
    """``T(K) = a + b ceil(M / K) + c(K)``: the in-process share times' line, and the
    communication ``c(K) = c(1) + (K - 1) max(0, c(2) - c(1))`` measured at K = 1, 2."""
    med = statistics.median
    a, b = fit(list(res["share"]), list(res["share"].values()))
    c1, c2 = med(res["ray1_comm"]), med(res["ray2_comm"])
    per_worker = max(0.0, c2 - c1)  # a measured decrease is noise: no worker makes it cheaper
    return [(k, a + b * math.ceil(members / k) + c1 + per_worker * (k - 1)) for k in ks if k <= members]


def report(results: list[dict], args) -> None:
    med = statistics.median
    print(f"\nAdam-ARS oscillation epoch (2N members, one episode each), "
          f"backend {args.backend}, median of {args.reps}; load {_load()}\n")
    print("| feeder | members | episode | in-process | Ray K=1 | Ray K=2 | overhead K=1 | K=2 speed-up "
          "| comm K=1 / K=2 | bytes sent / received per epoch (K=1, K=2) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        loc, r1, r2 = med(r["local"]), med(r["ray1"]), med(r["ray2"])
        print(f"| {r['feeder']} | {r['members']} | {r['episode_s']} s, {r['steps']} steps | {loc:.2f} s | {r1:.2f} s "
              f"| {r2:.2f} s | {100 * (r1 / loc - 1):+.1f} % | {loc / r2:.2f}x "
              f"| {med(r['ray1_comm']) * 1e3:.0f} / {med(r['ray2_comm']) * 1e3:.0f} ms "
              f"| {_kb(r['ray1_bytes'])}, {_kb(r['ray2_bytes'])} |")
    print("\nIn-process epoch time per share of the population (members: seconds), the model's "
          "worker time a + b m:\n")
    for r in results:
        a, b = fit(list(r["share"]), list(r["share"].values()))
        shares = ", ".join(f"{m}: {t:.2f} s" for m, t in sorted(r["share"].items()))
        print(f"- {r['feeder']}: {shares}; a = {a:.3f} s, b = {b * 1e3:.1f} ms per member; "
              f"worker's own time at K=1 {med(r['ray1_worker']):.2f} s, at K=2 {med(r['ray2_worker']):.2f} s")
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
    parser.add_argument("--directions", type=int, default=None,
                        help="N: 2N members per epoch (default per feeder: BUDGETS)")
    parser.add_argument("--reps", type=int, default=3, help="timed epochs per setting")
    parser.add_argument("--backend", default="opendss", choices=["opendss", "torch"])
    parser.add_argument("--model-members", type=int, default=64,
                        help="population M of the modelled epoch (32 directions: 64)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = []
    with connect(RaySettings(workers=3)):  # K=1 and K=2 side by side
        for feeder in args.feeders:
            t0 = time.perf_counter()
            results.append(bench_feeder(feeder, args))
            print(f"{feeder}: {time.perf_counter() - t0:.0f} s", flush=True)
    report(results, args)


if __name__ == "__main__":
    main()
