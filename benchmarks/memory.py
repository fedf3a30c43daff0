"""Resident memory per env built and dropped, per engine (issue 26: it must stay flat).

    python benchmarks/memory.py                            # ieee13, every engine, 50 builds
    python benchmarks/memory.py --feeders ieee13 ieee37 --builds 30 --batch 4
    python benchmarks/memory.py --cells 20                 # + tiny training runs in one process

Each row builds ``--builds`` envs (``derbench.make_env``, ``--batch`` rows, one reset), drops
each (``close``, ``gc.collect()``) and reads the process's RSS after every build; "MiB / env"
is the growth from build 10 to the last, per build (<= 1 MiB is the bar; before the fix
OpenDSS envs kept their DSS contexts, ~9 MiB each). ``--cells N`` also trains N one-epoch
Adam-ARS runs (``derbench.algos.run.train``, 2 directions, IEEE 13) one after another in one
process, as a leaderboard's cells run, and reports the growth per run from run 5 on.
"""

from __future__ import annotations

import argparse
import gc
import os
import tempfile
import time
from pathlib import Path

import torch

import derbench
from derbench.envs.engine import ENGINES, compiled_available

FIRST = 10  # builds before this one warm the allocator and the caches up


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def growth_per_build(rss: list[float], first: int) -> float:
    first = min(first, len(rss) - 2)
    return (rss[-1] - rss[first - 1]) / (len(rss) - first)


def env_builds(engine: str, feeder: str, builds: int, batch: int) -> list[float]:
    rss = []
    for _ in range(builds):
        env = derbench.make_env(feeder=feeder, task="imbalance", batch_size=(batch,), seed=0,
                                backend=engine)
        env.reset()
        env.close()
        del env
        gc.collect()
        rss.append(rss_mib())
    return rss


def training_cells(cells: int) -> list[float]:
    from derbench.algos.config import paper_config
    from derbench.algos.run import train

    cfg = paper_config("adam-ars", "imbalance", feeder="ieee13", epochs=1, directions=2, top_directions=2,
                       eval_episodes=2, env={"episode_s": 90}, backend="auto")
    rss = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(cells):
            train(cfg, out_dir=Path(tmp) / f"cell{k}", progress=False)
            gc.collect()
            rss.append(rss_mib())
    return rss


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--feeders", nargs="+", default=["ieee13"])
    p.add_argument("--engines", nargs="+", default=list(ENGINES), choices=ENGINES)
    p.add_argument("--builds", type=int, default=50)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--cells", type=int, default=0, help="training runs in one process (0: none)")
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"| engine | feeder | batch | builds | RSS at build {FIRST} (MiB) | RSS at the last (MiB) "
          "| MiB / env | s / build |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for feeder in args.feeders:
        for engine in args.engines:
            if engine == "compiled" and not compiled_available()[0]:
                print(f"| {engine} | {feeder} | | | | | (not available: {compiled_available()[1]}) | |")
                continue
            start = time.perf_counter()
            rss = env_builds(engine, feeder, args.builds, args.batch)
            per = (time.perf_counter() - start) / args.builds
            first = min(FIRST, len(rss) - 1)
            print(f"| {engine} | {feeder} | {args.batch} | {args.builds} | {rss[first - 1]:.0f} | "
                  f"{rss[-1]:.0f} | {growth_per_build(rss, FIRST):.2f} | {per:.2f} |", flush=True)
    if args.cells:
        rss = training_cells(args.cells)
        print(f"\n{args.cells} one-epoch training runs in one process: RSS {rss[0]:.0f} -> "
              f"{rss[-1]:.0f} MiB, {growth_per_build(rss, 5):.2f} MiB per run from run 5 on")


if __name__ == "__main__":
    main()
