"""Measure the paper's claims over seeds and unseen scenarios (issue 8). A benchmark, not a test.

    python recipes/claims.py run --out runs/claims --algo adam-ars --task imbalance \\
        --seeds 100-109 --epochs 100 --backend torch        # one job; rerun resumes it
    python recipes/claims.py report --out runs/claims [--figures docs/figures]
                                                            # claims.md / .json, leaderboard_<preset>.md
    python recipes/claims.py run --out runs/noise --algo adam-ars --task oscillation \
        --seeds 100-109 --epochs 40 --set noise_adapt=snes --tag snes   # a variant, own folders

``run`` trains one (configuration, algorithm, task) on each seed with
``derbench.leaderboard.train_and_evaluate``: the paper's hyperparameters (``--preset paper``)
or derbench's configuration (``--preset derbench``, ``derbench/configs/derbench.toml``), the
deterministic policy evaluated every ``--eval-every`` epochs on the 8 evaluation scenarios,
then the final policy on the evaluation set, the same at a 30 % share and the generalisation
suite (16 fresh training-like scenarios at 25 / 35 / 45 %, seeds never drawn in training).
Seeds 100 and up were never used while the model or the configurations were tuned.

``--set field=value`` (repeatable) overrides config fields (``derbench train``'s syntax) and
needs ``--tag NAME``: such runs live in ``<preset>@<NAME>_<algo>_<task>_s<seed>`` folders (the
overrides saved beside them in ``tag.json``), so they never collide with the plain runs, and
``report`` treats ``<preset>@<NAME>`` as a configuration of its own (its leaderboard rows are
labelled with the overrides, e.g. ``adam-ars, noise_adapt=snes``).

``report`` reads every finished run under ``OUT/runs`` and writes, per claim, the measured
numbers and whether the target is met (``claims.md``, ``claims.json``), plus the leaderboard
table of each configuration's runs (``leaderboard_<preset>.md`` / ``.csv``), and with ``--figures`` Fig. 5.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from pathlib import Path

import torch

from derbench.algos.config import ALGOS, PRESETS, TASKS, from_dict
from derbench.files import write_json_atomic, write_text_atomic
from derbench.leaderboard import (
    EVAL_SEED,
    Budget,
    RunRecord,
    budget_config,
    cut_pct,
    format_markdown,
    no_defense,
    suite_summary,
    summarize,
    train_and_evaluate,
    write_csv,
)
from derbench.leaderboard.records import load_record


def parse_seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out += list(range(int(lo), int(hi or lo) + 1))
    return out


_TAG = re.compile(r"[A-Za-z0-9.-]+")


def run_overrides(args) -> list[str]:
    """The run's ``field=value`` overrides: ``--regulator`` then the ``--set`` ones (checked:
    ``--set`` needs a ``--tag`` made of letters, digits, '.' and '-')."""
    sets = list(args.set or [])
    if sets and not args.tag:
        raise SystemExit("--set needs --tag NAME: runs with overrides get folders of their own")
    if args.tag is not None and not _TAG.fullmatch(args.tag):
        raise SystemExit(f"--tag {args.tag!r}: use letters, digits, '.' and '-' only")
    return ([f"env.regulator={args.regulator}"] if args.regulator else []) + sets


def run_folder(args, seed: int) -> Path:
    """``OUT/runs/<preset>[@<tag>]_<algo>_<task>_s<seed>``."""
    preset = args.preset if args.tag is None else f"{args.preset}@{args.tag}"
    return args.out / "runs" / f"{preset}_{args.algo}_{args.task}_s{seed}"


def run(args) -> None:
    budget = Budget("claims", epochs={args.algo: args.epochs}, eval_every=args.eval_every)
    overrides = run_overrides(args)
    for seed in parse_seeds(args.seeds):
        cfg = budget_config(args.algo, args.task, budget, seed=seed, backend=args.backend,
                            preset=args.preset, overrides=overrides or None)
        out = run_folder(args, seed)
        if args.tag is not None:
            out.mkdir(parents=True, exist_ok=True)
            write_json_atomic(out / "tag.json", {"tag": args.tag, "set": list(args.set or [])})
        rec = train_and_evaluate(cfg, out_dir=out, eval_seed=EVAL_SEED)
        print(f"{args.preset} {args.algo} {args.task} seed {seed}: eval reward "
              f"{rec.initial['reward']:.1f} -> {rec.final_reward:.1f}, 95 % at epoch "
              f"{rec.convergence()[0]}, {rec.train_wall_s:.0f} s", flush=True)


def _labels(out: Path) -> dict[str, str]:
    """``{"<preset>@<tag>": "field=value, ..."}`` from the tagged runs' ``tag.json``."""
    labels: dict[str, str] = {}
    for path in sorted((out / "runs").glob("*@*/tag.json")):
        preset = path.parent.name.split("_", 1)[0]
        labels.setdefault(preset, ", ".join(json.loads(path.read_text()).get("set", [])))
    return labels


