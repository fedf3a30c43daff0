"""Measure the paper's claims over seeds and unseen scenarios (issue 8). A benchmark, not a test.

    python recipes/claims.py run --out runs/claims --algo adam-ars --task imbalance \\
        --seeds 100-109 --epochs 100 --backend torch        # one job; rerun resumes it
    python recipes/claims.py report --out runs/claims       # claims.md / .json, leaderboard.md

``run`` trains one (configuration, algorithm, task) on each seed with
``derbench.leaderboard.train_and_evaluate``: the paper's hyperparameters (``--preset paper``)
or derbench's configuration (``--preset derbench``, ``recipes/configs/derbench.toml``), the
deterministic policy evaluated every ``--eval-every`` epochs on the 8 evaluation scenarios,
then the final policy on the evaluation set, the same at a 30 % share and the generalisation
suite (16 fresh training-like scenarios at 25 / 35 / 45 %, seeds never drawn in training).
Seeds 100 and up were never used while the model or the configurations were tuned.

``report`` reads every finished run under ``OUT/runs`` and writes, per claim, the measured
numbers and whether the target is met (``claims.md``, ``claims.json``), plus the leaderboard
table of all runs (``leaderboard.md``, ``leaderboard.csv``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import torch

from derbench.files import write_json_atomic
from derbench.leaderboard import (
    EVAL_SEED,
    Budget,
    RunRecord,
    budget_config,
    format_markdown,
    no_defense,
    summarize,
    train_and_evaluate,
    write_csv,
)


def parse_seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


def run(args) -> None:
    budget = Budget("claims", epochs={args.algo: args.epochs}, eval_every=args.eval_every)
    for seed in parse_seeds(args.seeds):
        cfg = budget_config(args.algo, args.task, budget, seed=seed, backend=args.backend,
                            preset=args.preset)
        out = args.out / "runs" / f"{args.preset}_{args.algo}_{args.task}_s{seed}"
        rec = train_and_evaluate(cfg, out_dir=out, eval_seed=EVAL_SEED)
        print(f"{args.preset} {args.algo} {args.task} seed {seed}: eval reward "
              f"{rec.initial['reward']:.1f} -> {rec.final_reward:.1f}, 95 % at epoch "
              f"{rec.convergence()[0]}, {rec.train_wall_s:.0f} s", flush=True)


def _records(out: Path) -> dict[tuple[str, str, str], list[RunRecord]]:
    groups: dict[tuple[str, str, str], list[RunRecord]] = {}
    for path in sorted((out / "runs").glob("*/record.json")):
        preset = path.parent.name.split("_", 1)[0]
        rec = RunRecord.from_json(json.loads(path.read_text()))
        groups.setdefault((preset, rec.algo, rec.task), []).append(rec)
    return groups


def _cut(policy: float, base: float) -> float:
    return 100.0 * (1.0 - policy / base)


def _ms(values: list[float]) -> str:
    if not values:
        return "—"
    return f"{statistics.fmean(values):.3g} ± {statistics.pstdev(values):.2g}" if len(values) > 1 else f"{values[0]:.3g}"


def report(args) -> None:
    groups = _records(args.out)
    backend = next(iter(groups.values()))[0].config["backend"] if groups else "opendss"
    base = {task: no_defense("ieee37", task, eval_seed=EVAL_SEED, backend=backend)
            for task in sorted({k[2] for k in groups})}
    claims: dict = {"backend": backend, "no_defense": base, "groups": {}}
    lines = [f"Backend `{backend}`; seeds and epochs per group as listed. Cuts are against no "
             "defence on the same episodes.", ""]
    for (preset, algo, task), recs in sorted(groups.items()):
        b, s30, gen = base[task], base[task]["suites"]["share30"], base[task]["suites"]["generalisation"]
        g = {
            "seeds": [r.seed for r in recs], "epochs": max(r.epochs for r in recs),
            "final_reward": [r.final_reward for r in recs],
            "epochs_to_95": [r.convergence()[0] for r in recs],
            "vi_steady_max_30": [r.suites["share30"]["vi_steady_max"] for r in recs],
            "vo_steady_max_cut": [_cut(r.final["vo_steady_max"], b["vo_steady_max"]) for r in recs],
            "vo_attack_mean_cut": [_cut(r.final["vo_attack_mean"], b["vo_attack_mean"]) for r in recs],
            "vi_attack_mean_cut_30": [_cut(r.suites["share30"]["vi_attack_mean"], s30["vi_attack_mean"]) for r in recs],
            "gen_vo_mean_cut": [_cut(r.suites["generalisation"]["vo_attack_mean"], gen["vo_attack_mean"]) for r in recs],
            "gen_vi_mean_cut": [_cut(r.suites["generalisation"]["vi_attack_mean"], gen["vi_attack_mean"]) for r in recs],
            "train_wall_s": [r.train_wall_s for r in recs],
        }
        claims["groups"][f"{preset}/{algo}/{task}"] = g
        conv = [e for e in g["epochs_to_95"] if e is not None]
        lines += [
            f"## {preset} / {algo} / {task} ({len(recs)} seeds, {g['epochs']} epochs)", "",
            f"- final eval reward: {_ms(g['final_reward'])} (no defence {b['reward']:.1f})",
            f"- epochs to 95 % of the final improvement: {g['epochs_to_95']} (mean {_ms(conv)})",
            f"- steady-state worst VI at 30 %: {[round(100 * v, 2) for v in g['vi_steady_max_30']]} % "
            f"(no defence {100 * s30['vi_steady_max']:.2f} %); below 1 %: "
            f"{sum(v < 0.01 for v in g['vi_steady_max_30'])} of {len(recs)}",
            f"- VO cut, evaluation set: steady-state max {_ms(g['vo_steady_max_cut'])} %, "
            f"attack-window mean {_ms(g['vo_attack_mean_cut'])} %",
            f"- VI attack-window mean cut at 30 %: {_ms(g['vi_attack_mean_cut_30'])} %",
            f"- generalisation (25/35/45 %, fresh scenarios): VO mean cut {_ms(g['gen_vo_mean_cut'])} % "
            f"(min {min(g['gen_vo_mean_cut']):.0f}), VI mean cut {_ms(g['gen_vi_mean_cut'])} % "
            f"(min {min(g['gen_vi_mean_cut']):.0f})",
            f"- train wall: {_ms(g['train_wall_s'])} s", "",
        ]
    write_json_atomic(args.out / "claims.json", claims)
    (args.out / "claims.md").write_text("\n".join(lines))
    print("\n".join(lines))
    records = [r for recs in groups.values() for r in recs]
    for preset in sorted({k[0] for k in groups}):
        recs = [r for (p, _, _), rs in groups.items() if p == preset for r in rs]
        rows = summarize(recs, base)
        meta = {"configuration": preset, "backend": backend,
                "seeds": ", ".join(sorted({str(r.seed) for r in recs}, key=int))}
        (args.out / f"leaderboard_{preset}.md").write_text(format_markdown(rows, meta=meta))
        write_csv(rows, args.out / f"leaderboard_{preset}.csv")
    print(f"{len(records)} runs")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="train one (preset, algorithm, task) on each seed")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--preset", choices=("paper", "derbench"), default="paper")
    r.add_argument("--algo", choices=("adam-ars", "ars", "ppo"), required=True)
    r.add_argument("--task", choices=("oscillation", "imbalance"), required=True)
    r.add_argument("--seeds", default="100-109", help="e.g. 100-109 or 100,103")
    r.add_argument("--epochs", type=int, required=True)
    r.add_argument("--eval-every", type=int, default=5)
    r.add_argument("--backend", choices=("opendss", "torch"), default="torch")
    p = sub.add_parser("report", help="claims.md / claims.json / leaderboard_<preset>.md from OUT/runs")
    p.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    run(args) if args.cmd == "run" else report(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
