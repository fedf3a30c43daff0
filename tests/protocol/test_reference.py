"""Every task's whole test split on the reference engine: no defence converges on every
episode and has something to defend (the score is defined). Slow: 72 episodes per task.
IEEE 8500's reduced splits are left out (16 episodes take ~10 min on OpenDSS here): its board's
no-defence cards (docs/board-ieee8500/) are that check."""

import pytest

from derbench.protocol.runner import run_split
from derbench.protocol.scoring import score_from_values
from derbench.protocol.splits import load_split
from derbench.protocol.tasks import TASKS


@pytest.mark.slow
@pytest.mark.parametrize("task_id", [t.id for t in TASKS.values() if t.size == "full"])
def test_no_defence_holds_on_the_whole_test_split(task_id):
    ran = run_split(None, load_split(task_id, "test"), backend="opendss")
    eps = ran["episodes"]
    assert all(e["converged"] for e in eps)
    assert sum(e["quantity"] for e in eps if e["attack"] != "none") > 0
    assert score_from_values(eps, eps)["score"] == 0.0
