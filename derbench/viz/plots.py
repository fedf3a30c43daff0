"""Static figures with matplotlib (a dependency of derbench, imported on first use), headless.

* :func:`plot_episode`: the paper's 4-panel episode figure (Figs. 6-9): phase voltages at the
  worst bus, the largest VI (imbalance task) or VO (oscillation task), the agent's offsets per
  phase, the DER reactive power per phase (total solid, attacking parts dashed); the attack
  window shaded. Several episodes (e.g. no defence vs a trained policy) become side-by-side
  columns with shared y axes.
* :func:`plot_training`: reward curves, mean +- std over the seeds of each group of run
  folders, one panel per metric.
* :func:`read_metrics`: a run folder's per-epoch metrics (``metrics.csv``, or the TorchRL
  ``CSVLogger`` files under ``logs/scalars``).

Figures are written with the Agg backend at an exact pixel size (``figsize * dpi``).
"""

from __future__ import annotations

import csv
import math
import os
import re
import tomllib
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from derbench.viz.trace import EpisodeTrace

PHASE_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c")
ATTACK_COLOR = "#d62728"
DPI = 100
EPISODE_COLUMN_IN = (6.4, 8.0)  # one episode column: 640 x 800 px at DPI
TRAINING_PANEL_IN = (7.0, 3.0)  # one metric panel: 700 x 300 px at DPI


def _pyplot():
    try:
        import matplotlib
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            "the plot commands need matplotlib, a dependency of derbench: pip install 'matplotlib>=3.8'"
        ) from None
    matplotlib.use("Agg", force=True)  # headless: never a display
    import matplotlib.pyplot as plt

    return plt


def check_png(path: str | os.PathLike) -> Path:
    from derbench.files import check_writable

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"{path}: the figure is written as PNG; use a .png file name")
    return check_writable(path)


def _shade(ax, window: tuple[float, float], span: tuple[float, float], *, label: bool = False) -> None:
    lo, hi = max(window[0], span[0]), min(window[1], span[1])
    if hi <= lo:
        return
    ax.axvspan(lo, hi, color=ATTACK_COLOR, alpha=0.08, lw=0)
    if label:
        ax.text(0.5 * (lo + hi), 0.97, "attack", transform=ax.get_xaxis_transform(), ha="center", va="top",
                color=ATTACK_COLOR, fontsize=8)


# -- episodes --------------------------------------------------------------------------
def plot_episode(traces: Sequence[EpisodeTrace], out: str | os.PathLike, *, title: str | None = None) -> Path:
    """Write the 4-panel figure of ``traces`` (one column each) to ``out`` (PNG)."""
    if not traces:
        raise ValueError("no episode to plot")
    out = check_png(out)
    plt = _pyplot()
    n = len(traces)
    fig, axes = plt.subplots(4, n, figsize=(EPISODE_COLUMN_IN[0] * n, EPISODE_COLUMN_IN[1]), dpi=DPI,
                             sharex="col", sharey="row", squeeze=False)
    task = traces[0].task
    for j, tr in enumerate(traces):
        ax_v, ax_s, ax_a, ax_q = axes[:, j]
        t, window = tr.t, tr.attack_window
        for k, ph in enumerate("abc"):
            ax_v.plot(t, tr.v_worst_bus[:, k], color=PHASE_COLORS[k], lw=1.0, label=f"phase {ph.upper()}")
        if tr.task == "oscillation":
            ax_s.plot(t, tr.vo_worst, color=ATTACK_COLOR, lw=1.0)
        else:
            ax_s.plot(t, 100.0 * tr.vi_worst, color=ATTACK_COLOR, lw=1.0)
        for k, ph in enumerate("abc"):
            ax_a.plot(t, tr.offsets[:, k], color=PHASE_COLORS[k], lw=1.0, drawstyle="steps-post",
                      label=f"offset {ph.upper()}")
        q_total = (tr.q_def + tr.q_att) / 1000.0
        for k, ph in enumerate("abc"):
            ax_q.plot(t, q_total[:, k], color=PHASE_COLORS[k], lw=1.0, label=f"phase {ph.upper()}")
            ax_q.plot(t, tr.q_att[:, k] / 1000.0, color=PHASE_COLORS[k], lw=0.8, ls="--")
        span = (float(t.min()), float(t.max())) if len(t) else (0.0, 1.0)
        for i, ax in enumerate(axes[:, j]):
            _shade(ax, window, span, label=i == 0)
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=8)
            ax.set_xlim(*span)
        share = tr.scenario.get("share")
        share_txt = f", {100 * share:.0f} % compromised" if share is not None and tr.scenario.get("attack") != "none" else ""
        ax_v.set_title(f"{tr.label}{share_txt}", fontsize=10, pad=12)
        ax_s.set_title("Largest network voltage " + ("oscillation" if tr.task == "oscillation" else "imbalance"),
                       fontsize=9)
        ax_a.set_title("Agent action", fontsize=9)
        ax_q.set_title("Total DER reactive power injection (dashed: attacking parts)", fontsize=9)
        ax_q.set_xlabel("time (s)", fontsize=9)
    axes[0, 0].set_ylabel("voltage (pu)", fontsize=9)
    axes[1, 0].set_ylabel("VO" if task == "oscillation" else "VI (%)", fontsize=9)
    axes[2, 0].set_ylabel(r"$\Delta\eta$ (pu)", fontsize=9)
    axes[3, 0].set_ylabel("Mvar", fontsize=9)
    axes[2, 0].set_ylim(-0.11, 0.11)
    axes[0, -1].legend(fontsize=7, loc="lower left")
    axes[2, -1].legend(fontsize=7, loc="upper left", ncol=3)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out


