"""The protocol leaderboard's tables, figures and page, from a folder of scorecards.

    from derbench.protocol.boardview import render
    render("runs/board")    # -> leaderboard.md, leaderboard.csv, intervals.png, profiles.png, leaderboard.html

Every ``cards/<row>_<task id>.json`` is one row on one task (its runs: seeds of one agent).
A user's card dropped there (``derbench score ... --out DIR/cards/my-agent_<task id>.json``)
becomes a row like derbench's own. Only protocol scores (the whole test split on the
reference engine) are admitted; any other card is refused in one line.

Table 1 holds the primary score per task, IQM [95 % stratified bootstrap CI] over runs, and
where a row has every task with equal runs the aggregate over (run, task). The KPI table holds
each row's means over runs; the probability-of-improvement table compares every pair of rows
with >= 2 runs on the tasks they share (:mod:`derbench.protocol.stats`).
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
from pathlib import Path

import numpy as np

from derbench.errors import DerbenchError
from derbench.protocol.scorecard import load_scorecard
from derbench.protocol.stats import (
    iqm,
    performance_profile,
    probability_of_improvement,
    stratified_bootstrap_ci,
)

__all__ = ["FIXED_ROWS", "Board", "load_board", "render"]

FIXED_ROWS = ("none", "constant-tuned", "constant-hindsight")
"""Rows that are not learned, listed first (no defence, then the two references)."""
LABELS = {"none": "no defence", "constant-tuned": "constant offset, tuned on validation (reference)",
          "constant-hindsight": "constant offset per episode, with hindsight (reference)"}
KPIS = (("vo_attack_mean", "VO attack mean", 1.0, "{:.4f}"), ("vo_attack_max", "VO attack max", 1.0, "{:.3f}"),
        ("vi_attack_max", "VI attack max %", 100.0, "{:.2f}"), ("safety_node_s", "safety node-s", 1.0, "{:,.0f}"),
        ("curtailed_kwh", "PV curtailed kWh", 1.0, "{:,.0f}"),
        ("attack_free_mean_abs_offset", "attack-free mean abs offset (pu)", 1.0, "{:.3f}"))


class Board:
    """``cards[row][task id]`` (loaded scorecards) with the rows in display order."""

    def __init__(self, cards: dict[str, dict[str, dict]]) -> None:
        self.cards = cards
        self.tasks = sorted({t for by_task in cards.values() for t in by_task})
        learned = sorted(r for r in cards if r not in FIXED_ROWS)
        self.rows = [r for r in FIXED_ROWS if r in cards] + learned
        self._aggregates: dict = {}  # a bootstrap takes seconds: once per row

    def runs(self, row: str, task: str) -> list[float] | None:
        card = self.cards[row].get(task)
        return None if card is None else [float(s) for s in card["score"]["runs"]]

    def aggregate(self, row: str, *, reps: int = 2000) -> tuple[float, list | None, int] | None:
        """IQM and CI over every (run, task) when ``row`` has all tasks with equal runs."""
        key = (row, reps)
        if key not in self._aggregates:
            self._aggregates[key] = self._aggregate(row, reps)
        return self._aggregates[key]

    def _aggregate(self, row: str, reps: int) -> tuple[float, list | None, int] | None:
        cols = [self.runs(row, t) for t in self.tasks]
        if any(c is None for c in cols) or len({len(c) for c in cols}) != 1:
            return None
        x = np.array(cols).T
        ci = list(stratified_bootstrap_ci(x, iqm, reps=reps)) if x.shape[0] > 1 else None
        return iqm(x), ci, x.shape[0]


def load_board(folder: str | Path, *, protocol_only: bool = True) -> Board:
    """Every card of ``folder/cards``; a card that is not a protocol score is refused (tests
    tabulate short episodes with ``protocol_only=False``)."""
    cards: dict[str, dict[str, dict]] = {}
    paths = sorted((Path(folder) / "cards").glob("*.json"))
    if not paths:
        raise DerbenchError(f"no scorecards in {Path(folder) / 'cards'}")
    for path in paths:
        card = load_scorecard(path)
        task = card["task"]["id"]
        if not path.stem.endswith("_" + task):
            raise DerbenchError(f"{path}: a card's name is <row>_<task id>.json, and this one holds {task}")
        if protocol_only and not card["protocol_score"]:
            raise DerbenchError(f"{path}: not a protocol score (a partial split, env overrides or engine "
                                f"{card['engine']}); rescore it with derbench score")
        card["_file"] = path.name
        cards.setdefault(path.stem[: -len(task) - 1], {})[task] = card
    return Board(cards)


def _interval(value: float, ci, n: int) -> str:
    if ci is None and value == 0.0 and n == 1:
        return "0 (the scale's zero)"
    if ci is None:
        return f"{value:.3f} ({n} run{'s' if n > 1 else ''})"
    return f"{value:.3f} [{ci[0]:.3f}, {ci[1]:.3f}] ({n} runs)"


def label(board: Board, row: str) -> str:
    """A row's name in the tables: a submitted agent's says what was submitted."""
    if row in LABELS:
        return LABELS[row]
    agent = next(iter(board.cards[row].values()))["agents"][0]
    fmt = agent.get("format", "")
    return row if fmt == "derbench.policy" else f"{row} (submitted: {fmt or agent.get('kind', '?')})"


def score_rows(board: Board) -> list[dict]:
    """One dict per row: label, per-task ``(iqm, ci, n)`` and the aggregate."""
    out = []
    for row in board.rows:
        cells = {}
        for t in board.tasks:
            card = board.cards[row].get(t)
            if card is not None:
                s = card["score"]
                cells[t] = (s["iqm"], s["ci"], len(s["runs"]))
        out.append({"row": row, "label": label(board, row), "cells": cells, "all": board.aggregate(row)})
    return out


def kpi_means(card: dict) -> dict[str, float | None]:
    """Each KPI's mean over the card's runs (None where the split has no such episodes)."""
    out = {}
    for k, *_ in KPIS:
        vals = [r[k] for r in card["kpis"]["runs"] if r.get(k) is not None]
        out[k] = float(np.mean(vals)) if vals else None
    return out


def training_cost(card: dict) -> tuple[float, float, str, int, int] | None:
    """Median over a card's runs of the env steps (and training wall seconds) to 95 % of the
    run's improvement over its first evaluation, the engine that trained them, and how many of
    the runs improved at all (the median is over those); None for agents that are not
    derbench run folders."""
    import tomllib

    from derbench.leaderboard.records import convergence

    steps, walls, engines = [], [], set()
    for agent in card["agents"]:
        folder = Path(agent.get("spec", ""))
        folder = folder if folder.is_dir() else folder.parent
        metrics, config = folder / "metrics.csv", folder / "config.toml"
        if agent.get("format") != "derbench.policy" or not metrics.is_file() or not config.is_file():
            return None
        with open(metrics, newline="") as f:
            rows = list(csv.DictReader(f))
        engines.add(str(tomllib.loads(config.read_text()).get("backend", "?")))
        evals = [(int(r["epoch"]), float(r["eval/reward"])) for r in rows if r.get("eval/reward")]
        epoch = convergence([e for e, _ in evals], [v for _, v in evals])[0] if len(evals) >= 2 else None
        if epoch is not None:
            steps.append(float(rows[epoch - 1]["time/env_steps"]))
            walls.append(float(np.cumsum([float(r["time/epoch_s"]) for r in rows])[epoch - 1]))
    if not steps:
        return None
    return float(np.median(steps)), float(np.median(walls)), "/".join(sorted(engines)), len(steps), len(card["agents"])


def improvement(board: Board) -> list[tuple[str, str, float, list[str]]]:
    """``(X, Y, P(X > Y), tasks)`` for every ordered pair of rows with >= 2 runs on common tasks."""
    rows = [r for r in board.rows if r not in FIXED_ROWS]
    out = []
    for x in rows:
        for y in rows:
            common = [t for t in board.tasks if t in board.cards[x] and t in board.cards[y]]
            if x == y or not common:
                continue
            rx = [board.runs(x, t) for t in common]
            ry = [board.runs(y, t) for t in common]
            if min(map(len, rx + ry)) < 2 or len({len(r) for r in rx}) != 1 or len({len(r) for r in ry}) != 1:
                continue
            out.append((x, y, probability_of_improvement(np.array(rx).T, np.array(ry).T), common))
    return out


def reproduce(row: str, task: str, card: dict) -> str:
    """The one command that reproduces a row's card, into the board folder of its feeder (a
    board's "all tasks" column must not mix feeders' boards of other sizes)."""
    name, out = f"{row}_{task}.json", board_folder(card.get("task", {}).get("feeder", "ieee37"))
    if row == "none":
        return f"derbench score --task {task} --policy none --out {out}/cards/{name}"
    if row in FIXED_ROWS:
        return f"derbench board --out {out} --task {task} --references-only"
    algo = (card["agents"][0].get("algo") or "") if card["agents"] else ""
    if card["agents"][0].get("format") == "derbench.policy" and algo:
        return (f"derbench board --out {out} --task {task} --algo {algo} --seeds {len(card['agents'])}"
                + _budget_flag(algo, card["agents"][0].get("epoch")))
    specs = " ".join(f"--policy {a['spec']}" for a in card["agents"])
    return f"derbench score --task {task} {specs} --out {out}/cards/{name}"


def board_folder(feeder: str) -> str:
    """Where the documented commands put a feeder's board: ``runs/board`` (IEEE 37, the
    default tasks), ``runs/board8500`` and so on for the others."""
    return "runs/board" if feeder == "ieee37" else f"runs/board{feeder.removeprefix('ieee')}"


def _budget_flag(algo: str, epochs) -> str:
    """``--budget NAME`` for runs trained ``epochs`` epochs at a budget other than the default
    one; nothing where no budget gives that many (or the algorithm is unknown here)."""
    from derbench.leaderboard.budgets import BUDGETS, DEFAULT_BUDGET

    for name, budget in BUDGETS.items():
        try:
            if epochs is not None and budget.epochs_of(algo) == int(epochs):
                return "" if name == DEFAULT_BUDGET else f" --budget {name}"
        except DerbenchError:
            continue
    return ""


def markdown(board: Board) -> str:
    rows = score_rows(board)
    head = "| row | " + " | ".join(board.tasks) + " | all tasks |"
    lines = [head, "|" + "---|" * (len(board.tasks) + 2)]
    for r in rows:
        cells = [_interval(*r["cells"][t]) if t in r["cells"] else "—" for t in board.tasks]
        agg = _interval(*r["all"]) if r["all"] is not None else "—"
        lines.append(f"| {r['label']} | " + " | ".join(cells) + f" | {agg} |")
    lines += ["", "| row | task | " + " | ".join(k[1] for k in KPIS)
              + " | failed | env steps to 95 % (train wall s, engine) |", "|" + "---|" * (len(KPIS) + 4)]
    for t in board.tasks:
        for row in board.rows:
            card = board.cards[row].get(t)
            if card is None:
                continue
            m = kpi_means(card)
            vals = ["—" if m[k] is None else fmt.format(m[k] * scale) for k, _, scale, fmt in KPIS]
            cost = training_cost(card)
            to95 = "—" if cost is None else (f"{cost[0]:,.0f} ({cost[1]:.0f} s, {cost[2]})"
                                             + ("" if cost[3] == cost[4] else f", {cost[3]}/{cost[4]} runs improved"))
            lines.append(f"| {label(board, row)} | {t} | " + " | ".join(vals)
                         + f" | {sum(card['score']['failed'])} | {to95} |")
    pairs = improvement(board)
    if pairs:
        lines += ["", "| P(X > Y) | Y | P | tasks |", "|---|---|---|---|"]
        lines += [f"| {x} | {y} | {p:.2f} | {len(ts)} |" for x, y, p, ts in pairs]
    lines += ["", "| row | task | reproduce |", "|---|---|---|"]
    lines += [f"| {row} | {t} | `{reproduce(row, t, card)}` |" for row in board.rows
              for t, card in sorted(board.cards[row].items())]
    return "\n".join(lines) + "\n"


def write_csv(board: Board, path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["row", "task", "runs", "iqm", "ci_low", "ci_high", *(k for k, *_ in KPIS), "card"])
        for row in board.rows:
            for t in board.tasks:
                card = board.cards[row].get(t)
                if card is None:
                    continue
                s, m = card["score"], kpi_means(card)
                ci = s["ci"] or [None, None]
                w.writerow([row, t, len(s["runs"]), s["iqm"], ci[0], ci[1], *(m[k] for k, *_ in KPIS), card["_file"]])


def _figures(board: Board) -> dict[str, bytes]:
    from derbench.viz.plots import _pyplot

    plt = _pyplot()
    rows = score_rows(board)
    figs = {}
    fig, axes = plt.subplots(1, len(board.tasks) + 1, figsize=(4.2 * (len(board.tasks) + 1), 0.45 * len(rows) + 1.6),
                             sharey=True)
    for ax, col in zip(axes, [*board.tasks, "all tasks"], strict=True):
        for k, r in enumerate(rows):
            cell = r["all"] if col == "all tasks" else r["cells"].get(col)
            if cell is None:
                continue
            value, ci, _n = cell
            lo, hi = ci if ci is not None else (value, value)
            ax.plot([lo, hi], [k, k], color="C0", lw=5, alpha=0.5, solid_capstyle="butt")
            ax.plot([value], [k], "k|", ms=12)
        ax.axvline(0.0, color="grey", lw=0.8, ls=":")
        ax.set_title(col, fontsize=9)
        ax.set_xlabel("score (IQM, 95 % CI)")
    axes[0].set_yticks(range(len(rows)), [r["label"] for r in rows], fontsize=8)
    axes[0].invert_yaxis()
    fig.tight_layout()
    figs["intervals.png"] = _png(fig, plt)
    learned = {r: np.array([board.runs(r, t) for t in board.tasks]).T for r in board.rows
               if (agg := board.aggregate(r)) is not None and agg[2] > 1}
    taus = np.round(np.linspace(-1, 1, 41), 10)
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name, prof in performance_profile(learned, taus).items() if learned else []:
        p, ci = np.array(prof["profile"]), np.array(prof["ci"])
        ax.plot(taus, p, label=name)
        ax.fill_between(taus, ci[:, 0], ci[:, 1], alpha=0.2)
    ax.set_xlabel("score threshold tau")
    ax.set_ylabel("fraction of (run, task) scores > tau")
    ax.set_title("performance profiles over " + ", ".join(board.tasks), fontsize=9)
    if learned:
        ax.legend(fontsize=8)
    fig.tight_layout()
    figs["profiles.png"] = _png(fig, plt)
    return figs


def _png(fig, plt) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def _cell(text: str) -> str:
    if len(text) > 1 and text[0] == text[-1] == "`":
        return f"<code>{html.escape(text[1:-1])}</code>"
    return html.escape(text)


def page(board: Board, figs: dict[str, bytes], title: str = "derbench leaderboard") -> str:
    """One self-contained HTML page: the score table (each cell linked to its card), the
    figures inline, the KPI and improvement tables, each row's reproducing command."""
    esc = html.escape
    rows = score_rows(board)
    out = [f"<!doctype html><html><head><meta charset='utf-8'><title>{esc(title)}</title>",
           "<style>body{font-family:sans-serif;margin:2em;max-width:80em}table{border-collapse:collapse;"
           "margin:1em 0}td,th{border:1px solid #bbb;padding:.3em .6em;font-size:.9em}th{background:#eee}"
           "code{font-size:.85em}img{max-width:100%}</style></head><body>",
           f"<h1>{esc(title)}</h1><p>Primary score per task: 1 - policy / no defence over the test split's "
           "scoring window (0 = no defence, 1 = nothing above the limit, floor -1), IQM over runs with its "
           "95 % stratified bootstrap CI. Scored on the reference engine.</p>",
           "<table id='scores'><tr><th>row</th>" + "".join(f"<th>{esc(t)}</th>" for t in board.tasks)
           + "<th>all tasks</th></tr>"]
    for r in rows:
        cells = []
        for t in board.tasks:
            if t in r["cells"]:
                card = board.cards[r["row"]][t]
                cells.append(f"<td><a href='cards/{esc(card['_file'])}'>{esc(_interval(*r['cells'][t]))}</a></td>")
            else:
                cells.append("<td>—</td>")
        agg = esc(_interval(*r["all"])) if r["all"] is not None else "—"
        out.append(f"<tr><td>{esc(r['label'])}</td>{''.join(cells)}<td>{agg}</td></tr>")
    out.append("</table>")
    for name, data in figs.items():
        out.append(f"<p><img alt='{esc(name)}' src='data:image/png;base64,{base64.b64encode(data).decode()}'></p>")
    md = markdown(board).split("\n\n")
    for block in md[1:]:
        lines = [ln for ln in block.strip().splitlines() if not set(ln) <= set("|-")]
        out.append("<table>")
        for k, ln in enumerate(lines):
            tag = "th" if k == 0 else "td"
            out.append("<tr>" + "".join(f"<{tag}>{_cell(c.strip())}</{tag}>" for c in ln.strip("|").split("|")) + "</tr>")
        out.append("</table>")
    out.append("</body></html>")
    return "\n".join(out)


def render(folder: str | Path, *, protocol_only: bool = True) -> dict[str, Path]:
    """Write ``leaderboard.md``, ``leaderboard.csv``, ``intervals.png``, ``profiles.png``,
    ``leaderboard.html`` and ``board.json`` into ``folder``; returns their paths."""
    folder = Path(folder)
    board = load_board(folder, protocol_only=protocol_only)
    figs = _figures(board)
    paths = {}
    for name, data in figs.items():
        (folder / name).write_bytes(data)
        paths[name] = folder / name
    (folder / "leaderboard.md").write_text(markdown(board))
    write_csv(board, folder / "leaderboard.csv")
    (folder / "leaderboard.html").write_text(page(board, figs))
    (folder / "board.json").write_text(json.dumps(
        {"tasks": board.tasks, "rows": [{**r, "cells": {t: list(c) for t, c in r["cells"].items()}}
                                        for r in score_rows(board)]}, indent=1))
    for name in ("leaderboard.md", "leaderboard.csv", "leaderboard.html", "board.json"):
        paths[name] = folder / name
    return paths
