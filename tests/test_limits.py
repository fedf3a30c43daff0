"""Every size has a bound (issue 26): a size above its static limit, or a run whose envs would
not fit in this machine's memory, is refused at once with one line naming the limit or the
estimate, before ``--out`` exists. (``--set directions=1000000000`` used to build circuits
silently for hours; ``--epochs 10**12`` ran.)"""

from __future__ import annotations

from functools import partial

import pytest
from algos._standin import make_lqr_env

from derbench import limits
from derbench.algos import run
from derbench.algos.config import paper_config
from derbench.algos.sizes import check_sizes
from derbench.cli import main
from derbench.envs.config import EnvConfig
from derbench.errors import DerbenchError

TRAIN = ["train", "--algo", "adam-ars", "--task", "imbalance", "--no-progress"]


@pytest.fixture(autouse=True)
def standin(monkeypatch):
    factory = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=3, action_bound=0.1)
    monkeypatch.setattr(run, "feeder_env_factory", lambda cfg, device="cpu": factory)


def _refused(capsys, argv, out, *needles):
    code = None
    try:
        code = main(argv)
    except SystemExit as stop:  # argparse's refusal
        code = stop.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err
    assert not out.exists()  # refused before the folder was made
    return err


@pytest.mark.parametrize("extra, needles", [
    (["--set", "directions=1000000000"], ["directions", "at most 4096 (the limit)", "1000000000"]),
    (["--epochs", str(10**12)], ["--epochs", "1..100000", str(10**12)]),
    (["--set", "epochs=1000000000000"], ["epochs", "at most 100000 (the limit)"]),
    (["--set", "directions=4096", "--set", "scenarios_per_direction=64"],
     ["2 x 4096 x 64 = 524288", "above the limit of 100000"]),
    (["--set", "hidden=[16,5000]", "--set", "policy=mlp"], ["hidden[1]", "at most 4096"]),
    (["--set", "env.episode_s=100000000"], ["episode_s", "at most 86400 (the limit)"]),
], ids=["directions", "--epochs", "epochs", "rows", "hidden", "episode_s"])
def test_a_size_past_its_limit_is_one_line_before_out_exists(tmp_path, capsys, extra, needles):
    out = tmp_path / "run"
    _refused(capsys, [*TRAIN, "--out", str(out), *extra], out, *needles)


def test_a_run_that_would_not_fit_in_memory_names_the_estimate(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(limits, "available_bytes", lambda: 8 * 2**30)  # an 8 GiB machine
    out = tmp_path / "run"
    argv = [*TRAIN, "--feeder", "ieee8500", "--set", "backend=opendss", "--set", "directions=512",
            "--out", str(out)]
    err = _refused(capsys, argv, out, "needs about", "1032 env rows", "ieee8500",
                   "8.0 GiB available here")
    assert "opendss" in err
    monkeypatch.setenv("DERBENCH_MEMORY_CHECK", "0")  # the way out the message names
    assert check_sizes(paper_config("adam-ars", "imbalance", feeder="ieee8500", backend="opendss",
                                    directions=512)) > 8 * 2**30


def test_the_estimate_grows_with_rows_and_feeder_and_allows_the_papers_runs():
    cfg = paper_config("adam-ars", "oscillation", backend="opendss")  # 16 rows + 8 eval
    need = check_sizes(cfg, available=8 * 2**30)  # a laptop runs the paper's config
    assert limits.env_bytes("ieee37", "opendss", 24) == need
    assert limits.row_bytes("ieee8500", "opendss") > limits.row_bytes("ieee13", "opendss")
    assert limits.row_bytes("ieee13", "torch") < limits.row_bytes("ieee13", "opendss")
    # an unlisted manifest: scaled by its inverters from ieee8500's rate, never below ieee13's
    assert (limits.row_bytes("ieee13", "opendss") <= limits.row_bytes("mine.toml", "opendss", 10)
            < limits.row_bytes("mine.toml", "opendss", 1000))
    with pytest.raises(DerbenchError, match=r"needs about .* more than 80 % of the 1.0 GiB"):
        check_sizes(cfg, available=2**30)


def test_command_line_sizes_have_limits(tmp_path, capsys):
    out = tmp_path / "r.json"
    for argv, needle in [
        (["evaluate", "--episodes", "100001", "--out", str(out)], "1..100000"),
        (["score", "--reps", "10000000", "x"], "1..1000000"),
        (["leaderboard", "--seeds", "5000", "--out", str(out)], "1..1000"),
    ]:
        _refused(capsys, argv, out, needle)
    with pytest.raises(ValueError, match="max_iterations must be positive and at most 10000"):
        EnvConfig(max_iterations=10**6)