# -- training --------------------------------------------------------------------------
def read_metrics(run: str | os.PathLike) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{metric: (epochs, values)}`` of a run folder (or of a metrics CSV file).

    Reads ``metrics.csv`` (one row per epoch, column ``epoch`` then one per metric; empty
    cells are epochs without that metric), else the ``CSVLogger`` layout
    ``logs/scalars/<metric>.csv`` (``step,value`` lines).
    """
    run = Path(run)
    if not run.exists():
        raise FileNotFoundError(f"run {run} does not exist")
    csv_path = run if run.is_file() else run / "metrics.csv"
    if csv_path.is_file():
        return _read_wide(csv_path)
    scalars = run / "logs" / "scalars"
    if scalars.is_dir():
        out = {}
        for f in sorted(scalars.rglob("*.csv")):
            data = np.loadtxt(f, delimiter=",", ndmin=2)
            if data.size:
                out[f.relative_to(scalars).with_suffix("").as_posix()] = (data[:, 0], data[:, 1])
        if out:
            return out
    raise FileNotFoundError(f"{run} holds no metrics.csv (nor logs/scalars/*.csv)")


def _read_wide(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        if not reader.fieldnames or "epoch" not in reader.fieldnames:
            raise ValueError(f"{path}: not a metrics file (no 'epoch' column)")
        rows = list(reader)
    out = {}
    for name in reader.fieldnames:
        if name == "epoch":
            continue
        pts = [(float(r["epoch"]), float(r[name])) for r in rows if r.get(name) not in (None, "") and r.get("epoch")]
        pts = [(e, v) for e, v in pts if math.isfinite(v)]
        if pts:
            arr = np.asarray(pts)
            out[name] = (arr[:, 0], arr[:, 1])
    return out


_SEED_SUFFIX = re.compile(r"([_\-.]?(s|seed)[_\-]?\d+)$", re.IGNORECASE)


def run_group(run: str | os.PathLike, by: str = "algo") -> str:
    """The curve a run folder belongs to: its config's ``algo`` (by='algo', falling back to
    the name), its folder name without a trailing seed suffix (by='name'), or the folder (by='dir')."""
    run = Path(run)
    name = (run.parent.name if run.is_file() else run.name) or str(run)
    if by == "dir":
        return name
    if by == "algo":
        cfg = (run.parent if run.is_file() else run) / "config.toml"
        if cfg.is_file():
            try:
                data = tomllib.loads(cfg.read_text())
            except (tomllib.TOMLDecodeError, OSError):
                data = {}
            algo = data.get("algo")
            if isinstance(algo, str) and algo:
                return algo
    if by not in ("algo", "name"):
        raise ValueError(f"unknown grouping {by!r}: expected 'algo', 'name' or 'dir'")
    return _SEED_SUFFIX.sub("", name) or name


def aggregate(curves: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean and std over runs at each epoch any run logged: ``(epochs, mean, std, n_runs)``."""
    epochs = np.unique(np.concatenate([e for e, _ in curves]))
    table = np.full((len(curves), len(epochs)), np.nan)
    for i, (e, v) in enumerate(curves):
        table[i, np.searchsorted(epochs, e)] = v
    count = np.isfinite(table).sum(axis=0)
    mean = np.nanmean(table, axis=0)
    centered = np.where(np.isfinite(table), table - mean, 0.0)
    std = np.sqrt((centered**2).sum(axis=0) / np.maximum(count, 1))
    return epochs, mean, std, count


def plot_training(
    runs: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    metrics: Sequence[str] | None = None,
    group_by: str = "algo",
    title: str | None = None,
) -> Path:
    """Write reward curves (mean +- std over the runs of each group) to ``out`` (PNG)."""
    if not runs:
        raise ValueError("no run folder to plot")
    data = {Path(r): read_metrics(r) for r in runs}  # FileNotFoundError for a missing run
    groups: dict[str, list[Path]] = {}
    for r in data:
        groups.setdefault(run_group(r, group_by), []).append(r)
    available = set().union(*(set(m) for m in data.values()))
    if metrics is None:
        metrics = [m for m in ("train/reward", "eval/reward") if m in available] or sorted(available)[:1]
    missing = [m for m in metrics if m not in available]
    if missing:
        raise ValueError(f"no run logged {', '.join(missing)}; logged: {', '.join(sorted(available))}")
    out = check_png(out)
    plt = _pyplot()
    fig, axes = plt.subplots(len(metrics), 1, figsize=(TRAINING_PANEL_IN[0], TRAINING_PANEL_IN[1] * len(metrics)),
                             dpi=DPI, sharex=True, squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, metric in zip(axes[:, 0], metrics, strict=True):
        for k, (name, members) in enumerate(groups.items()):
            curves = [data[r][metric] for r in members if metric in data[r]]
            if not curves:
                continue
            epochs, mean, std, _ = aggregate(curves)
            color = colors[k % len(colors)]
            label = f"{name} ({len(curves)} seed{'s' if len(curves) > 1 else ''})"
            ax.plot(epochs, mean, color=color, lw=1.4, label=label)
            if len(curves) > 1:
                ax.fill_between(epochs, mean - std, mean + std, color=color, alpha=0.25, lw=0)
        ax.set_ylabel(metric, fontsize=9)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
        ax.legend(fontsize=8, loc="lower right")
    axes[-1, 0].set_xlabel("epoch", fontsize=9)
    axes[0, 0].set_title(title or "Training reward: mean ± std over seeds", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=DPI)
    plt.close(fig)
    return out
