"""Environment throughput on the OpenDSS backend, against a bare loop of OpenDSS solves.

For each feeder and batch size B it runs full episodes (reset with warm-up, then 24 zero-
offset decisions) of an oscillation attack, and times the same number of bare OpenDSS
solves on the same feeder (set every load's and PV's kW/kvar with the same batch setter,
solve, read the node voltages: the floor any OpenDSS-based env pays). It prints simulated
seconds per wall second, env steps per second, and the ratio env / bare loop.

    python benchmarks/env_throughput.py [--feeders ieee37 ieee123] [--batch 1 8 32] [--repeat 1]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from derbench import make_env
from derbench.envs.simulator import INIT_ITERATIONS
from derbench.grid.opendss import OpenDSSBackend


def env_run(feeder: str, batch: int) -> tuple[float, int, int]:
    env = make_env(feeder=feeder, task="oscillation", batch_size=(batch,), seed=0, attack_share=0.3)
    action = torch.zeros(batch, 3)
    t0 = time.perf_counter()
    td = env.reset()
    steps = 0
    while not td["done"].all():
        td = env.step(td.set("action", action))["next"]
        steps += 1
    wall = time.perf_counter() - t0
    cfg = env.cfg
    solves = batch * (INIT_ITERATIONS + cfg.warmup_s + cfg.episode_s)
    return wall, steps, solves


def bare_run(feeder_name: str, batch: int, seconds: int) -> float:
    env = make_env(feeder=feeder_name, task="none", batch_size=(1,), seed=0)
    feeder = env.feeder
    backend = OpenDSSBackend(feeder, batch, tolerance=env.cfg.tolerance)
    rng = np.random.default_rng(0)
    n_l, n_i = len(feeder.load_names), feeder.n_inverters
    kw = np.concatenate([feeder.load_kw, -0.8 * feeder.load_kw[feeder.inverter_load_index]])
    kvar = np.concatenate([feeder.load_kvar, np.zeros(n_i)])
    noise = 1.0 + 0.01 * rng.standard_normal((64, n_l + n_i))
    t0 = time.perf_counter()
    for k in range(seconds):
        for ctx in backend._contexts:
            v, _ = ctx.solve(kw * noise[k % 64], kvar)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--feeders", nargs="+", default=["ieee37", "ieee123"])
    ap.add_argument("--batch", nargs="+", type=int, default=[1, 8, 32])
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"{'feeder':<8} {'B':>4} {'sim s / wall s':>15} {'env steps / s':>14} "
          f"{'env wall s':>11} {'bare wall s':>12} {'env / bare':>11}")
    for feeder in args.feeders:
        for b in args.batch:
            wall, steps, solves = env_run(feeder, b)
            seconds = solves // b
            bare = bare_run(feeder, b, seconds)
            sim_s = b * 700 / wall
            print(f"{feeder:<8} {b:>4} {sim_s:>15.0f} {b * steps / wall:>14.1f} "
                  f"{wall:>11.2f} {bare:>12.2f} {wall / bare:>11.2f}")


if __name__ == "__main__":
    main()