def _records(out: Path) -> dict[tuple[str, str, str], list[RunRecord]]:
    groups: dict[tuple[str, str, str], list[RunRecord]] = {}
    for path in sorted((out / "runs").glob("*/record.json")):
        preset = path.parent.name.split("_", 1)[0]
        rec = load_record(path)  # sealed: an edited or torn record is refused in one line
        groups.setdefault((preset, rec.algo, rec.task), []).append(rec)
    return groups


def _ms(values: list[float]) -> str:
    if not values:
        return "—"
    return f"{statistics.fmean(values):.3g} ± {statistics.pstdev(values):.2g}" if len(values) > 1 else f"{values[0]:.3g}"


def _group(recs: list[RunRecord], base: dict) -> dict:
    """Per-seed numbers of one (configuration, algorithm, task) against no defence."""
    b, s30, gen = base, base["suites"]["share30"], suite_summary(base["suites"], "fresh")
    key = "vo" if recs[0].task == "oscillation" else "vi"
    return {
        "seeds": [r.seed for r in recs], "epochs": max(r.epochs for r in recs),
        "final_reward": [r.final_reward for r in recs],
        "epochs_to_95": [r.convergence()[0] for r in recs],
        "improved": sum(r.final_reward > r.initial["reward"] for r in recs),
        "steady_max_cut": [cut_pct(r.final[f"{key}_steady_max"], b[f"{key}_steady_max"]) for r in recs],
        "attack_mean_cut": [cut_pct(r.final[f"{key}_attack_mean"], b[f"{key}_attack_mean"]) for r in recs],
        "vi_steady_max_30": [r.suites["share30"]["vi_steady_max"] for r in recs],
        "vi_steady_mean_30": [r.suites["share30"]["vi_steady_mean"] for r in recs],
        "attack_mean_cut_30": [cut_pct(r.suites["share30"][f"{key}_attack_mean"], s30[f"{key}_attack_mean"]) for r in recs],
        "gen_cut": [cut_pct(suite_summary(r.suites, "fresh")[f"{key}_attack_mean"], gen[f"{key}_attack_mean"]) for r in recs],
        "gen_reward": [suite_summary(r.suites, "fresh")["reward"] for r in recs],
        "train_wall_s": [r.train_wall_s for r in recs],
    }


def _verdict(ok: bool | None) -> str:
    return "—" if ok is None else ("**yes**" if ok else "**no**")


