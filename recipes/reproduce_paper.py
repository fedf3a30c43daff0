"""Reproduce the paper's results on IEEE 37: the convergence comparison (Fig. 5) and the
attack / defence episodes at a 30 % attack (Figs. 6-9). A benchmark, not a test.

    python recipes/reproduce_paper.py --out runs/paper                    # the paper's horizon
    python recipes/reproduce_paper.py --out runs/paper_cpu --seeds 5 --ppo-seeds 3 \\
        --epochs 60 --ppo-epochs 180 --osc-epochs 40 --figures docs/figures     # what docs/results.md ran

1. **Fig. 5** (imbalance task): Adam-ARS, ARS and PPO with the paper's hyperparameters, one
   run per seed (``--seeds`` for the ARS variants, ``--ppo-seeds`` for PPO), the deterministic
   policy evaluated on the 8 evaluation scenarios every ``--eval-every`` epochs. Writes
   ``fig5_convergence.csv`` (epoch, algorithm, mean and std over seeds of the evaluation reward
   and of the training reward, number of seeds) and ``fig5_convergence.png`` (top: ARS vs
   Adam-ARS; bottom: all three, as the paper's figure).
2. **Figs. 6-9**: a 30 % attack on one evaluation scenario (profile window 1, inverter delays of
   scenario seed 8000, never used in training) without defence and with the trained Adam-ARS
   policy (imbalance: the seed-0 MLP of step 1; oscillation: a linear policy trained here for
   ``--osc-epochs``). Writes ``fig6_7_oscillation.png`` and ``fig8_9_imbalance.png``: phase
   voltages of the worst bus, the largest VO / VI, the offsets per phase, the total reactive
   power per phase, attack window shaded; drawn by ``derbench.viz.plots.plot_episode`` when
   it is installed, else by the small matplotlib helper below.
3. **Claims**: ``claims.json`` / ``claims.md`` with the numbers ``docs/results.md`` compares to
   the paper: epochs to converge (95 % of the final improvement), the spread over seeds of
   Adam-ARS vs ARS, worst VI before/after at 30 % (paper: ~3 % -> < 1 %), VO suppression.

Runs go to ``OUT/runs/<algo>_<task>_s<seed>/`` (reused when present, resumed when interrupted),
figures and tables to ``OUT`` and, with ``--figures DIR``, are copied there too.
"""

from __future__ import annotations

import argparse
import csv
import math
import shutil
import statistics
import sys
from pathlib import Path

import torch

from derbench.algos.checkpoint import load_policy
from derbench.algos.config import ALGOS, paper_config
from derbench.evaluation import evaluate
from derbench.files import write_json_atomic
from derbench.leaderboard import EVAL_SEED, RunRecord, train_and_evaluate

LABELS = {"adam-ars": "Adam-ARS", "ars": "ARS", "ppo": "PPO"}
COLORS = {"adam-ars": "#1f77b4", "ars": "#ff7f0e", "ppo": "#2ca02c"}
EPISODE_SEED = 8000  # scenario seed of the episode figures: evaluation scenario 0 (window 1)
SHARE = 0.3


# ------------------------------------------------------------------------------ runs
def train_runs(args) -> dict[str, list[RunRecord]]:
    runs: dict[str, list[RunRecord]] = {}
    for algo in ALGOS:
        n = args.ppo_seeds if algo == "ppo" else args.seeds
        epochs = args.ppo_epochs if algo == "ppo" else args.epochs
        runs[algo] = []
        for seed in range(n):
            cfg = paper_config(algo, "imbalance", epochs=epochs, eval_every=args.eval_every,
                               checkpoint_every=args.eval_every, seed=seed)
            rec = train_and_evaluate(cfg, out_dir=args.out / "runs" / f"{algo}_imbalance_s{seed}",
                                     eval_seed=EVAL_SEED, progress=args.progress)
            runs[algo].append(rec)
            print(f"{algo} imbalance seed {seed}: eval reward {rec.curve_reward[0]:.1f} -> "
                  f"{rec.curve_reward[-1]:.1f}, {rec.train_wall_s:.0f} s", flush=True)
    return runs


