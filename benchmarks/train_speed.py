"""Training speed: one Adam-ARS epoch, time to mitigate the oscillation attack, PPO beside it.

    python benchmarks/train_speed.py                 # all three parts (~10 min on 2 cores)
    python benchmarks/train_speed.py --parts epoch   # only the epoch timings (~1 min)

Everything is measured in this one run, side by side, and reported as ratios next to the
load average (``os.getloadavg``), because absolute timings on a shared machine are noisy.

1. **epoch**: one Adam-ARS oscillation epoch (paper config: linear policy, 8 directions, so 16
   episodes of 700 s + 50 s warm-up as one batch) under several settings, measured round-robin
   (``--reps`` rounds, each setting once per round, after one warm-up epoch each): the OpenDSS
   backend with 1 torch thread (the reference; the ``derbench`` CLI's setting), the same with 2
   threads (torch's default on 2 cores, what the ``recipes/*.py`` scripts get), and the torch
   power-flow backend with 1 thread.
2. **mitigate**: Adam-ARS (paper config, seed 0, 1 thread, OpenDSS) trained on the oscillation
   task; every ``--eval-every`` epochs the policy is evaluated on the 8 evaluation scenarios
   (``evaluate(seed=1000)``) against no defence. Reports the first epoch (and the cumulative
   wall time of training alone, and with the evaluations) at which the attack-window VO is cut
   by >= 80 %, for both VO statistics (mean and max over the attack window, see
   docs/leaderboard.md).
3. **ppo**: PPO (paper config, seed 0) on the same task, evaluated the same way, until its
   evaluation reward reaches the reward Adam-ARS had when it first mitigated the attack (or
   ``--ppo-epochs``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from derbench.algos.config import apply_overrides, paper_config
from derbench.algos.run import feeder_env_factory, make_trainer
from derbench.evaluation import evaluate
from derbench.leaderboard import EVAL_SEED

CUT = 80.0


def load() -> str:
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def part_epoch(reps: int) -> dict:
    settings = [("opendss, 1 thread", "opendss", 1), ("opendss, 2 threads", "opendss", 2),
                ("torch backend, 1 thread", "torch", 1)]
    algos, times = {}, {}
    for name, backend, threads in settings:
        torch.set_num_threads(threads)
        try:
            cfg = paper_config("adam-ars", "oscillation", seed=0, backend=backend)
            algos[name] = make_trainer(cfg, feeder_env_factory(cfg))
            algos[name].step()  # warm-up epoch (first power flows, allocations)
            times[name] = []
        except Exception as err:  # noqa: BLE001 - a backend that is not available here
            print(f"  {name}: unavailable ({type(err).__name__}: {err})")
    load_start = load()
    for _ in range(reps):
        for name, _backend, threads in settings:
            if name not in algos:
                continue
            torch.set_num_threads(threads)
            t0 = time.perf_counter()
            algos[name].step()
            times[name].append(time.perf_counter() - t0)
    torch.set_num_threads(1)
    ref = statistics.median(times[settings[0][0]])
    out = {"load_start": load_start, "load_end": load(), "settings": {}}
    print(f"\n## epoch: one Adam-ARS oscillation epoch (16 episodes), {reps} rounds; "
          f"load avg {load_start} -> {out['load_end']}")
    print("| setting | median s | min s | median / reference |\n|---|---|---|---|")
    for name in times:
        med, lo = statistics.median(times[name]), min(times[name])
        out["settings"][name] = {"median_s": med, "min_s": lo, "all_s": times[name], "ratio": med / ref}
        print(f"| {name} | {med:.2f} | {lo:.2f} | {med / ref:.2f} |")
    return out


def _cuts(summary: dict, base: dict) -> dict:
    return {k: 100.0 * (1.0 - summary[k] / base[k]) for k in ("vo_attack_max", "vo_attack_mean")}


def part_mitigate(max_epochs: int, every: int, overrides: list[str]) -> dict:
    torch.set_num_threads(1)
    cfg = apply_overrides(paper_config("adam-ars", "oscillation", seed=0), overrides)
    base = evaluate(None, feeder="ieee37", task="oscillation", episodes=8, seed=EVAL_SEED).summary
    algo = make_trainer(cfg, feeder_env_factory(cfg))
    load_start = load()
    train_s = total_s = 0.0
    first: dict[str, dict] = {}
    history = []
    print(f"\n## mitigate: Adam-ARS oscillation ({', '.join(overrides) or 'paper config'}); "
          f"no defence: VO max {base['vo_attack_max']:.3f}, mean {base['vo_attack_mean']:.3f}, "
          f"reward {base['reward']:.1f}")
    for epoch in range(1, max_epochs + 1):
        t0 = time.perf_counter()
        algo.step()
        dt = time.perf_counter() - t0
        train_s += dt
        total_s += dt
        if epoch % every:
            continue
        t0 = time.perf_counter()
        s = evaluate(algo.policy_module(), feeder="ieee37", task="oscillation", episodes=8,
                     seed=EVAL_SEED).summary
        total_s += time.perf_counter() - t0
        cuts = _cuts(s, base)
        point = {"epoch": epoch, "train_s": train_s, "total_s": total_s, "reward": s["reward"], **cuts}
        history.append(point)
        print(f"  epoch {epoch:3d}: train {train_s:6.1f} s, with evaluations {total_s:6.1f} s, "
              f"reward {s['reward']:8.1f}, VO cut: max {cuts['vo_attack_max']:5.1f} %, "
              f"mean {cuts['vo_attack_mean']:5.1f} %", flush=True)
        for key in cuts:
            if key not in first and cuts[key] >= CUT:
                first[key] = point
        if len(first) == 2:
            break
    out = {"load_start": load_start, "load_end": load(), "baseline": base, "first": first,
           "history": history, "overrides": overrides}
    for key in ("vo_attack_mean", "vo_attack_max"):
        p = first.get(key)
        label = f"{CUT:.0f} % cut of VO {key.split('_')[-1]}"
        if p:
            print(f"  {label}: epoch {p['epoch']}, {p['train_s']:.0f} s training "
                  f"({p['total_s']:.0f} s with evaluations), reward {p['reward']:.1f}")
        else:
            best = max(h[key] for h in history) if history else float("nan")
            print(f"  {label}: not reached in {max_epochs} epochs (best {best:.1f} %)")
    print(f"  load avg {load_start} -> {out['load_end']}")
    return out


def part_ppo(level: float, max_epochs: int, every: int) -> dict:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = paper_config("ppo", "oscillation", seed=0)
    algo = make_trainer(cfg, feeder_env_factory(cfg))
    load_start = load()
    train_s = 0.0
    s0 = evaluate(algo.policy_module(), feeder="ieee37", task="oscillation", episodes=8, seed=EVAL_SEED).summary
    history = [{"epoch": 0, "train_s": 0.0, "reward": s0["reward"]}]
    reached = None
    print(f"\n## ppo: PPO oscillation until eval reward >= {level:.1f}; initial policy {s0['reward']:.1f}")
    for epoch in range(1, max_epochs + 1):
        t0 = time.perf_counter()
        algo.step()
        train_s += time.perf_counter() - t0
        if epoch % every:
            continue
        s = evaluate(algo.policy_module(), feeder="ieee37", task="oscillation", episodes=8,
                     seed=EVAL_SEED).summary
        history.append({"epoch": epoch, "train_s": train_s, "reward": s["reward"]})
        print(f"  epoch {epoch:3d}: train {train_s:6.1f} s, reward {s['reward']:8.1f}", flush=True)
        if s["reward"] >= level:
            reached = history[-1]
            break
    best = max(history, key=lambda h: h["reward"])
    if reached:
        print(f"  reached at epoch {reached['epoch']}, {reached['train_s']:.0f} s training")
    else:
        print(f"  not reached in {max_epochs} epochs ({train_s:.0f} s training); best reward "
              f"{best['reward']:.1f} at epoch {best['epoch']}")
    return {"load_start": load_start, "load_end": load(), "level": level, "reached": reached,
            "best": best, "history": history}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", nargs="+", default=["epoch", "mitigate", "ppo"],
                    choices=["epoch", "mitigate", "ppo"])
    ap.add_argument("--reps", type=int, default=5, help="rounds of the epoch timing")
    ap.add_argument("--max-epochs", type=int, default=80, help="Adam-ARS epochs at most")
    ap.add_argument("--eval-every", type=int, default=2)
    ap.add_argument("--ppo-epochs", type=int, default=150, help="PPO epochs at most")
    ap.add_argument("--ppo-eval-every", type=int, default=5)
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                    help="override an Adam-ARS config field in part 'mitigate'")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args()
    print(f"train_speed: {os.cpu_count()} cores, torch {torch.__version__}, load avg {load()}")
    results: dict = {}
    t0 = time.perf_counter()
    if "epoch" in args.parts:
        results["epoch"] = part_epoch(args.reps)
    if "mitigate" in args.parts:
        results["mitigate"] = part_mitigate(args.max_epochs, args.eval_every, args.overrides)
    if "ppo" in args.parts:
        first = results.get("mitigate", {}).get("first", {}).get("vo_attack_mean")
        if first is None:
            print("\n## ppo: skipped (no Adam-ARS reward level: run part 'mitigate' first and reach it)")
        else:
            results["ppo"] = part_ppo(first["reward"], args.ppo_epochs, args.ppo_eval_every)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s, load avg {load()}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
