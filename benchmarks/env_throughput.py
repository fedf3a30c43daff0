"""Environment throughput on the OpenDSS backend, against a bare loop of OpenDSS solves.

For each feeder and batch size B it runs one full episode per row (reset with warm-up, then
24 zero-offset decisions) of a 30 % oscillation attack, recording every power flow's inputs;
then it replays exactly those solves in a bare loop (set every load's and PV's kW/kvar with
the same batch setter, solve, read the node voltages: the floor any OpenDSS-based env pays,
with the same iteration counts). It prints simulated seconds per wall second, env steps per
second, and the ratio env / bare loop.

    python benchmarks/env_throughput.py [--feeders ieee37 ieee123] [--batch 1 8 32] [--repeat 1]
"""

from __future__ import annotations

import argparse
import time

import torch

from derbench import make_env
from derbench.grid.opendss import OpenDSSBackend


def env_run(feeder: str, batch: int):
    """Wall time and steps of one episode per row, and the recorded power-flow inputs."""
    env = make_env(feeder=feeder, task="oscillation", batch_size=(batch,), seed=0, attack_share=0.3)
    backend = env.sim.backend
    calls = []
    solve = backend.solve

    def recording_solve(load_kw, load_kvar, inv_kw, inv_kvar, rows=None):
        calls.append((torch.cat([load_kw, inv_kw], -1).numpy().copy(),
                      torch.cat([load_kvar, inv_kvar], -1).numpy().copy(),
                      None if rows is None else rows.tolist()))
        return solve(load_kw, load_kvar, inv_kw, inv_kvar, rows)

    action = torch.zeros(batch, 3)
    backend.solve = recording_solve
    t_rec = time.perf_counter()
    td = env.reset()
    while not td["done"].all():
        td = env.step(td.set("action", action))["next"]
    t_rec = time.perf_counter() - t_rec
    backend.solve = solve  # timed run, without the recording's copies
    t0 = time.perf_counter()
    td = env.reset()
    steps = 0
    while not td["done"].all():
        td = env.step(td.set("action", action))["next"]
        steps += 1
    wall = time.perf_counter() - t0
    return wall, steps, calls, backend


def bare_run(backend: OpenDSSBackend, calls) -> float:
    """The recorded solves again, straight through the OpenDSS contexts."""
    t0 = time.perf_counter()
    for kw, kvar, rows in calls:
        for r in range(backend.n) if rows is None else rows:
            backend._contexts[r].solve(kw[r], kvar[r])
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
            wall, steps, calls, backend = env_run(feeder, b)
            bare = bare_run(backend, calls)
            sim_s = b * 700 / wall
            print(f"{feeder:<8} {b:>4} {sim_s:>15.0f} {b * steps / wall:>14.1f} "
                  f"{wall:>11.2f} {bare:>12.2f} {wall / bare:>11.2f}")


if __name__ == "__main__":
    main()
