"""The cost of ``derbench view`` over a plain evaluation of the same episodes.

Each case is timed end to end (env construction included, as the commands pay it), the
variants interleaved over ``--repeat`` rounds; the best round is reported (the machine is
shared: the minimum is the least disturbed measurement):

* ``evaluate``: :func:`derbench.evaluation.evaluate` of the episodes (one batched env), the
  baseline (``derbench evaluate --episodes N``);
* ``view``: :func:`derbench.viz.view_episodes` saving an .rrd with the full layout (time
  series + feeder map + blueprint), as ``derbench view --save`` does (a block every 4
  decisions when only a file is written);
* ``view, live blocks``: the same with a block every decision (30 s), what ``--spawn`` /
  ``--connect`` use;
* ``view --no-map``: the time series only.

Cases: one episode (``derbench view --policy none``) and two on one scenario (``--compare``).
``logging`` is the time spent in the per-second hook (buffering, colours, ``send_columns``).

    python benchmarks/view_overhead.py [--feeder ieee37] [--repeat 5] [--episode-s 700]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from derbench.evaluation import evaluate
from derbench.viz.view import view_episodes

COMMON = dict(task="imbalance", attack_share=0.3, seed=0, scenarios="eval")


def time_evaluate(feeder: str, n: int, episode_s: int) -> float:
    t0 = time.perf_counter()
    evaluate(None, feeder=feeder, episodes=n, episode_s=episode_s, **COMMON)
    return time.perf_counter() - t0


def time_view(feeder: str, n: int, episode_s: int, out: Path, **kw) -> tuple[float, float, int]:
    t0 = time.perf_counter()
    res = view_episodes([(f"ep{k}", None) for k in range(n)], feeder=feeder, save=out, verbose=False,
                        episode_s=episode_s, **COMMON, **kw)
    wall = time.perf_counter() - t0
    return wall, res.traces[0].metrics["log_s"], out.stat().st_size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--feeder", default="ieee37")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--episode-s", type=int, default=700)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="view_overhead_"))
    variants = {
        "view": dict(),
        "view, live blocks": dict(flush_every=30),
        "view --no-map": dict(with_map=False),
    }
    print(f"feeder {args.feeder}, {args.episode_s} s episodes, best of {args.repeat} interleaved rounds\n")
    print("| episodes | variant | wall (s) | vs evaluate | of which logging (s) | .rrd size |")
    print("|---:|---|---:|---:|---:|---:|")
    for n in (1, 2):
        base: list[float] = []
        runs: dict[str, list[tuple[float, float, int]]] = {k: [] for k in variants}
        for r in range(args.repeat):
            base.append(time_evaluate(args.feeder, n, args.episode_s))
            for name, kw in variants.items():
                runs[name].append(time_view(args.feeder, n, args.episode_s, tmp / f"{n}_{r}_{len(kw)}.rrd", **kw))
        e = min(base)
        print(f"| {n} | evaluate | {e:.2f} | | | |")
        for name, vals in runs.items():
            wall, log_s, size = min(vals)
            print(f"| {n} | {name} | {wall:.2f} | {100 * (wall / e - 1):+.0f} % | {log_s:.2f} | {size / 1e6:.1f} MB |")


if __name__ == "__main__":
    main()
