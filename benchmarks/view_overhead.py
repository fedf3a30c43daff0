"""The cost of ``derbench view`` over a plain evaluation of the same episodes.

For each case it times, interleaved over ``--repeat`` rounds (medians reported):

* ``evaluate``: :func:`derbench.evaluation.evaluate` of the same episodes (one batched env,
  its per-second trace kept in memory), the baseline;
* ``view``: :func:`derbench.viz.view_episodes` saving an .rrd with the full layout (time
  series + feeder map), as ``derbench view --save`` does;
* ``view --no-map``: the same without the feeder map.

Cases: one episode (``derbench view --policy none``) and two episodes on one scenario
(``--compare``: no defence twice, which costs what a policy comparison costs minus the
policy's forward passes). Env construction is outside the timings (both pay it once).
``logging`` is the time spent inside the per-second hook (buffering + ``send_columns``).

    python benchmarks/view_overhead.py [--feeder ieee37] [--repeat 3] [--episode-s 700]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from derbench.envs import make_env
from derbench.evaluation import evaluate
from derbench.viz.episode import EpisodeSpec, record_episodes
from derbench.viz.recording import open_recording


def time_evaluate(feeder: str, n: int, episode_s: int) -> float:
    env = make_env(feeder=feeder, task="imbalance", batch_size=(n,), seed=0, attack_share=0.3,
                   scenarios="eval", episode_s=episode_s)
    t0 = time.perf_counter()
    evaluate(None, env=env, episodes=n, seed=0)
    return time.perf_counter() - t0


def time_view(feeder: str, n: int, episode_s: int, *, with_map: bool, out: Path) -> tuple[float, float, int]:
    env = make_env(feeder=feeder, task="imbalance", batch_size=(n,), seed=0, attack_share=0.3,
                   scenarios="eval", episode_s=episode_s)
    t0 = time.perf_counter()
    rec = open_recording(save=out, verbose=False)
    traces = record_episodes(rec.stream, [EpisodeSpec(f"ep{k}", None) for k in range(n)], env=env, seed=0,
                             with_map=with_map)
    rec.close()
    wall = time.perf_counter() - t0
    return wall, traces[0].metrics["log_s"], out.stat().st_size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--feeder", default="ieee37")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--episode-s", type=int, default=700)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="view_overhead_"))
    print(f"feeder {args.feeder}, {args.episode_s} s episodes, medians of {args.repeat} interleaved rounds\n")
    print("| episodes | evaluate (s) | view (s) | overhead | of which logging (s) | view --no-map (s) | overhead | .rrd size |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n in (1, 2):
        ev, vw, logs, nm, size = [], [], [], [], 0
        for r in range(args.repeat):
            ev.append(time_evaluate(args.feeder, n, args.episode_s))
            wall, log_s, size = time_view(args.feeder, n, args.episode_s, with_map=True, out=tmp / f"m{n}_{r}.rrd")
            vw.append(wall)
            logs.append(log_s)
            nm.append(time_view(args.feeder, n, args.episode_s, with_map=False, out=tmp / f"n{n}_{r}.rrd")[0])
        e, v, w = statistics.median(ev), statistics.median(vw), statistics.median(nm)
        print(f"| {n} | {e:.2f} | {v:.2f} | {100 * (v / e - 1):+.0f} % | {statistics.median(logs):.2f} | "
              f"{w:.2f} | {100 * (w / e - 1):+.0f} % | {size / 1e6:.1f} MB |")


if __name__ == "__main__":
    main()