def _claims_table(g: dict, base: dict) -> list[str]:
    """The issue's targets, each with the numbers and whether it is met (cuts: on the mean
    over seeds; the worst seed is shown beside it)."""
    rows = ["| claim (target) | measured | met? |", "|---|---|---|"]
    s30 = base["imbalance"]["suites"]["share30"] if "imbalance" in base else None
    if s30:
        vi = 100 * s30["vi_attack_max"]
        rows.append(f"| undefended 30 % imbalance, worst VI 2.5-3.5 % (paper ~3 %) | attack-window max "
                    f"{vi:.2f} %, steady-state max {100 * s30['vi_steady_max']:.2f} % | {_verdict(2.5 <= vi <= 3.5)} |")
    for name, imb in sorted(g.items()):
        if not name.endswith("/imbalance"):
            continue
        preset, algo, _ = name.split("/")
        below = sum(v < 0.01 for v in imb["vi_steady_max_30"])
        n = len(imb["seeds"])
        rows.append(f"| {preset}: {algo}, steady-state worst VI at 30 % < 1 % for >= 80 % of seeds | "
                    f"{below} of {n}; per seed {', '.join(f'{100 * v:.2f}' for v in imb['vi_steady_max_30'])} % "
                    f"(steady-state mean {_ms([100 * v for v in imb['vi_steady_mean_30']])} %) | {_verdict(below >= 0.8 * n)} |")
    for preset in ("paper", "derbench"):
        imb = g.get(f"{preset}/adam-ars/imbalance")
        if imb:
            n = len(imb["seeds"])
            conv = list(imb["epochs_to_95"])
            late = [e for e in conv if e is None or e > 80]
            rows.append(f"| {preset}: Adam-ARS MLP converged (95 % of its final improvement) by epoch 80 | "
                        f"epochs {conv} of {imb['epochs']}; {imb['improved']} of {n} seeds beat no defence | "
                        f"{_verdict(not late)} |")
        osc = g.get(f"{preset}/adam-ars/oscillation")
        if osc:
            ss, mean = osc["steady_max_cut"], osc["attack_mean_cut"]
            rows.append(f"| {preset}: Adam-ARS linear, steady-state max VO cut >= 80 % | {_ms(ss)} % (best {max(ss):.0f} %) | "
                        f"{_verdict(statistics.fmean(ss) >= 80)} |")
            rows.append(f"| {preset}: Adam-ARS linear, attack-window mean VO cut >= 80 % | {_ms(mean)} % (min {min(mean):.0f} %) | "
                        f"{_verdict(statistics.fmean(mean) >= 80)} |")
    a, r = g.get("paper/adam-ars/imbalance"), g.get("paper/ars/imbalance")
    if a and r:
        sa, sr = statistics.pstdev(a["final_reward"]), statistics.pstdev(r["final_reward"])
        rows.append(f"| Adam-ARS's spread over seeds below ARS's (final eval reward, imbalance) | std {sa:.1f} "
                    f"({len(a['seeds'])} seeds, mean {statistics.fmean(a['final_reward']):.1f}) vs {sr:.1f} "
                    f"({len(r['seeds'])} seeds, mean {statistics.fmean(r['final_reward']):.1f}) | {_verdict(sa < sr)} |")
    for task in ("imbalance", "oscillation"):
        a, p = g.get(f"paper/adam-ars/{task}"), g.get(f"paper/ppo/{task}")
        if a and p:
            ea = [e for e in a["epochs_to_95"] if e is not None]
            ep = [e for e in p["epochs_to_95"] if e is not None]
            ratio = statistics.fmean(ep) / statistics.fmean(ea) if ea and ep else None
            rows.append(f"| PPO needs >= 3x the epochs of Adam-ARS ({task}) | epochs to 95 %: PPO {p['epochs_to_95']}, "
                        f"Adam-ARS mean {statistics.fmean(ea):.1f}; ratio {ratio and round(ratio, 1)}; final reward PPO "
                        f"{_ms(p['final_reward'])} vs Adam-ARS {_ms(a['final_reward'])} | {_verdict(ratio is not None and ratio >= 3)} |")
    for name, grp in sorted(g.items()):
        target = 60 if name.endswith("oscillation") else 40
        what = "VO" if name.endswith("oscillation") else "VI"
        rows.append(f"| {name}: generalisation, mean {what} cut >= {target} % | {_ms(grp['gen_cut'])} % "
                    f"(min {min(grp['gen_cut']):.0f} %) | {_verdict(statistics.fmean(grp['gen_cut']) >= target)} |")
    return rows


