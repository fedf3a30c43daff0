"""Fixed vs adaptive exploration noise (issue 13): the table of ``docs/results.md``.

    python recipes/claims.py run --out runs/noise --algo adam-ars --task oscillation \\
        --seeds 100-109 --epochs 40                                   # fixed nu
    python recipes/claims.py run --out runs/noise --algo adam-ars --task oscillation \\
        --seeds 100-109 --epochs 40 --set noise_adapt=snes --tag snes  # adaptive nu
    python recipes/claims.py report --out runs/noise                  # claims.json, leaderboards
    python recipes/noise_compare.py --out runs/noise [--task oscillation]

Reads ``OUT/claims.json`` (the per-seed numbers ``claims.py report`` computed, each against no
defence on the same episodes) and the runs' ``metrics.csv`` (``train/noise``, the nu of each
iteration), and prints a markdown table comparing ``paper`` with every ``paper@<tag>``
configuration over the seeds both have, plus the nu trajectory of the adaptive runs.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
from pathlib import Path


def _ms(values, fmt=".1f") -> str:
    if not values:
        return "—"
    if len(values) == 1:
        return f"{values[0]:{fmt}}"
    return f"{statistics.fmean(values):{fmt}} ± {statistics.pstdev(values):{fmt}}"


def _noise(out: Path, preset: str, algo: str, task: str, seed: int) -> list[float]:
    path = out / "runs" / f"{preset}_{algo}_{task}_s{seed}" / "metrics.csv"
    with path.open(newline="") as f:
        return [float(row["train/noise"]) for row in csv.DictReader(f) if row.get("train/noise")]


def compare(out: Path, algo: str = "adam-ars", task: str = "oscillation", base: str = "paper") -> str:
    groups = json.loads((out / "claims.json").read_text())["groups"]
    ref = groups[f"{base}/{algo}/{task}"]
    variants = sorted(k for k in groups if k.startswith(f"{base}@") and k.endswith(f"/{algo}/{task}"))
    lines = []
    for name in variants:
        var = groups[name]
        seeds = [s for s in ref["seeds"] if s in var["seeds"]]

        def pick(g, key, seeds=seeds):
            return [g[key][g["seeds"].index(s)] for s in seeds]

        rows = [("fixed nu", ref), (name.split("/")[0].split("@", 1)[1], var)]
        lines += [f"{algo} on {task}, seeds {', '.join(map(str, seeds))} ({len(seeds)} seeds), "
                  f"configuration `{base}` vs `{name.split('/')[0]}`:", "",
                  "| noise | final eval reward (mean ± std) | min / max | VO attack-window mean cut % "
                  "| min cut % | epochs to 95 % | seeds beating no defence | generalisation VO cut % |",
                  "|---|---|---|---|---|---|---|---|"]
        for label, g in rows:
            fr, cut, ep = pick(g, "final_reward"), pick(g, "attack_mean_cut"), pick(g, "epochs_to_95")
            conv = [e for e in ep if e is not None]
            beat = sum(f > i for f, i in zip(fr, _initial(out, base if g is ref else name.split("/")[0], algo, task, seeds)))
            lines.append(f"| {label} | {_ms(fr)} | {min(fr):.1f} / {max(fr):.1f} | {_ms(cut)} | {min(cut):.1f} "
                         f"| {_ms(conv)} ({ep}) | {beat} of {len(seeds)} | {_ms(pick(g, 'gen_cut'))} |")
        f_ref, f_var = pick(ref, "final_reward"), pick(var, "final_reward")
        c_ref, c_var = pick(ref, "attack_mean_cut"), pick(var, "attack_mean_cut")
        better = sum(b > a for a, b in zip(f_ref, f_var))
        diffs = [b - a for a, b in zip(f_ref, f_var)]
        lines += ["", f"- paired by seed: the adaptive run's final eval reward is higher on {better} of "
                  f"{len(seeds)} seeds; difference adaptive - fixed {_ms(diffs)} (per seed "
                  f"{', '.join(f'{d:+.1f}' for d in diffs)}); attack-window mean cut higher on "
                  f"{sum(b > a for a, b in zip(c_ref, c_var))} of {len(seeds)}"]
        preset = name.split("/")[0]
        traj = [_noise(out, preset, algo, task, s) for s in seeds]
        n = min(len(t) for t in traj)
        marks = sorted({1, *range(10, n + 1, 10), n})
        med = {e: statistics.median(t[e - 1] for t in traj) for e in marks}
        finals = [t[n - 1] for t in traj]
        lines += [f"- nu (`train/noise`, the nu of epoch e's population; nu_0 = {traj[0][0]:g}), median over "
                  f"seeds: " + ", ".join(f"epoch {e}: {med[e]:.4g}" for e in marks)
                  + f"; at epoch {n} min {min(finals):.4g}, max {max(finals):.4g}", ""]
    return "\n".join(lines)


def _initial(out: Path, preset: str, algo: str, task: str, seeds: list[int]) -> list[float]:
    return [json.loads((out / "runs" / f"{preset}_{algo}_{task}_s{s}" / "record.json").read_text())["initial"]["reward"]
            for s in seeds]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--algo", default="adam-ars")
    ap.add_argument("--task", default="oscillation")
    args = ap.parse_args(argv)
    print(compare(args.out, args.algo, args.task))
    return 0


if __name__ == "__main__":
    sys.exit(main())
