"""The protocol's leaderboard: train every registered algorithm's runs, score each algorithm's
runs on a task's test split as one scorecard, beside no defence and the reference rows.

    derbench board --out runs/board --budget small --seeds 10
    derbench board --out runs/board --task ieee37-imbalance-v1 --algo ppo --seeds 10

Layout of ``OUT``: ``runs/<algo>_<task>_s<seed>/`` (ordinary run folders: trained on the
default engine, resumed when interrupted, reused when finished) and ``cards/<row>_<task id>.json``
(one sealed scorecard per row and task, scored on the reference engine; a card that exists and
loads is reused). ``baselines/`` keeps no defence's episodes per task for the next process, and
``references/`` the reference rows' searches (resumed where a killed one stopped).
:mod:`derbench.protocol.boardview` turns the cards into the tables and the page.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from derbench.errors import DerbenchError
from derbench.leaderboard.budgets import DEFAULT_BUDGET

__all__ = ["card_path", "reusable_card", "run", "run_board", "run_folder", "train_runs"]


def run_folder(out: Path, algo: str, task: str, seed: int) -> Path:
    return Path(out) / "runs" / f"{algo}_{task}_s{seed}"


def card_path(out: Path, row: str, task_id: str) -> Path:
    return Path(out) / "cards" / f"{row}_{task_id}.json"


def train_runs(algo: str, task_id: str, seeds: Sequence[int], *, out: Path, budget: str = DEFAULT_BUDGET,
               log: Callable[[str], None] = print) -> list[Path]:
    """Train (or resume, or reuse) one run per seed of ``algo`` on the task's attack and feeder;
    returns their folders."""
    from derbench.algos.resume import run_status
    from derbench.algos.run import train
    from derbench.leaderboard.budgets import budget_config
    from derbench.protocol.tasks import get_task

    t = get_task(task_id)
    folders = []
    for seed in seeds:
        cfg = budget_config(algo, t.task, budget, seed=seed, feeder=t.feeder,
                            overrides={f"env.{k}": v for k, v in t.env.items()})
        folder = run_folder(out, algo, t.task if t.feeder == "ieee37" else f"{t.feeder}-{t.task}", seed)
        status = run_status(folder, cfg, keep_epochs=True)
        if status.kind != "done":
            t0 = time.perf_counter()
            train(cfg, out_dir=folder, resume=status.kind == "resume", progress=False)
            log(f"trained {folder.name}: {cfg.epochs} epochs on {cfg.resolved().backend}, "
                f"{time.perf_counter() - t0:.0f} s")
        folders.append(folder)
    return folders


def reusable_card(path: Path) -> bool:
    """Whether a card exists at ``path`` and loads (its seal and schema hold)."""
    from derbench.protocol.scorecard import load_scorecard

    if not path.is_file():
        return False
    try:
        load_scorecard(path)
    except DerbenchError:
        return False
    return True


def run_board(out: str | Path, *, tasks: Sequence[str], algos: Sequence[str], seeds: Sequence[int],
              budget: str = DEFAULT_BUDGET, references: bool = True,
              log: Callable[[str], None] = print) -> list[Path]:
    """Every row's card on every task (reusing finished runs and cards); returns the cards."""
    from derbench.protocol.api import score

    out = Path(out)
    cards = []
    for task_id in tasks:
        path = card_path(out, "none", task_id)
        if not reusable_card(path):
            score(task_id, "none", out=path, baselines=out / "baselines", log=log)
        cards.append(path)
        if references:
            from derbench.protocol.references import reference_cards

            cards += reference_cards(task_id, out=out, log=log)
        for algo in algos:
            path = card_path(out, algo, task_id)
            folders = train_runs(algo, task_id, seeds, out=out, budget=budget, log=log)
            if not reusable_card(path):
                t0 = time.perf_counter()
                score(task_id, [str(f) for f in folders], out=path, baselines=out / "baselines", log=log)
                log(f"scored {path.name}: {len(folders)} runs, {time.perf_counter() - t0:.0f} s")
            cards.append(path)
    return cards


def run(a: argparse.Namespace, log: Callable[[str], None] = print) -> int:
    from derbench.algos import registry
    from derbench.protocol.boardview import render
    from derbench.protocol.tasks import get_task

    tasks = [get_task(t).id for t in (a.task or ["ieee37-oscillation-v1", "ieee37-imbalance-v1"])]
    algos = a.algo or sorted(registry.names())
    for algo in algos:
        registry.get(algo)  # an unknown name: one line before any work
    if a.seeds < 1:
        raise DerbenchError(f"--seeds must be >= 1, got {a.seeds}")
    if a.train_only:
        for task_id in tasks:
            for algo in algos:
                train_runs(algo, task_id, range(a.seeds), out=a.out, budget=a.budget, log=log)
        return 0
    if not a.render_only:
        run_board(a.out, tasks=tasks, algos=[] if a.references_only else algos, seeds=range(a.seeds),
                  budget=a.budget, references=not a.no_references, log=log)
    for path in render(a.out).values():
        log(f"wrote {path}")
    return 0
