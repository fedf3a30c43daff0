"""The leaderboard: train every algorithm on every task, evaluate, and tabulate.

    derbench leaderboard --feeder ieee37 --budget small --seeds 3 --out runs/leaderboard

For each registered algorithm (Adam-ARS, ARS, PPO, SAC), task (oscillation, imbalance) and seed ``0..K-1``
one run is trained with the paper's hyperparameters (:func:`derbench.algos.paper_config`, or
derbench's named configuration, :func:`derbench.algos.config.preset_config`)
for the budget's number of epochs, into ``DIR/runs/<algo>_<task>_s<seed>/`` (the usual run
folder: ``config.toml``, ``metrics.csv``, ``checkpoint.pt``, ``policy.pt``) plus
``record.json`` (:class:`RunRecord`: the summary of the run). A finished run is reused when the
leaderboard is run again, an interrupted one resumes from its checkpoint.

What is measured (all on the fixed 8-scenario evaluation set: attack share 10/20/30/40 % x
2 profile windows that lie between the training windows):

* the **learning curve**: the deterministic policy's evaluation reward every ``eval_every``
  epochs (the trainer's evaluation, scenario seeds ``0..7``) and at epoch 0 (the initial
  policy: for ARS the zero policy, i.e. no defence; for PPO its random initialisation),
  against the cumulative wall time of the training epochs (evaluation time excluded);
* the **final evaluation** of the last policy with :func:`derbench.evaluation.evaluate` at
  ``eval_seed`` (scenario seeds ``8 eval_seed + k``: the same 8 scenarios with inverter
  delays no training run and no curve evaluation drew), and the no-defence baseline on the
  very same episodes;
* beside it the suites (:data:`SUITES`): the same 8 scenarios at a 30 % share, 16 fresh
  training-like scenarios ('fresh') and the named generalisation suite
  (:mod:`derbench.suites`: off-grid shares, held-out windows, load / PV scaling, re-arming
  attacks, other attack starts, the other feeders), each against no defence on the same
  episodes; the table shows the in-distribution cut and the suite's score side by side.

Definitions used in the table (see ``docs/leaderboard.md``):

* ``VO max`` / ``VI max``: per episode, the maximum over the attack window (controlled
  seconds 200..700) of the feeder's worst VO / VI of each second (the largest over all
  monitored nodes / three-phase buses); averaged over the 8 episodes. ``VO mean`` /
  ``VI mean`` use the mean over the attack window instead of the maximum.
* ``cut``: ``100 * (1 - policy / no defence)`` of those averages (positive is better).
* ``epochs to 95 %``: the first evaluated epoch whose curve reward reaches
  ``R0 + 0.95 (R_final - R0)`` (``R0`` the epoch-0 reward, ``R_final`` the curve's last
  value), i.e. 95 % of the improvement the run finally made; ``wall to 95 %`` is the
  cumulative training wall time up to that epoch.

Modules (one idea each): ``budgets`` (how long a cell trains, its config), ``scores``
(what is measured of a policy, the no-defence baseline), ``records`` (``record.json`` and when
it is reused), ``cells`` (train and evaluate one cell), ``table`` (the summary rows, CSV and
markdown) and ``run`` (the driver).

The names are imported on first use (torch and torchrl are slow to import).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from derbench.lazy import lazy_exports

# eager (a light module): the function ``scores`` shadows its submodule's name, as before
from derbench.leaderboard.scores import EVAL_SEED, GEN_SEED, SUITES, no_defense, scores

if TYPE_CHECKING:
    from derbench.algos.config import ALGOS, TASKS  # re-exported: the CLI's choices
    from derbench.leaderboard.budgets import BUDGETS, Budget, budget_config
    from derbench.leaderboard.cells import train_and_evaluate
    from derbench.leaderboard.records import RECORD_VERSION, RunRecord, convergence, suite_summary
    from derbench.leaderboard.run import machine_description, run_leaderboard
    from derbench.leaderboard.table import cut_pct, format_markdown, summarize, write_csv

__all__ = [
    "ALGOS",
    "BUDGETS",
    "EVAL_SEED",
    "GEN_SEED",
    "RECORD_VERSION",
    "SUITES",
    "TASKS",
    "Budget",
    "RunRecord",
    "budget_config",
    "convergence",
    "cut_pct",
    "format_markdown",
    "machine_description",
    "no_defense",
    "run_leaderboard",
    "scores",
    "suite_summary",
    "summarize",
    "train_and_evaluate",
    "write_csv",
]
__getattr__, __dir__ = lazy_exports(globals(), {
    **dict.fromkeys(('ALGOS', 'TASKS'), 'derbench.algos.config'),
    **dict.fromkeys(('BUDGETS', 'Budget', 'budget_config'), 'derbench.leaderboard.budgets'),
    **dict.fromkeys(('train_and_evaluate',), 'derbench.leaderboard.cells'),
    **dict.fromkeys(('RECORD_VERSION', 'RunRecord', 'convergence', 'suite_summary'), 'derbench.leaderboard.records'),
    **dict.fromkeys(('machine_description', 'run_leaderboard'), 'derbench.leaderboard.run'),
    **dict.fromkeys(('cut_pct', 'format_markdown', 'summarize', 'write_csv'), 'derbench.leaderboard.table'),
})
