"""Central vs deployed (issue 13): the same policies on the same scenarios, run as one central
agent and as one copy per inverter on its nearest three-phase node (``deploy="local"``).
A benchmark, not a test.

    python recipes/deployed.py --runs runs/a runs/b ... --out deployed.json [--seed 1000] [--backend torch]

Each run folder holds a trained ``policy.pt`` and its ``config.toml``. Each policy is evaluated
on the fixed evaluation set (8 episodes of scenario seeds ``8 seed .. 8 seed + 7``, the
leaderboard's final evaluation), centrally and deployed, next to no defence on the same
episodes. The run's env fields (regulator, attack share) apply; its own ``deploy`` is
replaced by each mode. Prints a markdown table; ``--out`` keeps every summary as JSON.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from derbench.algos.checkpoint import load_policy
from derbench.algos.config import load_toml
from derbench.evaluation import evaluate
from derbench.files import write_json_atomic
from derbench.leaderboard.scores import EVAL_SEED
from derbench.suites import METRIC, cut_pct


def evaluate_run(folder: Path, *, seed: int, backend: str | None, baselines: dict) -> dict:
    cfg = load_toml(folder / "config.toml")
    policy, meta = load_policy(folder / "policy.pt", expect_obs_dim=9)
    env = {k: v for k, v in cfg.env_overrides().items() if k != "deploy"}
    common = dict(feeder=cfg.feeder, task=cfg.task, episodes=8, seed=seed,
                  backend=backend or cfg.backend, **env)
    key = repr(sorted(common.items()))
    if key not in baselines:
        baselines[key] = evaluate(None, **common).summary
    base, metric = baselines[key], METRIC[cfg.task]
    row = {"run": str(folder), "algo": cfg.algo, "task": cfg.task, "feeder": cfg.feeder,
           "trained": cfg.env.get("deploy", "central"), "seed": cfg.seed, "metric": metric,
           "none": {"reward": base["reward"], metric: base[metric]}}
    for mode in ("central", "local"):
        s = evaluate(policy, deploy=mode, **common).summary
        row[mode] = {"reward": s["reward"], metric: s[metric], "cut": cut_pct(s[metric], base[metric]),
                     "converged": s["converged"], "wall_s": s["wall_s"]}
    return row


def table(rows: list[dict]) -> str:
    head = ("| feeder | task | algorithm (trained) | reward: none / central / deployed | "
            "attack-window mean: none / central / deployed | cut central | cut deployed |")
    lines = [head, "|" + "---|" * 7]
    for r in rows:
        m = r["metric"]
        scale = 100.0 if m.startswith("vi") else 1.0  # VI in %
        unit = " %" if scale == 100.0 else ""
        vals = " / ".join(f"{scale * x[m]:.3f}" for x in (r["none"], r["central"], r["local"]))
        rew = " / ".join(f"{x['reward']:.1f}" for x in (r["none"], r["central"], r["local"]))
        lines.append(
            f"| {r['feeder']} | {r['task']} | {r['algo']} ({r['trained']}) | {rew} | {m.split('_')[0].upper()} "
            f"{vals}{unit} | {r['central']['cut']:.0f} % | {r['local']['cut']:.0f} % |"
        )
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", nargs="+", required=True, type=Path, help="run folders (policy.pt, config.toml)")
    p.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    p.add_argument("--seed", type=int, default=EVAL_SEED, help=f"evaluation seed (default {EVAL_SEED})")
    p.add_argument("--backend", default=None, choices=("auto", "opendss", "torch", "compiled"),
                   help="simulation engine (default: each run's)")
    args = p.parse_args()
    baselines: dict = {}
    rows = []
    for folder in args.runs:
        rows.append(evaluate_run(folder, seed=args.seed, backend=args.backend, baselines=baselines))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
        if args.out:
            write_json_atomic(args.out, {"seed": args.seed, "rows": rows})
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