def train_oscillation(args) -> RunRecord:
    cfg = paper_config("adam-ars", "oscillation", epochs=args.osc_epochs,
                       eval_every=args.eval_every, checkpoint_every=args.eval_every, seed=0)
    rec = train_and_evaluate(cfg, out_dir=args.out / "runs" / "adam-ars_oscillation_s0",
                             eval_seed=EVAL_SEED, progress=args.progress)
    print(f"adam-ars oscillation seed 0: eval reward {rec.curve_reward[0]:.1f} -> "
          f"{rec.curve_reward[-1]:.1f}", flush=True)
    return rec


def _train_rewards(rec: RunRecord) -> dict[int, float]:
    with open(Path(rec.out_dir) / "metrics.csv", newline="") as fh:
        return {int(r["epoch"]): float(r["train/reward"]) for r in csv.DictReader(fh) if r.get("epoch")}


def _stats(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.pstdev(values) if len(values) > 1 else 0.0)


# ------------------------------------------------------------------------- Fig. 5
def convergence_table(runs: dict[str, list[RunRecord]]) -> list[dict]:
    rows = []
    for algo, recs in runs.items():
        train = [_train_rewards(r) for r in recs]
        epochs = sorted(set().union(*(set(r.curve_epochs) for r in recs)) | set().union(*train))
        for e in epochs:
            ev = [r.curve_reward[r.curve_epochs.index(e)] for r in recs if e in r.curve_epochs]
            tr = [t[e] for t in train if e in t]
            row = {"epoch": e, "algo": algo}
            if ev:
                row["eval_mean"], row["eval_std"] = _stats(ev)
                row["eval_n"] = len(ev)
            if tr:
                row["train_mean"], row["train_std"] = _stats(tr)
                row["train_n"] = len(tr)
            rows.append(row)
    return rows


def write_convergence_csv(rows: list[dict], path: Path) -> None:
    cols = ["epoch", "algo", "eval_mean", "eval_std", "eval_n", "train_mean", "train_std", "train_n"]
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in r.items()})


