"""The benchmark's named, versioned tasks: a feeder, an attack task, the env fields they fix,
and the split files their scores are computed on.

    >>> from derbench.protocol.tasks import get_task
    >>> get_task("ieee37-imbalance-v1").feeder
    'ieee37'

A task id is ``<feeder>-<task>-v<version>``. The version changes whenever the physics a score
depends on (the model, its defaults, the task's env fields) or the split files change, so two
scores of one id are comparable; ``docs/protocol.md`` keeps the changelog. IEEE 8500's tasks
have *reduced* splits (16 test, 4 validation episodes): one of its episodes costs ~30 of IEEE
37's, and its rows train at the ``tiny`` budget.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from derbench.errors import DerbenchError
from derbench.typed import did_you_mean

__all__ = ["SIZES", "SPLITS", "SPLITS_DIR", "TASKS", "ProtocolTask", "get_task", "task_ids"]

SPLITS = ("validation", "test")
"""The splits every task has: 'test' scores a submission, 'validation' is for model selection."""
SPLITS_DIR = Path(__file__).resolve().parent / "splits"
"""The split files (``<task id>/<split>.json``) and their digests (``SHA256SUMS``)."""
SIZES = {"full": {"test": 72, "validation": 16}, "reduced": {"test": 16, "validation": 4}}
"""Episodes of the test and validation splits by a task's split size (derbench.protocol.splits)."""


@dataclass(frozen=True)
class ProtocolTask:
    """One leaderboard task (see the module docstring)."""

    feeder: str
    task: str  # the attack: "oscillation" or "imbalance"
    version: int
    env: dict = field(default_factory=dict)
    """EnvConfig fields the task fixes, on top of the defaults (every split entry starts from
    these; an entry's own ``env`` adds the attack variants)."""
    description: str = ""
    size: str = "full"
    """its splits' size, a key of :data:`SIZES`"""

    @property
    def id(self) -> str:
        return f"{self.feeder}-{self.task}-v{self.version}"

    def split_path(self, split: str) -> Path:
        """The file of ``split`` (one of :data:`SPLITS`)."""
        if split not in SPLITS:
            raise DerbenchError(f"unknown split {split!r}; known splits: {', '.join(SPLITS)}")
        return SPLITS_DIR / self.id / f"{split}.json"

    @property
    def split_files(self) -> dict[str, str]:
        """``split -> path`` relative to :data:`SPLITS_DIR` (as ``SHA256SUMS`` names them)."""
        return {s: f"{self.id}/{s}.json" for s in SPLITS}


def _tasks() -> dict[str, ProtocolTask]:
    regulator = {"ieee13": "fixed", "ieee37": "control", "ieee123": "fixed", "ieee8500": "fixed"}
    what = {
        "ieee13": "IEEE 13, taps fixed at the solved base case",
        "ieee37": "IEEE 37 (PyCIGAR's), its regulator under time-mode tap control",
        "ieee123": "IEEE 123, taps at the published positions",
        "ieee8500": "IEEE 8500, PV at 35 % of each load, taps and capacitors frozen at OpenDSS's "
                    "controlled solve",
    }
    out = {}
    for feeder in regulator:
        for task in ("oscillation", "imbalance"):
            t = ProtocolTask(feeder, task, 1, env={"regulator": regulator[feeder]},
                             description=f"{what[feeder]}; the {task} attack",
                             size="reduced" if feeder == "ieee8500" else "full")
            out[t.id] = t
    return out


TASKS: dict[str, ProtocolTask] = _tasks()
"""Every task by id."""


def task_ids() -> list[str]:
    return list(TASKS)


def get_task(task_id: str | ProtocolTask) -> ProtocolTask:
    """The task called ``task_id``; an unknown id is one line listing the known ones."""
    if isinstance(task_id, ProtocolTask):
        return task_id
    task = TASKS.get(str(task_id).strip().lower())
    if task is None:
        raise DerbenchError(
            f"unknown task {task_id!r}{did_you_mean(task_id, TASKS)} (known: {', '.join(TASKS)})"
        )
    return task
