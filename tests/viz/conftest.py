"""Shared fixtures: one short recorded comparison (no defence vs a fixed random policy)."""

import pytest

from ._helpers import SHORT, write_policy


@pytest.fixture(scope="session")
def policy_file(tmp_path_factory):
    return write_policy(tmp_path_factory.mktemp("policy") / "policy.pt")


@pytest.fixture(scope="session")
def recorded(tmp_path_factory, policy_file):
    """``(ViewResult, rrd path)`` of no defence vs the policy on scenario seed 3, 30 % share."""
    from derbench.cli.common import load_policy_arg
    from derbench.viz.view import view_episodes

    out = tmp_path_factory.mktemp("view") / "cmp.rrd"
    policy = load_policy_arg(str(policy_file.parent), feeder="ieee37", task="imbalance")
    res = view_episodes([("no defence", None), ("trained", policy, str(policy_file))], feeder="ieee37",
                        task="imbalance", attack_share=0.3, seed=3, save=out, verbose=False, **SHORT)
    return res, out