def report(args) -> None:
    groups = _records(args.out)
    first = next(iter(groups.values()))[0].config if groups else {}
    backend, regulator = first.get("backend", "opendss"), first.get("env", {}).get("regulator")
    if any(r.config.get("env", {}).get("regulator") != regulator for recs in groups.values() for r in recs):
        raise SystemExit(f"{args.out}: runs on different regulator models; report each folder alone")
    # each task's baseline on its runs' env: a run's own config (feeder, backend, regulator)
    configs = {task: from_dict(None, recs[0].config) for (_, _, task), recs in groups.items()}
    base = {task: no_defense(configs[task], eval_seed=EVAL_SEED) for task in sorted(configs)}
    g = {f"{p}/{a}/{t}": _group(recs, base[t]) for (p, a, t), recs in sorted(groups.items())}
    lines = [f"Backend `{backend}`. Cuts are against no defence on the same episodes; the attacked "
             "quantity of each task (VO for oscillation, VI for imbalance).", ""]
    lines += _claims_table(g, base) + [""]
    for name, grp in g.items():
        conv = [e for e in grp["epochs_to_95"] if e is not None]
        lines += [
            f"## {name} ({len(grp['seeds'])} seeds {grp['seeds'][0]}..{grp['seeds'][-1]}, {grp['epochs']} epochs)", "",
            f"- final eval reward: {_ms(grp['final_reward'])} (no defence {base[name.split('/')[2]]['reward']:.1f}); "
            f"{grp['improved']} of {len(grp['seeds'])} seeds beat no defence",
            f"- epochs to 95 % of the final improvement: {grp['epochs_to_95']} (mean {_ms(conv)})",
            f"- evaluation set: steady-state max cut {_ms(grp['steady_max_cut'])} %, attack-window mean cut "
            f"{_ms(grp['attack_mean_cut'])} %; at 30 %: attack-window mean cut {_ms(grp['attack_mean_cut_30'])} %",
            f"- generalisation: cut {_ms(grp['gen_cut'])} %, reward {_ms(grp['gen_reward'])}",
            f"- train wall per run: {_ms(grp['train_wall_s'])} s", "",
        ]
    write_json_atomic(args.out / "claims.json", {"backend": backend, "no_defense": base, "groups": g})
    write_text_atomic(args.out / "claims.md", "\n".join(lines))
    print("\n".join(lines))
    if args.figures is not None:  # Fig. 5: the paper configuration's imbalance curves
        from reproduce_paper import (
            convergence_table,
            plot_convergence,
            shrink_png,
            write_convergence_csv,
        )

        runs = {a: groups[("paper", a, "imbalance")] for a in ALGOS
                if ("paper", a, "imbalance") in groups}
        rows = convergence_table(runs)
        args.figures.mkdir(parents=True, exist_ok=True)
        write_convergence_csv(rows, args.figures / "fig5_convergence.csv")
        plot_convergence(rows, args.figures / "fig5_convergence.png",
                         title="IEEE 37 imbalance: eval reward, mean ± std over seeds")
        shrink_png(args.figures / "fig5_convergence.png")
    for preset in sorted({k[0] for k in groups}):
        recs = [r for (p, _, _), rs in groups.items() if p == preset for r in rs]
        rows = summarize(recs, base)
        label = _labels(args.out).get(preset)
        for row in rows:
            if label and row["algorithm"] != "no defense":
                row["algorithm"] = f"{row['algorithm']}, {label}"
        meta = {"configuration": preset, "backend": backend,
                "seeds": ", ".join(sorted({str(r.seed) for r in recs}, key=int))}
        write_text_atomic(args.out / f"leaderboard_{preset}.md", format_markdown(rows, meta=meta))
        write_csv(rows, args.out / f"leaderboard_{preset}.csv")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="train one (preset, algorithm, task) on each seed")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--preset", choices=PRESETS, default="paper")
    r.add_argument("--algo", choices=ALGOS, required=True)
    r.add_argument("--task", choices=TASKS, required=True)
    r.add_argument("--seeds", default="100-109", help="e.g. 100-109 or 100,103")
    r.add_argument("--epochs", type=int, required=True)
    r.add_argument("--eval-every", type=int, default=5)
    r.add_argument("--backend", choices=("auto", "opendss", "torch", "compiled"), default="auto")
    r.add_argument("--regulator", choices=("control", "fixed"), default=None,
                   help="the env's regulator (default: the feeder's, 'control' on IEEE 37)")
    r.add_argument("--set", action="append", metavar="FIELD=VALUE",
                   help="override a config field (repeatable; needs --tag), e.g. noise_adapt=snes")
    r.add_argument("--tag", default=None,
                   help="name of the variant: runs go to <preset>@<tag>_<algo>_<task>_s<seed>")
    p = sub.add_parser("report", help="claims.md / claims.json / leaderboard_<preset>.md from OUT/runs")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--figures", type=Path, default=None, help="also draw Fig. 5 (fig5_convergence.png/.csv) here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    run(args) if args.cmd == "run" else report(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