def plot_convergence(rows: list[dict], path: Path, *, title: str) -> None:
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(6.4, 6.0), dpi=90, sharex=True)
    for ax, algos in zip(axes, (("adam-ars", "ars"), ALGOS), strict=True):
        for algo in algos:
            pts = [r for r in rows if r["algo"] == algo and "eval_mean" in r]
            if not pts:
                continue
            x = [r["epoch"] for r in pts]
            m = [r["eval_mean"] for r in pts]
            s = [r["eval_std"] for r in pts]
            n = max(r["eval_n"] for r in pts)
            ax.plot(x, m, color=COLORS[algo], lw=1.5, label=f"{LABELS[algo]} ({n} seeds)")
            ax.fill_between(x, [a - b for a, b in zip(m, s, strict=True)],
                            [a + b for a, b in zip(m, s, strict=True)], color=COLORS[algo], alpha=0.25, lw=0)
        ax.set_ylabel("eval reward", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
        ax.tick_params(labelsize=8)
    axes[0].set_title(title, fontsize=10)
    axes[-1].set_xlabel("epoch", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ----------------------------------------------------------------------- Figs. 6-9
def shrink_png(path: Path, colors: int = 48) -> None:
    """Re-save a figure with an adaptive palette (~4x smaller; the figures are line plots)."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return
    with Image.open(path) as im:
        small = im.convert("RGB").quantize(colors=colors, method=Image.Quantize.MEDIANCUT)
    small.save(path, optimize=True)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def episode_figure(task: str, policy, label: str, path: Path) -> dict:
    """No defence vs ``policy`` on the same 30 % scenario; returns both episodes' metrics."""
    try:
        from derbench.viz.episode import EpisodeSpec, record_episodes
        from derbench.viz.plots import plot_episode
    except ImportError:
        plot_episode = None
    if plot_episode is not None:
        traces = record_episodes(
            None, [EpisodeSpec("no defense", None, "none"), EpisodeSpec(label, policy, label)],
            feeder="ieee37", task=task, attack_share=SHARE, seed=EPISODE_SEED, scenarios="eval",
            with_map=False,
        )
        plot_episode(traces, path, title=f"IEEE 37, {SHARE:.0%} {task} attack: no defense vs {label}")
        return {tr.label: tr.metrics for tr in traces}
    return _fallback_episode_figure(task, policy, label, path)


def _fallback_episode_figure(task: str, policy, label: str, path: Path) -> dict:
    """The 4-panel figure from ``evaluate``'s per-second trace (when derbench.viz is absent)."""
    plt = _pyplot()
    fig, axes = plt.subplots(4, 2, figsize=(9.0, 7.5), dpi=80, sharex=True, sharey="row")
    out = {}
    for j, (name, pol) in enumerate((("no defense", None), (label, policy))):
        # evaluate(seed=s, episodes=1) runs scenario seed s
        res = evaluate(pol, feeder="ieee37", task=task, episodes=1, seed=EPISODE_SEED,
                       attack_share=SHARE)
        out[name] = res.episodes[0]
        tr = res.rollout.trace[0]
        t = tr["sim_time"].numpy()
        key = "vo_worst" if task == "oscillation" else "vi_worst"
        series = [(tr["v_worst_bus"].numpy(), "V worst bus (pu)"), (tr[key].numpy(), key.replace("_", " ")),
                  (tr["offsets"].numpy(), "offset (pu)"), (tr["q_def"].numpy() + tr["q_att"].numpy(), "Q (kvar)")]
        for i, (y, ylabel) in enumerate(series):
            ax = axes[i, j]
            ax.plot(t, y, lw=0.9)
            ax.axvspan(200, t.max(), color="#d62728", alpha=0.08, lw=0)
            ax.set_ylabel(ylabel, fontsize=8)
            ax.tick_params(labelsize=7)
        axes[0, j].set_title(name, fontsize=9)
    axes[-1, 0].set_xlabel("controlled second", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return out


# --------------------------------------------------------------------------- claims
def claims(runs: dict[str, list[RunRecord]], osc: RunRecord | None) -> dict:
    out: dict = {"convergence": {}, "spread": {}}
    for algo, recs in runs.items():
        conv = [r.convergence()[0] for r in recs]
        got = [c for c in conv if c is not None]
        out["convergence"][algo] = {
            "epochs_to_95": conv,
            "mean": statistics.fmean(got) if got else None,
            "initial_eval": _stats([r.curve_reward[0] for r in recs]),
            "final_eval": _stats([r.curve_reward[-1] for r in recs]),
            "best_eval": _stats([max(r.curve_reward) for r in recs]),
            "epochs": recs[0].epochs if recs else 0,
            "train_wall_s": _stats([r.train_wall_s for r in recs]),
        }
    # spread over seeds of the evaluation reward, averaged over the curve's evaluated epochs
    for algo in ("adam-ars", "ars"):
        recs = runs.get(algo, [])
        if len(recs) < 2:
            continue
        common = sorted(set.intersection(*(set(r.curve_epochs) for r in recs)) - {0})
        stds = [statistics.pstdev([r.curve_reward[r.curve_epochs.index(e)] for r in recs]) for e in common]
        second_half = [s for e, s in zip(common, stds, strict=True) if e > common[-1] / 2]
        out["spread"][algo] = {
            "mean_std_over_epochs": statistics.fmean(stds) if stds else None,
            "mean_std_second_half": statistics.fmean(second_half) if second_half else None,
            "final_std": stds[-1] if stds else None,
        }
    # 30 % attack, the 8 evaluation episodes with every share set to 30 %
    at30 = {}
    seed0 = runs.get("adam-ars", [None])[0]
    for task, rec in (("imbalance", seed0), ("oscillation", osc)):
        if rec is None:
            continue
        policy, _ = load_policy(Path(rec.out_dir) / "policy.pt")
        res = {}
        for name, pol in (("no defense", None), ("adam-ars", policy)):
            s = evaluate(pol, feeder="ieee37", task=task, episodes=8, seed=EVAL_SEED,
                         attack_share=SHARE).summary
            res[name] = {k: s[k] for k in ("reward", "vo_attack_max", "vo_attack_mean",
                                           "vi_attack_max", "vi_attack_mean", "vi_pre_max")}
        at30[task] = res
    out["attack_30"] = at30
    return out


def claims_markdown(c: dict) -> str:
    lines = ["| algorithm | epochs | epochs to 95 % (per seed) | eval reward start | final | best | train wall (s) |",
             "|---|---|---|---|---|---|---|"]
    for algo, v in c["convergence"].items():
        f = lambda p: f"{p[0]:.1f} ± {p[1]:.1f}"  # noqa: E731
        lines.append(f"| {LABELS[algo]} | {v['epochs']} | {v['epochs_to_95']} | {f(v['initial_eval'])} | "
                     f"{f(v['final_eval'])} | {f(v['best_eval'])} | {v['train_wall_s'][0]:.0f} |")
    lines += ["", "| spread over seeds (std of eval reward) | mean over epochs | second half | final |", "|---|---|---|---|"]
    for algo, v in c["spread"].items():
        lines.append(f"| {LABELS[algo]} | {v['mean_std_over_epochs']:.2f} | {v['mean_std_second_half']:.2f} | {v['final_std']:.2f} |")
    lines += ["", "| 30 % attack | policy | reward | VO max | VO mean | VI max % | VI mean % |", "|---|---|---|---|---|---|---|"]
    for task, res in c.get("attack_30", {}).items():
        for name, s in res.items():
            lines.append(f"| {task} | {name} | {s['reward']:.1f} | {s['vo_attack_max']:.3f} | {s['vo_attack_mean']:.3f} | "
                         f"{100 * s['vi_attack_max']:.2f} | {100 * s['vi_attack_mean']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="output folder (runs, figures, tables)")
    ap.add_argument("--seeds", type=int, default=10, help="seeds of Adam-ARS and ARS (paper: 10)")
    ap.add_argument("--ppo-seeds", type=int, default=3, help="seeds of PPO")
    ap.add_argument("--epochs", type=int, default=100, help="epochs of Adam-ARS and ARS")
    ap.add_argument("--ppo-epochs", type=int, default=300, help="epochs of PPO")
    ap.add_argument("--osc-epochs", type=int, default=100, help="epochs of the oscillation Adam-ARS run")
    ap.add_argument("--eval-every", type=int, default=5)
    ap.add_argument("--figures", type=Path, default=None, help="also copy the PNG/CSV figures here")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--progress", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)

    runs = train_runs(args)
    rows = convergence_table(runs)
    write_convergence_csv(rows, args.out / "fig5_convergence.csv")
    seeds = f"{args.seeds} seeds ARS/Adam-ARS, {args.ppo_seeds} PPO"
    plot_convergence(rows, args.out / "fig5_convergence.png",
                     title=f"IEEE 37 imbalance: eval reward, mean ± std ({seeds})")
    osc = train_oscillation(args) if args.osc_epochs > 0 else None

    episodes = {}
    imb_policy, _ = load_policy(Path(runs["adam-ars"][0].out_dir) / "policy.pt")
    episodes["imbalance"] = episode_figure("imbalance", imb_policy, "Adam-ARS (MLP)",
                                           args.out / "fig8_9_imbalance.png")
    if osc is not None:
        osc_policy, _ = load_policy(Path(osc.out_dir) / "policy.pt")
        episodes["oscillation"] = episode_figure("oscillation", osc_policy, "Adam-ARS (linear)",
                                                 args.out / "fig6_7_oscillation.png")
    c = claims(runs, osc)
    c["episodes"] = {task: {name: {k: v for k, v in m.items() if isinstance(v, (int, float)) and math.isfinite(v)}
                            for name, m in res.items()} for task, res in episodes.items()}
    write_json_atomic(args.out / "claims.json", c)
    (args.out / "claims.md").write_text(claims_markdown(c))
    print(claims_markdown(c))
    for png in args.out.glob("fig*.png"):
        shrink_png(png)
    if args.figures is not None:
        args.figures.mkdir(parents=True, exist_ok=True)
        for name in ("fig5_convergence.csv", "fig5_convergence.png", "fig8_9_imbalance.png",
                     "fig6_7_oscillation.png"):
            if (args.out / name).is_file():
                shutil.copy2(args.out / name, args.figures / name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
