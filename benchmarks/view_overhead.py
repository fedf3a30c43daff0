"""The cost of ``derbench view`` over a plain evaluation of the same episodes.

Each case is timed end to end (env construction included, as the commands pay it), the
variants interleaved over ``--repeat`` rounds, the best round reported. The overhead is
computed on the process's CPU time (all threads, so rerun's encoder and file writer count),
which other processes on a shared machine disturb far less than wall time; wall time is
listed too.

* ``evaluate``: :func:`derbench.evaluation.evaluate` of the episodes (one batched env), the
  baseline (``derbench evaluate --episodes N``);
* ``view``: :func:`derbench.viz.view_episodes` saving an .rrd with the full layout (time
  series + feeder map + blueprint), as ``derbench view --save`` does (a block every 4
  decisions when only a file is written);
* ``view, live blocks``: the same with a block every decision (30 s), what ``--spawn`` /
  ``--connect`` use;
* ``view --no-map``: the time series only.

Cases: one episode (``derbench view --policy none``) and two on one scenario (``--compare``).
The hook column is the time spent in the per-second hook (buffering, colours,
``send_columns``). torch runs single-threaded, as in the CLI (``DERBENCH_THREADS``).

    python benchmarks/view_overhead.py [--feeder ieee37] [--repeat 5] [--episode-s 700]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch

from derbench.evaluation import evaluate
from derbench.viz.view import view_episodes

COMMON = dict(task="imbalance", attack_share=0.3, seed=0, scenarios="eval")


def time_evaluate(feeder: str, n: int, episode_s: int) -> tuple[float, float]:
    c0, t0 = time.process_time(), time.perf_counter()
    evaluate(None, feeder=feeder, episodes=n, episode_s=episode_s, **COMMON)
    return time.process_time() - c0, time.perf_counter() - t0


def time_view(feeder: str, n: int, episode_s: int, out: Path, **kw) -> tuple[float, float, float, int]:
    c0, t0 = time.process_time(), time.perf_counter()
    res = view_episodes([(f"ep{k}", None) for k in range(n)], feeder=feeder, save=out, verbose=False,
                        episode_s=episode_s, **COMMON, **kw)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    return cpu, wall, res.traces[0].metrics["log_s"], out.stat().st_size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--feeder", default="ieee37")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--episode-s", type=int, default=700)
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("DERBENCH_THREADS", "1")))  # as the CLI does
    tmp = Path(tempfile.mkdtemp(prefix="view_overhead_"))
    variants = {
        "view": dict(),
        "view, live blocks": dict(flush_every=30),
        "view --no-map": dict(with_map=False),
    }
    print(f"feeder {args.feeder}, {args.episode_s} s episodes, best of {args.repeat} interleaved rounds\n")
    print("| episodes | variant | CPU (s) | vs evaluate | wall (s) | in the logging hook (s) | .rrd size |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    for n in (1, 2):
        base: list[tuple[float, float]] = []
        runs: dict[str, list[tuple[float, float, float, int]]] = {k: [] for k in variants}
        for r in range(args.repeat):
            base.append(time_evaluate(args.feeder, n, args.episode_s))
            for k, (name, kw) in enumerate(variants.items()):
                runs[name].append(time_view(args.feeder, n, args.episode_s, tmp / f"{n}_{r}_{k}.rrd", **kw))
        e_cpu, e_wall = min(base)
        print(f"| {n} | evaluate | {e_cpu:.2f} | | {e_wall:.2f} | | |")
        for name, vals in runs.items():
            cpu, wall, log_s, size = min(vals)
            print(f"| {n} | {name} | {cpu:.2f} | {100 * (cpu / e_cpu - 1):+.0f} % | {wall:.2f} | {log_s:.2f} | "
                  f"{size / 1e6:.1f} MB |")

if __name__ == "__main__":
    main()
