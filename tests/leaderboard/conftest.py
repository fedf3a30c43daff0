"""Shared fixtures of the leaderboard tests (tests/conftest.py already sets one torch thread)."""

import pytest

from derbench.algos.config import paper_config
from derbench.leaderboard import no_defense

#: ``evaluate(seed=...)`` of every evaluation in these tests: scenario seeds 7000..7007 (the 8
#: fixed evaluation scenarios with inverter delays no training run drew; training draws random
#: 'train' scenarios, at PyCIGAR's windows two of which the evaluation set shares, and the
#: trainer's own evaluation is switched off here). The 'fresh' suite draws
#: training-like scenarios at 25 / 35 / 45 % (seeds 32000..; derbench.leaderboard.GEN_SEED).
TEST_EVAL_SEED = 875


@pytest.fixture(scope="session")
def baseline():
    """``baseline(task)``: the no-defence summary on the test evaluation episodes (cached)."""
    cache: dict[str, dict] = {}

    def get(task: str) -> dict:
        if task not in cache:
            cache[task] = no_defense(paper_config("ars", task), eval_seed=TEST_EVAL_SEED)
        return cache[task]

    return get
