"""``run_status``: the one answer to "new run or resume?" for train, the leaderboard and the demo."""

import shutil
from functools import partial

import pytest

from derbench.algos.config import apply_overrides, paper_config
from derbench.algos.resume import RunStatus, run_status
from derbench.algos.run import train
from derbench.errors import DerbenchError

from ._standin import make_lqr_env

FACTORY = partial(make_lqr_env, obs_dim=9, action_dim=3, horizon=4, action_bound=0.1)


def _cfg(**kw):
    return paper_config("ars", "imbalance", **{"epochs": 2, "env": {"episode_s": 120}, "eval_every": 0, **kw})


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    train(_cfg(), out_dir=out, env_factory=FACTORY, progress=False)
    return out


def test_new_resume_done(trained, tmp_path):
    assert run_status(tmp_path, _cfg()).kind == "new"
    done = run_status(trained, _cfg())
    assert done.kind == "done" and done.saved == _cfg().resolved() and done.checkpoint["epoch"] == 2
    more = run_status(trained, _cfg(epochs=5))
    assert more.kind == "resume" and more.saved.epochs == 2
    # stopped before its first checkpoint: nothing to continue, but the config is this run's
    shutil.copy(trained / "config.toml", tmp_path / "config.toml")
    assert run_status(tmp_path, _cfg()) == RunStatus("new", _cfg().resolved())  # ("auto": the saved engine)


def test_another_run_lists_the_changed_fields(trained):
    other = apply_overrides(_cfg(epochs=5), {"noise": 0.5})
    with pytest.raises(DerbenchError, match=r"only epochs may change\); changed: noise: 0.03 -> 0.5;"):
        run_status(trained, other)
    with pytest.raises(DerbenchError, match=r"keep its config; changed: epochs: 2 -> 5;"):
        run_status(trained, _cfg(epochs=5), keep_epochs=True)
    assert run_status(trained, other, force=True).kind == "new"  # the caller starts afresh


def test_unreadable_config_or_foreign_checkpoint(trained, tmp_path):
    shutil.copytree(trained, tmp_path / "a")
    (tmp_path / "a" / "config.toml").write_text("not = [toml")
    with pytest.raises(DerbenchError, match="config cannot be read.*not valid TOML"):
        run_status(tmp_path / "a", _cfg())
    assert run_status(tmp_path / "a", _cfg(), force=True).kind == "new"
    seed1 = tmp_path / "b"
    train(_cfg(seed=1), out_dir=seed1, env_factory=FACTORY, progress=False)
    shutil.copy(seed1 / "checkpoint.pt", tmp_path / "a" / "checkpoint.pt")
    shutil.copy(trained / "config.toml", tmp_path / "a" / "config.toml")
    with pytest.raises(DerbenchError, match="belongs to another run"):
        run_status(tmp_path / "a", _cfg())


def test_a_run_killed_before_its_first_checkpoint_resumes_from_the_start(trained, tmp_path, capsys):
    """The race of a kill between an epoch's metrics row and its checkpoint, made
    deterministic: the folder holds this run's config.toml and a metrics row, no checkpoint.
    ``--resume`` trains it from the start (no --force) to the uninterrupted run's files."""
    run = tmp_path / "killed"
    shutil.copytree(trained, run)
    (run / "checkpoint.pt").unlink()
    (run / "policy.pt").unlink()
    assert run_status(run, _cfg()).kind == "new"
    train(_cfg(), out_dir=run, resume=True, env_factory=FACTORY, progress=False)
    assert "stopped before its first checkpoint" in capsys.readouterr().err
    assert (run / "policy.pt").read_bytes() == (trained / "policy.pt").read_bytes()
    strip = lambda p: [line.split(",")[:3] for line in p.read_text().splitlines()]  # noqa: E731
    assert strip(run / "metrics.csv") == strip(trained / "metrics.csv")
