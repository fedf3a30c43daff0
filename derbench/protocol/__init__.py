"""The benchmark's protocol (issue 24), docs/protocol.md: named versioned tasks
(:mod:`~derbench.protocol.tasks`), hashed held-out splits (:mod:`~derbench.protocol.splits`),
the scoring window (:mod:`~derbench.protocol.window`), one primary score per task and its KPIs
(:mod:`~derbench.protocol.scoring`, run by :mod:`~derbench.protocol.runner`), aggregate
statistics over runs (:mod:`~derbench.protocol.stats`), any agent in
(:mod:`~derbench.protocol.agents`), the versioned scorecard (:mod:`~derbench.protocol.scorecard`)
and the one call that ties them, :func:`score` (:mod:`~derbench.protocol.api`)."""

from derbench.protocol.api import REFERENCE_ENGINE, score
from derbench.protocol.scorecard import load_scorecard
from derbench.protocol.splits import load_split
from derbench.protocol.tasks import TASKS, get_task

__all__ = ["REFERENCE_ENGINE", "TASKS", "get_task", "load_scorecard", "load_split", "score"]
